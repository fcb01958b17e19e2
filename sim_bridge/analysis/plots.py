"""PNG plots of analysis results (matplotlib's object API with the Agg canvas: no pyplot state,
no display needed)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from .core import BagAnalyzer
from .stats import wilson_interval


def _fig(w=9.0, h=5.0, rows=1, cols=1, **kw):
    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, **kw)
    return fig, axes


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=100)
    return path


def plot_episodes(report: dict[str, Any], path: Path) -> Path:
    eps = report["episodes"]
    fig, ax = _fig(9, 5.5, 2, 1, sharex=True)
    x = np.array([e["episode"] for e in eps])
    ret = np.array([e["return"] if e["return"] is not None else np.nan for e in eps], float)
    succ = np.array([1 if e["success"] else 0 for e in eps])
    a0, a1 = ax[0, 0], ax[1, 0]
    if len(eps):
        colors = np.where(succ == 1, "tab:green", "tab:red")
        a0.bar(x, ret, color=colors)
        cum = np.cumsum(succ) / np.arange(1, len(succ) + 1)
        lo_hi = np.array(
            [
                wilson_interval(int(s), n)
                for s, n in zip(np.cumsum(succ), np.arange(1, len(succ) + 1))
            ],
            float,
        )
        a1.scatter(x, succ, c=colors, s=18, zorder=3, label="success (0/1)")
        a1.plot(x, cum, color="black", label="running success rate")
        a1.fill_between(
            x, lo_hi[:, 0], lo_hi[:, 1], color="gray", alpha=0.25, label="95% Wilson CI"
        )
        a1.legend(loc="lower right", fontsize=8)
    a0.set_ylabel("return")
    a0.set_title(f"{report['label']}: return per episode (green = success)")
    a1.set_ylim(-0.05, 1.05)
    a1.set_ylabel("success")
    a1.set_xlabel("episode")
    return _save(fig, path)


def plot_latency(report: dict[str, Any], lat_ms: np.ndarray, path: Path) -> Path:
    fig, ax = _fig(8, 4.5)
    a = ax[0, 0]
    d = report["latency"]["observation_to_action_ms"]
    if lat_ms.size:
        a.hist(lat_ms, bins=min(60, max(10, int(math.sqrt(lat_ms.size)))), color="tab:blue")
        for q, c in (("p50", "black"), ("p95", "tab:orange"), ("p99", "tab:red")):
            if d[q] is not None:
                a.axvline(d[q], color=c, ls="--", lw=1, label=f"{q} {d[q]:.2f} ms")
        a.legend(fontsize=8)
    else:
        a.text(0.5, 0.5, "no observation/action pairs", ha="center", transform=a.transAxes)
    a.set_xlabel("observation -> action chunk latency [ms] (recorder clock)")
    a.set_ylabel("chunks")
    a.set_title(f"{report['label']}: policy latency (n={d['count']})")
    return _save(fig, path)


def plot_actions(report: dict[str, Any], tr: dict[str, Any], path: Path) -> Path:
    acts = tr["actions"]
    A = acts.shape[1] if acts.ndim == 2 else 0
    rows = max(1, A)
    fig, ax = _fig(9, 1.4 + 1.3 * rows, rows, 1, sharex=True)
    steps = np.arange(1, len(acts) + 1)
    hold = np.array([s != "policy" for s in tr["source"]], bool)
    for i in range(rows):
        a = ax[i, 0]
        if A:
            a.plot(steps, acts[:, i], lw=1.2, drawstyle="steps-mid")
            for c in tr["chunk_starts"]:
                a.axvline(c + 1, color="gray", lw=0.5, alpha=0.5)
            if hold.any():
                a.fill_between(
                    steps,
                    -1.1,
                    1.1,
                    where=hold,
                    color="tab:red",
                    alpha=0.15,
                    step="mid",
                    label="timeout_hold",
                )
            a.axhline(1, color="k", lw=0.5, ls=":")
            a.axhline(-1, color="k", lw=0.5, ls=":")
            a.set_ylim(-1.1, 1.1)
            a.set_ylabel(f"a{i}")
    ax[0, 0].set_title(
        f"{report['label']}: applied actions, episode {tr['episode']} "
        "(grey lines: start of a chunk)"
    )
    if not A:
        ax[0, 0].text(0.5, 0.5, "no action traces", ha="center", transform=ax[0, 0].transAxes)
    ax[rows - 1, 0].set_xlabel("step")
    return _save(fig, path)


def plot_effector(report: dict[str, Any], tr: dict[str, Any], path: Path) -> Path:
    eff = tr["effector"]
    fig, ax = _fig(10, 4.5, 1, 2)
    a, b = ax[0, 0], ax[0, 1]
    if len(eff):
        a.plot(eff[:, 0], eff[:, 1], lw=1.2)
        a.scatter(eff[:1, 0], eff[:1, 1], color="tab:green", zorder=3, label="start")
        a.scatter(eff[-1:, 0], eff[-1:, 1], color="tab:red", zorder=3, label="end")
        a.legend(fontsize=8)
        a.set_aspect("equal", adjustable="datalim")
        t = np.arange(1, len(eff) + 1)
        for i, n in enumerate("xyz"):
            b.plot(t, eff[:, i], label=n)
        b.legend(fontsize=8)
    else:
        a.text(0.5, 0.5, "no /sim/effector data", ha="center", transform=a.transAxes)
    a.set_xlabel("x [m]")
    a.set_ylabel("y [m]")
    a.set_title(f"{report['label']}: effector, episode {tr['episode']} (top view)")
    b.set_xlabel("step")
    b.set_ylabel("position [m]")
    return _save(fig, path)


def plot_comparison(
    reports: list[dict[str, Any]], analyzers: list[BagAnalyzer], path: Path
) -> Path:
    fig, ax = _fig(11, 7.5, 2, 2)
    labels = [r["label"] for r in reports]
    x = np.arange(len(reports))
    a = ax[0, 0]
    rate = np.array(
        [r["success"]["rate"] if r["success"]["rate"] is not None else np.nan for r in reports],
        float,
    )
    lo = np.array(
        [
            r["success"]["ci95"][0] if r["success"]["ci95"][0] is not None else np.nan
            for r in reports
        ],
        float,
    )
    hi = np.array(
        [
            r["success"]["ci95"][1] if r["success"]["ci95"][1] is not None else np.nan
            for r in reports
        ],
        float,
    )
    a.bar(x, rate, color="tab:green", alpha=0.7)
    a.errorbar(
        x,
        rate,
        yerr=[np.clip(rate - lo, 0, None), np.clip(hi - rate, 0, None)],
        fmt="none",
        ecolor="black",
        capsize=5,
    )
    a.set_xticks(x, labels, rotation=15)
    a.set_ylim(0, 1.05)
    a.set_title("success rate (95% Wilson CI)")
    b = ax[0, 1]
    data = [
        [e["return"] for e in r["episodes"] if e["return"] is not None] or [np.nan] for r in reports
    ]
    b.boxplot(data, tick_labels=labels)
    b.set_title("return per episode")
    c = ax[1, 0]
    lat = [np.asarray(an.lat_ns, float) / 1e6 for an in analyzers]
    c.boxplot([v if v.size else [np.nan] for v in lat], tick_labels=labels, showfliers=False)
    c.set_title("policy latency [ms] (obs -> action chunk)")
    d = ax[1, 1]
    used = [r["chunk_usage"]["mean_actions_used"] or 0 for r in reports]
    h = [r["actions"]["horizon"]["mode"] or 0 for r in reports]
    d.bar(x - 0.2, h, width=0.4, label="chunk length", color="lightgray")
    d.bar(x + 0.2, used, width=0.4, label="actions applied (mean)", color="tab:blue")
    d.set_xticks(x, labels, rotation=15)
    d.legend(fontsize=8)
    d.set_title("chunk usage")
    fig.suptitle("comparison: " + " vs ".join(labels))
    return _save(fig, path)


def write_plots(report: dict[str, Any], an: BagAnalyzer, out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    files = [
        plot_episodes(report, out_dir / "episodes.png"),
        plot_latency(report, np.asarray(an.lat_ns, float) / 1e6, out_dir / "latency_hist.png"),
    ]
    tr = an.traces()
    ep = tr["episode"] if tr["episode"] is not None else "none"
    files.append(plot_actions(report, tr, out_dir / f"actions_ep{ep}.png"))
    files.append(plot_effector(report, tr, out_dir / f"effector_ep{ep}.png"))
    return files
