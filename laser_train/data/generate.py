"""Regenerate OGBench manipulation datasets with OGBench's own scripted oracles.

The procedure is OGBench's (``data_gen_scripts/generate_manipspace.py`` in the public repository);
the contract this module follows is ``docs/datasets.md``:

* env ``gymnasium.make('<env>-v0', terminate_at_goal=False, mode='data_collection',
  max_episode_steps=1001)``; every episode runs to the time limit, so it stores 1001 steps
  (``terminals`` True at the last one) and ``ogbench.utils.load_dataset`` turns it into 1000
  transitions;
* ``play``: plan oracles (noise 0.1, noise smoothing 0.5); ``noisy``: Markov oracles (min_norm 0.4,
  ``max_step=100`` for scene's cube oracle), per-episode ``xi ~ U(0, 0.1)``, Gaussian noise with
  per-dimension std ``[xi, xi, xi, 3 xi, 10 xi]`` and a uniformly random action with probability
  0.1; actions clipped to [-1, 1];
* cube stacking probability per episode: single 0, double ``U(0, 0.25)``, scene 0.5; when the
  current oracle is done, ``env.unwrapped.set_new_target(p_stack=...)`` and switch to the oracle of
  the new ``privileged/target_task``;
* scene episodes in which the block leaves the table are rejected and redone;
* keys ``observations``, ``actions``, ``terminals``, ``qpos``, ``qvel`` (``info['prev_qpos']``,
  ``info['prev_qvel']``, i.e. the state *before* the step, matching ``observations``) and, for
  scene, ``button_states`` (``info['prev_button_states']``); float32 except terminals (bool) and
  button_states (int64).

Reproducibility: episode ``i`` of split ``s`` (0 = train, 1 = val) draws all of its randomness
(the environment's ``np_random``, and NumPy's global legacy RNG, which OGBench's oracles use)
from ``np.random.SeedSequence(seed, spawn_key=(s, i))``, and every episode starts from a freshly
reset environment, so an episode's content does not depend on which worker ran it or what it ran
before. The archive is written in ``np.savez_compressed``'s format (a deflated zip of ``.npy``
members, readable by ``np.load``) but with a fixed member timestamp, so the same command gives
byte-identical files whatever the worker count or the time of day. Files are written to a
temporary name in the output directory and moved into place with ``os.replace``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import multiprocessing as mp
import os
import re
import sys
import tempfile
import time
import zipfile
from typing import Iterator

import numpy as np

# Thread-count variables set in worker processes (and while they start) so that MuJoCo, NumPy's
# BLAS and torch (if anything imports it) stay single-threaded: the parallelism is the workers.
_SINGLE_THREAD_ENV = {
    'OMP_NUM_THREADS': '1',
    'MKL_NUM_THREADS': '1',
    'OPENBLAS_NUM_THREADS': '1',
    'NUMEXPR_NUM_THREADS': '1',
    'MUJOCO_NUM_THREADS': '1',
}

EPISODE_STEPS = 1001  # OGBench's max_episode_steps for the manipulation datasets.


# The same command should write the same bytes on any x86 CPU with AVX2, but NumPy and its BLAS
# pick their kernels by the CPU they find, and an ulp in a contact-rich MuJoCo episode becomes a
# different episode. Measured on an AVX-512 EPYC (AVX2-only EPYCs had written identical 1M
# cube-single-play files, sha256 b4d629b4...): with NumPy's AVX-512
# kernels (dispatch targets X86_V4, AVX512_ICL, AVX512_SPR in NumPy 2) switched off, the first 3
# episodes already change (by up to 4.7e-10), so those kernels are one source; OpenBLAS's SkylakeX
# core (OGBench's differential-IK controller calls matmul, solve and pinv every step) changed
# nothing there. Both are pinned to their AVX2 choices (Haswell is the core OpenBLAS runs on AVX2
# Intel and AMD CPUs alike), yet that file (fd9d290a...) still differed from the AVX2 one
# (b4d629b4...), and later AVX2 EPYCs write fd9d290a... too:
# a second source remains, not found (MuJoCo's own code paths or libm are the candidates left).
# The pins are read when a library loads, so they take effect only in a fresh process: the spawned
# workers, or one spawned worker for --workers 1.
def _numpy_targets_above_avx2() -> list[str]:
    """NumPy's dispatch targets above AVX2 that this build has (the names NPY_DISABLE_CPU_FEATURES
    takes; disabling one the CPU lacks is a no-op)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core._multiarray_umath import __cpu_dispatch__
    return [t for t in __cpu_dispatch__ if t == 'X86_V4' or t.startswith('AVX512')]


def numpy_active_targets() -> list[str]:
    """The dispatch targets above AVX2 that this process's NumPy is using (empty when pinned)."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # pragma: no cover - NumPy 1.x
        from numpy.core._multiarray_umath import __cpu_features__
    return [t for t in _numpy_targets_above_avx2() if __cpu_features__.get(t)]


def reproducible_env(simd: list[str] | None = None) -> dict:
    """Environment under which a new process computes episodes as an AVX2 CPU does: NumPy's
    kernels above AVX2 off, OpenBLAS on its Haswell core (MKL, if NumPy uses it, on its AVX2
    path). Nothing to pin on a CPU without AVX2 (MuJoCo's wheels need AVX; none was seen here)."""
    simd = machine_description()['simd'] if simd is None else simd
    if 'avx2' not in simd:
        return {}
    off = sorted(
        set(os.environ.get('NPY_DISABLE_CPU_FEATURES', '').split())
        | set(_numpy_targets_above_avx2())
    )
    env = {'OPENBLAS_CORETYPE': 'Haswell', 'MKL_CBWR': 'AVX2'}
    if off:
        env['NPY_DISABLE_CPU_FEATURES'] = ' '.join(off)
    return env


def _this_process_is_pinned() -> bool:
    """Whether episodes computed in this process match a pinned worker's (an AVX2-only CPU, or a
    process started under reproducible_env())."""
    simd = machine_description()['simd']
    return not numpy_active_targets() and (
        'avx512f' not in simd or os.environ.get('OPENBLAS_CORETYPE') == 'Haswell'
    )


PLAN_NOISE = 0.1
PLAN_NOISE_SMOOTHING = 0.5
MARKOV_MIN_NORM = 0.4
MARKOV_NOISE = 0.1  # xi ~ U(0, MARKOV_NOISE)
NOISY_P_RANDOM_ACTION = 0.1
SCENE_MAX_REJECTIONS = 1000  # safety net for the scene rejection loop

SPLITS = {'train': 0, 'val': 1}
_ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)  # fixed member timestamp -> reproducible bytes


class GenerationError(ValueError):
    """A dataset that this module cannot (or will not) generate."""


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """What to generate for one OGBench dataset name."""

    dataset: str  # e.g. 'cube-single-play' (without '-v0')
    env_id: str  # e.g. 'cube-single-v0'
    family: str  # 'cube-single' | 'cube-double' | 'scene'
    kind: str  # 'play' | 'noisy'

    @property
    def file_stem(self) -> str:
        return f'{self.dataset}-v0'

    @property
    def p_random_action(self) -> float:
        return NOISY_P_RANDOM_ACTION if self.kind == 'noisy' else 0.0


_FAMILIES = ('cube-single', 'cube-double', 'scene')
_KINDS = ('play', 'noisy')


def parse_dataset_name(name: str) -> DatasetSpec:
    """Parse ``cube-single-play`` / ``cube-single-play-v0`` (also accepts a ``.npz`` file name).

    Raises GenerationError with a one-line message for anything that cannot be regenerated here.
    """
    raw = name
    name = os.path.basename(name.strip())
    name = re.sub(r'(-val)?\.npz$', '', name)
    name = re.sub(r'-v\d+$', '', name)
    if 'antmaze' in name:
        raise GenerationError(
            f'{raw}: antmaze datasets need OGBench\'s trained ant expert, '
            'which is not available here; '
            f'use the official files only (put {name}-v0.npz and {name}-v0-val.npz '
            'in ~/.ogbench/data)'
        )
    if 'singletask' in name.split('-'):
        raise GenerationError(
            f'{raw}: that is a single-task environment name; generate its dataset instead '
            f'(e.g. cube-single-play for cube-single-play-singletask-task2-v0)'
        )
    for family in _FAMILIES:
        for kind in _KINDS:
            if name == f'{family}-{kind}':
                return DatasetSpec(dataset=name, env_id=f'{family}-v0', family=family, kind=kind)
    supported = ', '.join(f'{f}-{k}' for f in _FAMILIES for k in _KINDS)
    raise GenerationError(
        f'{raw}: unsupported dataset name (supported: {supported}, with or without -v0)'
    )


def episode_seed_sequence(seed: int, split: str, index: int) -> np.random.SeedSequence:
    """The seed of episode ``index`` of ``split``: depends on nothing else (not on workers)."""
    return np.random.SeedSequence(entropy=int(seed), spawn_key=(SPLITS[split], int(index)))


# ---------------------------------------------------------------------------------------------
# One episode
# ---------------------------------------------------------------------------------------------


def _make_env(spec: DatasetSpec, max_steps: int):
    import gymnasium

    import ogbench.manipspace  # noqa: F401  (registers the environments)

    return gymnasium.make(
        spec.env_id,
        terminate_at_goal=False,
        mode='data_collection',
        max_episode_steps=max_steps,
    )


def _make_oracles(spec: DatasetSpec, env) -> dict:
    if spec.kind == 'play':
        from ogbench.manipspace.oracles.plan.button_plan import ButtonPlanOracle
        from ogbench.manipspace.oracles.plan.cube_plan import CubePlanOracle
        from ogbench.manipspace.oracles.plan.drawer_plan import DrawerPlanOracle
        from ogbench.manipspace.oracles.plan.window_plan import WindowPlanOracle

        kw = dict(env=env, noise=PLAN_NOISE, noise_smoothing=PLAN_NOISE_SMOOTHING)
        oracles = {'cube': CubePlanOracle(**kw)}
        if spec.family == 'scene':
            oracles.update(
                button=ButtonPlanOracle(**kw),
                drawer=DrawerPlanOracle(**kw),
                window=WindowPlanOracle(**kw),
            )
    else:
        from ogbench.manipspace.oracles.markov.button_markov import ButtonMarkovOracle
        from ogbench.manipspace.oracles.markov.cube_markov import CubeMarkovOracle
        from ogbench.manipspace.oracles.markov.drawer_markov import DrawerMarkovOracle
        from ogbench.manipspace.oracles.markov.window_markov import WindowMarkovOracle

        kw = dict(env=env, min_norm=MARKOV_MIN_NORM)
        if spec.family == 'scene':
            oracles = {
                'cube': CubeMarkovOracle(max_step=100, **kw),
                'button': ButtonMarkovOracle(**kw),
                'drawer': DrawerMarkovOracle(**kw),
                'window': WindowMarkovOracle(**kw),
            }
        else:
            oracles = {'cube': CubeMarkovOracle(**kw)}
    return oracles


def _p_stack(spec: DatasetSpec) -> float:
    """Per-episode cube stacking probability (draws from the global RNG where random)."""
    if spec.family == 'cube-single':
        return 0.0
    if spec.family == 'cube-double':
        return float(np.random.uniform(0.0, 0.25))
    return 0.5  # scene


def scene_episode_ok(qpos: np.ndarray) -> bool:
    """OGBench's scene health check: the block stays on the table unless it is in the drawer."""
    block = np.asarray(qpos)[:, 14:17]
    if (block[:, 1] >= 0.29).any():
        return False  # too far right
    off_left = (block[:, 1] <= -0.3) & ((block[:, 2] < 0.06) | (block[:, 2] > 0.08))
    return not off_left.any()  # too far left without being in the drawer


def _rollout(spec: DatasetSpec, env, oracles: dict, reset_seed: int | None) -> tuple[dict, int]:
    """Reset ``env`` and run one episode to the time limit; returns (lists of arrays, tasks
    done)."""
    ob, info = env.reset(seed=reset_seed)
    p_stack = _p_stack(spec)
    xi = float(np.random.uniform(0.0, MARKOV_NOISE)) if spec.kind == 'noisy' else 0.0
    noise_std = np.array([xi, xi, xi, 3.0 * xi, 10.0 * xi])
    has_buttons = hasattr(env.unwrapped, '_cur_button_states')
    p_random = spec.p_random_action

    agent = oracles[info['privileged/target_task']]
    agent.reset(ob, info)

    out = {k: [] for k in ('observations', 'actions', 'terminals', 'qpos', 'qvel')}
    if has_buttons:
        out['button_states'] = []
    tasks_done = 0
    done = False
    while not done:
        if np.random.rand() < p_random:
            # Uniform random action (what OGBench's action_space.sample() draws), from the
            # episode's own RNG so that it is reproducible.
            action = np.random.uniform(-1.0, 1.0, size=5).astype(np.float32)
        else:
            action = np.array(agent.select_action(ob, info))
            if spec.kind == 'noisy':
                action = action + np.random.normal(0.0, noise_std, action.shape)
        action = np.clip(action, -1.0, 1.0)
        next_ob, _, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)

        if agent.done:
            tasks_done += 1
            agent_ob, agent_info = env.unwrapped.set_new_target(p_stack=p_stack)
            agent = oracles[agent_info['privileged/target_task']]
            agent.reset(agent_ob, agent_info)

        out['observations'].append(ob)
        out['actions'].append(action)
        out['terminals'].append(done)
        out['qpos'].append(info['prev_qpos'])
        out['qvel'].append(info['prev_qvel'])
        if has_buttons:
            out['button_states'].append(info['prev_button_states'])
        ob = next_ob
    return out, tasks_done


_DTYPES = {
    'observations': np.float32,
    'actions': np.float32,
    'terminals': bool,
    'qpos': np.float32,
    'qvel': np.float32,
    'button_states': np.int64,
}


def generate_episode(
    spec: DatasetSpec, seed: int, split: str, index: int, env=None, max_steps: int = EPISODE_STEPS
) -> tuple[dict[str, np.ndarray], dict]:
    """Generate one episode (``max_steps`` stored steps). Returns (arrays, stats)."""
    if env is None:
        env = _make_env(spec, max_steps)
    ss = episode_seed_sequence(seed, split, index)
    words = ss.generate_state(8, dtype=np.uint32)
    env_seed = int(words[0]) << 32 | int(words[1])
    np.random.seed(words[2:])  # OGBench's oracles draw from NumPy's global RNG.

    rejected = 0
    t0 = time.perf_counter()
    while True:
        oracles = _make_oracles(spec, env)
        # The first reset seeds env.np_random (initial state, targets); a redone scene episode
        # continues from that stream, as OGBench's script does.
        lists, tasks_done = _rollout(
            spec, env, oracles, reset_seed=env_seed if rejected == 0 else None
        )
        qpos = np.asarray(lists['qpos'])
        if spec.family != 'scene' or scene_episode_ok(qpos):
            break
        rejected += 1
        if rejected >= SCENE_MAX_REJECTIONS:
            raise RuntimeError(
                f'{spec.dataset}: {split} episode {index}: '
                f'{rejected} scene episodes rejected in a row'
            )
    arrays = {k: np.asarray(v, dtype=_DTYPES[k]) for k, v in lists.items()}
    stats = {'rejected': rejected, 'tasks_done': tasks_done, 'seconds': time.perf_counter() - t0}
    return arrays, stats


# ---------------------------------------------------------------------------------------------
# Workers
# ---------------------------------------------------------------------------------------------

_WORKER: dict = {}


def _worker_init(spec: DatasetSpec, seed: int, max_steps: int, subprocess: bool = True) -> None:
    if subprocess:
        os.environ.update(_SINGLE_THREAD_ENV)
        if 'torch' in sys.modules:  # pragma: no cover - nothing here imports torch
            sys.modules['torch'].set_num_threads(1)
    quiet_warnings()
    _WORKER.update(spec=spec, seed=seed, max_steps=max_steps, env=_make_env(spec, max_steps))


def _worker_block(block: tuple[str, int, int]) -> tuple[str, int, list[dict], list[dict]]:
    split, start, stop = block
    eps, stats = [], []
    for i in range(start, stop):
        arrays, st = generate_episode(
            _WORKER['spec'],
            _WORKER['seed'],
            split,
            i,
            env=_WORKER['env'],
            max_steps=_WORKER['max_steps'],
        )
        eps.append(arrays)
        stats.append({**st, 'numpy_targets': numpy_active_targets()})
    return split, start, eps, stats


def quiet_warnings() -> None:
    """Silence the two harmless warnings OGBench triggers on every env (no display; Box dtype)."""
    import warnings

    warnings.filterwarnings('ignore', message='.*precision lowered by casting.*')
    warnings.filterwarnings('ignore', message='.*DISPLAY environment variable.*')


@contextlib.contextmanager
def _env_vars(values: dict) -> Iterator[None]:
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _blocks(split: str, n: int, block_size: int) -> list[tuple[str, int, int]]:
    return [(split, s, min(s + block_size, n)) for s in range(0, n, block_size)]


def _iter_episodes(
    spec, seed, counts: dict[str, int], workers: int, max_steps: int, block_size: int
):
    """Yield (split, index, arrays, stats) in split then episode order."""
    blocks = [b for split in ('train', 'val') for b in _blocks(split, counts[split], block_size)]
    # in this process only if it already runs the AVX2 kernels; else in one spawned worker
    if workers <= 1 and _this_process_is_pinned():
        _worker_init(spec, seed, max_steps, subprocess=False)
        try:
            for block in blocks:
                split, start, eps, stats = _worker_block(block)
                for k, (a, s) in enumerate(zip(eps, stats)):
                    yield split, start + k, a, s
        finally:
            _WORKER.clear()
        return
    # spawn: fresh interpreters that start with the single-thread environment variables and the
    # kernels pinned to AVX2 (a forkserver started earlier by other code would keep its own
    # environment; a forked child would keep this process's loaded NumPy and BLAS).
    ctx = mp.get_context('spawn')
    with _env_vars({**_SINGLE_THREAD_ENV, **reproducible_env()}):
        pool = ctx.Pool(
            processes=workers, initializer=_worker_init, initargs=(spec, seed, max_steps)
        )
    try:
        for split, start, eps, stats in pool.imap(_worker_block, blocks, chunksize=1):
            for k, (a, s) in enumerate(zip(eps, stats)):
                yield split, start + k, a, s
        pool.close()
    finally:
        pool.terminate()
        pool.join()


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def write_npz(path: str, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` like ``np.savez_compressed`` (deflated zip of .npy members), reproducibly
    (fixed member timestamps) and atomically (temporary file in the same directory, then
    ``os.replace``)."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f'.{os.path.basename(path)}.', suffix='.tmp', dir=directory)
    try:
        with os.fdopen(fd, 'wb') as f:
            with zipfile.ZipFile(
                f, mode='w', compression=zipfile.ZIP_DEFLATED, allowZip64=True
            ) as zf:
                for key, value in arrays.items():
                    info = zipfile.ZipInfo(f'{key}.npy', date_time=_ZIP_DATE_TIME)
                    info.compress_type = zipfile.ZIP_DEFLATED
                    info.external_attr = 0o600 << 16
                    with zf.open(info, 'w', force_zip64=True) as member:
                        np.lib.format.write_array(member, np.asanyarray(value), allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def output_paths(spec: DatasetSpec, out_dir: str) -> tuple[str, str]:
    train = os.path.join(out_dir, f'{spec.file_stem}.npz')
    return train, os.path.join(out_dir, f'{spec.file_stem}-val.npz')


def _checked_counts(episodes: int, val_episodes: int | None, max_steps: int) -> dict:
    """Training and validation episode counts, after checking the sizes asked for."""
    if episodes < 1:
        raise GenerationError(f'--episodes must be >= 1 (got {episodes})')
    if val_episodes is None:
        val_episodes = max(1, episodes // 10)
    if val_episodes < 1:
        raise GenerationError(
            f'--val-episodes must be >= 1 (got {val_episodes}); '
            'OGBench\'s loader needs the -val file'
        )
    if max_steps < 2:
        raise GenerationError(f'max_steps must be >= 2 (got {max_steps})')
    return {'train': int(episodes), 'val': int(val_episodes)}


def _collect_episodes(
    spec: DatasetSpec,
    seed: int,
    counts: dict,
    workers: int,
    max_steps: int,
    block_size: int,
    progress: bool,
) -> tuple[dict[str, list[dict]], dict, float]:
    """Every episode's arrays per split, in order, with the summed per-episode stats and the
    wall-clock seconds it took."""
    from tqdm import tqdm

    total = counts['train'] + counts['val']
    collected: dict[str, list[dict]] = {'train': [], 'val': []}
    stats = {'rejected': 0, 'tasks_done': 0, 'episode_seconds': [], 'numpy_targets': set()}
    t0 = time.perf_counter()
    with tqdm(
        total=total, desc=spec.file_stem, unit='ep', disable=not progress, file=sys.stderr
    ) as bar:
        for split, index, arrays, st in _iter_episodes(
            spec, seed, counts, workers, max_steps, block_size
        ):
            assert index == len(collected[split]), 'episodes out of order'
            collected[split].append(arrays)
            stats['rejected'] += st['rejected']
            stats['tasks_done'] += st['tasks_done']
            stats['episode_seconds'].append(st['seconds'])
            stats['numpy_targets'].update(st['numpy_targets'])
            bar.update(1)
    return collected, stats, time.perf_counter() - t0


def _write_splits(collected: dict[str, list[dict]], train_path: str, val_path: str) -> None:
    """Concatenate each split's episodes and write its .npz, dropping the episodes as it goes."""
    for split, path in (('train', train_path), ('val', val_path)):
        eps = collected[split]
        merged = {k: np.concatenate([e[k] for e in eps], axis=0) for k in eps[0]}
        write_npz(path, merged)
        collected[split] = []  # free memory


def generate_dataset(
    name: str,
    episodes: int,
    seed: int,
    out_dir: str,
    workers: int = 1,
    val_episodes: int | None = None,
    max_steps: int = EPISODE_STEPS,
    progress: bool = True,
    block_size: int | None = None,
) -> dict:
    """Generate ``<out_dir>/<name>-v0.npz`` and ``<out_dir>/<name>-v0-val.npz``.

    Returns a summary dict (paths, transitions, timings). ``max_steps`` is for tests only
    (OGBench's layout is 1001 stored steps per episode).
    """
    spec = parse_dataset_name(name)
    counts = _checked_counts(episodes, val_episodes, max_steps)
    total = counts['train'] + counts['val']
    workers = max(1, min(int(workers), total))
    if block_size is None:
        # Small blocks keep both workers busy to the end and the progress bar moving; an episode
        # is seconds of work, so per-block overhead (pickling ~1 MB of arrays) is negligible.
        block_size = 1 if workers > 1 else total
    train_path, val_path = output_paths(spec, out_dir)

    collected, stats, elapsed = _collect_episodes(
        spec, seed, counts, workers, max_steps, block_size, progress
    )
    _write_splits(collected, train_path, val_path)

    steps = total * max_steps
    summary = {
        'dataset': spec.file_stem,
        'train_path': train_path,
        'val_path': val_path,
        'train_episodes': counts['train'],
        'val_episodes': counts['val'],
        'steps_per_episode': max_steps,
        'transitions_train': counts['train'] * (max_steps - 1),
        'seed': int(seed),
        'workers': workers,
        'seconds': elapsed,
        'steps_per_second': steps / elapsed if elapsed > 0 else float('inf'),
        'mean_episode_seconds': float(np.mean(stats['episode_seconds'])),
        'scene_rejections': stats['rejected'],
        'tasks_done': stats['tasks_done'],
        # how episodes were pinned to AVX2 kernels, and NumPy's targets above AVX2 they still ran
        # with (empty unless pinning failed)
        'pinned_env': reproducible_env(),
        'numpy_targets_above_avx2': sorted(stats['numpy_targets']),
    }
    return summary


_SIMD_FLAGS = ('sse4_2', 'avx', 'avx2', 'fma', 'avx512f', 'avx512_bf16', 'amx_bf16')


def machine_description(cpuinfo: str | None = None) -> dict:
    """The CPU a dataset was generated on: NumPy's and OpenBLAS's kernels follow its instruction
    sets (pinned to AVX2 ones, see reproducible_env; a 1M cube-single-play file made on an AMX
    Xeon before the pinning differs from the AVX2 EPYCs')."""
    import platform

    if cpuinfo is None:
        try:
            with open('/proc/cpuinfo') as f:
                cpuinfo = f.read()
        except OSError:
            cpuinfo = ''
    model = next(
        (ln.split(':', 1)[1].strip() for ln in cpuinfo.splitlines() if ln.startswith('model name')),
        platform.processor() or '',
    )
    flags = set(cpuinfo.split())
    return {
        'arch': platform.machine(),
        'cpu': model,
        'simd': [f for f in _SIMD_FLAGS if f in flags],
    }


def write_metadata(summary: dict, argv: list[str] | None = None) -> str:
    """Write ``<train file>.json`` beside the dataset: how it was made (command, library versions,
    the machine's CPU), the files' sha256 and their per-episode digests (``digest.py``)."""
    import importlib.metadata as md

    versions = {}
    # every library that runs inside an episode (constraints.txt pins them)
    for pkg in ('ogbench', 'mujoco', 'numpy', 'scipy', 'dm_control', 'gymnasium'):
        with contextlib.suppress(md.PackageNotFoundError):
            versions[pkg] = md.version(pkg)
    from laser_train.data.digest import file_digests

    files = {
        os.path.basename(p): file_digests(p) for p in (summary['train_path'], summary['val_path'])
    }
    meta = dict(summary)
    meta.update(
        command=argv,
        versions=versions,
        machine=machine_description(),
        sha256={name: d['sha256'] for name, d in files.items()},
        # where a regeneration on another CPU parts from this one: laser-data digest --against
        episode_digests={name: d['episodes'] for name, d in files.items()},
    )
    path = summary['train_path'][: -len('.npz')] + '.json'
    tmp = path + '.tmp'
    with open(tmp, 'w') as f:
        json.dump(meta, f, indent=2, sort_keys=True)
        f.write('\n')
    os.replace(tmp, path)
    return path
