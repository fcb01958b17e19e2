"""The processes of a run, as a launch file would hold them: each node a child process whose
output lines go to one event queue (``Child``), started, followed and stopped together
(``Rollout``, ``supervise``), on a private ROS domain with a loopback-only DDS configuration
(``loopback_env``). Shared by ``laser-rollout`` (sim_bridge/tools/rollout.py, robot_rollout.py),
the tests and the benchmarks.
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from typing import Any, Iterable

# the node processes a run starts (``python -m MODULE``)
POLICY_MODULE = 'laser_ros.policy_node'
BRIDGE_MODULE = 'sim_bridge.bridge.bridge_node'
RECORDER_MODULE = 'sim_bridge.bag.recorder_node'
LIVE_VIEW_MODULE = 'sim_bridge.tools.live_view_node'
ADAPTER_MODULE = 'laser_ros.robot_adapter'

# ---------------------------------------------------------------------------- DDS environment


def private_domain_id(salt: int | None = None) -> int:
    """A ROS domain id in 1..99 derived from the pid: parallel runs (and the comm tests, which
    use 100..199) stay apart; 0, the default domain, is never used."""
    return 1 + (os.getpid() if salt is None else salt) % 99


def loopback_env(
    domain_id: int | None = None, base: dict[str, str] | None = None
) -> dict[str, str]:
    """The environment for the processes of one run: a private ``ROS_DOMAIN_ID``,
    ``CYCLONEDDS_URI`` = laser_ros.comm's loopback-only configuration (127.0.0.1, no
    multicast), ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` for rclpy nodes, unbuffered output,
    one OpenMP thread. Shared by laser-rollout, the tests and the benchmark."""
    from laser_ros.comm.dds_backend import loopback_config_xml

    env = dict(os.environ if base is None else base)
    env['ROS_DOMAIN_ID'] = str(private_domain_id() if domain_id is None else int(domain_id))
    env['CYCLONEDDS_URI'] = loopback_config_xml()
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    env.setdefault('OMP_NUM_THREADS', '1')
    env.setdefault('MUJOCO_GL', 'egl')
    return env


def ros_value(v: Any) -> str:
    """A parameter value as `-p name:=VALUE` text (YAML)."""
    if isinstance(v, bool):
        return 'true' if v else 'false'
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return '[' + ', '.join(ros_value(x) for x in v) + ']'
    return str(v)


def node_command(module: str, params: dict[str, Any], ros_args: Iterable[str] = ()) -> list[str]:
    """``python -m module --ros-args -p k:=v ...`` with this interpreter."""
    cmd = [sys.executable, '-m', module, '--ros-args']
    for k, v in params.items():
        cmd += ['-p', f'{k}:={ros_value(v)}']
    return cmd + list(ros_args)


# ---------------------------------------------------------------------------- processes


class Child:
    """A node process whose output lines go to a shared event queue."""

    def __init__(
        self,
        name: str,
        cmd: list[str],
        env: dict[str, str],
        events: queue.Queue,
        cwd: str | None = None,
    ) -> None:
        self.name = name
        self.cmd = cmd
        self.stderr_tail: deque[str] = deque(maxlen=40)
        self.stdout_lines: list[str] = []
        self.p = subprocess.Popen(
            cmd,
            env=env,
            cwd=cwd,
            text=True,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        self.rc: int | None = None
        self._open = 2
        self._events = events
        for stream, kind in ((self.p.stdout, 'out'), (self.p.stderr, 'err')):
            threading.Thread(target=self._pump, args=(stream, kind), daemon=True).start()

    def _pump(self, stream: Any, kind: str) -> None:
        for line in stream:
            line = line.rstrip('\n')
            (self.stdout_lines if kind == 'out' else self.stderr_tail).append(line)
            self._events.put((self, kind, line))
        self._events.put((self, 'eof', kind))

    @property
    def pid(self) -> int:
        return self.p.pid

    def poll(self) -> int | None:
        if self.rc is None:
            self.rc = self.p.poll()
        return self.rc

    def signal(self, sig: int = signal.SIGINT) -> None:
        if self.poll() is None:
            try:
                self.p.send_signal(sig)
            except ProcessLookupError:
                pass

    def stop(self, timeout: float = 15.0) -> int:
        """SIGINT, then SIGKILL after ``timeout`` s; the exit status (negative: killed)."""
        self.signal(signal.SIGINT)
        try:
            self.rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.rc = self.p.wait(5)
        return self.rc

    def kill(self) -> None:
        if self.poll() is None:
            self.p.kill()
            self.rc = self.p.wait(5)


# ---------------------------------------------------------------------------- the run


class Rollout:
    """Start the processes of a run, follow them, stop them (used by main, tests, benchmark)."""

    def __init__(self, *, env: dict[str, str], verbose: bool = False, out=None) -> None:
        self.env = env
        self.verbose = verbose
        self.out = out or sys.stdout
        self.events: queue.Queue = queue.Queue()
        self.children: dict[str, Child] = {}
        self.summary: dict[str, Any] | None = None
        self.bag: str | None = None
        self.bag_messages: int | None = None
        self.episodes: list[dict[str, Any]] = []
        self.failed: list[tuple[str, str]] = []
        self.t0 = time.monotonic()

    def say(self, who: str, text: str) -> None:
        print(f'[{who}] {text}', file=self.out, flush=True)

    def start(self, name: str, cmd: list[str]) -> Child:
        c = self.children[name] = Child(name, cmd, self.env, self.events)
        self.say('rollout', f'started {name} (pid {c.pid})')
        return c

    # -- events ---------------------------------------------------------------------------
    def _on_line(self, c: Child, kind: str, line: str) -> None:
        if kind == 'out':
            word, _, rest = line.partition(' ')
            if word == 'READY':
                self.say(c.name, 'ready')
            elif word == 'RECORDING':
                self.bag = rest.strip()
                self.say(c.name, f'recording to {self.bag}')
            elif word == 'BAG':
                path, _, n = rest.rpartition(' ')
                self.bag, self.bag_messages = path, int(n) if n.isdigit() else None
                self.say(c.name, f'bag closed: {path} ({n} messages)')
            elif word == 'EPISODE':
                e = json.loads(rest)
                self.episodes.append(e)
                self.say(
                    c.name,
                    f"episode {e['episode']} (seed {e['seed']}): "
                    f"{'success' if e['success'] else 'failure'}, return "
                    f"{e['return']:g}, length {e['length']}"
                    + (f", {e['timeouts']} timeouts" if e['timeouts'] else '')
                    + (f", {e['rejected_actions']} rejected" if e['rejected_actions'] else ''),
                )
            elif word == 'FOXGLOVE':
                self.say(
                    c.name,
                    f'live view on {rest.strip()} (Foxglove: Open connection > '
                    f'Foxglove WebSocket > {rest.strip()})',
                )
            elif word == 'SUMMARY':
                self.summary = json.loads(rest)
            elif self.verbose:
                self.say(c.name, line)
        elif kind == 'err':
            important = not line.startswith(('[INFO]', '[DEBUG]'))
            if important or self.verbose:
                self.say(c.name, line)

    def pump(self, timeout: float) -> None:
        """Handle the events of the next ``timeout`` seconds (at least one wait)."""
        end = time.monotonic() + timeout
        while True:
            left = end - time.monotonic()
            try:
                c, kind, line = self.events.get(timeout=max(0.0, left))
            except queue.Empty:
                return
            if kind != 'eof':
                self._on_line(c, kind, line)
            if time.monotonic() >= end:
                return

    def drain(self) -> None:
        while True:
            try:
                c, kind, line = self.events.get_nowait()
            except queue.Empty:
                return
            if kind != 'eof':
                self._on_line(c, kind, line)

    # -- running --------------------------------------------------------------------------
    def wait_for(
        self,
        name: str,
        *,
        others: Iterable[str],
        timeout: float | None,
        stop_flag: threading.Event | None = None,
    ) -> str:
        """Until ``name`` exits ('exited'), one of ``others`` exits ('failed'), the timeout
        ('timeout') or ``stop_flag`` ('interrupted')."""
        end = None if not timeout else time.monotonic() + timeout
        while True:
            self.pump(0.1)
            if self.children[name].poll() is not None:
                time.sleep(0.1)
                return 'exited'
            for o in others:
                if self.children[o].poll() is not None:
                    return 'failed'
            if stop_flag is not None and stop_flag.is_set():
                return 'interrupted'
            if end is not None and time.monotonic() > end:
                return 'timeout'

    def stop(self, names: Iterable[str], timeout: float = 15.0) -> dict[str, int]:
        """Stop ``names`` in order (SIGINT, SIGKILL after ``timeout``); their exit statuses."""
        rcs = {}
        for n in names:
            c = self.children.get(n)
            if c is None:
                continue
            was_running = c.poll() is None
            rc = c.stop(timeout)
            rcs[n] = rc
            self.pump(0.05)
            if was_running:
                self.say('rollout', f'stopped {n}: exit status {rc}')
        time.sleep(0.1)
        self.drain()
        return rcs

    def report_failure(self, name: str, why: str) -> None:
        self.failed.append((name, why))
        self.say('rollout', f'FAILED: {name} {why}; its last stderr lines:')
        for line in list(self.children[name].stderr_tail)[-12:]:
            print(f'    {line}', file=self.out, flush=True)

    def kill_all(self) -> None:
        for c in self.children.values():
            c.kill()


# sim_bridge.bridge.bridge_node's exit statuses, as the failure line names them
_BRIDGE_EXITS = {
    2: ' (start-up failed)',
    3: ' (too many action timeouts)',
    4: ' (the simulation failed)',
    5: ' (mixed sources: a second policy node or bridge on its topics, not one rollout)',
}


def supervise(
    run: Rollout,
    cmds: dict[str, list[str]],
    others: tuple[str, ...],
    order: tuple[str, ...],
    a: argparse.Namespace,
    stop_flag: threading.Event,
    lead: str = 'bridge',
) -> int:
    """Start the run's processes (those not started yet), wait for ``lead`` (the bridge, a
    robot's driver) to finish (or a failure, the timeout, an interrupt) and stop the others; the
    run's exit status."""
    rc = 0
    for name, cmd in cmds.items():
        if name not in run.children:
            run.start(name, cmd)
    how = run.wait_for(lead, others=others, timeout=a.timeout, stop_flag=stop_flag)
    if how == 'exited':
        brc = run.children[lead].poll()
        if brc != 0:
            why = _BRIDGE_EXITS.get(brc, '') if lead == 'bridge' else ''
            run.report_failure(lead, f'exited with status {brc}{why}')
            rc = 1
        rcs = run.stop(others)
        for n, r in rcs.items():
            if r != 0 and not any(f[0] == n for f in run.failed):
                run.report_failure(n, f'exited with status {r} when stopped')
                rc = 1
    elif how == 'failed':
        dead = [n for n in others if run.children[n].poll() is not None]
        run.pump(0.2)
        for n in dead:
            run.report_failure(
                n, f'exited with status {run.children[n].poll()} before the {lead} finished'
            )
        run.stop(order)
        rc = 1
    elif how == 'timeout':
        run.say('rollout', f'FAILED: timed out after {a.timeout:g} s; stopping the run')
        run.stop(order)
        rc = 1
    else:
        run.say('rollout', 'interrupted: stopping the run')
        run.stop(order)
        rc = 130
    return rc
