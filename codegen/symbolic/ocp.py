"""The whole OCP of docs/model.md, assembled symbolically from the kernels.

Single shooting over the Euler model: z -> predicted states -> cost l(z, p) and constraint map
F(z, p) in the order of :class:`codegen.spec.layout.Layout`. The crate evaluates the same thing with
loops over the generated kernels; tests compare the two, and :mod:`codegen.verify.ipopt` solves this
OCP with IPOPT.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from codegen.spec.layout import ND, NO, NU, NV, NX, Layout
from codegen.spec.models import ProblemSpec
from codegen.symbolic.kernels import Kernels, build_kernels, pair_soft_cost, pos
from codegen.symbolic.margins import recovery_curve


@dataclass(frozen=True)
class Ocp:
    """Symbols and expressions of the OCP for one problem."""

    spec: ProblemSpec
    layout: Layout
    kernels: Kernels
    z: ca.SX
    p: ca.SX
    cost: ca.SX  #: l(z, p), the j = 0 state term included
    f: ca.SX  #: F(z, p) = [g(z, p)]_+ >= 0, want 0 (docs/model.md's h terms)
    positions: ca.SX  #: predicted positions, (N * Na) x 3 rows for j = 1..N, agent-minor

    def functions(self) -> dict[str, ca.Function]:
        """CasADi Functions: l(z,p), F(z,p), psi(z,p,c) = l + c |F|^2 and its gradient."""
        c = ca.SX.sym("c")
        psi = self.cost + c * ca.sumsqr(self.f)
        return {
            "cost": ca.Function("cost", [self.z, self.p], [self.cost]),
            "f": ca.Function("f", [self.z, self.p], [self.f]),
            "psi": ca.Function("psi", [self.z, self.p, c], [psi]),
            "psi_grad": ca.Function(
                "psi_grad", [self.z, self.p, c], [psi, ca.gradient(psi, self.z)]
            ),
        }


def build_ocp(spec: ProblemSpec, kernels: Kernels | None = None) -> Ocp:
    """Assemble l(z, p) and F(z, p) for `spec` from its kernels."""
    k = kernels or build_kernels(spec)
    lay = Layout.from_spec(spec)
    na, n, m = lay.agents, lay.horizon, lay.capacity
    z = ca.SX.sym("z", lay.n_z)
    p = ca.SX.sym("p", lay.n_p)

    def block(name: str, i: int, width: int) -> ca.SX:
        b = lay.p_block(name)
        return p[b.offset + i * width : b.offset + (i + 1) * width]

    x0 = [block("x0", i, NX) for i in range(na)]
    u_prev0 = [block("u_prev", i, NU) for i in range(na)]
    obstacles = [block("obstacles", s, NO) for s in range(m)]
    velocity = [block("obstacle_velocity", s, NV) for s in range(m)]
    dist = [block("disturbance", i, ND) for i in range(na)]
    # An inactive agent (flag 1) has no term at all: every term is weighted by w_i = 1 - flag.
    act = [1 - p[lay.p_block("inactive").offset + i] for i in range(na)]
    if lay.trajectory:
        traj = lay.p_block("reference_trajectory").offset

        def ref_at(j: int, i: int) -> ca.SX:
            o = traj + (j * na + i) * NX
            return p[o : o + NX]

        refs = [[ref_at(j, i) for i in range(na)] for j in range(n + 1)]
    else:
        x_ref = [block("x_ref", i, NX) for i in range(na)]
        refs = [x_ref] * (n + 1)
    # (x_tgt, u_tgt) per stage and agent: the offset-free targets of each stage's reference.
    tgt = [[k.targets(refs[j][i], dist[i]) for i in range(na)] for j in range(n + 1)]
    # Adaptive margins: every agent's coast, (s0, cap) of every pair, rho_j per state; the
    # pairs' set-points are the references of the horizon's end.
    coast = [k.coast(x0[i], u_prev0[i], dist[i]) for i in range(na)]
    pair_scale = [
        k.pair_scale(coast[i], coast[other], refs[n][i][:3], refs[n][other][:3])
        for i, other in lay.pairs()
    ]
    rho = recovery_curve(spec)

    def u_at(j: int, i: int) -> ca.SX:
        o = lay.z_index(j, i, 0)
        return z[o : o + NU]

    def obstacle_at(s: int, j: int) -> ca.SX:
        """Slot s's row at predicted state j: its centre moved by its velocity for j Ts."""
        o, v = obstacles[s], velocity[s]
        dt = j * spec.horizon.ts
        return ca.vertcat(o[0] + v[0] * dt, o[1] + v[1] * dt, o[2:])

    cost = ca.SX(0)
    xs = list(x0)
    positions = []
    f_obs, f_sep, f_rate = [], [], []
    for j in range(n):
        nxt = []
        for i in range(na):
            up = u_prev0[i] if j == 0 else u_at(j - 1, i)
            x_next, l_stage, _ = k.stage_fwd(xs[i], u_at(j, i), up, *tgt[j][i], dist[i])
            cost += act[i] * l_stage
            nxt.append(x_next)
            f_rate.append(act[i] * pos(k.rate(u_at(j, i), up, ca.DM.zeros(4), 1)[0]))
        xs = nxt
        rows = [obstacle_at(s, j + 1) for s in range(m)]
        for i in range(na):
            positions.append(xs[i][:3].T)
            for s in range(m):
                f_obs.append(act[i] * pos(k.obs(xs[i][:3], rows[s], 0, 1)[0]))
        for q, (i, other) in enumerate(lay.pairs()):
            both = act[i] * act[other]
            scale = ca.vertcat(pair_scale[q], rho[j + 1])
            f_sep.append(both * pos(k.pair(xs[i][:3], xs[other][:3], scale, 0, 1)[0]))
            cost += both * pair_soft_cost(xs[i][:3], xs[other][:3], spec)
    for i in range(na):
        cost += act[i] * k.term(xs[i], tgt[n][i][0])[0]
    f = ca.vertcat(*f_obs, *f_sep, *f_rate)
    assert f.shape[0] == lay.n_f
    return Ocp(spec, lay, k, z, p, cost, f, ca.vertcat(*positions))
