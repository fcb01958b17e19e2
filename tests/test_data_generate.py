"""laser-data generate: OGBench layout, loading through ogbench, reproducibility, atomic writes."""

import os
import warnings
import zipfile

import numpy as np
import pytest

from laser_train.data import cli
from laser_train.data import generate as gen
from laser_train.data.load import load_task

pytestmark = [pytest.mark.sim]

warnings.filterwarnings('ignore', message='.*precision lowered by casting.*')
warnings.filterwarnings('ignore', message='.*DISPLAY environment variable.*')


def _run(tmp, name='cube-single-play', episodes=2, seed=0, workers=1, val=1, max_steps=None):
    argv = [
        'generate',
        name,
        '--episodes',
        str(episodes),
        '--seed',
        str(seed),
        '--out',
        str(tmp),
        '--workers',
        str(workers),
        '--val-episodes',
        str(val),
        '--no-progress',
    ]
    if max_steps:
        argv += ['--max-steps', str(max_steps)]
    assert cli.main(argv) == 0
    return (
        tmp / f'{gen.parse_dataset_name(name).file_stem}.npz',
        tmp / f'{gen.parse_dataset_name(name).file_stem}-val.npz',
    )


# slow: full-length generated episodes; the scene keys and the seeding stay
@pytest.mark.slow
def test_full_episode_layout_and_ogbench_load(tmp_path):
    """One full 1001-step episode (+1 val): OGBench's
    file layout, 1000 transitions after loading."""
    train, val = _run(tmp_path, episodes=1, val=1)
    raw = np.load(train, allow_pickle=False)
    assert sorted(raw.files) == ['actions', 'observations', 'qpos', 'qvel', 'terminals']
    assert raw['observations'].shape == (1001, 28) and raw['observations'].dtype == np.float32
    assert raw['actions'].shape == (1001, 5) and raw['actions'].dtype == np.float32
    assert raw['qpos'].shape == (1001, 21) and raw['qvel'].shape == (1001, 20)
    assert raw['qpos'].dtype == np.float32 and raw['qvel'].dtype == np.float32
    assert raw['terminals'].dtype == np.bool_
    np.testing.assert_array_equal(np.flatnonzero(raw['terminals']), [1000])
    assert np.abs(raw['actions']).max() <= 1.0
    # qpos is the state *before* each step (info['prev_qpos']): it matches the observation's
    # arm joint positions (observation[:6]) at the same index
    np.testing.assert_allclose(raw['qpos'][:, :6], raw['observations'][:, :6], atol=1e-6)
    # the plan oracle moves the cube: the data is not a still arm
    assert np.ptp(raw['qpos'][:, 14:17], axis=0).max() > 0.02

    env, tr, va = load_task('cube-single-play-singletask-task2-v0', dataset_path=str(train))
    assert tr['observations'].shape == (1000, 28) and va['observations'].shape == (1000, 28)
    np.testing.assert_array_equal(tr['next_observations'][:-1], tr['observations'][1:])
    np.testing.assert_array_equal(tr['observations'], raw['observations'][:1000])
    assert tr['terminals'][-1] == 1 and tr['terminals'][:-1].sum() == 0
    assert set(np.unique(tr['rewards'])) <= {-1.0, 0.0}
    np.testing.assert_array_equal(tr['masks'], (tr['rewards'] < 0).astype(np.float32))
    assert env.observation_space.shape == (28,)


# slow: two generator workers over full episodes; the layout and the seeding stay
@pytest.mark.slow
def test_workers_give_identical_bytes(tmp_path):
    a = tmp_path / 'w1'
    b = tmp_path / 'w2'
    ta, va = _run(a, episodes=3, val=2, workers=1, max_steps=40)
    tb, vb = _run(b, episodes=3, val=2, workers=2, max_steps=40)
    assert ta.read_bytes() == tb.read_bytes()
    assert va.read_bytes() == vb.read_bytes()
    raw = np.load(ta)
    assert raw['observations'].shape == (120, 28)
    np.testing.assert_array_equal(np.flatnonzero(raw['terminals']), [39, 79, 119])
    assert np.load(va)['observations'].shape == (80, 28)
    # episodes differ from each other and train differs from val (distinct seeds per episode/split)
    obs = raw['observations'].reshape(3, 40, 28)
    assert not np.array_equal(obs[0], obs[1])
    assert not np.array_equal(obs[0], np.load(va)['observations'][:40])


# slow: full-length generated episodes; the scene keys and the seeding stay
@pytest.mark.slow
def test_episodes_run_with_kernels_pinned_to_avx2(tmp_path, monkeypatch):
    """NumPy's AVX-512 kernels and OpenBLAS's SkylakeX core round an ulp differently, which changes
    MuJoCo episodes: every episode, with --workers 1 or 2, runs with NumPy's targets above AVX2 off
    and OpenBLAS on Haswell, so an AVX-512 CPU writes the bytes an AVX2 one does (on an AVX2-only
    CPU the same environment is set, and NumPy has nothing above AVX2 to switch off)."""
    import json

    monkeypatch.delenv('NPY_DISABLE_CPU_FEATURES', raising=False)
    env = gen.reproducible_env(['sse4_2', 'avx', 'avx2', 'fma', 'avx512f'])
    assert env['OPENBLAS_CORETYPE'] == 'Haswell' and env['MKL_CBWR'] == 'AVX2'
    assert set(gen._numpy_targets_above_avx2()) <= set(
        env.get('NPY_DISABLE_CPU_FEATURES', '').split()
    )
    assert 'X86_V3' not in env.get('NPY_DISABLE_CPU_FEATURES', '')  # AVX2 itself stays on
    assert gen.reproducible_env(['sse4_2', 'avx']) == {}
    for workers in (1, 2):
        train, _ = _run(tmp_path / f'w{workers}', episodes=2, val=1, workers=workers, max_steps=15)
        meta = json.loads(train.with_suffix('.json').read_text())
        assert meta['numpy_targets_above_avx2'] == []
        assert meta['pinned_env'] == gen.reproducible_env()


def test_episode_seed_depends_only_on_seed_split_index(tmp_path):
    spec = gen.parse_dataset_name('cube-single-noisy')
    env = gen._make_env(spec, 25)
    e1, _ = gen.generate_episode(spec, 5, 'train', 1, env=env, max_steps=25)
    gen.generate_episode(spec, 5, 'val', 0, env=env, max_steps=25)  # something else in between
    e1_again, _ = gen.generate_episode(spec, 5, 'train', 1, env=env, max_steps=25)
    other_seed, _ = gen.generate_episode(spec, 6, 'train', 1, env=env, max_steps=25)
    for k in e1:
        np.testing.assert_array_equal(e1[k], e1_again[k], err_msg=k)
    assert not np.array_equal(e1['actions'], other_seed['actions'])
    assert np.abs(e1['actions']).max() <= 1.0


def test_scene_keys_and_dtypes(tmp_path):
    train, _ = _run(tmp_path, name='scene-noisy-v0', episodes=1, val=1, max_steps=30)
    raw = np.load(train)
    assert sorted(raw.files) == [
        'actions',
        'button_states',
        'observations',
        'qpos',
        'qvel',
        'terminals',
    ]
    assert raw['button_states'].dtype == np.int64 and raw['button_states'].shape == (30, 2)
    assert raw['observations'].shape == (30, 40)


def test_scene_rejection_rule():
    ok = np.zeros((5, 25))
    assert gen.scene_episode_ok(ok)
    right = ok.copy()
    right[2, 15] = 0.29
    assert not gen.scene_episode_ok(right)
    left = ok.copy()
    left[3, 15] = -0.31
    left[3, 16] = 0.02  # not at drawer height
    assert not gen.scene_episode_ok(left)
    left[3, 16] = 0.07  # in the drawer
    assert gen.scene_episode_ok(left)


def test_names():
    assert gen.parse_dataset_name('cube-double-noisy-v0') == gen.parse_dataset_name(
        'cube-double-noisy'
    )
    s = gen.parse_dataset_name('scene-play')
    assert (s.env_id, s.kind, s.file_stem) == ('scene-v0', 'play', 'scene-play-v0')
    for bad in ('cube-triple-play', 'cube-single-play-singletask-task1-v0', 'puzzle-3x3-play'):
        with pytest.raises(gen.GenerationError):
            gen.parse_dataset_name(bad)


def test_antmaze_refused_with_one_line(tmp_path, capsys):
    rc = cli.main(
        ['generate', 'antmaze-large-navigate-v0', '--episodes', '1', '--out', str(tmp_path)]
    )
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert 'antmaze' in err and 'official' in err and '\n' not in err
    assert not any(tmp_path.iterdir())


def test_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / 'x.npz'
    gen.write_npz(str(path), {'a': np.arange(3)})
    before = path.read_bytes()
    real = np.lib.format.write_array
    calls = []

    def failing(fh, arr, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # interrupted half way through the archive
        return real(fh, arr, **kw)

    monkeypatch.setattr(np.lib.format, 'write_array', failing)
    with pytest.raises(KeyboardInterrupt):
        gen.write_npz(str(path), {'a': np.arange(5), 'b': np.arange(4)})
    assert path.read_bytes() == before  # old file untouched
    assert sorted(os.listdir(tmp_path)) == ['x.npz']  # no temp file left behind
    monkeypatch.setattr(np.lib.format, 'write_array', real)
    gen.write_npz(str(path), {'a': np.arange(5), 'b': np.arange(4)})
    with zipfile.ZipFile(path) as zf:
        assert {i.date_time for i in zf.infolist()} == {(1980, 1, 1, 0, 0, 0)}
    np.testing.assert_array_equal(np.load(path)['b'], np.arange(4))


def test_metadata_records_versions_machine_and_checksums(tmp_path):
    """The .json beside a dataset says what made it: the command, library versions, the CPU and
    its instruction sets (MuJoCo's results can follow them), and each file's sha256."""
    import hashlib
    import json

    train, val = _run(tmp_path, episodes=1, val=1, max_steps=20)
    meta = json.loads(train.with_suffix('.json').read_text())
    assert meta['command'][:3] == ['laser-data', 'generate', 'cube-single-play']
    assert set(meta['versions']) >= {
        'ogbench',
        'mujoco',
        'numpy',
        'scipy',
        'dm_control',
        'gymnasium',
    }
    assert meta['machine']['arch'] and isinstance(meta['machine']['simd'], list)
    from laser_train.data.digest import file_digests

    for p in (train, val):
        assert meta['sha256'][p.name] == hashlib.sha256(p.read_bytes()).hexdigest()
        # one digest per episode (1 each here), the ones laser-data digest computes
        assert meta['episode_digests'][p.name] == file_digests(str(p))['episodes']
        assert len(meta['episode_digests'][p.name]) == 1
    amd = gen.machine_description('model name\t: AMD EPYC\nflags\t\t: fpu sse4_2 avx avx2 fma\n')
    assert amd['cpu'] == 'AMD EPYC' and amd['simd'] == ['sse4_2', 'avx', 'avx2', 'fma']
    intel = gen.machine_description(
        'model name : Xeon\nflags : avx2 avx512f avx512_bf16 amx_bf16 amx_tile\n'
    )
    assert intel['simd'] == ['avx2', 'avx512f', 'avx512_bf16', 'amx_bf16']


def test_installed_libraries_are_the_pinned_ones():
    """`make setup` installs with -c constraints.txt: the libraries inside an episode are the
    versions that made the kept data file; another version can change its bytes."""
    import importlib.metadata as md
    import pathlib

    lines = (pathlib.Path(__file__).parents[1] / 'constraints.txt').read_text().splitlines()
    pins = dict(ln.split('==') for ln in lines if ln and not ln.startswith('#'))
    assert {'mujoco', 'numpy', 'scipy', 'dm_control', 'ogbench'} <= set(pins)
    assert {name: md.version(name) for name in pins} == pins
