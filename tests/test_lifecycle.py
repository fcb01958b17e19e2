"""``laser_policy_node -p managed:=true`` as a ROS 2 lifecycle node, for one robot and for a
fleet, driven by the standard lifecycle_msgs ChangeState/GetState services from a plain rclpy
client in another process: configure loads (a bad folder fails the transition and the node stays
unconfigured), activate answers, deactivate stops answering (/diagnostics says inactive),
cleanup frees the model, shutdown ends the process with status 0."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from support.rclpy_client import Client, observation, run_scenario

pytestmark = [pytest.mark.ros, pytest.mark.rclpy]


def lifecycle_calls(c: Client) -> tuple[Any, Any]:
    """``state()`` (GetState's label) and ``change(transition id)`` (ChangeState's success)."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState, GetState

    def state() -> str:
        return c.call(GetState, f'{c.NODE}/get_state', GetState.Request()).current_state.label

    def change(transition: int) -> bool:
        req = ChangeState.Request(transition=Transition(id=transition))
        return bool(c.call(ChangeState, f'{c.NODE}/change_state', req).success)

    return state, change


def scenario_lifecycle(policy: str, missing: str) -> dict[str, Any]:
    from lifecycle_msgs.msg import Transition

    c = Client({'checkpoint': missing, 'managed': True})
    out: dict[str, Any] = {}
    state, change = lifecycle_calls(c)

    def answered(stamp: int) -> bool:
        c.observe(stamp, observation(stamp))
        c.spin(1.0)  # a chunk would be back in milliseconds
        return stamp in c.chunks

    try:
        c.ready()
        out['start'] = state()
        out['unconfigured_answers'] = answered(1)
        out['configure_missing'] = change(Transition.TRANSITION_CONFIGURE)
        out['after_failed_configure'] = state()
        out['set_checkpoint'] = c.set(checkpoint=policy)
        out['configure'] = change(Transition.TRANSITION_CONFIGURE)
        out['configured'] = state()
        out['inactive_answers'] = answered(2)
        out['diag_inactive'] = c.fresh_diag(lambda v: 'obs_dim' in v, 'diagnostics')
        out['activate'] = change(Transition.TRANSITION_ACTIVATE)
        out['active'] = state()
        x = observation(3)
        out['active_chunk_shape'] = list(c.ask(3, x).shape)
        out['diag_active'] = c.fresh_diag(lambda v: v.get('lifecycle_state') == 'active', 'active')
        out['deactivate'] = change(Transition.TRANSITION_DEACTIVATE)
        out['deactivated_answers'] = answered(4)
        out['diag_deactivated'] = c.fresh_diag(lambda v: 'unanswered_inactive' in v, 'inactive')
        out['cleanup'] = change(Transition.TRANSITION_CLEANUP)
        out['cleaned'] = state()
        out['diag_cleaned'] = c.fresh_diag(
            lambda v: v.get('lifecycle_state') == 'unconfigured', 'unconfigured'
        )
        out['shutdown'] = change(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
        out['exit'] = c.until(lambda: c.child.poll() is not None, 60, 'exit') and c.child.poll()
        out['stderr'] = [ln for ln in c.child.stderr_tail if not ln.startswith('[INFO]')]
        return out
    finally:
        c.close()


class FleetClient(Client):
    """The client of a fleet node: per robot ``/robot_<i>`` an observation publisher and a chunk
    subscriber (chunks kept per robot by stamp), and every /diagnostics status by name."""

    ROBOTS = 2

    def __init__(self, policy_params: dict[str, Any]) -> None:
        from trajectory_msgs.msg import JointTrajectory

        self.statuses: dict[str, dict[str, str]] = {}
        super().__init__({**policy_params, 'robots': self.ROBOTS})
        self.robot_pubs = [
            self.node.create_publisher(self.JointState, f'/robot_{i}/laser/observation', 10)
            for i in range(self.ROBOTS)
        ]
        self.robot_chunks: list[dict[int, Any]] = [{} for _ in range(self.ROBOTS)]
        for i in range(self.ROBOTS):
            self.node.create_subscription(
                JointTrajectory,
                f'/robot_{i}/laser/action_chunk',
                lambda msg, i=i: self.robot_chunks[i].setdefault(
                    int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec),
                    [list(p.positions) for p in msg.points],
                ),
                10,
            )

    def _on_diag(self, msg: Any) -> None:
        super()._on_diag(msg)
        for st in msg.status:
            self.statuses[st.name] = {kv.key: kv.value for kv in st.values} | {
                '_message': st.message
            }

    def ready(self) -> None:
        self.until(lambda: 'READY' in self.child.stdout_lines, 120, 'READY')
        self.until(
            lambda: all(p.get_subscription_count() > 0 for p in self.robot_pubs),
            60,
            'the robots\' observation readers',
        )

    def observe_robot(self, i: int, stamp_ns: int) -> None:
        msg = self.JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 10**9)
        msg.header.frame_id = f'{i}:{stamp_ns}'
        msg.position = [float(v) for v in observation(stamp_ns)]
        self.robot_pubs[i].publish(msg)

    def answers(self, stamps: list[int], wait: float) -> list[list[int]]:
        """Robot i sends ``stamps[i]``; per robot the stamps it got chunks for after ``wait``
        seconds (or as soon as every robot has its answer)."""
        for i, stamp in enumerate(stamps):
            self.observe_robot(i, stamp)
        end = time.monotonic() + wait
        while time.monotonic() < end and not all(
            s in got for s, got in zip(stamps, self.robot_chunks)
        ):
            self.spin(0.02)
        return [sorted(got) for got in self.robot_chunks]

    def fresh_statuses(self, cond: Any, what: str) -> dict[str, dict[str, str]]:
        """The next /diagnostics array (aggregate and every robot's) for which ``cond`` holds."""
        names = ['laser_policy_node'] + [f'laser_policy_node/robot_{i}' for i in range(self.ROBOTS)]
        self.statuses = {}
        return self.until(
            lambda: (
                dict(self.statuses)
                if all(n in self.statuses for n in names) and cond(self.statuses)
                else None
            ),
            30,
            what,
        )


def lifecycle_states(statuses: dict[str, dict[str, str]]) -> list[str]:
    """The aggregate's lifecycle_state, then each robot's."""
    return [statuses[n]['lifecycle_state'] for n in sorted(statuses)]


def scenario_fleet_lifecycle(policy: str, missing: str) -> dict[str, Any]:
    from lifecycle_msgs.msg import Transition as T

    c = FleetClient({'checkpoint': missing, 'managed': True, 'diagnostics_period_s': 0.2})
    out: dict[str, Any] = {}
    state, change = lifecycle_calls(c)
    try:
        c.ready()
        out['start'] = state()
        out['unconfigured_answers'] = c.answers([1, 2], 1.0)
        out['configure_missing'] = change(T.TRANSITION_CONFIGURE)
        out['after_failed_configure'] = state()
        out['diag_unconfigured'] = c.fresh_statuses(
            lambda s: 'unanswered_inactive' in s['laser_policy_node'], 'unconfigured status'
        )
        out['set_checkpoint'] = c.set(checkpoint=policy)
        out['configure'] = change(T.TRANSITION_CONFIGURE)
        out['configured'] = state()
        out['inactive_answers'] = c.answers([3, 4], 1.0)
        out['activate'] = change(T.TRANSITION_ACTIVATE)
        out['active'] = state()
        out['active_answers'] = c.answers([5, 6], 30.0)
        out['chunk_shapes'] = [list(np.shape(c.robot_chunks[i][5 + i])) for i in range(2)]
        out['diag_active'] = c.fresh_statuses(
            lambda s: s['laser_policy_node'].get('chunks_published') == '2', 'active status'
        )
        out['set_checkpoint_active'] = c.set(checkpoint=missing)
        out['deactivate'] = change(T.TRANSITION_DEACTIVATE)
        out['deactivated_answers'] = c.answers([7, 8], 1.0)
        out['diag_deactivated'] = c.fresh_statuses(
            lambda s: s['laser_policy_node'].get('lifecycle_state') == 'inactive',
            'inactive status',
        )
        out['cleanup'] = change(T.TRANSITION_CLEANUP)
        out['cleaned'] = state()
        out['diag_cleaned'] = c.fresh_statuses(
            lambda s: s['laser_policy_node'].get('lifecycle_state') == 'unconfigured',
            'unconfigured status after cleanup',
        )
        out['shutdown'] = change(T.TRANSITION_UNCONFIGURED_SHUTDOWN)
        out['exit'] = c.until(lambda: c.child.poll() is not None, 60, 'exit') and c.child.poll()
        out['stderr'] = [ln for ln in c.child.stderr_tail if not ln.startswith('[INFO]')]
        out['stderr_all'] = list(c.child.stderr_tail)
        return out
    finally:
        c.close()


def test_managed_node_follows_the_lifecycle_transitions(small_policy, tmp_path):
    r = run_scenario(
        'test_lifecycle',
        'scenario_lifecycle',
        policy=str(small_policy),
        missing=str(tmp_path / 'nope'),
    )
    assert r['start'] == 'unconfigured' and not r['unconfigured_answers']
    assert r['configure_missing'] is False and r['after_failed_configure'] == 'unconfigured'
    assert r['set_checkpoint'] == [[True, '']]  # changeable while unconfigured
    assert r['configure'] and r['configured'] == 'inactive'
    assert not r['inactive_answers']
    d = r['diag_inactive']
    assert d['lifecycle_state'] == 'inactive' and d['_message'].startswith('inactive')
    assert d['obs_dim'] == '28'  # configured: the identity is known before activation
    assert r['activate'] and r['active'] == 'active'
    assert r['active_chunk_shape'] == [5, 5]
    assert r['diag_active']['_message'].startswith('ok')
    assert r['deactivate'] and not r['deactivated_answers']
    dd = r['diag_deactivated']
    assert dd['lifecycle_state'] == 'inactive' and int(dd['unanswered_inactive']) >= 3
    assert r['cleanup'] and r['cleaned'] == 'unconfigured'
    assert 'obs_dim' not in r['diag_cleaned']  # the model is gone
    assert r['shutdown'] and r['exit'] == 0
    # the failed configure is one line naming the cause; nothing else went wrong
    errors = [ln for ln in r['stderr'] if 'configure failed' in ln]
    assert len(errors) == 1 and 'not found' in errors[0], r['stderr']
    assert not [ln for ln in r['stderr'] if 'Traceback' in ln], r['stderr']


# slow: the fleet's lifecycle; the single-robot node's, on the same shared lifecycle code, stays
@pytest.mark.slow
def test_managed_fleet_follows_the_lifecycle_transitions(small_policy, tmp_path):
    r = run_scenario(
        'test_lifecycle',
        'scenario_fleet_lifecycle',
        policy=str(small_policy),
        missing=str(tmp_path / 'nope'),
    )
    assert r['start'] == 'unconfigured' and r['unconfigured_answers'] == [[], []]
    assert r['configure_missing'] is False and r['after_failed_configure'] == 'unconfigured'
    d = r['diag_unconfigured']
    assert lifecycle_states(d) == ['unconfigured'] * 3
    assert 'obs_dim' not in d['laser_policy_node'] and d['laser_policy_node']['robots'] == '2'
    assert [d[f'laser_policy_node/robot_{i}']['unanswered_inactive'] for i in range(2)] == [
        '1',
        '1',
    ]
    assert r['set_checkpoint'] == [[True, '']]  # changeable while unconfigured
    assert r['configure'] and r['configured'] == 'inactive'
    assert r['inactive_answers'] == [[], []]
    assert r['activate'] and r['active'] == 'active'
    # each robot gets its own answer, on its own topic, and only its own
    assert r['active_answers'] == [[5], [6]] and r['chunk_shapes'] == [[5, 5], [5, 5]]
    a = r['diag_active']
    assert lifecycle_states(a) == ['active'] * 3
    assert (
        a['laser_policy_node']['_message'].startswith('ok')
        and a['laser_policy_node']['obs_dim'] == '28'
    )
    assert [a[f'laser_policy_node/robot_{i}']['chunks_published'] for i in range(2)] == ['1', '1']
    [[ok, why]] = r['set_checkpoint_active']  # a loaded fleet has no hot swap
    assert not ok and 'no hot swap' in why and 'cleanup' in why
    assert r['deactivate'] and r['deactivated_answers'] == [[5], [6]]
    dd = r['diag_deactivated']
    assert lifecycle_states(dd) == ['inactive'] * 3
    assert all(v['_message'].startswith('inactive') for v in dd.values())
    assert dd['laser_policy_node']['obs_dim'] == '28'  # still configured: the identity stays
    assert [dd[f'laser_policy_node/robot_{i}']['unanswered_inactive'] for i in range(2)] == [
        '3',
        '3',
    ]  # one unconfigured, one inactive before activation, one after deactivation
    assert r['cleanup'] and r['cleaned'] == 'unconfigured'
    assert lifecycle_states(r['diag_cleaned']) == ['unconfigured'] * 3
    assert 'obs_dim' not in r['diag_cleaned']['laser_policy_node']  # the model is gone
    assert r['shutdown'] and r['exit'] == 0
    errors = [ln for ln in r['stderr'] if 'configure failed' in ln]
    assert len(errors) == 1 and 'not found' in errors[0], r['stderr']
    assert not [ln for ln in r['stderr'] if 'Traceback' in ln], r['stderr']
    assert any('active: a fleet of 2 robots' in ln for ln in r['stderr_all']), r['stderr_all']


def test_managed_fleet_on_the_dds_backend_is_refused_with_one_line():
    import os
    import subprocess
    import sys

    env = {**os.environ, 'LASER_ROS_BACKEND': 'dds'}
    r = subprocess.run(
        [
            sys.executable,
            '-m',
            'laser_ros.policy_node',
            '--ros-args',
            '-p',
            'robots:=2',
            '-p',
            'managed:=true',
        ],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith('[INFO]')]
    assert r.returncode == 1 and 'READY' not in r.stdout, r.stderr
    assert len(lines) == 1 and lines[0].startswith('error: '), lines
    assert 'managed:=true needs the rclpy backend' in lines[0], lines


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_stray_ros_arguments_warn_and_help_exits_0():
    import subprocess
    import sys

    from laser_ros.policy_node import PARAMETERS

    r = subprocess.run(
        [sys.executable, '-m', 'laser_ros.policy_node', '--help'],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0 and 'READY' not in r.stdout
    for name in PARAMETERS:
        assert f'  {name} (' in r.stdout
    assert 'seed (int, default 0, [0, inf], live)' in r.stdout
    assert "runtime (string, default 'torch', torch | onnx, read-only)" in r.stdout
    r = subprocess.run(
        [
            sys.executable,
            '-m',
            'laser_ros.policy_node',
            '-p',
            'seed:=3',
            '--ros-args',
            '-p',
            'checkpoint:=/nonexistent/x',
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith('[INFO]')]
    assert r.returncode == 1, r.stderr
    assert lines[0].startswith("warning: '-p seed:=3' is outside --ros-args"), lines
    assert len(lines) == 2 and lines[1].startswith('error: '), lines


def test_docs_parameter_table_is_the_generated_one():
    from laser_ros.parameters import parameter_table_markdown
    from laser_ros.policy_node import PARAMETERS

    text = (Path(__file__).resolve().parents[1] / 'docs' / 'ros.md').read_text()
    begin, end = '<!-- policy-node-parameters:begin -->\n', '\n<!-- policy-node-parameters:end -->'
    assert begin in text and end in text
    table = text.split(begin, 1)[1].split(end, 1)[0]
    assert table == parameter_table_markdown(PARAMETERS)
