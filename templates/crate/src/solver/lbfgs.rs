//! Limited-memory BFGS buffer for PANOC's quasi-Newton directions.
//!
//! Stores the last `m` pairs (s, y) in a ring buffer allocated once; `apply` runs the two-loop
//! recursion in place with the usual initial scaling H0 = s'y / y'y of the newest pair.
//! Pairs are filtered by the curvature safeguard of the PANOC paper (Stella et al. 2017):
//! a pair is stored only if s'y / s's >= eps * ||r||^alpha.

/// Default safeguard constant eps in s'y / s's >= eps ||r||^alpha.
pub const DEFAULT_CBFGS_EPSILON: f64 = 1e-12;
/// Default safeguard exponent alpha in s'y / s's >= eps ||r||^alpha.
pub const DEFAULT_CBFGS_ALPHA: f64 = 1.0;
/// Pairs with s'y at or below this absolute value are always rejected (numerically useless).
const MIN_SY: f64 = 1e-300;

/// L-BFGS memory of fixed size `m` for vectors of length `n`; never allocates after `new`.
#[derive(Debug, Clone)]
pub struct Lbfgs {
    n: usize,
    m: usize,
    /// s vectors, row-major: slot k occupies s[k*n..(k+1)*n].
    s: Vec<f64>,
    /// y vectors, same layout.
    y: Vec<f64>,
    /// 1 / s'y per slot.
    rho: Vec<f64>,
    /// Two-loop scratch, one per slot.
    alpha: Vec<f64>,
    /// s'y / y'y of the newest pair (H0 scaling).
    h0: f64,
    /// Slot of the newest pair.
    newest: usize,
    /// Number of valid pairs (<= m).
    len: usize,
    eps: f64,
    alpha_exp: f64,
}

impl Lbfgs {
    /// Buffer for vectors of length `n` with memory `m` (m = 0 gives H = identity).
    pub fn new(n: usize, m: usize) -> Self {
        Lbfgs {
            n,
            m,
            s: vec![0.0; n * m],
            y: vec![0.0; n * m],
            rho: vec![0.0; m],
            alpha: vec![0.0; m],
            h0: 1.0,
            newest: 0,
            len: 0,
            eps: DEFAULT_CBFGS_EPSILON,
            alpha_exp: DEFAULT_CBFGS_ALPHA,
        }
    }

    /// Changes the curvature-safeguard constants (eps, alpha) used by `update`.
    pub fn with_safeguard(mut self, eps: f64, alpha: f64) -> Self {
        self.eps = eps;
        self.alpha_exp = alpha;
        self
    }

    /// Vector length n.
    pub fn dim(&self) -> usize {
        self.n
    }

    /// Memory m (maximum number of stored pairs).
    pub fn memory(&self) -> usize {
        self.m
    }

    /// Number of pairs currently stored.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when no pair is stored (then `apply` is the identity).
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Forgets all pairs (called by PANOC whenever gamma changes).
    pub fn reset(&mut self) {
        self.len = 0;
        self.newest = 0;
        self.h0 = 1.0;
    }

    /// Offers the pair (s, y); returns whether it was stored.
    ///
    /// `r_norm` is ||r|| used in the safeguard s'y / s's >= eps ||r||^alpha. Non-finite, tiny or
    /// negative-curvature pairs are rejected. Slices must have length n (else rejected).
    pub fn update(&mut self, s: &[f64], y: &[f64], r_norm: f64) -> bool {
        if s.len() != self.n || y.len() != self.n {
            return false;
        }
        let (mut sy, mut ss, mut yy) = (0.0, 0.0, 0.0);
        for (&si, &yi) in s.iter().zip(y) {
            sy += si * yi;
            ss += si * si;
            yy += yi * yi;
        }
        if !self.accept(sy, ss, yy, r_norm) {
            return false;
        }
        let slot = self.next_slot();
        let n = self.n;
        self.s[slot * n..(slot + 1) * n].copy_from_slice(s);
        self.y[slot * n..(slot + 1) * n].copy_from_slice(y);
        self.commit(slot, sy, yy);
        true
    }

    /// Same as `update` with s = x_new - x_old and y = g_new - g_old, computed directly into
    /// the ring buffer (no temporaries).
    pub fn update_diff(
        &mut self,
        x_new: &[f64],
        x_old: &[f64],
        g_new: &[f64],
        g_old: &[f64],
        r_norm: f64,
    ) -> bool {
        let n = self.n;
        if self.m == 0
            || x_new.len() != n
            || x_old.len() != n
            || g_new.len() != n
            || g_old.len() != n
        {
            return false;
        }
        let slot = self.next_slot();
        let (mut sy, mut ss, mut yy) = (0.0, 0.0, 0.0);
        {
            let sk = &mut self.s[slot * n..(slot + 1) * n];
            let yk = &mut self.y[slot * n..(slot + 1) * n];
            for i in 0..n {
                let si = x_new[i] - x_old[i];
                let yi = g_new[i] - g_old[i];
                sk[i] = si;
                yk[i] = yi;
                sy += si * yi;
                ss += si * si;
                yy += yi * yi;
            }
        }
        // The slot written is not yet counted (when full it held the oldest pair, which is
        // overwritten either way; when rejected we drop that oldest pair, see below).
        if !self.accept(sy, ss, yy, r_norm) {
            if self.len == self.m {
                // The oldest pair was overwritten: the buffer now holds m - 1 valid pairs.
                self.len -= 1;
            }
            return false;
        }
        self.commit(slot, sy, yy);
        true
    }

    fn accept(&self, sy: f64, ss: f64, yy: f64, r_norm: f64) -> bool {
        if self.m == 0 || !sy.is_finite() || !ss.is_finite() || !yy.is_finite() {
            return false;
        }
        if sy <= MIN_SY || ss <= 0.0 || yy <= 0.0 {
            return false;
        }
        let bound = if r_norm.is_finite() && r_norm > 0.0 {
            self.eps * r_norm.powf(self.alpha_exp)
        } else {
            0.0
        };
        sy / ss >= bound
    }

    /// Slot that the next accepted pair goes to.
    fn next_slot(&self) -> usize {
        if self.len == 0 {
            0
        } else {
            (self.newest + 1) % self.m
        }
    }

    fn commit(&mut self, slot: usize, sy: f64, yy: f64) {
        self.rho[slot] = 1.0 / sy;
        self.h0 = sy / yy;
        self.newest = slot;
        if self.len < self.m {
            self.len += 1;
        }
    }

    /// Replaces q by H q (two-loop recursion); identity when empty. `q` must have length n.
    pub fn apply(&mut self, q: &mut [f64]) {
        if self.len == 0 || q.len() != self.n {
            return;
        }
        let n = self.n;
        let m = self.m;
        // Newest to oldest.
        for k in 0..self.len {
            let slot = (self.newest + m - k) % m;
            let sk = &self.s[slot * n..(slot + 1) * n];
            let yk = &self.y[slot * n..(slot + 1) * n];
            let a = self.rho[slot] * dot(sk, q);
            self.alpha[slot] = a;
            for (qi, &yi) in q.iter_mut().zip(yk) {
                *qi -= a * yi;
            }
        }
        let h0 = self.h0;
        for qi in q.iter_mut() {
            *qi *= h0;
        }
        // Oldest to newest.
        for k in (0..self.len).rev() {
            let slot = (self.newest + m - k) % m;
            let sk = &self.s[slot * n..(slot + 1) * n];
            let yk = &self.y[slot * n..(slot + 1) * n];
            let b = self.rho[slot] * dot(yk, q);
            let coef = self.alpha[slot] - b;
            for (qi, &si) in q.iter_mut().zip(sk) {
                *qi += coef * si;
            }
        }
    }
}

/// Dot product with four independent accumulators, so the compiler can vectorise it (a plain
/// `sum()` is a sequential chain of additions).
#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0; 4];
    let (ca, ra) = a.split_at(a.len() - a.len() % 4);
    let (cb, rb) = b.split_at(ca.len());
    for (x, y) in ca.chunks_exact(4).zip(cb.chunks_exact(4)) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    let tail: f64 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    fn matvec(a: &[[f64; 3]; 3], x: &[f64]) -> [f64; 3] {
        let mut out = [0.0; 3];
        for i in 0..3 {
            out[i] = (0..3).map(|j| a[i][j] * x[j]).sum();
        }
        out
    }

    #[test]
    fn empty_is_identity() {
        let mut l = Lbfgs::new(3, 5);
        let mut q = [1.0, -2.0, 3.0];
        l.apply(&mut q);
        assert_eq!(q, [1.0, -2.0, 3.0]);
        assert!(l.is_empty());
    }

    #[test]
    fn secant_equation_holds_for_newest_pair() {
        let a = [[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]];
        let mut l = Lbfgs::new(3, 2);
        let dirs = [
            [1.0, 0.0, 0.0],
            [0.3, 1.0, -0.2],
            [0.1, -0.4, 1.0],
            [1.0, 1.0, 1.0],
        ];
        for d in &dirs {
            let y = matvec(&a, d);
            assert!(l.update(d, &y, 1.0));
            let mut q = y;
            l.apply(&mut q);
            for i in 0..3 {
                assert!((q[i] - d[i]).abs() < 1e-12, "H y != s");
            }
        }
        assert_eq!(l.len(), 2);
    }

    #[test]
    fn update_diff_matches_update() {
        let a = [[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]];
        let mut l1 = Lbfgs::new(3, 2);
        let mut l2 = Lbfgs::new(3, 2);
        let pts = [
            [0.0, 0.0, 0.0],
            [1.0, 0.5, 0.0],
            [0.2, 1.0, -1.0],
            [2.0, 0.0, 1.0],
        ];
        for w in pts.windows(2) {
            let s: Vec<f64> = (0..3).map(|i| w[1][i] - w[0][i]).collect();
            let g0 = matvec(&a, &w[0]);
            let g1 = matvec(&a, &w[1]);
            let y: Vec<f64> = (0..3).map(|i| g1[i] - g0[i]).collect();
            assert!(l1.update(&s, &y, 1.0));
            assert!(l2.update_diff(&w[1], &w[0], &g1, &g0, 1.0));
        }
        let mut q1 = [0.3, -1.0, 2.0];
        let mut q2 = q1;
        l1.apply(&mut q1);
        l2.apply(&mut q2);
        for i in 0..3 {
            assert!((q1[i] - q2[i]).abs() < 1e-14);
        }
    }

    #[test]
    fn safeguard_rejects_bad_pairs() {
        let mut l = Lbfgs::new(2, 3);
        assert!(!l.update(&[1.0, 0.0], &[-1.0, 0.0], 1.0)); // negative curvature
        assert!(!l.update(&[1.0, 0.0], &[0.0, 1.0], 1.0)); // s'y = 0
        assert!(!l.update(&[f64::NAN, 0.0], &[1.0, 0.0], 1.0));
        assert!(!l.update(&[1.0, 0.0], &[1e-13, 0.0], 1.0)); // s'y/s's < eps ||r||
        assert!(!l.update(&[1.0], &[1.0], 1.0)); // wrong length
        assert!(l.is_empty());
        assert!(l.update(&[1.0, 0.0], &[2.0, 0.0], 1.0));
        assert_eq!(l.len(), 1);
        l.reset();
        assert!(l.is_empty());
        let mut z = Lbfgs::new(2, 0);
        assert!(!z.update(&[1.0, 0.0], &[2.0, 0.0], 1.0));
        let mut q = [1.0, 2.0];
        z.apply(&mut q);
        assert_eq!(q, [1.0, 2.0]);
    }

    #[test]
    fn rejected_diff_when_full_keeps_consistent_state() {
        let mut l = Lbfgs::new(1, 2);
        assert!(l.update_diff(&[1.0], &[0.0], &[2.0], &[0.0], 1.0));
        assert!(l.update_diff(&[2.0], &[1.0], &[4.0], &[2.0], 1.0));
        assert_eq!(l.len(), 2);
        assert!(!l.update_diff(&[3.0], &[2.0], &[1.0], &[4.0], 1.0));
        assert_eq!(l.len(), 1);
        let mut q = [2.0];
        l.apply(&mut q);
        assert!((q[0] - 1.0).abs() < 1e-14);
        assert!(l.update_diff(&[4.0], &[3.0], &[3.0], &[1.0], 1.0));
        assert_eq!(l.len(), 2);
    }
}
