"""`ros2 run` command-line handling (rcl's `--ros-args`), the same on both backends.

Accepted inside `--ros-args ... [--]` sections (several sections allowed):

* `-p/--param [node:]name:=yaml_value`
* `--params-file FILE` (`<node fqn | pattern | /**>: {ros__parameters: {...}}`, nested
  namespaces allowed, later files and entries win; `-p` beats files)
* `-r/--remap [node:]from:=to`, `-r [node:]__ns:=/ns`, `-r [node:]__node:=name`
* `--log-level [name:=]level` (applied to our logger), and, accepted and ignored:
  `-e/--enclave X`, `--log-config-file X`, `--log-file-name X`,
  `--enable|--disable-{rosout,stdout,external-lib}-logs`

Everything outside the sections is returned in `non_ros_args` (program name first).
Errors raise `ArgumentError`, a `SystemExit` whose message is one line.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

from .names import RemapRule


class ArgumentError(SystemExit):
    """A malformed `--ros-args` command line (exits with a one-line message if uncaught)."""

    def __init__(self, message: str) -> None:
        super().__init__(f'error: {message}')
        self.message = message


@dataclass(frozen=True)
class ParamOverride:
    name: str
    value: Any
    node: str | None  # None: any node (a '-p name:=v' without prefix)
    source: str  # '-p name:=value' or 'FILE (key)'
    raw: str | None = None  # the text after ':=' for -p (used for string parameters)
    from_wildcard_file: bool = False  # file entry under '/**' or a pattern: not checked as unknown


@dataclass
class RosArgs:
    remaps: list[RemapRule] = field(default_factory=list)
    params: list[ParamOverride] = field(default_factory=list)  # -p, in order
    param_files: list[str] = field(default_factory=list)
    log_levels: dict[str | None, str] = field(default_factory=dict)
    enclave: str | None = None
    non_ros_args: list[str] = field(default_factory=list)
    ros_args: list[str] = field(default_factory=list)  # the tokens that were ROS arguments

    def rcl_args(self) -> list[str]:
        """The ROS arguments for rcl without the parameter ones (`-p`, `--params-file`):
        parameters are resolved and type-checked by laser_ros on both backends."""
        out = ['--ros-args']
        for r in self.remaps:
            out += ['-r', f'{r.node + ":" if r.node else ""}{r.from_}:={r.to}']
        for logger, level in self.log_levels.items():
            out += ['--log-level', f'{logger}:={level}' if logger else level]
        if self.enclave:
            out += ['-e', self.enclave]
        return out if len(out) > 1 else []

    def node_name_remap(self, original: str) -> str | None:
        for r in self.remaps:
            if r.from_ in ('__node', '__name') and r.applies_to(original):
                return r.to
        return None

    def namespace_remap(self, original: str) -> str | None:
        for r in self.remaps:
            if r.from_ == '__ns' and r.applies_to(original):
                return r.to
        return None


_FLAGS_NO_VALUE = {
    '--enable-rosout-logs',
    '--disable-rosout-logs',
    '--enable-stdout-logs',
    '--disable-stdout-logs',
    '--enable-external-lib-logs',
    '--disable-external-lib-logs',
}
_IGNORED_WITH_VALUE = {'-e', '--enclave', '--log-config-file', '--log-file-name'}
_LOG_LEVELS = {'debug', 'info', 'warn', 'warning', 'error', 'fatal', 'unset'}


def _split_assignment(text: str, opt: str) -> tuple[str | None, str, str]:
    if ':=' not in text:
        raise ArgumentError(f'{opt} {text!r}: expected [node:]name:=value')
    lhs, rhs = text.split(':=', 1)
    for prefix in ('rostopic://', 'rosservice://'):
        if lhs.startswith(prefix):
            lhs = lhs[len(prefix) :]
    node = None
    if ':' in lhs:
        node, lhs = lhs.rsplit(':', 1)
        if not node:
            node = None
    if not lhs:
        raise ArgumentError(f'{opt} {text!r}: empty name before :=')
    return node, lhs, rhs


def parse_yaml_value(text: str) -> Any:
    """A parameter value as rcl reads `-p name:=value`: YAML, so `1` is an int, `1.0` a
    double, `true` a bool, `[1, 2]` an int array, anything else a string."""
    import yaml

    if text == '':
        return ''
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if value is None:
        return text
    if isinstance(value, (bool, int, float, str, list)):
        return value
    return text  # dates, mappings...: keep the text


def parse_ros_args(argv: list[str] | None) -> RosArgs:
    """Parse a full argv (program name first, like sys.argv)."""
    out = RosArgs()
    if not argv:
        return out
    argv = [str(a) for a in argv]
    out.non_ros_args.append(argv[0])
    i = 1
    in_ros = False
    n = len(argv)

    def value_of(opt: str) -> str:
        nonlocal i
        if i + 1 >= n:
            raise ArgumentError(f'{opt} needs a value')
        i += 1
        out.ros_args.append(argv[i])
        return argv[i]

    while i < n:
        a = argv[i]
        if not in_ros:
            if a == '--ros-args':
                in_ros = True
                out.ros_args.append(a)
            else:
                out.non_ros_args.append(a)
            i += 1
            continue
        if a == '--':
            in_ros = False
            out.ros_args.append(a)
            i += 1
            continue
        out.ros_args.append(a)
        if a == '--ros-args':
            pass
        elif a in ('-p', '--param'):
            text = value_of(a)
            node, name, raw = _split_assignment(text, a)
            out.params.append(
                ParamOverride(name, parse_yaml_value(raw), node, f'-p {text}', raw=raw)
            )
        elif a in ('-r', '--remap'):
            text = value_of(a)
            node, frm, to = _split_assignment(text, a)
            if not to:
                raise ArgumentError(f'{a} {text!r}: empty replacement after :=')
            out.remaps.append(RemapRule(frm, to, node))
        elif a == '--params-file':
            out.param_files.append(value_of(a))
        elif a == '--log-level':
            text = value_of(a)
            if ':=' in text:
                logger, level = text.split(':=', 1)
            else:
                logger, level = None, text
            if level.lower() not in _LOG_LEVELS:
                raise ArgumentError(
                    f'--log-level {text!r}: level must be one of debug, info, warn, error, fatal'
                )
            out.log_levels[logger] = level.lower()
        elif a in _IGNORED_WITH_VALUE:
            v = value_of(a)
            if a in ('-e', '--enclave'):
                out.enclave = v
        elif a in _FLAGS_NO_VALUE:
            pass
        else:
            raise ArgumentError(
                f'unknown ROS argument {a!r} after --ros-args (end the ROS arguments with --)'
            )
        i += 1
    return out


# ---- params files


def _flatten(prefix: str, d: Any, out: dict[str, Any]) -> None:
    if isinstance(d, dict):
        for k, v in d.items():
            _flatten(f'{prefix}.{k}' if prefix else str(k), v, out)
    else:
        out[prefix] = d


def load_params_file(path: str) -> list[tuple[str, dict[str, Any]]]:
    """[(node key, {param: value})] in file order. Keys are as written, with a leading '/'."""
    import yaml

    try:
        with open(path, encoding='utf-8') as f:
            doc = yaml.safe_load(f)
    except OSError as e:
        raise ArgumentError(f'--params-file {path}: {e.strerror or e}') from None
    except yaml.YAMLError as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else 'bad YAML'
        raise ArgumentError(f'--params-file {path}: not valid YAML ({first})') from None
    if doc is None:
        return []
    if not isinstance(doc, dict):
        raise ArgumentError(f'--params-file {path}: expected a mapping of node names')
    entries: list[tuple[str, dict[str, Any]]] = []

    def walk(path_key: str, d: Any) -> None:
        if not isinstance(d, dict):
            raise ArgumentError(f'--params-file {path}: {path_key!r} is not a mapping')
        for k, v in d.items():
            key = f'{path_key}/{k}'.replace('//', '/')
            if k == 'ros__parameters':
                params: dict[str, Any] = {}
                _flatten('', v if v is not None else {}, params)
                entries.append((path_key or '/', params))
            else:
                walk(key if str(k).startswith('/') or path_key else '/' + str(k), v)

    for k, v in doc.items():
        k = str(k)
        walk(k if k.startswith('/') else '/' + k, v)
    return entries


def _pattern_regex(pattern: str) -> re.Pattern[str]:
    p = pattern if pattern.startswith('/') else '/' + pattern
    out = ''
    i = 0
    while i < len(p):
        if p.startswith('/**', i):
            out += '(?:/[^/]+)*'
            i += 3
        elif p[i] == '*':
            out += '[^/]*'
            i += 1
        else:
            out += re.escape(p[i])
            i += 1
    return re.compile(out)


def is_wildcard(pattern: str) -> bool:
    return '*' in pattern


def node_matches(pattern: str | None, node_name: str, node_fqn: str) -> bool:
    """Does a `-p node:` prefix or a params-file key select this node?"""
    if pattern is None:
        return True
    if pattern == node_name or pattern == node_fqn:
        return True
    return bool(_pattern_regex(pattern).fullmatch(node_fqn))


def collect_overrides(args: RosArgs, node_name: str, node_fqn: str) -> dict[str, ParamOverride]:
    """Parameter overrides that apply to the node: files in order, then -p; later wins."""
    out: dict[str, ParamOverride] = {}
    for path in args.param_files:
        for key, params in load_params_file(path):
            if not node_matches(key, node_name, node_fqn):
                continue
            wild = is_wildcard(key)
            for name, value in params.items():
                out[name] = ParamOverride(
                    name, value, key, f'{path} ({key})', from_wildcard_file=wild
                )
    for p in args.params:
        if node_matches(p.node, node_name, node_fqn):
            out[p.name] = p
    return out
