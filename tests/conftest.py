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


# --------------------------------------------------------------------------- shared fixtures
# (helpers: tests/support/; these fixtures import them when first used)


@pytest.fixture(scope="session")
def policy_dir(tmp_path_factory):
    """A small untrained LASER policy folder for cube-single (obs 28, action 5, h 5)."""
    from support.nodes import write_policy

    return write_policy(tmp_path_factory.mktemp("policy") / "small")


@pytest.fixture(scope="module")
def small_policy(tmp_path_factory):
    """Such a policy folder of the module's own (the live-parameter and lifecycle tests)."""
    from support.nodes import write_policy

    return write_policy(tmp_path_factory.mktemp("small") / "a")


@pytest.fixture
def harness():
    """Node processes plus in-process test nodes on a private loopback domain."""
    from support.nodes import Harness

    h = Harness()
    yield h
    h.close()


@pytest.fixture(scope="module")
def enc():
    """The CDR encoder of the synthetic rollout bags (support.synth_bags)."""
    from support.synth_bags import Encoder

    return Encoder()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """The tiny regenerated cube-single dataset of the trainer tests (support.trainer_support)."""
    from support.trainer_support import make_tiny_dataset

    return make_tiny_dataset(tmp_path_factory.mktemp("data"))
