"""IFQL: implicit flow Q-learning, the flow version of IDQL (Park et al. 2025; the paper's Sec. F.2,
eq. 53-55). No environment-specific hyperparameter (Table 3).

Three networks, trained together every step on the same batch with one Adam step (global clip 10):

1. decoder ``v_dec(x, t; s)``: the BC flow, flow matching (eq. 8) from ``q_L = N(0, I)``;
2. critic ``Q_k(s, a)`` (eq. 53): regression to ``R^(n) + gamma^n mask V(s')`` on dataset chunks
   only (no policy in the backup: IQL's in-sample learning), Table 1's 8-member ensemble;
3. value ``V(s)`` (eq. 54): expectile regression ``|kappa - 1(u < 0)| u^2``,
   ``u = Q'(s, a) - V(s)``, ``Q'`` from the Polyak target ensemble at the dataset chunk (below).

Acting (``PolicySpec.acting = 'rejection'``, eq. 55): ``N`` latents ``z_i ~ N(0, I)``, candidates
``a_i = clip(mu_dec(z_i; s))``, the action is ``argmax_i`` of the online ensemble's score at
``(s, a_i)``: its minimum ``min_k Q_k`` in the code (``ifql_select = 'min'``, the default; the
policy file's ``rejection_q``), its mean ``Qbar`` as eq. 55 reads (``'mean'``). The ensemble is
therefore part of the policy file. The support constraint holds by construction.

The value's target (eq. 54's ``Q'``): the code regresses ``V`` on the pessimistic
``mean_k Q'_k - rho std_k Q'_k`` of the target ensemble at the dataset chunk (``rho`` Table 2's,
``ifql_value_target = 'pessimistic'``, the default); ``'mean'`` is the plain ``mean_k Q'_k``.
The critic's backup is chunked like every agent of the paper (Table 2's ``h``):
``R^(n) + gamma^n mask V(s')``; ``V`` carries the pessimism there, the backup has no next action.
The code's ``kappa = 0.9`` and ``N = 32`` (the paper gives neither) are followed
(``iql_expectile``, ``ifql_samples``).
"""

from __future__ import annotations

import copy
import dataclasses

import torch

from ..networks import EnsembleMLP
from ..policy import ChunkPolicy
from .base import Agent
from .bc import decoder_flow_matching_loss
from .critic import ensemble_std
from .ifql_config import IFQLConfig, get_config  # its settings and their defaults

__all__ = ["IFQLAgent", "IFQLConfig", "get_config"]


def expectile_loss(u: torch.Tensor, kappa: float) -> torch.Tensor:
    """Eq. 54's ``L_2^kappa(u) = |kappa - 1(u < 0)| u^2``, averaged."""
    weight = torch.where(u < 0, 1.0 - kappa, kappa)
    return (weight * u.pow(2)).mean()


def iql_critic_target(
    v_next: torch.Tensor, rewards: torch.Tensor, discounts: torch.Tensor
) -> torch.Tensor:
    """Eq. 53's target with chunking: ``R^(n) + gamma^n mask V(s')``."""
    return rewards + discounts * v_next


def value_target(qs: torch.Tensor, rho: float, std_mode: str = "population") -> torch.Tensor:
    """The value's regression target from the target ensemble ``qs`` (K, B): ``mean_k Q'_k - rho
    std_k Q'_k`` (the code's, Table 2's ``rho``; ``rho = 0`` gives the plain mean)."""
    return qs.mean(0) - rho * ensemble_std(qs, std_mode) if rho else qs.mean(0)


class IFQLAgent(Agent):
    name = "ifql"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        super().__init__(
            cfg,
            obs_dim,
            action_dim,
            latent_policy=False,
            acting="rejection",
            latent_prior="gaussian",
            num_samples=cfg.ifql_samples,
            **kw,
        )
        self.spec = dataclasses.replace(self.spec, rejection_q=cfg.ifql_select)
        self.policy = ChunkPolicy(self.spec)  # rebuilt: the spec the policy file carries
        self.critic = self.policy.critic  # acts too (eq. 55)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.value = EnsembleMLP(
            1, obs_dim, 1, cfg.hidden_dims, layer_norm=True
        )  # V(s), critic-style net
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
            target = iql_critic_target(
                self.v(batch["next_observations"]), batch["rewards"], batch["discounts"]
            )
        q = self.critic(s, batch["actions"].reshape(s.shape[0], -1))
        sq = (q - target).pow(2)
        if "weight" in batch:  # 0 for a chunk across an episode end (chunk_targets='whole-chunk')
            sq = sq * batch["weight"]
        return sq.mean(), {"q_mean": q.detach().mean(), "target_q_mean": target.mean()}

    def value_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        """Eq. 54 against ``value_target`` of the target ensemble at the dataset chunk."""
        s = batch["observations"]
        with torch.no_grad():
            qs = self.target_critic(s, batch["actions"].reshape(s.shape[0], -1))
            q = value_target(
                qs,
                self.cfg.rho if self.cfg.ifql_value_target == "pessimistic" else 0.0,
                self.cfg.std_mode,
            )
        v = self.v(s)
        return expectile_loss(q - v, self.kappa), {"v_mean": v.detach().mean()}

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        s = batch["observations"]
        critic_loss, info = self.critic_loss(batch)
        value_loss, vinfo = self.value_loss(batch)
        losses = {
            "decoder": decoder_flow_matching_loss(self.policy, s, batch["actions"], batch["valid"]),
            "critic": critic_loss,
            "value": value_loss,
        }
        return losses, {**info, **vinfo}
