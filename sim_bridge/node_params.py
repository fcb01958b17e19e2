"""The parameter tables of the sim_bridge nodes (bridge, recorder): one :class:`Param` per
parameter, declared with its type, range and read-only flag, and the ``--help`` it gives."""

from __future__ import annotations

import sys
from typing import Any, NamedTuple

from laser_ros.comm import ParameterError, parse_ros_args


class Param(NamedTuple):
    """One parameter: its default, type, description, accepted range (inclusive; None: open)
    and whether it may change at run time (``live``; else it is declared read-only)."""

    default: Any
    type: Any
    description: str
    min: float | None = None
    max: float | None = None
    live: bool = False
    choices: tuple[Any, ...] | None = None


INT64_MAX = 2**63 - 1
# the longest wait a run can mean (an hour, a day); a larger one is a typo, NaN/inf a bug
MAX_SECONDS = 86_400.0


def range_text(p: Param) -> str:
    """'>= 0', '0.001..86400', '' (no range)."""
    if p.choices is not None:
        return ' | '.join(map(str, p.choices))
    if p.min is None and p.max is None:
        return ''
    fmt = (lambda x: f'{x:g}') if p.type is float else (lambda x: str(int(x)))
    if p.max is None or (p.type is int and p.max == INT64_MAX):
        return f'>= {fmt(p.min)}'
    if p.min is None:
        return f'<= {fmt(p.max)}'
    return f'{fmt(p.min)}..{fmt(p.max)}'


def declare_checked(node: Any, table: dict[str, Param]) -> dict[str, Any]:
    """Declare every parameter of ``table`` with its descriptor (type, description, range,
    read-only unless ``live``); the node refuses a non-finite or out-of-range value with
    ParameterError (one line naming it, exit status 1) before anything starts. A topic
    parameter must name a topic."""
    out = {}
    for name, p in table.items():
        out[name] = node.declare_parameter(
            name,
            p.default,
            p.type,
            description=p.description,
            read_only=not p.live,
            min=p.min,
            max=p.max,
            choices=p.choices,
        )
        if name.endswith('_topic') and not str(out[name]).strip():
            raise ParameterError(
                f"parameter '{name}' of node '{node.fully_qualified_name}' "
                'must name a topic, got an empty string',
                name,
            )
    return out


def type_name(t: Any) -> str:
    return {bool: 'bool', int: 'int', float: 'double', str: 'string'}.get(t, str(t))


def parameters_help(prog: str, doc: str, table: dict[str, Param]) -> str:
    """``--help``: what the node does, then every parameter with its type, default, range and
    whether it can change at run time."""
    lines = [
        f'usage: {prog} [--ros-args -p NAME:=VALUE ... [--params-file FILE] [-r FROM:=TO]]',
        '',
        doc.strip().split('\n\n')[0],
        '',
        'parameters (NAME (TYPE, default, range, read-only | live): description):',
    ]
    for name, p in table.items():
        rng = range_text(p)
        lines.append(
            f'  {name} ({type_name(p.type)}, default {p.default!r}'
            + (f', {rng}' if rng else '')
            + (', live' if p.live else ', read-only')
            + f'): {p.description}'
        )
    return '\n'.join(lines) + '\n'


def command_line_manners(prog: str, doc: str, table: dict[str, Param], argv: list[str]) -> bool:
    """``--help``/``-h`` (outside ``--ros-args``): print the parameters, return True (exit 0).
    A ``-p x:=y`` outside ``--ros-args`` would be silently ignored: warn (one line)."""
    rest = parse_ros_args(list(argv)).non_ros_args[1:]
    if '-h' in rest or '--help' in rest:
        sys.stdout.write(parameters_help(prog, doc, table))
        return True
    for i, a in enumerate(rest):
        if a in ('-p', '--param'):
            given = ' '.join(rest[i : i + 2])
            print(
                f"warning: '{given}' is outside --ros-args and ignored: use "
                f"{prog} --ros-args {given}",
                file=sys.stderr,
                flush=True,
            )
    return False
