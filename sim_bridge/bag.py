"""Crash-safe rosbag2 (MCAP storage) writer, recovery and a small ``laser-bag`` CLI.

The recorder node hands :class:`BagWriter` the raw CDR bytes it receives from DDS; the
writer produces a rosbag2 directory that ``ros2 bag info/play``, ``rosbags`` and the MCAP
tools read::

    <bag_dir>/metadata.yaml          rosbag2 version 9, storage_identifier mcap
    <bag_dir>/<name>_0.mcap          profile ros2, chunked, indexed, summary + footer

MCAP conventions (docs/ros.md, "MCAP bags"): profile ``ros2``;
schema encoding ``ros2msg``, name ``pkg/msg/Type``, data = ``generate_msgdef(type,
ros_version=2)`` of the ROS2_JAZZY typestore; channel message encoding ``cdr`` with channel
metadata ``offered_qos_profiles`` (YAML) and ``topic_type_hash`` (RIHS01).

Crash safety -- what a SIGKILL (or any crash of the writing process) can lose
------------------------------------------------------------------------------
The file is written through an *unbuffered* descriptor: a record that the writer emits is
in the kernel's page cache as soon as the ``write(2)`` returns, and a killed process does
not take it along.  The only data held in process memory is the **open chunk**.  The open
chunk is closed and written out (``flush()``) as soon as ANY of these holds:

* its message records add up to ``chunk_size`` bytes or more  (checked on every ``write()``);
* it holds ``flush_every_n`` messages                         (checked on every ``write()``);
* its oldest message is ``flush_every_s`` seconds old (checked on every ``write()`` and by a
  background flusher thread that wakes every ``flush_every_s / 10``, so a topic that goes
  quiet does not leave its last messages in memory).

Hence, **a SIGKILL loses at most the messages of the open chunk: fewer than**
``flush_every_n`` **messages, together fewer than** ``chunk_size`` **bytes of records, all of
whose write() returned less than** ``1.1 * flush_every_s`` **seconds before the kill** (plus
the time the flusher may wait for the lock: one write or one chunk write), **plus the one
message whose write() was in progress.**  Defaults: 64 KiB, 1000 messages, 0.5 s.
Everything older is a sequence of complete chunks that a streaming reader recovers
(:func:`recover`).  Losing power is a different matter: the page cache is then lost too;
``fsync=True`` fsyncs the file after every periodic flush, and ``close()`` always fsyncs the
MCAP file, ``metadata.yaml`` and the directory.  ``tests/test_bag_crash.py`` measures the
bound with a real writer process killed by ``os.kill(pid, SIGKILL)``.

A killed bag directory is still recognisable: ``metadata.yaml`` is written when the bag is
opened (zero counts) and rewritten whenever a topic is added and at close.  A killed bag
has no MCAP footer/summary; seeking readers (rosbags, ``mcap`` ``SeekingReader``) refuse
it, streaming readers read it up to the last complete chunk, and ``laser-bag recover``
rewrites it into a valid indexed bag.

Disk full -- a full disk never leaves a corrupt bag
---------------------------------------------------
Before a message joins the open chunk, the writer makes sure the disk holds the blocks for
everything still to be written: the open chunk with it, its message indexes, and the summary,
footer and ``metadata.yaml`` of a close (``fallocate(FALLOC_FL_KEEP_SIZE)`` beyond the end of
the file: the file does not grow, the blocks are its own). When the disk cannot give them
(ENOSPC, a quota), the message is refused (counted in ``dropped``), the bag is closed at once
into the space already held -- complete, indexed, every message before the refused one in it --
and ``write()`` raises :class:`BagWriteError` (``complete=True``), as every later call does.
Where ``fallocate`` is not supported, or a write fails anyway (EFBIG: a file-size limit), the
file is cut back to the end of its last complete chunk and closed without a footer
(``complete=False``): streaming readers and ``laser-bag recover`` read every chunk before it.
``tests/faults/test_recorder_disk_full.py`` fills a 2 MiB tmpfs and a file-size rlimit.

SIGTERM: :meth:`BagWriter.close_on_signals` installs handlers that close the bag (footer,
summary, metadata.yaml, fsync) and exit; a signal arriving in the middle of a ``write()`` in
the main thread is deferred until that ``write()`` has finished.
"""

from __future__ import annotations

import argparse
import ctypes
import errno
import io
import json
import os
import signal
import struct
import sys
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import yaml
from mcap.records import Channel, Footer, Header, Message, Schema
from mcap.stream_reader import ReadDataStream
from mcap.writer import CompressionType, Writer

__all__ = [
    "BagWriteError",
    "BagWriter",
    "RecoveryReport",
    "recover",
    "bag_info",
    "qos_profile_yaml",
    "default_qos_yaml",
    "resolve_bag_files",
    "missing_bag_files",
    "DamagedChunk",
    "read_index",
    "main",
]

ROS_DISTRO = "jazzy"
ROSBAG2_VERSION = 9
MCAP_PROFILE = "ros2"
_MAGIC = b"\x89MCAP0\r\n"

def qos_profile_yaml(
    *,
    reliability: str = "reliable",
    durability: str = "volatile",
    history: str = "keep_last",
    depth: int = 10,
) -> str:
    """One offered QoS profile as the YAML list rosbag2 (Jazzy, metadata v9) stores."""
    from laser_ros.comm.qos import QoSProfile, offered_qos_profiles_yaml

    return offered_qos_profiles_yaml([QoSProfile(depth=int(depth), reliability=reliability,
                                                 durability=durability, history=history)])


def default_qos_yaml(topic: str) -> str:
    """The offered QoS of ``topic`` according to docs/topics.md (reliable keep-last 10 else)."""
    from laser_ros.topics import TOPICS

    from laser_ros.comm.qos import QoSProfile, offered_qos_profiles_yaml

    t = TOPICS.get(topic)
    return offered_qos_profiles_yaml([t.qos if t is not None else QoSProfile()])


_TYPESTORE = None


def _typestore():
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def _type_hash(type_name: str) -> str:
    try:
        return _typestore().hash_rihs01(type_name)
    except Exception:  # unknown type or a rosbags without hashing: leave it empty
        return ""


class BagWriteError(OSError):
    """Writing the bag failed (disk full, file-size limit, I/O error); the bag is closed.

    ``complete``: closed with its summary and footer (every message written before the failure is
    in it); False: cut back to its last complete chunk, without a footer (``laser-bag recover``).
    The message is one line."""

    def __init__(self, err: OSError, path: Path, *, complete: bool, messages: int, dropped: int,
                 lost: int = 0):
        self.what = os.strerror(err.errno) if err.errno else str(err)
        super().__init__(err.errno, self.what)
        self.complete = complete
        self.messages = messages  # in the bag
        self.lost = lost          # accepted, then lost with the chunk whose write failed
        self.dropped = dropped    # refused (kept up to date: every write() after adds one)
        self.path = path

    def __str__(self) -> str:
        if self.complete:
            return (f"{self.what} writing {self.path}: stopped; the bag is closed and "
                    f"complete with {self.messages} messages ({self.dropped} refused after it "
                    f"filled up)")
        return (f"{self.what} writing {self.path}: stopped; the bag ends with its last "
                f"complete chunk ({self.messages} messages; {self.lost} lost with the chunk being "
                f"written, {self.dropped} refused after), without an index: `laser-bag recover "
                f"{self.path} --out DIR` (on a disk with space) rewrites it")


def _load_fallocate():
    try:
        fn = ctypes.CDLL(None, use_errno=True).fallocate
    except (OSError, AttributeError):  # not Linux/glibc: no reserve, the cut-back path only
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int64, ctypes.c_int64]
    fn.restype = ctypes.c_int
    return fn


_FALLOCATE = _load_fallocate()
_FALLOC_FL_KEEP_SIZE = 0x01
_FALLOC_FL_PUNCH_HOLE = 0x02


class _UnbufferedFile:
    """Write-only file whose every ``write`` goes straight to the kernel.

    Deliberately not an ``io.RawIOBase``: mcap's Writer would wrap that in a BufferedWriter,
    which is exactly the process-side buffer a SIGKILL loses.

    ``reserve(n)`` makes the disk hold blocks for the next ``n`` bytes (beyond the end of the
    file, which does not grow), so that writing them cannot fail for want of space.
    """

    def __init__(self, path: Path):
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._pos = 0
        self._reserved_to = 0  # [0, _reserved_to) has blocks
        self.can_reserve = _FALLOCATE is not None

    def reserve(self, nbytes: int, slack: int = 0) -> None:
        """Blocks for ``[pos, pos + nbytes)`` (and ``slack`` bytes more where the disk has them);
        OSError (ENOSPC, EDQUOT, ...) when it has not. A file system without ``fallocate``
        turns the reserve off (``can_reserve`` False)."""
        end = self._pos + int(nbytes)
        if not self.can_reserve or end <= self._reserved_to:
            return
        err = 0
        for length in ((end - self._pos + int(slack), end - self._pos) if slack else (end - self._pos,)):
            if _FALLOCATE(self._fd, _FALLOC_FL_KEEP_SIZE, self._pos, length) == 0:
                self._reserved_to = self._pos + length
                return
            err = ctypes.get_errno()
            if err in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL, errno.ENODEV):
                self.can_reserve = False
                return
        raise OSError(err, os.strerror(err), str(self.path))

    def release(self) -> None:
        """Give the blocks reserved beyond the end of the file back to the disk."""
        if self.can_reserve and self._fd >= 0 and self._reserved_to > self._pos:
            # tmpfs, xfs: a hole punched beyond the end; ext4 ignores that but frees the blocks
            # past the end on a truncate to the same size
            _FALLOCATE(self._fd, _FALLOC_FL_PUNCH_HOLE | _FALLOC_FL_KEEP_SIZE, self._pos,
                       self._reserved_to - self._pos)
            try:
                os.ftruncate(self._fd, self._pos)
            except OSError:
                pass
        self._reserved_to = self._pos

    def truncate(self, size: int) -> None:
        """Cut the file back to ``size`` bytes (a record boundary) and continue from there."""
        os.ftruncate(self._fd, size)
        os.lseek(self._fd, size, os.SEEK_SET)
        self._pos = size
        self._reserved_to = min(self._reserved_to, size)

    def write(self, data) -> int:
        mv = memoryview(data).cast("B")
        total = len(mv)
        while mv:
            n = os.write(self._fd, mv)
            mv = mv[n:]
        self._pos += total
        return total

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:  # nothing is buffered here
        return None

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write_text(path: Path, text: str, *, fsync: bool = True) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
    except OSError:  # e.g. a full disk: the previous file stays, no half-written temporary
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    os.replace(tmp, path)
    if fsync:
        _fsync_dir(path.parent)


@dataclass
class _Topic:
    topic: str
    type_name: str
    channel_id: int
    qos_yaml: str
    type_hash: str
    count: int = 0


_COMPRESSION = {
    None: CompressionType.NONE,
    "": CompressionType.NONE,
    "none": CompressionType.NONE,
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
}


class BagWriter:
    """Crash-safe rosbag2 MCAP writer (thread-safe; see the module doc for the loss bound).

    ``BagWriter(bag_dir)`` creates ``bag_dir`` (it must not hold a bag already unless
    ``overwrite=True``), writes ``metadata.yaml`` with zero counts and starts
    ``<bag_dir.name>_0.mcap``.  Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        bag_dir: str | os.PathLike,
        *,
        chunk_size: int = 64 * 1024,
        flush_every_s: float = 0.5,
        flush_every_n: int = 1000,
        compression: str | None = None,
        fsync: bool = False,
        overwrite: bool = False,
        custom_data: dict[str, str] | None = None,
        background_flush: bool = True,
    ):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be None, 'zstd' or 'lz4', not {compression!r}")
        if chunk_size <= 0 or flush_every_n <= 0 or flush_every_s <= 0:
            raise ValueError("chunk_size, flush_every_n and flush_every_s must be positive")
        self.path = Path(bag_dir)
        self.chunk_size = int(chunk_size)
        self.flush_every_s = float(flush_every_s)
        self.flush_every_n = int(flush_every_n)
        self.compression = None if compression in (None, "", "none") else compression
        self.fsync_on_flush = bool(fsync)
        self.custom_data = dict(custom_data or {})

        self.path.mkdir(parents=True, exist_ok=True)
        self.mcap_name = f"{self.path.name}_0.mcap"
        self.mcap_path = self.path / self.mcap_name
        self.metadata_path = self.path / "metadata.yaml"
        existing = [p for p in self.path.iterdir()
                    if p.suffix == ".mcap" or p.name == "metadata.yaml"]
        if existing:
            if not overwrite:
                raise FileExistsError(f"{self.path} already holds a bag ({existing[0].name})")
            for p in existing:
                p.unlink()

        self._lock = threading.RLock()
        self._file = _UnbufferedFile(self.mcap_path)
        # chunk_size is enforced here (exactly), not by mcap's Writer: it never closes a chunk
        # on its own, so this class always knows what is still in memory.
        self._mw = Writer(
            self._file,  # type: ignore[arg-type]
            chunk_size=1 << 62,
            compression=_COMPRESSION[compression],
        )
        self._mw.start(profile=MCAP_PROFILE, library="laser-ros sim_bridge.bag")
        self._topics: dict[str, _Topic] = {}
        self._by_channel: dict[int, _Topic] = {}
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._seq: dict[int, int] = {}
        self.message_count = 0
        self._t_min: int | None = None
        self._t_max: int | None = None
        # the open chunk (what a SIGKILL would lose)
        self._open_msgs = 0
        self._open_bytes = 0
        self._open_since = 0.0  # monotonic time of the open chunk's first message
        self.flush_count = 0
        self.closed = False
        # a failed write (disk full): the bag was closed by it; later writes raise it again
        self.error: BagWriteError | None = None
        self.dropped = 0  # messages refused after the disk filled up
        self.metadata_error: OSError | None = None
        self.lost = 0     # accepted, then lost with a chunk whose write failed (cut-back)
        # what the reserve must cover besides the open chunk (see _reserve_needed)
        self._summary_bytes = 0   # schema and channel records: repeated in the summary
        self._open_meta = 0       # schema and channel records in the open chunk
        self._metadata_bytes = 1024
        # the end of the last complete chunk, and the counts there (for a cut-back)
        self._good_end = self._file.tell()
        self._good: tuple[int, dict[int, int], int | None, int | None] = (0, {}, None, None)
        self._tls = threading.local()  # .busy: this thread is inside write/flush/add_topic
        self._pending_signal: int | None = None
        self._pending_close = False
        self._write_metadata(fsync=True)

        self._stop = threading.Event()
        self._flusher: threading.Thread | None = None
        if background_flush:
            self._flusher = threading.Thread(
                target=self._flush_loop, name=f"BagWriter-flush({self.path.name})", daemon=True
            )
            self._flusher.start()

    # ------------------------------------------------------------------ topics
    def add_topic(self, topic: str, type_name: str, qos_profiles_yaml: str | None = None) -> int:
        """Register ``topic`` of ROS type ``type_name`` (``pkg/msg/Type``); returns the channel id.

        The schema is the ROS2_JAZZY typestore's ``generate_msgdef(type_name, ros_version=2)``.
        ``qos_profiles_yaml`` is the publisher's offered QoS as rosbag2 YAML (a list of
        profiles); ``None`` uses the docs/topics.md QoS of the topic.  Adding a topic again
        with the same type returns the existing id.
        """
        type_name = _normalise_type(type_name)
        with self._lock:
            self._check_open()
            old = self._topics.get(topic)
            if old is not None:
                if old.type_name != type_name:
                    raise ValueError(
                        f"{topic} was added as {old.type_name}, cannot add it as {type_name}"
                    )
                return old.channel_id
            msgdef, _ = _typestore().generate_msgdef(type_name, ros_version=2)
            qos = qos_profiles_yaml if qos_profiles_yaml is not None else default_qos_yaml(topic)
            thash = _type_hash(type_name)
            meta = {"offered_qos_profiles": qos}
            if thash:
                meta["topic_type_hash"] = thash
            self._tls.busy = True
            try:
                if self._file.can_reserve:  # the new schema and channel records, twice
                    try:
                        self._file.reserve(self._reserve_needed(2 * (len(msgdef) + len(qos)) + 512),
                                           slack=self.chunk_size)
                    except OSError as e:
                        self._fail_locked(e)
                cid = self._add_channel_raw(topic, type_name, "ros2msg", msgdef.encode(), meta)
                self._register(topic, type_name, cid, qos, thash)
                try:
                    self._write_metadata(fsync=False)
                except OSError:  # a full disk: close() writes it again (its space is reserved)
                    pass
            finally:
                self._tls.busy = False
        self._after_deferred()
        return cid

    def _add_channel_raw(
        self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
        metadata: dict[str, str], message_encoding: str = "cdr",
    ) -> int:
        key = (schema_name, schema_encoding, bytes(schema_data))
        sid = self._schemas.get(key)
        n = 0
        if sid is None:
            sid = self._mw.register_schema(schema_name, schema_encoding, bytes(schema_data))
            self._schemas[key] = sid
            n += 32 + len(schema_name) + len(schema_encoding) + len(schema_data)
        n += 48 + len(topic) + len(message_encoding) + sum(
            8 + len(k) + len(v) for k, v in metadata.items())
        # the records go into the open chunk now and into the summary at close
        self._summary_bytes += n
        self._open_meta += n
        return self._mw.register_channel(topic, message_encoding, sid, dict(metadata))

    def _register(self, topic: str, type_name: str, cid: int, qos: str, thash: str) -> None:
        t = _Topic(topic, type_name, cid, qos, thash)
        self._topics.setdefault(topic, t)
        self._by_channel[cid] = t
        self._seq[cid] = 0

    @property
    def topics(self) -> dict[str, str]:
        """topic -> type name of the registered topics."""
        return {t: v.type_name for t, v in self._topics.items()}

    @property
    def counts(self) -> dict[str, int]:
        """topic -> number of messages written so far."""
        out: dict[str, int] = {}
        for t in self._by_channel.values():
            out[t.topic] = out.get(t.topic, 0) + t.count
        return out

    # ------------------------------------------------------------------ writing
    def write(
        self,
        topic: str | int,
        cdr_bytes: bytes | bytearray | memoryview,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        *,
        sequence: int | None = None,
    ) -> None:
        """Append one serialized (CDR) message.  ``topic`` may also be the channel id.

        ``log_time_ns`` is the recorder's receive time, ``publish_time_ns`` the sender's
        time (defaults to ``log_time_ns``); ``sequence`` defaults to a per-channel counter.
        """
        tls = self._tls
        tls.busy = True
        try:
            with self._lock:
                self._check_open()
                if isinstance(topic, int):
                    t = self._by_channel[topic]
                else:
                    try:
                        t = self._topics[topic]
                    except KeyError:
                        raise KeyError(
                            f"topic {topic!r} was not added (call add_topic first)") from None
                cid = t.channel_id
                log_time_ns = int(log_time_ns)
                data = bytes(cdr_bytes)
                if self._file.can_reserve:
                    try:  # the disk space of this message, its chunk and a close, or refuse it
                        self._file.reserve(self._reserve_needed(31 + len(data)),
                                           slack=self.chunk_size)
                    except OSError as e:
                        self.dropped += 1
                        self._fail_locked(e)
                if sequence is None:
                    sequence = self._seq[cid]
                    self._seq[cid] = sequence + 1
                self._mw.add_message(
                    cid, log_time_ns, data,
                    log_time_ns if publish_time_ns is None else int(publish_time_ns),
                    sequence & 0xFFFFFFFF,
                )
                t.count += 1
                self.message_count += 1
                if self._t_min is None or log_time_ns < self._t_min:
                    self._t_min = log_time_ns
                if self._t_max is None or log_time_ns > self._t_max:
                    self._t_max = log_time_ns
                now = time.monotonic()
                if self._open_msgs == 0:
                    self._open_since = now
                self._open_msgs += 1
                self._open_bytes += 31 + len(data)  # message record size in the chunk
                if (
                    self._open_bytes >= self.chunk_size
                    or self._open_msgs >= self.flush_every_n
                    or now - self._open_since >= self.flush_every_s
                ):
                    self._flush_locked()
        finally:
            tls.busy = False
        if self._pending_close or self._pending_signal is not None:
            self._after_deferred()

    def _after_deferred(self) -> None:
        if threading.get_ident() != threading.main_thread().ident:
            return
        if self._pending_signal is not None:
            self._exit_on_signal(self._pending_signal)
        elif self._pending_close:
            self._pending_close = False
            self.close()

    def flush(self, fsync: bool | None = None) -> None:
        """Close the open chunk and write it out (to the kernel; ``fsync=True`` also to disk)."""
        with self._lock:
            if self.closed:
                return
            self._tls.busy = True
            try:
                self._flush_locked(fsync=fsync)
            finally:
                self._tls.busy = False
        self._after_deferred()

    def _flush_locked(self, fsync: bool | None = None) -> None:
        if self._open_msgs:
            try:
                self._mw.flush()
            except OSError as e:  # no reserve here, or an error it cannot prevent (EFBIG, EIO)
                self._fail_locked(e)
            self.flush_count += 1
            self._good_end = self._file.tell()
            self._good = (self.message_count, {c: t.count for c, t in self._by_channel.items()},
                          self._t_min, self._t_max)
        self._open_msgs = 0
        self._open_bytes = 0
        self._open_meta = 0
        if self.fsync_on_flush if fsync is None else fsync:
            self._file.fsync()

    def _reserve_needed(self, message_bytes: int) -> int:
        """Bytes still to be written, with one more message of ``message_bytes``, by closing the
        bag: the open chunk (records, message indexes), the summary (schemas, channels, one chunk
        index per chunk, statistics, the rosbag2 metadata record), the footer, and the blocks of
        ``metadata.yaml`` (written once the reserve is given back). Generous by design: tests
        check it against what a close writes."""
        n_ch = len(self._by_channel) + 1
        chunk = 128 + self._open_bytes + message_bytes + self._open_meta
        if self.compression:
            chunk += chunk // 64 + 1024  # incompressible data grows a little in a frame
        index = 32 * n_ch + 16 * (self._open_msgs + 1)
        summary = (self._summary_bytes + (self.flush_count + 2) * (128 + 16 * n_ch)
                   + 64 * n_ch + 2 * self._metadata_bytes + 4096)
        return chunk + index + summary + 2 * (self._metadata_bytes + 512 * n_ch) + 8192

    def _fail_locked(self, err: OSError) -> None:
        """A write failed or could not be reserved: close the bag with what it holds and raise
        BagWriteError (lock held)."""
        if self.error is None:
            complete = False
            if not self.closed and self._file.can_reserve:
                try:  # the open chunk and the close have their blocks: finish normally
                    self._close_locked()
                    complete = True
                except OSError:  # the reserve fell short after all (a nested failure cut back)
                    pass
            if self.error is None:
                if not complete:
                    self._cut_back_locked()
                self.error = BagWriteError(err, self.path, complete=complete,
                                           messages=self.message_count, dropped=self.dropped,
                                           lost=self.lost)
        raise self.error

    def _cut_back_locked(self) -> None:
        """End the file with its last complete chunk, without a footer; metadata.yaml with what
        is in it (if the disk has room for it)."""
        self.closed = True
        self._stop.set()
        self.lost = self.message_count - self._good[0]
        self.message_count, counts, self._t_min, self._t_max = self._good
        for cid, t in self._by_channel.items():
            t.count = counts.get(cid, 0)
        try:
            self._file.truncate(self._good_end)
            self._file.fsync()
        except OSError:
            pass
        self._file.close()
        try:
            self._write_metadata(fsync=True)
        except OSError:
            pass

    @property
    def unflushed_messages(self) -> int:
        """Messages in the open chunk: what a SIGKILL right now would lose."""
        return self._open_msgs

    def _flush_loop(self) -> None:
        tick = max(0.005, self.flush_every_s / 10.0)
        while not self._stop.wait(tick):
            with self._lock:
                if self.closed:
                    return
                if self._open_msgs and time.monotonic() - self._open_since >= self.flush_every_s:
                    try:
                        self._flush_locked()
                    except Exception:  # disk full etc.: the next write() raises it
                        return

    # ------------------------------------------------------------------ metadata
    def _metadata_dict(self) -> dict[str, Any]:
        start = self._t_min or 0
        duration = (self._t_max - self._t_min) if self._t_min is not None else 0
        topics = []
        for t in self._by_channel.values():
            try:
                qos = yaml.safe_load(t.qos_yaml) if t.qos_yaml else []
            except yaml.YAMLError:
                qos = t.qos_yaml
            topics.append(
                {
                    "topic_metadata": {
                        "name": t.topic,
                        "type": t.type_name,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": qos if qos is not None else [],
                        "type_description_hash": t.type_hash,
                    },
                    "message_count": t.count,
                }
            )
        return {
            "rosbag2_bagfile_information": {
                "version": ROSBAG2_VERSION,
                "storage_identifier": "mcap",
                "relative_file_paths": [self.mcap_name],
                "duration": {"nanoseconds": int(duration)},
                "starting_time": {"nanoseconds_since_epoch": int(start)},
                "message_count": int(self.message_count),
                "topics_with_message_count": topics,
                "compression_format": "",
                "compression_mode": "",
                "files": [
                    {
                        "path": self.mcap_name,
                        "starting_time": {"nanoseconds_since_epoch": int(start)},
                        "duration": {"nanoseconds": int(duration)},
                        "message_count": int(self.message_count),
                    }
                ],
                "custom_data": dict(self.custom_data) or None,
                "ros_distro": ROS_DISTRO,
            }
        }

    def _write_metadata(self, *, fsync: bool) -> None:
        text = yaml.safe_dump(self._metadata_dict(), sort_keys=False, default_flow_style=False)
        self._metadata_bytes = max(self._metadata_bytes, len(text))
        _atomic_write_text(self.metadata_path, text, fsync=fsync)

    # ------------------------------------------------------------------ closing
    def _check_open(self) -> None:
        if self.error is not None:
            self.dropped += 1
            self.error.dropped = self.dropped
            raise self.error
        if self.closed:
            raise ValueError(f"bag {self.path} is closed")

    def close(self) -> None:
        """Finish the MCAP (last chunk, indexes, summary, footer), write metadata.yaml, fsync."""
        if getattr(self._tls, "busy", False):
            # re-entered (a signal handler) in the middle of write(): close when it returns
            self._pending_close = True
            return
        self._stop.set()
        with self._lock:
            if self.closed:
                return
            try:
                self._close_locked()
            except OSError as e:  # the summary did not fit (no reserve here): cut back
                if self.error is None:
                    self._cut_back_locked()
                    self.error = BagWriteError(e, self.path, complete=False,
                                               messages=self.message_count, dropped=self.dropped,
                                               lost=self.lost)
                raise self.error from None
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join(timeout=1.0)

    def _close_locked(self) -> None:
        """Last chunk, summary, footer, metadata.yaml (lock held). An OSError leaves the file
        open for a cut-back."""
        self._stop.set()
        self.closed = True
        self._flush_locked(fsync=False)
        # rosbag2 also embeds its metadata in the MCAP (Metadata record "rosbag2")
        inner = self._metadata_dict()["rosbag2_bagfile_information"]
        self._mw.add_metadata(
            "rosbag2",
            # as rosbag2 Jazzy's MCAP plugin writes it: the metadata and the distro
            {"serialized_metadata": yaml.safe_dump(inner, sort_keys=False).strip(),
             "ROS_DISTRO": ROS_DISTRO},
        )
        self._mw.finish()  # summary (schemas, channels, statistics, indexes), footer
        self._file.fsync()
        self._file.release()  # the rest of the reserve: the room metadata.yaml needs
        self._file.close()
        try:
            self._write_metadata(fsync=True)
        except OSError as e:  # the MCAP is complete; metadata.yaml keeps its last version
            self.metadata_error = e
        _fsync_dir(self.path)

    def abort(self) -> None:
        """Stop without finalising (as a crash would, but releasing the file)."""
        self._stop.set()
        with self._lock:
            if not self.closed:
                self.closed = True
                self._file.close()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ signals
    def close_on_signals(
        self,
        signals: Iterable[int] = (signal.SIGTERM, signal.SIGINT),
        *,
        exit: bool = True,
        on_close: Callable[[int], None] | None = None,
    ) -> None:
        """Install handlers that close the bag on ``signals`` (then ``sys.exit(128+sig)``).

        Must be called from the main thread.  A signal that lands while the main thread is
        inside ``write()`` is handled as soon as that ``write()`` returns.
        """
        self._signal_exit = exit
        self._on_close = on_close

        def handler(signum, frame):
            if getattr(self._tls, "busy", False):
                self._pending_signal = signum
                return
            self._exit_on_signal(signum)

        for s in signals:
            signal.signal(s, handler)

    def _exit_on_signal(self, signum: int) -> None:
        self._pending_signal = None
        self._pending_close = False
        self.close()
        cb = getattr(self, "_on_close", None)
        if cb is not None:
            cb(signum)
        if getattr(self, "_signal_exit", True):
            raise SystemExit(128 + int(signum))


def _normalise_type(type_name: str) -> str:
    parts = type_name.split("/")
    if len(parts) == 2:  # pkg/Type -> pkg/msg/Type
        return f"{parts[0]}/msg/{parts[1]}"
    return type_name


# ====================================================================== reading helpers
def resolve_bag_files(bag: str | os.PathLike) -> tuple[Path | None, list[Path], dict | None]:
    """Resolve a bag argument: a rosbag2 directory (with or without metadata.yaml) or a
    ``.mcap`` file.  Returns ``(bag_dir or None, mcap files in order, metadata or None)``."""
    p = Path(bag)
    if p.is_dir():
        meta = None
        mp = p / "metadata.yaml"
        if mp.exists():
            try:
                meta = (yaml.safe_load(mp.read_text()) or {}).get("rosbag2_bagfile_information")
            except (yaml.YAMLError, OSError, AttributeError):
                meta = None
        files: list[Path] = []
        if meta and meta.get("relative_file_paths"):
            files = [p / f for f in meta["relative_file_paths"] if (p / f).exists()]
        if not files:
            files = sorted(p.glob("*.mcap"), key=_split_index)
        if not files:
            raise FileNotFoundError(f"{p}: no .mcap file in the bag directory")
        return p, files, meta
    if p.is_file():
        return None, [p], None
    raise FileNotFoundError(f"{p}: no such bag directory or .mcap file")


def missing_bag_files(bag_dir: Path | None, meta: dict | None) -> list[str]:
    """The files ``metadata.yaml`` lists that are not in ``bag_dir`` (their messages are lost)."""
    if bag_dir is None or not meta:
        return []
    return [str(f) for f in meta.get("relative_file_paths") or [] if not (bag_dir / f).exists()]


def _split_index(p: Path):
    stem = p.stem
    tail = stem.rsplit("_", 1)[-1]
    return (stem.rsplit("_", 1)[0], int(tail) if tail.isdigit() else -1, stem)


# ====================================================================== damage-tolerant framing
# A flipped byte must cost only the chunk it is in.  A chunk whose content fails its CRC (or
# does not decompress) is skipped with its length; a record header that is itself damaged (a
# length past the end, a reserved opcode, not the chunk the index puts there) is skipped up to
# the next chunk start: the summary's chunk index says where that is when the summary is intact,
# otherwise a byte scan finds the next record that parses as a complete chunk with a valid CRC.
_CHUNK_HEAD = struct.Struct("<QQQI")
_FOOTER_LEN = 1 + 8 + 20 + 8  # opcode, length, summary_start/summary_offset_start/crc, magic
_OP_CHUNK, _OP_FOOTER, _OP_MESSAGE_INDEX = 0x06, 0x02, 0x07
_MAX_RECORD = 1 << 40


@dataclass
class DamagedChunk:
    """A region of an MCAP file that was skipped: one damaged chunk (or several, when a damaged
    record header hid where the next one starts)."""

    file: str
    chunks: list[int]  # 1-based numbers of the chunks in it (file order); [] if none is known
    offset: int
    end: int  # first byte read again after it
    error: str
    messages: int | None = None  # lost, per the message index (None: not known)

    def __str__(self) -> str:
        what = (f"chunk {', '.join(map(str, self.chunks))}" if self.chunks
                else "a damaged record")
        lost = "" if self.messages is None else f", {self.messages} messages lost"
        return (f"{self.file}: {what} (bytes {self.offset}-{self.end}) damaged ({self.error}): "
                f"skipped{lost}")

    def to_dict(self) -> dict[str, Any]:
        return {"file": self.file, "chunks": self.chunks, "offset": self.offset,
                "end": self.end, "error": self.error, "messages_lost": self.messages}


@dataclass
class McapIndex:
    """The summary section of an MCAP file, when its footer and summary CRC are intact."""

    summary_start: int
    records: list[tuple[int, bytes]]  # (opcode, body) of its schema and channel records
    chunks: list[tuple[int, int, int | None]]  # (offset, record length, messages) in file order

    def chunk_number(self, offset: int) -> int | None:
        for i, (o, _n, _m) in enumerate(self.chunks):
            if o == offset:
                return i + 1
        return None


def _records_of(buf: bytes) -> Iterator[tuple[int, bytes]]:
    off = 0
    while off + 9 <= len(buf):
        op, length = struct.unpack_from("<BQ", buf, off)
        body = buf[off + 9:off + 9 + length]
        if len(body) < length:
            raise ValueError("summary record runs past the summary")
        yield op, body
        off += 9 + length


def _index_messages(f, offsets: dict[int, int], size: int) -> int | None:
    """Messages of one chunk according to its message index records (16 bytes an entry)."""
    total = 0
    for off in offsets.values():
        if off + 15 > size:
            return None
        f.seek(off)
        head = f.read(15)
        op, _length, _cid, nbytes = struct.unpack("<BQHI", head)
        if op != _OP_MESSAGE_INDEX:
            return None
        total += nbytes // 16
    return total


def read_index(path: Path) -> tuple[McapIndex | None, str]:
    """The summary of ``path`` and a diagnosis: ``(index, "")``, or ``(None, why not)`` ("no
    footer", "summary CRC mismatch", ...)."""
    from mcap.records import ChunkIndex
    from mcap.stream_reader import ReadDataStream

    size = path.stat().st_size
    if size < 8 + _FOOTER_LEN:
        return None, "no footer"
    with open(path, "rb") as f:
        f.seek(size - _FOOTER_LEN)
        tail = f.read(_FOOTER_LEN)
        op, length, start, _offs, crc = struct.unpack_from("<BQQQI", tail, 0)
        if tail[-8:] != _MAGIC or op != _OP_FOOTER or length != 20:
            return None, "no footer"
        if start == 0:
            return None, "footer without a summary"
        if not 8 <= start <= size - _FOOTER_LEN:
            return None, "footer damaged (summary offset outside the file)"
        f.seek(start)
        summary = f.read(size - _FOOTER_LEN - start)
        if crc and zlib.crc32(tail[:-12], zlib.crc32(summary)) != crc:
            return None, "summary CRC mismatch"
        idx = McapIndex(start, [], [])
        try:
            for rop, body in _records_of(summary):
                if rop in (0x03, 0x04):
                    idx.records.append((rop, body))
                elif rop == 0x08:
                    ci = ChunkIndex.read(ReadDataStream(io.BytesIO(body)))
                    n = _index_messages(f, ci.message_index_offsets, size)
                    idx.chunks.append((ci.chunk_start_offset, ci.chunk_length, n))
        except (ValueError, struct.error, EOFError) as exc:
            return None, f"summary unreadable ({exc})"
    idx.chunks.sort()
    return idx, ""


def chunk_payload(body, *, validate_crc: bool = True) -> bytes:
    """The records of a chunk record's ``body``, decompressed and CRC-checked (ValueError when
    the chunk is damaged)."""
    if len(body) < 32:
        raise ValueError("chunk record too short")
    _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
    (n,) = struct.unpack_from("<I", body, 28)
    if 32 + n + 8 > len(body):
        raise ValueError("chunk header damaged")
    comp = bytes(body[32:32 + n]).decode("ascii", "replace")
    (rlen,) = struct.unpack_from("<Q", body, 32 + n)
    o = 40 + n
    if o + rlen != len(body):
        raise ValueError("chunk lengths do not add up")
    try:
        data = _decompress(comp, memoryview(body)[o:], usize)
    except ValueError:
        raise
    except Exception as exc:  # zstd/lz4 errors on damaged bytes
        raise ValueError(f"chunk does not decompress ({type(exc).__name__})") from exc
    if len(data) != usize:
        raise ValueError("chunk decompressed to the wrong size")
    if validate_crc and crc and zlib.crc32(data) != crc:
        raise ValueError("chunk CRC mismatch")
    return bytes(data)


def _decompress(compression: str, data, size: int):
    if compression == "":
        return data
    if compression == "zstd":
        import zstandard

        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(bytes(data))
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _is_chunk(body) -> bool:
    try:
        chunk_payload(body)
    except (ValueError, struct.error):
        return False
    return True


def _find_chunk(f, start: int, size: int, block: int = 1 << 20) -> int | None:
    """Offset of the first record at or after ``start`` that parses as a complete chunk with a
    valid CRC (the byte scan used when there is no intact index)."""
    pos = start
    while pos < size:
        f.seek(pos)
        buf = f.read(block + 9)
        i = buf.find(b"\x06")
        while 0 <= i < min(block, len(buf)):
            cand = pos + i
            f.seek(cand)
            head = f.read(9)
            if len(head) == 9:
                (length,) = struct.unpack_from("<Q", head, 1)
                if 32 <= length <= size - cand - 9:
                    try:
                        chunk_payload(f.read(length))
                        return cand
                    except (ValueError, struct.error):
                        pass
            i = buf.find(b"\x06", i + 1)
        pos += block
    return None


def _bad_header(op: int, length: int, pos: int, size: int, index: McapIndex | None,
                expect: dict[int, int]) -> str:
    """Why the record header at ``pos`` cannot be trusted ("" when it can)."""
    if pos in expect and (op != _OP_CHUNK or length + 9 != expect[pos]):
        return "chunk record header damaged"
    if op == 0x00 or 0x10 <= op < 0x80 or length > _MAX_RECORD:
        return f"record header damaged (opcode 0x{op:02x}, length {length})"
    if index is not None and pos + 9 + length > size:
        return "record length runs past the end of the file"
    return ""


@dataclass
class FrameScan:
    """How a damage-tolerant pass over one MCAP file went."""

    path: Path
    index: McapIndex | None = None
    index_error: str = ""  # why there is no index ("no footer", "summary CRC mismatch")
    complete: bool = False  # footer and closing magic read
    truncated: bool = False  # the file ends inside a record or before its footer
    error: str = ""
    bytes_total: int = 0
    bytes_ok: int = 0  # end of the last record read (the file size when complete)
    chunks: int = 0  # chunks read intact
    damaged: list[DamagedChunk] = field(default_factory=list)

    def damage(self, offset: int, end: int, error: str) -> None:
        """Record a skipped region (a chunk whose content is bad, or a damaged header)."""
        if self.index is not None:
            nums = [i + 1 for i, (o, _n, _m) in enumerate(self.index.chunks) if offset <= o < end]
            lost = [m for i, (o, _n, m) in enumerate(self.index.chunks) if offset <= o < end]
            n = None if any(m is None for m in lost) else sum(lost)
        else:
            nums, n = [self.chunks + len(self.damaged) + 1], None
        self.damaged.append(DamagedChunk(self.path.name, nums, offset, end, error, n))


def iter_frames(f, scan: FrameScan) -> Iterator[tuple[int, int, bytes]]:
    """Top-level records ``(offset, opcode, body)`` of the open MCAP file ``f``, skipping damaged
    record headers (see above); the caller checks each chunk's content and reports a bad one with
    ``scan.damage``.  Stops at the footer or at the end of a truncated file."""
    size = scan.bytes_total
    index = scan.index
    expect = {o: n for o, n, _m in index.chunks} if index is not None else {}
    pos = 8
    scan.bytes_ok = pos
    while True:
        f.seek(pos)
        head = f.read(9)
        if len(head) < 9:
            scan.truncated = True
            scan.error = "end of file inside a record header" if head else "no footer"
            return
        op, length = struct.unpack("<BQ", head)
        bad = _bad_header(op, length, pos, size, index, expect)
        nxt = None
        if not bad and pos + 9 + length > size:
            # no index: a cut file, unless a complete chunk follows (then the length is damaged)
            nxt = _find_chunk(f, pos + 1, size)
            if nxt is None:
                scan.truncated = True
                scan.error = f"end of file inside a record (opcode 0x{op:02x})"
                return
            bad = "record length runs past the end of the file"
        if bad:
            if index is not None:
                nxt = min((o for o in expect if o > pos), default=None)
            elif nxt is None:
                nxt = _find_chunk(f, pos + 1, size)
            end = nxt if nxt is not None else (index.summary_start if index else size)
            scan.damage(pos, end, bad)
            if nxt is None:
                if index is None:
                    scan.truncated = True
                    scan.error = bad
                    return
                pos = index.summary_start
            else:
                pos = nxt
            continue
        body = f.read(length)
        if op >= 0x80 and _is_chunk(body):  # a user opcode: ours never writes one
            scan.damage(pos, pos + 9 + length, f"chunk opcode damaged (0x{op:02x})")
        elif op == _OP_FOOTER:
            if f.read(8) != _MAGIC:
                scan.truncated = True
                scan.error = "incomplete footer"
                return
            scan.complete = True
            scan.bytes_ok = size
            yield pos, op, body
            return
        else:
            yield pos, op, body
        pos += 9 + length
        scan.bytes_ok = pos


_RECORD_TYPES = {0x01: Header, 0x02: Footer, 0x03: Schema, 0x04: Channel}


def _record(op: int, body: bytes):
    """The mcap record object of a top-level or chunk record (None for the kinds not needed)."""
    if op == 0x05:
        return Message.read(ReadDataStream(io.BytesIO(body)), len(body))
    cls = _RECORD_TYPES.get(op)
    return cls.read(ReadDataStream(io.BytesIO(body))) if cls is not None else None


def iter_stream_records(path: Path, scan: FrameScan) -> Iterator[Any]:
    """Yield the header, schema, channel, message and footer records of ``path`` as mcap record
    objects, in file order, skipping damaged chunks (each named in ``scan.damaged``, see
    :func:`iter_frames`).  With an intact summary its schemas and channels come first, so the
    messages of an intact chunk decode even when the chunk that defined their channel is lost."""
    scan.bytes_total = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(8)
    if len(head) == 8 and head != _MAGIC:
        raise ValueError(f"{path}: not an MCAP file (bad magic)")
    if len(head) < 8:
        scan.truncated, scan.error = True, "file shorter than the MCAP magic"
        return
    scan.index, scan.index_error = read_index(path)
    if scan.index is not None:
        for op, body in scan.index.records:
            yield _record(op, body)
    with open(path, "rb") as f:
        for pos, op, body in iter_frames(f, scan):
            try:
                if op == _OP_CHUNK:
                    recs = [_record(o, b) for o, b in _records_of(chunk_payload(body))]
                    scan.chunks += 1
                else:
                    recs = [_record(op, body)]
            except (ValueError, struct.error, EOFError, UnicodeError) as exc:
                scan.damage(pos, pos + 9 + len(body), str(exc) or type(exc).__name__)
                continue
            for rec in recs:
                if rec is not None:
                    yield rec


StreamScan = FrameScan  # the name the tools used before damaged chunks were skipped


# ====================================================================== recovery
@dataclass
class RecoveryReport:
    source: str
    out_dir: str
    files: list[str] = field(default_factory=list)
    complete: bool = True  # every input file had its footer
    messages: dict[str, int] = field(default_factory=dict)  # recovered per topic
    expected: dict[str, int] | None = None  # per topic from the source metadata.yaml (if any)
    bytes_total: int = 0
    bytes_recovered: int = 0
    errors: list[str] = field(default_factory=list)
    damaged: list[DamagedChunk] = field(default_factory=list)  # skipped; the rest is kept

    @property
    def total(self) -> int:
        return sum(self.messages.values())

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source, "out_dir": self.out_dir, "files": self.files,
            "complete": self.complete, "messages": self.messages, "total": self.total,
            "expected": self.expected, "bytes_total": self.bytes_total,
            "bytes_recovered": self.bytes_recovered, "errors": self.errors,
            "damaged_chunks": [d.to_dict() for d in self.damaged],
        }

    def __str__(self) -> str:
        lines = [
            f"recovered {self.total} messages from {self.source} into {self.out_dir}"
            + ("" if self.complete else " (source was truncated)")
            + (f" ({len(self.damaged)} damaged region(s) skipped)" if self.damaged else ""),
            f"  bytes: {self.bytes_recovered} of {self.bytes_total} read as complete records",
        ]
        for t, n in sorted(self.messages.items()):
            lines.append(f"  {t}: {n}")
        for d in self.damaged:
            lines.append(f"  skipped: {d}")
        for e in self.errors:
            lines.append(f"  stopped at: {e}")
        return "\n".join(lines)


def recover(
    bag_dir_or_mcap: str | os.PathLike,
    out_dir: str | os.PathLike | None = None,
    *,
    overwrite: bool = False,
    compression: str | None = None,
) -> RecoveryReport:
    """Rewrite every complete message of a (possibly footer-less or damaged) bag into a new
    valid bag.

    Reads each MCAP file in file order (CRC-checked, :func:`iter_stream_records`) up to its last
    complete record, skipping each damaged chunk (named in ``report.damaged``), re-registers the same schemas and channels (topic, schema name/encoding/data,
    channel metadata) and copies every message (log/publish time, sequence, bytes) into a
    new bag at ``out_dir`` (default: ``<bag>_recovered`` beside the input), indexed and with
    a footer and ``metadata.yaml``.  Returns a :class:`RecoveryReport`.
    """
    src = Path(bag_dir_or_mcap)
    bag_dir, files, meta = resolve_bag_files(src)
    if out_dir is None:
        base = bag_dir if bag_dir is not None else src.with_suffix("")
        out_dir = base.with_name(base.name + "_recovered")
    out = Path(out_dir)
    report = RecoveryReport(source=str(src), out_dir=str(out), files=[str(f) for f in files])
    if meta:
        report.expected = {
            t["topic_metadata"]["name"]: int(t.get("message_count", 0))
            for t in meta.get("topics_with_message_count", []) or []
        }
    custom = dict((meta or {}).get("custom_data") or {})
    custom.setdefault("recovered_from", str(src))
    w = BagWriter(out, overwrite=overwrite, compression=compression, custom_data=custom,
                  background_flush=False, flush_every_s=3600.0, flush_every_n=1 << 30)
    try:
        chan_key_to_id: dict[tuple, int] = {}
        for path in files:
            schemas: dict[int, Schema] = {}
            chan_map: dict[int, int] = {}
            orphans: dict[int, int] = {}
            scan = FrameScan(path)
            for rec in iter_stream_records(path, scan):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    sch = schemas.get(rec.schema_id)
                    sname = sch.name if sch else ""
                    key = (rec.topic, sname, sch.encoding if sch else "",
                           bytes(sch.data) if sch else b"", rec.message_encoding,
                           tuple(sorted(rec.metadata.items())))
                    if key not in chan_key_to_id:
                        with w._lock:
                            cid = w._add_channel_raw(
                                rec.topic, sname, sch.encoding if sch else "",
                                bytes(sch.data) if sch else b"", rec.metadata,
                                rec.message_encoding,
                            )
                            qos = rec.metadata.get("offered_qos_profiles", "")
                            thash = rec.metadata.get("topic_type_hash") or (
                                _type_hash(sname) if sname else "")
                            w._register(rec.topic, sname, cid, qos, thash)
                        chan_key_to_id[key] = cid
                    chan_map[rec.id] = chan_key_to_id[key]
                elif isinstance(rec, Message):
                    cid = chan_map.get(rec.channel_id)
                    if cid is None:  # its channel record was lost (a damaged chunk, no index)
                        orphans[rec.channel_id] = orphans.get(rec.channel_id, 0) + 1
                        continue
                    w.write(cid, rec.data, rec.log_time, rec.publish_time, sequence=rec.sequence)
            report.bytes_total += scan.bytes_total
            report.bytes_recovered += scan.bytes_ok - sum(d.end - d.offset for d in scan.damaged)
            report.damaged += scan.damaged
            report.errors += [f"{path.name}: {n} messages on channel {c}, whose definition is lost "
                              f"(not kept)" for c, n in sorted(orphans.items())]
            if not scan.complete:
                report.complete = False
                report.errors.append(f"{path.name} @ byte {scan.bytes_ok}: {scan.error or 'no footer'}")
        report.messages = {t: n for t, n in w.counts.items()}
    except BaseException:
        w.close()
        raise
    w.close()
    return report


# ====================================================================== info
def bag_info(bag: str | os.PathLike) -> dict[str, Any]:
    """Summary of a bag; works on a truncated one too (streaming count)."""
    bag_dir, files, meta = resolve_bag_files(bag)
    out: dict[str, Any] = {
        "bag": str(bag), "files": [str(f) for f in files], "has_metadata_yaml": meta is not None,
        "complete": True, "topics": {}, "message_count": 0, "start_ns": None, "end_ns": None,
        "errors": [], "damaged_chunks": [], "index": [],
    }
    topics: dict[str, dict[str, Any]] = out["topics"]
    tmin = tmax = None
    for path in files:
        schemas: dict[int, Schema] = {}
        chans: dict[int, Channel] = {}
        scan = FrameScan(path)
        for rec in iter_stream_records(path, scan):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                chans[rec.id] = rec
                s = schemas.get(rec.schema_id)
                topics.setdefault(rec.topic, {"type": s.name if s else "", "count": 0,
                                              "qos": rec.metadata.get("offered_qos_profiles", "")})
            elif isinstance(rec, Message):
                ch = chans.get(rec.channel_id)
                if ch is None:
                    continue
                topics[ch.topic]["count"] += 1
                out["message_count"] += 1
                tmin = rec.log_time if tmin is None else min(tmin, rec.log_time)
                tmax = rec.log_time if tmax is None else max(tmax, rec.log_time)
        out["damaged_chunks"] += [d.to_dict() for d in scan.damaged]
        out["errors"] += [str(d) for d in scan.damaged]
        out["index"].append("intact" if scan.index is not None else scan.index_error)
        if not scan.complete:
            out["complete"] = False
            out["errors"].append(
                f"{path.name}: truncated at byte {scan.bytes_ok} of {scan.bytes_total} "
                f"({scan.error or 'no footer'})")
    out["errors"] += [f"metadata.yaml lists {name}, which is not in the bag directory"
                      for name in missing_bag_files(bag_dir, meta)]
    out["start_ns"], out["end_ns"] = tmin, tmax
    out["duration_s"] = (tmax - tmin) / 1e9 if tmin is not None else 0.0
    if meta:
        out["metadata_message_count"] = meta.get("message_count")
        out["ros_distro"] = meta.get("ros_distro")
    return out


def _state(info: dict[str, Any]) -> str:
    """One-line diagnosis: complete, DAMAGED (which chunks; footer and index or not), or
    TRUNCATED (no footer)."""
    dmg = info.get("damaged_chunks") or []
    if dmg:
        nums = ", ".join(f"{d['file']} chunk {c}" for d in dmg for c in d["chunks"]) or "records"
        tail = ("footer and index intact" if info["complete"] and all(
            i == "intact" for i in info.get("index", [])) else
            "footer intact, index not" if info["complete"] else "no footer")
        return (f"DAMAGED ({len(dmg)} damaged region(s) skipped: {nums}; {tail}; every intact "
                f"chunk read; `laser-bag recover` keeps them)")
    if info["complete"]:
        return "complete"
    return "TRUNCATED (no footer; run `laser-bag recover`)"


def _print_info(info: dict[str, Any]) -> None:
    print(f"bag:        {info['bag']}")
    for f in info["files"]:
        print(f"file:       {f}")
    print(f"state:      {_state(info)}")
    print(f"metadata:   {'metadata.yaml present' if info['has_metadata_yaml'] else 'no metadata.yaml'}")
    print(f"duration:   {info['duration_s']:.3f} s")
    print(f"messages:   {info['message_count']}")
    w = max([len(t) for t in info["topics"]] + [5])
    for t, d in sorted(info["topics"].items()):
        print(f"  {t:<{w}}  {d['count']:>9}  {d['type']}")
    for e in info["errors"]:
        print(f"warning: {e}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="laser-bag", description="rosbag2 MCAP bag tools")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_info = sub.add_parser("info", help="topics, counts, duration; works on truncated bags")
    p_info.add_argument("bag")
    p_info.add_argument("--json", action="store_true", help="one JSON document on stdout")
    p_rec = sub.add_parser("recover", help="rewrite a truncated bag into a valid indexed bag")
    p_rec.add_argument("bag")
    p_rec.add_argument("--out", default=None, help="output bag directory (default BAG_recovered)")
    p_rec.add_argument("--overwrite", action="store_true")
    p_rec.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "info":
            info = bag_info(args.bag)
            if args.json:
                json.dump(info, sys.stdout, indent=2)
                print()
            else:
                _print_info(info)
            return 0
        rep = recover(args.bag, args.out, overwrite=args.overwrite)
        if args.json:
            json.dump(rep.to_dict(), sys.stdout, indent=2)
            print()
        else:
            print(rep)
        return 0
    except (OSError, ValueError) as exc:  # a missing bag, an existing --out, a full disk, ...
        print(f"laser-bag: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
