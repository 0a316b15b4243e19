//! The warm-start policy of an MPC loop, in one place: a [`Session`] owns a [`Solver`], the
//! previous solution and the carried dual warm start, and [`Session::solve_next`] picks the
//! starting point of each solve. The TCP server (one session per server), the C ABI
//! (`cnmpc_solve_next`, one session per handle) and `solve-stdin` all use it.
//!
//! Policy of [`Session::solve_next`], given [`NextStart`]:
//!
//! | primal start z0 | when | [`GuessSource`] |
//! |---|---|---|
//! | the caller's `initial_guess` | it is given | `Client` |
//! | the previous solution shifted by one step ([`shift_warm_start`]) | no guess, not `cold_start`, a previous solution exists | `Warm` |
//! | the cold-start guess ([`cold_start`]) | otherwise | `Cold` |
//!
//! Dual start (multipliers and penalty; only with `solver.warm_start_duals`, see
//! [`crate::dims::WARM_START_DUALS`]): the multipliers and penalty carried from the previous
//! solve are used unless the caller sends its own `initial_multipliers` (then those, with
//! `initial_penalty` or the settings' initial penalty) or `cold_start` is set (then zeros and
//! `initial_penalty` or the settings' initial penalty). An `initial_guess` alone keeps them: it
//! only replaces the primal starting point (OpEn's clients send one on every call).
//! `initial_penalty` alone replaces only the carried penalty.
//!
//! State changes: an error (wrong length, non-finite input, invalid penalty) changes nothing.
//! A solve that ends with a status other than `NotConvergedNotFiniteComputation` and whose
//! solution, multipliers and report are finite becomes the previous solution (and carries its
//! multipliers and penalty). After a panic inside the solver the solver is recreated (same
//! settings and threads) and the warm start is forgotten.

use crate::dims::NZ;
use crate::{cold_start, shift_warm_start, ExitStatus, Report, Solver, SolverError};
use std::ffi::CStr;
use std::panic::{self, AssertUnwindSafe};

/// Where the initial guess of a solve came from (reported as `initial_guess_source`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(i32)]
pub enum GuessSource {
    /// The caller's initial guess.
    Client = 0,
    /// The previous solution, shifted by one step.
    Warm = 1,
    /// The cold-start guess ([`cold_start`]): first solve, `cold_start`, or after a reset.
    Cold = 2,
}

impl GuessSource {
    /// Every source, in the order of their codes.
    pub const ALL: [GuessSource; 3] = [GuessSource::Client, GuessSource::Warm, GuessSource::Cold];

    /// The wire name followed by a NUL byte: the one place the names are written.
    fn name_nul(self) -> &'static str {
        match self {
            GuessSource::Client => "client\0",
            GuessSource::Warm => "warm\0",
            GuessSource::Cold => "cold\0",
        }
    }

    /// The wire name: "client", "warm" or "cold".
    pub fn as_str(self) -> &'static str {
        let s = self.name_nul();
        &s[..s.len() - 1]
    }

    /// [`GuessSource::as_str`] as a static C string.
    pub fn as_c_str(self) -> &'static CStr {
        CStr::from_bytes_with_nul(self.name_nul().as_bytes()).unwrap_or_default()
    }

    /// The code of the C ABI (`CNMPC_SOURCE_*`).
    pub fn code(self) -> i32 {
        self as i32
    }

    /// The source of a C ABI code, if it is one.
    pub fn from_code(code: i32) -> Option<GuessSource> {
        GuessSource::ALL.into_iter().find(|s| s.code() == code)
    }
}

/// How the next solve of a [`Session`] starts; `NextStart::default()` is "use the warm start".
#[derive(Debug, Clone, Copy, Default)]
pub struct NextStart<'a> {
    /// The primal starting point z0 (length [`NZ`]); None: the session's warm or cold start.
    /// Keeps the carried multipliers and penalty.
    pub initial_guess: Option<&'a [f64]>,
    /// Initial multipliers (length [`crate::dims::NF`]); replace the carried ones (and their
    /// penalty).
    pub initial_multipliers: Option<&'a [f64]>,
    /// Initial penalty (finite, > 0); None: the carried one, else the settings'.
    pub initial_penalty: Option<f64>,
    /// Forget the warm start: without a guess start from [`cold_start`]; in any case start
    /// from zero multipliers (or `initial_multipliers`) and `initial_penalty` or the settings'.
    pub cold_start: bool,
}

/// What [`Session::solve_next`] returns on success; the solution is [`Session::solution`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// The solver's report.
    pub report: Report,
    /// Where the primal starting point came from.
    pub source: GuessSource,
    /// Whether this solve became the session's warm start (see the module docs).
    pub accepted: bool,
}

/// A solver with the warm-start policy of an MPC loop (see the module docs). All memory is
/// allocated in [`Session::new`]; [`Session::solve_next`] allocates nothing.
pub struct Session {
    solver: Solver,
    /// The solution of the last successful `solve_next`.
    z: Vec<f64>,
    /// Scratch: the starting point of the solve in progress.
    trial: Vec<f64>,
    /// The warm start: the last accepted solution (unshifted).
    last: Vec<f64>,
    has_last: bool,
}

impl Default for Session {
    fn default() -> Self {
        Self::new()
    }
}

impl Session {
    /// A session with a new solver (generated settings) and no warm start.
    pub fn new() -> Session {
        Session::with_solver(Solver::new())
    }

    /// A session around `solver` (e.g. one with custom settings), with no previous solution.
    /// The solver's carried duals, if any, are kept.
    pub fn with_solver(solver: Solver) -> Session {
        Session {
            solver,
            z: vec![0.0; NZ],
            trial: vec![0.0; NZ],
            last: vec![0.0; NZ],
            has_last: false,
        }
    }

    /// The solver (settings, multipliers, constraint values and predicted states of the last
    /// solve).
    pub fn solver(&self) -> &Solver {
        &self.solver
    }

    /// The solver, mutable (e.g. to change settings). Solving through it directly does not
    /// change the session's previous solution.
    pub fn solver_mut(&mut self) -> &mut Solver {
        &mut self.solver
    }

    /// The solution z of the last successful [`Session::solve_next`] (length [`NZ`]; zeros
    /// before the first).
    pub fn solution(&self) -> &[f64] {
        &self.z
    }

    /// The stored (unshifted) previous solution the next warm start shifts, if any.
    pub fn warm_start(&self) -> Option<&[f64]> {
        self.has_last.then_some(&self.last[..])
    }

    /// Forgets the warm start, primal and dual: the next solve without a guess starts cold,
    /// and with a guess from zero multipliers and the settings' penalty.
    pub fn reset_warm_start(&mut self) {
        self.has_last = false;
        self.solver.reset_warm_start();
    }

    /// Solves for parameter `p` (length [`crate::dims::NP`]) from the start `start` picks
    /// (module docs); the solution is [`Session::solution`]. Errors change nothing (a caught
    /// solver panic is [`SolverError::Internal`], code 2000, after which the solver is
    /// recreated and the warm start forgotten).
    pub fn solve_next(&mut self, p: &[f64], start: &NextStart<'_>) -> Result<Step, SolverError> {
        let source = self.prepare_start(start)?;
        let carry = !start.cold_start && start.initial_multipliers.is_none();
        let solver = &mut self.solver;
        let trial = &mut self.trial;
        let result = panic::catch_unwind(AssertUnwindSafe(|| {
            solver.solve_from(
                p,
                trial,
                start.initial_penalty,
                start.initial_multipliers,
                carry,
            )
        }));
        let report = match result {
            Ok(result) => result?,
            Err(_) => {
                self.recover();
                return Err(SolverError::Internal {
                    what: "solver panicked",
                });
            }
        };
        std::mem::swap(&mut self.z, &mut self.trial);
        let accepted = self.acceptable(&report);
        if accepted {
            self.last.copy_from_slice(&self.z);
            self.has_last = true;
        }
        Ok(Step {
            report,
            source,
            accepted,
        })
    }

    /// Writes the primal starting point into `self.trial`.
    fn prepare_start(&mut self, start: &NextStart<'_>) -> Result<GuessSource, SolverError> {
        if let Some(guess) = start.initial_guess {
            crate::solver::status::check_len(
                guess.len(),
                NZ,
                crate::solver::status::WHAT_INITIAL_GUESS,
            )?;
            self.trial.copy_from_slice(guess);
            Ok(GuessSource::Client)
        } else if self.has_last && !start.cold_start {
            self.trial.copy_from_slice(&self.last);
            shift_warm_start(&mut self.trial);
            Ok(GuessSource::Warm)
        } else {
            cold_start(&mut self.trial);
            Ok(GuessSource::Cold)
        }
    }

    /// Whether a solve becomes the warm start: not a non-finite computation, and everything
    /// it reports (the TCP answer's numbers) finite.
    fn acceptable(&self, r: &Report) -> bool {
        let scalars = [
            r.last_problem_norm_fpr,
            r.delta_y_norm_over_c,
            r.f2_norm,
            r.f_inf_norm,
            r.cost,
            r.penalty,
        ];
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        r.exit_status != ExitStatus::NotConvergedNotFiniteComputation
            && finite(&scalars)
            && finite(&self.solver.family_violations())
            && finite(&self.z)
            && finite(self.solver.multipliers())
    }

    /// After a solver panic: a new solver with the same settings and threads, no warm start.
    fn recover(&mut self) {
        let settings = *self.solver.settings();
        let threads = self.solver.threads();
        self.solver = Solver::with_settings(settings).unwrap_or_else(|_| Solver::new());
        let _ = self.solver.set_threads(threads);
        self.has_last = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dims::{NA, NF, NP, NU, NX};

    /// The formation 1 m before a cylinder (an active obstacle if the problem has one).
    fn parameter(k: usize) -> Vec<f64> {
        let mut x0 = vec![0.0; NA * NX];
        let mut xr = vec![0.0; NA * NX];
        let mut up = vec![0.0; NA * NU];
        for i in 0..NA {
            let y = 0.5 * (i as f64 - (NA as f64 - 1.0) / 2.0) + 0.15;
            x0[i * NX..i * NX + 4].copy_from_slice(&[1.2 + 0.2 * k as f64, y, 1.0, 1.0]);
            xr[i * NX..i * NX + 3].copy_from_slice(&[6.0, y, 1.0]);
            up[i * NU..(i + 1) * NU].copy_from_slice(&crate::dims::U_REF);
        }
        let obstacles: Vec<[f64; crate::dims::NO]> = if crate::dims::M > 0 {
            vec![[3.0, 0.0, 1.0, 0.8, 10.0]]
        } else {
            Vec::new()
        };
        let mut p = vec![0.0; NP];
        assert!(crate::params::assemble(
            &mut p, &x0, &up, &xr, &obstacles, None
        ));
        p
    }

    /// A solver without time limit (deterministic).
    fn solver() -> Solver {
        let mut s = Solver::new();
        let mut settings = *s.settings();
        settings.max_time = None;
        s.set_settings(&settings).unwrap();
        s
    }

    fn bits(v: &[f64]) -> Vec<u64> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// The report without its wall-clock time.
    fn timeless(mut r: Report) -> Report {
        r.solve_time = std::time::Duration::ZERO;
        r
    }

    #[test]
    fn first_cold_then_shifted_warm_start() {
        let mut s = Session::with_solver(solver());
        let mut raw = solver();
        let mut z = vec![0.0; NZ];
        cold_start(&mut z);
        let step = s.solve_next(&parameter(0), &NextStart::default()).unwrap();
        assert_eq!(step.source, GuessSource::Cold);
        assert!(step.accepted);
        let r = raw.solve(&parameter(0), &mut z).unwrap();
        assert_eq!(timeless(step.report), timeless(r));
        assert_eq!(bits(s.solution()), bits(&z));
        assert_eq!(bits(s.warm_start().unwrap()), bits(&z));
        // Next step: the shifted solution with the carried duals, as the raw API does.
        let step = s.solve_next(&parameter(1), &NextStart::default()).unwrap();
        assert_eq!(step.source, GuessSource::Warm);
        shift_warm_start(&mut z);
        let r = raw.solve(&parameter(1), &mut z).unwrap();
        assert_eq!(timeless(step.report), timeless(r));
        assert_eq!(bits(s.solution()), bits(&z));
        assert_eq!(bits(s.solver().multipliers()), bits(raw.multipliers()));
    }

    #[test]
    fn a_guess_alone_keeps_the_carried_duals() {
        let mut s = Session::with_solver(solver());
        let mut raw = solver();
        let mut z = vec![0.0; NZ];
        cold_start(&mut z);
        s.solve_next(&parameter(0), &NextStart::default()).unwrap();
        raw.solve(&parameter(0), &mut z).unwrap();
        assert_eq!(
            s.solver().has_dual_warm_start(),
            crate::dims::WARM_START_DUALS
        );
        let mut guess = vec![0.0; NZ];
        cold_start(&mut guess);
        let start = NextStart {
            initial_guess: Some(&guess),
            ..NextStart::default()
        };
        let step = s.solve_next(&parameter(1), &start).unwrap();
        assert_eq!(step.source, GuessSource::Client);
        // The raw API with the carried duals (solve_with without multipliers).
        let mut z = guess.clone();
        let r = raw.solve(&parameter(1), &mut z).unwrap();
        assert_eq!(timeless(step.report), timeless(r));
        assert_eq!(bits(s.solution()), bits(&z));
        // ... which differs from a start with fresh duals when they are carried.
        let mut fresh = solver();
        let mut zf = vec![0.0; NZ];
        cold_start(&mut zf);
        fresh.solve(&parameter(0), &mut zf).unwrap();
        let mut zf = guess.clone();
        let rf = fresh
            .solve_from(&parameter(1), &mut zf, None, None, false)
            .unwrap();
        if crate::dims::WARM_START_DUALS && crate::dims::AUGMENTED_LAGRANGIAN {
            assert_ne!(timeless(rf), timeless(step.report));
        }
    }

    #[test]
    fn given_multipliers_and_cold_start_replace_the_carried_duals() {
        let mut guess = vec![0.0; NZ];
        cold_start(&mut guess);
        let y0 = vec![0.0; NF];
        for (start, expected) in [
            (
                NextStart {
                    initial_guess: Some(&guess),
                    initial_multipliers: Some(&y0),
                    ..NextStart::default()
                },
                GuessSource::Client,
            ),
            (
                NextStart {
                    cold_start: true,
                    ..NextStart::default()
                },
                GuessSource::Cold,
            ),
            (
                NextStart {
                    initial_guess: Some(&guess),
                    cold_start: true,
                    ..NextStart::default()
                },
                GuessSource::Client,
            ),
        ] {
            let mut s = Session::with_solver(solver());
            s.solve_next(&parameter(0), &NextStart::default()).unwrap();
            let step = s.solve_next(&parameter(1), &start).unwrap();
            assert_eq!(step.source, expected);
            assert!(step.accepted);
            // The raw API with the same history, from the same point without the carried
            // duals (zero multipliers, the settings' penalty).
            let mut raw = solver();
            let mut z = guess.clone();
            raw.solve(&parameter(0), &mut z).unwrap();
            let mut z = guess.clone();
            let r = raw
                .solve_from(&parameter(1), &mut z, None, None, false)
                .unwrap();
            assert_eq!(timeless(step.report), timeless(r), "{start:?}");
            assert_eq!(bits(s.solution()), bits(&z));
        }
    }

    #[test]
    fn errors_change_nothing_and_the_session_stays_usable() {
        let mut s = Session::with_solver(solver());
        s.solve_next(&parameter(0), &NextStart::default()).unwrap();
        let before = (bits(s.solution()), bits(s.warm_start().unwrap()));
        let duals = s.solver().has_dual_warm_start();
        let short = vec![0.0; NZ - 1];
        let mut nan = vec![0.0; NZ];
        nan[2] = f64::NAN;
        let y_short = vec![0.0; NF + 1];
        let mut bad_p = parameter(1);
        bad_p[0] = f64::INFINITY;
        let p = parameter(1);
        let cases: [(&[f64], NextStart, i32); 6] = [
            (&p[1..], NextStart::default(), 3003),
            (&bad_p, NextStart::default(), 3003),
            (
                &p,
                NextStart {
                    initial_guess: Some(&short),
                    ..NextStart::default()
                },
                1600,
            ),
            (
                &p,
                NextStart {
                    initial_guess: Some(&nan),
                    cold_start: true,
                    ..NextStart::default()
                },
                1600,
            ),
            (
                &p,
                NextStart {
                    initial_multipliers: Some(&y_short),
                    ..NextStart::default()
                },
                1700,
            ),
            (
                &p,
                NextStart {
                    initial_penalty: Some(-1.0),
                    cold_start: true,
                    ..NextStart::default()
                },
                1000,
            ),
        ];
        for (p, start, code) in cases {
            let e = s.solve_next(p, &start).unwrap_err();
            assert_eq!(e.code(), code, "{e}");
            assert_eq!((bits(s.solution()), bits(s.warm_start().unwrap())), before);
            assert_eq!(s.solver().has_dual_warm_start(), duals);
        }
        // Still the warm start of the first solve.
        let step = s.solve_next(&parameter(1), &NextStart::default()).unwrap();
        assert_eq!(step.source, GuessSource::Warm);
        s.reset_warm_start();
        assert!(s.warm_start().is_none() && !s.solver().has_dual_warm_start());
        let step = s.solve_next(&parameter(1), &NextStart::default()).unwrap();
        assert_eq!(step.source, GuessSource::Cold);
    }

    #[test]
    fn source_names_and_codes() {
        for (k, g) in GuessSource::ALL.into_iter().enumerate() {
            assert_eq!(g.code(), k as i32);
            assert_eq!(GuessSource::from_code(g.code()), Some(g));
            assert_eq!(g.as_c_str().to_str(), Ok(g.as_str()));
        }
        assert_eq!(GuessSource::Client.as_str(), "client");
        assert_eq!(GuessSource::from_code(3), None);
    }
}
