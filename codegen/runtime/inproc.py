"""In-process transport: the crate's C ABI (``libcnmpc_solver.so``) through ctypes.

:class:`InProcessTransport` answers the request dicts of docs/protocol.md (Ping / Run / Kill)
with a function call instead of a socket; plug it into the client's
:class:`~codegen.runtime.client.Solver`, which does the argument checks (``ValueError``), turns
error answers into :class:`~codegen.runtime.client.SolverError` (OpEn's codes) and returns its
:class:`~codegen.runtime.client.Solution`:

    with Solver(InProcessTransport("generated/formation_4"), manifest=...) as s:
    with open_solver("inproc", "generated/formation_4") as s:      # the same
        sol = s.solve(x0=x0, u_prev=u_prev, x_ref=x_ref, obstacles=[(3, 0, 1, 0.8, 10)])

Warm start as the server: a Run without ``initial_guess`` starts from the previous solution
shifted by one step (``cold_start`` forgets it), but per transport, not per process.

Threads: each transport owns one solver handle and serialises its calls with a lock; the GIL
is released during a solve, so several transports on several threads solve in parallel.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import sys
import tempfile
import threading
import weakref
from ctypes import POINTER, c_char_p, c_double, c_int32, c_size_t, c_uint32, c_uint64, c_void_p
from pathlib import Path
from typing import Any

import numpy as np

from codegen.errors import InProcessError
from codegen.runtime.client import (
    ERR_INITIAL_GUESS,
    ERR_INVALID_ARGUMENT,
    ERR_MULTIPLIERS,
    ERR_PARAMETER,
    RunAnswer,
    Solver,
    SolverConnectionError,
    SolverError,
    error_answer,
    read_manifest,
)

__all__ = ["ABI_VERSION", "InProcessError", "InProcessSolver", "InProcessTransport", "library_path"]

#: The C ABI version this binding speaks (CNMPC_ABI_VERSION of the header). Older crates are
#: refused with a message to rebuild them: the warm-start policy lives only in the crate
#: (``cnmpc_solve_next``), so no older policy is kept here.
ABI_VERSION = 7


class _Report(ctypes.Structure):
    """`cnmpc_report` of the header."""

    _fields_ = [
        ("exit_status", c_int32),
        ("num_unreachable", c_uint32),
        ("num_outer_iterations", c_uint64),
        ("num_inner_iterations", c_uint64),
        ("last_problem_norm_fpr", c_double),
        ("delta_y_norm_over_c", c_double),
        ("f2_norm", c_double),
        ("f_inf_norm", c_double),
        ("cost", c_double),
        ("penalty", c_double),
        ("solve_time_ms", c_double),
        ("violations", c_double * 3),
        ("initial_guess_source", c_int32),
        ("num_gradient_evaluations", c_uint64),
        ("num_cost_evaluations", c_uint64),
        ("num_violated", c_uint32),
        ("max_depth", c_double),
    ]


_DP = POINTER(c_double)
_SIGNATURES: dict[str, tuple[Any, list]] = {
    "cnmpc_abi_version": (c_uint32, []),
    "cnmpc_report_size": (c_size_t, []),
    "cnmpc_problem_hash": (c_char_p, []),
    "cnmpc_nz": (c_size_t, []),
    "cnmpc_np": (c_size_t, []),
    "cnmpc_nf": (c_size_t, []),
    "cnmpc_solver_new": (c_void_p, []),
    "cnmpc_solver_free": (c_int32, [c_void_p]),
    "cnmpc_last_error": (c_char_p, [c_void_p]),
    "cnmpc_multipliers": (c_int32, [c_void_p, _DP, c_size_t]),
    "cnmpc_set_max_time_ms": (c_int32, [c_void_p, c_double]),
    "cnmpc_set_threads": (c_int32, [c_void_p, c_uint32]),
    "cnmpc_threads": (c_int32, [c_void_p, ctypes.POINTER(c_uint32)]),
    "cnmpc_reset_warm_start": (c_int32, [c_void_p]),
    "cnmpc_cold_start": (c_int32, [_DP, c_size_t]),
    "cnmpc_exit_status_name": (c_char_p, [c_int32]),
    "cnmpc_guess_source_name": (c_char_p, [c_int32]),
    "cnmpc_estimate": (
        c_int32,
        [c_void_p, _DP, c_size_t, _DP, c_size_t, _DP, c_size_t, _DP, c_size_t],
    ),
    "cnmpc_reset_estimator": (c_int32, [c_void_p]),
    "cnmpc_solve_next": (
        c_int32,
        [
            c_void_p,
            _DP,
            c_size_t,
            _DP,
            c_size_t,
            c_double,
            _DP,
            c_size_t,
            c_int32,
            _DP,
            c_size_t,
            c_void_p,
        ],
    ),
}


def _library_name() -> str:
    if sys.platform == "darwin":
        return "libcnmpc_solver.dylib"
    if sys.platform == "win32":
        return "cnmpc_solver.dll"
    return "libcnmpc_solver.so"


def library_path(crate_dir: str | os.PathLike, manifest: dict | None = None) -> Path:
    """Absolute path of the crate's shared library (cdylib); InProcessError if not built."""
    man = read_manifest(crate_dir) if manifest is None else manifest
    rel = (man.get("libraries") or {}).get("cdylib")
    if rel is None:
        rel = Path("target") / (man.get("target") or "") / "release" / _library_name()
    path = (Path(crate_dir) / rel).resolve()
    if not path.is_file():
        raise InProcessError(
            f"{path} is missing: the crate was built without the C ABI "
            "(crate-type cdylib); rebuild it with this cnmpc-gen "
            f"(cnmpc-gen build PROBLEM.yaml --out {crate_dir})"
        )
    return path


#: Libraries loaded by this process: path -> problem hash. The dynamic loader hands back the
#: library already loaded from a path even after a rebuild replaced the file there, so a
#: rebuilt crate is loaded from a private copy instead.
_LOADED: dict[str, str] = {}


def _dlopen_fresh(path: Path) -> ctypes.CDLL:
    """Load the file at `path` itself, not an earlier library loaded from the same path."""
    fd, tmp = tempfile.mkstemp(prefix="cnmpc_solver_", suffix=path.suffix)
    os.close(fd)
    try:
        shutil.copyfile(path, tmp)
        return ctypes.CDLL(tmp)
    finally:
        os.unlink(tmp)  # the mapping stays valid after the file is gone


def _load(path: Path, man: dict) -> ctypes.CDLL:
    key = str(path)
    try:
        stale = key in _LOADED and _LOADED[key] != man.get("problem_hash")
        lib = _dlopen_fresh(path) if stale else ctypes.CDLL(key)
    except OSError as e:
        target = man.get("target")
        hint = f" (the crate was built for {target}, not this machine)" if target else ""
        raise InProcessError(f"cannot load {path}: {e}{hint}") from e
    abi = lib.cnmpc_abi_version()
    if abi != ABI_VERSION:
        raise InProcessError(
            f"{path} speaks C ABI version {abi}, this cnmpc-gen {ABI_VERSION} (rebuild the "
            "crate with this cnmpc-gen: cnmpc-gen build PROBLEM.yaml --force)"
        )
    for name, (restype, argtypes) in _SIGNATURES.items():
        fn = getattr(lib, name, None)
        if fn is None:
            raise InProcessError(f"{path} has no function {name}: rebuild the crate")
        fn.restype, fn.argtypes = restype, argtypes
    facts = {
        "sizeof(cnmpc_report)": (lib.cnmpc_report_size(), ctypes.sizeof(_Report)),
        "n_z": (lib.cnmpc_nz(), man["n_z"]),
        "n_p": (lib.cnmpc_np(), man["n_p"]),
        "n_f": (lib.cnmpc_nf(), man["n_f"]),
        "problem hash": (lib.cnmpc_problem_hash().decode(), man["problem_hash"]),
    }
    for what, (have, want) in facts.items():
        if have != want:
            raise InProcessError(
                f"{path} does not match its manifest: {what} is {have!r}, "
                f"expected {want!r} (rebuild the crate)"
            )
    _LOADED.setdefault(key, man["problem_hash"])
    return lib


def _ptr(a: np.ndarray) -> Any:
    return a.ctypes.data_as(_DP)


class InProcessTransport:
    """The solver of a built crate, loaded into this process (see the module docstring).

    `max_time_ms`: per-solve time limit; "build" keeps the problem file's, None removes it.
    `threads`: threads per solve (1 to 64); None keeps the build's default (``solver.threads``,
    or chosen by size). The answers do not depend on it. A call cannot be interrupted (the
    request `timeout` does not apply); the solver's own time limit bounds it.
    """

    name = "inproc"

    def __init__(
        self,
        crate_dir: str | os.PathLike,
        *,
        max_time_ms: float | None | str = "build",
        threads: int | None = None,
    ):
        man = read_manifest(crate_dir)
        self.crate_dir = Path(crate_dir)
        self.manifest = man
        self.library = library_path(crate_dir, man)
        self._lib = _load(self.library, man)
        handle = self._lib.cnmpc_solver_new()
        if not handle:
            raise InProcessError("cnmpc_solver_new failed")
        self._handle = handle
        self._finalizer = weakref.finalize(self, self._lib.cnmpc_solver_free, handle)
        self._n = {
            "parameter": man["n_p"],
            "initial_guess": man["n_z"],
            "initial_lagrange_multipliers": man["n_f"],
        }
        self._p = np.zeros(man["n_p"])
        self._z = np.zeros(man["n_z"])
        self._y0 = np.zeros(man["n_f"])
        self._y = np.zeros(man["n_f"])
        self._report = _Report()
        self._guess = np.zeros(man["n_z"])
        self._lock = threading.Lock()
        self._closed = False
        if not isinstance(max_time_ms, str):
            self.set_max_time(max_time_ms)
        if threads is not None:
            self.set_threads(threads)

    def __repr__(self) -> str:
        return f"<InProcessTransport {self.library}{' closed' if self._closed else ''}>"

    def set_max_time(self, max_time_ms: float | None) -> None:
        """Time limit per solve in ms (> 0), or None for no limit."""
        ms = 0.0 if max_time_ms is None else float(max_time_ms)
        if max_time_ms is not None and not ms > 0:
            raise ValueError(f"max_time_ms: must be > 0 or None, provided {max_time_ms!r}")
        with self._lock:
            self._check_open()
            self._raise(self._lib.cnmpc_set_max_time_ms(self._handle, ms))

    def set_threads(self, threads: int) -> None:
        """Solve on `threads` threads (started now, not during a solve). The answers are
        bit-identical for any number. The crate checks the range (1 to 64) and its error names
        the setting; a non-integer is a ValueError."""
        if isinstance(threads, bool) or not isinstance(threads, int | np.integer):
            raise ValueError(f"threads: must be an integer, provided {threads!r}")
        n = int(threads) if 0 <= threads < 2**32 else 0
        with self._lock:
            self._check_open()
            self._raise(self._lib.cnmpc_set_threads(self._handle, n))

    @property
    def threads(self) -> int:
        """The number of threads solves use."""
        n = c_uint32(0)
        with self._lock:
            self._check_open()
            self._raise(self._lib.cnmpc_threads(self._handle, ctypes.byref(n)))
        return int(n.value)

    def reset_warm_start(self) -> None:
        """Forget the previous solution (and carried multipliers): the next Run without a
        guess starts cold."""
        with self._lock:
            self._check_open()
            self._raise(self._lib.cnmpc_reset_warm_start(self._handle))

    def estimate(self, x_prev: Any, u: Any, x_meas: Any) -> np.ndarray:
        """One update of the crate's disturbance observer (``cnmpc_estimate``, the same filter
        as :class:`codegen.runtime.estimator.DisturbanceEstimator`): previous measured state
        (Na, 8), input applied since (Na, 3), state measured now (Na, 8) -> estimate (Na, 3).
        SolverError with the crate's message on bad input."""
        na = self.manifest["agents"]
        bufs = [np.ascontiguousarray(v, dtype=float).reshape(-1) for v in (x_prev, u, x_meas)]
        d = np.zeros(na * 3)
        with self._lock:
            self._check_open()
            self._raise(
                self._lib.cnmpc_estimate(
                    self._handle,
                    *(a for b in bufs for a in (_ptr(b), b.size)),
                    _ptr(d),
                    d.size,
                )
            )
        return d.reshape(na, 3)

    def reset_estimator(self) -> None:
        """Back to d = 0 and the observer's initial variance."""
        with self._lock:
            self._check_open()
            self._raise(self._lib.cnmpc_reset_estimator(self._handle))

    def close(self) -> None:
        """Free the solver handle. Idempotent."""
        with self._lock:
            self._closed = True
        self._finalizer()

    def request(
        self, request: dict, timeout: float | None = None, expect_answer: bool = True
    ) -> dict:
        with self._lock:
            self._check_open()
            if "Ping" in request:
                return {"Pong": request["Ping"]}
            if "Kill" in request:
                return {"Killed": request["Kill"]}
            if "Run" in request:
                return self._run(request["Run"])
            return error_answer(ERR_INVALID_ARGUMENT, f"unknown request kind: {sorted(request)}")

    # -- internals ----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise SolverConnectionError(f"{self!r}: this in-process solver is closed")

    def _message(self) -> str:
        return self._lib.cnmpc_last_error(self._handle).decode(errors="replace")

    def _raise(self, code: int) -> None:
        """For the transport's own calls (not requests): SolverError on a non-zero code."""
        if code != 0:
            raise SolverError(code, self._message())

    def _run(self, run: dict) -> dict:
        for key, n in self._n.items():
            v = run.get(key)
            if v is not None and len(v) != n:
                code = {"parameter": ERR_PARAMETER, "initial_guess": ERR_INITIAL_GUESS}.get(
                    key, ERR_MULTIPLIERS
                )
                return error_answer(
                    code, f'wrong length of "{key}": provided {len(v)}, expected {n}'
                )
        self._p[:] = run["parameter"]
        y0 = run.get("initial_lagrange_multipliers")
        if y0 is not None:
            self._y0[:] = y0
        code, source = self._solve_next(run, y0 is not None)
        omit = bool(run.get("omit_multipliers"))  # the answer leaves them out (protocol.md)
        if code == 0 and not omit:
            code = self._lib.cnmpc_multipliers(self._handle, _ptr(self._y), self._y.size)
        if code != 0:
            return error_answer(code, self._message())
        r = self._report
        obstacle, separation, rate = r.violations
        return RunAnswer(
            exit_status=self._lib.cnmpc_exit_status_name(r.exit_status).decode(),
            num_outer_iterations=r.num_outer_iterations,
            num_inner_iterations=r.num_inner_iterations,
            last_problem_norm_fpr=r.last_problem_norm_fpr,
            delta_y_norm_over_c=r.delta_y_norm_over_c,
            f2_norm=r.f2_norm,
            f_inf_norm=r.f_inf_norm,
            solve_time_ms=r.solve_time_ms,
            penalty=r.penalty,
            num_unreachable=r.num_unreachable,
            num_violated=r.num_violated,
            max_depth=r.max_depth,
            num_gradient_evaluations=r.num_gradient_evaluations,
            num_cost_evaluations=r.num_cost_evaluations,
            solution=self._z.copy(),
            lagrange_multipliers=np.zeros(0) if omit else self._y.copy(),
            cost=r.cost,
            violations={"obstacle": obstacle, "separation": separation, "rate": rate},
            initial_guess_source=source,
        ).to_dict()

    def _solve_next(self, run: dict, with_multipliers: bool) -> tuple[int, str]:
        """One MPC step through the crate's own warm-start policy (``cnmpc_solve_next``,
        docs/protocol.md "Warm start"): solve into self._z / self._report. Returns (code,
        initial_guess_source)."""
        lib, z = self._lib, self._z
        guess = run.get("initial_guess")
        if guess is not None:
            self._guess[:] = guess
        code = lib.cnmpc_solve_next(
            self._handle,
            _ptr(self._p),
            self._p.size,
            None if guess is None else _ptr(self._guess),
            z.size,
            run.get("initial_penalty") or 0.0,
            _ptr(self._y0) if with_multipliers else None,
            self._y0.size,
            1 if run.get("cold_start") else 0,
            _ptr(z),
            z.size,
            ctypes.byref(self._report),
        )
        if code != 0:
            return code, ""
        return code, lib.cnmpc_guess_source_name(self._report.initial_guess_source).decode()


def InProcessSolver(
    crate_dir: str | os.PathLike,
    *,  # noqa: N802 (reads as a class)
    max_time_ms: float | None | str = "build",
    threads: int | None = None,
) -> Solver:
    """``Solver(InProcessTransport(crate_dir, max_time_ms=..., threads=...), manifest=...)``."""
    transport = InProcessTransport(crate_dir, max_time_ms=max_time_ms, threads=threads)
    return Solver(transport, manifest=transport.manifest)
