"""The reach-avoid example: the environment's rules (Appendix E), its dataset, the
ground-truth Q*, the entropy estimator of Figure 3, and the figure command at a tiny size."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from laser_train.envs.reach_avoid import (
    LAYOUT,
    OptimalQ,
    ReachAvoidEnv,
    blocked,
    generate_dataset,
    optimal_value_grid,
    step_position,
)
from laser_train.figures.reach_avoid import METHODS, knn_entropy, run_figure

pytestmark = [pytest.mark.train]


def _env_at(x: float, y: float) -> ReachAvoidEnv:
    env = ReachAvoidEnv()
    env.reset(seed=0)
    env._pos = np.array([x, y])
    return env


def test_a_step_into_the_wall_leaves_the_state_unchanged():
    x0, x1, y0, _ = LAYOUT.wall
    env = _env_at(0.0, y0 - 0.03)  # just below the wall
    obs, r, terminated, truncated, info = env.step([0.0, 1.0])
    np.testing.assert_allclose(obs, [0.0, y0 - 0.03], atol=1e-6)
    assert (r, terminated, info["success"]) == (-1.0, False, False)
    obs, *_ = env.step([1.0, 0.0])  # sideways is free: moves by speed
    np.testing.assert_allclose(obs, [LAYOUT.speed, y0 - 0.03], atol=1e-6)


def test_the_arena_edge_is_an_obstacle_and_actions_are_clipped():
    env = _env_at(-0.97, -0.5)
    obs, *_ = env.step([-1.0, 0.0])
    np.testing.assert_allclose(obs, [-0.97, -0.5], atol=1e-6)
    obs, *_ = env.step([5.0, 0.0])  # clipped to 1: one speed step, not five
    np.testing.assert_allclose(obs, [-0.97 + LAYOUT.speed, -0.5], atol=1e-6)
    with pytest.raises(ValueError, match="non-finite"):
        env.step([np.nan, 0.0])


def test_reaching_the_goal_rewards_zero_and_terminates():
    gx, gy = LAYOUT.goal
    env = _env_at(gx, gy - LAYOUT.goal_radius - 0.05)
    obs, r, terminated, truncated, info = env.step([0.0, 1.0])
    assert (r, terminated, truncated, info["success"]) == (0.0, True, False, True)


def test_episode_truncates_at_the_horizon():
    env = ReachAvoidEnv()
    env.reset(seed=3)
    for t in range(LAYOUT.max_steps):
        _, _, terminated, truncated, _ = env.step([0.0, 0.0])
        assert not terminated
        assert truncated == (t == LAYOUT.max_steps - 1)


def test_reset_seeds_alternate_the_two_start_ranges():
    env = ReachAvoidEnv()
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        x0, x1, y0, y1 = LAYOUT.start_left if seed % 2 == 0 else LAYOUT.start_right
        assert info["side"] == ("left" if seed % 2 == 0 else "right")
        assert x0 <= obs[0] <= x1 and y0 <= obs[1] <= y1
    assert not blocked(np.array([LAYOUT.start_left[0], LAYOUT.start_left[2]]))


def test_dataset_covers_both_ways_round_the_wall_and_some_failures():
    d = generate_dataset(120, seed=0)
    n = len(d["actions"])
    assert all(len(v) == n for v in d.values())
    assert d["observations"].dtype == np.float32 and np.abs(d["actions"]).max() <= 1.0
    ends = np.flatnonzero(d["terminals"] > 0)
    assert len(ends) == 120 and ends[-1] == n - 1
    successes = np.flatnonzero(d["masks"] == 0)
    assert set(successes) <= set(ends)  # success only at an episode's last step
    assert np.all(d["rewards"][successes] == 0) and np.all(d["rewards"][d["masks"] == 1] == -1)
    assert 0.5 < len(successes) / 120 < 0.95  # mostly successes, some failures
    np.testing.assert_allclose(
        d["next_observations"],
        step_position(d["observations"].astype(np.float64), d["actions"].astype(np.float64)),
        atol=1e-5,
    )
    level = (d["observations"][:, 1] > LAYOUT.wall[2]) & (d["observations"][:, 1] < LAYOUT.wall[3])
    xs = d["observations"][level, 0]
    assert (xs < LAYOUT.wall[0]).sum() > 50 and (xs > LAYOUT.wall[1]).sum() > 50  # both gaps used


def test_optimal_value_goes_round_the_wall():
    q = OptimalQ(0.99)
    v = q.value(torch.tensor([[0.0, 0.5], [0.0, -0.3], [-0.6, -0.8]]))
    assert v[0] > v[1] > v[2]  # nearer along the geodesic: higher
    grid = optimal_value_grid(0.99, n=121)
    assert grid.max() <= 0 and np.isfinite(grid).all()
    probe = torch.tensor([LAYOUT.probe]).expand(3, 2)
    a = torch.tensor([[-1.0, 1.0], [1.0, 0.0], [0.0, 0.0]], requires_grad=True)
    qs = q(probe, a)
    assert qs[0] > qs[2] > qs[1]  # from the probe, the left gap is nearer
    qs.sum().backward()
    assert torch.isfinite(a.grad).all() and a.grad[0].abs().sum() > 0
    # a blocked move: s' = s, so Q = -1 + gamma V(s)
    below = torch.tensor([[0.0, LAYOUT.wall[2] - 0.03]])
    assert torch.allclose(q(below, torch.tensor([[0.0, 1.0]])), -1 + 0.99 * q.value(below))


def test_knn_entropy_matches_closed_forms():
    rng = np.random.default_rng(0)
    assert abs(knn_entropy(rng.uniform(0, 1, (4000, 2)))) < 0.05  # log(area 1) = 0
    sigma = 0.3
    want = 1 + math.log(2 * math.pi * sigma**2)  # 2-D Gaussian
    assert abs(knn_entropy(sigma * rng.standard_normal((4000, 2))) - want) < 0.05


# slow: the reach-avoid training of six methods; its environment and dataset tests stay
@pytest.mark.slow
def test_figure_command_smoke(tmp_path, capsys):
    from laser_train.cli import main

    out = tmp_path / "fig"
    args = [
        "figure",
        "reach-avoid",
        "--out",
        str(out),
        "--steps",
        "12",
        "--rollouts",
        "1",
        "--bandit-iters",
        "2",
        "--episodes",
        "8",
        "--workers",
        "1",
        "--set",
        "hidden_dims=16,16",
    ]
    assert main(args) == 0
    res = json.loads((out / "results.json").read_text())
    assert set(res["methods"]) == set(METHODS)
    for name in ("fig1_rollouts", "fig2_q_landscape", "fig3_pareto", "fig7_reform_latents"):
        assert (out / f"{name}.png").stat().st_size > 10_000
    kinds = [(p["kind"], p["alpha"]) for p in res["figure3"]]
    assert ("laser", 0.1) in kinds and ("dsrl", 0.1) in kinds and ("reform", 0.1) in kinds
    assert all(math.isfinite(p["entropy"]) and math.isfinite(p["q_mean"]) for p in res["figure3"])
    assert all(m["episodes"] == 2 for m in res["methods"].values())
    from laser_train.policy import load_policy

    policy, meta = load_policy(res["methods"]["LASER"]["policy_dir"])
    assert (
        meta["method"] == "LASER"
        and policy.spec.horizon == 1
        and policy.spec.hidden_dims == (16, 16)
    )
    assert res["overrides"] == {"hidden_dims": [16, 16]}
    before = (out / "results.json").read_bytes()
    capsys.readouterr()
    assert main(args) == 2  # never replaces a finished run
    assert "already holds a reach-avoid figure run" in capsys.readouterr().err
    assert (out / "results.json").read_bytes() == before


def test_figure_refuses_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="steps must be a positive"):
        run_figure(tmp_path / "a", steps=0)
    with pytest.raises(ValueError, match="must include LASER"):
        run_figure(tmp_path / "b", methods=["DSRL"])
    with pytest.raises(ValueError, match="grad_clip must be one of"):
        run_figure(tmp_path / "c", overrides={"grad_clip": "sometimes"})


def test_laser_data_generates_reach_avoid_and_never_replaces_it(tmp_path, capsys):
    from laser_train.data.cli import main

    assert (
        main(["generate", "reach-avoid", "--episodes", "6", "--seed", "1", "--out", str(tmp_path)])
        == 0
    )
    summary = json.loads(capsys.readouterr().out)
    d = np.load(tmp_path / "reach-avoid-v0.npz")
    assert summary["train"]["transitions"] == len(d["actions"]) and summary["val"]["episodes"] == 1
    np.testing.assert_array_equal(d["actions"], generate_dataset(6, seed=1)["actions"])  # seeded
    before = (tmp_path / "reach-avoid-v0.npz").read_bytes()
    assert main(["generate", "reach-avoid", "--episodes", "9", "--out", str(tmp_path)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (tmp_path / "reach-avoid-v0.npz").read_bytes() == before


@pytest.mark.figure
@pytest.mark.timeout(3600)  # six methods trained: 40 min on a loaded 2-core CI machine
def test_full_figure_run_shows_the_papers_story(tmp_path):
    """The default command (minutes on 2 cores): LASER reaches the goal from both start ranges,
    the no-entropy ablation does not, the no-support variant leaves the data's support, and every
    Gaussian (DSRL) operating point of Figure 3 is dominated by a flow-latent (LASER) one."""
    res = run_figure(tmp_path / "full")
    m = res["methods"]
    assert m["LASER"]["success_left"] >= 0.5 and m["LASER"]["success_right"] >= 0.5
    assert m["no entropy"]["success"] < m["LASER"]["success"] - 0.3
    assert (
        m["no support (QAM, tau=100)"]["off_support_fraction"]
        > m["LASER"]["off_support_fraction"] + 0.2
    )
    assert all(res["figure3_dsrl_points_dominated_by_laser"].values())
