"""No function in the packages is longer than MAX_LINES (the project's style: short functions,
split into named helpers).

A function's length is counted with ``ast`` from its ``def`` line to its last line (docstring and
comments included, decorators not); nested functions and methods are checked on their own too.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MAX_LINES = 80
CHECKED = ("laser_train", "laser_ros", "sim_bridge")


def long_functions(source: str, limit: int = MAX_LINES) -> list[tuple[str, int, int]]:
    """(qualified name, first line, length) of every function of ``source`` over ``limit`` lines."""
    found: list[tuple[str, int, int]] = []

    def walk(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                length = child.end_lineno - child.lineno + 1
                if length > limit:
                    found.append((prefix + child.name, child.lineno, length))
                walk(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                walk(child, f"{prefix}{child.name}.")
            else:
                walk(child, prefix)

    walk(ast.parse(source), "")
    return found


def _over_limit(package: str) -> list[tuple[str, str, int]]:
    return [
        (str(p.relative_to(ROOT)), name, n)
        for p in sorted((ROOT / package).rglob("*.py"))
        for name, _, n in long_functions(p.read_text())
    ]


def test_the_counter_sees_methods_nested_functions_and_docstrings():
    body4 = "".join(f"    x{i} = {i}\n" for i in range(78))
    body8 = "".join(f"        x{i} = {i}\n" for i in range(78))
    src = (
        f"def f():\n    '''doc'''\n{body4}\n"  # 1 + 1 + 78 lines: 80, allowed
        f"class C:\n    def m(self):\n        def inner():\n            pass\n{body8}"
        "        x = 1\n        y = 2\n"
    )  # m at line 83: 1 + 2 + 78 + 2 = 83
    assert long_functions(src) == [("C.m", 83, 83)]
    assert long_functions(src, limit=79) == [("f", 1, 80), ("C.m", 83, 83)]
    assert ("C.m.inner", 84, 2) in long_functions(src, limit=1)


def test_no_function_over_the_limit_in_the_packages():
    over = [row for package in CHECKED for row in _over_limit(package)]
    assert not over, (
        f"functions over {MAX_LINES} lines (split them into named helpers): "
        + ", ".join(f"{path}::{name} ({n})" for path, name, n in over)
    )
