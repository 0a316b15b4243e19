"""An interactive 3D replay of a closed-loop run: one self-contained ``replay.html``.

The page shows the agents, their separation cylinders, the obstacles, the set-points, trails
and (when the log has them) each step's predicted trajectories, with play / pause, a time
slider and a playback speed; a readout gives the time, the current minimum separation and its
pair, and the step's solve time, and a banner warns while a pair is inside the separation
cylinder (horizontal distance < r_safety with |dz| < half_height).

plotly.js is embedded from the installed ``plotly`` package (an optional extra,
``pip install 'cnmpc-gen[view]'``), so the file opens without a network and the repository
holds no JavaScript. Each agent's cylinder is drawn with radius r_safety / 2 and half-height
half_height / 2: two cylinders overlap exactly when the pair violates the separation.

Predictions: a log with a ``predictions`` attribute of shape (K, N, Na, 3) (the positions of
each step's predicted trajectory, :func:`codegen.verify.metrics.predicted_states`) is drawn
as dashed lines.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from codegen.sim.log import SimLog
from codegen.verify.metrics import pair_distances

REPLAY_NAME = "replay.html"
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
    """Nested lists with finite numbers rounded and the rest as null (strict JSON)."""
    return [_nested(x) for x in a] if a.ndim else _num(float(a))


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

    ``pos`` (K+1, Na, 3), ``ref`` (K+1, Na, 3; the last step repeats the last set-point),
    ``min_sep`` / ``pair`` per step (null when no pair is within half_height vertically),
    ``solve_ms`` per step (null after the last solve), ``predictions`` (K+1, Na, N, 3) or
    null, obstacle meshes clipped to the flight's altitude range.
    """
    spec = log.spec()
    sep = spec.separation
    pos = np.asarray(log.x[:, :, :3], float)
    k_steps, na = log.steps, log.agents
    ref = np.asarray(log.x_ref[:, :, :3], float) if k_steps else pos[:1].copy()
    ref = np.concatenate([ref, ref[-1:]]) if k_steps else ref
    dist, pairs = pair_distances(pos, sep.half_height)
    min_sep: list[float | None] = []
    which: list[list[int] | None] = []
    for row in dist:
        c = int(np.argmin(row)) if row.size else -1
        ok = c >= 0 and math.isfinite(row[c])
        min_sep.append(_num(row[c]) if ok else None)
        which.append(list(pairs[c]) if ok else None)
    solve = [_num(v) for v in log.solve_time_ms] + [None]

    pts = np.concatenate([pos.reshape(-1, 3), ref.reshape(-1, 3)])
    lo, hi = np.nanmin(pts, axis=0), np.nanmax(pts, axis=0)
    z_lo, z_hi = lo[2] - sep.half_height, hi[2] + sep.half_height
    obstacles = []
    for ox, oy, oz, r, length in np.asarray(log.obstacles, float).reshape(-1, 5):
        if r <= 0:
            continue
        z0, z1 = max(oz - length / 2, z_lo), min(oz + length / 2, z_hi)
        if z1 > z0:
            obstacles.append(_cylinder_mesh(ox, oy, z0, z1, r))
            lo[:2] = np.minimum(lo[:2], [ox - r, oy - r])
            hi[:2] = np.maximum(hi[:2], [ox + r, oy + r])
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
    }


def replay_html(log: SimLog, title: str | None = None) -> str:
    """The self-contained replay page of ``log`` (plotly.js inlined)."""
    data = replay_data(log)
    title = title or f"{data['name']}: {data['agents']} agents, {data['t'][-1]:g} s"
    payload = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    return (
        _PAGE.replace("@TITLE@", html.escape(title))
        .replace("@PLOTLY@", _plotly_js().replace("</script", "<\\/script"))
        .replace("@DATA@", payload)
    )


def write_replay(log: SimLog, out_dir: str | Path, title: str | None = None) -> Path:
    """Write ``out_dir/replay.html``; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / REPLAY_NAME
    tmp = path.with_suffix(".html.tmp")
    tmp.write_text(replay_html(log, title), encoding="utf-8")
    tmp.replace(path)
    return path


_PAGE = r"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>@TITLE@</title>
<style>
 body { margin: 0; font: 14px system-ui, sans-serif; color: #222; background: #fafafa; }
 header { padding: 8px 14px; display: flex; gap: 14px; align-items: center; flex-wrap: wrap; }
 h1 { font-size: 16px; margin: 0; }
 #plot { width: 100vw; height: calc(100vh - 118px); min-height: 360px; }
 #controls { padding: 6px 14px; display: flex; gap: 12px; align-items: center; }
 #slider { flex: 1; }
 #readout { font-variant-numeric: tabular-nums; white-space: pre; }
 #warning { padding: 6px 14px; background: #c62828; color: #fff; font-weight: 600;
            visibility: hidden; }
 #warning.on { visibility: visible; }
 button { min-width: 70px; }
</style></head>
<body>
<header><h1>@TITLE@</h1><span id="description"></span></header>
<div id="warning">&nbsp;</div>
<div id="plot"></div>
<div id="controls">
 <button id="play" type="button">Play</button>
 <input id="slider" type="range" min="0" value="0" step="1" aria-label="time">
 <label>speed <select id="speed">
  <option value="0.25">0.25x</option><option value="0.5">0.5x</option>
  <option value="1" selected>1x</option><option value="2">2x</option>
  <option value="4">4x</option></select></label>
 <span id="readout"></span>
</div>
<script>@PLOTLY@</script>
<script>
"use strict";
const D = @DATA@;
const NA = D.agents, K = D.t.length - 1, COLORS = ["#1f77b4", "#ff7f0e", "#2ca02c",
  "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"];
const color = i => COLORS[i % COLORS.length];
const gd = document.getElementById("plot");
const slider = document.getElementById("slider");
slider.max = K;
document.getElementById("description").textContent = D.description;

function col(arr, c) { return arr.map(p => p[c]); }
function cylinders(k) {  // wireframe of every agent's cylinder: r/2, +-L/2
  const r = D.r_safety / 2, h = D.half_height / 2, n = 24, x = [], y = [], z = [];
  for (const p of D.pos[k]) {
    for (const dz of [-h, h]) {
      for (let s = 0; s <= n; s++) {
        const a = 2 * Math.PI * s / n;
        x.push(p[0] + r * Math.cos(a)); y.push(p[1] + r * Math.sin(a)); z.push(p[2] + dz);
      }
      x.push(null); y.push(null); z.push(null);
    }
    for (let s = 0; s < 4; s++) {
      const a = Math.PI * s / 2, cx = p[0] + r * Math.cos(a), cy = p[1] + r * Math.sin(a);
      x.push(cx, cx, null); y.push(cy, cy, null); z.push(p[2] - h, p[2] + h, null);
    }
  }
  return {x, y, z};
}
function predictions(k) {
  const x = [], y = [], z = [];
  if (!D.predictions) return {x, y, z};
  for (const line of D.predictions[k]) {
    for (const q of line) { x.push(q[0]); y.push(q[1]); z.push(q[2]); }
    x.push(null); y.push(null); z.push(null);
  }
  return {x, y, z};
}

// trace order: obstacles, trails (NA), cylinders, predictions, set-points, agents
const traces = [];
for (const m of D.obstacles)
  traces.push({type: "mesh3d", ...m, color: "#888", opacity: 0.45, hoverinfo: "skip",
               flatshading: true, showlegend: false, name: "obstacle"});
const T0 = traces.length;
for (let i = 0; i < NA; i++)
  traces.push({type: "scatter3d", mode: "lines", x: [], y: [], z: [], name: "trail " + i,
               line: {color: color(i), width: 3}, hoverinfo: "skip", showlegend: false});
const CYL = traces.length;
traces.push({type: "scatter3d", mode: "lines", x: [], y: [], z: [], hoverinfo: "skip",
             name: "separation (r/2, L/2 each)", line: {color: "#555", width: 1.5}});
const PRED = traces.length;
traces.push({type: "scatter3d", mode: "lines", x: [], y: [], z: [], hoverinfo: "skip",
             name: "predicted", visible: D.predictions ? true : false,
             line: {color: "#6a1b9a", width: 2, dash: "dash"}});
const REF = traces.length;
traces.push({type: "scatter3d", mode: "markers", x: [], y: [], z: [], name: "set-point",
             marker: {symbol: "circle", size: 4, opacity: 0.6,
                      color: [...Array(NA).keys()].map(color)}});
const AG = traces.length;
traces.push({type: "scatter3d", mode: "markers+text", x: [], y: [], z: [], name: "agents",
             text: [...Array(NA).keys()].map(String), textposition: "top center",
             marker: {size: 6, color: [...Array(NA).keys()].map(color),
                      line: {color: "#000", width: 1}}});
const span = D.box.map(b => b[1] - b[0]), big = Math.max(...span);
const layout = {
  margin: {l: 0, r: 0, t: 0, b: 0}, uirevision: "keep", showlegend: true,
  legend: {x: 0, y: 1},
  scene: {xaxis: {title: "x [m]", range: D.box[0]}, yaxis: {title: "y [m]", range: D.box[1]},
          zaxis: {title: "z [m]", range: D.box[2]}, aspectmode: "manual",
          aspectratio: {x: span[0] / big * 1.6, y: span[1] / big * 1.6,
                        z: Math.max(span[2] / big * 1.6, 0.4)},
          camera: {eye: {x: -0.9, y: -1.6, z: 0.9}}},
};

const fmt = (v, d) => v === null || v === undefined ? "-" : v.toFixed(d);
let current = -1;
function show(k) {
  k = Math.max(0, Math.min(K, Math.round(k)));
  current = k;
  slider.value = k;
  const P = D.pos[k], R = D.ref[k], cyl = cylinders(k), pr = predictions(k);
  const tx = [], ty = [], tz = [];
  for (let i = 0; i < NA; i++) {
    const pts = D.pos.slice(0, k + 1).map(p => p[i]);
    tx.push(col(pts, 0)); ty.push(col(pts, 1)); tz.push(col(pts, 2));
  }
  const idx = [...Array(NA).keys()].map(i => T0 + i).concat([CYL, PRED, REF, AG]);
  Plotly.restyle(gd, {
    x: tx.concat([cyl.x, pr.x, col(R, 0), col(P, 0)]),
    y: ty.concat([cyl.y, pr.y, col(R, 1), col(P, 1)]),
    z: tz.concat([cyl.z, pr.z, col(R, 2), col(P, 2)]),
  }, idx);
  const sep = D.min_sep[k], pair = D.pair[k];
  const pairText = pair ? pair[0] + "-" + pair[1] : "none within L vertically";
  document.getElementById("readout").textContent =
    "t = " + fmt(D.t[k], 2) + " s   min separation " + fmt(sep, 3) + " m (" + pairText +
    ")   solve " + fmt(D.solve_ms[k], 2) + " ms";
  const warn = document.getElementById("warning");
  if (sep !== null && sep < D.r_safety) {
    warn.classList.add("on");
    warn.textContent = "agents " + pair[0] + " and " + pair[1] + " are inside the separation " +
      "cylinder: " + sep.toFixed(3) + " m < r_safety " + D.r_safety + " m (|dz| < " +
      D.half_height + " m)";
  } else {
    warn.classList.remove("on");
    warn.innerHTML = "&nbsp;";
  }
}

let playing = false, last = null, simT = 0;
const button = document.getElementById("play"), speed = document.getElementById("speed");
function frame(now) {
  if (!playing) return;
  if (last !== null) simT += (now - last) / 1000 * Number(speed.value);
  last = now;
  const k = Math.floor(simT / D.ts + 1e-9);
  if (k >= K) { show(K); setPlaying(false); return; }
  if (k !== current) show(k);
  requestAnimationFrame(frame);
}
function setPlaying(on) {
  playing = on;
  button.textContent = on ? "Pause" : "Play";
  if (on) {
    if (current >= K) show(0);
    simT = current * D.ts; last = null;
    requestAnimationFrame(frame);
  }
}
button.addEventListener("click", () => setPlaying(!playing));
slider.addEventListener("input", () => { setPlaying(false); show(Number(slider.value)); });
document.addEventListener("keydown", e => {
  if (e.key === " ") { e.preventDefault(); setPlaying(!playing); }
  else if (e.key === "ArrowRight") { setPlaying(false); show(current + 1); }
  else if (e.key === "ArrowLeft") { setPlaying(false); show(current - 1); }
});
window.cnmpcReplay = {show, steps: K, data: D,
                      agents: () => [0, 1, 2].map(c => gd._fullData[AG][["x", "y", "z"][c]])};
Plotly.newPlot(gd, traces, layout, {responsive: true, displaylogo: false}).then(() => {
  show(0);
  document.body.dataset.ready = "1";
});
</script>
</body></html>
"""
