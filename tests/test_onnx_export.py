"""ONNX export: every exportable acting kind matches torch to float tolerance, the file
names its weights, the ONNX runtime of the policy node draws the same noise as the torch one, and
a wrong or foreign file is refused with one line."""

from __future__ import annotations

import onnx
import pytest
import torch

from laser_train.agents import make_agent
from laser_train.config import make_config
from laser_train.onnx_policy import OnnxChunkPolicy, check_onnx, export_onnx
from laser_train.policy import CheckpointError, load_policy, weights_digest, write_policy_files

pytestmark = [pytest.mark.onnx]

TINY = dict(
    hidden_dims=(32, 32),
    num_critics=2,
    horizon=3,
    rho=0.5,
    flow_steps=4,
    dsrl_sigma_z=1.0,
    qam_tau=1.0,
    fql_alpha=10.0,
)


def _policy_dir(tmp_path, agent: str, variant: str = "adjoint", seed: int = 0):
    torch.manual_seed(seed)
    cfg = make_config("cpu", agent=agent, extraction=variant, **TINY).resolved()
    ag = make_agent(cfg, 5, 2)
    with torch.no_grad():  # random but not tiny weights: the ODEs move, projection happens
        for p in ag.policy.parameters():
            p.mul_(3.0)
    d = tmp_path / f"{agent}-{variant}-{seed}"
    write_policy_files(d, ag.policy, ag.policy_metadata())
    return d


@pytest.fixture(scope="module")
def laser_export(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("onnx")
    d = _policy_dir(tmp, "laser")
    return d, export_onnx(d, tmp / "laser.onnx")


# slow: every agent exported; the LASER export and the ONNX node stay
@pytest.mark.slow
@pytest.mark.parametrize(
    "agent,variant",
    [
        ("bc", "adjoint"),
        ("laser", "no-entropy"),
        ("reform", "adjoint"),
        ("dsrl", "adjoint"),
        ("fql", "adjoint"),
        ("qam", "adjoint"),
        ("qam-e", "adjoint"),
    ],
)
def test_every_acting_kind_exports_and_matches_torch(tmp_path, agent, variant):
    d = _policy_dir(tmp_path, agent, variant)
    report = export_onnx(d, tmp_path / "p.onnx", check_batches=(1, 7))
    assert report["max_abs_error"] <= 1e-4


def test_laser_export_matches_torch_and_names_its_weights(laser_export):
    d, report = laser_export
    assert report["max_abs_error"] <= 1e-4 and report["checked_batches"] == [1, 16]
    props = {p.key: p.value for p in onnx.load(report["onnx"]).metadata_props}
    assert props["laser.weights_sha256"] == weights_digest(d)
    assert "normal(0," in props["laser.noise_law"]
    policy, _ = load_policy(d)
    # batch sizes never seen at export time (dynamic batch), large inputs that force the projection
    check_onnx(report["onnx"], policy, batches=(2, 33), seed=9)


def test_onnx_policy_draws_the_torch_policy_noise(laser_export):
    d, report = laser_export
    policy, _ = load_policy(d)
    runner = OnnxChunkPolicy(report["onnx"], policy, weights_digest(d))
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    for _ in range(3):
        obs = torch.randn(1, 5)
        want, _ = policy.act(obs, False, g1)
        got, info = runner.act(obs, False, g2)
        assert got.shape == want.shape == (1, 3, 2)
        torch.testing.assert_close(got, want, atol=1e-4, rtol=0)
        assert 0.0 <= info["projected_fraction"] <= 1.0


def test_onnx_file_of_other_weights_is_refused(laser_export, tmp_path):
    _, report = laser_export
    other = _policy_dir(tmp_path, "laser", seed=1)
    policy, _ = load_policy(other)
    with pytest.raises(CheckpointError, match="exported from other weights"):
        OnnxChunkPolicy(report["onnx"], policy, weights_digest(other))
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="not a loadable ONNX model"):
        OnnxChunkPolicy(bad, policy, weights_digest(other))
    with pytest.raises(CheckpointError, match="ONNX file not found"):
        OnnxChunkPolicy(tmp_path / "missing.onnx", policy, "")


def test_export_never_replaces_a_file_and_refuses_rejection_sampling(laser_export, tmp_path):
    d, report = laser_export
    before = open(report["onnx"], "rb").read()
    with pytest.raises(FileExistsError):
        export_onnx(d, report["onnx"])
    assert open(report["onnx"], "rb").read() == before
    with pytest.raises(CheckpointError, match="not exportable"):
        export_onnx(_policy_dir(tmp_path, "ifql"), tmp_path / "ifql.onnx")
    assert not (tmp_path / "ifql.onnx").exists() and not list(tmp_path.glob(".ifql.onnx*"))


def test_policy_node_serves_the_onnx_runtime(laser_export):
    from laser_ros.policy_node import PARAMETERS, load_server

    d, report = laser_export
    params = {k: v[0] for k, v in PARAMETERS.items()}
    params.update(checkpoint=str(d), runtime="onnx", onnx_file=report["onnx"], seed=3)
    server, meta, path = load_server(params)
    assert path == "onnx" and meta["onnx_file"] == report["onnx"]
    params.update(runtime="torch", fast_path=False)
    eager, _, _ = load_server(params)
    for _ in range(3):
        obs = torch.randn(5).numpy()
        torch.testing.assert_close(
            torch.as_tensor(server.answer(obs)),
            torch.as_tensor(eager.answer(obs)),
            atol=1e-4,
            rtol=0,
        )
    params.update(runtime="tensorrt")
    with pytest.raises(CheckpointError, match="runtime must be"):
        load_server(params)
