"""laser_ros.comm: one small node API, two backends (rclpy where it works, else Cyclone DDS).

    import sys
    from laser_ros.comm import create_node, msg_type, QoSProfile

    JointState = msg_type('sensor_msgs/msg/JointState')
    node = create_node('my_node', argv=sys.argv)      # parses --ros-args
    rate = node.declare_parameter('rate_hz', 10.0, float, 'publish rate')
    pub = node.create_publisher(JointState, 'out', QoSProfile(depth=10))
    node.create_subscription(JointState, 'in', lambda m: pub.publish(m))
    node.create_timer(1.0 / rate, lambda: None)
    try:
        node.spin()                                   # returns on SIGINT/SIGTERM
    finally:
        node.shutdown()

Backend: LASER_ROS_BACKEND=auto (default) | dds | rclpy. `auto` takes rclpy only if
`import rclpy` works and `rclpy.init()` succeeds. The choice is logged when a node starts.
Node code never imports a backend (or rclpy, or cyclonedds) itself. See README.md here.
"""

from __future__ import annotations

import os
import threading
from typing import Any

from laser_ros import msgs as _msgs

from .args import ArgumentError, ParamOverride, RosArgs, parse_ros_args
from .node import MessageInfo, Node, install_signal_handlers, signal_received
from .params import PARAMETER_TYPES, ParameterError
from .qos import (
    BEST_EFFORT,
    KEEP_ALL,
    KEEP_LAST,
    QOS_CLOCK,
    QOS_DEFAULT,
    QOS_SENSOR_DATA,
    RELIABLE,
    TRANSIENT_LOCAL,
    VOLATILE,
    QoSProfile,
    latched,
    offered_qos_profiles_yaml,
)

__all__ = [
    'ArgumentError',
    'BEST_EFFORT',
    'BackendError',
    'KEEP_ALL',
    'KEEP_LAST',
    'MessageInfo',
    'Node',
    'PARAMETER_TYPES',
    'ParamOverride',
    'ParameterError',
    'QOS_CLOCK',
    'QOS_DEFAULT',
    'QOS_SENSOR_DATA',
    'QoSProfile',
    'RELIABLE',
    'RosArgs',
    'TRANSIENT_LOCAL',
    'VOLATILE',
    'backend_name',
    'backend_reason',
    'create_node',
    'deserialize',
    'install_signal_handlers',
    'latched',
    'msg_type',
    'parameter_override',
    'msgdef',
    'offered_qos_profiles_yaml',
    'parse_ros_args',
    'rihs01',
    'serialize',
    'signal_received',
    'type_name',
    'ENV_BACKEND',
]

ENV_BACKEND = 'LASER_ROS_BACKEND'
_SELECTED: dict[str, Any] = {}
_LOCK = threading.Lock()


class BackendError(RuntimeError):
    """LASER_ROS_BACKEND asks for something that cannot work here."""


def backend_name() -> str:
    """'rclpy' or 'dds' (decided once per process; see module doc)."""
    with _LOCK:
        if 'name' in _SELECTED:
            return _SELECTED['name']
        choice = (os.environ.get(ENV_BACKEND, '') or 'auto').strip().lower()
        if choice not in ('auto', 'dds', 'rclpy'):
            raise BackendError(f'{ENV_BACKEND}={choice!r}: use auto, dds or rclpy')
        reason = ''
        if choice == 'dds':
            name, reason = 'dds', f'{ENV_BACKEND}=dds'
        else:
            from . import rclpy_backend  # imports rclpy lazily, inside probe

            ok, why = rclpy_backend.probe()
            if ok:
                name, reason = 'rclpy', f'{ENV_BACKEND}={choice}, rclpy initialised'
            elif choice == 'rclpy':
                raise BackendError(f'{ENV_BACKEND}=rclpy but rclpy cannot be used: {why}')
            else:
                name, reason = 'dds', f'auto: {why}'
        _SELECTED['name'] = name
        _SELECTED['reason'] = reason
        return name


def backend_reason() -> str:
    backend_name()
    return _SELECTED['reason']


def _backend_detail() -> str:
    if backend_name() == 'dds':
        from importlib.metadata import version

        from .dds_backend import domain_id_from_env, network_mode

        try:
            v = version('cyclonedds')
        except Exception:  # noqa: BLE001
            v = '?'
        return f'cyclonedds {v}, domain {domain_id_from_env()}, network {network_mode()}'
    return f'ROS_DISTRO={os.environ.get("ROS_DISTRO", "?")}'


def create_node(
    default_name: str,
    argv: list[str] | None = None,
    *,
    namespace: str | None = None,
    handle_signals: bool = True,
    managed: bool = False,
) -> Node:
    """Create a node on the selected backend.

    argv: like sys.argv (program name first; the default is sys.argv); its `--ros-args`
    sections are applied (remaps, `__ns`, `__node`, `-p`, `--params-file`, `--log-level`).
    handle_signals: install SIGINT/SIGTERM handlers that make spin() return.
    managed: a lifecycle node (rclpy's `rclpy.lifecycle.Node`, driven by the lifecycle_msgs
    ChangeState/GetState services; see `Node.on_transition`); the DDS backend has none and
    raises ArgumentError (one line).
    """
    name = backend_name()
    if managed and name != 'rclpy':
        raise ArgumentError(
            'managed:=true needs the rclpy backend (lifecycle services); '
            f'this process uses {name} ({backend_reason()})'
        )
    if name == 'rclpy':
        from .rclpy_backend import RclpyNode as cls
    else:
        from .dds_backend import DdsNode as cls
    kwargs = {'managed': True} if managed else {}
    node = cls(default_name, argv, namespace=namespace, handle_signals=handle_signals, **kwargs)
    node.get_logger().info(
        f'laser_ros backend: {name} ({_backend_detail()}; '
        f'{backend_reason()}), node {node.fully_qualified_name}'
    )
    return node


def parameter_override(
    default_name: str, argv: list[str] | None, name: str, default: Any = None
) -> Any:
    """The value `-p`/`--params-file` give parameter `name` of the node that
    `create_node(default_name, argv)` would create (`default` if none): for a parameter that
    decides how the node is created (e.g. `managed`). Its type is checked at declaration."""
    import sys

    from .args import collect_overrides
    from .names import fully_qualified_node_name, normalize_namespace

    args = parse_ros_args(list(sys.argv if argv is None else argv))
    node_name = args.node_name_remap(default_name) or default_name
    fqn = fully_qualified_node_name(
        normalize_namespace(args.namespace_remap(default_name)), node_name
    )
    ov = collect_overrides(args, node_name, fqn).get(name)
    return default if ov is None else ov.value


def msg_type(name: Any) -> type:
    """The message class for 'pkg/msg/Type' on the selected backend: rclpy's generated
    class on rclpy, laser_ros.msgs' class (on rosbags' typestore) on DDS. Same field names,
    same keyword constructor and defaults."""
    if backend_name() == 'rclpy':
        from .rclpy_backend import msg_class

        return msg_class(name)
    return _msgs.get_class(name)


def type_name(msg_or_class: Any) -> str:
    """'pkg/msg/Type' of a message class or instance of either backend (or a name)."""
    return _msgs.normalize_type_name(msg_or_class)


def msgdef(name: Any) -> str:
    """The `.msg` schema text for MCAP `ros2msg` schemas (= rosbags generate_msgdef)."""
    return _msgs.msgdef(name)


def rihs01(name: Any) -> str:
    """The RIHS01 type hash of a type (rosbag2's type_description_hash)."""
    return _msgs.rihs01(name)


def serialize(msg: Any) -> bytes:
    """CDR bytes with the 4-byte header, for a message of the selected backend."""
    if backend_name() == 'rclpy':
        from rclpy.serialization import serialize_message

        return serialize_message(msg)
    return _msgs.serialize(msg)


def deserialize(data: bytes, name: Any) -> Any:
    """A message of the selected backend from CDR bytes (raises on malformed input)."""
    if backend_name() == 'rclpy':
        from rclpy.serialization import deserialize_message

        return deserialize_message(data, msg_type(name))
    return _msgs.deserialize(data, name)
