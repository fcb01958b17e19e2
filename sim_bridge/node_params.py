"""The parameter tables of the sim_bridge nodes (bridge, recorder): one :class:`Param` per
parameter (type, range, live or read-only), declared and described through
:mod:`laser_ros.parameters` like every node's."""

from __future__ import annotations

from typing import Any, NamedTuple

from laser_ros.comm import ParameterError
from laser_ros.comm.node import INT64_MAX  # noqa: F401  (the int tables' open upper bound)
from laser_ros.parameters import declare_parameters, handle_command_line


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


# the longest wait a run can mean (an hour, a day); a larger one is a typo, NaN/inf a bug
MAX_SECONDS = 86_400.0


def as_table(table: dict[str, Param]) -> dict[str, tuple[Any, ...]]:
    """``table`` in the format of :mod:`laser_ros.parameters` (every node's declarations, --help
    and docs table come from there)."""
    out = {}
    for name, p in table.items():
        extras = {'read_only': not p.live, 'min': p.min, 'max': p.max, 'choices': p.choices}
        out[name] = (
            p.default,
            p.type,
            p.description,
            {k: v for k, v in extras.items() if v is not None},
        )
    return out


def declare_checked(node: Any, table: dict[str, Param]) -> dict[str, Any]:
    """Declare every parameter of ``table`` with its descriptor (type, description, range,
    read-only unless ``live``); the node refuses a non-finite or out-of-range value with
    ParameterError (one line naming it, exit status 1) before anything starts. A topic
    parameter must name a topic."""
    out = declare_parameters(node, as_table(table))
    for name, value in out.items():
        if name.endswith('_topic') and not str(value).strip():
            raise ParameterError(
                f"parameter '{name}' of node '{node.fully_qualified_name}' "
                'must name a topic, got an empty string',
                name,
            )
    return out


def command_line_manners(prog: str, doc: str, table: dict[str, Param], argv: list[str]) -> None:
    """``--help``/``-h`` (outside ``--ros-args``) prints what the node does and its parameters
    and exits 0; an argument outside ``--ros-args`` (ignored by ROS) gets a one-line warning."""
    handle_command_line(argv, prog, as_table(table), doc)
