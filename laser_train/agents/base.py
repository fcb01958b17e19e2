"""What every agent shares: the deployable ``ChunkPolicy``, one Adam optimiser, gradient clipping.

An agent is an ``nn.Module`` whose ``policy`` (a ``ChunkPolicy``) is the only part a deployment
needs; everything else (critics, target critics, base flow) is training state. ``update(batch)``
performs one gradient step on all components at once and returns scalar metrics.
"""
from __future__ import annotations

import contextlib
import dataclasses
from typing import Any

import torch
from torch import nn

from .. import kernels
from ..config import Config, default_precision
from ..flows import ball_radius, base_sigma0
from ..policy import ChunkPolicy, PolicySpec


class Agent(nn.Module):
    name = "agent"

    def __init__(self, cfg: Config, obs_dim: int, action_dim: int, *, latent_policy: bool,
                 latent_map: str = "project", control_dt: float = 0.05, acting: str = "flow",
                 latent_prior: str = "ball", num_samples: int = 0, latent_scale: float = 0.0,
                 edit_scale: float = 0.0):
        super().__init__()
        if cfg.max_grad_norm <= 0:   # an unresolved config (tests, notebooks): Table 1's value
            cfg = dataclasses.replace(cfg, max_grad_norm=1.0 if cfg.agent in ("qam", "qam-e") else 10.0)
        self.cfg = cfg
        h = cfg.horizon
        d = h * action_dim
        radius = cfg.ball_radius if cfg.ball_radius > 0 else ball_radius(d)
        self.spec = PolicySpec(agent=self.name, obs_dim=obs_dim, action_dim=action_dim, horizon=h,
                               latent_dim=d, ball_radius=radius, sigma0=base_sigma0(d, radius, cfg.sigma0_p),
                               flow_steps=cfg.flow_steps, hidden_dims=tuple(cfg.hidden_dims),
                               latent_policy=latent_policy, latent_map=latent_map, env=cfg.env,
                               control_dt=control_dt, acting=acting, latent_prior=latent_prior,
                               num_samples=num_samples, num_critics=cfg.num_critics if acting == "rejection" else 0,
                               latent_scale=latent_scale, edit_scale=edit_scale)
        self.policy = ChunkPolicy(self.spec)

    # -- execution ------------------------------------------------------------------------------
    def compute(self):
        """The context the losses are computed in: bf16 autocast for ``precision='bf16'`` (matmuls in
        bf16, fp32 master weights, fp32 outputs and reductions: ``networks``) and the fused kernels
        for ``fused``. The backward pass and the optimiser step run outside it, in fp32."""
        stack = contextlib.ExitStack()
        device = torch.device(self.cfg.device).type
        precision = self.cfg.precision if self.cfg.precision != "auto" else default_precision(self.cfg.device)
        if precision == "bf16":
            stack.enter_context(torch.autocast(device, dtype=torch.bfloat16))
        stack.enter_context(kernels.use(self.cfg.fused and device == "cpu" and getattr(self, "fused_ok", True)))
        return stack

    # -- optimisation -----------------------------------------------------------------------------
    def networks(self) -> dict[str, nn.Module]:
        """Trainable networks by name (one optimiser group each, for per-network clipping and logs)."""
        raise NotImplementedError

    def make_optimizer(self) -> None:
        groups = [{"params": list(m.parameters()), "name": n} for n, m in self.networks().items()]
        # fused: one multi-tensor kernel for the whole step (CPU and CUDA), same update as the loop
        self.optimizer = torch.optim.Adam(groups, lr=self.cfg.lr, fused=True)

    def optimize(self, losses: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One Adam step on the sum of ``losses`` with gradient-norm clipping (Table 1: 10).

        ``global`` clips one norm over all networks, as the JAX reference codebases do with one
        optimiser over all parameters; ``per_network`` clips each network's norm separately.
        """
        self.optimizer.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        metrics: dict[str, torch.Tensor] = {}
        if self.cfg.grad_clip == "global":
            params = [p for g in self.optimizer.param_groups for p in g["params"]]
            metrics["grad_norm"] = torch.nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm, foreach=True)
        else:
            for g in self.optimizer.param_groups:
                metrics[f"grad_norm/{g['name']}"] = torch.nn.utils.clip_grad_norm_(g["params"], self.cfg.max_grad_norm,
                                                                                   foreach=True)
        self.optimizer.step()
        metrics.update({f"loss/{k}": v.detach() for k, v in losses.items()})
        return metrics

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """Every network's loss on one batch (named as in ``networks()``) and extra metrics."""
        raise NotImplementedError

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """All losses on the same batch (in ``self.compute()``: precision, fused kernels), one Adam
        step (Table 1's clip), then the Polyak targets. Metrics are 0-d tensors."""
        with self.compute():
            losses, info = self.losses(batch)
        metrics = self.optimize(losses)
        self.update_targets()
        metrics.update({k: v.detach() for k, v in info.items()})
        return metrics

    @torch.no_grad()
    def update_targets(self) -> None:
        """Polyak ``phi' <- phi' + tau (phi - phi')`` of the target critic (agents that have one)."""
        target = getattr(self, "target_critic", None)
        if target is not None:
            torch._foreach_lerp_(list(target.parameters()), list(self.critic.parameters()), self.cfg.tau)

    # -- bookkeeping --------------------------------------------------------------------------------
    def policy_metadata(self) -> dict[str, Any]:
        return {"agent": self.name, "variant": getattr(self, "variant", ""), "config": self.cfg.to_json()}
