"""laser-analyze says which policy answered which episode across hot swaps of the policy node."""

from __future__ import annotations

import json


from sim_bridge.analysis import analyze_bag
from sim_bridge.analysis.cli import main as analyze_main
from sim_bridge.analysis.policies import PolicyTrack
from sim_bridge.analysis.report import text_report
from sim_bridge.bag.writer import BagWriter
from support.synth_bags import write_rollout_bag

A = {"checkpoint": "runs/a/checkpoints/latest", "weights_sha256": "aa" * 32, "seed": 0}
B = {"checkpoint": "runs/b/checkpoints/latest", "weights_sha256": "bb" * 32, "seed": 0}
# 8 episodes of 10 steps, horizon 4: 3 chunks each (episode 4: chunks 12, 13, 14)
EPISODES = [{"length": 10, "success_at": None} for _ in range(8)]


def _by_label(report: dict) -> dict[str, dict]:
    return {p["label"]: p for p in report["policies"]["policies"]}


def test_a_swap_mid_episode_is_reported_per_episode_and_not_as_mixed_sources(tmp_path, enc):
    truth = write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc, policies=[(0, A), (13, B)])
    r, _ = analyze_bag(tmp_path / "run")
    assert r["mixed_sources"] == []
    pols = _by_label(r)
    assert sorted(pols) == ["A", "B"]
    for label, ident, gen in (("A", A, 1), ("B", B, 2)):
        assert pols[label]["generation"] == gen
        assert pols[label]["checkpoint"] == ident["checkpoint"]
        assert pols[label]["weights_sha256"] == ident["weights_sha256"]
        assert pols[label]["since_stamp_ns"] == truth["policy_since_stamps"][gen - 1]
    gen_label = {1: "A", 2: "B"}
    want = {ep: [gen_label[g] for g in gens] for ep, gens in truth["episode_policies"].items()}
    got = {e["episode"]: e["policies"] for e in r["policies"]["episodes"]}
    assert got == want
    assert want[4] == ["A", "B"]  # the ground truth has the switch inside episode 4
    assert [e["episode"] for e in r["policies"]["episodes"] if e["switch"]] == [4]
    assert r["policies"]["episodes"][4]["observations"] == {"A": 1, "B": 2}
    (sw,) = r["policies"]["switches"]
    assert (sw["from"], sw["to"], sw["episode"], sw["mid_episode"]) == ("A", "B", 4, True)
    assert sw["since_stamp_ns"] == truth["policy_since_stamps"][1]
    assert r["policies"]["unattributed"] == 0
    line = next(ln for ln in text_report(r).splitlines() if ln.startswith("policies: "))
    assert "episodes 0-3: policy A (generation 1, checkpoint runs/a/checkpoints/latest" in line
    assert "episode 4: SWITCH A -> B within the episode" in line
    assert "episodes 5-7: policy B (generation 2, checkpoint runs/b/checkpoints/latest" in line
    assert "switch A -> B at observation stamp" in text_report(r)
    assert "(mid-episode 4)" in text_report(r)


def test_a_swap_between_episodes_is_no_switch_within_one(tmp_path, enc):
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc, policies=[(0, A), (12, B)])
    r, _ = analyze_bag(tmp_path / "run")
    got = {e["episode"]: e["policies"] for e in r["policies"]["episodes"]}
    assert got == {ep: ["A"] if ep < 4 else ["B"] for ep in range(8)}
    assert not any(e["switch"] for e in r["policies"]["episodes"])
    (sw,) = r["policies"]["switches"]
    assert (sw["episode"], sw["mid_episode"]) == (4, False)
    assert "episodes 0-3: policy A" in text_report(r)
    assert "(from the start of episode 4)" in text_report(r)


def test_a_swap_back_is_three_policies_of_one_node_not_two_nodes(tmp_path, enc, capsys):
    """A, B, then A again (generations 1, 2, 3) is one node swapping back: not mixed sources,
    three policies, the first and third with one checkpoint."""
    pol = [(0, A), (9, B), (18, A)]
    write_rollout_bag(tmp_path / "run", EPISODES, encoder=enc, policies=pol)
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)["bags"][0]
    assert r["mixed_sources"] == []
    pols = _by_label(r)
    assert [pols[k]["generation"] for k in "ABC"] == [1, 2, 3]
    assert pols["A"]["checkpoint"] == pols["C"]["checkpoint"] == A["checkpoint"]
    got = {e["episode"]: e["policies"] for e in r["policies"]["episodes"]}
    assert got == {ep: ["A"] if ep < 3 else ["B"] if ep < 6 else ["C"] for ep in range(8)}


def test_two_nodes_of_one_name_at_one_generation_are_still_mixed(tmp_path, enc, capsys):
    """Identities alternating at the same generation (two nodes, each at its first policy) are
    still two sources, though a generation is reported."""
    w = BagWriter(tmp_path / "run")
    write_rollout_bag(tmp_path / "run", EPISODES[:2], encoder=enc, writer=w)
    for i, ident in enumerate((A, B, A, B)):
        vals = {**ident, "policy_generation": 1, "policy_since_stamp_ns": 50_000_000}
        w.write(
            "/diagnostics",
            enc.diag(10**12 + i, [(0, "laser_policy_node", "ok", vals)]),
            10**12 + i,
        )
    w.close()
    assert analyze_main([str(tmp_path / "run"), "--json"]) == 3
    r = json.loads(capsys.readouterr().out)["bags"][0]
    assert any("alternates between model identities" in m for m in r["mixed_sources"])


def test_a_swap_whose_since_stamp_is_not_in_the_bag_is_warned(tmp_path, enc):
    """The bag ends before the new policy's status with its since-stamp: said, and its
    observations are credited to the policy before it."""
    eps = EPISODES[:3]  # periodic statuses at sim step 20 only; chunk 8 is after it
    write_rollout_bag(tmp_path / "run", eps, encoder=enc, policies=[(0, A), (8, B)])
    r, _ = analyze_bag(tmp_path / "run")
    pols = _by_label(r)
    assert pols["B"]["since_stamp_ns"] is None and pols["B"]["generation"] == 2
    assert r["policies"]["switches"] == []
    assert any("policy B (generation 2" in w and "without" in w for w in r["warnings"])
    assert "no observation answered in the bag" in text_report(r)


def test_a_bag_without_policy_generations_has_no_policies(tmp_path, enc):
    write_rollout_bag(tmp_path / "run", EPISODES[:2], encoder=enc)
    r, _ = analyze_bag(tmp_path / "run")
    assert r["policies"] == {"policies": [], "episodes": [], "switches": [], "unattributed": 0}
    assert "policies: " not in text_report(r)


def test_an_unloaded_policy_status_is_no_policy():
    """After ``cleanup`` the node reports ``unconfigured`` with the old since-stamp and no
    weights: not a policy of its own; the next ``configure`` is generation 2."""
    track = PolicyTrack()
    track.status("/n", {**A, "policy_generation": "1", "policy_since_stamp_ns": ""})
    track.status("/n", {**A, "policy_generation": "1", "policy_since_stamp_ns": "100"})
    track.status(
        "/n",
        {
            "checkpoint": A["checkpoint"],
            "policy_generation": "1",
            "policy_since_stamp_ns": "100",
            "lifecycle_state": "unconfigured",
        },
    )
    track.status("/n", {**A, "policy_generation": "2", "policy_since_stamp_ns": "500"})
    for t in (100, 300, 500, 700):
        track.policy_step(0, t)
    track.policy_step(1, 50)  # before every since-stamp
    warnings: list[str] = []
    rep = track.report(warnings)
    assert [(p["generation"], p["since_stamp_ns"]) for p in rep["policies"]] == [
        (1, 100),
        (2, 500),
    ]
    assert rep["episodes"][0]["observations"] == {"A": 2, "B": 2}
    assert rep["episodes"][1]["policies"] == [] and rep["unattributed"] == 1
    assert any("stamped before every policy_since_stamp_ns" in w for w in warnings)
