//! The MPC problem of cnmpc-gen's docs/model.md as a [`Problem`] for the solver core.
//!
//! Single shooting: z -> predicted states by the Euler model (kernel `stage_fwd`), the cost, the
//! penalised constraint map F and, for the gradient, one adjoint sweep (kernel `stage_adj`).
//! Obstacle, pair and rate terms are evaluated by their kernels only where they can be nonzero
//! (a rate term within both limits is zero too):
//! a pair farther apart horizontally than the separation radius (or vertically than the
//! half-height), or a point outside an obstacle's radius or height, has a term that is exactly
//! zero with a zero gradient, so skipping it is exact and the cost grows with the active pairs.
//!
//! A changing world: an obstacle's centre at predicted state j is its row moved by its velocity
//! (p's obstacle_velocity block) for j TS; with [`TRAJECTORY`] stage j tracks row j of p's
//! reference window; an inactive agent (p's inactive block) has no term at all and its inputs
//! are boxed at hover, so its rollout, adjoint, rate, obstacle and pair terms are skipped (its
//! predicted states are x0 held).
//!
//! Threads ([`MpcProblem::set_threads`]): the rollout, the rate terms and the adjoint sweep are
//! independent per agent, and the obstacle and pair terms of a predicted state touch only that
//! state's entries, so each lane of a thread pool (`pool.rs`) takes a fixed share of the agents
//! (rollout, rate terms, adjoint) or of the predicted states (obstacle and pair terms). Every sum is then formed on the calling thread in the
//! one order of the serial code (stage costs step by step, agent by agent; penalty shares in
//! evaluation order), so the results are bit-identical for any number of threads.

use crate::dims::*;
use crate::ffi::casadi as ffi;
use crate::kernels::{padded, Workspace};
use crate::pool::{share, Lanes, Pool};
use crate::solver::{Problem, SolverError};

/// Predicted states j = 1..FIXED_STATES whose horizontal positions the inputs cannot move by
/// more than a fraction of a millimetre ([`Problem::fixed_terms`]).
pub const FIXED_STATES: usize = 2;

/// Largest number of threads a solver accepts.
pub const MAX_THREADS: usize = 64;

/// What the parallel phases read: set with the parameter, fixed during an evaluation.
struct Data {
    p: Vec<f64>,
    /// Slots of the obstacles with r > 0.
    active: Vec<usize>,
    /// Held penalty per term (0: use c); see `Problem::hold_penalties`.
    c_held: Vec<f64>,
    /// (i, l) of every pair index.
    pair_agents: Vec<(usize, usize)>,
    /// Screen pairs by sweep and prune (NA >= SWEEP_MIN_AGENTS), else scan them all.
    sweep: bool,
    /// Inactive agents (p's inactive block): no term, inputs at hover.
    inactive: Vec<bool>,
    /// Whether every agent is active (the pair scan then visits every pair).
    all_active: bool,
    /// (pair index, i, l) of the pairs of two active agents, in pair order.
    pairs_on: Vec<(usize, usize, usize)>,
    /// Offset-free state targets (kernel `targets` of the reference and d) of every agent,
    /// TGT_STAGES x NA x NX (one stage, or j = 0..N with [`TRAJECTORY`]).
    x_tgt: Vec<f64>,
    /// Offset-free input targets, TGT_STAGES x NA x NU.
    u_tgt: Vec<f64>,
    /// Adaptive margins ([`ADAPTIVE_MARGINS`]): every agent's coast (kernel `coast`: x0
    /// flown with u_prev held), NA x COAST_LEN.
    coast: Vec<f64>,
    /// Adaptive margins: (s0, cap) of every pair (kernel `pair_scale`), NPAIRS x 2.
    pair_scale: Vec<f64>,
}

/// The scratch of one lane (one thread): kernel work arrays and pair-screening state. Aligned
/// (and its buffers padded, [`padded`]) so that lanes never share a cache line.
#[repr(align(128))]
struct Lane {
    ws: Workspace,
    /// Agents sorted by predicted x and by predicted y (sweep and prune), kept between calls:
    /// nearly sorted.
    order: [Vec<usize>; 2],
    /// Pairs that may be nonzero at the state being evaluated: (pair index, i, l).
    candidates: Vec<(usize, usize, usize)>,
    /// Penalty shares phi of the obstacle and pair terms this lane evaluated, in order.
    phis: Vec<f64>,
}

impl Lane {
    /// A lane for `steps` predicted states (capacity for every term they can have).
    fn new(steps: usize) -> Lane {
        Lane {
            ws: Workspace::new(&ffi::ALL),
            order: [padded((0..NA).collect()), padded((0..NA).collect())],
            candidates: padded(Vec::with_capacity(2 * NPAIRS)),
            phis: padded(Vec::with_capacity(steps * (NA * M + NPAIRS))),
        }
    }
}

/// Workspace and parameter of the MPC problem; all memory is allocated in [`MpcProblem::new`]
/// (and [`MpcProblem::set_threads`]).
pub struct MpcProblem {
    data: Data,
    lower: Vec<f64>,
    upper: Vec<f64>,
    /// Predicted states, (N + 1) x NA x NX, time-major.
    xs: Vec<f64>,
    /// Predicted positions, (N + 1) x NA x 3 (what the obstacle and pair terms read: a third
    /// of the bytes of `xs` to move between the threads' caches).
    pos: Vec<f64>,
    /// Rate-term penalty shares, NA x N (0 where a term was skipped).
    rate_phi: Vec<f64>,
    /// sin / cos of every predicted attitude from the rollout, NA x N x 4 (agent-major), for
    /// the adjoint of the same stage (kernel `stage_adj` takes them instead of recomputing).
    trig: Vec<f64>,
    /// Gradient of the penalty terms w.r.t. the predicted positions, (N + 1) x NA x 3.
    pos_grad: Vec<f64>,
    /// Co-state of every agent during the adjoint sweep, NA x NX.
    lam: Vec<f64>,
    /// Stage costs, NA x N (agent-major: one lane's agents are contiguous).
    stage_l: Vec<f64>,
    /// Terminal costs, NA.
    term_l: Vec<f64>,
    /// Zero multipliers for plain constraint evaluation.
    zeros: Vec<f64>,
    /// Scratch for the multiplier update.
    y_scratch: Vec<f64>,
    /// One per thread; lane 0 also serves the serial parts.
    lanes: Vec<Lane>,
    pool: Pool,
}

impl Default for MpcProblem {
    fn default() -> Self {
        Self::new()
    }
}

/// Stages with their own targets: every stage j = 0..N with [`TRAJECTORY`], else one.
const TGT_STAGES: usize = if TRAJECTORY { N + 1 } else { 1 };

/// Row of the targets of agent `i` at stage `j` in `Data::x_tgt` / `u_tgt`.
#[inline(always)]
fn tgt_row(j: usize, i: usize) -> usize {
    if TRAJECTORY {
        j * NA + i
    } else {
        i
    }
}

/// The hover input clamped into the input box (what an inactive agent is held at).
#[inline]
fn hover(k: usize) -> f64 {
    U_REF[k].clamp(U_MIN[k], U_MAX[k])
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
pub(crate) fn pair_index(i: usize, l: usize) -> usize {
    i * (2 * NA - i - 1) / 2 + (l - i - 1)
}

/// The reference state of agent `i` at stage `j`: row (j, i) of the window with
/// [`TRAJECTORY`], else x_ref (every stage).
#[inline]
fn reference(p: &[f64], j: usize, i: usize) -> &[f64] {
    let o = if TRAJECTORY {
        P_TRAJ + (j * NA + i) * NX
    } else {
        P_XREF + i * NX
    };
    &p[o..o + NX]
}

/// Obstacle slot `s`'s row at predicted state `j`: its centre moved by its velocity for j TS.
#[inline]
fn obstacle_at(p: &[f64], s: usize, j: usize) -> [f64; NO] {
    let mut row = [0.0; NO];
    row.copy_from_slice(&p[P_OBS + s * NO..P_OBS + (s + 1) * NO]);
    let dt = j as f64 * TS;
    row[0] += p[P_OBSVEL + s * NV] * dt;
    row[1] += p[P_OBSVEL + s * NV + 1] * dt;
    row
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

/// The predicted states `j0..j1` (1-based) of a lane, as 0-based step indices of `share`.
#[inline]
fn steps_of(lanes: usize, lane: usize) -> (usize, usize) {
    let r = share(N, lanes, lane);
    (r.start + 1, r.end + 1)
}

impl MpcProblem {
    /// Allocate every buffer for this problem's dimensions, with one thread.
    pub fn new() -> MpcProblem {
        let mut lower = vec![0.0; NZ];
        let mut upper = vec![0.0; NZ];
        for k in 0..NZ {
            lower[k] = U_MIN[k % NU];
            upper[k] = U_MAX[k % NU];
        }
        MpcProblem {
            data: Data {
                p: vec![0.0; NP],
                active: Vec::with_capacity(M),
                c_held: vec![0.0; NF],
                pair_agents: (0..NA)
                    .flat_map(|i| (i + 1..NA).map(move |l| (i, l)))
                    .collect(),
                sweep: NA >= SWEEP_MIN_AGENTS,
                inactive: vec![false; NA],
                all_active: true,
                pairs_on: Vec::with_capacity(NPAIRS),
                x_tgt: vec![0.0; TGT_STAGES * NA * NX],
                u_tgt: vec![0.0; TGT_STAGES * NA * NU],
                coast: vec![0.0; NA * COAST_LEN],
                pair_scale: vec![1.0; NPAIRS * 2],
            },
            lower,
            upper,
            xs: vec![0.0; (N + 1) * NA * NX],
            pos: vec![0.0; (N + 1) * NA * 3],
            rate_phi: vec![0.0; NA * N],
            trig: vec![0.0; NA * N * 4],
            pos_grad: vec![0.0; (N + 1) * NA * 3],
            lam: vec![0.0; NA * NX],
            stage_l: vec![0.0; NA * N],
            term_l: vec![0.0; NA],
            zeros: vec![0.0; NF],
            y_scratch: vec![0.0; NF],
            lanes: vec![Lane::new(N)],
            // A pool of one lane starts no thread and cannot fail.
            pool: Pool::new(1).unwrap_or_else(|e| unreachable!("{e}")),
        }
    }

    /// Evaluate with `threads` threads (1 to [`MAX_THREADS`]; this thread and `threads - 1`
    /// workers, started here once). The results do not depend on it, only the time does.
    pub fn set_threads(&mut self, threads: usize) -> Result<(), SolverError> {
        if !(1..=MAX_THREADS).contains(&threads) {
            return Err(SolverError::InvalidSettings {
                what: "threads (1 to 64)",
            });
        }
        if threads == self.lanes.len() {
            return Ok(());
        }
        let pool = Pool::new(threads).map_err(|what| SolverError::Internal { what })?;
        debug_assert_eq!(pool.lanes(), threads);
        self.pool = pool;
        self.lanes = (0..threads)
            .map(|t| {
                let (j0, j1) = steps_of(threads, t);
                Lane::new(j1 - j0)
            })
            .collect();
        Ok(())
    }

    /// The number of threads evaluations use.
    pub fn threads(&self) -> usize {
        self.lanes.len()
    }

    /// Set the parameter (length NP, already validated by the caller).
    ///
    /// The rate limits of the first step only involve u_prev, a parameter, so they are part of
    /// the box Z (projected exactly) rather than penalised: the input applied now always obeys
    /// them. The box of step 0 is the input box intersected with u_prev +- rate limit (never
    /// empty: if u_prev lies outside the input box, the nearest bound is used).
    ///
    /// An inactive agent's inputs are boxed at hover on every step (step 0 included); an agent
    /// that becomes active again gets the input box back.
    pub fn set_parameter(&mut self, p: &[f64]) {
        let d = &mut self.data;
        d.p.copy_from_slice(p);
        let mut flags_changed = false;
        for i in 0..NA {
            let off = d.p[P_INACTIVE + i] != 0.0;
            if off != d.inactive[i] {
                for j in 0..N {
                    for k in 0..NU {
                        let (lo, hi) = if off {
                            (hover(k), hover(k))
                        } else {
                            (U_MIN[k], U_MAX[k])
                        };
                        self.lower[u_off(j, i) + k] = lo;
                        self.upper[u_off(j, i) + k] = hi;
                    }
                }
                d.inactive[i] = off;
                flags_changed = true;
            }
            if off {
                continue;
            }
            for (k, r) in [(1, RATE_MAX[0]), (2, RATE_MAX[1])] {
                let up = d.p[P_UPREV + i * NU + k];
                let lo = (up - r).max(U_MIN[k]).min(U_MAX[k]);
                let hi = (up + r).min(U_MAX[k]).max(lo);
                self.lower[i * NU + k] = lo;
                self.upper[i * NU + k] = hi;
            }
        }
        let ws = &mut self.lanes[0].ws;
        for j in 0..TGT_STAGES {
            for i in 0..NA {
                let xr = reference(&d.p, j, i);
                let dist = &d.p[P_DIST + i * ND..P_DIST + (i + 1) * ND];
                let row = tgt_row(j, i);
                ws.eval(
                    ffi::TARGETS.0,
                    [xr, dist],
                    [
                        &mut d.x_tgt[row * NX..(row + 1) * NX],
                        &mut d.u_tgt[row * NU..(row + 1) * NU],
                    ],
                );
            }
        }
        self.hold_inactive_agents(flags_changed);
        let d = &mut self.data;
        d.active.clear();
        for s in 0..M {
            if d.p[P_OBS + s * NO + 3] > 0.0 {
                d.active.push(s);
            }
        }
        if ADAPTIVE_MARGINS {
            self.set_margin_data();
        }
    }

    /// The rows of the inactive agents, fixed for the whole solve: states x0 held at every
    /// stage, zero costs, co-states and rate shares; and, when a flag changed (`flags_changed`),
    /// the pairs of two active agents (what the pair scan visits when an agent is out).
    fn hold_inactive_agents(&mut self, flags_changed: bool) {
        let d = &mut self.data;
        for i in (0..NA).filter(|&i| d.inactive[i]) {
            let x0 = &d.p[P_X0 + i * NX..P_X0 + (i + 1) * NX];
            for j in 0..=N {
                self.xs[x_off(j, i)..x_off(j, i) + NX].copy_from_slice(x0);
                self.pos[(j * NA + i) * 3..(j * NA + i) * 3 + 3].copy_from_slice(&x0[..3]);
            }
            self.stage_l[i * N..(i + 1) * N]
                .iter_mut()
                .for_each(|v| *v = 0.0);
            self.rate_phi[i * N..(i + 1) * N]
                .iter_mut()
                .for_each(|v| *v = 0.0);
            self.term_l[i] = 0.0;
            self.lam[i * NX..(i + 1) * NX]
                .iter_mut()
                .for_each(|v| *v = 0.0);
        }
        if !flags_changed {
            return;
        }
        d.all_active = !d.inactive.iter().any(|&off| off);
        d.pairs_on.clear();
        for (q, &(i, l)) in d.pair_agents.iter().enumerate() {
            if !d.inactive[i] && !d.inactive[l] {
                d.pairs_on.push((q, i, l));
            }
        }
    }

    /// Adaptive margins: the agents' coasts and the pairs' (s0, cap) for the parameter set.
    fn set_margin_data(&mut self) {
        let d = &mut self.data;
        let ws = &mut self.lanes[0].ws;
        for i in 0..NA {
            ws.eval(
                ffi::COAST.0,
                [
                    &d.p[P_X0 + i * NX..P_X0 + (i + 1) * NX],
                    &d.p[P_UPREV + i * NU..P_UPREV + (i + 1) * NU],
                    &d.p[P_DIST + i * ND..P_DIST + (i + 1) * ND],
                ],
                [&mut d.coast[i * COAST_LEN..(i + 1) * COAST_LEN]],
            );
        }
        for (q, &(i, l)) in d.pair_agents.iter().enumerate() {
            let coast = |a: usize| &d.coast[a * COAST_LEN..(a + 1) * COAST_LEN];
            // The pairs' set-points: the references at the horizon's end.
            let tg = |a: usize| &reference(&d.p, N, a)[..3];
            ws.eval(
                ffi::PAIR_SCALE.0,
                [coast(i), coast(l), tg(i), tg(l)],
                [&mut d.pair_scale[q * 2..q * 2 + 2]],
            );
        }
    }

    /// The parameter currently set.
    pub fn parameter(&self) -> &[f64] {
        &self.data.p
    }

    /// Predicted states of the last evaluation, (N + 1) x NA x NX.
    pub fn predicted_states(&self) -> &[f64] {
        &self.xs
    }

    /// Roll the model out over the horizon (lanes share the agents); returns the sum of the
    /// stage costs and, with `terminal`, of the terminal costs (whose gradients seed the
    /// co-states when `seed`). With `rate`, the same lanes also evaluate the rate terms of
    /// their agents (they need only z and p): shares into `rate_phi`, gradients and F / y_new
    /// entries into `rate`'s sinks.
    fn forward(
        &mut self,
        z: &[f64],
        terminal: bool,
        seed: bool,
        rate: Option<RateSinks<'_>>,
    ) -> (f64, f64) {
        let lanes_n = self.lanes.len();
        let d = &self.data;
        let xs = Lanes::new(&mut self.xs);
        let pos = Lanes::new(&mut self.pos);
        let lam = Lanes::new(&mut self.lam);
        let stage_l = Lanes::new(&mut self.stage_l);
        let term_l = Lanes::new(&mut self.term_l);
        let rate_phi = Lanes::new(&mut self.rate_phi);
        let trig = Lanes::new(&mut self.trig);
        let lanes = Lanes::new(&mut self.lanes);
        self.pool.run(&|t| {
            // SAFETY (every `part` below): lane t touches only its own Lane and the entries of
            // its own agents (states, positions, co-states, costs, rate terms and their
            // gradient and F / y_new entries), disjoint from every other lane's.
            let lane = unsafe { &mut lanes.part(t, 1)[0] };
            for i in share(NA, lanes_n, t) {
                if d.inactive[i] {
                    // No term: its states (x0 held), costs, co-state and rate shares were
                    // written once by `set_parameter`.
                    continue;
                }
                let x0 = &d.p[P_X0 + i * NX..P_X0 + (i + 1) * NX];
                unsafe { xs.part(x_off(0, i), NX) }.copy_from_slice(x0);
                unsafe { pos.part(i * 3, 3) }.copy_from_slice(&x0[..3]);
                let costs = unsafe { stage_l.part(i * N, N) };
                let trig_i = unsafe { trig.part(i * N * 4, N * 4) };
                let dist = &d.p[P_DIST + i * ND..P_DIST + (i + 1) * ND];
                let mut l = [0.0];
                for (j, cost) in costs.iter_mut().enumerate() {
                    let x = unsafe { xs.part(x_off(j, i), NX) };
                    let xn = unsafe { xs.part(x_off(j + 1, i), NX) };
                    let u = &z[u_off(j, i)..u_off(j, i) + NU];
                    let up = u_prev_of(&d.p, z, j, i);
                    let sc = &mut trig_i[j * 4..(j + 1) * 4];
                    let (xt, ut) = targets(d, j, i);
                    lane.ws
                        .eval(ffi::STAGE_FWD.0, [x, u, up, xt, ut, dist], [xn, &mut l, sc]);
                    *cost = l[0];
                    unsafe { pos.part(((j + 1) * NA + i) * 3, 3) }.copy_from_slice(&xn[..3]);
                }
                if terminal {
                    let mut g = [0.0; NX];
                    let x = unsafe { xs.part(x_off(N, i), NX) };
                    let (xt, _) = targets(d, N, i);
                    lane.ws.eval(ffi::TERM.0, [x, xt], [&mut l, &mut g]);
                    let t_i = unsafe { term_l.part(i, 1) };
                    t_i[0] = l[0];
                    if seed {
                        unsafe { lam.part(i * NX, NX) }.copy_from_slice(&g);
                    }
                }
                if let Some(r) = rate.as_ref() {
                    rate_terms(d, lane, z, i, r, unsafe { rate_phi.part(i * N, N) });
                }
            }
        });
        // The serial order: step by step, agent by agent; then the terminal costs.
        let mut cost = 0.0;
        for j in 0..N {
            for i in 0..NA {
                cost += self.stage_l[i * N + j];
            }
        }
        let mut term = 0.0;
        if terminal {
            for &v in &self.term_l {
                term += v;
            }
        }
        (cost, term)
    }

    /// The sum of every penalty share after `forward` (with its rate terms): the obstacle and
    /// pair terms ([`MpcProblem::state_terms`], with their sinks), then the rate terms, in the
    /// serial order (step by step, agent by agent; a skipped term adds an exact 0).
    fn penalty_total(
        &mut self,
        y: &[f64],
        c: f64,
        grad: bool,
        f: Option<&mut [f64]>,
        y_new: Option<&mut [f64]>,
    ) -> f64 {
        let mut total = self.state_terms(y, c, grad, f, y_new);
        for j in 0..N {
            for i in 0..NA {
                total += self.rate_phi[i * N + j];
            }
        }
        total
    }

    /// The obstacle and pair terms of every predicted state (lanes share the states), summed
    /// in the serial order: per state, obstacles then pairs. Their entries of `f` and `y_new`
    /// are written (every other entry of those blocks zeroed), and with `grad` the position
    /// gradients go to `pos_grad`.
    fn state_terms(
        &mut self,
        y: &[f64],
        c: f64,
        grad: bool,
        f: Option<&mut [f64]>,
        y_new: Option<&mut [f64]>,
    ) -> f64 {
        let lanes_n = self.lanes.len();
        let d = &self.data;
        let pos = &self.pos[..];
        let f = f.map(Lanes::new);
        let y_new = y_new.map(Lanes::new);
        let pos_grad = Lanes::new(&mut self.pos_grad);
        let lanes = Lanes::new(&mut self.lanes);
        self.pool.run(&|t| {
            // SAFETY (every `part` below): lane t touches only its own Lane and the entries of
            // its own predicted states j0..j1 (position gradients, F and y_new rows), disjoint
            // from every other lane's.
            let lane = unsafe { &mut lanes.part(t, 1)[0] };
            lane.phis.clear();
            let (j0, j1) = steps_of(lanes_n, t);
            let rows = j1 - j0;
            let obs = (F_OBS + (j0 - 1) * NA * M, rows * NA * M);
            let sep = (F_SEP + (j0 - 1) * NPAIRS, rows * NPAIRS);
            let mut out = StateSinks {
                j0,
                pos_grad: grad.then(|| unsafe { pos_grad.part(j0 * NA * 3, rows * NA * 3) }),
                f_obs: f.map(|v| unsafe { v.part(obs.0, obs.1) }),
                f_sep: f.map(|v| unsafe { v.part(sep.0, sep.1) }),
                y_obs: y_new.map(|v| unsafe { v.part(obs.0, obs.1) }),
                y_sep: y_new.map(|v| unsafe { v.part(sep.0, sep.1) }),
            };
            out.zero();
            for j in j0..j1 {
                obstacle_terms(d, lane, pos, j, y, c, &mut out);
                pair_terms(d, lane, pos, j, y, c, &mut out);
            }
        });
        let mut total = 0.0;
        for lane in &self.lanes {
            for &phi in &lane.phis {
                total += phi;
            }
        }
        total
    }

    /// Adjoint sweep (lanes share the agents): adds the gradient of cost + position penalties
    /// w.r.t. z to `grad`.
    fn backward(&mut self, z: &[f64], grad: &mut [f64]) {
        let lanes_n = self.lanes.len();
        let d = &self.data;
        let xs = &self.xs[..];
        let pos_grad = &self.pos_grad[..];
        let trig = &self.trig[..];
        let grad = Lanes::new(grad);
        let lam = Lanes::new(&mut self.lam);
        let lanes = Lanes::new(&mut self.lanes);
        self.pool.run(&|t| {
            // SAFETY (every `part` below): lane t touches only its own Lane and the co-states
            // and gradient entries of its own agents, disjoint from every other lane's.
            let lane = unsafe { &mut lanes.part(t, 1)[0] };
            let mut lam_x = [0.0; NX];
            let mut g_u = [0.0; NU];
            let mut g_up = [0.0; NU];
            for i in share(NA, lanes_n, t) {
                if d.inactive[i] {
                    continue; // no term: a zero gradient (its inputs are boxed at hover)
                }
                let lam_i = unsafe { lam.part(i * NX, NX) };
                for k in 0..3 {
                    lam_i[k] += pos_grad[(N * NA + i) * 3 + k];
                }
                let dist = &d.p[P_DIST + i * ND..P_DIST + (i + 1) * ND];
                for j in (0..N).rev() {
                    let (xt, ut) = targets(d, j, i);
                    let x = &xs[x_off(j, i)..x_off(j, i) + NX];
                    let u = &z[u_off(j, i)..u_off(j, i) + NU];
                    let up = u_prev_of(&d.p, z, j, i);
                    let sc = &trig[(i * N + j) * 4..(i * N + j + 1) * 4];
                    lane.ws.eval(
                        ffi::STAGE_ADJ.0,
                        [x, u, up, xt, ut, dist, lam_i, sc],
                        [&mut lam_x, &mut g_u, &mut g_up],
                    );
                    unsafe { add_input_grads(grad, j, i, &g_u, &g_up) };
                    if j > 0 {
                        let b = (j * NA + i) * 3;
                        for (lk, pg) in lam_x.iter_mut().zip(&pos_grad[b..b + 3]) {
                            *lk += pg;
                        }
                    }
                    lam_i.copy_from_slice(&lam_x);
                }
            }
        });
    }

    /// Cost l(z) (no penalty) and F(z) written into `f`, plus the largest term of each family
    /// (obstacle, separation, rate).
    pub fn evaluate(&mut self, z: &[f64], f: &mut [f64]) -> (f64, [f64; 3]) {
        let zeros = std::mem::take(&mut self.zeros);
        f[F_RATE..].iter_mut().for_each(|v| *v = 0.0);
        let rate = RateSinks {
            y: &zeros,
            c: 1.0,
            grad: None,
            f: Some(Lanes::new(f)),
            y_new: None,
        };
        let (stage, term) = self.forward(z, true, false, Some(rate));
        self.penalty_total(&zeros, 1.0, false, Some(f), None);
        self.zeros = zeros;
        (
            stage + term + soft_margin_cost(&self.pos, &self.data.inactive),
            family_max(f),
        )
    }
}

/// The offset-free (state, input) targets of agent `i` at stage `j`.
#[inline(always)]
fn targets(d: &Data, j: usize, i: usize) -> (&[f64], &[f64]) {
    let r = tgt_row(j, i);
    (
        &d.x_tgt[r * NX..(r + 1) * NX],
        &d.u_tgt[r * NU..(r + 1) * NU],
    )
}

/// The soft margins' part of the cost l(z) at the predicted positions `pos` (0 with hard
/// margins): SOFT_WEIGHT times the Huber function of every pair's normalized depth inside the
/// planning cylinder at j = 1..N, the term the pair kernel adds to its share (reported in the
/// cost; tests compare it with the OCP's to 1e-12).
fn soft_margin_cost(pos: &[f64], inactive: &[bool]) -> f64 {
    if SOFT_WEIGHT == 0.0 {
        return 0.0;
    }
    let norm = HALF_HEIGHT * HALF_HEIGHT * 2.0 * R_PAIR;
    let mut total = 0.0;
    for j in 1..=N {
        let xj = &pos[j * NA * 3..(j + 1) * NA * 3];
        for i in 0..NA {
            for l in i + 1..NA {
                if inactive[i] || inactive[l] {
                    continue;
                }
                let dx = xj[i * 3] - xj[l * 3];
                let dy = xj[i * 3 + 1] - xj[l * 3 + 1];
                let dz = xj[i * 3 + 2] - xj[l * 3 + 2];
                let g = (HALF_HEIGHT - dz).max(0.0)
                    * (HALF_HEIGHT + dz).max(0.0)
                    * (R_PAIR * R_PAIR - dx * dx - dy * dy)
                    / norm;
                let d = g.max(0.0);
                total += if d < SOFT_SMOOTHING {
                    d * d / (2.0 * SOFT_SMOOTHING)
                } else {
                    d - SOFT_SMOOTHING / 2.0
                };
            }
        }
    }
    SOFT_WEIGHT * total
}

/// The rate terms of agent `i` at every step (on the inputs directly): shares into `phis`
/// (step j at j; 0 when skipped), F / y_new entries and gradients into `r`'s sinks. Rate terms
/// always use c (never held).
fn rate_terms(d: &Data, lane: &mut Lane, z: &[f64], i: usize, r: &RateSinks, phis: &mut [f64]) {
    let cc = [r.c];
    let mut phi = [0.0];
    let mut g4 = [0.0; 4];
    let (mut g_u, mut g_up) = ([0.0; NU], [0.0; NU]);
    for (j, share) in phis.iter_mut().enumerate() {
        *share = 0.0;
        let idx = F_RATE + (j * NA + i) * 4;
        let u = &z[u_off(j, i)..u_off(j, i) + NU];
        let up = u_prev_of(&d.p, z, j, i);
        let y = &r.y[idx..idx + 4];
        // Within both rate limits and no multiplier: every g <= 0, the term is zero.
        if (u[1] - up[1]).abs() <= RATE_MAX[0]
            && (u[2] - up[2]).abs() <= RATE_MAX[1]
            && y.iter().all(|&v| v == 0.0)
        {
            continue;
        }
        lane.ws.eval(
            ffi::RATE.0,
            [u, up, y, &cc],
            [&mut g4, &mut phi, &mut g_u, &mut g_up],
        );
        *share = phi[0];
        // SAFETY (every `part` below): these entries belong to agent i, whose lane this is.
        record_into(
            r.f.map(|v| unsafe { v.part(idx, 4) }),
            r.y_new.map(|v| unsafe { v.part(idx, 4) }),
            g4,
            y,
            r.c,
        );
        if let Some(gr) = r.grad {
            unsafe { add_input_grads(gr, j, i, &g_u, &g_up) };
        }
    }
}

/// Adds the gradient w.r.t. agent i's input at step j (`g_u`) and w.r.t. its previous input
/// (`g_up`: the input of step j - 1; for j = 0 it is u_prev, a parameter) to `grad`.
///
/// # Safety
/// No other lane may touch agent i's entries of `grad` meanwhile (inside a run: agent i's lane).
#[inline]
unsafe fn add_input_grads(
    grad: Lanes<'_, f64>,
    j: usize,
    i: usize,
    g_u: &[f64; NU],
    g_up: &[f64; NU],
) {
    let gj = unsafe { grad.part(u_off(j, i), NU) };
    for k in 0..NU {
        gj[k] += g_u[k];
    }
    if j > 0 {
        let gp = unsafe { grad.part(u_off(j - 1, i), NU) };
        for k in 0..NU {
            gp[k] += g_up[k];
        }
    }
}

/// The rate-term inputs and sinks of a forward pass: multipliers, penalty, and optionally the
/// gradient, F and y_new (whole vectors; each lane writes only its agents' entries).
struct RateSinks<'a> {
    y: &'a [f64],
    c: f64,
    grad: Option<Lanes<'a, f64>>,
    f: Option<Lanes<'a, f64>>,
    y_new: Option<Lanes<'a, f64>>,
}

/// F = \[g\]_+ and y_new = \[y + 2 c g\]_+ of the terms g with multipliers y (same lengths).
#[inline]
fn record_into<const K: usize>(
    f: Option<&mut [f64]>,
    yn: Option<&mut [f64]>,
    g: [f64; K],
    y: &[f64],
    c: f64,
) {
    if let Some(f) = f {
        for k in 0..K {
            f[k] = g[k].max(0.0);
        }
    }
    if let Some(yn) = yn {
        for k in 0..K {
            yn[k] = (y[k] + 2.0 * c * g[k]).max(0.0);
        }
    }
}

/// The obstacle terms of predicted state `j` (all active obstacles, all agents), recorded in
/// `lane.phis`; position gradients go to `out.pos_grad`.
fn obstacle_terms(
    d: &Data,
    lane: &mut Lane,
    pos: &[f64],
    j: usize,
    y: &[f64],
    c: f64,
    out: &mut StateSinks,
) {
    let (mut g, mut phi) = ([0.0], [0.0]);
    let mut g_pos = [0.0; 3];
    for &s in &d.active {
        let obs_row = obstacle_at(&d.p, s, j);
        let r_eff = obs_row[3] + OBS_MARGIN;
        let half = 0.5 * obs_row[4];
        for i in 0..NA {
            if d.inactive[i] {
                continue;
            }
            let idx = F_OBS + ((j - 1) * NA + i) * M + s;
            let px = &pos[(j * NA + i) * 3..(j * NA + i) * 3 + 3];
            let dx = px[0] - obs_row[0];
            let dy = px[1] - obs_row[1];
            if y[idx] == 0.0
                && (dx * dx + dy * dy >= r_eff * r_eff || (px[2] - obs_row[2]).abs() >= half)
            {
                continue;
            }
            let yy = [y[idx]];
            let ci = held_or(d.c_held[idx], c);
            lane.ws.eval(
                ffi::OBS.0,
                [px, &obs_row, &yy, &[ci]],
                [&mut g, &mut phi, &mut g_pos],
            );
            lane.phis.push(phi[0]);
            out.record_obs(idx, g[0], y[idx], ci);
            if let Some(pg) = out.pos_grad.as_deref_mut() {
                let b = ((j - out.j0) * NA + i) * 3;
                for (pg, gk) in pg[b..b + 3].iter_mut().zip(g_pos) {
                    *pg += gk;
                }
            }
        }
    }
}

/// The separation terms of predicted state `j` (pairs i < l in lexicographic order), recorded
/// in `lane.phis`. Calls the kernel only for pairs that can be nonzero: those with a nonzero
/// multiplier, and those within the cylinder (horizontal distance below the separation radius
/// and vertical below the half-height). From SWEEP_MIN_AGENTS agents the close pairs are found
/// by sweep and prune ([`close_pairs`]), so the cost grows with the close pairs, not with
/// NA^2; the kernel calls happen in pair order with the same test as a full scan, so the
/// result is bit-identical to evaluating every pair.
fn pair_terms(
    d: &Data,
    lane: &mut Lane,
    pos: &[f64],
    j: usize,
    y: &[f64],
    c: f64,
    out: &mut StateSinks,
) {
    let xj = &pos[j * NA * 3..(j + 1) * NA * 3];
    if d.sweep {
        close_pairs(
            d,
            lane,
            xj,
            &y[F_SEP + (j - 1) * NPAIRS..F_SEP + j * NPAIRS],
        );
        for k in 0..lane.candidates.len() {
            let (this, i, l) = lane.candidates[k];
            pair_term(d, lane, xj, j, this, i, l, y, c, out);
        }
    } else if d.all_active {
        let mut this = 0;
        for i in 0..NA {
            for l in i + 1..NA {
                pair_term(d, lane, xj, j, this, i, l, y, c, out);
                this += 1;
            }
        }
    } else {
        for &(this, i, l) in &d.pairs_on {
            pair_term(d, lane, xj, j, this, i, l, y, c, out);
        }
    }
}

/// Pair `this` = (i, l) of state `j` (positions `xj`): skipped when its multiplier is zero and
/// the agents are outside each other's cylinder (the term is exactly zero), else evaluated.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn pair_term(
    d: &Data,
    lane: &mut Lane,
    xj: &[f64],
    j: usize,
    this: usize,
    i: usize,
    l: usize,
    y: &[f64],
    c: f64,
    out: &mut StateSinks,
) {
    if d.inactive[i] || d.inactive[l] {
        return; // no term with an inactive agent
    }
    let idx = F_SEP + (j - 1) * NPAIRS + this;
    let pi = &xj[i * 3..i * 3 + 3];
    let pl = &xj[l * 3..l * 3 + 3];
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
    let ci = held_or(d.c_held[idx], c);
    lane.ws.eval(
        ffi::PAIR.0,
        [pi, pl, &pair_scale(d, this, j), &yy, &[ci]],
        [&mut g, &mut phi, &mut g_i, &mut g_l],
    );
    lane.phis.push(phi[0]);
    out.record_sep(idx, g[0], yy[0], ci);
    if let Some(pg) = out.pos_grad.as_deref_mut() {
        let bi = ((j - out.j0) * NA + i) * 3;
        let bl = ((j - out.j0) * NA + l) * 3;
        for k in 0..3 {
            pg[bi + k] += g_i[k];
            pg[bl + k] += g_l[k];
        }
    }
}

/// The `scale` input of the pair kernel for pair `this` at predicted state `j`:
/// (s0, cap, rho_j) of the adaptive margins (all 1 with fixed margins).
#[inline(always)]
fn pair_scale(d: &Data, this: usize, j: usize) -> [f64; 3] {
    [
        d.pair_scale[this * 2],
        d.pair_scale[this * 2 + 1],
        RECOVERY[j],
    ]
}

/// Fill `lane.candidates` with every pair of the state with positions `xj` that may have a
/// nonzero term, as (pair index, i, l) sorted by pair index: pairs closer than the separation
/// radius in x and y and than the half-height in z (a superset of the pairs inside the
/// cylinder), and pairs with a nonzero multiplier in `yj`. Sweep and prune along the
/// horizontal axis on which the agents spread most: the agents sorted on it (an insertion sort
/// from the lane's previous order, nearly sorted already), each compared with the following
/// ones until the gap on that axis reaches the radius. The set does not depend on the previous
/// order (ties included), so neither does the result.
fn close_pairs(d: &Data, lane: &mut Lane, xj: &[f64], yj: &[f64]) {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for i in 0..NA {
        for a in 0..2 {
            lo[a] = lo[a].min(xj[i * 3 + a]);
            hi[a] = hi[a].max(xj[i * 3 + a]);
        }
    }
    // Sweep axis `a`, check axis `b`.
    let (a, b) = if hi[1] - lo[1] > hi[0] - lo[0] {
        (1, 0)
    } else {
        (0, 1)
    };
    let key = |i: usize| xj[i * 3 + a];
    let order = &mut lane.order[a];
    for k in 1..NA {
        let mut m = k;
        while m > 0 && key(order[m - 1]) > key(order[m]) {
            order.swap(m - 1, m);
            m -= 1;
        }
    }
    let cand = &mut lane.candidates;
    cand.clear();
    for k in 0..NA {
        let i = order[k];
        let pi = &xj[i * 3..i * 3 + 3];
        for &l in &order[k + 1..] {
            let pl = &xj[l * 3..l * 3 + 3];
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
                let (i, l) = d.pair_agents[this];
                cand.push((this, i, l));
            }
        }
    }
    cand.sort_unstable();
    if cand.len() > close {
        cand.dedup_by_key(|t| t.0);
    }
}

/// The outputs of one lane's predicted states `j0..`: rows of the position gradients and of
/// the obstacle and separation blocks of F and y_new.
struct StateSinks<'a> {
    j0: usize,
    pos_grad: Option<&'a mut [f64]>,
    f_obs: Option<&'a mut [f64]>,
    f_sep: Option<&'a mut [f64]>,
    y_obs: Option<&'a mut [f64]>,
    y_sep: Option<&'a mut [f64]>,
}

impl StateSinks<'_> {
    /// Zero every row (the terms skipped are zero).
    fn zero(&mut self) {
        for s in [
            self.pos_grad.as_deref_mut(),
            self.f_obs.as_deref_mut(),
            self.f_sep.as_deref_mut(),
            self.y_obs.as_deref_mut(),
            self.y_sep.as_deref_mut(),
        ]
        .into_iter()
        .flatten()
        {
            s.iter_mut().for_each(|v| *v = 0.0);
        }
    }

    /// Record obstacle term `idx` (index in F) with value g, multiplier y, penalty c.
    #[inline]
    fn record_obs(&mut self, idx: usize, g: f64, y: f64, c: f64) {
        let k = idx - F_OBS - (self.j0 - 1) * NA * M;
        let f = self.f_obs.as_deref_mut().map(|v| &mut v[k..k + 1]);
        let yn = self.y_obs.as_deref_mut().map(|v| &mut v[k..k + 1]);
        record_into(f, yn, [g], &[y], c);
    }

    /// Record separation term `idx` (index in F) with value g, multiplier y, penalty c.
    #[inline]
    fn record_sep(&mut self, idx: usize, g: f64, y: f64, c: f64) {
        let k = idx - F_SEP - (self.j0 - 1) * NPAIRS;
        let f = self.f_sep.as_deref_mut().map(|v| &mut v[k..k + 1]);
        let yn = self.y_sep.as_deref_mut().map(|v| &mut v[k..k + 1]);
        record_into(f, yn, [g], &[y], c);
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

/// [`Problem::depths`] of the MPC problem at predicted positions `pos`, (N + 1) x NA x 3:
/// only terms with F > 0 can be inside their set (F = \[g\]_+, g > 0 exactly inside), so the
/// loop over F costs a comparison per term and geometry for the violated ones only.
fn violation_depths(d: &Data, pos: &[f64], f: &[f64], depth: &mut [f64]) {
    depth.iter_mut().for_each(|v| *v = 0.0);
    for &s in &d.active {
        for j in 1..=N {
            for i in 0..NA {
                let idx = F_OBS + ((j - 1) * NA + i) * M + s;
                if f[idx] > 0.0 {
                    let (radial, axial) = obstacle_depths(d, pos, j, i, s);
                    depth[idx] = radial.min(axial).max(0.0);
                }
            }
        }
    }
    for j in 1..=N {
        for q in 0..NPAIRS {
            let idx = F_SEP + (j - 1) * NPAIRS + q;
            if f[idx] > 0.0 {
                let (radial, vertical) = pair_depths(d, pos, j, q);
                depth[idx] = radial.min(vertical).max(0.0);
            }
        }
    }
    depth[F_RATE..].copy_from_slice(&f[F_RATE..]);
}

/// How far agent `i` at predicted state `j` is inside obstacle slot `s`'s planning cylinder:
/// (radial, axial) distance to leave it (negative: outside on that side).
fn obstacle_depths(d: &Data, pos: &[f64], j: usize, i: usize, s: usize) -> (f64, f64) {
    let o = obstacle_at(&d.p, s, j);
    let x = &pos[(j * NA + i) * 3..(j * NA + i) * 3 + 3];
    let radial = o[3] + OBS_MARGIN - (x[0] - o[0]).hypot(x[1] - o[1]);
    (radial, 0.5 * o[4] - (x[2] - o[2]).abs())
}

/// How far pair `q` at predicted state `j` is inside its planning cylinder: (radial,
/// vertical) distance to leave it (negative: outside on that side).
fn pair_depths(d: &Data, pos: &[f64], j: usize, q: usize) -> (f64, f64) {
    let (i, l) = d.pair_agents[q];
    let a = &pos[(j * NA + i) * 3..(j * NA + i) * 3 + 3];
    let b = &pos[(j * NA + l) * 3..(j * NA + l) * 3 + 3];
    let s = pair_margin_scale(d, q, j);
    let radial = DEPTH_R_SAFETY + s * DEPTH_MARGIN - (a[0] - b[0]).hypot(a[1] - b[1]);
    let vertical = DEPTH_HALF_HEIGHT + s * DEPTH_VERTICAL_MARGIN - (a[2] - b[2]).abs();
    (radial, vertical)
}

/// [`Problem::fixed_terms`] of the MPC problem: the violated obstacle and pair terms at
/// j <= [`FIXED_STATES`] whose depth the inputs cannot change. At j = 1 the position is x0's
/// alone (forward Euler); at j = 2 the inputs move it horizontally by ts^2 times the thrust
/// along the current tilt (0.3 mm across the thrust box at ts = 0.05 s and a 0.1 rad tilt) but
/// vertically by ts^2 times the thrust range (21 mm with the shipped box), so there only a term
/// whose depth is radial is fixed.
fn fixed_violations(d: &Data, pos: &[f64], depth: &[f64], fixed: &mut [bool]) {
    fixed.iter_mut().for_each(|f| *f = false);
    for j in 1..=FIXED_STATES.min(N) {
        for &s in &d.active {
            for i in 0..NA {
                let idx = F_OBS + ((j - 1) * NA + i) * M + s;
                if depth[idx] > 0.0 {
                    let (radial, axial) = obstacle_depths(d, pos, j, i, s);
                    fixed[idx] = j == 1 || radial <= axial;
                }
            }
        }
        for q in 0..NPAIRS {
            let idx = F_SEP + (j - 1) * NPAIRS + q;
            if depth[idx] > 0.0 {
                let (radial, vertical) = pair_depths(d, pos, j, q);
                fixed[idx] = j == 1 || radial <= vertical;
            }
        }
    }
}

/// The share s_j of both margins that pair `q` plans with at predicted state `j`:
/// min(cap, min(1, s0 + rho_j)) with adaptive margins (the pair kernel's scale), else 1.
fn pair_margin_scale(d: &Data, q: usize, j: usize) -> f64 {
    if !ADAPTIVE_MARGINS {
        return 1.0;
    }
    let [s0, cap, rho] = pair_scale(d, q, j);
    cap.min((s0 + rho).min(1.0))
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
        let rate = RateSinks {
            y,
            c,
            grad: Some(Lanes::new(grad)),
            f: None,
            y_new: None,
        };
        let (stage, term) = self.forward(z, true, true, Some(rate));
        let mut v = stage + term;
        v += self.penalty_total(y, c, true, None, None);
        self.backward(z, grad);
        v
    }

    fn psi(&mut self, z: &[f64], y: &[f64], c: f64) -> f64 {
        let rate = RateSinks {
            y,
            c,
            grad: None,
            f: None,
            y_new: None,
        };
        let (stage, term) = self.forward(z, true, false, Some(rate));
        let v = stage + term;
        v + self.penalty_total(y, c, false, None, None)
    }

    fn constraints(&mut self, z: &[f64], f: &mut [f64]) -> f64 {
        self.evaluate(z, f).0
    }

    /// Depths from the predicted positions of the last evaluation (the one of `constraints` at
    /// this z): a nonzero obstacle or pair term is a point inside its cylinder, whose depth is
    /// min(radial, vertical) distance to leave it; a rate term is its excess in radians.
    fn depths(&mut self, _z: &[f64], f: &[f64], depth: &mut [f64]) {
        violation_depths(&self.data, &self.pos, f, depth);
    }

    /// The violated obstacle and pair terms at j <= [`FIXED_STATES`] whose depth the inputs
    /// cannot change, at the positions of the last evaluation (the one of `depths`): at j = 1
    /// every one, at j = 2 those whose depth is radial.
    fn fixed_terms(&self, depth: &[f64], fixed: &mut [bool]) {
        fixed_violations(&self.data, &self.pos, depth, fixed);
    }

    /// Obstacle and separation terms use their held penalty; rate terms (one kernel call for
    /// four terms, always reachable) keep c.
    fn hold_penalties(&mut self, c_held: &[f64]) {
        self.data.c_held.copy_from_slice(c_held);
    }

    /// y <- \[y + 2 c g\]_+ for the inequalities g <= 0 behind F = \[g\]_+.
    fn update_multipliers(&mut self, z: &[f64], _f: &[f64], c: f64, y: &mut [f64]) {
        let mut y_new = std::mem::take(&mut self.y_scratch);
        y_new[F_RATE..].iter_mut().for_each(|v| *v = 0.0);
        let rate = RateSinks {
            y,
            c,
            grad: None,
            f: None,
            y_new: Some(Lanes::new(&mut y_new)),
        };
        self.forward(z, false, false, Some(rate));
        self.penalty_total(y, c, false, None, Some(&mut y_new));
        y.copy_from_slice(&y_new);
        self.y_scratch = y_new;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic pseudo-random sequence in [0, 1).
    fn rng(mut seed: u64) -> impl FnMut() -> f64 {
        move || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64
        }
    }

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
                let pi: Vec<f64> = m.pos[(j * NA + i) * 3..(j * NA + i) * 3 + 3].to_vec();
                let pl: Vec<f64> = m.pos[(j * NA + l) * 3..(j * NA + l) * 3 + 3].to_vec();
                let (dx, dy) = (pi[0] - pl[0], pi[1] - pl[1]);
                let yv = y[F_SEP + (j - 1) * NPAIRS + this];
                if yv == 0.0
                    && (dx * dx + dy * dy >= R_PAIR * R_PAIR
                        || (pi[2] - pl[2]).abs() >= HALF_HEIGHT)
                {
                    continue;
                }
                m.lanes[0].ws.eval(
                    ffi::PAIR.0,
                    [&pi, &pl, &pair_scale(&m.data, this, j), &[yv], &[c]],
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
        let mut rnd = rng(12345);
        let y0 = vec![0.0; NF];
        for trial in 0..80 {
            m.data.sweep = trial % 4 < 2; // both the sweep and the plain scan, at any NA
                                          // Crowded (everyone within a few radii) or spread, with some equal x coordinates.
            let span = if trial % 2 == 0 { 1.0 } else { 4.0 * NA as f64 };
            for v in m.pos.iter_mut() {
                *v = span * rnd();
            }
            if NA > 2 {
                let x0 = m.pos[NA * 3];
                m.pos[(NA + 2) * 3] = x0;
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
                let mut pos_grad = vec![0.0; N * NA * 3];
                let mut out = StateSinks {
                    j0: 1,
                    pos_grad: Some(&mut pos_grad),
                    f_obs: None,
                    f_sep: None,
                    y_obs: None,
                    y_sep: None,
                };
                let lane = &mut m.lanes[0];
                lane.phis.clear();
                pair_terms(&m.data, lane, &m.pos, j, &y, 100.0, &mut out);
                let mut total = 0.0;
                for &phi in &m.lanes[0].phis {
                    total += phi;
                }
                assert_eq!(total.to_bits(), total_want.to_bits(), "trial {trial} j {j}");
                assert_eq!(pos_grad[..], want[NA * 3..], "trial {trial} j {j}");
            }
        }
    }

    /// Agents 0 and 1 at rest at (0, 0, 1) and (dx, 0, 1 + dz), the others far away, hover
    /// inputs and no obstacles: the depths and fixed terms of pair (0, 1) at j = 1 and 2.
    fn pair_fixed(dx: f64, dz: f64) -> ([f64; 2], [bool; 2]) {
        let mut p = vec![0.0; NP];
        for i in 0..NA {
            let px = if i == 1 { dx } else { 10.0 * i as f64 };
            let pz = if i == 1 { 1.0 + dz } else { 1.0 };
            p[P_X0 + i * NX] = px;
            p[P_X0 + i * NX + 2] = pz;
            p[P_UPREV + i * NU] = G;
            p[P_XREF + i * NX..P_XREF + i * NX + 3].copy_from_slice(&[px, 0.0, pz]);
        }
        let mut m = MpcProblem::new();
        m.set_parameter(&p);
        let mut z = vec![0.0; NZ];
        for u in z.chunks_mut(NU) {
            u.copy_from_slice(&[G, 0.0, 0.0]);
        }
        let (mut f, mut depth, mut fixed) = (vec![0.0; NF], vec![0.0; NF], vec![false; NF]);
        m.constraints(&z, &mut f);
        m.depths(&z, &f, &mut depth);
        m.fixed_terms(&depth, &mut fixed);
        let at = |j: usize| F_SEP + (j - 1) * NPAIRS;
        ([depth[at(1)], depth[at(2)]], [fixed[at(1)], fixed[at(2)]])
    }

    #[test]
    fn depths_and_fixed_terms_of_a_pair() {
        if NA < 2 || N < 2 {
            return;
        }
        // Side by side 0.1 m inside the planning radius: radial depth, fixed at j = 1 and 2.
        let (depth, fixed) = pair_fixed(DEPTH_R_SAFETY + DEPTH_MARGIN - 0.1, 0.0);
        assert!(
            (depth[0] - 0.1).abs() < 1e-9 && (depth[1] - 0.1).abs() < 1e-6,
            "{depth:?}"
        );
        assert_eq!(fixed, [true, true]);
        // One above the other, 0.05 m inside the planning half-height: the depth is vertical,
        // which the thrust moves at j = 2 (not fixed there), not at j = 1.
        let (depth, fixed) = pair_fixed(0.0, DEPTH_HALF_HEIGHT + DEPTH_VERTICAL_MARGIN - 0.05);
        assert!((depth[0] - 0.05).abs() < 1e-9, "{depth:?}");
        assert_eq!(fixed, [true, false]);
        // Apart: no depth, nothing fixed.
        let (depth, fixed) = pair_fixed(2.0, 0.0);
        assert_eq!(depth, [0.0, 0.0]);
        assert_eq!(fixed, [false, false]);
    }

    /// A parameter with the agents within a few separation radii of each other, some of the
    /// obstacles active, references and disturbances: every term family is exercised.
    fn crowded_parameter(rnd: &mut impl FnMut() -> f64) -> Vec<f64> {
        let mut p = vec![0.0; NP];
        let span = (NA as f64).sqrt() * R_PAIR;
        for i in 0..NA {
            let x = &mut p[P_X0 + i * NX..P_X0 + (i + 1) * NX];
            x[0] = span * rnd();
            x[1] = span * rnd();
            x[2] = 1.0 + 0.3 * rnd();
            for v in &mut x[3..] {
                *v = 0.2 * (rnd() - 0.5);
            }
            let u = &mut p[P_UPREV + i * NU..P_UPREV + (i + 1) * NU];
            u.copy_from_slice(&[G, 0.05 * (rnd() - 0.5), 0.05 * (rnd() - 0.5)]);
            let r = &mut p[P_XREF + i * NX..P_XREF + (i + 1) * NX];
            r[0] = span * rnd() + 2.0;
            r[1] = span * rnd();
            r[2] = 1.0;
            for k in 0..ND {
                p[P_DIST + i * ND + k] = 0.1 * (rnd() - 0.5);
            }
        }
        for s in 0..M {
            let o = &mut p[P_OBS + s * NO..P_OBS + (s + 1) * NO];
            if s % 2 == 0 {
                o.copy_from_slice(&[span * rnd(), span * rnd(), 1.0, 0.3, 4.0]);
            }
        }
        p
    }

    #[test]
    fn any_thread_count_gives_bit_identical_results() {
        let mut rnd = rng(777);
        // Uneven shares too (5 lanes over NA agents and N states) and, with few agents, more
        // lanes than agents.
        let threads = [1usize, 2, 3, 5, (NA + 1).min(8)];
        let mut problems: Vec<MpcProblem> = threads
            .iter()
            .map(|&t| {
                let mut m = MpcProblem::new();
                m.set_threads(t).unwrap();
                assert_eq!(m.threads(), t);
                m
            })
            .collect();
        for trial in 0..6 {
            let p = crowded_parameter(&mut rnd);
            let z: Vec<f64> = (0..NZ)
                .map(|k| U_MIN[k % NU] + (U_MAX[k % NU] - U_MIN[k % NU]) * rnd())
                .collect();
            let mut y = vec![0.0; NF];
            if trial % 2 == 1 {
                for v in y.iter_mut() {
                    if rnd() < 0.1 {
                        *v = rnd();
                    }
                }
            }
            let mut held = vec![0.0; NF];
            if trial == 3 {
                held.iter_mut().step_by(7).for_each(|v| *v = 50.0);
            }
            let mut want: Option<(Vec<u64>, Vec<f64>)> = None;
            for m in problems.iter_mut() {
                m.set_parameter(&p);
                m.hold_penalties(&held);
                let mut grad = vec![0.0; NZ];
                let v = m.psi_grad(&z, &y, 30.0, &mut grad);
                let w = m.psi(&z, &y, 30.0);
                let mut f = vec![0.0; NF];
                let l = m.constraints(&z, &mut f);
                let mut yn = y.clone();
                m.update_multipliers(&z, &f, 30.0, &mut yn);
                let bits = vec![v.to_bits(), w.to_bits(), l.to_bits()];
                let mut all = grad.clone();
                all.extend_from_slice(&f);
                all.extend_from_slice(&yn);
                all.extend_from_slice(m.predicted_states());
                match &want {
                    None => want = Some((bits, all)),
                    Some((wb, wa)) => {
                        assert_eq!(&bits, wb, "trial {trial}, {} threads", m.threads());
                        let same = all.iter().zip(wa).all(|(a, b)| a.to_bits() == b.to_bits());
                        assert!(same, "trial {trial}, {} threads", m.threads());
                    }
                }
            }
        }
    }

    #[test]
    fn thread_counts_out_of_range_are_refused() {
        let mut m = MpcProblem::new();
        for bad in [0, MAX_THREADS + 1] {
            assert!(matches!(
                m.set_threads(bad),
                Err(SolverError::InvalidSettings { .. })
            ));
            assert_eq!(m.threads(), 1);
        }
    }
}
