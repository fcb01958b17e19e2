"""QAM's settings (``agents/qam.py``; eq. 52, Table 3's tau column), which QAM-E shares
(``qam_e_config.py``). ``get_config()`` gives the defaults. Torch-free, assembled into
``laser_train.config.Config``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..tables import by_task

# Table 3: the inverse temperature tau of the tilt pi_beta exp(tau Q) by dataset prefix
TABLE3_TAU: dict[str, float] = {
    "antmaze-large-navigate": 10.0,
    "antmaze-large-explore": 10.0,
    "cube-single-play": 1.0,
    "cube-single-noisy": 1.0,
    "cube-double-play": 1.0,
    "cube-double-noisy": 1.0,
    "scene-play": 1.0,
    "scene-noisy": 1.0,
}


@dataclass
class QAMConfig:
    qam_tau: float = 0.0  # inverse temperature of the tilt (eq. 52); 0 -> Table 3 by task
    # as the authors' code runs it for Table 5 (defaults) or as the paper's text reads
    qam_reference: str = "ema"  # reference flow: 'ema' Polyak copy at tau (code) | 'current'
    qam_adjoint_critic: str = "target"  # terminal gradient: 'target' critic (code) | 'online'
    qam_loss_scale: str = "sum"  # adjoint loss over the N steps: 'sum' (code) | 'mean' (1/(2N))
    qam_adjoint_clip: str = "norm"  # terminal gradient: 'norm' p90 per-sample cap (code) | 'off'


RANGES: dict[str, tuple[float, float, bool, bool]] = {"qam_tau": (0.0, 1e9, False, False)}
CHOICES: dict[str, tuple[str, ...]] = {
    "qam_reference": ("ema", "current"),
    "qam_adjoint_critic": ("target", "online"),
    "qam_loss_scale": ("sum", "mean"),
    "qam_adjoint_clip": ("norm", "off"),
}
LEGACY: dict[str, Any] = {
    "qam_reference": "current",
    "qam_adjoint_critic": "online",
    "qam_loss_scale": "mean",
    "qam_adjoint_clip": "off",
}


def resolve(c: Any) -> None:
    if c.agent == "qam" and c.qam_tau <= 0:
        c.qam_tau = by_task(TABLE3_TAU, c.env, "qam_tau")


def get_config() -> dict[str, Any]:
    return dataclasses.asdict(QAMConfig())
