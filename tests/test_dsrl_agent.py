"""DSRL: the squashed Gaussian's log-density, the latent policy's bound, where gradients go, the
policy file served by the node."""

from __future__ import annotations

import math

import torch

import pytest

from laser_train.agents.dsrl import squashed_gaussian_log_prob, temperature_loss
from laser_train.policy import load_policy, write_policy_files

from support.baseline_support import ACT, H, OBS, small_agent, toy_batch, update_moves_every_network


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
    ref = math.exp(-0.5 * ((0.7 - 0.3) / math.exp(-0.2)) ** 2) / (
        math.exp(-0.2) * math.sqrt(2 * math.pi)
    )
    ref /= scale * (1 - math.tanh(0.7) ** 2)
    assert abs(squashed_gaussian_log_prob(u0, mu, log_std, scale).exp().item() - ref) < 1e-5


def test_sigma_z_from_table3_bounds_the_latent_and_update_moves_everything():
    torch.manual_seed(0)
    agent = small_dsrl()
    assert agent.sigma_z == 0.5 and agent.target_entropy == -H * ACT / 2  # the code's -d/2
    s = torch.randn(64, OBS) * 10
    z, _ = agent.sample_policy(s)
    assert z.abs().max() <= 0.5
    batch = toy_batch()
    update_moves_every_network(agent, batch)
    agent.optimizer.zero_grad(set_to_none=True)
    actor, _, _ = agent.actor_losses(batch["observations"])
    actor.backward()
    assert agent.temperature.log_alpha.grad is None
    assert all(p.grad is None for p in agent.policy.decoder.parameters())
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(
        p.grad is not None and p.grad.abs().sum() > 0
        for p in agent.policy.latent_actor.parameters()
    )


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
    from laser_train.acting import build_traced_policy

    traced, why = build_traced_policy(pol)
    assert traced is not None, why


def _q_through_decoder(agent, s, z):
    """``Qbar^A(s, clip(mu_dec(z; s)))``, computed here from the pieces."""
    return agent.critic(s, agent.policy.decode(z, s).clamp(-1, 1)).mean(0)


def test_no_latent_critic_and_the_actor_gradient_reaches_q_a_through_the_decoder():
    torch.manual_seed(0)
    agent = small_dsrl()
    assert agent.latent_critic is None and "latent_critic" not in agent.networks()
    assert not any("latent_critic" in k for k in agent.state_dict())
    s = torch.randn(5, OBS)
    z = (0.3 * torch.randn(5, H * ACT)).requires_grad_(True)
    (grad,) = torch.autograd.grad(agent.latent_q(s, z).sum(), z)
    (ref,) = torch.autograd.grad(_q_through_decoder(agent, s, z).sum(), z)
    assert grad.abs().sum() > 0 and torch.allclose(grad, ref, atol=1e-6)
    # noise aliasing (the alternative) differentiates Q^W instead: a different gradient
    alias = small_dsrl_na()
    alias.load_state_dict(agent.state_dict(), strict=False)
    (g_na,) = torch.autograd.grad(alias.latent_q(s, z).sum(), z)
    assert not torch.allclose(g_na, ref, atol=1e-3)


def small_dsrl_na():
    return small_agent("dsrl", dsrl_latent_critic=True, dsrl_entropy_per_dim=1.0)


def test_noise_aliasing_alternative_still_trains_its_latent_critic():
    torch.manual_seed(0)
    agent = small_dsrl_na()
    assert agent.target_entropy == -H * ACT and "latent_critic" in agent.networks()
    update_moves_every_network(agent, toy_batch())


@pytest.mark.parametrize("form, factor", [("alpha", 0.5), ("log_alpha", 1.0)])
def test_temperature_loss_is_alpha_times_the_entropy_gap(form, factor):
    """``alpha (H - H*)`` (the code's): d/dlog_alpha = alpha (H - H*); SAC's form: (H - H*)."""
    log_alpha = torch.tensor(math.log(0.5), requires_grad=True)
    logp = torch.tensor([-1.0, -3.0])  # H = 2
    loss = temperature_loss(log_alpha, logp, target_entropy=-1.0, form=form)
    loss.backward()
    assert log_alpha.grad.item() == pytest.approx(factor * 3.0)
