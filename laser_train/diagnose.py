"""``laser-train diagnose``: is the critic right about the policy it trained? (issue 10, item 5)

Rolls the checkpoint's policy out in its OGBench task (as ``evaluate`` does) and compares, at every
chunk start ``t``, the critic ensemble's ``Qbar(s_t, a_t:t+h)`` (and the pessimistic
``mean - rho * std`` the TD target uses) with the Monte Carlo discounted return of the rollout
from ``t``, ``sum_j gamma^j r_{t+j}`` to the episode's end. A successful episode terminates (the
Monte Carlo return is exact); a failed one is truncated at the horizon, where the critic
bootstraps, so chunk starts within ``tail`` steps of a truncation are left out of that comparison;
they are scored apart (``truncated_rollouts``): their Q against the return up to the horizon, which
bounds the true return from above when rewards are <= 0 (a stuck policy's true return tends to
``-1/(1-gamma)``). Also summarises
the run's own logs at that step: projected fraction of acting latents, adjoint-matching loss,
terminal-adjoint norms, and how the failed rollouts failed (``evaluate.failure_modes``: the cube
untouched, pushed but never lifted, lifted but never near the target, or a near miss).
"""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import torch

from .agents import make_agent
from .checkpoint import load_checkpoint, read_train_spec
from .config import Config
from .evaluate import CubeProgress, failure_modes, make_eval_env
from .policy import resolve_policy_dir


def load_agent(path: str | Path):
    """The full agent (critics included) of a training checkpoint (a run dir, its latest, a step dir)."""
    ckpt = resolve_policy_dir(path)
    doc = read_train_spec(ckpt)
    cfg = Config.from_json(doc["config"]).resolved()
    spec = json.loads((ckpt / "policy.json").read_text())["spec"]
    agent = make_agent(cfg, spec["obs_dim"], spec["action_dim"], control_dt=spec.get("control_dt", 0.05))
    load_checkpoint(ckpt, agent)
    return agent.eval(), ckpt, doc


@torch.no_grad()
def critic_vs_monte_carlo(agent, episodes: int, seed: int, tail: int = 300) -> dict:
    env = make_eval_env(agent.cfg.env)
    gamma, rho, h = agent.cfg.gamma, agent.cfg.rho, agent.spec.horizon
    gen = torch.Generator().manual_seed(seed)
    q_mean, q_pess, mc, succ, cube_eps = [], [], [], [], []
    q_trunc, mc_trunc = [], []   # chunk starts of truncated (failed) rollouts, and their partial returns
    cube = CubeProgress(env)
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        cube.reset(info)
        starts, rewards, done, terminated = [], [], False, False
        while not done:
            s = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
            chunk, _ = agent.policy.act(s, False, gen)
            q = agent.critic(s, chunk.reshape(1, -1))[:, 0]            # (K,)
            starts.append((len(rewards), float(q.mean()), float(q.mean() - rho * q.std(unbiased=False))))
            for a in chunk[0].numpy():
                obs, r, terminated, truncated, info = env.step(a)
                cube.observe(info)
                rewards.append(float(r))
                if terminated or truncated:
                    done = True
                    break
        succ.append(bool(info.get("success", False)))
        cube_eps.append({"success": succ[-1], **cube.fields()})
        rew = np.asarray(rewards)
        disc = gamma ** np.arange(len(rew))
        for t, qm, qp in starts:
            if not terminated:
                q_trunc.append(qm)
                mc_trunc.append(float((rew[t:] * disc[: len(rew) - t]).sum()))
            if not terminated and t > len(rew) - tail:
                continue
            mc.append(float((rew[t:] * disc[: len(rew) - t]).sum()))
            q_mean.append(qm)
            q_pess.append(qp)
    q_mean, q_pess, mc, q_trunc, mc_trunc = map(np.asarray, (q_mean, q_pess, mc, q_trunc, mc_trunc))
    mean = lambda x: float(x.mean()) if len(x) else float("nan")
    out = {"episodes": episodes, "success_rate": float(np.mean(succ)), "chunk_starts": int(len(mc)),
           "q_mean": mean(q_mean), "q_pessimistic": mean(q_pess), "mc_return": mean(mc),
           "bias_q_minus_mc": mean(q_mean - mc), "abs_error": mean(np.abs(q_mean - mc)),
           "correlation": float(np.corrcoef(q_mean, mc)[0, 1]) if len(mc) > 2 else float("nan"),
           "failure_modes": failure_modes(cube_eps)}
    if len(q_trunc):
        # With rewards <= 0 (OGBench's singletask rewards are in {-1, 0}) the return truncated at the
        # horizon bounds the true return from above, so Q above it is optimism the rollout disproves.
        out["truncated_rollouts"] = {"chunk_starts": int(len(q_trunc)), "q_mean": mean(q_trunc),
                                     "partial_return": mean(mc_trunc),
                                     "fraction_q_above_partial_return": mean(q_trunc > mc_trunc),
                                     "never_succeeding_return": float(-1.0 / (1.0 - gamma))}
    return out


def log_summary(run_dir: Path, step: int, window: int = 1000) -> dict:
    """Means of the training log's diagnostics over the ``window`` steps up to ``step``."""
    path = run_dir / "train_metrics.csv"
    if not path.is_file():
        return {}
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if step - window < int(float(r["step"])) <= step]
    keys = ("projected_fraction", "loss/latent_policy", "adjoint_norm", "adjoint_norm_clipped", "q_mean", "policy_q",
            "loss/critic", "loss/decoder")
    return {k: float(np.mean([float(r[k]) for r in rows if r.get(k) not in (None, "")]))
            for k in keys if rows and any(r.get(k) for r in rows)}


def diagnose(path: str | Path, episodes: int = 10, seed: int = 20_000) -> dict:
    agent, ckpt, doc = load_agent(path)
    out = {"checkpoint": str(ckpt), "step": int(doc["step"]),
           "critic_vs_monte_carlo": critic_vs_monte_carlo(agent, episodes, seed)}
    run_dir = ckpt.parent.parent
    out["train_log"] = log_summary(run_dir, int(doc["step"]))
    return out
