"""The live Foxglove view: ``laser_live_view`` re-serves a run's topics over the
Foxglove WebSocket protocol (foxglove-sdk), as ``cdr`` channels with the ``ros2msg`` schemas of
our MCAP bags. A real WebSocket client on loopback reads serverInfo and advertise, subscribes,
and decodes the binary messageData frames with rosbags to exactly what a plain rclpy publisher
sent; ``laser-rollout --foxglove`` starts the node as a fourth process, and only then.

Everything binds to / talks over 127.0.0.1: the WebSocket server (host 127.0.0.1, port 0: any
free port), DDS (a private ROS_DOMAIN_ID, Cyclone's loopback config, Fast DDS's loopback-only
profile from tests/comm)."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from sim_bridge.tools.rollout import (
    BRIDGE_MODULE,
    LIVE_VIEW_MODULE,
    FOXGLOVE_PORT,
    RECORDER_MODULE,
    loopback_env,
    node_command,
    private_domain_id,
)

pytestmark = [pytest.mark.ros]

pytest.importorskip(
    'foxglove', reason="foxglove-sdk is not installed (pip install 'laser-ros[foxglove]')"
)
websockets_sync = pytest.importorskip('websockets.sync.client')

REPO = Path(__file__).resolve().parents[1]
FASTDDS_LOOPBACK = REPO / 'tests' / 'comm' / 'fastdds_loopback.xml'
# what the Foxglove app offers; foxglove-sdk's server picks foxglove.sdk.v1
SUBPROTOCOLS = ['foxglove.sdk.v1', 'foxglove.websocket.v1']
STEP_T = 'diagnostic_msgs/msg/DiagnosticArray'
EFFECTOR_T = 'geometry_msgs/msg/PointStamped'
CAMERA_T = 'sensor_msgs/msg/CompressedImage'


def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def child_env(salt: int) -> dict[str, str]:
    env = loopback_env(private_domain_id(os.getpid() + salt))
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(FASTDDS_LOOPBACK)  # Fast DDS: 127.0.0.1 only
    env['PYTHONPATH'] = str(REPO) + os.pathsep + env.get('PYTHONPATH', '')
    return env


def popen(cmd: list[str], env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen(
        cmd,
        env=env,
        cwd=REPO,
        text=True,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def first_line(
    p: subprocess.Popen, word: str, timeout: float, *, or_exit: bool = False
) -> str | None:
    """The rest of the first stdout line starting with ``word``; AssertionError on a timeout, and
    when the process exits first (None instead with ``or_exit``)."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    end = time.monotonic() + timeout
    seen = []
    while time.monotonic() < end:
        if sel.select(timeout=0.2):
            line = p.stdout.readline()
            if not line:
                if or_exit:
                    p.wait(10)
                    return None
                break
            seen.append(line.rstrip())
            if line.startswith(word + ' ') or line.rstrip() == word:
                return line[len(word) :].strip()
    p.kill()
    raise AssertionError(
        f'no {word!r} line; rc {p.poll()}; stdout: {seen}; stderr: {p.stderr.read()[-3000:]}'
    )


def stop(p: subprocess.Popen, timeout: float = 15.0) -> tuple[int, str, str]:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        out, err = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, err = p.communicate(timeout=5)
    return p.returncode, out, err


class Client:
    """A Foxglove WebSocket client: serverInfo, advertise, subscribe, messageData frames."""

    def __init__(self, url: str) -> None:
        # entered as a context manager (what websockets >= 17 asks; older ones accept it too)
        self._cm = websockets_sync.connect(
            url, subprotocols=SUBPROTOCOLS, open_timeout=10, max_size=None
        )
        self.ws = self._cm.__enter__()
        self.server_info: dict[str, Any] | None = None
        self.channels: dict[str, dict[str, Any]] = {}  # topic -> advertised channel
        self.subs: dict[int, str] = {}  # subscription id -> topic
        self.frames: list[tuple[str, int, bytes]] = []  # (topic, timestamp, payload)

    def poll(self, timeout: float) -> None:
        """Handle what arrives within ``timeout`` seconds."""
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            try:
                m = self.ws.recv(timeout=left)
            except TimeoutError:
                return
            if isinstance(m, str):
                j = json.loads(m)
                if j['op'] == 'serverInfo':
                    self.server_info = j
                elif j['op'] == 'advertise':
                    for c in j['channels']:
                        self.channels[c['topic']] = c
            else:
                assert m[0] == 0x01, f'unexpected binary opcode {m[0]}'
                sid, ts = struct.unpack_from('<IQ', m, 1)
                self.frames.append((self.subs[sid], ts, bytes(m[13:])))

    def until(self, cond, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not cond():
            assert time.monotonic() < end, f'timed out ({timeout} s) waiting for {what}'
            self.poll(0.1)

    def subscribe(self, *topics: str) -> None:
        subs = []
        for t in topics:
            sid = len(self.subs) + 1
            self.subs[sid] = t
            subs.append({'id': sid, 'channelId': self.channels[t]['id']})
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': subs}))

    def payloads(self, topic: str) -> list[tuple[int, bytes]]:
        return [(ts, data) for t, ts, data in self.frames if t == topic]

    def close(self) -> None:
        self._cm.__exit__(None, None, None)


# A plain rclpy publisher (no laser_ros): /sim/step, /sim/effector and the camera topic, one
# message of each every 50 ms, message k carrying k in its fields.
PUBLISHER = r'''
import sys, time
try:
    import rclpy
    from rclpy.qos import QoSProfile
    rclpy.init()
except Exception as e:  # noqa: BLE001
    print('NO_RCLPY', type(e).__name__, e, flush=True)
    sys.exit(77)
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import CompressedImage
node = rclpy.create_node('foxglove_test_publisher')
step = node.create_publisher(DiagnosticArray, '/sim/step', QoSProfile(depth=100))
eff = node.create_publisher(PointStamped, '/sim/effector', QoSProfile(depth=100))
cam = node.create_publisher(CompressedImage, '/sim/camera/image/compressed', QoSProfile(depth=10))
print('PUBLISHING', flush=True)
k = 0
try:
    while rclpy.ok():
        s = DiagnosticArray()
        s.header.stamp.sec, s.header.stamp.nanosec = k, 1000 * k
        s.header.frame_id = 'sim'
        s.status = [DiagnosticStatus(level=DiagnosticStatus.OK, name='test/step',
                                     message=f'step {k}',
                                     values=[KeyValue(key='k', value=str(k))])]
        step.publish(s)
        e = PointStamped()
        e.header.stamp.sec = k
        e.header.frame_id = 'world'
        e.point.x, e.point.y, e.point.z = 0.5 * k, -float(k), 1.0 / 3.0
        eff.publish(e)
        c = CompressedImage(format='jpeg', data=bytes([k % 256]) * 16)
        c.header.stamp.sec = k
        cam.publish(c)
        k += 1
        time.sleep(0.05)
except KeyboardInterrupt:
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
'''


# ------------------------------------------------------------------------------ cheap checks


def test_rollout_starts_the_foxglove_node_only_with_the_flag():
    from sim_bridge.bridge import bridge_node
    from sim_bridge.tools import live_view_node
    from sim_bridge.tools.rollout import _parse, plan

    def cmds(*argv: str) -> dict[str, list[str]]:
        return plan(_parse(['--episodes', '2', *argv]), 'ckpt', 'env-v0', '/tmp/bag')

    def params(cmd: list[str]) -> dict[str, str]:
        return dict(cmd[k + 1].split(':=', 1) for k in range(len(cmd) - 1) if cmd[k] == '-p')

    plain = cmds()
    assert list(plain) == ['recorder', 'policy', 'bridge']
    assert not any(LIVE_VIEW_MODULE in c for c in plain.values())
    assert params(plain['bridge'])['wait_for_subscribers'] == '2'
    assert 'extra_readers' not in params(plain['bridge'])
    assert plain['recorder'][:3] == [sys.executable, '-m', RECORDER_MODULE]

    for argv, port in (
        (['--foxglove'], FOXGLOVE_PORT),
        (['--foxglove', '0'], 0),
        (['--foxglove', '9000', '--seed', '3'], 9000),
    ):
        c = cmds(*argv)
        assert list(c) == ['recorder', 'foxglove', 'policy', 'bridge'], argv
        assert c['foxglove'][:3] == [sys.executable, '-m', LIVE_VIEW_MODULE]
        fp = params(c['foxglove'])
        assert fp == {'host': '127.0.0.1', 'port': str(port)}
        assert set(fp) <= set(live_view_node.PARAMETERS)
        bp = params(c['bridge'])
        assert c['bridge'][:3] == [sys.executable, '-m', BRIDGE_MODULE]
        # the bridge waits for the viewer too: it cannot stand in for the recorder
        assert bp['wait_for_subscribers'] == '3' and bp['extra_readers'] == '1'
        assert set(bp) <= set(bridge_node.PARAMETERS)
    with pytest.raises(SystemExit):
        _parse(['--foxglove', '70000'])

    import tomllib

    proj = tomllib.loads((REPO / 'pyproject.toml').read_text())['project']
    assert proj["scripts"]["laser_live_view"] == "sim_bridge.tools.live_view_node:main"
    # the former name, for one release: a notice, then the same node
    assert (
        proj["scripts"]["foxglove_bridge_node"] == "sim_bridge.tools.live_view_node:deprecated_main"
    )
    extras = proj['optional-dependencies']
    assert any(d.startswith('foxglove-sdk') for d in extras['foxglove'])
    assert any(d.startswith('foxglove-sdk') for d in extras['test'])


def test_channel_schemas_are_the_bag_schemas():
    """Per topic: encoding cdr, schema ros2msg named pkg/msg/Type, text = rosbags'
    generate_msgdef (what sim_bridge.bag writes into MCAP)."""
    from laser_ros.topics import TOPICS
    from sim_bridge.tools.live_view_node import schema_for

    ts = typestore()
    for t in {t.type_name for t in TOPICS.values()}:
        name, enc, data = schema_for(t)
        assert (name, enc) == (t, 'ros2msg')
        assert data.decode() == ts.generate_msgdef(t, ros_version=2)[0], t


def test_bad_port_or_busy_port_stops_startup_with_one_line():
    import socket

    env = child_env(7)
    with socket.socket() as s:  # a port in use (on loopback)
        s.bind(('127.0.0.1', 0))
        s.listen(1)
        busy = s.getsockname()[1]
        r = subprocess.run(
            node_command(LIVE_VIEW_MODULE, {'port': busy}),
            env=env,
            cwd=REPO,
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert r.returncode == 1, r.stdout + r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith('error:')]
    assert len(errors) == 1 and f'127.0.0.1:{busy}' in errors[0], r.stderr
    assert 'Traceback' not in r.stderr and 'FOXGLOVE' not in r.stdout


def test_former_name_prints_one_notice_then_runs_the_same_node():
    """``foxglove_bridge_node`` (the console script's former name) says once on stderr that it is
    deprecated, then is the live-view node itself: here its one-line refusal of a busy port."""
    import socket

    env = child_env(8)
    code = (
        'import sys; from sim_bridge.tools.live_view_node import deprecated_main; '
        'sys.exit(deprecated_main())'
    )
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen(1)
        busy = s.getsockname()[1]
        cmd = node_command(LIVE_VIEW_MODULE, {'port': busy})
        cmd[1:3] = ['-c', code]
        r = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 1, r.stdout + r.stderr
    lines = r.stderr.splitlines()
    notices = [ln for ln in lines if 'deprecated' in ln]
    assert len(notices) == 1 and lines[0] == notices[0], r.stderr
    assert 'foxglove_bridge_node' in notices[0] and 'laser_live_view' in notices[0]
    errors = [ln for ln in lines if ln.startswith('error:')]
    assert len(errors) == 1 and f'127.0.0.1:{busy}' in errors[0], r.stderr


# ------------------------------------------------------------------------------ live


@pytest.mark.rclpy
def test_live_topics_reach_a_websocket_client_as_ros2_cdr():
    """Node subprocess + plain rclpy publisher subprocess + WebSocket client on loopback."""
    from laser_ros.topics import OPTIONAL_TOPICS, TOPICS

    env = child_env(11)
    env['LASER_ROS_BACKEND'] = os.environ.get('LASER_ROS_BACKEND_UNDER_TEST', 'auto')
    node = popen(node_command(LIVE_VIEW_MODULE, {'port': 0, 'server_name': 'laser-test'}), env)
    pub = None
    client = None
    try:
        url = first_line(node, 'FOXGLOVE', 60)
        assert url.startswith('ws://127.0.0.1:') and not url.endswith(':0'), url
        client = Client(url)
        assert client.ws.subprotocol in SUBPROTOCOLS
        client.until(
            lambda: (
                client.server_info is not None
                and len(client.channels) == len(TOPICS) - len(OPTIONAL_TOPICS)
            ),
            10,
            'advertise',
        )
        assert client.server_info['name'] == 'laser-test'
        # every contract topic but the optional camera is advertised at once, as ROS 2 CDR
        assert set(client.channels) == set(TOPICS) - OPTIONAL_TOPICS
        ts = typestore()
        for topic, c in client.channels.items():
            typ = TOPICS[topic].type_name
            assert (c['encoding'], c['schemaEncoding'], c['schemaName']) == ('cdr', 'ros2msg', typ)
            assert c['schema'] == ts.generate_msgdef(typ, ros_version=2)[0], topic
        client.subscribe('/sim/step', '/sim/effector')

        pub = popen([sys.executable, '-c', PUBLISHER], env)
        if first_line(pub, 'PUBLISHING', 60, or_exit=True) is None:
            assert pub.returncode == 77, pub.stderr.read()[-3000:]
            pytest.skip('a plain rclpy that initialises is not available here')
        camera = '/sim/camera/image/compressed'
        client.until(lambda: camera in client.channels, 20, 'the camera channel (first frame)')
        assert client.channels[camera]['schemaName'] == CAMERA_T
        client.subscribe(camera)
        client.until(
            lambda: all(
                len(client.payloads(t)) >= 3 for t in ('/sim/step', '/sim/effector', camera)
            ),
            20,
            'messages',
        )
    finally:
        if client is not None:
            client.close()
        if pub is not None:
            stop(pub)
        rc, out, err = stop(node)
    assert rc == 0, err
    assert 'stopped:' in err and 'Traceback' not in err

    now = time.time_ns()
    ks: dict[str, list[int]] = {}
    for topic, typ in (('/sim/step', STEP_T), ('/sim/effector', EFFECTOR_T), (camera, CAMERA_T)):
        for stamp, data in client.payloads(topic):
            assert abs(now - stamp) < 120 * 10**9  # the receive time, ns since the epoch
            m = ts.deserialize_cdr(data, typ)
            k = m.header.stamp.sec
            ks.setdefault(topic, []).append(k)
            if typ == STEP_T:
                assert (m.header.stamp.nanosec, m.header.frame_id) == (1000 * k, 'sim')
                (s,) = m.status
                assert (s.name, s.message, s.level) == ('test/step', f'step {k}', 0)
                assert [(v.key, v.value) for v in s.values] == [('k', str(k))]
            elif typ == EFFECTOR_T:
                assert m.header.frame_id == 'world'
                assert (m.point.x, m.point.y, m.point.z) == (0.5 * k, -float(k), 1.0 / 3.0)
            else:
                assert m.format == 'jpeg' and bytes(m.data) == bytes([k % 256]) * 16
    for topic, seq in ks.items():
        assert seq == sorted(set(seq)), (topic, seq)  # in order, no duplicates


@pytest.mark.slow
# slow: more multi-process rollouts with kills; the policy-node kill and restart stays
@pytest.mark.slow
def test_rollout_with_foxglove_serves_the_bag_bytes_live(tmp_path):
    """A real `laser-rollout --foxglove 0` (small policy, 1 episode, realtime 20 ms): a client
    that connects when the live view is announced receives observation, action chunk and step
    messages whose bytes are those the recorder wrote into the bag; the rollout ends cleanly."""
    from mcap.reader import make_reader
    from support.nodes import write_policy

    policy = write_policy(tmp_path / 'policy')
    bag = tmp_path / 'bag'
    env = child_env(23)
    env['LASER_ROS_BACKEND'] = os.environ.get('LASER_ROS_BACKEND_UNDER_TEST', 'auto')
    ro = popen(
        [
            sys.executable,
            '-m',
            'sim_bridge.tools.rollout',
            '--checkpoint',
            str(policy),
            '--episodes',
            '1',
            '--control-period',
            '0.02',
            '--out',
            str(bag),
            '--foxglove',
            '0',
            '--timeout',
            '150',
            '--domain-id',
            env['ROS_DOMAIN_ID'],
        ],
        env,
    )
    topics = ('/laser/observation', '/laser/action_chunk', '/sim/step')
    client = None
    try:
        line = first_line(ro, '[foxglove] live view on', 90)
        client = Client(line.split()[0])
        client.until(lambda: set(topics) <= set(client.channels), 10, 'advertise')
        client.subscribe(*topics)
        from websockets.exceptions import ConnectionClosed

        try:  # until the rollout ends: the node stops and the server closes the connection
            client.until(lambda: ro.poll() is not None, 150, 'the rollout to end')
        except ConnectionClosed:
            pass
    finally:
        if client is not None:
            client.close()
        rc, out, err = stop(ro, 170)
    assert rc == 0, out + err
    assert 'stopped foxglove: exit status 0' in out
    with open(next(bag.glob('*.mcap')), 'rb') as f:
        recorded: dict[str, set[bytes]] = {}
        for _, ch, msg in make_reader(f).iter_messages(topics=list(topics)):
            recorded.setdefault(ch.topic, set()).add(bytes(msg.data))
    for t in topics:
        live = [d for _, d in client.payloads(t)]
        # 200 steps, one observation and one chunk of 5 actions per 5 steps: the client, subscribed
        # before the bridge starts, gets at least half (in practice all) of what was recorded
        assert len(live) >= len(recorded[t]) // 2 and len(recorded[t]) >= 40, (t, len(live))
        assert set(live) <= recorded[t], t
    obs = typestore().deserialize_cdr(
        client.payloads('/laser/observation')[0][1], 'sensor_msgs/msg/JointState'
    )
    assert len(obs.position) == 28
