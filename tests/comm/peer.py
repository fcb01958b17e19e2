"""A test peer process for laser_ros.comm (run by the tests as a separate process).

    python tests/comm/peer.py MODE [options] [--ros-args ...]

Talks to the test over stdout lines: READY, MSG <value>, PUBLISHED <n>, REJECTED, PARAMS
<json>, STATS <json>, CLEANUP (on_shutdown hook ran), AFTER_SPIN (spin() returned).
Backend from LASER_ROS_BACKEND; node code below never imports a backend.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), '..', '..')))

from laser_ros.comm import (
    KEEP_ALL,
    QoSProfile,
    create_node,
    msg_type,
    parse_ros_args,
)


def say(*parts: object) -> None:
    print(*parts, flush=True)


def qos_of(a: argparse.Namespace) -> QoSProfile:
    return QoSProfile(
        depth=a.depth,
        reliability='best_effort' if a.best_effort else 'reliable',
        durability='transient_local' if a.transient_local else 'volatile',
        history=KEEP_ALL if a.keep_all else 'keep_last',
    )


def make_msg(type_name: str, i: int, text: str | None = None):
    cls = msg_type(type_name)
    if type_name.endswith('/String'):
        return cls(data=text if text is not None else str(i))
    if type_name.endswith('MultiArray'):
        return cls(data=[float(i)] * 40)
    if type_name.endswith('/Float64'):
        return cls(data=float(i))
    if type_name.endswith('/JointState'):
        m = cls(name=['a', 'b', 'c'], position=[float(i), 0.5, -1.0], effort=[2.0])
        m.header.stamp.sec = i
        m.header.frame_id = f'0:{i}'
        return m
    raise ValueError(type_name)


def value_of(msg) -> object:
    if hasattr(msg, 'position'):  # JointState: check every field made the trip
        assert list(msg.name) == ['a', 'b', 'c'] and list(msg.effort) == [2.0]
        assert msg.header.frame_id == f'0:{msg.header.stamp.sec}'
        return int(msg.position[0])
    d = msg.data
    if isinstance(d, str):
        return d
    try:
        return int(d[0])
    except TypeError:
        return float(d)


def hook(node) -> None:
    node.on_shutdown(lambda: say('CLEANUP'))


def stdin_flag() -> threading.Event:
    """Set when the test writes a line to our stdin."""
    ev = threading.Event()

    def wait() -> None:
        sys.stdin.readline()
        ev.set()

    threading.Thread(target=wait, daemon=True).start()
    return ev


def mode_sub(a: argparse.Namespace) -> None:
    node = create_node('peer_sub')
    hook(node)
    got: list[object] = []

    def on_msg(msg) -> None:
        v = value_of(msg)
        got.append(v)
        say('MSG', json.dumps(v))
        if a.raise_on is not None and v == a.raise_on:
            raise RuntimeError(f'callback asked to fail on {v!r}')
        if (a.count and len(got) >= a.count) or (a.until is not None and v == a.until):
            node.request_shutdown()

    def on_raw(data: bytes, info) -> None:
        got.append(len(data))
        say(
            'RAW',
            json.dumps({'hex': data.hex(), 'recv_ns': info.recv_ns, 'source_ns': info.source_ns}),
        )
        if a.count and len(got) >= a.count:
            node.request_shutdown()

    sub = node.create_subscription(
        a.type, a.topic, on_raw if a.raw else on_msg, qos_of(a), raw=a.raw
    )
    say('TOPIC', sub.topic_name)
    if a.hold_until_stdin:
        go = stdin_flag()
        say('READY')
        go.wait(30)  # not spinning: samples pile up in the reader's history
    else:
        say('READY')
    if a.wait_pubs:
        # the reader's own match (rmw's matched-publisher count), which a best-effort reader
        # needs before any sample: the writer sees the match first
        say('MATCHED' if sub.wait_for_publishers(a.wait_pubs, timeout_s=20) else 'NO_PUBLISHER')
    node.spin(timeout_s=a.timeout)
    say(
        'STATS',
        json.dumps(
            {
                'received': len(got),
                'malformed': sub.malformed,
                'callback_errors': sub.callback_errors,
                'publishers_qos': [q.describe() for q in sub.offered_qos_profiles()],
            }
        ),
    )
    say('AFTER_SPIN')
    node.shutdown()


def mode_pub(a: argparse.Namespace) -> None:
    node = create_node('peer_pub')
    hook(node)
    pub = node.create_publisher(a.type, a.topic, qos_of(a))
    say('TOPIC', pub.topic_name)
    if a.wait_subs and not pub.wait_for_subscribers(a.wait_subs, timeout_s=10):
        say('NO_SUBSCRIBER')
    if a.go_on_stdin:
        # the test says when: after the subscriber reported its own match (sub --wait-pubs)
        stdin_flag().wait(30)
    elif a.wait_subs:
        # let the subscriber side finish matching too: a publisher sees the match before the
        # subscriber does, and a best-effort reader misses what is sent in between (0.2 s lost
        # all 3 samples once in a CI run over rclpy/Fast DDS; none lost after 1 s)
        time.sleep(1.0)
    for i in range(a.count):
        pub.publish(make_msg(a.type, i))
    if a.wait_subs:
        pub.wait_for_acks(10.0)
    say('PUBLISHED', a.count)
    if a.hold:
        node.spin()
        say('AFTER_SPIN')
    node.shutdown()


def mode_junk(a: argparse.Namespace) -> None:
    node = create_node('peer_junk')
    pub = node.create_publisher('std_msgs/msg/String', a.topic)
    other = node.create_publisher('std_msgs/msg/Float64', a.topic + '_other')
    pub.wait_for_subscribers(1, timeout_s=10)
    time.sleep(0.2)
    String = msg_type('std_msgs/msg/String')
    pub.publish(String(data='ok1'))
    # a well-formed CDR string whose bytes are not UTF-8: passes DDS, fails to decode
    pub.publish_raw(b'\x00\x01\x00\x00\x03\x00\x00\x00\xff\xfe\x00\x00')
    # a truncated sample: length field says 255 bytes, none follow
    try:
        pub.publish_raw(b'\x00\x01\x00\x00\xff\x00\x00\x00')
        say('SENT_TRUNCATED')
    except Exception as e:  # noqa: BLE001
        say('REJECTED', type(e).__name__)
    other.publish(make_msg('std_msgs/msg/Float64', 1))
    pub.publish(String(data='boom'))
    pub.publish(String(data='ok2'))
    pub.wait_for_acks(5.0)
    say('PUBLISHED', 5)
    node.shutdown()


def mode_params(a: argparse.Namespace) -> None:
    node = create_node('peer_params')
    vals = {
        'rate_hz': node.declare_parameter('rate_hz', 10.0, float, 'a double'),
        'label': node.declare_parameter('label', 'none', str),
        'steps': node.declare_parameter('steps', 3, int),
        'enabled': node.declare_parameter('enabled', False, bool),
        'gains': node.declare_parameter('gains', [1.0, 2.0], list[float]),
        'names': node.declare_parameter('names', [], 'string[]'),
        'nested.value': node.declare_parameter('nested.value', 0, int),
    }
    node.check_parameters()
    say(
        'PARAMS',
        json.dumps(
            {
                'values': vals,
                'name': node.fully_qualified_name,
                'non_ros_args': node.non_ros_args[1:],
            }
        ),
    )
    node.shutdown()


def mode_hold(a: argparse.Namespace) -> None:
    """A node with a publisher and a subscription that spins until a signal."""
    node = create_node('peer_hold')
    hook(node)
    pub = node.create_publisher('std_msgs/msg/String', a.topic)
    node.create_subscription('std_msgs/msg/String', a.topic + '_in', lambda m: None)
    ticks = [0]

    def tick() -> None:
        ticks[0] += 1
        if ticks[0] == 1:
            say('READY')
        pub.publish(make_msg('std_msgs/msg/String', ticks[0]))

    node.create_timer(0.05, tick)
    node.spin()
    say('AFTER_SPIN', ticks[0])
    node.shutdown()


def main() -> None:
    argv = parse_ros_args(sys.argv).non_ros_args
    ap = argparse.ArgumentParser()
    ap.add_argument('mode', choices=['sub', 'pub', 'junk', 'params', 'hold'])
    ap.add_argument('--type', default='std_msgs/msg/String')
    ap.add_argument('--topic', default='chatter')
    ap.add_argument('--depth', type=int, default=10)
    ap.add_argument('--keep-all', action='store_true')
    ap.add_argument('--best-effort', action='store_true')
    ap.add_argument('--transient-local', action='store_true')
    ap.add_argument('--raw', action='store_true')
    ap.add_argument('--count', type=int, default=0)
    ap.add_argument('--timeout', type=float, default=None)
    ap.add_argument('--hold-until-stdin', action='store_true')
    ap.add_argument('--raise-on', default=None)
    ap.add_argument('--until', default=None, help='stop after this value')
    ap.add_argument('--wait-subs', type=int, default=0)
    ap.add_argument('--wait-pubs', type=int, default=0, help='sub: report MATCHED once matched')
    ap.add_argument('--go-on-stdin', action='store_true', help='pub: publish after a stdin line')
    ap.add_argument('--hold', action='store_true')
    ap.add_argument('extra', nargs='*')
    a = ap.parse_args(argv[1:])
    {'sub': mode_sub, 'pub': mode_pub, 'junk': mode_junk, 'params': mode_params, 'hold': mode_hold}[
        a.mode
    ](a)


if __name__ == '__main__':
    main()
