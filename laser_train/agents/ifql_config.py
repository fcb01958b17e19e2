"""IFQL's settings (``agents/ifql.py``; eqs. 54-55). ``get_config()`` gives the defaults.
Torch-free, assembled into ``laser_train.config.Config``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass
class IFQLConfig:
    iql_expectile: float = 0.9  # expectile kappa of the value loss (eq. 54; the FQL code's 0.9)
    ifql_samples: int = 32  # decoder samples per state for rejection sampling (eq. 55)
    # as the authors' code runs it for Table 5 (default) or as the paper's text reads
    ifql_value_target: str = "pessimistic"  # V's target 'pessimistic' mean - rho std | 'mean'
    ifql_select: str = "min"  # rejection sampling's argmax of the ensemble 'min' | 'mean'


RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "iql_expectile": (0.0, 1.0, True, True),
    "ifql_samples": (1, 4096, False, False),
}
CHOICES: dict[str, tuple[str, ...]] = {
    "ifql_value_target": ("pessimistic", "mean"),
    "ifql_select": ("min", "mean"),
}
LEGACY: dict[str, Any] = {"ifql_value_target": "mean", "ifql_select": "mean"}


def resolve(c: Any) -> None:
    """Nothing to look up by task."""


def get_config() -> dict[str, Any]:
    return dataclasses.asdict(IFQLConfig())
