"""Agent registry: ``make_agent(cfg, obs_dim, action_dim)``; one module per agent, imported on
use, its settings beside it in ``<agent>_config.py`` (``get_config()``; laser_train.config puts
them together)."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # at run time this package stays light: the settings modules are torch-free
    from ..config import Config
    from .base import Agent

# agent name -> (module, class): the agents of the paper's comparison (Sec. F.2) and LASER
REGISTRY = {
    "bc": ("bc", "BCAgent"),
    "laser": ("laser", "LaserAgent"),
    "fql": ("fql", "FQLAgent"),
    "ifql": ("ifql", "IFQLAgent"),
    "dsrl": ("dsrl", "DSRLAgent"),
    "reform": ("reform", "ReformAgent"),
    "qam": ("qam", "QAMAgent"),
    "qam-e": ("qam_e", "QAMEAgent"),
}


def make_agent(cfg: Config, obs_dim: int, action_dim: int, **kw) -> Agent:
    if cfg.agent not in REGISTRY:
        raise ValueError(f"unknown agent {cfg.agent!r}; choose from {', '.join(REGISTRY)}")
    module, cls = REGISTRY[cfg.agent]
    return getattr(importlib.import_module(f"{__name__}.{module}"), cls)(
        cfg, obs_dim, action_dim, **kw
    )
