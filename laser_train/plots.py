"""Training-curve PNGs from a run directory's CSV logs (matplotlib, headless)."""
from __future__ import annotations

import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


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
    fig.tight_layout()
    out = run_dir / "training_curves.png"
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
