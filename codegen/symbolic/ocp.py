"""The whole OCP of docs/model.md, assembled symbolically from the kernels.

Single shooting over the Euler model: z -> predicted states -> cost l(z, p) and constraint map
F(z, p) in the order of :class:`codegen.spec.layout.Layout`. The crate evaluates the same thing with
loops over the generated kernels; tests compare the two, and :mod:`codegen.verify.ipopt` solves this
OCP with IPOPT.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from codegen.spec.layout import ND, NO, NU, NX, Layout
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
    x_ref = [block("x_ref", i, NX) for i in range(na)]
    obstacles = [block("obstacles", s, NO) for s in range(m)]
    dist = [block("disturbance", i, ND) for i in range(na)]
    tgt = [k.targets(x_ref[i], dist[i]) for i in range(na)]  # (x_tgt, u_tgt) per agent
    # Adaptive margins: every agent's coast, (s0, cap) of every pair, rho_j per state.
    coast = [k.coast(x0[i], u_prev0[i], dist[i]) for i in range(na)]
    pair_scale = [
        k.pair_scale(coast[i], coast[other], x_ref[i][:3], x_ref[other][:3])
        for i, other in lay.pairs()
    ]
    rho = recovery_curve(spec)

    def u_at(j: int, i: int) -> ca.SX:
        o = lay.z_index(j, i, 0)
        return z[o : o + NU]

    cost = ca.SX(0)
    xs = list(x0)
    positions = []
    f_obs, f_sep, f_rate = [], [], []
    for j in range(n):
        nxt = []
        for i in range(na):
            up = u_prev0[i] if j == 0 else u_at(j - 1, i)
            x_next, l_stage, _ = k.stage_fwd(xs[i], u_at(j, i), up, *tgt[i], dist[i])
            cost += l_stage
            nxt.append(x_next)
            f_rate.append(pos(k.rate(u_at(j, i), up, ca.DM.zeros(4), 1)[0]))
        xs = nxt
        for i in range(na):
            positions.append(xs[i][:3].T)
            for s in range(m):
                f_obs.append(pos(k.obs(xs[i][:3], obstacles[s], 0, 1)[0]))
        for q, (i, other) in enumerate(lay.pairs()):
            scale = ca.vertcat(pair_scale[q], rho[j + 1])
            f_sep.append(pos(k.pair(xs[i][:3], xs[other][:3], scale, 0, 1)[0]))
            cost += pair_soft_cost(xs[i][:3], xs[other][:3], spec)
    for i in range(na):
        cost += k.term(xs[i], tgt[i][0])[0]
    f = ca.vertcat(*f_obs, *f_sep, *f_rate)
    assert f.shape[0] == lay.n_f
    return Ocp(spec, lay, k, z, p, cost, f, ca.vertcat(*positions))
