"""SIGKILL of each node process mid-rollout, then recovery. The recorder's own SIGKILL
is tests/test_pipeline.py::test_recorder_sigkill_loses_a_bounded_tail_and_recover_rewrites_it.

Every node runs as its own process on the backend a user gets (``LASER_ROS_BACKEND_UNDER_TEST``:
rclpy where it initialises, as in .venv; ``make test-dds``-style runs set it to dds), on a private
loopback domain. Nothing here injects samples: what the test knows comes from the nodes' stdout
(``EPISODE``/``SUMMARY`` lines), their exit status and the recorded bag.

The bounds checked (README, "Reliability"):

* policy node killed: the bridge applies nothing after the node's last complete chunk but ONE hold
  action (zeros) per ``action_timeout_s`` without an answer, each with a fresh observation, so
  ``timeouts <= (first answer of a restarted node - kill) / action_timeout_s + 1`` and what is lost
  is exactly those observations (unanswered in the bag, or answered too late: stale), besides at
  most the killed node's last chunk, which can reach the bridge and not the recorder (its actions
  are in the bag all the same: ``/sim/step`` records every applied action). A restarted
  node (same checkpoint) answers the next fresh observation and the rollout runs to its end; with
  ``max_consecutive_timeouts`` > 0 and no node the bridge stops after that many, exit 3, with its
  ``SUMMARY`` (``aborted``) and every episode finished before the kill;
* bridge killed: the recorder is not affected; stopped, it finalises a complete bag holding every
  episode the bridge finished before the kill (its ``EPISODE`` lines), analysable (the cut episode
  reported as incomplete); the policy node keeps answering a restarted bridge.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from support.nodes import ENV_NAME, REPO, Harness, write_policy
from support.bags import read_bag

from sim_bridge.tools.rollout import (
    BRIDGE_MODULE,
    POLICY_MODULE,
    RECORDER_MODULE,
    Child,
    bridge_params,
    policy_params,
)

pytestmark = [pytest.mark.ros]

TIMEOUT_S = 0.5  # the bridge's action_timeout_s in these runs


class Run(Harness):
    """tests/test_nodes.py's harness without in-process test nodes: every node is a process on the
    backend under test (not the pytest process's)."""

    def __init__(self) -> None:
        super().__init__()
        self.env['LASER_ROS_BACKEND'] = os.environ.get('LASER_ROS_BACKEND_UNDER_TEST', 'auto')

    def start(self, name: str, module: str, params: dict[str, Any]) -> Child:
        c = super().start(name, module, params)
        c.t_start = time.time()
        return c

    def spin(self, seconds: float = 0.05) -> None:  # nothing to spin here: wait
        time.sleep(seconds)


def records(c: Child, word: str) -> list[dict[str, Any]]:
    return [
        json.loads(ln.split(' ', 1)[1]) for ln in list(c.stdout_lines) if ln.startswith(word + ' ')
    ]


def sigkill(c: Child) -> float:
    t = time.time()
    os.kill(c.pid, signal.SIGKILL)
    return t


def no_traceback(*cs: Child) -> None:
    for c in cs:
        assert 'Traceback' not in '\n'.join(c.stderr_tail), f'{c.name}:\n' + '\n'.join(
            c.stderr_tail
        )


def bag_steps(
    bag: Path,
) -> tuple[list[dict[str, str]], dict[int, tuple[int, Any]], list[dict[str, str]]]:
    """(/sim/step values in order, {observation stamp: (log time, chunk)}, /sim/episode values)."""
    steps, chunks, episodes = [], {}, []
    for topic, log_t, m in read_bag(bag):
        if topic == '/sim/step':
            steps.append({kv.key: kv.value for kv in m.status[0].values})
        elif topic == '/laser/action_chunk':
            chunks[int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec)] = (log_t, m)
        elif topic == '/sim/episode':
            episodes.append({kv.key: kv.value for kv in m.status[0].values})
    return steps, chunks, episodes


@pytest.fixture(scope='module')
def policy(tmp_path_factory) -> Path:
    return write_policy(tmp_path_factory.mktemp('kills') / 'small')


@pytest.fixture
def run():
    r = Run()
    yield r
    r.close()


def _check_applied_actions(
    steps: list[dict[str, str]], chunks: dict[int, tuple[int, Any]]
) -> list[int]:
    """No bad command, and the bag holds every command: each step's applied action (``/sim/step``'s
    ``action``) is there, has 5 finite values in [-1, 1]; a hold is all zeros; a policy step's
    action is its chunk's point ``chunk_index`` (float32, bit for bit) wherever the bag has that
    chunk. Returns the observation stamps, in order, of the policy steps whose chunk the recorder
    did not get (their actions are still in the bag): a chunk a node killed mid-publish delivered to
    the bridge only, or one sent before the recorder had matched the policy node."""
    import numpy as np

    missing: list[int] = []
    for s in steps:
        a = np.asarray([float(x) for x in s['action'].split(',')])
        assert a.shape == (5,) and np.isfinite(a).all() and np.abs(a).max() <= 1.0, s
        if s['action_source'] != 'policy':
            assert not a.any(), s
            continue
        stamp = int(s['obs_stamp_ns'])
        if stamp in chunks:
            point = chunks[stamp][1].points[int(s['chunk_index'])].positions
            assert np.array_equal(a, np.asarray(point, dtype=np.float32)), (s, list(point))
        elif not missing or missing[-1] != stamp:
            missing.append(stamp)
    for _, m in chunks.values():
        for p in m.points:
            assert len(p.positions) == 5 and all(
                math.isfinite(x) and abs(x) <= 1.0 for x in p.positions
            )
    return missing


# ---------------------------------------------------------------------------- policy node


# slow: floods and kills: the DDS flood and the recorder and bridge input tests stay
@pytest.mark.slow
def test_policy_node_sigkill_bridge_holds_and_a_restarted_node_continues_the_rollout(
    run, policy, tmp_path
):
    bag = tmp_path / 'bag'
    rec = run.start('recorder', RECORDER_MODULE, {'bag': str(bag)})
    p1 = run.start('policy1', POLICY_MODULE, policy_params(str(policy), seed=5))
    bridge = run.start(
        'bridge',
        BRIDGE_MODULE,
        bridge_params(
            ENV_NAME,
            4,
            seed=5,
            action_timeout_s=TIMEOUT_S,
            max_consecutive_timeouts=0,
            wait_timeout_s=90.0,
        ),
    )
    run.until(lambda: records(bridge, 'EPISODE'), 120, 'the first episode')
    time.sleep(0.1)  # into episode 1
    t_kill = sigkill(p1)
    done_before = len(records(bridge, 'EPISODE'))
    # the bridge holds: a timeout warning, still running, no episode finished for ~2 timeouts
    run.until(
        lambda: any('no valid action chunk' in ln for ln in bridge.stderr_tail),
        10,
        'the bridge to report a timeout',
    )
    time.sleep(2 * TIMEOUT_S)
    assert bridge.poll() is None, run.dump()
    p2 = run.start('policy2', POLICY_MODULE, policy_params(str(policy), seed=5))
    assert run.wait_exit(bridge, 120) == 0, run.dump()
    rec.signal(signal.SIGINT)
    p2.signal(signal.SIGINT)
    assert run.wait_exit(rec, 30) == 0 and run.wait_exit(p2, 30) == 0, run.dump()
    assert run.wait_exit(p1, 5) == -signal.SIGKILL
    no_traceback(bridge, p2, rec)

    s = records(bridge, 'SUMMARY')[-1]
    assert not s.get('aborted') and s['episodes'] == 4 and s['rejected_chunks'] == 0, s
    T = s['timeouts']
    assert T >= 2 and sum(e['timeouts'] for e in s['per_episode']) == T, s
    assert all(e['timeouts'] == 0 for e in s['per_episode'][:done_before]), (
        'held only after the kill'
    )

    steps, chunks, episodes = bag_steps(bag)
    assert len(episodes) == 4 and len(steps) == s['steps'] == 4 * 200
    missing = _check_applied_actions(steps, chunks)
    holds = [i for i, st in enumerate(steps) if st['action_source'] == 'timeout_hold']
    # at most one chunk the bridge applied is not in the bag: the killed node's last, sent to the
    # bridge but not (yet) to the recorder when the kill came; its actions are in /sim/step
    last_before_kill = int(steps[holds[0] - 1]['obs_stamp_ns']) if holds else None
    assert missing in ([], [last_before_kill]), (missing, last_before_kill)
    assert len(holds) == T and holds == list(range(holds[0], holds[0] + T)), (
        'one stretch of hold steps, while no policy node answered'
    )
    # the bound: one hold per action_timeout_s from the kill to the restarted node's first answer
    # (a chunk logged just after the kill can be the killed node's last one, still in flight)
    first_new = min(log_t for log_t, _ in chunks.values() if log_t > p2.t_start * 1e9)
    down_s = first_new / 1e9 - t_kill
    assert T <= down_s / TIMEOUT_S + 1, (T, down_s)
    assert T >= (p2.t_start - t_kill) / TIMEOUT_S - 1, (T, p2.t_start - t_kill)
    # what was lost: exactly the held observations (unanswered, or answered after the timeout)
    from sim_bridge.analysis.core import analyze_bag

    rep, _ = analyze_bag(bag)
    lat = rep['latency']
    assert (
        lat['unanswered_observations'] + s['stale_chunks'] == T + len(missing)
        and s['stale_chunks'] <= 1
    ), (lat, s, missing)
    ap = rep['applied_actions']
    assert ap['steps'] == 800 and ap['bad'] == 0 and ap['differs_from_chunk'] == 0, ap
    assert (
        ap['equal_to_chunk'] + ap['chunk_not_in_bag'] == 800 - T and ap['chunk_not_in_bag'] <= 5
    ), ap
    assert rep['success']['episodes'] == 4 and all(e['agrees_with_steps'] for e in rep['episodes'])
    assert rep['chunk_usage']['timeout_hold_steps'] == T == rep['rejections']['episode_timeouts']
    assert rep['actions']['non_finite'] == 0 and rep['actions']['out_of_range'] == 0
    print(
        f'KILL policy node: {T} timeouts in {down_s:.2f} s without a policy node '
        f'(bound {down_s / TIMEOUT_S + 1:.1f}), {lat["unanswered_observations"]} observations '
        f'unanswered, {s["stale_chunks"]} stale; 4/4 episodes finished'
    )


# ---------------------------------------------------------------------------- bridge


# slow: more multi-process rollouts with kills; the policy-node kill and restart stays
@pytest.mark.slow
def test_bridge_sigkill_bag_keeps_every_finished_episode_new_bridge_is_answered_then_aborts_cleanly(
    run, policy, tmp_path
):
    """Bridge killed mid-rollout: the bag keeps every finished episode; the same policy node
    answers a new bridge; that bridge, when the policy node is then killed for good, stops after
    max_consecutive_timeouts with its SUMMARY."""
    bag = tmp_path / 'bag'
    rec = run.start('recorder', RECORDER_MODULE, {'bag': str(bag)})
    pol = run.start('policy', POLICY_MODULE, policy_params(str(policy), seed=2))
    b1 = run.start(
        'bridge1', BRIDGE_MODULE, bridge_params(ENV_NAME, 6, seed=2, wait_timeout_s=90.0)
    )
    run.until(lambda: len(records(b1, 'EPISODE')) >= 2, 120, 'two episodes')
    time.sleep(0.1)
    sigkill(b1)
    assert run.wait_exit(b1, 10) == -signal.SIGKILL
    finished = records(b1, 'EPISODE')
    assert 2 <= len(finished) < 6 and not records(b1, 'SUMMARY')
    # a new bridge, with its own recorder (sim time starts again at 0: another bag)
    bag2 = tmp_path / 'bag2'
    rec2 = run.start('recorder2', RECORDER_MODULE, {'bag': str(bag2)})
    b2 = run.start(
        'bridge2',
        BRIDGE_MODULE,
        bridge_params(
            ENV_NAME,
            4,
            seed=9,
            action_timeout_s=0.3,
            max_consecutive_timeouts=3,
            wait_timeout_s=90.0,
        ),
    )
    rec.signal(signal.SIGINT)
    assert run.wait_exit(rec, 30) == 0, run.dump()
    assert pol.poll() is None, 'the policy node outlives its bridge'

    # bag 1: complete (rosbags' seeking reader needs the footer and summary), every finished
    # episode in it exactly as the bridge reported it, the cut one reported as incomplete
    steps, chunks, episodes = bag_steps(bag)
    assert _check_applied_actions(steps, chunks) == [], (
        'the policy node lived: the bag has every chunk'
    )
    assert [
        (
            int(e['episode']),
            int(e['seed']),
            int(e['length']),
            float(e['return']),
            bool(int(e['success'])),
        )
        for e in episodes
    ] == [(e['episode'], e['seed'], e['length'], e['return'], e['success']) for e in finished]
    from sim_bridge.analysis.core import analyze_bag

    rep, _ = analyze_bag(bag)
    assert rep['complete'] and not rep['truncated']
    assert rep['success']['episodes'] == len(finished)
    assert all(e['agrees_with_steps'] for e in rep['episodes'])
    assert [e['episode'] for e in rep['incomplete_episodes']] in ([len(finished)], []), rep[
        'incomplete_episodes'
    ]
    assert rep['chunk_usage']['timeout_hold_steps'] == 0

    # bridge 2 is answered by the same policy node process; then that node dies for good
    run.until(lambda: records(b2, 'EPISODE'), 120, "the new bridge's first episode")
    time.sleep(0.1)
    t_kill = sigkill(pol)
    assert run.wait_exit(b2, 30) == 3, run.dump()
    t_exit = time.time()
    rec2.signal(signal.SIGINT)
    assert run.wait_exit(rec2, 30) == 0, run.dump()
    no_traceback(rec, b2, rec2)
    eps = records(b2, 'EPISODE')
    s2 = records(b2, 'SUMMARY')[-1]
    assert (
        s2['aborted'] and s2['exit_code'] == 3 and 'consecutive action timeouts' in s2['error']
    ), s2
    assert s2['timeouts'] == 3 and s2['episodes'] == len(eps) >= 1 and s2['rejected_chunks'] == 0, (
        s2
    )
    assert [e['episode'] for e in s2['per_episode']] == [e['episode'] for e in eps]
    assert all(e['timeouts'] == 0 for e in eps), 'answered until the kill'
    assert t_exit - t_kill < 3 * 0.3 + 5.0, 'gave up after 3 timeouts, not later'
    errors = [ln for ln in b2.stderr_tail if '[ERROR]' in ln]
    assert len(errors) == 1 and 'consecutive action timeouts' in errors[0], errors
    steps2, chunks2, episodes2 = bag_steps(bag2)
    # every applied action is in bag 2; its chunks may start late: the bridge's start-up gate
    # counts the readers of the policy node's chunks, and bridge 1 (SIGKILLed: counted until its
    # DDS lease runs out) and recorder 1 stand in for recorder 2 until it has matched the policy
    # node (README, Reliability); besides those, only the killed node's last chunk may be missing
    missing2 = _check_applied_actions(steps2, chunks2)
    policy_obs = list(
        dict.fromkeys(int(st['obs_stamp_ns']) for st in steps2 if st['action_source'] == 'policy')
    )
    late = [t for t in missing2 if t < min(chunks2, default=2**63)]
    assert late == policy_obs[: len(late)], 'chunks missing at the start only'
    assert missing2[len(late) :] in ([], [policy_obs[-1]]), (missing2, policy_obs[-3:])
    assert len(episodes2) == len(eps) and len(steps2) == s2['steps']
    assert [st['action_source'] for st in steps2[-3:]] == ['timeout_hold'] * 3
    assert all(st['action_source'] == 'policy' for st in steps2[:-3]), (
        'three holds, the last steps: nothing applied after them'
    )
    print(
        f'KILL bridge: {len(finished)} finished episodes all in the bag ({len(steps)} steps); '
        f'a new bridge ran {len(eps)} episode(s) on the same policy node, then aborted '
        f'{t_exit - t_kill:.2f} s after the policy node was killed'
    )


# ---------------------------------------------------------------------------- longer (-m slow)


@pytest.mark.slow
def test_policy_node_killed_and_restarted_three_times_in_one_rollout(run, policy, tmp_path):
    """Each outage costs one hold per action_timeout_s, within the bound; the rollout finishes."""
    bag = tmp_path / 'bag'
    rec = run.start('recorder', RECORDER_MODULE, {'bag': str(bag)})
    pol = run.start('policy0', POLICY_MODULE, policy_params(str(policy), seed=7))
    bridge = run.start(
        'bridge',
        BRIDGE_MODULE,
        bridge_params(
            ENV_NAME,
            8,
            seed=7,
            action_timeout_s=TIMEOUT_S,
            max_consecutive_timeouts=0,
            wait_timeout_s=90.0,
        ),
    )
    outages = []
    for k in (1, 3, 5):
        run.until(lambda: len(records(bridge, 'EPISODE')) >= k, 180, f'episode {k}')
        time.sleep(0.1)
        t_kill = sigkill(pol)
        time.sleep(1.0)
        pol = run.start(f'policy{k}', POLICY_MODULE, policy_params(str(policy), seed=7))
        outages.append((t_kill, pol.t_start))
        run.until(lambda: 'READY' in pol.stdout_lines, 120, 'the restarted policy node')
    assert run.wait_exit(bridge, 180) == 0, run.dump()
    rec.signal(signal.SIGINT)
    pol.signal(signal.SIGINT)
    assert run.wait_exit(rec, 30) == 0 and run.wait_exit(pol, 30) == 0, run.dump()
    no_traceback(bridge, rec, pol)
    s = records(bridge, 'SUMMARY')[-1]
    assert s['episodes'] == 8 and not s.get('aborted'), s
    steps, chunks, _ = bag_steps(bag)
    missing = _check_applied_actions(steps, chunks)
    holds = [i for i, st in enumerate(steps) if st['action_source'] == 'timeout_hold']
    assert len(holds) == s['timeouts']
    # only a killed node's last chunk may be missing (one per kill, the one before its holds)
    before_holds = {
        int(steps[i - 1]['obs_stamp_ns'])
        for i in holds
        if steps[i - 1]['action_source'] == 'policy'
    }
    assert set(missing) <= before_holds and len(missing) <= 3, (missing, before_holds)
    stretches = [[holds[0]]]
    for i in holds[1:]:
        if i == stretches[-1][-1] + 1:
            stretches[-1].append(i)
        else:
            stretches.append([i])
    assert len(stretches) == 3, [len(x) for x in stretches]
    for stretch, (t_kill, t_new) in zip(stretches, outages):
        first_new = min(log_t for log_t, _ in chunks.values() if log_t > t_new * 1e9) / 1e9
        assert len(stretch) <= (first_new - t_kill) / TIMEOUT_S + 1, (
            len(stretch),
            first_new - t_kill,
        )
    print(f'KILL policy node x3: holds per outage {[len(x) for x in stretches]}, 8/8 episodes')


@pytest.mark.slow
def test_whole_run_sigkilled_recover_keeps_every_episode_finished_before_the_last_flush(
    run, policy, tmp_path
):
    """Recorder, policy node and bridge SIGKILLed together (a crashed launch): `laser-bag recover`
    rewrites a bag holding every episode that ended more than 1.1 * flush_every_s (+ slack)
    before."""
    bag = tmp_path / 'bag'
    flush_s = 0.25
    rec = run.start('recorder', RECORDER_MODULE, {'bag': str(bag), 'flush_every_s': flush_s})
    pol = run.start('policy', POLICY_MODULE, policy_params(str(policy), seed=3))
    bridge = run.start(
        'bridge', BRIDGE_MODULE, bridge_params(ENV_NAME, 50, seed=3, wait_timeout_s=90.0)
    )
    run.until(lambda: len(records(bridge, 'EPISODE')) >= 3, 180, 'three episodes')
    safe = records(bridge, 'EPISODE')
    time.sleep(1.1 * flush_s + 1.0)
    for c in (rec, bridge, pol):
        sigkill(c)
    for c in (rec, bridge, pol):
        assert run.wait_exit(c, 10) == -signal.SIGKILL
    printed = records(bridge, 'EPISODE')
    r = subprocess.run(
        [
            sys.executable,
            '-m',
            'sim_bridge.bag',
            'recover',
            str(bag),
            '--out',
            str(tmp_path / 'rec'),
            '--json',
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    assert not report['complete'] and report['total'] > 0
    _, _, episodes = bag_steps(tmp_path / 'rec')
    got = [(int(e['episode']), float(e['return'])) for e in episodes]
    assert got == [(e['episode'], e['return']) for e in printed[: len(got)]], 'a prefix, as printed'
    assert len(got) >= len(safe), (len(got), len(safe))
    from sim_bridge.analysis.core import analyze_bag

    rep, _ = analyze_bag(tmp_path / 'rec')
    assert rep['complete'] and rep['success']['episodes'] == len(got)
    assert all(e['agrees_with_steps'] for e in rep['episodes'])
    print(
        f'KILL everything: {len(printed)} episodes printed, {len(safe)} finished > '
        f'{1.1 * flush_s + 1.0:.2f} s before the kill, {len(got)} in the recovered bag'
    )


# ---------------------------------------------------------------------------- recorder discovery


# slow: more multi-process rollouts with kills; the policy-node kill and restart stays
@pytest.mark.slow
def test_recorder_keeps_chunks_sent_before_it_discovered_the_publisher_not_those_before_it_started(
    run, tmp_path
):
    """A (re)started policy node answers a waiting bridge at once; the recorder may discover it
    later than the bridge (seen once under load: a restarted node's chunks missing from the bag).
    /laser/action_chunk is transient-local, so the chunks sent before the match still reach the
    recorder; those published before the recording started are not part of it."""
    rec1 = run.start(
        'recorder1',
        RECORDER_MODULE,
        {'bag': str(tmp_path / 'bag1'), 'topics': ['/laser/action_chunk']},
    )
    run.until(lambda: any(ln.startswith('RECORDING') for ln in rec1.stdout_lines), 60, 'recorder1')
    burst = Child(
        'burst',
        [sys.executable, str(REPO / 'tests' / 'faults' / 'chunk_burst.py'), '20', '100'],
        run.env,
        run.events,
        cwd=str(REPO),
    )
    run.children.append(burst)
    # sent before any reader can have matched it (discovery takes a round trip at least)
    run.until(lambda: 'PUBLISHED 20' in burst.stdout_lines, 60, 'the burst')
    run.until(lambda: 'ACKED 1' in burst.stdout_lines, 60, 'recorder1 to match and take the burst')
    rec2 = run.start(
        'recorder2',
        RECORDER_MODULE,
        {'bag': str(tmp_path / 'bag2'), 'topics': ['/laser/action_chunk']},
    )
    run.until(lambda: any(ln.startswith('RECORDING') for ln in rec2.stdout_lines), 60, 'recorder2')
    # (discovery of a new participant took over 3 s on a loaded 2-core VM: wait for it)
    run.until(
        lambda: 'ACKED 2' in burst.stdout_lines, 60, 'recorder2 to match and take the history'
    )
    time.sleep(0.5)  # acknowledged, then taken and handed to the recorder's callback
    for c in (rec1, rec2, burst):
        c.signal(signal.SIGINT)
    assert all(run.wait_exit(c, 30) == 0 for c in (rec1, rec2, burst)), run.dump()
    no_traceback(rec1, rec2, burst)
    got = [
        int(m.header.stamp.sec)
        for t, _, m in read_bag(tmp_path / 'bag1')
        if t == '/laser/action_chunk'
    ]
    assert got == list(range(100, 120)), got
    assert not [t for t, _, _ in read_bag(tmp_path / 'bag2') if t == '/laser/action_chunk']
    assert any(
        'published before the recording started' in ln and '/laser/action_chunk 20' in ln
        for ln in rec2.stderr_tail
    ), '\n'.join(rec2.stderr_tail)
