"""Rollout bags (MCAP) -> an OGBench-layout dataset: what was deployed and recorded becomes data.

    laser-data from-bags bags/run1 bags/run2.mcap --out data/recorded.npz [--val 0.1] [--env E]

Every complete episode of the bags becomes one episode of the file, in the layout
``laser-data generate`` writes and ``laser_train.data.load`` reads: for an episode of ``L``
steps, ``L + 1`` rows

* ``observations[0]`` the reset observation (``/sim/step``'s ``prev_observation`` at step 1),
  ``observations[k]`` the observation after step ``k`` (its ``observation``), so that OGBench's
  loader pairs ``(s_k, a_k, s_{k+1})`` exactly as the bridge stepped them;
* ``actions[k]`` the action the simulation applied at step ``k + 1`` (``/sim/step``'s ``action``,
  float32 exact, hold actions included); the last row's action is zeros (OGBench's loader drops
  that row's transition, which has no next observation);
* ``qpos``, ``qvel`` the MuJoCo state of each row (``prev_qpos``/``prev_qvel`` at step 1, then
  ``qpos``/``qvel``), which OGBench's single-task relabelling reads;
* ``terminals`` True at the last row; ``hold_actions`` True where the bridge applied its timeout
  hold (zeros) instead of a policy action.

Rewards and masks are not stored: OGBench computes them from ``qpos`` at load time
(``ogbench.relabel_utils.relabel_dataset``: ``r(s) = #cubes at target - #cubes``, mask 0 where all
are), so transition ``k`` gets ``r(s_k)``, the state it leaves. The bridge's env is the same
single-task env, registered with ``success_timing='pre'``: its ``step`` computes reward, success
and termination (``compute_reward`` / ``_compute_successes``, the same function) on the state
*before* the action, so ``/sim/step``'s reward and success of the step that applied ``a_k`` are
``r(s_k)`` too: row for row the values OGBench's loader gives. The converter checks this on every
step (from the float32 ``qpos`` the file holds) and reports the count that disagree
(``reward_check``).

Refused with one line per bag: no ``/sim/step`` state (a bridge that does not publish it),
another env than the first bag's (or ``--env``), other observation/action/state sizes, mixed
sources (two runs' steps in one bag, several robots' step topics, a policy that changed within the
bag). Skipped with one line per episode: cut short (no ``/sim/episode`` summary, steps missing,
last step neither terminated nor truncated), bad values. ``--val F`` puts the last
``round(F * N)`` episodes (at least 1) in ``FILE-val.npz``. Beside the file, ``FILE.json``:
the command, each bag's files with their sha256, what was used or skipped and why, counts, the
reward check, library versions and per-episode digests (``laser-data digest``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from laser_train.data.digest import file_sha256

STEP_TOPIC = '/sim/step'
EPISODE_TOPIC = '/sim/episode'
DIAGNOSTICS_TOPIC = '/diagnostics'
STATE_KEYS = ('observation', 'qpos', 'qvel')
RESET_KEYS = ('prev_observation', 'prev_qpos', 'prev_qvel')
ROW_KEYS = ('observations', 'qpos', 'qvel')  # dataset key of each state key, in that order


class FromBagsError(ValueError):
    """A conversion that cannot be done (one-line message)."""


class Skip(ValueError):
    """An episode or a bag left out (one-line reason)."""


@dataclass
class BagContent:
    """What one bag holds that a dataset needs: steps and summaries by episode."""

    path: str
    files: list[Path]
    steps: dict[int, dict[int, dict[str, str]]] = field(default_factory=dict)
    summaries: dict[int, dict[str, str]] = field(default_factory=dict)
    policies: set[str] = field(default_factory=set)  # weights sha256 on /diagnostics
    other_step_topics: set[str] = field(default_factory=set)
    repeated_steps: int = 0
    truncated: bool = False


def read_bag(path: str) -> BagContent:
    """One streaming pass over a bag (rosbag2 directory or ``.mcap``); a bag cut at any byte
    (a killed recorder) gives what it holds up to there."""
    from sim_bridge.analysis import cdr
    from sim_bridge.analysis.mcapstream import McapStream
    from sim_bridge.bag import resolve_bag_files

    try:
        _, files, _ = resolve_bag_files(path)
    except FileNotFoundError as e:
        raise Skip(str(e)) from None
    bag = BagContent(path=str(path), files=files)

    def on_step(buf, s, e, _log):
        vals = _status(cdr.decode_diagnostic_array(buf, s, e)[1], 'sim_bridge/step')
        if vals is None:
            return
        ep = bag.steps.setdefault(int(vals['episode']), {})
        k = int(vals['step'])
        bag.repeated_steps += k in ep
        ep[k] = vals

    def on_episode(buf, s, e, _log):
        vals = _status(cdr.decode_diagnostic_array(buf, s, e)[1], 'sim_bridge/episode')
        if vals is not None:
            old = bag.summaries.setdefault(int(vals['episode']), vals)
            bag.repeated_steps += old != vals  # a second summary of "the same" episode

    def on_diag(buf, s, e, _log):
        for st in cdr.decode_diagnostic_array(buf, s, e)[1]:
            if st[1] == 'laser_policy_node' and st[4].get('weights_sha256'):
                bag.policies.add(st[4]['weights_sha256'])

    handlers = {STEP_TOPIC: on_step, EPISODE_TOPIC: on_episode, DIAGNOSTICS_TOPIC: on_diag}

    def on_channel(ch):
        if ch.topic != STEP_TOPIC and ch.topic.endswith(STEP_TOPIC):
            bag.other_step_topics.add(ch.topic)
        return handlers.get(ch.topic)

    for f in files:
        res = McapStream(f, on_channel).scan()
        bag.truncated |= bool(res.truncated)
    return bag


def _status(statuses, name: str) -> dict[str, str] | None:
    for st in statuses:
        if st[1] == name:
            return st[4]
    return None


# ---------------------------------------------------------------------------------------------
# Episodes
# ---------------------------------------------------------------------------------------------


@dataclass
class Dims:
    env: str
    observation: int
    action: int
    qpos: int
    qvel: int


def check_env_supported(env_name: str) -> None:
    """:class:`FromBagsError` for an env whose dataset needs what ``/sim/step`` does not carry
    (scene, puzzle: their rewards read the buttons)."""
    from laser_train.data.load import required_keys

    missing = [k for k in required_keys(env_name) if k not in DATASET_KEYS]
    if missing:
        raise FromBagsError(
            f'{env_name}: its dataset needs {", ".join(missing)}, which the bridge does not '
            'record; from-bags converts cube tasks'
        )


def env_dims(env_name: str) -> tuple[Any, Dims]:
    """The single-task env (for OGBench's relabelling) and its sizes."""
    from laser_train.evaluate import make_eval_env

    check_env_supported(env_name)
    try:
        env = make_eval_env(env_name)
    except Exception as e:  # noqa: BLE001  (unknown name: one line)
        raise FromBagsError(
            f'cannot make env {env_name!r}: {type(e).__name__}: {" ".join(str(e).split())[:200]}'
        ) from None
    data = env.unwrapped._data
    return env, Dims(
        env_name,
        int(np.prod(env.observation_space.shape)),
        int(np.prod(env.action_space.shape)),
        int(data.qpos.size),
        int(data.qvel.size),
    )


def _values(vals: dict[str, str], key: str, n: int, where: str) -> np.ndarray:
    text = vals.get(key)
    if text is None:
        raise Skip(f'{where}: no {key!r} in /sim/step')
    try:
        a = np.array([float(x) for x in text.split(',')], dtype=np.float64)
    except ValueError:
        raise Skip(f'{where}: {key!r} is not a list of numbers') from None
    if a.size != n:
        raise Skip(f'{where}: {key!r} has {a.size} values, expected {n}')
    if not np.isfinite(a).all():
        raise Skip(f'{where}: {key!r} has non-finite values')
    return a


def episode_arrays(
    ep: int, steps: dict[int, dict[str, str]], summary: dict[str, str] | None, dims: Dims
) -> dict[str, np.ndarray]:
    """The ``L + 1`` rows of one recorded episode (module docstring), with the bridge's per-step
    ``step_rewards`` / ``step_successes`` for the reward check; :class:`Skip` if incomplete."""
    where = f'episode {ep}'
    if summary is None:
        raise Skip(
            f'{where}: no /sim/episode summary (cut short: the bridge or the recorder '
            f'stopped mid-episode), {len(steps)} steps left out'
        )
    length = int(summary.get('length', -1))
    if length < 1 or sorted(steps) != list(range(1, length + 1)):
        raise Skip(f'{where}: {len(steps)} of its {length} steps recorded (cut short)')
    last = steps[length]
    if last.get('terminated') != '1' and last.get('truncated') != '1':
        raise Skip(f'{where}: its last step is neither terminated nor truncated (cut short)')
    sizes = {'observation': dims.observation, 'qpos': dims.qpos, 'qvel': dims.qvel}
    rows = {
        k: [_values(steps[1], 'prev_' + s, sizes[s], where + ' step 1')]
        for k, s in zip(ROW_KEYS, STATE_KEYS)
    }
    actions, holds, rewards, successes = [], [], [], []
    for k in range(1, length + 1):
        v, at = steps[k], f'{where} step {k}'
        for key, s in zip(ROW_KEYS, STATE_KEYS):
            rows[key].append(_values(v, s, sizes[s], at))
        a = _values(v, 'action', dims.action, at)
        if np.abs(a).max() > 1.0:
            raise Skip(f'{at}: applied action outside [-1, 1]')
        actions.append(a)
        holds.append(v.get('action_source') == 'timeout_hold')
        rewards.append(float(v.get('reward', 'nan')))
        successes.append(v.get('success') == '1')
    actions.append(np.zeros(dims.action))  # the last row's: never part of a transition
    holds.append(False)
    out = {k: np.asarray(r, dtype=np.float32) for k, r in rows.items()}
    out.update(
        actions=np.asarray(actions, dtype=np.float32),
        terminals=np.arange(length + 1) == length,
        hold_actions=np.asarray(holds, dtype=bool),
        step_rewards=np.asarray(rewards),
        step_successes=np.asarray(successes),
    )
    return out


def check_bag(bag: BagContent, env_name: str | None) -> str:
    """The bag's env name; :class:`Skip` (one line) for a bag that cannot be converted."""
    if bag.other_step_topics:
        raise Skip(
            f'{bag.path}: mixed sources: steps of several robots '
            f'({", ".join(sorted(bag.other_step_topics))}); '
            'record one robot per bag'
        )
    if not bag.steps:
        raise Skip(f'{bag.path}: no {STEP_TOPIC} messages')
    if bag.repeated_steps:
        raise Skip(
            f'{bag.path}: mixed sources: {bag.repeated_steps} steps or summaries recorded '
            'twice (two runs in one bag)'
        )
    if len(bag.policies) > 1:
        raise Skip(
            f'{bag.path}: mixed sources: the policy changed within the bag (weights sha256 '
            f'{", ".join(sorted(p[:12] for p in bag.policies))})'
        )
    envs = {s.get('env', '') for s in bag.summaries.values()}
    if len(envs) > 1:
        raise Skip(f'{bag.path}: mixed sources: episodes of {", ".join(sorted(envs))}')
    if not envs:
        raise Skip(f'{bag.path}: no {EPISODE_TOPIC} summary: no episode is complete')
    env = envs.pop()
    if env_name is not None and env != env_name:
        raise Skip(f'{bag.path}: recorded in {env}, converting {env_name}')
    first = bag.steps[min(bag.steps)]
    if not any('qpos' in v for v in first.values()):
        raise Skip(
            f'{bag.path}: {STEP_TOPIC} carries no state (observation, qpos, qvel): recorded '
            'by a bridge that does not publish it'
        )
    return env


def _size_check(bag: BagContent, dims: Dims) -> None:
    """Another observation/action/state size: the whole bag is refused (not each episode)."""
    v = next(iter(bag.steps[min(bag.steps)].values()))
    for key, n in (
        ('observation', dims.observation),
        ('action', dims.action),
        ('qpos', dims.qpos),
        ('qvel', dims.qvel),
    ):
        got = len(v.get(key, '').split(',')) if v.get(key) else 0
        if got != n:
            raise Skip(f'{bag.path}: {key} of {got} values, {dims.env} has {n}')


# ---------------------------------------------------------------------------------------------
# Whole conversion
# ---------------------------------------------------------------------------------------------


def collect(bags: list[str], env_name: str | None, log=print) -> tuple[str, Any, list, list]:
    """Read and check every bag: ``(env_name, env, episodes, bag records)``; one ``log`` line per
    bag refused or episode skipped."""
    if env_name is not None:
        check_env_supported(env_name)
    env = dims = None
    episodes: list[tuple[int, int, dict[str, np.ndarray], dict[str, str]]] = []
    records: list[dict[str, Any]] = []
    for i, path in enumerate(bags):
        rec: dict[str, Any] = {'path': str(path), 'used': [], 'skipped': [], 'refused': None}
        records.append(rec)
        try:
            bag = read_bag(path)
            rec['files'] = [
                {'name': f.name, 'bytes': f.stat().st_size, 'sha256': file_sha256(str(f))}
                for f in bag.files
            ]
            rec.update(
                truncated=bag.truncated,
                policy_weights_sha256=sorted(bag.policies),
                episodes_in_bag=len(set(bag.steps) | set(bag.summaries)),
            )
            name = check_bag(bag, env_name)
            if env is None:
                env_name = name
                env, dims = env_dims(name)
            _size_check(bag, dims)
        except Skip as e:
            rec['refused'] = str(e)
            log(f'refused {e}')
            continue
        for ep in sorted(set(bag.steps) | set(bag.summaries)):
            try:
                arrays = episode_arrays(ep, bag.steps.get(ep, {}), bag.summaries.get(ep), dims)
            except Skip as e:
                rec['skipped'].append(str(e))
                log(f'skipped {path}: {e}')
                continue
            rec['used'].append(ep)
            episodes.append((i, ep, arrays, bag.summaries[ep]))
    if not episodes:
        raise FromBagsError('no complete episode in the bags: nothing to write')
    return env_name, env, episodes, records


def reward_check(env_name: str, env, episodes: list) -> dict[str, int]:
    """OGBench's relabelled reward/success of each transition's state ``s_k`` (from the float32
    ``qpos`` the file holds) against the bridge's ``/sim/step`` reward and success of the step
    that applied ``a_k`` (both of the state before the action: module docstring)."""
    from ogbench.relabel_utils import relabel_dataset

    rows = {'qpos': np.concatenate([a['qpos'][:-1] for _, _, a, _ in episodes])}
    # relabel_dataset wants the env name without the dataset type (as make_env_and_datasets passes)
    splits = env_name.split('-')
    pos = splits.index('singletask')
    relabel_dataset('-'.join(splits[: pos - 1] + splits[pos:]), env, rows)
    rewards = np.concatenate([a['step_rewards'] for _, _, a, _ in episodes])
    succ = np.concatenate([a['step_successes'] for _, _, a, _ in episodes])
    return {
        'steps': int(rewards.size),
        'reward_mismatches': int((rows['rewards'] != rewards).sum()),
        'success_mismatches': int(((rows['masks'] == 0) != succ).sum()),
    }


DATASET_KEYS = ('observations', 'actions', 'terminals', 'qpos', 'qvel', 'hold_actions')


def _concat(episodes: list) -> dict[str, np.ndarray]:
    return {k: np.concatenate([a[k] for _, _, a, _ in episodes]) for k in DATASET_KEYS}


def val_count(n: int, fraction: float) -> int:
    """Episodes for ``-val.npz``: ``round(fraction * n)``, at least 1 when ``fraction`` > 0, and
    never all of them."""
    if not 0 <= fraction < 1 or math.isnan(fraction):
        raise FromBagsError(f'--val must be in [0, 1), got {fraction:g}')
    if fraction == 0:
        return 0
    k = max(1, round(fraction * n))
    if k >= n:
        raise FromBagsError(
            f'--val {fraction:g} leaves no training episode of {n}: record more '
            'episodes or lower --val'
        )
    return k


def convert(
    bags: list[str],
    out: str,
    *,
    env_name: str | None = None,
    val: float = 0.0,
    argv: list[str] | None = None,
    log=print,
) -> dict[str, Any]:
    """Write ``out`` (and ``out``-val.npz with ``val`` > 0) and ``out``.json; return the summary.
    Nothing is written over an existing file."""
    from laser_train.data.load import val_path_for, validate_file

    if not out.endswith('.npz'):
        raise FromBagsError(f'{out}: the output must be a .npz file')
    paths = {'train': out, 'val': val_path_for(out), 'json': out[: -len('.npz')] + '.json'}
    for p in paths.values():
        if os.path.exists(p):
            raise FromBagsError(f'{p} already exists; remove it or choose another --out')
    env_name, env, episodes, records = collect(bags, env_name, log)
    n_val = val_count(len(episodes), val)
    splits = {'train': episodes[: len(episodes) - n_val], 'val': episodes[len(episodes) - n_val :]}
    check = reward_check(env_name, env, episodes)
    if check['reward_mismatches'] or check['success_mismatches']:
        log(
            "warning: OGBench's relabelling disagrees with /sim/step on "
            f"{check['reward_mismatches']} rewards and {check['success_mismatches']} successes "
            f"of {check['steps']} steps"
        )
    from laser_train.data.generate import write_npz

    written = {}
    for split, eps in splits.items():
        if eps:
            write_npz(paths[split], _concat(eps))
            validate_file(paths[split], env, env_name)  # the loader's checks, before anyone trains
            written[split] = paths[split]
    summary = _summary(env_name, paths, written, splits, records, check)
    _write_provenance(summary, paths['json'], argv)
    summary['metadata_path'] = paths['json']
    return summary


def _summary(env_name, paths, written, splits, records, check) -> dict[str, Any]:
    def rows(eps, split):
        return [
            {
                'split': split,
                'bag': records[i]['path'],
                'episode': ep,
                'seed': int(s.get('seed', -1)),
                'length': int(s['length']),
                'success': s.get('success') == '1',
                'hold_actions': int(a['hold_actions'].sum()),
            }
            for i, ep, a, s in eps
        ]

    table = rows(splits['train'], 'train') + rows(splits['val'], 'val')
    return {
        'env': env_name,
        'train_path': written.get('train'),
        'val_path': written.get('val'),
        'train_episodes': len(splits['train']),
        'val_episodes': len(splits['val']),
        'transitions_train': sum(int(a['terminals'].size) - 1 for _, _, a, _ in splits['train']),
        'transitions_val': sum(int(a['terminals'].size) - 1 for _, _, a, _ in splits['val']),
        'successful_episodes': sum(e['success'] for e in table),
        'hold_actions': sum(e['hold_actions'] for e in table),
        'episodes_skipped': sum(len(r['skipped']) for r in records),
        'bags_refused': sum(r['refused'] is not None for r in records),
        'reward_check': check,
        'bags': records,
        'episodes': table,
    }


def _write_provenance(summary: dict[str, Any], path: str, argv: list[str] | None) -> None:
    """Like ``laser-data generate``'s: command, versions, machine, sha256 and episode digests."""
    import contextlib
    import importlib.metadata as md
    import json

    from laser_train.data.digest import file_digests
    from laser_train.data.generate import machine_description

    versions = {}
    for pkg in ('ogbench', 'mujoco', 'numpy', 'gymnasium'):
        with contextlib.suppress(md.PackageNotFoundError):
            versions[pkg] = md.version(pkg)
    files = {
        os.path.basename(p): file_digests(p)
        for p in (summary['train_path'], summary['val_path'])
        if p
    }
    meta = dict(
        summary,
        command=argv,
        versions=versions,
        machine=machine_description(),
        sha256={n: d['sha256'] for n, d in files.items()},
        episode_digests={n: d['episodes'] for n, d in files.items()},
    )
    tmp = path + '.tmp'
    with open(tmp, 'w') as f:
        json.dump(meta, f, indent=2, sort_keys=True)
        f.write('\n')
    os.replace(tmp, path)
