"""LASER's discretisation, hand-checked (docs/algorithm.md, "Adjoint matching step" and "critic"):
memoryless schedule and SDE step, lean adjoint = exact adjoint of the discretised ODE on linear
fields (closed form), terminal adjoint through the decoder w.r.t. ``w_N`` only, reward clipping,
the regression loss and its normalisation, the pessimistic chunked TD target (both std modes),
and the continuity-equation entropy of the ``bptt`` variant."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from laser_train.agents.laser import (
    LaserAgent,
    adjoint_matching_loss,
    am_schedule,
    clip_terminal_adjoint,
    divergence,
    ensemble_std,
    flow_with_entropy,
    gaussian_neg_log_prob,
    lean_adjoint,
    memoryless_sde_step,
    pessimistic_td_target,
)
from laser_train.config import make_config

GAMMA = 0.995


def small_agent(variant="adjoint", obs_dim=3, action_dim=2, horizon=2, **cfg) -> LaserAgent:
    cfg = {"num_critics": 4, **cfg}
    c = make_config(
        "cpu", extraction=variant, horizon=horizon, rho=0.5, hidden_dims=(32, 32), **cfg
    )
    return LaserAgent(c, obs_dim, action_dim)


# -- schedule and forward SDE ----------------------------------------------------------------------


def test_memoryless_schedule_by_hand():
    t, sigma = am_schedule(10, sigma0=0.5)
    assert torch.allclose(t, torch.arange(10) / 10)
    # sigma_i = sigma0 sqrt(2 (1 - t_i + dt) / (t_i + dt)): ends 0.5 sqrt(22) and 0.5 sqrt(0.4)
    assert sigma[0].item() == pytest.approx(0.5 * math.sqrt(22), rel=1e-6)
    assert sigma[9].item() == pytest.approx(0.5 * math.sqrt(0.4), rel=1e-6)
    assert sigma[4].item() == pytest.approx(0.5 * math.sqrt(2 * 0.7 / 0.5), rel=1e-6)
    agent = small_agent()
    assert torch.allclose(agent.am_sigma, am_schedule(10, agent.spec.sigma0)[1])


def test_sde_step_by_hand():
    # w + dt (2 v - w/(t+dt)) + sqrt(dt) sigma n with w=1, v=0.5, t=0, sigma=2, dt=0.1, n=1
    out = memoryless_sde_step(
        torch.tensor([1.0]), torch.tensor([0.5]), 0.0, 2.0, 0.1, torch.tensor([1.0])
    )
    assert out.item() == pytest.approx(1 + 0.1 * (1 - 10) + math.sqrt(0.1) * 2, abs=1e-6)


def test_policy_paths_equal_step_by_step_rollouts():
    """SDE rows: eq. 49 with v_pol for i < N-1 and the noise-free base step last; ODE rows: mu_pol
    exactly as acting computes it (``ChunkPolicy.latent_ode``)."""
    torch.manual_seed(0)
    agent = small_agent()
    b, d, n = 5, agent.spec.latent_dim, agent.spec.flow_steps
    s, s_next = torch.randn(b, 3), torch.randn(b, 3)
    w0, w0_next, noise = agent.sample_base(b), agent.sample_base(b), torch.randn(n - 1, b, d)
    ws, w_final, z = agent.policy_paths(s, w0, s_next, w0_next, noise)
    dt = 1 / n
    with torch.no_grad():
        w = w0
        for i in range(n - 1):
            t = i * dt
            sig = agent.spec.sigma0 * math.sqrt(2 * (1 - t + dt) / (t + dt))
            assert torch.allclose(ws[i], w, atol=1e-5)
            w = (
                w
                + dt * (2 * agent.policy.latent_policy(w, t, s) - w / (t + dt))
                + math.sqrt(dt) * sig * noise[i]
            )
        assert torch.allclose(ws[n - 1], w, atol=1e-5)
        assert torch.allclose(w_final, w + dt * agent.base(w, (n - 1) * dt), atol=1e-5)
        assert torch.allclose(z, agent.policy.latent_ode(w0_next, s_next), atol=1e-5)
    assert ws.shape == (n, b, d)


# -- lean adjoint ----------------------------------------------------------------------------------


def _linear_field(a0: np.ndarray, a1: np.ndarray):
    """``v(w, t) = (A0 + t A1) w``: a linear, time-dependent velocity field."""
    A0, A1 = torch.tensor(a0, dtype=torch.float64), torch.tensor(a1, dtype=torch.float64)
    return lambda w, t: w @ (A0 + float(t) * A1).T


@pytest.mark.parametrize("time_dependent", [False, True])
def test_lean_adjoint_is_exact_adjoint_of_discretised_ode(time_dependent):
    """On ``v = A(t) w`` the discretised map ``w_{i+1} = M_i w_i``, ``M_i = I + dt (2 A(t_i+dt) -
    I/(t_i+dt))`` has the adjoint ``g_i = M_i^T ... M_{N-1}^T g_N`` in closed form; eq. 50 must
    reproduce it. (With a time-independent field this is also the adjoint of the reference SDE's
    drift, whose network is called at ``t_i``.)"""
    rng = np.random.default_rng(0)
    d, n, b = 3, 10, 4
    dt = 1 / n
    a0 = rng.normal(size=(d, d)) * 0.5
    a1 = rng.normal(size=(d, d)) * 0.5 if time_dependent else np.zeros((d, d))
    v = _linear_field(a0, a1)
    ws = torch.tensor(rng.normal(size=(n, b, d)))
    g_final = torch.tensor(rng.normal(size=(b, d)))
    ts = [i * dt for i in range(n)]
    gs = lean_adjoint(v, ws, g_final, ts, dt)
    # closed form
    g = g_final.numpy().T  # (d, b)
    expected = [None] * n
    for i in reversed(range(n)):
        t = ts[i] + dt
        M = np.eye(d) + dt * (2 * (a0 + t * a1) - np.eye(d) / t)
        g = M.T @ g
        expected[i] = g.T
    np.testing.assert_allclose(gs.numpy(), np.stack(expected), rtol=1e-10, atol=1e-12)
    # and autograd through the discretised map from w_i (independent of the recursion)
    for i in (0, 4, n - 1):
        w = ws[i].clone().requires_grad_(True)
        x = w
        for j in range(i, n):
            t = ts[j] + dt
            x = x + dt * (2 * v(x, t) - x / t)
        (grad,) = torch.autograd.grad((x * g_final).sum(), w)
        np.testing.assert_allclose(gs[i].numpy(), grad.numpy(), rtol=1e-10, atol=1e-12)


def test_lean_adjoint_uses_first_derivative_only_and_no_parameter_gradients():
    torch.manual_seed(0)
    agent = small_agent()
    n, b, d = 10, 6, agent.spec.latent_dim
    ws, g = torch.randn(n, b, d), torch.randn(b, d)
    gs = lean_adjoint(agent.base, ws, g, agent._am_t, 0.1)
    assert gs.shape == (n, b, d) and not gs.requires_grad
    assert all(p.grad is None for p in agent.base.parameters())
    # a nonlinear field: step N-1 by hand with an explicit Jacobian
    w = ws[n - 1].clone().requires_grad_(True)
    jac = torch.autograd.functional.jacobian(lambda x: agent.base(x, 1.0).sum(0), w)  # (d, b, d)
    vjp = torch.einsum("jbk,bj->bk", jac, g)
    assert torch.allclose(gs[n - 1], g + 0.1 * (2 * vjp - g / 1.0), atol=1e-5)


# -- terminal adjoint ------------------------------------------------------------------------------


def test_terminal_adjoint_is_decoder_critic_gradient_wrt_w_final():
    torch.manual_seed(0)
    agent = small_agent(reward_clip="off").double()
    b, d = 6, agent.spec.latent_dim
    s = torch.randn(b, 3, dtype=torch.float64)
    w = torch.randn(b, d, dtype=torch.float64)
    w[:2] *= 3 * agent.spec.ball_radius / w[:2].norm(dim=-1, keepdim=True)  # two outside the ball
    g, info = agent.terminal_adjoint(w, s)
    assert all(p.grad is None for p in agent.parameters())  # w.r.t. w_N only

    def latent_q(x):  # Qbar(s, clip(mu_dec(proj(x); s))), per sample
        return agent.latent_q(x, s)[0]

    eps = 1e-6
    fd = torch.zeros_like(w)
    with torch.no_grad():
        for k in range(d):
            e = torch.zeros_like(w)
            e[:, k] = eps
            fd[:, k] = (latent_q(w + e) - latent_q(w - e)) / (2 * eps)
    assert torch.allclose(g, -fd / agent.alpha, rtol=1e-4, atol=1e-6)  # g_N = -(1/alpha) grad Q
    radial = (g[:2] * w[:2]).sum(-1) / w[:2].norm(dim=-1)  # proj kills the radial part
    assert radial.abs().max() < 1e-6 * g[:2].norm(dim=-1).max()
    assert info["projected_fraction_am"].item() == pytest.approx(2 / 6)


@pytest.mark.parametrize("mode", ["norm", "element", "off"])
def test_terminal_adjoint_applies_configured_reward_clipping(mode):
    torch.manual_seed(0)
    agent, raw = small_agent(reward_clip=mode), small_agent(reward_clip="off")
    raw.load_state_dict(agent.state_dict())
    s, w = torch.randn(50, 3), agent.sample_base(50) * 2
    g, info = agent.terminal_adjoint(w, s)
    g_raw, _ = raw.terminal_adjoint(w, s)
    assert torch.allclose(g, clip_terminal_adjoint(g_raw, mode, 0.9), atol=1e-6)
    assert info["adjoint_norm"].item() == pytest.approx(g_raw.norm(dim=-1).mean().item(), rel=1e-5)
    if mode == "norm":
        assert g.norm(dim=-1).max() <= torch.quantile(g_raw.norm(dim=-1), 0.9) * (1 + 1e-5)
        assert info["adjoint_norm_clipped"] < info["adjoint_norm"]


def test_reward_clipping_per_sample_norm_at_quantile():
    norms = torch.arange(1.0, 11.0)  # 1..10; p90 (linear) = 9.1
    direction = torch.nn.functional.normalize(torch.randn(10, 3), dim=-1)
    g = direction * norms[:, None]
    out = clip_terminal_adjoint(g, "norm", 0.9)
    assert torch.allclose(out.norm(dim=-1), torch.clamp(norms, max=9.1), atol=1e-5)
    assert torch.allclose(torch.nn.functional.normalize(out, dim=-1), direction, atol=1e-6)
    assert torch.equal(clip_terminal_adjoint(g, "off"), g)
    el = clip_terminal_adjoint(
        torch.arange(-5.0, 5.0).view(10, 1), "element", 0.9
    )  # |g| = 0..5; p90 = 4.1
    assert el.max().item() == pytest.approx(4.0) and el.min().item() == pytest.approx(-4.1)


# -- regression loss -------------------------------------------------------------------------------


def test_adjoint_matching_loss_by_hand():
    # N=2, B=1, d=1: residuals (2/2)(0.3-0.1) + 2*1 = 2.2 and (2/0.5)(0.1-0.2) + 0.5*(-2) = -1.4
    v_pol = torch.tensor([[[0.3]], [[0.1]]], requires_grad=True)
    v_base = torch.tensor([[[0.1]], [[0.2]]])
    gs = torch.tensor([[[1.0]], [[-2.0]]])
    loss = adjoint_matching_loss(v_pol, v_base, gs, torch.tensor([2.0, 0.5]))
    assert loss.item() == pytest.approx(
        (2.2**2 + 1.4**2) / (2 * 2)
    )  # 1/(2N) sum_i, mean over batch
    loss.backward()
    assert torch.allclose(v_pol.grad.flatten(), torch.tensor([2 * 2.2 * 1.0, 2 * -1.4 * 4.0]) / 4)


def test_adjoint_matching_step_equals_per_step_evaluation():
    """The batched (N*B rows) regression equals the loss evaluated step by step."""
    torch.manual_seed(0)
    agent = small_agent(reward_clip="off")
    b, n = 7, 10
    s = torch.randn(b, 3)
    ws, w_final, _ = agent.policy_paths(s, agent.sample_base(b))
    torch.manual_seed(1)
    loss, _ = agent.adjoint_matching_step(s, ws, w_final)
    g_final, _ = agent.terminal_adjoint(w_final, s)
    gs = lean_adjoint(agent.base, ws, g_final, agent._am_t, 1 / n)
    total = 0.0
    for i in range(n):
        t = i / n
        sig = agent.spec.sigma0 * math.sqrt(2 * (1 - t + 1 / n) / (t + 1 / n))
        with torch.no_grad():
            r = (2 / sig) * (
                agent.policy.latent_policy(ws[i], t, s) - agent.base(ws[i], t)
            ) + sig * gs[i]
        total += r.pow(2).sum(-1)
    assert loss.item() == pytest.approx((total / (2 * n)).mean().item(), rel=1e-5)


# -- critic target ---------------------------------------------------------------------------------

NEXT_Q = torch.tensor(
    [[1.0, 2.0, -4.0], [2.0, 4.0, -4.0], [3.0, 0.0, -4.0]]
)  # K = 3 members, B = 3 chunks
REWARDS = torch.tensor([-1.0, -0.5, -2.0])
# full chunk (h = 5), success after 3 steps (mask 0),
# chunk truncated by the episode end after 3 steps
DISCOUNTS = torch.tensor([GAMMA**5, 0.0, GAMMA**3])


@pytest.mark.parametrize(
    "mode,stds",
    [
        ("population", [math.sqrt(2 / 3), math.sqrt(8 / 3), 0.0]),
        ("sum", [math.sqrt(2), math.sqrt(8), 0.0]),
    ],
)
def test_pessimistic_chunked_td_target_by_hand(mode, stds):
    assert torch.allclose(ensemble_std(NEXT_Q, mode), torch.tensor(stds), atol=1e-6)
    y = pessimistic_td_target(NEXT_Q, REWARDS, DISCOUNTS, rho=0.5, std_mode=mode)
    expected = [-1.0 + GAMMA**5 * (2.0 - 0.5 * stds[0]), -0.5, -2.0 + GAMMA**3 * (-4.0)]
    assert torch.allclose(y, torch.tensor(expected), atol=1e-6)
    assert torch.allclose(
        pessimistic_td_target(NEXT_Q, REWARDS, DISCOUNTS, rho=0.0, std_mode=mode),
        torch.tensor([-1.0 + GAMMA**5 * 2.0, -0.5, -2.0 - 4.0 * GAMMA**3]),
        atol=1e-6,
    )


class _FixedQ(torch.nn.Module):
    def __init__(self, q):
        super().__init__()
        self.q, self.seen = q, None

    def forward(self, s, a):
        self.seen = (s, a)
        return self.q


@pytest.mark.parametrize("mode", ["population", "sum"])
def test_agent_critic_loss_uses_pessimistic_target_at_acting_path_action(mode):
    torch.manual_seed(0)
    agent = small_agent(std_mode=mode, horizon=5, action_dim=1, num_critics=3)
    b = 3
    batch = {
        "observations": torch.randn(b, 3),
        "actions": torch.rand(b, 5, 1) * 2 - 1,
        "valid": torch.ones(b, 5),
        "rewards": REWARDS,
        "next_observations": torch.randn(b, 3),
        "discounts": DISCOUNTS,
        "horizon_steps": torch.tensor([5.0, 3.0, 3.0]),
    }
    agent.target_critic = _FixedQ(NEXT_Q)
    w_next = agent.sample_base(b) * 4  # some outside the ball: projected, as in acting
    loss, info = agent.critic_loss(batch, w_next)
    y = pessimistic_td_target(NEXT_Q, REWARDS, DISCOUNTS, 0.5, mode)
    q = agent.critic(batch["observations"], batch["actions"].reshape(b, -1))
    assert loss.item() == pytest.approx((q - y).pow(2).mean().item(), rel=1e-6)
    assert info["target_q_mean"].item() == pytest.approx(y.mean().item(), rel=1e-6)
    s_seen, a_seen = agent.target_critic.seen
    z, _ = agent.policy.to_ball(w_next)
    assert torch.equal(s_seen, batch["next_observations"])
    assert torch.allclose(a_seen, agent.policy.decode(z, batch["next_observations"]).clamp(-1, 1))


# -- bptt entropy (eq. 12) -------------------------------------------------------------------------


def test_exact_divergence_and_hutchinson_on_linear_field():
    torch.manual_seed(0)
    A = torch.randn(4, 4)
    x = torch.randn(64, 4, requires_grad=True)
    v = x @ A.T + torch.sin(x[:, :1])  # d v_0/d x_0 = A_00 + cos(x_0)
    div = divergence(v, x, exact=True)
    assert torch.allclose(div, torch.trace(A) + torch.cos(x[:, 0]), atol=1e-5)
    est = torch.stack([divergence(x @ A.T, x, exact=False) for _ in range(2000)]).mean()
    assert est.item() == pytest.approx(torch.trace(A).item(), abs=0.15)


def test_flow_entropy_on_linear_field_closed_form():
    """``v = c x``: the continuity-equation term is
    ``sum_k dt * d * c`` and ``-log q_B(w)`` exact."""
    c, d, sigma0 = 0.3, 3, 0.7
    w = torch.randn(10, d)
    z, ent = flow_with_entropy(lambda x, t: c * x, w.clone(), steps=10, sigma0=sigma0)
    assert torch.allclose(z, w * (1 + c / 10) ** 10, atol=1e-5)
    nlp = 0.5 * d * math.log(2 * math.pi * sigma0**2) + w.pow(2).sum(-1) / (2 * sigma0**2)
    assert torch.allclose(gaussian_neg_log_prob(w, sigma0), nlp, atol=1e-5)
    assert torch.allclose(ent, nlp + d * c, atol=1e-5)
    _, ent_h = flow_with_entropy(
        lambda x, t: c * x, w.clone(), steps=10, sigma0=sigma0, estimator="hutchinson"
    )
    assert torch.allclose(ent_h, nlp + d * c, atol=1e-5)  # Rademacher probes are exact for c*I
