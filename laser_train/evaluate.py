"""Evaluation in the OGBench single-task environment (what the paper's success rates mean).

An episode starts from ``env.reset(seed=seed_base + i)``; the policy is queried once per chunk
and its ``h`` actions are executed open loop; the episode ends at success (``terminated``) or at
the horizon (``truncated``). Success is ``info['success']`` at the last step.

In the cube tasks each episode also records where the cube went (``CubeProgress``), so a
failure can be told apart: never touched, pushed but never lifted, lifted but never brought near
the target, or a near miss (``failure_modes``).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")  # never try to open a window for headless evaluation


def make_eval_env(env_name: str):
    """The OGBench single-task env ``env_name`` (no dataset is touched)."""
    with warnings.catch_warnings():  # gymnasium's float32-precision notes on OGBench's spaces
        warnings.simplefilter("ignore")
        import ogbench

        return ogbench.make_env_and_datasets(env_name, env_only=True)


def env_for_policy(env_name: str, spec):
    """``make_eval_env(env_name)`` checked against the policy's ``spec``: a ValueError (one line)
    for an env OGBench does not know or one whose observation/action sizes differ from the
    policy's; a one-time warning when the sizes agree but the policy was trained on another env
    (``policy.json`` records it: say task2 evaluated on task1)."""
    from .policy import env_mismatch, warn_once

    try:
        env = make_eval_env(env_name)
    # gymnasium/OGBench raise several kinds for a name they do not know: one ValueError for all
    except Exception as e:  # noqa: BLE001
        first = (str(e).strip().splitlines() or [type(e).__name__])[0]
        raise ValueError(f"cannot make env {env_name!r}: {first}") from None
    with warnings.catch_warnings():  # the spaces are built on first access: the same notes
        warnings.simplefilter("ignore")
        obs_dim = int(np.prod(env.observation_space.shape))
        action_dim = int(np.prod(env.action_space.shape))
    if (obs_dim, action_dim) != (spec.obs_dim, spec.action_dim):
        raise ValueError(
            f"env {env_name!r} has obs_dim {obs_dim}, action_dim {action_dim}; the "
            f"policy (trained on {spec.env or 'an unrecorded env'}) needs obs_dim "
            f"{spec.obs_dim}, action_dim {spec.action_dim}"
        )
    msg = env_mismatch(spec.env, env_name)
    if msg:
        warn_once(msg)
    return env


def control_dt(env) -> float:
    dt = getattr(env.unwrapped, "control_timestep", None)
    return float(dt()) if callable(dt) else 0.05


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    episode_return: float
    length: int
    time_to_success: int | None  # steps until info['success'] first held
    # cube tasks only (``CubeProgress``), metres; None elsewhere
    cube_moved: float | None = None  # largest distance of the cube from where it started
    cube_lift: float | None = None  # largest height of the cube above where it started
    min_target_distance: float | None = None  # closest the cube came to its target
    final_target_distance: float | None = None  # where it ended


class CubeProgress:
    """Tracks cube 0 of an OGBench cube task (cube-single's only cube) over one episode: how far it
    moved and rose from its start, and how close it came to its target
    (OGBench's success: within 4 cm).

    The cube's position is public (``info['privileged/block_i_pos']``); the target's is the env's
    target mocap body, read from ``env.unwrapped`` (OGBench keeps no public accessor for it).
    ``available`` is False outside the cube tasks, and every field stays None.
    """

    def __init__(self, env):
        u = env.unwrapped
        self._env = u
        self.available = all(hasattr(u, a) for a in ("_data", "_cube_target_mocap_ids"))

    def _positions(self, info) -> tuple[np.ndarray, np.ndarray] | None:
        pos = info.get("privileged/block_0_pos")
        if not self.available or pos is None:
            return None
        target = self._env._data.mocap_pos[self._env._cube_target_mocap_ids[0]]
        return np.asarray(pos, dtype=float), np.asarray(target, dtype=float)

    def reset(self, info) -> None:
        self.start, self.moved, self.lift, self.min_dist, self.final = None, 0.0, 0.0, np.inf, None
        self.observe(info)

    def observe(self, info) -> None:
        p = self._positions(info)
        if p is None:
            return
        pos, target = p
        if self.start is None:
            self.start = pos
        self.moved = max(self.moved, float(np.linalg.norm(pos - self.start)))
        self.lift = max(self.lift, float(pos[2] - self.start[2]))
        self.final = float(np.linalg.norm(pos - target))
        self.min_dist = min(self.min_dist, self.final)

    def fields(self) -> dict:
        if self.start is None:
            return {}
        return {
            "cube_moved": self.moved,
            "cube_lift": self.lift,
            "min_target_distance": self.min_dist,
            "final_target_distance": self.final,
        }


# thresholds of ``failure_modes`` (metres): "touched" = moved 1 cm, "lifted" = rose 1 cm (the cube's
# half-size is 2 cm), "near" = within twice OGBench's 4 cm success radius
MOVED_M, LIFTED_M, NEAR_M = 0.01, 0.01, 0.08


def failure_mode(r: dict) -> str | None:
    """One failed episode's kind: ``untouched`` (the cube never moved 1 cm), ``pushed`` (moved,
    never lifted 1 cm), ``lifted_far`` (lifted, never within 8 cm of the target), ``near_miss``
    (came within 8 cm, did not end within 4 cm); None for a success or without cube data."""
    if r["success"] or r.get("cube_moved") is None:
        return None
    if r["cube_moved"] < MOVED_M:
        return "untouched"
    if r["cube_lift"] < LIFTED_M:
        return "pushed"
    return "near_miss" if r["min_target_distance"] <= NEAR_M else "lifted_far"


def failure_modes(per_episode: list[dict]) -> dict[str, int]:
    """Counts of ``failure_mode`` over the failed episodes (empty without cube data)."""
    out = {k: 0 for k in ("untouched", "pushed", "lifted_far", "near_miss")}
    kinds = [failure_mode(r) for r in per_episode]
    if not any(k is not None for k in kinds):
        return {}
    for k in kinds:
        if k is not None:
            out[k] += 1
    return out


def run_episode(
    env,
    policy,
    seed: int,
    *,
    deterministic: bool = False,
    generator: torch.Generator | None = None,
    on_chunk: Callable[[torch.Tensor, torch.Tensor, int], None] | None = None,
    on_step: Callable[[float, bool, bool, dict], None] | None = None,
) -> EpisodeResult:
    """One episode, a chunk of ``h`` actions open loop per policy call (docs/algorithm.md, Acting).

    The diagnostics hook in here instead of copying the loop: ``on_chunk(obs, chunk, t)`` after
    each policy call (``obs`` (1, obs_dim), ``chunk`` (1, h, A), ``t`` steps taken so far; the
    environment is at the state the chunk was chosen for), ``on_step(reward, terminated,
    truncated, info)`` after each environment step.
    """
    obs, info = env.reset(seed=seed)
    cube = CubeProgress(env)
    cube.reset(info)
    total, length, first_success = 0.0, 0, None
    done = False
    while not done:
        s = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
        chunk, _ = policy.act(s, deterministic, generator)
        if on_chunk is not None:
            on_chunk(s, chunk, length)
        for action in chunk[0].numpy():
            obs, reward, terminated, truncated, info = env.step(action)
            cube.observe(info)
            if on_step is not None:
                on_step(float(reward), bool(terminated), bool(truncated), info)
            total += float(reward)
            length += 1
            if info.get("success") and first_success is None:
                first_success = length
            if terminated or truncated:
                done = True
                break
    return EpisodeResult(
        seed, bool(info.get("success", False)), total, length, first_success, **cube.fields()
    )


def evaluate(
    env_name: str, policy, episodes: int, *, seed: int = 0, deterministic: bool = False, env=None
) -> dict:
    """Run ``episodes`` episodes with seeds ``seed .. seed+episodes-1``;
    success rate, return, length.

    The policy's sampling noise comes from its own generator (seeded with ``seed``), so evaluating
    never disturbs the training run's random stream.
    """
    env = env if env is not None else make_eval_env(env_name)
    gen = torch.Generator().manual_seed(seed)
    was_training = policy.training
    policy.eval()
    results = [
        run_episode(env, policy, seed + i, deterministic=deterministic, generator=gen)
        for i in range(episodes)
    ]
    policy.train(was_training)
    succ = np.array([r.success for r in results], dtype=float)
    return {
        "episodes": episodes,
        "success_rate": float(succ.mean()) if episodes else float("nan"),
        "return_mean": float(np.mean([r.episode_return for r in results]))
        if episodes
        else float("nan"),
        "length_mean": float(np.mean([r.length for r in results])) if episodes else float("nan"),
        "failure_modes": failure_modes([asdict(r) for r in results]),
        "per_episode": [asdict(r) for r in results],
    }
