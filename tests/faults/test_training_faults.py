"""Faults of the training side: each test reproduces a defect found by trying it.

1. ``--resume`` with a dangling ``checkpoints/latest`` or no checkpoint silently started a new run;
2. bytes flipped inside ``train_state.safetensors`` resumed into a diverging run;
5. ``--steps 0`` / ``-3`` exited 0 without a checkpoint, ``batch_size=0`` surfaced as a NaN loss;
and, with them, the promise that a refused command leaves every file of the run as it was.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest

from laser_train.cli import main as train_cli

from support.trainer_support import train_args as _args

pytestmark = [pytest.mark.train]


def _snapshot(run: Path) -> dict[str, str]:
    return {
        str(p.relative_to(run)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(run.rglob("*"))
        if p.is_file() and "tb" not in p.parts
    }


@pytest.fixture(scope="module")
def finished_run(dataset, tmp_path_factory):
    run = tmp_path_factory.mktemp("runs") / "bc"
    assert train_cli(_args(dataset, run, 20, extra=["--set", "save_every=10"])) == 0
    return run


def _copy(run: Path, tmp_path: Path) -> Path:
    import shutil

    dst = tmp_path / "run"
    shutil.copytree(run, dst)
    return dst


def _error(capsys) -> str:
    err = [
        line
        for line in capsys.readouterr().err.splitlines()
        if line.startswith("laser-train: error")
    ]
    assert len(err) == 1, err
    return err[0]


# slow: more trainer runs; test_train_writes_logs_checkpoints_and_plot and the refusals stay
@pytest.mark.slow
def test_resume_with_dangling_latest_is_an_error_and_changes_nothing(
    finished_run, dataset, tmp_path, capsys
):
    run = _copy(finished_run, tmp_path)
    (run / "checkpoints" / "latest").write_text("step_00000099")
    before = _snapshot(run)
    assert (
        train_cli(["train", "--out", str(run), "--resume", "--dataset", dataset, "--steps", "40"])
        == 2
    )
    assert "names 'step_00000099', which does not exist" in _error(capsys)
    assert _snapshot(run) == before
    assert json.loads((run / "config.json").read_text())["agent"] == "bc"


def test_resume_of_a_run_without_checkpoint_is_an_error(dataset, tmp_path, capsys):
    run = tmp_path / "fresh"
    assert train_cli(["train", "--out", str(run), "--resume", "--dataset", dataset]) == 2
    assert "does not exist" in _error(capsys)
    assert not run.exists()  # nothing was started


def test_run_without_checkpoint_is_not_overwritten(finished_run, dataset, tmp_path, capsys):
    run = _copy(finished_run, tmp_path)
    import shutil

    shutil.rmtree(run / "checkpoints")  # killed before its first checkpoint: logs remain
    before = _snapshot(run)
    assert train_cli(_args(dataset, run, 20, agent="laser")) == 2
    assert "already holds a run" in _error(capsys)
    assert _snapshot(run) == before


@pytest.mark.parametrize(
    "victim", ["train_state.safetensors", "train_state.json", "policy.safetensors", "policy.json"]
)
def test_flipped_bytes_in_any_checkpoint_file_stop_the_resume(
    finished_run, dataset, tmp_path, capsys, victim
):
    run = _copy(finished_run, tmp_path)
    path = run / "checkpoints" / "step_00000020" / victim
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 64] = bytes(b ^ 0x5A for b in data[mid : mid + 64])
    path.write_bytes(bytes(data))
    before = _snapshot(run)
    assert (
        train_cli(["train", "--out", str(run), "--resume", "--dataset", dataset, "--steps", "40"])
        == 2
    )
    msg = _error(capsys)
    assert victim in msg and ("sha256 mismatch" in msg or "corrupt JSON" in msg)
    assert _snapshot(run) == before  # no new 'latest', no rewritten logs


def test_checkpoint_directory_verifies_with_sha256sum(finished_run):
    import subprocess

    ckpt = finished_run / "checkpoints" / "step_00000020"
    names = sorted(
        line.split("  ", 1)[1] for line in (ckpt / "SHA256SUMS").read_text().splitlines()
    )
    assert names == [
        "policy.json",
        "policy.safetensors",
        "train_state.json",
        "train_state.safetensors",
    ]
    assert subprocess.run(["sha256sum", "--quiet", "-c", "SHA256SUMS"], cwd=ckpt).returncode == 0


@pytest.mark.parametrize("bad", [["--steps", "0"], ["--steps", "-3"], ["--set", "batch_size=0"]])
def test_nonpositive_steps_or_batch_are_refused(dataset, tmp_path, capsys, bad):
    args = _args(dataset, tmp_path / "r", 10)
    if bad[0] == "--steps":
        args[args.index("--steps") + 1] = bad[1]
    else:
        args += bad
    assert train_cli(args) == 2
    assert "must be a positive integer" in _error(capsys)
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    "bad,words",
    [
        (["--set", "hidden_dims=0"], "'hidden_dims' must be 1 to 32 layer widths"),
        (["--set", "hidden_dims=-3"], "'hidden_dims' must be 1 to 32 layer widths"),
        (["--set", "lr=nan"], "'lr' must be finite"),
        (["--set", "lr=0"], "'lr' must be in (0, 1]"),
        (["--set", "gamma=1.5"], "'gamma' must be in (0, 1]"),
        (["--set", "tau=inf"], "'tau' must be finite"),
        (["--set", "seed=-1"], "'seed' must be in [0, 4294967295]"),
        (["--steps", "100000000000000000000"], "'steps' must be in [1, 1000000000]"),
        (["--eval-episodes", "-1"], "'eval_episodes' must be in [0, 1000000]"),
        (["--set", "sigma0_p=1"], "'sigma0_p' must be in (0, 1)"),
        (["--set", "iql_expectile=0"], "'iql_expectile' must be in (0, 1)"),
    ],
)
def test_every_bad_config_field_is_one_line_and_creates_nothing(
    dataset, tmp_path, capsys, bad, words
):
    """``hidden_dims=0`` died of a floating-point exception and left config.json behind (the
    same --out was then refused as holding a run), ``-3`` gave a traceback, ``lr=nan`` left an
    empty --out, and ``--steps 1e20`` and ``--eval-episodes -1`` were accepted."""
    args = _args(dataset, tmp_path / "r", 10)
    if bad[0].startswith("--") and bad[0] != "--set" and bad[0] in args:
        args[args.index(bad[0]) + 1] = bad[1]
    else:
        args += bad
    assert train_cli(args) == 2
    err = _error(capsys)
    assert words in err and "\n" not in err.strip()
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("victim", ["safetensors", "json"])
def test_disk_full_while_checkpointing_leaves_the_previous_checkpoint(
    finished_run, dataset, tmp_path, capsys, monkeypatch, victim
):
    """ENOSPC in the middle of writing a checkpoint (injected): the run stops with one line, the
    previous checkpoint stays ``latest`` and verifies, no temporary directory is left behind."""
    import errno

    import laser_train.checkpoint as ck
    from laser_train.checkpoint import checkpoint_to_resume
    from laser_train.policy import verify_checksums

    run = _copy(finished_run, tmp_path)

    def full(*_a, **_k):
        raise OSError(errno.ENOSPC, "No space left on device")

    if victim == "safetensors":
        monkeypatch.setattr(ck, "save_file", full)
    else:
        monkeypatch.setattr(ck, "write_checksums", full)
    assert (
        train_cli(["train", "--out", str(run), "--resume", "--dataset", dataset, "--steps", "30"])
        == 2
    )
    assert "No space left on device" in _error(capsys)
    ckpts = run / "checkpoints"
    assert (ckpts / "latest").read_text() == "step_00000020"
    assert sorted(p.name for p in ckpts.iterdir()) == ["latest", "step_00000010", "step_00000020"]
    assert verify_checksums(checkpoint_to_resume(run))


def _rewrite_saved_config(ckpt: Path, edit) -> None:
    from laser_train.policy import write_checksums

    spec = ckpt / "train_state.json"
    doc = json.loads(spec.read_text())
    edit(doc["config"])
    spec.write_text(json.dumps(doc, indent=2))
    write_checksums(ckpt)


def test_checkpoint_from_before_a_config_field_existed_resumes(
    finished_run, dataset, tmp_path, capsys
):
    """A run started before ``fql_alpha``/``qam_tau`` existed failed to resume ("checkpoint None,
    now 0.0"): a missing field ran with its default, so it must resume; a changed value must still
    not."""
    run = _copy(finished_run, tmp_path)
    ckpt = run / "checkpoints" / (run / "checkpoints" / "latest").read_text().strip()
    _rewrite_saved_config(
        ckpt, lambda c: [c.pop(k) for k in ("fql_alpha", "qam_tau", "iql_expectile")]
    )
    assert (
        train_cli(["train", "--out", str(run), "--resume", "--dataset", dataset, "--steps", "30"])
        == 0
    )
    assert (run / "checkpoints" / "step_00000030").is_dir()

    run2 = _copy(finished_run, tmp_path / "b")
    ckpt2 = run2 / "checkpoints" / (run2 / "checkpoints" / "latest").read_text().strip()
    _rewrite_saved_config(
        ckpt2, lambda c: c.pop("iql_expectile")
    )  # missing: ran with the default 0.9
    capsys.readouterr()
    assert (
        train_cli(
            [
                "train",
                "--out",
                str(run2),
                "--resume",
                "--dataset",
                dataset,
                "--steps",
                "30",
                "--set",
                "iql_expectile=0.7",
            ]
        )
        == 2
    )
    assert "different iql_expectile (checkpoint 0.9, now 0.7)" in _error(capsys)


def test_a_new_run_that_fails_before_its_first_checkpoint_leaves_nothing(tmp_path, capsys):
    """A dataset that cannot be read: the run fails after creating --out; it used to leave the
    directory (and, failing later, config.json: the same --out was then 'holding a run')."""
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    (tmp_path / "kept").mkdir()
    (tmp_path / "kept" / "notes.txt").write_text("mine")
    for out in (tmp_path / "r", tmp_path / "kept"):
        assert train_cli(_args(str(bad), out, 10)) != 0
        capsys.readouterr()
    assert not (tmp_path / "r").exists()
    assert [p.name for p in (tmp_path / "kept").iterdir()] == ["notes.txt"]  # not ours: kept


def test_a_run_being_trained_cannot_be_trained_by_a_second_process(dataset, tmp_path, capsys):
    """`laser-train train --out X --resume` started twice (two nohup lines) trained one run in
    two processes, their checkpoints and logs interleaved. The first holds a lock on the run for
    as long as it trains; the second is refused in one line and changes nothing."""
    import os
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "r"
    args = _args(dataset, run, 1_000_000, extra=["--set", "save_every=50"])
    first = subprocess.Popen(
        [sys.executable, "-m", "laser_train.cli", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        end = time.monotonic() + 240
        while not (run / "checkpoints" / "latest").is_file():
            assert first.poll() is None and time.monotonic() < end, first.stderr.read().decode()
            time.sleep(0.2)
        config, lock = (run / "config.json").read_bytes(), (run / ".train.lock").read_text()
        for second in (args + ["--resume"], _args(dataset, run, 10)):
            resume = ["train", "--out", str(run), "--resume"]
            assert train_cli(resume if "--resume" in second else second) == 2
            err = _error(capsys)
            assert "is being trained by another process" in err and f"pid {first.pid}" in err
            # the refused command wrote nothing: the first trainer's records are its own
            assert (run / "config.json").read_bytes() == config
            assert (run / ".train.lock").read_text() == lock == f"{first.pid}\n"
        assert first.poll() is None
    finally:
        first.send_signal(signal.SIGTERM)
        first.wait(120)
    # once the first has stopped, the run resumes as usual (the lock died with its process)
    step = int((run / "checkpoints" / "latest").read_text().strip().split("_")[-1])
    assert train_cli(["train", "--out", str(run), "--resume", "--steps", str(step + 20)]) == 0
