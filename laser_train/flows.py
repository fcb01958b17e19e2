"""Latent-space geometry and flow integration (docs/algorithm.md, "Spaces and distributions").

* ``q_L``: uniform on the ``d``-ball of radius ``l = sqrt(d)``.
* ``q_B = N(0, sigma0^2 I)`` with ``sigma0 = l / sqrt(chi2_d.ppf(p))``, ``p = 0.999``
  (Sec. F.3/F.5): the ball holds a fraction ``p`` of the base's mass.
* Euler integration of a velocity field, eq. (47): ``z_{k+1} = z_k + dt * v(z_k, k dt; s)``.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from scipy.stats import chi2


def ball_radius(d: int) -> float:
    """Default latent ball radius ``l = sqrt(d)``."""
    return math.sqrt(d)


def base_sigma0(d: int, radius: float, p: float = 0.999) -> float:
    """``sigma0`` such that ``P(|w| <= l) = p`` for ``w ~ N(0, sigma0^2 I_d)``."""
    return float(radius / math.sqrt(chi2.ppf(p, d)))


def sample_uniform_ball(
    n: int, d: int, radius: float, *, generator: torch.Generator | None = None, device=None
) -> torch.Tensor:
    """``z ~ U(B_l^d)``: direction ``v/|v|`` with ``v ~ N(0, I)``, radius ``l * u^(1/d)``."""
    v = torch.randn(n, d, generator=generator, device=device)
    u = torch.rand(n, 1, generator=generator, device=device)
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12) * (radius * u.pow(1.0 / d))


def project_to_ball(z: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Radial projection onto the closed ball; returns ``(proj(z), was_outside)``."""
    norm = z.norm(dim=-1, keepdim=True)
    outside = norm > radius
    scale = torch.where(outside, radius / norm.clamp_min(1e-12), torch.ones_like(norm))
    return z * scale, outside.squeeze(-1)


def tanh_radial_squash(z: torch.Tensor, radius: float) -> torch.Tensor:
    """``z -> l * tanh(|z|/l) * z/|z|``: maps R^d into the open ball (the
    ``no-entropy`` ablation, Fig. 1c)."""
    norm = z.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return z * (radius * torch.tanh(norm / radius) / norm)


def euler_integrate(
    velocity: Callable[[torch.Tensor, float], torch.Tensor], x0: torch.Tensor, steps: int
) -> torch.Tensor:
    """Eq. (47): ``steps`` Euler steps of ``dx/dt = velocity(x, t)`` from ``t = 0`` to ``1``."""
    x = x0
    dt = 1.0 / steps
    for k in range(steps):
        x = x + dt * velocity(x, k * dt)
    return x


def reflected_euler_integrate(
    velocity: Callable[[torch.Tensor, float], torch.Tensor],
    x0: torch.Tensor,
    steps: int,
    radius: float,
) -> torch.Tensor:
    """ReFORM's modified Euler step, eq. (41): ``x_hat = x_k + dt v(x_k, k dt)``; where ``x_hat``
    leaves the ball, the step's component along the outward normal ``n = x_hat/|x_hat|`` is
    removed: ``x_{k+1} = x_hat - <dt v, n> n`` (else ``x_{k+1} = x_hat``). Differentiable
    (ReFORM trains through it); a velocity along ``n`` leaves ``x`` where it was (eq. 42, the
    "static flow")."""
    x = x0
    dt = 1.0 / steps
    for k in range(steps):
        step = dt * velocity(x, k * dt)
        x_hat = x + step
        norm = x_hat.norm(dim=-1, keepdim=True)
        n = x_hat / norm.clamp_min(1e-12)
        reflected = x_hat - (step * n).sum(-1, keepdim=True) * n
        x = torch.where(norm > radius, reflected, x_hat)
    return x
