"""Offset-free tracking (docs/model.md): the disturbance block d of p enters v' and moves the
cost's targets to the attitude and thrust that hold still against d; the observer estimates d
from the measured states, the same filter in Python (CasADi) and in the crate (Rust API and C
ABI); the block reaches the solver identically over TCP, the C ABI and solve-stdin; and a
closed loop with a constant wind settles on its set-points only with the observer."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import PROBLEMS

from codegen.errors import ProblemFileError
from codegen.report.summary import format_table, summarize
from codegen.runtime import open_solver
from codegen.runtime.estimator import DisturbanceEstimator
from codegen.runtime.inproc import InProcessTransport
from codegen.sim.log import SimLog
from codegen.sim.loop import effective_spec, simulate
from codegen.spec.layout import NX, Layout
from codegen.spec.loader import load_problem
from codegen.symbolic.dynamics import (
    continuous_np,
    euler_np,
    euler_sx,
    steady_state_np,
    steady_state_sx,
)
from codegen.symbolic.ocp import build_ocp
from codegen.verify import metrics

TS = 0.05


def _spec(*overrides):
    return load_problem(PROBLEMS / "formation.yaml", list(overrides))


# --------------------------------------------------------------------------- the model


def test_d_enters_the_velocity_equations_only():
    spec = _spec()
    rng = np.random.default_rng(0)
    x, u, d = rng.normal(size=8), np.array([9.5, 0.1, -0.2]), np.array([0.3, -0.4, 0.2])
    base = continuous_np(x, u, spec.model)
    with_d = continuous_np(x, u, spec.model, d)
    np.testing.assert_array_equal(with_d[[0, 1, 2, 6, 7]], base[[0, 1, 2, 6, 7]])
    np.testing.assert_allclose(with_d[3:6] - base[3:6], d, rtol=0, atol=1e-15)
    xs, us, ds = ca.SX.sym("x", 8), ca.SX.sym("u", 3), ca.SX.sym("d", 3)
    f = ca.Function("f", [xs, us, ds], [euler_sx(xs, us, spec.model, TS, ds)])
    np.testing.assert_allclose(
        np.asarray(f(x, u, d)).ravel(), euler_np(x, u, spec.model, TS, d), atol=1e-14
    )


@pytest.mark.parametrize("d", [(0.0, 0.0, 0.0), (0.5, -0.3, 0.2), (-1.2, 0.8, -0.5)])
def test_steady_state_holds_still_against_d(d):
    """At rest with the settled attitude, the steady-state input makes v' = 0 under d; with
    d = 0 it is hover (g, 0, 0) exactly."""
    m = _spec("model.K_phi=0.9", "model.K_theta=1.1").model
    thrust, phi, theta = steady_state_np(np.asarray(d), m)
    x = np.zeros(8)
    x[6:8] = phi, theta
    u = np.array([thrust, phi / m.K_phi, theta / m.K_theta])
    np.testing.assert_allclose(continuous_np(x, u, m, np.asarray(d)), 0.0, atol=1e-14)
    ds = ca.SX.sym("d", 3)
    fn = ca.Function("ss", [ds], list(steady_state_sx(ds, m)))
    np.testing.assert_allclose([float(v) for v in fn(d)], [thrust, phi, theta], atol=1e-15)
    if not any(d):
        assert (thrust, phi, theta) == (m.g, 0.0, 0.0)


def test_cost_tracks_the_offset_free_targets():
    """The OCP's cost (CasADi) equals the plain NumPy cost with the shifted targets, and with a
    nonzero d the inputs that hold still against it cost no more than the stage's Qdu term."""
    spec = _spec()
    lay = Layout.from_spec(spec)
    fn = build_ocp(spec).functions()["cost"]
    d = np.tile([0.4, -0.3, 0.1], (spec.agents, 1))
    x0 = np.zeros((spec.agents, NX))
    x0[:, 1] = 0.6 * np.arange(spec.agents)  # apart: no separation (soft margin) cost
    x0[:, 2] = 1.0
    thrust, phi, theta = steady_state_np(d[0], spec.model)
    x0[:, 6:8] = phi, theta
    x_ref = x0.copy()
    x_ref[:, 6:8] = 0.0  # the user's reference: hover; the cost adds the attitude itself
    u_ss = np.array([thrust, phi / spec.model.K_phi, theta / spec.model.K_theta])
    u_prev = np.tile(u_ss, (spec.agents, 1))
    p = lay.pack_p(x0, u_prev, x_ref, None, d)
    z = np.tile(u_ss, spec.horizon.N * spec.agents)
    assert metrics.cost(spec, p, z) == pytest.approx(0.0, abs=1e-20)
    assert float(fn(z, p)) == pytest.approx(0.0, abs=1e-20)
    rng = np.random.default_rng(2)
    z2 = z + rng.normal(size=z.size) * 0.01
    assert float(fn(z2, p)) == pytest.approx(metrics.cost(spec, p, z2), rel=1e-12)
    # Without d the same hold-still plan is not free: the offset would stay.
    p0 = lay.pack_p(x0, u_prev, x_ref, None)
    assert metrics.cost(spec, p0, z) > 1.0


# --------------------------------------------------------------------------- the observer


def test_observer_learns_a_constant_offset_and_nothing_else():
    spec = _spec()
    est = DisturbanceEstimator(spec)
    na = spec.agents
    true_d = np.array([[0.3, -0.2, 0.1]] * na) * np.arange(1, na + 1)[:, None]
    rng = np.random.default_rng(4)
    x = np.zeros((na, NX))
    x[:, 2] = 1.0
    u = np.tile([spec.model.g, 0.02, -0.01], (na, 1))
    std = np.array([0.01] * 3 + [0.005] * 3 + [0.001] * 2)  # the paper's sensor noise
    seen = x.copy()
    errs = []
    for k in range(400):
        x = euler_np(x, u, spec.model, TS, true_d)
        meas = x + rng.normal(size=x.shape) * std
        d_hat = est.update(seen, u, meas)
        seen = meas
        if k >= 200:
            errs.append(d_hat - true_d)
    errs = np.asarray(errs)
    assert np.abs(errs.mean(axis=0)).max() < 0.03  # unbiased
    assert errs.std(axis=0).max() < 0.1  # and well filtered (residual std ~0.14 m/s^2)
    # No offset, no noise: the model's own prediction leaves d at 0.
    est.reset()
    for _ in range(20):
        est.update(x, u, euler_np(x, u, spec.model, TS))
    np.testing.assert_allclose(est.disturbance, 0.0, atol=1e-12)


def test_observer_limit_and_bad_input():
    spec = _spec("estimator.limit=0.5")
    est = DisturbanceEstimator(spec)
    x = np.zeros((spec.agents, NX))
    u = np.tile([spec.model.g, 0.0, 0.0], (spec.agents, 1))
    for _ in range(100):
        est.update(x, u, euler_np(x, u, spec.model, TS, np.full((spec.agents, 3), 2.0)))
    np.testing.assert_allclose(est.disturbance, 0.5)
    before = est.disturbance.copy()
    with pytest.raises(ValueError, match="x_meas"):
        est.update(x, u, x[:1])
    bad = x.copy()
    bad[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"x_prev: not finite at \[agent, component\] \[1, 4\]"):
        est.update(bad, u, x)
    np.testing.assert_array_equal(est.disturbance, before)


def test_estimator_keys_are_validated_with_their_location():
    with pytest.raises(ProblemFileError, match="estimator.residual_std"):
        _spec("estimator.residual_std=-1")
    with pytest.raises(ProblemFileError, match="estimator.enabled"):
        _spec("estimator.enabled=maybe")


# --------------------------------------------------------------------------- the crate


@pytest.fixture(scope="module")
def formation(crates):
    spec, res = crates("formation.yaml", ("solver.max_time_ms=null",))
    return effective_spec(spec), res.crate_dir


def test_crate_observer_is_the_python_observer(formation):
    """cnmpc_estimate (the generated C of the observer kernel) and the CasADi evaluation of the
    same Function agree to rounding over a noisy sequence."""
    spec, crate = formation
    na = spec.agents
    py = DisturbanceEstimator(spec)
    c = InProcessTransport(crate)
    try:
        rng = np.random.default_rng(9)
        x = np.zeros((na, NX))
        for _ in range(60):
            u = np.tile([spec.model.g, 0.0, 0.0], (na, 1)) + rng.normal(size=(na, 3)) * 0.05
            x_new = euler_np(x, u, spec.model, TS, np.tile([0.3, 0.1, -0.2], (na, 1)))
            x_new += rng.normal(size=x.shape) * 0.005
            np.testing.assert_allclose(
                c.estimate(x, u, x_new), py.update(x, u, x_new), rtol=1e-12, atol=1e-14
            )
            x = x_new
        with pytest.raises(Exception, match="measured state"):
            c.estimate(x, u, x[:, :4])
        c.reset_estimator()
        assert np.all(c.estimate(x, u, euler_np(x, u, spec.model, TS)) == 0.0)
    finally:
        c.close()


def test_disturbance_block_is_identical_over_every_transport(formation):
    """The same p with a nonzero d gives bit-identical answers over TCP, the C ABI and
    solve-stdin, and d changes the answer (the crate reads the block)."""
    spec, crate = formation
    lay = Layout.from_spec(spec)
    sc = spec.scenario
    x0 = np.zeros((spec.agents, NX))
    x0[:, :3] = sc.start
    x_ref = np.zeros((spec.agents, NX))
    x_ref[:, :3] = sc.reference_at(3.0)
    u_prev = np.tile([spec.model.g, 0.0, 0.0], (spec.agents, 1))
    obstacles = [c.as_param() for c in sc.obstacles]
    d = np.tile([0.6, -0.4, 0.3], (spec.agents, 1))
    p = lay.pack_p(x0, u_prev, x_ref, obstacles, d)
    p0 = lay.pack_p(x0, u_prev, x_ref, obstacles)
    answers = {}
    for kind in ("tcp", "inproc", "stdin"):
        with open_solver(kind, crate) as s:
            answers[kind] = np.asarray(s.solve_raw(p, cold_start=True).solution)
            if kind == "inproc":
                without = np.asarray(s.solve_raw(p0, cold_start=True).solution)
    assert np.array_equal(answers["tcp"], answers["inproc"])
    assert np.array_equal(answers["tcp"], answers["stdin"])
    assert np.abs(answers["tcp"] - without).max() > 1e-3


def test_typed_client_packs_the_disturbance(formation):
    spec, crate = formation
    lay = Layout.from_spec(spec)
    with open_solver("inproc", crate) as s:
        x0 = np.zeros((spec.agents, NX))
        up = np.tile([spec.model.g, 0.0, 0.0], (spec.agents, 1))
        d = np.tile([0.1, 0.2, 0.3], (spec.agents, 1))
        p = np.asarray(s.pack_parameter(x0, up, x0, None, d))
        np.testing.assert_array_equal(p, lay.pack_p(x0, up, x0, None, d))
        np.testing.assert_array_equal(
            np.asarray(s.pack_parameter(x0, up, x0)), lay.pack_p(x0, up, x0)
        )
        with pytest.raises(ValueError, match="disturbance"):
            s.pack_parameter(x0, up, x0, None, d[:, :2])


#: The formation spread to 1.5 m without the cylinder: no constraint is near, so the tail error
#: is the controller's tracking alone (about 0.02 m under the paper's sensor noise, no wind).
APART = (
    "scenario.start={line: {center: [0, 0, 0], axis: [0, 1, 0], spacing: 1.5}}",
    "scenario.references[0].positions={line: {center: [0, 0, 1], axis: [0, 1, 0], spacing: 1.5}}",
    "scenario.references[1].positions={line: {center: [6, 0, 1], axis: [0, 1, 0], spacing: 1.5}}",
    "scenario.obstacles=[]",
)


def test_constant_wind_leaves_an_offset_only_without_the_observer(formation):
    """The model plant with a (3, -2, 0) m/s wind (drag 0.1/s: a push of (0.3, -0.2, 0) m/s^2)
    and sensor noise, 10 s. Without the observer the agents hang about 0.2 m off their
    set-points; with it they settle on them (0.02 m, the no-wind figure), and the estimate is
    the push."""
    _, crate = formation
    base = effective_spec(_spec("solver.max_time_ms=null", *APART))
    push = np.asarray(base.model.damping) * np.array([3.0, -2.0, 0.0])
    errors = {}
    for enabled in (False, True):
        spec = base.replace(
            estimator__enabled=enabled,
            scenario__plant__noise_mode="measurement",
            scenario__plant__wind__kind="constant",
            scenario__plant__wind__velocity=(3.0, -2.0, 0.0),
        )
        log = simulate(spec, crate, "inproc", steps=200, seed=5)
        tail = log.t[1:] > log.t[-1] - 2.0
        pos_err = np.linalg.norm(log.x[1:, :, :3] - log.x_ref[:, :, :3], axis=-1)
        errors[enabled] = float(pos_err[tail].mean())
        if enabled:
            np.testing.assert_allclose(log.disturbance[-40:].mean(axis=(0, 1)), push, atol=0.03)
            assert SimLog.from_dict(log.to_dict()).disturbance.shape == (200, spec.agents, 3)
            assert "disturbance estimate" in format_table(summarize(log, spec))
        else:
            assert log.disturbance is None
            assert summarize(log, spec)["estimator"] is None
    assert errors[False] > 0.15, errors
    assert errors[True] < 0.03, errors


def test_rotorpy_wind_is_estimated_and_rejected(formation):
    """rotorpy's Hummingbird, spread formation, 2 m/s wind along +x, 8 s: the estimate pushes
    downwind (+x) and the observer removes most of the downwind offset; both runs stay safe.
    (The full table, with gusts and identified parameters, is docs/plant.md's.)"""
    pytest.importorskip("rotorpy")
    _, crate = formation
    base = effective_spec(
        _spec(
            "solver.max_time_ms=null",
            *APART,
            "scenario.plant.name=rotorpy",
            "scenario.plant.wind.kind=constant",
            "scenario.plant.wind.velocity=[2, 0, 0]",
        )
    )
    offsets = {}
    for enabled in (False, True):
        log = simulate(base.replace(estimator__enabled=enabled), crate, "inproc", steps=160)
        tail = log.t[1:] > log.t[-1] - 2.0
        offsets[enabled] = float((log.x[1:, :, 0] - log.x_ref[:, :, 0])[tail].mean())
        pos = log.x[:, :, :3]
        assert metrics.separation_shortfall(pos, base.separation.r_safety, 1.0) <= 0.02
        if enabled:
            assert log.disturbance[-20:, :, 0].mean() > 0.3  # m/s^2, downwind
    assert offsets[False] > 0.2, offsets
    assert abs(offsets[True]) < 0.5 * offsets[False], offsets
