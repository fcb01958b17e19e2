"""laser-analyze on synthetic rollout bags with known episodes, latencies and actions."""

from __future__ import annotations

import csv
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from sim_bridge.analysis import analyze_bag, wilson_interval
from sim_bridge.analysis.cli import main
from sim_bridge.analysis.mcapstream import McapStream
from sim_bridge.analysis.report import clean
from support.synth_bags import typestore, write_rollout_bag

EPISODES = [
    {"length": 30, "success_at": 17, "task": "task1", "seed": 11},
    {"length": 25, "success_at": None, "task": "task2", "seed": 12, "rejected_actions": 2},
    {"length": 40, "success_at": 33, "task": "task1", "seed": 13, "timeout_steps": 3},
    {"length": 22, "success_at": None, "task": "task2", "seed": 14},
    {"length": 50, "success_at": 9, "task": "task3", "seed": 15, "rejected_actions": 1},
]


@pytest.fixture(scope="module")
def bag(tmp_path_factory, enc):
    d = tmp_path_factory.mktemp("bags")
    truth = write_rollout_bag(
        d / "run",
        EPISODES,
        h=4,
        action_dim=3,
        seed=5,
        encoder=enc,
        writer_kwargs={"chunk_size": 4096},
    )
    return d / "run", truth


def _wilson_ref(k, n):
    """Wilson 95% bounds as the roots of (k/n - p)^2 = z^2 p (1 - p) / n (independent form)."""
    from scipy.stats import norm

    z2 = norm.ppf(0.975) ** 2
    ph = k / n
    # (1 + z2/n) p^2 - (2 ph + z2/n) p + ph^2 = 0
    roots = np.roots([1 + z2 / n, -(2 * ph + z2 / n), ph * ph])
    return sorted(float(np.real(x)) for x in roots)


def _json(capsys, argv):
    assert main(argv) == 0
    cap = capsys.readouterr()
    return json.loads(cap.out), cap.err


def _check_report(r, truth):
    eps = r["episodes"]
    assert [e["episode"] for e in eps] == list(range(len(EPISODES)))
    for e, t in zip(eps, truth["episodes"]):
        for k in ("task", "seed", "length", "success", "rejected_actions", "timeouts"):
            assert e[k] == t[k], k
        assert e["return"] == pytest.approx(t["return"], abs=1e-9)
        if t["success"]:
            assert e["time_to_success"] == t["time_to_success"]
        else:
            assert e["time_to_success"] is None or math.isnan(e["time_to_success"])
        assert e["agrees_with_steps"] is True
    s = r["success"]
    assert (s["episodes"], s["successes"]) == (5, 3)
    assert s["rate"] == pytest.approx(0.6)
    assert s["ci95"] == pytest.approx(_wilson_ref(3, 5), abs=1e-9)
    assert s["by_task"]["task1"]["successes"] == 2 and s["by_task"]["task2"]["successes"] == 0
    lat = np.array(truth["latencies_ms"])
    L = r["latency"]["observation_to_action_ms"]
    assert L["count"] == len(lat) == truth["chunks"]
    for k, q in (("p50", 50), ("p95", 95), ("p99", 99)):
        assert L[k] == pytest.approx(np.percentile(lat, q), abs=1e-6)
    assert L["mean"] == pytest.approx(lat.mean(), abs=1e-6)
    assert L["max"] == pytest.approx(400.0)  # the late chunk of episode 2
    assert r["latency"]["unanswered_observations"] == 0
    pr = r["latency"]["policy_reported"]
    assert pr["laser_policy_node/latency_ms_mean"]["last"] == 7.5
    a = r["actions"]
    assert a["chunks"] == truth["chunks"] and a["action_dim"] == 3 and a["horizon"]["mode"] == 4
    for d in a["per_dim"]:
        i = d["dim"]
        assert d["mean"] == pytest.approx(truth["action_mean"][i], abs=1e-9)
        assert d["std"] == pytest.approx(truth["action_std"][i], abs=1e-9)
        assert d["saturation_frac"] == pytest.approx(truth["saturation_frac"][i], abs=1e-12)
    u = r["chunk_usage"]
    assert {int(k): v for k, v in u["histogram"].items()} == truth["usage_hist"]
    assert u["policy_steps"] == truth["policy_steps"]
    assert u["timeout_hold_steps"] == truth["timeout_steps"] == 3
    ap = r["applied_actions"]
    assert (
        ap["steps"] == truth["policy_steps"] + 3
        and ap["steps_without_action"] == 0
        and ap["bad"] == 0
    )
    assert ap["max_abs"] == pytest.approx(1.0)  # the synthetic chunks saturate
    # every policy step applied its chunk's point (the late chunk of episode 2 is recorded too)
    assert ap["equal_to_chunk"] == truth["policy_steps"] and ap["differs_from_chunk"] == 0
    assert ap["chunk_not_in_bag"] == 0
    rj = r["rejections"]
    assert rj["episode_rejected_actions"] == 3 and rj["episode_timeouts"] == 3
    assert (
        rj["diagnostics_counters"]["laser_policy_node"]["rejected_inputs"]
        == truth["policy_rejected_inputs"]
    )
    assert r["topics_missing"] == [] and r["topics_ignored"] == ["/extra/chatter"]
    assert r["complete"] and not r["truncated"]


def test_report_values_equal_truth(bag):
    path, truth = bag
    r, an = analyze_bag(path)
    _check_report(r, truth)
    assert r["warnings"] == []
    tr = an.traces()
    assert tr["episode"] == 0
    np.testing.assert_array_equal(tr["actions"], truth["first_episode_actions"])
    np.testing.assert_allclose(tr["effector"], truth["first_episode_effector"])


def test_json_document(bag, capsys):
    path, truth = bag
    doc, err = _json(capsys, [str(path), "--json"])
    assert set(doc) == {"schema", "bags", "comparison", "warnings"}
    assert doc["schema"] == "laser-analyze/1"
    _check_report(doc["bags"][0], truth)
    c = doc["comparison"][0]
    assert c["episodes"] == 5 and c["success_rate"] == pytest.approx(0.6)
    assert err == ""


def test_text_table(bag, capsys):
    path, truth = bag
    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    lo, hi = _wilson_ref(3, 5)
    assert f"success rate   3/5 = 60.0%  (95% Wilson CI {lo:.1%} .. {hi:.1%})" in out
    lines = [ln.split() for ln in out.splitlines()]
    rows = [ln for ln in lines if ln and ln[0].isdigit() and len(ln) == 10]
    assert len(rows) == 5
    for row, t in zip(rows, truth["episodes"]):
        assert int(row[0]) == t["episode"] and row[1] == t["task"] and int(row[3]) == t["length"]
        assert float(row[4]) == pytest.approx(t["return"], abs=5e-4)
        assert row[5] == ("yes" if t["success"] else "no") and row[9] == "ok"
    assert "policy latency" in out and "chunk usage" in out and "rejected/dropped" in out


def test_csv_file_and_dir(bag, tmp_path, capsys):
    path, truth = bag
    assert main([str(path), "--csv", str(tmp_path / "eps.csv")]) == 0
    with open(tmp_path / "eps.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5
    for row, t in zip(rows, truth["episodes"]):
        assert int(row["episode"]) == t["episode"] and row["task"] == t["task"]
        assert int(row["length"]) == t["length"] and int(row["success"]) == t["success"]
        assert float(row["return"]) == t["return"]
        assert float(row["recomputed_return"]) == pytest.approx(t["return"], abs=1e-9)
        tts = float(row["time_to_success"])
        assert (math.isnan(tts) and not t["success"]) or tts == t["time_to_success"]
    assert main([str(path), "--csv", str(tmp_path / "out")]) == 0
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["actions.csv", "episodes.csv", "latency.csv", "summary.csv"]
    with open(tmp_path / "out" / "latency.csv") as f:
        lat = [float(r["latency_ms"]) for r in csv.DictReader(f)]
    assert lat == pytest.approx(truth["latencies_ms"], abs=1e-9)
    with open(tmp_path / "out" / "summary.csv") as f:
        summ = list(csv.DictReader(f))
    assert float(summ[0]["success_rate"]) == pytest.approx(0.6)
    capsys.readouterr()


def _png_ok(p: Path):
    b = p.read_bytes()
    return b[:8] == b"\x89PNG\r\n\x1a\n" and len(b) > 2000


def test_plots(bag, tmp_path, capsys):
    path, _ = bag
    assert main([str(path), "--plots", str(tmp_path / "plots"), "--episode", "2"]) == 0
    names = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert names == ["actions_ep2.png", "effector_ep2.png", "episodes.png", "latency_hist.png"]
    assert all(_png_ok(p) for p in (tmp_path / "plots").iterdir())
    capsys.readouterr()


def _chunk_end_counts(mcap: Path):
    from mcap.records import Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    out = []
    with open(mcap, "rb") as f:
        for rec in StreamReader(f, emit_chunks=True).records:
            if isinstance(rec, Chunk):
                out.append((f.tell(), sum(isinstance(x, Message) for x in breakup_chunk(rec))))
    return out


def test_truncated_copy_reads_with_warning(bag, tmp_path, capsys):
    path, truth = bag
    src = path / "run_0.mcap"
    data = src.read_bytes()
    cut = int(len(data) * 0.6)
    d = tmp_path / "cut"
    d.mkdir()
    shutil.copy(path / "metadata.yaml", d)
    (d / "run_0.mcap").write_bytes(data[:cut])
    expected = sum(n for end, n in _chunk_end_counts(src) if end <= cut)
    doc, err = _json(capsys, [str(d), "--json"])
    r = doc["bags"][0]
    assert r["truncated"] and not r["complete"]
    assert r["recovered_messages"] == expected
    assert "truncated" in err and f"recovered {expected} complete messages" in err
    assert f"metadata.yaml lists {truth['message_count']}" in err
    # the finished episodes before the cut are intact; the cut one is unfinished
    n = len(r["episodes"])
    assert 0 < n < 5
    for e, t in zip(r["episodes"], truth["episodes"]):
        assert e["length"] == t["length"] and e["return"] == pytest.approx(t["return"])
    assert r["incomplete_episodes"] and r["incomplete_episodes"][0]["episode"] == n
    # and the text mode says so as well
    assert main([str(d)]) == 0
    assert "TRUNCATED" in capsys.readouterr().out


def test_missing_effector_named(tmp_path, enc, capsys):
    write_rollout_bag(tmp_path / "noeff", EPISODES[:2], omit_topics=["/sim/effector"], encoder=enc)
    doc, err = _json(capsys, [str(tmp_path / "noeff"), "--json", "--plots", str(tmp_path / "p")])
    r = doc["bags"][0]
    assert r["topics_missing"] == ["/sim/effector"]
    assert "/sim/effector missing" in err
    assert any("/sim/effector" in w for w in doc["warnings"])
    assert _png_ok(tmp_path / "p" / "effector_ep0.png")  # says "no data", still a plot


# slow: two bags compared; single-bag analysis stays
@pytest.mark.slow
def test_compare_two_bags(tmp_path, enc, capsys):
    write_rollout_bag(tmp_path / "ckpt_a", EPISODES, seed=1, encoder=enc)
    write_rollout_bag(
        tmp_path / "ckpt_b",
        [dict(e, success_at=None) for e in EPISODES[:3]],
        seed=2,
        encoder=enc,
        latency_ms=(40.0, 60.0),
    )
    args = [str(tmp_path / "ckpt_a"), str(tmp_path / "ckpt_b")]
    doc, _ = _json(
        capsys, args + ["--json", "--plots", str(tmp_path / "p"), "--csv", str(tmp_path / "c")]
    )
    comp = doc["comparison"]
    assert [c["label"] for c in comp] == ["ckpt_a", "ckpt_b"]
    assert comp[0]["success_rate"] == pytest.approx(0.6) and comp[1]["success_rate"] == 0.0
    assert comp[1]["latency_p50_ms"] > 40 > comp[0]["latency_p50_ms"]
    assert _png_ok(tmp_path / "p" / "compare.png")
    assert _png_ok(tmp_path / "p" / "ckpt_a" / "episodes.png")
    assert _png_ok(tmp_path / "p" / "ckpt_b" / "latency_hist.png")
    with open(tmp_path / "c" / "summary.csv") as f:
        assert [r["label"] for r in csv.DictReader(f)] == ["ckpt_a", "ckpt_b"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "== comparison" in out and "ckpt_a" in out and "ckpt_b" in out


def test_bad_applied_action_is_counted_and_warned(tmp_path, enc, capsys):
    """A /sim/step recording a non-finite, out-of-range or unreadable applied action is a bad
    command the simulation got: counted, and named in a warning."""
    write_rollout_bag(
        tmp_path / "badcmd",
        EPISODES[:2],
        encoder=enc,
        applied_actions={
            3: "nan,0.0,0.0",
            4: "0.5,nan,0.0",
            5: "0.0,1.5,0.0",
            6: "0.0,0.0,-inf",
            7: "0.1,zz",
            8: "",
            9: "-1.0,1.0,0.0",
        },
    )
    doc, err = _json(capsys, [str(tmp_path / "badcmd"), "--json"])
    ap = doc["bags"][0]["applied_actions"]
    assert ap["bad"] == 6 and ap["steps_without_action"] == 0 and ap["max_abs"] == 1.0
    assert "6 applied action(s) in /sim/step" in err
    # step 9 is a valid command but not its chunk's point; the bad ones are not compared
    assert (
        ap["differs_from_chunk"] == 1
        and "1 policy step(s) in /sim/step applied an action that differs" in err
    )
    assert (
        ap["equal_to_chunk"] + ap["differs_from_chunk"] + 6 == ap["steps"]
    )  # no holds in EPISODES[:2]


def test_applied_actions_compared_when_the_chunk_is_logged_after_its_step(tmp_path, enc, capsys):
    """DDS may hand the recorder the bridge's step before the policy's chunk (seen on the DDS
    backend): those steps are compared once the chunk comes, not reported as chunks not in the
    bag."""
    truth = write_rollout_bag(
        tmp_path / "late", EPISODES[:2], encoder=enc, chunks_after_first_step=True
    )
    doc, err = _json(capsys, [str(tmp_path / "late"), "--json"])
    ap = doc["bags"][0]["applied_actions"]
    assert ap["equal_to_chunk"] == truth["policy_steps"] > 0 and ap["chunk_not_in_bag"] == 0
    assert ap["differs_from_chunk"] == 0 and ap["bad"] == 0
    # the same bag without its chunks: every policy step's chunk is not in the bag (never "equal")
    write_rollout_bag(
        tmp_path / "nochunks", EPISODES[:2], encoder=enc, omit_topics=["/laser/action_chunk"]
    )
    doc, _ = _json(capsys, [str(tmp_path / "nochunks"), "--json"])
    ap = doc["bags"][0]["applied_actions"]
    assert ap["chunk_not_in_bag"] == truth["policy_steps"] and ap["equal_to_chunk"] == 0


def test_summary_disagreement_warns(tmp_path, enc, capsys):
    eps = [dict(EPISODES[0], summary={"return": -1.0, "length": 99})] + EPISODES[1:2]
    write_rollout_bag(tmp_path / "bad", eps, encoder=enc)
    doc, err = _json(capsys, [str(tmp_path / "bad"), "--json"])
    e0 = doc["bags"][0]["episodes"][0]
    assert e0["agrees_with_steps"] is False and e0["return"] == -1.0
    assert e0["recomputed"]["length"] == 17
    assert "episode 0: /sim/episode summary disagrees with /sim/step" in err
    assert "length 99 vs 17" in err


def test_no_metadata_yaml_and_lone_mcap(bag, tmp_path, capsys):
    path, truth = bag
    d = tmp_path / "nometa"
    d.mkdir()
    shutil.copy(path / "run_0.mcap", d)
    r, _ = analyze_bag(d)
    assert clean(r["episodes"]) == clean(analyze_bag(path)[0]["episodes"])
    assert any("metadata.yaml" in w for w in r["warnings"])
    r2, _ = analyze_bag(d / "run_0.mcap")
    _check_report(r2, truth)


def test_bag_written_by_another_recorder(bag, tmp_path):
    """A bag written by rosbags' own rosbag2 writer (MCAP storage, zstd chunks, schemas
    outside/inside chunks as it does), standing in for `ros2 bag record -s mcap`."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    path, truth = bag
    ts = typestore()
    out = tmp_path / "ros2bag"
    with AnyReader([path], default_typestore=ts) as r:
        w = Writer(out, version=9, storage_plugin=StoragePlugin.MCAP)
        w.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        with w:
            conns = {
                c.id: w.add_connection(c.topic, c.msgtype, typestore=ts) for c in r.connections
            }
            extra = w.add_connection("/rosout", "std_msgs/msg/String", typestore=ts)
            for c, t, raw in r.messages():
                w.write(conns[c.id], t, raw)
            w.write(
                extra,
                1,
                bytes(
                    ts.serialize_cdr(
                        ts.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"
                    )
                ),
            )
    rep, _ = analyze_bag(out)
    _check_report({**rep, "topics_ignored": ["/extra/chatter"]}, truth)
    assert rep["topics_ignored"] == ["/extra/chatter", "/rosout"]


def test_streaming_reader_counts_match_rosbags(bag):
    path, truth = bag
    seen = {}
    st = McapStream(path / "run_0.mcap", lambda ch: None)
    res = st.scan()
    assert res.complete and not res.truncated
    for cid, n in st.counts.items():
        seen[st.channels[cid].topic] = n
    with AnyReader([path], default_typestore=typestore()) as r:
        ref = {}
        for c, _, _ in r.messages():
            ref[c.topic] = ref.get(c.topic, 0) + 1
    assert seen == ref and sum(ref.values()) == truth["message_count"]


def test_wilson_interval_reference_values():
    assert wilson_interval(0, 0) == (None, None)
    for k, n in ((0, 10), (10, 10), (50, 100), (1, 3), (7, 40)):
        assert list(wilson_interval(k, n)) == pytest.approx(_wilson_ref(k, n), abs=1e-9)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0


def test_late_recorder_ignores_replayed_summaries(tmp_path, enc):
    """/sim/episode is transient-local: a late recorder gets summaries of episodes it never
    saw step by step; they are named and not counted."""
    from sim_bridge.bag import BagWriter

    w = BagWriter(tmp_path / "late")
    w.add_topic("/sim/episode", "diagnostic_msgs/msg/DiagnosticArray")
    old = {
        "episode": 99,
        "env": "e",
        "task": "task1",
        "seed": 1,
        "length": 10,
        "return": -1.0,
        "success": 1,
        "time_to_success": 5.0,
        "start_stamp_ns": 0,
        "end_stamp_ns": 1,
        "rejected_actions": 0,
        "timeouts": 0,
    }
    w.write("/sim/episode", enc.diag(1, [(0, "sim_bridge/episode", "", old)]), 1)
    write_rollout_bag(None, EPISODES[:2], encoder=enc, writer=w, base_log_ns=10)
    w.close()
    r, _ = analyze_bag(tmp_path / "late")
    assert [e["episode"] for e in r["episodes"]] == [0, 1]
    assert r["stale_summaries"] == [99]
    assert any("transient-local" in x for x in r["warnings"])


def test_unchunked_mcap_and_bad_file(bag, tmp_path, capsys):
    """Schemas, channels and messages outside chunks (as other MCAP writers may do)."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    path, truth = bag
    out = tmp_path / "flat.mcap"
    with open(path / "run_0.mcap", "rb") as f, open(out, "wb") as g:
        rd = make_reader(f)
        w = Writer(g, use_chunking=False, compression=CompressionType.NONE)
        w.start(profile="ros2")
        ids = {}
        for sch, ch, m in rd.iter_messages(log_time_order=False):
            if ch.id not in ids:
                sid = w.register_schema(sch.name, sch.encoding, sch.data)
                ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, ch.metadata)
            w.add_message(ids[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    r, _ = analyze_bag(out)
    _check_report(r, truth)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file")
    assert main([str(bad)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err


def test_empty_or_foreign_file_is_an_error_not_an_empty_report(tmp_path, capsys):
    """A defect found by trying it: an empty file was reported as a bag with no episodes, exit 0."""
    from sim_bridge.analysis.cli import main as analyze_main

    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    foreign = tmp_path / "notes.mcap"
    foreign.write_bytes(b"these are not the bytes you are looking for\n" * 10)
    for path in (empty, foreign):
        assert analyze_main([str(path), "-q"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("laser-analyze: error:")
        assert ("no messages" if path is empty else "not an MCAP file") in err[0]
