"""MKL's vectorised code path on AMD processors, for training runs.

torch's CPU wheels do their fp32 matmuls in Intel MKL, and MKL chooses its kernels by the CPU's
*vendor*: on an AMD processor it takes a slower generic path even where the CPU has AVX2 and FMA.
MKL asks one internal function, ``mkl_serv_intel_cpu_true``, whether it runs on an Intel CPU; a
one-line shared library that defines it to return 1, preloaded (``LD_PRELOAD``), makes MKL pick its
kernels by the CPU's instruction set instead. PyTorch's release engineers give this very workaround
for AMD CPUs (pytorch/builder#1245); the environment variables that once did it
(``MKL_DEBUG_CPU_TYPE=5``, ``MKL_ENABLE_INSTRUCTIONS``) no longer have any effect (measured here).

Measured on an AMD EPYC (AVX2/FMA, no AVX-512), 2 threads, fp32 + fused kernels, nothing else
running, each setting in its own process, twice, interleaved (``python benchmarks/bench_train.py
--mkl-compare``): LASER ``cpu`` preset 6.14 / 6.29 -> 7.66 / 7.30 it/s (1.20x), ``paper`` preset
1.46 / 1.46 -> 1.84 / 1.67 it/s (1.20x); BC 1.22-1.28x. A plain 256x256x256 fp32 matmul on one
thread: ~65 -> ~85 GFLOP/s.

Where it applies, and why only there:

* ``laser-train train`` and ``laser-train sweep`` re-execute themselves once with the library
  preloaded on an AMD CPU (``reexec_for_training``); ``LASER_NO_MKL_SHIM=1`` turns it off.
* Everything that *acts* (``laser-train eval``, ``laser-rollout``, the policy node, ``make demo``)
  keeps MKL's default path: the two paths round differently (measured: 1843 of 4100 action values
  of the shipped policy differ, by at most 9e-6), a MuJoCo rollout amplifies that, and the
  in-process evaluation and the rollout over ROS 2 must agree episode for episode. So the
  evaluations a training run makes *during* training (its learning curve) may differ from a later
  ``laser-train eval`` of the same checkpoint by rounding; a shipped policy's numbers come from the
  latter. The maths is the same either way.
* The library is compiled from ``SHIM_SOURCE`` with the system C compiler into
  ``~/.cache/laser_train/`` on first use; without a compiler the run goes on on MKL's default path
  with one warning. On an Intel CPU, or with a torch without MKL, nothing happens.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

SHIM_SOURCE = "int mkl_serv_intel_cpu_true(void) { return 1; }\n"
SHIM_STEM = "laser_mkl_intel_path"
OPT_OUT = "LASER_NO_MKL_SHIM"  # set (to anything but '' or '0') to keep MKL's default path
_GUARD = "LASER_MKL_SHIM_TRIED"  # set before the re-exec: a process re-executes at most once


def cpu_vendor(cpuinfo: str | None = None) -> str:
    """``vendor_id`` of the first CPU in ``/proc/cpuinfo`` (``AuthenticAMD``,
    ``GenuineIntel``), or ''."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return ""
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "vendor_id":
            return value.strip()
    return ""


def _opted_out(env) -> bool:
    return env.get(OPT_OUT, "") not in ("", "0")


def should_reexec(vendor: str, env) -> bool:
    """Re-execute with the library preloaded: an AMD CPU, not opted out, not tried already."""
    return vendor == "AuthenticAMD" and not _opted_out(env) and not env.get(_GUARD)


def loaded() -> bool:
    """True if this process has the library mapped (so MKL takes its vectorised path)."""
    try:
        return SHIM_STEM in Path("/proc/self/maps").read_text()
    except OSError:
        return False


def describe() -> str:
    """One phrase for the start-up line: which MKL path this process's matmuls take."""
    if loaded():
        return "MKL vectorised path (AMD CPU, preloaded shim)"
    if cpu_vendor() == "AuthenticAMD":
        why = f"{OPT_OUT} set" if _opted_out(os.environ) else "shim not loaded"
        return f"MKL default path on this AMD CPU ({why}: matmuls ~1.3x slower)"
    return ""


def build_shim(cache_dir: Path | None = None) -> Path:
    """Compile ``SHIM_SOURCE`` into a shared library (cached by the source's hash; written under a
    temporary name and renamed into place, so concurrent builds never see a half-written file).
    Raises ``OSError`` / ``subprocess.CalledProcessError`` where it cannot be built."""
    cache_dir = Path(
        cache_dir or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "laser_train"
    )
    digest = hashlib.sha256(SHIM_SOURCE.encode()).hexdigest()[:12]
    out = cache_dir / f"{SHIM_STEM}-{digest}.so"
    if out.exists():
        return out
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        raise OSError("no C compiler (cc/gcc) on PATH")
    cache_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
        src = Path(tmp) / "shim.c"
        src.write_text(SHIM_SOURCE)
        lib = Path(tmp) / "shim.so"
        subprocess.run(
            [cc, "-shared", "-fPIC", "-O2", "-o", str(lib), str(src)],
            check=True,
            capture_output=True,
            text=True,
            timeout=60,
        )
        os.replace(lib, out)
    return out


def preload_env(lib: Path, env) -> dict[str, str]:
    """``env`` with ``lib`` first in ``LD_PRELOAD`` and the once-only guard set."""
    env = dict(env)
    prior = env.get("LD_PRELOAD", "")
    env["LD_PRELOAD"] = f"{lib}:{prior}" if prior else str(lib)
    env[_GUARD] = "1"
    return env


def reexec_for_training(prog: str) -> None:
    """Replace this process by itself with the library preloaded where that makes MKL faster
    (``should_reexec``); otherwise, or if the library cannot be built (one warning), return.
    Call before any work: ``exec`` keeps the pid but nothing in memory."""
    if not should_reexec(cpu_vendor(), os.environ) or loaded():
        return
    try:
        lib = build_shim()
    except (OSError, subprocess.SubprocessError) as e:
        detail = (getattr(e, "stderr", "") or str(e)).strip().splitlines()
        print(
            f"{prog}: warning: MKL's vectorised path for AMD CPUs unavailable "
            f"({detail[-1] if detail else type(e).__name__}); training on MKL's default path",
            file=sys.stderr,
            flush=True,
        )
        return
    sys.stdout.flush()
    sys.stderr.flush()
    argv = [sys.executable, *sys.orig_argv[1:]]  # orig_argv keeps `-m module` where that was used
    try:
        os.execve(sys.executable, argv, preload_env(lib, os.environ))
    except OSError as e:  # exec refused (noexec mount, seccomp): carry on in this process
        print(
            f"{prog}: warning: could not re-execute with MKL's vectorised path "
            f"({e.strerror or e}); training on MKL's default path",
            file=sys.stderr,
            flush=True,
        )
