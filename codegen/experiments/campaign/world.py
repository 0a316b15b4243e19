"""A flight's safety and tracking figures in a changing world, from its log alone (NumPy).

The log may carry (docs/simulation.md): ``active`` (K, Na) bool, the agents flying at each
step (absent: all); ``obstacles_true`` (K, n, 7), the obstacles' true rows (ox, oy, oz, r, l,
vx, vy) at each step (absent: the static rows ``obstacles``); ``windows`` (K, N+1, Na, 8),
the reference window sent at each step, row 0 the trajectory's point at t (absent: the
set-points ``x_ref``). Every attribute is read defensively: absent, None or of an unexpected
shape, the static reading applies, so a static flight's figures equal
:func:`codegen.report.summary.summarize`'s.

State k (k = 0..K) is judged with step k's mask, obstacles and reference; the last state K
(after the last step) with step K-1's mask, its obstacles advanced by one step at their
velocity, and its window's row 1 (the point at t + ts).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from codegen.sim.log import SimLog
from codegen.spec.layout import NO, NX
from codegen.spec.models import ProblemSpec
from codegen.verify import metrics

__all__ = [
    "SETTLE_WINDOW_S",
    "TRACKING_SKIP_S",
    "active_states",
    "reference_positions",
    "true_obstacles",
    "world_figures",
]

#: The tail over which the tail errors are taken, s (as the summary's).
SETTLE_WINDOW_S = 2.0
#: The trajectory tracking error skips the first seconds (agents start at rest), s.
TRACKING_SKIP_S = 2.0


def _array(log: SimLog, name: str, ndim: int) -> np.ndarray | None:
    v = getattr(log, name, None)
    if v is None:
        return None
    arr = np.asarray(v)
    return arr if arr.ndim == ndim and arr.shape[0] in (log.steps, log.steps + 1) else None


def _per_state(arr: np.ndarray, steps: int) -> np.ndarray:
    """(K or K+1, ...) per-step rows -> (K+1, ...) per-state rows (the last step's repeated)."""
    if arr.shape[0] == steps + 1:
        return arr
    return np.concatenate([arr, arr[-1:]]) if steps else arr


def active_states(log: SimLog) -> np.ndarray:
    """(K+1, Na) bool: the agents flying at every recorded state (all when not logged)."""
    act = _array(log, "active", 2)
    if act is None or act.shape[1] != log.agents or not log.steps:
        return np.ones((log.steps + 1, log.agents), bool)
    return _per_state(act.astype(bool), log.steps)


def true_obstacles(log: SimLog) -> np.ndarray | None:
    """(K+1, n, 5) the obstacles' true rows at every state, or None when the log has only the
    static rows (``log.obstacles``). The state after the last step has the last step's
    obstacles advanced at their velocity by one step."""
    rows = _array(log, "obstacles_true", 3)
    if rows is None or rows.shape[2] not in (NO, NO + 2) or not log.steps:
        return None
    rows = np.asarray(rows, float)
    if rows.shape[0] == log.steps + 1:
        return rows[..., :NO]
    last = rows[-1, :, :NO].copy()
    if rows.shape[2] > NO:
        dt = float(log.t[-1] - log.t[-2]) if len(log.t) > 1 else 0.0
        last[:, :2] += rows[-1, :, NO : NO + 2] * dt
    return np.concatenate([rows[..., :NO], last[None]])


def reference_positions(log: SimLog) -> tuple[np.ndarray, bool]:
    """(K+1, Na, 3) the position reference at every state, and whether it is the logged
    trajectory windows' (row 0 of each step's window; row 1 of the last one after it) rather
    than the set-points (x_ref, the last repeated)."""
    win = _array(log, "windows", 4)
    if win is not None and win.shape[0] == log.steps and log.steps:
        ok = win.shape[1] >= 2 and win.shape[2] == log.agents and win.shape[3] == NX
        if ok:
            w = np.asarray(win, float)
            return np.concatenate([w[:, 0, :, :3], w[-1:, 1, :, :3]]), True
    if log.steps == 0:
        return np.asarray(log.x, float)[:, :, :3], False
    refs = np.concatenate([log.x_ref, log.x_ref[-1:]])
    return refs[:, :, :3], False


def _separation(pos: np.ndarray, act: np.ndarray, spec: ProblemSpec) -> tuple[float, float]:
    """The smallest horizontal distance of two active agents within the half-height (NaN: no
    such pair ever), and the shortfall below r_safety."""
    if pos.shape[1] < 2:
        return float("nan"), 0.0
    dist, pairs = metrics.pair_distances(pos, spec.separation.half_height)
    both = np.stack([act[:, i] & act[:, k] for i, k in pairs], axis=1)
    dist = np.where(both, dist, np.inf)
    m = float(dist.min()) if dist.size else float("inf")
    if not np.isfinite(m):
        return float("nan"), 0.0
    return m, max(spec.separation.r_safety - m, 0.0)


def _clearance(log: SimLog, pos: np.ndarray, act: np.ndarray) -> tuple[float, float]:
    """The smallest horizontal clearance of an active agent from a cylinder surface (NaN:
    never beside one), and the deepest penetration, against the true obstacle positions."""
    rows = true_obstacles(log)
    if rows is None:
        clr = metrics.obstacle_clearance(pos, log.obstacles)  # (K+1, Na, n)
    elif rows.shape[1] == 0:
        clr = np.full((*pos.shape[:2], 0), np.inf)
    else:
        clr = np.stack([metrics.obstacle_clearance(pos[k], rows[k]) for k in range(len(pos))])
    clr = np.where(act[..., None], clr, np.inf)
    m = float(clr.min()) if clr.size else float("inf")
    if not np.isfinite(m):
        return float("nan"), 0.0
    return m, max(-m, 0.0)


def _tracking(log: SimLog, pos: np.ndarray, act: np.ndarray) -> dict[str, float]:
    """Tail errors (last 2 s; per agent over its active states, mean over agents of the
    mean, max of the max) and, with trajectory windows (or trajectories sent as x_ref), the
    mean error over every active state after the first TRACKING_SKIP_S."""
    refs, windows = reference_positions(log)
    err = np.linalg.norm(pos - refs, axis=-1)  # (K+1, Na)
    t = np.asarray(log.t, float)
    tail = (t >= t[-1] - SETTLE_WINDOW_S - 1e-9)[:, None] & act
    means = [float(err[tail[:, i], i].mean()) for i in range(err.shape[1]) if tail[:, i].any()]
    maxes = [float(err[tail[:, i], i].max()) for i in range(err.shape[1]) if tail[:, i].any()]
    nan = float("nan")
    out = {
        "tail_error_mean_m": float(np.mean(means)) if means else nan,
        "tail_error_max_m": float(np.max(maxes)) if maxes else nan,
        "tracking_error_mean_m": nan,
    }
    # A setpoint build flying trajectories was sent each step's point as x_ref: its error to
    # x_ref is the tracking error too (the lag of a setpoint fed the moving point).
    trajectories = bool((getattr(log, "scenario", None) or {}).get("trajectories"))
    if windows or trajectories:
        after = (t >= t[0] + TRACKING_SKIP_S - 1e-9)[:, None] & act
        if after.any():
            out["tracking_error_mean_m"] = float(err[after].mean())
    return out


def _count(v: Any) -> int:
    if v is None:
        return 0
    try:
        return len(v)
    except TypeError:
        return int(v)


def world_figures(log: SimLog, spec: ProblemSpec) -> dict[str, Any]:
    """The row's safety and tracking figures, counting active agents only, obstacles at
    their true positions, tracking against the trajectory point when the log has windows."""
    pos = np.asarray(log.x, float)[:, :, :3]
    act = active_states(log)
    min_sep, short = _separation(pos, act, spec)
    min_clr, pen = _clearance(log, pos, act)
    margin = min(
        min_sep - spec.separation.r_safety if np.isfinite(min_sep) else np.inf,
        min_clr if np.isfinite(min_clr) else np.inf,
    )
    return {
        "min_separation_m": min_sep,
        "max_separation_violation_m": short,
        "min_obstacle_clearance_m": min_clr,
        "max_obstacle_penetration_m": pen,
        "safety_margin_m": float(margin) if np.isfinite(margin) else float("nan"),
        **_tracking(log, pos, act),
        "active_agents_min": int(act.sum(axis=1).min()) if act.size else 0,
        "refused_joins": _count(getattr(log, "refused_joins", None)),
    }
