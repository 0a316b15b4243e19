//! Solve once from a cold start and print the inputs to apply now.
//!
//! `cargo run --release --example solve_once`
//!
//! The state: the agents on a line across y, 1.8 m before a cylinder at x = 3 (if the build
//! has an obstacle slot), flying at 1 m/s towards x = 6.

use cnmpc_solver::{cold_start, dims::*, params, Solver};

fn main() {
    // Assemble p from its blocks: x0 (NA x NX), u_prev (NA x NU), x_ref (NA x NX), obstacles.
    let mut x0 = [0.0; NA * NX];
    let mut u_prev = [0.0; NA * NU];
    let mut x_ref = [0.0; NA * NX];
    for i in 0..NA {
        let y = 0.5 * (i as f64 - (NA as f64 - 1.0) / 2.0) + 0.15;
        x0[i * NX..i * NX + 4].copy_from_slice(&[1.2, y, 1.0, 1.0]); // px, py, pz, vx
        x_ref[i * NX..i * NX + 3].copy_from_slice(&[6.0, y, 1.0]);
        u_prev[i * NU..(i + 1) * NU].copy_from_slice(&U_REF); // hover
    }
    let obstacles: &[[f64; NO]] = if M > 0 {
        &[[3.0, 0.0, 1.0, 0.8, 10.0]] // ox, oy, oz, r, l
    } else {
        &[]
    };
    let mut p = vec![0.0; NP];
    assert!(params::assemble(
        &mut p, &x0, &u_prev, &x_ref, obstacles, None
    ));

    // All memory is allocated here; solve() allocates nothing.
    let mut solver = Solver::new();
    let mut z = vec![0.0; NZ];
    cold_start(&mut z);
    let report = match solver.solve(&p, &mut z) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error {}: {e}", e.code());
            std::process::exit(1);
        }
    };
    println!(
        "{NAME} ({NA} agents, N = {N}): {} after {} outer / {} inner iterations in {:.3} ms",
        report.exit_status,
        report.num_outer_iterations,
        report.num_inner_iterations,
        report.solve_time.as_secs_f64() * 1e3
    );
    println!(
        "cost {:.6}, ||F||_inf {:.3e}",
        report.cost, report.f_inf_norm
    );
    // z is time-major: the first NA * NU values are the inputs to apply now.
    for (i, u) in z[..NA * NU].chunks_exact(NU).enumerate() {
        println!(
            "agent {i}: T = {:.6}, phi_ref = {:.6}, theta_ref = {:.6}",
            u[0], u[1], u[2]
        );
    }
}
