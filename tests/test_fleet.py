"""Fleet mode of laser_policy_node: one node process serves N robots, each on its own
topics, the observations of a tick answered in one forward pass; every robot's chunks equal what a
single-robot node with its seed sends (in-process reference; test_nodes.py shows that reference
is the single-robot node's), whatever the other robots send, and a bad observation on one robot
touches no other robot's answers or noise stream."""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import torch

from support.nodes import ENV_NAME, diag_values, ns, time_msg

from laser_ros.comm import QoSProfile, msg_type
from sim_bridge.tools.rollout import BRIDGE_MODULE, POLICY_MODULE, Child, node_command, robot_remaps
import pytest

pytestmark = [pytest.mark.ros]


def reference(policy_dir, seed: int, observations) -> list[np.ndarray]:
    """The chunks a single-robot node with ``seed`` sends for ``observations``, in order."""
    from laser_train.policy import load_policy

    pol, _ = load_policy(policy_dir)
    g = torch.Generator().manual_seed(seed)
    out = []
    for o in observations:
        a, _ = pol.act(torch.as_tensor(o, dtype=torch.float32).unsqueeze(0), False, g)
        out.append(a[0].double().numpy())
    return out


class FleetClient:
    """The robots' side: one observation publisher and one chunk subscriber per namespace."""

    def __init__(self, h, namespaces: list[str]) -> None:
        self.h = h
        self.node = n = h.node()
        self.JointState = msg_type('sensor_msgs/msg/JointState')
        self.pubs = [
            n.create_publisher(self.JointState, f'{x}/laser/observation', QoSProfile(depth=50))
            for x in namespaces
        ]
        self.chunks: list[list] = [[] for _ in namespaces]
        for i, x in enumerate(namespaces):
            n.create_subscription(
                'trajectory_msgs/msg/JointTrajectory',
                f'{x}/laser/action_chunk',
                self.chunks[i].append,
                QoSProfile(depth=100),
            )
        self.diags: list = []
        n.create_subscription(
            'diagnostic_msgs/msg/DiagnosticArray',
            '/diagnostics',
            self.diags.append,
            QoSProfile(depth=100),
        )

    def wait_ready(self, proc: Child) -> None:
        h = self.h
        h.until(lambda: 'READY' in proc.stdout_lines, 60, 'the fleet node')
        h.until(
            lambda: all(p.get_subscription_count() >= 1 for p in self.pubs), 20, 'its subscriptions'
        )
        # every robot's chunks reach us: the fewest readers any robot has, as the bridge reads it
        h.until(
            lambda: any(
                (diag_values(m, 'laser_policy_node') or {}).get('action_chunk_subscribers') == '1'
                for m in self.diags
            ),
            10,
            'the fleet identity',
        )
        h.spin(0.3)

    def send(self, i: int, stamp_ns: int, values) -> None:
        m = self.JointState(position=list(map(float, values)))
        m.header.stamp = time_msg(stamp_ns)
        m.header.frame_id = f'{i}:{stamp_ns}'
        self.pubs[i].publish(m)

    def status(self, name: str) -> dict[str, str]:
        """The last /diagnostics status ``name``."""
        for m in reversed(self.diags):
            v = diag_values(m, name)
            if v is not None:
                return v
        raise AssertionError(f'no status {name}')


def chunk_array(msg) -> np.ndarray:
    return np.array([list(p.positions) for p in msg.points])


def test_fleet_answers_each_robot_as_a_single_robot_node_with_its_seed(harness, policy_dir):
    h = harness
    fleet = h.start(
        'fleet',
        POLICY_MODULE,
        {
            'checkpoint': str(policy_dir),
            'robots': 3,
            'seed': 10,
            # a window, so that a tick's observations surely batch
            'batch_window_s': 0.03,
            'diagnostics_period_s': 0.2,
        },
    )
    c = FleetClient(h, [f'/robot_{i}' for i in range(3)])
    c.wait_ready(fleet)
    rng = np.random.default_rng(1)
    sent: list[list[tuple[int, np.ndarray]]] = [[], [], []]
    stamp = 1_000
    for _ in range(6):  # ticks: each robot sends 0..2 observations, interleaved, back to back
        order = [i for i in range(3) for _ in range(int(rng.integers(0, 3)))]
        for i in rng.permutation(order):
            o = rng.normal(size=28) * 2
            c.send(int(i), stamp, o)
            sent[int(i)].append((stamp, o))
            stamp += 1_000
        h.until(lambda: all(len(c.chunks[i]) == len(sent[i]) for i in range(3)), 15, 'the answers')
    assert sum(map(len, sent)) >= 6
    for i in range(3):
        got = c.chunks[i]
        assert [ns(m.header.stamp) for m in got] == [s for s, _ in sent[i]], (
            'answered in arrival order'
        )
        assert [m.header.frame_id for m in got] == [f'{i}:{s}' for s, _ in sent[i]]
        ref = reference(policy_dir, 10 + i, [o for _, o in sent[i]])
        for m, r in zip(got, ref):
            assert np.array_equal(chunk_array(m), r), f'robot {i}: chunk differs from seed {10 + i}'
    h.spin(0.5)
    agg = c.status('laser_policy_node')
    assert agg['robots'] == '3' and agg['seeds'] == '10,11,12' and agg['batching'] == 'exact'
    assert 'row-exact batched' in agg['inference_path'] and 'bit-identical' in agg['inference_path']
    assert int(agg['batch_size_max']) >= 2, 'observations of one tick share a forward pass'
    assert int(agg['batches']) < sum(map(len, sent))
    assert agg['chunks_published'] == str(sum(map(len, sent))) and agg['rejected_inputs'] == '0'
    assert agg['obs_dim'] == '28' and agg['horizon'] == '5' and agg['_level'] == 0
    for i in range(3):
        r = c.status(f'laser_policy_node/robot_{i}')
        assert r['observation_topic'] == f'/robot_{i}/laser/observation'
        assert r['action_topic'] == f'/robot_{i}/laser/action_chunk'
        assert r['seed'] == str(10 + i) and r['chunks_published'] == str(len(sent[i]))
    fleet.signal(signal.SIGINT)
    assert h.wait_exit(fleet, 15) == 0
    assert 'Traceback' not in '\n'.join(fleet.stderr_tail)


def test_a_bad_observation_on_one_robot_leaves_the_others_untouched(harness, policy_dir):
    h = harness
    names = ['/arm_a', 'arm_b', '/cell_2/arm_c']  # relative names are put under '/'
    fleet = h.start(
        'fleet',
        POLICY_MODULE,
        {
            'checkpoint': str(policy_dir),
            'robot_namespaces': names,
            'seeds': [3, 40, 5],
            'batch_window_s': 0.05,
            'diagnostics_period_s': 0.2,
        },
    )
    c = FleetClient(h, ['/arm_a', '/arm_b', '/cell_2/arm_c'])
    c.wait_ready(fleet)
    rng = np.random.default_rng(2)
    good = [rng.normal(size=28) for _ in range(6)]
    nan = good[0].copy()
    nan[4] = np.nan
    # one tick: the bad ones in the middle of the others' good ones
    c.send(0, 100, good[0])
    c.send(1, 200, nan)  # non-finite
    c.send(2, 300, good[1])
    c.send(1, 400, good[2][:20])  # wrong size
    c.send(1, 500, good[2])  # robot b's first valid observation
    big = good[3].copy()
    big[0] = 1e39  # beyond float32
    c.send(2, 600, big)
    h.until(
        lambda: len(c.chunks[0]) == 1 and len(c.chunks[1]) == 1 and len(c.chunks[2]) == 1,
        15,
        'the valid answers',
    )
    c.send(1, 700, good[4])  # next tick
    c.send(0, 800, good[5])
    h.until(lambda: len(c.chunks[1]) == 2 and len(c.chunks[0]) == 2, 15, 'the next answers')
    h.spin(0.5)  # nothing else may come
    assert [ns(m.header.stamp) for m in c.chunks[1]] == [500, 700]
    assert [[ns(m.header.stamp) for m in x] for x in (c.chunks[0], c.chunks[2])] == [
        [100, 800],
        [300],
    ]
    # the rejected observations drew no noise: robot b's answers are seed 40's first two draws
    assert all(
        np.array_equal(chunk_array(m), r)
        for m, r in zip(c.chunks[1], reference(policy_dir, 40, [good[2], good[4]]))
    )
    assert all(
        np.array_equal(chunk_array(m), r)
        for m, r in zip(c.chunks[0], reference(policy_dir, 3, [good[0], good[5]]))
    )
    assert np.array_equal(chunk_array(c.chunks[2][0]), reference(policy_dir, 5, [good[1]])[0])
    h.until(lambda: c.status('laser_policy_node')['rejected_inputs'] == '3', 5, 'the counts')
    a, b, cc = (c.status(f'laser_policy_node{x}') for x in ('/arm_a', '/arm_b', '/cell_2/arm_c'))
    assert (b['rejected_non_finite'], b['rejected_wrong_size'], b['chunks_published']) == (
        '1',
        '1',
        '2',
    )
    assert (cc['rejected_out_of_range'], cc['chunks_published']) == ('1', '1')
    assert (
        a['rejected_inputs'] == '0'
        and a['chunks_published'] == '2'
        and a['last_reject_reason'] == ''
    )
    assert any(
        diag_values(m, 'laser_policy_node/arm_b')
        and diag_values(m, 'laser_policy_node/arm_b')['_level'] == 2
        for m in c.diags
    ), 'a wrong-size observation is an ERROR for that robot'
    assert any(
        (diag_values(m, 'laser_policy_node') or {}).get('_level') == 2
        and 'expects 28' in diag_values(m, 'laser_policy_node')['_message']
        for m in c.diags
    )
    fleet.signal(signal.SIGINT)
    assert h.wait_exit(fleet, 15) == 0
    err = '\n'.join(fleet.stderr_tail)
    assert 'rejected observation' in err and '/arm_b' in err and 'Traceback' not in err


# slow: more multi-process rollouts with kills; the policy-node kill and restart stays
@pytest.mark.slow
def test_fleet_of_bridges_reproduces_each_robots_in_process_evaluation(harness, policy_dir):
    """Two sim_bridge_node processes side by side (robot_remaps) and a fleet node of three robots
    (the third never connects: each bridge waits for its own robot's readers only), lockstep, on the
    backend under test (rclpy by default): each robot's episode is evaluate()'s with its seed."""
    from laser_train.evaluate import evaluate
    from laser_train.policy import load_policy

    h = harness
    h.env['LASER_ROS_BACKEND'] = os.environ.get('LASER_ROS_BACKEND_UNDER_TEST', 'auto')
    fleet = h.start('fleet', POLICY_MODULE, {'checkpoint': str(policy_dir), 'robots': 3, 'seed': 7})
    bridges = []
    for i in range(2):
        cmd = node_command(
            BRIDGE_MODULE,
            {'env': ENV_NAME, 'episodes': 1, 'seed': 7 + i, 'wait_timeout_s': 60.0},
            robot_remaps(f'robot_{i}'),
        )
        bridges.append(Child(f'bridge{i}', cmd, h.env, h.events))
        h.children.append(bridges[-1])
    pol, _ = load_policy(policy_dir)
    want = [evaluate(ENV_NAME, pol, 1, seed=7 + i)['per_episode'][0] for i in range(2)]
    for b in bridges:
        assert h.wait_exit(b, 90) == 0, h.dump()
    fleet.signal(signal.SIGINT)
    assert h.wait_exit(fleet, 15) == 0, h.dump()
    for b, w in zip(bridges, want):
        s = json.loads(next(ln for ln in b.stdout_lines if ln.startswith('SUMMARY'))[8:])
        e = s['per_episode'][0]
        assert (e['seed'], e['length'], e['success']) == (w['seed'], w['length'], w['success'])
        assert (
            e['return'] == w['episode_return'] and s['timeouts'] == 0 and s['rejected_chunks'] == 0
        )
    assert any('a fleet of 3 robots' in ln for ln in fleet.stderr_tail)


def test_a_bad_fleet_is_refused_at_startup_with_one_line(harness, policy_dir):
    cases = [
        (
            {'robots': 2, 'robot_namespaces': ['/a', '/b', '/c']},
            'robots:=2 but robot_namespaces names 3 robots',
        ),
        ({'robot_namespaces': ['/a', 'a']}, '/a given twice'),
        ({'robots': 3, 'seeds': [1, 2]}, 'seeds names 2 seeds for 3 robots'),
        ({'robots': 2, 'seeds': [-1, -2]}, 'seeds must be >= 0, as seed is; got -1'),
        (
            {'robots': 2, 'batching': 'sometimes'},
            "'batching' of node '/laser_policy_node' must be one of 'exact', 'fast', 'none'",
        ),
        ({'robot_namespaces': ['/a', '1x']}, 'robot_namespaces: invalid namespace'),
        ({'robots': -1}, "'robots' of node '/laser_policy_node' must be in [0, 4096]"),
    ]
    procs = [
        harness.start(f'fleet{k}', POLICY_MODULE, {'checkpoint': str(policy_dir), **params})
        for k, (params, _) in enumerate(cases)
    ]
    for c, (_, text) in zip(procs, cases):
        assert harness.wait_exit(c, 60) == 1, harness.dump()
        lines = [ln for ln in c.stderr_tail if not ln.startswith('[INFO]')]
        assert len(lines) == 1 and lines[0].startswith('error: ') and text in lines[0], lines
        assert 'READY' not in c.stdout_lines
