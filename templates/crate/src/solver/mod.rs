//! Problem-agnostic solver core: L-BFGS, PANOC on a box, and the outer penalty /
//! augmented-Lagrangian loop (Stella et al. 2017; Sathya et al. 2018).
//!
//! Everything here uses `std` only and allocates only in constructors, so a workspace built
//! once can be reused every MPC step. Entry point: [`OuterSolver`].

pub mod lbfgs;
pub mod outer;
pub mod panoc;
pub mod status;
#[cfg(test)]
mod testutil;

pub use outer::{Method, OuterSolver, Settings, SolveOptions, Workspace};
pub use panoc::panoc_solve;
pub use panoc::{PanocCache, PanocReport, PanocSettings};
pub use status::{ErrorCode, ExitStatus, Report, SolverError};

/// The optimisation problem min_z l(z) s.t. z in Z (a box), F(z) = 0 with F(z) >= 0,
/// handled as min_{z in Z} psi(z) = l(z) + y'F(z) + c ||F(z)||^2.
pub trait Problem {
    /// n: number of decision variables.
    fn dim(&self) -> usize;
    /// n_f: number of penalised constraints, F(z) >= 0, want F(z) = 0.
    fn dim_f(&self) -> usize;
    /// Lower bounds of the box Z, length n (may be -inf).
    fn lower(&self) -> &[f64];
    /// Upper bounds of the box Z, length n (may be +inf).
    fn upper(&self) -> &[f64];
    /// psi(z) = l(z) + the penalty terms of F with multipliers y and penalty c (for equality
    /// constraints: sum_f y_f F_f(z) + c * sum_f F_f(z)^2); writes grad psi into `grad`.
    fn psi_grad(&mut self, z: &[f64], y: &[f64], c: f64, grad: &mut [f64]) -> f64;
    /// psi(z) only (cheaper; used by the line search).
    fn psi(&mut self, z: &[f64], y: &[f64], c: f64) -> f64;
    /// Writes F(z) into `f` (length n_f), returns l(z) (cost without penalty).
    fn constraints(&mut self, z: &[f64], f: &mut [f64]) -> f64;
    /// The violation depth of every term at `z` into `depth` (length n_f): how far the term
    /// is from being met, in the units the infeasibility tolerance is stated in (for the MPC
    /// problem metres inside a cylinder, radians of rate excess); 0 when met. Called right
    /// after [`Problem::constraints`] at the same `z`, with the `f` it wrote. The default
    /// takes F itself as the depth.
    fn depths(&mut self, z: &[f64], f: &[f64], depth: &mut [f64]) {
        let _ = z;
        depth.copy_from_slice(f);
    }
    /// Marks in `fixed` (length n_f) the violated terms (depth > 0 in `depth`, as written by
    /// [`Problem::depths`]) that z can change by a negligible amount at most at the point of
    /// the last evaluation (for the MPC problem: terms at the first predicted states, which the
    /// measured state fixes), so that one deeper than the tolerance is evidence of
    /// infeasibility. Called right after [`Problem::depths`]. The default marks none.
    fn fixed_terms(&self, depth: &[f64], fixed: &mut [bool]) {
        let _ = depth;
        fixed.iter_mut().for_each(|f| *f = false);
    }
    /// Penalty per term for the terms the outer loop declared unreachable: `c_held[i] > 0`
    /// replaces c for term i in psi, its gradient and the multiplier update (0: use c), so an
    /// unreachable term keeps the pull it had instead of one that grows with c. The default
    /// ignores it (every term uses c).
    fn hold_penalties(&mut self, c_held: &[f64]) {
        let _ = c_held;
    }
    /// Augmented-Lagrangian multiplier update after an inner solve ended at `z` with penalty
    /// `c`; `f` holds F(z) as written by [`Problem::constraints`].
    ///
    /// The default, y <- y + 2 c F, is the update for equality constraints F(z) = 0. A problem
    /// whose F is \[g\]_+ of inequalities g(z) <= 0, and whose psi uses the shifted form
    /// c \[g + y / (2c)\]_+^2, overrides this with y <- \[y + 2 c g\]_+ (which may decrease y).
    fn update_multipliers(&mut self, z: &[f64], f: &[f64], c: f64, y: &mut [f64]) {
        let _ = z;
        let two_c = 2.0 * c;
        for (yi, &fi) in y.iter_mut().zip(f) {
            *yi += two_c * fi;
        }
    }
}
