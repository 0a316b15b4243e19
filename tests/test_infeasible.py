"""The Infeasible status end to end (docs/solver.md, "Exit statuses"; issue 28).

Two agents hovering 0.42 m apart are 0.08 m inside the planning radius (r_safety 0.4 + margin
0.1) at the first predicted positions, which x0 fixes: no plan meets the planning sets, and
the crate (without unreachable-term detection, conftest_server.INFEASIBLE_OVERRIDES) ends
Infeasible with the violation left in `num_violated` and `max_depth`. Both are checked against
the depths recomputed in NumPy from the returned inputs (codegen.verify.metrics.plan_depths,
independent of the solver's report), and the plan against IPOPT's exact one on the crate's own
planning sets (as the audit judges a flight). 1 m apart the same crate converges with nothing
left. Status and the two members are then the same through every transport
(codegen.runtime.TRANSPORTS); OpEn's client is in tests/test_opengen_client.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest_server import FEASIBLE_GAP, INFEASIBLE_OVERRIDES, INSIDE_GAP, pair_parameter

from codegen.experiments.audit import FIXED_STATES
from codegen.runtime import TRANSPORTS, open_solver
from codegen.runtime.client import CONVERGED, INFEASIBLE
from codegen.spec.layout import Layout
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
