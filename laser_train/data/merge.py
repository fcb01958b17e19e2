"""``laser-data merge``: one dataset from the episodes of several (regenerated + recorded).

    laser-data merge data/cube-single-play-v0.npz data/recorded.npz \\
        --env cube-single-play-singletask-task2-v0 --out data/mix.npz [--repeat 1 20]

Each input is validated as the loader validates it (``load.validate_file`` against ``--env``),
then its episodes are concatenated, whole and in order, ``--repeat`` times each (default once):
a file of 50 recorded episodes beside one of 1000 play episodes can be given more weight
without changing the trainer, which samples transitions uniformly. Keys: OGBench's
(``observations``, ``actions``, ``terminals``, ``qpos``, ``qvel``, ``button_states`` where the
env needs them), float32 as in OGBench's files; ``hold_actions`` is kept when any input has it
(False for rows of inputs without it: no bridge ever held them). Inputs' ``-val.npz`` files are
merged the same way when every input has one (else no ``-val`` file, and the loader says so).

``FILE.json`` beside the output states the proportions: per source its path, sha256, episodes,
transitions, repeat and share of the merged transitions -- the figure a run trained on the file
inherits (the run records the merged file's sha256).
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np

from laser_train.data.digest import file_sha256

FLOAT32_KEYS = ('observations', 'actions', 'qpos', 'qvel')
FLAG_KEY = 'hold_actions'


class MergeError(ValueError):
    """A merge that cannot be done (one-line message)."""


def _read(path: str, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        out = {k: npz[k] for k in keys}
        if FLAG_KEY in npz.files:
            out[FLAG_KEY] = npz[FLAG_KEY].astype(bool)
    return out


def merge_arrays(
    parts: list[dict[str, np.ndarray]], keys: tuple[str, ...], repeats: list[int]
) -> dict[str, np.ndarray]:
    """Concatenate whole files ``repeats[i]`` times each; float keys in float32, terminals bool."""
    with_flag = any(FLAG_KEY in p for p in parts)
    out: dict[str, np.ndarray] = {}
    for k in keys + ((FLAG_KEY,) if with_flag else ()):
        pieces = []
        for p, r in zip(parts, repeats):
            a = p[k] if k in p else np.zeros(len(p['terminals']), dtype=bool)
            if k in FLOAT32_KEYS and a.dtype != np.uint8:
                a = a.astype(np.float32, copy=False)
            elif k in ('terminals', FLAG_KEY):
                a = a.astype(bool, copy=False)
            pieces += [a] * r
        out[k] = np.concatenate(pieces)
    return out


def _counts(arrays: dict[str, np.ndarray]) -> tuple[int, int]:
    episodes = int(arrays['terminals'].astype(bool).sum())
    # transitions: one row per episode less (the last row has no next observation)
    return episodes, int(len(arrays['terminals'])) - episodes


def merge_files(
    inputs: list[str],
    out: str,
    *,
    env_name: str,
    repeats: list[int] | None = None,
    argv: list[str] | None = None,
) -> dict[str, Any]:
    """Write ``out`` (+ ``-val.npz``) and ``out``.json; return the summary (module docstring)."""
    from laser_train.data.generate import write_npz
    from laser_train.data.load import required_keys, val_path_for, validate_file
    from laser_train.evaluate import make_eval_env

    repeats = [1] * len(inputs) if repeats is None else list(repeats)
    if len(repeats) != len(inputs):
        raise MergeError(f'--repeat has {len(repeats)} values for {len(inputs)} inputs')
    if any(r < 1 for r in repeats):
        raise MergeError(f'--repeat values must be >= 1, got {repeats}')
    if not out.endswith('.npz'):
        raise MergeError(f'{out}: the output must be a .npz file')
    targets = {'train': out, 'val': val_path_for(out), 'json': out[: -len('.npz')] + '.json'}
    for p in targets.values():
        if os.path.exists(p):
            raise MergeError(f'{p} already exists; remove it or choose another --out')
    if os.path.abspath(out) in {os.path.abspath(p) for p in inputs}:
        raise MergeError(f'{out}: the output is one of the inputs')
    env = make_eval_env(env_name)
    keys = required_keys(env_name)
    with_val = all(os.path.isfile(val_path_for(p)) and val_path_for(p) != p for p in inputs)
    summary: dict[str, Any] = {
        'env': env_name,
        'train_path': out,
        'val_path': targets['val'] if with_val else None,
        'sources': [],
    }
    for split in ('train', 'val') if with_val else ('train',):
        paths = inputs if split == 'train' else [val_path_for(p) for p in inputs]
        for p in paths:
            validate_file(p, env, env_name)
        parts = [_read(p, keys) for p in paths]
        merged = merge_arrays(parts, keys, repeats)
        write_npz(targets[split], merged)
        if split == 'train':
            summary['sources'] = _proportions(paths, parts, repeats)
        del parts, merged
    summary['metadata_path'] = targets['json']
    written = [targets['train']] + ([targets['val']] if with_val else [])
    digests = {os.path.basename(p): file_sha256(p) for p in written}
    meta = dict(summary, command=argv, sha256=digests)
    tmp = targets['json'] + '.tmp'
    with open(tmp, 'w') as f:
        json.dump(meta, f, indent=2, sort_keys=True)
        f.write('\n')
    os.replace(tmp, targets['json'])
    return summary


def _proportions(paths: list[str], parts: list[dict], repeats: list[int]) -> list[dict[str, Any]]:
    rows = []
    for p, a, r in zip(paths, parts, repeats):
        eps, trans = _counts(a)
        rows.append(
            {
                'path': p,
                'sha256': file_sha256(p),
                'episodes': eps,
                'transitions': trans,
                'repeat': r,
                'hold_actions': int(a[FLAG_KEY].sum()) if FLAG_KEY in a else 0,
            }
        )
    total = sum(row['transitions'] * row['repeat'] for row in rows)
    for row in rows:
        row['share_of_transitions'] = row['transitions'] * row['repeat'] / total if total else 0.0
    return rows


def merged_sources(path: str, sha256: str) -> list[dict[str, Any]] | None:
    """The proportions ``laser-data merge`` recorded for the dataset file ``path`` (its
    ``FILE.json``'s ``sources``), or None for a file that is not a merge. A record whose sha256 for
    the file is not ``sha256`` (the file was replaced after the merge) is not the file's: None."""
    record = path[: -len('.npz')] + '.json' if path.endswith('.npz') else None
    if record is None or not os.path.isfile(record):
        return None
    try:
        with open(record) as f:
            meta = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or not isinstance(meta.get('sources'), list):
        return None
    if (meta.get('sha256') or {}).get(os.path.basename(path)) != sha256:
        return None
    keep = ('path', 'sha256', 'episodes', 'transitions', 'repeat', 'share_of_transitions')
    return [{k: s.get(k) for k in keep} for s in meta['sources'] if isinstance(s, dict)]
