"""Neural networks shared by every agent (Table 1 of the paper).

* ``MLP``: the actors' and flows' network, ``[512]*4``, GELU (tanh approximation), no LayerNorm.
* ``EnsembleMLP``: the K-member critic evaluated as one batched computation (weights stacked
  on a leading member axis, ``torch.baddbmm``), with LayerNorm after each activation.
* ``VelocityField``: a flow's velocity ``v(x, t; s)`` with inputs concatenated ``[s, x, t]`` and
  raw ``t`` (docs/algorithm.md, "The four networks").

All weights are Xavier-uniform, all biases zero. This module holds no training code: the
deployable policy (``laser_train.policy``) builds its networks from here too.

Two execution paths, the same maths:

* eager (default, and always when acting): ATen ``Linear`` -> ``gelu(approximate='tanh')``;
* fused (``laser_train.kernels.use(True)``, the trainer's default): matmul without bias, then one
  fused bias + GELU kernel forward and backward.

Under bf16 autocast (``precision='bf16'``) the matmuls run in bf16 on the CPU's AMX units
(fp32 accumulation) with fp32 master weights and fp32 biases inside the fused kernel. Outputs are
returned as fp32, so every ODE state, loss and reduction stays fp32: a velocity is rounded to bf16
once (relative 2^-9, far below the flow-matching noise), the critic's Q (~ -100, where bf16's
step is 0.5) is computed by an fp32 output layer from the bf16 features.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch
from torch import nn
import torch.nn.functional as F

from . import kernels


def _gelu(x: torch.Tensor) -> torch.Tensor:
    return F.gelu(x, approximate="tanh")


def _autocast_on(x: torch.Tensor) -> bool:
    return torch.is_autocast_enabled(x.device.type)


def _widen(y: torch.Tensor) -> torch.Tensor:
    """bf16/fp16 outputs (autocast) back to fp32; fp32 and fp64 unchanged."""
    return y.float() if y.dtype in (torch.bfloat16, torch.float16) else y


class MLP(nn.Module):
    """``in_dim -> hidden... -> out_dim`` with GELU(tanh) between layers."""

    def __init__(
        self, in_dim: int, out_dim: int, hidden_dims: Sequence[int], layer_norm: bool = False
    ):
        super().__init__()
        dims = [in_dim, *hidden_dims]
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.norms = (
            nn.ModuleList(nn.LayerNorm(b, eps=1e-6) for b in dims[1:]) if layer_norm else None
        )
        self.out = nn.Linear(dims[-1], out_dim)
        for layer in [*self.hidden, self.out]:
            nn.init.xavier_uniform_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if kernels.active():
            for i, layer in enumerate(self.hidden):
                x = kernels.bias_gelu(F.linear(x, layer.weight), layer.bias)
                if self.norms is not None:
                    x = self.norms[i](x)
            return _widen(self.out(x))
        for i, layer in enumerate(self.hidden):
            x = _gelu(layer(x))
            if self.norms is not None:
                x = self.norms[i](x)
        return _widen(self.out(x))


class EnsembleMLP(nn.Module):
    """K independent MLPs evaluated at once: input ``(B, in)`` or ``(K, B, in)`` -> ``(K, B, out)``.

    Each member has its own Xavier-uniform weights, zero biases and (optionally) its own
    LayerNorm affine parameters; one ``baddbmm`` per layer replaces a Python loop over members.
    """

    def __init__(
        self,
        num_members: int,
        in_dim: int,
        out_dim: int,
        hidden_dims: Sequence[int],
        layer_norm: bool = True,
    ):
        super().__init__()
        self.num_members = num_members
        dims = [in_dim, *hidden_dims, out_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):
            w = torch.empty(num_members, a, b)
            bound = math.sqrt(6.0 / (a + b))  # Xavier-uniform per member
            nn.init.uniform_(w, -bound, bound)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(num_members, 1, b)))
        self.layer_norm = layer_norm
        if layer_norm:
            self.ln_weights = nn.ParameterList(
                nn.Parameter(torch.ones(num_members, 1, b)) for b in hidden_dims
            )
            self.ln_biases = nn.ParameterList(
                nn.Parameter(torch.zeros(num_members, 1, b)) for b in hidden_dims
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.num_members, -1, -1)
        n_layers = len(self.weights)
        fused = kernels.active()
        for i in range(n_layers - 1):
            if fused and self.layer_norm:
                x = kernels.bias_gelu_ln(
                    torch.bmm(x, self.weights[i]),
                    self.biases[i].squeeze(1),
                    self.ln_weights[i].squeeze(1),
                    self.ln_biases[i].squeeze(1),
                    1e-6,
                )
                continue
            if fused:
                x = kernels.bias_gelu(torch.bmm(x, self.weights[i]), self.biases[i].squeeze(1))
            else:
                x = _gelu(torch.baddbmm(self.biases[i], x, self.weights[i]))
            if self.layer_norm:
                x = F.layer_norm(x, x.shape[-1:], eps=1e-6) * self.ln_weights[i] + self.ln_biases[i]
        if _autocast_on(x):  # the Q values in fp32 (see the module docstring)
            with torch.autocast(x.device.type, enabled=False):
                return torch.baddbmm(self.biases[-1], x.float(), self.weights[-1])
        return torch.baddbmm(self.biases[-1], x, self.weights[-1])


class VelocityField(nn.Module):
    """A flow's velocity field ``v(x, t; s)``: MLP on ``[s, x, t]`` (``s``
    omitted when ``cond_dim == 0``)."""

    def __init__(self, x_dim: int, cond_dim: int, hidden_dims: Sequence[int]):
        super().__init__()
        self.x_dim = x_dim
        self.cond_dim = cond_dim
        self.net = MLP(cond_dim + x_dim + 1, x_dim, hidden_dims, layer_norm=False)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor | float, s: torch.Tensor | None = None
    ) -> torch.Tensor:
        if not torch.is_tensor(t) or t.dim() == 0:
            t = torch.full((x.shape[0], 1), float(t), dtype=x.dtype, device=x.device)
        elif t.dim() == 1:
            t = t.unsqueeze(-1)
        parts = [x, t] if self.cond_dim == 0 else [s, x, t]
        return self.net(torch.cat(parts, dim=-1))


class Critic(nn.Module):
    """``Q_k(s, a)`` for ``k = 1..K``; ``a`` is the flattened action chunk. Returns ``(K, B)``."""

    def __init__(
        self, obs_dim: int, action_dim: int, hidden_dims: Sequence[int], num_members: int = 8
    ):
        super().__init__()
        self.ensemble = EnsembleMLP(
            num_members, obs_dim + action_dim, 1, hidden_dims, layer_norm=True
        )

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.ensemble(torch.cat([s, a], dim=-1)).squeeze(-1)


class OneStepPolicy(nn.Module):
    """FQL's one-step policy ``mu_w(s, z)``: MLP on ``[s, z]`` -> a
    flattened action chunk (eq. 51)."""

    def __init__(self, x_dim: int, cond_dim: int, hidden_dims: Sequence[int]):
        super().__init__()
        self.net = MLP(cond_dim + x_dim, x_dim, hidden_dims, layer_norm=False)

    def forward(self, s: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([s, z], dim=-1))


class GaussianActor(nn.Module):
    """A diagonal Gaussian ``N(mu(s), sigma(s)^2)`` over ``d`` dimensions (DSRL's latent policy
    before its tanh squashing): MLP on ``s`` -> ``(mu, log sigma)``, ``log sigma``
    clipped to [-5, 2] (SAC)."""

    def __init__(self, x_dim: int, cond_dim: int, hidden_dims: Sequence[int]):
        super().__init__()
        self.x_dim = x_dim
        self.net = MLP(cond_dim, 2 * x_dim, hidden_dims, layer_norm=False)

    def forward(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(s).split(self.x_dim, dim=-1)
        return mu, log_std.clamp(-5.0, 2.0)
