"""MKL's vectorised path on AMD CPUs (laser_train.mkl_path): when a training process re-executes
with the preloaded library, that the library is what MKL asks for, that the maths is unchanged,
and that a real ``laser-train train`` process on an AMD CPU ends up with it (and without it when
opted out)."""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from laser_train import mkl_path

from support.trainer_support import make_tiny_dataset, train_args

pytestmark = [pytest.mark.build]

needs_cc = pytest.mark.skipif(
    shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler"
)
on_amd = pytest.mark.skipif(mkl_path.cpu_vendor() != "AuthenticAMD", reason="not an AMD CPU")


def test_vendor_is_read_from_cpuinfo():
    text = (
        "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\n"
        "processor\t: 1\nvendor_id\t: X\n"
    )
    assert mkl_path.cpu_vendor(text) == "AuthenticAMD"
    assert mkl_path.cpu_vendor("processor : 0\nflags : avx2\n") == ""


@pytest.mark.parametrize(
    "vendor, env, expected",
    [
        ("AuthenticAMD", {}, True),
        ("GenuineIntel", {}, False),  # MKL already takes its fast path there
        ("", {}, False),  # unknown: leave the process alone
        ("AuthenticAMD", {"LASER_NO_MKL_SHIM": "1"}, False),  # opted out
        ("AuthenticAMD", {"LASER_NO_MKL_SHIM": "0"}, True),  # '0' is not an opt-out
        ("AuthenticAMD", {"LASER_MKL_SHIM_TRIED": "1"}, False),  # re-executes at most once
    ],
)
def test_reexec_only_on_amd_once_and_not_when_opted_out(vendor, env, expected):
    assert mkl_path.should_reexec(vendor, env) is expected


def test_preload_env_puts_the_library_first_and_keeps_the_rest():
    env = mkl_path.preload_env(Path("/x/lib.so"), {"LD_PRELOAD": "/other.so", "PATH": "/bin"})
    assert env["LD_PRELOAD"] == "/x/lib.so:/other.so" and env["PATH"] == "/bin"
    assert env["LASER_MKL_SHIM_TRIED"] == "1"
    assert mkl_path.preload_env(Path("/x/lib.so"), {})["LD_PRELOAD"] == "/x/lib.so"


@needs_cc
def test_built_library_answers_mkls_question_and_is_cached(tmp_path):
    lib = mkl_path.build_shim(tmp_path)
    assert ctypes.CDLL(str(lib)).mkl_serv_intel_cpu_true() == 1
    stamp = lib.stat().st_mtime_ns
    assert mkl_path.build_shim(tmp_path) == lib and lib.stat().st_mtime_ns == stamp  # not rebuilt
    assert [p.name for p in tmp_path.iterdir()] == [lib.name]  # no temporary left


# slow: subprocesses that import torch and train; the MKL switch logic: the other test_mkl_path
@pytest.mark.slow
@needs_cc
def test_matmuls_with_the_library_preloaded_compute_the_same_values(tmp_path):
    """Only the kernels change: an MLP-sized fp32 matmul (and a batched one, as the critic ensemble)
    agrees with MKL's default path to float rounding, and the child really has the library
    mapped."""
    lib = mkl_path.build_shim(tmp_path)
    code = (
        "import sys, torch, numpy as np\n"
        "torch.set_num_threads(1); g = torch.Generator().manual_seed(0)\n"
        "a, b = torch.randn(256, 53, generator=g), torch.randn(53, 256, generator=g)\n"
        "x, y = torch.randn(8, 256, 256, generator=g), torch.randn(8, 256, 256, generator=g)\n"
        "np.savez(sys.argv[1], mm=(a @ b).numpy(), bmm=torch.bmm(x, y).numpy())\n"
        "from laser_train import mkl_path; print(mkl_path.loaded())\n"
    )
    env_default = {k: v for k, v in os.environ.items() if k != "LD_PRELOAD"}
    out = {}
    for name, env in (("default", env_default), ("shim", mkl_path.preload_env(lib, env_default))):
        r = subprocess.run(
            [sys.executable, "-c", code, str(tmp_path / f"{name}.npz")],
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr
        out[name] = (np.load(tmp_path / f"{name}.npz"), r.stdout.split()[-1])
    assert out["default"][1] == "False" and out["shim"][1] == "True"
    for k in ("mm", "bmm"):
        ref, got = out["default"][0][k], out["shim"][0][k]
        assert np.allclose(got, ref, rtol=1e-5, atol=1e-4), (k, np.abs(got - ref).max())


# slow: subprocesses that import torch and train; the MKL switch logic: the other test_mkl_path
@pytest.mark.slow
@needs_cc
@on_amd
def test_a_training_process_on_amd_runs_with_the_library_unless_opted_out(tmp_path):
    """``python -m laser_train.cli train`` re-executes itself once (same pid, same arguments) and
    says so on its start-up line; ``LASER_NO_MKL_SHIM=1`` keeps MKL's default path, also said."""
    dataset = make_tiny_dataset(tmp_path / "data")
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "LASER_MKL_SHIM_TRIED")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "cache")
    lines = {}
    for name, extra in (("shim", {}), ("opted_out", {"LASER_NO_MKL_SHIM": "1"})):
        r = subprocess.run(
            [sys.executable, "-m", "laser_train.cli", *train_args(dataset, tmp_path / name, 3)],
            env={**env, **extra},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert r.returncode == 0, r.stderr
        lines[name] = next(line for line in r.stderr.splitlines() if "thread(s), precision" in line)
        assert (tmp_path / name / "checkpoints" / "latest").exists()
    assert "MKL vectorised path" in lines["shim"], lines
    assert (
        "MKL default path" in lines["opted_out"] and "LASER_NO_MKL_SHIM set" in lines["opted_out"]
    ), lines
    assert list((tmp_path / "cache" / "laser_train").glob("laser_mkl_intel_path-*.so"))


def test_acting_commands_never_reexecute(monkeypatch):
    """eval / rollouts keep MKL's default path (they must agree with the ROS node episode for
    episode): ``main`` calls the re-exec only for the training commands."""
    from laser_train import cli

    calls = []
    monkeypatch.setattr(mkl_path, "reexec_for_training", lambda prog: calls.append(prog))
    monkeypatch.setattr(sys, "argv", ["laser-train", "eval", "--help"])
    with pytest.raises(SystemExit):
        cli.main()
    assert calls == []
    monkeypatch.setattr(sys, "argv", ["laser-train", "train", "--help"])
    with pytest.raises(SystemExit):
        cli.main()
    assert calls == ["laser-train"]
    assert set(cli.TRAINING_COMMANDS) == {"train", "sweep"}


def test_a_refused_exec_warns_once_and_the_process_carries_on(monkeypatch, tmp_path, capsys):
    """``os.execve`` failing (a noexec mount, a sandbox)
    must not stop training: one warning, return."""
    lib = tmp_path / "lib.so"
    lib.write_text("")
    monkeypatch.setattr(mkl_path, "cpu_vendor", lambda cpuinfo=None: "AuthenticAMD")
    monkeypatch.setattr(mkl_path, "loaded", lambda: False)
    monkeypatch.setattr(mkl_path, "build_shim", lambda cache_dir=None: lib)
    monkeypatch.delenv("LASER_NO_MKL_SHIM", raising=False)
    monkeypatch.delenv("LASER_MKL_SHIM_TRIED", raising=False)

    def refuse(*a):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "execve", refuse)
    mkl_path.reexec_for_training("laser-train")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "could not re-execute" in err[0] and "Permission denied" in err[0]


def test_a_library_that_cannot_be_built_warns_once_and_the_process_carries_on(monkeypatch, capsys):
    monkeypatch.setattr(mkl_path, "cpu_vendor", lambda cpuinfo=None: "AuthenticAMD")
    monkeypatch.setattr(mkl_path, "loaded", lambda: False)
    monkeypatch.delenv("LASER_NO_MKL_SHIM", raising=False)
    monkeypatch.delenv("LASER_MKL_SHIM_TRIED", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)  # no compiler anywhere
    monkeypatch.setenv("XDG_CACHE_HOME", "/nonexistent-cache-for-test")
    monkeypatch.setattr(os, "execve", lambda *a: pytest.fail("must not exec without the library"))
    mkl_path.reexec_for_training("laser-train")
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unavailable (no C compiler" in err[0], err
