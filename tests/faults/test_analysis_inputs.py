"""laser-analyze on inputs that are not one clean rollout: a foreign MCAP, payloads that do not
decode, a metadata.yaml that lists a missing file, zero or repeated observation stamps, and
bags that mix two bridges or two policy nodes on the same topics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml
from mcap.reader import make_reader

from sim_bridge.analysis.cli import main as analyze_main
from support.synth_bags import write_rollout_bag
from sim_bridge.bag import BagWriter, bag_info

EPISODES = [
    {"length": 12, "success_at": 9, "seed": 1},
    {"length": 10, "success_at": None},
    {"length": 14, "success_at": 11},
]


def _err_lines(capsys) -> list[str]:
    return capsys.readouterr().err.strip().splitlines()


def test_foreign_mcap_is_an_error(tmp_path, enc, capsys):
    with BagWriter(tmp_path / "chatter") as w:
        w.add_topic("/chatter", "std_msgs/msg/String")
        for i in range(20):
            w.write("/chatter", enc.string(f"hello {i}"), 1000 + i)
    assert analyze_main([str(tmp_path / "chatter")]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and err[0].startswith("laser-analyze: error:")
    assert "no LASER rollout topics" in err[0] and "/chatter" in err[0]


def test_payloads_that_do_not_decode_are_an_error(tmp_path, capsys):
    with BagWriter(tmp_path / "junk") as w:
        for t, ty in (
            ("/laser/observation", "sensor_msgs/msg/JointState"),
            ("/sim/step", "diagnostic_msgs/msg/DiagnosticArray"),
        ):
            w.add_topic(t, ty)
            for i in range(10):
                w.write(t, b"\x00\x01\x00\x00" + b"\xff" * 6, 1000 + i)
    assert analyze_main([str(tmp_path / "junk"), "-q"]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "none of the 20 messages on the rollout topics" in err[0]


def test_metadata_listing_a_missing_file_warns(tmp_path, enc, capsys):
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc)
    meta_path = tmp_path / "run" / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    meta["rosbag2_bagfile_information"]["relative_file_paths"].append("run_1.mcap")
    meta_path.write_text(yaml.safe_dump(meta))
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 0
    cap = capsys.readouterr()
    assert "metadata.yaml lists run_1.mcap, which is not in the bag directory" in cap.err
    assert len(json.loads(cap.out)["bags"][0]["episodes"]) == len(EPISODES)
    assert any("run_1.mcap" in e for e in bag_info(tmp_path / "run")["errors"])


def test_zero_and_repeated_observation_stamps_are_counted(tmp_path, enc, capsys):
    w = BagWriter(tmp_path / "run")
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc, writer=w)
    obs = np.zeros(6)
    w.write("/laser/observation", enc.observation(0, "x", obs), 10)
    for _ in range(2):  # the same observation twice
        w.write("/laser/observation", enc.observation(10**15, "y", obs), 20)
    w.close()
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 0  # one source: not an error
    cap = capsys.readouterr()
    r = json.loads(cap.out)["bags"][0]
    # read in log-time order: 0, 10**15 twice, then the rollout's (later) stamps
    assert r["sources"]["observation_stamps"] == {
        "zero": 1,
        "repeated": 1,
        "conflicting": 0,
        "backwards": 0,
    }
    assert "1 observation(s) stamped 0" in cap.err
    assert "1 observation stamp(s) repeated" in cap.err
    assert not r["mixed_sources"]


def test_a_clean_rollout_has_no_stamp_findings(tmp_path, enc, capsys):
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc)
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)["bags"][0]
    assert r["sources"]["observation_stamps"] == {
        "zero": 0,
        "repeated": 0,
        "conflicting": 0,
        "backwards": 0,
    }
    assert r["latency"]["answered_before_asked"] == 0
    assert r["sources"]["steps_repeated"] == 0 and not r["mixed_sources"]


def test_observation_stamps_that_go_back_are_counted(tmp_path, enc, capsys):
    w = BagWriter(tmp_path / "run")
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc, writer=w)
    for k, stamp in enumerate((19 * 10**17, 18 * 10**17, 20 * 10**17, 1)):  # two go back
        w.write("/laser/observation", enc.observation(stamp, "b", np.zeros(6)), 4 * 10**18 + k)
    w.close()
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 0
    cap = capsys.readouterr()
    r = json.loads(cap.out)["bags"][0]
    assert r["sources"]["observation_stamps"]["backwards"] == 2
    assert "2 observation stamp(s) earlier than the observation before" in cap.err


def test_a_chunk_recorded_before_its_observation_is_no_latency(tmp_path, enc, capsys):
    """A sender that stamps ahead (a stamp "from the future"): its chunk is recorded a second
    before the observation it names. That was a negative latency in the report, without a word;
    a few ms either way is the recorder's own jitter (two topics, two paths) and stays quiet."""
    w = BagWriter(tmp_path / "run")
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc, writer=w)
    stamp = 2 * 10**18
    w.write(
        "/laser/action_chunk",
        enc.action_chunk(stamp, "f", np.zeros((5, 5)), 50_000_000),
        3 * 10**18,
    )
    w.write("/laser/observation", enc.observation(stamp, "f", np.zeros(6)), 3 * 10**18 + 10**9)
    w.close()
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 0
    cap = capsys.readouterr()
    r = json.loads(cap.out)["bags"][0]
    assert r["latency"]["answered_before_asked"] == 1  # 1 s early: not recorder jitter
    assert "1 action chunk(s) recorded more than 50 ms before the observation" in cap.err


def test_two_bridges_on_the_same_topics_are_refused(tmp_path, enc, capsys):
    """Their stamps collide and their episodes carry the same numbers: the analysis used to
    merge them (reporting 3 episodes where the bag holds 6)."""
    w = BagWriter(tmp_path / "two")
    write_rollout_bag(tmp_path / "two", EPISODES, encoder=enc, writer=w, seed=1)
    write_rollout_bag(
        tmp_path / "two",
        EPISODES,
        encoder=enc,
        writer=w,
        seed=2,
        base_log_ns=1_700_000_000_000_500_000,
    )
    w.close()
    assert analyze_main([str(tmp_path / "two"), "--json"]) == 3
    cap = capsys.readouterr()
    r = json.loads(cap.out)["bags"][0]  # the report is still written
    assert any("/laser/observation" in m for m in r["mixed_sources"])
    assert any("(episode, step)" in m for m in r["mixed_sources"])
    assert r["sources"]["summaries_conflicting"] == len(EPISODES)
    last = cap.err.strip().splitlines()[-1]
    assert last.startswith("laser-analyze: error:") and "mixed sources" in last
    assert "MIXED SOURCES" in cap.err


def _with_second_policy(src: Path, dst: Path, enc, same_seed: bool = False) -> int:
    """A copy of ``src`` in which every action chunk is answered twice: by the policy that
    wrote it and by a second one (negated points, same stamp; ``same_seed``: the same points):
    two policy nodes."""
    ts = enc.ts
    n = 0
    with BagWriter(dst) as w, open(next(src.glob("*.mcap")), "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            w.add_topic(channel.topic, schema.name)
            w.write(channel.topic, msg.data, msg.log_time)
            if channel.topic == "/laser/action_chunk":
                m = ts.deserialize_cdr(msg.data, schema.name)
                if not same_seed:
                    for p in m.points:
                        p.positions = -p.positions
                w.write(channel.topic, enc.ser(m), msg.log_time + 1)
                n += 1
    return n


def test_two_policy_nodes_of_one_seed_are_refused(tmp_path, enc, capsys):
    """Their answers are equal, but two answers to one observation are two sources: the
    analysis used to pass the bag with "action chunk(s) recorded twice"."""
    write_rollout_bag(tmp_path / "one", EPISODES, encoder=enc)
    n = _with_second_policy(tmp_path / "one", tmp_path / "two", enc, same_seed=True)
    assert analyze_main([str(tmp_path / "two"), "--json"]) == 3
    cap = capsys.readouterr()
    r = json.loads(cap.out)["bags"][0]
    assert r["sources"]["action_chunk_stamps"] == {"repeated": n, "conflicting": 0}
    assert any(f"{n} observation(s) answered twice" in m for m in r["mixed_sources"])


def test_a_bridge_that_reported_mixed_sources_fails_the_analysis(tmp_path, enc, capsys):
    w = BagWriter(tmp_path / "run")
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc, writer=w)
    problem = "another sim_bridge_node (/b pid 7) publishes observations on /laser/observation"
    w.write(
        "/diagnostics",
        enc.diag(
            10**12,
            [(2, "sim_bridge_node", "MIXED", {"bridge_id": "/a pid 1", "source_problem": problem})],
        ),
        10**12,
    )
    w.close()
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 3
    r = json.loads(capsys.readouterr().out)["bags"][0]
    assert any("/a pid 1 reported mixed sources" in m and problem in m for m in r["mixed_sources"])


def test_two_policy_nodes_on_the_same_topics_are_refused(tmp_path, enc, capsys):
    write_rollout_bag(tmp_path / "one", EPISODES, encoder=enc)
    n = _with_second_policy(tmp_path / "one", tmp_path / "two", enc)
    assert analyze_main([str(tmp_path / "two"), "--json"]) == 3
    cap = capsys.readouterr()
    r = json.loads(cap.out)["bags"][0]
    assert r["sources"]["action_chunk_stamps"]["conflicting"] == n
    assert any("two policy nodes" in m for m in r["mixed_sources"])


def test_interleaved_model_identities_and_stale_chunks(tmp_path, enc, capsys):
    """Two policy nodes of one name report one status name with alternating seeds; the bridge's
    stale_chunks counter reaches the report."""
    w = BagWriter(tmp_path / "run")
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc, writer=w)
    for i, seed in enumerate((1, 2, 1, 2)):
        w.write(
            "/diagnostics",
            enc.diag(
                10**12 + i,
                [
                    (0, "laser_policy_node", "ok", {"seed": seed, "checkpoint": "p"}),
                    (0, "sim_bridge_node", "ok", {"stale_chunks": 7, "seed": 0}),
                ],
            ),
            10**12 + i,
        )
    w.close()
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 3
    r = json.loads(capsys.readouterr().out)["bags"][0]
    assert any(
        "alternates between model identities" in m and "seed: 1 / 2" in m
        for m in r["mixed_sources"]
    )
    assert r["rejections"]["diagnostics_counters"]["sim_bridge_node"]["stale_chunks"] == 7
