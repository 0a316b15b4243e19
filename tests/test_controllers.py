"""One flight pipeline: the controller opened in one place (codegen.sim.controllers), the step
recorder that builds the log (codegen.sim.log.StepRecorder), and a run from a problem to its
folder (codegen.experiments.runs, `cnmpc-gen simulate`)."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import PROBLEMS
from support.logs import hover_log

from cli import main
from codegen.experiments.runs import flight_spec, fly, write_comparison
from codegen.report.compare import comparison_rows
from codegen.report.summary import summarize
from codegen.runtime import TRANSPORTS
from codegen.runtime.client import NO_ANSWER, Solver, is_usable
from codegen.sim.controllers import open_controller
from codegen.sim.log import SimLog, StepRecorder
from codegen.spec.loader import load_problem
from codegen.spec.snapshot import snapshot_parameter

DETERMINISTIC = ("solver.max_time_ms=null",)
#: Two agents, three steps: an IPOPT flight of a fraction of a second, no crate.
TINY_IPOPT = ("agents=2",)


def _two_agents():
    return flight_spec(load_problem(PROBLEMS / "formation.yaml", list(TINY_IPOPT)), None, "-")


# --------------------------------------------------------------------------- open_controller


def test_open_controller_reaches_the_crate_over_every_transport(crates):
    """Every transport of the crate answers the same cold solve (threads given or not)."""
    spec, res = crates("crossing.yaml", DETERMINISTIC)
    p, _ = snapshot_parameter(spec)
    answers = {}
    for kind in TRANSPORTS:
        with open_controller(
            spec, "crate", transport=kind, crate_dir=res.crate_dir, threads=1
        ) as solver:
            assert isinstance(solver, Solver)
            answers[kind] = solver.solve_raw(p, cold_start=True)
    for kind, r in answers.items():
        assert is_usable(r.exit_status), (kind, r.exit_status)
        np.testing.assert_allclose(r.u0, answers["stdin"].u0, rtol=0, atol=1e-9, err_msg=kind)


def test_open_controller_ipopt_on_nominal_sets_or_the_problem_margins():
    spec = _two_agents()
    assert spec.obstacles.margin > 0
    p, _ = snapshot_parameter(spec)
    with open_controller(spec, "ipopt") as nominal:
        assert nominal.transport.name == "ipopt" and nominal.manifest is not None
        assert nominal.transport.reference.obstacle_margin == 0.0
        r = nominal.solve_raw(p)
        assert is_usable(r.exit_status) and np.asarray(r.u0).shape == (2, 3)
    with open_controller(spec, "ipopt", baseline_margins=True) as own:
        assert own.transport.reference.obstacle_margin == spec.obstacles.margin


def test_open_controller_refuses_what_it_cannot_open():
    spec = _two_agents()
    with pytest.raises(ValueError, match="needs a crate_dir"):
        open_controller(spec, "crate")
    with pytest.raises(ValueError, match="unknown controller 'osqp'"):
        open_controller(spec, "osqp")


# --------------------------------------------------------------------------- the recorder


def _answer(k: int, grads: int | None = 7) -> SimpleNamespace:
    return SimpleNamespace(
        solve_time_ms=0.5 + k,
        num_outer_iterations=2,
        num_inner_iterations=10 + k,
        num_gradient_evaluations=grads,
        f_inf_norm=None if k == 0 else 1e-3,
        exit_status="Converged",
    )


def _recorder(na=2, n=4, predictions=True, disturbance=True) -> StepRecorder:
    x0 = np.zeros((na, 8))
    return StepRecorder(
        0.05,
        x0,
        x0,
        np.tile([9.81, 0.0, 0.0], (na, 1)),
        np.array([[1.0, 2.0, 0.0, 0.5, 3.0]]),
        n,
        predictions=predictions,
        disturbance=disturbance,
    )


def _feed(rec: StepRecorder, answers, delay=0.0):
    na, n = rec.agents, rec.horizon
    for k, a in enumerate(answers):
        rec.record(
            x=np.full((na, 8), k + 1.0),
            x_measured=np.full((na, 8), k + 1.5),
            u=np.full((na, 3), float(k)),
            x_ref=np.full((na, 8), 2.0),
            disturbance=np.full((na, 3), 0.1 * k),
            roundtrip_ms=1.0,
            delay_s=delay,
            answer=a,
            recovered=a is None,
            prediction=np.full((n, na, 3), float(k)),
        )


def _finish(rec: StepRecorder, plant=None) -> SimLog:
    return rec.finish(
        problem={},
        scenario={},
        seed=3,
        transport="fake",
        versions={},
        crate={},
        wall_time_s=0.1,
        plant={"name": "model"} if plant is None else plant,
    )


def test_recorder_builds_the_log_arrays_with_their_shapes_and_dtypes():
    rec = _recorder()
    _feed(rec, [_answer(0), None, _answer(2)])
    log = _finish(rec)
    k, na = 3, 2
    np.testing.assert_array_equal(log.t, np.arange(k + 1) * 0.05)
    shapes = {
        "x": (k + 1, na, 8),
        "x_measured": (k + 1, na, 8),
        "u": (k, na, 3),
        "x_ref": (k, na, 8),
        "u_prev0": (na, 3),
        "obstacles": (1, 5),
        "solve_time_ms": (k,),
        "roundtrip_ms": (k,),
        "outer_iterations": (k,),
        "inner_iterations": (k,),
        "grad_evaluations": (k,),
        "f_inf": (k,),
        "predictions": (k, 4, na, 3),
        "disturbance": (k, na, 3),
    }
    for name, shape in shapes.items():
        arr = getattr(log, name)
        assert arr.shape == shape, name
        int_valued = name in ("outer_iterations", "inner_iterations", "grad_evaluations")
        assert arr.dtype == (np.int_ if int_valued else np.float64), name
    np.testing.assert_array_equal(log.x[0], 0.0)
    np.testing.assert_array_equal(log.x[3], 3.0)
    np.testing.assert_array_equal(log.x_measured[0], 0.0)
    np.testing.assert_array_equal(log.x_measured[1], 1.5)
    # a step without an answer: no solve, no work, NO_ANSWER, flown on the fallback plan
    assert log.exit_status == ["Converged", NO_ANSWER, "Converged"]
    assert log.recovered == [False, True, False]
    np.testing.assert_array_equal(log.solve_time_ms, [0.5, 0.0, 2.5])
    np.testing.assert_array_equal(log.outer_iterations, [2, 0, 2])
    np.testing.assert_array_equal(log.inner_iterations, [10, 0, 12])
    np.testing.assert_array_equal(log.grad_evaluations, [7, 0, 7])
    assert np.isnan(log.f_inf[0]) and log.f_inf[2] == 1e-3
    np.testing.assert_allclose(log.disturbance[:, 0, 0], [0.0, 0.1, 0.2])
    assert log.plant == {"name": "model"}  # no delay: no delays_s
    back = SimLog.from_dict(json.loads(json.dumps(log.to_dict())))
    assert back.fingerprint() == log.fingerprint()


def test_recorder_leaves_out_what_the_flight_did_not_have():
    """Unreported work, no plans, no observer, measured = true, and a delay per step."""
    rec = _recorder(predictions=False, disturbance=False)
    x0 = rec.x0
    for k in range(2):
        rec.record(
            x=x0 + k,
            x_measured=x0 + k,
            u=np.zeros((2, 3)),
            x_ref=np.zeros((2, 8)),
            disturbance=np.zeros((2, 3)),
            roundtrip_ms=1.0,
            delay_s=0.01,
            answer=_answer(k, grads=None),
            recovered=False,
        )
    log = _finish(rec)
    assert log.grad_evaluations is None and log.predictions is None
    assert log.disturbance is None and log.x_measured is None
    assert log.plant == {"name": "model", "delays_s": [0.01, 0.01]}


def test_recorder_of_zero_steps():
    log = _finish(_recorder())
    assert log.steps == 0 and log.t.shape == (1,) and log.x.shape == (1, 2, 8)
    assert log.u.shape == (0, 2, 3) and log.x_ref.shape == (0, 2, 8)
    assert log.predictions.shape == (0, 4, 2, 3) and log.grad_evaluations.shape == (0,)


# --------------------------------------------------------------------------- a run


def test_fly_ipopt_writes_the_run_folder_without_a_crate(tmp_path):
    """The IPOPT baseline flies through the same pipeline; nothing is built (unit tier)."""
    spec = _two_agents()
    seen = []
    run = fly(
        spec,
        "ipopt",
        tmp_path / "run",
        steps=3,
        seed=1,
        plots=False,
        built=lambda res, secs: seen.append(res),
    )
    assert not seen  # no crate for the baseline
    assert run.log.transport == "ipopt" and run.log.steps == 3 and run.log.seed == 1
    assert run.log.crate["crate_dir"] is None and run.figures == []
    assert run.log_path == tmp_path / "run" / "log.json"
    assert SimLog.load(run.log_path).fingerprint() == run.log.fingerprint()
    assert run.summary_path.is_file() and run.summary["solver"]["exit_status"]
    names = {p.name for p in (tmp_path / "run").iterdir()}
    assert {"log.json", "summary.md", "summary.json"} <= names
    assert (run.replay_path is not None) == ("replay.html" in names)
    md, path = write_comparison(run, run)  # `--controller both` puts it in the crate's folder
    assert path == tmp_path / "run" / "comparison.md" and path.read_text() == md
    assert "cnmpc-gen" in md and "IPOPT (exact)" in md


def test_simulate_command_ipopt_prints_the_run(tmp_path):
    out = tmp_path / "run"
    args = ["simulate", str(PROBLEMS / "formation.yaml"), "--controller", "ipopt"]
    args += ["--steps", "3", "--no-plots", "--out", str(out)]
    for o in TINY_IPOPT:
        args += ["--set", o]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert f"log: {out / 'log.json'}" in lines and f"summary: {out / 'summary.md'}" in lines
    assert any(line.startswith("min separation") for line in lines)
    assert any(
        line.startswith("simulated 3 steps (0.15 s) in ") and line.endswith("ipopt via ipopt")
        for line in lines
    )
    assert not any(line.startswith("crate: ") for line in lines)
    assert SimLog.load(out).transport == "ipopt"


def test_simulate_both_controllers_refuses_one_out_folder(tmp_path):
    args = ["simulate", str(PROBLEMS / "formation.yaml"), "--controller", "both"]
    res = CliRunner().invoke(main, [*args, "--out", str(tmp_path / "run")])
    assert res.exit_code == 2
    assert "--out names one folder" in res.output and not (tmp_path / "run").exists()


def test_comparison_shows_each_runs_infeasible_share():
    a = summarize(hover_log(["Converged", "Infeasible", "Infeasible", "Converged"]))
    b = summarize(hover_log(["Converged"] * 3 + ["NotConvergedIterations"]))
    rows = {q: (va, vb) for q, va, vb in comparison_rows(a, b)}
    assert rows["steps Converged"] == ("50.0 %", "75.0 %")
    assert rows["steps Infeasible"] == ("50.0 %", "0.0 %")
