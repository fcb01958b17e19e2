"""Evaluation in the OGBench single-task environment (what the paper's success rates mean).

An episode starts from ``env.reset(seed=seed_base + i)``; the policy is queried once per chunk
and its ``h`` actions are executed open loop; the episode ends at success (``terminated``) or at
the horizon (``truncated``). Success is ``info['success']`` at the last step.
"""
from __future__ import annotations

import os
import warnings
from dataclasses import asdict, dataclass

import numpy as np
import torch

os.environ.setdefault("MUJOCO_GL", "egl")  # never try to open a window for headless evaluation


def make_eval_env(env_name: str):
    """The OGBench single-task env ``env_name`` (no dataset is touched)."""
    import ogbench
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ogbench.make_env_and_datasets(env_name, env_only=True)


def control_dt(env) -> float:
    dt = getattr(env.unwrapped, "control_timestep", None)
    return float(dt()) if callable(dt) else 0.05


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    episode_return: float
    length: int
    time_to_success: int | None   # steps until info['success'] first held


def run_episode(env, policy, seed: int, *, deterministic: bool = False,
                generator: torch.Generator | None = None) -> EpisodeResult:
    obs, info = env.reset(seed=seed)
    total, length, first_success = 0.0, 0, None
    done = False
    while not done:
        chunk, _ = policy.act(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0), deterministic, generator)
        for action in chunk[0].numpy():
            obs, reward, terminated, truncated, info = env.step(action)
            total += float(reward)
            length += 1
            if info.get("success") and first_success is None:
                first_success = length
            if terminated or truncated:
                done = True
                break
    return EpisodeResult(seed, bool(info.get("success", False)), total, length, first_success)


def evaluate(env_name: str, policy, episodes: int, *, seed: int = 0, deterministic: bool = False,
             env=None) -> dict:
    """Run ``episodes`` episodes with seeds ``seed .. seed+episodes-1``; success rate, return, length.

    The policy's sampling noise comes from its own generator (seeded with ``seed``), so evaluating
    never disturbs the training run's random stream.
    """
    env = env if env is not None else make_eval_env(env_name)
    gen = torch.Generator().manual_seed(seed)
    was_training = policy.training
    policy.eval()
    results = [run_episode(env, policy, seed + i, deterministic=deterministic, generator=gen) for i in range(episodes)]
    policy.train(was_training)
    succ = np.array([r.success for r in results], dtype=float)
    return {
        "episodes": episodes,
        "success_rate": float(succ.mean()) if episodes else float("nan"),
        "return_mean": float(np.mean([r.episode_return for r in results])) if episodes else float("nan"),
        "length_mean": float(np.mean([r.length for r in results])) if episodes else float("nan"),
        "per_episode": [asdict(r) for r in results],
    }
