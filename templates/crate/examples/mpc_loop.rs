//! A short closed loop: solve, apply the first inputs, shift the solution as the next warm
//! start, repeat. The "plant" is the solver's own model (its predicted state after one step)
//! pushed by a constant acceleration offset D_X along x (a steady wind); the disturbance
//! observer ([`Estimator`]) learns it from the measured states and sends it in p, so the
//! agents still settle on their set-points (offset-free tracking).
//!
//! `cargo run --release --example mpc_loop [STEPS] [D_X]` (default 40 steps of TS seconds,
//! D_X = 0.3 m/s^2)

use cnmpc_solver::{cold_start, dims::*, params, shift_warm_start, Estimator, Solver};

fn main() {
    let steps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(40);
    let d_x: f64 = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0.3);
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
    let mut estimator = Estimator::new();
    let mut d = vec![0.0; NA * ND];
    let mut p = vec![0.0; NP];
    let mut z = vec![0.0; NZ];
    cold_start(&mut z); // first step only; afterwards the shifted previous solution
    let mut worst_ms: f64 = 0.0;
    for k in 0..steps {
        assert!(params::assemble(
            &mut p,
            &x,
            &u_prev,
            &x_ref,
            obstacles,
            Some(&d)
        ));
        let r = match solver.solve(&p, &mut z) {
            Ok(r) => r,
            Err(e) => {
                eprintln!("step {k}: error {}: {e}", e.code());
                std::process::exit(1);
            }
        };
        let ms = r.solve_time.as_secs_f64() * 1e3;
        worst_ms = worst_ms.max(ms);
        // Apply u0: the next state is the first predicted state (made with the estimate d)
        // plus the velocity change of the part of the offset the estimate misses.
        u_prev.copy_from_slice(&z[..NA * NU]);
        let x_prev = x;
        x.copy_from_slice(&solver.predicted_states()[NA * NX..2 * NA * NX]);
        for i in 0..NA {
            x[i * NX + 3] += TS * (d_x - d[i * ND]);
            for a in 1..ND {
                x[i * NX + 3 + a] -= TS * d[i * ND + a];
            }
        }
        match estimator.update(&x_prev, &u_prev, &x) {
            Ok(estimate) => d.copy_from_slice(estimate),
            Err(e) => {
                eprintln!("step {k}: estimator: {e}");
                std::process::exit(1);
            }
        }
        if k % 5 == 0 || k + 1 == steps {
            println!(
                "t = {:5.2} s: agent 0 at ({:6.3}, {:6.3}, {:6.3}), d_x {:6.3}, {:<24} {:4} inner it., {:7.3} ms",
                (k + 1) as f64 * TS,
                x[0],
                x[1],
                x[2],
                d[0],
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
