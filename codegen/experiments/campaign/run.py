"""Running a planned campaign: builds, scheduling on an executor, the table, kept logs.

:func:`run_campaign` builds every crate the remaining flights need (one per distinct content
hash, into ``crates_root/<hash[:16]>``, so variants never overwrite a crate in use), then
creates the output folder and keeps ``2 x slots`` batches in flight on the executor; every
finished batch becomes one part file of the table at once. The logs of the worst flights
(``keep_worst``) and a ``failure.json`` of every failed one go to ``DIR/logs/<flight_id>/``.
The library reports progress through callbacks and never prints.
"""

from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from codegen.experiments import no_bar
from codegen.experiments.campaign import results
from codegen.experiments.campaign.executor import Executor, open_executor
from codegen.experiments.campaign.flight import FlightResult, base_row, crate_blob, run_batch
from codegen.experiments.campaign.matrix import Campaign, Flight
from codegen.sim.log import LOG_NAME, SimLog

#: progress(done, failed, total) after every finished batch of this run.
Progress = Callable[[int, int, int], None]
#: build_progress(index, count, crate_dir, seconds, cached) after every crate.
BuildProgress = Callable[[int, int, Path, float, bool], None]
#: flights_bar(total, where): a context yielding the ``progress`` callback of one run; `where`
#: is the executor's description, e.g. "2 local workers".
FlightsBar = Callable[[int, str], AbstractContextManager[Progress | None]]
DEFAULT_CRATES = Path("generated") / "crates"
FAILURE_NAME = "failure.json"


@dataclass
class CampaignResult:
    """What a run did, with the timing figures of its flying phase."""

    out_dir: Path
    total: int  #: flights in the matrix
    skipped: int  #: already in the table
    ran: int
    failed: int  #: failed in this run
    failed_in_table: int  #: failed rows of the matrix in the table after the run
    fly_s: float  #: wall time of the flying phase
    worker_s: float  #: sum of the flights' wall times in the workers
    sim_s: float  #: sum of the flights' simulate() times
    slots: int
    logs_kept: list[str]

    @property
    def flights_per_minute(self) -> float:
        return 60.0 * self.ran / self.fly_s if self.fly_s > 0 else 0.0

    @property
    def overhead(self) -> float:
        """(slots x flying wall time) / (sum of simulate() times) - 1: the campaign's cost
        per flight beyond the flight itself, as a share of the flight."""
        return self.slots * self.fly_s / self.sim_s - 1.0 if self.sim_s > 0 else math.nan


def pending_flights(
    campaign: Campaign, out_dir: str | Path, force: bool = False, retry_failed: bool = False
) -> list[Flight]:
    """The flights still to fly: all with ``force``, else those whose key is not in the table
    (with ``retry_failed``, failed rows count as missing)."""
    if force:
        return list(campaign.flights)
    rows = results.read_table(out_dir).select([*results.KEY_COLUMNS, "status"]).to_pylist()
    have = {results.key_of(r) for r in rows if not (retry_failed and r["status"] == "failed")}
    return [f for f in campaign.flights if f.key.as_tuple() not in have]


def build_crates(
    campaign: Campaign,
    flights: list[Flight],
    crates_root: str | Path,
    progress: BuildProgress | None = None,
) -> dict[str, Path]:
    """Build (or find cached) every crate ``flights`` need: content hash -> crate folder."""
    from codegen.backend.build import build

    need = sorted({f.crate_hash for f in flights if f.crate_hash is not None})
    out: dict[str, Path] = {}
    for i, h in enumerate(need):
        t0 = time.perf_counter()
        res = build(campaign.crate_specs[h], Path(crates_root) / h[:16])
        out[h] = res.crate_dir
        if progress is not None:
            progress(i + 1, len(need), res.crate_dir, time.perf_counter() - t0, res.cached)
    return out


def batches(flights: list[Flight], size: int) -> list[list[Flight]]:
    """Flights in batches of one crate each (IPOPT flights one by one: they are slow)."""
    groups: dict[tuple, list[Flight]] = {}
    for f in flights:
        groups.setdefault((f.crate_hash or "", f.key.controller), []).append(f)
    out = []
    for (_, ctrl), fs in groups.items():
        n = 1 if ctrl == "ipopt" else size
        out += [fs[i : i + n] for i in range(0, len(fs), n)]
    return out


def _sort_key(row: dict[str, Any]) -> tuple[float, float]:
    m = row.get("safety_margin_m")
    m = math.inf if m is None or not math.isfinite(m) else m
    e = row.get("tail_error_max_m")
    e = 0.0 if e is None or not math.isfinite(e) else e
    return (m, -e)


def worst_rows(rows: list[dict[str, Any]], k: int) -> list[dict[str, Any]]:
    """The k worst flown flights: smallest safety margin (min separation - r_safety, or
    obstacle clearance, whichever is smaller; negative = a violation), then largest tail
    error."""
    ok = [r for r in rows if r.get("status") == "ok"]
    return sorted(ok, key=_sort_key)[:k]


def _write_failure(out_dir: Path, res: FlightResult) -> None:
    d = out_dir / results.LOGS / res.row["flight_id"]
    d.mkdir(parents=True, exist_ok=True)
    (d / FAILURE_NAME).write_text(
        json.dumps({**res.row, "traceback": res.traceback}, indent=2, default=str) + "\n"
    )


def _write_replay(log: SimLog, folder: Path) -> None:
    """replay.html next to a kept log, when plotly (the `view` extra) is installed."""
    try:
        from codegen.report.replay import write_replay

        write_replay(log, folder)
    except ImportError:
        pass  # the report then links the log only


def _keep_logs(
    out_dir: Path, candidates: dict[str, SimLog], keep: int, matrix_ids: set[str]
) -> list[str]:
    """Save the logs of the table's ``keep`` worst flights (those flown in this run come from
    ``candidates``); drop the logs of flights of this matrix that are no longer among them."""
    worst = [r["flight_id"] for r in worst_rows(results.read_rows(out_dir), keep)]
    logs = out_dir / results.LOGS
    for fid in worst:
        if fid in candidates:
            candidates[fid].save(logs / fid)
            _write_replay(candidates[fid], logs / fid)
    if logs.is_dir():
        for d in logs.iterdir():
            if d.name in matrix_ids and d.name not in worst and (d / LOG_NAME).is_file():
                if (d / FAILURE_NAME).is_file():
                    (d / LOG_NAME).unlink()
                else:
                    shutil.rmtree(d, ignore_errors=True)
    return [f for f in worst if (logs / f / LOG_NAME).is_file()]


def _lost(batch: list[Flight], problem: str, err: BaseException) -> list[FlightResult]:
    """Failed rows for a batch whose worker was lost (after the executor's retries)."""
    out = []
    for f in batch:
        row = base_row(f, problem)
        row.update(
            status="failed",
            error=f"worker lost: {type(err).__name__}: {err}",
            finished_at=time.time(),
        )
        out.append(FlightResult(row))
    return out


@dataclass(frozen=True)
class RunOptions:
    """How a campaign is flown: which flights (all with ``force``, failed rows again with
    ``retry_failed``), how many worst logs are kept, and the flights per task (None: auto)."""

    force: bool = False
    retry_failed: bool = False
    keep_worst: int = 10
    batch_size: int | None = None


def run_campaign(
    campaign: Campaign,
    out_dir: str | Path,
    executor: Executor,
    crates_root: str | Path = DEFAULT_CRATES,
    options: RunOptions = RunOptions(),
    progress: Progress | None = None,
    build_progress: BuildProgress | None = None,
) -> CampaignResult:
    """Fly the campaign's missing flights (all with ``options.force``) on ``executor`` into
    ``out_dir``; see the module docstring. Ctrl-C keeps every finished batch (and the worst
    logs so far)."""
    out_dir = Path(out_dir)
    force, retry_failed = options.force, options.retry_failed
    keep_worst, batch_size = options.keep_worst, options.batch_size
    todo = pending_flights(campaign, out_dir, force, retry_failed)
    crates = build_crates(campaign, todo, crates_root, build_progress)
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = [f.key.as_tuple() for f in campaign.flights]
    if force:
        results.drop_keys(out_dir, keys)
    elif retry_failed:
        results.drop_keys(out_dir, keys, failed_only=True)
    size = batch_size or max(1, min(8, math.ceil(len(todo) / (executor.slots * 4))))
    work = iter(batches(todo, size))
    shared: dict[str, Any] = {}
    pending: dict[Any, list[Flight]] = {}
    candidates: dict[str, tuple[tuple, SimLog]] = {}
    done = failed = 0
    worker_s = sim_s = 0.0

    def submit_next() -> bool:
        batch = next(work, None)
        if batch is None:
            return False
        h = batch[0].crate_hash
        if h is not None and h not in shared:
            shared[h] = executor.share(crate_blob(crates[h]))
        fut = executor.submit(run_batch, batch, campaign.problem, shared.get(h) if h else None)
        pending[fut] = batch
        return True

    t0 = time.perf_counter()
    try:
        while len(pending) < 2 * executor.slots and submit_next():
            pass
        while pending:
            finished, _ = executor.wait_first(list(pending))
            for fut in finished:
                batch = pending.pop(fut)
                try:
                    res = fut.result()
                except Exception as e:  # noqa: BLE001 (a lost worker: failed rows)
                    res = _lost(batch, campaign.problem, e)
                results.write_part(out_dir, [r.row for r in res])
                for r in res:
                    done += 1
                    worker_s += r.row.get("wall_s") or 0.0
                    sim_s += r.row.get("sim_s") or 0.0
                    if r.row["status"] != "ok":
                        failed += 1
                        _write_failure(out_dir, r)
                    elif r.log is not None and keep_worst > 0:
                        candidates[r.row["flight_id"]] = (_sort_key(r.row), r.log)
                if len(candidates) > keep_worst:
                    best = sorted(candidates.items(), key=lambda kv: kv[1][0])[:keep_worst]
                    candidates = dict(best)
                if progress is not None:
                    progress(done, failed, len(todo))
                submit_next()
    finally:
        fly_s = time.perf_counter() - t0
        kept = _keep_logs(
            out_dir,
            {k: v[1] for k, v in candidates.items()},
            keep_worst,
            {f.flight_id for f in campaign.flights},
        )
    rows = results.read_table(out_dir).select([*results.KEY_COLUMNS, "status"]).to_pylist()
    matrix = set(keys)
    failed_in_table = sum(
        1 for r in rows if r["status"] == "failed" and results.key_of(r) in matrix
    )
    return CampaignResult(
        out_dir,
        len(campaign.flights),
        len(campaign.flights) - len(todo),
        done,
        failed,
        failed_in_table,
        fly_s,
        worker_s,
        sim_s,
        executor.slots,
        kept,
    )


def fly_campaign(
    campaign: Campaign,
    out_dir: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    crates_root: str | Path | None = None,
    options: RunOptions = RunOptions(),
    flights_bar: FlightsBar | None = None,
    build_progress: BuildProgress | None = None,
) -> CampaignResult:
    """:func:`run_campaign` on ``workers`` local processes or the Dask cluster at
    ``scheduler`` (:func:`open_executor`), inside ``flights_bar(flights, executor
    description)``; the executor is closed afterwards, also on failure. ``crates_root``
    None: DEFAULT_CRATES."""
    executor = open_executor(workers, scheduler)
    try:
        with (flights_bar or no_bar)(len(campaign.flights), executor.description) as progress:
            return run_campaign(
                campaign,
                out_dir,
                executor,
                DEFAULT_CRATES if crates_root is None else crates_root,
                options,
                progress,
                build_progress,
            )
    finally:
        executor.close()


__all__ = [
    "DEFAULT_CRATES",
    "FAILURE_NAME",
    "BuildProgress",
    "CampaignResult",
    "FlightsBar",
    "Progress",
    "RunOptions",
    "batches",
    "build_crates",
    "fly_campaign",
    "pending_flights",
    "run_campaign",
    "worst_rows",
]
