"""laser_live_view: a live view of a run in Foxglove, over the Foxglove WebSocket protocol.

    laser_live_view --ros-args -p port:=8765               # beside a running rollout
    laser-rollout --episodes 3 --control-period 0.05 --foxglove   # started as a fourth process

Raw subscriptions (the CDR bytes exactly as received, as ``mcap_recorder`` takes them) on every
topic of docs/topics.md (or the ``topics`` parameter, same syntax as the recorder's), each with
the contract's QoS; every sample is handed unchanged to a ``foxglove-sdk`` WebSocket server
(PyPI ``foxglove-sdk``: ``pip install 'laser-ros[foxglove]'``). Each topic is one channel with
message encoding ``cdr`` and a ``ros2msg`` schema named ``pkg/msg/Type`` whose text is the full
concatenated ``.msg`` definition (``laser_ros.comm.msgdef``, equal to rosbags'
``generate_msgdef``), exactly what our MCAP bags carry, so Foxglove decodes the live stream as
the ROS 2 messages it shows for a bag. A channel's message time is the receive time (ns since
the epoch); the ROS stamps stay in the messages (``header.stamp``: sim time). Optional topics
(the camera) are advertised when their first sample arrives; the others at start.

Only what a client subscribed to is sent (per client, ``message_backlog`` messages buffered,
then the oldest is dropped: a slow viewer never slows the run). The WebSocket protocol has no
history: a client that connects late does not get ``/sim/episode``'s earlier (transient-local)
samples. The SDK's server speaks the subprotocol ``foxglove.sdk.v1`` (the same protocol as
``foxglove.websocket.v1`` under a new name): use a current Foxglove app; older Foxglove Studio
releases and other clients that offer only ``foxglove.websocket.v1`` are refused (HTTP 400).

Binding. ``host`` defaults to 127.0.0.1: only programs on this machine can connect (from another
machine: an SSH tunnel, ``ssh -L 8765:127.0.0.1:8765 host``). Any other ``host`` (e.g. 0.0.0.0)
is the user's decision: the server has no authentication and no encryption, and everything the
run publishes is readable by whoever reaches the port. ``port`` 0 takes any free port.

stdout: ``FOXGLOVE ws://<host>:<port>`` once listening and subscribed. SIGINT/SIGTERM stop the
server; exit status 0 (1: bad parameters, the port in use, foxglove-sdk missing).

This is not the upstream ROS package ``foxglove_bridge`` (C++, ``ros2 run foxglove_bridge
foxglove_bridge``); it is our own node on the same protocol. Its former console script
``foxglove_bridge_node`` still starts it, with a one-line notice (:func:`deprecated_main`).
"""

from __future__ import annotations

import sys
from typing import Any

from laser_ros.comm import BEST_EFFORT, VOLATILE, QoSProfile, create_node, msgdef
from laser_ros.parameters import declare_parameters, handle_command_line
from laser_ros.topics import LATCHED_TOPICS, OPTIONAL_TOPICS
from sim_bridge.bag.recorder_node import parse_topics

NODE_NAME = 'laser_live_view'
OLD_NAME = 'foxglove_bridge_node'  # the console script's name until this release
DEFAULT_PORT = 8765
LOOPBACK_HOSTS = ('127.0.0.1', 'localhost', '::1')
INSTALL_HINT = "pip install 'laser-ros[foxglove]' (or: pip install foxglove-sdk)"

# every parameter takes effect at start-up only: read-only (rclpy refuses a SetParameters)
_RO = {'read_only': True}
PARAMETERS: dict[str, tuple[Any, ...]] = {
    'host': (
        '127.0.0.1',
        str,
        'address to bind: 127.0.0.1 (default) accepts clients on this machine '
        'only; any other (0.0.0.0...) is your decision: no authentication, no TLS',
        _RO,
    ),
    'port': (
        DEFAULT_PORT,
        int,
        'TCP port of the WebSocket server (0: any free port)',
        {**_RO, 'min': 0, 'max': 65535},
    ),
    'topics': (
        [],
        'string[]',
        'topics: "name" (a docs/topics.md topic) or "name:pkg/msg/Type"; empty: all of topics.md',
        _RO,
    ),
    'server_name': ('laser-ros', str, 'server name shown in Foxglove', _RO),
    'message_backlog': (
        1024,
        int,
        'messages buffered per client before the oldest is dropped',
        {**_RO, 'min': 1},
    ),
}


def import_foxglove() -> Any:
    """The foxglove-sdk module, or SystemExit (one line) when it is not installed."""
    try:
        import foxglove
    except ImportError as e:
        raise SystemExit(
            f'error: laser_live_view needs the foxglove-sdk package '
            f'({type(e).__name__}: {e}); {INSTALL_HINT}'
        ) from None
    return foxglove


def schema_for(type_name: str) -> tuple[str, str, bytes]:
    """(schema name, schema encoding, schema data) of a ROS 2 type: as in our MCAP bags."""
    return type_name, 'ros2msg', msgdef(type_name).encode()


class LiveView:
    """Raw subscriptions -> foxglove-sdk channels on a WebSocket server of its own context."""

    def __init__(self, node: Any, params: dict[str, Any]) -> None:
        fg = import_foxglove()
        self.node = node
        self.log = node.get_logger()
        self.topics = parse_topics(list(params['topics']))
        self.host = str(params['host']).strip() or '127.0.0.1'
        port = int(params['port'])
        if not 0 <= port <= 65535:
            raise SystemExit(f'error: port {port} is not a TCP port (0..65535)')
        backlog = int(params['message_backlog'])
        if backlog < 1:
            raise SystemExit(f'error: message_backlog must be >= 1, got {backlog}')
        self._fg = fg
        self.context = fg.Context()  # private: nothing else in this process logs to our server
        try:
            self.server = fg.start_server(
                name=str(params['server_name']),
                host=self.host,
                port=port,
                context=self.context,
                message_backlog_size=backlog,
            )
        except Exception as e:  # noqa: BLE001  (RuntimeError: FoxgloveError, e.g. address in use)
            raise SystemExit(
                f'error: cannot serve Foxglove WebSocket on {self.host}:{port}: '
                f'{" ".join(str(e).split())}'
            ) from None
        self.port = int(self.server.port)
        host = f'[{self.host}]' if ':' in self.host else self.host
        self.url = f'ws://{host}:{self.port}'
        if self.host not in LOOPBACK_HOSTS:
            self.log.warning(
                f'serving on {self.host}:{self.port}: reachable from other machines, '
                'without authentication or encryption'
            )
        self.channels: dict[str, Any] = {}
        self.received: dict[str, int] = {t: 0 for t in self.topics}
        self.sent = 0
        self.subs: dict[str, Any] = {}
        for topic, (typ, rel, dur, depth) in self.topics.items():
            if topic not in LATCHED_TOPICS:
                dur = VOLATILE  # a live view: no replay of the chunks sent before it started
            qos = QoSProfile(
                depth=max(depth, 10 if rel == BEST_EFFORT else 100), reliability=rel, durability=dur
            )
            sub = node.create_subscription(typ, topic, self._callback(topic, typ), qos, raw=True)
            self.subs[topic] = sub
            if topic not in OPTIONAL_TOPICS:
                self._advertise(topic, typ)

    def _advertise(self, topic: str, typ: str) -> Any:
        name, encoding, data = schema_for(typ)
        ch = self._fg.Channel(
            self.subs[topic].topic_name,
            message_encoding='cdr',
            schema=self._fg.Schema(name=name, encoding=encoding, data=data),
            context=self.context,
        )
        self.channels[topic] = ch
        return ch

    def _callback(self, topic: str, typ: str):
        def on_raw(data: bytes, info: Any) -> None:
            self.received[topic] += 1
            ch = self.channels.get(topic) or self._advertise(topic, typ)
            if ch.has_sinks():  # a client subscribed to it
                ch.log(bytes(data), log_time=int(info.recv_ns))
                self.sent += 1

        return on_raw

    def close(self) -> None:
        for ch in self.channels.values():
            ch.close()
        self.server.stop()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    handle_command_line(argv, NODE_NAME, PARAMETERS)  # --help; -p outside --ros-args warns
    node = create_node(NODE_NAME, argv=argv)
    fx = None
    try:
        params = declare_parameters(node, PARAMETERS)
        node.check_parameters()
        fx = LiveView(node, params)
        node.get_logger().info(
            f'serving {len(fx.topics)} topics on {fx.url} (Foxglove: Open connection > Foxglove '
            f'WebSocket > {fx.url})'
        )
        print(f'FOXGLOVE {fx.url}', flush=True)
        node.spin()
    finally:
        if fx is not None:
            fx.close()
            node.get_logger().info(
                f'stopped: {sum(fx.received.values())} messages received, {fx.sent} sent to clients'
            )
        node.shutdown()
    return 0


def deprecated_main(argv: list[str] | None = None) -> int:
    """``foxglove_bridge_node``, the former name (kept for one release): a one-line notice on
    stderr, then :func:`main` with the same arguments."""
    print(
        f'{OLD_NAME} is deprecated and will be removed in the next release: use {NODE_NAME} '
        '(the same node)',
        file=sys.stderr,
        flush=True,
    )
    return main(argv)


if __name__ == '__main__':
    sys.exit(main())
