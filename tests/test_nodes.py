"""The policy node and the bridge node as separate processes over loopback DDS, fed bad input by
an in-process test node: malformed, non-finite, wrong-size, stale and late inputs are rejected,
counted and reported, never acted on; checkpoint errors stop start-up with one line."""

from __future__ import annotations

import json
import math
import signal
import time
from typing import Any

import numpy as np
import pytest
import torch

from laser_ros.comm import QoSProfile, msg_type
from sim_bridge.tools.rollout import (
    BRIDGE_MODULE,
    POLICY_MODULE,
)

from support.nodes import ENV_NAME, FakePolicy, diag_values, not_info, ns, time_msg, write_policy

pytestmark = [pytest.mark.ros]


# ------------------------------------------------------------------------------ policy node


def test_policy_node_rejects_malformed_non_finite_and_wrong_size_inputs(harness, policy_dir):
    h = harness
    pol = h.start(
        'policy',
        POLICY_MODULE,
        {'checkpoint': str(policy_dir), 'seed': 3, 'diagnostics_period_s': 0.2},
    )
    node = h.node()
    JointState = msg_type('sensor_msgs/msg/JointState')
    obs_pub = node.create_publisher(JointState, '/laser/observation', QoSProfile(depth=10))
    chunks: list[Any] = []
    diags: list[dict[str, str]] = []
    node.create_subscription(
        'trajectory_msgs/msg/JointTrajectory',
        '/laser/action_chunk',
        chunks.append,
        QoSProfile(depth=50),
    )
    node.create_subscription(
        'diagnostic_msgs/msg/DiagnosticArray',
        '/diagnostics',
        lambda m: diags.append(diag_values(m, 'laser_policy_node')),
        QoSProfile(depth=50),
    )
    h.until(lambda: 'READY' in pol.stdout_lines, 60, 'the policy node')
    h.until(lambda: obs_pub.get_subscription_count() >= 1, 20, 'the policy node to subscribe')
    h.until(
        lambda: any(d and d['action_chunk_subscribers'] == '1' for d in diags),
        10,
        'the policy identity',
    )
    h.spin(0.3)

    def obs(stamp_ns: int, values) -> Any:
        m = JointState(position=list(values))
        m.header.stamp = time_msg(stamp_ns)
        m.header.frame_id = f'0:{stamp_ns}'
        return m

    rng = np.random.default_rng(0)
    good = rng.normal(size=28)
    bad_nan, bad_inf = good.copy(), good.copy()
    bad_nan[3], bad_inf[27] = np.nan, -np.inf
    obs_pub.publish(obs(1_000, good[:27]))  # wrong size
    obs_pub.publish(obs(2_000, bad_nan))  # non-finite
    obs_pub.publish(obs(3_000, bad_inf))  # non-finite
    big = good.copy()
    big[5] = 1e39  # finite in float64, inf in float32
    obs_pub.publish(obs(4_000, big))  # out of range: the input's fault
    # 2M positions (16 MB): dropped by size before decoding (else RSS grows for good)
    obs_pub.publish(obs(5_000, np.zeros(2_000_000)))
    # a sample DDS delivers that does not decode: JointState whose frame_id is not UTF-8
    obs_pub.publish_raw(
        b'\x00\x01\x00\x00' + b'\x00' * 8 + b'\x03\x00\x00\x00\xff\xfe\x00\x00' + b'\x00' * 16
    )
    obs_pub.publish(obs(7_000_000_123, good))  # the only valid one
    h.until(lambda: chunks, 10, 'an action chunk')
    h.until(
        lambda: any(d and d['rejected_inputs'] == '6' for d in diags),
        10,
        'the rejections on /diagnostics',
    )
    h.spin(0.3)
    assert len(chunks) == 1, 'only the valid observation is answered'
    c = chunks[0]
    assert ns(c.header.stamp) == 7_000_000_123 and c.header.frame_id == '0:7000000123'
    assert list(c.joint_names) == [f'a{i}' for i in range(5)]
    a = np.array([list(p.positions) for p in c.points])
    assert a.shape == (5, 5) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
    assert [ns(p.time_from_start) for p in c.points] == [j * 50_000_000 for j in range(5)]
    # exactly the in-process policy's chunk for this observation with seed 3
    from laser_train.policy import load_policy

    ref_pol, _ = load_policy(policy_dir)
    ref, _ = ref_pol.act(
        torch.as_tensor(good, dtype=torch.float32).unsqueeze(0),
        False,
        torch.Generator().manual_seed(3),
    )
    assert np.array_equal(a, ref[0].double().numpy())

    d = [x for x in diags if x and x['rejected_inputs'] == '6'][-1]
    assert (d['rejected_wrong_size'], d['rejected_non_finite'], d['rejected_malformed']) == (
        '1',
        '2',
        '1',
    )
    # beyond float32 is the input's fault, not the policy's (not a bad_action)
    assert (d['rejected_out_of_range'], d['rejected_oversized'], d['rejected_bad_action']) == (
        '1',
        '1',
        '0',
    )
    assert d['chunks_published'] == '1' and d['observations_received'] == '5'
    assert d['obs_dim'] == '28' and d['action_dim'] == '5' and d['horizon'] == '5'
    assert len(d['weights_sha256']) == 64 and d['inference_path'] == 'traced'
    assert float(d['latency_p50_ms']) > 0
    assert any(x and x['_level'] == 2 and 'expects 28' in x['_message'] for x in diags), (
        'a wrong-size observation is an ERROR status'
    )
    pol.signal(signal.SIGINT)
    assert h.wait_exit(pol, 15) == 0
    warn = [ln for ln in pol.stderr_tail if 'rejected observation' in ln]
    assert 1 <= len(warn) <= 2, 'rejections are logged, throttled to one line a second'
    assert 'Traceback' not in '\n'.join(pol.stderr_tail)


def test_missing_or_corrupt_checkpoint_stops_startup_with_one_line(harness, policy_dir, tmp_path):
    corrupt = tmp_path / 'corrupt'
    corrupt.mkdir()
    (corrupt / 'policy.json').write_text('{"format": "laser-policy/1", "spec": ')
    (corrupt / 'policy.safetensors').write_bytes(b'\x00' * 16)
    truncated = write_policy(tmp_path / 'truncated')
    w = truncated / 'policy.safetensors'
    w.write_bytes(w.read_bytes()[:-100])
    cases = {
        'missing': (tmp_path / 'nope', 'not found'),
        'corrupt': (corrupt, 'corrupt JSON'),
        'truncated': (truncated, 'sha256 mismatch'),
    }
    procs = {
        k: harness.start(k, POLICY_MODULE, {'checkpoint': str(p)}) for k, (p, _) in cases.items()
    }
    for k, c in procs.items():
        assert harness.wait_exit(c, 60) == 1, harness.dump()
        lines = not_info(c.stderr_tail)
        assert len(lines) == 1 and lines[0].startswith('error: ') and cases[k][1] in lines[0], lines
        assert 'READY' not in c.stdout_lines


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_checkpoint_that_does_not_fit_the_environment_is_refused(harness, tmp_path):
    """A policy for 30-value observations against cube-single (28): the bridge refuses to
    start (one line naming both sizes), no observation goes out, no action is produced."""
    h = harness
    wrong = write_policy(tmp_path / 'obs30', obs_dim=30)
    pol = h.start('policy', POLICY_MODULE, {'checkpoint': str(wrong)})
    bridge = h.start(
        'bridge', BRIDGE_MODULE, {'env': ENV_NAME, 'episodes': 1, 'wait_timeout_s': 60.0}
    )
    node = h.node()
    seen: list[Any] = []
    node.create_subscription('sensor_msgs/msg/JointState', '/laser/observation', seen.append)
    node.create_subscription(
        'trajectory_msgs/msg/JointTrajectory', '/laser/action_chunk', seen.append
    )
    assert h.wait_exit(bridge, 90) == 2
    err = not_info(bridge.stderr_tail)
    assert len(err) == 1 and '[ERROR]' in err[0], err
    assert (
        'observations of 30' in err[0] and 'observations of 28' in err[0] and str(wrong) in err[0]
    )
    assert not [ln for ln in bridge.stdout_lines if ln.startswith('EPISODE')]
    # an aborted run still prints its SUMMARY: nothing done, and why it stopped
    summary = [
        json.loads(ln.split(' ', 1)[1]) for ln in bridge.stdout_lines if ln.startswith('SUMMARY')
    ]
    assert len(summary) == 1 and summary[0]['aborted'] and summary[0]['episodes'] == 0
    assert summary[0]['exit_code'] == 2 and 'observations of 30' in summary[0]['error']
    h.spin(0.3)
    assert seen == []
    assert pol.poll() is None  # the policy node itself keeps serving (and rejecting)
    pol.signal(signal.SIGINT)
    assert h.wait_exit(pol, 15) == 0


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_policy_of_another_task_of_the_same_sizes_runs_with_one_warning(harness, tmp_path):
    """A task1 policy against a task2 bridge: the sizes fit, so it runs, but the bridge says
    once that the success rate is not the trained task's, and its SUMMARY names the policy's
    task."""
    h = harness
    task1 = 'cube-single-play-singletask-task1-v0'
    other = write_policy(tmp_path / 'task1', env=task1)
    pol = h.start('policy', POLICY_MODULE, {'checkpoint': str(other)})
    bridge = h.start(
        'bridge', BRIDGE_MODULE, {'env': ENV_NAME, 'episodes': 1, 'wait_timeout_s': 60.0}
    )
    assert h.wait_exit(bridge, 120) == 0, h.dump()
    warned = [ln for ln in not_info(bridge.stderr_tail) if 'trained on' in ln]
    assert len(warned) == 1 and '[WARN]' in warned[0], bridge.stderr_tail
    assert task1 in warned[0] and ENV_NAME in warned[0]
    summary = [
        json.loads(ln.split(' ', 1)[1]) for ln in bridge.stdout_lines if ln.startswith('SUMMARY')
    ]
    assert len(summary) == 1 and summary[0]['episodes'] == 1 and summary[0]['policy_env'] == task1
    pol.signal(signal.SIGINT)
    assert h.wait_exit(pol, 15) == 0


# ------------------------------------------------------------------------------ bridge node


def test_bridge_rejects_bad_chunks_drops_stale_ones_and_holds_on_timeout(harness):
    h = harness
    bridge = h.start(
        'bridge',
        BRIDGE_MODULE,
        {
            'env': ENV_NAME,
            'episodes': 1,
            'seed': 4,
            'policy_check': False,
            'action_timeout_s': 0.6,
            'diagnostics_period_s': 0.2,
            'wait_timeout_s': 60.0,
        },
    )
    fake = FakePolicy(h)
    o0 = fake.next_obs(0, 60)
    s0 = ns(o0.header.stamp)
    assert o0.header.frame_id == '0:0' and len(o0.position) == 28
    zeros, small = np.zeros((5, 5)), np.full((5, 5), 0.1)
    bad = {
        'wrong_size': np.zeros((5, 4)),
        'non_finite': np.where(np.eye(5, dtype=bool), np.nan, 0.0),
        'out_of_range': np.full((5, 5), 1.5),
        'points': np.zeros((0, 5)),
    }
    for a in bad.values():
        fake.send(s0, a)
    fake.send(s0 + 1, small)  # a stamp no observation had: stale
    fake.send(s0, small)  # the valid answer: applied
    o1 = fake.next_obs(1)
    s1 = ns(o1.header.stamp)
    assert s1 == s0 + 5 * 50_000_000 and o1.header.frame_id == '0:5'
    # no answer for o1: after 0.6 s the bridge holds once and asks again
    t = time.monotonic()
    o2 = fake.next_obs(2, 10)
    assert time.monotonic() - t > 0.4
    s2 = ns(o2.header.stamp)
    assert s2 == s1 + 50_000_000
    fake.send(s1, small)  # late: for the old observation, dropped
    k, t0 = 2, time.monotonic()
    while bridge.poll() is None and time.monotonic() - t0 < 30:  # answer the rest with zeros
        if len(fake.obs) > k:
            fake.send(ns(fake.obs[k].header.stamp), zeros)
            k += 1
        h.spin(0.005)
    assert h.wait_exit(bridge, 15) == 0, h.dump()
    h.until(lambda: fake.episodes and len(fake.steps) >= 200, 5, 'all steps')
    summary = json.loads(next(ln for ln in bridge.stdout_lines if ln.startswith('SUMMARY'))[8:])
    assert summary['rejected_chunks'] == 4 and summary['stale_chunks'] == 1 + 1
    assert summary['timeouts'] == 1 and summary['steps'] == 200
    ep = fake.episodes[-1]
    assert ep['rejected_actions'] == '4' and ep['timeouts'] == '1' and ep['length'] == '200'
    assert ep['seed'] == '4' and ep['episode'] == '0'
    # the steps: five from the valid chunk, one hold for o1, then the zero chunks
    assert [s['step'] for s in fake.steps] == [str(i) for i in range(1, 201)]
    first = fake.steps[:6]
    assert [(s['obs_stamp_ns'], s['chunk_index'], s['action_source']) for s in first] == [
        (str(s0), str(i), 'policy') for i in range(5)
    ] + [(str(s1), '0', 'timeout_hold')]
    # each step says what it applied: the valid chunk's points (float32), then the hold's zeros
    # (a bridge recording the rejected 1.5 chunk, or the stale one, would fail here)
    applied = [[float(x) for x in s['action'].split(',')] for s in first]
    assert applied == [[float(np.float32(0.1))] * 5] * 5 + [[0.0] * 5], applied
    assert sum(s['action_source'] == 'timeout_hold' for s in fake.steps) == 1
    used = {int(s['obs_stamp_ns']) for s in fake.steps}
    assert s0 + 1 not in used
    d = [x for x in fake.diags if x]
    last = d[-1]
    assert (
        last['rejected_actions'] == '4' and last['stale_chunks'] == '2' and last['timeouts'] == '1'
    )
    assert all(last[f'rejected_{k}'] == '1' for k in bad)
    assert 'outside' in last['last_reject_reason'] or 'points' in last['last_reject_reason']
    lines = bridge.stderr_tail
    assert any('rejected an action chunk' in ln and '[WARN]' in ln for ln in lines)
    assert sum('rejected an action chunk' in ln for ln in lines) <= 2  # throttled
    assert 'Traceback' not in '\n'.join(lines)


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_bridge_realtime_mode_applies_one_action_per_tick(harness):
    h = harness
    period = 0.004
    bridge = h.start(
        'bridge',
        BRIDGE_MODULE,
        {
            'env': ENV_NAME,
            'episodes': 1,
            'seed': 0,
            'policy_check': False,
            'control_period_s': period,
            'action_timeout_s': 1.0,
            'wait_timeout_s': 60.0,
        },
    )
    fake = FakePolicy(h)
    fake.next_obs(0, 60)
    answered = 0
    t0 = time.monotonic()
    while bridge.poll() is None and time.monotonic() - t0 < 30:
        while answered < len(fake.obs):
            fake.send(ns(fake.obs[answered].header.stamp), np.full((5, 5), 0.05))
            answered += 1
        h.spin(0.002)
    wall = time.monotonic() - t0
    assert h.wait_exit(bridge, 10) == 0, h.dump()
    summary = json.loads(next(ln for ln in bridge.stdout_lines if ln.startswith('SUMMARY'))[8:])
    assert summary['mode'] == 'realtime' and summary['steps'] == 200 and summary['timeouts'] == 0
    assert summary['observations'] == 40
    assert wall >= 200 * period * 0.9, 'one action per tick, not faster'
    assert math.isclose(summary['return_mean'], summary['per_episode'][0]['return'])


def test_diagnostics_go_out_when_a_subscriber_appears_not_only_on_the_period():
    """Both policy nodes publish their identity the moment the diagnostics publisher gains a
    subscriber (the bridge waits for it); a subscriber leaving, or none changing, publishes
    nothing."""
    from laser_ros.policy_node import OnNewSubscriber

    counts = iter([0, 1, 1, 2, 1, 2, 2])
    published = []

    class Publisher:
        def get_subscription_count(self):
            return next(counts)

    trigger = OnNewSubscriber(Publisher(), lambda: published.append(True))
    for _ in range(7):
        trigger()
    assert len(published) == 4  # at start (0 > -1), 0 -> 1, 1 -> 2, and 1 -> 2 again after one left
