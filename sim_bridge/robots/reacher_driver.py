"""reacher_driver: the Reacher arm (sim_bridge/robots/reacher.py) behind standard ROS 2 messages,
as a user's robot driver would put it; nothing in it is specific to this project.

    python -m sim_bridge.robots.reacher_driver --ros-args -p episodes:=300 -p seed:=1000

Publishes (namespace ``/reacher``, remappable):

* ``joint_states`` (``sensor_msgs/JointState``): ``position`` the two joint angles (rad),
  ``velocity`` their rates (rad/s);
* ``target`` (``geometry_msgs/PointStamped``): the point to reach (m, the arm's base frame);
* ``episode`` (``std_msgs/String``): ``episode K seed S`` when an episode starts;
* ``success`` (``std_msgs/Bool``): at an episode's end, whether the fingertip is within 2 cm of
  the target (``reacher.SUCCESS_RADIUS``).

Subscribes ``command`` (``std_msgs/Float64MultiArray``): two joint torques in [-1, 1]. The arm is
driven in lockstep: each command is one control step of 20 ms, after which the new state goes
out; after 50 steps the episode ends and, ``reset_pause_s`` later (the arm being reset), the next
starts with the next seed. A command of the wrong
size or not finite is refused (one throttled warning, counted) and the arm holds. After
``episodes`` episodes the driver prints ``SUMMARY {json}`` and exits 0.
"""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np

from laser_ros.comm import QOS_DEFAULT, create_node, latched, msg_type
from laser_ros.parameters import declare_parameters, handle_command_line

NODE_NAME = 'reacher_driver'
PROG = 'reacher_driver'
PARAMETERS: dict[str, tuple[Any, ...]] = {
    'episodes': (10, int, 'episodes to run, then exit', {'read_only': True, 'min': 1}),
    'seed': (0, int, "the first episode's seed (then +1 each)", {'read_only': True, 'min': 0}),
    'reset_pause_s': (
        0.3,
        float,
        'pause between two episodes (the arm being reset): a gap in the commands that '
        '`laser-data from-bags --episode-gap` splits the recording at',
        {'read_only': True, 'min': 0.0, 'max': 60.0},
    ),
    'wait_for_subscribers': (
        1,
        int,
        'readers of the joint states and the target (a commander, a recorder) to wait for '
        'before the first episode',
        {'read_only': True, 'min': 0, 'max': 100},
    ),
    'wait_for_commander_s': (
        60.0,
        float,
        'how long to wait for a command subscriber before the first episode',
        {'read_only': True, 'min': 0.0, 'max': 3600.0},
    ),
}


class ReacherDriver:
    """The node's state: the arm, the publishers, the episode bookkeeping."""

    def __init__(self, node: Any, params: dict[str, Any]) -> None:
        from sim_bridge.robots.reacher import SUCCESS_RADIUS, ReacherArm

        self.node, self.p = node, params
        self.radius = SUCCESS_RADIUS
        self.arm = ReacherArm()
        self.JointState = msg_type('sensor_msgs/msg/JointState')
        self.Point = msg_type('geometry_msgs/msg/PointStamped')
        self.String = msg_type('std_msgs/msg/String')
        self.Bool = msg_type('std_msgs/msg/Bool')
        self.js_pub = node.create_publisher(self.JointState, 'joint_states', QOS_DEFAULT)
        self.target_pub = node.create_publisher(self.Point, 'target', QOS_DEFAULT)
        self.episode_pub = node.create_publisher(self.String, 'episode', latched(100))
        self.success_pub = node.create_publisher(self.Bool, 'success', latched(100))
        node.create_subscription(
            'std_msgs/msg/Float64MultiArray', 'command', self.on_command, QOS_DEFAULT
        )
        self.episode = -1
        self.results: list[dict[str, Any]] = []
        self.refused = 0
        self.state = None
        self.next_start: float | None = None  # monotonic time the next episode starts at
        node.create_timer(0.01, self.on_tick)

    def on_tick(self) -> None:
        import time

        if self.next_start is not None and time.monotonic() >= self.next_start:
            self.next_start = None
            self.start_episode()

    def start_episode(self) -> None:
        self.episode += 1
        seed = int(self.p['seed']) + self.episode
        self.state = self.arm.reset(seed)
        self.episode_pub.publish(self.String(data=f'episode {self.episode} seed {seed}'))
        self.publish_state()

    def publish_state(self) -> None:
        s = self.state
        stamp = self.node.now_msg()
        js = self.JointState(
            name=['shoulder', 'elbow'],
            position=[float(x) for x in s.q],
            velocity=[float(x) for x in s.dq],
            effort=[],
        )
        js.header.stamp = stamp
        pt = self.Point()
        pt.header.stamp = stamp
        pt.point.x, pt.point.y = float(s.target[0]), float(s.target[1])
        self.target_pub.publish(pt)  # the target first: a commander has it when the state comes
        self.js_pub.publish(js)

    def on_command(self, msg: Any) -> None:
        if self.state is None:
            return
        a = np.asarray(msg.data, dtype=np.float64)
        if a.shape != (2,) or not np.isfinite(a).all():
            self.refused += 1
            self.node.get_logger().warning(
                f'refused a command of {a.size} values (2 finite torques expected); holding',
                throttle_duration_sec=1.0,
            )
            a = np.zeros(2)
        self.state = self.arm.step(a)
        if not self.arm.done:
            self.publish_state()
            return
        ok = self.state.distance < self.radius
        self.success_pub.publish(self.Bool(data=bool(ok)))
        self.results.append(
            {
                'episode': self.episode,
                'success': bool(ok),
                'distance': round(self.state.distance, 4),
            }
        )
        if len(self.results) >= int(self.p['episodes']):
            n = len(self.results)
            k = sum(r['success'] for r in self.results)
            print(
                'SUMMARY '
                + json.dumps(
                    {
                        'episodes': n,
                        'successes': k,
                        'success_rate': k / n,
                        'refused_commands': self.refused,
                        'per_episode': self.results,
                    }
                ),
                flush=True,
            )
            self.node.request_shutdown()
            return
        import time

        self.state = None  # commands during the reset are not steps
        self.next_start = time.monotonic() + float(self.p['reset_pause_s'])


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    handle_command_line(argv, PROG, PARAMETERS, __doc__)
    node = create_node(NODE_NAME, argv=argv, namespace='/reacher')
    try:
        params = declare_parameters(node, PARAMETERS)
        driver = ReacherDriver(node, params)
        print('READY', flush=True)
        import time

        end = time.monotonic() + float(params['wait_for_commander_s'])
        # the first state goes out once someone listens for it and can answer
        while node.ok() and time.monotonic() < end:
            if min(
                driver.js_pub.get_subscription_count(),
                driver.target_pub.get_subscription_count(),
            ) >= int(params['wait_for_subscribers']):
                break
            node.spin_once(0.05)
        driver.start_episode()
        node.spin()
    finally:
        node.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
