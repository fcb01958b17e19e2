"""The packages' static import graph: no cycle, the floors of docs/architecture.md, no torch in
the ROS layer.

The graph is built with ``ast`` from the sources (every ``import`` and ``from ... import``,
inside functions too), so a lazy import that closes a cycle is caught as well as a top-level one.
An edge goes to the deepest module an import names: ``from pkg import sub`` (a submodule) is an
edge to ``pkg.sub``, ``from pkg import name`` (an attribute) one to ``pkg`` itself.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("laser_train", "laser_ros", "sim_bridge")
# floor of each package: a module may import its own floor and the ones below, never one above
FLOOR = {"laser_train": 0, "laser_ros": 1, "sim_bridge": 2}
# imports that go up a floor today, as (importing module, imported package): remove an entry
# when its imports go; a new one fails the test
KNOWN_UPWARD = {
    # training from recorded bags reads them with the bag tools (imported inside the function)
    ("laser_train.data.from_bags", "sim_bridge"),
}
# the ROS layer's node modules: importing them must not load torch (acting is laser_train's)
NODE_MODULES = (
    "laser_ros.policy_node",
    "laser_ros.fleet",
    "laser_ros.policy_messages",
    "laser_ros.lifecycle",
    "laser_ros.comm",
    "laser_ros.topics",
)


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for pkg in PACKAGES for p in sorted((ROOT / pkg).rglob("*.py"))}


def _imported_names(module: str, path: Path, tree: ast.AST) -> set[str]:
    """Every dotted name an import in ``tree`` asks
    for (``from a import b`` -> ``a.b`` and ``a``)."""
    package = module.split(".") if path.name == "__init__.py" else module.split(".")[:-1]
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            names.update(f"{source}.{a.name}" for a in node.names)
    return names


def import_graph() -> dict[str, set[str]]:
    """module -> the modules of the three packages it imports (anywhere in its source)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    for module, path in mods.items():
        targets = set()
        for name in _imported_names(module, path, ast.parse(path.read_text(), str(path))):
            while name and name not in mods:  # 'pkg.attr' -> 'pkg'; a foreign name -> ''
                name = name.rpartition(".")[0]
            if name and name != module:
                targets.add(name)
        graph[module] = targets
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle of ``graph`` as [m0, m1, ..., m0], or [] when there is none."""
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    path: list[str] = []

    def visit(m: str) -> list[str]:
        state[m] = 1
        path.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                return path[path.index(t) :] + [t]
            if t not in state:
                found = visit(t)
                if found:
                    return found
        state[m] = 2
        path.pop()
        return []

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return []


def test_find_cycle_finds_a_cycle_through_a_lazy_import():
    tree = ast.parse("def f():\n    from laser_ros import fleet\n")
    assert _imported_names("laser_ros.policy_node", ROOT / "laser_ros/policy_node.py", tree) == {
        "laser_ros.fleet"
    }
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) == []


def test_no_import_cycle_in_the_packages():
    graph = import_graph()
    assert "laser_ros.policy_node" in graph and "sim_bridge.analysis.core" in graph
    cycle = find_cycle(graph)
    assert not cycle, "import cycle: " + " -> ".join(cycle)


def test_no_package_imports_one_on_a_floor_above():
    upward = {
        (m, t.split(".")[0])
        for m, ts in import_graph().items()
        for t in ts
        if FLOOR[t.split(".")[0]] > FLOOR[m.split(".")[0]]
    }
    assert upward - KNOWN_UPWARD == set(), "imports up a floor (docs/architecture.md)"
    assert KNOWN_UPWARD - upward == set(), "gone: remove them from KNOWN_UPWARD"


def test_the_ros_layer_has_no_torch_import():
    found = []
    for path in sorted((ROOT / "laser_ros").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = (
                [a.name for a in node.names]
                if isinstance(node, ast.Import)
                else [node.module or ""]
                if isinstance(node, ast.ImportFrom) and not node.level
                else []
            )
            found += [
                f"{path.relative_to(ROOT)}:{node.lineno} {n}"
                for n in names
                if n == "torch" or n.startswith("torch.")
            ]
    assert not found, "torch imported in laser_ros: " + ", ".join(found)


def test_importing_the_node_modules_does_not_load_torch():
    code = (
        f"import sys\nfor m in {NODE_MODULES!r}:\n    __import__(m)\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
