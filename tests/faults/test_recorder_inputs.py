"""The recorder fed bad parameters, an unknown message type, ``--help``, and run-time
SetParameters from a plain rclpy client.

Found by probing: ``flush_every_s:=.nan`` was accepted and disabled the timed flush (a SIGKILL
2 s later lost all 50 messages); a topic of an unknown type died with a traceback after creating
an empty bag; SetParameters of ``bag`` or ``compression`` answered successful=True and changed
nothing. Now every number is checked at start-up (one ``error:`` line, no bag directory created),
the types before the bag exists, and every parameter is declared read-only: rclpy refuses a set.
"""

from __future__ import annotations

import json
import os
import queue
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from support.nodes import REPO, Harness, not_info

from faults.backend_child import rclpy_usable, run_on_backend
from support.ros_parameters import describe_parameters, set_parameter
from sim_bridge.tools.rollout import RECORDER_MODULE, Child, loopback_env, node_command

pytestmark = [pytest.mark.ros]

_DOMAIN = iter(range(1, 1000))

BAD = {
    'flush_every_s': ['.nan', '.inf', '0.0', '-1.0'],
    'chunk_size': ['0'],
    'flush_every_n': ['0'],
    'compression': ['brotli'],
    'topics': ["['/foo:pkg/msg/Nope']"],
}


def test_bad_recorder_parameters_stop_startup_with_one_line_and_create_nothing(tmp_path):
    h = Harness()
    try:
        procs = {}
        for name, values in BAD.items():
            for i, v in enumerate(values):
                bag = tmp_path / f'{name}_{i}'
                cmd = [
                    sys.executable,
                    '-m',
                    RECORDER_MODULE,
                    '--ros-args',
                    '-p',
                    f'bag:={bag}',
                    '-p',
                    f'{name}:={v}',
                ]
                procs[(name, v, bag)] = Child(f'{name}={v}', cmd, h.env, h.events, cwd=str(REPO))
        h.children.extend(procs.values())
        for (name, v, bag), c in procs.items():
            rc = h.wait_exit(c, 90)
            lines = not_info(c.stderr_tail)
            assert rc != 0, (name, v, c.stdout_lines, lines)
            assert len(lines) == 1 and lines[0].startswith('error: '), (name, v, lines)
            assert name in lines[0] or 'pkg/msg/Nope' in lines[0], (name, v, lines)
            assert not bag.exists(), f'{name}:={v} created {bag}'
            assert not [ln for ln in c.stdout_lines if ln.startswith('RECORDING')]
    finally:
        h.close()


def test_recorder_help_prints_every_parameter():
    r = subprocess.run(
        [sys.executable, '-m', RECORDER_MODULE, '--help'],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=loopback_env(next(_DOMAIN)),
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    from sim_bridge.bag.recorder_node import PARAMETERS

    for name in PARAMETERS:
        assert f'  {name} (' in r.stdout, name
    line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith('flush_every_s'))
    assert 'double' in line and '0.25' in line and 'read-only' in line, line
    line = next(ln for ln in r.stdout.splitlines() if ln.strip().startswith('compression'))
    assert 'none | zstd | lz4' in line, line
    assert 'RECORDING' not in r.stdout


def read_only_scenario(bag: str) -> dict[str, Any]:
    """A recorder (rclpy) and a plain rclpy client: SetParameters of bag, compression and
    flush_every_s, DescribeParameters, GetParameters. Runs in a child on rclpy."""
    import rclpy
    from rcl_interfaces.srv import GetParameters

    env = loopback_env(int(os.environ['ROS_DOMAIN_ID']))
    env['LASER_ROS_BACKEND'] = 'rclpy'
    rec = Child(
        'recorder', node_command(RECORDER_MODULE, {'bag': bag}), env, queue.Queue(), cwd=str(REPO)
    )
    rclpy.init()
    node = rclpy.create_node('plain_client')
    try:
        end = time.monotonic() + 120
        while not any(ln.startswith('RECORDING') for ln in rec.stdout_lines):
            assert time.monotonic() < end and rec.poll() is None, list(rec.stderr_tail)
            time.sleep(0.1)
        out: dict[str, Any] = {
            'set_bag': set_parameter(node, '/mcap_recorder', 'bag', '/tmp/elsewhere'),
            'set_compression': set_parameter(node, '/mcap_recorder', 'compression', 'zstd'),
            'set_flush': set_parameter(node, '/mcap_recorder', 'flush_every_s', 1.0),
        }
        from sim_bridge.bag.recorder_node import PARAMETERS

        out['describe'] = describe_parameters(node, '/mcap_recorder', list(PARAMETERS))
        cli = node.create_client(GetParameters, '/mcap_recorder/get_parameters')
        from support.ros_parameters import rclpy_call

        r = rclpy_call(node, cli, GetParameters.Request(names=['bag', 'compression']))
        out['values'] = [r.values[0].string_value, r.values[1].string_value]
        rec.p.send_signal(2)
        out['rc'] = rec.p.wait(30)
        time.sleep(0.2)
        out['stdout'] = list(rec.stdout_lines)
        return out
    finally:
        rec.kill()
        print('RECORDER_STDERR ' + json.dumps(list(rec.stderr_tail)[-20:]))
        node.destroy_node()
        rclpy.shutdown()


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_recorder_parameters_are_read_only_and_a_set_is_refused(tmp_path):
    ok, why = rclpy_usable()
    if not ok:
        pytest.skip(f'needs a ROS 2 Jazzy rclpy that initialises; here: {why}')
    bag = tmp_path / 'bag'
    r = run_on_backend(
        'rclpy',
        'faults.test_recorder_inputs',
        'read_only_scenario',
        {'bag': str(bag)},
        domain=1 + (os.getpid() + 11 * next(_DOMAIN)) % 99,
        timeout=300,
    )
    for k in ('set_bag', 'set_compression', 'set_flush'):
        assert r[k][0] is False, (k, r[k])
    assert all(d['read_only'] for d in r['describe'].values()), r['describe']
    assert r['describe']['flush_every_s']['range'] == [0.001, 3600.0]
    assert r['values'] == [str(bag), 'none'], 'a refused set leaves the value as it was'
    assert r['rc'] == 0 and (bag / 'metadata.yaml').exists()
    assert not Path('/tmp/elsewhere').exists()
