"""A changing world in the OCP and the crate: moving obstacles (p's obstacle_velocity), inactive
agents (p's inactive) and reference trajectories (reference.kind: trajectory).

The crate's loops, the CasADi OCP and the plain-NumPy metrics are compared on the same p;
solutions are judged by NumPy (codegen.verify.metrics) and against IPOPT
(codegen.verify.ipopt) on the same OCP.
"""

import numpy as np
import pytest

from codegen.runtime import cold_guess, open_solver
from codegen.spec.layout import NX, Layout
from codegen.symbolic.ocp import build_ocp
from codegen.verify import metrics
from codegen.verify.ipopt import IpoptReference
from tests.test_crate_vs_ocp import crate_eval, states

FORMATION = ("agents=4", "obstacles.capacity=2")
TRAJECTORY = ("agents=3", "obstacles.capacity=2", "reference.kind=trajectory")


def circle_window(lay: Layout, ts: float, t0: float, radius: float = 1.5, speed: float = 1.0):
    """(N+1, Na, 8) reference window of agents on one circle (phase apart) from time t0."""
    w = np.zeros((lay.horizon + 1, lay.agents, NX))
    for i in range(lay.agents):
        a = speed / radius * (t0 + ts * np.arange(lay.horizon + 1)) + 2 * np.pi * i / lay.agents
        w[:, i, 0], w[:, i, 1], w[:, i, 2] = radius * np.cos(a), radius * np.sin(a), 1.0
        w[:, i, 3], w[:, i, 4] = -speed * np.sin(a), speed * np.cos(a)
    return w


def changing_p(lay: Layout, rng, inactive=(0, 0, 1, 0), velocity=((-1.2, 0.3), (0.0, 0.0))):
    """`states`' crowded parameter with moving obstacles and an inactive agent."""
    blocks = lay.unpack_p(states(lay.agents, rng))
    return lay.pack_p(
        blocks["x0"],
        blocks["u_prev"],
        blocks["x_ref"],
        [[3, 0, 1, 0.8, 10], [2.4, 0.3, 1, 0.3, 4]],
        obstacle_velocity=velocity,
        inactive=inactive,
    )


def test_predicted_obstacles_move_with_their_velocity(crates):
    spec, _ = crates("formation.yaml", FORMATION)
    lay = Layout.from_spec(spec)
    p = changing_p(lay, np.random.default_rng(0))
    rows = metrics.predicted_obstacles(spec, p)
    ts = spec.horizon.ts
    assert rows.shape == (lay.horizon + 1, 2, 5)
    np.testing.assert_allclose(rows[7, 0, :2], [3 - 1.2 * 7 * ts, 0.3 * 7 * ts])
    np.testing.assert_array_equal(rows[:, 1], np.repeat(rows[:1, 1], lay.horizon + 1, axis=0))
    np.testing.assert_array_equal(rows[:, :, 2:], np.repeat(rows[:1, :, 2:], lay.horizon + 1, 0))


@pytest.mark.parametrize("inactive", [(0, 0, 1, 0), (1, 0, 0, 1), (0, 0, 0, 0)])
def test_crate_matches_the_ocp_with_moving_obstacles_and_inactive_agents(crates, inactive):
    """psi, its gradient, F and the cost of the crate equal the CasADi OCP's (which weights
    every term of an inactive agent by 0) and the NumPy cost; an inactive agent's gradient and
    F entries are exactly zero."""
    spec, res = crates("formation.yaml", FORMATION)
    fns = build_ocp(spec).functions()
    lay = Layout.from_spec(spec)
    rng = np.random.default_rng(sum(inactive))
    for trial in range(2):
        p = changing_p(lay, rng, inactive)
        z = np.tile([9.82, 0.0, 0.0], lay.n_z // 3) + rng.normal(0, 0.15, lay.n_z)
        c = [1.0, 1e3][trial]
        psi, _, cost, grad, f = crate_eval(res, p, z, c)
        psi_c, grad_c = fns["psi_grad"](z, p, c)
        f_c = np.array(fns["f"](z, p)).ravel()
        assert np.count_nonzero(f_c[: lay.n_f_obstacle]) > 0
        assert psi == pytest.approx(float(psi_c), rel=1e-12)
        assert cost == pytest.approx(float(fns["cost"](z, p)), rel=1e-12)
        assert cost == pytest.approx(metrics.cost(spec, p, z), rel=1e-10)
        np.testing.assert_allclose(f, f_c, rtol=1e-12, atol=1e-14)
        grad_c = np.array(grad_c).ravel()
        np.testing.assert_allclose(grad, grad_c, rtol=1e-9, atol=1e-9 * np.abs(grad_c).max())
        off = np.flatnonzero(inactive)
        g = lay.z_to_inputs(grad)
        assert np.all(g[:, off] == 0.0)
        f_obs = f[: lay.n_f_obstacle].reshape(lay.horizon, lay.agents, lay.capacity)
        assert np.all(f_obs[:, off] == 0.0)


def test_the_velocity_changes_the_obstacle_terms(crates):
    """The same state with and without the velocity: different obstacle terms (the crate reads
    the block), and with v = 0 exactly those of a still obstacle."""
    spec, res = crates("formation.yaml", FORMATION)
    lay = Layout.from_spec(spec)
    rng = np.random.default_rng(3)
    p_moving = changing_p(lay, rng, (0, 0, 0, 0))
    p_still = p_moving.copy()
    vb = lay.p_block("obstacle_velocity")
    p_still[vb.offset : vb.stop] = 0.0
    z = np.tile([9.82, 0.0, 0.0], lay.n_z // 3)
    f_moving = crate_eval(res, p_moving, z, 1.0)[4][: lay.n_f_obstacle]
    f_still = crate_eval(res, p_still, z, 1.0)[4][: lay.n_f_obstacle]
    assert not np.allclose(f_moving, f_still)
    fns = build_ocp(spec).functions()
    np.testing.assert_allclose(f_still, np.array(fns["f"](z, p_still)).ravel()[: len(f_still)])


def test_a_plan_keeps_clear_of_where_a_moving_obstacle_will_be(crates, accurate):
    """An obstacle crossing the route: the plan made with its velocity keeps clear of its
    predicted centres (NumPy), matching IPOPT's cost on the same OCP; the plan made with the
    velocity withheld runs into where it will be."""
    spec, res = crates("formation.yaml", ("agents=2", *accurate))
    lay = Layout.from_spec(spec)
    x0 = np.zeros((2, NX))
    x0[:, 0], x0[:, 1], x0[:, 2], x0[:, 3] = 0.0, [-0.4, 0.4], 1.0, 1.0
    xr = np.zeros((2, NX))
    xr[:, 0], xr[:, 1], xr[:, 2] = 4.0, [-0.4, 0.4], 1.0
    up = np.tile(spec.u_ref, (2, 1))
    # A cylinder 1.2 m ahead to the side, crossing the route at 1 m/s.
    obstacle = [[1.4, 1.5, 1.0, 0.4, 10.0]]
    p = lay.pack_p(x0, up, xr, obstacle, obstacle_velocity=[[0.0, -1.0]])
    p_blind = lay.pack_p(x0, up, xr, obstacle)
    with open_solver("stdin", res.crate_dir) as solver:
        seen = solver.solve_raw(p, cold_start=True)
        blind = solver.solve_raw(p_blind, cold_start=True)
    assert seen.exit_status == "Converged", seen.exit_status
    z_seen, z_blind = (np.asarray(a.solution, float) for a in (seen, blind))
    assert metrics.violations(spec, p, z_seen).obstacle < 1e-3
    assert metrics.violations(spec, p, z_blind).obstacle > 0.05  # runs into the moving cylinder
    exact = IpoptReference(spec).solve(p, cold_guess(res.manifest))
    assert exact.success and exact.max_slack < 1e-6, exact
    c_ours, c_exact = metrics.cost(spec, p, z_seen), metrics.cost(spec, p, exact.z)
    assert abs(c_ours - c_exact) <= 0.01 * c_exact, (c_ours, c_exact)


def test_inactive_agents_plan_hover_and_all_inactive_answers_at_once(crates):
    spec, res = crates("formation.yaml", FORMATION)
    lay = Layout.from_spec(spec)
    p = changing_p(lay, np.random.default_rng(5), (0, 1, 0, 1))
    hover = np.asarray(spec.u_ref)
    with open_solver("inproc", res.crate_dir, max_time_ms=None) as solver:
        some = solver.solve_raw(p)
        u = lay.z_to_inputs(np.asarray(some.solution, float))
        assert np.all(u[:, [1, 3]] == hover)  # every step, step 0 included
        assert not np.allclose(u[:, [0, 2]], hover)
        p_all = p.copy()
        ib = lay.p_block("inactive")
        p_all[ib.offset : ib.stop] = 1.0
        none = solver.solve_raw(p_all)
        assert none.exit_status == "Converged", none.exit_status
        assert np.all(lay.z_to_inputs(np.asarray(none.solution, float)) == hover)
        assert none.num_gradient_evaluations <= 3, none


@pytest.mark.parametrize("value", [2.0, 0.5, -1.0])
def test_an_inactive_flag_other_than_0_or_1_is_refused_and_the_solver_goes_on(crates, value):
    spec, res = crates("formation.yaml", FORMATION)
    lay = Layout.from_spec(spec)
    p = changing_p(lay, np.random.default_rng(6), (0, 0, 0, 0))
    bad = p.copy()
    bad[lay.p_block("inactive").offset + 2] = value
    with open_solver("tcp", res.crate_dir) as solver:
        with pytest.raises(Exception, match="3003|inactive flag is 0 or 1") as err:
            solver.solve_raw(bad)
        assert "inactive" in str(err.value) or "3003" in str(err.value)
        assert len(solver.solve_raw(p).solution) == lay.n_z  # still serving
    with pytest.raises(ValueError, match="inactive"):
        lay.pack_p(*(lay.unpack_p(p)[k] for k in ("x0", "u_prev", "x_ref")), inactive=[0, 2, 0, 0])


def test_trajectory_build_matches_the_ocp_numpy_and_ipopt(crates, accurate):
    """Stage j tracks row j of the window: crate == OCP == NumPy cost; the solved plan's cost
    is IPOPT's on the same OCP; the plan follows the moving reference."""
    spec, res = crates("formation.yaml", (*TRAJECTORY, *accurate))
    lay = Layout.from_spec(spec)
    assert lay.trajectory and lay.p_blocks[-1].name == "reference_trajectory"
    ts = spec.horizon.ts
    window = circle_window(lay, ts, 0.0)
    x0 = np.zeros((3, NX))
    x0[:, :3] = window[0, :, :3] + [0.1, -0.05, 0.0]
    up = np.tile(spec.u_ref, (3, 1))
    p = lay.pack_p(x0, up, np.zeros((3, NX)), reference_trajectory=window)
    fns = build_ocp(spec).functions()
    rng = np.random.default_rng(7)
    z = np.tile([9.82, 0.0, 0.0], lay.n_z // 3) + rng.normal(0, 0.1, lay.n_z)
    psi, _, cost, grad, _ = crate_eval(res, p, z, 10.0)
    psi_c, grad_c = fns["psi_grad"](z, p, 10.0)
    assert psi == pytest.approx(float(psi_c), rel=1e-12)
    assert cost == pytest.approx(metrics.cost(spec, p, z), rel=1e-10)
    np.testing.assert_allclose(grad, np.array(grad_c).ravel(), rtol=1e-9, atol=1e-9)
    with open_solver("stdin", res.crate_dir) as solver:
        ours = solver.solve_raw(p, cold_start=True)
    assert ours.exit_status == "Converged", ours.exit_status
    z_ours = np.asarray(ours.solution, float)
    exact = IpoptReference(spec).solve(p, cold_guess(res.manifest))
    assert exact.success, exact.status
    c_ours, c_exact = metrics.cost(spec, p, z_ours), metrics.cost(spec, p, exact.z)
    assert abs(c_ours - c_exact) <= 0.01 * c_exact, (c_ours, c_exact)
    plan = metrics.predicted_states(spec, p, z_ours)
    err_end = np.linalg.norm(plan[-1, :, :2] - window[-1, :, :2], axis=1)
    err_still = np.linalg.norm(plan[-1, :, :2] - window[0, :, :2], axis=1)
    assert np.all(err_end < err_still)  # it chases the moving point, not the window's start
