"""A non-editable `pip install .` finds the templates (package data) and builds a crate."""

import subprocess
import sys

from conftest import PROBLEMS, ROOT


def test_non_editable_install_builds_a_crate(tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)],
                   check=True)
    pip = subprocess.run([str(venv / "bin" / "pip"), "install", "-q", "--no-deps", str(ROOT)],
                         capture_output=True, text=True)
    assert pip.returncode == 0, pip.stderr
    probe = subprocess.run([str(venv / "bin" / "python"), "-c",
                            "import codegen.render as r; print(r.templates_root())"],
                           cwd=tmp_path, capture_output=True, text=True, check=True)
    assert str(venv) in probe.stdout  # the installed copy, not the source tree
    out = tmp_path / "crate"
    proc = subprocess.run([str(venv / "bin" / "cnmpc-gen"), "build",
                           str(PROBLEMS / "formation.yaml"), "--set", "agents=2",
                           "--out", str(out)], cwd=tmp_path, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (out / "target" / "release" / "server").is_file()
    assert (out / "python" / "cnmpc_client.py").is_file()
