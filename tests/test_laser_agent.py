"""The LASER agent as the trainer uses it: defaults (Table 1 / docs/algorithm.md), one update on a
synthetic batch for every variant, the Polyak target, gradient routing, acting, state dict."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from scipy.stats import chi2

from laser_train.agents import make_agent
from laser_train.agents.laser import LaserAgent
from laser_train.config import make_config

VARIANTS = ("adjoint", "bptt", "no-entropy")
OBS, ACT, H = 6, 2, 3  # d = 6


def tiny(variant="adjoint", **cfg) -> LaserAgent:
    c = make_config(
        "cpu",
        agent="laser",
        extraction=variant,
        env="cube-single-play-singletask-task2-v0",
        hidden_dims=(32, 32),
        num_critics=4,
        batch_size=16,
        **{"horizon": H, **cfg},
    ).resolved()
    return make_agent(c, OBS, ACT)


def synthetic_batch(b=16, obs=OBS, act=ACT, h=H, gamma=0.995, seed=0) -> dict[str, torch.Tensor]:
    """The batch format of ``laser_train.batches.ChunkSampler`` with random contents."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(1, h + 1, (b,), generator=g)
    valid = (torch.arange(h)[None, :] < n[:, None]).float()
    mask = (torch.rand(b, generator=g) > 0.2).float()
    return {
        "observations": torch.randn(b, obs, generator=g),
        "actions": torch.rand(b, h, act, generator=g) * 2 - 1,
        "valid": valid,
        "rewards": -torch.rand(b, generator=g) * n,
        "next_observations": torch.randn(b, obs, generator=g),
        "discounts": gamma ** n.float() * mask,
        "horizon_steps": n.float(),
    }


def test_registry_and_defaults_follow_table1_and_algorithm_md():
    cfg = make_config("paper", agent="laser", env="cube-single-play-singletask-task2-v0").resolved()
    agent = make_agent(cfg, 28, 5)
    assert isinstance(agent, LaserAgent) and agent.name == "laser" and agent.spec.agent == "laser"
    d = 25  # h = 5 (Table 2) x 5 action dims
    assert agent.spec.horizon == 5 and agent.spec.latent_dim == d and cfg.rho == 0.5
    assert agent.spec.ball_radius == pytest.approx(math.sqrt(d))  # l = sqrt(d)
    assert agent.spec.sigma0 == pytest.approx(
        math.sqrt(d) / math.sqrt(chi2.ppf(0.999, d))
    )  # p = 0.999
    assert agent.alpha == pytest.approx(0.1)  # 1/alpha = 10
    assert torch.allclose(
        agent.am_sigma, agent.spec.sigma0 * torch.sqrt(2 * (1.1 - agent.am_t) / (agent.am_t + 0.1))
    )
    assert (
        agent.spec.flow_steps == 10
        and agent.spec.latent_policy
        and agent.spec.latent_map == "project"
    )
    assert agent.critic.ensemble.num_members == 8 and cfg.tau == 0.005 and cfg.max_grad_norm == 10
    assert agent.cfg.hidden_dims == (512, 512, 512, 512) and cfg.lr == 3e-4 and cfg.gamma == 0.995
    assert agent.base.cond_dim == 0 and agent.policy.latent_policy.cond_dim == 28
    assert set(agent.networks()) == {"decoder", "base", "critic", "latent_policy"}
    assert agent.base_ema is None and cfg.reward_clip == "norm" and cfg.std_mode == "population"
    # q_B puts mass p = 0.999 inside the ball
    torch.manual_seed(0)
    inside = (
        (agent.sample_base(200_000).norm(dim=-1) <= agent.spec.ball_radius).float().mean().item()
    )
    assert inside == pytest.approx(0.999, abs=3e-4)
    # no-entropy squashes instead of projecting
    assert tiny("no-entropy").spec.latent_map == "tanh_squash"


def test_target_critic_is_a_copy_outside_the_optimiser():
    agent = tiny()
    opt_params = {id(p) for g in agent.optimizer.param_groups for p in g["params"]}
    assert not any(id(p) in opt_params for p in agent.target_critic.parameters())
    assert not any(p.requires_grad for p in agent.target_critic.parameters())
    for p, q in zip(agent.critic.parameters(), agent.target_critic.parameters()):
        assert torch.equal(p, q)
    n_opt = sum(p.numel() for g in agent.optimizer.param_groups for p in g["params"])
    assert n_opt == sum(p.numel() for m in agent.networks().values() for p in m.parameters())


@pytest.mark.parametrize("variant", VARIANTS)
def test_update_is_finite_and_changes_every_trainable_network(variant):
    torch.manual_seed(0)
    agent = tiny(variant)
    before = {n: copy.deepcopy(m.state_dict()) for n, m in agent.networks().items()}
    metrics = agent.update(synthetic_batch())
    assert all(math.isfinite(v) for v in metrics.values()), metrics
    for name, net in agent.networks().items():
        for k, v in net.state_dict().items():
            assert not torch.equal(v, before[name][k]), f"{name}.{k} did not change"
    expected = {
        "loss/decoder",
        "loss/base",
        "loss/critic",
        "loss/latent_policy",
        "grad_norm",
        "q_mean",
        "q_std",
        "target_q_mean",
        "next_q_mean",
        "next_q_std",
        "projected_fraction",
        "policy_q",
    }
    if variant == "adjoint":
        expected |= {"adjoint_norm", "adjoint_norm_clipped", "projected_fraction_am"}
    if variant == "bptt":
        expected |= {"entropy"}
    assert expected <= set(metrics), expected - set(metrics)
    if variant == "adjoint":
        assert metrics["adjoint_norm_clipped"] <= metrics["adjoint_norm"] + 1e-6


@pytest.mark.parametrize("variant", VARIANTS)
def test_target_critic_moves_by_exactly_tau(variant):
    torch.manual_seed(0)
    agent = tiny(variant)
    with torch.no_grad():  # make target and online differ before the step
        for p in agent.target_critic.parameters():
            p.add_(0.1 * torch.randn_like(p))
    old = [p.clone() for p in agent.target_critic.parameters()]
    agent.update(synthetic_batch())
    tau = agent.cfg.tau
    for t_old, t_new, online in zip(
        old, agent.target_critic.parameters(), agent.critic.parameters()
    ):
        assert torch.allclose(t_new, t_old + tau * (online - t_old), atol=1e-7)
        assert torch.allclose(t_new, (1 - tau) * t_old + tau * online, atol=1e-7)


def test_base_ema_is_used_by_adjoint_matching_and_moves_at_its_rate():
    torch.manual_seed(0)
    agent = tiny(base_ema=0.05)
    assert agent.am_base is agent.base_ema and agent.base_ema is not agent.base
    old = [p.clone() for p in agent.base_ema.parameters()]
    agent.update(synthetic_batch())
    for e_old, e_new, p in zip(old, agent.base_ema.parameters(), agent.base.parameters()):
        assert torch.allclose(e_new, e_old + 0.05 * (p - e_old), atol=1e-7)
    default = tiny()
    assert default.base_ema is None and default.am_base is default.base


@pytest.mark.parametrize("variant", VARIANTS)
def test_policy_loss_only_reaches_the_latent_policy(variant):
    torch.manual_seed(0)
    agent = tiny(variant)
    s = torch.randn(8, OBS)
    if variant == "adjoint":
        ws, w_final, _ = agent.policy_paths(s, agent.sample_base(8))
        loss, _ = agent.adjoint_matching_step(s, ws, w_final)
    else:
        loss, _ = agent.reparameterised_policy_loss(s)
    loss.backward()
    for name, net in agent.networks().items():
        grads = [p.grad for p in net.parameters()]
        if name == "latent_policy":
            assert all(g is not None and torch.isfinite(g).all() for g in grads) and any(
                g.abs().sum() > 0 for g in grads
            )
        else:
            assert all(g is None for g in grads), name


def test_global_clipping_over_all_four_losses():
    torch.manual_seed(0)
    agent = tiny(max_grad_norm=1e-3)
    snap = {n: [p.clone() for p in m.parameters()] for n, m in agent.networks().items()}
    metrics = agent.update(synthetic_batch())
    assert metrics["grad_norm"] > 1e-3  # pre-clipping norm is reported; Adam's step is scale-free
    assert all(
        not torch.equal(a, b)
        for n, m in agent.networks().items()
        for a, b in zip(snap[n], m.parameters())
    )


def test_acting_matches_algorithm_md():
    """w ~ q_B (or 0) -> mu_pol (10 steps) -> proj -> mu_dec (10 steps) -> clip; the critic's next
    latent path (``policy_paths``' ODE rows) is the same computation."""
    torch.manual_seed(0)
    agent = tiny()
    s = torch.randn(5, OBS)
    g = torch.Generator().manual_seed(3)
    a, info = agent.policy.act(s, generator=g)
    w = agent.spec.sigma0 * torch.randn(
        5, agent.spec.latent_dim, generator=torch.Generator().manual_seed(3)
    )
    with torch.no_grad():
        z = agent.policy.latent_ode(w, s)
        zb, outside = agent.policy.to_ball(z)
        ref = agent.policy.decode(zb, s).clamp(-1, 1).view(5, H, ACT)
        _, _, z_paths = agent.policy_paths(s, agent.sample_base(5), s, w)
    assert torch.allclose(a, ref) and torch.allclose(z_paths, z, atol=1e-6)
    assert info["projected_fraction"] == pytest.approx(outside.float().mean().item())
    a0, _ = agent.policy.act(s, deterministic=True)
    with torch.no_grad():
        z0 = agent.policy.to_ball(
            agent.policy.latent_ode(torch.zeros(5, agent.spec.latent_dim), s)
        )[0]
        assert torch.allclose(a0, agent.policy.decode(z0, s).clamp(-1, 1).view(5, H, ACT))


def test_state_dict_holds_training_state_without_transient_buffers():
    agent = tiny(base_ema=0.01)
    keys = set(agent.state_dict())
    assert any(k.startswith("target_critic.") for k in keys) and any(
        k.startswith("base.") for k in keys
    )
    assert any(k.startswith("base_ema.") for k in keys) and not any(
        k.startswith("am_") for k in keys
    )
    clone = tiny(base_ema=0.01)
    clone.load_state_dict(agent.state_dict(), strict=True)


def test_bptt_hutchinson_entropy_option_runs():
    torch.manual_seed(0)
    c = make_config(
        "cpu",
        agent="laser",
        extraction="bptt",
        horizon=H,
        rho=0.5,
        hidden_dims=(32, 32),
        num_critics=4,
    )
    agent = LaserAgent(c, OBS, ACT, entropy_estimator="hutchinson")
    assert all(math.isfinite(v) for v in agent.update(synthetic_batch()).values())


class _ZeroQ(torch.nn.Module):
    def forward(self, s, a):
        return torch.zeros(3, s.shape[0]) + 0.0 * a.sum(-1)


@pytest.mark.parametrize("variant", ["bptt", "no-entropy"])
def test_reparameterised_losses_are_eq11_and_q_ascent(variant):
    """bptt: ``-(Qbar + alpha H)`` (eq. 11); no-entropy: ``-Qbar``; with Q = 0 the bptt gradient
    raises the entropy (expands the flow)."""
    torch.manual_seed(0)
    agent = tiny(variant)
    s = torch.randn(32, OBS)
    loss, info = agent.reparameterised_policy_loss(s)
    if variant == "bptt":
        assert loss.item() == pytest.approx(
            -(info["policy_q"] + agent.alpha * info["entropy"]).item(), rel=1e-5
        )
        agent.critic = _ZeroQ()
        torch.manual_seed(1)
        loss, info = agent.reparameterised_policy_loss(s)
        loss.backward()
        with torch.no_grad():  # a small step along -grad raises the (same-noise) entropy estimate
            for p in agent.policy.latent_policy.parameters():
                p -= 1e-2 * p.grad
        torch.manual_seed(1)
        _, info2 = agent.reparameterised_policy_loss(s)
        assert info2["entropy"] > info["entropy"]
    else:
        assert loss.item() == pytest.approx(-info["policy_q"].item(), rel=1e-5)


BANDIT_MODES = torch.tensor([[0.6, 0.6], [-0.6, -0.2]])


def bandit_batch(b: int) -> dict[str, torch.Tensor]:
    """One-step task: behaviour is bimodal, the rarer
    mode (30%) pays 1, the other 0; no bootstrap."""
    k = (torch.rand(b) > 0.3).long()
    a = (BANDIT_MODES[k] + 0.05 * torch.randn(b, 2)).clamp(-1, 1)
    return {
        "observations": torch.randn(b, 2),
        "actions": a.view(b, 1, 2),
        "valid": torch.ones(b, 1),
        "rewards": (k == 0).float(),
        "next_observations": torch.randn(b, 2),
        "discounts": torch.zeros(b),
        "horizon_steps": torch.ones(b),
    }


@pytest.mark.slow
def test_laser_picks_the_rewarded_mode_and_stays_in_support():
    """End to end on a bandit. With the default per-sample p90 norm clipping the policy first picks
    the rewarded mode, then drifts back towards the behaviour once fewer than 10% of the terminal
    adjoints carry signal (they are all clipped to the uninformative p90 norm); without clipping it
    holds. Measured (seed 0): 'off' rewarded mode 0.98-0.99, off-support 0.03-0.11; 'norm' rewarded
    0.97 at 1.2k steps, 0.58 at 2.4k, 0.41 at 3k."""
    torch.manual_seed(0)
    cfg = make_config(
        "cpu", horizon=1, rho=0.0, hidden_dims=(64, 64), num_critics=2, lr=1e-3, reward_clip="off"
    )
    agent = LaserAgent(cfg, 2, 2)
    for _ in range(3000):
        metrics = agent.update(bandit_batch(128))
    a, info = agent.policy.act(torch.randn(2000, 2))
    dist = (a.view(-1, 2)[:, None, :] - BANDIT_MODES).norm(dim=-1)
    good = (dist.argmin(-1) == 0).float().mean().item()
    off = (dist.min(-1).values > 0.25).float().mean().item()
    print(
        f"\nbandit: rewarded mode {good:.3f} (data 0.3), off-support {off:.3f}, "
        f"projected {info['projected_fraction']:.3f}, policy_q {metrics['policy_q']:.3f}"
    )
    assert good > 0.9 and off < 0.15 and info["projected_fraction"] < 0.15
