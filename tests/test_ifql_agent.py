"""IFQL (eq. 53-55): expectile regression, the in-sample critic target, rejection sampling as the
policy file's acting path, served by the node's traced path unchanged."""

from __future__ import annotations

import pytest
import torch

from laser_train.agents.ifql import expectile_loss, iql_critic_target, value_target
from laser_train.policy import load_policy, write_policy_files

from support.baseline_support import ACT, H, OBS, small_agent, toy_batch, update_moves_every_network


def small_ifql(**cfg):
    return small_agent("ifql", ifql_samples=8, **cfg)


def batch(b=16):
    return toy_batch(b)


def test_expectile_weights_and_target():
    u = torch.tensor([2.0, -2.0])
    assert expectile_loss(u, 0.9).item() == pytest.approx((0.9 * 4 + 0.1 * 4) / 2)
    assert expectile_loss(torch.tensor([-1.0]), 0.9).item() == pytest.approx(
        0.1
    )  # below: weight 1-kappa
    # the minimiser of the expectile loss over a constant is the kappa-expectile (above the mean)
    x = torch.tensor([0.0, 0.0, 0.0, 10.0])
    v = torch.zeros((), requires_grad=True)
    opt = torch.optim.SGD([v], lr=0.05)
    for _ in range(2000):
        opt.zero_grad()
        expectile_loss(x - v, 0.9).backward()
        opt.step()
    assert v.item() == pytest.approx(0.9 * 10 / (0.9 + 3 * 0.1), rel=1e-3)  # = 7.5, mean is 2.5
    assert torch.equal(
        iql_critic_target(torch.tensor([2.0]), torch.tensor([1.0]), torch.tensor([0.5])),
        torch.tensor([2.0]),
    )


def test_update_moves_every_network():
    torch.manual_seed(0)
    agent = small_ifql()
    update_moves_every_network(agent, batch())


def test_rejection_sampling_picks_the_critics_best_candidate_and_serves_traced(tmp_path):
    torch.manual_seed(0)
    agent = small_ifql()
    agent.update(batch())
    write_policy_files(tmp_path / "ifql", agent.policy, agent.policy_metadata())
    pol, _ = load_policy(tmp_path / "ifql")
    assert (
        pol.spec.acting == "rejection" and pol.spec.num_samples == 8 and pol.spec.num_critics == 4
    )
    assert pol.spec.rejection_q == "min"
    obs = torch.randn(2, OBS)
    a, _ = pol.act(obs, generator=torch.Generator().manual_seed(3))
    z = torch.randn(2 * 8, H * ACT, generator=torch.Generator().manual_seed(3))
    s_rep = obs.repeat_interleave(8, 0)
    cand = pol.decode(z, s_rep).clamp(-1, 1)
    q = pol.critic(s_rep, cand).min(0).values.view(2, 8)  # the code's score: the ensemble's min
    for i in range(2):
        best = cand.view(2, 8, -1)[i, q[i].argmax()]
        assert torch.allclose(a[i].reshape(-1), best)
        assert q[i].max() >= q[i].mean()
    from laser_train.acting import build_traced_policy

    traced, why = build_traced_policy(pol)
    assert traced is not None, why
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(traced.act(obs[:1], False, g1)[0], pol.act(obs[:1], False, g2)[0])
    assert torch.equal(
        traced.act(obs[:1], True)[0], pol.act(obs[:1], True)[0]
    )  # one candidate, eager


@pytest.mark.parametrize("select, pick", [("min", 1), ("mean", 0)])
def test_rejection_is_the_argmax_of_the_ensemble_min_by_default(select, pick):
    """Candidate 0 has the higher ensemble mean (2.5 > 1), candidate 1 the higher min (1 > -5):
    the code's 'min' picks 1, eq. 55's mean picks 0."""
    agent = small_agent("ifql", ifql_samples=2, num_critics=2, ifql_select=select)
    pol = agent.policy
    assert pol.spec.rejection_q == select
    pol.critic.forward = lambda s, a: torch.tensor(
        [[10.0, 1.0], [-5.0, 1.0]]
    )  # (K, N) at one state
    w = torch.randn(2, H * ACT)
    cand = pol.decode(w, torch.zeros(2, OBS)).clamp(-1, 1)
    a = pol.rejection_sample(torch.zeros(1, OBS), w)
    assert torch.allclose(a[0], cand[pick]) and not torch.allclose(a[0], cand[1 - pick])


def test_value_target_is_mean_minus_rho_std_of_the_target_ensemble():
    qs = torch.tensor([[1.0, 0.0], [3.0, 0.0]])  # K=2, B=2: mean (2, 0), std (1, 0)
    assert torch.allclose(value_target(qs, 0.5), torch.tensor([1.5, 0.0]))
    assert torch.allclose(value_target(qs, 0.0), torch.tensor([2.0, 0.0]))
    b = batch()
    losses = {}
    for mode in ("pessimistic", "mean"):
        torch.manual_seed(0)
        agent = small_ifql(ifql_value_target=mode)
        agent.target_critic.forward = lambda s, a: torch.stack(
            [torch.ones(s.shape[0]), 3 * torch.ones(s.shape[0])]
        )
        v = agent.v(b["observations"]).detach()
        want = (1.5 if mode == "pessimistic" else 2.0) - v  # rho = 0.5 (Table 2, cube-single)
        losses[mode] = agent.value_loss(b)[0].item()
        assert losses[mode] == pytest.approx(expectile_loss(want, 0.9).item(), rel=1e-6)
    assert losses["pessimistic"] != pytest.approx(losses["mean"])


def test_critic_loss_gives_a_chunk_across_an_episode_end_weight_0():
    """The critic's squared error is weighted by the batch's ``weight`` (0 for a chunk that crosses
    an episode end with ``whole-chunk`` targets, as the code's ``valid[..., -1]``): changing such a
    chunk's reward leaves the loss unchanged; the value loss (unweighted in the code) sees it."""
    torch.manual_seed(0)
    agent = small_ifql()
    b = batch()
    b["weight"] = torch.ones(b["rewards"].shape[0])
    b["weight"][3] = 0.0
    moved = {**b, "rewards": b["rewards"].clone()}
    moved["rewards"][3] += 100.0
    assert agent.critic_loss(moved)[0].item() == pytest.approx(agent.critic_loss(b)[0].item())
    moved["rewards"][4] += 100.0  # a weight-1 chunk does move it
    assert agent.critic_loss(moved)[0].item() > agent.critic_loss(b)[0].item() + 1.0
    moved_obs = {**b, "observations": b["observations"].clone()}
    moved_obs["observations"][3] += 1.0
    assert agent.value_loss(moved_obs)[0].item() != pytest.approx(agent.value_loss(b)[0].item())
