"""Dataset generation speed, 1 vs 2 workers, on this machine in one run; prints JSON.

    .venv/bin/python benchmarks/bench_datagen.py [--name cube-single-play] [--episodes 4]
        [--workers 1 2]

Each run is the full ``laser-data generate`` pipeline (worker start-up, environment creation,
``episodes`` training episodes plus 1 validation episode of 1001 steps, writing both files), so
``transitions_per_s`` is what a user sees end to end; ``episode_s`` is the mean time of one
episode inside a worker (simulation + oracle only). Also checks that the files are identical.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))

from laser_train.data.generate import generate_dataset, quiet_warnings


def _digest(path: str) -> str:
    with open(path, 'rb') as f:
        return hashlib.sha256(f.read()).hexdigest()


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--name', default='cube-single-play')
    parser.add_argument('--episodes', type=int, default=4)
    parser.add_argument('--workers', type=int, nargs='+', default=[1, 2])
    parser.add_argument('--seed', type=int, default=0)
    args = parser.parse_args(argv)
    quiet_warnings()

    results = []
    digests = set()
    with tempfile.TemporaryDirectory(prefix='bench-datagen-') as tmp:
        for w in args.workers:
            out = os.path.join(tmp, f'w{w}')
            t0 = time.perf_counter()
            s = generate_dataset(
                args.name,
                episodes=args.episodes,
                seed=args.seed,
                out_dir=out,
                workers=w,
                val_episodes=1,
                progress=False,
            )
            wall = time.perf_counter() - t0
            episodes = s['train_episodes'] + s['val_episodes']
            transitions = episodes * (s['steps_per_episode'] - 1)
            digests.add((_digest(s['train_path']), _digest(s['val_path'])))
            results.append(
                {
                    'workers': w,
                    'episodes': episodes,
                    'transitions': transitions,
                    'wall_s': round(wall, 3),
                    'transitions_per_s': round(transitions / wall, 1),
                    'episode_s': round(s['mean_episode_seconds'], 3),
                }
            )
    report = {
        'benchmark': 'datagen',
        'dataset': args.name,
        'steps_per_episode': 1001,
        'cpu_count': os.cpu_count(),
        'load_avg_1m_at_end': round(os.getloadavg()[0], 2),
        'python': platform.python_version(),
        'runs': results,
        'speedup': round(results[-1]['transitions_per_s'] / results[0]['transitions_per_s'], 2)
        if len(results) > 1
        else None,
        'identical_files': len(digests) == 1,
    }
    print(json.dumps(report, indent=2))
    return report


if __name__ == '__main__':
    main()
