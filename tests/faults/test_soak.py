"""Soak: laser_policy_node as a separate process on a private loopback domain answers
N observations in lockstep (default 20,000; LASER_SOAK_N=100000 for the long run) with bounded
memory, while 1% wrong-size observations interleaved among them get no answer and are counted on
/diagnostics (rejected_wrong_size).

    OMP_NUM_THREADS=1 pytest -m slow tests/faults/test_soak.py -s

Twice: on the DDS backend (in this process, whose harness can inject raw samples) and on rclpy
(node and test nodes real rclpy / Fast DDS: the run is the same function in a child process,
tests/faults/backend_child.py, since a process picks its backend once). Each prints one line
``SOAK {json}`` (n, answered, rss_warm_mib, rss_end_mib, latency p50/p99/max ms, wall s,
backend) for the README."""

from __future__ import annotations

import json
import math
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

# the helpers (and the DDS pin of this process, and the children's backend) of tests/test_nodes.py
from support.nodes import Harness, diag_values, ns, time_msg, write_policy

from faults.backend_child import rclpy_usable, run_on_backend
from laser_ros.comm import QoSProfile, msg_type
from sim_bridge.tools.rollout import POLICY_MODULE, private_domain_id

pytestmark = [pytest.mark.ros]

N = int(os.environ.get('LASER_SOAK_N', '20000'))
WARMUP = 1000  # valid observations answered before the first RSS sample
BAD_EVERY = 100  # every 100th observation has the wrong size (1%)
ANSWER_TIMEOUT_S = 5.0  # per observation; a miss counts as lost
MAX_LOST = 0  # lockstep over reliable loopback DDS: nothing may be lost
# RSS growth after warm-up (1000 answers): measured +0.1 MiB at 20k and +0.2 MiB at 100k
# observations (node RSS ~314 MiB, DDS backend, 2 CPU cores). 8 MiB (~2.5%) is 40x the noise seen,
# yet a steady leak fails it: one of ~440 B per observation at 20k, of ~85 B at 100k
# (LASER_SOAK_N=100000).
MAX_RSS_GROWTH_MIB = 8.0


def rss_mib(pid: int) -> float:
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f'no VmRSS for pid {pid}')


@pytest.mark.slow
def test_policy_node_soak_lockstep_bounded_memory(tmp_path):
    policy_dir = write_policy(tmp_path / 'small')
    h = Harness()
    try:
        _soak(h, policy_dir)
    finally:
        h.close()


@pytest.mark.slow
def test_policy_node_soak_lockstep_bounded_memory_rclpy(tmp_path):
    ok, why = rclpy_usable()
    if not ok:
        pytest.skip(f'needs a ROS 2 Jazzy rclpy that initialises; here: {why}')
    policy_dir = write_policy(tmp_path / 'small')
    summary = run_on_backend(
        'rclpy',
        'faults.test_soak',
        'soak_scenario',
        {'policy_dir': str(policy_dir)},
        domain=private_domain_id(os.getpid() + 11),
        timeout=120 + 0.02 * N,
    )
    assert summary['backend'] == 'rclpy' and summary['lost'] == 0, summary


def soak_scenario(policy_dir: str) -> dict[str, Any]:
    """The soak with this process's backend (run by backend_child.py)."""
    h = Harness(domain=int(os.environ['ROS_DOMAIN_ID']))
    try:
        return _soak(h, Path(policy_dir))
    finally:
        h.close()


def _soak(h: Harness, policy_dir: Path) -> dict[str, Any]:
    pol = h.start(
        'policy',
        POLICY_MODULE,
        {'checkpoint': str(policy_dir), 'seed': 3, 'diagnostics_period_s': 0.5},
    )
    node = h.node()
    JointState = msg_type('sensor_msgs/msg/JointState')
    obs_pub = node.create_publisher(JointState, '/laser/observation', QoSProfile(depth=10))
    state: dict[str, Any] = {'last': None, 'bad_chunks': 0, 'unexpected': 0, 'answered': 0}
    expected: set[int] = set()  # the stamp awaiting its answer (lockstep: one at a time)
    diag: dict[str, Any] = {'last': None}

    def on_chunk(m: Any) -> None:
        stamp = ns(m.header.stamp)
        if stamp not in expected:
            state['unexpected'] += 1  # e.g. an answer to a wrong-size observation
            return
        expected.discard(stamp)
        a = np.array([list(p.positions) for p in m.points], dtype=np.float64)
        if a.shape != (5, 5) or not np.isfinite(a).all() or np.abs(a).max() > 1.0:
            state['bad_chunks'] += 1
        state['answered'] += 1
        state['last'] = stamp

    def on_diag(m: Any) -> None:
        d = diag_values(m, 'laser_policy_node')
        if d:
            diag['last'] = d

    node.create_subscription(
        'trajectory_msgs/msg/JointTrajectory', '/laser/action_chunk', on_chunk, QoSProfile(depth=10)
    )
    node.create_subscription(
        'diagnostic_msgs/msg/DiagnosticArray', '/diagnostics', on_diag, QoSProfile(depth=10)
    )
    h.until(lambda: 'READY' in pol.stdout_lines, 60, 'the policy node')
    h.until(lambda: obs_pub.get_subscription_count() >= 1, 20, 'the policy node to subscribe')
    h.until(
        lambda: diag['last'] and diag['last']['action_chunk_subscribers'] == '1',
        10,
        'the policy node to see the chunk subscriber',
    )
    h.spin(0.3)

    rng = np.random.default_rng(0)
    base = rng.normal(size=(64, 29))
    msg = JointState()
    latencies = np.empty(N, dtype=np.float64)
    n_valid = n_bad = lost = 0
    rss_warm = None
    t0 = time.monotonic()
    for i in range(N):
        stamp = 1_000_000_000 + i * 50_000_000
        msg.header.stamp = time_msg(stamp)
        msg.header.frame_id = f'0:{stamp}'
        if i % BAD_EVERY == BAD_EVERY - 1:  # wrong size: no answer expected, no wait
            msg.position = base[i % 64, : 27 if (i // BAD_EVERY) % 2 else 29].tolist()
            obs_pub.publish(msg)
            n_bad += 1
            continue
        msg.position = (base[i % 64, :28] + 0.01 * (i % 97)).tolist()
        expected.add(stamp)
        t = time.perf_counter()
        obs_pub.publish(msg)
        end = t + ANSWER_TIMEOUT_S
        while stamp in expected and time.perf_counter() < end:
            node.spin_once(0.005)
        if stamp in expected:
            expected.discard(stamp)
            lost += 1
            latencies[n_valid] = math.nan
            assert pol.poll() is None, 'the policy node died\n' + h.dump()
        else:
            latencies[n_valid] = (time.perf_counter() - t) * 1e3
        n_valid += 1
        if n_valid == WARMUP:
            rss_warm = rss_mib(pol.pid)
    wall = time.monotonic() - t0
    h.spin(0.5)  # a late answer to a wrong-size one would land here
    assert rss_warm is not None
    rss_end = rss_mib(pol.pid)
    h.until(
        lambda: diag['last'] and int(diag['last']['rejected_wrong_size']) >= n_bad,
        10,
        f'{n_bad} wrong-size rejections on /diagnostics',
    )
    d = diag['last']
    lat = latencies[:n_valid]
    lat = lat[np.isfinite(lat)]
    summary = {
        'n': N,
        'valid': n_valid,
        'wrong_size': n_bad,
        'answered': state['answered'],
        'lost': lost,
        'rss_warm_mib': round(rss_warm, 1),
        'rss_end_mib': round(rss_end, 1),
        'latency_p50_ms': round(float(np.percentile(lat, 50)), 3),
        'latency_p99_ms': round(float(np.percentile(lat, 99)), 3),
        'latency_max_ms': round(float(lat.max()), 3),
        'wall_s': round(wall, 1),
        'backend': h.env['LASER_ROS_BACKEND'],
    }
    print('SOAK ' + json.dumps(summary))
    assert lost <= MAX_LOST and state['answered'] == n_valid - lost, summary
    assert state['bad_chunks'] == 0, 'every chunk finite and in [-1, 1]'
    assert state['unexpected'] == 0, 'a wrong-size observation was answered'
    assert d['rejected_wrong_size'] == str(n_bad), d
    assert int(d['chunks_published']) == n_valid and int(d['observations_received']) == N, d
    assert d['rejected_bad_action'] == '0' and d['rejected_malformed'] == '0', d
    # lockstep over reliable loopback: the sequence-number count must not invent a loss
    assert d['dropped_observations'] == ('0' if h.env['LASER_ROS_BACKEND'] == 'rclpy' else 'n/a'), d
    assert rss_end - rss_warm < MAX_RSS_GROWTH_MIB, summary
    assert pol.poll() is None
    pol.signal(signal.SIGINT)
    assert h.wait_exit(pol, 15) == 0
    assert 'Traceback' not in '\n'.join(pol.stderr_tail)
    return summary
