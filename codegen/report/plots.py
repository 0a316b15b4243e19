"""Figures of a closed-loop run, like the paper's (matplotlib, Agg backend, PNG).

matplotlib is an optional extra (``pip install cnmpc-gen[plots]``); it is imported lazily, so
the rest of cnmpc-gen works without it. :func:`plot_all` writes every figure and returns the
paths. Distances are in metres, angles in radians, times in seconds.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from codegen.report.summary import obstacle_clearances, pair_distances, state_refs
from codegen.sim.log import SimLog
from codegen.spec.models import ProblemSpec

DPI = 120
#: the horizontal lines of a bound the flight must keep and of a solver setting
_BOUND = {"color": "r", "ls": "--", "lw": 1}
_SETTING = {"color": "0.5", "ls": ":", "lw": 1}


def pyplot() -> Any:
    try:
        import matplotlib
    except ImportError as e:
        raise ImportError(
            "plotting needs matplotlib: pip install 'cnmpc-gen[plots]' "
            "(or pip install matplotlib), or pass --no-plots"
        ) from e
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


#: Most agents a legend names one by one; beyond, it keeps the bounds and settings only (200
#: agent entries cost most of a figure's time and would cover the plot).
LEGEND_AGENTS = 20


def _agent(i: int, n: int) -> str | None:
    """Agent i's legend label among n agents (None beyond :data:`LEGEND_AGENTS`)."""
    return f"agent {i}" if n <= LEGEND_AGENTS else None


def _colors(n: int) -> list:
    plt = pyplot()
    cmap = plt.get_cmap("tab10" if n <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(n)]


def _save(fig: Any, path: Path) -> Path:
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    pyplot().close(fig)
    return path


def _title(log: SimLog, what: str) -> str:
    return f"{log.problem['name']} ({log.agents} agents, seed {log.seed}): {what}"


def _closest_pair(log: SimLog, spec: ProblemSpec) -> tuple[int, tuple[int, int], float] | None:
    if log.agents < 2:
        return None
    dist, pairs = pair_distances(log, spec.separation.half_height)
    k, c = np.unravel_index(int(np.argmin(dist)), dist.shape)
    if not np.isfinite(dist[k, c]):
        return None
    return int(k), pairs[c], float(dist[k, c])


def _positions(log: SimLog) -> np.ndarray:
    """(K+1, Na, 3) positions, NaN where the agent is out of the swarm (its line breaks)."""
    return np.where(log.active_mask()[..., None], log.x[:, :, :3], np.nan)


def _obstacle_tracks(ax: Any, log: SimLog, z: float | None = None) -> None:
    """The path of every moving obstacle's centre (dotted), at height z (None: top view)."""
    rows = log.obstacle_rows()
    for s in range(rows.shape[1]):
        if rows[0, s, 3] <= 0 or np.all(rows[:, s, :2] == rows[0, s, :2]):
            continue
        xy = rows[:, s, :2]
        label = "moving obstacle's centre" if s == 0 else None
        if z is None:
            ax.plot(xy[:, 0], xy[:, 1], ":", color="0.25", lw=1.2, label=label)
        else:
            ax.plot(xy[:, 0], xy[:, 1], np.full(len(xy), z), ":", color="0.25", lw=1.2)


def _moving_instants(log: SimLog, count: int) -> np.ndarray:
    """`count` time indices spread over the part of the run where the agents move."""
    speed = np.linalg.norm(log.x[:, :, 3:5], axis=-1).mean(axis=1)
    moving = np.nonzero(speed > 0.2 * max(speed.max(), 1e-9))[0]
    if moving.size < 2:
        moving = np.arange(len(log.t))
    return np.linspace(moving[0], moving[-1], count + 2).astype(int)[1:-1]


def plot_paths_3d(log: SimLog, spec: ProblemSpec, path: Path) -> Path:
    """3D paths with the cylinders drawn to scale (equal axes), start and goal marked."""
    plt = pyplot()
    fig = plt.figure(figsize=(9, 7))
    ax = fig.add_subplot(projection="3d")
    pos = _positions(log)
    cols = _colors(log.agents)
    goals = state_refs(log, spec)[-1, :, :3]
    lo = np.minimum(np.nanmin(pos.reshape(-1, 3), 0), goals.min(0)) - 0.3
    hi = np.maximum(np.nanmax(pos.reshape(-1, 3), 0), goals.max(0)) + 0.3
    rows = log.obstacle_rows()
    for ox, oy, _oz, r, *_v in rows.reshape(-1, 7):
        if r <= 0:
            continue
        lo[:2] = np.minimum(lo[:2], [ox - r, oy - r])
        hi[:2] = np.maximum(hi[:2], [ox + r, oy + r])
    zlo, zhi = min(lo[2], 0.0), max(hi[2], 1.5)
    moving = bool(np.any(rows[..., 5:7] != 0))
    # the cylinders where they end (moving ones also faint where they start)
    for alpha, at in ((0.35, rows[-1]), *(((0.12, rows[0]),) if moving else ())):
        for ox, oy, oz, r, length, *_v in at:
            if r <= 0:
                continue
            z0, z1 = max(oz - length / 2, zlo), min(oz + length / 2, zhi)
            th, zz = np.meshgrid(np.linspace(0, 2 * np.pi, 48), np.linspace(z0, z1, 2))
            ax.plot_surface(
                ox + r * np.cos(th),
                oy + r * np.sin(th),
                zz,
                color="0.55",
                alpha=alpha,
                linewidth=0,
                shade=True,
            )
    _obstacle_tracks(ax, log, zlo)
    for i in range(log.agents):
        ax.plot(*pos[:, i].T, color=cols[i], lw=1.6, label=_agent(i, log.agents))
        ax.scatter(*log.x[0, i, :3], color=cols[i], marker="o", s=25)
        ax.scatter(*goals[i], color=cols[i], marker="x", s=40)
    span = hi - lo
    span[2] = zhi - zlo
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(zlo, zhi)
    # x and y to scale (cylinders are round); z stretched when it would be a thin slab.
    stretch = max(1.0, 0.3 * max(span[0], span[1]) / max(span[2], 1e-3))
    ax.set_box_aspect((span[0], span[1], span[2] * stretch))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    note = f"; z stretched x{stretch:.1f}" if stretch > 1.05 else ""
    note += "; moving ones at the end, faint at the start" if moving else ""
    ax.set_title(_title(log, f"3D paths (o start, x goal; grey: cylinders{note})"))
    if log.agents <= LEGEND_AGENTS:
        ax.legend(loc="upper left", fontsize=8, ncols=2)
    return _save(fig, path)


def plot_top_view(log: SimLog, spec: ProblemSpec, path: Path) -> Path:
    """Top view: paths, cylinders (nominal and planning radius) and r_safety/2 circles around
    every agent at the closest approach (and at a few other instants, faint)."""
    plt = pyplot()
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(10, 7))
    pos = _positions(log)
    cols = _colors(log.agents)
    close = _closest_pair(log, spec)
    rows = log.obstacle_rows()
    at = rows[close[0] if close is not None else -1]  # moving: where they were then
    for ox, oy, _oz, r, *_v in rows[0] if np.any(rows[..., 5:7] != 0) else ():
        if r > 0:
            ax.add_patch(Circle((ox, oy), r, fill=False, color="0.6", lw=0.8, ls=":"))
    _obstacle_tracks(ax, log)
    for s, (ox, oy, _oz, r, _l, *_v) in enumerate(at):
        if r <= 0:
            continue
        ax.add_patch(
            Circle(
                (ox, oy),
                r,
                color="0.6",
                alpha=0.6,
                lw=0,
                label="obstacle (nominal r)" if s == 0 else None,
            )
        )
        if spec.obstacles.margin > 0:
            ax.add_patch(
                Circle(
                    (ox, oy),
                    r + spec.obstacles.margin,
                    fill=False,
                    ls="--",
                    color="0.35",
                    lw=1,
                    label="obstacle + margin (planned)" if s == 0 else None,
                )
            )
    for i in range(log.agents):
        ax.plot(pos[:, i, 0], pos[:, i, 1], color=cols[i], lw=1.4, label=_agent(i, log.agents))
        ax.plot(*log.x[0, i, :2], "o", color=cols[i], ms=5)
        if log.steps:
            ax.plot(*state_refs(log, spec)[-1, i, :2], "x", color=cols[i], ms=8, mew=2)
    half = spec.separation.r_safety / 2
    instants = _moving_instants(log, 3)
    for k in instants:
        for i in range(log.agents):
            ax.add_patch(
                Circle(
                    (pos[k, i, 0], pos[k, i, 1]), half, fill=False, color=cols[i], lw=0.6, alpha=0.4
                )
            )
    times = ", ".join(f"{log.t[k]:.1f}" for k in instants)
    ax.plot([], [], color="0.4", lw=0.8, alpha=0.6, label=f"r_safety/2 at t = {times} s")
    if close is not None:
        k, (a, b), d = close
        for i in range(log.agents):
            ax.add_patch(
                Circle(
                    (pos[k, i, 0], pos[k, i, 1]),
                    half,
                    fill=False,
                    color=cols[i],
                    lw=1.6,
                    ls="-" if i in (a, b) else ":",
                )
            )
        mid = (pos[k, a, :2] + pos[k, b, :2]) / 2
        ax.annotate(
            f"closest: agents {a}-{b}\n{d:.3f} m at t = {log.t[k]:.2f} s",
            mid,
            xytext=(45, -60),
            textcoords="offset points",
            fontsize=9,
            bbox={"fc": "white", "alpha": 0.85, "ec": "0.6"},
            arrowprops={"arrowstyle": "->", "color": "k"},
        )
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.set_title(
        _title(
            log, f"top view; circles r_safety/2 = {half:g} m around agents (bold: closest approach)"
        ),
        fontsize=10,
    )
    # Below the axes: inside, it can cover the paths or the closest-approach label.
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), fontsize=8, ncols=4)
    return _save(fig, path)


def plot_distances(log: SimLog, spec: ProblemSpec, path: Path) -> Path:
    """Pairwise horizontal distances over time with r_safety (and the planning radius); below,
    each agent's clearance to the nearest cylinder."""
    plt = pyplot()
    has_obs = bool(np.any(log.obstacles[:, 3] > 0)) if log.obstacles.size else False
    out = not log.active_mask().all()
    fig, axes = plt.subplots(
        2 if has_obs else 1, 1, figsize=(10, 7 if has_obs else 4.5), sharex=True, squeeze=False
    )
    ax = axes[0, 0]
    r_s, margin = spec.separation.r_safety, spec.separation.margin
    top = max(2.0, 3 * r_s)
    if log.agents > 1:
        dist, pairs = pair_distances(log, spec.separation.half_height)
        # Only pairs that come into view: at 200 agents, 400 of the 19,900 (the others would
        # be drawn above the axes, at a cost of seconds).
        for c in np.flatnonzero(dist.min(axis=0, initial=np.inf) < top):
            i, k = pairs[c]
            ax.plot(
                log.t, dist[:, c], lw=0.9, alpha=0.7, label=f"{i}-{k}" if len(pairs) <= 10 else None
            )
        ax.plot(log.t, dist.min(axis=1), color="k", lw=1.8, label="min over pairs")
    ax.axhline(r_s, color="r", lw=1.5, label=f"r_safety = {r_s:g} m")
    if margin > 0:
        ax.axhline(r_s + margin, **_BOUND, label=f"planned {r_s + margin:g} m")
    ax.set_ylim(0, top)
    ax.set_ylabel("horizontal distance (m)")
    ax.set_title(_title(log, "pairwise distances" + (" (agents in the swarm)" if out else "")))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncols=3)
    if has_obs:
        ax = axes[1, 0]
        clr = obstacle_clearances(log).min(axis=2)
        cols = _colors(log.agents)
        for i in range(log.agents):
            ax.plot(log.t, clr[:, i], color=cols[i], lw=1.1, label=_agent(i, log.agents))
        ax.axhline(0, color="r", lw=1.5, label="cylinder surface")
        if spec.obstacles.margin > 0:
            ax.axhline(spec.obstacles.margin, **_BOUND, label=f"margin {spec.obstacles.margin:g} m")
        ax.set_ylim(-0.1, 1.5)
        moving = bool(np.any(log.obstacle_rows()[..., 5:7] != 0))
        ax.set_ylabel(
            "clearance to nearest\ncylinder (m)" + ("\n(true position)" if moving else "")
        )
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8, ncols=4)
    axes[-1, 0].set_xlabel("time (s)")
    return _save(fig, path)


def plot_solver(log: SimLog, spec: ProblemSpec, path: Path) -> Path:
    """Solve time per step with the deadline, outer iterations and ||F||_inf."""
    plt = pyplot()
    fig, axes = plt.subplots(
        3, 1, figsize=(10, 7.5), sharex=True, gridspec_kw={"height_ratios": [2.2, 1, 1]}
    )
    t = log.t[:-1]
    deadline = spec.horizon.ts * 1e3
    ax = axes[0]
    ax.plot(t, log.solve_time_ms, lw=0.9, color="C0", label="solve time")
    ax.axhline(deadline, color="r", lw=1.2, label=f"deadline Ts = {deadline:g} ms")
    st = log.solve_time_ms
    stats = ""
    if st.size:
        ax.axhline(st.mean(), color="C1", ls="--", lw=1, label=f"mean {st.mean():.2f} ms")
        stats = (
            f"median {np.median(st):.2f}, p99 {np.percentile(st, 99):.2f}, max "
            f"{st.max():.2f} ms; {int(np.sum(st > deadline))} over deadline"
        )
    if st.size and st.max() > 0 and st.max() / max(np.median(st), 1e-3) > 30:
        ax.set_yscale("log")
        ax.set_ylim(top=max(st.max(), deadline) * 3)
    else:
        ax.set_ylim(0, max(st.max() if st.size else 0.0, deadline) * 1.15)
    ax.set_ylabel("solve time (ms)")
    ax.set_title(_title(log, f"solver ({log.transport} transport)"))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, title=stats if st.size else None, title_fontsize=8)
    ax = axes[1]
    ax.step(t, log.outer_iterations, where="post", lw=0.9, color="C2")
    built = log.crate.get("solver", {})  # the settings the crate was built with
    max_outer = built.get("max_outer_iterations", spec.solver.max_outer_iterations)
    ax.axhline(max_outer, **_SETTING, label="max")
    ax.set_ylabel("outer\niterations")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    # The tolerance bounds the terms' depths ("met"); logs from solvers without depths show
    # ||F||_inf, which the tolerance bounded until 0.6.0.
    depth = log.max_depth is not None
    shown = log.f_inf if log.max_depth is None else np.nan_to_num(log.max_depth, nan=0.0)
    ax.semilogy(t, np.maximum(shown, 1e-12), lw=0.9, color="C3")
    tol = spec.solver.infeasibility_tolerance
    ax.axhline(tol, **_SETTING, label=f"tolerance {tol:g}")
    ax.set_ylim(bottom=1e-9)
    ax.set_ylabel("worst depth (m, rad)" if depth else "||F(z)||_inf")
    ax.set_xlabel("time (s)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    return _save(fig, path)


def plot_inputs(log: SimLog, spec: ProblemSpec, path: Path) -> Path:
    """Inputs T, phi_ref, theta_ref of every agent with their bounds."""
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(10, 8), sharex=True)
    cols = _colors(log.agents)
    names = ("thrust T (m/s²)", "roll ref. φ_ref (rad)", "pitch ref. θ_ref (rad)")
    t = log.t[:-1]
    for k, ax in enumerate(axes):
        for i in range(log.agents):
            ax.step(
                t, log.u[:, i, k], where="post", color=cols[i], lw=0.9, label=_agent(i, log.agents)
            )
        lo, hi = spec.inputs.min[k], spec.inputs.max[k]
        ax.axhline(lo, **_BOUND, label="bounds")
        ax.axhline(hi, **_BOUND)
        pad = 0.08 * (hi - lo)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(names[k])
        ax.grid(alpha=0.3)
    axes[0].set_title(
        _title(log, f"inputs (rate limit {spec.inputs.rate_max[0]:g} rad per step on φ_ref, θ_ref)")
    )
    handles, labels = axes[0].get_legend_handles_labels()
    axes[0].legend(
        handles[: log.agents + 1],
        labels[: log.agents + 1],
        loc="upper right",
        fontsize=8,
        ncols=min(log.agents + 1, 6),
    )
    axes[-1].set_xlabel("time (s)")
    return _save(fig, path)


def plot_tracking(log: SimLog, spec: ProblemSpec, path: Path) -> Path:
    """Positions x, y, z of every agent against their references."""
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(10, 7.5), sharex=True)
    cols = _colors(log.agents)
    sc = spec.scenario
    smooth = sc is not None and bool(sc.trajectories)
    refs = state_refs(log, spec) if log.steps or smooth else log.x
    pos = _positions(log)
    for k, ax in enumerate(axes):
        for i in range(log.agents):
            ax.plot(log.t, pos[:, i, k], color=cols[i], lw=1.1, label=_agent(i, log.agents))
            if smooth:
                ax.plot(log.t, refs[:, i, k], color=cols[i], lw=0.8, ls="--")
            else:
                ax.step(log.t, refs[:, i, k], where="post", color=cols[i], lw=0.8, ls="--")
        ax.set_ylabel(f"{'xyz'[k]} (m)")
        ax.grid(alpha=0.3)
    axes[0].set_title(_title(log, "positions (solid) and references (dashed)"))
    if log.agents <= LEGEND_AGENTS:
        axes[0].legend(loc="best", fontsize=8, ncols=min(log.agents, 6))
    axes[-1].set_xlabel("time (s)")
    return _save(fig, path)


FIGURES = {
    "paths_3d": plot_paths_3d,
    "top_view": plot_top_view,
    "distances": plot_distances,
    "solver": plot_solver,
    "inputs": plot_inputs,
    "tracking": plot_tracking,
}


def plot_all(log: SimLog, spec: ProblemSpec | None, out_dir: str | Path) -> list[Path]:
    """Write every figure as out_dir/<name>.png; returns the paths in FIGURES order."""
    pyplot()
    spec = spec or log.spec()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [fn(log, spec, out / f"{name}.png") for name, fn in FIGURES.items()]


__all__ = [
    "FIGURES",
    "plot_all",
    "plot_distances",
    "plot_inputs",
    "plot_paths_3d",
    "plot_solver",
    "plot_top_view",
    "plot_tracking",
]
