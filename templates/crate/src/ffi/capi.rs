//! C ABI of the solver (declared in the rendered header `include/<problem name>.h`).
//!
//! * An opaque handle ([`CnmpcSolver`]) from [`cnmpc_solver_new`], freed with
//!   [`cnmpc_solver_free`]. Each handle owns one [`Session`] (a [`Solver`] with the warm-start
//!   policy; all memory allocated at creation, solving allocates nothing), so handles on
//!   different threads run in parallel. One handle must not be used by two threads at once: a
//!   call that finds its handle busy returns [`CNMPC_ERR_BUSY`] instead of racing.
//! * [`cnmpc_solve_next`] is the MPC step with the server's warm-start policy
//!   ([`crate::session`]): the caller's guess, else the shifted previous solution, else the
//!   cold start; carried multipliers and penalty unless the caller sends multipliers or asks
//!   for a cold start.
//! * [`cnmpc_solve`] / [`cnmpc_solve_with`] are the raw solves: they take p and z (in: initial
//!   guess, out: solution) with explicit lengths and fill a plain [`CnmpcReport`].
//! * Every function returns an error code of the crate's one table ([`ErrorCode`]): OpEn's
//!   [`CNMPC_ERR_PARAMETER`] 3003, [`CNMPC_ERR_INITIAL_GUESS`] 1600, [`CNMPC_ERR_MULTIPLIERS`]
//!   1700, [`CNMPC_ERR_SOLVER`] 2000, plus [`CNMPC_ERR_INVALID_ARGUMENT`],
//!   [`CNMPC_ERR_NULL_POINTER`], [`CNMPC_ERR_INVALID_HANDLE`], [`CNMPC_ERR_BUSY`]; the handle's
//!   message says more ([`cnmpc_last_error`]). Names and descriptions of codes, exit statuses
//!   and guess sources come from the library ([`cnmpc_error_symbol`], [`cnmpc_error_name`],
//!   [`cnmpc_exit_status_name`], [`cnmpc_guess_source_name`]), so bindings need not repeat them.
//! * No Rust panic crosses the boundary: every body runs under `catch_unwind` (this needs the
//!   crate's default `panic = "unwind"`; with `panic = "abort"` a panic aborts the process).
//!   After a panic inside a solve the handle's solver is recreated and the call returns
//!   [`CNMPC_ERR_SOLVER`].

use crate::dims::{M, N, NA, ND, NF, NO, NP, NU, NX, NZ};
use crate::estimator::Estimator;
use crate::session::{GuessSource, NextStart, Session};
use crate::solver::status::{WHAT_INITIAL_GUESS, WHAT_INITIAL_MULTIPLIERS};
use crate::{ErrorCode, ExitStatus, Report, Solver, SolverError, WHAT_PARAMETER};
use std::cell::UnsafeCell;
use std::ffi::{c_char, CString};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::OnceLock;
use std::time::Duration;

/// Version of this C ABI (bumped on any incompatible change). 3: `cnmpc_solve_next`,
/// `cnmpc_report.initial_guess_source`, `cnmpc_error_symbol`, `cnmpc_guess_source_name`.
/// 4: p's disturbance block (NP grows by 3 NA), `cnmpc_assemble_parameter`'s `disturbance`,
/// the observer `cnmpc_estimate`, `cnmpc_reset_estimator`, `cnmpc_set_disturbance`.
/// 5: threads, `cnmpc_set_threads`, `cnmpc_threads`, `cnmpc_default_threads`;
/// `cnmpc_report.num_gradient_evaluations` and `num_cost_evaluations`.
/// 6: `CNMPC_STATUS_INFEASIBLE`, `cnmpc_report.num_violated` and `max_depth`.
/// 7: p's obstacle_velocity (2 M), inactive (NA) and, in trajectory builds,
/// reference_trajectory ((N + 1) NA NX) blocks (NP grows); `CNMPC_P_OBSVEL`,
/// `CNMPC_P_INACTIVE`, `CNMPC_P_TRAJ`, `CNMPC_TRAJECTORY`.
pub const CNMPC_ABI_VERSION: u32 = 7;

/// Success.
pub const CNMPC_OK: i32 = 0;
/// An argument is out of range (e.g. a negative initial penalty, overlapping buffers).
pub const CNMPC_ERR_INVALID_ARGUMENT: i32 = ErrorCode::InvalidArgument as i32;
/// The initial guess z has the wrong length or a non-finite value.
pub const CNMPC_ERR_INITIAL_GUESS: i32 = ErrorCode::InitialGuess as i32;
/// The initial multipliers have the wrong length or a non-finite value.
pub const CNMPC_ERR_MULTIPLIERS: i32 = ErrorCode::Multipliers as i32;
/// The solver failed (including an internal panic, after which the solver is recreated).
pub const CNMPC_ERR_SOLVER: i32 = ErrorCode::Solver as i32;
/// The parameter p has the wrong length or a non-finite value.
pub const CNMPC_ERR_PARAMETER: i32 = ErrorCode::Parameter as i32;
/// A required pointer is NULL.
pub const CNMPC_ERR_NULL_POINTER: i32 = ErrorCode::NullPointer as i32;
/// The handle is NULL, freed, or not made by [`cnmpc_solver_new`] (checked best effort).
pub const CNMPC_ERR_INVALID_HANDLE: i32 = ErrorCode::InvalidHandle as i32;
/// Another thread is using this handle right now.
pub const CNMPC_ERR_BUSY: i32 = ErrorCode::Busy as i32;

/// [`CnmpcReport::exit_status`]: converged.
pub const CNMPC_STATUS_CONVERGED: i32 = ExitStatus::Converged as i32;
/// [`CnmpcReport::exit_status`]: an iteration limit was reached.
pub const CNMPC_STATUS_NOT_CONVERGED_ITERATIONS: i32 = ExitStatus::NotConvergedIterations as i32;
/// [`CnmpcReport::exit_status`]: the time limit was reached.
pub const CNMPC_STATUS_NOT_CONVERGED_OUT_OF_TIME: i32 = ExitStatus::NotConvergedOutOfTime as i32;
/// [`CnmpcReport::exit_status`]: a computation became NaN or infinite.
pub const CNMPC_STATUS_NOT_CONVERGED_NOT_FINITE_COMPUTATION: i32 =
    ExitStatus::NotConvergedNotFiniteComputation as i32;
/// [`CnmpcReport::exit_status`]: converged except for terms found unreachable
/// ([`CnmpcReport::num_unreachable`]).
pub const CNMPC_STATUS_CONVERGED_UNREACHABLE: i32 = ExitStatus::ConvergedUnreachable as i32;
/// [`CnmpcReport::exit_status`]: no plan meets the constraints from this state; the solution is
/// the least-violating plan found ([`CnmpcReport::num_violated`], [`CnmpcReport::max_depth`]).
/// Usable like a converged solve.
pub const CNMPC_STATUS_INFEASIBLE: i32 = ExitStatus::Infeasible as i32;

/// [`CnmpcReport::initial_guess_source`]: the caller's guess (always for `cnmpc_solve[_with]`).
pub const CNMPC_SOURCE_CLIENT: i32 = GuessSource::Client as i32;
/// [`CnmpcReport::initial_guess_source`]: the previous solution, shifted by one step.
pub const CNMPC_SOURCE_WARM: i32 = GuessSource::Warm as i32;
/// [`CnmpcReport::initial_guess_source`]: the cold-start guess.
pub const CNMPC_SOURCE_COLD: i32 = GuessSource::Cold as i32;

/// A static NUL-terminated C string.
macro_rules! cstr {
    ($s:expr) => {
        concat!($s, "\0").as_ptr().cast::<c_char>()
    };
}

const MAGIC_LIVE: u64 = 0x636e_6d70_635f_6f6b; // "cnmpc_ok"
const MAGIC_DEAD: u64 = 0x636e_6d70_635f_6666; // "cnmpc_ff"

/// Summary of one solve (field names and meaning as in [`Report`] and the TCP protocol).
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CnmpcReport {
    /// One of the `CNMPC_STATUS_*` constants.
    pub exit_status: i32,
    /// Penalised terms found unreachable and left violated (see `ConvergedUnreachable`).
    pub num_unreachable: u32,
    /// Number of inner (PANOC) problems solved.
    pub num_outer_iterations: u64,
    /// PANOC iterations summed over all inner problems.
    pub num_inner_iterations: u64,
    /// Fixed-point residual (infinity norm) of the last inner problem.
    pub last_problem_norm_fpr: f64,
    /// ||y_new - y_old||_2 / c of the last multiplier update.
    pub delta_y_norm_over_c: f64,
    /// ||F(z)||_2 at the solution.
    pub f2_norm: f64,
    /// ||F(z)||_inf at the solution.
    pub f_inf_norm: f64,
    /// Cost l(z) without penalty.
    pub cost: f64,
    /// Penalty parameter of the last inner problem.
    pub penalty: f64,
    /// Wall-clock time of the solve in milliseconds.
    pub solve_time_ms: f64,
    /// Largest constraint term per family: obstacle, separation, rate.
    pub violations: [f64; 3],
    /// One of the `CNMPC_SOURCE_*` constants: where the initial guess came from.
    pub initial_guess_source: i32,
    /// Gradient evaluations (cost and gradient) of the solve: its work, independent of the
    /// machine's speed.
    pub num_gradient_evaluations: u64,
    /// Cost-only evaluations (line search, Lipschitz estimates).
    pub num_cost_evaluations: u64,
    /// Penalised terms whose violation depth exceeds the infeasibility tolerance at the
    /// solution (the unreachable ones included).
    pub num_violated: u32,
    /// The largest violation depth at the solution: metres inside a cylinder, radians of rate
    /// excess (0 when every term is met).
    pub max_depth: f64,
}

impl CnmpcReport {
    fn new(r: &Report, violations: [f64; 3], source: GuessSource) -> Self {
        CnmpcReport {
            exit_status: r.exit_status.code(),
            num_unreachable: u32::try_from(r.num_unreachable).unwrap_or(u32::MAX),
            num_outer_iterations: r.num_outer_iterations as u64,
            num_inner_iterations: r.num_inner_iterations as u64,
            last_problem_norm_fpr: r.last_problem_norm_fpr,
            delta_y_norm_over_c: r.delta_y_norm_over_c,
            f2_norm: r.f2_norm,
            f_inf_norm: r.f_inf_norm,
            cost: r.cost,
            penalty: r.penalty,
            solve_time_ms: r.solve_time.as_secs_f64() * 1e3,
            violations,
            initial_guess_source: source.code(),
            num_gradient_evaluations: r.num_grad_evaluations as u64,
            num_cost_evaluations: r.num_psi_evaluations as u64,
            num_violated: u32::try_from(r.num_violated).unwrap_or(u32::MAX),
            max_depth: r.max_depth,
        }
    }
}

/// Opaque solver handle (`cnmpc_solver` in C).
pub struct CnmpcSolver {
    magic: AtomicU64,
    busy: AtomicBool,
    inner: UnsafeCell<Inner>,
}

struct Inner {
    session: Session,
    estimator: Estimator,
    message: CString,
}

/// A call's outcome: a code and, for errors, the message stored in the handle.
type Outcome = Result<(), (i32, String)>;

/// Exclusive access to a handle; released on drop (also during unwinding).
struct Guard<'a>(&'a CnmpcSolver);

impl Drop for Guard<'_> {
    fn drop(&mut self) {
        self.0.busy.store(false, Ordering::Release);
    }
}

/// Checks the handle and takes it; the error code otherwise.
///
/// # Safety
/// `handle` is NULL or was returned by [`cnmpc_solver_new`] (a freed handle is detected only
/// while its memory has not been reused).
unsafe fn acquire<'a>(handle: *const CnmpcSolver) -> Result<Guard<'a>, i32> {
    if handle.is_null() || handle as usize & (std::mem::align_of::<CnmpcSolver>() - 1) != 0 {
        return Err(CNMPC_ERR_INVALID_HANDLE);
    }
    // SAFETY: non-null and aligned; validity is the caller's contract.
    let h = unsafe { &*handle };
    if h.magic.load(Ordering::Acquire) != MAGIC_LIVE {
        return Err(CNMPC_ERR_INVALID_HANDLE);
    }
    if h.busy
        .compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed)
        .is_err()
    {
        return Err(CNMPC_ERR_BUSY);
    }
    Ok(Guard(h))
}

impl Guard<'_> {
    fn inner(&mut self) -> &mut Inner {
        // SAFETY: the busy flag gives this guard exclusive access to the cell.
        unsafe { &mut *self.0.inner.get() }
    }

    /// Stores the outcome's message in the handle and returns its code.
    fn finish(&mut self, outcome: Outcome) -> i32 {
        let inner = self.inner();
        match outcome {
            Ok(()) => {
                if !inner.message.as_bytes().is_empty() {
                    inner.message = CString::default();
                }
                CNMPC_OK
            }
            Err((code, msg)) => {
                inner.message = CString::new(msg.replace('\0', " ")).unwrap_or_default();
                code
            }
        }
    }
}

/// Runs `body` on the handle under `catch_unwind`; a panic becomes [`CNMPC_ERR_SOLVER`].
///
/// # Safety
/// As [`acquire`].
unsafe fn with_handle(handle: *const CnmpcSolver, body: impl FnOnce(&mut Inner) -> Outcome) -> i32 {
    let result = catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: forwarded contract.
        let mut guard = match unsafe { acquire(handle) } {
            Ok(g) => g,
            Err(code) => return code,
        };
        let outcome = match catch_unwind(AssertUnwindSafe(|| body(guard.inner()))) {
            Ok(outcome) => outcome,
            Err(_) => {
                // The solver's state is unknown after a panic: start afresh (as the server).
                let inner = guard.inner();
                let threads = inner.session.solver().threads();
                if let Ok(mut fresh) = catch_unwind(Session::new) {
                    let _ = fresh.solver_mut().set_threads(threads);
                    inner.session = fresh;
                }
                Err(solver_error(SolverError::Internal {
                    what: "solver panicked",
                }))
            }
        };
        guard.finish(outcome)
    }));
    result.unwrap_or(CNMPC_ERR_SOLVER)
}

fn solver_error(e: SolverError) -> (i32, String) {
    (e.code(), format!("problem solution failed: {e}"))
}

fn wrong_length(what: &'static str, provided: usize, expected: usize) -> (i32, String) {
    solver_error(SolverError::WrongDimension {
        what,
        provided,
        expected,
    })
}

fn null(what: &str) -> (i32, String) {
    (CNMPC_ERR_NULL_POINTER, format!("null pointer: {what}"))
}

fn invalid(message: String) -> (i32, String) {
    (CNMPC_ERR_INVALID_ARGUMENT, message)
}

/// `initial_penalty` of the solve functions: 0 means the default (None).
fn penalty_arg(initial_penalty: f64) -> Result<Option<f64>, (i32, String)> {
    if initial_penalty == 0.0 {
        Ok(None)
    } else if initial_penalty.is_finite() && initial_penalty > 0.0 {
        Ok(Some(initial_penalty))
    } else {
        Err(invalid(format!(
            "initial_penalty must be finite and > 0 (or 0 for the default), got {initial_penalty}"
        )))
    }
}

fn overlaps(a: *const f64, a_len: usize, b: *const f64, b_len: usize) -> bool {
    let (a0, b0) = (a as usize, b as usize);
    let (a1, b1) = (a0 + a_len * 8, b0 + b_len * 8);
    a_len > 0 && b_len > 0 && a0 < b1 && b0 < a1
}

/// ABI version of the library ([`CNMPC_ABI_VERSION`]); compare with the header's.
#[no_mangle]
pub extern "C" fn cnmpc_abi_version() -> u32 {
    CNMPC_ABI_VERSION
}

/// `sizeof(cnmpc_report)` as the library sees it (for bindings to check their layout).
#[no_mangle]
pub extern "C" fn cnmpc_report_size() -> usize {
    std::mem::size_of::<CnmpcReport>()
}

fn static_strings() -> &'static [CString; 3] {
    static STRINGS: OnceLock<[CString; 3]> = OnceLock::new();
    STRINGS.get_or_init(|| {
        let c = |s: &str| CString::new(s).unwrap_or_default();
        [
            c(crate::dims::NAME),
            c(crate::dims::PROBLEM_HASH),
            c(crate::dims::GENERATOR_VERSION),
        ]
    })
}

/// Problem name (NUL-terminated, static).
#[no_mangle]
pub extern "C" fn cnmpc_problem_name() -> *const c_char {
    catch_unwind(|| static_strings()[0].as_ptr()).unwrap_or(cstr!(""))
}

/// Problem hash of this build (NUL-terminated, static; `problem_hash` of manifest.json).
#[no_mangle]
pub extern "C" fn cnmpc_problem_hash() -> *const c_char {
    catch_unwind(|| static_strings()[1].as_ptr()).unwrap_or(cstr!(""))
}

/// Version of cnmpc-gen that generated this crate (NUL-terminated, static).
#[no_mangle]
pub extern "C" fn cnmpc_generator_version() -> *const c_char {
    catch_unwind(|| static_strings()[2].as_ptr()).unwrap_or(cstr!(""))
}

/// Number of agents Na.
#[no_mangle]
pub extern "C" fn cnmpc_agents() -> usize {
    NA
}

/// Horizon N (steps).
#[no_mangle]
pub extern "C" fn cnmpc_horizon() -> usize {
    N
}

/// Obstacle capacity M (rows of 5 values in p).
#[no_mangle]
pub extern "C" fn cnmpc_capacity() -> usize {
    M
}

/// Length of z, 3 N Na.
#[no_mangle]
pub extern "C" fn cnmpc_nz() -> usize {
    NZ
}

/// Length of p.
#[no_mangle]
pub extern "C" fn cnmpc_np() -> usize {
    NP
}

/// Number of penalised constraints (length of the multipliers).
#[no_mangle]
pub extern "C" fn cnmpc_nf() -> usize {
    NF
}

/// Static English description of an error code ("success" for 0, "unknown error code" for
/// others), from the crate's error table.
#[no_mangle]
pub extern "C" fn cnmpc_error_name(code: i32) -> *const c_char {
    match ErrorCode::from_code(code) {
        Some(e) => e.message_c_str().as_ptr(),
        None if code == CNMPC_OK => cstr!("success"),
        None => cstr!("unknown error code"),
    }
}

/// Static name of an error code: the suffix of its header constant (`"PARAMETER"` for 3003,
/// i.e. `CNMPC_ERR_PARAMETER`; `"OK"` for 0, `""` for an unknown code).
#[no_mangle]
pub extern "C" fn cnmpc_error_symbol(code: i32) -> *const c_char {
    match ErrorCode::from_code(code) {
        Some(e) => e.name_c_str().as_ptr(),
        None if code == CNMPC_OK => cstr!("OK"),
        None => cstr!(""),
    }
}

/// OpEn's name of an exit status ("Converged", ...; "" for an unknown value), static.
#[no_mangle]
pub extern "C" fn cnmpc_exit_status_name(status: i32) -> *const c_char {
    ExitStatus::from_code(status).map_or(cstr!(""), |s| s.as_c_str().as_ptr())
}

/// Name of an initial-guess source ("client", "warm", "cold"; "" for an unknown value), static.
#[no_mangle]
pub extern "C" fn cnmpc_guess_source_name(source: i32) -> *const c_char {
    GuessSource::from_code(source).map_or(cstr!(""), |s| s.as_c_str().as_ptr())
}

/// A new solver with the generated settings (all its memory is allocated here), or NULL if it
/// could not be created. Free it with [`cnmpc_solver_free`].
#[no_mangle]
pub extern "C" fn cnmpc_solver_new() -> *mut CnmpcSolver {
    catch_unwind(|| {
        Box::into_raw(Box::new(CnmpcSolver {
            magic: AtomicU64::new(MAGIC_LIVE),
            busy: AtomicBool::new(false),
            inner: UnsafeCell::new(Inner {
                session: Session::new(),
                estimator: Estimator::new(),
                message: CString::default(),
            }),
        }))
    })
    .unwrap_or(std::ptr::null_mut())
}

/// Frees a solver. NULL is ignored; a busy, freed or foreign handle is left alone (best
/// effort) and reported by the return code.
///
/// # Safety
/// `handle` is NULL or a handle from [`cnmpc_solver_new`] that no other thread is using and
/// that is not used again afterwards.
#[no_mangle]
pub unsafe extern "C" fn cnmpc_solver_free(handle: *mut CnmpcSolver) -> i32 {
    if handle.is_null() {
        return CNMPC_OK;
    }
    catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: the caller's contract.
        let guard = match unsafe { acquire(handle) } {
            Ok(g) => g,
            Err(code) => return code,
        };
        guard.0.magic.store(MAGIC_DEAD, Ordering::Release);
        drop(guard);
        // SAFETY: made by Box::into_raw in cnmpc_solver_new and marked dead above.
        drop(unsafe { Box::from_raw(handle) });
        CNMPC_OK
    }))
    .unwrap_or(CNMPC_ERR_SOLVER)
}

/// Message of the last failed call on this handle ("" after a successful call), valid until the
/// next call on the handle; a static description for an invalid or busy handle.
///
/// # Safety
/// As [`cnmpc_solver_free`], except that the handle stays usable.
#[no_mangle]
pub unsafe extern "C" fn cnmpc_last_error(handle: *const CnmpcSolver) -> *const c_char {
    catch_unwind(AssertUnwindSafe(|| {
        // SAFETY: the caller's contract.
        match unsafe { acquire(handle) } {
            Ok(mut guard) => guard.inner().message.as_ptr(),
            Err(code) => cnmpc_error_name(code),
        }
    }))
    .unwrap_or(cstr!(""))
}

/// [`cnmpc_solve_with`] without initial penalty and multipliers.
///
/// # Safety
/// As [`cnmpc_solve_with`].
#[no_mangle]
pub unsafe extern "C" fn cnmpc_solve(
    handle: *mut CnmpcSolver,
    p: *const f64,
    p_len: usize,
    z: *mut f64,
    z_len: usize,
    report: *mut CnmpcReport,
) -> i32 {
    // SAFETY: forwarded contract.
    unsafe { cnmpc_solve_with(handle, p, p_len, z, z_len, 0.0, std::ptr::null(), 0, report) }
}

/// Solves for parameter `p` (length NP), warm-started from `z` (length NZ), and writes the
/// solution into `z`. `initial_penalty` 0 uses the settings' c0 (or the carried penalty), any
/// other value must be finite and positive; `y0` (length NF) are initial multipliers, NULL for
/// none (the carried ones when the crate carries duals, else zeros). `report` (may be NULL)
/// receives the statistics. On error `z` and `report` are unchanged. The previous solution
/// used by [`cnmpc_solve_next`] is not changed.
///
/// # Safety
/// `handle` as [`cnmpc_solver_free`] (usable afterwards); `p`, `y0` point to `p_len`,
/// `y0_len` readable doubles, `z` to `z_len` writable doubles, `report` to a writable
/// [`CnmpcReport`]; `z` overlaps neither `p` nor `y0` (checked).
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn cnmpc_solve_with(
    handle: *mut CnmpcSolver,
    p: *const f64,
    p_len: usize,
    z: *mut f64,
    z_len: usize,
    initial_penalty: f64,
    y0: *const f64,
    y0_len: usize,
    report: *mut CnmpcReport,
) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        if p.is_null() {
            return Err(null("p"));
        }
        if z.is_null() {
            return Err(null("z"));
        }
        if p_len != NP {
            return Err(wrong_length(WHAT_PARAMETER, p_len, NP));
        }
        if z_len != NZ {
            return Err(wrong_length(WHAT_INITIAL_GUESS, z_len, NZ));
        }
        if !y0.is_null() && y0_len != NF {
            return Err(wrong_length(WHAT_INITIAL_MULTIPLIERS, y0_len, NF));
        }
        if overlaps(p, NP, z, NZ) || (!y0.is_null() && overlaps(y0, NF, z, NZ)) {
            return Err(invalid("z must not overlap p or y0".to_string()));
        }
        let c = penalty_arg(initial_penalty)?;
        // SAFETY: non-null, lengths checked against the dimensions, z does not overlap the
        // inputs; validity and alignment are the caller's contract.
        let (p, z, y) = unsafe {
            (
                std::slice::from_raw_parts(p, NP),
                std::slice::from_raw_parts_mut(z, NZ),
                (!y0.is_null()).then(|| std::slice::from_raw_parts(y0, NF)),
            )
        };
        let solver = inner.session.solver_mut();
        let r = solver.solve_with(p, z, c, y).map_err(solver_error)?;
        if !report.is_null() {
            let out = CnmpcReport::new(&r, solver.family_violations(), GuessSource::Client);
            // SAFETY: non-null, writable by contract.
            unsafe { report.write(out) };
        }
        Ok(())
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// One MPC step with the warm-start policy of the TCP server ([`crate::session`]): solves for
/// `p` (length NP) and writes the solution into `z` (length NZ).
///
/// * `initial_guess` (length `guess_len` = NZ) is the primal start; NULL: the previous
///   solution of this handle shifted by one step, or the cold-start guess when there is none
///   or `cold_start` is nonzero.
/// * Multipliers and penalty (with `solver.warm_start_duals`): those carried from the previous
///   solve, unless `y0` (length `y0_len` = NF) is given (then `y0`) or `cold_start` is
///   nonzero (then zeros). A guess alone keeps the carried ones. `initial_penalty` 0: the
///   carried penalty if the carried multipliers are used, else the settings'; any other value
///   must be finite and > 0 and is used as it is.
/// * `cold_start` nonzero also allows a guess: then the guess with zero multipliers.
/// * `report` (may be NULL) receives the statistics and `initial_guess_source`
///   (`CNMPC_SOURCE_*`).
/// * A solve whose status is not `CNMPC_STATUS_NOT_CONVERGED_NOT_FINITE_COMPUTATION` (and whose
///   results are finite) becomes the previous solution. On error nothing changes: not `z`,
///   not `report`, not the warm start (after a caught panic the solver is recreated and the
///   warm start forgotten, error 2000).
///
/// `z` may be the same buffer as `initial_guess` (it is read before `z` is written) and may
/// overlap any input.
///
/// # Safety
/// `handle` as [`cnmpc_solver_free`] (usable afterwards); `p`, `initial_guess`, `y0` point to
/// `p_len`, `guess_len`, `y0_len` readable doubles (or are NULL where allowed), `z` to `z_len`
/// writable doubles, `report` to a writable [`CnmpcReport`] or is NULL.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn cnmpc_solve_next(
    handle: *mut CnmpcSolver,
    p: *const f64,
    p_len: usize,
    initial_guess: *const f64,
    guess_len: usize,
    initial_penalty: f64,
    y0: *const f64,
    y0_len: usize,
    cold_start: i32,
    z: *mut f64,
    z_len: usize,
    report: *mut CnmpcReport,
) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        if p.is_null() {
            return Err(null("p"));
        }
        if z.is_null() {
            return Err(null("z"));
        }
        if p_len != NP {
            return Err(wrong_length(WHAT_PARAMETER, p_len, NP));
        }
        if !initial_guess.is_null() && guess_len != NZ {
            return Err(wrong_length(WHAT_INITIAL_GUESS, guess_len, NZ));
        }
        if !y0.is_null() && y0_len != NF {
            return Err(wrong_length(WHAT_INITIAL_MULTIPLIERS, y0_len, NF));
        }
        if z_len != NZ {
            return Err(invalid(format!(
                "wrong dimension of z (output): provided {z_len}, expected {NZ}"
            )));
        }
        let c = penalty_arg(initial_penalty)?;
        let step = {
            // SAFETY: non-null where dereferenced, lengths checked against the dimensions;
            // validity and alignment are the caller's contract. These shared slices end
            // before `z` is written.
            let (p, guess, y) = unsafe {
                (
                    std::slice::from_raw_parts(p, NP),
                    (!initial_guess.is_null())
                        .then(|| std::slice::from_raw_parts(initial_guess, NZ)),
                    (!y0.is_null()).then(|| std::slice::from_raw_parts(y0, NF)),
                )
            };
            let start = NextStart {
                initial_guess: guess,
                initial_multipliers: y,
                initial_penalty: c,
                cold_start: cold_start != 0,
            };
            inner.session.solve_next(p, &start).map_err(solver_error)?
        };
        let solution = inner.session.solution();
        // SAFETY: non-null, length checked, writable by contract; the source belongs to the
        // session, and no slice of the caller's inputs is alive any more.
        unsafe { std::ptr::copy_nonoverlapping(solution.as_ptr(), z, NZ) };
        if !report.is_null() {
            let violations = inner.session.solver().family_violations();
            let out = CnmpcReport::new(&step.report, violations, step.source);
            // SAFETY: non-null, writable by contract.
            unsafe { report.write(out) };
        }
        Ok(())
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// Copies the multipliers of the last solve (length NF; zeros for the penalty method) into `y`.
///
/// # Safety
/// `handle` as [`cnmpc_last_error`]; `y` points to `y_len` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn cnmpc_multipliers(
    handle: *const CnmpcSolver,
    y: *mut f64,
    y_len: usize,
) -> i32 {
    // SAFETY: forwarded contract.
    unsafe {
        copy_out(handle, y, y_len, NF, WHAT_INITIAL_MULTIPLIERS, |s| {
            s.multipliers()
        })
    }
}

/// Copies the predicted states of the last solution, (N + 1) x NA x NX time-major, into `x`.
///
/// # Safety
/// `handle` as [`cnmpc_last_error`]; `x` points to `x_len` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn cnmpc_predicted_states(
    handle: *const CnmpcSolver,
    x: *mut f64,
    x_len: usize,
) -> i32 {
    let n = (N + 1) * NA * NX;
    // SAFETY: forwarded contract.
    unsafe {
        copy_out(handle, x, x_len, n, "predicted states", |s| {
            s.predicted_states()
        })
    }
}

/// # Safety
/// `handle` valid or NULL; `out` points to `len` writable doubles.
unsafe fn copy_out(
    handle: *const CnmpcSolver,
    out: *mut f64,
    len: usize,
    expected: usize,
    what: &'static str,
    src: impl FnOnce(&Solver) -> &[f64],
) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        if out.is_null() {
            return Err(null("output buffer"));
        }
        if len != expected {
            return Err(invalid(format!(
                "wrong dimension of {what}: provided {len}, expected {expected}"
            )));
        }
        let data = src(inner.session.solver());
        // SAFETY: non-null, length checked, writable by contract; `data` belongs to the
        // solver, not to the caller's buffer.
        unsafe { std::ptr::copy_nonoverlapping(data.as_ptr(), out, expected) };
        Ok(())
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// Sets the time limit per solve: `max_time_ms` > 0 (finite) limits it, 0 removes the limit.
///
/// # Safety
/// As [`cnmpc_last_error`].
#[no_mangle]
pub unsafe extern "C" fn cnmpc_set_max_time_ms(handle: *mut CnmpcSolver, max_time_ms: f64) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        let mut s = *inner.session.solver().settings();
        s.max_time = if max_time_ms == 0.0 {
            None
        } else if max_time_ms.is_finite() && max_time_ms > 0.0 {
            Some(Duration::from_secs_f64(max_time_ms / 1e3))
        } else {
            return Err(invalid(format!(
                "max_time_ms must be finite and >= 0, got {max_time_ms}"
            )));
        };
        inner
            .session
            .solver_mut()
            .set_settings(&s)
            .map_err(solver_error)
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// Sets the number of threads the handle's solves use, 1 to 64: the calling thread and
/// `threads - 1` workers, started here (not during a solve). Results are bit-identical for any
/// number; only the time changes. A new handle has [`cnmpc_default_threads`]. On an error
/// (0 or more than 64: `CNMPC_ERR_INVALID_ARGUMENT`) the handle keeps its threads.
///
/// # Safety
/// As [`cnmpc_last_error`].
#[no_mangle]
pub unsafe extern "C" fn cnmpc_set_threads(handle: *mut CnmpcSolver, threads: u32) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        let n = usize::try_from(threads).unwrap_or(usize::MAX);
        inner
            .session
            .solver_mut()
            .set_threads(n)
            .map_err(solver_error)
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// Writes the number of threads the handle's solves use into `*threads`.
///
/// # Safety
/// `handle` as [`cnmpc_last_error`]; `threads` points to a writable `uint32_t`.
#[no_mangle]
pub unsafe extern "C" fn cnmpc_threads(handle: *const CnmpcSolver, threads: *mut u32) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        if threads.is_null() {
            return Err(null("threads"));
        }
        let n = u32::try_from(inner.session.solver().threads()).unwrap_or(u32::MAX);
        // SAFETY: non-null; writable by the caller's contract.
        unsafe { *threads = n };
        Ok(())
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// The number of threads a new handle uses: the problem file's `solver.threads` or, when it
/// is unset, one chosen by the number of agents and the cores of this machine
/// ([`crate::default_threads`]).
#[no_mangle]
pub extern "C" fn cnmpc_default_threads() -> u32 {
    u32::try_from(crate::default_threads()).unwrap_or(u32::MAX)
}

/// Forgets the warm start: the previous solution [`cnmpc_solve_next`] would shift, and the
/// multipliers and penalty carried between solves (`solver.warm_start_duals`). For the raw
/// [`cnmpc_solve`], call it together with a cold start.
///
/// # Safety
/// As [`cnmpc_last_error`].
#[no_mangle]
pub unsafe extern "C" fn cnmpc_reset_warm_start(handle: *mut CnmpcSolver) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        inner.session.reset_warm_start();
        Ok(())
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// One update of the handle's disturbance observer ([`crate::Estimator`], docs/model.md
/// "Offset-free tracking") from the previous measured state `x_prev` (NA x NX), the input
/// applied since `u` (NA x NU) and the state measured now `x_meas` (NA x NX); writes the new
/// estimate (NA x ND) into `d`, ready for `cnmpc_assemble_parameter`. On an error nothing
/// changes.
///
/// # Safety
/// `handle` as [`cnmpc_last_error`]; the inputs point to their lengths of readable doubles,
/// `d` to `d_len` writable doubles that overlap no input.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn cnmpc_estimate(
    handle: *mut CnmpcSolver,
    x_prev: *const f64,
    x_prev_len: usize,
    u: *const f64,
    u_len: usize,
    x_meas: *const f64,
    x_meas_len: usize,
    d: *mut f64,
    d_len: usize,
) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        for (ptr, what) in [(x_prev, "x_prev"), (u, "u"), (x_meas, "x_meas")] {
            if ptr.is_null() {
                return Err(null(what));
            }
        }
        if d.is_null() {
            return Err(null("d"));
        }
        if d_len != NA * ND {
            return Err(invalid(format!(
                "wrong dimension of d (output): provided {d_len}, expected {}",
                NA * ND
            )));
        }
        for (ptr, len) in [(x_prev, x_prev_len), (u, u_len), (x_meas, x_meas_len)] {
            if overlaps(ptr, len, d, d_len) {
                return Err(invalid("d overlaps an input".to_string()));
            }
        }
        let estimate = {
            // SAFETY: non-null, lengths as given by the caller (checked by `update`).
            let (xp, uu, xm) = unsafe {
                (
                    std::slice::from_raw_parts(x_prev, x_prev_len),
                    std::slice::from_raw_parts(u, u_len),
                    std::slice::from_raw_parts(x_meas, x_meas_len),
                )
            };
            inner
                .estimator
                .update(xp, uu, xm)
                .map_err(|e| (CNMPC_ERR_INVALID_ARGUMENT, format!("estimator: {e}")))?
        };
        // SAFETY: non-null, length checked, writable by contract, no overlap with the inputs.
        unsafe { std::ptr::copy_nonoverlapping(estimate.as_ptr(), d, NA * ND) };
        Ok(())
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// Sets the observer's estimate (NA x ND doubles from `d`; the variance is kept), e.g. to
/// carry it over from a previous flight.
///
/// # Safety
/// `handle` as [`cnmpc_last_error`]; `d` points to `d_len` readable doubles.
#[no_mangle]
pub unsafe extern "C" fn cnmpc_set_disturbance(
    handle: *mut CnmpcSolver,
    d: *const f64,
    d_len: usize,
) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        if d.is_null() {
            return Err(null("d"));
        }
        // SAFETY: non-null, `d_len` readable doubles by contract.
        let d = unsafe { std::slice::from_raw_parts(d, d_len) };
        inner
            .estimator
            .set_disturbance(d)
            .map_err(|e| (CNMPC_ERR_INVALID_ARGUMENT, format!("estimator: {e}")))
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// Resets the observer to d = 0 and its initial variance.
///
/// # Safety
/// As [`cnmpc_last_error`].
#[no_mangle]
pub unsafe extern "C" fn cnmpc_reset_estimator(handle: *mut CnmpcSolver) -> i32 {
    let body = |inner: &mut Inner| -> Outcome {
        inner.estimator.reset();
        Ok(())
    };
    // SAFETY: forwarded contract.
    unsafe { with_handle(handle, body) }
}

/// Writes the cold-start guess (hover input, clamped into the bounds) into `z` (length NZ).
///
/// # Safety
/// `z` points to `z_len` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn cnmpc_cold_start(z: *mut f64, z_len: usize) -> i32 {
    if z.is_null() {
        return CNMPC_ERR_NULL_POINTER;
    }
    if z_len != NZ {
        return CNMPC_ERR_INITIAL_GUESS;
    }
    // SAFETY: non-null, length checked, writable by contract.
    let z = unsafe { std::slice::from_raw_parts_mut(z, NZ) };
    catch_unwind(AssertUnwindSafe(|| crate::cold_start(z))).map_or(CNMPC_ERR_SOLVER, |_| CNMPC_OK)
}

/// Shifts a solution `z` (length NZ) by one step for the next warm start (drops the first
/// step, repeats the last).
///
/// # Safety
/// `z` points to `z_len` writable doubles.
#[no_mangle]
pub unsafe extern "C" fn cnmpc_shift_warm_start(z: *mut f64, z_len: usize) -> i32 {
    if z.is_null() {
        return CNMPC_ERR_NULL_POINTER;
    }
    if z_len != NZ {
        return CNMPC_ERR_INITIAL_GUESS;
    }
    // SAFETY: non-null, length checked, writable by contract.
    let z = unsafe { std::slice::from_raw_parts_mut(z, NZ) };
    catch_unwind(AssertUnwindSafe(|| crate::shift_warm_start(z)))
        .map_or(CNMPC_ERR_SOLVER, |_| CNMPC_OK)
}

/// Assembles p (length NP) from x0 (NA x NX), u_prev (NA x NU), x_ref (NA x NX),
/// `n_obstacles` <= M obstacle rows of 5 values (ox, oy, oz, r, l; missing rows inactive;
/// `obstacles` may be NULL when `n_obstacles` is 0) and the disturbance estimate (NA x ND, from
/// [`cnmpc_estimate`]; NULL: zeros).
///
/// # Safety
/// `p` points to `p_len` writable doubles, the inputs to their readable sizes above.
#[no_mangle]
#[allow(clippy::too_many_arguments)]
pub unsafe extern "C" fn cnmpc_assemble_parameter(
    p: *mut f64,
    p_len: usize,
    x0: *const f64,
    u_prev: *const f64,
    x_ref: *const f64,
    obstacles: *const f64,
    n_obstacles: usize,
    disturbance: *const f64,
) -> i32 {
    if p.is_null() || x0.is_null() || u_prev.is_null() || x_ref.is_null() {
        return CNMPC_ERR_NULL_POINTER;
    }
    if obstacles.is_null() && n_obstacles > 0 {
        return CNMPC_ERR_NULL_POINTER;
    }
    if p_len != NP {
        return CNMPC_ERR_PARAMETER;
    }
    if n_obstacles > M {
        return CNMPC_ERR_INVALID_ARGUMENT;
    }
    let body = || {
        let mut rows = [[0.0; NO]; M];
        // SAFETY: non-null and sized by contract; copied before p is written.
        let (x0, up, xr, d) = unsafe {
            if n_obstacles > 0 {
                let flat = std::slice::from_raw_parts(obstacles, n_obstacles * NO);
                for (row, src) in rows.iter_mut().zip(flat.chunks_exact(NO)) {
                    row.copy_from_slice(src);
                }
            }
            (
                std::slice::from_raw_parts(x0, NA * NX).to_vec(),
                std::slice::from_raw_parts(u_prev, NA * NU).to_vec(),
                std::slice::from_raw_parts(x_ref, NA * NX).to_vec(),
                (!disturbance.is_null())
                    .then(|| std::slice::from_raw_parts(disturbance, NA * ND).to_vec()),
            )
        };
        // SAFETY: non-null, length checked, writable by contract.
        let p = unsafe { std::slice::from_raw_parts_mut(p, NP) };
        if crate::params::assemble(p, &x0, &up, &xr, &rows[..n_obstacles], d.as_deref()) {
            CNMPC_OK
        } else {
            CNMPC_ERR_INVALID_ARGUMENT
        }
    };
    catch_unwind(body).unwrap_or(CNMPC_ERR_SOLVER)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::ffi::CStr;

    fn parameter() -> Vec<f64> {
        let mut x0 = [0.0; NA * NX];
        let mut xr = [0.0; NA * NX];
        let mut up = [0.0; NA * NU];
        for i in 0..NA {
            let y = 0.5 * i as f64;
            x0[i * NX..i * NX + 3].copy_from_slice(&[0.0, y, 1.0]);
            xr[i * NX..i * NX + 3].copy_from_slice(&[1.0, y, 1.0]);
            up[i * NU..(i + 1) * NU].copy_from_slice(&crate::dims::U_REF);
        }
        let mut p = vec![0.0; NP];
        // SAFETY: buffers of the right sizes.
        let code = unsafe {
            cnmpc_assemble_parameter(
                p.as_mut_ptr(),
                NP,
                x0.as_ptr(),
                up.as_ptr(),
                xr.as_ptr(),
                std::ptr::null(),
                0,
                std::ptr::null(),
            )
        };
        assert_eq!(code, CNMPC_OK);
        p
    }

    #[test]
    fn estimate_is_the_rust_estimator_and_feeds_the_parameter() {
        let h = cnmpc_solver_new();
        let mut est = Estimator::new();
        let x_prev = vec![0.0; NA * NX];
        let u: Vec<f64> = (0..NA * NU).map(|k| crate::dims::U_REF[k % NU]).collect();
        let mut x_meas = x_prev.clone();
        let mut d = vec![0.0; NA * ND];
        for k in 0..20 {
            for i in 0..NA {
                x_meas[i * NX + 3] = 0.01 * (k as f64 + 1.0) + 0.001 * i as f64;
                x_meas[i * NX + 5] = -0.004;
            }
            // SAFETY: a live handle and buffers of the stated lengths.
            let code = unsafe {
                cnmpc_estimate(
                    h,
                    x_prev.as_ptr(),
                    NA * NX,
                    u.as_ptr(),
                    NA * NU,
                    x_meas.as_ptr(),
                    NA * NX,
                    d.as_mut_ptr(),
                    NA * ND,
                )
            };
            assert_eq!(code, CNMPC_OK, "{}", message(h));
            assert_eq!(d, est.update(&x_prev, &u, &x_meas).unwrap(), "step {k}");
        }
        assert!(d.iter().any(|v| *v != 0.0));
        // The estimate lands in p's disturbance block.
        let mut p = parameter();
        let x0 = &p[crate::dims::P_X0..crate::dims::P_X0 + NA * NX].to_vec();
        let up = &p[crate::dims::P_UPREV..crate::dims::P_UPREV + NA * NU].to_vec();
        let xr = &p[crate::dims::P_XREF..crate::dims::P_XREF + NA * NX].to_vec();
        // SAFETY: buffers of the right sizes.
        let code = unsafe {
            cnmpc_assemble_parameter(
                p.as_mut_ptr(),
                NP,
                x0.as_ptr(),
                up.as_ptr(),
                xr.as_ptr(),
                std::ptr::null(),
                0,
                d.as_ptr(),
            )
        };
        assert_eq!(code, CNMPC_OK);
        assert_eq!(
            &p[crate::dims::P_DIST..crate::dims::P_DIST + NA * ND],
            &d[..]
        );
        // Errors: a code and a message naming the input; the estimate is unchanged.
        let before = d.clone();
        // SAFETY: as above, with a wrong length.
        let code = unsafe {
            cnmpc_estimate(
                h,
                x_prev.as_ptr(),
                NA * NX - 1,
                u.as_ptr(),
                NA * NU,
                x_meas.as_ptr(),
                NA * NX,
                d.as_mut_ptr(),
                NA * ND,
            )
        };
        assert_eq!(code, CNMPC_ERR_INVALID_ARGUMENT);
        assert!(message(h).contains("previous state"), "{}", message(h));
        assert_eq!(d, before);
        // SAFETY: a live handle and a buffer of the stated length.
        unsafe {
            assert_eq!(cnmpc_reset_estimator(h), CNMPC_OK);
            assert_eq!(cnmpc_set_disturbance(h, d.as_ptr(), NA * ND), CNMPC_OK);
            assert_eq!(
                cnmpc_set_disturbance(h, d.as_ptr(), 1),
                CNMPC_ERR_INVALID_ARGUMENT
            );
            assert_eq!(cnmpc_solver_free(h), CNMPC_OK);
        }
    }

    fn message(h: *const CnmpcSolver) -> String {
        // SAFETY: a live handle; the string is read before the next call.
        unsafe { CStr::from_ptr(cnmpc_last_error(h)) }
            .to_string_lossy()
            .into_owned()
    }

    #[test]
    fn threads_are_set_and_read_and_give_the_same_answer() {
        let p = parameter();
        let h = cnmpc_solver_new();
        let mut report = CnmpcReport::default();
        let mut answers = Vec::new();
        // SAFETY: valid buffers and handle throughout.
        unsafe {
            let mut n = 0u32;
            assert_eq!(cnmpc_threads(h, &mut n), CNMPC_OK);
            assert_eq!(n, cnmpc_default_threads());
            assert_eq!(cnmpc_set_max_time_ms(h, 0.0), CNMPC_OK);
            for threads in [1u32, 2, 3, 1] {
                assert_eq!(cnmpc_set_threads(h, threads), CNMPC_OK, "{}", message(h));
                assert_eq!(cnmpc_threads(h, &mut n), CNMPC_OK);
                assert_eq!(n, threads);
                let mut z = vec![0.0; NZ];
                crate::cold_start(&mut z);
                assert_eq!(cnmpc_reset_warm_start(h), CNMPC_OK); // the same start every time
                let code = cnmpc_solve(h, p.as_ptr(), NP, z.as_mut_ptr(), NZ, &mut report);
                assert_eq!(code, CNMPC_OK, "{}", message(h));
                answers.push((z, report.num_inner_iterations, report.cost.to_bits()));
            }
            for bad in [0u32, 65] {
                assert_eq!(cnmpc_set_threads(h, bad), CNMPC_ERR_INVALID_ARGUMENT);
                assert!(message(h).contains("threads"), "{}", message(h));
                assert_eq!(cnmpc_threads(h, &mut n), CNMPC_OK);
                assert_eq!(n, 1);
            }
            assert_eq!(
                cnmpc_threads(h, std::ptr::null_mut()),
                CNMPC_ERR_NULL_POINTER
            );
            assert_eq!(
                cnmpc_set_threads(std::ptr::null_mut(), 2),
                CNMPC_ERR_INVALID_HANDLE
            );
            assert_eq!(cnmpc_solver_free(h), CNMPC_OK);
        }
        assert!(answers.windows(2).all(|w| w[0] == w[1]));
    }

    #[test]
    fn solve_matches_the_rust_api_and_errors_are_codes() {
        let p = parameter();
        let mut z_rust = vec![0.0; NZ];
        crate::cold_start(&mut z_rust);
        let mut z = z_rust.clone();
        let r = Solver::new().solve(&p, &mut z_rust).unwrap();
        let h = cnmpc_solver_new();
        assert!(!h.is_null());
        let mut report = CnmpcReport::default();
        // SAFETY: valid buffers and handle throughout.
        unsafe {
            assert_eq!(cnmpc_set_max_time_ms(h, 0.0), CNMPC_OK);
            let code = cnmpc_solve(h, p.as_ptr(), NP, z.as_mut_ptr(), NZ, &mut report);
            assert_eq!(code, CNMPC_OK, "{}", message(h));
            assert_eq!(report.num_inner_iterations, r.num_inner_iterations as u64);
            assert_eq!(report.cost, r.cost);
            assert_eq!(z, z_rust);
            let code = cnmpc_solve(h, p.as_ptr(), NP - 1, z.as_mut_ptr(), NZ, &mut report);
            assert_eq!(code, CNMPC_ERR_PARAMETER);
            assert!(message(h).contains("provided"), "{}", message(h));
            let code = cnmpc_solve(h, p.as_ptr(), NP, z.as_mut_ptr(), NZ + 1, &mut report);
            assert_eq!(code, CNMPC_ERR_INITIAL_GUESS);
            let y = vec![0.0; NF + 1];
            let code = cnmpc_solve_with(
                h,
                p.as_ptr(),
                NP,
                z.as_mut_ptr(),
                NZ,
                0.0,
                y.as_ptr(),
                NF + 1,
                &mut report,
            );
            assert_eq!(code, CNMPC_ERR_MULTIPLIERS);
            let code = cnmpc_solve_with(
                h,
                p.as_ptr(),
                NP,
                z.as_mut_ptr(),
                NZ,
                -1.0,
                std::ptr::null(),
                0,
                &mut report,
            );
            assert_eq!(code, CNMPC_ERR_INVALID_ARGUMENT);
            let code = cnmpc_solve(h, std::ptr::null(), NP, z.as_mut_ptr(), NZ, &mut report);
            assert_eq!(code, CNMPC_ERR_NULL_POINTER);
            let mut bad = p.clone();
            bad[0] = f64::NAN;
            let code = cnmpc_solve(h, bad.as_ptr(), NP, z.as_mut_ptr(), NZ, &mut report);
            assert_eq!(code, CNMPC_ERR_PARAMETER);
            let mut y = vec![1.0; NF];
            assert_eq!(cnmpc_multipliers(h, y.as_mut_ptr(), NF), CNMPC_OK);
            assert_eq!(cnmpc_solver_free(h), CNMPC_OK);
            let code = cnmpc_solve(
                std::ptr::null_mut(),
                p.as_ptr(),
                NP,
                z.as_mut_ptr(),
                NZ,
                &mut report,
            );
            assert_eq!(code, CNMPC_ERR_INVALID_HANDLE);
        }
        assert_eq!(cnmpc_report_size(), std::mem::size_of::<CnmpcReport>());
    }

    /// The C report carries an Infeasible report's status and violation left.
    #[test]
    fn report_carries_the_violation_left() {
        let r = Report {
            exit_status: ExitStatus::Infeasible,
            num_outer_iterations: 2,
            num_inner_iterations: 9,
            last_problem_norm_fpr: 1e-7,
            delta_y_norm_over_c: 0.0,
            f2_norm: 0.3,
            f_inf_norm: 0.2,
            cost: 4.0,
            num_unreachable: 0,
            num_violated: 3,
            max_depth: 0.0625,
            penalty: 1e3,
            solve_time: Duration::from_millis(2),
            num_psi_evaluations: 5,
            num_grad_evaluations: 11,
        };
        let c = CnmpcReport::new(&r, [0.0, 0.2, 0.0], GuessSource::Warm);
        assert_eq!(c.exit_status, CNMPC_STATUS_INFEASIBLE);
        assert_eq!((c.num_violated, c.max_depth), (3, 0.0625));
        let many = Report {
            num_violated: usize::MAX,
            ..r
        };
        let c = CnmpcReport::new(&many, [0.0; 3], GuessSource::Warm);
        assert_eq!(c.num_violated, u32::MAX);
    }

    fn text(p: *const c_char) -> String {
        // SAFETY: the library's static strings are NUL-terminated.
        unsafe { CStr::from_ptr(p) }.to_string_lossy().into_owned()
    }

    #[test]
    fn names_come_from_the_tables() {
        for e in ErrorCode::ALL {
            assert_eq!(text(cnmpc_error_name(e.code())), e.message());
            assert_eq!(text(cnmpc_error_symbol(e.code())), e.name());
        }
        assert_eq!(text(cnmpc_error_name(CNMPC_OK)), "success");
        assert_eq!(text(cnmpc_error_symbol(CNMPC_OK)), "OK");
        assert_eq!(text(cnmpc_error_name(42)), "unknown error code");
        assert_eq!(text(cnmpc_error_symbol(42)), "");
        for s in ExitStatus::ALL {
            assert_eq!(text(cnmpc_exit_status_name(s.code())), s.as_str());
        }
        assert_eq!(text(cnmpc_exit_status_name(-1)), "");
        assert_eq!(
            text(cnmpc_exit_status_name(CNMPC_STATUS_INFEASIBLE)),
            "Infeasible"
        );
        assert_eq!(
            text(cnmpc_exit_status_name(CNMPC_STATUS_INFEASIBLE + 1)),
            ""
        );
        for g in GuessSource::ALL {
            assert_eq!(text(cnmpc_guess_source_name(g.code())), g.as_str());
        }
        assert_eq!(text(cnmpc_guess_source_name(7)), "");
        assert_eq!(text(cnmpc_error_symbol(CNMPC_ERR_BUSY)), "BUSY");
    }

    /// `cnmpc_solve_next` on a handle against a [`Session`] driven through the Rust API.
    #[test]
    fn solve_next_is_the_session_policy() {
        let p = parameter();
        let mut session = Session::new();
        let mut s = *session.solver().settings();
        s.max_time = None;
        session.solver_mut().set_settings(&s).unwrap();
        let h = cnmpc_solver_new();
        let mut report = CnmpcReport::default();
        let mut z = vec![0.0; NZ];
        let mut guess = vec![0.0; NZ];
        crate::cold_start(&mut guess);
        guess[0] -= 0.1;
        let y0 = vec![0.0; NF];
        let none = std::ptr::null::<f64>();
        // (guess, y0, cold_start, expected source)
        let steps: [(bool, bool, i32, i32); 6] = [
            (false, false, 0, CNMPC_SOURCE_COLD),
            (false, false, 0, CNMPC_SOURCE_WARM),
            (true, false, 0, CNMPC_SOURCE_CLIENT),
            (true, true, 0, CNMPC_SOURCE_CLIENT),
            (false, false, 1, CNMPC_SOURCE_COLD),
            (true, false, 1, CNMPC_SOURCE_CLIENT),
        ];
        // SAFETY: valid buffers and handle throughout.
        unsafe {
            assert_eq!(cnmpc_set_max_time_ms(h, 0.0), CNMPC_OK);
            for (k, &(g, y, cold, source)) in steps.iter().enumerate() {
                let start = NextStart {
                    initial_guess: g.then_some(&guess[..]),
                    initial_multipliers: y.then_some(&y0[..]),
                    initial_penalty: None,
                    cold_start: cold != 0,
                };
                let step = session.solve_next(&p, &start).unwrap();
                let code = cnmpc_solve_next(
                    h,
                    p.as_ptr(),
                    NP,
                    if g { guess.as_ptr() } else { none },
                    if g { NZ } else { 0 },
                    0.0,
                    if y { y0.as_ptr() } else { none },
                    if y { NF } else { 0 },
                    cold,
                    z.as_mut_ptr(),
                    NZ,
                    &mut report,
                );
                assert_eq!(code, CNMPC_OK, "step {k}: {}", message(h));
                assert_eq!(report.initial_guess_source, source, "step {k}");
                assert_eq!(step.source.code(), source);
                assert_eq!(
                    report.num_inner_iterations,
                    step.report.num_inner_iterations as u64
                );
                assert_eq!(report.penalty.to_bits(), step.report.penalty.to_bits());
                assert_eq!(z, session.solution(), "step {k}");
            }
            // The guess buffer may be the output buffer.
            let mut zz = guess.clone();
            let code = cnmpc_solve_next(
                h,
                p.as_ptr(),
                NP,
                zz.as_ptr(),
                NZ,
                0.0,
                none,
                0,
                0,
                zz.as_mut_ptr(),
                NZ,
                std::ptr::null_mut(),
            );
            assert_eq!(code, CNMPC_OK, "{}", message(h));
            let start = NextStart {
                initial_guess: Some(&guess),
                ..NextStart::default()
            };
            session.solve_next(&p, &start).unwrap();
            assert_eq!(zz, session.solution());
            // Errors: codes, nothing written.
            let before = z.clone();
            let bad = [
                (NP - 1, NZ, NF, 0.0, CNMPC_ERR_PARAMETER),
                (NP, NZ - 1, NF, 0.0, CNMPC_ERR_INITIAL_GUESS),
                (NP, NZ, NF + 1, 0.0, CNMPC_ERR_MULTIPLIERS),
                (NP, NZ, NF, -2.0, CNMPC_ERR_INVALID_ARGUMENT),
            ];
            for (p_len, g_len, y_len, c, want) in bad {
                report = CnmpcReport::default();
                let code = cnmpc_solve_next(
                    h,
                    p.as_ptr(),
                    p_len,
                    guess.as_ptr(),
                    g_len,
                    c,
                    y0.as_ptr(),
                    y_len,
                    0,
                    z.as_mut_ptr(),
                    NZ,
                    &mut report,
                );
                assert_eq!(code, want, "{}", message(h));
                assert_eq!(z, before);
                assert_eq!(report, CnmpcReport::default());
            }
            let code = cnmpc_solve_next(
                h,
                std::ptr::null(),
                NP,
                none,
                0,
                0.0,
                none,
                0,
                0,
                z.as_mut_ptr(),
                NZ,
                &mut report,
            );
            assert_eq!(code, CNMPC_ERR_NULL_POINTER);
            // Still usable, still warm; reset makes it cold.
            let code = cnmpc_solve_next(
                h,
                p.as_ptr(),
                NP,
                none,
                0,
                0.0,
                none,
                0,
                0,
                z.as_mut_ptr(),
                NZ,
                &mut report,
            );
            assert_eq!(code, CNMPC_OK);
            assert_eq!(report.initial_guess_source, CNMPC_SOURCE_WARM);
            assert_eq!(cnmpc_reset_warm_start(h), CNMPC_OK);
            let code = cnmpc_solve_next(
                h,
                p.as_ptr(),
                NP,
                none,
                0,
                0.0,
                none,
                0,
                0,
                z.as_mut_ptr(),
                NZ,
                &mut report,
            );
            assert_eq!(code, CNMPC_OK);
            assert_eq!(report.initial_guess_source, CNMPC_SOURCE_COLD);
            assert_eq!(cnmpc_solver_free(h), CNMPC_OK);
        }
    }

    /// The header's `#define`s agree with the Rust tables (the header is rendered from a
    /// template that repeats the numbers C needs).
    #[test]
    fn header_constants_match_the_tables() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("include");
        let Some(header) = std::fs::read_dir(&dir).ok().and_then(|entries| {
            entries
                .filter_map(Result::ok)
                .map(|e| e.path())
                .find(|p| p.extension().is_some_and(|x| x == "h"))
        }) else {
            panic!("no header in {}", dir.display());
        };
        let text = std::fs::read_to_string(&header).unwrap();
        let define = |name: &str| -> i64 {
            let prefix = format!("#define {name} ");
            let line = text
                .lines()
                .find(|l| l.starts_with(&prefix))
                .unwrap_or_else(|| panic!("{name} missing in {}", header.display()));
            let value = line[prefix.len()..].split_whitespace().next().unwrap();
            value.trim_end_matches('u').parse().unwrap()
        };
        for e in ErrorCode::ALL {
            assert_eq!(
                define(&format!("CNMPC_ERR_{}", e.name())),
                i64::from(e.code())
            );
        }
        // Each status's constant is its wire name in upper snake case, and there is no other.
        for s in ExitStatus::ALL {
            let name = format!("CNMPC_STATUS_{}", upper_snake(s.as_str()));
            assert_eq!(define(&name), i64::from(s.code()), "{name}");
        }
        let statuses = text
            .lines()
            .filter(|l| l.starts_with("#define CNMPC_STATUS_"))
            .count();
        assert_eq!(statuses, ExitStatus::ALL.len());
        for g in GuessSource::ALL {
            let name = format!("CNMPC_SOURCE_{}", g.as_str().to_uppercase());
            assert_eq!(define(&name), i64::from(g.code()));
        }
        assert_eq!(define("CNMPC_OK"), i64::from(CNMPC_OK));
        assert_eq!(define("CNMPC_ABI_VERSION"), i64::from(CNMPC_ABI_VERSION));
    }

    /// `"NotConvergedOutOfTime"` -> `"NOT_CONVERGED_OUT_OF_TIME"`.
    fn upper_snake(name: &str) -> String {
        let mut out = String::new();
        for (k, c) in name.chars().enumerate() {
            if c.is_ascii_uppercase() && k > 0 {
                out.push('_');
            }
            out.push(c.to_ascii_uppercase());
        }
        out
    }

    #[test]
    fn upper_snake_case() {
        assert_eq!(upper_snake("Converged"), "CONVERGED");
        assert_eq!(
            upper_snake("NotConvergedNotFiniteComputation"),
            "NOT_CONVERGED_NOT_FINITE_COMPUTATION"
        );
    }
}
