"""Live parameters of ``laser_policy_node``, driven from a plain rclpy client in another process:
read-only parameters are described so and refused, ``seed``/``deterministic`` take effect at
once, ``~/reset`` reseeds and clears the counters, and a ``checkpoint`` set mid-rollout swaps the
policy between two observations (every observation answered by exactly one policy), while a bad
folder is refused with its reason and the running policy keeps serving.

The pytest process is pinned to the DDS backend by other test files, and rclpy reads
ROS_DOMAIN_ID once: each scenario runs in a child (tests/faults/backend_child.py) whose client is
plain rclpy; the node is a further process (``python -m laser_ros.policy_node``)."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest


from support.rclpy_client import Client, observation, policy_chunk, run_scenario

pytestmark = [pytest.mark.ros, pytest.mark.rclpy]


# ---------------------------------------------------------------------------- the client


# ---------------------------------------------------------------------------- scenarios (child)


def scenario_live_parameters(policy: str) -> dict[str, Any]:
    from std_srvs.srv import Trigger

    c = Client({'checkpoint': policy, 'seed': 0})
    try:
        c.ready()
        x = observation(0)
        out: dict[str, Any] = {}
        d = c.describe(
            'observation_topic', 'threads', 'device', 'seed', 'checkpoint', 'diagnostics_period_s'
        )
        out['read_only'] = {k: bool(v.read_only) for k, v in d.items()}
        out['seed_range'] = [r.from_value for r in d['seed'].integer_range]
        out['period_range'] = [
            [r.from_value, r.to_value] for r in d['diagnostics_period_s'].floating_point_range
        ]
        out['set_topic'] = c.set(observation_topic='/elsewhere')
        out['set_threads'] = c.set(threads=4)
        out['topic_after'] = c.get('observation_topic')
        out['set_negative_seed'] = c.set(seed=-1)
        c1, c2 = c.ask(1, x), c.ask(2, x)
        out['set_seed_7'] = c.set(seed=7)
        c3 = c.ask(3, x)
        out['set_seed_0'] = c.set(seed=0)
        c4 = c.ask(4, x)  # reseeded with 0: the first draw again
        out['stochastic'] = [
            bool(np.array_equal(c1, c2)),
            bool(np.array_equal(c1, c3)),
            bool(np.array_equal(c1, c4)),
        ]
        out['diag_seed'] = c.fresh_diag(lambda v: 'seed' in v, 'diagnostics')['seed']
        out['set_deterministic'] = c.set(deterministic=True)
        c5, c6 = c.ask(5, x), c.ask(6, x)
        out['deterministic_equal'] = bool(np.array_equal(c5, c6))
        out['deterministic_is_w0'] = float(np.abs(c5 - policy_chunk(policy, x)).max())
        v = c.fresh_diag(lambda v: v.get('deterministic') == '1', 'deterministic in diagnostics')
        out['diag_last_change'] = v['last_parameter_change']
        out['set_stochastic'] = c.set(deterministic=False)
        r = c.call(Trigger, f'{c.NODE}/reset', Trigger.Request())
        out['reset'] = [bool(r.success), r.message]
        out['diag_after_reset'] = c.fresh_diag(
            lambda v: v.get('chunks_published') == '0', 'counters cleared'
        )['observations_received']
        c7 = c.ask(7, x)  # seed 0 again, first draw
        out['after_reset_equals_first'] = bool(np.array_equal(c1, c7))
        out['rosout'] = [ln for ln in c.child.stderr_tail if "parameter '" in ln]
        return out
    finally:
        c.close()


def scenario_hot_swap(policy: str, other: str, wrong_size: str, broken: str) -> dict[str, Any]:
    """A lockstep rollout of 60 observations, with SetParameters checkpoint calls made while it
    runs: a broken folder, a folder of other sizes (both refused), then ``other``."""
    c = Client({'checkpoint': policy, 'deterministic': True})
    try:
        c.ready()
        out: dict[str, Any] = {'answers': {}}
        pending: list[tuple[str, Any]] = []
        plan = {10: ('broken', broken), 20: ('wrong_size', wrong_size), 30: ('other', other)}
        for k in range(1, 61):
            if k in plan:
                pending.append((plan[k][0], c.set_async(checkpoint=plan[k][1])))
            x = observation(k)
            chunk = c.ask(k, x)
            out['answers'][k] = len(c.chunks[k])
            dist = [float(np.abs(chunk - policy_chunk(p, x)).max()) for p in (policy, other)]
            out.setdefault('who', {})[k] = int(np.argmin(dist))
            out.setdefault('dist', {})[k] = min(dist)
            if k in (40, 50):  # let the swap finish before the end
                for _, f in pending:
                    c.until(f.done, 180, 'set_parameters answer')
        for name, f in pending:
            out[name] = [(r.successful, r.reason) for r in f.result().results]
        c.spin(0.5)  # any late duplicate chunk would arrive now
        out['answers'] = {k: len(v) for k, v in c.chunks.items()}
        out['diag'] = c.fresh_diag(lambda v: v.get('policy_generation') == '2', 'new identity')
        out['checkpoint_param'] = c.get('checkpoint')
        return out
    finally:
        c.close()


# ---------------------------------------------------------------------------- tests


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_read_only_parameters_are_refused_and_live_ones_take_effect(small_policy):
    r = run_scenario('test_live_parameters', 'scenario_live_parameters', policy=str(small_policy))
    assert r['read_only'] == {
        'observation_topic': True,
        'threads': True,
        'device': True,
        'seed': False,
        'checkpoint': False,
        'diagnostics_period_s': True,
    }
    assert r['seed_range'] == [0] and r['period_range'] == [[0.05, 3600.0]]
    for key in ('set_topic', 'set_threads'):
        ((ok, reason),) = r[key]
        assert not ok and 'read-only' in reason, r[key]
    assert r['topic_after'] == '/laser/observation'
    ((ok, reason),) = r['set_negative_seed']
    assert not ok and 'out of range' in reason
    assert all(
        ok
        for key in ('set_seed_7', 'set_seed_0', 'set_deterministic', 'set_stochastic')
        for ok, _ in r[key]
    ), r
    # two draws differ, another seed differs, reseeding with 0 gives the first draw again
    assert r['stochastic'] == [False, False, True]
    assert r['diag_seed'] == '0'
    assert r['deterministic_equal'] and r['deterministic_is_w0'] < 1e-5
    assert r['diag_last_change'] == 'deterministic := True'
    assert r['reset'][0] and 'seed 0' in r['reset'][1]
    assert r['diag_after_reset'] == '0'
    assert r['after_reset_equals_first']
    assert any("parameter 'seed' changed: 7 -> 0" in ln for ln in r['rosout']), r['rosout']


def test_hot_swap_mid_rollout_answers_every_observation_once(small_policy, tmp_path):
    from laser_train.policy import resolve_policy_dir
    from support.nodes import write_policy

    other = write_policy(tmp_path / 'b', seed=1)
    wrong = write_policy(tmp_path / 'c', obs_dim=30)
    broken = write_policy(tmp_path / 'broken', seed=2)
    w = broken / 'policy.safetensors'
    w.write_bytes(w.read_bytes()[:-64])
    r = run_scenario(
        'test_live_parameters',
        'scenario_hot_swap',
        policy=str(small_policy),
        other=str(other),
        wrong_size=str(wrong),
        broken=str(broken),
    )
    assert r['answers'] == {str(k): 1 for k in range(1, 61)}, r['answers']  # none twice or lost
    who = [r['who'][str(k)] for k in range(1, 61)]
    assert max(r['dist'].values()) < 1e-4, r['dist']  # each chunk is exactly one policy's
    first_b = who.index(1)
    assert who == [0] * first_b + [1] * (60 - first_b), who  # one switch, between observations
    assert 30 <= first_b + 1 <= 50
    ((ok, reason),) = r['broken']
    assert not ok and 'sha256' in reason and 'keeps serving' in reason, reason
    ((ok, reason),) = r['wrong_size']
    assert not ok and 'obs_dim 30 (running: 28)' in reason, reason
    assert r['other'] == [[True, '']]
    d = r['diag']
    assert d['checkpoint'] == str(resolve_policy_dir(other))
    assert d['policy_since_stamp_ns'] == str(first_b + 1)
    assert d['weights_sha256'] == json.loads((other / 'policy.json').read_text()).get(
        'weights_sha256', d['weights_sha256']
    )
    assert r['checkpoint_param'] == str(other)


def scenario_fleet_parameters(policy: str) -> dict[str, Any]:
    from std_srvs.srv import Trigger

    c = Client({'checkpoint': policy, 'robots': 2, 'seed': 0})
    try:
        c.until(lambda: 'READY' in c.child.stdout_lines, 120, 'READY')
        out = {
            'set_robots': c.set(robots=3),
            'set_checkpoint': c.set(checkpoint=policy + '/x'),
            'set_seed': c.set(seed=5),
            'set_deterministic': c.set(deterministic=True),
        }
        out['diag'] = c.fresh_diag(lambda v: v.get('deterministic') == '1', 'fleet diagnostics')
        r = c.call(Trigger, f'{c.NODE}/reset', Trigger.Request())
        out['reset'] = [bool(r.success), r.message]
        return out
    finally:
        c.close()


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_fleet_node_changes_seed_and_deterministic_live_and_refuses_the_rest(small_policy):
    r = run_scenario('test_live_parameters', 'scenario_fleet_parameters', policy=str(small_policy))
    ((ok, reason),) = r['set_robots']
    assert not ok and 'read-only' in reason
    ((ok, reason),) = r['set_checkpoint']
    assert not ok and 'fleet mode has no hot swap' in reason
    assert r['set_seed'] == [[True, '']] and r['set_deterministic'] == [[True, '']]
    assert r['diag']['seeds'] == '5,6' and r['diag']['seed'] == '5'
    assert r['reset'][0]
