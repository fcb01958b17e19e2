"""FQL (eq. 51): the losses, where their gradients go, the one-step acting path, and the policy
file the ROS node serves unchanged."""

from __future__ import annotations

import pytest
import torch

from laser_train.agents.fql import distillation_loss, onestep_policy_loss
from laser_train.policy import load_policy, write_policy_files

from support.baseline_support import ACT, H, OBS, small_agent, toy_batch, update_moves_every_network


def small_fql(**cfg):
    return small_agent("fql", **cfg)


def batch(b=16, seed=0):
    return toy_batch(b, seed)


def test_table3_alpha_and_spec():
    agent = small_fql()
    assert agent.alpha == 300.0  # Table 3, cube-single-play
    assert agent.spec.acting == "one_step" and agent.spec.latent_prior == "gaussian"
    assert set(agent.networks()) == {"decoder", "onestep", "critic"}


def test_eq51_terms():
    a_pi = torch.tensor([[1.0, 2.0], [0.0, 0.0]], requires_grad=True)
    a_flow = torch.tensor([[0.0, 0.0], [0.0, 2.0]])
    d = distillation_loss(a_pi, a_flow)
    assert d.item() == pytest.approx((1 + 4 + 0 + 4) / 4)  # mean squared error (FQL code)
    q = torch.tensor([3.0, 5.0])
    assert onestep_policy_loss(q, d, 10.0).item() == pytest.approx(-4.0 + 10 * 2.25)
    d.backward()
    assert torch.allclose(a_pi.grad, 2 * (a_pi.detach() - a_flow) / 4)


def test_update_moves_every_network_and_the_actor_loss_reaches_only_the_onestep_policy():
    torch.manual_seed(0)
    agent = small_fql()
    update_moves_every_network(agent, batch())
    agent.optimizer.zero_grad(set_to_none=True)
    loss, _ = agent.actor_loss(batch()["observations"])
    loss.backward()
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(p.grad is None for p in agent.policy.decoder.parameters())
    assert any(
        p.grad is not None and p.grad.abs().sum() > 0 for p in agent.policy.onestep.parameters()
    )


def test_q_term_pushes_the_onestep_action_uphill():
    """With the distillation weight ~0 and a critic whose Q grows with the first action coordinate,
    training the one-step policy raises that coordinate (a wrong sign of eq. 51 lowers it)."""
    torch.manual_seed(0)
    agent = small_fql(fql_alpha=1e-6)
    # a stand-in critic at this test's edge: Q_k(s, a) = 5 a_0 for every member
    agent.critic.forward = lambda s, a: 5.0 * a[:, 0].unsqueeze(0).expand(4, -1)
    opt = torch.optim.Adam(agent.policy.onestep.parameters(), lr=1e-2)
    s = torch.randn(64, OBS)
    z = torch.randn(64, H * ACT)
    start = agent.policy.onestep(s, z)[:, 0].mean().item()
    for _ in range(50):
        opt.zero_grad()
        agent.actor_loss(s)[0].backward()
        opt.step()
    assert agent.policy.onestep(s, z)[:, 0].mean().item() > start + 0.3


def test_policy_file_acts_one_step_and_loads_for_the_node(tmp_path):
    torch.manual_seed(0)
    agent = small_fql()
    agent.update(batch())
    write_policy_files(tmp_path / "fql", agent.policy, agent.policy_metadata())
    pol, meta = load_policy(tmp_path / "fql")
    assert pol.spec.acting == "one_step" and meta["agent"] == "fql"
    obs = torch.randn(3, OBS)
    a1, _ = pol.act(obs, generator=torch.Generator().manual_seed(1))
    z = torch.randn(3, H * ACT, generator=torch.Generator().manual_seed(1))
    ref = agent.policy.onestep(obs, z).clamp(-1, 1).view(3, H, ACT)
    assert torch.allclose(a1, ref, atol=1e-6) and a1.abs().max() <= 1.0
    a0, _ = pol.act(obs, deterministic=True)
    assert torch.allclose(
        a0, agent.policy.onestep(obs, torch.zeros(3, H * ACT)).clamp(-1, 1).view(3, H, ACT)
    )
    from laser_train.acting import build_traced_policy

    traced, why = build_traced_policy(pol)
    assert traced is not None, why
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    assert torch.equal(traced.act(obs[:1], False, g1)[0], pol.act(obs[:1], False, g2)[0])
