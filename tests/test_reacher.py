"""The stand-in for a user's robot (sim_bridge/robots/reacher.py): Gymnasium's Reacher-v5 arm,
its success definition and the scripted noisy teleoperator whose recordings a learner must
improve on."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bridge.robots.reacher import (
    EPISODE_STEPS,
    SUCCESS_RADIUS,
    NoisyTeleoperator,
    ReacherArm,
    jacobian,
)

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def arm():
    a = ReacherArm()
    yield a
    a.close()


def test_kinematics_match_the_simulated_fingertip(arm):
    """The teleoperator steers with the arm's kinematics: its Jacobian must be the simulator's
    (a finite difference of the fingertip the model reports)."""
    s = arm.reset(3)
    import mujoco

    d = arm.env.data
    eps = 1e-6
    for j in range(2):
        q = d.qpos.copy()
        d.qpos[j] += eps
        mujoco.mj_forward(arm.env.model, d)
        moved = arm.env.get_body_com("fingertip")[:2].copy()
        d.qpos[:] = q
        mujoco.mj_forward(arm.env.model, d)
        assert np.allclose((moved - s.tip) / eps, jacobian(s.q)[:, j], atol=1e-4)


def test_an_episode_is_50_steps_and_success_is_the_final_distance(arm):
    s = arm.reset(0)
    n = 0
    while not arm.done:
        s = arm.step(np.zeros(2))
        n += 1
    assert n == EPISODE_STEPS and arm.dt == pytest.approx(0.02)
    assert s.distance == pytest.approx(float(np.linalg.norm(s.tip - s.target)))


def test_the_teleoperator_succeeds_in_a_third_to_a_half_of_its_episodes(arm):
    """Measured over 200 episodes (seeds 1000-1199): 0.38; a noiseless controller of the same
    family reaches 0.88, so there is room to improve on the data."""
    tel = NoisyTeleoperator(0)
    ok = 0
    for ep in range(100):
        s = arm.reset(1000 + ep)
        tel.start_episode()
        while not arm.done:
            a = tel.command(s)
            assert a.shape == (2,) and np.abs(a).max() <= 1.0
            s = arm.step(a)
        ok += s.distance < SUCCESS_RADIUS
    assert 0.25 <= ok / 100 <= 0.55, ok
