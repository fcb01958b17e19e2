"""The deployable policy: what a robot needs to act, and nothing it needs only to train.

``pi_A = (mu_dec)_# (mu_pol)_# q_B`` (Fig. 4): a base sample ``w ~ q_B`` (or ``w = 0`` in the
deterministic mode) goes through the latent policy's ODE (10 Euler steps, eq. 47), is kept in the
ball (``proj``, or tanh-radial squashing for the ``no-entropy`` ablation), is decoded by the flow
decoder ``mu_dec(z; s)`` (10 Euler steps) and clipped to ``[-1, 1]``; the result is a chunk of
``h`` actions. The BC agent has no latent policy: its latent is ``z ~ q_L`` (or ``z = 0``).

On disk a policy is two files in one directory, pickle-free:
``policy.safetensors`` (weights) and ``policy.json`` (``PolicySpec`` plus provenance metadata).
The ROS policy node loads exactly this, through ``load_policy``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn
from safetensors.torch import load_file, save_file

from .data.digest import file_sha256
from .flows import (
    euler_integrate,
    project_to_ball,
    reflected_euler_integrate,
    sample_uniform_ball,
    tanh_radial_squash,
)
from .networks import Critic, GaussianActor, OneStepPolicy, VelocityField

POLICY_FORMAT = "laser-policy/1"
POLICY_WEIGHTS = "policy.safetensors"
POLICY_SPEC = "policy.json"
CHECKSUMS = "SHA256SUMS"  # ``sha256sum -c`` format: every file of a policy or checkpoint directory


ACTING = ("flow", "one_step", "rejection", "squashed_gaussian")
PRIORS = ("ball", "gaussian")
# the agents that write policies (laser_train.config.AGENTS; not imported: no config at serve time)
POLICY_AGENTS = ("bc", "laser", "fql", "reform", "ifql", "dsrl", "qam", "qam-e")
# Every answer runs ``flow_steps`` Euler steps of each ODE, so its cost grows linearly with them;
# training uses 10. 1000 (100x) is far beyond any trained policy and keeps one answer within the
# bridge's action timeout on a CPU; more is a damaged or hand-edited file, refused with this bound.
MAX_FLOW_STEPS = 1000
# control_dt stamps time_from_start = j * control_dt (int32 seconds): positive and at most an hour
MAX_CONTROL_DT = 3600.0
_WARNED: set[str] = set()


def warn_once(message: str) -> None:
    """One line on stderr, the first time ``message`` comes up in this process."""
    if message not in _WARNED:
        _WARNED.add(message)
        print(f"warning: {message}", file=sys.stderr, flush=True)


def env_mismatch(policy_env: str, env_name: str) -> str | None:
    """The warning when a policy trained on ``policy_env`` is run on another env of the same
    sizes (say task2 on task1): it runs, but its numbers are not the trained task's."""
    if policy_env and env_name and policy_env != env_name:
        return (
            f"the policy was trained on {policy_env}, it is run on {env_name} (same sizes): "
            f"its success rate there is not the trained task's"
        )
    return None


def _check_values(kw: dict[str, Any]) -> None:
    """Ranges of the spec's values a served policy depends on (one-line CheckpointError)."""
    for k, v in kw.items():
        if isinstance(v, float) and not math.isfinite(v):
            raise CheckpointError(f"policy spec field {k!r} must be finite, got {v!r}")
    if kw["agent"] not in POLICY_AGENTS:
        raise CheckpointError(
            f"policy spec: unknown agent {kw['agent']!r} (one of {', '.join(POLICY_AGENTS)})"
        )
    if not kw["ball_radius"] > 0:
        raise CheckpointError(
            f"policy spec field 'ball_radius' (l) must be positive, got {kw['ball_radius']!r}"
        )
    if kw["sigma0"] < 0:
        raise CheckpointError(
            f"policy spec field 'sigma0' (std of q_B) must be >= 0, got {kw['sigma0']!r}"
        )
    if kw["flow_steps"] > MAX_FLOW_STEPS:
        raise CheckpointError(
            f"policy spec field 'flow_steps' is {kw['flow_steps']}, more than "
            f"{MAX_FLOW_STEPS}: every answer would run that many Euler steps per "
            f"ODE (training uses 10), too slow to answer in time"
        )
    dt = kw.get("control_dt", 0.05)
    if not 0 < dt <= MAX_CONTROL_DT:
        raise CheckpointError(
            f"policy spec field 'control_dt' must be in (0, {MAX_CONTROL_DT:g}] "
            f"seconds, got {dt!r}: it stamps the chunk's time_from_start"
        )


class CheckpointError(ValueError):
    """A missing, truncated, corrupt or mismatched checkpoint (message is one line)."""


@dataclass(frozen=True)
class PolicySpec:
    """Everything needed to rebuild the acting networks (sizes, ``sigma0``,
    ``l``, ``h``, flow steps)."""

    agent: str  # 'bc' | 'laser' (any variant)
    obs_dim: int
    action_dim: int
    horizon: int  # h, actions per chunk
    latent_dim: int  # d = h * action_dim
    ball_radius: float  # l
    sigma0: float  # std of q_B (unused by BC)
    flow_steps: int  # Euler steps of every ODE (10)
    hidden_dims: tuple[int, ...]
    latent_policy: bool  # False for BC (latent ~ q_L)
    latent_map: str = (
        "project"  # 'project' (LASER, bptt) | 'tanh_squash' (no-entropy) | 'reflect' (ReFORM)
    )
    env: str = ""
    control_dt: float = 0.05  # seconds per environment step (for trajectory time stamps)
    acting: str = (
        "flow"  # 'flow': [latent ODE ->] ball -> decoder ODE; 'one_step': a = mu_w(s, z) (FQL)
    )
    latent_prior: str = (
        "ball"  # q_L of the decoder: 'ball' = U(B_l^d) (LASER, BC) | 'gaussian' = N(0, I) (FQL)
    )
    num_samples: int = (
        0  # 'rejection' (IFQL, eq. 55): decoder samples per state, argmax of the critic
    )
    num_critics: int = 0  # 'rejection': members of the critic ensemble shipped in the policy file
    latent_scale: float = (
        0.0  # 'squashed_gaussian' (DSRL): z = sigma_z tanh(u), u ~ N(mu(s), sigma(s)^2)
    )
    # QAM-E: a = clip(a_flow + sigma_a tanh(u)), u ~ N(mu(s, a_flow), sigma^2); 0 -> no edit
    edit_scale: float = 0.0
    # latent policy's base: 'gaussian' q_B = N(0, sigma0^2 I) | 'ball' U(B_l^d) (ReFORM)
    base_prior: str = "gaussian"
    rejection_q: str = (
        "mean"  # 'rejection': the candidates' score, the ensemble's 'mean' | 'min' (IFQL's code)
    )

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hidden_dims"] = list(self.hidden_dims)
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "PolicySpec":
        names = {f.name for f in dataclasses.fields(cls)}
        missing = [
            f.name
            for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING and f.name not in d
        ]
        if missing:
            raise CheckpointError(f"policy spec is missing field(s): {', '.join(missing)}")
        kw = {k: v for k, v in d.items() if k in names}
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        for (
            k,
            v,
        ) in (
            kw.items()
        ):  # JSON types exactly: a wrong type is a one-line error, not a traceback later
            want = types[k]
            ok = (
                isinstance(v, bool)
                if want == "bool"
                else isinstance(v, int) and not isinstance(v, bool)
                if want == "int"
                else isinstance(v, (int, float)) and not isinstance(v, bool)
                if want == "float"
                else isinstance(v, str)
                if want == "str"
                else isinstance(v, list)
                and all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in v)
            )
            if not ok:
                raise CheckpointError(f"policy spec field {k!r} must be {want}, got {v!r}")
        for k in ("obs_dim", "action_dim", "horizon", "latent_dim", "flow_steps"):
            if kw[k] <= 0:
                raise CheckpointError(f"policy spec field {k!r} must be positive, got {kw[k]}")
        _check_values(kw)
        if kw.get("latent_map", "project") not in ("project", "tanh_squash", "reflect"):
            raise CheckpointError(f"policy spec: unknown latent_map {kw.get('latent_map')!r}")
        if kw.get("acting", "flow") not in ACTING or kw.get("latent_prior", "ball") not in PRIORS:
            raise CheckpointError(
                f"policy spec: acting must be one of {ACTING} and latent_prior one of {PRIORS}, "
                f"got {kw.get('acting')!r}, {kw.get('latent_prior')!r}"
            )
        if kw.get("acting") == "squashed_gaussian" and not kw.get("latent_scale", 0) > 0:
            raise CheckpointError(
                "policy spec: acting 'squashed_gaussian' needs a positive latent_scale"
            )
        if kw.get("acting") == "rejection" and (
            kw.get("num_samples", 0) <= 0 or kw.get("num_critics", 0) <= 0
        ):
            raise CheckpointError(
                "policy spec: acting 'rejection' needs positive num_samples and num_critics"
            )
        if kw.get("edit_scale", 0.0) < 0 or (
            kw.get("edit_scale", 0.0) > 0 and kw.get("acting", "flow") != "flow"
        ):
            raise CheckpointError(
                f"policy spec: edit_scale must be >= 0 and only with acting 'flow', got "
                f"{kw.get('edit_scale')!r} with {kw.get('acting', 'flow')!r}"
            )
        if kw.get("base_prior", "gaussian") not in ("gaussian", "ball") or kw.get(
            "rejection_q", "mean"
        ) not in ("mean", "min"):
            raise CheckpointError(
                f"policy spec: base_prior must be 'gaussian' or 'ball' and rejection_q 'mean' or "
                f"'min', got {kw.get('base_prior')!r}, {kw.get('rejection_q')!r}"
            )
        if kw["latent_dim"] != kw["horizon"] * kw["action_dim"]:
            raise CheckpointError(
                f"policy spec: latent_dim {kw['latent_dim']} != horizon * action_dim "
                f"({kw['horizon']} * {kw['action_dim']})"
            )
        kw["hidden_dims"] = tuple(int(x) for x in kw["hidden_dims"])
        return cls(**kw)


class ChunkPolicy(nn.Module):
    """Latent flow policy + flow decoder; ``act(obs) -> (B, h, action_dim)`` in ``[-1, 1]``."""

    def __init__(self, spec: PolicySpec):
        super().__init__()
        self.spec = spec
        d = spec.latent_dim
        self.decoder = VelocityField(d, spec.obs_dim, spec.hidden_dims)  # v_dec(x, t; s)
        self.latent_policy = (
            VelocityField(d, spec.obs_dim, spec.hidden_dims) if spec.latent_policy else None
        )  # v_pol(w, t; s)
        # FQL's one-step policy mu_w(s, z) (eq. 51): acts alone; the decoder is
        # its distillation target
        self.onestep = (
            OneStepPolicy(d, spec.obs_dim, spec.hidden_dims) if spec.acting == "one_step" else None
        )
        # DSRL's latent policy: a squashed Gaussian over the N(0, I) decoder's
        # latent, bounded by sigma_z
        self.latent_actor = (
            GaussianActor(d, spec.obs_dim, spec.hidden_dims)
            if spec.acting == "squashed_gaussian"
            else None
        )
        # IFQL acts by rejection sampling (eq. 55): the critic ensemble travels with the policy
        self.critic = (
            Critic(spec.obs_dim, d, spec.hidden_dims, spec.num_critics)
            if spec.acting == "rejection"
            else None
        )
        # QAM-E's edit policy: a squashed Gaussian on (s, a_flow), scaled by sigma_a,
        # added to the flow's chunk
        self.edit_actor = (
            GaussianActor(d, spec.obs_dim + d, spec.hidden_dims) if spec.edit_scale > 0 else None
        )

    # -- the pieces, also used by the agents' losses ---------------------------------------------
    def decode(self, z: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """``mu_dec(z; s)``: 10 Euler steps from latent to flattened chunk, unclipped (eq. 47)."""
        return euler_integrate(lambda x, t: self.decoder(x, t, s), z, self.spec.flow_steps)

    def latent_ode(self, w: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
        """``mu_pol(w; s)``: the latent policy's flow map at ``t = 1`` (eq. 10); ReFORM integrates
        it with the reflected Euler step (eq. 41)."""
        if self.spec.latent_map == "reflect":
            return reflected_euler_integrate(
                lambda x, t: self.latent_policy(x, t, s),
                w,
                self.spec.flow_steps,
                self.spec.ball_radius,
            )
        return euler_integrate(lambda x, t: self.latent_policy(x, t, s), w, self.spec.flow_steps)

    def to_ball(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.spec.latent_map == "tanh_squash":
            return tanh_radial_squash(z, self.spec.ball_radius), torch.zeros(
                z.shape[0], dtype=torch.bool, device=z.device
            )
        return project_to_ball(z, self.spec.ball_radius)

    def draw_noise(
        self,
        n: int,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
        device=None,
    ) -> torch.Tensor:
        """The only random draw of acting: ``w ~ q_B`` (latent policy), ``z ~ q_L`` (BC: the ball,
        FQL: ``N(0, I)``), or zeros in the deterministic mode."""
        d, spec = self.spec.latent_dim, self.spec
        if (
            self.edit_actor is not None
        ):  # QAM-E: (flow noise x_0 ~ N(0, I), edit noise eps ~ N(0, I)), (n, 2d)
            if deterministic:
                return torch.zeros(n, 2 * d, device=device)
            return torch.randn(n, 2 * d, generator=generator, device=device)
        if deterministic:
            return torch.zeros(n, d, device=device)  # (rejection: one candidate per state, z = 0)
        if (
            self.latent_policy is not None and spec.base_prior == "ball"
        ):  # ReFORM's code: w ~ U(B_l^d)
            return sample_uniform_ball(n, d, spec.ball_radius, generator=generator, device=device)
        if self.latent_policy is not None:
            return spec.sigma0 * torch.randn(n, d, generator=generator, device=device)
        if spec.acting == "rejection":  # N candidates per state, flattened (n * N, d)
            return torch.randn(n * spec.num_samples, d, generator=generator, device=device)
        if spec.latent_prior == "gaussian":
            return torch.randn(n, d, generator=generator, device=device)
        return sample_uniform_ball(n, d, spec.ball_radius, generator=generator, device=device)

    def latent_from_noise(
        self, w: torch.Tensor, s: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The decoder's latent for noise ``w``: ``proj(mu_pol(w; s))`` with a latent policy, else
        ``w`` itself; and which rows needed projection."""
        if self.latent_policy is None:
            return w, torch.zeros(w.shape[0], dtype=torch.bool, device=w.device)
        return self.to_ball(self.latent_ode(w, s))

    def act_from_noise(self, s: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The deterministic part of acting: flattened chunks ``(B, d)`` in
        [-1, 1] and the projected rows."""
        if self.onestep is not None:  # FQL: a = mu_w(s, w); ReFORM: a = mu_w(s, proj(mu_pol(w; s)))
            z, outside = self.latent_from_noise(w, s)
            return self.onestep(s, z).clamp(-1.0, 1.0), outside
        if self.critic is not None:
            return self.rejection_sample(s, w), torch.zeros(
                s.shape[0], dtype=torch.bool, device=s.device
            )
        if self.latent_actor is not None:
            z = self.squashed_latent(s, w)
            return self.decode(z, s).clamp(-1.0, 1.0), torch.zeros(
                s.shape[0], dtype=torch.bool, device=s.device
            )
        if self.edit_actor is not None:
            d = self.spec.latent_dim
            a = self.decode(w[:, :d], s).clamp(-1.0, 1.0)
            return self.edited(s, a, w[:, d:]), torch.zeros(
                s.shape[0], dtype=torch.bool, device=s.device
            )
        z, outside = self.latent_from_noise(w, s)
        return self.decode(z, s).clamp(-1.0, 1.0), outside

    def edited(self, s: torch.Tensor, a: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """QAM-E: ``clip(a + sigma_a tanh(mu + sigma eps))``,
        ``(mu, log sigma) = edit_actor(s, a)``."""
        mu, log_std = self.edit_actor(torch.cat([s, a], -1))
        return (a + self.spec.edit_scale * torch.tanh(mu + log_std.exp() * eps)).clamp(-1.0, 1.0)

    def squashed_latent(self, s: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
        """DSRL: ``z = sigma_z tanh(mu(s) + sigma(s) eps)``, ``eps ~ N(0, I)``
        (``eps = 0``: ``sigma_z tanh(mu(s))``)."""
        mu, log_std = self.latent_actor(s)
        return self.spec.latent_scale * torch.tanh(mu + log_std.exp() * eps)

    def rejection_sample(self, s: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        """Eq. 55: ``a* = argmax_i Qbar(s, a_i)``, ``a_i = clip(mu_dec(z_i; s))``, ``z_i`` the ``N``
        rows of ``w`` per state (``(B * N, d)``; all zeros in the
        deterministic mode: one candidate)."""
        b, n_cand = s.shape[0], w.shape[0] // s.shape[0]
        s_rep = s.repeat_interleave(n_cand, 0)
        a = self.decode(w, s_rep).clamp(-1.0, 1.0)
        qs = self.critic(s_rep, a)
        q = (qs.min(0).values if self.spec.rejection_q == "min" else qs.mean(0)).view(b, n_cand)
        best = q.argmax(-1)
        return a.view(b, n_cand, -1)[torch.arange(b, device=s.device), best]

    def sample_latent(
        self, s: torch.Tensor, deterministic: bool = False, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Latent ``z`` in the ball for each state, and which samples needed projection."""
        return self.latent_from_noise(
            self.draw_noise(s.shape[0], deterministic, generator, s.device), s
        )

    @torch.no_grad()
    def act(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Action chunks ``(B, h, A)`` clipped to [-1, 1], and ``{'projected_fraction': ...}``."""
        w = self.draw_noise(obs.shape[0], deterministic, generator, obs.device)
        a, outside = self.act_from_noise(obs, w)
        return a.view(obs.shape[0], self.spec.horizon, self.spec.action_dim), {
            "projected_fraction": outside.float().mean().item()
        }


# -- files ---------------------------------------------------------------------------------------


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def sha256_file(path: str | Path) -> str:
    """The whole file's sha256 (the data tools' torch-free ``file_sha256``)."""
    return file_sha256(str(path))


def write_checksums(directory: str | Path, names: list[str] | None = None) -> None:
    """``directory/SHA256SUMS`` over ``names`` (default: every regular file but itself), written
    atomically; ``sha256sum -c SHA256SUMS`` checks it without this project."""
    directory = Path(directory)
    names = sorted(
        names
        if names is not None
        else [
            p.name
            for p in directory.iterdir()
            if p.is_file() and p.name != CHECKSUMS and not p.name.startswith(".")
        ]
    )
    text = "".join(f"{sha256_file(directory / n)}  {n}\n" for n in names)
    _atomic_write_bytes(directory / CHECKSUMS, text.encode())


def verify_checksums(directory: str | Path, required: tuple[str, ...] = ()) -> bool:
    """Check ``directory/SHA256SUMS``; ``False`` if the directory has none (a legacy folder). Raises
    ``CheckpointError`` naming the first file that is missing or differs, or a
    required file not listed."""
    directory = Path(directory)
    manifest = directory / CHECKSUMS
    if not manifest.is_file():
        return False
    listed: dict[str, str] = {}
    for line in manifest.read_text(errors="replace").splitlines():
        digest, sep, name = line.partition("  ")
        if not sep or len(digest) != 64:
            raise CheckpointError(f"{manifest}: malformed line {line[:80]!r}")
        listed[name] = digest
    for name in required:
        if name not in listed:
            raise CheckpointError(f"{manifest}: does not cover {name}")
    for name, digest in listed.items():
        path = directory / name
        if not path.is_file():
            raise CheckpointError(f"{path}: missing (listed in {CHECKSUMS})")
        if sha256_file(path) != digest:
            raise CheckpointError(f"{path}: sha256 mismatch (truncated or modified file)")
    return True


def write_policy_files(
    directory: str | Path, policy: ChunkPolicy, metadata: dict[str, Any]
) -> None:
    """Write ``policy.safetensors`` + ``policy.json`` into ``directory`` (each file atomically),
    then ``SHA256SUMS`` over every file there."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".policy.", suffix=".safetensors")
    os.close(fd)
    try:
        save_file(tensors, tmp)
        with open(tmp, "rb") as f:
            digest = hashlib.sha256(f.read()).hexdigest()
        os.replace(tmp, directory / POLICY_WEIGHTS)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    doc = {
        "format": POLICY_FORMAT,
        "spec": policy.spec.to_json(),
        "weights_sha256": digest,
        "metadata": metadata,
    }
    _atomic_write_bytes(directory / POLICY_SPEC, json.dumps(doc, indent=2, sort_keys=True).encode())
    write_checksums(directory)


def resolve_policy_dir(path: str | Path) -> Path:
    """A policy directory from what a user may pass: the directory, its ``policy.json``, a run
    directory (its latest checkpoint) or a run's ``checkpoints/latest`` pointer file."""
    path = Path(path)
    if path.is_file() and path.name == "latest":
        return path.parent / path.read_text().strip()
    if path.is_file():
        return path.parent
    if path.is_dir() and not (path / POLICY_SPEC).exists():
        for pointer in (path / "latest", path / "checkpoints" / "latest"):
            if pointer.is_file():
                return pointer.parent / pointer.read_text().strip()
    return path


def load_policy(path: str | Path, device: str = "cpu") -> tuple[ChunkPolicy, dict[str, Any]]:
    """Load a policy directory (or its ``policy.json``). Raises ``CheckpointError`` (one line)."""
    directory = resolve_policy_dir(path)
    spec_path, weights_path = directory / POLICY_SPEC, directory / POLICY_WEIGHTS
    if not directory.exists():
        raise CheckpointError(f"checkpoint not found: {directory}")
    if not spec_path.is_file() or not weights_path.is_file():
        raise CheckpointError(
            f"{directory} is not a policy checkpoint (needs {POLICY_SPEC} and {POLICY_WEIGHTS})"
        )
    # a legacy folder has no SHA256SUMS: only the weights' sha256 in policy.json (below) is checked,
    # if there; said once the folder has loaded, so a folder that fails says one line, its error
    verified = verify_checksums(directory, required=(POLICY_SPEC, POLICY_WEIGHTS))
    try:
        doc = json.loads(spec_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(
            f"{spec_path}: corrupt JSON ({e.msg if hasattr(e, 'msg') else e})"
        ) from None
    if not isinstance(doc, dict) or doc.get("format") != POLICY_FORMAT:
        raise CheckpointError(
            f"{spec_path}: unknown format "
            f"{doc.get('format') if isinstance(doc, dict) else None!r}, expected {POLICY_FORMAT!r}"
        )
    try:
        spec = PolicySpec.from_json(doc["spec"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{spec_path}: bad policy spec ({e})") from None
    raw = weights_path.read_bytes()
    if doc.get("weights_sha256") and hashlib.sha256(raw).hexdigest() != doc["weights_sha256"]:
        raise CheckpointError(f"{weights_path}: sha256 mismatch (truncated or modified file)")
    try:
        tensors = load_file(str(weights_path), device=device)
    except Exception as e:  # noqa: BLE001 - safetensors raises its own types for bad headers
        raise CheckpointError(
            f"{weights_path}: unreadable safetensors ({str(e).splitlines()[0]})"
        ) from None
    policy = ChunkPolicy(spec)
    tensors = _as_float32(weights_path, tensors)
    _check_tensor_names_and_shapes(weights_path, policy.state_dict(), tensors)
    try:
        policy.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise CheckpointError(
            f"{weights_path}: weights do not match the spec ({str(e).splitlines()[0]}; "
            f"{len(tensors)} tensors)"
        ) from None
    for name, t in tensors.items():
        if not torch.isfinite(t).all():
            raise CheckpointError(f"{weights_path}: non-finite values in {name}")
    if not verified:
        warn_once(f"{directory}: no {CHECKSUMS}: the policy files are unverified")
    policy.to(device).eval()
    return policy, doc.get("metadata", {})


def _as_float32(weights_path: Path, tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The policy file's tensors in float32, as the spec says they are: float16, bfloat16 or
    float64 ones are converted, with one warning line; any other dtype is a CheckpointError."""
    other = {n: t.dtype for n, t in tensors.items() if t.dtype != torch.float32}
    if not other:
        return tensors
    bad = {n: d for n, d in other.items() if not d.is_floating_point}
    if bad:
        name, dtype = next(iter(bad.items()))
        raise CheckpointError(
            f"{weights_path}: tensor {name} is {str(dtype).replace('torch.', '')}, "
            "the policy format stores float32 weights"
        )
    kinds = sorted({str(d).replace("torch.", "") for d in other.values()})
    warn_once(
        f"{weights_path}: {len(other)} of {len(tensors)} tensors stored as {'/'.join(kinds)}, "
        "the policy format says float32: converted to float32"
    )
    return {n: t.float() for n, t in tensors.items()}


def _check_tensor_names_and_shapes(
    weights_path: Path, expected: dict[str, torch.Tensor], tensors: dict[str, torch.Tensor]
) -> None:
    """CheckpointError naming the first tensor the spec's networks lack, have but the file does
    not, or have in another shape (with both shapes)."""
    missing = [n for n in expected if n not in tensors]
    if missing:
        raise CheckpointError(
            f"{weights_path}: tensor {missing[0]} of the spec's networks is not in the file "
            f"({len(missing)} missing)"
        )
    extra = [n for n in tensors if n not in expected]
    if extra:
        raise CheckpointError(
            f"{weights_path}: tensor {extra[0]} is not part of the spec's networks "
            f"({len(extra)} unexpected)"
        )
    for n, t in expected.items():
        if tuple(tensors[n].shape) != tuple(t.shape):
            raise CheckpointError(
                f"{weights_path}: tensor {n} has shape {list(tensors[n].shape)}, the spec's "
                f"networks need {list(t.shape)} (policy.json and the weights disagree)"
            )


def weights_digest(path: str | Path) -> str:
    doc = json.loads((resolve_policy_dir(path) / POLICY_SPEC).read_text())
    return doc.get("weights_sha256", "")
