"""Latent geometry and integration (docs/algorithm.md, "Spaces and distributions")."""

from __future__ import annotations

import math

import pytest
import torch
from scipy.stats import chi2, kstest

from laser_train.flows import (
    ball_radius,
    base_sigma0,
    euler_integrate,
    project_to_ball,
    sample_uniform_ball,
    tanh_radial_squash,
)


@pytest.mark.parametrize("d", [1, 2, 5, 25])
def test_uniform_ball_sampler_radial_cdf_and_isotropy(d):
    torch.manual_seed(0)
    radius = ball_radius(d)
    assert radius == pytest.approx(math.sqrt(d))
    z = sample_uniform_ball(20_000, d, radius)
    r = z.norm(dim=-1)
    assert r.max() <= radius * (1 + 1e-6)
    assert kstest(r.double().numpy(), lambda x: (x / radius) ** d).statistic < 0.015
    assert z.mean(0).abs().max() < 0.05 * radius


@pytest.mark.parametrize("d", [2, 5, 25])
def test_base_sigma0_puts_mass_p_inside_the_ball(d):
    radius = ball_radius(d)
    s0 = base_sigma0(d, radius, 0.999)
    assert s0 == pytest.approx(radius / math.sqrt(chi2.ppf(0.999, d)))
    assert chi2.cdf((radius / s0) ** 2, d) == pytest.approx(0.999)
    assert base_sigma0(d, radius, 0.9) > s0


def test_projection_and_tanh_squash():
    z = torch.tensor([[3.0, 4.0], [0.3, 0.4], [0.0, 0.0]])
    p, outside = project_to_ball(z, 2.0)
    assert torch.allclose(p, torch.tensor([[1.2, 1.6], [0.3, 0.4], [0.0, 0.0]]))
    assert outside.tolist() == [True, False, False]
    sq = tanh_radial_squash(z, 2.0)
    assert torch.allclose(sq.norm(dim=-1), 2.0 * torch.tanh(z.norm(dim=-1) / 2.0))
    assert torch.allclose(sq[0] / sq[0].norm(), z[0] / 5.0) and torch.all(sq.norm(dim=-1) < 2.0)


def test_euler_integrate_is_eq47_on_a_linear_field():
    x0 = torch.randn(4, 3)
    times = []

    def v(x, t):
        times.append(t)
        return 0.5 * x * (1 + t)

    x = euler_integrate(v, x0, 10)
    expected = x0.clone()
    for k in range(10):
        expected = expected * (1 + 0.1 * 0.5 * (1 + k / 10))
    assert torch.allclose(x, expected, atol=1e-6)
    assert times == pytest.approx([k / 10 for k in range(10)])
