"""The rclpy backend's exact-entity wait (``RclpyNode._wait_exact``) uses private rclpy internals:
these tests pin them, so that an rclpy release that changes them fails here, loudly, by name;
and check that a node on such an rclpy spins with the stock executor instead (one warning line)
and still delivers its messages. Each node runs in a child process (loopback, private domain)."""

from __future__ import annotations

import json
import os
import subprocess

import pytest
from comm_support import REPO, python_for, require_rclpy, unique

CHILD = r'''
import json, sys
from laser_ros.comm import create_node, msg_type
from laser_ros.comm import rclpy_backend as rb

change = sys.argv[1]
if change == 'executor':   # as if a release renamed the executor's wait-set API
    rb.WAITSET_METHODS = (*rb.WAITSET_METHODS, 'renamed_in_a_later_rclpy')
elif change == 'subscription':   # ... or a subscription attribute the wait reads
    rb.SUBSCRIPTION_ATTRIBUTES = (*rb.SUBSCRIPTION_ATTRIBUTES, '_renamed_callback_type')
node = create_node(sys.argv[2], argv=['prog'], handle_signals=False)
String = msg_type('std_msgs/msg/String')
got = []
node.create_subscription('std_msgs/msg/String', '~/probe', lambda m: got.append(m.data), 10)
pub = node.create_publisher(String, '~/probe', 10)
for _ in range(200):   # a bound on the tries, not a timing: discovery is in-process
    pub.publish(String(data='hello'))
    node.spin_once(0.05)
    if got:
        break
report = {'missing_at_start': rb.exact_wait_missing(node._rnode, node._executor),
          'missing_per_entity': rb.entities_missing(list(node._rnode.subscriptions),
                                                    list(node._rnode.waitables)),
          'exact': node._exact_wait, 'got': got[:1]}
node.shutdown()
print('REPORT ' + json.dumps(report), flush=True)
'''


def _run(change: str) -> tuple[dict, str]:
    env = dict(
        os.environ,
        PYTHONPATH=str(REPO),
        LASER_ROS_BACKEND='rclpy',
        ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
    )
    env.pop('LASER_RCLPY_EXECUTOR', None)
    r = subprocess.run(
        [python_for('rclpy'), '-c', CHILD, change, unique('exact_wait')],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
        timeout=120,
    )
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith('REPORT ')]
    assert r.returncode == 0 and lines, r.stderr[-2000:]
    return json.loads(lines[-1][len('REPORT ') :]), r.stderr


@pytest.fixture(autouse=True)
def _rclpy():
    require_rclpy()


def test_this_rclpy_has_every_internal_the_exact_wait_uses():
    report, stderr = _run('none')
    assert report['missing_at_start'] == [], (
        f"rclpy changed what RclpyNode._wait_exact uses: {report['missing_at_start']}"
    )
    assert report['missing_per_entity'] == [], (
        f"rclpy changed what RclpyNode._wait_exact uses: {report['missing_per_entity']}"
    )
    assert report['exact'] is True and report['got'] == ['hello']
    assert 'stock SingleThreadedExecutor' not in stderr


@pytest.mark.parametrize('change', ['executor', 'subscription'])
def test_a_changed_rclpy_falls_back_to_the_stock_executor(change):
    report, stderr = _run(change)
    assert report['exact'] is False
    assert report['got'] == ['hello'], 'the stock executor delivers the message'
    warnings = [ln for ln in stderr.splitlines() if 'stock SingleThreadedExecutor' in ln]
    assert len(warnings) == 1, stderr[-2000:]
    assert (
        'renamed_in_a_later_rclpy' if change == 'executor' else '_renamed_callback_type'
    ) in warnings[0]
