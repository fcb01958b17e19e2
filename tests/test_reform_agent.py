"""ReFORM (eq. 41, 42, 56): the reflected Euler step,
where the loss's gradient goes, the policy file."""

from __future__ import annotations

import math

import pytest
import torch

from laser_train.flows import euler_integrate, reflected_euler_integrate, sample_uniform_ball
from laser_train.policy import load_policy, write_policy_files

from support.baseline_support import (
    ACT,
    H,
    OBS,
    radial_ks_pvalue,
    small_agent,
    toy_batch,
    update_moves_every_network,
)


def small_reform():
    return small_agent("reform")


def test_reflected_step_inside_is_euler_and_outward_step_is_static():
    r = 1.0
    x0 = torch.tensor([[0.1, 0.0], [0.9, 0.0], [0.0, 0.95]])
    inward = lambda x, t: -0.5 * x  # noqa: E731  (stays inside: plain Euler)
    assert torch.allclose(
        reflected_euler_integrate(inward, x0, 10, r), euler_integrate(inward, x0, 10)
    )
    outward = lambda x, t: 3.0 * x / x.norm(dim=-1, keepdim=True)  # noqa: E731  (along the normal)
    out = reflected_euler_integrate(outward, x0, 10, r)
    # eq. 42: once a step would leave the ball along n, the sample stops where it is ("static flow")
    assert (out.norm(dim=-1) <= r + 1e-6).all()
    assert torch.allclose(out[1], x0[1]) and torch.allclose(out[2], x0[2])
    tangential = lambda x, t: torch.stack([-x[:, 1], x[:, 0]], -1) * 5 + x * 2  # noqa: E731
    out = reflected_euler_integrate(tangential, x0, 10, r)
    assert (out.norm(dim=-1) <= r * 1.3).all()  # the normal part removed every step


def test_update_moves_every_network_and_policy_loss_reaches_only_the_latent_policy():
    torch.manual_seed(0)
    agent = small_reform()
    batch = toy_batch()
    update_moves_every_network(agent, batch)
    agent.optimizer.zero_grad(set_to_none=True)
    agent.latent_policy_loss(batch["observations"])[0].backward()
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(p.grad is None for p in agent.policy.decoder.parameters())
    assert all(p.grad is None for p in agent.policy.onestep.parameters())
    assert any(p.grad is not None for p in agent.policy.latent_policy.parameters())


def test_policy_file_acts_with_the_reflected_flow_and_the_one_step_decoder(tmp_path):
    torch.manual_seed(0)
    agent = small_reform()
    agent.update(toy_batch())
    write_policy_files(tmp_path / "reform", agent.policy, agent.policy_metadata())
    pol, meta = load_policy(tmp_path / "reform")
    assert pol.spec.latent_map == "reflect" and meta["agent"] == "reform"
    assert pol.spec.acting == "one_step" and pol.spec.base_prior == "ball"
    obs = torch.randn(4, OBS)
    a, _ = pol.act(obs, generator=torch.Generator().manual_seed(2))
    w = sample_uniform_ball(
        4, H * ACT, pol.spec.ball_radius, generator=torch.Generator().manual_seed(2)
    )
    z = reflected_euler_integrate(
        lambda x, t: pol.latent_policy(x, t, obs), w, 10, pol.spec.ball_radius
    )
    z, _ = pol.to_ball(z)
    assert torch.allclose(a.view(4, -1), pol.onestep(obs, z).clamp(-1, 1), atol=1e-6)
    assert not torch.allclose(a.view(4, -1), pol.decode(z, obs).clamp(-1, 1), atol=1e-3)
    from laser_train.acting import build_traced_policy

    traced, why = build_traced_policy(pol)
    assert traced is not None, why
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    assert torch.equal(traced.act(obs[:1], False, g1)[0], pol.act(obs[:1], False, g2)[0])


def test_flow_decoder_alternative_acts_through_the_flow(tmp_path):
    torch.manual_seed(0)
    agent = small_agent("reform", reform_decoder="flow", reform_base="gaussian")
    assert agent.policy.onestep is None and "onestep" not in agent.networks()
    write_policy_files(tmp_path / "reform", agent.policy, agent.policy_metadata())
    pol, _ = load_policy(tmp_path / "reform")
    obs = torch.randn(4, OBS)
    a, _ = pol.act(obs, generator=torch.Generator().manual_seed(2))
    w = pol.spec.sigma0 * torch.randn(4, H * ACT, generator=torch.Generator().manual_seed(2))
    z = reflected_euler_integrate(
        lambda x, t: pol.latent_policy(x, t, obs), w, 10, pol.spec.ball_radius
    )
    z, _ = pol.to_ball(z)
    assert torch.allclose(a.view(4, -1), pol.decode(z, obs).clamp(-1, 1), atol=1e-6)


def test_latent_base_is_uniform_in_the_ball_of_radius_sqrt_d():
    """KS test of the radial law: ``(|w|/l)^d ~ U(0, 1)`` for ``U(B_l^d)``, ``l = sqrt(d)``; eq.
    56's Gaussian ``q_B`` (the alternative) fails the same test."""
    torch.manual_seed(0)
    agent = small_reform()
    radius = math.sqrt(H * ACT)
    assert agent.spec.ball_radius == pytest.approx(radius)
    for w in (agent.sample_base(4000), agent.policy.draw_noise(4000)):
        assert w.norm(dim=-1).max() <= radius + 1e-5
        assert radial_ks_pvalue(w, radius) > 1e-3
    gauss = small_agent("reform", reform_base="gaussian")
    assert radial_ks_pvalue(gauss.sample_base(4000), radius) < 1e-6
    assert radial_ks_pvalue(gauss.policy.draw_noise(4000), radius) < 1e-6


def test_one_step_decoder_matches_the_flow_decoder_after_a_short_distillation():
    torch.manual_seed(0)
    agent = small_agent("reform", hidden_dims=(64, 64))
    s = torch.randn(64, OBS)
    z = sample_uniform_ball(64, H * ACT, agent.spec.ball_radius)
    target = agent.policy.decode(z, s).clamp(-1, 1).detach()
    before = (agent.policy.onestep(s, z) - target).pow(2).mean().item()
    opt = torch.optim.Adam(agent.policy.onestep.parameters(), lr=3e-3)
    for _ in range(400):
        opt.zero_grad()
        agent.distill_loss(s).backward()  # fresh latents in the ball each step, decoder fixed
        opt.step()
    after = (agent.policy.onestep(s, z) - target).pow(2).mean().item()
    print(f"\nReFORM distillation: mse {before:.4f} -> {after:.5f} (target var {target.var():.4f})")
    assert after < 0.05 * before and after < 0.1 * target.var().item()


def test_q_loss_goes_through_the_one_step_decoder_weighted_0_1():
    agent = small_reform()
    assert agent.q_coef == pytest.approx(0.1)
    s = torch.randn(8, OBS)
    torch.manual_seed(3)
    loss, info = agent.latent_policy_loss(s)
    torch.manual_seed(3)
    z, _ = agent.policy.to_ball(agent.policy.latent_ode(agent.sample_base(8), s))
    q_one = agent.critic(s, agent.policy.onestep(s, z).clamp(-1, 1)).mean(0).mean()
    q_flow = agent.critic(s, agent.policy.decode(z, s).clamp(-1, 1)).mean(0).mean()
    assert loss.item() == pytest.approx(-0.1 * q_one.item(), rel=1e-5)
    assert abs(q_one.item() - q_flow.item()) > 1e-4  # the two decoders differ at initialisation


def _nan_batch():
    b = toy_batch()
    b["rewards"][0] = float("nan")  # the critic's gradient becomes NaN
    return b


def test_non_finite_gradients_are_zeroed_and_the_step_goes_on():
    torch.manual_seed(0)
    agent = small_reform()
    before = [p.detach().clone() for p in agent.parameters()]
    metrics = agent.update(_nan_batch())
    assert metrics["grad_nonfinite"].item() == 1.0
    assert all(torch.isfinite(v) for v in metrics.values())  # the trainer's check passes
    # first Adam step with zero gradients: nothing moves, nothing is NaN
    assert all(torch.equal(a, p) for a, p in zip(before, agent.parameters()))
    metrics = agent.update(toy_batch())
    assert metrics["grad_nonfinite"].item() == 0.0
    assert all(torch.isfinite(p).all() for p in agent.parameters())
    keep = small_agent("reform", reform_nonfinite="keep")  # no guard: the weights go NaN
    keep.update(_nan_batch())
    assert not all(torch.isfinite(p).all() for p in keep.critic.parameters())
