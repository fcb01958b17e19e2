"""``laser-talker`` and ``laser-listener`` (the laser_ros.comm examples) on the command line.

Found by probing: ``--help`` started the node and it published (or listened) until killed, and
``-p count:=...`` outside ``--ros-args`` was silently ignored. Now both take the other nodes'
manners (``laser_ros.parameters.handle_command_line``): ``--help`` prints every parameter with
its type, default, range and read-only/live, and exits 0 without starting ROS; a ``-p``
outside ``--ros-args`` is a one-line warning; a negative ``count`` stops start-up in one line.
"""

from __future__ import annotations

import importlib
import os
import subprocess
import sys

import pytest

from support.nodes import REPO, not_info

from sim_bridge.tools.rollout import loopback_env, private_domain_id

pytestmark = [pytest.mark.ros]

TALKER = 'laser_ros.examples.talker'
LISTENER = 'laser_ros.examples.listener'


def _run(module: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, '-m', module, *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=loopback_env(private_domain_id(os.getpid() + 61)),
        timeout=30,  # the old --help published until killed: a timeout here is the bug
    )


def _help_lines(stdout: str) -> dict[str, str]:
    """{parameter name: its '  name (type, default ..., range, changes)' line}."""
    return {
        ln.split(' (', 1)[0].strip(): ln
        for ln in stdout.splitlines()
        if ln.startswith('  ') and not ln.startswith('   ') and ' (' in ln
    }


@pytest.mark.parametrize(
    ('module', 'prog', 'expected'),
    [
        (
            TALKER,
            'laser-talker',
            {
                'rate_hz': '  rate_hz (double, default 2.0, [0.001, inf], read-only)',
                'text': "  text (string, default 'hello', live)",
                'count': '  count (int, default 0, [0, inf], read-only)',
            },
        ),
        (LISTENER, 'laser-listener', {'count': '  count (int, default 0, [0, inf], read-only)'}),
    ],
)
def test_help_prints_every_parameter_and_starts_no_node(module, prog, expected):
    r = _run(module, '--help')
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f'usage: {prog} '), r.stdout
    assert r.stderr == '', r.stderr  # no node: no backend line, nothing published or heard
    assert _help_lines(r.stdout) == expected
    table = importlib.import_module(module).PARAMETERS
    assert set(expected) == set(table)  # the help is the table the node declares
    for name, entry in table.items():  # each description is printed under its line
        assert f'      {entry[2]}' in r.stdout, name


def test_talker_p_outside_ros_args_warns_once_and_the_ros_args_value_is_used():
    r = _run(TALKER, '-p', 'count:=50', '--ros-args', '-p', 'rate_hz:=50.0', '-p', 'count:=2')
    assert r.returncode == 0, r.stderr
    lines = not_info(r.stderr.splitlines())
    assert lines == [
        "warning: '-p count:=50' is outside --ros-args and is ignored; use "
        'laser-talker --ros-args -p count:=50'
    ], lines
    published = [ln for ln in r.stderr.splitlines() if 'published "hello' in ln]
    assert len(published) == 2, published  # count:=2 from --ros-args, not the stray 50


def test_listener_p_outside_ros_args_warns_and_a_negative_count_is_one_line():
    r = _run(LISTENER, '-p', 'count:=1', '--ros-args', '-p', 'count:=-1')
    lines = not_info(r.stderr.splitlines())
    assert r.returncode == 1, r.stderr
    assert len(lines) == 2, lines
    assert lines[0].startswith("warning: '-p count:=1' is outside --ros-args"), lines
    assert lines[1].startswith('error: ') and "'count'" in lines[1] and '[0, inf]' in lines[1]
