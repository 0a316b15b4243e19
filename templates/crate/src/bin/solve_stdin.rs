//! solve-stdin: a minimal in-process driver for tests and scripts (no network).
//!
//! Reads one request per line from stdin: NP numbers (the parameter p), optionally followed by
//! NZ numbers (the initial guess). Each line is one `Session::solve_next`, the policy of the TCP
//! server: without a guess the previous solution shifted by one step is used (a cold start for
//! the first line); a guess keeps the carried multipliers and penalty. `--cold` makes every line
//! a cold start (`cold_start`: the cold-start guess or the line's guess, zero multipliers).
//! Writes one line per request:
//! `OK status outer inner norm_fpr f_inf f2 cost penalty solve_time_s v_obs v_sep v_rate
//! num_unreachable num_violated max_depth z...` (the TCP answer's members of those names; see
//! cnmpc-gen's docs/protocol.md, "solve-stdin") or `ERR code message`. `--no-time-limit` disables the time limit of the settings;
//! `--threads N` solves on N threads (1 to 64; the answers do not depend on it).
//!
//! `--eval` instead reads `p z c` (NP + NZ + 1 numbers) and writes
//! `EVAL psi psi_value_only cost grad[NZ] F[NF]`: the crate's own evaluation of psi = l + c |F|^2, for checking
//! it against the CasADi OCP.

use cnmpc_solver::mpc::MpcProblem;
use cnmpc_solver::solver::Problem;
use cnmpc_solver::{dims, NextStart, Session, Solver};
use std::io::{self, BufRead, BufWriter, Write};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.iter().any(|a| a == "--help" || a == "-h") {
        println!(
            "usage: solve-stdin [--cold] [--no-time-limit] [--threads N] [--eval]\n\
             each stdin line: {} parameter values [+ {} initial-guess values]",
            dims::NP,
            dims::NZ
        );
        return;
    }
    if args.iter().any(|a| a == "--eval") {
        evaluate_lines();
        return;
    }
    let always_cold = args.iter().any(|a| a == "--cold");
    let mut solver = Solver::new();
    if args.iter().any(|a| a == "--no-time-limit") {
        let mut s = *solver.settings();
        s.max_time = None;
        if let Err(e) = solver.set_settings(&s) {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
    if let Some(k) = args.iter().position(|a| a == "--threads") {
        let n = args.get(k + 1).and_then(|v| v.parse::<usize>().ok());
        if let Err(e) = n.map_or(Err("--threads needs a number".to_string()), |n| {
            solver.set_threads(n).map_err(|e| format!("--threads: {e}"))
        }) {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
    let mut session = Session::with_solver(solver);
    let mut values: Vec<f64> = Vec::with_capacity(dims::NP + dims::NZ);
    let stdout = io::stdout();
    let mut out = BufWriter::new(stdout.lock());
    for line in io::stdin().lock().lines() {
        let Ok(line) = line else { break };
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        values.clear();
        let mut bad = None;
        for (k, tok) in line.split_whitespace().enumerate() {
            match tok.parse::<f64>() {
                Ok(v) => values.push(v),
                Err(_) => {
                    bad = Some(k);
                    break;
                }
            }
        }
        let reply = if let Some(k) = bad {
            format!("ERR 1000 token {k} is not a number")
        } else if values.len() != dims::NP && values.len() != dims::NP + dims::NZ {
            format!(
                "ERR 3003 expected {} values (p) or {} (p and initial guess), got {}",
                dims::NP,
                dims::NP + dims::NZ,
                values.len()
            )
        } else {
            let (p, guess) = values.split_at(dims::NP);
            let start = NextStart {
                initial_guess: (!guess.is_empty()).then_some(guess),
                cold_start: always_cold,
                ..NextStart::default()
            };
            match session.solve_next(p, &start) {
                Ok(step) => {
                    let r = step.report;
                    let v = session.solver().family_violations();
                    let mut s = format!(
                        "OK {} {} {} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {} {} {:e}",
                        r.exit_status.as_str(),
                        r.num_outer_iterations,
                        r.num_inner_iterations,
                        r.last_problem_norm_fpr,
                        r.f_inf_norm,
                        r.f2_norm,
                        r.cost,
                        r.penalty,
                        r.solve_time.as_secs_f64(),
                        v[0],
                        v[1],
                        v[2],
                        r.num_unreachable,
                        r.num_violated,
                        r.max_depth
                    );
                    for x in session.solution() {
                        s.push(' ');
                        s.push_str(&format!("{x:e}"));
                    }
                    s
                }
                Err(e) => format!("ERR {} {e}", e.code()),
            }
        };
        if writeln!(out, "{reply}").and_then(|_| out.flush()).is_err() {
            break;
        }
    }
}

/// `--eval`: psi, cost, gradient and F of the crate's MPC problem at given (p, z, c).
fn evaluate_lines() {
    let mut problem = MpcProblem::new();
    let zeros = vec![0.0; dims::NF];
    let mut grad = vec![0.0; dims::NZ];
    let mut f = vec![0.0; dims::NF];
    let stdout = io::stdout();
    let mut out = BufWriter::new(stdout.lock());
    for line in io::stdin().lock().lines() {
        let Ok(line) = line else { break };
        let v: Result<Vec<f64>, _> = line.split_whitespace().map(str::parse::<f64>).collect();
        let reply = match v {
            Ok(v) if v.len() == dims::NP + dims::NZ + 1 => {
                let (p, rest) = v.split_at(dims::NP);
                let (z, c) = rest.split_at(dims::NZ);
                problem.set_parameter(p);
                let psi = problem.psi_grad(z, &zeros, c[0], &mut grad);
                let psi_only = problem.psi(z, &zeros, c[0]);
                let cost = problem.constraints(z, &mut f);
                let mut s = format!("EVAL {psi:e} {psi_only:e} {cost:e}");
                for x in grad.iter().chain(f.iter()) {
                    s.push_str(&format!(" {x:e}"));
                }
                s
            }
            _ => format!("ERR 1000 expected {} numbers", dims::NP + dims::NZ + 1),
        };
        if writeln!(out, "{reply}").and_then(|_| out.flush()).is_err() {
            break;
        }
    }
}
