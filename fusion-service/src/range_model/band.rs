//! A symmetric positive-definite band matrix and its Cholesky factorisation, for the
//! trajectories' splines: a residual of a uniform cubic B-spline mixes four consecutive
//! knots, so their least-squares systems are banded ([`super::imu`]'s starting positions,
//! [`super::newton`]'s Gauss–Newton steps). O(n·w²) to factor, O(n·w) to solve.

/// A symmetric positive-definite band matrix (upper band of half-width `w`), factorised in
/// place as LLᵀ.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Band {
    n: usize,
    w: usize,
    /// Row i, column i + j at `a[i * (w + 1) + j]`.
    a: Vec<f64>,
}

impl Band {
    pub(crate) fn new(n: usize, w: usize) -> Self {
        Self {
            n,
            w,
            a: vec![0.0; n * (w + 1)],
        }
    }

    /// Add `v` at (i, j), i ≤ j ≤ i + w.
    pub(crate) fn add(&mut self, i: usize, j: usize, v: f64) {
        debug_assert!(i <= j && j <= i + self.w && j < self.n);
        self.a[i * (self.w + 1) + (j - i)] += v;
    }

    pub(crate) fn at(&self, i: usize, j: usize) -> f64 {
        self.a[i * (self.w + 1) + (j - i)]
    }

    /// Cholesky: the upper band becomes Lᵀ. `None` if not positive definite.
    pub(crate) fn factor(&mut self) -> Option<()> {
        let (n, w) = (self.n, self.w);
        for i in 0..n {
            let mut d = self.at(i, i);
            for k in i.saturating_sub(w)..i {
                let u = self.at(k, i);
                d -= u * u;
            }
            if !(d > 0.0 && d.is_finite()) {
                return None;
            }
            let d = d.sqrt();
            self.a[i * (w + 1)] = d;
            for j in i + 1..(i + w + 1).min(n) {
                let mut v = self.at(i, j);
                for k in j.saturating_sub(w)..i {
                    v -= self.at(k, i) * self.at(k, j);
                }
                self.a[i * (w + 1) + (j - i)] = v / d;
            }
        }
        Some(())
    }

    /// Solve (LLᵀ) x = b after [`Band::factor`].
    pub(crate) fn solve(&self, mut b: Vec<f64>) -> Vec<f64> {
        let (n, w) = (self.n, self.w);
        // Lᵀ's transpose forward: L y = b, L(i, k) = U(k, i).
        for i in 0..n {
            let lo = i.saturating_sub(w);
            let v = b[i]
                - (lo..i)
                    .zip(&b[lo..i])
                    .map(|(k, bk)| self.at(k, i) * bk)
                    .sum::<f64>();
            b[i] = v / self.at(i, i);
        }
        for i in (0..n).rev() {
            let hi = (i + w + 1).min(n);
            let v = b[i]
                - (i + 1..hi)
                    .zip(&b[i + 1..hi])
                    .map(|(j, bj)| self.at(i, j) * bj)
                    .sum::<f64>();
            b[i] = v / self.at(i, i);
        }
        b
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_band_solver_agrees_with_a_dense_one() {
        // A random symmetric positive-definite band matrix of half-width 3.
        let (n, w) = (12, 3);
        let mut band = Band::new(n, w);
        let mut dense = nalgebra::DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            for j in i..(i + w + 1).min(n) {
                let v = if i == j {
                    4.0 + i as f64 * 0.1
                } else {
                    ((i * 7 + j * 3) % 5) as f64 * 0.2 - 0.4
                };
                band.add(i, j, v);
                dense[(i, j)] = v;
                dense[(j, i)] = v;
            }
        }
        let b: Vec<f64> = (0..n).map(|i| (i as f64).sin()).collect();
        band.factor().expect("positive definite");
        let x = band.solve(b.clone());
        let want = dense
            .cholesky()
            .unwrap()
            .solve(&nalgebra::DVector::from_vec(b));
        for i in 0..n {
            assert!(
                (x[i] - want[i]).abs() < 1e-12,
                "{i}: {} vs {}",
                x[i],
                want[i]
            );
        }
    }
}
