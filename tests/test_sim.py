"""Closed-loop simulation of the shipped scenarios (codegen.sim.loop, .summary, .plots).

Every figure of merit is recomputed in NumPy from the log (codegen.verify.metrics), never taken from
the solver's report. Crates are built once per session (the ``crates`` fixture of conftest.py).

The threshold runs use the shipped settings with ``solver.max_time_ms=null``: with the 50 ms
limit the iteration counts, and so the trajectories, depend on the machine's load, which would
make thresholds flaky; the deadline behaviour is covered by ``test_deployment_settings_run``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import PROBLEMS
from support.logs import hover_log

from cli import main
from codegen.report.summary import format_table, summarize, write_summary
from codegen.runtime.client import Solver, read_manifest
from codegen.sim.log import SimLog, run_dir
from codegen.sim.loop import effective_spec, simulate
from codegen.sim.plants import ModelPlant, noise_vector
from codegen.spec.layout import NX
from codegen.spec.loader import load_problem
from codegen.symbolic.dynamics import euler_np
from codegen.verify import metrics

pytestmark = pytest.mark.slow

SCENARIOS = ("formation", "crossing", "obstacle_course")
#: Settings under test on top of each shipped problem file: none, the files carry the
#: recommended closed-loop settings (docs/solver.md).
TUNED: tuple[str, ...] = ()
DETERMINISTIC = ("solver.max_time_ms=null",)
NOISE_FREE = ("scenario.noise.position=0", "scenario.noise.velocity=0", "scenario.noise.attitude=0")
#: The exactly symmetric crossing is a saddle: the four agents meet at the origin, the
#: separation gradients cancel by mirror symmetry and no gradient method can pick a side.
#: Noise breaks the symmetry; the noise-free run rotates the start by 2 degrees instead.
_A = math.radians(2.0)
CROSSING_ROTATED = "scenario.start=" + json.dumps(
    [
        [
            round(x * math.cos(_A) - y * math.sin(_A), 4),
            round(x * math.sin(_A) + y * math.cos(_A), 4),
            1.0,
        ]
        for x, y in [(2, 0), (-2, 0), (0, 2), (0, -2)]
    ]
)

#: The mean tracking error over the last 2 s (worst agent) that each scenario meets: a guard
#: against regressions, not a target. The target is a paired comparison with the exact
#: optimum (docs/quality.md; not yet made for the formation). The formation's figure is
#: chaotic in the solver's details (its spacing equals the planning radius, so the agents
#: jostle): with separation.vertical_margin 0.1, over noise seeds 0-9 at Na = 4 the worst
#: agent spans 0.10-0.35 m (seed 0: 0.204 m) and the agent-mean over seeds 1-8 spans
#: 0.071-0.194 m (runs/q_form_AB in docs/quality.md).
TRACKING_BOUND_M = {"formation": 0.25, "crossing": 0.1, "obstacle_course": 0.12}


# Thresholds (nominal radii; docs/model.md r_safety = 0.4 m).
MIN_SEPARATION_M = 0.36
MAX_PENETRATION_M = 0.02
RATE_TOL = 1e-3  # rad per step above the rate limit
NOISE_FREE_TOL = 1e-3  # m (separation, obstacles) and rad (rate) in a noise-free run


def _spec_and_crate(crates, name: str, extra=()):
    spec, res = crates(f"{name}.yaml", (*TUNED, *DETERMINISTIC, *extra))
    return effective_spec(spec), res.crate_dir


@pytest.fixture(scope="module")
def runs(crates):
    """name -> (spec, log, summary) of the noisy run of every scenario (stdin transport)."""
    out = {}
    for name in SCENARIOS:
        spec, crate = _spec_and_crate(crates, name)
        log = simulate(spec, crate, "stdin")
        out[name] = (spec, log, summarize(log, spec))
    return out


@pytest.fixture(scope="module")
def noise_free_runs(crates):
    out = {}
    for name in SCENARIOS:
        extra = NOISE_FREE + ((CROSSING_ROTATED,) if name == "crossing" else ())
        spec, crate = _spec_and_crate(crates, name)
        spec = effective_spec(
            load_problem(PROBLEMS / f"{name}.yaml", [*TUNED, *DETERMINISTIC, *extra])
        )
        log = simulate(spec, crate, "stdin")
        out[name] = (spec, log, summarize(log, spec))
    return out


# --------------------------------------------------------------------------- the plant


def test_plant_without_noise_is_the_euler_model():
    spec = load_problem(PROBLEMS / "formation.yaml", NOISE_FREE)
    rng = np.random.default_rng(1)
    x = rng.normal(size=(spec.agents, NX)) * 0.1
    u = np.tile([10.0, 0.1, -0.1], (spec.agents, 1))
    plant = ModelPlant(spec.model, np.zeros(NX), rng)
    plant.reset(x)
    nxt = plant.step(u, spec.horizon.ts)
    np.testing.assert_array_equal(nxt, euler_np(x, u, spec.model, spec.horizon.ts))


def test_plant_noise_has_the_documented_std():
    spec = load_problem(PROBLEMS / "formation.yaml")
    std = noise_vector(spec)
    np.testing.assert_allclose(std, [0.01] * 3 + [0.005] * 3 + [0.001] * 2)
    rng = np.random.default_rng(0)
    x = np.zeros((20000, NX))
    u = np.tile([spec.model.g, 0.0, 0.0], (20000, 1))
    plant = ModelPlant(spec.model, std, rng)
    plant.reset(x)
    w = plant.step(u, spec.horizon.ts) - euler_np(x, u, spec.model, spec.horizon.ts)
    np.testing.assert_allclose(w.std(axis=0), std, rtol=0.03)


def test_simulate_with_a_fake_transport_follows_the_loop(crates):
    """The loop sends p = (measured x, previous u, reference, obstacles), applies z[0]."""
    spec, crate = _spec_and_crate(crates, "formation")
    na, n = spec.agents, spec.horizon.N
    seen = []

    class Hover:  # a Transport: answers Run requests as the server would
        name = "fake"

        def request(self, request, timeout=None, expect_answer=True):
            seen.append(np.array(request["Run"]["parameter"]))
            u = np.tile([spec.model.g, 0.0, 0.01 * len(seen)], n * na)
            return {
                "exit_status": "Converged",
                "num_outer_iterations": 1,
                "num_inner_iterations": 1,
                "last_problem_norm_fpr": 0.0,
                "delta_y_norm_over_c": 0.0,
                "solve_time_ms": 0.1,
                "penalty": 1.0,
                "solution": u.tolist(),
                "lagrange_multipliers": [],
                "f_inf_norm": None,
            }

        def close(self):
            pass

    log = simulate(spec, crate, Solver(Hover(), manifest=read_manifest(crate)), steps=60, seed=3)
    assert log.transport == "fake" and np.isnan(log.f_inf).all()
    assert log.grad_evaluations is None  # a server that does not report its work
    from codegen.spec.layout import Layout

    lay = Layout(na, n, spec.obstacles.capacity)
    b = lay.unpack_p(seen[0])
    np.testing.assert_allclose(b["x0"][:, :3], spec.scenario.start)
    np.testing.assert_allclose(b["u_prev"], np.tile([spec.model.g, 0, 0], (na, 1)))
    np.testing.assert_allclose(b["x_ref"][:, 3:], 0.0)
    np.testing.assert_allclose(b["obstacles"][0], spec.scenario.obstacles[0].as_param())
    for k in (1, 51):
        b = lay.unpack_p(seen[k])
        np.testing.assert_allclose(b["x0"], log.x[k])
        np.testing.assert_allclose(b["u_prev"], log.u[k - 1])
        np.testing.assert_allclose(b["x_ref"][:, :3], spec.scenario.reference_at(k * 0.05))
    assert log.u[10, 0, 2] == pytest.approx(0.11)
    assert log.x_ref[49, 0, 0] == 0.0 and log.x_ref[50, 0, 0] == 6.0  # from step k = 50 on


# --------------------------------------------------------------------------- the scenarios


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_completes_and_log_round_trips(runs, name, tmp_path):
    spec, log, summ = runs[name]
    k = spec.scenario.num_steps(spec.horizon.ts)
    na = spec.agents
    assert log.t.shape == (k + 1,) and log.x.shape == (k + 1, na, 8)
    assert log.u.shape == (k, na, 3) and log.x_ref.shape == (k, na, 8)
    assert log.obstacles.shape == (len(spec.scenario.obstacles), 5)
    for a in (log.solve_time_ms, log.outer_iterations, log.inner_iterations, log.f_inf):
        assert a.shape == (k,)
    assert len(log.exit_status) == k and np.all(np.isfinite(log.x))
    assert "NotConvergedNotFiniteComputation" not in summ["solver"]["exit_status"]
    path = log.save(tmp_path)
    back = SimLog.load(path)
    for f in ("t", "x", "u", "x_ref", "solve_time_ms", "f_inf"):
        np.testing.assert_array_equal(getattr(back, f), getattr(log, f))
    assert log.grad_evaluations is None  # solve-stdin does not report the work
    assert back.exit_status == log.exit_status and back.problem == log.problem
    assert summarize(back) == summ
    assert back.fingerprint() == log.fingerprint()
    md = write_summary(summ, tmp_path)
    assert "min separation" in md.read_text() and "min separation" in format_table(summ)


#: The fingerprints (SimLog.fingerprint) of the shipped scenarios flown with no time limit at
#: the scenario's own noise seed. A change that alters these flights on purpose (the solver,
#: the plant, the noise) updates this table in the same commit and says why; any other change
#: must leave them as they are, whatever the transport (docs/simulation.md, "Fingerprints").
PINNED_FINGERPRINTS = {
    "formation": "24cba7fc3e6f2f8b",
    "crossing": "1f8f2d58c4a9c2f4",
    "obstacle_course": "a5b71aef53b02881",
}


@pytest.mark.parametrize("name", SCENARIOS)
def test_flights_keep_their_pinned_fingerprints(runs, name):
    assert runs[name][1].fingerprint() == PINNED_FINGERPRINTS[name]


def test_fingerprint_covers_states_inputs_statuses_and_iterations(runs):
    """A change of one state, input, status or iteration count changes the fingerprint."""
    import copy

    _, log, _ = runs[SCENARIOS[0]]
    base = log.fingerprint()
    for name in ("x", "u", "outer_iterations", "inner_iterations", "exit_status"):
        other = copy.deepcopy(log)
        value = getattr(other, name)
        if name == "exit_status":
            value[-1] = value[-1] + "?"
        else:
            value.flat[-1] += 1
        assert other.fingerprint() != base, name
    other = copy.deepcopy(log)
    other.solve_time_ms = other.solve_time_ms + 1.0  # timing is not part of it
    assert other.fingerprint() == base


@pytest.mark.parametrize("name", SCENARIOS)
def test_tracking_error_last_2s(runs, name):
    _, _, summ = runs[name]
    errs = [round(a["mean_error_last_2s_m"], 4) for a in summ["tracking"]]
    assert max(errs) < TRACKING_BOUND_M[name], errs


@pytest.mark.parametrize("name", SCENARIOS)
def test_separation(runs, name):
    spec, log, summ = runs[name]
    short = metrics.separation_shortfall(
        log.x[:, :, :3], MIN_SEPARATION_M, spec.separation.half_height
    )
    assert short == 0.0, summ["separation"]


@pytest.mark.parametrize("name", ["formation", "obstacle_course"])
def test_obstacle_penetration(runs, name):
    _, log, summ = runs[name]
    pen = metrics.obstacle_penetration(log.x[:, :, :3], log.obstacles)
    assert pen <= MAX_PENETRATION_M, summ["obstacles"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_inputs_within_bounds(runs, name):
    spec, log, _ = runs[name]
    excess = metrics.bounds_excess(log.u, spec.inputs.min, spec.inputs.max)
    assert excess <= 1e-12


@pytest.mark.parametrize("name", SCENARIOS)
def test_rate_limits(runs, name):
    spec, log, summ = runs[name]
    excess = metrics.rate_excess(log.u, log.u_prev0, spec.inputs.rate_max)
    assert excess <= RATE_TOL, summ["inputs"]


@pytest.mark.parametrize("name", SCENARIOS)
def test_noise_free_run_has_no_violation(noise_free_runs, name):
    spec, log, summ = noise_free_runs[name]
    pos = log.x[:, :, :3]
    worst = {
        "separation": metrics.separation_shortfall(
            pos, spec.separation.r_safety, spec.separation.half_height
        ),
        "obstacle": metrics.obstacle_penetration(pos, log.obstacles),
        "rate": metrics.rate_excess(log.u, log.u_prev0, spec.inputs.rate_max),
        "bounds": metrics.bounds_excess(log.u, spec.inputs.min, spec.inputs.max),
    }
    assert max(worst.values()) <= NOISE_FREE_TOL, worst
    assert max(a["final_error_m"] for a in summ["tracking"]) < 0.01


def test_same_seed_same_log(crates):
    spec, crate = _spec_and_crate(crates, "formation")
    a = simulate(spec, crate, "stdin", steps=120, seed=5)
    b = simulate(spec, crate, "stdin", steps=120, seed=5)
    c = simulate(spec, crate, "stdin", steps=120, seed=6)
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)
    assert a.exit_status == b.exit_status
    np.testing.assert_array_equal(a.outer_iterations, b.outer_iterations)
    assert np.max(np.abs(a.x - c.x)) > 1e-3  # another seed, another run


def test_tcp_transport_matches_stdin(crates):
    """The deployment path (server + client, server-side warm start) flies the same loop."""
    pytest.importorskip("codegen.runtime.client")
    spec, crate = _spec_and_crate(crates, "crossing")
    a = simulate(spec, crate, "stdin", steps=80)
    b = simulate(spec, crate, "tcp", steps=80)
    assert b.transport == "tcp"
    np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-9)
    np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)
    # The server reports every solve's work: at least one gradient per inner iteration (and
    # one to start); it survives the log's round trip and reaches the summary.
    assert np.all(b.grad_evaluations > b.inner_iterations)
    back = SimLog.from_dict(json.loads(json.dumps(b.to_dict())))
    np.testing.assert_array_equal(back.grad_evaluations, b.grad_evaluations)
    summ = summarize(b, spec)
    assert summ["solver"]["max_grad_evaluations"] == b.grad_evaluations.max()
    assert "gradient evaluations mean" in format_table(summ)


def test_deployment_settings_run(crates):
    """With the 50 ms time limit (shipped): the loop completes, the summary counts deadlines."""
    spec, res = crates("formation.yaml", TUNED)
    log = simulate(effective_spec(spec), res.crate_dir, "stdin", steps=80)
    s = summarize(log, spec)
    assert spec.solver.max_time_ms == 50.0
    assert s["solver"]["steps_over_deadline"] == int(np.sum(log.solve_time_ms > 50.0))
    assert sum(s["solver"]["exit_status"].values()) == 80 and np.all(np.isfinite(log.u))


# --------------------------------------------------------------------------- figures, command


def test_plots(runs, tmp_path):
    pytest.importorskip("matplotlib")
    from codegen.report.plots import FIGURES, plot_all

    spec, log, _ = runs["obstacle_course"]
    paths = plot_all(log, spec, tmp_path)
    assert [p.stem for p in paths] == list(FIGURES)
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 20_000


def test_simulate_command(crates, tmp_path):
    """`cnmpc-gen simulate` writes the run folder (log, summary, replay) and prints the table
    and the files, in that order; exit 0."""
    _, crate = _spec_and_crate(crates, "crossing")  # the same problem: normally a cache hit
    args = [
        "simulate",
        str(PROBLEMS / "crossing.yaml"),
        "--steps",
        "30",
        "--no-plots",
        "--transport",
        "stdin",
        "--crate-dir",
        str(crate),
        "--out",
        str(tmp_path / "run"),
    ]
    for o in (*TUNED, *DETERMINISTIC, "scenario.seed=2"):
        args += ["--set", o]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 0, res.output
    log = SimLog.load(tmp_path / "run")
    assert log.steps == 30 and log.seed == 2 and log.transport == "stdin"
    files = {p.name for p in (tmp_path / "run").iterdir()}
    assert files == {"log.json", "summary.md", "summary.json", "replay.html"}
    firsts = [line.split()[0] for line in res.stdout.splitlines()]
    order = ["crate:", "replay:", "run", "simulated", "log:", "summary:"]
    assert [w for w in firsts if w in order] == order
    assert f"log: {tmp_path / 'run' / 'log.json'}" in res.stdout.splitlines()


def test_simulate_bad_scenario_exit_2(tmp_path):
    res = CliRunner().invoke(
        main,
        [
            "simulate",
            str(PROBLEMS / "crossing.yaml"),
            "--scenario",
            "swop:3",
            "--out",
            str(tmp_path / "never"),
        ],
    )
    assert res.exit_code == 2 and "swap:3" in res.output
    assert not (tmp_path / "never").exists()


def test_run_dir_names_do_not_collide():
    spec = load_problem(PROBLEMS / "crossing.yaml")
    names = {
        run_dir(spec),
        run_dir(spec, "swap:3"),
        run_dir(spec, "swap:3", 1),
        run_dir(spec, "swap:3", 1, "ipopt"),
        run_dir(spec, None, 1),
        run_dir(spec, "problems/scenarios/crossing.yaml"),
    }
    assert len(names) == 6
    assert run_dir(spec) == Path("runs") / "crossing_4"
    assert run_dir(spec, "swap:3", 1, "ipopt") == Path("runs") / "crossing_4_swap-3_s1_ipopt"


def test_log_predictions_are_the_plans(crates, tmp_path):
    """`log_predictions`: every step's predicted positions, equal to a NumPy rollout of the
    plan from the state the step measured; saved and read back exactly."""
    spec, crate = _spec_and_crate(crates, "crossing")
    log = simulate(spec, crate, "inproc", steps=8, log_predictions=True)
    assert log.predictions is not None
    assert log.predictions.shape == (8, spec.horizon.N, spec.agents, 3)
    k = 5
    # the plan of step k starts from x[k] under input u[k]: its first state is Euler(x[k], u[k])
    first = euler_np(log.x[k], log.u[k], spec.model, spec.horizon.ts)[:, :3]
    np.testing.assert_allclose(log.predictions[k, 0], first, rtol=0, atol=1e-12)
    log.save(tmp_path)
    back = SimLog.load(tmp_path)
    np.testing.assert_array_equal(back.predictions, log.predictions)
    assert SimLog.load(tmp_path).predictions is not None
    plain = simulate(spec, crate, "inproc", steps=3)
    assert plain.predictions is None and "predictions" in plain.to_dict()


def test_summary_counts_infeasible_as_its_own_status():
    """The summary's statuses in code order with their shares; Infeasible (usable) is not
    counted as not converged, a step without an answer is."""
    statuses = ["Infeasible", "Converged", "Converged", "Infeasible", "NoAnswer"]
    statuses += ["NotConvergedOutOfTime", "ConvergedUnreachable", "Converged"]
    sol = summarize(hover_log(statuses))["solver"]
    assert sol["exit_status"] == {
        "Converged": 3,
        "NotConvergedOutOfTime": 1,
        "ConvergedUnreachable": 1,
        "Infeasible": 2,
        "NoAnswer": 1,
    }
    assert list(sol["exit_status"]) == list(sol["exit_status_share"])
    assert list(sol["exit_status"])[:4] == [
        "Converged",
        "NotConvergedOutOfTime",
        "ConvergedUnreachable",
        "Infeasible",
    ]
    assert sol["exit_status_share"]["Infeasible"] == pytest.approx(0.25)
    assert sol["not_converged_share"] == pytest.approx(0.25)
    row = next(
        line
        for line in format_table(summarize(hover_log(statuses))).splitlines()
        if line.startswith("exit status")
    )
    assert "Infeasible 2 (25.0%)" in row and row.endswith("; not converged 25.0%")
