"""In-process solver: the crate's C ABI (``libcnmpc_solver.so``) through ctypes.

:class:`InProcessSolver` has the TCP client's API (``solve``, ``solve_raw``,
``pack_parameter``, ``ping``, ``close``, context manager) and returns the client's
:class:`~codegen.runtime.client.Solution`; it *is* a
:class:`codegen.runtime.client.Solver` whose transport is a function call instead of a
socket, so argument checks, errors (``ValueError`` for bad arguments,
:class:`~codegen.runtime.client.SolverError` with OpEn's codes from the solver) and the result
type are the client's own.

    with InProcessSolver("generated/formation_4") as s:
        sol = s.solve(x0=x0, u_prev=u_prev, x_ref=x_ref, obstacles=[(3, 0, 1, 0.8, 10)])

Warm start as the server: a call without ``initial_guess`` starts from the previous solution
shifted by one step (``cold_start=True`` forgets it), but per object, not per process.

Threads: each object owns one solver handle and serialises its calls with a lock; the GIL is
released during a solve, so several objects on several threads solve in parallel.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import sys
import tempfile
import weakref
from ctypes import POINTER, c_char_p, c_double, c_int32, c_size_t, c_uint32, c_uint64, c_void_p
from pathlib import Path
from typing import Any

import numpy as np

from codegen.runtime.client import Solution, SolverConnectionError, SolverError, read_manifest
from codegen.runtime.client import Solver as _ClientSolver

__all__ = ["ABI_VERSION", "InProcessError", "InProcessSolver", "Solution", "SolverError",
           "library_path"]

#: The C ABI version this binding speaks (CNMPC_ABI_VERSION of the header).
ABI_VERSION = 2
STATUS_NAMES = ("Converged", "NotConvergedIterations", "NotConvergedOutOfTime",
                "NotConvergedNotFiniteComputation", "ConvergedUnreachable")
NOT_FINITE = 3
ERR_SOLVER = 2000


class InProcessError(RuntimeError):
    """The crate's shared library is missing, cannot be loaded or does not match its manifest."""


class _Report(ctypes.Structure):
    """`cnmpc_report` of the header."""

    _fields_ = [("exit_status", c_int32), ("num_unreachable", c_uint32),
                ("num_outer_iterations", c_uint64), ("num_inner_iterations", c_uint64),
                ("last_problem_norm_fpr", c_double), ("delta_y_norm_over_c", c_double),
                ("f2_norm", c_double), ("f_inf_norm", c_double), ("cost", c_double),
                ("penalty", c_double), ("solve_time_ms", c_double),
                ("violations", c_double * 3)]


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
    "cnmpc_solve_with": (c_int32, [c_void_p, _DP, c_size_t, _DP, c_size_t, c_double, _DP,
                                   c_size_t, POINTER(_Report)]),
    "cnmpc_multipliers": (c_int32, [c_void_p, _DP, c_size_t]),
    "cnmpc_set_max_time_ms": (c_int32, [c_void_p, c_double]),
    "cnmpc_reset_warm_start": (c_int32, [c_void_p]),
    "cnmpc_cold_start": (c_int32, [_DP, c_size_t]),
    "cnmpc_shift_warm_start": (c_int32, [_DP, c_size_t]),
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
        raise InProcessError(f"{path} is missing: the crate was built without the C ABI "
                             "(crate-type cdylib); rebuild it with this cnmpc-gen "
                             f"(cnmpc-gen build PROBLEM.yaml --out {crate_dir})")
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
    for name, (restype, argtypes) in _SIGNATURES.items():
        fn = getattr(lib, name, None)
        if fn is None:
            raise InProcessError(f"{path} has no function {name}: rebuild the crate")
        fn.restype, fn.argtypes = restype, argtypes
    facts = {"ABI version": (lib.cnmpc_abi_version(), ABI_VERSION),
             "sizeof(cnmpc_report)": (lib.cnmpc_report_size(), ctypes.sizeof(_Report)),
             "n_z": (lib.cnmpc_nz(), man["n_z"]), "n_p": (lib.cnmpc_np(), man["n_p"]),
             "n_f": (lib.cnmpc_nf(), man["n_f"]),
             "problem hash": (lib.cnmpc_problem_hash().decode(), man["problem_hash"])}
    for what, (have, want) in facts.items():
        if have != want:
            raise InProcessError(f"{path} does not match its manifest: {what} is {have!r}, "
                                 f"expected {want!r} (rebuild the crate)")
    _LOADED.setdefault(key, man["problem_hash"])
    return lib


def _ptr(a: np.ndarray) -> Any:
    return a.ctypes.data_as(_DP)


class InProcessSolver(_ClientSolver):
    """The solver of a built crate, loaded into this process (see the module docstring).

    `max_time_ms`: per-solve time limit; "build" keeps the problem file's, None removes it.
    A call cannot be interrupted (the client's `timeout` does not apply); the solver's own time
    limit bounds it.
    """

    def __init__(self, crate_dir: str | os.PathLike, *, max_time_ms: float | None | str = "build"):
        man = read_manifest(crate_dir)
        super().__init__("in-process", 0, manifest=man)
        self.crate_dir = Path(crate_dir)
        self.library = library_path(crate_dir, man)
        self._lib = _load(self.library, man)
        handle = self._lib.cnmpc_solver_new()
        if not handle:
            raise InProcessError("cnmpc_solver_new failed")
        self._handle = handle
        self._finalizer = weakref.finalize(self, self._lib.cnmpc_solver_free, handle)
        d = self.dims
        self._p = np.zeros(d.n_p)
        self._z = np.zeros(d.n_z)
        self._y0 = np.zeros(d.n_f)
        self._y = np.zeros(d.n_f)
        self._last = np.zeros(d.n_z)
        self._has_last = False
        self._report = _Report()
        if max_time_ms != "build":
            self.set_max_time(max_time_ms)

    @classmethod
    def connect(cls, *args: Any, **kwargs: Any) -> InProcessSolver:
        raise TypeError("InProcessSolver loads the library itself: use InProcessSolver(crate_dir)")

    @classmethod
    def start(cls, *args: Any, **kwargs: Any) -> InProcessSolver:
        raise TypeError("InProcessSolver loads the library itself: use InProcessSolver(crate_dir)")

    def __repr__(self) -> str:
        return f"<InProcessSolver {self.library}{' closed' if self._closed else ''}>"

    def set_max_time(self, max_time_ms: float | None) -> None:
        """Time limit per solve in ms (> 0), or None for no limit."""
        ms = 0.0 if max_time_ms is None else float(max_time_ms)
        if max_time_ms is not None and not ms > 0:
            raise ValueError(f"max_time_ms: must be > 0 or None, provided {max_time_ms!r}")
        with self._lock:
            self._check_open()
            self._check(self._lib.cnmpc_set_max_time_ms(self._handle, ms))

    def reset_warm_start(self) -> None:
        """Forget the previous solution (and carried multipliers): the next call without a
        guess starts cold."""
        with self._lock:
            self._check_open()
            self._has_last = False
            self._check(self._lib.cnmpc_reset_warm_start(self._handle))

    # -- the transport: a function call -------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise SolverConnectionError("this InProcessSolver is closed")

    def _check(self, code: int) -> None:
        if code != 0:
            raise SolverError(code, self._lib.cnmpc_last_error(self._handle).decode(
                errors="replace"))

    def _request(self, request: dict, timeout: float | None = None,
                 expect_answer: bool = True) -> dict:
        with self._lock:
            self._check_open()
            if "Ping" in request:
                return {"Pong": request["Ping"]}
            if "Kill" in request:
                return {}
            return self._run(request["Run"])

    def _run(self, run: dict) -> dict:
        lib, d = self._lib, self.dims
        self._p[:] = run["parameter"]
        guess = run.get("initial_guess")
        if guess is not None:
            self._z[:] = guess
            self._check(lib.cnmpc_reset_warm_start(self._handle))  # as the server
            source = "client"
        elif self._has_last and not run.get("cold_start", False):
            self._z[:] = self._last
            lib.cnmpc_shift_warm_start(_ptr(self._z), d.n_z)
            source = "warm"
        else:
            lib.cnmpc_cold_start(_ptr(self._z), d.n_z)
            self._check(lib.cnmpc_reset_warm_start(self._handle))  # as the server
            source = "cold"
        y0 = run.get("initial_lagrange_multipliers")
        if y0 is not None:
            self._y0[:] = y0
        r = self._report
        code = lib.cnmpc_solve_with(self._handle, _ptr(self._p), d.n_p, _ptr(self._z), d.n_z,
                                    run.get("initial_penalty") or 0.0,
                                    None if y0 is None else _ptr(self._y0), d.n_f,
                                    ctypes.byref(r))
        if code == ERR_SOLVER:
            self._has_last = False  # as the server: a failed solver starts afresh
        self._check(code)
        self._check(lib.cnmpc_multipliers(self._handle, _ptr(self._y), d.n_f))
        if r.exit_status != NOT_FINITE:
            self._last[:] = self._z
            self._has_last = True
        obstacle, separation, rate = r.violations
        return {
            "exit_status": STATUS_NAMES[r.exit_status],
            "num_outer_iterations": r.num_outer_iterations,
            "num_inner_iterations": r.num_inner_iterations,
            "last_problem_norm_fpr": r.last_problem_norm_fpr,
            "delta_y_norm_over_c": r.delta_y_norm_over_c,
            "f2_norm": r.f2_norm,
            "f_inf_norm": r.f_inf_norm,
            "solve_time_ms": r.solve_time_ms,
            "penalty": r.penalty,
            "num_unreachable": r.num_unreachable,
            "solution": self._z.copy(),
            "lagrange_multipliers": self._y.copy(),
            "cost": r.cost,
            "violations": {"obstacle": obstacle, "separation": separation, "rate": rate},
            "initial_guess_source": source,
        }

