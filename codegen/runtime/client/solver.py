"""The client's :class:`Solver` (argument checks, packing of p, one result type) and its
result, :class:`Solution`."""

from __future__ import annotations

import contextlib
import itertools
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from .arrays import check_penalty, checked, np, reshape, vector
from .errors import ServerStartError, SolverConnectionError, SolverError
from .manifest import Dimensions, read_manifest
from .parameter import pack
from .process import ServerProcess
from .protocol import RunAnswer, run_answer_bytes
from .status import CONVERGED, is_usable
from .transport import (
    DEFAULT_MAX_RESPONSE_BYTES,
    DEFAULT_TIMEOUT,
    OneShotTcpTransport,
    TcpTransport,
    Transport,
)


def answer_limit(manifest: Mapping[str, Any] | None) -> int:
    """The default `max_response_bytes` of a Solver on a crate with this manifest: room for
    its largest answer (:func:`~.protocol.run_answer_bytes`), at least
    :data:`~.transport.DEFAULT_MAX_RESPONSE_BYTES` (also without a manifest)."""
    if manifest is None:
        return DEFAULT_MAX_RESPONSE_BYTES
    need = run_answer_bytes(int(manifest["n_z"]), int(manifest["n_f"]))
    return max(DEFAULT_MAX_RESPONSE_BYTES, need)


@dataclass(frozen=True, kw_only=True)
class Solution(RunAnswer):
    """One solve: the answer (:class:`~.protocol.RunAnswer`; its extensions are None when the
    server is a plain OpEn server), `solution` and `lagrange_multipliers` as float vectors.

    `solution` is z (time-major, docs/protocol.md); `inputs` the same numbers as (N, Na, 3)
    and `u0` = inputs[0], the inputs to apply now (Na, 3) (numpy views of `solution`; None
    without the crate's dimensions); `round_trip_ms` the client's wall time for the call.
    """

    u0: Any = field(repr=False)
    inputs: Any = field(repr=False)
    round_trip_ms: float

    @property
    def converged(self) -> bool:
        """True when the solver reports `Converged`."""
        return self.exit_status == CONVERGED

    @property
    def usable(self) -> bool:
        """True when the plan is to be applied (and replaces the warm start): `Converged`,
        `ConvergedUnreachable` (converged on every term the inputs can still influence;
        `num_unreachable` others, e.g. fixed by the measured state, stay violated) and
        `Infeasible` (no plan meets the planning constraints from this state; this is the
        least-violating one found, `num_violated` terms left up to `max_depth` deep)."""
        return is_usable(self.exit_status)


class Solver:
    """A solver reached through a :class:`Transport`: argument checks, packing of p, and one
    result type, :class:`Solution`. :meth:`start` and :meth:`connect` build a TCP transport;
    other transports (in-process, solve-stdin, your own) plug in as ``Solver(transport)``.

    `manifest` (the crate's manifest.json as a mapping) gives the dimensions for the typed
    :meth:`solve`; without it only :meth:`solve_raw` works. One request at a time per
    transport; use one Solver per thread for parallel calls. A TCP server keeps one warm start
    for all its clients.
    """

    def __init__(self, transport: Transport, *, manifest: Mapping[str, Any] | None = None):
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
        manifest: Mapping[str, Any] | None = None,
        crate_dir: str | os.PathLike | None = None,
        max_response_bytes: int | None = None,
    ) -> Solver:
        """A running server. `manifest` or `crate_dir` gives the dimensions (see the class).
        In persistent mode the connection is opened now (errors surface here); `compat=True`
        speaks OpEn's one-shot framing (:class:`OneShotTcpTransport`). `max_response_bytes`
        None: :func:`answer_limit` of the manifest."""
        if manifest is None and crate_dir is not None:
            manifest = read_manifest(crate_dir)
        kind = OneShotTcpTransport if compat else TcpTransport
        limit = answer_limit(manifest) if max_response_bytes is None else max_response_bytes
        transport = kind(host, port, token=token, timeout=timeout, max_response_bytes=limit)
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
        max_response_bytes: int | None = None,
        threads: int | None = None,
    ) -> Solver:
        """Run the crate's server binary (never builds) and connect to it.

        `crate_dir` None: the crate this package was vendored into (its ``python/``'s parent).
        `port` None: a free port chosen by the server. Waits (at most `startup_timeout` s) until
        Ping answers; :meth:`close` (or leaving the ``with`` block) stops the server. `server_args`
        are extra options of the binary, e.g. ``["--read-timeout-ms", "1000"]``. `threads`:
        the server's solver threads (``--threads``; None: the build's default); the answers
        do not depend on it. `max_response_bytes` None: :func:`answer_limit` of the crate.
        """
        if crate_dir is None:
            crate_dir = Path(__file__).resolve().parent.parent.parent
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
                    max_response_bytes=(
                        answer_limit(man) if max_response_bytes is None else max_response_bytes
                    ),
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
        self,
        x0: Any,
        u_prev: Any,
        x_ref: Any,
        obstacles: Any = None,
        disturbance: Any = None,
        *,
        obstacle_velocity: Any = None,
        inactive: Any = None,
        reference_trajectory: Any = None,
    ) -> Any:
        """p from x0 (Na, 8), u_prev (Na, 3), x_ref (Na, 8) or (Na, 3), up to M obstacle
        rows (ox, oy, oz, r, l) or (ox, oy, oz, r, l, vx, vy), the disturbance estimate
        (Na, 3) of an observer (None: zeros), up to M obstacle velocity rows (vx, vy; None:
        still; not with 7-value rows), the inactive flags (Na values 0/1 or bools; None: all
        active) and, in a trajectory build, the reference window (N+1, Na, 8) or positions
        (N+1, Na, 3) (velocities by central differences over Ts; None: zeros; x_ref may then
        be None: row N is sent). ValueError naming the argument on a bad shape or value."""
        return vector(
            pack(
                self._dims(),
                x0,
                u_prev,
                x_ref,
                obstacles,
                disturbance,
                obstacle_velocity=obstacle_velocity,
                inactive=inactive,
                reference_trajectory=reference_trajectory,
            )
        )

    def solve(
        self,
        x0: Any,
        u_prev: Any,
        x_ref: Any,
        obstacles: Any = None,
        *,
        disturbance: Any = None,
        obstacle_velocity: Any = None,
        inactive: Any = None,
        reference_trajectory: Any = None,
        initial_guess: Any = None,
        cold_start: bool = False,
        initial_lagrange_multipliers: Any = None,
        initial_penalty: float | None = None,
        multipliers: bool = True,
    ) -> Solution:
        """Solve in the problem's terms (see :meth:`pack_parameter`).

        x_ref rows of 3 values are positions: velocity and attitude references are then 0.
        Missing obstacle rows are inactive (all zero). `initial_guess` (z, shape (N, Na, 3)
        or (3 N Na,)) or None for the server's warm start; `cold_start` forgets it.
        `multipliers=False`: the answer leaves them out (``omit_multipliers``; the
        Solution's `lagrange_multipliers` is empty): at scale they are most of its bytes,
        and the server carries them for its warm start anyway.
        """
        d = self._dims()
        p = pack(
            d,
            x0,
            u_prev,
            x_ref,
            obstacles,
            disturbance,
            obstacle_velocity=obstacle_velocity,
            inactive=inactive,
            reference_trajectory=reference_trajectory,
        )
        guess = None
        if initial_guess is not None:
            shape = (d.horizon, d.agents, d.nu)
            guess = checked("initial_guess", initial_guess, shape, (d.n_z,))[1]
        return self._solve(
            p, guess, initial_lagrange_multipliers, initial_penalty, cold_start, multipliers
        )

    def solve_raw(
        self,
        p: Any,
        initial_guess: Any = None,
        initial_lagrange_multipliers: Any = None,
        initial_penalty: float | None = None,
        cold_start: bool = False,
        multipliers: bool = True,
    ) -> Solution:
        """Solve with a flat parameter p (layout of docs/protocol.md), OpEn style
        (`multipliers`: as in :meth:`solve`)."""
        d = self.dims
        shp, p = checked("p", p)
        want = (d.n_p,) if d else (len(p),)
        if shp != want:
            raise ValueError(f"p: expected shape {want}, provided {shp}")
        guess = None
        if initial_guess is not None:
            guess = checked("initial_guess", initial_guess, *([(d.n_z,)] if d else []))[1]
        return self._solve(
            p, guess, initial_lagrange_multipliers, initial_penalty, cold_start, multipliers
        )

    # -- internals: packing -------------------------------------------------------------------
    def _dims(self) -> Dimensions:
        if self.dims is None:
            raise RuntimeError(
                "solve() needs the crate's dimensions: pass manifest= or "
                "crate_dir= to Solver.connect(), or use solve_raw(p)"
            )
        return self.dims

    def _solve(
        self,
        p: list[float],
        guess: list[float] | None,
        multipliers: Any,
        initial_penalty: float | None,
        cold_start: bool,
        want_multipliers: bool = True,
    ) -> Solution:
        if cold_start and guess is not None:
            raise ValueError("cold_start=True contradicts an initial_guess")
        run: dict[str, Any] = {"parameter": p}
        if guess is not None:
            run["initial_guess"] = guess
        if multipliers is not None:
            d = self.dims
            run["initial_lagrange_multipliers"] = checked(
                "initial_lagrange_multipliers", multipliers, *([(d.n_f,)] if d else [])
            )[1]
        c = check_penalty(initial_penalty)
        if c is not None:
            run["initial_penalty"] = c
        if cold_start:
            run["cold_start"] = True
        if not want_multipliers:
            run["omit_multipliers"] = True
        t0 = time.perf_counter()
        answer = self._call({"Run": run})
        rtt = (time.perf_counter() - t0) * 1e3
        return self._solution(answer, rtt)

    def _solution(self, answer: dict, round_trip_ms: float) -> Solution:
        r = RunAnswer.from_dict(answer)
        z = r.solution
        u0 = inputs = None
        solution = vector(z)
        if self.dims is not None:
            d = self.dims
            if len(z) != d.n_z:
                raise SolverConnectionError(
                    f"invalid answer to Run: {len(z)} values in solution, expected {d.n_z}"
                )
            shape = (d.horizon, d.agents, d.nu)
            inputs = solution.reshape(shape) if np is not None else reshape(z, shape)
            u0 = inputs[0]
        values = {f.name: getattr(r, f.name) for f in fields(RunAnswer)}
        values.update(solution=solution, lagrange_multipliers=vector(r.lagrange_multipliers))
        return Solution(**values, u0=u0, inputs=inputs, round_trip_ms=round_trip_ms)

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
