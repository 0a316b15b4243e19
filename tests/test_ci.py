"""CI's pinned installs and minimum versions, and the suite's no-process-left-behind rule.

The lock (.ci/constraints.txt) pins the development install, the floors (.ci/floors.txt) pin
the runtime dependencies at pyproject's lower bounds; .ci/run installs only through them and
runs the README's commands; the crate's rust-version, the README and .ci/run's check share
codegen.backend.toolchain.RUST_MIN_VERSION.
"""

from __future__ import annotations

import importlib.metadata as md
import os
import re
import shlex
import signal
import subprocess
import sys
import textwrap
import time
import tomllib

import psutil
import pytest
from conftest import ROOT
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

from codegen.backend.render import render_tree
from codegen.backend.toolchain import RUST_MIN_VERSION

CI = ROOT / ".ci"
LOCK = CI / "constraints.txt"
FLOORS = CI / "floors.txt"
#: The venv's installer and the build backend: following the README they are the versions the
#: Python build bundles (ensurepip), not ones the dev install chooses, so only their pins are
#: checked here; .ci/run upgrades them through the lock (test_ci_installs_only_through_the_pins).
INSTALLER = frozenset({"pip", "setuptools", "wheel"})
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)$")


def pins(path) -> dict[str, str]:
    """{canonical name: version} of a pinned file; every non-comment line must be `name==v`."""
    out = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        m = PIN.match(line)
        assert m, f"{path.name}: not an exact pin: {line!r}"
        name = canonicalize_name(m[1])
        assert name not in out, f"{path.name}: {name} pinned twice"
        out[name] = m[2]
    return out


def pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def ci_commands() -> list[str]:
    """The command lines of .ci/run outside its heredocs, continuation lines joined."""
    lines, heredoc = [], None
    for line in (CI / "run").read_text().replace("\\\n", " ").splitlines():
        if heredoc:
            heredoc = None if line.strip() == heredoc else heredoc
            continue
        m = re.search(r"<<'?(\w+)'?", line)
        heredoc = m[1] if m else None
        if line.strip() and not line.lstrip().startswith("#"):
            lines.append(" ".join(line.split()))
    return lines


def readme_commands() -> list[str]:
    """The two commands at the top of the README."""
    text = (ROOT / "README.md").read_text()
    block = re.search(r"```bash\n(.*?)```", text, re.S)
    assert block, "README: no bash block at the top"
    return block[1].strip().splitlines()


# ----------------------------------------------------------------------------------- the lock


def test_the_running_env_is_exactly_the_lock_or_the_floors():
    """Every distribution installed here (the project and INSTALLER aside) is pinned at its
    version by the lock, or, in .ci/run's floors step, by the floors; nothing pinned is
    missing."""
    project = canonicalize_name(pyproject()["project"]["name"])
    installed = {canonicalize_name(d.metadata["Name"]): d.version for d in md.distributions()}
    installed.pop(project)
    diffs = {}
    for path in (LOCK, FLOORS):
        pinned = pins(path)
        assert set(pinned) >= INSTALLER, f"{path.name} pins pip, setuptools and wheel too"
        wrong = {n: (v, pinned.get(n)) for n, v in installed.items() if pinned.get(n) != v}
        wrong.update({n: (None, pinned[n]) for n in set(pinned) - set(installed)})
        diffs[path.name] = {n: d for n, d in wrong.items() if n not in INSTALLER}
    assert not all(diffs.values()), (
        f"installed vs pinned version (refresh the pinned files: README): {diffs}"
    )


def test_the_lock_keeps_the_type_checker_at_2_5_or_newer():
    assert Version(pins(LOCK)["mypy"]) >= Version("2.5.0")


def test_ci_installs_only_through_the_pins():
    installs = [c for c in ci_commands() if re.search(r"\bpip install\b", c)]
    assert len(installs) == 4, installs
    for cmd in installs:
        argv = shlex.split(cmd)
        i = argv.index("-c")
        assert argv[i + 1] in (".ci/constraints.txt", ".ci/floors.txt"), cmd
        if "--upgrade" in argv:
            assert argv[-3:] == ["pip", "setuptools", "wheel"], cmd
        else:
            assert argv[-2:] == ["-e", ".[dev]"], cmd
    others = set(ci_commands()) - set(installs)
    assert not any(re.search(r"\b(pip3?|uv|conda)\b", c) for c in others), others
    build = [c for c in ci_commands() if "PIP_BUILD_CONSTRAINT=" in c]
    assert any(".ci/constraints.txt" in c for c in build), "the build backend is pinned too"
    assert any(".ci/floors.txt" in c for c in build), build


def test_the_readme_commands_are_what_ci_runs():
    install = "pip install -c .ci/constraints.txt -e '.[dev]'"
    first, second = readme_commands()
    assert first.split(" && ")[0] == install
    assert second == f"{install} && python -m pytest -q"
    cmds = ci_commands()
    assert install in cmds
    # The test command comes last and nothing after it can hide its status (exit 5 included).
    assert cmds[-1] == "python -m pytest -q"
    assert "set -euo pipefail" in cmds
    assert not [c for c in cmds if "pytest" in c and re.search(r"\|\||\|\s*tee|; *true", c)]


# ---------------------------------------------------------------------------------- the floors


def test_the_floors_are_pyprojects_lower_bounds_with_the_whole_dev_install():
    floors = pins(FLOORS)
    bounds = {}
    for dep in pyproject()["project"]["dependencies"]:
        req = Requirement(dep)
        (spec,) = req.specifier  # exactly one bound: the floor
        assert spec.operator == ">=", dep
        bounds[canonicalize_name(req.name)] = spec.version
    assert set(bounds) == {"casadi", "jinja2", "numpy", "pyyaml", "click"}
    for name, floor in bounds.items():
        assert Version(floors[name]) == Version(floor), (name, floors[name], floor)
    # The same distributions as the lock: no optional package missing, none extra.
    assert set(floors) == set(pins(LOCK))
    ci = ci_commands()
    assert "\"$floors/bin/python\" -m pytest -q -m 'not crate' -p no:cacheprovider" in ci


def test_requires_python_and_the_tool_targets_are_3_11():
    p = pyproject()
    assert p["project"]["requires-python"] == ">=3.11"
    assert p["tool"]["ruff"]["target-version"] == "py311"
    assert p["tool"]["mypy"]["python_version"] == "3.11"
    assert "- Python >= 3.11 " in (ROOT / "README.md").read_text()


# ------------------------------------------------------------------------------------- Rust


def test_rust_version_is_the_readmes_minimum(tmp_path):
    render_tree("crate", tmp_path, _cargo_view())
    cargo = tomllib.loads((tmp_path / "Cargo.toml").read_text())
    assert cargo["package"]["rust-version"] == RUST_MIN_VERSION
    readme = (ROOT / "README.md").read_text()
    (stated,) = re.findall(r"rustc \(>= ([0-9.]+)\)", readme)
    assert stated == RUST_MIN_VERSION
    assert "RUST_MIN_VERSION" in (CI / "run").read_text()


def _cargo_view() -> dict:
    """The view model of a real problem (the crate's templates need all of it)."""
    from codegen.backend.c_code import generate_c
    from codegen.backend.render import view_model
    from codegen.spec.loader import load_problem
    from codegen.symbolic.kernels import build_kernels

    spec = load_problem(ROOT / "problems" / "formation.yaml")
    csrc = generate_c(build_kernels(spec), "cnmpc_test")
    return view_model(spec, csrc, "0" * 64)


# ------------------------------------------------------------------------ no process left behind

WORKER_THEN_KILLED = textwrap.dedent(
    """
    import os, signal
    from codegen.experiments.campaign.executor import LocalExecutor
    ex = LocalExecutor(1)
    print(ex.submit(os.getpid).result(), flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def _gone(pid: int, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            if psutil.Process(pid).status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        time.sleep(0.1)
    return False


def test_a_killed_campaign_process_takes_its_workers_with_it():
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER_THEN_KILLED], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    worker = int(proc.stdout.readline())
    assert proc.wait(30) == -signal.SIGKILL
    try:
        assert _gone(worker, 10), "the pool worker outlived its campaign process"
    finally:
        if not _gone(worker, 0):
            os.kill(worker, signal.SIGKILL)
        proc.stdout.close()


LEAKS = {
    "a child": "subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)'])",
    "an orphan": (
        "subprocess.run([sys.executable, '-c', 'import subprocess, sys; "
        'subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])\'])'
    ),
}
NO_LEAK = (
    "from codegen.experiments.campaign.executor import LocalExecutor\n"
    "    ex = LocalExecutor(1)\n"
    "    assert ex.submit(os.getpid).result() != os.getpid()\n"
    "    ex.close()\n"
    "    subprocess.run([sys.executable, '-c', 'pass'])"
)


@pytest.mark.parametrize("case", [*LEAKS, "a campaign pool closed"])
def test_the_suite_fails_when_it_leaves_a_process_behind(tmp_path, case):
    """The session check of tests/conftest.py, in a pytest run of its own: a child or an
    orphaned grandchild left running fails the run (listed, then stopped); multiprocessing's
    forkserver and resource tracker, which end with pytest, do not."""
    body = LEAKS.get(case, NO_LEAK)
    (tmp_path / "test_case.py").write_text(
        f"import os, subprocess, sys\n\n\ndef test_case():\n    {body}\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT / "tests")}
    run = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p", "no:cacheprovider"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    out = run.stdout + run.stderr
    if case in LEAKS:
        assert run.returncode == 1, out
        assert "the test suite left 1 process(es) running" in out and "time.sleep(120)" in out
        assert "1 passed, 1 error" in out, out
    else:
        assert run.returncode == 0, out
