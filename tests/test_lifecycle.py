"""``laser_policy_node -p managed:=true`` as a ROS 2 lifecycle node, driven by the standard
lifecycle_msgs ChangeState/GetState services from a plain rclpy client in another process:
configure loads (a bad folder fails the transition and the node stays unconfigured), activate
answers, deactivate stops answering (/diagnostics says inactive), cleanup frees the model,
shutdown ends the process with status 0."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from test_live_parameters import Client, observation, run_scenario

pytestmark = [pytest.mark.ros, pytest.mark.rclpy]


def scenario_lifecycle(policy: str, missing: str) -> dict[str, Any]:
    from lifecycle_msgs.msg import Transition  # noqa: PLC0415
    from lifecycle_msgs.srv import ChangeState, GetState  # noqa: PLC0415

    c = Client({'checkpoint': missing, 'managed': True})
    out: dict[str, Any] = {}

    def state() -> str:
        return c.call(GetState, f'{c.NODE}/get_state', GetState.Request()).current_state.label

    def change(transition: int) -> bool:
        req = ChangeState.Request(transition=Transition(id=transition))
        return bool(c.call(ChangeState, f'{c.NODE}/change_state', req).success)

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


@pytest.fixture(scope='module')
def small_policy(tmp_path_factory) -> Path:
    from test_nodes import write_policy

    return write_policy(tmp_path_factory.mktemp('lifecycle') / 'a')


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
    from laser_ros.policy_node import PARAMETERS, parameter_table_markdown

    text = (Path(__file__).resolve().parents[1] / 'docs' / 'ros.md').read_text()
    begin, end = '<!-- policy-node-parameters:begin -->\n', '\n<!-- policy-node-parameters:end -->'
    assert begin in text and end in text
    table = text.split(begin, 1)[1].split(end, 1)[0]
    assert table == parameter_table_markdown(PARAMETERS)
