"""The bridge's simulation logic, free of any ROS API: an OGBench single-task env in MuJoCo.

Episode ``i`` (0-based) resets with ``seed + i``, as ``laser_train.evaluate`` does, so a rollout
over DDS and an in-process evaluation of the same checkpoint and seeds see the same episodes.
Sim time is a tick counter that advances at every reset and every step (``t = tick * dt``): it is
monotonic over the whole run, so an observation's stamp identifies it uniquely.

With a ``camera`` (:class:`sim_bridge.bridge.camera.CameraConfig`) the simulation also renders the
scene at every reset, every ``camera.interval`` steps and at the end of every episode;
:meth:`Simulation.take_frame` hands the encoded frame (stamped with the sim time of the state
rendered) to the bridge. Rendering only reads the state: the rollout is the same with and
without it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from laser_train.evaluate import control_dt, make_eval_env
from sim_bridge.bridge.camera import Camera, CameraConfig, Frame, make_camera_env, probe_gl


class ActionRejected(ValueError):
    """An action the bridge refuses to apply (one-line reason)."""


@dataclass
class StepRecord:
    episode: int
    step: int
    reward: float
    success: bool
    terminated: bool
    truncated: bool
    obs_stamp_ns: int  # the observation whose chunk produced this action
    chunk_index: int
    action_source: str  # 'policy' | 'timeout_hold'
    stamp_ns: int  # sim time after the step
    effector: np.ndarray  # world-frame effector position after the step
    action: np.ndarray  # the action applied, exactly as the environment got it (float32)
    # the state after the step (observation, qpos, qvel) and, at an episode's first step, the
    # reset state (prev_observation, prev_qpos, prev_qvel): what turns a bag into a dataset
    state: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return self.terminated or self.truncated


@dataclass
class EpisodeSummary:
    episode: int
    env: str
    task: str
    seed: int
    length: int = 0
    episode_return: float = 0.0
    success: bool = False
    time_to_success: float = math.nan
    start_stamp_ns: int = 0
    end_stamp_ns: int = 0
    rejected_actions: int = 0
    timeouts: int = 0
    reset: bool = False  # ended early by a reset request (Simulation.end_now)

    def as_strings(self) -> dict[str, str]:
        return {
            "episode": str(self.episode),
            "env": self.env,
            "task": self.task,
            "seed": str(self.seed),
            "length": str(self.length),
            "return": repr(float(self.episode_return)),
            "success": str(int(self.success)),
            "time_to_success": repr(float(self.time_to_success)),
            "start_stamp_ns": str(self.start_stamp_ns),
            "end_stamp_ns": str(self.end_stamp_ns),
            "rejected_actions": str(self.rejected_actions),
            "timeouts": str(self.timeouts),
            "reset": str(int(self.reset)),
        }


class Simulation:
    def __init__(
        self, env_name: str, *, seed: int = 0, episodes: int = 0, camera: CameraConfig | None = None
    ):
        """``camera``: render frames too; RenderError (one line) when off-screen GL does not
        work here -- checked now, before the first episode. A negative ``seed`` or
        ``episodes``: ValueError (gymnasium would refuse every reset; -1 episodes never end)."""
        if seed < 0:
            raise ValueError(f"seed must be >= 0 (episode i resets with seed + i), got {seed}")
        if episodes < 0:
            raise ValueError(f"episodes must be >= 0 (0: run until stopped), got {episodes}")
        self.env_name = env_name
        if camera is None:
            self.env = make_eval_env(env_name)
        else:
            probe_gl(camera.width, camera.height)
            self.env = make_camera_env(env_name, camera)
        self.dt = control_dt(self.env)
        self.camera = Camera(self.env, camera, self.dt) if camera is not None else None
        self._frame: Frame | None = None
        self.action_dim = int(self.env.action_space.shape[0])
        self.obs_dim = int(self.env.observation_space.shape[0])
        self.seed = seed
        self.max_episodes = episodes  # 0 -> run until stopped
        self.tick = 0
        self.episode = -1
        self.obs: np.ndarray | None = None
        self.summary: EpisodeSummary | None = None
        self.summaries: list[EpisodeSummary] = []
        self.needs_reset = True

    # -- time -----------------------------------------------------------------------------------
    @property
    def stamp_ns(self) -> int:
        return int(round(self.tick * self.dt * 1e9))

    @property
    def finished(self) -> bool:
        return self.max_episodes > 0 and len(self.summaries) >= self.max_episodes

    @property
    def frame_id(self) -> str:
        return f"{self.episode}:{self.summary.length if self.summary else 0}"

    # -- episode --------------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        self.episode += 1
        self.tick += 1
        seed = self.seed + self.episode
        self.obs, _ = self.env.reset(seed=seed)
        self.summary = EpisodeSummary(
            self.episode,
            self.env_name,
            self.env_name.split("-singletask-")[-1].replace("-v0", ""),
            seed,
            start_stamp_ns=self.stamp_ns,
            end_stamp_ns=self.stamp_ns,
        )
        self.needs_reset = False
        self._capture(0)
        return self.obs

    # -- camera ---------------------------------------------------------------------------------
    def _capture(self, step: int, last: bool = False) -> None:
        if self.camera is not None and self.camera.due(step, last):
            self._frame = self.camera.capture(self.stamp_ns, self.episode, step)

    def take_frame(self) -> Frame | None:
        """The frame rendered at the last reset or step (once), or None."""
        f, self._frame = self._frame, None
        return f

    def validate_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape[0] != self.action_dim:
            raise ActionRejected(
                f"action has {a.shape[0]} values, {self.env_name} expects {self.action_dim}"
            )
        if not np.isfinite(a).all():
            raise ActionRejected(
                f"action value {int(np.flatnonzero(~np.isfinite(a))[0])} is not finite"
            )
        if np.abs(a).max() > 1.0 + 1e-9:
            raise ActionRejected(f"action value {float(np.abs(a).max()):.4g} is outside [-1, 1]")
        return a

    def reject(self) -> None:
        if self.summary is not None:
            self.summary.rejected_actions += 1

    def _state(self, prev_obs: np.ndarray, info: dict, first: bool) -> dict[str, np.ndarray]:
        """OGBench's step info has ``qpos``/``qvel`` after the step and ``prev_qpos``/``prev_qvel``
        before it (at the first step: the reset state, as nothing moves between reset and step)."""
        if "qpos" not in info:  # an env without MuJoCo state in its info: nothing to add
            return {}
        out = {"observation": np.asarray(self.obs), "qpos": info["qpos"], "qvel": info["qvel"]}
        if first:
            out.update(
                prev_observation=np.asarray(prev_obs),
                prev_qpos=info["prev_qpos"],
                prev_qvel=info["prev_qvel"],
            )
        return out

    def end_now(self) -> None:
        """End the running episode before it terminates (a reset request): its summary is
        closed as it stands, ``reset`` set, not a success."""
        assert self.summary is not None and not self.needs_reset
        s = self.summary
        s.reset, s.success, s.end_stamp_ns = True, False, self.stamp_ns
        self.summaries.append(s)
        self.needs_reset = True

    def step(
        self, action: np.ndarray, *, obs_stamp_ns: int, chunk_index: int, source: str = "policy"
    ) -> StepRecord:
        """Apply one validated action; closes the episode summary when the episode ends."""
        assert self.summary is not None and not self.needs_reset
        applied = action.astype(np.float32)
        prev_obs = self.obs
        self.obs, reward, terminated, truncated, info = self.env.step(applied)
        self.tick += 1
        s = self.summary
        s.length += 1
        s.episode_return += float(reward)
        success = bool(info.get("success", False))
        if success and math.isnan(s.time_to_success):
            s.time_to_success = float(s.length)
        if source != "policy":
            s.timeouts += 1
        rec = StepRecord(
            self.episode,
            s.length,
            float(reward),
            success,
            bool(terminated),
            bool(truncated),
            obs_stamp_ns,
            chunk_index,
            source,
            self.stamp_ns,
            np.asarray(info.get("proprio/effector_pos", np.zeros(3)), dtype=np.float64),
            applied,
            self._state(prev_obs, info, first=s.length == 1),
        )
        self._capture(s.length, last=rec.done)
        if rec.done:
            s.success = success
            s.end_stamp_ns = self.stamp_ns
            self.summaries.append(s)
            self.needs_reset = True
        return rec
