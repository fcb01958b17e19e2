"""What a bridge publishes (docs/topics.md), each topic with its contract QoS: the observation
query, and per step ``/sim/step``, ``/sim/effector``, ``/clock`` and a camera frame, per episode
``/sim/episode``, periodically ``/diagnostics``. A step message nobody reads is not built: a
subscriber that joins later gets every step from then on, as a volatile topic would give it
anyway, and a lockstep step without readers costs the bridge ~50 us less (a third of its ROS
overhead per step: benchmarks/bench_pipeline.py).
"""

from __future__ import annotations

import array
from typing import Any

import numpy as np

from laser_ros import topics
from laser_ros.comm import msg_type
from laser_ros.topics import TOPICS
from sim_bridge.bridge import reports


def time_fields(ns: int) -> tuple[int, int]:
    return ns // 1_000_000_000, ns % 1_000_000_000


class BridgeOutputs:
    """The bridge's publishers and the messages it sends on them (module doc); the camera topic
    exists only with a camera (a recording without it has no camera channel at all)."""

    def __init__(self, node: Any, params: dict[str, Any], camera: bool) -> None:
        T = msg_type
        self.Time, self.Header = T('builtin_interfaces/msg/Time'), T('std_msgs/msg/Header')
        self.JointState = T('sensor_msgs/msg/JointState')
        self.DiagnosticArray = T('diagnostic_msgs/msg/DiagnosticArray')
        self.DiagnosticStatus = T('diagnostic_msgs/msg/DiagnosticStatus')
        self.KeyValue = T('diagnostic_msgs/msg/KeyValue')
        self.PointStamped, self.Point = (
            T('geometry_msgs/msg/PointStamped'),
            T('geometry_msgs/msg/Point'),
        )
        self.Clock = T('rosgraph_msgs/msg/Clock')
        self.CompressedImage = T('sensor_msgs/msg/CompressedImage')
        q = {name: t.qos for name, t in TOPICS.items()}
        pub = node.create_publisher
        self.obs = pub(self.JointState, params['observation_topic'], q[topics.OBSERVATION])
        self.step = pub(self.DiagnosticArray, params['step_topic'], q[topics.STEP])
        self.effector = pub(self.PointStamped, params['effector_topic'], q[topics.EFFECTOR])
        self.episode = pub(self.DiagnosticArray, params['episode_topic'], q[topics.EPISODE])
        self.clock = pub(self.Clock, params['clock_topic'], q[topics.CLOCK])
        self.diag = pub(self.DiagnosticArray, params['diagnostics_topic'], q[topics.DIAGNOSTICS])
        self.camera = (
            pub(self.CompressedImage, params['camera_topic'], q[topics.CAMERA]) if camera else None
        )
        self.frames = 0

    def recorder_pubs(self) -> list[Any]:
        """The publishers a recorder reads, besides the observation topic."""
        pubs = [self.step, self.effector, self.episode, self.clock, self.diag]
        return pubs + ([self.camera] if self.camera is not None else [])

    def wait_for_acks(self, deadline_s: float) -> None:
        """Until every reader acknowledged what was sent (or ``deadline_s`` on the monotonic
        clock): the last episode and summary reach the recorder before the bridge exits."""
        import time

        for p in (self.episode, self.step, self.effector, self.obs, self.diag, self.camera):
            if p is not None:
                p.wait_for_acks(max(0.1, deadline_s - time.monotonic()))

    def _header(self, ns: int, frame_id: str = '') -> Any:
        sec, nsec = time_fields(ns)
        return self.Header(stamp=self.Time(sec=sec, nanosec=nsec), frame_id=frame_id)

    def observation(self, ns: int, frame_id: str, obs: Any) -> None:
        self.obs.publish(
            self.JointState(
                header=self._header(ns, frame_id),
                # array('d') is taken as is (a list is type-checked per element)
                position=array.array('d', np.asarray(obs, dtype=np.float64).tobytes()),
            )
        )

    def step_messages(self, rec: Any) -> None:
        """/sim/step, /sim/effector and /clock of one step, each only where it has readers."""
        sec, nsec = time_fields(rec.stamp_ns)
        if self.step.get_subscription_count():
            status = self.DiagnosticStatus(
                level=b'\x00',
                name='sim_bridge/step',
                values=reports.step_values(rec, self.KeyValue),
            )
            self.step.publish(
                self.DiagnosticArray(header=self._header(rec.stamp_ns), status=[status])
            )
        if self.effector.get_subscription_count():
            e = rec.effector
            self.effector.publish(
                self.PointStamped(
                    header=self._header(rec.stamp_ns, 'world'),
                    point=self.Point(x=float(e[0]), y=float(e[1]), z=float(e[2])),
                )
            )
        if self.clock.get_subscription_count():
            self.clock.publish(self.Clock(clock=self.Time(sec=sec, nanosec=nsec)))

    def frame(self, f: Any) -> None:
        """A rendered camera frame (``Simulation.take_frame``'s), if there is a camera."""
        if f is None or self.camera is None:
            return
        self.frames += 1
        self.camera.publish(
            self.CompressedImage(
                header=self._header(f.stamp_ns, 'camera'),
                format=f.format,
                data=array.array('B', f.data),
            )
        )

    def episode_summary(self, s: Any) -> None:
        """/sim/episode: one finished episode's summary (transient-local)."""
        status = self.DiagnosticStatus(
            level=b'\x00',
            name='sim_bridge/episode',
            message='success' if s.success else 'failure',
            values=[self.KeyValue(key=k, value=v) for k, v in s.as_strings().items()],
        )
        self.episode.publish(
            self.DiagnosticArray(header=self._header(s.end_stamp_ns), status=[status])
        )

    def status(
        self, name: str, level: int, message: str, hardware_id: str, values: dict, now: Any
    ) -> None:
        st = self.DiagnosticStatus(
            level=bytes([level]),
            name=name,
            message=message,
            hardware_id=hardware_id,
            values=[self.KeyValue(key=k, value=x) for k, x in values.items()],
        )
        self.diag.publish(self.DiagnosticArray(header=self.Header(stamp=now), status=[st]))
