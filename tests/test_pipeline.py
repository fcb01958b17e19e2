"""The deployment pipeline end to end, as separate processes over loopback DDS: `laser-rollout`
(recorder + policy node + bridge) produces a rosbag2/MCAP bag that rosbags reads back message for
message, whose observation/action pairs match in order and stamp, and whose episodes are
exactly those of an in-process evaluation of the same checkpoint and seeds; the recorder
survives SIGKILL (recover) and finalises on SIGTERM; the ROS 2 launch file is consistent."""

from __future__ import annotations

import os
import py_compile
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
import yaml
from support.nodes import ENV_NAME, REPO, time_msg

from laser_ros.comm import QoSProfile, msg_type
from sim_bridge.tools.rollout import RECORDER_MODULE, private_domain_id

from support.bags import read_bag

pytestmark = [pytest.mark.ros]

ROLLOUT = [sys.executable, '-m', 'sim_bridge.tools.rollout']


def stamp(m) -> int:
    return int(m.header.stamp.sec) * 10**9 + int(m.header.stamp.nanosec)


class Recording:
    """A policy stand-in for laser_train.evaluate: records what it is asked and answers."""

    def __init__(self, policy) -> None:
        self.policy = policy
        self.obs: list[np.ndarray] = []
        self.chunks: list[np.ndarray] = []

    @property
    def training(self) -> bool:
        return self.policy.training

    def eval(self):
        self.policy.eval()
        return self

    def train(self, mode: bool = True):
        self.policy.train(mode)
        return self

    def act(self, obs, deterministic=False, generator=None):
        a, info = self.policy.act(obs, deterministic, generator)
        self.obs.append(obs[0].double().numpy().copy())
        self.chunks.append(a[0].double().numpy().copy())
        return a, info


@pytest.fixture(scope='module')
def rollout(policy_dir, tmp_path_factory):
    """One `laser-rollout` of 3 episodes (seed 5), shared by the checks below."""
    bag = tmp_path_factory.mktemp('rollout') / 'bag'
    # the backend a user's laser-rollout gets (rclpy where it is installed; `make test-dds`: DDS)
    env = dict(os.environ, LASER_ROS_BACKEND=os.environ['LASER_ROS_BACKEND_UNDER_TEST'])
    t = time.monotonic()
    r = subprocess.run(
        ROLLOUT
        + [
            '--checkpoint',
            str(policy_dir),
            '--episodes',
            '3',
            '--seed',
            '5',
            '--out',
            str(bag),
            '--timeout',
            '150',
            '--domain-id',
            str(private_domain_id(os.getpid() + 5)),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=200,
    )
    wall = time.monotonic() - t
    return {'rc': r.returncode, 'stdout': r.stdout, 'stderr': r.stderr, 'bag': bag, 'wall': wall}


@pytest.fixture(scope='module')
def in_process(policy_dir):
    """laser_train.evaluate.evaluate of the same checkpoint, 3 episodes, seed 5 (eager policy)."""
    from laser_train.evaluate import evaluate
    from laser_train.policy import load_policy

    pol, _ = load_policy(policy_dir)
    rec = Recording(pol)
    res = evaluate(ENV_NAME, rec, 3, seed=5)
    return res, rec


# slow: laser-rollout end to end; the rollout over DDS against the in-process evaluation stays
@pytest.mark.slow
def test_rollout_command_runs_and_reports(rollout):
    out = rollout['stdout']
    assert rollout['rc'] == 0, out + rollout['stderr']
    lines = out.splitlines()
    assert all(
        ln.startswith(('[rollout]', '[recorder]', '[policy]', '[bridge]')) for ln in lines
    ), out
    assert f"[rollout] bag: {rollout['bag']}" in out
    assert sum(ln.startswith('[bridge] episode ') for ln in lines) == 3
    assert 'success rate 0.000 (0/3)' in out
    for who in ('policy', 'recorder'):
        assert f'stopped {who}: exit status 0' in out
    assert 'FAILED' not in out and 'Traceback' not in out + rollout['stderr']


def test_bag_is_rosbag2_mcap_and_rosbags_reads_every_message(rollout):
    from mcap.reader import make_reader

    bag = rollout['bag']
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['version'] == 9 and meta['storage_identifier'] == 'mcap'
    topics = {t['topic_metadata']['name']: t for t in meta['topics_with_message_count']}
    assert set(topics) == {
        '/laser/observation',
        '/laser/action_chunk',
        '/sim/step',
        '/sim/effector',
        '/sim/episode',
        '/clock',
        '/diagnostics',
    }
    for name, t in topics.items():
        md = t['topic_metadata']
        assert md['serialization_format'] == 'cdr' and md['offered_qos_profiles'], name
        assert md['type_description_hash'].startswith('RIHS01_')
    qos = {n: t['topic_metadata']['offered_qos_profiles'][0] for n, t in topics.items()}
    assert qos['/clock']['reliability'] == 'best_effort'
    assert qos['/sim/episode']['durability'] == 'transient_local'
    assert qos['/laser/observation']['reliability'] == 'reliable'
    if os.environ['LASER_ROS_BACKEND_UNDER_TEST'] == 'dds':
        assert qos['/sim/step']['depth'] == 100
    # (over rclpy the recorder learns offered QoS from DDS discovery, which carries no history
    # depth: rclpy reports a placeholder, as rosbag2 itself records it)

    with open(next(bag.glob('*.mcap')), 'rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        assert {c.message_encoding for c in summary.channels.values()} == {'cdr'}
        raw = [
            (ch.topic, m.log_time, m.publish_time, m.data)
            for _, ch, m in reader.iter_messages(log_time_order=False)
        ]
    msgs = read_bag(bag)
    assert len(msgs) == len(raw) == meta['message_count'] > 0
    counts: dict[str, int] = {}
    for t, *_ in msgs:
        counts[t] = counts.get(t, 0) + 1
    assert counts == {n: t['message_count'] for n, t in topics.items()}
    # publish_time is the header stamp (sim time), log_time the receive time
    for topic, log_t, pub_t, data in raw:
        if topic == '/laser/observation':
            from laser_ros.msgs import deserialize

            assert pub_t == stamp(deserialize(data, 'sensor_msgs/msg/JointState'))
            assert log_t > 1_600_000_000 * 10**9


def test_every_observation_is_answered_in_order_with_its_stamp(rollout):
    msgs = read_bag(rollout['bag'])
    obs = [m for t, _, m in msgs if t == '/laser/observation']
    chunks = [m for t, _, m in msgs if t == '/laser/action_chunk']
    steps = [
        {kv.key: kv.value for kv in m.status[0].values} for t, _, m in msgs if t == '/sim/step'
    ]
    assert len(obs) == len(chunks) > 0
    assert [stamp(o) for o in obs] == [stamp(c) for c in chunks]
    assert [o.header.frame_id for o in obs] == [c.header.frame_id for c in chunks]
    s = [stamp(o) for o in obs]
    assert s == sorted(set(s))
    for c in chunks:
        a = np.array([list(p.positions) for p in c.points])
        assert a.shape == (5, 5) and np.isfinite(a).all() and np.abs(a).max() <= 1.0
    # every step applied action j of the chunk answering its observation, in order
    expect = []
    for o in obs:
        expect += [(str(stamp(o)), str(j)) for j in range(5)]
    got = [(st['obs_stamp_ns'], st['chunk_index']) for st in steps]
    assert all(st['action_source'] == 'policy' for st in steps)
    # and the action each step records is that chunk's point, float32 bit for bit
    by_stamp = {str(stamp(c)): c for c in chunks}
    for st in steps:
        point = by_stamp[st['obs_stamp_ns']].points[int(st['chunk_index'])].positions
        assert [float(x) for x in st['action'].split(',')] == [
            float(np.float32(x)) for x in point
        ], st
    i = 0
    for g in got:  # an episode may end mid-chunk: skip the unused rest of that chunk
        while expect[i] != g:
            assert expect[i][1] != '0', (g, expect[i])
            i += 1
        i += 1
    eff = [m for t, _, m in msgs if t == '/sim/effector']
    assert [stamp(e) for e in eff] == [stamp(m) for t, _, m in msgs if t == '/sim/step']


def test_rollout_over_dds_equals_in_process_evaluation(rollout, in_process):
    """Same checkpoint, same seeds: the bag's observations and action chunks are bit for bit
    those of laser_train.evaluate.evaluate, and so are the episodes (success, return, length)."""
    res, rec = in_process
    msgs = read_bag(rollout['bag'])
    obs = [np.array(m.position) for t, _, m in msgs if t == '/laser/observation']
    chunks = [
        np.array([list(p.positions) for p in m.points])
        for t, _, m in msgs
        if t == '/laser/action_chunk'
    ]
    assert len(obs) == len(rec.obs) and len(chunks) == len(rec.chunks)
    assert all(
        np.array_equal(a.astype(np.float32), b.astype(np.float32)) for a, b in zip(obs, rec.obs)
    )
    assert all(np.array_equal(a, b) for a, b in zip(chunks, rec.chunks))
    bag_eps = [
        {kv.key: kv.value for kv in m.status[0].values} for t, _, m in msgs if t == '/sim/episode'
    ]
    per = res['per_episode']
    assert [int(e['seed']) for e in bag_eps] == [p['seed'] for p in per] == [5, 6, 7]
    assert [bool(int(e['success'])) for e in bag_eps] == [p['success'] for p in per]
    assert [float(e['return']) for e in bag_eps] == [p['episode_return'] for p in per]
    assert [int(e['length']) for e in bag_eps] == [p['length'] for p in per]


def test_success_rate_in_the_bag_equals_the_bridges(rollout, in_process):
    from sim_bridge.analysis.core import BagAnalyzer

    rep = BagAnalyzer(rollout['bag']).run()
    out = rollout['stdout']
    bridge_line = next(ln for ln in out.splitlines() if 'success rate' in ln)
    rate = float(bridge_line.split('success rate ')[1].split()[0])
    assert rep['success']['episodes'] == 3
    assert rep['success']['rate'] == rate == in_process[0]['success_rate']
    assert all(e['agrees_with_steps'] for e in rep['episodes'])
    assert rep['complete'] and not rep['truncated'] and rep['topics_missing'] == []
    lat = rep['latency']
    assert lat['matched'] == lat['observations'] == lat['action_chunks'] > 0
    assert lat['unanswered_observations'] == 0 and rep['actions']['non_finite'] == 0
    assert rep['actions']['out_of_range'] == 0
    ap = rep[
        'applied_actions'
    ]  # every step's recorded action is its chunk's point, in the analysis too
    assert ap['bad'] == 0 and ap['differs_from_chunk'] == 0 and ap['chunk_not_in_bag'] == 0
    assert ap['equal_to_chunk'] == ap['steps'] == rep['chunk_usage']['policy_steps'] > 0
    assert (
        rep['rejections']['episode_rejected_actions'] == 0
        and rep['rejections']['episode_timeouts'] == 0
    )
    assert 'laser_policy_node' in rep['diagnostics'] and 'sim_bridge_node' in rep['diagnostics']
    # lockstep: nothing dropped, and the sequence-number count (rclpy) does not invent a loss
    # ('n/a': the DDS backend, which has no sequence numbers to count with)
    dropped = rep['diagnostics']['laser_policy_node']['last_values']['dropped_observations']
    assert (
        dropped == 'n/a'
        if os.environ['LASER_ROS_BACKEND_UNDER_TEST'] == 'dds'
        else dropped in ('0', 'n/a')
    )


# ------------------------------------------------------------------------------ recorder


# slow: more multi-process rollouts with kills; the policy-node kill and restart stays
@pytest.mark.slow
def test_recorder_sigkill_loses_a_bounded_tail_and_recover_rewrites_it(harness, tmp_path):
    """Two recorders on one stream: A is SIGKILLed mid-run (then `laser-bag recover`), B is
    SIGTERMed at the end and finalises its bag with every message."""
    h = harness
    flush_s = 0.25
    rec_a = h.start(
        'rec_a', RECORDER_MODULE, {'bag': str(tmp_path / 'a'), 'flush_every_s': flush_s}
    )
    rec_b = h.start('rec_b', RECORDER_MODULE, {'bag': str(tmp_path / 'b')})
    node = h.node()
    JointState = msg_type('sensor_msgs/msg/JointState')
    pub = node.create_publisher(JointState, '/laser/observation', QoSProfile(depth=10))
    h.until(
        lambda: all('RECORDING' in ' '.join(r.stdout_lines) for r in (rec_a, rec_b)),
        60,
        'recorders',
    )
    h.until(lambda: pub.get_subscription_count() >= 2, 20, 'both recorders to subscribe')
    h.spin(0.3)
    sent: list[float] = []
    i, t_kill = 0, None
    t0 = time.monotonic()
    while time.monotonic() - t0 < 2.6:
        m = JointState(position=[float(i)] * 28)
        m.header.stamp = time_msg((i + 1) * 50_000_000)
        m.header.frame_id = f'0:{i}'
        pub.publish(m)
        sent.append(time.monotonic())
        i += 1
        if t_kill is None and time.monotonic() - t0 > 2.0:
            os.kill(rec_a.pid, signal.SIGKILL)
            t_kill = time.monotonic()
        time.sleep(0.002)
    pub.wait_for_acks(2.0)  # A's reader is a ghost until its lease expires: this times out
    h.spin(0.3)
    rec_b.signal(signal.SIGTERM)
    assert h.wait_exit(rec_b, 20) == 0, h.dump()
    assert h.wait_exit(rec_a, 5) == -signal.SIGKILL

    # B: complete, every message, in order
    got_b = [
        int(m.position[0]) for t, _, m in read_bag(tmp_path / 'b') if t == '/laser/observation'
    ]
    assert got_b == list(range(i))
    assert any(ln.startswith(f'BAG {tmp_path / "b"} ') for ln in rec_b.stdout_lines)

    # A: no footer, so seeking readers refuse it; recover keeps a prefix with a bounded loss
    with pytest.raises(Exception):
        read_bag(tmp_path / 'a')
    r = subprocess.run(
        [
            sys.executable,
            '-m',
            'sim_bridge.bag',
            'recover',
            str(tmp_path / 'a'),
            '--out',
            str(tmp_path / 'a_rec'),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    got_a = [
        int(m.position[0]) for t, _, m in read_bag(tmp_path / 'a_rec') if t == '/laser/observation'
    ]
    assert got_a == list(range(len(got_a))), 'a prefix, in order, nothing duplicated'
    # the documented bound: the open chunk, i.e. what arrived in the last 1.1 * flush_every_s
    # (plus delivery and scheduling slack on a loaded 2-core machine)
    before = sum(1 for s in sent if s < t_kill - (1.1 * flush_s + 1.0))
    assert before <= len(got_a) <= sum(1 for s in sent if s <= t_kill), (before, len(got_a))
    assert len(got_a) > 0
    meta = yaml.safe_load((tmp_path / 'a_rec' / 'metadata.yaml').read_text())
    assert meta['rosbag2_bagfile_information']['message_count'] == len(got_a)


# ------------------------------------------------------------------------------ CLI, launch


def test_rollout_without_a_policy_names_the_training_command(tmp_path, monkeypatch, capsys):
    import sim_bridge.tools.rollout as ro

    monkeypatch.setattr(ro, 'DEFAULT_CHECKPOINT', str(tmp_path / 'none'))
    assert ro.main(['--episodes', '1']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'no policy at' in err[0] and 'laser-train train' in err[0]
    assert ro.main(['--checkpoint', str(tmp_path / 'none'), '--episodes', '1']) == 2
    assert 'not a policy checkpoint' in capsys.readouterr().err


def _stub_launch_modules() -> dict[str, types.ModuleType]:
    """Just enough of ROS 2's `launch` API to evaluate the launch file here."""

    class Action:
        def __init__(self, *args, **kw):
            self.args, self.kw = args, kw

    class LaunchConfiguration(Action):
        def __repr__(self) -> str:
            return f'<{self.args[0]}>'

    mods = {
        n: types.ModuleType(n)
        for n in (
            'launch',
            'launch.actions',
            'launch.substitutions',
            'launch.event_handlers',
            'launch.events',
        )
    }
    mods['launch'].LaunchDescription = Action
    for name in (
        'DeclareLaunchArgument',
        'ExecuteProcess',
        'RegisterEventHandler',
        'EmitEvent',
        'LogInfo',
        'Shutdown',
    ):
        setattr(mods['launch.actions'], name, type(name, (Action,), {}))
    mods['launch.substitutions'].LaunchConfiguration = LaunchConfiguration
    mods['launch.substitutions'].PythonExpression = type('PythonExpression', (Action,), {})
    mods['launch.event_handlers'].OnProcessExit = type('OnProcessExit', (Action,), {})
    mods['launch.events'].Shutdown = type('Shutdown', (Action,), {})
    for n, m in mods.items():
        if '.' in n:
            setattr(mods['launch'], n.split('.')[1], m)
    return mods


def test_launch_file_compiles_and_starts_the_three_nodes_with_declared_parameters(monkeypatch):
    from laser_ros.policy_node import PARAMETERS as POLICY
    from sim_bridge.bridge.bridge_node import PARAMETERS as BRIDGE
    from sim_bridge.bag.recorder_node import PARAMETERS as RECORDER

    path = REPO / 'laser_ros' / 'launch' / 'laser_rollout.launch.py'
    py_compile.compile(str(path), doraise=True)
    for n, m in _stub_launch_modules().items():
        monkeypatch.setitem(sys.modules, n, m)
    # loaded as `ros2 launch` loads it (launch.launch_description_sources: SourceFileLoader)
    import importlib.machinery

    mod = types.ModuleType('laser_rollout_launch')
    mod.__file__ = str(path)
    importlib.machinery.SourceFileLoader(mod.__name__, str(path)).exec_module(mod)
    ld = mod.generate_launch_description()
    actions = ld.args[0]
    procs = [a for a in actions if type(a).__name__ == 'ExecuteProcess']
    by_exe = {p.kw['cmd'][0]: p.kw['cmd'] for p in procs}
    assert set(by_exe) == {'laser_policy_node', 'sim_bridge_node', 'mcap_recorder'}
    scripts = __import__('tomllib').loads((REPO / 'pyproject.toml').read_text())['project'][
        'scripts'
    ]
    assert set(by_exe) <= set(scripts)
    declared = {'laser_policy_node': POLICY, 'sim_bridge_node': BRIDGE, 'mcap_recorder': RECORDER}
    for exe, cmd in by_exe.items():
        assert cmd[1] == '--ros-args'
        names = [cmd[k + 1][0][:-2] for k in range(len(cmd) - 1) if cmd[k] == '-p']
        assert names and set(names) <= set(declared[exe]), (exe, names)
    # the bridge's exit ends the launch (like laser-rollout)
    handlers = [a for a in actions if type(a).__name__ == 'RegisterEventHandler']
    assert handlers
    args = {a.args[0] for a in actions if type(a).__name__ == 'DeclareLaunchArgument'}
    assert {'checkpoint', 'env', 'episodes', 'seed', 'bag'} <= args


@pytest.mark.slow
def test_shipped_policy_success_over_dds_equals_in_process(tmp_path):
    """The shipped (trained) policy, 10 episodes: success and return per episode as evaluate()."""
    from laser_ros.policy_node import DEFAULT_CHECKPOINT
    from laser_train.evaluate import evaluate
    from laser_train.policy import load_policy

    if not (Path(DEFAULT_CHECKPOINT) / 'policy.json').exists():
        pytest.skip(f'no shipped policy at {DEFAULT_CHECKPOINT}')
    bag = tmp_path / 'bag'
    env = dict(os.environ, LASER_ROS_BACKEND=os.environ['LASER_ROS_BACKEND_UNDER_TEST'])
    r = subprocess.run(
        ROLLOUT + ['--episodes', '10', '--seed', '0', '--out', str(bag), '--timeout', '600'],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=700,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    pol, _ = load_policy(DEFAULT_CHECKPOINT)
    res = evaluate(pol.spec.env, pol, 10, seed=0)
    eps = [
        {kv.key: kv.value for kv in m.status[0].values}
        for t, _, m in read_bag(bag)
        if t == '/sim/episode'
    ]
    assert [bool(int(e['success'])) for e in eps] == [p['success'] for p in res['per_episode']]
    assert [float(e['return']) for e in eps] == [p['episode_return'] for p in res['per_episode']]
