"""LASER's generative pieces at small scale (docs/algorithm.md, "Checks at small scale"):

* the base flow pushes ``q_B = N(0, sigma0^2 I)`` onto the uniform ball (radial KS test, d = 2, 5);
* the decoder reproduces a toy bimodal action distribution (modes and their weights);
* adjoint matching alone, with a fixed analytic Q on the 2-D ball and the pre-trained base flow,
  samples ``pi* ∝ p_base exp(Q/alpha)`` at two temperatures.

Everything trains through the agent's own losses and rollouts (``LaserAgent.base_loss``,
``decoder_loss``, ``policy_paths``, ``adjoint_matching_step``) with small networks and short
schedules; the slow pre-training is shared through module-scoped fixtures. Run with ``-s`` to see
the measured figures.
"""

from __future__ import annotations


import os

import pytest
import torch
from scipy.stats import kstest

from laser_train.agents.laser import LaserAgent
from laser_train.config import cpu_has_bf16_units, make_config
from laser_train.flows import euler_integrate, project_to_ball, sample_uniform_ball

pytestmark = [pytest.mark.train]

HIDDEN = (64, 64)


# every statistical check runs in both precisions (bf16 must pass the same bounds); the
# losses are computed inside ``agent.compute()`` (bf16 autocast + fused kernels) as in training
# bf16 on a CPU without bf16 units is emulated (~20x slower): its cases are left to `make
# test-all`; the fp32 cases stay in `make test`
PRECISIONS = ("fp32", pytest.param("bf16", marks=pytest.mark.slow))


# Where the CPU has no bf16 units, oneDNN emulates bf16 matmuls ~20x slower than fp32: these
# trainings to convergence would take tens of minutes per case. There the bf16 cases are skipped
# (LASER_TEST_EMULATED_BF16=1 runs them anyway); the same bounds run in fp32 everywhere and in
# bf16 on every CPU that has the units.
BF16_SKIP = (
    not cpu_has_bf16_units() and os.environ.get("LASER_TEST_EMULATED_BF16") != "1",
    "bf16 is emulated on this CPU (no amx_bf16/avx512_bf16): ~20x slower; "
    "LASER_TEST_EMULATED_BF16=1 runs it",
)


def skip_emulated_bf16(precision_: str) -> None:
    if precision_ == "bf16" and BF16_SKIP[0]:
        pytest.skip(BF16_SKIP[1])


@pytest.fixture(scope="module", params=PRECISIONS)
def precision(request) -> str:
    skip_emulated_bf16(request.param)
    return request.param


def toy_agent(action_dim: int, lr: float, hidden=HIDDEN, **cfg) -> LaserAgent:
    """A state-free LASER agent (obs_dim 1, always s = 0) with ``d = action_dim`` (h = 1)."""
    return LaserAgent(
        make_config("cpu", horizon=1, rho=0.5, hidden_dims=hidden, lr=lr, **cfg), 1, action_dim
    )


def set_lr(agent: LaserAgent, lr: float) -> None:
    for g in agent.optimizer.param_groups:
        g["lr"] = lr


def radial_ks(z: torch.Tensor, radius: float) -> float:
    """KS distance between the radii of ``z`` and the
    uniform ball's radial CDF ``(r/l)^d`` (1 beyond l)."""
    d = z.shape[-1]
    return float(
        kstest(z.norm(dim=-1).double().numpy(), lambda r: ((r / radius) ** d).clip(0, 1)).statistic
    )


# --------------------------------------------------------------------------------------------------
# base flow q_B -> q_L
# --------------------------------------------------------------------------------------------------


def train_base(d: int, hidden, steps: int, seed: int = 0, precision: str = "fp32") -> LaserAgent:
    """``steps`` Adam steps of Alg. 1 l.13-18 (lr 1e-3, then 1e-4 for the last 500), batch 512."""
    torch.manual_seed(seed)
    agent = toy_agent(d, lr=1e-3, hidden=hidden, precision=precision)
    for i in range(steps):
        if i == steps - 500:
            set_lr(agent, 1e-4)
        with agent.compute():
            loss = agent.base_loss(512)
        agent.optimize({"base": loss})
    return agent


@pytest.fixture(scope="module")
def base_flows(precision) -> dict[int, LaserAgent]:
    """d = 2 (also the adjoint-matching tests' base):
    2 x 64, 1.5k steps; d = 5: 3 x 64, 2.5k steps."""
    return {
        2: train_base(2, HIDDEN, 1500, precision=precision),
        5: train_base(5, (64, 64, 64), 2500, precision=precision),
    }


@pytest.mark.parametrize("d", [2, 5])
def test_base_flow_radial_cdf_is_uniform_ball(base_flows, d):
    agent = base_flows[d]
    radius = agent.spec.ball_radius
    torch.manual_seed(1)
    w = agent.sample_base(4000)
    z10 = agent.base_ode(w)  # the 10 Euler steps every LASER ODE uses
    with torch.no_grad():
        z100 = euler_integrate(lambda x, t: agent.base(x, t), w, 100)
    ks10, ks100, ks_gauss = radial_ks(z10, radius), radial_ks(z100, radius), radial_ks(w, radius)
    outside = float((z10.norm(dim=-1) > radius).float().mean())
    far = float(z10.norm(dim=-1).max() / radius)
    print(
        f"\nbase flow d={d}: KS(10 steps) {ks10:.3f}  KS(100 steps) {ks100:.3f}  "
        f"KS(q_B itself) {ks_gauss:.3f}  "
        f"outside {outside:.3f}  max |z|/l {far:.3f}"
    )
    # a prototype measured 0.18 (d=2) / 0.24 (d=5) with 10 steps, 0.07 with 100; q_B 0.57/0.77
    assert ks10 < 0.3
    assert ks100 < 0.15
    assert ks_gauss > 0.5
    assert outside < 0.05 and far < 1.15


# --------------------------------------------------------------------------------------------------
# decoder: eq. 8 on a bimodal toy
# --------------------------------------------------------------------------------------------------

MODES = torch.tensor([[0.5, 0.5], [-0.5, -0.4]])
MODE0_WEIGHT, MODE_STD = 0.7, 0.05


@pytest.mark.parametrize("precision_", PRECISIONS)
def test_decoder_reproduces_bimodal_actions(precision_):
    skip_emulated_bf16(precision_)
    torch.manual_seed(0)
    agent = toy_agent(2, lr=2e-3, precision=precision_)
    b = 256
    for i in range(1000):
        if i == 800:
            set_lr(agent, 2e-4)
        k = (torch.rand(b) > MODE0_WEIGHT).long()
        a = (MODES[k] + MODE_STD * torch.randn(b, 2)).clamp(-1, 1)
        batch = {
            "observations": torch.zeros(b, 1),
            "actions": a.view(b, 1, 2),
            "valid": torch.ones(b, 1),
        }
        with agent.compute():
            loss = agent.decoder_loss(batch)
        agent.optimize({"decoder": loss})
    with torch.no_grad():  # decode z ~ q_L (the BC path of the same decoder)
        z = sample_uniform_ball(8000, 2, agent.spec.ball_radius)
        x = agent.policy.decode(z, torch.zeros(8000, 1)).clamp(-1, 1)
    dist = (x[:, None, :] - MODES).norm(dim=-1)
    k = dist.argmin(-1)
    w0 = float((k == 0).float().mean())
    means = [x[k == j].mean(0) for j in (0, 1)]
    between = float((dist.min(-1).values > 0.2).float().mean())
    print(
        f"\ndecoder: mode weight {w0:.3f} (data {MODE0_WEIGHT}), "
        f"means {[m.tolist() for m in means]}, "
        f"between modes {between:.3f}"
    )
    assert abs(w0 - MODE0_WEIGHT) < 0.05
    for j in (0, 1):
        assert (means[j] - MODES[j]).abs().max() < 0.07
    assert between < 0.15


# --------------------------------------------------------------------------------------------------
# adjoint matching alone: fixed analytic Q on the 2-D ball
# --------------------------------------------------------------------------------------------------

Q_MEANS = torch.tensor([[0.55, 0.55], [-0.65, -0.35]])
Q_WEIGHTS = torch.tensor([0.6, 0.4])
Q_WIDTH = 0.35


def analytic_q(z: torch.Tensor) -> torch.Tensor:
    """Bimodal ``Q(z) = log sum_k w_k exp(-|z - m_k|^2 / (2 s^2))`` on the latent."""
    d2 = (z[:, None, :] - Q_MEANS).pow(2).sum(-1)
    return torch.logsumexp(torch.log(Q_WEIGHTS) - d2 / (2 * Q_WIDTH**2), dim=-1)


def major_mode(z: torch.Tensor) -> torch.Tensor:
    return ((z[:, None, :] - Q_MEANS).pow(2).sum(-1).argmin(-1) == 0).float()


EDGES = 8  # histogram: 8 x 8 bins over [-l, l]^2


def histogram(z: torch.Tensor, radius: float, weights: torch.Tensor | None = None) -> torch.Tensor:
    edges = torch.linspace(-radius, radius, EDGES + 1)[1:-1]
    ix = torch.bucketize(z[:, 0].clamp(-radius, radius), edges)
    iy = torch.bucketize(z[:, 1].clamp(-radius, radius), edges)
    w = torch.ones(len(z)) if weights is None else weights
    h = torch.zeros(EDGES * EDGES).index_add_(0, ix * EDGES + iy, w)
    return h / h.sum()


def tv(p: torch.Tensor, q: torch.Tensor) -> float:
    return float(0.5 * (p - q).abs().sum())


def init_policy_from_base(agent: LaserAgent) -> None:
    """Start ``v_pol(w, t; s)`` at ``v_base(w, t)`` (zero weights on the state input): adjoint
    matching as fine-tuning of the base flow (Fig. 4). From a random start the minor mode is lost
    at low alpha (see ``test_adjoint_matching_from_scratch``)."""
    pol, base = agent.policy.latent_policy.net, agent.base.net
    with torch.no_grad():
        for name, p in pol.state_dict().items():
            src = base.state_dict()[name]
            if name == "hidden.0.weight":  # columns [s, x, t] vs [x, t]
                p.zero_()
                p[:, pol.hidden[0].in_features - src.shape[1] :] = src
            else:
                p.copy_(src)


def train_adjoint_matching(
    base_agent: LaserAgent,
    alpha: float,
    iters: int,
    batch: int,
    lr: float,
    from_base: bool = True,
    seed: int = 1,
    **cfg,
) -> LaserAgent:
    """Only the latent policy, only the adjoint-matching
    loss, with ``Q(proj(w))`` as the latent Q."""
    torch.manual_seed(seed)
    agent = toy_agent(
        2,
        lr=lr,
        hidden=base_agent.cfg.hidden_dims,
        inv_alpha=1 / alpha,
        precision=base_agent.cfg.precision,
        **cfg,
    )
    agent.base.load_state_dict(base_agent.base.state_dict())
    if from_base:
        init_policy_from_base(agent)
    radius = agent.spec.ball_radius

    def latent_q(w, s):
        z, outside = project_to_ball(w, radius)
        return analytic_q(z), outside

    s = torch.zeros(batch, 1)
    for i in range(iters):
        if i == int(0.75 * iters):
            set_lr(agent, lr / 10)
        with agent.compute():
            ws, w_final, _ = agent.policy_paths(s, agent.sample_base(batch))
            loss, _ = agent.adjoint_matching_step(s, ws, w_final, latent_q=latent_q)
        agent.optimize({"latent_policy": loss})
    return agent


def tilt_figures(
    agent: LaserAgent, base_agent: LaserAgent, alpha: float, n: int = 8000
) -> dict[str, float]:
    """Policy samples (acting path: ODE of v_pol from q_B, proj) against (i) the learned base's tilt
    by self-normalised importance weights on 50k base samples, (ii) the grid integral over the true
    ball."""
    radius = agent.spec.ball_radius
    torch.manual_seed(2)
    with torch.no_grad():
        z, _ = agent.policy.sample_latent(torch.zeros(n, 1))
        zb = project_to_ball(base_agent.base_ode(base_agent.sample_base(50_000)), radius)[0]
    qb = analytic_q(zb)
    wb = torch.softmax(qb / alpha, 0)
    g = torch.linspace(-radius, radius, 401)
    grid = torch.stack(torch.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    grid = grid[grid.norm(dim=-1) <= radius]
    qg = analytic_q(grid)
    wg = torch.softmax(qg / alpha, 0)
    hp = histogram(z, radius)
    return {
        "EQ_policy": float(analytic_q(z).mean()),
        "EQ_snis": float((wb * qb).sum()),
        "EQ_grid": float((wg * qg).sum()),
        "EQ_uniform": float(qg.mean()),
        "major_policy": float(major_mode(z).mean()),
        "major_snis": float((wb * major_mode(zb)).sum()),
        "major_grid": float((wg * major_mode(grid)).sum()),
        "TV_snis": tv(hp, histogram(zb, radius, wb)),
        "TV_grid": tv(hp, histogram(grid, radius, wg)),
        "TV_snis_grid": tv(histogram(zb, radius, wb), histogram(grid, radius, wg)),
    }


ALPHAS = (0.5, 0.2)


@pytest.fixture(scope="module")
def am_figures(base_flows) -> dict[float, dict[str, float]]:
    base = base_flows[2]
    out = {}
    for alpha in ALPHAS:
        agent = train_adjoint_matching(base, alpha, iters=800, batch=128, lr=2e-3)
        out[alpha] = tilt_figures(agent, base, alpha)
        print(
            f"\nadjoint matching ({base.cfg.precision}) alpha={alpha}: "
            + "  ".join(f"{k} {v:.3f}" for k, v in out[alpha].items())
        )
    return out


# slow: adjoint matching trained to convergence on toys; the discretisation: test_laser_math
@pytest.mark.slow
@pytest.mark.parametrize("alpha", ALPHAS)
def test_adjoint_matching_matches_tilt_of_learned_base(am_figures, alpha):
    f = am_figures[alpha]
    assert abs(f["EQ_policy"] - f["EQ_snis"]) < 0.1
    assert f["TV_snis"] < 0.25
    assert abs(f["major_policy"] - f["major_snis"]) < 0.08


# slow: adjoint matching trained to convergence on toys; the discretisation: test_laser_math
@pytest.mark.slow
@pytest.mark.parametrize("alpha", ALPHAS)
def test_adjoint_matching_against_true_uniform_ball_tilt(am_figures, alpha):
    f = am_figures[alpha]  # off by the base flow's own error as well
    assert abs(f["EQ_policy"] - f["EQ_grid"]) < 0.15
    assert f["TV_grid"] < 0.3


# slow: adjoint matching trained to convergence on toys; the discretisation: test_laser_math
@pytest.mark.slow
def test_tilt_sharpens_as_alpha_falls(am_figures):
    hi, lo = am_figures[0.5], am_figures[0.2]
    assert lo["EQ_snis"] > hi["EQ_snis"] + 0.2  # the references differ ...
    assert lo["EQ_policy"] > hi["EQ_policy"] + 0.2  # ... and so do the policies
    assert lo["major_policy"] > hi["major_policy"] + 0.1
    assert hi["EQ_policy"] > hi["EQ_uniform"] + 1.5  # far from the untilted ball


@pytest.mark.slow
@pytest.mark.parametrize("alpha", ALPHAS)
def test_adjoint_matching_from_scratch(base_flows, alpha):
    """The agent's setting (v_pol from a random init), a prototype's schedule (2.5k its, batch 512).
    Reports the figures; only E[Q] is asserted: at low alpha the minor mode is lost from scratch."""
    base = base_flows[2]
    agent = train_adjoint_matching(base, alpha, iters=2500, batch=512, lr=1e-3, from_base=False)
    f = tilt_figures(agent, base, alpha)
    print(
        f"\nadjoint matching from scratch alpha={alpha}: "
        + "  ".join(f"{k} {v:.3f}" for k, v in f.items())
    )
    assert abs(f["EQ_policy"] - f["EQ_snis"]) < 0.15
