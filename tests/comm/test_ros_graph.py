"""Our nodes seen by a plain rclpy process, as `ros2 node list`, `ros2 param get/set` and
`ros2 topic echo /rosout` would see them. The observer is a separate process using
only rclpy's public API, started after our node, with the test's discovery settings
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: nothing leaves the machine)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import textwrap

from comm_support import REPO, RCLPY_PYTHON, require_rclpy, unique
import pytest

pytestmark = [pytest.mark.ros]

OBSERVER = textwrap.dedent('''
    import json, sys, time
    import rclpy
    from rclpy.node import Node
    from rcl_interfaces.msg import Log, Parameter, ParameterValue, ParameterType
    from rcl_interfaces.srv import GetParameters, ListParameters, SetParameters
    ns, name = sys.argv[1], sys.argv[2]
    fqn = ns + '/' + name
    rclpy.init()
    node = Node('observer')
    logs = []
    node.create_subscription(Log, '/rosout', lambda m: logs.append((m.name, m.msg)), 100)
    out = {}
    deadline = time.time() + 30
    while time.time() < deadline and (name, ns) not in node.get_node_names_and_namespaces():
        rclpy.spin_once(node, timeout_sec=0.1)
    out['listed'] = (name, ns) in node.get_node_names_and_namespaces()

    def call(srv_type, srv, req):
        cli = node.create_client(srv_type, fqn + '/' + srv)
        if not cli.wait_for_service(timeout_sec=20):
            return None
        fut = cli.call_async(req)
        rclpy.spin_until_future_complete(node, fut, timeout_sec=20)
        return fut.result()

    lst = call(ListParameters, 'list_parameters', ListParameters.Request())
    out['parameters'] = sorted(lst.result.names) if lst else None
    got = call(GetParameters, 'get_parameters', GetParameters.Request(names=['rate_hz', 'text']))
    out['get'] = [got.values[0].double_value, got.values[1].string_value] if got else None
    p = Parameter(
        name='text',
        value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value='changed'),
    )
    res = call(SetParameters, 'set_parameters', SetParameters.Request(parameters=[p]))
    out['set_ok'] = bool(res and res.results[0].successful)
    got = call(GetParameters, 'get_parameters', GetParameters.Request(names=['text']))
    out['after_set'] = got.values[0].string_value if got else None
    bad = Parameter(
        name='rate_hz',
        value=ParameterValue(type=ParameterType.PARAMETER_STRING, string_value='x'),
    )
    res = call(SetParameters, 'set_parameters', SetParameters.Request(parameters=[bad]))
    out['wrong_type_refused'] = bool(res and not res.results[0].successful)
    deadline = time.time() + 10
    # /rosout is transient-local: the node's start-up
    # line may arrive first; wait for a published one
    while time.time() < deadline and not any(
        n.endswith(name) and m.startswith('published') for n, m in logs
    ):
        rclpy.spin_once(node, timeout_sec=0.1)
    out['rosout'] = [m for n, m in logs if n.endswith(name)]
    print('RESULT', json.dumps(out), flush=True)
''')


def test_plain_rclpy_process_lists_our_node_gets_sets_parameters_and_reads_rosout(spawn):
    require_rclpy()
    ns = '/' + unique('graph')
    talker = spawn(
        [
            '-m',
            'laser_ros.examples.talker',
            '--ros-args',
            '-r',
            f'__ns:={ns}',
            '-p',
            'rate_hz:=5.0',
            '-p',
            'text:=hi',
        ],
        'rclpy',
    )
    env = dict(os.environ, PYTHONPATH=str(REPO), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    r = subprocess.run(
        [RCLPY_PYTHON, '-c', OBSERVER, ns, 'talker'],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=REPO,
    )
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith('RESULT')), None)
    assert line, r.stderr[-2000:]
    out = json.loads(line.split(' ', 1)[1])
    assert out['listed'], 'the observer does not see our node'
    assert {'rate_hz', 'text', 'count', 'use_sim_time'} <= set(out['parameters'])
    assert out['get'] == [5.0, 'hi']
    assert out['set_ok'] and out['after_set'] == 'changed'
    assert out['wrong_type_refused'], 'a parameter of the wrong type must be refused'
    assert any(m.startswith(('published "hi', 'published "changed')) for m in out['rosout']), out[
        'rosout'
    ]
    assert talker.stop(signal.SIGINT) == 0, talker.stderr


INCOMPATIBLE_SUBSCRIBER = textwrap.dedent('''
    import sys, time
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from std_msgs.msg import String
    rclpy.init()
    node = Node('picky')
    # the talker offers volatile: a transient-local request
    # cannot be matched (a QoS event on both sides)
    node.create_subscription(String, sys.argv[1], lambda m: None,
                             QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    end = time.time() + float(sys.argv[2])
    while time.time() < end:
        rclpy.spin_once(node, timeout_sec=0.1)
''')


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_incompatible_qos_reaches_our_node_as_a_qos_event(spawn):
    """rclpy's default QoS-event handlers still fire on our node under the exact-entity wait
    (docs/ros.md, "Spinning on rclpy"), which waits on events every EVENT_POLL_S
    and hands ready ones to rclpy's executor."""
    require_rclpy()
    ns = '/' + unique('qos')
    talker = spawn(
        [
            '-m',
            'laser_ros.examples.talker',
            '--ros-args',
            '-r',
            f'__ns:={ns}',
            '-p',
            'rate_hz:=20.0',
        ],
        'rclpy',
    )
    env = dict(os.environ, PYTHONPATH=str(REPO), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    r = subprocess.run(
        [RCLPY_PYTHON, '-c', INCOMPATIBLE_SUBSCRIBER, f'{ns}/chatter', '6'],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert talker.stop(signal.SIGINT) == 0, talker.stderr
    text = '\n'.join(talker.err + talker.out)
    assert 'incompatible QoS' in text and 'DURABILITY' in text, text[-3000:]
