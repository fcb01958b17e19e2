"""The policy node's logic, free of any ROS API: validate an observation, act, validate the action.

``PolicyServer.answer(obs)`` returns an action chunk ``(h, A)`` that is finite and inside
``[-1, 1]``, or raises ``InputRejected`` with a one-line reason. The chunk comes from the
deployable ``ChunkPolicy`` (latent flow policy, then flow decoder, then clip); its sampling noise
comes from a generator seeded by the node's ``seed`` parameter, so a run over DDS draws exactly
what an in-process evaluation with the same seed draws.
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

    def answer(self, observation) -> np.ndarray:
        """One observation vector -> one action chunk ``(h, action_dim)`` (float64, in [-1, 1])."""
        t0 = time.perf_counter()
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
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device).unsqueeze(0)
        chunk, info = self.policy.act(x, self.deterministic, self.generator)
        out = chunk[0].double().cpu().numpy()
        # The policy clips, but a deployed node checks again: a non-finite weight path must never
        # reach the robot.
        if not np.isfinite(out).all() or np.abs(out).max() > 1.0:
            raise self._reject("bad_action", "policy produced a non-finite or out-of-range action; not published")
        self.projected += info["projected_fraction"]
        self.answered += 1
        self.latencies_s.append(time.perf_counter() - t0)
        return out

    def latency_stats_ms(self) -> dict[str, float]:
        if not self.latencies_s:
            return {}
        lat = np.asarray(self.latencies_s) * 1e3
        return {"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                "max_ms": float(lat.max()), "mean_ms": float(lat.mean())}
