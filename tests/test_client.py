"""The Python client (the package codegen.runtime.client, vendored into crates as
python/cnmpc_client/) and codegen.runtime.serve."""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time

import numpy as np
import psutil
import pytest

pytest.register_assert_rewrite("conftest_server")
from conftest_server import (  # noqa: E402
    HOST,
    build_formation,
    call,
    cold,
    free_port,
    hover_inputs,
    hover_state,
    obstacle_parameter,
    one_shot,
    parameter,
)

from codegen.backend.manifest import Manifest  # noqa: E402
from codegen.backend.render import CLIENT_PACKAGE, client_files  # noqa: E402
from codegen.runtime import client as C  # noqa: E402
from codegen.spec.layout import Layout  # noqa: E402

pytest_plugins = ["conftest_server"]

TOKEN = "tok-123"
#: n_p of the 4-agent formation crate (x0 | u_prev | x_ref | 1 obstacle | disturbance |
#: obstacle_velocity | inactive).
NP4 = Layout(4, 30, 1).n_p


@pytest.fixture
def solver(crate4):
    """A started server and its client (persistent connection)."""
    with C.Solver.start(crate4) as s:
        yield s


def scene(layout):
    """x0, u_prev, x_ref (positions) and one obstacle row of a non-trivial problem."""
    x0 = hover_state(layout)
    x0[:, 3] = 0.3  # moving along x
    u_prev = hover_inputs(layout)
    u_prev[:, 1] = 0.01
    ref = x0[:, :3] + [2.0, 0.1, 0.0]
    return x0, u_prev, ref, [(1.0, 0.0, 1.0, 0.8, 10.0)]


def expand(ref3):
    ref = np.zeros((ref3.shape[0], 8))
    ref[:, :3] = ref3
    return ref


# -- typed API --------------------------------------------------------------------------------
def test_pack_parameter_matches_layout(solver, layout4):
    rng = np.random.default_rng(0)
    x0, u_prev, x_ref = rng.normal(size=(4, 8)), rng.normal(size=(4, 3)), rng.normal(size=(4, 8))
    obs = [[1.0, 2.0, 3.0, 0.5, 4.0]]
    p = solver.pack_parameter(x0, u_prev, x_ref, obs)
    assert isinstance(p, np.ndarray)
    np.testing.assert_array_equal(p, layout4.pack_p(x0, u_prev, x_ref, obs))
    # Nested lists give the same p; positions-only references are zero-padded; no obstacles.
    np.testing.assert_array_equal(
        solver.pack_parameter(x0.tolist(), u_prev.tolist(), x_ref[:, :3].tolist(), []),
        layout4.pack_p(x0, u_prev, expand(x_ref[:, :3]), None),
    )
    np.testing.assert_array_equal(
        solver.pack_parameter(x0, u_prev, x_ref), layout4.pack_p(x0, u_prev, x_ref)
    )


def test_typed_solve_matches_solve_raw(solver, layout4, manifest4):
    x0, u_prev, ref3, obs = scene(layout4)
    guess = np.asarray(cold(manifest4))
    typed = solver.solve(
        x0=x0, u_prev=u_prev, x_ref=ref3, obstacles=obs, initial_guess=guess.reshape(30, 4, 3)
    )
    raw = solver.solve_raw(layout4.pack_p(x0, u_prev, expand(ref3), obs), initial_guess=guess)
    assert typed.initial_guess_source == raw.initial_guess_source == "client"
    np.testing.assert_array_equal(typed.solution, raw.solution)
    assert typed.num_inner_iterations == raw.num_inner_iterations > 0
    # The obstacle matters: without it the solution differs.
    free = solver.solve(x0, u_prev, ref3, None, initial_guess=guess)
    assert not np.array_equal(free.solution, typed.solution)


def test_solution_fields(solver, layout4):
    x0, u_prev, ref3, obs = scene(layout4)
    sol = solver.solve(x0, u_prev, ref3, obs, cold_start=True)
    assert sol.initial_guess_source == "cold"
    assert sol.solution.shape == (layout4.n_z,)
    assert sol.lagrange_multipliers.shape == (layout4.n_f,)
    assert sol.u0.shape == (4, 3) and sol.inputs.shape == (30, 4, 3)
    np.testing.assert_array_equal(sol.u0, sol.solution[:12].reshape(4, 3))
    np.testing.assert_array_equal(sol.inputs, layout4.z_to_inputs(sol.solution))
    assert set(sol.violations) == {"obstacle", "separation", "rate"}
    assert sol.round_trip_ms >= sol.solve_time_ms > 0
    assert sol.converged == (sol.exit_status == "Converged")
    assert sol.f_inf_norm is not None and sol.cost is not None
    assert "solution=" not in repr(sol)  # big arrays stay out of the repr
    warm = solver.solve(x0, u_prev, ref3, obs)
    assert warm.initial_guess_source == "warm"
    assert solver.ping() > 0


BAD_TYPED = [
    (dict(x0=np.zeros((4, 7))), ["x0", "(4, 8)", "(4, 7)"]),
    (dict(x0=np.zeros(8)), ["x0", "(4, 8)", "(8,)"]),
    (dict(u_prev=np.zeros((4, 8))), ["u_prev", "(4, 3)", "(4, 8)"]),
    (dict(x_ref=np.zeros((4, 5))), ["x_ref", "(4, 8) or (4, 3)", "(4, 5)"]),
    (dict(obstacles=np.zeros((2, 5))), ["obstacles", "2 rows", "room for 1"]),
    (dict(obstacles=[[1, 2, 3, 4]]), ["obstacles", "rows of 5", "(1, 4)"]),
    (dict(obstacles=[[1, 2, 3, -0.5, 4]]), ["obstacles[0]", "radius"]),
    (dict(x0=[[0.0] * 8] * 3 + [[0.0] * 7]), ["x0", "ragged"]),
    (dict(x0=[["a"] * 8] * 4), ["x0", "expected numbers", "str"]),
    (dict(x0=np.array([["a"] * 8] * 4)), ["x0", "dtype"]),
    (dict(u_prev=[[True, 0, 0]] * 4), ["u_prev", "bool"]),
    (dict(x0=np.where(np.eye(4, 8, 1) > 0, np.nan, 0.0)), ["x0[0, 1]", "nan", "finite"]),
    (dict(u_prev=[[9.8, 0, 0]] * 3 + [[float("inf"), 0, 0]]), ["u_prev[3, 0]", "inf"]),
    (dict(x_ref=[[0, float("nan"), 1]] * 4), ["x_ref[0, 1]", "finite"]),
    (dict(obstacles=[[1, 2, float("-inf"), 1, 1]]), ["obstacles[0, 2]", "finite"]),
    (dict(initial_guess=np.zeros(5)), ["initial_guess", "(30, 4, 3) or (360,)", "(5,)"]),
    (dict(initial_guess=np.where(np.arange(360) == 17, np.nan, 9.8)), ["initial_guess[17]"]),
    (dict(initial_guess=np.full(360, 9.8), cold_start=True), ["cold_start", "initial_guess"]),
    (dict(initial_penalty=0.0), ["initial_penalty", "> 0"]),
    (dict(initial_penalty=float("nan")), ["initial_penalty"]),
    (dict(initial_lagrange_multipliers=[0.0] * 3), ["initial_lagrange_multipliers", "(780,)"]),
    (
        dict(initial_lagrange_multipliers=[float("nan")] * 780),
        ["initial_lagrange_multipliers[0]", "finite"],
    ),
]


@pytest.mark.parametrize("bad,fragments", BAD_TYPED, ids=[str(i) for i in range(len(BAD_TYPED))])
def test_typed_input_errors(manifest4, layout4, bad, fragments):
    """Refused before anything is sent: the client points at a dead port and still gets the
    ValueError, not a connection error."""
    s = C.Solver.connect(HOST, free_port(), compat=True, manifest=manifest4)
    x0, u_prev, ref3, obs = scene(layout4)
    args = dict(x0=x0, u_prev=u_prev, x_ref=ref3, obstacles=obs) | bad
    with pytest.raises(ValueError) as exc:
        s.solve(**args)
    for f in fragments:
        assert f in str(exc.value), (f, str(exc.value))
    with pytest.raises(C.SolverConnectionError):  # the same call with good inputs is sent
        s.solve(x0=x0, u_prev=u_prev, x_ref=ref3, obstacles=obs)


@pytest.mark.parametrize(
    "p,fragments",
    [
        (np.zeros(NP4 - 1), ["p", f"({NP4},)", f"({NP4 - 1},)"]),
        (np.zeros((9, 9)), ["p", f"({NP4},)", "(9, 9)"]),
        ([0.0] * 3 + [float("nan")] + [0.0] * (NP4 - 4), ["p[3]", "nan"]),
        ("abc", ["p", "expected numbers"]),
    ],
)
def test_raw_input_errors(manifest4, p, fragments):
    s = C.Solver.connect(HOST, free_port(), compat=True, manifest=manifest4)
    with pytest.raises(ValueError) as exc:
        s.solve_raw(p)
    for f in fragments:
        assert f in str(exc.value)


def test_server_errors_raise_solver_error(server, layout4):
    with C.Solver.connect(*server.addr) as s:  # no manifest: lengths are the server's job
        p = parameter(layout4)
        for kwargs, code, text in [
            (dict(p=p[:5]), 3003, f"provided 5, expected {NP4}"),
            (dict(p=p, initial_guess=[9.8] * 7), 1600, "initial_guess"),
            (dict(p=p, initial_lagrange_multipliers=[0.0]), 1700, "multipliers"),
            (dict(p=[1e300] + p[1:]), 2000, "failed"),
        ]:
            with pytest.raises(C.SolverError) as exc:
                s.solve_raw(**kwargs)
            assert exc.value.code == code and text in exc.value.message
            assert f"[{code}]" in str(exc.value)
        sol = s.solve_raw(p)  # the connection survives errors
        assert sol.u0 is None and sol.inputs is None  # no dimensions known
        with pytest.raises(RuntimeError, match="solve_raw"):
            s.solve(hover_state(layout4), hover_inputs(layout4), hover_state(layout4))


# -- lifetime ---------------------------------------------------------------------------------
def children_named(name: str) -> list[psutil.Process]:
    return [
        c
        for c in psutil.Process().children(recursive=True)
        if c.is_running() and c.status() != psutil.STATUS_ZOMBIE and name in c.name()
    ]


def test_start_stop_leaves_no_process(crate4):
    with C.Solver.start(crate4) as s:
        pid = s.transport.process.pid
        assert psutil.pid_exists(pid) and s.ping() > 0
    assert s.transport.process.returncode == 0  # stopped by the Kill request
    assert not psutil.pid_exists(pid)
    s.close()  # idempotent
    with pytest.raises(C.SolverConnectionError, match="closed"):
        s.ping()
    # An exception inside the block stops it too.
    with pytest.raises(KeyError), C.Solver.start(crate4) as s2:
        pid2 = s2.transport.process.pid
        raise KeyError("boom")
    assert not psutil.pid_exists(pid2)
    # A forgotten Solver is stopped when it is garbage-collected.
    s3 = C.Solver.start(crate4)
    proc = s3.transport.process
    del s3
    gc.collect()
    assert proc.poll() is not None


def test_kill_stops_a_started_server(crate4):
    s = C.Solver.start(crate4)
    s.kill()
    assert s.transport.process.returncode == 0
    with pytest.raises(C.SolverConnectionError, match="cannot connect"):
        s.ping()
    s.close()


def test_start_missing_build(tmp_path, crate4):
    with pytest.raises(FileNotFoundError, match="cnmpc-gen build"):
        C.Solver.start(tmp_path)
    shutil.copy(crate4 / "manifest.json", tmp_path / "manifest.json")
    with pytest.raises(FileNotFoundError) as exc:
        C.Solver.start(tmp_path)
    assert "server" in str(exc.value) and "cnmpc-gen build" in str(exc.value)


def fake_crate(tmp_path, crate4, script: str):
    """A crate whose server binary is a shell script."""
    man = json.loads((crate4 / "manifest.json").read_text())
    exe = tmp_path / "fake-server"
    exe.write_text("#!/bin/sh\n" + script + "\n")
    exe.chmod(0o755)
    man["server"]["binary"] = man["binaries"]["server"] = "fake-server"
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    return tmp_path


def test_start_failure_reports_stderr(tmp_path, crate4):
    crate = fake_crate(tmp_path, crate4, 'echo "error: cannot listen: no way" >&2; exit 3')
    with pytest.raises(C.ServerStartError) as exc:
        C.Solver.start(crate)
    assert "status 3" in str(exc.value) and "cannot listen: no way" in str(exc.value)


def test_start_timeout_is_bounded_and_cleans_up(tmp_path, crate4):
    crate = fake_crate(tmp_path, crate4, 'echo "still thinking" >&2; exec sleep 60')
    t0 = time.monotonic()
    with pytest.raises(C.ServerStartError) as exc:
        C.Solver.start(crate, startup_timeout=0.5)
    assert time.monotonic() - t0 < 4
    assert "in time" in str(exc.value) and "still thinking" in str(exc.value)
    assert children_named("sleep") == []


def test_start_ready_but_not_answering(tmp_path, crate4):
    port = free_port()
    crate = fake_crate(
        tmp_path, crate4, f'echo "cnmpc-gen server x listening on 127.0.0.1:{port}"; exec sleep 60'
    )
    with pytest.raises(C.ServerStartError, match="did not answer Ping"):
        C.Solver.start(crate, startup_timeout=0.5)
    assert children_named("sleep") == []


def test_start_with_port_and_token(crate4):
    port = free_port()
    with C.Solver.start(crate4, port=port, token=TOKEN) as s:
        assert s.transport.port == port
        assert TOKEN not in " ".join(psutil.Process(s.transport.process.pid).cmdline())
        assert call((HOST, port), {"Ping": 1})["code"] == 4001
        assert s.ping() > 0
        x0 = hover_state(s.dims)
        assert s.solve(x0, hover_inputs(s.dims), x0).converged


def test_connect_to_a_dead_port():
    port = free_port()
    with pytest.raises(C.SolverConnectionError) as exc:
        C.Solver.connect(HOST, port, timeout=2)
    assert f"127.0.0.1:{port}" in str(exc.value) and "cannot connect" in str(exc.value)
    lazy = C.Solver.connect(HOST, port, compat=True)  # one-shot: connects per call
    with pytest.raises(C.SolverConnectionError, match="cannot connect"):
        lazy.ping()


# -- transports -------------------------------------------------------------------------------
def test_compat_mode_gives_the_same_solution(server, crate4, manifest4):
    p = obstacle_parameter(manifest4.layout)
    guess = cold(manifest4)
    with (
        C.Solver.connect(*server.addr, crate_dir=crate4) as persistent,
        C.Solver.connect(*server.addr, compat=True, crate_dir=crate4) as oneshot,
    ):
        a = persistent.solve_raw(p, initial_guess=guess)
        b = oneshot.solve_raw(p, initial_guess=guess)
        np.testing.assert_array_equal(a.solution, b.solution)
        assert oneshot.ping() > 0
        oneshot.kill()
    assert server.wait(5) == 0


def test_reconnects_after_the_server_drops_an_idle_connection(crate4):
    with C.Solver.start(crate4, server_args=["--read-timeout-ms", "200"]) as s:
        x0 = hover_state(s.dims)
        first = s.solve(x0, hover_inputs(s.dims), x0)
        for _ in range(2):
            time.sleep(0.45)  # the server closes the idle connection meanwhile
            again = s.solve(x0, hover_inputs(s.dims), x0)
            assert again.initial_guess_source == "warm"
        np.testing.assert_array_equal(first.solution, again.solution)
        time.sleep(0.45)
    assert s.transport.process.returncode == 0  # close()'s Kill went over a new connection


class FakeServer:
    """Scripted TCP peer: handlers[k] serves the k-th connection (the last one repeats)."""

    def __init__(self, *handlers):
        self.handlers = handlers
        self.listener = socket.create_server((HOST, 0))
        self.port = self.listener.getsockname()[1]
        self.stop = threading.Event()
        self.accepted = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self):
        while not self.stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            h = self.handlers[min(self.accepted, len(self.handlers) - 1)]
            self.accepted += 1
            threading.Thread(target=self._serve, args=(h, conn), daemon=True).start()

    def _serve(self, handler, conn):
        with conn:
            conn.settimeout(10)
            with contextlib.suppress(OSError):
                handler(self, conn)

    def requests(self, conn):
        """Yields the JSON requests of a connection (compact JSON, no separators)."""
        buf, dec = "", json.JSONDecoder()
        while True:
            data = conn.recv(65536)
            if not data:
                return
            buf += data.decode()
            while buf.strip():
                try:
                    obj, end = dec.raw_decode(buf.lstrip())
                except ValueError:
                    break
                buf = buf.lstrip()[end:]
                yield obj

    def close(self):
        self.stop.set()
        self.listener.close()


def silent(fake, conn):
    while not fake.stop.wait(0.05):
        pass


def pong(fake, conn):
    for req in fake.requests(conn):
        conn.sendall(json.dumps({"Pong": req["Ping"]}).encode() + b"\n")


def test_timeout_then_transparent_reconnect():
    fake = FakeServer(silent, pong)
    try:
        s = C.Solver.connect(HOST, fake.port, timeout=0.3)
        t0 = time.monotonic()
        with pytest.raises(C.SolverTimeoutError, match="within 0.3 s"):
            s.ping()
        assert time.monotonic() - t0 < 2
        assert isinstance(C.SolverTimeoutError("x"), TimeoutError)
        assert s.ping() > 0  # a new connection, to the second handler
        assert fake.accepted == 2
    finally:
        fake.close()


def test_answer_size_limit_and_bad_answers():
    def endless(fake, conn):
        conn.recv(100)
        while not fake.stop.is_set():
            conn.sendall(b"x" * 65536)

    def partial(fake, conn):
        conn.recv(100)
        conn.sendall(b'{"Pong"')

    def garbage(fake, conn):
        conn.recv(100)
        conn.sendall(b"hello\n")

    for handler, cls, text in [
        (endless, C.SolverConnectionError, "max_response_bytes"),
        (partial, C.SolverConnectionError, "middle of an answer"),
        (garbage, C.SolverConnectionError, "invalid answer"),
    ]:
        fake = FakeServer(handler)
        try:
            s = C.Solver.connect(HOST, fake.port, timeout=5, max_response_bytes=100_000)
            t0 = time.monotonic()
            with pytest.raises(cls, match=text):
                s.ping()
            assert time.monotonic() - t0 < 3
        finally:
            fake.close()


def test_talks_to_an_open_server_in_compat_mode():
    """A plain OpEn server (one-shot, no extension fields) works with solve_raw."""
    open_answer = {
        "exit_status": "Converged",
        "num_outer_iterations": 2,
        "num_inner_iterations": 7,
        "last_problem_norm_fpr": 1e-6,
        "delta_y_norm_over_c": 0.0,
        "f2_norm": 0.0,
        "solve_time_ms": 1.2,
        "penalty": 10.0,
        "solution": [0.1, 0.2],
        "lagrange_multipliers": [],
        "cost": 0.5,
    }
    seen = []

    def open_like(fake, conn):
        data = b""
        while chunk := conn.recv(65536):  # OpEn reads to EOF
            data += chunk
        seen.append(json.loads(data))
        conn.sendall(json.dumps(open_answer, indent=2).encode())  # no newline at the end

    fake = FakeServer(open_like)
    try:
        s = C.Solver.connect(HOST, fake.port, compat=True)
        sol = s.solve_raw([1.0, 10.0], initial_penalty=5.0)
        assert seen[-1] == {"Run": {"parameter": [1.0, 10.0], "initial_penalty": 5.0}}
        assert sol.converged and list(sol.solution) == [0.1, 0.2]
        assert sol.violations is None and sol.initial_guess_source is None
        assert sol.f_inf_norm is None
    finally:
        fake.close()


# -- the transport seam -----------------------------------------------------------------------
OPEN_ANSWER = {
    "exit_status": "Converged",
    "num_outer_iterations": 2,
    "num_inner_iterations": 7,
    "last_problem_norm_fpr": 1e-6,
    "delta_y_norm_over_c": 0.0,
    "f2_norm": 0.0,
    "solve_time_ms": 1.2,
    "penalty": 10.0,
    "solution": [0.1, 0.2],
    "lagrange_multipliers": [],
    "cost": 0.5,
}


class Recorder:
    """A test double of the Transport protocol: records requests, answers from a script."""

    name = "recorder"

    def __init__(self, *answers):
        self.answers, self.seen, self.closed = list(answers), [], 0

    def request(self, request, timeout=None, expect_answer=True):
        self.seen.append((request, timeout, expect_answer))
        answer = self.answers.pop(0)
        return answer(request) if callable(answer) else answer

    def close(self):
        self.closed += 1


def test_a_custom_transport_plugs_into_solver():
    t = Recorder(lambda r: {"Pong": r["Ping"]}, OPEN_ANSWER, {}, {"Pong": 999})
    with C.Solver(t) as s:
        assert s.ping(timeout=0.5) >= 0
        sol = s.solve_raw([1.0, 10.0], initial_guess=[9.8, 0.0], initial_penalty=5.0)
        s.kill()
        with pytest.raises(C.SolverConnectionError, match="unexpected answer to Ping"):
            s.ping()  # answered with the Pong of another number
    assert t.closed == 1
    assert t.seen[0] == ({"Ping": 1}, 0.5, True)
    assert t.seen[1] == (
        {"Run": {"parameter": [1.0, 10.0], "initial_guess": [9.8, 0.0], "initial_penalty": 5.0}},
        None,
        True,
    )
    assert t.seen[2] == ({"Kill": 2}, None, False)
    assert isinstance(sol, C.Solution) and sol.converged and sol.num_inner_iterations == 7
    assert list(sol.solution) == [0.1, 0.2] and sol.u0 is None and sol.f_inf_norm is None
    assert "recorder" in repr(s) or "Recorder" in repr(s)


def test_custom_transport_with_manifest_checks_before_sending(manifest4, layout4):
    t = Recorder()
    s = C.Solver(t, manifest=manifest4)
    with pytest.raises(ValueError, match=rf"p: expected shape \({NP4},\)"):
        s.solve_raw([0.0] * (NP4 - 1))
    assert t.seen == []  # refused before the transport saw anything
    bad = Recorder(dict(OPEN_ANSWER))  # two values in solution, the build has 360
    with pytest.raises(C.SolverConnectionError, match="360"):
        C.Solver(bad, manifest=manifest4).solve_raw(parameter(layout4))
    missing = {k: v for k, v in OPEN_ANSWER.items() if k != "penalty"}
    with pytest.raises(C.SolverConnectionError, match="missing"):
        C.Solver(Recorder(missing)).solve_raw([1.0])
    with pytest.raises(C.SolverConnectionError, match="invalid answer"):
        C.Solver(Recorder([1, 2])).ping()


def test_run_answer_record_gives_back_the_answer():
    """The answer record keeps OpEn's members and the extensions that have a value, in the
    crate's order; the Solver's Solution carries every field of it."""
    rec = C.RunAnswer.from_dict({**OPEN_ANSWER, "unknown": 1, "cost": 2.5})
    assert rec.to_dict() == {**OPEN_ANSWER, "cost": 2.5}
    names = [f.name for f in dataclasses.fields(C.RunAnswer)]
    assert list(rec.to_dict()) == [k for k in names if k in rec.to_dict()]
    assert rec.f_inf_norm is None and rec.num_unreachable is None
    assert rec.num_violated is None and rec.max_depth is None  # a plain OpEn server's answer
    at = names.index("num_unreachable")
    assert names[at + 1 : at + 3] == ["num_violated", "max_depth"]  # the crate's order
    infeasible = C.RunAnswer.from_dict(
        {**OPEN_ANSWER, "exit_status": C.INFEASIBLE, "num_violated": 3, "max_depth": 0.04}
    )
    assert (infeasible.num_violated, infeasible.max_depth) == (3, 0.04)
    assert C.is_usable(infeasible.exit_status) and C.INFEASIBLE in C.USABLE_STATUSES
    assert C.EXIT_STATUSES.index(C.INFEASIBLE) == 5  # its code
    assert set(names) < {f.name for f in dataclasses.fields(C.Solution)}
    with pytest.raises(C.SolverConnectionError, match=r"missing \['penalty'\]"):
        C.RunAnswer.from_dict({k: v for k, v in OPEN_ANSWER.items() if k != "penalty"})


def test_sizes_come_from_the_manifest_layout():
    """Values per state, input, obstacle row and disturbance are read from the block shapes of
    the manifest's layout (not assumed): a manifest stating other shapes changes them."""
    lay = Layout(4, 30, 1)
    data = {"agents": 4, "horizon": 30, "obstacle_capacity": 1, "layout": lay.as_dict()}
    data.update(n_z=lay.n_z, n_p=lay.n_p, n_f=lay.n_f)
    d = C.Dimensions.from_manifest(data)
    assert (d.nx, d.nu, d.no, d.nd) == (8, 3, 5, 3)
    for block in data["layout"]["p"]:
        block["shape"][-1] += {"x0": 1, "u_prev": 1, "obstacles": 2, "disturbance": 3}.get(
            block["name"], 0
        )
    other = C.Dimensions.from_manifest(data)
    assert (other.nx, other.nu, other.no, other.nd) == (9, 4, 7, 6)
    s = C.Solver(Recorder(), manifest=data)
    with pytest.raises(ValueError, match=r"obstacles: expected rows of 7 values"):
        s.pack_parameter(np.zeros((4, 9)), np.zeros((4, 4)), np.zeros((4, 9)), [[0.0] * 5])
    with pytest.raises(ValueError, match=r"x0: expected shape \(4, 9\)"):
        s.pack_parameter(np.zeros((4, 8)), np.zeros((4, 4)), np.zeros((4, 9)))
    # a build without the disturbance block
    data["layout"]["p"] = [b for b in data["layout"]["p"] if b["name"] != "disturbance"]
    assert C.Dimensions.from_manifest(data).nd is None


@pytest.mark.parametrize("kind", ["Ping", "Run", "Kill"])
def test_error_answers_become_solver_error_in_one_place(kind):
    """Transports return an Error answer as a dict; the Solver raises SolverError for it, for
    every request kind."""
    err = {"type": "Error", "code": 4001, "message": "unauthorized"}
    s = C.Solver(Recorder(err))
    call_ = {"Ping": s.ping, "Run": lambda: s.solve_raw([1.0]), "Kill": s.kill}[kind]
    with pytest.raises(C.SolverError) as exc:
        call_()
    assert exc.value.code == 4001 and exc.value.message == "unauthorized"


def test_tcp_transport_returns_error_answers_as_dicts():
    def refuse(fake, conn):
        for _ in fake.requests(conn):
            conn.sendall(b'{"type":"Error","code":3003,"message":"wrong length"}\n')

    fake = FakeServer(refuse)
    try:
        for kind in (C.TcpTransport, C.OneShotTcpTransport):
            t = kind(HOST, fake.port, timeout=5)
            answer = t.request({"Run": {"parameter": [1.0]}})
            assert answer == {"type": "Error", "code": 3003, "message": "wrong length"}
            with C.Solver(t) as s, pytest.raises(C.SolverError, match=r"\[3003\] wrong length"):
                s.solve_raw([1.0])
            with pytest.raises(C.SolverConnectionError, match="closed"):
                t.request({"Ping": 1})
    finally:
        fake.close()


# -- vendored copy ----------------------------------------------------------------------------
def test_crate_carries_the_client(crate4):
    """python/cnmpc_client/ is a byte copy of every module of the client package."""
    vendored = crate4 / "python" / CLIENT_PACKAGE
    ours = client_files()
    assert "__init__.py" in {p.name for p in ours}
    assert sorted(p.name for p in vendored.glob("*.py")) == [p.name for p in ours]
    for p in ours:
        assert (vendored / p.name).read_bytes() == p.read_bytes(), p.name


VENDORED_SCRIPT = r"""
import json, sys
sys.modules["numpy"] = None  # importing numpy now fails: the client must do without
sys.path.insert(0, sys.argv[1])  # the crate's python/ folder
import cnmpc_client as m
assert m.arrays.np is None and "codegen" not in sys.modules
with m.Solver.start() as s:  # crate_dir: the crate the file was vendored into
    na = s.dims.agents
    x0 = [[0.0, 0.5 * (i - (na - 1) / 2), 1.0, 0.3, 0, 0, 0, 0] for i in range(na)]
    sol = s.solve(x0, [[9.82, 0.01, 0]] * na, [[2.0, r[1] + 0.1, 1.0] for r in x0],
                  [(1.0, 0.0, 1.0, 0.8, 10.0)], cold_start=True,
                  obstacle_velocity=[(0.0, 0.0)], inactive=[False] * na)  # zeros: today's p
    assert type(sol.solution) is list and type(sol.u0[0]) is list
    print(json.dumps({"z": sol.solution, "u0": sol.u0, "inputs_shape":
                      [len(sol.inputs), len(sol.inputs[0]), len(sol.inputs[0][0])]}))
assert "codegen" not in sys.modules  # the vendored copy stands alone
"""


def test_vendored_client_runs_without_numpy(crate4, layout4):
    out = subprocess.run(
        [sys.executable, "-c", VENDORED_SCRIPT, str(crate4 / "python")],
        capture_output=True,
        text=True,
        timeout=60,
        cwd="/",
    )
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["inputs_shape"] == [30, 4, 3]
    with C.Solver.start(crate4) as s:
        x0, u_prev, ref3, obs = scene(layout4)
        ref = s.solve(x0, u_prev, ref3, obs, cold_start=True)
    assert got["z"] == ref.solution.tolist()
    assert got["u0"] == ref.u0.tolist()


# -- serve ------------------------------------------------------------------------------------
SERVE_SCRIPT = (
    "import sys; from codegen.runtime.client import server_command; "
    "from codegen.runtime.serve import serve; "
    "sys.exit(serve(*server_command(sys.argv[1], '127.0.0.1', 0, sys.argv[2] or None, "
    "sys.argv[3:])))"
)


def start_serve(crate, token="", *args):
    proc = subprocess.Popen(
        [sys.executable, "-c", SERVE_SCRIPT, str(crate), token, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    assert "listening on" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc, (HOST, int(line.rsplit(":", 1)[1]))


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_serve_forwards_signals(crate4, sig):
    proc, addr = start_serve(crate4, TOKEN)
    try:
        assert call(addr, {"Ping": 1, "token": TOKEN}) == {"Pong": 1}
        assert call(addr, {"Ping": 1})["code"] == 4001
        children = psutil.Process(proc.pid).children()
        assert len(children) == 1
        assert TOKEN not in " ".join(children[0].cmdline())
        proc.send_signal(sig)
        assert proc.wait(10) == 0
        assert not children[0].is_running() or children[0].status() == psutil.STATUS_ZOMBIE
        with pytest.raises(OSError):
            one_shot(addr, b'{"Ping": 1}', timeout=2)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_serve_returns_the_exit_status(crate4, tmp_path):
    proc, addr = start_serve(crate4)
    assert one_shot(addr, b'{"Kill": 1}') == b'{"Killed":1}\n'
    assert proc.wait(10) == 0
    bad = subprocess.run(
        [sys.executable, "-c", SERVE_SCRIPT, str(crate4), "", "--bogus"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert bad.returncode == 2 and "--bogus" in bad.stderr
    with pytest.raises(FileNotFoundError, match="cnmpc-gen build"):
        C.server_command(tmp_path)


# -- figures ----------------------------------------------------------------------------------
def overhead(s, p, n: int) -> list[float]:
    out = []
    for _ in range(n):
        sol = s.solve_raw(p)
        out.append(sol.round_trip_ms - sol.solve_time_ms)
    return out


def summary(xs: list[float]) -> str:
    xs = sorted(xs)
    p99 = xs[min(len(xs) - 1, int(0.99 * len(xs)))]
    return f"median {statistics.median(xs) * 1e3:6.0f} us, p99 {p99 * 1e3:6.0f} us"


@pytest.mark.parametrize("agents", [4, pytest.param(9, marks=pytest.mark.slow)])
def test_round_trip_overhead_figures(crates_root, agents):
    """Prints client wall time minus server solve time (not a timed assertion)."""
    crate = build_formation(crates_root, agents)
    with (
        C.Solver.start(crate) as s,
        C.Solver.connect(s.transport.host, s.transport.port, compat=True, crate_dir=crate) as one,
    ):
        p = parameter(Manifest.load(crate).layout)  # hovering at the reference: ~0.1 ms solve
        overhead(s, p, 200)
        persistent = overhead(s, p, 2000)
        oneshot = overhead(one, p, 500)
        pings = [s.ping() for _ in range(500)]
        size = len(json.dumps(one.transport.request({"Run": {"parameter": list(p)}})))
    print(
        f"\nNa = {agents} (answer {size / 1024:.1f} kB): persistent {summary(persistent)}; "
        f"one-shot {summary(oneshot)}; ping {summary(pings)}"
    )
    assert min(persistent) > 0 and min(oneshot) > 0
