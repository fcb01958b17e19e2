"""QoS profiles, backend-neutral (mapped to DDS policies or to rclpy's QoSProfile).

    QoSProfile(depth=10)                                   # reliable, volatile, keep-last 10
    QoSProfile(depth=1, reliability=BEST_EFFORT)
    QoSProfile(depth=100, durability=TRANSIENT_LOCAL)      # late joiners get the last 100
    QoSProfile(history=KEEP_ALL)

Defaults are rclpy's `QoSProfile(depth=10)`. Every field is always set explicitly on the
DDS entities (Cyclone's own defaults differ from ROS's).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable

RELIABLE = 'reliable'
BEST_EFFORT = 'best_effort'
VOLATILE = 'volatile'
TRANSIENT_LOCAL = 'transient_local'
KEEP_LAST = 'keep_last'
KEEP_ALL = 'keep_all'

# RMW_DURATION_INFINITE as rosbag2 (Jazzy) writes it for "no deadline/lifespan/lease"
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}


@dataclass(frozen=True)
class QoSProfile:
    depth: int = 10
    reliability: str = RELIABLE
    durability: str = VOLATILE
    history: str = KEEP_LAST

    def __post_init__(self) -> None:
        if self.reliability not in (RELIABLE, BEST_EFFORT):
            raise ValueError(f'reliability must be {RELIABLE!r} or {BEST_EFFORT!r}')
        if self.durability not in (VOLATILE, TRANSIENT_LOCAL):
            raise ValueError(f'durability must be {VOLATILE!r} or {TRANSIENT_LOCAL!r}')
        if self.history not in (KEEP_LAST, KEEP_ALL):
            raise ValueError(f'history must be {KEEP_LAST!r} or {KEEP_ALL!r}')
        if self.history == KEEP_LAST and int(self.depth) < 1:
            raise ValueError('keep-last depth must be >= 1')

    @property
    def reliable(self) -> bool:
        return self.reliability == RELIABLE

    @property
    def transient_local(self) -> bool:
        return self.durability == TRANSIENT_LOCAL

    def to_rosbag2(self) -> dict[str, Any]:
        """This profile as one entry of rosbag2's offered_qos_profiles (metadata version 9)."""
        return {
            'history': self.history,
            'depth': int(self.depth) if self.history == KEEP_LAST else 0,
            'reliability': self.reliability,
            'durability': self.durability,
            'deadline': dict(_INFINITE),
            'lifespan': dict(_INFINITE),
            'liveliness': 'automatic',
            'liveliness_lease_duration': dict(_INFINITE),
            'avoid_ros_namespace_conventions': False,
        }

    def describe(self) -> str:
        h = f'keep-last {self.depth}' if self.history == KEEP_LAST else 'keep-all'
        return f'{self.reliability.replace("_", "-")}, {self.durability.replace("_", "-")}, {h}'


def as_qos(qos: QoSProfile | int | None) -> QoSProfile:
    """Accept a QoSProfile, an int depth (rclpy style) or None (default)."""
    if qos is None:
        return QOS_DEFAULT
    if isinstance(qos, QoSProfile):
        return qos
    if isinstance(qos, int) and not isinstance(qos, bool):
        return QoSProfile(depth=qos)
    raise TypeError(f'qos must be a laser_ros.comm.QoSProfile or an int depth, not {qos!r}')


def offered_qos_profiles_yaml(profiles: Iterable[QoSProfile]) -> str:
    """rosbag2's `offered_qos_profiles` string (a YAML list), as stored in MCAP channel
    metadata and metadata.yaml."""
    import yaml

    items = [p.to_rosbag2() for p in profiles]
    if not items:
        return ''
    return yaml.safe_dump(items, sort_keys=False, default_flow_style=False).strip()


QOS_DEFAULT = QoSProfile(depth=10)
"""reliable, volatile, keep-last 10 (rclpy's QoSProfile(depth=10))."""
QOS_SENSOR_DATA = QoSProfile(depth=5, reliability=BEST_EFFORT)
"""best-effort, volatile, keep-last 5 (rclpy's qos_profile_sensor_data)."""
QOS_CLOCK = QoSProfile(depth=1, reliability=BEST_EFFORT)
"""best-effort, keep-last 1: /clock (docs/topics.md)."""


def latched(depth: int = 1) -> QoSProfile:
    """reliable, transient-local, keep-last `depth`: late subscribers get the last samples."""
    return QoSProfile(depth=depth, durability=TRANSIENT_LOCAL)
