"""Crash-safe rosbag2 (MCAP storage) writer.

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
(:func:`sim_bridge.bag.recover.recover`).  Losing power is a different matter: the page cache
is then lost too;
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

import ctypes
import errno
import os
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import yaml

from sim_bridge.bag.mcap_chunks import SelfContainedChunkWriter
from sim_bridge.bag.format import (
    rosbag2_metadata,
    MCAP_PROFILE,
    ROS_DISTRO,
    default_qos_yaml,
    normalise_type,
    type_hash,
    typestore,
)

__all__ = ["BagWriteError", "BagWriter"]


class BagWriteError(OSError):
    """Writing the bag failed (disk full, file-size limit, I/O error); the bag is closed.

    ``complete``: closed with its summary and footer (every message written before the failure is
    in it); False: cut back to its last complete chunk, without a footer (``laser-bag recover``).
    The message is one line."""

    def __init__(
        self,
        err: OSError,
        path: Path,
        *,
        complete: bool,
        messages: int,
        dropped: int,
        lost: int = 0,
    ):
        self.what = os.strerror(err.errno) if err.errno else str(err)
        super().__init__(err.errno, self.what)
        self.complete = complete
        self.messages = messages  # in the bag
        self.lost = lost  # accepted, then lost with the chunk whose write failed
        self.dropped = dropped  # refused (kept up to date: every write() after adds one)
        self.path = path

    def __str__(self) -> str:
        if self.complete:
            return (
                f"{self.what} writing {self.path}: stopped; the bag is closed and "
                f"complete with {self.messages} messages ({self.dropped} refused after it "
                f"filled up)"
            )
        return (
            f"{self.what} writing {self.path}: stopped; the bag ends with its last "
            f"complete chunk ({self.messages} messages; {self.lost} lost with the chunk being "
            f"written, {self.dropped} refused after), without an index: `laser-bag recover "
            f"{self.path} --out DIR` (on a disk with space) rewrites it"
        )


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
        for length in (
            (end - self._pos + int(slack), end - self._pos) if slack else (end - self._pos,)
        ):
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
            _FALLOCATE(
                self._fd,
                _FALLOC_FL_PUNCH_HOLE | _FALLOC_FL_KEEP_SIZE,
                self._pos,
                self._reserved_to - self._pos,
            )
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


_COMPRESSION = (None, "", "none", "zstd", "lz4")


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

        self._claim_directory(overwrite)

        self._lock = threading.RLock()
        self._file = _UnbufferedFile(self.mcap_path)
        # chunk_size is enforced here (exactly): the chunk writer never closes a chunk on its
        # own, so this class always knows what is still in memory. Each chunk carries the
        # definitions of its channels: a damaged chunk costs its own messages alone.
        self._mw = SelfContainedChunkWriter(
            self._file,  # type: ignore[arg-type]
            compression=self.compression,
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
        self.lost = 0  # accepted, then lost with a chunk whose write failed (cut-back)
        # what the reserve must cover besides the open chunk (see _reserve_needed)
        self._summary_bytes = 0  # schema and channel records: repeated in the summary
        self._open_meta = 0  # schema and channel records in the open chunk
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

    def _claim_directory(self, overwrite: bool) -> None:
        """Create the bag directory and name its files; a bag already there is an error, or with
        ``overwrite`` removed (its .mcap files and metadata.yaml, nothing else)."""
        self.path.mkdir(parents=True, exist_ok=True)
        self.mcap_name = f"{self.path.name}_0.mcap"
        self.mcap_path = self.path / self.mcap_name
        self.metadata_path = self.path / "metadata.yaml"
        existing = [
            p for p in self.path.iterdir() if p.suffix == ".mcap" or p.name == "metadata.yaml"
        ]
        if existing:
            if not overwrite:
                raise FileExistsError(f"{self.path} already holds a bag ({existing[0].name})")
            for p in existing:
                p.unlink()

    # ------------------------------------------------------------------ topics
    def add_topic(self, topic: str, type_name: str, qos_profiles_yaml: str | None = None) -> int:
        """Register ``topic`` of ROS type ``type_name`` (``pkg/msg/Type``); returns the channel id.

        The schema is the ROS2_JAZZY typestore's ``generate_msgdef(type_name, ros_version=2)``.
        ``qos_profiles_yaml`` is the publisher's offered QoS as rosbag2 YAML (a list of
        profiles); ``None`` uses the docs/topics.md QoS of the topic.  Adding a topic again
        with the same type returns the existing id.
        """
        type_name = normalise_type(type_name)
        with self._lock:
            self._check_open()
            old = self._topics.get(topic)
            if old is not None:
                if old.type_name != type_name:
                    raise ValueError(
                        f"{topic} was added as {old.type_name}, cannot add it as {type_name}"
                    )
                return old.channel_id
            msgdef, _ = typestore().generate_msgdef(type_name, ros_version=2)
            qos = qos_profiles_yaml if qos_profiles_yaml is not None else default_qos_yaml(topic)
            thash = type_hash(type_name)
            meta = {"offered_qos_profiles": qos}
            if thash:
                meta["topic_type_hash"] = thash
            self._tls.busy = True
            try:
                if self._file.can_reserve:  # the new schema and channel records, twice
                    try:
                        self._file.reserve(
                            self._reserve_needed(2 * (len(msgdef) + len(qos)) + 512),
                            slack=self.chunk_size,
                        )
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
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        metadata: dict[str, str],
        message_encoding: str = "cdr",
    ) -> int:
        key = (schema_name, schema_encoding, bytes(schema_data))
        sid = self._schemas.get(key)
        n = 0
        if sid is None:
            sid = self._mw.register_schema(schema_name, schema_encoding, bytes(schema_data))
            self._schemas[key] = sid
            n += 32 + len(schema_name) + len(schema_encoding) + len(schema_data)
        n += (
            48
            + len(topic)
            + len(message_encoding)
            + sum(8 + len(k) + len(v) for k, v in metadata.items())
        )
        # the records go into each chunk that carries the channel, and into the summary
        self._summary_bytes += n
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
                            f"topic {topic!r} was not added (call add_topic first)"
                        ) from None
                cid = t.channel_id
                log_time_ns = int(log_time_ns)
                data = bytes(cdr_bytes)
                meta = self._mw.definition_bytes(cid)  # the channel's records, once per chunk
                if self._file.can_reserve:
                    try:  # the disk space of this message, its chunk and a close, or refuse it
                        self._file.reserve(
                            self._reserve_needed(31 + len(data) + meta), slack=self.chunk_size
                        )
                    except OSError as e:
                        self.dropped += 1
                        self._fail_locked(e)
                if sequence is None:
                    sequence = self._seq[cid]
                    self._seq[cid] = sequence + 1
                self._mw.add_message(
                    cid,
                    log_time_ns,
                    data,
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
                self._open_meta += meta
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
            self._good = (
                self.message_count,
                {c: t.count for c, t in self._by_channel.items()},
                self._t_min,
                self._t_max,
            )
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
        summary = (
            self._summary_bytes
            + (self.flush_count + 2) * (128 + 16 * n_ch)
            + 64 * n_ch
            + 2 * self._metadata_bytes
            + 4096
        )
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
                self.error = BagWriteError(
                    err,
                    self.path,
                    complete=complete,
                    messages=self.message_count,
                    dropped=self.dropped,
                    lost=self.lost,
                )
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
                    except Exception:  # noqa: BLE001 - disk full etc.: the next write() raises it
                        return

    # ------------------------------------------------------------------ metadata
    def _metadata_dict(self) -> dict[str, Any]:
        return rosbag2_metadata(
            self.mcap_name,
            [
                (t.topic, t.type_name, t.qos_yaml, t.type_hash, t.count)
                for t in self._by_channel.values()
            ],
            self.message_count,
            self._t_min,
            self._t_max,
            self.custom_data,
        )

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
                    self.error = BagWriteError(
                        e,
                        self.path,
                        complete=False,
                        messages=self.message_count,
                        dropped=self.dropped,
                        lost=self.lost,
                    )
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
            {
                "serialized_metadata": yaml.safe_dump(inner, sort_keys=False).strip(),
                "ROS_DISTRO": ROS_DISTRO,
            },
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
