"""ONNX export of a policy's deterministic acting path, for onnxruntime and non-Python robots.

The graph is ``ChunkPolicy.act_from_noise``: for LASER the latent ODE ``mu_pol(w; s)`` (10 Euler
steps, eq. 10/47), the ball projection, the decoder ODE ``mu_dec(z; s)`` (eq. 47) and the clip to
``[-1, 1]``; the other agents' acting kinds likewise (one-step, squashed Gaussian, reflected flow).
The only random draw of acting, the noise ``w`` (``ChunkPolicy.draw_noise``: ``w ~ q_B`` for a
latent policy), is an *input*, so the caller owns the random stream and an ONNX policy fed the
same noise sends the same chunk as the torch one (checked to float tolerance on export).

    inputs   observation  float32 (B, obs_dim)
             noise        float32 (B, latent_dim)  latent_dim = horizon * action_dim
    outputs  actions      float32 (B, horizon * action_dim), in [-1, 1]
             projected    bool    (B,)             rows whose latent needed the ball projection

``B`` is dynamic. The model's metadata (``metadata_props``) carries the policy spec (JSON), the
policy file's weights digest and the noise law, so a C++ robot can draw ``w`` itself:
``w = sigma0 * N(0, I_d)`` for a latent policy (``noise_law`` says which). IFQL's rejection sampling
(``B * N`` candidate rows per ``B`` states) is not exported.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .policy import ChunkPolicy, CheckpointError, load_policy, weights_digest

OPSET = 18


class ActFromNoise(nn.Module):
    """``(observation, noise) -> (actions, projected)``: the exported function."""

    def __init__(self, policy: ChunkPolicy):
        super().__init__()
        self.policy = policy

    def forward(
        self, observation: torch.Tensor, noise: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.policy.act_from_noise(observation, noise)


def noise_law(policy: ChunkPolicy) -> str:
    spec = policy.spec
    if policy.latent_policy is not None and spec.base_prior != "ball":
        return f"normal(0, {spec.sigma0!r}^2 I_{spec.latent_dim})"
    if spec.acting == "squashed_gaussian" or spec.latent_prior == "gaussian":
        return f"normal(0, I_{spec.latent_dim})"
    return f"uniform ball of radius {spec.ball_radius!r} in R^{spec.latent_dim}"


def export_onnx(
    policy_path: str | Path,
    out: str | Path,
    *,
    check_batches: tuple[int, ...] = (1, 16),
    atol: float = 1e-4,
    seed: int = 0,
) -> dict:
    """Export the policy at ``policy_path`` (run dir, checkpoint or policy dir) to ``out``; verify
    it with onnxruntime against the torch policy on random observations and
    noise; never replace ``out``."""
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose another --onnx path")
    policy, meta = load_policy(policy_path)
    if policy.spec.acting == "rejection":
        raise CheckpointError(
            f"{policy_path}: acting 'rejection' (IFQL) draws N candidates per state; not exportable"
        )
    policy.eval()
    spec = policy.spec
    module = ActFromNoise(policy).eval()
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(2, spec.obs_dim, generator=gen)
    noise = policy.draw_noise(2, False, gen)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".onnx")
    os.close(fd)
    try:
        logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # torchvision-not-installed chatter
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            batch = torch.export.Dim("batch", min=1, max=4096)
            torch.onnx.export(
                module,
                (obs, noise),
                tmp,
                input_names=["observation", "noise"],
                output_names=["actions", "projected"],
                opset_version=OPSET,
                dynamo=True,
                dynamic_shapes=({0: batch}, {0: batch}),
                verbose=False,
            )
        import onnx

        model = onnx.load(tmp)
        props = {
            "laser.policy_spec": json.dumps(spec.to_json()),
            "laser.noise_law": noise_law(policy),
            "laser.weights_sha256": weights_digest(policy_path),
            "laser.source": str(policy_path),
            "laser.agent": str(meta.get("agent", spec.agent)),
        }
        for k, v in props.items():
            p = model.metadata_props.add()
            p.key, p.value = k, v
        onnx.save(model, tmp)
        report = check_onnx(tmp, policy, batches=check_batches, atol=atol, seed=seed + 1)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return {"onnx": str(out), "bytes": out.stat().st_size, "opset": OPSET, **report}


def onnx_session(path: str | Path, threads: int = 1):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def check_onnx(
    path: str | Path,
    policy: ChunkPolicy,
    *,
    batches: tuple[int, ...] = (1, 16),
    atol: float = 1e-4,
    seed: int = 1,
) -> dict:
    """Max |onnxruntime - torch| over random observations (N(0, 2^2)) and the policy's own noise;
    ``CheckpointError`` when it exceeds ``atol`` or the projection flags differ."""
    sess = onnx_session(path)
    gen = torch.Generator().manual_seed(seed)
    worst = 0.0
    for b in batches:
        obs = 2.0 * torch.randn(b, policy.spec.obs_dim, generator=gen)
        noise = policy.draw_noise(b, False, gen)
        with torch.no_grad():
            want_a, want_p = policy.act_from_noise(obs, noise)
        got_a, got_p = sess.run(None, {"observation": obs.numpy(), "noise": noise.numpy()})
        err = float(np.abs(got_a - want_a.numpy()).max())
        worst = max(worst, err)
        if not err <= atol or not np.array_equal(got_p.astype(bool), want_p.numpy()):
            raise CheckpointError(
                f"{path}: onnxruntime differs from torch at batch {b} (max abs {err:.2e} > "
                f"{atol:g} or projection flags differ)"
            )
    return {"max_abs_error": worst, "checked_batches": list(batches)}


class OnnxChunkPolicy:
    """``act(obs, deterministic, generator)`` as ``ChunkPolicy.act``, the deterministic part run by
    onnxruntime: the noise is drawn by the torch policy from the same generator in the same order,
    so a node on ``runtime:=onnx`` sends the chunks of the torch node to float tolerance.

    Refuses (``CheckpointError``) an ONNX file exported from other weights than ``policy``'s
    (``laser.weights_sha256`` against ``expected_sha256``) or one that fails the parity check."""

    def __init__(
        self,
        path: str | Path,
        policy: ChunkPolicy,
        expected_sha256: str,
        threads: int = 1,
        atol: float = 1e-4,
    ):
        path = Path(path)
        if not path.is_file():
            raise CheckpointError(
                f"{path}: ONNX file not found (laser-train export POLICY --onnx {path})"
            )
        try:
            self.session = onnx_session(path, threads)
        except Exception as e:  # noqa: BLE001 - onnxruntime raises its own types for a bad file
            raise CheckpointError(
                f"{path}: not a loadable ONNX model ({str(e).splitlines()[0][:160]})"
            ) from None
        props = self.session.get_modelmeta().custom_metadata_map
        got = props.get("laser.weights_sha256", "")
        if expected_sha256 and got != expected_sha256:
            raise CheckpointError(
                f"{path}: exported from other weights (sha256 {got[:12] or 'none'}, "
                f"policy {expected_sha256[:12]}); export this policy again"
            )
        self.eager, self.spec = policy, policy.spec
        check_onnx(path, policy, batches=(1, 3), atol=atol)

    def to(self, device) -> "OnnxChunkPolicy":
        if torch.device(device).type != "cpu":
            raise CheckpointError(
                "runtime onnx runs on the CPU (onnxruntime's CPU provider); use device:=cpu"
            )
        return self

    def eval(self) -> "OnnxChunkPolicy":
        return self

    @torch.no_grad()
    def act_from_noise(
        self, obs: torch.Tensor, w: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``ChunkPolicy.act_from_noise`` on onnxruntime: chunks
        ``(B, h * A)`` and the projected rows."""
        a, outside = self.session.run(
            None,
            {
                "observation": obs.cpu().numpy().astype(np.float32, copy=False),
                "noise": w.cpu().numpy(),
            },
        )
        return torch.from_numpy(a), torch.from_numpy(np.asarray(outside))

    @torch.no_grad()
    def act(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        w = self.eager.draw_noise(obs.shape[0], deterministic, generator, obs.device)
        a, outside = self.session.run(
            None,
            {
                "observation": obs.cpu().numpy().astype(np.float32, copy=False),
                "noise": w.cpu().numpy(),
            },
        )
        return torch.from_numpy(a).view(obs.shape[0], self.spec.horizon, self.spec.action_dim), {
            "projected_fraction": float(outside.mean())
        }
