"""Conformance of the generated TCP server to docs/protocol.md, over raw sockets."""

from __future__ import annotations

import dataclasses
import json
import socket
import time

import pytest

pytest.register_assert_rewrite("conftest_server")
from conftest_server import (  # noqa: E402
    OPEN_FIELDS,
    SUCCESS_FIELDS,
    Conn,
    call,
    cold,
    encode,
    environ_with,
    moving_parameter,
    obstacle_parameter,
    one_shot,
    parameter,
    run_request,
    shifted,
    wait_until,
)

from codegen.runtime.client import RunAnswer  # noqa: E402

pytest_plugins = ["conftest_server"]

TOKEN = "s3cret-token"


def error_of(answer: dict) -> tuple[int, str]:
    assert list(answer) == ["type", "code", "message"], answer
    assert answer["type"] == "Error"
    return answer["code"], answer["message"]


# -- request kinds ----------------------------------------------------------------------------
def test_ping_one_shot_and_persistent(server):
    assert one_shot(server.addr, b'{ "Ping" : 42 }') == b'{"Pong":42}\n'
    assert one_shot(server.addr, b'{"Ping": -9007199254740992}') == b'{"Pong":-9007199254740992}\n'
    with Conn(server.addr) as c:
        for n in (1, 2, 3):
            assert c.request({"Ping": n}) == {"Pong": n}
        c.send(b'{"Ping": 4}{"Ping": 5}\n {"Ping": 6}')  # one packet, three requests
        assert [c.line() for _ in range(3)] == [b'{"Pong":4}', b'{"Pong":5}', b'{"Pong":6}']


def test_kill_one_shot_stops_the_server(server):
    assert one_shot(server.addr, b'{"Kill": 7}') == b'{"Killed":7}\n'
    assert server.wait(5) == 0


def test_kill_on_a_persistent_connection(server):
    with Conn(server.addr) as c:
        assert c.request({"Ping": 1}) == {"Pong": 1}
        assert c.request({"Kill": 2}) == {"Killed": 2}
        assert c.at_eof()
    assert server.wait(5) == 0
    with pytest.raises(OSError):
        socket.create_connection(server.addr, timeout=2).close()


def test_run_success_fields(server, layout4):
    out = one_shot(server.addr, encode(run_request(obstacle_parameter(layout4))))
    assert out.endswith(b"\n") and out.count(b"\n") == 1
    assert b" " not in out  # compact
    r = json.loads(out)
    assert list(r) == SUCCESS_FIELDS
    assert [k for k in r if k in OPEN_FIELDS] == OPEN_FIELDS  # OpEn's members, OpEn's order
    assert r["exit_status"] in (
        "Converged",
        "ConvergedUnreachable",
        "Infeasible",
        "NotConvergedIterations",
        "NotConvergedOutOfTime",
    )
    # The violation left: terms deeper than the tolerance and the worst depth.
    assert isinstance(r["num_violated"], int) and r["num_violated"] >= 0
    assert isinstance(r["max_depth"], (int, float)) and r["max_depth"] >= 0
    assert list(r)[list(r).index("num_unreachable") + 1 :][:2] == ["num_violated", "max_depth"]
    assert isinstance(r["num_outer_iterations"], int) and r["num_outer_iterations"] >= 1
    assert isinstance(r["num_inner_iterations"], int) and r["num_inner_iterations"] > 0
    assert len(r["solution"]) == layout4.n_z
    assert len(r["lagrange_multipliers"]) == layout4.n_f
    assert list(r["violations"]) == ["obstacle", "separation", "rate"]
    assert r["initial_guess_source"] == "cold"
    assert r["solve_time_ms"] > 0 and r["penalty"] > 0
    assert "Error" not in json.dumps(r)  # OpEn's client detects errors by that string


def test_omit_multipliers_leaves_them_out_of_the_answer(server, layout4, crate4, manifest4):
    """`"omit_multipliers": true` answers `"lagrange_multipliers": []` (NF numbers fewer: 627,000
    at 200 agents); the server still carries them, so the next answer has them all. The
    in-process transport and the client's Solver do the same; the manifest records the
    request limit in force (by size: 1 MiB at 4 agents)."""
    from codegen.runtime import open_solver

    with Conn(server.addr) as c:
        r = c.request(run_request(obstacle_parameter(layout4), omit_multipliers=True))
        assert list(r) == SUCCESS_FIELDS and r["lagrange_multipliers"] == []
        assert len(r["solution"]) == layout4.n_z
        r = c.request(run_request(obstacle_parameter(layout4), omit_multipliers=None))
        assert len(r["lagrange_multipliers"]) == layout4.n_f
        assert r["initial_guess_source"] == "warm"
    for kind in ("tcp", "inproc"):
        with open_solver(kind, crate4) as s:
            p = obstacle_parameter(layout4)
            assert len(s.solve_raw(p, multipliers=False).lagrange_multipliers) == 0
            assert len(s.solve_raw(p).lagrange_multipliers) == layout4.n_f
    assert manifest4["server"]["max_request_bytes"] == 1 << 20


def test_run_answer_is_the_client_record(server, layout4):
    """The crate's answer to a Run has exactly the fields of the client's answer record, in
    its order, and the record gives it back unchanged (what the Python transports send)."""
    r = json.loads(one_shot(server.addr, encode(run_request(obstacle_parameter(layout4)))))
    assert list(r) == [f.name for f in dataclasses.fields(RunAnswer)]
    record = RunAnswer.from_dict(r)
    assert record.to_dict() == r and list(record.to_dict()) == list(r)
    assert None not in (getattr(record, f.name) for f in dataclasses.fields(RunAnswer))


def test_open_framing_matches_persistent(server, layout4, manifest4):
    """A client speaking exactly OpEn's framing gets the same answer as a persistent one."""
    req = encode(run_request(moving_parameter(layout4), initial_guess=cold(manifest4)))
    with socket.create_connection(server.addr, timeout=20) as s:
        s.sendall(req)
        s.shutdown(socket.SHUT_WR)
        data = b""
        while chunk := s.recv(4096):
            data += chunk
    a = json.loads(data)
    with Conn(server.addr) as c:
        c.send(req)
        b = json.loads(c.line())
    assert a["solution"] == b["solution"]
    assert a["initial_guess_source"] == b["initial_guess_source"] == "client"


def test_persistent_framing(server, layout4):
    p = parameter(layout4)
    pretty = json.dumps(run_request(p), indent=2).encode()
    assert b"\n" in pretty
    tricky = b'{"Pong": "}]{\\"", "x": [1]}'  # brackets inside a string, an unknown kind
    with Conn(server.addr) as c:
        c.send(b'{"Ping": 1}' + pretty + tricky + b'{"Ping": 01}' + b'\n{"Ping": 2}')
        assert c.line() == b'{"Pong":1}'
        assert "solution" in json.loads(c.line())
        code, msg = error_of(json.loads(c.line()))
        assert code == 1000 and "Pong" in msg
        assert error_of(json.loads(c.line()))[0] == 1000  # leading zero; connection goes on
        assert c.line() == b'{"Pong":2}'
        # A request split into single bytes.
        for byte in b'{"Ping": 77}':
            c.send(bytes([byte]))
            time.sleep(0.001)
        assert c.line() == b'{"Pong":77}'
        # Half-close: everything answered, then EOF.
        c.send(b'{"Ping": 3}')
        c.sock.shutdown(socket.SHUT_WR)
        assert c.line() == b'{"Pong":3}'
        assert c.at_eof()


# -- error codes ------------------------------------------------------------------------------
def _p(layout, n=None):
    p = parameter(layout)
    return p if n is None else p[:n]


BAD_REQUESTS = {
    # name: (request bytes from layout, expected code, message fragment)
    "truncated": (lambda L: b'{"Ping": 1', 1000, "end of input"),
    "leading zero": (lambda L: b'{"Ping": 01}', 1000, "byte"),
    "bad utf8": (lambda L: b'{"Ping": 1, "token": "\xc3\x28"}', 1000, "UTF-8"),
    "bad first byte": (lambda L: b"\x00garbage", 1000, "0x00"),
    "string first": (lambda L: b'"Ping"', 1000, "JSON object"),
    "array": (lambda L: b"[1, 2]", 1000, "object"),
    "nan literal": (lambda L: b'{"Run": {"parameter": [NaN]}}', 1000, "malformed"),
    "1e400": (lambda L: b'{"Run": {"parameter": [1e400]}}', 1000, "malformed"),
    "trailing comma": (lambda L: b'{"Ping": 1,}', 1000, "malformed"),
    "duplicate key": (lambda L: b'{"Ping": 1, "Ping": 2}', 1000, "duplicate"),
    "unknown kind": (lambda L: b'{"Pong": 1}', 1000, "unknown request kind"),
    "no kind": (lambda L: b"{}", 1000, "missing request kind"),
    "two kinds": (lambda L: b'{"Ping": 1, "Kill": 1}', 1000, "more than one"),
    "ping float": (lambda L: b'{"Ping": 1.5}', 1000, "integer"),
    "ping huge": (lambda L: b'{"Ping": 1e300}', 1000, "integer"),
    "kill string": (lambda L: b'{"Kill": "now"}', 1000, "integer"),
    "run not object": (lambda L: b'{"Run": [1, 2]}', 1000, "object"),
    "missing parameter": (lambda L: b'{"Run": {}}', 1000, '"parameter"'),
    "parameter type": (lambda L: b'{"Run": {"parameter": "p"}}', 1000, "array of numbers"),
    "parameter item": (lambda L: encode(run_request(_p(L)[:-1] + ["x"])), 1000, "[98]"),
    "null item": (lambda L: encode(run_request(_p(L)[:-1] + [None])), 1000, "finite"),
    "unknown field": (
        lambda L: encode(run_request(_p(L), initial_gues=None)),
        1000,
        "initial_gues",
    ),
    "penalty zero": (lambda L: encode(run_request(_p(L), initial_penalty=0)), 1000, "> 0"),
    "penalty string": (lambda L: encode(run_request(_p(L), initial_penalty="1")), 1000, "> 0"),
    "cold_start int": (lambda L: encode(run_request(_p(L), cold_start=1)), 1000, "boolean"),
    "cold + guess": (
        lambda L: encode(run_request(_p(L), cold_start=True, initial_guess=[9.82] * L.n_z)),
        1000,
        "contradicts",
    ),
    "guess type before p length": (
        lambda L: encode(run_request(_p(L, 5), initial_guess=7)),
        1000,
        "initial_guess",
    ),
    "p length": (lambda L: encode(run_request(_p(L, 5))), 3003, "provided 5, expected 99"),
    "p before guess": (
        lambda L: encode(run_request(_p(L, 5), initial_guess=[1.0])),
        3003,
        "parameter",
    ),
    "guess length": (
        lambda L: encode(run_request(_p(L), initial_guess=[9.82] * 7)),
        1600,
        "provided 7, expected 360",
    ),
    "multiplier length": (
        lambda L: encode(run_request(_p(L), initial_lagrange_multipliers=[0.0])),
        1700,
        "provided 1, expected 780",
    ),
    "solver failure": (
        lambda L: encode(run_request([1e300] + _p(L)[1:])),
        2000,
        "problem solution failed",
    ),
}


@pytest.mark.parametrize("name", list(BAD_REQUESTS))
def test_error_codes(server, layout4, name):
    make, code, fragment = BAD_REQUESTS[name]
    out = one_shot(server.addr, make(layout4))
    assert out.endswith(b"\n") and out.count(b"\n") == 1, out
    got_code, msg = error_of(json.loads(out))
    assert (got_code, fragment in msg) == (code, True), msg
    assert one_shot(server.addr, b'{"Ping": 1}') == b'{"Pong":1}\n'


def test_errors_keep_a_persistent_connection_open(server, layout4):
    """Parse and length errors are answered in line; the connection goes on."""
    with Conn(server.addr) as c:
        for make, code, _ in (
            BAD_REQUESTS["leading zero"],
            BAD_REQUESTS["p length"],
            BAD_REQUESTS["guess length"],
            BAD_REQUESTS["solver failure"],
        ):
            c.send(make(layout4))
            assert error_of(json.loads(c.line()))[0] == code
        assert c.request({"Ping": 9}) == {"Pong": 9}


def test_bad_first_byte_closes_the_connection(server):
    with Conn(server.addr) as c:
        c.send(b'x{"Ping": 1}')
        assert error_of(json.loads(c.line()))[0] == 1000
        assert c.at_eof()


def test_token_required(start_server, layout4):
    srv = start_server("--token", TOKEN)
    for req in (
        {"Ping": 1},
        {"Ping": 1, "token": "wrong"},
        {"Ping": 1, "token": 123},
        {"Ping": 1, "token": TOKEN[:-1]},
        {"Kill": 1},
        run_request(parameter(layout4), token=TOKEN),
    ):  # token inside Run: not it
        code, msg = error_of(call(srv.addr, req))
        assert code == 4001 and "token" in msg
    assert srv.alive()
    assert call(srv.addr, {"Ping": 5, "token": TOKEN}) == {"Pong": 5}
    r = call(srv.addr, {**run_request(parameter(layout4)), "token": TOKEN})
    assert r["exit_status"] == "Converged"
    with Conn(srv.addr) as c:  # 4001 closes a persistent connection
        assert c.request({"Ping": 1, "token": TOKEN}) == {"Pong": 1}
        assert error_of(c.request({"Ping": 2}))[0] == 4001
        assert c.at_eof()
    assert call(srv.addr, {"Kill": 3, "token": TOKEN}) == {"Killed": 3}
    assert srv.wait(5) == 0


def test_token_from_environment(start_server):
    srv = start_server(env=environ_with(CNMPC_SERVER_TOKEN=TOKEN))
    assert error_of(call(srv.addr, {"Ping": 1}))[0] == 4001
    assert call(srv.addr, {"Ping": 1, "token": TOKEN}) == {"Pong": 1}


def test_token_ignored_without_configured_token(server):
    assert call(server.addr, {"Ping": 1, "token": "anything"}) == {"Pong": 1}


def test_busy_when_all_slots_are_taken(start_server):
    srv = start_server("--max-connections", "2")
    a, b = Conn(srv.addr), Conn(srv.addr)
    try:
        assert a.request({"Ping": 1}) == {"Pong": 1}
        assert b.request({"Ping": 2}) == {"Pong": 2}
        code, msg = error_of(call(srv.addr, {"Ping": 3}))
        assert code == 4002 and "busy" in msg
    finally:
        a.close()
        b.close()
    assert wait_until(lambda: one_shot(srv.addr, b'{"Ping": 4}') == b'{"Pong":4}\n')


# -- warm start -------------------------------------------------------------------------------
def solve(addr, p, **extra) -> dict:
    r = call(addr, run_request(p, **extra))
    assert "solution" in r, r
    return r


def test_warm_start_is_the_shifted_previous_solution(server, layout4, manifest4):
    na = layout4.agents
    p1, p2 = moving_parameter(layout4, 2.0), moving_parameter(layout4, 1.5)
    r1 = solve(server.addr, p1)
    assert r1["initial_guess_source"] == "cold"
    r2 = solve(server.addr, p2)
    assert r2["initial_guess_source"] == "warm"
    r2_ref = solve(server.addr, p2, initial_guess=shifted(r1["solution"], na))
    assert r2_ref["initial_guess_source"] == "client"
    assert r2["solution"] == r2_ref["solution"]
    assert r2["num_inner_iterations"] == r2_ref["num_inner_iterations"]
    # The warm start differs from a cold start (so the check above can fail).
    r_cold = solve(server.addr, p2, cold_start=True)
    assert r_cold["initial_guess_source"] == "cold"
    assert r_cold["solution"] != r2["solution"]
    assert r_cold["solution"] == solve(server.addr, p2, initial_guess=cold(manifest4))["solution"]
    # cold_start: null / false is the same as absent.
    r_next = solve(server.addr, p2, cold_start=None)
    assert r_next["initial_guess_source"] == "warm"


def test_warm_start_shared_between_connections(server, layout4):
    p = moving_parameter(layout4)
    with Conn(server.addr) as c:
        first = c.request(run_request(p))
    second = solve(server.addr, p)  # another (one-shot) connection
    assert (first["initial_guess_source"], second["initial_guess_source"]) == ("cold", "warm")


FAILURES = [
    "p length",
    "guess length",
    "multiplier length",
    "leading zero",
    "cold + guess",
    "unknown field",
    "solver failure",
    "penalty zero",
]


@pytest.mark.parametrize("name", FAILURES)
def test_failed_request_leaves_warm_start_unchanged(server, layout4, name):
    na = layout4.agents
    pa, pb = moving_parameter(layout4, 2.0), moving_parameter(layout4, 1.0)
    ra = solve(server.addr, pa)
    make, code, _ = BAD_REQUESTS[name]
    assert error_of(json.loads(one_shot(server.addr, make(layout4))))[0] == code
    rb = solve(server.addr, pb)
    assert rb["initial_guess_source"] == "warm"
    expected = solve(server.addr, pb, initial_guess=shifted(ra["solution"], na))
    assert rb["solution"] == expected["solution"]


def test_failed_first_request_leaves_no_warm_start(server, layout4):
    make, code, _ = BAD_REQUESTS["solver failure"]
    assert error_of(json.loads(one_shot(server.addr, make(layout4))))[0] == 2000
    assert solve(server.addr, parameter(layout4))["initial_guess_source"] == "cold"
