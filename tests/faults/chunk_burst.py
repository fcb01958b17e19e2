"""A stand-in publisher of ``/laser/action_chunk`` for tests/faults: sends N chunks on the topic
contract's QoS (laser_ros.topics) the moment its publisher exists, before any reader can have
discovered it (as a restarted policy node answering a waiting bridge does), then stays up until
SIGINT so its transient-local history stays offered.

    python tests/faults/chunk_burst.py COUNT FIRST_STAMP_S
stdout: ``PUBLISHED <count>``; then ``ACKED <n>`` each time the number of matched readers
changes to n and all of them have acknowledged every chunk (a late reader: its history).
"""

from __future__ import annotations

import os
import sys

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), '..', '..')))

from laser_ros import topics
from laser_ros.comm import create_node, msg_type


def main() -> None:
    count, first = int(sys.argv[1]), int(sys.argv[2])
    node = create_node('chunk_burst', argv=['chunk_burst'])
    JointTrajectory = msg_type('trajectory_msgs/msg/JointTrajectory')
    Point = msg_type('trajectory_msgs/msg/JointTrajectoryPoint')
    pub = node.create_publisher(
        JointTrajectory, topics.ACTION_CHUNK, topics.TOPICS[topics.ACTION_CHUNK].qos
    )
    for i in range(count):
        m = JointTrajectory(
            joint_names=['a0', 'a1'],
            points=[Point(positions=[0.1 * j, -0.1 * j]) for j in range(5)],
        )
        m.header.stamp.sec = first + i
        m.header.frame_id = str(i)
        pub.publish(m)
    print('PUBLISHED', count, flush=True)
    readers = [0]

    def watch() -> None:
        n = pub.get_subscription_count()
        if n != readers[0] and pub.wait_for_acks(10.0):
            readers[0] = n
            print('ACKED', n, flush=True)

    node.create_timer(0.05, watch)
    node.spin()
    node.shutdown()


if __name__ == '__main__':
    main()
