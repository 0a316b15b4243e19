//! A short closed loop: solve, apply the first inputs, shift the solution as the next warm
//! start, repeat. The "plant" is the solver's own model (its predicted state after one step).
//!
//! `cargo run --release --example mpc_loop [STEPS]` (default 40 steps of TS seconds)

use cnmpc_solver::{cold_start, dims::*, params, shift_warm_start, Solver};

fn main() {
    let steps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let mut x = [0.0; NA * NX];
    let mut u_prev = [0.0; NA * NU];
    let mut x_ref = [0.0; NA * NX];
    for i in 0..NA {
        let y = 0.5 * (i as f64 - (NA as f64 - 1.0) / 2.0) + 0.15;
        x[i * NX..i * NX + 3].copy_from_slice(&[0.0, y, 1.0]);
        x_ref[i * NX..i * NX + 3].copy_from_slice(&[6.0, y, 1.0]);
        u_prev[i * NU..(i + 1) * NU].copy_from_slice(&U_REF);
    }
    let obstacles: &[[f64; NO]] = if M > 0 {
        &[[3.0, 0.0, 1.0, 0.8, 10.0]]
    } else {
        &[]
    };

    let mut solver = Solver::new();
    let mut p = vec![0.0; NP];
    let mut z = vec![0.0; NZ];
    cold_start(&mut z); // first step only; afterwards the shifted previous solution
    let mut worst_ms: f64 = 0.0;
    for k in 0..steps {
        assert!(params::assemble(&mut p, &x, &u_prev, &x_ref, obstacles));
        let r = match solver.solve(&p, &mut z) {
            Ok(r) => r,
            Err(e) => {
                eprintln!("step {k}: error {}: {e}", e.code());
                std::process::exit(1);
            }
        };
        let ms = r.solve_time.as_secs_f64() * 1e3;
        worst_ms = worst_ms.max(ms);
        // Apply u0; with a perfect model the next state is the first predicted state.
        u_prev.copy_from_slice(&z[..NA * NU]);
        x.copy_from_slice(&solver.predicted_states()[NA * NX..2 * NA * NX]);
        if k % 5 == 0 || k + 1 == steps {
            println!(
                "t = {:5.2} s: agent 0 at ({:6.3}, {:6.3}, {:6.3}), {:<24} {:4} inner it., {:7.3} ms",
                (k + 1) as f64 * TS,
                x[0],
                x[1],
                x[2],
                r.exit_status.as_str(),
                r.num_inner_iterations,
                ms
            );
        }
        shift_warm_start(&mut z);
    }
    println!(
        "{steps} steps, slowest solve {worst_ms:.3} ms (period {:.0} ms)",
        TS * 1e3
    );
}
