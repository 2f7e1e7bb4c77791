//! Covariance functions of the range error over the range vector r (from the tag's antenna to
//! the anchor's, in the tag's frame): thesis P1 eq. 1.5 and P2 eq. 2.7,
//!
//! k(r, r′) = θ0 · exp(−a(cos φ)/θ1 − (‖r‖ − ‖r′‖)²/θ2),  cos φ = rᵀr′ / (‖r‖‖r′‖),
//!
//! with a(c) = 1 − c (P1) or √(1 − c) (P2, an exponential kernel in the chordal distance of
//! the directions; valid by P2 Appendix A). Measurements made in similar directions over
//! similar distances have similar errors.

/// Which angle term.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KernelKind {
    /// P1 eq. 1.5: 1 − cos φ.
    P1,
    /// P2 eq. 2.7: √(1 − cos φ).
    P2,
}

use super::norm;

/// A kernel with its parameters θ0 (variance, m²), θ1 (angle scale), θ2 (distance scale, m²).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kernel {
    /// The angle term.
    pub kind: KernelKind,
    /// θ0, θ1, θ2, all positive.
    pub theta: [f64; 3],
}

/// Below this, √(1 − cos φ) is treated as 0 in derivatives (its slope is infinite there).
const TINY: f64 = 1e-6;

/// The parts of one evaluation that the derivatives need.
struct Parts {
    k: f64,
    /// a(cos φ).
    a: f64,
    /// ‖r‖ − ‖r′‖.
    d: f64,
    /// cos φ.
    c: f64,
    nx: f64,
    ny: f64,
}

impl Kernel {
    fn parts(&self, x: &[f64; 3], y: &[f64; 3]) -> Parts {
        let (nx, ny) = (norm(x), norm(y));
        let c = if nx > 0.0 && ny > 0.0 {
            ((x[0] * y[0] + x[1] * y[1] + x[2] * y[2]) / (nx * ny)).clamp(-1.0, 1.0)
        } else {
            1.0
        };
        // Parallel vectors give 1 − c of rounding size (1e-16), whose square root (1e-8) would
        // be noise with an enormous slope: below 1e-12 it is 0.
        let one_minus_c = match 1.0 - c {
            v if v < 1e-12 => 0.0,
            v => v,
        };
        let a = match self.kind {
            KernelKind::P1 => one_minus_c,
            KernelKind::P2 => one_minus_c.sqrt(),
        };
        let d = nx - ny;
        let [t0, t1, t2] = self.theta;
        Parts {
            k: t0 * (-a / t1 - d * d / t2).exp(),
            a,
            d,
            c,
            nx,
            ny,
        }
    }

    /// k(x, y).
    pub fn k(&self, x: &[f64; 3], y: &[f64; 3]) -> f64 {
        self.parts(x, y).k
    }

    /// k(x, x) = θ0.
    pub fn diag(&self) -> f64 {
        self.theta[0]
    }

    /// k(x, y) and its derivatives with respect to log θ0, log θ1, log θ2.
    pub fn k_dtheta(&self, x: &[f64; 3], y: &[f64; 3]) -> (f64, [f64; 3]) {
        let p = self.parts(x, y);
        let [_, t1, t2] = self.theta;
        (p.k, [p.k, p.k * p.a / t1, p.k * p.d * p.d / t2])
    }

    /// The derivative of k(x, y) with respect to x.
    pub fn dk_dx(&self, x: &[f64; 3], y: &[f64; 3]) -> [f64; 3] {
        let p = self.parts(x, y);
        if p.nx == 0.0 || p.ny == 0.0 {
            return [0.0; 3];
        }
        let [_, t1, t2] = self.theta;
        // ∂a/∂c: −1 (P1) or −1/(2a) (P2).
        let da_dc = match self.kind {
            KernelKind::P1 => -1.0,
            KernelKind::P2 if p.a > TINY => -0.5 / p.a,
            KernelKind::P2 => 0.0,
        };
        let mut g = [0.0; 3];
        for i in 0..3 {
            let u = x[i] / p.nx;
            let dc = (y[i] / p.ny - p.c * u) / p.nx;
            g[i] = p.k * (-da_dc * dc / t1 - 2.0 * p.d * u / t2);
        }
        g
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const X: [f64; 3] = [1.2, -0.4, 0.8];
    const Y: [f64; 3] = [0.9, 0.3, 0.8];

    #[test]
    fn same_direction_and_distance_is_theta0_and_the_terms_by_hand() {
        for kind in [KernelKind::P1, KernelKind::P2] {
            let k = Kernel {
                kind,
                theta: [0.3, 0.5, 2.0],
            };
            assert!((k.k(&X, &X) - 0.3).abs() < 1e-12);
            // Same direction, twice as far: only the distance term.
            let far = [2.0 * X[0], 2.0 * X[1], 2.0 * X[2]];
            let n = norm(&X);
            assert!((k.k(&X, &far) - 0.3 * (-(n * n) / 2.0).exp()).abs() < 1e-12);
            // Same distance, at right angles: cos φ = 0, so a = 1 for both kinds.
            let side = [0.0, 0.8, 0.4];
            let side = {
                let s = n / norm(&side);
                [side[0] * s, side[1] * s, side[2] * s]
            };
            assert!((X[0] * side[0] + X[1] * side[1] + X[2] * side[2]).abs() < 1e-12);
            assert!((k.k(&X, &side) - 0.3 * (-1.0f64 / 0.5).exp()).abs() < 1e-12);
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let h: f64 = 1e-6;
        for kind in [KernelKind::P1, KernelKind::P2] {
            let k = Kernel {
                kind,
                theta: [0.3, 0.5, 2.0],
            };
            let (_, dt) = k.k_dtheta(&X, &Y);
            for (i, &dti) in dt.iter().enumerate() {
                let mut up = k;
                up.theta[i] *= h.exp();
                let mut down = k;
                down.theta[i] *= (-h).exp();
                let fd = (up.k(&X, &Y) - down.k(&X, &Y)) / (2.0 * h);
                assert!((fd - dti).abs() < 1e-7, "{kind:?} θ{i}: {fd} vs {dti}");
            }
            let dx = k.dk_dx(&X, &Y);
            for i in 0..3 {
                let (mut up, mut down) = (X, X);
                up[i] += h;
                down[i] -= h;
                let fd = (k.k(&up, &Y) - k.k(&down, &Y)) / (2.0 * h);
                assert!(
                    (fd - dx[i]).abs() < 1e-7,
                    "{kind:?} x{i}: {fd} vs {}",
                    dx[i]
                );
            }
        }
    }
}
