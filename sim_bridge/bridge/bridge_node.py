"""sim_bridge_node: an OGBench single-task environment in MuJoCo, behind the topics of
docs/topics.md.

    sim_bridge_node --ros-args -p env:=cube-single-play-singletask-task2-v0 -p episodes:=10

Episode ``i`` resets with ``seed + i``. The bridge publishes ``/laser/observation`` at every
reset and whenever the current action chunk is used up, and applies the chunk whose
``header.stamp`` equals that observation's:

* ``lockstep`` (``control_period_s`` = 0, the default): the whole chunk (``h`` steps) as soon as
  it arrives, then the next observation -- exactly ``laser_train.evaluate``'s loop, so with the
  policy node's ``seed`` equal to ours a rollout reproduces ``evaluate(env, policy, K, seed)``;
* ``realtime`` (``control_period_s`` > 0): one action per timer tick (a tick with no action yet
  leaves the simulation where it is, counted as ``waiting_ticks``).

Per step: ``/sim/step`` (reward, success, termination, which observation and chunk index, and
the action applied: its record in the bag does not depend on the chunk's),
``/sim/effector``, ``/clock``; per finished episode: ``/sim/episode`` (transient-local).

Camera (``camera:=true``, off by default): ``sensor_msgs/CompressedImage`` frames
(``camera_width`` x ``camera_height``, ``camera_format`` jpeg or png) on
``/sim/camera/image/compressed``, one at every reset, one every
``round(1 / (camera_fps * dt))`` steps (sim time) and one of each episode's last state;
``header.stamp`` = the sim time of the state rendered (that of its ``/sim/step``, or of the
reset's observation), ``frame_id`` ``camera``.
Rendering only reads the simulation: the rollout is the same with the camera on, only slower
(``benchmarks/bench_camera.py``). When off-screen rendering does not work (``MUJOCO_GL``), the
bridge says so in one line at start-up and exits with status 2.

Safety. A chunk is applied only if every point has ``A`` finite values in [-1, 1] and there are
1..``max_chunk_points`` points (exactly the policy's ``h`` once its identity is known); a bad
chunk is rejected (one throttled log line; counted, one per rejected chunk message, in the
episode's ``rejected_actions`` and by kind on ``/diagnostics``) and never applied. A chunk for
another stamp (late, duplicate, unknown) is dropped and counted as stale. When no valid chunk
arrives within ``action_timeout_s`` of an observation, the bridge applies ONE hold action (all
zeros: OGBench manipulation actions are relative, so zero keeps the arm and gripper where they are),
counts a timeout (``action_source`` ``timeout_hold``) and publishes a fresh observation.
``max_consecutive_timeouts`` > 0 makes the bridge give up (exit status 3) after that many in a
row.

Start-up: the first observation goes out only once ``wait_for_subscribers`` readers have
matched ``/laser/observation`` (and, with ``wait_for_recorder``, every other topic has a reader;
``extra_readers`` more on each, for a live viewer such as ``laser_live_view``),
and -- with ``policy_check`` -- once the policy node's ``/diagnostics`` identity arrived, its
sizes match the environment (else: one-line error, exit status 2) and its action chunks reach
as many readers. ``wait_timeout_s`` bounds the wait (exit status 2). A policy trained on another
task of the same sizes (task2's on task1) runs, with one WARN line; ``policy_env`` in the SUMMARY
and on /diagnostics names the task it was trained on.

After ``episodes`` episodes (0: run until stopped) the bridge publishes the last summary, waits
for the readers' acknowledgements, prints ``SUMMARY {json}`` on stdout and exits 0. Each finished
episode is also printed as ``EPISODE {json}``. An episode that cannot reset ends the run: exit
status 4, with its ``SUMMARY`` (``aborted``).

Parameters (``sim_bridge_node --help`` lists them with types, defaults and ranges). Each is
declared with its descriptor and checked at start-up: a non-finite or out-of-range number, an
empty topic, the same topic for observations and chunks is one ``error:`` line, exit status 1,
before any topic exists. All are read-only but ``action_timeout_s``, which a SetParameters
changes at once (range-checked; /rosout and /diagnostics say so). ``-p`` outside ``--ros-args``
is ignored by ROS: the bridge warns.

Mixed sources. A second answer to an observation already answered (``duplicate_chunks``), more
than one publisher of the chunk topic in the graph (``action_chunk_publishers``), or another
bridge's status on /diagnostics for the same observation topic (``other_bridges``: each bridge
reports a ``bridge_id``) is an ERROR line ``mixed sources: ...`` and a level-2 /diagnostics
status with ``source_problem``. A chunk for an observation that timed out is ``late_chunks``;
``stale_chunks`` counts every chunk dropped for its stamp.

``~/reset_episode`` (``std_srvs/srv/Trigger``, rclpy backend): ends the running episode now (its
summary has ``reset`` 1, not a success) and starts the next (or finishes after ``episodes``).
"""

from __future__ import annotations

import json
import os
import sys
import time
import uuid
import warnings
from collections import deque
from typing import Any

import numpy as np

from laser_ros import topics
from laser_ros.comm import ParameterError, create_node
from laser_ros.topics import TOPICS
from laser_ros.policy_node import one_line, stamp_ns
from sim_bridge.node_params import (
    INT64_MAX,
    MAX_SECONDS,
    Param,
    command_line_manners,
    declare_checked,
)
from sim_bridge.bridge import policy_watch, reports
from sim_bridge.bridge.outputs import BridgeOutputs
from sim_bridge.bridge.chunks import ChunkRejected, validate_chunk
from sim_bridge.bridge.policy_watch import PolicyWatch, wiring_missing
from sim_bridge.bridge.sources import SourceWatch

# gymnasium's passive env checker warns about OGBench's float64 bounds at the first reset
warnings.filterwarnings('ignore', message='.*precision lowered by casting.*')

DEFAULT_ENV = 'cube-single-play-singletask-task2-v0'
STATUS_NAME = 'sim_bridge_node'
EXIT_STARTUP = 2
EXIT_TIMEOUTS = 3
EXIT_SIMULATION = 4
EXIT_MIXED_SOURCES = 5  # a second policy node answered, or another bridge shares our topics
# answered / timed-out observation stamps remembered to tell a duplicate answer from a late one
STAMP_MEMORY = 256

PARAMETERS: dict[str, Param] = {
    'env': Param(DEFAULT_ENV, str, 'OGBench single-task environment'),
    'seed': Param(0, int, 'episode i resets with seed + i', 0, INT64_MAX),
    'episodes': Param(0, int, 'exit after this many episodes (0: run until stopped)', 0, INT64_MAX),
    'control_period_s': Param(
        0.0,
        float,
        '0: lockstep (apply a chunk as soon as it arrives); > 0: realtime, one action per period',
        0.0,
        60.0,
    ),
    'action_timeout_s': Param(
        10.0,
        float,
        'no valid chunk this long after an observation: one hold action, a fresh observation',
        0.001,
        MAX_SECONDS,
        live=True,
    ),
    'max_consecutive_timeouts': Param(
        0, int, 'give up (exit 3) after this many timeouts in a row (0: never)', 0, INT64_MAX
    ),
    'max_chunk_points': Param(
        256, int, 'largest accepted chunk (until the policy identity gives h)', 1, 65_536
    ),
    'wait_for_subscribers': Param(
        1, int, 'readers of the observation topic needed before the first observation', 0, 1000
    ),
    'wait_for_recorder': Param(False, bool, 'also wait for a reader on every other topic'),
    'extra_readers': Param(
        0,
        int,
        'readers besides the policy node and the recorder '
        '(laser-rollout --foxglove: the laser_live_view node) that '
        'every topic and the action chunks need too',
        0,
        1000,
    ),
    'policy_check': Param(
        True, bool, "wait for the policy node's identity on /diagnostics and check its sizes"
    ),
    'wait_timeout_s': Param(
        60.0, float, 'give up start-up after this long (0: wait forever)', 0.0, MAX_SECONDS
    ),
    'observation_topic': Param('/laser/observation', str, 'output: sensor_msgs/JointState'),
    'action_topic': Param('/laser/action_chunk', str, 'input: trajectory_msgs/JointTrajectory'),
    'step_topic': Param('/sim/step', str, 'output: diagnostic_msgs/DiagnosticArray per step'),
    'effector_topic': Param('/sim/effector', str, 'output: geometry_msgs/PointStamped per step'),
    'episode_topic': Param(
        '/sim/episode', str, 'output: diagnostic_msgs/DiagnosticArray per episode (transient-local)'
    ),
    'clock_topic': Param('/clock', str, 'output: rosgraph_msgs/Clock (sim time)'),
    'diagnostics_topic': Param(
        '/diagnostics', str, 'output (own status) and input (policy identity)'
    ),
    'diagnostics_period_s': Param(1.0, float, 'period of the /diagnostics status', 0.05, 3600.0),
    'camera': Param(
        False, bool, 'also publish rendered camera frames (sensor_msgs/CompressedImage)'
    ),
    'camera_width': Param(160, int, 'camera frame width in pixels', 1, 8192),
    'camera_height': Param(120, int, 'camera frame height in pixels', 1, 8192),
    'camera_fps': Param(
        10.0,
        float,
        'frames per second of SIM time: one every round(1/(fps*dt)) '
        'steps, plus reset and last state',
        0.001,
        1000.0,
    ),
    'camera_format': Param('jpeg', str, 'frame encoding: jpeg or png'),
    'camera_quality': Param(85, int, 'JPEG quality (1..100)', 1, 100),
    'camera_topic': Param(
        topics.CAMERA, str, 'output: sensor_msgs/CompressedImage (with camera:=true)'
    ),
}
TOPIC_PARAMETERS = tuple(k for k in PARAMETERS if k.endswith('_topic'))


def camera_config(params: dict[str, Any]) -> Any:
    """The CameraConfig of ``camera:=true`` (ValueError: one line), or None."""
    if not params['camera']:
        return None
    from sim_bridge.bridge.camera import CameraConfig

    return CameraConfig(
        width=int(params['camera_width']),
        height=int(params['camera_height']),
        fps=float(params['camera_fps']),
        format=str(params['camera_format']).strip().lower(),
        quality=int(params['camera_quality']),
    )


def offer_reset_service(node: Any, log: Any, callback: Any) -> Any:
    """``~/reset_episode`` (std_srvs/srv/Trigger), where the backend has services."""
    try:
        srv = node.create_service('std_srvs/srv/Trigger', '~/reset_episode', callback)
    except ImportError as e:  # the message package is not installed: say what is missing
        log.warning(f'~/reset_episode not offered: {one_line(e)}')
        return None
    if srv is None:
        log.info('~/reset_episode not offered: this backend has no services')
    return srv


class BridgeNode:
    """The node's control loop over its parts: ``BridgeOutputs`` (what it publishes),
    ``PolicyWatch`` (the policy's identity, start-up wiring), ``SourceWatch`` (other sources on
    its topics), ``validate_chunk`` (the safety rule) and ``reports`` (records, summaries,
    diagnostics)."""

    def __init__(self, node: Any, params: dict[str, Any], sim: Any) -> None:
        """``params``: declared and checked (declare_checked); ``sim``: make_simulation's."""
        self.node, self.p, self.log, self.sim = node, params, node.get_logger(), sim
        self.lockstep = float(params['control_period_s']) <= 0
        self.timeout_s = float(params['action_timeout_s'])  # live: on_timeout_change
        self.exit_code = 0

        self._open_topics()

        # run state
        self.state = 'starting'  # -> 'settling' -> 'running' -> 'done'
        self.t_start = time.monotonic()
        self.t_settle = 0.0
        self.policy = PolicyWatch(sim, self.chunk_sub.topic_name, self.log)
        self.cur_stamp, self.cur_sent = -1, 0.0  # the observation waiting for its chunk (-1: none)
        self.queue: list[np.ndarray] = []
        self.qi, self.chunk_stamp = 0, -1
        # counters (whole run)
        self.steps = 0
        self.policy_steps = 0
        self.timeouts = 0
        self.consecutive_timeouts = 0
        self.stale = 0  # every chunk dropped for its stamp (the sum of:)
        self.duplicates = 0  # ... for an observation already answered
        self.late = 0  # ... for one that timed out
        self.answered: deque[int] = deque(maxlen=STAMP_MEMORY)
        self.timed_out: deque[int] = deque(maxlen=STAMP_MEMORY)
        # other sources on our topics (a second policy node, a second bridge)
        self.sources = SourceWatch(
            self.log,
            self.out.obs,
            self.chunk_sub,
            f'{node.fully_qualified_name} pid {os.getpid()} {uuid.uuid4().hex[:8]}',
        )
        self.rejected = 0
        self.rejected_kinds: dict[str, int] = {}
        self.last_reject_reason = ''
        self.waiting_ticks = 0
        self.observations = 0
        # s, observation published -> its valid chunk, the last 100k (a bridge may run forever)
        self.round_trips: deque[float] = deque(maxlen=100_000)
        self.t_first_obs: float | None = None
        self.t_last_step: float | None = None

        node.create_timer(0.02, self.on_control)
        if not self.lockstep:
            node.create_timer(float(params['control_period_s']), self.on_tick)
        node.create_timer(float(params['diagnostics_period_s']), self.publish_diagnostics)
        node.on_parameter_change('action_timeout_s', self.on_timeout_change)
        self.reset_service = offer_reset_service(node, self.log, self.on_reset_episode)

    def _open_topics(self) -> None:
        """The publishers (``BridgeOutputs``) and subscriptions of docs/topics.md, each with its
        contract QoS."""
        node, params = self.node, self.p
        self.out = BridgeOutputs(node, params, camera=self.sim.camera is not None)
        self.chunk_sub = node.create_subscription(
            'trajectory_msgs/msg/JointTrajectory',
            params['action_topic'],
            self.on_chunk,
            topics.BRIDGE_CHUNK_QOS,
        )
        self.diag_sub = node.create_subscription(
            'diagnostic_msgs/msg/DiagnosticArray',
            params['diagnostics_topic'],
            self.on_diagnostics,
            TOPICS[topics.DIAGNOSTICS].qos,
        )

    # ---------------------------------------------------------------- live control
    def on_timeout_change(self, value: float) -> str | None:
        """``action_timeout_s`` set at run time (range and finiteness checked by the node):
        the observation waiting now is held against the new value too (the node logs the
        change on /rosout; /diagnostics carries it from this status on)."""
        self.timeout_s = float(value)
        self.publish_diagnostics()
        return None

    def on_reset_episode(self, request: Any, response: Any) -> Any:
        """End the running episode now (its summary says ``reset`` 1, not a success) and start
        the next one (or finish, after ``episodes``); a chunk for the abandoned observation is
        dropped as stale."""
        sim = self.sim
        if self.state != 'running' or sim.needs_reset or sim.summary is None:
            response.success = False
            response.message = f'no episode is running (bridge {self.state})'
            return response
        ep, length = sim.episode, sim.summary.length
        sim.end_now()
        self.queue, self.qi, self.cur_stamp = [], 0, -1
        response.success = True
        response.message = f'episode {ep} ended at step {length} (reset)'
        self.log.info(f'~/reset_episode: {response.message}')
        self.end_episode()
        return response

    # ---------------------------------------------------------------- logging
    def fail(self, code: int, text: str) -> None:
        self.log.error(text)
        self.exit_code = code
        self.state = 'done'
        # an aborted run still reports what it did: the episodes finished so far, and why
        print(
            'SUMMARY',
            json.dumps(
                {
                    **reports.run_summary(self),
                    'aborted': True,
                    'exit_code': code,
                    'error': one_line(text),
                }
            ),
            flush=True,
        )
        self.node.request_shutdown()

    # ---------------------------------------------------------------- start-up
    @property
    def policy_env(self) -> str:
        """The env the policy node says its policy was trained on ('' before its identity)."""
        return self.policy.env

    def on_diagnostics(self, msg: Any) -> None:
        if self.state == 'done':
            return
        by_name = policy_watch.statuses(msg)
        for v in by_name.get(STATUS_NAME, []):
            self.sources.on_bridge_status(v)
        ident = self.policy.ours(by_name)
        if ident is not None:
            problem = self.policy.update(ident)
            if problem:
                self.fail(EXIT_STARTUP, problem)

    def on_control(self) -> None:
        now = time.monotonic()
        if self.state == 'starting':
            missing = wiring_missing(self)
            ok, why = not missing, '; '.join(missing)
            if ok:
                self.state, self.t_settle = 'settling', now
                self.log.info('subscribers matched; starting in 0.3 s')
            elif self.p['wait_timeout_s'] > 0 and now - self.t_start > self.p['wait_timeout_s']:
                self.fail(EXIT_STARTUP, f'not starting after {self.p["wait_timeout_s"]:g} s: {why}')
            else:
                self.log.info(
                    f'waiting for the run to be wired up: {why}', throttle_duration_sec=5.0
                )
            return
        if self.state == 'settling':
            # the writers see the readers; give the readers the same time to see the writers
            if now - self.t_settle >= 0.3:
                self.state = 'running'
                self.log.info(
                    f'{self.sim.env_name}: {"lockstep" if self.lockstep else "realtime"} '
                    f'mode, seed {self.sim.seed}, '
                    f'{self.sim.max_episodes or "unlimited"} episodes'
                )
                self.start_episode()
            return
        if (
            self.state == 'running'
            and self.lockstep
            and self.cur_stamp >= 0
            and now - self.cur_sent > self.timeout_s
        ):
            self.on_timeout()

    # ---------------------------------------------------------------- observations
    def start_episode(self) -> None:
        try:
            self.sim.reset()
        except Exception as e:  # noqa: BLE001  (a run that cannot go on must end, not hang)
            self.fail(
                EXIT_SIMULATION,
                f'episode {self.sim.episode} (seed '
                f'{self.sim.seed + self.sim.episode}) cannot reset: '
                f'{one_line(f"{type(e).__name__}: {e}")}',
            )
            return
        self.publish_frame()
        self.publish_observation()

    def publish_frame(self) -> None:
        """The camera frame of the last reset or step, if one was rendered."""
        self.out.frame(self.sim.take_frame())

    def publish_observation(self) -> None:
        sim = self.sim
        self.cur_stamp, self.cur_sent = sim.stamp_ns, time.monotonic()
        self.queue, self.qi = [], 0
        self.observations += 1
        if self.t_first_obs is None:
            self.t_first_obs = self.cur_sent
        self.out.observation(sim.stamp_ns, sim.frame_id, sim.obs)

    # ---------------------------------------------------------------- chunks
    def on_chunk(self, msg: Any) -> None:
        stamp = stamp_ns(msg.header.stamp)
        if self.state != 'running' or stamp != self.cur_stamp:
            self.drop_stale(stamp, msg.header.frame_id)
            return
        try:
            actions = validate_chunk(
                msg, self.policy.horizon, int(self.p['max_chunk_points']), self.sim
            )
        except ChunkRejected as e:
            self.reject(e)
            return
        self.cur_stamp = -1
        self.answered.append(stamp)
        self.consecutive_timeouts = 0
        self.round_trips.append(time.monotonic() - self.cur_sent)
        self.queue, self.qi, self.chunk_stamp = actions, 0, stamp
        if self.lockstep:
            while self.qi < len(self.queue) and self.apply_next():
                pass
            if self.state == 'running' and self.cur_stamp < 0:
                self.after_chunk()

    def drop_stale(self, stamp: int, frame: str) -> None:
        """A chunk for another stamp: never applied, counted. One for an observation already
        answered is a second answer: a second source of chunks (or a second bridge whose
        observations share our stamps) -- reported as an ERROR, not as a stale chunk."""
        self.stale += 1
        if stamp in self.answered:
            self.duplicates += 1
            self.sources.second_answer(self.duplicates, stamp, frame)
            return
        if stamp in self.timed_out:
            self.late += 1
        waiting = (
            f'waiting for {self.cur_stamp} ns'
            if self.cur_stamp >= 0
            else 'no observation waiting for a chunk'
        )
        self.log.warning(
            f'dropped a stale action chunk (stamp {stamp} ns, frame {frame!r}; {waiting})',
            throttle_duration_sec=1.0,
        )

    def reject(self, e: 'ChunkRejected') -> None:
        """Count and log a bad chunk (Simulation.reject: the episode's rejected_actions)."""
        text = one_line(e)
        self.rejected += 1
        self.rejected_kinds[e.kind] = self.rejected_kinds.get(e.kind, 0) + 1
        self.last_reject_reason = text
        self.sim.reject()
        self.log.warning(
            f'rejected an action chunk, not applied: {text}', throttle_duration_sec=1.0
        )

    def apply_next(self) -> bool:
        """Apply the next action of the queue; False when the episode ended."""
        a = self.queue[self.qi]
        self.qi += 1
        rec = self.step_sim(a, obs_stamp_ns=self.chunk_stamp, chunk_index=self.qi - 1)
        if rec is None:
            return False
        self.policy_steps += 1
        self.publish_step(rec)
        if rec.done:
            self.queue, self.qi = [], 0
            self.end_episode()
            return False
        return True

    def step_sim(self, a: np.ndarray, **kw: Any) -> Any:
        """Simulation.step, or None after ending the run (exit 4) when MuJoCo fails: a run
        that cannot go on must end, not wait for a chunk that will never be asked for."""
        try:
            return self.sim.step(a, **kw)
        except Exception as e:  # noqa: BLE001
            self.queue, self.qi = [], 0
            self.fail(
                EXIT_SIMULATION,
                f'episode {self.sim.episode}: the simulation step failed: '
                f'{one_line(f"{type(e).__name__}: {e}")}',
            )
            return None

    def after_chunk(self) -> None:
        """The chunk is used up (episode still running): ask for the next one."""
        self.queue, self.qi = [], 0
        self.publish_observation()

    # ---------------------------------------------------------------- realtime ticks
    def on_tick(self) -> None:
        if self.state != 'running':
            return
        if self.qi < len(self.queue):
            if self.apply_next() and self.qi >= len(self.queue):
                self.after_chunk()
        elif self.cur_stamp >= 0:
            if time.monotonic() - self.cur_sent > self.timeout_s:
                self.on_timeout()
            else:
                self.waiting_ticks += 1

    # ---------------------------------------------------------------- timeouts
    def on_timeout(self) -> None:
        stamp = self.cur_stamp
        self.cur_stamp = -1
        self.timed_out.append(stamp)
        self.timeouts += 1
        self.consecutive_timeouts += 1
        self.log.warning(
            f'no valid action chunk {self.timeout_s:g} s after observation {stamp} ns: '
            'applying one hold action (zeros)',
            throttle_duration_sec=1.0,
        )
        rec = self.step_sim(
            np.zeros(self.sim.action_dim), obs_stamp_ns=stamp, chunk_index=0, source='timeout_hold'
        )
        if rec is None:
            return
        self.publish_step(rec)
        limit = int(self.p['max_consecutive_timeouts'])
        if limit > 0 and self.consecutive_timeouts >= limit:
            self.fail(
                EXIT_TIMEOUTS,
                f'{self.consecutive_timeouts} consecutive action timeouts '
                f'({self.timeout_s:g} s each): is the policy node running and '
                f'answering {self.out.obs.topic_name}?',
            )
            return
        if rec.done:
            self.end_episode()
        else:
            self.publish_observation()

    # ---------------------------------------------------------------- per step / episode
    def publish_step(self, rec: Any) -> None:
        """The messages of one step (``BridgeOutputs.step_messages``) and its camera frame."""
        self.steps += 1
        self.t_last_step = time.monotonic()
        self.out.step_messages(rec)
        self.publish_frame()

    def end_episode(self) -> None:
        s = self.sim.summaries[-1]
        self.out.episode_summary(s)
        total = self.sim.max_episodes or '-'
        self.log.info(
            f'episode {s.episode + 1}/{total} (seed {s.seed}): '
            f'{"success" if s.success else "failure"}, return {s.episode_return:g}, '
            f'length {s.length}, rejected {s.rejected_actions}, timeouts {s.timeouts}'
        )
        print('EPISODE', json.dumps(reports.episode_json(s)), flush=True)
        if self.sim.finished:
            self.finish()
        else:
            self.start_episode()

    def finish(self) -> None:
        self.state = 'done'
        self.cur_stamp = -1
        if self.sources.evidence and self.exit_code == 0:
            # the throttled ERROR lines showed the first count; this one is the run's last word
            self.exit_code = EXIT_MIXED_SOURCES
            self.log.error(
                'mixed sources: the run is not one rollout (exit status '
                f'{EXIT_MIXED_SOURCES}): ' + '; '.join(self.sources.evidence.values())
            )
        self.publish_diagnostics()
        self.out.wait_for_acks(time.monotonic() + 5.0)
        s = reports.run_summary(self)
        self.log.info(
            f'{s["episodes"]} episodes done: success rate {s["success_rate"]:.3f}, '
            f'{s["steps"]} steps in {s["run_s"]:.2f} s'
        )
        print('SUMMARY', json.dumps(s), flush=True)
        self.node.request_shutdown()

    # ---------------------------------------------------------------- diagnostics
    def publish_diagnostics(self) -> None:
        self.sources.check_graph()
        level, msg = reports.diagnostics_level_and_message(self)
        values = reports.diagnostics_values(self)
        self.out.status(
            STATUS_NAME, level, msg, self.node.fully_qualified_name, values, self.node.now_msg()
        )


def check_topics(params: dict[str, Any]) -> None:
    """The observation and action topics must differ (the bridge would read its own
    observations as chunks): ParameterError, one line."""
    if params['observation_topic'].strip() == params['action_topic'].strip():
        raise ParameterError(
            f"parameters 'observation_topic' and 'action_topic' are both "
            f"{params['action_topic']!r}: give each its own topic",
            'action_topic',
        )


def make_simulation(params: dict[str, Any]) -> Any:
    """The Simulation of ``params`` (MuJoCo imported here); an env that cannot be made: exit 2
    with one line naming it (RenderError: off-screen GL does not work here)."""
    from sim_bridge.bridge.camera import RenderError
    from sim_bridge.bridge.simulation import Simulation

    try:
        return Simulation(
            params['env'],
            seed=params['seed'],
            episodes=params['episodes'],
            camera=camera_config(params),
        )
    except RenderError as e:
        raise SystemExit(f'error: {one_line(e, 600)}') from None
    except Exception as e:  # noqa: BLE001  (unknown env name, MuJoCo failure: one line)
        raise SystemExit(
            f'error: cannot make env {params["env"]!r}: {one_line(f"{type(e).__name__}: {e}")}'
        ) from None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    command_line_manners('sim_bridge_node', __doc__, PARAMETERS, argv)  # --help exits 0
    node = create_node('sim_bridge_node', argv=argv)
    try:
        params = declare_checked(node, PARAMETERS)
        node.check_parameters()
        check_topics(params)
        try:
            camera_config(params)
        except ValueError as e:  # a bad camera_* value (with camera:=true)
            print(f'error: {one_line(e)}', file=sys.stderr, flush=True)
            return EXIT_STARTUP
        try:
            sim = make_simulation(params)
        except SystemExit as e:
            print(e.code, file=sys.stderr, flush=True)
            return EXIT_STARTUP
        try:
            bridge = BridgeNode(node, params, sim)
        except (SystemExit, KeyboardInterrupt):
            raise
        except Exception as e:  # noqa: BLE001  (a topic name rmw refuses: one line)
            why = e if isinstance(e, ValueError) else f'{type(e).__name__}: {e}'  # a bad name
            raise SystemExit(f"error: cannot set up the bridge's topics: {one_line(why)}") from None
        node.get_logger().info(
            f'{sim.env_name}: observations of {sim.obs_dim}, actions of '
            f'{sim.action_dim}, dt {sim.dt:g} s; publishing '
            f'{bridge.out.obs.topic_name}, waiting for the policy node'
        )
        print('READY', flush=True)
        node.spin()
        if bridge.state != 'done' and bridge.exit_code == 0:  # stopped by a signal
            node.get_logger().info(f'stopped after {len(sim.summaries)} episodes')
            print('SUMMARY', json.dumps(reports.run_summary(bridge)), flush=True)
        return bridge.exit_code
    finally:
        node.shutdown()


if __name__ == '__main__':
    sys.exit(main())
