"""Transports: how a :class:`~.solver.Solver` reaches a solver (the :class:`Transport`
protocol), and the two TCP ones, persistent and OpEn's one-shot framing."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import threading
import time
from dataclasses import KW_ONLY, dataclass
from typing import Protocol

from .errors import SolverConnectionError, SolverTimeoutError
from .process import ServerProcess

#: Seconds allowed for each call (connect + send + answer) unless told otherwise.
DEFAULT_TIMEOUT = 10.0
#: Largest answer accepted, in bytes (a solution of 9 agents is about 100 kB); a Solver on a
#: crate raises it to the crate's largest answer (``answer_limit``: from 201 agents on).
DEFAULT_MAX_RESPONSE_BYTES = 16 << 20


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


class _Stale(Exception):
    """The connection closed before any byte of the answer arrived."""


@dataclass(eq=False, repr=False)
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

    host: str
    port: int
    _: KW_ONLY
    token: str | None = None
    timeout: float = DEFAULT_TIMEOUT
    max_response_bytes: int = DEFAULT_MAX_RESPONSE_BYTES
    server: ServerProcess | None = None

    def __post_init__(self) -> None:
        self.port, self.timeout = int(self.port), float(self.timeout)
        self.max_response_bytes = int(self.max_response_bytes)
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
            sock = self._sock
            fresh = sock is None
            if sock is None:
                sock = self._sock = self._open(deadline)
            try:
                try:
                    sock.sendall(data)
                except ConnectionError as e:
                    raise _Stale(str(e)) from None
                return self._read_line(sock, deadline)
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

    def _read_line(self, sock: socket.socket, deadline: float) -> bytes:
        buf, start = self._buf, 0
        while True:
            i = buf.find(b"\n", start)
            if i >= 0:
                line = bytes(buf[:i])
                del buf[: i + 1]
                return line
            start = len(buf)
            if not self._recv_into(sock, buf, deadline):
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
                f"max_response_bytes = {self.max_response_bytes} (raise it: "
                "Solver.start(..., max_response_bytes=N) or Solver.connect(..., "
                "max_response_bytes=N); or leave the multipliers out of the answers: "
                "solve(..., multipliers=False))"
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
