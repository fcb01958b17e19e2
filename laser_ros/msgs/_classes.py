"""The Python message classes of `laser_ros.msgs`, made for rosbags' typestore.

rosbags' own classes are dataclasses that must be given every field; node code builds messages
as `T()` and fills them, or `T(position=[...])`, as with rclpy. The classes made here:

* take any subset of keyword arguments (a typo is a TypeError, as in rclpy); a missing field
  gets its default: 0, 0.0, False, '', a default nested message, an empty sequence, a zeroed
  fixed-size array;
* hold every field in the form rosbags' CDR codec reads, so `serialize` hands them to rosbags
  as they are. A field that needs converting is a property that converts when it is set:
  numeric arrays become contiguous numpy arrays of the field's dtype (lists, tuples,
  array.array, bytes and other numpy arrays are accepted), a `byte` becomes 1-byte bytes as in
  rclpy (`_Byte`, which rosbags' packer reads as an int), bounded strings and sequences and
  fixed-size arrays check their length. A value that cannot be converted raises
  SerializationError naming the field;
* are what rosbags' decoder builds: it calls `T(*values)` with every field in order, which
  stores them as given (numeric arrays are then views of the received bytes).

`adopt` rebuilds any object with the right fields (a rclpy or rosbags message, or one of ours
holding a wrong value) as one of these classes, checking every value on the way.
"""

from __future__ import annotations

import operator
from functools import lru_cache
from typing import Any, Callable

import numpy as np
from rosbags.serde.utils import ndtype

from ._names import FieldType, MsgSpec, SerializationError

_INT_RANGE = {
    f'{u}int{b}': ((0, 2**b - 1) if u else (-(2 ** (b - 1)), 2 ** (b - 1) - 1))
    for u in ('', 'u')
    for b in (8, 16, 32, 64)
}
_INT_RANGE['char'] = (0, 255)
_KIND = {'U': 'str', 'S': 'bytes', 'O': 'object', 'c': 'complex', 'M': 'datetime', 'V': 'void'}


class _Bad(ValueError):
    """Why a value does not fit its field (SerializationError adds the field's name)."""


class _Missing:
    __slots__ = ()

    def __repr__(self) -> str:
        return '<default>'


_M = _Missing()


class _Byte(bytes):
    """A ROS `byte` value: 1-byte bytes, as rclpy has it, that rosbags' packer (struct 'b')
    reads as the signed int it writes."""

    __slots__ = ()

    def __index__(self) -> int:
        v = self[0]
        return v - 256 if v > 127 else v


def to_byte(v: Any) -> _Byte:
    """1-byte bytes, or an int in -128..255 (what rosbags' decoder gives), as a `_Byte`."""
    if type(v) is _Byte:
        return v
    if isinstance(v, (bytes, bytearray)):
        if len(v) != 1:
            raise _Bad(f'byte field needs exactly one byte, got {len(v)}')
        return _Byte(v)
    try:
        i = operator.index(v)
    except TypeError:
        raise _Bad(f'byte field given {type(v).__name__}') from None
    if not -128 <= i <= 255:
        raise _Bad(f'byte value {i} out of range')
    return _Byte((i & 0xFF,))


def _as_array(v: Any, dt: np.dtype, text: str) -> np.ndarray:
    if isinstance(v, (bytes, bytearray, memoryview)) and dt.itemsize == 1:
        a = np.frombuffer(v, np.uint8)
    else:
        try:
            a = np.asarray(v)
        except (TypeError, ValueError) as e:
            raise _Bad(f'{text} given {type(v).__name__}: {e}') from None
    if a.dtype.kind == 'S' and a.dtype.itemsize == 1 and dt.itemsize == 1:
        a = a.view(np.uint8)  # rclpy's byte[]: a list of 1-byte bytes
    if a.size == 0:
        return np.empty(0, dt)
    if a.ndim != 1:
        raise _Bad(f'{text} needs a flat sequence, got shape {a.shape}')
    kind = a.dtype.kind
    if kind not in 'biuf':
        raise _Bad(f'{text} given {_KIND.get(kind, kind)} values')
    if dt.kind in 'iu':
        if kind == 'f':
            raise _Bad(f'{text} given float values')
        if not np.can_cast(a.dtype, dt):
            info = np.iinfo(dt)
            if a.min() < info.min or a.max() > info.max:
                raise _Bad(f'{text} given a value out of range')
    return np.ascontiguousarray(a, dtype=dt)


def _check_length(n: int, ft: FieldType) -> None:
    if ft.array == 'fixed':
        if n != ft.size:
            raise _Bad(f'array needs {ft.size} elements, got {n}')
    elif ft.size and n > ft.size:
        raise _Bad(f'sequence of {n} exceeds its bound {ft.size}')


@lru_cache(maxsize=None)
def converter(ft: FieldType) -> Callable[[Any], Any] | None:
    """The function a value of field type `ft` goes through when set (raises _Bad), or None
    when rosbags takes the value as given."""
    if ft.is_primitive and ft.array:
        dt, text = np.dtype(ndtype(ft.base)), ft.text()

        def convert_array(v: Any) -> np.ndarray:
            if (
                type(v) is not np.ndarray
                or v.dtype != dt
                or not v.flags.c_contiguous
                or v.ndim != 1
            ):
                v = _as_array(v, dt, text)
            _check_length(len(v), ft)
            return v

        return convert_array
    if ft.array:
        text = ft.text()

        def convert_list(v: Any) -> list:
            if isinstance(v, (str, bytes)):  # iterable, but never a sequence of strings here
                raise _Bad(f'{text} given {type(v).__name__}')
            try:
                v = list(v)
            except TypeError:
                raise _Bad(f'{text} given {type(v).__name__}') from None
            _check_length(len(v), ft)
            return v

        return convert_list
    if ft.base == 'byte':
        return to_byte
    if ft.is_string and ft.string_bound:
        return lambda v: _check_string(v, ft.string_bound)
    return None


def _check_string(v: Any, bound: int = 0) -> str:
    if not isinstance(v, str):
        raise _Bad(f'string field given {type(v).__name__}')
    if bound and len(v.encode()) > bound:
        raise _Bad(f'string longer than its bound {bound}')
    return v


def _checked(convert: Callable[[Any], Any], where: str) -> Callable[[Any], Any]:
    def set_value(v: Any) -> Any:
        try:
            return convert(v)
        except _Bad as e:
            raise SerializationError(f'{where}: {e}') from None

    return set_value


def _value_eq(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        try:
            return bool(np.array_equal(np.asarray(a), np.asarray(b)))
        except (TypeError, ValueError):
            return False
    return a == b


class MessageBase:
    """Base of the message classes (rclpy-like equality and repr)."""

    __slots__ = ()
    __msgtype__: str = ''
    _fields: tuple[str, ...] = ()

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_value_eq(getattr(self, f), getattr(other, f)) for f in self._fields)

    __hash__ = None  # type: ignore[assignment]  # mutable, as rclpy's messages

    def __repr__(self) -> str:
        pkg, sub, base = self.__msgtype__.split('/')
        args = ', '.join(f'{f}={getattr(self, f)!r}' for f in self._fields)
        return f'{pkg}.{sub}.{base}({args})'


def _default(ft: FieldType, key: str, env: dict[str, Any], classes: dict[str, type]) -> str:
    """Source text of field type `ft`'s default value (names it needs go into `env`)."""
    n = ft.size
    if ft.array is None:
        if ft.is_message:
            env[f'_C_{key}'] = classes[ft.base]
            return f'_C_{key}()'
        if ft.base == 'byte':
            env['_B0'] = _Byte(b'\x00')
            return '_B0'
        return {'string': "''", 'bool': 'False', 'float32': '0.0', 'float64': '0.0'}.get(
            ft.base, '0'
        )
    if ft.is_primitive:
        dt = np.dtype(ndtype(ft.base))
        if ft.array == 'fixed':
            env[f'_Z_{key}'] = lambda: np.zeros(n, dt)
            return f'_Z_{key}()'
        # one read-only empty array, shared by every default message: it has nothing to change
        empty = np.empty(0, dt)
        empty.flags.writeable = False
        env[f'_E_{key}'] = empty
        return f'_E_{key}'
    if ft.array == 'sequence':
        return '[]'
    if ft.is_string:
        return f"[''] * {n}"
    env[f'_C_{key}'] = classes[ft.base]
    return f'[_C_{key}() for _ in range({n})]'


def _init_source(spec: MsgSpec, env: dict[str, Any], classes: dict[str, type]) -> str:
    """The class's __init__: keyword arguments with defaults, or every field positionally (the
    decoder's call, stored as given)."""
    names = [f for f, _ in spec.fields]
    slots = [f'_{f}' if converter(ft) else f for f, ft in spec.fields]
    src = ['def __init__(self, *_values' + ''.join(f', {f}=_M' for f in names) + '):']
    src.append('    if _values:')
    src.append(f'        if len(_values) != {len(names)}:')
    src.append(f"            raise TypeError('{spec.name} takes keyword arguments')")
    if names:
        src.append(f'        {", ".join(names)}, = _values')
    for (f, ft), slot in zip(spec.fields, slots):
        value = '_to_byte(' + f + ')' if ft.base == 'byte' and not ft.array else f
        src.append(f'        self.{slot} = {value}')
    src.append('        return')
    for (f, ft), slot in zip(spec.fields, slots):
        given = f'_V_{f}({f})' if slot != f else f
        if slot != f:
            env[f'_V_{f}'] = _checked(converter(ft), f'{spec.name}.{f}')
        src.append(f'    self.{slot} = {_default(ft, f, env, classes)} if {f} is _M else {given}')
    return '\n'.join(src)


def _field_property(slot: str, set_value: Callable[[Any], Any]) -> property:
    def fset(self: Any, v: Any) -> None:
        object.__setattr__(self, slot, set_value(v))

    return property(operator.attrgetter(slot), fset)


def make_class(spec: MsgSpec, doc: str, classes: dict[str, type]) -> type:
    """The message class of `spec` (its nested types already in `classes`)."""
    env: dict[str, Any] = {'_M': _M, '_to_byte': to_byte}
    exec(_init_source(spec, env, classes), env)  # noqa: S102  (a generated __init__ is the fast one)
    ns: dict[str, Any] = {
        '__slots__': tuple(f'_{f}' if converter(ft) else f for f, ft in spec.fields),
        '__init__': env['__init__'],
        '__module__': 'laser_ros.msgs',
        '__qualname__': spec.name.split('/')[-1],
        '__doc__': f'{spec.name} (laser_ros.msgs, on rosbags\' typestore)\n\n{doc.strip()}\n',
        '__msgtype__': spec.name,
        '_fields': tuple(f for f, _ in spec.fields),
    }
    for f, ft in spec.fields:
        if converter(ft):
            ns[f] = _field_property(f'_{f}', _checked(converter(ft), f'{spec.name}.{f}'))
    for cname, ctype, value in spec.constants:
        ns[cname] = to_byte(value) if ctype == 'byte' else value
    return type(spec.name.split('/')[-1], (MessageBase,), ns)


def _check_scalar(v: Any, ft: FieldType) -> Any:
    base = ft.base
    if base == 'string':
        return _check_string(v, ft.string_bound)
    if base == 'byte':
        return to_byte(v)
    if base == 'bool':
        return bool(v)
    if base.startswith('float'):
        try:
            return float(v)
        except (TypeError, ValueError):
            raise _Bad(f'{base} field given {type(v).__name__}') from None
    try:
        i = operator.index(v)
    except TypeError:
        raise _Bad(f'{base} field given {type(v).__name__}') from None
    lo, hi = _INT_RANGE[base]
    if not lo <= i <= hi:
        raise _Bad(f'{base} value {i} out of range')
    return i


def _adopt_field(v: Any, ft: FieldType, specs: dict, classes: dict, where: str) -> Any:
    if ft.is_primitive and ft.array:
        return converter(ft)(v)
    if ft.array is None:
        return adopt(v, ft.base, specs, classes, where) if ft.is_message else _check_scalar(v, ft)
    items = converter(ft)(v)
    if ft.is_message:
        return [adopt(x, ft.base, specs, classes, f'{where}[{i}]') for i, x in enumerate(items)]
    return [_check_scalar(x, FieldType(ft.base, ft.string_bound)) for x in items]


def adopt(
    obj: Any, name: str, specs: dict[str, MsgSpec], classes: dict[str, type], path: str
) -> Any:
    """`obj` (any object with the fields of type `name`) rebuilt as our class of `name`, every
    value checked; one that cannot be encoded raises SerializationError naming its field
    (`path` is where `obj` is, e.g. 'pkg/msg/T.points[2]')."""
    kw = {}
    for f, ft in specs[name].fields:
        where = f'{path}.{f}'
        try:
            v = getattr(obj, f)
        except AttributeError:
            raise SerializationError(
                f'{where}: missing ({type(obj).__name__} has no such field)'
            ) from None
        try:
            kw[f] = _adopt_field(v, ft, specs, classes, where)
        except _Bad as e:
            raise SerializationError(f'{where}: {e}') from None
    return classes[name](**kw)
