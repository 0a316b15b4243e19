//! Outer loop: quadratic penalty method (the paper's; Sathya et al. 2018) or an
//! augmented-Lagrangian variant, each inner problem min_{z in Z} psi(z; y, c) solved by PANOC
//! warm-started from the previous solution.
//!
//! Penalty method: y stays fixed (zeros unless the caller provides multipliers); after each
//! inner problem, stop if every reachable term is met (and the inner problem converged at the
//! final tolerance), otherwise c <- c * penalty_update_factor.
//!
//! Augmented Lagrangian: after each inner problem y <- y + 2 c F(z) (the minimiser of
//! l + y'F + c||F||^2 satisfies grad l + (y + 2cF)' grad F = 0, so y + 2cF estimates the
//! multiplier). c is multiplied by the factor only when ||F||_inf > sufficient_decrease *
//! (previous ||F||_inf; for the first inner problem, ||F||_inf at the initial guess).
//!
//! Unreachable terms (optional, `unreachable_ratio`): after an inner problem that followed a
//! penalty increase, a term violated by more than 10 x the infeasibility tolerance before and
//! after it, whose value shrank by less than this ratio, is declared unreachable: the inputs
//! cannot move it (in MPC: a constraint on a predicted position that the measured state fixes,
//! after plant noise pushed agents inside the planning margin). It stays in psi, but its
//! multiplier and its penalty are held (`Problem::hold_penalties`) and it no longer counts in
//! the feasibility test or the penalty update, so one such term cannot drive c to 1e10 and
//! make every inner problem ill-conditioned. The solve then ends `ConvergedUnreachable` when
//! everything else converged.
//!
//! Feasibility is judged on the terms' violation depths (`Problem::depths`: for the MPC
//! problem metres inside a cylinder, radians of rate excess), "met" meaning at most the
//! infeasibility tolerance. Infeasible: when a penalty increase (or the cap's stall test) shows
//! that the depth of the reachable terms stopped moving, and there is evidence that this is not
//! a stalled inner solver (a violated term fixed by the data, `Problem::fixed_terms`, or
//! declared unreachable, or a depth and F beyond `INFEASIBLE_DEPTH` tolerances), the solve stops
//! with `ExitStatus::Infeasible` and that inner problem's plan, the least-violating one found.
//!
//! Tolerance schedule (optional): inner tolerance starts at `initial_tolerance` and is
//! multiplied by `tolerance_update_factor` per outer iteration, never below `tolerance`. When an
//! inner problem is already feasible the next one uses `tolerance` directly and c is not
//! increased. Converged requires inner convergence at `tolerance` *and* feasibility.

use super::panoc::panoc_solve;
use super::panoc::{PanocCache, PanocReport, PanocSettings};
use super::status::{check_finite, check_len, ExitStatus, Report, SolverError};
use super::status::{WHAT_INITIAL_GUESS, WHAT_INITIAL_MULTIPLIERS};

use super::Problem;
use std::time::{Duration, Instant};

/// How the outer loop updates (y, c).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// Quadratic penalty (the paper's method): y fixed, c multiplied every outer iteration.
    #[default]
    Penalty,
    /// Augmented Lagrangian: y <- y + 2 c F(z); c increased only on insufficient decrease.
    AugmentedLagrangian,
}

/// Solver settings (defaults = the paper's settings; see cnmpc-gen's docs/model.md).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// Final inner tolerance on ||r||_inf (default 1e-4).
    pub tolerance: f64,
    /// Every inner problem also needs ||r||_inf / gamma <= this to converge (default
    /// infinity = off; see [`PanocSettings::stationarity_tolerance`]).
    pub stationarity_tolerance: f64,
    /// Inner problems at the penalty cap (c >= `max_penalty`) need ||r||_inf / gamma <= this
    /// (or `stationarity_tolerance` when smaller) to converge (default infinity = off). At the
    /// cap only the multiplier updates make progress, and with gamma ~ 1 / c the residual
    /// test alone ends those inner problems before they move the point.
    pub cap_stationarity_tolerance: f64,
    /// PANOC iteration cap per inner problem (default 500).
    pub max_inner_iterations: usize,
    /// Number of inner problems at most (default 4, >= 1).
    pub max_outer_iterations: usize,
    /// Penalty c of the first inner problem (default 10, > 0).
    pub initial_penalty: f64,
    /// Factor applied to c between inner problems (default 10, >= 1).
    pub penalty_update_factor: f64,
    /// Stop when ||F(z)||_inf <= this (default 1e-3).
    pub infeasibility_tolerance: f64,
    /// L-BFGS memory (default 10; fixed when the workspace is built; 0 = projected gradient).
    pub lbfgs_memory: usize,
    /// Time limit per solve, measured from the start of `solve` (default None = no limit).
    pub max_time: Option<Duration>,
    /// Penalty or augmented Lagrangian (default Penalty).
    pub method: Method,
    /// Inner tolerance of the first inner problem (default None = always `tolerance`).
    pub initial_tolerance: Option<f64>,
    /// Factor in (0, 1] tightening the inner tolerance per outer iteration (default 0.1).
    pub tolerance_update_factor: f64,
    /// ALM: c is increased when ||F||_inf > this * previous ||F||_inf (default 0.25, in (0, 1]).
    pub sufficient_decrease_coefficient: f64,
    /// Largest penalty c (default infinity). A cap keeps the inner problems well conditioned
    /// when some constraint cannot be met (e.g. at the first predicted state, fixed by x0,
    /// after plant noise pushed agents inside a margin); once c is at the cap and ||F||_inf
    /// stops decreasing (by less than 10 % near the tolerance, else by less than the factor
    /// of the penalty update test), the outer loop ends (NotConvergedIterations).
    pub max_penalty: f64,
    /// Declare a term unreachable when a penalty increase shrank it by less than this ratio
    /// (in (0, 1); default None = never, the paper's method). See the module docs.
    pub unreachable_ratio: Option<f64>,
    /// Work budget per solve in gradient evaluations (default None = none): a deterministic
    /// bound on a solve's work, unlike `max_time`. An inner problem stops when the budget is
    /// spent (at most one PANOC iteration past it) and the solve ends NotConvergedIterations
    /// unless that inner problem converged to a feasible point.
    pub max_gradient_evaluations: Option<usize>,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            tolerance: 1e-4,
            stationarity_tolerance: f64::INFINITY,
            cap_stationarity_tolerance: f64::INFINITY,
            max_inner_iterations: 500,
            max_outer_iterations: 4,
            initial_penalty: 10.0,
            penalty_update_factor: 10.0,
            infeasibility_tolerance: 1e-3,
            lbfgs_memory: 10,
            max_time: None,
            method: Method::Penalty,
            initial_tolerance: None,
            tolerance_update_factor: 0.1,
            sufficient_decrease_coefficient: 0.25,
            max_penalty: f64::INFINITY,
            unreachable_ratio: None,
            max_gradient_evaluations: None,
        }
    }
}

impl Settings {
    /// Checks every field's range; errors name the offending field.
    pub fn validate(&self) -> Result<(), SolverError> {
        let bad = |what| Err(SolverError::InvalidSettings { what });
        if !(self.tolerance.is_finite() && self.tolerance > 0.0) {
            return bad("tolerance");
        }
        // Infinity is allowed (off); NaN and non-positive values are not.
        if self.stationarity_tolerance.is_nan() || self.stationarity_tolerance <= 0.0 {
            return bad("stationarity_tolerance");
        }
        if self.cap_stationarity_tolerance.is_nan() || self.cap_stationarity_tolerance <= 0.0 {
            return bad("cap_stationarity_tolerance");
        }
        if self.max_outer_iterations == 0 {
            return bad("max_outer_iterations");
        }
        if self.max_gradient_evaluations == Some(0) {
            return bad("max_gradient_evaluations");
        }
        if !(self.initial_penalty.is_finite() && self.initial_penalty > 0.0) {
            return bad("initial_penalty");
        }
        if !(self.penalty_update_factor.is_finite() && self.penalty_update_factor >= 1.0) {
            return bad("penalty_update_factor");
        }
        // Infinity is allowed (no cap); NaN and non-positive values are not.
        if self.max_penalty.is_nan() || self.max_penalty <= 0.0 {
            return bad("max_penalty");
        }
        if !(self.infeasibility_tolerance.is_finite() && self.infeasibility_tolerance >= 0.0) {
            return bad("infeasibility_tolerance");
        }
        if self
            .initial_tolerance
            .is_some_and(|t| !(t.is_finite() && t > 0.0))
        {
            return bad("initial_tolerance");
        }
        if self
            .unreachable_ratio
            .is_some_and(|r| !(r > 0.0 && r < 1.0))
        {
            return bad("unreachable_ratio");
        }
        if !(self.tolerance_update_factor > 0.0 && self.tolerance_update_factor <= 1.0) {
            return bad("tolerance_update_factor");
        }
        if !(self.sufficient_decrease_coefficient > 0.0
            && self.sufficient_decrease_coefficient <= 1.0)
        {
            return bad("sufficient_decrease_coefficient");
        }
        Ok(())
    }
}

/// Per-call options of [`OuterSolver::solve`]; `SolveOptions::default()` uses the settings.
#[derive(Debug, Clone, Copy, Default)]
pub struct SolveOptions<'a> {
    /// Penalty of the first inner problem (overrides `Settings::initial_penalty`).
    pub initial_penalty: Option<f64>,
    /// Initial multipliers y, length n_f (default zeros). Kept fixed by the penalty method.
    pub initial_multipliers: Option<&'a [f64]>,
    /// Absolute deadline (overrides `Settings::max_time`).
    pub deadline: Option<Instant>,
}

/// The complete solver workspace: PANOC cache, F, y and bookkeeping buffers, settings.
/// Built once with [`OuterSolver::new`]; `solve` allocates nothing.
#[derive(Debug, Clone)]
pub struct OuterSolver {
    n: usize,
    n_f: usize,
    settings: Settings,
    cache: PanocCache,
    f: Vec<f64>,
    f_prev: Vec<f64>,
    /// Violation depth of every term at the last inner solution (`Problem::depths`), and at
    /// the one before.
    depth: Vec<f64>,
    depth_prev: Vec<f64>,
    y: Vec<f64>,
    y_prev: Vec<f64>,
    unreachable: Vec<bool>,
    /// Per term: violated and fixed by the problem's data at the last inner solution
    /// (`Problem::fixed_terms`; filled only when a stall asks for evidence).
    fixed: Vec<bool>,
    c_held: Vec<f64>,
}

/// Alias: the solver *is* its workspace.
pub type Workspace = OuterSolver;

impl OuterSolver {
    /// Workspace for n variables and n_f penalised constraints (validates `settings`).
    pub fn new(n: usize, n_f: usize, settings: &Settings) -> Result<Self, SolverError> {
        settings.validate()?;
        Ok(OuterSolver {
            n,
            n_f,
            settings: *settings,
            cache: PanocCache::new(n, settings.lbfgs_memory),
            f: vec![0.0; n_f],
            f_prev: vec![0.0; n_f],
            depth: vec![0.0; n_f],
            depth_prev: vec![0.0; n_f],
            y: vec![0.0; n_f],
            y_prev: vec![0.0; n_f],
            unreachable: vec![false; n_f],
            fixed: vec![false; n_f],
            c_held: vec![0.0; n_f],
        })
    }

    /// Number of decision variables n.
    pub fn dim(&self) -> usize {
        self.n
    }

    /// Number of penalised constraints n_f.
    pub fn dim_f(&self) -> usize {
        self.n_f
    }

    /// Current settings.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// Replaces the settings (validated; `lbfgs_memory` cannot change after construction).
    pub fn set_settings(&mut self, settings: &Settings) -> Result<(), SolverError> {
        settings.validate()?;
        if settings.lbfgs_memory != self.settings.lbfgs_memory {
            return Err(SolverError::InvalidSettings {
                what: "lbfgs_memory (fixed at construction)",
            });
        }
        self.settings = *settings;
        Ok(())
    }

    /// Multipliers y after the last solve (ALM: updated; penalty: as given, default zeros).
    pub fn multipliers(&self) -> &[f64] {
        &self.y
    }

    /// Per penalised term: declared unreachable by the last solve (all false unless
    /// `Settings::unreachable_ratio` is set).
    pub fn unreachable(&self) -> &[bool] {
        &self.unreachable
    }

    /// The violation depth of every term at the z returned by the last solve
    /// (`Problem::depths`).
    pub fn depths(&self) -> &[f64] {
        &self.depth
    }

    /// F(z) at the z returned by the last solve.
    pub fn constraint_values(&self) -> &[f64] {
        &self.f
    }

    /// Solves min l(z) s.t. z in Z, F(z) = 0, warm-started from `z`; writes the solution
    /// (always inside the box, finite) into `z`.
    ///
    /// Errors (before any computation, `z` untouched): wrong lengths of z (1600),
    /// multipliers (1700), problem dimensions or bounds (2000); non-finite z or multipliers;
    /// invalid bounds or options. Failures during the solve are reported in
    /// `Report::exit_status`. Allocates nothing.
    pub fn solve<P: Problem>(
        &mut self,
        problem: &mut P,
        z: &mut [f64],
        opts: &SolveOptions,
    ) -> Result<Report, SolverError> {
        let start = Instant::now();
        self.validate_inputs(problem, z, opts)?;
        let s = self.settings;
        let deadline = opts
            .deadline
            .or_else(|| s.max_time.and_then(|d| start.checked_add(d)));
        let mut c = opts.initial_penalty.unwrap_or(s.initial_penalty);
        match opts.initial_multipliers {
            Some(y0) => self.y.copy_from_slice(y0),
            None => self.y.fill(0.0),
        }
        let mut tol = s
            .initial_tolerance
            .map_or(s.tolerance, |t| t.max(s.tolerance));
        let mut report = initial_report(c);
        self.reset_unreachable(problem);
        let mut prev_f_inf = self.initial_violation(problem, z);
        let mut prev_stuck = false;
        // Whether c was increased before the current inner problem.
        let mut raised = false;
        for k in 0..s.max_outer_iterations {
            let inner = PanocSettings {
                tolerance: tol,
                stationarity_tolerance: if c >= s.max_penalty {
                    s.stationarity_tolerance.min(s.cap_stationarity_tolerance)
                } else {
                    s.stationarity_tolerance
                },
                max_iterations: s.max_inner_iterations,
                max_gradient_evaluations: s.max_gradient_evaluations.map_or(usize::MAX, |b| {
                    b.saturating_sub(report.num_grad_evaluations)
                }),
            };
            let rep = panoc_solve(problem, &self.y, c, z, &mut self.cache, &inner, deadline)?;
            let finite = self.record_inner(problem, z, &rep, c, &mut report);
            if !finite || rep.exit_status == ExitStatus::NotConvergedNotFiniteComputation {
                report.exit_status = ExitStatus::NotConvergedNotFiniteComputation;
                break;
            }
            if rep.exit_status == ExitStatus::NotConvergedOutOfTime {
                report.exit_status = ExitStatus::NotConvergedOutOfTime;
                break;
            }
            let reach = self.feasibility(raised, c, &mut report, &mut prev_f_inf);
            let f_inf = reach.worst;
            if reach.newly {
                problem.hold_penalties(&self.c_held);
            }
            if s.method == Method::AugmentedLagrangian {
                report.delta_y_norm_over_c = self.update_multipliers(problem, z, c);
            }
            let feasible = f_inf <= s.infeasibility_tolerance;
            let last = k + 1 == s.max_outer_iterations;
            let progress = Progress {
                rep: &rep,
                tol,
                c,
                f_inf,
                prev_f_inf,
                last,
                prev_stuck,
                raised,
                depth_sums: reach.sums,
                f_reach: reach.f_max,
                infeasible: false,
            };
            let stopped = k > 0 && progress.stopped_moving(&s);
            if stopped {
                problem.fixed_terms(&self.depth, &mut self.fixed);
            }
            let progress = Progress {
                infeasible: stopped && self.evidence(&progress),
                ..progress
            };
            if let Some(status) = stop_status(&s, &progress, &report, deadline) {
                report.exit_status = status;
                break;
            }
            prev_stuck = progress.stuck(&s);
            (c, raised) = next_penalty(&s, c, feasible, f_inf, prev_f_inf);
            prev_f_inf = f_inf;
            tol = if feasible {
                s.tolerance
            } else {
                (tol * s.tolerance_update_factor).max(s.tolerance)
            };
        }
        report.solve_time = start.elapsed();
        Ok(report)
    }

    /// Whether a violation that stopped moving is infeasibility rather than a stalled inner
    /// solver: a term the inputs cannot move is violated (declared unreachable, or fixed by
    /// the initial state: `Problem::fixed_terms`), or the reachable violation is deeper than
    /// [`INFEASIBLE_DEPTH`] infeasibility tolerances, in depth and in F alike. (A stall without
    /// either was, on the audited formation, the penalty method stopping short of a feasible
    /// plan that IPOPT reached from the same point: those end NotConvergedIterations.)
    fn evidence(&self, p: &Progress<'_>) -> bool {
        let s = &self.settings;
        let tol = s.infeasibility_tolerance;
        // The pure penalty method at its cap stalls short of a feasible plan (its violation
        // is bounded below by ~1/c): depth alone is evidence only after a raise, or for the
        // augmented Lagrangian, whose multipliers keep pushing at the cap.
        // The penalised value must be as deep as the depth says: at the corner of a cylinder
        // (near both its radius and its vertical edge) the product form's F is the product of
        // two small depths, its gradient vanishes, and the penalty stalls on a plan that an
        // exact solver moves out (swap:600-604: 5-50 mm deep, F below 1e-3, IPOPT 0).
        let pushed = p.raised || s.method == Method::AugmentedLagrangian;
        let deep = INFEASIBLE_DEPTH * tol;
        if pushed && p.f_inf > deep && p.f_reach > deep {
            return true;
        }
        let held = self.unreachable.iter().zip(&self.fixed);
        self.depth
            .iter()
            .zip(held)
            .any(|(&d, (&u, &x))| d > tol && (u || x))
    }

    /// Clears the unreachable marks (and the held penalties) of the previous solve.
    fn reset_unreachable<P: Problem>(&mut self, problem: &mut P) {
        self.unreachable.fill(false);
        if self.settings.unreachable_ratio.is_some() {
            self.c_held.fill(0.0);
            problem.hold_penalties(&self.c_held);
        }
    }

    /// The feasibility measure before the first inner problem: ||F||_inf at the initial
    /// guess for the augmented Lagrangian (which compares the first inner problem with it, so
    /// a violation the first inner problem did not reduce raises c at once), else infinity.
    fn initial_violation<P: Problem>(&mut self, problem: &mut P, z: &[f64]) -> f64 {
        if self.settings.method != Method::AugmentedLagrangian {
            return f64::INFINITY;
        }
        problem.constraints(z, &mut self.f_prev);
        problem.depths(z, &self.f_prev, &mut self.depth_prev);
        self.depth_prev.iter().fold(0.0f64, |a, &b| a.max(b))
    }

    /// Adds an inner problem's counts to `report`, evaluates F at its solution into `self.f`
    /// with the cost and the norms of F; returns whether cost and ||F||_2 are finite.
    fn record_inner<P: Problem>(
        &mut self,
        problem: &mut P,
        z: &[f64],
        rep: &PanocReport,
        c: f64,
        report: &mut Report,
    ) -> bool {
        report.num_outer_iterations += 1;
        report.num_inner_iterations += rep.iterations;
        report.num_psi_evaluations += rep.num_psi;
        report.num_grad_evaluations += rep.num_grad;
        report.last_problem_norm_fpr = rep.norm_fpr;
        report.penalty = c;

        report.cost = problem.constraints(z, &mut self.f);
        let (mut f2, mut f_all) = (0.0, 0.0f64);
        for &fi in &self.f {
            f2 += fi * fi;
            f_all = f_all.max(fi.abs());
        }
        let f2 = f2.sqrt();
        report.f2_norm = f2;
        report.f_inf_norm = f_all;
        problem.depths(z, &self.f, &mut self.depth);
        let tol = self.settings.infeasibility_tolerance;
        report.max_depth = self.depth.iter().fold(0.0f64, |a, &b| a.max(b));
        report.num_violated = self.depth.iter().filter(|&&d| d > tol).count();
        report.cost.is_finite() && f2.is_finite()
    }

    /// The augmented-Lagrangian multiplier update (unreachable terms keep their multiplier);
    /// returns ||y_new - y_old||_2 / c.
    fn update_multipliers<P: Problem>(&mut self, problem: &mut P, z: &[f64], c: f64) -> f64 {
        self.y_prev.copy_from_slice(&self.y);
        problem.update_multipliers(z, &self.f, c, &mut self.y);
        let mut dy2 = 0.0;
        for ((y, &yp), &u) in self.y.iter_mut().zip(&self.y_prev).zip(&self.unreachable) {
            if u {
                *y = yp;
            }
            dy2 += (*y - yp) * (*y - yp);
        }
        dy2.sqrt() / c
    }

    /// After an inner problem (F in `self.f`, the previous one in `self.f_prev`): declares
    /// terms unreachable when the penalty was just raised and they did not shrink enough,
    /// then returns the worst depth over the remaining terms (with their sums and largest F,
    /// [`Reachable`]) and sets `prev` to the previous worst depth over the same terms (so the
    /// penalty update compares like with like). A term declared unreachable keeps the penalty c
    /// it has now (`c_held`).
    fn feasibility(
        &mut self,
        raised: bool,
        c: f64,
        report: &mut Report,
        prev: &mut f64,
    ) -> Reachable {
        let tol = self.settings.infeasibility_tolerance;
        let ratio = self.settings.unreachable_ratio;
        let mut now = 0.0f64;
        let mut before = 0.0f64;
        let (mut sum_now, mut sum_before) = (0.0, 0.0);
        let mut f_reach = 0.0f64;
        let mut count = 0;
        let mut newly = false;
        let held = self.c_held.iter_mut();
        let depths = self.depth.iter().zip(&self.depth_prev);
        for ((((u, &fi), &fp), ch), (&di, &dp)) in self
            .unreachable
            .iter_mut()
            .zip(&self.f)
            .zip(&self.f_prev)
            .zip(held)
            .zip(depths)
        {
            // Only a term clearly violated (10 x the tolerance) before and after the increase:
            // a term that has just become active has not been pushed on yet, and near the
            // tolerance an inner problem at a large c may stop before it moves a term.
            if let (Some(r), true, false) = (ratio, raised, *u) {
                if fp > 10.0 * tol && fi > 10.0 * tol && fi > r * fp {
                    *u = true;
                    *ch = c;
                    newly = true;
                }
            }
            if *u {
                count += usize::from(di > tol);
            } else {
                now = now.max(di);
                before = before.max(dp);
                sum_now += di;
                sum_before += dp;
                f_reach = f_reach.max(fi);
            }
        }
        if prev.is_finite() {
            *prev = before;
        }
        report.num_unreachable = count;
        self.f_prev.copy_from_slice(&self.f);
        self.depth_prev.copy_from_slice(&self.depth);
        Reachable {
            worst: now,
            sums: [sum_now, sum_before],
            f_max: f_reach,
            newly,
        }
    }

    fn validate_inputs<P: Problem>(
        &self,
        problem: &P,
        z: &[f64],
        opts: &SolveOptions,
    ) -> Result<(), SolverError> {
        check_len(problem.dim(), self.n, "problem dimension n")?;
        check_len(problem.dim_f(), self.n_f, "problem constraint count n_f")?;
        let (lo, hi) = (problem.lower(), problem.upper());
        check_len(lo.len(), self.n, "lower bound")?;
        check_len(hi.len(), self.n, "upper bound")?;
        if let Some(index) = lo.iter().position(|x| x.is_nan() || *x == f64::INFINITY) {
            return Err(SolverError::NotFinite {
                what: "lower bound",
                index,
            });
        }
        if let Some(index) = hi
            .iter()
            .position(|x| x.is_nan() || *x == f64::NEG_INFINITY)
        {
            return Err(SolverError::NotFinite {
                what: "upper bound",
                index,
            });
        }
        if lo.iter().zip(hi).any(|(l, h)| l > h) {
            return Err(SolverError::InvalidSettings {
                what: "box bounds (lower > upper)",
            });
        }
        check_len(z.len(), self.n, WHAT_INITIAL_GUESS)?;
        check_finite(z, WHAT_INITIAL_GUESS)?;
        if let Some(y0) = opts.initial_multipliers {
            check_len(y0.len(), self.n_f, WHAT_INITIAL_MULTIPLIERS)?;
            check_finite(y0, WHAT_INITIAL_MULTIPLIERS)?;
        }
        if opts
            .initial_penalty
            .is_some_and(|c0| !(c0.is_finite() && c0 > 0.0))
        {
            return Err(SolverError::InvalidSettings {
                what: "initial_penalty",
            });
        }
        Ok(())
    }
}

/// The report before the first inner problem.
fn initial_report(c: f64) -> Report {
    Report {
        exit_status: ExitStatus::NotConvergedIterations,
        num_outer_iterations: 0,
        num_inner_iterations: 0,
        last_problem_norm_fpr: f64::INFINITY,
        delta_y_norm_over_c: 0.0,
        f2_norm: 0.0,
        f_inf_norm: 0.0,
        num_unreachable: 0,
        num_violated: 0,
        max_depth: 0.0,
        cost: f64::NAN,
        penalty: c,
        solve_time: Duration::ZERO,
        num_psi_evaluations: 0,
        num_grad_evaluations: 0,
    }
}

/// At the penalty cap, near the tolerance ([`CAP_NEAR`]) and after an inner problem that
/// converged, the outer loop goes on while ||F||_inf shrinks by at least this share: the
/// multiplier updates still make progress at a fixed c. Elsewhere the cap keeps the factor-4
/// test that raises c below it. (With the factor-4 test everywhere, steps at the cap with
/// ||F||_inf of 2-5e-3 stopped NotConverged after two outer iterations; docs/solver.md has the
/// campaign figures.)
const CAP_PROGRESS: f64 = 0.1;
/// "Near the tolerance" for [`CAP_PROGRESS`]: ||F||_inf at most this many infeasibility
/// tolerances.
const CAP_NEAR: f64 = 10.0;
/// The reachable terms (not declared unreachable) after an inner problem.
struct Reachable {
    /// Their worst depth.
    worst: f64,
    /// The sum of their depths now, and before this inner problem.
    sums: [f64; 2],
    /// Their largest penalised value F.
    f_max: f64,
    /// Whether a term was newly declared unreachable.
    newly: bool,
}

/// A penalty increase that shrinks the violation of the reachable terms by less than this
/// share of it has stopped moving it: the solve is infeasible.
const INFEASIBLE_STALL: f64 = 0.9;
/// A violation that stopped moving deeper than this many infeasibility tolerances is taken as
/// infeasibility even without a violated fixed or unreachable term ([`OuterSolver::evidence`]).
const INFEASIBLE_DEPTH: f64 = 5.0;

/// Where the outer loop stands after an inner problem (for [`stop_status`]).
struct Progress<'a> {
    rep: &'a PanocReport,
    /// Inner tolerance of this inner problem.
    tol: f64,
    c: f64,
    /// ||F||_inf over the reachable terms now, and before this inner problem.
    f_inf: f64,
    prev_f_inf: f64,
    /// Whether this was the last allowed inner problem.
    last: bool,
    /// Whether the previous inner problem was [`Progress::stuck`] too.
    prev_stuck: bool,
    /// Whether c was raised before this inner problem.
    raised: bool,
    /// The sum of the reachable terms' depths now and before this inner problem.
    depth_sums: [f64; 2],
    /// The largest penalised value F over the reachable terms.
    f_reach: f64,
    /// Whether this inner problem established infeasibility: the violation stopped moving and
    /// [`OuterSolver::evidence`] says it is not a stalled inner solver.
    infeasible: bool,
}

impl Progress<'_> {
    /// Infeasible, and the last outer update no longer moves the violation: at the penalty
    /// cap it shrank by less than the cap's stall test asks, or a penalty increase shrank
    /// neither its worst depth nor the sum of depths by the share [`INFEASIBLE_STALL`] leaves.
    fn stopped_moving(&self, s: &Settings) -> bool {
        if self.f_inf <= s.infeasibility_tolerance || !self.prev_f_inf.is_finite() {
            return false;
        }
        let at_cap = self.c >= s.max_penalty && self.f_inf > self.keep(s) * self.prev_f_inf;
        // Both the worst depth and the sum: a worst term the inputs can hardly move (at
        // j = 3) must not end the solve while the other violated terms still shrink.
        let [sum, prev_sum] = self.depth_sums;
        let raise_stalled =
            self.f_inf > INFEASIBLE_STALL * self.prev_f_inf && sum > INFEASIBLE_STALL * prev_sum;
        at_cap || (self.raised && raise_stalled)
    }

    /// The share of the previous violation this inner problem had to get below at the cap.
    fn keep(&self, s: &Settings) -> f64 {
        let near = self.f_inf <= CAP_NEAR * s.infeasibility_tolerance
            && self.rep.exit_status == ExitStatus::Converged;
        if near {
            1.0 - CAP_PROGRESS
        } else {
            s.sufficient_decrease_coefficient
        }
    }

    /// Feasible, at the final inner tolerance, and the inner problem still did not converge:
    /// the next inner problem (same c, multipliers that barely move) would continue the same
    /// minimisation.
    fn stuck(&self, s: &Settings) -> bool {
        self.f_inf <= s.infeasibility_tolerance
            && self.tol <= s.tolerance
            && self.rep.exit_status != ExitStatus::Converged
    }
}

/// Whether the outer loop stops after this inner problem, and with which status.
fn stop_status(
    s: &Settings,
    p: &Progress<'_>,
    report: &Report,
    deadline: Option<Instant>,
) -> Option<ExitStatus> {
    let feasible = p.f_inf <= s.infeasibility_tolerance;
    let inner_ok = p.rep.exit_status == ExitStatus::Converged && p.tol <= s.tolerance;
    if feasible && inner_ok {
        return Some(if report.num_unreachable == 0 {
            ExitStatus::Converged
        } else {
            ExitStatus::ConvergedUnreachable
        });
    }
    // Infeasibility established: this inner problem's plan is the least-violating one found.
    if p.infeasible {
        return Some(ExitStatus::Infeasible);
    }
    // At the penalty cap without progress, more outer iterations cannot help (some
    // constraint cannot be met): stop early.
    let stalled = p.c >= s.max_penalty && p.f_inf > p.keep(s) * p.prev_f_inf;
    // Feasible but the inner problem did not converge twice in a row: a third run of the same
    // minimisation is where single MPC steps spent 1,500 PANOC iterations (10 outer x 150).
    let spent = s
        .max_gradient_evaluations
        .is_some_and(|b| report.num_grad_evaluations >= b);
    if p.last || stalled || spent || (p.prev_stuck && p.stuck(s)) {
        return Some(ExitStatus::NotConvergedIterations);
    }
    if deadline.is_some_and(|t| Instant::now() >= t) {
        return Some(ExitStatus::NotConvergedOutOfTime);
    }
    None
}

/// The penalty of the next inner problem and whether it was raised: the penalty method
/// raises c while infeasible, the augmented Lagrangian only on insufficient decrease of
/// ||F||_inf; never above `max_penalty`.
fn next_penalty(s: &Settings, c: f64, feasible: bool, f_inf: f64, prev_f_inf: f64) -> (f64, bool) {
    if feasible {
        return (c, false);
    }
    let increase = match s.method {
        Method::Penalty => true,
        Method::AugmentedLagrangian => f_inf > s.sufficient_decrease_coefficient * prev_f_inf,
    };
    if increase && c < s.max_penalty {
        ((c * s.penalty_update_factor).min(s.max_penalty), true)
    } else {
        (c, false)
    }
}

#[cfg(test)]
mod tests {
    use super::super::panoc::LS_MAX_TRIALS;
    use super::super::testutil::in_box;
    use super::super::testutil::{HalfPlane, HalfPlaneStuck, Poisoned, Restless, Rosenbrock};
    use super::*;

    fn dist_to_opt(z: &[f64]) -> f64 {
        ((z[0] - 1.0).powi(2) + z[1].powi(2)).sqrt()
    }

    /// HalfPlane from (0, 0) with `settings`: the report and the final iterate.
    fn solve_half_plane(settings: &Settings) -> (Report, [f64; 2]) {
        let mut solver = OuterSolver::new(2, 1, settings).unwrap();
        let mut z = [0.0, 0.0];
        let rep = solver
            .solve(&mut HalfPlane::new(), &mut z, &SolveOptions::default())
            .unwrap();
        (rep, z)
    }

    /// Rosenbrock on [-2, hi[0]] x [-2, hi[1]] from the classic start (-1.2, 1): the report
    /// and the final iterate.
    fn solve_rosenbrock(settings: &Settings, hi: [f64; 2]) -> (Report, [f64; 2]) {
        let mut solver = OuterSolver::new(2, 0, settings).unwrap();
        let mut p = Rosenbrock {
            lo: [-2.0, -2.0],
            hi,
        };
        let mut z = [-1.2, 1.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert!(in_box(&z, &p.lo, &p.hi));
        (rep, z)
    }

    #[test]
    fn penalty_method_half_plane() {
        let settings = Settings {
            max_outer_iterations: 6,
            ..Settings::default()
        };
        let mut solver = OuterSolver::new(2, 1, &settings).unwrap();
        let mut p = HalfPlane::new();
        let mut z = [0.0, 0.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged, "{rep:?}");
        assert!(rep.f_inf_norm <= settings.infeasibility_tolerance);
        assert!((rep.f2_norm - rep.f_inf_norm).abs() < 1e-15);
        // Quadratic penalty: violation 2 / (1 + 2c) at c = 1000, distance ~ sqrt(2) c t.
        assert_eq!(rep.penalty, 1000.0);
        assert_eq!(rep.num_outer_iterations, 3);
        assert!(dist_to_opt(&z) < 2e-3, "{z:?}");
        assert_eq!(rep.delta_y_norm_over_c, 0.0);
        assert!(solver.multipliers().iter().all(|&y| y == 0.0));
        assert!((rep.cost - ((z[0] - 2.0).powi(2) + (z[1] - 1.0).powi(2))).abs() < 1e-14);
        assert!(rep.last_problem_norm_fpr <= settings.tolerance);
        assert!(in_box(&z, &p.lo, &p.hi));
    }

    #[test]
    fn augmented_lagrangian_half_plane() {
        let settings = Settings {
            method: Method::AugmentedLagrangian,
            max_outer_iterations: 10,
            tolerance: 1e-6,
            infeasibility_tolerance: 1e-5,
            ..Settings::default()
        };
        let mut solver = OuterSolver::new(2, 1, &settings).unwrap();
        let mut p = HalfPlane::new();
        let mut z = [0.0, 0.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged, "{rep:?}");
        assert!(rep.f_inf_norm <= 1e-5);
        assert!(dist_to_opt(&z) < 1e-4, "{z:?}");
        // The multiplier of F at the optimum is 2.
        assert!(
            (solver.multipliers()[0] - 2.0).abs() < 1e-3,
            "{:?}",
            solver.multipliers()
        );
        assert!(rep.delta_y_norm_over_c > 0.0);
        assert!(rep.penalty <= 1000.0);
        // Warm start with the multipliers: converges in one outer iteration.
        let y = [solver.multipliers()[0]];
        let opts = SolveOptions {
            initial_multipliers: Some(&y),
            initial_penalty: Some(rep.penalty),
            ..SolveOptions::default()
        };
        let rep2 = solver.solve(&mut p, &mut z, &opts).unwrap();
        assert_eq!(rep2.exit_status, ExitStatus::Converged);
        assert_eq!(rep2.num_outer_iterations, 1);
    }

    #[test]
    fn unreachable_terms_are_set_aside() {
        for method in [Method::AugmentedLagrangian, Method::Penalty] {
            let base = Settings {
                method,
                max_outer_iterations: 10,
                ..Settings::default()
            };
            // Without the option the stuck term (0.5 whatever z) stops moving after a penalty
            // increase, 500 tolerances deep: the solve ends Infeasible there, with the
            // violation left in the report, instead of running the ladder to the last outer
            // iteration.
            let mut plain = OuterSolver::new(2, 2, &base).unwrap();
            let mut p = HalfPlaneStuck::new();
            let mut z = [0.0, 0.0];
            let rep = plain
                .solve(&mut p, &mut z, &SolveOptions::default())
                .unwrap();
            assert_eq!(rep.exit_status, ExitStatus::Infeasible, "{rep:?}");
            assert!(rep.num_outer_iterations <= 4, "{rep:?}");
            assert_eq!(rep.num_unreachable, 0);
            // The stuck term, and for the pure penalty method the half-plane term too (its
            // violation is 2 / (1 + 2c) at c = 100).
            assert!(rep.num_violated >= 1, "{rep:?}");
            assert!((plain.depths()[1] - 0.5).abs() < 1e-3, "{rep:?}");
            assert!((rep.max_depth - 0.5).abs() < 1e-3, "{rep:?}");
            assert!(rep.penalty <= 1000.0, "{rep:?}");
            assert!(plain.unreachable().iter().all(|&u| !u));

            let settings = Settings {
                unreachable_ratio: Some(0.5),
                ..base
            };
            let mut solver = OuterSolver::new(2, 2, &settings).unwrap();
            let mut z = [0.0, 0.0];
            let rep = solver
                .solve(&mut p, &mut z, &SolveOptions::default())
                .unwrap();
            assert_eq!(rep.exit_status, ExitStatus::ConvergedUnreachable, "{rep:?}");
            assert_eq!(rep.num_unreachable, 1);
            assert_eq!(solver.unreachable(), &[false, true]);
            let f = solver.constraint_values();
            assert!(f[0] <= settings.infeasibility_tolerance, "{f:?}");
            assert!((f[1] - 0.5).abs() < 1e-3, "{f:?}");
            // The true ||F||_inf is reported, unreachable term included.
            assert_eq!(rep.f_inf_norm, f[1]);
            assert!(rep.num_outer_iterations <= 5, "{rep:?}");
            assert!(rep.penalty <= 1e4, "{rep:?}");
            // The reachable part is solved about as if the stuck term were absent.
            assert!(dist_to_opt(&z) < 0.05, "{z:?}");
            if method == Method::AugmentedLagrangian {
                assert!((solver.multipliers()[0] - 2.0).abs() < 0.1);
                // The unreachable term's multiplier is held, not driven up: two updates at
                // c = 10 (ALM keeps c after the first inner problem), then frozen.
                let y = solver.multipliers();
                assert!(y[1] <= 2.0 * (2.0 * 10.0 * 0.5005), "{y:?}");
            }
        }
        let bad = Settings {
            unreachable_ratio: Some(1.0),
            ..Settings::default()
        };
        assert!(OuterSolver::new(2, 2, &bad).is_err());
    }

    #[test]
    fn tolerance_schedule() {
        let settings = Settings {
            initial_tolerance: Some(1e-1),
            tolerance_update_factor: 0.1,
            tolerance: 1e-6,
            max_outer_iterations: 8,
            ..Settings::default()
        };
        let mut solver = OuterSolver::new(2, 1, &settings).unwrap();
        let mut p = HalfPlane::new();
        let mut z = [0.0, 0.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged, "{rep:?}");
        assert!(rep.last_problem_norm_fpr <= 1e-6);
        assert!(rep.f_inf_norm <= 1e-3);
        assert!(dist_to_opt(&z) < 2e-3);
    }

    #[test]
    fn outer_iteration_cap() {
        let settings = Settings {
            max_outer_iterations: 2,
            ..Settings::default()
        };
        let mut solver = OuterSolver::new(2, 1, &settings).unwrap();
        let mut z = [0.0, 0.0];
        let rep = solver
            .solve(&mut HalfPlane::new(), &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedIterations);
        assert_eq!(rep.num_outer_iterations, 2);
        assert_eq!(rep.penalty, 100.0);
        assert!(rep.f_inf_norm > 1e-3);
    }

    /// The budget counts over every inner problem of a solve: the solve stops within one
    /// PANOC iteration of it, NotConvergedIterations, after fewer outer iterations; a budget
    /// it does not reach changes nothing.
    #[test]
    fn gradient_budget_spans_the_outer_loop() {
        let solve = |budget: Option<usize>| {
            solve_half_plane(&Settings {
                max_outer_iterations: 8,
                max_gradient_evaluations: budget,
                ..Settings::default()
            })
        };
        let (free, z_free) = solve(None);
        assert!(free.num_outer_iterations >= 3, "{free:?}");
        let (roomy, z_roomy) = solve(Some(free.num_grad_evaluations));
        assert_eq!(
            (roomy.exit_status, roomy.num_grad_evaluations, z_roomy),
            (free.exit_status, free.num_grad_evaluations, z_free)
        );
        let budget = free.num_grad_evaluations / 2;
        let (capped, z) = solve(Some(budget));
        assert_eq!(
            capped.exit_status,
            ExitStatus::NotConvergedIterations,
            "{capped:?}"
        );
        assert!(
            capped.num_outer_iterations < free.num_outer_iterations,
            "{capped:?}"
        );
        let used = capped.num_grad_evaluations;
        assert!(
            used >= budget && used < budget + LS_MAX_TRIALS + 1,
            "{capped:?}"
        );
        assert!(z.iter().all(|v| v.is_finite()));
    }

    /// At the penalty cap (here c = 1e5 from the start) gamma ~ 1 / (4 c): from (0, 0) the
    /// residual test lets the solve "converge" on the constraint line 0.3 or more from the
    /// optimum (1, 0), the cost gradient there still of order 1. `cap_stationarity_tolerance`
    /// makes the inner problem at the cap run on to the optimum; below the cap it changes
    /// nothing. (At c = 1e6 PANOC's stall test ends that valley walk first: the limit of a
    /// first-order method at a large penalty, docs/solver.md.)
    #[test]
    fn cap_stationarity_runs_the_inner_problem_at_the_cap_to_the_optimum() {
        let solve = |max_penalty: f64, cap_stat: f64| {
            solve_half_plane(&Settings {
                initial_penalty: 1e5,
                max_penalty,
                cap_stationarity_tolerance: cap_stat,
                ..Settings::default()
            })
        };
        let (plain, z) = solve(1e5, f64::INFINITY);
        assert_eq!(plain.exit_status, ExitStatus::Converged, "{plain:?}");
        assert!(dist_to_opt(&z) > 0.3, "{z:?}");
        let (strict, z) = solve(1e5, 1e-3);
        assert_eq!(strict.exit_status, ExitStatus::Converged, "{strict:?}");
        assert!(dist_to_opt(&z) < 1e-3, "{z:?}");
        // Below the cap (no cap at all) the setting is inert.
        let (a, za) = solve(f64::INFINITY, f64::INFINITY);
        let (b, zb) = solve(f64::INFINITY, 1e-3);
        assert_eq!((a.num_grad_evaluations, za), (b.num_grad_evaluations, zb));
    }

    #[test]
    fn time_limit() {
        let settings = Settings {
            max_inner_iterations: usize::MAX,
            max_time: Some(Duration::from_millis(15)),
            // The residual of Restless never reaches zero: only the deadline can stop it.
            tolerance: 1e-300,
            ..Settings::default()
        };
        let mut solver = OuterSolver::new(1, 0, &settings).unwrap();
        let mut p = Restless::new(Duration::from_micros(200));
        let mut z = [0.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedOutOfTime);
        assert!(rep.solve_time < Duration::from_millis(15 + 200), "{rep:?}");
        assert!(z[0].is_finite());
        // Deadline override of "now".
        let opts = SolveOptions {
            deadline: Some(Instant::now()),
            ..SolveOptions::default()
        };
        let mut p = Rosenbrock {
            lo: [-5.0; 2],
            hi: [5.0; 2],
        };
        let mut solver = OuterSolver::new(2, 0, &Settings::default()).unwrap();
        let mut z = [-1.2, 1.0];
        let rep = solver.solve(&mut p, &mut z, &opts).unwrap();
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedOutOfTime);
        assert_eq!(rep.num_inner_iterations, 0);
        assert_eq!(rep.num_outer_iterations, 1);
        assert!(in_box(&z, &p.lo, &p.hi));
    }

    /// ALM with the stuck term at `level`, marked fixed or not: the report.
    fn solve_stuck(level: f64, fixed: bool) -> (Report, OuterSolver) {
        let settings = Settings {
            method: Method::AugmentedLagrangian,
            max_outer_iterations: 10,
            ..Settings::default()
        };
        let mut solver = OuterSolver::new(2, 2, &settings).unwrap();
        let mut p = HalfPlaneStuck::with(level, fixed);
        let mut z = [0.0, 0.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        (rep, solver)
    }

    #[test]
    fn infeasible_needs_evidence_besides_the_stall() {
        // 3 tolerances deep and stuck: the stall alone (a penalty increase that no longer
        // moves it) is what a stalled inner solver also shows, so without evidence the solve
        // runs on and ends NotConvergedIterations, as before.
        let (rep, _) = solve_stuck(3e-3, false);
        assert_eq!(
            rep.exit_status,
            ExitStatus::NotConvergedIterations,
            "{rep:?}"
        );
        assert_eq!(rep.num_outer_iterations, 10, "{rep:?}");
        assert_eq!(rep.num_violated, 1, "{rep:?}");
        // The same term reported fixed (the MPC problem's j <= 2 terms): infeasible, and the
        // solve stops as soon as a penalty increase showed the stall.
        let (rep, solver) = solve_stuck(3e-3, true);
        assert_eq!(rep.exit_status, ExitStatus::Infeasible, "{rep:?}");
        // (The augmented Lagrangian raises c only on insufficient decrease.)
        assert!(rep.num_outer_iterations <= 4, "{rep:?}");
        assert_eq!(rep.num_violated, 1, "{rep:?}");
        assert!((rep.max_depth - 3e-3).abs() < 1e-3, "{rep:?}");
        // The reachable half-plane term is met: the plan is the least-violating one.
        assert!(solver.depths()[0] <= 1e-3, "{:?}", solver.depths());
        // Deeper than 5 tolerances: the depth is the evidence, fixed or not.
        let (rep, _) = solve_stuck(0.02, false);
        assert_eq!(rep.exit_status, ExitStatus::Infeasible, "{rep:?}");
        assert!(rep.num_outer_iterations <= 4, "{rep:?}");
    }

    #[test]
    fn penalty_is_capped() {
        let settings = Settings {
            max_outer_iterations: 6,
            max_penalty: 100.0,
            ..Settings::default()
        };
        let mut solver = OuterSolver::new(2, 1, &settings).unwrap();
        let mut p = HalfPlane::new();
        let mut z = [0.0, 0.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(rep.penalty, 100.0);
        // c = 10, 100, then one more inner problem at the cap shows no progress: stop.
        assert_eq!(rep.num_outer_iterations, 3);
        assert_eq!(rep.exit_status, ExitStatus::NotConvergedIterations);
        // Quadratic penalty at c = 100: violation 2 / (1 + 2c) of the half-plane constraint.
        assert!((rep.f_inf_norm - 2.0 / 201.0).abs() < 1e-3, "{rep:?}");
        let bad = Settings {
            max_penalty: 0.0,
            ..Settings::default()
        };
        assert!(OuterSolver::new(2, 1, &bad).is_err());
    }

    #[test]
    fn at_the_cap_the_multipliers_keep_going_while_they_make_progress() {
        // ALM at a fixed c on the half-plane: the violation shrinks by 1 / (1 + 2c) per outer
        // iteration (1/3 at c = 1): 2, 2/3, 2/9, 2/27. Less than the factor 4 that raises c,
        // but near the tolerance (within CAP_NEAR of it) that is progress enough: the loop
        // must not stop at the cap (the old rule stopped after the first inner problem).
        let settings = Settings {
            method: Method::AugmentedLagrangian,
            initial_penalty: 1.0,
            max_penalty: 1.0,
            max_outer_iterations: 30,
            infeasibility_tolerance: 0.1,
            tolerance: 1e-10,
            ..Settings::default()
        };
        let mut solver = OuterSolver::new(2, 1, &settings).unwrap();
        let mut p = HalfPlane::new();
        // From the unconstrained optimum (violation 2).
        let mut z = [2.0, 1.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(rep.exit_status, ExitStatus::Converged, "{rep:?}");
        assert_eq!(rep.penalty, 1.0);
        assert_eq!(rep.num_outer_iterations, 3, "{rep:?}");
        assert!((rep.f_inf_norm - 2.0 / 27.0).abs() < 1e-6, "{rep:?}");
        // Far from the tolerance the factor-4 test stays: at 1e-3 the same run stops after
        // the first inner problem (2/3 is not a quarter of 2).
        let far = Settings {
            infeasibility_tolerance: 1e-3,
            ..settings
        };
        let mut solver = OuterSolver::new(2, 1, &far).unwrap();
        let mut z = [2.0, 1.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(
            rep.exit_status,
            ExitStatus::NotConvergedIterations,
            "{rep:?}"
        );
        assert_eq!(rep.num_outer_iterations, 1, "{rep:?}");
    }

    #[test]
    fn feasible_but_unconverged_twice_stops() {
        // No constraints (always feasible) and 5 PANOC iterations per inner problem, far too
        // few for Rosenbrock at this tolerance: the loop stops after two such inner problems
        // instead of running all ten.
        let settings = Settings {
            method: Method::AugmentedLagrangian,
            max_outer_iterations: 10,
            max_inner_iterations: 5,
            tolerance: 1e-14,
            ..Settings::default()
        };
        let (rep, _) = solve_rosenbrock(&settings, [2.0, 2.0]);
        assert_eq!(
            rep.exit_status,
            ExitStatus::NotConvergedIterations,
            "{rep:?}"
        );
        assert_eq!(rep.num_outer_iterations, 2, "{rep:?}");
        assert_eq!(rep.num_inner_iterations, 10, "{rep:?}");
    }

    #[test]
    fn no_constraints_converges() {
        let settings = Settings {
            tolerance: 1e-10,
            ..Settings::default()
        };
        let (rep, z) = solve_rosenbrock(&settings, [0.5, 2.0]);
        assert_eq!(rep.exit_status, ExitStatus::Converged);
        assert_eq!(rep.num_outer_iterations, 1);
        assert!((z[0] - 0.5).abs() < 1e-12 && (z[1] - 0.25).abs() < 1e-4);
        assert_eq!(rep.f_inf_norm, 0.0);
    }

    #[test]
    fn non_finite_computation() {
        let mut solver = OuterSolver::new(2, 1, &Settings::default()).unwrap();
        let mut p = Poisoned {
            inner: HalfPlane::new(),
            poison: |z: &[f64]| z[0] > 0.5,
        };
        let mut z = [0.0, 0.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert!(in_box(&z, &p.inner.lo, &p.inner.hi));
        assert!(z[0] <= 0.5);
        assert!(rep.last_problem_norm_fpr.is_finite());
        let mut p = Poisoned {
            inner: HalfPlane::new(),
            poison: |_: &[f64]| true,
        };
        let mut z = [1.0, -9.0];
        let rep = solver
            .solve(&mut p, &mut z, &SolveOptions::default())
            .unwrap();
        assert_eq!(
            rep.exit_status,
            ExitStatus::NotConvergedNotFiniteComputation
        );
        assert_eq!(rep.exit_status.as_str(), "NotConvergedNotFiniteComputation");
        assert_eq!(z, [1.0, -5.0]);
    }

    #[test]
    fn input_errors() {
        let mut solver = OuterSolver::new(2, 1, &Settings::default()).unwrap();
        let mut p = HalfPlane::new();
        let none = SolveOptions::default();
        let e = solver.solve(&mut p, &mut [0.0; 3], &none).unwrap_err();
        assert_eq!(
            e,
            SolverError::WrongDimension {
                what: WHAT_INITIAL_GUESS,
                provided: 3,
                expected: 2
            }
        );
        assert_eq!(e.code(), 1600);
        let mut z = [0.0, f64::NAN];
        let e = solver.solve(&mut p, &mut z, &none).unwrap_err();
        assert_eq!(e.code(), 1600);
        assert!(matches!(e, SolverError::NotFinite { index: 1, .. }));
        assert!(z[1].is_nan(), "z untouched on error");
        let y = [1.0, 2.0];
        let opts = SolveOptions {
            initial_multipliers: Some(&y),
            ..SolveOptions::default()
        };
        let e = solver.solve(&mut p, &mut [0.0; 2], &opts).unwrap_err();
        assert_eq!(e.code(), 1700);
        assert!(e.to_string().contains("provided 2, expected 1"));
        let y = [f64::INFINITY];
        let opts = SolveOptions {
            initial_multipliers: Some(&y),
            ..SolveOptions::default()
        };
        let e = solver.solve(&mut p, &mut [0.0; 2], &opts).unwrap_err();
        assert_eq!(e.code(), 1700);
        let opts = SolveOptions {
            initial_penalty: Some(-1.0),
            ..SolveOptions::default()
        };
        let e = solver.solve(&mut p, &mut [0.0; 2], &opts).unwrap_err();
        assert_eq!(
            e,
            SolverError::InvalidSettings {
                what: "initial_penalty"
            }
        );
        // Problem/workspace mismatch.
        let mut small = OuterSolver::new(3, 1, &Settings::default()).unwrap();
        let e = small.solve(&mut p, &mut [0.0; 3], &none).unwrap_err();
        assert_eq!(e.code(), 2000);
        let mut bad_box = HalfPlane::new();
        bad_box.lo[0] = 6.0;
        let e = solver
            .solve(&mut bad_box, &mut [0.0; 2], &none)
            .unwrap_err();
        assert!(matches!(e, SolverError::InvalidSettings { .. }));
    }

    #[test]
    fn invalid_settings() {
        let bad = [
            Settings {
                tolerance: 0.0,
                ..Settings::default()
            },
            Settings {
                max_outer_iterations: 0,
                ..Settings::default()
            },
            Settings {
                initial_penalty: f64::NAN,
                ..Settings::default()
            },
            Settings {
                penalty_update_factor: 0.5,
                ..Settings::default()
            },
            Settings {
                initial_tolerance: Some(-1.0),
                ..Settings::default()
            },
            Settings {
                tolerance_update_factor: 2.0,
                ..Settings::default()
            },
            Settings {
                stationarity_tolerance: 0.0,
                ..Settings::default()
            },
            Settings {
                max_gradient_evaluations: Some(0),
                ..Settings::default()
            },
            Settings {
                cap_stationarity_tolerance: -1.0,
                ..Settings::default()
            },
            Settings {
                stationarity_tolerance: f64::NAN,
                ..Settings::default()
            },
        ];
        for s in &bad {
            assert!(matches!(
                OuterSolver::new(2, 1, s),
                Err(SolverError::InvalidSettings { .. })
            ));
        }
        let mut solver = OuterSolver::new(2, 1, &Settings::default()).unwrap();
        let s = Settings {
            lbfgs_memory: 3,
            ..Settings::default()
        };
        assert!(solver.set_settings(&s).is_err());
        let s = Settings {
            tolerance: 1e-6,
            ..Settings::default()
        };
        solver.set_settings(&s).unwrap();
        assert_eq!(solver.settings().tolerance, 1e-6);
    }

    #[test]
    fn repeated_solves_are_deterministic() {
        for method in [Method::Penalty, Method::AugmentedLagrangian] {
            let settings = Settings {
                method,
                max_outer_iterations: 6,
                ..Settings::default()
            };
            let mut solver = OuterSolver::new(2, 1, &settings).unwrap();
            let mut p = HalfPlane::new();
            let mut first: Option<([u64; 2], Report)> = None;
            for _ in 0..3 {
                let mut z = [-4.0, 3.0];
                let mut rep = solver
                    .solve(&mut p, &mut z, &SolveOptions::default())
                    .unwrap();
                rep.solve_time = Duration::ZERO;
                let bits = z.map(f64::to_bits);
                match &first {
                    None => first = Some((bits, rep)),
                    Some((b, r)) => {
                        assert_eq!(*b, bits);
                        assert_eq!(*r, rep);
                    }
                }
            }
        }
    }
}
