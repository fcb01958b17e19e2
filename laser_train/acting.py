"""Acting for a deployed policy, free of any ROS API: what the policy nodes call.

The node layer (``laser_ros``) imports no torch; every torch step of serving a policy is here:

* ``PolicyServer.answer(obs)``: validate one observation, act, check the action chunk ``(h, A)``
  (finite and in ``[-1, 1]``, else ``InputRejected`` with a one-line reason). Its noise
  ``w ~ q_B`` comes from ``torch.Generator().manual_seed(seed)``, one draw per answered
  observation, so a run over DDS draws exactly what an in-process evaluation with that seed draws;
* ``build_traced_policy``: the deterministic part of acting (``ChunkPolicy.act_from_noise``) traced
  once at batch 1 and checked bit for bit against eager acting (the node's ``fast_path``);
* ``FleetServer`` and ``build_fleet_actor``: N robots, one policy, one forward pass per tick, each
  robot's noise from its own generator; the batched function row-exact (``exact``), plain batched
  matmuls (``fast``) or one pass per observation (``none``), checked at start-up;
* ``load_policy_server``: a policy directory -> a checked server on the eager, traced or ONNX path.
"""

from __future__ import annotations

import copy
import time
import warnings
from collections import Counter, deque
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.nn.functional as F

from .policy import (
    POLICY_SPEC,
    ChunkPolicy,
    CheckpointError,
    load_policy,
    resolve_policy_dir,
    weights_digest,
)

FAST_ATOL = 1e-4  # as the ONNX export's parity check
# ATen's baddbmm runs one MKL addmm per batch item (the kernel F.linear runs at batch 1) only
# when an item's product has at least this many multiply-adds; smaller ones take a naive loop
ATEN_SMALL_BMM = 400


def one_line(text: Any, limit: int = 300) -> str:
    """``text`` on one line of at most ``limit`` characters."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


# ---------------------------------------------------------------------------- one robot


class InputRejected(ValueError):
    """An observation (or a produced action) the server refuses; the message is one line."""


class PolicyServer:
    def __init__(
        self,
        policy: ChunkPolicy,
        *,
        deterministic: bool = False,
        seed: int = 0,
        device: str = "cpu",
        latency_window: int = 1000,
    ):
        self.policy = policy.to(device).eval()
        self.spec = policy.spec
        self.device = device
        self.deterministic = deterministic
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.answered = 0
        self.rejected: Counter[str] = Counter()
        self.last_rejection = ""
        self.latencies_s: deque[float] = deque(maxlen=latency_window)
        self.projected = 0.0
        # the training observations' range (policy.json's metadata), see set_observation_range
        self.range_low: np.ndarray | None = None
        self.range_high: np.ndarray | None = None
        self.refuse_outside_range = False
        self.outside_range = 0  # observations far outside it (answered unless refused)
        # a policy trained on a robot's own units (laser_train.no_simulator): chunk -> robot units
        self.action_low: np.ndarray | None = None
        self.action_high: np.ndarray | None = None
        self.last_outside = ""
        self.last_checked_outside = ""  # the observation just validated, when it was outside

    def set_observation_range(self, observation_range: Any, *, refuse: bool = False) -> None:
        """Know the training data's per-dimension ``[low, high]`` (``{'low': [...], 'high':
        [...]}``; None: unknown, an older policy file). An observation more than one data span
        (at least 1.0) beyond it on any dimension is *far outside*: counted
        (``outside_range``), and refused when ``refuse``. Raises ValueError (one line) for a
        range of the wrong size or with non-finite or inverted bounds."""
        self.refuse_outside_range = bool(refuse)
        if observation_range is None:
            self.range_low = self.range_high = None
            return
        try:
            low = np.asarray(observation_range["low"], dtype=np.float64).reshape(-1)
            high = np.asarray(observation_range["high"], dtype=np.float64).reshape(-1)
        except (KeyError, TypeError, ValueError):
            raise ValueError("observation_range must hold lists 'low' and 'high'") from None
        n = self.spec.obs_dim
        if low.shape != (n,) or high.shape != (n,):
            raise ValueError(
                f"observation_range has {low.size}/{high.size} bounds, the policy observes {n}"
            )
        if not (np.isfinite(low).all() and np.isfinite(high).all() and (low <= high).all()):
            raise ValueError("observation_range bounds must be finite with low <= high")
        margin = np.maximum(high - low, 1.0)
        self.range_low, self.range_high = low - margin, high + margin

    def set_action_scale(self, scale: Any) -> None:
        """Answer in the robot's units: ``a = low + (a' + 1) (high - low) / 2`` per dimension for
        a policy file whose ``action_scale`` says its actions were mapped from the data's
        ``[low, high]`` into [-1, 1] (None: the policy's own [-1, 1] range). ValueError (one line)
        for bounds of the wrong size, non-finite or not increasing."""
        if scale is None:
            self.action_low = self.action_high = None
            return
        try:
            low = np.asarray(scale["low"], dtype=np.float64).reshape(-1)
            high = np.asarray(scale["high"], dtype=np.float64).reshape(-1)
        except (KeyError, TypeError, ValueError):
            raise ValueError("action_scale must hold lists 'low' and 'high'") from None
        n = self.spec.action_dim
        if low.shape != (n,) or high.shape != (n,):
            raise ValueError(f"action_scale has {low.size}/{high.size} bounds, actions have {n}")
        if not (np.isfinite(low).all() and np.isfinite(high).all() and (low < high).all()):
            raise ValueError("action_scale bounds must be finite with low < high")
        self.action_low, self.action_high = low, high

    def _reject(self, kind: str, reason: str) -> InputRejected:
        self.rejected[kind] += 1
        self.last_rejection = reason
        return InputRejected(reason)

    def validate(self, observation) -> torch.Tensor:
        """An observation vector -> the network's input ``(1, obs_dim)`` (float32), or
        InputRejected."""
        obs = np.asarray(observation, dtype=np.float64).reshape(-1)
        if obs.shape[0] != self.spec.obs_dim:
            raise self._reject(
                "wrong_size",
                f"observation has {obs.shape[0]} values, the policy expects {self.spec.obs_dim}",
            )
        if not np.isfinite(obs).all():
            bad = int(np.flatnonzero(~np.isfinite(obs))[0])
            raise self._reject("non_finite", f"observation value {bad} is {obs[bad]}")
        # finite in float64, inf in the float32 network
        big = np.abs(obs) > np.finfo(np.float32).max
        if big.any():
            bad = int(np.flatnonzero(big)[0])
            raise self._reject(
                "out_of_range", f"observation value {bad} is {obs[bad]:g}, beyond float32's range"
            )
        self.last_checked_outside = self._outside(obs)
        if self.last_checked_outside:
            self.outside_range += 1
            self.last_outside = self.last_checked_outside
            if self.refuse_outside_range:
                raise self._reject("outside_training_range", self.last_checked_outside)
        return torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)

    def _outside(self, obs: np.ndarray) -> str:
        """'' or one line naming the first dimension far outside the training data's range (with
        no range known: beyond 1e6, where no OGBench state or robot state in SI units lies)."""
        if self.range_low is None or self.range_high is None:
            far = np.abs(obs) > 1e6
            if not far.any():
                return ""
            i = int(np.flatnonzero(far)[0])
            return f"observation value {i} is {obs[i]:g}, far beyond any state a policy observes"
        far = (obs < self.range_low) | (obs > self.range_high)
        if not far.any():
            return ""
        i = int(np.flatnonzero(far)[0])
        return (
            f"observation value {i} is {obs[i]:g}, far outside the training data's "
            f"[{self.range_low[i]:g}, {self.range_high[i]:g}] (range plus one span)"
        )

    def check(self, out: np.ndarray) -> np.ndarray:
        """A produced chunk ``(h, A)``, returned if finite and in [-1, 1] (then in the robot's
        units where the policy has an ``action_scale``), else InputRejected (bad_action)."""
        # The policy clips, but a deployed node checks again: a non-finite weight path must never
        # reach the robot.
        if not np.isfinite(out).all() or np.abs(out).max() > 1.0:
            if self.last_checked_outside:  # the input's fault, counted as the input's
                raise self._reject(
                    "out_of_range",
                    f"{self.last_checked_outside}: the policy's answer to it was not finite; "
                    "not published",
                )
            raise self._reject(
                "bad_action", "policy produced a non-finite or out-of-range action; not published"
            )
        if self.action_low is not None and self.action_high is not None:  # the robot's units
            return self.action_low + (out + 1.0) * 0.5 * (self.action_high - self.action_low)
        return out

    def record(self, t0: float, projected_fraction: float) -> None:
        """Count an answered observation whose handling started at ``t0``
        (``time.perf_counter``)."""
        self.projected += projected_fraction
        self.answered += 1
        self.latencies_s.append(time.perf_counter() - t0)

    def answer(self, observation) -> np.ndarray:
        """One observation vector -> one action chunk ``(h, action_dim)`` (float64, in [-1, 1])."""
        t0 = time.perf_counter()
        x = self.validate(observation)
        chunk, info = self.policy.act(x, self.deterministic, self.generator)
        out = self.check(chunk[0].double().cpu().numpy())
        self.record(t0, info["projected_fraction"])
        return out

    def latency_stats_ms(self) -> dict[str, float]:
        return _latency_stats_ms(self.latencies_s)


def _latency_stats_ms(latencies_s) -> dict[str, float]:
    if not latencies_s:
        return {}
    lat = np.asarray(latencies_s) * 1e3
    return {
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "max_ms": float(lat.max()),
        "mean_ms": float(lat.mean()),
    }


def carry_state(old: PolicyServer, new: PolicyServer) -> None:
    """A swapped-in server continues the old one's noise stream and counters: the draws stay
    one per answered observation, in arrival order, across the swap."""
    new.generator.set_state(old.generator.get_state())
    new.rejected, new.last_rejection = old.rejected, old.last_rejection
    new.latencies_s, new.answered, new.projected = old.latencies_s, old.answered, old.projected


# ---------------------------------------------------------------------------- fast path (batch 1)


class _ActCore(torch.nn.Module):
    """``(obs, w) -> policy.act_from_noise(obs, w)`` as a module (what is traced)."""

    def __init__(self, pol: Any) -> None:
        super().__init__()
        self.pol = pol

    def forward(self, obs: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.pol.act_from_noise(obs, w)  # every acting kind: flow, one-step


class TracedChunkPolicy(torch.nn.Module):
    """``act(obs, deterministic, generator)`` with ChunkPolicy's exact noise draws; batch 1
    goes through the traced core, anything else through the eager policy."""

    def __init__(self, pol: Any, traced: Any, w_shape: Any) -> None:
        super().__init__()
        self.eager = pol
        self.traced = traced
        self.spec = pol.spec
        self.w_shape = w_shape

    def _latent_noise(
        self, obs: torch.Tensor, deterministic: bool, generator: torch.Generator | None
    ) -> torch.Tensor:
        # exactly ChunkPolicy.act's draws
        return self.eager.draw_noise(obs.shape[0], deterministic, generator, obs.device)

    @torch.no_grad()
    def act_from_noise(
        self, obs: torch.Tensor, w: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The deterministic part, as ChunkPolicy's: traced at batch 1, else eager."""
        if obs.shape[0] != 1 or w.shape != self.w_shape:
            return self.eager.act_from_noise(obs, w)
        return self.traced(obs, w)

    @torch.no_grad()
    def act(
        self,
        obs: torch.Tensor,
        deterministic: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        if obs.shape[0] != 1:
            return self.eager.act(obs, deterministic, generator)
        w = self._latent_noise(obs, deterministic, generator)
        if w.shape != self.w_shape:  # traced for one shape of noise (e.g. rejection's N candidates)
            a, outside = self.eager.act_from_noise(obs, w)
            return a.view(1, self.spec.horizon, self.spec.action_dim), {
                "projected_fraction": outside.float().mean().item()
            }
        a, outside = self.traced(obs, w)
        return a.view(1, self.spec.horizon, self.spec.action_dim), {
            "projected_fraction": outside.float().mean().item()
        }


def _trace_matches_eager(
    core: Any, traced: Any, obs_dim: int, w_shape: Any, gen: torch.Generator, dev: Any, checks: int
) -> bool:
    """Whether ``traced`` equals ``core`` bit for bit on ``checks`` random (obs, w) of growing
    scale."""
    for i in range(checks):
        scale = 3.0 * i
        o = scale * torch.randn(1, obs_dim, generator=gen, device=dev)
        w = (1.0 + scale) * torch.randn(w_shape, generator=gen, device=dev)
        ref_a, ref_out = core(o, w)
        got_a, got_out = traced(o, w)
        if not (torch.equal(ref_a, got_a) and torch.equal(ref_out, got_out)):
            return False
    return True


def build_traced_policy(policy: Any, *, checks: int = 4, warmup: int = 3) -> tuple[Any, str]:
    """A drop-in for ``policy`` (a ChunkPolicy) whose ``act`` at batch 1 runs a traced function,
    or ``(None, reason)`` when tracing fails or the traced outputs differ from eager ones."""
    spec = policy.spec
    policy = policy.eval()
    core = _ActCore(policy).eval()
    dev = next(policy.parameters()).device
    gen = torch.Generator(device=dev).manual_seed(12345)
    obs0 = torch.randn(1, spec.obs_dim, generator=gen, device=dev)
    w0 = torch.randn(policy.draw_noise(1, False, gen, dev).shape, generator=gen, device=dev)
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            traced = torch.jit.trace(core, (obs0, w0), check_trace=False)
            for _ in range(warmup):  # the profiling executor optimises after the first runs
                traced(obs0, w0)
            if not _trace_matches_eager(core, traced, spec.obs_dim, w0.shape, gen, dev, checks):
                return None, "traced outputs differ from eager ones"
    except Exception as e:  # noqa: BLE001  (tracing is an optimisation: never fatal)
        return None, f'tracing failed: {one_line(f"{type(e).__name__}: {e}", 160)}'
    return TracedChunkPolicy(policy, traced, w0.shape), "traced"


# ---------------------------------------------------------------------------- fleet batching


class RowwiseLinear(torch.nn.Module):
    """A ``Linear`` that computes each row of a batch as its own batch-1 product."""

    def __init__(self, lin: torch.nn.Linear) -> None:
        super().__init__()
        self.weight, self.bias = lin.weight, lin.bias
        self.small = lin.in_features * lin.out_features < ATEN_SMALL_BMM

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.small:
            return torch.cat(
                [F.linear(x[i : i + 1], self.weight, self.bias) for i in range(x.shape[0])]
            )
        b, (n, k) = x.shape[0], self.weight.shape
        bias = self.bias if self.bias is not None else x.new_zeros(n)
        return torch.baddbmm(
            bias.expand(b, 1, n), x.unsqueeze(1), self.weight.t().expand(b, k, n)
        ).squeeze(1)


def rowwise_copy(policy: Any) -> tuple[Any, bool]:
    """A copy of ``policy`` (sharing its weights) whose ``Linear`` layers compute each row of a
    batch as its own batch-1 product, and whether every layer does it in one op (traceable).

    A layer of ``K * N >= ATEN_SMALL_BMM`` weights is one ``baddbmm`` over the batch with the
    weight expanded (stride 0): one ``addmm`` per row, as ``F.linear`` at batch 1; a smaller one
    is ``F.linear`` row by row (its few multiply-adds cost less than the ops)."""
    # the copy's modules, not its tensors: weights stay shared with the node's policy
    memo = {id(t): t for t in [*policy.parameters(), *policy.buffers()]}
    twin = copy.deepcopy(policy, memo)
    one_op = True
    for m in list(twin.modules()):
        for name, child in list(m.named_children()):
            if isinstance(child, torch.nn.Linear):
                setattr(m, name, RowwiseLinear(child))
                one_op = one_op and not getattr(m, name).small
    return twin.eval(), one_op


def _traced(fn_module: Any, obs: Any, w: Any) -> Any:
    """``torch.jit.trace`` of ``fn_module(obs, w)``; the batch size stays dynamic (checked
    after)."""
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        return torch.jit.trace(fn_module, (obs, w), check_trace=False)


class FleetActor:
    """``actor(obs (B, obs_dim), w) -> (chunks (B, h * A), projected (B,))`` for a batch: a batch
    of one through the single-robot node's actor, larger ones through ``batched`` (or row by row
    through the single actor when there is none)."""

    def __init__(
        self, single: Any, batched: Callable[[Any, Any], Any] | None, description: str
    ) -> None:
        self.single = single
        self.batched = batched
        self.description = description

    def __call__(self, obs: Any, w: Any) -> tuple[Any, Any]:
        with torch.no_grad():
            b = obs.shape[0]
            if b == 1:
                return self.single.act_from_noise(obs, w)
            if self.batched is not None:
                return self.batched(obs, w)
            k = w.shape[0] // b  # noise rows per observation (IFQL: N candidates)
            rows = [
                self.single.act_from_noise(obs[i : i + 1], w[i * k : (i + 1) * k]) for i in range(b)
            ]
            return torch.cat([r[0] for r in rows]), torch.cat([r[1] for r in rows])


def check_batched(
    fn: Callable[[Any, Any], Any],
    single: Any,
    policy: Any,
    sizes: list[int],
    exact: bool,
    warmup: int = 3,
) -> tuple[bool, float]:
    """Whether ``fn`` equals batch-1 acting row for row at each batch size of ``sizes`` (bit for
    bit, or to FAST_ATOL), and the largest difference seen."""
    spec = policy.spec
    dev = next(policy.parameters()).device
    gen = torch.Generator(device=dev).manual_seed(54321)
    worst = 0.0
    with torch.no_grad():
        for j, b in enumerate(sizes * 2):  # the second round runs after the JIT's profiling runs
            scale = 3.0 * (j % 3)
            obs = scale * torch.randn(b, spec.obs_dim, generator=gen, device=dev)
            w = (1.0 + scale) * policy.draw_noise(b, False, gen, dev)
            for _ in range(warmup if j == 0 else 1):
                got_a, got_out = fn(obs, w)
            ref_a, ref_out = FleetActor(single, None, "")(obs, w)
            if got_a.shape != ref_a.shape or not torch.equal(got_out.bool(), ref_out.bool()):
                return False, float("inf")
            err = float((got_a.float() - ref_a.float()).abs().max())
            worst = max(worst, err)
            if (exact and not torch.equal(got_a, ref_a)) or err > FAST_ATOL:
                return False, worst
    return True, worst


def _batched_candidates(
    single: Any, policy: Any, batching: str, fast_path: bool, onnx: bool
) -> list[tuple[str, Callable[[], Callable[[Any, Any], Any]]]]:
    """The batched functions to try, best first, each as (name, a maker of the function)."""
    if onnx:  # one session run for the batch (B is dynamic in the export), checked like the rest
        return [("onnxruntime, batched", lambda: single.act_from_noise)]
    candidates: list[tuple[str, Callable[[], Callable[[Any, Any], Any]]]] = []
    twin, one_op = rowwise_copy(policy) if batching == "exact" else (policy, True)
    what = "row-exact batched" if batching == "exact" else "batched matmuls"
    dev = next(policy.parameters()).device
    if fast_path and one_op:  # a trace would unroll a row loop at the traced batch size

        def traced() -> Callable[[Any, Any], Any]:
            g = torch.Generator(device=dev).manual_seed(1)
            o = torch.randn(2, policy.spec.obs_dim, generator=g, device=dev)
            return _traced(_ActCore(twin).eval(), o, policy.draw_noise(2, False, g, dev))

        candidates.append((f"{what}, traced", traced))
    candidates.append((f"{what}, eager", lambda: twin.act_from_noise))
    return candidates


def build_fleet_actor(
    single: Any, batching: str, *, largest: int, fast_path: bool = True, onnx: bool = False
) -> FleetActor:
    """The fleet's actor for ``single`` (the single-robot node's: traced, eager or onnx), checked
    at start-up against batch-1 acting at batch sizes up to ``largest``; falls back to one forward
    pass per observation, which is exact by construction."""
    policy = getattr(single, "eager", single)  # the ChunkPolicy behind a traced or onnx actor
    if batching == "none" or largest < 2:
        return FleetActor(single, None, "one forward pass per observation")
    sizes = sorted({b for b in (2, 3, 5, 8, 13, 32, largest) if b <= largest})
    why = []
    for name, make in _batched_candidates(single, policy, batching, fast_path, onnx):
        try:
            fn = make()
            ok, err = check_batched(fn, single, policy, sizes, exact=(batching == "exact"))
        except Exception as e:  # noqa: BLE001  (batching is an optimisation: never fatal)
            why.append(f'{name}: {one_line(f"{type(e).__name__}: {e}", 120)}')
            continue
        if ok:
            detail = "bit-identical" if batching == "exact" else f"max abs error {err:.1e}"
            return FleetActor(single, fn, f'{name} ({detail} at B = {", ".join(map(str, sizes))})')
        why.append(
            f"{name}: differs from batch-1 acting"
            + ("" if err == float("inf") else f" by {err:.1e}")
        )
    return FleetActor(single, None, f'one forward pass per observation ({"; ".join(why)})')


class FleetServer:
    """N robots, one policy: ``answer_batch`` answers the observations of one tick in one pass.

    ``actor(obs (B, obs_dim), w) -> (chunks (B, h * A), projected (B,))`` is the deterministic part
    of acting for a batch (``FleetActor``); ``w`` stacks each observation's noise, drawn by
    ``policy.draw_noise(1, ...)`` from its robot's generator in arrival order: exactly the draws
    ``PolicyServer.answer`` makes, so a robot's chunks equal a single-robot server's with its seed
    whenever ``actor`` equals batch-1 acting row for row (``batching`` exact).
    Validation and the action check are each robot's ``PolicyServer``'s, counted on that robot: a
    rejected observation draws no noise and does not enter the batch.
    """

    def __init__(
        self,
        policy: ChunkPolicy,
        actor,
        *,
        seeds: list[int],
        deterministic: bool = False,
        device: str = "cpu",
        latency_window: int = 1000,
    ):
        self.robots = [
            PolicyServer(
                policy,
                deterministic=deterministic,
                seed=int(s),
                device=device,
                latency_window=latency_window,
            )
            for s in seeds
        ]
        self.policy = self.robots[0].policy if self.robots else policy
        self.spec = policy.spec
        self.actor = actor
        self.deterministic = deterministic
        self.device = device
        self.batches = 0
        self.batched_observations = 0
        self.largest_batch = 0

    def answer_batch(
        self, items: list[tuple[int, object, float]]
    ) -> list[np.ndarray | InputRejected]:
        """``[(robot, observation, t_received)]`` -> per item its chunk ``(h, A)`` or the
        InputRejected that refused it (latency: ``t_received`` to the checked chunk)."""
        out: list[np.ndarray | InputRejected | None] = [None] * len(items)
        rows, xs, ws = [], [], []
        for k, (i, observation, t0) in enumerate(items):
            srv = self.robots[i]
            try:
                xs.append(srv.validate(observation))
            except InputRejected as e:
                out[k] = e
                continue
            ws.append(self.policy.draw_noise(1, self.deterministic, srv.generator, xs[-1].device))
            rows.append((k, i, t0))
        if rows:
            chunks, outside = self.actor(torch.cat(xs), torch.cat(ws))
            chunks = chunks.view(len(rows), self.spec.horizon, self.spec.action_dim)
            chunks = chunks.double().cpu().numpy()
            outside = outside.float().cpu().numpy()
            for r, (k, i, t0) in enumerate(rows):
                srv = self.robots[i]
                try:
                    out[k] = srv.check(chunks[r])
                except InputRejected as e:
                    out[k] = e
                    continue
                srv.record(t0, float(outside[r]))
            self.batches += 1
            self.batched_observations += len(rows)
            self.largest_batch = max(self.largest_batch, len(rows))
        return out  # type: ignore[return-value]

    def latency_stats_ms(self) -> dict[str, float]:
        """Over every robot's recent latencies."""
        return _latency_stats_ms([x for srv in self.robots for x in srv.latencies_s])


# ---------------------------------------------------------------------------- loading


class DeviceError(ValueError):
    """A ``device`` torch cannot use here (one line; not blamed on the checkpoint)."""


def check_device(device: str) -> None:
    """Raise DeviceError when ``device`` is not a torch device this machine has."""
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError) as e:
        raise DeviceError(f"device {device!r} is not a torch device ({one_line(e, 120)})") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise DeviceError(
                f"device {device!r} is not available here (torch.cuda.is_available()"
                " is False); use device:=cpu"
            )
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise DeviceError(
                f"device {device!r}: this machine has {torch.cuda.device_count()} CUDA device(s)"
            )
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise DeviceError(f"device {device!r} is not available here; use device:=cpu")


def load_error_text(checkpoint: Any, e: BaseException) -> str:
    """The one line a failed load of ``checkpoint`` is reported with."""
    if isinstance(e, (CheckpointError, DeviceError)):
        return one_line(e)
    return f'cannot load {checkpoint}: {one_line(f"{type(e).__name__}: {e}")}'


def load_policy_server(
    checkpoint: str | Path,
    *,
    device: str = "cpu",
    threads: int = 1,
    runtime: str = "torch",
    onnx_file: str = "",
    fast_path: bool = True,
    deterministic: bool = False,
    seed: int = 0,
    refuse_outside_range: bool = False,
) -> tuple[PolicyServer, dict[str, Any], str]:
    """(PolicyServer, metadata, inference path: 'onnx', 'traced' or 'eager (why)') for the policy
    at ``checkpoint``; raises CheckpointError or DeviceError (one line). The server knows the
    training observations' range where policy.json records it (``set_observation_range``)."""
    server, meta, path = _load_policy_server(
        checkpoint, device, threads, runtime, onnx_file, fast_path, deterministic, seed
    )
    try:
        server.set_observation_range(meta.get("observation_range"), refuse=refuse_outside_range)
        server.set_action_scale(meta.get("action_scale"))
    except ValueError as e:
        raise CheckpointError(f"{meta['directory']}/{POLICY_SPEC}: {e}") from None
    return server, meta, path


def _load_policy_server(
    checkpoint: str | Path,
    device: str,
    threads: int,
    runtime: str,
    onnx_file: str,
    fast_path: bool,
    deterministic: bool,
    seed: int,
) -> tuple[PolicyServer, dict[str, Any], str]:
    if runtime not in ("torch", "onnx"):
        raise CheckpointError(f"runtime must be 'torch' or 'onnx', got {runtime!r}")
    check_device(device)
    torch.set_num_threads(max(1, int(threads)))
    policy, meta = load_policy(checkpoint, device=device)
    directory = resolve_policy_dir(checkpoint)
    meta = {**meta, "weights_sha256": weights_digest(directory), "directory": str(directory)}
    if runtime == "onnx":
        from .onnx_policy import OnnxChunkPolicy  # onnxruntime only when asked

        onnx_file = onnx_file or str(directory / "policy.onnx")
        actor = OnnxChunkPolicy(
            onnx_file, policy, meta["weights_sha256"], threads=max(1, int(threads))
        )
        meta["onnx_file"] = onnx_file
        server = PolicyServer(actor, deterministic=deterministic, seed=seed, device=device)
        return server, meta, "onnx"
    traced, why = build_traced_policy(policy) if fast_path else (None, "fast_path off")
    server = PolicyServer(
        traced if traced is not None else policy,
        deterministic=deterministic,
        seed=seed,
        device=device,
    )
    return server, meta, ("traced" if traced is not None else f"eager ({why})")
