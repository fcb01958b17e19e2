"""LASER's own settings (``agents/laser.py``): its two fixed hyperparameters (Sec. F.3), the
policy extraction of the paper's ablations, and the points where the paper's text and the
authors' code differ (the ``variant``; docs/algorithm.md). ``get_config()`` gives the defaults.

Torch-free: ``laser_train.config.Config`` is assembled from this and the other agents' settings,
and the command line's ``--set`` reaches every field by name.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

EXTRACTIONS = ("adjoint", "bptt", "no-entropy")  # LASER's policy extraction (the paper's ablations)

# The two LASERs. ``paper-text`` computes what the paper's text and Algorithm 1 say; ``authors``
# computes what the authors' released code (the one that produced the paper's tables) computes.
# Each point where they differ is a field of its own (docs/algorithm.md, "Paper text and the
# authors' code"); a variant sets them all, ``--set field=value`` ablates one. The last three
# fields are the trainer's (every agent has them); the baselines take theirs from
# ``laser_train.config.choice_defaults``.
VARIANT_FIELDS: dict[str, dict[str, str]] = {
    "paper-text": {
        "adjoint_scale": "alpha",
        "adjoint_critic": "online",
        "adjoint_at": "through-projection",
        "am_loss_scale": "mean",
        "grad_clip": "global",
        "nonfinite_grads": "abort",
        "chunk_targets": "to-success",
    },
    "authors": {
        "adjoint_scale": "mean-norm",
        "adjoint_critic": "target",
        "adjoint_at": "projected",
        "am_loss_scale": "sum",
        "grad_clip": "policy-vs-rest",
        "nonfinite_grads": "zero",
        "chunk_targets": "whole-chunk",
    },
}
VARIANTS = tuple(VARIANT_FIELDS)
DEFAULT_VARIANT = "paper-text"


@dataclass
class LaserConfig:
    extraction: str = "adjoint"  # LASER policy extraction: 'adjoint' | 'bptt' | 'no-entropy'
    # the two fixed hyperparameters (Sec. F.3)
    inv_alpha: float = 10.0  # 1/alpha, the entropy weight of the target pi_L* (eq. 13)
    sigma0_p: float = 0.999  # P(|w| <= l) under q_B
    ball_radius: float = 0.0  # l of the latent ball U(B_l^d) (BC's and ReFORM's too); 0 -> sqrt(d)
    # choices docs/algorithm.md marks configurable
    reward_clip: str = (
        "norm"  # terminal adjoint clipping: 'norm' (per-sample L2, p90) | 'element' | 'off'
    )
    reward_clip_quantile: float = 0.9
    base_ema: float = 0.0  # EMA rate of the base flow used in adjoint matching; 0 -> current net
    # where the paper's text and the authors' code differ ('' -> set by `variant`)
    adjoint_scale: str = (
        ""  # terminal adjoint: 'alpha' (-grad/alpha) | 'mean-norm' (batch-mean norm 1/alpha)
    )
    adjoint_critic: str = ""  # critic differentiated for the terminal adjoint: 'online' | 'target'
    adjoint_at: str = (
        ""  # 'through-projection' (grad of Q(dec(proj(w_N)))) | 'projected' (at proj(w_N))
    )
    am_loss_scale: str = ""  # adjoint-matching loss over the N steps: 'mean' (1/(2N) sum) | 'sum'
    # target policy smoothing (TD3; the paper's Fig. 2b on `no-entropy`): noise on a' in the
    # TD target
    tps_noise: float = 0.0  # std of the Gaussian added to each action of a'; 0 -> off
    tps_clip: float = 0.5  # the noise is clipped to [-tps_clip, tps_clip] (TD3's 0.5)


# (low, high, low open, high open), checked before a run creates anything
RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "inv_alpha": (0.0, 1e9, True, False),
    "sigma0_p": (0.0, 1.0, True, True),
    "ball_radius": (0.0, 1e6, False, False),  # 0 -> sqrt(d)
    "reward_clip_quantile": (0.0, 1.0, True, False),
    "base_ema": (0.0, 1.0, False, True),
    "tps_noise": (0.0, 10.0, False, False),
    "tps_clip": (0.0, 10.0, False, False),
}
CHOICES: dict[str, tuple[str, ...]] = {
    "extraction": EXTRACTIONS,
    "reward_clip": ("norm", "element", "off"),
    "adjoint_scale": ("alpha", "mean-norm"),
    "adjoint_critic": ("online", "target"),
    "adjoint_at": ("through-projection", "projected"),
    "am_loss_scale": ("mean", "sum"),
}
LEGACY: dict[str, Any] = {}  # what a saved config without a field ran with (config.LEGACY_VALUES)


def resolve(c: Any) -> None:
    """Nothing to look up by task: the variant's fields are filled by the trainer."""


def get_config() -> dict[str, Any]:
    """LASER's settings and their defaults (``--set NAME=VALUE`` changes one)."""
    return dataclasses.asdict(LaserConfig())
