"""Every lifecycle request gets an answer: a ChangeState that names its transition by id alone
(label empty), for a transition that is not valid from the node's state, is answered
``success: false`` within a second (rclpy's own handler raises on it and never responds), with
one warning line, and the node goes on serving valid transitions."""

from __future__ import annotations

import time
from typing import Any

import pytest

from support.rclpy_client import Client, run_scenario

pytestmark = [pytest.mark.ros, pytest.mark.rclpy]


def scenario_id_only_transitions(policy: str) -> dict[str, Any]:
    from lifecycle_msgs.msg import Transition as T
    from lifecycle_msgs.srv import ChangeState, GetState

    c = Client({'checkpoint': policy, 'managed': True})
    out: dict[str, Any] = {'answers': []}

    def change(tid: int, label: str = '') -> tuple[bool, float]:
        req = ChangeState.Request(transition=T(id=tid, label=label))
        t0 = time.monotonic()
        res = c.call(ChangeState, f'{c.NODE}/change_state', req, timeout=5.0)
        return bool(res.success), time.monotonic() - t0

    def state() -> str:
        return c.call(GetState, f'{c.NODE}/get_state', GetState.Request()).current_state.label

    try:
        c.ready()
        change(T.TRANSITION_CONFIGURE)  # the client's first call discovers the service
        change(T.TRANSITION_CLEANUP)
        out['start'] = state()
        # from unconfigured: none of these is valid, each named by id only
        for tid in (
            T.TRANSITION_ACTIVATE,
            T.TRANSITION_DEACTIVATE,
            T.TRANSITION_CLEANUP,
            T.TRANSITION_INACTIVE_SHUTDOWN,
            T.TRANSITION_ACTIVE_SHUTDOWN,
            99,
        ):
            out['answers'].append(change(tid))
        out['still'] = state()
        out['configure'] = change(T.TRANSITION_CONFIGURE)[0]
        out['configured'] = state()
        out['configure_again'] = change(T.TRANSITION_CONFIGURE)  # invalid from inactive
        out['bad_label'] = change(0, 'fly')[0]
        out['activate'] = change(T.TRANSITION_ACTIVATE)[0]
        out['active'] = state()
        time.sleep(0.5)
        out['stderr'] = [ln for ln in c.child.stderr_tail if not ln.startswith('[INFO]')]
        return out
    finally:
        c.close()


def test_an_invalid_transition_named_by_id_is_answered(tmp_path):
    from support.nodes import write_policy

    policy = write_policy(tmp_path / 'p')
    r = run_scenario(
        'faults.test_lifecycle_requests', 'scenario_id_only_transitions', policy=str(policy)
    )
    assert r['start'] == 'unconfigured'
    assert len(r['answers']) == 6
    for ok, seconds in r['answers']:
        assert ok is False and seconds < 1.0, r['answers']
    assert r['still'] == 'unconfigured'
    assert r['configure'] and r['configured'] == 'inactive'
    assert r['configure_again'][0] is False and r['configure_again'][1] < 1.0
    assert r['bad_label'] is False
    assert r['activate'] and r['active'] == 'active'
    refused = [ln for ln in r['stderr'] if 'refused in state' in ln]
    assert refused and "transition id 3 (label '')" in refused[0], r['stderr']
    assert "'unconfigured'" in refused[0]
    assert not [ln for ln in r['stderr'] if 'Traceback' in ln], r['stderr']
