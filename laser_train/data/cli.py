"""``laser-data``: regenerate OGBench manipulation datasets; inspect a dataset.

    laser-data generate cube-single-play --episodes 1000 --seed 0 --out ~/.ogbench/data [--workers 2]
    laser-data describe cube-single-play-singletask-task2-v0 [--dataset-path F | --dataset-dir D]
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def _quiet_warnings() -> None:
    from laser_train.data.generate import quiet_warnings

    quiet_warnings()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='laser-data', description=__doc__.split('\n')[0])
    sub = parser.add_subparsers(dest='command', required=True)

    g = sub.add_parser('generate', help="regenerate an OGBench manipulation dataset with OGBench's oracles")
    g.add_argument('name', help='dataset name: cube-single-play, cube-double-noisy, scene-play, ... (-v0 optional)')
    g.add_argument('--episodes', type=int, required=True, help='training episodes (1001 steps each; OGBench: 1000)')
    g.add_argument('--seed', type=int, default=0, help='base seed (default 0)')
    g.add_argument('--out', required=True, help='output directory (writes <name>-v0.npz and <name>-v0-val.npz)')
    g.add_argument('--workers', type=int, default=min(2, os.cpu_count() or 1),
                   help='worker processes (default: min(2, cores)); the output does not depend on it')
    g.add_argument('--val-episodes', type=int, default=None, help='validation episodes (default max(1, episodes // 10))')
    g.add_argument('--max-steps', type=int, default=None, help=argparse.SUPPRESS)  # tests only
    g.add_argument('--no-progress', action='store_true', help='no progress bar')

    d = sub.add_parser('describe', help='load a single-task env through OGBench and print dataset counts')
    d.add_argument('env_name', help='e.g. cube-single-play-singletask-task2-v0')
    d.add_argument('--dataset-path', default=None)
    d.add_argument('--dataset-dir', default=None)
    return parser


def _generate(args) -> int:
    from laser_train.data.generate import EPISODE_STEPS, GenerationError, generate_dataset, write_metadata

    try:
        summary = generate_dataset(
            args.name,
            episodes=args.episodes,
            seed=args.seed,
            out_dir=os.path.expanduser(args.out),
            workers=args.workers,
            val_episodes=args.val_episodes,
            max_steps=args.max_steps or EPISODE_STEPS,
            progress=not args.no_progress,
        )
    except GenerationError as e:
        print(f'laser-data: {e}', file=sys.stderr)
        return 2
    summary['metadata_path'] = write_metadata(summary, argv=['laser-data', *args.argv])
    print(json.dumps(summary, sort_keys=True))
    return 0


def _describe(args) -> int:
    from laser_train.data.load import DatasetError, describe, load_task

    try:
        _, train, val = load_task(args.env_name, dataset_path=args.dataset_path, dataset_dir=args.dataset_dir)
    except (DatasetError, ValueError) as e:
        print(f'laser-data: {e}', file=sys.stderr)
        return 2
    out = {'train': describe(train), 'val': describe(val) if val is not None else None}
    print(json.dumps(out, sort_keys=True))
    return 0


def main(argv: list[str] | None = None) -> int:
    _quiet_warnings()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.argv = argv
    if args.command == 'generate':
        return _generate(args)
    return _describe(args)


if __name__ == '__main__':
    sys.exit(main())
