"""LASER: Latent Space Adjoint Matching (paper Sec. 3, Alg. 1, App. D; docs/algorithm.md).

Four networks, trained together every step on the same batch with one Adam step
(``Agent.optimize``, global gradient-norm clipping):

1. decoder ``v_dec(x, t; s)``: flow matching ``q_L = U(B_l^d) -> a`` (eq. 8), the BC loss;
2. base flow ``v_base(w, t)``: state-independent flow matching ``q_B -> q_L`` (Alg. 1 l.13-18);
3. critic ``Q_k(s, a)``, ``k = 1..K``: chunked TD with the pessimistic target (eq. 2 / eq. 48),
   Polyak target network;
4. latent policy ``v_pol(w, t; s)``: adjoint matching (eq. 16-20, 49-50) towards
   ``pi_L* ∝ q_L exp(Q/alpha)`` (eq. 13), or, for the paper's comparisons, ``bptt`` (eq. 11 with
   the entropy of eq. 12) or ``no-entropy`` (gradient ascent on Q, tanh-radial squashing).

The decoder and the latent policy live in ``self.policy`` (a ``ChunkPolicy``): that is all a robot
loads. Acting: ``w ~ q_B`` -> ``mu_pol(w; s)`` (10 Euler steps) -> ``proj`` onto the ball ->
``mu_dec`` (10 Euler steps) -> clip to [-1, 1] (``ChunkPolicy.act``); the critic's next chunk ``a'``
is drawn exactly this way.

Shared work in one adjoint-matching update (``LaserAgent.update``):

* the critic target's latent ODE at ``s'`` and the adjoint-matching SDE at ``s`` run the same
  ``v_pol`` at the same ``t_i``: they are one rollout over ``2B`` rows, one network call per step
  (``policy_paths``);
* the adjoint-matching regression evaluates ``v_pol`` and ``v_base`` at all ``N`` times in one
  call each over ``N*B`` rows; only the lean adjoint (eq. 50) is sequential, being a recursion.

Module-level functions are the pieces with equation numbers; they take networks/callables so the
tests can drive each in isolation (analytic fields and Q's).

Two LASERs (``Config.variant``; docs/algorithm.md, "Paper text and the authors' code"):
``paper-text`` computes what the paper's text and Algorithm 1 say, ``authors`` what the authors'
released code computes. They differ at seven points, each a config field of its own:

====================  ===============================  =========================================
field                 ``paper-text``                   ``authors``
====================  ===============================  =========================================
``adjoint_scale``     ``g_N = -(1/alpha) grad``        clipped ``grad`` over its batch-mean norm,
                                                       times ``1/alpha`` (mean norm = ``1/alpha``)
``adjoint_critic``    online ensemble mean             target ensemble mean
``adjoint_at``        grad of ``Q(dec(proj(w_N)))``    grad of ``Q(dec(z))`` at ``z = proj(w_N)``
``am_loss_scale``     ``(1/(2N)) sum_i``               ``sum_i``
``grad_clip``         one global norm                  latent policy alone; the rest together
``nonfinite_grads``   the run stops                    that group's step is zeroed, counted
``chunk_targets``     return stops at a success        whole chunk; chunks across an episode end
                                                       weigh 0 (``batches.py``)
====================  ===============================  =========================================

Choices the paper leaves open, fixed here:

* critic loss = mean over members and batch (the JAX agents' ``.mean()``) of the squared errors
  times the batch's ``weight`` (``batches.py``);
* every policy loss is stopped at the critic and the decoder (adjoint matching differentiates w.r.t.
  ``w_N`` only; ``bptt`` / ``no-entropy`` use parameter-detached copies), so the one summed backward
  of ``Agent.optimize`` gives each network only its own loss's gradient;
* ``bptt``: eq. 12's entropy is that of ``mu_pol`` before the projection (the projected law has no
  density on the sphere); the ``projected_fraction`` metric is the acting path's (ODE at ``s'``).
"""

from __future__ import annotations

import copy
import math
from typing import Callable

import torch
from torch import nn

from ..flows import euler_integrate, sample_uniform_ball
from ..networks import Critic, VelocityField
from .base import Agent
from .bc import decoder_flow_matching_loss
from .critic import chunked_td_loss, ensemble_std, pessimistic_td_target  # noqa: F401  (eq. 2 / 48)
from .laser_config import LaserConfig, get_config  # its settings and their defaults

__all__ = ["LaserAgent", "LaserConfig", "get_config"]

Velocity = Callable[
    [torch.Tensor, torch.Tensor], torch.Tensor
]  # (x, t) -> v; t a float or a (n, 1) tensor


# --------------------------------------------------------------------------------------------------
# 2. base flow q_B -> q_L
# --------------------------------------------------------------------------------------------------


def base_flow_matching_loss(
    v_base: nn.Module, n: int, d: int, radius: float, sigma0: float, device=None
) -> torch.Tensor:
    """Alg. 1 l.13-18: ``E |v_base(x_t, t) - (x1 - x0)|^2`` with ``x0 ~ q_B = N(0, sigma0^2 I)``,
    ``x1 ~ q_L^unif = U(B_l^d)``, ``x_t = (1-t) x0 + t x1``, ``t ~ U[0, 1]``. State-independent."""
    x0 = sigma0 * torch.randn(n, d, device=device)
    x1 = sample_uniform_ball(n, d, radius, device=device)
    t = torch.rand(n, 1, device=device)
    return (v_base((1 - t) * x0 + t * x1, t) - (x1 - x0)).pow(2).mean()


# --------------------------------------------------------------------------------------------------
# 3. critic
# --------------------------------------------------------------------------------------------------

# ``ensemble_std`` and ``pessimistic_td_target`` (eq. 2 / 48) live in ``critic.py``, shared with the
# baselines; imported above.


# --------------------------------------------------------------------------------------------------
# 4. latent policy: adjoint matching
# --------------------------------------------------------------------------------------------------


def am_schedule(steps: int, sigma0: float, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Times ``t_i = i/N`` and the memoryless noise
    ``sigma_i = sigma0 sqrt(2 (1 - t_i + dt) / (t_i + dt))``.

    Eq. 49 has ``sigma_t = sigma0 sqrt(2 (1-t)/t)``; discretised (docs/algorithm.md): the
    ``1/t`` is taken at ``t_i + dt`` (no singularity at ``t_0 = 0``) and ``1 - t`` at
    ``1 - t_i + dt`` (so ``sigma_{N-1} > 0`` and the loss weight ``2/sigma_i`` stays
    finite), as in the QAM code.
    """
    dt = 1.0 / steps
    t = torch.arange(steps, dtype=torch.float32, device=device) * dt
    return t, sigma0 * torch.sqrt(2 * (1 - t + dt) / (t + dt))


def memoryless_sde_step(
    w: torch.Tensor, v: torch.Tensor, t: float, sigma: float, dt: float, noise: torch.Tensor
) -> torch.Tensor:
    """One Euler-Maruyama step of eq. 16 as discretised by eq. 49 (docs/algorithm.md):
    ``w + dt (2 v - w/(t + dt)) + sqrt(dt) sigma n``."""
    return w + dt * (2 * v - w / (t + dt)) + math.sqrt(dt) * sigma * noise


def clip_terminal_adjoint(
    g: torch.Tensor, mode: str = "norm", quantile: float = 0.9
) -> torch.Tensor:
    """Reward clipping (App. D, after [16]). ``norm``: samples whose L2 norm exceeds the batch's
    ``quantile`` are rescaled to that norm, direction kept; ``element``: every entry is clipped to
    the ``quantile`` of the absolute entries; ``off``: unchanged."""
    if mode == "off":
        return g
    if mode == "element":
        thr = torch.quantile(g.detach().abs().flatten(), quantile)
        return g.clamp(-thr, thr)
    norm = g.norm(dim=-1, keepdim=True)
    thr = torch.quantile(norm.detach().flatten(), quantile)
    return g * torch.clamp(thr / norm.clamp_min(1e-12), max=1.0)


def lean_adjoint(
    v_base: Velocity, ws: torch.Tensor, g_final: torch.Tensor, ts: torch.Tensor, dt: float
) -> torch.Tensor:
    """Eq. 19 integrated backwards by eq. 50: ``g_i = g_{i+1} + dt * VJP(b_i, g_{i+1})`` at ``w_i``,
    ``b_i(w) = 2 v_base(w, t_i + dt) - w / (t_i + dt)`` (1/t and the network's time at the right end
    of the step, docs/algorithm.md). ``ws`` is ``(N, B, d)`` =
    ``w_0..w_{N-1}``; returns ``g_0..g_{N-1}``.

    First derivatives only, no parameter gradients. The ``-w/(t+dt)`` part has the analytic VJP
    ``-g/(t+dt)``; only ``v_base`` goes through autograd. A recursion: one VJP per step is the least
    work (a batched all-steps Jacobian would cost ``d`` VJPs per row).
    """
    n = ws.shape[0]
    g = g_final
    out = [g_final] * n
    for i in reversed(range(n)):
        t = float(ts[i]) + dt
        with torch.enable_grad():
            w = ws[i].detach().requires_grad_(True)
            (vjp,) = torch.autograd.grad(v_base(w, t), w, grad_outputs=g)
        g = g + dt * (2 * vjp - g / t)
        out[i] = g
    return torch.stack(out)


def adjoint_matching_loss(
    v_pol_all: torch.Tensor,
    v_base_all: torch.Tensor,
    gs: torch.Tensor,
    sigmas: torch.Tensor,
    scale: str = "mean",
) -> torch.Tensor:
    """Eq. 20 with eq. 18, Alg. 1 l.25: ``mean_batch (1/(2N)) sum_i |(2/sigma_i)(v_pol - v*_i)|^2``,
    ``v*_i = v_base(w_i, t_i) - sigma_i^2 g_i / 2``, computed as
    ``(2/sigma_i)(v_pol - v_base) + sigma_i g_i``. ``scale = 'sum'``: ``mean_batch sum_i |...|^2``
    (the authors' code; ``2N`` times larger).

    All arguments are ``(N, B, d)`` (``sigmas`` is ``(N,)``); only ``v_pol_all`` carries gradients.
    """
    n = gs.shape[0]
    sig = sigmas.view(n, 1, 1)
    resid = (2 / sig) * (v_pol_all - v_base_all.detach()) + sig * gs.detach()
    total = resid.pow(2).sum(-1).sum(0).mean()
    return total if scale == "sum" else total / (2 * n)


def normalise_adjoint(g: torch.Tensor, inv_alpha: float) -> torch.Tensor:
    """``adjoint_scale = 'mean-norm'`` (the authors' code):
    ``g / max(mean_b |g_b|, 1e-6) * (1/alpha)``, so the batch-mean norm of the terminal adjoint is
    ``1/alpha`` whatever the critic's scale."""
    return g * (inv_alpha / g.norm(dim=-1).mean().clamp_min(1e-6))


# --------------------------------------------------------------------------------------------------
# the `bptt` variant: entropy by the continuity equation (eq. 12)
# --------------------------------------------------------------------------------------------------


def input_jacobian(v: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``J[b, j, k] = dv_j / dx_k`` per row, differentiable (``create_graph``): ``d`` VJPs batched
    in one backward call (``is_grads_batched``)."""
    b, d = x.shape
    eye = torch.eye(d, dtype=x.dtype, device=x.device).unsqueeze(1).expand(d, b, d)
    (jac,) = torch.autograd.grad(v, x, grad_outputs=eye, is_grads_batched=True, create_graph=True)
    return jac.transpose(0, 1)  # (d, B, d) [j, b, k] -> (B, d, d)


def divergence(v: torch.Tensor, x: torch.Tensor, exact: bool = True) -> torch.Tensor:
    """``div_x v = tr(dv/dx)`` per row, differentiable. Exact: the Jacobian's trace (small ``d``);
    otherwise Hutchinson's estimator with one Rademacher probe."""
    if exact:
        return input_jacobian(v, x).diagonal(dim1=1, dim2=2).sum(-1)
    eps = torch.randint(0, 2, x.shape, device=x.device).to(x.dtype) * 2 - 1
    (vjp,) = torch.autograd.grad(v, x, grad_outputs=eps, create_graph=True)
    return (vjp * eps).sum(-1)


def gaussian_neg_log_prob(w: torch.Tensor, sigma0: float) -> torch.Tensor:
    """``-log q_B(w)`` for ``q_B = N(0, sigma0^2 I_d)``."""
    d = w.shape[-1]
    return 0.5 * d * math.log(2 * math.pi * sigma0**2) + w.pow(2).sum(-1) / (2 * sigma0**2)


ENTROPY_ESTIMATORS = ("trace", "hutchinson")


def flow_with_entropy(
    velocity: Callable, w: torch.Tensor, steps: int, sigma0: float, estimator: str = "trace"
) -> tuple[torch.Tensor, torch.Tensor]:
    """``mu_pol(w)`` by eq. 47 and the per-sample entropy term of eq. 12,
    ``-log q_B(w) + sum_k dt * div v(x_k, t_k)`` (the continuity equation, Euler in time), with the
    exact Jacobian trace (``trace``, small ``d``) or one-probe Hutchinson (``hutchinson``)."""
    if estimator not in ENTROPY_ESTIMATORS:
        raise ValueError(
            f"entropy estimator must be one of {ENTROPY_ESTIMATORS}, got {estimator!r}"
        )
    dt = 1.0 / steps
    x = w if w.requires_grad else w.requires_grad_(True)
    ent = gaussian_neg_log_prob(w.detach(), sigma0)
    for k in range(steps):
        v = velocity(x, k * dt)
        ent = ent + dt * divergence(v, x, exact=estimator == "trace")
        x = x + dt * v
    return x, ent


def _frozen(module: nn.Module) -> Callable:
    """``module`` as a function of its inputs only: parameters detached, so a policy loss sends no
    gradient into the critic or the decoder (the JAX agents' ``params=`` omitted)."""
    params = {k: p.detach() for k, p in module.named_parameters()}
    return lambda *args: torch.func.functional_call(module, params, args)


# --------------------------------------------------------------------------------------------------
# the agent
# --------------------------------------------------------------------------------------------------


class LaserAgent(Agent):
    name = "laser"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        # bptt only: how eq. 12's volume change is computed (flow_with_entropy); not a Config field
        self.entropy_estimator = kw.pop("entropy_estimator", "trace")
        super().__init__(
            cfg,
            obs_dim,
            action_dim,
            latent_policy=True,
            latent_map="tanh_squash" if cfg.extraction == "no-entropy" else "project",
            **kw,
        )
        self.extraction = cfg.extraction
        # bptt differentiates a divergence (create_graph): the fused kernels' exact double-backward
        # fallback recomputes every layer in ATen and measured far slower than plain ATen there
        self.fused_ok = cfg.extraction != "bptt"
        d = self.spec.latent_dim
        self.alpha = 1.0 / cfg.inv_alpha
        self.base = VelocityField(d, 0, cfg.hidden_dims)  # v_base(w, t)
        self.critic = Critic(obs_dim, d, cfg.hidden_dims, cfg.num_critics)  # Q_k(s, a) -> (K, B)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(
            False
        )  # Polyak, not optimised
        # base used inside adjoint matching: the current network (default) or an EMA copy
        self.base_ema = copy.deepcopy(self.base).requires_grad_(False) if cfg.base_ema > 0 else None
        ts, sigmas = am_schedule(cfg.flow_steps, self.spec.sigma0)
        self.register_buffer("am_t", ts, persistent=False)
        self.register_buffer("am_sigma", sigmas, persistent=False)
        self._am_t = ts.tolist()  # python floats for the per-step loops (no tensor syncs)
        self._am_sigma = sigmas.tolist()
        self.make_optimizer()

    def networks(self):
        return {
            "decoder": self.policy.decoder,
            "base": self.base,
            "critic": self.critic,
            "latent_policy": self.policy.latent_policy,
        }

    @property
    def am_base(self) -> VelocityField:
        return self.base_ema if self.base_ema is not None else self.base

    def sample_base(self, n: int, device=None) -> torch.Tensor:
        """``w ~ q_B = N(0, sigma0^2 I_d)``."""
        return self.spec.sigma0 * torch.randn(n, self.spec.latent_dim, device=device)

    # -- 1. decoder (eq. 8) and 2. base flow -------------------------------------------------------
    def decoder_loss(self, batch) -> torch.Tensor:
        return decoder_flow_matching_loss(
            self.policy, batch["observations"], batch["actions"], batch["valid"]
        )

    def base_loss(self, n: int, device=None) -> torch.Tensor:
        return base_flow_matching_loss(
            self.base, n, self.spec.latent_dim, self.spec.ball_radius, self.spec.sigma0, device
        )

    @torch.no_grad()
    def base_ode(self, w: torch.Tensor) -> torch.Tensor:
        """``mu_base(w)``: the base flow's map (10 Euler steps), e.g. to
        check ``q_L = (mu_base)_# q_B``."""
        return euler_integrate(lambda x, t: self.base(x, t), w, self.spec.flow_steps)

    # -- the rollouts ------------------------------------------------------------------------------
    @torch.no_grad()
    def policy_paths(
        self,
        s: torch.Tensor,
        w0: torch.Tensor,
        s_next: torch.Tensor | None = None,
        w0_next: torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The two latent rollouts of an adjoint-matching update, one
        ``v_pol`` call per step on 2B rows.

        * rows ``[:B]``: the memoryless SDE (eq. 16, discretised by eq. 49) at ``s`` from
          ``w0 ~ q_B``, last step noise-free with the base:
          ``w_N = w_{N-1} + dt v_base(w_{N-1}, t_{N-1})``;
        * rows ``[B:]``: the latent policy's ODE ``mu_pol(w0_next; s')`` (eq. 10, 47), as in acting.

        Returns ``ws`` (N, B, d) = ``w_0..w_{N-1}``, ``w_N`` (B, d), and ``mu_pol(w0_next; s')``
        (B', d) (``None`` without ``s_next``). ``noise`` (N-1, B, d)
        defaults to fresh standard normals.
        """
        n, dt = self.spec.flow_steps, 1.0 / self.spec.flow_steps
        b = s.shape[0]
        if noise is None:
            noise = torch.randn(n - 1, *w0.shape, device=w0.device)
        v_pol = self.policy.latent_policy
        both = s_next is not None
        s_both = torch.cat([s, s_next]) if both else s
        w, z = w0, w0_next
        ws = [w]
        for i in range(n - 1):
            t = self._am_t[i]
            v = v_pol(torch.cat([w, z]) if both else w, t, s_both)
            w = memoryless_sde_step(w, v[:b], t, self._am_sigma[i], dt, noise[i])
            if both:
                z = z + dt * v[b:]
            ws.append(w)
        t = self._am_t[n - 1]
        w_final = w + dt * self.am_base(w, t)
        if both:
            z = z + dt * v_pol(z, t, s_next)
        return torch.stack(ws), w_final, z

    def latent_q(
        self, w: torch.Tensor, s: torch.Tensor, project: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The latent-space Q (eq. 7): ``Qbar(s, clip(mu_dec(proj(w); s)))``, ``Qbar`` the ensemble
        mean of the online critic (``adjoint_critic = 'online'``) or of the target critic
        (``'target'``); and which ``w`` needed projection. ``project=False``:
        ``w`` is already in the ball."""
        critic = self.target_critic if self.cfg.adjoint_critic == "target" else self.critic
        z, outside = (
            self.policy.to_ball(w)
            if project
            else (w, torch.zeros(w.shape[0], dtype=torch.bool, device=w.device))
        )
        return critic(s, self.policy.decode(z, s).clamp(-1.0, 1.0)).mean(0), outside

    def terminal_adjoint(
        self, w_final: torch.Tensor, s: torch.Tensor, latent_q: Callable | None = None
    ) -> tuple[torch.Tensor, dict]:
        """Alg. 1 l.22: ``g_N = -(1/alpha) grad_w Qbar(s, clip(mu_dec(proj(w_N); s)))`` w.r.t.
        ``w_N`` only (through the decoder's 10 steps, no parameter gradients), then reward clipping.

        ``adjoint_at = 'projected'``: the gradient is taken at ``z = proj(w_N)`` (the authors'
        forward path projects its last step), not through the projection, so outside the ball its
        radial part is kept. ``adjoint_scale = 'mean-norm'``: the clipped gradient over its
        batch-mean norm, times ``1/alpha`` (``normalise_adjoint``). Reward clipping is scale-free,
        so it commutes with both. ``latent_q(w, s) -> (q (B,), outside (B,))`` replaces the
        decoder + critic (tests: analytic Q)."""
        at_projection = self.cfg.adjoint_at == "projected"
        with torch.enable_grad():
            if at_projection:
                z, outside = self.policy.to_ball(w_final.detach())
                w = z.detach().requires_grad_(True)
                q = latent_q(w, s)[0] if latent_q else self.latent_q(w, s, project=False)[0]
            else:
                w = w_final.detach().requires_grad_(True)
                q, outside = (latent_q or self.latent_q)(w, s)
            (grad,) = torch.autograd.grad(q.sum(), w)
        g = -grad / self.alpha
        if self.cfg.adjoint_scale == "mean-norm":
            g_clipped = normalise_adjoint(
                clip_terminal_adjoint(-grad, self.cfg.reward_clip, self.cfg.reward_clip_quantile),
                self.cfg.inv_alpha,
            )
        else:
            g_clipped = clip_terminal_adjoint(
                g, self.cfg.reward_clip, self.cfg.reward_clip_quantile
            )
        info = {
            "adjoint_norm": g.norm(dim=-1).mean(),
            "adjoint_norm_clipped": g_clipped.norm(dim=-1).mean(),
            "policy_q": q.detach().mean(),
            "projected_fraction_am": outside.float().mean(),
        }
        return g_clipped, info

    # -- 4. latent policy losses -------------------------------------------------------------------
    def adjoint_matching_step(
        self,
        s: torch.Tensor,
        ws: torch.Tensor,
        w_final: torch.Tensor,
        latent_q: Callable | None = None,
    ) -> tuple[torch.Tensor, dict]:
        """Alg. 1 l.19-25 given the forward rollout: terminal adjoint, lean
        adjoint, regression (eq. 18-20)."""
        n, b, d = ws.shape
        dt = 1.0 / n
        g_final, info = self.terminal_adjoint(w_final, s, latent_q)
        gs = lean_adjoint(self.am_base, ws, g_final, self._am_t, dt)
        # all N time steps in one call per network, over N*B rows
        x = ws.reshape(n * b, d)
        t = self.am_t.repeat_interleave(b).unsqueeze(-1)
        v_pol = self.policy.latent_policy(x, t, s.repeat(n, 1)).view(n, b, d)
        with torch.no_grad():
            v_base = self.am_base(x, t).view(n, b, d)
        return adjoint_matching_loss(v_pol, v_base, gs, self.am_sigma, self.cfg.am_loss_scale), info

    def reparameterised_policy_loss(self, s: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """``bptt``: eq. 11, ``-E[Qbar(s, clip(mu_dec(proj(mu_pol(w; s)))))] - alpha H`` with H by
        eq. 12; ``no-entropy``: ``-E[Qbar(s, clip(mu_dec(squash(mu_pol(w; s)))))]`` (Fig. 1c).
        Backpropagation through the latent ODE (and the frozen decoder and critic)."""
        w = self.sample_base(s.shape[0], s.device)
        v_pol = self.policy.latent_policy

        def velocity(x, t):
            return v_pol(x, t, s)

        info = {}
        if self.extraction == "bptt":
            z, ent = flow_with_entropy(
                velocity, w, self.spec.flow_steps, self.spec.sigma0, self.entropy_estimator
            )
        else:
            z = euler_integrate(velocity, w, self.spec.flow_steps)
        zb, outside = self.policy.to_ball(z)
        dec, critic = _frozen(self.policy.decoder), _frozen(self.critic)
        a = euler_integrate(lambda x, t: dec(x, t, s), zb, self.spec.flow_steps).clamp(-1.0, 1.0)
        q = critic(s, a).mean(0)
        info.update(policy_q=q.detach().mean(), projected_fraction_policy=outside.float().mean())
        if self.extraction == "bptt":
            info["entropy"] = ent.detach().mean()
            return -(q + self.alpha * ent).mean(), info
        return -q.mean(), info

    # -- 3. critic (eq. 2 / 48) -------------------------------------------------------------------
    def critic_loss(
        self, batch: dict[str, torch.Tensor], w_next: torch.Tensor
    ) -> tuple[torch.Tensor, dict]:
        """TD loss ``mean_{k,b} (Q_k(s, a) - y)^2`` with the pessimistic chunked target ``y``
        (``pessimistic_td_target``) at ``a' = clip(mu_dec(proj(w_next); s'))``, where ``w_next =
        mu_pol(w; s')``, ``w ~ q_B``, is the acting path's latent (computed without gradients)."""
        s_next = batch["next_observations"]
        with torch.no_grad():
            z_next, outside = self.policy.to_ball(w_next)
            a_next = self.policy.decode(z_next, s_next).clamp(-1.0, 1.0)
            if (
                self.cfg.tps_noise > 0
            ):  # target policy smoothing (TD3), Fig. 2b: a' + clip(eps), eps ~ N(0, s^2)
                eps = (self.cfg.tps_noise * torch.randn_like(a_next)).clamp(
                    -self.cfg.tps_clip, self.cfg.tps_clip
                )
                a_next = (a_next + eps).clamp(-1.0, 1.0)
        loss, info = chunked_td_loss(
            self.critic, self.target_critic, batch, a_next, self.cfg.rho, self.cfg.std_mode
        )
        info["projected_fraction"] = outside.float().mean()
        return loss, info

    # -- one update --------------------------------------------------------------------------------
    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """All four losses on the same batch (in ``self.compute()``: precision, fused kernels), one
        Adam step (global clipping), then the Polyak targets. Metrics are 0-d tensors."""
        s, s_next = batch["observations"], batch["next_observations"]
        b = s.shape[0]
        with self.compute():
            if self.extraction == "adjoint":
                # one rollout pass for both: the critic's next latent at s' (ODE) and
                # the AM paths at s (SDE)
                ws, w_final, w_next = self.policy_paths(
                    s, self.sample_base(b, s.device), s_next, self.sample_base(b, s.device)
                )
                critic_loss, info = self.critic_loss(batch, w_next)
                policy_loss, policy_info = self.adjoint_matching_step(s, ws, w_final)
            else:
                with torch.no_grad():
                    w_next = self.policy.latent_ode(self.sample_base(b, s.device), s_next)
                critic_loss, info = self.critic_loss(batch, w_next)
                policy_loss, policy_info = self.reparameterised_policy_loss(s)
            losses = {
                "decoder": self.decoder_loss(batch),
                "base": self.base_loss(b, s.device),
                "critic": critic_loss,
                "latent_policy": policy_loss,
            }
        metrics = self.optimize(losses)
        self.update_targets()
        metrics.update({k: v.detach() for k, v in {**info, **policy_info}.items()})
        return metrics

    @torch.no_grad()
    def update_targets(self) -> None:
        """Polyak ``phi' <- phi' + tau (phi - phi')``; the base EMA
        likewise with rate ``base_ema``."""
        super().update_targets()
        if self.base_ema is not None:
            torch._foreach_lerp_(
                list(self.base_ema.parameters()), list(self.base.parameters()), self.cfg.base_ema
            )
