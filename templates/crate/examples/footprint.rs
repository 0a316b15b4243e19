//! Memory footprint: heap bytes allocated by `Solver::new`, allocations during solves (none),
//! and the stack a solve needs.
//!
//! `cargo run --release --example footprint`
//!
//! The stack need is measured by stack painting: a thread fills 1 MiB of its free stack with a
//! pattern, runs `Solver::new` and two solves, and finds the deepest byte they overwrote.

use cnmpc_solver::{cold_start, dims::*, params, shift_warm_start, Solver};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};

/// Counts live and peak heap bytes and the number of allocations.
struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
static COUNT: AtomicUsize = AtomicUsize::new(0);

fn grow(bytes: usize) {
    let now = LIVE.fetch_add(bytes, Relaxed) + bytes;
    PEAK.fetch_max(now, Relaxed);
    COUNT.fetch_add(1, Relaxed);
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        grow(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LIVE.fetch_sub(layout.size(), Relaxed);
        grow(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn parameter() -> Vec<f64> {
    let mut x0 = vec![0.0; NA * NX];
    let mut u_prev = vec![0.0; NA * NU];
    let mut x_ref = vec![0.0; NA * NX];
    for i in 0..NA {
        let y = 0.5 * (i as f64 - (NA as f64 - 1.0) / 2.0) + 0.15;
        x0[i * NX..i * NX + 4].copy_from_slice(&[1.2, y, 1.0, 1.0]);
        x_ref[i * NX..i * NX + 3].copy_from_slice(&[6.0, y, 1.0]);
        u_prev[i * NU..(i + 1) * NU].copy_from_slice(&U_REF);
    }
    let obstacles: &[[f64; NO]] = if M > 0 {
        &[[3.0, 0.0, 1.0, 0.8, 10.0]]
    } else {
        &[]
    };
    let mut p = vec![0.0; NP];
    assert!(params::assemble(
        &mut p, &x0, &u_prev, &x_ref, obstacles, None
    ));
    p
}

/// Bytes of the stack painted before the solve (must fit in the measuring thread's stack).
const PAINT: usize = 1 << 20;
const PATTERN: u8 = 0xA5;

/// Fills `PAINT` bytes of free stack below the caller with `PATTERN`; returns their range.
#[inline(never)]
fn paint() -> (usize, usize) {
    let mut buf = [0u8; PAINT];
    for b in buf.iter_mut() {
        // SAFETY: a valid &mut u8; volatile so the writes are not optimised away.
        unsafe { std::ptr::write_volatile(b, PATTERN) };
    }
    std::hint::black_box(&mut buf);
    let lo = buf.as_ptr() as usize;
    (lo, lo + PAINT)
}

/// Lowest address in `lo..hi` whose pattern byte was overwritten.
#[inline(never)]
fn deepest_touched(lo: usize, hi: usize) -> usize {
    (lo..hi)
        // SAFETY: the range is inside this thread's stack mapping (painted by `paint`, now
        // below the live frames); reading it is a measurement, the values are only compared.
        .find(|&a| unsafe { std::ptr::read_volatile(a as *const u8) } != PATTERN)
        .unwrap_or(hi)
}

/// Stack bytes used by `Solver::new` plus a cold and a warm solve (stack painting, in a
/// thread with an 8 MiB stack; the stack grows downwards on all supported targets).
fn stack_need() -> usize {
    let p = parameter();
    let work = move || {
        let marker = 0u8;
        let top = std::hint::black_box(&marker) as *const u8 as usize;
        let (lo, hi) = paint();
        let mut solver = Solver::new();
        let mut z = vec![0.0; NZ];
        cold_start(&mut z);
        solver.solve(&p, &mut z).expect("valid sizes");
        shift_warm_start(&mut z);
        solver.solve(&p, &mut z).expect("valid sizes");
        std::hint::black_box(&z);
        top.saturating_sub(deepest_touched(lo, hi))
    };
    std::thread::Builder::new()
        .stack_size(8 << 20)
        .spawn(work)
        .expect("spawn a thread")
        .join()
        .expect("the measuring thread")
}

fn main() {
    let p = parameter();
    let (live0, count0) = (LIVE.load(Relaxed), COUNT.load(Relaxed));
    PEAK.store(live0, Relaxed);
    let mut solver = Solver::new();
    let heap = LIVE.load(Relaxed) - live0;
    let peak = PEAK.load(Relaxed) - live0;
    let allocations = COUNT.load(Relaxed) - count0;
    let mut z = vec![0.0; NZ];
    cold_start(&mut z);
    solver.solve(&p, &mut z).expect("valid sizes");
    let before = COUNT.load(Relaxed);
    let mut inner = 0;
    for _ in 0..5 {
        shift_warm_start(&mut z);
        inner += solver
            .solve(&p, &mut z)
            .expect("valid sizes")
            .num_inner_iterations;
    }
    let solve_allocations = COUNT.load(Relaxed) - before;
    println!("problem {NAME}: NA = {NA}, N = {N}, M = {M}, NZ = {NZ}, NP = {NP}, NF = {NF}");
    println!("heap_bytes_solver_new = {heap}");
    println!("heap_peak_bytes_solver_new = {peak}");
    println!("allocations_solver_new = {allocations}");
    println!("allocations_in_5_solves = {solve_allocations} ({inner} inner iterations)");

    println!(
        "stack_bytes_solve = {} (Solver::new + cold + warm solve)",
        stack_need()
    );
}
