"""Training throughput (it/s) of BC, LASER (adjoint matching) and the bptt variant, one run, one machine.

Synthetic batches of cube-single-play's shapes (obs 28, action 5, h = 5, so d = 25) in the format of
``laser_train.batches.ChunkSampler``; networks from ``config.make_config(preset)`` ('cpu' and
'paper' = Table 1). Prints one JSON document. The paper reports 123 it/s (LASER) vs 34 it/s (BPTT),
3.6x, on an RTX 4090 (Table 4, Sec. 5 Q3).

    python benchmarks/bench_train.py                      # both presets, JSON on stdout
    python benchmarks/bench_train.py --profile laser      # + torch.profiler table of one LASER step
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import torch

from laser_train.agents import make_agent
from laser_train.config import make_config

OBS, ACT, H = 28, 5, 5
ENV = "cube-single-play-singletask-task2-v0"


def synthetic_batch(b: int, gamma: float = 0.995, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    n = torch.randint(1, H + 1, (b,), generator=g)
    mask = (torch.rand(b, generator=g) > 0.1).float()
    return {"observations": torch.randn(b, OBS, generator=g),
            "actions": torch.rand(b, H, ACT, generator=g) * 2 - 1,
            "valid": (torch.arange(H)[None, :] < n[:, None]).float(),
            "rewards": -torch.rand(b, generator=g) * n, "next_observations": torch.randn(b, OBS, generator=g),
            "discounts": gamma ** n.float() * mask, "horizon_steps": n.float()}


def build(preset: str, agent: str, variant: str = "adjoint", **kw):
    cfg = make_config(preset, agent=agent, variant=variant, env=ENV, horizon=H, rho=0.5).resolved()
    return make_agent(cfg, OBS, ACT, **kw), cfg


def its_per_s(agent, batch, iters: int, warmup: int) -> float:
    for _ in range(warmup):
        agent.update(batch)
    t0 = time.perf_counter()
    for _ in range(iters):
        agent.update(batch)
    return iters / (time.perf_counter() - t0)


RUNS = {  # name -> (agent, variant, extra kwargs)
    "bc": ("bc", "adjoint", {}),
    "laser": ("laser", "adjoint", {}),
    "bptt": ("laser", "bptt", {}),
    "bptt_hutchinson": ("laser", "bptt", {"entropy_estimator": "hutchinson"}),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--runs", default="bc,laser,bptt,bptt_hutchinson")
    ap.add_argument("--iters", default="cpu=20,paper=3", help="timed iterations per preset")
    ap.add_argument("--bptt-iters", default="cpu=3,paper=1", help="timed iterations of the (slow) exact-divergence bptt")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--profile", default="", help="'laser' (or another run name): profile one step of it on the cpu preset")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    iters = dict(kv.split("=") for kv in args.iters.split(","))
    bptt_iters = dict(kv.split("=") for kv in args.bptt_iters.split(","))
    out = {"machine": platform.processor() or platform.machine(), "torch": torch.__version__,
           "threads": torch.get_num_threads(), "shapes": {"obs": OBS, "action": ACT, "h": H, "d": H * ACT},
           "it_per_s": {}}
    for preset in args.presets.split(","):
        res = {}
        for name in args.runs.split(","):
            agent_name, variant, kw = RUNS[name]
            agent, cfg = build(preset, agent_name, variant, **kw)
            batch = synthetic_batch(cfg.batch_size)
            n = int((bptt_iters if name == "bptt" else iters)[preset])
            res[name] = round(its_per_s(agent, batch, n, args.warmup), 3)
        if "laser" in res and "bptt" in res:
            res["ratio_laser_over_bptt"] = round(res["laser"] / res["bptt"], 2)
        if "laser" in res and "bptt_hutchinson" in res:
            res["ratio_laser_over_bptt_hutchinson"] = round(res["laser"] / res["bptt_hutchinson"], 2)
        out["it_per_s"][preset] = {"hidden_dims": list(cfg.hidden_dims), "batch_size": cfg.batch_size, **res}
    print(json.dumps(out, indent=2))
    if args.profile:
        from torch.profiler import ProfilerActivity, profile
        agent_name, variant, kw = RUNS[args.profile]
        agent, cfg = build("cpu", agent_name, variant, **kw)
        batch = synthetic_batch(cfg.batch_size)
        agent.update(batch)
        with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
            agent.update(batch)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))


if __name__ == "__main__":
    main()
