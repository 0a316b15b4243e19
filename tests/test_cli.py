"""The `cnmpc-gen` command line: stages, errors with file:line and exit codes."""

import subprocess
import sys

import pytest
from click.testing import CliRunner
from conftest import PROBLEMS

from cli import main


@pytest.mark.crate
def test_build_prints_stages_and_crate(tmp_path):
    out = tmp_path / "crate"
    args = ["build", str(PROBLEMS / "formation.yaml"), "--set", "agents=2", "--out", str(out)]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    for stage in ("validate", "CasADi functions", "C generation", "render crate", "cargo build"):
        assert stage in res.output
    assert f"crate: {out}" in res.output and "server:" in res.output
    res = CliRunner().invoke(main, args)
    assert "up to date (cached)" in res.output


def test_bad_problem_file_exit_2_with_location(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: demo\nagents: 2\nweights:\n  Qx: [1, 2, 3]\nsolver:\n  tolerence: 1\n")
    res = CliRunner().invoke(main, ["build", str(bad), "--out", str(tmp_path / "never")])
    assert res.exit_code == 2
    assert f"{bad}:4: weights.Qx: expected 8 values, got 3" in res.output
    assert f"{bad}:6: solver.tolerence" in res.output and "tolerance" in res.output
    assert not (tmp_path / "never").exists()


def test_bad_override_exit_2(tmp_path):
    res = CliRunner().invoke(
        main,
        [
            "build",
            str(PROBLEMS / "formation.yaml"),
            "--set",
            "agents=zero",
            "--out",
            str(tmp_path / "x"),
        ],
    )
    assert res.exit_code == 2 and "--set agents=zero" in res.output


def test_missing_file_exit_2(tmp_path):
    res = CliRunner().invoke(main, ["build", str(tmp_path / "nope.yaml")])
    assert res.exit_code == 2


def test_solve_once_reports(crates):
    _, res = crates("formation.yaml", ("agents=2",))
    out = CliRunner().invoke(
        main,
        [
            "solve",
            str(PROBLEMS / "formation.yaml"),
            "--set",
            "agents=2",
            "--out",
            str(res.crate_dir),
        ],
    )
    assert out.exit_code == 0, out.output
    assert "cold:" in out.output and "warm:" in out.output and "agent 1:" in out.output


def test_console_script_help():
    proc = subprocess.run([sys.executable, "-m", "cli", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0 and "build" in proc.stdout


def test_simulate_bad_plant_exit_2_before_building(tmp_path):
    res = CliRunner().invoke(
        main,
        [
            "simulate",
            str(PROBLEMS / "formation.yaml"),
            "--plant",
            "rotorpy:blimp",
            "--crate-dir",
            str(tmp_path / "never"),
            "--out",
            str(tmp_path / "run"),
        ],
    )
    assert res.exit_code == 2, res.output
    assert "blimp" in res.output
    assert not (tmp_path / "never").exists() and not (tmp_path / "run").exists()


def test_every_command_is_registered():
    """The commands the docs promise are on the `cnmpc-gen` group (cli.py holds them all)."""
    for name in (
        "build",
        "validate",
        "keys",
        "solve",
        "simulate",
        "bench",
        "campaign",
        "identify",
        "schema",
        "view",
        "serve",
        "export",
    ):
        assert name in main.commands, name


def test_soft_margins_warn_that_they_are_experimental():
    """Opt-in soft margins print a warning on stderr (PANOC can stop early with them); the
    shipped hard margins do not."""
    args = ["validate", str(PROBLEMS / "formation.yaml")]
    soft = CliRunner().invoke(main, [*args, "--set", "separation.soft_weight=1e4"])
    assert soft.exit_code == 0, soft.output
    assert "soft margins) is experimental" in soft.stderr
    hard = CliRunner().invoke(main, args)
    assert hard.exit_code == 0 and "experimental" not in hard.stderr
