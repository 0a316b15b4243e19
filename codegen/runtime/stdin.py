"""A transport over the crate's `solve-stdin` binary (no network, no C ABI).

:class:`StdinTransport` answers the request dicts of docs/protocol.md (Ping / Run / Kill) by
writing one line per Run to one long-lived `solve-stdin` process, so warm starts carry over as
in a controller. Plug it into the client's ``Solver`` (or ``open_solver("stdin", crate_dir)``),
which checks arguments, raises ``SolverError`` for error answers and returns ``Solution``.

The line format is documented at the top of templates/crate/src/bin/solve_stdin.rs (and in
docs/protocol.md, "solve-stdin"). The answer has the server's fields, except:
`lagrange_multipliers` is ``[]`` and `delta_y_norm_over_c` is ``0.0`` (solve-stdin does not
print them), the work counters are absent (the Solution gets None); `initial_guess_source` is
derived here the way the binary chooses its guess; `cold_start` restarts the process
(solve-stdin has no per-line cold start). A Run with `initial_lagrange_multipliers` or
`initial_penalty` is refused (error 1000): the binary cannot take them. The request
`timeout` does not apply (the solver's time limit bounds a solve).
"""

from __future__ import annotations

import os
import subprocess
import tempfile
import threading
import weakref
from pathlib import Path
from typing import Any

from codegen.backend.manifest import Manifest, binary_path
from codegen.runtime.client import (
    ERR_INVALID_ARGUMENT,
    RUN_MEMBERS,
    RunAnswer,
    SolverConnectionError,
    error_answer,
)

__all__ = ["StdinTransport"]

#: The numbers of an OK line after `OK status outer inner`: norm_fpr f_inf f2 cost penalty
#: solve_time_s v_obs v_sep v_rate num_unreachable num_violated max_depth, then z.
_Z_COLUMN = 12


def _stop(proc: subprocess.Popen, stderr: Any) -> None:
    """Close stdin (solve-stdin exits at EOF), wait, kill if needed; close its stderr file."""
    try:
        if proc.poll() is None:
            try:
                if proc.stdin is not None:
                    proc.stdin.close()
                proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait()
    finally:
        if proc.stdout is not None:
            proc.stdout.close()
        stderr.close()


class StdinTransport:
    """`solve-stdin` of a built crate behind the Transport protocol (see the module docstring).

    `no_time_limit`: run the binary with ``--no-time-limit``; `threads`: with ``--threads``
    (None: the build's default).
    """

    name = "stdin"

    def __init__(
        self,
        crate_dir: str | os.PathLike,
        no_time_limit: bool = False,
        threads: int | None = None,
    ):
        self.crate_dir = Path(crate_dir)
        self.manifest = Manifest.load(self.crate_dir)
        exe = binary_path(self.crate_dir, self.manifest, "solve-stdin")
        if not exe.is_file():
            raise FileNotFoundError(
                f"{exe} is missing: build the crate first (cnmpc-gen build "
                f"PROBLEM.yaml --out {crate_dir})"
            )
        self._args = [str(exe)] + (["--no-time-limit"] if no_time_limit else [])
        if threads is not None:
            self._args += ["--threads", str(int(threads))]
        self._n_z = self.manifest.data["n_z"]
        self._lock = threading.Lock()
        self._closed = False
        self._spawn()

    def _spawn(self) -> None:
        """A fresh solve-stdin process: no previous solution, no carried multipliers."""
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 (closed by _stop)
        try:
            self.process = subprocess.Popen(
                self._args,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._stderr,
                text=True,
                bufsize=1,
            )
        except BaseException:
            self._stderr.close()
            raise
        self._finalizer = weakref.finalize(self, _stop, self.process, self._stderr)
        self._has_previous = False  # as the binary: set by the first successful solve

    def __repr__(self) -> str:
        return f"<StdinTransport {self.crate_dir} pid {self.process.pid}>"

    def request(
        self, request: dict, timeout: float | None = None, expect_answer: bool = True
    ) -> dict:
        with self._lock:
            if self._closed:
                raise SolverConnectionError(f"{self!r} is closed")
            if "Kill" in request:
                self._closed = True
                self._finalizer()
                return {"Killed": request["Kill"]}
            if self.process.poll() is not None:
                raise self._died()
            if "Ping" in request:
                return {"Pong": request["Ping"]}
            if "Run" in request:
                return self._run(request["Run"])
            return error_answer(ERR_INVALID_ARGUMENT, f"unknown request kind: {sorted(request)}")

    def close(self) -> None:
        """Stop the process (EOF on its stdin, then kill). Idempotent."""
        with self._lock:
            self._closed = True
        self._finalizer()

    # -- internals ----------------------------------------------------------------------------
    def _died(self) -> SolverConnectionError:
        self.process.poll()
        msg = f"solve-stdin exited (status {self.process.returncode})"
        try:
            err = os.pread(self._stderr.fileno(), 1 << 16, 0).decode(errors="replace")
        except (OSError, ValueError):
            err = ""
        return SolverConnectionError(msg + (f"\nstderr:\n{err.rstrip()}" if err else ""))

    def _run(self, run: dict) -> dict:
        unknown = sorted(set(run) - RUN_MEMBERS)
        if unknown:
            return error_answer(ERR_INVALID_ARGUMENT, f"unknown member {unknown[0]!r} of Run")
        for key in ("initial_lagrange_multipliers", "initial_penalty"):
            if run.get(key) is not None:
                return error_answer(
                    ERR_INVALID_ARGUMENT,
                    f"the stdin transport cannot send {key} (solve-stdin takes "
                    "p and an initial guess only)",
                )
        guess, cold = run.get("initial_guess"), bool(run.get("cold_start"))
        if guess is not None and cold:
            return error_answer(
                ERR_INVALID_ARGUMENT, "cold_start together with an initial_guess is contradictory"
            )
        if cold:
            # No per-line cold start in solve-stdin: a fresh process starts cold (hover guess,
            # zero multipliers), exactly as the server's cold_start.
            self._finalizer()
            self._spawn()
        if guess is not None:
            source = "client"
        elif not self._has_previous:
            source = "cold"
        else:
            source = "warm"
        values = list(run["parameter"]) + ([] if guess is None else list(guess))
        try:
            pin, pout = self.process.stdin, self.process.stdout
            assert pin is not None and pout is not None  # both are PIPEs
            pin.write(" ".join(repr(float(v)) for v in values) + "\n")
            pin.flush()
            line = pout.readline()
        except OSError as e:
            raise self._died() from e
        if not line:
            raise self._died()
        tok = line.split()
        if tok[0] == "ERR":
            return error_answer(int(tok[1]), " ".join(tok[2:]))
        try:
            num = [float(t) for t in tok[4:]]
            counts = [int(t) for t in tok[13:15]]  # num_unreachable, num_violated
        except ValueError:
            num, counts = [], []
        z = num[_Z_COLUMN:]
        if tok[0] != "OK" or len(z) != self._n_z or len(counts) != 2:
            raise SolverConnectionError(f"invalid answer from solve-stdin: {line[:200]!r}")
        self._has_previous = True
        return RunAnswer(
            exit_status=tok[1],
            num_outer_iterations=int(tok[2]),
            num_inner_iterations=int(tok[3]),
            last_problem_norm_fpr=num[0],
            delta_y_norm_over_c=0.0,  # not printed by solve-stdin
            f2_norm=num[2],
            f_inf_norm=num[1],
            solve_time_ms=num[5] * 1e3,
            penalty=num[4],
            solution=z,
            lagrange_multipliers=[],  # not printed by solve-stdin
            cost=num[3],
            violations={"obstacle": num[6], "separation": num[7], "rate": num[8]},
            initial_guess_source=source,
            num_unreachable=counts[0],
            num_violated=counts[1],
            max_depth=num[11],
        ).to_dict()
