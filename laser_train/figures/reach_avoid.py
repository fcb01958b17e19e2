r"""``laser-train figure reach-avoid``: the paper's Figures 1, 2, 3 and 7 on the 2-D reach-avoid
example (Sec. 3.1, Appendix E, Appendix C.1), end to end on a CPU.

What each figure is, and how it is made here:

* **Figure 1** (``fig1_rollouts.png``): every method of ``METHODS`` is trained offline on the same
  behaviour dataset (``envs/reach_avoid.py``) with the same networks and steps; rollouts from both
  start ranges are drawn over the dataset's states: green reached the goal, red did not.
* **Figure 2** (``fig2_q_landscape.png``): each method's learned ``Qbar(s, a)`` (ensemble mean) over
  the action square at the probe state (the white circle of Figure 1: below the wall, above the
  left start range), the policy's action samples on top, and the ground truth ``Q*`` beside them.
* **Figure 3** (``fig3_pareto.png``): a bandit at the probe state with the ground-truth ``Q*`` and
  LASER's trained decoder as the fixed behaviour policy (as the paper's Appendix C.1 does for
  Figure 7): the flow latent policy trained by adjoint matching over several ``alpha`` against the
  squashed-Gaussian latent policy (DSRL's) trained by its reparameterised entropy-regularised loss
  over several fixed entropy coefficients; each trained policy is one point (entropy of its action
  distribution, ``E[Q*]``). Entropy: the Kozachenko-Leonenko 3-NN estimate on 4000 actions, the same
  estimator for both families (the paper does not say how it measured entropy).
* **Figure 7** (``fig7_reform_latents.png``): in the same bandit, ReFORM's reflected latent flow
  trained by gradient ascent on ``Q*`` (eq. 56 with eq. 41) next to LASER's adjoint-matching latent
  policy: latent samples in the ball ``B_l^2`` and the actions they decode to.

The methods (``METHODS``), as Sec. 3.1 and Appendix E define them: LASER (adjoint matching,
``1/alpha = 10``); "no entropy" = LASER's ``no-entropy`` ablation (plain gradient ascent through the
latent flow, radial tanh squashing into the ball); "no entropy + TPS" = the same with TD3's target
policy smoothing in the critic target (noise 0.2, clip 0.5); "no support" = QAM with a large inverse
temperature ``tau`` (100, against Table 3's 1 on cube: the tilt ``pi_beta exp(tau Q)`` is then
dominated by ``Q``, away from the data); DSRL (squashed-Gaussian latent, ``sigma_z = 1`` so that its
box lies inside LASER's ball) and ReFORM. Shared sizes (``base_config``): action chunks of length 1
(so latents and actions are 2-D and can be drawn), 3 x 128 networks, 4 critics, ``gamma = 0.99``,
``rho = 0.5``, batch 256, 8000 steps, fp32 (the networks are too small for bf16 to pay). Measured
here: LASER reached 85% at 8000 steps and 50% at 3000 with 3 x 128 networks, 25% at 8000 with
3 x 64 (one seed each), hence these sizes.

Everything is seeded; ``results.json`` holds each method's success rates (left, right, all), the
fraction of rollout states off the data's support (farther than 0.1 from every dataset state) and
the Figure 3 points. Methods run in parallel processes with one torch thread each.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..envs.reach_avoid import LAYOUT, OptimalQ, ReachAvoidEnv, generate_dataset, save_dataset

GAMMA = 0.99

METHODS: dict[str, dict[str, Any]] = {
    "LASER": {"agent": "laser"},
    "no entropy": {"agent": "laser", "extraction": "no-entropy"},
    "no entropy + TPS": {"agent": "laser", "extraction": "no-entropy", "tps_noise": 0.2},
    "no support (QAM, tau=100)": {"agent": "qam", "qam_tau": 100.0},
    "DSRL": {"agent": "dsrl", "dsrl_sigma_z": 1.0},
    "ReFORM": {"agent": "reform"},
}
FIG3_ALPHAS = (0.03, 0.1, 0.3, 1.0, 3.0)  # LASER's alpha and DSRL's entropy coefficient, same grid
FIG7_ALPHA = 0.1  # LASER's 1/alpha = 10


def base_config(steps: int, seed: int, **overrides):
    """The figures' config. The baselines run as they did when the figures were made (the
    paper-text choices, ``LEGACY_VALUES``), not as the authors' code runs them for Table 5."""
    from ..config import LEGACY_VALUES, make_config

    values = dict(
        **LEGACY_VALUES,
        env="reach-avoid",
        horizon=1,
        rho=0.5,
        gamma=GAMMA,
        hidden_dims=(128, 128, 128),
        num_critics=4,
        batch_size=256,
        steps=steps,
        seed=seed,
        precision="fp32",
        dsrl_sigma_z=1.0,
        qam_tau=1.0,
        log_every=max(1, steps),
    )
    return make_config("cpu", **{**values, **overrides}).resolved()


def knn_entropy(x: np.ndarray, k: int = 3) -> float:
    """Kozachenko-Leonenko estimate (nats) of the differential entropy of samples ``x`` (N, d)."""
    from scipy.spatial import cKDTree
    from scipy.special import digamma, gammaln

    n, d = x.shape
    eps = cKDTree(x).query(x, k + 1)[0][:, -1]
    log_vd = (d / 2) * math.log(math.pi) - gammaln(d / 2 + 1)
    return float(digamma(n) - digamma(k) + log_vd + d * np.mean(np.log(np.maximum(eps, 1e-12))))


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower()).strip("-").replace("--", "-")


def _init_worker() -> None:
    torch.set_num_threads(
        1
    )  # parallel workers get one thread each (two 2-thread torch processes thrash)


# -- Figures 1 and 2: one offline run per method ------------------------------------------------
def rollout(
    policy, env: ReachAvoidEnv, seed: int, generator: torch.Generator
) -> tuple[np.ndarray, bool]:
    obs, info = env.reset(seed=seed)
    path, done = [obs], False
    while not done:
        chunk, _ = policy.act(torch.as_tensor(obs).unsqueeze(0), False, generator)
        for a in chunk[0].numpy():
            obs, _, terminated, truncated, info = env.step(a)
            path.append(obs)
            done = terminated or truncated
            if done:
                break
    return np.asarray(path), bool(info["success"])


def train_method(job: dict[str, Any]) -> dict[str, Any]:
    """Train one method offline; its rollouts, Q landscape and action samples at the probe state."""
    from scipy.spatial import cKDTree
    from ..agents import make_agent
    from ..batches import ChunkSampler
    from ..policy import write_policy_files

    t0 = time.time()
    name, seed, steps = job["name"], job["seed"], job["steps"]
    cfg = base_config(steps, seed, **{**METHODS[name], **job.get("overrides", {})})
    torch.manual_seed(seed)
    data = dict(np.load(job["dataset"]))
    sampler = ChunkSampler(data, cfg.horizon, cfg.gamma, seed=seed, targets=cfg.chunk_targets)
    agent = make_agent(cfg, 2, 2)
    for _ in range(steps):
        metrics = agent.update(sampler.sample(cfg.batch_size))
    bad = [k for k, v in metrics.items() if not math.isfinite(float(v))]
    if bad:
        raise FloatingPointError(f"{name}: non-finite {bad[0]} after {steps} steps")
    out = Path(job["out"]) / "policies" / _slug(name)
    write_policy_files(
        out, agent.policy, {**agent.policy_metadata(), "figure": "reach-avoid", "method": name}
    )

    agent.eval()
    env, gen = ReachAvoidEnv(), torch.Generator().manual_seed(seed)
    paths, success, sides = [], [], []
    for i in range(2 * job["rollouts"]):
        p, ok = rollout(agent.policy, env, 1000 + i, gen)
        paths.append(p)
        success.append(ok)
        sides.append("left" if i % 2 == 0 else "right")
    tree = cKDTree(data["observations"])
    states = np.concatenate(paths)
    off_support = float((tree.query(states)[0] > 0.1).mean())

    probe = torch.tensor([LAYOUT.probe], dtype=torch.float32)
    g = torch.linspace(-1, 1, 61)
    grid = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    with torch.no_grad():
        q = agent.critic(probe.expand(len(grid), 2), grid).mean(0).reshape(61, 61).numpy()
        samples = agent.policy.act(probe.expand(400, 2), False, gen)[0][:, 0].numpy()
    succ = np.array(success)
    side = np.array(sides)
    result = {
        "name": name,
        "paths": paths,
        "success": success,
        "sides": sides,
        "q_grid": q,
        "samples": samples,
        "summary": {
            "success": float(succ.mean()),
            "success_left": float(succ[side == "left"].mean()),
            "success_right": float(succ[side == "right"].mean()),
            "off_support_fraction": off_support,
            "episodes": len(success),
            "steps": steps,
            "train_wall_s": time.time() - t0,
            "policy_dir": str(out),
        },
    }
    if name == "LASER":  # the bandit figures use LASER's decoder as the fixed behaviour policy
        result["decoder"] = {k: v.numpy() for k, v in agent.policy.decoder.state_dict().items()}
        result["base"] = {k: v.numpy() for k, v in agent.base.state_dict().items()}
    return result


# -- Figures 3 and 7: the bandit at the probe state with Q* ---------------------------------------
def _bandit_agent(kind: str, alpha: float, job: dict[str, Any]):
    from ..agents import make_agent

    cfg = base_config(
        1,
        job["seed"],
        **{**job.get("overrides", {}), "agent": kind, "inv_alpha": 1.0 / alpha, "lr": 1e-3},
    )
    torch.manual_seed(job["seed"])
    agent = make_agent(cfg, 2, 2)
    agent.policy.decoder.load_state_dict(
        {k: torch.from_numpy(v) for k, v in job["decoder"].items()}
    )
    agent.policy.decoder.requires_grad_(False)
    if kind == "laser":
        agent.base.load_state_dict({k: torch.from_numpy(v) for k, v in job["base"].items()})
    return agent


def train_bandit(job: dict[str, Any]) -> dict[str, Any]:
    """One latent policy at the probe state against ``Q*``: ``kind`` in laser (adjoint matching at
    ``alpha``), dsrl (squashed Gaussian, entropy coefficient ``alpha``), reform (eq. 56, reflected).
    Batch 256 of the one state, Adam at 1e-3 (the bandit has no critic to keep pace with)."""
    from ..flows import euler_integrate

    kind, alpha, iters, n = job["kind"], job["alpha"], job["iters"], 256
    agent = _bandit_agent(kind, alpha, job)
    q_star = OptimalQ(GAMMA)
    s = torch.tensor([LAYOUT.probe], dtype=torch.float32).expand(n, 2)

    def decode(z):
        return euler_integrate(
            lambda x, t: agent.policy.decoder(x, t, s[: len(z)]), z, agent.spec.flow_steps
        ).clamp(-1.0, 1.0)

    def latent_q(w, s_):
        z, outside = agent.policy.to_ball(w)
        return q_star(s_, decode(z)), outside

    for _ in range(iters):
        if kind == "laser":
            with agent.compute():
                ws, w_final, _ = agent.policy_paths(s, agent.sample_base(n))
                loss, _ = agent.adjoint_matching_step(s, ws, w_final, latent_q=latent_q)
            agent.optimize({"latent_policy": loss})
        elif kind == "dsrl":
            z, logp = agent.sample_policy(s)
            agent.optimize({"latent_actor": (alpha * logp - q_star(s, decode(z))).mean()})
        else:
            z = agent.policy.latent_ode(agent.sample_base(n), s)
            agent.optimize({"latent_policy": -q_star(s, decode(agent.policy.to_ball(z)[0])).mean()})
    gen = torch.Generator().manual_seed(job["seed"] + 7)
    with torch.no_grad():
        w = agent.policy.draw_noise(4000, False, gen)
        probe = torch.tensor([LAYOUT.probe], dtype=torch.float32).expand(4000, 2)
        z, _ = agent.policy.latent_from_noise(w, probe)
        a, _ = agent.policy.act_from_noise(probe, w)
        q = q_star(probe, a)
    return {
        "kind": kind,
        "alpha": alpha,
        "entropy": knn_entropy(a.numpy()),
        "q_mean": float(q.mean()),
        "latents": z[:1000].numpy(),
        "actions": a[:1000].numpy(),
    }


def dominated_points(points: list[dict]) -> dict[str, bool]:
    """Per DSRL point (by its alpha): is there a LASER point with both higher
    entropy and higher E[Q*]?"""
    laser = [p for p in points if p["kind"] == "laser"]
    return {
        f"{p['alpha']:g}": any(
            q["entropy"] > p["entropy"] and q["q_mean"] > p["q_mean"] for q in laser
        )
        for p in points
        if p["kind"] == "dsrl"
    }


# -- drawing ------------------------------------------------------------------------------------
def _arena(ax, data_obs: np.ndarray | None = None) -> None:
    import matplotlib.patches as mpatches

    x0, x1, y0, y1 = LAYOUT.wall
    if data_obs is not None:
        ax.scatter(data_obs[:, 0], data_obs[:, 1], s=1, c="0.85", zorder=0, rasterized=True)
    ax.add_patch(mpatches.Rectangle((x0, y0), x1 - x0, y1 - y0, color="0.3", zorder=1))
    for r in (LAYOUT.start_left, LAYOUT.start_right):
        ax.add_patch(
            mpatches.Rectangle(
                (r[0], r[2]), r[1] - r[0], r[3] - r[2], fill=False, ec="tab:blue", lw=1.2
            )
        )
    ax.add_patch(mpatches.Circle(LAYOUT.goal, LAYOUT.goal_radius, color="tab:green", alpha=0.4))
    ax.set_xlim(-1, 1)
    ax.set_ylim(-1, 1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def _fig1_rollouts(plt, out: Path, runs: list[dict], sub: np.ndarray) -> str:
    """Figure 1: each run's rollouts over the dataset states ``sub``; the PNG's path."""
    fig, axes = plt.subplots(2, 3, figsize=(12, 8))
    for ax in axes.flat[len(runs) :]:
        ax.axis("off")
    for ax, r in zip(axes.flat, runs):
        _arena(ax, sub)
        for p, ok in zip(r["paths"], r["success"]):
            ax.plot(p[:, 0], p[:, 1], c="tab:green" if ok else "tab:red", lw=0.9, alpha=0.8)
        ax.scatter(*LAYOUT.probe, s=70, c="white", ec="black", zorder=5)
        sm = r["summary"]
        ax.set_title(
            f"{r['name']}\nsuccess L {sm['success_left']:.0%}  R {sm['success_right']:.0%}  "
            f"off-support {sm['off_support_fraction']:.0%}",
            fontsize=9,
        )
    fig.suptitle(
        "Figure 1: reach-avoid rollouts (grey: dataset states; green: reached the goal, red: did "
        "not)"
    )
    fig.tight_layout()
    path = str(out / "fig1_rollouts.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fig2_q_landscape(plt, out: Path, runs: list[dict]) -> tuple[str, np.ndarray]:
    """Figure 2: ``Q(s, a)`` over actions at the probe state, ground truth ``Q*`` and each run's;
    the PNG's path and the ``Q*`` grid."""
    q_star = OptimalQ(GAMMA)
    g = torch.linspace(-1, 1, 61)
    grid = torch.stack(torch.meshgrid(g, g, indexing="xy"), -1).reshape(-1, 2)
    with torch.no_grad():
        qs = q_star(torch.tensor([LAYOUT.probe]).expand(len(grid), 2), grid).reshape(61, 61).numpy()
    panels = [("ground truth Q*", qs, None)] + [
        (r["name"], r["q_grid"], r["samples"]) for r in runs
    ]
    cols = math.ceil(len(panels) / 2)
    fig, axes = plt.subplots(2, cols, figsize=(3.2 * cols, 6.2))
    for ax in axes.flat[len(panels) :]:
        ax.axis("off")
    for ax, (title, q, samples) in zip(axes.flat, panels):
        im = ax.imshow(q, origin="lower", extent=(-1, 1, -1, 1), cmap="viridis")
        if (
            samples is not None
        ):  # black-edged so that a collapsed (deterministic) policy stays visible
            ax.scatter(
                samples[:, 0],
                samples[:, 1],
                s=6,
                c="white",
                edgecolors="black",
                linewidths=0.3,
                alpha=0.7,
            )
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("a_x", fontsize=7)
        ax.set_ylabel("a_y", fontsize=7)
        ax.tick_params(labelsize=6)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
    fig.suptitle(
        f"Figure 2: learned Q(s, a) over actions at the probe state s = {LAYOUT.probe} "
        "(lighter = higher), policy samples in white",
        fontsize=9,
    )
    fig.tight_layout()
    path = str(out / "fig2_q_landscape.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path, qs


def _fig3_pareto(plt, out: Path, bandits: list[dict]) -> str:
    """Figure 3: entropy vs ``E[Q*]`` of the bandits, one point per ``alpha``; the PNG's path."""
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for kind, label, marker in (
        ("laser", "flow latent + adjoint matching (LASER)", "o"),
        ("dsrl", "squashed Gaussian latent (DSRL)", "s"),
    ):
        pts = sorted((b for b in bandits if b["kind"] == kind), key=lambda b: b["alpha"])
        ax.plot([b["entropy"] for b in pts], [b["q_mean"] for b in pts], marker=marker, label=label)
        for b in pts:
            ax.annotate(
                f"{b['alpha']:g}",
                (b["entropy"], b["q_mean"]),
                fontsize=7,
                xytext=(3, 3),
                textcoords="offset points",
            )
    ax.set_xlabel("entropy of the action distribution (nats, 3-NN estimate)")
    ax.set_ylabel("E[Q*(s, a)] at the probe state")
    ax.set_title("Figure 3: entropy vs Q operating points (labels: alpha)", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path = str(out / "fig3_pareto.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _fig7_latents(plt, out: Path, bandits: list[dict], qs: np.ndarray) -> str:
    """Figure 7: latent samples and actions of ReFORM vs LASER over ``Q*``; the PNG's path."""
    import matplotlib.patches as mpatches

    fig, axes = plt.subplots(2, 2, figsize=(7.5, 7.0))
    pick = {
        b["kind"]: b
        for b in bandits
        if b["kind"] == "reform" or (b["kind"] == "laser" and b["alpha"] == FIG7_ALPHA)
    }
    radius = math.sqrt(2.0)
    for col, (kind, title) in enumerate(
        (
            ("reform", "ReFORM (reflected flow, eq. 41)"),
            ("laser", f"LASER (adjoint matching, alpha={FIG7_ALPHA:g})"),
        )
    ):
        b = pick.get(kind)
        if b is None:
            continue
        ax = axes[0, col]
        ax.add_patch(mpatches.Circle((0, 0), radius, fill=False, ec="black"))
        ax.scatter(b["latents"][:, 0], b["latents"][:, 1], s=2, alpha=0.5)
        ax.set_xlim(-1.6, 1.6)
        ax.set_ylim(-1.6, 1.6)
        ax.set_aspect("equal")
        ax.set_title(f"{title}\nlatent z in the ball B_l (l = sqrt 2)", fontsize=8)
        ax = axes[1, col]
        ax.imshow(qs, origin="lower", extent=(-1, 1, -1, 1), cmap="viridis")
        ax.scatter(b["actions"][:, 0], b["actions"][:, 1], s=2, c="white", alpha=0.5)
        ax.set_title(
            f"actions over Q*: E[Q*] = {b['q_mean']:.2f}, H = {b['entropy']:.2f}", fontsize=8
        )
    fig.suptitle(
        "Figure 7: latent samples of ReFORM vs LASER (bandit at the probe state, ground-truth Q*)",
        fontsize=9,
    )
    fig.tight_layout()
    path = str(out / "fig7_reform_latents.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def draw_figures(
    out: Path, runs: list[dict], bandits: list[dict], data_obs: np.ndarray
) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = {}
    sub = data_obs[np.random.default_rng(0).permutation(len(data_obs))[:4000]]

    files["fig1"] = _fig1_rollouts(plt, out, runs, sub)
    files["fig2"], qs = _fig2_q_landscape(plt, out, runs)
    files["fig3"] = _fig3_pareto(plt, out, bandits)
    files["fig7"] = _fig7_latents(plt, out, bandits, qs)
    return files


# -- the command ----------------------------------------------------------------------------------
def _checked_methods(out: Path, methods: list[str] | None, **counts: int) -> list[str]:
    """The methods to train (all by default); refuses an ``out`` that already holds a finished
    run, a count that is not positive, or a method list without LASER or with an unknown one."""
    if (out / "results.json").exists():
        raise FileExistsError(
            f"{out} already holds a reach-avoid figure run (results.json); choose another --out"
        )
    for name, v in counts.items():
        if v <= 0:
            raise ValueError(f"{name} must be a positive integer, got {v}")
    names = methods or list(METHODS)
    unknown = [m for m in names if m not in METHODS]
    if unknown or "LASER" not in names:
        raise ValueError(f"methods must include LASER and come from {list(METHODS)}; got {names}")
    return names


def _train_methods(pool, jobs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Train the methods of ``jobs`` in ``pool``, in order, each reported when it is done."""
    runs = []
    for r in pool.imap(train_method, jobs):
        runs.append(r)
        print(
            f"[reach-avoid] {r['name']}: success {r['summary']['success']:.0%} "
            f"({r['summary']['train_wall_s']:.0f} s)",
            file=sys.stderr,
            flush=True,
        )
    return runs


def _bandit_jobs(
    laser: dict[str, Any], seed: int, bandit_iters: int, overrides: dict[str, Any]
) -> list[dict[str, Any]]:
    """The Figure 3 bandits (LASER and DSRL at every alpha) and the Figure 7 one (ReFORM), all on
    the trained LASER's decoder and base flow."""
    shared = {
        "seed": seed,
        "iters": bandit_iters,
        "overrides": overrides,
        "decoder": laser["decoder"],
        "base": laser["base"],
    }
    return (
        [{**shared, "kind": "laser", "alpha": a} for a in FIG3_ALPHAS]
        + [{**shared, "kind": "dsrl", "alpha": a} for a in FIG3_ALPHAS]
        + [{**shared, "kind": "reform", "alpha": FIG7_ALPHA}]
    )


def run_figure(
    out: str | Path,
    *,
    steps: int = 8000,
    seed: int = 0,
    rollouts: int = 10,
    bandit_iters: int = 600,
    episodes: int = 300,
    workers: int = 0,
    dataset: str | None = None,
    methods: list[str] | None = None,
    overrides: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train every method, run the bandits, draw the four figures and write ``results.json``.
    ``overrides``: config fields set for every method (e.g.
    ``hidden_dims``), over ``base_config``."""
    out = Path(out)
    names = _checked_methods(
        out,
        methods,
        steps=steps,
        rollouts=rollouts,
        bandit_iters=bandit_iters,
        episodes=episodes,
    )
    overrides = dict(overrides or {})
    base_config(1, seed, **overrides)  # a bad override fails here, before anything is written
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    if dataset is None:
        dataset = str(out / "reach-avoid-v0.npz")
        save_dataset(generate_dataset(episodes, seed), dataset)
    data_obs = np.load(dataset)["observations"]
    workers = workers or min(2, os.cpu_count() or 1)
    jobs = [
        {
            "name": n,
            "seed": seed,
            "steps": steps,
            "rollouts": rollouts,
            "dataset": dataset,
            "out": str(out),
            "overrides": overrides,
        }
        for n in sorted(names, key=lambda n: n != "LASER")
    ]  # LASER first: the bandits need its decoder
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=_init_worker) as pool:
        runs = _train_methods(pool, jobs)
        laser = next(r for r in runs if r["name"] == "LASER")
        bandits = pool.map(train_bandit, _bandit_jobs(laser, seed, bandit_iters, overrides))
    runs.sort(key=lambda r: names.index(r["name"]))
    files = draw_figures(out, runs, bandits, data_obs)
    fig3 = [{k: b[k] for k in ("kind", "alpha", "entropy", "q_mean")} for b in bandits]
    results = {
        "command": "laser-train figure reach-avoid",
        "seed": seed,
        "steps": steps,
        "dataset": dataset,
        "bandit_iters": bandit_iters,
        "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()},
        "wall_s": time.time() - t0,
        "figures": files,
        "methods": {r["name"]: r["summary"] for r in runs},
        "figure3": fig3,
        # the paper's Figure 3 claim: every Gaussian operating point is dominated by a flow one
        "figure3_dsrl_points_dominated_by_laser": dominated_points(fig3),
    }
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(results, indent=2))
    os.replace(tmp, out / "results.json")
    return results
