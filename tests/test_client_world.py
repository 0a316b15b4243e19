"""The client in a changing world (issue 29): moving obstacles, agents that leave or join, and
trajectory windows, packed into p's new blocks exactly as the one layout (Layout.pack_p) packs
them; their errors; the fallback plan holding hover for inactive agents; and (crate tier) a
served crate honouring the blocks."""

from __future__ import annotations

import json

import numpy as np
import pytest

from codegen.runtime import client as C
from codegen.spec.layout import NU, NX, Layout

pytest_plugins = ["conftest_server"]

NA, N, M, TS, G = 3, 6, 2, 0.05, 9.82


class Script:
    """A Transport double: answers from a script (callables get the request), records them."""

    name = "script"

    def __init__(self, *answers):
        self.answers, self.seen = list(answers), []

    def request(self, request, timeout=None, expect_answer=True):
        self.seen.append(request)
        answer = self.answers.pop(0)
        if isinstance(answer, BaseException):
            raise answer
        return answer(request) if callable(answer) else answer

    def close(self):
        pass


def manifest(lay: Layout, ts: float | None = TS) -> dict:
    """The parts of a manifest the client reads, for `lay`."""
    data = {
        "agents": lay.agents,
        "horizon": lay.horizon,
        "obstacle_capacity": lay.capacity,
        "n_z": lay.n_z,
        "n_p": lay.n_p,
        "n_f": lay.n_f,
        "layout": lay.as_dict(),
        "spec": {"model": {"g": G}},
    }
    if ts is not None:
        data["ts"] = ts
    return data


def solver(trajectory: bool = False, **kw) -> tuple[C.Solver, Layout]:
    lay = Layout(NA, N, M, trajectory)
    return C.Solver(Script(), manifest=manifest(lay, **kw)), lay


def terms(seed: int = 0):
    rng = np.random.default_rng([seed, 29])
    x0, u_prev, x_ref = (
        rng.normal(size=(NA, NX)),
        rng.normal(size=(NA, NU)),
        rng.normal(size=(NA, NX)),
    )
    obstacles = [[1.0, 2.0, 1.0, 0.5, 4.0]]
    dist = rng.normal(size=(NA, 3))
    return x0, u_prev, x_ref, obstacles, dist


# -- packing against the one layout -----------------------------------------------------------
@pytest.mark.parametrize("trajectory", [False, True])
def test_todays_call_gives_todays_p_and_zeros_in_the_new_blocks(trajectory):
    s, lay = solver(trajectory)
    x0, u_prev, x_ref, obs, dist = terms()
    p = s.pack_parameter(x0, u_prev, x_ref, obs, dist)
    np.testing.assert_array_equal(p, lay.pack_p(x0, u_prev, x_ref, obs, dist))
    old = np.concatenate(
        [x0.ravel(), u_prev.ravel(), x_ref.ravel(), obs[0], [0.0] * 5, dist.ravel()]
    )
    new = lay.p_block("obstacle_velocity").offset
    assert new == old.size  # the new blocks come after today's p
    np.testing.assert_array_equal(p[:new], old)
    assert not p[new:].any()
    assert lay.n_p - new == M * 2 + NA + (N + 1) * NA * NX * trajectory


def test_every_new_argument_packs_as_layout_pack_p():
    s, lay = solver(True)
    x0, u_prev, x_ref, obs, dist = terms(1)
    vel = [[0.3, -0.2]]
    window = np.random.default_rng([2, 29]).normal(size=(N + 1, NA, NX))
    want = lay.pack_p(
        x0,
        u_prev,
        x_ref,
        obs,
        dist,
        obstacle_velocity=vel,
        inactive=[0, 1, 0],
        reference_trajectory=window,
    )
    for inactive in (
        [0, 1, 0],
        [False, True, False],
        np.array([False, True, False]),
        (0.0, 1.0, 0.0),
    ):
        got = s.pack_parameter(
            x0,
            u_prev,
            x_ref,
            obs,
            dist,
            obstacle_velocity=vel,
            inactive=inactive,
            reference_trajectory=window,
        )
        np.testing.assert_array_equal(got, want)
    # 7-value obstacle rows carry the velocity: the same p.
    rows7 = [obs[0] + vel[0]]
    got = s.pack_parameter(
        x0, u_prev, x_ref, rows7, dist, inactive=[0, 1, 0], reference_trajectory=window.tolist()
    )
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(
        got,
        lay.pack_p(x0, u_prev, x_ref, rows7, dist, inactive=[0, 1, 0], reference_trajectory=window),
    )
    # Velocity rows for both slots, and x_ref None: the window's row N is sent as x_ref.
    vel2 = [[0.3, -0.2], [0.0, 1.5]]
    got = s.pack_parameter(
        x0, u_prev, None, obs, obstacle_velocity=vel2, reference_trajectory=window
    )
    np.testing.assert_array_equal(
        got,
        lay.pack_p(
            x0, u_prev, window[-1], obs, obstacle_velocity=vel2, reference_trajectory=window
        ),
    )


def test_solve_sends_the_packed_parameter():
    lay = Layout(NA, N, M, True)
    x0, u_prev, x_ref, obs, _ = terms(3)
    window = np.zeros((N + 1, NA, NX))
    answer = {
        "exit_status": "Converged",
        "num_outer_iterations": 1,
        "num_inner_iterations": 1,
        "last_problem_norm_fpr": 0.0,
        "delta_y_norm_over_c": 0.0,
        "f2_norm": 0.0,
        "solve_time_ms": 0.1,
        "penalty": 1.0,
        "solution": [G, 0.0, 0.0] * (N * NA),
        "lagrange_multipliers": [],
        "cost": 0.0,
    }
    t = Script(answer)
    s = C.Solver(t, manifest=manifest(lay))
    s.solve(
        x0,
        u_prev,
        x_ref,
        obs,
        obstacle_velocity=[[1.0, 0.0]],
        inactive=[1, 0, 0],
        reference_trajectory=window,
    )
    sent = t.seen[0]["Run"]["parameter"]
    want = lay.pack_p(
        x0,
        u_prev,
        x_ref,
        obs,
        obstacle_velocity=[[1.0, 0.0]],
        inactive=[1, 0, 0],
        reference_trajectory=window,
    )
    assert sent == want.tolist()


def test_window_from_positions_by_central_differences():
    """Positions along a linear path: velocities exact (the path's), attitude 0; on any path
    the differences are numpy.gradient's (central inside, one-sided at both ends), bit for bit."""
    s, lay = solver(True)
    t = TS * np.arange(N + 1)
    a = np.array([[0.0, 1.0, 1.0], [2.0, -1.0, 1.5], [0.5, 0.5, 0.8]])
    b = np.array([[0.5, 0.0, 0.0], [-0.25, 0.75, 0.125], [0.0, 0.0, -0.5]])
    pos = a[None] + t[:, None, None] * b[None]
    x0, u_prev, x_ref, obs, _ = terms(4)
    p = s.pack_parameter(x0, u_prev, x_ref, obs, reference_trajectory=pos)
    win = lay.unpack_p(p)["reference_trajectory"]
    np.testing.assert_array_equal(win[..., :3], pos)
    np.testing.assert_allclose(win[..., 3:6], np.broadcast_to(b, pos.shape), rtol=0, atol=1e-12)
    assert not win[..., 6:].any()
    full = np.concatenate([pos, np.gradient(pos, TS, axis=0), np.zeros((N + 1, NA, 2))], axis=2)
    np.testing.assert_array_equal(p, lay.pack_p(x0, u_prev, x_ref, obs, reference_trajectory=full))
    curved = np.sin(pos * 3.0) + pos**2  # not linear: still numpy.gradient, bit for bit
    win = lay.unpack_p(s.pack_parameter(x0, u_prev, x_ref, reference_trajectory=curved))
    np.testing.assert_array_equal(
        win["reference_trajectory"][..., 3:6], np.gradient(curved, TS, axis=0)
    )


def test_window_differences_without_numpy_match():
    """The vendored client without numpy packs the same window (plain floats)."""
    s, _ = solver(True)
    pos = np.random.default_rng([5, 29]).normal(size=(N + 1, NA, 3))
    x0, u_prev, x_ref, _, _ = terms(5)
    from codegen.runtime.client.parameter import pack

    flat = pack(
        s.dims, x0.tolist(), u_prev.tolist(), x_ref.tolist(), reference_trajectory=pos.tolist()
    )
    np.testing.assert_array_equal(
        flat, s.pack_parameter(x0, u_prev, x_ref, reference_trajectory=pos)
    )


# -- errors -----------------------------------------------------------------------------------
BAD = [
    (
        dict(obstacles=[[1, 2, 1, 0.5, 4, 0.1, 0.2]], obstacle_velocity=[[0.1, 0.2]]),
        ["obstacle_velocity", "given twice"],
    ),
    (dict(obstacle_velocity=[[0.1, float("nan")]]), ["obstacle_velocity[0, 1]", "nan", "finite"]),
    (dict(obstacle_velocity=[[0.1, 0.2, 0.3]]), ["obstacle_velocity", "rows of 2", "(1, 3)"]),
    (dict(obstacle_velocity=[[0.0, 0.0]] * 3), ["obstacle_velocity", "3 rows", "room for 2"]),
    (dict(obstacles=[[1, 2, 1, 0.5, 4, float("inf"), 0]]), ["obstacles[0, 5]", "inf"]),
    (dict(obstacles=[[1, 2, 1, 0.5, 4, 0.1]]), ["obstacles", "rows of 5", "or of 7", "(1, 6)"]),
    (dict(obstacles=[[1, 2, 1, -0.5, 4, 0.1, 0.2]]), ["obstacles[0]", "radius"]),
    (dict(inactive=[0, 2, 0]), ["inactive[1] = 2", "agent 1", "0 (active) or 1 (inactive)"]),
    (dict(inactive=[0, 0, 0.5]), ["inactive[2] = 0.5", "agent 2"]),
    (dict(inactive=[0, float("nan"), 0]), ["inactive[1] = nan", "agent 1"]),
    (dict(inactive=[0, "yes", 0]), ["inactive[1] = 'yes'", "agent 1"]),
    (dict(inactive=[0, 1]), ["inactive", "(3,)", "provided 2"]),
    (dict(inactive=np.zeros((3, 1))), ["inactive", "(3,)", "(3, 1)"]),
    (dict(inactive=1), ["inactive", "expected 3 flags", "int"]),
    (dict(inactive="010"), ["inactive", "str"]),
    (
        dict(reference_trajectory=np.zeros((N, NA, NX))),
        ["reference_trajectory", "(7, 3, 8) or (7, 3, 3)", "(6, 3, 8)"],
    ),
    (
        dict(
            reference_trajectory=np.where(np.arange(7 * 3 * 3).reshape(7, 3, 3) == 40, np.inf, 0.0)
        ),
        ["reference_trajectory[4, 1, 1]", "inf", "finite"],
    ),
    (dict(x_ref=None), ["x_ref", "required", "reference_trajectory"]),
]


@pytest.mark.parametrize("bad,fragments", BAD, ids=[str(i) for i in range(len(BAD))])
def test_bad_world_arguments_are_refused_by_name(bad, fragments):
    s, _ = solver(True)
    x0, u_prev, x_ref, obs, _ = terms()
    args = dict(x0=x0, u_prev=u_prev, x_ref=x_ref, obstacles=obs) | bad
    with pytest.raises(ValueError) as exc:
        s.solve(**args)
    for f in fragments:
        assert f in str(exc.value), (f, str(exc.value))
    assert s.transport.seen == []  # nothing was sent


def test_a_window_is_refused_for_a_setpoint_build():
    s, _ = solver(False)
    x0, u_prev, x_ref, _, _ = terms()
    for window in (np.zeros((N + 1, NA, NX)), np.zeros((N + 1, NA, 3))):
        with pytest.raises(ValueError, match=r"reference_trajectory: .*setpoint.*send x_ref"):
            s.pack_parameter(x0, u_prev, x_ref, reference_trajectory=window)


def test_positions_need_the_manifest_ts():
    s, lay = solver(True, ts=None)
    x0, u_prev, x_ref, _, _ = terms()
    with pytest.raises(ValueError, match=r"reference_trajectory: .*no ts"):
        s.pack_parameter(x0, u_prev, x_ref, reference_trajectory=np.zeros((N + 1, NA, 3)))
    full = np.zeros((N + 1, NA, NX))  # states: no Ts needed
    np.testing.assert_array_equal(
        s.pack_parameter(x0, u_prev, x_ref, reference_trajectory=full),
        lay.pack_p(x0, u_prev, x_ref, reference_trajectory=full),
    )


def test_older_builds_and_unknown_blocks():
    """A build without the new blocks: today's calls pack, the new arguments name the rebuild;
    a block this client does not know is still refused."""
    lay = Layout(NA, N, M)
    data = manifest(lay)
    data["layout"]["p"] = [
        b for b in data["layout"]["p"] if b["name"] not in ("obstacle_velocity", "inactive")
    ]
    data["n_p"] = data["layout"]["p"][-1]["offset"] + data["layout"]["p"][-1]["length"]
    s = C.Solver(Script(), manifest=data)
    assert (s.dims.nv, s.dims.trajectory) == (None, False)
    x0, u_prev, x_ref, obs, dist = terms()
    p = s.pack_parameter(x0, u_prev, x_ref, obs, dist)
    np.testing.assert_array_equal(p, lay.pack_p(x0, u_prev, x_ref, obs, dist)[: data["n_p"]])
    for kw, name in (
        (dict(obstacle_velocity=[[1.0, 0.0]]), "obstacle_velocity"),
        (dict(obstacles=[obs[0] + [1.0, 0.0]]), "obstacle_velocity"),
        (dict(inactive=[0, 0, 0]), "inactive"),
    ):
        with pytest.raises(ValueError, match=rf"{name}: .*no {name} block.*rebuild"):
            s.pack_parameter(x0, u_prev, x_ref, **({"obstacles": obs} | kw))
    data = manifest(lay)
    data["layout"]["p"].append({"name": "wind", "offset": lay.n_p, "length": 1, "shape": [1]})
    with pytest.raises(RuntimeError, match=r"\['wind'\] are unknown"):
        C.Solver(Script(), manifest=data).pack_parameter(x0, u_prev, x_ref)


def test_dimensions_read_ts_hover_and_the_reference_kind():
    """hover: the crate's cold-start input (codegen.runtime.cold_guess), the input reference
    (default (g, 0, 0)) clamped into the input bounds."""
    from codegen.runtime import cold_guess

    lay = Layout(NA, N, M, True)
    d = C.Dimensions.from_manifest(manifest(lay))
    assert (d.ts, d.hover, d.trajectory, d.nv) == (TS, (G, 0.0, 0.0), True, 2)
    inputs = {"reference": [12.0, 0.1, -0.2], "min": [0.0, -0.05, -0.5], "max": [11.0, 0.05, 0.5]}
    data = manifest(lay) | {"spec": {"model": {"g": G}, "inputs": inputs}}
    assert C.Dimensions.from_manifest(data).hover == (11.0, 0.05, -0.2)
    assert C.Dimensions.from_manifest(data).hover == tuple(cold_guess(data)[:3])
    d = C.Dimensions.from_manifest(manifest(Layout(NA, N, M), ts=None) | {"spec": {}})
    assert (d.ts, d.hover, d.trajectory) == (None, None, False)


# -- the fallback plan ------------------------------------------------------------------------
def test_fallback_holds_hover_for_agents_inactive_now():
    plan = C.FallbackPlan(N, NA, NU, hover=[G, 0.0, 0.0])
    z = np.arange(N * NA * NU, dtype=float)
    plan.accept(z, 0)
    rows = z.reshape(N, NA, NU)
    np.testing.assert_array_equal(plan.fallback(1), rows[1])
    u = plan.fallback(2, inactive=[0.0, 1.0, 0.0])
    np.testing.assert_array_equal(u[[0, 2]], rows[2][[0, 2]])
    np.testing.assert_array_equal(u[1], [G, 0.0, 0.0])
    assert plan.fallback_steps == 2
    bare = C.FallbackPlan(N, NA, NU)  # without a hover input: the plan as it is
    bare.accept(z, 0)
    np.testing.assert_array_equal(bare.fallback(1, inactive=[1, 1, 1]), rows[1])
    with pytest.raises(ValueError, match="hover: expected 3 values"):
        C.FallbackPlan(N, NA, NU, hover=[G])


def test_resilient_controller_falls_back_to_hover_for_the_agent_that_left():
    """The agent leaves in the very request that gets no answer: the fallback step flies the
    shifted plan for the others and hover (the manifest's g) for it."""
    lay = Layout(NA, N, M)
    z = [float(v) for v in np.linspace(1.0, 2.0, lay.n_z)]
    answer = {
        "exit_status": "Converged",
        "num_outer_iterations": 1,
        "num_inner_iterations": 1,
        "last_problem_norm_fpr": 0.0,
        "delta_y_norm_over_c": 0.0,
        "f2_norm": 0.0,
        "solve_time_ms": 0.1,
        "penalty": 1.0,
        "solution": z,
        "lagrange_multipliers": [],
        "cost": 0.0,
    }
    lost = C.SolverConnectionError("gone")
    ctl = C.ResilientController(
        C.Solver(Script(answer, lost, lost), manifest=manifest(lay)), recover=False
    )
    x0, u_prev, x_ref, obs, _ = terms()
    first = ctl.solve(x0, u_prev, x_ref, obs, step=0)
    assert not first.recovered
    step = ctl.solve(x0, u_prev, x_ref, obs, inactive=[False, False, True], step=1)
    plan = np.asarray(z).reshape(N, NA, NU)
    assert step.recovered and step.solution is None
    np.testing.assert_array_equal(step.u0[:2], plan[1][:2])
    np.testing.assert_array_equal(step.u0[2], [G, 0.0, 0.0])
    raw = ctl.solve_raw(lay.pack_p(x0, u_prev, x_ref, obs), step=2)  # all active again
    np.testing.assert_array_equal(raw.u0, plan[2])


def test_requests_stay_plain_json():
    """The new blocks are plain numbers in the Run (bools become 0.0 / 1.0)."""
    s, _ = solver(True)
    x0, u_prev, x_ref, _, _ = terms()
    p = s.pack_parameter(x0, u_prev, x_ref, inactive=np.array([True, False, True]))
    text = json.dumps({"Run": {"parameter": [float(v) for v in p]}}, allow_nan=False)
    assert "true" not in text


# -- a served crate honouring the blocks (crate tier) -----------------------------------------
def hover_plan(lay: Layout, g: float) -> np.ndarray:
    return np.tile([g, 0.0, 0.0], (lay.horizon, lay.agents, 1))


@pytest.fixture
def served(server, manifest4):
    """The 4-agent formation crate's server and a typed client on it."""
    with C.Solver.connect(*server.addr, manifest=manifest4) as s:
        yield server, s


def test_server_answers_hover_at_once_when_every_agent_is_inactive(served, layout4, manifest4):
    server, s = served
    g = manifest4["spec"]["model"]["g"]
    x0, u_prev, ref, obs = _scene(layout4)
    sol = s.solve(x0, u_prev, ref, obs, inactive=[True] * layout4.agents)
    assert sol.usable and sol.num_inner_iterations == 0
    np.testing.assert_array_equal(sol.inputs, hover_plan(layout4, g))
    # Back to all active: a real solve again.
    again = s.solve(x0, u_prev, ref, obs)
    assert again.usable and again.num_inner_iterations > 0
    assert not np.array_equal(again.inputs, hover_plan(layout4, g))


def test_server_flies_hover_for_the_agent_that_left(served, layout4, manifest4, crate4):
    """Agent 1 leaves while an obstacle moves: its whole plan is hover, the others still plan
    (not hover). The server forgets the agent's part of the warm start: the answer is that of
    a fresh server given the previous plan shifted, agent 1's inputs in it hover."""
    from conftest_server import shifted

    server, s = served
    g = manifest4["spec"]["model"]["g"]
    x0, u_prev, ref, obs = _scene(layout4)
    before = s.solve(x0, u_prev, ref, obs)  # a warm start with every agent active
    flags = [0, 1, 0, 0]
    left = s.solve(x0, u_prev, ref, obs, obstacle_velocity=[[0.2, 0.0]], inactive=flags)
    assert left.usable and left.initial_guess_source == "warm"
    hover = hover_plan(layout4, g)
    np.testing.assert_array_equal(left.inputs[:, 1], hover[:, 1])
    assert not np.array_equal(left.inputs[:, 0], hover[:, 0])
    p = layout4.pack_p(
        x0, u_prev, _expand(ref), obs, obstacle_velocity=[[0.2, 0.0]], inactive=flags
    )
    guess = np.asarray(shifted(before.solution.tolist(), layout4.agents)).reshape(hover.shape)
    guess[:, 1] = hover[:, 1]
    with C.Solver.start(crate4) as fresh:
        first = fresh.solve_raw(layout4.pack_p(x0, u_prev, _expand(ref), obs))
        np.testing.assert_array_equal(first.solution, before.solution)
        again = fresh.solve_raw(p, initial_guess=guess.ravel())
    np.testing.assert_array_equal(left.solution, again.solution)


def test_bad_new_values_sent_raw_get_error_codes_and_the_server_serves_on(served, layout4, crate4):
    """inactive = 2 (the typed client refuses it; sent raw): 3003, the parameter error.
    A non-finite velocity cannot be written in JSON: 1000 on TCP (NaN / 1e400 tokens), 3003
    through the C ABI. Nothing changes the server's state: the next Run is what it would have
    been without the bad ones."""
    from conftest_server import Conn

    server, s = served
    x0, u_prev, ref, obs = _scene(layout4)
    good = layout4.pack_p(x0, u_prev, _expand(ref), obs)
    first = s.solve_raw(good)
    bad = good.copy()
    bad[layout4.p_block("inactive").offset + 2] = 2.0
    with pytest.raises(C.SolverError) as exc:
        s.solve_raw(bad)
    assert exc.value.code == 3003 and "parameter" in exc.value.message
    vel = layout4.p_block("obstacle_velocity").offset
    text = json.dumps({"Run": {"parameter": [float(v) for v in good]}})
    items = text.split(", ")
    with Conn(server.addr) as conn:
        for token in ("NaN", "1e400", "-Infinity"):
            raw = ", ".join(items[:vel] + [token] + items[vel + 1 :])  # element vel
            conn.send(raw.encode())
            answer = json.loads(conn.line())
            assert answer.get("type") == "Error" and answer["code"] == 1000, answer
        assert conn.request({"Ping": 5}) == {"Pong": 5}
    from codegen.runtime import open_solver

    with open_solver("inproc", crate4) as ip:
        nan = good.copy()
        nan[vel + 1] = float("nan")
        answer = ip.transport.request({"Run": {"parameter": nan.tolist()}})
        assert answer["type"] == "Error" and answer["code"] == 3003, answer
        assert ip.solve_raw(good).usable  # serving on
    assert s.ping() > 0
    second = s.solve_raw(good)  # warm-started from `first`, as if nothing happened
    assert second.initial_guess_source == "warm"
    with C.Solver.start(crate4) as ref_server:
        ref_first = ref_server.solve_raw(good)
        ref_second = ref_server.solve_raw(good)
    np.testing.assert_array_equal(first.solution, ref_first.solution)
    np.testing.assert_array_equal(second.solution, ref_second.solution)


def test_resilient_controller_on_a_killed_server_holds_hover_for_the_agent_that_left(
    crate4, layout4, manifest4
):
    g = manifest4["spec"]["model"]["g"]
    x0, u_prev, ref, obs = _scene(layout4)
    s = C.Solver.start(crate4)
    ctl = C.ResilientController(s, recover=False)
    try:
        first = ctl.solve(x0, u_prev, ref, obs, step=0)
        assert not first.recovered
        s.transport.server.stop()  # the server is gone
        step = ctl.solve(x0, u_prev, ref, obs, inactive=[0, 0, 0, 1], step=1)
        assert step.recovered
        np.testing.assert_array_equal(step.u0[3], [g, 0.0, 0.0])
        np.testing.assert_array_equal(step.u0[:3], first.solution.inputs[1][:3])
    finally:
        s.close()


def test_trajectory_crate_takes_a_window_from_positions(crates):
    """A trajectory build: the typed client's window from positions is numpy.gradient's window
    sent raw (same answer), and the window matters (a zero window answers differently)."""
    spec, res = crates(
        "formation.yaml", ("agents=2", "reference.kind=trajectory", "solver.max_time_ms=null")
    )
    with C.Solver.start(res.crate_dir) as s:
        lay = Layout.from_spec(spec)
        assert lay.trajectory and s.dims.trajectory and s.dims.ts == spec.horizon.ts
        x0 = np.zeros((2, NX))
        x0[:, 1], x0[:, 2] = [-0.25, 0.25], 1.0
        u_prev = np.tile([spec.model.g, 0.0, 0.0], (2, 1))
        t = spec.horizon.ts * np.arange(lay.horizon + 1)
        pos = x0[None, :, :3] + t[:, None, None] * np.array([0.5, 0.0, 0.0])
        typed = s.solve(x0, u_prev, None, reference_trajectory=pos, cold_start=True)
        full = np.concatenate(
            [pos, np.gradient(pos, spec.horizon.ts, axis=0), np.zeros(pos.shape[:2] + (2,))], 2
        )
        raw = s.solve_raw(
            lay.pack_p(x0, u_prev, full[-1], reference_trajectory=full), cold_start=True
        )
        np.testing.assert_array_equal(typed.solution, raw.solution)
        zero = s.solve(x0, u_prev, full[-1], cold_start=True)  # the same x_ref, window zeros
        assert typed.usable and not np.array_equal(zero.solution, typed.solution)


def _scene(lay: Layout):
    from conftest_server import hover_inputs, hover_state

    x0 = hover_state(lay)
    x0[:, 3] = 0.3
    ref = x0[:, :3] + [2.0, 0.1, 0.0]
    return x0, hover_inputs(lay), ref, [(1.0, 0.0, 1.0, 0.8, 10.0)]


def _expand(ref3):
    ref = np.zeros((ref3.shape[0], NX))
    ref[:, :3] = ref3
    return ref
