"""Load an OGBench single-task environment and its datasets, official or regenerated.

Whatever the file's origin, loading goes through ``ogbench.make_env_and_datasets(name,
dataset_path=..., compact_dataset=False)``, so rewards and masks are OGBench's own single-task
relabelling (``rewards = #subgoals met - #subgoals``, ``masks = 1 - all met``) and the
transition layout is OGBench's (``next_observations``; ``terminals`` = 1 at each episode's last
transition). The raw ``.npz`` is validated first, so that a bad file fails with one line naming
the file and the problem (:class:`DatasetError`) instead of a traceback deep inside OGBench or,
worse, a silently wrong dataset.

File resolution for ``<dataset>`` (e.g. ``cube-single-play`` for
``cube-single-play-singletask-task2-v0``):

1. ``dataset_path`` if given (its validation file is OGBench's rule,
   ``dataset_path.replace('.npz', '-val.npz')``);
2. else ``<dataset_dir or ~/.ogbench/data>/<dataset>-v0.npz`` (where users keep the official
   files);
3. else a :class:`DatasetError` giving the ``laser-data generate`` command that makes it.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import warnings
import zipfile
import zlib
from collections.abc import Callable
from typing import NoReturn

import numpy as np

DEFAULT_DATASET_DIR = '~/.ogbench/data'

_FLOAT_KEYS = ('observations', 'actions', 'qpos', 'qvel')


class DatasetError(ValueError):
    """A dataset file that is missing, unreadable or not in OGBench's layout (one-line message)."""


def split_task_name(env_name: str) -> tuple[str, str]:
    """``cube-single-play-singletask-task2-v0`` -> (``cube-single-play-v0``, ``cube-single-play``).

    Same rule as ``ogbench.make_env_and_datasets``: drop ``singletask`` and ``task<k>``.
    """
    splits = env_name.split('-')
    if 'singletask' not in splits:
        raise ValueError(
            f'{env_name}: expected an OGBench single-task name '
            'such as cube-single-play-singletask-task2-v0'
        )
    pos = splits.index('singletask')
    if pos < 2 or not re.fullmatch(r'v\d+', splits[-1]):
        raise ValueError(
            f'{env_name}: not an OGBench single-task name (<env>-<type>-singletask[-taskN]-v0)'
        )
    dataset_file = '-'.join(splits[:pos] + splits[-1:])
    return dataset_file, '-'.join(splits[:pos])


def generate_command(dataset: str, out_dir: str, episodes: int = 1000) -> str:
    return f'laser-data generate {dataset} --episodes {episodes} --seed 0 --out {out_dir}'


def resolve_dataset_path(
    env_name: str, dataset_path: str | None = None, dataset_dir: str | None = None
) -> str:
    """The training ``.npz`` for a single-task env name (see module docstring); with no env
    (``env_name`` '': a robot's own recordings) ``dataset_path`` is the file."""
    if dataset_path is not None:
        path = os.path.expanduser(dataset_path)
        if not os.path.isfile(path):
            raise DatasetError(f'{path}: dataset file not found')
        return path
    if not env_name:
        raise DatasetError('with no --env, --dataset names the file to train on')
    dataset_file, dataset = split_task_name(env_name)
    directory = os.path.expanduser(dataset_dir if dataset_dir is not None else DEFAULT_DATASET_DIR)
    path = os.path.join(directory, f'{dataset_file}.npz')
    if os.path.isfile(path):
        return path
    if 'antmaze' in dataset:
        raise DatasetError(
            f'{path}: not found; antmaze datasets cannot be regenerated here '
            '(they need OGBench\'s ant expert): '
            f'put the official {dataset_file}.npz and {dataset_file}-val.npz in {directory}'
        )
    raise DatasetError(
        f'{path}: not found; put the official file there or generate it: '
        f'{generate_command(dataset, directory)}'
    )


def val_path_for(train_path: str) -> str:
    """OGBench's rule for the validation file beside ``train_path``."""
    return train_path.replace('.npz', '-val.npz')


# ---------------------------------------------------------------------------------------------
# Validation of the raw file
# ---------------------------------------------------------------------------------------------


def _expected_dims(env) -> dict[str, int]:
    dims = {
        'observations': int(np.prod(env.observation_space.shape)),
        'actions': int(np.prod(env.action_space.shape)),
    }
    data = getattr(env.unwrapped, '_data', None)
    if data is not None:
        dims['qpos'] = int(data.qpos.size)
        dims['qvel'] = int(data.qvel.size)
    n_buttons = getattr(env.unwrapped, '_num_buttons', None)
    if n_buttons:
        dims['button_states'] = int(n_buttons)
    return dims


def required_keys(env_name: str) -> tuple[str, ...]:
    keys = ['observations', 'actions', 'terminals']
    if any(w in env_name for w in ('cube', 'scene', 'puzzle')):
        keys += ['qpos', 'qvel']  # qpos: OGBench's single-task relabelling reads it
    elif 'maze' in env_name or 'soccer' in env_name:
        keys += ['qpos']
    if 'scene' in env_name or 'puzzle' in env_name:
        keys.append('button_states')
    return tuple(keys)


def validate_file(path: str, env=None, env_name: str = '') -> dict[str, tuple]:
    """Check a raw OGBench ``.npz``; raise :class:`DatasetError` (one line) on any problem.

    Returns ``{key: shape}`` of the checked arrays.
    """

    def fail(problem: str) -> NoReturn:
        raise DatasetError(f'{path}: {problem}')

    npz = _open_npz(path, fail)
    with contextlib.closing(npz):
        keys = set(npz.files)
        missing = [k for k in required_keys(env_name) if k not in keys]
        if missing:
            fail(
                f'missing key(s) {", ".join(missing)} (has {", ".join(sorted(keys)) or "nothing"})'
            )
        expected = _expected_dims(env) if env is not None else {}
        shapes: dict[str, tuple] = {}
        n = None
        for key in [
            k
            for k in ('observations', 'actions', 'terminals', 'qpos', 'qvel', 'button_states')
            if k in keys
        ]:
            try:
                arr = npz[key]
            except (zipfile.BadZipFile, OSError, ValueError, EOFError, zlib.error, KeyError) as e:
                fail(
                    f'cannot read {key!r}: truncated or corrupt '
                    f'({type(e).__name__}: {_one_line(e)})'
                )
            shapes[key] = arr.shape
            n = _check_layout(key, arr, n, fail)
            _check_values(key, arr, n, fail)
            if key in expected and arr.ndim == 2 and arr.shape[1] != expected[key]:
                what = 'observation' if key == 'observations' else key
                fail(
                    f'{what} dim {arr.shape[1]} does not match the environment'
                    f'{" " + env_name if env_name else ""} '
                    f'({expected[key]})'
                )
            del arr
    return shapes


def _open_npz(path: str, fail: Callable[[str], NoReturn]) -> np.lib.npyio.NpzFile:
    """The ``.npz`` archive at ``path``, opened without pickle, or ``fail`` saying why not."""
    if not os.path.isfile(path):
        fail('dataset file not found')
    if os.path.getsize(path) == 0:
        fail('empty file')
    if not zipfile.is_zipfile(path):
        fail('not a readable .npz archive (no zip directory: truncated, or not an .npz file)')
    try:
        npz = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        fail(f'not a readable .npz archive ({type(e).__name__}: {_one_line(e)})')
    if not isinstance(npz, np.lib.npyio.NpzFile):
        npz_close = getattr(npz, 'close', None)
        if npz_close:
            npz_close()
        fail('not an .npz archive (a single .npy array)')
    return npz


def _check_layout(key: str, arr: np.ndarray, n: int | None, fail: Callable[[str], NoReturn]) -> int:
    """Check ``arr``'s rank and that it has the ``n`` rows of the arrays before it; return the
    row count (the first array's when ``n`` is None)."""
    if arr.ndim == 0:
        fail(f'{key!r} is a scalar')
    if n is None:
        n = arr.shape[0]
    elif arr.shape[0] != n:
        fail(f'{key!r} has {arr.shape[0]} rows but observations has {n}')
    if key in ('observations', 'actions', 'qpos', 'qvel', 'button_states') and arr.ndim != 2:
        fail(f'{key!r} must be 2-D, got shape {arr.shape}')
    if key == 'terminals' and arr.ndim != 1:
        fail(f"'terminals' must be 1-D, got shape {arr.shape}")
    return n


def _check_values(key: str, arr: np.ndarray, n: int, fail: Callable[[str], NoReturn]) -> None:
    """Check ``arr``'s dtype and contents for its key: finite floats, 0/1 terminals ending every
    episode of >= 2 steps, integer button states and actions in [-1, 1]."""
    if key in _FLOAT_KEYS:
        if key == 'observations' and arr.dtype == np.uint8:
            pass  # visual datasets
        elif not np.issubdtype(arr.dtype, np.floating):
            fail(f'{key!r} has dtype {arr.dtype}, expected float32')
        elif not np.isfinite(arr).all():
            bad = int((~np.isfinite(arr)).any(axis=tuple(range(1, arr.ndim))).sum())
            fail(f'{key!r} has non-finite values (NaN/inf) in {bad} row(s)')
    if key == 'terminals':
        _check_terminals(arr, n, fail)
    if key == 'button_states' and not np.issubdtype(arr.dtype, np.integer):
        fail(f"'button_states' has dtype {arr.dtype}, expected int64")
    if key == 'actions' and np.issubdtype(arr.dtype, np.floating):
        if arr.size and (arr.min() < -1.0 or arr.max() > 1.0):
            fail(f"'actions' outside [-1, 1] (min {arr.min():.4g}, max {arr.max():.4g})")


def _check_terminals(arr: np.ndarray, n: int, fail: Callable[[str], NoReturn]) -> None:
    """Check that ``terminals`` is 0/1, that the file has steps, that the last episode ends and
    that every episode has at least 2 steps (one transition)."""
    if arr.dtype != np.bool_:
        if not (np.issubdtype(arr.dtype, np.number) and np.isin(arr, (0, 1)).all()):
            fail(f"'terminals' has dtype {arr.dtype} with values other than 0/1, expected bool")
    if n == 0:
        fail('no steps in the file')
    if not bool(arr[-1]):
        fail("'terminals' is not True at the last step (truncated episode)")
    ends = np.flatnonzero(arr.astype(bool))
    lengths = np.diff(np.concatenate([[-1], ends]))
    if (lengths < 2).any():
        fail(
            'an episode has fewer than 2 steps '
            f'(episode ending at step {int(ends[lengths < 2][0])})'
        )


def _one_line(e: BaseException) -> str:
    return ' '.join(str(e).split()) or type(e).__name__


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------


def load_task(env_name: str, dataset_path: str | None = None, dataset_dir: str | None = None):
    """Make the single-task env ``env_name`` and load its datasets through OGBench.

    Returns ``(env, train_dataset, val_dataset)``; ``val_dataset`` is None when no ``-val`` file
    sits beside the training file (a warning says so). Datasets are OGBench's non-compact dicts
    (``observations``, ``actions``, ``next_observations``, ``terminals``, ``rewards``, ``masks``).
    """
    import ogbench

    train_path = resolve_dataset_path(env_name, dataset_path, dataset_dir)
    val_path = val_path_for(train_path)
    env = ogbench.make_env_and_datasets(env_name, env_only=True)
    validate_file(train_path, env, env_name)
    has_val = os.path.basename(val_path) != os.path.basename(train_path) and os.path.isfile(
        val_path
    )
    if has_val:
        validate_file(val_path, env, env_name)

    def load(path: str):
        return ogbench.make_env_and_datasets(
            env_name, dataset_path=path, compact_dataset=False, dataset_only=True, cur_env=env
        )

    if has_val and train_path.count('.npz') == 1:
        train, val = load(train_path)
    else:
        # OGBench always loads a validation file at dataset_path.replace('.npz', '-val.npz'). When
        # there is none (or the path has '.npz' elsewhere), point it at links in a scratch dir.
        if not has_val:
            warnings.warn(
                f'{val_path}: no validation file; loading the training set only', stacklevel=2
            )
        tmp = tempfile.mkdtemp(prefix='laser-data-')
        try:
            link_train = os.path.join(tmp, 'dataset.npz')
            _link(os.path.abspath(train_path), link_train)
            _link(
                os.path.abspath(val_path if has_val else train_path),
                os.path.join(tmp, 'dataset-val.npz'),
            )
            train, val = load(link_train)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        if not has_val:
            val = None
    for name, ds in (('train', train), ('val', val)):
        if ds is not None and len(ds['observations']) == 0:
            raise DatasetError(
                f'{train_path if name == "train" else val_path}: no transitions after loading'
            )
    return env, train, val


SIMULATOR_FREE_KEYS = ('observations', 'actions', 'rewards', 'masks', 'terminals')


def is_simulator_free(path: str) -> bool:
    """Whether the dataset at ``path`` carries its own rewards and masks and no simulator state
    (``laser-data from-bags`` with a mapping writes such files): it trains with no env."""
    try:
        with np.load(path) as z:
            keys = set(z.files)
    except (OSError, ValueError):
        return False
    return set(SIMULATOR_FREE_KEYS) <= keys and 'qpos' not in keys


def load_simulator_free(path: str) -> tuple[dict, dict | None]:
    """``(train, val or None)`` of a simulator-free dataset, in the loader's layout: each
    episode's rows paired ``(s_k, a_k, r_k, m_k, s_{k+1})``, its last row dropped (it has no
    next observation), ``terminals`` True on each episode's last transition. DatasetError (one
    line) for a file that is not one."""

    def load(p: str) -> dict:
        def fail(msg: str) -> NoReturn:
            raise DatasetError(f'{p}: {msg}')

        z = _open_npz(p, fail)
        with z:
            missing = [k for k in SIMULATOR_FREE_KEYS if k not in z.files]
            if missing:
                fail(f'missing key(s) {", ".join(missing)} (not a simulator-free dataset)')
            d = {k: np.asarray(z[k]) for k in SIMULATOR_FREE_KEYS}
        n = len(d['observations'])
        for k, v in d.items():
            if len(v) != n:
                fail(f'{k} has {len(v)} rows, observations has {n}')
            if v.dtype.kind == 'f' and not np.isfinite(v).all():
                fail(f'{k} holds non-finite values')
        ends = d['terminals'].astype(bool)
        keep = ~ends  # a row with a next observation in its episode
        nxt = np.roll(d['observations'], -1, axis=0)
        last = np.zeros(n, bool)
        last[np.flatnonzero(ends) - 1] = True  # the transition into each episode's last row
        out = {
            'observations': d['observations'][keep].astype(np.float32),
            'actions': d['actions'][keep].astype(np.float32),
            'next_observations': nxt[keep].astype(np.float32),
            'rewards': d['rewards'][keep].astype(np.float32),
            'masks': d['masks'][keep].astype(np.float32),
            'terminals': last[keep].astype(np.float32),
        }
        if not len(out['observations']):
            fail('no transition (every episode is a single row)')
        return out

    val = val_path_for(path)
    has_val = os.path.basename(val) != os.path.basename(path) and os.path.isfile(val)
    return load(path), (load(val) if has_val else None)


def _link(src: str, dst: str) -> None:
    try:
        os.symlink(src, dst)
    except OSError:  # pragma: no cover - filesystems without symlinks
        shutil.copyfile(src, dst)


def describe(dataset: dict) -> dict:
    """Counts for logging: transitions, episodes, success fraction (and a few more)."""
    n = int(len(dataset['observations']))
    terminals = np.asarray(dataset.get('terminals', np.zeros(n)))
    out = {
        'transitions': n,
        'episodes': int((terminals > 0.5).sum()),
        'obs_dim': int(np.prod(dataset['observations'].shape[1:])) if n else 0,
        'action_dim': int(np.prod(dataset['actions'].shape[1:])) if n else 0,
    }
    if 'masks' in dataset:
        success = np.asarray(dataset['masks']) == 0
        out['success_fraction'] = float(success.mean()) if n else 0.0
        # fraction of episodes that reach the task's goal at least once
        ends = np.flatnonzero(terminals > 0.5)
        if len(ends) and n:
            ep_id = np.searchsorted(ends, np.arange(n))
            ep_id = np.minimum(ep_id, len(ends) - 1)
            hit = np.zeros(len(ends), dtype=bool)
            np.logical_or.at(hit, ep_id, success)
            out['episodes_with_success'] = float(hit.mean())
    if 'rewards' in dataset and n:
        r = np.asarray(dataset['rewards'])
        out['reward_min'] = float(r.min())
        out['reward_mean'] = float(r.mean())
    return out
