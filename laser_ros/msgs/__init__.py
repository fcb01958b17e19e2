"""ROS 2 message types for laser_ros: defined once in `definitions.py`, run by rosbags' typestore.

    from laser_ros.msgs import get_class, serialize, deserialize, msgdef, rihs01
    JointState = get_class('sensor_msgs/msg/JointState')
    m = JointState(position=[0.1, 0.2])   # any subset of fields; the rest default
    data = serialize(m)                     # CDR with the 4-byte header (what rosbag2 stores)
    m2 = deserialize(data, 'sensor_msgs/msg/JointState')

rosbags (a dependency already, for the bags) supplies the .msg parser, the CDR codec, the schema
text and the RIHS01 hash, and checks our definitions against ROS 2 Jazzy's (`_store`); this
package adds classes that build defaulted messages the way node code does (`_classes`), one-line
errors, and the DDS type names. Numeric arrays are numpy arrays of the field's dtype, `byte`
fields 1-byte bytes as in rclpy.

Node code should not use this module directly: it gets its classes from
`laser_ros.comm.msg_type(...)`, which returns rclpy's classes on the rclpy backend.
`serialize` also takes rclpy's (or rosbags') messages; msgdef and rihs01 hold for either backend.
"""

from ._classes import MessageBase
from ._names import (
    DeserializationError,
    FieldType,
    MsgSpec,
    SerializationError,
    UnknownTypeError,
    dds_type_name,
    normalize_type_name,
    type_name_of,
)
from ._store import deserialize, get_class, get_spec, known_types, msgdef, rihs01, serialize
from .definitions import MSG_DEFINITIONS

__all__ = [
    'DeserializationError',
    'FieldType',
    'MSG_DEFINITIONS',
    'MessageBase',
    'MsgSpec',
    'SerializationError',
    'UnknownTypeError',
    'dds_type_name',
    'deserialize',
    'get_class',
    'get_spec',
    'known_types',
    'msgdef',
    'normalize_type_name',
    'rihs01',
    'serialize',
    'type_name_of',
]
