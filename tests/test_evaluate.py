"""laser_train.evaluate's failure breakdown: where the cube went in each episode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from laser_train.evaluate import CubeProgress, evaluate, failure_mode, failure_modes, make_eval_env

pytestmark = [pytest.mark.train, pytest.mark.sim]

ENV_NAME = "cube-single-play-singletask-task2-v0"


def _ep(success=False, moved=0.0, lift=0.0, min_d=0.15):
    return {
        "success": success,
        "cube_moved": moved,
        "cube_lift": lift,
        "min_target_distance": min_d,
        "final_target_distance": min_d,
    }


def test_failure_mode_kinds_at_their_thresholds():
    assert failure_mode(_ep(success=True, moved=0.2, lift=0.1, min_d=0.01)) is None
    assert failure_mode(_ep(moved=0.009)) == "untouched"
    assert failure_mode(_ep(moved=0.03, lift=0.009)) == "pushed"
    assert failure_mode(_ep(moved=0.03, lift=0.02, min_d=0.081)) == "lifted_far"
    assert failure_mode(_ep(moved=0.03, lift=0.02, min_d=0.079)) == "near_miss"
    # a pushed cube that slid next to the target is still "pushed": lifting is what failed
    assert failure_mode(_ep(moved=0.1, lift=0.0, min_d=0.05)) == "pushed"
    assert failure_mode({"success": False, "cube_moved": None}) is None
    counts = failure_modes([_ep(moved=0.0), _ep(moved=0.03), _ep(moved=0.03), _ep(success=True)])
    assert counts == {"untouched": 1, "pushed": 2, "lifted_far": 0, "near_miss": 0}
    assert failure_modes([{"success": False}]) == {}


def test_cube_progress_measures_moves_lift_and_target_distance_in_metres():
    env = make_eval_env(ENV_NAME)
    _, info = env.reset(seed=3)
    target = env.unwrapped._data.mocap_pos[env.unwrapped._cube_target_mocap_ids[0]].copy()
    p0 = np.asarray(info["privileged/block_0_pos"], dtype=float)
    cube = CubeProgress(env)
    assert cube.available
    cube.reset(info)
    assert cube.fields()["final_target_distance"] == pytest.approx(np.linalg.norm(p0 - target))
    path = [
        p0 + [0.03, 0.0, 0.0],
        p0 + [0.0, 0.04, 0.05],
        target + [0.0, 0.02, 0.0],
        target + [0.0, 0.0, 0.03],
    ]
    for p in path:
        cube.observe({"privileged/block_0_pos": p})
    f = cube.fields()
    assert f["cube_moved"] == pytest.approx(max(np.linalg.norm(p - p0) for p in path))
    assert f["cube_lift"] == pytest.approx(0.05)  # height above the start, not absolute z
    assert f["min_target_distance"] == pytest.approx(0.02)
    assert f["final_target_distance"] == pytest.approx(0.03)


class _StillPolicy:
    """Holds the arm still (zero deltas): the cube is never touched."""

    training = False

    def eval(self):
        return self

    def train(self, mode=True):
        return self

    def act(self, obs, deterministic=False, generator=None):
        return torch.zeros(1, 5, 5), {}


def test_evaluate_counts_a_still_arm_as_untouched():
    res = evaluate(ENV_NAME, _StillPolicy(), 1, seed=0)
    ep = res["per_episode"][0]
    assert not ep["success"] and ep["length"] == 200
    assert ep["cube_moved"] < 1e-3 and ep["min_target_distance"] > 0.04
    assert res["failure_modes"] == {"untouched": 1, "pushed": 0, "lifted_far": 0, "near_miss": 0}


def test_physics_snapshot_replays_a_branch_exactly():
    """Restoring a snapshot and replaying the same actions gives the same trajectory bit for bit;
    without restoring the velocities it would not (the arm is moving when the snapshot is taken)."""
    from laser_train.diagnose import PhysicsSnapshot

    env = make_eval_env(ENV_NAME)
    env.reset(seed=1)
    rng = np.random.default_rng(0)
    for a in rng.uniform(-1, 1, (8, 5)):
        env.step(a)
    raw = env.unwrapped
    snap = PhysicsSnapshot(env)
    actions = rng.uniform(-1, 1, (10, 5))

    def branch():
        return np.stack([raw.step(a)[0] for a in actions])

    first = branch()
    snap.restore()
    assert np.array_equal(branch(), first)
    snap.restore()
    raw._data.qvel[:] = 0.0  # a restore that forgot the velocities
    assert not np.allclose(branch(), first)
