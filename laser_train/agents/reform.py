"""ReFORM: a reflected flow latent policy trained by plain gradient ascent on Q (the paper's
Sec. F.2, eq. 56; Appendix C.1, eq. 41-42), by default as the authors' code runs it for Table 5.

Networks, trained together every step on the same batch with one Adam step (global clip 10):

1. decoder ``v_dec(x, t; s)``: exactly LASER's BC flow (flow matching from
   ``q_L = U(B_l^d)``, eq. 8);
2. critic ``Q_k(s, a)``: LASER's ensemble and chunked pessimistic TD (``critic.py``), the next
   chunk from the acting path;
3. one-step decoder ``mu_w(s, z)`` (``reform_decoder = 'one_step'``, the code's): distilled from the
   BC flow, ``mean |mu_w(s, z) - clip(mu_dec(z; s))|^2``, ``z ~ U(B_l^d)``, weight 1;
4. latent policy ``v_pol(w, t; s)``: ``reform_q_coef * (-E_w[Qbar(s, clip(D(mu_pol(w; s); s)))])``
   (eq. 56 with weight ``0.1`` in the code, 1 in the paper), back-propagated through the latent flow
   integrated with the reflected Euler step (eq. 41) and through the frozen decoder ``D`` and
   critic. ``D`` is the one-step decoder (code) or the 10-step flow decoder (``'flow'``). No
   entropy term, no base flow: the reflection keeps samples in the ball, and its "static flow"
   (eq. 42) is ReFORM's implicit regulariser.

The base of the latent flow, ``w``: the code draws ``w ~ U(B_l^d)``, the ball of radius
``l = sqrt(d)`` itself (``reform_base = 'ball'``, the default); the paper's eq. 56 writes
``w ~ q_B = N(0, sigma0^2 I)``, kept as ``'gaussian'``. A Gaussian ``w`` lies outside the ball with
probability ``1 - p = 0.001`` and eq. 41 does not pull it in, so every policy file's ball
projection after the latent ODE keeps the support constraint (for a ball base it is a no-op up to
the reflection's discretisation).

Acting (policy file): ``w`` from the base (``PolicySpec.base_prior``), reflected latent ODE,
projection, then ``a = clip(mu_w(s, z))`` (``acting = 'one_step'``) or the flow decoder
(``acting = 'flow'``). Non-finite gradients (``reform_nonfinite = 'zero'``, the code's): every
gradient of that step is zeroed and the step goes on (Adam's moments still move the weights); the
step's ``grad_nonfinite`` metric is 1 and its non-finite metrics are reported as 0, so the
trainer's finite-metrics check does not stop the run. The critic is Table 1's 8-member mean
ensemble with Table 2's pessimistic backup, as for every baseline in the paper.
"""

from __future__ import annotations

import copy
import dataclasses

import torch

from ..flows import euler_integrate, sample_uniform_ball
from ..networks import Critic
from ..policy import ChunkPolicy
from .base import Agent
from .bc import decoder_flow_matching_loss
from .critic import chunked_td_loss
from .fql import distillation_loss
from .laser import _frozen
from .reform_config import ReformConfig, get_config  # its settings and their defaults

__all__ = ["ReformAgent", "ReformConfig", "get_config"]


def reform_policy_loss(q: torch.Tensor, q_coef: float = 1.0) -> torch.Tensor:
    """Eq. 56 weighted: ``-q_coef * E[Qbar(s, a)]`` (``q`` per sample, differentiable w.r.t. the
    latent policy; the code's ``q_coef`` is 0.1)."""
    return -q_coef * q.mean()


class ReformAgent(Agent):
    name = "reform"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        one_step = cfg.reform_decoder == "one_step"
        super().__init__(
            cfg,
            obs_dim,
            action_dim,
            latent_policy=True,
            latent_map="reflect",
            acting="one_step" if one_step else "flow",
            **kw,
        )
        base_prior = "ball" if cfg.reform_base == "ball" else "gaussian"
        self.spec = dataclasses.replace(self.spec, base_prior=base_prior)
        self.policy = ChunkPolicy(self.spec)  # rebuilt: the spec the policy file carries
        d = self.spec.latent_dim
        self.critic = Critic(obs_dim, d, cfg.hidden_dims, cfg.num_critics)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.q_coef = float(cfg.reform_q_coef)
        self.make_optimizer()
        self._nonfinite = torch.zeros(())
        if cfg.reform_nonfinite == "zero":
            self.optimizer.register_step_pre_hook(self._zero_nonfinite_grads)

    def networks(self):
        nets = {
            "decoder": self.policy.decoder,
            "critic": self.critic,
            "latent_policy": self.policy.latent_policy,
        }
        if self.policy.onestep is not None:
            nets["onestep"] = self.policy.onestep
        return nets

    def sample_base(self, n: int, device=None) -> torch.Tensor:
        """``w ~ U(B_l^d)`` (the code's base) or ``w ~ q_B = N(0, sigma0^2 I_d)`` (eq. 56)."""
        if self.spec.base_prior == "ball":
            return sample_uniform_ball(
                n, self.spec.latent_dim, self.spec.ball_radius, device=device
            )
        return self.spec.sigma0 * torch.randn(n, self.spec.latent_dim, device=device)

    def critic_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        s_next = batch["next_observations"]
        with torch.no_grad():
            a_next, outside = self.policy.act_from_noise(
                s_next, self.sample_base(s_next.shape[0], s_next.device)
            )
        loss, info = chunked_td_loss(
            self.critic, self.target_critic, batch, a_next, self.cfg.rho, self.cfg.std_mode
        )
        info["projected_fraction"] = outside.float().mean()
        return loss, info

    def distill_loss(self, s: torch.Tensor) -> torch.Tensor:
        """The one-step decoder's loss: ``mean |mu_w(s, z) - clip(mu_dec(z; s))|^2``,
        ``z ~ U(B_l^d)``, the 10-step flow decoder a fixed target."""
        z = sample_uniform_ball(
            s.shape[0], self.spec.latent_dim, self.spec.ball_radius, device=s.device
        )
        with torch.no_grad():
            a_flow = self.policy.decode(z, s).clamp(-1.0, 1.0)
        return distillation_loss(self.policy.onestep(s, z), a_flow)

    def frozen_decoder(self, s: torch.Tensor):
        """``z -> D(z; s)`` with the decoder's parameters detached: the one-step decoder, or 10
        Euler steps of the flow decoder."""
        if self.policy.onestep is not None:
            onestep = _frozen(self.policy.onestep)
            return lambda z: onestep(s, z)
        dec = _frozen(self.policy.decoder)
        return lambda z: euler_integrate(lambda x, t: dec(x, t, s), z, self.spec.flow_steps)

    def latent_policy_loss(self, s: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Eq. 56 through the reflected latent flow (eq. 41), the frozen decoder and the frozen
        critic ensemble's mean, weighted by ``reform_q_coef``."""
        z = self.policy.latent_ode(
            self.sample_base(s.shape[0], s.device), s
        )  # reflected, differentiable
        zb, outside = self.policy.to_ball(z)
        a = self.frozen_decoder(s)(zb).clamp(-1.0, 1.0)
        q = _frozen(self.critic)(s, a).mean(0)
        return reform_policy_loss(q, self.q_coef), {
            "policy_q": q.detach().mean(),
            "projected_fraction_policy": outside.float().mean(),
        }

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        s = batch["observations"]
        critic_loss, info = self.critic_loss(batch)
        policy_loss, policy_info = self.latent_policy_loss(s)
        losses = {
            "decoder": decoder_flow_matching_loss(self.policy, s, batch["actions"], batch["valid"]),
            "critic": critic_loss,
            "latent_policy": policy_loss,
        }
        if self.policy.onestep is not None:
            losses["onestep"] = self.distill_loss(s)
        return losses, {**info, **policy_info}

    # -- the code's guard: a non-finite gradient is zeroed, the step goes on -----------------------
    @torch.no_grad()
    def _zero_nonfinite_grads(self, optimizer, args, kwargs) -> None:
        """Adam's step pre-hook (after clipping): if any gradient has a non-finite entry, every
        gradient of this step becomes 0 (the code's ``tree_where(grad_ill, zeros, grad)``)."""
        grads = [p.grad for g in optimizer.param_groups for p in g["params"] if p.grad is not None]
        bad = ~torch.stack([torch.isfinite(g).all() for g in grads]).all()
        self._nonfinite = bad.float()
        if bad:
            for g in grads:
                g.zero_()

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        metrics = super().update(batch)
        if self.cfg.reform_nonfinite == "zero":
            if self._nonfinite > 0:  # this step's losses / norms may be NaN: reported as 0, counted
                metrics = {
                    k: torch.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0)
                    for k, v in metrics.items()
                }
            metrics["grad_nonfinite"] = self._nonfinite.clone()
        return metrics
