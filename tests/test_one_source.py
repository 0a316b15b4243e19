"""One table per fact: the exit-status wire names are written once in Python and once in Rust.

Python: every other module imports the client's status table (codegen.runtime.client), so a
name appears exactly once as a string literal (docstrings aside) in codegen/ and cli.py.
Rust: the names are written once in src/solver/status.rs outside its tests. These checks read
the sources; they import nothing but the table.
"""

from __future__ import annotations

import ast
import re
from collections import Counter
from pathlib import Path

from conftest import ROOT

from codegen.runtime.client import EXIT_STATUSES, NO_ANSWER

WIRE_NAMES = (*EXIT_STATUSES, NO_ANSWER)
STATUS_RS = ROOT / "templates" / "crate" / "src" / "solver" / "status.rs"


def _python_sources() -> list[Path]:
    return [*sorted((ROOT / "codegen").rglob("*.py")), ROOT / "cli.py"]


def _docstrings(tree: ast.AST) -> set[int]:
    """ids of the Constant nodes that are docstrings (module, class, function)."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if (
                body
                and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)
            ):
                out.add(id(body[0].value))
    return out


def _literals(tree: ast.AST, names: tuple[str, ...]) -> Counter[str]:
    """How often each of `names` stands as a whole string literal in `tree`, docstrings
    excluded."""
    skip = _docstrings(tree)
    return Counter(
        node.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and id(node) not in skip
        and node.value in names
    )


def _python_literals() -> Counter[str]:
    seen: Counter[str] = Counter()
    for path in _python_sources():
        seen.update(_literals(ast.parse(path.read_text()), WIRE_NAMES))
    return seen


def test_each_status_name_is_one_python_literal():
    seen = _python_literals()
    wrong = {name: seen[name] for name in WIRE_NAMES if seen[name] != 1}
    assert not wrong, f"wire names not written exactly once (import the client's table): {wrong}"


def test_each_status_name_is_one_rust_literal_outside_the_tests():
    source = STATUS_RS.read_text().split("#[cfg(test)]", 1)[0]
    literals = Counter(m.rstrip("\\0") for m in re.findall(r'"((?:[^"\\]|\\.)*)"', source))
    wrong = {name: literals[name] for name in EXIT_STATUSES if literals[name] != 1}
    assert not wrong, f"status.rs writes these names other than once: {wrong}"
    assert literals[NO_ANSWER] == 0, "NoAnswer is the Python client's, not the crate's"


def test_the_literal_counter_sees_a_second_copy():
    """The Python check fails when a module spells a status name out again."""
    tree = ast.parse(
        '"""Converged."""\nX = "Converged"\n'
        'def f():\n    """Converged."""\n    return g("Converged")\n'
    )
    assert _literals(tree, WIRE_NAMES) == Counter({"Converged": 2})


def test_the_clients_parameter_blocks_are_the_layouts():
    """The vendored client cannot import the layout: its list of the blocks it packs is
    checked against codegen/spec/layout.py (every block, in the order of p)."""
    from codegen.runtime.client.parameter import KNOWN_BLOCKS
    from codegen.spec.layout import Layout

    assert tuple(b.name for b in Layout(3, 5, 2, trajectory=True).p_blocks) == KNOWN_BLOCKS
