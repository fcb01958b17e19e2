"""Agent registry: ``make_agent(cfg, obs_dim, action_dim)``."""
from __future__ import annotations

from ..config import Config
from .base import Agent


def make_agent(cfg: Config, obs_dim: int, action_dim: int, **kw) -> Agent:
    if cfg.agent == "bc":
        from .bc import BCAgent
        return BCAgent(cfg, obs_dim, action_dim, **kw)
    if cfg.agent == "laser":
        from .laser import LaserAgent
        return LaserAgent(cfg, obs_dim, action_dim, **kw)
    if cfg.agent == "fql":
        from .fql import FQLAgent
        return FQLAgent(cfg, obs_dim, action_dim, **kw)
    if cfg.agent == "reform":
        from .reform import ReformAgent
        return ReformAgent(cfg, obs_dim, action_dim, **kw)
    if cfg.agent == "ifql":
        from .ifql import IFQLAgent
        return IFQLAgent(cfg, obs_dim, action_dim, **kw)
    if cfg.agent == "dsrl":
        from .dsrl import DSRLAgent
        return DSRLAgent(cfg, obs_dim, action_dim, **kw)
    if cfg.agent == "qam":
        from .qam import QAMAgent
        return QAMAgent(cfg, obs_dim, action_dim, **kw)
    raise ValueError(f"unknown agent {cfg.agent!r}")
