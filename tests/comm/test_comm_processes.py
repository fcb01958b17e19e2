"""Publisher and subscriber as separate processes over loopback DDS (and over rclpy where a
ROS 2 Jazzy rclpy initialises: the `backend` fixture runs each test on both)."""

from __future__ import annotations

import json
import signal
import textwrap

from comm_support import unique
import pytest

pytestmark = [pytest.mark.ros]


def test_entry_points_exchange_messages_with_remaps(spawn, backend):
    ns = '/' + unique('demo')
    listener = spawn(
        [
            '-m',
            'laser_ros.examples.listener',
            '--ros-args',
            '-r',
            f'__ns:={ns}',
            '-r',
            'chatter:=greetings',
            '-p',
            'count:=3',
        ],
        backend,
    )
    talker = spawn(
        [
            '-m',
            'laser_ros.examples.talker',
            '--ros-args',
            '-r',
            f'__ns:={ns}',
            '-r',
            '__node:=speaker',
            '-r',
            'speaker:chatter:=greetings',
            '-p',
            'rate_hz:=20.0',
            '-p',
            'text:=hi',
        ],
        backend,
    )
    assert listener.wait(20) == 0, listener.stderr
    assert len(listener.out) == 3 and all(ln.startswith('hi ') for ln in listener.out)
    assert f'on {ns}/greetings' in listener.stderr
    assert talker.stop(signal.SIGINT) == 0, talker.stderr
    assert 'published "hi' in talker.stderr and f'on {ns}/greetings' in talker.stderr
    assert f'[{ns[1:]}.speaker]' in talker.stderr  # node renamed by -r __node:=
    assert f'backend: {backend}' in talker.stderr


def test_unremapped_subscriber_hears_nothing(peer, backend):
    topic = unique('plain')
    sub = peer(
        'sub',
        '--topic',
        'other',
        '--timeout',
        '1.5',
        '--ros-args',
        '-r',
        f'other:={topic}_elsewhere',
        backend=backend,
    )
    sub.expect('READY')
    pub = peer('pub', '--topic', topic, '--count', '5', backend=backend)
    assert pub.wait(15) == 0, pub.stderr
    stats = json.loads(sub.expect('STATS'))
    assert stats['received'] == 0
    assert sub.lines('TOPIC') == [f'/{topic}_elsewhere']
    assert sub.wait() == 0


def test_reliable_burst_delivers_everything_in_order(peer, backend):
    topic = unique('burst')
    n = 1000
    sub = peer(
        'sub',
        '--type',
        'std_msgs/msg/Float32MultiArray',
        '--topic',
        topic,
        '--keep-all',
        '--count',
        str(n),
        '--timeout',
        '30',
        backend=backend,
    )
    sub.expect('READY')
    pub = peer(
        'pub',
        '--type',
        'std_msgs/msg/Float32MultiArray',
        '--topic',
        topic,
        '--keep-all',
        '--count',
        str(n),
        '--wait-subs',
        '1',
        backend=backend,
    )
    assert pub.wait(30) == 0, pub.stderr
    sub.expect('STATS', 30)
    assert sub.wait() == 0, sub.stderr
    assert [int(v) for v in sub.lines('MSG')] == list(range(n))


def test_keep_last_drops_as_configured(peer, backend):
    topic = unique('keeplast')
    sub = peer(
        'sub',
        '--type',
        'std_msgs/msg/Float32MultiArray',
        '--topic',
        topic,
        '--depth',
        '5',
        '--hold-until-stdin',
        '--timeout',
        '1.5',
        backend=backend,
    )
    sub.expect('READY')
    pub = peer(
        'pub',
        '--type',
        'std_msgs/msg/Float32MultiArray',
        '--topic',
        topic,
        '--depth',
        '50',
        '--count',
        '50',
        '--wait-subs',
        '1',
        backend=backend,
    )
    assert pub.wait(20) == 0, pub.stderr
    sub.send('go')  # only now does the subscriber take: its keep-last 5 history kept 45..49
    sub.expect('STATS')
    assert [int(v) for v in sub.lines('MSG')] == [45, 46, 47, 48, 49]
    assert sub.wait() == 0


def test_transient_local_late_joiner_gets_last_samples(peer, backend):
    topic = unique('latched')
    pub = peer(
        'pub',
        '--topic',
        topic,
        '--transient-local',
        '--depth',
        '3',
        '--count',
        '5',
        '--hold',
        backend=backend,
    )
    pub.expect('PUBLISHED')
    sub = peer(
        'sub',
        '--topic',
        topic,
        '--transient-local',
        '--depth',
        '3',
        '--count',
        '3',
        '--timeout',
        '10',
        backend=backend,
    )
    stats = json.loads(sub.expect('STATS', 15))
    assert sub.lines('MSG') == ['"2"', '"3"', '"4"']
    if backend == 'dds':
        assert stats['publishers_qos'] == ['reliable, transient-local, keep-last 3']
    else:  # history depth is not part of DDS discovery: Fast DDS does not announce it
        assert stats['publishers_qos'][0].startswith('reliable, transient-local')
    assert sub.wait() == 0
    assert pub.stop() == 0
    assert 'CLEANUP' in pub.out and 'AFTER_SPIN' in pub.out


def test_best_effort_subscriber_gets_reliable_publisher(peer, backend):
    topic = unique('be')
    sub = peer(
        'sub',
        '--topic',
        topic,
        '--best-effort',
        '--count',
        '3',
        '--timeout',
        '30',
        '--wait-pubs',
        '1',
        backend=backend,
    )
    sub.expect('READY')
    pub = peer(
        'pub',
        '--topic',
        topic,
        '--count',
        '3',
        '--wait-subs',
        '1',
        '--go-on-stdin',
        '--hold',
        backend=backend,
    )
    # Both ends matched before the first sample: a best-effort reader drops what a writer sends
    # before the reader's side of the match (the old fixed 1 s wait was a guess at that).
    # And the writer stays until the reader has them all: when a writer leaves, Fast DDS drops
    # the samples its best-effort reader received but had not yet handed over (seen here under
    # load: only "0" arrived of 3, with both ends matched, when the publisher exited at once).
    sub.expect('MATCHED', 30)
    pub.send('go')
    pub.expect('PUBLISHED', 30)
    sub.expect('STATS', 40)
    assert sub.lines('MSG') == ['"0"', '"1"', '"2"']
    assert pub.stop() == 0, pub.stderr


def test_malformed_samples_and_raising_callback_are_logged_and_skipped(peer, backend):
    topic = unique('junk')
    sub = peer(
        'sub',
        '--topic',
        topic,
        '--raise-on',
        'boom',
        '--until',
        'ok2',
        '--timeout',
        '15',
        backend=backend,
    )
    sub.expect('READY')
    junk = peer('junk', '--topic', topic, backend=backend)
    assert junk.wait(20) == 0, junk.stderr
    stats = json.loads(sub.expect('STATS', 15))
    assert sub.wait() == 0, sub.stderr
    got = sub.lines('MSG')
    assert got[0] == '"ok1"' and got[-1] == '"ok2"' and '"boom"' in got
    assert stats['callback_errors'] == 1
    err = sub.stderr.splitlines()
    raised = [ln for ln in err if 'callback raised RuntimeError' in ln]
    assert len(raised) == 1 and '[ERROR]' in raised[0] and topic in raised[0]
    assert 'Traceback' not in sub.stderr
    if backend == 'dds':
        assert got == ['"ok1"', '"boom"', '"ok2"']
        # the truncated sample never leaves the writer: Cyclone validates it
        assert junk.lines('REJECTED')
        # the non-UTF-8 one passes DDS and fails to decode: one line, skipped
        assert stats['malformed'] == 1
        bad = [ln for ln in err if 'malformed sample' in ln]
        assert len(bad) == 1 and '[WARN]' in bad[0] and 'std_msgs/msg/String' in bad[0]
    # rclpy decodes non-UTF-8 with replacement characters; a truncated sample that rmw cannot
    # deserialise raises in the executor, which logs one line and goes on


def test_raw_subscription_gets_cdr_bytes_with_header(peer, backend):
    topic = unique('raw')
    # generous budgets: they only matter when discovery is slow (a loaded CI machine)
    sub = peer('sub', '--topic', topic, '--raw', '--count', '2', '--timeout', '30', backend=backend)
    sub.expect('READY')
    pub = peer('pub', '--topic', topic, '--count', '2', '--wait-subs', '1', backend=backend)
    assert pub.wait(40) == 0, pub.stderr
    sub.expect('STATS', 40)
    raws = [json.loads(x) for x in sub.lines('RAW')]
    assert len(raws) == 2
    from laser_ros.msgs import deserialize

    assert [deserialize(bytes.fromhex(r['hex']), 'std_msgs/msg/String').data for r in raws] == [
        '0',
        '1',
    ]
    assert all(bytes.fromhex(r['hex'])[:4] == b'\x00\x01\x00\x00' for r in raws)
    assert all(r['recv_ns'] > 1e18 for r in raws)


def test_sigterm_and_sigint_end_spin_and_run_cleanup(peer, backend):
    for sig in (signal.SIGTERM, signal.SIGINT):
        p = peer('hold', '--topic', unique('hold'), backend=backend)
        p.expect('READY')
        assert p.stop(sig) == 0, p.stderr
        assert 'CLEANUP' in p.out and any(ln.startswith('AFTER_SPIN') for ln in p.out)
        assert 'Traceback' not in p.stderr


def test_parameters_from_file_and_command_line(peer, backend, tmp_path):
    f1 = tmp_path / 'a.yaml'
    f1.write_text(
        textwrap.dedent("""\
        /**:
          ros__parameters:
            label: from_wildcard
            steps: 7
            unrelated_for_other_nodes: 1
        /robot/peer_params:
          ros__parameters:
            rate_hz: 25
            gains: [0.5, 1.5]
            nested:
              value: 4
        """)
    )
    f2 = tmp_path / 'b.yaml'
    f2.write_text(
        textwrap.dedent("""\
        robot:
          peer_params:
            ros__parameters:
              enabled: true
              steps: 8
        """)
    )
    p = peer(
        'params',
        'extra1',
        '--ros-args',
        '-r',
        '__ns:=/robot',
        '--params-file',
        str(f1),
        '--',
        'extra2',
        '--ros-args',
        '--params-file',
        str(f2),
        '-p',
        'steps:=9',
        '-p',
        'peer_params:label:=cli',
        '-p',
        'names:=[a, b]',
        '--log-level',
        'warn',
        backend=backend,
    )
    out = json.loads(p.expect('PARAMS'))
    assert p.wait() == 0, p.stderr
    assert out['name'] == '/robot/peer_params'
    assert out['non_ros_args'] == ['params', 'extra1', 'extra2']
    assert out['values'] == {
        'rate_hz': 25.0,
        'label': 'cli',
        'steps': 9,
        'enabled': True,
        'gains': [0.5, 1.5],
        'names': ['a', 'b'],
        'nested.value': 4,
    }
    assert isinstance(out['values']['rate_hz'], float)


def test_bad_parameters_give_one_line_errors(peer, backend, tmp_path):
    bad_file = tmp_path / 'bad.yaml'
    bad_file.write_text('peer_params:\n  ros__parameters:\n    steps: many\n')
    cases = [
        (['-p', 'rate_hz:=fast'], ["'rate_hz'", 'double', "'fast'"]),
        (['-p', 'gains:=[1, x]'], ["'gains'", 'double[]']),
        (['-p', 'no_such_param:=1'], ["'no_such_param'", 'unknown', 'rate_hz (double)']),
        (['--params-file', str(bad_file)], ["'steps'", 'int', 'bad.yaml']),
        (['-r', 'broken'], ['-r', ':=']),
        (['--no-such-flag'], ['--no-such-flag']),
    ]
    procs = [(peer('params', '--ros-args', *args, backend=backend), words) for args, words in cases]
    for p, words in procs:
        assert p.wait() == 1
        lines = [ln for ln in p.stderr.splitlines() if not ln.startswith('[INFO]')]
        assert len(lines) == 1, p.stderr
        assert lines[0].startswith('error: ')
        for w in words:
            assert w in lines[0], (w, lines[0])


# ---------------------------------------------------------------- across backends (needs rclpy)


# slow: our DDS backend and real rclpy in two processes; each backend's process tests stay
@pytest.mark.slow
def test_dds_backend_and_real_rclpy_interoperate(peer):
    """Our Cyclone DDS backend and a real ROS 2 rclpy node (Jazzy's default RMW) exchange
    messages both ways: the DDS backend speaks the ROS 2 wire format."""
    from comm_support import require_rclpy

    require_rclpy()
    for pub_b, sub_b, type_name in (
        ('dds', 'rclpy', 'sensor_msgs/msg/JointState'),
        ('rclpy', 'dds', 'sensor_msgs/msg/JointState'),
        ('dds', 'rclpy', 'std_msgs/msg/Float32MultiArray'),
    ):
        topic = unique('x')
        sub = peer(
            'sub',
            '--type',
            type_name,
            '--topic',
            topic,
            '--count',
            '5',
            '--timeout',
            '20',
            backend=sub_b,
        )
        sub.expect('READY')
        pub = peer(
            'pub',
            '--type',
            type_name,
            '--topic',
            topic,
            '--count',
            '5',
            '--wait-subs',
            '1',
            backend=pub_b,
        )
        assert pub.wait(30) == 0, pub.stderr
        sub.expect('STATS', 30)
        assert sub.wait() == 0, sub.stderr
        assert [int(v) for v in sub.lines('MSG')] == [0, 1, 2, 3, 4], (pub_b, sub_b, type_name)


def test_rclpy_lists_dds_backend_nodes(peer, spawn):
    """`ros2 node list` works from ros_discovery_info: a real rclpy sees our DDS node."""
    from comm_support import require_rclpy

    require_rclpy()
    hold = peer(
        'hold',
        '--topic',
        unique('graph'),
        '--ros-args',
        '-r',
        '__ns:=/graph_ns',
        '-r',
        '__node:=listed',
    )
    hold.expect('READY')
    code = textwrap.dedent("""\
        import time, rclpy
        from rclpy.node import Node
        rclpy.init()
        n = Node('observer')
        end = time.time() + 15
        while time.time() < end:
            names = n.get_node_names_and_namespaces()
            if ('listed', '/graph_ns') in names:
                break
            rclpy.spin_once(n, timeout_sec=0.1)
        print('NODES', sorted(names), flush=True)
        n.destroy_node()
        rclpy.shutdown()
        """)
    obs = spawn(['-c', code], 'rclpy')
    assert "('listed', '/graph_ns')" in obs.expect('NODES', 30)
    assert hold.stop() == 0
