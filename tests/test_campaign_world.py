"""Campaign figures in a changing world (codegen.experiments.campaign.world) on synthetic
logs: active masks, obstacles at their true positions, trajectory tracking; a static log's
figures equal the summary's. No solver, no crate."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import PROBLEMS

from codegen.experiments.campaign import results
from codegen.experiments.campaign.flight import figures
from codegen.experiments.campaign.world import (
    active_states,
    reference_positions,
    true_obstacles,
    world_figures,
)
from codegen.report.summary import summarize
from codegen.sim.log import SimLog
from codegen.spec.layout import NX
from codegen.spec.loader import load_problem

HOVER = (9.82, 0.0, 0.0)
K, NA = 80, 3  # 4 s: the tail (last 2 s) is the second half


def _log(obstacles=None) -> SimLog:
    """Three agents flying along +x at 1 m/s, 1 m apart in y, 1 m up; agent 2 meets agent 1
    at t = 1 s (it drifts onto its lane), a cylinder stands at (5, 0)."""
    spec = load_problem(PROBLEMS / "random.yaml", [f"agents={NA}"])
    t = np.arange(K + 1) * 0.05
    x = np.zeros((K + 1, NA, NX))
    x[:, :, 0] = t[:, None]
    x[:, :, 1] = [-1.0, 0.0, 1.0]
    x[:, :, 2] = 1.0
    x[20:, 2, 1] = 0.1  # agent 2 0.1 m from agent 1 from step 20 on
    return SimLog(
        t=t,
        x=x,
        u=np.tile(HOVER, (K, NA, 1)),
        x_ref=np.tile(x[-1], (K, 1, 1)),
        u_prev0=np.tile(HOVER, (NA, 1)),
        obstacles=np.array([[5.0, 0.0, 1.0, 0.5, 10.0]]) if obstacles is None else obstacles,
        solve_time_ms=np.ones(K),
        roundtrip_ms=np.ones(K),
        outer_iterations=np.ones(K, int),
        inner_iterations=np.ones(K, int),
        f_inf=np.zeros(K),
        exit_status=["Converged"] * K,
        problem=spec.to_dict(),
        scenario=spec.scenario.to_dict(),
        seed=0,
        transport="synthetic",
    )


def test_static_log_figures_equal_the_summary():
    log = _log()
    s = summarize(log, log.spec())
    f = world_figures(log, log.spec())
    assert f["min_separation_m"] == s["separation"]["min_distance_m"] == pytest.approx(0.1)
    assert f["max_separation_violation_m"] == s["separation"]["shortfall_m"]
    assert f["min_obstacle_clearance_m"] == s["obstacles"]["min_clearance_m"]
    assert f["max_obstacle_penetration_m"] == s["obstacles"]["max_penetration_m"]
    tail = s["tracking"]
    assert f["tail_error_mean_m"] == np.mean([a["mean_error_last_2s_m"] for a in tail])
    assert f["tail_error_max_m"] == np.max([a["max_error_last_2s_m"] for a in tail])
    assert np.isnan(f["tracking_error_mean_m"])  # no trajectories
    assert f["active_agents_min"] == NA and f["refused_joins"] == 0
    assert active_states(log).all() and true_obstacles(log) is None


def test_inactive_agents_do_not_count():
    log = _log()
    act = np.ones((K, NA), bool)
    act[15:, 2] = False  # agent 2 left before it came close to agent 1
    log.active = act  # type: ignore[attr-defined]
    f = world_figures(log, log.spec())
    assert f["min_separation_m"] == pytest.approx(1.0)  # 0 and 1, 1 and 2 before it left
    assert f["max_separation_violation_m"] == 0.0
    assert f["active_agents_min"] == 2
    # its tail error is not in the tail figures: the others' only
    others = np.linalg.norm(log.x[:, :2, :3] - log.x[-1, :2, :3], axis=-1)
    window = log.t >= log.t[-1] - 2.0 - 1e-9
    assert f["tail_error_max_m"] == pytest.approx(others[window].max())
    # and the row carries the figures (the table has the columns)
    row = figures(log, log.spec())
    assert row["min_separation_m"] == f["min_separation_m"]
    for col in ("tracking_error_mean_m", "active_agents_min", "refused_joins"):
        assert col in results.SCHEMA.names


def test_penetration_against_the_true_obstacle_positions():
    """The static rows are far away; the true cylinder moves through agent 1's path."""
    log = _log(np.array([[50.0, 50.0, 1.0, 0.5, 10.0]]))
    assert world_figures(log, log.spec())["max_obstacle_penetration_m"] == 0.0
    true = np.zeros((K, 1, 7))
    true[:, 0, :5] = [0.0, 3.0, 1.0, 0.5, 10.0]
    true[:, 0, 5:] = [1.0, -0.75]  # along with the agents in x, down the y axis
    true[:, 0, 1] = 3.0 - 0.75 * log.t[:-1]  # at agent 1's lane (y = 0) at the end, t = 4 s
    true[:, 0, 0] = log.t[:-1]  # at the agents' x
    log.obstacles_true = true  # type: ignore[attr-defined]
    rows = true_obstacles(log)
    assert rows.shape == (K + 1, 1, 5)
    assert rows[-1, 0, 1] == pytest.approx(0.0)  # the last step's, advanced a step
    f = world_figures(log, log.spec())
    # agent 1 at y = 0 (agent 2 0.1 m from it): the centre reaches it
    assert f["max_obstacle_penetration_m"] == pytest.approx(0.5)
    assert f["min_obstacle_clearance_m"] == pytest.approx(-0.5)
    assert f["safety_margin_m"] == pytest.approx(-0.5)
    # an inactive agent inside the cylinder does not count
    act = np.ones((K, NA), bool)
    act[:, 1:] = False
    log.active = act  # type: ignore[attr-defined]
    f = world_figures(log, log.spec())
    assert f["max_obstacle_penetration_m"] == pytest.approx(0.0)  # agent 0 (y = -1) only
    assert f["min_obstacle_clearance_m"] == pytest.approx(0.5)  # at t = 4 s


def test_tracking_against_the_trajectory_point():
    log = _log()
    n = 4
    win = np.zeros((K, n + 1, NA, NX))
    win[:, :, :, :3] = log.x[:-1, None, :, :3]  # row 0: the point at t; exactly on it ...
    win[:, :, 0, 0] += 0.3  # ... but agent 0 lags 0.3 m behind its point
    win[-1, 1, :, :3] = log.x[-1, :, :3]
    win[-1, 1, 0, 0] += 0.3
    log.windows = win  # type: ignore[attr-defined]
    refs, traj = reference_positions(log)
    assert traj and refs.shape == (K + 1, NA, 3)
    f = world_figures(log, log.spec())
    assert f["tail_error_max_m"] == pytest.approx(0.3)
    assert f["tail_error_mean_m"] == pytest.approx(0.1)
    assert f["tracking_error_mean_m"] == pytest.approx(0.1)
    # a window of the wrong shape is ignored (the set-points apply)
    log.windows = np.zeros((K, n + 1, NA + 1, NX))  # type: ignore[attr-defined]
    assert not reference_positions(log)[1]


def test_refused_joins_counted():
    log = _log()
    log.events = [  # as the loop records a refused join (codegen.sim.world.EventOutcome)
        {
            "step": 20,
            "t": 1.0,
            "agent": 2,
            "action": "join",
            "position": [0.0, 0.0, 1.0],
            "refused": True,
            "message": "join of agent 2 at t = 1.00 s refused: ...",
        }
    ]
    assert world_figures(log, log.spec())["refused_joins"] == 1


# --------------------------------------------------------------------------- a campaign


def test_campaign_over_intruder_and_track_seeds(crates, tmp_path):
    """intruder:0-1,track:0-1 expand and fly like the other families (the crate of
    test_campaign's flights: random.yaml, Na 3), one row per flight in the Parquet table."""
    from click.testing import CliRunner

    from cli import main

    out = tmp_path / "world"
    args = ["campaign", str(PROBLEMS / "random.yaml"), "--out", str(out)]
    args += ["--scenarios", "intruder:0-1,track:0-1", "--agents", "3", "--steps", "6"]
    args += ["--workers", "1", "--crates", str(crates.root / "campaign"), "--worst", "4"]
    res = CliRunner().invoke(main, args, catch_exceptions=False)
    assert res.exit_code == 0, res.output
    rows = {r["scenario"]: r for r in results.read_rows(out)}
    assert sorted(rows) == ["intruder:0", "intruder:1", "track:0", "track:1"]
    for name, r in rows.items():
        assert r["status"] == "ok" and r["steps"] == 6, (name, r["error"])
        assert r["active_agents_min"] == 3 and r["refused_joins"] == 0
        log = SimLog.load(out / results.LOGS / r["flight_id"])
        assert r["min_separation_m"] == world_figures(log, log.spec())["min_separation_m"]
        sc = log.spec().scenario
        assert sc.generator.name == name
        assert bool(sc.trajectories) == name.startswith("track")
        assert any(c.moving for c in sc.obstacles) == name.startswith("intruder")
