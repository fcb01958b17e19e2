"""``laser-train``: train, resume, evaluate and plot offline RL agents on OGBench tasks.

    laser-train train --agent laser --preset cpu --env cube-single-play-singletask-task2-v0 \\
        --dataset data/cube-single-play-v0.npz --steps 20000 --eval-episodes 50 --out runs/laser
    laser-train train --out runs/laser --resume          # continue a stopped run exactly
    laser-train export runs/laser --onnx policy.onnx     # acting path for onnxruntime / C++
    laser-train figure reach-avoid --out figures/reach-avoid   # the paper's Figures 1, 2, 3, 7
    laser-train eval --checkpoint runs/laser/checkpoints/step_00020000 --episodes 50
    laser-train plot runs/laser
    laser-train diagnose --checkpoint runs/laser --episodes 10   # critic Q vs Monte Carlo returns
    laser-train sweep --agents laser,fql --envs ENV1,ENV2 --seeds 0,1,2 --steps 20000 --out sweeps/s
    laser-train table sweeps/s --paper                   # Table 5 from a sweep
    # final checkpoint -> a policy folder
    laser-train package runs/laser --out laser_ros/policies/NAME
    # latest checkpoint + logs, resumable elsewhere
    laser-train snapshot runs/laser --out kept/laser
    laser-train compare authors:0=runs/a0 paper-text:0=runs/p0 --csv ab.csv --png ab.png
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path

from .config import AGENTS, EXTRACTIONS, PRESETS, VARIANTS, Config, make_config, parse_override


def _no_simulator_defaults(args: argparse.Namespace, named: dict) -> None:
    """No ``--env`` and a dataset that carries its own rewards (a robot's recordings,
    ``laser-data from-bags`` with a mapping): train with no simulator (``env`` '', nothing to
    evaluate in; laser_train.no_simulator). ValueError (one line) for a mismatch."""
    from .data.load import is_simulator_free

    free = bool(args.dataset) and is_simulator_free(os.path.expanduser(args.dataset))
    if args.env is None and free:
        named["env"] = ""
    if named.get("env") == "":
        if not args.dataset:
            raise ValueError("with no simulator (--env ''), --dataset names the file to train on")
        if args.eval_episodes:
            raise ValueError(
                "--eval-episodes: a dataset with no simulator has nothing to roll out in; its "
                "held-out numbers (val_*) are in train_metrics.csv"
            )
        named["eval_episodes"] = 0
    elif free:
        raise ValueError(
            f"{args.dataset} has no simulator state (a robot's recordings): leave out --env"
        )


def _train(args: argparse.Namespace) -> int:
    from .checkpoint import checkpoint_to_resume, read_train_spec
    from .trainer import TrainingStopped, train

    overrides = dict(parse_override(Config, s) for s in args.set)
    named = {
        "agent": args.agent,
        "variant": args.variant,
        "extraction": args.extraction,
        "env": args.env,
        "dataset": args.dataset,
        "steps": args.steps,
        "eval_episodes": args.eval_episodes,
        "eval_every": args.eval_every,
        "seed": args.seed,
        "out": args.out,
    }
    named = {k: v for k, v in named.items() if v is not None}
    if not args.resume:
        _no_simulator_defaults(args, named)
    if (
        args.resume
    ):  # the saved config is the base, the command line may extend it; no checkpoint: error
        ckpt = checkpoint_to_resume(args.out)
        cfg = Config.from_json({**read_train_spec(ckpt)["config"], **named, **overrides})
    else:
        cfg = make_config(args.preset, **named, **overrides)
    try:
        result = train(
            cfg,
            resume=args.resume,
            stop_on_signals=True,
            accept_data_change=args.accept_data_change,
        )
    except (
        TrainingStopped
    ) as e:  # asked to stop; nothing lost: the checkpoint of that step is written
        print(f"laser-train: {e}", file=sys.stderr)
        return 128 + e.signum
    print(
        json.dumps(
            {
                k: result[k]
                for k in (
                    "steps",
                    "episodes",
                    "success_rate",
                    "return_mean",
                    "length_mean",
                    "train_wall_s",
                    "checkpoint",
                )
                if k in result
            },
            indent=2,
        )
    )
    return 0


def _eval(args: argparse.Namespace) -> int:
    from .evaluate import env_for_policy, evaluate
    from .policy import load_policy

    policy, meta = load_policy(args.checkpoint)
    env = args.env or policy.spec.env
    if not env:
        if meta.get("simulator") is False:
            raise ValueError(
                f"{args.checkpoint} was trained with no simulator (a robot's recordings): there "
                "is no env to evaluate it in; its held-out val_* numbers are in the run's "
                "train_metrics.csv, and laser_policy_node serves it on the robot"
            )
        raise ValueError(f"{args.checkpoint}: policy.json records no env: pass --env")
    res = evaluate(
        env,
        policy,
        args.episodes,
        seed=args.seed,
        deterministic=args.deterministic,
        env=env_for_policy(env, policy.spec),
    )
    out = {
        "env": env,
        "checkpoint": str(args.checkpoint),
        "agent": meta.get("agent"),
        "step": meta.get("step"),
        **{
            k: res[k]
            for k in ("episodes", "success_rate", "return_mean", "length_mean", "failure_modes")
        },
    }
    if args.per_episode:
        out["per_episode"] = res["per_episode"]
    print(json.dumps(out, indent=2))
    return 0


def _diagnose(args: argparse.Namespace) -> int:
    from .diagnose import diagnose

    print(
        json.dumps(
            diagnose(args.checkpoint, args.episodes, args.seed, args.ranking_episodes), indent=2
        )
    )
    return 0


def _compare(args: argparse.Namespace) -> int:
    from .compare import compare

    print(compare(args.runs, args.csv, args.png, args.title))
    return 0


def _plot(args: argparse.Namespace) -> int:
    from .plots import plot_learning_curves, plot_run

    run_dir = Path(args.run_dir)
    if not (run_dir / "train_metrics.csv").is_file():
        print(
            f"laser-train plot: {run_dir} is not a run directory (no train_metrics.csv)",
            file=sys.stderr,
        )
        return 2
    print(plot_run(run_dir))
    # the learning curve a policy folder carries (success, mean Q, projected latents), for a run
    # that is not packaged yet
    print(plot_learning_curves({run_dir.name: run_dir}, run_dir / "learning_curve.png"))
    return 0


def _export(args: argparse.Namespace) -> int:
    from .onnx_policy import export_onnx

    print(json.dumps(export_onnx(args.policy, args.onnx), indent=2))
    return 0


def _figure(args: argparse.Namespace) -> int:
    from .figures.reach_avoid import run_figure

    methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
    overrides = dict(parse_override(Config, s) for s in args.set)
    res = run_figure(
        args.out,
        steps=args.steps,
        seed=args.seed,
        rollouts=args.rollouts,
        bandit_iters=args.bandit_iters,
        episodes=args.episodes,
        workers=args.workers,
        dataset=args.dataset,
        methods=methods,
        overrides=overrides,
    )
    print(
        json.dumps(
            {
                "figures": res["figures"],
                "wall_s": round(res["wall_s"], 1),
                "success": {k: v["success"] for k, v in res["methods"].items()},
            },
            indent=2,
        )
    )
    return 0


def _add_train_parser(sub) -> None:
    """The ``train`` subcommand: train (or resume) one agent."""
    t = sub.add_parser("train", help="train (or --resume) an agent")
    t.add_argument("--agent", choices=AGENTS)
    t.add_argument(
        "--variant",
        choices=VARIANTS,
        help="which LASER: 'paper-text' (the paper's text) or 'authors' (the authors' released "
        "code); sets the fields listed in docs/algorithm.md together, each one --set-able",
    )
    t.add_argument(
        "--extraction",
        choices=EXTRACTIONS,
        help="LASER policy extraction (ablations: bptt, no-entropy)",
    )
    t.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    t.add_argument(
        "--env", help="OGBench singletask env, e.g. cube-single-play-singletask-task2-v0"
    )
    t.add_argument("--dataset", help="dataset .npz (default: ~/.ogbench/data/<dataset>.npz)")
    t.add_argument("--steps", type=int)
    t.add_argument("--eval-episodes", type=int)
    t.add_argument("--eval-every", type=int)
    t.add_argument("--seed", type=int)
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override any config field"
    )
    t.add_argument(
        "--resume", action="store_true", help="continue the run in --out from its latest checkpoint"
    )
    t.add_argument(
        "--accept-data-change",
        action="store_true",
        help="with --resume: go on although the dataset file differs from the one the run trained "
        "on (same size; recorded in the checkpoints' dataset_history)",
    )
    t.set_defaults(func=_train)


def _add_eval_parser(sub) -> None:
    """The ``eval`` subcommand: evaluate a policy checkpoint in its OGBench env."""
    e = sub.add_parser("eval", help="evaluate a policy checkpoint in its OGBench env")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--env")
    e.add_argument("--episodes", type=int, default=50)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--deterministic", action="store_true", help="w = 0 instead of w ~ q_B")
    e.add_argument("--per-episode", action="store_true")
    e.set_defaults(func=_eval)


def _add_diagnose_parser(sub) -> None:
    """The ``diagnose`` subcommand: critic Q vs Monte Carlo returns."""
    d = sub.add_parser(
        "diagnose", help="critic Q vs Monte Carlo returns of the policy's own rollouts, log summary"
    )
    d.add_argument(
        "--checkpoint",
        required=True,
        help="a run directory, its checkpoints/latest or a step directory",
    )
    d.add_argument("--episodes", type=int, default=10)
    d.add_argument("--seed", type=int, default=20_000)
    d.add_argument(
        "--ranking-episodes",
        type=int,
        default=0,
        help="also branch the policy's candidate chunks at its rollouts' states: does Q rank "
        "them as their returns do? (~20 s per episode)",
    )
    d.set_defaults(func=_diagnose)


def _add_plot_parser(sub) -> None:
    """The ``plot`` subcommand: a run's training and learning curves."""
    pl = sub.add_parser(
        "plot",
        help="write RUN_DIR/training_curves.png (losses, success) and "
        "RUN_DIR/learning_curve.png (success, mean Q, projected latents)",
    )
    pl.add_argument("run_dir")
    pl.set_defaults(func=_plot)


def _add_export_parser(sub) -> None:
    """The ``export`` subcommand: a policy's acting path to ONNX."""
    x = sub.add_parser(
        "export", help="export a policy's acting path to ONNX (checked against torch)"
    )
    x.add_argument(
        "policy", help="a run directory, its checkpoints/latest, a checkpoint or a policy directory"
    )
    x.add_argument("--onnx", required=True, help="output .onnx file (never replaced)")
    x.set_defaults(func=_export)


def _add_figure_parser(sub) -> None:
    """The ``figure`` subcommand: reproduce a paper figure."""
    f = sub.add_parser("figure", help="reproduce a paper figure: reach-avoid (Figures 1, 2, 3, 7)")
    f.add_argument("name", choices=["reach-avoid"])
    f.add_argument("--out", required=True, help="output directory (PNGs, results.json, policies/)")
    f.add_argument(
        "--steps", type=int, default=8000, help="offline training steps per method (default 8000)"
    )
    f.add_argument("--seed", type=int, default=0)
    f.add_argument(
        "--rollouts", type=int, default=10, help="rollouts per start range and method (default 10)"
    )
    f.add_argument(
        "--bandit-iters",
        type=int,
        default=600,
        help="iterations of each Figure 3/7 bandit (default 600)",
    )
    f.add_argument(
        "--episodes", type=int, default=300, help="behaviour episodes to generate (default 300)"
    )
    f.add_argument(
        "--dataset", help="an existing reach-avoid .npz (laser-data generate reach-avoid)"
    )
    f.add_argument(
        "--workers",
        type=int,
        default=0,
        help="parallel processes, one thread each (0: min(2, cores))",
    )
    f.add_argument(
        "--methods", help="comma-separated subset of the methods (LASER is always needed)"
    )
    f.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config field for every method, e.g. hidden_dims=64,64,64",
    )
    f.set_defaults(func=_figure)


def _add_compare_parser(sub) -> None:
    """The ``compare`` subcommand: several runs' evaluation curves side by side."""
    c = sub.add_parser(
        "compare",
        help="several runs' evaluation curves side by side: a CSV, a PNG, a summary table",
    )
    c.add_argument("runs", nargs="+", metavar="LABEL:SEED=RUN_DIR")
    c.add_argument(
        "--csv", type=Path, help="write one row per evaluation (variant,seed,step,success,mean_q)"
    )
    c.add_argument("--png", type=Path, help="write success and critic mean Q vs steps")
    c.add_argument("--title", default="")
    c.set_defaults(func=_compare)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="laser-train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    _add_train_parser(sub)
    _add_eval_parser(sub)
    _add_diagnose_parser(sub)
    _add_plot_parser(sub)
    _add_export_parser(sub)
    _add_figure_parser(sub)
    from . import sweep, table  # neither imports Ray, torch or matplotlib here

    sweep.add_parser(sub)
    table.add_parser(sub)
    from . import package, snapshot

    package.add_parser(sub)
    snapshot.add_parser(sub)
    _add_compare_parser(sub)
    return p


TRAINING_COMMANDS = ("train", "sweep")  # the ones that get MKL's vectorised path on AMD (mkl_path)


def main(argv: list[str] | None = None) -> int:
    if argv is None and sys.argv[1:2] and sys.argv[1] in TRAINING_COMMANDS:
        from . import mkl_path  # a process of its own only (an in-process call keeps its process)

        mkl_path.reexec_for_training("laser-train")
    args = build_parser().parse_args(argv)
    # gymnasium warns that OGBench's float64 bounds become float32 at every env made: nothing a
    # user can act on (the bounds are OGBench's), four lines before every command's output
    warnings.filterwarnings("ignore", message=".*precision lowered by casting.*")
    from .data.load import DatasetError
    from .policy import CheckpointError

    try:
        return args.func(args)
    except (CheckpointError, DatasetError, FileExistsError, ValueError, FloatingPointError) as e:
        print(f"laser-train: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # a second Ctrl-C while training, or one in any other command
        print("laser-train: interrupted; the last complete checkpoint is kept", file=sys.stderr)
        return 130
    except (
        OSError
    ) as e:  # disk full, permissions: the last checkpoint is intact (written atomically)
        where = f" ({e.filename})" if getattr(e, "filename", None) else ""
        print(
            f"laser-train: error: {e.strerror or e}{where}; the last complete checkpoint is kept",
            file=sys.stderr,
        )
        return 2


if __name__ == "__main__":
    sys.exit(main())
