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
from ..config import Config, choice_defaults, default_precision
from ..flows import ball_radius, base_sigma0
from ..policy import ChunkPolicy, PolicySpec


class Agent(nn.Module):
    name = "agent"

    def __init__(
        self,
        cfg: Config,
        obs_dim: int,
        action_dim: int,
        *,
        latent_policy: bool,
        latent_map: str = "project",
        control_dt: float = 0.05,
        acting: str = "flow",
        latent_prior: str = "ball",
        num_samples: int = 0,
        latent_scale: float = 0.0,
        edit_scale: float = 0.0,
    ):
        super().__init__()
        if cfg.max_grad_norm <= 0:  # an unresolved config (tests, notebooks): Table 1's value
            cfg = dataclasses.replace(
                cfg, max_grad_norm=1.0 if cfg.agent in ("qam", "qam-e") else 10.0
            )
        unset = {
            k: v for k, v in choice_defaults(cfg.agent, cfg.variant).items() if not getattr(cfg, k)
        }
        if unset:  # likewise: the variant's choices
            cfg = dataclasses.replace(cfg, **unset)
        self.cfg = cfg
        h = cfg.horizon
        d = h * action_dim
        radius = cfg.ball_radius if cfg.ball_radius > 0 else ball_radius(d)
        self.spec = PolicySpec(
            agent=self.name,
            obs_dim=obs_dim,
            action_dim=action_dim,
            horizon=h,
            latent_dim=d,
            ball_radius=radius,
            sigma0=base_sigma0(d, radius, cfg.sigma0_p),
            flow_steps=cfg.flow_steps,
            hidden_dims=tuple(cfg.hidden_dims),
            latent_policy=latent_policy,
            latent_map=latent_map,
            env=cfg.env,
            control_dt=control_dt,
            acting=acting,
            latent_prior=latent_prior,
            num_samples=num_samples,
            num_critics=cfg.num_critics if acting == "rejection" else 0,
            latent_scale=latent_scale,
            edit_scale=edit_scale,
        )
        self.policy = ChunkPolicy(self.spec)

    # -- execution ------------------------------------------------------------------------------
    def compute(self):
        """The context the losses are computed in: bf16 autocast for ``precision='bf16'`` (matmuls
        in bf16, fp32 master weights, fp32 outputs and reductions: ``networks``) and the fused
        kernels for ``fused``. The backward pass and the optimiser step run outside it, in fp32."""
        stack = contextlib.ExitStack()
        device = torch.device(self.cfg.device).type
        precision = (
            self.cfg.precision
            if self.cfg.precision != "auto"
            else default_precision(self.cfg.device)
        )
        if precision == "bf16":
            stack.enter_context(torch.autocast(device, dtype=torch.bfloat16))
        stack.enter_context(
            kernels.use(self.cfg.fused and device == "cpu" and getattr(self, "fused_ok", True))
        )
        return stack

    # -- optimisation -----------------------------------------------------------------------------
    def networks(self) -> dict[str, nn.Module]:
        """Trainable networks by name (one optimiser group each, for
        per-network clipping and logs)."""
        raise NotImplementedError

    def make_optimizer(self) -> None:
        groups = [{"params": list(m.parameters()), "name": n} for n, m in self.networks().items()]
        # fused: one multi-tensor kernel for the whole step (CPU and CUDA), same update as the loop
        self.optimizer = torch.optim.Adam(groups, lr=self.cfg.lr, fused=True)

    # the networks ``grad_clip = 'policy-vs-rest'`` clips apart from the others (the authors' code
    # clips LASER's latent policy alone and the critic, decoder and base flow together)
    separately_clipped: tuple[str, ...] = ("latent_policy",)

    def clip_groups(self) -> dict[str, list[torch.nn.Parameter]]:
        """The parameter groups whose gradient norm is clipped (and, with
        ``nonfinite_grads='zero'``, zeroed) as one: ``global`` one group, ``per_network`` one per
        network, ``policy-vs-rest`` the ``separately_clipped`` networks
        alone and all the others together."""
        nets = {g["name"]: g["params"] for g in self.optimizer.param_groups}
        mode = self.cfg.grad_clip or "global"
        if mode == "global":
            return {"all": [p for ps in nets.values() for p in ps]}
        if mode == "per_network":
            return nets
        alone = {n: ps for n, ps in nets.items() if n in self.separately_clipped}
        rest = [p for n, ps in nets.items() if n not in self.separately_clipped for p in ps]
        return {**alone, **({"rest": rest} if rest else {})}

    def optimize(self, losses: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """One Adam step on the sum of ``losses`` with gradient-norm clipping (Table 1: 10) per
        ``clip_groups()``. Metrics per group: ``grad_norm/<g>`` (before clipping), ``clipped/<g>``
        (1 when the clip acted) and, with ``nonfinite_grads='zero'``, ``nonfinite/<g>`` (1 when the
        group's gradient had a NaN/inf and was zeroed for this step; the step goes on)."""
        self.optimizer.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        metrics: dict[str, torch.Tensor] = {}
        zero_bad = self.cfg.nonfinite_grads == "zero"
        for name, params in self.clip_groups().items():
            grads = [p.grad for p in params if p.grad is not None]
            if not grads:
                continue
            suffix = "" if name == "all" else f"/{name}"
            norm = torch.nn.utils.clip_grad_norm_(params, self.cfg.max_grad_norm, foreach=True)
            if zero_bad:
                # the norm is non-finite exactly when some entry is: zero the whole group (no sync)
                bad = ~torch.isfinite(norm)
                torch._foreach_mul_(grads, (~bad).to(grads[0].dtype))
                for g in grads:
                    g.nan_to_num_(0.0, 0.0, 0.0)
                metrics[f"nonfinite{suffix}"] = bad.float()
                norm = torch.where(bad, torch.zeros_like(norm), norm)
            metrics[f"grad_norm{suffix}"] = norm
            metrics[f"clipped{suffix}"] = (norm > self.cfg.max_grad_norm).float()
        self.optimizer.step()
        metrics.update({f"loss/{k}": v.detach() for k, v in losses.items()})
        return metrics

    def losses(
        self, batch: dict[str, torch.Tensor]
    ) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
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
        """Polyak ``phi' <- phi' + tau (phi - phi')`` of the target
        critic (agents that have one)."""
        target = getattr(self, "target_critic", None)
        if target is not None:
            torch._foreach_lerp_(
                list(target.parameters()), list(self.critic.parameters()), self.cfg.tau
            )

    # -- bookkeeping -------------------------------------------------------------------------------
    def policy_metadata(self) -> dict[str, Any]:
        return {
            "agent": self.name,
            "variant": self.cfg.variant if self.name == "laser" else "",
            "extraction": getattr(self, "extraction", ""),
            "config": self.cfg.to_json(),
        }
