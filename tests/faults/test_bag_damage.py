"""A flipped byte costs only the chunk it is in: `laser-bag info`, `laser-bag recover` and
`laser-analyze` skip and name the damaged chunk and keep every intact one (by the summary's
chunk index when it is intact, by scanning otherwise)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from sim_bridge.analysis.cdr import decode_diagnostic_array
from sim_bridge.analysis.cli import main as analyze_main
from support.synth_bags import write_rollout_bag
from sim_bridge.bag import bag_info, recover
from sim_bridge.bag.cli import main as bag_main

EPISODES = [
    {
        "length": 20 + 3 * i,
        "success_at": (12 + i) if i % 2 else None,
        "task": "task1",
        "seed": 100 + i,
    }
    for i in range(8)
]


def _layout(mcap: Path) -> list[dict]:
    """Per chunk of the pristine file (mcap's own reader): byte range, message count and the
    episode numbers of the /sim/episode summaries in it."""
    out, chans = [], {}
    with open(mcap, "rb") as f:
        pos = 8
        for rec in StreamReader(f, emit_chunks=True).records:
            end = f.tell()
            if isinstance(rec, Chunk):
                recs = breakup_chunk(rec)
                chans.update({c.id: c.topic for c in recs if isinstance(c, Channel)})
                msgs = [m for m in recs if isinstance(m, Message)]
                eps = []
                for m in msgs:
                    if chans[m.channel_id] == "/sim/episode":
                        _stamp, st = decode_diagnostic_array(m.data, 0, len(m.data))
                        eps.append(int(st[0][4]["episode"]))
                out.append({"start": pos, "end": end, "messages": len(msgs), "episodes": eps})
            pos = end
    return out


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    d = tmp_path_factory.mktemp("damage") / "run"
    write_rollout_bag(d, EPISODES, seed=3, writer_kwargs={"chunk_size": 4096})
    layout = _layout(d / "run_0.mcap")
    assert len(layout) >= 8 and sum(len(c["episodes"]) for c in layout) == len(EPISODES)
    return d, layout


def _damaged_copy(pristine, tmp_path: Path, chunk: int, where: str, *, summary: bool) -> Path:
    """A copy with one byte of chunk ``chunk`` (1-based) flipped: in its content ("content") or
    in its record length ("length"); ``summary=False`` also cuts off everything after the last
    chunk's message indexes (a recorder killed before its close: no footer, no index)."""
    src, layout = pristine
    dst = tmp_path / f"bag_{chunk}_{where}"
    shutil.copytree(src, dst)
    mcap = dst / "run_0.mcap"
    data = bytearray(mcap.read_bytes())
    c = layout[chunk - 1]
    i = (c["start"] + c["end"]) // 2 if where == "content" else c["start"] + 6
    data[i] ^= 0xFF
    if not summary:
        data = data[: layout[-1]["end"] + 100]
    mcap.write_bytes(bytes(data))
    return dst


CASES = [
    (1, "content", True),
    (4, "content", True),
    (3, "length", True),
    (4, "content", False),
    (3, "length", False),
]


@pytest.mark.parametrize("chunk,where,summary", CASES)
def test_info_names_the_damaged_chunk_and_counts_the_rest(
    pristine, tmp_path, capsys, chunk, where, summary
):
    _src, layout = pristine
    bag = _damaged_copy(pristine, tmp_path, chunk, where, summary=summary)
    total = sum(c["messages"] for c in layout)
    info = bag_info(bag)
    assert [d["chunks"] for d in info["damaged_chunks"]] == [[chunk]]
    assert info["message_count"] == total - layout[chunk - 1]["messages"]
    assert info["complete"] is summary
    assert bag_main(["info", str(bag)]) == 0
    state = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("state:"))
    assert "DAMAGED" in state and f"chunk {chunk}" in state
    assert ("no footer" in state) is (not summary)  # the footer is there: it is not missing


@pytest.mark.parametrize("chunk,where,summary", CASES)
def test_recover_keeps_every_intact_chunk(pristine, tmp_path, capsys, chunk, where, summary):
    _src, layout = pristine
    bag = _damaged_copy(pristine, tmp_path, chunk, where, summary=summary)
    rep = recover(bag, tmp_path / "fixed")
    kept = sum(c["messages"] for c in layout) - layout[chunk - 1]["messages"]
    assert rep.total == kept
    assert [d.chunks for d in rep.damaged] == [[chunk]]
    if summary:  # the index says how many messages the damaged chunk held
        assert rep.damaged[0].messages == layout[chunk - 1]["messages"]
    fixed = bag_info(tmp_path / "fixed")
    assert fixed["complete"] and not fixed["damaged_chunks"] and fixed["message_count"] == kept
    assert bag_main(["recover", str(bag), "--out", str(tmp_path / "again"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["total"] == kept and doc["damaged_chunks"][0]["chunks"] == [chunk]


@pytest.mark.parametrize("chunk,where,summary", CASES)
def test_analyze_reports_the_episodes_of_intact_chunks(
    pristine, tmp_path, capsys, chunk, where, summary
):
    _src, layout = pristine
    bag = _damaged_copy(pristine, tmp_path, chunk, where, summary=summary)
    assert analyze_main([str(bag), "--json"]) == 0
    cap = capsys.readouterr()
    r = json.loads(cap.out)["bags"][0]
    intact = sorted(e for i, c in enumerate(layout) if i != chunk - 1 for e in c["episodes"])
    assert sorted(e["episode"] for e in r["episodes"]) == intact
    assert (
        r["recovered_messages"]
        == sum(c["messages"] for c in layout) - layout[chunk - 1]["messages"]
    )
    assert [d["chunks"] for d in r["damaged_chunks"]] == [[chunk]]
    assert f"chunk {chunk} " in cap.err and "damaged" in cap.err
    assert analyze_main([str(bag)]) == 0
    assert f"DAMAGED: skipped run_0.mcap chunk {chunk}" in capsys.readouterr().out


def test_damaged_summary_falls_back_to_scanning(pristine, tmp_path):
    """A flipped byte in the summary (its CRC fails): no index, every chunk read by scanning,
    and the diagnosis says the footer is there but the index is not usable."""
    src, layout = pristine
    dst = tmp_path / "bag"
    shutil.copytree(src, dst)
    mcap = dst / "run_0.mcap"
    data = bytearray(mcap.read_bytes())
    data[len(data) - 60] ^= 0xFF  # inside the summary, before the footer
    mcap.write_bytes(bytes(data))
    info = bag_info(dst)
    assert info["message_count"] == sum(c["messages"] for c in layout)
    assert info["index"] == ["summary CRC mismatch"] and not info["damaged_chunks"]


@pytest.mark.parametrize("where", ["content", "length"])
def test_a_killed_bag_whose_first_chunk_is_damaged_loses_that_chunk_alone(
    pristine, tmp_path, where
):
    """Cut as a SIGKILL leaves it (no summary, no index) and one byte flipped in the first
    chunk, the one that used to carry every schema and channel record: recover kept 11 of 1,764
    messages. Each chunk now carries the definitions of its channels."""
    _src, layout = pristine
    bag = _damaged_copy(pristine, tmp_path, 1, where, summary=False)
    kept = sum(c["messages"] for c in layout) - layout[0]["messages"]
    info = bag_info(bag)
    rep = recover(bag, tmp_path / "fixed")
    assert rep.total == kept == info["message_count"]  # info promises what recover does
    assert not rep.orphans and info["lost_messages"] == 0
    assert bag_info(tmp_path / "fixed")["message_count"] == kept


def _old_style_copy(pristine, dst: Path) -> list[int]:
    """The pristine bag rewritten the way bags were written before (mcap's own Writer: every
    schema and channel record in the first chunk only), chunk for chunk, with its metadata.yaml;
    returns the messages per chunk."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    src, _layout = pristine
    shutil.copytree(src, dst)
    mcap = dst / "run_0.mcap"
    with open(src / "run_0.mcap", "rb") as f:
        msgs = list(make_reader(f).iter_messages(log_time_order=False))
    per_chunk = []
    with open(mcap, "wb") as out:
        w = Writer(out, chunk_size=1 << 40, compression=CompressionType.NONE)
        w.start(profile="ros2", library="old")
        ids: dict[str, int] = {}
        for schema, channel, _m in msgs:  # all definitions first: they land in chunk 1
            if channel.topic not in ids:
                sid = w.register_schema(schema.name, schema.encoding, schema.data)
                ids[channel.topic] = w.register_channel(
                    channel.topic, channel.message_encoding, sid, channel.metadata
                )
        for k, (_s, channel, m) in enumerate(msgs):
            w.add_message(ids[channel.topic], m.log_time, m.data, m.publish_time, m.sequence)
            if k % 40 == 39:
                w.flush()
                per_chunk.append(40)
        w.flush()
        if len(msgs) % 40:
            per_chunk.append(len(msgs) % 40)
        w.finish()
    return per_chunk


def test_an_old_bag_whose_definitions_are_lost_is_rebuilt_from_metadata_yaml(pristine, tmp_path):
    """A bag written before each chunk carried its definitions: the first chunk damaged, no
    summary. The channel ids are mapped back to topics with metadata.yaml and the ROS 2
    message definitions: at least 90% of the intact chunks' messages come back."""
    bag = tmp_path / "old"
    per_chunk = _old_style_copy(pristine, bag)
    layout = _layout(bag / "run_0.mcap")
    assert [c["messages"] for c in layout] == per_chunk
    data = bytearray((bag / "run_0.mcap").read_bytes())
    data[(layout[0]["start"] + layout[0]["end"]) // 2] ^= 0xFF
    (bag / "run_0.mcap").write_bytes(bytes(data[: layout[-1]["end"] + 100]))
    intact = sum(per_chunk) - per_chunk[0]
    rep = recover(bag, tmp_path / "fixed")
    assert rep.total >= 0.9 * intact, (rep.total, intact, rep.errors)
    assert rep.rebuilt and all(t.startswith("/") for t in rep.rebuilt.values())
    info = bag_info(bag)
    assert info["message_count"] == rep.total and info["rebuilt_channels"] == rep.rebuilt
    fixed = bag_info(tmp_path / "fixed")
    assert fixed["complete"] and fixed["message_count"] == rep.total
    # the rebuilt channels read back with their topics' types: the analysis finds the episodes
    assert analyze_main([str(tmp_path / "fixed"), "--json"]) == 0


@pytest.mark.parametrize("where", ["same", "inside", "parent", "file"])
def test_recover_never_writes_over_or_into_its_source(pristine, tmp_path, capsys, where):
    """`laser-bag recover run --out run --overwrite` deleted the recording it was asked to save
    (0 messages recovered, exit 0); an --out inside the bag changed the source."""
    src, layout = pristine
    bag = tmp_path / "run"
    shutil.copytree(src, bag)
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    arg, out = {
        "same": (bag, bag),
        "inside": (bag, bag / "fixed"),
        "parent": (bag, tmp_path),
        "file": (bag / "run_0.mcap", bag),
    }[where]
    assert bag_main(["recover", str(arg), "--out", str(out), "--overwrite"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the bag it is made from" in err[0], err
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before
