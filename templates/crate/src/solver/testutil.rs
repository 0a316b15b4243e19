//! Small test problems shared by the solver's unit tests (compiled only under `cfg(test)`).

use super::Problem;

/// Rosenbrock (1 - x)^2 + 100 (y - x^2)^2 on a box, no penalised constraints.
pub struct Rosenbrock {
    pub lo: [f64; 2],
    pub hi: [f64; 2],
}

impl Rosenbrock {
    fn f(z: &[f64]) -> f64 {
        (1.0 - z[0]).powi(2) + 100.0 * (z[1] - z[0] * z[0]).powi(2)
    }
}

impl Problem for Rosenbrock {
    fn dim(&self) -> usize {
        2
    }
    fn dim_f(&self) -> usize {
        0
    }
    fn lower(&self) -> &[f64] {
        &self.lo
    }
    fn upper(&self) -> &[f64] {
        &self.hi
    }
    fn psi_grad(&mut self, z: &[f64], _y: &[f64], _c: f64, g: &mut [f64]) -> f64 {
        let t = z[1] - z[0] * z[0];
        g[0] = -2.0 * (1.0 - z[0]) - 400.0 * z[0] * t;
        g[1] = 200.0 * t;
        Self::f(z)
    }
    fn psi(&mut self, z: &[f64], _y: &[f64], _c: f64) -> f64 {
        Self::f(z)
    }
    fn constraints(&mut self, z: &[f64], _f: &mut [f64]) -> f64 {
        Self::f(z)
    }
}

/// Convex QP 0.5 z'Qz + q'z on a box (dense Q, dimension N).
pub struct Qp<const N: usize> {
    pub q_mat: [[f64; N]; N],
    pub q: [f64; N],
    pub lo: [f64; N],
    pub hi: [f64; N],
}

impl<const N: usize> Qp<N> {
    pub fn grad(&self, z: &[f64], g: &mut [f64]) {
        for ((gi, qi), row) in g.iter_mut().zip(&self.q).zip(&self.q_mat) {
            *gi = qi + row.iter().zip(z).map(|(a, b)| a * b).sum::<f64>();
        }
    }
    fn f(&self, z: &[f64]) -> f64 {
        let mut v = 0.0;
        for i in 0..N {
            v += self.q[i] * z[i];
            for j in 0..N {
                v += 0.5 * z[i] * self.q_mat[i][j] * z[j];
            }
        }
        v
    }
}

impl<const N: usize> Problem for Qp<N> {
    fn dim(&self) -> usize {
        N
    }
    fn dim_f(&self) -> usize {
        0
    }
    fn lower(&self) -> &[f64] {
        &self.lo
    }
    fn upper(&self) -> &[f64] {
        &self.hi
    }
    fn psi_grad(&mut self, z: &[f64], _y: &[f64], _c: f64, g: &mut [f64]) -> f64 {
        self.grad(z, g);
        self.f(z)
    }
    fn psi(&mut self, z: &[f64], _y: &[f64], _c: f64) -> f64 {
        self.f(z)
    }
    fn constraints(&mut self, z: &[f64], _f: &mut [f64]) -> f64 {
        self.f(z)
    }
}

/// min (z1-2)^2 + (z2-1)^2 s.t. F(z) = [z1 + z2 - 1]_+ = 0, z in [-5, 5]^2; optimum (1, 0),
/// multiplier 2.
pub struct HalfPlane {
    pub lo: [f64; 2],
    pub hi: [f64; 2],
}

impl HalfPlane {
    pub fn new() -> Self {
        HalfPlane {
            lo: [-5.0; 2],
            hi: [5.0; 2],
        }
    }
    fn l(z: &[f64]) -> f64 {
        (z[0] - 2.0).powi(2) + (z[1] - 1.0).powi(2)
    }
    fn h(z: &[f64]) -> f64 {
        (z[0] + z[1] - 1.0).max(0.0)
    }
}

impl Problem for HalfPlane {
    fn dim(&self) -> usize {
        2
    }
    fn dim_f(&self) -> usize {
        1
    }
    fn lower(&self) -> &[f64] {
        &self.lo
    }
    fn upper(&self) -> &[f64] {
        &self.hi
    }
    fn psi_grad(&mut self, z: &[f64], y: &[f64], c: f64, g: &mut [f64]) -> f64 {
        let h = Self::h(z);
        let w = if h > 0.0 { y[0] + 2.0 * c * h } else { 0.0 };
        g[0] = 2.0 * (z[0] - 2.0) + w;
        g[1] = 2.0 * (z[1] - 1.0) + w;
        Self::l(z) + y[0] * h + c * h * h
    }
    fn psi(&mut self, z: &[f64], y: &[f64], c: f64) -> f64 {
        let h = Self::h(z);
        Self::l(z) + y[0] * h + c * h * h
    }
    fn constraints(&mut self, z: &[f64], f: &mut [f64]) -> f64 {
        f[0] = Self::h(z);
        Self::l(z)
    }
}

/// Wraps a problem and returns NaN for psi/gradient when `poison(z)` holds.
pub struct Poisoned<P, F: Fn(&[f64]) -> bool> {
    pub inner: P,
    pub poison: F,
}

impl<P: Problem, F: Fn(&[f64]) -> bool> Problem for Poisoned<P, F> {
    fn dim(&self) -> usize {
        self.inner.dim()
    }
    fn dim_f(&self) -> usize {
        self.inner.dim_f()
    }
    fn lower(&self) -> &[f64] {
        self.inner.lower()
    }
    fn upper(&self) -> &[f64] {
        self.inner.upper()
    }
    fn psi_grad(&mut self, z: &[f64], y: &[f64], c: f64, g: &mut [f64]) -> f64 {
        let v = self.inner.psi_grad(z, y, c, g);
        if (self.poison)(z) {
            g.fill(f64::NAN);
            f64::NAN
        } else {
            v
        }
    }
    fn psi(&mut self, z: &[f64], y: &[f64], c: f64) -> f64 {
        let v = self.inner.psi(z, y, c);
        if (self.poison)(z) {
            return f64::NAN;
        }
        v
    }
    fn constraints(&mut self, z: &[f64], f: &mut [f64]) -> f64 {
        self.inner.constraints(z, f)
    }
}

/// A problem that never converges: on an unbounded box the gradient is +-1, flipping sign
/// every call (psi is a large constant), so ||r|| / gamma = 1 forever; each call sleeps, so only
/// a deadline or an iteration cap stops the solver.
pub struct Restless {
    pub calls: usize,
    pub lo: [f64; 1],
    pub hi: [f64; 1],
    pub sleep: std::time::Duration,
}

impl Restless {
    pub fn new(sleep: std::time::Duration) -> Self {
        Restless {
            calls: 0,
            lo: [f64::NEG_INFINITY],
            hi: [f64::INFINITY],
            sleep,
        }
    }
}

impl Problem for Restless {
    fn dim(&self) -> usize {
        1
    }
    fn dim_f(&self) -> usize {
        0
    }
    fn lower(&self) -> &[f64] {
        &self.lo
    }
    fn upper(&self) -> &[f64] {
        &self.hi
    }
    fn psi_grad(&mut self, _z: &[f64], _y: &[f64], _c: f64, g: &mut [f64]) -> f64 {
        self.calls += 1;
        std::thread::sleep(self.sleep);
        g[0] = if self.calls & 1 == 0 { 1.0 } else { -1.0 };
        1e6
    }
    fn psi(&mut self, _z: &[f64], _y: &[f64], _c: f64) -> f64 {
        1e6
    }
    fn constraints(&mut self, _z: &[f64], _f: &mut [f64]) -> f64 {
        1e6
    }
}

/// 0.5 (z1^2 + 1e4 z2^2), unconstrained, except that the value `psi_grad` returns grows by
/// 1e3 per call (`psi` has no drift, so every Lipschitz check passes): every line-search trial
/// looks worse than the current point, so PANOC only ever takes projected-gradient steps.
/// From z = (1, 0), gamma = 0.95 / L with the finite-difference L ~ 7.1e3 (along (1, 1)), so
/// ||r||_inf = gamma z1 ~ 1.3e-4, shrinking by that fraction per iteration.
pub struct Drifting {
    pub calls: usize,
    pub lo: [f64; 2],
    pub hi: [f64; 2],
}

impl Drifting {
    pub fn new() -> Self {
        Drifting {
            calls: 0,
            lo: [f64::NEG_INFINITY; 2],
            hi: [f64::INFINITY; 2],
        }
    }
    fn f(z: &[f64]) -> f64 {
        0.5 * (z[0] * z[0] + 1e4 * z[1] * z[1])
    }
}

impl Problem for Drifting {
    fn dim(&self) -> usize {
        2
    }
    fn dim_f(&self) -> usize {
        0
    }
    fn lower(&self) -> &[f64] {
        &self.lo
    }
    fn upper(&self) -> &[f64] {
        &self.hi
    }
    fn psi_grad(&mut self, z: &[f64], _y: &[f64], _c: f64, g: &mut [f64]) -> f64 {
        self.calls += 1;
        g[0] = z[0];
        g[1] = 1e4 * z[1];
        Self::f(z) + 1e3 * self.calls as f64
    }
    fn psi(&mut self, z: &[f64], _y: &[f64], _c: f64) -> f64 {
        Self::f(z)
    }
    fn constraints(&mut self, z: &[f64], _f: &mut [f64]) -> f64 {
        Self::f(z)
    }
}

/// True when every entry of z lies in [lo, hi] and is finite.
pub fn in_box(z: &[f64], lo: &[f64], hi: &[f64]) -> bool {
    z.iter()
        .zip(lo.iter().zip(hi))
        .all(|(v, (l, h))| v.is_finite() && *v >= *l && *v <= *h)
}

/// [`HalfPlane`] plus a second penalised term F_2 = level + 1e-4 z1 that the decision variables
/// can hardly move (like a constraint on a predicted position the measured state fixes): it
/// stays within 5e-4 of `level` on the box, so the problem is infeasible. `fixed` reports it
/// through `Problem::fixed_terms`.
pub struct HalfPlaneStuck {
    pub inner: HalfPlane,
    pub level: f64,
    pub fixed: bool,
}

impl HalfPlaneStuck {
    pub const SLOPE: f64 = 1e-4;
    /// The stuck term at 0.5, not marked fixed.
    pub fn new() -> Self {
        Self::with(0.5, false)
    }
    pub fn with(level: f64, fixed: bool) -> Self {
        HalfPlaneStuck {
            inner: HalfPlane::new(),
            level,
            fixed,
        }
    }
    fn stuck(&self, z: &[f64]) -> f64 {
        self.level + Self::SLOPE * z[0]
    }
}

impl Problem for HalfPlaneStuck {
    fn dim(&self) -> usize {
        2
    }
    fn dim_f(&self) -> usize {
        2
    }
    fn lower(&self) -> &[f64] {
        &self.inner.lo
    }
    fn upper(&self) -> &[f64] {
        &self.inner.hi
    }
    fn psi_grad(&mut self, z: &[f64], y: &[f64], c: f64, g: &mut [f64]) -> f64 {
        let v = self.inner.psi_grad(z, &y[..1], c, g);
        let s = self.stuck(z);
        g[0] += (y[1] + 2.0 * c * s) * Self::SLOPE;
        v + y[1] * s + c * s * s
    }
    fn psi(&mut self, z: &[f64], y: &[f64], c: f64) -> f64 {
        let s = self.stuck(z);
        self.inner.psi(z, &y[..1], c) + y[1] * s + c * s * s
    }
    fn constraints(&mut self, z: &[f64], f: &mut [f64]) -> f64 {
        f[1] = self.stuck(z);
        self.inner.constraints(z, &mut f[..1])
    }
    fn fixed_terms(&self, depth: &[f64], fixed: &mut [bool]) {
        fixed[0] = false;
        fixed[1] = self.fixed && depth[1] > 0.0;
    }
}
