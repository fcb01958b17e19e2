"""ROS 2 name expansion and remapping, as rcl does it (topic names only: no services here)."""

from __future__ import annotations

import re
from dataclasses import dataclass

_TOKEN = re.compile(r'[A-Za-z_][A-Za-z0-9_]*')
_NODE_NAME = re.compile(r'[A-Za-z_][A-Za-z0-9_]*')


class InvalidRosName(ValueError):
    """An invalid node name, namespace or topic name."""


def validate_node_name(name: str) -> str:
    if not _NODE_NAME.fullmatch(name or ''):
        raise InvalidRosName(
            f'invalid node name {name!r}: letters, digits and _ only, not starting with a digit'
        )
    return name


def normalize_namespace(ns: str | None) -> str:
    """'' / None -> '/'; 'a/b' -> '/a/b'; '/a/b/' -> '/a/b'."""
    if not ns:
        return '/'
    if not ns.startswith('/'):
        ns = '/' + ns
    if len(ns) > 1:
        ns = ns.rstrip('/')
    _validate_absolute(ns, 'namespace')
    return ns


def _validate_absolute(name: str, what: str) -> None:
    if name == '/':
        return
    if not name.startswith('/') or name.endswith('/') or '//' in name:
        raise InvalidRosName(f'invalid {what} {name!r}')
    for tok in name[1:].split('/'):
        if not _TOKEN.fullmatch(tok):
            raise InvalidRosName(
                f'invalid {what} {name!r}: token {tok!r} must be letters, digits '
                'and _, not starting with a digit'
            )


def fully_qualified_node_name(namespace: str, name: str) -> str:
    return f'/{name}' if namespace == '/' else f'{namespace}/{name}'


def expand_topic_name(topic: str, node_name: str, namespace: str) -> str:
    """Expand a topic name relative to a node (rcl_expand_topic_name): '~' is the node's
    fully qualified name, '{node}' its name, '{ns}'/'{namespace}' its namespace, and a
    relative name is put under the namespace."""
    if not topic:
        raise InvalidRosName('empty topic name')
    fqn = fully_qualified_node_name(namespace, node_name)
    t = topic
    if t == '~':
        t = fqn
    elif t.startswith('~/'):
        t = fqn + t[1:]
    t = t.replace('{node}', node_name).replace('{ns}', namespace).replace('{namespace}', namespace)
    if not t.startswith('/'):
        t = (namespace.rstrip('/') + '/' + t) if namespace != '/' else '/' + t
    _validate_absolute(t, 'topic name')
    return t


@dataclass(frozen=True)
class RemapRule:
    """`-r [node:]from:=to`. `from_` may be '__ns' or '__node' (also '__name')."""

    from_: str
    to: str
    node: str | None = None  # applies only to the node of that name

    def applies_to(self, node_name: str) -> bool:
        return self.node is None or self.node == node_name


def remap_topic(topic: str, node_name: str, namespace: str, rules: list[RemapRule]) -> str:
    """Expand `topic`, then apply the first matching remap rule (rcl semantics)."""
    expanded = expand_topic_name(topic, node_name, namespace)
    for rule in rules:
        if rule.from_ in ('__ns', '__node', '__name') or not rule.applies_to(node_name):
            continue
        try:
            src = expand_topic_name(rule.from_, node_name, namespace)
        except InvalidRosName:
            continue
        if src == expanded:
            return expand_topic_name(rule.to, node_name, namespace)
    return expanded
