"""Shared test fixtures: deterministic torch, headless MuJoCo, one thread per process."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# The backend the user's commands get (auto: real rclpy where it is installed, as in .venv), kept
# before tests/comm pins its in-process probes to one backend: rollout tests run on this one.
os.environ.setdefault(
    "LASER_ROS_BACKEND_UNDER_TEST", os.environ.get("LASER_ROS_BACKEND", "") or "auto"
)

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


# Kinds of test (docs/testing.md) are marked where the tests are written: a module's `pytestmark`
# (ros, build, ray, train, sim, onnx, rclpy) and `@pytest.mark.slow` on each long test, with the
# reason beside it. `make test` runs what is not `slow`, `make test-all` all.
