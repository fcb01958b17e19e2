"""laser_ros.msgs on rosbags' typestore: every type's CDR bytes == rosbags' ROS2_JAZZY
serialisation (and cyclonedds'), the .msg schema text == rosbags' generate_msgdef, the RIHS01
hash == the one the hand-written runtime computed (and Jazzy's); the classes build defaulted
messages from any subset of fields; bad values and bad bytes give one-line errors."""

from __future__ import annotations

import array
import random
import struct
from types import SimpleNamespace

import numpy as np
import pytest
from rosbags.serde.utils import ndtype
from rosbags.typesys import Stores, TypesysError, get_typestore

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
# the RIHS01 hashes the hand-written runtime computed (what bags and DDS USER_DATA carry), the
# first 48 hex digits: they must not change with the runtime underneath (Twist and Vector3,
# added later for a robot's velocity commands, from rosbags' Jazzy typestore)
RIHS01 = {
    t.replace('/', '/msg/'): h
    for t, h in (
        line.split()
        for line in """
builtin_interfaces/Duration e8d009f659816f758b75334ee1a9ca5b5c0b859843261f14
builtin_interfaces/Time b106235e25a4c5ed35098aa0a61a3ee9c9b18d197f398b0e
diagnostic_msgs/DiagnosticArray 5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb9
diagnostic_msgs/DiagnosticStatus b0e3e692ea2d54a8af2f4ef1930e81556a2db55216b771f8
diagnostic_msgs/KeyValue d68081eaa540288c5440753baecef0c4e16e81a5f78ad689
geometry_msgs/Point 6963084842a9b04494d6b2941d11444708d892da2f4b0984
geometry_msgs/PointStamped 4c0296af86e01e562e9e0405d138a01537247580076c58ea
geometry_msgs/Twist 9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e
geometry_msgs/Vector3 cc12fe83e4c02719f1ce8070bfd14aecd40f75a96696a67a
rmw_dds_common/Gid a8e2f2bd4b156011c7ed7618c1db625ac341c2dc3ff09b8d
rmw_dds_common/NodeEntitiesInfo 8ecbfcad87fa92b9c1458f525b5faf5bf7cab9427a92524d
rmw_dds_common/ParticipantEntitiesInfo e725f4a506958c79f95dd693b965722c57b19cd18e7eff98
rosgraph_msgs/Clock 692f7a66e93a3c83e71765d033b60349ba68023a8c689a79
sensor_msgs/CompressedImage 15640771531571185e2efc8a100baf923961a4d15d556965
sensor_msgs/JointState a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f1
std_msgs/Bool feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80
std_msgs/Float32 7170d3d8f841f7be3172ce5f4f59f3a4d7f63b0447e8b333
std_msgs/Float32MultiArray 0599f6f85b4bfca379873a0b4375a0aca022156bd2d70212
std_msgs/Float64 705ba9c3d1a09df43737eb67095534de36fd426c0587779b
std_msgs/Float64MultiArray 1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891
std_msgs/Header f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17
std_msgs/Int32 b6578ded3c58c626cfe8d1a6fb6e04f706f97e9f03d2727c
std_msgs/Int64 8cd1048c2f186b6bd9a92472dc1ce51723c0833a221e2b7a
std_msgs/MultiArrayDimension 5e773a60a4c7fc8a54985f307c7837aa2994252a126c3019
std_msgs/MultiArrayLayout 4c66e6f78e740ac103a94cf63259f968e48c617e7699e829
std_msgs/String df668c740482bbd48fb39d76a70dfd4bd59db12880217435
trajectory_msgs/JointTrajectory 179b33eba59d676f6d967ac71fe35e7ca2f64b2f3928f4a0
trajectory_msgs/JointTrajectoryPoint de8907036d8bd45aac6f30cc9044a3d4a329c42cbf719aff
""".strip().splitlines()
    )
}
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


def _scalar(ft: FieldType, rng: random.Random):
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


def sample(type_name: str, rng: random.Random, depth: int = 0):
    """A populated instance of our class (sequences of varied length, incl. empty; numeric
    arrays given as lists, which the class converts)."""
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


def to_rosbags(msg, type_name: str):
    """The same message as an object of rosbags' own (Jazzy) class."""
    cls = TS.types[type_name]
    kw = {}
    for fname, ft in get_spec(type_name).fields:
        v = getattr(msg, fname)
        if ft.is_message:
            kw[fname] = [to_rosbags(x, ft.base) for x in v] if ft.array else to_rosbags(v, ft.base)
        elif ft.array and ft.is_primitive:
            kw[fname] = np.array(list(v), dtype=ndtype(ft.base))
        elif ft.base == 'byte':  # rosbags keeps byte as a signed int
            kw[fname] = v[0] - 256 if v[0] > 127 else v[0]
        else:
            kw[fname] = list(v) if ft.array else v
    return cls(**kw)


def to_idl(msg, type_name: str):
    from laser_ros.comm._dds_types import idl_type

    kw = {}
    for fname, ft in get_spec(type_name).fields:
        v = getattr(msg, fname)
        if ft.is_message:
            kw[fname] = [to_idl(x, ft.base) for x in v] if ft.array else to_idl(v, ft.base)
        elif ft.base == 'byte':
            kw[fname] = [b[0] for b in v] if ft.array else v[0]
        else:
            kw[fname] = [x.item() for x in v] if ft.array and ft.is_primitive else v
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
        back = msgs.deserialize(ours, type_name)
        assert type(back) is get_class(type_name) and back == m
        # rosbags reads our bytes back to the same thing
        assert TS.serialize_cdr(TS.deserialize_cdr(ours, type_name), type_name).tobytes() == ours
        # trailing writer padding (to a multiple of 4) is accepted
        assert msgs.deserialize(ours + b'\x00' * (-len(ours) % 4), type_name) == m
        # a rosbags message (its own class) serialises to the same bytes
        assert msgs.serialize(to_rosbags(m, type_name), type_name) == ours


@pytest.mark.parametrize('type_name', TYPES)
def test_default_message_is_complete_and_bytes_equal_rosbags(type_name):
    m = get_class(type_name)()
    ref = TS.serialize_cdr(to_rosbags(m, type_name), type_name).tobytes()
    assert msgs.serialize(m) == ref
    for fname, ft in get_spec(type_name).fields:
        v = getattr(m, fname)
        if ft.is_primitive and ft.array:
            assert isinstance(v, np.ndarray) and v.dtype == np.dtype(ndtype(ft.base)), fname
            assert len(v) == (ft.size if ft.array == 'fixed' else 0) and not v.any(), fname
        elif ft.is_message and ft.array is None:
            assert type(v) is get_class(ft.base) and v == get_class(ft.base)(), fname
        elif ft.array:
            assert len(v) == (ft.size if ft.array == 'fixed' else 0), fname
        else:
            assert v in ('', 0, b'\x00') and not isinstance(v, np.ndarray), fname


@pytest.mark.parametrize('type_name', TYPES)
def test_msgdef_and_hash_equal_the_old_runtime_and_jazzy(type_name):
    assert msgs.msgdef(type_name) == TS.generate_msgdef(type_name, ros_version=2)[0]
    assert msgs.rihs01(type_name).startswith('RIHS01_' + RIHS01[type_name])
    assert msgs.rihs01(type_name) == TS.hash_rihs01(type_name)


def test_hashes_cover_every_type_and_the_schema_text_lists_dependencies():
    assert sorted(RIHS01) == TYPES
    text = msgs.msgdef('sensor_msgs/msg/JointState')
    assert text.startswith('std_msgs/Header header\nstring[] name\nfloat64[] position\n')
    assert f'{"=" * 80}\nMSG: std_msgs/Header\n' in text
    assert f'{"=" * 80}\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n' in text
    assert msgs.msgdef('diagnostic_msgs/msg/DiagnosticStatus').startswith('byte OK=0\n')


def _build_with(monkeypatch, name: str, text: str):
    from laser_ros.msgs import _store

    with monkeypatch.context() as mp:
        mp.setitem(_store.MSG_DEFINITIONS, name, text)
        return _store._build()


def test_a_definition_that_differs_from_jazzy_is_refused(monkeypatch):
    js = msgs.MSG_DEFINITIONS['sensor_msgs/msg/JointState']
    with pytest.raises(TypesysError):  # a field's type
        _build_with(
            monkeypatch,
            'sensor_msgs/msg/JointState',
            js.replace('float64[] position', 'float32[] position'),
        )
    ds = msgs.MSG_DEFINITIONS['diagnostic_msgs/msg/DiagnosticStatus']
    with pytest.raises(TypesysError, match='DiagnosticStatus differs'):  # only a constant
        _build_with(
            monkeypatch,
            'diagnostic_msgs/msg/DiagnosticStatus',
            ds.replace('byte OK=0', 'byte OK=5'),
        )


def test_a_type_jazzy_lacks_is_added_and_its_dependencies_must_be_defined(monkeypatch):
    st = _build_with(
        monkeypatch, 'laser_msgs/msg/Probe', 'std_msgs/Header header\nfloat32[3] v\nstring<=4 tag\n'
    )
    Probe = st.classes['laser_msgs/msg/Probe']
    m = Probe(v=[1, 2, 3], tag='ab')
    assert m.v.dtype == np.float32 and m.header.frame_id == ''
    data = bytes(st.ts.serialize_cdr(m, 'laser_msgs/msg/Probe'))
    assert st.ts.deserialize_cdr(data, 'laser_msgs/msg/Probe') == m
    assert st.ts.hash_rihs01('laser_msgs/msg/Probe').startswith('RIHS01_')
    with pytest.raises(TypesysError, match='ColorRGBA, which it does not define'):
        _build_with(monkeypatch, 'laser_msgs/msg/Probe', 'std_msgs/ColorRGBA c\n')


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
        except DeserializationError as e:
            assert '\n' not in str(e) and str(e).startswith(type_name + ': ')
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
    with pytest.raises(DeserializationError, match='encapsulation 0003 is not plain CDR'):
        msgs.deserialize(b'\x00\x03\x00\x00\x00\x00\x00\x00', 'std_msgs/msg/String')  # PL_CDR_LE
    with pytest.raises(DeserializationError, match='2 bytes, shorter than the CDR header'):
        msgs.deserialize(b'\x00\x01', 'std_msgs/msg/String')
    with pytest.raises(DeserializationError, match='not UTF-8'):
        msgs.deserialize(b'\x00\x01\x00\x00\x03\x00\x00\x00\xff\xfe\x00', 'std_msgs/msg/String')
    with pytest.raises(DeserializationError, match='String: truncated payload'):
        msgs.deserialize(b'\x00\x01\x00\x00\x03\x00', 'std_msgs/msg/String')
    ok = msgs.serialize(get_class('std_msgs/msg/Int32')(data=5))
    # bytes after the message are ignored, as rclpy does (its serialize_message leaves some)
    assert (
        msgs.deserialize(ok + b'\x00\x00\x00\x00\xc0\x1c\xdf\x03', 'std_msgs/msg/Int32').data == 5
    )
    with pytest.raises(msgs.UnknownTypeError, match='unknown message type'):
        msgs.deserialize(ok, 'nav_msgs/msg/Odometry')


def test_classes_build_defaulted_messages_like_rclpy():
    JS = get_class('sensor_msgs/msg/JointState')
    m = JS()
    assert m.header.stamp.sec == 0 and m.header.frame_id == ''
    assert m.position.dtype == np.float64 and len(m.position) == 0
    assert JS().header is not m.header  # nested defaults are fresh objects
    with pytest.raises(AttributeError):
        m.positions = []  # __slots__: a typo is an error, as in rclpy
    with pytest.raises(TypeError):
        JS(positions=[1.0])
    m.position = np.arange(3, dtype=np.float32)  # converted when set
    assert m.position.dtype == np.float64 and m.position.tolist() == [0.0, 1.0, 2.0]
    m.velocity = array.array('d', [4.0, 5.0])
    m.effort = (7, 8)
    m.name = ['a', 'b', 'c']
    back = msgs.deserialize(msgs.serialize(m), 'sensor_msgs/msg/JointState')
    assert back.position.tolist() == [0.0, 1.0, 2.0] and back.effort.tolist() == [7.0, 8.0]
    back.position[0] = 9.0  # decoded arrays are writable, as rclpy's are
    assert JS(name=['x']).position.dtype == np.float64  # any subset of fields
    DS = get_class('diagnostic_msgs/msg/DiagnosticStatus')
    assert DS.OK == b'\x00' and DS.ERROR == b'\x02'
    assert DS(level=DS.WARN).level == b'\x01' and DS(level=2).level == b'\x02'
    hi = msgs.deserialize(msgs.serialize(DS(level=bytes([200]))), DS)
    assert hi.level == b'\xc8' and hi.level[0] == 200
    Gid = get_class('rmw_dds_common/msg/Gid')
    assert Gid().data.tolist() == [0] * 16  # fixed-size arrays come sized
    g = msgs.deserialize(msgs.serialize(Gid(data=bytes(range(16)))), 'rmw_dds_common/msg/Gid')
    assert isinstance(g.data, np.ndarray) and g.data.tolist() == list(range(16))
    assert msgs.type_name_of(m) == 'sensor_msgs/msg/JointState'
    assert msgs.type_name_of(TS.types['std_msgs/msg/String']) == 'std_msgs/msg/String'
    assert msgs.dds_type_name('sensor_msgs/msg/JointState') == 'sensor_msgs::msg::dds_::JointState_'
    assert repr(get_class('std_msgs/msg/String')(data='x')) == "std_msgs.msg.String(data='x')"


def test_foreign_messages_serialise_like_ours():
    """An object with the type's fields (as rclpy's: array.array sequences, bytes for byte) is
    rebuilt as ours, to the same bytes."""
    JS = get_class('sensor_msgs/msg/JointState')
    ours = JS(name=['j'], position=[1.5, -2.0])
    ours.header.stamp.sec, ours.header.frame_id = 7, 'f'
    stamp = SimpleNamespace(sec=7, nanosec=0)
    like_rclpy = SimpleNamespace(
        header=SimpleNamespace(stamp=stamp, frame_id='f'),
        name=['j'],
        position=array.array('d', [1.5, -2.0]),
        velocity=array.array('d'),
        effort=[],
    )
    assert msgs.serialize(like_rclpy, 'sensor_msgs/msg/JointState') == msgs.serialize(ours)
    # one of ours whose nested message was replaced by a foreign object
    ours.header = like_rclpy.header
    assert msgs.serialize(ours) == msgs.serialize(like_rclpy, 'sensor_msgs/msg/JointState')


def test_bad_field_values_raise_a_clear_error():
    JT = get_class('trajectory_msgs/msg/JointTrajectory')
    P = get_class('trajectory_msgs/msg/JointTrajectoryPoint')
    with pytest.raises(
        msgs.SerializationError, match=r'JointTrajectoryPoint.positions: float64\[\] given str'
    ):
        P(positions=['x'])  # a numeric array is converted, so checked, when set
    p = P()
    with pytest.raises(msgs.SerializationError, match='JointTrajectoryPoint.positions'):
        p.positions = [[1.0, 2.0]]
    # a scalar is checked when the message is serialised, and named with its path
    m = JT(points=[P(), P()])
    m.points[1].time_from_start.sec = 'x'
    with pytest.raises(
        msgs.SerializationError,
        match=r'^trajectory_msgs/msg/JointTrajectory.points\[1\].time_from_start.sec: '
        r'int32 field given str$',
    ):
        msgs.serialize(m)
    with pytest.raises(
        msgs.SerializationError,
        match='builtin_interfaces/msg/Time.sec: int32 value 2147483648 out of range',
    ):
        msgs.serialize(get_class('builtin_interfaces/msg/Time')(sec=2**31))
    with pytest.raises(msgs.SerializationError, match='given float values'):
        get_class('sensor_msgs/msg/CompressedImage')(data=[1.5])
    with pytest.raises(msgs.SerializationError, match='out of range'):
        get_class('sensor_msgs/msg/CompressedImage')(data=np.array([256]))
    with pytest.raises(msgs.SerializationError, match='cannot tell the ROS type of object'):
        msgs.serialize(object())
    with pytest.raises(msgs.SerializationError, match=r'String.data: missing'):
        msgs.serialize(SimpleNamespace(), 'std_msgs/msg/String')
    with pytest.raises(msgs.UnknownTypeError, match='unknown message type'):
        get_class('nav_msgs/msg/Odometry')
    # a fixed-size array (char[16]) refuses another length; a bounded string a longer one
    Gid = get_class('rmw_dds_common/msg/Gid')
    with pytest.raises(msgs.SerializationError, match='Gid.data: array needs 16 elements, got 15'):
        Gid(data=np.zeros(15, np.uint8))
    Info = get_class('rmw_dds_common/msg/NodeEntitiesInfo')
    with pytest.raises(
        msgs.SerializationError, match='node_name: string longer than its bound 256'
    ):
        Info(node_name='n' * 257)
    g = Gid()
    g.data = np.zeros(17, np.uint8)[:16]
    assert len(msgs.serialize(g)) == 4 + 16
    with pytest.raises(msgs.SerializationError, match=r'joint_names: string\[\] given str'):
        JT(joint_names='a0')  # a str is iterable, but not a list of names
    with pytest.raises(msgs.SerializationError, match='byte field needs exactly one byte'):
        get_class('diagnostic_msgs/msg/DiagnosticStatus')(level=b'ab')
