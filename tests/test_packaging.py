"""A non-editable `pip install .` finds the templates (package data) and builds a crate."""

import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from conftest import PROBLEMS, ROOT

pytestmark = pytest.mark.crate  # pip-installs the package and builds a crate


def _parent_site_dirs() -> list[str]:
    """The site-packages of the interpreter running the tests (a venv's own, when run in one)."""
    dirs = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    return sorted(d for d in dirs if d)


def test_non_editable_install_builds_a_crate(tmp_path):
    # A clean venv that sees this environment's dependencies (casadi, numpy, ...) through a
    # .pth file of plain paths. `--system-site-packages` would not do: from inside a venv it
    # exposes the *base* interpreter's packages, not this venv's. Plain path lines do not run
    # the editable-install hooks of this environment, so `codegen` comes from the new install.
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    vpy = venv / "bin" / "python"
    site = subprocess.run(
        [str(vpy), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    )
    (Path(site.stdout.strip()) / "_parent_env.pth").write_text(
        "\n".join(_parent_site_dirs()) + "\n"
    )
    pip = subprocess.run(
        [str(vpy), "-m", "pip", "install", "-q", "--no-deps", str(ROOT)],
        capture_output=True,
        text=True,
    )
    assert pip.returncode == 0, pip.stdout + pip.stderr
    probe = subprocess.run(
        [str(vpy), "-c", "import codegen.backend.render as r, casadi; print(r.templates_root())"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert probe.returncode == 0, probe.stderr
    assert str(venv) in probe.stdout  # the installed copy, not the source tree
    out = tmp_path / "crate"
    proc = subprocess.run(
        [
            str(venv / "bin" / "cnmpc-gen"),
            "build",
            str(PROBLEMS / "formation.yaml"),
            "--set",
            "agents=2",
            "--out",
            str(out),
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (out / "target" / "release" / "server").is_file()
    assert (out / "python" / "cnmpc_client" / "__init__.py").is_file()
