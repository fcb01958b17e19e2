r"""The 2-D reach-avoid environment of the paper's Figure 1 (Sec. 3.1, Appendix E), its behaviour
dataset, and its ground-truth ``Q*``.

Appendix E fixes the rules: a 2-D position, a 2-D velocity action, two separate start ranges at
the bottom, a goal at the top, and obstacles where "if the agents' next state is inside the
obstacles, we set ``s' = s``". It leaves the sizes open; the ones chosen here (``LAYOUT``) make
Figure 1's story visible:

* arena ``[-1, 1]^2`` (leaving it counts as hitting an obstacle: ``s' = s``);
* a wall ``x in [-0.8, 0.55], y in [-0.15, 0.05]`` between the starts and the goal, off-centre,
  so that from the left start range the greedy direction (straight up) runs into the wall and the
  way round is either the narrow left gap (0.2 wide) or the far right gap (0.45 wide);
* start ranges ``x in [-0.75, -0.45]`` (left) and ``[0.45, 0.75]`` (right), ``y in [-0.9, -0.75]``;
* the goal: the disc of radius 0.15 at ``(0, 0.75)``;
* ``s' = s + 0.08 clip(a, -1, 1)``, 100 steps at most;
* OGBench's single-task convention for reward and termination: ``r = success - 1`` (``-1`` per
  step, ``0`` on the step that reaches the goal), ``terminated`` at the goal, ``info['success']``.

The behaviour dataset (``generate_dataset``; ``laser-data generate reach-avoid``): a waypoint
controller goes round the wall by the left or the right gap with probability 1/2 each, from either
start range, with Gaussian action noise (std 0.4) so that its actions cover a wide cone; a fifth of
the episodes are "greedy" failures that head straight for the goal and stall at the wall. Written in
OGBench's non-compact layout (``observations, actions, next_observations, rewards, masks,
terminals``), so ``ChunkSampler`` and every agent read it as they read an OGBench file.

``Q*`` (``OptimalQ``): the geodesic distance to the goal around the wall by Dijkstra on a 241 x 241
grid (8-neighbour moves), ``T(s) = dist / 0.08`` steps, ``V*(s) = -(1 - gamma^T) / (1 - gamma)``,
``Q*(s, a) = r + gamma V*(s')`` with ``s'`` by the rules above; bilinear in ``s'``
(``grid_sample``), hence differentiable in ``a``. It is the "ground-truth Q-function" of the
bandit figures (3 and 7).
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch


@dataclass(frozen=True)
class Layout:
    wall: tuple[float, float, float, float] = (-0.8, 0.55, -0.15, 0.05)  # x0, x1, y0, y1
    start_left: tuple[float, float, float, float] = (-0.75, -0.45, -0.9, -0.75)
    start_right: tuple[float, float, float, float] = (0.45, 0.75, -0.9, -0.75)
    goal: tuple[float, float] = (0.0, 0.75)
    goal_radius: float = 0.15
    speed: float = 0.08
    max_steps: int = 100
    # the state of Figure 2 (white circle in Figure 1): below the wall, above the left start range
    probe: tuple[float, float] = (-0.6, -0.3)


LAYOUT = Layout()
DATASET_NAME = "reach-avoid"


def blocked(p: np.ndarray, layout: Layout = LAYOUT) -> np.ndarray:
    """Positions ``(..., 2)`` inside the wall or outside the arena."""
    x, y = p[..., 0], p[..., 1]
    x0, x1, y0, y1 = layout.wall
    in_wall = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    return in_wall | (np.abs(x) > 1.0) | (np.abs(y) > 1.0)


def at_goal(p: np.ndarray, layout: Layout = LAYOUT) -> np.ndarray:
    return np.hypot(p[..., 0] - layout.goal[0], p[..., 1] - layout.goal[1]) <= layout.goal_radius


def step_position(p: np.ndarray, a: np.ndarray, layout: Layout = LAYOUT) -> np.ndarray:
    """Appendix E's rule: ``s' = s + speed clip(a)``, and ``s' = s`` where
    that lands in an obstacle."""
    nxt = p + layout.speed * np.clip(a, -1.0, 1.0)
    return np.where(blocked(nxt, layout)[..., None], p, nxt)


class ReachAvoidEnv(gym.Env):
    """Gymnasium env: observation = position (2,), action = velocity (2,) in [-1, 1].

    ``reset(seed=k)`` draws the start from the left range for even ``k`` and the right range for
    odd ``k`` (so any evaluation over consecutive seeds covers both), or from ``options['side']``.
    """

    metadata = {"render_modes": []}

    def __init__(self, layout: Layout = LAYOUT):
        self.layout = layout
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._pos = np.zeros(2)
        self._t = 0

    def control_timestep(self) -> float:
        return 0.05

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        side = (options or {}).get("side")
        if side is None:
            side = (
                "left"
                if (seed is None and self.np_random.random() < 0.5)
                or (seed is not None and seed % 2 == 0)
                else "right"
            )
        if side not in ("left", "right"):
            raise ValueError(f"side must be 'left' or 'right', got {side!r}")
        x0, x1, y0, y1 = self.layout.start_left if side == "left" else self.layout.start_right
        self._pos = np.array([self.np_random.uniform(x0, x1), self.np_random.uniform(y0, y1)])
        self._t = 0
        return self._pos.astype(np.float32), {"side": side, "success": False}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(2)
        if not np.all(np.isfinite(a)):
            raise ValueError(f"reach-avoid: non-finite action {a}")
        self._pos = step_position(self._pos, a, self.layout)
        self._t += 1
        success = bool(at_goal(self._pos, self.layout))
        return (
            self._pos.astype(np.float32),
            float(success) - 1.0,
            success,
            self._t >= self.layout.max_steps and not success,
            {"success": success},
        )


# -- the behaviour dataset ------------------------------------------------------------------------
def _route(side_gap: str, layout: Layout) -> list[np.ndarray]:
    gx = -0.9 if side_gap == "left" else 0.78
    y0, y1 = layout.wall[2], layout.wall[3]
    return [np.array([gx, y0 - 0.2]), np.array([gx, y1 + 0.2]), np.array(layout.goal)]


def generate_dataset(
    episodes: int,
    seed: int = 0,
    *,
    noise: float = 0.4,
    greedy_fraction: float = 0.2,
    layout: Layout = LAYOUT,
) -> dict[str, np.ndarray]:
    """Noisy waypoint demonstrations (module docstring), OGBench's non-compact layout, float32."""
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    rng = np.random.default_rng(seed)
    env = ReachAvoidEnv(layout)
    cols: dict[str, list] = {
        k: []
        for k in ("observations", "actions", "next_observations", "rewards", "masks", "terminals")
    }
    for ep in range(episodes):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        greedy = rng.random() < greedy_fraction
        waypoints = (
            [np.array(layout.goal)]
            if greedy
            else _route("left" if rng.random() < 0.5 else "right", layout)
        )
        done = False
        while not done:
            p = obs.astype(np.float64)
            while len(waypoints) > 1 and np.linalg.norm(waypoints[0] - p) < 0.1:
                waypoints.pop(0)
            direction = waypoints[0] - p
            a = np.clip(
                direction / max(np.linalg.norm(direction), 1e-6) + noise * rng.standard_normal(2),
                -1,
                1,
            )
            nxt, r, terminated, truncated, _ = env.step(a)
            done = terminated or truncated
            for k, v in (
                ("observations", obs),
                ("actions", a),
                ("next_observations", nxt),
                ("rewards", r),
                ("masks", 0.0 if terminated else 1.0),
                ("terminals", float(done)),
            ):
                cols[k].append(v)
            obs = nxt
    return {k: np.asarray(v, dtype=np.float32) for k, v in cols.items()}


def save_dataset(data: dict[str, np.ndarray], path: str) -> None:
    """``np.savez`` written to a temporary name and renamed (never a half-written file)."""
    import os

    tmp = f"{path}.tmp.npz"
    np.savez(tmp, **data)
    os.replace(tmp, path)


# -- the ground-truth Q ---------------------------------------------------------------------------
def optimal_value_grid(gamma: float, n: int = 241, layout: Layout = LAYOUT) -> np.ndarray:
    """``V*`` on an ``n x n`` grid over the arena (``[i, j]`` = ``(x_j, y_i)``); blocked cells get
    the worst value. Geodesic distance by Dijkstra from the goal cells (8-neighbour moves)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    g = np.linspace(-1.0, 1.0, n)
    xx, yy = np.meshgrid(g, g)
    pts = np.stack([xx, yy], -1)
    free = ~blocked(pts, layout)
    h = g[1] - g[0]
    idx = np.arange(n * n).reshape(n, n)
    rows, cols, w = [], [], []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        a = idx[max(0, -di) : n - max(0, di), max(0, -dj) : n - max(0, dj)]
        b = idx[max(0, di) : n + min(0, di) or n, max(0, dj) : n + min(0, dj) or n]
        ok = free.ravel()[a.ravel()] & free.ravel()[b.ravel()]
        rows.append(a.ravel()[ok])
        cols.append(b.ravel()[ok])
        w.append(np.full(ok.sum(), h * np.hypot(di, dj)))
    graph = coo_matrix(
        (np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n * n, n * n)
    ).tocsr()
    goal = np.flatnonzero((at_goal(pts, layout) & free).ravel())
    dist = dijkstra(graph, directed=False, indices=goal, min_only=True).reshape(n, n)
    steps = dist / layout.speed
    v = -(1.0 - gamma**steps) / (1.0 - gamma)
    worst = -1.0 / (1.0 - gamma)
    v[~np.isfinite(v) | ~free] = worst
    return v.astype(np.float32)


class OptimalQ(torch.nn.Module):
    """``Q*(s, a) = r(s') + gamma V*(s') [s' not at the goal]``, ``s'`` by Appendix E's rule;
    differentiable in ``a`` through the bilinear ``V*`` (zero gradient
    where the move is blocked)."""

    def __init__(self, gamma: float, layout: Layout = LAYOUT, n: int = 241):
        super().__init__()
        self.gamma, self.layout = gamma, layout
        self.register_buffer(
            "v", torch.from_numpy(optimal_value_grid(gamma, n, layout))[None, None]
        )

    def value(self, p: torch.Tensor) -> torch.Tensor:
        grid = p.reshape(1, -1, 1, 2).to(self.v.dtype)
        return torch.nn.functional.grid_sample(
            self.v, grid, align_corners=True, padding_mode="border"
        ).reshape(p.shape[:-1])

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        nxt = s + self.layout.speed * a.clamp(-1.0, 1.0)
        x0, x1, y0, y1 = self.layout.wall
        x, y = nxt[..., 0], nxt[..., 1]
        hit = ((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)) | (x.abs() > 1) | (y.abs() > 1)
        nxt = torch.where(hit[..., None], s.expand_as(nxt), nxt)
        goal = torch.tensor(self.layout.goal, dtype=nxt.dtype)
        reached = (nxt - goal).norm(dim=-1) <= self.layout.goal_radius
        return torch.where(reached, torch.zeros_like(x), -1.0 + self.gamma * self.value(nxt))
