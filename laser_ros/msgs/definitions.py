"""The ROS 2 message definitions the project uses, defined once, as `.msg` text.

Every type is copied from ROS 2 Jazzy (common_interfaces, rcl_interfaces' builtin_interfaces
and rosgraph_msgs, rmw_dds_common), with comments removed. Nested types are written with their
package (`pkg/Type`). These texts are parsed by rosbags (`get_types_from_msg`) into its ROS2_JAZZY
typestore (`_store`), which refuses one that differs from Jazzy's and adds one Jazzy lacks; the
Python message classes, the CDR codec, the `.msg` schema text recorded into MCAP, the RIHS01 type
hash, the DDS type names and the cyclonedds type objects all come from that store. Only these
types are offered (`known_types()`).

To add a type: add its text here (and that of every type it uses), then run the tests.
"""

MSG_DEFINITIONS: dict[str, str] = {
    # builtin_interfaces
    'builtin_interfaces/msg/Time': """
int32 sec
uint32 nanosec
""",
    'builtin_interfaces/msg/Duration': """
int32 sec
uint32 nanosec
""",
    # std_msgs
    'std_msgs/msg/Header': """
builtin_interfaces/Time stamp
string frame_id
""",
    'std_msgs/msg/String': """
string data
""",
    'std_msgs/msg/Bool': """
bool data
""",
    'std_msgs/msg/Int32': """
int32 data
""",
    'std_msgs/msg/Int64': """
int64 data
""",
    'std_msgs/msg/Float32': """
float32 data
""",
    'std_msgs/msg/Float64': """
float64 data
""",
    'std_msgs/msg/MultiArrayDimension': """
string label
uint32 size
uint32 stride
""",
    'std_msgs/msg/MultiArrayLayout': """
std_msgs/MultiArrayDimension[] dim
uint32 data_offset
""",
    'std_msgs/msg/Float32MultiArray': """
std_msgs/MultiArrayLayout layout
float32[] data
""",
    'std_msgs/msg/Float64MultiArray': """
std_msgs/MultiArrayLayout layout
float64[] data
""",
    # sensor_msgs
    'sensor_msgs/msg/JointState': """
std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
""",
    'sensor_msgs/msg/CompressedImage': """
std_msgs/Header header
string format
uint8[] data
""",
    # trajectory_msgs
    'trajectory_msgs/msg/JointTrajectoryPoint': """
float64[] positions
float64[] velocities
float64[] accelerations
float64[] effort
builtin_interfaces/Duration time_from_start
""",
    'trajectory_msgs/msg/JointTrajectory': """
std_msgs/Header header
string[] joint_names
trajectory_msgs/JointTrajectoryPoint[] points
""",
    # geometry_msgs
    'geometry_msgs/msg/Point': """
float64 x
float64 y
float64 z
""",
    'geometry_msgs/msg/PointStamped': """
std_msgs/Header header
geometry_msgs/Point point
""",
    # a robot's velocity command (laser_robot_adapter on the fallback backend)
    'geometry_msgs/msg/Vector3': """
float64 x
float64 y
float64 z
""",
    'geometry_msgs/msg/Twist': """
geometry_msgs/Vector3 linear
geometry_msgs/Vector3 angular
""",
    # diagnostic_msgs
    'diagnostic_msgs/msg/KeyValue': """
string key
string value
""",
    'diagnostic_msgs/msg/DiagnosticStatus': """
byte OK=0
byte WARN=1
byte ERROR=2
byte STALE=3
byte level
string name
string message
string hardware_id
diagnostic_msgs/KeyValue[] values
""",
    'diagnostic_msgs/msg/DiagnosticArray': """
std_msgs/Header header
diagnostic_msgs/DiagnosticStatus[] status
""",
    # rosgraph_msgs
    'rosgraph_msgs/msg/Clock': """
builtin_interfaces/Time clock
""",
    # rmw_dds_common (internal: ros_discovery_info, so `ros2 node list` sees our nodes)
    'rmw_dds_common/msg/Gid': """
char[16] data
""",
    'rmw_dds_common/msg/NodeEntitiesInfo': """
string<=256 node_namespace
string<=256 node_name
rmw_dds_common/Gid[] reader_gid_seq
rmw_dds_common/Gid[] writer_gid_seq
""",
    'rmw_dds_common/msg/ParticipantEntitiesInfo': """
rmw_dds_common/Gid gid
rmw_dds_common/NodeEntitiesInfo[] node_entities_info_seq
""",
}
