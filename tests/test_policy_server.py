"""The policy node's core: every input validated, every published action finite and in range."""
import numpy as np
import pytest
import torch

from laser_ros.policy_server import InputRejected, PolicyServer
from laser_train.flows import base_sigma0
from laser_train.policy import ChunkPolicy, PolicySpec


def _policy(obs_dim=6, action_dim=2, h=3):
    d = h * action_dim
    return ChunkPolicy(PolicySpec("laser", obs_dim, action_dim, h, d, d ** 0.5, base_sigma0(d, d ** 0.5), 10,
                                  (16, 16), True))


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


@pytest.mark.parametrize("obs, kind", [(np.zeros(5), "wrong_size"), (np.array([0, 0, np.nan, 0, 0, 0.0]), "non_finite"),
                                       (np.array([0, np.inf, 0, 0, 0, 0.0]), "non_finite")])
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
