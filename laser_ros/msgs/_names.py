"""Type names, the errors of `laser_ros.msgs`, and the field view (`FieldType`, `MsgSpec`) of a
rosbags field definition. Nothing here imports rosbags, cyclonedds or rclpy."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# rosbags' primitive names (= ROS 2 .msg primitives; `float`/`double` are parsed to these)
PRIMITIVES = frozenset(
    'bool byte char int8 uint8 int16 uint16 int32 uint32 int64 uint64 float32 float64'.split()
)


class DeserializationError(ValueError):
    """The bytes are not a valid CDR encoding of the expected type."""


class SerializationError(TypeError):
    """A message field holds a value that cannot be encoded as its ROS type."""


class UnknownTypeError(KeyError):
    """A message type that is not in `definitions.MSG_DEFINITIONS`."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0]) if self.args else ''


def normalize_type_name(name: Any) -> str:
    """'pkg/msg/T', 'pkg/T', 'pkg::msg::T',
    'pkg::msg::dds_::T_', a class or instance -> 'pkg/msg/T'."""
    if not isinstance(name, str):
        found = type_name_of(name)
        if found is None:
            raise TypeError(f'not a message type or type name: {name!r}')
        return found
    n = name.strip()
    if '::' in n:
        parts = n.split('::')
        if len(parts) == 4 and parts[2] == 'dds_' and parts[3].endswith('_'):
            parts = [parts[0], parts[1], parts[3][:-1]]
        n = '/'.join(parts)
    parts = n.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'bad message type name {name!r} (want pkg/msg/Type)')
    return '/'.join(parts)


def type_name_of(obj: Any) -> str | None:
    """The 'pkg/msg/Type' of a message class or instance (ours, rosbags' or rclpy's), else None."""
    cls = obj if isinstance(obj, type) else type(obj)
    ours = getattr(cls, '__msgtype__', None)  # our classes and rosbags' carry it
    if isinstance(ours, str):
        return ours
    module = getattr(cls, '__module__', '') or ''
    parts = module.split('.')
    # rclpy classes live in e.g. std_msgs.msg._string
    if len(parts) >= 2 and parts[1] == 'msg' and hasattr(cls, 'get_fields_and_field_types'):
        return f'{parts[0]}/msg/{cls.__name__}'
    return None


def dds_type_name(name: str) -> str:
    """'pkg/msg/T' -> 'pkg::msg::dds_::T_' (the DDS type name ROS 2 RMWs use)."""
    pkg, sub, base = normalize_type_name(name).split('/')
    return f'{pkg}::{sub}::dds_::{base}_'


@dataclass(frozen=True)
class FieldType:
    """One field's type, read from a rosbags field definition."""

    base: str  # primitive name, 'string', or a message type name 'pkg/msg/T'
    string_bound: int = 0  # for base == 'string': 0 = unbounded
    array: str | None = None  # None, 'fixed' or 'sequence'
    size: int = 0  # fixed length, or sequence bound (0 = unbounded)

    @property
    def is_primitive(self) -> bool:
        return self.base in PRIMITIVES

    @property
    def is_string(self) -> bool:
        return self.base == 'string'

    @property
    def is_message(self) -> bool:
        return not (self.is_primitive or self.is_string)

    def text(self) -> str:
        """The type as .msg text writes it ('float64[]', 'string<=256', 'std_msgs/Header')."""
        if self.is_string:
            el = f'string<={self.string_bound}' if self.string_bound else 'string'
        elif self.is_message:
            pkg, _, base = self.base.split('/')
            el = f'{pkg}/{base}'
        else:
            el = self.base
        if self.array == 'fixed':
            return f'{el}[{self.size}]'
        if self.array == 'sequence':
            return f'{el}[<={self.size}]' if self.size else f'{el}[]'
        return el


@dataclass(frozen=True)
class MsgSpec:
    """A message type's fields and constants (name, type, value), in definition order."""

    name: str
    fields: tuple[tuple[str, FieldType], ...]
    constants: tuple[tuple[str, str, Any], ...]
