"""The policy node's core: every input validated, every published action finite and in range."""

import numpy as np
import pytest
import torch

from laser_train.acting import InputRejected, PolicyServer
from laser_train.flows import base_sigma0
from laser_train.policy import ChunkPolicy, PolicySpec


def _policy(obs_dim=6, action_dim=2, h=3):
    d = h * action_dim
    return ChunkPolicy(
        PolicySpec(
            "laser", obs_dim, action_dim, h, d, d**0.5, base_sigma0(d, d**0.5), 10, (16, 16), True
        )
    )


def test_answers_a_clipped_chunk_and_counts():
    srv = PolicyServer(_policy(), seed=3)
    chunk = srv.answer(np.zeros(6))
    assert chunk.shape == (3, 2) and np.abs(chunk).max() <= 1.0
    assert srv.answered == 1 and srv.latency_stats_ms()["p50_ms"] > 0


def test_same_seed_same_actions_as_in_process_policy():
    pol = _policy()
    srv = PolicyServer(pol, seed=5)
    gen = torch.Generator().manual_seed(5)
    obs = np.random.default_rng(0).normal(size=(4, 6))
    for o in obs:
        ref, _ = pol.act(torch.as_tensor(o, dtype=torch.float32).unsqueeze(0), False, gen)
        assert np.array_equal(srv.answer(o), ref[0].double().numpy())


@pytest.mark.parametrize(
    "obs, kind",
    [
        (np.zeros(5), "wrong_size"),
        (np.array([0, 0, np.nan, 0, 0, 0.0]), "non_finite"),
        (np.array([0, np.inf, 0, 0, 0, 0.0]), "non_finite"),
    ],
)
def test_bad_observations_rejected_with_reason(obs, kind):
    srv = PolicyServer(_policy())
    with pytest.raises(InputRejected) as e:
        srv.answer(obs)
    assert "\n" not in str(e.value)
    assert srv.rejected[kind] == 1 and srv.answered == 0
    srv.answer(np.zeros(6))  # and it keeps serving
    assert srv.answered == 1


def test_non_finite_policy_output_never_returned():
    pol = _policy()
    with torch.no_grad():
        pol.decoder.net.out.bias.fill_(float("nan"))
    srv = PolicyServer(pol)
    with pytest.raises(InputRejected, match="not published"):
        srv.answer(np.zeros(6))
    assert srv.rejected["bad_action"] == 1


# ---------------------------------------------------------------------------------- fleet


def _fleet(pol, batching, seeds, largest=8):
    from laser_train.acting import build_fleet_actor
    from laser_train.acting import build_traced_policy
    from laser_train.acting import FleetServer

    traced, _ = build_traced_policy(pol)
    single = traced if traced is not None else pol
    actor = build_fleet_actor(single, batching, largest=largest)
    return (
        FleetServer(pol, actor, seeds=seeds),
        actor,
        [PolicyServer(single, seed=s) for s in seeds],
    )


def _ticks(n_robots, obs_dim, rng, ticks=12):
    """Ticks of (robot, observation) with 1..8 observations each, robots interleaved, repeats."""
    return [
        [
            (int(rng.integers(n_robots)), rng.normal(size=obs_dim) * float(rng.choice([0.5, 3.0])))
            for _ in range(int(rng.integers(1, 9)))
        ]
        for _ in range(ticks)
    ]


@pytest.mark.parametrize(
    "hidden", [(16, 16), (64, 64)]
)  # small layers: row loop; large: one baddbmm
def test_fleet_batches_are_bit_identical_to_one_server_per_robot(hidden):
    d = 3 * 2
    pol = ChunkPolicy(
        PolicySpec("laser", 6, 2, 3, d, d**0.5, base_sigma0(d, d**0.5), 10, hidden, True)
    )
    with torch.no_grad():  # weights that move the ODEs and reach the ball's boundary
        for p in pol.parameters():
            p.mul_(3.0)
    fleet, actor, singles = _fleet(pol, "exact", [5, 6, 7, 8])
    assert "row-exact batched" in actor.description and "bit-identical" in actor.description
    for tick in _ticks(4, 6, np.random.default_rng(0)):
        got = fleet.answer_batch([(i, o, 0.0) for i, o in tick])
        for (i, o), g in zip(tick, got):
            assert np.array_equal(g, singles[i].answer(o))
    assert fleet.largest_batch > 1 and fleet.batches == 12
    assert [s.answered for s in fleet.robots] == [s.answered for s in singles]


def test_fleet_rejects_a_bad_observation_for_its_robot_only():
    fleet, _, singles = _fleet(_policy(), "exact", [0, 1, 2])
    rng = np.random.default_rng(1)
    good = rng.normal(size=(5, 6))
    got = fleet.answer_batch(
        [
            (0, good[0], 0.0),
            (1, np.array([0, 0, np.nan, 0, 0, 0.0]), 0.0),
            (2, good[1], 0.0),
            (1, np.zeros(5), 0.0),
            (1, good[2], 0.0),
        ]
    )
    assert (
        isinstance(got[1], InputRejected)
        and isinstance(got[3], InputRejected)
        and "\n" not in str(got[3])
    )
    assert fleet.robots[1].rejected == {"non_finite": 1, "wrong_size": 1}
    assert not fleet.robots[0].rejected and not fleet.robots[2].rejected
    # the rejected ones drew no noise: robot 1's answer is seed 1's first draw
    for k, (i, o) in {0: (0, good[0]), 2: (2, good[1]), 4: (1, good[2])}.items():
        assert np.array_equal(got[k], singles[i].answer(o))
    assert fleet.robots[1].answered == 1 and fleet.batched_observations == 3


def test_fleet_fast_batching_is_within_tolerance_and_never_returns_a_bad_action():
    pol = _policy()
    fleet, actor, singles = _fleet(pol, "fast", [3, 4])
    assert "batched matmuls" in actor.description
    for tick in _ticks(2, 6, np.random.default_rng(2), ticks=5):
        for (i, o), g in zip(tick, fleet.answer_batch([(i, o, 0.0) for i, o in tick])):
            np.testing.assert_allclose(g, singles[i].answer(o), atol=1e-4, rtol=0)
    with torch.no_grad():
        pol.decoder.net.out.bias.fill_(float("nan"))
    got = fleet.answer_batch([(0, np.zeros(6), 0.0), (1, np.ones(6), 0.0)])
    assert all(isinstance(g, InputRejected) and "not published" in str(g) for g in got)
    assert (
        fleet.robots[0].rejected["bad_action"] == 1 and fleet.robots[1].rejected["bad_action"] == 1
    )


@pytest.mark.parametrize(
    "agent,variant",
    [
        ("bc", "adjoint"),
        ("laser", "no-entropy"),
        ("reform", "adjoint"),
        ("dsrl", "adjoint"),
        ("fql", "adjoint"),
        ("qam-e", "adjoint"),
        ("ifql", "adjoint"),
    ],
)
def test_every_acting_kind_batches_exactly_or_falls_back_to_one_pass_per_observation(
    agent, variant
):
    from laser_train.agents import make_agent
    from laser_train.config import make_config

    cfg = make_config(
        "cpu",
        agent=agent,
        extraction=variant,
        hidden_dims=(32, 32),
        num_critics=2,
        horizon=3,
        flow_steps=4,
        dsrl_sigma_z=1.0,
        fql_alpha=10.0,
    ).resolved()
    pol = make_agent(cfg, 5, 2).policy.eval()
    fleet, actor, singles = _fleet(pol, "exact", [0, 1, 2])
    # IFQL's critic ensemble runs all candidates in one baddbmm: not row-exact, so it falls back
    assert ("one forward pass per observation" in actor.description) == (agent == "ifql"), (
        actor.description
    )
    for tick in _ticks(3, 5, np.random.default_rng(3), ticks=4):
        for (i, o), g in zip(tick, fleet.answer_batch([(i, o, 0.0) for i, o in tick])):
            assert np.array_equal(g, singles[i].answer(o))


RANGE = {"low": [-1.0] * 6, "high": [1.0] * 6}


def test_observations_far_outside_the_training_range_are_counted_and_answered():
    srv = PolicyServer(_policy(), seed=1)
    srv.set_observation_range(RANGE)
    srv.answer(np.full(6, 2.9))  # within one span (2.0) beyond [-1, 1]: ordinary
    assert srv.outside_range == 0
    chunk = srv.answer(np.array([0, 0, 0, 1e10, 0, 0.0]))
    assert np.isfinite(chunk).all() and np.abs(chunk).max() <= 1.0
    assert srv.outside_range == 1 and srv.answered == 2 and not srv.rejected
    assert "value 3 is 1e+10, far outside the training data's [-3, 3]" in srv.last_outside


def test_refuse_outside_range_refuses_them_as_the_inputs_fault():
    srv = PolicyServer(_policy(), seed=1)
    srv.set_observation_range(RANGE, refuse=True)
    with pytest.raises(InputRejected) as e:
        srv.answer(np.array([0, 0, 0, 0, -50.0, 0]))
    assert srv.rejected == {"outside_training_range": 1} and "value 4 is -50" in str(e.value)
    srv.answer(np.zeros(6))
    assert srv.answered == 1


@pytest.mark.parametrize("known", [True, False])
def test_a_non_finite_answer_to_an_absurd_input_is_the_inputs_fault(known):
    """3e38 is finite in float32 but overflows the network: it used to be counted as the
    policy's bad_action."""
    srv = PolicyServer(_policy(), seed=1)
    if known:
        srv.set_observation_range(RANGE)
    with torch.no_grad():
        srv.policy.decoder.net.hidden[0].weight.fill_(10.0)  # an overflow for 3e38 inputs
    with pytest.raises(InputRejected) as e:
        srv.answer(np.full(6, 3e38))
    assert srv.rejected == {"out_of_range": 1}, srv.rejected
    assert "the policy's answer to it was not finite" in str(e.value)


def test_a_range_that_does_not_fit_is_refused():
    srv = PolicyServer(_policy())
    with pytest.raises(ValueError, match="has 2/2 bounds, the policy observes 6"):
        srv.set_observation_range({"low": [0, 0], "high": [1, 1]})
    with pytest.raises(ValueError, match="low <= high"):
        srv.set_observation_range({"low": [1.0] * 6, "high": [0.0] * 6})
