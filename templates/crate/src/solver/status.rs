//! Exit status, solve report and user-facing errors of the solver.
//!
//! Status strings and error codes follow the conventions of Optimization Engine (OpEn) so that
//! clients written for OpEn's TCP interface can read our answers unchanged.

use std::ffi::CStr;
use std::fmt;
use std::time::Duration;

/// Why a solve stopped. Every solve that passes input validation ends with one of these.
///
/// The discriminant is the status code of the C ABI (`CNMPC_STATUS_*`, [`ExitStatus::code`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(i32)]
pub enum ExitStatus {
    /// Inner problem converged (fixed-point residual below tolerance) and ||F||_inf below the
    /// infeasibility tolerance.
    Converged = 0,
    /// An iteration cap (inner or outer) was reached before convergence.
    NotConvergedIterations = 1,
    /// The deadline passed before convergence; the best iterate so far is returned.
    NotConvergedOutOfTime = 2,
    /// The cost, its gradient or F became NaN/infinite; the last finite best iterate is returned.
    NotConvergedNotFiniteComputation = 3,
    /// Inner problem converged and every penalised term the decision variables can still
    /// influence is below the infeasibility tolerance; the others (`Report::num_unreachable`:
    /// terms a penalty increase did not reduce, such as constraints on predicted positions
    /// fixed by the measured state) remain violated, as little as the penalty could make them.
    /// Only with `Settings::unreachable_ratio`.
    ConvergedUnreachable = 4,
    /// No plan meets the constraints from this state: the solve established that the
    /// violation stopped shrinking above the infeasibility tolerance, and the returned z is the
    /// least-violating plan it found (`Report::num_violated`, `Report::max_depth` and
    /// `Report::f_inf_norm` give the violation left). Usable like a converged solve.
    Infeasible = 5,
}

impl ExitStatus {
    /// Every status, in the order of their codes.
    pub const ALL: [ExitStatus; 6] = [
        ExitStatus::Converged,
        ExitStatus::NotConvergedIterations,
        ExitStatus::NotConvergedOutOfTime,
        ExitStatus::NotConvergedNotFiniteComputation,
        ExitStatus::ConvergedUnreachable,
        ExitStatus::Infeasible,
    ];

    /// OpEn's name followed by a NUL byte: the one place the names are written.
    fn name_nul(self) -> &'static str {
        match self {
            ExitStatus::Converged => "Converged\0",
            ExitStatus::ConvergedUnreachable => "ConvergedUnreachable\0",
            ExitStatus::NotConvergedIterations => "NotConvergedIterations\0",
            ExitStatus::NotConvergedOutOfTime => "NotConvergedOutOfTime\0",
            ExitStatus::NotConvergedNotFiniteComputation => "NotConvergedNotFiniteComputation\0",
            ExitStatus::Infeasible => "Infeasible\0",
        }
    }

    /// OpEn's name for this status (used on the wire).
    pub fn as_str(&self) -> &'static str {
        without_nul(self.name_nul())
    }

    /// [`ExitStatus::as_str`] as a static C string.
    pub fn as_c_str(&self) -> &'static CStr {
        c_str(self.name_nul())
    }

    /// The status code of the C ABI (`CNMPC_STATUS_*`).
    pub fn code(self) -> i32 {
        self as i32
    }

    /// The status of a C ABI status code, if it is one.
    pub fn from_code(code: i32) -> Option<ExitStatus> {
        ExitStatus::ALL.into_iter().find(|s| s.code() == code)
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
    /// Penalised terms whose violation depth (`Problem::depths`: metres inside a cylinder,
    /// radians of rate excess) exceeds the infeasibility tolerance at the returned z, the
    /// unreachable ones included.
    pub num_violated: usize,
    /// The largest violation depth at the returned z over all terms (0 when every term is met).
    pub max_depth: f64,
    /// Penalty parameter c of the last inner problem.
    pub penalty: f64,
    /// Wall-clock time of the solve.
    pub solve_time: Duration,
    /// Number of `Problem::psi` calls (line-search/Lipschitz checks).
    pub num_psi_evaluations: usize,
    /// Number of `Problem::psi_grad` calls.
    pub num_grad_evaluations: usize,
}

/// Every error code of the TCP protocol (`{"type": "Error", "code": ...}`) and of the C ABI
/// (`CNMPC_ERR_*`), with its name and description: the one table of error codes. OpEn's codes
/// (1000, 1600, 1700, 2000, 3003) come first; 4001/4002 are used by the TCP server only,
/// 5001-5003 by the C ABI only. The C ABI's success code 0 is not an error and has no entry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[repr(i32)]
pub enum ErrorCode {
    /// Invalid request (TCP: malformed JSON, wrong types, unknown fields, ...) or invalid
    /// argument (C ABI: e.g. a negative initial penalty) or invalid settings.
    InvalidArgument = 1000,
    /// The initial guess z has the wrong length or a non-finite value.
    InitialGuess = 1600,
    /// The initial multipliers have the wrong length or a non-finite value.
    Multipliers = 1700,
    /// The solver failed (the message gives the reason; also a caught internal panic).
    Solver = 2000,
    /// The parameter p has the wrong length or a non-finite value.
    Parameter = 3003,
    /// TCP: a token is configured and the request's `token` is missing or wrong.
    Unauthorized = 4001,
    /// TCP: all connection slots are taken.
    ServerBusy = 4002,
    /// C ABI: a required pointer is NULL.
    NullPointer = 5001,
    /// C ABI: the handle is NULL, freed, or not made by `cnmpc_solver_new`.
    InvalidHandle = 5002,
    /// C ABI: another thread is using the handle right now.
    Busy = 5003,
}

/// The table: code, name (the suffix of the C header's `CNMPC_ERR_<NAME>`), description.
/// Names and descriptions end in a NUL byte so the C ABI can hand them out as they are.
const ERROR_TABLE: [(ErrorCode, &str, &str); 10] = [
    (
        ErrorCode::InvalidArgument,
        "INVALID_ARGUMENT\0",
        "invalid request or argument\0",
    ),
    (
        ErrorCode::InitialGuess,
        "INITIAL_GUESS\0",
        "wrong length or non-finite value in the initial guess\0",
    ),
    (
        ErrorCode::Multipliers,
        "MULTIPLIERS\0",
        "wrong length or non-finite value in the initial multipliers\0",
    ),
    (ErrorCode::Solver, "SOLVER\0", "problem solution failed\0"),
    (
        ErrorCode::Parameter,
        "PARAMETER\0",
        "wrong length or non-finite value in the parameter\0",
    ),
    (
        ErrorCode::Unauthorized,
        "UNAUTHORIZED\0",
        "unauthorized: missing or wrong token\0",
    ),
    (
        ErrorCode::ServerBusy,
        "SERVER_BUSY\0",
        "server busy: all connection slots are taken\0",
    ),
    (ErrorCode::NullPointer, "NULL_POINTER\0", "null pointer\0"),
    (
        ErrorCode::InvalidHandle,
        "INVALID_HANDLE\0",
        "invalid solver handle\0",
    ),
    (
        ErrorCode::Busy,
        "BUSY\0",
        "solver handle in use by another thread\0",
    ),
];

impl ErrorCode {
    /// Every error code, in increasing order.
    pub const ALL: [ErrorCode; 10] = [
        ErrorCode::InvalidArgument,
        ErrorCode::InitialGuess,
        ErrorCode::Multipliers,
        ErrorCode::Solver,
        ErrorCode::Parameter,
        ErrorCode::Unauthorized,
        ErrorCode::ServerBusy,
        ErrorCode::NullPointer,
        ErrorCode::InvalidHandle,
        ErrorCode::Busy,
    ];

    /// The numeric code (as sent on the wire and returned by the C ABI).
    pub fn code(self) -> i32 {
        self as i32
    }

    /// The error code of a number, if it is one.
    pub fn from_code(code: i32) -> Option<ErrorCode> {
        ErrorCode::ALL.into_iter().find(|e| e.code() == code)
    }

    fn row(self) -> (&'static str, &'static str) {
        let (_, name, message) = ERROR_TABLE[self.index()];
        (name, message)
    }

    fn index(self) -> usize {
        // ALL and ERROR_TABLE list the codes in the same order (checked by a test).
        ErrorCode::ALL.iter().position(|&e| e == self).unwrap_or(0)
    }

    /// The name, e.g. `"PARAMETER"` (the C header's constant is `CNMPC_ERR_PARAMETER`).
    pub fn name(self) -> &'static str {
        without_nul(self.row().0)
    }

    /// [`ErrorCode::name`] as a static C string.
    pub fn name_c_str(self) -> &'static CStr {
        c_str(self.row().0)
    }

    /// A static English description, e.g. "problem solution failed".
    pub fn message(self) -> &'static str {
        without_nul(self.row().1)
    }

    /// [`ErrorCode::message`] as a static C string.
    pub fn message_c_str(self) -> &'static CStr {
        c_str(self.row().1)
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ({})", self.code(), self.message())
    }
}

/// `s` without its final NUL byte.
fn without_nul(s: &'static str) -> &'static str {
    s.strip_suffix('\0').unwrap_or(s)
}

/// `s` (which ends in its only NUL byte) as a C string.
fn c_str(s: &'static str) -> &'static CStr {
    CStr::from_bytes_with_nul(s.as_bytes()).unwrap_or_default()
}

/// `Err(WrongDimension)` unless `provided == expected`.
pub(crate) fn check_len(
    provided: usize,
    expected: usize,
    what: &'static str,
) -> Result<(), SolverError> {
    if provided == expected {
        Ok(())
    } else {
        Err(SolverError::WrongDimension {
            what,
            provided,
            expected,
        })
    }
}

/// `Err(NotFinite)` at the first NaN or infinity of `v`.
pub(crate) fn check_finite(v: &[f64], what: &'static str) -> Result<(), SolverError> {
    match v.iter().position(|x| !x.is_finite()) {
        Some(index) => Err(SolverError::NotFinite { what, index }),
        None => Ok(()),
    }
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
    /// An input value lies outside its domain (e.g. an inactive flag other than 0 or 1).
    OutOfDomain {
        /// Which input.
        what: &'static str,
        /// First offending index.
        index: usize,
        /// The domain, in words.
        domain: &'static str,
    },
    /// A setting (or solve option) is out of its valid range.
    InvalidSettings {
        /// Name of the offending setting.
        what: &'static str,
    },
    /// An internal failure (a caught panic); the solver was recreated.
    Internal {
        /// What happened.
        what: &'static str,
    },
}

impl SolverError {
    /// OpEn-style error code: 3003 parameter, 1600 initial guess, 1700 initial multipliers, 1000
    /// invalid settings/options (malformed request), 2000 anything else (solution failed).
    pub fn code(&self) -> i32 {
        self.error_code().code()
    }

    /// [`SolverError::code`] as an entry of the error table.
    pub fn error_code(&self) -> ErrorCode {
        match self {
            SolverError::WrongDimension { what, .. }
            | SolverError::NotFinite { what, .. }
            | SolverError::OutOfDomain { what, .. } => code_for(what),
            SolverError::InvalidSettings { .. } => ErrorCode::InvalidArgument,
            SolverError::Internal { .. } => ErrorCode::Solver,
        }
    }
}

fn code_for(what: &str) -> ErrorCode {
    if what == WHAT_PARAMETER {
        ErrorCode::Parameter
    } else if what == WHAT_INITIAL_GUESS {
        ErrorCode::InitialGuess
    } else if what == WHAT_INITIAL_MULTIPLIERS {
        ErrorCode::Multipliers
    } else {
        ErrorCode::Solver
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
            SolverError::OutOfDomain {
                what,
                index,
                domain,
            } => write!(
                f,
                "value out of its domain in {what} at index {index} ({domain})"
            ),
            SolverError::InvalidSettings { what } => write!(f, "invalid solver setting: {what}"),
            SolverError::Internal { what } => write!(f, "internal error ({what})"),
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
            ExitStatus::NotConvergedNotFiniteComputation.as_str(),
            "NotConvergedNotFiniteComputation"
        );
        assert_eq!(ExitStatus::Converged.to_string(), "Converged");
        assert_eq!(
            ExitStatus::ConvergedUnreachable.as_str(),
            "ConvergedUnreachable"
        );
        assert!(!ExitStatus::ConvergedUnreachable.is_converged());
        assert_eq!(ExitStatus::Infeasible.as_str(), "Infeasible");
        assert_eq!(ExitStatus::Infeasible.code(), 5);
        assert_eq!(ExitStatus::from_code(5), Some(ExitStatus::Infeasible));
        assert!(!ExitStatus::Infeasible.is_converged());
        for (k, s) in ExitStatus::ALL.into_iter().enumerate() {
            assert_eq!(s.code(), k as i32);
            assert_eq!(ExitStatus::from_code(s.code()), Some(s));
            assert_eq!(s.as_c_str().to_str(), Ok(s.as_str()));
        }
        assert_eq!(ExitStatus::from_code(ExitStatus::ALL.len() as i32), None);
        assert_eq!(ExitStatus::from_code(-1), None);
    }

    #[test]
    fn error_table_is_complete_and_ordered() {
        for (k, e) in ErrorCode::ALL.into_iter().enumerate() {
            assert_eq!(ERROR_TABLE[k].0, e, "ALL and ERROR_TABLE differ at {k}");
            assert_eq!(ErrorCode::from_code(e.code()), Some(e));
            assert_eq!(e.name_c_str().to_str(), Ok(e.name()));
            assert_eq!(e.message_c_str().to_str(), Ok(e.message()));
            assert!(!e.name().is_empty() && !e.message().is_empty());
            if k > 0 {
                assert!(ErrorCode::ALL[k - 1].code() < e.code());
            }
        }
        assert_eq!(ErrorCode::from_code(0), None);
        assert_eq!(ErrorCode::Solver.message(), "problem solution failed");
        let e = SolverError::Internal {
            what: "solver panicked",
        };
        assert_eq!(e.code(), 2000);
        assert_eq!(e.to_string(), "internal error (solver panicked)");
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
