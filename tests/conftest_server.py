"""Shared fixtures and raw-socket helpers of the server/client tests.

Test modules load it with ``pytest_plugins = ["conftest_server"]`` (one registration, so the
session fixtures, e.g. the crate build, exist once per session) and import the helpers.
Everything listens on 127.0.0.1 only; every wait is bounded.
"""

from __future__ import annotations

import dataclasses
import json
import os
import selectors
import socket
import subprocess
import time
from pathlib import Path

import pytest
from support.crates import PROBLEMS, ROOT, cache_for, formation_overrides  # noqa: F401 (ROOT: kept name)

from codegen.backend.manifest import Manifest, binary_path
from codegen.runtime import cold_guess
from codegen.runtime.client import RunAnswer
from codegen.spec.layout import Layout

FORMATION = PROBLEMS / "formation.yaml"
HOST = "127.0.0.1"
IO_TIMEOUT = 20.0
OPEN_FIELDS = [
    "exit_status",
    "num_outer_iterations",
    "num_inner_iterations",
    "last_problem_norm_fpr",
    "delta_y_norm_over_c",
    "f2_norm",
    "solve_time_ms",
    "penalty",
    "solution",
    "lagrange_multipliers",
    "cost",
]
#: The members of the crate's answer to a Run, in order: the client's answer record's fields.
SUCCESS_FIELDS = [f.name for f in dataclasses.fields(RunAnswer)]


# -- crates -----------------------------------------------------------------------------------
def build_formation(root: Path, agents: int) -> Path:
    """The crate of problems/formation.yaml with `agents`, from the session cache at root,
    without the dual warm start, so a warm start is exactly the shifted previous solution (the
    protocol tests compare it with a client guess; test_unreachable covers the shipped one)."""
    return cache_for(root).get(FORMATION.name, formation_overrides(agents))[1].crate_dir


@pytest.fixture(scope="session")
def crates_root(crate_cache) -> Path:
    """The root of the session's crate cache (tests/conftest.py `crate_cache`)."""
    return crate_cache.root


@pytest.fixture(scope="session")
def crate4(crates) -> Path:
    """The formation crate with 4 agents, built once per session."""
    return crates(FORMATION.name, formation_overrides(4))[1].crate_dir


@pytest.fixture(scope="session")
def manifest4(crate4) -> Manifest:
    return Manifest.load(crate4)


@pytest.fixture(scope="session")
def layout4(manifest4) -> Layout:
    return manifest4.layout


# -- server processes -------------------------------------------------------------------------
class ServerProcess:
    """The crate's server binary on 127.0.0.1, port chosen by the server."""

    def __init__(
        self, crate_dir: Path, *args: str, env: dict | None = None, log_dir: Path | None = None
    ):
        exe = binary_path(crate_dir, Manifest.load(crate_dir), "server")
        self.stderr_path = Path(log_dir or crate_dir) / f"server-{time.monotonic_ns()}.err"
        self._err = open(self.stderr_path, "wb")  # noqa: SIM115 (closed in stop())
        if env is None:  # never inherit a token from the caller's environment
            env = {k: v for k, v in os.environ.items() if k != "CNMPC_SERVER_TOKEN"}
        self.proc = subprocess.Popen(
            [str(exe), "--ip", HOST, "--port", "0", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._err,
            env=env,
        )
        line = self._ready_line(10.0)
        self.port = int(line.rsplit(":", 1)[1])
        self.addr = (HOST, self.port)

    def _ready_line(self, timeout: float) -> str:
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        try:
            if not sel.select(timeout):
                self.stop()
                raise RuntimeError(f"server not ready within {timeout} s: {self.stderr()}")
        finally:
            sel.close()
        line = self.proc.stdout.readline().decode().strip()
        if "listening on" not in line:
            self.stop()
            raise RuntimeError(f"server failed to start: {line!r} {self.stderr()}")
        return line

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stderr(self) -> str:
        self._err.flush()
        return self.stderr_path.read_text(errors="replace")

    def wait(self, timeout: float = 5.0) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()
        self._err.close()


@pytest.fixture
def start_server(crate4, tmp_path):
    """Factory: start_server(*args, crate=crate4, env=None) -> ServerProcess (stopped after)."""
    servers: list[ServerProcess] = []

    def start(*args: str, crate: Path | None = None, env: dict | None = None) -> ServerProcess:
        s = ServerProcess(crate or crate4, *args, env=env, log_dir=tmp_path)
        servers.append(s)
        return s

    yield start
    for s in servers:
        s.stop()


@pytest.fixture
def server(start_server) -> ServerProcess:
    """A fresh server (no warm start yet) with the build's defaults."""
    return start_server()


# -- raw sockets ------------------------------------------------------------------------------
def one_shot(addr, data: bytes, timeout: float = IO_TIMEOUT) -> bytes:
    """OpEn's framing: connect, send, shutdown(SHUT_WR), read to EOF."""
    with socket.create_connection(addr, timeout=timeout) as s:
        s.sendall(data)
        s.shutdown(socket.SHUT_WR)
        chunks = []
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            chunk = s.recv(1 << 16)
            if not chunk:
                break
            chunks.append(chunk)
        else:
            raise TimeoutError("no EOF")
    return b"".join(chunks)


def encode(obj) -> bytes:
    return json.dumps(obj, allow_nan=False).encode()


def call(addr, obj, timeout: float = IO_TIMEOUT) -> dict:
    """One-shot request with a JSON object; the decoded single-line answer."""
    out = one_shot(addr, encode(obj), timeout)
    assert out.endswith(b"\n") and out.count(b"\n") == 1, out[:300]
    return json.loads(out)


class Conn:
    """A raw persistent connection: send bytes, read answer lines."""

    def __init__(self, addr, timeout: float = IO_TIMEOUT, rcvbuf: int | None = None):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(timeout)
        self.sock.connect(addr)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""

    def send(self, data: bytes) -> None:
        self.sock.sendall(data)

    def line(self) -> bytes:
        """The next answer line (without the newline); b"" at EOF."""
        while b"\n" not in self.buf:
            chunk = self.sock.recv(1 << 16)
            if not chunk:
                rest, self.buf = self.buf, b""
                return rest
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return line

    def request(self, obj) -> dict:
        self.send(encode(obj))
        return json.loads(self.line())

    def at_eof(self) -> bool:
        return self.line() == b""

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Conn:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def free_port() -> int:
    """A port nothing listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


# -- problem data -----------------------------------------------------------------------------
def hover_state(layout: Layout):
    """x0 (Na, 8): agents at rest on a line along y at 1 m (spacing 0.5 m)."""
    import numpy as np

    na = layout.agents
    x0 = np.zeros((na, 8))
    x0[:, 1] = 0.5 * (np.arange(na) - (na - 1) / 2)
    x0[:, 2] = 1.0
    return x0


def hover_inputs(layout: Layout):
    import numpy as np

    return np.tile([9.82, 0.0, 0.0], (layout.agents, 1))


def parameter(layout: Layout, offset=(0.0, 0.0, 0.0), obstacle=None) -> list[float]:
    """p: hovering agents, reference = start + offset, at most one obstacle row.

    offset 0 and no obstacle is the cheap case (the hover guess is optimal at once)."""
    import numpy as np

    x0 = hover_state(layout)
    ref = x0.copy()
    ref[:, :3] += np.asarray(offset, float)
    obs = [obstacle] if obstacle is not None else None
    return layout.pack_p(x0, hover_inputs(layout), ref, obs).tolist()


def moving_parameter(layout: Layout, step: float = 1.0) -> list[float]:
    """A non-trivial but quick p: reference (0.4, 0.2, 0.1) * step away, no obstacle.

    Solves in a few ms, far below the build's 50 ms time limit, so results are deterministic
    (same p and initial guess, same solution) even on a loaded machine."""
    return parameter(layout, (0.4 * step, 0.2 * step, 0.1 * step))


def obstacle_parameter(layout: Layout) -> list[float]:
    """Reference 2 m ahead, the benchmark's cylinder on the way (quick too, ~2 ms)."""
    return parameter(layout, (2.0, 0.0, 0.0), (1.0, 0.0, 1.0, 0.8, 10.0))


#: A formation crate whose solves can end Infeasible: 2 agents, no time limit (deterministic),
#: no unreachable-term detection (with it the terms a state fixes are set aside and the solve
#: ends ConvergedUnreachable; tests/test_unreachable.py builds the same crate).
INFEASIBLE_OVERRIDES = ("agents=2", "solver.max_time_ms=null", "solver.unreachable_ratio=null")
#: Gaps (m) of pair_parameter: 0.08 m inside the planning radius r_safety + margin = 0.5 m at
#: j = 1, where x0 fixes the positions (no plan meets the sets); 0.5 m outside it (feasible).
INSIDE_GAP, FEASIBLE_GAP = 0.42, 1.0


def pair_parameter(layout: Layout, gap: float):
    """p: two agents at rest `gap` apart along y at 1 m, hover inputs, references = start."""
    import numpy as np

    x0 = np.zeros((layout.agents, 8))
    x0[:, 1] = gap * np.arange(layout.agents)
    x0[:, 2] = 1.0
    return layout.pack_p(x0, hover_inputs(layout), x0.copy(), None)


def cold(manifest: Manifest) -> list[float]:
    """The server's cold-start guess (hover, clamped), as z."""
    return cold_guess(manifest).tolist()


def shifted(z: list[float], agents: int) -> list[float]:
    """shift_warm_start: drop the first step, repeat the last one."""
    step = 3 * agents
    return list(z[step:]) + list(z[-step:])


def run_request(p, **extra) -> dict:
    return {"Run": {"parameter": list(p), **extra}}


def rss_bytes(pid: int) -> int:
    import psutil

    return psutil.Process(pid).memory_info().rss


def wait_until(predicate, timeout: float = 5.0, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


def environ_with(**kv: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "CNMPC_SERVER_TOKEN"}
    env.update(kv)
    return env
