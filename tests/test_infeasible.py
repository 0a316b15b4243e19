"""The Infeasible status end to end (docs/solver.md, "Exit statuses"; issue 28).

Two agents hovering 0.42 m apart are 0.08 m inside the planning radius (r_safety 0.4 + margin
0.1) at the first predicted positions, which x0 fixes: no plan meets the planning sets, and
the crate (without unreachable-term detection, conftest_server.INFEASIBLE_OVERRIDES) ends
Infeasible with the violation left in `num_violated` and `max_depth`. Both are checked against
the depths recomputed in NumPy from the returned inputs (codegen.verify.metrics.plan_depths,
independent of the solver's report), and the plan against IPOPT's exact one on the crate's own
planning sets (as the audit judges a flight). 1 m apart the same crate converges with nothing
left. Status and the two members are then the same through every transport
(codegen.runtime.TRANSPORTS; OpEn's client: tests/test_opengen_client.py), and a closed loop
started inside the margin logs them per step (SimLog.max_depth, num_violated) and summarizes
the violation its Infeasible steps left.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import PROBLEMS
from conftest_server import FEASIBLE_GAP, INFEASIBLE_OVERRIDES, INSIDE_GAP, pair_parameter

from codegen.experiments.audit import FIXED_STATES
from codegen.report.summary import format_table, summarize
from codegen.runtime import TRANSPORTS, open_solver
from codegen.runtime.client import CONVERGED, INFEASIBLE
from codegen.sim.log import SimLog
from codegen.sim.loop import effective_spec, simulate
from codegen.spec.layout import Layout
from codegen.spec.loader import load_problem
from codegen.verify import metrics
from codegen.verify.ipopt import IpoptReference

#: How much deeper than IPOPT's exact plan the crate's may lie (m): "a few mm".
EXACT_SLACK = 3e-3
GAPS = {INFEASIBLE: INSIDE_GAP, CONVERGED: FEASIBLE_GAP}


@pytest.fixture(scope="module")
def plain(crates):
    """(spec, crate_dir, {status: (p, the in-process answer)}): one cold solve per state."""
    spec, res = crates("formation.yaml", INFEASIBLE_OVERRIDES)
    lay = Layout.from_spec(spec)
    answers = {}
    for status, gap in GAPS.items():
        p = pair_parameter(lay, gap)
        with open_solver("inproc", res.crate_dir) as s:
            answers[status] = (p, s.solve_raw(p))
    return spec, res.crate_dir, answers


def test_inside_the_planning_margin_at_j1_ends_infeasible(plain):
    spec, _, answers = plain
    p, a = answers[INFEASIBLE]
    tol = spec.solver.infeasibility_tolerance
    assert a.exit_status == INFEASIBLE, a
    assert a.usable and not a.converged
    sets = IpoptReference(spec, tol=1e-6)  # the crate's own margins, as the audit's
    z = np.asarray(a.solution)
    depths = metrics.plan_depths(spec, sets, p, z)
    # j = 1: the pair 0.08 m inside, whatever the inputs (Euler: p1 = p0 + ts v0 = p0).
    assert depths.per_state()[0] == pytest.approx(0.08, abs=1e-12)
    assert a.num_violated >= 1
    assert a.max_depth == pytest.approx(depths.max(), abs=1e-9)
    assert a.num_violated == depths.num_violated(tol)
    assert metrics.bounds_excess(z.reshape(-1, 2, 3), spec.inputs.min, spec.inputs.max) == 0
    # The least-violating plan: IPOPT's exact one (from the hover guess) is not shallower by
    # more than a few mm, over the plan and past the states x0 fixes.
    hover = np.tile(np.clip(spec.u_ref, spec.inputs.min, spec.inputs.max), spec.horizon.N * 2)
    exact = metrics.plan_depths(spec, sets, p, sets.solve(p, hover).z)
    assert exact.max() > tol  # the exact plan cannot meet the sets either
    assert depths.max() - exact.max() <= EXACT_SLACK
    late, exact_late = (d.per_state()[FIXED_STATES:].max() for d in (depths, exact))
    assert late - exact_late <= EXACT_SLACK, (late, exact_late)


def test_outside_the_planning_margin_converges_with_nothing_left(plain):
    spec, _, answers = plain
    p, a = answers[CONVERGED]
    assert a.exit_status == CONVERGED, a
    assert (a.num_violated, a.max_depth, a.num_unreachable) == (0, 0.0, 0)
    sets = IpoptReference(spec, tol=1e-6)
    assert metrics.plan_depths(spec, sets, p, np.asarray(a.solution)).max() == 0.0


@pytest.mark.parametrize("kind", [k for k in TRANSPORTS if k != "inproc"])
def test_every_transport_carries_the_status_and_the_violation_left(plain, kind):
    """A cold solve of each state through `kind` answers exactly as in process: status,
    num_unreachable, num_violated, max_depth (bit for bit) and the plan."""
    _, crate_dir, answers = plain
    for status, (p, ref) in answers.items():
        with open_solver(kind, crate_dir) as s:
            assert s.transport.name == kind
            a = s.solve_raw(p)
        assert a.exit_status == status
        assert (a.num_unreachable, a.num_violated, a.max_depth) == (
            ref.num_unreachable,
            ref.num_violated,
            ref.max_depth,
        )
        assert isinstance(a.num_violated, int) and isinstance(a.max_depth, float)
        np.testing.assert_array_equal(a.solution, ref.solution)


def test_a_flight_started_inside_the_margin_logs_the_violation_left(plain):
    """The formation scenario started with the pair 0.42 m apart at 1 m: the first steps end
    Infeasible, later ones converge; every step's max_depth and num_violated are in the log
    (the same through the C ABI and solve-stdin, like the flight), survive log.json, and the
    summary gives the Infeasible steps' violation left."""
    start = "scenario.start=" + json.dumps([[0.0, 0.0, 1.0], [0.0, INSIDE_GAP, 1.0]])
    spec = effective_spec(load_problem(PROBLEMS / "formation.yaml", [*INFEASIBLE_OVERRIDES, start]))
    _, crate_dir, _ = plain
    logs = {kind: simulate(spec, crate_dir, kind, steps=12) for kind in ("inproc", "stdin")}
    log = logs["inproc"]
    assert log.fingerprint() == logs["stdin"].fingerprint()
    for other in logs.values():
        np.testing.assert_array_equal(other.max_depth, log.max_depth)
        np.testing.assert_array_equal(other.num_violated, log.num_violated)
    tol = spec.solver.infeasibility_tolerance
    infeasible = np.array([s == INFEASIBLE for s in log.exit_status])
    assert log.exit_status[0] == INFEASIBLE and CONVERGED in log.exit_status
    assert log.max_depth[0] == pytest.approx(0.08, abs=1e-9)
    assert np.all(log.max_depth[infeasible] > tol) and np.all(log.num_violated[infeasible] >= 1)
    converged = np.array([s == CONVERGED for s in log.exit_status])
    assert np.all(log.max_depth[converged] <= tol) and np.all(log.num_violated[converged] == 0)
    back = SimLog.from_dict(json.loads(json.dumps(log.to_dict(), allow_nan=False)))
    np.testing.assert_array_equal(back.max_depth, log.max_depth)
    sol = summarize(back, spec)["solver"]
    assert sol["infeasible_max_depth_m"] == log.max_depth[infeasible].max()
    assert sol["infeasible_median_depth_m"] == float(np.median(log.max_depth[infeasible]))
    assert "violation left" in format_table(summarize(back, spec))
