"""Shared by the baselines' tests: a small agent of any kind on cube-single's task and a toy batch."""
from __future__ import annotations

import torch

from laser_train.agents import make_agent
from laser_train.config import make_config

OBS, ACT, H = 6, 2, 3


def small_agent(agent: str, **cfg):
    """``agent`` with 2x32 MLPs, 4 critics, fp32, Table 2/3 values for cube-single-play."""
    c = make_config("cpu", agent=agent, env="cube-single-play-singletask-task2-v0", horizon=H, rho=0.5,
                    hidden_dims=(32, 32), num_critics=4, precision="fp32", **cfg).resolved()
    return make_agent(c, OBS, ACT)


def toy_batch(b: int = 16, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"observations": torch.randn(b, OBS, generator=g), "next_observations": torch.randn(b, OBS, generator=g),
            "actions": torch.rand(b, H, ACT, generator=g) * 2 - 1, "valid": torch.ones(b, H),
            "rewards": -torch.rand(b, generator=g), "discounts": torch.full((b,), 0.99)}


def update_moves_every_network(agent, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """One ``agent.update(batch)``: every metric finite and every network of ``agent.networks()``
    changed (a loss that misses a network, or a detached term, fails here); returns the metrics."""
    before = {n: [p.detach().clone() for p in m.parameters()] for n, m in agent.networks().items()}
    metrics = agent.update(batch)
    assert all(torch.isfinite(v) for v in metrics.values())
    for n, mod in agent.networks().items():
        assert any(not torch.equal(a, c) for a, c in zip(before[n], mod.parameters())), n
    return metrics
