"""CI's pinned installs and minimum versions, and the suite's no-process-left-behind rule.

The lock (.ci/constraints.txt) pins the development install, the floors (.ci/floors.txt) pin
the runtime dependencies at pyproject's lower bounds; .ci/run installs only through them and
runs the README's commands; the crate's rust-version, the README and .ci/run's check share
codegen.backend.toolchain.RUST_MIN_VERSION.
"""

from __future__ import annotations

import contextlib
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
from codegen.backend.toolchain import RUST_MIN_VERSION, rust_version_report, tool_version

CI = ROOT / ".ci"
LOCK = CI / "constraints.txt"
FLOORS = CI / "floors.txt"
#: The venv's installer and the build backend: following the README they are the versions the
#: Python build bundles (ensurepip), not ones the dev install chooses, so only their pins are
#: checked here; .ci/run upgrades them through the lock (test_ci_installs_only_through_the_pins).
INSTALLER = frozenset({"pip", "setuptools", "wheel"})
PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)$")
#: The exact-environment check runs under CI (which sets CI=true) and under .ci/run (which sets
#: CNMPC_REQUIRE_LOCK=1); a developer's venv may hold packages the lock does not pin.
EXACT_ENV = (
    os.environ.get("CI", "").lower() == "true" or os.environ.get("CNMPC_REQUIRE_LOCK") == "1"
)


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
    missing. Checked only under CI (CI=true, or CNMPC_REQUIRE_LOCK=1 as .ci/run sets), where
    it never skips; elsewhere it is reported as skipped."""
    if not EXACT_ENV:
        pytest.skip(
            "the installed environment is compared with the lock only under CI (CI=true or "
            "CNMPC_REQUIRE_LOCK=1): a development venv may hold packages the lock does not pin"
        )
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


def test_ci_requires_the_exact_environment():
    assert "export CNMPC_REQUIRE_LOCK=1" in ci_commands()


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
    # The floors venv's temporary folder goes on any exit, a failing step's included.
    made = ci.index('floors_dir="$(mktemp -d)"')
    assert ci[made + 1] == "trap 'rm -rf \"$floors_dir\"' EXIT", ci[made : made + 2]
    assert ci[made + 2] == 'floors="$floors_dir/floors-venv"'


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


def test_tool_version_reads_the_version_lines():
    assert tool_version("rustc 1.85.0 (4d91de4e4 2025-02-17)") == (1, 85)
    assert tool_version("cargo 1.96.0-nightly (abcdef 2026-05-01)") == (1, 96)
    assert tool_version("rustc 1.100.0") > tool_version("rustc 1.85.0")
    for bad in ("rustc", "rustc (unknown)", ""):
        with pytest.raises(ValueError):
            tool_version(bad)


def _fake_versions(rustc: str, debian: str | None = None):
    """`run` and `which` for rust_version_report: rustc and cargo on PATH at `rustc`, Debian's
    at `debian` (None: not installed)."""
    lines = {
        "rustc --version": f"rustc {rustc} (fake)",
        "cargo --version": f"cargo {rustc} (fake)",
        "cargo clippy --version": "clippy 0.1.99 (fake)",
        "cargo fmt --version": "rustfmt 1.8.0-stable (fake)",
        "/usr/bin/rustc --version": f"rustc {debian} (debian)",
        "/usr/bin/cargo --version": f"cargo {debian} (debian)",
    }

    def which(tool: str) -> str | None:
        return tool if debian is not None and tool.startswith("/usr/bin/") else None

    return (lambda argv: lines[" ".join(argv)]), which


def test_rust_version_report_passes_the_minimum_and_shows_clippy_and_fmt():
    report = rust_version_report(*_fake_versions(f"{RUST_MIN_VERSION}.0"))
    assert report.too_old == [] and report.failure() is None
    assert report.lines == [
        f"rustc: rustc {RUST_MIN_VERSION}.0 (fake)",
        f"cargo: cargo {RUST_MIN_VERSION}.0 (fake)",
        "cargo clippy: clippy 0.1.99 (fake)",
        "cargo fmt: rustfmt 1.8.0-stable (fake)",
    ]


def test_rust_version_report_names_each_tool_older_than_the_minimum():
    major, minor = tool_version(f"rustc {RUST_MIN_VERSION}")
    old = f"{major}.{minor - 1}.9"
    report = rust_version_report(*_fake_versions("1.95.0", debian=old))
    assert report.lines[2:4] == [
        f"/usr/bin/rustc: rustc {old} (debian)",
        f"/usr/bin/cargo: cargo {old} (debian)",
    ]
    assert report.too_old == [
        f"/usr/bin/rustc (rustc {old} (debian))",
        f"/usr/bin/cargo (cargo {old} (debian))",
    ]
    failure = report.failure()
    assert failure is not None and f">= {RUST_MIN_VERSION}" in failure
    assert failure.endswith(
        f"too old: /usr/bin/rustc (rustc {old} (debian)), /usr/bin/cargo (cargo {old} (debian))"
    )


def test_ci_fails_on_a_rustc_older_than_the_minimum(tmp_path):
    """.ci/run's version check itself (its heredoc), with rustc and cargo on PATH too old."""
    script = re.search(r"^python - <<'EOF'\n(.*?)^EOF$", (CI / "run").read_text(), re.S | re.M)
    assert script and "rust_version_report()" in script[1], "no Rust version check in .ci/run"
    major, minor = tool_version(f"rustc {RUST_MIN_VERSION}")
    old = f"{major}.{minor - 1}.0"
    for tool, body in {
        "rustc": f'echo "rustc {old} (fake)"',
        "cargo": f'case "$1" in clippy) echo "clippy 0.1.0";; fmt) echo "rustfmt 1.0.0";; '
        f'*) echo "cargo {old} (fake)";; esac',
    }.items():
        (tmp_path / tool).write_text(f"#!/bin/sh\n{body}\n")
        (tmp_path / tool).chmod(0o755)
    env = {**os.environ, "PATH": f"{tmp_path}{os.pathsep}{os.environ['PATH']}"}
    run = subprocess.run(
        [sys.executable, "-"], input=script[1], cwd=ROOT, env=env, capture_output=True, text=True
    )
    assert run.returncode == 1, run.stdout + run.stderr
    assert f"rustc: rustc {old} (fake)\ncargo: cargo {old} (fake)\n" in run.stdout
    assert "cargo clippy: clippy 0.1.0\ncargo fmt: rustfmt 1.0.0\n" in run.stdout
    assert f"too old: rustc (rustc {old} (fake)), cargo (cargo {old} (fake))" in run.stderr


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
    import os, signal, sys
    from codegen.experiments.campaign.executor import LocalExecutor
    ex = LocalExecutor(1)
    print(ex.submit(os.getpid).result(), flush=True)
    sys.stdin.read()  # the test holds the worker (a psutil.Process) before it may go
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def _gone(proc: psutil.Process, timeout_s: float) -> bool:
    """True once `proc` has ended (a zombie counts; a reused PID is not `proc`), checked at
    least once and then until `timeout_s` has passed."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            if not proc.is_running() or proc.status() == psutil.STATUS_ZOMBIE:
                return True
        except psutil.NoSuchProcess:
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(0.1)


def test_gone_checks_once_even_without_time():
    assert not _gone(psutil.Process(), 0)
    done = subprocess.Popen([sys.executable, "-c", "pass"])
    proc = psutil.Process(done.pid)
    done.wait(30)
    assert _gone(proc, 0)


def test_a_killed_campaign_process_takes_its_workers_with_it():
    proc = subprocess.Popen(
        [sys.executable, "-c", WORKER_THEN_KILLED],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        worker = psutil.Process(int(proc.stdout.readline()))  # alive: its pool waits on stdin
        proc.stdin.close()
        assert proc.wait(30) == -signal.SIGKILL
        try:
            assert _gone(worker, 10), "the pool worker outlived its campaign process"
        finally:
            if not _gone(worker, 0):
                with contextlib.suppress(psutil.NoSuchProcess):
                    worker.kill()  # psutil refuses a PID that another process now holds
    finally:
        proc.stdin.close()
        proc.stdout.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)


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
