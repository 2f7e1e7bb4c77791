//! Covariance functions of the range error over the range vector r (from the tag's antenna to
//! the anchor's): thesis P1 eq. 1.5 and P2 eq. 2.7 over r in the tag's frame,
//!
//! k(r, r′) = θ0 · exp(−a(cos φ)/θ1 − (‖r‖ − ‖r′‖)²/θ2),  cos φ = rᵀr′ / (‖r‖‖r′‖),
//!
//! with a(c) = 1 − c (P1) or √(1 − c) (P2, an exponential kernel in the chordal distance of
//! the directions; valid by P2 Appendix A); and P1 eq. 1.7, which adds the same vector in the
//! anchor's frame when the anchors' attitudes are known,
//!
//! k(x, x′) = θ0 · exp(−(1 − cos φ)/θ1 − (1 − cos ψ)/θ3 − (‖r‖ − ‖r′‖)²/θ2),
//! cos ψ = ᴬrᵀᴬr′ / (‖ᴬr‖‖ᴬr′‖).
//!
//! The thesis' text of eq. 1.7 lost its fractions in extraction; θ3, the anchor angle's own
//! scale, is our reading (it contains one scale shared with θ1 as a special case). Measurements
//! made in similar directions (seen from both antennas) over similar distances have similar
//! errors.

/// Which kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KernelKind {
    /// P1 eq. 1.5: 1 − cos φ.
    P1,
    /// P2 eq. 2.7: √(1 − cos φ).
    P2,
    /// P1 eq. 1.7: 1 − cos φ and 1 − cos ψ (the anchor's frame too).
    P1Anchor,
}

impl KernelKind {
    /// The input's dimension: the range vector in the tag's frame (3), and in the anchor's (6).
    pub fn dim(self) -> usize {
        match self {
            Self::P1 | Self::P2 => 3,
            Self::P1Anchor => 6,
        }
    }

    /// How many θ it has.
    pub fn n_theta(self) -> usize {
        match self {
            Self::P1 | Self::P2 => 3,
            Self::P1Anchor => 4,
        }
    }

    /// Whether it needs the anchors' attitudes.
    pub fn uses_anchor_frame(self) -> bool {
        self == Self::P1Anchor
    }
}

/// A GP input: the range vector in the tag's frame (entries 0–2, m), then the same vector in
/// the anchor's frame (3–5; zero, and unused, for the tag-frame kernels).
pub type Input = [f64; 6];

use super::norm;

/// A kernel with its parameters θ0 (variance, m²), θ1 (angle scale), θ2 (distance scale, m²)
/// and, for [`KernelKind::P1Anchor`], θ3 (the anchor angle's scale).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kernel {
    /// Which kernel.
    pub kind: KernelKind,
    /// θ0 … θ3, all positive; θ3 only counts for [`KernelKind::P1Anchor`] (the others keep
    /// it at 1).
    pub theta: [f64; 4],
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
    /// 1 − cos ψ (0 for the tag-frame kernels).
    aa: f64,
    /// cos ψ.
    ca: f64,
    /// ‖ᴬr‖, ‖ᴬr′‖.
    nxa: f64,
    nya: f64,
}

/// cos of the angle between `x` and `y` of norms `nx`, `ny` (1 if either is zero), and
/// 1 − cos with rounding-size values as 0.
fn cosine(x: &[f64], y: &[f64], nx: f64, ny: f64) -> (f64, f64) {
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
    (c, one_minus_c)
}

impl Kernel {
    fn parts(&self, x: &Input, y: &Input) -> Parts {
        let (nx, ny) = (norm(x), norm(y));
        let (c, one_minus_c) = cosine(x, y, nx, ny);
        let a = match self.kind {
            KernelKind::P1 | KernelKind::P1Anchor => one_minus_c,
            KernelKind::P2 => one_minus_c.sqrt(),
        };
        let (mut aa, mut ca, mut nxa, mut nya) = (0.0, 1.0, 0.0, 0.0);
        if self.kind.uses_anchor_frame() {
            (nxa, nya) = (norm(&x[3..]), norm(&y[3..]));
            (ca, aa) = cosine(&x[3..], &y[3..], nxa, nya);
        }
        let d = nx - ny;
        let [t0, t1, t2, t3] = self.theta;
        Parts {
            // aa is 0 for the tag-frame kernels.
            k: t0 * (-a / t1 - aa / t3 - d * d / t2).exp(),
            a,
            d,
            c,
            nx,
            ny,
            aa,
            ca,
            nxa,
            nya,
        }
    }

    /// k(x, y).
    pub fn k(&self, x: &Input, y: &Input) -> f64 {
        self.parts(x, y).k
    }

    /// k(x, x) = θ0.
    pub fn diag(&self) -> f64 {
        self.theta[0]
    }

    /// k(x, y) and its derivatives with respect to log θ0 … log θ3 (the last 0 for the
    /// tag-frame kernels).
    pub fn k_dtheta(&self, x: &Input, y: &Input) -> (f64, [f64; 4]) {
        let p = self.parts(x, y);
        let [_, t1, t2, t3] = self.theta;
        (
            p.k,
            [p.k, p.k * p.a / t1, p.k * p.d * p.d / t2, p.k * p.aa / t3],
        )
    }

    /// The derivative of k(x, y) with respect to x (entries 3–5 zero for the tag-frame
    /// kernels).
    pub fn dk_dx(&self, x: &Input, y: &Input) -> Input {
        let p = self.parts(x, y);
        let mut g = [0.0; 6];
        if p.nx == 0.0 || p.ny == 0.0 {
            return g;
        }
        let [_, t1, t2, t3] = self.theta;
        // ∂a/∂c: −1 (P1) or −1/(2a) (P2).
        let da_dc = match self.kind {
            KernelKind::P1 | KernelKind::P1Anchor => -1.0,
            KernelKind::P2 if p.a > TINY => -0.5 / p.a,
            KernelKind::P2 => 0.0,
        };
        for i in 0..3 {
            let u = x[i] / p.nx;
            let dc = (y[i] / p.ny - p.c * u) / p.nx;
            g[i] = p.k * (-da_dc * dc / t1 - 2.0 * p.d * u / t2);
        }
        if self.kind.uses_anchor_frame() && p.nxa > 0.0 && p.nya > 0.0 {
            for i in 0..3 {
                let u = x[3 + i] / p.nxa;
                let dc = (y[3 + i] / p.nya - p.ca * u) / p.nxa;
                g[3 + i] = p.k * dc / t3;
            }
        }
        g
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tag-frame parts; anchor-frame parts, not parallel to them.
    const X: Input = [1.2, -0.4, 0.8, 0.3, 1.1, -0.9];
    const Y: Input = [0.9, 0.3, 0.8, -0.2, 1.3, -0.5];
    const KINDS: [KernelKind; 3] = [KernelKind::P1, KernelKind::P2, KernelKind::P1Anchor];

    fn kernel(kind: KernelKind) -> Kernel {
        Kernel {
            kind,
            theta: [0.3, 0.5, 2.0, 0.7],
        }
    }

    fn scaled(v: &[f64], to: f64) -> [f64; 3] {
        let s = to / norm(v);
        [v[0] * s, v[1] * s, v[2] * s]
    }

    #[test]
    fn same_direction_and_distance_is_theta0_and_the_terms_by_hand() {
        for kind in KINDS {
            let k = kernel(kind);
            assert!((k.k(&X, &X) - 0.3).abs() < 1e-12);
            // Same directions, twice as far: only the distance term.
            let far = X.map(|v| 2.0 * v);
            let n = norm(&X);
            assert!((k.k(&X, &far) - 0.3 * (-(n * n) / 2.0).exp()).abs() < 1e-12);
            // Same distance, at right angles in the tag's frame: cos φ = 0, so a = 1 for all
            // kinds; the anchor part the same.
            let side = scaled(&[0.0, 0.8, 0.4], n);
            assert!((X[0] * side[0] + X[1] * side[1] + X[2] * side[2]).abs() < 1e-12);
            let y = [side[0], side[1], side[2], X[3], X[4], X[5]];
            assert!((k.k(&X, &y) - 0.3 * (-1.0f64 / 0.5).exp()).abs() < 1e-12);
        }
        // The anchor's frame at right angles, the tag's the same: exp(−1/θ3) for eq. 1.7 only;
        // opposite: exp(−2/θ3). The tag-frame kernels ignore entries 3–5.
        let na = norm(&X[3..]);
        let side = scaled(&[1.0, 0.0, 1.0f64 / 3.0], na);
        assert!((X[3] * side[0] + X[4] * side[1] + X[5] * side[2]).abs() < 1e-12);
        let y = [X[0], X[1], X[2], side[0], side[1], side[2]];
        let opposite = [X[0], X[1], X[2], -X[3], -X[4], -X[5]];
        let k = kernel(KernelKind::P1Anchor);
        assert!((k.k(&X, &y) - 0.3 * (-1.0f64 / 0.7).exp()).abs() < 1e-12);
        assert!((k.k(&X, &opposite) - 0.3 * (-2.0f64 / 0.7).exp()).abs() < 1e-12);
        for kind in [KernelKind::P1, KernelKind::P2] {
            assert!((kernel(kind).k(&X, &y) - 0.3).abs() < 1e-12);
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let h: f64 = 1e-6;
        for kind in KINDS {
            let k = kernel(kind);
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
            for i in 0..6 {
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

    /// A covariance function: every Gram matrix is positive semi-definite (eq. 1.7 is a
    /// product of eq. 1.5 and exp(cos ψ/θ3), itself a kernel as the exponential of one).
    #[test]
    fn gram_matrices_are_positive_semi_definite() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let points: Vec<Input> = (0..60)
            .map(|_| std::array::from_fn(|_| rng.random_range(-3.0..3.0)))
            .collect();
        for kind in KINDS {
            let k = kernel(kind);
            let g = nalgebra::DMatrix::from_fn(60, 60, |i, j| k.k(&points[i], &points[j]));
            let min = g.symmetric_eigenvalues().min();
            assert!(min > -1e-10, "{kind:?}: {min}");
        }
    }
}
