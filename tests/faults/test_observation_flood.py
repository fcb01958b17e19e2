"""A flood of observations: a publisher sends 5,000 observations to a
``laser_policy_node`` process as fast as it can, far faster than the node answers. The reliable
keep-last 10 queues overwrite most of them before the node takes them; every one is accounted for
on /diagnostics, memory stays bounded, and the node answers in lockstep again afterwards.

Accounting (rclpy backend, the default): ``observations_received + dropped_observations == sent``
exactly, ``dropped_observations`` counted from the gaps in the publisher's sequence numbers
(``SequenceGaps`` in laser_ros/comm/node.py; rmw_fastrtps gives them in the message info), and
``chunks_published + rejected_inputs == observations_received``. The base is the first sample the
node received from this publisher: the flood is preceded by lockstep observations, as a robot's
would be. On the DDS backend Cyclone's sample info has no sequence number (and measured: no
SAMPLE_LOST status for keep-last overwrites), so ``dropped_observations`` is ``n/a`` there and the
test checks the bounds it can (received <= sent; every received one answered or rejected).

The test nodes of a scenario run in a child process (tests/faults/backend_child.py) on the backend
under test; the pytest process itself is pinned to DDS."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from support.nodes import Harness, diag_values, ns, time_msg, write_policy

from faults.backend_child import rclpy_usable, run_on_backend

pytestmark = [pytest.mark.ros]

N_FLOOD = 5000
# every 100th observation of the flood has the wrong size, the last one included: the newest ones
# always reach the node (the keep-last queues keep them), so at least one rejection is seen
BAD_EVERY = 100
assert N_FLOOD % BAD_EVERY == 0
LOCKSTEP = 20  # observations answered one at a time before and after the flood
# Node RSS growth across the flood. Measured +0.0 to +0.3 MiB (node ~314 MiB on DDS, ~341 MiB on
# rclpy; 2 cores): the queues are keep-last 10, so a flood cannot pile up. 16 MiB is 50x that; a
# node that buffered the flood (5,000 x ~0.5 KiB decoded) or leaked per sample would still pass it
# only if it kept less than ~3 KiB a sample, so the flood size is also asserted through the
# counters.
MAX_RSS_GROWTH_MIB = 16.0


def rss_mib(pid: int) -> float:
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024.0
    raise AssertionError(f'no VmRSS for pid {pid}')


# ---------------------------------------------------------------------------- the scenario (child)


def flood_scenario(policy_dir: str, n: int = N_FLOOD) -> dict[str, Any]:
    h = Harness(domain=int(os.environ['ROS_DOMAIN_ID']))
    try:
        return _flood(h, Path(policy_dir), n)
    finally:
        h.close()


def _flood(h: Harness, policy_dir: Path, n: int) -> dict[str, Any]:
    from laser_ros import topics
    from laser_ros.comm import QoSProfile, msg_type
    from laser_ros.topics import TOPICS
    from sim_bridge.tools.rollout import POLICY_MODULE

    pol = h.start(
        'policy',
        POLICY_MODULE,
        {'checkpoint': str(policy_dir), 'seed': 3, 'diagnostics_period_s': 0.2},
    )
    node = h.node()
    JointState = msg_type('sensor_msgs/msg/JointState')
    # the bridge's QoS (docs/topics.md): reliable, volatile, keep-last 10
    obs_pub = node.create_publisher(
        JointState, '/laser/observation', TOPICS[topics.OBSERVATION].qos
    )
    answered: set[int] = set()
    diag: dict[str, Any] = {'last': None}

    def on_diag(m: Any) -> None:
        d = diag_values(m, 'laser_policy_node')
        if d:
            diag['last'] = d

    node.create_subscription(
        'trajectory_msgs/msg/JointTrajectory',
        '/laser/action_chunk',
        lambda m: answered.add(ns(m.header.stamp)),
        QoSProfile(depth=1000),
    )
    node.create_subscription(
        'diagnostic_msgs/msg/DiagnosticArray', '/diagnostics', on_diag, QoSProfile(depth=10)
    )
    h.until(lambda: 'READY' in pol.stdout_lines, 90, 'the policy node')
    h.until(lambda: obs_pub.get_subscription_count() >= 1, 30, 'the policy node to subscribe')
    h.until(
        lambda: diag['last'] and diag['last']['action_chunk_subscribers'] == '1',
        20,
        'the policy node to see the chunk subscriber',
    )
    h.spin(0.3)
    rng = np.random.default_rng(0)
    base = rng.normal(size=(64, 28))
    msg = JointState()
    sent = {'n': 0, 'bad': 0}

    def publish(stamp: int, values: Any) -> None:
        msg.header.stamp = time_msg(stamp)
        msg.header.frame_id = f'0:{stamp}'
        msg.position = list(values)
        obs_pub.publish(msg)
        sent['n'] += 1

    def lockstep(first_stamp: int, k: int) -> list[float]:
        lat = []
        for i in range(k):
            stamp = first_stamp + i * 1000
            t = time.perf_counter()
            publish(stamp, base[i % 64])
            while stamp not in answered:
                assert time.perf_counter() - t < 10, f'no answer to lockstep observation {stamp}'
                node.spin_once(0.005)
            lat.append((time.perf_counter() - t) * 1e3)
        return lat

    def settled(total: int) -> dict[str, str]:
        """The diagnostics once the node accounted for ``total`` observations (rclpy: received +
        dropped; DDS, which cannot count drops: received unchanged for 1.5 s)."""
        t0 = time.monotonic()
        if node.backend == 'rclpy':
            h.until(
                lambda: (
                    diag['last']
                    and int(diag['last']['observations_received'])
                    + int(diag['last']['dropped_observations'])
                    >= total
                ),
                60,
                f'{total} observations accounted for on /diagnostics',
            )
        else:
            last, since = None, time.monotonic()
            while time.monotonic() - since < 1.5:
                assert time.monotonic() - t0 < 60, 'the node never settled\n' + h.dump()
                h.spin(0.1)
                cur = diag['last'] and diag['last']['observations_received']
                if cur != last:
                    last, since = cur, time.monotonic()
        h.spin(0.5)  # one more report: nothing changes after the count is reached
        return dict(diag['last'])

    before = lockstep(1_000_000_000, LOCKSTEP)
    d_before = settled(sent['n'])
    rss0 = rss_mib(pol.pid)
    t = time.perf_counter()
    for i in range(n):
        stamp = 2_000_000_000 + i * 1000
        if i % BAD_EVERY == BAD_EVERY - 1:
            publish(stamp, base[i % 64, :27])
            sent['bad'] += 1
        else:
            publish(stamp, base[i % 64] + 1e-3 * i)
    flood_s = time.perf_counter() - t
    rss_peak = rss0
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:  # while the node works through what reached it
        h.spin(0.1)
        rss_peak = max(rss_peak, rss_mib(pol.pid))
    d_flood = settled(LOCKSTEP + n)
    rss1 = rss_mib(pol.pid)
    after = lockstep(3_000_000_000, LOCKSTEP)
    d_after = settled(2 * LOCKSTEP + n)
    rss2 = rss_mib(pol.pid)
    alive = pol.poll() is None
    pol.signal(signal.SIGINT)
    rc = h.wait_exit(pol, 20)
    err = list(pol.stderr_tail)
    flood_answers = sum(1 for s in answered if 2_000_000_000 <= s < 3_000_000_000)
    return {
        'backend': node.backend,
        'sent': sent['n'],
        'flood': n,
        'flood_wrong_size': sent['bad'],
        'flood_publish_s': round(flood_s, 3),
        'diag_before': d_before,
        'diag_flood': d_flood,
        'diag_after': d_after,
        'lockstep_before_ms': before,
        'lockstep_after_ms': after,
        'flood_answers_seen': flood_answers,
        'rss_mib': [round(rss0, 2), round(rss_peak, 2), round(rss1, 2), round(rss2, 2)],
        'alive_after': alive,
        'exit': rc,
        'traceback': any('Traceback' in ln for ln in err),
        'reject_warnings': sum('rejected observation' in ln for ln in err),
    }


# ---------------------------------------------------------------------------- the tests


@pytest.fixture(scope='module')
def flood_policy(tmp_path_factory) -> Path:
    return write_policy(tmp_path_factory.mktemp('flood') / 'small')


_DOMAIN = iter(range(40, 99))


def _run(backend: str, policy: Path) -> dict[str, Any]:
    if backend == 'rclpy':
        ok, why = rclpy_usable()
        if not ok:
            pytest.skip(f'needs a ROS 2 Jazzy rclpy that initialises; here: {why}')
    r = run_on_backend(
        backend,
        'faults.test_observation_flood',
        'flood_scenario',
        {'policy_dir': str(policy)},
        domain=1 + (os.getpid() + next(_DOMAIN)) % 99,
        timeout=300,
    )
    d = r['diag_flood']
    print(
        f"FLOOD {backend}: sent {r['flood']} in {r['flood_publish_s']} s; node received "
        f"{int(d['observations_received']) - LOCKSTEP}, dropped {d['dropped_observations']}, "
        f"answered {int(d['chunks_published']) - LOCKSTEP}, rejected {d['rejected_inputs']}; "
        f"RSS MiB before/peak/after/after lockstep {r['rss_mib']}; lockstep after: p50 "
        f"{np.percentile(r['lockstep_after_ms'], 50):.2f} ms"
    )
    # the node kept answering, and stopped cleanly
    assert r['alive_after'] and r['exit'] == 0 and not r['traceback'], r
    assert len(r['lockstep_after_ms']) == LOCKSTEP
    assert 1 <= r['reject_warnings'] <= 1 + 10, 'rejections are logged, throttled'
    for key in ('diag_flood', 'diag_after'):
        d = r[key]
        got = int(d['observations_received'])
        assert int(d['chunks_published']) + int(d['rejected_inputs']) == got, d
        assert (
            int(d['rejected_bad_action']) == 0 and d['rejected_inputs'] == d['rejected_wrong_size']
        ), d
    assert r['flood_answers_seen'] <= int(r['diag_flood']['chunks_published']) - LOCKSTEP
    rss0, peak, _, rss2 = r['rss_mib']
    assert peak - rss0 < MAX_RSS_GROWTH_MIB and rss2 - rss0 < MAX_RSS_GROWTH_MIB, r['rss_mib']
    return r


# slow: floods and kills: the DDS flood and the recorder and bridge input tests stay
@pytest.mark.slow
def test_flood_every_observation_is_answered_rejected_or_counted_dropped_rclpy(flood_policy):
    r = _run('rclpy', flood_policy)
    for key, total in (
        ('diag_before', LOCKSTEP),
        ('diag_flood', LOCKSTEP + N_FLOOD),
        ('diag_after', 2 * LOCKSTEP + N_FLOOD),
    ):
        d = r[key]
        # the promise: nothing unaccounted for, nothing counted twice
        assert int(d['observations_received']) + int(d['dropped_observations']) == total, (key, d)
    assert r['diag_before']['dropped_observations'] == '0'
    d = r['diag_flood']
    dropped = int(d['dropped_observations'])
    assert dropped > 0, 'a flood faster than the node must overflow the keep-last queue'
    # the count's name says how far it can be trusted (several publishers: a lower bound)
    assert d['dropped_observations_counting'] == (
        'gaps per publisher: exact for one, a lower bound for several'
    ), d
    # a wrong-size observation either reached the node (rejected and counted) or was dropped
    assert 1 <= int(d['rejected_wrong_size']) <= r['flood_wrong_size']
    assert r['diag_after']['dropped_observations'] == d['dropped_observations'], (
        'lockstep after the flood: nothing more dropped'
    )


@pytest.mark.slow
def test_flood_on_dds_backend_bounded_and_still_answering(flood_policy):
    r = _run('dds', flood_policy)
    d = r['diag_flood']
    assert d['dropped_observations'] == 'n/a', (
        'no sequence numbers on Cyclone: not counted, not faked'
    )
    assert LOCKSTEP < int(d['observations_received']) <= LOCKSTEP + N_FLOOD
    assert (
        int(r['diag_after']['observations_received']) == int(d['observations_received']) + LOCKSTEP
    )


def test_sequence_gaps_count_holes_per_publisher_and_none_without_a_loss():
    from laser_ros.comm.node import SequenceGaps

    g = SequenceGaps()
    for s in [342, 343, 344, 391, 392, 5000]:  # a late joiner: what came before 342 is unknown
        g.see(s)
    assert g.lost == (391 - 344 - 1) + (5000 - 392 - 1)
    g = SequenceGaps()
    for s in [1, 2, 3, 1, 2, 5]:  # the publisher restarted: numbers start again
        g.see(s)
    assert (g.lost, g.restarts) == (2, 1)
    pubs = {'n': 2}
    g = SequenceGaps(lambda: pubs['n'])
    a, b = iter(range(700, 2000)), iter(range(1, 2000))
    rng = np.random.default_rng(1)
    for _ in range(1000):  # two publishers interleaved, nothing lost
        g.see(next(a) if rng.random() < 0.5 else next(b))
    assert g.lost == 0
    la, lb = next(a), next(b)
    for s in (la + 5, lb + 3, la + 6, lb + 4):  # then la..la+4 and lb..lb+2 lost
        g.see(s)
    assert g.lost == 5 + 3
    pubs['n'] = 1  # b went away: its lane is dropped
    g.see(la + 7)
    g.see(la + 9)
    assert g.lost == 5 + 3 + 1
