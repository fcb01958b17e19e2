"""Typed training configuration, presets and the paper's per-task table.

* ``paper`` preset = Table 1 (fixed common hyperparameters) + LASER's fixed ``1/alpha = 10``,
  ``p(sigma0) = 0.999`` + the authors' gradient-step budget for the task family (``PAPER_STEPS``).
* ``cpu`` preset = the same algorithm sized for a 2-core CPU (smaller MLPs, fewer steps).
* ``horizon`` (action chunk length ``h``) and ``rho`` (pessimism) come from Table 2 by task
  unless set explicitly.

Every field can be overridden from the command line (``laser-train train --set key=value``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, get_type_hints

# Table 2: dataset prefix -> (action chunk length h, pessimistic backup weight rho)
TABLE2: dict[str, tuple[int, float]] = {
    "antmaze-large-navigate": (1, 0.5),
    "antmaze-large-explore": (1, 0.5),
    "cube-single-play": (5, 0.5),
    "cube-single-noisy": (1, 0.0),
    "cube-double-play": (5, 0.5),
    "cube-double-noisy": (1, 0.0),
    "scene-play": (5, 0.5),
    "scene-noisy": (5, 0.5),
}

# Table 3 (unique hyperparameters of the baselines), by dataset prefix; QAM-E's
# column is (tau, sigma_a)
TABLE3: dict[str, dict[str, float]] = {
    "antmaze-large-navigate": {
        "fql_alpha": 3.0,
        "dsrl_sigma_z": 1.25,
        "qam_tau": 10.0,
        "qame_tau": 1.0,
        "qame_sigma_a": 0.1,
    },
    "antmaze-large-explore": {
        "fql_alpha": 0.3,
        "dsrl_sigma_z": 1.25,
        "qam_tau": 10.0,
        "qame_tau": 1.0,
        "qame_sigma_a": 0.1,
    },
    "cube-single-play": {
        "fql_alpha": 300.0,
        "dsrl_sigma_z": 0.5,
        "qam_tau": 1.0,
        "qame_tau": 1.0,
        "qame_sigma_a": 0.01,
    },
    "cube-single-noisy": {
        "fql_alpha": 30.0,
        "dsrl_sigma_z": 0.5,
        "qam_tau": 1.0,
        "qame_tau": 3.0,
        "qame_sigma_a": 0.5,
    },
    "cube-double-play": {
        "fql_alpha": 300.0,
        "dsrl_sigma_z": 1.5,
        "qam_tau": 1.0,
        "qame_tau": 1.0,
        "qame_sigma_a": 0.01,
    },
    "cube-double-noisy": {
        "fql_alpha": 30.0,
        "dsrl_sigma_z": 1.5,
        "qam_tau": 1.0,
        "qame_tau": 1.0,
        "qame_sigma_a": 0.01,
    },
    "scene-play": {
        "fql_alpha": 300.0,
        "dsrl_sigma_z": 0.75,
        "qam_tau": 1.0,
        "qame_tau": 1.0,
        "qame_sigma_a": 0.01,
    },
    "scene-noisy": {
        "fql_alpha": 30.0,
        "dsrl_sigma_z": 0.75,
        "qam_tau": 1.0,
        "qame_tau": 1.0,
        "qame_sigma_a": 0.01,
    },
}

AGENTS = ("bc", "laser", "fql", "reform", "ifql", "dsrl", "qam", "qam-e")
EXTRACTIONS = ("adjoint", "bptt", "no-entropy")  # LASER's policy extraction (the paper's ablations)

# The two LASERs. ``paper-text`` computes what the paper's text and Algorithm 1 say; ``authors``
# computes what the authors' released code (the one that produced the paper's tables) computes.
# Each point where they differ is a field of its own (docs/algorithm.md, "Paper text and the
# authors' code"); a variant sets them all, ``--set field=value`` ablates one.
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
FIELD_CHOICES: dict[str, tuple[str, ...]] = {
    "adjoint_scale": ("alpha", "mean-norm"),
    "adjoint_critic": ("online", "target"),
    "adjoint_at": ("through-projection", "projected"),
    "am_loss_scale": ("mean", "sum"),
    "grad_clip": ("global", "per_network", "policy-vs-rest"),
    "nonfinite_grads": ("abort", "zero"),
    "chunk_targets": ("to-success", "whole-chunk"),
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
    "inv_alpha": (0.0, 1e9, True, False),
    "sigma0_p": (0.0, 1.0, True, True),
    "ball_radius": (0.0, 1e6, False, False),  # 0 -> sqrt(d)
    "reward_clip_quantile": (0.0, 1.0, True, False),
    "base_ema": (0.0, 1.0, False, True),
    "tps_noise": (0.0, 10.0, False, False),
    "tps_clip": (0.0, 10.0, False, False),
    "fql_alpha": (0.0, 1e9, False, False),
    "iql_expectile": (0.0, 1.0, True, True),
    "ifql_samples": (1, 4096, False, False),
    "dsrl_sigma_z": (0.0, 1e6, False, False),
    "qam_tau": (0.0, 1e9, False, False),
    "qame_sigma_a": (0.0, 1e6, False, False),
    "reform_q_coef": (0.0, 1e9, True, False),
    "log_every": (1, 10**9, False, False),
    "eval_every": (0, 10**9, False, False),
    "eval_episodes": (0, 10**6, False, False),
    "eval_seed": (-1, 2**31 - 1, False, False),  # -1 -> the trainer's default
    "save_every": (0, 10**9, False, False),  # 0 -> steps / 10
    "keep_every": (0, 10**9, False, False),  # 0 -> keep every checkpoint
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
    "reform_base": "gaussian",
    "reform_decoder": "flow",
    "reform_q_coef": 1.0,
    "reform_nonfinite": "keep",
    "dsrl_latent_critic": True,
    "dsrl_entropy_per_dim": 1.0,
    "ifql_value_target": "mean",
    "ifql_select": "mean",
    "qam_reference": "current",
    "qam_adjoint_critic": "online",
    "qam_loss_scale": "mean",
    "qam_adjoint_clip": "off",
    "qame_entropy_per_dim": 1.0,
    "sac_alpha_loss": "log_alpha",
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


# A dataset with no simulator (``env`` ''): the task-specific settings take cube-single-play's
# values (chunks of 5, rho 0.5, its Table 3 column), a manipulation task recorded at 20 Hz;
# ``--set horizon=... rho=...`` (and the baselines' fields) fit them to another robot.
NO_SIMULATOR_DEFAULTS = "cube-single-play"


def table2(env_name: str) -> tuple[int, float]:
    """``(h, rho)`` for an OGBench singletask name such as
    ``cube-single-play-singletask-task2-v0`` ('' : a dataset with no simulator)."""
    if env_name == "":
        return TABLE2[NO_SIMULATOR_DEFAULTS]
    for prefix, value in TABLE2.items():
        if env_name.startswith(prefix):
            return value
    raise ValueError(f"no Table 2 entry for env {env_name!r}; set horizon and rho explicitly")


def table3(env_name: str, key: str) -> float:
    """A Table 3 value (e.g. ``fql_alpha``) for an OGBench singletask env name."""
    if env_name == "":
        return TABLE3[NO_SIMULATOR_DEFAULTS][key]
    for prefix, value in TABLE3.items():
        if env_name.startswith(prefix):
            return value[key]
    raise ValueError(f"no Table 3 entry for env {env_name!r}; set {key} explicitly")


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
class Config:
    # what to train
    agent: str = "laser"  # 'bc' | 'laser' | a baseline (AGENTS)
    variant: str = DEFAULT_VARIANT  # 'paper-text' | 'authors': sets the VARIANT_FIELDS below
    extraction: str = "adjoint"  # LASER policy extraction: 'adjoint' | 'bptt' | 'no-entropy'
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
    # LASER's two fixed hyperparameters (Sec. F.3)
    inv_alpha: float = 10.0  # 1/alpha
    sigma0_p: float = 0.999  # P(|w| <= l) under q_B
    ball_radius: float = 0.0  # l; 0 -> sqrt(d)
    # choices docs/algorithm.md marks configurable
    std_mode: str = "population"  # ensemble std in eq. 48: 'population' (1/K) | 'sum' (as printed)
    reward_clip: str = (
        "norm"  # terminal adjoint clipping: 'norm' (per-sample L2, p90) | 'element' | 'off'
    )
    reward_clip_quantile: float = 0.9
    base_ema: float = 0.0  # EMA rate of the base flow used in adjoint matching; 0 -> current net
    # where the paper's text and the authors' code differ ('' -> set by
    # `variant`; docs/algorithm.md)
    adjoint_scale: str = (
        ""  # terminal adjoint: 'alpha' (-grad/alpha) | 'mean-norm' (batch-mean norm 1/alpha)
    )
    adjoint_critic: str = ""  # critic differentiated for the terminal adjoint: 'online' | 'target'
    adjoint_at: str = (
        ""  # 'through-projection' (grad of Q(dec(proj(w_N)))) | 'projected' (at proj(w_N))
    )
    am_loss_scale: str = ""  # adjoint-matching loss over the N steps: 'mean' (1/(2N) sum) | 'sum'
    nonfinite_grads: str = (
        ""  # a non-finite gradient: 'abort' the run | 'zero' that clip group's step
    )
    chunk_targets: str = ""  # 'to-success' (return stops at a success) | 'whole-chunk' (batches.py)
    # target policy smoothing (TD3; the paper's Fig. 2b on `no-entropy`): noise
    # on a' in the TD target
    tps_noise: float = 0.0  # std of the Gaussian added to each action of a'; 0 -> off
    tps_clip: float = 0.5  # the noise is clipped to [-tps_clip, tps_clip] (TD3's 0.5)
    # baselines (Table 3; 0 -> looked up by task)
    fql_alpha: float = 0.0  # FQL: weight of the distillation term (eq. 51)
    iql_expectile: float = (
        0.9  # IFQL: expectile kappa of the value loss (eq. 54; the FQL code's 0.9)
    )
    ifql_samples: int = 32  # IFQL: decoder samples per state for rejection sampling (eq. 55)
    dsrl_sigma_z: float = 0.0  # DSRL: bound of the squashed Gaussian latent policy (Table 3)
    dsrl_target_entropy: float = (
        0.0  # DSRL: SAC entropy target of pi_L; 0 -> -dsrl_entropy_per_dim * d
    )
    qam_tau: float = (
        0.0  # QAM: inverse temperature of the tilt pi_beta exp(tau Q) (eq. 52, Table 3)
    )
    qame_sigma_a: float = 0.0  # QAM-E: bound of the edit policy's change to each action (Table 3)
    qame_target_entropy: float = (
        0.0  # QAM-E: edit policy's entropy target; 0 -> -qame_entropy_per_dim * d
    )
    # the baselines as the authors' code runs them for Table 5 (defaults) or as the paper's text
    # reads (the alternatives); one field per point where the two differ (docs/baselines.md)
    reform_base: str = (
        "ball"  # ReFORM latent-flow base: 'ball' U(B_l^d) (code) | 'gaussian' q_B (eq. 56)
    )
    reform_decoder: str = (
        "one_step"  # ReFORM Q loss and acting: 'one_step' distilled decoder (code) | 'flow'
    )
    reform_q_coef: float = (
        0.1  # ReFORM: weight of -Q in the latent policy's loss (code 0.1; eq. 56: 1)
    )
    reform_nonfinite: str = (
        "zero"  # ReFORM: non-finite gradients 'zero' (step goes on, code) | 'keep'
    )
    dsrl_latent_critic: bool = (
        False  # DSRL: noise-aliasing Q^W(s, z) | False: actor through the decoder into Q^A
    )
    dsrl_entropy_per_dim: float = (
        0.5  # DSRL: dsrl_target_entropy 0 -> -this * d (code 0.5; SAC's default 1)
    )
    ifql_value_target: str = (
        "pessimistic"  # IFQL: V's target 'pessimistic' mean - rho std (code) | 'mean'
    )
    ifql_select: str = (
        "min"  # IFQL: rejection sampling's argmax of the ensemble 'min' (code) | 'mean'
    )
    qam_reference: str = (
        "ema"  # QAM(-E) reference flow: 'ema' Polyak copy at tau (code) | 'current'
    )
    qam_adjoint_critic: str = (
        "target"  # QAM(-E) terminal gradient: 'target' critic (code) | 'online'
    )
    qam_loss_scale: str = (
        "sum"  # QAM(-E) adjoint loss over the N steps: 'sum' (code) | 'mean' (1/(2N))
    )
    qam_adjoint_clip: str = (
        "norm"  # QAM(-E) terminal gradient: 'norm' p90 per-sample cap (code) | 'off'
    )
    qame_entropy_per_dim: float = (
        0.5  # QAM-E: qame_target_entropy 0 -> -this * d (code 0.5; SAC's default 1)
    )
    sac_alpha_loss: str = (
        "alpha"  # DSRL, QAM-E temperature loss: 'alpha' alpha (H - H*) (code) | 'log_alpha'
    )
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
        if c.agent == "dsrl" and c.dsrl_sigma_z <= 0:
            c.dsrl_sigma_z = table3(c.env, "dsrl_sigma_z")
        if c.max_grad_norm <= 0:
            c.max_grad_norm = 1.0 if c.agent in ("qam", "qam-e") else 10.0
        if c.agent == "qam" and c.qam_tau <= 0:
            c.qam_tau = table3(c.env, "qam_tau")
        if c.agent == "qam-e":  # Table 3's QAM-E column: its own (tau, sigma_a)
            if c.qam_tau <= 0:
                c.qam_tau = table3(c.env, "qame_tau")
            if c.qame_sigma_a <= 0:
                c.qame_sigma_a = table3(c.env, "qame_sigma_a")
        if c.agent == "fql" and c.fql_alpha <= 0:
            c.fql_alpha = table3(c.env, "fql_alpha")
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
        for name, allowed in (
            *FIELD_CHOICES.items(),
            ("std_mode", ("population", "sum")),
            ("reward_clip", ("norm", "element", "off")),
        ):
            if getattr(c, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(c, name)!r}")
        for name, allowed in (
            ("reform_base", ("ball", "gaussian")),
            ("reform_decoder", ("one_step", "flow")),
            ("reform_nonfinite", ("zero", "keep")),
            ("ifql_select", ("min", "mean")),
            ("ifql_value_target", ("pessimistic", "mean")),
            ("qam_reference", ("ema", "current")),
            ("qam_adjoint_critic", ("target", "online")),
            ("qam_loss_scale", ("sum", "mean")),
            ("qam_adjoint_clip", ("norm", "off")),
            ("sac_alpha_loss", ("alpha", "log_alpha")),
        ):
            if (
                getattr(c, name) not in allowed
            ):  # the baselines' Table 5 switches (docs/baselines.md)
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
