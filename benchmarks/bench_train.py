"""Training throughput: BC, LASER (adjoint matching) and ``bptt``, fp32 vs bf16, eager vs fused, 1
vs all threads, both presets; GFLOP per step and the fraction of a plain matmul's speed; policy act
latency.

Synthetic batches of cube-single-play's shapes (obs 28, action 5, h = 5, so d = 25) in the format of
``laser_train.batches.ChunkSampler``; networks from ``config.make_config(preset)`` ('cpu' and
'paper' = Table 1). Prints one JSON document (and a markdown table on stderr). The paper reports
123 it/s (LASER) vs 34 it/s (BPTT), 3.6x, on an RTX 4090 (Table 4, Sec. 5 Q3).

    python benchmarks/bench_train.py                  # everything (~10 min on 2 cores)
    python benchmarks/bench_train.py --quick          # LASER cpu preset only
    python benchmarks/bench_train.py --device cuda    # the same on a GPU (benchmarks/bench_gpu.sh)
    python benchmarks/bench_train.py --profile laser  # only: torch.profiler table of one LASER step
    python benchmarks/bench_train.py --mkl-compare    # only: MKL's default vs vectorised path
                                                      # (AMD CPUs)
    python benchmarks/bench_train.py --agents         # every agent (Table 4's comparison), cpu
                                                      # preset
Run it on an idle machine: the numbers are ratios measured side by side in one process.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import torch

from laser_train import kernels, mkl_path
from laser_train.agents import make_agent
from laser_train.config import make_config

OBS, ACT, H = 28, 5, 5
ENV = "cube-single-play-singletask-task2-v0"


def synthetic_batch(
    b: int, gamma: float = 0.995, seed: int = 0, device: str = "cpu"
) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(1, H + 1, (b,), generator=g)
    mask = (torch.rand(b, generator=g) > 0.1).float()
    out = {
        "observations": torch.randn(b, OBS, generator=g),
        "actions": torch.rand(b, H, ACT, generator=g) * 2 - 1,
        "valid": (torch.arange(H)[None, :] < n[:, None]).float(),
        "rewards": -torch.rand(b, generator=g) * n,
        "next_observations": torch.randn(b, OBS, generator=g),
        "discounts": gamma ** n.float() * mask,
        "horizon_steps": n.float(),
    }
    return {k: v.to(device) for k, v in out.items()}


def build(preset: str, agent: str, variant: str = "adjoint", device: str = "cpu", **kw):
    cfg_kw = {k: kw.pop(k) for k in ("precision", "fused") if k in kw}
    cfg = make_config(
        preset,
        agent=agent,
        extraction=variant,
        env=ENV,
        horizon=H,
        rho=0.5,
        device=device,
        **cfg_kw,
    ).resolved()
    return make_agent(cfg, OBS, ACT, **kw).to(device), cfg


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def its_per_s_for(agent, batch, seconds: float, device: str = "cpu") -> float:
    """``its_per_s`` with the iteration count sized
    from one timed warm-up update to ~``seconds``."""
    t0 = time.perf_counter()
    agent.update(batch)
    per = max(time.perf_counter() - t0, 1e-3)
    return its_per_s(agent, batch, max(3, min(300, int(seconds / per))), 2, device)


def its_per_s(agent, batch, iters: int, warmup: int, device: str = "cpu") -> float:
    for _ in range(warmup):
        agent.update(batch)
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        agent.update(batch)
    _sync(device)
    return iters / (time.perf_counter() - t0)


def gflop_per_step(agent, batch) -> float:
    """Matmul FLOPs of one update (forward, backward, the adjoints' VJPs), as torch.profiler counts
    them (``with_flops``; FlopCounterMode cannot follow ``autograd.grad`` inside a step)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        agent.update(batch)
    return sum(e.flops for e in prof.key_averages() if e.flops) / 1e9


def matmul_peak(
    dtype: torch.dtype, device: str, n: int = 2560, k: int = 512, m: int = 512, iters: int = 20
) -> float:
    """GFLOP/s of a plain ``(n, k) @ (k, m)`` matmul: the reference for 'fraction of peak'."""
    a, b = (
        torch.randn(n, k, device=device, dtype=dtype),
        torch.randn(k, m, device=device, dtype=dtype),
    )
    for _ in range(3):
        a @ b
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(iters):
        a @ b
    _sync(device)
    return 2 * n * k * m * iters / (time.perf_counter() - t0) / 1e9


def act_latency(preset: str, device: str, iters: int) -> dict[str, float]:
    """Batch-1 ``ChunkPolicy.act`` latency (eager fp32, as the node runs it): p50/p99 in ms."""
    agent, cfg = build(preset, "laser", device=device)
    policy = agent.policy.eval()
    obs = torch.randn(1, OBS, device=device)
    g = torch.Generator(device=device).manual_seed(0)
    for _ in range(5):
        policy.act(obs, generator=g)
    times = []
    for _ in range(iters):
        _sync(device)
        t0 = time.perf_counter()
        policy.act(obs, generator=g)
        _sync(device)
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return {
        "p50_ms": round(times[len(times) // 2], 3),
        "p99_ms": round(times[int(len(times) * 0.99) - 1], 3),
    }


def bench_agents(dev: str, seconds: float) -> None:
    """Table 4's comparison here: every registered agent, cpu preset, bf16 + fused, one thread."""
    from laser_train.agents import REGISTRY

    torch.set_num_threads(1)
    rows = []
    for name in REGISTRY:
        agent, cfg = build("cpu", name, device=dev)
        batch = synthetic_batch(cfg.batch_size, device=dev)
        rate = its_per_s_for(agent, batch, seconds, dev)
        rows.append(
            {
                "agent": name,
                "it_per_s": round(rate, 2),
                "precision": cfg.precision,
                "fused": cfg.fused,
            }
        )
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    print(
        json.dumps(
            {
                "machine": platform.processor() or platform.machine(),
                "torch": torch.__version__,
                "preset": "cpu",
                "threads": 1,
                "agents": rows,
            },
            indent=2,
        )
    )


def profile_step(which: str, dev: str) -> None:
    from torch.profiler import ProfilerActivity, profile

    agent_name, variant = {
        "bc": ("bc", "adjoint"),
        "laser": ("laser", "adjoint"),
        "bptt": ("laser", "bptt"),
    }[which]
    agent, cfg = build("cpu", agent_name, variant, device=dev)
    batch = synthetic_batch(cfg.batch_size, device=dev)
    for _ in range(2):
        agent.update(batch)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        agent.update(batch)
    print(
        f"{which}: cpu preset, precision {cfg.precision}, fused {cfg.fused}, "
        f"{torch.get_num_threads()} thread(s), "
        f"{mkl_path.describe() or 'MKL default path'}"
    )
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


def mkl_child(presets: list[str], seconds: float) -> None:
    """One process's rows for ``mkl_compare``: BC and LASER, fp32 + fused, all threads."""
    torch.set_num_threads(os.cpu_count() or 1)
    rows = []
    for preset in presets:
        for name in ("bc", "laser"):
            agent, cfg = build(preset, name, precision="fp32", fused=True)
            batch = synthetic_batch(cfg.batch_size)
            rows.append(
                {"preset": preset, "run": name, "it_per_s": its_per_s_for(agent, batch, seconds)}
            )
    print(json.dumps({"mkl_path": "vectorised" if mkl_path.loaded() else "default", "rows": rows}))


def mkl_compare(presets: list[str], seconds: float, repeats: int = 2) -> None:
    """MKL's default path vs the preloaded library (``laser_train.mkl_path``), each setting in a
    fresh process (the choice is made when MKL loads), ``repeats`` times, interleaved."""
    import subprocess

    lib = mkl_path.build_shim()
    base = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "LASER_MKL_SHIM_TRIED")}
    envs = {"default": base, "vectorised": mkl_path.preload_env(lib, base)}
    results: dict[tuple[str, str], dict[str, list[float]]] = {}
    for _ in range(repeats):
        for mode, env in envs.items():
            r = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--mkl-child",
                    "--presets",
                    ",".join(presets),
                    "--seconds",
                    str(seconds),
                ],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            doc = json.loads(r.stdout.strip().splitlines()[-1])
            assert doc["mkl_path"] == mode, doc
            for row in doc["rows"]:
                results.setdefault((row["preset"], row["run"]), {}).setdefault(mode, []).append(
                    row["it_per_s"]
                )
            print(json.dumps(doc), file=sys.stderr, flush=True)
    print(
        f"machine: {mkl_path.cpu_vendor() or platform.machine()}, {os.cpu_count()} threads, "
        f"fp32 + fused, torch {torch.__version__}"
    )
    print(
        "| preset | run | MKL default (it/s) | vectorised (it/s) | ratio |\n|---|---|---|---|---|"
    )
    for (preset, name), by in results.items():
        d, v = by["default"], by["vectorised"]
        print(
            f"| {preset} | {name} | {' / '.join(f'{x:.2f}' for x in d)} | "
            f"{' / '.join(f'{x:.2f}' for x in v)} | "
            f"{(sum(v) / len(v)) / (sum(d) / len(d)):.2f}x |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--device", default="cpu")
    ap.add_argument(
        "--threads", default=f"1,{os.cpu_count()}", help="thread counts to compare (CPU)"
    )
    ap.add_argument(
        "--seconds", type=float, default=6.0, help="target timed seconds per configuration"
    )
    ap.add_argument("--quick", action="store_true", help="LASER, cpu preset, all-threads only")
    ap.add_argument(
        "--agents",
        action="store_true",
        help="only: it/s of every agent (bc, laser, the baselines), cpu preset, bf16 + fused, "
        "1 thread",
    )
    ap.add_argument(
        "--profile",
        default="",
        help="only: 'laser' (or bc, bptt): profile one step, cpu preset, default config",
    )
    ap.add_argument(
        "--mkl-compare",
        action="store_true",
        help="only: BC and LASER (fp32, fused, all threads, both presets) on MKL's default path "
        "and with laser_train.mkl_path's library preloaded, each in its own process, twice, "
        "interleaved",
    )
    ap.add_argument("--mkl-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    dev = args.device
    if args.agents:
        return bench_agents(dev, args.seconds)
    if args.profile:
        return profile_step(args.profile, dev)
    if args.mkl_compare:
        return mkl_compare(args.presets.split(","), args.seconds)
    if args.mkl_child:
        return mkl_child(args.presets.split(","), args.seconds)
    presets = ["cpu"] if args.quick else args.presets.split(",")
    threads = [os.cpu_count()] if args.quick else [int(t) for t in args.threads.split(",")]
    if dev != "cpu":
        threads = [torch.get_num_threads()]
    fused_opts = [False, True] if dev == "cpu" and kernels.available() else [False]
    out = {
        "machine": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "device": dev,
        "fused_kernels": kernels.available(),
        "mkl_path": mkl_path.describe() or "default",
        "shapes": {"obs": OBS, "action": ACT, "h": H, "d": H * ACT},
        "matmul_gflops": {},
        "runs": [],
    }
    for t in threads:
        torch.set_num_threads(t)
        out["matmul_gflops"][t] = {
            p: round(
                matmul_peak(getattr(torch, {"fp32": "float32", "bf16": "bfloat16"}[p]), dev), 1
            )
            for p in ("fp32", "bf16")
        }
    for preset in presets:
        for t in threads:
            torch.set_num_threads(t)
            for name, agent_name, variant in (
                ("bc", "bc", "adjoint"),
                ("laser", "laser", "adjoint"),
                ("bptt", "laser", "bptt"),
            ):
                if args.quick and name != "laser":
                    continue
                for precision in ("fp32", "bf16"):
                    for fused in fused_opts:
                        # bptt (exact divergence, minutes per step at 4x512) only fp32 eager and the
                        # fastest path (bptt never uses the fused kernels: their double-backward
                        # fallback is slower)
                        if name == "bptt" and (precision, fused) not in (
                            ("fp32", False),
                            ("bf16", False),
                        ):
                            continue
                        agent, cfg = build(
                            preset,
                            agent_name,
                            variant,
                            device=dev,
                            precision=precision,
                            fused=fused,
                        )
                        batch = synthetic_batch(cfg.batch_size, device=dev)
                        t0 = time.perf_counter()
                        agent.update(batch)  # warm-up (and the kernels' first build)
                        per = max(time.perf_counter() - t0, 1e-3)
                        iters = max(2, min(200, int(args.seconds / per)))
                        rate = its_per_s(agent, batch, iters, 1, dev)
                        row = {
                            "preset": preset,
                            "run": name,
                            "threads": t,
                            "precision": precision,
                            "fused": fused,
                            "it_per_s": round(rate, 3),
                            "iters": iters,
                        }
                        if (precision, fused) in (
                            ("fp32", False),
                            ("bf16", fused_opts[-1]),
                        ) or name == "bptt":
                            gf = gflop_per_step(agent, batch)
                            row["gflop_per_step"] = round(gf, 2)
                            row["fraction_of_matmul"] = round(
                                gf * rate / out["matmul_gflops"][t][precision], 3
                            )
                        out["runs"].append(row)
                        print(json.dumps(row), file=sys.stderr, flush=True)
    # LASER / bptt at the same settings
    ratios = []
    for r in out["runs"]:
        if r["run"] == "bptt":
            las = next(
                (
                    x
                    for x in out["runs"]
                    if x["run"] == "laser"
                    and all(x[k] == r[k] for k in ("preset", "threads", "precision", "fused"))
                ),
                None,
            )
            if las:
                ratios.append(
                    {
                        **{k: r[k] for k in ("preset", "threads", "precision", "fused")},
                        "laser_over_bptt": round(las["it_per_s"] / r["it_per_s"], 2),
                    }
                )
    out["laser_over_bptt"] = ratios
    torch.set_num_threads(threads[-1])
    out["act_latency_batch1"] = {p: act_latency(p, dev, 300) for p in presets}
    print(json.dumps(out, indent=2))
    print(
        "\n| preset | run | threads | precision | fused | it/s | GFLOP/step | of matmul peak |"
        "\n|---|---|---|---|---|---|---|---|",
        file=sys.stderr,
    )
    for r in out["runs"]:
        print(
            f"| {r['preset']} | {r['run']} | {r['threads']} | {r['precision']} | {r['fused']} | "
            f"{r['it_per_s']} | "
            f"{r.get('gflop_per_step', '')} | {r.get('fraction_of_matmul', '')} |",
            file=sys.stderr,
        )


if __name__ == "__main__":
    main()
