"""Round-trip latency between two processes over laser_ros.comm (not a test).

One process pings a 40-float std_msgs/Float32MultiArray on /bench/ping, the other echoes it
on /bench/pong; the pinger waits for each echo before sending the next. Prints JSON with the
round-trip p50/p99/max (microseconds) over N messages (after a warm-up).

    .venv/bin/python benchmarks/bench_latency.py            # DDS backend, 10000 messages
    .venv/bin/python benchmarks/bench_latency.py -n 2000 --backend dds

Loopback only: without CYCLONEDDS_URI the DDS backend configures 127.0.0.1, no multicast.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import subprocess
import sys
import time

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), '..')))

QOS_DEPTH = 10


def pong(count: int) -> None:
    from laser_ros.comm import QoSProfile, create_node, msg_type

    F = msg_type('std_msgs/msg/Float32MultiArray')
    node = create_node('bench_pong', argv=['bench_pong'])
    pub = node.create_publisher(F, '/bench/pong', QoSProfile(depth=QOS_DEPTH))
    seen = [0]

    def echo(msg) -> None:
        pub.publish(msg)
        seen[0] += 1
        if seen[0] >= count:
            node.request_shutdown()

    node.create_subscription(F, '/bench/ping', echo, QoSProfile(depth=QOS_DEPTH))
    print('READY', flush=True)
    node.spin(timeout_s=600)
    node.shutdown()


def ping(n: int, warmup: int, backend: str) -> dict:
    env = dict(os.environ, LASER_ROS_BACKEND=backend)
    env.setdefault('ROS_DOMAIN_ID', str(random.randint(100, 200)))
    os.environ.update(LASER_ROS_BACKEND=backend, ROS_DOMAIN_ID=env['ROS_DOMAIN_ID'])
    child = subprocess.Popen(
        [sys.executable, __file__, '--role', 'pong', '-n', str(n + warmup)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        assert child.stdout is not None
        if child.stdout.readline().strip() != 'READY':
            raise RuntimeError('pong process failed to start')
        from laser_ros.comm import QoSProfile, backend_name, create_node, msg_type

        F = msg_type('std_msgs/msg/Float32MultiArray')
        node = create_node('bench_ping', argv=['bench_ping'])
        pub = node.create_publisher(F, '/bench/ping', QoSProfile(depth=QOS_DEPTH))
        got = [0]
        node.create_subscription(
            F, '/bench/pong', lambda m: got.__setitem__(0, got[0] + 1), QoSProfile(depth=QOS_DEPTH)
        )
        if not pub.wait_for_subscribers(1, 20):
            raise RuntimeError('no subscriber on /bench/ping')
        time.sleep(0.5)  # let both sides finish matching
        payload = [float(i) for i in range(40)]
        rtts: list[int] = []
        for i in range(n + warmup):
            msg = F(data=payload)
            want = got[0] + 1
            t0 = time.perf_counter_ns()
            pub.publish(msg)
            while got[0] < want:
                node.spin_once(1.0)
                if time.perf_counter_ns() - t0 > 5e9:
                    raise RuntimeError(f'no echo for message {i}')
            if i >= warmup:
                rtts.append(time.perf_counter_ns() - t0)
        name = backend_name()
        node.shutdown()
    finally:
        try:
            child.wait(10)
        except subprocess.TimeoutExpired:
            child.kill()
    rtts.sort()

    def pct(p: float) -> float:
        return round(rtts[min(len(rtts) - 1, int(p * len(rtts)))] / 1000, 1)

    try:
        from importlib.metadata import version

        cdds = version('cyclonedds')
    except Exception:  # noqa: BLE001
        cdds = '?'
    return {
        'benchmark': 'round trip, 2 processes, std_msgs/Float32MultiArray (40 float32)',
        'backend': name,
        'messages': len(rtts),
        'warmup': warmup,
        'qos': f'reliable, volatile, keep-last {QOS_DEPTH}',
        'p50_us': pct(0.50),
        'p99_us': pct(0.99),
        'max_us': round(rtts[-1] / 1000, 1),
        'mean_us': round(sum(rtts) / len(rtts) / 1000, 1),
        'min_us': round(rtts[0] / 1000, 1),
        'python': platform.python_version(),
        'cyclonedds': cdds,
        'cpus': os.cpu_count(),
        'machine': platform.machine(),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('-n', type=int, default=10_000, help='messages measured (default 10000)')
    ap.add_argument('--warmup', type=int, default=200)
    ap.add_argument('--backend', default='dds', choices=['dds', 'rclpy', 'auto'])
    ap.add_argument('--role', default='ping', choices=['ping', 'pong'], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == 'pong':
        pong(a.n)
        return
    print(json.dumps(ping(a.n, a.warmup, a.backend), indent=2))


if __name__ == '__main__':
    main()
