"""Fused CPU kernels for training speed: bias + tanh-GELU forward/backward in one pass.

ATen runs ``x + b``, ``gelu(approximate='tanh')``, ``gelu_backward`` and the bias-gradient sum as
separate passes over memory, and its tanh-GELU kernel is slow on this CPU (measured by
``benchmarks/bench_train.py --micro``: ~10x a plain ``tanh`` in bf16). ``bias_gelu.cpp`` does each
direction in one pass, fp32 maths, fp32 or bf16 activations. It is built on first use with
``torch.utils.cpp_extension`` (g++ and ninja; cached under ``~/.cache/torch_extensions``, about a
minute the first time) for the widest vector ISA the CPU has; where building fails, ``available()``
is False and the networks use the eager ATen path, with one warning.

Kernels: ``bias_gelu`` (actors, flows) and ``bias_gelu_ln`` (the critic's hidden layer: bias,
GELU, LayerNorm and its per-member affine in one pass). The maths is the same as eager
(``tests/test_kernels.py``: forward and every gradient against the ATen reference to float
tolerance). Under ``create_graph`` (the ``bptt`` variant's divergence) the backward runs the ATen
reference instead, so higher derivatives stay exact.

``use(True)`` turns the fused path on for the current thread (the trainer wraps each update in
it); acting (``ChunkPolicy.act``) always runs eager, so evaluation, the ROS node and the traced
fast path compute exactly the same actions.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import sys
import threading
from pathlib import Path

import torch
import torch.nn.functional as F

_state = threading.local()
_ext = None
_tried = False
_error = ""


def _isa_flags() -> list[str]:
    try:
        flags = set(open("/proc/cpuinfo").read().split())
    except OSError:
        flags = set()
    if {"avx512f", "avx512bw", "avx512vl", "avx512dq"} <= flags:
        return [
            "-DCPU_CAPABILITY=AVX512",
            "-DCPU_CAPABILITY_AVX512",
            "-mavx512f",
            "-mavx512bw",
            "-mavx512vl",
            "-mavx512dq",
            "-mfma",
        ]
    if {"avx2", "fma"} <= flags:
        return ["-DCPU_CAPABILITY=AVX2", "-DCPU_CAPABILITY_AVX2", "-mavx2", "-mfma", "-mf16c"]
    return ["-DCPU_CAPABILITY=DEFAULT", "-DCPU_CAPABILITY_DEFAULT"]


_NAME = "laser_bias_gelu"


@contextlib.contextmanager
def _build_lock(build_dir: Path):
    """Hold an OS lock (released by the kernel when its process dies, however it dies) around
    ``cpp_extension.load``. torch's own lock is a plain ``lock`` file that a process killed while it
    holds it leaves behind, and every later load then waits on it forever; under our lock no other
    loader of ours is inside ``load``, so a ``lock`` file found there is stale and is removed."""
    build_dir.mkdir(parents=True, exist_ok=True)
    with open(build_dir / "laser.flock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        stale = build_dir / "lock"
        if stale.exists():
            print(
                f"laser_train.kernels: removing {stale}, left by a process killed while it built "
                "or loaded the fused kernels",
                file=sys.stderr,
            )
            stale.unlink(missing_ok=True)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _load():
    global _ext, _tried, _error
    if _tried:
        return _ext
    _tried = True
    if os.environ.get("LASER_NO_FUSED_KERNELS"):
        _error = "disabled by LASER_NO_FUSED_KERNELS"
        return None
    try:
        from torch.utils import cpp_extension

        src = Path(__file__).with_name("bias_gelu.cpp")
        build_dir = Path(cpp_extension._get_build_directory(_NAME, verbose=False))
        # -fopenmp: ATen's at::parallel_for is a header template that runs serially unless the
        # extension itself is built with OpenMP; libgomp.so.1 resolves to the copy
        # torch already loaded
        with _build_lock(build_dir):
            _ext = cpp_extension.load(
                name=_NAME,
                sources=[str(src)],
                build_directory=str(build_dir),
                extra_cflags=["-O3", "-fopenmp", *_isa_flags()],
                extra_ldflags=["-fopenmp"],
                verbose=False,
            )
    # no compiler / ninja / headers, whatever the build raises: eager ATen path instead
    except Exception as e:  # noqa: BLE001
        _error = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        print(
            f"laser_train.kernels: fused kernels unavailable ({_error}); using eager ATen ops",
            file=sys.stderr,
        )
        _ext = None
    return _ext


def available() -> bool:
    """True if the fused kernels are built (building them on first call)."""
    return _load() is not None


def multithreaded() -> bool:
    """True if the built kernels split their rows across torch's threads (built with OpenMP)."""
    return available() and bool(_ext.openmp())


def unavailable_reason() -> str:
    _load()
    return _error


def active() -> bool:
    """Whether networks on this thread should use the fused kernels now."""
    return getattr(_state, "on", False)


@contextlib.contextmanager
def use(on: bool = True):
    """Turn the fused path on (if built) or off for the current thread inside the block."""
    prev = active()
    _state.on = bool(on) and available()
    try:
        yield _state.on
    finally:
        _state.on = prev


def _group_bias(p: torch.Tensor) -> torch.Tensor:
    """``(n,)`` stays; ``(G, n)`` -> ``(G, 1, n)`` to broadcast over an ``(G, R, n)`` input."""
    return p if p.dim() == 1 else p.unsqueeze(-2)


def reference_bias_gelu(x, b):
    """ATen ops, differentiable any number of times: ``gelu_tanh(x + b)``."""
    return F.gelu(x + _group_bias(b), approximate="tanh")


def reference_bias_gelu_ln(x, b, gamma, beta, eps: float):
    """ATen ops: ``layer_norm(gelu_tanh(x + b)) * gamma + beta`` (per-group parameters)."""
    h = F.gelu(x + _group_bias(b), approximate="tanh")
    return F.layer_norm(h, h.shape[-1:], eps=eps) * _group_bias(gamma) + _group_bias(beta)


def _double_backward(ref, inputs, needs, gy):
    """Under ``create_graph``: the same gradients through ``ref``'s ATen graph (differentiable)."""
    with torch.enable_grad():
        y = ref(*inputs)
        wrt = [t for t, n in zip(inputs, needs) if n]
        grads = iter(torch.autograd.grad(y, wrt, gy, create_graph=True))
    return tuple(next(grads) if n else None for n in needs)


class _BiasGelu(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, b):
        ctx.save_for_backward(x, b)
        return _ext.forward(x, b)

    @staticmethod
    def backward(ctx, gy):
        x, b = ctx.saved_tensors
        if torch.is_grad_enabled():
            return _double_backward(reference_bias_gelu, (x, b), ctx.needs_input_grad, gy)
        gx, gb = _ext.backward(gy, x, b, bool(ctx.needs_input_grad[1]))
        return gx, (gb if ctx.needs_input_grad[1] else None)


class _BiasGeluLN(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, b, gamma, beta, eps):
        ctx.save_for_backward(x, b, gamma, beta)
        ctx.eps = eps
        return _ext.ln_forward(x, b, gamma, beta, eps)

    @staticmethod
    def backward(ctx, gy):
        x, b, gamma, beta = ctx.saved_tensors
        if torch.is_grad_enabled():
            return (
                *_double_backward(
                    lambda *a: reference_bias_gelu_ln(*a, ctx.eps),
                    (x, b, gamma, beta),
                    ctx.needs_input_grad[:4],
                    gy,
                ),
                None,
            )
        params = any(ctx.needs_input_grad[1:4])
        gx, gb, ggamma, gbeta = _ext.ln_backward(gy, x, b, gamma, ctx.eps, params)
        n = ctx.needs_input_grad
        return (
            gx,
            (gb if n[1] else None),
            (ggamma if n[2] else None),
            (gbeta if n[3] else None),
            None,
        )


def _fusable(x: torch.Tensor, *params: torch.Tensor) -> bool:
    return (
        active()
        and x.device.type == "cpu"
        and x.dtype in (torch.float32, torch.bfloat16)
        and all(p.dtype == torch.float32 for p in params)
    )


def bias_gelu(x: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``gelu_tanh(x + b)`` with ``b`` of shape ``(n,)``, or ``(G, n)`` for ``x`` of shape
    ``(G, R, n)`` (one bias per ensemble member): fused when ``active()``
    and on CPU, else ATen ops."""
    if _fusable(x, b):
        return _BiasGelu.apply(x.contiguous(), b.contiguous())
    return reference_bias_gelu(x, b)


def bias_gelu_ln(
    x: torch.Tensor, b: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor, eps: float = 1e-6
) -> torch.Tensor:
    """``layer_norm(gelu_tanh(x + b)) * gamma + beta`` (the critic's hidden layer), parameters
    ``(n,)`` or per group ``(G, n)``: one fused pass when ``active()``, else ATen ops."""
    if _fusable(x, b, gamma, beta):
        return _BiasGeluLN.apply(
            x.contiguous(), b.contiguous(), gamma.contiguous(), beta.contiguous(), eps
        )
    return reference_bias_gelu_ln(x, b, gamma, beta, eps)
