"""The rosbag2 MCAP format every bag of the project follows: its constants, each channel's
schema (rosbags' ROS2_JAZZY typestore), type hash (RIHS01) and offered-QoS YAML.
"""

from __future__ import annotations

from typing import Any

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


def rosbag2_metadata(
    mcap_name: str,
    topics: list[tuple[str, str, str, str, int]],
    message_count: int,
    t_min: int | None,
    t_max: int | None,
    custom_data: dict[str, str] | None = None,
) -> dict[str, Any]:
    """``metadata.yaml``'s document (rosbag2 Jazzy, version 9) for one MCAP file: ``topics`` as
    ``(name, type, offered QoS YAML, type hash, message count)``, times in ns (None: empty)."""
    import yaml

    start = t_min or 0
    duration = (t_max - t_min) if t_min is not None and t_max is not None else 0
    entries = []
    for name, type_name, qos_yaml, type_hash, count in topics:
        try:
            qos = yaml.safe_load(qos_yaml) if qos_yaml else []
        except yaml.YAMLError:
            qos = qos_yaml
        entries.append(
            {
                "topic_metadata": {
                    "name": name,
                    "type": type_name,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": qos if qos is not None else [],
                    "type_description_hash": type_hash,
                },
                "message_count": count,
            }
        )
    return {
        "rosbag2_bagfile_information": {
            "version": ROSBAG2_VERSION,
            "storage_identifier": "mcap",
            "relative_file_paths": [mcap_name],
            "duration": {"nanoseconds": int(duration)},
            "starting_time": {"nanoseconds_since_epoch": int(start)},
            "message_count": int(message_count),
            "topics_with_message_count": entries,
            "compression_format": "",
            "compression_mode": "",
            "files": [
                {
                    "path": mcap_name,
                    "starting_time": {"nanoseconds_since_epoch": int(start)},
                    "duration": {"nanoseconds": int(duration)},
                    "message_count": int(message_count),
                }
            ],
            "custom_data": dict(custom_data or {}) or None,
            "ros_distro": ROS_DISTRO,
        }
    }
