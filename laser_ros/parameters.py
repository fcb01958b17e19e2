"""Parameter tables of the nodes, in one format: ``name -> (default, type, description[, extras])``,
``extras`` being ``read_only``, ``min``, ``max``, ``choices`` (what ``declare_parameter`` takes).
From a table come the declarations (type, range, read-only checked by the node), the ``--help``
text, the parameter table of docs/ros.md, and the entry point's command-line manners (``--help``
exits 0; ``-p`` outside ``--ros-args``, which ROS ignores, warns)."""

from __future__ import annotations

import os
import sys
from typing import Any


def _extras(entry: tuple[Any, ...]) -> dict[str, Any]:
    return dict(entry[3]) if len(entry) > 3 else {}


def declare_parameters(node: Any, table: dict[str, tuple[Any, ...]]) -> dict[str, Any]:
    """Declare every parameter of ``table`` (``name -> (default, type, description[, extras])``,
    extras: ``read_only``, ``min``, ``max``, ``choices``) on ``node``; returns {name: value}."""
    return {k: node.declare_parameter(k, e[0], e[1], e[2], **_extras(e)) for k, e in table.items()}


def parameter_rows(table: dict[str, tuple[Any, ...]]) -> list[dict[str, str]]:
    """Per parameter: name, type, default, range, changes ('live' / 'read-only'), description."""
    from laser_ros.comm import params as P
    from laser_ros.comm.node import _Declared, range_text

    rows = []
    for name, e in table.items():
        x = _extras(e)
        ptype = P.normalize_type(e[1])
        d = _Declared(
            ptype,
            e[0],
            e[2],
            bool(x.get('read_only')),
            x.get('min'),
            x.get('max'),
            tuple(x['choices']) if 'choices' in x else None,
            e[0],
        )
        default = e[0]
        text = (
            ('true' if default else 'false')
            if isinstance(default, bool)
            else (f"'{default}'" if isinstance(default, str) else repr(default))
        )
        if name == 'checkpoint':
            text = "'<package>/policies/cube-single-play-task2'"  # not this machine's path
        rows.append(
            {
                'name': name,
                'type': ptype,
                'default': text,
                'range': range_text(d),
                'changes': 'read-only' if d.read_only else 'live',
                'description': e[2],
            }
        )
    return rows


def parameter_help(prog: str, table: dict[str, tuple[Any, ...]], doc: str = '') -> str:
    """The --help text: usage, ``doc``'s first paragraph (what the node does) and every parameter
    with type, default, range, live/read-only."""
    lines = [f'usage: {prog} [--help] [--ros-args -p NAME:=VALUE ... | --params-file FILE]', '']
    if doc.strip():
        lines += [doc.strip().split('\n\n')[0], '']
    lines.append(
        'parameters (set with --ros-args -p NAME:=VALUE; "live": also with ros2 param set):'
    )
    for r in parameter_rows(table):
        rng = f', {r["range"]}' if r['range'] else ''
        lines.append(f'  {r["name"]} ({r["type"]}, default {r["default"]}{rng}, {r["changes"]})')
        lines.append(f'      {r["description"]}')
    return '\n'.join(lines)


def parameter_table_markdown(table: dict[str, tuple[Any, ...]]) -> str:
    """The parameter table of docs/ros.md, generated from the descriptors (so it cannot drift)."""
    out = [
        '| parameter | type | default | range | changes | description |',
        '|---|---|---|---|---|---|',
    ]
    for r in parameter_rows(table):
        desc = r['description'].replace('|', '\\|')
        out.append(
            f"| `{r['name']}` | {r['type']} | `{r['default']}` | {r['range']} | "
            f"{r['changes']} | {desc} |"
        )
    return '\n'.join(out)


def print_and_exit(text: str) -> None:
    """Print ``text`` and exit 0, also when the reader has gone (``--help | head -1``): a closed
    pipe is the reader's choice, not an error, and must not end in a BrokenPipeError traceback."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        # stdout's buffer still holds text: point it at /dev/null so the exit's flush is quiet
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    raise SystemExit(0)


def handle_command_line(
    argv: list[str], prog: str, table: dict[str, tuple[Any, ...]], doc: str = ''
) -> None:
    """Node entry-point manners: ``--help``/``-h`` (outside --ros-args) prints the parameters
    and exits 0 (``--help-markdown``: the docs table); ``-p x:=y`` or other arguments outside
    ``--ros-args`` are ignored by ROS, so each gets a one-line warning on stderr."""
    from laser_ros.comm import parse_ros_args

    rest = parse_ros_args(list(argv)).non_ros_args[1:]
    if '--help-markdown' in rest:
        print_and_exit(parameter_table_markdown(table))
    if '--help' in rest or '-h' in rest:
        print_and_exit(parameter_help(prog, table, doc))
    k = 0
    while k < len(rest):
        a = rest[k]
        if a in ('-p', '--param', '-r', '--remap', '--params-file') and k + 1 < len(rest):
            print(
                f"warning: '{a} {rest[k + 1]}' is outside --ros-args and is ignored; use "
                f'{prog} --ros-args {a} {rest[k + 1]}',
                file=sys.stderr,
                flush=True,
            )
            k += 2
            continue
        print(
            f"warning: argument {a!r} is ignored (parameters go after --ros-args; see "
            f'{prog} --help)',
            file=sys.stderr,
            flush=True,
        )
        k += 1
