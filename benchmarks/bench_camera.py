"""Benchmark: what the bridge's camera costs -- Simulation steps/s with the camera off and on.

The ROS-free :class:`sim_bridge.bridge.simulation.Simulation` (the bridge's core) runs the same
fixed action sequence, in one process, with the camera off and on at 160x120 and 320x240
(``--fps`` frames per second of sim time, default 10: a frame every 2 steps of 0.05 s), the
configurations interleaved ``--repeats`` times (the median is reported, so a burst of load
elsewhere on the machine hits every configuration alike). Each camera configuration also
reports the time of one render and one JPEG encode and the bytes of a frame. The OpenGL
renderer is printed too: with Mesa's software ``llvmpipe`` a frame costs a large multiple of a
physics step; with a GPU's EGL much less.

    OMP_NUM_THREADS=1 python benchmarks/bench_camera.py [--steps 200] [--repeats 3] [--fps 10]

Prints one JSON document.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MUJOCO_GL", "egl")

ENV = "cube-single-play-singletask-task2-v0"
SIZES = [None, (160, 120), (320, 240)]  # None: camera off


def gl_renderer() -> str:
    try:
        import mujoco
        from OpenGL import GL

        m = mujoco.MjModel.from_xml_string(
            "<mujoco><worldbody><geom size='1'/></worldbody></mujoco>"
        )
        r = mujoco.Renderer(m, 8, 8)
        name = GL.glGetString(GL.GL_RENDERER).decode()
        r.close()
        return name
    except Exception as e:  # noqa: BLE001
        return f"unknown ({type(e).__name__})"


def run(sim, actions) -> tuple[float, int]:
    """Wall seconds and frames for a reset plus ``len(actions)`` steps (a reset whenever an
    episode ends)."""
    frames = 0
    t = time.perf_counter()
    sim.reset()
    frames += sim.take_frame() is not None
    for a in actions:
        if sim.needs_reset:
            sim.reset()
            frames += sim.take_frame() is not None
        sim.step(a, obs_stamp_ns=sim.stamp_ns, chunk_index=0)
        frames += sim.take_frame() is not None
    return time.perf_counter() - t, frames


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fps", type=float, default=10.0)
    a = ap.parse_args()

    import numpy as np

    from sim_bridge.bridge.camera import CameraConfig, encode
    from sim_bridge.bridge.simulation import Simulation

    actions = np.random.default_rng(0).uniform(-1, 1, size=(a.steps, 5))
    sims = {}
    for size in SIZES:
        cam = None if size is None else CameraConfig(width=size[0], height=size[1], fps=a.fps)
        sims[size] = Simulation(ENV, seed=0, camera=cam)
        run(sims[size], actions[:5])  # warm-up: compile, first GL context use
    times: dict = {s: [] for s in SIZES}
    frames: dict = {}
    for _ in range(a.repeats):
        for size in SIZES:
            dt, n = run(sims[size], actions)
            times[size].append(dt)
            frames[size] = n
    rows = []
    base = statistics.median(times[None])
    for size in SIZES:
        med = statistics.median(times[size])
        row = {
            "camera": "off" if size is None else f"{size[0]}x{size[1]}",
            "steps_per_s": a.steps / med,
            "seconds": med,
            "frames": frames[size],
            "slowdown": med / base,
        }
        if size is not None:
            sim = sims[size]
            t = time.perf_counter()
            img = sim.camera.render()
            t_render = time.perf_counter() - t
            t = time.perf_counter()
            data = encode(img, "jpeg", 85)
            t_enc = time.perf_counter() - t
            row.update(
                {
                    "render_ms": 1e3 * t_render,
                    "jpeg_encode_ms": 1e3 * t_enc,
                    "jpeg_bytes": len(data),
                    "ms_per_frame": 1e3 * (med - base) / max(1, frames[size]),
                }
            )
        rows.append(row)
    print(
        json.dumps(
            {
                "env": ENV,
                "steps": a.steps,
                "repeats": a.repeats,
                "camera_fps": a.fps,
                "frame_every_steps": sims[SIZES[1]].camera.interval,
                "gl_renderer": gl_renderer(),
                "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
                "cpu": platform.processor() or platform.machine(),
                "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                "results": rows,
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
