"""Evaluation curves of several runs side by side: one CSV row per evaluation, a PNG, a summary.

    laser-train compare authors:0=runs/laser-authors-s0 authors:1=runs/laser-authors-s1 \\
        paper-text:0=kept_runs/curves/laser-task2-fp32-s0 \\
        --csv docs/results/ab.csv --png docs/results/ab.png

Each argument is ``LABEL:SEED=RUN_DIR``; a run directory needs ``eval_metrics.csv`` (a run, a
snapshot or a transcribed curve) and may have ``train_metrics.csv``, from which the critic's
mean Q at the evaluation's step (``q_mean``), the fraction of steps each clip group clipped
(``clipped*_frac``) and the non-finite gradient groups (``nonfinite*_frac``) are read.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

CSV_COLUMNS = ("variant", "seed", "step", "success", "mean_q")


@dataclass
class Curve:
    label: str
    seed: int
    run: Path
    rows: list[dict] = field(default_factory=list)  # step, success, mean_q
    events: dict[str, float] = field(
        default_factory=dict
    )  # <event>_frac -> fraction of logged steps


def parse_spec(text: str) -> tuple[str, int, Path]:
    """``LABEL:SEED=RUN_DIR`` -> (label, seed, path); a one-line error otherwise."""
    try:
        name, run = text.split("=", 1)
        label, seed = name.rsplit(":", 1)
        return label, int(seed), Path(run)
    except ValueError:
        raise ValueError(
            f"{text!r}: expected LABEL:SEED=RUN_DIR, e.g. authors:0=runs/laser-authors-s0"
        ) from None


def _float(x: str) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def read_curve(label: str, seed: int, run: Path) -> Curve:
    evals = run / "eval_metrics.csv"
    if not evals.is_file():
        raise FileNotFoundError(f"{run}: no eval_metrics.csv (is it a run directory?)")
    q_at: dict[int, float] = {}
    sums: dict[str, float] = {}
    n_rows = 0
    train = run / "train_metrics.csv"
    if train.is_file():
        with open(train, newline="") as f:
            for row in csv.DictReader(f):
                step = int(float(row["step"]))
                q_at[step] = _float(row.get("q_mean", ""))
                n_rows += 1
                for k, v in row.items():
                    if k.endswith("_frac") and v not in ("", None):
                        sums[k] = sums.get(k, 0.0) + _float(v)
    curve = Curve(
        label, seed, run, events={k: v / n_rows for k, v in sums.items()} if n_rows else {}
    )
    with open(evals, newline="") as f:
        for row in csv.DictReader(f):
            step = int(float(row["step"]))
            curve.rows.append(
                {
                    "step": step,
                    "success": _float(row["success_rate"]),
                    "mean_q": q_at.get(step, math.nan),
                }
            )
    return curve


def write_csv(curves: list[Curve], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS)
        for c in curves:
            for r in c.rows:
                q = "" if math.isnan(r["mean_q"]) else f"{r['mean_q']:.4f}"
                w.writerow([c.label, c.seed, r["step"], f"{r['success']:.2f}", q])


def swing(curve: Curve, last: int = 5) -> float:
    """Population std of the last ``last`` evaluations' success (how much it swings late)."""
    xs = [r["success"] for r in curve.rows[-last:]]
    if len(xs) < 2:
        return math.nan
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / len(xs))


def summary(curves: list[Curve]) -> str:
    """A Markdown table: per run, the last step, success at each 10k, swing, clip and non-finite."""
    lines = [
        "| run | last step | success by 10k | swing (std, last 5) | clipped (fraction of steps) | "
        "non-finite |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for c in curves:
        by10k = " ".join(f"{r['success']:.2f}" for r in c.rows if r["step"] % 10_000 == 0)
        clipped = ", ".join(
            f"{k.removeprefix('clipped').strip('/').removesuffix('_frac') or 'all'} {v:.3f}"
            for k, v in sorted(c.events.items())
            if k.startswith("clipped")
        )
        bad = sum(v for k, v in c.events.items() if k.startswith("nonfinite"))
        last = c.rows[-1]["step"] if c.rows else 0
        sw = "n/a" if math.isnan(swing(c)) else f"{swing(c):.3f}"
        counted = any(k.startswith("nonfinite") for k in c.events)
        lines.append(
            f"| {c.label} s{c.seed} | {last:,} | {by10k} | {sw} | "
            f"{clipped or 'n/a'} | {f'{bad:.4f}' if counted else 'n/a'} |"
        )
    return "\n".join(lines)


def plot(curves: list[Curve], path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_s, ax_q) = plt.subplots(1, 2, figsize=(12, 4.2))
    for c in curves:
        steps = [r["step"] / 1000 for r in c.rows]
        ax_s.plot(
            steps, [r["success"] for r in c.rows], marker="o", ms=3, label=f"{c.label} s{c.seed}"
        )
        qs = [(r["step"] / 1000, r["mean_q"]) for r in c.rows if not math.isnan(r["mean_q"])]
        if qs:
            ax_q.plot(*zip(*qs), marker="o", ms=3, label=f"{c.label} s{c.seed}")
    ax_s.set(
        xlabel="gradient steps (k)",
        ylabel="success (50 episodes)",
        ylim=(-0.02, 1.02),
        title=title or "success",
    )
    ax_q.set(xlabel="gradient steps (k)", ylabel="critic mean Q (batch)", title="critic mean Q")
    for ax in (ax_s, ax_q):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def compare(specs: list[str], csv_path: Path | None, png_path: Path | None, title: str = "") -> str:
    curves = [read_curve(*parse_spec(s)) for s in specs]
    if csv_path:
        write_csv(curves, csv_path)
    if png_path:
        plot(curves, png_path, title)
    return summary(curves)
