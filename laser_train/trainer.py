"""The offline training loop: data -> agent updates -> logs, evaluations, checkpoints.

Determinism: one seed drives the torch RNG (network init, loss noise) and the batch sampler's own
numpy RNG; evaluation draws from a separate generator. A checkpoint stores both RNG states, the
optimiser moments and the step, so ``--resume`` continues bit-for-bit where the run stopped.

Stopping: with ``stop_on_signals`` (the CLI), SIGINT or SIGTERM finishes the step under way (and an
evaluation under way), writes a checkpoint of that step and raises ``TrainingStopped``; ``--resume``
continues from it exactly. A second signal stops at once (the previous checkpoint stays intact).
"""

from __future__ import annotations

import contextlib
import copy
import csv
import dataclasses
import fcntl
import json
import math
import os
import shutil
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch
from tqdm import tqdm

from .agents import make_agent
from .batches import ChunkSampler
from .checkpoint import (
    checkpoint_to_resume,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    read_train_spec,
    save_checkpoint,
)
from .config import Config, precision_warning, upgrade_config_dict
from .data.load import load_task, resolve_dataset_path
from .evaluate import control_dt, evaluate
from .policy import CheckpointError, sha256_file

# Fields that may differ between the run that wrote a checkpoint and the one resuming it.
RESUMABLE_CHANGES = {
    "steps",
    "out",
    "eval_every",
    "eval_episodes",
    "eval_seed",
    "log_every",
    "save_every",
    "keep_every",
    "dataset",
    "threads",
    "fused",
    "device",
}  # execution details, not the maths


class TrainingStopped(Exception):
    """A run stopped by a signal after writing the checkpoint of ``step``
    (``--resume`` continues it)."""

    def __init__(self, signum: int, step: int, checkpoint: Path):
        self.signum, self.step, self.checkpoint = signum, step, checkpoint
        super().__init__(
            f"stopped by {signal.Signals(signum).name} at step {step}; checkpoint {checkpoint} "
            f"written; continue with: laser-train train --out {checkpoint.parent.parent} --resume"
        )


class _StopRequest:
    signum: int | None = None


@contextmanager
def _stop_signals(enabled: bool, agent_name: str) -> Iterator[_StopRequest]:
    """While training, turn the first SIGINT/SIGTERM into a request to stop at the next step
    boundary; the second one gets the default behaviour (stop now). Only the
    main thread can own signals."""
    request = _StopRequest()
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield request
        return
    signums = (signal.SIGINT, signal.SIGTERM)
    previous = {s: signal.getsignal(s) for s in signums}

    def on_signal(signum, frame):
        if request.signum is not None:  # asked twice: stop at once
            for s, h in previous.items():
                signal.signal(s, h)
            signal.raise_signal(signum)
            return
        request.signum = signum
        print(
            f"[{agent_name}] {signal.Signals(signum).name}: stopping after this step with a "
            "checkpoint (send it again to stop at once, keeping the previous checkpoint)",
            file=sys.stderr,
            flush=True,
        )

    for s in signums:
        signal.signal(s, on_signal)
    try:
        yield request
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def trim_log(src: Path, dst: Path, until_step: int) -> tuple[list[str] | None, int]:
    """Write to ``dst`` (which may be ``src``) the complete rows of the metrics CSV ``src`` up to
    ``until_step`` (``complete_log_rows``); an empty file if there are none. Returns the header kept
    and the number of rows."""
    fields, rows = complete_log_rows(src, until_step)
    fields = fields if rows else None
    with open(dst, "w", newline="") as f:
        if fields:
            w = csv.DictWriter(f, fields)
            w.writeheader()
            w.writerows(rows)
    return fields, len(rows)


def complete_log_rows(path: Path, until_step: int) -> tuple[list[str] | None, list[dict[str, str]]]:
    """The header and the complete rows of a metrics CSV up to ``until_step``; a row cut short (a
    kill or a full disk mid-write) or with an unreadable step is left out, never half-kept."""
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        rows = []
        for r in reader:
            if None in r or None in r.values():  # too many fields / too few
                continue
            try:
                step = int(float(r["step"]))
            except (KeyError, ValueError):
                continue
            if step <= until_step:
                rows.append(r)
        return reader.fieldnames, rows


class CsvLog:
    """Append-only CSV of metric rows; on resume, rows past the resumed step are dropped."""

    def __init__(self, path: Path, keep_until_step: int | None = None):
        self.path = path
        self.fields: list[str] | None = None
        if path.exists() and keep_until_step is not None:
            self.fields, _ = trim_log(path, path, keep_until_step)
        elif path.exists():
            path.unlink()

    def write(self, row: dict[str, Any]) -> None:
        if self.fields is None:
            self.fields = list(row.keys())
            with open(self.path, "w", newline="") as f:
                csv.DictWriter(f, self.fields).writeheader()
        with open(self.path, "a", newline="") as f:
            csv.DictWriter(f, self.fields, extrasaction="ignore", restval="").writerow(row)


def _check_resume_config(saved: dict[str, Any], cfg: Config, ckpt: Path) -> None:
    # A checkpoint written before a field existed ran with that field's default (every field was
    # added with the default that keeps the old behaviour): fill it in and resolve, then compare.
    saved = upgrade_config_dict(saved)
    missing = [k for k in cfg.to_json() if k not in saved]
    if missing:
        known = {f.name for f in dataclasses.fields(Config)}
        saved = {
            **Config.from_json({k: v for k, v in saved.items() if k in known}).resolved().to_json(),
            **{k: v for k, v in saved.items() if k in known},
        }
    diffs = [
        k for k, v in cfg.to_json().items() if k not in RESUMABLE_CHANGES and saved.get(k) != v
    ]
    if diffs:
        k = diffs[0]
        raise CheckpointError(
            f"{ckpt}: cannot resume with a different {k} (checkpoint {saved.get(k)!r}, now "
            f"{cfg.to_json()[k]!r})"
        )


def train(
    cfg: Config,
    *,
    resume: bool = False,
    progress: bool | None = None,
    stop_on_signals: bool = False,
    accept_data_change: bool = False,
) -> dict[str, Any]:
    """Train ``cfg.agent`` on ``cfg.env``'s dataset; returns the final evaluation summary.

    ``stop_on_signals``: SIGINT/SIGTERM stop the run at a step boundary with a checkpoint
    (``TrainingStopped``); for a process's main thread only (the CLI).
    ``accept_data_change``: resume although the dataset file is not the one the run trained on
    (a regeneration that came out different on another CPU); it must have the same size, and every
    later checkpoint records the files the run trained on and from which
    step (``dataset_history``)."""
    cfg = cfg.resolved()
    run_dir = Path(cfg.out)
    if run_dir.is_dir():
        _refuse_if_training(run_dir)  # before anything else: a second trainer changes nothing
    if resume:
        ckpt = checkpoint_to_resume(
            run_dir
        )  # a resume never starts a new run: no checkpoint is an error
    else:
        ckpt = None
        held = [
            p.name
            for p in (
                run_dir / "checkpoints",
                run_dir / "config.json",
                run_dir / "train_metrics.csv",
            )
            if p.exists()
        ]
        if held:
            raise FileExistsError(
                f"{run_dir} already holds a run ({', '.join(held)}); pass --resume to continue it "
                f"or choose another --out"
            )
    before = set(run_dir.iterdir()) if run_dir.is_dir() else None
    run_dir.mkdir(parents=True, exist_ok=True)
    lock = _hold_run_lock(run_dir)

    threads = cfg.threads or default_threads()
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with _stop_signals(stop_on_signals, cfg.agent) as stop:
            return _train(cfg, ckpt, progress, threads, stop, accept_data_change)
    except TrainingStopped:
        raise
    except BaseException:
        if not resume:
            _remove_unstarted_run(run_dir, before)
        raise
    finally:
        torch.set_num_threads(prev_threads)
        os.close(lock)


RUN_LOCK = ".train.lock"


def _hold_run_lock(run_dir: Path) -> int:
    """An exclusive lock on ``run_dir`` for as long as this process trains it (``flock``: the
    kernel drops it when the process ends, however it ends). A second trainer of the same run
    (a ``--resume`` started twice) would interleave its checkpoints and logs with the first's."""
    fd = os.open(run_dir / RUN_LOCK, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise FileExistsError(
            f"{run_dir} is being trained by another process (pid {holder}); wait for it to stop "
            "(SIGTERM checkpoints it) or choose another --out"
        ) from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    return fd


def _refuse_if_training(run_dir: Path) -> None:
    """FileExistsError when another process holds ``run_dir``'s lock (checked before the
    lock file is created, so a refused command leaves the directory as it was)."""
    path = run_dir / RUN_LOCK
    if path.is_file():
        os.close(_hold_run_lock(run_dir))


def _remove_unstarted_run(run_dir: Path, before: set[Path] | None) -> None:
    """A new run that failed before its first checkpoint leaves nothing: the files it made
    (config.json, logs) would make the same --out 'hold a run'. What was there before stays."""
    ckpts = run_dir / "checkpoints"
    if ckpts.is_dir() and any(p.name.startswith("step_") for p in ckpts.iterdir()):
        return  # a checkpoint was written: the run exists and can be resumed
    for p in set(run_dir.iterdir()) - (before or set()):
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    if before is None:
        with contextlib.suppress(OSError):
            run_dir.rmdir()


def default_threads() -> int:
    """Every core, unless ``OMP_NUM_THREADS`` says otherwise (parallel workers set it to 1)."""
    env = os.environ.get("OMP_NUM_THREADS", "")
    return int(env) if env.isdigit() and int(env) > 0 else (os.cpu_count() or 1)


def _announce(cfg: Config, threads: int) -> None:
    """The run's first stderr line: device, threads, precision, fused kernels, MKL path."""
    from . import kernels

    fused = cfg.fused and torch.device(cfg.device).type == "cpu" and kernels.available()
    from . import mkl_path

    mkl = mkl_path.describe() if torch.device(cfg.device).type == "cpu" else ""
    print(
        f"[{cfg.agent}] device {cfg.device}, {threads} thread(s), precision {cfg.precision}, "
        f"fused kernels {'on' if fused else 'off'}{', ' + mkl if mkl else ''}",
        file=sys.stderr,
        flush=True,
    )
    warn = precision_warning(cfg.precision, cfg.device)
    if warn:
        print(f"[{cfg.agent}] {warn}", file=sys.stderr, flush=True)


def _record_dataset(
    cfg: Config, run_dir: Path, data_sha: str, history: list[dict[str, Any]]
) -> list[dict[str, Any]] | None:
    """``dataset.json`` beside ``config.json``: the file the run trains on, its sha256 and, for a
    ``laser-data merge`` file, each source's share of the transitions (the trainer samples
    transitions uniformly, so these are the proportions it trains on); one stderr line says them."""
    from .data.merge import merged_sources

    path = resolve_dataset_path(cfg.env, cfg.dataset or None)
    sources = merged_sources(path, data_sha)
    record = {
        "path": portable_path(path),
        "sha256": data_sha,
        "history": history,
        "sources": sources,
    }
    (run_dir / "dataset.json").write_text(json.dumps(record, indent=2))
    if sources:
        shares = ", ".join(
            f"{s['path']} x{s['repeat']} {100 * s['share_of_transitions']:.1f}%" for s in sources
        )
        print(f"[{cfg.agent}] dataset {path}: {shares}", file=sys.stderr, flush=True)
    return sources


def portable_path(path: str) -> str:
    """``path`` relative to the working directory when it lies under it (the repository, for the
    commands the docs give), else as it is: the files a run writes for people to read and commit
    (config.json, dataset.json) then hold no machine's absolute paths. The checkpoints keep the
    path the process used."""
    if not path or not os.path.isabs(path):
        return path
    try:
        rel = os.path.relpath(path, os.getcwd())
    except ValueError:
        return path
    return path if rel.startswith("..") else rel


def _provenance(data_sha: str, history: list, sources: list | None) -> dict[str, Any]:
    """What every checkpoint records of where it came from: the code this process runs (whatever
    the checkout moves to meanwhile) and the dataset (its sha256, history, a merge's shares)."""
    from .checkpoint import git_commit

    return {
        "git_commit": git_commit(),
        "dataset_sha256": data_sha,
        "dataset_history": history,
        **({"dataset_sources": sources} if sources else {}),
    }


def _dataset_history(
    cfg: Config,
    ckpt: Path | None,
    spec: dict[str, Any] | None,
    data_sha: str,
    accept_data_change: bool,
) -> list[dict[str, Any]]:
    """Which dataset files the run trained on, from which step: one entry unless a resume accepted
    a change (``accept_data_change``); a resume on another file without it is a CheckpointError."""
    history = [{"sha256": data_sha, "from_step": 0}]
    if spec is None:
        return history
    meta = spec.get("metadata", {})
    trained_on = meta.get("dataset_sha256")
    if trained_on:
        history = meta.get("dataset_history") or [{"sha256": trained_on, "from_step": 0}]
    if trained_on and trained_on != data_sha:
        if not accept_data_change:
            raise CheckpointError(
                f"--resume: {cfg.dataset or cfg.env}'s dataset has sha256 {data_sha[:16]}…, the "
                f"run trained on {trained_on[:16]}… ({ckpt}); put that file back (regenerating it "
                "with the same `laser-data generate` command and seed on a CPU like the one that "
                "made it gives it), or pass --accept-data-change to go on with this one"
            )
        step = int(spec.get("step", 0))
        history = [*history, {"sha256": data_sha, "from_step": step}]
        print(
            f"[{cfg.agent}] --accept-data-change: the run trained on {trained_on[:16]}… until step "
            f"{step}; it goes on with {data_sha[:16]}… (recorded in every later checkpoint)",
            file=sys.stderr,
            flush=True,
        )
    return history


def _resume_state(
    cfg: Config, ckpt: Path | None, spec: dict[str, Any] | None, agent: Any, sampler: ChunkSampler
) -> tuple[int, float]:
    """Load ``ckpt`` into ``agent`` and ``sampler``: (its step, the training seconds before it);
    (0, 0.0) for a new run."""
    if ckpt is None:
        return 0, 0.0
    _check_resume_config(spec["config"], cfg, ckpt)
    doc = load_checkpoint(ckpt, agent)
    sampler.set_state(doc["sampler_state"])
    # training time of the earlier sittings; a checkpoint from before train_seconds_total existed
    # has only its own sitting's train_seconds (exact for a run never resumed before)
    meta = doc.get("metadata", {})
    return int(doc["step"]), float(meta.get("train_seconds_total", meta.get("train_seconds", 0.0)))


class _RunLogs:
    """The run's ``train_metrics.csv``, ``eval_metrics.csv`` and TensorBoard events; a resumed run
    keeps their rows up to its step ``start`` and appends from there."""

    def __init__(self, run_dir: Path, start: int, resumed: bool):
        keep = start if resumed else None
        self.train = CsvLog(run_dir / "train_metrics.csv", keep_until_step=keep)
        self.eval = CsvLog(run_dir / "eval_metrics.csv", keep_until_step=keep)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=start + 1 if resumed else None)
        except ImportError:  # tensorboard is a declared dependency; stay usable without it
            self.tb = None

    def scalars(self, prefix: str, values: dict[str, float], step: int) -> None:
        if self.tb:
            for k, v in values.items():
                self.tb.add_scalar(f"{prefix}/{k}", v, step)

    def close(self) -> None:
        if self.tb:
            self.tb.close()


def _evaluate_and_log(
    cfg: Config, agent: Any, env: Any, logs: _RunLogs, step: int
) -> dict[str, Any]:
    """Evaluate the current policy (its own seeds, never the training RNG's) and log the row."""
    policy = agent.policy if cfg.device == "cpu" else copy.deepcopy(agent.policy).cpu()
    first = cfg.eval_seed if cfg.eval_seed >= 0 else 10_000 + cfg.seed * 1000
    res = evaluate(cfg.env, policy, cfg.eval_episodes, seed=first, env=env)
    row = {
        "step": step,
        "success_rate": res["success_rate"],
        "return_mean": res["return_mean"],
        "length_mean": res["length_mean"],
        "episodes": res["episodes"],
    }
    logs.eval.write(row)
    logs.scalars("eval", {k: row[k] for k in ("success_rate", "return_mean", "length_mean")}, step)
    return res


def _checked_metrics(cfg: Config, step: int, tensors: dict[str, torch.Tensor]) -> dict[str, float]:
    """The step's metrics as floats; a non-finite one stops the run (FloatingPointError) unless
    ``nonfinite_grads='zero'`` (that group's step was skipped and counted, the run goes on)."""
    metrics = {k: float(v) for k, v in tensors.items()}
    if cfg.nonfinite_grads != "zero" and not all(math.isfinite(v) for v in metrics.values()):
        bad = next(k for k, v in metrics.items() if not math.isfinite(v))
        raise FloatingPointError(
            f"step {step}: non-finite {bad} ({metrics[bad]}); last checkpoint kept intact"
        )
    return metrics


def _log_train_row(
    logs: _RunLogs, bar: Any, row: dict[str, float], metrics: dict[str, float]
) -> dict[str, str]:
    """One row of ``train_metrics.csv`` (and TensorBoard); returns the losses the progress bar
    shows."""
    logs.train.write(row)
    logs.scalars("train", metrics, int(row["step"]))
    losses = {k.split("/", 1)[1]: f"{v:.3g}" for k, v in metrics.items() if k.startswith("loss/")}
    bar.set_postfix(losses, refresh=False)
    return losses


def _finish(
    cfg: Config,
    run_dir: Path,
    agent: Any,
    env: Any,
    logs: _RunLogs,
    metrics: dict[str, float],
    train_started: float,
    earlier_s: float,
) -> dict[str, Any]:
    """The final evaluation, ``eval.json``, the training-curve plots; returns the summary
    (``train_wall_s``: the earlier sittings' ``earlier_s`` + this one's, since ``train_started``,
    final evaluation included)."""
    result = (
        _evaluate_and_log(cfg, agent, env, logs, cfg.steps)
        if cfg.eval_episodes > 0
        else {"episodes": 0}
    )
    result.update(
        steps=cfg.steps,
        train_wall_s=earlier_s + time.time() - train_started,
        final_metrics=metrics,
        checkpoint=str(latest_checkpoint(run_dir)),
    )
    (run_dir / "eval.json").write_text(json.dumps(result, indent=2))
    logs.close()
    try:
        from .plots import plot_run

        plot_run(run_dir)
    except Exception as e:  # noqa: BLE001  (a plot must never cost a finished run)
        print(f"warning: training-curve plot failed: {e}", file=sys.stderr)
    return result


def _start_run(
    cfg: Config, ckpt: Path | None, accept_data_change: bool
) -> tuple[Any, ChunkSampler, Any, int, float, str, list[dict[str, Any]], dict | None]:
    """The env, the sampler and the agent of a run, restored from ``ckpt`` when it resumes: returns
    ``(env, sampler, agent, start step, earlier training seconds, dataset sha256, dataset
    history)``."""
    # the data a run trains on is part of the run: a resume on another file (a regenerated one that
    # came out different, another task's) would silently train a different run
    data_sha = sha256_file(resolve_dataset_path(cfg.env, cfg.dataset or None))
    spec = read_train_spec(ckpt) if ckpt is not None else None  # verified once, used twice below
    history = _dataset_history(cfg, ckpt, spec, data_sha, accept_data_change)
    free = None
    if cfg.env == "":  # a robot's own recordings: no simulator (laser_train.no_simulator)
        env, (train_ds, dt, free) = None, _simulator_free_data(cfg)
    else:
        env, train_ds, _ = load_task(cfg.env, dataset_path=cfg.dataset or None)
        dt = control_dt(env)
    obs_dim, action_dim = train_ds["observations"].shape[1], train_ds["actions"].shape[1]
    sampler = ChunkSampler(
        train_ds, cfg.horizon, cfg.gamma, seed=cfg.seed, targets=cfg.chunk_targets
    )
    agent = make_agent(cfg, obs_dim, action_dim, control_dt=dt).to(cfg.device)
    start, earlier_s = _resume_state(cfg, ckpt, spec, agent, sampler)
    return env, sampler, agent, start, earlier_s, data_sha, history, free


def _simulator_free_data(cfg: Config) -> tuple[dict, float, dict[str, Any]]:
    """The training set of a dataset with no simulator (its actions in [-1, 1]), its control
    period, and what the run keeps beside its sampler: the action scale and the validation."""
    from . import no_simulator
    from .data.load import load_simulator_free

    path = resolve_dataset_path("", cfg.dataset or None)
    train_ds, val_ds = load_simulator_free(path)
    scale = no_simulator.action_scale(train_ds["actions"])
    free = {
        "action_scale": scale,
        "recording": no_simulator.recording(path),
        "validation": no_simulator.Validation(no_simulator.normalise(val_ds, scale), cfg)
        if val_ds is not None
        else no_simulator.Validation(None, cfg),
    }
    if scale is not None:
        print(
            f"[{cfg.agent}] actions outside [-1, 1]: mapped per dimension from the data's "
            "range (recorded in the policy file as action_scale)",
            file=sys.stderr,
            flush=True,
        )
    return no_simulator.normalise(train_ds, scale), no_simulator.control_dt(path), free


def _progress_bar(cfg: Config, start: int, show: bool) -> tqdm:
    """The step progress bar (``show=False``: disabled, the run prints a line every 30 s)."""
    return tqdm(
        total=cfg.steps,
        initial=start,
        disable=not show,
        dynamic_ncols=True,
        unit="it",
        desc=f"{cfg.agent}{'/' + cfg.variant if cfg.agent == 'laser' else ''}",
    )


def _write_checkpoint(
    cfg: Config,
    step: int,
    agent,
    sampler: ChunkSampler,
    provenance: dict[str, Any],
    t0: float,
    earlier_s: float,
) -> Path:
    """Checkpoint ``step`` with its provenance (commit, dataset) and training seconds, then prune
    the older ones (``keep_every``); returns the checkpoint's path."""
    run_dir = Path(cfg.out)
    written = save_checkpoint(
        run_dir,
        step,
        agent,
        sampler_state=sampler.get_state(),
        extra={
            **provenance,
            "train_seconds": time.time() - t0,
            "train_seconds_total": earlier_s + time.time() - t0,
        },
    )
    if cfg.keep_every:
        prune_checkpoints(run_dir, cfg.keep_every, newest=step)
    return written


def _run_records(
    cfg: Config,
    run_dir: Path,
    data_sha: str,
    history: list[dict[str, Any]],
    sampler: ChunkSampler,
    free: dict | None,
) -> dict[str, Any]:
    """``config.json`` and ``dataset.json`` for people (portable paths), and the provenance every
    checkpoint records: code, dataset, the observations' range, and for a run with no simulator
    the action scale and the recording mapping."""
    shown = {**cfg.to_json(), "dataset": portable_path(cfg.dataset), "out": portable_path(cfg.out)}
    (run_dir / "config.json").write_text(json.dumps(shown, indent=2))
    sources = _record_dataset(cfg, run_dir, data_sha, history)
    provenance = _provenance(data_sha, history, sources)
    provenance["observation_range"] = sampler.observation_range()
    if free is not None:
        provenance["simulator"] = False
        provenance["action_scale"] = free["action_scale"]
        if free["recording"] is not None:  # the robot's topics: laser_robot_adapter reads them
            provenance["recording"] = free["recording"]
    return provenance


def _train(
    cfg: Config,
    ckpt: Path | None,
    progress: bool | None,
    threads: int,
    stop: _StopRequest | None = None,
    accept_data_change: bool = False,
) -> dict[str, Any]:
    run_dir = Path(cfg.out)
    _announce(cfg, threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    env, sampler, agent, start, earlier_s, data_sha, history, free = _start_run(
        cfg, ckpt, accept_data_change
    )
    provenance = _run_records(cfg, run_dir, data_sha, history, sampler, free)
    logs = _RunLogs(run_dir, start, resumed=ckpt is not None)

    show = sys.stderr.isatty() if progress is None else progress
    bar = _progress_bar(cfg, start, show)
    t0, last_print = time.time(), time.time()
    metrics: dict[str, float] = {}
    # per-step 0/1 events (a clip group clipped, a group's non-finite gradient zeroed), summed on
    # the device between two log rows and logged as the fraction of those steps (`<event>_frac`)
    events: dict[str, torch.Tensor] = {}
    event_steps = 0
    for step in range(start + 1, cfg.steps + 1):
        batch = sampler.sample(cfg.batch_size, device=None if cfg.device == "cpu" else cfg.device)
        tensors = agent.update(batch)
        for k, v in tensors.items():
            if k.startswith(("clipped", "nonfinite")):
                events[k] = events[k] + v if k in events else v.clone()
        event_steps += 1
        bar.update(1)
        saving = step % cfg.save_every == 0 or step == cfg.steps
        logging = step % cfg.log_every == 0 or step == cfg.steps
        # metrics stay tensors (no device sync) except where they are logged or a checkpoint is
        # written; on a CPU every step is checked (it costs nothing there)
        if logging or saving or tensors and next(iter(tensors.values())).device.type == "cpu":
            metrics = _checked_metrics(cfg, step, tensors)
        if logging:
            rate = (step - start) / max(time.time() - t0, 1e-9)
            fractions = {f"{k}_frac": float(v) / event_steps for k, v in events.items()}
            events, event_steps = {}, 0
            row = {
                "step": step,
                "it_per_s": rate,
                "wall_s": earlier_s + time.time() - t0,
                **metrics,
                **fractions,
                **(free["validation"].metrics(agent) if free is not None else {}),
            }
            losses = _log_train_row(logs, bar, row, metrics)
            if not show and time.time() - last_print > 30:
                print(
                    f"[{cfg.agent}] step {step}/{cfg.steps} {rate:.1f} it/s "
                    + " ".join(f"{k}={v}" for k, v in losses.items()),
                    flush=True,
                )
                last_print = time.time()
        if (
            cfg.eval_every
            and cfg.eval_episodes
            and step % cfg.eval_every == 0
            and step != cfg.steps
        ):
            res = _evaluate_and_log(cfg, agent, env, logs, step)
            bar.write(
                f"step {step}: success {res['success_rate']:.2f} return {res['return_mean']:.1f}"
            )
        if saving or (stop is not None and stop.signum is not None):
            written = _write_checkpoint(cfg, step, agent, sampler, provenance, t0, earlier_s)
            if stop is not None and stop.signum is not None:
                bar.close()
                logs.close()
                raise TrainingStopped(stop.signum, step, written)
    bar.close()
    return _finish(cfg, run_dir, agent, env, logs, metrics, t0, earlier_s)
