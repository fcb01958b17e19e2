"""The bridge's simulation core on the real OGBench cube-single env."""

import math

import numpy as np
import pytest

from sim_bridge.bridge.simulation import ActionRejected, Simulation

pytestmark = [pytest.mark.sim]

ENV = "cube-single-play-singletask-task2-v0"


@pytest.fixture(scope="module")
def sim():
    return Simulation(ENV, seed=4, episodes=2)


def test_stamps_are_unique_and_monotonic(sim):
    sim.reset()
    stamps = [sim.stamp_ns]
    for i in range(3):
        rec = sim.step(np.zeros(5), obs_stamp_ns=stamps[0], chunk_index=i)
        stamps.append(rec.stamp_ns)
    assert stamps == sorted(set(stamps))
    assert stamps[1] - stamps[0] == int(round(sim.dt * 1e9))
    assert sim.summary.length == 3 and sim.summary.seed == 4


def test_same_seed_same_episode_as_a_plain_env():
    a, b = Simulation(ENV, seed=11), Simulation(ENV, seed=11)
    assert np.array_equal(a.reset(), b.reset())
    act = np.full(5, 0.3)
    assert np.array_equal(
        a.step(act, obs_stamp_ns=0, chunk_index=0).effector,
        b.step(act, obs_stamp_ns=0, chunk_index=0).effector,
    )


@pytest.mark.parametrize(
    "action, needle",
    [
        (np.zeros(4), "expects 5"),
        (np.array([0, 0, np.nan, 0, 0]), "not finite"),
        (np.array([0, 0, 1.5, 0, 0]), "outside"),
    ],
)
def test_bad_actions_rejected(sim, action, needle):
    with pytest.raises(ActionRejected, match=needle):
        sim.validate_action(action)


def test_episode_summary_closes_at_horizon():
    s = Simulation(ENV, seed=0, episodes=1)
    s.reset()
    ret, rec = 0.0, None
    while not s.needs_reset:
        rec = s.step(np.zeros(5), obs_stamp_ns=0, chunk_index=0, source="timeout_hold")
        ret += rec.reward
    assert rec.truncated and not rec.terminated
    summary = s.summaries[0]
    assert summary.length == 200 and summary.timeouts == 200
    assert math.isclose(summary.episode_return, ret) and not summary.success
    assert math.isnan(summary.time_to_success) and s.finished
