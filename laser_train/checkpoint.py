"""Training checkpoints: the deployable policy files plus, beside them, the training-only state.

Layout of ``RUN_DIR/checkpoints/step_00001000/``::

    policy.safetensors, policy.json     what a deployment loads (laser_train.policy)
    train_state.safetensors             critics, target critics, base flow, Adam moments, torch RNG
    train_state.json                    config, step, sampler RNG state, optimiser hyperparameters,
                                        env, dataset, git commit

A checkpoint directory is assembled under a temporary name and renamed into place, and
``RUN_DIR/checkpoints/latest`` (a text file naming it) is replaced atomically afterwards, so a
run killed at any instant leaves either the previous or the new checkpoint, never half of one.
No pickle anywhere: tensors go to safetensors, everything else to JSON.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from .policy import (
    CHECKSUMS,
    CheckpointError,
    load_policy,
    sha256_file,
    verify_checksums,
    write_checksums,
    write_policy_files,
    _atomic_write_bytes,
)

TRAIN_FORMAT = "laser-train-state/1"
TRAIN_WEIGHTS = "train_state.safetensors"
TRAIN_SPEC = "train_state.json"
POLICY_PREFIX = "policy."


def git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=5,
        ).stdout.strip()
        return (
            out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _flatten_optimizer(
    opt: torch.optim.Optimizer,
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for idx, state in sd["state"].items():
        for key, val in state.items():
            if torch.is_tensor(val):
                tensors[f"optim.{idx}.{key}"] = val.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[key] = val
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _unflatten_optimizer(tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> dict[str, Any]:
    state: dict[int, dict[str, Any]] = {}
    for name, val in tensors.items():
        _, idx, key = name.split(".", 2)
        state.setdefault(int(idx), {})[key] = val
    for idx, vals in meta.get("scalars", {}).items():
        state.setdefault(int(idx), {}).update(vals)
    return {"state": state, "param_groups": meta["param_groups"]}


def save_checkpoint(
    run_dir: str | Path, step: int, agent, *, sampler_state: dict, extra: dict[str, Any]
) -> Path:
    """Write checkpoint ``step`` of ``agent`` under ``run_dir/checkpoints``
    atomically; returns its path."""
    ckpt_root = Path(run_dir) / "checkpoints"
    ckpt_root.mkdir(parents=True, exist_ok=True)
    final = ckpt_root / f"step_{step:08d}"
    tmp = Path(tempfile.mkdtemp(dir=ckpt_root, prefix=f".tmp_step_{step:08d}_"))
    try:
        meta = {
            "env": agent.cfg.env,
            "dataset": agent.cfg.dataset,
            "step": step,
            "git_commit": git_commit(),
            "created_unix": time.time(),
            **agent.policy_metadata(),
            **extra,
        }
        write_policy_files(tmp, agent.policy, meta)
        tensors = {
            k: v.detach().cpu().contiguous()
            for k, v in agent.state_dict().items()
            if not k.startswith(POLICY_PREFIX)
        }
        opt_tensors, opt_meta = _flatten_optimizer(agent.optimizer)
        tensors.update(opt_tensors)
        tensors["rng.torch"] = torch.get_rng_state()
        bad = next(
            (
                k
                for k, v in tensors.items()
                if v.is_floating_point() and not torch.isfinite(v).all()
            ),
            None,
        )
        if bad is not None:
            raise FloatingPointError(
                f"step {step}: non-finite values in {bad}; checkpoint not written"
            )
        save_file(tensors, str(tmp / TRAIN_WEIGHTS))
        doc = {
            "format": TRAIN_FORMAT,
            "step": step,
            "config": agent.cfg.to_json(),
            "sampler_state": sampler_state,
            "optimizer": opt_meta,
            "metadata": meta,
            "weights_sha256": sha256_file(tmp / TRAIN_WEIGHTS),
        }
        (tmp / TRAIN_SPEC).write_text(json.dumps(doc, indent=2, sort_keys=True))
        write_checksums(tmp)  # every file: policy and training state, weights and JSON
        for f in tmp.iterdir():
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _atomic_write_bytes(ckpt_root / "latest", final.name.encode())
    return final


def prune_checkpoints(run_dir: str | Path, keep_every: int, newest: int) -> list[Path]:
    """Remove the checkpoints older than step ``newest`` whose step is not a multiple of
    ``keep_every`` (config ``keep_every``); called after ``newest`` is written and ``latest`` names
    it, so a kill at any point leaves the newest checkpoint and every kept one.
    Returns what was removed."""
    root = Path(run_dir) / "checkpoints"
    removed = []
    for d in sorted(root.glob("step_*")):
        step = int(d.name[5:]) if d.name[5:].isdigit() else None
        if d.is_dir() and step is not None and step < newest and step % keep_every:
            shutil.rmtree(d, ignore_errors=True)
            removed.append(d)
    return removed


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint ``RUN_DIR/checkpoints/latest`` names, or ``None`` if the run has none."""
    pointer = Path(run_dir) / "checkpoints" / "latest"
    if not pointer.is_file():
        return None
    path = pointer.parent / pointer.read_text().strip()
    return path if path.is_dir() else None


def checkpoint_to_resume(run_dir: str | Path) -> Path:
    """The checkpoint ``--resume`` continues from; ``CheckpointError`` naming what is missing (never
    ``None``: a resume that cannot resume must not start a new run)."""
    run_dir = Path(run_dir)
    pointer = run_dir / "checkpoints" / "latest"
    if not run_dir.is_dir():
        raise CheckpointError(
            f"--resume: run directory {run_dir} does not exist (start a run without --resume)"
        )
    if not pointer.is_file():
        raise CheckpointError(
            f"--resume: {pointer} does not exist: {run_dir} has no checkpoint to resume"
        )
    name = pointer.read_text(errors="replace").strip()
    path = pointer.parent / name
    if not name or not path.is_dir():
        raise CheckpointError(f"--resume: {pointer} names {name!r}, which does not exist")
    return path


def read_train_spec(ckpt: str | Path) -> dict[str, Any]:
    ckpt = Path(ckpt)
    spec_path = ckpt / TRAIN_SPEC
    if not spec_path.is_file() or not (ckpt / TRAIN_WEIGHTS).is_file():
        raise CheckpointError(
            f"{ckpt} has no training state ({TRAIN_SPEC}, {TRAIN_WEIGHTS}); it cannot be resumed"
        )
    verify_checksums(ckpt, required=(TRAIN_SPEC, TRAIN_WEIGHTS))
    try:
        doc = json.loads(spec_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise CheckpointError(f"{spec_path}: corrupt JSON") from None
    if doc.get("format") != TRAIN_FORMAT:
        raise CheckpointError(
            f"{spec_path}: unknown format {doc.get('format')!r}, expected {TRAIN_FORMAT!r}"
        )
    return doc


def load_checkpoint(ckpt: str | Path, agent) -> dict[str, Any]:
    """Restore ``agent`` (weights, optimiser, torch RNG) from ``ckpt``;
    returns its train_state.json."""
    ckpt = Path(ckpt)
    doc = read_train_spec(ckpt)
    if doc.get("weights_sha256") and sha256_file(ckpt / TRAIN_WEIGHTS) != doc["weights_sha256"]:
        raise CheckpointError(
            f"{ckpt / TRAIN_WEIGHTS}: sha256 mismatch (truncated or modified file)"
        )
    if not (ckpt / CHECKSUMS).is_file() and not doc.get("weights_sha256"):
        raise CheckpointError(
            f"{ckpt}: no checksums ({CHECKSUMS}); its training state cannot be verified"
        )
    policy, _ = load_policy(ckpt)
    if policy.spec != agent.spec:
        raise CheckpointError(
            f"{ckpt}: policy spec does not match this run's (checkpoint {policy.spec}, run "
            f"{agent.spec})"
        )
    try:
        tensors = load_file(str(ckpt / TRAIN_WEIGHTS))
    except Exception as e:  # noqa: BLE001 - safetensors raises its own types: one CheckpointError
        raise CheckpointError(
            f"{ckpt / TRAIN_WEIGHTS}: unreadable safetensors ({str(e).splitlines()[0]})"
        ) from None
    bad = next(
        (k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all()),
        None,
    )
    if bad is not None:
        raise CheckpointError(f"{ckpt / TRAIN_WEIGHTS}: non-finite values in {bad}")
    rng = tensors.pop("rng.torch", None)
    opt_tensors = {k: v for k, v in tensors.items() if k.startswith("optim.")}
    model = {k: v for k, v in tensors.items() if not k.startswith("optim.")}
    model.update({POLICY_PREFIX + k: v for k, v in policy.state_dict().items()})
    try:
        agent.load_state_dict(model, strict=True)
        agent.optimizer.load_state_dict(_unflatten_optimizer(opt_tensors, doc["optimizer"]))
    except (RuntimeError, KeyError, ValueError) as e:
        raise CheckpointError(
            f"{ckpt}: training state does not match this agent ({str(e).splitlines()[0]})"
        ) from None
    if rng is not None:
        torch.set_rng_state(rng)
    return doc
