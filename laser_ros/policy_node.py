"""laser_policy_node: a trained LASER policy as a ROS 2 node (docs/topics.md).

    laser_policy_node --ros-args -p checkpoint:=runs/laser/checkpoints/latest -p seed:=0

Subscribes ``/laser/observation`` (sensor_msgs/JointState: ``position`` = observation vector)
and answers each observation with one ``/laser/action_chunk`` (trajectory_msgs/JointTrajectory:
``h`` points of ``A`` actions, in [-1, 1], finite) whose ``header`` (stamp and frame_id) is the
observation's: the stamp says which observation a chunk answers. The chunk is the deployable
policy's (latent flow policy, then flow decoder, then clip; ``laser_train.acting``). Its
sampling noise comes from ``torch.Generator().manual_seed(seed)``, drawn once per answered
observation in arrival order, exactly as ``laser_train.evaluate.evaluate(..., seed=seed)`` draws
it: a lockstep rollout over DDS reproduces an in-process evaluation bit for bit.

Every input is validated (size against the checkpoint's ``obs_dim``, finite values; samples that
do not even decode are dropped by the transport and counted); a rejected observation gets no
answer, one throttled log line and a count. An action chunk that is not finite or not in
[-1, 1] is never published. ``/diagnostics`` (status ``laser_policy_node``) carries, every
``diagnostics_period_s`` and whenever a new subscriber appears: the model identity (checkpoint,
weights sha256, agent, env, training step, sizes), rejection counters and the last reason,
``dropped_observations`` (published to the node but overwritten in its keep-last queue before it
took them: counted from the publisher's sequence numbers on rclpy, ``n/a`` on DDS), latency
percentiles, and how many subscribers the action chunks reach (the bridge waits on it).

A missing, corrupt or mismatched checkpoint stops start-up with a one-line ``error: ...``
(exit status 1), before anything is published.

Faster path (``fast_path``, default on): the deterministic part of acting (latent ODE, ball
projection, decoder ODE, clip) is traced once with ``torch.jit.trace`` at batch 1
(``laser_train.acting.build_traced_policy``: the node itself imports no torch); the noise is
still drawn eagerly from the same generator in the same order. The traced function is checked
bit for bit against the eager policy at start-up; if it differs it is not used.

Fleet mode (``robots:=N`` or ``robot_namespaces:=[...]``; ``laser_ros.fleet``): one node serves N
robots, robot ``i`` on ``<ns_i>/laser/observation`` -> ``<ns_i>/laser/action_chunk`` (``ns_i``
= ``/robot_<i>`` by default), the observations of one tick answered in one forward pass, each
robot's noise from its own generator (``seeds``, default ``seed + i``): robot ``i`` gets the chunks
a single-robot node with seed ``seed_i`` would send (bit for bit with ``batching:=exact``).

Lifecycle (``managed:=true``, rclpy backend; ``laser_ros.lifecycle``, for one robot or a fleet):
the node starts unconfigured; ``configure`` loads and verifies the policy, ``activate`` answers,
``deactivate`` stops answering, ``cleanup`` frees the model, ``shutdown`` exits with status 0.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from laser_ros import topics
from laser_ros.comm import create_node, msg_type
from laser_ros.lifecycle import ManagedPolicy, serve
from laser_ros.parameters import declare_parameters, handle_command_line
from laser_ros.policy_messages import (
    STATUS_NAME,
    ChunkWriter,
    OnNewSubscriber,
    answer_values,
    identity_values,
    one_line,
    stamp_ns,
)
from laser_ros.topics import TOPICS

DEFAULT_CHECKPOINT = str(Path(__file__).resolve().parent / 'policies' / 'cube-single-play-task2')

# name -> (default, type, description[, {read_only, min, max, choices}]): declared by the node
# with these descriptors (`ros2 param describe`), listed by --help and in docs/ros.md's table
# (generated: parameter_table_markdown), used by laser-rollout and the launch file. What is not
# read_only changes while the node runs (live_parameters).
RO: dict[str, Any] = {'read_only': True}
PARAMETERS: dict[str, tuple[Any, ...]] = {
    'checkpoint': (
        DEFAULT_CHECKPOINT,
        str,
        'policy directory (policy.json + policy.safetensors), '
        'its policy.json, a training run directory or its checkpoints/latest; a set '
        'at run time loads and verifies the new folder, then swaps (same sizes only)',
    ),
    'device': ('cpu', str, 'torch device', RO),
    'deterministic': (False, bool, 'w = 0 instead of w ~ q_B (no sampling noise)'),
    'seed': (
        0,
        int,
        'seed of the sampling-noise generator (one draw per answered observation); '
        'a set at run time reseeds it',
        {'min': 0},
    ),
    'threads': (
        1,
        int,
        'torch intra-op threads (batch 1: more threads do not help)',
        {**RO, 'min': 1, 'max': 1024},
    ),
    'fast_path': (True, bool, 'use the traced act function (only if bit-identical to eager)', RO),
    'runtime': (
        'torch',
        str,
        "'torch' (eager or traced, see fast_path) or 'onnx' (onnxruntime, onnx_file)",
        {**RO, 'choices': ('torch', 'onnx')},
    ),
    'onnx_file': (
        '',
        str,
        "runtime onnx: the laser-train export file ('' -> <policy dir>/policy.onnx)",
        RO,
    ),
    'refuse_outside_training_range': (
        False,
        bool,
        "refuse (no answer, counted) an observation far outside the training data's range "
        "that policy.json records; false: answer it, counted in /diagnostics "
        "(observations_outside_training_range)",
        RO,
    ),
    'observation_topic': ('/laser/observation', str, 'input: sensor_msgs/JointState', RO),
    'action_topic': ('/laser/action_chunk', str, 'output: trajectory_msgs/JointTrajectory', RO),
    'diagnostics_topic': ('/diagnostics', str, 'output: diagnostic_msgs/DiagnosticArray', RO),
    'diagnostics_period_s': (
        1.0,
        float,
        'period of the /diagnostics status',
        {**RO, 'min': 0.05, 'max': 3600.0},
    ),
    'managed': (
        False,
        bool,
        'a lifecycle node (one robot or a fleet): starts unconfigured; configure loads the '
        'policy, activate serves (lifecycle_msgs ChangeState; rclpy backend)',
        RO,
    ),
    # fleet mode (laser_ros.fleet): 0 robots and no namespaces = the single robot above
    'robots': (
        0,
        int,
        'fleet mode: serve N robots, robot i on /robot_<i>/<observation_topic> -> '
        '/robot_<i>/<action_topic> (0: one robot on observation_topic, '
        'action_topic)',
        {**RO, 'min': 0, 'max': 4096},
    ),
    'robot_namespaces': (
        [],
        'string[]',
        'fleet mode with these robot namespaces instead of '
        '/robot_<i> (robots, if set, must equal their number)',
        RO,
    ),
    'seeds': ([], 'int[]', "fleet mode: robot i's noise seed (empty: seed + i)", RO),
    'batching': (
        'exact',
        str,
        "fleet mode: 'exact' (one forward pass per tick, every chunk "
        "bit-identical to a single-robot node's), 'fast' (batched matmuls: equal to float "
        "tolerance) or 'none' (one forward pass per observation)",
        {**RO, 'choices': ('exact', 'fast', 'none')},
    ),
    'max_batch': (
        0,
        int,
        'fleet mode: most observations in one forward pass (0: the number of robots)',
        {**RO, 'min': 0},
    ),
    'batch_window_s': (
        0.0,
        float,
        'fleet mode: after the first observation of a tick wait this '
        'long for more (0: take what has arrived, no added latency)',
        {**RO, 'min': 0.0, 'max': 1.0},
    ),
}


def check_topics(node: Any, params: dict[str, Any]) -> None:
    """The three topic parameters are valid names and the observation topic is not the action
    topic; else SystemExit with one line."""
    from laser_ros.comm.names import InvalidRosName

    resolved = {}
    for key in ('observation_topic', 'action_topic', 'diagnostics_topic'):
        try:
            node.expand_topic_name(str(params[key]))
            resolved[key] = node.resolve_topic_name(str(params[key]))
        except (InvalidRosName, ValueError) as e:
            raise SystemExit(f'error: parameter {key}:={params[key]!r}: {one_line(e)}') from None
    if resolved['observation_topic'] == resolved['action_topic']:
        raise SystemExit(
            f"error: observation_topic and action_topic are both "
            f"{resolved['action_topic']!r}: the node would answer its own chunks"
        )


class PolicyNode(ManagedPolicy):
    """The single-robot node: answers observations with the loaded policy while active.

    Not managed (the default) it is configured and active from the start. Managed
    (``managed:=true``) it follows ``laser_ros.lifecycle``: it starts unconfigured, ``configure``
    loads and verifies the policy, ``activate`` answers, ``deactivate`` stops answering (the
    bridge holds), ``cleanup`` frees the model, ``shutdown`` ends the node. Live parameters
    (``deterministic``, ``seed``, ``checkpoint``: a hot swap) and ``~/reset`` act between two
    observations.
    """

    def __init__(self, node: Any, params: dict[str, Any]) -> None:
        from laser_train.acting import InputRejected

        super().__init__(node, params)
        self.InputRejected = InputRejected
        self.server: Any = None
        self.meta: dict[str, Any] = {}
        self.inference_path = ''
        self.spec: Any = None
        self.chunks: Any = None
        self.generation = 0  # +1 per policy loaded (configure, hot swap)
        self.since_stamp = ''  # stamp of the first observation this policy answered
        self.last_change = ''  # the last live parameter change or reset
        self.received = self.published = self.unanswered_inactive = 0
        self._at_report = (0, 0, 0)  # rejected, wrong size, dropped at the last status
        self.JointTrajectory = msg_type('trajectory_msgs/msg/JointTrajectory')
        self.Header = msg_type('std_msgs/msg/Header')
        self.DiagnosticArray = msg_type('diagnostic_msgs/msg/DiagnosticArray')
        self.DiagnosticStatus = msg_type('diagnostic_msgs/msg/DiagnosticStatus')
        self.KeyValue = msg_type('diagnostic_msgs/msg/KeyValue')
        self.chunk_pub = node.create_publisher(
            self.JointTrajectory, params['action_topic'], TOPICS[topics.ACTION_CHUNK].qos
        )
        self.diag_pub = node.create_publisher(
            self.DiagnosticArray, params['diagnostics_topic'], TOPICS[topics.DIAGNOSTICS].qos
        )
        self.obs_sub = node.create_subscription(
            'sensor_msgs/msg/JointState',
            params['observation_topic'],
            self.on_observation,
            TOPICS[topics.OBSERVATION].qos,
        )
        node.create_timer(float(params['diagnostics_period_s']), self.publish_diagnostics)
        node.create_timer(0.1, OnNewSubscriber(self.diag_pub, self.publish_diagnostics))
        self._live('deterministic', self.set_deterministic)
        self._live('seed', self.set_seed)
        self._live('checkpoint', self.swap_checkpoint)
        if node.create_service('std_srvs/srv/Trigger', '~/reset', self.reset) is None:
            self.log.info('~/reset: no services on this backend')

    # -- loading -----------------------------------------------------------------------------
    def install(self, server: Any, meta: dict[str, Any], path: str) -> None:
        """Serve with ``server`` from now on (between two observations)."""
        self.server, self.meta, self.inference_path, self.spec = server, meta, path, server.spec
        self.chunks = ChunkWriter(server.spec)
        self.generation += 1
        self.since_stamp = ''
        if hasattr(self.obs_sub, 'max_sample_bytes'):
            # a JointState of obs_dim positions is ~100 + 8 * obs_dim bytes; anything 64x larger
            # than that bound is hostile and is dropped before decoding (bounded memory)
            self.obs_sub.max_sample_bytes = 64 * (4096 + 24 * server.spec.obs_dim)

    def load(self) -> str | None:
        """Load and verify ``checkpoint`` and serve it; None, or the one-line reason it failed."""
        try:
            self.install(*load_server(self.p))
        except Exception as e:  # noqa: BLE001  (CheckpointError, OSError, an unknown device...)
            return load_error_text(self.p['checkpoint'], e)
        return None

    def describe(self) -> str:
        spec, meta = self.spec, self.meta
        return (
            f'policy {meta.get("agent", spec.agent)} for {meta.get("env", spec.env) or "?"} '
            f'(obs {spec.obs_dim}, action {spec.action_dim}, h {spec.horizon}; '
            f'sha256 {str(meta["weights_sha256"])[:12]}; {self.inference_path}; seed '
            f'{self.p["seed"]}, {"deterministic" if self.p["deterministic"] else "stochastic"}'
            f') from {meta["directory"]}'
        )

    # -- what the lifecycle (laser_ros.lifecycle) runs ---------------------------------------
    def loaded(self) -> bool:
        return self.server is not None

    def unload(self) -> None:
        self.server = self.chunks = self.spec = None
        self.meta, self.inference_path = {}, ''

    def answering(self) -> str:
        return f'answering {self.obs_sub.topic_name} on {self.chunk_pub.topic_name}'

    def spin(self) -> None:
        self.node.spin()

    def summary(self) -> str:
        lat = self.server.latency_stats_ms() if self.server is not None else {}
        return f'answered {self.published} of {self.received} observations' + (
            f"; latency p50 {lat['p50_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms" if lat else ''
        )

    # -- live parameters and ~/reset ---------------------------------------------------------
    def _live(self, name: str, apply: Any) -> None:
        def on_change(value: Any) -> str | None:
            reason = apply(value)
            if reason is None:
                self.p[name] = value
                self.last_change = one_line(f'{name} := {value!r}', 200)
                self.publish_diagnostics()
            return reason

        self.node.on_parameter_change(name, on_change)

    def set_deterministic(self, value: bool) -> str | None:
        if self.server is not None:
            self.server.deterministic = bool(value)
        return None

    def set_seed(self, value: int) -> str | None:
        if self.server is not None:
            self.server.generator.manual_seed(int(value))
        return None

    def swap_checkpoint(self, value: str) -> str | None:
        """Load and verify ``value`` beside the running policy (which keeps answering meanwhile),
        then switch between two observations if its sizes match; else the reason it is refused."""
        if self.server is None:
            return None  # unconfigured: configure loads it
        loaded = load_beside(self.node, {**self.p, 'checkpoint': value})
        if isinstance(loaded, str):
            return f'{loaded}; the running policy keeps serving'
        server, meta, path = loaded
        mismatch = size_mismatch(self.spec, server.spec)
        if mismatch:
            return f'{value}: {mismatch}; the running policy keeps serving'
        from laser_train.acting import carry_state

        carry_state(self.server, server)
        old = str(self.meta.get('weights_sha256', ''))[:12]
        self.install(server, meta, path)
        self.log.info(
            f'hot swap: sha256 {old} -> {str(meta["weights_sha256"])[:12]} '
            f'(policy {self.generation}); {self.describe()}'
        )
        return None

    def reset(self, request: Any, response: Any) -> Any:
        """``~/reset`` (std_srvs/Trigger): reseed the noise generator, clear the counters."""
        seed = int(self.p['seed'])
        if self.server is not None:
            srv = self.server
            srv.generator.manual_seed(seed)
            srv.rejected.clear()
            srv.last_rejection, srv.answered, srv.projected = '', 0, 0.0
            srv.latencies_s.clear()
        gaps = getattr(self.obs_sub, 'gaps', None)
        if gaps is not None:
            gaps.lost = 0
        self.received = self.published = self.unanswered_inactive = 0
        self._at_report = (0, 0, 0)
        self.last_change = f'reset (seed {seed})'
        self.log.info(f'~/reset: reseeded with seed {seed}, counters cleared')
        self.publish_diagnostics()
        response.success = True
        response.message = f'reseeded with seed {seed}; counters cleared'
        return response

    # -- observations -> chunks ------------------------------------------------------------
    def on_observation(self, msg: Any) -> None:
        if self.server is None or not self.active:
            self.unanswered_inactive += 1
            self.log.warning(f'{self.state()}: observation not answered', throttle_duration_sec=5.0)
            return
        self.received += 1
        try:
            chunk = self.server.answer(msg.position)
        except self.InputRejected as e:
            self.log.warning(
                f'rejected observation: {one_line(e)}; no action published',
                throttle_duration_sec=1.0,
            )
            return
        if self.server.last_checked_outside:
            self.log.warning(
                f'answered an observation far outside the training data: '
                f'{self.server.last_checked_outside} '
                '(refuse_outside_training_range:=true refuses them)',
                throttle_duration_sec=5.0,
            )
        self.chunk_pub.publish(self.chunks.message(msg.header, chunk))
        self.published += 1
        if not self.since_stamp:
            self.since_stamp = str(stamp_ns(msg.header.stamp))

    # -- diagnostics -------------------------------------------------------------------------
    def values(self) -> dict[str, str]:
        v = {
            'lifecycle_state': self.state(),
            'managed': str(int(self.node.managed)),
            'policy_generation': str(self.generation),
            # chunks answering observations stamped from here on come from this policy
            'policy_since_stamp_ns': self.since_stamp,
            'last_parameter_change': self.last_change,
            'unanswered_inactive': str(self.unanswered_inactive),
            # which bridge this status is for: /diagnostics is shared by every robot's nodes
            'observation_topic': self.obs_sub.topic_name,
            'action_topic': self.chunk_pub.topic_name,
        }
        if self.server is None:
            return {**v, **self.unconfigured_values()}
        return {
            **identity_values(self.meta, self.p, self.spec, self.inference_path),
            **answer_values(
                self.server, self.obs_sub, self.chunk_pub, self.received, self.published
            ),
            **v,
        }

    def status(self, v: dict[str, str]) -> tuple[int, str]:
        if self.server is None or not self.active:
            return 0, f'{self.state()}: not answering observations'
        rejected, wrong = int(v['rejected_inputs']), int(v['rejected_wrong_size'])
        dropped = v['dropped_observations']
        if wrong > self._at_report[1]:
            return 2, (
                f'observations of the wrong size: the checkpoint expects '
                f'{self.spec.obs_dim} values ({v["last_reject_reason"]})'
            )
        if rejected > self._at_report[0]:
            return 1, f'rejected inputs: {v["last_reject_reason"]}'
        if dropped.isdigit() and int(dropped) > self._at_report[2]:
            return 1, (
                f'{dropped} observations dropped unread so far (sent faster than '
                f'answered: the keep-last queue overwrote them)'
            )
        return 0, f'ok: {v["agent"]} policy for {v["env"]} ({self.inference_path})'

    def publish_diagnostics(self) -> None:
        v = self.values()
        level, message = self.status(v)
        if self.server is not None:
            dropped = v['dropped_observations']
            self._at_report = (
                int(v['rejected_inputs']),
                int(v['rejected_wrong_size']),
                int(dropped) if dropped.isdigit() else self._at_report[2],
            )
        st = self.DiagnosticStatus(
            level=bytes([level]),
            name=STATUS_NAME,
            message=message,
            hardware_id=self.node.fully_qualified_name,
            values=[self.KeyValue(key=k, value=x) for k, x in v.items()],
        )
        self.diag_pub.publish(
            self.DiagnosticArray(header=self.Header(stamp=self.node.now_msg()), status=[st])
        )


def size_mismatch(old: Any, new: Any) -> str:
    """'' when a policy of spec ``new`` can replace one of spec ``old`` for the same robot."""
    diffs = [
        f'{k} {getattr(new, k)} (running: {getattr(old, k)})'
        for k in ('obs_dim', 'action_dim', 'horizon', 'control_dt')
        if getattr(old, k) != getattr(new, k)
    ]
    return ('sizes differ: ' + ', '.join(diffs)) if diffs else ''


def load_beside(node: Any, params: dict[str, Any]) -> tuple[Any, dict[str, Any], str] | str:
    """``load_server(params)`` in a worker thread while ``node`` keeps running its subscription
    callbacks (the running policy answers meanwhile); the result, or the one-line reason."""
    import threading

    result: dict[str, Any] = {}

    def work() -> None:
        try:
            result['ok'] = load_server(params)
        except Exception as e:  # noqa: BLE001  (reported as the refusal's reason)
            result['error'] = load_error_text(params['checkpoint'], e)

    t = threading.Thread(target=work, name='checkpoint-load', daemon=True)
    t.start()
    while t.is_alive():
        if node.pump_subscriptions(0.01) == 0:
            t.join(0.005)
    return result['ok'] if 'ok' in result else result['error']


def load_server(params: dict[str, Any]) -> tuple[Any, dict[str, Any], str]:
    """(PolicyServer, metadata, inference path) for the node's parameters
    (``laser_train.acting.load_policy_server``); raises CheckpointError or DeviceError (one
    line)."""
    from laser_train.acting import load_policy_server  # torch: only to act

    return load_policy_server(
        params['checkpoint'],
        device=params['device'],
        threads=int(params['threads']),
        runtime=params['runtime'],
        onnx_file=params['onnx_file'],
        fast_path=bool(params['fast_path']),
        deterministic=bool(params['deterministic']),
        seed=int(params['seed']),
        refuse_outside_range=bool(params.get('refuse_outside_training_range', False)),
    )


def load_error_text(checkpoint: Any, e: BaseException) -> str:
    """The one line a failed load of ``checkpoint`` is reported with."""
    from laser_train.acting import load_error_text as text

    return text(checkpoint, e)


def main(argv: list[str] | None = None) -> int:
    from laser_ros.comm import parameter_override

    argv = sys.argv if argv is None else argv
    handle_command_line(argv, 'laser_policy_node', PARAMETERS)
    managed = parameter_override('laser_policy_node', argv, 'managed', False) is True
    node = create_node('laser_policy_node', argv=argv, managed=managed)
    try:
        params = declare_parameters(node, PARAMETERS)
        node.check_parameters()  # a typo in -p fails now, not after loading the model
        check_topics(node, params)
        from laser_ros import fleet

        if not fleet.is_fleet(params):
            serve(PolicyNode(node, params))
            return 0
        try:
            config = fleet.fleet_config(params)
        except ValueError as e:
            raise SystemExit(f'error: {one_line(e)}') from None
        serve(fleet.FleetPolicyNode(node, params, config, load_server))
    finally:
        node.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
