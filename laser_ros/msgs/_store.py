"""The rosbags typestore behind `laser_ros.msgs`, and the functions on it.

The store is rosbags' ROS2_JAZZY one with every type of `definitions.MSG_DEFINITIONS` parsed
(`get_types_from_msg`) and registered: a type Jazzy lacks is added, one Jazzy has must equal it
field for field and constant for constant (checked when the store is built). So the schema text
(`generate_msgdef`) and the RIHS01 hash (`hash_rihs01`) that bags and DDS USER_DATA carry are
Jazzy's, and the CDR codec is rosbags'. The store's classes for our types are `_classes`' (with
defaults), so its decoder builds those. Built once, on first use (importing Jazzy's types takes
a few tenths of a second, which a node on the rclpy backend never needs).
"""

from __future__ import annotations

import struct
import threading
from typing import Any, NamedTuple

from rosbags.interfaces import Nodetype
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore
from rosbags.typesys.base import normalize_fieldname

from ._classes import adopt, make_class
from ._names import (
    DeserializationError,
    FieldType,
    MsgSpec,
    SerializationError,
    UnknownTypeError,
    normalize_type_name,
    type_name_of,
)
from .definitions import MSG_DEFINITIONS


class _Store(NamedTuple):
    ts: Any  # rosbags.typesys.store.Typestore
    specs: dict[str, MsgSpec]
    classes: dict[str, type]


_LOCK = threading.Lock()
_BUILT: list[_Store] = []
_SCHEMA: dict[tuple[str, str], str] = {}


def _field_type(desc: Any) -> FieldType:
    kind, arg = desc
    if kind == Nodetype.NAME:
        return FieldType(arg)
    if kind == Nodetype.BASE:
        base, bound = arg
        return FieldType(base, bound if base == 'string' else 0)
    el = _field_type(arg[0])
    return FieldType(
        el.base, el.string_bound, 'fixed' if kind == Nodetype.ARRAY else 'sequence', arg[1]
    )


def _plain(x: Any) -> Any:
    """A field definition with its lists as tuples (the parser's and Jazzy's differ there)."""
    return tuple(_plain(v) for v in x) if isinstance(x, (list, tuple)) else x


def _spec(name: str, fielddef: Any) -> MsgSpec:
    consts, fields = fielddef
    spec = MsgSpec(
        name,
        tuple((normalize_fieldname(f), _field_type(d)) for f, d in fields),
        tuple((c, t, v) for c, t, v in consts),
    )
    for f, ft in spec.fields:
        if ft.is_message and ft.base not in MSG_DEFINITIONS:
            raise TypesysError(
                f'definitions.py: {name}.{f} is a {ft.base}, which it does not define'
            )
    return spec


def _build() -> _Store:
    ts = get_typestore(Stores.ROS2_JAZZY)
    ours: dict[str, Any] = {}
    for name, text in MSG_DEFINITIONS.items():
        ours.update(get_types_from_msg(text, name))
    ts.register(ours)  # adds what Jazzy lacks; refuses a type whose fields differ from Jazzy's
    for name in MSG_DEFINITIONS:
        if _plain(ts.fielddefs[name]) != _plain(ours[name]):
            raise TypesysError(f"definitions.py: {name} differs from ROS 2 Jazzy's definition")
    specs = {name: _spec(name, ts.fielddefs[name]) for name in MSG_DEFINITIONS}
    classes: dict[str, type] = {}

    def build(name: str) -> None:
        for _, ft in specs[name].fields:
            if ft.is_message and ft.base not in classes:
                build(ft.base)
        classes[name] = make_class(specs[name], MSG_DEFINITIONS[name], classes)

    for name in MSG_DEFINITIONS:
        if name not in classes:
            build(name)
    ts.types.update(classes)  # before any get_msgdef: the decoder takes its class from there
    return _Store(ts, specs, classes)


def _store() -> _Store:
    if not _BUILT:
        with _LOCK:
            if not _BUILT:
                _BUILT.append(_build())
    return _BUILT[0]


def _known(name: Any) -> str:
    n = normalize_type_name(name)
    if n not in MSG_DEFINITIONS:
        raise UnknownTypeError(
            f'unknown message type {n!r}; known: {", ".join(sorted(MSG_DEFINITIONS))}'
        )
    return n


def known_types() -> list[str]:
    """Every type of `definitions.MSG_DEFINITIONS`, sorted."""
    return sorted(MSG_DEFINITIONS)


def get_spec(name: Any) -> MsgSpec:
    """The fields and constants of a type, as the typestore defines it."""
    return _store().specs[_known(name)]


def get_class(name: Any) -> type:
    """Our Python message class for a ROS type name (see `_classes`)."""
    classes = _store().classes
    cls = classes.get(name) if isinstance(name, str) else None
    return cls if cls is not None else classes[_known(name)]


def msgdef(name: Any) -> str:
    """The `.msg` schema text for MCAP/rosbag2 (`ros2msg` encoding): rosbags'
    `generate_msgdef(name, ros_version=2)[0]`, the type's definition and then each dependency's
    after a line of 80 '=' and 'MSG: pkg/Type'."""
    n = _known(name)
    key = ('msgdef', n)
    if key not in _SCHEMA:
        _SCHEMA[key] = _store().ts.generate_msgdef(n, ros_version=2)[0]
    return _SCHEMA[key]


def rihs01(name: Any) -> str:
    """REP-2011 type description hash 'RIHS01_<sha256 hex>' (what Jazzy sends in USER_DATA)."""
    n = _known(name)
    key = ('rihs01', n)
    if key not in _SCHEMA:
        _SCHEMA[key] = _store().ts.hash_rihs01(n)
    return _SCHEMA[key]


def serialize(msg: Any, type_name: Any = None) -> bytes:
    """CDR bytes of a message, with the 4-byte little-endian encapsulation header and no trailing
    padding (what rosbag2 stores). `msg` is one of our messages, or any object with the type's
    fields (a rclpy or rosbags message): that is first rebuilt as ours, as is one of ours that
    holds a value rosbags cannot encode, which then raises SerializationError naming the field."""
    st = _store()
    name = type_name if type_name is not None else type_name_of(msg)
    if name is None:
        raise SerializationError(
            f'cannot tell the ROS type of {type(msg).__name__}; pass type_name'
        )
    cls = st.classes.get(name) if isinstance(name, str) else None
    if cls is None:
        name = _known(name)
        cls = st.classes[name]
    if type(msg) is cls:
        try:
            return bytes(st.ts.serialize_cdr(msg, name, little_endian=True))
        except Exception:  # noqa: BLE001  (a value rosbags cannot take: adopt names it)
            pass
    fixed = adopt(msg, name, st.specs, st.classes, name)
    try:
        return bytes(st.ts.serialize_cdr(fixed, name, little_endian=True))
    except Exception as e:
        raise SerializationError(f'{name}: {e}') from e


def deserialize(data: bytes | bytearray | memoryview, type_name: Any) -> Any:
    """Our message from CDR bytes with the 4-byte encapsulation header (either endianness; what
    follows the message, such as writer padding, is ignored). Raises DeserializationError, one
    line, on anything malformed."""
    st = _store()
    name = (
        type_name if isinstance(type_name, str) and type_name in st.classes else _known(type_name)
    )
    mv = memoryview(data)
    if mv.ndim != 1 or mv.itemsize != 1:
        mv = mv.cast('B')
    if len(mv) < 4:
        raise DeserializationError(f'{name}: {len(mv)} bytes, shorter than the CDR header')
    if mv[0] != 0 or mv[1] not in (0, 1):
        raise DeserializationError(
            f'{name}: encapsulation {bytes(mv[:2]).hex()} is not plain CDR (XCDR1)'
        )
    if mv.readonly:  # the decoded numeric arrays are views of it: writable, as rclpy's are
        mv = memoryview(bytearray(mv))
    # rosbags' decoder itself, not `deserialize_cdr`: that refuses bytes after the message, which
    # rclpy and Fast DDS accept (rclpy's serialize_message leaves some)
    msgdef = st.ts.get_msgdef(name)
    decode = msgdef.deserialize_cdr_le if mv[1] else msgdef.deserialize_cdr_be
    try:
        return decode(mv[4:], 0, msgdef.cls, st.ts)[0]
    except SerdeError as e:
        reason = str(e)
    except UnicodeDecodeError as e:
        reason = f'a string is not UTF-8 ({e.reason} at byte {e.start})'
    except (struct.error, ValueError, IndexError):  # ValueError: numpy's frombuffer
        reason = 'truncated payload'
    raise DeserializationError(f'{name}: {reason}')
