"""Independent reference: the same OCP solved by IPOPT with true inequality constraints.

The crate solves min l(z) s.t. F(z) = 0 by penalties; here IPOPT (CasADi `nlpsol`) gets the
cost l(z, p) of :mod:`codegen.symbolic.ocp` and smooth inequalities instead of the [.]_+ products:
  - obstacle: (px - ox)^2 + (py - oy)^2 >= r_eff^2 for every agent, predicted state, active slot;
  - separation: (px_i - px_l)^2 + (py_i - py_l)^2 >= r_s^2 for every pair and predicted state;
  - rate: |phi_ref_j - phi_ref_{j-1}| <= d_phi, same for theta;
  - input box as variable bounds.
The obstacle and separation inequalities treat the cylinders as infinitely tall, which is the
same set as problem.md's finite cylinders whenever the trajectory stays within the height band
(|pz - oz| < l/2, |pz_i - pz_l| < L); :func:`height_band_ok` checks that on a solution.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from codegen.spec.layout import NO, Layout
from codegen.spec.models import ProblemSpec
from codegen.symbolic.kernels import planning_r_safety
from codegen.symbolic.ocp import Ocp, build_ocp


@dataclass(frozen=True)
class ReferenceResult:
    """IPOPT's answer."""

    z: np.ndarray
    cost: float
    status: str
    success: bool
    iterations: int
    solve_time_ms: float


class IpoptReference:
    """An IPOPT solver for one problem, built once and reused for many parameters."""

    def __init__(self, spec: ProblemSpec, ocp: Ocp | None = None, tol: float = 1e-8,
                 max_iter: int = 3000):
        self.spec = spec
        self.ocp = ocp or build_ocp(spec)
        self.layout: Layout = self.ocp.layout
        g, lbg, ubg = self._constraints()
        self._lbg, self._ubg = lbg, ubg
        nlp = {"x": self.ocp.z, "p": self.ocp.p, "f": self.ocp.cost, "g": g}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.tol": tol,
                "ipopt.max_iter": max_iter, "ipopt.sb": "yes",
                "ipopt.warm_start_init_point": "yes"}
        self._solver = ca.nlpsol("reference", "ipopt", nlp, opts)
        lay = self.layout
        self._lbx = np.tile(spec.inputs.min, lay.horizon * lay.agents)
        self._ubx = np.tile(spec.inputs.max, lay.horizon * lay.agents)

    def _constraints(self):
        lay, spec, o = self.layout, self.spec, self.ocp
        na, n, m = lay.agents, lay.horizon, lay.capacity
        pos = o.positions  # rows (j-1) * Na + i
        ob = lay.p_block("obstacles")
        rows, lb, ub = [], [], []
        for j in range(n):
            for i in range(na):
                pi = pos[j * na + i, :]
                for s in range(m):
                    base = ob.offset + s * NO
                    ox, oy, r = o.p[base], o.p[base + 1], o.p[base + 3]
                    r_eff = r + spec.obstacles.margin
                    # Inactive slot (r = 0): the constraint is relaxed to always hold.
                    rows.append((pi[0] - ox) ** 2 + (pi[1] - oy) ** 2
                                - ca.if_else(r > 0, r_eff**2, -1e6))
                    lb.append(0.0)
                    ub.append(np.inf)
            rs2 = planning_r_safety(spec) ** 2
            for i, k in lay.pairs():
                pi, pk = pos[j * na + i, :], pos[j * na + k, :]
                rows.append((pi[0] - pk[0]) ** 2 + (pi[1] - pk[1]) ** 2 - rs2)
                lb.append(0.0)
                ub.append(np.inf)
        d_phi, d_theta = spec.inputs.rate_max
        up = lay.p_block("u_prev")
        for j in range(n):
            for i in range(na):
                for k, d in ((1, d_phi), (2, d_theta)):
                    now = o.z[lay.z_index(j, i, k)]
                    prev = o.p[up.offset + i * 3 + k] if j == 0 else o.z[lay.z_index(j - 1, i, k)]
                    rows.append(now - prev)
                    lb.append(-d)
                    ub.append(d)
        return ca.vertcat(*rows), np.array(lb), np.array(ub)

    def solve(self, p: np.ndarray, z0: np.ndarray) -> ReferenceResult:
        """Solve at parameter p from initial guess z0."""
        t0 = time.perf_counter()
        sol = self._solver(x0=z0, p=p, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg,
                           ubg=self._ubg)
        ms = (time.perf_counter() - t0) * 1e3
        st = self._solver.stats()
        return ReferenceResult(np.array(sol["x"]).ravel(), float(sol["f"]),
                               st["return_status"], bool(st["success"]),
                               int(st.get("iter_count", -1)), ms)


def height_band_ok(spec: ProblemSpec, p: np.ndarray, states: np.ndarray) -> bool:
    """True when every predicted state (N+1, Na, 8) lies within every active obstacle's height
    band and every pair within the separation half-height (so the smooth inequalities above
    describe exactly problem.md's constraint set)."""
    lay = Layout(spec.agents, spec.horizon.N, spec.obstacles.capacity)
    obs = lay.unpack_p(p)["obstacles"]
    pz = states[1:, :, 2]
    for _ox, _oy, oz, r, length in obs:
        if r > 0 and np.any(np.abs(pz - oz) >= length / 2):
            return False
    return all(np.all(np.abs(pz[:, i] - pz[:, k]) < spec.separation.half_height)
               for i, k in lay.pairs())
