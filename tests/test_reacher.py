"""The stand-in for a user's robot (sim_bridge/robots/reacher.py): Gymnasium's Reacher-v5 arm,
its success definition and the scripted noisy teleoperator whose recordings a learner must
improve on."""

from __future__ import annotations

import json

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


@pytest.fixture(scope="module")
def teleop_bag(tmp_path_factory):
    """Six teleoperated episodes over ROS 2: the driver and the teleoperator as two node
    processes speaking standard messages, the recorder writing their topics to MCAP; returns the
    bag, the converted dataset's summary and the driver's own summary."""
    from laser_train.data.from_topics import Mapping, convert_topics, parse_field
    from sim_bridge.robots import ROBOTS
    from support.nodes import Harness

    root = tmp_path_factory.mktemp("reacher")
    bag = root / "teleop"
    h = Harness()
    try:
        rec = h.start(
            "recorder",
            "sim_bridge.bag.recorder_node",
            {"bag": str(bag), "topics": list(ROBOTS["reacher"].topics)},
        )
        h.until(lambda: any(ln.startswith("RECORDING") for ln in rec.stdout_lines), 60, "recorder")
        h.start("teleop", "sim_bridge.robots.reacher_teleop", {"seed": 0})
        drv = h.start(
            "driver",
            "sim_bridge.robots.reacher_driver",
            {"episodes": 6, "seed": 1000, "wait_for_subscribers": 2},
        )
        assert h.wait_exit(drv, 180) == 0, h.dump()
        summary = json.loads(
            next(ln for ln in drv.stdout_lines if ln.startswith("SUMMARY "))[len("SUMMARY ") :]
        )
        h.spin(1.0)  # the last messages reach the recorder
        assert rec.stop() == 0, h.dump()
    finally:
        h.close()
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
    data = root / "reacher.npz"
    s = convert_topics([str(bag)], m, str(data), val=0.2, log=lambda *_: None)
    return root, data, s, summary


@pytest.mark.ros
def test_teleoperated_episodes_over_ros_become_a_dataset(teleop_bag):
    """`laser-data from-bags` with a mapping turns the bag into a dataset whose episodes and
    successes are the driver's."""
    _root, _data, s, summary = teleop_bag
    assert summary["episodes"] == 6 and summary["refused_commands"] == 0
    assert s["episodes"] == 6 and s["successes"] == summary["successes"]
    assert s["observation_dim"] == 2 + 2 + 3 and s["action_dim"] == 2
    assert s["steps"] == 6 * 50 and s["counts"]["missing"] == 0


@pytest.mark.ros
@pytest.mark.train
def test_a_policy_of_the_recordings_runs_on_the_robot_with_laser_rollout(teleop_bag, capsys):
    """Trained with no --env on those bags and packaged, the policy file carries the mapping
    (topics, fields, types); `laser-rollout --robot reacher` runs it over ROS 2 through
    laser_robot_adapter: every step of every episode gets a command (none refused), the driver's
    success count is printed, and the bag holds the robot's topics and the policy's."""
    from laser_train.cli import main as train_cli
    from rosbags.highlevel import AnyReader
    from sim_bridge.tools.rollout import main as rollout

    root, data, _s, _summary = teleop_bag
    run, policy = root / "run", root / "policy"
    tiny = ["--set", "hidden_dims=16,16", "--set", "batch_size=32", "--set", "num_critics=2"]
    assert (
        train_cli(["train", "--dataset", str(data), "--steps", "20", "--out", str(run), *tiny]) == 0
    )
    assert train_cli(["package", str(run), "--out", str(policy)]) == 0
    rec = json.loads((policy / "policy.json").read_text())["metadata"]["recording"]
    assert rec["action"] == "/reacher/command:data" and len(rec["observations"]) == 3
    assert rec["types"]["/reacher/target"] == "geometry_msgs/msg/PointStamped"
    capsys.readouterr()
    out = root / "eval"
    args = ["--robot", "reacher", "--checkpoint", str(policy), "--episodes", "2", "--seed", "9000"]
    assert rollout([*args, "--out", str(out), "--timeout", "240"]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if "success rate" in ln)
    assert "2 episodes, seed 9000" in line and "0 refused commands" in line, text
    with AnyReader([out]) as reader:
        topics = {c.topic for c in reader.connections}
    assert {"/reacher/command", "/laser/observation", "/laser/action_chunk"} <= topics
