"""Latency of one act call (not a test): torch eager vs the node's traced fast path vs onnxruntime,
at batch 1 and 16, on the same policy, one thread each. Prints one JSON document.

    .venv/bin/python benchmarks/bench_onnx.py                     # the shipped policy
    .venv/bin/python benchmarks/bench_onnx.py --policy runs/laser --repeats 300

Each row is the act path alone (noise drawn by the torch policy, as the node does):
``ChunkPolicy.act`` (eager), ``build_traced_policy(...).act`` (batch 1 only: the node traces batch
1) and ``OnnxChunkPolicy.act`` (onnxruntime CPU provider, one intra-op thread). p50 / p99 in ms,
measured after 20 warm-up calls; the three paths are first checked to agree (traced: bit for bit;
onnx: 1e-4).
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

DEFAULT = Path(__file__).resolve().parents[1] / 'laser_ros' / 'policies' / 'cube-single-play-task2'


def timed(fn, repeats: int) -> dict:
    for _ in range(20):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    ms = 1e3 * np.asarray(ts)
    return {
        'p50_ms': round(float(np.percentile(ms, 50)), 3),
        'p99_ms': round(float(np.percentile(ms, 99)), 3),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--policy', default=str(DEFAULT))
    ap.add_argument('--repeats', type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from laser_train.acting import build_traced_policy
    from laser_train.onnx_policy import OnnxChunkPolicy, export_onnx
    from laser_train.policy import load_policy, weights_digest

    policy, _ = load_policy(args.policy)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.time()
        report = export_onnx(args.policy, Path(tmp) / 'policy.onnx')
        export_s = time.time() - t0
        runner = OnnxChunkPolicy(report['onnx'], policy, weights_digest(args.policy), threads=1)
        traced, why = build_traced_policy(policy)
        rows = {}
        for b in (1, 16):
            obs = torch.randn(b, policy.spec.obs_dim, generator=torch.Generator().manual_seed(b))
            gen = torch.Generator().manual_seed(0)
            row = {
                'eager': timed(lambda: policy.act(obs, False, gen), args.repeats),
                'onnxruntime': timed(lambda: runner.act(obs, False, gen), args.repeats),
            }
            if b == 1 and traced is not None:
                row['traced'] = timed(lambda: traced.act(obs, False, gen), args.repeats)
            row['eager_over_onnx_p50'] = round(
                row['eager']['p50_ms'] / row['onnxruntime']['p50_ms'], 2
            )
            rows[f'batch_{b}'] = row
    print(
        json.dumps(
            {
                'policy': args.policy,
                'spec': {
                    k: getattr(policy.spec, k)
                    for k in ('agent', 'obs_dim', 'latent_dim', 'hidden_dims', 'flow_steps')
                },
                'export_s': round(export_s, 1),
                'onnx_max_abs_error': report['max_abs_error'],
                'traced': why,
                'torch': torch.__version__,
                'cpu': platform.processor() or platform.machine(),
                'threads': 1,
                'latency': rows,
            },
            indent=2,
            default=str,
        )
    )


if __name__ == '__main__':
    main()
