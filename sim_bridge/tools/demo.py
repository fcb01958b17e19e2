"""``laser-demo``: the main job, end to end, on an embedded default.

1. Get a trained policy: the shipped one (``laser_ros/policies/cube-single-play-task2``, with its
   provenance in ``PROVENANCE.md`` and ``policy.json``), or, with ``--train`` or when none is
   shipped, one trained on the spot (regenerate a small ``cube-single-play`` dataset with
   OGBench's oracles, train the BC agent for a short while).
2. Run a recorded rollout: ``laser-rollout`` starts the MCAP recorder, the policy node and the
   MuJoCo bridge as three processes talking over ROS 2 (real rclpy by default, loopback only), and
   writes a bag under ``bags/``; with the bridge's camera on (``--camera``: rendered 160x120
   frames at 10 fps of sim time, in the bag), unless ``--no-camera``.
3. Print the bag's analysis (``laser-analyze``) and write its plots beside the bag, and one MP4
   per episode from the camera frames (``laser-analyze --video``) beside the plots.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from laser_ros.policy_node import DEFAULT_CHECKPOINT

ENV = "cube-single-play-singletask-task2-v0"


def _say(text: str) -> None:
    print(f"[demo] {text}", flush=True)


def train_on_the_spot(root: Path) -> Path:
    """Regenerate 20 episodes (20k transitions) and train BC for 2000 steps (a few minutes here)."""
    from laser_train.config import make_config
    from laser_train.data.generate import generate_dataset
    from laser_train.trainer import train

    data = root / "data" / "demo"
    npz = data / "cube-single-play-v0.npz"
    if not npz.exists():
        _say("regenerating 20 episodes of cube-single-play with OGBench's scripted oracles ...")
        generate_dataset("cube-single-play", episodes=20, seed=0, out_dir=str(data), workers=2)
    out = root / "runs" / "demo-bc"
    if not (out / "checkpoints" / "latest").exists() or not (out / "eval.json").exists():
        _say("training the BC agent (cpu preset, 2000 steps) ...")
        cfg = make_config(
            "cpu", agent="bc", env=ENV, dataset=str(npz), steps=2000, eval_episodes=10, out=str(out)
        )
        res = train(cfg, resume=(out / "checkpoints" / "latest").exists())
        _say(
            f"in-process evaluation: success {res['success_rate']:.2f} over "
            f"{res['episodes']} episodes"
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="laser-demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    # 20 episodes: enough for a Wilson interval that separates a working policy from a failing one
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--train", action="store_true", help="train a policy on the spot instead of the shipped one"
    )
    ap.add_argument("--out", help="bag directory (default bags/demo_<date-time>)")
    ap.add_argument(
        "--no-camera",
        action="store_true",
        help="no camera frames, no videos (faster: software rendering dominates the rollout)",
    )
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.seed < 0:  # before a policy is trained for nothing
        ap.error(f"--episodes must be >= 1 and --seed >= 0, got {args.episodes} and {args.seed}")
    root = Path.cwd()

    shipped = Path(DEFAULT_CHECKPOINT)
    if not args.train and (shipped / "policy.json").exists():
        checkpoint = shipped
        _say(f"policy: the shipped one, {shipped} (provenance: {shipped / 'PROVENANCE.md'})")
    else:
        checkpoint = train_on_the_spot(root)
        _say(f"policy: trained on the spot, {checkpoint}")

    from sim_bridge.tools.rollout import main as rollout_main

    bag = Path(args.out) if args.out else root / "bags" / time.strftime("demo_%Y%m%d-%H%M%S")
    camera = not args.no_camera
    _say(
        f"rollout: {args.episodes} episodes over ROS 2 (three node processes), recording to {bag}"
        + (" (with camera frames)" if camera else "")
    )
    rc = rollout_main(
        [
            "--checkpoint",
            str(checkpoint),
            "--episodes",
            str(args.episodes),
            "--seed",
            str(args.seed),
            "--out",
            str(bag),
        ]
        + (["--camera"] if camera else [])
    )
    if rc != 0:
        _say(f"rollout failed (exit status {rc})")
        return rc

    from sim_bridge.analysis.cli import main as analyze_main

    plots = f"{bag}_plots"
    _say(f"analysis of {bag} (plots{' and videos' if camera else ''} in {plots}):")
    rc = analyze_main([str(bag), "--plots", plots] + (["--video", plots] if camera else []))
    if rc == 0:
        _say_successes(bag)
    return rc


def _say_successes(bag: Path) -> None:
    """The headline: successes out of episodes, with the 95% Wilson interval."""
    from laser_train.stats import wilson_interval
    from sim_bridge.analysis.core import BagAnalyzer

    rep = BagAnalyzer(str(bag)).run()
    k, n = rep["success"]["successes"], rep["success"]["episodes"]
    lo, hi = wilson_interval(k, n)
    if n:
        _say(
            f"successes: {k}/{n} episodes ({100 * k / n:.0f}%, "
            f"95% Wilson interval {100 * lo:.0f}%..{100 * hi:.0f}%)"
        )


if __name__ == "__main__":
    sys.exit(main())
