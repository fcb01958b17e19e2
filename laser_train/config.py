"""Typed training configuration: the trainer's own settings, each agent's beside its agent, the
presets.

``Config`` is one flat dataclass (``--set key=value`` and ``config.json`` name every field), put
together from the trainer's fields below and each agent's settings class, which lives beside that
agent with its defaults, ranges and the paper's table it comes from:

====================  =====================================  =======================================
agent                 settings                               from the paper
====================  =====================================  =======================================
LASER                 ``agents/laser_config.py``             Sec. F.3, the ablations, the variants
FQL                   ``agents/fql_config.py``               eq. 51, Table 3 (alpha)
IFQL                  ``agents/ifql_config.py``              eqs. 54-55
DSRL (+ SAC alpha)    ``agents/dsrl_config.py``              Table 3 (sigma_z)
ReFORM                ``agents/reform_config.py``            eq. 56
QAM                   ``agents/qam_config.py``               eq. 52, Table 3 (tau)
QAM-E                 ``agents/qam_e_config.py``             Table 3 (tau, sigma_a)
====================  =====================================  =======================================

* ``paper`` preset = Table 1 (fixed common hyperparameters) + LASER's fixed ``1/alpha = 10``,
  ``p(sigma0) = 0.999`` + the authors' gradient-step budget for the task family (``PAPER_STEPS``).
* ``cpu`` preset = the same algorithm sized for a 2-core CPU (smaller MLPs, fewer steps).
* ``horizon`` (action chunk length ``h``) and ``rho`` (pessimism) come from Table 2 by task
  (``laser_train/tables.py``) unless set explicitly; a baseline's Table 3 field likewise.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, get_type_hints

from .agents import (
    dsrl_config,
    fql_config,
    ifql_config,
    laser_config,
    qam_config,
    qam_e_config,
    reform_config,
)
from .agents.dsrl_config import DSRLConfig
from .agents.fql_config import FQLConfig
from .agents.ifql_config import IFQLConfig
from .agents.laser_config import (
    DEFAULT_VARIANT,
    EXTRACTIONS,
    VARIANT_FIELDS,
    VARIANTS,
    LaserConfig,
)
from .agents.qam_config import QAMConfig
from .agents.qam_e_config import QAMEConfig
from .agents.reform_config import ReformConfig
from .tables import NO_SIMULATOR_DEFAULTS, TABLE2, by_task

__all__ = [
    "AGENTS",
    "Config",
    "DEFAULT_VARIANT",
    "EXTRACTIONS",
    "NO_SIMULATOR_DEFAULTS",
    "PRESETS",
    "TABLE2",
    "VARIANTS",
    "VARIANT_FIELDS",
    "make_config",
    "parse_override",
]

AGENTS = ("bc", "laser", "fql", "reform", "ifql", "dsrl", "qam", "qam-e")
# each agent's settings module: its dataclass, RANGES, CHOICES, LEGACY and resolve()
AGENT_SETTINGS = (
    laser_config,
    fql_config,
    ifql_config,
    dsrl_config,
    reform_config,
    qam_config,
    qam_e_config,
)

# the trainer's choices that every agent has (LASER's variants set them; choice_defaults)
FIELD_CHOICES: dict[str, tuple[str, ...]] = {
    "grad_clip": ("global", "per_network", "policy-vs-rest"),
    "nonfinite_grads": ("abort", "zero"),
    "chunk_targets": ("to-success", "whole-chunk"),
    "std_mode": ("population", "sum"),
    **{k: v for m in AGENT_SETTINGS for k, v in m.CHOICES.items()},
}

# The numeric fields' ranges, checked by Config.resolved() before a run creates anything:
# (low, high, low open, high open). A sentinel that resolved() fills in (0 or -1: 'look it up')
# is inside its range; every float must also be finite.
INF = float("inf")
FIELD_RANGES: dict[str, tuple[float, float, bool, bool]] = {
    "seed": (0, 2**32 - 1, False, False),  # numpy's seed is 32 bits
    "steps": (1, 10**9, False, False),
    "threads": (0, 1024, False, False),
    "lr": (0.0, 1.0, True, False),
    "batch_size": (1, 1 << 20, False, False),
    "gamma": (0.0, 1.0, True, False),
    "tau": (0.0, 1.0, True, False),
    "max_grad_norm": (0.0, INF, True, True),
    "num_critics": (1, 1024, False, False),
    "flow_steps": (1, 1000, False, False),
    "horizon": (1, 1000, False, False),
    "rho": (0.0, 1e6, False, False),
    "log_every": (1, 10**9, False, False),
    "eval_every": (0, 10**9, False, False),
    "eval_episodes": (0, 10**6, False, False),
    "eval_seed": (-1, 2**31 - 1, False, False),  # -1 -> the trainer's default
    "save_every": (0, 10**9, False, False),  # 0 -> steps / 10
    "keep_every": (0, 10**9, False, False),  # 0 -> keep every checkpoint
    **{k: v for m in AGENT_SETTINGS for k, v in m.RANGES.items()},
}
HIDDEN_DIMS_RANGE = (1, 65536)  # units per layer; 1 to 32 layers


def _range_text(lo: float, hi: float, lo_open: bool, hi_open: bool) -> str:
    def num(x: float) -> str:
        return "inf" if x == INF else f"{x:g}" if isinstance(x, float) else str(x)

    return f"{'(' if lo_open else '['}{num(lo)}, {num(hi)}{')' if hi_open else ']'}"


def check_field_ranges(c: "Config") -> None:
    """ValueError naming the first field out of its range (FIELD_RANGES), a float that is not
    finite, or a bad hidden_dims."""
    for f in dataclasses.fields(c):
        v = getattr(c, f.name)
        if isinstance(v, float) and not math.isfinite(v):
            raise ValueError(f"config field {f.name!r} must be finite, got {v}")
    for name, (lo, hi, lo_open, hi_open) in FIELD_RANGES.items():
        v = getattr(c, name)
        bad = v < lo or v > hi or (lo_open and v == lo) or (hi_open and v == hi)
        if bad:
            raise ValueError(
                f"config field {name!r} must be in {_range_text(lo, hi, lo_open, hi_open)}, got {v}"
            )
    dims = tuple(c.hidden_dims)
    lo, hi = HIDDEN_DIMS_RANGE
    if not 1 <= len(dims) <= 32 or any(not lo <= d <= hi for d in dims):
        raise ValueError(
            f"config field 'hidden_dims' must be 1 to 32 layer widths, each in [{lo}, {hi}], "
            f"got {list(dims)}"
        )


# The authors' training budget by task family (their README), used by the ``paper`` preset.
PAPER_STEPS: dict[str, int] = {
    "antmaze-large-navigate": 5_000_000,
    "antmaze-large-explore": 8_000_000,
    "cube-single-noisy": 1_000_000,
    "cube-single-play": 2_000_000,
    "cube-double": 2_000_000,
    "scene": 2_000_000,
}


def paper_steps(env_name: str) -> int:
    """The authors' gradient-step budget for an OGBench singletask env (1M where they give none)."""
    for prefix, steps in PAPER_STEPS.items():
        if env_name.startswith(prefix):
            return steps
    return 1_000_000


# What a saved config that lacks one of these fields ran with: the field did not exist yet, and the
# code then did what this value does (today's default is the authors' code for the baselines).
LEGACY_VALUES: dict[str, Any] = {
    "chunk_targets": "to-success",
    **{k: v for m in AGENT_SETTINGS for k, v in m.LEGACY.items()},
}


def upgrade_config_dict(d: dict[str, Any]) -> dict[str, Any]:
    """A saved config (a run's ``config.json``, a checkpoint's) in today's field names and meaning.
    Configs written when ``variant`` named the policy extraction (``adjoint`` / ``bptt`` /
    ``no-entropy``) ran the code that is now ``paper-text``; a field the config lacks gets the value
    that reproduces what the code did before the field existed (``LEGACY_VALUES``)."""
    d = dict(d)
    if d.get("variant") in EXTRACTIONS:
        d["extraction"], d["variant"] = d["variant"], "paper-text"
    if "agent" in d:  # a whole saved config, not a partial override
        for k, v in LEGACY_VALUES.items():
            d.setdefault(k, v)
    return d


def choice_defaults(agent: str, variant: str) -> dict[str, str]:
    """The paper-text / authors' code choices a config leaves unset: LASER's from its ``variant``;
    the baselines' batches as the authors' code built them for Table 5 (``whole-chunk``), their
    clipping and non-finite handling as before (one global norm; ReFORM has its own guard)."""
    if agent == "laser":
        return VARIANT_FIELDS[variant]
    return {**VARIANT_FIELDS["paper-text"], "chunk_targets": "whole-chunk"}


def table2(env_name: str) -> tuple[int, float]:
    """``(h, rho)`` for an OGBench singletask name such as
    ``cube-single-play-singletask-task2-v0`` ('' : a dataset with no simulator)."""
    return by_task(TABLE2, env_name, "horizon and rho", "Table 2")


def dataset_name(env_name: str) -> str:
    """``cube-single-play-singletask-task2-v0`` -> ``cube-single-play-v0``
    (the dataset file's stem)."""
    base = env_name.split("-singletask")[0]
    return base if base.endswith("-v0") else base + "-v0"


def cpu_has_bf16_units(cpuinfo: str | None = None) -> bool:
    """Whether the CPU has bf16 matrix units (``amx_bf16`` or ``avx512_bf16`` in /proc/cpuinfo)."""
    if cpuinfo is None:
        try:
            cpuinfo = open("/proc/cpuinfo").read()
        except OSError:
            return False
    return bool(set(cpuinfo.split()) & {"amx_bf16", "avx512_bf16"})


def default_precision(device: str = "cpu") -> str:
    """``bf16`` where the hardware has bf16 matrix units (CPU: AMX or AVX512-BF16; CUDA: compute
    capability >= 8), else ``fp32``. The fp32-vs-bf16 comparison behind this
    default is in the README."""
    if device.startswith("cuda"):
        import torch

        return (
            "bf16"
            if torch.cuda.is_available() and torch.cuda.get_device_capability()[0] >= 8
            else "fp32"
        )
    return "bf16" if cpu_has_bf16_units() else "fp32"


def precision_warning(
    precision: str, device: str = "cpu", cpuinfo: str | None = None
) -> str | None:
    """One line when ``bf16`` is asked for on a CPU without bf16 matrix units: oneDNN then emulates
    the bf16 matmuls, measured 20-27x slower than fp32 for LASER on a 2-core AVX2-only EPYC
    (README, Performance). The maths is the same; only the speed suffers, so it is not an error."""
    if precision != "bf16" or not device.startswith("cpu") or cpu_has_bf16_units(cpuinfo):
        return None
    return (
        "warning: precision bf16 on a CPU without bf16 matrix units (no amx_bf16 or avx512_bf16 "
        "in /proc/cpuinfo): matmuls are emulated, ~20x slower than fp32 here; --set "
        "precision=auto picks fp32"
    )


@dataclass
class Config(QAMEConfig, QAMConfig, ReformConfig, DSRLConfig, IFQLConfig, FQLConfig, LaserConfig):
    """The trainer's own settings here; each agent's come from its settings class (the bases,
    module doc). One flat namespace: every field is ``--set NAME=VALUE``."""

    # what to train
    agent: str = "laser"  # 'bc' | 'laser' | a baseline (AGENTS)
    variant: str = DEFAULT_VARIANT  # 'paper-text' | 'authors': sets laser_config.VARIANT_FIELDS
    env: str = "cube-single-play-singletask-task2-v0"
    dataset: str = ""  # path to the .npz; '' -> ~/.ogbench/data/<dataset>.npz
    preset: str = "cpu"
    seed: int = 0
    steps: int = 20_000
    device: str = "cpu"
    # execution: how fast, not what is computed
    precision: str = "auto"  # 'fp32' | 'bf16' (autocast matmuls, fp32 master weights) | 'auto'
    fused: bool = True  # fused bias+GELU(+LayerNorm) kernels (laser_train.kernels)
    threads: int = 0  # torch threads of one run; 0 -> every core
    # Table 1
    lr: float = 3e-4
    batch_size: int = 256
    gamma: float = 0.995
    tau: float = 0.005  # Polyak coefficient of the target critic
    max_grad_norm: float = 0.0  # 0 -> Table 1: 1 for QAM (and QAM-E), 10 for the others
    grad_clip: str = ""  # 'global' (one norm) | 'per_network' | 'policy-vs-rest'; '' -> variant
    hidden_dims: tuple[int, ...] = (512, 512, 512, 512)
    num_critics: int = 8
    flow_steps: int = 10
    # Table 2 (0 / negative -> looked up by task)
    horizon: int = 0
    rho: float = -1.0
    # the critic every agent shares
    std_mode: str = "population"  # ensemble std in eq. 48: 'population' (1/K) | 'sum' (as printed)
    nonfinite_grads: str = (
        ""  # a non-finite gradient: 'abort' the run | 'zero' that clip group's step
    )
    chunk_targets: str = ""  # 'to-success' (return stops at a success) | 'whole-chunk' (batches.py)
    # bookkeeping
    log_every: int = 100
    eval_every: int = 0  # 0 -> only at the end
    eval_episodes: int = 10
    eval_seed: int = -1  # first evaluation episode's seed; -1 -> 10000 + 1000 * seed
    save_every: int = 0  # 0 -> steps // 10
    keep_every: int = 0  # >0: a checkpoint at a step not a multiple of this is removed once a
    # newer one is written (frequent resume points, few kept); 0 -> keep all
    out: str = "runs/default"

    def resolved(self) -> "Config":
        """Fill in the task-dependent fields (Table 2) and validate."""
        c = dataclasses.replace(self)
        if c.horizon <= 0 or c.rho < 0:
            h, rho = table2(c.env)
            if c.horizon <= 0:
                c.horizon = h
            if c.rho < 0:
                c.rho = rho
        if c.max_grad_norm <= 0:
            c.max_grad_norm = 1.0 if c.agent in ("qam", "qam-e") else 10.0
        for settings in AGENT_SETTINGS:  # each agent's Table 3 lookups
            settings.resolve(c)
        if c.agent not in AGENTS:
            raise ValueError(f"unknown agent {c.agent!r}; choose from {', '.join(AGENTS)}")
        if c.variant not in VARIANTS:
            raise ValueError(f"unknown variant {c.variant!r}; choose from {', '.join(VARIANTS)}")
        if c.extraction not in EXTRACTIONS:
            raise ValueError(
                f"unknown extraction {c.extraction!r}; choose from {', '.join(EXTRACTIONS)}"
            )
        for name, value in choice_defaults(c.agent, c.variant).items():
            if not getattr(c, name):
                setattr(c, name, value)
        if c.steps <= 0 and c.preset == "paper":
            c.steps = paper_steps(c.env)
        for name, allowed in FIELD_CHOICES.items():
            if getattr(c, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(c, name)!r}")
        if not c.reform_q_coef > 0:
            raise ValueError(f"reform_q_coef must be > 0, got {c.reform_q_coef}")
        if c.precision == "auto":
            c.precision = default_precision(c.device)
        if c.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32, bf16 or auto, got {c.precision!r}")
        for name in ("steps", "batch_size", "num_critics", "flow_steps", "log_every"):
            if getattr(c, name) <= 0:
                raise ValueError(f"{name} must be a positive integer, got {getattr(c, name)}")
        if c.keep_every < 0:
            raise ValueError(
                f"keep_every must be >= 0 (0 = keep every checkpoint), got {c.keep_every}"
            )
        if c.threads < 0:
            raise ValueError(f"threads must be >= 0 (0 = every core), got {c.threads}")
        if c.save_every <= 0:
            c.save_every = max(1, c.steps // 10)
        check_field_ranges(c)
        return c

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_dims"] = list(self.hidden_dims)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "Config":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown config field(s): {', '.join(sorted(unknown))}")
        d = upgrade_config_dict(d)
        if "hidden_dims" in d:
            d["hidden_dims"] = tuple(int(x) for x in d["hidden_dims"])
        return cls(**d)


PRESETS: dict[str, dict[str, Any]] = {
    # Table 1 exactly, 1M steps as in the paper.
    # steps 0 -> the authors' budget for the task family (PAPER_STEPS).
    "paper": dict(
        hidden_dims=(512, 512, 512, 512),
        batch_size=256,
        steps=0,
        eval_every=100_000,
        eval_episodes=50,
        log_every=1000,
    ),
    # Same algorithm and hyperparameters, networks and run length sized for a 2-core CPU.
    "cpu": dict(
        hidden_dims=(256, 256, 256),
        batch_size=256,
        steps=20_000,
        eval_every=0,
        eval_episodes=10,
        log_every=100,
    ),
}


def make_config(preset: str = "cpu", **overrides: Any) -> Config:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    values = {**PRESETS[preset], **overrides, "preset": preset}
    return Config(**values)


def parse_override(cfg_cls: type, text: str) -> tuple[str, Any]:
    """``'key=value'`` -> ``(key, typed value)`` using the dataclass field's type."""
    if "=" not in text:
        raise ValueError(f"override {text!r} is not key=value")
    key, raw = text.split("=", 1)
    hints = get_type_hints(cfg_cls)
    if key not in hints:
        raise ValueError(f"unknown config field {key!r}")
    typ = hints[key]
    try:
        if typ is bool:
            val: Any = raw.lower() in ("1", "true", "yes", "on")
        elif typ in (int, float, str):
            val = typ(raw)
        else:  # tuple[int, ...]
            val = tuple(int(x) for x in json.loads(raw if raw.startswith("[") else f"[{raw}]"))
    except (ValueError, json.JSONDecodeError):
        raise ValueError(
            f"config field {key!r} expects {getattr(typ, '__name__', typ)}, got {raw!r}"
        ) from None
    return key, val
