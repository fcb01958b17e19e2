"""Fleet mode of ``laser_policy_node``: one node, one policy, N robots (docs/topics.md, *Fleet*).

    laser_policy_node --ros-args -p robots:=4 -p seed:=0
    laser_policy_node --ros-args -p robot_namespaces:='[/arm_left, /arm_right]' -p seeds:='[7, 9]'

Robot ``i`` (namespace ``ns_i``: ``/robot_<i>`` for ``robots:=N``, else the ``robot_namespaces``
entry) publishes ``<ns_i>/laser/observation`` and gets each answer on ``<ns_i>/laser/action_chunk``
(the ``observation_topic`` and ``action_topic`` parameters put under the robot's namespace), with
the observation's header, exactly as from a single-robot node. ``/diagnostics`` stays global: the
status ``laser_policy_node`` (model identity, totals, batching; ``action_chunk_subscribers`` is the
fewest readers any robot's chunks have) and one status ``laser_policy_node/<ns_i>`` per robot
(its topics, seed, counters, rejections, latency).

Batching. Subscription callbacks only queue ``(robot, observation, arrival time)``. The node's
loop waits for the first observation, then runs every callback that is ready at once (a tick:
what arrived while the previous batch was computed; ``batch_window_s`` > 0 also waits that long
for more), at most ``max_batch`` observations, and answers them in one forward pass. Each valid
observation draws its noise from its robot's own generator
(``torch.Generator().manual_seed(seed_i)``, ``seed_i = seeds[i]`` or ``seed + i``) in that robot's
arrival order, exactly as a single-robot node draws it; rejected ones draw nothing and never enter
the batch. So robot ``i``'s chunks are those of a single-robot node with seed ``seed_i`` given the
same observations, whatever the other robots send:

* ``batching:=exact`` (default): the deterministic part runs batched with every ``Linear`` layer
  evaluated row by row inside one ``baddbmm`` (per row the same kernel as batch 1: CPU batched
  matmuls differ from batch-1 ones in the last bits, ~1e-6). Checked bit for bit against batch-1
  acting at start-up at several batch sizes; if it differs (e.g. IFQL's critic ensemble), one
  forward pass per observation is used instead, which is exact by construction;
* ``batching:=fast``: plain batched matmuls, checked to 1e-4 at start-up (max error reported);
* ``batching:=none``: one forward pass per observation (the single-robot node's path, batch 1).

A batch of one always takes the single-robot node's own path (traced at batch 1). With
``fast_path`` the batched function is traced once (dynamic batch size) and checked like the rest;
``runtime:=onnx`` runs a batch as one onnxruntime session run, checked the same way (bit for bit
with ``exact``: it was, for the exports tried here), else one run per observation.

Lifecycle: the single-robot node's (``laser_ros.lifecycle``). With ``managed:=true`` the fleet
starts unconfigured; ``configure`` loads and verifies the policy and builds (and checks) the
batched actor, ``activate`` answers every robot, ``deactivate`` stops answering all (the status
and each robot's say ``inactive``), ``cleanup`` frees the model, ``shutdown`` ends the node.

The acting itself (``FleetServer``, ``build_fleet_actor``) is ``laser_train.acting``'s; this module
is the node around it and imports no torch.
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any, NamedTuple

from laser_ros import topics
from laser_ros.comm.names import InvalidRosName, normalize_namespace
from laser_ros.lifecycle import ManagedPolicy
from laser_ros.policy_messages import (
    STATUS_NAME,
    ChunkWriter,
    OnNewSubscriber,
    answer_values,
    identity_values,
    one_line,
)
from laser_ros.topics import TOPICS

BATCHING = ('exact', 'fast', 'none')  # laser_train.acting.build_fleet_actor's modes


class FleetConfig(NamedTuple):
    namespaces: list[str]
    seeds: list[int]
    batching: str
    max_batch: int
    batch_window_s: float


def is_fleet(params: dict[str, Any]) -> bool:
    return int(params['robots']) != 0 or bool(params['robot_namespaces'])


def fleet_config(params: dict[str, Any]) -> FleetConfig:
    """The fleet of the node's parameters, or ValueError (one line)."""
    n, names = int(params['robots']), list(params['robot_namespaces'])
    if n < 0:
        raise ValueError(f'robots must be >= 0, got {n}')
    if names:
        if n and n != len(names):
            raise ValueError(f'robots:={n} but robot_namespaces names {len(names)} robots')
        try:
            namespaces = [normalize_namespace(x) for x in names]
        except InvalidRosName as e:
            raise ValueError(f'robot_namespaces: {e}') from None
        if '/' in namespaces:
            raise ValueError(
                "robot_namespaces: '/' is not a robot namespace (use robots:=0 for one robot)"
            )
        dup = sorted({x for x in namespaces if namespaces.count(x) > 1})
        if dup:
            raise ValueError(f'robot_namespaces: {", ".join(dup)} given twice')
    else:
        namespaces = [f'/robot_{i}' for i in range(n)]
    seeds = [int(s) for s in params['seeds']] or [
        int(params['seed']) + i for i in range(len(namespaces))
    ]
    if len(seeds) != len(namespaces):
        raise ValueError(f'seeds names {len(seeds)} seeds for {len(namespaces)} robots')
    bad = [s for s in seeds if s < 0]
    if bad:  # the rule of the single-robot `seed` (min 0), one for both
        raise ValueError(f'seeds must be >= 0, as seed is; got {bad[0]}')
    batching = str(params['batching']).strip().lower()
    if batching not in BATCHING:
        raise ValueError(
            f"batching must be one of {', '.join(BATCHING)}, got {params['batching']!r}"
        )
    max_batch = int(params['max_batch'])
    if max_batch < 0:
        raise ValueError(f'max_batch must be >= 0, got {max_batch}')
    window = float(params['batch_window_s'])
    if window < 0:
        raise ValueError(f'batch_window_s must be >= 0, got {window:g}')
    return FleetConfig(namespaces, seeds, batching, max_batch or len(namespaces), window)


def robot_topic(namespace: str, topic: str) -> str:
    """``topic`` under a robot's namespace: ('/robot_0', '/laser/observation') ->
    '/robot_0/laser/observation'."""
    return namespace.rstrip('/') + '/' + topic.lstrip('/')


# ---------------------------------------------------------------------------- the node


class FleetPolicyNode(ManagedPolicy):
    """The fleet node: N robots' topics, one policy, a tick's observations in one forward pass.

    Its lifecycle is the single-robot node's (``laser_ros.lifecycle``): not managed it is
    configured and active from the start; managed it starts unconfigured, ``configure`` loads and
    verifies the policy and builds the batched actor, ``activate`` answers every robot,
    ``deactivate`` stops answering all, ``cleanup`` frees the model. ``load_server`` is the
    policy node's loader (``laser_ros.policy_node.load_server``).
    """

    def __init__(
        self, node: Any, params: dict[str, Any], config: FleetConfig, load_server: Any
    ) -> None:
        from laser_ros.comm import msg_type
        from laser_train.acting import InputRejected

        super().__init__(node, params)
        self.cfg = config
        self.load_server = load_server
        self.InputRejected = InputRejected
        self.fleet: Any = None
        self.meta: dict[str, Any] = {}
        self.inference_path = ''
        self.spec: Any = None
        self.chunks: Any = None
        self.Header = msg_type('std_msgs/msg/Header')
        self.DiagnosticArray = msg_type('diagnostic_msgs/msg/DiagnosticArray')
        self.DiagnosticStatus = msg_type('diagnostic_msgs/msg/DiagnosticStatus')
        self.KeyValue = msg_type('diagnostic_msgs/msg/KeyValue')
        n = len(config.namespaces)
        self.received = [0] * n
        self.published = [0] * n
        self.unanswered_inactive = [0] * n
        self._at_report = [(0, 0)] * n  # (rejected, wrong size) per robot at the last status
        self.queue: deque[tuple[int, Any, float]] = deque()

        self.diag_pub = node.create_publisher(
            self.DiagnosticArray, params['diagnostics_topic'], TOPICS[topics.DIAGNOSTICS].qos
        )
        self.chunk_pubs, self.obs_subs = [], []
        for i, ns in enumerate(config.namespaces):
            self.chunk_pubs.append(
                node.create_publisher(
                    msg_type('trajectory_msgs/msg/JointTrajectory'),
                    robot_topic(ns, params['action_topic']),
                    TOPICS[topics.ACTION_CHUNK].qos,
                )
            )
            self.obs_subs.append(
                node.create_subscription(
                    'sensor_msgs/msg/JointState',
                    robot_topic(ns, params['observation_topic']),
                    lambda msg, i=i: self.on_observation(i, msg),
                    TOPICS[topics.OBSERVATION].qos,
                )
            )
        node.create_timer(
            max(0.05, float(params['diagnostics_period_s'])), self.publish_diagnostics
        )
        node.create_timer(
            0.1, OnNewSubscriber(self.diag_pub, self.publish_diagnostics)
        )  # identity at once
        live_fleet_parameters(node, self)

    # -- loading (configure) -----------------------------------------------------------------
    def load(self) -> str | None:
        """Load and verify ``checkpoint``, build the batched actor (checked against batch-1
        acting) and serve with it; None, or the one-line reason it failed."""
        from laser_train.acting import (
            FleetServer,
            build_fleet_actor,
            load_error_text,
        )

        p, cfg = self.p, self.cfg
        try:
            server, meta, path = self.load_server(p)
            single = server.policy
            actor = build_fleet_actor(
                single,
                cfg.batching,
                largest=cfg.max_batch,
                fast_path=bool(p['fast_path']),
                onnx=(path == 'onnx'),
            )
            fleet = FleetServer(
                getattr(single, 'eager', single),
                actor,
                seeds=cfg.seeds,
                deterministic=bool(p['deterministic']),
                device=p['device'],
            )
            for robot in fleet.robots:  # each robot counts (or refuses) far-off observations
                robot.set_observation_range(
                    meta.get('observation_range'),
                    refuse=bool(p['refuse_outside_training_range']),
                )
                robot.set_action_scale(meta.get('action_scale'))
        except Exception as e:  # noqa: BLE001  (CheckpointError, OSError, an unknown device...)
            return load_error_text(p['checkpoint'], e)
        self.fleet, self.meta, self.spec = fleet, meta, fleet.spec
        self.inference_path = f'{path} (batch 1); batching {cfg.batching}: {actor.description}'
        self.chunks = ChunkWriter(fleet.spec)
        self._at_report = [(0, 0)] * len(cfg.namespaces)  # the new robots' counters start at 0
        for sub in self.obs_subs:
            if hasattr(sub, 'max_sample_bytes'):  # as the single-robot node: bounded memory
                sub.max_sample_bytes = 64 * (4096 + 24 * fleet.spec.obs_dim)
        return None

    def loaded(self) -> bool:
        return self.fleet is not None

    def unload(self) -> None:
        self.fleet = self.chunks = self.spec = None
        self.meta, self.inference_path = {}, ''
        self.queue.clear()

    def describe(self) -> str:
        spec, meta = self.spec, self.meta
        return (
            f'policy {meta.get("agent", spec.agent)} for {meta.get("env", spec.env) or "?"} '
            f'(obs {spec.obs_dim}, action {spec.action_dim}, h {spec.horizon}; '
            f'sha256 {str(meta["weights_sha256"])[:12]}; {self.inference_path}; seeds '
            f'{",".join(map(str, self.cfg.seeds))}, '
            f'{"deterministic" if self.p["deterministic"] else "stochastic"}) from '
            f'{meta["directory"]}'
        )

    def answering(self) -> str:
        n, subs, pubs = len(self.cfg.namespaces), self.obs_subs, self.chunk_pubs
        return (
            f'a fleet of {n} robots, answering {subs[0].topic_name} on {pubs[0].topic_name}'
            + (f' ... {subs[-1].topic_name} on {pubs[-1].topic_name}' if n > 1 else '')
            + f'; up to {self.cfg.max_batch} observations per forward pass'
        )

    def summary(self) -> str:
        f, n = self.fleet, len(self.cfg.namespaces)
        text = (
            f'answered {sum(self.published)} of {sum(self.received)} observations from {n} robots'
        )
        if f is None:
            return text
        return f'{text} in {f.batches} forward passes' + (
            f' (mean batch {f.batched_observations / f.batches:.2f})' if f.batches else ''
        )

    # -- observations -> chunks ------------------------------------------------------------
    def on_observation(self, i: int, msg: Any) -> None:
        if self.fleet is None or not self.active:
            self.unanswered_inactive[i] += 1
            self.log.warning(
                f'{self.cfg.namespaces[i]}: {self.state()}: observation not answered',
                throttle_duration_sec=5.0,
            )
            return
        # only queued: the loop answers a tick's observations in one forward pass
        self.received[i] += 1
        self.queue.append((i, msg, time.perf_counter()))

    def spin(self) -> None:
        """Until shutdown: wait for an observation, gather the tick's others, answer them all."""
        node, cfg = self.node, self.cfg
        while node.ok():
            if not self.queue:
                node.spin_once(0.1)
                if not self.queue:
                    continue
            deadline = time.perf_counter() + cfg.batch_window_s
            while len(self.queue) < cfg.max_batch and node.ok():
                left = deadline - time.perf_counter()
                if node.spin_once(max(0.0, left)) == 0 and left <= 0:
                    break  # nothing else is ready: the tick is complete
            self.flush()

    def flush(self) -> None:
        items = [self.queue.popleft() for _ in range(min(len(self.queue), self.cfg.max_batch))]
        if self.fleet is None or not self.active:
            # deactivated (or cleaned up) within the tick: taken while active, answered by none
            for i, _, _ in items:
                self.received[i] -= 1
                self.unanswered_inactive[i] += 1
            return
        if not items:
            return
        results = self.fleet.answer_batch([(i, msg.position, t) for i, msg, t in items])
        for (i, msg, _), r in zip(items, results):
            if isinstance(r, self.InputRejected):
                self.log.warning(
                    f'{self.cfg.namespaces[i]}: rejected observation: {one_line(r)}; '
                    'no action published',
                    throttle_duration_sec=1.0,
                )
                continue
            self.chunk_pubs[i].publish(self.chunks.message(msg.header, r))
            self.published[i] += 1

    # -- diagnostics -------------------------------------------------------------------------
    def robot_values(self, i: int) -> dict[str, str]:
        v = {
            'namespace': self.cfg.namespaces[i],
            'observation_topic': self.obs_subs[i].topic_name,
            'action_topic': self.chunk_pubs[i].topic_name,
            'seed': str(self.cfg.seeds[i]),
        }
        if self.fleet is not None:
            v.update(
                answer_values(
                    self.fleet.robots[i],
                    self.obs_subs[i],
                    self.chunk_pubs[i],
                    self.received[i],
                    self.published[i],
                )
            )
        v['lifecycle_state'] = self.state()
        v['unanswered_inactive'] = str(self.unanswered_inactive[i])
        return v

    def values(self, robots: list[dict[str, str]]) -> dict[str, str]:
        v = {
            'robots': str(len(robots)),
            'robot_namespaces': ','.join(self.cfg.namespaces),
            'seeds': ','.join(map(str, self.cfg.seeds)),
            'batching': self.cfg.batching,
            'max_batch': str(self.cfg.max_batch),
            'batch_window_s': repr(self.cfg.batch_window_s),
        }
        lifecycle = {
            'lifecycle_state': self.state(),
            'managed': str(int(self.node.managed)),
            'unanswered_inactive': str(sum(self.unanswered_inactive)),
        }
        if self.fleet is None:
            return {**self.unconfigured_values(), **v, **lifecycle}
        return {
            **identity_values(self.meta, self.p, self.spec, self.inference_path),
            **v,
            **self.serving_values(robots),
            **lifecycle,
        }

    def serving_values(self, robots: list[dict[str, str]]) -> dict[str, str]:
        """The loaded fleet's forward passes, the robots' counters summed, its latency."""
        f = self.fleet
        total = lambda key: str(sum(int(r[key]) for r in robots))  # noqa: E731
        lat = f.latency_stats_ms()
        dropped = [r['dropped_observations'] for r in robots]
        v = {
            'batches': str(f.batches),
            'batch_size_mean': repr(f.batched_observations / f.batches) if f.batches else 'nan',
            'batch_size_max': str(f.largest_batch),
            **{
                k: total(k)
                for k in (
                    'observations_received',
                    'chunks_published',
                    'rejected_inputs',
                    'rejected_wrong_size',
                    'rejected_non_finite',
                    'rejected_out_of_range',
                    'rejected_outside_training_range',
                    'rejected_malformed',
                    'rejected_oversized',
                    'rejected_bad_action',
                    'observations_outside_training_range',
                )
            },
            'dropped_observations': str(sum(map(int, dropped)))
            if all(x.isdigit() for x in dropped)
            else 'n/a',
            'last_reject_reason': next(
                (
                    f'{r["namespace"]}: {r["last_reject_reason"]}'
                    for r in robots
                    if r['last_reject_reason']
                ),
                '',
            ),
            # the bridge waits until its chunks reach its readers: the fewest any robot has
            'action_chunk_subscribers': str(
                min(int(r['action_chunk_subscribers']) for r in robots)
            ),
        }
        for k in ('p50_ms', 'p99_ms', 'max_ms', 'mean_ms'):
            v[f'latency_{k}'] = repr(lat[k]) if k in lat else 'nan'
        return v

    def robot_status(self, i: int, v: dict[str, str]) -> tuple[int, str]:
        """Robot ``i``'s level and message (news since its last status: rejections)."""
        if self.fleet is None or not self.active:
            return 0, f'{self.state()}: not answering observations'
        rejected, wrong = int(v['rejected_inputs']), int(v['rejected_wrong_size'])
        at_report, self._at_report[i] = self._at_report[i], (rejected, wrong)
        if wrong > at_report[1]:
            return 2, (
                f'observations of the wrong size: the checkpoint expects '
                f'{self.spec.obs_dim} values ({v["last_reject_reason"]})'
            )
        if rejected > at_report[0]:
            return 1, f'rejected inputs: {v["last_reject_reason"]}'
        return 0, f'ok: {v["chunks_published"]} chunks'

    def publish_diagnostics(self) -> None:
        robots = [self.robot_values(i) for i in range(len(self.cfg.namespaces))]
        statuses, levels = [], []
        for i, v in enumerate(robots):
            level, message = self.robot_status(i, v)
            levels.append((level, message, v['namespace']))
            statuses.append(self._status(f'{STATUS_NAME}{v["namespace"]}', level, message, v))
        v = self.values(robots)
        level, message, ns = max(levels, key=lambda x: x[0])
        if self.fleet is not None and self.active:  # else every message is the state's
            message = (
                f'{ns}: {message}'
                if level
                else f'ok: {v["agent"]} policy for {v["env"]}, {len(robots)} robots '
                f'({self.inference_path})'
            )
        statuses.insert(0, self._status(STATUS_NAME, level, message, v))
        self.diag_pub.publish(
            self.DiagnosticArray(header=self.Header(stamp=self.node.now_msg()), status=statuses)
        )

    def _status(self, name: str, level: int, message: str, v: dict[str, str]) -> Any:
        return self.DiagnosticStatus(
            level=bytes([level]),
            name=name,
            message=message,
            hardware_id=self.node.fully_qualified_name,
            values=[self.KeyValue(key=k, value=x) for k, x in v.items()],
        )


def live_fleet_parameters(node: Any, fn: FleetPolicyNode) -> None:
    """What changes while a fleet runs: ``deterministic``; ``seed`` (each robot reseeded with
    ``seeds[i]``, or ``seed + i`` when ``seeds`` is empty); ``~/reset`` (reseed, clear the
    counters). A ``checkpoint`` set is refused once a policy is loaded (no hot swap for a
    fleet); while unconfigured (managed) it is the folder the next ``configure`` loads."""

    def reseed(seed: int) -> None:
        fn.cfg = fn.cfg._replace(
            seeds=[int(s) for s in fn.p['seeds']]
            or [int(seed) + i for i in range(len(fn.cfg.namespaces))]
        )
        if fn.fleet is not None:
            for srv, s in zip(fn.fleet.robots, fn.cfg.seeds):
                srv.generator.manual_seed(int(s))

    def set_deterministic(value: bool) -> None:
        if fn.fleet is not None:
            fn.fleet.deterministic = bool(value)
            for srv in fn.fleet.robots:
                srv.deterministic = bool(value)
        fn.p['deterministic'] = bool(value)
        fn.publish_diagnostics()

    def set_seed(value: int) -> None:
        reseed(value)
        fn.p['seed'] = int(value)
        fn.publish_diagnostics()

    def set_checkpoint(value: str) -> str | None:
        if fn.fleet is None:
            fn.p['checkpoint'] = value  # unconfigured: configure loads it
            return None
        if node.managed:
            return 'fleet mode has no hot swap; cleanup, set checkpoint, then configure again'
        return 'fleet mode has no hot swap; restart the node with -p checkpoint:=...'

    def reset(request: Any, response: Any) -> Any:
        reseed(fn.p['seed'])
        n = len(fn.cfg.namespaces)
        if fn.fleet is not None:
            f = fn.fleet
            for srv in f.robots:
                srv.rejected.clear()
                srv.last_rejection, srv.answered, srv.projected = '', 0, 0.0
                srv.latencies_s.clear()
            f.batches = f.batched_observations = f.largest_batch = 0
        fn.received[:] = fn.published[:] = fn.unanswered_inactive[:] = [0] * n
        fn._at_report = [(0, 0)] * n
        node.get_logger().info('~/reset: robots reseeded, counters cleared')
        fn.publish_diagnostics()
        response.success, response.message = True, 'robots reseeded; counters cleared'
        return response

    node.on_parameter_change('deterministic', set_deterministic)
    node.on_parameter_change('seed', set_seed)
    node.on_parameter_change('checkpoint', set_checkpoint)
    node.create_service('std_srvs/srv/Trigger', '~/reset', reset)
