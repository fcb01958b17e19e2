"""QAM: Q-learning with adjoint matching on the action flow itself (the paper's Sec. F.2, eq. 52;
Table 3 for ``tau``; Table 1: gradient-norm clip 1).

Three networks, trained together every step on the same batch with one Adam step (global clip 1):

1. behaviour flow ``v_beta(x, t; s)``: flow matching (eq. 8) from ``q_L = N(0, I)`` to the data
   (training only: it is the reference of the KL term);
2. critic ``Q_k(s, a)``: LASER's ensemble and chunked pessimistic TD (``critic.py``), the next chunk
   from the acting path;
3. fine-tuned flow ``v_theta(x, t; s)`` (the policy's ``decoder``): adjoint matching towards the
   tilt ``pi_beta(a|s) exp(tau Q(s, a))`` (eq. 52), with LASER's discretisation (``laser.py``:
   memoryless schedule with ``sigma0 = 1`` for the ``N(0, I)`` prior, Euler-Maruyama forward, last
   step noise-free with the reference flow, lean adjoint through the reference, regression on all
   ``N`` times); terminal adjoint ``g_N = -tau grad_a Qbar(s, clip(x_N))``.

This is LASER's latent-space recipe moved to the action space: the difference the paper studies is
the reference (``pi_beta``, a KL regulariser, eq. 52) instead of the latent prior on a bounded
support. By default as the authors' code runs it for Table 5 (the paper's text says none of these):

* the reference flow (last forward step, lean adjoint, ``v_base`` of the regression) is an EMA
  (Polyak, rate ``tau``) copy of ``v_beta`` (``qam_reference = 'ema'``; ``'current'``: ``v_beta``);
* ``Qbar`` of the terminal adjoint is the target critic (``qam_adjoint_critic = 'target'``);
* ``grad_a Qbar`` is capped per sample at the batch's 90th-percentile norm (``qam_adjoint_clip =
  'norm'``, the code's ``clip_q_grad``; LASER's ``clip_terminal_adjoint``); ``'off'`` leaves only
  Table 1's gradient-norm clip 1 (Sec. F.5);
* the regression is summed over the ``N`` steps (``qam_loss_scale = 'sum'``); ``'mean'`` is LASER's
  ``1/(2N)`` (eq. 20 with Alg. 1 l.25).

Acting: ``x_0 ~ N(0, I)`` (or ``0``), the fine-tuned flow's ODE (10 Euler steps), clip: a plain
``flow`` policy file with a Gaussian prior.
"""

from __future__ import annotations

import copy

import torch

from ..networks import Critic, VelocityField
from .base import Agent
from .critic import chunked_td_loss
from .laser import (
    _frozen,
    adjoint_matching_loss,
    am_schedule,
    clip_terminal_adjoint,
    lean_adjoint,
    memoryless_sde_step,
)
from .qam_config import QAMConfig, get_config  # its settings and their defaults

__all__ = ["QAMAgent", "QAMConfig", "get_config"]


class QAMAgent(Agent):
    name = "qam"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        super().__init__(
            cfg, obs_dim, action_dim, latent_policy=False, latent_prior="gaussian", **kw
        )
        d = self.spec.latent_dim
        self.tau_q = float(cfg.qam_tau)
        if self.tau_q <= 0:
            raise ValueError("qam_tau must be > 0 (Table 3; resolve the config first)")
        self.behaviour = VelocityField(d, obs_dim, cfg.hidden_dims)  # v_beta(x, t; s)
        # the code's reference flow: a Polyak copy of v_beta (updated with the target critic)
        self.behaviour_target = (
            copy.deepcopy(self.behaviour).requires_grad_(False)
            if cfg.qam_reference == "ema"
            else None
        )
        self.critic = Critic(obs_dim, d, cfg.hidden_dims, cfg.num_critics)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        ts, sigmas = am_schedule(cfg.flow_steps, 1.0)  # sigma0 = 1: q_L = N(0, I)
        self.register_buffer("am_t", ts, persistent=False)
        self.register_buffer("am_sigma", sigmas, persistent=False)
        self._am_t, self._am_sigma = ts.tolist(), sigmas.tolist()
        self.make_optimizer()

    def networks(self):
        return {"behaviour": self.behaviour, "critic": self.critic, "flow": self.policy.decoder}

    @property
    def reference(self) -> VelocityField:
        """The flow the tilt is taken against: the EMA copy of ``v_beta`` (code) or ``v_beta``."""
        return self.behaviour_target if self.behaviour_target is not None else self.behaviour

    @torch.no_grad()
    def update_targets(self) -> None:
        """Polyak updates of the target critic and, with
        ``qam_reference = 'ema'``, the reference flow."""
        super().update_targets()
        if self.behaviour_target is not None:
            torch._foreach_lerp_(
                list(self.behaviour_target.parameters()),
                list(self.behaviour.parameters()),
                self.cfg.tau,
            )

    def behaviour_loss(self, batch) -> torch.Tensor:
        """Eq. 8 for ``v_beta`` from ``N(0, I)`` (masked past episode ends, as the decoder loss)."""
        a = batch["actions"]
        b = a.shape[0]
        x1 = a.reshape(b, -1).clamp(-1 + 1e-5, 1 - 1e-5)
        x0 = torch.randn_like(x1)
        t = torch.rand(b, 1, device=x1.device)
        err = (self.behaviour((1 - t) * x0 + t * x1, t, batch["observations"]) - (x1 - x0)).pow(2)
        return (err.view(a.shape) * batch["valid"].unsqueeze(-1)).mean()

    def critic_loss(self, batch) -> tuple[torch.Tensor, dict]:
        s_next = batch["next_observations"]
        with torch.no_grad():
            # the acting path's noise (QAM: x_0 ~ N(0, I); QAM-E: x_0 and the edit's eps)
            a_next, _ = self.policy.act_from_noise(
                s_next, self.policy.draw_noise(s_next.shape[0], device=s_next.device)
            )
        return chunked_td_loss(
            self.critic, self.target_critic, batch, a_next, self.cfg.rho, self.cfg.std_mode
        )

    @torch.no_grad()
    def forward_paths(self, s: torch.Tensor, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The memoryless SDE of the fine-tuned flow (eq. 16/49 with ``sigma0 = 1``), last step
        noise-free with the reference flow: ``xs`` (N, B, d) = ``x_0..x_{N-1}`` and ``x_N``."""
        n, dt = self.spec.flow_steps, 1.0 / self.spec.flow_steps
        v_theta = self.policy.decoder
        x, xs = x0, [x0]
        for i in range(n - 1):
            x = memoryless_sde_step(
                x,
                v_theta(x, self._am_t[i], s),
                self._am_t[i],
                self._am_sigma[i],
                dt,
                torch.randn_like(x),
            )
            xs.append(x)
        return torch.stack(xs), x + dt * self.reference(x, self._am_t[n - 1], s)

    def flow_loss(self, s: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Adjoint matching towards ``pi_beta exp(tau Q)``: terminal
        adjoint, lean adjoint, regression."""
        n, b, d = self.spec.flow_steps, s.shape[0], self.spec.latent_dim
        xs, x_final = self.forward_paths(s, torch.randn(b, d, device=s.device))
        critic = self.target_critic if self.cfg.qam_adjoint_critic == "target" else self.critic
        with torch.enable_grad():
            a = x_final.detach().requires_grad_(True)
            q = _frozen(critic)(s, a.clamp(-1.0, 1.0)).mean(0)
            (grad,) = torch.autograd.grad(q.sum(), a)
        g_final = -self.tau_q * clip_terminal_adjoint(grad, self.cfg.qam_adjoint_clip, 0.9)
        ref = self.reference
        gs = lean_adjoint(lambda x, t: ref(x, t, s), xs, g_final, self._am_t, 1.0 / n)
        x = xs.reshape(n * b, d)
        t = self.am_t.repeat_interleave(b).unsqueeze(-1)
        s_rep = s.repeat(n, 1)
        v_theta = self.policy.decoder(x, t, s_rep).view(n, b, d)
        with torch.no_grad():
            v_beta = ref(x, t, s_rep).view(n, b, d)
        loss = adjoint_matching_loss(v_theta, v_beta, gs, self.am_sigma)
        if self.cfg.qam_loss_scale == "sum":  # the code's sum over steps: LASER's 1/(2N) undone
            loss = loss * (2 * n)
        return loss, {
            "policy_q": q.detach().mean(),
            "adjoint_norm": g_final.norm(dim=-1).mean(),
            "adjoint_norm_max": g_final.norm(dim=-1).max(),
        }

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        s = batch["observations"]
        critic_loss, info = self.critic_loss(batch)
        flow_loss, finfo = self.flow_loss(s)
        losses = {"behaviour": self.behaviour_loss(batch), "critic": critic_loss, "flow": flow_loss}
        return losses, {**info, **finfo}
