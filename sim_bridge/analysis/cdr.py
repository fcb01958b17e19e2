"""Fast CDR (XCDR1, little or big endian) decoders for the rollout topics' message types.

Only the fields the analysis uses are decoded; everything is read with ``struct.unpack_from``
straight from the buffer of the chunk.  ``tests/test_analysis_cdr.py`` checks every decoder
against ``rosbags``' ``deserialize_cdr`` (ROS2_JAZZY typestore).

Alignment in CDR is relative to the start of the body, i.e. 4 bytes after the start of the
serialized message (after the encapsulation header).
"""

from __future__ import annotations

import struct

__all__ = [
    "decode_header",
    "decode_joint_state",
    "decode_joint_trajectory",
    "decode_diagnostic_array",
    "decode_point_stamped",
    "decode_clock",
    "decode_compressed_image",
    "CdrError",
]


class CdrError(ValueError):
    pass


_LE = {
    "I": struct.Struct("<I").unpack_from,
    "iI": struct.Struct("<iI").unpack_from,
    "d": struct.Struct("<d").unpack_from,
    "ddd": struct.Struct("<ddd").unpack_from,
}
_BE = {
    "I": struct.Struct(">I").unpack_from,
    "iI": struct.Struct(">iI").unpack_from,
    "d": struct.Struct(">d").unpack_from,
    "ddd": struct.Struct(">ddd").unpack_from,
}
_DOUBLES_CACHE: dict[tuple[str, int], struct.Struct] = {}


def _fmt(buf, start: int):
    # encapsulation: 00 00 = CDR_BE, 00 01 = CDR_LE (and 00 03 PL_CDR_LE etc. not used by ROS)
    if buf[start] != 0 or buf[start + 1] > 3:
        raise CdrError("not a CDR message (encapsulation header)")
    kind = buf[start + 1]
    if kind & 1:
        return _LE, "<"
    return _BE, ">"


def _doubles(endian: str, n: int) -> struct.Struct:
    key = (endian, n)
    s = _DOUBLES_CACHE.get(key)
    if s is None:
        s = struct.Struct(f"{endian}{n}d")
        if len(_DOUBLES_CACHE) < 256:
            _DOUBLES_CACHE[key] = s
    return s


def _string(buf, o: int, base: int, u32) -> tuple[str, int]:
    o += (-(o - base)) & 3
    (n,) = u32(buf, o)
    o += 4
    if n == 0:
        return "", o
    s = bytes(buf[o : o + n - 1]).decode("utf-8", "replace")
    return s, o + n


def _within(o: int, end: int | None, what: str) -> None:
    """The fields read so far end inside the message (the buffer is the whole chunk: reading
    past ``end`` reads the next message, no error would say so)."""
    if end is not None and o > end:
        raise CdrError(f"{what} runs past the end of the message")


def _header(buf, o: int, base: int, f) -> tuple[int, str, int]:
    sec, nsec = f["iI"](buf, o)
    s, o = _string(buf, o + 8, base, f["I"])
    return sec * 1_000_000_000 + nsec, s, o


def _float64_seq(buf, o: int, base: int, f, endian: str) -> tuple[tuple, int]:
    o += (-(o - base)) & 3
    (n,) = f["I"](buf, o)
    o += 4
    if n == 0:
        return (), o
    o += (-(o - base)) & 7
    vals = _doubles(endian, n).unpack_from(buf, o)
    return vals, o + 8 * n


def _skip_float64_seq(buf, o: int, base: int, u32) -> int:
    o += (-(o - base)) & 3
    (n,) = u32(buf, o)
    o += 4
    if n:
        o += (-(o - base)) & 7
        o += 8 * n
    return o


def _string_seq(buf, o: int, base: int, u32) -> tuple[list[str], int]:
    o += (-(o - base)) & 3
    (n,) = u32(buf, o)
    o += 4
    out = []
    for _ in range(n):
        s, o = _string(buf, o, base, u32)
        out.append(s)
    return out, o


def decode_header(buf, start: int = 0, end: int | None = None) -> tuple[int, str]:
    """``(stamp_ns, frame_id)`` of any message that starts with ``std_msgs/Header``."""
    f, _ = _fmt(buf, start)
    base = start + 4
    stamp, frame, o = _header(buf, base, base, f)
    _within(o, end, "header")
    return stamp, frame


def decode_joint_state(buf, start: int = 0, end: int | None = None):
    """sensor_msgs/msg/JointState -> ``(stamp_ns, frame_id, position tuple)``."""
    f, e = _fmt(buf, start)
    base = start + 4
    stamp, frame, o = _header(buf, base, base, f)
    _names, o = _string_seq(buf, o, base, f["I"])
    pos, o = _float64_seq(buf, o, base, f, e)
    _within(o, end, "JointState")
    return stamp, frame, pos


def decode_joint_trajectory(buf, start: int = 0, end: int | None = None):
    """trajectory_msgs/msg/JointTrajectory -> ``(stamp_ns, frame_id, n_joints, [positions...])``
    with one tuple of positions per point."""
    f, e = _fmt(buf, start)
    u32 = f["I"]
    base = start + 4
    stamp, frame, o = _header(buf, base, base, f)
    names, o = _string_seq(buf, o, base, u32)
    o += (-(o - base)) & 3
    (npts,) = u32(buf, o)
    o += 4
    points = []
    for _ in range(npts):
        pos, o = _float64_seq(buf, o, base, f, e)
        o = _skip_float64_seq(buf, o, base, u32)  # velocities
        o = _skip_float64_seq(buf, o, base, u32)  # accelerations
        o = _skip_float64_seq(buf, o, base, u32)  # effort
        o += (-(o - base)) & 3
        o += 8  # time_from_start (int32 sec, uint32 nanosec)
        points.append(pos)
    _within(o, end, "JointTrajectory")
    return stamp, frame, len(names), points


def decode_diagnostic_array(buf, start: int = 0, end: int | None = None):
    """diagnostic_msgs/msg/DiagnosticArray -> ``(stamp_ns, [(level, name, message,
    hardware_id, {key: value}), ...])``."""
    f, _ = _fmt(buf, start)
    u32 = f["I"]
    base = start + 4
    sec, nsec = f["iI"](buf, base)
    # header.frame_id (skipped), then the status sequence; strings are inlined for speed
    (n,) = u32(buf, base + 8)
    o = base + 12 + n
    o += (-(o - base)) & 3
    (n,) = u32(buf, o)
    o += 4
    out = []
    for _ in range(n):
        level = buf[o]
        o += 1
        strs = []
        for _ in range(3):  # name, message, hardware_id
            o += (-(o - base)) & 3
            (ln,) = u32(buf, o)
            o += 4
            strs.append(buf[o : o + ln - 1].decode("utf-8", "replace") if ln else "")
            o += ln
        o += (-(o - base)) & 3
        (nv,) = u32(buf, o)
        o += 4
        values = {}
        for _ in range(nv):
            o += (-(o - base)) & 3
            (ln,) = u32(buf, o)
            o += 4
            k = buf[o : o + ln - 1].decode("utf-8", "replace") if ln else ""
            o += ln
            o += (-(o - base)) & 3
            (ln,) = u32(buf, o)
            o += 4
            values[k] = buf[o : o + ln - 1].decode("utf-8", "replace") if ln else ""
            o += ln
        out.append((level, strs[0], strs[1], strs[2], values))
    _within(o, end, "DiagnosticArray")
    return sec * 1_000_000_000 + nsec, out


def decode_point_stamped(buf, start: int = 0, end: int | None = None):
    """geometry_msgs/msg/PointStamped -> ``(stamp_ns, frame_id, (x, y, z))``."""
    f, _ = _fmt(buf, start)
    base = start + 4
    stamp, frame, o = _header(buf, base, base, f)
    o += (-(o - base)) & 7
    _within(o + 24, end, "PointStamped")
    return stamp, frame, f["ddd"](buf, o)


def decode_clock(buf, start: int = 0, end: int | None = None) -> int:
    """rosgraph_msgs/msg/Clock -> ``clock`` in ns."""
    f, _ = _fmt(buf, start)
    sec, nsec = f["iI"](buf, start + 4)
    return sec * 1_000_000_000 + nsec


def decode_compressed_image(buf, start: int = 0, end: int | None = None):
    """sensor_msgs/msg/CompressedImage -> ``(stamp_ns, frame_id, format, data bytes)``."""
    f, _ = _fmt(buf, start)
    base = start + 4
    stamp, frame, o = _header(buf, base, base, f)
    fmt, o = _string(buf, o, base, f["I"])
    o += (-(o - base)) & 3
    (n,) = f["I"](buf, o)
    o += 4
    if end is not None and o + n > end:
        raise CdrError("CompressedImage data runs past the message")
    return stamp, frame, fmt, bytes(buf[o : o + n])
