"""``laser-train table SWEEP_DIR``: the paper's Table 5 (final success rates) from a sweep's runs.

    laser-train table sweeps/cube               # markdown: tasks x agents, mean ± std over seeds
    laser-train table sweeps/cube --paper       # ... with the paper's Table 5 numbers beside ours
    laser-train table sweeps/cube --csv         # one row per (task, agent), for scripts

Reads every ``SWEEP_DIR/<env>/<agent>/seed<k>/`` (a ``laser-train sweep`` directory, or runs laid
out the same way). A run's final success rate is its ``eval.json``'s ``success_rate``; a run without
one (unfinished, or trained with ``eval_episodes=0``) falls back on the last row of its
``eval_metrics.csv``, at the step of that row (marked †; the steps column shows mixed budgets).
A cell is the mean ± std over seeds, in percent; the std is the population std (``ddof=0``, numpy's
default: the paper does not say); a cell of one seed shows its rate alone (no spread to show).
``--csv`` adds the 95% Wilson interval over the cell's episodes pooled (evaluation noise alone).
A cell is **bold** when its mean is at least 95% of the best mean of its row (Table 5's rule,
after the paper's reference [18]); ours are compared among our agents.

``--paper`` adds Table 5's numbers for the tasks and agents present: 1M gradient steps, 3 seeds x 50
evaluation episodes, bold as printed (the printed bolding departs from the stated 95% rule in 4 of
its 40 rows: ``PAPER_BOLD_OFF_RULE``). Our step budget is stated above the table.

It also writes ``SWEEP_DIR/curves_<env>.png`` per task: evaluation success vs gradient step, one
line per agent, mean over seeds with a ±std band (set ``eval_every`` for more than the final point).
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

from .config import AGENTS
from .stats import wilson_interval

PAPER_AGENTS = ("fql", "qam", "qam-e", "ifql", "dsrl", "reform", "laser")
PAPER_STEPS, PAPER_SEEDS, PAPER_EPISODES = 1_000_000, 3, 50
DISPLAY = {
    "bc": "BC",
    "laser": "LASER",
    "fql": "FQL",
    "reform": "ReFORM",
    "ifql": "IFQL",
    "dsrl": "DSRL",
    "qam": "QAM",
    "qam-e": "QAM-E",
}
BOLD_FRACTION = 0.95

# Table 5 of the paper ("Full results on 40 OGBench tasks"), row by row as printed: success rate in
# %, "mean±std" over 3 seeds x 50 episodes, columns PAPER_AGENTS (FQL QAM QAM-E IFQL DSRL ReFORM
# LASER), "*" = printed in bold. Task names without "-singletask", as in the paper.
_TABLE5_ROWS: dict[str, str] = {
    "antmaze-large-navigate-task1-v0": "64±45 96±3* 93±2* 79±13 90±3 91±2 95±1*",
    "antmaze-large-navigate-task2-v0": "31±43 60±42 94±3* 65±5 81±5 78±2 89±2*",
    "antmaze-large-navigate-task3-v0": "71±12 85±3 97±1* 85±9 94±3* 74±6 92±3*",
    "antmaze-large-navigate-task4-v0": "33±41 93±1* 91±1* 31±43 75±14 69±4 85±1",
    "antmaze-large-navigate-task5-v0": "88±6 95±1* 93±4* 83±2 91±4* 83±1 91±1*",
    "antmaze-large-explore-task1-v0": "97±1* 0±0 0±0 50±36 0±0 91±4 97±2*",
    "antmaze-large-explore-task2-v0": "97±1* 0±0 0±0 3±2 0±0 88±9 87±2",
    "antmaze-large-explore-task3-v0": "100±0* 0±0 0±0 95±1* 0±0 100±0* 98±3*",
    "antmaze-large-explore-task4-v0": "89±3* 0±0 0±0 36±13 0±0 82±9 89±2*",
    "antmaze-large-explore-task5-v0": "94±6* 0±0 0±0 47±34 0±0 93±2* 92±3*",
    "cube-single-play-task1-v0": "95±4* 94±3 95±4* 79±2 95±5 99±2* 100±0*",
    "cube-single-play-task2-v0": "97±1* 99±1* 99±2* 70±5 90±7 96±3* 100±0*",
    "cube-single-play-task3-v0": "99±1* 100±0* 99±1* 82±7 97±4* 98±3* 100±0*",
    "cube-single-play-task4-v0": "90±4 91±2 85±4 82±3 98±2* 87±2 99±1*",
    "cube-single-play-task5-v0": "81±2 89±4* 85±4 75±6 85±3 86±13 93±5*",
    "cube-single-noisy-task1-v0": "100±0* 100±0* 100±0* 1±1 93±6 100±0* 100±0*",
    "cube-single-noisy-task2-v0": "100±0* 100±0* 99±1* 7±6 92±9 100±0* 100±0*",
    "cube-single-noisy-task3-v0": "100±0* 100±0* 100±0* 85±9 53±25 100±0* 100±0*",
    "cube-single-noisy-task4-v0": "100±0* 100±0* 100±0* 0±0 91±4 100±0* 100±0*",
    "cube-single-noisy-task5-v0": "100±0* 100±0* 99±2* 0±0 91±5 100±0* 100±0*",
    "cube-double-play-task1-v0": "78±2 96±2* 97±1* 19±2 95±1* 91±7 97±1*",
    "cube-double-play-task2-v0": "52±3 83±11 83±1 15±4 63±4 83±7 89±1*",
    "cube-double-play-task3-v0": "40±6 69±11 75±6 9±7 63±17 73±7 81±7*",
    "cube-double-play-task4-v0": "7±3 21±1 20±4 1±1 17±5 22±4 49±12*",
    "cube-double-play-task5-v0": "37±10 81±10* 73±2 8±3 73±1 54±13 70±6",
    "cube-double-noisy-task1-v0": "53±17 89±4 97±2* 1±1 87±5 80±3 92±2*",
    "cube-double-noisy-task2-v0": "5±2 74±3 80±4* 0±0 79±11* 29±14 81±10*",
    "cube-double-noisy-task3-v0": "5±2 55±5 53±6 0±0 60±5* 29±3 61±12*",
    "cube-double-noisy-task4-v0": "1±1 43±13 51±2 1±1 58±18 9±2 65±5*",
    "cube-double-noisy-task5-v0": "2±3 35±4 30±4 0±0 40±11* 11±6 38±13*",
    "scene-play-task1-v0": "100±0* 100±0* 100±0* 99±1* 100±0* 100±0* 100±0*",
    "scene-play-task2-v0": "100±0* 100±0* 99±1* 3±2 100±0* 100±0* 100±0*",
    "scene-play-task3-v0": "93±5 93±5 94±3 80±4 99±1* 93±8 100±0*",
    "scene-play-task4-v0": "66±13 16±19 7±4 3±1 100±0* 60±42 58±29",
    "scene-play-task5-v0": "13±9* 0±0 0±0 0±0 0±0 0±0 0±0",
    "scene-noisy-task1-v0": "86±12 100±0* 100±0* 99±2* 100±0* 71±17 100±0*",
    "scene-noisy-task2-v0": "70±8 98±2* 98±2* 0±0 96±3* 97±4* 100±0*",
    "scene-noisy-task3-v0": "0±0 25±6 39±16 44±4 100±0* 45±27 80±27",
    "scene-noisy-task4-v0": "0±0 8±11 1±1 1±1 37±39 0±0 67±31*",
    "scene-noisy-task5-v0": "0±0* 0±0* 0±0* 0±0* 0±0* 0±0* 0±0*",
}

# Cells whose printed bolding differs from the 95% rule applied to the printed (rounded) means:
# (env, agent) -> printed bold.
PAPER_BOLD_OFF_RULE: dict[tuple[str, str], bool] = {
    ("antmaze-large-navigate-singletask-task2-v0", "laser"): True,  # 89 < 0.95 * 94
    ("antmaze-large-navigate-singletask-task3-v0", "laser"): True,  # 92 < 0.95 * 97
    ("cube-single-play-singletask-task1-v0", "dsrl"): False,  # 95 >= 0.95 * 100
    ("cube-double-noisy-singletask-task1-v0", "laser"): True,  # 92 < 0.95 * 97
}


@dataclass(frozen=True)
class PaperCell:
    mean: float  # %
    std: float  # %
    bold: bool  # as printed


def singletask_name(task: str) -> str:
    """The paper's ``cube-single-play-task1-v0`` -> OGBench's
    ``cube-single-play-singletask-task1-v0``."""
    base, rest = task.rsplit("-task", 1)
    return f"{base}-singletask-task{rest}"


def short_name(env: str) -> str:
    """OGBench's ``...-singletask-task1-v0`` -> the paper's ``...-task1-v0``."""
    return env.replace("-singletask", "")


def _parse_row(text: str) -> dict[str, PaperCell]:
    cells = text.split()
    assert len(cells) == len(PAPER_AGENTS), text
    out = {}
    for agent, c in zip(PAPER_AGENTS, cells):
        mean, std = c.rstrip("*").split("±")
        out[agent] = PaperCell(float(mean), float(std), c.endswith("*"))
    return out


PAPER_TABLE5: dict[str, dict[str, PaperCell]] = {
    singletask_name(t): _parse_row(r) for t, r in _TABLE5_ROWS.items()
}


def bold_flags(means: dict[str, float]) -> dict[str, bool]:
    """Table 5's rule: bold where the mean is at least 95% of the row's best
    (all bold if the best is 0)."""
    if not means:
        return {}
    best = max(means.values())
    return {k: m >= BOLD_FRACTION * best - 1e-12 for k, m in means.items()}


# ---------------------------------------------------------------------------------------------
# Reading a sweep directory
# ---------------------------------------------------------------------------------------------


@dataclass
class Cell:
    """One (task, agent): the final success rate of each seed's run."""

    env: str
    agent: str
    seeds: list[int] = field(default_factory=list)
    success: list[float] = field(default_factory=list)  # fractions in [0, 1]
    steps: list[int] = field(default_factory=list)
    episodes: list[int] = field(default_factory=list)
    partial: list[int] = field(
        default_factory=list
    )  # seeds read from eval_metrics.csv, not eval.json
    run_dirs: list[Path] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.success)

    @property
    def mean(self) -> float:
        return sum(self.success) / len(self.success)

    @property
    def std(self) -> float:
        m = self.mean
        return math.sqrt(sum((x - m) ** 2 for x in self.success) / len(self.success))

    def eval_interval(self) -> tuple[float | None, float | None]:
        """95% Wilson interval of the success rate over all the cell's evaluation episodes
        pooled: the evaluation noise alone (the seed-to-seed spread is ``std``)."""
        successes = sum(round(rate * n) for rate, n in zip(self.success, self.episodes))
        return wilson_interval(successes, sum(self.episodes))


@dataclass
class Results:
    root: Path
    cells: dict[str, dict[str, Cell]]  # env -> agent -> cell, in table order
    missing: list[str]  # run directories with no evaluation yet
    failed: list[str] = field(default_factory=list)  # ... of which sweep.json says they failed


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def read_eval_rows(run_dir: Path) -> list[tuple[int, float, int]]:
    """``(step, success_rate, episodes)`` of every evaluation in ``run_dir/eval_metrics.csv``."""
    rows = []
    try:
        with open(run_dir / "eval_metrics.csv", newline="") as f:
            for r in csv.DictReader(f):
                try:
                    step, rate = int(float(r["step"])), float(r["success_rate"])
                except (KeyError, TypeError, ValueError):
                    continue
                if math.isfinite(rate):
                    rows.append((step, rate, int(float(r.get("episodes") or 0))))
    except OSError:
        pass
    return rows


def run_result(run_dir: Path) -> tuple[float, int, int, bool] | None:
    """``(final success rate, step, episodes, partial)`` of one run, or
    None if it has no evaluation."""
    try:
        ev = json.loads((run_dir / "eval.json").read_text())
    except (OSError, ValueError):
        ev = None
    if isinstance(ev, dict) and _finite(ev.get("success_rate")):
        return (
            float(ev["success_rate"]),
            int(ev.get("steps") or 0),
            int(ev.get("episodes") or 0),
            False,
        )
    rows = read_eval_rows(run_dir)
    if rows:
        step, rate, episodes = rows[-1]
        return rate, step, episodes, True
    return None


def _order(items, preferred) -> list:
    index = {k: i for i, k in enumerate(preferred)}
    return sorted(items, key=lambda k: (index.get(k, len(index)), k))


def collect(sweep_dir: str | Path) -> Results:
    """Every ``<env>/<agent>/seed<k>/`` under ``sweep_dir`` with an
    evaluation; ValueError if none."""
    root = Path(sweep_dir)
    if not root.is_dir():
        raise ValueError(f"{root}: no such directory")
    cells: dict[str, dict[str, Cell]] = {}
    missing: list[str] = []
    for env_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        for agent_dir in sorted(p for p in env_dir.iterdir() if p.is_dir()):
            seed_dirs = [
                (int(m.group(1)), p)
                for p in agent_dir.iterdir()
                if p.is_dir() and (m := re.fullmatch(r"seed(\d+)", p.name))
            ]
            for seed, run_dir in sorted(seed_dirs):
                res = run_result(run_dir)
                if res is None:
                    missing.append(str(run_dir.relative_to(root)))
                    continue
                cell = cells.setdefault(env_dir.name, {}).setdefault(
                    agent_dir.name, Cell(env_dir.name, agent_dir.name)
                )
                rate, step, episodes, partial = res
                cell.seeds.append(seed)
                cell.success.append(rate)
                cell.steps.append(step)
                cell.episodes.append(episodes)
                cell.run_dirs.append(run_dir)
                if partial:
                    cell.partial.append(seed)
    if not cells:
        raise ValueError(
            f"{root}: no evaluated runs (expected {root}/<env>/<agent>/seed<k>/eval.json)"
        )
    ordered = {
        env: {a: cells[env][a] for a in _order(cells[env], AGENTS)}
        for env in _order(cells, list(PAPER_TABLE5))
    }
    try:
        runs = json.loads((root / "sweep.json").read_text()).get("runs", {})
    except (OSError, ValueError, AttributeError):
        runs = {}
    failed = [
        m for m in missing if isinstance(runs.get(m), dict) and runs[m].get("status") == "failed"
    ]
    return Results(root, ordered, [m for m in missing if m not in failed], failed)


# ---------------------------------------------------------------------------------------------
# Rendering
# ---------------------------------------------------------------------------------------------


def _span(values) -> str:
    lo, hi = min(values), max(values)
    return f"{lo}" if lo == hi else f"{lo}–{hi}"


def _pct(mean: float, std: float, n: int = 0) -> str:
    """``mean±std`` in percent; one seed has no spread, so its rate stands alone."""
    return f"{mean:.0f}" if n == 1 else f"{mean:.0f}±{std:.0f}"


def _agents(results: Results) -> list[str]:
    return _order({a for row in results.cells.values() for a in row}, AGENTS)


def render(results: Results, fmt: str = "markdown", paper: bool = False) -> str:
    """The table as ``'markdown'`` or ``'csv'`` text."""
    return (_render_csv if fmt == "csv" else _render_markdown)(results, paper)


def _render_markdown(results: Results, paper: bool) -> str:
    agents = _agents(results)
    in_paper = [a for a in agents if a in PAPER_AGENTS] if paper else []
    all_cells = [c for row in results.cells.values() for c in row.values()]
    steps = [s for c in all_cells for s in c.steps]
    seeds = [c.n for c in all_cells]
    episodes = [e for c in all_cells for e in c.episodes]
    lines = [
        "Final success rate (%), mean ± std over seeds; **bold**: at or above 95% of the best "
        "mean of the row (Table 5's rule; ours among our agents).",
        "",
        f"Ours: {_span(steps)} gradient steps, {_span(seeds)} seed(s) x {_span(episodes)} "
        "evaluation episodes.",
    ]
    if paper:
        lines.append(
            f"Paper (Table 5): {PAPER_STEPS:,} gradient steps, {PAPER_SEEDS} seeds x "
            f"{PAPER_EPISODES} evaluation episodes; bold as printed there."
        )
    lines.append("")
    header = ["task", "seeds", "steps"]
    for a in agents:
        header.append(DISPLAY.get(a, a))
        if a in in_paper:
            header.append(f"{DISPLAY.get(a, a)} (paper)")
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    footnote = False
    for env, row in results.cells.items():
        bold = bold_flags({a: c.mean for a, c in row.items()})
        n_max = max(c.n for c in row.values())
        out = [
            short_name(env),
            _span([c.n for c in row.values()]),
            _span([s for c in row.values() for s in c.steps]),
        ]
        for a in agents:
            c = row.get(a)
            if c is None:
                text = "–"
            else:
                text = _pct(100 * c.mean, 100 * c.std, c.n)
                text = f"**{text}**" if bold[a] else text
                if c.partial:
                    text += "†"
                    footnote = True
                if c.n != n_max:
                    text += f" (n={c.n})"
            out.append(text)
            if a in in_paper:
                p = PAPER_TABLE5.get(env, {}).get(a)
                out.append(
                    "–"
                    if p is None
                    else (f"**{_pct(p.mean, p.std)}**" if p.bold else _pct(p.mean, p.std))
                )
        lines.append("| " + " | ".join(out) + " |")
    if footnote:
        lines += [
            "",
            "† some seeds have no final evaluation yet: the last row of their eval_metrics.csv.",
        ]
    for runs, what in (
        (results.failed, "failed (errors in sweep.json)"),
        (results.missing, "without any evaluation yet"),
    ):
        if runs:
            shown = ", ".join(runs[:5]) + (" ..." if len(runs) > 5 else "")
            lines += ["", f"{len(runs)} run(s) {what}: {shown}"]
    return "\n".join(lines)


def _render_csv(results: Results, paper: bool) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    cols = [
        "task",
        "env",
        "agent",
        "seeds",
        "steps",
        "episodes",
        "success_pct_mean",
        "success_pct_std",
        "bold",
        "partial_seeds",
        "eval_ci95_lo",
        "eval_ci95_hi",
    ]
    if paper:
        cols += [
            "paper_pct_mean",
            "paper_pct_std",
            "paper_bold",
            "paper_steps",
            "paper_seeds",
            "paper_episodes",
        ]
    w.writerow(cols)
    for env, row in results.cells.items():
        bold = bold_flags({a: c.mean for a, c in row.items()})
        for a, c in row.items():
            values = [
                short_name(env),
                env,
                a,
                c.n,
                ";".join(map(str, sorted(set(c.steps)))),
                ";".join(map(str, sorted(set(c.episodes)))),
                f"{100 * c.mean:.2f}",
                f"{100 * c.std:.2f}",
                int(bold[a]),
                ";".join(map(str, c.partial)),
                *(("" if x is None else f"{100 * x:.2f}") for x in c.eval_interval()),
            ]
            if paper:
                p = PAPER_TABLE5.get(env, {}).get(a)
                values += (
                    ["", "", "", "", "", ""]
                    if p is None
                    else [p.mean, p.std, int(p.bold), PAPER_STEPS, PAPER_SEEDS, PAPER_EPISODES]
                )
            w.writerow(values)
    return buf.getvalue()


# ---------------------------------------------------------------------------------------------
# Training curves
# ---------------------------------------------------------------------------------------------


def curve(cell: Cell) -> tuple[list[int], list[float], list[float], list[int]]:
    """``(steps, mean, std, n)`` of the evaluation success (fractions) over the cell's seeds, at
    every step any seed evaluated (mean and std over the seeds that did)."""
    by_step: dict[int, list[float]] = {}
    for run_dir in cell.run_dirs:
        for step, rate, _ in read_eval_rows(run_dir):
            by_step.setdefault(step, []).append(rate)
    steps = sorted(by_step)
    means = [sum(by_step[s]) / len(by_step[s]) for s in steps]
    stds = [
        math.sqrt(sum((x - m) ** 2 for x in by_step[s]) / len(by_step[s]))
        for s, m in zip(steps, means)
    ]
    return steps, means, stds, [len(by_step[s]) for s in steps]


def write_curves(sweep_dir: str | Path, results: Results | None = None) -> list[Path]:
    """``SWEEP_DIR/curves_<env>.png`` per task: success (%) vs step per
    agent, mean ± std over seeds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = results or collect(sweep_dir)
    paths = []
    for env, row in results.cells.items():
        fig, ax = plt.subplots(figsize=(6, 3.8))
        for agent, cell in row.items():
            steps, mean, std, _ = curve(cell)
            if not steps:
                continue
            (line,) = ax.plot(
                steps,
                [100 * m for m in mean],
                "o-",
                ms=3,
                label=f"{DISPLAY.get(agent, agent)} (n={cell.n})",
            )
            ax.fill_between(
                steps,
                [max(0.0, 100 * (m - s)) for m, s in zip(mean, std)],
                [min(100.0, 100 * (m + s)) for m, s in zip(mean, std)],
                color=line.get_color(),
                alpha=0.2,
            )
        ax.set_ylim(-3, 103)
        ax.set_xlabel("gradient step")
        ax.set_ylabel("success rate (%)")
        ax.set_title(f"{short_name(env)}: mean ± std over seeds", fontsize=10)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        fig.tight_layout()
        path = Path(sweep_dir) / f"curves_{env}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------


def curve_rows(results: Results) -> str:
    """Every evaluation of every run, one CSV row each: ``agent,seed,step,success`` (an ``env``
    column first when the sweep holds more than one task), in table order, seeds and steps
    ascending. Unfinished runs give the rows they have."""
    multi = len(results.cells) > 1
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow((["env"] if multi else []) + ["agent", "seed", "step", "success"])
    for env, agents in results.cells.items():
        for agent, cell in agents.items():
            for seed, run_dir in sorted(zip(cell.seeds, cell.run_dirs)):
                for step, rate, _ in sorted(read_eval_rows(run_dir)):
                    w.writerow(([env] if multi else []) + [agent, seed, step, f"{rate:.4g}"])
    return out.getvalue()


def _write_new(path: str, text: str) -> None:
    """Write ``path`` under a temporary name and rename it into place (never half a file)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def _cmd(args: argparse.Namespace) -> int:
    results = collect(args.sweep_dir)
    if args.curves_csv:
        _write_new(args.curves_csv, curve_rows(results))
        print(f"[table] wrote {args.curves_csv}", file=sys.stderr)
    if not args.no_curves:
        for path in write_curves(args.sweep_dir, results):
            print(f"[table] wrote {path}", file=sys.stderr)
    print(
        render(results, "csv" if args.csv else "markdown", paper=args.paper),
        end="" if args.csv else "\n",
    )
    return 0


def add_parser(sub) -> None:
    """Register ``laser-train table`` on the CLI's subparsers."""
    t = sub.add_parser(
        "table",
        help="Table 5 from a sweep: success mean ± std over seeds, paper's numbers beside",
        description=__doc__.replace("``", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    t.add_argument("sweep_dir", help="a laser-train sweep --out directory (<env>/<agent>/seed<k>/)")
    fmt = t.add_mutually_exclusive_group()
    fmt.add_argument("--markdown", action="store_true", help="markdown table (the default)")
    fmt.add_argument("--csv", action="store_true", help="CSV, one row per (task, agent)")
    t.add_argument(
        "--paper",
        action="store_true",
        help="the paper's Table 5 numbers beside ours (1M steps, 3 seeds x 50 episodes)",
    )
    t.add_argument(
        "--no-curves", action="store_true", help="do not write SWEEP_DIR/curves_<env>.png"
    )
    t.add_argument(
        "--curves-csv",
        metavar="FILE",
        help="also write every evaluation of every run to FILE: agent,seed,step,success "
        "(env first when the sweep has several tasks)",
    )
    t.set_defaults(func=_cmd)
