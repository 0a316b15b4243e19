"""The crate's server binary as a child process: started, waited for, explained, reaped."""

from __future__ import annotations

import contextlib
import os
import subprocess
import tempfile
import threading
import time
import weakref
from collections.abc import Sequence
from typing import Any

from .errors import ServerStartError, SolverConnectionError
from .manifest import server_command

#: How :meth:`ServerProcess.launch` was called: (crate_dir, ip, port, token, server_args).
LaunchArgs = tuple[str | os.PathLike, str | None, int | None, str | None, tuple[str, ...]]
#: What the server prints once it listens: "cnmpc-gen server ... listening on HOST:PORT".
READY_MARK = " listening on "


class ServerProcess:
    """A server binary run by :meth:`Solver.start`: its `process` (Popen), the address it
    listens on and its stderr. Reaped by :meth:`stop`, at garbage collection or at exit."""

    def __init__(
        self,
        process: subprocess.Popen,
        stderr: Any,
        host: str,
        port: int,
        launch_args: LaunchArgs | None = None,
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


def _wait_ready(proc: subprocess.Popen, deadline: float, stderr: Any) -> tuple[str, int]:
    """Reads the server's ready line: (host, port) it listens on."""
    lines: list[str] = []
    done = threading.Event()

    out = proc.stdout
    assert out is not None  # launched with stdout=PIPE

    def pump() -> None:  # reads stdout to its end so the server never blocks on it
        with out:
            for raw in out:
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
