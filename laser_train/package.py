"""``laser-train package``: a run's checkpoint -> a policy folder that a node can
serve and a reader can trust.

The folder holds what a deployment loads and what says where it came from, nothing else::

    policy.safetensors, policy.json   byte for byte the checkpoint's (its training state is
                                      not copied)
    learning_curve.png                success (Wilson band), critic mean Q, projected latents
                                      vs steps
    eval_metrics.csv                  the run's evaluations up to the packaged step
    PROVENANCE.md                     written from the run's own files: config, the command that
                                      reproduces it, data sha256, each kept checkpoint's commit and
                                      cumulative training time, the evaluation curve
    SHA256SUMS                        every file above (``sha256sum -c``), checked on load

The shipping rule, "the final checkpoint of the declared run, not the best of many
evaluations", is the default: the checkpoint ``checkpoints/latest`` names. The folder is
assembled under a temporary name beside ``--out`` and renamed into place; an existing folder is
never replaced unless ``--replace`` says so (then the swap is two renames: a kill leaves the old
folder or the new one, and at worst the old one under ``.<name>.old-*``).
"""

from __future__ import annotations

import csv
import json
import shlex
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from .config import PRESETS, Config, make_config, upgrade_config_dict
from .stats import wilson_interval

# torch-importing modules (checkpoint, policy, plots) are imported where used: `laser-train`'s
# parser is built from this module's add_parser

# config fields the command line names directly (everything else is a --set); the execution
# fields whose default depends on the machine are always written out
_ALWAYS = {"precision", "threads"}
_NAMED = {
    "agent": "--agent",
    "variant": "--variant",
    "extraction": "--extraction",
    "env": "--env",
    "dataset": "--dataset",
    "steps": "--steps",
    "eval_every": "--eval-every",
    "eval_episodes": "--eval-episodes",
    "seed": "--seed",
    "out": "--out",
}


def train_command(config: dict[str, Any]) -> str:
    """A ``laser-train train`` command that starts a run with this config: named options, then a
    ``--set`` for every field that differs from the preset's default (fields the trainer fills in
    are left out). Execution fields a resume may change (threads, save_every, ...) are those of
    the last start, not necessarily the first."""
    config = upgrade_config_dict(config)
    preset = config.get("preset", "cpu")
    base = make_config(preset if preset in PRESETS else "cpu").to_json()
    resolved_defaults = (
        Config.from_json(
            {
                **base,
                "agent": config["agent"],
                "env": config["env"],
                "variant": config.get("variant", base["variant"]),
            }
        )
        .resolved()
        .to_json()
    )
    parts = ["laser-train train", f"--preset {preset}"]
    parts += [
        f"{flag} {shlex.quote(str(config[k]))}"
        for k, flag in _NAMED.items()
        if k in config
        and config[k] not in ("", None)
        and (k not in ("variant", "extraction") or config["agent"] == "laser")
    ]
    for k, v in config.items():
        if (
            k in _NAMED
            or k == "preset"
            or (k not in _ALWAYS and (v == base.get(k) or v == resolved_defaults.get(k)))
        ):
            continue
        val = (
            ",".join(str(x) for x in v)
            if isinstance(v, list)
            else str(v).lower()
            if isinstance(v, bool)
            else v
        )
        parts.append(f"--set {shlex.quote(f'{k}={val}')}")
    return " ".join(parts)


def _read_csv(path: Path, until_step: int) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with open(path, newline="") as f:
        return [
            r for r in csv.DictReader(f) if r.get("step") and int(float(r["step"])) <= until_step
        ]


def _checkpoint_history(run_dir: Path) -> list[dict[str, Any]]:
    """Step, commit and cumulative training seconds of every checkpoint the run still holds."""
    from .checkpoint import TRAIN_SPEC

    rows = []
    for d in sorted((run_dir / "checkpoints").glob("step_*")):
        try:
            meta = json.loads((d / TRAIN_SPEC).read_text()).get("metadata", {})
        except (OSError, json.JSONDecodeError):
            continue
        rows.append(
            {
                "step": meta.get("step"),
                "git_commit": meta.get("git_commit", "unknown"),
                "train_seconds_total": meta.get("train_seconds_total"),
                "sitting_seconds": meta.get("train_seconds"),
            }
        )
    return rows


def _fmt(x: Any, nd: int = 2) -> str:
    return "–" if x is None or x == "" else f"{float(x):.{nd}f}"


def _summary_lines(
    run_dir: Path,
    ckpt: Path,
    meta: dict[str, Any],
    data_sha: str | None,
    is_latest: bool,
    total: float | None,
) -> list[str]:
    """The title, the run's description and the table of what made this policy: agent and
    config, dataset, the command that rebuilds it, execution, code."""
    cfg = meta.get("config", {})
    step = int(meta["step"])
    trained_for = (
        "%.0f s" % total
        if total is not None
        else "not recorded (checkpoint older than train_seconds_total)"
    )
    lines = [
        f"# Policy: {cfg.get('agent', meta.get('agent'))} on "
        f"{meta.get('env') or 'recordings with no simulator'}",
        "",
        f"Step **{step:,}** of the run `{run_dir}` (checkpoint "
        f"`{ckpt.name}`{', the one checkpoints/latest named' if is_latest else ''}), of the "
        f"{int(cfg.get('steps', 0)):,} steps the run is declared for. Written by `laser-train "
        f"package` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} from the run's own "
        "files; the weights are byte for byte the checkpoint's.",
        "",
        "| | |",
        "| --- | --- |",
        f"| agent | `{cfg.get('agent')}`"
        + (
            f", variant `{cfg.get('variant')}` ({cfg.get('extraction', 'adjoint')})"
            if cfg.get("agent") == "laser"
            else ""
        )
        + f", preset `{cfg.get('preset')}`: MLPs "
        f"{'x'.join(str(h) for h in cfg.get('hidden_dims', []))}, "
        f"batch {cfg.get('batch_size')}, {cfg.get('num_critics')} critics, h = "
        f"{cfg.get('horizon')}, rho = {cfg.get('rho')}, 1/alpha = {cfg.get('inv_alpha')} |",
        f"| dataset | `{cfg.get('dataset') or '(OGBench default path)'}`, sha256 "
        f"`{data_sha or 'not available here (file absent)'}` |",
        *(
            [
                "| simulator | none: trained on recordings alone (no rollouts; the held-out "
                "`val_*` numbers of train_metrics.csv say how it learned); actions "
                + (
                    "mapped from the data's range into [-1, 1] and back by the node "
                    "(`action_scale` in policy.json) |"
                    if meta.get("action_scale")
                    else "in the data's own [-1, 1] |"
                )
            ]
            if meta.get("simulator") is False
            else []
        ),
        f"| command (rebuilds this config) | `{train_command(cfg)}`, then `laser-train train --out "
        f"{cfg.get('out')} --resume` for each later sitting (a resume checks that the maths fields "
        "are unchanged) |",
        f"| execution | precision {cfg.get('precision')}, {cfg.get('threads') or 'all'} thread(s) "
        f"at the last start, fused kernels {'on' if cfg.get('fused') else 'off'}, device "
        f"{cfg.get('device')}; training time to this step {trained_for} |",
        f"| code | commit `{meta.get('git_commit', 'unknown')}` (the code of the process that "
        "wrote this checkpoint; older checkpoints record the checkout's HEAD when written); the "
        "kept checkpoints' are listed below |",
    ]
    return lines


def _step_rows(step: int, last: dict[str, str], evals: list[dict[str, str]]) -> list[str]:
    """The table rows of the packaged step: its last logged training batch and the trainer's
    evaluation at it (or how to run one)."""
    lines: list[str] = []
    if last:
        lines.append(
            f"| last logged training batch (step {int(float(last['step'])):,}) | mean Q "
            f"{_fmt(last.get('q_mean'))}, projected latents "
            f"{_fmt(last.get('projected_fraction'), 3)} |"
        )
    if evals:
        at = next((e for e in evals if int(float(e["step"])) == step), None)
        if at:
            n = int(float(at.get("episodes") or 0))
            k = round(float(at["success_rate"]) * n)
            lo, hi = wilson_interval(k, n)
            lines.append(
                "| evaluation at this step (by the trainer) | success "
                f"**{float(at['success_rate']):.2f}** ({k}/{n}, 95% Wilson {lo:.0%}–{hi:.0%}), "
                f"mean return {_fmt(at.get('return_mean'))}, mean length "
                f"{_fmt(at.get('length_mean'), 1)} |"
            )
        else:
            lines.append(
                "| evaluation at this step | none by the trainer: run `laser-train eval "
                "--checkpoint DIR --episodes 50 --seed 10000` and `laser-rollout` (over ROS 2) |"
            )
    return lines


def _evaluation_curve(evals: list[dict[str, str]]) -> list[str]:
    """The run's evaluations up to the packaged step, one table row each (95% Wilson band)."""
    lines: list[str] = []
    if evals:
        lines += [
            "| step | success | episodes | 95% Wilson | mean return |",
            "| --- | --- | --- | --- | --- |",
        ]
        for e in evals:
            n = int(float(e.get("episodes") or 0))
            lo, hi = wilson_interval(round(float(e["success_rate"]) * n), n)
            band = f"{lo:.0%}–{hi:.0%}" if lo is not None else "–"
            lines.append(
                f"| {int(float(e['step'])):,} | {float(e['success_rate']):.2f} | {n} | {band} | "
                f"{_fmt(e.get('return_mean'))} |"
            )
    else:
        lines.append("The run made no evaluations (`eval_every`).")
    return lines


def _checkpoint_rows(history: list[dict[str, Any]]) -> list[str]:
    """The table of the checkpoints the run holds: commit and training seconds of each."""
    lines = [
        "",
        "## Checkpoints the run holds",
        "",
        "| step | commit | training seconds to it (all sittings) | in its own sitting |",
        "| --- | --- | --- | --- |",
    ]
    lines += [
        f"| {h['step']:,} | `{h['git_commit']}` | {_fmt(h['train_seconds_total'], 0)} | "
        f"{_fmt(h['sitting_seconds'], 0)} |"
        for h in history
        if isinstance(h["step"], int)
    ]
    return lines


def provenance(
    run_dir: Path, ckpt: Path, meta: dict[str, Any], data_sha: str | None, compare: dict[str, Path]
) -> str:
    """``PROVENANCE.md`` of the policy folder, written from the run's own files."""
    from .checkpoint import checkpoint_to_resume
    from .policy import CHECKSUMS, CheckpointError

    step = int(meta["step"])
    evals = _read_csv(run_dir / "eval_metrics.csv", step)
    train = _read_csv(run_dir / "train_metrics.csv", step)
    last = train[-1] if train else {}
    history = _checkpoint_history(run_dir)
    try:
        is_latest = ckpt == checkpoint_to_resume(run_dir)
    except CheckpointError:  # no (or a dangling) checkpoints/latest: --step named one
        is_latest = False
    total = next((h["train_seconds_total"] for h in history if h["step"] == step), None)
    lines = _summary_lines(run_dir, ckpt, meta, data_sha, is_latest, total)
    lines += _step_rows(step, last, evals)
    lines += ["", "## Evaluation curve", ""]
    lines += _evaluation_curve(evals)
    if compare:
        lines += [
            "",
            "Compared in `learning_curve.png`: "
            + ", ".join(f"{k} (`{v}`)" for k, v in compare.items())
            + ".",
        ]
    lines += _checkpoint_rows(history)
    lines += [
        "",
        f"Every file here is listed in `{CHECKSUMS}` (`sha256sum -c {CHECKSUMS}`) and verified on "
        "load. No training state is shipped.",
        "",
    ]
    return "\n".join(lines)


def package(
    run_dir: str | Path,
    out: str | Path,
    *,
    step: int | None = None,
    replace: bool = False,
    compare: dict[str, str | Path] | None = None,
    label: str | None = None,
) -> Path:
    """Write the policy folder ``out`` from ``run_dir``'s latest checkpoint (or
    ``step``'s); returns ``out``."""
    from .checkpoint import checkpoint_to_resume
    from .safe_paths import refuse_output_over_source
    from .policy import (
        POLICY_SPEC,
        POLICY_WEIGHTS,
        CheckpointError,
        load_policy,
        sha256_file,
        write_checksums,
    )

    run_dir, out = Path(run_dir), Path(out)
    refuse_output_over_source(run_dir, out, "the run", inside_ok=True)
    ckpt = (
        checkpoint_to_resume(run_dir)
        if step is None
        else run_dir / "checkpoints" / f"step_{step:08d}"
    )
    if not ckpt.is_dir():
        raise CheckpointError(f"{ckpt}: no such checkpoint in {run_dir}")
    if out.exists() and not replace:
        raise FileExistsError(
            f"{out} exists; pass --replace to replace it (the new folder is complete before the "
            "old goes)"
        )
    compare = {k: Path(v) for k, v in (compare or {}).items()}
    for name, d in compare.items():
        if not (d / "eval_metrics.csv").is_file():
            raise ValueError(f"--compare {name}={d}: no eval_metrics.csv there")
    _, meta = load_policy(
        ckpt
    )  # verifies SHA256SUMS, the spec and the weights; returns the metadata
    data = Path(meta.get("config", {}).get("dataset") or "")
    # the file's own hash where it is here, else the one the trainer recorded when it
    # wrote the checkpoint
    data_sha = sha256_file(data) if str(data) and data.is_file() else meta.get("dataset_sha256")

    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.new-"))
    try:
        for name in (POLICY_WEIGHTS, POLICY_SPEC):
            shutil.copyfile(ckpt / name, tmp / name)
        steps = int(meta["step"])
        with open(tmp / "eval_metrics.csv", "w", newline="") as f:
            rows = _read_csv(run_dir / "eval_metrics.csv", steps)
            if rows:
                w = csv.DictWriter(f, list(rows[0].keys()))
                w.writeheader()
                w.writerows(rows)
        from .plots import plot_learning_curves

        name = label or meta.get("agent", "run")
        curves = {name: run_dir, **compare}
        plot_learning_curves(
            curves,
            tmp / "learning_curve.png",
            until_step={name: steps},
            title=f"{meta.get('env') or 'recordings, no simulator'}: step {steps:,} of "
            f"{run_dir.name}",
        )
        (tmp / "PROVENANCE.md").write_text(provenance(run_dir, ckpt, meta, data_sha, compare))
        write_checksums(tmp)
        load_policy(tmp)  # the folder a node will load, checked as it will be
        install_folder(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def install_folder(tmp: Path, out: Path) -> None:
    """Move the complete folder ``tmp`` to ``out``, replacing an existing ``out`` by two renames: a
    kill leaves the old folder or the new one, and at worst the old one under ``.<name>.old-*``."""
    if out.exists():
        old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.old-"))
        old.rmdir()
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(out)


def add_parser(sub) -> None:
    p = sub.add_parser(
        "package",
        help="a run's final checkpoint -> a policy folder (weights, curve, PROVENANCE.md)",
    )
    p.add_argument("run_dir")
    p.add_argument(
        "--out", required=True, help="the policy folder to write, e.g. laser_ros/policies/<name>"
    )
    p.add_argument("--step", type=int, help="package this step's checkpoint instead of the latest")
    p.add_argument(
        "--replace",
        action="store_true",
        help="replace an existing folder (after the new one is complete)",
    )
    p.add_argument(
        "--label", help="the run's name in the learning-curve legend (default: its agent)"
    )
    p.add_argument(
        "--compare",
        action="append",
        default=[],
        metavar="LABEL=RUN_DIR",
        help="another run's evaluations in the learning curve, e.g. BC=runs/bc-task2-s0",
    )
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    compare = {}
    for item in args.compare:
        if "=" not in item:
            raise ValueError(f"--compare {item!r} is not LABEL=RUN_DIR")
        k, v = item.split("=", 1)
        compare[k] = v
    out = package(
        args.run_dir,
        args.out,
        step=args.step,
        replace=args.replace,
        compare=compare,
        label=args.label,
    )
    print(
        json.dumps({"policy": str(out), "files": sorted(p.name for p in out.iterdir())}, indent=2)
    )
    return 0
