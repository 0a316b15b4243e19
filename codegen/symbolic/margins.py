"""Adaptive separation margins: how much of the planning margin each pair plans with.

With fixed margins every pair plans with the cylinder r_safety + margin, L + vertical_margin at
every predicted state. Two things go wrong with that under plant noise (docs/solver.md,
"Adaptive margins"): the noise pushes pairs inside the planning cylinder, and the first
predicted states cannot leave it again (the inputs act through a 0.5 s attitude lag), so those
terms are infeasible and every solve fights them; and a pair whose set-points lie inside the
margin (a formation whose spacing is below r_safety + margin) is held off set-points that meet
the true constraint.

``separation.recovery`` (a factor: 0.5 asks for half the best effort) replaces the fixed
margins by a scale s in [0, 1] of both margins, per pair and predicted state j:
s_j = min(cap, min(1, s0 + rho_j)), where

- s0: the smallest scale whose cylinder the pair lies on while it *coasts* (the measured state
  flown forward with the previous inputs held) over the first states j = 0..J0, where the
  inputs can change almost nothing (rho_j <= COAST_RHO): 1 when outside the full planning
  cylinder throughout, 0 when inside the true one. The plan is not asked to do better there
  than the state already carries it, and from there it must win the margins back;
- rho_j: the recovery curve, ``recovery`` times the margin the two vehicles can win back by
  state j at their best effort (both tilting apart at the rate limit, or thrusting apart),
  from the model: the plan wins the margin back at that share of what the inputs can do;
- cap: ``separation.target_share`` times the scale whose cylinder the pair's set-points
  (x_ref) lie on: margins never hold a pair off set-points that meet the true constraint
  (and with a share below 1 such set-points keep slack against the noise).

Without ``recovery`` (null: the paper's design, and the shipped one) s = 1 everywhere.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from codegen.spec.layout import NX
from codegen.spec.models import ProblemSpec
from codegen.symbolic.dynamics import euler_np, euler_sx

#: The coast of s0 covers the leading states whose recovery rho_j is at most this.
COAST_RHO = 0.05
#: What a margin of 0 reads as in :func:`raw_scale` (outside for every s, or never).
BIG = 1.0e3


def best_effort_reach(spec: ProblemSpec) -> tuple[np.ndarray, np.ndarray]:
    """(horizontal, vertical) change of a pair's relative position by state j = 0..N that
    the inputs can make at best, from hover: both agents tilt apart at the rate limit (the
    smaller of the roll and pitch results), or one thrusts at the upper bound and the other at
    the lower one. The first states cannot move at all (forward Euler: p_1 depends on x0)."""
    m, n, ts = spec.model, spec.horizon.N, spec.horizon.ts
    lo, hi = spec.inputs.min, spec.inputs.max
    rate = spec.inputs.rate_max
    hover = np.array([m.g, 0.0, 0.0])
    horizontal = []
    for axis, pos_axis in ((1, 1), (2, 0)):  # roll moves y, pitch moves x
        x = np.zeros((2, NX))
        u = np.tile(hover, (2, 1))
        reach = [0.0]
        for _ in range(n):
            u[0, axis] = max(u[0, axis] - rate[axis - 1], lo[axis])
            u[1, axis] = min(u[1, axis] + rate[axis - 1], hi[axis])
            x = np.array([euler_np(x[i], u[i], m, ts) for i in range(2)])
            reach.append(abs(x[1, pos_axis] - x[0, pos_axis]))
        horizontal.append(reach)
    x = np.zeros((2, NX))
    u = np.array([[hi[0], 0.0, 0.0], [lo[0], 0.0, 0.0]])
    vertical = [0.0]
    for _ in range(n):
        x = np.array([euler_np(x[i], u[i], m, ts) for i in range(2)])
        vertical.append(abs(x[0, 2] - x[1, 2]))
    return np.minimum(*np.asarray(horizontal)), np.asarray(vertical)


def recovery_curve(spec: ProblemSpec) -> tuple[float, ...]:
    """rho_j for j = 0..N in units of the margin scale s (see the module docstring); all 1
    when ``separation.recovery`` is null or both margins are 0 (s is then irrelevant)."""
    sep, n = spec.separation, spec.horizon.N
    if sep.recovery is None or (sep.margin == 0 and sep.vertical_margin == 0):
        return (1.0,) * (n + 1)
    horizontal, vertical = best_effort_reach(spec)
    parts = []
    if sep.margin > 0:
        parts.append(horizontal / sep.margin)
    if sep.vertical_margin > 0:
        parts.append(vertical / sep.vertical_margin)
    rho = sep.recovery * np.min(np.asarray(parts), axis=0)
    return tuple(float(v) for v in np.clip(rho, 0.0, 1.0))


def raw_scale(pi: ca.SX, pl: ca.SX, spec: ProblemSpec) -> ca.SX:
    """The scale s whose planning cylinder (r_safety + s margin, L + s vertical_margin) has
    positions pi, pl on its boundary, not clipped: >= 1 outside the full one, <= 0 inside the
    true one. A margin of 0 does not scale: its side reads +BIG when outside the true cylinder
    there (outside for every s), else -BIG (it does not help)."""
    sep = spec.separation
    rho = ca.sqrt((pi[0] - pl[0]) ** 2 + (pi[1] - pl[1]) ** 2)
    dz = ca.fabs(pi[2] - pl[2])
    sides = []
    for value, nominal, margin in (
        (rho, sep.r_safety, sep.margin),
        (dz, sep.half_height, sep.vertical_margin),
    ):
        if margin > 0:
            sides.append((value - nominal) / margin)
        else:
            sides.append(ca.if_else(value >= nominal, BIG, -BIG))
    return ca.fmax(sides[0], sides[1])


def scale_of(pi: ca.SX, pl: ca.SX, spec: ProblemSpec) -> ca.SX:
    """:func:`raw_scale` clipped to [0, 1]."""
    return ca.fmin(ca.fmax(raw_scale(pi, pl, spec), 0.0), 1.0)


def coast_steps(spec: ProblemSpec) -> int:
    """J0: s0 is taken over the coast's states j = 0..J0 (0 with fixed margins)."""
    if spec.separation.recovery is None:
        return 0
    rho = recovery_curve(spec)
    j0 = 0
    while j0 + 1 < len(rho) and rho[j0 + 1] <= COAST_RHO:
        j0 += 1
    return j0


def coast_sx(x0: ca.SX, u_prev: ca.SX, d: ca.SX, spec: ProblemSpec) -> ca.SX:
    """Positions, 3 (J0 + 1), of one agent flown from x0 with u_prev held (disturbance d)."""
    x, out = x0, [x0[:3]]
    for _ in range(coast_steps(spec)):
        x = euler_sx(x, u_prev, spec.model, spec.horizon.ts, d)
        out.append(x[:3])
    return ca.vertcat(*out)


def pair_scale_sx(
    coast_i: ca.SX, coast_l: ca.SX, t_i: ca.SX, t_l: ca.SX, spec: ProblemSpec
) -> ca.SX:
    """(s0, cap) of a pair from its coasts (:func:`coast_sx`) and its set-point positions t
    (the module docstring); (1, 1) when ``separation.recovery`` is null."""
    if spec.separation.recovery is None:
        return ca.SX(ca.DM([1.0, 1.0]))
    s0 = ca.SX(1.0)
    for j in range(coast_steps(spec) + 1):
        at = slice(3 * j, 3 * j + 3)
        s0 = ca.fmin(s0, scale_of(coast_i[at], coast_l[at], spec))
    share = spec.separation.target_share
    cap = ca.fmin(ca.fmax(share * raw_scale(t_i, t_l, spec), 0.0), 1.0)
    return ca.vertcat(s0, cap)


def stage_scale_sx(scale: ca.SX, spec: ProblemSpec) -> ca.SX:
    """s_j = min(cap, min(1, s0 + rho_j)) from scale = (s0, cap, rho_j); 1 when
    ``separation.recovery`` is null."""
    if spec.separation.recovery is None:
        return ca.SX(1.0)
    return ca.fmin(scale[1], ca.fmin(1.0, scale[0] + scale[2]))
