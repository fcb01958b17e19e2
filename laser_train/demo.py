"""Interim main job (until the ROS pipeline lands): regenerate a small dataset, train, evaluate."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from .config import make_config
from .data.generate import generate_dataset
from .trainer import train


def main() -> int:
    data = Path("data/demo")
    npz = data / "cube-single-play-v0.npz"
    if not npz.exists():
        print("[demo] regenerating 20 episodes of cube-single-play with OGBench's oracles ...", flush=True)
        generate_dataset("cube-single-play", episodes=20, seed=0, out_dir=str(data), workers=2)
    out = Path("runs/demo-bc")
    cfg = make_config("cpu", agent="bc", env="cube-single-play-singletask-task2-v0", dataset=str(npz),
                      steps=1000, eval_episodes=5, out=str(out))
    result = train(cfg, resume=(out / "checkpoints" / "latest").exists())
    print(json.dumps({k: result[k] for k in ("steps", "episodes", "success_rate", "return_mean", "checkpoint")}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
