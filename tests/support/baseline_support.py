"""Shared by the baselines' tests: a small agent of
any kind on cube-single's task and a toy batch."""

from __future__ import annotations

import torch

from laser_train.agents import make_agent
from laser_train.config import make_config

OBS, ACT, H = 6, 2, 3


def small_agent(agent: str, **cfg):
    """``agent`` with 2x32 MLPs, 4 critics, fp32, Table 2/3 values for cube-single-play (``cfg``
    overrides any of them)."""
    cfg = {
        "horizon": H,
        "rho": 0.5,
        "hidden_dims": (32, 32),
        "num_critics": 4,
        "precision": "fp32",
        **cfg,
    }
    c = make_config(
        "cpu", agent=agent, env="cube-single-play-singletask-task2-v0", **cfg
    ).resolved()
    return make_agent(c, OBS, ACT)


def toy_batch(b: int = 16, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "observations": torch.randn(b, OBS, generator=g),
        "next_observations": torch.randn(b, OBS, generator=g),
        "actions": torch.rand(b, H, ACT, generator=g) * 2 - 1,
        "valid": torch.ones(b, H),
        "rewards": -torch.rand(b, generator=g),
        "discounts": torch.full((b,), 0.99),
    }


def update_moves_every_network(agent, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """One ``agent.update(batch)``: every metric finite and every network of ``agent.networks()``
    changed (a loss that misses a network, or a detached term, fails here); returns the metrics."""
    before = {n: [p.detach().clone() for p in m.parameters()] for n, m in agent.networks().items()}
    metrics = agent.update(batch)
    assert all(torch.isfinite(v) for v in metrics.values())
    for n, mod in agent.networks().items():
        assert any(not torch.equal(a, c) for a, c in zip(before[n], mod.parameters())), n
    return metrics


def count_calls(module) -> list:
    """Record every call of ``module`` (also through ``torch.func.functional_call``, i.e. frozen
    copies): returns the list each call appends to."""
    calls: list = []
    forward = module.forward

    def counted(*args, **kw):
        calls.append(1)
        return forward(*args, **kw)

    module.forward = counted
    return calls


def radial_ks_pvalue(w, radius: float) -> float:
    """KS p-value of ``(|w| / radius)^d`` against U(0, 1): the radial law of the uniform d-ball."""
    from scipy.stats import kstest

    d = w.shape[-1]
    return float(kstest(((w.norm(dim=-1) / radius) ** d).numpy(), "uniform").pvalue)
