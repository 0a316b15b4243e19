"""The small CasADi SX kernels that the crate calls in loops (see docs/architecture.md).

Each kernel is one stage, one obstacle term, one pair term or one rate term with the derivative
the solver needs. The same Functions build the whole OCP in :mod:`codegen.symbolic.ocp`, so
every formula exists once. Build-time settings (model, weights, bounds, radii, margins) are
numeric constants inside the kernels; obstacles are inputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from codegen.spec.layout import ND, NO, NRATE, NU, NX
from codegen.spec.models import ProblemSpec
from codegen.symbolic.dynamics import attitude_trig_sx, euler_sx, steady_state_sx
from codegen.symbolic.margins import coast_steps, coast_sx, pair_scale_sx, stage_scale_sx

KERNEL_NAMES = (
    "targets",
    "stage_fwd",
    "stage_adj",
    "term",
    "obs",
    "coast",
    "pair_scale",
    "pair",
    "rate",
    "observer",
)


def pos(a) -> ca.SX:
    """[a]_+ = max(0, a)."""
    return ca.fmax(a, 0)


@dataclass(frozen=True)
class Kernels:
    """The kernel Functions of one problem, in generation order."""

    targets: ca.Function
    stage_fwd: ca.Function
    stage_adj: ca.Function
    term: ca.Function
    obs: ca.Function
    coast: ca.Function
    pair_scale: ca.Function
    pair: ca.Function
    rate: ca.Function
    observer: ca.Function

    def all(self) -> tuple[ca.Function, ...]:
        return tuple(getattr(self, name) for name in KERNEL_NAMES)


def _quad(v: ca.SX, weights) -> ca.SX:
    return ca.sum1(ca.DM(list(weights)) * v * v)


def obstacle_g(p: ca.SX, o: ca.SX, spec: ProblemSpec) -> ca.SX:
    """Cylinder constraint g <= 0 for position p and obstacle o = (ox, oy, oz, r, l).

    g = [l/2 - (pz - oz)]_+ [l/2 + (pz - oz)]_+ (r^2 - (px - ox)^2 - (py - oy)^2), so
    [g]_+ is docs/model.md's h exactly (the height factors are >= 0) and {g <= 0} = {h = 0};
    unlike h, g is smooth across the cylinder wall, which the augmented Lagrangian needs.
    """
    ox, oy, oz, r, length = o[0], o[1], o[2], o[3], o[4]
    r_eff = r + spec.obstacles.margin
    dz = p[2] - oz
    g = (
        pos(length / 2 - dz)
        * pos(length / 2 + dz)
        * (r_eff**2 - (p[0] - ox) ** 2 - (p[1] - oy) ** 2)
    )
    if spec.solver.scaling == "normalized":
        # ~ penetration depth in metres near the wall: divide by (l/2)^2 * 2 r.
        g = g / (ca.fmax((length / 2) ** 2, 1e-12) * 2 * ca.fmax(r_eff, 1e-12))
    # An inactive obstacle (r = 0) is always satisfied, whatever the margin.
    return ca.if_else(r > 0, g, -1.0)


def _pair_cylinder(
    pi: ca.SX, pl: ca.SX, rs: ca.SX | float, big_l: ca.SX | float, normalized: bool
) -> ca.SX:
    """[L - dz]_+ [L + dz]_+ (rs^2 - rho^2) for the cylinder (rs, L) (see :func:`pair_g`);
    ``normalized``: divided by L^2 2 rs, about the depth inside the wall in metres."""
    dz = pi[2] - pl[2]
    g = pos(big_l - dz) * pos(big_l + dz) * (rs**2 - (pi[0] - pl[0]) ** 2 - (pi[1] - pl[1]) ** 2)
    return g / (big_l**2 * 2 * rs) if normalized else g


def pair_g(pi: ca.SX, pl: ca.SX, spec: ProblemSpec, s: ca.SX | float = 1.0) -> ca.SX:
    """Agent-agent separation constraint g <= 0; [g]_+ is docs/model.md's h. ``s`` in [0, 1]
    scales both planning margins (:mod:`codegen.symbolic.margins`; 1: the full margins); soft
    margins (``separation.soft_weight``) keep ``hard_share`` of them in the constraint."""
    sep = spec.separation
    s = s * sep.hard_scale
    big_l = sep.half_height + s * sep.vertical_margin
    rs = sep.r_safety + s * sep.margin
    return _pair_cylinder(pi, pl, rs, big_l, spec.solver.scaling == "normalized")


def pair_soft_cost(pi: ca.SX, pl: ca.SX, spec: ProblemSpec) -> ca.SX:
    """The soft margins' cost of one pair at one predicted state (0 with hard margins):
    soft_weight times the Huber function of the depth d (normalized, about metres) inside the
    full planning cylinder, d^2 / (2 eps) below eps = soft_smoothing, d - eps / 2 beyond. A
    smoothed exact penalty: its slope is soft_weight, so the plan keeps the margins wherever
    that is possible at a price below it, and a state the noise put inside them costs a
    bounded amount instead of an infeasible constraint. A set-point on the band's outer edge
    costs nothing."""
    sep = spec.separation
    if sep.soft_price == 0.0:
        return ca.SX(0)
    g = pos(_pair_cylinder(pi, pl, sep.planning_radius, sep.planning_half_height, True))
    eps = sep.soft_smoothing
    return sep.soft_price * ca.if_else(g < eps, g**2 / (2 * eps), g - eps / 2)


def rate_g(u: ca.SX, u_prev: ca.SX, spec: ProblemSpec) -> ca.SX:
    """The four rate constraints g <= 0: prev - now - d, now - prev - d for phi_ref, theta_ref."""
    d_phi, d_theta = spec.inputs.rate_max
    return ca.vertcat(
        u_prev[1] - u[1] - d_phi,
        u[1] - u_prev[1] - d_phi,
        u_prev[2] - u[2] - d_theta,
        u[2] - u_prev[2] - d_theta,
    )


def penalty_share(g: ca.SX, y: ca.SX, c: ca.SX) -> ca.SX:
    """psi's share of constraints g <= 0 with multipliers y >= 0 and penalty c > 0:
    sum ([2 c g + y]_+^2 - y^2) / (4 c). With y = 0 it is c |[g]_+|^2 = c |h|^2, the paper's
    quadratic penalty; its gradient w.r.t. g is [2 c g + y]_+, the updated multiplier."""
    return ca.sum1(pos(2 * c * g + y) ** 2 - y**2) / (4 * c)


def offset_references(
    x_ref: ca.SX, u_ref: ca.DM, d: ca.SX, spec: ProblemSpec
) -> tuple[ca.SX, ca.SX]:
    """The references the cost tracks under the disturbance estimate d (offset-free MPC's
    target): the attitude and input that hold an agent still against d replace hover's, so a
    constant d leaves no steady-state position error. With d = 0 they are x_ref and u_ref
    exactly (docs/model.md, "Offset-free tracking")."""
    m = spec.model
    thrust, phi, theta = steady_state_sx(d, m)
    x_eff = x_ref + ca.vertcat(ca.DM.zeros(6), phi, theta)
    u_eff = u_ref + ca.vertcat(thrust - m.g, phi / m.K_phi, theta / m.K_theta)
    return x_eff, u_eff


def observer_sx(
    x_prev: ca.SX, u: ca.SX, x_meas: ca.SX, d: ca.SX, var: ca.SX, spec: ProblemSpec
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """One update of the disturbance observer for one agent: (d', var', innovation).

    Per axis a scalar Kalman filter with a random-walk model d_k+1 = d_k + w: the
    measurement is the one-step residual (v_meas - v_pred) / Ts + d, where v_pred is the
    model's prediction from the previous measured state x_prev under the applied input u and
    the current estimate d (so the innovation is (v_meas - v_pred) / Ts). The estimate is
    clamped to +- estimator.limit.
    """
    e = spec.estimator
    ts = spec.horizon.ts
    v_pred = euler_sx(x_prev, u, spec.model, ts, d)[3:6]
    innovation = (x_meas[3:6] - v_pred) / ts
    var_pred = var + e.disturbance_std**2
    gain = var_pred / (var_pred + e.residual_std**2)
    d_new = ca.fmin(ca.fmax(d + gain * innovation, -e.limit), e.limit)
    return d_new, (1 - gain) * var_pred, innovation


def build_kernels(spec: ProblemSpec) -> Kernels:
    """Create the kernel Functions of KERNEL_NAMES for `spec`."""
    stage_fwd, stage_adj = _stage_kernels(spec)
    coast, pair_scale = _margin_kernels(spec)
    return Kernels(
        targets=_targets_kernel(spec),
        stage_fwd=stage_fwd,
        stage_adj=stage_adj,
        term=_terminal_kernel(spec),
        obs=_obstacle_kernel(spec),
        coast=coast,
        pair_scale=pair_scale,
        pair=_pair_kernel(spec),
        rate=_rate_kernel(spec),
        observer=observer_function(spec),
    )


def _targets_kernel(spec: ProblemSpec) -> ca.Function:
    """`targets`: (x_ref, d) -> the offset-free (x_tgt, u_tgt). They depend on p only, so they
    are evaluated once per agent and solve (the crate does it when the parameter is set), not in
    every stage evaluation."""
    x_ref = ca.SX.sym("x_ref", NX)
    d = ca.SX.sym("d", ND)
    u_ref0 = ca.DM(list(spec.inputs.resolved_reference(spec.model.g)))
    x_tgt_expr, u_tgt_expr = offset_references(x_ref, u_ref0, d, spec)
    return ca.Function(
        "targets", [x_ref, d], [x_tgt_expr, u_tgt_expr], ["x_ref", "d"], ["x_tgt", "u_tgt"]
    )


def _stage_kernels(spec: ProblemSpec) -> tuple[ca.Function, ca.Function]:
    """`stage_fwd` (the Euler step and the stage cost) and `stage_adj` (its adjoint)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    u_prev = ca.SX.sym("u_prev", NU)
    d = ca.SX.sym("d", ND)
    lam = ca.SX.sym("lam", NX)
    x_tgt = ca.SX.sym("x_tgt", NX)
    u_tgt = ca.SX.sym("u_tgt", NU)
    w = spec.weights

    x_next = euler_sx(x, u, spec.model, spec.horizon.ts, d)
    stage_cost = _quad(x_tgt - x, w.Qx) + _quad(u_tgt - u, w.Qu) + _quad(u - u_prev, w.Qdu)
    # The forward step also returns sin / cos of the attitude (computed for x_next anyway), so
    # that the adjoint of the same stage does not evaluate them again (they cost about a
    # quarter of an evaluation's time).
    stage_fwd = ca.Function(
        "stage_fwd",
        [x, u, u_prev, x_tgt, u_tgt, d],
        [x_next, stage_cost, attitude_trig_sx(x)],
        ["x", "u", "u_prev", "x_tgt", "u_tgt", "d"],
        ["x_next", "l", "trig"],
    )
    # The adjoint with the trig values as an input: the gradient of the Lagrangian with them
    # held fixed, plus the chain rule through them (d sin = cos, d cos = -sin).
    trig = ca.SX.sym("trig", 4)
    lagr = stage_cost + ca.dot(lam, euler_sx(x, u, spec.model, spec.horizon.ts, d, trig))
    g_trig = ca.gradient(lagr, trig)
    s_phi, c_phi, s_theta, c_theta = ca.vertsplit(trig, 1)
    through_trig = ca.vertcat(
        ca.SX.zeros(6),
        g_trig[0] * c_phi - g_trig[1] * s_phi,
        g_trig[2] * c_theta - g_trig[3] * s_theta,
    )
    stage_adj = ca.Function(
        "stage_adj",
        [x, u, u_prev, x_tgt, u_tgt, d, lam, trig],
        [ca.gradient(lagr, x) + through_trig, ca.gradient(lagr, u), ca.gradient(lagr, u_prev)],
        ["x", "u", "u_prev", "x_tgt", "u_tgt", "d", "lam", "trig"],
        ["lam_x", "g_u", "g_uprev"],
    )
    return stage_fwd, stage_adj


def _terminal_kernel(spec: ProblemSpec) -> ca.Function:
    """`term`: the terminal cost (weight spec.weights.terminal) and its gradient."""
    x = ca.SX.sym("x", NX)
    x_tgt = ca.SX.sym("x_tgt", NX)
    term_cost = _quad(x_tgt - x, spec.weights.terminal)
    return ca.Function(
        "term", [x, x_tgt], [term_cost, ca.gradient(term_cost, x)], ["x", "x_tgt"], ["l", "g_x"]
    )


def _obstacle_kernel(spec: ProblemSpec) -> ca.Function:
    """`obs`: one agent position against one cylinder (g, its penalty share, the gradient)."""
    c = ca.SX.sym("c")
    y1 = ca.SX.sym("y")
    p = ca.SX.sym("pos", 3)
    o = ca.SX.sym("obs", NO)
    g_obs = obstacle_g(p, o, spec)
    phi_obs = penalty_share(g_obs, y1, c)
    return ca.Function(
        "obs",
        [p, o, y1, c],
        [g_obs, phi_obs, ca.gradient(phi_obs, p)],
        ["pos", "obs", "y", "c"],
        ["g", "phi", "g_pos"],
    )


def _margin_kernels(spec: ProblemSpec) -> tuple[ca.Function, ca.Function]:
    """Adaptive margins (codegen.symbolic.margins), once per solve: `coast` (every agent's
    coast) and `pair_scale` ((s0, cap) of every pair); the pair term takes (s0, cap, rho_j)."""
    x = ca.SX.sym("x", NX)
    u_prev = ca.SX.sym("u_prev", NU)
    d = ca.SX.sym("d", ND)
    coast = ca.Function(
        "coast", [x, u_prev, d], [coast_sx(x, u_prev, d, spec)], ["x0", "u_prev", "d"], ["pos"]
    )
    n_coast = 3 * (coast_steps(spec) + 1)
    ci_ = ca.SX.sym("coast_i", n_coast)
    cl_ = ca.SX.sym("coast_l", n_coast)
    ti = ca.SX.sym("tgt_i", 3)
    tl = ca.SX.sym("tgt_l", 3)
    pair_scale = ca.Function(
        "pair_scale",
        [ci_, cl_, ti, tl],
        [pair_scale_sx(ci_, cl_, ti, tl, spec)],
        ["coast_i", "coast_l", "tgt_i", "tgt_l"],
        ["scale"],
    )
    return coast, pair_scale


def _pair_kernel(spec: ProblemSpec) -> ca.Function:
    """`pair`: two agents' positions against the separation cylinder scaled by (s0, cap,
    rho_j), with the soft-margin cost and the gradients for both agents."""
    c = ca.SX.sym("c")
    y1 = ca.SX.sym("y")
    pi = ca.SX.sym("pos_i", 3)
    pl = ca.SX.sym("pos_l", 3)
    scale = ca.SX.sym("scale", 3)  # (s0, cap, rho_j)
    s_pair = stage_scale_sx(scale, spec)
    g_pair = pair_g(pi, pl, spec, s_pair)
    phi_pair = penalty_share(g_pair, y1, c) + pair_soft_cost(pi, pl, spec)
    return ca.Function(
        "pair",
        [pi, pl, scale, y1, c],
        [g_pair, phi_pair, ca.gradient(phi_pair, pi), ca.gradient(phi_pair, pl)],
        ["pos_i", "pos_l", "scale", "y", "c"],
        ["g", "phi", "g_i", "g_l"],
    )


def _rate_kernel(spec: ProblemSpec) -> ca.Function:
    """`rate`: the input rate limits of one stage (g, penalty share, gradients)."""
    u = ca.SX.sym("u", NU)
    u_prev = ca.SX.sym("u_prev", NU)
    c = ca.SX.sym("c")
    y4 = ca.SX.sym("y", NRATE)
    g_rate = rate_g(u, u_prev, spec)
    phi_rate = penalty_share(g_rate, y4, c)
    return ca.Function(
        "rate",
        [u, u_prev, y4, c],
        [g_rate, phi_rate, ca.gradient(phi_rate, u), ca.gradient(phi_rate, u_prev)],
        ["u", "u_prev", "y", "c"],
        ["g", "phi", "g_u", "g_uprev"],
    )


def observer_function(spec: ProblemSpec) -> ca.Function:
    """The `observer` kernel: (x_prev, u, x_meas, d, var) -> (d_next, var_next, innovation)
    for one agent (:func:`observer_sx`); the crate's Estimator and cnmpc-gen's Python loops
    evaluate this one Function."""
    x_prev = ca.SX.sym("x_prev", NX)
    u = ca.SX.sym("u", NU)
    x_meas = ca.SX.sym("x_meas", NX)
    d = ca.SX.sym("d", ND)
    var = ca.SX.sym("var", ND)
    d_new, var_new, innovation = observer_sx(x_prev, u, x_meas, d, var, spec)
    return ca.Function(
        "observer",
        [x_prev, u, x_meas, d, var],
        [d_new, var_new, innovation],
        ["x_prev", "u", "x_meas", "d", "var"],
        ["d_next", "var_next", "innovation"],
    )
