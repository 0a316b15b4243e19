"""Cost and constraint violations recomputed in plain NumPy (no CasADi, no solver report).

Tests, the simulator and the benchmark judge solutions with these, so a bug in the generated
code cannot hide behind its own numbers. Distances are in metres, angles in radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from codegen.spec.layout import Layout
from codegen.spec.models import ProblemSpec
from codegen.symbolic.dynamics import rollout_np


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
    return Layout(spec.agents, spec.horizon.N, spec.obstacles.capacity)


def predicted_states(spec: ProblemSpec, p: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N+1, Na, 8) states predicted by the Euler model from p's x0 and z's inputs."""
    lay = _layout(spec)
    return rollout_np(lay.unpack_p(p)["x0"], lay.z_to_inputs(z), spec.model, spec.horizon.ts)


def cost(spec: ProblemSpec, p: np.ndarray, z: np.ndarray) -> float:
    """l(z, p) of problem.md (the j = 0 state term included)."""
    lay = _layout(spec)
    blocks = lay.unpack_p(p)
    u = lay.z_to_inputs(z)
    xs = predicted_states(spec, p, z)
    w = spec.weights
    dx = blocks["x_ref"][None] - xs
    state = np.sum(np.asarray(w.Qx) * dx[:-1] ** 2) + np.sum(np.asarray(w.terminal) * dx[-1] ** 2)
    u_ref = np.asarray(spec.u_ref)
    prev = np.concatenate([blocks["u_prev"][None], u[:-1]])
    return float(state + np.sum(np.asarray(w.Qu) * (u_ref - u) ** 2)
                 + np.sum(np.asarray(w.Qdu) * (u - prev) ** 2))


def obstacle_penetration(positions: np.ndarray, obstacles: np.ndarray, margin: float = 0.0
                         ) -> float:
    """Deepest penetration of positions (..., 3) into active cylinders (rows ox oy oz r l),
    with radii grown by `margin`."""
    pos = np.asarray(positions, float).reshape(-1, 3)
    worst = 0.0
    for ox, oy, oz, r, length in np.asarray(obstacles, float).reshape(-1, 5):
        if r <= 0:
            continue
        rho = np.hypot(pos[:, 0] - ox, pos[:, 1] - oy)
        inside = np.abs(pos[:, 2] - oz) < length / 2
        if np.any(inside):
            worst = max(worst, float(np.max(np.where(inside, r + margin - rho, 0.0))))
    return max(worst, 0.0)


def separation_shortfall(positions: np.ndarray, r_safety: float, half_height: float) -> float:
    """Largest r_safety - horizontal distance over pairs closer than half_height vertically;
    positions (T, Na, 3)."""
    pos = np.asarray(positions, float)
    na = pos.shape[1]
    worst = 0.0
    for i in range(na):
        for k in range(i + 1, na):
            d = pos[:, i] - pos[:, k]
            rho = np.hypot(d[:, 0], d[:, 1])
            close = np.abs(d[:, 2]) < half_height
            if np.any(close):
                worst = max(worst, float(np.max(np.where(close, r_safety - rho, 0.0))))
    return max(worst, 0.0)


def min_separation(positions: np.ndarray) -> tuple[float, tuple[int, int], int]:
    """Smallest horizontal pair distance over (T, Na, 3): (distance, pair, time index)."""
    pos = np.asarray(positions, float)
    best = (np.inf, (-1, -1), -1)
    for i in range(pos.shape[1]):
        for k in range(i + 1, pos.shape[1]):
            rho = np.hypot(*(pos[:, i, :2] - pos[:, k, :2]).T)
            t = int(np.argmin(rho))
            if rho[t] < best[0]:
                best = (float(rho[t]), (i, k), t)
    return best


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


def violations(spec: ProblemSpec, p: np.ndarray, z: np.ndarray, planning: bool = True
               ) -> Violations:
    """Violations of the predicted trajectory of (p, z); `planning` uses the margins the solver
    plans with (r_safety + margin, r + margin), otherwise the nominal radii."""
    lay = _layout(spec)
    blocks = lay.unpack_p(p)
    xs = predicted_states(spec, p, z)[1:, :, :3]
    u = lay.z_to_inputs(z)
    r_s = spec.separation.r_safety + (spec.separation.margin if planning else 0.0)
    return Violations(
        obstacle=obstacle_penetration(xs, blocks["obstacles"],
                                      spec.obstacles.margin if planning else 0.0),
        separation=separation_shortfall(xs, r_s, spec.separation.half_height),
        rate=rate_excess(u, blocks["u_prev"], spec.inputs.rate_max),
        bounds=bounds_excess(u, spec.inputs.min, spec.inputs.max),
    )
