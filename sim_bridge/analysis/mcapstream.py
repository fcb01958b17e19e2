"""A small, fast, streaming MCAP reader for the analysis pass.

One pass over the records in file order, one chunk in memory at a time, no index needed:
it reads complete bags, bags without a footer (a killed recorder) and bags cut at any byte.
It stops at the end of the last complete record and says so in :class:`ScanResult`; a
damaged chunk (a flipped byte) is skipped and named there, and every intact chunk is read.

Messages are handed to per-channel callbacks ``fn(buf, start, end, log_time_ns)`` with
``buf[start:end]`` the serialized message (no copy), which is what makes it faster than
the general readers (``mcap``'s record objects, ``rosbags``' ``AnyReader``).
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from sim_bridge.bag.reader import DamagedChunk, FrameScan, iter_frames, read_index

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_METADATA = 0x0C
OP_DATA_END = 0x0F

_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<HIQQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_CHUNK_HEAD = struct.Struct("<QQQI")

Handler = Callable[[bytes, int, int, int], None]


@dataclass
class SchemaInfo:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema: SchemaInfo | None
    metadata: dict[str, str]

    @property
    def type_name(self) -> str:
        return self.schema.name if self.schema else ""


@dataclass
class ScanResult:
    path: Path
    complete: bool = False  # footer and closing magic read
    truncated: bool = False  # stopped at an incomplete/corrupt record
    error: str = ""
    bytes_total: int = 0
    bytes_ok: int = 0  # end of the last complete record
    chunks: int = 0
    messages: int = 0
    profile: str = ""
    library: str = ""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    damaged: list[DamagedChunk] = field(default_factory=list)  # skipped, the rest was read
    index_error: str = ""  # why the summary index was not used ("" when it was)


class _Truncated(Exception):
    pass


# what a malformed message can raise in a decoder: counted per channel, the pass goes on
_DECODE_ERRORS = (
    IndexError,
    ValueError,
    KeyError,
    TypeError,
    UnicodeError,
    OverflowError,
    struct.error,
)


def _str(buf, off: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    if end > len(buf):
        raise _Truncated("string runs past its record")
    return bytes(buf[off:end]).decode("utf-8", "replace"), end


def _map(buf, off: int) -> tuple[dict[str, str], int]:
    (n,) = _U32.unpack_from(buf, off)
    off += 4
    end = off + n
    out: dict[str, str] = {}
    while off < end:
        k, off = _str(buf, off)
        v, off = _str(buf, off)
        out[k] = v
    return out, end


def _decompress(compression: str, data, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        try:
            from compression import zstd  # type: ignore[import-not-found]  (3.14+)
        except ImportError:
            try:
                from backports import zstd  # type: ignore[no-redef]
            except ImportError:
                zstd = None  # type: ignore[assignment]
        if zstd is not None:
            return zstd.decompress(data)
        import zstandard

        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


class McapStream:
    """Streaming pass over one MCAP file.

    ``on_channel(channel) -> handler | None`` is called once per new channel; messages of
    channels with a handler are passed to it, the others are only counted.
    """

    def __init__(
        self,
        path: str | Path,
        on_channel: Callable[[ChannelInfo], Handler | None],
        *,
        validate_crc: bool = True,
        read_size: int = 1 << 20,
    ):
        self.path = Path(path)
        self.on_channel = on_channel
        self.validate_crc = validate_crc
        self.read_size = read_size
        self.schemas: dict[int, SchemaInfo] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.handlers: dict[int, Handler | None] = {}
        self.counts: dict[int, int] = {}
        self.decode_errors: dict[int, int] = {}
        self.on_decode_error: Callable[[ChannelInfo, Exception], None] | None = None

    def _decode_error(self, cid: int, exc: Exception) -> None:
        self.decode_errors[cid] = self.decode_errors.get(cid, 0) + 1
        if self.on_decode_error is not None:
            self.on_decode_error(self.channels[cid], exc)

    # -- records inside a chunk or at top level
    def _schema(self, buf, off: int, end: int) -> None:
        (sid,) = _U16.unpack_from(buf, off)
        name, o = _str(buf, off + 2)
        enc, o = _str(buf, o)
        (n,) = _U32.unpack_from(buf, o)
        self.schemas[sid] = SchemaInfo(sid, name, enc, bytes(buf[o + 4 : o + 4 + n]))

    def _channel(self, buf, off: int, end: int) -> None:
        cid, sid = struct.unpack_from("<HH", buf, off)
        topic, o = _str(buf, off + 4)
        menc, o = _str(buf, o)
        meta, o = _map(buf, o)
        if cid in self.channels:
            return
        ch = ChannelInfo(cid, topic, menc, self.schemas.get(sid), meta)
        self.channels[cid] = ch
        self.handlers[cid] = self.on_channel(ch)
        self.counts.setdefault(cid, 0)

    def _records(self, buf, off: int, end: int, res: ScanResult) -> None:
        """Records in ``buf[off:end]`` (a chunk's content)."""
        handlers = self.handlers
        counts = self.counts
        unpack_rec = _REC.unpack_from
        unpack_msg = _MSG.unpack_from
        n = 0
        while off + 9 <= end:
            op, length = unpack_rec(buf, off)
            body = off + 9
            nxt = body + length
            if nxt > end:
                raise _Truncated("record runs past its chunk")
            if op == OP_MESSAGE:
                cid, _seq, log_time, _pub = unpack_msg(buf, body)
                counts[cid] = counts.get(cid, 0) + 1
                n += 1
                h = handlers.get(cid)
                if h is not None:
                    try:
                        h(buf, body + 22, nxt, log_time)
                    except _DECODE_ERRORS as exc:
                        self._decode_error(cid, exc)
            elif op == OP_CHANNEL:
                self._channel(buf, body, nxt)
            elif op == OP_SCHEMA:
                self._schema(buf, body, nxt)
            off = nxt
        res.messages += n

    def scan(self) -> ScanResult:
        """One pass in file order; a damaged chunk is skipped and named in ``damaged`` (see
        :func:`sim_bridge.bag.reader.iter_frames`), every intact chunk is read.  With an intact
        summary its schemas and channels are read first: the messages of intact chunks then decode
        even when the chunk that defined their channel is the damaged one."""
        res = ScanResult(self.path)
        fs = FrameScan(self.path)
        res.bytes_total = fs.bytes_total = self.path.stat().st_size
        with open(self.path, "rb") as f:
            magic = f.read(8)
        if len(magic) == 8 and magic != MAGIC:
            raise ValueError("not an MCAP file (bad magic)")
        if len(magic) < 8:
            res.truncated, res.error = True, "file shorter than the MCAP magic"
            return res
        fs.index, res.index_error = read_index(self.path)
        if fs.index is not None:
            for op, body in fs.index.records:
                self._top(op, body, res)
        with open(self.path, "rb") as f:
            for pos, op, body in iter_frames(f, fs):
                try:
                    self._top(op, body, res)
                except Exception as exc:  # noqa: BLE001 - CRC, decompression, a record past its chunk, ...
                    fs.damage(pos, pos + 9 + len(body), str(exc) or type(exc).__name__)
                    continue
                if op == OP_CHUNK:
                    fs.chunks += 1
        res.complete, res.truncated, res.error = fs.complete, fs.truncated, fs.error
        res.bytes_ok, res.damaged = fs.bytes_ok, fs.damaged
        return res

    def _top(self, op: int, body: bytes, res: ScanResult) -> None:
        """One top-level record."""
        length = len(body)
        if op == OP_CHUNK:
            self._chunk(body, res)
            res.chunks += 1
        elif op == OP_MESSAGE:
            self._records(_REC.pack(op, length) + body, 0, 9 + length, res)
        elif op == OP_CHANNEL:
            self._channel(body, 0, length)
        elif op == OP_SCHEMA:
            self._schema(body, 0, length)
        elif op == OP_HEADER:
            res.profile, o = _str(body, 0)
            res.library, _ = _str(body, o)
        elif op == OP_METADATA:
            name, o = _str(body, 0)
            res.metadata[name], _ = _map(body, o)

    def _chunk(self, body: bytes, res: ScanResult) -> None:
        _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(body, 0)
        comp, o = _str(body, 28)
        (rlen,) = _U64.unpack_from(body, o)
        o += 8
        if o + rlen > len(body):
            raise _Truncated("chunk records run past the chunk")
        raw = memoryview(body)[o : o + rlen]
        data = _decompress(comp, raw, usize)
        if len(data) != usize:
            raise ValueError("chunk decompressed to the wrong size")
        if self.validate_crc and crc:
            if zlib.crc32(data) != crc:
                raise ValueError("chunk CRC mismatch")
        if isinstance(data, memoryview):
            data = bytes(data)  # struct/slicing on bytes is faster
        # a message's records are complete only if the whole chunk parses
        self._records(data, 0, len(data), res)


def topic_counts(stream: McapStream) -> dict[str, int]:
    out: dict[str, int] = {}
    for cid, n in stream.counts.items():
        ch = stream.channels.get(cid)
        if ch is not None:
            out[ch.topic] = out.get(ch.topic, 0) + n
    return out
