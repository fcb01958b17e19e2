"""Support for the laser_ros.comm tests: loopback-only DDS and Fast DDS, a per-session domain
id, rclpy detection, and a helper to run peers as separate processes. (A uniquely named
module, so that test files can import it beside the project's tests/conftest.py.)"""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PEER = str(Path(__file__).with_name('peer.py'))

# Loopback only, no multicast, unicast discovery on 127.0.0.1 -- for this process (in-process
# nodes) and every child. A per-session domain id keeps parallel runs apart.
from laser_ros.comm.dds_backend import loopback_config_xml  # noqa: E402

DOMAIN_ID = 100 + (os.getpid() % 100)
os.environ['CYCLONEDDS_URI'] = loopback_config_xml()
os.environ['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
os.environ.setdefault('LASER_ROS_BACKEND', 'dds')
# rclpy-backend peers (rmw_fastrtps_cpp, Jazzy's default RMW): loopback only, no multicast
os.environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(Path(__file__).with_name('fastdds_loopback.xml'))


# The interpreter for rclpy-backend processes: this one (on a ROS 2 Jazzy host, where pytest
# runs in the ROS environment), or LASER_ROS_RCLPY_PYTHON, e.g. a throwaway venv with PyPI's
# `ros-jazzy-rclpy[fastrtps]` wheels (see docs/ros.md).
RCLPY_PYTHON = os.environ.get('LASER_ROS_RCLPY_PYTHON') or sys.executable


def python_for(backend: str) -> str:
    return RCLPY_PYTHON if backend == 'rclpy' else sys.executable


def rclpy_available() -> tuple[bool, str]:
    """Whether a real rclpy initialises here, probed in a child (never in this process)."""
    code = (
        'import sys\n'
        'from laser_ros.comm import rclpy_backend\n'
        'ok, why = rclpy_backend.probe()\n'
        'print(why)\n'
        'sys.exit(0 if ok else 1)\n'
    )
    try:
        r = subprocess.run(
            [RCLPY_PYTHON, '-c', code],
            capture_output=True,
            text=True,
            cwd=REPO,
            timeout=60,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
    except OSError as e:
        return False, f'{RCLPY_PYTHON}: {e}'
    return r.returncode == 0, (r.stdout.strip() or r.stderr.strip()[-300:])


_RCLPY: list[tuple[bool, str]] = []


def require_rclpy() -> None:
    if not _RCLPY:
        _RCLPY.append(rclpy_available())
    ok, why = _RCLPY[0]
    if not ok:
        pytest.skip(f'rclpy backend tests need a ROS 2 Jazzy rclpy that initialises; here: {why}')


def unique(prefix: str = 't') -> str:
    return f'{prefix}_{uuid.uuid4().hex[:8]}'


class Proc:
    """A child process whose stdout lines can be awaited and whose stderr is kept."""

    def __init__(self, args: list[str], backend: str = 'dds', env: dict | None = None) -> None:
        e = dict(os.environ)
        e['PYTHONPATH'] = str(REPO) + os.pathsep + e.get('PYTHONPATH', '')
        e['LASER_ROS_BACKEND'] = backend
        e['PYTHONUNBUFFERED'] = '1'
        if env:
            e.update(env)
        self.args = args
        self.p = subprocess.Popen(
            [python_for(backend), *args],
            cwd=REPO,
            env=e,
            text=True,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self._q: queue.Queue[str | None] = queue.Queue()
        self._seen = 0
        threading.Thread(
            target=self._pump, args=(self.p.stdout, self.out, True), daemon=True
        ).start()
        threading.Thread(
            target=self._pump, args=(self.p.stderr, self.err, False), daemon=True
        ).start()

    def _pump(self, stream, sink: list[str], to_queue: bool) -> None:
        for line in stream:
            line = line.rstrip('\n')
            sink.append(line)
            if to_queue:
                self._q.put(line)
        if to_queue:
            self._q.put(None)

    def expect(self, prefix: str, timeout: float = 15.0) -> str:
        """Wait for the next stdout line starting with prefix (earlier lines are skipped)."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            if left <= 0:
                break
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                self._q.put(None)
                break
            if line.startswith(prefix):
                return line[len(prefix) :].strip()
        raise AssertionError(
            f'{self.args}: no line {prefix!r} within {timeout}s\n'
            f'stdout:\n' + '\n'.join(self.out[-30:]) + '\nstderr:\n' + '\n'.join(self.err[-30:])
        )

    def lines(self, prefix: str) -> list[str]:
        return [ln[len(prefix) :].strip() for ln in self.out if ln.startswith(prefix)]

    def send(self, text: str = 'go') -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(text + '\n')
        self.p.stdin.flush()

    def wait(self, timeout: float = 15.0) -> int:
        rc = self.p.wait(timeout)
        time.sleep(0.05)  # let the pump threads drain
        return rc

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 10.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        return self.wait(timeout)

    @property
    def stderr(self) -> str:
        return '\n'.join(self.err)

    def kill(self) -> None:
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait(5)
