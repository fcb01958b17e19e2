"""Every message type: our CDR bytes == rosbags' ROS2_JAZZY serialisation (and cyclonedds'),
our .msg schema text == rosbags' generate_msgdef, our RIHS01 hash == rosbags' hash_rihs01."""

from __future__ import annotations

import array
import random
import struct

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from laser_ros import msgs
from laser_ros.msgs import DeserializationError, FieldType, get_class, get_spec, known_types

TS = get_typestore(Stores.ROS2_JAZZY)
TYPES = known_types()
NEEDED = [  # what the project's topic contract and ros_discovery_info use
    'builtin_interfaces/msg/Time',
    'builtin_interfaces/msg/Duration',
    'std_msgs/msg/Header',
    'std_msgs/msg/String',
    'std_msgs/msg/Float32MultiArray',
    'std_msgs/msg/MultiArrayLayout',
    'std_msgs/msg/MultiArrayDimension',
    'std_msgs/msg/Float64MultiArray',
    'sensor_msgs/msg/JointState',
    'sensor_msgs/msg/CompressedImage',
    'trajectory_msgs/msg/JointTrajectory',
    'trajectory_msgs/msg/JointTrajectoryPoint',
    'geometry_msgs/msg/Point',
    'geometry_msgs/msg/PointStamped',
    'diagnostic_msgs/msg/DiagnosticArray',
    'diagnostic_msgs/msg/DiagnosticStatus',
    'diagnostic_msgs/msg/KeyValue',
    'rosgraph_msgs/msg/Clock',
    'rmw_dds_common/msg/ParticipantEntitiesInfo',
    'rmw_dds_common/msg/Gid',
    'rmw_dds_common/msg/NodeEntitiesInfo',
]
_INT_RANGE = {
    'int8': (-128, 127),
    'uint8': (0, 255),
    'char': (0, 255),
    'int16': (-(2**15), 2**15 - 1),
    'uint16': (0, 2**16 - 1),
    'int32': (-(2**31), 2**31 - 1),
    'uint32': (0, 2**32 - 1),
    'int64': (-(2**63), 2**63 - 1),
    'uint64': (0, 2**64 - 1),
}


def _scalar(ft: FieldType, rng: random.Random):  # noqa: ANN202
    if ft.is_string:
        n = rng.randint(0, min(ft.string_bound or 9, 9))
        return ''.join(rng.choice('abcé_xyz09') for _ in range(n))
    if ft.base == 'bool':
        return rng.random() < 0.5
    if ft.base == 'byte':
        return bytes([rng.randint(0, 255)])
    if ft.base.startswith('float'):
        v = rng.uniform(-1e3, 1e3)
        return struct.unpack('<f', struct.pack('<f', v))[0] if ft.base == 'float32' else v
    lo, hi = _INT_RANGE[ft.base]
    return rng.randint(lo, hi)


def sample(type_name: str, rng: random.Random, depth: int = 0):  # noqa: ANN201
    """A populated instance of our class (sequences of varied length, incl. empty)."""
    cls = get_class(type_name)
    kw = {}
    for fname, ft in get_spec(type_name).fields:
        el = FieldType(ft.base, ft.string_bound)
        if ft.array is None:
            kw[fname] = sample(ft.base, rng, depth + 1) if ft.is_message else _scalar(ft, rng)
            continue
        n = ft.size if ft.array == 'fixed' else rng.choice([0, 1, 2, 3, 5])
        if ft.is_message:
            kw[fname] = [sample(ft.base, rng, depth + 1) for _ in range(n if depth < 3 else 0)]
        else:
            kw[fname] = [_scalar(el, rng) for _ in range(n)]
    return cls(**kw)


def to_rosbags(msg, type_name: str):  # noqa: ANN001, ANN201
    """The same message as a rosbags object."""
    cls = TS.types[type_name]
    kw = {}
    for fname, ft in get_spec(type_name).fields:
        v = getattr(msg, fname)
        if ft.is_message:
            kw[fname] = [to_rosbags(x, ft.base) for x in v] if ft.array else to_rosbags(v, ft.base)
        elif ft.array and ft.is_primitive and ft.base not in ('bool', 'byte'):
            kw[fname] = np.array(list(v), dtype=msgs._runtime.PRIMITIVES[ft.base][3])
        elif ft.array and ft.base == 'bool':
            kw[fname] = np.array(list(v), dtype=bool)
        elif ft.array and ft.base == 'byte':
            kw[fname] = np.frombuffer(b''.join(v), dtype=np.uint8)
        elif ft.base == 'byte':  # rosbags keeps byte as a signed int
            kw[fname] = v[0] - 256 if v[0] > 127 else v[0]
        else:
            kw[fname] = list(v) if ft.array else v
    return cls(**kw)


def to_idl(msg, type_name: str):  # noqa: ANN001, ANN201
    from laser_ros.comm._dds_types import idl_type

    kw = {}
    for fname, ft in get_spec(type_name).fields:
        v = getattr(msg, fname)
        if ft.is_message:
            kw[fname] = [to_idl(x, ft.base) for x in v] if ft.array else to_idl(v, ft.base)
        elif ft.base == 'byte':
            kw[fname] = [b[0] for b in v] if ft.array else v[0]
        else:
            kw[fname] = list(v) if ft.array else v
    return idl_type(type_name)(**kw)


def test_every_needed_type_is_defined():
    assert set(NEEDED) <= set(TYPES)


@pytest.mark.parametrize('type_name', TYPES)
def test_cdr_bytes_equal_rosbags_and_cyclonedds(type_name):
    rng = random.Random(type_name)
    for _ in range(6):
        m = sample(type_name, rng)
        ours = msgs.serialize(m)
        ref = TS.serialize_cdr(to_rosbags(m, type_name), type_name).tobytes()
        assert ours == ref
        cdds = to_idl(m, type_name).serialize(use_version_2=False)
        assert ours == cdds
        assert msgs.deserialize(ours, type_name) == m
        # rosbags reads our bytes back to the same thing
        back = TS.deserialize_cdr(ours, type_name)
        assert TS.serialize_cdr(back, type_name).tobytes() == ours
        # trailing writer padding (to a multiple of 4) is accepted
        assert msgs.deserialize(ours + b'\x00' * (-len(ours) % 4), type_name) == m


@pytest.mark.parametrize('type_name', TYPES)
def test_default_message_bytes_equal_rosbags(type_name):
    m = get_class(type_name)()
    ref = TS.serialize_cdr(to_rosbags(m, type_name), type_name).tobytes()
    assert msgs.serialize(m) == ref


@pytest.mark.parametrize('type_name', TYPES)
def test_msgdef_and_hash_equal_rosbags(type_name):
    assert msgs.msgdef(type_name) == TS.generate_msgdef(type_name, ros_version=2)[0]
    assert msgs.rihs01(type_name) == TS.hash_rihs01(type_name)


@pytest.mark.parametrize('type_name', TYPES)
def test_big_endian_input_decodes(type_name):
    rng = random.Random('be' + type_name)
    m = sample(type_name, rng)
    be = TS.serialize_cdr(to_rosbags(m, type_name), type_name, little_endian=False).tobytes()
    assert be[:4] == b'\x00\x00\x00\x00'
    assert msgs.deserialize(be, type_name) == m


@pytest.mark.parametrize('type_name', TYPES)
def test_every_truncation_raises_deserialization_error(type_name):
    m = sample(type_name, random.Random('t' + type_name))
    data = msgs.serialize(m)
    for n in range(len(data)):
        try:
            msgs.deserialize(data[:n], type_name)
        except DeserializationError:
            continue
        # a prefix can itself be a valid message only if it ends on a field boundary
        # that leaves nothing else to read -- never for these types except at full length
        pytest.fail(f'{type_name}: {n}/{len(data)} bytes decoded without error')


def test_garbage_raises_only_deserialization_error():
    rng = random.Random(7)
    for type_name in TYPES:
        for _ in range(30):
            junk = b'\x00\x01\x00\x00' + bytes(rng.randrange(256) for _ in range(rng.randrange(40)))
            try:
                msgs.deserialize(junk, type_name)
            except DeserializationError:
                pass
    with pytest.raises(DeserializationError, match='encapsulation'):
        msgs.deserialize(b'\x00\x03\x00\x00\x00\x00\x00\x00', 'std_msgs/msg/String')  # PL_CDR_LE
    with pytest.raises(DeserializationError, match='header'):
        msgs.deserialize(b'\x00\x01', 'std_msgs/msg/String')
    with pytest.raises(DeserializationError):  # not UTF-8
        msgs.deserialize(b'\x00\x01\x00\x00\x03\x00\x00\x00\xff\xfe\x00', 'std_msgs/msg/String')


def test_classes_behave_like_rclpy():
    JS = get_class('sensor_msgs/msg/JointState')
    m = JS()
    assert m.header.stamp.sec == 0 and m.header.frame_id == ''
    assert isinstance(m.position, array.array) and m.position.typecode == 'd'
    with pytest.raises(AttributeError):
        m.positions = []  # __slots__: a typo is an error, as in rclpy
    with pytest.raises(TypeError):
        JS(positions=[1.0])
    m.position = np.arange(3, dtype=np.float32)  # numpy accepted, converted on publish
    m.name = ['a', 'b', 'c']
    back = msgs.deserialize(msgs.serialize(m), 'sensor_msgs/msg/JointState')
    assert list(back.position) == [0.0, 1.0, 2.0]
    DS = get_class('diagnostic_msgs/msg/DiagnosticStatus')
    assert DS.OK == b'\x00' and DS.ERROR == b'\x02'
    assert DS(level=DS.WARN).level == b'\x01'
    Gid = get_class('rmw_dds_common/msg/Gid')
    g = msgs.deserialize(msgs.serialize(Gid(data=bytes(range(16)))), 'rmw_dds_common/msg/Gid')
    assert isinstance(g.data, np.ndarray) and g.data.tolist() == list(range(16))
    assert msgs.type_name_of(m) == 'sensor_msgs/msg/JointState'
    assert msgs.dds_type_name('sensor_msgs/msg/JointState') == 'sensor_msgs::msg::dds_::JointState_'
    assert repr(get_class('std_msgs/msg/String')(data='x')) == "std_msgs.msg.String(data='x')"


def test_bad_field_values_raise_a_clear_error():
    JT = get_class('trajectory_msgs/msg/JointTrajectory')
    P = get_class('trajectory_msgs/msg/JointTrajectoryPoint')
    m = JT(points=[P(positions=['x'])])
    with pytest.raises(msgs.SerializationError, match='JointTrajectoryPoint.positions'):
        msgs.serialize(m)
    with pytest.raises(msgs.UnknownTypeError, match='unknown message type'):
        get_class('nav_msgs/msg/Odometry')
    # a fixed-size array (char[16]) refuses another length, as a primitive array and nested
    Gid = get_class('rmw_dds_common/msg/Gid')
    with pytest.raises(msgs.SerializationError, match='array needs 16 elements, got 15'):
        msgs.serialize(Gid(data=np.zeros(15, np.uint8)))
    Info = get_class('rmw_dds_common/msg/NodeEntitiesInfo')
    with pytest.raises(msgs.SerializationError, match='array needs 16 elements, got 17'):
        msgs.serialize(Info(node_name='n', writer_gid_seq=[Gid(data=np.zeros(17, np.uint8))]))
    assert len(msgs.serialize(Gid(data=np.zeros(16, np.uint8)))) == 4 + 16
