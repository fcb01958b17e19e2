"""Drop accounting of ``laser_policy_node`` with several publishers on one observation topic, over
real rclpy (Fast DDS) (not a test). Prints one JSON document.

Each run starts a policy node process (the shipped policy) and ``--publishers`` publisher
processes (default 2: two sources, as two bridges on one topic would be) on
``/laser/observation`` with the bridge's QoS (reliable, volatile, keep-last 10). Once every
publisher has matched the node, all of them are told to go at once and each sends a burst of
``-n`` observations (default 5,000) as fast as it can; no lockstep observations come first, so
losses before a publisher's first received sample count against the counter. The publishers stay
up until the node's /diagnostics stop changing (3 s); then the run reads
``observations_received`` and ``dropped_observations`` and reports

    shortfall = sent - observations_received - dropped_observations

the losses the counter missed (``SequenceGaps``: exact for one publisher, a lower bound for
several), also as a percentage of the losses (``sent - observations_received``). The load
average before and after each run is in the output: the node's intake depends on the CPU left.

    .venv/bin/python benchmarks/bench_drop_accounting.py               # 3 runs, 2 publishers
    .venv/bin/python benchmarks/bench_drop_accounting.py --publishers 1 --runs 1   # exact case

Loopback only, a private ROS_DOMAIN_ID in 100..200 (sim_bridge.tools.rollout.loopback_env).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import random
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), '..')))
os.environ.setdefault('OMP_NUM_THREADS', '1')

OBS_TOPIC = '/laser/observation'
SETTLE_S = 3.0  # /diagnostics unchanged this long: the node took what reached it
FIRST_STAMP = 2_000_000_000  # ns; publisher k stamps from FIRST_STAMP + k * 10**9


def publisher_role(index: int, n: int, obs_dim: int) -> None:
    """One source: READY once matched, a burst of ``n`` on GO, ``SENT n seconds``, exit on EOF."""
    import numpy as np

    from laser_ros import topics
    from laser_ros.comm import create_node, msg_type
    from laser_ros.topics import TOPICS

    JointState, Time = (
        msg_type('sensor_msgs/msg/JointState'),
        msg_type('builtin_interfaces/msg/Time'),
    )
    node = create_node(f'bench_drop_source_{index}', argv=[f'bench_drop_source_{index}'])
    pub = node.create_publisher(JointState, OBS_TOPIC, TOPICS[topics.OBSERVATION].qos)
    if not pub.wait_for_subscribers(1, 60):
        raise SystemExit(f'error: source {index}: no policy node on {OBS_TOPIC} within 60 s')
    print('READY', flush=True)
    if sys.stdin.readline().strip() != 'GO':
        return
    base = np.random.default_rng(index).normal(size=(64, obs_dim))
    msg = JointState()
    first = FIRST_STAMP + index * 10**9
    t = time.perf_counter()
    for i in range(n):
        stamp = first + i * 1000
        msg.header.stamp = Time(sec=stamp // 10**9, nanosec=stamp % 10**9)
        msg.header.frame_id = f'{index}:{i}'
        msg.position = list(base[i % 64] + 1e-3 * i)
        pub.publish(msg)
    print(f'SENT {n} {time.perf_counter() - t:.4f}', flush=True)
    sys.stdin.readline()  # stay matched (the node's lanes count publishers) until told to go
    node.shutdown()


class Source:
    """A publisher process; its stdout lines go to ``lines``."""

    def __init__(self, index: int, n: int, obs_dim: int, env: dict[str, str]) -> None:
        cmd = [sys.executable, __file__, '--role', 'publish', '--index', str(index)]
        cmd += ['-n', str(n), '--obs-dim', str(obs_dim)]
        self.p = subprocess.Popen(
            cmd,
            env=env,
            text=True,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.put(line.strip())
        self.lines.put('EOF')

    def expect(self, word: str, timeout_s: float) -> str:
        line = self.lines.get(timeout=timeout_s)
        if not line.startswith(word):
            raise RuntimeError(f'a source said {line!r}, expected {word}')
        return line

    def tell(self, word: str) -> None:
        assert self.p.stdin is not None
        self.p.stdin.write(word + '\n')
        self.p.stdin.flush()

    def close(self) -> None:
        try:
            self.tell('EXIT')
            self.p.stdin.close()  # type: ignore[union-attr]
            self.p.wait(15)
        except (OSError, subprocess.TimeoutExpired):
            self.p.kill()
            self.p.wait(5)


class Observer:
    """This process's node: the policy node's /diagnostics, and its chunks counted per source."""

    def __init__(self) -> None:
        from laser_ros.comm import QoSProfile, create_node

        self.node = create_node('bench_drop_observer', argv=['bench_drop_observer'])
        self.diag: dict[str, str] | None = None
        self.reports = 0
        self.answered: dict[str, int] = {}
        self.order: list[tuple[int, int]] = []  # (source, index) of each answered observation
        self.node.create_subscription(
            'diagnostic_msgs/msg/DiagnosticArray',
            '/diagnostics',
            self._on_diag,
            QoSProfile(depth=10),
        )
        self.node.create_subscription(
            'trajectory_msgs/msg/JointTrajectory',
            '/laser/action_chunk',
            self._on_chunk,
            QoSProfile(depth=1000),
        )

    def reset(self) -> None:
        self.diag, self.reports, self.answered, self.order = None, 0, {}, []

    def _on_diag(self, m: Any) -> None:
        for st in m.status:
            if st.name == 'laser_policy_node':
                self.diag = {kv.key: kv.value for kv in st.values}
                self.reports += 1

    def _on_chunk(self, m: Any) -> None:
        k, i = m.header.frame_id.split(':', 1)
        self.answered[k] = self.answered.get(k, 0) + 1
        self.order.append((int(k), int(i)))

    def until(self, ok: Any, timeout_s: float, what: str) -> None:
        end = time.monotonic() + timeout_s
        while not ok():
            if time.monotonic() > end:
                raise RuntimeError(f'timed out waiting for {what}')
            self.node.spin_once(0.05)

    def settled(self, timeout_s: float = 120.0) -> dict[str, str]:
        """The diagnostics once received + dropped stayed the same for SETTLE_S."""

        def key() -> tuple[str, str]:
            d = self.diag or {}
            return d.get('observations_received', ''), d.get('dropped_observations', '')

        end, last, since = time.monotonic() + timeout_s, None, time.monotonic()
        while time.monotonic() - since < SETTLE_S:
            if time.monotonic() > end:
                raise RuntimeError('the policy node never settled')
            self.node.spin_once(0.05)
            if key() != last:
                last, since = key(), time.monotonic()
        return dict(self.diag or {})


def one_run(
    obs: Observer, env: dict[str, str], checkpoint: str, publishers: int, n: int, obs_dim: int
) -> dict[str, Any]:
    from sim_bridge.tools.rollout import POLICY_MODULE, Child, node_command, policy_params

    obs.reset()
    params = policy_params(checkpoint, seed=3, diagnostics_period_s=0.2)
    pol = Child('policy', node_command(POLICY_MODULE, params), env, queue.Queue())
    sources: list[Source] = []
    try:
        obs.until(lambda: 'READY' in pol.stdout_lines or pol.poll() is not None, 120, 'the node')
        if pol.poll() is not None:
            raise RuntimeError(f'the policy node exited: {list(pol.stderr_tail)[-3:]}')
        sources = [Source(k, n, obs_dim, env) for k in range(publishers)]
        for s in sources:
            s.expect('READY', 90)
        obs.until(
            lambda: obs.diag and obs.diag.get('action_chunk_subscribers') == '1',
            30,
            'the policy node to see the chunk subscriber',
        )
        before = obs.settled()  # also lets the node's graph list every source
        load_before = os.getloadavg()
        for s in sources:
            s.tell('GO')
        obs.until(lambda: all(s.lines.qsize() for s in sources), 120, 'the bursts')
        burst_s = [float(s.expect('SENT', 1).split()[2]) for s in sources]
        after = obs.settled()
        load_after = os.getloadavg()
    finally:
        for s in sources:
            s.close()
        rc = pol.stop()
    out = summarise(publishers * n, before, after)
    out['where_the_shortfall_is'] = where_missed(obs.order, publishers, n, out)
    out.update(
        chunks_seen_per_source=dict(sorted(obs.answered.items())),
        burst_s_per_source=burst_s,
        load_avg_1_5_15_before=[round(x, 2) for x in load_before],
        load_avg_1_5_15_after=[round(x, 2) for x in load_after],
        policy_node_exit=rc,
    )
    return out


def where_missed(
    order: list[tuple[int, int]], publishers: int, n: int, counts: dict[str, Any]
) -> dict[str, Any]:
    """The shortfall taken apart, from the answered observations in the order the node took them
    (the chunks carry each one's source and index; a source's sample ``i`` has sequence number
    ``i + 1``, its writer publishes nothing else): losses before a source's first taken sample
    and after its last (no gap: never counted), the gaps between (what a counter that knew the
    sources would count), and the node's counter replayed on the same order."""
    from laser_ros.comm.node import SequenceGaps

    if len(order) != counts['observations_received'] or counts['rejected_inputs']:
        return {'complete': False}  # a chunk not seen or an input rejected: no exact order
    gaps = SequenceGaps(lambda: publishers)
    for _k, i in order:
        gaps.see(i + 1)
    out: dict[str, Any] = {'complete': True, 'before_first': 0, 'after_last': 0, 'gaps': 0}
    for k in range(publishers):
        seen = [i for kk, i in order if kk == k]
        if not seen:
            out['before_first'] += n
            continue
        out['before_first'] += seen[0]
        out['after_last'] += n - 1 - seen[-1]
        out['gaps'] += seen[-1] - seen[0] + 1 - len(seen)
    out['gaps_not_counted'] = out['gaps'] - counts['dropped_observations']
    out['replayed_dropped'] = gaps.lost
    out['replayed_new_lanes_while_full'] = gaps.restarts
    return out


def summarise(sent: int, before: dict[str, str], after: dict[str, str]) -> dict[str, Any]:
    """The counts of the burst (after minus before) and the losses the counter missed."""
    received = int(after['observations_received']) - int(before['observations_received'])
    dropped = int(after['dropped_observations']) - int(before['dropped_observations'])
    lost = sent - received
    shortfall = lost - dropped
    return {
        'sent': sent,
        'observations_received': received,
        'dropped_observations': dropped,
        'lost': lost,
        'shortfall': shortfall,
        'shortfall_pct_of_lost': round(100.0 * shortfall / lost, 2) if lost else 0.0,
        'dropped_observations_counting': after.get('dropped_observations_counting'),
        'rejected_inputs': int(after['rejected_inputs']),
        'chunks_published': int(after['chunks_published']),
    }


def rmw_name() -> str:
    try:
        from rclpy.utilities import get_rmw_implementation_identifier

        return get_rmw_implementation_identifier()
    except Exception:  # noqa: BLE001
        return '?'


def say(i: int, r: dict[str, Any]) -> None:
    print(
        f"run {i + 1}: sent {r['sent']}, received {r['observations_received']}, dropped "
        f"{r['dropped_observations']}, shortfall {r['shortfall']} "
        f"({r['shortfall_pct_of_lost']} % of {r['lost']} lost); load "
        f"{r['load_avg_1_5_15_before'][0]} -> {r['load_avg_1_5_15_after'][0]}",
        file=sys.stderr,
        flush=True,
    )


def main() -> None:
    from laser_ros.policy_node import DEFAULT_CHECKPOINT
    from sim_bridge.tools.rollout import loopback_env

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('-n', type=int, default=5000, help='observations per publisher (5000)')
    ap.add_argument('--publishers', type=int, default=2, help='publisher processes (2)')
    ap.add_argument('--runs', type=int, default=3, help='runs, each with a fresh node (3)')
    ap.add_argument('--checkpoint', default=DEFAULT_CHECKPOINT, help='policy folder (shipped)')
    ap.add_argument('--role', default='bench', choices=['bench', 'publish'], help=argparse.SUPPRESS)
    ap.add_argument('--index', type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument('--obs-dim', type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == 'publish':
        publisher_role(a.index, a.n, a.obs_dim)
        return
    spec = json.loads((Path(a.checkpoint) / 'policy.json').read_text())['spec']
    # one domain for every run: rclpy reads ROS_DOMAIN_ID once per process (the observer's)
    env = loopback_env(random.randint(100, 200))
    env['LASER_ROS_BACKEND'] = 'rclpy'
    os.environ.update(env)
    obs = Observer()
    runs = []
    try:
        for i in range(a.runs):
            runs.append(one_run(obs, env, a.checkpoint, a.publishers, a.n, int(spec['obs_dim'])))
            say(i, runs[-1])
    finally:
        obs.node.shutdown()
    doc = {
        'benchmark': f'drop accounting, {a.publishers} publisher processes x {a.n} observations '
        'on one topic, rclpy (Fast DDS)',
        'checkpoint': str(a.checkpoint),
        'qos': 'reliable, volatile, keep-last 10 (the bridge observation QoS)',
        'runs': runs,
        'python': platform.python_version(),
        'rmw': rmw_name(),
        'cpus': os.cpu_count(),
        'machine': platform.machine(),
    }
    print(json.dumps(doc, indent=2))


if __name__ == '__main__':
    main()
