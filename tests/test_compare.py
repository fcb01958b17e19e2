"""`laser-train compare`: one CSV row per evaluation with the critic's Q at that step, the late
swing, and the clip and non-finite fractions read from the training log."""

from __future__ import annotations

import csv
import math

import pytest

from laser_train.compare import compare, parse_spec, read_curve, swing


def _run(tmp_path, name, successes, clipped=None):
    d = tmp_path / name
    d.mkdir()
    with open(d / "eval_metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step", "success_rate", "return_mean", "length_mean", "episodes"])
        for i, s in enumerate(successes, 1):
            w.writerow([i * 10_000, s, -100, 100, 50])
    if clipped is not None:
        with open(d / "train_metrics.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step", "q_mean", "clipped/rest_frac", "nonfinite/rest_frac"])
            for i in range(1, len(successes) + 1):
                w.writerow([i * 10_000, -10.0 * i, clipped, 0.0])
    return d


def test_rows_carry_the_q_at_the_evaluation_step_and_the_events(tmp_path):
    a = _run(tmp_path, "a", [0.1, 0.2, 0.3, 0.5, 0.4, 0.6], clipped=0.25)
    b = _run(tmp_path, "b", [0.0, 0.1])  # a transcribed curve: no training log
    out = tmp_path / "ab.csv"
    table = compare([f"authors:0={a}", f"paper-text:1={b}"], out, None)
    rows = list(csv.DictReader(open(out)))
    assert [r["variant"] for r in rows] == ["authors"] * 6 + ["paper-text"] * 2
    assert rows[2] == {
        "variant": "authors",
        "seed": "0",
        "step": "30000",
        "success": "0.30",
        "mean_q": "-30.0000",
    }
    assert rows[-1]["mean_q"] == ""
    assert "rest 0.250" in table and "0.0000" in table
    curve = read_curve("authors", 0, a)
    last5 = [0.2, 0.3, 0.5, 0.4, 0.6]  # mean 0.4
    assert swing(curve) == pytest.approx(math.sqrt(sum((x - 0.4) ** 2 for x in last5) / 5))
    assert math.isnan(swing(read_curve("x", 0, _run(tmp_path, "c", [0.3]))))  # one evaluation


def test_a_bad_spec_or_a_missing_run_is_one_clear_error(tmp_path):
    with pytest.raises(ValueError, match="LABEL:SEED=RUN_DIR"):
        parse_spec("authors=runs/x")
    with pytest.raises(FileNotFoundError, match="eval_metrics.csv"):
        read_curve("a", 0, tmp_path / "nothing")
