"""ReFORM's settings (``agents/reform.py``; eq. 56). ``get_config()`` gives the defaults.
Torch-free, assembled into ``laser_train.config.Config``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


@dataclass
class ReformConfig:
    # as the authors' code runs it for Table 5 (defaults) or as the paper's text reads
    reform_base: str = "ball"  # latent-flow base: 'ball' U(B_l^d) (code) | 'gaussian' q_B (eq. 56)
    reform_decoder: str = "one_step"  # Q loss and acting: 'one_step' distilled decoder | 'flow'
    reform_q_coef: float = 0.1  # weight of -Q in the latent policy's loss (code 0.1; eq. 56: 1)
    reform_nonfinite: str = "zero"  # non-finite gradients 'zero' (step goes on, code) | 'keep'


RANGES: dict[str, tuple[float, float, bool, bool]] = {"reform_q_coef": (0.0, 1e9, True, False)}
CHOICES: dict[str, tuple[str, ...]] = {
    "reform_base": ("ball", "gaussian"),
    "reform_decoder": ("one_step", "flow"),
    "reform_nonfinite": ("zero", "keep"),
}
LEGACY: dict[str, Any] = {
    "reform_base": "gaussian",
    "reform_decoder": "flow",
    "reform_q_coef": 1.0,
    "reform_nonfinite": "keep",
}


def resolve(c: Any) -> None:
    """Nothing to look up by task."""


def get_config() -> dict[str, Any]:
    return dataclasses.asdict(ReformConfig())
