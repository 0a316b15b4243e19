"""One flight -> one table row; runs in the workers (local processes or Dask).

A worker needs neither a Rust toolchain nor the source checkout: the crate's shared library
and manifest travel as a :class:`CrateBlob` (bytes keyed by the crate's content hash) and are
unpacked once per worker into a temporary folder (:func:`materialize`); the flight uses the
in-process transport (no server, no port). Every figure is recomputed in NumPy from the log
(:func:`codegen.report.summary.summarize`). A flight that raises becomes a ``failed`` row with
its error; the batch goes on.
"""

from __future__ import annotations

import json
import os
import socket
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from codegen.backend.manifest import MANIFEST_NAME
from codegen.experiments.campaign.matrix import Flight
from codegen.experiments.campaign.world import world_figures
from codegen.report.summary import summarize
from codegen.runtime.client import CONVERGED_UNREACHABLE, INFEASIBLE, is_usable, read_manifest
from codegen.sim.controllers import open_controller
from codegen.sim.log import SimLog


@dataclass(frozen=True)
class CrateBlob:
    """What a worker needs of a built crate: relative path -> bytes, keyed by content hash."""

    problem_hash: str
    files: dict[str, bytes]


def crate_blob(crate_dir: str | Path) -> CrateBlob:
    """The manifest and the shared library (``libraries.cdylib``) of a built crate."""
    from codegen.runtime.inproc import library_path

    crate_dir = Path(crate_dir)
    man = read_manifest(crate_dir)
    lib = library_path(crate_dir, man)
    rel = lib.relative_to(crate_dir.resolve()).as_posix()
    return CrateBlob(
        man["problem_hash"],
        {MANIFEST_NAME: (crate_dir / MANIFEST_NAME).read_bytes(), rel: lib.read_bytes()},
    )


#: Crates unpacked by this process: problem hash -> folder.
_UNPACKED: dict[str, Path] = {}


def cache_root() -> Path:
    """Where workers unpack crates (``$CNMPC_CAMPAIGN_CACHE`` or the temp folder)."""
    return Path(
        os.environ.get("CNMPC_CAMPAIGN_CACHE") or Path(tempfile.gettempdir()) / "cnmpc-gen-crates"
    )


def materialize(blob: CrateBlob) -> Path:
    """The blob as a crate folder on this worker (unpacked once per hash, atomically)."""
    if blob.problem_hash in _UNPACKED:
        return _UNPACKED[blob.problem_hash]
    root = cache_root()
    dest = root / blob.problem_hash[:32]
    if not all((dest / rel).is_file() for rel in blob.files):
        root.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.", dir=root))
        for rel, data in blob.files.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(data)
        try:
            os.replace(tmp, dest)
        except OSError:  # another process unpacked it first
            import shutil

            shutil.rmtree(tmp, ignore_errors=True)
    _UNPACKED[blob.problem_hash] = dest
    return dest


@dataclass
class FlightResult:
    """A flight's row and, when it flew, its log (the parent keeps the worst ones)."""

    row: dict[str, Any]
    log: SimLog | None = None
    traceback: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def figures(log: SimLog, spec: Any) -> dict[str, Any]:
    """The row's figures of merit, from the log alone (NumPy): the solver's from the summary,
    safety and tracking from :func:`codegen.experiments.campaign.world.world_figures`."""
    s = summarize(log, spec)
    sol = s["solver"]
    status = np.asarray(log.exit_status, dtype=object)
    k = max(len(status), 1)
    recovered = getattr(log, "recovered", None)
    # The solves' work (machine-independent); None for controllers that do not report it.
    grads = None if log.grad_evaluations is None else np.asarray(log.grad_evaluations, float)
    return {
        "steps": log.steps,
        # active agents only, obstacles at their true positions, trajectory points (world.py)
        **world_figures(log, spec),
        "solve_ms_mean": sol["mean_ms"],
        "solve_ms_p99": sol["p99_ms"],
        "solve_ms_max": sol["max_ms"],
        "steps_over_deadline": sol["steps_over_deadline"],
        "grad_evals_mean": float(np.mean(grads))
        if grads is not None and grads.size
        else float("nan"),
        "grad_evals_max": float(np.max(grads))
        if grads is not None and grads.size
        else float("nan"),
        "not_converged_share": float(sum(not is_usable(str(x)) for x in status) / k)
        if len(status)
        else 0.0,
        "unreachable_share": float(sum(x == CONVERGED_UNREACHABLE for x in status) / k)
        if len(status)
        else 0.0,
        "infeasible_share": float(sum(x == INFEASIBLE for x in status) / k) if len(status) else 0.0,
        "recovered_steps": int(np.sum(recovered)) if recovered is not None else 0,
        "sim_s": float(log.wall_time_s),
        "transport": log.transport,
        "versions": json.dumps(log.versions, sort_keys=True),
        "build_hash": str(log.crate.get("problem_hash") or ""),
    }


def base_row(flight: Flight, problem: str) -> dict[str, Any]:
    """The row's identity columns (those of a failed flight too)."""
    k = flight.key
    return {
        "problem": problem,
        "variant": flight.variant.label,
        "variant_json": flight.variant.as_json(),
        "variant_hash": k.variant_hash,
        "scenario": k.scenario,
        "agents": k.agents,
        "seed": k.seed,
        "controller": k.controller,
        "plant": k.plant,
        "flight_id": flight.flight_id,
        "r_safety_m": flight.r_safety,
        "replay": flight.replay,
        "build_hash": flight.crate_hash or "",
    }


#: Solver threads of a campaign flight (flights run side by side, one per core).
FLIGHT_THREADS = 1


def _open(flight: Flight, crate_dir: Path | None):
    assert flight.spec is not None  # flights with a spec error never get here
    crate = flight.key.controller == "crate"
    if crate and crate_dir is None:
        raise RuntimeError("no crate was shipped with this flight")
    # One thread per flight: a campaign runs flights side by side on the cores (and the
    # flight does not depend on the thread count).
    solver = open_controller(
        flight.spec,
        flight.key.controller,
        transport="inproc",
        crate_dir=crate_dir,
        threads=FLIGHT_THREADS,
    )
    return solver, crate_dir if crate else None


def fly(flight: Flight, problem: str, blob: CrateBlob | None) -> FlightResult:
    """Fly one flight; a failed row (status ``failed``, ``error``) when anything raises."""
    from codegen.sim.loop import simulate

    t0 = time.perf_counter()
    row = base_row(flight, problem)
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    try:
        if flight.error:
            raise RuntimeError(flight.error)
        crate_dir = materialize(blob) if blob is not None else None
        solver, cdir = _open(flight, crate_dir)
        assert flight.spec is not None
        with solver:
            log = simulate(
                flight.spec,
                cdir,
                solver,
                steps=flight.steps,
                seed=flight.key.seed,
                log_predictions=flight.log_predictions,
            )
        row.update(figures(log, flight.spec), status="ok", error="")
        res = FlightResult(row, log)
    except Exception as e:  # noqa: BLE001 (a failed flight is a row, not a crash)
        row.update(status="failed", error=f"{type(e).__name__}: {e}")
        res = FlightResult(row, None, traceback.format_exc())
    row["wall_s"] = time.perf_counter() - t0
    row["finished_at"] = time.time()
    return res


def run_batch(flights: list[Flight], problem: str, blob: CrateBlob | None) -> list[FlightResult]:
    """Fly a batch of flights (one crate) one after the other: the unit of work of a worker."""
    return [fly(f, problem, blob) for f in flights]


__all__ = [
    "CrateBlob",
    "FlightResult",
    "base_row",
    "cache_root",
    "crate_blob",
    "figures",
    "fly",
    "materialize",
    "run_batch",
]
