"""``laser-train diagnose``: is the critic right about the policy it trained?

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

For agents with a latent policy and a base flow (LASER), ``latent_radii`` says how far outside the
ball the acting latents land (docs/algorithm.md: the projected share should stay near 0): the radii
``|z| / l`` of the base flow's map of ``q_B`` and of ``mu_pol(w; s)`` at the rollouts' chunk-start
states, next to the exact quantiles of the uniform ball (``P(|z|/l <= r) = r^d``). A fraction
outside with every radius within a few percent of ``l`` is a small radial correction by ``proj``;
radii far beyond ``l`` would be the policy leaving the decoder's support. ``policy_extraction``
asks whether adjoint matching reached its target by the critic's own measure: at the same states,
the mean ``Qbar`` of chunks from the latent policy, from the base flow's pushforward (the
un-tilted prior), from the tilt ``pi* ∝ p_base exp(Q/alpha)`` (eq. 13, self-normalised importance
weights over the base samples) and the best of those base samples. A policy at or above the tilt's
Q extracts what its critic knows; a policy short of it points at the adjoint-matching step.
"""

from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from .agents import make_agent
from .checkpoint import load_checkpoint, read_train_spec
from .config import Config
from .evaluate import failure_modes, make_eval_env, run_episode
from .policy import resolve_policy_dir


def load_agent(path: str | Path):
    """The full agent (critics included) of a training checkpoint (a run
    dir, its latest, a step dir)."""
    ckpt = resolve_policy_dir(path)
    doc = read_train_spec(ckpt)
    cfg = Config.from_json(doc["config"]).resolved()
    spec = json.loads((ckpt / "policy.json").read_text())["spec"]
    agent = make_agent(
        cfg, spec["obs_dim"], spec["action_dim"], control_dt=spec.get("control_dt", 0.05)
    )
    load_checkpoint(ckpt, agent)
    return agent.eval(), ckpt, doc


@torch.no_grad()
def critic_vs_monte_carlo(
    agent, episodes: int, seed: int, tail: int = 300, states_out: list | None = None
) -> dict:
    """See the module docstring; ``states_out`` (a list) collects every chunk-start state."""
    env = make_eval_env(agent.cfg.env)
    gamma, rho = agent.cfg.gamma, agent.cfg.rho
    gen = torch.Generator().manual_seed(seed)
    q_mean, q_pess, mc, succ, cube_eps = [], [], [], [], []
    q_trunc, mc_trunc = (
        [],
        [],
    )  # chunk starts of truncated (failed) rollouts, and their partial returns
    for ep in range(episodes):
        starts, rewards, ends = [], [], []

        def score_chunk(s, chunk, t):
            q = agent.critic(s, chunk.reshape(1, -1))[:, 0]  # (K,)
            if states_out is not None:
                states_out.append(s.reshape(1, -1).clone())
            starts.append((t, float(q.mean()), float(q.mean() - rho * q.std(unbiased=False))))

        def keep_reward(r, terminated, truncated, info):
            rewards.append(r)
            ends.append(terminated)

        res = run_episode(
            env, agent.policy, seed + ep, generator=gen, on_chunk=score_chunk, on_step=keep_reward
        )
        terminated = ends[-1]
        succ.append(res.success)
        cube_eps.append(asdict(res))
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

    def mean(x):
        return float(x.mean()) if len(x) else float("nan")

    out = {
        "episodes": episodes,
        "success_rate": float(np.mean(succ)),
        "chunk_starts": int(len(mc)),
        "q_mean": mean(q_mean),
        "q_pessimistic": mean(q_pess),
        "mc_return": mean(mc),
        "bias_q_minus_mc": mean(q_mean - mc),
        "abs_error": mean(np.abs(q_mean - mc)),
        "correlation": float(np.corrcoef(q_mean, mc)[0, 1]) if len(mc) > 2 else float("nan"),
        "failure_modes": failure_modes(cube_eps),
    }
    if len(q_trunc):
        # With rewards <= 0 (OGBench's singletask rewards are in {-1, 0}) the return truncated at
        # the horizon bounds the true return from above, so Q above it is optimism
        # the rollout disproves.
        out["truncated_rollouts"] = {
            "chunk_starts": int(len(q_trunc)),
            "q_mean": mean(q_trunc),
            "partial_return": mean(mc_trunc),
            "fraction_q_above_partial_return": mean(q_trunc > mc_trunc),
            "never_succeeding_return": float(-1.0 / (1.0 - gamma)),
        }
    return out


RADIUS_QUANTILES = (0.1, 0.5, 0.9, 0.99)


def radius_summary(z: torch.Tensor, radius: float) -> dict:
    """Of latents ``z`` (n, d): the fraction outside the ball of ``radius`` (what ``proj`` moves),
    the quantiles and the maximum of ``|z| / radius``."""
    r = (z.norm(dim=-1) / radius).double().cpu().numpy()
    return {
        "outside": float((r > 1.0).mean()),
        "r_over_l_quantiles": {str(q): float(np.quantile(r, q)) for q in RADIUS_QUANTILES},
        "r_over_l_max": float(r.max()),
    }


@torch.no_grad()
def latent_radii(agent, states: torch.Tensor, n_base: int = 4096, seed: int = 0) -> dict:
    """Where the acting latents land relative to the ball ``B_l^d`` (see the module docstring): the
    base flow's ``mu_base(w)`` and the latent policy's ``mu_pol(w; s)`` at ``states``, ``w ~ q_B``,
    against the uniform ball's exact radius quantiles ``q^(1/d)``."""
    spec = agent.spec
    d, radius = spec.latent_dim, spec.ball_radius
    gen = torch.Generator().manual_seed(seed)
    w = spec.sigma0 * torch.randn(n_base, d, generator=gen)
    w_s = spec.sigma0 * torch.randn(states.shape[0], d, generator=gen)
    return {
        "ball_radius": float(radius),
        "uniform_ball_r_over_l_quantiles": {
            str(q): float(q ** (1.0 / d)) for q in RADIUS_QUANTILES
        },
        "base_flow": radius_summary(agent.base_ode(w), radius),
        "policy_at_rollout_states": {
            "states": int(states.shape[0]),
            **radius_summary(agent.policy.latent_ode(w_s, states), radius),
        },
    }


@torch.no_grad()
def policy_extraction(agent, states: torch.Tensor, samples: int = 32, seed: int = 0) -> dict:
    """The critic's mean ``Qbar(s, clip(mu_dec(proj(z); s)))`` at ``states`` for ``samples`` latents
    per state: ``z = mu_pol(w; s)`` (the latent policy), ``z = mu_base(w)`` (the prior it tilts),
    the tilt ``pi*`` estimated from those base samples by self-normalised importance weights
    ``softmax(Q/alpha)`` (with their effective sample size), and the best base sample per state."""
    spec, n = agent.spec, samples
    b, d = states.shape[0], spec.latent_dim
    gen = torch.Generator().manual_seed(seed)
    s = states.repeat_interleave(n, 0)

    def q_at(z):  # eq. 7, as the terminal adjoint sees it
        return agent.latent_q(z, s)[0].view(b, n)

    q_base = q_at(agent.base_ode(spec.sigma0 * torch.randn(b * n, d, generator=gen)))
    q_pol = q_at(agent.policy.latent_ode(spec.sigma0 * torch.randn(b * n, d, generator=gen), s))
    w = torch.softmax(q_base / agent.alpha, dim=1)
    q_tilt = (w * q_base).sum(1)
    return {
        "states": int(b),
        "samples_per_state": int(n),
        "q_latent_policy": float(q_pol.mean()),
        "q_base_flow": float(q_base.mean()),
        "q_tilt_target": float(q_tilt.mean()),
        "q_best_base_sample": float(q_base.max(1).values.mean()),
        "tilt_effective_sample_size": float((1.0 / w.pow(2).sum(1)).mean()),
        "fraction_states_policy_at_or_above_tilt": float((q_pol.mean(1) >= q_tilt).float().mean()),
        "q_std_over_samples_policy": float(q_pol.std(1).mean()),
        "q_std_over_samples_base": float(q_base.std(1).mean()),
    }


def log_summary(run_dir: Path, step: int, window: int = 1000) -> dict:
    """Means of the training log's diagnostics over the ``window`` steps up to ``step``."""
    path = run_dir / "train_metrics.csv"
    if not path.is_file():
        return {}
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if step - window < int(float(r["step"])) <= step]
    keys = (
        "projected_fraction",
        "loss/latent_policy",
        "adjoint_norm",
        "adjoint_norm_clipped",
        "q_mean",
        "policy_q",
        "loss/critic",
        "loss/decoder",
    )
    return {
        k: float(np.mean([float(r[k]) for r in rows if r.get(k) not in (None, "")]))
        for k in keys
        if rows and any(r.get(k) for r in rows)
    }


class PhysicsSnapshot:
    """Save and restore the physics of an OGBench MuJoCo env (``env.unwrapped``), to branch rollouts
    from one state: a full copy of its ``MjData`` (``mj_copyData``), derived quantities included.
    Only the integration state (``mj_getState``) plus ``mj_forward`` would not do: after ``mj_step``
    the site poses are those of the step's start, and OGBench's control (an IK solve from the
    effector's site pose) reads them, so a branch would drift by ~1e-4 at once. With the full copy a
    restored branch replays bit for bit (``tests/test_evaluate.py``)."""

    def __init__(self, env):
        import copy

        self.env = env.unwrapped
        if not all(hasattr(self.env, a) for a in ("_model", "_data")):
            raise ValueError(
                f"{type(self.env).__name__} is not a MuJoCo env: cannot branch rollouts"
            )
        self.data = copy.copy(self.env._data)

    def restore(self) -> None:
        import mujoco

        mujoco.mj_copyData(self.env._data, self.env._model, self.data)
        if hasattr(self.env, "_success"):
            self.env._success = False  # branches start from states that were not yet a success


def _branch_return(
    env, agent, chunk: np.ndarray, steps: int, gamma: float, gen: torch.Generator
) -> float:
    """Discounted return of ``chunk`` then the policy, for at most ``steps`` steps of the raw env
    (``env.unwrapped``: the time limit is the caller's), stopping at termination (success)."""
    total, t, actions = 0.0, 0, list(chunk)
    while True:
        for a in actions:
            obs, r, terminated, _, _ = env.step(a)
            total += gamma**t * float(r)
            t += 1
            if terminated or t >= steps:
                return total
        nxt, _ = agent.policy.act(
            torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0), False, gen
        )
        actions = list(nxt[0].numpy())


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


@torch.no_grad()
def critic_ranking(
    agent, episodes: int, seed: int, candidates: int = 16, horizon: int = 60, every: int = 2
) -> dict:
    """Does the critic rank the policy's own candidate chunks the way the environment does?

    What adjoint matching uses is the *difference* of Q between actions at one state (the tilt
    ``exp(Q/alpha)``), which the Monte Carlo comparison above cannot see. At every ``every``-th
    chunk start of the policy's rollouts: draw ``candidates`` chunks from the policy at that state,
    score each with ``Qbar``, then play each (restoring the physics, ``PhysicsSnapshot``) followed
    by the policy for up to ``horizon`` steps and take its discounted return ``G_k``. Per state
    where the returns differ: Spearman's correlation of Q and G, and ``G[argmax Q] - mean G`` (what
    choosing by Q gains over a random candidate) and ``max G - G[argmax Q]`` (what it misses).
    Returns truncated at ``horizon`` are upper bounds when rewards are <= 0; all candidates of a
    state are truncated alike.
    """
    env = make_eval_env(agent.cfg.env)
    raw = env.unwrapped
    limit = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 1000
    gen, cand_gen = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed + 1)
    states, corr, gain, miss, spread = 0, [], [], [], []
    h = agent.spec.horizon

    def rank_candidates(s, _chunk, t):
        # the policy's own chunk is drawn (from ``gen``); the physics is still at its state
        nonlocal states
        if (t // h) % every:  # t // h: this chunk's index in the episode
            return
        snap = PhysicsSnapshot(env)
        chunks, _ = agent.policy.act(s.expand(candidates, -1).contiguous(), False, cand_gen)
        q = agent.critic(s.expand(candidates, -1), chunks.reshape(candidates, -1)).mean(0).numpy()
        g = []
        for k in range(candidates):
            snap.restore()
            g.append(
                _branch_return(
                    raw,
                    agent,
                    chunks[k].numpy(),
                    min(horizon, limit - t),
                    agent.cfg.gamma,
                    cand_gen,
                )
            )
        snap.restore()
        g = np.asarray(g)
        states += 1
        if g.std() > 1e-6:
            spread.append(float(g.std()))
            best = int(np.argmax(q))
            corr.append(_spearman(q, g))
            gain.append(float(g[best] - g.mean()))
            miss.append(float(g.max() - g[best]))

    for ep in range(episodes):
        run_episode(env, agent.policy, seed + ep, generator=gen, on_chunk=rank_candidates)

    def mean(x):
        return float(np.mean(x)) if len(x) else float("nan")

    return {
        "episodes": episodes,
        "candidates": candidates,
        "horizon": horizon,
        "states": states,
        "states_where_returns_differ": len(corr),
        "spearman_q_vs_return": mean(corr),
        "return_std_across_candidates": mean(spread),
        "gain_of_argmax_q_over_mean": mean(gain),
        "miss_of_argmax_q_from_best": mean(miss),
    }


def diagnose(
    path: str | Path, episodes: int = 10, seed: int = 20_000, ranking_episodes: int = 0
) -> dict:
    agent, ckpt, doc = load_agent(path)
    states: list[torch.Tensor] = []
    out = {
        "checkpoint": str(ckpt),
        "step": int(doc["step"]),
        "critic_vs_monte_carlo": critic_vs_monte_carlo(agent, episodes, seed, states_out=states),
    }
    if hasattr(agent, "base_ode") and agent.spec.latent_map == "project" and states:
        visited = torch.cat(states)
        out["latent_radii"] = latent_radii(agent, visited, seed=seed)
        out["policy_extraction"] = policy_extraction(agent, visited, seed=seed)
    if ranking_episodes:
        out["critic_ranking"] = critic_ranking(agent, ranking_episodes, seed)
    run_dir = ckpt.parent.parent
    out["train_log"] = log_summary(run_dir, int(doc["step"]))
    return out
