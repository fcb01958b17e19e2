"""Synthetic rollout bags with known ground truth (for tests and the benchmark).

:func:`write_rollout_bag` plays bridge, policy node and recorder: it writes, with
:class:`sim_bridge.bag.writer.BagWriter` and CDR bytes from ``rosbags``' ROS2_JAZZY typestore,
exactly the topics of docs/topics.md for a list of episodes, and returns the values an
analysis must find (episode table, latencies, action statistics, chunk usage, rejections),
computed here independently of the analysis code.

Timeline per chunk: the bridge publishes ``/laser/observation`` (stamp = sim time), the policy
answers after a latency with ``/laser/action_chunk`` (same stamp and frame_id), the bridge
applies actions ``0..h-1`` (one ``/sim/step``, ``/sim/effector``, ``/clock`` per step) and asks
again.  An episode that ends mid-chunk leaves the rest of the chunk unused.  ``timeout_steps``
makes the first chunk of an episode late: the bridge applies that many ``timeout_hold`` steps
while it waits.

``camera``: also the bridge's camera frames (``/sim/camera/image/compressed``, synthetic JPEG or
PNG images), one at each reset, one every ``every`` steps and one at the end of each episode,
as the bridge renders them. Without it the bag has no camera channel, like a rollout without
``--camera``. Either way a reset advances sim time by one tick, as the bridge's does: every
stamp is unique and none is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from laser_ros.topics import CAMERA, OPTIONAL_TOPICS, TOPIC_TYPES
from sim_bridge.bag import format as bag_format
from sim_bridge.bag.writer import BagWriter

UNKNOWN_TOPIC = ("/extra/chatter", "std_msgs/msg/String")


def typestore():
    """rosbags' ROS2_JAZZY typestore, built once (the recorder's own,
    :func:`sim_bridge.bag.format.typestore`)."""
    return bag_format.typestore()


class Encoder:
    """Builds and serialises the rollout messages with rosbags (the reference encoder)."""

    def __init__(self):
        ts = typestore()
        self.ts = ts
        T = ts.types
        self.Time = T["builtin_interfaces/msg/Time"]
        self.Duration = T["builtin_interfaces/msg/Duration"]
        self.Header = T["std_msgs/msg/Header"]
        self.JointState = T["sensor_msgs/msg/JointState"]
        self.JointTrajectory = T["trajectory_msgs/msg/JointTrajectory"]
        self.JointTrajectoryPoint = T["trajectory_msgs/msg/JointTrajectoryPoint"]
        self.DiagnosticArray = T["diagnostic_msgs/msg/DiagnosticArray"]
        self.DiagnosticStatus = T["diagnostic_msgs/msg/DiagnosticStatus"]
        self.KeyValue = T["diagnostic_msgs/msg/KeyValue"]
        self.PointStamped = T["geometry_msgs/msg/PointStamped"]
        self.Point = T["geometry_msgs/msg/Point"]
        self.Clock = T["rosgraph_msgs/msg/Clock"]
        self.String = T["std_msgs/msg/String"]
        self.CompressedImage = T["sensor_msgs/msg/CompressedImage"]
        self._empty = np.zeros(0, dtype=np.float64)

    def time(self, ns: int):
        return self.Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))

    def header(self, ns: int, frame: str):
        return self.Header(stamp=self.time(ns), frame_id=frame)

    def ser(self, msg) -> bytes:
        return bytes(self.ts.serialize_cdr(msg, msg.__msgtype__))

    def observation(self, stamp: int, frame: str, obs) -> bytes:
        e = self._empty
        return self.ser(
            self.JointState(
                header=self.header(stamp, frame),
                name=[],
                position=np.asarray(obs, dtype=np.float64),
                velocity=e,
                effort=e,
            )
        )

    def action_chunk(self, stamp: int, frame: str, actions: np.ndarray, dt_ns: int) -> bytes:
        e = self._empty
        pts = [
            self.JointTrajectoryPoint(
                positions=np.asarray(a, dtype=np.float64),
                velocities=e,
                accelerations=e,
                effort=e,
                time_from_start=self.Duration(
                    sec=int(j * dt_ns // 10**9), nanosec=int(j * dt_ns % 10**9)
                ),
            )
            for j, a in enumerate(actions)
        ]
        names = [f"a{i}" for i in range(actions.shape[1])]
        return self.ser(
            self.JointTrajectory(header=self.header(stamp, frame), joint_names=names, points=pts)
        )

    def diag(self, stamp: int, statuses: Iterable[tuple[int, str, str, dict[str, Any]]]) -> bytes:
        st = [
            self.DiagnosticStatus(
                level=int(level),
                name=name,
                message=message,
                hardware_id="",
                values=[self.KeyValue(key=k, value=str(v)) for k, v in vals.items()],
            )
            for level, name, message, vals in statuses
        ]
        return self.ser(self.DiagnosticArray(header=self.header(stamp, ""), status=st))

    def point(self, stamp: int, xyz) -> bytes:
        return self.ser(
            self.PointStamped(
                header=self.header(stamp, "world"),
                point=self.Point(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
            )
        )

    def clock(self, stamp: int) -> bytes:
        return self.ser(self.Clock(clock=self.time(stamp)))

    def string(self, s: str) -> bytes:
        return self.ser(self.String(data=s))

    def image(self, stamp: int, fmt: str, data: bytes) -> bytes:
        return self.ser(
            self.CompressedImage(
                header=self.header(stamp, "camera"),
                format=fmt,
                data=np.frombuffer(data, dtype=np.uint8),
            )
        )


def synthetic_frame(width: int, height: int, episode: int, step: int, fmt: str = "jpeg") -> bytes:
    """An encoded ``width`` x ``height`` test image: a gradient whose colour moves with the
    step, a block whose position encodes the episode (never one flat colour)."""
    from sim_bridge.bridge.camera import encode

    y, x = np.mgrid[0:height, 0:width]
    img = np.stack(
        [
            (x * 255 // max(1, width - 1) + 9 * step) % 256,
            (y * 255 // max(1, height - 1)) % 256,
            np.full_like(x, (60 * episode) % 256),
        ],
        axis=-1,
    ).astype(np.uint8)
    bx = (episode * 7) % max(1, width - width // 4)
    img[: height // 4, bx : bx + width // 4] = 255
    return encode(img, fmt)


def _fmt_float(x: float) -> str:
    return "nan" if isinstance(x, float) and math.isnan(x) else repr(float(x))


@dataclass
class _Layout:
    """What every step of a synthetic rollout looks like (write_rollout_bag's arguments)."""

    h: int
    action_dim: int
    obs_dim: int
    dt_ns: int
    step_wall: int
    omit: set[str]
    unknown_topic: bool
    diag_every: int
    latency_ms: tuple[float, float]
    late_latency_ms: float
    env_name: str
    cam: dict[str, Any]
    with_camera: bool
    applied: dict[int, str]
    chunks_after_first_step: bool
    policies: list[tuple[int, dict[str, Any]]]


@dataclass
class _Episode:
    """One episode while it is written: its spec and what happened so far."""

    index: int
    n_steps: int
    succ_at: int | None
    timeout_steps: int
    task: str
    seed: int
    rejected: int
    start_stamp: int = 0
    rewards: list[float] = field(default_factory=list)
    first_success: int | None = None
    step_in_ep: int = 0
    timeouts: int = 0


class _SyntheticRollout:
    """Plays bridge, policy node and recorder into one bag: the sim clock (``gstep`` steps of
    ``dt_ns``), the log clock (``log``, ns) and the ground truth gathered so far."""

    def __init__(
        self, w: BagWriter, enc: Encoder, rng: np.random.Generator, lay: _Layout, log: int
    ):
        self.w, self.enc, self.rng, self.lay, self.log = w, enc, rng, lay, log
        self.gstep = 0  # global step: sim time = gstep * dt
        self.truth_eps: list[dict[str, Any]] = []
        self.latencies_ms: list[float] = []
        self.all_actions: list[np.ndarray] = []
        self.usage_hist: dict[int, int] = {}
        self.chunks = 0
        self.timeouts_total = 0
        self.policy_steps = 0
        self.rejected_total = 0
        self.diag_count = 0
        self.policy_rejects = 0
        self.first_ep_actions: list[np.ndarray] = []  # applied actions of episode 0 (policy steps)
        self.first_ep_effector: list[tuple[float, float, float]] = []
        self.effector = np.zeros(3)
        self.frames: list[dict[str, Any]] = []
        self.generation = 0  # the policy serving (1-based index into lay.policies; 0: none)
        self.since = ""  # stamp of the first observation it answered
        self.since_stamps: list[int] = []
        self.episode_policies: dict[int, list[int]] = {}  # episode -> generations, in order

    def put(self, topic: str, data_fn, t_log: int) -> None:
        if topic not in self.lay.omit:
            self.w.write(topic, data_fn(), t_log)

    def put_frame(
        self, ei: int, step: int, ret: float, success: bool, t_log: int, last: bool = False
    ) -> None:
        """The bridge's camera frame of the state at sim time ``gstep`` (after ``step`` steps;
        ``last``: the episode's final step, which always gets one)."""
        cam = self.lay.cam
        if not self.lay.with_camera or (step % int(cam["every"]) and not last):
            return
        st = self.gstep * self.lay.dt_ns
        data = synthetic_frame(int(cam["width"]), int(cam["height"]), ei, step, cam["format"])
        self.put(CAMERA, lambda: self.enc.image(st, cam["format"], data), t_log)
        self.frames.append(
            {"stamp_ns": st, "episode": ei, "step": step, "return": ret, "success": success}
        )

    def episode(self, ei: int, spec: dict[str, Any]) -> None:
        """Reset, then observation -> chunk -> steps until the episode ends, then its summary."""
        succ_at = spec.get("success_at")
        ep = _Episode(
            index=ei,
            n_steps=int(succ_at) if succ_at else int(spec["length"]),
            succ_at=succ_at,
            timeout_steps=int(spec.get("timeout_steps", 0)),
            task=str(spec.get("task", "task1")),
            seed=int(spec.get("seed", 1000 + ei)),
            rejected=int(spec.get("rejected_actions", 0)),
        )
        self.effector = self.rng.normal(0, 0.1, 3)
        # the bridge's reset advances sim time (stamps stay unique, none is 0), then renders
        self.gstep += 1
        ep.start_stamp = self.gstep * self.lay.dt_ns
        if self.lay.with_camera:
            self.put_frame(ei, 0, 0.0, False, self.log)
            self.log += 1000
        first_chunk = True
        while ep.step_in_ep < ep.n_steps:
            self._chunk(ep, first_chunk)
            first_chunk = False
        self._finish(ep, spec)

    def _chunk(self, ep: _Episode, first_chunk: bool) -> None:
        """One observation, its chunk (late, after hold steps, when the episode asks for
        timeouts) and the steps that apply it."""
        lay, enc, rng = self.lay, self.enc, self.rng
        obs_stamp = self.gstep * lay.dt_ns
        frame = f"{ep.index}:{ep.step_in_ep}"
        obs = rng.normal(size=lay.obs_dim)
        self._swap_policy(ep, obs_stamp)
        obs_log = self.log
        self.put("/laser/observation", lambda: enc.observation(obs_stamp, frame, obs), obs_log)
        actions = np.clip(rng.uniform(-1.25, 1.25, size=(lay.h, lay.action_dim)), -1.0, 1.0)
        late = first_chunk and ep.timeout_steps > 0
        lat = lay.late_latency_ms if late else float(rng.uniform(*lay.latency_ms))
        chunk_log = obs_log + int(lat * 1e6)
        self.log = obs_log + 1000
        if late:  # the bridge holds while the chunk is late
            self._hold(ep, obs_stamp, chunk_log)
        self.log = max(self.log, chunk_log)

        def put_chunk(t: int) -> None:
            self.put(
                "/laser/action_chunk",
                lambda: enc.action_chunk(obs_stamp, frame, actions, lay.dt_ns),
                t,
            )

        if not lay.chunks_after_first_step:
            put_chunk(self.log)
        if "/laser/observation" not in lay.omit and "/laser/action_chunk" not in lay.omit:
            self.latencies_ms.append((self.log - obs_log) / 1e6)
        self.chunks += 1
        self.all_actions.append(actions)
        used = self._apply(ep, obs_stamp, actions, put_chunk)
        self.usage_hist[used] = self.usage_hist.get(used, 0) + 1
        if used and self.generation:
            gens = self.episode_policies.setdefault(ep.index, [])
            if self.generation not in gens:
                gens.append(self.generation)

    def _swap_policy(self, ep: _Episode, obs_stamp: int) -> None:
        """A hot swap before this observation when ``lay.policies`` says so: the node reports
        the new identity at once (no since-stamp yet), then answers this observation with it."""
        pols = self.lay.policies
        if self.generation < len(pols) and pols[self.generation][0] <= self.chunks:
            self.generation += 1
            self.since = ""
            self._diagnostics(ep)
        if self.generation and not self.since:
            self.since = str(obs_stamp)
            self.since_stamps.append(obs_stamp)

    def _advance(self, ep: _Episode) -> tuple[int, int]:
        """One environment step: its reward, success (0/1) and sim stamp."""
        self.gstep += 1
        ep.step_in_ep += 1
        r = float(np.round(self.rng.uniform(-1, 0), 6))
        ep.rewards.append(r)
        succ = 1 if (ep.succ_at and ep.step_in_ep == ep.n_steps) else 0
        if succ and ep.first_success is None:
            ep.first_success = ep.step_in_ep
        self.log += self.lay.step_wall
        return succ, self.gstep * self.lay.dt_ns

    def _step_values(
        self, ep: _Episode, succ: int, obs_stamp: int, chunk_index: int, source: str, action: str
    ) -> dict[str, Any]:
        """The values of one /sim/step status, as the bridge writes them."""
        return {
            "episode": ep.index,
            "step": ep.step_in_ep,
            "reward": _fmt_float(ep.rewards[-1]),
            "success": succ,
            "terminated": succ,
            "truncated": int(ep.step_in_ep == ep.n_steps and not ep.succ_at),
            "obs_stamp_ns": obs_stamp,
            "chunk_index": chunk_index,
            "action_source": source,
            "action": action,
        }

    def _write_step(self, ep: _Episode, st: int, vals: dict[str, Any], put_chunk=None) -> None:
        """/sim/step (then the chunk, when it is logged after its first step), /sim/effector,
        /clock and the camera frame of one step."""
        enc = self.enc
        self.put("/sim/step", lambda: enc.diag(st, [(0, "sim_bridge/step", "", vals)]), self.log)
        if put_chunk is not None:
            put_chunk(self.log + 5_000)
        self.put("/sim/effector", lambda: enc.point(st, self.effector), self.log + 10_000)
        self.put("/clock", lambda: enc.clock(st), self.log + 20_000)
        self.put_frame(
            ep.index,
            ep.step_in_ep,
            sum(ep.rewards),
            ep.first_success is not None,
            self.log + 25_000,
            last=ep.step_in_ep == ep.n_steps,
        )

    def _hold(self, ep: _Episode, obs_stamp: int, chunk_log: int) -> None:
        """``timeout_hold`` steps (zero action) until the late chunk arrives."""
        hold = ",".join(["0.0"] * self.lay.action_dim)
        for _ in range(min(ep.timeout_steps, ep.n_steps - ep.step_in_ep)):
            succ, st = self._advance(ep)
            ep.timeouts += 1
            vals = self._step_values(
                ep, succ, obs_stamp, 0, "timeout_hold", self.lay.applied.get(self.gstep, hold)
            )
            self._write_step(ep, st, vals)
            if ep.index == 0:
                self.first_ep_effector.append(tuple(float(x) for x in self.effector))
            self.log += 30_000
            if self.log >= chunk_log:
                break

    def _apply(self, ep: _Episode, obs_stamp: int, actions: np.ndarray, put_chunk) -> int:
        """The policy steps of one chunk, until it or the episode ends; returns how many."""
        lay = self.lay
        used = 0
        for j in range(lay.h):
            if ep.step_in_ep >= ep.n_steps:
                break
            used += 1
            self.policy_steps += 1
            if lay.action_dim >= 3:
                self.effector = self.effector + 0.01 * actions[j][:3]
            succ, st = self._advance(ep)
            # the bridge applies (and records) the chunk's point in float32
            point = ",".join(repr(float(x)) for x in actions[j].astype(np.float32))
            vals = self._step_values(
                ep, succ, obs_stamp, j, "policy", lay.applied.get(self.gstep, point)
            )
            self._write_step(
                ep, st, vals, put_chunk if lay.chunks_after_first_step and j == 0 else None
            )
            if ep.index == 0:
                self.first_ep_actions.append(actions[j].copy())
                self.first_ep_effector.append(tuple(float(x) for x in self.effector))
            self.log += 30_000
            if self.gstep % lay.diag_every == 0:
                self._diagnostics(ep)
        return used

    def _diagnostics(self, ep: _Episode) -> None:
        """The periodic /diagnostics statuses of both nodes (and a message on the unknown
        topic)."""
        self.diag_count += 1
        if self.lay.unknown_topic:
            self.put(UNKNOWN_TOPIC[0], lambda: self.enc.string(f"hello {self.gstep}"), self.log)
        self.policy_rejects += 1 if self.diag_count % 3 == 0 else 0
        pol = {
            "rejected_inputs": self.policy_rejects,
            "last_reject_reason": "obs_dim mismatch",
            "latency_ms_mean": 7.5,
            "latency_ms_p95": 12.25,
            "checkpoint": "runs/demo/ckpt_final.safetensors",
            "sha256": "ab" * 32,
            "agent": "laser",
            "env": self.lay.env_name,
            "step": 100000,
        }
        if self.generation:
            pol.update(self.lay.policies[self.generation - 1][1])
            pol["policy_generation"] = self.generation
            pol["policy_since_stamp_ns"] = self.since
        bri = {
            "rejected_actions": self.rejected_total,
            "timeouts": self.timeouts_total + ep.timeouts,
        }
        self.put(
            "/diagnostics",
            lambda: self.enc.diag(
                self.gstep * self.lay.dt_ns,
                [(0, "laser_policy_node", "ok", pol), (0, "sim_bridge_node", "ok", bri)],
            ),
            self.log,
        )
        self.log += 1000

    def _finish(self, ep: _Episode, spec: dict[str, Any]) -> None:
        """The episode's ground-truth row and its /sim/episode summary (``spec["summary"]``
        overrides some of its values)."""
        ret = 0.0
        for r in ep.rewards:
            ret += r
        success = 1 if ep.first_success is not None else 0
        tts = float(ep.first_success) if ep.first_success is not None else float("nan")
        end_stamp = self.gstep * self.lay.dt_ns
        self.timeouts_total += ep.timeouts
        self.rejected_total += ep.rejected
        row = {
            "episode": ep.index,
            "env": self.lay.env_name,
            "task": ep.task,
            "seed": ep.seed,
            "length": ep.n_steps,
            "return": ret,
            "success": success,
            "time_to_success": tts,
            "start_stamp_ns": ep.start_stamp,
            "end_stamp_ns": end_stamp,
            "rejected_actions": ep.rejected,
            "timeouts": ep.timeouts,
        }
        self.truth_eps.append(dict(row))
        summ = dict(row)
        summ.update(spec.get("summary", {}))
        self.log += self.lay.step_wall
        vals = {k: (_fmt_float(v) if isinstance(v, float) else v) for k, v in summ.items()}
        self.put(
            "/sim/episode",
            lambda: self.enc.diag(end_stamp, [(0, "sim_bridge/episode", "", vals)]),
            self.log,
        )
        self.log += 1000

    def truth(self, bag_dir: str | Path) -> dict[str, Any]:
        """What an analysis of the bag must find."""
        lay, w = self.lay, self.w
        policies = (
            {"episode_policies": self.episode_policies, "policy_since_stamps": self.since_stamps}
            if lay.policies
            else {}
        )
        acts = (
            np.concatenate(self.all_actions) if self.all_actions else np.zeros((0, lay.action_dim))
        )
        return {
            "bag": str(getattr(w, "path", bag_dir)),
            "episodes": self.truth_eps,
            "n_episodes": len(self.truth_eps),
            "successes": sum(e["success"] for e in self.truth_eps),
            "latencies_ms": self.latencies_ms,
            "actions": acts,
            "action_mean": acts.mean(axis=0) if len(acts) else None,
            "action_std": acts.std(axis=0) if len(acts) else None,
            "saturation_frac": (np.abs(acts) >= 1.0).mean(axis=0) if len(acts) else None,
            "chunks": self.chunks,
            "usage_hist": self.usage_hist,
            "policy_steps": self.policy_steps,
            "timeout_steps": self.timeouts_total,
            "rejected_actions": self.rejected_total,
            "policy_rejected_inputs": self.policy_rejects,
            "diagnostics_messages": self.diag_count,
            "first_episode_actions": np.array(self.first_ep_actions),
            "first_episode_effector": np.array(self.first_ep_effector),
            "h": lay.h,
            "action_dim": lay.action_dim,
            "message_count": getattr(w, "message_count", None),
            "frames": self.frames,
            "camera_fps": (1e9 / (int(lay.cam["every"]) * lay.dt_ns) if lay.with_camera else None),
            **policies,
        }


def write_rollout_bag(
    bag_dir: str | Path,
    episodes: list[dict[str, Any]],
    *,
    h: int = 4,
    action_dim: int = 3,
    obs_dim: int = 6,
    control_dt: float = 0.05,
    seed: int = 0,
    omit_topics: Iterable[str] = (),
    unknown_topic: bool = True,
    diag_every: int = 20,
    latency_ms: tuple[float, float] = (2.0, 30.0),
    late_latency_ms: float = 400.0,
    step_wall_ms: float = 1.0,
    base_log_ns: int = 1_700_000_000_000_000_000,
    env_name: str = "cube-single-play-v0",
    writer: BagWriter | None = None,
    writer_kwargs: dict[str, Any] | None = None,
    encoder: Encoder | None = None,
    close: bool = True,
    camera: dict[str, Any] | None = None,
    applied_actions: dict[int, str] | None = None,
    chunks_after_first_step: bool = False,
    policies: list[tuple[int, dict[str, Any]]] | None = None,
) -> dict[str, Any]:
    """Write a rollout bag; return its ground truth.

    ``episodes``: dicts with ``length`` (steps if it fails), ``success_at`` (1-based step at
    which it succeeds and terminates, or None), optional ``task``, ``seed``,
    ``rejected_actions``, ``timeout_steps``, ``summary`` (values that override what the
    bridge's /sim/episode reports, to make it disagree with /sim/step).

    ``applied_actions``: {global step (1-based): text} replaces that step's ``action`` value in
    /sim/step (a bad command, for the analysis to flag).

    ``chunks_after_first_step``: log each chunk just after the first step that applied it, as
    DDS may deliver the bridge's step to a recorder before the policy node's chunk.

    ``policies``: ``[(first chunk, status values), ...]``, the first at chunk 0: the policy
    node serves these in turn (hot swaps before the given chunk, counted over the bag from 0),
    its status carrying their values (``checkpoint``, ``weights_sha256``, ...),
    ``policy_generation`` and ``policy_since_stamp_ns``; the ground truth then has
    ``episode_policies`` ({episode: generations that answered it}) and
    ``policy_since_stamps``.

    ``camera``: ``{"width", "height", "every", "format"}`` (each optional; defaults 32, 24, 2,
    "jpeg"; ``{}``: all defaults): write camera frames; the ground truth then has ``frames``
    (per frame: stamp, episode, step, return and success so far, as a caption shows them) and
    ``camera_fps``.
    """
    rng = np.random.default_rng(seed)
    enc = encoder or Encoder()
    with_camera = camera is not None
    omit = set(omit_topics) | (set() if with_camera else {CAMERA})
    cam = {"width": 32, "height": 24, "every": 2, "format": "jpeg", **(camera or {})}
    w = writer or BagWriter(bag_dir, **(writer_kwargs or {}))
    for t, ty in TOPIC_TYPES.items():
        if t not in omit and (t not in OPTIONAL_TOPICS or with_camera):
            w.add_topic(t, ty)
    if unknown_topic:
        w.add_topic(*UNKNOWN_TOPIC)
    lay = _Layout(
        h=h,
        action_dim=action_dim,
        obs_dim=obs_dim,
        dt_ns=int(round(control_dt * 1e9)),
        step_wall=int(step_wall_ms * 1e6),
        omit=omit,
        unknown_topic=unknown_topic,
        diag_every=diag_every,
        latency_ms=latency_ms,
        late_latency_ms=late_latency_ms,
        env_name=env_name,
        cam=cam,
        with_camera=with_camera,
        applied=applied_actions or {},
        chunks_after_first_step=chunks_after_first_step,
        policies=list(policies or []),
    )
    run = _SyntheticRollout(w, enc, rng, lay, base_log_ns)
    for ei, spec in enumerate(episodes):
        run.episode(ei, spec)
    if close and writer is None:
        w.close()
    return run.truth(bag_dir)
