"""ReFORM (eq. 41, 42, 56): the reflected Euler step, where the loss's gradient goes, the policy file."""
from __future__ import annotations

import torch

from laser_train.flows import euler_integrate, reflected_euler_integrate
from laser_train.policy import load_policy, write_policy_files

from baseline_support import ACT, H, OBS, small_agent, toy_batch, update_moves_every_network


def small_reform():
    return small_agent("reform")


def test_reflected_step_inside_is_euler_and_outward_step_is_static():
    r = 1.0
    x0 = torch.tensor([[0.1, 0.0], [0.9, 0.0], [0.0, 0.95]])
    inward = lambda x, t: -0.5 * x                              # noqa: E731  (stays inside: plain Euler)
    assert torch.allclose(reflected_euler_integrate(inward, x0, 10, r), euler_integrate(inward, x0, 10))
    outward = lambda x, t: 3.0 * x / x.norm(dim=-1, keepdim=True)  # noqa: E731  (along the normal)
    out = reflected_euler_integrate(outward, x0, 10, r)
    # eq. 42: once a step would leave the ball along n, the sample stops where it is ("static flow")
    assert (out.norm(dim=-1) <= r + 1e-6).all()
    assert torch.allclose(out[1], x0[1]) and torch.allclose(out[2], x0[2])
    tangential = lambda x, t: torch.stack([-x[:, 1], x[:, 0]], -1) * 5 + x * 2  # noqa: E731
    out = reflected_euler_integrate(tangential, x0, 10, r)
    assert (out.norm(dim=-1) <= r * 1.3).all()                 # the normal part removed every step


def test_update_moves_every_network_and_policy_loss_reaches_only_the_latent_policy():
    torch.manual_seed(0)
    agent = small_reform()
    batch = toy_batch()
    update_moves_every_network(agent, batch)
    agent.optimizer.zero_grad(set_to_none=True)
    agent.latent_policy_loss(batch["observations"])[0].backward()
    assert all(p.grad is None for p in agent.critic.parameters())
    assert all(p.grad is None for p in agent.policy.decoder.parameters())
    assert any(p.grad is not None for p in agent.policy.latent_policy.parameters())


def test_policy_file_acts_with_the_reflected_flow(tmp_path):
    torch.manual_seed(0)
    agent = small_reform()
    write_policy_files(tmp_path / "reform", agent.policy, agent.policy_metadata())
    pol, meta = load_policy(tmp_path / "reform")
    assert pol.spec.latent_map == "reflect" and meta["agent"] == "reform"
    obs = torch.randn(4, OBS)
    a, _ = pol.act(obs, generator=torch.Generator().manual_seed(2))
    w = pol.spec.sigma0 * torch.randn(4, H * ACT, generator=torch.Generator().manual_seed(2))
    z = reflected_euler_integrate(lambda x, t: pol.latent_policy(x, t, obs), w, 10, pol.spec.ball_radius)
    z, _ = pol.to_ball(z)
    assert torch.allclose(a.view(4, -1), pol.decode(z, obs).clamp(-1, 1), atol=1e-6)
