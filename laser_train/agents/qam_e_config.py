"""QAM-E's settings (``agents/qam_e.py``; Table 3's QAM-E column: its own tau and sigma_a); it
also reads QAM's (``qam_config.py``) and the SAC temperature loss (``dsrl_config.py``).
``get_config()`` gives the defaults. Torch-free, assembled into ``laser_train.config.Config``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..tables import by_task

# Table 3, QAM-E's column: (tau, sigma_a) by dataset prefix
TABLE3_TAU_SIGMA_A: dict[str, tuple[float, float]] = {
    "antmaze-large-navigate": (1.0, 0.1),
    "antmaze-large-explore": (1.0, 0.1),
    "cube-single-play": (1.0, 0.01),
    "cube-single-noisy": (3.0, 0.5),
    "cube-double-play": (1.0, 0.01),
    "cube-double-noisy": (1.0, 0.01),
    "scene-play": (1.0, 0.01),
    "scene-noisy": (1.0, 0.01),
}


@dataclass
class QAMEConfig:
    qame_sigma_a: float = 0.0  # bound of the edit policy's change to each action; 0 -> Table 3
    qame_target_entropy: float = 0.0  # edit policy's entropy target; 0 -> -qame_entropy_per_dim*d
    qame_entropy_per_dim: float = 0.5  # the target 0 -> -this * d (code 0.5; SAC's default 1)


RANGES: dict[str, tuple[float, float, bool, bool]] = {"qame_sigma_a": (0.0, 1e6, False, False)}
CHOICES: dict[str, tuple[str, ...]] = {}
LEGACY: dict[str, Any] = {"qame_entropy_per_dim": 1.0}


def resolve(c: Any) -> None:
    if c.agent != "qam-e":
        return
    if c.qam_tau <= 0:
        c.qam_tau = by_task(TABLE3_TAU_SIGMA_A, c.env, "qam_tau")[0]
    if c.qame_sigma_a <= 0:
        c.qame_sigma_a = by_task(TABLE3_TAU_SIGMA_A, c.env, "qame_sigma_a")[1]


def get_config() -> dict[str, Any]:
    return dataclasses.asdict(QAMEConfig())
