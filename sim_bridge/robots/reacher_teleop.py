"""reacher_teleop: the scripted, noisy teleoperator of sim_bridge/robots/reacher.py as a node that
sees what a person at the arm would: the joint states and the target, and sends torque commands.

    python -m sim_bridge.robots.reacher_teleop --ros-args -p seed:=0

Subscribes ``/reacher/joint_states`` (``sensor_msgs/JointState``), ``/reacher/target``
(``geometry_msgs/PointStamped``) and ``/reacher/episode`` (``std_msgs/String``: a new episode, a
new gain and lapse); publishes one ``/reacher/command`` (``std_msgs/Float64MultiArray``) per joint
state, as the lockstep driver expects. The fingertip comes from the arm's kinematics
(``reacher.fingertip``), as an operator sees it, not from the simulator.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from laser_ros.comm import QOS_DEFAULT, create_node, latched, msg_type
from laser_ros.parameters import declare_parameters, handle_command_line

NODE_NAME = 'reacher_teleop'
PROG = 'reacher_teleop'
PARAMETERS: dict[str, tuple[Any, ...]] = {
    'seed': (
        0,
        int,
        "the operator's own randomness (gains, tremor, lapses)",
        {'read_only': True, 'min': 0},
    ),
}


def main(argv: list[str] | None = None) -> int:
    from sim_bridge.robots.reacher import ArmState, NoisyTeleoperator, fingertip

    argv = sys.argv if argv is None else argv
    handle_command_line(argv, PROG, PARAMETERS, __doc__)
    node = create_node(NODE_NAME, argv=argv, namespace='/reacher')
    try:
        params = declare_parameters(node, PARAMETERS)
        operator = NoisyTeleoperator(int(params['seed']))
        F64 = msg_type('std_msgs/msg/Float64MultiArray')
        pub = node.create_publisher(F64, 'command', QOS_DEFAULT)
        target: list[np.ndarray] = []
        waiting: list[Any] = []  # a state that came before any target: answered when one does

        def on_target(msg: Any) -> None:
            target[:] = [np.array([msg.point.x, msg.point.y])]
            if waiting:
                on_state(waiting.pop())

        def on_state(msg: Any) -> None:
            if not target:
                waiting[:] = [msg]
                return
            q = np.asarray(msg.position, dtype=np.float64)
            s = ArmState(
                q=q,
                dq=np.asarray(msg.velocity, dtype=np.float64),
                target=target[0],
                tip=fingertip(q),
            )
            pub.publish(F64(data=[float(x) for x in operator.command(s)]))

        node.create_subscription('geometry_msgs/msg/PointStamped', 'target', on_target, QOS_DEFAULT)
        node.create_subscription(
            'sensor_msgs/msg/JointState', 'joint_states', on_state, QOS_DEFAULT
        )
        node.create_subscription(
            'std_msgs/msg/String', 'episode', lambda m: operator.start_episode(), latched(100)
        )
        print('READY', flush=True)
        node.spin()
    finally:
        node.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
