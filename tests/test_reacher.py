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


@pytest.mark.ros
def test_teleoperated_episodes_over_ros_become_a_dataset(harness, tmp_path):
    """The driver and the teleoperator as two node processes speaking standard messages, the
    recorder writing their topics to MCAP, and `laser-data from-bags` with a mapping turning the
    bag into a dataset whose episodes and successes are the driver's."""
    import json

    from laser_train.data.from_topics import Mapping, convert_topics, parse_field

    h = harness
    bag = tmp_path / "teleop"
    topics = [
        "/reacher/joint_states:sensor_msgs/msg/JointState",
        "/reacher/target:geometry_msgs/msg/PointStamped",
        "/reacher/command:std_msgs/msg/Float64MultiArray",
        "/reacher/episode:std_msgs/msg/String",
        "/reacher/success:std_msgs/msg/Bool",
    ]
    rec = h.start("recorder", "sim_bridge.bag.recorder_node", {"bag": str(bag), "topics": topics})
    h.until(lambda: any(ln.startswith("RECORDING") for ln in rec.stdout_lines), 60, "the recorder")
    h.start("teleop", "sim_bridge.robots.reacher_teleop", {"seed": 0})
    drv = h.start("driver", "sim_bridge.robots.reacher_driver", {"episodes": 6, "seed": 1000})
    assert h.wait_exit(drv, 180) == 0, h.dump()
    summary = json.loads(
        next(ln for ln in drv.stdout_lines if ln.startswith("SUMMARY "))[len("SUMMARY ") :]
    )
    assert summary["episodes"] == 6 and summary["refused_commands"] == 0
    h.spin(1.0)  # the last messages reach the recorder
    assert rec.stop() == 0, h.dump()
    m = Mapping(
        observations=[
            parse_field("/reacher/joint_states:position"),
            parse_field("/reacher/joint_states:velocity"),
            parse_field("/reacher/target:point"),
        ],
        action=parse_field("/reacher/command:data"),
        episode_gap_s=0.15,  # the driver pauses 0.3 s between episodes
        success_topic="/reacher/success",
    )
    s = convert_topics([str(bag)], m, str(tmp_path / "reacher.npz"), log=lambda *_: None)
    assert s["episodes"] == 6 and s["successes"] == summary["successes"]
    assert s["observation_dim"] == 2 + 2 + 3 and s["action_dim"] == 2
    assert s["steps"] == 6 * 50 and s["counts"]["missing"] == 0
