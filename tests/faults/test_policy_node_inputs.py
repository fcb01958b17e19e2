"""Bad start-up parameters of ``laser_policy_node`` end it with one ``error:`` line naming the
parameter (exit status 1, nothing served), never a traceback: topics that are empty, not names,
or the same for observations and actions; a non-finite period; a seed beyond int64; a device this
machine does not have (blamed on the device, not on the checkpoint's files)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from sim_bridge.tools.rollout import loopback_env, private_domain_id

pytestmark = [pytest.mark.ros]

REPO = Path(__file__).resolve().parents[2]

CASES = {
    'empty observation topic': (['observation_topic:='], 'observation_topic', 'empty'),
    'observation topic with a space': (
        ["observation_topic:=a b"],
        'observation_topic',
        'invalid topic name',
    ),
    'observation topic = action topic': (
        ['observation_topic:=/laser/action_chunk'],
        'action_topic',
        'answer its own chunks',
    ),
    'infinite diagnostics period': (
        ['diagnostics_period_s:=.inf'],
        'diagnostics_period_s',
        'finite',
    ),
    'seed beyond int64': (['seed:=18446744073709551616'], 'seed', '64-bit'),
    'negative seed': (['seed:=-1'], 'seed', 'must be in [0, inf]'),
    'unknown runtime': (['runtime:=tensorrt'], 'runtime', "one of 'torch', 'onnx'"),
}


def _run(args: list[str]) -> subprocess.CompletedProcess:
    env = loopback_env(private_domain_id(os.getpid() + 31))
    cmd = [sys.executable, '-m', 'laser_ros.policy_node', '--ros-args']
    for a in args:
        cmd += ['-p', a]
    return subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO, timeout=120)


@pytest.mark.parametrize('case', sorted(CASES))
def test_bad_parameter_is_one_line(case):
    args, name, text = CASES[case]
    r = _run(args)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith('[INFO]')]
    assert r.returncode == 1 and 'READY' not in r.stdout, (r.returncode, r.stderr[-2000:])
    assert len(lines) == 1 and lines[0].startswith('error: '), lines
    assert name in lines[0] and text in lines[0], lines[0]


# slow: more node processes over rclpy: the lifecycle, the hot swap, the bad-parameter and the two-
# source detection tests stay
@pytest.mark.slow
def test_unavailable_device_is_blamed_on_the_device():
    import torch

    if torch.cuda.is_available():
        pytest.skip('this machine has CUDA: device:=cuda is valid here')
    r = _run(['device:=cuda'])
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith('[INFO]')]
    assert r.returncode == 1 and len(lines) == 1, r.stderr[-2000:]
    assert "device 'cuda' is not available" in lines[0], lines[0]
    assert 'safetensors' not in lines[0]


def test_help_into_a_pipe_closed_after_one_line_exits_quietly():
    """``laser_policy_node --help | head -1`` gave a BrokenPipeError traceback about one time in
    five: the reader closing the pipe is no error."""
    import subprocess
    import sys

    for _ in range(5):
        p = subprocess.Popen(
            [sys.executable, '-m', 'laser_ros.policy_node', '--help'],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            bufsize=0,
        )
        if _ % 2:
            assert p.stdout.readline()  # one line, as head -1 reads, then the pipe is closed
        p.stdout.close()  # (even numbers: before the node has written anything)
        err = p.stderr.read().decode()
        assert p.wait(60) == 0 and 'Traceback' not in err and 'BrokenPipe' not in err, err
