//! PANOC (Stella, Themelis, Sopasakis, Patrinos 2017) for min psi(z) over a box.
//!
//! One iteration, at the current z with gradient g = grad psi(z):
//! * forward-backward step zbar = proj_box(z - gamma g), residual r = z - zbar;
//! * Lipschitz check psi(zbar) <= psi(z) - g'r + L/2 ||r||^2 + slack (gamma = 0.95 / L);
//!   on failure L doubles, gamma halves, zbar is recomputed and the L-BFGS memory is reset;
//! * direction d = -H r (L-BFGS on the residual map);
//! * line search on the forward-backward envelope
//!   phi(z) = psi(z) - g'r + ||r||^2 / (2 gamma) with candidates
//!   z+ = z - (1 - tau) r + tau d, tau = 1, 1/2, ..., and tau = 0 (z+ = zbar) as fallback,
//!   accepted when phi(z+) <= phi(z) - sigma ||r||^2, sigma = beta (1 - gamma L) / (2 gamma).
//!
//! Where the search starts (docs/performance.md, "Lever: line searches that start where the
//! last one ended"): after a search that rejected every trial, the next ones try only tau = 1
//! and 1/2 before the fallback, until one of them is accepted (a streak of failures costs 3
//! gradients per iteration instead of LS_MAX_TRIALS + 1); after a search that accepted
//! tau = 1/2^k, the next starts at 1/2^(k-1) (a run of iterations that the L-BFGS direction
//! overshoots costs 2 gradients each instead of k + 1, and tau climbs back to 1 by halvings).
//!
//! Cost per iteration: one `psi_grad` per line-search trial (usually one: tau = 1 is accepted)
//! plus one `psi` at the new zbar (the Lipschitz check), plus one `psi` per backtracking step.
//! The gradient at the accepted point is reused by the next iteration. The tau = 0 fallback is
//! accepted without evaluating phi (the Lipschitz condition guarantees its decrease).
//!
//! The point returned is the projected point zbar of the iterate with the lowest
//! ||r||_inf seen so far, so it is always inside the box and finite.

use super::lbfgs::Lbfgs;
use super::status::{check_len, ExitStatus, SolverError, WHAT_INITIAL_GUESS};

use super::Problem;
use std::time::Instant;

/// gamma = GAMMA_L_COEFF / L (the paper's choice gamma < 1/L).
const GAMMA_L_COEFF: f64 = 0.95;
/// beta in sigma = beta (1 - gamma L) / (2 gamma).
const LS_BETA: f64 = 0.05;
/// Line-search trials tau = 1, 1/2, ..., 1/2^(LS_MAX_TRIALS - 1), then tau = 0.
pub(crate) const LS_MAX_TRIALS: usize = 6;
/// Line searches in a row that rejected every trial before the next ones are short.
const SHORT_SEARCH_AFTER: usize = 1;
/// Trials (tau = 1, 1/2, ...) of a short search, before the fallback.
const SHORT_SEARCH_TRIALS: usize = 2;
const _: () = assert!(SHORT_SEARCH_TRIALS < LS_MAX_TRIALS);
/// Relative slack of the Lipschitz check: absorbs rounding errors in psi.
const LIPSCHITZ_REL_SLACK: f64 = 1e-6;
/// Maximum L doublings in one Lipschitz check.
const MAX_BACKTRACKS: usize = 60;
/// Relative perturbation of the finite-difference Lipschitz estimate.
const FD_REL_DELTA: f64 = 1e-6;
/// Minimum absolute perturbation of the finite-difference estimate.
const FD_MIN_DELTA: f64 = 1e-6;
/// Lower clamp of the Lipschitz estimate (avoids gamma = infinity on flat problems).
const L_MIN: f64 = 1e-8;
/// Fallback estimate when the finite difference is unusable.
const L_FALLBACK: f64 = 1.0;
/// Stall test: a run whose line search rejected every trial in STALL_FAILURES consecutive
/// iterations, with ||r||_inf already within STALL_BAND x tolerance, stops
/// (NotConvergedIterations). Near the tolerance at a large penalty the L-BFGS direction can
/// fail every trial for good and the projected-gradient fallback creeps (measured: 1.20e-4 to
/// 1.19e-4 in 60 iterations of 7 gradient evaluations each); the outer loop does better with
/// the point. (The best ||r||_inf is no stall signal: healthy runs often go 10 iterations
/// without improving it and then converge.)
const STALL_FAILURES: usize = 5;
/// See [`STALL_FAILURES`].
const STALL_BAND: f64 = 10.0;

/// Settings of one PANOC run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PanocSettings {
    /// Stop when ||r||_inf <= tolerance (and the stationarity test below holds).
    pub tolerance: f64,
    /// Also require ||r||_inf / gamma <= this (the size of the projected gradient step per
    /// unit step size) before stopping; infinity = off (OpEn's test alone). With a tiny gamma
    /// (a stiff problem: a large penalty, a steep price) ||r||_inf falls under any tolerance
    /// while the gradient is still large; this test does not.
    pub stationarity_tolerance: f64,
    /// Iteration cap.
    pub max_iterations: usize,
    /// Gradient evaluations this run may start (usize::MAX = no budget): checked before each
    /// iteration, so a run ends at most one iteration's evaluations (the line search's 6
    /// trials and the fallback step) past it, NotConvergedIterations.
    pub max_gradient_evaluations: usize,
}

/// Result of one PANOC run (the solution itself is written into the caller's z).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PanocReport {
    /// Converged, NotConvergedIterations, NotConvergedOutOfTime or
    /// NotConvergedNotFiniteComputation.
    pub exit_status: ExitStatus,
    /// Iterations performed.
    pub iterations: usize,
    /// ||r||_inf at the iterate whose projected point is returned (infinity if
    /// nothing finite was ever computed).
    pub norm_fpr: f64,
    /// psi at the returned point (NaN if nothing finite was ever computed).
    pub psi: f64,
    /// Final step size gamma.
    pub gamma: f64,
    /// `Problem::psi` calls in this run.
    pub num_psi: usize,
    /// `Problem::psi_grad` calls in this run.
    pub num_grad: usize,
}

/// Every buffer PANOC needs, allocated once for dimension n and L-BFGS memory m.
#[derive(Debug, Clone)]
pub struct PanocCache {
    n: usize,
    lower: Vec<f64>,
    upper: Vec<f64>,
    // Current iterate.
    z: Vec<f64>,
    grad: Vec<f64>,
    zbar: Vec<f64>,
    r: Vec<f64>,
    // Candidate iterate.
    zt: Vec<f64>,
    gradt: Vec<f64>,
    zbart: Vec<f64>,
    rt: Vec<f64>,
    // Direction d = -H r.
    d: Vec<f64>,
    // Best projected point.
    best: Vec<f64>,
    lbfgs: Lbfgs,
    // Scalars of the current iterate.
    psi_z: f64,
    psi_zbar: f64,
    grad_dot_r: f64,
    r_norm2: f64,
    r_inf: f64,
    phi: f64,
    lip: f64,
    gamma: f64,
    // Best iterate.
    best_norm_fpr: f64,
    best_psi: f64,
    has_best: bool,
    // Counters.
    num_psi: usize,
    num_grad: usize,
    // Consecutive iterations whose line search rejected every trial.
    failed_searches: usize,
    // The trial the last search accepted (tau = 1 / 2^index; 0 after a failure or a reset).
    last_accepted: usize,
}

impl PanocCache {
    /// Workspace for n variables and L-BFGS memory m; the only allocation PANOC ever does.
    pub fn new(n: usize, lbfgs_memory: usize) -> Self {
        let v = || vec![0.0; n];
        PanocCache {
            n,
            lower: v(),
            upper: v(),
            z: v(),
            grad: v(),
            zbar: v(),
            r: v(),
            zt: v(),
            gradt: v(),
            zbart: v(),
            rt: v(),
            d: v(),
            best: v(),
            lbfgs: Lbfgs::new(n, lbfgs_memory),
            psi_z: 0.0,
            psi_zbar: 0.0,
            grad_dot_r: 0.0,
            r_norm2: 0.0,
            r_inf: 0.0,
            phi: 0.0,
            lip: 1.0,
            gamma: GAMMA_L_COEFF,
            best_norm_fpr: f64::INFINITY,
            best_psi: f64::NAN,
            has_best: false,
            num_psi: 0,
            num_grad: 0,
            failed_searches: 0,
            last_accepted: 0,
        }
    }

    /// Number of variables n.
    pub fn dim(&self) -> usize {
        self.n
    }

    /// L-BFGS memory m.
    pub fn lbfgs_memory(&self) -> usize {
        self.lbfgs.memory()
    }
}

/// Outcome of the forward-backward step at a point.
struct FbStep {
    grad_dot_r: f64,
    r_norm2: f64,
    r_inf: f64,
    finite: bool,
}

/// zbar = proj(z - gamma g), r = z - zbar, in one pass; also g'r, ||r||^2, ||r||_inf and
/// whether g is finite (NaN would be hidden by the clamp otherwise).
#[inline]
fn fb_step(
    z: &[f64],
    g: &[f64],
    gamma: f64,
    lo: &[f64],
    hi: &[f64],
    zbar: &mut [f64],
    r: &mut [f64],
) -> FbStep {
    let mut gr = 0.0;
    let mut rr = 0.0;
    let mut ri = 0.0f64;
    let mut finite = true;
    for i in 0..z.len() {
        let gi = g[i];
        finite &= gi.is_finite();
        let zb = (z[i] - gamma * gi).max(lo[i]).min(hi[i]);
        zbar[i] = zb;
        let ri_ = z[i] - zb;
        r[i] = ri_;
        gr += gi * ri_;
        rr += ri_ * ri_;
        ri = ri.max(ri_.abs());
    }
    FbStep {
        grad_dot_r: gr,
        r_norm2: rr,
        r_inf: ri,
        finite: finite && gr.is_finite() && rr.is_finite(),
    }
}

/// The trials of the next line search: (index of the first, tau = 1 / 2^index; how many).
/// After SHORT_SEARCH_AFTER searches in a row rejected every trial, a short search from tau = 1;
/// else from one halving above the trial the last search accepted, down to the last trial.
fn search_trials(failed_searches: usize, last_accepted: usize) -> (usize, usize) {
    if failed_searches >= SHORT_SEARCH_AFTER {
        (0, SHORT_SEARCH_TRIALS)
    } else {
        let first = last_accepted.saturating_sub(1);
        (first, LS_MAX_TRIALS - first)
    }
}

/// In-place projection onto the box [lo, hi].
fn project(z: &mut [f64], lo: &[f64], hi: &[f64]) {
    for ((zi, &l), &h) in z.iter_mut().zip(lo).zip(hi) {
        *zi = zi.max(l).min(h);
    }
}

#[inline]
fn fbe(psi: f64, grad_dot_r: f64, r_norm2: f64, gamma: f64) -> f64 {
    psi - grad_dot_r + r_norm2 / (2.0 * gamma)
}

/// Internal failure of an engine call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepError {
    /// psi or its gradient was not finite and no finite fallback existed.
    NotFinite,
    /// The initial point passed to `init` does not have length n.
    WrongDimension,
}

/// One PANOC run on a fixed (problem, y, c): `init` then repeated `step`.
///
/// Kept apart from [`panoc_solve`] (termination, caps, deadline) so it can be driven and
/// tested step by step.
pub struct PanocEngine<'a, P: Problem> {
    problem: &'a mut P,
    y: &'a [f64],
    c: f64,
    cache: &'a mut PanocCache,
}

impl<'a, P: Problem> PanocEngine<'a, P> {
    /// Binds a problem, multipliers y (length n_f), penalty c and a workspace; checks that
    /// n, n_f and the box lengths agree (bound values are not checked here).
    pub fn new(
        problem: &'a mut P,
        y: &'a [f64],
        c: f64,
        cache: &'a mut PanocCache,
    ) -> Result<Self, SolverError> {
        let n = cache.n;
        check_len(problem.dim(), n, "problem dimension n")?;
        check_len(y.len(), problem.dim_f(), "multipliers y")?;
        check_len(problem.lower().len(), n, "lower bound")?;
        check_len(problem.upper().len(), n, "upper bound")?;
        Ok(PanocEngine {
            problem,
            y,
            c,
            cache,
        })
    }

    /// Current ||r||_inf = ||z - T_gamma(z)||_inf, the fixed-point residual (OpEn's measure).
    pub fn norm_fpr(&self) -> f64 {
        self.cache.r_inf
    }

    /// Consecutive iterations, up to the last one, whose line search rejected every trial
    /// (the projected-gradient step was taken instead of the L-BFGS direction).
    pub fn failed_line_searches(&self) -> usize {
        self.cache.failed_searches
    }

    /// Current step size gamma.
    pub fn gamma(&self) -> f64 {
        self.cache.gamma
    }

    /// Current Lipschitz estimate L.
    pub fn lipschitz(&self) -> f64 {
        self.cache.lip
    }

    /// Current projected point zbar (inside the box).
    pub fn zbar(&self) -> &[f64] {
        &self.cache.zbar
    }

    /// Best projected point so far and its norm_fpr, or None before anything finite.
    pub fn best(&self) -> Option<(&[f64], f64)> {
        if self.cache.has_best {
            Some((&self.cache.best, self.cache.best_norm_fpr))
        } else {
            None
        }
    }

    /// Starts at proj_box(z0): first gradient, finite-difference Lipschitz estimate,
    /// gamma = 0.95 / L, first forward-backward step. Resets L-BFGS, best iterate, counters.
    pub fn init(&mut self, z0: &[f64]) -> Result<(), StepError> {
        let cache = &mut *self.cache;
        let n = cache.n;
        if z0.len() != n {
            return Err(StepError::WrongDimension);
        }
        cache.lower.copy_from_slice(self.problem.lower());
        cache.upper.copy_from_slice(self.problem.upper());
        cache.lbfgs.reset();
        cache.has_best = false;
        cache.best_norm_fpr = f64::INFINITY;
        cache.best_psi = f64::NAN;
        cache.num_psi = 0;
        cache.num_grad = 0;
        cache.failed_searches = 0;
        cache.last_accepted = 0;
        cache.z.copy_from_slice(z0);
        project(&mut cache.z, &cache.lower, &cache.upper);
        cache.best.copy_from_slice(&cache.z);
        cache.psi_z = self
            .problem
            .psi_grad(&cache.z, self.y, self.c, &mut cache.grad);
        cache.num_grad += 1;
        if !cache.psi_z.is_finite() || !cache.grad.iter().all(|g| g.is_finite()) {
            return Err(StepError::NotFinite);
        }
        // Finite-difference estimate of L along h, perturbing towards the box interior so that
        // problems undefined outside the box are not evaluated there (when the box allows).
        let mut hh = 0.0;
        for i in 0..n {
            let zi = cache.z[i];
            let mut h = (FD_REL_DELTA * zi.abs()).max(FD_MIN_DELTA);
            if zi + h > cache.upper[i] && zi - h >= cache.lower[i] {
                h = -h;
            }
            cache.zt[i] = zi + h;
            hh += h * h;
        }
        let _ = self
            .problem
            .psi_grad(&cache.zt, self.y, self.c, &mut cache.gradt);
        cache.num_grad += 1;
        let mut dg = 0.0;
        for i in 0..n {
            let e = cache.gradt[i] - cache.grad[i];
            dg += e * e;
        }
        let mut lip = if hh > 0.0 { (dg / hh).sqrt() } else { 0.0 };
        if !lip.is_finite() {
            lip = L_FALLBACK;
        }
        cache.lip = lip.max(L_MIN);
        cache.gamma = GAMMA_L_COEFF / cache.lip;
        if !lipschitz_check(self.problem, self.y, self.c, &mut *cache, None) {
            return Err(StepError::NotFinite);
        }
        record_best(cache);
        Ok(())
    }

    /// One PANOC iteration (direction, line search, Lipschitz check at the new point,
    /// L-BFGS update). On error the best iterate so far is kept.
    pub fn step(&mut self) -> Result<(), StepError> {
        let cache = &mut *self.cache;
        let n = cache.n;
        let mut accepted = false;
        let mut psi_new = f64::NAN;
        let mut pre: Option<FbStep> = None;
        if !cache.lbfgs.is_empty() {
            // d = -H r.
            cache.d.copy_from_slice(&cache.r);
            cache.lbfgs.apply(&mut cache.d);
            for di in cache.d.iter_mut() {
                *di = -*di;
            }
            let sigma = LS_BETA * (1.0 - cache.gamma * cache.lip) / (2.0 * cache.gamma);
            let threshold = cache.phi - sigma * cache.r_norm2;
            let (first, trials) = search_trials(cache.failed_searches, cache.last_accepted);
            let mut tau = 0.5f64.powi(first as i32);
            for trial in first..first + trials {
                let one_m_tau = 1.0 - tau;
                for i in 0..n {
                    cache.zt[i] = cache.z[i] - one_m_tau * cache.r[i] + tau * cache.d[i];
                }
                let psi_t = self
                    .problem
                    .psi_grad(&cache.zt, self.y, self.c, &mut cache.gradt);
                cache.num_grad += 1;
                if psi_t.is_finite() {
                    let st = fb_step(
                        &cache.zt,
                        &cache.gradt,
                        cache.gamma,
                        &cache.lower,
                        &cache.upper,
                        &mut cache.zbart,
                        &mut cache.rt,
                    );
                    let phi_t = fbe(psi_t, st.grad_dot_r, st.r_norm2, cache.gamma);
                    if st.finite && phi_t <= threshold {
                        cache.last_accepted = trial;
                        accepted = true;
                        psi_new = psi_t;
                        pre = Some(st);
                        break;
                    }
                }
                tau *= 0.5;
            }
        }
        // A search with no memory (after a reset) tried nothing: it neither fails nor succeeds.
        if accepted || cache.lbfgs.is_empty() {
            cache.failed_searches = 0;
        } else {
            cache.failed_searches += 1;
            cache.last_accepted = 0;
        }
        if !accepted {
            // tau = 0: z+ = zbar, accepted by construction.
            cache.zt.copy_from_slice(&cache.zbar);
            let psi_t = self
                .problem
                .psi_grad(&cache.zt, self.y, self.c, &mut cache.gradt);
            cache.num_grad += 1;
            if !psi_t.is_finite() {
                return Err(StepError::NotFinite);
            }
            psi_new = psi_t;
        }
        // Move the candidate into place: keep the old (z, r) in the candidate buffers for the
        // L-BFGS pair.
        std::mem::swap(&mut cache.z, &mut cache.zt);
        std::mem::swap(&mut cache.grad, &mut cache.gradt);
        std::mem::swap(&mut cache.r, &mut cache.rt);
        std::mem::swap(&mut cache.zbar, &mut cache.zbart);
        cache.psi_z = psi_new;
        let gamma_old = cache.gamma;
        // Lipschitz check/backtracking at the new z (zbar, r reused from the accepted trial,
        // computed after a fallback).
        if !lipschitz_check(self.problem, self.y, self.c, &mut *cache, pre) {
            return Err(StepError::NotFinite);
        }
        if cache.gamma == gamma_old {
            let r_norm = cache.r_norm2.sqrt();
            cache
                .lbfgs
                .update_diff(&cache.z, &cache.zt, &cache.r, &cache.rt, r_norm);
        } else {
            cache.lbfgs.reset();
        }
        record_best(cache);
        Ok(())
    }

    /// Writes the best projected point into `z` and returns its (norm_fpr, psi); if nothing
    /// finite was ever computed, writes the projected initial point and returns (inf, NaN).
    pub fn write_best(&self, z: &mut [f64]) -> (f64, f64) {
        z.copy_from_slice(&self.cache.best);
        (self.cache.best_norm_fpr, self.cache.best_psi)
    }
}

/// Forward-backward step at the current z (unless `pre` says zbar, r are already computed for
/// the current gamma), then Lipschitz backtracking. Updates zbar, r, psi(zbar), phi, L, gamma
/// (resetting L-BFGS on a gamma change). Returns false when psi or the gradient at z is not
/// finite, or psi(zbar) stays non-finite after all backtracks.
fn lipschitz_check<P: Problem>(
    problem: &mut P,
    y: &[f64],
    c: f64,
    cache: &mut PanocCache,
    pre: Option<FbStep>,
) -> bool {
    let mut changed = false;
    let mut st = match pre {
        Some(st) => st,
        None => fb_step(
            &cache.z,
            &cache.grad,
            cache.gamma,
            &cache.lower,
            &cache.upper,
            &mut cache.zbar,
            &mut cache.r,
        ),
    };
    if !st.finite || !cache.psi_z.is_finite() {
        return false;
    }
    let mut backtracks = 0;
    loop {
        let psi_bar = if st.r_norm2 == 0.0 {
            // zbar == z: a fixed point, psi(zbar) = psi(z) is known.
            cache.psi_z
        } else {
            cache.num_psi += 1;
            problem.psi(&cache.zbar, y, c)
        };
        let slack = LIPSCHITZ_REL_SLACK * cache.psi_z.abs();
        let rhs = cache.psi_z - st.grad_dot_r + 0.5 * cache.lip * st.r_norm2 + slack;
        let ok = psi_bar.is_finite() && psi_bar <= rhs;
        if ok || backtracks >= MAX_BACKTRACKS || st.r_norm2 == 0.0 {
            cache.psi_zbar = psi_bar;
            if !psi_bar.is_finite() {
                return false;
            }
            break;
        }
        backtracks += 1;
        changed = true;
        cache.lip *= 2.0;
        cache.gamma *= 0.5;
        st = fb_step(
            &cache.z,
            &cache.grad,
            cache.gamma,
            &cache.lower,
            &cache.upper,
            &mut cache.zbar,
            &mut cache.r,
        );
    }
    if changed {
        cache.lbfgs.reset();
    }
    cache.grad_dot_r = st.grad_dot_r;
    cache.r_norm2 = st.r_norm2;
    cache.r_inf = st.r_inf;
    cache.phi = fbe(cache.psi_z, st.grad_dot_r, st.r_norm2, cache.gamma);
    true
}

/// Stores zbar as best iterate when its norm_fpr improves on the best so far.
fn record_best(cache: &mut PanocCache) {
    let nf = cache.r_inf;
    if !cache.has_best || nf < cache.best_norm_fpr {
        cache.best.copy_from_slice(&cache.zbar);
        cache.best_norm_fpr = nf;
        cache.best_psi = cache.psi_zbar;
        cache.has_best = true;
    }
}

/// Runs PANOC on min psi(z; y, c) over the problem's box, warm-started from `z` (projected),
/// until ||r||_inf <= tolerance, the iteration cap, a stall near the tolerance (5 consecutive
/// line searches rejecting every trial with ||r||_inf within 10 x tolerance), or the deadline
/// (checked once per iteration). Writes the best projected iterate into `z` (always in the box and finite when
/// the bounds or z are finite).
///
/// Errors only on inconsistent lengths (z, y, bounds vs. `cache.dim()`); allocates nothing.
/// Non-finite z or bounds are not checked here (`OuterSolver::solve` does).
pub fn panoc_solve<P: Problem>(
    problem: &mut P,
    y: &[f64],
    c: f64,
    z: &mut [f64],
    cache: &mut PanocCache,
    settings: &PanocSettings,
    deadline: Option<Instant>,
) -> Result<PanocReport, SolverError> {
    check_len(z.len(), cache.n, WHAT_INITIAL_GUESS)?;
    let mut engine = PanocEngine::new(problem, y, c, cache)?;
    let mut iterations = 0;
    let status = match engine.init(z) {
        Err(_) => ExitStatus::NotConvergedNotFiniteComputation,
        Ok(()) => loop {
            if engine.norm_fpr() <= settings.tolerance
                && engine.norm_fpr() <= settings.stationarity_tolerance * engine.gamma()
            {
                break ExitStatus::Converged;
            }
            if iterations >= settings.max_iterations
                || engine.cache.num_grad >= settings.max_gradient_evaluations
            {
                break ExitStatus::NotConvergedIterations;
            }
            if deadline.is_some_and(|t| Instant::now() >= t) {
                break ExitStatus::NotConvergedOutOfTime;
            }
            if engine.failed_line_searches() >= STALL_FAILURES
                && engine.norm_fpr() <= STALL_BAND * settings.tolerance
            {
                break ExitStatus::NotConvergedIterations;
            }
            iterations += 1;
            if engine.step().is_err() {
                break ExitStatus::NotConvergedNotFiniteComputation;
            }
        },
    };
    let gamma = engine.gamma();
    let (norm_fpr, psi) = engine.write_best(z);
    Ok(PanocReport {
        exit_status: status,
        iterations,
        norm_fpr,
        psi,
        gamma,
        num_psi: engine.cache.num_psi,
        num_grad: engine.cache.num_grad,
    })
}

#[cfg(test)]
mod tests {
    use super::super::testutil::in_box;
    use super::super::testutil::{Drifting, HalfPlane, Poisoned, Qp, Restless, Rosenbrock};
    use super::*;
    use std::time::Duration;

    fn settings(tol: f64, iters: usize) -> PanocSettings {
        PanocSettings {
            tolerance: tol,
            stationarity_tolerance: f64::INFINITY,
            max_iterations: iters,
            max_gradient_evaluations: usize::MAX,
        }
    }

    #[test]
    fn rosenbrock_unconstrained() {
        let mut p = Rosenbrock {
            lo: [f64::NEG_INFINITY; 2],
            hi: [f64::INFINITY; 2],
        };
        let mut cache = PanocCache::new(2, 10);
        let mut z = [-1.2, 1.0];
        let rep = panoc_solve(
            &mut p,
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-10, 2000),
            None,
        )
        .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged, "{rep:?}");
        assert!(rep.norm_fpr <= 1e-10);
        assert!(
            (z[0] - 1.0).abs() < 1e-8 && (z[1] - 1.0).abs() < 1e-8,
            "{z:?}"
        );
        // L-BFGS should need far fewer iterations than projected gradient.
        assert!(rep.iterations < 200, "{rep:?}");
        assert!(rep.num_grad <= 2 + rep.iterations * (LS_MAX_TRIALS + 1));
    }

    /// The gradient budget ends the run at the first iteration that starts with the budget
    /// spent, NotConvergedIterations, at most one iteration's evaluations past it.
    #[test]
    fn gradient_budget_ends_the_run() {
        let p = || Rosenbrock {
            lo: [f64::NEG_INFINITY; 2],
            hi: [f64::INFINITY; 2],
        };
        let mut cache = PanocCache::new(2, 10);
        let mut z_free = [-1.2, 1.0];
        let free = panoc_solve(
            &mut p(),
            &[],
            0.0,
            &mut z_free,
            &mut cache,
            &settings(1e-10, 2000),
            None,
        )
        .unwrap();
        assert!(free.num_grad > 30, "{free:?}");
        for budget in [1, 10, 25] {
            let capped = PanocSettings {
                max_gradient_evaluations: budget,
                ..settings(1e-10, 2000)
            };
            let mut z = [-1.2, 1.0];
            let rep = panoc_solve(&mut p(), &[], 0.0, &mut z, &mut cache, &capped, None).unwrap();
            assert_eq!(
                rep.exit_status,
                ExitStatus::NotConvergedIterations,
                "{rep:?}"
            );
            assert!(rep.num_grad >= budget.min(2), "{rep:?}");
            assert!(rep.num_grad < budget.max(2) + LS_MAX_TRIALS + 1, "{rep:?}");
            assert!(z.iter().all(|v| v.is_finite()));
        }
        // A budget the run does not reach changes nothing, bit for bit.
        let roomy = PanocSettings {
            max_gradient_evaluations: free.num_grad,
            ..settings(1e-10, 2000)
        };
        let mut z = [-1.2, 1.0];
        let rep = panoc_solve(&mut p(), &[], 0.0, &mut z, &mut cache, &roomy, None).unwrap();
        assert_eq!(rep, free);
        assert_eq!(z, z_free);
    }

    #[test]
    fn rosenbrock_active_bound() {
        let mut p = Rosenbrock {
            lo: [-2.0, -2.0],
            hi: [0.5, 2.0],
        };
        let mut cache = PanocCache::new(2, 5);
        let mut z = [-1.5, 1.5];
        let rep = panoc_solve(
            &mut p,
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-9, 2000),
            None,
        )
        .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged, "{rep:?}");
        assert!(in_box(&z, &p.lo, &p.hi));
        assert_eq!(z[0], 0.5);
        assert!((z[1] - 0.25).abs() < 1e-8, "{z:?}");
        assert!((rep.psi - 0.25).abs() < 1e-12);
    }

    /// QP whose solution is known by construction from the KKT conditions.
    fn kkt_qp() -> (Qp<3>, [f64; 3]) {
        let q_mat = [[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]];
        let zs = [1.0, 0.0, 0.5];
        // Gradient at z*: component 0 negative (upper bound 1 active), component 1 positive
        // (lower bound 0 active), component 2 zero (free). Q positive definite => unique.
        let gs = [-1.0, 2.0, 0.0];
        let mut q = [0.0; 3];
        for i in 0..3 {
            q[i] = gs[i] - (0..3).map(|j| q_mat[i][j] * zs[j]).sum::<f64>();
        }
        let p = Qp {
            q_mat,
            q,
            lo: [-1.0, 0.0, -2.0],
            hi: [1.0, 2.0, 2.0],
        };
        (p, zs)
    }

    /// A stiff QP (curvature 1e6 along z0, 1 along z1) started at z0's optimum, 10 away along
    /// z1: gamma ~ 1e-6, so ||r||_inf ~ 1e-5 passes a 1e-4 tolerance at once with a gradient of
    /// 10. The stationarity test (||r||_inf / gamma <= 1e-3) runs on to the optimum.
    #[test]
    fn stationarity_test_goes_on_where_a_tiny_step_size_passes_the_residual_test() {
        let stiff = || Qp {
            q_mat: [[1e6, 0.0], [0.0, 1.0]],
            q: [0.0, 0.0],
            lo: [-5.0, -20.0],
            hi: [5.0, 20.0],
        };
        let mut cache = PanocCache::new(2, 10);
        let mut z = [0.0, 10.0];
        let plain = panoc_solve(
            &mut stiff(),
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-4, 500),
            None,
        )
        .unwrap();
        assert_eq!(plain.exit_status, ExitStatus::Converged, "{plain:?}");
        assert_eq!(plain.iterations, 0, "{plain:?}");
        assert!(
            (z[1] - 10.0).abs() < 1e-3,
            "stopped where it started: {z:?}"
        );

        let mut z = [0.0, 10.0];
        let strict = PanocSettings {
            stationarity_tolerance: 1e-3,
            ..settings(1e-4, 500)
        };
        let rep = panoc_solve(&mut stiff(), &[], 0.0, &mut z, &mut cache, &strict, None).unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged, "{rep:?}");
        assert!(rep.iterations > 0, "{rep:?}");
        assert!(rep.norm_fpr <= 1e-3 * rep.gamma, "{rep:?}");
        // The gradient at the answer is below the stationarity tolerance (z1 = gradient).
        assert!(z[0].abs() < 1e-8 && z[1].abs() < 1e-3, "{z:?}");
    }

    #[test]
    fn qp_with_active_bounds() {
        let (mut p, zs) = kkt_qp();
        let mut cache = PanocCache::new(3, 10);
        let mut z = [-0.5, 1.5, -1.0];
        let rep = panoc_solve(
            &mut p,
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-10, 500),
            None,
        )
        .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged, "{rep:?}");
        for i in 0..3 {
            assert!((z[i] - zs[i]).abs() < 1e-9, "{z:?}");
        }
        assert!(in_box(&z, &p.lo, &p.hi));
    }

    #[test]
    fn engine_steps_decrease_fbe_and_counts_are_minimal() {
        let (mut p, _) = kkt_qp();
        let mut cache = PanocCache::new(3, 10);
        let mut engine = PanocEngine::new(&mut p, &[], 0.0, &mut cache).unwrap();
        engine.init(&[0.0, 0.0, 0.0]).unwrap();
        assert!(engine.gamma() > 0.0 && (engine.gamma() * engine.lipschitz() - 0.95).abs() < 1e-12);
        let mut phi = engine.cache.phi;
        for _ in 0..5 {
            let (g0, p0) = (engine.cache.num_grad, engine.cache.num_psi);
            engine.step().unwrap();
            assert!(engine.cache.phi <= phi + 1e-12, "FBE must not increase");
            phi = engine.cache.phi;
            // Each step: >= 1 gradient (trial or fallback), at most one psi unless backtracking.
            assert!(engine.cache.num_grad - g0 >= 1);
            assert!(engine.cache.num_psi - p0 <= 1 + MAX_BACKTRACKS);
            if engine.norm_fpr() < 1e-12 {
                break;
            }
        }
        let (bz, _) = engine.best().unwrap();
        assert!(bz.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn projected_gradient_with_zero_memory() {
        let (mut p, zs) = kkt_qp();
        let mut cache = PanocCache::new(3, 0);
        let mut z = [0.0; 3];
        let rep = panoc_solve(
            &mut p,
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-8, 5000),
            None,
        )
        .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged);
        for i in 0..3 {
            assert!((z[i] - zs[i]).abs() < 1e-7);
        }
    }

    #[test]
    fn iteration_cap_returns_best_in_box() {
        let mut p = Rosenbrock {
            lo: [-2.0, -2.0],
            hi: [0.5, 2.0],
        };
        let mut cache = PanocCache::new(2, 10);
        let mut z = [10.0, -10.0]; // outside the box: projected
        let rep = panoc_solve(
            &mut p,
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-14, 3),
            None,
        )
        .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedIterations);
        assert_eq!(rep.iterations, 3);
        assert!(in_box(&z, &p.lo, &p.hi));
    }

    #[test]
    fn deadline_now_stops_immediately() {
        let mut p = Rosenbrock {
            lo: [-5.0; 2],
            hi: [5.0; 2],
        };
        let mut cache = PanocCache::new(2, 10);
        let mut z = [-1.2, 1.0];
        let rep = panoc_solve(
            &mut p,
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-14, 1_000_000),
            Some(Instant::now()),
        )
        .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedOutOfTime);
        assert_eq!(rep.iterations, 0);
        assert!(in_box(&z, &p.lo, &p.hi));
    }

    /// Drifting rejects every line-search trial; from z = (1, 0) its ||r||_inf starts at
    /// about 1.3e-4 and creeps down by about 1e-4 relative per iteration.
    #[test]
    fn a_stall_near_the_tolerance_stops_after_a_few_failed_searches() {
        let run = |tol: f64, cap: usize| {
            let mut p = Drifting::new();
            let mut cache = PanocCache::new(2, 5);
            let mut z = [1.0, 0.0];
            let rep = panoc_solve(
                &mut p,
                &[],
                0.0,
                &mut z,
                &mut cache,
                &settings(tol, cap),
                None,
            )
            .unwrap();
            assert!(z[0] > 0.9 && z[0] <= 1.0, "{z:?}");
            rep
        };
        // Within 10 x tolerance: stops once STALL_FAILURES searches in a row have failed (the
        // first iteration has no L-BFGS memory yet, so it does not count).
        let rep = run(5e-5, 1000);
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedIterations);
        assert_eq!(rep.iterations, STALL_FAILURES + 1, "{rep:?}");
        // Farther from the tolerance than the band: no stall stop, the cap ends the run.
        let rep = run(1e-6, 200);
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedIterations);
        assert_eq!(rep.iterations, 200);
    }

    /// Drifting rejects every trial: the first iteration has no L-BFGS memory (the fallback
    /// alone), the next SHORT_SEARCH_AFTER ones search in full, every later one is short
    /// (SHORT_SEARCH_TRIALS trials) before the fallback.
    #[test]
    fn after_a_failed_search_the_next_ones_are_short() {
        let mut p = Drifting::new();
        let mut cache = PanocCache::new(2, 5);
        let mut z = [1.0, 0.0];
        let iters = 50;
        let s = settings(1e-6, iters);
        let rep = panoc_solve(&mut p, &[], 0.0, &mut z, &mut cache, &s, None).unwrap();
        assert_eq!(rep.iterations, iters);
        // init: the gradient and the finite-difference estimate; every search then falls back.
        let full = SHORT_SEARCH_AFTER * (LS_MAX_TRIALS + 1);
        let short = (iters - 1 - SHORT_SEARCH_AFTER) * (SHORT_SEARCH_TRIALS + 1);
        assert_eq!(rep.num_grad, 2 + 1 + full + short, "{rep:?}");
        assert_eq!(p.calls, rep.num_grad);
    }

    #[test]
    fn a_search_starts_one_halving_above_the_last_accepted_trial() {
        // Fresh, or after tau = 1 or 1/2: the full search.
        assert_eq!(search_trials(0, 0), (0, LS_MAX_TRIALS));
        assert_eq!(search_trials(0, 1), (0, LS_MAX_TRIALS));
        // After tau = 1/4 .. 1/32: from twice that tau, down to the last trial.
        for k in 2..LS_MAX_TRIALS {
            assert_eq!(search_trials(0, k), (k - 1, LS_MAX_TRIALS - k + 1));
        }
        // After a failed search: short, from tau = 1.
        assert_eq!(
            search_trials(SHORT_SEARCH_AFTER, 0),
            (0, SHORT_SEARCH_TRIALS)
        );
        assert_eq!(
            search_trials(SHORT_SEARCH_AFTER + 3, 0),
            (0, SHORT_SEARCH_TRIALS)
        );
    }

    #[test]
    fn deadline_overrun_is_at_most_one_iteration() {
        let mut p = Restless::new(Duration::from_millis(1));
        let mut cache = PanocCache::new(1, 5);
        let mut z = [0.3];
        let t0 = Instant::now();
        let rep = panoc_solve(
            &mut p,
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-300, usize::MAX),
            Some(t0 + Duration::from_millis(20)),
        )
        .unwrap();
        let el = t0.elapsed();
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedOutOfTime);
        // One iteration costs at most LS_MAX_TRIALS + 1 gradient calls of ~1 ms each.
        assert!(el < Duration::from_millis(20 + 200), "{el:?}");
        assert!(in_box(&z, &p.lo, &p.hi));
    }

    #[test]
    fn non_finite_at_start() {
        let mut p = Poisoned {
            inner: HalfPlane::new(),
            poison: |_: &[f64]| true,
        };
        let mut cache = PanocCache::new(2, 10);
        let mut z = [7.0, 0.0];
        let rep = panoc_solve(
            &mut p,
            &[0.0],
            10.0,
            &mut z,
            &mut cache,
            &settings(1e-6, 100),
            None,
        )
        .unwrap();
        assert_eq!(
            rep.exit_status,
            ExitStatus::NotConvergedNotFiniteComputation
        );
        assert_eq!(z, [5.0, 0.0]); // the projected initial guess
    }

    #[test]
    fn non_finite_region_keeps_finite_best() {
        // Rosenbrock that is NaN for x > 0.6; minimum (1, 1) lies in the NaN region.
        let mut p = Poisoned {
            inner: Rosenbrock {
                lo: [-2.0; 2],
                hi: [2.0; 2],
            },
            poison: |z: &[f64]| z[0] > 0.6,
        };
        let mut cache = PanocCache::new(2, 10);
        let mut z = [-1.2, 1.0];
        let rep = panoc_solve(
            &mut p,
            &[],
            0.0,
            &mut z,
            &mut cache,
            &settings(1e-8, 300),
            None,
        )
        .unwrap();
        assert!(in_box(&z, &[-2.0; 2], &[2.0; 2]));
        assert!(z[0] <= 0.6, "{z:?} {rep:?}");
        assert!(rep.norm_fpr.is_finite() && rep.psi.is_finite());
    }

    #[test]
    fn repeated_solves_are_identical() {
        let mut p = HalfPlane::new();
        let mut cache = PanocCache::new(2, 10);
        let run = |p: &mut HalfPlane, cache: &mut PanocCache| {
            let mut z = [-3.0, 4.0];
            let rep =
                panoc_solve(p, &[0.5], 100.0, &mut z, cache, &settings(1e-9, 500), None).unwrap();
            (z, rep)
        };
        let (z1, r1) = run(&mut p, &mut cache);
        let (z2, r2) = run(&mut p, &mut cache);
        assert_eq!(z1.map(f64::to_bits), z2.map(f64::to_bits));
        assert_eq!(r1, r2);
        assert_eq!(r1.exit_status, ExitStatus::Converged);
    }

    #[test]
    fn wrong_lengths_are_errors_not_panics() {
        let mut p = HalfPlane::new();
        let mut cache = PanocCache::new(2, 3);
        let st = settings(1e-6, 10);
        let e = panoc_solve(&mut p, &[0.0], 1.0, &mut [0.0; 3], &mut cache, &st, None);
        assert_eq!(e.unwrap_err().code(), 1600);
        let e = panoc_solve(&mut p, &[], 1.0, &mut [0.0; 2], &mut cache, &st, None);
        assert!(matches!(e, Err(SolverError::WrongDimension { .. })));
        let mut big = PanocCache::new(4, 3);
        let e = panoc_solve(&mut p, &[0.0], 1.0, &mut [0.0; 4], &mut big, &st, None);
        assert!(matches!(e, Err(SolverError::WrongDimension { .. })));
        let mut engine = PanocEngine::new(&mut p, &[0.0], 1.0, &mut cache).unwrap();
        assert_eq!(engine.init(&[0.0]), Err(StepError::WrongDimension));
    }
}
