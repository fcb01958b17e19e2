"""Run one scenario of a tests/faults module in a child process whose in-process test nodes are on
a chosen backend.

The pytest process is pinned to the DDS backend (tests/test_nodes.py, tests/comm: their harness
injects raw samples), and a process picks its backend once; rclpy also reads ROS_DOMAIN_ID once,
at init. So a scenario whose test nodes must be real rclpy nodes runs here instead:

    python tests/faults/backend_child.py MODULE FUNCTION JSON_ARGS

with LASER_ROS_BACKEND and ROS_DOMAIN_ID set by :func:`run_on_backend`; ``MODULE.FUNCTION(**args)``
returns a JSON-able dict, printed as one ``RESULT {json}`` line; a failed assertion exits 1 with
its traceback on stderr.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

TESTS = Path(__file__).resolve().parents[1]
REPO = TESTS.parent


def rclpy_usable() -> tuple[bool, str]:
    """Whether a real rclpy initialises here (probed in a child, never in the pytest process)."""
    code = (
        'import sys\nfrom laser_ros.comm import rclpy_backend\nok, why = rclpy_backend.probe()\n'
        'print(why)\nsys.exit(0 if ok else 1)\n'
    )
    try:
        r = subprocess.run(
            [sys.executable, '-c', code],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=120,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
    except (OSError, subprocess.TimeoutExpired) as e:
        return False, str(e)
    return r.returncode == 0, (r.stdout.strip() or r.stderr.strip()[-300:])


def run_on_backend(
    backend: str, module: str, function: str, args: dict[str, Any], *, domain: int, timeout: float
) -> dict[str, Any]:
    """``module.function(**args)`` in a child whose test nodes are on ``backend``; its result."""
    env = dict(
        os.environ,
        LASER_ROS_BACKEND=backend,
        ROS_DOMAIN_ID=str(domain),
        ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
        PYTHONUNBUFFERED='1',
        OMP_NUM_THREADS=os.environ.get('OMP_NUM_THREADS', '1'),
        PYTHONPATH=os.pathsep.join([str(TESTS), str(REPO), os.environ.get('PYTHONPATH', '')]),
    )
    r = subprocess.run(
        [sys.executable, str(Path(__file__)), module, function, json.dumps(args)],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=timeout,
    )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith('RESULT ')]
    for ln in r.stdout.splitlines():  # the scenario's own report lines (SOAK ..., FLOOD ...)
        if not ln.startswith('RESULT '):
            print(ln)
    assert r.returncode == 0 and lines, (
        f'{module}.{function} on {backend} failed (exit '
        f'{r.returncode})\n--- stdout:\n{r.stdout[-4000:]}\n'
        f'--- stderr:\n{r.stderr[-8000:]}'
    )
    return json.loads(lines[-1][len('RESULT ') :])


def main() -> int:
    module, function, args = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
    import importlib

    fn = getattr(importlib.import_module(module), function)
    print('RESULT ' + json.dumps(fn(**args)), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
