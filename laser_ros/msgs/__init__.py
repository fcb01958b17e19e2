"""ROS 2 message types for laser_ros, defined once in `definitions.py`.

    from laser_ros.msgs import get_class, serialize, deserialize, msgdef, rihs01
    JointState = get_class('sensor_msgs/msg/JointState')
    m = JointState(position=[0.1, 0.2])
    data = serialize(m)                     # CDR with the 4-byte header (what rosbag2 stores)
    m2 = deserialize(data, 'sensor_msgs/msg/JointState')

Node code should not use this module directly: it gets its classes from
`laser_ros.comm.msg_type(...)`, which returns rclpy's classes on the rclpy backend. The
functions here (serialize/deserialize/msgdef/rihs01) work on either backend's messages.
"""

from ._runtime import (
    CDR_LE_HEADER,
    DeserializationError,
    FieldType,
    MessageBase,
    MsgSpec,
    SerializationError,
    UnknownTypeError,
    dds_type_name,
    dependencies,
    deserialize,
    get_class,
    get_spec,
    known_types,
    msgdef,
    normalize_type_name,
    parse_msg,
    rihs01,
    serialize,
    short_type_name,
    type_name_of,
)
from .definitions import MSG_DEFINITIONS

__all__ = [
    'CDR_LE_HEADER',
    'DeserializationError',
    'FieldType',
    'MSG_DEFINITIONS',
    'MessageBase',
    'MsgSpec',
    'SerializationError',
    'UnknownTypeError',
    'dds_type_name',
    'dependencies',
    'deserialize',
    'get_class',
    'get_spec',
    'known_types',
    'msgdef',
    'normalize_type_name',
    'parse_msg',
    'rihs01',
    'serialize',
    'short_type_name',
    'type_name_of',
]
