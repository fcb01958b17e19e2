"""load_task / validate_file: OGBench's loader and relabelling, one-line errors for bad files."""

import os
import warnings

import numpy as np
import ogbench
import pytest

from laser_train.data import DatasetError, describe, load_task, validate_file
from laser_train.data import generate as gen
from laser_train.data.load import resolve_dataset_path

pytestmark = [pytest.mark.sim]

warnings.filterwarnings('ignore', message='.*precision lowered by casting.*')
warnings.filterwarnings('ignore', message='.*DISPLAY environment variable.*')

TASK = 'cube-single-play-singletask-task2-v0'
STEPS = 30


@pytest.fixture(scope='module')
def raw():
    """A small real dataset (3 episodes of 30 steps) from the oracles, as in-memory arrays."""
    spec = gen.parse_dataset_name('cube-single-play')
    env = gen._make_env(spec, STEPS)
    eps = [gen.generate_episode(spec, 0, 'train', i, env=env, max_steps=STEPS)[0] for i in range(3)]
    return {k: np.concatenate([e[k] for e in eps]) for k in eps[0]}


@pytest.fixture(scope='module')
def env():
    return ogbench.make_env_and_datasets(TASK, env_only=True)


def write(directory, arrays, name='cube-single-play-v0.npz', val=True):
    path = os.path.join(directory, name)
    gen.write_npz(path, arrays)
    if val:
        gen.write_npz(path.replace('.npz', '-val.npz'), arrays)
    return path


def expect_error(path, env, match):
    with pytest.raises(DatasetError) as ei:
        validate_file(path, env, TASK)
    msg = str(ei.value)
    assert '\n' not in msg and path in msg, msg
    assert match in msg, msg
    return msg


def test_load_matches_ogbench_relabelling(tmp_path, raw):
    path = write(tmp_path, raw)
    env, train, val = load_task(TASK, dataset_path=path)
    _, ref_train, ref_val = ogbench.make_env_and_datasets(
        TASK, dataset_path=path, compact_dataset=False
    )
    assert (
        set(train)
        == set(ref_train)
        == {'observations', 'actions', 'next_observations', 'terminals', 'rewards', 'masks'}
    )
    for k in ref_train:
        np.testing.assert_array_equal(train[k], ref_train[k], err_msg=k)
        np.testing.assert_array_equal(val[k], ref_val[k], err_msg=k)
    d = describe(train)
    assert d['transitions'] == 3 * (STEPS - 1) and d['episodes'] == 3
    assert d['obs_dim'] == 28 and d['action_dim'] == 5
    assert 0.0 <= d['success_fraction'] <= 1.0
    assert d['success_fraction'] == pytest.approx(float((train['masks'] == 0).mean()))


def test_resolution_default_dir_and_generate_hint(tmp_path, raw):
    with pytest.raises(DatasetError) as ei:
        resolve_dataset_path(TASK, dataset_dir=str(tmp_path))
    msg = str(ei.value)
    assert '\n' not in msg
    assert f'laser-data generate cube-single-play --episodes 1000 --seed 0 --out {tmp_path}' in msg
    path = write(tmp_path, raw)
    assert resolve_dataset_path(TASK, dataset_dir=str(tmp_path)) == path
    _, train, _ = load_task(TASK, dataset_dir=str(tmp_path))
    assert len(train['observations']) == 3 * (STEPS - 1)
    with pytest.raises(DatasetError, match='antmaze'):
        resolve_dataset_path(
            'antmaze-large-navigate-singletask-task1-v0', dataset_dir=str(tmp_path)
        )
    with pytest.raises(DatasetError, match='not found'):
        load_task(TASK, dataset_path=str(tmp_path / 'nope.npz'))


def test_missing_val_file_gives_none(tmp_path, raw):
    path = write(tmp_path, raw, val=False)
    with pytest.warns(UserWarning, match='no validation file'):
        _, train, val = load_task(TASK, dataset_path=path)
    assert val is None and len(train['observations']) == 3 * (STEPS - 1)
    assert sorted(os.listdir(tmp_path)) == ['cube-single-play-v0.npz']


def test_truncated_and_corrupt_files(tmp_path, raw, env):
    path = write(tmp_path, raw, val=False)
    data = open(path, 'rb').read()
    half = str(tmp_path / 'half.npz')
    open(half, 'wb').write(data[: len(data) // 2])
    expect_error(half, env, 'not a readable .npz')
    corrupt = str(tmp_path / 'corrupt.npz')
    mid = len(data) // 3
    open(corrupt, 'wb').write(
        data[:mid] + bytes(b ^ 0xFF for b in data[mid : mid + 64]) + data[mid + 64 :]
    )
    with pytest.raises(DatasetError) as ei:
        validate_file(corrupt, env, TASK)
    assert corrupt in str(ei.value) and '\n' not in str(ei.value)
    empty = str(tmp_path / 'empty.npz')
    open(empty, 'wb').close()
    expect_error(empty, env, 'empty')
    # through load_task too: the error comes before OGBench sees the file
    with pytest.raises(DatasetError, match='not a readable'):
        load_task(TASK, dataset_path=half)


@pytest.mark.parametrize(
    'mutate, match',
    [
        (lambda d: d.pop('actions'), 'missing key(s) actions'),
        (lambda d: d.pop('qpos'), 'missing key(s) qpos'),
        (lambda d: d['observations'].__setitem__((5, 3), np.nan), 'non-finite'),
        (lambda d: d.__setitem__('observations', d['observations'][:, :27]), 'observation dim 27'),
        (lambda d: d.__setitem__('actions', d['actions'][:-1]), 'rows'),
        (lambda d: d['terminals'].__setitem__(-1, False), 'not True at the last step'),
        (lambda d: d['actions'].__setitem__((0, 0), 1.5), 'outside [-1, 1]'),
        (lambda d: d.__setitem__('observations', d['observations'][:, :, None]), 'must be 2-D'),
        (lambda d: d.__setitem__('actions', d['actions'].astype(np.int64)), 'dtype int64'),
        (lambda d: d.__setitem__('qpos', d['qpos'][:, :20]), 'qpos dim 20'),
    ],
    ids=[
        'no-actions',
        'no-qpos',
        'nan',
        'obs-dim',
        'length',
        'last-terminal',
        'action-range',
        'obs-3d',
        'action-dtype',
        'qpos-dim',
    ],
)
def test_validation_errors(tmp_path, raw, env, mutate, match):
    d = {k: v.copy() for k, v in raw.items()}
    mutate(d)
    path = write(tmp_path, d, val=False)
    expect_error(path, env, match)


def test_valid_file_passes_and_bad_val_file_is_caught(tmp_path, raw, env):
    path = write(tmp_path, raw)
    shapes = validate_file(path, env, TASK)
    assert shapes['observations'] == (3 * STEPS, 28)
    bad = {k: v.copy() for k, v in raw.items()}
    bad['observations'][0, 0] = np.inf
    gen.write_npz(path.replace('.npz', '-val.npz'), bad)
    with pytest.raises(DatasetError, match='-val.npz'):
        load_task(TASK, dataset_path=path)


def test_not_singletask_name():
    with pytest.raises(ValueError, match='single-task'):
        load_task('cube-single-play-v0')
    assert issubclass(DatasetError, ValueError)
