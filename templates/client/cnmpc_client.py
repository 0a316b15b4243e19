"""Python client of a cnmpc-gen solver server (docs/client.md, protocol: docs/protocol.md).

Standard library only; numpy is optional (inputs may be sequences or numpy arrays; results are
numpy arrays when numpy can be imported, else lists). This one file is the whole client: it is
copied verbatim into every generated crate as ``python/cnmpc_client.py`` (vendor it next to your
controller) and is importable as ``codegen.runtime.client`` from cnmpc-gen.

    with Solver.start("generated/formation_4") as s:      # runs the crate's server binary
        sol = s.solve(x0=x0, u_prev=u_prev, x_ref=x_ref, obstacles=[(3, 0, 1, 0.8, 10)])
        apply(sol.u0)                                      # (Na, 3): T, phi_ref, theta_ref

A :class:`Solver` talks through a :class:`Transport` (request dict in, answer dict out).
:meth:`Solver.start` / :meth:`Solver.connect` use :class:`TcpTransport` (one persistent TCP
connection, TCP_NODELAY, one JSON line per answer) or, with ``compat=True``,
:class:`OneShotTcpTransport` (OpEn's framing: connect, send, half-close, read to EOF). Every TCP
call is bounded in time (``timeout``) and in response size (``max_response_bytes``).
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import os
import socket
import subprocess
import tempfile
import threading
import time
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

try:  # optional
    import numpy as _np
except ImportError:  # pragma: no cover - exercised in a subprocess test
    _np = None

__all__ = [
    "CONVERGED",
    "CONVERGED_UNREACHABLE",
    "EXIT_STATUSES",
    "NOT_CONVERGED_ITERATIONS",
    "NOT_CONVERGED_NOT_FINITE",
    "NOT_CONVERGED_OUT_OF_TIME",
    "NO_ANSWER",
    "USABLE_STATUSES",
    "is_usable",
    "ERR_INITIAL_GUESS",
    "ERR_INVALID_ARGUMENT",
    "ERR_MULTIPLIERS",
    "ERR_PARAMETER",
    "ERR_SOLVER",
    "RUN_MEMBERS",
    "error_answer",
    "ControlStep",
    "DEFAULT_MAX_RESPONSE_BYTES",
    "DEFAULT_TIMEOUT",
    "Dimensions",
    "FallbackExhaustedError",
    "FallbackPlan",
    "OneShotTcpTransport",
    "ServerProcess",
    "ResilientController",
    "ServerStartError",
    "Solution",
    "Solver",
    "SolverConnectionError",
    "SolverError",
    "SolverTimeoutError",
    "TOKEN_ENV",
    "TcpTransport",
    "Transport",
    "read_manifest",
    "server_binary",
    "server_command",
]

NX, NU, NO = 8, 3, 5  # states per agent, inputs per agent, values per obstacle row
ND = 3  # disturbance values per agent: the acceleration offset (dx, dy, dz), m/s^2
#: Seconds allowed for each call (connect + send + answer) unless told otherwise.
DEFAULT_TIMEOUT = 10.0
#: Largest answer accepted, in bytes (a solution of 9 agents is about 100 kB).
DEFAULT_MAX_RESPONSE_BYTES = 16 << 20
#: Environment variable the server reads its token from (keeps it out of the process list).
TOKEN_ENV = "CNMPC_SERVER_TOKEN"
BUILD_HINT = "build the crate first: cnmpc-gen build PROBLEM.yaml --out {crate}"
OPEN_FIELDS = (
    "exit_status",
    "num_outer_iterations",
    "num_inner_iterations",
    "last_problem_norm_fpr",
    "delta_y_norm_over_c",
    "solve_time_ms",
    "penalty",
    "solution",
    "lagrange_multipliers",
)
#: The members a Run request may carry (docs/protocol.md).
RUN_MEMBERS = frozenset(
    {"parameter", "initial_guess", "initial_lagrange_multipliers", "initial_penalty", "cold_start"}
)
#: Error codes of the protocol, as in the crate's one table (ErrorCode, src/solver/status.rs,
#: and the CNMPC_ERR_* of its C header; a test checks that they agree). Transports written in
#: Python (in-process checks, solve-stdin, the IPOPT baseline) answer with these.
ERR_INVALID_ARGUMENT = 1000
ERR_INITIAL_GUESS = 1600
ERR_MULTIPLIERS = 1700
ERR_SOLVER = 2000
ERR_PARAMETER = 3003


def error_answer(code: int, message: str) -> dict:
    """An Error answer of the protocol (what a transport returns for a refused request)."""
    return {"type": "Error", "code": int(code), "message": message}


# -- exit statuses ----------------------------------------------------------------------------
#: The solver's exit statuses by their wire names (the crate's ExitStatus, src/solver/status.rs;
#: a test checks this table against the crate's ``cnmpc_exit_status_name``), in code order.
CONVERGED = "Converged"
NOT_CONVERGED_ITERATIONS = "NotConvergedIterations"
NOT_CONVERGED_OUT_OF_TIME = "NotConvergedOutOfTime"
NOT_CONVERGED_NOT_FINITE = "NotConvergedNotFiniteComputation"
CONVERGED_UNREACHABLE = "ConvergedUnreachable"
EXIT_STATUSES = (
    CONVERGED,
    NOT_CONVERGED_ITERATIONS,
    NOT_CONVERGED_OUT_OF_TIME,
    NOT_CONVERGED_NOT_FINITE,
    CONVERGED_UNREACHABLE,
)
#: Statuses whose plan is applied and replaces the warm start (converged on every term the
#: inputs can still influence).
USABLE_STATUSES = frozenset({CONVERGED, CONVERGED_UNREACHABLE})
#: A step on which the solver gave no answer (Python only: flown on the fallback plan).
NO_ANSWER = "NoAnswer"


def is_usable(status: str) -> bool:
    """True when a step with this exit status applies its plan (:data:`USABLE_STATUSES`)."""
    return status in USABLE_STATUSES


READY_PREFIX = "cnmpc-gen server "
READY_MARK = " listening on "


# -- errors -----------------------------------------------------------------------------------
class SolverError(Exception):
    """The server refused a request or the solver failed: OpEn-style `code` and `message`."""

    def __init__(self, code: int, message: str):
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message


class SolverConnectionError(ConnectionError):
    """No connection, a broken connection, or an answer that is not the protocol's."""


class SolverTimeoutError(SolverConnectionError, TimeoutError):
    """No (complete) answer within the timeout."""


class FallbackExhaustedError(RuntimeError):
    """No usable solution for a whole horizon: the fallback plan has no input left for `step`.
    `last_good_step` is the step of the last plan (None: there never was one); `cause` the last
    failure (also chained as ``__cause__``)."""

    def __init__(
        self,
        message: str,
        step: int,
        last_good_step: int | None,
        cause: BaseException | None = None,
    ):
        super().__init__(message)
        self.step, self.last_good_step, self.cause = step, last_good_step, cause


class ServerStartError(RuntimeError):
    """The server binary could not be started or did not answer in time (`stderr` attached)."""

    def __init__(self, message: str, stderr: str = ""):
        super().__init__(message + (f"\nserver stderr:\n{stderr.rstrip()}" if stderr else ""))
        self.stderr = stderr


# -- manifest ---------------------------------------------------------------------------------
def read_manifest(crate_dir: str | os.PathLike) -> dict:
    """CRATE_DIR/manifest.json as a dict; FileNotFoundError naming the build command."""
    path = Path(crate_dir) / "manifest.json"
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path} not found: {crate_dir} is not a built crate; "
            + BUILD_HINT.format(crate=crate_dir)
        ) from None
    data = json.loads(text)
    if not isinstance(data, dict) or "agents" not in data:
        raise ValueError(f"{path}: not a cnmpc-gen manifest")
    return data


def server_binary(crate_dir: str | os.PathLike, manifest: Mapping | None = None) -> Path:
    """Absolute path of the crate's server binary; FileNotFoundError if it is not built."""
    man = read_manifest(crate_dir) if manifest is None else manifest
    rel = (man.get("server") or {}).get("binary") or man["binaries"]["server"]
    exe = (Path(crate_dir) / rel).resolve()
    if not exe.is_file():
        raise FileNotFoundError(
            f"server binary {exe} is missing; " + BUILD_HINT.format(crate=crate_dir)
        )
    return exe


def server_command(
    crate_dir: str | os.PathLike,
    ip: str | None = None,
    port: int | None = None,
    token: str | None = None,
    args: Sequence[str] = (),
) -> tuple[list[str], dict[str, str]]:
    """(argv, environment) that run the crate's server; None keeps the build's default.

    The token goes into the environment (``CNMPC_SERVER_TOKEN``), not onto the command line.
    """
    argv = [str(server_binary(crate_dir))]
    if ip is not None:
        argv += ["--ip", str(ip)]
    if port is not None:
        argv += ["--port", str(int(port))]
    argv += [str(a) for a in args]
    env = dict(os.environ)
    if token is not None:
        if not token:
            raise ValueError("token must not be empty")
        env[TOKEN_ENV] = token
    return argv, env


@dataclass(frozen=True)
class Dimensions:
    """Sizes and parameter offsets of one build (from its manifest)."""

    agents: int
    horizon: int
    capacity: int
    n_z: int
    n_p: int
    n_f: int
    p_offsets: Mapping[str, int]

    @classmethod
    def from_manifest(cls, man: Mapping) -> Dimensions:
        blocks = {b["name"]: b["offset"] for b in man["layout"]["p"]}
        return cls(
            man["agents"],
            man["horizon"],
            man["obstacle_capacity"],
            man["n_z"],
            man["n_p"],
            man["n_f"],
            blocks,
        )


# -- result -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Solution:
    """One solve. Extension fields are None when the server is a plain OpEn server.

    `solution` is z (time-major, docs/protocol.md); `inputs` the same numbers as (N, Na, 3)
    and `u0` = inputs[0], the inputs to apply now (Na, 3) (numpy views of `solution`; None
    without the crate's dimensions); `round_trip_ms` the client's wall time for the call.
    """

    exit_status: str
    num_outer_iterations: int
    num_inner_iterations: int
    last_problem_norm_fpr: float
    delta_y_norm_over_c: float
    f2_norm: float | None
    f_inf_norm: float | None
    solve_time_ms: float
    penalty: float
    cost: float | None
    solution: Any = field(repr=False)
    lagrange_multipliers: Any = field(repr=False)
    violations: dict[str, float] | None
    initial_guess_source: str | None
    num_unreachable: int | None
    #: The solve's work: cost-and-gradient and cost-only evaluations (machine-independent).
    num_gradient_evaluations: int | None
    num_cost_evaluations: int | None
    u0: Any = field(repr=False)
    inputs: Any = field(repr=False)
    round_trip_ms: float

    @property
    def converged(self) -> bool:
        """True when the solver reports `Converged`."""
        return self.exit_status == CONVERGED

    @property
    def usable(self) -> bool:
        """True for `Converged` and `ConvergedUnreachable` (converged on every term the inputs
        can still influence; `num_unreachable` others, e.g. fixed by the measured state, stay
        violated)."""
        return is_usable(self.exit_status)


def _vector(values: list[float]) -> Any:
    return _np.array(values, dtype=float) if _np is not None else values


def _reshape(values: list[float], shape: tuple[int, ...]) -> Any:
    """Nested lists of `shape` from a flat row-major list."""
    out: Any = values
    for n in reversed(shape[1:]):
        out = [out[i : i + n] for i in range(0, len(out), n)]
    return out


# -- input checks -----------------------------------------------------------------------------
def _flatten(name: str, value: Any) -> tuple[tuple[int, ...], list[float]]:
    """(shape, row-major floats) of a number, nested sequence or numpy array."""
    if _np is not None and isinstance(value, _np.ndarray):
        if value.dtype.kind not in "iuf":
            raise ValueError(f"{name}: expected numbers, got an array of dtype {value.dtype}")
        return value.shape, value.astype(float).ravel().tolist()
    if isinstance(value, list) and all(type(v) is float for v in value):
        return (len(value),), value  # fast path: a flat list of floats
    return _nested(name, value)


def _nested(name: str, value: Any) -> tuple[tuple[int, ...], list[float]]:
    if isinstance(value, (bool, str, bytes, Mapping)):
        raise ValueError(f"{name}: expected numbers, found {type(value).__name__} {value!r:.60}")
    if isinstance(value, (int, float)):
        return (), [float(value)]
    if hasattr(value, "__float__") and not hasattr(value, "__len__"):
        return (), [float(value)]
    if _np is not None and isinstance(value, _np.ndarray):
        return _flatten(name, value)
    try:
        items = list(value)
    except TypeError:
        raise ValueError(f"{name}: expected numbers, found {type(value).__name__}") from None
    shapes, flat = set(), []
    for item in items:
        shp, sub = _nested(name, item)
        shapes.add(shp)
        flat.extend(sub)
    if len(shapes) > 1:
        raise ValueError(f"{name}: ragged nested sequence (rows of different lengths)")
    return (len(items),) + (shapes.pop() if shapes else ()), flat


def _index(shape: tuple[int, ...], k: int) -> str:
    idx = []
    for n in reversed(shape):
        k, r = divmod(k, n)
        idx.append(r)
    return "[" + ", ".join(str(i) for i in reversed(idx)) + "]"


def _check_finite(name: str, shape: tuple[int, ...], flat: list[float]) -> None:
    if all(map(math.isfinite, flat)):
        return
    k = next(i for i, v in enumerate(flat) if not math.isfinite(v))
    raise ValueError(
        f"{name}{_index(shape or (len(flat),), k)} = {flat[k]!r}: every value must be finite"
    )


def _array(name: str, value: Any, *shapes: tuple[int, ...]) -> tuple[tuple[int, ...], list]:
    """Checked (shape, floats) of `value`, whose shape must be one of `shapes` (if given)."""
    shp, flat = _flatten(name, value)
    if shapes and shp not in shapes:
        want = " or ".join(str(s) for s in shapes)
        raise ValueError(f"{name}: expected shape {want}, provided {shp}")
    _check_finite(name, shp, flat)
    return shp, flat


def _check_penalty(initial_penalty: float | None) -> float | None:
    if initial_penalty is None:
        return None
    try:
        c = float(initial_penalty)
    except (TypeError, ValueError):
        c = math.nan
    if not (math.isfinite(c) and c > 0):
        raise ValueError(
            f"initial_penalty: must be a finite number > 0, provided {initial_penalty!r}"
        )
    return c


# -- transports -------------------------------------------------------------------------------
class Transport(Protocol):
    """How a :class:`Solver` reaches a solver: one request of docs/protocol.md in, its answer out.

    `request` sends e.g. ``{"Ping": n}``, ``{"Run": {...}}`` or ``{"Kill": n}`` and returns the
    decoded answer. An error answer is returned as it is (``{"type": "Error", "code": ..,
    "message": ..}``): the Solver turns it into :class:`SolverError`. A transport that cannot
    deliver raises :class:`SolverConnectionError` (or :class:`SolverTimeoutError`).
    `expect_answer=False`: the peer may go away without answering (Kill); then ``{}``.
    """

    name: str

    def request(
        self, request: dict, timeout: float | None = None, expect_answer: bool = True
    ) -> dict: ...

    def close(self) -> None: ...


class ServerProcess:
    """A server binary run by :meth:`Solver.start`: its `process` (Popen), the address it
    listens on and its stderr. Reaped by :meth:`stop`, at garbage collection or at exit."""

    def __init__(
        self,
        process: subprocess.Popen,
        stderr: Any,
        host: str,
        port: int,
        launch_args: tuple | None = None,
    ):
        self.process, self.host, self.port = process, host, port
        self._stderr = stderr
        self._launch_args = launch_args  # (crate_dir, ip, port, token, server_args)
        self._finalizer = weakref.finalize(self, _reap, process, stderr)

    @classmethod
    def launch(
        cls,
        crate_dir: str | os.PathLike,
        ip: str | None,
        port: int | None,
        token: str | None,
        server_args: Sequence[str],
        deadline: float,
    ) -> ServerProcess:
        """Runs the crate's server (port None: a free one) and waits for its ready line."""
        argv, env = server_command(crate_dir, ip, 0 if port is None else port, token, server_args)
        stderr = tempfile.TemporaryFile()  # noqa: SIM115 (owned by the reaper)
        try:
            proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=stderr, env=env
            )
        except BaseException:
            stderr.close()
            raise
        try:
            host, bound = _wait_ready(proc, deadline, stderr)
        except BaseException:
            _reap(proc, stderr)
            raise
        return cls(proc, stderr, host, bound, (crate_dir, ip, port, token, tuple(server_args)))

    def relaunch(self, deadline: float) -> ServerProcess:
        """Stops this server (if it still runs) and launches the same command again on the same
        crate (port None at the first launch: a new free port); waits for its ready line."""
        if self._launch_args is None:
            raise ServerStartError(
                "this server was not launched by ServerProcess.launch: the "
                "command to restart it is unknown"
            )
        self.stop()
        return type(self).launch(*self._launch_args, deadline=deadline)

    def alive(self) -> bool:
        return self.process.poll() is None

    def stderr(self) -> str:
        """What the server wrote to stderr so far (at most 64 kB)."""
        return _read_stderr(self._stderr)

    def explain(self, e: SolverConnectionError) -> SolverConnectionError:
        """`e` with the exit status and stderr added when the server has died."""
        if self.alive():
            return e
        msg = f"{e} (the server process exited with status {self.process.returncode})"
        err = self.stderr()
        if err:
            msg += f"\nserver stderr:\n{err.rstrip()}"
        return type(e)(msg)

    def wait(self, timeout: float) -> None:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.process.wait(timeout=timeout)

    def stop(self) -> None:
        """Terminate (then kill) the server if it still runs, reap it. Idempotent."""
        self._finalizer()


class _Stale(Exception):
    """The connection closed before any byte of the answer arrived."""


class TcpTransport:
    """One persistent TCP connection (TCP_NODELAY), one JSON line per answer.

    After a timeout, an interrupt or a broken connection the socket is dropped and the next
    request opens a new one; a reused connection the server closed before answering (idle
    timeout) is reopened and the request resent once. `server`: a :class:`ServerProcess` this
    transport owns (Kill and reaped on :meth:`close`; its stderr goes into errors). Requests
    are serialised by a lock.
    """

    name = "tcp"
    mode = "persistent"

    def __init__(
        self,
        host: str,
        port: int,
        *,
        token: str | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        max_response_bytes: int = DEFAULT_MAX_RESPONSE_BYTES,
        server: ServerProcess | None = None,
    ):
        self.host, self.port = host, int(port)
        self.token, self.timeout = token, float(timeout)
        self.max_response_bytes = int(max_response_bytes)
        self.server = server
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._lock = threading.Lock()
        self._closed = False

    @property
    def process(self) -> subprocess.Popen | None:
        """The owned server's Popen (None for a server started elsewhere)."""
        return self.server.process if self.server is not None else None

    def __repr__(self) -> str:
        own = f", pid {self.server.process.pid}" if self.server is not None else ""
        return f"<{type(self).__name__} {self._where()} {self.mode}{own}>"

    def open(self) -> None:
        """Connect now (errors surface here rather than at the first request)."""
        with self._lock:
            if self._sock is None and not self._closed:
                self._sock = self._open(time.monotonic() + self.timeout)

    def request(
        self, request: dict, timeout: float | None = None, expect_answer: bool = True
    ) -> dict:
        if self.token is not None:
            request = {**request, "token": self.token}
        data = json.dumps(request, separators=(",", ":"), allow_nan=False).encode()
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        kill = "Kill" in request
        with self._lock:
            if self._closed:
                raise SolverConnectionError(f"the connection to {self._where()} is closed")
            try:
                text = self._exchange(data, deadline, expect_answer)
            except SolverConnectionError as e:
                raise self._explain(e) from e.__cause__
            if kill:
                self._drop()
        if kill and self.server is not None:
            self.server.wait(5.0)
            self.server.stop()
        if not text and not expect_answer:
            return {}
        try:
            answer = json.loads(text)
        except ValueError as e:
            raise SolverConnectionError(
                f"invalid answer from {self._where()}: {e}: {text[:200]!r}"
            ) from None
        if not isinstance(answer, dict):
            raise SolverConnectionError(f"invalid answer from {self._where()}: {text[:200]!r}")
        return answer

    def restart(self, deadline: float) -> ServerProcess:
        """Relaunch the owned server (stopping it if it still runs) and point this transport at
        the new one; the next request connects to it. SolverConnectionError without an owned
        server or after :meth:`close`; ServerStartError (or OSError) when it cannot start."""
        with self._lock:
            if self._closed:
                raise SolverConnectionError(f"the connection to {self._where()} is closed")
            if self.server is None:
                raise SolverConnectionError(
                    f"the server at {self._where()} was not started by "
                    "this client: it cannot be restarted (reconnect)"
                )
            self._drop()
            self.server = self.server.relaunch(deadline)
            self.host, self.port = self.server.host, self.server.port
            return self.server

    def close(self) -> None:
        """Close the connection; an owned server is stopped (Kill, then terminate / kill) and
        reaped. Idempotent."""
        if self._closed:
            return
        if self.server is not None and self.server.alive():
            with contextlib.suppress(OSError, ValueError):
                self.request({"Kill": 0}, timeout=1.0, expect_answer=False)
        with self._lock:
            self._closed = True
            self._drop()
        if self.server is not None:
            self.server.stop()

    # -- internals ----------------------------------------------------------------------------
    def _exchange(self, data: bytes, deadline: float, expect_answer: bool) -> bytes:
        return self._persistent(data, deadline, expect_answer)

    def _explain(self, e: SolverConnectionError) -> SolverConnectionError:
        return e if self.server is None else self.server.explain(e)

    def _where(self) -> str:
        return f"{self.host}:{self.port}"

    def _open(self, deadline: float) -> socket.socket:
        left = deadline - time.monotonic()
        if left <= 0:
            raise SolverTimeoutError(f"timed out before connecting to {self._where()}")
        try:
            sock = socket.create_connection((self.host, self.port), timeout=left)
        except TimeoutError as e:
            raise SolverTimeoutError(f"cannot connect to {self._where()}: timed out") from e
        except OSError as e:
            raise SolverConnectionError(
                f"cannot connect to {self._where()}: {e.strerror or e} (is the server "
                "running? start it with `cnmpc-gen serve CRATE_DIR`)"
            ) from e
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return sock

    def _drop(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None
        self._buf.clear()

    def _persistent(self, data: bytes, deadline: float, expect_answer: bool) -> bytes:
        for attempt in (0, 1):
            fresh = self._sock is None
            if fresh:
                self._sock = self._open(deadline)
            try:
                try:
                    self._sock.sendall(data)
                except ConnectionError as e:
                    raise _Stale(str(e)) from None
                return self._read_line(deadline)
            except _Stale as e:
                # The server closed the connection (idle timeout, restart) before answering:
                # the request was not executed, so a reused connection is reopened once.
                self._drop()
                if fresh or attempt:
                    if not expect_answer:
                        return b""  # e.g. Kill to a server that exits without answering
                    raise SolverConnectionError(
                        f"connection to {self._where()} closed "
                        "without an answer" + (f" ({e})" if str(e) else "")
                    ) from None
            except SolverConnectionError:
                self._drop()
                raise
            except OSError as e:
                self._drop()
                raise SolverConnectionError(f"connection to {self._where()} failed: {e}") from e
            except BaseException:
                self._drop()  # interrupted: the stream state is unknown
                raise
        raise AssertionError("unreachable")

    def _read_line(self, deadline: float) -> bytes:
        buf, start = self._buf, 0
        while True:
            i = buf.find(b"\n", start)
            if i >= 0:
                line = bytes(buf[:i])
                del buf[: i + 1]
                return line
            start = len(buf)
            if not self._recv_into(self._sock, buf, deadline):
                if not buf:
                    raise _Stale()
                raise SolverConnectionError(
                    f"connection to {self._where()} closed in the middle of an answer"
                )

    def _recv_into(self, sock: socket.socket, buf: bytearray, deadline: float) -> bool:
        """One bounded recv appended to buf; False at EOF. Raises on timeout or size."""
        if len(buf) > self.max_response_bytes:
            raise SolverConnectionError(
                f"answer from {self._where()} is larger than "
                f"max_response_bytes = {self.max_response_bytes}"
            )
        left = deadline - time.monotonic()
        if left <= 0:
            raise SolverTimeoutError(f"no answer from {self._where()} within {self.timeout} s")
        sock.settimeout(left)
        try:
            chunk = sock.recv(min(1 << 16, self.max_response_bytes + 1 - len(buf)))
        except TimeoutError:
            raise SolverTimeoutError(
                f"no answer from {self._where()} within {self.timeout} s"
            ) from None
        except ConnectionError as e:
            if not buf:
                raise _Stale(str(e)) from None
            raise SolverConnectionError(
                f"connection to {self._where()} broken in the middle of an answer: {e}"
            ) from None
        buf += chunk
        return bool(chunk)


class OneShotTcpTransport(TcpTransport):
    """OpEn's framing: connect, send, half-close, read to EOF, for every request (works with
    OpEn servers; answers without a trailing newline are fine)."""

    name = "tcp-oneshot"
    mode = "one-shot"

    def open(self) -> None:
        """Nothing to do: every request connects."""

    def _exchange(self, data: bytes, deadline: float, expect_answer: bool) -> bytes:
        sock = self._open(deadline)
        buf = bytearray()
        try:
            sock.sendall(data)
            sock.shutdown(socket.SHUT_WR)
            while self._recv_into(sock, buf, deadline):
                pass
        except _Stale as e:
            if not expect_answer:
                return b""
            raise SolverConnectionError(
                f"{self._where()} closed the connection without an answer ({e})"
            ) from None
        except SolverConnectionError:
            raise
        except OSError as e:
            raise SolverConnectionError(f"connection to {self._where()} failed: {e}") from e
        finally:
            sock.close()
        if not buf and expect_answer:
            raise SolverConnectionError(f"{self._where()} closed the connection without an answer")
        return bytes(buf).strip()


# -- client -----------------------------------------------------------------------------------
class Solver:
    """A solver reached through a :class:`Transport`: argument checks, packing of p, and one
    result type, :class:`Solution`. :meth:`start` and :meth:`connect` build a TCP transport;
    other transports (in-process, solve-stdin, your own) plug in as ``Solver(transport)``.

    `manifest` (dict, or an object with `.data`) gives the dimensions for the typed
    :meth:`solve`; without it only :meth:`solve_raw` works. One request at a time per
    transport; use one Solver per thread for parallel calls. A TCP server keeps one warm start
    for all its clients.
    """

    def __init__(self, transport: Transport, *, manifest: Mapping | Any | None = None):
        if manifest is not None and not isinstance(manifest, Mapping):
            manifest = manifest.data
        self.transport = transport
        self.manifest = dict(manifest) if manifest is not None else None
        self.dims = Dimensions.from_manifest(manifest) if manifest is not None else None
        self._ids = itertools.count(1)

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def connect(
        cls,
        host: str,
        port: int,
        token: str | None = None,
        compat: bool = False,
        timeout: float = DEFAULT_TIMEOUT,
        *,
        manifest: Mapping | Any | None = None,
        crate_dir: str | os.PathLike | None = None,
        max_response_bytes: int = DEFAULT_MAX_RESPONSE_BYTES,
    ) -> Solver:
        """A running server. `manifest` or `crate_dir` gives the dimensions (see the class).
        In persistent mode the connection is opened now (errors surface here); `compat=True`
        speaks OpEn's one-shot framing (:class:`OneShotTcpTransport`)."""
        if manifest is None and crate_dir is not None:
            manifest = read_manifest(crate_dir)
        kind = OneShotTcpTransport if compat else TcpTransport
        transport = kind(
            host, port, token=token, timeout=timeout, max_response_bytes=max_response_bytes
        )
        transport.open()
        return cls(transport, manifest=manifest)

    @classmethod
    def start(
        cls,
        crate_dir: str | os.PathLike | None = None,
        ip: str = "127.0.0.1",
        port: int | None = None,
        token: str | None = None,
        startup_timeout: float = 10.0,
        *,
        compat: bool = False,
        timeout: float = DEFAULT_TIMEOUT,
        server_args: Sequence[str] = (),
        max_response_bytes: int = DEFAULT_MAX_RESPONSE_BYTES,
        threads: int | None = None,
    ) -> Solver:
        """Run the crate's server binary (never builds) and connect to it.

        `crate_dir` None: the crate this file was vendored into (``python/..``). `port` None:
        a free port chosen by the server. Waits (at most `startup_timeout` s) until Ping
        answers; :meth:`close` (or leaving the ``with`` block) stops the server. `server_args`
        are extra options of the binary, e.g. ``["--read-timeout-ms", "1000"]``. `threads`:
        the server's solver threads (``--threads``; None: the build's default); the answers
        do not depend on it.
        """
        if crate_dir is None:
            crate_dir = Path(__file__).resolve().parent.parent
        if threads is not None:
            server_args = [*server_args, "--threads", str(int(threads))]
        man = read_manifest(crate_dir)
        deadline = time.monotonic() + startup_timeout
        server = ServerProcess.launch(crate_dir, ip, port, token, server_args, deadline)
        try:
            kind = OneShotTcpTransport if compat else TcpTransport
            s = cls(
                kind(
                    server.host,
                    server.port,
                    token=token,
                    timeout=timeout,
                    max_response_bytes=max_response_bytes,
                    server=server,
                ),
                manifest=man,
            )
            s._await_ping(server, deadline)
        except BaseException:
            server.stop()
            raise
        return s

    def _await_ping(self, server: ServerProcess, deadline: float) -> None:
        last: Exception | None = None
        while time.monotonic() < deadline and server.alive():
            try:
                self.ping(timeout=max(0.05, deadline - time.monotonic()))
                return
            except (SolverConnectionError, SolverError) as e:
                last = e
                time.sleep(0.01)
        if not server.alive():
            raise ServerStartError(
                f"server exited with status {server.process.returncode} before answering Ping",
                server.stderr(),
            )
        raise ServerStartError(
            f"server at {server.host}:{server.port} did not answer Ping in time ({last})",
            server.stderr(),
        )

    # -- recovery -----------------------------------------------------------------------------
    def restart(self, startup_timeout: float = 10.0) -> None:
        """Restart the server this Solver started (same binary, crate and options; with
        ``port=None`` a new free port) and wait until it answers Ping. The new server starts
        cold: send an ``initial_guess`` with the next solve (:class:`ResilientController` does).
        SolverConnectionError for a server started elsewhere (use :meth:`reconnect`),
        ServerStartError when it cannot start."""
        restart = getattr(self.transport, "restart", None)
        if restart is None:
            raise SolverConnectionError(
                f"the {self.transport.name} transport cannot restart its solver"
            )
        deadline = time.monotonic() + startup_timeout
        server = restart(deadline)
        self._await_ping(server, deadline)

    def reconnect(self, timeout: float = 10.0, max_delay: float = 1.0) -> float:
        """Ping until the solver answers again: the first retry at once, then after 0.05 s,
        doubling up to `max_delay`, for at most `timeout` s in all (a persistent transport
        reopens its connection). Returns the Ping time in ms; SolverConnectionError naming the
        address, the attempts and the last error when it does not answer in time."""
        deadline = time.monotonic() + timeout
        delay, attempts = 0.05, 0
        while True:
            attempts += 1
            try:
                return self.ping(
                    timeout=max(0.05, min(self._call_timeout(), deadline - time.monotonic()))
                )
            except (SolverConnectionError, SolverError) as e:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise SolverConnectionError(
                        f"{self.transport!r} did not answer Ping within {timeout} s "
                        f"({attempts} attempts): {e}"
                    ) from e
                time.sleep(min(delay, left))
                delay = min(2 * delay, max_delay)

    def recover(self, timeout: float = 10.0) -> str:
        """Make the solver reachable again after a failed call: a server this Solver started
        is restarted unless it is still alive and answers Ping within 1 s; any other solver is
        reconnected (:meth:`reconnect`, bounded backoff). Returns ``"restarted"`` or
        ``"reconnected"``; raises SolverConnectionError / ServerStartError when it cannot."""
        server = getattr(self.transport, "server", None)
        if server is None:
            self.reconnect(timeout)
            return "reconnected"
        if server.alive():
            with contextlib.suppress(SolverConnectionError, SolverError):
                self.ping(timeout=min(1.0, timeout))
                return "reconnected"
        self.restart(timeout)
        return "restarted"

    def _call_timeout(self) -> float:
        return float(getattr(self.transport, "timeout", DEFAULT_TIMEOUT))

    # -- lifetime -----------------------------------------------------------------------------
    def __enter__(self) -> Solver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<Solver {self.transport!r}>"

    def close(self) -> None:
        """Close the transport (a server started by :meth:`start` is stopped and reaped).
        Idempotent."""
        self.transport.close()

    # -- requests -----------------------------------------------------------------------------
    def ping(self, timeout: float | None = None) -> float:
        """Ping the solver; returns the round-trip time in ms."""
        n = next(self._ids)
        t0 = time.perf_counter()
        answer = self._call({"Ping": n}, timeout)
        if answer.get("Pong") != n:
            raise SolverConnectionError(f"unexpected answer to Ping {n}: {answer!r}")
        return (time.perf_counter() - t0) * 1e3

    def kill(self) -> None:
        """Ask the server to exit (Kill). A server started by :meth:`start` is then reaped."""
        self._call({"Kill": next(self._ids)}, expect_answer=False)

    def pack_parameter(
        self, x0: Any, u_prev: Any, x_ref: Any, obstacles: Any = None, disturbance: Any = None
    ) -> Any:
        """p from x0 (Na, 8), u_prev (Na, 3), x_ref (Na, 8) or (Na, 3), up to M obstacle
        rows (ox, oy, oz, r, l) and the disturbance estimate (Na, 3) of an observer (None:
        zeros); ValueError naming the argument on a bad shape or value."""
        return _vector(self._pack(x0, u_prev, x_ref, obstacles, disturbance))

    def solve(
        self,
        x0: Any,
        u_prev: Any,
        x_ref: Any,
        obstacles: Any = None,
        *,
        disturbance: Any = None,
        initial_guess: Any = None,
        cold_start: bool = False,
        initial_lagrange_multipliers: Any = None,
        initial_penalty: float | None = None,
    ) -> Solution:
        """Solve in the problem's terms (see :meth:`pack_parameter`).

        x_ref rows of 3 values are positions: velocity and attitude references are then 0.
        Missing obstacle rows are inactive (all zero). `initial_guess` (z, shape (N, Na, 3)
        or (3 N Na,)) or None for the server's warm start; `cold_start` forgets it.
        """
        d = self._dims()
        p = self._pack(x0, u_prev, x_ref, obstacles, disturbance)
        guess = None
        if initial_guess is not None:
            guess = _array("initial_guess", initial_guess, (d.horizon, d.agents, NU), (d.n_z,))[1]
        return self._solve(p, guess, initial_lagrange_multipliers, initial_penalty, cold_start)

    def solve_raw(
        self,
        p: Any,
        initial_guess: Any = None,
        initial_lagrange_multipliers: Any = None,
        initial_penalty: float | None = None,
        cold_start: bool = False,
    ) -> Solution:
        """Solve with a flat parameter p (layout of docs/protocol.md), OpEn style."""
        d = self.dims
        shp, p = _array("p", p)
        want = (d.n_p,) if d else (len(p),)
        if shp != want:
            raise ValueError(f"p: expected shape {want}, provided {shp}")
        guess = None
        if initial_guess is not None:
            guess = _array("initial_guess", initial_guess, *([(d.n_z,)] if d else []))[1]
        return self._solve(p, guess, initial_lagrange_multipliers, initial_penalty, cold_start)

    # -- internals: packing -------------------------------------------------------------------
    def _dims(self) -> Dimensions:
        if self.dims is None:
            raise RuntimeError(
                "solve() needs the crate's dimensions: pass manifest= or "
                "crate_dir= to Solver.connect(), or use solve_raw(p)"
            )
        return self.dims

    def _pack(
        self, x0: Any, u_prev: Any, x_ref: Any, obstacles: Any, disturbance: Any = None
    ) -> list[float]:
        d = self._dims()
        na, m = d.agents, d.capacity
        extra = sorted(set(d.p_offsets) - {"x0", "u_prev", "x_ref", "obstacles", "disturbance"})
        if extra:
            raise RuntimeError(
                f"parameter blocks {extra} are unknown to this client: use "
                "solve_raw(p) or the client vendored with the crate"
            )
        x0 = _array("x0", x0, (na, NX))[1]
        u_prev = _array("u_prev", u_prev, (na, NU))[1]
        shp, ref = _array("x_ref", x_ref, (na, NX), (na, 3))
        if shp == (na, 3):
            ref = [v for i in range(na) for v in ref[3 * i : 3 * i + 3] + [0.0] * (NX - 3)]
        rows: list[float] = []
        if obstacles is not None:
            shp, rows = _flatten("obstacles", obstacles)
            if shp in ((0,), (0, NO)):
                shp, rows = (0, NO), []
            if len(shp) != 2 or shp[1] != NO:
                raise ValueError(
                    f"obstacles: expected rows of {NO} values (ox, oy, oz, r, l), "
                    f"shape (k, {NO}) with k <= {m}, provided {shp}"
                )
            if shp[0] > m:
                raise ValueError(
                    f"obstacles: {shp[0]} rows provided, the build has room for "
                    f"{m} (obstacles.capacity)"
                )
            _check_finite("obstacles", shp, rows)
            for k in range(shp[0]):
                r, h = rows[NO * k + 3], rows[NO * k + 4]
                if r < 0 or h < 0:
                    raise ValueError(
                        f"obstacles[{k}]: radius and height must be >= 0, "
                        f"provided r = {r!r}, l = {h!r}"
                    )
        blocks = [("x0", x0), ("u_prev", u_prev), ("x_ref", ref), ("obstacles", rows)]
        if disturbance is not None:
            if "disturbance" not in d.p_offsets:
                raise ValueError(
                    "disturbance: this crate's parameter has no disturbance block (built by an "
                    "older cnmpc-gen): rebuild it"
                )
            dist = _array("disturbance", disturbance, (na, ND))[1]
            blocks.append(("disturbance", dist))
        p = [0.0] * d.n_p
        for name, vals in blocks:
            off = d.p_offsets[name]
            p[off : off + len(vals)] = vals
        return p

    def _solve(
        self,
        p: list[float],
        guess: list[float] | None,
        multipliers: Any,
        initial_penalty: float | None,
        cold_start: bool,
    ) -> Solution:
        if cold_start and guess is not None:
            raise ValueError("cold_start=True contradicts an initial_guess")
        run: dict[str, Any] = {"parameter": p}
        if guess is not None:
            run["initial_guess"] = guess
        if multipliers is not None:
            d = self.dims
            run["initial_lagrange_multipliers"] = _array(
                "initial_lagrange_multipliers", multipliers, *([(d.n_f,)] if d else [])
            )[1]
        c = _check_penalty(initial_penalty)
        if c is not None:
            run["initial_penalty"] = c
        if cold_start:
            run["cold_start"] = True
        t0 = time.perf_counter()
        answer = self._call({"Run": run})
        rtt = (time.perf_counter() - t0) * 1e3
        return self._solution(answer, rtt)

    def _solution(self, r: dict, round_trip_ms: float) -> Solution:
        missing = [k for k in OPEN_FIELDS if k not in r]
        if missing:
            raise SolverConnectionError(f"invalid answer to Run: missing {missing}")
        z = r["solution"]
        u0 = inputs = None
        solution = _vector(z)
        if self.dims is not None:
            d = self.dims
            if len(z) != d.n_z:
                raise SolverConnectionError(
                    f"invalid answer to Run: {len(z)} values in solution, expected {d.n_z}"
                )
            shape = (d.horizon, d.agents, NU)
            inputs = solution.reshape(shape) if _np is not None else _reshape(z, shape)
            u0 = inputs[0]
        return Solution(
            exit_status=r["exit_status"],
            num_outer_iterations=r["num_outer_iterations"],
            num_inner_iterations=r["num_inner_iterations"],
            last_problem_norm_fpr=r["last_problem_norm_fpr"],
            delta_y_norm_over_c=r["delta_y_norm_over_c"],
            f2_norm=r.get("f2_norm"),
            f_inf_norm=r.get("f_inf_norm"),
            solve_time_ms=r["solve_time_ms"],
            penalty=r["penalty"],
            cost=r.get("cost"),
            solution=solution,
            lagrange_multipliers=_vector(r["lagrange_multipliers"]),
            violations=r.get("violations"),
            initial_guess_source=r.get("initial_guess_source"),
            num_unreachable=r.get("num_unreachable"),
            num_gradient_evaluations=r.get("num_gradient_evaluations"),
            num_cost_evaluations=r.get("num_cost_evaluations"),
            u0=u0,
            inputs=inputs,
            round_trip_ms=round_trip_ms,
        )

    # -- internals: the transport -------------------------------------------------------------
    def _call(
        self, request: dict, timeout: float | None = None, expect_answer: bool = True
    ) -> dict:
        """One request through the transport. The one place where an answer of type Error
        becomes :class:`SolverError`, whatever the transport."""
        answer = self.transport.request(request, timeout, expect_answer)
        if not isinstance(answer, dict):
            raise SolverConnectionError(
                f"invalid answer from the {self.transport.name} transport: {answer!r:.200}"
            )
        if answer.get("type") == "Error":
            raise SolverError(int(answer.get("code", 0)), str(answer.get("message", "")))
        return answer


# -- surviving a lost solver -----------------------------------------------------------------
class FallbackPlan:
    """The last good plan z and the inputs to fly when no new solution comes.

    :meth:`accept` stores the z solved at step k (its input 0 is applied at k). At a later step
    k + j without a usable solution, :meth:`fallback` returns input j of that plan (the plan
    shifted by j steps), for j = 1 .. N-1; at j = N the plan has run out and it raises
    :class:`FallbackExhaustedError` naming the step: N steps in a row without a solution, the
    flight cannot continue safely. Steps are the controller's own step numbers (any ints that
    grow by one per control period). Holds plain floats: no numpy needed.
    """

    def __init__(self, horizon: int, agents: int):
        if int(horizon) < 1 or int(agents) < 1:
            raise ValueError(f"horizon and agents must be >= 1, provided {horizon}, {agents}")
        self.horizon, self.agents = int(horizon), int(agents)
        self.z: list[float] | None = None
        self.last_good_step: int | None = None
        self.fallback_steps = 0  # steps flown on the fallback, in all

    @property
    def width(self) -> int:
        """Numbers per input of the plan: 3 Na."""
        return NU * self.agents

    def accept(self, z: Any, step: int) -> None:
        """Store the z (3 N Na values, any finite sequence or array) solved at `step`."""
        shp, flat = _array("z", z)
        if len(flat) != self.horizon * self.width:
            raise ValueError(
                f"z: expected {self.horizon * self.width} values (3 N Na), provided shape {shp}"
            )
        self.z, self.last_good_step = flat, int(step)

    def age(self, step: int) -> int | None:
        """Steps since the last good plan (None: no plan)."""
        return None if self.last_good_step is None else int(step) - self.last_good_step

    def remaining(self, step: int) -> int:
        """How many steps from `step` on (included) the plan can still cover."""
        age = self.age(step)
        return 0 if age is None else max(0, min(self.horizon - age, self.horizon - 1))

    def fallback(self, step: int, cause: BaseException | None = None) -> Any:
        """Input (Na, 3) of the shifted plan for `step`; counts the step as flown on the
        fallback. FallbackExhaustedError (chained from `cause`) when the plan has none."""
        age = self.age(step)
        if age is None or not 1 <= age < self.horizon:
            why = (
                "no solution yet, so no plan to fall back on"
                if age is None
                else f"the last solution was at step {self.last_good_step}, {age} steps ago: its "
                f"plan covers {self.horizon - 1} steps (horizon N = {self.horizon})"
            )
            if age is not None and age < 1:
                why = f"step {step} is not after the last solution (step {self.last_good_step})"
            msg = f"step {step}: no usable solution and no fallback input left: {why}"
            if cause is not None:
                msg += f"; last failure: {cause}"
            raise FallbackExhaustedError(msg, int(step), self.last_good_step, cause) from cause
        self.fallback_steps += 1
        return self._rows(self.z[age * self.width : (age + 1) * self.width])

    def guess(self, step: int) -> Any:
        """z for `step`: the plan shifted to start at `step`, its last input repeated to fill
        the horizon (the initial guess for a server that lost its warm start); None without
        a plan or when it has run out."""
        age = self.age(step)
        if age is None or not 0 <= age < self.horizon:
            return None
        w = self.width
        last = self.z[-w:]
        return _vector(self.z[age * w :] + last * age)

    def _rows(self, flat: list[float]) -> Any:
        if _np is not None:
            return _np.array(flat, dtype=float).reshape(self.agents, NU)
        return _reshape(list(flat), (self.agents, NU))


@dataclass(frozen=True)
class ControlStep:
    """What :class:`ResilientController` decided for one step: apply `u0` (Na, 3).
    `recovered`: flown on the fallback plan (`solution` None when the solver gave no answer,
    else its non-finite answer); `error` says why; `recovery` what was done to the solver
    (``"restarted"``, ``"reconnected"``, ``"failed: ..."``) or None."""

    step: int
    u0: Any
    solution: Solution | None
    recovered: bool
    error: str | None = None
    recovery: str | None = None


class ResilientController:
    """A :class:`Solver` that survives losing its server: one step per control period.

    Each :meth:`solve_raw` / :meth:`solve` returns a :class:`ControlStep`. A finite answer is
    applied and becomes the :class:`FallbackPlan`. When the solver gives no answer
    (SolverConnectionError: the server died, hung past the timeout or the network broke) or a
    non-finite one, the step flies the shifted plan's input, and a lost solver is recovered at
    once (:meth:`Solver.recover`: restart a server the Solver started, else reconnect; tried
    again at every later step while it fails). The first solve after a recovery sends the
    shifted plan as ``initial_guess`` (a restarted server starts cold). N steps in a row
    without a solution raise :class:`FallbackExhaustedError`. SolverError (a refused request)
    and ValueError (bad arguments) propagate: they are not faults of the server.

        ctl = ResilientController(Solver.start(crate))
        for k in itertools.count():
            apply(ctl.solve(x0, u_prev, x_ref, obstacles, step=k).u0)
    """

    def __init__(
        self,
        solver: Solver,
        *,
        plan: FallbackPlan | None = None,
        recover: bool = True,
        recover_timeout: float = 5.0,
    ):
        d = solver._dims()
        self.solver = solver
        self.plan = plan if plan is not None else FallbackPlan(d.horizon, d.agents)
        self.recover, self.recover_timeout = recover, float(recover_timeout)
        self.recoveries = 0  # successful recoveries
        self._next_step = 0
        self._lost: BaseException | None = None  # the failure while the solver is lost
        self._send_guess = False

    @property
    def lost(self) -> bool:
        """True while the solver is unreachable (recovery failed or disabled)."""
        return self._lost is not None

    def solve(
        self,
        x0: Any,
        u_prev: Any,
        x_ref: Any,
        obstacles: Any = None,
        *,
        disturbance: Any = None,
        step: int | None = None,
    ) -> ControlStep:
        """One step in the problem's terms (:meth:`Solver.solve`)."""
        p = self.solver.pack_parameter(x0, u_prev, x_ref, obstacles, disturbance)
        return self.solve_raw(p, step)

    def solve_raw(self, p: Any, step: int | None = None) -> ControlStep:
        """One step with the flat parameter p; `step` None: one more than the last call's."""
        k = self._next_step if step is None else int(step)
        self._next_step = k + 1
        recovery = None
        if self._lost is not None and self.recover:  # without recover: just try again
            recovery = self._recover(k)
            if self._lost is not None:
                return self._fallback(k, self._lost, None, recovery)
        guess = self.plan.guess(k) if self._send_guess else None
        try:
            sol = self.solver.solve_raw(p, initial_guess=guess)
        except SolverConnectionError as e:
            self._lost = e
            out = self._fallback(k, e, None, None)  # raises first when the plan has run out
            return ControlStep(k, out.u0, None, True, out.error, self._recover(k))
        self._send_guess = False
        z = sol.solution
        if len(z) == self.plan.horizon * self.plan.width and all(map(math.isfinite, z)):
            self.plan.accept(z, k)
            return ControlStep(k, sol.u0, sol, False, None, recovery)
        return self._fallback(k, None, sol, recovery)

    def _fallback(
        self, k: int, error: BaseException | None, sol: Solution | None, recovery: str | None
    ) -> ControlStep:
        why = (
            f"no answer: {error}"
            if error is not None
            else f"non-finite solution ({sol.exit_status})"
        )
        cause = error if error is not None else RuntimeError(why)
        u0 = self.plan.fallback(k, cause)
        return ControlStep(k, u0, sol, True, why, recovery)

    def _recover(self, k: int) -> str | None:
        if not self.recover:
            return None
        try:
            how = self.solver.recover(self.recover_timeout)
        except (SolverConnectionError, SolverError, ServerStartError, OSError) as e:
            self._lost = e
            return f"failed: {e}"
        self._lost = None
        self._send_guess = True
        self.recoveries += 1
        return how


# -- process helpers --------------------------------------------------------------------------
def _wait_ready(proc: subprocess.Popen, deadline: float, stderr: Any) -> tuple[str, int]:
    """Reads the server's ready line: (host, port) it listens on."""
    lines: list[str] = []
    done = threading.Event()

    def pump() -> None:  # reads stdout to its end so the server never blocks on it
        with proc.stdout:
            for raw in proc.stdout:
                if not done.is_set():
                    lines.append(raw.decode(errors="replace"))
                    if READY_MARK in lines[-1]:
                        done.set()
        done.set()

    threading.Thread(target=pump, name="cnmpc-server-stdout", daemon=True).start()
    while not done.wait(0.005):
        if time.monotonic() > deadline:
            raise ServerStartError(
                "server did not report that it is listening in time", _read_stderr(stderr)
            )
    ready = [ln for ln in lines if READY_MARK in ln]
    if not ready:
        proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        raise ServerStartError(
            f"server exited with status {proc.returncode} before listening", _read_stderr(stderr)
        )
    addr = ready[0].split(READY_MARK, 1)[1].strip()
    host, _, port = addr.rpartition(":")
    host = host.strip("[]")
    return {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(host, host), int(port)


def _read_stderr(f: Any) -> str:
    """What the server wrote to stderr so far (at most 64 kB, without moving its offset)."""
    if f is None or f.closed:
        return ""
    try:
        return os.pread(f.fileno(), 1 << 16, 0).decode(errors="replace")
    except (AttributeError, OSError):
        return ""


def _reap(proc: subprocess.Popen, stderr: Any) -> None:
    """Stops `proc` (terminate, then kill) and waits for it; closes its stderr file."""
    try:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    finally:
        if stderr is not None:
            stderr.close()
