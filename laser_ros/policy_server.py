"""The policy node's logic, free of any ROS API: validate an observation, act, validate the action.

``PolicyServer.answer(obs)`` returns an action chunk ``(h, A)`` that is finite and inside
``[-1, 1]``, or raises ``InputRejected`` with a one-line reason. The chunk comes from the
deployable ``ChunkPolicy`` (latent flow policy, then flow decoder, then clip); its sampling noise
comes from a generator seeded by the node's ``seed`` parameter, so a run over DDS draws exactly
what an in-process evaluation with the same seed draws.

``FleetServer`` serves N robots with one policy (``laser_policy_node -p robots:=N``): per robot a
``PolicyServer`` (its own generator, seeded ``seed_i``, its counters and latencies), and one
forward pass for the observations of a tick, each robot's noise drawn from its own generator in
its own arrival order, so robot ``i`` gets what a single-robot server with ``seed_i`` sends.
"""
from __future__ import annotations

import time
from collections import Counter, deque

import numpy as np
import torch

from laser_train.policy import ChunkPolicy


class InputRejected(ValueError):
    """An observation (or a produced action) the server refuses; the message is one line."""


class PolicyServer:
    def __init__(self, policy: ChunkPolicy, *, deterministic: bool = False, seed: int = 0,
                 device: str = "cpu", latency_window: int = 1000):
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

    def _reject(self, kind: str, reason: str) -> InputRejected:
        self.rejected[kind] += 1
        self.last_rejection = reason
        return InputRejected(reason)

    def validate(self, observation) -> torch.Tensor:
        """An observation vector -> the network's input ``(1, obs_dim)`` (float32), or InputRejected."""
        obs = np.asarray(observation, dtype=np.float64).reshape(-1)
        if obs.shape[0] != self.spec.obs_dim:
            raise self._reject("wrong_size", f"observation has {obs.shape[0]} values, the policy expects {self.spec.obs_dim}")
        if not np.isfinite(obs).all():
            bad = int(np.flatnonzero(~np.isfinite(obs))[0])
            raise self._reject("non_finite", f"observation value {bad} is {obs[bad]}")
        big = np.abs(obs) > np.finfo(np.float32).max   # finite in float64, inf in the float32 network
        if big.any():
            bad = int(np.flatnonzero(big)[0])
            raise self._reject("out_of_range", f"observation value {bad} is {obs[bad]:g}, beyond float32's range")
        return torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)

    def check(self, out: np.ndarray) -> np.ndarray:
        """A produced chunk ``(h, A)``, returned if finite and in [-1, 1], else InputRejected (bad_action)."""
        # The policy clips, but a deployed node checks again: a non-finite weight path must never
        # reach the robot.
        if not np.isfinite(out).all() or np.abs(out).max() > 1.0:
            raise self._reject("bad_action", "policy produced a non-finite or out-of-range action; not published")
        return out

    def record(self, t0: float, projected_fraction: float) -> None:
        """Count an answered observation whose handling started at ``t0`` (``time.perf_counter``)."""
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
        if not self.latencies_s:
            return {}
        lat = np.asarray(self.latencies_s) * 1e3
        return {"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                "max_ms": float(lat.max()), "mean_ms": float(lat.mean())}


class FleetServer:
    """N robots, one policy: ``answer_batch`` answers the observations of one tick in one pass.

    ``actor(obs (B, obs_dim), w) -> (chunks (B, h * A), projected (B,))`` is the deterministic part
    of acting for a batch (``laser_ros.fleet.FleetActor``); ``w`` stacks each observation's noise,
    drawn by ``policy.draw_noise(1, ...)`` from its robot's generator in arrival order: exactly
    the draws ``PolicyServer.answer`` makes, so a robot's chunks equal a single-robot server's with
    its seed whenever ``actor`` equals batch-1 acting row for row (``batching`` exact).
    Validation and the action check are each robot's ``PolicyServer``'s, counted on that robot: a
    rejected observation draws no noise and does not enter the batch.
    """

    def __init__(self, policy: ChunkPolicy, actor, *, seeds: list[int], deterministic: bool = False,
                 device: str = "cpu", latency_window: int = 1000):
        self.robots = [PolicyServer(policy, deterministic=deterministic, seed=int(s), device=device,
                                    latency_window=latency_window) for s in seeds]
        self.policy = self.robots[0].policy if self.robots else policy
        self.spec = policy.spec
        self.actor = actor
        self.deterministic = deterministic
        self.device = device
        self.batches = 0
        self.batched_observations = 0
        self.largest_batch = 0

    def answer_batch(self, items: list[tuple[int, object, float]]) -> list[np.ndarray | InputRejected]:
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
            chunks = chunks.view(len(rows), self.spec.horizon, self.spec.action_dim).double().cpu().numpy()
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
        lat = [x for srv in self.robots for x in srv.latencies_s]
        if not lat:
            return {}
        a = np.asarray(lat) * 1e3
        return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)),
                "max_ms": float(a.max()), "mean_ms": float(a.mean())}
