"""Training-curve PNGs from a run directory's CSV logs (matplotlib, headless)."""

from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.ticker import FuncFormatter

# steps as "150k": full numbers run into each other on a 4-inch axis
_STEPS = FuncFormatter(lambda x, _: f"{x / 1000:g}k" if x else "0")


def _read(path: Path) -> dict[str, list[float]]:
    if not path.exists():
        return {}
    cols: dict[str, list[float]] = {}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            for k, v in row.items():
                try:
                    cols.setdefault(k, []).append(float(v))
                except (TypeError, ValueError):
                    cols.setdefault(k, []).append(float("nan"))
    return cols


def plot_run(run_dir: str | Path) -> Path:
    """Write ``RUN_DIR/training_curves.png``: every loss, and evaluation success/return."""
    run_dir = Path(run_dir)
    tr, ev = _read(run_dir / "train_metrics.csv"), _read(run_dir / "eval_metrics.csv")
    losses = [k for k in tr if k.startswith("loss/")]
    n = len(losses) + (1 if ev else 0)
    fig, axes = plt.subplots(1, max(n, 1), figsize=(4 * max(n, 1), 3.2), squeeze=False)
    for ax, k in zip(axes[0], losses):
        ax.plot(tr["step"], tr[k])
        ax.set_title(k)
        ax.set_xlabel("step")
        if k in ("loss/critic", "loss/decoder", "loss/base") and min(tr[k]) > 0:
            ax.set_yscale("log")
    if ev:
        ax = axes[0][-1]
        ax.plot(ev["step"], ev["success_rate"], "o-")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title("eval success rate")
        ax.set_xlabel("step")
    for ax in axes[0]:
        ax.xaxis.set_major_formatter(_STEPS)
    fig.tight_layout()
    out = run_dir / "training_curves.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _until(cols: dict[str, list[float]], step: int | None) -> dict[str, list[float]]:
    if step is None or not cols.get("step"):
        return cols
    keep = [i for i, s in enumerate(cols["step"]) if s <= step]
    return {k: [v[i] for i in keep] for k, v in cols.items()}


def plot_learning_curves(
    runs: dict[str, str | Path],
    out: str | Path,
    title: str = "",
    until_step: dict[str, int] | None = None,
) -> Path:
    """One figure for several runs (label -> run directory): evaluation success vs steps (with the
    95% Wilson interval of each evaluation; a run with no simulator: the held-out Q of the
    policy's chunks against the data's), the critic's mean Q and the projected fraction of
    acting latents vs steps (where logged); ``until_step[label]`` cuts that run's curves there."""
    from .stats import wilson_interval

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for label, run_dir in runs.items():
        run_dir = Path(run_dir)
        cut = (until_step or {}).get(label)
        tr, ev = (
            _until(_read(run_dir / "train_metrics.csv"), cut),
            _until(_read(run_dir / "eval_metrics.csv"), cut),
        )
        if ev:
            n = [int(e) for e in ev.get("episodes", [0] * len(ev["step"]))]
            lo_hi = [
                wilson_interval(round(r * k), k) if k else (r, r)
                for r, k in zip(ev["success_rate"], n)
            ]
            (line,) = axes[0].plot(ev["step"], ev["success_rate"], "o-", label=label)
            axes[0].fill_between(
                ev["step"],
                [a for a, _ in lo_hi],
                [b for _, b in lo_hi],
                alpha=0.15,
                color=line.get_color(),
            )
        elif tr.get("val_q_policy"):  # no simulator, no rollouts: held-out Q instead
            (line,) = axes[0].plot(tr["step"], tr["val_q_policy"], label=f"{label}: policy's")
            axes[0].plot(
                tr["step"], tr["val_q_data"], "--", color=line.get_color(), label=f"{label}: data's"
            )
        if tr.get("q_mean"):
            axes[1].plot(tr["step"], tr["q_mean"], label=label)
        if tr.get("projected_fraction"):
            axes[2].plot(tr["step"], tr["projected_fraction"], label=label)
    if any(line.get_label().endswith("policy's") for line in axes[0].get_lines()):
        axes[0].set_title("held-out Q of the policy's chunks and the data's")
    else:
        axes[0].set_ylim(-0.05, 1.05)
        axes[0].set_title("success (50 episodes, 95% Wilson band)")
    axes[1].set_title("critic mean Q (training batch)")
    axes[2].set_title("acting latents projected onto the ball")
    for ax in axes:
        ax.set_xlabel("gradient step")
        ax.xaxis.set_major_formatter(_STEPS)
        ax.grid(alpha=0.3)
    if axes[0].get_legend_handles_labels()[0]:  # a run with no evaluation yet has no success line
        axes[0].legend(loc="upper left")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
