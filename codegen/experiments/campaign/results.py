"""The results table: ``DIR/flights.parquet``, a Parquet dataset folder, one file per batch.

A Parquet file is complete only when closed, so every finished batch is its own file, written
to a hidden temporary name and renamed into place: a crash or Ctrl-C loses nothing that
finished, and ``pandas.read_parquet(DIR / "flights.parquet")`` reads the whole table (hidden
files are not part of the dataset). Resume reads the keys already there.
"""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

FLIGHTS = "flights.parquet"
LOGS = "logs"
KEY_COLUMNS = ("variant_hash", "scenario", "agents", "seed", "controller", "plant")

_STR, _F, _I = pa.string(), pa.float64(), pa.int64()
#: The table's columns, in order (every part file has exactly this schema).
SCHEMA = pa.schema(
    [
        ("problem", _STR),
        ("variant", _STR),
        ("variant_json", _STR),
        ("variant_hash", _STR),
        ("scenario", _STR),
        ("agents", _I),
        ("seed", _I),
        ("controller", _STR),
        ("plant", _STR),
        ("status", _STR),
        ("error", _STR),
        ("steps", _I),
        ("min_separation_m", _F),
        ("max_separation_violation_m", _F),
        ("min_obstacle_clearance_m", _F),
        ("max_obstacle_penetration_m", _F),
        ("safety_margin_m", _F),
        ("r_safety_m", _F),
        ("tail_error_mean_m", _F),
        ("tail_error_max_m", _F),
        ("tracking_error_mean_m", _F),
        ("active_agents_min", _I),
        ("refused_joins", _I),
        ("solve_ms_mean", _F),
        ("solve_ms_p99", _F),
        ("solve_ms_max", _F),
        ("steps_over_deadline", _I),
        ("grad_evals_mean", _F),
        ("grad_evals_max", _F),
        ("not_converged_share", _F),
        ("unreachable_share", _F),
        ("infeasible_share", _F),
        ("recovered_steps", _I),
        ("wall_s", _F),
        ("sim_s", _F),
        ("build_hash", _STR),
        ("versions", _STR),
        ("transport", _STR),
        ("worker", _STR),
        ("flight_id", _STR),
        ("replay", _STR),
        ("finished_at", _F),
    ]
)


def flights_dir(out_dir: str | Path) -> Path:
    return Path(out_dir) / FLIGHTS


def _column(name: str, rows: Sequence[dict[str, Any]], typ: pa.DataType) -> pa.Array:
    vals = [r.get(name) for r in rows]
    if typ == _F:
        vals = [None if v is None else float(v) for v in vals]
    elif typ == _I:
        vals = [None if v is None else int(v) for v in vals]
    else:
        vals = [None if v is None else str(v) for v in vals]
    return pa.array(vals, type=typ)


def to_table(rows: Sequence[dict[str, Any]]) -> pa.Table:
    """Rows (dicts; missing columns null, e.g. the figures of a failed flight) -> a table."""
    return pa.Table.from_arrays([_column(f.name, rows, f.type) for f in SCHEMA], schema=SCHEMA)


def write_part(out_dir: str | Path, rows: Sequence[dict[str, Any]]) -> Path | None:
    """Append rows as one new part file (atomically: hidden temporary file, then rename)."""
    if not rows:
        return None
    d = flights_dir(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    name = f"part-{time.time_ns():020d}-{uuid.uuid4().hex[:8]}.parquet"
    tmp = d / f".{name}.tmp"
    pq.write_table(to_table(rows), tmp)
    os.replace(tmp, d / name)
    return d / name


def _parts(out_dir: str | Path) -> list[Path]:
    d = flights_dir(out_dir)
    return sorted(d.glob("part-*.parquet")) if d.is_dir() else []


def read_table(out_dir: str | Path) -> pa.Table:
    """The whole table (empty with the schema when there is none yet)."""
    parts = _parts(out_dir)
    if not parts:
        return SCHEMA.empty_table()
    return pa.concat_tables([pq.read_table(p, schema=SCHEMA) for p in parts])


def read_rows(out_dir: str | Path) -> list[dict[str, Any]]:
    return read_table(out_dir).to_pylist()


def key_of(row: dict[str, Any]) -> tuple:
    return tuple(row[c] for c in KEY_COLUMNS)


def done_keys(out_dir: str | Path) -> set[tuple]:
    """Keys of the flights already in the table (ok or failed)."""
    t = read_table(out_dir).select(list(KEY_COLUMNS)).to_pylist()
    return {key_of(r) for r in t}


def drop_keys(out_dir: str | Path, keys: Iterable[tuple], failed_only: bool = False) -> int:
    """Remove the rows of ``keys`` (only the failed ones if ``failed_only``): the remaining rows
    go into one new part file, then the old parts go. Returns how many rows were removed."""
    keys = set(keys)
    parts = _parts(out_dir)
    if not parts:
        return 0
    rows = read_rows(out_dir)

    def drop(r: dict[str, Any]) -> bool:
        return key_of(r) in keys and (not failed_only or r["status"] == "failed")

    kept = [r for r in rows if not drop(r)]
    if len(kept) == len(rows):
        return 0
    d = flights_dir(out_dir)
    name = f"part-{time.time_ns():020d}-{uuid.uuid4().hex[:8]}.parquet"
    tmp = d / f".{name}.tmp"
    pq.write_table(to_table(kept), tmp)
    for p in parts:
        p.unlink()
    os.replace(tmp, d / name)
    return len(rows) - len(kept)


__all__ = [
    "FLIGHTS",
    "KEY_COLUMNS",
    "LOGS",
    "SCHEMA",
    "done_keys",
    "drop_keys",
    "flights_dir",
    "read_rows",
    "read_table",
    "to_table",
    "write_part",
]
