"""``laser-data``: regenerate OGBench manipulation datasets; inspect a dataset.

laser-data generate cube-single-play --episodes 1000 --seed 0 --out ~/.ogbench/data [--workers 2]
laser-data generate reach-avoid --episodes 300 --seed 0 --out data     # the paper's 2-D example
laser-data describe cube-single-play-singletask-task2-v0 [--dataset-path F | --dataset-dir D]
laser-data digest data/cube-single-play-v0.npz [--out digests.json] [--against digests.json]
laser-data from-bags bags/run1 [bags/run2 ...] --out data/recorded.npz [--val 0.1] [--env E]
laser-data merge data/cube-single-play-v0.npz data/recorded.npz --env E --out data/mix.npz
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
    _add_generate_parser(sub)
    _add_describe_parser(sub)
    _add_digest_parser(sub)
    _add_from_bags_parser(sub)
    _add_merge_parser(sub)
    return parser


def _add_generate_parser(sub) -> None:
    """``laser-data generate``: regenerate a dataset with OGBench's oracles."""
    g = sub.add_parser(
        'generate', help="regenerate an OGBench manipulation dataset with OGBench's oracles"
    )
    g.add_argument(
        'name',
        help='dataset name: cube-single-play, cube-double-noisy, scene-play, ... (-v0 optional)',
    )
    g.add_argument(
        '--episodes',
        type=int,
        required=True,
        help='training episodes (1001 steps each; OGBench: 1000)',
    )
    g.add_argument('--seed', type=int, default=0, help='base seed (default 0)')
    g.add_argument(
        '--out', required=True, help='output directory (writes <name>-v0.npz and <name>-v0-val.npz)'
    )
    g.add_argument(
        '--workers',
        type=int,
        default=min(2, os.cpu_count() or 1),
        help='worker processes (default: min(2, cores)); the output does not depend on it',
    )
    g.add_argument(
        '--val-episodes',
        type=int,
        default=None,
        help='validation episodes (default max(1, episodes // 10))',
    )
    g.add_argument('--max-steps', type=int, default=None, help=argparse.SUPPRESS)  # tests only
    g.add_argument('--no-progress', action='store_true', help='no progress bar')


def _add_describe_parser(sub) -> None:
    """``laser-data describe``: a single-task env's dataset counts."""
    d = sub.add_parser(
        'describe', help='load a single-task env through OGBench and print dataset counts'
    )
    d.add_argument('env_name', help='e.g. cube-single-play-singletask-task2-v0')
    d.add_argument('--dataset-path', default=None)
    d.add_argument('--dataset-dir', default=None)


def _add_digest_parser(sub) -> None:
    """``laser-data digest``: per-episode digests of a dataset file."""
    h = sub.add_parser(
        'digest',
        help="per-episode content digests of a dataset file; where it parts from another's",
    )
    h.add_argument('path', help='an .npz dataset file')
    h.add_argument(
        '--out', default=None, help='write the digests to this .json (kept beside a run)'
    )
    h.add_argument(
        '--against',
        default=None,
        help="a digest .json to compare with: the first episode that differs",
    )


def _add_from_bags_parser(sub) -> None:
    """``laser-data from-bags``: rollout bags -> an OGBench-layout dataset."""
    b = sub.add_parser(
        'from-bags', help='complete episodes of rollout bags -> an OGBench-layout dataset'
    )
    b.add_argument(
        'bags', nargs='+', help='rosbag2 directories or .mcap files (laser-rollout --out)'
    )
    b.add_argument('--out', required=True, help='dataset .npz to write (with FILE.json beside it)')
    b.add_argument('--env', default=None, help="single-task env (default: the first bag's)")
    b.add_argument(
        '--val',
        type=float,
        default=0.0,
        metavar='FRACTION',
        help='the last round(FRACTION * episodes) episodes (>= 1) go to FILE-val.npz',
    )
    g = b.add_argument_group(
        "any robot's bags (standard messages on its own topics; docs/own-robot.md)"
    )
    g.add_argument(
        '--observation',
        action='append',
        default=[],
        metavar='TOPIC:FIELD',
        help='an observation field (repeat: concatenated in order), e.g. /joint_states:position',
    )
    g.add_argument('--action', metavar='TOPIC:FIELD', help='the action field, e.g. /cmd:data')
    g.add_argument('--episode-topic', default='', metavar='TOPIC', help='a message starts one')
    g.add_argument(
        '--episode-gap', type=float, default=0.0, metavar='S', help='a gap of S s starts one'
    )
    g.add_argument('--success', default='', metavar='TOPIC', help="std_msgs/Bool: the episode's")
    g.add_argument('--labels', default='', metavar='FILE', help='YAML/JSON: success per episode')
    g.add_argument('--rate', type=float, default=0.0, metavar='HZ', help='steps at HZ')
    g.add_argument(
        '--max-age', type=float, default=0.0, metavar='S', help='older samples count as stale'
    )
    g.add_argument(
        '--control-dt',
        type=float,
        default=0.0,
        metavar='S',
        help="the robot's control period (default: the median step period of the bags)",
    )
    g.add_argument('--mapping', default='', metavar='YAML', help='all of the above in one file')


def _add_merge_parser(sub) -> None:
    """``laser-data merge``: concatenate the episodes of datasets."""
    m = sub.add_parser(
        'merge', help='concatenate the episodes of datasets (proportions in FILE.json)'
    )
    m.add_argument('inputs', nargs='+', help='.npz datasets (their -val.npz files are merged too)')
    m.add_argument('--env', required=True, help='single-task env the inputs are checked against')
    m.add_argument('--out', required=True, help='dataset .npz to write (with FILE.json beside it)')
    m.add_argument(
        '--repeat',
        type=int,
        nargs='+',
        default=None,
        metavar='N',
        help="times each input's episodes are included (one per input; default 1 each)",
    )


def _from_topics(args, log) -> int:
    """``from-bags`` with a mapping: bags of standard messages (laser_train.data.from_topics)."""
    from laser_train.data.from_bags import FromBagsError
    from laser_train.data.from_topics import Mapping, TopicsError, convert_topics, parse_field

    try:
        if args.env:
            raise TopicsError('--env is for rollout bags; a mapping needs no env')
        if args.mapping:
            if args.observation or args.action or args.control_dt:
                raise TopicsError('give the mapping by --mapping or by flags, not both')
            mapping = Mapping.from_yaml(args.mapping)
        else:
            if not args.action:
                raise TopicsError('--action TOPIC:FIELD is needed with --observation')
            mapping = Mapping(
                observations=[parse_field(o) for o in args.observation],
                action=parse_field(args.action),
                episode_topic=args.episode_topic,
                episode_gap_s=args.episode_gap,
                success_topic=args.success,
                labels=args.labels,
                rate_hz=args.rate,
                max_age_s=args.max_age,
                control_dt_s=args.control_dt,
            )
        s = convert_topics(
            args.bags,
            mapping,
            os.path.expanduser(args.out),
            val=args.val,
            argv=['laser-data', *args.argv],
            log=log,
        )
    except (TopicsError, FromBagsError) as e:
        print(f'laser-data: {e}', file=sys.stderr)
        return 2
    keys = (
        'episodes',
        'successes',
        'train_episodes',
        'val_episodes',
        'steps',
        'observation_dim',
        'action_dim',
        'counts',
        'sha256',
    )
    print(json.dumps({k: s[k] for k in keys}, sort_keys=True))
    return 0


def _from_bags(args) -> int:
    from laser_train.data.from_bags import FromBagsError, convert

    def log(line: str) -> None:
        print(f'laser-data: {line}', file=sys.stderr, flush=True)

    if args.observation or args.action or args.mapping:
        return _from_topics(args, log)

    try:
        s = convert(
            args.bags,
            os.path.expanduser(args.out),
            env_name=args.env,
            val=args.val,
            argv=['laser-data', *args.argv],
            log=log,
        )
    except FromBagsError as e:
        print(f'laser-data: {e}', file=sys.stderr)
        return 2
    keys = (
        'env',
        'train_path',
        'val_path',
        'train_episodes',
        'val_episodes',
        'transitions_train',
        'transitions_val',
        'successful_episodes',
        'hold_actions',
        'episodes_skipped',
        'bags_refused',
        'reward_check',
        'metadata_path',
    )
    print(json.dumps({k: s[k] for k in keys}, sort_keys=True))
    return 0


def _merge(args) -> int:
    from laser_train.data.load import DatasetError
    from laser_train.data.merge import MergeError, merge_files

    try:
        s = merge_files(
            args.inputs,
            os.path.expanduser(args.out),
            env_name=args.env,
            repeats=args.repeat,
            argv=['laser-data', *args.argv],
        )
    except (MergeError, DatasetError) as e:
        print(f'laser-data: {e}', file=sys.stderr)
        return 2
    print(
        json.dumps(
            {k: s[k] for k in ('train_path', 'val_path', 'sources', 'metadata_path')},
            sort_keys=True,
        )
    )
    return 0


def _digest(args) -> int:
    from laser_train.data.digest import (
        DigestError,
        compare,
        file_digests,
        read_digests,
        write_digests,
    )

    try:
        theirs = read_digests(args.against, for_file=args.path) if args.against else None
        ours = file_digests(args.path)
        if args.out:
            write_digests(ours, args.out)
    except DigestError as e:
        print(f'laser-data: {e}', file=sys.stderr)
        return 2
    out = {k: ours[k] for k in ('file', 'sha256', 'transitions')}
    out['episodes'] = len(ours['episodes'])
    if theirs is not None:
        out['against'] = compare(ours, theirs)
    print(json.dumps(out, sort_keys=True))
    # like cmp(1): 1 when the contents differ, so a script can branch on it
    return 0 if theirs is None or out['against']['same_content'] else 1


def _generate_reach_avoid(args) -> int:
    """The paper's 2-D reach-avoid example (``laser_train.envs.reach_avoid``): seconds, not
    hours."""
    from laser_train.envs.reach_avoid import generate_dataset, save_dataset

    out = os.path.expanduser(args.out)
    os.makedirs(out, exist_ok=True)
    paths = {}
    held = [
        p
        for p in ('reach-avoid-v0.npz', 'reach-avoid-v0-val.npz')
        if os.path.exists(os.path.join(out, p))
    ]
    if held:
        print(
            f'laser-data: {os.path.join(out, held[0])} already exists; '
            'remove it or choose another --out',
            file=sys.stderr,
        )
        return 2
    for split, episodes, seed in (
        ('train', args.episodes, args.seed),
        ('val', args.val_episodes or max(1, args.episodes // 10), args.seed + 1_000_000),
    ):
        if episodes <= 0:
            print(f'laser-data: --episodes must be positive, got {episodes}', file=sys.stderr)
            return 2
        path = os.path.join(
            out, 'reach-avoid-v0.npz' if split == 'train' else 'reach-avoid-v0-val.npz'
        )
        data = generate_dataset(episodes, seed)
        save_dataset(data, path)
        paths[split] = {
            'path': path,
            'episodes': episodes,
            'transitions': int(len(data['actions'])),
            'success_episodes': int((data['masks'] == 0).sum()),
        }
    print(json.dumps(paths, sort_keys=True))
    return 0


def _generate(args) -> int:
    from laser_train.data.generate import (
        EPISODE_STEPS,
        GenerationError,
        generate_dataset,
        write_metadata,
    )

    if args.name.removesuffix('-v0') == 'reach-avoid':
        return _generate_reach_avoid(args)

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
        _, train, val = load_task(
            args.env_name, dataset_path=args.dataset_path, dataset_dir=args.dataset_dir
        )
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
    if args.command == 'digest':
        return _digest(args)
    if args.command == 'from-bags':
        return _from_bags(args)
    if args.command == 'merge':
        return _merge(args)
    return _describe(args)


if __name__ == '__main__':
    sys.exit(main())
