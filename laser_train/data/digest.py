"""Per-episode content digests of a dataset file: where two regenerations of it part.

A file's sha256 says *whether* two regenerations differ; it cannot say *where*, and the other
file is usually gone (a new checkout, another machine). The digests of one file are small enough
(16 hex characters per episode, ~18 KB for OGBench's 1100 episodes) to be kept in the
repository beside a run, so a later machine that regenerates the data can find the first episode
that differs without the other file::

    laser-data digest data/cube-single-play-v0.npz --out digests.json
    laser-data digest data/cube-single-play-v0.npz --against digests.json

An episode ends at a ``terminals`` flag (OGBench's layout: every episode ends with one). Its
digest is the sha256 of the episode's rows of every array, in key order, with each array's key,
dtype and row shape, so it changes with any bit of content and does not depend on how the file
was compressed.
"""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np

DIGEST_HEX = (
    16  # 64 bits per episode: a chance collision is out of the question at 1e3-1e4 episodes
)


class DigestError(ValueError):
    """A file or a digest list that cannot be compared; the message is one line."""


def episode_bounds(terminals: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of every episode: each ends at a True ``terminals`` entry; trailing rows
    without one form a last, unfinished episode."""
    ends = np.flatnonzero(np.asarray(terminals).reshape(-1)) + 1
    starts = np.concatenate([[0], ends])
    stops = np.concatenate([ends, [len(terminals)]])
    return [(int(a), int(b)) for a, b in zip(starts, stops) if b > a]


def episode_digests(arrays: dict[str, np.ndarray]) -> list[str]:
    """One digest per episode over every array of ``arrays`` (all with the same number of rows)."""
    if 'terminals' not in arrays:
        raise DigestError("no 'terminals' array: episodes cannot be told apart")
    n = len(arrays['terminals'])
    keys = sorted(arrays)
    for k in keys:
        if len(arrays[k]) != n:
            raise DigestError(f"array '{k}' has {len(arrays[k])} rows, 'terminals' has {n}")
    digests = []
    for start, stop in episode_bounds(arrays['terminals']):
        h = hashlib.sha256()
        for k in keys:
            rows = np.ascontiguousarray(arrays[k][start:stop])
            h.update(f'{k}|{rows.dtype.str}|{rows.shape[1:]}|'.encode())
            h.update(rows.tobytes())
        digests.append(h.hexdigest()[:DIGEST_HEX])
    return digests


def file_sha256(path: str) -> str:
    """The whole file's sha256 (torch-free, unlike ``laser_train.policy.sha256_file``: data
    generation and its workers never import torch)."""
    h = hashlib.sha256()
    with open(path, 'rb') as f:
        for chunk in iter(lambda: f.read(1 << 20), b''):
            h.update(chunk)
    return h.hexdigest()


def file_digests(path: str) -> dict:
    """``{'file', 'sha256', 'keys', 'transitions', 'episodes': [...]}`` of an ``.npz`` dataset."""
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError) as e:
        raise DigestError(f'{path}: cannot be read as an .npz dataset ({e})') from None
    return {
        'file': os.path.basename(path),
        'sha256': file_sha256(path),
        'keys': sorted(arrays),
        'transitions': int(len(arrays.get('terminals', []))),
        'episodes': episode_digests(arrays),
    }


def compare(ours: dict, theirs: dict) -> dict:
    """Where two digest lists part: the first differing episode and how many differ (an episode
    one list has and the other lacks counts as differing). Key lists are compared when both
    have one (the episode digests cover the keys anyway)."""
    a, b = ours['episodes'], theirs['episodes']
    differing = [i for i, (x, y) in enumerate(zip(a, b)) if x != y]
    differing += list(range(min(len(a), len(b)), max(len(a), len(b))))
    keys_differ = 'keys' in ours and 'keys' in theirs and ours['keys'] != theirs['keys']
    return {
        'same_content': not differing and not keys_differ,
        'episodes': [len(a), len(b)],
        'keys_differ': keys_differ,
        'differing_episodes': len(differing),
        'first_differing_episode': differing[0] if differing else None,
        'sha256': [ours.get('sha256'), theirs.get('sha256')],
    }


def read_digests(path: str, for_file: str | None = None) -> dict:
    """A digest list: a ``laser-data digest --out`` file, or the ``.json`` that ``laser-data
    generate`` writes beside a dataset (then the entry of ``for_file``'s name)."""
    try:
        with open(path) as f:
            d = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise DigestError(f'{path}: not a digest file ({e})') from None
    if isinstance(d, dict) and isinstance(d.get('episode_digests'), dict):
        name = os.path.basename(for_file or '')
        if name not in d['episode_digests']:
            raise DigestError(
                f"{path}: has digests of {sorted(d['episode_digests'])}, "
                f"not of {name or 'this file'}"
            )
        d = {
            'file': name,
            'sha256': d.get('sha256', {}).get(name),
            'episodes': d['episode_digests'][name],
        }
    if not isinstance(d, dict) or not isinstance(d.get('episodes'), list):
        raise DigestError(
            f"{path}: not a digest file "
            "(no 'episodes' list; write one with laser-data digest --out)"
        )
    return d


def write_digests(digests: dict, path: str) -> None:
    if os.path.exists(path):
        raise DigestError(f'{path} already exists; remove it or choose another --out')
    tmp = path + '.tmp'
    with open(tmp, 'w') as f:
        json.dump(digests, f, indent=1)
        f.write('\n')
    os.replace(tmp, path)
