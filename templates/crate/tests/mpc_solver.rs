//! Integration tests of the generated solver on its own problem: no allocation while solving
//! (raw solves, session steps, the C ABI), two solvers in one process on two threads, errors
//! instead of panics, the Infeasible status and the duals it carries.

use cnmpc_solver::ffi::capi;
use cnmpc_solver::mpc::MpcProblem;
use cnmpc_solver::solver::Problem;
use cnmpc_solver::{cold_start, dims::*, params, shift_multipliers, shift_warm_start};
use cnmpc_solver::{ExitStatus, Report, Solver, SolverError};
use cnmpc_solver::{GuessSource, NextStart, Session};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    // Per thread, so the test harness's own threads do not interfere.
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

fn allocs() -> usize {
    ALLOCS.with(|c| c.get())
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Agents on a line across y, 1 m before a cylinder at x = 3, flying at 1 m/s towards x = 6:
/// obstacle, separation and rate terms all matter.
fn demo_parameter(shift: f64) -> Vec<f64> {
    let mut x0 = vec![0.0; NA * NX];
    let mut xr = vec![0.0; NA * NX];
    let mut up = vec![0.0; NA * NU];
    for i in 0..NA {
        let y = 0.5 * (i as f64 - (NA as f64 - 1.0) / 2.0) + shift;
        x0[i * NX..i * NX + 4].copy_from_slice(&[1.2, y, 1.0, 1.0]);
        xr[i * NX..i * NX + 3].copy_from_slice(&[6.0, y, 1.0]);
        up[i * NU..(i + 1) * NU].copy_from_slice(&U_REF);
    }
    let obstacles: Vec<[f64; NO]> = if M > 0 {
        vec![[3.0, 0.0, 1.0, 0.8, 10.0]]
    } else {
        Vec::new()
    };
    let mut p = vec![0.0; NP];
    assert!(params::assemble(&mut p, &x0, &up, &xr, &obstacles, None));
    p
}

#[test]
fn solve_allocates_nothing() {
    let mut solver = Solver::new();
    let p = demo_parameter(0.15);
    let mut z = vec![0.0; NZ];
    cold_start(&mut z);
    solver.solve(&p, &mut z).unwrap();
    let before = allocs();
    for _ in 0..3 {
        shift_warm_start(&mut z);
        let r = solver.solve(&p, &mut z).unwrap();
        assert!(r.num_inner_iterations > 0);
    }
    assert_eq!(allocs(), before, "the solve path allocated");
    assert!(z.iter().all(|v| v.is_finite()));
}

#[test]
fn solve_next_allocates_nothing() {
    let mut session = Session::new();
    let p = demo_parameter(0.15);
    session.solve_next(&p, &NextStart::default()).unwrap();
    let guess = session.solution().to_vec();
    let y0 = vec![0.0; NF];
    let starts = [
        NextStart::default(),
        NextStart {
            initial_guess: Some(&guess),
            ..NextStart::default()
        },
        NextStart {
            initial_multipliers: Some(&y0),
            initial_penalty: Some(100.0),
            ..NextStart::default()
        },
        NextStart {
            cold_start: true,
            ..NextStart::default()
        },
    ];
    let before = allocs();
    let mut sources = [GuessSource::Cold; 4];
    for (k, start) in starts.iter().enumerate() {
        let step = session.solve_next(&p, start).unwrap();
        assert!(step.report.num_inner_iterations > 0);
        sources[k] = step.source;
    }
    // An error does not allocate either (its message is formatted only when displayed).
    assert!(session.solve_next(&p[1..], &NextStart::default()).is_err());
    assert_eq!(allocs(), before, "solve_next allocated");
    assert_eq!(
        sources,
        [
            GuessSource::Warm,
            GuessSource::Client,
            GuessSource::Warm,
            GuessSource::Cold
        ]
    );
}

#[test]
fn c_abi_solve_next_allocates_nothing() {
    let h = capi::cnmpc_solver_new();
    assert!(!h.is_null());
    let p = demo_parameter(-0.1);
    let mut z = vec![0.0; NZ];
    let mut report = capi::CnmpcReport::default();
    let none = std::ptr::null::<f64>();
    // SAFETY: a live handle and buffers of the declared lengths.
    let step = |z: &mut [f64], report: &mut capi::CnmpcReport, guess: bool| unsafe {
        let g = if guess { z.as_ptr() } else { none };
        capi::cnmpc_solve_next(
            h,
            p.as_ptr(),
            NP,
            g,
            NZ,
            0.0,
            none,
            0,
            0,
            z.as_mut_ptr(),
            NZ,
            report,
        )
    };
    assert_eq!(step(&mut z, &mut report, false), capi::CNMPC_OK);
    let before = allocs();
    for k in 0..3 {
        assert_eq!(step(&mut z, &mut report, k == 1), capi::CNMPC_OK);
        assert!(report.num_inner_iterations > 0);
    }
    assert_eq!(allocs(), before, "cnmpc_solve_next allocated");
    // SAFETY: the handle is not used afterwards.
    assert_eq!(unsafe { capi::cnmpc_solver_free(h) }, capi::CNMPC_OK);
}

#[test]
fn two_solvers_on_two_threads_agree_with_one() {
    let run = |shift: f64| {
        let mut solver = Solver::new();
        let mut s = *solver.settings();
        s.max_time = None; // deterministic: the same iterations whatever the load
        solver.set_settings(&s).unwrap();
        let p = demo_parameter(shift);
        let mut z = vec![0.0; NZ];
        cold_start(&mut z);
        solver.solve(&p, &mut z).unwrap();
        z
    };
    let alone = (run(0.15), run(-0.1));
    let a = std::thread::spawn(move || run(0.15));
    let b = std::thread::spawn(move || run(-0.1));
    let together = (a.join().unwrap(), b.join().unwrap());
    assert_eq!(alone.0, together.0);
    assert_eq!(alone.1, together.1);
}

#[test]
fn wrong_lengths_and_non_finite_values_are_errors() {
    let mut solver = Solver::new();
    let mut z = vec![0.0; NZ];
    cold_start(&mut z);
    let p = demo_parameter(0.0);
    let e = solver.solve(&p[1..], &mut z).unwrap_err();
    assert_eq!(e.code(), 3003);
    assert!(
        matches!(e, SolverError::WrongDimension { provided, expected, .. }
        if provided == NP - 1 && expected == NP)
    );
    let mut bad = p.clone();
    bad[0] = f64::NAN;
    assert_eq!(solver.solve(&bad, &mut z).unwrap_err().code(), 3003);
    let mut short = vec![0.0; NZ - 1];
    assert_eq!(solver.solve(&p, &mut short).unwrap_err().code(), 1600);
    let mut nan_z = z.clone();
    nan_z[3] = f64::INFINITY;
    assert_eq!(solver.solve(&p, &mut nan_z).unwrap_err().code(), 1600);
    let y = vec![0.0; NF + 1];
    let e = solver.solve_with(&p, &mut z, None, Some(&y)).unwrap_err();
    assert_eq!(e.code(), 1700);
    // The solver still works after the errors.
    let r = solver.solve(&p, &mut z).unwrap();
    assert!(r.cost.is_finite());
}

#[test]
fn shift_repeats_the_last_step() {
    let mut z: Vec<f64> = (0..NZ).map(|k| k as f64).collect();
    shift_warm_start(&mut z);
    let step = NA * NU;
    if N >= 2 {
        assert_eq!(z[0], step as f64);
        assert_eq!(z[NZ - step..], z[NZ - 2 * step..NZ - step]);
    }
}

#[test]
fn multipliers_shift_per_family() {
    let mut y: Vec<f64> = (0..NF).map(|k| k as f64).collect();
    cnmpc_solver::shift_multipliers(&mut y);
    if N >= 2 {
        for (start, stop, step) in cnmpc_solver::F_FAMILIES {
            if step == 0 {
                continue;
            }
            assert_eq!(y[start], (start + step) as f64);
            assert_eq!(y[stop - step..stop], y[stop - 2 * step..stop - step]);
        }
    }
}

/// Agents 0 and 1 hovering `gap` apart along y at 1 m, at rest, with hover inputs and their
/// own positions as references; the others 2 m apart beyond them; no obstacle.
fn pair_parameter(gap: f64) -> Vec<f64> {
    let mut x0 = vec![0.0; NA * NX];
    let mut up = vec![0.0; NA * NU];
    for i in 0..NA {
        let y = if i == 0 {
            0.0
        } else {
            gap + 2.0 * (i as f64 - 1.0)
        };
        x0[i * NX + 1] = y;
        x0[i * NX + 2] = 1.0;
        up[i * NU..(i + 1) * NU].copy_from_slice(&U_REF);
    }
    let mut p = vec![0.0; NP];
    assert!(params::assemble(&mut p, &x0, &up, &x0, &[], None));
    p
}

/// A solver without a time limit (deterministic) and without unreachable-term detection (so
/// the fixed terms at j <= 2 stay in the feasibility test and the solve can end Infeasible).
fn plain_solver() -> Solver {
    let mut solver = Solver::new();
    let mut s = *solver.settings();
    s.max_time = None;
    s.unreachable_ratio = None;
    solver.set_settings(&s).unwrap();
    solver
}

/// A cold-started solve of `p` by `solver`: the report and z.
fn cold_solve(solver: &mut Solver, p: &[f64]) -> (Report, Vec<f64>) {
    let mut z = vec![0.0; NZ];
    cold_start(&mut z);
    let r = solver.solve(p, &mut z).unwrap();
    (r, z)
}

/// The depth of every term at (p, z), by the crate's own problem (`Problem::depths`).
fn term_depths(p: &[f64], z: &[f64]) -> Vec<f64> {
    let mut problem = MpcProblem::new();
    problem.set_parameter(p);
    let (mut f, mut depth) = (vec![0.0; NF], vec![0.0; NF]);
    problem.constraints(z, &mut f);
    problem.depths(z, &f, &mut depth);
    depth
}

#[test]
fn inside_the_planning_margin_at_j1_is_infeasible() {
    if NA < 2 {
        return; // no pair
    }
    let planning = DEPTH_R_SAFETY + DEPTH_MARGIN;
    let tol = INFEASIBILITY_TOLERANCE;
    // 0.08 m inside at j = 1 (fixed by x0): no plan meets the planning sets.
    let p = pair_parameter(planning - 0.08);
    let (r, z) = cold_solve(&mut plain_solver(), &p);
    assert_eq!(r.exit_status, ExitStatus::Infeasible, "{r:?}");
    assert!(r.num_violated >= 1 && r.max_depth > tol, "{r:?}");
    let depth = term_depths(&p, &z);
    assert_eq!(r.max_depth, depth.iter().fold(0.0f64, |a, &b| a.max(b)));
    assert_eq!(r.num_violated, depth.iter().filter(|&&d| d > tol).count());
    assert!((r.max_depth - 0.08).abs() < 1e-9, "{r:?}"); // the pair at j = 1, fixed by x0
    assert!(z.iter().all(|v| v.is_finite()));
    // 0.5 m outside the planning radius: feasible, nothing left.
    let (r, _) = cold_solve(&mut plain_solver(), &pair_parameter(planning + 0.5));
    assert_eq!(r.exit_status, ExitStatus::Converged, "{r:?}");
    assert_eq!((r.num_violated, r.max_depth), (0, 0.0), "{r:?}");
}

#[test]
fn an_infeasible_solve_carries_no_multiplier_of_a_violated_term() {
    if NA < 2 || !WARM_START_DUALS {
        return; // no pair, or nothing carried
    }
    let p = pair_parameter(DEPTH_R_SAFETY + DEPTH_MARGIN - 0.08);
    let mut solver = plain_solver();
    let (r, mut z) = cold_solve(&mut solver, &p);
    assert_eq!(r.exit_status, ExitStatus::Infeasible, "{r:?}");
    assert!(solver.has_dual_warm_start());
    // What the next solve must start from: the last multipliers, those of the terms left
    // deeper than the tolerance dropped, shifted by one step; the penalty divided once.
    let depth = term_depths(&p, &z);
    let violated = |k: usize| depth[k] > INFEASIBILITY_TOLERANCE;
    let y_last = solver.multipliers().to_vec();
    assert!(
        (0..NF).any(|k| violated(k) && y_last[k] > 0.0),
        "the test needs a violated term with a multiplier"
    );
    let mut kept: Vec<f64> = (0..NF)
        .map(|k| if violated(k) { 0.0 } else { y_last[k] })
        .collect();
    let mut all = y_last.clone();
    shift_multipliers(&mut kept);
    shift_multipliers(&mut all);
    let s = *solver.settings();
    let c = (r.penalty / s.penalty_update_factor).max(s.initial_penalty);
    shift_warm_start(&mut z);
    let solve_from = |y: &[f64]| {
        let mut zz = z.clone();
        let r = plain_solver()
            .solve_with(&p, &mut zz, Some(c), Some(y))
            .unwrap();
        (r.exit_status, r.num_inner_iterations, zz)
    };
    let (expected, undropped) = (solve_from(&kept), solve_from(&all));
    let mut z_next = z.clone();
    let next = solver.solve(&p, &mut z_next).unwrap();
    let carried = (next.exit_status, next.num_inner_iterations, z_next);
    // (assert! rather than assert_eq!: a failure would print three z vectors)
    assert!(
        carried == expected,
        "the carried duals are not the dropped ones"
    );
    assert!(
        carried != undropped,
        "dropping the violated terms' multipliers changed nothing"
    );
}
