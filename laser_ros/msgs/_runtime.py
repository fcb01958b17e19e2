"""Message runtime derived from `definitions.MSG_DEFINITIONS`.

* a parser for the `.msg` subset ROS 2 uses (primitives, bounded strings, fixed arrays,
  bounded/unbounded sequences, nested types, constants);
* Python message classes that behave like rclpy's (same field names, keyword constructor,
  defaults, constants as class attributes, `byte` fields as 1-byte `bytes`, numeric sequences
  decoded as `array.array`, fixed numeric arrays as `numpy.ndarray`);
* an XCDR1 (plain CDR, little endian on write, either endianness on read) codec whose output
  includes the 4-byte encapsulation header, i.e. exactly what rosbag2 stores;
* the `.msg` schema text (rosbags' `generate_msgdef(..., ros_version=2)` format) and the
  RIHS01 type hash that ROS 2 Jazzy puts in USER_DATA.

Nothing here imports cyclonedds or rclpy.
"""

from __future__ import annotations

import array
import hashlib
import json
import struct
import sys
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from .definitions import MSG_DEFINITIONS

CDR_LE_HEADER = b'\x00\x01\x00\x00'

# primitive name -> (struct code, size, array typecode, numpy dtype)
PRIMITIVES: dict[str, tuple[str, int, str | None, str]] = {
    'bool': ('?', 1, None, 'bool'),
    'byte': ('B', 1, None, 'uint8'),
    'char': ('B', 1, 'B', 'uint8'),
    'int8': ('b', 1, 'b', 'int8'),
    'uint8': ('B', 1, 'B', 'uint8'),
    'int16': ('h', 2, 'h', 'int16'),
    'uint16': ('H', 2, 'H', 'uint16'),
    'int32': ('i', 4, 'i', 'int32'),
    'uint32': ('I', 4, 'I', 'uint32'),
    'int64': ('q', 8, 'q', 'int64'),
    'uint64': ('Q', 8, 'Q', 'uint64'),
    'float32': ('f', 4, 'f', 'float32'),
    'float64': ('d', 8, 'd', 'float64'),
}
# ROS 1-era aliases still accepted by rosidl
_ALIASES = {'float': 'float32', 'double': 'float64'}
_BIG_ENDIAN_HOST = sys.byteorder == 'big'


class DeserializationError(ValueError):
    """The bytes are not a valid CDR encoding of the expected type."""


class UnknownTypeError(KeyError):
    """A message type that is not in `definitions.MSG_DEFINITIONS`."""

    def __str__(self) -> str:  # KeyError quotes its argument; keep the message readable
        return str(self.args[0]) if self.args else ''


# ----------------------------------------------------------------------------------------
# names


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
    """The 'pkg/msg/Type' of a message class or instance (ours or rclpy's), else None."""
    cls = obj if isinstance(obj, type) else type(obj)
    ours = getattr(cls, '_laser_type_name', None)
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


def short_type_name(name: str) -> str:
    """'pkg/msg/T' -> 'pkg/T' (the spelling used inside .msg text)."""
    pkg, _, base = normalize_type_name(name).split('/')
    return f'{pkg}/{base}'


# ----------------------------------------------------------------------------------------
# parsed model


@dataclass(frozen=True)
class FieldType:
    base: str  # primitive name, 'string', or a normalized message type name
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

    def element_text(self) -> str:
        if self.is_string:
            return f'string<={self.string_bound}' if self.string_bound else 'string'
        if self.is_message:
            return short_type_name(self.base)
        return self.base

    def text(self) -> str:
        el = self.element_text()
        if self.array == 'fixed':
            return f'{el}[{self.size}]'
        if self.array == 'sequence':
            return f'{el}[<={self.size}]' if self.size else f'{el}[]'
        return el


@dataclass(frozen=True)
class Constant:
    name: str
    type: str
    value: Any

    @property
    def python_value(self) -> Any:
        if self.type == 'byte':  # rclpy exposes byte constants as 1-byte bytes
            return bytes([int(self.value) & 0xFF])
        return self.value


@dataclass(frozen=True)
class MsgSpec:
    name: str
    fields: tuple[tuple[str, FieldType], ...]
    constants: tuple[Constant, ...]


def _parse_type(token: str, pkg: str) -> FieldType:
    array_kind: str | None = None
    size = 0
    if token.endswith(']'):
        base, _, inner = token[:-1].partition('[')
        if inner == '':
            array_kind = 'sequence'
        elif inner.startswith('<='):
            array_kind, size = 'sequence', int(inner[2:])
        else:
            array_kind, size = 'fixed', int(inner)
    else:
        base = token
    bound = 0
    if base.startswith('string<='):
        base, bound = 'string', int(base[len('string<=') :])
    base = _ALIASES.get(base, base)
    if base not in PRIMITIVES and base != 'string':
        if base.startswith('wstring'):
            raise ValueError('wstring is not supported')
        if '/' not in base:
            if base == 'Header':
                base = 'std_msgs/Header'
            else:
                base = f'{pkg}/{base}'
        base = normalize_type_name(base)
    return FieldType(base, bound, array_kind, size)


def _parse_constant_value(typ: str, text: str) -> Any:
    if typ == 'string':
        return text
    if typ in ('float32', 'float64'):
        return float(text)
    if typ == 'bool':
        return text.strip().lower() in ('true', '1')
    return int(text, 0)


def parse_msg(name: str, text: str) -> MsgSpec:
    """Parse `.msg` text (comments allowed)."""
    name = normalize_type_name(name)
    pkg = name.split('/')[0]
    fields: list[tuple[str, FieldType]] = []
    constants: list[Constant] = []
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith('#'):
            continue
        typ, _, rest = line.partition(' ')
        rest = rest.strip()
        if '=' in rest.split('#')[0] and not rest.startswith('='):
            cname, _, value = rest.partition('=')
            value = value.strip()
            if typ != 'string':
                value = value.split('#')[0].strip()
            constants.append(
                Constant(
                    cname.strip(),
                    _ALIASES.get(typ, typ),
                    _parse_constant_value(_ALIASES.get(typ, typ), value),
                )
            )
            continue
        rest = rest.split('#')[0].strip()
        fname = rest.split()[0]
        if len(rest.split()) > 1:
            raise ValueError(f'{name}: field default values are not supported ({line!r})')
        fields.append((fname, _parse_type(typ, pkg)))
    return MsgSpec(name, tuple(fields), tuple(constants))


_SPECS: dict[str, MsgSpec] = {}


def get_spec(name: Any) -> MsgSpec:
    n = normalize_type_name(name)
    spec = _SPECS.get(n)
    if spec is None:
        if n not in MSG_DEFINITIONS:
            raise UnknownTypeError(
                f'unknown message type {n!r}; known: {", ".join(sorted(MSG_DEFINITIONS))}'
            )
        spec = _SPECS[n] = parse_msg(n, MSG_DEFINITIONS[n])
    return spec


def known_types() -> list[str]:
    return sorted(MSG_DEFINITIONS)


def dependencies(name: str) -> list[str]:
    """Message types `name` uses, depth first, in first-use order (as in the .msg schema)."""
    out: list[str] = []

    def walk(n: str) -> None:
        for _, ft in get_spec(n).fields:
            if ft.is_message and ft.base not in out:
                out.append(ft.base)
                walk(ft.base)

    walk(normalize_type_name(name))
    return out


# ----------------------------------------------------------------------------------------
# schema text and hash


def _own_msgdef(spec: MsgSpec) -> str:
    lines = [f'{c.type} {c.name}={c.value}' for c in spec.constants]
    lines += [f'{ft.text()} {fname}' for fname, ft in spec.fields]
    lines.append('')
    return '\n'.join(lines)


def msgdef(name: Any) -> str:
    """The `.msg` schema text for MCAP/rosbag2 (`ros2msg` encoding): the type's own
    definition, then for each dependency a line of 80 '=' , 'MSG: pkg/Type' and its text.
    Equal to rosbags' `Typestore.generate_msgdef(name, ros_version=2)[0]`."""
    n = normalize_type_name(name)
    parts = [_own_msgdef(get_spec(n))]
    for dep in dependencies(n):
        parts.append(f'{"=" * 80}\nMSG: {short_type_name(dep)}\n{_own_msgdef(get_spec(dep))}')
    return ''.join(parts)


_TIDMAP = {
    'int8': 2,
    'uint8': 3,
    'int16': 4,
    'uint16': 5,
    'int32': 6,
    'uint32': 7,
    'int64': 8,
    'uint64': 9,
    'float32': 10,
    'float64': 11,
    'char': 13,
    'bool': 15,
    'byte': 16,
    'string': 17,
    'bounded_string': 21,
}
_HASHES: dict[str, str] = {}


def rihs01(name: Any) -> str:
    """REP-2011 type description hash 'RIHS01_<sha256 hex>' (what Jazzy sends in USER_DATA)."""
    n = normalize_type_name(name)
    if n in _HASHES:
        return _HASHES[n]
    structs: dict[str, dict] = {}

    def field(fname: str, ft: FieldType) -> dict:
        inc = 0
        capacity = 0
        if ft.array == 'fixed':
            inc, capacity = 48, ft.size
        elif ft.array == 'sequence':
            inc, capacity = (96, ft.size) if ft.size else (144, 0)
        subtype = ''
        string_capacity = 0
        if ft.is_message:
            tid = inc + 1
            subtype = ft.base
            struct_of(ft.base)
        elif ft.is_string and ft.string_bound:
            tid = inc + _TIDMAP['bounded_string']
            string_capacity = ft.string_bound
        else:
            tid = inc + _TIDMAP[ft.base]
        return {
            'name': fname,
            'type': {
                'type_id': tid,
                'capacity': capacity,
                'string_capacity': string_capacity,
                'nested_type_name': subtype,
            },
        }

    def struct_of(t: str) -> dict:
        if t not in structs:
            spec = get_spec(t)
            fields = spec.fields or (('structure_needs_at_least_one_member', FieldType('uint8')),)
            structs[t] = {'type_name': t, 'fields': [field(f, ft) for f, ft in fields]}
        return structs[t]

    dct = {
        'type_description': struct_of(n),
        'referenced_type_descriptions': [v for k, v in sorted(structs.items()) if k != n],
    }
    digest = hashlib.sha256(json.dumps(dct).encode()).hexdigest()
    _HASHES[n] = f'RIHS01_{digest}'
    return _HASHES[n]


# ----------------------------------------------------------------------------------------
# message classes


_CLASSES: dict[str, type] = {}


def _default_factory(ft: FieldType) -> Callable[[], Any]:
    if ft.array is None:
        if ft.is_message:
            return get_class(ft.base)
        if ft.is_string:
            return str
        if ft.base == 'byte':
            return lambda: b'\x00'
        if ft.base == 'bool':
            return bool
        if ft.base.startswith('float'):
            return float
        return int
    if ft.array == 'sequence':
        tc = PRIMITIVES[ft.base][2] if ft.is_primitive else None
        if tc is not None:
            return lambda: array.array(tc)
        return list
    # fixed arrays
    n = ft.size
    if ft.is_primitive and ft.base != 'byte':
        dt = PRIMITIVES[ft.base][3]
        return lambda: np.zeros(n, dtype=dt)
    if ft.is_message:
        cls_name = ft.base
        return lambda: [get_class(cls_name)() for _ in range(n)]
    if ft.is_string:
        return lambda: [''] * n
    return lambda: [b'\x00'] * n


def _value_eq(a: Any, b: Any) -> bool:
    if isinstance(a, (np.ndarray, array.array)) or isinstance(b, (np.ndarray, array.array)):
        try:
            return bool(np.array_equal(np.asarray(a), np.asarray(b)))
        except Exception:  # noqa: BLE001
            return False
    return a == b


class MessageBase:
    """Base of the generated message classes (rclpy-like)."""

    __slots__ = ()
    _laser_type_name: str = ''
    _laser_fields: tuple[tuple[str, FieldType], ...] = ()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_value_eq(getattr(self, f), getattr(other, f)) for f, _ in self._laser_fields)

    def __repr__(self) -> str:
        pkg, sub, base = self._laser_type_name.split('/')
        args = ', '.join(f'{f}={getattr(self, f)!r}' for f, _ in self._laser_fields)
        return f'{pkg}.{sub}.{base}({args})'

    @classmethod
    def get_fields_and_field_types(cls) -> dict[str, str]:
        """Like rclpy's: field name -> ROS type text."""
        return {f: ft.text() for f, ft in cls._laser_fields}


def get_class(name: Any) -> type:
    """Our Python message class for a ROS type name."""
    n = normalize_type_name(name)
    cls = _CLASSES.get(n)
    if cls is not None:
        return cls
    spec = get_spec(n)
    factories = {f: _default_factory(ft) for f, ft in spec.fields}
    names = [f for f, _ in spec.fields]
    # exec-generated __init__: keyword-only, like rclpy's
    src = ['def __init__(self, *' + ''.join(f', {f}=_M' for f in names) + '):']
    for f in names:
        src.append(f'    self.{f} = _F_{f}() if {f} is _M else {f}')
    if not names:
        src.append('    pass')
    env: dict[str, Any] = {'_M': _MISSING}
    env.update({f'_F_{f}': fac for f, fac in factories.items()})
    exec('\n'.join(src), env)  # noqa: S102
    ns: dict[str, Any] = {
        '__slots__': tuple(names),
        '__init__': env['__init__'],
        '__module__': f'laser_ros.msgs.{n.split("/")[0]}',
        '__qualname__': n.split('/')[-1],
        '__doc__': f'{n} (from laser_ros.msgs)\n\n{MSG_DEFINITIONS[n].strip()}\n',
        '_laser_type_name': n,
        '_laser_fields': spec.fields,
    }
    for c in spec.constants:
        ns[c.name] = c.python_value
    cls = type(n.split('/')[-1], (MessageBase,), ns)
    _CLASSES[n] = cls
    return cls


class _Missing:
    __slots__ = ()

    def __repr__(self) -> str:
        return '<default>'


_MISSING = _Missing()


# ----------------------------------------------------------------------------------------
# CDR codec (XCDR1 / plain CDR; alignment relative to the start of the payload)

Writer = Callable[[bytearray, Any], None]
Reader = Callable[[memoryview, int], tuple[Any, int]]

_WRITERS: dict[str, Writer] = {}
_READERS: dict[tuple[str, str], Reader] = {}


def _pad(buf: bytearray, align: int) -> None:
    r = (len(buf) - 4) & (align - 1)
    if r:
        buf.extend(b'\x00' * (align - r))


def _prim_bytes(value: Any, base: str, count: int | None) -> tuple[bytes, int]:
    """Pack a sequence of primitives little-endian; returns (bytes, number of elements)."""
    code, size, tc, dt = PRIMITIVES[base]
    if base == 'byte':
        if isinstance(value, (bytes, bytearray, memoryview)):
            b = bytes(value)
        else:
            b = b''.join(v if isinstance(v, (bytes, bytearray)) else bytes([int(v)]) for v in value)
        return b, len(b)
    if isinstance(value, (bytes, bytearray, memoryview)) and size == 1:
        b = bytes(value)
        return b, len(b)
    if isinstance(value, np.ndarray):
        arr = value.astype(np.dtype(dt).newbyteorder('<'), copy=False).ravel()
        if base != 'bool' and dt.startswith(('int', 'uint')) and value.dtype.kind == 'f':
            raise TypeError(f'{base} sequence given float data')
        return arr.tobytes(), arr.size
    if isinstance(value, array.array) and value.typecode == tc and not _BIG_ENDIAN_HOST:
        return value.tobytes(), len(value)
    seq = list(value)
    if base == 'bool':
        return bytes(1 if v else 0 for v in seq), len(seq)
    return struct.pack(f'<{len(seq)}{code}', *seq), len(seq)


def _make_scalar_writer(ft: FieldType) -> Writer:
    base = ft.base
    if ft.is_message:
        return _writer_for(base)
    if ft.is_string:
        bound = ft.string_bound

        def write_string(buf: bytearray, v: Any) -> None:
            b = v.encode('utf-8')
            if bound and len(b) > bound:
                raise ValueError(f'string longer than its bound {bound}')
            _pad(buf, 4)
            buf += struct.pack('<I', len(b) + 1)
            buf += b
            buf.append(0)

        return write_string
    if base == 'byte':

        def write_byte(buf: bytearray, v: Any) -> None:
            if isinstance(v, (bytes, bytearray)):
                if len(v) != 1:
                    raise ValueError('byte field needs exactly one byte')
                buf += v
            else:
                buf.append(int(v))

        return write_byte
    if base == 'bool':

        def write_bool(buf: bytearray, v: Any) -> None:
            buf.append(1 if v else 0)

        return write_bool
    st = struct.Struct('<' + PRIMITIVES[base][0])
    size = st.size
    pack = st.pack

    def write_prim(buf: bytearray, v: Any) -> None:
        r = (len(buf) - 4) & (size - 1)
        if r:
            buf.extend(b'\x00' * (size - r))
        buf += pack(v)

    return write_prim


def _make_field_writer(fname: str, ft: FieldType) -> Writer:
    if ft.array is None:
        inner = _make_scalar_writer(ft)
        return inner
    fixed = ft.array == 'fixed'
    n_fixed = ft.size
    bound = 0 if fixed else ft.size

    def write_length(buf: bytearray, n: int) -> None:
        # a fixed array checks its size and writes none; a sequence checks its bound, writes n
        if fixed:
            if n != n_fixed:
                raise ValueError(f'array needs {n_fixed} elements, got {n}')
        else:
            if bound and n > bound:
                raise ValueError(f'sequence longer than its bound {bound}')
            _pad(buf, 4)
            buf += struct.pack('<I', n)

    if ft.is_primitive:
        size = PRIMITIVES[ft.base][1]
        base = ft.base

        def write_prim_array(buf: bytearray, v: Any) -> None:
            data, n = _prim_bytes(v, base, None)
            write_length(buf, n)
            if n:
                _pad(buf, size)
                buf += data

        return write_prim_array
    el = _make_scalar_writer(FieldType(ft.base, ft.string_bound))

    def write_array(buf: bytearray, v: Any) -> None:
        items = list(v)
        write_length(buf, len(items))
        for item in items:
            el(buf, item)

    return write_array


def _writer_for(name: str) -> Writer:
    w = _WRITERS.get(name)
    if w is not None:
        return w
    spec = get_spec(name)
    parts: list[tuple[str, Writer]] = []
    empty = not spec.fields

    def write_msg(buf: bytearray, msg: Any) -> None:
        if empty:  # empty messages carry one uint8 on the wire
            buf.append(0)
        for fname, fw in parts:
            try:
                fw(buf, getattr(msg, fname))
            except _FieldError:
                raise
            except Exception as e:  # noqa: BLE001
                raise _FieldError(f'{name}.{fname}: {e}') from e

    _WRITERS[name] = write_msg  # before compiling parts: recursive types
    parts.extend((f, _make_field_writer(f, ft)) for f, ft in spec.fields)
    return write_msg


class _FieldError(TypeError):
    pass


class SerializationError(TypeError):
    """A message field holds a value that cannot be encoded as its ROS type."""


def serialize(msg: Any, type_name: str | None = None) -> bytes:
    """Encode a message (ours, or any object with the right attributes) as CDR, with the
    4-byte encapsulation header and without trailing padding (= rosbags' serialize_cdr)."""
    name = normalize_type_name(type_name) if type_name else type_name_of(msg)
    if name is None:
        raise TypeError(f'cannot tell the ROS type of {type(msg).__name__}; pass type_name')
    buf = bytearray(CDR_LE_HEADER)
    try:
        _writer_for(name)(buf, msg)
    except _FieldError as e:
        raise SerializationError(str(e)) from e.__cause__
    return bytes(buf)


# ---- reading


def _make_scalar_reader(ft: FieldType, e: str) -> Reader:
    base = ft.base
    if ft.is_message:
        return _reader_for(base, e)
    if ft.is_string:
        u32 = struct.Struct(e + 'I').unpack_from
        bound = ft.string_bound

        def read_string(mv: memoryview, off: int) -> tuple[str, int]:
            off += (-off) & 3
            (n,) = u32(mv, off)
            off += 4
            end = off + n
            if n == 0 or end > len(mv):
                raise DeserializationError(f'string of length {n} does not fit')
            if mv[end - 1] != 0:
                raise DeserializationError('string not NUL-terminated')
            s = bytes(mv[off : end - 1]).decode('utf-8')
            if bound and len(s) > bound:
                raise DeserializationError(f'string longer than its bound {bound}')
            return s, end

        return read_string
    if base == 'byte':

        def read_byte(mv: memoryview, off: int) -> tuple[bytes, int]:
            if off >= len(mv):
                raise DeserializationError('truncated')
            return bytes(mv[off : off + 1]), off + 1

        return read_byte
    if base == 'bool':

        def read_bool(mv: memoryview, off: int) -> tuple[bool, int]:
            if off >= len(mv):
                raise DeserializationError('truncated')
            b = mv[off]
            if b > 1:
                raise DeserializationError(f'bool byte {b}')
            return bool(b), off + 1

        return read_bool
    st = struct.Struct(e + PRIMITIVES[base][0])
    size = st.size
    unpack = st.unpack_from

    def read_prim(mv: memoryview, off: int) -> tuple[Any, int]:
        off += (-off) & (size - 1)
        return unpack(mv, off)[0], off + size

    return read_prim


def _make_field_reader(ft: FieldType, e: str) -> Reader:
    if ft.array is None:
        return _make_scalar_reader(ft, e)
    fixed = ft.array == 'fixed'
    n_fixed = ft.size
    bound = 0 if fixed else ft.size
    u32 = struct.Struct(e + 'I').unpack_from
    swap = (e == '>') != _BIG_ENDIAN_HOST

    def read_count(mv: memoryview, off: int, min_size: int) -> tuple[int, int]:
        if fixed:
            return n_fixed, off
        off += (-off) & 3
        (n,) = u32(mv, off)
        off += 4
        if bound and n > bound:
            raise DeserializationError(f'sequence of {n} exceeds its bound {bound}')
        if n * min_size > len(mv) - off:
            raise DeserializationError(f'sequence of {n} elements does not fit in the payload')
        return n, off

    if ft.is_primitive:
        base = ft.base
        code, size, tc, dt = PRIMITIVES[base]

        def read_prim_array(mv: memoryview, off: int) -> tuple[Any, int]:
            n, off = read_count(mv, off, size)
            if n:
                off += (-off) & (size - 1)
            end = off + n * size
            if end > len(mv):
                raise DeserializationError('array does not fit in the payload')
            raw = mv[off:end]
            if base == 'byte':
                val: Any = [bytes((b,)) for b in raw]
            elif base == 'bool':
                if any(b > 1 for b in raw):
                    raise DeserializationError('bool byte > 1')
                val = [bool(b) for b in raw] if not fixed else np.frombuffer(raw, np.bool_).copy()
            elif fixed:
                arr = np.frombuffer(raw, dtype=np.dtype(dt).newbyteorder(e))
                val = arr.astype(np.dtype(dt))  # copy in native order
            else:
                val = array.array(tc)
                val.frombytes(raw)
                if swap and size > 1:
                    val.byteswap()
            return val, end

        return read_prim_array

    el = _make_scalar_reader(FieldType(ft.base, ft.string_bound), e)
    min_size = 4 if ft.is_string else 1

    def read_array(mv: memoryview, off: int) -> tuple[list, int]:
        n, off = read_count(mv, off, min_size)
        out = []
        for _ in range(n):
            v, off = el(mv, off)
            out.append(v)
        return out, off

    return read_array


def _reader_for(name: str, e: str) -> Reader:
    key = (name, e)
    r = _READERS.get(key)
    if r is not None:
        return r
    spec = get_spec(name)
    cls = get_class(name)
    parts: list[tuple[str, Reader]] = []
    empty = not spec.fields

    def read_msg(mv: memoryview, off: int) -> tuple[Any, int]:
        msg = cls.__new__(cls)
        for fname, fr in parts:
            v, off = fr(mv, off)
            setattr(msg, fname, v)
        if empty:
            off += 1
        return msg, off

    _READERS[key] = read_msg
    parts.extend((f, _make_field_reader(ft, e)) for f, ft in spec.fields)
    return read_msg


def deserialize(data: bytes | bytearray | memoryview, type_name: Any) -> Any:
    """Decode CDR bytes (with the 4-byte encapsulation header) into our message class.
    Raises DeserializationError on anything malformed (never a bare struct.error)."""
    name = normalize_type_name(type_name)
    mv = memoryview(data)
    if mv.ndim != 1 or mv.itemsize != 1:
        mv = mv.cast('B')
    if len(mv) < 4:
        raise DeserializationError(f'{name}: {len(mv)} bytes, shorter than the CDR header')
    kind = mv[1]
    if mv[0] != 0 or kind not in (0, 1):
        raise DeserializationError(
            f'{name}: encapsulation {bytes(mv[:2]).hex()} is not plain CDR (XCDR1)'
        )
    e = '<' if kind == 1 else '>'
    try:
        msg, _ = _reader_for(name, e)(mv[4:], 0)
    except DeserializationError as exc:
        raise DeserializationError(f'{name}: {exc}') from None
    except (struct.error, UnicodeDecodeError, IndexError, ValueError) as exc:
        reason = 'truncated payload' if isinstance(exc, struct.error) else str(exc)
        raise DeserializationError(f'{name}: {reason}') from None
    return msg
