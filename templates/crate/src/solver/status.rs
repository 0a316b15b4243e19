//! Exit status, solve report and user-facing errors of the solver.
//!
//! Status strings and error codes follow the conventions of Optimization Engine (OpEn) so that
//! clients written for OpEn's TCP interface can read our answers unchanged.

use std::fmt;
use std::time::Duration;

/// Why a solve stopped. Every solve that passes input validation ends with one of these.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ExitStatus {
    /// Inner problem converged (fixed-point residual below tolerance) and ||F||_inf below the
    /// infeasibility tolerance.
    Converged,
    /// Inner problem converged and every penalised term the decision variables can still
    /// influence is below the infeasibility tolerance; the others (`Report::num_unreachable`:
    /// terms a penalty increase did not reduce, such as constraints on predicted positions
    /// fixed by the measured state) remain violated, as little as the penalty could make them.
    /// Only with `Settings::unreachable_ratio`.
    ConvergedUnreachable,
    /// An iteration cap (inner or outer) was reached before convergence.
    NotConvergedIterations,
    /// The deadline passed before convergence; the best iterate so far is returned.
    NotConvergedOutOfTime,
    /// The cost, its gradient or F became NaN/infinite; the last finite best iterate is returned.
    NotFiniteComputation,
}

impl ExitStatus {
    /// OpEn's name for this status (used on the wire).
    pub fn as_str(&self) -> &'static str {
        match self {
            ExitStatus::Converged => "Converged",
            ExitStatus::ConvergedUnreachable => "ConvergedUnreachable",
            ExitStatus::NotConvergedIterations => "NotConvergedIterations",
            ExitStatus::NotConvergedOutOfTime => "NotConvergedOutOfTime",
            ExitStatus::NotFiniteComputation => "NotConvergedNotFiniteComputation",
        }
    }

    /// True only for [`ExitStatus::Converged`].
    pub fn is_converged(&self) -> bool {
        matches!(self, ExitStatus::Converged)
    }
}

impl fmt::Display for ExitStatus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Summary of one call to `OuterSolver::solve` (field names follow OpEn's solver status).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Report {
    /// Why the solve stopped.
    pub exit_status: ExitStatus,
    /// Number of inner (PANOC) problems solved.
    pub num_outer_iterations: usize,
    /// PANOC iterations summed over all inner problems.
    pub num_inner_iterations: usize,
    /// ||r||_inf of the last inner problem, at the iterate whose projected point
    /// zbar is returned (infinity if nothing finite was computed).
    pub last_problem_norm_fpr: f64,
    /// ||y_new - y_old||_2 / c of the last multiplier update (0 for the pure penalty method).
    pub delta_y_norm_over_c: f64,
    /// ||F(z)||_2 at the returned z.
    pub f2_norm: f64,
    /// ||F(z)||_inf at the returned z.
    pub f_inf_norm: f64,
    /// l(z) at the returned z (cost without penalty, as returned by `Problem::constraints`).
    pub cost: f64,
    /// Penalised terms found unreachable and left violated (see
    /// [`ExitStatus::ConvergedUnreachable`]; 0 unless `Settings::unreachable_ratio` is set).
    pub num_unreachable: usize,
    /// Penalty parameter c of the last inner problem.
    pub penalty: f64,
    /// Wall-clock time of the solve.
    pub solve_time: Duration,
    /// Number of `Problem::psi` calls (line-search/Lipschitz checks).
    pub num_psi_evaluations: usize,
    /// Number of `Problem::psi_grad` calls.
    pub num_grad_evaluations: usize,
}

/// Error-message label (and code selector, 3003) for the problem parameter p.
pub const WHAT_PARAMETER: &str = "parameter";
/// Error-message label (and code selector) for the initial guess `z`.
pub const WHAT_INITIAL_GUESS: &str = "initial guess";
/// Error-message label (and code selector) for the initial Lagrange multipliers.
pub const WHAT_INITIAL_MULTIPLIERS: &str = "initial multipliers";

/// Errors a caller can provoke (wrong sizes, non-finite inputs, invalid settings).
///
/// The solver never panics on these; it returns them before touching the iterate.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolverError {
    /// A slice has the wrong length.
    WrongDimension {
        /// Which input ("initial guess", "initial multipliers", "lower bound", ...).
        what: &'static str,
        /// Length that was provided.
        provided: usize,
        /// Length that was expected.
        expected: usize,
    },
    /// An input (or a computation) contains NaN or infinity.
    NotFinite {
        /// Which input or computation.
        what: &'static str,
        /// First offending index.
        index: usize,
    },
    /// A setting (or solve option) is out of its valid range.
    InvalidSettings {
        /// Name of the offending setting.
        what: &'static str,
    },
}

impl SolverError {
    /// OpEn-style error code: 3003 parameter, 1600 initial guess, 1700 initial multipliers, 1000 invalid
    /// settings/options (malformed request), 2000 anything else (solution failed).
    pub fn code(&self) -> i32 {
        match self {
            SolverError::WrongDimension { what, .. } | SolverError::NotFinite { what, .. } => {
                code_for(what)
            }
            SolverError::InvalidSettings { .. } => 1000,
        }
    }
}

fn code_for(what: &str) -> i32 {
    if what == WHAT_PARAMETER {
        3003
    } else if what == WHAT_INITIAL_GUESS {
        1600
    } else if what == WHAT_INITIAL_MULTIPLIERS {
        1700
    } else {
        2000
    }
}

impl fmt::Display for SolverError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SolverError::WrongDimension {
                what,
                provided,
                expected,
            } => write!(
                f,
                "wrong dimension of {what}: provided {provided}, expected {expected}"
            ),
            SolverError::NotFinite { what, index } => {
                write!(f, "non-finite value in {what} at index {index}")
            }
            SolverError::InvalidSettings { what } => write!(f, "invalid solver setting: {what}"),
        }
    }
}

impl std::error::Error for SolverError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn status_strings_match_open() {
        assert_eq!(ExitStatus::Converged.as_str(), "Converged");
        assert_eq!(
            ExitStatus::NotConvergedIterations.as_str(),
            "NotConvergedIterations"
        );
        assert_eq!(
            ExitStatus::NotConvergedOutOfTime.as_str(),
            "NotConvergedOutOfTime"
        );
        assert_eq!(
            ExitStatus::NotFiniteComputation.as_str(),
            "NotConvergedNotFiniteComputation"
        );
        assert_eq!(ExitStatus::Converged.to_string(), "Converged");
        assert_eq!(
            ExitStatus::ConvergedUnreachable.as_str(),
            "ConvergedUnreachable"
        );
        assert!(!ExitStatus::ConvergedUnreachable.is_converged());
    }

    #[test]
    fn error_codes_and_messages() {
        let e = SolverError::WrongDimension {
            what: WHAT_INITIAL_GUESS,
            provided: 3,
            expected: 6,
        };
        assert_eq!(e.code(), 1600);
        let msg = e.to_string();
        assert!(msg.contains("initial guess") && msg.contains('3') && msg.contains('6'));
        let e = SolverError::WrongDimension {
            what: WHAT_INITIAL_MULTIPLIERS,
            provided: 1,
            expected: 2,
        };
        assert_eq!(e.code(), 1700);
        let e = SolverError::NotFinite {
            what: WHAT_INITIAL_MULTIPLIERS,
            index: 4,
        };
        assert_eq!(e.code(), 1700);
        assert!(e.to_string().contains("index 4"));
        let e = SolverError::NotFinite {
            what: "cost",
            index: 0,
        };
        assert_eq!(e.code(), 2000);
        let e = SolverError::InvalidSettings { what: "tolerance" };
        assert_eq!(e.code(), 1000);
        assert!(e.to_string().contains("tolerance"));
        let _: &dyn std::error::Error = &e;
    }
}
