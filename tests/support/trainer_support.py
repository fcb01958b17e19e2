"""Shared by the trainer tests and the training fault suite: a tiny regenerated dataset and the
`laser-train train` arguments of a tiny run."""

from __future__ import annotations

ENV = "cube-single-play-singletask-task2-v0"
TINY = [
    "--set",
    "hidden_dims=16,16",
    "--set",
    "batch_size=32",
    "--set",
    "num_critics=2",
    "--set",
    "log_every=10",
]


def make_tiny_dataset(out) -> str:
    """2 episodes of 80 steps of cube-single-play, OGBench's oracles (seed 0)."""
    from laser_train.data.generate import generate_dataset

    generate_dataset(
        "cube-single-play",
        episodes=2,
        seed=0,
        out_dir=str(out),
        workers=1,
        max_steps=80,
        progress=False,
    )
    return str(out / "cube-single-play-v0.npz")


def train_args(dataset, out, steps, agent="bc", extra=()):
    return [
        "train",
        "--agent",
        agent,
        "--env",
        ENV,
        "--dataset",
        dataset,
        "--steps",
        str(steps),
        "--eval-episodes",
        "0",
        "--out",
        str(out),
        *TINY,
        *extra,
    ]
