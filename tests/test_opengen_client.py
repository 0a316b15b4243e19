"""OpEn's own Python client (opengen, a test-only dependency) against a served crate.

OpEn-style controllers send the shifted previous solution as ``initial_guess`` on every Run.
The server keeps its dual warm start (multipliers and penalty) for such a Run, so the closed
loop flown through opengen's ``OptimizerTcpManager`` is the native client's, bit for bit.
"""

from __future__ import annotations

import numpy as np
from conftest_server import (
    FEASIBLE_GAP,
    INFEASIBLE_OVERRIDES,
    INSIDE_GAP,
    ServerProcess,
    pair_parameter,
)
from opengen.tcp import OptimizerTcpManager  # a dev (test-only) dependency

from codegen.backend.manifest import Manifest
from codegen.runtime import open_solver
from codegen.runtime.client import CONVERGED, INFEASIBLE
from codegen.sim.plants import noise_vector as noise_std
from codegen.spec.layout import NU, NX, Layout
from codegen.symbolic.dynamics import euler_np

STEPS = 40
#: The shipped settings (dual warm start on), no time limit (deterministic).
OVERRIDES = ("solver.max_time_ms=null",)


def _fly(spec, solve, seed: int = 7) -> tuple[np.ndarray, list[str], list[int]]:
    """A closed loop over the formation scenario: solve(p, guess) -> (z, status, inner)."""
    lay = Layout.from_spec(spec)
    sc = spec.scenario
    rng = np.random.default_rng(seed)
    std = noise_std(spec)
    na = spec.agents
    x = np.zeros((na, NX))
    x[:, :3] = np.asarray(sc.start, float)
    u_prev = np.tile([spec.model.g, 0.0, 0.0], (na, 1))
    obstacles = np.asarray([c.as_param() for c in sc.obstacles], float).reshape(-1, 5)
    xs, statuses, inner = [x.copy()], [], []
    guess = None
    for k in range(STEPS):
        x_ref = np.zeros((na, NX))
        x_ref[:, :3] = np.asarray(sc.reference_at(k * spec.horizon.ts), float)
        p = lay.pack_p(x, u_prev, x_ref, obstacles)
        z, status, n_inner = solve(p, guess)
        z = np.asarray(z, float)
        guess = np.concatenate([z[3 * na :], z[-3 * na :]])  # OpEn-style shift
        u = lay.z_to_inputs(z)[0].reshape(na, NU)
        x = euler_np(x, u, spec.model, spec.horizon.ts) + rng.standard_normal(x.shape) * std
        u_prev = u
        xs.append(x.copy())
        statuses.append(status)
        inner.append(n_inner)
    return np.stack(xs), statuses, inner


def test_opengen_client_flies_the_native_closed_loop(crates, tmp_path):
    spec, res = crates("formation.yaml", OVERRIDES)
    from codegen.runtime.client import Solver

    native_server = ServerProcess(res.crate_dir, log_dir=tmp_path)
    open_server = ServerProcess(res.crate_dir, log_dir=tmp_path)
    try:
        with Solver.connect(*native_server.addr, manifest=Manifest.load(res.crate_dir)) as s:

            def native(p, guess):
                sol = s.solve_raw(p)  # the server's own warm start
                return sol.solution, sol.exit_status, sol.num_inner_iterations

            xs_native, st_native, in_native = _fly(spec, native)

        mng = OptimizerTcpManager(ip=open_server.addr[0], port=open_server.addr[1])

        def openclient(p, guess):
            resp = mng.call(
                [float(v) for v in p],
                None if guess is None else [float(v) for v in guess],
                buffer_len=1 << 16,
            )
            assert resp.is_ok(), resp.get()
            st = resp.get()
            return st.solution, st.exit_status, st.num_inner_iterations

        xs_open, st_open, in_open = _fly(spec, openclient)
    finally:
        native_server.stop()
        open_server.stop()
    assert st_open == st_native and in_open == in_native
    np.testing.assert_array_equal(xs_open, xs_native)
    assert len(set(st_native)) >= 1 and sum(in_native) > STEPS  # a real flight, not idle


def test_explicit_multipliers_replace_the_carried_duals(crates, tmp_path):
    """Guess only: the carried duals are used (the answer differs from a start with zero
    multipliers). Guess + multipliers: exactly a fresh server's answer (nothing carried)."""
    spec, res = crates("formation.yaml", OVERRIDES)
    n_f = Manifest.load(res.crate_dir).data["n_f"]
    lay = Layout.from_spec(spec)
    sc = spec.scenario
    x0 = np.zeros((spec.agents, NX))
    x0[:, :3] = np.asarray(sc.start, float)
    x0[:, 0] = 1.6  # 0.6 m before the cylinder's planning radius: multipliers become nonzero
    x_ref = np.zeros((spec.agents, NX))
    x_ref[:, :3] = np.asarray(sc.references[-1].positions, float)
    u_prev = np.tile([spec.model.g, 0.0, 0.0], (spec.agents, 1))
    p = [float(v) for v in lay.pack_p(x0, u_prev, x_ref, [c.as_param() for c in sc.obstacles])]
    a, b = (
        ServerProcess(res.crate_dir, log_dir=tmp_path),
        ServerProcess(res.crate_dir, log_dir=tmp_path),
    )
    try:
        ma = OptimizerTcpManager(ip=a.addr[0], port=a.addr[1])
        mb = OptimizerTcpManager(ip=b.addr[0], port=b.addr[1])
        first = ma.call(p, buffer_len=1 << 16).get()
        guess = [float(v) for v in first.solution]
        carried = ma.call(p, guess, buffer_len=1 << 16).get()
        replaced = ma.call(p, guess, initial_y=[0.0] * n_f, buffer_len=1 << 16).get()
        fresh = mb.call(p, guess, initial_y=[0.0] * n_f, buffer_len=1 << 16).get()
    finally:
        a.stop()
        b.stop()
    assert max(first.lagrange_multipliers) > 0, "the state must activate a constraint term"
    assert replaced.solution == fresh.solution
    assert replaced.num_inner_iterations == fresh.num_inner_iterations
    assert carried.solution != replaced.solution


def test_opengen_client_reads_a_real_infeasible_answer(crates, tmp_path):
    """A real Infeasible answer of the real server (two agents inside the planning margin at
    j = 1, tests/test_infeasible.py): OpEn's client takes it as a solution, the crate's
    members as attributes; status, num_violated, max_depth and the plan are the in-process
    answer's, bit for bit. A feasible state converges with nothing left, the same way."""
    spec, res = crates("formation.yaml", INFEASIBLE_OVERRIDES)
    lay = Layout.from_spec(spec)
    for gap, status in ((INSIDE_GAP, INFEASIBLE), (FEASIBLE_GAP, CONVERGED)):
        p = [float(v) for v in pair_parameter(lay, gap)]
        with open_solver("inproc", res.crate_dir) as s:
            ref = s.solve_raw(p)
        server = ServerProcess(res.crate_dir, log_dir=tmp_path)
        try:
            resp = OptimizerTcpManager(ip=server.addr[0], port=server.addr[1]).call(
                p, buffer_len=1 << 16
            )
        finally:
            server.stop()
        assert resp.is_ok(), resp.get()
        st = resp.get()
        assert st.exit_status == ref.exit_status == status
        assert st.solution == list(ref.solution)
        assert st.num_inner_iterations == ref.num_inner_iterations and st.cost == ref.cost
        assert st.__dict__["__num_violated"] == ref.num_violated
        assert st.__dict__["__max_depth"] == ref.max_depth
        assert st.__dict__["__num_unreachable"] == ref.num_unreachable
        if status == INFEASIBLE:
            assert ref.num_violated >= 1 and ref.max_depth > spec.solver.infeasibility_tolerance
        else:
            assert (ref.num_violated, ref.max_depth) == (0, 0.0)


def test_opengen_client_sends_the_world_blocks(crates, tmp_path):
    """OpEn's client takes p flat: the longer p of a changing world (a moving obstacle, an
    agent that left) goes through it unchanged, and its answer is the native client's, bit for
    bit: the inactive agent's plan is hover."""
    spec, res = crates("formation.yaml", OVERRIDES)
    lay = Layout.from_spec(spec)
    sc = spec.scenario
    x0 = np.zeros((spec.agents, NX))
    x0[:, :3] = np.asarray(sc.start, float)
    x_ref = np.zeros((spec.agents, NX))
    x_ref[:, :3] = np.asarray(sc.references[-1].positions, float)
    u_prev = np.tile([spec.model.g, 0.0, 0.0], (spec.agents, 1))
    inactive = np.zeros(spec.agents)
    inactive[-1] = 1
    obstacles = [list(c.as_param()) + [-0.3, 0.1] for c in sc.obstacles]
    p = [float(v) for v in lay.pack_p(x0, u_prev, x_ref, obstacles, inactive=inactive)]
    assert len(p) == lay.n_p == Manifest.load(res.crate_dir).data["n_p"]
    a, b = (
        ServerProcess(res.crate_dir, log_dir=tmp_path),
        ServerProcess(res.crate_dir, log_dir=tmp_path),
    )
    try:
        resp = OptimizerTcpManager(ip=a.addr[0], port=a.addr[1]).call(p, buffer_len=1 << 16)
        from codegen.runtime.client import Solver

        with Solver.connect(*b.addr, manifest=Manifest.load(res.crate_dir)) as s:
            native = s.solve(x0, u_prev, x_ref, obstacles, inactive=inactive.astype(bool))
    finally:
        a.stop()
        b.stop()
    assert resp.is_ok(), resp.get()
    st = resp.get()
    assert st.solution == list(native.solution)
    hover = np.tile([spec.model.g, 0.0, 0.0], (spec.horizon.N, 1))
    np.testing.assert_array_equal(native.inputs[:, -1], hover)
    assert not np.array_equal(native.inputs[:, 0], hover)
