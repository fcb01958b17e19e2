"""``laser-train sweep``: train a grid of agents x tasks x seeds, one Ray task per run; resumable.

    laser-train sweep --agents laser,fql --envs cube-single-play-singletask-task2-v0 \\
        --seeds 0,1,2 --preset cpu --steps 20000 --out sweeps/cube [--set KEY=VALUE ...] \\
        [--workers K] [--address ray://host:10001]
    laser-train table sweeps/cube --paper         # Table 5 from the runs (laser_train.table)

Each ``(agent, env, seed)`` is one run of the ordinary trainer in
``SWEEP_DIR/<env>/<agent>/seed<k>/`` (the layout of ``laser-train train --out``: ``config.json``,
``*_metrics.csv``, ``checkpoints/``, ``eval.json`` at the end), plus
``train.log`` with that run's output.

* Where it runs. Without ``--address``, a private local Ray instance bound to the loopback
  interface, ``--workers`` CPUs (default: every core), one run per CPU. Each run is trained with
  one torch thread (``threads=1``, ``OMP_NUM_THREADS=1``; two 2-thread runs on 2 cores ran 6x
  slower than two 1-thread runs) in a fresh worker process (a crash or a leak stays with its run).
  With ``--address``, the sweep connects to that cluster instead (``ray://host:port`` through Ray
  Client, or ``host:port`` / ``auto`` from a cluster node: Ray retries an unreachable GCS
  address for minutes, so from outside the cluster use ``ray://``); its nodes need this project
  installed and must see ``SWEEP_DIR`` and the datasets at the same absolute paths (a shared
  filesystem). ``--workers`` then caps the runs in flight (default: the cluster's CPUs).
* Datasets are resolved once per dataset, before any run starts, by the trainer's rule
  (``laser_train.data.load``): ``--set dataset=PATH`` for every env, else
  ``~/.ogbench/data/<dataset>-v0.npz``. A missing dataset is NOT generated behind the user's
  back (cube-single-play is ~1M transitions, hours of simulation on a small machine): the sweep
  stops before starting anything with the one-line error naming the ``laser-data generate``
  command that makes it.
* Resumable. A run whose ``eval.json`` exists (with at least ``--steps`` steps) is skipped; a
  run with ``checkpoints/latest`` but no ``eval.json`` (interrupted), or one finished with fewer
  steps than asked, continues through the trainer's resume path (bit-exact, see
  ``laser_train.trainer``); anything else starts fresh (leftovers of a run that died before its
  first checkpoint are removed first; nothing resumable is ever deleted). Rerunning the same
  command after an interruption, a crash or a failure therefore only does what is missing.
* Failures stay with their run: its one-line error is printed and recorded, the other runs go
  on, and the exit status is 1 if any run failed.
* Record. ``SWEEP_DIR/sweep.json`` (rewritten atomically after every change) holds the
  command, the datasets and per run: status (``pending``/``running``/``done``/``skipped``/
  ``failed``/``interrupted``), error, wall time, final success rate, steps. Runs of earlier
  invocations that are not in the current grid are kept.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import shutil
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from .config import AGENTS, PRESETS, Config, parse_override

FORMAT = "laser-sweep/1"
SWEEP_FILE = "sweep.json"
LOG_FILE = "train.log"
# fields the sweep's own flags decide for every run; --set must not contradict them
RESERVED = ("agent", "env", "seed", "out", "preset", "steps")
# what the trainer writes into a run directory before its first checkpoint (removed
# before a fresh start)
_LEFTOVERS = (
    "config.json",
    "dataset.json",
    "train_metrics.csv",
    "eval_metrics.csv",
    "tb",
    "checkpoints",
    "training_curves.png",
)


@dataclass(frozen=True)
class RunKey:
    agent: str
    env: str
    seed: int

    @property
    def rel(self) -> str:
        """``<env>/<agent>/seed<k>``: the run directory relative to
        SWEEP_DIR, and its key in sweep.json."""
        return f"{self.env}/{self.agent}/seed{self.seed}"


def grid(agents: list[str], envs: list[str], seeds: list[int]) -> list[RunKey]:
    """The runs of a sweep, seed-major (a partial sweep has one seed of every cell first)."""
    return [RunKey(a, e, s) for s in seeds for e in envs for a in agents]


def parse_list(text: str, what: str, cast: Callable[[str], Any] = str) -> list:
    """``'a,b, c'`` -> ``['a', 'b', 'c']`` (order kept, duplicates dropped); one-line ValueError."""
    items: list = []
    for raw in text.split(","):
        raw = raw.strip()
        if not raw:
            continue
        try:
            item = cast(raw)
        except ValueError:
            raise ValueError(f"--{what}: {raw!r} is not a valid value") from None
        if item not in items:
            items.append(item)
    if not items:
        raise ValueError(f"--{what} is empty")
    return items


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def plan_action(run_dir: Path, steps: int) -> str:
    """What a run directory needs: ``'skip'`` (finished with >= ``steps`` steps), ``'resume'``
    (a checkpoint to continue from) or ``'fresh'``."""
    done = _read_json(run_dir / "eval.json")
    if done is not None and int(done.get("steps", steps)) >= steps:
        return "skip"
    if (run_dir / "checkpoints" / "latest").is_file() or done is not None:
        return "resume"  # a finished run asked for more steps resumes too (and errors if it cannot)
    return "fresh"


def resolve_datasets(envs: list[str], dataset: str | None) -> dict[str, str]:
    """``{env: absolute dataset path}``, resolved once per dataset file
    (DatasetError if missing)."""
    from .data.load import resolve_dataset_path, split_task_name

    by_file: dict[str, str] = {}
    out: dict[str, str] = {}
    for env in envs:
        stem = split_task_name(env)[0]
        if dataset or stem not in by_file:
            by_file[stem] = os.path.abspath(resolve_dataset_path(env, dataset_path=dataset or None))
        out[env] = by_file[stem]
    return out


def one_line(e: BaseException, limit: int = 400) -> str:
    """An exception as one line: ``Type: message`` (whitespace collapsed,
    at most ``limit`` chars)."""
    text = " ".join(f"{type(e).__name__}: {e}".split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------------------------
# One run (executed in a Ray worker process)
# ---------------------------------------------------------------------------------------------


def build_config(task: dict[str, Any]) -> tuple[Config, bool]:
    """The run's Config exactly as ``laser-train train`` builds it: preset + flags + ``--set`` for a
    fresh run; the checkpoint's saved config + flags + ``--set`` for a resumed one (the trainer then
    refuses any change to the algorithm). Returns ``(config, resume)``."""
    from .checkpoint import checkpoint_to_resume, read_train_spec
    from .config import make_config

    overrides = dict(parse_override(Config, s) for s in task["set"])
    named = {
        "agent": task["agent"],
        "env": task["env"],
        "seed": task["seed"],
        "steps": task["steps"],
        "dataset": task["dataset"],
        "out": task["out"],
        "threads": 1,
    }
    named.update(overrides)  # an explicit --set threads=... wins
    if task["action"] == "resume":
        ckpt = checkpoint_to_resume(task["out"])
        return Config.from_json({**read_train_spec(ckpt)["config"], **named}), True
    return make_config(task["preset"], **named), False


@contextlib.contextmanager
def _output_to(path: Path):
    """Send this process's stdout and stderr (file descriptors 1 and 2, so C libraries' output too)
    to ``path`` (appending) for the duration."""
    sys.stdout.flush()
    sys.stderr.flush()
    with open(path, "a", buffering=1) as log:
        saved = os.dup(1), os.dup(2)
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            yield log
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            os.close(saved[0])
            os.close(saved[1])


def run_one(task: dict[str, Any]) -> dict[str, Any]:
    """Train one run; never raises: returns ``{"status": "done"|"failed", "error", "wall_s",
    "success_rate", "steps", "episodes"}``. Output goes to ``RUN_DIR/train.log``."""
    t0 = time.time()
    threads = next((v for k, v in (s.split("=", 1) for s in task["set"]) if k == "threads"), "1")
    os.environ["OMP_NUM_THREADS"] = threads if threads.isdigit() and int(threads) > 0 else "1"
    os.environ.setdefault("MUJOCO_GL", "egl")
    out = Path(task["out"])
    if task["action"] == "fresh" and out.exists():
        for name in _LEFTOVERS:  # a run that died before its first checkpoint: nothing to resume
            p = out / name
            shutil.rmtree(p) if p.is_dir() else p.unlink(missing_ok=True)
    out.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {
        "status": "failed",
        "error": None,
        "success_rate": None,
        "steps": None,
        "episodes": None,
    }
    with _output_to(out / LOG_FILE) as log:
        print(
            f"=== laser-train sweep: {task['action']} {task['agent']} {task['env']} seed "
            f"{task['seed']} ({time.strftime('%Y-%m-%d %H:%M:%S')})",
            flush=True,
        )
        try:
            from .trainer import train

            cfg, resume = build_config(task)
            result = train(cfg, resume=resume, progress=False)
            rate = result.get("success_rate")
            record.update(
                status="done",
                steps=result.get("steps"),
                episodes=result.get("episodes"),
                success_rate=rate
                if isinstance(rate, (int, float)) and math.isfinite(rate)
                else None,
            )
        except Exception as e:  # noqa: BLE001 - every failure is reported, one line, and the sweep goes on
            traceback.print_exc(file=log)
            record["error"] = one_line(e)
    record["wall_s"] = time.time() - t0
    return record


# ---------------------------------------------------------------------------------------------
# sweep.json
# ---------------------------------------------------------------------------------------------


def write_json_atomic(path: Path, doc: dict[str, Any]) -> None:
    """Write ``doc`` to ``path`` via a temporary file in the same directory and a rename: a reader
    (or a kill) never sees half a file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(doc, f, indent=2)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def _finished_record(run_dir: Path, previous: dict[str, Any] | None) -> dict[str, Any]:
    """The record of a run finished before this invocation (from its eval.json)."""
    ev = _read_json(run_dir / "eval.json") or {}
    rate = ev.get("success_rate")
    prev_wall = (previous or {}).get("wall_s")
    return {
        "status": "skipped",
        "error": None,
        "steps": ev.get("steps"),
        "episodes": ev.get("episodes"),
        "success_rate": rate if isinstance(rate, (int, float)) and math.isfinite(rate) else None,
        "wall_s": prev_wall if prev_wall is not None else ev.get("train_wall_s"),
    }


# ---------------------------------------------------------------------------------------------
# Progress
# ---------------------------------------------------------------------------------------------


def _fmt_duration(s: float) -> str:
    s = int(round(s))
    if s >= 3600:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"


class Progress:
    """One line on stderr per change: counts of runs by status and an ETA from the mean wall time
    of the runs finished so far in this invocation."""

    def __init__(self, total: int, workers: int, stream=None):
        self.total, self.workers = total, max(1, workers)
        self.stream = stream or sys.stderr
        self.walls: list[float] = []

    def eta(self, runs: dict[str, dict], now: float) -> str:
        pending = sum(r["status"] == "pending" for r in runs.values())
        if not pending and not any(r["status"] == "running" for r in runs.values()):
            return "0s"
        if not self.walls:
            return "?"
        mean = sum(self.walls) / len(self.walls)
        left = pending * mean + sum(
            max(mean - (now - r["started_unix"]), 0.0)
            for r in runs.values()
            if r["status"] == "running"
        )
        return _fmt_duration(left / self.workers)

    def line(self, runs: dict[str, dict], event: str = "") -> str:
        c = {s: 0 for s in ("done", "skipped", "failed", "running", "pending", "interrupted")}
        for r in runs.values():
            c[r["status"]] = c.get(r["status"], 0) + 1
        finished = c["done"] + c["skipped"] + c["failed"]
        text = (
            f"[sweep] {finished}/{self.total} finished ({c['done']} done, {c['skipped']} skipped, "
            f"{c['failed']} failed), {c['running']} running, {c['pending']} pending; "
            f"ETA {self.eta(runs, time.time())}"
        )
        return text + (f" | {event}" if event else "")

    def show(self, runs: dict[str, dict], event: str = "") -> None:
        print(self.line(runs, event), file=self.stream, flush=True)


# ---------------------------------------------------------------------------------------------
# The sweep
# ---------------------------------------------------------------------------------------------


def _start_ray(address: str | None, workers: int):
    """Connect to ``address``, or start a private local instance on the loopback interface with
    ``workers`` CPUs. Returns ``(ray module, owned)``; a caller that initialised Ray itself keeps
    its connection (``owned`` False: the sweep does not shut it down)."""
    if address is None:
        # Ray binds its servers to the node's IP; with clusters "disabled" (Ray's switch for
        # Windows/macOS) that IP is 127.0.0.1, so nothing listens beyond the loopback interface.
        # Read at import and by the servers Ray starts (they inherit this environment).
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    try:
        import ray
    except ImportError:
        raise ValueError(
            "laser-train sweep needs Ray: pip install 'laser-ros[sweep]' (or pip install ray)"
        ) from None
    if ray.is_initialized():
        return ray, False
    common = dict(include_dashboard=False, log_to_driver=False, logging_level="warning")
    if address is None:
        ray.init(
            address="local",
            num_cpus=workers,
            object_store_memory=128 * 1024**2,
            _node_ip_address="127.0.0.1",
            **common,
        )
    else:
        ray.init(address=address, **common)
    return ray, True


def _checked_arguments(
    agents: list[str], preset: str, steps: int | None, sets: list[str], workers: int
) -> tuple[dict[str, Any], int]:
    """The ``--set`` overrides and the step budget; ValueError (one line) before anything starts."""
    for a in agents:
        if a not in AGENTS:
            raise ValueError(f"unknown agent {a!r}; choose from {', '.join(AGENTS)}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; choose from {', '.join(PRESETS)}")
    overrides = dict(parse_override(Config, s) for s in sets)  # fail before anything starts
    bad = [k for k in overrides if k in RESERVED]
    if bad:
        raise ValueError(
            f"--set {bad[0]}=...: the sweep sets {bad[0]} itself "
            f"(use --agents, --envs, --seeds, --preset, --steps, --out)"
        )
    if workers < 0:
        raise ValueError(f"--workers must be >= 0, got {workers}")
    steps = steps if steps is not None else int(PRESETS[preset].get("steps", Config.steps))
    if steps <= 0:
        raise ValueError(f"--steps must be positive, got {steps}")
    return overrides, steps


def _plan_runs(
    root: Path,
    keys: list,
    old: dict[str, Any],
    steps: int,
    preset: str,
    sets: list[str],
    datasets: dict[str, str],
) -> tuple[dict[str, dict[str, Any]], dict[str, dict[str, Any]]]:
    """(every run's record in sweep.json, the tasks to train): a finished run is skipped, the
    others are pending; a record an earlier, killed invocation left running is 'interrupted'."""
    runs: dict[str, dict[str, Any]] = {
        k: v for k, v in old.get("runs", {}).items() if isinstance(v, dict)
    }
    for r in runs.values():  # an earlier invocation that was killed outright left these
        if r.get("status") in ("pending", "running"):
            r["status"] = "interrupted"
    tasks: dict[str, dict[str, Any]] = {}
    for key in keys:
        run_dir = root / key.rel
        action = plan_action(run_dir, steps)
        base = {
            "agent": key.agent,
            "env": key.env,
            "seed": key.seed,
            "run_dir": key.rel,
            "action": action,
        }
        if action == "skip":
            runs[key.rel] = {**base, **_finished_record(run_dir, runs.get(key.rel))}
            continue
        runs[key.rel] = {
            **base,
            "status": "pending",
            "error": None,
            "wall_s": None,
            "success_rate": None,
            "steps": None,
            "episodes": None,
        }
        tasks[key.rel] = {
            "agent": key.agent,
            "env": key.env,
            "seed": key.seed,
            "preset": preset,
            "steps": steps,
            "set": list(sets),
            "dataset": datasets[key.env],
            "out": str(run_dir),
            "action": action,
        }
    return runs, tasks


def _finished_event(
    rel: str, result: dict[str, Any], runs: dict[str, dict[str, Any]], progress: Progress
) -> str:
    """Record a worker's ``result`` for run ``rel``; the progress line that says so."""
    runs[rel].update(result, finished_unix=time.time())
    if result["status"] != "done":
        return f"FAILED {rel}: {result['error']} (log: {rel}/{LOG_FILE})"
    progress.walls.append(result["wall_s"])
    rate = result.get("success_rate")
    return (
        f"done {rel}: success {rate:.2f}" if rate is not None else f"done {rel}"
    ) + f" ({_fmt_duration(result['wall_s'])})"


def _dispatch(
    ray,
    remote,
    tasks: dict[str, dict[str, Any]],
    runs: dict[str, dict[str, Any]],
    limit: int,
    progress: Progress,
    grid_runs,
    save,
) -> None:
    """Train every task on at most ``limit`` workers at once, recording each as it finishes."""
    queue = list(tasks)
    in_flight: dict[Any, str] = {}
    progress.show(grid_runs(), f"{len(tasks)} to train on {limit} worker(s)")
    while queue or in_flight:
        while queue and len(in_flight) < limit:
            rel = queue.pop(0)
            in_flight[remote.remote(tasks[rel])] = rel
            runs[rel].update(status="running", started_unix=time.time())
            progress.show(grid_runs(), f"start {rel} ({tasks[rel]['action']})")
        save()
        ready: list = []
        while not ready:  # a timeout, so that Ctrl-C is handled while waiting
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=1.0)
        for ref in ready:
            rel = in_flight.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as e:  # noqa: BLE001 - the worker died (segfault, out of memory, node lost)
                result = {
                    "status": "failed",
                    "error": f"worker lost: {one_line(e, 300)}",
                    "wall_s": time.time() - runs[rel]["started_unix"],
                }
            progress.show(grid_runs(), _finished_event(rel, result, runs, progress))
        save()


def _sweep_doc(
    command: dict[str, Any], datasets: dict[str, str], runs: dict[str, dict]
) -> dict[str, Any]:
    """sweep.json's document: the command's arguments, the dataset file of each dataset name and
    the runs (``runs`` itself, so the document follows their status)."""
    from .data.load import split_task_name

    return {
        "format": FORMAT,
        "command": command,
        "datasets": {split_task_name(e)[0]: p for e, p in datasets.items()},
        "runs": runs,
    }


def sweep(
    agents: list[str],
    envs: list[str],
    seeds: list[int],
    out: str | Path,
    *,
    preset: str = "cpu",
    steps: int | None = None,
    sets: list[str] = (),
    address: str | None = None,
    workers: int = 0,
    stream=None,
) -> dict[str, Any]:
    """Run the grid (see module docstring); returns the final sweep.json document."""
    overrides, steps = _checked_arguments(agents, preset, steps, sets, workers)
    root = Path(out).resolve()
    datasets = resolve_datasets(envs, overrides.get("dataset") or None)
    root.mkdir(parents=True, exist_ok=True)
    sets = [s for s in sets if s.split("=", 1)[0] != "dataset"]

    keys = grid(agents, envs, seeds)
    old = _read_json(root / SWEEP_FILE) or {}
    runs, tasks = _plan_runs(root, keys, old, steps, preset, sets, datasets)
    command = {
        "agents": agents,
        "envs": envs,
        "seeds": seeds,
        "preset": preset,
        "steps": steps,
        "set": list(sets),
        "address": address,
        "workers": workers,
    }
    doc = _sweep_doc(command, datasets, runs)

    def save() -> None:
        doc["updated_unix"] = time.time()
        doc["summary"] = {
            s: sum(r.get("status") == s for r in runs.values())
            for s in ("done", "skipped", "failed", "running", "pending", "interrupted")
        }
        write_json_atomic(root / SWEEP_FILE, doc)

    in_grid = {k.rel for k in keys}
    progress = Progress(len(keys), 1, stream)

    def grid_runs() -> dict[str, dict]:
        return {k: r for k, r in runs.items() if k in in_grid}

    save()
    if not tasks:
        progress.show(grid_runs(), "nothing to train")
        return doc

    local = address is None
    cores = os.cpu_count() or 1
    ray, owned = _start_ray(address, workers or cores)
    try:
        if local:
            _warn_if_not_loopback(ray, stream)
            limit = workers or cores
        else:
            limit = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        progress.workers = limit
        gpu = str(overrides.get("device", "cpu")).startswith("cuda")
        remote = ray.remote(num_cpus=1, num_gpus=1 if gpu else 0, max_retries=0, max_calls=1)(
            run_one
        )
        _dispatch(ray, remote, tasks, runs, limit, progress, grid_runs, save)
    except KeyboardInterrupt:
        for r in runs.values():
            if r.get("status") == "running":
                r["status"] = "interrupted"
        save()
        raise
    finally:
        if owned:
            ray.shutdown()
    return doc


def _warn_if_not_loopback(ray, stream) -> None:
    try:
        addrs = {n.get("NodeManagerAddress") for n in ray.nodes()}
    except Exception:  # noqa: BLE001 - a check, never a failure
        return
    if not addrs <= {"127.0.0.1", "::1", "localhost"}:
        print(
            f"[sweep] warning: the local Ray node listens on {', '.join(sorted(map(str, addrs)))}, "
            f"not only on the loopback interface",
            file=stream or sys.stderr,
        )


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def _cmd(args: argparse.Namespace) -> int:
    from .table import write_curves, collect, render

    agents, envs = parse_list(args.agents, "agents"), parse_list(args.envs, "envs")
    seeds = parse_list(args.seeds, "seeds", int)
    try:
        doc = sweep(
            agents,
            envs,
            seeds,
            args.out,
            preset=args.preset,
            steps=args.steps,
            sets=args.set,
            address=args.address,
            workers=args.workers,
        )
    except KeyboardInterrupt:
        print(
            "laser-train: interrupted; rerun the same command to resume (finished runs are "
            "skipped)",
            file=sys.stderr,
        )
        return 130
    failed = [
        doc["runs"][k.rel]
        for k in grid(agents, envs, seeds)
        if doc["runs"][k.rel]["status"] == "failed"
    ]
    with contextlib.suppress(ValueError):  # no evaluated run yet: nothing to tabulate
        cells = collect(args.out)
        for path in write_curves(args.out, cells):
            print(f"[sweep] wrote {path}", file=sys.stderr)
        print(render(cells, "markdown"))
    print(f"[sweep] sweep.json: {Path(args.out) / SWEEP_FILE}", file=sys.stderr)
    for r in failed:
        print(f"laser-train: error: {r['run_dir']}: {r['error']}", file=sys.stderr)
    return 1 if failed else 0


def add_parser(sub) -> None:
    """Register ``laser-train sweep`` on the CLI's subparsers."""
    s = sub.add_parser(
        "sweep",
        help="train agents x envs x seeds as Ray tasks (resumable), then tabulate",
        description=__doc__.replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument("--agents", required=True, help=f"comma-separated, from {','.join(AGENTS)}")
    s.add_argument("--envs", required=True, help="comma-separated OGBench singletask envs")
    s.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    s.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    s.add_argument("--steps", type=int, help="gradient steps per run (default: the preset's)")
    s.add_argument(
        "--out", required=True, help="sweep directory: <out>/<env>/<agent>/seed<k>/, sweep.json"
    )
    s.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config field for every run (as in train), e.g. eval_every=2000 or dataset=PATH",
    )
    s.add_argument(
        "--address",
        help="an existing Ray cluster (ray://host:10001, host:6379 or auto); "
        "default: a private local instance",
    )
    s.add_argument(
        "--workers",
        type=int,
        default=0,
        help="runs at once (local: the CPUs Ray gets; default every core; cluster: default its "
        "CPUs)",
    )
    s.set_defaults(func=_cmd)
