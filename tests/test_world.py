"""The world a swarm flies in (codegen.sim.world) and the loop flying it (issue 29): moving
obstacles, reference trajectories and their window, events (leave, join, refused joins), what
the log records of them and the reports' use of it.

The closed-loop tests here fly a fake transport (answers hover-ish inputs, no crate) so that
they check the loop's side of the interface exactly; ``test_crate_flies_a_changing_world``
flies the real crate (it needs the crate to honour the new p blocks).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import PROBLEMS

from codegen.report.summary import format_table, obstacle_clearances, summarize
from codegen.runtime.client import Solver
from codegen.sim.log import SimLog
from codegen.sim.loop import simulate
from codegen.sim.world import (
    ObstacleWorld,
    Roster,
    event_step,
    reference_window,
    sent_rows,
    trajectory_state,
)
from codegen.spec.layout import Layout
from codegen.spec.loader import load_problem
from codegen.spec.models import Cylinder, EventSpec, SeparationSpec, TrajectorySpec

TS = 0.05


# --------------------------------------------------------------------------- trajectories


TRAJECTORIES = [
    TrajectorySpec("circle", center=(1.0, -2.0, 1.5), radius=1.3, speed=0.7, phase=0.4),
    TrajectorySpec("circle", radius=2.0, speed=1.1, direction=-1),
    TrajectorySpec("figure_eight", center=(0.5, 0.5, 2.0), radius=1.7, speed=0.9, phase=-1.0),
    TrajectorySpec("figure_eight", radius=1.0, speed=0.5, direction=-1),
    TrajectorySpec("waypoints", waypoints=((0.5, 0, 0, 1), (2, 3, 0, 1), (3, 3, 4, 2))),
]


@pytest.mark.parametrize("tr", TRAJECTORIES, ids=lambda t: t.kind)
@pytest.mark.parametrize("t", [0.0, 0.3, 1.234, 2.6, 7.9])
def test_trajectory_velocity_is_the_derivative(tr, t):
    h = 1e-6
    if tr.kind == "waypoints" and any(abs(t - w[0]) < 1e-3 for w in tr.waypoints):
        t += 0.01  # a kink: the derivative is one-sided there
    pos, vel = trajectory_state(tr, t)
    fd = (trajectory_state(tr, t + h)[0] - trajectory_state(tr, t - h)[0]) / (2 * h)
    np.testing.assert_allclose(vel, fd, atol=1e-6)
    assert pos.shape == vel.shape == (3,)


def test_circle_and_figure_eight_formulas():
    c = TRAJECTORIES[0]
    a = 0.4 + 0.7 / 1.3 * 2.0
    pos, vel = trajectory_state(c, 2.0)
    np.testing.assert_allclose(pos, [1 + 1.3 * math.cos(a), -2 + 1.3 * math.sin(a), 1.5])
    assert np.linalg.norm(vel) == pytest.approx(0.7)  # a circle at its speed
    cw = TRAJECTORIES[1]
    a = -1.1 / 2.0 * 1.0
    np.testing.assert_allclose(trajectory_state(cw, 1.0)[0], [2 * math.cos(a), 2 * math.sin(a), 1])
    e = TRAJECTORIES[2]
    a = -1.0 + 0.9 / 1.7 * 3.0
    np.testing.assert_allclose(
        trajectory_state(e, 3.0)[0],
        [0.5 + 1.7 * math.sin(a), 0.5 + 1.7 * math.sin(a) * math.cos(a), 2.0],
    )


def test_waypoints_interpolate_and_hold():
    wp = TRAJECTORIES[4]
    pos, vel = trajectory_state(wp, 0.0)  # before the first: held, at rest
    np.testing.assert_array_equal(pos, [0, 0, 1])
    np.testing.assert_array_equal(vel, 0)
    pos, vel = trajectory_state(wp, 1.25)  # half-way along the first segment
    np.testing.assert_allclose(pos, [1.5, 0, 1])
    np.testing.assert_allclose(vel, [2, 0, 0])
    pos, vel = trajectory_state(wp, 2.0)  # at a waypoint: the next segment's velocity
    np.testing.assert_allclose(pos, [3, 0, 1])
    np.testing.assert_allclose(vel, [0, 4, 1])
    pos, vel = trajectory_state(wp, 10.0)  # after the last: held, at rest
    np.testing.assert_array_equal(pos, [3, 4, 2])
    np.testing.assert_array_equal(vel, 0)
    one = TrajectorySpec("waypoints", waypoints=((1.0, 5, 6, 7),))
    for t in (0.0, 1.0, 3.0):
        p, v = trajectory_state(one, t)
        np.testing.assert_array_equal(p, [5, 6, 7])
        np.testing.assert_array_equal(v, 0)


def test_reference_window_rows():
    trs = TRAJECTORIES[:3]
    w = reference_window(trs, 1.5, 30, TS)
    assert w.shape == (31, 3, 8)
    for j in (0, 7, 30):
        for i, tr in enumerate(trs):
            pos, vel = trajectory_state(tr, 1.5 + j * TS)
            np.testing.assert_array_equal(w[j, i, :3], pos)
            np.testing.assert_array_equal(w[j, i, 3:6], vel)
    np.testing.assert_array_equal(w[..., 6:], 0.0)


# --------------------------------------------------------------------------- obstacles


def test_constant_obstacle_moves_as_predicted():
    cyl = Cylinder(center=(1, 2, 1), radius=0.5, height=4, velocity=(0.3, -0.2))
    world = ObstacleWorld([cyl, Cylinder(center=(0, 0, 1), radius=0.4, height=2)], 0, TS)
    r0 = world.rows
    np.testing.assert_array_equal(r0[0], [1, 2, 1, 0.5, 4, 0.3, -0.2])
    for _ in range(20):
        world.advance()
    np.testing.assert_allclose(world.rows[0, :2], [1 + 0.3 * 20 * TS, 2 - 0.2 * 20 * TS])
    np.testing.assert_array_equal(world.rows[0, 2:], r0[0, 2:])
    np.testing.assert_array_equal(world.rows[1], r0[1])  # the still one stays
    still = sent_rows(world.rows, "still")
    np.testing.assert_array_equal(still[:, 5:], 0.0)
    np.testing.assert_array_equal(still[:, :5], world.rows[:, :5])
    np.testing.assert_array_equal(sent_rows(world.rows, "velocity"), world.rows)


def test_random_turn_keeps_speed_and_is_seeded():
    cyl = Cylinder(
        center=(0, 0, 1), radius=0.5, height=4, velocity=(0.6, 0.8), motion="random_turn"
    )

    def fly(seed, turn_rate=2.0):
        w = ObstacleWorld([cyl.replace(turn_rate=turn_rate)], seed, TS)
        return np.stack([w.rows] + [w.advance() for _ in range(200)])

    a, b, c = fly(3), fly(3), fly(4)
    np.testing.assert_array_equal(a, b)  # the same seed, the same motion
    assert not np.allclose(a, c)
    np.testing.assert_allclose(np.hypot(a[:, 0, 5], a[:, 0, 6]), 1.0)  # speed kept
    heading = np.unwrap(np.arctan2(a[:, 0, 6], a[:, 0, 5]))
    turns = np.diff(heading)
    assert np.std(turns) == pytest.approx(2.0 * math.sqrt(TS), rel=0.15)
    np.testing.assert_allclose(np.diff(a[:, 0, :2], axis=0), a[:-1, 0, 5:7] * TS, atol=1e-12)
    # its own stream: the plant's noise generator is not drawn from
    rng = np.random.default_rng(3)
    state = rng.bit_generator.state
    fly(3)
    assert rng.bit_generator.state == state


# --------------------------------------------------------------------------- events


def test_event_steps_fall_like_reference_changes():
    assert [event_step(t, TS) for t in (0.0, 0.05, 0.051, 1.0, 2.449)] == [0, 1, 2, 20, 49]


def test_roster_schedule_and_refused_join():
    sep = SeparationSpec(r_safety=0.4, half_height=1.0)
    events = [
        EventSpec(0.5, 1, "leave"),
        EventSpec(1.0, 1, "join", (0.1, 0.0, 1.2)),  # on top of agent 0
        EventSpec(1.5, 2, "leave"),
        EventSpec(2.0, 2, "join", (5.0, 0.0, 1.0)),  # inside the obstacle
        EventSpec(2.0, 3, "leave"),
    ]
    ro = Roster(events, 4, TS)
    pos = np.array([[0, 0, 1], [1, 0, 1], [2, 0, 1], [3, 0, 1]], float)
    obst = np.array([[5.2, 0, 1, 0.5, 4, 0, 0]])
    assert ro.due(9) == []
    assert ro.due(10) == [events[0]]
    assert not ro.leave(10, events[0]).refused
    assert ro.active.tolist() == [True, False, True, True]
    (ev,) = ro.due(20)
    out = ro.join(20, ev, np.array(ev.position), pos, obst, sep)
    assert out.refused and ro.active.tolist() == [True, False, True, True]
    assert "agent 0's separation cylinder" in out.message and "t = 1.00 s" in out.message
    # the same place is fine vertically apart, and for an agent that is out
    pos2 = pos.copy()
    pos2[0, 2] = 3.0
    assert not Roster([], 4, TS).join(20, ev, np.array(ev.position), pos2, obst, sep).refused
    (ev,) = ro.due(30)
    ro.leave(30, ev)
    ev, ev3 = ro.due(40)
    out = ro.join(40, ev, np.array(ev.position), pos, obst, sep)
    assert out.refused and "inside obstacle 0" in out.message
    ro.leave(40, ev3)
    assert ro.active.tolist() == [True, False, False, False]
    assert [o.refused for o in ro.outcomes] == [False, True, False, True, False]
    assert ro.outcomes[1].to_dict()["position"] == [0.1, 0.0, 1.2]


# --------------------------------------------------------------------------- the loop


class _Hover:
    """A transport answering every Run with hover plus a small pitch (no crate)."""

    name = "fake"

    def __init__(self, spec):
        self.spec, self.seen = spec, []

    def request(self, request, timeout=None, expect_answer=True):
        self.seen.append(np.array(request["Run"]["parameter"]))
        na, n = self.spec.agents, self.spec.horizon.N
        u = np.tile([self.spec.model.g, 0.0, 0.02], n * na)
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


def _manifest(spec) -> dict:
    lay = Layout.from_spec(spec)
    return {
        "name": spec.name,
        "agents": lay.agents,
        "horizon": lay.horizon,
        "ts": spec.horizon.ts,
        "obstacle_capacity": lay.capacity,
        "n_z": lay.n_z,
        "n_p": lay.n_p,
        "n_f": lay.n_f,
        "layout": lay.as_dict(),
    }


WORLD = (
    "scenario.obstacles=[{center: [3, 0, 1], radius: 0.5, height: 4, velocity: [-0.4, 0.1],"
    " motion: random_turn, turn_rate: 1.0}]",
    "scenario.events=[{t: 0.5, agent: 1, action: leave},"
    " {t: 1.0, agent: 1, action: join, position: [0, -2, 1]},"
    " {t: 1.2, agent: 3, action: leave}, {t: 1.5, agent: 3, action: join,"
    " position: [0.1, -0.75, 0.0]}]",
)
CIRCLES = (
    "scenario.trajectories=["
    + ", ".join(
        f"{{kind: circle, center: [0, 0, 1], radius: 2, speed: 0.5, phase: {p}}}"
        for p in (0, 1.5, 3, 4.5)
    )
    + "]",
)


def _same(a: dict, b: dict) -> bool:
    """Equal summaries (NaN equal to NaN: the fake solver reports no ||F||)."""
    return json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)


def _fly(overrides=(), steps=40, estimator=False):
    extra = ("estimator.enabled=true",) if estimator else ()
    spec = load_problem(PROBLEMS / "formation.yaml", [*overrides, *extra])
    fake = _Hover(spec)
    log = simulate(spec, None, Solver(fake, manifest=_manifest(spec)), steps=steps, seed=2)
    return spec, log, fake.seen


def test_flight_sends_moving_obstacles_and_inactive_flags():
    spec, log, seen = _fly(WORLD, estimator=True)
    lay = Layout.from_spec(spec)
    k_leave, k_join1, k_leave3 = 10, 20, 24  # agent 3's join at 30 is refused
    world = ObstacleWorld(spec.scenario.obstacles, 2, TS)
    for k, p in enumerate(seen):
        b = lay.unpack_p(p)
        np.testing.assert_allclose(b["obstacles"][0], world.rows[0, :5], atol=1e-12)
        np.testing.assert_allclose(b["obstacle_velocity"][0], world.rows[0, 5:], atol=1e-12)
        np.testing.assert_allclose(log.obstacles_true[k], world.rows)
        out = b["inactive"].astype(bool)
        assert out[1] == (k_leave <= k < k_join1), k
        assert out[3] == (k >= k_leave3), k  # its join at 1.5 s was refused
        world.advance()
    # the one that left is held where it left, not flown, sent exactly
    frozen = log.x[k_leave, 1]
    for k in range(k_leave, k_join1):
        np.testing.assert_array_equal(log.x[k, 1], frozen)
        np.testing.assert_array_equal(lay.unpack_p(seen[k])["x0"][1], frozen)
        np.testing.assert_array_equal(log.u[k, 1], [spec.model.g, 0, 0])
        np.testing.assert_array_equal(log.disturbance[k, 1], 0.0)
    # the one that joined is placed at rest at its position
    np.testing.assert_array_equal(log.x[k_join1, 1], [0, -2, 1, 0, 0, 0, 0, 0])
    b = lay.unpack_p(seen[k_join1])
    np.testing.assert_array_equal(b["x0"][1], [0, -2, 1, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(b["u_prev"][1], [spec.model.g, 0, 0])
    np.testing.assert_array_equal(b["disturbance"][1], 0.0)
    assert not np.allclose(b["disturbance"][0], 0.0)  # the others keep their estimates
    assert log.active[:, 1].tolist() == [not (k_leave <= k < k_join1) for k in range(41)]
    assert [e["refused"] for e in log.events] == [False, False, False, True]
    assert "agent 0's separation cylinder" in log.refused_joins[0]["message"]
    # the summary: only agents in the swarm, the events and the refusal
    summ = summarize(log, spec)
    assert summ["world"]["min_active_agents"] == 3
    assert len(summ["world"]["refused_joins"]) == 1
    assert summ["tracking"][3]["final_error_m"] is None
    assert "joins refused" in format_table(summ)
    assert summ["obstacles"]["moving"]


def test_still_prediction_sends_zero_velocities():
    spec, log, seen = _fly((*WORLD, "scenario.obstacle_prediction=still"), steps=5)
    lay = Layout.from_spec(spec)
    for k, p in enumerate(seen):
        b = lay.unpack_p(p)
        np.testing.assert_array_equal(b["obstacle_velocity"], 0.0)
        np.testing.assert_array_equal(b["obstacles"][0], log.obstacles_true[k, 0, :5])
    assert np.any(log.obstacles_true[:, 0, 5:] != 0)  # it does move
    np.testing.assert_array_equal(log.obstacles_sent[..., 5:], 0.0)


def test_setpoint_build_is_sent_the_trajectory_point():
    spec, log, seen = _fly(CIRCLES, steps=10)
    lay = Layout.from_spec(spec)
    assert not lay.trajectory and log.windows is None
    for k in (0, 3, 9):
        w = reference_window(spec.scenario.trajectories, k * TS, spec.horizon.N, TS)
        np.testing.assert_array_equal(lay.unpack_p(seen[k])["x_ref"], w[0])
    summ = summarize(log, spec)
    pos = log.x[-1, 0, :3]
    target = trajectory_state(spec.scenario.trajectories[0], log.t[-1])[0]
    assert summ["tracking"][0]["final_error_m"] == pytest.approx(np.linalg.norm(pos - target))


def test_trajectory_build_is_sent_the_window():
    spec, log, seen = _fly((*CIRCLES, "reference.kind=trajectory"), steps=10)
    lay = Layout.from_spec(spec)
    assert lay.trajectory and log.windows.shape == (10, 31, 4, 8)
    for k in (0, 9):
        w = reference_window(spec.scenario.trajectories, k * TS, spec.horizon.N, TS)
        b = lay.unpack_p(seen[k])
        np.testing.assert_array_equal(b["reference_trajectory"], w)
        np.testing.assert_array_equal(b["x_ref"], w[-1])
        np.testing.assert_array_equal(log.windows[k], w)


def test_trajectory_build_without_trajectories_repeats_the_setpoint():
    spec, log, seen = _fly(("reference.kind=trajectory",), steps=3)
    b = Layout.from_spec(spec).unpack_p(seen[2])
    np.testing.assert_array_equal(b["reference_trajectory"], np.repeat(b["x_ref"][None], 31, 0))


@pytest.mark.parametrize(
    "overrides",
    [(), WORLD, (*WORLD, *CIRCLES, "reference.kind=trajectory")],
    ids=["static", "world", "trajectory"],
)
def test_log_round_trip_and_parameters_rebuild_every_p(overrides, tmp_path):
    spec, log, seen = _fly(overrides, steps=35, estimator=True)
    back = SimLog.load(log.save(tmp_path))
    lay = Layout.from_spec(spec)
    for a, b in zip(back.parameters(lay), seen, strict=True):
        np.testing.assert_array_equal(a, b)
    assert back.events == log.events and back.fingerprint() == log.fingerprint()
    for name in ("obstacles_true", "obstacles_sent", "active"):
        np.testing.assert_array_equal(getattr(back, name), getattr(log, name))
    assert _same(summarize(back, spec), summarize(log, spec))


def test_old_logs_load_without_the_world_fields(tmp_path):
    spec, log, _ = _fly((), steps=5)
    d = log.to_dict()
    for name in ("obstacles_true", "obstacles_sent", "active", "windows", "events"):
        d.pop(name)
    old = SimLog.from_dict(d)
    assert old.obstacles_true is None and old.active is None and old.events == []
    assert old.active_mask().all() and old.obstacle_rows().shape == (6, 1, 7)
    lay = Layout.from_spec(spec)
    for a, b in zip(old.parameters(lay), log.parameters(lay), strict=True):
        np.testing.assert_array_equal(a, b)
    assert _same(summarize(old, spec), summarize(log, spec))


def test_obstacle_metrics_use_the_true_positions():
    spec, log, _ = _fly(WORLD, steps=30)
    clr = obstacle_clearances(log)
    rows = log.obstacle_rows()
    k, i = 25, 0
    d = np.hypot(*(log.x[k, i, :2] - rows[k, 0, :2])) - rows[k, 0, 3]
    assert clr[k, i, 0] == pytest.approx(d)
    assert np.isinf(clr[15, 1]).all()  # agent 1 is out at step 15


def test_replay_data_moves_the_obstacles():
    pytest.importorskip("plotly")
    from codegen.report.replay import replay_data

    _, log, _ = _fly(WORLD, steps=30)
    data = replay_data(log)
    shift = np.array(data["obstacle_shift"])
    assert shift.shape == (31, 1, 2)
    np.testing.assert_allclose(
        shift[-1, 0], log.obstacles_true[-1, 0, :2] - log.obstacles_true[0, 0, :2], atol=1e-4
    )
    assert data["pos"][15][1] == [None, None, None]  # out of the swarm: not drawn
    assert data["active"][15] == 3 and data["events"][0]["step"] == 10


def test_plots_of_a_changing_world(tmp_path):
    pytest.importorskip("matplotlib")
    from codegen.report.plots import plot_all

    spec, log, _ = _fly((*WORLD, *CIRCLES), steps=40)
    paths = plot_all(log, spec, tmp_path)
    assert len(paths) == 6 and all(p.stat().st_size > 0 for p in paths)


# --------------------------------------------------------------------------- the crate


def test_crate_flies_a_changing_world(crates):
    """A short real flight: a moving obstacle, agents that leave and join (one join refused),
    circles tracked by a trajectory build. Needs the crate to honour the obstacle_velocity,
    inactive and reference_trajectory blocks (the lead's side of issue 29)."""
    from codegen.runtime.client import read_manifest
    from codegen.sim.controllers import open_controller

    over = (*WORLD, *CIRCLES, "reference.kind=trajectory", "solver.max_time_ms=null")
    spec, res = crates("formation.yaml", over)
    inner = open_controller(spec, "crate", transport="stdin", crate_dir=res.crate_dir)
    answers = []

    class Recording:  # the crate's transport, its answers kept
        name = "recording"

        def request(self, request, timeout=None, expect_answer=True):
            a = inner.transport.request(request, timeout, expect_answer)
            answers.append(a)
            return a

        def close(self):
            inner.close()

    sv = Solver(Recording(), manifest=read_manifest(res.crate_dir))
    try:
        log = simulate(spec, res.crate_dir, sv, steps=80)
    finally:
        sv.close()
    assert np.all(np.isfinite(log.x)) and len(answers) == 80
    lay = Layout.from_spec(spec)
    hover = np.array([spec.model.g, 0.0, 0.0])
    for k, a in enumerate(answers):  # the crate's own plan: hover for an agent that is out
        plan = lay.z_to_inputs(np.asarray(a["solution"], float))  # (N, Na, 3)
        for i in np.flatnonzero(~log.active[k]):
            np.testing.assert_allclose(plan[:, i], np.tile(hover, (spec.horizon.N, 1)))
    # agent 1 left and joined again (agent 3's join depends on where agent 0 has flown)
    assert [e["refused"] for e in log.events[:3]] == [False, False, False]
    assert log.active[19:21, 1].tolist() == [False, True]
    summ = summarize(log, spec)
    assert summ["separation"]["shortfall_m"] < 0.05
    assert summ["obstacles"]["max_penetration_m"] == 0.0
    err = np.linalg.norm(log.x[:, 0, :3] - summ_refs(log, spec)[:, 0, :3], axis=-1)
    assert err[-1] < 0.5 * err[0]  # agent 0 (always in) closes on its circle


def summ_refs(log, spec):
    from codegen.report.summary import state_refs

    return state_refs(log, spec)


# --------------------------------------------------------------------------- the seams


def test_a_bad_events_file_exits_2_naming_file_and_line(tmp_path):
    from click.testing import CliRunner

    from cli import main

    text = (PROBLEMS / "formation.yaml").read_text()
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        text
        + "  events:\n    - {t: 2.0, agent: 7, action: leave}\n"
        + "  trajectories:\n    - {kind: circle, direction: 0}\n"
    )
    line = len(text.splitlines()) + 2
    res = CliRunner().invoke(main, ["simulate", str(bad), "--out", str(tmp_path / "never")])
    assert res.exit_code == 2, res.output
    assert f"{bad}:{line}: scenario.events[0].agent: agent 7 does not exist" in res.output
    assert f"{bad}:{line + 2}: scenario.trajectories[0].direction: must be 1 or -1" in res.output
    assert "scenario.trajectories: 1 trajectories for 4 agents" in res.output
    assert not (tmp_path / "never").exists()


def test_estimator_resets_one_agent():
    from codegen.runtime.estimator import DisturbanceEstimator

    spec = load_problem(PROBLEMS / "formation.yaml", ["estimator.enabled=true"])
    est = DisturbanceEstimator(spec)
    x = np.zeros((4, 8))
    u = np.tile([spec.model.g + 0.5, 0.0, 0.0], (4, 1))
    for _ in range(5):
        est.update(x, u, x)  # thrust unexplained by the motion: an offset
    before = est.disturbance.copy()
    est.reset_agent(2)
    np.testing.assert_array_equal(est.disturbance[2], 0.0)
    np.testing.assert_array_equal(est.variance[2], spec.estimator.initial_std**2)
    np.testing.assert_array_equal(np.delete(est.disturbance, 2, 0), np.delete(before, 2, 0))
    assert np.abs(before[2]).max() > 0
    with pytest.raises(ValueError, match="agent"):
        est.reset_agent(4)


def test_model_plant_places_one_agent():
    from codegen.sim.plants import ModelPlant, noise_vector

    spec = load_problem(PROBLEMS / "formation.yaml")
    plant = ModelPlant(spec.model, noise_vector(spec), np.random.default_rng(0))
    plant.reset(np.zeros((4, 8)))
    xi = np.array([1, 2, 3, 0, 0, 0, 0, 0], float)
    plant.place(1, xi)
    np.testing.assert_array_equal(plant.measured(np.random.default_rng(1))[1], xi)
    np.testing.assert_array_equal(plant.x[0], 0.0)


def test_comparison_skips_agents_out_of_the_swarm():
    from codegen.report.compare import comparison_rows, tracking_ratio

    _, log, _ = _fly(WORLD, steps=40)
    a = summarize(log)
    b = json.loads(json.dumps(a))
    b["tracking"][3]["mean_error_last_2s_m"] = None  # out all the last 2 s
    rows = {q: (va, vb) for q, va, vb in comparison_rows(a, b)}
    tails = [t["mean_error_last_2s_m"] for t in a["tracking"]]
    assert rows["tail error (mean over agents, last 2 s) m"][1] == f"{np.mean(tails[:3]):.4f}"
    assert math.isfinite(tracking_ratio(a, b))
    for t in b["tracking"]:
        t["mean_error_last_2s_m"] = None
    assert math.isnan(tracking_ratio(a, b))


def test_an_agent_out_holds_the_crates_hover():
    """The input of an agent out of the swarm is the crate's hover: inputs.reference clamped
    into the input box (as the client's Dimensions.hover)."""
    spec, log, _ = _fly((*WORLD, "inputs.reference=[14.0, 0.0, 0.0]"), steps=15)
    np.testing.assert_array_equal(log.u[10:15, 1], np.tile([13.5, 0.0, 0.0], (5, 1)))
    np.testing.assert_array_equal(log.u[10:15, 0], np.tile([spec.model.g, 0.0, 0.02], (5, 1)))


# --------------------------------------------------------------------------- noise of a swarm


@pytest.mark.parametrize("mode", ["process", "measurement"])
def test_agents_out_of_the_swarm_draw_no_noise_so_a_subset_meets_a_smaller_builds_noise(mode):
    """A 9-agent plant flying slots 0, 3, 5, 8 gives those slots exactly the noise a 4-agent
    plant draws with the same seed; with every agent in, the draws are today's."""
    from codegen.sim.plants import ModelPlant, swarm_noise
    from codegen.spec.models import ModelSpec

    std = np.array([0.01] * 3 + [0.005] * 3 + [0.001] * 2)
    rng = np.random.default_rng(4)
    assert np.array_equal(
        swarm_noise(rng, (9, 8), std, np.ones(9, bool)),
        np.random.default_rng(4).standard_normal((9, 8)) * std,
    )
    slots = [0, 3, 5, 8]
    mask = np.zeros(9, bool)
    mask[slots] = True
    hover = np.tile([9.82, 0.0, 0.0], (9, 1))
    small = ModelPlant(ModelSpec(), std, np.random.default_rng(7), mode)
    big = ModelPlant(ModelSpec(), std, np.random.default_rng(7), mode)
    x0 = np.zeros((9, 8))
    x0[:, 0] = np.arange(9)
    small.reset(x0[slots])
    big.reset(x0)
    big.set_active(mask)
    meas_rng_small, meas_rng_big = np.random.default_rng(8), np.random.default_rng(8)
    for _ in range(5):
        xs, xb = small.step(hover[:4], 0.05), big.step(hover, 0.05)
        assert np.array_equal(xb[slots], xs)
        ms, mb = small.measured(meas_rng_small), big.measured(meas_rng_big)
        assert np.array_equal(mb[slots], ms)
    out = ~mask
    drift = ModelPlant(ModelSpec(), std, np.random.default_rng(7), mode)
    drift.reset(x0)
    for _ in range(5):
        xn = drift.step(hover, 0.05)
    assert np.array_equal(xb[out], xn[out]) == (mode == "measurement")  # no noise: Euler only


def test_the_roster_knows_who_is_out_from_the_start():
    events = (
        EventSpec(0.0, 1, "leave"),
        EventSpec(0.0, 3, "leave"),
        EventSpec(0.0, 3, "join", (1.0, 1.0, 1.0)),
        EventSpec(2.0, 0, "leave"),
    )
    out = Roster(events, 4, 0.05).out_at_start()
    assert out.tolist() == [False, True, False, False]
