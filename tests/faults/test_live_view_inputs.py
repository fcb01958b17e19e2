"""``laser_live_view`` (and its former name ``foxglove_bridge_node``) on the command line.

Found by probing: ``--help`` started the WebSocket server and served until killed, and
``-p port:=...`` outside ``--ros-args`` was silently ignored. Now ``--help`` prints every
parameter with its type, default, range and read-only, and exits 0 without starting; a ``-p``
outside ``--ros-args`` is a one-line warning; a port outside 0..65535 stops start-up in one line.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from support.nodes import REPO, not_info

from sim_bridge.tools.rollout import loopback_env, private_domain_id

pytestmark = [pytest.mark.ros]

MODULE = 'sim_bridge.tools.live_view_node'


def _run(*args: str, code: str | None = None) -> subprocess.CompletedProcess:
    head = ['-c', code] if code else ['-m', MODULE]
    return subprocess.run(
        [sys.executable, *head, *args],
        capture_output=True,
        text=True,
        cwd=REPO,
        env=loopback_env(private_domain_id(os.getpid() + 53)),
        timeout=60,  # the old --help served until killed: a timeout here is the bug
    )


def test_live_view_help_prints_every_parameter_and_starts_nothing():
    from sim_bridge.tools.live_view_node import PARAMETERS

    r = _run('--help')
    assert r.returncode == 0, r.stderr
    assert 'FOXGLOVE' not in r.stdout and 'serving' not in r.stderr
    for name in PARAMETERS:
        line = next(ln for ln in r.stdout.splitlines() if ln.startswith(f'  {name} ('))
        assert line.endswith('read-only)'), line  # nothing of the live view changes at run time
    assert '  port (int, default 8765, [0, 65535], read-only)' in r.stdout
    assert '  message_backlog (int, default 1024, [1, inf], read-only)' in r.stdout


def test_former_name_help_is_the_same_after_its_notice():
    code = (
        'import sys; from sim_bridge.tools.live_view_node import deprecated_main; '
        'sys.exit(deprecated_main())'
    )
    r = _run('--help', code=code)
    assert r.returncode == 0, r.stderr
    assert r.stdout == _run('--help').stdout
    assert len(r.stderr.splitlines()) == 1 and 'deprecated' in r.stderr


def test_live_view_p_without_ros_args_warns_and_a_bad_port_is_one_line():
    r = _run('-p', 'port:=1', '--ros-args', '-p', 'port:=70000')
    lines = not_info(r.stderr.splitlines())
    assert r.returncode == 1 and 'FOXGLOVE' not in r.stdout, r.stderr
    assert len(lines) == 2, lines
    assert lines[0].startswith("warning: '-p port:=1' is outside --ros-args"), lines
    assert lines[1].startswith('error: ') and "'port'" in lines[1] and '65535' in lines[1]
