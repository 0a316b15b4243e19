"""The exact IPOPT baseline (codegen.verify.ipopt) as a controller behind the transport seam.

Every constraint is recomputed in plain NumPy from the returned inputs (Euler rollout,
codegen.verify.metrics); no test trusts IPOPT's own report. No crate is built.
"""

import numpy as np
import pytest

from codegen.runtime.client import Solver, SolverConnectionError
from codegen.spec.layout import Layout
from codegen.spec.loader import load_problem
from codegen.symbolic.dynamics import euler_np
from codegen.verify import metrics
from codegen.verify.ipopt import IpoptReference, reach_boxes
from codegen.verify.ipopt_controller import IpoptTransport, exit_status

NOMINAL = ("separation.margin=0", "obstacles.margin=0")
TOL = 1e-6


def spec_for(na: int):
    return load_problem("problems/formation.yaml", [f"agents={na}", *NOMINAL])


@pytest.fixture(scope="module")
def two():
    """(spec, transport) for two agents, nominal radii."""
    spec = spec_for(2)
    return spec, IpoptTransport(spec)


def states(na: int, pos, ref, vel=None):
    x0, xr = np.zeros((na, 8)), np.zeros((na, 8))
    x0[:, :3], xr[:, :3] = pos, ref
    if vel is not None:
        x0[:, 3:6] = vel
    return x0, xr


def run(t: IpoptTransport, p, **extra) -> dict:
    answer = t.request({"Run": {"parameter": list(map(float, p)), **extra}})
    assert "type" not in answer, answer
    return answer


def exact_violation(spec, p, z) -> float:
    """Largest violation of docs/model.md's sets (finite heights, half-height), in metres/rad."""
    return metrics.violations(spec, p, np.asarray(z), planning=False).max()


def hover_p(spec, x0, xr, obstacles=()):
    lay = Layout(spec.agents, spec.horizon.N, spec.obstacles.capacity)
    return lay.pack_p(x0, np.tile(spec.u_ref, (spec.agents, 1)), xr, list(obstacles))


# -- (a) finite-height cylinders ---------------------------------------------------------------
def test_flies_over_a_short_cylinder_without_detour(two):
    spec, t = two
    # Agent 0 at 2 m flies along y = 0 over a 1 m tall cylinder (top at 1 m); agent 1 is far.
    x0, xr = states(2, [[0.5, 0, 2], [0, 6, 1]], [[6, 0, 2], [0, 6, 1]], [[1.5, 0, 0], [0] * 3])
    short = hover_p(spec, x0, xr, [[3, 0, 0.5, 0.8, 1.0]])
    tall = hover_p(spec, x0, xr, [[3, 0, 0.5, 0.8, 100.0]])  # as good as infinitely tall
    free = hover_p(spec, x0, xr)
    z_short = np.asarray(run(t, short, cold_start=True)["solution"])
    z_tall = np.asarray(run(t, tall, cold_start=True)["solution"])
    z_free = np.asarray(run(t, free, cold_start=True)["solution"])
    xs = metrics.predicted_states(spec, short, z_short)
    assert np.min(np.hypot(xs[1:, 0, 0] - 3, xs[1:, 0, 1])) < 0.1  # it passes over the centre
    assert np.min(xs[1:, 0, 2]) > 1.0  # above the top
    assert np.max(np.abs(xs[:, 0, 1])) < 1e-3  # no sideways push
    c_short, c_tall, c_free = (
        metrics.cost(spec, p, z) for p, z in ((short, z_short), (tall, z_tall), (free, z_free))
    )
    assert abs(c_short - c_free) <= 1e-6 * c_free, (c_short, c_free)
    assert c_tall > 1.01 * c_short, (c_tall, c_short)
    xt = metrics.predicted_states(spec, tall, z_tall)
    assert np.max(np.abs(xt[:, 0, 1])) > 0.3  # a tall cylinder does push it sideways
    for p, z in ((short, z_short), (tall, z_tall)):
        assert exact_violation(spec, p, z) <= TOL


# -- (b) separation half-height ----------------------------------------------------------------
@pytest.mark.parametrize("dz, stacked", [(1.3, True), (0.5, False)])
def test_crossing_one_above_the_other(two, dz, stacked):
    spec, t = two
    x0, xr = states(
        2, [[-1, 0, 1], [1, 0, 1 + dz]], [[1, 0, 1], [-1, 0, 1 + dz]], [[1, 0, 0], [-1, 0, 0]]
    )
    p = hover_p(spec, x0, xr)
    a = run(t, p, cold_start=True)
    z = np.asarray(a["solution"])
    xs = metrics.predicted_states(spec, p, z)[1:, :, :3]
    d = xs[:, 0] - xs[:, 1]
    rho = np.hypot(d[:, 0], d[:, 1])
    assert exact_violation(spec, p, z) <= TOL
    assert a["num_unreachable"] == 0 and a["exit_status"] == "Converged"
    if stacked:  # |dz| > L: no horizontal separation needed, they cross on one line
        assert np.min(np.abs(d[:, 2])) > spec.separation.half_height
        assert np.min(rho) < 0.05 and np.max(np.abs(xs[..., 1])) < 1e-3
    else:  # |dz| < L: wherever the pair is within the half-height it is >= r_safety apart
        close = np.abs(d[:, 2]) < spec.separation.half_height
        assert np.all(rho[close] >= spec.separation.r_safety - TOL)
        assert close.any() and np.max(np.abs(xs[..., 1])) > 0.05


# -- (c) NumPy recomputation on feasible states; the slack weight is exact there ------------------
def formation_states(na):
    out = []
    for shift, vx, spacing in ((0.15, 1.0, 0.5), (-0.3, 1.5, 0.45)):
        x0 = np.zeros((na, 8))
        x0[:, 0], x0[:, 2], x0[:, 3] = 1.2, 1.0, vx
        x0[:, 1] = spacing * (np.arange(na) - (na - 1) / 2) + shift
        xr = np.zeros((na, 8))
        xr[:, 0], xr[:, 1], xr[:, 2] = 6.0, x0[::-1, 1], 1.0
        out.append((x0, xr))
    return out


def test_constraints_hold_in_numpy_and_penalty_is_exact():
    spec = spec_for(3)
    t = IpoptTransport(spec)
    active = np.zeros(3, bool)
    for x0, xr in formation_states(3):
        p = hover_p(spec, x0, xr, [[3, 0, 1, 0.8, 10]])
        a = run(t, p, cold_start=True)
        z = np.asarray(a["solution"])
        v = metrics.violations(spec, p, z, planning=False)
        assert v.max() <= TOL, v
        assert a["exit_status"] == "Converged" and a["num_unreachable"] == 0
        # F's units: an obstacle h is about (l/2)^2 2 r = 40 m^2 times the depth here.
        assert a["f_inf_norm"] <= 40 * TOL and max(a["violations"].values()) <= 40 * TOL
        assert abs(a["cost"] - metrics.cost(spec, p, z)) <= 1e-9 * a["cost"]
        # Exact L1 penalty: the multipliers are well below the slack weight.
        assert t.last.multiplier_max < a["penalty"] / 10, t.last.multiplier_max
        pos = metrics.predicted_states(spec, p, z)[1:, :, :3]
        obs = np.min(np.hypot(pos[..., 0] - 3, pos[..., 1])) - 0.8
        sep = (
            min(
                np.min(np.hypot(*(pos[:, i, :2] - pos[:, k, :2]).T))
                for i, k in ((0, 1), (0, 2), (1, 2))
            )
            - spec.separation.r_safety
        )
        u = z.reshape(-1, 3, 3)
        rate = 0.07 - np.max(np.abs(np.diff(u[..., 1:], axis=0)))
        active |= np.array([obs, sep, rate]) < 1e-5
    assert active.all(), active  # the states exercise every family


def test_screening_is_sound_and_changes_nothing():
    spec = spec_for(3)
    x0, xr = formation_states(3)[0]
    p = hover_p(spec, x0, xr, [[3, 0, 1, 0.8, 10]])
    screened, full = IpoptReference(spec), IpoptReference(spec, screen=False)
    guess = np.tile(spec.u_ref, 90 * 3 // 3)
    a, b = screened.solve(p, guess), full.solve(p, guess)
    assert a.num_terms < b.num_terms
    assert abs(a.cost - b.cost) <= 1e-6 * b.cost
    # The reachable boxes hold rollouts of random box inputs (any rate).
    c, r = reach_boxes(spec, x0)
    rng = np.random.default_rng(1)
    lo, hi = np.asarray(spec.inputs.min), np.asarray(spec.inputs.max)
    for _ in range(20):
        u = rng.uniform(lo, hi, (spec.horizon.N, 3, 3))
        u[rng.random(u.shape[:2]) < 0.5] = hi  # corners too
        xs = metrics.predicted_states(spec, p, u.ravel())[..., :3]
        assert np.all(np.abs(xs - c) <= r + 1e-9)


# -- (d) infeasible start ----------------------------------------------------------------------
def test_infeasible_start_still_answers(two):
    spec, t = two
    # 0.2 m apart at one altitude, closing: the first predicted positions are inside.
    x0, xr = states(
        2, [[0, -0.1, 1], [0, 0.1, 1]], [[0, -0.1, 1], [0, 0.1, 1]], [[0, 0.5, 0], [0, -0.5, 0]]
    )
    p = hover_p(spec, x0, xr)
    a = run(t, p, cold_start=True)
    z = np.asarray(a["solution"])
    assert np.all(np.isfinite(z)) and a["exit_status"] == "Infeasible"
    assert a["num_unreachable"] > 0 and a["violations"]["separation"] > 0
    assert a["num_violated"] > 0 and a["max_depth"] > spec.solver.infeasibility_tolerance
    assert metrics.bounds_excess(z.reshape(-1, 2, 3), spec.inputs.min, spec.inputs.max) == 0
    xs = metrics.predicted_states(spec, p, z)[..., :3]
    rho = np.hypot(*(xs[:, 0, :2] - xs[:, 1, :2]).T)
    assert rho[-1] >= spec.separation.r_safety - TOL  # it gets out as fast as it can


def test_infeasible_inside_the_planning_margin_at_j1():
    """With the problem's own planning sets (r_safety 0.4 + margin 0.1), two agents hovering
    0.45 m apart are 0.05 m inside at j = 1, which no input can move: Infeasible, the violation
    left measured as the audit does (metrics.plan_depths). 0.6 m apart: Converged, nothing left."""
    spec = load_problem("problems/formation.yaml", ["agents=2"])
    t = IpoptTransport(spec, separation_margin=None)
    tol = spec.solver.infeasibility_tolerance
    for gap, status in ((0.45, "Infeasible"), (0.6, "Converged")):
        x0, xr = states(2, [[0, 0, 1], [0, gap, 1]], [[0, 0, 1], [0, gap, 1]])
        p = hover_p(spec, x0, xr)
        a = run(t, p, cold_start=True)
        z = np.asarray(a["solution"])
        depths = metrics.plan_depths(spec, t.reference, p, z)
        assert a["exit_status"] == status, (gap, a["max_depth"])
        assert a["max_depth"] == depths.max() and a["num_violated"] == depths.num_violated(tol)
        if status == "Infeasible":
            assert depths.per_state()[0] == pytest.approx(0.05, abs=1e-6)  # j = 1, fixed by x0
            assert a["num_violated"] >= 1 and a["max_depth"] > tol
        else:
            assert a["num_violated"] == 0 and a["max_depth"] <= tol
    s = Solver(t, manifest=t.manifest())  # the client's Solution carries it and may apply it
    sol = s.solve_raw(hover_p(spec, *states(2, [[0, 0, 1], [0, 0.45, 1]], [[0, 0, 1]] * 2)))
    assert sol.exit_status == "Infeasible" and sol.usable and not sol.converged
    assert sol.num_violated >= 1 and sol.max_depth > tol


# -- (e) closed loop through the Solver ----------------------------------------------------------
def test_closed_loop_is_safe_and_tracks():
    spec = spec_for(3)
    t = IpoptTransport(spec)
    s = Solver(t, manifest=t.manifest())
    x = np.zeros((3, 8))
    x[:, 1], x[:, 2] = [-0.45, 0.0, 0.45], 1.0
    ref = x[:, :3] + [1.5, 0, 0]
    obstacle = [[0.9, 0.3, 1.0, 0.2, 10.0]]  # in agent 2's way
    up = np.tile(spec.u_ref, (3, 1))
    traj, sources = [x[:, :3]], []
    for _ in range(30):
        sol = s.solve(x, up, ref, obstacle)
        sources.append(sol.initial_guess_source)
        assert sol.exit_status == "Converged" and sol.num_unreachable == 0
        up = np.asarray(sol.u0)
        x = euler_np(x, up, spec.model, spec.horizon.ts)
        traj.append(x[:, :3])
    traj = np.stack(traj)
    assert sources == ["cold"] + ["warm"] * 29
    assert metrics.separation_shortfall(traj, spec.separation.r_safety, 1.0) <= TOL
    assert metrics.obstacle_penetration(traj, obstacle) <= TOL
    err = np.linalg.norm(traj[:, :, :2] - ref[:, :2], axis=-1).mean(axis=1)
    assert err[-1] < 0.5 * err[0], err


# -- (f) warm start and the protocol ---------------------------------------------------------------
def test_warm_start_shifts_and_protocol(two):
    spec, t = two
    x0, xr = states(2, [[0, -0.5, 1], [0, 0.5, 1]], [[1, -0.5, 1], [1, 0.5, 1]])
    p = hover_p(spec, x0, xr)
    seen = []
    solve = t.reference.solve
    t.reference.solve = lambda p_, z0: seen.append(np.array(z0)) or solve(p_, z0)
    try:
        a = run(t, p, cold_start=True)
        b = run(t, p)
        guess = np.linspace(6, 12, 180)
        c = run(t, p, initial_guess=guess.tolist())
    finally:
        t.reference.solve = solve
    assert [a["initial_guess_source"], b["initial_guess_source"], c["initial_guess_source"]] == [
        "cold",
        "warm",
        "client",
    ]
    np.testing.assert_array_equal(seen[0], np.tile(spec.u_ref, 60))
    za = np.asarray(a["solution"])
    np.testing.assert_array_equal(seen[1], np.concatenate([za[6:], za[-6:]]))
    np.testing.assert_array_equal(seen[2], guess)
    assert a["num_outer_iterations"] == 1 and a["num_inner_iterations"] > 0
    assert a["penalty"] == t.reference.slack_weight and a["lagrange_multipliers"] == []
    assert t.request({"Ping": 7}) == {"Pong": 7}
    assert t.request({"Run": {"parameter": [0.0]}})["code"] == 3003
    assert t.request({"Run": {"parameter": list(p), "initial_guess": [1.0]}})["code"] == 1600
    assert t.request({"Run": {"parameter": list(p), "initial_gues": None}})["code"] == 1000
    assert (
        t.request(
            {"Run": {"parameter": list(p), "initial_guess": list(guess), "cold_start": True}}
        )["code"]
        == 1000
    )
    assert exit_status("Maximum_Iterations_Exceeded", True) == "NotConvergedIterations"
    assert exit_status("Maximum_WallTime_Exceeded", True) == "NotConvergedOutOfTime"
    assert exit_status("Solved_To_Acceptable_Level", True) == "Converged"
    assert exit_status("Solve_Succeeded", True, infeasible=True) == "Infeasible"
    assert exit_status("Maximum_Iterations_Exceeded", True, True) == "NotConvergedIterations"
    assert exit_status("Solve_Succeeded", False, True) == "NotConvergedNotFiniteComputation"
    assert exit_status("Restoration_Failed", False) == "NotConvergedNotFiniteComputation"


def test_kill_closes_and_manifest_fits_the_layout():
    spec = spec_for(2)
    t = IpoptTransport(spec, separation_margin=0.1)
    man = t.manifest()
    lay = Layout(2, spec.horizon.N, spec.obstacles.capacity)
    assert (man["n_z"], man["n_p"], man["n_f"]) == (lay.n_z, lay.n_p, lay.n_f)
    assert man["layout"]["p"] == [b.as_dict() for b in lay.p_blocks]
    assert t.reference.r_safety == pytest.approx(0.5)
    assert t.request({"Kill": 3}, expect_answer=False) == {}
    with pytest.raises(SolverConnectionError):
        t.request({"Ping": 1})
    with pytest.raises(ValueError, match="separation_margin"):
        IpoptTransport(spec, separation_margin=-1.0)
