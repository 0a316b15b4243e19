"""Summary of a closed-loop run, recomputed in NumPy from the log (never from solver reports
of constraint values, except in the solver's own figures: its ||F||_inf and the violation its
Infeasible steps left): tracking errors, separation, obstacle clearance, input limits, solve
times. As a dict (:func:`summarize`), a terminal table (:func:`format_table`) and a Markdown
file (:func:`write_summary`).
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from codegen.runtime.client import EXIT_STATUSES, INFEASIBLE, is_usable
from codegen.sim.log import SimLog
from codegen.sim.world import trajectory_states
from codegen.spec.models import ProblemSpec
from codegen.verify import metrics

SUMMARY_MD = "summary.md"
SUMMARY_JSON = "summary.json"
#: Window at the end of the run over which the mean position error is taken, s.
SETTLE_WINDOW_S = 2.0


def _state_refs(log: SimLog, spec: ProblemSpec | None = None) -> np.ndarray:
    """Reference in force at every recorded state (K+1, Na, 8): with trajectories
    (``scenario.trajectories``) every agent's trajectory at t[k], else the x_ref sent (the
    last one repeated)."""
    sc = spec.scenario if spec is not None else None
    if sc is not None and sc.trajectories:
        return np.stack([trajectory_states(sc.trajectories, float(t)) for t in log.t])
    if log.steps == 0:
        return np.zeros_like(log.x)
    return np.concatenate([log.x_ref, log.x_ref[-1:]])


def state_refs(log: SimLog, spec: ProblemSpec | None = None) -> np.ndarray:
    """:func:`_state_refs` for the figures: what every agent tracked at every state."""
    return _state_refs(log, spec or log.spec())


def pair_distances(log: SimLog, half_height: float) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """:func:`codegen.verify.metrics.pair_distances` of the logged states over the pairs of
    agents in the swarm: inf where either agent is out at that state (docs/simulation.md,
    "Events")."""
    dist, pairs = metrics.pair_distances(log.x[:, :, :3], half_height)
    active = log.active_mask()
    if not active.all() and pairs:
        i, k = np.array(pairs).T
        dist = np.where(active[:, i] & active[:, k], dist, np.inf)
    return dist, pairs


def obstacle_clearances(log: SimLog) -> np.ndarray:
    """(K+1, Na, M) horizontal clearance of every agent in the swarm to every obstacle's
    surface at its TRUE position at t[k] (``SimLog.obstacle_rows``), nominal radii; inf
    above or below an obstacle, for an inactive slot and for an agent out of the swarm."""
    pos, rows = log.x[:, :, :3], log.obstacle_rows()
    if rows.shape[1] == 0:
        return np.full((*pos.shape[:2], 0), np.inf)
    if np.all(rows == rows[:1]):  # standing obstacles: one call over the whole flight
        clr = metrics.obstacle_clearance(pos, rows[0, :, :5])
    else:
        clr = np.stack(
            [metrics.obstacle_clearance(p, r[:, :5]) for p, r in zip(pos, rows, strict=True)]
        )
    return np.where(log.active_mask()[..., None], clr, np.inf)


def _max_known(v: np.ndarray) -> float:
    """Largest value over the steps that report one (a step flown on the fallback plan without
    an answer has NaN); NaN only when no step does."""
    known = v[~np.isnan(v)]
    return float(known.max()) if known.size else float(v.max())


def _work(log: SimLog) -> dict[str, Any]:
    """Gradient evaluations per step (mean, max and the step of the max), when logged."""
    g = log.grad_evaluations
    if g is None or not g.size:
        return {}
    return {
        "mean_grad_evaluations": float(g.mean()),
        "max_grad_evaluations": int(g.max()),
        "max_work_step": int(np.argmax(g)),
    }


def _violation_left(log: SimLog) -> dict[str, Any]:
    """Over the Infeasible steps, the violation their plans left as the answers report it
    (`max_depth`: m inside a planning cylinder, rad of rate excess; `num_violated`): median
    and max depth, the step of the max, the most terms violated. Empty when the log has no
    depths (older logs, controllers that do not report them) or no Infeasible step."""
    if log.max_depth is None or log.num_violated is None:
        return {}
    ks = np.array([k for k, st in enumerate(log.exit_status) if st == INFEASIBLE], int)
    if not ks.size:
        return {}
    depth = log.max_depth[ks]
    return {
        "infeasible_median_depth_m": float(np.median(depth)),
        "infeasible_max_depth_m": float(depth.max()),
        "infeasible_max_depth_step": int(ks[np.argmax(depth)]),
        "infeasible_max_violated": int(log.num_violated[ks].max()),
    }


def _nan_or(v: np.ndarray, fn: Any) -> float | None:
    """``fn`` over the finite values of ``v``, None when there are none."""
    v = v[np.isfinite(v)]
    return float(fn(v)) if v.size else None


def _tracking(log: SimLog, spec: ProblemSpec, pos: np.ndarray) -> list[dict[str, Any]]:
    """Per agent: the final position error and, over the settle window, the mean and largest
    error and the distance of the mean position to the reference; over the states at which
    the agent is in the swarm (None when it is out all the time in question)."""
    refs = _state_refs(log, spec)[:, :, :3]
    active = log.active_mask()
    dev = np.where(active[..., None], pos - refs, np.nan)
    err = np.linalg.norm(dev, axis=-1)  # (K+1, Na)
    window = log.t >= log.t[-1] - SETTLE_WINDOW_S - 1e-9
    out = []
    for i in range(log.agents):
        w = dev[window, i]
        w = w[np.all(np.isfinite(w), axis=1)]
        final = err[-1, i]
        out.append(
            {
                "agent": i,
                "final_error_m": float(final) if np.isfinite(final) else None,
                "mean_error_last_2s_m": _nan_or(err[window, i], np.mean),
                "max_error_last_2s_m": _nan_or(err[window, i], np.max),
                "offset_last_2s_m": float(np.linalg.norm(w.mean(axis=0))) if len(w) else None,
            }
        )
    return out


def _separation(log: SimLog, spec: ProblemSpec) -> dict[str, Any]:
    """The closest pair in the swarm (within the half-height vertically) and the shortfall
    below r_safety."""
    r_s, half = spec.separation.r_safety, spec.separation.half_height
    sep: dict[str, Any] = {
        "r_safety_m": r_s,
        "margin_m": spec.separation.margin,
        "min_distance_m": None,
        "pair": None,
        "time_s": None,
        "shortfall_m": 0.0,
    }
    if log.agents > 1:
        dist, pairs = pair_distances(log, half)
        k, c = np.unravel_index(int(np.argmin(dist)), dist.shape)
        if np.isfinite(dist[k, c]):
            sep.update(
                min_distance_m=float(dist[k, c]), pair=list(pairs[c]), time_s=float(log.t[k])
            )
        sep["shortfall_m"] = max(float(r_s - dist.min()), 0.0) if dist.size else 0.0
    return sep


def _obstacles(log: SimLog, spec: ProblemSpec) -> dict[str, Any]:
    """The deepest penetration and the smallest clearance (which agent, obstacle, when), at
    the obstacles' true positions."""
    clr = obstacle_clearances(log)
    obs: dict[str, Any] = {
        "count": int(np.sum(log.obstacles[:, 3] > 0)) if log.obstacles.size else 0,
        "moving": bool(np.any(log.obstacle_rows()[..., 5:7] != 0)),
        "margin_m": spec.obstacles.margin,
        "max_penetration_m": max(float(-clr.min()), 0.0) if clr.size else 0.0,
        "min_clearance_m": None,
        "agent": None,
        "obstacle": None,
        "time_s": None,
    }
    if obs["count"]:
        k, i, s = np.unravel_index(int(np.argmin(clr)), clr.shape)
        if np.isfinite(clr[k, i, s]):
            obs.update(
                min_clearance_m=float(clr[k, i, s]),
                agent=int(i),
                obstacle=int(s),
                time_s=float(log.t[k]),
            )
    return obs


def _world(log: SimLog) -> dict[str, Any]:
    """Who was in the swarm, and the events: every one's message, the refused joins."""
    active = log.active_mask()
    return {
        "min_active_agents": int(active.sum(axis=1).min()),
        "events": [e.get("message", "") for e in log.events],
        "refused_joins": [e.get("message", "") for e in log.refused_joins],
    }


def _inputs(log: SimLog, spec: ProblemSpec) -> dict[str, Any]:
    """How far the applied inputs leave their bounds and rate limits."""
    inputs: dict[str, Any] = {
        "bounds_excess": 0.0,
        "rate_excess_rad": 0.0,
        "rate_steps_over_1e-3": 0,
    }
    if log.steps:
        inputs["bounds_excess"] = metrics.bounds_excess(log.u, spec.inputs.min, spec.inputs.max)
        inputs["rate_excess_rad"] = metrics.rate_excess(log.u, log.u_prev0, spec.inputs.rate_max)
        prev = np.concatenate([log.u_prev0[None], log.u[:-1]])
        d = np.abs(log.u[..., 1:3] - prev[..., 1:3]) - np.asarray(spec.inputs.rate_max)
        inputs["rate_steps_over_1e-3"] = int(np.sum(np.any(d > 1e-3, axis=(1, 2))))
    return inputs


def _statuses(log: SimLog) -> dict[str, Any]:
    """Steps per exit status (the solver's in code order, then NoAnswer), their shares, and
    the share not converged: of steps without a usable status (Converged,
    ConvergedUnreachable, Infeasible; a step without an answer is not converged either)."""
    counts = Counter(log.exit_status)
    order = [s for s in EXIT_STATUSES if s in counts] + sorted(set(counts) - set(EXIT_STATUSES))
    k = len(log.exit_status)
    return {
        "exit_status": {s: counts[s] for s in order},
        "exit_status_share": {s: counts[s] / k for s in order},
        "not_converged_share": sum(not is_usable(s) for s in log.exit_status) / k if k else 0.0,
    }


def _solver(log: SimLog, deadline_ms: float) -> dict[str, Any]:
    """Solve and round-trip times, iterations, work, residuals and exit statuses."""
    st = log.solve_time_ms
    return {
        "deadline_ms": deadline_ms,
        "mean_ms": float(st.mean()) if st.size else 0.0,
        "median_ms": float(np.median(st)) if st.size else 0.0,
        "p99_ms": float(np.percentile(st, 99)) if st.size else 0.0,
        "max_ms": float(st.max()) if st.size else 0.0,
        "max_step": int(np.argmax(st)) if st.size else None,
        "steps_over_deadline": int(np.sum(st > deadline_ms)),
        "roundtrip_mean_ms": float(log.roundtrip_ms.mean()) if st.size else 0.0,
        "roundtrip_max_ms": float(log.roundtrip_ms.max()) if st.size else 0.0,
        "mean_outer_iterations": float(log.outer_iterations.mean()) if st.size else 0.0,
        "max_outer_iterations": int(log.outer_iterations.max()) if st.size else 0,
        "mean_inner_iterations": float(log.inner_iterations.mean()) if st.size else 0.0,
        **_work(log),
        "max_f_inf": _max_known(log.f_inf) if st.size else 0.0,
        **_statuses(log),
        **_violation_left(log),
        "recovered_steps": int(sum(bool(v) for v in log.recovered)),
    }


def _estimator(log: SimLog) -> dict[str, Any] | None:
    """The disturbance estimates (final, mean of the last 2 s, largest), when logged."""
    if log.disturbance is None or not log.steps:
        return None
    last = log.disturbance[log.t[:-1] >= log.t[-2] - 2.0]  # estimates of the last 2 s
    return {
        "final_m_s2": log.disturbance[-1].tolist(),
        "mean_last_2s_m_s2": last.mean(axis=0).tolist(),
        "max_abs_m_s2": float(np.abs(log.disturbance).max()),
    }


def summarize(log: SimLog, spec: ProblemSpec | None = None) -> dict[str, Any]:
    """All figures of merit of a run as a JSON-ready dict (distances m, times s / ms)."""
    spec = spec or log.spec()
    pos = log.x[:, :, :3]
    return {
        "problem": spec.name,
        "agents": log.agents,
        "steps": log.steps,
        "duration_s": float(log.t[-1]),
        "seed": log.seed,
        "transport": log.transport,
        "wall_time_s": log.wall_time_s,
        "noise": log.scenario.get("noise", {}),
        "tracking": _tracking(log, spec, pos),
        "separation": _separation(log, spec),
        "obstacles": _obstacles(log, spec),
        "world": _world(log),
        "inputs": _inputs(log, spec),
        "solver": _solver(log, spec.horizon.ts * 1e3),
        "estimator": _estimator(log),
    }


def _f(v: Any, fmt: str = ".3f", unit: str = "") -> str:
    return "-" if v is None else f"{v:{fmt}}{unit}"


def _solver_rows(sol: dict[str, Any]) -> list[tuple[str, str]]:
    """The table rows of the solver's figures (times, iterations, work, statuses, the
    violation left, faults)."""
    rows: list[tuple[str, str]] = []
    rows.append(
        (
            "solve time",
            f"mean {sol['mean_ms']:.2f}, median {sol['median_ms']:.2f}, "
            f"p99 {sol['p99_ms']:.2f}, max {sol['max_ms']:.2f} ms; "
            f"{sol['steps_over_deadline']} steps over {sol['deadline_ms']:g} ms",
        )
    )
    rows.append(
        (
            "iterations",
            f"outer mean {sol['mean_outer_iterations']:.2f} (max "
            f"{sol['max_outer_iterations']}), inner mean "
            f"{sol['mean_inner_iterations']:.1f}; max ||F||_inf {sol['max_f_inf']:.2e}",
        )
    )
    if sol.get("mean_grad_evaluations") is not None:
        rows.append(
            (
                "work per step",
                f"gradient evaluations mean {sol['mean_grad_evaluations']:.1f}, max "
                f"{sol['max_grad_evaluations']} (step {sol['max_work_step']})",
            )
        )
    share = sol.get("exit_status_share", {})
    statuses = ", ".join(
        f"{k} {v}" + (f" ({share[k]:.1%})" if k in share else "")
        for k, v in sol["exit_status"].items()
    )
    if "not_converged_share" in sol:
        statuses += f"; not converged {sol['not_converged_share']:.1%}"
    rows.append(("exit status", statuses))
    if sol.get("infeasible_max_depth_m") is not None:
        rows.append(
            (
                "violation left",
                f"{sol['exit_status'].get(INFEASIBLE, 0)} {INFEASIBLE} steps, the solver's "
                f"max_depth: median {1e3 * sol['infeasible_median_depth_m']:.1f} mm, max "
                f"{1e3 * sol['infeasible_max_depth_m']:.1f} mm (step "
                f"{sol['infeasible_max_depth_step']}; mrad for a rate term), up to "
                f"{sol['infeasible_max_violated']} terms violated",
            )
        )
    if sol.get("recovered_steps"):
        rows.append(
            (
                "faults",
                f"{sol['recovered_steps']} steps flown on the fallback plan "
                "(no usable answer from the solver)",
            )
        )
    return rows


def _rows(s: dict[str, Any]) -> list[tuple[str, str]]:
    sep, obs, inp, sol = s["separation"], s["obstacles"], s["inputs"], s["solver"]
    rows = [
        (
            "run",
            f"{s['problem']}, {s['agents']} agents, {s['steps']} steps "
            f"({s['duration_s']:.2f} s), seed {s['seed']}, {s['transport']}, "
            f"{s['wall_time_s']:.1f} s wall",
        )
    ]
    for a in s["tracking"]:
        rows.append(
            (
                f"agent {a['agent']} position error",
                f"final {_f(a['final_error_m'])} m; last 2 s: mean "
                f"{_f(a['mean_error_last_2s_m'])} m, offset of the mean position "
                f"{_f(a['offset_last_2s_m'])} m",
            )
        )
    if sep["min_distance_m"] is not None:
        rows.append(
            (
                "min separation",
                f"{sep['min_distance_m']:.3f} m (pair {sep['pair'][0]}-{sep['pair'][1]} "
                f"at t = {sep['time_s']:.2f} s); r_safety {sep['r_safety_m']:g} m, "
                f"margin {sep['margin_m']:g} m, shortfall {sep['shortfall_m']:.3f} m",
            )
        )
    if obs["count"]:
        rows.append(
            (
                "obstacles",
                f"max penetration {obs['max_penetration_m']:.3f} m; min "
                f"clearance {_f(obs['min_clearance_m'])} m (agent {obs['agent']}, "
                f"obstacle {obs['obstacle']}, t = {_f(obs['time_s'], '.2f')} s); margin "
                f"{obs['margin_m']:g} m"
                + ("; moving, at their true positions" if obs.get("moving") else ""),
            )
        )
    world = s.get("world") or {}
    if world.get("events"):
        rows.append(
            (
                "events",
                f"{len(world['events'])} ({len(world['refused_joins'])} joins refused), at "
                f"least {world['min_active_agents']} agents in the swarm: "
                + "; ".join(world["events"]),
            )
        )
    est = s.get("estimator")
    if est is not None:
        mean = np.asarray(est["mean_last_2s_m_s2"])
        rows.append(
            (
                "disturbance estimate",
                "last 2 s, mean over agents (dx, dy, dz) = "
                f"({', '.join(f'{v:.3f}' for v in mean.mean(axis=0))}) m/s^2; "
                f"largest |d| {est['max_abs_m_s2']:.3f} m/s^2",
            )
        )
    rows.append(
        (
            "inputs",
            f"bounds excess {inp['bounds_excess']:.2e}, rate excess "
            f"{inp['rate_excess_rad']:.2e} rad ({inp['rate_steps_over_1e-3']} steps "
            "> 1e-3)",
        )
    )
    rows += _solver_rows(sol)
    return rows


def format_table(s: dict[str, Any]) -> str:
    """Plain-text two-column table for the terminal."""
    rows = _rows(s)
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(w)}  {v}" for k, v in rows)


def to_markdown(s: dict[str, Any]) -> str:
    """The summary as a Markdown page."""
    lines = [
        f"# Closed-loop run: {s['problem']} ({s['agents']} agents)",
        "",
        "Recomputed in NumPy from `log.json`; distances in metres, nominal radii.",
        "",
        "| quantity | value |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v} |" for k, v in _rows(s)]
    lines += [
        "",
        "## Per agent",
        "",
        "Position error = distance to the reference (a trajectory's point at t); the offset "
        "is the distance of the mean position over the last 2 s to the reference; over the "
        "states at which the agent is in the swarm (- when it is out).",
        "",
        "| agent | final error (m) | mean error last 2 s (m) | max error last 2 s (m) | "
        "offset last 2 s (m) |",
        "|---|---|---|---|---|",
    ]
    lines += [
        f"| {a['agent']} | {_f(a['final_error_m'], '.4f')} | "
        f"{_f(a['mean_error_last_2s_m'], '.4f')} | "
        f"{_f(a['max_error_last_2s_m'], '.4f')} | {_f(a['offset_last_2s_m'], '.4f')} |"
        for a in s["tracking"]
    ]
    return "\n".join(lines) + "\n"


def write_summary(s: dict[str, Any], out_dir: str | Path) -> Path:
    """Write ``summary.md`` and ``summary.json`` into out_dir; returns the Markdown path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / SUMMARY_JSON).write_text(json.dumps(s, indent=2) + "\n")
    md = out / SUMMARY_MD
    md.write_text(to_markdown(s))
    return md


__all__ = [
    "SETTLE_WINDOW_S",
    "format_table",
    "obstacle_clearances",
    "pair_distances",
    "state_refs",
    "summarize",
    "to_markdown",
    "write_summary",
]
