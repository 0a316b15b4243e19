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
from codegen.report.summary import format_table, summarize, to_markdown
from codegen.runtime import TRANSPORTS
from codegen.runtime.client import INFEASIBLE, NO_ANSWER, Solver, is_usable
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


def _answer(
    k: int,
    grads: int | None = 7,
    depth: float | None = 0.0,
    violated: int | None = 0,
    status: str = "Converged",
) -> SimpleNamespace:
    return SimpleNamespace(
        solve_time_ms=0.5 + k,
        num_outer_iterations=2,
        num_inner_iterations=10 + k,
        num_gradient_evaluations=grads,
        f_inf_norm=None if k == 0 else 1e-3,
        max_depth=depth,
        num_violated=violated,
        exit_status=status,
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
        "max_depth": (k,),
        "num_violated": (k,),
        "f_inf": (k,),
        "predictions": (k, 4, na, 3),
        "disturbance": (k, na, 3),
    }
    for name, shape in shapes.items():
        arr = getattr(log, name)
        assert arr.shape == shape, name
        int_valued = name in (
            "outer_iterations",
            "inner_iterations",
            "grad_evaluations",
            "num_violated",
        )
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
            answer=_answer(k, grads=None, depth=None, violated=None),
            recovered=False,
        )
    log = _finish(rec)
    assert log.grad_evaluations is None and log.predictions is None
    assert log.max_depth is None and log.num_violated is None  # e.g. a plain OpEn server
    assert log.disturbance is None and log.x_measured is None
    assert log.plant == {"name": "model", "delays_s": [0.01, 0.01]}


def test_recorder_of_zero_steps():
    log = _finish(_recorder())
    assert log.steps == 0 and log.t.shape == (1,) and log.x.shape == (1, 2, 8)
    assert log.u.shape == (0, 2, 3) and log.x_ref.shape == (0, 2, 8)
    assert log.predictions.shape == (0, 4, 2, 3) and log.grad_evaluations.shape == (0,)
    assert log.max_depth.shape == (0,) and log.num_violated.shape == (0,)


def test_recorder_logs_the_violation_left_outside_the_fingerprint():
    """Per step the answer's max_depth and num_violated (NaN and 0 for a step without an
    answer), through log.json; they are not part of the fingerprint, and a log.json written
    before them loads with None."""
    rec = _recorder()
    _feed(rec, [_answer(0), None, _answer(2, depth=0.08, violated=18, status=INFEASIBLE)])
    log = _finish(rec)
    np.testing.assert_array_equal(log.max_depth, [0.0, np.nan, 0.08])
    np.testing.assert_array_equal(log.num_violated, [0, 0, 18])
    d = json.loads(json.dumps(log.to_dict(), allow_nan=False))
    assert d["max_depth"] == [0.0, None, 0.08] and d["num_violated"] == [0, 0, 18]
    back = SimLog.from_dict(d)
    np.testing.assert_array_equal(back.max_depth, log.max_depth)
    np.testing.assert_array_equal(back.num_violated, log.num_violated)
    assert back.num_violated.dtype == np.int_
    base = log.fingerprint()
    assert back.fingerprint() == base
    other = SimLog.from_dict(d)
    other.max_depth, other.num_violated = other.max_depth + 1.0, other.num_violated + 1
    assert other.fingerprint() == base
    older = {k: v for k, v in d.items() if k not in ("max_depth", "num_violated")}
    old = SimLog.from_dict(older)
    assert old.max_depth is None and old.num_violated is None
    assert old.fingerprint() == base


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


def test_summary_gives_the_violation_left_by_the_infeasible_steps():
    """Median and max of the answers' max_depth over the Infeasible steps (in mm in the
    table), the step of the max and the most terms violated; nothing without an Infeasible
    step or without logged depths."""
    log = hover_log(["Converged", INFEASIBLE, INFEASIBLE, INFEASIBLE, NO_ANSWER])
    log.max_depth = np.array([0.5, 0.02, 0.08, 0.03, np.nan])  # 0.5: not an Infeasible step
    log.num_violated = np.array([0, 3, 18, 5, 0])
    s = summarize(log)
    sol = s["solver"]
    assert sol["infeasible_median_depth_m"] == pytest.approx(0.03)
    assert (sol["infeasible_max_depth_m"], sol["infeasible_max_depth_step"]) == (0.08, 2)
    assert sol["infeasible_max_violated"] == 18
    row = next(line for line in format_table(s).splitlines() if line.startswith("violation left"))
    assert "3 Infeasible steps, the solver's max_depth: median 30.0 mm, max 80.0 mm" in row
    assert "(step 2;" in row and row.endswith("up to 18 terms violated")
    assert "| violation left | 3 Infeasible steps" in to_markdown(s)
    assert json.loads(json.dumps(s, allow_nan=False))["solver"] == sol
    feasible = hover_log(["Converged"] * 2)
    feasible.max_depth, feasible.num_violated = np.zeros(2), np.zeros(2, int)
    for quiet in (feasible, hover_log([INFEASIBLE])):  # no Infeasible step; no depths logged
        assert "infeasible_max_depth_m" not in summarize(quiet)["solver"]
        assert "violation left" not in format_table(summarize(quiet))
