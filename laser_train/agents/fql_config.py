"""FQL's settings (``agents/fql.py``; eq. 51, Table 3's alpha column). ``get_config()`` gives
the defaults. Torch-free, assembled into ``laser_train.config.Config``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..tables import by_task

# Table 3: the distillation weight alpha by dataset prefix
TABLE3_ALPHA: dict[str, float] = {
    "antmaze-large-navigate": 3.0,
    "antmaze-large-explore": 0.3,
    "cube-single-play": 300.0,
    "cube-single-noisy": 30.0,
    "cube-double-play": 300.0,
    "cube-double-noisy": 30.0,
    "scene-play": 300.0,
    "scene-noisy": 30.0,
}


@dataclass
class FQLConfig:
    fql_alpha: float = 0.0  # weight of the distillation term (eq. 51); 0 -> Table 3 by task


RANGES: dict[str, tuple[float, float, bool, bool]] = {"fql_alpha": (0.0, 1e9, False, False)}
CHOICES: dict[str, tuple[str, ...]] = {}
LEGACY: dict[str, Any] = {}


def resolve(c: Any) -> None:
    if c.agent == "fql" and c.fql_alpha <= 0:
        c.fql_alpha = by_task(TABLE3_ALPHA, c.env, "fql_alpha")


def get_config() -> dict[str, Any]:
    return dataclasses.asdict(FQLConfig())
