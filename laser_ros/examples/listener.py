"""laser-listener: print std_msgs/String from `chatter` (remap it with `-r chatter:=...`).

laser-listener --ros-args -r __ns:=/demo -r chatter:=greetings
laser-listener --help    # every parameter with its type, default and range; starts nothing
"""

from __future__ import annotations

import sys
from typing import Any

from laser_ros.comm import QOS_DEFAULT, create_node, msg_type
from laser_ros.parameters import declare_parameters, handle_command_line

NODE_NAME = 'listener'
PROG = 'laser-listener'
# name -> (default, type, description[, extras]): the policy node's table format
PARAMETERS: dict[str, tuple[Any, ...]] = {
    'count': (0, int, 'stop after this many (0: never)', {'read_only': True, 'min': 0}),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    handle_command_line(argv, PROG, PARAMETERS)  # --help; -p outside --ros-args warns
    String = msg_type('std_msgs/msg/String')
    node = create_node(NODE_NAME, argv=argv)
    try:
        count = declare_parameters(node, PARAMETERS)['count']
        got = 0

        def on_msg(msg) -> None:
            nonlocal got
            got += 1
            node.get_logger().info(f'heard "{msg.data}" on {sub.topic_name}')
            print(msg.data, flush=True)
            if count and got >= count:
                node.request_shutdown()

        sub = node.create_subscription(String, 'chatter', on_msg, QOS_DEFAULT)
        node.spin()
    finally:
        node.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
