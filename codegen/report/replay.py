"""An interactive 3D replay of a closed-loop run: one self-contained ``replay.html``.

The page shows the agents, their separation cylinders, the obstacles, the set-points, trails
and (when the log has them) each step's predicted trajectories, with play / pause, a time
slider and a playback speed; a readout gives the time, the current minimum separation and its
pair, and the step's solve time, and a banner warns while a pair is inside the separation
cylinder (horizontal distance < r_safety with |dz| < half_height).

The page is the template ``templates/replay/replay.html`` (package data
``cnmpc_gen_templates``): its markup, style and the script that draws the scene and plays it.
Its markers are filled in one pass (no inserted value is searched for markers), with data
only: ``@TITLE@`` (escaped text), ``@DATA@`` (the JSON of :func:`replay_data`) and
``@PLOTLY@``, plotly.js from the installed ``plotly`` package (an optional extra,
``pip install 'cnmpc-gen[view]'``), so the file opens without a network. Each agent's
cylinder is drawn with radius r_safety / 2 and half-height half_height / 2: two cylinders
overlap exactly when the pair violates the separation.

A changing world (docs/simulation.md): moving obstacles move (``obstacle_shift``: every drawn
obstacle's horizontal offset from where it started, per step); an agent out of the swarm is
not drawn (its positions are null) and counts in no separation; the readout says how many
agents are in the swarm and the last event.

Predictions: a log with a ``predictions`` attribute of shape (K, N, Na, 3) (the positions of
each step's predicted trajectory, :func:`codegen.verify.metrics.predicted_states`) is drawn
as dashed lines.
"""

from __future__ import annotations

import html
import json
import math
import re
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from codegen.report.summary import pair_distances, state_refs
from codegen.sim.log import LOG_NAME, SimLog

REPLAY_NAME = "replay.html"
#: The page template: its folder and name in the package data.
TEMPLATE = ("replay", "replay.html")
#: What the template leaves to fill in.
_MARKER = re.compile(r"@(TITLE|PLOTLY|DATA)@")
_DIGITS = 4  # positions are stored to 0.1 mm: small files, no visible difference
_SEGMENTS = 24  # sides of a drawn cylinder


def _plotly_js() -> str:
    """plotly.js from the installed plotly package (its offline bundle)."""
    try:
        from plotly.offline import get_plotlyjs  # type: ignore[import-untyped]
    except ImportError as e:
        raise ImportError(
            "the replay needs plotly: pip install 'cnmpc-gen[view]' (or pip install plotly)"
        ) from e
    return get_plotlyjs()


def _num(v: float) -> float | None:
    return round(float(v), _DIGITS) if math.isfinite(float(v)) else None


def _nested(a: np.ndarray) -> Any:
    """Nested lists with finite numbers rounded and the rest as null (strict JSON): each
    number as :func:`_num` makes it, in one pass over the flat values (a 200-agent flight with
    predictions has 5.4 M of them)."""
    a = np.asarray(a, float)
    vals = [round(v, _DIGITS) if math.isfinite(v) else None for v in a.ravel().tolist()]
    if a.ndim == 0:
        return vals[0]
    out = np.empty(len(vals), dtype=object)
    out[:] = vals
    return out.reshape(a.shape).tolist()


def _cylinder_mesh(ox: float, oy: float, z0: float, z1: float, r: float) -> dict[str, Any]:
    """Vertices and triangles of a closed vertical cylinder (a plotly mesh3d)."""
    ang = np.linspace(0.0, 2 * np.pi, _SEGMENTS, endpoint=False)
    cx, cy = ox + r * np.cos(ang), oy + r * np.sin(ang)
    n = _SEGMENTS
    x = [*cx, *cx, ox, ox]
    y = [*cy, *cy, oy, oy]
    z = [z0] * n + [z1] * n + [z0, z1]
    # the side quad (s, t, n+t, n+s) as two triangles; then the bottom and top fans
    i, j, k = [], [], []
    for s in range(n):
        t = (s + 1) % n
        i += [s, s, 2 * n, 2 * n + 1]
        j += [t, n + t, t, n + s]
        k += [n + t, n + s, s, n + t]
    return {
        "x": [_num(v) for v in x],
        "y": [_num(v) for v in y],
        "z": [_num(v) for v in z],
        "i": i,
        "j": j,
        "k": k,
    }


def replay_data(log: SimLog) -> dict[str, Any]:
    """Everything the page draws and reads out, as plain JSON data.

    ``pos`` (K+1, Na, 3; null while an agent is out of the swarm), ``ref`` (K+1, Na, 3: the
    trajectory's point, or the set-point in force, the last repeated),
    ``min_sep`` / ``pair`` per step (null when no pair is within half_height vertically),
    ``solve_ms`` per step (null after the last solve), ``predictions`` (K+1, Na, N, 3) or
    null, obstacle meshes clipped to the flight's altitude range, ``obstacle_shift``
    (K+1, meshes, 2) or null when none moves, ``active`` (agents in the swarm per step) or
    null without events, ``events`` (step and message of each).
    """
    spec = log.spec()
    sep = spec.separation
    active = log.active_mask()
    pos = np.where(active[..., None], np.asarray(log.x[:, :, :3], float), np.nan)
    k_steps, na = log.steps, log.agents
    ref = state_refs(log, spec)[:, :, :3] if k_steps else pos[:1].copy()
    dist, pairs = pair_distances(log, sep.half_height)
    min_sep: list[float | None] = []
    which: list[list[int] | None] = []
    for row in dist:
        c = int(np.argmin(row)) if row.size else -1
        ok = c >= 0 and math.isfinite(row[c])
        min_sep.append(_num(row[c]) if ok else None)
        which.append(list(pairs[c]) if ok else None)
    solve = [_num(v) for v in log.solve_time_ms] + [None]

    pts = np.concatenate([log.x[:, :, :3].reshape(-1, 3), ref.reshape(-1, 3)])
    lo, hi = np.nanmin(pts, axis=0), np.nanmax(pts, axis=0)
    z_lo, z_hi = lo[2] - sep.half_height, hi[2] + sep.half_height
    obstacles, drawn = [], []
    rows = log.obstacle_rows()  # (K+1, M, 7) true rows
    for s, (ox, oy, oz, r, length, *_v) in enumerate(rows[0]):
        if r <= 0:
            continue
        z0, z1 = max(oz - length / 2, z_lo), min(oz + length / 2, z_hi)
        if z1 > z0:
            obstacles.append(_cylinder_mesh(ox, oy, z0, z1, r))
            drawn.append(s)
            track = rows[:, s, :2]
            lo[:2] = np.minimum(lo[:2], track.min(axis=0) - r)
            hi[:2] = np.maximum(hi[:2], track.max(axis=0) + r)
    shift = rows[:, drawn, :2] - rows[:1, drawn, :2]  # (K+1, drawn, 2)
    pad = sep.r_safety + 0.3
    box = [[_num(a - pad), _num(b + pad)] for a, b in zip(lo[:2], hi[:2], strict=True)]
    box.append([_num(z_lo), _num(z_hi)])

    preds = getattr(log, "predictions", None)
    pred_data = None
    if preds is not None and np.asarray(preds).size:
        p = np.asarray(preds, float)  # (K, N, Na, 3)
        if p.ndim != 4 or p.shape[0] != k_steps or p.shape[2:] != (na, 3):
            raise ValueError(
                f"log.predictions must have shape (K={k_steps}, N, Na={na}, 3), got {p.shape}"
            )
        p = np.concatenate([p, p[-1:]]).transpose(0, 2, 1, 3)  # (K+1, Na, N, 3)
        pred_data = _nested(p)

    return {
        "name": spec.name,
        "agents": na,
        "ts": spec.horizon.ts,
        "t": [_num(v) for v in log.t],
        "pos": _nested(pos),
        "ref": _nested(ref),
        "r_safety": sep.r_safety,
        "half_height": sep.half_height,
        "min_sep": min_sep,
        "pair": which,
        "solve_ms": solve,
        "obstacles": obstacles,
        "box": box,
        "predictions": pred_data,
        "description": (log.scenario or {}).get("description") or "",
        "obstacle_shift": _nested(shift) if shift.size and np.any(shift != 0) else None,
        "active": active.sum(axis=1).tolist() if not active.all() or log.events else None,
        "events": [{"step": int(e["step"]), "message": str(e["message"])} for e in log.events],
    }


def page_template() -> str:
    """The replay page's template text (``templates/replay/replay.html``)."""
    folder, name = TEMPLATE
    return (resources.files("cnmpc_gen_templates") / folder / name).read_text("utf-8")


def replay_html(log: SimLog, title: str | None = None) -> str:
    """The self-contained replay page of ``log`` (plotly.js inlined)."""
    data = replay_data(log)
    title = title or f"{data['name']}: {data['agents']} agents, {data['t'][-1]:g} s"
    payload = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    values = {
        "TITLE": html.escape(title),
        "PLOTLY": _plotly_js().replace("</script", "<\\/script"),
        "DATA": payload,
    }
    return _MARKER.sub(lambda m: values[m[1]], page_template())


def write_replay(log: SimLog, out_dir: str | Path, title: str | None = None) -> Path:
    """Write ``out_dir/replay.html``; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / REPLAY_NAME
    tmp = path.with_suffix(".html.tmp")
    tmp.write_text(replay_html(log, title), encoding="utf-8")
    tmp.replace(path)
    return path


def replay_run(run_dir: str | Path) -> Path:
    """Write the replay of the run folder ``run_dir`` (its log.json) into it; its path.
    FileNotFoundError when the folder has no log, ImportError without plotly."""
    if not (Path(run_dir) / LOG_NAME).is_file():
        raise FileNotFoundError(
            f"{run_dir}: no {LOG_NAME} (a folder written by cnmpc-gen simulate)"
        )
    return write_replay(SimLog.load(run_dir), run_dir)
