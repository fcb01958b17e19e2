"""Robots the project does not model in OGBench, standing in for a user's own robot: each speaks
standard messages only, so that its recordings go through the generic path (docs/own-robot.md)."""

from __future__ import annotations

from typing import NamedTuple


class Robot(NamedTuple):
    """What ``laser-rollout --robot NAME`` needs of a robot: its driver node, the topics a run
    records (``topic:type``) and the driver's episode-count and seed parameters."""

    driver: str  # module run as ``python -m``
    topics: tuple[str, ...]
    description: str


ROBOTS: dict[str, Robot] = {
    'reacher': Robot(
        driver='sim_bridge.robots.reacher_driver',
        topics=(
            '/reacher/joint_states:sensor_msgs/msg/JointState',
            '/reacher/target:geometry_msgs/msg/PointStamped',
            '/reacher/command:std_msgs/msg/Float64MultiArray',
            '/reacher/episode:std_msgs/msg/String',
            '/reacher/success:std_msgs/msg/Bool',
        ),
        description="Gymnasium's Reacher-v5 two-joint arm (sim_bridge/robots/reacher.py)",
    ),
}
