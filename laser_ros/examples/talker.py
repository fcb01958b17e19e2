"""laser-talker: publish std_msgs/String on `chatter` (remap it with `-r chatter:=...`).

laser-talker --ros-args -r __ns:=/demo -r chatter:=greetings -p rate_hz:=5.0
laser-talker --help    # every parameter with its type, default and range; starts nothing
"""

from __future__ import annotations

import sys
from typing import Any

from laser_ros.comm import QOS_DEFAULT, create_node, msg_type
from laser_ros.parameters import declare_parameters, handle_command_line

NODE_NAME = 'talker'
PROG = 'laser-talker'
# name -> (default, type, description[, extras]): the policy node's table format
PARAMETERS: dict[str, tuple[Any, ...]] = {
    'rate_hz': (2.0, float, 'messages per second', {'read_only': True, 'min': 1e-3}),
    'text': ('hello', str, 'message prefix (live: `ros2 param set`)'),
    'count': (0, int, 'stop after this many (0: never)', {'read_only': True, 'min': 0}),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    handle_command_line(argv, PROG, PARAMETERS)  # --help; -p outside --ros-args warns
    String = msg_type('std_msgs/msg/String')
    node = create_node(NODE_NAME, argv=argv)
    try:
        params = declare_parameters(node, PARAMETERS)
        text, count = params['text'], params['count']

        def set_text(value: str) -> None:  # a live parameter: the next message uses it
            nonlocal text
            text = value

        node.on_parameter_change('text', set_text)
        pub = node.create_publisher(String, 'chatter', QOS_DEFAULT)
        sent = 0

        def tick() -> None:
            nonlocal sent
            pub.publish(String(data=f'{text} {sent}'))
            node.get_logger().info(f'published "{text} {sent}" on {pub.topic_name}')
            sent += 1
            if count and sent >= count:
                node.request_shutdown()

        node.create_timer(1.0 / params['rate_hz'], tick)
        node.spin()
    finally:
        node.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
