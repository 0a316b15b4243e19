"""Unreachable terms (docs/solver.md): when plant noise has put two agents inside the planning
margin, the constraints on the first predicted positions cannot be met by any input. With
`solver.unreachable_ratio` the solver sets those terms aside and converges on the rest
(`ConvergedUnreachable`); without it the outer loop runs to its cap with c at its limit.
Everything is judged in NumPy from the returned inputs.
"""

from __future__ import annotations

import numpy as np
import pytest

from codegen.runtime.client import Solver as TcpSolver
from codegen.runtime.inproc import InProcessSolver
from codegen.spec.layout import Layout
from codegen.verify.metrics import predicted_states

BASE = ("agents=2", "solver.max_time_ms=null")
GAP = 0.45  # m between the agents: above r_safety (0.4), inside the planning radius (0.5)
CLOSING = 0.02  # m/s each, towards the other


def parameter(spec) -> np.ndarray:
    lay = Layout(spec.agents, spec.horizon.N, spec.obstacles.capacity)
    x0 = np.zeros((2, 8))
    x0[:, 2] = 1.0
    x0[:, 1] = [-GAP / 2, GAP / 2]
    x0[:, 4] = [CLOSING, -CLOSING]
    x_ref = np.zeros((2, 8))
    x_ref[:, 1:3] = [[-0.25, 1.0], [0.25, 1.0]]
    u_prev = np.tile([spec.model.g, 0.0, 0.0], (2, 1))
    return lay.pack_p(x0, u_prev, x_ref, np.zeros((spec.obstacles.capacity, 5)))


def distances(spec, p, z) -> np.ndarray:
    """Horizontal distance of the pair at every predicted state j = 0..N."""
    xs = predicted_states(spec, p, z)
    return np.hypot(*(xs[:, 0, :2] - xs[:, 1, :2]).T)


@pytest.fixture(scope="module")
def shipped(crates):
    return crates("formation.yaml", BASE)


def test_fixed_first_positions_are_set_aside(shipped):
    spec, res = shipped
    assert spec.solver.unreachable_ratio == 0.9 and spec.separation.margin == 0.1
    planning = spec.separation.r_safety + spec.separation.margin
    p = parameter(spec)
    with InProcessSolver(res.crate_dir) as s:
        sol = s.solve_raw(p)
    d = distances(spec, p, sol.solution)
    # j = 1 is fixed by x0 (Euler: p1 = p0 + ts v0), so its shortfall is a constant.
    assert d[1] == pytest.approx(GAP - 2 * CLOSING * spec.horizon.ts, abs=1e-12)
    assert planning - d[1] > 0.05 - 1e-9
    assert sol.exit_status == "ConvergedUnreachable", sol
    assert sol.usable and not sol.converged
    assert sol.num_unreachable >= 1
    assert sol.f_inf_norm > 0.05  # the true ||F||_inf, unreachable terms included
    # From j = 10 on (where the inputs can move the agents apart by 0.1 m) every predicted
    # state keeps the planning radius, to the infeasibility tolerance; none comes closer
    # than r_safety.
    assert np.all(d[10:] >= planning - 2e-3), np.round(d, 4)
    assert np.all(d[1:] >= spec.separation.r_safety - 1e-9)
    assert sol.violations["rate"] <= spec.solver.infeasibility_tolerance
    assert sol.num_outer_iterations <= 5, sol
    # The TCP server reports the same (num_unreachable is on the wire).
    with TcpSolver.start(res.crate_dir) as server:
        tcp = server.solve_raw(p)
    assert (tcp.exit_status, tcp.num_unreachable) == (sol.exit_status, sol.num_unreachable)
    np.testing.assert_array_equal(tcp.solution, sol.solution)


def test_without_the_option_the_solve_ends_infeasible_before_the_cap(crates, shipped):
    """Without unreachable_ratio the terms x0 fixes (j <= 2) are still violated when a penalty
    increase stops moving the violation: that is infeasibility with evidence (docs/solver.md,
    "When a step has no feasible plan"), so the solve ends Infeasible there instead of raising
    c to the cap (which it did until 0.5.0, ending NotConvergedIterations)."""
    spec, res = crates("formation.yaml", (*BASE, "solver.unreachable_ratio=null"))
    assert spec.solver.unreachable_ratio is None
    p = parameter(spec)
    with InProcessSolver(res.crate_dir) as s:
        plain = s.solve_raw(p)
    with InProcessSolver(shipped[1].crate_dir) as s:
        aside = s.solve_raw(p)
    assert plain.exit_status == "Infeasible", plain
    assert plain.num_unreachable == 0
    assert plain.num_violated >= 1 and plain.max_depth > spec.solver.infeasibility_tolerance
    assert plain.penalty < spec.solver.max_penalty, plain
    planning = spec.separation.r_safety + spec.separation.margin
    for sol in (plain, aside):
        assert np.all(distances(spec, p, sol.solution)[10:] >= planning - 2e-3)


def test_gradient_budget_bounds_the_solve_and_changes_nothing_it_does_not_reach(crates, shipped):
    """solver.max_gradient_evaluations (docs/solver.md, "A work budget"): a budget of half the
    work this hard state takes ends the solve NotConvergedIterations within one PANOC iteration
    (7 evaluations) of it, with a usable plan in the box; a budget equal to the work it takes
    returns the same answer bit for bit."""
    spec, res = shipped
    p = parameter(spec)
    with InProcessSolver(res.crate_dir) as s:
        free = s.solve_raw(p)
    work = free.num_gradient_evaluations
    assert work > 60, free
    for budget in (work // 2, work):
        _, capped_res = crates(
            "formation.yaml", (*BASE, f"solver.max_gradient_evaluations={budget}")
        )
        with InProcessSolver(capped_res.crate_dir) as s:
            capped = s.solve_raw(p)
        if budget == work:
            assert capped.exit_status == free.exit_status
            np.testing.assert_array_equal(capped.solution, free.solution)
            assert capped.num_gradient_evaluations == work
            continue
        assert capped.exit_status == "NotConvergedIterations", capped
        assert budget <= capped.num_gradient_evaluations < budget + 7, capped
        z = np.asarray(capped.solution).reshape(-1, 3)
        assert np.all(np.isfinite(z))
        assert np.all(z >= np.asarray(spec.inputs.min) - 1e-12)
        assert np.all(z <= np.asarray(spec.inputs.max) + 1e-12)
