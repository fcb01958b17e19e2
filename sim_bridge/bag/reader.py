"""Reading rosbag2 MCAP bags that may be cut short or damaged: the bag directory's files, the
summary index, and a record stream that skips each damaged chunk and says which it was;
:func:`bag_info` summarises a bag from that stream (``laser-bag info``).
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import yaml
from mcap.records import Channel, Footer, Header, Message, Schema
from mcap.stream_reader import ReadDataStream

from sim_bridge.bag.format import MCAP_MAGIC, normalise_type, type_hash, typestore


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
        what = f"chunk {', '.join(map(str, self.chunks))}" if self.chunks else "a damaged record"
        lost = "" if self.messages is None else f", {self.messages} messages lost"
        return (
            f"{self.file}: {what} (bytes {self.offset}-{self.end}) damaged ({self.error}): "
            f"skipped{lost}"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "chunks": self.chunks,
            "offset": self.offset,
            "end": self.end,
            "error": self.error,
            "messages_lost": self.messages,
        }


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
        body = buf[off + 9 : off + 9 + length]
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
        if tail[-8:] != MCAP_MAGIC or op != _OP_FOOTER or length != 20:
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
    comp = bytes(body[32 : 32 + n]).decode("ascii", "replace")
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


def _bad_header(
    op: int, length: int, pos: int, size: int, index: McapIndex | None, expect: dict[int, int]
) -> str:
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
            if f.read(8) != MCAP_MAGIC:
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
    if len(head) == 8 and head != MCAP_MAGIC:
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


def bag_info(bag: str | os.PathLike) -> dict[str, Any]:
    """Summary of a bag; works on a truncated one too (streaming count)."""
    bag_dir, files, meta = resolve_bag_files(bag)
    out: dict[str, Any] = {
        "bag": str(bag),
        "files": [str(f) for f in files],
        "has_metadata_yaml": meta is not None,
        "complete": True,
        "topics": {},
        "message_count": 0,
        "start_ns": None,
        "end_ns": None,
        "errors": [],
        "damaged_chunks": [],
        "index": [],
    }
    topics: dict[str, dict[str, Any]] = out["topics"]
    tmin = tmax = None
    orphans: dict[tuple[str, int], tuple[int, bytes]] = {}  # messages whose channel is lost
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
                topics.setdefault(
                    rec.topic,
                    {
                        "type": s.name if s else "",
                        "count": 0,
                        "qos": rec.metadata.get("offered_qos_profiles", ""),
                    },
                )
            elif isinstance(rec, Message):
                ch = chans.get(rec.channel_id)
                if ch is None:
                    n, sample = orphans.get((str(path), rec.channel_id), (0, rec.data))
                    orphans[(str(path), rec.channel_id)] = (n + 1, sample)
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
                f"({scan.error or 'no footer'})"
            )
    _count_orphans(out, orphans, meta)
    out["errors"] += [
        f"metadata.yaml lists {name}, which is not in the bag directory"
        for name in missing_bag_files(bag_dir, meta)
    ]
    out["start_ns"], out["end_ns"] = tmin, tmax
    out["duration_s"] = (tmax - tmin) / 1e9 if tmin is not None else 0.0
    if meta:
        out["metadata_message_count"] = meta.get("message_count")
        out["ros_distro"] = meta.get("ros_distro")
    return out


def _count_orphans(
    out: dict[str, Any], orphans: dict[tuple[str, int], tuple[int, bytes]], meta: dict | None
) -> None:
    """Messages whose channel record was in a damaged chunk: counted under the topic that
    metadata.yaml defines for them (what ``laser-bag recover`` keeps), the rest named as lost."""
    found = definitions_from_metadata(meta, orphans, set(out["topics"])) if meta else {}
    out["rebuilt_channels"] = {}
    out["lost_messages"] = 0
    for (path, cid), (n, _sample) in sorted(orphans.items()):
        d = found.get((path, cid))
        if d is not None:
            t = out["topics"].setdefault(
                d["topic"], {"type": d["schema"].name, "count": 0, "qos": ""}
            )
            t["count"] += n
            out["message_count"] += n
            out["rebuilt_channels"][f"{Path(path).name}:{cid}"] = d["topic"]
        else:
            out["lost_messages"] += n
            out["errors"].append(
                f"{Path(path).name}: {n} messages on channel {cid}, whose definition is lost "
                "with a damaged chunk and not in metadata.yaml: recover cannot keep them"
            )


def definitions_from_metadata(
    meta: dict, orphans: dict[tuple[str, int], tuple[int, bytes]], seen: set[str]
) -> dict[tuple[str, int], dict[str, Any]]:
    """Channel definitions for messages whose channel record was lost, from ``metadata.yaml``.

    ``metadata.yaml`` lists each topic with its type and offered QoS, in the order the writer
    registered them (channel ids 1, 2, ...). For each orphan channel id the candidates are the
    topics not defined elsewhere in the bag (``seen``) whose type a sample message decodes as
    (rosbags' typestore of the ROS 2 definitions); the topic at the id's place in the list is
    taken when it is one of them, else the only candidate; an ambiguous id stays lost."""
    topics = [t.get("topic_metadata") or {} for t in meta.get("topics_with_message_count") or []]
    out: dict[tuple[str, int], dict[str, Any]] = {}
    taken = set(seen)
    for (path, cid), (_n, sample) in sorted(orphans.items()):
        fits = [
            (i, t)
            for i, t in enumerate(topics)
            if t.get("name") not in taken and _decodes(sample, str(t.get("type", "")))
        ]
        pick = next((t for i, t in fits if i == cid - 1), None)
        if pick is None and len(fits) == 1:
            pick = fits[0][1]
        if pick is None:
            continue
        taken.add(pick["name"])
        out[(path, cid)] = _definition(pick, cid)
    return out


def _decodes(data: bytes, type_name: str) -> bool:
    try:
        typestore().deserialize_cdr(bytes(data), normalise_type(type_name))
    except Exception:  # noqa: BLE001  (unknown type, bytes of another type)
        return False
    return True


def _definition(topic: dict[str, Any], cid: int) -> dict[str, Any]:
    """A schema and channel record for ``topic`` (metadata.yaml's ``topic_metadata``)."""
    type_name = normalise_type(str(topic["type"]))
    msgdef, _ = typestore().generate_msgdef(type_name, ros_version=2)
    qos = topic.get("offered_qos_profiles") or []
    qos_yaml = qos if isinstance(qos, str) else yaml.safe_dump(qos, sort_keys=False)
    metadata = {"offered_qos_profiles": qos_yaml}
    thash = topic.get("type_description_hash") or type_hash(type_name)
    if thash:
        metadata["topic_type_hash"] = thash
    schema = Schema(id=cid, name=type_name, encoding="ros2msg", data=msgdef.encode())
    channel = Channel(
        id=cid, topic=str(topic["name"]), message_encoding="cdr", schema_id=cid, metadata=metadata
    )
    return {"topic": channel.topic, "schema": schema, "channel": channel}
