"""A plain rclpy client of a node process, for the live-parameter, lifecycle and fault tests: each
scenario runs in a child process on the rclpy backend (``run_scenario``), drives the node through
``Client`` and returns what it saw."""

from __future__ import annotations

import os
import queue
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from faults.backend_child import rclpy_usable, run_on_backend

REPO = Path(__file__).resolve().parents[2]


_DOMAINS = iter(range(20, 99))


def run_scenario(module: str, function: str, **args: Any) -> dict[str, Any]:
    """``module.function(**args)`` in a child process on the rclpy backend, on its own domain."""
    ok, why = rclpy_usable()
    if not ok:
        pytest.skip(f'needs a ROS 2 Jazzy rclpy that initialises; here: {why}')
    return run_on_backend(
        'rclpy',
        module,
        function,
        args,
        domain=1 + (os.getpid() * 7 + next(_DOMAINS)) % 99,
        timeout=400,
    )


class Client:
    """A plain rclpy node that talks to one ``laser_policy_node`` process: observations out,
    chunks and /diagnostics in, parameter and lifecycle services called synchronously."""

    NODE = '/laser_policy_node'

    def __init__(self, policy_params: dict[str, Any]) -> None:
        import rclpy
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

        from laser_ros.comm import rclpy_backend
        from sim_bridge.tools.rollout import (
            POLICY_MODULE,
            Child,
            loopback_env,
            node_command,
        )

        ok, why = rclpy_backend.probe()  # rclpy.init, as every node here does
        assert ok, why
        self.rclpy = rclpy
        self.events: queue.Queue = queue.Queue()
        env = loopback_env(int(os.environ['ROS_DOMAIN_ID']))
        env['LASER_ROS_BACKEND'] = 'rclpy'
        self.child = Child(
            'policy', node_command(POLICY_MODULE, policy_params), env, self.events, cwd=str(REPO)
        )
        self.node = rclpy.create_node(f'client_{os.getpid()}')
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        self.JointState = JointState
        self.chunks: dict[int, list[np.ndarray]] = {}
        self.diag: dict[str, str] | None = None
        self.obs_pub = self.node.create_publisher(JointState, '/laser/observation', 10)
        self.node.create_subscription(
            JointTrajectory,
            '/laser/action_chunk',
            self._on_chunk,
            QoSProfile(
                depth=100,
                reliability=ReliabilityPolicy.RELIABLE,
                durability=DurabilityPolicy.VOLATILE,
            ),
        )
        self.node.create_subscription(DiagnosticArray, '/diagnostics', self._on_diag, 10)

    def _on_chunk(self, msg: Any) -> None:
        stamp = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
        self.chunks.setdefault(stamp, []).append(np.array([p.positions for p in msg.points]))

    def _on_diag(self, msg: Any) -> None:
        for st in msg.status:
            if st.name == 'laser_policy_node':
                self.diag = {kv.key: kv.value for kv in st.values} | {'_message': st.message}

    def spin(self, seconds: float = 0.02) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.rclpy.spin_once(self.node, timeout_sec=0.005)

    def until(self, cond: Any, timeout: float, what: str) -> Any:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            v = cond()
            if v:
                return v
            if self.child.poll() is not None:
                break
            self.spin(0.02)
        raise AssertionError(
            f'no {what} in {timeout} s (node rc {self.child.poll()}):\n'
            + '\n'.join(list(self.child.stderr_tail)[-30:])
        )

    def ready(self) -> None:
        self.until(lambda: 'READY' in self.child.stdout_lines, 120, 'READY')
        self.until(lambda: self.obs_pub.get_subscription_count() > 0, 60, 'observation reader')

    def observe(self, stamp_ns: int, x: np.ndarray) -> None:
        msg = self.JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 10**9)
        msg.header.frame_id = f'0:{stamp_ns}'
        msg.position = [float(v) for v in x]
        self.obs_pub.publish(msg)

    def ask(self, stamp_ns: int, x: np.ndarray, timeout: float = 30.0) -> np.ndarray:
        """One observation, its chunk (lockstep)."""
        self.observe(stamp_ns, x)
        return self.until(lambda: self.chunks.get(stamp_ns), timeout, f'chunk {stamp_ns}')[0]

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 120.0) -> Any:
        client = self.node.create_client(srv_type, name)
        self.until(lambda: client.service_is_ready(), 60, f'service {name}')
        future = client.call_async(request)
        self.until(future.done, timeout, f'answer of {name}')
        self.node.destroy_client(client)
        return future.result()

    def set_async(self, **values: Any) -> Any:
        """SetParameters on the node; returns the future (results: ``[SetParametersResult]``)."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        client = self.node.create_client(SetParameters, f'{self.NODE}/set_parameters')
        self.until(lambda: client.service_is_ready(), 60, 'set_parameters service')
        req = SetParameters.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        )
        return client.call_async(req)

    def set(self, **values: Any) -> list[tuple[bool, str]]:
        future = self.set_async(**values)
        self.until(future.done, 180, 'set_parameters answer')
        return [(r.successful, r.reason) for r in future.result().results]

    def describe(self, *names: str) -> dict[str, Any]:
        from rcl_interfaces.srv import DescribeParameters

        r = self.call(
            DescribeParameters,
            f'{self.NODE}/describe_parameters',
            DescribeParameters.Request(names=list(names)),
        )
        return {d.name: d for d in r.descriptors}

    def get(self, name: str) -> Any:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        r = self.call(
            GetParameters, f'{self.NODE}/get_parameters', GetParameters.Request(names=[name])
        )
        return parameter_value_to_python(r.values[0])

    def fresh_diag(self, cond: Any, what: str) -> dict[str, str]:
        self.diag = None
        return self.until(lambda: self.diag if self.diag and cond(self.diag) else None, 30, what)

    def close(self) -> None:
        self.child.kill()
        self.node.destroy_node()


def policy_chunk(policy_dir: str, x: np.ndarray) -> np.ndarray:
    """The deterministic chunk (w = 0) of the policy in ``policy_dir`` for observation ``x``."""
    import torch

    from laser_train.policy import load_policy

    policy, _ = load_policy(policy_dir)
    with torch.no_grad():
        a, _ = policy.act(torch.as_tensor(x, dtype=torch.float32)[None], True, None)
    return a[0].double().numpy()


def observation(k: int, obs_dim: int = 28) -> np.ndarray:
    return np.random.default_rng(k).normal(size=obs_dim)
