"""`laser-train sweep` (Ray, resumable, failures recorded)
and `laser-train table` (Table 5 from the runs)."""

import csv
import io
import json
import math
import shutil
from pathlib import Path

import pytest

from laser_train.cli import main as cli
from laser_train.data.load import DatasetError
from laser_train.sweep import Progress, plan_action, sweep, write_json_atomic
from laser_train.table import (
    PAPER_AGENTS,
    PAPER_BOLD_OFF_RULE,
    PAPER_TABLE5,
    bold_flags,
    collect,
    curve,
    render,
)

from support.trainer_support import ENV, TINY, make_tiny_dataset

pytestmark = [pytest.mark.ray]

NOISY = "cube-single-noisy-singletask-task1-v0"


# ---------------------------------------------------------------------------------------------
# The table, on a hand-made sweep directory (no Ray, no training)
# ---------------------------------------------------------------------------------------------


def _fake_run(
    root: Path,
    env: str,
    agent: str,
    seed: int,
    success: float | None,
    steps: int = 1000,
    curve_rows=(),
) -> Path:
    run = root / env / agent / f"seed{seed}"
    run.mkdir(parents=True)
    if success is not None:
        (run / "eval.json").write_text(
            json.dumps({"episodes": 10, "success_rate": success, "steps": steps})
        )
    if curve_rows:
        with open(run / "eval_metrics.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step", "success_rate", "return_mean", "length_mean", "episodes"])
            for step, rate in curve_rows:
                w.writerow([step, rate, -100.0, 200.0, 10])
    return run


@pytest.fixture
def fake_sweep(tmp_path):
    root = tmp_path / "sweep"
    _fake_run(root, ENV, "laser", 0, 1.0, curve_rows=[(500, 0.6), (1000, 1.0)])
    _fake_run(root, ENV, "laser", 1, 0.8, curve_rows=[(500, 0.2), (1000, 0.8)])
    _fake_run(root, ENV, "bc", 0, 0.86)
    _fake_run(root, ENV, "bc", 1, 0.86)
    _fake_run(root, ENV, "fql", 0, 0.5)
    # an unfinished run: no eval.json, its last evaluation is the fallback (step 600)
    _fake_run(root, NOISY, "laser", 0, None, curve_rows=[(300, 0.2), (600, 0.4)])
    _fake_run(root, NOISY, "bc", 0, 0.0, steps=1000)
    _fake_run(root, NOISY, "bc", 1, None)  # no evaluation at all yet
    (root / "data").mkdir()  # not a task
    return root


def test_table_mean_std_bolding_and_fallback(fake_sweep):
    res = collect(fake_sweep)
    assert list(res.cells) == [ENV, NOISY]  # the paper's row order
    assert list(res.cells[ENV]) == ["bc", "laser", "fql"]  # the trainer's agent order
    laser = res.cells[ENV]["laser"]
    assert (
        laser.seeds == [0, 1]
        and laser.mean == pytest.approx(0.9)
        and laser.std == pytest.approx(0.1)
    )  # ddof=0
    assert res.cells[NOISY]["laser"].success == [0.4] and res.cells[NOISY]["laser"].steps == [600]
    assert res.cells[NOISY]["laser"].partial == [0]
    assert res.missing == [f"{NOISY}/bc/seed1"]

    # 95% of the best (0.9) is 0.855: 0.86 is bold, 0.5 is not; a best of 0 makes the whole row bold
    assert bold_flags({"laser": 0.9, "bc": 0.86, "fql": 0.5}) == {
        "laser": True,
        "bc": True,
        "fql": False,
    }
    assert bold_flags({"a": 0.0, "b": 0.0}) == {"a": True, "b": True}

    md = render(res, "markdown")
    assert "| task | seeds | steps | BC | LASER | FQL |" in md
    assert "| cube-single-play-task2-v0 | 1–2 | 1000 | **86±0** | **90±10** | 50 (n=1) |" in md
    assert "| cube-single-noisy-task1-v0 | 1 | 600–1000 | 0 | **40**† | – |" in md
    assert "1 run(s) without any evaluation yet" in md

    rows = list(csv.DictReader(io.StringIO(render(res, "csv", paper=True))))
    by = {(r["env"], r["agent"]): r for r in rows}
    assert (
        by[(ENV, "laser")]["success_pct_mean"] == "90.00"
        and by[(ENV, "laser")]["success_pct_std"] == "10.00"
    )
    assert by[(ENV, "fql")]["bold"] == "0" and by[(ENV, "bc")]["bold"] == "1"
    assert (
        by[(ENV, "laser")]["paper_pct_mean"] == "100.0" and by[(ENV, "bc")]["paper_pct_mean"] == ""
    )
    assert by[(NOISY, "laser")]["partial_seeds"] == "0"
    # the evaluation-noise interval pools both seeds' episodes: 18 of 20 (Wilson), not 0.9 of 2
    assert (by[(ENV, "laser")]["eval_ci95_lo"], by[(ENV, "laser")]["eval_ci95_hi"]) == (
        "69.90",
        "97.21",
    )
    assert (by[(ENV, "fql")]["eval_ci95_lo"], by[(ENV, "fql")]["eval_ci95_hi"]) == (
        "23.66",
        "76.34",
    )

    steps, mean, std, n = curve(laser)
    assert (
        steps == [500, 1000]
        and mean == pytest.approx([0.4, 0.9])
        and std == pytest.approx([0.2, 0.1])
    )
    assert n == [2, 2]


def test_table_cli_paper_columns_and_curves(fake_sweep, capsys):
    assert cli(["table", str(fake_sweep), "--paper"]) == 0
    out = capsys.readouterr().out
    assert "1,000,000 gradient steps, 3 seeds x 50 evaluation episodes" in out
    assert "Ours: 600–1000 gradient steps" in out
    assert "| task | seeds | steps | BC | LASER | LASER (paper) | FQL | FQL (paper) |" in out
    # paper's cube-single-play-task2: FQL 97±1 bold, LASER 100±0 bold; BC is not in the paper
    assert "| **90±10** | **100±0** | 50 (n=1) | **97±1** |" in out
    for env in (ENV, NOISY):
        assert (fake_sweep / f"curves_{env}.png").stat().st_size > 1000
    assert cli(["table", str(fake_sweep / "nope")]) == 2
    assert "no such directory" in capsys.readouterr().err


def test_curves_csv_has_every_evaluation_of_every_run(fake_sweep, tmp_path, capsys):
    out = tmp_path / "curves.csv"
    assert cli(["table", str(fake_sweep), "--no-curves", "--curves-csv", str(out)]) == 0
    rows = list(csv.reader(out.open()))
    assert rows[0] == ["env", "agent", "seed", "step", "success"]  # two tasks: env first
    assert rows[1:] == [
        [ENV, "laser", "0", "500", "0.6"],
        [ENV, "laser", "0", "1000", "1"],
        [ENV, "laser", "1", "500", "0.2"],
        [ENV, "laser", "1", "1000", "0.8"],
        [NOISY, "laser", "0", "300", "0.2"],
        [NOISY, "laser", "0", "600", "0.4"],
    ]
    one = tmp_path / "one"
    _fake_run(one, ENV, "fql", 1, 0.5, curve_rows=[(5000, 0.1)])
    assert cli(["table", str(one), "--no-curves", "--curves-csv", str(out)]) == 0
    assert out.read_text() == "agent,seed,step,success\nfql,1,5000,0.1\n"
    assert not (tmp_path / "curves.csv.tmp").exists()


def test_paper_table5_transcription():
    assert len(PAPER_TABLE5) == 40
    assert all(set(row) == set(PAPER_AGENTS) for row in PAPER_TABLE5.values())
    for family in ("cube-single-play", "cube-single-noisy"):
        assert all(f"{family}-singletask-task{k}-v0" in PAPER_TABLE5 for k in range(1, 6))
    c = PAPER_TABLE5["cube-double-play-singletask-task4-v0"]["laser"]
    assert (c.mean, c.std, c.bold) == (49, 12, True)
    c = PAPER_TABLE5["cube-single-noisy-singletask-task3-v0"]["dsrl"]
    assert (c.mean, c.std, c.bold) == (53, 25, False)
    # the 95% rule reproduces the printed bolding everywhere but in the 4 documented cells
    off = {}
    for env, row in PAPER_TABLE5.items():
        rule = bold_flags({a: c.mean for a, c in row.items()})
        off.update({(env, a): c.bold for a, c in row.items() if rule[a] != c.bold})
    assert off == PAPER_BOLD_OFF_RULE


# ---------------------------------------------------------------------------------------------
# Sweep planning and validation (no Ray)
# ---------------------------------------------------------------------------------------------


def test_plan_action(tmp_path):
    fresh = tmp_path / "fresh"
    assert plan_action(fresh, 100) == "fresh"  # nothing there
    (fresh / "checkpoints").mkdir(parents=True)
    (fresh / "config.json").write_text("{}")
    assert plan_action(fresh, 100) == "fresh"  # died before its first checkpoint
    interrupted = tmp_path / "interrupted" / "checkpoints"
    interrupted.mkdir(parents=True)
    (interrupted / "latest").write_text("step_00000050")
    assert plan_action(interrupted.parent, 100) == "resume"
    done = tmp_path / "done"
    done.mkdir()
    (done / "eval.json").write_text(json.dumps({"steps": 100, "success_rate": 0.5}))
    assert plan_action(done, 100) == "skip"
    assert plan_action(done, 200) == "resume"  # asked for more steps: continue it


def test_sweep_refuses_bad_arguments_before_starting(tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    with pytest.raises(ValueError, match="sets seed itself"):
        sweep(["bc"], [ENV], [0], out, sets=["seed=3"])
    with pytest.raises(ValueError, match="unknown agent"):
        sweep(["nope"], [ENV], [0], out)
    with pytest.raises(ValueError, match="unknown config field"):
        sweep(["bc"], [ENV], [0], out, sets=["nope=1"])
    with pytest.raises(DatasetError, match="dataset file not found"):
        sweep(["bc"], [ENV], [0], out, sets=[f"dataset={tmp_path / 'missing.npz'}"])
    monkeypatch.setenv(
        "HOME", str(tmp_path)
    )  # no ~/.ogbench/data: the error names the generate command
    with pytest.raises(DatasetError, match="laser-data generate cube-single-play --episodes 1000"):
        sweep(["bc"], [ENV], [0], out)
    assert not out.exists()  # nothing was started


def test_sweep_json_written_atomically_and_eta(tmp_path):
    path = tmp_path / "sweep.json"
    write_json_atomic(path, {"runs": {}})
    write_json_atomic(path, {"runs": {"a": 1}})
    assert json.loads(path.read_text()) == {"runs": {"a": 1}} and [
        p.name for p in tmp_path.iterdir()
    ] == ["sweep.json"]
    p = Progress(total=4, workers=2, stream=io.StringIO())
    runs = {
        "a": {"status": "done"},
        "b": {"status": "pending"},
        "c": {"status": "pending"},
        "d": {"status": "running", "started_unix": 0.0},
    }
    assert p.eta(runs, now=0.0) == "?"  # nothing finished yet: no estimate
    p.walls = [100.0]
    assert p.eta(runs, now=40.0) == "2m10s"  # (2 x 100 + 60 left of the running one) / 2 workers
    assert "1/4 finished (1 done, 0 skipped, 0 failed), 1 running, 2 pending" in p.line(runs)


# ---------------------------------------------------------------------------------------------
# A real sweep through a local Ray instance
# ---------------------------------------------------------------------------------------------


def _mtimes(run_dir: Path) -> dict[str, int]:
    return {
        str(p.relative_to(run_dir)): p.stat().st_mtime_ns
        for p in sorted(run_dir.rglob("*"))
        if p.is_file()
    }


# slow: a private Ray instance running real runs; the sweep's planning and tables stay fast
@pytest.mark.slow
def test_sweep_on_ray_resumes_records_failures_and_skips_finished_runs(tmp_path, capsys):
    pytest.importorskip("ray")  # the `test` extra installs it
    dataset = make_tiny_dataset(tmp_path / "data")
    out = tmp_path / "sweep"
    tiny = [*TINY, "--set", "eval_episodes=1", "--set", "save_every=10"]
    args = [
        "sweep",
        "--agents",
        "bc,laser",
        "--envs",
        ENV,
        "--seeds",
        "0,1",
        "--steps",
        "20",
        "--out",
        str(out),
        "--set",
        f"dataset={dataset}",
        *tiny,
        "--workers",
        "2",
    ]
    runs = {(a, s): out / ENV / a / f"seed{s}" for a in ("bc", "laser") for s in (0, 1)}
    # an interrupted run (checkpoint at step 10, no
    # eval.json): the sweep must resume it, not restart it
    assert (
        cli(
            [
                "train",
                "--agent",
                "bc",
                "--env",
                ENV,
                "--dataset",
                dataset,
                "--steps",
                "10",
                "--seed",
                "1",
                "--out",
                str(runs["bc", 1]),
                "--set",
                "threads=1",
                *tiny,
            ]
        )
        == 0
    )
    (runs["bc", 1] / "eval.json").unlink()
    # a run made to fail: its checkpoint pointer names a checkpoint that does not exist
    (runs["laser", 1] / "checkpoints").mkdir(parents=True)
    (runs["laser", 1] / "checkpoints" / "latest").write_text("step_00000099")
    capsys.readouterr()

    assert cli(args) == 1  # one run failed; the other three finished
    captured = capsys.readouterr()
    assert "| task | seeds | steps | BC | LASER |" in captured.out
    assert "FAILED" in captured.err and "laser-train: error:" in captured.err
    doc = json.loads((out / "sweep.json").read_text())
    rec = {(r["agent"], r["seed"]): r for r in doc["runs"].values()}
    assert [rec[k]["status"] for k in sorted(rec)] == ["done", "done", "done", "failed"]
    assert rec["bc", 1]["action"] == "resume" and rec["bc", 0]["action"] == "fresh"
    assert "step_00000099" in rec["laser", 1]["error"] and "\n" not in rec["laser", 1]["error"]
    for k in (("bc", 0), ("bc", 1), ("laser", 0)):
        assert (
            rec[k]["steps"] == 20 and 0.0 <= rec[k]["success_rate"] <= 1.0 and rec[k]["wall_s"] > 0
        )
        assert (runs[k] / "eval.json").exists() and (runs[k] / "train.log").stat().st_size > 0
    assert sorted(p.name for p in (runs["bc", 1] / "checkpoints").glob("step_*")) == [
        "step_00000010",
        "step_00000020",
    ]
    assert (out / f"curves_{ENV}.png").exists()
    before = {k: _mtimes(runs[k]) for k in (("bc", 0), ("bc", 1), ("laser", 0))}

    # the same command again, after the broken run is cleared: only that run is trained
    shutil.rmtree(runs["laser", 1])
    assert cli(args) == 0
    doc = json.loads((out / "sweep.json").read_text())
    rec = {(r["agent"], r["seed"]): r for r in doc["runs"].values()}
    assert [rec[k]["status"] for k in sorted(rec)] == ["skipped", "skipped", "skipped", "done"]
    assert {k: _mtimes(runs[k]) for k in before} == before  # nothing retrained, nothing rewritten
    assert rec["bc", 0]["wall_s"] is not None and rec["bc", 0]["success_rate"] is not None

    capsys.readouterr()
    assert cli(args) == 0  # all finished: no Ray at all
    assert "nothing to train" in capsys.readouterr().err
    assert cli(["table", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| BC | LASER |" in table and "| cube-single-play-task2-v0 | 2 | 20 |" in table
    assert not math.isnan(collect(out).cells[ENV]["laser"].mean)
