"""Two sources on one bridge's topics: two policy nodes answering it, or two bridges publishing
observations on the same topic.

Found by probing: with two policy nodes (different seeds) the bridge applied a timing-dependent mix
of both and only logged a throttled "dropped a stale action chunk"; two bridges on the same topics
went unnoticed (their stamps collide). Now the bridge tells a second answer to an observation it
already took from a stale one, queries the graph for the chunk topic's publishers, and reads the
other bridges' status on /diagnostics: each is an ERROR line (``mixed sources: ...``) and a
level-2 /diagnostics status with ``source_problem``, ``duplicate_chunks``,
``action_chunk_publishers`` and ``other_bridges``.
"""

from __future__ import annotations

import numpy as np

from support.nodes import ENV_NAME, FakePolicy, ns

from sim_bridge.tools.rollout import BRIDGE_MODULE, POLICY_MODULE
import pytest

pytestmark = [pytest.mark.ros]


def _bridge(h, **extra):
    return h.start(
        'bridge',
        BRIDGE_MODULE,
        {
            'env': ENV_NAME,
            'episodes': 2,
            'seed': 1,
            'policy_check': False,
            'action_timeout_s': 5.0,
            'diagnostics_period_s': 0.2,
            'wait_timeout_s': 60.0,
            **extra,
        },
    )


def _answer_all(fakes, answered: set, actions) -> None:
    """Every fake answers every observation message it has not answered yet."""
    for fake, a in zip(fakes, actions):
        for i, o in enumerate(fake.obs):
            if (id(fake), i) not in answered:
                answered.add((id(fake), i))
                fake.send(ns(o.header.stamp), a)


def test_two_policy_nodes_answering_one_bridge_are_reported(harness):
    h = harness
    bridge = _bridge(h)
    first, second = FakePolicy(h), FakePolicy(h)
    first.next_obs(0, 60)
    answered: set = set()
    actions = (np.zeros((5, 5)), np.full((5, 5), 0.1))

    def mixed():
        _answer_all((first, second), answered, actions)
        d = [x for x in first.diags if x]
        return d and d[-1]['source_problem'] and int(d[-1]['duplicate_chunks']) >= 1 and d[-1]

    d = h.until(mixed, 60, 'the bridge to report two sources of chunks')
    assert d['_level'] == 2 and 'MIXED SOURCES' in d['_message']
    assert 'answered twice' in d['source_problem'] or 'publishers of' in d['source_problem']
    h.until(
        lambda: (
            _answer_all((first, second), answered, actions)
            or [x for x in first.diags if x and x['action_chunk_publishers'] == '2']
        ),
        30,
        'the graph count of chunk publishers',
    )
    errors = [ln for ln in bridge.stderr_tail if '[ERROR]' in ln and 'mixed sources' in ln]
    assert errors, h.dump()
    assert 'Traceback' not in '\n'.join(bridge.stderr_tail)


def test_two_bridges_on_the_same_topics_are_reported(harness):
    h = harness
    a, b = _bridge(h), _bridge(h, seed=7)
    fake = FakePolicy(h)
    answered: set = set()

    def both_report():
        _answer_all((fake,), answered, (np.zeros((5, 5)),))
        ids = {}
        for x in fake.diags:
            if x and x.get('other_bridges'):
                ids[x['bridge_id']] = x
        return len(ids) == 2 and ids

    ids = h.until(both_report, 90, 'both bridges to report the other')
    for me, d in ids.items():
        others = d['other_bridges'].split(', ')
        assert me not in others and len(others) == 1 and others[0] in ids, ids
        assert d['_level'] == 2 and 'another sim_bridge_node' in d['source_problem']
    for c in (a, b):
        assert any('[ERROR]' in ln and 'another sim_bridge_node' in ln for ln in c.stderr_tail), (
            h.dump()
        )


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_one_policy_node_and_one_bridge_report_no_mixing(harness):
    """The ordinary case stays quiet: one answer per observation, no source problem, a late
    chunk for a timed-out observation counted as late (stale), not as a second source."""
    h = harness
    bridge = _bridge(h, episodes=1, action_timeout_s=0.5)
    fake = FakePolicy(h)
    o0 = fake.next_obs(0, 60)
    fake.next_obs(1, 30)  # o0 unanswered: held after 0.5 s, a fresh observation
    fake.send(ns(o0.header.stamp), np.zeros((5, 5)))  # late
    answered = {(id(fake), 0)}
    zeros = (np.zeros((5, 5)),)
    h.until(
        lambda: _answer_all((fake,), answered, zeros) or bridge.poll() is not None,
        90,
        'the bridge to finish',
    )
    assert h.wait_exit(bridge, 15) == 0, h.dump()
    d = [x for x in fake.diags if x][-1]
    assert d['source_problem'] == '' and d['duplicate_chunks'] == '0' and d['other_bridges'] == ''
    assert d['late_chunks'] == '1' and d['stale_chunks'] == '1'
    assert d['action_chunk_publishers'] == '1'
    assert not [ln for ln in bridge.stderr_tail if '[ERROR]' in ln]


def test_a_run_answered_twice_ends_with_the_mixed_sources_status(harness):
    """Two policy nodes answering every observation with the same chunk (the same seed): the
    bridge's run ends with exit status 5, its last ERROR line and SUMMARY give the run's real
    count of second answers (the throttled lines gave the first), and the rollout names why."""
    import json

    from sim_bridge.bridge.bridge_node import EXIT_MIXED_SOURCES

    h = harness
    bridge = _bridge(h, episodes=1)
    first, second = FakePolicy(h), FakePolicy(h)
    first.next_obs(0, 60)
    answered: set = set()
    same = (np.zeros((5, 5)), np.zeros((5, 5)))
    h.until(
        lambda: _answer_all((first, second), answered, same) or bridge.poll() is not None,
        120,
        'the bridge to finish its episode',
    )
    assert h.wait_exit(bridge, 15) == EXIT_MIXED_SOURCES, h.dump()
    summary = json.loads(
        next(ln for ln in bridge.stdout_lines if ln.startswith('SUMMARY '))[len('SUMMARY ') :]
    )
    n = summary['duplicate_chunks']
    assert n >= 10, summary  # 40 observations in the episode, nearly all answered twice
    last = [ln for ln in bridge.stderr_tail if '[ERROR]' in ln][-1]
    assert 'not one rollout (exit status 5)' in last and f'{n} observations answered twice' in last
    assert 'answered twice' in summary['source_problem']


def test_another_robots_policy_node_on_the_shared_diagnostics_is_not_taken_for_ours(
    harness, tmp_path
):
    """Two single-robot deployments on one domain share /diagnostics: the bridge took the
    identity of whichever `laser_policy_node` status came first, and a policy of other sizes on
    another robot's topics stopped it at start-up. Each status now names its topics, and the
    bridge reads only the one that answers on its chunk topic."""
    from support.nodes import write_policy

    h = harness
    other = write_policy(tmp_path / 'other', obs_dim=30)
    b = h.start(
        'policy_b',
        POLICY_MODULE,
        {
            'checkpoint': str(other),
            'observation_topic': '/b/observation',
            'action_topic': '/b/action_chunk',
            'diagnostics_period_s': 0.1,
        },
    )
    h.until(lambda: 'READY' in b.stdout_lines, 60, 'the other robot\'s policy node')
    mine = write_policy(tmp_path / 'mine')
    h.start('policy_a', POLICY_MODULE, {'checkpoint': str(mine)})
    bridge = _bridge(h, episodes=1, action_timeout_s=5.0)
    assert h.wait_exit(bridge, 180) == 0, h.dump()
    assert not [ln for ln in bridge.stderr_tail if 'expects observations of 30' in ln]
