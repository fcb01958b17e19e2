"""Fixtures for the laser_ros.comm tests (helpers live in comm_support.py)."""

from __future__ import annotations

import pytest
from comm_support import PEER, Proc, require_rclpy


@pytest.fixture(params=['dds', 'rclpy'])
def backend(request) -> str:
    """Run a test on each backend; 'rclpy' is skipped (with the reason) where it cannot run."""
    if request.param == 'rclpy':
        require_rclpy()
    return request.param


@pytest.fixture
def spawn():
    """spawn(args, backend='dds') -> Proc; every process is killed at the end of the test."""
    procs: list[Proc] = []

    def make(args: list[str], backend: str = 'dds', env: dict | None = None) -> Proc:
        p = Proc(args, backend, env)
        procs.append(p)
        return p

    yield make
    for p in procs:
        p.kill()


@pytest.fixture
def peer(spawn):
    """peer(mode, *args, backend='dds') -> Proc running tests/comm/peer.py."""

    def make(mode: str, *args: str, backend: str = 'dds', env: dict | None = None) -> Proc:
        return spawn([PEER, mode, *args], backend, env)

    return make


def pytest_collection_modifyitems(config, items):
    """Multi-process transport tests on rclpy get one rerun: Fast DDS discovery between freshly
    started processes stalls now and then on this machine (about 1 run in 20 of one such test,
    e.g. a reader that never matched within the test's budget). A second failure fails the run; a
    rerun is reported by pytest (`R` in the progress line), never hidden."""
    for item in items:
        if 'test_comm_processes' in item.nodeid and '[rclpy]' in item.nodeid:
            item.add_marker(pytest.mark.flaky(reruns=1, reruns_delay=1))
