"""laser_policy_node: a trained LASER policy as a ROS 2 node (docs/TOPICS.md).

    laser_policy_node --ros-args -p checkpoint:=runs/laser/checkpoints/latest -p seed:=0

Subscribes ``/laser/observation`` (sensor_msgs/JointState: ``position`` = observation vector)
and answers each observation with one ``/laser/action_chunk`` (trajectory_msgs/JointTrajectory:
``h`` points of ``A`` actions, in [-1, 1], finite) whose ``header`` (stamp and frame_id) is the
observation's: the stamp says which observation a chunk answers. The chunk is the deployable
policy's (latent flow policy, then flow decoder, then clip; ``laser_ros.policy_server``). Its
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
projection, decoder ODE, clip) is traced once with ``torch.jit.trace`` at batch 1; the noise is
still drawn eagerly from the same generator in the same order. The traced function is checked
bit for bit against the eager policy at start-up; if it differs it is not used.

Fleet mode (``robots:=N`` or ``robot_namespaces:=[...]``; ``laser_ros.fleet``): one node serves N
robots, robot ``i`` on ``<ns_i>/laser/observation`` -> ``<ns_i>/laser/action_chunk`` (``ns_i``
= ``/robot_<i>`` by default), the observations of one tick answered in one forward pass, each
robot's noise from its own generator (``seeds``, default ``seed + i``): robot ``i`` gets the chunks
a single-robot node with seed ``seed_i`` would send (bit for bit with ``batching:=exact``).
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

from laser_ros import topics
from laser_ros.comm import create_node, msg_type
from laser_ros.topics import TOPICS

DEFAULT_CHECKPOINT = str(Path(__file__).resolve().parent / 'policies' / 'cube-single-play-task2')
STATUS_NAME = 'laser_policy_node'

# name -> (default, type, description): declared by the node, used by laser-rollout and the
# launch file, and listed in the README's parameter table.
PARAMETERS: dict[str, tuple[Any, Any, str]] = {
    'checkpoint': (DEFAULT_CHECKPOINT, str, 'policy directory (policy.json + policy.safetensors), its policy.json, a training run directory or its checkpoints/latest'),
    'device': ('cpu', str, 'torch device'),
    'deterministic': (False, bool, 'w = 0 instead of w ~ q_B (no sampling noise)'),
    'seed': (0, int, 'seed of the sampling-noise generator (one draw per answered observation)'),
    'threads': (1, int, 'torch intra-op threads (batch 1: more threads do not help)'),
    'fast_path': (True, bool, 'use the traced act function (only if bit-identical to eager)'),
    'runtime': ('torch', str, "'torch' (eager or traced, see fast_path) or 'onnx' (onnxruntime, onnx_file)"),
    'onnx_file': ('', str, "runtime onnx: the laser-train export file ('' -> <policy dir>/policy.onnx)"),
    'observation_topic': ('/laser/observation', str, 'input: sensor_msgs/JointState'),
    'action_topic': ('/laser/action_chunk', str, 'output: trajectory_msgs/JointTrajectory'),
    'diagnostics_topic': ('/diagnostics', str, 'output: diagnostic_msgs/DiagnosticArray'),
    'diagnostics_period_s': (1.0, float, 'period of the /diagnostics status'),
    # fleet mode (laser_ros.fleet): 0 robots and no namespaces = the single robot above
    'robots': (0, int, 'fleet mode: serve N robots, robot i on /robot_<i>/<observation_topic> -> '
                       '/robot_<i>/<action_topic> (0: one robot on observation_topic, action_topic)'),
    'robot_namespaces': ([], 'string[]', 'fleet mode with these robot namespaces instead of /robot_<i> '
                                         '(robots, if set, must equal their number)'),
    'seeds': ([], 'int[]', "fleet mode: robot i's noise seed (empty: seed + i)"),
    'batching': ('exact', str, "fleet mode: 'exact' (one forward pass per tick, every chunk bit-identical to "
                               "a single-robot node's), 'fast' (batched matmuls: equal to float tolerance) "
                               "or 'none' (one forward pass per observation)"),
    'max_batch': (0, int, 'fleet mode: most observations in one forward pass (0: the number of robots)'),
    'batch_window_s': (0.0, float, 'fleet mode: after the first observation of a tick wait this long for '
                                   'more (0: take what has arrived, no added latency)'),
}


def declare_parameters(node: Any, table: dict[str, tuple[Any, Any, str]]) -> dict[str, Any]:
    """Declare every parameter of ``table`` on ``node``; returns {name: value}."""
    return {k: node.declare_parameter(k, d, t, desc) for k, (d, t, desc) in table.items()}


def stamp_ns(t: Any) -> int:
    """builtin_interfaces/Time -> int ns."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def _count_or_na(n: int | None) -> str:
    return 'n/a' if n is None else str(int(n))


def one_line(text: str, limit: int = 300) -> str:
    text = ' '.join(str(text).split())
    return text if len(text) <= limit else text[:limit - 3] + '...'


# ---------------------------------------------------------------------------- fast path


def build_traced_policy(policy: Any, *, checks: int = 4, warmup: int = 3) -> tuple[Any, str]:
    """A drop-in for ``policy`` (a ChunkPolicy) whose ``act`` at batch 1 runs a traced function,
    or ``(None, reason)`` when tracing fails or the traced outputs differ from eager ones."""
    import torch  # noqa: PLC0415

    class _Core(torch.nn.Module):
        def __init__(self, pol: Any) -> None:
            super().__init__()
            self.pol = pol

        def forward(self, obs: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            return self.pol.act_from_noise(obs, w)   # every acting kind: flow, one-step

    class TracedChunkPolicy(torch.nn.Module):
        """``act(obs, deterministic, generator)`` with ChunkPolicy's exact noise draws; batch 1
        goes through the traced core, anything else through the eager policy."""

        def __init__(self, pol: Any, traced: Any, w_shape: Any) -> None:
            super().__init__()
            self.eager = pol
            self.traced = traced
            self.spec = pol.spec
            self.w_shape = w_shape

        def _latent_noise(self, obs: torch.Tensor, deterministic: bool,
                          generator: torch.Generator | None) -> torch.Tensor:
            # exactly ChunkPolicy.act's draws
            return self.eager.draw_noise(obs.shape[0], deterministic, generator, obs.device)

        @torch.no_grad()
        def act_from_noise(self, obs: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            """The deterministic part, as ChunkPolicy's: traced at batch 1, else eager."""
            if obs.shape[0] != 1 or w.shape != self.w_shape:
                return self.eager.act_from_noise(obs, w)
            return self.traced(obs, w)

        @torch.no_grad()
        def act(self, obs: torch.Tensor, deterministic: bool = False,
                generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict[str, float]]:
            if obs.shape[0] != 1:
                return self.eager.act(obs, deterministic, generator)
            w = self._latent_noise(obs, deterministic, generator)
            if w.shape != self.w_shape:  # traced for one shape of noise (e.g. rejection's N candidates)
                a, outside = self.eager.act_from_noise(obs, w)
                return a.view(1, self.spec.horizon, self.spec.action_dim), \
                    {'projected_fraction': outside.float().mean().item()}
            a, outside = self.traced(obs, w)
            return a.view(1, self.spec.horizon, self.spec.action_dim), \
                {'projected_fraction': outside.float().mean().item()}

    spec = policy.spec
    policy = policy.eval()
    core = _Core(policy).eval()
    dev = next(policy.parameters()).device
    gen = torch.Generator(device=dev).manual_seed(12345)
    obs0 = torch.randn(1, spec.obs_dim, generator=gen, device=dev)
    w0 = torch.randn(policy.draw_noise(1, False, gen, dev).shape, generator=gen, device=dev)
    try:
        import warnings  # noqa: PLC0415

        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter('ignore')
            traced = torch.jit.trace(core, (obs0, w0), check_trace=False)
            for _ in range(warmup):  # the profiling executor optimises after the first runs
                traced(obs0, w0)
            for i in range(checks):
                scale = 3.0 * i
                o = scale * torch.randn(1, spec.obs_dim, generator=gen, device=dev)
                w = (1.0 + scale) * torch.randn(w0.shape, generator=gen, device=dev)
                ref_a, ref_out = core(o, w)
                got_a, got_out = traced(o, w)
                if not (torch.equal(ref_a, got_a) and torch.equal(ref_out, got_out)):
                    return None, 'traced outputs differ from eager ones'
    except Exception as e:  # noqa: BLE001  (tracing is an optimisation: never fatal)
        return None, f'tracing failed: {one_line(f"{type(e).__name__}: {e}", 160)}'
    return TracedChunkPolicy(policy, traced, w0.shape), 'traced'


def answer_values(srv: Any, sub: Any, chunk_pub: Any, received: int, published: int) -> dict[str, str]:
    """The /diagnostics counters of one robot's observation -> chunk path (``srv`` a
    PolicyServer, ``sub`` its observation subscription, ``chunk_pub`` its chunk publisher): shared
    by the single-robot status and each fleet robot's."""
    rej = srv.rejected
    malformed = int(getattr(sub, 'malformed', 0))
    oversized = int(getattr(sub, 'oversized', 0))
    lat = srv.latency_stats_ms()
    v = {
        'observations_received': str(received),
        'chunks_published': str(published),
        # published to us but never taken (overwritten in the keep-last queue under a flood,
        # or undecodable): from the publisher's sequence numbers (rclpy backend; 'n/a' where
        # the transport has none); observations_received + this = what the publisher sent
        'dropped_observations': _count_or_na(getattr(sub, 'lost', None)),
        'rejected_inputs': str(sum(v for k, v in rej.items() if k != 'bad_action') + malformed + oversized),
        'rejected_wrong_size': str(rej.get('wrong_size', 0)),
        'rejected_non_finite': str(rej.get('non_finite', 0)),
        'rejected_out_of_range': str(rej.get('out_of_range', 0)),
        'rejected_malformed': str(malformed),
        'rejected_oversized': str(oversized),
        # the policy's own fault (never an input's): a chunk it produced and the node withheld
        'rejected_bad_action': str(rej.get('bad_action', 0)),
        'last_reject_reason': one_line(srv.last_rejection or str(getattr(sub, 'last_drop_reason', ''))),
        'action_chunk_subscribers': str(chunk_pub.get_subscription_count()),
    }
    for k in ('p50_ms', 'p99_ms', 'max_ms', 'mean_ms'):   # arrival at the node -> chunk ready
        v[f'latency_{k}'] = repr(lat[k]) if k in lat else 'nan'
    return v


# ---------------------------------------------------------------------------- the node


class OnNewSubscriber:
    """A timer callback that calls ``publish`` as soon as ``publisher`` gains a subscriber (the
    bridge, a recorder): they get the node's identity at once, not one diagnostics period later."""

    def __init__(self, publisher: Any, publish: Any) -> None:
        self.publisher, self.publish, self.count = publisher, publish, -1

    def __call__(self) -> None:
        n = self.publisher.get_subscription_count()
        if n > self.count:
            self.publish()
        self.count = n


class ChunkWriter:
    """Action chunks as ``trajectory_msgs/JointTrajectory`` (docs/TOPICS.md): the answered
    observation's header, joint names ``a<i>``, point ``j`` at ``j * control_dt``."""

    def __init__(self, spec: Any) -> None:
        self.JointTrajectory = msg_type('trajectory_msgs/msg/JointTrajectory')
        self.Point = msg_type('trajectory_msgs/msg/JointTrajectoryPoint')
        self.Duration = msg_type('builtin_interfaces/msg/Duration')
        self.Header = msg_type('std_msgs/msg/Header')
        self.Time = msg_type('builtin_interfaces/msg/Time')
        self.joint_names = [f'a{i}' for i in range(spec.action_dim)]
        dt_ns = int(round(float(spec.control_dt) * 1e9))
        self.times = [(j * dt_ns // 1_000_000_000, j * dt_ns % 1_000_000_000)
                      for j in range(spec.horizon)]

    def message(self, header: Any, chunk: Any) -> Any:
        out = self.JointTrajectory()
        out.header = self.Header(stamp=self.Time(sec=header.stamp.sec, nanosec=header.stamp.nanosec),
                                 frame_id=header.frame_id)
        out.joint_names = list(self.joint_names)
        Point, Duration = self.Point, self.Duration
        out.points = [Point(positions=row.tolist(), time_from_start=Duration(sec=s, nanosec=ns))
                      for row, (s, ns) in zip(chunk, self.times)]
        return out


def identity_values(meta: dict[str, Any], params: dict[str, Any], spec: Any,
                    inference_path: str) -> dict[str, str]:
    """The model identity of the /diagnostics status (the bridge checks the sizes)."""
    return {
        'checkpoint': str(meta.get('directory', params['checkpoint'])),
        'weights_sha256': str(meta.get('weights_sha256', '')),
        'agent': str(meta.get('agent', spec.agent)),
        'variant': str(meta.get('variant', '')),
        'env': str(meta.get('env', spec.env)),
        'step': str(meta.get('step', '')),
        'obs_dim': str(spec.obs_dim),
        'action_dim': str(spec.action_dim),
        'horizon': str(spec.horizon),
        'control_dt': repr(float(spec.control_dt)),
        'deterministic': str(int(bool(params['deterministic']))),
        'seed': str(params['seed']),
        'device': str(params['device']),
        'inference_path': inference_path,
    }


class PolicyNode:
    def __init__(self, node: Any, server: Any, meta: dict[str, Any], params: dict[str, Any],
                 inference_path: str) -> None:
        self.node = node
        self.server = server
        self.meta = meta
        self.p = params
        self.inference_path = inference_path
        self.log = node.get_logger()
        spec = server.spec
        self.spec = spec
        self.chunks = ChunkWriter(spec)
        self.JointTrajectory = self.chunks.JointTrajectory
        self.Header = self.chunks.Header
        self.DiagnosticArray = msg_type('diagnostic_msgs/msg/DiagnosticArray')
        self.DiagnosticStatus = msg_type('diagnostic_msgs/msg/DiagnosticStatus')
        self.KeyValue = msg_type('diagnostic_msgs/msg/KeyValue')
        self.received = 0
        self.published = 0
        self._rejected_at_report = 0
        self._wrong_size_at_report = 0
        self._dropped_at_report = 0
        from laser_ros.policy_server import InputRejected  # noqa: PLC0415

        self.InputRejected = InputRejected

        self.chunk_pub = node.create_publisher(self.JointTrajectory, params['action_topic'],
                                               TOPICS[topics.ACTION_CHUNK].qos)
        self.diag_pub = node.create_publisher(self.DiagnosticArray, params['diagnostics_topic'],
                                              TOPICS[topics.DIAGNOSTICS].qos)
        self.obs_sub = node.create_subscription('sensor_msgs/msg/JointState',
                                                params['observation_topic'], self.on_observation,
                                                TOPICS[topics.OBSERVATION].qos)
        if hasattr(self.obs_sub, 'max_sample_bytes'):
            # a JointState of obs_dim positions is ~100 + 8 * obs_dim bytes; anything 64x larger than
            # that bound is hostile and is dropped before decoding (bounded memory, issue 14)
            self.obs_sub.max_sample_bytes = 64 * (4096 + 24 * spec.obs_dim)
        node.create_timer(max(0.05, float(params['diagnostics_period_s'])), self.publish_diagnostics)
        node.create_timer(0.1, OnNewSubscriber(self.diag_pub, self.publish_diagnostics))

    # -- observations -> chunks ------------------------------------------------------------
    def on_observation(self, msg: Any) -> None:
        self.received += 1
        try:
            chunk = self.server.answer(msg.position)
        except self.InputRejected as e:
            self.log.warning(f'rejected observation: {one_line(e)}; no action published',
                             throttle_duration_sec=1.0)
            return
        self.chunk_pub.publish(self.chunks.message(msg.header, chunk))
        self.published += 1

    # -- diagnostics -------------------------------------------------------------------------
    def values(self) -> dict[str, str]:
        return {**identity_values(self.meta, self.p, self.spec, self.inference_path),
                **answer_values(self.server, self.obs_sub, self.chunk_pub, self.received, self.published)}

    def publish_diagnostics(self) -> None:
        v = self.values()
        rejected = int(v['rejected_inputs'])
        wrong = int(v['rejected_wrong_size'])
        if wrong > self._wrong_size_at_report:
            level, message = 2, (f'observations of the wrong size: the checkpoint expects '
                                 f'{self.spec.obs_dim} values ({v["last_reject_reason"]})')
        elif rejected > self._rejected_at_report:
            level, message = 1, f'rejected inputs: {v["last_reject_reason"]}'
        elif v['dropped_observations'].isdigit() and int(v['dropped_observations']) > self._dropped_at_report:
            level, message = 1, (f'{v["dropped_observations"]} observations dropped unread so far (sent '
                                 f'faster than answered: the keep-last queue overwrote them)')
        else:
            level, message = 0, f'ok: {v["agent"]} policy for {v["env"]} ({self.inference_path})'
        self._rejected_at_report, self._wrong_size_at_report = rejected, wrong
        if v['dropped_observations'].isdigit():
            self._dropped_at_report = int(v['dropped_observations'])
        st = self.DiagnosticStatus(level=bytes([level]), name=STATUS_NAME, message=message,
                                   hardware_id=self.node.fully_qualified_name,
                                   values=[self.KeyValue(key=k, value=x) for k, x in v.items()])
        self.diag_pub.publish(self.DiagnosticArray(header=self.Header(stamp=self.node.now_msg()),
                                                   status=[st]))


def load_server(params: dict[str, Any]) -> tuple[Any, dict[str, Any], str]:
    """(PolicyServer, metadata, inference path); raises CheckpointError (one line)."""
    import torch  # noqa: PLC0415

    from laser_ros.policy_server import PolicyServer  # noqa: PLC0415
    from laser_train.policy import CheckpointError, load_policy, resolve_policy_dir, weights_digest  # noqa: PLC0415

    torch.set_num_threads(max(1, int(params['threads'])))
    policy, meta = load_policy(params['checkpoint'], device=params['device'])
    directory = resolve_policy_dir(params['checkpoint'])
    meta = {**meta, 'weights_sha256': weights_digest(directory), 'directory': str(directory)}
    if params['runtime'] not in ('torch', 'onnx'):
        raise CheckpointError(f"runtime must be 'torch' or 'onnx', got {params['runtime']!r}")
    if params['runtime'] == 'onnx':
        from laser_train.onnx_policy import OnnxChunkPolicy  # noqa: PLC0415
        onnx_file = params['onnx_file'] or str(directory / 'policy.onnx')
        actor = OnnxChunkPolicy(onnx_file, policy, meta['weights_sha256'], threads=max(1, int(params['threads'])))
        meta['onnx_file'] = onnx_file
        server = PolicyServer(actor, deterministic=bool(params['deterministic']), seed=int(params['seed']),
                              device=params['device'])
        return server, meta, 'onnx'
    actor, why = (build_traced_policy(policy) if params['fast_path'] else (None, 'fast_path off'))
    server = PolicyServer(actor if actor is not None else policy,
                          deterministic=bool(params['deterministic']), seed=int(params['seed']),
                          device=params['device'])
    return server, meta, ('traced' if actor is not None else f'eager ({why})')


def main(argv: list[str] | None = None) -> int:
    node = create_node('laser_policy_node', argv=sys.argv if argv is None else argv)
    try:
        params = declare_parameters(node, PARAMETERS)
        node.check_parameters()  # a typo in -p fails now, not after loading the model
        from laser_ros import fleet  # noqa: PLC0415
        from laser_train.policy import CheckpointError  # noqa: PLC0415

        config = None
        if fleet.is_fleet(params):
            try:
                config = fleet.fleet_config(params)
            except ValueError as e:
                raise SystemExit(f'error: {one_line(e)}') from None
        try:
            server, meta, path = load_server(params)
        except CheckpointError as e:
            raise SystemExit(f'error: {one_line(e)}') from None
        except (OSError, RuntimeError, ValueError) as e:  # e.g. an unknown torch device
            raise SystemExit(f'error: cannot load {params["checkpoint"]}: '
                             f'{one_line(f"{type(e).__name__}: {e}")}') from None
        if config is not None:
            fleet.run_fleet(node, server, meta, params, config, path)
            return 0
        pn = PolicyNode(node, server, meta, params, path)
        spec = server.spec
        node.get_logger().info(
            f'policy {meta.get("agent", spec.agent)} for {meta.get("env", spec.env) or "?"} '
            f'(obs {spec.obs_dim}, action {spec.action_dim}, h {spec.horizon}; '
            f'sha256 {str(meta["weights_sha256"])[:12]}; {path}; seed {params["seed"]}, '
            f'{"deterministic" if params["deterministic"] else "stochastic"}) from '
            f'{meta["directory"]}: answering {pn.obs_sub.topic_name} on '
            f'{pn.chunk_pub.topic_name}')
        print('READY', flush=True)
        node.spin()
        lat = pn.server.latency_stats_ms()
        node.get_logger().info(f'answered {pn.published} of {pn.received} observations'
                               + (f"; latency p50 {lat['p50_ms']:.3f} ms, p99 {lat['p99_ms']:.3f} ms"
                                  if lat else ''))
    finally:
        node.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
