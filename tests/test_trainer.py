"""End-to-end training on a tiny regenerated dataset:
logs, checkpoints, exact resume after SIGKILL."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from safetensors.torch import load_file

from laser_train.cli import main as train_cli

from support.trainer_support import ENV, train_args as _args

pytestmark = [pytest.mark.train]


def _weights(ckpt: Path) -> dict:
    return {
        **{f"p.{k}": v for k, v in load_file(str(ckpt / "policy.safetensors")).items()},
        **load_file(str(ckpt / "train_state.safetensors")),
    }


def test_train_writes_logs_checkpoints_and_plot(dataset, tmp_path):
    out = tmp_path / "run"
    assert train_cli(_args(dataset, out, 40, extra=["--set", "save_every=20"])) == 0
    assert sorted(p.name for p in (out / "checkpoints").iterdir() if p.is_dir()) == [
        "step_00000020",
        "step_00000040",
    ]
    assert (out / "checkpoints" / "latest").read_text() == "step_00000040"
    meta = json.loads((out / "checkpoints" / "step_00000040" / "policy.json").read_text())[
        "metadata"
    ]
    assert (
        meta["env"] == ENV
        and meta["step"] == 40
        and meta["dataset"] == dataset
        and meta["git_commit"]
    )
    rows = (out / "train_metrics.csv").read_text().splitlines()
    assert rows[0].startswith("step,it_per_s") and len(rows) == 1 + 4
    assert (out / "training_curves.png").stat().st_size > 1000
    # `laser-train plot` adds the policy folder's
    # learning curve (success, mean Q, projected latents)
    assert train_cli(["plot", str(out)]) == 0
    assert (out / "learning_curve.png").stat().st_size > 1000
    assert train_cli(["plot", str(tmp_path / "not-a-run")]) == 2
    # a second run into the same directory without --resume refuses instead of overwriting
    assert train_cli(_args(dataset, out, 40)) == 2


# slow: more trainer and evaluation runs
@pytest.mark.slow
def test_keep_every_removes_the_resume_points_between_kept_checkpoints(dataset, tmp_path):
    out = tmp_path / "run"
    assert (
        train_cli(
            _args(dataset, out, 70, extra=["--set", "save_every=10", "--set", "keep_every=30"])
        )
        == 0
    )
    kept = sorted(p.name for p in (out / "checkpoints").iterdir() if p.is_dir())
    assert kept == [
        "step_00000030",
        "step_00000060",
        "step_00000070",
    ]  # multiples of 30, and the newest
    assert (out / "checkpoints" / "latest").read_text() == "step_00000070"
    # the default keeps every checkpoint (the test above), and a negative value is refused up front
    assert train_cli(_args(dataset, tmp_path / "bad", 10, extra=["--set", "keep_every=-1"])) == 2
    assert not (tmp_path / "bad" / "checkpoints").exists()


# slow: trainer runs in subprocesses, every baseline, diagnose's rollouts; test_train_writes_...,
# test_a_snapshot_resumes_exactly_like_its_run and the resume refusals stay
@pytest.mark.slow
def test_resume_after_sigkill_matches_uninterrupted_run(dataset, tmp_path):
    steps = 600
    ref = tmp_path / "ref"
    assert train_cli(_args(dataset, ref, steps, extra=["--set", "save_every=100"])) == 0

    killed = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "laser_train.cli",
        *_args(dataset, killed, steps, extra=["--set", "save_every=100"]),
    ]
    # MKL's default path, as the in-process reference and resume: on an AMD CPU a `train` process
    # would otherwise re-execute with laser_train.mkl_path's library, whose kernels round
    # differently
    env = {**os.environ, "LASER_NO_MKL_SHIM": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    latest = killed / "checkpoints" / "latest"
    deadline = time.time() + 120
    while not latest.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    stopped_at = latest.read_text()
    assert stopped_at != f"step_{steps:08d}", (
        "the run finished before it could be killed; the test proved nothing"
    )

    assert train_cli(["train", "--out", str(killed), "--resume"]) == 0
    a, b = (
        _weights(ref / "checkpoints" / f"step_{steps:08d}"),
        _weights(killed / "checkpoints" / f"step_{steps:08d}"),
    )
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]).all(), f"{k} differs after resume from {stopped_at}"


# slow: trainer runs in subprocesses, every baseline, diagnose's rollouts; test_train_writes_...,
# test_a_snapshot_resumes_exactly_like_its_run and the resume refusals stay
@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_at_a_step_with_a_checkpoint_and_resume_is_exact(dataset, tmp_path, signum):
    """SIGTERM/SIGINT mid-run: a checkpoint of the step under way (not the last periodic one), exit
    128+signal, and the resumed run ends bit for bit where an uninterrupted one does."""
    steps = 600
    ref = tmp_path / "ref"
    assert train_cli(_args(dataset, ref, steps)) == 0
    out = tmp_path / "stopped"
    cmd = [
        sys.executable,
        "-m",
        "laser_train.cli",
        *_args(dataset, out, steps, extra=["--set", "save_every=100000"]),
    ]
    env = {
        **os.environ,
        "LASER_NO_MKL_SHIM": "1",
    }  # the reference's MKL path (see the SIGKILL test)
    proc = subprocess.Popen(
        cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env
    )
    log = out / "train_metrics.csv"
    deadline = time.time() + 120
    while (
        (not log.exists() or len(log.read_text().splitlines()) < 3)
        and proc.poll() is None
        and time.time() < deadline
    ):
        time.sleep(0.005)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err
    stopped_at = (out / "checkpoints" / "latest").read_text()
    step = int(stopped_at.removeprefix("step_"))
    assert 20 <= step < steps, (
        f"stopped at {stopped_at}: the signal came too late to prove anything"
    )
    assert f"stopped by {signal.Signals(signum).name} at step {step}" in err and "--resume" in err
    spec = json.loads((out / "checkpoints" / stopped_at / "train_state.json").read_text())
    first_sitting = spec["metadata"]["train_seconds_total"]
    assert first_sitting > 0 and spec["step"] == step

    assert train_cli(["train", "--out", str(out), "--resume"]) == 0
    a, b = (
        _weights(ref / "checkpoints" / f"step_{steps:08d}"),
        _weights(out / "checkpoints" / f"step_{steps:08d}"),
    )
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]).all(), f"{k} differs after resume from {stopped_at}"
    final = json.loads(
        (out / "checkpoints" / f"step_{steps:08d}" / "train_state.json").read_text()
    )["metadata"]
    assert final["train_seconds_total"] > first_sitting > 0  # wall time adds up over sittings
    assert final["train_seconds_total"] - final["train_seconds"] == pytest.approx(
        first_sitting, abs=1e-6
    )


# slow: more trainer and evaluation runs
@pytest.mark.slow
def test_resume_drops_a_log_row_cut_short_by_a_kill(dataset, tmp_path):
    """A metrics row half-written when the process died (here cut inside its step field, "3" of
    "30") is dropped on resume, not kept as step 3 with empty fields; the complete rows stay. The
    same for a snapshot taken while a row is being written."""
    out = tmp_path / "run"
    assert train_cli(_args(dataset, out, 20, extra=["--set", "save_every=20"])) == 0
    log = out / "train_metrics.csv"
    whole = log.read_text()
    assert whole.splitlines()[-1].startswith("20,")
    log.write_text(whole + "3")  # the next row, cut short after one character
    assert train_cli(["train", "--out", str(out), "--resume", "--steps", "30"]) == 0
    rows = log.read_text().splitlines()
    assert [r.split(",")[0] for r in rows] == ["step", "10", "20", "30"]
    assert all(len(r.split(",")) == len(rows[0].split(",")) and ",," not in r for r in rows)
    log.write_text(log.read_text() + "4")  # only a digit of the next row's step
    assert train_cli(["snapshot", str(out), "--out", str(tmp_path / "kept")]) == 0
    assert (tmp_path / "kept" / "train_metrics.csv").read_text().splitlines() == rows


def test_resume_refuses_a_changed_algorithm(dataset, tmp_path):
    out = tmp_path / "run"
    assert train_cli(_args(dataset, out, 20)) == 0
    assert (
        train_cli(["train", "--out", str(out), "--resume", "--steps", "30", "--set", "lr=0.1"]) == 2
    )


# slow: more trainer runs; test_train_writes_logs_checkpoints_and_plot and the refusals stay
@pytest.mark.slow
def test_a_snapshot_resumes_exactly_like_its_run(dataset, tmp_path):
    """``laser-train snapshot``: only the latest checkpoint and the logs up to it, and a resume of
    the snapshot ends bit for bit where a resume of the run itself does; an existing snapshot is
    replaced only with --replace."""
    run, kept = tmp_path / "run", tmp_path / "kept" / "laser"
    assert train_cli(_args(dataset, run, 30, agent="laser", extra=["--set", "save_every=10"])) == 0
    assert train_cli(["snapshot", str(run), "--out", str(kept)]) == 0
    assert sorted(p.name for p in (kept / "checkpoints").iterdir()) == ["latest", "step_00000030"]
    info = json.loads((kept / "SNAPSHOT.json").read_text())
    assert (
        info["step"] == 30
        and info["dataset_sha256"]
        and info["continue"].endswith(f"--out {kept} --resume")
    )
    assert (kept / "train_metrics.csv").read_text() == (run / "train_metrics.csv").read_text()
    assert json.loads((kept / "config.json").read_text())["out"] == str(kept)
    assert train_cli(["snapshot", str(run), "--out", str(kept)]) == 2  # exists: refused
    assert train_cli(["snapshot", str(run), "--out", str(kept), "--replace"]) == 0

    assert train_cli(["train", "--out", str(run), "--resume", "--steps", "50"]) == 0
    assert train_cli(["train", "--out", str(kept), "--resume", "--steps", "50"]) == 0
    a, b = (
        _weights(run / "checkpoints" / "step_00000050"),
        _weights(kept / "checkpoints" / "step_00000050"),
    )
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]).all(), (
            f"{k} differs between the run and its snapshot after resuming both"
        )

    def logged(
        d,
    ):  # the metrics, without the timings (it_per_s, wall_s) that differ between sittings
        rows = [r.split(",") for r in (d / "train_metrics.csv").read_text().splitlines()]
        return [
            [v for v, name in zip(r, rows[0]) if name not in ("it_per_s", "wall_s")] for r in rows
        ]

    assert logged(kept) == logged(run) and len(logged(run)) == 1 + 5


# slow: more trainer runs; test_train_writes_logs_checkpoints_and_plot and the refusals stay
@pytest.mark.slow
def test_resume_refuses_another_dataset_file_by_its_content(dataset, tmp_path, capsys):
    """A resume checks the data's sha256 against the one the checkpoint records: an identical copy
    elsewhere is accepted, a file with one action changed is refused before any step, unless
    --accept-data-change says so, which every later checkpoint records (dataset_history)."""
    import numpy as np

    out = tmp_path / "run"
    assert train_cli(_args(dataset, out, 20, extra=["--set", "save_every=10"])) == 0
    meta = json.loads((out / "checkpoints" / "step_00000020" / "policy.json").read_text())[
        "metadata"
    ]
    src = Path(dataset)
    copy_dir, changed_dir = tmp_path / "copy", tmp_path / "changed"
    for d in (copy_dir, changed_dir):
        d.mkdir()
        for f in src.parent.glob("cube-single-play-v0*.npz"):
            (d / f.name).write_bytes(f.read_bytes())
    import hashlib

    assert meta["dataset_sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    changed = changed_dir / src.name
    with np.load(changed) as z:
        arrays = dict(z)
    arrays["actions"][0, 0] += 0.5
    np.savez(changed, **arrays)

    assert (
        train_cli(
            ["train", "--out", str(out), "--resume", "--steps", "30", "--dataset", str(changed)]
        )
        == 2
    )
    assert (out / "checkpoints" / "latest").read_text() == "step_00000020"  # nothing trained
    assert (
        train_cli(
            [
                "train",
                "--out",
                str(out),
                "--resume",
                "--steps",
                "30",
                "--dataset",
                str(copy_dir / src.name),
            ]
        )
        == 0
    )
    assert (out / "checkpoints" / "latest").read_text() == "step_00000030"
    old_sha = meta["dataset_sha256"]
    hist = json.loads((out / "checkpoints" / "step_00000030" / "train_state.json").read_text())[
        "metadata"
    ]
    assert hist["dataset_history"] == [{"sha256": old_sha, "from_step": 0}]

    # --accept-data-change goes on with the changed file and says so in every later checkpoint
    new_sha = hashlib.sha256(changed.read_bytes()).hexdigest()
    assert (
        train_cli(
            [
                "train",
                "--out",
                str(out),
                "--resume",
                "--steps",
                "40",
                "--accept-data-change",
                "--set",
                "save_every=5",
                "--dataset",
                str(changed),
            ]
        )
        == 0
    )
    for step in (35, 40):
        m = json.loads((out / "checkpoints" / f"step_{step:08d}" / "train_state.json").read_text())[
            "metadata"
        ]
        assert m["dataset_sha256"] == new_sha
        assert m["dataset_history"] == [
            {"sha256": old_sha, "from_step": 0},
            {"sha256": new_sha, "from_step": 30},
        ]
    # and a later plain resume on that file keeps the history, without another entry
    assert (
        train_cli(
            ["train", "--out", str(out), "--resume", "--steps", "45", "--dataset", str(changed)]
        )
        == 0
    )
    m = json.loads((out / "checkpoints" / "step_00000045" / "train_state.json").read_text())[
        "metadata"
    ]
    assert [h["from_step"] for h in m["dataset_history"]] == [0, 30]
    # a file of another size is refused even with the flag (the sampler's state is for 1M rows)
    cut = np.flatnonzero(arrays["terminals"])[-2] + 1  # one episode fewer
    np.savez(changed, **{k: v[:cut] for k, v in arrays.items()})
    capsys.readouterr()
    assert (
        train_cli(
            [
                "train",
                "--out",
                str(out),
                "--resume",
                "--steps",
                "50",
                "--accept-data-change",
                "--dataset",
                str(changed),
            ]
        )
        == 2
    )
    assert "size" in capsys.readouterr().err
    assert (out / "checkpoints" / "latest").read_text() == "step_00000045"


# slow: trainer runs in subprocesses, every baseline, diagnose's rollouts; test_train_writes_...,
# test_a_snapshot_resumes_exactly_like_its_run and the resume refusals stay
@pytest.mark.slow
@pytest.mark.parametrize("agent", ["fql", "reform", "ifql", "dsrl", "qam", "qam-e"])
def test_baselines_train_checkpoint_resume_and_evaluate(dataset, tmp_path, agent):
    """Each baseline goes through the same trainer, checkpoint, resume and evaluation as LASER."""
    out = tmp_path / agent
    assert train_cli(_args(dataset, out, 20, agent=agent, extra=["--set", "save_every=10"])) == 0
    assert (
        train_cli(["train", "--out", str(out), "--resume", "--dataset", dataset, "--steps", "30"])
        == 0
    )
    assert (out / "checkpoints" / "latest").read_text() == "step_00000030"
    meta = json.loads((out / "checkpoints" / "step_00000030" / "policy.json").read_text())
    assert meta["metadata"]["agent"] == agent
    assert train_cli(["eval", "--checkpoint", str(out), "--episodes", "1"]) == 0


# slow: more trainer and evaluation runs
@pytest.mark.slow
def test_diagnose_compares_q_with_monte_carlo_and_counts_failure_modes(dataset, tmp_path):
    """``laser-train diagnose`` on a barely trained LASER run: one rollout, its chunk starts scored,
    the log summarised at the checkpoint's step, and the (failed) episode classified by where the
    cube went."""
    from laser_train.diagnose import diagnose

    out = tmp_path / "run"
    assert train_cli(_args(dataset, out, 20, agent="laser", extra=["--set", "save_every=20"])) == 0
    d = diagnose(out, episodes=1, seed=7)
    assert d["step"] == 20 and d["checkpoint"].endswith("step_00000020")
    cm = d["critic_vs_monte_carlo"]
    assert cm["episodes"] == 1 and cm["success_rate"] == 0.0
    # a failed 200-step rollout: every chunk start is within `tail` of the truncation, so none
    # enters the Monte Carlo comparison; all 40 are scored against the return up to the horizon
    # instead
    assert cm["chunk_starts"] == 0
    tr = cm["truncated_rollouts"]
    assert tr["chunk_starts"] == 40 and -200.0 < tr["partial_return"] < 0.0
    assert 0.0 <= tr["fraction_q_above_partial_return"] <= 1.0
    assert tr["never_succeeding_return"] == pytest.approx(-1.0 / (1.0 - 0.995))
    assert sum(cm["failure_modes"].values()) == 1
    assert set(d["train_log"]) >= {"loss/critic", "loss/decoder"}
    # where the acting latents land: at every one of the 40 chunk-start states, beside the base flow
    lr = d["latent_radii"]
    assert lr["policy_at_rollout_states"]["states"] == 40
    d_lat = 25  # h * action_dim
    assert lr["uniform_ball_r_over_l_quantiles"]["0.5"] == pytest.approx(0.5 ** (1 / d_lat))
    for part in ("base_flow", "policy_at_rollout_states"):
        q = lr[part]["r_over_l_quantiles"]
        assert (
            0.0 <= lr[part]["outside"] <= 1.0
            and q["0.1"] <= q["0.5"] <= q["0.99"] <= lr[part]["r_over_l_max"]
        )
    pe = d["policy_extraction"]
    assert pe["states"] == 40 and pe["samples_per_state"] == 32
    # the tilt's Q is a weighted mean of the base samples': between their mean and their best
    assert pe["q_base_flow"] - 1e-4 <= pe["q_tilt_target"] <= pe["q_best_base_sample"] + 1e-4
    assert 1.0 <= pe["tilt_effective_sample_size"] <= 32.0


def test_policy_extraction_weights_base_samples_by_exp_q_over_alpha():
    """The tilt target is ``pi* ∝ p_base exp(Q/alpha)`` (eq. 13): with an analytic critic whose Q is
    the first latent coordinate, its importance-weighted Q matches the closed form of a Gaussian
    tilt to 1/alpha and not to alpha (a wrong exponent's sign or factor moves it far)."""
    import torch
    from types import SimpleNamespace
    from laser_train.diagnose import policy_extraction

    d, sigma, inv_alpha = 2, 0.25, 4.0  # small enough that the action clip to [-1, 1] is ~never hit
    # identity base flow, latent policy and decoder (with its clip); Q = the first coordinate
    agent = SimpleNamespace(
        spec=SimpleNamespace(sigma0=sigma, latent_dim=d),
        policy=SimpleNamespace(latent_ode=lambda w, s: w),
        base_ode=lambda w: w,
        alpha=1.0 / inv_alpha,
        latent_q=lambda w, s: (w[:, 0].clamp(-1.0, 1.0), None),
    )
    pe = policy_extraction(agent, torch.zeros(400, 1), samples=4000, seed=0)
    # N(0, sigma^2) tilted by exp(x / alpha) is N(sigma^2 / alpha, sigma^2): E[Q] = 0.25
    assert pe["q_tilt_target"] == pytest.approx(sigma**2 * inv_alpha, abs=0.01)
    assert pe["q_base_flow"] == pytest.approx(0.0, abs=0.01)
    assert pe["q_latent_policy"] == pytest.approx(0.0, abs=0.01)


def test_radius_summary_measures_radii_relative_to_the_ball():
    """The fraction outside counts only |z| > l (a latent on the sphere needs no projection), and
    the radii are |z| / l: a wrong norm (squared), a wrong scale or >= would each change these
    numbers."""
    import torch
    from laser_train.diagnose import radius_summary

    z = torch.zeros(4, 3)
    z[0, 0], z[1, 1], z[2, 2], z[3, 0] = (
        1.0,
        2.0,
        2.0 + 1e-3,
        4.0,
    )  # radii 0.5, 1, 1.0005, 2 of l = 2
    r = radius_summary(z, 2.0)
    assert r["outside"] == 0.5
    assert r["r_over_l_max"] == pytest.approx(2.0)
    assert r["r_over_l_quantiles"]["0.5"] == pytest.approx(1.00025)


# slow: trainer runs in subprocesses, every baseline, diagnose's rollouts; test_train_writes_...,
# test_a_snapshot_resumes_exactly_like_its_run and the resume refusals stay
@pytest.mark.slow
def test_diagnose_scores_the_very_rollouts_evaluate_runs(dataset, tmp_path):
    """Both go through ``evaluate.run_episode`` (diagnose through its hooks): with the same seeds,
    diagnose's episodes end where evaluation's do, and every chunk start of them is scored once."""
    from laser_train.diagnose import critic_vs_monte_carlo, load_agent
    from laser_train.evaluate import evaluate

    out = tmp_path / "run"
    assert train_cli(_args(dataset, out, 20, agent="laser", extra=["--set", "save_every=20"])) == 0
    agent, _, _ = load_agent(out)
    ev = evaluate(agent.cfg.env, agent.policy, 2, seed=11)
    cm = critic_vs_monte_carlo(agent, 2, 11)
    assert cm["failure_modes"] == ev["failure_modes"] and cm["success_rate"] == ev["success_rate"]
    h = agent.spec.horizon
    starts = sum(-(-e["length"] // h) for e in ev["per_episode"])  # ceil(length / h) chunks each
    assert cm["chunk_starts"] + cm.get("truncated_rollouts", {}).get("chunk_starts", 0) == starts


# slow: trainer runs in subprocesses, every baseline, diagnose's rollouts; test_train_writes_...,
# test_a_snapshot_resumes_exactly_like_its_run and the resume refusals stay
@pytest.mark.slow
def test_critic_ranking_branches_candidates_from_the_policys_states(dataset, tmp_path):
    from laser_train.diagnose import critic_ranking, load_agent

    out = tmp_path / "run"
    assert train_cli(_args(dataset, out, 20, agent="laser", extra=["--set", "save_every=20"])) == 0
    agent, _, _ = load_agent(out)
    r = critic_ranking(agent, episodes=1, seed=3, candidates=4, horizon=10, every=10)
    assert r["states"] == 4  # chunk starts 0, 10, 20, 30 of a 40-chunk episode
    assert 0 <= r["states_where_returns_differ"] <= 4
    if r["states_where_returns_differ"]:
        assert -1.0 <= r["spearman_q_vs_return"] <= 1.0
        assert r["miss_of_argmax_q_from_best"] >= 0.0  # the best candidate is at least argmax Q's


def test_the_files_a_run_writes_for_people_hold_no_absolute_paths(dataset, tmp_path, monkeypatch):
    """config.json and dataset.json get committed (kept_runs/): under the working directory they
    record paths relative to it, not this machine's absolute ones; the checkpoint, which a
    resume reads, keeps the path the process used."""
    import shutil

    work = tmp_path / "repo"
    (work / "data").mkdir(parents=True)
    shutil.copy(dataset, work / "data" / "d.npz")
    monkeypatch.chdir(work)
    run = work / "runs" / "r"
    assert train_cli(_args(str(work / "data" / "d.npz"), run, 10)) == 0
    assert json.loads((run / "dataset.json").read_text())["path"] == "data/d.npz"
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["dataset"] == "data/d.npz" and cfg["out"] == "runs/r"
    assert str(work) not in (run / "config.json").read_text()
    assert train_cli(["train", "--out", str(run), "--resume", "--steps", "20"]) == 0
