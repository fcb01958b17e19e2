"""Declared parameter types and value checking (shared by both backends)."""

from __future__ import annotations

from typing import Any

# canonical type names (ROS ParameterType, short)
BOOL, INT, DOUBLE, STRING = 'bool', 'int', 'double', 'string'
BOOL_ARRAY, INT_ARRAY, DOUBLE_ARRAY, STRING_ARRAY = 'bool[]', 'int[]', 'double[]', 'string[]'
PARAMETER_TYPES = (BOOL, INT, DOUBLE, STRING, BOOL_ARRAY, INT_ARRAY, DOUBLE_ARRAY, STRING_ARRAY)

_ALIASES = {
    'bool': BOOL,
    'boolean': BOOL,
    'int': INT,
    'integer': INT,
    'int64': INT,
    'double': DOUBLE,
    'float': DOUBLE,
    'float64': DOUBLE,
    'str': STRING,
    'string': STRING,
    'bool[]': BOOL_ARRAY,
    'bool_array': BOOL_ARRAY,
    'int[]': INT_ARRAY,
    'integer_array': INT_ARRAY,
    'double[]': DOUBLE_ARRAY,
    'double_array': DOUBLE_ARRAY,
    'float[]': DOUBLE_ARRAY,
    'string[]': STRING_ARRAY,
    'string_array': STRING_ARRAY,
    'str[]': STRING_ARRAY,
}
_PY = {bool: BOOL, int: INT, float: DOUBLE, str: STRING}


class ParameterError(SystemExit):
    """An unknown, undeclared or ill-typed parameter. A `SystemExit`: uncaught, the process
    ends with this one-line message on stderr and exit status 1 (no traceback)."""

    def __init__(self, message: str, name: str = '') -> None:
        super().__init__(f'error: {message}')
        self.message = message
        self.name = name


def normalize_type(ptype: Any) -> str:
    """bool/int/float/str, list[float] etc., or a name ('double', 'int[]', ...)."""
    if isinstance(ptype, str):
        t = _ALIASES.get(ptype.strip().lower())
        if t is None:
            raise ValueError(
                f'unknown parameter type {ptype!r}; use one of {", ".join(PARAMETER_TYPES)}'
            )
        return t
    if ptype in _PY:
        return _PY[ptype]
    origin = getattr(ptype, '__origin__', None)
    args = getattr(ptype, '__args__', ())
    if origin in (list, tuple) and len(args) >= 1 and args[0] in _PY:
        return _PY[args[0]] + '[]'
    raise ValueError(f'unknown parameter type {ptype!r}; use one of {", ".join(PARAMETER_TYPES)}')


def type_of_value(value: Any) -> str | None:
    """The parameter type a Python value has (None for an empty list or no value)."""
    if isinstance(value, bool):
        return BOOL
    if isinstance(value, int):
        return INT
    if isinstance(value, float):
        return DOUBLE
    if isinstance(value, str):
        return STRING
    if isinstance(value, (list, tuple)):
        if not value:
            return None
        kinds = {type_of_value(v) for v in value}
        if kinds <= {INT, DOUBLE} and DOUBLE in kinds:
            return DOUBLE_ARRAY
        if len(kinds) == 1 and next(iter(kinds)) in (BOOL, INT, DOUBLE, STRING):
            return next(iter(kinds)) + '[]'
    return None


def describe_value(value: Any) -> str:
    t = type_of_value(value)
    if t is None:
        t = 'empty array' if isinstance(value, (list, tuple)) else type(value).__name__
    text = repr(value)
    if len(text) > 60:
        text = text[:57] + '...'
    return f'{text} ({t})'


def coerce(value: Any, ptype: str) -> Any:
    """Return `value` as `ptype` or raise TypeError. ints are accepted for doubles."""

    def scalar(v: Any, t: str) -> Any:
        if t == BOOL and isinstance(v, bool):
            return v
        if t == INT and isinstance(v, int) and not isinstance(v, bool):
            return int(v)
        if t == DOUBLE and isinstance(v, (int, float)) and not isinstance(v, bool):
            return float(v)
        if t == STRING and isinstance(v, str):
            return v
        raise TypeError(t)

    if ptype.endswith('[]'):
        if not isinstance(value, (list, tuple)):
            raise TypeError(ptype)
        return [scalar(v, ptype[:-2]) for v in value]
    return scalar(value, ptype)
