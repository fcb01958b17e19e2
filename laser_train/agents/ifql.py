"""IFQL: implicit flow Q-learning, the flow version of IDQL (Park et al. 2025; the paper's Sec. F.2,
eq. 53-55). No environment-specific hyperparameter (Table 3).

Three networks, trained together every step on the same batch with one Adam step (global clip 10):

1. decoder ``v_dec(x, t; s)``: the BC flow, flow matching (eq. 8) from ``q_L = N(0, I)``;
2. critic ``Q_k(s, a)`` (eq. 53): regression to ``R^(n) + gamma^n mask V(s')`` on dataset chunks
   only (no policy in the backup: IQL's in-sample learning), Table 1's 8-member ensemble;
3. value ``V(s)`` (eq. 54): expectile regression ``|kappa - 1(u < 0)| u^2``, ``u = Qbar'(s, a) - V(s)``,
   ``Qbar'`` the mean of the Polyak target ensemble at the dataset chunk.

Acting (``PolicySpec.acting = 'rejection'``, eq. 55): ``N`` latents ``z_i ~ N(0, I)``, candidates
``a_i = clip(mu_dec(z_i; s))``, the action is ``argmax_i Qbar(s, a_i)`` with the online ensemble, which
is therefore part of the policy file. The support constraint holds by construction.

Where the paper and the FQL code's IFQL differ, and what is followed here: the FQL code uses
``kappa = 0.9`` and ``N = 32`` (the paper gives neither): followed (``iql_expectile``,
``ifql_samples``); its critic backup is the one-step ``r + gamma mask V(s')``, here chunked like every
agent of the paper (Table 2's ``h``), with ``V`` in place of the pessimistic ensemble target (IQL's
backup has no next action, so Table 2's ``rho`` has nothing to act on).
"""
from __future__ import annotations

import copy

import torch

from ..networks import EnsembleMLP
from .base import Agent
from .bc import decoder_flow_matching_loss


def expectile_loss(u: torch.Tensor, kappa: float) -> torch.Tensor:
    """Eq. 54's ``L_2^kappa(u) = |kappa - 1(u < 0)| u^2``, averaged."""
    weight = torch.where(u < 0, 1.0 - kappa, kappa)
    return (weight * u.pow(2)).mean()


def iql_critic_target(v_next: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor) -> torch.Tensor:
    """Eq. 53's target with chunking: ``R^(n) + gamma^n mask V(s')``."""
    return rewards + discounts * v_next


class IFQLAgent(Agent):
    name = "ifql"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        super().__init__(cfg, obs_dim, action_dim, latent_policy=False, acting="rejection",
                         latent_prior="gaussian", num_samples=cfg.ifql_samples, **kw)
        self.critic = self.policy.critic                                   # acts too (eq. 55)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.value = EnsembleMLP(1, obs_dim, 1, cfg.hidden_dims, layer_norm=True)   # V(s), critic-style net
        self.kappa = float(cfg.iql_expectile)
        self.make_optimizer()

    def networks(self):
        return {"decoder": self.policy.decoder, "critic": self.critic, "value": self.value}

    def v(self, s: torch.Tensor) -> torch.Tensor:
        return self.value(s)[0, :, 0]

    def critic_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        """Eq. 53 (chunked): ``mean_{k,b} (Q_k(s, a) - R^(n) - gamma^n mask V(s'))^2``."""
        s = batch["observations"]
        with torch.no_grad():
            target = iql_critic_target(self.v(batch["next_observations"]), batch["rewards"], batch["discounts"])
        q = self.critic(s, batch["actions"].reshape(s.shape[0], -1))
        return (q - target).pow(2).mean(), {"q_mean": q.detach().mean(), "target_q_mean": target.mean()}

    def value_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        """Eq. 54 against the target ensemble's mean (Table 1: aggregation 'mean') at the dataset chunk."""
        s = batch["observations"]
        with torch.no_grad():
            q = self.target_critic(s, batch["actions"].reshape(s.shape[0], -1)).mean(0)
        v = self.v(s)
        return expectile_loss(q - v, self.kappa), {"v_mean": v.detach().mean()}

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        s = batch["observations"]
        critic_loss, info = self.critic_loss(batch)
        value_loss, vinfo = self.value_loss(batch)
        losses = {"decoder": decoder_flow_matching_loss(self.policy, s, batch["actions"], batch["valid"]),
                  "critic": critic_loss, "value": value_loss}
        return losses, {**info, **vinfo}
