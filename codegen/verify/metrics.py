"""Cost and constraint violations recomputed in plain NumPy (no CasADi, no solver report).

Tests, the simulator and the benchmark judge solutions with these, so a bug in the generated
code cannot hide behind its own numbers. Distances are in metres, angles in radians.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from codegen.spec.layout import NO, Layout
from codegen.spec.models import ProblemSpec
from codegen.symbolic.dynamics import rollout_np, steady_state_np


@dataclass(frozen=True)
class Violations:
    """Largest violation of each constraint family (0 when satisfied)."""

    obstacle: float  #: deepest penetration into a cylinder, m
    separation: float  #: largest shortfall below r_safety for a pair within the half-height, m
    rate: float  #: largest excess of |delta phi_ref| or |delta theta_ref| over its limit, rad
    bounds: float  #: largest excess of an input over its box, input units

    def max(self) -> float:
        return max(self.obstacle, self.separation, self.rate, self.bounds)


def _layout(spec: ProblemSpec) -> Layout:
    return Layout.from_spec(spec)


def predicted_obstacles(spec: ProblemSpec, p: np.ndarray) -> np.ndarray:
    """(N+1, M, 5) obstacle rows at predicted states j = 0..N: each slot's centre moved by its
    velocity (p's obstacle_velocity block) for j Ts, as the OCP predicts it (docs/model.md)."""
    lay = _layout(spec)
    blocks = lay.unpack_p(p)
    rows = np.repeat(blocks["obstacles"][None], lay.horizon + 1, axis=0)
    t = np.arange(lay.horizon + 1)[:, None] * spec.horizon.ts
    rows[..., :2] += t[..., None] * blocks["obstacle_velocity"][None]
    return rows


def active_agents(spec: ProblemSpec, p: np.ndarray) -> np.ndarray:
    """(Na,) True for every agent p's inactive block leaves active."""
    return _layout(spec).unpack_p(p)["inactive"] == 0


def stage_references(spec: ProblemSpec, p: np.ndarray) -> np.ndarray:
    """(N+1, Na, 8) the reference of every stage j = 0..N: the trajectory window in a
    trajectory build, else x_ref at every stage."""
    lay = _layout(spec)
    blocks = lay.unpack_p(p)
    if lay.trajectory:
        return blocks["reference_trajectory"].copy()
    return np.repeat(blocks["x_ref"][None], lay.horizon + 1, axis=0)


def predicted_states(spec: ProblemSpec, p: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N+1, Na, 8) states predicted by the Euler model from p's x0 and z's inputs; an
    inactive agent is not part of the plan: its states are x0 held (as the crate's)."""
    lay = _layout(spec)
    blocks = lay.unpack_p(p)
    xs = rollout_np(
        blocks["x0"], lay.z_to_inputs(z), spec.model, spec.horizon.ts, blocks["disturbance"]
    )
    off = blocks["inactive"] != 0
    xs[:, off] = blocks["x0"][off]
    return xs


def cost(spec: ProblemSpec, p: np.ndarray, z: np.ndarray) -> float:
    """l(z, p) of docs/model.md (the j = 0 state term included), with the soft margins' cost
    when the problem has them."""
    lay = _layout(spec)
    blocks = lay.unpack_p(p)
    u = lay.z_to_inputs(z)
    xs = predicted_states(spec, p, z)
    w, m = spec.weights, spec.model
    # Offset-free targets (docs/model.md): the attitude and input that hold still against d.
    ss = steady_state_np(blocks["disturbance"], m)  # (Na, 3): T, phi, theta
    x_ref = stage_references(spec, p)  # (N+1, Na, 8)
    x_ref[..., 6:8] += ss[None, :, 1:3]
    u_ref = np.asarray(spec.u_ref)[None] + np.stack(
        [ss[:, 0] - m.g, ss[:, 1] / m.K_phi, ss[:, 2] / m.K_theta], axis=-1
    )
    # An inactive agent has no term: its rows are left out of every sum.
    on = active_agents(spec, p)
    dx = (x_ref - xs)[:, on]
    state = np.sum(np.asarray(w.Qx) * dx[:-1] ** 2) + np.sum(np.asarray(w.terminal) * dx[-1] ** 2)
    prev = np.concatenate([blocks["u_prev"][None], u[:-1]])
    return float(
        state
        + np.sum(np.asarray(w.Qu) * (u_ref - u)[:, on] ** 2)
        + np.sum(np.asarray(w.Qdu) * (u - prev)[:, on] ** 2)
        + soft_margin_cost(spec, xs[1:, on, :3])
    )


def soft_margin_cost(spec: ProblemSpec, positions: np.ndarray) -> float:
    """The soft margins' part of the cost (``separation.soft_weight``; 0 with hard margins)
    at predicted positions (N, Na, 3), j = 1..N: soft_weight times the Huber function of the
    normalized depth of every pair inside the planning cylinder (docs/solver.md, "Soft
    margins")."""
    sep = spec.separation
    if sep.soft_price == 0.0:
        return 0.0
    pos = np.asarray(positions, float)
    na = pos.shape[1]
    rs, big_l = sep.planning_radius, sep.planning_half_height
    total = 0.0
    for i in range(na):
        for k in range(i + 1, na):
            d = pos[:, i] - pos[:, k]
            g = (
                np.maximum(big_l - d[:, 2], 0.0)
                * np.maximum(big_l + d[:, 2], 0.0)
                * (rs**2 - d[:, 0] ** 2 - d[:, 1] ** 2)
                / (big_l**2 * 2 * rs)
            )
            d = np.maximum(g, 0.0)
            eps = sep.soft_smoothing
            total += float(np.sum(np.where(d < eps, d**2 / (2 * eps), d - eps / 2)))
    return sep.soft_price * total


def obstacle_rows(obstacles: np.ndarray, rows: int | None = None) -> np.ndarray:
    """Obstacle rows (ox oy oz r l) as (M, 5), or per row of positions as (T, M, 5) when
    `obstacles` is (T, M, 5) (moving obstacles: each time's true or predicted rows)."""
    arr = np.asarray(obstacles, float)
    if arr.ndim == 3:
        if rows is not None and arr.shape[0] != rows:
            raise ValueError(f"obstacles: {arr.shape[0]} rows of times for {rows} positions")
        return arr[..., :NO]
    return arr.reshape(-1, arr.shape[-1] if arr.size else NO)[:, :NO]


def obstacle_clearance(
    positions: np.ndarray, obstacles: np.ndarray, margin: float = 0.0
) -> np.ndarray:
    """Horizontal distance of positions (..., Na, 3) to every cylinder surface (radius grown by
    `margin`), shape (..., Na, n_obstacles): positive outside, inf where the point is above or
    below the cylinder or the obstacle is inactive (r = 0). `obstacles`: (M, 5) rows, or
    (T, M, 5) rows per time for positions (T, Na, 3) (moving obstacles)."""
    pos = np.asarray(positions, float)
    rows = obstacle_rows(obstacles, pos.shape[0] if pos.ndim == 3 else None)
    per_t = rows.ndim == 3
    out = np.full((*pos.shape[:-1], rows.shape[-2]), np.inf)
    for s in range(rows.shape[-2]):
        o = rows[:, s][:, None] if per_t else rows[s]
        ox, oy, oz, r, length = (o[..., q] for q in range(NO))
        rho = np.hypot(pos[..., 0] - ox, pos[..., 1] - oy)
        inside = (np.abs(pos[..., 2] - oz) < length / 2) & (r > 0)
        out[..., s] = np.where(inside, rho - (r + margin), np.inf)
    return out


def obstacle_penetration(
    positions: np.ndarray, obstacles: np.ndarray, margin: float = 0.0
) -> float:
    """Deepest penetration of positions (..., 3) into active cylinders (rows ox oy oz r l,
    or (T, M, 5) rows per time for positions (T, Na, 3)), with radii grown by `margin`; 0 when
    none is entered."""
    pos = np.asarray(positions, float)
    if np.asarray(obstacles).ndim != 3:
        pos = pos.reshape(-1, 1, 3)
    clr = obstacle_clearance(pos, obstacles, margin)
    return max(float(-clr.min()), 0.0) if clr.size else 0.0


def pair_distances(
    positions: np.ndarray, half_height: float
) -> tuple[np.ndarray, list[tuple[int, int]]]:
    """Horizontal distance of every pair i < k over positions (T, Na, 3): shape (T, n_pairs),
    inf where the pair is at least `half_height` apart vertically (the separation constraint
    does not apply there); and the pairs in that column order."""
    pos = np.asarray(positions, float)
    na = pos.shape[1]
    pairs = [(i, k) for i in range(na) for k in range(i + 1, na)]
    out = np.full((pos.shape[0], len(pairs)), np.inf)
    for c, (i, k) in enumerate(pairs):
        d = pos[:, i] - pos[:, k]
        rho = np.hypot(d[:, 0], d[:, 1])
        out[:, c] = np.where(np.abs(d[:, 2]) < half_height, rho, np.inf)
    return out, pairs


def separation_shortfall(positions: np.ndarray, r_safety: float, half_height: float) -> float:
    """Largest r_safety - horizontal distance over pairs closer than half_height vertically;
    positions (T, Na, 3); 0 when no pair is inside the separation cylinder."""
    dist, _ = pair_distances(positions, half_height)
    return max(float(r_safety - dist.min()), 0.0) if dist.size else 0.0


def separation_depth(positions: np.ndarray, r_safety: float, half_height: float) -> np.ndarray:
    """Per row of positions (T, Na, 3): how far the deepest pair is inside the finite
    separation cylinder, min(r_safety - horizontal distance, half_height - |dz|), the distance
    it must move to leave it (0 when no pair is inside). Unlike
    :func:`separation_shortfall` (the horizontal shortfall, a conservative safety figure), a
    pair passing one above the other just inside the vertical edge is only that far inside."""
    pos = np.asarray(positions, float)
    na = pos.shape[1]
    if na < 2:
        return np.zeros(pos.shape[0])
    i, k = np.triu_indices(na, 1)
    d = pos[:, i] - pos[:, k]
    depth = np.minimum(r_safety - np.hypot(d[..., 0], d[..., 1]), half_height - np.abs(d[..., 2]))
    return np.maximum(depth.max(axis=1), 0.0)


def obstacle_depth(positions: np.ndarray, obstacles: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Per row of positions (T, Na, 3): the deepest point's distance inside an active cylinder
    (rows ox oy oz r l, or (T, M, 5) rows per time; radius grown by `margin`), min(radial,
    axial) depth; 0 outside all."""
    pos = np.asarray(positions, float)
    rows = obstacle_rows(obstacles, pos.shape[0])
    out = np.zeros(pos.shape[0])
    for s in range(rows.shape[-2]):
        o = rows[:, s][:, None] if rows.ndim == 3 else rows[s]
        ox, oy, oz, r, length = (o[..., q] for q in range(NO))
        radial = r + margin - np.hypot(pos[..., 0] - ox, pos[..., 1] - oy)
        axial = length / 2 - np.abs(pos[..., 2] - oz)
        depth = np.where(r > 0, np.minimum(radial, axial), 0.0)
        out = np.maximum(out, depth.max(axis=1))
    return out


def rate_excess(inputs: np.ndarray, u_prev: np.ndarray, rate_max) -> float:
    """Largest |delta| - limit of phi_ref, theta_ref; inputs (T, Na, 3), u_prev (Na, 3)."""
    u = np.asarray(inputs, float)
    prev = np.concatenate([np.asarray(u_prev, float)[None], u[:-1]])
    d = np.abs(u[..., 1:3] - prev[..., 1:3]) - np.asarray(rate_max, float)
    return max(float(np.max(d)), 0.0)


def bounds_excess(inputs: np.ndarray, u_min, u_max) -> float:
    """Largest excess of an input over its box."""
    u = np.asarray(inputs, float)
    return max(float(np.max(u - np.asarray(u_max))), float(np.max(np.asarray(u_min) - u)), 0.0)


def violations(
    spec: ProblemSpec, p: np.ndarray, z: np.ndarray, planning: bool = True
) -> Violations:
    """Violations of the predicted trajectory of (p, z); `planning` uses the margins the solver
    plans with (r_safety + margin, r + margin), otherwise the nominal radii."""
    lay = _layout(spec)
    blocks = lay.unpack_p(p)
    on = active_agents(spec, p)  # an inactive agent has no term
    xs = predicted_states(spec, p, z)[1:, on, :3]
    u = lay.z_to_inputs(z)
    r_s = spec.separation.r_safety + (spec.separation.margin if planning else 0.0)
    return Violations(
        obstacle=obstacle_penetration(
            xs, predicted_obstacles(spec, p)[1:], spec.obstacles.margin if planning else 0.0
        ),
        separation=separation_shortfall(xs, r_s, spec.separation.half_height),
        rate=rate_excess(u[:, on], blocks["u_prev"][on], spec.inputs.rate_max),
        bounds=bounds_excess(u, spec.inputs.min, spec.inputs.max),
    )


class PlanningSets(Protocol):
    """The sets a plan is judged against (an :class:`codegen.verify.ipopt.IpoptReference` is
    one): the separation cylinder's radius and half-height, the obstacles' radial margin."""

    r_safety: float
    half_height: float
    obstacle_margin: float


@dataclass(frozen=True)
class PlanDepths:
    """How deep every planning-constraint term of a plan lies inside its set (0 when met):
    `positions` (N, terms) per predicted state j = 1..N, each pair's depth inside the
    separation cylinder then each (agent, active obstacle)'s inside its cylinder, in metres
    (the distance to leave it, radial or vertical, whichever is shorter); `rate` (N-1, Na, 2)
    the excess of |delta phi_ref|, |delta theta_ref| over their limits after the first step (whose
    limits are hard in the crate: part of its box), in radians."""

    positions: np.ndarray
    rate: np.ndarray

    def per_state(self) -> np.ndarray:
        """Per predicted state j = 1..N, the deepest position term (N,)."""
        return self.positions.max(axis=1, initial=0.0)

    def rate_max(self) -> float:
        """The largest rate excess (0 when every rate term is met)."""
        return float(self.rate.max(initial=0.0))

    def max(self) -> float:
        """The largest depth over all terms (the violation left; 0 when every term is met)."""
        return max(float(self.positions.max(initial=0.0)), self.rate_max())

    def num_violated(self, tolerance: float) -> int:
        """How many terms lie deeper than `tolerance`."""
        return int(np.count_nonzero(self.positions > tolerance)) + int(
            np.count_nonzero(self.rate > tolerance)
        )


def position_depths(positions: np.ndarray, obstacles: np.ndarray, sets: PlanningSets) -> np.ndarray:
    """Per row of positions (T, Na, 3) the depth of every position term inside the planning
    sets (T, terms): each pair i < k inside the separation cylinder, then each (agent, active
    obstacle), min(radial, vertical) depth, 0 outside (see :class:`PlanDepths`)."""
    pos = np.asarray(positions, float)
    t, na = pos.shape[0], pos.shape[1]
    cols = [np.zeros((t, 0))]
    if na >= 2:
        i, k = np.triu_indices(na, 1)
        d = pos[:, i] - pos[:, k]
        cols.append(
            np.minimum(
                sets.r_safety - np.hypot(d[..., 0], d[..., 1]), sets.half_height - np.abs(d[..., 2])
            )
        )
    rows = obstacle_rows(obstacles, t)
    for s in range(rows.shape[-2]):
        o = rows[:, s][:, None] if rows.ndim == 3 else rows[s]
        ox, oy, oz, r, length = (o[..., q] for q in range(NO))
        if np.all(r <= 0):
            continue
        radial = r + sets.obstacle_margin - np.hypot(pos[..., 0] - ox, pos[..., 1] - oy)
        depth = np.minimum(radial, length / 2 - np.abs(pos[..., 2] - oz))
        cols.append(np.where(r > 0, depth, 0.0) * np.ones((t, na)))
    return np.maximum(np.concatenate(cols, axis=1), 0.0)


def plan_depths(spec: ProblemSpec, sets: PlanningSets, p: np.ndarray, z: np.ndarray) -> PlanDepths:
    """Every planning-constraint term's depth for plan (p, z) (:class:`PlanDepths`): the one
    measure of a plan's violation of the planning sets (the audit's verdict, the IPOPT
    controller's Infeasible)."""
    lay = _layout(spec)
    on = active_agents(spec, p)  # an inactive agent has no term
    xs = predicted_states(spec, p, z)[1:, on, :3]
    u = lay.z_to_inputs(z)[:, on]
    d = np.abs(u[1:, :, 1:3] - u[:-1, :, 1:3]) - np.asarray(spec.inputs.rate_max, float)
    return PlanDepths(
        positions=position_depths(xs, predicted_obstacles(spec, p)[1:], sets),
        rate=np.maximum(d, 0.0),
    )


def plan_violations(
    spec: ProblemSpec, sets: PlanningSets, p: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, float]:
    """Per predicted state j = 1..N the depth of plan (p, z) inside the planning cylinders
    (separation and obstacles), and the largest rate excess after the first step
    (:func:`plan_depths`)."""
    depths = plan_depths(spec, sets, p, z)
    return depths.per_state(), depths.rate_max()
