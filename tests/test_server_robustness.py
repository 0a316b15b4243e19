"""Robustness of the generated server: fuzzing, limits, misbehaving clients, load, memory."""

from __future__ import annotations

import json
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

pytest.register_assert_rewrite("conftest_server")
from conftest_server import (  # noqa: E402
    Conn,
    ServerProcess,
    call,
    cold,
    encode,
    moving_parameter,
    one_shot,
    parameter,
    rss_bytes,
    run_request,
)

from codegen.runtime.client import Solver, SolverError  # noqa: E402

pytest_plugins = ["conftest_server"]

FUZZ = settings(
    max_examples=200,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
KNOWN_CODES = {1000, 1600, 1700, 2000, 3003}


@pytest.fixture(scope="module")
def shared_server(crate4, tmp_path_factory):
    """One server for the fuzzers (hypothesis runs many examples per test)."""
    s = ServerProcess(
        crate4, "--read-timeout-ms", "2000", log_dir=tmp_path_factory.mktemp("fuzzlog")
    )
    yield s
    s.stop()


def assert_answers_are_protocol(out: bytes) -> None:
    """Every answer line is a compact JSON object: an error with a known code, or a success."""
    if not out:
        return
    assert out.endswith(b"\n"), out[-200:]
    for line in out.split(b"\n")[:-1]:
        r = json.loads(line)
        assert isinstance(r, dict)
        if r.get("type") == "Error":
            assert r["code"] in KNOWN_CODES and isinstance(r["message"], str), r
        else:
            assert "Pong" in r or "solution" in r, r


def assert_alive(addr) -> None:
    assert one_shot(addr, b'{"Ping": 99}', timeout=10) == b'{"Pong":99}\n'


# -- fuzzing ----------------------------------------------------------------------------------
json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda inner: (
        st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=12), inner, max_size=6)
    ),
    max_leaves=40,
)
RUN_KEYS = st.sampled_from(
    [
        "parameter",
        "initial_guess",
        "initial_lagrange_multipliers",
        "initial_penalty",
        "cold_start",
        "token",
        "other",
    ]
)
requests = st.one_of(
    json_values,
    st.dictionaries(
        st.sampled_from(["Run", "Ping", "token", "Pong"]), json_values, min_size=1, max_size=3
    ),
    st.builds(lambda d: {"Run": d}, st.dictionaries(RUN_KEYS, json_values, max_size=5)),
)


def without_kill(value):
    """The fuzzers must not stop the server they test."""
    if isinstance(value, dict):
        value.pop("Kill", None)
    return value


@FUZZ
@given(request=requests)
def test_fuzz_json_requests(shared_server, request):
    out = one_shot(shared_server.addr, encode(without_kill(request)), timeout=10)
    assert out, "every JSON request gets an answer"
    assert_answers_are_protocol(out)


@FUZZ
@given(data=st.binary(max_size=3000))
def test_fuzz_random_bytes(shared_server, data):
    if b"Kill" in data:
        data = data.replace(b"Kill", b"Kilo")
    out = one_shot(shared_server.addr, data, timeout=10)
    assert_answers_are_protocol(out)


@FUZZ
@given(data=st.lists(st.binary(max_size=200), max_size=8))
def test_fuzz_persistent_fragments(shared_server, data):
    """Random fragments on one connection, then a Ping on a fresh one."""
    with socket.create_connection(shared_server.addr, timeout=10) as s:
        for chunk in data:
            try:
                s.sendall(chunk.replace(b"Kill", b"Kilo"))
            except OSError:
                break
    assert_alive(shared_server.addr)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    flags=st.lists(
        st.sampled_from([0.0, 1.0, 2.0, -1.0, 0.5, 1e-300, 1e300]), min_size=4, max_size=4
    ),
    velocity=st.floats(-1e300, 1e300, allow_nan=False),
)
def test_fuzz_world_blocks(shared_server, layout4, flags, velocity):
    """Any inactive flags and obstacle velocity sent raw: flags of 0 / 1 only solve, others
    get the parameter error 3003; never another code, and the server serves on."""
    p = parameter(layout4)
    off = layout4.p_block("inactive").offset
    p[off : off + 4] = flags
    p[layout4.p_block("obstacle_velocity").offset] = velocity
    r = call(shared_server.addr, run_request(p, cold_start=True))
    if set(flags) <= {0.0, 1.0}:
        assert "solution" in r or r.get("code") == 2000, r
    else:
        assert r.get("type") == "Error" and r["code"] == 3003, r
    if all(f == 1.0 for f in flags) and "solution" in r:
        assert r["solution"] == [9.82, 0.0, 0.0] * (layout4.n_z // 3)  # hover, at once


def test_alive_after_fuzzing(shared_server):
    assert_alive(shared_server.addr)
    assert shared_server.alive()


# -- limits -----------------------------------------------------------------------------------
def test_oversize_request(start_server, layout4):
    srv = start_server("--max-request-bytes", "4096")
    big = encode(run_request(parameter(layout4) * 10))  # about 10 kB
    assert len(big) > 4096
    with Conn(srv.addr) as c:
        stop = threading.Event()

        def keep_sending():  # a client that does not stop after the error
            try:
                while not stop.is_set():
                    c.send(b"[1," * 1000)
            except OSError:
                pass

        c.send(big)
        t = threading.Thread(target=keep_sending, daemon=True)
        t.start()
        r = json.loads(c.line())
        stop.set()
        assert r["code"] == 1000 and "too large" in r["message"]
        # It names the limit and both ways to raise it.
        for text in ("more than 4096 bytes", "server.max_request_bytes", "--max-request-bytes"):
            assert text in r["message"], r["message"]
        assert c.at_eof()
        t.join(10)
    # Leading whitespace does not count, a request under the limit is served.
    assert one_shot(srv.addr, b" " * 20000 + b'{"Ping": 1}') == b'{"Pong":1}\n'
    assert "solution" in call(srv.addr, run_request(parameter(layout4)))


def test_stalled_client_is_dropped(start_server):
    srv = start_server("--read-timeout-ms", "300")
    with Conn(srv.addr) as stalled, Conn(srv.addr) as idle:
        stalled.send(b'{"Ping": ')
        t0 = time.monotonic()
        assert_alive(srv.addr)  # others are served during the stall
        assert stalled.at_eof()  # dropped without an answer
        waited = time.monotonic() - t0
        assert 0.2 < waited < 3.0, waited
        assert idle.at_eof()  # an idle persistent connection is dropped too
    # A persistent client that keeps to the deadline per request is not dropped.
    with Conn(srv.addr) as c:
        for n in range(4):
            time.sleep(0.1)
            assert c.request({"Ping": n}) == {"Pong": n}
    assert_alive(srv.addr)


def test_client_disconnecting_mid_answer(start_server, layout4):
    srv = start_server()
    req = encode(run_request(moving_parameter(layout4)))
    # 1. Send a request, reset the connection at once (SO_LINGER 0: RST).
    for _ in range(3):
        s = socket.create_connection(srv.addr, timeout=10)
        s.sendall(req)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.close()
    # 2. Pipeline many answers into a small receive buffer, read part of one, reset.
    c = Conn(srv.addr, rcvbuf=4096)
    c.send(encode(run_request(parameter(layout4))) * 40)
    assert c.sock.recv(1000)
    c.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    c.close()
    # 3. Half-close the reading side only.
    s = socket.create_connection(srv.addr, timeout=10)
    s.shutdown(socket.SHUT_RD)
    s.sendall(req)
    s.close()
    assert_alive(srv.addr)
    r = call(srv.addr, run_request(parameter(layout4), cold_start=True))
    assert r["exit_status"] == "Converged"
    assert srv.alive()
    assert len(srv.stderr().splitlines()) <= 10  # at most a line per problem


@pytest.mark.parametrize(
    "text",
    [
        b"[" * 100_000,
        b'{"a":' * 65 + b"1" + b"}" * 65,
        b'{"Run": {"parameter": ' + b"[" * 70 + b"]" * 70 + b"}}",
        b'{"Ping": ' + b"[" * 100 + b"]" * 100 + b"}",
    ],
)
def test_deeply_nested_json(server, text):
    out = one_shot(server.addr, text)
    r = json.loads(out)
    assert r["code"] == 1000 and "nesting" in r["message"], r
    assert_alive(server.addr)


def test_nesting_just_under_the_limit_is_parsed(server):
    text = b'{"Ping": ' + b"[" * 60 + b"]" * 60 + b"}"
    r = json.loads(one_shot(server.addr, text))
    assert r["code"] == 1000 and "integer" in r["message"], r


# -- load -------------------------------------------------------------------------------------
def test_concurrent_clients(server, crate4, layout4, manifest4):
    """8 clients, 5 solves each, all at once: every answer equals the serial reference."""
    guess = cold(manifest4)
    params = [moving_parameter(layout4, 0.5 + 0.25 * k) for k in range(8)]
    with Solver.connect(*server.addr, crate_dir=crate4) as s:
        reference = [s.solve_raw(p, initial_guess=guess).solution.tolist() for p in params]
    assert len({json.dumps(r) for r in reference}) == 8
    failures: list[str] = []
    barrier = threading.Barrier(8)

    def client(k: int) -> None:
        try:
            with Solver.connect(*server.addr, crate_dir=crate4) as s:
                barrier.wait(10)
                for j in range(5):
                    i = (k + j) % 8
                    sol = s.solve_raw(params[i], initial_guess=guess)
                    if sol.solution.tolist() != reference[i]:
                        failures.append(f"client {k} solve {j}: wrong solution")
                    s.ping()
        except Exception as e:  # noqa: BLE001 - reported below
            failures.append(f"client {k}: {e!r}")

    threads = [threading.Thread(target=client, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not any(t.is_alive() for t in threads)
    assert failures == []


def test_soak_rss_stays_constant(server, crate4, layout4):
    """5,000 sequential solves on one persistent connection; RSS growth < 2 MB."""
    p = parameter(layout4)
    with Solver.connect(*server.addr) as s:  # no manifest: p goes out unchecked
        for _ in range(500):  # warm-up
            s.solve_raw(p)
        before = rss_bytes(server.pid)
        t0 = time.perf_counter()
        bad = 0
        for k in range(5000):
            sol = s.solve_raw(p)
            assert sol.initial_guess_source == "warm"
            if k % 500 == 0:  # the error path too
                with pytest.raises(SolverError) as exc:
                    s.solve_raw(p[:-1])
                assert exc.value.code == 3003
                bad += 1
        secs = time.perf_counter() - t0
        after = rss_bytes(server.pid)
    growth = after - before
    print(
        f"\nsoak: 5000 solves in {secs:.2f} s ({secs / 5000 * 1e6:.0f} us each), server RSS "
        f"{before / 2**20:.2f} MiB -> {after / 2**20:.2f} MiB ({growth / 1024:+.0f} KiB)"
    )
    assert growth < 2 * 2**20
    assert bad == 10


# -- connection slots under load --------------------------------------------------------------
#: Busy-loop processes beside the server (the machine has 2 cores).
LOAD_PROCESSES = 3
#: A safety net only (the fixture kills the spinners): a spinner left behind ends by itself.
LOAD_CAP_SECONDS = 600.0
#: Says it runs, then spins until killed or the cap (exit status 0).
SPIN = (
    "import sys, time\n"
    "print('spinning', flush=True)\n"
    "end = time.monotonic() + float(sys.argv[1])\n"
    "while time.monotonic() < end:\n"
    "    pass\n"
)
GARBAGE = b"\x00\x01garbage"


@pytest.fixture
def cpu_load():
    """LOAD_PROCESSES processes keeping every core busy for the test, killed after it; each has
    started spinning before the test begins."""
    cmd = [sys.executable, "-c", SPIN, str(LOAD_CAP_SECONDS)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE) for _ in range(LOAD_PROCESSES)]
    try:
        for p in procs:
            assert p.stdout is not None and p.stdout.readline() == b"spinning\n"
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait(10)
            if p.stdout is not None:
                p.stdout.close()


def load_held(procs: list[subprocess.Popen]) -> bool:
    """Whether no spinner has failed: each still spins or has run to its cap."""
    return all(p.poll() in (None, 0) for p in procs)


def assert_served(addr, request: dict) -> dict:
    """One one-shot call whose answer is not an error (in particular not 4002, busy)."""
    r = call(addr, request)
    assert r.get("type") != "Error", r
    return r


def burst(addr, requests: list[bytes]) -> list[bytes | Exception]:
    """One one-shot client per request, all released at once; their answers (or errors)."""
    barrier = threading.Barrier(len(requests))
    answers: list[bytes | Exception] = []

    def client(data: bytes) -> None:
        try:
            barrier.wait(30)
            answers.append(one_shot(addr, data))
        except Exception as e:  # noqa: BLE001 - reported by the caller
            answers.append(e)

    threads = [threading.Thread(target=client, args=(data,)) for data in requests]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert not any(t.is_alive() for t in threads)
    return answers


def test_slots_are_free_right_after_errors_under_load(start_server, layout4, cpu_load):
    """With one connection slot, a call made right after an error answer (garbage, too large)
    is served: the slot is given back before the answer, not after the drain."""
    srv = start_server("--max-connections", "1", "--max-request-bytes", "4096")
    big = encode(run_request(parameter(layout4) * 10))
    run = run_request(moving_parameter(layout4))
    for k in range(300):
        r = json.loads(one_shot(srv.addr, GARBAGE))
        assert r["code"] == 1000 and "0x00" in r["message"], r
        assert assert_served(srv.addr, {"Ping": k}) == {"Pong": k}
        r = json.loads(one_shot(srv.addr, big))
        assert r["code"] == 1000 and "too large" in r["message"], r
        assert "solution" in assert_served(srv.addr, run)
    assert load_held(cpu_load), "a load process failed during the test"


def test_slots_are_free_right_after_a_burst_under_load(start_server, layout4, cpu_load):
    """8 one-shot clients at once (Pings, Runs and errors) on a server with 8 slots: every one
    is served, and so is a call made right after all of them have ended."""
    srv = start_server("--max-connections", "8")
    run = run_request(moving_parameter(layout4))
    kinds = [encode({"Ping": 1}), encode(run), GARBAGE, encode({"Run": {"parameter": [1.0]}})]
    for k in range(50):
        answers = burst(srv.addr, kinds * 2)
        assert len(answers) == 8
        for out in answers:
            assert isinstance(out, bytes), out
            assert json.loads(out).get("code") != 4002, out
        assert assert_served(srv.addr, {"Ping": k}) == {"Pong": k}
        assert "solution" in assert_served(srv.addr, run)
    assert load_held(cpu_load), "a load process failed during the test"
