"""The fused CPU kernels (laser_train.kernels) compute exactly the eager networks' maths.

Each check fails on a plausible kernel bug: a wrong GELU constant or derivative term, the bias
added per row instead of per member, LayerNorm's mean/xhat terms dropped from the backward, a
bias gradient summed over the wrong axis, a missing double-backward path.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from laser_train import kernels
from laser_train.networks import Critic, MLP, VelocityField

pytestmark = [
    pytest.mark.skipif(
        not kernels.available(), reason=f'fused kernels not built: {kernels.unavailable_reason()}'
    ),
    pytest.mark.build,
]


def _grads(fn, x, params, gy):
    y = fn(x, *params)
    return (y, *torch.autograd.grad(y, (x, *params), gy))


def _rel(a, b):
    return ((a.double() - b.double()).abs().max() / b.double().abs().max().clamp_min(1e-12)).item()


@pytest.mark.parametrize("grouped", [False, True])
@pytest.mark.parametrize("with_ln", [False, True])
def test_fused_layer_matches_aten_fp32(grouped, with_ln):
    g = torch.Generator().manual_seed(0)
    shape, pshape = ((4, 37, 40), (4, 40)) if grouped else ((53, 40), (40,))
    x = (2 * torch.randn(shape, generator=g)).requires_grad_()
    b = torch.randn(pshape, generator=g).requires_grad_()
    params = [b]
    if with_ln:
        params += [
            (1 + 0.3 * torch.randn(pshape, generator=g)).requires_grad_(),
            (0.3 * torch.randn(pshape, generator=g)).requires_grad_(),
        ]
    gy = torch.randn(shape, generator=g)
    ref_fn = (
        (lambda x, *p: kernels.reference_bias_gelu_ln(x, *p, 1e-6))
        if with_ln
        else kernels.reference_bias_gelu
    )
    fused_fn = (lambda x, *p: kernels.bias_gelu_ln(x, *p, 1e-6)) if with_ln else kernels.bias_gelu
    ref = _grads(ref_fn, x, params, gy)
    with kernels.use(True):
        out = _grads(fused_fn, x, params, gy)
    for name, a, r in zip(["y", "dx", "db", "dgamma", "dbeta"], out, ref):
        assert _rel(a, r) < 1e-5, name


def test_fused_bf16_is_bf16_rounding_of_the_same_maths():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(64, 48, generator=g)
    b = torch.randn(48, generator=g)
    ref = kernels.reference_bias_gelu(x.bfloat16().float(), b)
    with kernels.use(True):
        y = kernels.bias_gelu(x.bfloat16(), b)
    assert y.dtype == torch.bfloat16
    assert _rel(y, ref) < 8e-3  # bf16 has 8 mantissa bits: 2^-8 = 3.9e-3 relative per value


def test_networks_fused_equal_eager_in_fp32():
    torch.manual_seed(0)
    vf, critic = VelocityField(6, 5, (32, 32)), Critic(5, 6, (32, 32), num_members=3)
    s, x, t = torch.randn(17, 5), torch.randn(17, 6, requires_grad=True), torch.rand(17, 1)
    outs = {}
    for fused in (False, True):
        vf.zero_grad(), critic.zero_grad()
        with kernels.use(fused):
            v, q = vf(x, t, s), critic(s, x)
        (gx,) = torch.autograd.grad((v.sum() + q.sum()), x, retain_graph=True)
        (v.pow(2).mean() + q.pow(2).mean()).backward()
        outs[fused] = (
            v,
            q,
            gx,
            *[p.grad.clone() for p in [*vf.parameters(), *critic.parameters()]],
        )
    for a, b in zip(outs[True], outs[False]):
        assert _rel(a, b) < 1e-5


def test_double_backward_falls_back_to_exact_aten():
    """``bptt`` differentiates a divergence (create_graph):
    the fused layer must stay exact there."""
    torch.manual_seed(0)
    mlp = MLP(4, 4, (16,))
    x = torch.randn(8, 4, requires_grad=True)
    res = {}
    for fused in (False, True):
        with kernels.use(fused):
            y = mlp(x)
        (jac_row,) = torch.autograd.grad(y[:, 0].sum(), x, create_graph=True)
        (second,) = torch.autograd.grad(jac_row.pow(2).sum(), x)
        res[fused] = second
    assert _rel(res[True], res[False]) < 1e-5


def test_use_is_scoped():
    assert not kernels.active()
    with kernels.use(True):
        assert kernels.active()
        with kernels.use(False):
            assert not kernels.active()
        assert kernels.active()
    assert not kernels.active()


def test_kernels_split_rows_across_threads_with_the_same_results():
    """Built with OpenMP (else ATen's header-only ``parallel_for`` runs serially and a second core
    sits idle), and 2 threads give the 1-thread forward bit for bit and the gradients to
    rounding."""
    assert kernels.multithreaded()
    g = torch.Generator().manual_seed(2)
    x = torch.randn(8, 300, 64, generator=g)
    params = [
        torch.randn(8, 64, generator=g),
        1 + 0.3 * torch.randn(8, 64, generator=g),
        0.3 * torch.randn(8, 64, generator=g),
    ]
    gy = torch.randn(x.shape, generator=g)
    prev, out = torch.get_num_threads(), []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            xs, ps = x.clone().requires_grad_(), [p.clone().requires_grad_() for p in params]
            with kernels.use(True):
                out.append(_grads(lambda x, *p: kernels.bias_gelu_ln(x, *p, 1e-6), xs, ps, gy))
    finally:
        torch.set_num_threads(prev)
    assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][1], out[1][1])
    for a, b in zip(
        out[0][2:], out[1][2:]
    ):  # per-thread partial sums: only the summation order differs
        assert _rel(a, b) < 1e-5


# slow: a fresh C++ build of the fused kernels (minutes); the kernels' maths: the other test_kernels
@pytest.mark.slow
def test_a_stale_torch_build_lock_does_not_hang_the_next_load(tmp_path):
    """A process killed while inside cpp_extension.load leaves torch's `lock` file behind, and torch
    waits on it forever; the next load here removes it (under an OS lock) and builds/loads."""
    import shutil
    import subprocess
    import sys
    from torch.utils import cpp_extension

    real = Path(cpp_extension._get_build_directory(kernels._NAME, verbose=False))
    root = tmp_path / "ext"
    if (real / f"{kernels._NAME}.so").exists():  # up to date: ninja has nothing to do in the copy
        shutil.copytree(
            real,
            root / kernels._NAME,
            copy_function=shutil.copy2,
            ignore=shutil.ignore_patterns("lock", "laser.flock"),
        )
    (root / kernels._NAME).mkdir(parents=True, exist_ok=True)
    (root / kernels._NAME / "lock").write_text("")  # what a SIGKILLed loader leaves
    code = "from laser_train import kernels; import sys; sys.exit(0 if kernels.available() else 3)"
    proc = subprocess.run(
        [sys.executable, "-c", code],
        env={**os.environ, "TORCH_EXTENSIONS_DIR": str(root)},
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "removing" in proc.stderr and "killed" in proc.stderr
    assert not (root / kernels._NAME / "lock").exists()
