"""laser-listener: print std_msgs/String from `chatter` (remap it with `-r chatter:=...`).

laser-listener --ros-args -r __ns:=/demo -r chatter:=greetings
"""

from __future__ import annotations

import sys

from laser_ros.comm import QOS_DEFAULT, create_node, msg_type


def main(argv: list[str] | None = None) -> int:
    String = msg_type('std_msgs/msg/String')
    node = create_node('listener', argv=sys.argv if argv is None else argv)
    count = node.declare_parameter('count', 0, int, 'stop after this many (0: never)')
    got = 0

    def on_msg(msg) -> None:  # noqa: ANN001
        nonlocal got
        got += 1
        node.get_logger().info(f'heard "{msg.data}" on {sub.topic_name}')
        print(msg.data, flush=True)
        if count and got >= count:
            node.request_shutdown()

    sub = node.create_subscription(String, 'chatter', on_msg, QOS_DEFAULT)
    try:
        node.spin()
    finally:
        node.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
