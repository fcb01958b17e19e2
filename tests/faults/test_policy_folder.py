"""Policy folder checks: values a served policy depends on are refused with one line, an
unverified folder loads with a one-line warning, and ``laser-train eval --env`` refuses an env of
other sizes (or an unknown one) in one line and warns once about another task of the same sizes."""

from __future__ import annotations

import json
import math

import pytest

from laser_train.cli import main as train_main
from laser_train.flows import base_sigma0
from laser_train.policy import (
    CHECKSUMS,
    MAX_FLOW_STEPS,
    CheckpointError,
    ChunkPolicy,
    PolicySpec,
    load_policy,
    write_checksums,
    write_policy_files,
)

TASK2 = "cube-single-play-singletask-task2-v0"
TASK1 = "cube-single-play-singletask-task1-v0"


@pytest.fixture
def folder(tmp_path):
    d = 25
    spec = PolicySpec(
        agent="laser",
        obs_dim=28,
        action_dim=5,
        horizon=5,
        latent_dim=d,
        ball_radius=d**0.5,
        sigma0=base_sigma0(d, d**0.5),
        flow_steps=10,
        hidden_dims=(16, 16),
        latent_policy=True,
        env=TASK2,
    )
    write_policy_files(tmp_path / "p", ChunkPolicy(spec), {"step": 1})
    return tmp_path / "p"


def _edit(folder, **fields):
    """Change spec fields in policy.json and re-sign the folder (the edit is then 'valid' as far
    as the checksums go: only the value checks can refuse it)."""
    path = folder / "policy.json"
    doc = json.loads(path.read_text())
    doc["spec"].update(fields)
    path.write_text(json.dumps(doc))
    write_checksums(folder)


@pytest.mark.parametrize(
    "field,value,words",
    [
        ("agent", "mystery", "unknown agent 'mystery'"),
        ("ball_radius", 0.0, "'ball_radius' (l) must be positive"),
        ("sigma0", -0.5, "'sigma0' (std of q_B) must be >= 0"),
        ("flow_steps", 10000, f"more than {MAX_FLOW_STEPS}"),
        ("control_dt", math.nan, "'control_dt' must be finite"),
        ("control_dt", 1e300, "'control_dt' must be in (0, 3600]"),
        ("control_dt", 0.0, "'control_dt' must be in (0, 3600]"),
        ("control_dt", -0.05, "'control_dt' must be in (0, 3600]"),
    ],
)
def test_bad_values_are_refused_in_one_line(folder, capsys, field, value, words):
    _edit(folder, **{field: value})
    with pytest.raises(CheckpointError) as e:
        load_policy(folder)
    msg = str(e.value)
    assert "\n" not in msg and words in msg
    # and the CLI says it in one line, no traceback
    assert train_main(["eval", "--checkpoint", str(folder), "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("laser-train: error:") and words in err[0]


def test_folder_without_checksums_loads_with_one_warning(folder, capsys):
    (folder / CHECKSUMS).unlink()
    load_policy(folder)
    load_policy(folder)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no SHA256SUMS" in err[0] and "unverified" in err[0]


def test_signed_folder_loads_silently(folder, capsys):
    load_policy(folder)
    assert capsys.readouterr().err == ""


def _eval_err(folder, capsys, env: str) -> tuple[int, list[str]]:
    rc = train_main(["eval", "--checkpoint", str(folder), "--env", env, "--episodes", "1"])
    return rc, capsys.readouterr().err.strip().splitlines()


def test_eval_on_an_unknown_env_is_one_line(folder, capsys):
    rc, err = _eval_err(folder, capsys, "no-such-env-v0")
    assert rc == 2 and len(err) == 1 and "cannot make env 'no-such-env-v0'" in err[0]


# slow: more trainer and evaluation runs
@pytest.mark.slow
def test_eval_on_an_env_of_other_sizes_is_one_line(folder, capsys):
    rc, err = _eval_err(folder, capsys, "cube-double-play-singletask-task1-v0")
    assert rc == 2 and len(err) == 1
    assert "obs_dim 37" in err[0] and "needs obs_dim 28" in err[0]


def test_eval_on_another_task_of_the_same_sizes_warns_once(folder, capsys):
    rc, err = _eval_err(folder, capsys, TASK1)
    assert rc == 0
    lines = [x for x in err if "trained on" in x]
    assert len(lines) == 1 and TASK2 in lines[0] and TASK1 in lines[0]


def _rewrite_weights(folder, change) -> None:
    """Rewrite policy.safetensors with ``change(tensors)`` applied, re-signed (weights_sha256
    and SHA256SUMS updated: only the content checks can refuse it)."""
    import hashlib

    from safetensors.torch import load_file, save_file

    path = folder / "policy.safetensors"
    tensors = change(load_file(str(path)))
    save_file(tensors, str(path))
    doc = json.loads((folder / "policy.json").read_text())
    doc["weights_sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (folder / "policy.json").write_text(json.dumps(doc))
    write_checksums(folder)


@pytest.mark.parametrize("dtype", ["float16", "float64"])
def test_weights_of_another_float_dtype_load_converted_with_one_line(folder, capsys, dtype):
    import torch

    want, _ = load_policy(folder)
    capsys.readouterr()
    _rewrite_weights(folder, lambda ts: {k: v.to(getattr(torch, dtype)) for k, v in ts.items()})
    policy, _ = load_policy(folder)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"stored as {dtype}" in err[0] and "converted to float32" in err[0]
    assert all(p.dtype == torch.float32 for p in policy.parameters())
    a, b = dict(want.state_dict()), dict(policy.state_dict())
    tol = 1e-2 if dtype == "float16" else 0.0
    assert all(torch.allclose(a[k], b[k], atol=tol, rtol=tol) for k in a)


def test_integer_weights_are_refused_in_one_line(folder):
    import torch

    _rewrite_weights(folder, lambda ts: {k: (v * 0).to(torch.int32) for k, v in ts.items()})
    with pytest.raises(CheckpointError) as e:
        load_policy(folder)
    assert "\n" not in str(e.value) and "is int32, the policy format stores float32" in str(e.value)


def test_a_tensor_of_the_wrong_shape_is_named_with_both_shapes(folder):
    import torch

    def widen(ts):
        name = next(k for k, v in ts.items() if v.dim() == 2)
        ts[name] = torch.zeros(ts[name].shape[0] + 1, ts[name].shape[1])
        return ts

    _rewrite_weights(folder, widen)
    with pytest.raises(CheckpointError) as e:
        load_policy(folder)
    msg = str(e.value)
    assert "\n" not in msg and "has shape [" in msg and "the spec's networks need [" in msg
    assert "tensor " in msg and ".weight" in msg


def test_a_missing_tensor_is_named(folder):
    _rewrite_weights(folder, lambda ts: dict(list(ts.items())[1:]))
    with pytest.raises(CheckpointError) as e:
        load_policy(folder)
    assert "of the spec's networks is not in the file (1 missing)" in str(e.value)


def test_laser_train_prints_no_gymnasium_warnings(folder):
    """Every laser-train command printed four gymnasium UserWarnings about OGBench's float64
    bounds, which a user can do nothing about."""
    import subprocess
    import sys

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "laser_train.cli",
            "eval",
            "--checkpoint",
            str(folder),
            "--episodes",
            "1",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    assert "UserWarning" not in r.stderr and "precision lowered" not in r.stderr, r.stderr
