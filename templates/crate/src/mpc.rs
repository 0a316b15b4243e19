//! The MPC problem of cnmpc-gen's docs/model.md as a [`Problem`] for the solver core.
//!
//! Single shooting: z -> predicted states by the Euler model (kernel `stage_fwd`), the cost, the
//! penalised constraint map F and, for the gradient, one adjoint sweep (kernel `stage_adj`).
//! Obstacle, pair and rate terms are evaluated by their kernels only where they can be nonzero
//! (a rate term within both limits is zero too):
//! a pair farther apart horizontally than the separation radius (or vertically than the
//! half-height), or a point outside an obstacle's radius or height, has a term that is exactly
//! zero with a zero gradient, so skipping it is exact and the cost grows with the active pairs.

use crate::dims::*;
use crate::ffi::casadi as ffi;
use crate::kernels::Workspace;
use crate::solver::Problem;

/// Workspace and parameter of the MPC problem; all memory is allocated in [`MpcProblem::new`].
pub struct MpcProblem {
    p: Vec<f64>,
    lower: Vec<f64>,
    upper: Vec<f64>,
    /// Predicted states, (N + 1) x NA x NX, time-major.
    xs: Vec<f64>,
    /// Gradient of the penalty terms w.r.t. the predicted positions, (N + 1) x NA x 3.
    pos_grad: Vec<f64>,
    /// Co-state of every agent during the adjoint sweep, NA x NX.
    lam: Vec<f64>,
    /// Slots of the obstacles with r > 0.
    active: Vec<usize>,
    /// Zero multipliers for plain constraint evaluation.
    zeros: Vec<f64>,
    /// Scratch for the multiplier update.
    y_scratch: Vec<f64>,
    /// Held penalty per term (0: use c); see `Problem::hold_penalties`.
    c_held: Vec<f64>,
    /// Agents sorted by predicted x and by predicted y (sweep and prune), kept between calls:
    /// nearly sorted.
    order: [Vec<usize>; 2],
    /// Pairs that may be nonzero at the state being evaluated: (pair index, i, l).
    candidates: Vec<(usize, usize, usize)>,
    /// (i, l) of every pair index.
    pair_agents: Vec<(usize, usize)>,
    /// Screen pairs by sweep and prune (NA >= SWEEP_MIN_AGENTS), else scan them all.
    sweep: bool,
    /// Offset-free state targets of every agent (kernel `targets` of x_ref and d), NA x NX.
    x_tgt: Vec<f64>,
    /// Offset-free input targets of every agent, NA x NU.
    u_tgt: Vec<f64>,
    ws: Workspace,
}

impl Default for MpcProblem {
    fn default() -> Self {
        Self::new()
    }
}

#[inline]
fn u_off(j: usize, i: usize) -> usize {
    (j * NA + i) * NU
}

#[inline]
fn x_off(j: usize, i: usize) -> usize {
    (j * NA + i) * NX
}

/// Below this many agents the pair terms scan every pair (measured: the sweep costs 1-2 % at
/// NA = 9 and saves 5 % at 25, 22 % at 50; docs/performance.md).
const SWEEP_MIN_AGENTS: usize = 16;

/// Index of pair (i, l), i < l, in the lexicographic order of the separation block.
#[inline]
fn pair_index(i: usize, l: usize) -> usize {
    i * (2 * NA - i - 1) / 2 + (l - i - 1)
}

impl MpcProblem {
    /// Allocate every buffer for this problem's dimensions.
    pub fn new() -> MpcProblem {
        let mut lower = vec![0.0; NZ];
        let mut upper = vec![0.0; NZ];
        for k in 0..NZ {
            lower[k] = U_MIN[k % NU];
            upper[k] = U_MAX[k % NU];
        }
        MpcProblem {
            p: vec![0.0; NP],
            lower,
            upper,
            xs: vec![0.0; (N + 1) * NA * NX],
            pos_grad: vec![0.0; (N + 1) * NA * 3],
            lam: vec![0.0; NA * NX],
            active: Vec::with_capacity(M),
            zeros: vec![0.0; NF],
            y_scratch: vec![0.0; NF],
            c_held: vec![0.0; NF],
            order: [(0..NA).collect(), (0..NA).collect()],
            candidates: Vec::with_capacity(2 * NPAIRS),
            pair_agents: (0..NA)
                .flat_map(|i| (i + 1..NA).map(move |l| (i, l)))
                .collect(),
            sweep: NA >= SWEEP_MIN_AGENTS,
            x_tgt: vec![0.0; NA * NX],
            u_tgt: vec![0.0; NA * NU],
            ws: Workspace::new(&ffi::ALL),
        }
    }

    /// Set the parameter (length NP, already validated by the caller).
    ///
    /// The rate limits of the first step only involve u_prev, a parameter, so they are part of
    /// the box Z (projected exactly) rather than penalised: the input applied now always obeys
    /// them. The box of step 0 is the input box intersected with u_prev +- rate limit (never
    /// empty: if u_prev lies outside the input box, the nearest bound is used).
    pub fn set_parameter(&mut self, p: &[f64]) {
        self.p.copy_from_slice(p);
        for i in 0..NA {
            for (k, d) in [(1, RATE_MAX[0]), (2, RATE_MAX[1])] {
                let up = self.p[P_UPREV + i * NU + k];
                let lo = (up - d).max(U_MIN[k]).min(U_MAX[k]);
                let hi = (up + d).min(U_MAX[k]).max(lo);
                self.lower[i * NU + k] = lo;
                self.upper[i * NU + k] = hi;
            }
        }
        for i in 0..NA {
            let xr = &self.p[P_XREF + i * NX..P_XREF + (i + 1) * NX];
            let d = &self.p[P_DIST + i * ND..P_DIST + (i + 1) * ND];
            self.ws.eval(
                ffi::TARGETS.0,
                [xr, d],
                [
                    &mut self.x_tgt[i * NX..(i + 1) * NX],
                    &mut self.u_tgt[i * NU..(i + 1) * NU],
                ],
            );
        }
        self.active.clear();
        for s in 0..M {
            if self.p[P_OBS + s * NO + 3] > 0.0 {
                self.active.push(s);
            }
        }
    }

    /// The parameter currently set.
    pub fn parameter(&self) -> &[f64] {
        &self.p
    }

    /// Predicted states of the last evaluation, (N + 1) x NA x NX.
    pub fn predicted_states(&self) -> &[f64] {
        &self.xs
    }

    /// Input `k`-block of agent `i` at step `j`, with u_{-1} = u_prev from p.
    #[inline]
    fn u_prev_of<'a>(p: &'a [f64], z: &'a [f64], j: usize, i: usize) -> &'a [f64] {
        if j == 0 {
            &p[P_UPREV + i * NU..P_UPREV + (i + 1) * NU]
        } else {
            &z[u_off(j - 1, i)..u_off(j - 1, i) + NU]
        }
    }

    /// Roll the model out over the horizon; returns the stage costs (j = 0..N-1).
    fn forward(&mut self, z: &[f64]) -> f64 {
        self.xs[..NA * NX].copy_from_slice(&self.p[P_X0..P_X0 + NA * NX]);
        let mut cost = 0.0;
        let mut l = [0.0];
        for j in 0..N {
            let (done, rest) = self.xs.split_at_mut(x_off(j + 1, 0));
            for i in 0..NA {
                let x = &done[x_off(j, i)..x_off(j, i) + NX];
                let xn = &mut rest[i * NX..(i + 1) * NX];
                let u = &z[u_off(j, i)..u_off(j, i) + NU];
                let up = Self::u_prev_of(&self.p, z, j, i);
                let xt = &self.x_tgt[i * NX..(i + 1) * NX];
                let ut = &self.u_tgt[i * NU..(i + 1) * NU];
                let d = &self.p[P_DIST + i * ND..P_DIST + (i + 1) * ND];
                self.ws
                    .eval(ffi::STAGE_FWD.0, [x, u, up, xt, ut, d], [xn, &mut l]);
                cost += l[0];
            }
        }
        cost
    }

    /// Terminal cost; with `grad`, also seeds the co-states with its gradient.
    fn terminal(&mut self, seed: bool) -> f64 {
        let mut cost = 0.0;
        let mut l = [0.0];
        let mut g = [0.0; NX];
        for i in 0..NA {
            let x = &self.xs[x_off(N, i)..x_off(N, i) + NX];
            let xt = &self.x_tgt[i * NX..(i + 1) * NX];
            self.ws.eval(ffi::TERM.0, [x, xt], [&mut l, &mut g]);
            cost += l[0];
            if seed {
                self.lam[i * NX..(i + 1) * NX].copy_from_slice(&g);
            }
        }
        cost
    }

    /// Sum of the penalty shares phi over all constraints, after `forward` (see the kernels:
    /// with y = 0 this is c |F|^2). The sinks are optional: `grad` receives the rate-term
    /// gradients (and `pos_grad` the position gradients); `f` receives F = \[g\]_+; `y_new`
    /// receives the updated multipliers \[y + 2 c g\]_+. A term is skipped when its multiplier
    /// is zero and its geometry makes g <= 0 (then phi, its gradient, F and y_new are all 0).
    fn penalty_terms(&mut self, z: &[f64], y: &[f64], c: f64, mut out: Sinks) -> f64 {
        if out.grad.is_some() {
            self.pos_grad.iter_mut().for_each(|v| *v = 0.0);
        }
        if let Some(f) = out.f.as_deref_mut() {
            f.iter_mut().for_each(|v| *v = 0.0);
        }
        if let Some(yn) = out.y_new.as_deref_mut() {
            yn.iter_mut().for_each(|v| *v = 0.0);
        }
        // One running sum, in a fixed order (per state: obstacles, then pairs; then the rate
        // terms), so every caller adds the shares up identically.
        let mut total = 0.0;
        for j in 1..=N {
            self.obstacle_terms(j, y, c, &mut out, &mut total);
            self.pair_terms(j, y, c, &mut out, &mut total);
        }
        self.rate_terms(z, y, c, &mut out, &mut total);
        total
    }

    /// The obstacle terms of predicted state `j` (all active obstacles, all agents), added to
    /// `total`; position gradients go to `pos_grad` when `out` wants the gradient.
    fn obstacle_terms(&mut self, j: usize, y: &[f64], c: f64, out: &mut Sinks, total: &mut f64) {
        let want_grad = out.grad.is_some();
        let (mut g, mut phi) = ([0.0], [0.0]);
        let mut g_pos = [0.0; 3];
        let mut obs_row = [0.0; NO];
        for &s in &self.active {
            obs_row.copy_from_slice(&self.p[P_OBS + s * NO..P_OBS + (s + 1) * NO]);
            let r_eff = obs_row[3] + OBS_MARGIN;
            let half = 0.5 * obs_row[4];
            for i in 0..NA {
                let idx = F_OBS + ((j - 1) * NA + i) * M + s;
                let px = &self.xs[x_off(j, i)..x_off(j, i) + 3];
                let dx = px[0] - obs_row[0];
                let dy = px[1] - obs_row[1];
                if y[idx] == 0.0
                    && (dx * dx + dy * dy >= r_eff * r_eff || (px[2] - obs_row[2]).abs() >= half)
                {
                    continue;
                }
                let yy = [y[idx]];
                let ci = held_or(self.c_held[idx], c);
                self.ws.eval(
                    ffi::OBS.0,
                    [px, &obs_row, &yy, &[ci]],
                    [&mut g, &mut phi, &mut g_pos],
                );
                *total += phi[0];
                out.record(idx, g[0], y[idx], ci);
                if want_grad {
                    let b = (j * NA + i) * 3;
                    for (pg, gk) in self.pos_grad[b..b + 3].iter_mut().zip(g_pos) {
                        *pg += gk;
                    }
                }
            }
        }
    }

    /// The separation terms of predicted state `j` (pairs i < l in lexicographic order),
    /// added to `total`. Calls the kernel only for pairs that can be nonzero: those with a
    /// nonzero multiplier, and those within the cylinder (horizontal distance below the
    /// separation radius and vertical below the half-height). From SWEEP_MIN_AGENTS agents the
    /// close pairs are found by sweep and prune ([`MpcProblem::close_pairs`]), so the cost
    /// grows with the close pairs, not with NA^2; the kernel calls happen in pair order with
    /// the same test as a full scan, so the result is bit-identical to evaluating every pair.
    fn pair_terms(&mut self, j: usize, y: &[f64], c: f64, out: &mut Sinks, total: &mut f64) {
        if self.sweep {
            self.close_pairs(j, &y[F_SEP + (j - 1) * NPAIRS..F_SEP + j * NPAIRS]);
            for k in 0..self.candidates.len() {
                let (this, i, l) = self.candidates[k];
                self.pair_term(j, this, i, l, y, c, out, total);
            }
        } else {
            let mut this = 0;
            for i in 0..NA {
                for l in i + 1..NA {
                    self.pair_term(j, this, i, l, y, c, out, total);
                    this += 1;
                }
            }
        }
    }

    /// Pair `this` = (i, l) of state `j`: skipped when its multiplier is zero and the agents
    /// are outside each other's cylinder (the term is exactly zero), else evaluated.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn pair_term(
        &mut self,
        j: usize,
        this: usize,
        i: usize,
        l: usize,
        y: &[f64],
        c: f64,
        out: &mut Sinks,
        total: &mut f64,
    ) {
        let idx = F_SEP + (j - 1) * NPAIRS + this;
        let xj = &self.xs[x_off(j, 0)..x_off(j + 1, 0)];
        let pi = &xj[i * NX..i * NX + 3];
        let pl = &xj[l * NX..l * NX + 3];
        let dx = pi[0] - pl[0];
        let dy = pi[1] - pl[1];
        if y[idx] == 0.0
            && (dx * dx + dy * dy >= R_PAIR * R_PAIR || (pi[2] - pl[2]).abs() >= HALF_HEIGHT)
        {
            return;
        }
        let (mut g, mut phi) = ([0.0], [0.0]);
        let (mut g_i, mut g_l) = ([0.0; 3], [0.0; 3]);
        let yy = [y[idx]];
        let ci = held_or(self.c_held[idx], c);
        self.ws.eval(
            ffi::PAIR.0,
            [pi, pl, &yy, &[ci]],
            [&mut g, &mut phi, &mut g_i, &mut g_l],
        );
        *total += phi[0];
        out.record(idx, g[0], yy[0], ci);
        if out.grad.is_some() {
            let bi = (j * NA + i) * 3;
            let bl = (j * NA + l) * 3;
            for k in 0..3 {
                self.pos_grad[bi + k] += g_i[k];
                self.pos_grad[bl + k] += g_l[k];
            }
        }
    }

    /// Fill `candidates` with every pair of state `j` that may have a nonzero term, as
    /// (pair index, i, l) sorted by pair index: pairs closer than the separation radius in x
    /// and y and than the half-height in z (a superset of the pairs inside the cylinder), and
    /// pairs with a nonzero multiplier in `yj`. Sweep and prune along the horizontal axis on
    /// which the agents spread most: the agents sorted on it (an insertion sort from the
    /// previous call's order, nearly sorted already), each compared with the following ones
    /// until the gap on that axis reaches the radius.
    fn close_pairs(&mut self, j: usize, yj: &[f64]) {
        if !self.sweep {
            // Few pairs: all of them, in order (the sweep would cost more than it saves).
            self.candidates.clear();
            let all = self.pair_agents.iter().enumerate();
            self.candidates
                .extend(all.map(|(this, &(i, l))| (this, i, l)));
            return;
        }
        let xj = &self.xs[x_off(j, 0)..x_off(j + 1, 0)];
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for i in 0..NA {
            for a in 0..2 {
                lo[a] = lo[a].min(xj[i * NX + a]);
                hi[a] = hi[a].max(xj[i * NX + a]);
            }
        }
        // Sweep axis `a`, check axis `b`.
        let (a, b) = if hi[1] - lo[1] > hi[0] - lo[0] {
            (1, 0)
        } else {
            (0, 1)
        };
        let key = |i: usize| xj[i * NX + a];
        let order = &mut self.order[a];
        for k in 1..NA {
            let mut m = k;
            while m > 0 && key(order[m - 1]) > key(order[m]) {
                order.swap(m - 1, m);
                m -= 1;
            }
        }
        let cand = &mut self.candidates;
        cand.clear();
        for k in 0..NA {
            let i = order[k];
            let pi = &xj[i * NX..i * NX + 3];
            for &l in &order[k + 1..] {
                let pl = &xj[l * NX..l * NX + 3];
                if pl[a] - pi[a] >= R_PAIR {
                    break;
                }
                if (pl[b] - pi[b]).abs() < R_PAIR && (pl[2] - pi[2]).abs() < HALF_HEIGHT {
                    let (p, q) = if i < l { (i, l) } else { (l, i) };
                    cand.push((pair_index(p, q), p, q));
                }
            }
        }
        let close = cand.len();
        // Pairs with a multiplier count even when far apart (the augmented Lagrangian). Most
        // multipliers are zero: test 8 at a time (the bits without the sign, OR-ed).
        let nonzero = |v: &f64| v.to_bits() << 1 != 0;
        for (c, chunk) in yj.chunks(8).enumerate() {
            if chunk.iter().fold(0u64, |acc, v| acc | (v.to_bits() << 1)) == 0 {
                continue;
            }
            for (k, v) in chunk.iter().enumerate() {
                if nonzero(v) {
                    let this = c * 8 + k;
                    let (i, l) = self.pair_agents[this];
                    cand.push((this, i, l));
                }
            }
        }
        cand.sort_unstable();
        if cand.len() > close {
            cand.dedup_by_key(|t| t.0);
        }
    }

    /// The rate terms of every step and agent (on the inputs directly), added to `total`;
    /// their gradients go straight into `out.grad`. Rate terms always use c (never held).
    fn rate_terms(&mut self, z: &[f64], y: &[f64], c: f64, out: &mut Sinks, total: &mut f64) {
        let cc = [c];
        let mut phi = [0.0];
        let mut g4 = [0.0; 4];
        let (mut g_u, mut g_up) = ([0.0; NU], [0.0; NU]);
        for j in 0..N {
            for i in 0..NA {
                let idx = F_RATE + (j * NA + i) * 4;
                let u = &z[u_off(j, i)..u_off(j, i) + NU];
                let up = Self::u_prev_of(&self.p, z, j, i);
                // Within both rate limits and no multiplier: every g <= 0, the term is zero.
                if (u[1] - up[1]).abs() <= RATE_MAX[0]
                    && (u[2] - up[2]).abs() <= RATE_MAX[1]
                    && y[idx..idx + 4].iter().all(|&v| v == 0.0)
                {
                    continue;
                }
                self.ws.eval(
                    ffi::RATE.0,
                    [u, up, &y[idx..idx + 4], &cc],
                    [&mut g4, &mut phi, &mut g_u, &mut g_up],
                );
                *total += phi[0];
                for k in 0..4 {
                    out.record(idx + k, g4[k], y[idx + k], c);
                }
                if let Some(gr) = out.grad.as_deref_mut() {
                    for k in 0..NU {
                        gr[u_off(j, i) + k] += g_u[k];
                        if j > 0 {
                            gr[u_off(j - 1, i) + k] += g_up[k];
                        }
                    }
                }
            }
        }
    }

    /// Adjoint sweep: adds the gradient of cost + position penalties w.r.t. z to `grad`.
    fn backward(&mut self, z: &[f64], grad: &mut [f64]) {
        for i in 0..NA {
            for k in 0..3 {
                self.lam[i * NX + k] += self.pos_grad[(N * NA + i) * 3 + k];
            }
        }
        let mut lam_x = [0.0; NX];
        let mut g_u = [0.0; NU];
        let mut g_up = [0.0; NU];
        for j in (0..N).rev() {
            for i in 0..NA {
                let x = &self.xs[x_off(j, i)..x_off(j, i) + NX];
                let u = &z[u_off(j, i)..u_off(j, i) + NU];
                let up = Self::u_prev_of(&self.p, z, j, i);
                let xt = &self.x_tgt[i * NX..(i + 1) * NX];
                let ut = &self.u_tgt[i * NU..(i + 1) * NU];
                let d = &self.p[P_DIST + i * ND..P_DIST + (i + 1) * ND];
                let lam = &self.lam[i * NX..(i + 1) * NX];
                self.ws.eval(
                    ffi::STAGE_ADJ.0,
                    [x, u, up, xt, ut, d, lam],
                    [&mut lam_x, &mut g_u, &mut g_up],
                );
                for k in 0..NU {
                    grad[u_off(j, i) + k] += g_u[k];
                    if j > 0 {
                        grad[u_off(j - 1, i) + k] += g_up[k];
                    }
                }
                if j > 0 {
                    let b = (j * NA + i) * 3;
                    for (lk, pg) in lam_x.iter_mut().zip(&self.pos_grad[b..b + 3]) {
                        *lk += pg;
                    }
                }
                self.lam[i * NX..(i + 1) * NX].copy_from_slice(&lam_x);
            }
        }
    }

    /// Cost l(z) (no penalty) and F(z) written into `f`, plus the largest term of each family
    /// (obstacle, separation, rate).
    pub fn evaluate(&mut self, z: &[f64], f: &mut [f64]) -> (f64, [f64; 3]) {
        let l = self.forward(z) + self.terminal(false);
        let zeros = std::mem::take(&mut self.zeros);
        self.penalty_terms(
            z,
            &zeros,
            1.0,
            Sinks {
                f: Some(f),
                ..Sinks::default()
            },
        );
        self.zeros = zeros;
        (l, family_max(f))
    }
}

/// Optional outputs of [`MpcProblem::penalty_terms`].
#[derive(Default)]
struct Sinks<'a> {
    grad: Option<&'a mut [f64]>,
    f: Option<&'a mut [f64]>,
    y_new: Option<&'a mut [f64]>,
}

impl Sinks<'_> {
    /// Record constraint `idx` with value g, multiplier y, penalty c.
    #[inline]
    fn record(&mut self, idx: usize, g: f64, y: f64, c: f64) {
        if let Some(f) = self.f.as_deref_mut() {
            f[idx] = g.max(0.0);
        }
        if let Some(yn) = self.y_new.as_deref_mut() {
            yn[idx] = (y + 2.0 * c * g).max(0.0);
        }
    }
}

/// The held penalty of a term if it has one, else c.
#[inline]
fn held_or(held: f64, c: f64) -> f64 {
    if held > 0.0 {
        held
    } else {
        c
    }
}

/// Largest value of each constraint family of F: obstacle, separation, rate.
pub fn family_max(f: &[f64]) -> [f64; 3] {
    let m = |s: &[f64]| s.iter().fold(0.0f64, |a, &b| a.max(b));
    [m(&f[F_OBS..F_SEP]), m(&f[F_SEP..F_RATE]), m(&f[F_RATE..NF])]
}

impl Problem for MpcProblem {
    fn dim(&self) -> usize {
        NZ
    }

    fn dim_f(&self) -> usize {
        NF
    }

    fn lower(&self) -> &[f64] {
        &self.lower
    }

    fn upper(&self) -> &[f64] {
        &self.upper
    }

    fn psi_grad(&mut self, z: &[f64], y: &[f64], c: f64, grad: &mut [f64]) -> f64 {
        grad.iter_mut().for_each(|g| *g = 0.0);
        let mut v = self.forward(z);
        v += self.terminal(true);
        v += self.penalty_terms(
            z,
            y,
            c,
            Sinks {
                grad: Some(&mut *grad),
                ..Sinks::default()
            },
        );
        self.backward(z, grad);
        v
    }

    fn psi(&mut self, z: &[f64], y: &[f64], c: f64) -> f64 {
        let mut v = self.forward(z);
        v += self.terminal(false);
        v + self.penalty_terms(z, y, c, Sinks::default())
    }

    fn constraints(&mut self, z: &[f64], f: &mut [f64]) -> f64 {
        self.evaluate(z, f).0
    }

    /// Obstacle and separation terms use their held penalty; rate terms (one kernel call for
    /// four terms, always reachable) keep c.
    fn hold_penalties(&mut self, c_held: &[f64]) {
        self.c_held.copy_from_slice(c_held);
    }

    /// y <- \[y + 2 c g\]_+ for the inequalities g <= 0 behind F = \[g\]_+.
    fn update_multipliers(&mut self, z: &[f64], _f: &[f64], c: f64, y: &mut [f64]) {
        self.forward(z);
        let mut y_new = std::mem::take(&mut self.y_scratch);
        self.penalty_terms(
            z,
            y,
            c,
            Sinks {
                y_new: Some(&mut y_new),
                ..Sinks::default()
            },
        );
        y.copy_from_slice(&y_new);
        self.y_scratch = y_new;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The separation terms by a full scan of every pair (the screening's reference).
    fn full_scan(m: &mut MpcProblem, j: usize, y: &[f64], c: f64, grad: &mut [f64]) -> f64 {
        let (mut g, mut phi) = ([0.0], [0.0]);
        let (mut g_i, mut g_l) = ([0.0; 3], [0.0; 3]);
        let mut total = 0.0;
        let mut pair = 0;
        for i in 0..NA {
            for l in i + 1..NA {
                let this = pair;
                pair += 1;
                let pi: Vec<f64> = m.xs[x_off(j, i)..x_off(j, i) + 3].to_vec();
                let pl: Vec<f64> = m.xs[x_off(j, l)..x_off(j, l) + 3].to_vec();
                let (dx, dy) = (pi[0] - pl[0], pi[1] - pl[1]);
                let yv = y[F_SEP + (j - 1) * NPAIRS + this];
                if yv == 0.0
                    && (dx * dx + dy * dy >= R_PAIR * R_PAIR
                        || (pi[2] - pl[2]).abs() >= HALF_HEIGHT)
                {
                    continue;
                }
                m.ws.eval(
                    ffi::PAIR.0,
                    [&pi, &pl, &[yv], &[c]],
                    [&mut g, &mut phi, &mut g_i, &mut g_l],
                );
                total += phi[0];
                for k in 0..3 {
                    grad[(j * NA + i) * 3 + k] += g_i[k];
                    grad[(j * NA + l) * 3 + k] += g_l[k];
                }
            }
        }
        total
    }

    #[test]
    fn pair_screening_is_bit_identical_to_a_full_scan() {
        let mut m = MpcProblem::new();
        let mut seed = 12345u64;
        let mut rnd = move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let y0 = vec![0.0; NF];
        for trial in 0..80 {
            m.sweep = trial % 4 < 2; // both the sweep and the plain scan, at any NA
                                     // Crowded (everyone within a few radii) or spread, with some equal x coordinates.
            let span = if trial % 2 == 0 { 1.0 } else { 4.0 * NA as f64 };
            for v in m.xs.iter_mut() {
                *v = span * rnd();
            }
            if NA > 2 {
                let x0 = m.xs[x_off(1, 0)];
                m.xs[x_off(1, 2)] = x0;
            }
            let mut y = y0.clone();
            if trial % 3 == 0 {
                for v in y[F_SEP..F_SEP + N * NPAIRS].iter_mut() {
                    if rnd() < 0.05 {
                        *v = 10.0 * rnd(); // far pairs with a multiplier count too
                    }
                }
            }
            for j in 1..=N {
                let mut want = vec![0.0; (N + 1) * NA * 3];
                let total_want = full_scan(&mut m, j, &y, 100.0, &mut want);
                m.pos_grad.iter_mut().for_each(|v| *v = 0.0);
                let mut grad = vec![0.0; NZ];
                let mut out = Sinks {
                    grad: Some(&mut grad),
                    ..Sinks::default()
                };
                let mut total = 0.0;
                m.pair_terms(j, &y, 100.0, &mut out, &mut total);
                assert_eq!(total.to_bits(), total_want.to_bits(), "trial {trial} j {j}");
                assert_eq!(m.pos_grad, want, "trial {trial} j {j}");
            }
        }
    }
}
