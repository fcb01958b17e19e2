"""Unit tests of the node API pieces (names, --ros-args, parameters, QoS, backend selection),
in-process node behaviour, and what the DDS backend puts on the wire."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
from comm_support import REPO, unique

from laser_ros.comm import (
    QOS_CLOCK,
    QOS_DEFAULT,
    QOS_SENSOR_DATA,
    ArgumentError,
    ParameterError,
    QoSProfile,
    create_node,
    latched,
    msg_type,
    offered_qos_profiles_yaml,
    parse_ros_args,
)
from laser_ros.comm.names import InvalidRosName, RemapRule, expand_topic_name, remap_topic

# ---------------------------------------------------------------------------- names (rcl)


@pytest.mark.parametrize(
    'topic,ns,expected',
    [
        ('chatter', '/', '/chatter'),
        ('chatter', '/robot', '/robot/chatter'),
        ('/abs', '/robot', '/abs'),
        ('~/private', '/robot', '/robot/talker/private'),
        ('~', '/', '/talker'),
        ('{node}/x', '/ns', '/ns/talker/x'),
        ('a/b', '/ns', '/ns/a/b'),
    ],
)
def test_expand_topic_name(topic, ns, expected):
    assert expand_topic_name(topic, 'talker', ns) == expected


@pytest.mark.parametrize('bad', ['', '1abc', 'a//b', 'a b', '/a/', 'a-b'])
def test_invalid_topic_names(bad):
    with pytest.raises(InvalidRosName):
        expand_topic_name(bad, 'talker', '/')


def test_remap_rules_first_match_relative_to_namespace():
    rules = [
        RemapRule('other', 'x'),
        RemapRule('chatter', 'greetings'),
        RemapRule('chatter', 'second'),
        RemapRule('/abs/in', '/abs/out'),
        RemapRule('foo', 'bar', node='someone_else'),
    ]
    assert remap_topic('chatter', 'talker', '/ns', rules) == '/ns/greetings'
    assert remap_topic('/ns/chatter', 'talker', '/ns', rules) == '/ns/greetings'
    assert remap_topic('/abs/in', 'talker', '/ns', rules) == '/abs/out'
    assert remap_topic('foo', 'talker', '/', rules) == '/foo'  # rule for another node
    assert remap_topic('foo', 'someone_else', '/', rules) == '/bar'
    assert (
        remap_topic('chatter', 'talker', '/elsewhere', [RemapRule('/ns/chatter', 'x')])
        == '/elsewhere/chatter'
    )


# ---------------------------------------------------------------------------- --ros-args


def test_parse_ros_args_sections_and_separators():
    a = parse_ros_args(
        [
            'prog',
            'x',
            '--ros-args',
            '-r',
            'a:=b',
            '-p',
            'n:=1',
            '--',
            'y',
            '--ros-args',
            '--params-file',
            'f.yaml',
            '-r',
            'talker:__ns:=/q',
            '--log-level',
            'debug',
            '-e',
            '/enc',
            '--disable-rosout-logs',
            '--log-level',
            'rcl:=warn',
        ]
    )
    assert a.non_ros_args == ['prog', 'x', 'y']
    assert [(r.from_, r.to, r.node) for r in a.remaps] == [
        ('a', 'b', None),
        ('__ns', '/q', 'talker'),
    ]
    assert [(p.name, p.value) for p in a.params] == [('n', 1)]
    assert a.param_files == ['f.yaml']
    assert a.log_levels == {None: 'debug', 'rcl': 'warn'}
    assert a.enclave == '/enc'
    assert a.namespace_remap('talker') == '/q' and a.namespace_remap('other') is None


@pytest.mark.parametrize(
    'text,value',
    [
        ('1', 1),
        ('1.5', 1.5),
        ('true', True),
        ('False', False),
        ('[1, 2]', [1, 2]),
        ('[0.5, 1]', [0.5, 1]),
        ('hello', 'hello'),
        ('"3"', '3'),
        ('', ''),
        ('a: b', 'a: b'),
    ],
)
def test_param_values_are_yaml(text, value):
    assert parse_ros_args(['p', '--ros-args', '-p', f'x:={text}']).params[0].value == value


@pytest.mark.parametrize(
    'argv,word',
    [
        (['p', '--ros-args', '-p'], '-p needs a value'),
        (['p', '--ros-args', '-p', 'novalue'], ':='),
        (['p', '--ros-args', '--bogus'], '--bogus'),
        (['p', '--ros-args', '--log-level', 'loud'], 'loud'),
    ],
)
def test_bad_ros_args(argv, word):
    with pytest.raises(ArgumentError, match=word):
        parse_ros_args(argv)


# ---------------------------------------------------------------------------- QoS


def test_qos_profiles_and_rosbag2_yaml_parse_back_with_rosbags():
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    from rosbags.rosbag2.metadata import parse_qos

    assert QOS_DEFAULT == QoSProfile(depth=10, reliability='reliable', durability='volatile')
    assert QOS_SENSOR_DATA.reliability == 'best_effort' and QOS_SENSOR_DATA.depth == 5
    assert QOS_CLOCK.depth == 1 and not QOS_CLOCK.reliable
    assert latched(100).transient_local and latched(100).depth == 100
    text = offered_qos_profiles_yaml([latched(100), QOS_CLOCK])
    q = parse_qos(text)
    assert q[0].history == QosHistory.KEEP_LAST and q[0].depth == 100
    assert q[0].reliability == QosReliability.RELIABLE
    assert q[0].durability == QosDurability.TRANSIENT_LOCAL
    assert q[1].reliability == QosReliability.BEST_EFFORT and q[1].depth == 1
    with pytest.raises(ValueError):
        QoSProfile(reliability='sometimes')


# ---------------------------------------------------------------------------- backend choice


def _select(env: dict, extra_path: str | None = None) -> subprocess.CompletedProcess:
    code = (
        'from laser_ros.comm import backend_name, backend_reason\n'
        'print(backend_name()); print(backend_reason())\n'
    )
    import os

    e = dict(os.environ, **env)
    e['PYTHONPATH'] = (extra_path + os.pathsep if extra_path else '') + str(REPO)
    return subprocess.run(
        [sys.executable, '-c', code], capture_output=True, text=True, env=e, cwd=REPO, timeout=60
    )


def test_auto_falls_back_to_dds_when_rclpy_imports_but_cannot_init(tmp_path):
    fake = tmp_path / 'rclpy'
    fake.mkdir()
    (fake / '__init__.py').write_text(  # like rclpy-intellisense: imports, has no C core
        'def ok():\n    return False\n'
        'def init(*a, **k):\n    raise ImportError("rclpy C extension not found")\n'
    )
    r = _select({'LASER_ROS_BACKEND': 'auto'}, str(tmp_path))
    assert r.returncode == 0, r.stderr
    name, reason = r.stdout.splitlines()
    assert name == 'dds' and 'rclpy.init() failed' in reason
    r = _select({'LASER_ROS_BACKEND': 'rclpy'}, str(tmp_path))
    assert r.returncode != 0 and 'LASER_ROS_BACKEND=rclpy but rclpy cannot be used' in r.stderr
    r = _select({'LASER_ROS_BACKEND': 'zmq'})
    assert r.returncode != 0 and "use auto, dds or rclpy" in r.stderr
    r = _select({'LASER_ROS_BACKEND': 'dds'})
    assert r.stdout.splitlines()[0] == 'dds'


# ---------------------------------------------------------------------------- in-process node


def test_in_process_nodes_timers_params_and_shutdown():
    String = msg_type('std_msgs/msg/String')
    topic = unique('inproc')
    a = create_node(
        'a', argv=['prog', '--ros-args', '-r', '__ns:=/t', '-p', 'k:=3'], handle_signals=False
    )
    b = create_node('b', argv=['prog', '--ros-args', '-r', '__ns:=/t'], handle_signals=False)
    try:
        assert a.declare_parameter('k', 1) == 3
        assert a.declare_parameter('unset', None, 'double') is None
        with pytest.raises(ParameterError, match="declared twice"):
            a.declare_parameter('k', 2)
        with pytest.raises(ParameterError, match="expects int"):
            a.set_parameter('k', 'x')
        a.set_parameter('k', 4)
        assert a.get_parameter('k') == 4 and a.parameter_types()['k'] == 'int'
        got: list[str] = []
        b.create_subscription(String, topic, lambda m: got.append(m.data))
        pub = a.create_publisher(String, topic, 10)
        assert pub.topic_name == f'/t/{topic}'
        assert pub.wait_for_subscribers(1, 5)
        ticks = []
        a.create_timer(0.02, lambda: (ticks.append(1), pub.publish(String(data=str(len(ticks))))))
        end = time.monotonic() + 5
        while len(got) < 3 and time.monotonic() < end:
            a.spin_once(0.01)
            b.spin_once(0.01)
        assert got[:3] == ['1', '2', '3']
        # request_shutdown from another thread ends spin() promptly
        threading.Timer(0.2, b.request_shutdown).start()
        t0 = time.monotonic()
        b.spin(timeout_s=5)
        assert time.monotonic() - t0 < 1.0 and not b.ok()
        order = []
        a.on_shutdown(lambda: order.append('first added'))
        a.on_shutdown(lambda: order.append('last added'))
        a.shutdown()
        assert order == ['last added', 'first added']
        a.shutdown()  # idempotent
    finally:
        a.shutdown()
        b.shutdown()


def test_publisher_rejects_the_wrong_message_type():
    node = create_node('typed', argv=['prog'], handle_signals=False)
    try:
        pub = node.create_publisher('std_msgs/msg/String', unique('typed'))
        with pytest.raises(TypeError, match='std_msgs/msg/Float64'):
            pub.publish(msg_type('std_msgs/msg/Float64')(data=1.0))
    finally:
        node.shutdown()


# ---------------------------------------------------------------------------- the wire


def test_wire_names_types_userdata_and_ros_discovery_info(peer):
    """What a Jazzy host would see: rt/ topics, dds_ type names, typehash USER_DATA, and
    ros_discovery_info listing our node with its reader and writer gids."""
    from cyclonedds.builtin import (
        BuiltinDataReader,
        BuiltinTopicDcpsPublication,
        BuiltinTopicDcpsSubscription,
    )
    from cyclonedds.core import InstanceState, SampleState, ViewState
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.qos import Policy, Qos
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic

    from laser_ros.comm._dds_types import idl_type
    from laser_ros.comm.dds_backend import DISCOVERY_TYPE, domain_id_from_env
    from laser_ros.msgs import deserialize, rihs01

    topic = unique('wire')
    p = peer('hold', '--topic', topic, '--ros-args', '-r', '__ns:=/wire_ns')
    p.expect('READY')
    dp = DomainParticipant(domain_id_from_env())
    try:
        pubs = BuiltinDataReader(dp, BuiltinTopicDcpsPublication)
        subs = BuiltinDataReader(dp, BuiltinTopicDcpsSubscription)
        info = DataReader(
            dp,
            Topic(dp, 'ros_discovery_info', idl_type(DISCOVERY_TYPE)),
            qos=Qos(
                Policy.Reliability.Reliable(0),
                Policy.Durability.TransientLocal,
                Policy.History.KeepLast(100),
                Policy.DataRepresentation(use_cdrv0_representation=True),
            ),
        )
        mask = SampleState.Any | ViewState.Any | InstanceState.Any
        endpoints: dict[str, object] = {}
        nodes = []
        end = time.monotonic() + 10
        while time.monotonic() < end:
            for ep in pubs.take(N=100) + subs.take(N=100):
                endpoints[ep.topic_name] = ep
            from cyclonedds._clayer import ddspy_take

            for data, si in ddspy_take(info._ref, mask, 100):
                if si.valid_data:
                    nodes.append(deserialize(data, DISCOVERY_TYPE))
            found = [
                n for pe in nodes for n in pe.node_entities_info_seq if n.node_name == 'peer_hold'
            ]
            if (
                f'rt/wire_ns/{topic}' in endpoints
                and f'rt/wire_ns/{topic}_in' in endpoints
                and found
                and found[-1].reader_gid_seq
                and found[-1].writer_gid_seq
            ):
                break
            time.sleep(0.05)
        ep = endpoints[f'rt/wire_ns/{topic}']
        assert ep.type_name == 'std_msgs::msg::dds_::String_'
        assert ep.qos[Policy.Userdata].data == f'typehash={rihs01("std_msgs/msg/String")};'.encode()
        assert ep.qos[Policy.Reliability] == Policy.Reliability.Reliable(max_blocking_time=10**9)
        assert ep.qos[Policy.History] == Policy.History.KeepLast(10)
        assert ep.qos[Policy.Durability] == Policy.Durability.Volatile
        sub_ep = endpoints[f'rt/wire_ns/{topic}_in']
        node_info = found[-1]
        assert node_info.node_namespace == '/wire_ns'
        assert [bytes(g.data) for g in node_info.writer_gid_seq] == [ep.key.bytes]
        assert [bytes(g.data) for g in node_info.reader_gid_seq] == [sub_ep.key.bytes]
        assert bytes(ep.key.bytes[:12]) == bytes(nodes[-1].gid.data[:12])  # same participant
    finally:
        from cyclonedds.core import Entity

        Entity._entities.pop(dp._ref, None)
        dp._delete(dp._ref)
    assert p.stop() == 0
