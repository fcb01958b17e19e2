"""cyclonedds type objects for our ROS message definitions (DDS backend only).

The DDS backend encodes and decodes samples itself (`laser_ros.msgs`, on rosbags' typestore)
and hands raw CDR to Cyclone; Cyclone still needs a type per topic for the DDS type name
(`pkg::msg::dds_::T_`), for the XTypes type information it announces, and to validate incoming
samples. These `IdlStruct` classes are that type: generated from the typestore's field
definitions of the same types (`get_spec`), final (XCDR1), keyless -- the IDL that rosidl
generates for the ROS type.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from cyclonedds.idl import IdlMeta, IdlStruct
from cyclonedds.idl import types as t

from laser_ros.msgs import FieldType, dds_type_name, get_spec, normalize_type_name

_PRIM = {
    'bool': bool,
    'byte': t.byte,
    'char': t.uint8,
    'int8': t.int8,
    'uint8': t.uint8,
    'int16': t.int16,
    'uint16': t.uint16,
    'int32': t.int32,
    'uint32': t.uint32,
    'int64': t.int64,
    'uint64': t.uint64,
    'float32': t.float32,
    'float64': t.float64,
}
_CACHE: dict[str, type] = {}


def _element(ft: FieldType) -> Any:
    if ft.is_message:
        return idl_type(ft.base)
    if ft.is_string:
        return t.bounded_str[ft.string_bound] if ft.string_bound else str
    return _PRIM[ft.base]


def _annotation(ft: FieldType) -> Any:
    el = _element(ft)
    if ft.array == 'fixed':
        return t.array[el, ft.size]
    if ft.array == 'sequence':
        return t.sequence[el, ft.size] if ft.size else t.sequence[el]
    return el


def idl_type(name: str) -> type:
    """The cyclonedds IdlStruct for 'pkg/msg/Type' (cached)."""
    n = normalize_type_name(name)
    cls = _CACHE.get(n)
    if cls is not None:
        return cls
    spec = get_spec(n)
    fields = list(spec.fields) or [('structure_needs_at_least_one_member', FieldType('uint8'))]
    cls_name = n.split('/')[-1] + '_'
    namespace = IdlMeta.__prepare__(cls_name, (IdlStruct,), typename=dds_type_name(n))
    for fname, ft in fields:
        namespace['__annotations__'][fname] = _annotation(ft)
    namespace['__idl_annotations__']['extensibility'] = 'final'
    cls = dataclasses.dataclass(IdlMeta(cls_name, (IdlStruct,), namespace))
    _CACHE[n] = cls
    return cls
