"""The package's shape: stages import only earlier stages, no cycles, no user interface.

Data flows one way (docs/architecture.md): errors -> spec -> symbolic -> backend -> runtime ->
verify -> sim -> identify -> report -> experiments; cli.py sits on top. These checks read the
sources (ast), import nothing.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from conftest import ROOT

PACKAGE = ROOT / "codegen"
#: Stage order; a module may import modules of its own stage or of earlier ones only.
STAGES = (
    "errors", "spec", "symbolic", "backend", "runtime", "verify", "sim", "identify", "report",
    "experiments",
)  # fmt: skip


def _module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _sources() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path) -> set[str]:
    """Every codegen module `path` imports (at any depth: lazy imports count too)."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.startswith("codegen"):
                out.add(node.module)
                out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("codegen"))
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            raise AssertionError(f"{path}: relative import (use absolute codegen.* imports)")
    return out


def _stage(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2:
        return None  # the package itself (__version__)
    return STAGES.index(parts[1]) if parts[1] in STAGES else None


def test_every_module_belongs_to_a_stage():
    for name in _sources():
        parts = name.split(".")
        assert len(parts) == 1 or parts[1] in STAGES, f"{name}: not in a stage {STAGES}"


def test_imports_point_down_the_pipeline():
    mods = _sources()
    bad = []
    for name, path in mods.items():
        own = _stage(name)
        for imp in _imports(path):
            target = _stage(imp)
            if own is not None and target is not None and target > own:
                bad.append(f"{name} imports {imp}")
    assert not bad, "imports against the pipeline:\n" + "\n".join(sorted(bad))


def test_no_import_cycles():
    mods = _sources()
    graph = {n: {i for i in _imports(p) if i in mods and i != n} for n, p in mods.items()}
    # package __init__ modules are imported implicitly by their children: not edges here
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph[n]):
            if state.get(m) == 1:
                cycle = stack[stack.index(m) :] + [m]
                raise AssertionError("import cycle: " + " -> ".join(cycle))
            if m not in state:
                visit(m)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n)


def test_user_interface_only_in_the_cli():
    """The library returns values and raises typed errors; only cli.py talks to the user."""
    offenders = []
    for name, path in _sources().items():
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else [node.module or ""]
                )
                if any(m == "click" or m.startswith("click.") for m in mods):
                    offenders.append(f"{name}: imports click")
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in ("print", "input")
            ):
                offenders.append(f"{name}:{node.lineno}: calls {node.func.id}()")
            if (
                isinstance(node, ast.Attribute)
                and node.attr in ("stdout", "stderr")
                and isinstance(node.value, ast.Name)
                and node.value.id == "sys"
            ):
                offenders.append(f"{name}:{node.lineno}: writes to sys.{node.attr}")
    assert not offenders, "\n".join(offenders)


def test_errors_defined_once():
    """Every exception class of the library is defined in codegen/errors.py."""
    others = []
    for name, path in _sources().items():
        if name == "codegen.errors":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ClassDef):
                bases = {b.id for b in node.bases if isinstance(b, ast.Name)}
                bases |= {b.attr for b in node.bases if isinstance(b, ast.Attribute)}
                if any(
                    b.endswith(("Error", "Exception")) or b in ("TransportUnavailable",)
                    for b in bases
                ) and not node.name.startswith("_"):
                    others.append(f"{name}: class {node.name}")
    assert not others, "define these in codegen/errors.py:\n" + "\n".join(others)


def test_pyproject_packages_list_every_python_package_and_template_folder():
    """Every folder of codegen/ and templates/ is a package in pyproject.toml: setuptools
    installs a folder's files only through a listed package and warns at every install
    about an importable folder it was not told about."""
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+

    config = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(config["packages"])
    roots = {name: ROOT / path for name, path in config["package-dir"].items()}
    expected = set()
    for name, root in roots.items():
        for folder in [root, *sorted(p for p in root.rglob("*") if p.is_dir())]:
            if folder.name == "__pycache__" or "__pycache__" in folder.parts:
                continue
            expected.add(".".join([name, *folder.relative_to(root).parts]))
    assert expected == listed, (sorted(expected - listed), sorted(listed - expected))
