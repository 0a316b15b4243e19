"""Flight data for identification: per-agent samples of measured states and applied inputs,
read from a CSV log (header :data:`COLUMNS`) or a simulation's log.json, and written as CSV.

Every problem with the data (missing columns, non-finite values, unsorted or duplicate
samples) is an :class:`codegen.errors.IdentificationError` naming the column and row.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from codegen.errors import IdentificationError
from codegen.sim.log import LOG_NAME
from codegen.spec.layout import INPUT_NAMES, STATE_NAMES
from codegen.spec.models import ModelSpec

#: the fewest transitions one parameter set is fitted to
MIN_TRANSITIONS = 20
#: the CSV header (one row per agent per sample; a row's input acts from t to the next sample)
COLUMNS = ("t", "agent", *STATE_NAMES, *INPUT_NAMES)


@dataclass
class Flight:
    """One agent's samples: times (K+1,), measured states (K+1, 8), inputs (K+1, 3) (the last
    row's input is never used); ``rows`` maps a sample to its CSV data row (1-based) for
    messages, or is empty for a log. ``x_next`` (K, 8): the state at k+1 in the frame of
    sample k when the frame turns between samples (a ULog's heading frame); None: x[1:]."""

    agent: int
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    rows: list[int] = field(default_factory=list)
    x_next: np.ndarray | None = None

    @property
    def next_states(self) -> np.ndarray:
        """x_{k+1} of every transition k, in the frame of sample k (K, 8)."""
        return self.x[1:] if self.x_next is None else self.x_next


def read_csv(path: str | Path) -> list[Flight]:
    """The flights of a CSV log (header :data:`COLUMNS`, any column order, extra columns
    ignored); IdentificationError naming the column or row that is wrong."""
    p = Path(path)
    with p.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise IdentificationError(f"{p}: empty file (expected the header {','.join(COLUMNS)})")
        header = [h.strip() for h in header]
        missing = [c for c in COLUMNS if c not in header]
        if missing:
            raise IdentificationError(
                f"{p}: missing column(s) {', '.join(missing)} (the header must hold "
                f"{','.join(COLUMNS)})"
            )
        col = {c: header.index(c) for c in COLUMNS}
        data: dict[int, list[tuple[int, list[float]]]] = {}
        for line_no, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            vals = []
            for c in COLUMNS:
                raw = row[col[c]].strip() if col[c] < len(row) else ""
                try:
                    v = float(raw)
                except ValueError:
                    raise IdentificationError(
                        f"{p}:{line_no}: column {c}: not a number: {raw!r}"
                    ) from None
                if not math.isfinite(v):
                    raise IdentificationError(
                        f"{p}:{line_no}: column {c}: not a finite number: {raw!r}"
                    )
                vals.append(v)
            if vals[1] != int(vals[1]) or vals[1] < 0:
                raise IdentificationError(
                    f"{p}:{line_no}: column agent: expected an agent index 0, 1, ..., "
                    f"got {row[col['agent']].strip()!r}"
                )
            data.setdefault(int(vals[1]), []).append((line_no, vals))
    flights = []
    for agent, rows in sorted(data.items()):
        arr = np.asarray([v for _, v in rows], float)
        lines = [n for n, _ in rows]
        flights.append(Flight(agent, arr[:, 0], arr[:, 2:10], arr[:, 10:13], lines))
        _check_times(flights[-1], f"{p}")
    if not flights:
        raise IdentificationError(f"{p}: no samples below the header")
    return flights


def _check_times(fl: Flight, src: str) -> None:
    dt = np.diff(fl.t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        where = f"{src}:{fl.rows[i]}" if fl.rows else f"{src}: sample {i}"
        what = "duplicate" if dt[bad[0]] == 0 else "unsorted"
        raise IdentificationError(
            f"{where}: column t: {what} sample of agent {fl.agent} (t = {fl.t[i]:g} after "
            f"t = {fl.t[i - 1]:g}); samples of an agent must have increasing times"
        )


def read_log(path: str | Path) -> tuple[list[Flight], float]:
    """The flights of a simulation's log.json (the measured states when logged, else the
    states) and the model's g."""
    p = Path(path)
    if p.is_dir():
        p = p / LOG_NAME
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise IdentificationError(f"{p}: not a JSON log ({e})") from e
    for key in ("t", "x", "u"):
        if key not in d:
            raise IdentificationError(f"{p}: not a simulation log (no {key!r})")
    t = np.asarray(d["t"], float)
    xs = d.get("x_measured") or d["x"]
    x = np.asarray([[[math.nan if v is None else v for v in a] for a in s] for s in xs], float)
    u = np.asarray(d["u"], float)
    if u.ndim != 3 or x.shape[0] != u.shape[0] + 1:
        raise IdentificationError(f"{p}: x and u have inconsistent lengths")
    u = np.concatenate([u, u[-1:]], axis=0)
    flights = []
    for a in range(x.shape[1]):
        fl = Flight(a, t, x[:, a, :], u[:, a, :])
        for j, name in enumerate(STATE_NAMES):
            bad = np.flatnonzero(~np.isfinite(fl.x[:, j]))
            if bad.size:
                raise IdentificationError(
                    f"{p}: agent {a}, sample {int(bad[0])}: {name} is not finite"
                )
        _check_times(fl, str(p))
        flights.append(fl)
    g = float(d.get("problem", {}).get("model", {}).get("g", ModelSpec().g))
    return flights, g


def write_csv(path: str | Path, t: np.ndarray, x: np.ndarray, u: np.ndarray) -> Path:
    """Write states x (K+1, Na, 8) and inputs u (K, Na, 3) sampled at t (K+1,) as an
    identification CSV (the last sample repeats the last input)."""
    u = np.concatenate([u, u[-1:]], axis=0)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for k in range(len(t)):
            for a in range(x.shape[1]):
                w.writerow([repr(float(t[k])), a, *map(repr, x[k, a].tolist()),
                            *map(repr, u[k, a].tolist())])  # fmt: skip
    return out


__all__ = ["COLUMNS", "MIN_TRANSITIONS", "Flight", "read_csv", "read_log", "write_csv"]
