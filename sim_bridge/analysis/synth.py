"""Synthetic rollout bags with known ground truth (for tests and the benchmark).

:func:`write_rollout_bag` plays bridge, policy node and recorder: it writes, with
:class:`sim_bridge.bag.BagWriter` and CDR bytes from ``rosbags``' ROS2_JAZZY typestore,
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
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from laser_ros.topics import CAMERA, OPTIONAL_TOPICS, TOPIC_TYPES
from sim_bridge.bag import BagWriter, _typestore

UNKNOWN_TOPIC = ("/extra/chatter", "std_msgs/msg/String")


def typestore():
    """rosbags' ROS2_JAZZY typestore, built once (the recorder's own, :func:`sim_bridge.bag._typestore`)."""
    return _typestore()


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
        return self.ser(self.JointState(header=self.header(stamp, frame), name=[],
                                        position=np.asarray(obs, dtype=np.float64),
                                        velocity=e, effort=e))

    def action_chunk(self, stamp: int, frame: str, actions: np.ndarray, dt_ns: int) -> bytes:
        e = self._empty
        pts = [
            self.JointTrajectoryPoint(
                positions=np.asarray(a, dtype=np.float64), velocities=e, accelerations=e,
                effort=e, time_from_start=self.Duration(sec=int(j * dt_ns // 10**9),
                                                        nanosec=int(j * dt_ns % 10**9)))
            for j, a in enumerate(actions)
        ]
        names = [f"a{i}" for i in range(actions.shape[1])]
        return self.ser(self.JointTrajectory(header=self.header(stamp, frame), joint_names=names,
                                             points=pts))

    def diag(self, stamp: int, statuses: Iterable[tuple[int, str, str, dict[str, Any]]]) -> bytes:
        st = [
            self.DiagnosticStatus(level=int(level), name=name, message=message, hardware_id="",
                                  values=[self.KeyValue(key=k, value=str(v)) for k, v in vals.items()])
            for level, name, message, vals in statuses
        ]
        return self.ser(self.DiagnosticArray(header=self.header(stamp, ""), status=st))

    def point(self, stamp: int, xyz) -> bytes:
        return self.ser(self.PointStamped(header=self.header(stamp, "world"),
                                          point=self.Point(x=float(xyz[0]), y=float(xyz[1]),
                                                           z=float(xyz[2]))))

    def clock(self, stamp: int) -> bytes:
        return self.ser(self.Clock(clock=self.time(stamp)))

    def string(self, s: str) -> bytes:
        return self.ser(self.String(data=s))

    def image(self, stamp: int, fmt: str, data: bytes) -> bytes:
        return self.ser(self.CompressedImage(header=self.header(stamp, "camera"), format=fmt,
                                             data=np.frombuffer(data, dtype=np.uint8)))


def synthetic_frame(width: int, height: int, episode: int, step: int, fmt: str = "jpeg") -> bytes:
    """An encoded ``width`` x ``height`` test image: a gradient whose colour moves with the
    step, a block whose position encodes the episode (never one flat colour)."""
    from sim_bridge.camera import encode

    y, x = np.mgrid[0:height, 0:width]
    img = np.stack([(x * 255 // max(1, width - 1) + 9 * step) % 256,
                    (y * 255 // max(1, height - 1)) % 256,
                    np.full_like(x, (60 * episode) % 256)], axis=-1).astype(np.uint8)
    bx = (episode * 7) % max(1, width - width // 4)
    img[: height // 4, bx: bx + width // 4] = 255
    return encode(img, fmt)


def _fmt_float(x: float) -> str:
    return "nan" if isinstance(x, float) and math.isnan(x) else repr(float(x))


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
    dt_ns = int(round(control_dt * 1e9))
    step_wall = int(step_wall_ms * 1e6)

    log = base_log_ns
    gstep = 0  # global step: sim time = gstep * dt
    applied = applied_actions or {}
    truth_eps: list[dict[str, Any]] = []
    latencies_ms: list[float] = []
    all_actions: list[np.ndarray] = []
    usage_hist: dict[int, int] = {}
    chunks = 0
    timeouts_total = 0
    policy_steps = 0
    rejected_total = 0
    diag_count = 0
    policy_rejects = 0
    first_ep_actions: list[np.ndarray] = []  # applied actions of episode 0 (policy steps)
    first_ep_effector: list[tuple[float, float, float]] = []
    effector = np.zeros(3)
    frames: list[dict[str, Any]] = []

    def put(topic: str, data_fn, t_log: int):
        if topic not in omit:
            w.write(topic, data_fn(), t_log)

    def put_frame(ei: int, step: int, ret: float, success: bool, t_log: int,
                  last: bool = False) -> None:
        """The bridge's camera frame of the state at sim time ``gstep`` (after ``step`` steps;
        ``last``: the episode's final step, which always gets one)."""
        if not with_camera or (step % int(cam["every"]) and not last):
            return
        st = gstep * dt_ns
        data = synthetic_frame(int(cam["width"]), int(cam["height"]), ei, step, cam["format"])
        put(CAMERA, lambda: enc.image(st, cam["format"], data), t_log)
        frames.append({"stamp_ns": st, "episode": ei, "step": step, "return": ret,
                       "success": success})

    for ei, spec in enumerate(episodes):
        length = int(spec["length"])
        succ_at = spec.get("success_at")
        n_steps = int(succ_at) if succ_at else length
        task = str(spec.get("task", "task1"))
        ep_seed = int(spec.get("seed", 1000 + ei))
        rejected = int(spec.get("rejected_actions", 0))
        timeout_steps = int(spec.get("timeout_steps", 0))
        start_stamp = gstep * dt_ns
        rewards: list[float] = []
        first_success = None
        step_in_ep = 0
        ep_timeouts = 0
        effector = rng.normal(0, 0.1, 3)
        first_chunk = True
        # the bridge's reset advances sim time (stamps stay unique, none is 0), then renders
        gstep += 1
        start_stamp = gstep * dt_ns
        if with_camera:
            put_frame(ei, 0, 0.0, False, log)
            log += 1000
        while step_in_ep < n_steps:
            # observation -> chunk
            obs_stamp = gstep * dt_ns
            frame = f"{ei}:{step_in_ep}"
            obs = rng.normal(size=obs_dim)
            obs_log = log
            put("/laser/observation", lambda: enc.observation(obs_stamp, frame, obs), obs_log)
            actions = np.clip(rng.uniform(-1.25, 1.25, size=(h, action_dim)), -1.0, 1.0)
            late = first_chunk and timeout_steps > 0
            lat = late_latency_ms if late else float(rng.uniform(*latency_ms))
            lat_ns = int(lat * 1e6)
            chunk_log = obs_log + lat_ns
            log = obs_log + 1000
            if late:  # the bridge holds while the chunk is late
                for _ in range(min(timeout_steps, n_steps - step_in_ep)):
                    gstep += 1
                    step_in_ep += 1
                    r = float(np.round(rng.uniform(-1, 0), 6))
                    rewards.append(r)
                    succ = 1 if step_in_ep == n_steps and succ_at else 0
                    if succ and first_success is None:
                        first_success = step_in_ep
                    ep_timeouts += 1
                    log += step_wall
                    st = gstep * dt_ns
                    vals = {"episode": ei, "step": step_in_ep, "reward": _fmt_float(r),
                            "success": succ, "terminated": succ,
                            "truncated": int(step_in_ep == n_steps and not succ_at),
                            "obs_stamp_ns": obs_stamp, "chunk_index": 0,
                            "action_source": "timeout_hold",
                            "action": applied.get(gstep, ",".join(["0.0"] * action_dim))}
                    put("/sim/step", lambda: enc.diag(st, [(0, "sim_bridge/step", "", vals)]), log)
                    put("/sim/effector", lambda: enc.point(st, effector), log + 10_000)
                    put("/clock", lambda: enc.clock(st), log + 20_000)
                    put_frame(ei, step_in_ep, sum(rewards), first_success is not None,
                              log + 25_000, last=step_in_ep == n_steps)
                    if ei == 0:
                        first_ep_effector.append(tuple(float(x) for x in effector))
                    log += 30_000
                    if log >= chunk_log:
                        break
            first_chunk = False
            log = max(log, chunk_log)
            put_chunk = (lambda t: put("/laser/action_chunk",
                                       lambda: enc.action_chunk(obs_stamp, frame, actions, dt_ns), t))
            if not chunks_after_first_step:
                put_chunk(log)
            if "/laser/observation" not in omit and "/laser/action_chunk" not in omit:
                latencies_ms.append((log - obs_log) / 1e6)
            chunks += 1
            all_actions.append(actions)
            used = 0
            for j in range(h):
                if step_in_ep >= n_steps:
                    break
                gstep += 1
                step_in_ep += 1
                used += 1
                policy_steps += 1
                effector = effector + 0.01 * actions[j][:3] if action_dim >= 3 else effector
                r = float(np.round(rng.uniform(-1, 0), 6))
                rewards.append(r)
                succ = 1 if (succ_at and step_in_ep == n_steps) else 0
                if succ and first_success is None:
                    first_success = step_in_ep
                log += step_wall
                st = gstep * dt_ns
                vals = {"episode": ei, "step": step_in_ep, "reward": _fmt_float(r),
                        "success": succ, "terminated": succ,
                        "truncated": int(step_in_ep == n_steps and not succ_at),
                        "obs_stamp_ns": obs_stamp, "chunk_index": j, "action_source": "policy",
                        # the bridge applies (and records) the chunk's point in float32
                        "action": applied.get(gstep, ",".join(repr(float(x)) for x in actions[j].astype(np.float32)))}
                put("/sim/step", lambda: enc.diag(st, [(0, "sim_bridge/step", "", vals)]), log)
                if chunks_after_first_step and j == 0:
                    put_chunk(log + 5_000)
                put("/sim/effector", lambda: enc.point(st, effector), log + 10_000)
                put("/clock", lambda: enc.clock(st), log + 20_000)
                put_frame(ei, step_in_ep, sum(rewards), first_success is not None, log + 25_000,
                          last=step_in_ep == n_steps)
                if ei == 0:
                    first_ep_actions.append(actions[j].copy())
                    first_ep_effector.append(tuple(float(x) for x in effector))
                log += 30_000
                if gstep % diag_every == 0:
                    diag_count += 1
                    if unknown_topic:
                        put(UNKNOWN_TOPIC[0], lambda: enc.string(f"hello {gstep}"), log)
                    policy_rejects += 1 if diag_count % 3 == 0 else 0
                    pol = {"rejected_inputs": policy_rejects, "last_reject_reason": "obs_dim mismatch",
                           "latency_ms_mean": 7.5, "latency_ms_p95": 12.25,
                           "checkpoint": "runs/demo/ckpt_final.safetensors", "sha256": "ab" * 32,
                           "agent": "laser", "env": env_name, "step": 100000}
                    bri = {"rejected_actions": rejected_total, "timeouts": timeouts_total + ep_timeouts}
                    put("/diagnostics", lambda: enc.diag(gstep * dt_ns, [
                        (0, "laser_policy_node", "ok", pol), (0, "sim_bridge_node", "ok", bri)]),
                        log)
                    log += 1000
            usage_hist[used] = usage_hist.get(used, 0) + 1
        ret = 0.0
        for r in rewards:
            ret += r
        success = 1 if first_success is not None else 0
        tts = float(first_success) if first_success is not None else float("nan")
        end_stamp = gstep * dt_ns
        timeouts_total += ep_timeouts
        rejected_total += rejected
        row = {"episode": ei, "env": env_name, "task": task, "seed": ep_seed, "length": n_steps,
               "return": ret, "success": success, "time_to_success": tts,
               "start_stamp_ns": start_stamp, "end_stamp_ns": end_stamp,
               "rejected_actions": rejected, "timeouts": ep_timeouts}
        truth_eps.append(dict(row))
        summ = dict(row)
        summ.update(spec.get("summary", {}))
        log += step_wall
        vals = {k: (_fmt_float(v) if isinstance(v, float) else v) for k, v in summ.items()}
        put("/sim/episode", lambda: enc.diag(end_stamp, [(0, "sim_bridge/episode", "", vals)]), log)
        log += 1000

    if close and writer is None:
        w.close()
    acts = np.concatenate(all_actions) if all_actions else np.zeros((0, action_dim))
    n_eps = len(truth_eps)
    succ = sum(e["success"] for e in truth_eps)
    return {
        "bag": str(getattr(w, "path", bag_dir)),
        "episodes": truth_eps,
        "n_episodes": n_eps,
        "successes": succ,
        "latencies_ms": latencies_ms,
        "actions": acts,
        "action_mean": acts.mean(axis=0) if len(acts) else None,
        "action_std": acts.std(axis=0) if len(acts) else None,
        "saturation_frac": (np.abs(acts) >= 1.0).mean(axis=0) if len(acts) else None,
        "chunks": chunks,
        "usage_hist": usage_hist,
        "policy_steps": policy_steps,
        "timeout_steps": timeouts_total,
        "rejected_actions": rejected_total,
        "policy_rejected_inputs": policy_rejects,
        "diagnostics_messages": diag_count,
        "first_episode_actions": np.array(first_ep_actions),
        "first_episode_effector": np.array(first_ep_effector),
        "h": h,
        "action_dim": action_dim,
        "message_count": getattr(w, "message_count", None),
        "frames": frames,
        "camera_fps": 1e9 / (int(cam["every"]) * dt_ns) if with_camera else None,
    }
