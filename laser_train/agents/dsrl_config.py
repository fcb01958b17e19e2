"""DSRL's settings (``agents/dsrl.py``; Table 3's sigma_z column) and the SAC temperature loss it
shares with QAM-E. ``get_config()`` gives the defaults. Torch-free, assembled into
``laser_train.config.Config``."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from ..tables import by_task

# Table 3: the bound sigma_z of the squashed Gaussian latent policy by dataset prefix
TABLE3_SIGMA_Z: dict[str, float] = {
    "antmaze-large-navigate": 1.25,
    "antmaze-large-explore": 1.25,
    "cube-single-play": 0.5,
    "cube-single-noisy": 0.5,
    "cube-double-play": 1.5,
    "cube-double-noisy": 1.5,
    "scene-play": 0.75,
    "scene-noisy": 0.75,
}


@dataclass
class DSRLConfig:
    dsrl_sigma_z: float = 0.0  # bound of the squashed Gaussian latent policy; 0 -> Table 3
    dsrl_target_entropy: float = 0.0  # SAC entropy target of pi_L; 0 -> -dsrl_entropy_per_dim*d
    # as the authors' code runs it for Table 5 (defaults) or as the paper's text reads
    dsrl_latent_critic: bool = False  # noise-aliasing Q^W(s, z) | False: through the decoder
    dsrl_entropy_per_dim: float = 0.5  # dsrl_target_entropy 0 -> -this * d (code 0.5; SAC's 1)
    # DSRL's and QAM-E's temperature loss: 'alpha' alpha (H - H*) (code) | 'log_alpha'
    sac_alpha_loss: str = "alpha"


RANGES: dict[str, tuple[float, float, bool, bool]] = {"dsrl_sigma_z": (0.0, 1e6, False, False)}
CHOICES: dict[str, tuple[str, ...]] = {"sac_alpha_loss": ("alpha", "log_alpha")}
LEGACY: dict[str, Any] = {
    "dsrl_latent_critic": True,
    "dsrl_entropy_per_dim": 1.0,
    "sac_alpha_loss": "log_alpha",
}


def resolve(c: Any) -> None:
    if c.agent == "dsrl" and c.dsrl_sigma_z <= 0:
        c.dsrl_sigma_z = by_task(TABLE3_SIGMA_Z, c.env, "dsrl_sigma_z")


def get_config() -> dict[str, Any]:
    return dataclasses.asdict(DSRLConfig())
