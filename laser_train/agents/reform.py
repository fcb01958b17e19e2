"""ReFORM: a reflected flow latent policy trained by plain gradient ascent on Q (the paper's
Sec. F.2, eq. 56; Appendix C.1, eq. 41-42).

Three networks, trained together every step on the same batch with one Adam step (global clip 10):

1. decoder ``v_dec(x, t; s)``: exactly LASER's (flow matching from ``q_L = U(B_l^d)``, eq. 8);
2. critic ``Q_k(s, a)``: LASER's ensemble and chunked pessimistic TD (``critic.py``), the next
   chunk from the acting path;
3. latent policy ``v_pol(w, t; s)``: eq. 56, ``-E_{w ~ q_B}[Qbar(s, clip(mu_dec(mu_pol(w; s); s)))]``,
   back-propagated through the latent flow integrated with ReFORM's reflected Euler step (eq. 41)
   and through the frozen decoder and critic. No entropy term, no base flow: the reflection keeps
   samples in the ball, and its "static flow" (eq. 42) is ReFORM's implicit regulariser.

Acting (``PolicySpec.latent_map = 'reflect'``): ``w ~ q_B``, reflected latent ODE, then the ball
projection every policy file applies (a no-op for a reflected sample that started inside; ``w`` from
``q_B`` lies outside the ball with probability ``1 - p = 0.001``, and eq. 41 does not pull such a
sample in, so the projection keeps the support constraint there too), decode, clip.

Where the paper and the ReFORM code may differ: the paper's eq. 56 draws ``w ~ q_B`` (LASER's
``N(0, sigma0^2 I)``), followed here; the critic is Table 1's 8-member mean ensemble with Table 2's
pessimistic backup, as for every baseline in the paper.
"""
from __future__ import annotations

import copy

import torch

from ..networks import Critic
from .base import Agent
from .bc import decoder_flow_matching_loss
from .critic import chunked_td_loss
from .laser import _frozen
from ..flows import euler_integrate


def reform_policy_loss(q: torch.Tensor) -> torch.Tensor:
    """Eq. 56: ``-E[Qbar(s, a)]`` (``q`` per sample, differentiable w.r.t. the latent policy)."""
    return -q.mean()


class ReformAgent(Agent):
    name = "reform"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        super().__init__(cfg, obs_dim, action_dim, latent_policy=True, latent_map="reflect", **kw)
        d = self.spec.latent_dim
        self.critic = Critic(obs_dim, d, cfg.hidden_dims, cfg.num_critics)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.make_optimizer()

    def networks(self):
        return {"decoder": self.policy.decoder, "critic": self.critic, "latent_policy": self.policy.latent_policy}

    def sample_base(self, n: int, device=None) -> torch.Tensor:
        """``w ~ q_B = N(0, sigma0^2 I_d)`` (eq. 56)."""
        return self.spec.sigma0 * torch.randn(n, self.spec.latent_dim, device=device)

    def critic_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        s_next = batch["next_observations"]
        with torch.no_grad():
            a_next, outside = self.policy.act_from_noise(s_next, self.sample_base(s_next.shape[0], s_next.device))
        loss, info = chunked_td_loss(self.critic, self.target_critic, batch, a_next, self.cfg.rho, self.cfg.std_mode)
        info["projected_fraction"] = outside.float().mean()
        return loss, info

    def latent_policy_loss(self, s: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Eq. 56 through the reflected latent flow (eq. 41), the frozen decoder (10 Euler steps) and
        the frozen critic ensemble's mean."""
        z = self.policy.latent_ode(self.sample_base(s.shape[0], s.device), s)      # reflected, differentiable
        zb, outside = self.policy.to_ball(z)
        dec, critic = _frozen(self.policy.decoder), _frozen(self.critic)
        a = euler_integrate(lambda x, t: dec(x, t, s), zb, self.spec.flow_steps).clamp(-1.0, 1.0)
        q = critic(s, a).mean(0)
        return reform_policy_loss(q), {"policy_q": q.detach().mean(),
                                       "projected_fraction_policy": outside.float().mean()}

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        s = batch["observations"]
        critic_loss, info = self.critic_loss(batch)
        policy_loss, policy_info = self.latent_policy_loss(s)
        losses = {"decoder": decoder_flow_matching_loss(self.policy, s, batch["actions"], batch["valid"]),
                  "critic": critic_loss, "latent_policy": policy_loss}
        return losses, {**info, **policy_info}
