r"""Speed of the deployment pipeline (not a test). Prints one JSON document.

1. Policy latency per action chunk at batch 1 (``PolicyServer.answer``: validation + act +
   checks), p50/p99 in ms, eager vs the traced fast path of ``laser_policy_node``; both paths
   are first checked to give bit-identical chunks for the same seed and observations.
2. Closed-loop rate (environment steps per second, first observation to last step):
   * in-process: ``laser_train.evaluate.run_episode`` stepping the same policy (eager, traced);
   * over ROS 2: ``sim_bridge_node`` + ``laser_policy_node`` as two processes (lockstep) on real
     rclpy (our exact-entity wait, and rclpy's stock executor) and on the fallback DDS backend,
     each as a fraction of the in-process rate; and the full
     ``laser-rollout`` trio (+ ``mcap_recorder``) on rclpy.

    .venv/bin/python benchmarks/bench_pipeline.py  # shipped policy, or a cpu-preset-sized one
    .venv/bin/python benchmarks/bench_pipeline.py --checkpoint runs/laser/checkpoints/latest \
        --episodes 5

Loopback only, private ROS_DOMAIN_ID (sim_bridge.tools.rollout.loopback_env).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), '..')))
os.environ.setdefault('OMP_NUM_THREADS', '1')

import numpy as np
import torch

ENV = 'cube-single-play-singletask-task2-v0'


def make_policy(directory: Path) -> Path:
    """A cpu-preset-sized LASER policy for cube-single (random weights: speed does not care)."""
    from laser_train.flows import base_sigma0
    from laser_train.policy import ChunkPolicy, PolicySpec, write_policy_files

    d = 5 * 5
    spec = PolicySpec(
        'laser',
        28,
        5,
        5,
        d,
        d**0.5,
        base_sigma0(d, d**0.5),
        10,
        (256, 256, 256),
        True,
        env=ENV,
        control_dt=0.05,
    )
    torch.manual_seed(0)
    write_policy_files(
        directory,
        ChunkPolicy(spec),
        {'agent': 'laser', 'env': ENV, 'step': 0, 'note': 'benchmark policy, random weights'},
    )
    return directory


def pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {
        'p50_ms': round(float(np.percentile(a, 50)), 4),
        'p99_ms': round(float(np.percentile(a, 99)), 4),
        'mean_ms': round(float(a.mean()), 4),
        'n': int(a.size),
    }


def latency(ckpt: Path, n: int) -> dict:
    from laser_train.acting import build_traced_policy
    from laser_train.acting import PolicyServer
    from laser_train.policy import load_policy

    pol, _ = load_policy(ckpt)
    traced, why = build_traced_policy(pol)
    assert traced is not None, why
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, pol.spec.obs_dim))
    out = {}
    chunks = {}
    for name, p in (('eager', pol), ('traced', traced)):
        srv = PolicyServer(p, seed=0)
        for o in obs[:50]:  # warm-up (the traced path's profiling runs)
            srv.answer(o)
        srv = PolicyServer(p, seed=0)
        ts, cs = [], []
        for o in obs:
            t = time.perf_counter()
            cs.append(srv.answer(o))
            ts.append(time.perf_counter() - t)
        out[name] = pct(ts)
        chunks[name] = cs
    out['identical_outputs'] = all(
        np.array_equal(a, b) for a, b in zip(chunks['eager'], chunks['traced'])
    )
    out['speedup_p50'] = round(out['eager']['p50_ms'] / out['traced']['p50_ms'], 2)
    return out


def benchmark_policy(checkpoint: str | None) -> tuple[Path, str]:
    """(policy directory, how it was chosen): ``checkpoint``, else the shipped policy, else a
    cpu-preset-sized random one (``make_policy``)."""
    from laser_ros.policy_node import DEFAULT_CHECKPOINT

    if checkpoint:
        return Path(checkpoint), checkpoint
    if (Path(DEFAULT_CHECKPOINT) / 'policy.json').exists():
        return Path(DEFAULT_CHECKPOINT), 'shipped'
    return (
        make_policy(Path(tempfile.mkdtemp(prefix='bench_policy_')) / 'p'),
        'cpu-preset-sized random policy (hidden 256x3)',
    )


def in_process(ckpt: Path, episodes: int, seed: int) -> dict:
    from laser_train.acting import build_traced_policy
    from laser_train.evaluate import make_eval_env, run_episode
    from laser_train.policy import load_policy

    pol, _ = load_policy(ckpt)
    traced, _ = build_traced_policy(pol)
    env = make_eval_env(ENV)
    out = {}
    for name, p in (('eager', pol), ('traced', traced)):
        g = torch.Generator().manual_seed(seed)
        t = time.perf_counter()
        steps = sum(run_episode(env, p, seed + i, generator=g).length for i in range(episodes))
        dt = time.perf_counter() - t
        out[name] = {'steps': steps, 'seconds': round(dt, 3), 'steps_per_s': round(steps / dt, 1)}
    return out


def over_dds(
    ckpt: Path,
    episodes: int,
    seed: int,
    record: bool,
    domain: int,
    backend: str = '',
    extra_env: dict[str, str] | None = None,
) -> dict:
    """The closed loop as separate node processes; ``backend`` (rclpy | dds) sets LASER_ROS_BACKEND
    for every node ('' = default); ``extra_env`` is added to every node's environment."""
    from sim_bridge.tools.rollout import (
        BRIDGE_MODULE,
        POLICY_MODULE,
        RECORDER_MODULE,
        Rollout,
        bridge_params,
        loopback_env,
        node_command,
        policy_params,
    )

    tmp = Path(tempfile.mkdtemp(prefix='bench_pipeline_'))
    env = loopback_env(domain)
    if backend:
        env['LASER_ROS_BACKEND'] = backend
    env.update(extra_env or {})
    run = Rollout(env=env, out=open(os.devnull, 'w'))
    names = ['bridge', 'policy'] + (['recorder'] if record else [])
    try:
        if record:
            run.start('recorder', node_command(RECORDER_MODULE, {'bag': str(tmp / 'bag')}))
        run.start('policy', node_command(POLICY_MODULE, policy_params(str(ckpt), seed=seed)))
        run.start(
            'bridge',
            node_command(BRIDGE_MODULE, bridge_params(ENV, episodes, seed=seed, recorder=record)),
        )
        how = run.wait_for('bridge', others=names[1:], timeout=600)
        run.stop(names[1:])
    finally:
        run.kill_all()
    s = run.summary
    if how != 'exited' or s is None:
        raise RuntimeError(
            f'DDS run failed ({how}): '
            + ' | '.join(
                list(c.stderr_tail)[-1] if c.stderr_tail else c.name for c in run.children.values()
            )
        )
    chunks = s['observations']
    return {
        'steps': s['steps'],
        'seconds': round(s['run_s'], 3),
        'steps_per_s': round(s['steps_per_s'], 1),
        'chunks': chunks,
        'ms_per_chunk_round_trip': round(1e3 * s['run_s'] / chunks, 3),
        'success_rate': s['success_rate'],
        'timeouts': s['timeouts'],
        'round_trip_ms': s.get('round_trip_ms'),
        'bag_messages': run.bag_messages,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument(
        '--checkpoint', default=None, help='policy (default: shipped, else a cpu-preset-sized one)'
    )
    ap.add_argument('--episodes', type=int, default=5)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('-n', type=int, default=1000, help='latency samples per path')
    ap.add_argument('--domain-id', type=int, default=None)
    ap.add_argument(
        '--repeats',
        type=int,
        default=1,
        help='closed loops run this many times, interleaved (in-process, then each ROS '
        'configuration); the medians and the median of the per-repeat ratios are reported',
    )
    a = ap.parse_args()
    torch.set_num_threads(1)
    from sim_bridge.tools.rollout import private_domain_id

    ckpt, which = benchmark_policy(a.checkpoint)
    from laser_train.policy import load_policy

    spec = load_policy(ckpt)[0].spec
    domain = a.domain_id if a.domain_id is not None else private_domain_id()
    res = {
        'benchmark': 'bench_pipeline',
        'machine': {
            'platform': platform.platform(),
            'python': platform.python_version(),
            'torch': torch.__version__,
            'cpus': os.cpu_count(),
            'torch_threads': 1,
            'load_avg_1m': round(os.getloadavg()[0], 2),
        },
        'policy': {
            'checkpoint': str(ckpt),
            'which': which,
            'obs_dim': spec.obs_dim,
            'action_dim': spec.action_dim,
            'horizon': spec.horizon,
            'hidden_dims': list(spec.hidden_dims),
            'flow_steps': spec.flow_steps,
        },
        'env': ENV,
        'episodes': a.episodes,
        'seed': a.seed,
        'latency_per_chunk_batch1': latency(ckpt, a.n),
    }
    # rclpy: our exact-entity wait (default) and rclpy's stock SingleThreadedExecutor
    # (docs/ros.md, "Spinning on rclpy"); then the fallback DDS backend
    configs = (
        ('rclpy', 'rclpy', {}),
        ('rclpy_stock_executor', 'rclpy', {'LASER_RCLPY_EXECUTOR': 'stock'}),
        ('dds', 'dds', {}),
    )
    # interleaved repeats: this VM's timings drift by +-10% from one run to the next, so a
    # ratio is taken within each repeat (in-process and ROS runs back to back) and the median kept
    reps = []
    for _ in range(max(1, a.repeats)):
        rep = {'in_process': in_process(ckpt, a.episodes, a.seed)}
        inproc = rep['in_process']['traced']['steps_per_s']
        for name, backend, extra in configs:
            row = over_dds(ckpt, a.episodes, a.seed, False, domain, backend, extra)
            row['of_in_process_traced'] = round(row['steps_per_s'] / inproc, 3)
            rep[name] = row
        reps.append(rep)
    med = lambda xs: round(float(np.median(xs)), 3)  # noqa: E731
    res['closed_loop_in_process'] = reps[-1]['in_process']
    res['closed_loop_bridge_policy'] = {name: reps[-1][name] for name, _, _ in configs}
    res['closed_loop_repeats'] = {
        'repeats': len(reps),
        'in_process_traced_steps_per_s': [r['in_process']['traced']['steps_per_s'] for r in reps],
        **{
            name: {
                'steps_per_s': [r[name]['steps_per_s'] for r in reps],
                'of_in_process_traced': [r[name]['of_in_process_traced'] for r in reps],
                'median_of_in_process_traced': med([r[name]['of_in_process_traced'] for r in reps]),
                'round_trip_p50_ms': [
                    (r[name].get('round_trip_ms') or {}).get('p50') for r in reps
                ],
            }
            for name, _, _ in configs
        },
    }
    res['closed_loop_with_recorder_rclpy'] = over_dds(
        ckpt, a.episodes, a.seed, True, domain, 'rclpy'
    )
    print(json.dumps(res, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
