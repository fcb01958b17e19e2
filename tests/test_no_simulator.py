"""Training with no simulator: a 12-d observation / 6-d action dataset of a robot the project
does not model (the layout `laser-data from-bags` writes from a mapping) trains LASER with no
--env, is packaged, and is served in the robot's own action units."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from laser_train.cli import main as train_cli
from laser_train.data.generate import write_npz

pytestmark = pytest.mark.train

OBS, ACT = 12, 6
LOW = np.array([-3.0, -3.0, 0.0, 0.0, -0.5, 10.0])
HIGH = np.array([3.0, 3.0, 1.0, 2.0, 0.5, 20.0])


def write_dataset(path, episodes: int, seed: int) -> None:
    """Episodes of 40 steps: the observation drifts towards a goal, the action pushes along it,
    in the robot's units (``LOW``..``HIGH``, outside [-1, 1]); every other episode succeeds."""
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("observations", "actions", "rewards", "masks", "terminals")}
    for e in range(episodes):
        x = rng.normal(size=OBS)
        for k in range(40):
            u = rng.uniform(size=ACT)
            rows["observations"].append(x.copy())
            rows["actions"].append(LOW + u * (HIGH - LOW))
            done = e % 2 == 0 and k == 38
            rows["rewards"].append(0.0 if done else -1.0)
            rows["masks"].append(0.0 if done else 1.0)
            rows["terminals"].append(k == 39)
            x = 0.9 * x + 0.1 * rng.normal(size=OBS)
    write_npz(
        str(path),
        {
            "observations": np.asarray(rows["observations"], np.float32),
            "actions": np.asarray(rows["actions"], np.float32),
            "rewards": np.asarray(rows["rewards"], np.float32),
            "masks": np.asarray(rows["masks"], np.float32),
            "terminals": np.asarray(rows["terminals"], bool),
        },
    )


TINY = [
    "--set",
    "hidden_dims=16,16",
    "--set",
    "batch_size=32",
    "--set",
    "num_critics=2",
    "--set",
    "log_every=10",
]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("nosim")
    write_dataset(root / "robot.npz", 6, 0)
    write_dataset(root / "robot-val.npz", 2, 1)
    (root / "robot.json").write_text(json.dumps({"control_dt": 0.1}))
    run = root / "run"
    args = [
        "train",
        "--agent",
        "laser",
        "--dataset",
        str(root / "robot.npz"),
        "--steps",
        "30",
        "--out",
        str(run),
        *TINY,
    ]
    assert train_cli(args) == 0
    assert train_cli(["package", str(run), "--out", str(root / "policy")]) == 0
    return root, run, root / "policy"


def test_trains_with_no_env_and_logs_held_out_numbers(trained):
    _root, run, _policy = trained
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["env"] == "" and cfg["eval_episodes"] == 0 and cfg["horizon"] == 5
    with open(run / "train_metrics.csv") as f:
        rows = list(csv.DictReader(f))
    for key in ("val_bc", "val_td", "val_q_data", "val_q_policy", "val_action_gap"):
        assert key in rows[0] and all(np.isfinite(float(r[key])) for r in rows), key
    assert json.loads((run / "eval.json").read_text())["episodes"] == 0


def test_the_packaged_policy_says_no_simulator_and_answers_in_the_robots_units(trained):
    from laser_train.acting import InputRejected, load_policy_server

    _root, _run, policy = trained
    doc = json.loads((policy / "policy.json").read_text())
    spec, meta = doc["spec"], doc["metadata"]
    assert (spec["obs_dim"], spec["action_dim"], spec["env"]) == (OBS, ACT, "")
    assert meta["simulator"] is False and spec["control_dt"] == pytest.approx(0.1)
    assert np.allclose(meta["action_scale"]["low"], LOW, atol=0.2)
    assert np.allclose(meta["action_scale"]["high"], HIGH, atol=0.2)
    assert "none: trained on recordings alone" in (policy / "PROVENANCE.md").read_text()
    srv, _meta, _path = load_policy_server(policy, seed=0)
    chunks = np.stack([srv.answer(np.random.default_rng(i).normal(size=OBS)) for i in range(20)])
    assert chunks.shape == (20, 5, ACT) and np.isfinite(chunks).all()
    lo, hi = np.asarray(meta["action_scale"]["low"]), np.asarray(meta["action_scale"]["high"])
    assert (chunks >= lo - 1e-9).all() and (chunks <= hi + 1e-9).all()
    assert (chunks[..., 5] > 5).all()  # in the robot's units, not [-1, 1]
    with pytest.raises(InputRejected, match="observation has 28 values, the policy expects 12"):
        srv.answer(np.zeros(28))


def test_an_env_with_a_simulator_free_dataset_or_eval_episodes_is_one_line(
    trained, tmp_path, capsys
):
    root, _run, _policy = trained
    for extra, words in (
        (["--env", "cube-single-play-singletask-task2-v0"], "has no simulator state"),
        (["--eval-episodes", "5"], "nothing to roll out in"),
    ):
        rc = train_cli(
            [
                "train",
                "--dataset",
                str(root / "robot.npz"),
                "--steps",
                "5",
                "--out",
                str(tmp_path / "r"),
                *extra,
                *TINY,
            ]
        )
        err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
        assert rc == 2 and len(err) == 1 and words in err[0], err
        assert not (tmp_path / "r").exists()


@pytest.mark.ros
def test_the_policy_node_serves_it_on_its_topics(trained, harness):
    """The node loads the simulator-free policy like any other: a 12-d observation gets a chunk of
    6-d points in the robot's units, stamped with the dataset's control period; a 28-d one is
    refused."""
    from laser_ros.comm import QoSProfile, msg_type
    from sim_bridge.tools.rollout import POLICY_MODULE
    from support.nodes import time_msg

    _root, _run, policy = trained
    h = harness
    pol = h.start('policy', POLICY_MODULE, {'checkpoint': str(policy), 'seed': 0})
    node = h.node()
    JointState = msg_type('sensor_msgs/msg/JointState')
    pub = node.create_publisher(JointState, '/laser/observation', QoSProfile(depth=10))
    chunks: list = []
    node.create_subscription(
        'trajectory_msgs/msg/JointTrajectory',
        '/laser/action_chunk',
        chunks.append,
        QoSProfile(depth=10),
    )
    h.until(lambda: 'READY' in pol.stdout_lines, 60, 'the policy node')
    h.until(lambda: pub.get_subscription_count() >= 1, 20, 'the policy node to subscribe')
    h.spin(0.5)
    for stamp, size in ((1_000, 28), (2_000, OBS)):
        m = JointState(position=[0.1] * size)
        m.header.stamp = time_msg(stamp)
        pub.publish(m)
    h.until(lambda: chunks, 20, 'an action chunk')
    h.spin(0.5)
    assert len(chunks) == 1, 'the 28-d observation is refused'
    c = chunks[0]
    pts = np.array([p.positions for p in c.points])
    assert pts.shape == (5, ACT) and (pts[:, 5] >= 9.5).all()  # robot units, not [-1, 1]
    t1 = c.points[1].time_from_start
    assert t1.sec + t1.nanosec * 1e-9 == pytest.approx(0.1)


def test_eval_and_rollout_refuse_it_in_one_line_before_starting_anything(trained, tmp_path, capsys):
    """There is no simulated task to run a policy of a robot's recordings in: `laser-train eval`
    said "pass --env", and `laser-rollout` started three processes that failed on the sizes."""
    from sim_bridge.tools.rollout import main as rollout_main

    _root, _run, policy = trained
    assert train_cli(["eval", "--checkpoint", str(policy), "--episodes", "1"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "error" in ln]
    assert len(err) == 1 and "trained with no simulator" in err[0], err
    out = tmp_path / "bag"
    assert rollout_main(["--checkpoint", str(policy), "--episodes", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trained with no simulator" in err[0] and not out.exists(), err
