"""What a bridge reports: each step's ``/sim/step`` record, each episode's summary, the run's
``SUMMARY`` and the ``/diagnostics`` status (docs/topics.md), built from the bridge's counters
(``BridgeNode``) and its simulation's episode summaries. Pure functions of that state: the node
publishes and prints what they return.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np


def format_action(a: np.ndarray) -> str:
    """``/sim/step``'s ``action`` value: comma-separated, each value's shortest round-trip repr
    (float32 values, exact in float64): ``[float(x) for x in text.split(',')]`` gives back the
    applied action bit for bit."""
    return ','.join([repr(float(x)) for x in a])


def step_values(rec: Any, KV: Any) -> list[Any]:
    """The KeyValues of one ``/sim/step`` status (``rec``: Simulation's step record)."""
    vals = [
        KV(key='episode', value=str(rec.episode)),
        KV(key='step', value=str(rec.step)),
        KV(key='reward', value=repr(float(rec.reward))),
        KV(key='success', value=str(int(rec.success))),
        KV(key='terminated', value=str(int(rec.terminated))),
        KV(key='truncated', value=str(int(rec.truncated))),
        KV(key='obs_stamp_ns', value=str(rec.obs_stamp_ns)),
        KV(key='chunk_index', value=str(rec.chunk_index)),
        KV(key='action_source', value=rec.action_source),
        # the action applied, in the same message as the step: the bag holds every command
        # the simulation got even where the chunk that carried it was not recorded (a policy
        # node killed mid-publish reaches the bridge but not the recorder; a recorder that
        # matched the policy node late) -- sim_bridge.analysis checks it
        KV(key='action', value=format_action(rec.action)),
    ]
    # the state after the step (and the reset state at step 1): laser-data from-bags
    return vals + [KV(key=k, value=format_action(v)) for k, v in rec.state.items()]


def episode_json(s: Any) -> dict[str, Any]:
    """One finished episode (Simulation's summary) as the ``EPISODE`` line and the SUMMARY's
    ``per_episode`` entries give it."""
    tts = None if math.isnan(s.time_to_success) else int(s.time_to_success)
    return {
        'episode': s.episode,
        'seed': s.seed,
        'success': bool(s.success),
        'return': float(s.episode_return),
        'length': s.length,
        'time_to_success': tts,
        'rejected_actions': s.rejected_actions,
        'timeouts': s.timeouts,
    }


def percentiles(xs: 'deque[float]') -> dict[str, float] | None:
    """p50, p99 and mean in ms of durations in s (None: none)."""
    if not xs:
        return None
    a = np.asarray(xs) * 1e3
    return {
        'p50': round(float(np.percentile(a, 50)), 3),
        'p99': round(float(np.percentile(a, 99)), 3),
        'mean': round(float(a.mean()), 3),
        'n': int(a.size),
    }


def run_summary(b: Any) -> dict[str, Any]:
    """The bridge's ``SUMMARY {json}`` (``b``: the BridgeNode)."""
    eps = [episode_json(s) for s in b.sim.summaries]
    n = len(eps)
    busy = (b.t_last_step - b.t_first_obs) if (b.t_first_obs and b.t_last_step) else 0.0
    return {
        'env': b.sim.env_name,
        'seed': b.sim.seed,
        'mode': 'lockstep' if b.lockstep else 'realtime',
        'episodes': n,
        'successes': sum(e['success'] for e in eps),
        'success_rate': (sum(e['success'] for e in eps) / n) if n else None,
        'return_mean': (sum(e['return'] for e in eps) / n) if n else None,
        'length_mean': (sum(e['length'] for e in eps) / n) if n else None,
        'steps': b.steps,
        'policy_steps': b.policy_steps,
        **({'camera_frames': b.out.frames} if b.out.camera is not None else {}),
        'observations': b.observations,
        'timeouts': b.timeouts,
        'rejected_chunks': b.rejected,
        'stale_chunks': b.stale,
        'duplicate_chunks': b.duplicates,
        'late_chunks': b.late,
        'source_problem': b.sources.problem,
        'policy_env': b.policy_env,
        'run_s': busy,
        'steps_per_s': (b.steps / busy) if busy > 0 else None,
        # the policy's share of the run: observation out -> chunk in (ROS both ways + inference)
        'round_trip_ms': percentiles(b.round_trips),
        'per_episode': eps,
    }


def diagnostics_values(b: Any) -> dict[str, str]:
    """The key-values of the bridge's ``/diagnostics`` status."""
    sim, src = b.sim, b.sources
    v = {
        'env': sim.env_name,
        'seed': str(sim.seed),
        'mode': 'lockstep' if b.lockstep else 'realtime',
        'control_period_s': repr(float(b.p['control_period_s'])),
        'action_timeout_s': repr(b.timeout_s),
        'state': b.state,
        'episodes_done': str(len(sim.summaries)),
        'steps': str(b.steps),
        'observations': str(b.observations),
        'success_rate': repr(sum(s.success for s in sim.summaries) / len(sim.summaries))
        if sim.summaries
        else 'nan',
        'rejected_actions': str(b.rejected),
        **{f'rejected_{k}': str(n) for k, n in sorted(b.rejected_kinds.items())},
        'last_reject_reason': b.last_reject_reason,
        'timeouts': str(b.timeouts),
        'stale_chunks': str(b.stale),
        'duplicate_chunks': str(b.duplicates),
        'late_chunks': str(b.late),
        'action_chunk_publishers': str(src.chunk_publishers),
        'other_bridges': ', '.join(sorted(src.other_bridges)),
        'source_problem': src.problem,
        'policy_env': b.policy_env,
        'bridge_id': src.bridge_id,
        'observation_topic': b.out.obs.topic_name,
        'action_topic': b.chunk_sub.topic_name,
        'waiting_ticks': str(b.waiting_ticks),
    }
    if b.out.camera is not None:
        v['camera_frames'] = str(b.out.frames)
    return v


def diagnostics_level_and_message(b: Any) -> tuple[int, str]:
    """0 ok, 1 rejected chunks or timeouts, 2 a failure or mixed sources; and the one line."""
    level = 1 if (b.rejected or b.timeouts) else 0
    problem = b.sources.problem
    if b.exit_code or problem:
        level = 2
    msg = (
        f'{len(b.sim.summaries)} episodes, {b.steps} steps'
        + (f'; MIXED SOURCES: {problem}' if problem else '')
        + (f', {b.rejected} rejected chunks' if b.rejected else '')
        + (f', {b.timeouts} timeouts' if b.timeouts else '')
    )
    return level, msg
