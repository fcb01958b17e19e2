"""The bridge node and ``laser-rollout`` fed bad parameters and bad command lines.

Found by probing: ``seed:=-1`` logged one ERROR "... continuing" and ran 0 episodes forever;
``action_timeout_s:=.nan`` disabled the hold and ``max_consecutive_timeouts`` (a hang);
``episodes:=-1`` ran forever; ``max_chunk_points:=0`` rejected every chunk and blamed the policy
node; ``control_period_s:=.nan`` was reported as "cannot make env"; ``--help`` started the
bridge; ``-p x:=y`` without ``--ros-args`` was silently ignored; ``laser-rollout --seed -1``
never ended. Now every value is checked at start-up: one ``error:`` line naming the parameter,
its value and the accepted range, a non-zero exit, before any topic is created.

The live-parameter scenario runs in a child on real rclpy (tests/faults/backend_child.py): a plain
rclpy client changes ``action_timeout_s`` (takes effect: a hold follows), is refused a read-only
``seed`` and a NaN timeout, and reads the descriptors.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from typing import Any

import pytest

from support.nodes import ENV_NAME, REPO, Harness, not_info

from faults.backend_child import rclpy_usable, run_on_backend
from sim_bridge.tools import rollout
from sim_bridge.tools.rollout import BRIDGE_MODULE, Child, loopback_env, node_command

from support.ros_parameters import describe_parameters, rclpy_call, set_parameter

pytestmark = [pytest.mark.ros]

_DOMAIN = iter(range(1, 1000))

BAD_BRIDGE_PARAMETERS = {
    'seed': -1,
    'action_timeout_s': float('nan'),
    'episodes': -1,
    'max_chunk_points': 0,
    'control_period_s': float('nan'),
    'diagnostics_period_s': float('inf'),
    'wait_timeout_s': -1.0,
    'camera_fps': float('nan'),
    'max_consecutive_timeouts': -2,
    'observation_topic': '',
}


def _ros_text(v: Any) -> str:
    if isinstance(v, float) and v != v:
        return '.nan'
    if v == float('inf'):
        return '.inf'
    return rollout.ros_value(v)


def _bridge_cmd(*args: str) -> list[str]:
    return [sys.executable, '-m', BRIDGE_MODULE, *args]


def test_bad_bridge_parameters_stop_startup_with_one_line(tmp_path):
    """Each bad value: exit non-zero, one ``error:`` line naming the parameter, no READY, no
    traceback. Before: seed -1, NaN timeout, episodes -1 hung (or served a run that could not
    end); max_chunk_points 0 served and blamed the policy; NaN control period blamed the env."""
    h = Harness()
    try:
        procs = {}
        for name, value in BAD_BRIDGE_PARAMETERS.items():
            cmd = _bridge_cmd(
                '--ros-args',
                '-p',
                f'env:={ENV_NAME}',
                '-p',
                'policy_check:=false',
                '-p',
                f'{name}:={_ros_text(value)}',
            )
            procs[name] = Child(name, cmd, h.env, h.events, cwd=str(REPO))
        h.children.extend(procs.values())
        for name, c in procs.items():
            rc = h.wait_exit(c, 90)
            lines = not_info(c.stderr_tail)
            assert rc != 0, (name, c.stdout_lines, lines)
            assert 'READY' not in c.stdout_lines, name
            assert len(lines) == 1 and lines[0].startswith('error: '), (name, lines)
            assert f"'{name}'" in lines[0], (name, lines)
            assert 'cannot make env' not in lines[0], (name, lines)  # not the env's fault
            if name == 'max_chunk_points':
                assert 'policy' not in lines[0]
    finally:
        h.close()


def test_help_prints_every_parameter_with_type_default_and_range():
    r = subprocess.run(
        _bridge_cmd('--help'),
        capture_output=True,
        text=True,
        cwd=REPO,
        env=loopback_env(next(_DOMAIN)),
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert 'READY' not in out
    from sim_bridge.bridge.bridge_node import PARAMETERS

    for name in PARAMETERS:
        assert name in out, name
    line = next(ln for ln in out.splitlines() if ln.strip().startswith('action_timeout_s'))
    assert 'double' in line and '10.0' in line and 'live' in line, line
    line = next(ln for ln in out.splitlines() if ln.strip().startswith('seed'))
    assert 'int' in line and '[0, inf]' in line and 'read-only' in line, line


def test_p_without_ros_args_warns():
    """``sim_bridge_node -p seed:=3`` would run with seed 0: say so. (Here with a bad seed inside
    --ros-args, so the bridge stops at once after the warning.)"""
    r = subprocess.run(
        _bridge_cmd('-p', 'episodes:=3', '--ros-args', '-p', 'seed:=-1'),
        capture_output=True,
        text=True,
        cwd=REPO,
        env=loopback_env(next(_DOMAIN)),
        timeout=60,
    )
    assert r.returncode != 0
    lines = not_info(r.stderr.splitlines())
    warn = [ln for ln in lines if 'episodes:=3' in ln]
    assert len(warn) == 1 and '--ros-args' in warn[0] and 'ignored' in warn[0], lines
    assert any(ln.startswith('error: ') and "'seed'" in ln for ln in lines), lines


@pytest.mark.parametrize(
    'argv',
    [
        ['--seed', '-1'],
        ['--timeout', 'nan'],
        ['--timeout', '-3'],
        ['--action-timeout', 'nan'],
        ['--action-timeout', '0'],
        ['--control-period', 'nan'],
        ['--max-timeouts', '-1'],
        ['--camera-fps', 'inf'],
    ],
)
def test_rollout_refuses_bad_arguments_before_starting_anything(argv, capsys):
    """Before: ``--seed -1`` started three nodes and never ended (the bridge hung)."""
    with pytest.raises(SystemExit) as e:
        rollout.main(
            argv + ['--checkpoint', '/nonexistent/policy', '--out', '/nonexistent/never-created']
        )
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert argv[0] in err and 'error' in err


def test_rollout_of_a_policy_on_another_task_of_the_same_sizes_warns(tmp_path, capsys):
    """A task2 policy rolled out on task1 runs (same sizes) but says its numbers are not task2's.
    Before: no word. (An existing bag in --out stops the command right after the warning.)"""
    (tmp_path / 'held.mcap').write_bytes(b'')
    code = rollout.main(['--env', 'cube-single-play-singletask-task1-v0', '--out', str(tmp_path)])
    err = capsys.readouterr().err
    assert code == 2
    warning = [ln for ln in err.splitlines() if 'warning' in ln]
    assert len(warning) == 1, err
    assert 'task2' in warning[0] and 'task1' in warning[0]


# ------------------------------------------------------------------ live parameters (rclpy)


def live_timeout_scenario() -> dict[str, Any]:
    """A bridge (rclpy) with a 1000 s action timeout and a plain rclpy node that reads its
    observations and never answers: a SetParameters of ``action_timeout_s`` to 0.3 makes the
    hold happen; NaN and a read-only ``seed`` are refused. Runs in a child on rclpy."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    env = loopback_env(int(os.environ['ROS_DOMAIN_ID']))
    env['LASER_ROS_BACKEND'] = 'rclpy'
    bridge = Child(
        'bridge',
        node_command(
            BRIDGE_MODULE,
            {
                'env': ENV_NAME,
                'episodes': 1,
                'policy_check': False,
                'action_timeout_s': 1000.0,
                'diagnostics_period_s': 0.2,
                'wait_timeout_s': 120.0,
            },
        ),
        env,
        __import__('queue').Queue(),
        cwd=str(REPO),
    )
    rclpy.init()
    node = rclpy.create_node('plain_client')
    obs, steps, diags = [], [], []
    node.create_subscription(JointState, '/laser/observation', obs.append, 10)
    node.create_publisher(JointTrajectory, '/laser/action_chunk', 10)
    node.create_subscription(
        DiagnosticArray,
        '/sim/step',
        lambda m: steps.append({kv.key: kv.value for kv in m.status[0].values}),
        100,
    )
    node.create_subscription(
        DiagnosticArray,
        '/diagnostics',
        lambda m: diags.extend(
            {kv.key: kv.value for kv in s.values} for s in m.status if s.name == 'sim_bridge_node'
        ),
        100,
    )

    def spin_until(cond, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not cond():
            rclpy.spin_once(node, timeout_sec=0.05)
        return bool(cond())

    try:
        assert spin_until(lambda: obs, 120), bridge.stderr_tail
        out: dict[str, Any] = {'steps_before': len(steps)}
        out['describe'] = describe_parameters(
            node, '/sim_bridge_node', ['seed', 'action_timeout_s', 'env']
        )
        out['set_nan'] = set_parameter(node, '/sim_bridge_node', 'action_timeout_s', float('nan'))
        out['set_seed'] = set_parameter(node, '/sim_bridge_node', 'seed', 7)
        out['set_timeout'] = set_parameter(node, '/sim_bridge_node', 'action_timeout_s', 0.3)
        out['hold'] = spin_until(
            lambda: any(s['action_source'] == 'timeout_hold' for s in steps), 60
        )
        spin_until(lambda: diags and diags[-1]['action_timeout_s'] == '0.3', 10)
        out['diag_timeout'] = diags[-1]['action_timeout_s'] if diags else None
        out['diag_seed'] = diags[-1]['seed'] if diags else None
        return out
    finally:
        bridge.kill()
        out_err = list(bridge.stderr_tail)
        print('BRIDGE_STDERR ' + json.dumps(out_err[-20:]))
        node.destroy_node()
        rclpy.shutdown()


# slow: the bridge's live parameter and reset service over rclpy; the bridge's start-up checks and
# the policy node's live parameters stay
@pytest.mark.slow
def test_action_timeout_is_live_and_read_only_parameters_are_refused():
    ok, why = rclpy_usable()
    if not ok:
        pytest.skip(f'needs a ROS 2 Jazzy rclpy that initialises; here: {why}')
    r = run_on_backend(
        'rclpy',
        'faults.test_bridge_inputs',
        'live_timeout_scenario',
        {},
        domain=1 + (os.getpid() + 7 * next(_DOMAIN)) % 99,
        timeout=300,
    )
    assert r['steps_before'] == 0
    ok_nan, why_nan = r['set_nan']
    assert not ok_nan and ('finite' in why_nan or 'action_timeout_s' in why_nan), r['set_nan']
    assert r['set_seed'][0] is False, r['set_seed']  # read-only: rclpy refuses it
    assert r['set_timeout'][0] is True, r['set_timeout']
    assert r['hold'], 'the new 0.3 s timeout took effect: one hold action'
    assert r['diag_timeout'] == '0.3' and r['diag_seed'] == '0'
    d = r['describe']
    assert d['seed']['read_only'] and d['env']['read_only']
    assert not d['action_timeout_s']['read_only']
    assert d['action_timeout_s']['range'] is not None and d['action_timeout_s']['description']


def test_simulation_refuses_a_negative_seed_or_episode_count():
    from sim_bridge.bridge.simulation import Simulation

    for kw in ({'seed': -1}, {'episodes': -1}):
        with pytest.raises(ValueError, match=next(iter(kw))):
            Simulation(ENV_NAME, **kw)


def reset_episode_scenario() -> dict[str, Any]:
    """A bridge (rclpy, 2 episodes) and a plain rclpy client that never answers: two Trigger
    calls of ``~/reset_episode`` end both episodes; the bridge then finishes. Runs on rclpy."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory

    env = loopback_env(int(os.environ['ROS_DOMAIN_ID']))
    env['LASER_ROS_BACKEND'] = 'rclpy'
    bridge = Child(
        'bridge',
        node_command(
            BRIDGE_MODULE,
            {
                'env': ENV_NAME,
                'episodes': 2,
                'seed': 5,
                'policy_check': False,
                'action_timeout_s': 1000.0,
                'wait_timeout_s': 120.0,
            },
        ),
        env,
        __import__('queue').Queue(),
        cwd=str(REPO),
    )
    rclpy.init()
    node = rclpy.create_node('plain_client')
    obs, episodes = [], []
    node.create_subscription(JointState, '/laser/observation', obs.append, 10)
    node.create_publisher(JointTrajectory, '/laser/action_chunk', 10)
    node.create_subscription(
        DiagnosticArray,
        '/sim/episode',
        lambda m: episodes.append({kv.key: kv.value for kv in m.status[0].values}),
        QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL),
    )
    cli = node.create_client(Trigger, '/sim_bridge_node/reset_episode')

    def spin_until(cond, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end and not cond():
            rclpy.spin_once(node, timeout_sec=0.05)
        return bool(cond())

    try:
        assert spin_until(lambda: obs, 120), list(bridge.stderr_tail)
        first = rclpy_call(node, cli, Trigger.Request())
        assert spin_until(lambda: len(obs) >= 2, 30)
        second = rclpy_call(node, cli, Trigger.Request())
        rc = bridge.p.wait(60)
        spin_until(lambda: len(episodes) >= 2, 10)
        return {
            'first': [first.success, first.message],
            'second': [second.success, second.message],
            'frames': [o.header.frame_id for o in obs],
            'episodes': episodes,
            'rc': rc,
            'summary': [ln for ln in bridge.stdout_lines if ln.startswith('SUMMARY')],
        }
    finally:
        bridge.kill()
        print('BRIDGE_STDERR ' + json.dumps(list(bridge.stderr_tail)[-20:]))
        node.destroy_node()
        rclpy.shutdown()


# slow: the bridge's live parameter and reset service over rclpy; the bridge's start-up checks and
# the policy node's live parameters stay
@pytest.mark.slow
def test_reset_episode_service_ends_the_episode_and_starts_the_next():
    ok, why = rclpy_usable()
    if not ok:
        pytest.skip(f'needs a ROS 2 Jazzy rclpy that initialises; here: {why}')
    pytest.importorskip('std_srvs.srv', reason='std_srvs (ros-jazzy-std-srvs) is not installed')
    r = run_on_backend(
        'rclpy',
        'faults.test_bridge_inputs',
        'reset_episode_scenario',
        {},
        domain=1 + (os.getpid() + 13 * next(_DOMAIN)) % 99,
        timeout=300,
    )
    assert r['first'] == [True, 'episode 0 ended at step 0 (reset)'], r
    assert r['second'] == [True, 'episode 1 ended at step 0 (reset)'], r
    assert r['frames'][:2] == ['0:0', '1:0'], 'the next episode starts at once'
    assert [(e['episode'], e['seed'], e['reset'], e['success']) for e in r['episodes']] == [
        ('0', '5', '1', '0'),
        ('1', '6', '1', '0'),
    ]
    assert r['rc'] == 0
    summary = json.loads(r['summary'][-1].split(' ', 1)[1])
    assert summary['episodes'] == 2 and summary['successes'] == 0
