"""Faults survived: a solver server that dies mid-flight.

The client's FallbackPlan / ResilientController fly the shifted previous plan while the
solver is lost and recover it (restart a server the client started, reconnect any other);
the simulator uses the same helper and marks those steps in the log. The crate tests kill
the real TCP server with SIGKILL during a flight; the unit tests use a fake transport.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from codegen.report.summary import format_table, summarize
from codegen.runtime import client as C
from codegen.runtime.client import Solver, SolverConnectionError
from codegen.sim.log import SimLog
from codegen.sim.loop import NO_ANSWER, effective_spec, simulate
from codegen.spec.layout import Layout
from codegen.verify import metrics

DETERMINISTIC = ("solver.max_time_ms=null",)
#: Safety thresholds of tests/test_sim.py (nominal radii; r_safety = 0.4 m).
MAX_SHORTFALL_M = 0.04
MAX_PENETRATION_M = 0.02


# --------------------------------------------------------------------------- unit: no server

NA, N = 2, 4  # agents, horizon of the fake solver
W = 3 * NA  # numbers per input


def _manifest() -> dict:
    lay = Layout(NA, N, 1)
    return {
        "agents": NA,
        "horizon": N,
        "obstacle_capacity": 1,
        "n_z": lay.n_z,
        "n_p": lay.n_p,
        "n_f": lay.n_f,
        "layout": lay.as_dict(),
    }


def _plan_of(call: int) -> list[float]:
    """The z the fake answers to Run number `call`: input j of agent i is (call, j, i)."""
    return [float(call * 100 + j * 10 + i) for j in range(N) for i in range(NA) for _ in range(3)]


class FlakyTransport:
    """Answers Run like a server; raises SolverConnectionError on the Run calls in `fail`,
    answers NaN on those in `nan`, and refuses `ping_failures` Pings in a row after a
    failure (a server that takes a while to come back)."""

    name = "flaky"

    def __init__(self, fail=(), nan=(), ping_failures=0, status=None):
        self.fail, self.nan, self.ping_failures = set(fail), set(nan), ping_failures
        self.status = dict(status or {})  # call -> exit status (default Converged)
        self.runs: list[dict] = []
        self.pings = 0
        self._refuse = 0

    def request(self, request, timeout=None, expect_answer=True):
        if "Ping" in request:
            self.pings += 1
            if self._refuse:
                self._refuse -= 1
                raise SolverConnectionError("fake: still down")
            return {"Pong": request["Ping"]}
        call = len(self.runs)
        self.runs.append(request["Run"])
        if call in self.fail:
            self._refuse = self.ping_failures
            raise SolverConnectionError(f"fake: run {call} lost")
        z = [float("nan")] * (N * W) if call in self.nan else _plan_of(call)
        return {
            "exit_status": self.status.get(call, "Converged"),
            "num_outer_iterations": 1,
            "num_inner_iterations": 1,
            "last_problem_norm_fpr": 0.0,
            "delta_y_norm_over_c": 0.0,
            "solve_time_ms": 0.1,
            "penalty": 1.0,
            "num_unreachable": 0,
            "num_violated": 2 if call in self.status else 0,
            "max_depth": 0.05 if call in self.status else 0.0,
            "solution": z,
            "lagrange_multipliers": [],
            "initial_guess_source": "client" if "initial_guess" in request["Run"] else "warm",
        }

    def close(self):
        pass


def _input(plan: list[float], j: int) -> np.ndarray:
    return np.asarray(plan[j * W : (j + 1) * W]).reshape(NA, 3)


def test_fallback_plan_shifts_and_runs_out():
    plan = C.FallbackPlan(N, NA, 3)
    with pytest.raises(C.FallbackExhaustedError, match="step 3: .*no plan to fall back on"):
        plan.fallback(3)
    z = _plan_of(7)
    plan.accept(z, step=10)
    for j in range(1, N):
        np.testing.assert_array_equal(plan.fallback(10 + j), _input(z, j))
        assert plan.remaining(10 + j) == N - j
    assert plan.fallback_steps == N - 1
    with pytest.raises(C.FallbackExhaustedError, match=r"step 14: .*step 10, 4 steps ago") as e:
        plan.fallback(10 + N, cause=ConnectionError("gone"))
    assert e.value.step == 14 and e.value.last_good_step == 10
    assert isinstance(e.value.__cause__, ConnectionError)
    # The guess for step 12: the plan from input 2 on, the last input repeated.
    np.testing.assert_array_equal(plan.guess(12), z[2 * W :] + z[-W:] * 2)
    assert plan.guess(10 + N) is None
    with pytest.raises(ValueError, match="expected 24 values"):
        plan.accept(z[:-1], step=11)


def test_controller_flies_the_plan_recovers_and_guesses():
    t = FlakyTransport(fail={3, 4}, ping_failures=1)  # calls 3 and 4 lost, 1 Ping refused
    ctl = C.ResilientController(Solver(t, manifest=_manifest()), recover_timeout=0.2)
    p = np.zeros(_manifest()["n_p"])
    steps = [ctl.solve_raw(p) for _ in range(7)]
    # Calls 0-2 answer (steps 0-2); call 3 (step 3) is lost and the first recovery Ping is
    # refused, a retry answers; call 4 (step 4, with the guess) is lost, recovered at once;
    # call 5 (step 5, guess again) answers.
    assert [s.recovered for s in steps] == [False, False, False, True, True, False, False]
    np.testing.assert_array_equal(steps[3].u0, _input(_plan_of(2), 1))
    np.testing.assert_array_equal(steps[4].u0, _input(_plan_of(2), 2))
    assert steps[3].solution is None and "run 3 lost" in steps[3].error
    assert steps[3].recovery == steps[4].recovery == "reconnected"
    z2 = _plan_of(2)
    assert t.runs[4]["initial_guess"] == z2[2 * W :] + z2[-W:] * 2  # shifted to step 4
    assert t.runs[5]["initial_guess"] == z2[3 * W :] + z2[-W:] * 3  # shifted to step 5
    assert "initial_guess" not in t.runs[6]  # the solver's own warm start again
    np.testing.assert_array_equal(steps[5].u0, _input(_plan_of(5), 0))
    assert ctl.plan.fallback_steps == 2 and ctl.recoveries == 2 and not ctl.lost


def test_controller_solves_in_the_problems_terms():
    """solve() sends the p that the solver packs from the same terms, at the step it is given."""
    t = FlakyTransport()
    sv = Solver(t, manifest=_manifest())
    ctl = C.ResilientController(sv)
    x0 = np.arange(NA * 8, dtype=float).reshape(NA, 8) / 10
    u_prev, x_ref = np.full((NA, 3), 0.5), x0[:, :3] + 1
    obs, d = [(1.0, 2.0, 0.0, 0.5, 3.0)], np.full((NA, 3), 0.25)
    step = ctl.solve(x0, u_prev, x_ref, obs, disturbance=d, step=5)
    assert step.step == 5 and not step.recovered
    p = sv.pack_parameter(x0, u_prev, x_ref, obs, d)
    assert t.runs[0]["parameter"] == list(p) and p.any()
    with pytest.raises(ValueError, match="x0"):
        ctl.solve(x0[:1], u_prev, x_ref)


def test_controller_non_finite_answer_flies_the_plan_without_recovery():
    t = FlakyTransport(nan={1})
    ctl = C.ResilientController(Solver(t, manifest=_manifest()))
    p = np.zeros(_manifest()["n_p"])
    steps = [ctl.solve_raw(p, step=k) for k in range(3)]
    assert [s.recovered for s in steps] == [False, True, False]
    assert steps[1].solution is not None and "non-finite" in steps[1].error
    np.testing.assert_array_equal(steps[1].u0, _input(_plan_of(0), 1))
    assert steps[1].recovery is None and t.pings == 0 and "initial_guess" not in t.runs[2]


def test_controller_applies_an_infeasible_plan_like_a_converged_one():
    """An Infeasible answer is usable: its plan is applied and becomes the fallback plan; its
    violation left reaches the step's Solution."""
    t = FlakyTransport(status={1: C.INFEASIBLE}, fail={2})
    ctl = C.ResilientController(Solver(t, manifest=_manifest()), recover_timeout=0.2)
    p = np.zeros(_manifest()["n_p"])
    steps = [ctl.solve_raw(p, step=k) for k in range(3)]
    assert [s.recovered for s in steps] == [False, False, True]
    sol = steps[1].solution
    assert sol is not None and sol.exit_status == "Infeasible" and sol.usable
    assert not sol.converged and (sol.num_violated, sol.max_depth) == (2, 0.05)
    np.testing.assert_array_equal(steps[1].u0, _input(_plan_of(1), 0))
    np.testing.assert_array_equal(steps[2].u0, _input(_plan_of(1), 1))  # its plan, shifted
    assert ctl.plan.last_good_step == 1


def test_controller_plan_runs_out_after_the_horizon():
    t = FlakyTransport(fail=set(range(2, 100)))  # every Run from call 2 on is lost
    ctl = C.ResilientController(Solver(t, manifest=_manifest()), recover_timeout=0.05)
    p = np.zeros(_manifest()["n_p"])
    for k in range(2 + N - 1):  # steps 0, 1 solved; 2 .. N on the fallback
        assert ctl.solve_raw(p, step=k).recovered == (k >= 2)
    with pytest.raises(
        C.FallbackExhaustedError, match=rf"step {N + 1}: .*last solution was at step 1"
    ) as e:
        ctl.solve_raw(p, step=N + 1)
    assert isinstance(e.value.__cause__, SolverConnectionError)


# --------------------------------------------------------------------------- a real TCP flight


@pytest.fixture(scope="module")
def formation(crates):
    spec, res = crates("formation.yaml", DETERMINISTIC)
    return effective_spec(spec), res.crate_dir


class Recorder:
    """Wraps a Solver's transport: every Run request and its answer (or None when lost)."""

    def __init__(self, sv: Solver):
        self.runs: list[tuple[dict, dict | None]] = []
        inner = sv.transport.request

        def request(req, timeout=None, expect_answer=True):
            try:
                ans = inner(req, timeout, expect_answer)
            except SolverConnectionError:
                if "Run" in req:
                    self.runs.append((req["Run"], None))
                raise
            if "Run" in req:
                self.runs.append((req["Run"], ans))
            return ans

        sv.transport.request = request

    def answered(self) -> list[tuple[dict, dict]]:
        return [(q, a) for q, a in self.runs if a is not None]


def _kill_after(sv: Solver, k_kill: int):
    """A progress callback that SIGKILLs the server once step k_kill - 1 is done, so that
    step k_kill is the first without an answer."""
    pids = []

    def progress(done, total, t, ms):
        if done == k_kill:
            proc = sv.transport.process
            pids.append(proc.pid)
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)

    return progress, pids


def _fly(spec, crate, k_kill, steps=None, launch_failures=0, monkeypatch=None):
    sv = Solver.start(crate)
    rec = Recorder(sv)
    if launch_failures:
        orig = C.ServerProcess.launch
        calls = []

        def launch(cls, *a, **kw):
            calls.append(1)
            if len(calls) <= launch_failures:
                raise C.ServerStartError(f"test: launch {len(calls)} refused")
            return orig(*a, **kw)

        monkeypatch.setattr(C.ServerProcess, "launch", classmethod(launch))
    progress, pids = _kill_after(sv, k_kill)
    try:
        log = simulate(spec, crate, sv, steps=steps, progress=progress)
        return log, rec, pids, sv.transport.process.pid
    finally:
        sv.close()


def _safe(log: SimLog, spec) -> None:
    pos = log.x[:, :, :3]
    assert np.all(np.isfinite(log.x))
    assert (
        metrics.separation_shortfall(pos, spec.separation.r_safety, spec.separation.half_height)
        <= MAX_SHORTFALL_M
    )
    assert metrics.obstacle_penetration(pos, log.obstacles) <= MAX_PENETRATION_M
    assert metrics.bounds_excess(log.u, spec.inputs.min, spec.inputs.max) <= 1e-9
    final = np.linalg.norm(pos[-1] - log.x_ref[-1, :, :3], axis=-1)
    assert final.max() < 0.5  # the flight got where it was going


def _plan(answer: dict, na: int) -> np.ndarray:
    return np.asarray(answer["solution"], float).reshape(-1, na, 3)


def test_server_killed_mid_flight_is_restarted(formation, tmp_path):
    spec, crate = formation
    na, k_kill = spec.agents, 30
    log, rec, pids, pid_after = _fly(spec, crate, k_kill)
    k_max = spec.scenario.num_steps(spec.horizon.ts)
    assert log.steps == k_max and pids and pid_after != pids[0]  # completed on a new server
    assert [k for k, r in enumerate(log.recovered) if r] == [k_kill]
    assert log.exit_status[k_kill] == NO_ANSWER
    assert log.solve_time_ms[k_kill] == 0.0 and np.isnan(log.f_inf[k_kill])
    answered = rec.answered()
    assert len(answered) == k_max - 1  # every step but k_kill answered
    # Step k_kill flew input 1 of the plan solved at step k_kill - 1.
    last_good = _plan(answered[k_kill - 1][1], na)
    np.testing.assert_array_equal(log.u[k_kill], last_good[1])
    # The first solve after the restart starts from the plan shifted to step k_kill + 1.
    q, a = answered[k_kill]
    want = np.concatenate([last_good[2:], np.repeat(last_good[-1:], 2, axis=0)]).ravel()
    np.testing.assert_array_equal(q["initial_guess"], want)
    assert a["initial_guess_source"] == "client"
    assert all("initial_guess" not in q for q, _ in answered[k_kill + 1 :])
    np.testing.assert_array_equal(log.u[k_kill + 1], _plan(a, na)[0])
    _safe(log, spec)
    summ = summarize(log, spec)
    assert summ["solver"]["recovered_steps"] == 1
    assert summ["solver"]["exit_status"][NO_ANSWER] == 1
    assert "1 steps flown on the fallback plan" in format_table(summ)
    assert np.isfinite(summ["solver"]["max_f_inf"])  # over the steps that were answered
    json.dumps(summ, allow_nan=False)
    # log.json stays strict JSON, round-trips `recovered`; a log without it loads as all False.
    path = log.save(tmp_path)
    json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-strict {c}"))
    assert SimLog.load(path).recovered == log.recovered
    old = log.to_dict()
    del old["recovered"]
    back = SimLog.from_dict(old)
    assert (
        back.recovered == [False] * k_max
        and summarize(back, spec)["solver"]["recovered_steps"] == 0
    )


def test_server_down_for_several_steps_flies_the_shifted_plan(formation, monkeypatch):
    spec, crate = formation
    na, k_kill = spec.agents, 40
    log, rec, _, _ = _fly(
        spec, crate, k_kill, steps=120, launch_failures=3, monkeypatch=monkeypatch
    )
    # Restart refused at steps 40, 41, 42; it works at step 43, which is solved.
    assert [k for k, r in enumerate(log.recovered) if r] == [40, 41, 42]
    assert log.steps == 120 and log.exit_status[43] != NO_ANSWER
    last_good = _plan(rec.answered()[k_kill - 1][1], na)
    for j in (1, 2, 3):
        np.testing.assert_array_equal(log.u[k_kill - 1 + j], last_good[j])
    pos = log.x[:, :, :3]
    assert (
        metrics.separation_shortfall(pos, spec.separation.r_safety, spec.separation.half_height)
        <= MAX_SHORTFALL_M
    )
    assert metrics.obstacle_penetration(pos, log.obstacles) <= MAX_PENETRATION_M
    assert summarize(log, spec)["solver"]["recovered_steps"] == 3


def test_plan_runs_out_when_the_server_cannot_restart(formation, monkeypatch):
    spec, crate = formation
    n, k_kill = spec.horizon.N, 20
    with pytest.raises(C.FallbackExhaustedError) as e:
        _fly(spec, crate, k_kill, steps=200, launch_failures=10**6, monkeypatch=monkeypatch)
    msg = str(e.value)
    # Steps 20 .. 48 fly inputs 1 .. 29 of the plan of step 19; step 49 has none left.
    assert e.value.step == k_kill - 1 + n and e.value.last_good_step == k_kill - 1
    assert f"step {k_kill - 1 + n}:" in msg and f"t = {(k_kill - 1 + n) * 0.05:.2f} s" in msg
    assert f"horizon N = {n}" in msg and "refused" in msg


def test_reconnect_to_a_server_started_elsewhere(formation):
    """Solver.connect: the server dies and comes back on the same port; reconnect retries
    with backoff until it answers; with nobody coming back it gives up in time, clearly."""
    _, crate = formation
    server = C.ServerProcess.launch(crate, "127.0.0.1", None, None, (), time.monotonic() + 10)
    port = server.port
    sv = Solver.connect("127.0.0.1", port, crate_dir=crate, timeout=2.0)
    try:
        sv.ping()
        os.kill(server.process.pid, signal.SIGKILL)
        server.wait(5)
        with pytest.raises(SolverConnectionError):
            sv.ping()
        back: list = []
        threading.Timer(
            0.3,
            lambda: back.append(
                C.ServerProcess.launch(crate, "127.0.0.1", port, None, (), time.monotonic() + 10)
            ),
        ).start()
        t0 = time.monotonic()
        assert sv.recover(timeout=5.0) == "reconnected"
        assert 0.25 < time.monotonic() - t0 < 5.0 and back
        back[0].stop()
        back[0].wait(5)
        t0 = time.monotonic()
        with pytest.raises(
            SolverConnectionError,
            match=r"did not answer Ping within 0.4 s "
            r"\(\d+ attempts\)",
        ):
            sv.reconnect(timeout=0.4)
        assert time.monotonic() - t0 < 2.0
        with pytest.raises(SolverConnectionError, match="not started by this client"):
            sv.restart()
    finally:
        sv.close()
        server.stop()
        for s in back:
            s.stop()
