"""The analysis' fast CDR decoders agree with rosbags' deserialize_cdr (ROS2_JAZZY)."""

from __future__ import annotations

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from sim_bridge.analysis import cdr

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types
E = np.zeros(0)


def _hdr(sec, nsec, frame):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame
    )


FRAMES = ["", "a", "ab", "abc", "0:12", "12:345", "héllo wörld", "x" * 13]
ENDIAN = [True, False]


def _ser(m, ty, le):
    # a prefix keeps the message at a non-zero offset in the buffer, as inside a chunk
    return b"PAD" + bytes(TS.serialize_cdr(m, ty, little_endian=le))


@pytest.mark.parametrize("le", ENDIAN)
@pytest.mark.parametrize("frame", FRAMES)
def test_joint_state(frame, le):
    rng = np.random.default_rng(len(frame))
    for names, n in (([], 0), ([], 7), (["j0", "joint_1"], 3)):
        pos = rng.normal(size=n)
        m = T["sensor_msgs/msg/JointState"](
            header=_hdr(3, 999_999_999, frame), name=names, position=pos, velocity=pos[:1], effort=E
        )
        buf = _ser(m, "sensor_msgs/msg/JointState", le)
        stamp, fr, got = cdr.decode_joint_state(buf, 3, len(buf))
        assert stamp == 3_999_999_999 and fr == frame
        assert list(got) == list(pos)
        assert cdr.decode_header(buf, 3) == (stamp, frame)


@pytest.mark.parametrize("le", ENDIAN)
@pytest.mark.parametrize("frame", FRAMES[:5])
def test_joint_trajectory(frame, le):
    rng = np.random.default_rng(1)
    P = T["trajectory_msgs/msg/JointTrajectoryPoint"]
    D = T["builtin_interfaces/msg/Duration"]
    for h, a in ((0, 3), (1, 1), (5, 7)):
        acts = rng.uniform(-1, 1, size=(h, a))
        pts = [
            P(
                positions=acts[j],
                velocities=acts[j][:2],
                accelerations=E,
                effort=E[:0],
                time_from_start=D(sec=j, nanosec=7),
            )
            for j in range(h)
        ]
        m = T["trajectory_msgs/msg/JointTrajectory"](
            header=_hdr(-2, 5, frame), joint_names=[f"a{i}" for i in range(a)], points=pts
        )
        buf = _ser(m, "trajectory_msgs/msg/JointTrajectory", le)
        stamp, fr, nj, points = cdr.decode_joint_trajectory(buf, 3, len(buf))
        assert stamp == -2 * 10**9 + 5 and fr == frame and nj == a
        assert [list(p) for p in points] == [list(r) for r in acts]


@pytest.mark.parametrize("le", ENDIAN)
def test_diagnostic_array(le):
    KV, S = T["diagnostic_msgs/msg/KeyValue"], T["diagnostic_msgs/msg/DiagnosticStatus"]
    sts = [
        S(
            level=lvl,
            name=name,
            message=msg,
            hardware_id=hw,
            values=[KV(key=f"k{i}" * (i % 3 + 1), value="v" * i) for i in range(nv)],
        )
        for lvl, name, msg, hw, nv in (
            (0, "sim_bridge/step", "", "", 9),
            (2, "laser_policy_node", "rejected", "cpu0", 0),
            (1, "b", "wärn", "h", 3),
        )
    ]
    for frame in FRAMES[:4]:
        m = T["diagnostic_msgs/msg/DiagnosticArray"](header=_hdr(7, 8, frame), status=sts)
        buf = _ser(m, "diagnostic_msgs/msg/DiagnosticArray", le)
        stamp, got = cdr.decode_diagnostic_array(buf, 3, len(buf))
        assert stamp == 7_000_000_008
        assert got == [
            (s.level, s.name, s.message, s.hardware_id, {kv.key: kv.value for kv in s.values})
            for s in sts
        ]


@pytest.mark.parametrize("le", ENDIAN)
@pytest.mark.parametrize("frame", FRAMES)
def test_point_stamped_and_clock(frame, le):
    m = T["geometry_msgs/msg/PointStamped"](
        header=_hdr(1, 2, frame), point=T["geometry_msgs/msg/Point"](x=0.1, y=-2.5, z=3e-9)
    )
    buf = _ser(m, "geometry_msgs/msg/PointStamped", le)
    assert cdr.decode_point_stamped(buf, 3, len(buf)) == (1_000_000_002, frame, (0.1, -2.5, 3e-9))
    c = T["rosgraph_msgs/msg/Clock"](clock=T["builtin_interfaces/msg/Time"](sec=12, nanosec=34))
    buf = _ser(c, "rosgraph_msgs/msg/Clock", le)
    assert cdr.decode_clock(buf, 3, len(buf)) == 12_000_000_034


@pytest.mark.parametrize("le", ENDIAN)
@pytest.mark.parametrize("frame", FRAMES[:5])
def test_compressed_image(frame, le):
    for fmt, data in (("jpeg", b"\xff\xd8\xff" + bytes(range(256)) * 3), ("png", b""), ("", b"x")):
        m = T["sensor_msgs/msg/CompressedImage"](
            header=_hdr(4, 5, frame), format=fmt, data=np.frombuffer(data, dtype=np.uint8)
        )
        buf = _ser(m, "sensor_msgs/msg/CompressedImage", le)
        assert cdr.decode_compressed_image(buf, 3, len(buf)) == (4_000_000_005, frame, fmt, data)
