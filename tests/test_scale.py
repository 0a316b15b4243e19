"""Size limits past the paper (100 and 200 agents, docs/performance.md "Past the paper"): the
request and answer limits derived from the layout, answers without multipliers, and the
report side (figures, logs) at many agents. Unit tier: no crate is built."""

from __future__ import annotations

import json
import socket
import threading

import numpy as np
import pytest

from codegen.backend.c_code import CSource
from codegen.backend.render import KERNEL_NAMES, view_model
from codegen.errors import ProblemFileError
from codegen.runtime import client as C
from codegen.sim.log import SimLog
from codegen.spec.layout import Layout
from codegen.spec.loader import load_problem

#: The longest text of an f64 (shortest round trip), as a client may send it.
LONGEST = "-1.2345678901234567e-308"


def numbers(n: int, sep: str = ", ") -> str:
    """A JSON array of n numbers of the longest text (built as text: cheap at 627,000)."""
    return "[" + sep.join([LONGEST] * n) + "]"


def manifest_of(lay: Layout) -> dict:
    return {
        "agents": lay.agents,
        "horizon": lay.horizon,
        "obstacle_capacity": lay.capacity,
        "layout": lay.as_dict(),
        "n_z": lay.n_z,
        "n_p": lay.n_p,
        "n_f": lay.n_f,
    }


def test_the_request_limit_by_size_takes_a_full_run_at_200_agents():
    """`server.max_request_bytes: null` leaves room for a Run with p, a guess and initial
    multipliers at full precision with json.dumps' separators (16.9 MB at 200 agents; the
    old fixed default, 1 MiB, took a Run with multipliers only up to about 40 agents)."""
    lay = Layout(200, 30, 1)
    assert (lay.n_z, lay.n_p, lay.n_f) == (18_000, 4_607, 627_000)
    run = (
        f'{{"Run": {{"parameter": {numbers(lay.n_p)}, "initial_guess": {numbers(lay.n_z)}, '
        f'"initial_lagrange_multipliers": {numbers(lay.n_f)}, "initial_penalty": 1e6, '
        f'"cold_start": false, "omit_multipliers": false}}, "token": "{"t" * 256}"}}'
    )
    limit = lay.max_request_bytes()
    assert len(run.encode()) <= limit < len(run.encode()) + 8192
    assert limit > 16 << 20 and limit % 1024 == 0
    assert lay.max_request_bytes(4096) == 4096  # a configured limit is kept
    small = Layout(4, 30, 1)
    assert small.max_request_bytes() == 1 << 20  # never below the old default
    assert Layout(2000, 30, 1).max_request_bytes() == 1 << 30  # the server's ceiling


def test_the_build_renders_and_records_the_limit_in_force():
    spec = load_problem("problems/formation.yaml", ["agents=200"])
    assert spec.server.max_request_bytes is None
    csrc = CSource({}, {k: k for k in KERNEL_NAMES})
    lay = Layout.from_spec(spec)
    assert view_model(spec, csrc, "0" * 64)["server"]["max_request_bytes"] == (
        lay.max_request_bytes()
    )
    fixed = load_problem("problems/formation.yaml", ["agents=200", "server.max_request_bytes=5000"])
    assert view_model(fixed, csrc, "0" * 64)["server"]["max_request_bytes"] == 5000
    # A limit the server would refuse at start is refused in the problem file.
    with pytest.raises(ProblemFileError, match="server.max_request_bytes"):
        load_problem("problems/formation.yaml", [f"server.max_request_bytes={(1 << 30) + 1}"])


def test_the_answer_limit_takes_the_largest_answer():
    """A Solver on a crate reads answers up to the crate's largest (every number at full
    precision): past 16 MiB from 201 agents."""
    for lay in (Layout(4, 30, 1), Layout(220, 30, 1)):
        answer = (
            f'{{"exit_status":"Converged","solution":{numbers(lay.n_z, ",")},'
            f'"lagrange_multipliers":{numbers(lay.n_f, ",")},"cost":{LONGEST}}}\n'
        )
        assert len(answer.encode()) <= C.answer_limit(manifest_of(lay))
    assert C.answer_limit(manifest_of(Layout(4, 30, 1))) == C.DEFAULT_MAX_RESPONSE_BYTES
    assert C.answer_limit(manifest_of(Layout(220, 30, 1))) > C.DEFAULT_MAX_RESPONSE_BYTES
    assert C.answer_limit(None) == C.DEFAULT_MAX_RESPONSE_BYTES


def test_connect_takes_the_answer_limit_of_its_manifest():
    lsock = socket.create_server(("127.0.0.1", 0))
    port = lsock.getsockname()[1]
    threading.Thread(target=lambda: lsock.accept(), daemon=True).start()
    man = manifest_of(Layout(220, 30, 1))
    try:
        s = C.Solver.connect("127.0.0.1", port, manifest=man)
        assert s.transport.max_response_bytes == C.answer_limit(man)
        s.close()
        s = C.Solver.connect("127.0.0.1", port, manifest=man, max_response_bytes=1000)
        assert s.transport.max_response_bytes == 1000
        s.close()
    finally:
        lsock.close()


class Recorder:
    """A Transport that records Run requests and answers them with a hovering plan."""

    name = "recorder"

    def __init__(self, lay: Layout):
        self.lay, self.runs = lay, []

    def request(self, request, timeout=None, expect_answer=True):
        if "Run" not in request:
            return {"Pong": request.get("Ping")}
        self.runs.append(request["Run"])
        omit = request["Run"].get("omit_multipliers")
        return {
            "exit_status": "Converged",
            "num_outer_iterations": 1,
            "num_inner_iterations": 3,
            "last_problem_norm_fpr": 0.0,
            "delta_y_norm_over_c": 0.0,
            "solve_time_ms": 1.0,
            "penalty": 10.0,
            "solution": [9.82, 0.0, 0.0] * (self.lay.n_z // 3),
            "lagrange_multipliers": [] if omit else [0.0] * self.lay.n_f,
        }

    def close(self):
        pass


def test_solve_can_leave_the_multipliers_out_of_the_answer():
    lay = Layout(2, 30, 1)
    t = Recorder(lay)
    s = C.Solver(t, manifest=manifest_of(lay))
    p = np.zeros(lay.n_p)
    assert len(s.solve_raw(p).lagrange_multipliers) == lay.n_f
    assert "omit_multipliers" not in t.runs[-1]  # OpEn's request unless asked
    assert len(s.solve_raw(p, multipliers=False).lagrange_multipliers) == 0
    assert t.runs[-1]["omit_multipliers"] is True
    ctl = C.ResilientController(s, multipliers=False)
    ctl.solve_raw(p)
    assert t.runs[-1]["omit_multipliers"] is True
    assert "omit_multipliers" in C.RUN_MEMBERS


def test_a_flight_asks_for_answers_without_multipliers():
    """The closed loop never reads the multipliers (the solver carries its own): its requests
    leave them out of the answers, NF numbers each (627,000 at 200 agents)."""
    from codegen.sim.loop import simulate

    spec = load_problem("problems/formation.yaml", ["agents=2"])
    lay = Layout.from_spec(spec)
    t = Recorder(lay)
    log = simulate(spec, None, C.Solver(t, manifest=manifest_of(lay)), steps=3)
    assert log.steps == 3 and len(t.runs) == 3
    assert all(r.get("omit_multipliers") is True for r in t.runs)


def fake_log(
    agents: int, steps: int, spacing: float, predictions: bool = False, obstacle: bool = True
) -> SimLog:
    spec = load_problem("problems/formation.yaml", [f"agents={agents}"])
    y = spacing * (np.arange(agents) - (agents - 1) / 2)
    x = np.zeros((steps + 1, agents, 8))
    x[:, :, 0] = np.linspace(0, 6, steps + 1)[:, None]
    x[:, :, 1] = y
    x[:, :, 2] = 1.0
    hover = np.tile([9.82, 0.0, 0.0], (agents, 1))
    preds = None
    if predictions:
        preds = np.repeat(x[1:, None, :, :3], spec.horizon.N, axis=1)
        preds[0] = np.nan  # a step without a plan
    return SimLog(
        t=np.arange(steps + 1) * 0.05,
        x=x,
        u=np.tile(hover, (steps, 1, 1)),
        x_ref=x[1:].copy(),
        u_prev0=hover,
        obstacles=np.array([[3.0, 40.0, 1.0, 0.8 if obstacle else 0.0, 10.0]]),
        solve_time_ms=np.ones(steps),
        roundtrip_ms=np.ones(steps),
        outer_iterations=np.ones(steps, int),
        inner_iterations=np.ones(steps, int),
        f_inf=np.full(steps, np.nan),
        exit_status=["Converged"] * steps,
        problem=spec.to_dict(),
        scenario=spec.to_dict()["scenario"],
        seed=0,
        transport="fake",
        predictions=preds,
    )


def test_distance_figure_draws_only_pairs_that_come_into_view(tmp_path, monkeypatch):
    """30 agents 1.5 m apart: the 29 neighbour pairs come below the axes' top (2 m), the other
    406 pairs (3 m and more apart) never would: only the 29 are drawn."""
    pytest.importorskip("matplotlib")
    from matplotlib.axes import Axes

    from codegen.report import plots

    log = fake_log(30, 20, spacing=1.5, obstacle=False)
    drawn = []
    real_plot = Axes.plot
    monkeypatch.setattr(Axes, "plot", lambda ax, *a, **k: drawn.append(a) or real_plot(ax, *a, **k))
    plots.plot_distances(log, log.spec(), tmp_path / "d.png")
    pair_lines = [a for a in drawn if len(a) == 2 and np.ndim(a[1]) == 1 and len(a[1]) == 21]
    assert len(pair_lines) == 29 + 1  # and the minimum over pairs


def test_figures_of_many_agents_name_no_agent_in_a_legend(tmp_path):
    pytest.importorskip("matplotlib")
    import warnings

    from codegen.report import plots

    log = fake_log(plots.LEGEND_AGENTS + 1, 10, spacing=0.7)
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="No artists with labels")
        paths = plots.plot_all(log, log.spec(), tmp_path)
    assert len(paths) == len(plots.FIGURES)
    assert plots._agent(0, plots.LEGEND_AGENTS) == "agent 0"
    assert plots._agent(0, plots.LEGEND_AGENTS + 1) is None


def test_log_with_predictions_round_trips_nan(tmp_path):
    log = fake_log(3, 4, spacing=0.7, predictions=True)
    text = json.dumps(log.to_dict(), allow_nan=False)  # strict JSON: NaN written as null
    assert "NaN" not in text
    back = SimLog.load(log.save(tmp_path))
    assert back.predictions is not None
    np.testing.assert_array_equal(back.predictions, log.predictions)  # NaN where NaN
    assert np.isnan(back.f_inf).all()


def test_solver_figure_draws_the_worst_depth_against_the_tolerance(tmp_path, monkeypatch):
    """The tolerance bounds the terms' depths, so the solver figure draws each step's
    max_depth under it when the log has them, and ||F||_inf (with its own label) when not."""
    from matplotlib.axes import Axes

    from codegen.report import plots

    log = fake_log(3, 6, spacing=0.7)
    labels: list[str] = []
    real = Axes.set_ylabel
    monkeypatch.setattr(
        Axes, "set_ylabel", lambda ax, s, *a, **k: labels.append(s) or real(ax, s, *a, **k)
    )
    log.max_depth = None
    plots.plot_solver(log, log.spec(), tmp_path / "f.png")
    assert labels[-1] == "||F(z)||_inf"
    drawn: list = []
    real_semilogy = Axes.semilogy
    monkeypatch.setattr(
        Axes, "semilogy", lambda ax, *a, **k: drawn.append(a) or real_semilogy(ax, *a, **k)
    )
    log.max_depth = np.array([0.0, np.nan, 0.002, 0.0, 0.0, 0.03])
    plots.plot_solver(log, log.spec(), tmp_path / "d.png")
    assert labels[-1] == "worst depth (m, rad)"
    np.testing.assert_array_equal(drawn[-1][1], [1e-12, 1e-12, 0.002, 1e-12, 1e-12, 0.03])
