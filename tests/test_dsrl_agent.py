"""DSRL: the squashed Gaussian's log-density, the latent policy's bound, where gradients go, the
policy file served by the node."""
from __future__ import annotations

import math

import torch

from laser_train.agents.dsrl import squashed_gaussian_log_prob
from laser_train.policy import load_policy, write_policy_files

from baseline_support import ACT, H, OBS, small_agent, toy_batch, update_moves_every_network


def small_dsrl():
    return small_agent("dsrl")


def test_log_prob_is_the_change_of_variables_density():
    """1-D: integrate exp(log pi) over z in (-scale, scale) -> 1, and compare with a histogram."""
    mu, log_std, scale = torch.tensor([[0.3]]), torch.tensor([[-0.2]]), 0.5
    u = torch.linspace(-12, 12, 200_001).view(-1, 1)
    z = scale * torch.tanh(u)
    logp = squashed_gaussian_log_prob(u, mu.expand_as(u), log_std.expand_as(u), scale)
    dz = z[1:, 0] - z[:-1, 0]
    mass = (logp.exp()[:-1] * dz).sum().item()
    assert abs(mass - 1.0) < 1e-3
    # a direct check at one point: N(u; mu, s) / (scale * (1 - tanh(u)^2))
    u0 = torch.tensor([[0.7]])
    ref = math.exp(-0.5 * ((0.7 - 0.3) / math.exp(-0.2)) ** 2) / (math.exp(-0.2) * math.sqrt(2 * math.pi))
    ref /= scale * (1 - math.tanh(0.7) ** 2)
    assert abs(squashed_gaussian_log_prob(u0, mu, log_std, scale).exp().item() - ref) < 1e-5


def test_sigma_z_from_table3_bounds_the_latent_and_update_moves_everything():
    torch.manual_seed(0)
    agent = small_dsrl()
    assert agent.sigma_z == 0.5 and agent.target_entropy == -H * ACT
    s = torch.randn(64, OBS) * 10
    z, _ = agent.sample_policy(s)
    assert z.abs().max() <= 0.5
    batch = toy_batch()
    update_moves_every_network(agent, batch)
    agent.optimizer.zero_grad(set_to_none=True)
    actor, _, _ = agent.actor_losses(batch["observations"])
    actor.backward()
    assert all(p.grad is None for p in agent.latent_critic.parameters())
    assert agent.temperature.log_alpha.grad is None
    assert all(p.grad is None for p in agent.policy.decoder.parameters())


def test_policy_file_acts_through_the_squashed_latent(tmp_path):
    torch.manual_seed(0)
    agent = small_dsrl()
    write_policy_files(tmp_path / "dsrl", agent.policy, agent.policy_metadata())
    pol, _ = load_policy(tmp_path / "dsrl")
    assert pol.spec.acting == "squashed_gaussian" and pol.spec.latent_scale == 0.5
    obs = torch.randn(3, OBS)
    a, _ = pol.act(obs, generator=torch.Generator().manual_seed(1))
    eps = torch.randn(3, H * ACT, generator=torch.Generator().manual_seed(1))
    mu, log_std = pol.latent_actor(obs)
    z = 0.5 * torch.tanh(mu + log_std.exp() * eps)
    assert torch.allclose(a.view(3, -1), pol.decode(z, obs).clamp(-1, 1), atol=1e-6)
    from laser_ros.policy_node import build_traced_policy
    traced, why = build_traced_policy(pol)
    assert traced is not None, why
