"""The rosbag2 MCAP format every bag of the project follows: its constants, each channel's
schema (rosbags' ROS2_JAZZY typestore), type hash (RIHS01) and offered-QoS YAML.
"""

from __future__ import annotations

ROS_DISTRO = "jazzy"
ROSBAG2_VERSION = 9
MCAP_PROFILE = "ros2"
MCAP_MAGIC = b"\x89MCAP0\r\n"  # the first and last 8 bytes of every MCAP file


def qos_profile_yaml(
    *,
    reliability: str = "reliable",
    durability: str = "volatile",
    history: str = "keep_last",
    depth: int = 10,
) -> str:
    """One offered QoS profile as the YAML list rosbag2 (Jazzy, metadata v9) stores."""
    from laser_ros.comm.qos import QoSProfile, offered_qos_profiles_yaml

    return offered_qos_profiles_yaml(
        [
            QoSProfile(
                depth=int(depth), reliability=reliability, durability=durability, history=history
            )
        ]
    )


def default_qos_yaml(topic: str) -> str:
    """The offered QoS of ``topic`` according to docs/topics.md (reliable keep-last 10 else)."""
    from laser_ros.topics import TOPICS

    from laser_ros.comm.qos import QoSProfile, offered_qos_profiles_yaml

    t = TOPICS.get(topic)
    return offered_qos_profiles_yaml([t.qos if t is not None else QoSProfile()])


_TYPESTORE = None


def typestore():
    """rosbags' ROS2_JAZZY typestore, built once: the schemas and type hashes of every bag."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def type_hash(type_name: str) -> str:
    """The RIHS01 hash of ``type_name`` ("" for a type the typestore does not know)."""
    try:
        return typestore().hash_rihs01(type_name)
    except Exception:  # noqa: BLE001 - unknown type or a rosbags without hashing: leave it empty
        return ""


def normalise_type(type_name: str) -> str:
    """``pkg/Type`` -> ``pkg/msg/Type`` (the full name the typestore and rosbag2 use)."""
    parts = type_name.split("/")
    if len(parts) == 2:  # pkg/Type -> pkg/msg/Type
        return f"{parts[0]}/msg/{parts[1]}"
    return type_name
