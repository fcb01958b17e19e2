"""What both policy nodes (single-robot and fleet) publish: action chunks and diagnostics.

``ChunkWriter`` turns an answered observation's header and a chunk ``(h, A)`` into the
``trajectory_msgs/JointTrajectory`` of docs/topics.md; ``identity_values`` and ``answer_values``
are the ``/diagnostics`` key-values of the model and of one robot's observation -> chunk path;
``OnNewSubscriber`` republishes the status as soon as a reader appears. No torch here: the servers
these read (``laser_train.acting``) are passed in.
"""

from __future__ import annotations

from typing import Any

from laser_ros.comm import msg_type

STATUS_NAME = 'laser_policy_node'


def stamp_ns(t: Any) -> int:
    """builtin_interfaces/Time -> int ns."""
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def _count_or_na(n: int | None) -> str:
    return 'n/a' if n is None else str(int(n))


def one_line(text: str, limit: int = 300) -> str:
    """``text`` on one line of at most ``limit`` characters (log lines, diagnostics values)."""
    text = ' '.join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + '...'


def answer_values(
    srv: Any, sub: Any, chunk_pub: Any, received: int, published: int
) -> dict[str, str]:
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
        # gaps in each publisher's sequence numbers: a loss at a publisher's first or last
        # sample leaves no gap, so with several publishers the count can only be too low
        'dropped_observations_counting': 'gaps per publisher: exact for one, a lower bound '
        'for several',
        'rejected_inputs': str(
            sum(v for k, v in rej.items() if k != 'bad_action') + malformed + oversized
        ),
        'rejected_wrong_size': str(rej.get('wrong_size', 0)),
        'rejected_non_finite': str(rej.get('non_finite', 0)),
        'rejected_out_of_range': str(rej.get('out_of_range', 0)),
        # far outside the training data's range (policy.json): refused with
        # refuse_outside_training_range:=true, else answered and counted below
        'rejected_outside_training_range': str(rej.get('outside_training_range', 0)),
        'observations_outside_training_range': str(getattr(srv, 'outside_range', 0)),
        'last_outside_training_range': one_line(getattr(srv, 'last_outside', '')),
        'rejected_malformed': str(malformed),
        'rejected_oversized': str(oversized),
        # the policy's own fault (never an input's): a chunk it produced and the node withheld
        'rejected_bad_action': str(rej.get('bad_action', 0)),
        'last_reject_reason': one_line(
            srv.last_rejection or str(getattr(sub, 'last_drop_reason', ''))
        ),
        'action_chunk_subscribers': str(chunk_pub.get_subscription_count()),
    }
    for k in ('p50_ms', 'p99_ms', 'max_ms', 'mean_ms'):  # arrival at the node -> chunk ready
        v[f'latency_{k}'] = repr(lat[k]) if k in lat else 'nan'
    return v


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
    """Action chunks as ``trajectory_msgs/JointTrajectory`` (docs/topics.md): the answered
    observation's header, joint names ``a<i>``, point ``j`` at ``j * control_dt``."""

    def __init__(self, spec: Any) -> None:
        self.JointTrajectory = msg_type('trajectory_msgs/msg/JointTrajectory')
        self.Point = msg_type('trajectory_msgs/msg/JointTrajectoryPoint')
        self.Duration = msg_type('builtin_interfaces/msg/Duration')
        self.Header = msg_type('std_msgs/msg/Header')
        self.Time = msg_type('builtin_interfaces/msg/Time')
        self.joint_names = [f'a{i}' for i in range(spec.action_dim)]
        dt_ns = int(round(float(spec.control_dt) * 1e9))
        self.times = [
            (j * dt_ns // 1_000_000_000, j * dt_ns % 1_000_000_000) for j in range(spec.horizon)
        ]

    def message(self, header: Any, chunk: Any) -> Any:
        out = self.JointTrajectory()
        stamp = self.Time(sec=header.stamp.sec, nanosec=header.stamp.nanosec)
        out.header = self.Header(stamp=stamp, frame_id=header.frame_id)
        out.joint_names = list(self.joint_names)
        Point, Duration = self.Point, self.Duration
        out.points = [
            Point(positions=row.tolist(), time_from_start=Duration(sec=s, nanosec=ns))
            for row, (s, ns) in zip(chunk, self.times)
        ]
        return out


def identity_values(
    meta: dict[str, Any], params: dict[str, Any], spec: Any, inference_path: str
) -> dict[str, str]:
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
