"""A real writer process killed with SIGKILL loses at most the documented bound; SIGTERM with
close_on_signals gives a complete bag.

The child writes messages whose payload carries their index and, after each write() returns,
publishes (count, monotonic time of that return) in a shared mmap, so the parent knows exactly
what the writer had been handed when it was killed.
"""

from __future__ import annotations

import mmap
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader as Rosbag2Reader
from rosbags.typesys import Stores, get_typestore

from sim_bridge.bag import bag_info, recover

pytestmark = [pytest.mark.ros]

REPO = Path(__file__).resolve().parents[1]
TS = get_typestore(Stores.ROS2_JAZZY)
MAXN = 400_000

CHILD = r"""
import mmap, os, struct, sys, time
from sim_bridge.bag import BagWriter
from rosbags.typesys import Stores, get_typestore
ts = get_typestore(Stores.ROS2_JAZZY)
String = ts.types["std_msgs/msg/String"]
bag, shm, mode, chunk, every_n, every_s, period = sys.argv[1:8]
chunk, every_n, every_s, period = int(chunk), int(every_n), float(every_s), float(period)
fd = os.open(shm, os.O_RDWR)
mm = mmap.mmap(fd, 0)
w = BagWriter(bag, chunk_size=chunk, flush_every_n=every_n, flush_every_s=every_s)
if mode == "term":
    w.close_on_signals()
w.add_topic("/chatter", "std_msgs/msg/String")
pad = "x" * 64
struct.pack_into("<q", mm, 8, -1)  # ready
i = 0
while True:
    data = bytes(ts.serialize_cdr(String(data=f"{i:08d}{pad}"), "std_msgs/msg/String"))
    w.write("/chatter", data, time.time_ns())
    i += 1
    struct.pack_into("<q", mm, 16 + 8 * i, time.monotonic_ns())
    struct.pack_into("<q", mm, 0, i)
    if period:
        time.sleep(period)
"""


def _spawn(tmp_path, mode, chunk, every_n, every_s, period):
    shm = tmp_path / "shm"
    shm.write_bytes(b"\0" * (16 + 8 * (MAXN + 2)))
    fd = os.open(shm, os.O_RDWR)
    mm = mmap.mmap(fd, 0)
    os.close(fd)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen(
        [
            sys.executable,
            "-c",
            CHILD,
            str(tmp_path / "bag"),
            str(shm),
            mode,
            str(chunk),
            str(every_n),
            str(every_s),
            str(period),
        ],
        env=env,
    )
    deadline = time.monotonic() + 60
    while struct.unpack_from("<q", mm, 8)[0] != -1:
        assert p.poll() is None, "writer died"
        assert time.monotonic() < deadline
        time.sleep(0.01)
    return p, mm


def _wait_count(p, mm, n, timeout=60):
    deadline = time.monotonic() + timeout
    while struct.unpack_from("<q", mm, 0)[0] < n:
        assert p.poll() is None and time.monotonic() < deadline
        time.sleep(0.005)


def _recovered_indices(bag_dir):
    with AnyReader([Path(bag_dir)], default_typestore=TS) as r:
        return [int(r.deserialize(raw, c.msgtype).data[:8]) for c, _, raw in r.messages()]


def _msg_record_bytes():
    data = bytes(
        TS.serialize_cdr(TS.types["std_msgs/msg/String"](data="0" * 72), "std_msgs/msg/String")
    )
    return 31 + len(data)


@pytest.mark.parametrize("chunk,every_n", [(1 << 30, 250), (8 * 1024, 1 << 30)])
def test_sigkill_loses_at_most_open_chunk_by_count_and_size(tmp_path, chunk, every_n):
    """Fast loop: the message-count bound (flush_every_n) or the byte bound (chunk_size)."""
    p, mm = _spawn(tmp_path, "kill", chunk, every_n, 3600.0, 0.0)
    _wait_count(p, mm, 3137)
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    written = struct.unpack_from("<q", mm, 0)[0]  # writes that had returned
    info = bag_info(tmp_path / "bag")
    assert not info["complete"]
    meta = (tmp_path / "bag" / "metadata.yaml").read_text()
    assert "storage_identifier: mcap" in meta  # a killed bag directory is recognisable
    rep = recover(tmp_path / "bag", tmp_path / "rec")
    idx = _recovered_indices(tmp_path / "rec")
    assert idx == list(range(len(idx)))  # a prefix, no holes, no duplicates
    assert rep.total == len(idx)
    lost = written - len(idx)
    assert -1 <= lost  # the write in progress may have completed its chunk
    bound_n = every_n
    bound_bytes = chunk + _msg_record_bytes()
    assert lost <= bound_n
    assert lost * _msg_record_bytes() <= bound_bytes
    print(
        f"SIGKILL (chunk={chunk}, flush_every_n={every_n}): written {written}, "
        f"recovered {len(idx)}, lost {lost}"
    )


def test_sigkill_time_bound(tmp_path):
    """Slow writer (200 msg/s) and no count/size trigger: only messages of the last
    flush_every_s (x1.1 + one write) can be lost, even with no write after them."""
    every_s = 0.2
    p, mm = _spawn(tmp_path, "kill", 1 << 30, 1 << 30, every_s, 0.005)
    _wait_count(p, mm, 150)
    t_kill = time.monotonic_ns()
    os.kill(p.pid, signal.SIGKILL)
    p.wait(10)
    written = struct.unpack_from("<q", mm, 0)[0]
    done_at = [struct.unpack_from("<q", mm, 16 + 8 * (i + 1))[0] for i in range(written)]
    recover(tmp_path / "bag", tmp_path / "rec")
    idx = _recovered_indices(tmp_path / "rec")
    assert idx == list(range(len(idx)))
    lost = list(range(len(idx), written))
    ages = [(t_kill - done_at[i]) / 1e9 for i in lost]
    slack = 0.3  # scheduling of the flusher thread on a loaded CI machine
    assert all(a <= every_s * 1.1 + slack for a in ages), ages
    # and the bound is not vacuous: something older than flush_every_s was on disk
    assert len(idx) > 0
    print(
        f"SIGKILL time bound: written {written}, recovered {len(idx)}, lost {len(lost)}, "
        f"oldest lost {max(ages, default=0.0):.3f} s (bound {every_s * 1.1:.2f} s)"
    )


def test_sigterm_with_close_on_signals_gives_complete_bag(tmp_path):
    p, mm = _spawn(tmp_path, "term", 16 * 1024, 500, 0.5, 0.0)
    _wait_count(p, mm, 2000)
    os.kill(p.pid, signal.SIGTERM)
    rc = p.wait(30)
    assert rc == 128 + signal.SIGTERM
    written = struct.unpack_from("<q", mm, 0)[0]
    info = bag_info(tmp_path / "bag")
    assert info["complete"]
    with Rosbag2Reader(tmp_path / "bag") as r:  # seeking reader: needs footer + summary
        n = r.message_count
        assert n == sum(1 for _ in r.messages())
    # every returned write is in; at most the one interrupted write is extra
    assert written <= n <= written + 1
    idx = _recovered_indices(tmp_path / "bag")
    assert idx == list(range(n))
