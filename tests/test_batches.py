"""ChunkSampler: hand-computed chunks on a tiny synthetic dataset (OGBench's non-compact layout)."""

import json

import numpy as np
import pytest
import torch

from laser_train.batches import ChunkSampler, chunk_stop_indices

GAMMA = 0.5


def tiny_dataset():
    """Two episodes: A = t 0..4 (ends by time limit), B = t 5..8 with a success at t = 7."""
    n = 9
    t = np.arange(n, dtype=np.float32)
    return {
        'observations': np.stack([t, -t], axis=1),
        'next_observations': np.stack([t + 100, -t - 100], axis=1),
        'actions': np.stack([t / 10, -t / 10], axis=1),
        'rewards': np.array([1, 2, 3, 4, 5, 10, 20, 30, 40], dtype=np.float32),
        'masks': np.array([1, 1, 1, 1, 1, 1, 1, 0, 1], dtype=np.float32),
        'terminals': np.array([0, 0, 0, 0, 1, 0, 0, 0, 1], dtype=np.float32),
    }


def act(*ts):
    return np.array([[t / 10, -t / 10] for t in ts], dtype=np.float32)


def check(batch, row, *, obs_t, acts, valid, reward, next_t, discount, n):
    np.testing.assert_allclose(batch['observations'][row], [obs_t, -obs_t])
    np.testing.assert_allclose(batch['actions'][row], act(*acts), rtol=1e-6)
    np.testing.assert_array_equal(batch['valid'][row], valid)
    assert batch['rewards'][row] == pytest.approx(reward)
    np.testing.assert_allclose(batch['next_observations'][row], [next_t + 100, -next_t - 100])
    assert batch['discounts'][row] == pytest.approx(discount)
    assert batch['horizon_steps'][row] == n


def test_stop_indices():
    d = tiny_dataset()
    ep_end, stop = chunk_stop_indices(d['terminals'], d['masks'])
    np.testing.assert_array_equal(ep_end, [4, 4, 4, 4, 4, 8, 8, 8, 8])
    np.testing.assert_array_equal(stop, [4, 4, 4, 4, 4, 7, 7, 7, 8])


def test_full_chunk():
    s = ChunkSampler(tiny_dataset(), horizon=3, gamma=GAMMA, seed=0)
    b = s.gather([0, 1])
    check(
        b,
        0,
        obs_t=0,
        acts=(0, 1, 2),
        valid=[1, 1, 1],
        reward=1 + 0.5 * 2 + 0.25 * 3,
        next_t=2,
        discount=0.125,
        n=3,
    )
    check(
        b,
        1,
        obs_t=1,
        acts=(1, 2, 3),
        valid=[1, 1, 1],
        reward=2 + 0.5 * 3 + 0.25 * 4,
        next_t=3,
        discount=0.125,
        n=3,
    )


def test_episode_end_inside_chunk():
    s = ChunkSampler(tiny_dataset(), horizon=3, gamma=GAMMA, seed=0)
    b = s.gather([3, 4])
    # two steps left: reward truncated, bootstrap gamma^2 (not gamma^3) from the episode's last
    # next state, last action repeated with valid 0
    check(
        b,
        0,
        obs_t=3,
        acts=(3, 4, 4),
        valid=[1, 1, 0],
        reward=4 + 0.5 * 5,
        next_t=4,
        discount=0.25,
        n=2,
    )
    check(b, 1, obs_t=4, acts=(4, 4, 4), valid=[1, 0, 0], reward=5, next_t=4, discount=0.5, n=1)


def test_success_inside_chunk():
    s = ChunkSampler(tiny_dataset(), horizon=3, gamma=GAMMA, seed=0)
    b = s.gather([5, 6, 7, 8])
    # success at t=7: its reward is counted, nothing after; no bootstrap. Actions are not cut.
    check(
        b,
        0,
        obs_t=5,
        acts=(5, 6, 7),
        valid=[1, 1, 1],
        reward=10 + 0.5 * 20 + 0.25 * 30,
        next_t=7,
        discount=0.0,
        n=3,
    )
    check(
        b,
        1,
        obs_t=6,
        acts=(6, 7, 8),
        valid=[1, 1, 1],
        reward=20 + 0.5 * 30,
        next_t=7,
        discount=0.0,
        n=2,
    )
    check(b, 2, obs_t=7, acts=(7, 8, 8), valid=[1, 1, 0], reward=30, next_t=7, discount=0.0, n=1)
    # after the success, inside the same episode: ordinary again
    check(b, 3, obs_t=8, acts=(8, 8, 8), valid=[1, 0, 0], reward=40, next_t=8, discount=0.5, n=1)


def test_h1_is_ordinary_transitions():
    d = tiny_dataset()
    s = ChunkSampler(d, horizon=1, gamma=0.99, seed=0)
    b = s.gather(np.arange(9))
    np.testing.assert_array_equal(b['observations'], d['observations'])
    np.testing.assert_array_equal(b['actions'][:, 0], d['actions'])
    np.testing.assert_array_equal(b['valid'], np.ones((9, 1)))
    np.testing.assert_allclose(b['rewards'], d['rewards'])
    np.testing.assert_array_equal(b['next_observations'], d['next_observations'])
    np.testing.assert_allclose(b['discounts'], 0.99 * d['masks'], rtol=1e-6)
    np.testing.assert_array_equal(b['horizon_steps'], np.ones(9))


def test_sample_shapes_dtypes_and_uniformity():
    s = ChunkSampler(tiny_dataset(), horizon=3, gamma=GAMMA, seed=1)
    b = s.sample(256)
    assert set(b) == {
        'observations',
        'actions',
        'valid',
        'rewards',
        'next_observations',
        'discounts',
        'horizon_steps',
        'weight',
    }
    assert all(isinstance(v, torch.Tensor) and v.dtype == torch.float32 for v in b.values())
    assert b['observations'].shape == (256, 2) and b['actions'].shape == (256, 3, 2)
    assert b['valid'].shape == (256, 3) and b['rewards'].shape == (256,)
    # sampled rows equal gather() of the observations' own indices (obs[t] = [t, -t])
    t = b['observations'][:, 0].numpy().astype(int)
    ref = s.gather(t)
    for k in b:
        np.testing.assert_array_equal(b[k].numpy(), ref[k], err_msg=k)
    # uniform over all transitions
    counts = np.bincount(s.sample_indices(90_000), minlength=9)
    assert counts.min() > 9000 and counts.max() < 11000


def test_resume_state_gives_identical_batches():
    a = ChunkSampler(tiny_dataset(), horizon=3, gamma=GAMMA, seed=7)
    a.sample(5)
    state = json.loads(json.dumps(a.get_state()))
    expected = [a.sample(17) for _ in range(3)]
    b = ChunkSampler(
        tiny_dataset(), horizon=3, gamma=GAMMA, seed=123
    )  # different seed, then restored
    b.set_state(state)
    for e in expected:
        got = b.sample(17)
        for k in e:
            assert torch.equal(e[k], got[k]), k
    # a fresh sampler with the same seed repeats the stream from the start
    c = ChunkSampler(tiny_dataset(), horizon=3, gamma=GAMMA, seed=7)
    d = ChunkSampler(tiny_dataset(), horizon=3, gamma=GAMMA, seed=7)
    assert torch.equal(c.sample(50)['observations'], d.sample(50)['observations'])
    with pytest.raises(ValueError):
        ChunkSampler(tiny_dataset(), horizon=2, gamma=GAMMA, seed=7).set_state(state)


def test_missing_keys_rejected():
    d = tiny_dataset()
    del d['masks']
    with pytest.raises(KeyError, match='masks'):
        ChunkSampler(d, horizon=2, gamma=GAMMA, seed=0)
