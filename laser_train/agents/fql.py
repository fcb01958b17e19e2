"""FQL: flow Q-learning (Park et al. 2025; the paper's Sec. F.2, eq. 51; Table 3 for ``alpha``).

Three networks, trained together every step on the same batch with one Adam step (global clip 10):

1. decoder ``v_dec(x, t; s)``: the BC flow, flow matching (eq. 8) from ``q_L = N(0, I)`` (not
   LASER's ball) to the dataset's action chunk, decoded by 10 Euler steps (eq. 47) and clipped;
2. critic ``Q_k(s, a)``: LASER's ensemble and chunked pessimistic TD (``critic.py``), the next
   chunk from the acting policy ``a' = clip(mu_w(s', z'))``, ``z' ~ N(0, I)``;
3. one-step policy ``mu_w(s, z)`` (eq. 51): ``-Qbar(s, clip(mu_w(s, z))) + alpha |mu_w(s, z) -
   mu_dec(z; s)|^2``, ``z ~ N(0, I)``, the flow's action ``mu_dec(z; s)`` as a fixed target.

Acting (``PolicySpec.acting = 'one_step'``): ``z ~ N(0, I)`` (or ``z = 0``),
``a = clip(mu_w(s, z))``; the decoder is not needed to act but stays in the policy file (it
is what ``mu_w`` distils).

Where the paper and the FQL code differ, and what is followed here:

* eq. 51 writes the distance as a norm; the FQL code uses the mean squared error over action
  dimensions and batch (``jnp.mean((a_pi - a_flow) ** 2)``), which is what ``alpha = 300`` (Table 3)
  is scaled for: the code's form is used;
* the FQL code's target of the distillation is the clipped flow action, its Q term the mean of
  the ensemble at the clipped one-step action, not normalised
  (``normalize_q_loss=False``): followed;
* the FQL code's critic is 2 members with a plain (min or mean) backup; the paper runs every
  baseline with Table 1's 8-member mean ensemble and Table 2's pessimistic backup: the paper's.
"""

from __future__ import annotations

import copy

import torch

from ..networks import Critic
from .base import Agent
from .bc import decoder_flow_matching_loss
from .critic import chunked_td_loss
from .laser import _frozen
from .fql_config import FQLConfig, get_config  # its settings and their defaults

__all__ = ["FQLAgent", "FQLConfig", "get_config"]


def distillation_loss(a_onestep: torch.Tensor, a_flow: torch.Tensor) -> torch.Tensor:
    """Eq. 51's second term, as the FQL code computes it: ``mean |mu_w(s, z) - mu_dec(z; s)|^2``
    over batch and action dimensions; ``a_flow`` is a fixed target (no gradient)."""
    return (a_onestep - a_flow.detach()).pow(2).mean()


def onestep_policy_loss(q: torch.Tensor, distill: torch.Tensor, alpha: float) -> torch.Tensor:
    """Eq. 51: ``-E[Qbar(s, clip(mu_w(s, z)))] + alpha * distillation``."""
    return -q.mean() + alpha * distill


class FQLAgent(Agent):
    name = "fql"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        super().__init__(
            cfg,
            obs_dim,
            action_dim,
            latent_policy=False,
            acting="one_step",
            latent_prior="gaussian",
            **kw,
        )
        d = self.spec.latent_dim
        self.alpha = float(cfg.fql_alpha)
        if self.alpha <= 0:
            raise ValueError("fql_alpha must be > 0 (Table 3; resolve the config first)")
        self.critic = Critic(obs_dim, d, cfg.hidden_dims, cfg.num_critics)  # Q_k(s, a) -> (K, B)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.make_optimizer()

    def networks(self):
        return {
            "decoder": self.policy.decoder,
            "onestep": self.policy.onestep,
            "critic": self.critic,
        }

    def sample_noise(self, n: int, device=None) -> torch.Tensor:
        """``z ~ q_L = N(0, I_d)``."""
        return torch.randn(n, self.spec.latent_dim, device=device)

    def critic_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        s_next = batch["next_observations"]
        with torch.no_grad():
            a_next, _ = self.policy.act_from_noise(
                s_next, self.sample_noise(s_next.shape[0], s_next.device)
            )
        return chunked_td_loss(
            self.critic, self.target_critic, batch, a_next, self.cfg.rho, self.cfg.std_mode
        )

    def actor_loss(self, s: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Eq. 51 on ``z ~ N(0, I)``; the critic enters frozen (its parameters get no gradient)."""
        z = self.sample_noise(s.shape[0], s.device)
        with torch.no_grad():
            a_flow = self.policy.decode(z, s).clamp(-1.0, 1.0)
        a_pi = self.policy.onestep(s, z)
        q = _frozen(self.critic)(s, a_pi.clamp(-1.0, 1.0)).mean(0)
        distill = distillation_loss(a_pi, a_flow)
        return onestep_policy_loss(q, distill, self.alpha), {
            "policy_q": q.detach().mean(),
            "distill": distill.detach(),
        }

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        """Decoder flow matching, chunked TD, eq. 51 (``Agent.update``
        takes one step on their sum)."""
        s = batch["observations"]
        critic_loss, info = self.critic_loss(batch)
        actor_loss, actor_info = self.actor_loss(s)
        losses = {
            "decoder": decoder_flow_matching_loss(self.policy, s, batch["actions"], batch["valid"]),
            "critic": critic_loss,
            "onestep": actor_loss,
        }
        return losses, {**info, **actor_info}
