"""Reading a bag back in the tests: every message through rosbags, the independent reader."""

from __future__ import annotations

from pathlib import Path


def read_bag(bag: Path) -> list[tuple[str, int, int, object]]:
    """(topic, log_time, message) for every message of a bag, read with rosbags."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out = []
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as r:
        for c, t, raw in r.messages():
            out.append((c.topic, t, r.deserialize(raw, c.msgtype)))
    return out
