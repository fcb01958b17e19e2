"""``laser-bag recover``: every complete message of a cut or damaged bag, rewritten into a new
valid, indexed bag (the source is never changed)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Schema

from laser_train.safe_paths import refuse_output_over_source
from sim_bridge.bag.format import type_hash
from sim_bridge.bag.reader import (
    DamagedChunk,
    FrameScan,
    definitions_from_metadata,
    iter_stream_records,
    resolve_bag_files,
)
from sim_bridge.bag.writer import BagWriter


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
    # messages whose channel record is lost: (file, channel id) -> (count, a sample's bytes)
    orphans: dict[tuple[str, int], tuple[int, bytes]] = field(default_factory=dict)
    channels_seen: set[str] = field(default_factory=set)  # topics with a channel record
    # channels defined from metadata.yaml: "file:channel id" -> topic
    rebuilt: dict[str, str] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.messages.values())

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source,
            "out_dir": self.out_dir,
            "files": self.files,
            "complete": self.complete,
            "messages": self.messages,
            "total": self.total,
            "expected": self.expected,
            "bytes_total": self.bytes_total,
            "bytes_recovered": self.bytes_recovered,
            "errors": self.errors,
            "damaged_chunks": [d.to_dict() for d in self.damaged],
            "rebuilt_channels": self.rebuilt,
            "lost_messages": sum(n for n, _ in self.orphans.values()),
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
        for where, topic in sorted(self.rebuilt.items()):
            lines.append(f"  channel {where} defined from metadata.yaml: {topic}")
        for e in self.errors:
            lines.append(f"  stopped at: {e}")
        return "\n".join(lines)


def _copy_channel(w: BagWriter, rec: Channel, sch: Schema | None, known: dict[tuple, int]) -> int:
    """The channel id in the new bag ``w`` for the source channel ``rec`` (with its schema
    ``sch``): registered once per distinct (topic, schema, encoding, metadata), as the source
    had it; ``known`` maps those keys to the ids already given."""
    sname = sch.name if sch else ""
    key = (
        rec.topic,
        sname,
        sch.encoding if sch else "",
        bytes(sch.data) if sch else b"",
        rec.message_encoding,
        tuple(sorted(rec.metadata.items())),
    )
    if key not in known:
        with w._lock:
            cid = w._add_channel_raw(
                rec.topic,
                sname,
                sch.encoding if sch else "",
                bytes(sch.data) if sch else b"",
                rec.metadata,
                rec.message_encoding,
            )
            qos = rec.metadata.get("offered_qos_profiles", "")
            thash = rec.metadata.get("topic_type_hash") or (type_hash(sname) if sname else "")
            w._register(rec.topic, sname, cid, qos, thash)
        known[key] = cid
    return known[key]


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
    complete record, skipping each damaged chunk (named in ``report.damaged``), re-registers
    the same schemas and channels (topic, schema name/encoding/data, channel metadata) and
    copies every message (log/publish time, sequence, bytes) into a new bag at ``out_dir``
    (default: ``<bag>_recovered`` beside the input), indexed and with a footer and
    ``metadata.yaml``.

    A message whose channel record was in a damaged chunk (a bag written before each chunk
    carried its own definitions) is not lost: the bag's ``metadata.yaml`` names its topics and
    types, in channel order, and the ROS 2 message definitions tell which of them its bytes
    decode as (``sim_bridge.bag.reader.definitions_from_metadata``); the bag is then read a
    second time with those definitions. Returns a :class:`RecoveryReport`.
    """
    src = Path(bag_dir_or_mcap)
    bag_dir, files, meta = resolve_bag_files(src)
    if out_dir is None:
        base = bag_dir if bag_dir is not None else src.with_suffix("")
        out_dir = base.with_name(base.name + "_recovered")
    out = Path(out_dir)
    # the source is never changed: not replaced (--overwrite), not written into
    refuse_output_over_source(bag_dir if bag_dir is not None else src, out, "the bag")
    report = _copy(src, out, files, meta, overwrite, compression, {})
    orphans = report.orphans
    if orphans and meta:
        found = definitions_from_metadata(meta, orphans, report.channels_seen)
        if found:
            report = _copy(src, out, files, meta, True, compression, found)
            report.rebuilt = {f"{Path(p).name}:{cid}": d["topic"] for (p, cid), d in found.items()}
    for (path, c), (n, _sample) in sorted(report.orphans.items()):
        report.errors.append(
            f"{Path(path).name}: {n} messages on channel {c}, whose definition is lost (not kept)"
        )
    return report


def _copy(
    src: Path,
    out: Path,
    files: list[Path],
    meta: dict | None,
    overwrite: bool,
    compression: str | None,
    rebuilt: dict[tuple[str, int], dict[str, Any]],
) -> RecoveryReport:
    """One pass over ``files`` into a new bag at ``out``; ``rebuilt``: definitions of channels
    whose records were lost, by (file, channel id)."""
    report = RecoveryReport(source=str(src), out_dir=str(out), files=[str(f) for f in files])
    if meta:
        report.expected = {
            t["topic_metadata"]["name"]: int(t.get("message_count", 0))
            for t in meta.get("topics_with_message_count", []) or []
        }
    custom = dict((meta or {}).get("custom_data") or {})
    custom.setdefault("recovered_from", str(src))
    w = BagWriter(
        out,
        overwrite=overwrite,
        compression=compression,
        custom_data=custom,
        background_flush=False,
        flush_every_s=3600.0,
        flush_every_n=1 << 30,
    )
    try:
        chan_key_to_id: dict[tuple, int] = {}
        for path in files:
            _copy_file(w, path, report, chan_key_to_id, rebuilt)
        report.messages = {t: n for t, n in w.counts.items()}
    except BaseException:
        w.close()
        raise
    w.close()
    return report


def _copy_file(
    w: BagWriter,
    path: Path,
    report: RecoveryReport,
    known: dict[tuple, int],
    rebuilt: dict[tuple[str, int], dict[str, Any]],
) -> None:
    schemas: dict[int, Schema] = {}
    chan_map: dict[int, int] = {}
    for (p, cid), d in rebuilt.items():
        if p == str(path):
            chan_map[cid] = _copy_channel(w, d["channel"], d["schema"], known)
    scan = FrameScan(path)
    for rec in iter_stream_records(path, scan):
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            report.channels_seen.add(rec.topic)
            if rec.id not in chan_map:
                chan_map[rec.id] = _copy_channel(w, rec, schemas.get(rec.schema_id), known)
        elif isinstance(rec, Message):
            cid = chan_map.get(rec.channel_id)
            if cid is None:  # its channel record was lost (a damaged chunk, no index)
                n, sample = report.orphans.get((str(path), rec.channel_id), (0, rec.data))
                report.orphans[(str(path), rec.channel_id)] = (n + 1, sample)
                continue
            w.write(cid, rec.data, rec.log_time, rec.publish_time, sequence=rec.sequence)
    report.bytes_total += scan.bytes_total
    report.bytes_recovered += scan.bytes_ok - sum(d.end - d.offset for d in scan.damaged)
    report.damaged += scan.damaged
    if not scan.complete:
        report.complete = False
        report.errors.append(f"{path.name} @ byte {scan.bytes_ok}: {scan.error or 'no footer'}")
