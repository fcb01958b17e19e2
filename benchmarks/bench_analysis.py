"""Benchmark: laser-analyze's streaming pass vs rosbags' AnyReader on a synthetic rollout bag.

Builds a ~1M-message rollout bag with :class:`sim_bridge.bag.BagWriter` (the topic mix of
docs/topics.md: per env step /sim/step + /sim/effector + /clock, per chunk of h=5 steps one
/laser/observation + /laser/action_chunk, /diagnostics and an unknown topic every 50 steps,
one /sim/episode per episode), then times, each in a fresh process so that the peak RSS is
its own:

* ``analysis``: ``sim_bridge.analysis.analyze_bag`` (the whole report: decode, episodes,
  latency, action statistics, chunk usage, ...);
Times exclude interpreter start and imports.

* ``rosbags``: iterating the same bag with ``rosbags.highlevel.AnyReader`` and
  ``deserialize``-ing every message (no analysis at all).

Prints one JSON document.  ``python benchmarks/bench_analysis.py [--messages N] [--keep DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))  # synth_bags: the synthetic rollout bags of the tests

_HWM = r"""
def hwm_mb():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
"""

_OURS = (
    _HWM
    + r"""
import json, sys, time
from sim_bridge.analysis import analyze_bag
t0 = time.perf_counter()
r, _ = analyze_bag(sys.argv[1])
dt = time.perf_counter() - t0
print(json.dumps({"seconds": dt, "messages": sum(r["messages_by_topic"].values()),
                  "episodes": len(r["episodes"]),
                  "peak_rss_mb": hwm_mb()}))
"""
)

_ROSBAGS = (
    _HWM
    + r"""
import json, sys, time
from pathlib import Path
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore
ts = get_typestore(Stores.ROS2_JAZZY)
t0 = time.perf_counter()
n = 0
with AnyReader([Path(sys.argv[1])], default_typestore=ts) as r:
    for c, t, raw in r.messages():
        r.deserialize(raw, c.msgtype)
        n += 1
dt = time.perf_counter() - t0
print(json.dumps({"seconds": dt, "messages": n,
                  "peak_rss_mb": hwm_mb()}))
"""
)


def build(bag_dir: Path, n_messages: int, seed: int = 0) -> dict:
    import numpy as np

    from synth_bags import Encoder, write_rollout_bag

    rng = np.random.default_rng(seed)
    per_step = 3 + 2 / 5 + 2 / 50  # step/effector/clock, obs+chunk per h=5, diag+unknown
    steps = int(n_messages / per_step)
    episodes, total = [], 0
    while total < steps:
        length = int(rng.integers(200, 501))
        succ = int(rng.integers(50, length)) if rng.random() < 0.6 else None
        episodes.append(
            {
                "length": length,
                "success_at": succ,
                "task": f"task{len(episodes) % 5 + 1}",
                "timeout_steps": 2 if rng.random() < 0.05 else 0,
                "rejected_actions": int(rng.random() < 0.1),
            }
        )
        total += succ or length
    t0 = time.perf_counter()
    truth = write_rollout_bag(
        bag_dir,
        episodes,
        h=5,
        action_dim=5,
        obs_dim=28,
        seed=seed,
        diag_every=50,
        encoder=Encoder(),
    )
    dt = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in bag_dir.iterdir())
    return {
        "messages": truth["message_count"],
        "episodes": len(episodes),
        "seconds": dt,
        "messages_per_s": truth["message_count"] / dt,
        "bytes": size,
    }


def run(code: str, bag: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = subprocess.run(
        [sys.executable, "-c", code, str(bag)], capture_output=True, text=True, env=env, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--messages", type=int, default=1_000_000)
    ap.add_argument("--keep", help="write the bag here (and keep it) instead of a temp dir")
    ap.add_argument("--bag", help="benchmark an existing bag instead of building one")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        if args.bag:
            bag, built = Path(args.bag), None
        else:
            bag = Path(args.keep) if args.keep else Path(tmp) / "bench"
            built = build(bag, args.messages)
        ours = run(_OURS, bag)
        ref = run(_ROSBAGS, bag)
    res = {
        "bag": built,
        "analysis": {**ours, "messages_per_s": ours["messages"] / ours["seconds"]},
        "rosbags_anyreader_deserialize": {
            **ref,
            "messages_per_s": ref["messages"] / ref["seconds"],
        },
    }
    res["speedup"] = (
        res["analysis"]["messages_per_s"] / res["rosbags_anyreader_deserialize"]["messages_per_s"]
    )
    assert ours["messages"] == ref["messages"], "the two readers saw different message counts"
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
