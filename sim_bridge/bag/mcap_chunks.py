"""An MCAP writer whose every chunk can be decoded on its own.

`mcap.writer.Writer` puts a schema and a channel record in the chunk that is open when they are
registered, and nowhere else until the summary. A bag cut short by a crash has no summary: if the
one chunk holding those records is damaged, every message of the file loses its definition
(a recovery kept 11 of 1,764 messages that way). Here a chunk starts each channel it carries with
that channel's schema and channel records (the MCAP specification allows them to repeat; readers
key them by id), so a damaged chunk costs its own messages alone.

The layout is otherwise what `mcap.writer.Writer` writes: magic, header, chunks each followed by
their message indexes, metadata records, data end, the summary (schemas, channels, statistics,
chunk and metadata indexes, summary offsets), footer, magic. Records come from `mcap.records`
(the library's public record classes); only the chunk bookkeeping is ours. The caller decides
when a chunk closes (`flush`): `sim_bridge.bag.writer.BagWriter` bounds what a crash can lose.
"""

from __future__ import annotations

import struct
import zlib
from collections import OrderedDict
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from sim_bridge.bag.format import MCAP_MAGIC

__all__ = ["SelfContainedChunkWriter"]


def _compressor(compression: str | None):
    if compression in (None, "", "none"):
        return "", lambda b: b
    if compression == "zstd":
        import zstandard

        return "zstd", zstandard.ZstdCompressor().compress
    if compression == "lz4":
        import lz4.frame

        return "lz4", lz4.frame.compress
    raise ValueError(f"compression must be None, 'zstd' or 'lz4', not {compression!r}")


def _record_size(record) -> int:
    b = RecordBuilder()
    record.write(b)
    return b.count


class SelfContainedChunkWriter:
    """Chunked, indexed MCAP on ``stream`` (anything with ``write`` and ``tell``)."""

    def __init__(self, stream: BinaryIO, compression: str | None = None):
        self._stream = stream
        self._compression, self._compress = _compressor(compression)
        self._schemas: OrderedDict[int, Schema] = OrderedDict()
        self._channels: OrderedDict[int, Channel] = OrderedDict()
        self._record_bytes: dict[int, int] = {}  # channel id -> its schema + channel records
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(
            attachment_count=0,
            channel_count=0,
            channel_message_counts={},
            chunk_count=0,
            message_count=0,
            metadata_count=0,
            message_start_time=0,
            message_end_time=0,
            schema_count=0,
        )
        self._reset_chunk()

    # ------------------------------------------------------------------ the open chunk
    def _reset_chunk(self) -> None:
        self._chunk = RecordBuilder()
        self._chunk_schemas: set[int] = set()
        self._chunk_channels: set[int] = set()
        self._chunk_index: dict[int, MessageIndex] = {}
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0

    @property
    def open_chunk_bytes(self) -> int:
        """Bytes of records in the open chunk (messages and the definitions they need)."""
        return self._chunk.count

    def definition_bytes(self, channel_id: int) -> int:
        """Bytes the open chunk still needs for ``channel_id``'s definitions before its next
        message (0 once the chunk carries them)."""
        return 0 if channel_id in self._chunk_channels else self._record_bytes[channel_id]

    # ------------------------------------------------------------------ records
    def _write(self, record) -> None:
        b = RecordBuilder()
        record.write(b)
        self._stream.write(b.end())

    def start(self, profile: str, library: str) -> None:
        self._stream.write(MCAP_MAGIC)
        self._write(Header(profile=profile, library=library))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        self._schemas[sid] = Schema(id=sid, name=name, encoding=encoding, data=bytes(data))
        self._stats.schema_count += 1
        return sid

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        cid = len(self._channels) + 1
        ch = Channel(
            id=cid,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels[cid] = ch
        self._stats.channel_count += 1
        schema = self._schemas.get(schema_id)
        self._record_bytes[cid] = _record_size(ch) + (_record_size(schema) if schema else 0)
        return cid

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        ch = self._channels[channel_id]
        if channel_id not in self._chunk_channels:  # this chunk's first message of the channel
            if ch.schema_id and ch.schema_id not in self._chunk_schemas:
                self._schemas[ch.schema_id].write(self._chunk)
                self._chunk_schemas.add(ch.schema_id)
            ch.write(self._chunk)
            self._chunk_channels.add(channel_id)
        offset = self._chunk.count
        Message(
            channel_id=channel_id,
            log_time=log_time,
            data=data,
            publish_time=publish_time,
            sequence=sequence,
        ).write(self._chunk)
        index = self._chunk_index.setdefault(channel_id, MessageIndex(channel_id, []))
        index.records.append((log_time, offset))
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        self._chunk_start = min(self._chunk_start, log_time)
        self._chunk_end = max(self._chunk_end, log_time)
        self._chunk_messages += 1
        st = self._stats
        st.message_start_time = (
            log_time if st.message_count == 0 else min(st.message_start_time, log_time)
        )
        st.message_end_time = max(st.message_end_time, log_time)
        st.message_count += 1
        st.channel_message_counts[channel_id] = st.channel_message_counts.get(channel_id, 0) + 1

    def flush(self) -> None:
        """Close the open chunk (if it holds a message): the chunk record, then its message
        indexes, each written to the stream in one call."""
        if self._chunk_messages == 0:
            return
        raw = self._chunk.end()
        data = self._compress(raw)
        chunk = Chunk(
            compression=self._compression,
            data=data,
            message_start_time=self._chunk_start,
            message_end_time=self._chunk_end,
            uncompressed_crc=zlib.crc32(raw),
            uncompressed_size=len(raw),
        )
        b = RecordBuilder()
        chunk.write(b)
        chunk_bytes = b.end()
        start = self._stream.tell()
        index_start = start + len(chunk_bytes)
        ib = RecordBuilder()
        offsets = {}
        for cid, idx in self._chunk_index.items():
            offsets[cid] = index_start + ib.count
            idx.write(ib)
        index_bytes = ib.end()
        self._stream.write(chunk_bytes + index_bytes)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=start,
                chunk_length=len(chunk_bytes),
                message_index_offsets=offsets,
                message_index_length=len(index_bytes),
                compression=self._compression,
                compressed_size=len(data),
                uncompressed_size=len(raw),
            )
        )
        self._stats.chunk_count += 1
        self._reset_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._stream.tell()
        b = RecordBuilder()
        Metadata(name=name, metadata=dict(data)).write(b)
        record = b.end()
        self._stream.write(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))
        self._stats.metadata_count += 1

    def finish(self) -> None:
        """The open chunk, data end, the summary and the footer."""
        self.flush()
        self._write(DataEnd(data_section_crc=0))
        summary_start = self._stream.tell()
        b = RecordBuilder()
        offsets: list[SummaryOffset] = []
        groups = (
            (Opcode.SCHEMA, list(self._schemas.values())),
            (Opcode.CHANNEL, list(self._channels.values())),
            (Opcode.STATISTICS, [self._stats]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes),
            (Opcode.METADATA_INDEX, self._metadata_indexes),
        )
        for opcode, records in groups:
            if not records:
                continue
            group_start = b.count
            for rec in records:
                rec.write(b)
            offsets.append(
                SummaryOffset(opcode, summary_start + group_start, b.count - group_start)
            )
        offset_start = summary_start + b.count
        for off in offsets:
            off.write(b)
        summary = b.end()
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, offset_start),
            zlib.crc32(summary),
        )
        self._stream.write(summary)
        self._write(
            Footer(summary_start=summary_start, summary_offset_start=offset_start, summary_crc=crc)
        )
        self._stream.write(MCAP_MAGIC)
