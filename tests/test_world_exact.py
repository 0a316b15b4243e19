"""The exact-optimum controller and the audit in a changing world, without a crate: the IPOPT
controller drops an agent's warm start when its inactive flag changes and takes the layout's
trajectory block; the audit warm-starts the same way and judges a flight's own plan against
the obstacles as the OCP predicts them (moving at their velocities), active agents only."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PROBLEMS
from support.logs import hover_log

import codegen.experiments.audit as audit
from codegen.runtime.client import ERR_PARAMETER
from codegen.spec.layout import NU, NX, Layout
from codegen.spec.loader import load_problem
from codegen.verify.ipopt import ReferenceResult
from codegen.verify.ipopt_controller import IpoptTransport, hover_agents, inactive_flags

HOVER = np.array([9.82, 0.0, 0.0])


def _spec(problem="formation.yaml", *more):
    return load_problem(PROBLEMS / problem, ["agents=2", "horizon.N=4", *more])


def _fake_solve(calls):
    def solve(p, z0):
        calls.append(np.array(z0))
        z = np.array(z0)
        z[0::3] += 0.01 * (len(calls))  # a plan that differs from hover (thrust)
        return ReferenceResult(z, 0.0, "Solve_Succeeded", True, 1, 0.1)

    return solve


def _p(lay, inactive):
    x0 = np.zeros((lay.agents, NX))
    x0[:, 1] = [-1.0, 1.0]
    x0[:, 2] = 1.0
    return lay.pack_p(x0, np.tile(HOVER, (lay.agents, 1)), x0, inactive=inactive)


def test_hover_agents_sets_every_stage_of_the_masked_agents():
    lay = Layout.from_spec(_spec())
    z = np.arange(lay.n_z, dtype=float)
    out = hover_agents(z, lay, np.array([False, True]), HOVER)
    u, u0 = lay.z_to_inputs(out), lay.z_to_inputs(z)
    assert np.all(u[:, 1] == HOVER) and np.all(u[:, 0] == u0[:, 0])
    assert hover_agents(z, lay, np.array([False, False]), HOVER) is z
    assert inactive_flags(lay, _p(lay, [0, 1])).tolist() == [False, True]


def test_ipopt_warm_start_drops_an_agent_that_leaves_or_joins():
    spec = _spec()
    t = IpoptTransport(spec, screen=False)
    calls: list[np.ndarray] = []
    t.reference.solve = _fake_solve(calls)  # type: ignore[method-assign]
    lay = t.layout
    hover = np.clip(spec.u_ref, spec.inputs.min, spec.inputs.max)
    for flags in ([0, 0], [0, 0], [0, 1], [0, 1], [0, 0]):
        a = t.request({"Run": {"parameter": _p(lay, flags).tolist()}})
        assert a.get("type") != "Error" and a["initial_guess_source"] in ("cold", "warm"), a
    guesses = [lay.z_to_inputs(z) for z in calls]
    prev = [lay.z_to_inputs(z) for z in calls]  # what each solve was given, then shifted
    # 2nd call: the warm start of both agents (not hover: the 1st plan's thrust moved)
    assert not np.allclose(guesses[1], hover)
    # 3rd: agent 1 left -> hover on every stage; agent 0 keeps its shifted warm start
    assert np.allclose(guesses[2][:, 1], hover)
    assert not np.allclose(guesses[2][:, 0], hover)
    # 4th: no change -> agent 1 warm (its previous, shifted)
    assert np.allclose(guesses[3][:-1, 1], prev[2][1:, 1] + [0.03, 0, 0])
    # 5th: agent 1 joined -> hover again
    assert np.allclose(guesses[4][:, 1], hover)
    assert not np.allclose(guesses[4][:, 0], hover)


def test_ipopt_controller_takes_the_trajectory_layout():
    spec = _spec("tracks.yaml")
    assert spec.reference.trajectory
    t = IpoptTransport(spec, screen=False)
    lay = t.layout
    assert lay.trajectory and t.manifest()["n_p"] == lay.n_p
    assert lay.p_block("reference_trajectory").shape == (5, 2, NX)
    calls: list[np.ndarray] = []
    t.reference.solve = _fake_solve(calls)  # type: ignore[method-assign]
    win = np.zeros((5, 2, NX))
    win[:, :, 2] = 1.0
    x0 = np.zeros((2, NX))
    x0[:, 1] = [-1.0, 1.0]
    p = lay.pack_p(x0, np.tile(HOVER, (2, 1)), win[-1], reference_trajectory=win)
    assert t.request({"Run": {"parameter": p.tolist()}})["exit_status"] == "Converged"
    short = p[: lay.p_block("reference_trajectory").offset]
    bad = t.request({"Run": {"parameter": short.tolist()}})
    assert bad["type"] == "Error" and bad["code"] == ERR_PARAMETER


def test_own_plan_judged_against_moving_obstacles_and_active_agents():
    spec = _spec("random.yaml", "obstacles.capacity=1")
    lay = Layout.from_spec(spec)
    ref = type("Sets", (), {"r_safety": 0.5, "half_height": 1.0, "obstacle_margin": 0.0})()
    n, ts = spec.horizon.N, spec.horizon.ts
    xs = np.zeros((n, 2, 3))
    xs[:, 0] = [0.0, 0.0, 1.0]  # agent 0 hovers at the origin
    xs[:, 1] = [3.0, 0.0, 1.0]  # agent 1 far away
    x0 = np.zeros((2, NX))
    # A cylinder of radius 0.2 at x = -1, moving at +5 m/s: at j ts it is at -1 + 5 j ts.
    row = [[-1.0, 0.0, 1.0, 0.2, 4.0, 5.0, 0.0]]
    p = lay.pack_p(x0, np.tile(HOVER, (2, 1)), x0, row)
    got = audit._position_violations(xs, p, lay, ts, ref)
    centre = -1.0 + 5.0 * np.arange(1, n + 1) * ts  # -0.75, -0.5, -0.25, 0.0
    assert got == pytest.approx(np.maximum(0.2 - np.abs(centre), 0.0))
    # the static reading (no velocity) never reaches agent 0
    p_still = lay.pack_p(x0, np.tile(HOVER, (2, 1)), x0, [row[0][:5]])
    assert np.all(audit._position_violations(xs, p_still, lay, ts, ref) == 0)
    # agents 0.3 m apart: a pair inside r_safety, unless one of them is inactive
    xs[:, 1] = [0.3, 0.0, 1.0]
    assert audit._position_violations(xs, p_still, lay, ts, ref).max() == pytest.approx(0.2)
    p_off = lay.pack_p(x0, np.tile(HOVER, (2, 1)), x0, [row[0][:5]], inactive=[0, 1])
    assert np.all(audit._position_violations(xs, p_off, lay, ts, ref) == 0)


def test_audit_warm_start_drops_an_agent_that_leaves(monkeypatch):
    log = hover_log(["Converged"] * 4)
    spec = log.spec()
    lay = Layout.from_spec(spec)
    x0 = np.zeros((2, NX))
    x0[:, 1] = [-1.0, 1.0]
    ps = [
        lay.pack_p(x0, np.tile(HOVER, (2, 1)), x0, inactive=f)
        for f in ([0, 0], [0, 0], [0, 1], [0, 1])
    ]
    monkeypatch.setattr(log, "parameters", lambda layout: ps)
    calls: list[np.ndarray] = []

    class FakeReference:
        r_safety, half_height, obstacle_margin = 0.4, 1.0, 0.0

        def __init__(self, spec, tol):
            self.solve = _fake_solve(calls)

    monkeypatch.setattr(audit, "IpoptReference", FakeReference)
    monkeypatch.setattr(audit, "plan_violations", lambda *a: (np.zeros(spec.horizon.N), 0.0))
    steps = audit.audit_log(log)
    assert len(steps) == 4
    u = [lay.z_to_inputs(z) for z in calls]
    hover = np.clip(spec.u_ref, spec.inputs.min, spec.inputs.max)
    assert not np.allclose(u[1][:, 1], hover)  # warm
    assert np.allclose(u[2][:, 1], hover)  # agent 1 left: hover
    assert not np.allclose(u[2][:, 0], hover)  # agent 0 still warm
    assert not np.allclose(u[3][:, 1], hover)  # no change: warm again
    assert u[0].shape[-1] == NU
