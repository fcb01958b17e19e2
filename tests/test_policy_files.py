"""The deployable policy file: round trip, and a one-line error for every way it can be bad."""

import json

import pytest
import torch

from laser_train.flows import base_sigma0
from laser_train.policy import (
    CheckpointError,
    ChunkPolicy,
    PolicySpec,
    load_policy,
    write_checksums,
    write_policy_files,
)


def _spec(**kw):
    base = dict(
        agent="laser",
        obs_dim=6,
        action_dim=2,
        horizon=3,
        latent_dim=6,
        ball_radius=6**0.5,
        sigma0=base_sigma0(6, 6**0.5),
        flow_steps=10,
        hidden_dims=(16, 16),
        latent_policy=True,
    )
    base.update(kw)
    return PolicySpec(**base)


@pytest.fixture
def saved(tmp_path):
    pol = ChunkPolicy(_spec())
    write_policy_files(tmp_path / "p", pol, {"step": 7})
    return pol, tmp_path / "p"


def test_round_trip_acts_identically(saved):
    pol, path = saved
    loaded, meta = load_policy(path)
    assert meta == {"step": 7}
    obs = torch.randn(4, 6)
    a1, _ = pol.act(obs, generator=torch.Generator().manual_seed(1))
    a2, _ = loaded.act(obs, generator=torch.Generator().manual_seed(1))
    assert a1.shape == (4, 3, 2)
    assert torch.equal(a1, a2)
    assert a1.abs().max() <= 1.0


def test_deterministic_mode_is_repeatable(saved):
    pol, _ = saved
    obs = torch.randn(2, 6)
    assert torch.equal(pol.act(obs, deterministic=True)[0], pol.act(obs, deterministic=True)[0])
    assert not torch.equal(pol.act(obs)[0], pol.act(obs)[0])


def _one_line(err):
    msg = str(err.value)
    assert "\n" not in msg and msg
    return msg


def test_missing_checkpoint(tmp_path):
    with pytest.raises(CheckpointError) as e:
        load_policy(tmp_path / "nope")
    assert "not found" in _one_line(e)


def test_truncated_weights(saved):
    _, path = saved
    w = path / "policy.safetensors"
    w.write_bytes(w.read_bytes()[:100])
    with pytest.raises(CheckpointError) as e:
        load_policy(path)
    assert "sha256" in _one_line(e)


def _edit(path, name, text, reseal=True):
    """Replace a file of a policy folder; ``reseal``: rewrite SHA256SUMS (the edit is 'legitimate',
    so the check under test is the one after the checksums)."""
    (path / name).write_text(text)
    if reseal:
        write_checksums(path)


def test_corrupt_json(saved):
    _, path = saved
    _edit(path, "policy.json", "{not json")
    with pytest.raises(CheckpointError) as e:
        load_policy(path)
    assert "corrupt JSON" in _one_line(e)


def test_json_edited_after_writing_fails_its_checksum(saved):
    """A changed digit in policy.json (sigma0 here) still parses: only the checksum catches it."""
    _, path = saved
    doc = json.loads((path / "policy.json").read_text())
    doc["spec"]["sigma0"] *= 1.001
    _edit(path, "policy.json", json.dumps(doc), reseal=False)
    with pytest.raises(CheckpointError) as e:
        load_policy(path)
    assert "policy.json: sha256 mismatch" in _one_line(e)
    (path / "SHA256SUMS").unlink()  # a legacy folder without SHA256SUMS still loads
    load_policy(path)


@pytest.mark.parametrize(
    "field,value,words",
    [
        ("obs_dim", "abc", "'obs_dim' must be int"),
        ("horizon", 0, "'horizon' must be positive"),
        ("hidden_dims", [32, "x"], "'hidden_dims' must be"),
        ("latent_dim", 7, "latent_dim 7 != horizon"),
    ],
)
def test_bad_spec_field_is_one_line_error(saved, field, value, words):
    """``spec.obs_dim: "abc"`` is a one-line error, not a Python traceback."""
    _, path = saved
    doc = json.loads((path / "policy.json").read_text())
    doc["spec"][field] = value
    _edit(path, "policy.json", json.dumps(doc))
    with pytest.raises(CheckpointError) as e:
        load_policy(path)
    assert words in _one_line(e)


def test_spec_weights_mismatch(saved):
    _, path = saved
    doc = json.loads((path / "policy.json").read_text())
    doc["spec"]["hidden_dims"] = [32, 32]
    _edit(path, "policy.json", json.dumps(doc))
    with pytest.raises(CheckpointError) as e:
        load_policy(path)
    msg = _one_line(e)  # names the tensor and both shapes
    assert "has shape [" in msg and "the spec's networks need [" in msg and "tensor " in msg


def test_nan_weights_rejected(tmp_path):
    pol = ChunkPolicy(_spec())
    with torch.no_grad():
        pol.decoder.net.out.bias[0] = float("nan")
    write_policy_files(tmp_path / "p", pol, {})
    with pytest.raises(CheckpointError) as e:
        load_policy(tmp_path / "p")
    assert "non-finite" in _one_line(e)


def test_projection_reported_and_applied():
    pol = ChunkPolicy(_spec())
    with torch.no_grad():  # a latent policy that pushes far outside the ball
        pol.latent_policy.net.out.bias.fill_(100.0)
    z, outside = pol.sample_latent(torch.randn(5, 6))
    assert outside.all()
    assert torch.allclose(z.norm(dim=-1), torch.full((5,), pol.spec.ball_radius), atol=1e-4)
    _, info = pol.act(torch.randn(5, 6))
    assert info["projected_fraction"] == 1.0
