"""The package's shape: stages import only earlier stages, no cycles, no user interface.

Data flows one way (docs/architecture.md): errors -> spec -> symbolic -> backend -> runtime ->
verify -> sim -> identify -> report -> experiments; cli.py sits on top. These checks read the
sources (ast), import nothing.
"""

from __future__ import annotations

import ast
import re
import sys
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


#: The client package: copied into every crate under another name (python/cnmpc_client/), so
#: it imports its own modules relatively and nothing of codegen; it defines its own errors.
CLIENT = "codegen.runtime.client"


def _in_client(module: str) -> bool:
    return module == CLIENT or module.startswith(CLIENT + ".")


def _imports(path: Path) -> set[str]:
    """Every codegen module `path` imports (at any depth: lazy imports count too)."""
    out: set[str] = set()
    name = _module_name(path)
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module.startswith("codegen"):
                out.add(node.module)
                out.update(f"{node.module}.{a.name}" for a in node.names)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.startswith("codegen"))
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            if not _in_client(name):
                raise AssertionError(f"{path}: relative import (use absolute codegen.* imports)")
            package = name if path.name == "__init__.py" else name.rpartition(".")[0]
            base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1])
            module = f"{base}.{node.module}" if node.module else base
            out.add(module)
            out.update(f"{module}.{a.name}" for a in node.names)
    return out


def _stage(module: str) -> int | None:
    if _in_client(module):
        return None  # imports nothing of codegen (test_client_stands_alone): any stage may use it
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


def _exception_classes(path: Path) -> list[str]:
    """The public classes of `path` derived from an error or exception class."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ClassDef):
            bases = {b.id for b in node.bases if isinstance(b, ast.Name)}
            bases |= {b.attr for b in node.bases if isinstance(b, ast.Attribute)}
            if any(
                b.endswith(("Error", "Exception")) or b in ("TransportUnavailable",) for b in bases
            ) and not node.name.startswith("_"):
                out.append(node.name)
    return out


def test_errors_defined_once():
    """Every exception class of the library is defined in codegen/errors.py, except the
    client's (it cannot import codegen), which codegen/errors.py re-exports."""
    others, client = [], []
    for name, path in _sources().items():
        if name == "codegen.errors":
            continue
        if _in_client(name):
            client += _exception_classes(path)
            continue
        others += [f"{name}: class {c}" for c in _exception_classes(path)]
    assert not others, "define these in codegen/errors.py:\n" + "\n".join(others)
    assert client, "the client defines no error class"
    reexported = {
        a.name
        for node in ast.walk(ast.parse((PACKAGE / "errors.py").read_text()))
        if isinstance(node, ast.ImportFrom) and node.module and _in_client(node.module)
        for a in node.names
    }
    assert set(client) <= reexported, sorted(set(client) - reexported)


def _guarded_by_import_error(tree: ast.Module) -> set[int]:
    """ids of the nodes inside a ``try`` whose handlers catch ImportError."""
    out: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
            isinstance(h.type, ast.Name) and h.type.id in ("ImportError", "ModuleNotFoundError")
            for h in node.handlers
        ):
            out.update(id(n) for stmt in node.body for n in ast.walk(stmt))
    return out


def test_client_stands_alone():
    """The client imports only the standard library, its own modules (relatively: it is copied
    into crates as python/cnmpc_client/) and numpy inside ``try ... except ImportError``."""
    bad = []
    modules = {n: p for n, p in _sources().items() if _in_client(n)}
    assert f"{CLIENT}.solver" in modules
    for name, path in modules.items():
        tree = ast.parse(path.read_text())
        optional = _guarded_by_import_error(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.level > 0:
                if node.level > 1:
                    bad.append(f"{name}:{node.lineno}: relative import out of the client")
                continue
            if isinstance(node, ast.Import):
                tops = [a.name.partition(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                tops = [(node.module or "").partition(".")[0]]
            else:
                continue
            for top in tops:
                if top == "numpy" and id(node) in optional:
                    continue
                if top not in sys.stdlib_module_names:
                    bad.append(f"{name}:{node.lineno}: imports {top}")
    assert not bad, "the client must stand alone:\n" + "\n".join(bad)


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


#: Largest module of codegen/ and largest package (the lines of its own modules, sub-packages
#: counted apart), in physical lines as `wc -l` counts them.
MAX_MODULE_LINES = 600
MAX_PACKAGE_LINES = 2500
#: Longest function of codegen/ and cli.py (def line to last line): a longer one holds several
#: steps, each of which deserves a name.
MAX_FUNCTION_LINES = 100
#: The module list of docs/architecture.md (see _documented_paths).
ARCHITECTURE_DOC = ROOT / "docs" / "architecture.md"


def _lines(path: Path) -> int:
    return len(path.read_text().splitlines())


def test_no_module_over_the_size_limit():
    big = {n: _lines(p) for n, p in _sources().items() if _lines(p) > MAX_MODULE_LINES}
    assert not big, f"modules over {MAX_MODULE_LINES} lines (split them by job): {big}"


def test_no_function_over_the_size_limit():
    long = []
    for path in [*_sources().values(), ROOT / "cli.py"]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = (node.end_lineno or node.lineno) - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name} ({n} lines)")
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (split them):\n" + "\n".join(long)


def test_no_package_over_the_size_limit():
    packages: dict[str, int] = {}
    for path in _sources().values():
        folder = path.parent.relative_to(ROOT).as_posix()
        packages[folder] = packages.get(folder, 0) + _lines(path)
    big = {k: v for k, v in packages.items() if v > MAX_PACKAGE_LINES}
    assert not big, f"packages over {MAX_PACKAGE_LINES} lines of their own modules: {big}"


def _module_path(path: Path) -> str:
    """How docs/architecture.md names a module: its path below codegen/, a package by its
    folder with a trailing slash (``sim/log.py``, ``experiments/campaign/``), the root
    package as ``__init__.py``."""
    rel = path.relative_to(PACKAGE).as_posix()
    return rel[: -len("__init__.py")] if rel.endswith("/__init__.py") else rel


def _documented_paths() -> list[str]:
    """The modules docs/architecture.md names: every table row whose first cell is a module
    or package path in backticks, ending in ``.py`` or ``/`` (``| `sim/log.py` | its job |``)."""
    row = r"^\| `([\w/]+(?:\.py|/))` \|"
    return re.findall(row, ARCHITECTURE_DOC.read_text(), flags=re.MULTILINE)


def test_every_module_is_named_in_the_architecture_doc():
    named = set(_documented_paths())
    missing = sorted(_module_path(p) for p in _sources().values() if _module_path(p) not in named)
    assert not missing, f"modules without a row in {ARCHITECTURE_DOC.name}: {missing}"


def test_the_architecture_doc_names_only_modules_that_exist():
    have = {_module_path(p) for p in _sources().values()}
    listed = _documented_paths()
    stale = sorted(p for p in listed if p not in have)
    twice = sorted({p for p in listed if listed.count(p) > 1})
    assert not stale and not twice, f"rows for no module: {stale}; rows repeated: {twice}"


def test_no_module_uses_another_modules_private_names():
    """An underscore name is its module's own: no `from codegen.x import _name`, no
    `x._name` on an imported codegen module."""
    mods = _sources()
    bad = []
    for name, path in mods.items():
        tree = ast.parse(path.read_text())
        aliases: dict[str, str] = {}  # local name -> the codegen module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                for a in node.names:
                    full = f"{node.module}.{a.name}"
                    if full in mods:
                        aliases[a.asname or a.name] = full
                    elif node.module in mods and node.module != name and _private(a.name):
                        bad.append(f"{name}: from {node.module} import {a.name}")
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.asname and a.name in mods:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and _private(node.attr)
                and isinstance(node.value, ast.Name)
                and aliases.get(node.value.id, name) != name
            ):
                bad.append(f"{name}:{node.lineno}: {aliases[node.value.id]}.{node.attr}")
    assert not bad, "private names used outside their module:\n" + "\n".join(sorted(set(bad)))


def _private(attr: str) -> bool:
    return attr.startswith("_") and not attr.startswith("__")
