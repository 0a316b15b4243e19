//! The disturbance observer of cnmpc-gen's docs/model.md ("Offset-free tracking").
//!
//! Per agent and axis a scalar Kalman filter with a random-walk model estimates the
//! acceleration offset d that enters v'; the MPC receives it in p's disturbance block
//! ([`crate::dims::P_DIST`]) and tracks the references that hold still against it. The update
//! itself is the generated `observer` kernel, the same CasADi function cnmpc-gen's Python loops
//! evaluate, so every loop (Python, Rust, C) runs the same filter. All memory is allocated in
//! [`Estimator::new`].
//!
//! ```no_run
//! use cnmpc_solver::{dims, Estimator};
//! let mut est = Estimator::new();
//! let (x_prev, u, x_now) = (vec![0.0; dims::NA * dims::NX], vec![0.0; dims::NA * dims::NU],
//!                           vec![0.0; dims::NA * dims::NX]);
//! let d = est.update(&x_prev, &u, &x_now).expect("valid sizes");
//! // copy d into p[dims::P_DIST..dims::P_DIST + dims::NA * dims::ND] before the next solve
//! # let _ = d;
//! ```

use crate::dims::*;
use crate::ffi::casadi as ffi;
use crate::kernels::Workspace;
use crate::solver::status::{check_finite, check_len};
use crate::solver::SolverError;

/// Label of the previous measured state in error messages.
pub const WHAT_PREVIOUS_STATE: &str = "previous state";
/// Label of the applied input in error messages.
pub const WHAT_APPLIED_INPUT: &str = "applied input";
/// Label of the measured state in error messages.
pub const WHAT_MEASURED_STATE: &str = "measured state";
/// Label of a disturbance estimate in error messages.
pub const WHAT_DISTURBANCE: &str = "disturbance";

/// Disturbance estimate of every agent, its variance and the last innovation.
pub struct Estimator {
    d: Vec<f64>,
    var: Vec<f64>,
    innovation: Vec<f64>,
    d_next: [f64; ND],
    var_next: [f64; ND],
    ws: Workspace,
}

impl Default for Estimator {
    fn default() -> Self {
        Self::new()
    }
}

impl Estimator {
    /// An estimator at d = 0 with the initial variance of `estimator.initial_std`.
    pub fn new() -> Estimator {
        Estimator {
            d: vec![0.0; NA * ND],
            var: vec![ESTIMATOR_INITIAL_VARIANCE; NA * ND],
            innovation: vec![0.0; NA * ND],
            d_next: [0.0; ND],
            var_next: [0.0; ND],
            ws: Workspace::new(&[ffi::OBSERVER]),
        }
    }

    /// Back to d = 0 and the initial variance (e.g. after the vehicle landed).
    pub fn reset(&mut self) {
        self.d.iter_mut().for_each(|v| *v = 0.0);
        self.var
            .iter_mut()
            .for_each(|v| *v = ESTIMATOR_INITIAL_VARIANCE);
        self.innovation.iter_mut().for_each(|v| *v = 0.0);
    }

    /// One update from the previous measured state `x_prev` (NA x NX), the input applied
    /// since then `u` (NA x NU) and the state measured now `x_meas` (NA x NX); returns the new
    /// estimate (NA x ND). Wrong lengths or non-finite values are errors and change nothing.
    pub fn update(
        &mut self,
        x_prev: &[f64],
        u: &[f64],
        x_meas: &[f64],
    ) -> Result<&[f64], SolverError> {
        check_len(x_prev.len(), NA * NX, WHAT_PREVIOUS_STATE)?;
        check_len(u.len(), NA * NU, WHAT_APPLIED_INPUT)?;
        check_len(x_meas.len(), NA * NX, WHAT_MEASURED_STATE)?;
        check_finite(x_prev, WHAT_PREVIOUS_STATE)?;
        check_finite(u, WHAT_APPLIED_INPUT)?;
        check_finite(x_meas, WHAT_MEASURED_STATE)?;
        for i in 0..NA {
            let (xs, us, ds) = (
                i * NX..(i + 1) * NX,
                i * NU..(i + 1) * NU,
                i * ND..(i + 1) * ND,
            );
            let mut innovation = [0.0; ND];
            self.ws.eval(
                ffi::OBSERVER.0,
                [
                    &x_prev[xs.clone()],
                    &u[us],
                    &x_meas[xs],
                    &self.d[ds.clone()],
                    &self.var[ds.clone()],
                ],
                [&mut self.d_next, &mut self.var_next, &mut innovation],
            );
            self.d[ds.clone()].copy_from_slice(&self.d_next);
            self.var[ds.clone()].copy_from_slice(&self.var_next);
            self.innovation[ds].copy_from_slice(&innovation);
        }
        Ok(&self.d)
    }

    /// The current estimate, NA x ND (m/s^2).
    pub fn disturbance(&self) -> &[f64] {
        &self.d
    }

    /// The variance of every component of the estimate, NA x ND.
    pub fn variance(&self) -> &[f64] {
        &self.var
    }

    /// The innovation of the last update, NA x ND (m/s^2).
    pub fn innovation(&self) -> &[f64] {
        &self.innovation
    }

    /// Set the estimate (NA x ND), e.g. from a previous flight; the variance is kept.
    pub fn set_disturbance(&mut self, d: &[f64]) -> Result<(), SolverError> {
        check_len(d.len(), NA * ND, WHAT_DISTURBANCE)?;
        check_finite(d, WHAT_DISTURBANCE)?;
        self.d.copy_from_slice(d);
        Ok(())
    }

    /// Write the estimate into the disturbance block of a parameter p (length NP).
    pub fn write_into(&self, p: &mut [f64]) -> Result<(), SolverError> {
        check_len(p.len(), NP, crate::WHAT_PARAMETER)?;
        p[P_DIST..P_DIST + NA * ND].copy_from_slice(&self.d);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hover_state() -> Vec<f64> {
        vec![0.0; NA * NX]
    }

    fn hover_input() -> Vec<f64> {
        (0..NA * NU).map(|k| U_REF[k % NU]).collect()
    }

    #[test]
    fn converges_to_a_constant_offset_and_stays_zero_without_one() {
        let mut est = Estimator::new();
        let (x0, u) = (hover_state(), hover_input());
        // No offset: the model's own prediction, the estimate stays 0.
        let mut x1 = x0.clone();
        for i in 0..NA {
            x1[i * NX + 5] = TS * (U_REF[0] - G);
        }
        for _ in 0..50 {
            est.update(&x0, &u, &x1).unwrap();
        }
        assert!(est.disturbance().iter().all(|d| d.abs() < 1e-9));
        // An offset of (0.3, -0.2, 0.1) m/s^2 measured as its velocity change.
        let offset = [0.3, -0.2, 0.1];
        let mut x2 = x1.clone();
        for i in 0..NA {
            for (a, o) in offset.iter().enumerate() {
                x2[i * NX + 3 + a] += TS * o;
            }
        }
        for _ in 0..400 {
            est.update(&x0, &u, &x2).unwrap();
        }
        for i in 0..NA {
            for (a, o) in offset.iter().enumerate() {
                assert!((est.disturbance()[i * ND + a] - o).abs() < 1e-6);
            }
        }
        let mut p = vec![0.0; NP];
        est.write_into(&mut p).unwrap();
        assert_eq!(&p[P_DIST..P_DIST + NA * ND], est.disturbance());
        est.reset();
        assert!(est.disturbance().iter().all(|d| *d == 0.0));
    }

    #[test]
    fn bad_input_is_an_error_and_changes_nothing() {
        let mut est = Estimator::new();
        let (x0, u) = (hover_state(), hover_input());
        let e = est.update(&x0[1..], &u, &x0).unwrap_err();
        assert!(e.to_string().contains(WHAT_PREVIOUS_STATE));
        let mut bad = x0.clone();
        bad[3] = f64::NAN;
        let e = est.update(&x0, &u, &bad).unwrap_err();
        assert!(e.to_string().contains(WHAT_MEASURED_STATE));
        assert!(est.set_disturbance(&[0.0; 2]).is_err());
        assert!(est.disturbance().iter().all(|d| *d == 0.0));
        assert!(est
            .variance()
            .iter()
            .all(|v| *v == ESTIMATOR_INITIAL_VARIANCE));
    }
}
