"""Speed of a fleet served by one policy node (not a test). Prints a table, then one JSON document.

For N robots (default 1, 4, 16, 64), each configuration serves robot ``i`` on
``/robot_<i>/laser/observation`` -> ``/robot_<i>/laser/action_chunk``:

* ``fleet exact``: one ``laser_policy_node -p robots:=N`` (``batching:=exact``: chunks bit-identical
  to a single-robot node's);
* ``fleet fast``: the same with ``batching:=fast`` (batched matmuls, equal to ~1e-5);
* ``single x N``: N ``laser_policy_node`` processes, one per robot (its topics by parameter), up to
  ``--max-single`` robots (each process holds its own torch, ~300 MiB, and takes seconds of CPU to
  start: 64 of them do not fit this 2-core machine's time, so by default they stop at 16).

The driver is this process: a synthetic observation source (not the MuJoCo bridge: the benchmark
measures the policy node, and N simulations would measure MuJoCo on the same two cores). It runs
every robot closed loop: a robot's next observation goes out as soon as its chunk arrives (one
outstanding observation per robot, like a lockstep bridge). After ``--warmup`` seconds it counts
answers for ``--seconds``: observations/s over all robots, and the round trip (observation
published -> its chunk received, in the driver) p50/p99. ``CPU/s`` is the CPU time the node
processes used per second of it, ``obs/CPU-s`` the observations answered per CPU-second of node
time: on a shared machine N processes get N scheduler shares against the other load where one
process gets one, so obs/s alone flatters N single-robot nodes; obs/CPU-s does not. A robot
whose answer is lost is re-asked after 2 s (counted as ``resent``; 0 in a healthy run). Node memory
is the summed RSS of the node processes; ``batch`` the fleet node's mean observations per forward
pass (its /diagnostics).

    .venv/bin/python benchmarks/bench_fleet.py                       # shipped policy, N = 1 4 16 64
    .venv/bin/python benchmarks/bench_fleet.py --robots 1 4 --seconds 5 --max-single 4

Loopback only, one private ROS_DOMAIN_ID (sim_bridge.tools.rollout.loopback_env); every node and the
driver on the same backend (default: auto, i.e. rclpy where it runs).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), '..')))
os.environ.setdefault('OMP_NUM_THREADS', '1')

import numpy as np


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (/proc/<pid>/stat)."""
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')
    except (OSError, IndexError, ValueError):
        return 0.0


def rss_mib(pid: int) -> float:
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


class Driver:
    """N robots' closed loops on one in-process node."""

    def __init__(self, n: int, obs_dim: int, seed: int = 0) -> None:
        from laser_ros.comm import QoSProfile, create_node, msg_type

        self.n = n
        self.node = node = create_node(
            f'bench_driver_{os.getpid()}', argv=['bench'], handle_signals=False
        )
        self.JointState = msg_type('sensor_msgs/msg/JointState')
        self.Time = msg_type('builtin_interfaces/msg/Time')
        rng = np.random.default_rng(seed)
        self.pool = [[rng.normal(size=obs_dim).tolist() for _ in range(64)] for _ in range(n)]
        self.pubs = [
            node.create_publisher(
                self.JointState, f'/robot_{i}/laser/observation', QoSProfile(depth=10)
            )
            for i in range(n)
        ]
        self.subs = [
            node.create_subscription(
                'trajectory_msgs/msg/JointTrajectory',
                f'/robot_{i}/laser/action_chunk',
                lambda m, i=i: self.on_chunk(i, m),
                QoSProfile(depth=10),
            )
            for i in range(n)
        ]
        self.diags: dict[str, dict[str, str]] = {}  # hardware_id -> laser_policy_node status values
        node.create_subscription(
            'diagnostic_msgs/msg/DiagnosticArray',
            '/diagnostics',
            self.on_diag,
            QoSProfile(depth=100),
        )
        self.k = [0] * n  # the outstanding observation's number, per robot
        self.sent_at = [0.0] * n
        self.running = False
        self.measuring = False
        self.latencies: list[float] = []
        self.answers = 0
        self.resent = 0

    def on_diag(self, msg: Any) -> None:
        for st in msg.status:
            if st.name == 'laser_policy_node':
                self.diags[st.hardware_id] = {kv.key: kv.value for kv in st.values}

    def send(self, i: int) -> None:
        self.k[i] += 1
        k = self.k[i]
        m = self.JointState(position=self.pool[i][k % 64])
        m.header.stamp = self.Time(sec=k // 1_000_000, nanosec=(k % 1_000_000) * 1000)
        m.header.frame_id = f'{i}:{k}'
        self.sent_at[i] = time.perf_counter()
        self.pubs[i].publish(m)

    def on_chunk(self, i: int, m: Any) -> None:
        k = int(m.header.stamp.sec) * 1_000_000 + int(m.header.stamp.nanosec) // 1000
        if k != self.k[i]:
            return  # a late answer to a re-sent observation
        if self.measuring:
            self.latencies.append(time.perf_counter() - self.sent_at[i])
            self.answers += 1
        if self.running:
            self.send(i)

    def wait_matched(self, nodes_reached: Any, timeout: float) -> bool:
        """Until every robot's topics are matched both
        ways (the nodes say their chunks reach us)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.node.spin_once(0.05)
            if (
                all(p.get_subscription_count() >= 1 for p in self.pubs)
                and all(s.get_publisher_count() >= 1 for s in self.subs)
                and nodes_reached(self.diags)
            ):
                return True
        return False

    def run(self, warmup: float, seconds: float, pids: list[int]) -> tuple[float, float]:
        """Closed loops for warmup + seconds; (measured
        wall seconds, the nodes' CPU seconds in them)."""
        self.running = True
        for i in range(self.n):
            self.send(i)
        t0 = time.perf_counter()
        t_measure = t0 + warmup
        t_end = t_measure + seconds
        while True:
            now = time.perf_counter()
            if not self.measuring and now >= t_measure:
                self.measuring = True
                t_measure = now
                cpu0 = sum(cpu_s(p) for p in pids)
            if now >= t_end:
                break
            self.node.spin_once(0.01)
            for i in range(self.n):  # a lost answer must not stop that robot's loop
                if now - self.sent_at[i] > 2.0:
                    self.resent += 1
                    self.send(i)
        self.running = self.measuring = False
        return time.perf_counter() - t_measure, sum(cpu_s(p) for p in pids) - cpu0

    def settle(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.node.spin_once(0.05)

    def close(self) -> None:
        self.node.shutdown()


def run_config(kind: str, n: int, ckpt: Path, env: dict[str, str], a: argparse.Namespace) -> dict:
    from sim_bridge.tools.rollout import POLICY_MODULE, Child, node_command

    events: queue.Queue = queue.Queue()
    children: list[Child] = []
    base = {'checkpoint': str(ckpt), 'diagnostics_period_s': 0.5}
    if kind.startswith('fleet'):
        cmd = node_command(
            POLICY_MODULE, {**base, 'robots': n, 'seed': 0, 'batching': kind.split()[1]}
        )
        children.append(Child('fleet', cmd, env, events))
    else:
        for i in range(n):
            cmd = node_command(
                POLICY_MODULE,
                {
                    **base,
                    'seed': i,
                    'observation_topic': f'/robot_{i}/laser/observation',
                    'action_topic': f'/robot_{i}/laser/action_chunk',
                },
                ['-r', f'__node:=policy_{i}'],
            )
            children.append(Child(f'policy_{i}', cmd, env, events))
    driver = Driver(n, a.obs_dim)
    t_start = time.monotonic()
    try:
        # every node's chunks must reach the driver before
        # the loops start (else a first answer is lost)
        need = 1 if kind.startswith('fleet') else n

        def reached(d: dict[str, dict[str, str]]) -> bool:
            return sum(int(v.get('action_chunk_subscribers', '0')) >= 1 for v in d.values()) >= need

        if not driver.wait_matched(reached, a.start_timeout):
            dead = [c for c in children if c.poll() is not None]
            tail = list(dead[0].stderr_tail)[-3:] if dead else []
            raise RuntimeError(f'{kind} N={n}: not wired up after {a.start_timeout:g} s; {tail}')
        startup_s = time.monotonic() - t_start
        driver.settle(0.5)
        rss = sum(rss_mib(c.pid) for c in children)
        wall, cpu = driver.run(a.warmup, a.seconds, [c.pid for c in children])
        driver.settle(0.6)  # one more /diagnostics period
        lat = np.asarray(driver.latencies) * 1e3
        row = {
            'config': kind if kind.startswith('fleet') else f'single x {n}',
            'robots': n,
            'processes': len(children),
            'observations_per_s': round(driver.answers / wall, 1),
            'answers': driver.answers,
            'seconds': round(wall, 2),
            'p50_ms': round(float(np.percentile(lat, 50)), 3) if lat.size else None,
            'p99_ms': round(float(np.percentile(lat, 99)), 3) if lat.size else None,
            'node_cpu_per_s': round(cpu / wall, 2),
            'observations_per_cpu_s': round(driver.answers / cpu, 1) if cpu > 0 else None,
            'resent': driver.resent,
            'node_rss_mib': round(rss, 1),
            'startup_s': round(startup_s, 1),
        }
        if kind.startswith('fleet') and driver.diags:
            d = next(iter(driver.diags.values()))
            row['batch_mean'] = round(float(d.get('batch_size_mean', 'nan')), 2)
            row['inference_path'] = d.get('inference_path', '')
        return row
    finally:
        driver.close()
        for c in children:
            c.stop(15)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument(
        '--checkpoint', default=None, help='policy (default: shipped, else a cpu-preset-sized one)'
    )
    ap.add_argument('--robots', type=int, nargs='+', default=[1, 4, 16, 64])
    ap.add_argument(
        '--configs',
        nargs='+',
        default=['fleet exact', 'fleet fast', 'single'],
        help="any of 'fleet exact', 'fleet fast', 'fleet none', 'single'",
    )
    ap.add_argument(
        '--max-single', type=int, default=16, help='largest N run as N single-robot nodes'
    )
    ap.add_argument('--seconds', type=float, default=8.0, help='measured seconds per configuration')
    ap.add_argument('--warmup', type=float, default=2.0)
    ap.add_argument('--start-timeout', type=float, default=300.0)
    ap.add_argument('--domain-id', type=int, default=None)
    a = ap.parse_args()
    from sim_bridge.tools.rollout import loopback_env, private_domain_id

    from bench_pipeline import benchmark_policy

    ckpt, which = benchmark_policy(a.checkpoint)
    spec = (
        json.loads((ckpt / 'policy.json').read_text())['spec']
        if (ckpt / 'policy.json').exists()
        else {}
    )
    a.obs_dim = int(spec.get('obs_dim', 28))
    env = loopback_env(a.domain_id if a.domain_id is not None else private_domain_id())
    # the driver is an in-process node: the same domain, loopback configuration and backend
    for k in ('ROS_DOMAIN_ID', 'CYCLONEDDS_URI', 'ROS_AUTOMATIC_DISCOVERY_RANGE'):
        os.environ[k] = env[k]
    from laser_ros.comm import backend_name

    env['LASER_ROS_BACKEND'] = backend_name()
    res: dict[str, Any] = {
        'benchmark': 'bench_fleet',
        'machine': {
            'platform': platform.platform(),
            'python': platform.python_version(),
            'cpus': os.cpu_count(),
            'load_avg_1m': round(os.getloadavg()[0], 2),
            'backend': backend_name(),
        },
        'policy': {
            'checkpoint': str(ckpt),
            'which': which,
            'obs_dim': a.obs_dim,
            'hidden_dims': spec.get('hidden_dims'),
            'horizon': spec.get('horizon'),
        },
        'driver': 'synthetic observations from this process, closed loop per robot',
        'rows': [],
        'not_run': [],
    }
    print(
        f"bench_fleet: {which} policy, backend {backend_name()}, {os.cpu_count()} CPUs, "
        f"load {res['machine']['load_avg_1m']}; {a.warmup:g} s warm-up + {a.seconds:g} s per row",
        flush=True,
    )
    header = (
        f"{'config':<14}{'N':>4}{'procs':>6}{'obs/s':>9}{'p50 ms':>9}{'p99 ms':>9}"
        f"{'batch':>7}{'CPU/s':>7}{'obs/CPU-s':>10}{'RSS MiB':>9}{'start s':>8}{'resent':>7}"
    )
    print(header, flush=True)
    for n in a.robots:
        for kind in a.configs:
            if kind == 'single' and n > a.max_single:
                why = (
                    f'single x {n}: not run (--max-single {a.max_single}: {n} processes of '
                    f'~300 MiB and '
                    f'seconds of start-up CPU each on this machine)'
                )
                res['not_run'].append(why)
                print(
                    f'{"single x " + str(n):<14}{n:>4}  not run (> --max-single {a.max_single})',
                    flush=True,
                )
                continue
            row = run_config(kind, n, ckpt, env, a)
            res['rows'].append(row)
            print(
                f"{row['config']:<14}{n:>4}{row['processes']:>6}{row['observations_per_s']:>9.1f}"
                f"{row['p50_ms']:>9.2f}{row['p99_ms']:>9.2f}"
                f"{row.get('batch_mean', float('nan')):>7.2f}{row['node_cpu_per_s']:>7.2f}"
                f"{row['observations_per_cpu_s'] or float('nan'):>10.1f}"
                f"{row['node_rss_mib']:>9.0f}{row['startup_s']:>8.1f}{row['resent']:>7}",
                flush=True,
            )
    print(json.dumps(res, indent=2))
    return 0


if __name__ == '__main__':
    sys.exit(main())
