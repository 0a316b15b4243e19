"""Independent reference: the same OCP solved by IPOPT with exact, smooth inequality constraints.

The crate solves min l(z) s.t. F(z) = 0 by penalties. Here IPOPT (CasADi ``nlpsol``) gets the
cost l(z, p) of :mod:`codegen.symbolic.ocp` and an exact smooth reformulation of every h term.

Collision terms. docs/model.md's h = [a2u]_+ [a2d]_+ [a1]_+ vanishes iff min(a1, a2u, a2d) <= 0:
  - obstacle s, agent i, step j = 1..N: a1 = r_eff^2 - rho^2, a2u = l/2 - (pz - oz),
    a2d = l/2 + (pz - oz) (outside radially, or above, or below the finite cylinder);
  - pair i < k, step j = 1..N: a1 = rs^2 - rho^2, a2u = L - dz, a2d = L + dz, L the
    separation half-height.
Each term gets weights lambda in the simplex (lambda >= 0, sum 1) and the bilinear inequality
sum_k lambda_k a_k <= s; with s = 0 it holds for some simplex lambda iff min_k a_k <= 0, so the
feasible set in z is exactly docs/model.md's, finite heights included.

Rate terms: |phi_ref_j - phi_ref_{j-1}| <= d_phi + s (same for theta). Input box: bounds on z.

Slacks. Measured states under noise can make the OCP infeasible (a predicted position at j = 1
is fixed by x0), so every collision and rate inequality has a slack s >= 0 priced
slack_weight * s in the cost (an L1 penalty). An L1 penalty is exact: when the OCP is
feasible and slack_weight exceeds the largest multiplier of those inequalities, the penalised
problem has the OCP's optimum with s = 0. The default 1e5 exceeds every multiplier measured
on feasible steps of the formation flown in closed loop with noise (largest: 2.8e3 at Na = 3,
2.1e4 at Na = 4, 7.5e4 at Na = 6); 1e6 changed no step there and cost ~8 % more iterations.
tests/test_ipopt_controller.py checks the multipliers stay below the weight on feasible states.

Screening. A term is left out of a solve (its row unbounded, its lambda and slack fixed, so
IPOPT removes them) only when interval arithmetic on the Euler model proves it satisfied for
every input in the box whatever the rate limits (which slacks may exceed): the reachable
position box of each agent at each step is propagated from x0 with the attitude, thrust and
damping bounds. The NLP is built once; screening only changes bounds.
"""

from __future__ import annotations

import ctypes
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from codegen.spec.layout import ND, NO, NU, NV, NX, Layout
from codegen.spec.models import ProblemSpec
from codegen.symbolic.dynamics import rollout_np
from codegen.symbolic.kernels import build_kernels, pair_soft_cost
from codegen.symbolic.ocp import Ocp
from codegen.verify.metrics import predicted_obstacles

#: Default price of one unit of slack (constraint units: m^2, m or rad); see the module doc.
SLACK_WEIGHT = 1e5
#: A slack above this counts as active (a term the solve could not satisfy).
SLACK_ACTIVE = 1e-6
#: Screening keeps a term unless it is proved satisfied by at least this much (m).
SCREEN_BUFFER = 1e-3
#: IPOPT return statuses that count as converged.
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def limit_blas_threads(threads: int) -> bool:
    """Set the thread count of the OpenBLAS bundled with CasADi (IPOPT's MUMPS uses it).

    Its default (one thread per core) only adds contention on these small KKT solves, worst
    on a shared machine. NumPy's own BLAS is a different library and is untouched.
    Returns False when CasADi has no bundled OpenBLAS (nothing to do)."""
    libs = sorted(Path(ca.__file__).parent.glob("libcasadi-tp-openblas.so*"))
    if not libs:
        return False
    try:
        ctypes.CDLL(str(libs[0])).openblas_set_num_threads(int(threads))
    except (OSError, AttributeError):
        return False
    return True


@dataclass(frozen=True)
class ReferenceResult:
    """IPOPT's answer (z clipped into the input box; slack figures over all inequalities)."""

    z: np.ndarray
    cost: float
    status: str
    success: bool
    iterations: int
    solve_time_ms: float
    max_slack: float = 0.0
    num_active_slacks: int = 0
    inf_du: float = float("nan")  #: IPOPT's final dual infeasibility
    multiplier_max: float = 0.0  #: largest multiplier of a collision or rate inequality
    num_terms: int = 0  #: collision terms kept after screening


def reach_boxes(spec: ProblemSpec, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres and half-widths (N+1, Na, 3) of boxes holding every position the Euler model
    can reach from x0 (Na, 8) with inputs in the box (rate limits ignored)."""
    m, ts, n = spec.model, spec.horizon.ts, spec.horizon.N
    u_lo, u_hi = np.asarray(spec.inputs.min), np.asarray(spec.inputs.max)
    x0 = np.asarray(x0, float)
    kr = np.array([abs(m.K_phi), abs(m.K_theta)]) * np.maximum(np.abs(u_lo[1:]), np.abs(u_hi[1:]))
    tau = np.array([m.tau_phi, m.tau_theta])
    att = np.abs(x0[:, 6:8])  # bounds on |phi|, |theta|
    damp = 1.0 - ts * np.asarray(m.damping)
    t_abs = max(abs(u_lo[0]), abs(u_hi[0]))
    pc, pr = x0[:, :3].copy(), np.zeros_like(x0[:, :3])
    vc, vr = x0[:, 3:6].copy(), np.zeros_like(x0[:, 3:6])
    cs, rs = [pc.copy()], [pr.copy()]
    for _ in range(n):
        ang = np.minimum(att, np.pi / 2)
        a_r = np.zeros_like(vc)
        a_r[:, 0] = t_abs * np.sin(ang[:, 1])
        a_r[:, 1] = t_abs * np.sin(ang[:, 0])
        c_lo = np.where(
            np.all(att <= np.pi / 2, axis=1), np.cos(ang[:, 0]) * np.cos(ang[:, 1]), -1.0
        )
        corners = np.stack([u_lo[0] * c_lo, u_hi[0] * c_lo, u_lo[0] + 0 * c_lo, u_hi[0] + 0 * c_lo])
        z_lo, z_hi = corners.min(axis=0) - m.g, corners.max(axis=0) - m.g
        a_c = np.zeros_like(vc)
        a_c[:, 2], a_r[:, 2] = (z_lo + z_hi) / 2, (z_hi - z_lo) / 2
        pc, pr = pc + ts * vc, pr + ts * vr
        vc, vr = damp * vc + ts * a_c, np.abs(damp) * vr + ts * a_r
        att = np.abs(1 - ts / tau) * att + ts / tau * kr
        cs.append(pc.copy())
        rs.append(pr.copy())
    return np.stack(cs), np.stack(rs)


def _min_gap(dc: np.ndarray, dr: np.ndarray) -> np.ndarray:
    """Smallest |d| per axis over intervals dc +- dr."""
    return np.maximum(np.abs(dc) - dr, 0.0)


class IpoptReference:
    """IPOPT on the exact OCP of one problem, built once and reused for many parameters.

    Margins default to the problem's own (what the crate plans with: the hard cylinder, and
    with soft margins their cost); pass 0 for the nominal sets. `max_time_ms` None: no time
    limit. `ocp` only lends its kernels (the NLP is built in multiple-shooting form from them).
    `blas_threads`: see :func:`limit_blas_threads` (None: leave the BLAS as it is).
    """

    def __init__(
        self,
        spec: ProblemSpec,
        ocp: Ocp | None = None,
        tol: float = 1e-8,
        max_iter: int = 3000,
        *,
        separation_margin: float | None = None,
        obstacle_margin: float | None = None,
        slack_weight: float = SLACK_WEIGHT,
        max_time_ms: float | None = None,
        screen: bool = True,
        blas_threads: int | None = 1,
    ):
        if slack_weight <= 0:
            raise ValueError(f"slack_weight must be > 0, got {slack_weight!r}")
        self.spec = spec
        self.layout = Layout.from_spec(spec)
        self._kernels = ocp.kernels if ocp is not None else build_kernels(spec)
        self._p = ca.SX.sym("p", self.layout.n_p)
        self._set_margins(separation_margin, obstacle_margin)
        self.slack_weight = float(slack_weight)
        self.screen = screen
        self._size_variables()
        nlp = self._nlp()
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.tol": tol,
            "ipopt.max_iter": max_iter,
            "ipopt.sb": "yes",
            "ipopt.constr_viol_tol": min(tol, 1e-8),
        }
        if max_time_ms is not None:
            opts["ipopt.max_wall_time"] = max_time_ms / 1e3
        if blas_threads is not None:
            limit_blas_threads(blas_threads)
        self._solver = ca.nlpsol("reference", "ipopt", nlp, opts)
        self._set_bounds()

    # -- construction -------------------------------------------------------------------------
    def _set_margins(self, separation_margin: float | None, obstacle_margin: float | None) -> None:
        """The sets planned against. The problem's own margins (None): the hard cylinder keeps
        hard_scale of both, and with soft margins the band out to the planning cylinder is
        priced in the cost as in the crate. A number: that radial margin alone, hard (0: the
        nominal set)."""
        spec, sep = self.spec, self.spec.separation
        own = separation_margin is None
        self.r_safety = sep.r_safety + (
            sep.hard_scale * sep.margin if separation_margin is None else separation_margin
        )
        self.half_height = sep.half_height + (sep.hard_scale * sep.vertical_margin if own else 0.0)
        self.soft = own and sep.soft
        self.obstacle_margin = spec.obstacles.margin if obstacle_margin is None else obstacle_margin

    def _size_variables(self) -> None:
        """Term counts and the offsets of the blocks of the NLP variable w.

        w = [z | states j = 1..N (multiple shooting) | lambda (3 per term) | collision
        slacks | rate slacks]. The states are pinned by the dynamics equalities, so the
        feasible set in z and the optimum are those of the single-shooting OCP; the Hessian
        becomes banded, which makes each IPOPT iteration cheap.
        """
        lay = self.layout
        na, n, m = lay.agents, lay.horizon, lay.capacity
        self.n_obs, self.n_sep = n * na * m, n * lay.n_pairs
        self.n_terms = self.n_obs + self.n_sep
        self.n_rate = n * na * 2
        nz, nt, nxs = lay.n_z, self.n_terms, n * na * NX
        self._i_x, self._i_lam = nz, nz + nxs
        self._i_sc = self._i_lam + 3 * nt
        self._i_sr = self._i_sc + nt
        self.n_w = self._i_sr + self.n_rate
        self.n_dyn = nxs

    def _nlp(self) -> dict[str, ca.SX]:
        """The NLP in w with parameter p: cost plus slack prices, and the constraints g =
        [dynamics | collision inequalities | lambda simplex | rate - s_r | rate + s_r]."""
        lay, nt = self.layout, self.n_terms
        n, na = lay.horizon, lay.agents
        w = ca.SX.sym("w", self.n_w)
        z = w[: lay.n_z]
        xs = ca.reshape(w[self._i_x : self._i_lam], NX, n * na)  # column j * Na + i: step j+1
        lam = ca.reshape(w[self._i_lam : self._i_sc], 3, nt)
        s_c, s_r = w[self._i_sc : self._i_sr], w[self._i_sr :]
        cost, dyn, rate = self._stage_terms(z, xs)
        a = self._term_values(xs[:3, :].T)  # 3 x nt
        coll = ca.sum1(lam * a).T - s_c
        simplex = ca.sum1(lam).T
        g = ca.vertcat(*dyn, coll, simplex, rate - s_r, rate + s_r)
        f = cost + self.slack_weight * (ca.sum1(s_c) + ca.sum1(s_r))
        return {"x": w, "p": self._p, "f": f, "g": g}

    def _stage_terms(self, z: ca.SX, xs: ca.SX) -> tuple[Any, list[Any], ca.SX]:
        """The OCP cost (stages, terminal, soft margins), the dynamics residuals of every
        step and agent, and the rate rows u_j - u_{j-1} of [phi_ref, theta_ref]."""
        lay, p, k, spec = self.layout, self._p, self._kernels, self.spec
        na, n = lay.agents, lay.horizon

        def blk(name: str, i: int, width: int) -> ca.SX:
            b = lay.p_block(name)
            return p[b.offset + i * width : b.offset + (i + 1) * width]

        def u_at(j: int, i: int) -> ca.SX:
            return z[lay.z_index(j, i, 0) : lay.z_index(j, i, 0) + NU]

        def ref(j: int, i: int) -> ca.SX:
            if not lay.trajectory:
                return blk("x_ref", i, NX)
            o = lay.p_block("reference_trajectory").offset + (j * na + i) * NX
            return p[o : o + NX]

        # Per stage and agent: the offset-free targets of the stage's reference (a setpoint
        # build has one reference for every stage).
        tgt = [
            [k.targets(ref(j, i), blk("disturbance", i, ND)) for i in range(na)]
            for j in range(n + 1 if lay.trajectory else 1)
        ]
        act = [1 - blk("inactive", i, 1) for i in range(na)]  # an inactive agent costs nothing
        cost: Any = ca.SX(0)
        dyn: list[Any] = []
        rate_rows: list[Any] = []
        for j in range(n):
            tj = tgt[j if lay.trajectory else 0]
            for i in range(na):
                x = blk("x0", i, NX) if j == 0 else xs[:, (j - 1) * na + i]
                up = blk("u_prev", i, NU) if j == 0 else u_at(j - 1, i)
                x_next, l_stage, _ = k.stage_fwd(
                    x, u_at(j, i), up, *tj[i], blk("disturbance", i, ND)
                )
                cost += act[i] * l_stage
                dyn.append(xs[:, j * na + i] - x_next)
                rate_rows.append(u_at(j, i)[1:3] - up[1:3])
        for i in range(na):
            cost += act[i] * k.term(xs[:, (n - 1) * na + i], tgt[-1][i][0])[0]
        if self.soft:
            for j in range(n):
                for i, other in lay.pairs():
                    both = act[i] * act[other]
                    cost += both * pair_soft_cost(xs[:3, j * na + i], xs[:3, j * na + other], spec)
        return cost, dyn, ca.vertcat(*rate_rows)

    def _set_bounds(self) -> None:
        """Bounds on g (equalities, one-sided inequalities, the simplex, the rate limits) and
        on w (the input box on z; lambda in [0, 1]; slacks >= 0)."""
        spec, nt, nxs = self.spec, self.n_terms, self.n_dyn
        n, na = self.layout.horizon, self.layout.agents
        d = np.repeat(np.asarray(spec.inputs.rate_max, float)[None], n * na, axis=0).ravel()
        self._lbg = np.concatenate(
            [np.zeros(nxs), np.full(nt, -np.inf), np.ones(nt), np.full(self.n_rate, -np.inf), -d]
        )
        self._ubg = np.concatenate(
            [np.zeros(nxs), np.zeros(nt), np.ones(nt), d, np.full(self.n_rate, np.inf)]
        )
        lbz = np.tile(spec.inputs.min, n * na)
        ubz = np.tile(spec.inputs.max, n * na)
        self._lbx = np.concatenate(
            [lbz, np.full(nxs, -np.inf), np.zeros(3 * nt + nt + self.n_rate)]
        )
        self._ubx = np.concatenate(
            [ubz, np.full(nxs, np.inf), np.ones(3 * nt), np.full(nt + self.n_rate, np.inf)]
        )

    # -- symbolic pieces ----------------------------------------------------------------------
    def _term_values(self, pos: ca.SX) -> ca.SX:
        """3 x n_terms matrix of (a1, a2u, a2d) for positions pos (rows j * Na + i, steps
        1..N): obstacle terms (j, i, s), then pairs (j, pair)."""
        lay, p = self.layout, self._p
        na, n, m = lay.agents, lay.horizon, lay.capacity
        ob, vb = lay.p_block("obstacles"), lay.p_block("obstacle_velocity")
        cols = []
        for j in range(n):
            dt = (j + 1) * self.spec.horizon.ts  # row j of pos is predicted state j + 1
            for i in range(na):
                pi = pos[j * na + i, :]
                for s in range(m):
                    ox, oy, oz, r, ln = (p[ob.offset + s * NO + q] for q in range(NO))
                    ox = ox + p[vb.offset + s * NV] * dt
                    oy = oy + p[vb.offset + s * NV + 1] * dt
                    r_eff = r + self.obstacle_margin
                    rho2 = (pi[0] - ox) ** 2 + (pi[1] - oy) ** 2
                    dz = pi[2] - oz
                    # An inactive slot (r = 0) always holds (a1 < 0).
                    cols.append(
                        ca.vertcat(
                            ca.if_else(r > 0, r_eff**2 - rho2, -1.0), ln / 2 - dz, ln / 2 + dz
                        )
                    )
        big_l, rs2 = self.half_height, self.r_safety**2
        for j in range(n):
            for i, k in lay.pairs():
                pi, pk = pos[j * na + i, :], pos[j * na + k, :]
                dz = pi[2] - pk[2]
                cols.append(
                    ca.vertcat(
                        rs2 - (pi[0] - pk[0]) ** 2 - (pi[1] - pk[1]) ** 2, big_l - dz, big_l + dz
                    )
                )
        return ca.horzcat(*cols) if cols else ca.SX(3, 0)

    # -- numeric pieces -----------------------------------------------------------------------
    def term_values_np(self, p: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(n_terms, 3) values (a1, a2u, a2d) at (p, z), in plain NumPy."""
        lay, spec = self.layout, self.spec
        blocks = lay.unpack_p(p)
        pos = rollout_np(
            blocks["x0"], lay.z_to_inputs(z), spec.model, spec.horizon.ts, blocks["disturbance"]
        )[1:, :, :3]
        obs = predicted_obstacles(spec, p)[1:, None]  # (N, 1, M, 5)
        ox, oy, oz, r, ln = (obs[..., q] for q in range(NO))
        rho2 = (pos[..., 0:1] - ox) ** 2 + (pos[..., 1:2] - oy) ** 2  # (N, Na, M)
        dz = pos[..., 2:3] - oz
        a_obs = np.stack(
            [
                np.where(r > 0, (r + self.obstacle_margin) ** 2 - rho2, -1.0),
                ln / 2 - dz + 0 * rho2,
                ln / 2 + dz + 0 * rho2,
            ],
            axis=-1,
        )
        pairs = lay.pairs()
        if pairs:
            ii, kk = np.array(pairs).T
            d = pos[:, ii] - pos[:, kk]
            big_l = self.half_height
            a_sep = np.stack(
                [
                    self.r_safety**2 - d[..., 0] ** 2 - d[..., 1] ** 2,
                    big_l - d[..., 2],
                    big_l + d[..., 2],
                ],
                axis=-1,
            )
        else:
            a_sep = np.zeros((lay.horizon, 0, 3))
        return np.concatenate([a_obs.reshape(-1, 3), a_sep.reshape(-1, 3)])

    def screen_terms(self, p: np.ndarray) -> np.ndarray:
        """Boolean mask over terms: True unless proved satisfied for every reachable input."""
        lay, spec = self.layout, self.spec
        if not self.screen:
            return np.ones(self.n_terms, bool)
        blocks = lay.unpack_p(p)
        c, r = reach_boxes(spec, blocks["x0"])
        c, r = c[1:], r[1:]  # steps 1..N
        obs = predicted_obstacles(spec, p)[1:, None]  # (N, 1, M, 5): centres at each step
        gap = _min_gap(c[:, :, None] - obs[..., :3], r[:, :, None])  # (N, Na, M, 3)
        r_eff = obs[..., 3] + self.obstacle_margin
        active = blocks["inactive"] == 0  # an inactive agent has no term
        keep_obs = (
            (obs[..., 3] > 0)
            & active[None, :, None]
            & (np.hypot(gap[..., 0], gap[..., 1]) < r_eff + SCREEN_BUFFER)
            & (gap[..., 2] < obs[..., 4] / 2 + SCREEN_BUFFER)
        )
        pairs = lay.pairs()
        if pairs:
            ii, kk = np.array(pairs).T
            gp = _min_gap(c[:, ii] - c[:, kk], r[:, ii] + r[:, kk])
            keep_sep = (
                (np.hypot(gp[..., 0], gp[..., 1]) < self.r_safety + SCREEN_BUFFER)
                & (gp[..., 2] < self.half_height + SCREEN_BUFFER)
                & (active[ii] & active[kk])[None]
            )
        else:
            keep_sep = np.zeros((lay.horizon, 0), bool)
        return np.concatenate([keep_obs.ravel(), keep_sep.ravel()])

    def rate_deltas_np(self, p: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Increments of phi_ref, theta_ref in the order of the rate rows."""
        lay = self.layout
        u = lay.z_to_inputs(z)
        prev = np.concatenate([lay.unpack_p(p)["u_prev"][None], u[:-1]])
        return (u[..., 1:3] - prev[..., 1:3]).ravel()

    def initial_point(self, p: np.ndarray, z0: np.ndarray, keep: np.ndarray) -> np.ndarray:
        """w0 from z0: lambda one-hot on the smallest a_k, slacks at the violations."""
        a = self.term_values_np(p, z0)
        lam = np.zeros_like(a)
        lam[np.arange(len(a)), np.argmin(a, axis=1) if len(a) else []] = 1.0
        s_c = (
            np.where(keep, np.maximum(a.min(axis=1, initial=np.inf), 0.0), 0.0)
            if len(a)
            else np.zeros(0)
        )
        d = np.tile(np.asarray(self.spec.inputs.rate_max, float), self.n_rate // 2)
        s_r = np.maximum(np.abs(self.rate_deltas_np(p, z0)) - d, 0.0)
        lay, spec = self.layout, self.spec
        blocks = lay.unpack_p(p)
        xs = rollout_np(
            blocks["x0"], lay.z_to_inputs(z0), spec.model, spec.horizon.ts, blocks["disturbance"]
        )
        return np.concatenate([z0, xs[1:].ravel(), lam.ravel(), s_c, s_r])

    # -- solving ------------------------------------------------------------------------------
    def input_box(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The box on z at p: the input box, and hover on every stage of an inactive agent."""
        lay = self.layout
        lo = self._lbx[: lay.n_z].reshape(lay.horizon, lay.agents, NU).copy()
        hi = self._ubx[: lay.n_z].reshape(lay.horizon, lay.agents, NU).copy()
        off = lay.unpack_p(p)["inactive"] != 0
        lo[:, off] = hi[:, off] = np.asarray(self.spec.u_ref)
        return lo.ravel(), hi.ravel()

    def solve(self, p: np.ndarray, z0: np.ndarray) -> ReferenceResult:
        """Solve at parameter p from initial guess z0 (clipped into the box)."""
        p = np.asarray(p, float)
        lay = self.layout
        lbz, ubz = self.input_box(p)
        z0 = np.clip(np.asarray(z0, float), lbz, ubz)
        keep = self.screen_terms(p)
        w0 = self.initial_point(p, z0, keep)
        lbx, ubx, ubg = self._lbx.copy(), self._ubx.copy(), self._ubg.copy()
        lbx[: lay.n_z], ubx[: lay.n_z] = lbz, ubz
        lbg = self._lbg.copy()
        nt = self.n_terms
        # An inactive agent has no rate term: its rows (rate - s_r, rate + s_r) are free.
        off = np.flatnonzero(np.tile(lay.unpack_p(p)["inactive"] != 0, lay.horizon))
        rows = (2 * off[:, None] + np.arange(2)).ravel()
        r0 = self.n_dyn + 2 * nt
        ubg[r0 + rows] = np.inf
        lbg[r0 + self.n_rate + rows] = -np.inf
        drop = np.flatnonzero(~keep)
        lam_idx = (self._i_lam + 3 * drop[:, None] + np.arange(3)).ravel()
        lbx[lam_idx] = ubx[lam_idx] = w0[lam_idx]
        lbx[self._i_sc + drop] = ubx[self._i_sc + drop] = 0.0
        nd = self.n_dyn
        ubg[nd + drop] = np.inf
        lbg[nd + nt + drop], ubg[nd + nt + drop] = -np.inf, np.inf
        t0 = time.perf_counter()
        sol = self._solver(x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        wall = (time.perf_counter() - t0) * 1e3
        st = self._solver.stats()
        w = np.array(sol["x"]).ravel()
        z = np.clip(w[: self.layout.n_z], lbz, ubz)
        slacks = w[self._i_sc :]
        lam_g = np.abs(np.array(sol["lam_g"]).ravel())
        mult = np.concatenate([lam_g[nd : nd + nt], lam_g[nd + 2 * nt :]])
        its = st.get("iterations") or {}
        inf_du = float(its["inf_du"][-1]) if its.get("inf_du") else float("nan")
        status = str(st["return_status"])
        return ReferenceResult(
            z,
            float(sol["f"]) - self.slack_weight * float(np.sum(slacks)),
            status,
            status in CONVERGED,
            int(st.get("iter_count", -1)),
            float(st.get("t_wall_total", wall / 1e3)) * 1e3,
            float(np.max(slacks, initial=0.0)),
            int(np.sum(slacks > SLACK_ACTIVE)),
            inf_du,
            float(np.max(mult, initial=0.0)),
            int(np.sum(keep)),
        )
