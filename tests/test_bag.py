"""BagWriter: rosbag2/MCAP layout, read back by rosbags and by mcap's own readers; recover."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import Reader as Rosbag2Reader
from rosbags.typesys import Stores, get_typestore

from sim_bridge.bag import cli as bag_cli
from sim_bridge.bag import BagWriter, bag_info, default_qos_yaml, qos_profile_yaml, recover

TS = get_typestore(Stores.ROS2_JAZZY)
T = TS.types


def _time(ns):
    return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def _hdr(ns, frame):
    return T["std_msgs/msg/Header"](stamp=_time(ns), frame_id=frame)


def _messages(n=60):
    """(topic, type, msg) covering every type of docs/topics.md."""
    e = np.zeros(0)
    out = []
    for i in range(n):
        st = i * 50_000_000
        k = i % 6
        if k == 0:
            m = T["sensor_msgs/msg/JointState"](
                header=_hdr(st, f"0:{i}"),
                name=[],
                position=np.arange(5.0) * i,
                velocity=e,
                effort=e,
            )
            out.append(("/laser/observation", "sensor_msgs/msg/JointState", m))
        elif k == 1:
            P = T["trajectory_msgs/msg/JointTrajectoryPoint"]
            D = T["builtin_interfaces/msg/Duration"]
            pts = [
                P(
                    positions=np.array([0.1 * j, -1.0, 1.0]),
                    velocities=e,
                    accelerations=e,
                    effort=e,
                    time_from_start=D(sec=0, nanosec=j * 50_000_000),
                )
                for j in range(4)
            ]
            m = T["trajectory_msgs/msg/JointTrajectory"](
                header=_hdr(st, f"0:{i}"), joint_names=["a0", "a1", "a2"], points=pts
            )
            out.append(("/laser/action_chunk", "trajectory_msgs/msg/JointTrajectory", m))
        elif k == 2:
            KV, S = T["diagnostic_msgs/msg/KeyValue"], T["diagnostic_msgs/msg/DiagnosticStatus"]
            m = T["diagnostic_msgs/msg/DiagnosticArray"](
                header=_hdr(st, ""),
                status=[
                    S(
                        level=0,
                        name="sim_bridge/step",
                        message="",
                        hardware_id="",
                        values=[
                            KV(key="episode", value="0"),
                            KV(key="reward", value=str(-0.5 * i)),
                        ],
                    )
                ],
            )
            out.append(("/sim/step", "diagnostic_msgs/msg/DiagnosticArray", m))
        elif k == 3:
            m = T["geometry_msgs/msg/PointStamped"](
                header=_hdr(st, "world"), point=T["geometry_msgs/msg/Point"](x=i, y=-i, z=0.5)
            )
            out.append(("/sim/effector", "geometry_msgs/msg/PointStamped", m))
        elif k == 4:
            m = T["rosgraph_msgs/msg/Clock"](clock=_time(st))
            out.append(("/clock", "rosgraph_msgs/msg/Clock", m))
        else:
            m = T["std_msgs/msg/String"](data=f"hello {i}")
            out.append(("/chatter", "std_msgs/msg/String", m))
    return out


def _write(bag_dir, msgs, **kw):
    with BagWriter(bag_dir, **kw) as w:
        for topic, ty, _ in msgs:
            w.add_topic(topic, ty)
        for i, (topic, ty, m) in enumerate(msgs):
            w.write(topic, TS.serialize_cdr(m, ty), 1_000_000 + i * 1000, 500 + i)
    return w


def _ser(m, ty):
    return bytes(TS.serialize_cdr(m, ty))


@pytest.mark.parametrize("compression", [None, "zstd", "lz4"])
def test_roundtrip_rosbags(tmp_path, compression):
    msgs = _messages()
    w = _write(tmp_path / "run", msgs, compression=compression, chunk_size=2048)
    assert w.flush_count > 1  # several chunks
    with AnyReader([tmp_path / "run"], default_typestore=TS) as r:
        got = list(r.messages())
        assert len(got) == len(msgs)
        for (topic, ty, m), (conn, t, raw) in zip(msgs, got):
            assert conn.topic == topic and conn.msgtype == ty
            assert bytes(raw) == _ser(m, ty)
            back = r.deserialize(raw, conn.msgtype)
            assert _ser(back, ty) == _ser(m, ty)  # deserialised values equal
        js = [r.deserialize(raw, c.msgtype) for c, _, raw in got if c.topic == "/laser/observation"]
        assert js[1].header.stamp.sec == 0 and js[1].header.frame_id == "0:6"
        np.testing.assert_array_equal(js[1].position, np.arange(5.0) * 6)
    with Rosbag2Reader(tmp_path / "run") as r:
        assert r.message_count == len(msgs)
        conns = {c.topic: c for c in r.connections}
        assert conns["/clock"].ext.offered_qos_profiles[0].reliability.name == "BEST_EFFORT"
        assert conns["/sim/step"].ext.offered_qos_profiles[0].depth == 100
        assert conns["/laser/observation"].digest == TS.hash_rihs01("sensor_msgs/msg/JointState")


def test_roundtrip_mcap_readers(tmp_path):
    msgs = _messages()
    _write(tmp_path / "run", msgs, compression="zstd", chunk_size=4096)
    path = tmp_path / "run" / "run_0.mcap"
    with open(path, "rb") as f:
        rd = make_reader(f)
        assert rd.get_header().profile == "ros2"
        summ = rd.get_summary()
        assert summ.statistics.message_count == len(msgs)
        assert len(summ.chunk_indexes) >= 2
        for ch in summ.channels.values():
            sch = summ.schemas[ch.schema_id]
            assert ch.message_encoding == "cdr"
            assert sch.encoding == "ros2msg"
            assert sch.data.decode() == TS.generate_msgdef(sch.name, ros_version=2)[0]
            assert yaml.safe_load(ch.metadata["offered_qos_profiles"])[0]["history"] == "keep_last"
            assert ch.metadata["topic_type_hash"] == TS.hash_rihs01(sch.name)
        got = [(c.topic, m.data, m.log_time, m.publish_time) for _, c, m in rd.iter_messages()]
        assert [g[0] for g in got] == [m[0] for m in msgs]
        assert [g[1] for g in got] == [_ser(m, ty) for _, ty, m in msgs]
        assert got[3][2:] == (1_003_000, 503)
        meta = {m.name: m.metadata for m in rd.iter_metadata()}
        assert yaml.safe_load(meta["rosbag2"]["serialized_metadata"])["message_count"] == len(msgs)
        assert meta["rosbag2"]["ROS_DISTRO"] == "jazzy"  # as rosbag2 Jazzy writes the record
    # decoding with mcap's ROS 2 decoder (mcap-ros2-support)
    decoder = pytest.importorskip("mcap_ros2.decoder")
    with open(path, "rb") as f:
        rd = make_reader(f, decoder_factories=[decoder.DecoderFactory()])
        dec = list(rd.iter_decoded_messages())
    assert len(dec) == len(msgs)
    for (topic, ty, m), (_s, c, _m, d) in zip(msgs, dec):
        if ty == "sensor_msgs/msg/JointState":
            assert list(d.position) == list(m.position)
            assert d.header.frame_id == m.header.frame_id
        elif ty == "trajectory_msgs/msg/JointTrajectory":
            assert [list(p.positions) for p in d.points] == [list(p.positions) for p in m.points]
        elif ty == "diagnostic_msgs/msg/DiagnosticArray":
            assert [(kv.key, kv.value) for kv in d.status[0].values] == [
                (kv.key, kv.value) for kv in m.status[0].values
            ]
        elif ty == "geometry_msgs/msg/PointStamped":
            assert (d.point.x, d.point.y, d.point.z) == (m.point.x, m.point.y, m.point.z)
        elif ty == "rosgraph_msgs/msg/Clock":
            assert d.clock.sec == m.clock.sec and d.clock.nanosec == m.clock.nanosec
        else:
            assert d.data == m.data


def test_metadata_yaml_at_open_and_close(tmp_path):
    w = BagWriter(tmp_path / "b")
    meta = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())
    info = meta["rosbag2_bagfile_information"]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    assert info["message_count"] == 0 and info["relative_file_paths"] == ["b_0.mcap"]
    w.add_topic("/sim/episode", "diagnostic_msgs/msg/DiagnosticArray")
    info = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"
    ]
    assert info["topics_with_message_count"][0]["topic_metadata"]["name"] == "/sim/episode"
    m = T["diagnostic_msgs/msg/DiagnosticArray"](header=_hdr(5, ""), status=[])
    for i in range(3):
        w.write("/sim/episode", _ser(m, "diagnostic_msgs/msg/DiagnosticArray"), 10 + i * 5)
    w.close()
    w.close()  # idempotent
    info = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"
    ]
    assert info["message_count"] == 3
    assert info["duration"] == {"nanoseconds": 10}
    assert info["starting_time"] == {"nanoseconds_since_epoch": 10}
    assert info["ros_distro"] == "jazzy"
    t = info["topics_with_message_count"][0]
    assert t["message_count"] == 3
    assert t["topic_metadata"]["type_description_hash"] == TS.hash_rihs01(
        "diagnostic_msgs/msg/DiagnosticArray"
    )
    q = t["topic_metadata"]["offered_qos_profiles"][0]
    assert q["durability"] == "transient_local" and q["depth"] == 100
    assert info["files"][0] == {
        "path": "b_0.mcap",
        "starting_time": {"nanoseconds_since_epoch": 10},
        "duration": {"nanoseconds": 10},
        "message_count": 3,
    }
    assert not (tmp_path / "b" / "metadata.yaml.tmp").exists()


def test_writer_api_errors(tmp_path):
    with BagWriter(tmp_path / "b") as w:
        a = w.add_topic("/x", "std_msgs/msg/String", qos_profile_yaml(depth=3))
        assert w.add_topic("/x", "std_msgs/String") == a  # same topic+type: same channel
        with pytest.raises(ValueError):
            w.add_topic("/x", "std_msgs/msg/Bool")
        with pytest.raises(KeyError):
            w.write("/nope", b"\x00\x01\x00\x00", 1)
    with pytest.raises(ValueError):
        w.write("/x", b"", 1)
    with pytest.raises(FileExistsError):
        BagWriter(tmp_path / "b")
    with pytest.raises(ValueError):
        BagWriter(tmp_path / "c", compression="gzip")
    assert "best_effort" in default_qos_yaml("/clock")


def _chunk_table(path: Path):
    """(end offset, messages) of every chunk, from mcap's own reader (independent of ours)."""
    out = []
    with open(path, "rb") as f:
        rd = StreamReader(f, emit_chunks=True)
        for rec in rd.records:
            if isinstance(rec, Chunk):
                n = sum(isinstance(r, Message) for r in breakup_chunk(rec))
                out.append((f.tell(), n))
    return out


def test_recover_truncated_at_many_points(tmp_path):
    msgs = _messages(120)
    _write(tmp_path / "full", msgs, chunk_size=1500)
    full = tmp_path / "full" / "full_0.mcap"
    data = full.read_bytes()
    table = _chunk_table(full)
    assert len(table) > 5
    # every chunk's end, a few bytes around, inside the header, and the whole file minus footer
    cuts = sorted({e + d for e, _ in table[::2] for d in (-1, 0, 7)} | {3, 8, 20, len(data) - 30})
    for cut in cuts:
        d = tmp_path / f"cut{cut}"
        d.mkdir()
        shutil.copy(tmp_path / "full" / "metadata.yaml", d / "metadata.yaml")
        (d / "full_0.mcap").write_bytes(data[:cut])
        expected = sum(n for end, n in table if end <= cut)
        rep = recover(d, tmp_path / f"rec{cut}")
        assert rep.total == expected, cut
        assert not rep.complete
        with Rosbag2Reader(tmp_path / f"rec{cut}") as r:  # a valid, indexed bag
            assert r.message_count == expected
        with AnyReader([tmp_path / f"rec{cut}"], default_typestore=TS) as r:
            got = [bytes(raw) for _, _, raw in r.messages()]
        assert got == [_ser(m, ty) for _, ty, m in msgs[:expected]]
    # a complete bag recovers completely, channel metadata preserved
    rep = recover(tmp_path / "full")
    assert rep.complete and rep.total == len(msgs)
    assert rep.out_dir == str(tmp_path / "full_recovered")
    with Rosbag2Reader(tmp_path / "full_recovered") as r:
        conns = {c.topic: c for c in r.connections}
        assert conns["/clock"].ext.offered_qos_profiles[0].depth == 1


def test_recover_lone_mcap_and_cli(tmp_path, capsys):
    msgs = _messages(60)
    _write(tmp_path / "run", msgs, chunk_size=1000)
    src = tmp_path / "run" / "run_0.mcap"
    lone = tmp_path / "lone.mcap"
    lone.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    assert bag_cli.main(["info", str(lone)]) == 0
    out = capsys.readouterr().out
    assert "TRUNCATED" in out
    assert bag_cli.main(["recover", str(lone), "--out", str(tmp_path / "fixed"), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert 0 < rep["total"] < len(msgs) and rep["complete"] is False
    info = bag_info(tmp_path / "fixed")
    assert info["complete"] and info["message_count"] == rep["total"]
    assert bag_cli.main(["info", str(tmp_path / "fixed"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["message_count"] == rep["total"]
    assert bag_cli.main(["recover", str(tmp_path / "missing")]) == 2
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    assert bag_cli.main(["info", str(tmp_path / "junk.mcap")]) == 2
    # a writer that died before its first chunk leaves a recognisable, recoverable bag
    w = BagWriter(tmp_path / "early")
    w.add_topic("/clock", "rosgraph_msgs/msg/Clock")
    w.abort()
    rep = recover(tmp_path / "early")
    assert rep.total == 0 and not rep.complete
    assert bag_info(tmp_path / "early_recovered")["complete"]


def test_threads_and_deferred_close(tmp_path):
    """Writes from several threads interleave safely; a close() re-entered during a write
    (as from a signal handler) waits for that write to finish."""
    import threading

    w = BagWriter(tmp_path / "t", chunk_size=512, flush_every_s=0.01, fsync=True)
    w.add_topic("/chatter", "std_msgs/msg/String")
    S = T["std_msgs/msg/String"]

    def worker(k):
        for i in range(300):
            w.write("/chatter", _ser(S(data=f"{k}:{i}"), "std_msgs/msg/String"), k * 10**6 + i)

    th = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in th:
        t.start()
    for t in th:
        t.join()
    assert w.message_count == 1200
    w._tls.busy = True  # as if a signal handler ran inside write()
    w.close()
    assert not w.closed
    w._tls.busy = False
    w.write("/chatter", _ser(S(data="last"), "std_msgs/msg/String"), 5 * 10**6)
    assert w.closed  # the deferred close ran when that write returned
    with AnyReader([tmp_path / "t"], default_typestore=TS) as r:
        got = sorted(r.deserialize(raw, c.msgtype).data for c, _, raw in r.messages())
    assert len(got) == 1201 and "last" in got and "3:299" in got
