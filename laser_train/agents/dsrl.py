"""DSRL: diffusion steering by RL in the latent (noise) space of a BC flow (Wagenmaker et al. 2025;
the paper's Sec. F.2; Table 3 for ``sigma_z``), offline, by default as the authors' code runs it for
Table 5.

Pieces, trained together every step on the same batch with one Adam step (global clip 10):

1. decoder ``v_dec(x, t; s)``: the BC flow, flow matching (eq. 8) from ``q_L = N(0, I)``;
2. action critic ``Q^A_k(s, a)``: LASER's ensemble and chunked pessimistic TD (``critic.py``), the
   next chunk from the acting path ``a' = clip(mu_dec(z'; s'))``, ``z' ~ pi_L(s')``;
3. latent policy ``pi_L(z | s)``: a squashed Gaussian ``z = sigma_z tanh(u)``,
   ``u ~ N(mu(s), sigma(s)^2)``, SAC's loss ``E[alpha log pi_L(z|s) - Qbar(s, z)]`` by
   reparameterisation, where ``Qbar(s, z) = Qbar^A(s, clip(mu_dec(z; s)))`` with the decoder (10
   Euler steps) and the critic frozen: the actor's gradient goes through the decoder into ``Q^A``
   (``dsrl_latent_critic = False``, the code's);
4. temperature ``alpha = exp(log_alpha)``: SAC's automatic tuning towards ``target_entropy``,
   ``-d/2`` in the code (``dsrl_entropy_per_dim = 0.5``; SAC's default ``-d`` is 1), its loss
   ``alpha (H - H*)`` as the code's (``sac_alpha_loss = 'alpha'``; SAC's ``log alpha (H - H*)``
   is ``'log_alpha'``).

The alternative ``dsrl_latent_critic = True`` is DSRL's noise aliasing (DSRL-NA): a latent critic
``Q^W_k(s, z)`` regressed on the frozen ``Qbar^A(s, clip(mu_dec(z; s)))`` at latents drawn
uniformly from the policy's box ``[-sigma_z, sigma_z]^d``, and the actor maximises ``Qbar^W(s, z)``
(no gradient through the decoder); the same ensemble size (Table 1) for both critics.

Acting (``PolicySpec.acting = 'squashed_gaussian'``): ``eps ~ N(0, I)`` (or ``0``),
``z = sigma_z tanh(mu(s) + sigma(s) eps)``, ``a = clip(mu_dec(z; s))``.
"""

from __future__ import annotations

import copy
import math

import torch
from torch import nn

from ..flows import euler_integrate
from ..networks import Critic
from .base import Agent
from .bc import decoder_flow_matching_loss
from .critic import chunked_td_loss
from .laser import _frozen
from .dsrl_config import DSRLConfig, get_config  # its settings and their defaults

__all__ = ["DSRLAgent", "DSRLConfig", "get_config"]


def squashed_gaussian_log_prob(
    u: torch.Tensor, mu: torch.Tensor, log_std: torch.Tensor, scale: float
) -> torch.Tensor:
    """``log pi(z | s)`` of ``z = scale * tanh(u)``, ``u ~ N(mu, exp(log_std)^2)``: the Gaussian log
    density minus ``log |dz/du| = sum log(scale (1 - tanh(u)^2))`` (computed stably)."""
    gauss = (-0.5 * ((u - mu) / log_std.exp()).pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(
        -1
    )
    log_det = (math.log(scale) + 2 * (math.log(2.0) - u - nn.functional.softplus(-2 * u))).sum(-1)
    return gauss - log_det


class Temperature(nn.Module):
    """SAC's entropy weight ``alpha = exp(log_alpha)`` as a trainable scalar (initial alpha 1)."""

    def __init__(self):
        super().__init__()
        self.log_alpha = nn.Parameter(torch.zeros(()))


def temperature_loss(
    log_alpha: torch.Tensor, logp: torch.Tensor, target_entropy: float, form: str = "alpha"
) -> torch.Tensor:
    """SAC's temperature loss with ``H = -E[log pi]`` frozen: ``alpha (H - H*)`` (``'alpha'``, the
    DSRL and QAM-E code's) or ``log alpha (H - H*)`` (``'log_alpha'``); the same fixed point, the
    ``'alpha'`` gradient in ``log alpha`` is ``alpha`` times the other."""
    gap = -logp.detach().mean() - target_entropy
    return (log_alpha.exp() if form == "alpha" else log_alpha) * gap


def target_entropy(value: float, per_dim: float, d: int) -> float:
    """An explicit entropy target, or ``-per_dim * d`` when ``value`` is 0."""
    return value if value != 0 else -float(per_dim) * d


class DSRLAgent(Agent):
    name = "dsrl"

    def __init__(self, cfg, obs_dim: int, action_dim: int, **kw):
        super().__init__(
            cfg,
            obs_dim,
            action_dim,
            latent_policy=False,
            acting="squashed_gaussian",
            latent_prior="gaussian",
            latent_scale=float(cfg.dsrl_sigma_z),
            **kw,
        )
        d = self.spec.latent_dim
        self.sigma_z = float(cfg.dsrl_sigma_z)
        if self.sigma_z <= 0:
            raise ValueError("dsrl_sigma_z must be > 0 (Table 3; resolve the config first)")
        self.target_entropy = target_entropy(cfg.dsrl_target_entropy, cfg.dsrl_entropy_per_dim, d)
        self.critic = Critic(obs_dim, d, cfg.hidden_dims, cfg.num_critics)  # Q^A(s, a)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # Q^W(s, z) only for noise aliasing; the code's DSRL has none
        self.latent_critic = (
            Critic(obs_dim, d, cfg.hidden_dims, cfg.num_critics) if cfg.dsrl_latent_critic else None
        )
        self.temperature = Temperature()
        self.make_optimizer()

    def networks(self):
        nets = {
            "decoder": self.policy.decoder,
            "critic": self.critic,
            "latent_actor": self.policy.latent_actor,
            "temperature": self.temperature,
        }
        if self.latent_critic is not None:
            nets["latent_critic"] = self.latent_critic
        return nets

    def sample_policy(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``z ~ pi_L(.|s)`` by reparameterisation, and ``log pi_L(z|s)``."""
        mu, log_std = self.policy.latent_actor(s)
        u = mu + log_std.exp() * torch.randn_like(mu)
        return self.sigma_z * torch.tanh(u), squashed_gaussian_log_prob(
            u, mu, log_std, self.sigma_z
        )

    def critic_loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict]:
        s_next = batch["next_observations"]
        with torch.no_grad():
            eps = torch.randn(s_next.shape[0], self.spec.latent_dim, device=s_next.device)
            a_next, _ = self.policy.act_from_noise(s_next, eps)
        return chunked_td_loss(
            self.critic, self.target_critic, batch, a_next, self.cfg.rho, self.cfg.std_mode
        )

    def latent_critic_loss(self, s: torch.Tensor) -> torch.Tensor:
        """Noise aliasing:
        ``mean_{k,b} (Q^W_k(s, z) - Qbar^A(s, clip(mu_dec(z; s))))^2``, ``z`` uniform in the box."""
        z = self.sigma_z * (2 * torch.rand(s.shape[0], self.spec.latent_dim, device=s.device) - 1)
        with torch.no_grad():
            target = self.critic(s, self.policy.decode(z, s).clamp(-1.0, 1.0)).mean(0)
        return (self.latent_critic(s, z) - target).pow(2).mean()

    def latent_q(self, s: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """The actor's ``Qbar(s, z)``, differentiable in ``z`` only:
        ``Qbar^A(s, clip(mu_dec(z; s)))`` through the frozen decoder (the code's), or the frozen
        latent critic ``Qbar^W(s, z)``."""
        if self.latent_critic is not None:
            return _frozen(self.latent_critic)(s, z).mean(0)
        dec = _frozen(self.policy.decoder)
        a = euler_integrate(lambda x, t: dec(x, t, s), z, self.spec.flow_steps).clamp(-1.0, 1.0)
        return _frozen(self.critic)(s, a).mean(0)

    def actor_losses(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """SAC: ``E[alpha log pi - Qbar(s, z)]`` (alpha, the decoder and the critics frozen) and the
        temperature loss (``temperature_loss``, log pi frozen)."""
        z, logp = self.sample_policy(s)
        alpha = self.temperature.log_alpha.exp()
        q = self.latent_q(s, z)
        actor = (alpha.detach() * logp - q).mean()
        temp = temperature_loss(
            self.temperature.log_alpha, logp, self.target_entropy, self.cfg.sac_alpha_loss
        )
        return (
            actor,
            temp,
            {
                "policy_q": q.detach().mean(),
                "entropy": -logp.detach().mean(),
                "alpha": alpha.detach(),
            },
        )

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict, dict]:
        s = batch["observations"]
        critic_loss, info = self.critic_loss(batch)
        actor_loss, temp_loss, ainfo = self.actor_losses(s)
        losses = {
            "decoder": decoder_flow_matching_loss(self.policy, s, batch["actions"], batch["valid"]),
            "critic": critic_loss,
            "latent_actor": actor_loss,
            "temperature": temp_loss,
        }
        if self.latent_critic is not None:
            losses["latent_critic"] = self.latent_critic_loss(s)
        return losses, {**info, **ainfo}
