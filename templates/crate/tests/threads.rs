//! Solving on several threads allocates nothing on any thread, and gives the answers of one
//! thread. One test in its own binary: the allocation counter is global (it counts the worker
//! threads too), so no other test may run beside it.

use cnmpc_solver::dims::*;
use cnmpc_solver::{params, NextStart, Session, Solver};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;

static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Agents on a line across y, crowded (0.45 m apart), 1 m before a cylinder at x = 3.
fn parameter(shift: f64) -> Vec<f64> {
    let mut x0 = vec![0.0; NA * NX];
    let mut xr = vec![0.0; NA * NX];
    let mut up = vec![0.0; NA * NU];
    for i in 0..NA {
        let y = 0.45 * (i as f64 - (NA as f64 - 1.0) / 2.0) + shift;
        x0[i * NX..i * NX + 4].copy_from_slice(&[1.2, y, 1.0, 1.0]);
        xr[i * NX..i * NX + 3].copy_from_slice(&[6.0, -y, 1.0]);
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
fn threads_allocate_nothing_and_agree_with_one() {
    let mut settings = cnmpc_solver::default_settings();
    settings.max_time = None;
    let ps: Vec<Vec<f64>> = (0..4).map(|k| parameter(0.02 * k as f64)).collect();
    let mut answers = Vec::new();
    for threads in [1, 2, 3] {
        let mut solver = Solver::with_settings(settings).unwrap();
        solver.set_threads(threads).unwrap();
        assert_eq!(solver.threads(), threads);
        let mut session = Session::with_solver(solver);
        session.solve_next(&ps[0], &NextStart::default()).unwrap();
        let mut run = vec![(vec![0.0; NZ], 0, 0u64); ps.len() - 1];
        let before = ALLOCS.load(Ordering::SeqCst);
        for (p, out) in ps[1..].iter().zip(run.iter_mut()) {
            let step = session.solve_next(p, &NextStart::default()).unwrap();
            out.0.copy_from_slice(session.solution());
            out.1 = step.report.num_inner_iterations;
            out.2 = step.report.cost.to_bits();
        }
        assert_eq!(
            ALLOCS.load(Ordering::SeqCst),
            before,
            "{threads} threads allocated"
        );
        answers.push(run);
    }
    assert!(answers.windows(2).all(|w| w[0] == w[1]));
}
