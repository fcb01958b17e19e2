"""Node-process test harness shared by the node, pipeline and fault tests: a small policy on disk,
node processes on a private loopback domain with in-process test nodes (``Harness``), a fake
policy node (``FakePolicy``) and message helpers. The fixtures ``harness`` and ``policy_dir`` are
in tests/conftest.py."""

from __future__ import annotations

import os
import queue
import time
import uuid
from pathlib import Path
from typing import Any, Callable

import torch

from laser_ros.comm import QoSProfile, create_node, latched, msg_type
from sim_bridge.tools.rollout import Child, loopback_env, node_command, private_domain_id

# The in-process test nodes inject raw (malformed) samples, which only the DDS backend can send:
# pin this process to it, as tests/comm does, whichever file pytest collects first. The backend is
# chosen once per process, so the harness gives its node processes the one actually selected.
os.environ.setdefault('LASER_ROS_BACKEND', 'dds')

REPO = Path(__file__).resolve().parents[2]


ENV_NAME = 'cube-single-play-singletask-task2-v0'


_DOMAINS = iter(range(1000))


def write_policy(
    directory: Path,
    *,
    obs_dim: int = 28,
    action_dim: int = 5,
    horizon: int = 5,
    hidden: tuple[int, ...] = (32, 32),
    seed: int = 0,
    env: str = ENV_NAME,
) -> Path:
    """A small untrained LASER policy for cube-single (obs 28, action 5, h 5) on disk: weights
    scaled up so its actions vary and saturate, like a real policy's."""
    from laser_train.flows import base_sigma0
    from laser_train.policy import ChunkPolicy, PolicySpec, write_policy_files

    d = horizon * action_dim
    spec = PolicySpec(
        'laser',
        obs_dim,
        action_dim,
        horizon,
        d,
        d**0.5,
        base_sigma0(d, d**0.5),
        10,
        hidden,
        True,
        env=env,
        control_dt=0.05,
    )
    g = torch.Generator().manual_seed(seed)
    pol = ChunkPolicy(spec)
    with torch.no_grad():
        for p in pol.parameters():
            p.copy_(0.3 * torch.randn(p.shape, generator=g))
    write_policy_files(
        directory,
        pol,
        {'agent': 'laser', 'env': env, 'step': 0, 'note': 'untrained test policy'},
    )
    return directory


class Harness:
    """Node processes plus in-process test nodes on a private loopback domain."""

    def __init__(self, domain: int | None = None) -> None:
        # a fresh domain per test: a killed process's participant lingers in discovery. (rclpy
        # reads ROS_DOMAIN_ID once, at init: a process whose test nodes are on rclpy passes the
        # domain it was started with, tests/faults/backend_child.py.)
        self.domain = (
            private_domain_id(os.getpid() + 17 * next(_DOMAINS)) if domain is None else domain
        )
        self.env = loopback_env(self.domain)
        self._saved = {k: os.environ.get(k) for k in ('ROS_DOMAIN_ID', 'CYCLONEDDS_URI')}
        os.environ['ROS_DOMAIN_ID'] = self.env['ROS_DOMAIN_ID']
        os.environ['CYCLONEDDS_URI'] = self.env['CYCLONEDDS_URI']
        from laser_ros.comm import backend_name

        self.env['LASER_ROS_BACKEND'] = (
            backend_name()
        )  # the same backend as this process's test nodes
        self.events: queue.Queue = queue.Queue()
        self.children: list[Child] = []
        self.nodes: list[Any] = []

    def start(self, name: str, module: str, params: dict[str, Any]) -> Child:
        c = Child(name, node_command(module, params), self.env, self.events, cwd=str(REPO))
        c.stderr_tail = __import__('collections').deque(maxlen=2000)
        self.children.append(c)
        return c

    def node(self) -> Any:
        n = create_node(f'test_{uuid.uuid4().hex[:6]}', argv=['test'], handle_signals=False)
        self.nodes.append(n)
        return n

    def spin(self, seconds: float = 0.05) -> None:
        end = time.monotonic() + seconds
        while True:
            for n in self.nodes:
                n.spin_once(0.005)
            if time.monotonic() >= end:
                return

    def until(self, cond: Callable[[], Any], timeout: float, what: str) -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            v = cond()
            if v:
                return v
            self.spin(0.02)
        raise AssertionError(f'timed out ({timeout} s) waiting for {what}\n' + self.dump())

    def dump(self) -> str:
        out = []
        for c in self.children:
            out.append(f'--- {c.name} (rc {c.poll()}) stdout:\n' + '\n'.join(c.stdout_lines[-20:]))
            out.append(f'--- {c.name} stderr:\n' + '\n'.join(list(c.stderr_tail)[-30:]))
        return '\n'.join(out)

    def wait_exit(self, c: Child, timeout: float) -> int:
        self.until(lambda: c.poll() is not None, timeout, f'{c.name} to exit')
        time.sleep(0.1)  # let the pump threads drain
        return c.poll()

    def close(self) -> None:
        for c in self.children:
            c.kill()
        for n in self.nodes:
            n.shutdown()
        for k, v in self._saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def ns(t: Any) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def time_msg(stamp_ns: int) -> Any:
    return msg_type('builtin_interfaces/msg/Time')(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)


def diag_values(msg: Any, name: str) -> dict[str, str] | None:
    for st in msg.status:
        if st.name == name:
            return {kv.key: kv.value for kv in st.values} | {
                '_level': st.level[0],
                '_message': st.message,
            }
    return None


def not_info(stderr_lines) -> list[str]:
    return [ln for ln in stderr_lines if not ln.startswith('[INFO]')]


class FakePolicy:
    """The test node's side of the bridge: records observations and steps, answers on demand."""

    def __init__(self, h: Harness) -> None:
        self.h = h
        n = self.node = h.node()
        self.JT = msg_type('trajectory_msgs/msg/JointTrajectory')
        self.Pt = msg_type('trajectory_msgs/msg/JointTrajectoryPoint')
        self.obs: list[Any] = []
        self.steps: list[dict[str, str]] = []
        self.episodes: list[dict[str, str]] = []
        self.diags: list[dict[str, str]] = []
        self.pub = n.create_publisher(self.JT, '/laser/action_chunk', QoSProfile(depth=10))
        n.create_subscription(
            'sensor_msgs/msg/JointState',
            '/laser/observation',
            self.obs.append,
            QoSProfile(depth=100),
        )
        n.create_subscription(
            'diagnostic_msgs/msg/DiagnosticArray',
            '/sim/step',
            lambda m: self.steps.append(diag_values(m, 'sim_bridge/step')),
            QoSProfile(depth=1000),
        )
        n.create_subscription(
            'diagnostic_msgs/msg/DiagnosticArray',
            '/sim/episode',
            lambda m: self.episodes.append(diag_values(m, 'sim_bridge/episode')),
            latched(100),
        )
        n.create_subscription(
            'diagnostic_msgs/msg/DiagnosticArray',
            '/diagnostics',
            lambda m: self.diags.append(diag_values(m, 'sim_bridge_node')),
            QoSProfile(depth=100),
        )

    def send(self, stamp_ns: int, points, frame: str = '') -> None:
        m = self.JT(
            joint_names=[f'a{i}' for i in range(5)],
            points=[self.Pt(positions=list(map(float, p))) for p in points],
        )
        m.header.stamp = time_msg(stamp_ns)
        m.header.frame_id = frame
        self.pub.publish(m)

    def next_obs(self, k: int, timeout: float = 10.0) -> Any:
        return self.h.until(lambda: len(self.obs) > k and self.obs[k], timeout, f'observation {k}')
