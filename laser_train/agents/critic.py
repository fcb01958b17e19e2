"""The critic every agent shares: a K-member ensemble trained by chunked TD with the pessimistic
target (eq. 2 / eq. 48, Table 2's ``rho``), a Polyak target network. Only the next chunk ``a'``
differs between agents (LASER: latent flow + decoder; FQL: the one-step policy; ...).
"""

from __future__ import annotations

import torch
from torch import nn


def ensemble_std(q: torch.Tensor, mode: str = "population") -> torch.Tensor:
    """Std over the ensemble axis 0 of ``q`` (K, B): ``population`` = sqrt(mean_k (Q_k - mean)^2);
    ``sum`` = eq. 48 as printed, sqrt(sum_k (Q_k - mean)^2) (no 1/K)."""
    dev2 = (q - q.mean(0)).pow(2)
    return (dev2.mean(0) if mode == "population" else dev2.sum(0)).sqrt()


def pessimistic_td_target(
    next_q: torch.Tensor,
    rewards: torch.Tensor,
    discounts: torch.Tensor,
    rho: float,
    std_mode: str = "population",
) -> torch.Tensor:
    """Eq. 2 / eq. 48 with chunking: ``y = R^(n) + discounts * (mean_k Q'_k - rho * std_k Q'_k)``.

    ``next_q`` is the target ensemble at ``(s', a')``, shape (K, B); ``rewards`` the discounted
    chunk return ``sum_{j<n} gamma^j r_{t+j}``; ``discounts = gamma^n * mask``
    (the whole bootstrap factor).
    """
    return rewards + discounts * (next_q.mean(0) - rho * ensemble_std(next_q, std_mode))


def chunked_td_loss(
    critic: nn.Module,
    target_critic: nn.Module,
    batch: dict[str, torch.Tensor],
    a_next: torch.Tensor,
    rho: float,
    std_mode: str = "population",
) -> tuple[torch.Tensor, dict]:
    """``mean_{k,b} (Q_k(s, a) - y)^2`` with ``y`` the pessimistic chunked target at ``(s', a')``;
    ``a_next`` is the flattened next chunk (no gradient). Mean over members and batch (the JAX
    agents' ``.mean()``) of the squared errors times the batch's ``weight`` (0 for a chunk that
    crosses an episode end with ``chunk_targets = 'whole-chunk'``, 1 otherwise: with
    ``to-success``, ``discounts`` already truncates such a chunk exactly)."""
    s, s_next = batch["observations"], batch["next_observations"]
    with torch.no_grad():
        next_q = target_critic(s_next, a_next.reshape(s.shape[0], -1))
        target = pessimistic_td_target(next_q, batch["rewards"], batch["discounts"], rho, std_mode)
    q = critic(s, batch["actions"].reshape(s.shape[0], -1))
    info = {
        "q_mean": q.detach().mean(),
        "q_std": ensemble_std(q.detach(), std_mode).mean(),
        "target_q_mean": target.mean(),
        "next_q_mean": next_q.mean(),
        "next_q_std": ensemble_std(next_q, std_mode).mean(),
    }
    sq = (q - target).pow(2)
    if "weight" in batch:
        sq = sq * batch["weight"]
    return sq.mean(), info
