"""The topic contract of a run (docs/topics.md), defined once: default name -> (type, QoS).

The bridge, the policy node, the recorder, the bag writer's default ``offered_qos_profiles``
and the analysis all read it from here. Topic names are node parameters (and remappable);
these are the defaults and the names the analysis looks for in a bag.

An ``optional`` topic is published only when a node is asked to (the bridge's camera): a bag
without it is complete, and the analysis does not warn that it is missing.
"""

from __future__ import annotations

from typing import NamedTuple

from laser_ros.comm.qos import BEST_EFFORT, QoSProfile, TRANSIENT_LOCAL


class Topic(NamedTuple):
    type_name: str
    qos: QoSProfile
    optional: bool = False


OBSERVATION = "/laser/observation"
ACTION_CHUNK = "/laser/action_chunk"
STEP = "/sim/step"
EFFECTOR = "/sim/effector"
EPISODE = "/sim/episode"
CLOCK = "/clock"
DIAGNOSTICS = "/diagnostics"
CAMERA = "/sim/camera/image/compressed"

TOPICS: dict[str, Topic] = {
    OBSERVATION: Topic("sensor_msgs/msg/JointState", QoSProfile(depth=10)),
    # transient-local, so a recorder that discovers a (re)started policy node later than the
    # bridge does still gets the chunks sent in between; the bridge reads it volatile
    # (BRIDGE_CHUNK_QOS): it acts only on chunks that answer its own observations
    ACTION_CHUNK: Topic(
        "trajectory_msgs/msg/JointTrajectory", QoSProfile(depth=100, durability=TRANSIENT_LOCAL)
    ),
    STEP: Topic("diagnostic_msgs/msg/DiagnosticArray", QoSProfile(depth=100)),
    EFFECTOR: Topic("geometry_msgs/msg/PointStamped", QoSProfile(depth=100)),
    EPISODE: Topic(
        "diagnostic_msgs/msg/DiagnosticArray", QoSProfile(depth=100, durability=TRANSIENT_LOCAL)
    ),
    CLOCK: Topic("rosgraph_msgs/msg/Clock", QoSProfile(depth=1, reliability=BEST_EFFORT)),
    DIAGNOSTICS: Topic("diagnostic_msgs/msg/DiagnosticArray", QoSProfile(depth=10)),
    # only with the bridge's camera:=true; reliable, so a recorded video has no gaps
    CAMERA: Topic("sensor_msgs/msg/CompressedImage", QoSProfile(depth=10), optional=True),
}

# transient-local topics whose history is state a late reader wants (the summaries of finished
# episodes); the other transient-local topic (ACTION_CHUNK) is so only to ride out discovery
# delays: a reader that starts late has no use for its history (the recorder drops it, the
# Foxglove bridge reads it volatile)
LATCHED_TOPICS: frozenset[str] = frozenset({EPISODE})

# the bridge's reader of ACTION_CHUNK: volatile, so no chunk sent before it matched (a
# running policy node's history, answers to another bridge's observations) reaches it
BRIDGE_CHUNK_QOS = QoSProfile(depth=10)

TOPIC_TYPES: dict[str, str] = {name: t.type_name for name, t in TOPICS.items()}
OPTIONAL_TOPICS: frozenset[str] = frozenset(name for name, t in TOPICS.items() if t.optional)
