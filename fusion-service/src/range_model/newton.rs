//! Gauss–Newton steps for the trajectories of IMU segments with the range model held
//! ([`super::joint::refine`] takes them before L-BFGS).
//!
//! Why: a 200 Hz IMU weighs each knot's acceleration far more than the ranges weigh its
//! position, so the joint objective is stiff along smooth shifts of a trajectory, and L-BFGS
//! barely moves them: with the model frozen at the one fitted to the true poses, 200
//! iterations leave the starting trajectory's 2 cm error along the walk where it was. The
//! Gauss–Newton curvature of the trajectory (a spline over (x, y, θ)) and of the IMU's biases
//! is sparse — each residual touches four knots and two bias knots — and the ranges' part
//! adds a term of rank M through the model: its residuals' precision is
//! C⁻¹ = D⁻¹ − EᵀE ([`super::fitc::Fitc::precision_parts`]), so the curvature is
//! H = S − YᵀY with S the sparse part (IMU, bias walk, GᵀD⁻¹G for the ranges' geometric
//! Jacobian G) and Y = E·G (M rows). S is a band (half-width 11 coefficients) bordered by the
//! biases, factored as a band and the biases' Schur complement; H is solved with the Woodbury identity,
//! H⁻¹ = S⁻¹ + S⁻¹Yᵀ(I − Y S⁻¹ Yᵀ)⁻¹ Y S⁻¹, all segments at once (they share the model).
//!
//! The curvature leaves out how the model's covariance moves with the range vectors (the
//! kernel's slope in its inputs) and how the heading turns them; the gradient the step
//! follows is the exact one, and a step is kept only when the exact objective falls.

use nalgebra::{DMatrix, DVector};

use super::band::Band;
use super::imu::{Biases, ImuParams, ImuStep};
use super::joint::Spline;

/// Half-bandwidth of a spline's coefficient block: a residual mixes four knots of three
/// coefficients each.
const WIDTH: usize = 11;

/// Why a step could not be solved.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum NewtonError {
    /// The curvature (with its damping) is not positive definite.
    #[error("the Gauss–Newton curvature is not positive definite")]
    NotPositiveDefinite,
    /// The gradient or a low-rank part does not match the segments' sizes.
    #[error("a right-hand side of {got} entries for {want} parameters")]
    Shape {
        /// Entries given.
        got: usize,
        /// Parameters of the segments.
        want: usize,
    },
}

/// The Gauss–Newton curvature of one segment's spline coefficients (3 per knot, first) and
/// IMU biases (3 per knot, after them): a band bordered by the biases.
#[derive(Debug, Clone, PartialEq)]
pub struct Curvature {
    nc: usize,
    nb: usize,
    /// H among the coefficients, unfactored.
    band: Band,
    /// H(nc + b, c): biases against coefficients.
    cross: DMatrix<f64>,
    /// H(nc + a, nc + b).
    bias: DMatrix<f64>,
}

impl Curvature {
    /// Zero curvature for `nc` coefficients and `nb` biases.
    pub fn new(nc: usize, nb: usize) -> Self {
        Self {
            nc,
            nb,
            band: Band::new(nc, WIDTH),
            cross: DMatrix::zeros(nb, nc),
            bias: DMatrix::zeros(nb, nb),
        }
    }

    /// Parameters: coefficients and biases.
    pub fn len(&self) -> usize {
        self.nc + self.nb
    }

    /// Whether there are no parameters.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Adds `v` to H(i, j) and H(j, i) (once on the diagonal). Coefficients more than
    /// `WIDTH` apart are outside the band: callers only pair entries of one residual.
    fn add(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        let nc = self.nc;
        if i < nc {
            debug_assert!(i - j <= WIDTH, "coefficients {i} and {j} outside the band");
            if i - j <= WIDTH {
                self.band.add(j, i, v);
            }
        } else if j < nc {
            self.cross[(i - nc, j)] += v;
        } else {
            self.bias[(i - nc, j - nc)] += v;
            if i != j {
                self.bias[(j - nc, i - nc)] += v;
            }
        }
    }

    /// Adds w·g gᵀ for a residual's Jacobian row `g` (index, value; an index may repeat).
    pub fn add_outer(&mut self, g: &[(usize, f64)], w: f64) {
        // Each ordered pair once, into the lower triangle: `add` mirrors it.
        for &(i, gi) in g {
            for &(j, gj) in g {
                if i >= j {
                    self.add(i, j, w * gi * gj);
                }
            }
        }
    }

    /// H(i, i).
    fn diag(&self, i: usize) -> f64 {
        if i < self.nc {
            self.band.at(i, i)
        } else {
            self.bias[(i - self.nc, i - self.nc)]
        }
    }

    /// The factors of H + damping·diag(H) + floor·I.
    fn factor(&self, damping: f64, floor: f64) -> Result<Factor<'_>, NewtonError> {
        let (nc, nb) = (self.nc, self.nb);
        let mut band = self.band.clone();
        for i in 0..nc {
            band.add(i, i, damping * self.band.at(i, i) + floor);
        }
        band.factor().ok_or(NewtonError::NotPositiveDefinite)?;
        // A⁻¹B for the border B (coefficients × biases) and the Schur complement C − BᵀA⁻¹B.
        let mut ab = DMatrix::zeros(nc, nb);
        for b in 0..nb {
            let col = band.solve(self.cross.row(b).iter().copied().collect());
            ab.set_column(b, &DVector::from_vec(col));
        }
        let mut c = &self.bias - &self.cross * &ab;
        for b in 0..nb {
            c[(b, b)] += damping * self.bias[(b, b)] + floor;
        }
        let schur = c.cholesky().ok_or(NewtonError::NotPositiveDefinite)?;
        Ok(Factor {
            band,
            cross: &self.cross,
            ab,
            schur,
        })
    }
}

/// A factored [`Curvature`]: [A B; Bᵀ C] with A a band.
struct Factor<'a> {
    band: Band,
    /// Bᵀ (biases × coefficients).
    cross: &'a DMatrix<f64>,
    /// A⁻¹B.
    ab: DMatrix<f64>,
    /// C − BᵀA⁻¹B.
    schur: nalgebra::Cholesky<f64, nalgebra::Dyn>,
}

impl Factor<'_> {
    /// [x; b] with A x + B b = r_x, Bᵀx + C b = r_b.
    fn solve(&self, r: &[f64]) -> Vec<f64> {
        let nc = self.ab.nrows();
        let ar = self.band.solve(r[..nc].to_vec());
        let y = DVector::from_column_slice(&r[nc..]) - self.cross * DVector::from_column_slice(&ar);
        let b = self.schur.solve(&y);
        let x = DVector::from_vec(ar) - &self.ab * &b;
        x.iter().chain(b.iter()).copied().collect()
    }
}

/// The IMU's part of a segment's curvature: the Gauss–Newton curvature of
/// [`super::imu::imu_term`]'s residuals in the spline's coefficients and the biases, at
/// coefficients `coef` and heading turn `turn` (held).
pub fn add_imu(
    h: &mut Curvature,
    spline: &Spline,
    biases: &Biases,
    steps: &[ImuStep],
    coef: &[f64],
    turn: [f64; 2],
    p: &ImuParams,
) {
    let nc = h.nc;
    let nb = h.nb;
    let (wa, wg) = (1.0 / (p.acc_std * p.acc_std), 1.0 / (p.gyr_std * p.gyr_std));
    let mut row: Vec<(usize, f64)> = Vec::with_capacity(14);
    for s in steps {
        let (i, w, dw, ddw) = spline.basis_derivs(s.t);
        let (mut th, mut ax, mut ay) = (0.0, 0.0, 0.0);
        for k in 0..4 {
            let c = &coef[3 * (i + k)..3 * (i + k) + 3];
            ax += ddw[k] * c[0];
            ay += ddw[k] * c[1];
            th += w[k] * c[2];
        }
        th += turn[0] + turn[1] * (s.t - spline.t0);
        let (sn, cs) = th.sin_cos();
        let (bx, by) = (cs * ax + sn * ay, -sn * ax + cs * ay);
        let (j, u) = biases.locate(s.t);
        let bias = |row: &mut Vec<(usize, f64)>, d: usize| {
            row.push((nc + 3 * j + d, 1.0 - u));
            if nc + 3 * (j + 1) + d < nc + nb {
                row.push((nc + 3 * (j + 1) + d, u));
            }
        };
        // ex = (Rᵀ(θ)·p̈)_x + b_x − a_x: ∂/∂(p̈x, p̈y, θ) = (cos θ, sin θ, b_y).
        row.clear();
        for k in 0..4 {
            let c = 3 * (i + k);
            row.extend([(c, ddw[k] * cs), (c + 1, ddw[k] * sn), (c + 2, w[k] * by)]);
        }
        bias(&mut row, 0);
        h.add_outer(&row, wa);
        // ey: ∂/∂(p̈x, p̈y, θ) = (−sin θ, cos θ, −b_x).
        row.clear();
        for k in 0..4 {
            let c = 3 * (i + k);
            row.extend([(c, -ddw[k] * sn), (c + 1, ddw[k] * cs), (c + 2, -w[k] * bx)]);
        }
        bias(&mut row, 1);
        h.add_outer(&row, wa);
        // eg = θ̇ + b_g − ω.
        row.clear();
        row.extend(dw.iter().enumerate().map(|(k, d)| (3 * (i + k) + 2, *d)));
        bias(&mut row, 2);
        h.add_outer(&row, wg);
    }
    // The biases' random walk.
    let walk = [p.acc_bias_walk, p.acc_bias_walk, p.gyr_bias_walk];
    for j in 1..biases.knots.len() {
        for (d, w) in walk.iter().enumerate() {
            let var = w * w * biases.dt;
            h.add_outer(
                &[(nc + 3 * j + d, 1.0), (nc + 3 * (j - 1) + d, -1.0)],
                1.0 / var,
            );
        }
    }
}

/// A step −H⁻¹g for segments sharing a model: `h` each segment's sparse curvature S_s,
/// `y` its low-rank part Y_s (M × its parameters; H = S − YᵀY) and `g` the gradient, all
/// segments' parameters one after the other. S gets `damping`·diag(S) added (Levenberg–
/// Marquardt) and a small floor.
pub fn step(
    h: &[Curvature],
    y: &[DMatrix<f64>],
    g: &[f64],
    damping: f64,
) -> Result<Vec<f64>, NewtonError> {
    let want: usize = h.iter().map(Curvature::len).sum();
    let m = y.first().map_or(0, DMatrix::nrows);
    let fits = h.len() == y.len()
        && h.iter()
            .zip(y)
            .all(|(h, y)| y.ncols() == h.len() && y.nrows() == m);
    if g.len() != want || !fits {
        return Err(NewtonError::Shape { got: g.len(), want });
    }
    // S⁻¹(−g) and Z = S⁻¹Yᵀ per segment; K = I − Σ Y_s Z_s.
    let mut u = Vec::with_capacity(want);
    let mut zs = Vec::with_capacity(h.len());
    let mut k = DMatrix::<f64>::identity(m, m);
    let mut yu = DVector::<f64>::zeros(m);
    let mut at = 0;
    for (hs, ys) in h.iter().zip(y) {
        let n = hs.len();
        let scale = (0..n).map(|i| hs.diag(i).abs()).fold(0.0, f64::max);
        let f = hs.factor(damping, 1e-12 * scale.max(1e-300))?;
        let minus_g: Vec<f64> = g[at..at + n].iter().map(|v| -v).collect();
        let us = DVector::from_vec(f.solve(&minus_g));
        let mut z = DMatrix::zeros(n, m);
        for r in 0..m {
            let col: Vec<f64> = ys.row(r).iter().copied().collect();
            z.set_column(r, &DVector::from_vec(f.solve(&col)));
        }
        k -= ys * &z;
        yu += ys * &us;
        u.extend(us.iter());
        zs.push(z);
        at += n;
    }
    let kc = k.cholesky().ok_or(NewtonError::NotPositiveDefinite)?;
    let c = kc.solve(&yu);
    let mut at = 0;
    for z in &zs {
        let dz = z * &c;
        for (v, d) in u[at..at + z.nrows()].iter_mut().zip(dz.iter()) {
            *v += d;
        }
        at += z.nrows();
    }
    Ok(u)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    /// A dense H from a curvature, for checking.
    fn dense(h: &Curvature) -> DMatrix<f64> {
        let n = h.len();
        let mut d = DMatrix::zeros(n, n);
        for i in 0..h.nc {
            for j in i.saturating_sub(WIDTH)..=i {
                d[(i, j)] = h.band.at(j, i);
                d[(j, i)] = h.band.at(j, i);
            }
        }
        for b in 0..h.nb {
            for c in 0..h.nc {
                d[(h.nc + b, c)] = h.cross[(b, c)];
                d[(c, h.nc + b)] = h.cross[(b, c)];
            }
            for a in 0..h.nb {
                d[(h.nc + b, h.nc + a)] = h.bias[(b, a)];
            }
        }
        d
    }

    #[test]
    fn outer_products_accumulate_as_dense_ones() {
        let mut h = Curvature::new(30, 6);
        let rows: [&[(usize, f64)]; 3] = [
            &[(3, 1.0), (5, -2.0), (14, 0.5), (31, 1.5)],
            &[(20, 2.0), (20, 1.0), (33, -1.0)],
            &[(31, 1.0), (35, 2.0)],
        ];
        let mut want = DMatrix::<f64>::zeros(36, 36);
        for (r, w) in rows.iter().zip([1.0, 2.0, 0.5]) {
            h.add_outer(r, w);
            let mut g = nalgebra::DVector::<f64>::zeros(36);
            for &(i, v) in *r {
                g[i] += v;
            }
            want += &g * g.transpose() * w;
        }
        let err = (dense(&h) - want).abs().max();
        assert!(err < 1e-12, "{err}");
    }

    /// Where the IMU's residuals vanish the Hessian of `imu_term` is its Gauss–Newton
    /// curvature: checked against finite differences of its gradient.
    #[test]
    fn the_imu_curvature_is_the_hessian_where_the_residuals_vanish() {
        use crate::range_model::imu::imu_term;
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(9);
        let spline = Spline::sample(0.0, 2.0, 0.1, |t| {
            [0.5 * (1.3 * t).sin(), 0.3 * t * t, 0.4 * (0.9 * t).cos()]
        });
        let biases = Biases {
            t0: 0.0,
            dt: 1.0,
            knots: vec![
                [0.05, -0.02, 0.01],
                [0.04, -0.01, 0.012],
                [0.06, -0.03, 0.008],
            ],
        };
        let p = ImuParams::default();
        let coef: Vec<f64> = spline.coef.iter().flatten().copied().collect();
        let bias: Vec<f64> = biases.knots.iter().flatten().copied().collect();
        let turn = [0.02, -0.01];
        // Readings the trajectory and biases explain exactly.
        let steps: Vec<ImuStep> = (0..100)
            .map(|k| {
                let t = 0.02 * k as f64;
                let (i, w, dw, ddw) = spline.basis_derivs(t);
                let (mut th, mut dth, mut ax, mut ay) = (0.0, 0.0, 0.0, 0.0);
                for j in 0..4 {
                    let c = spline.coef[i + j];
                    ax += ddw[j] * c[0];
                    ay += ddw[j] * c[1];
                    th += w[j] * c[2];
                    dth += dw[j] * c[2];
                }
                th += turn[0] + turn[1] * t;
                let (bj, u) = biases.locate(t);
                let b = |d: usize| {
                    (1.0 - u) * biases.knots[bj][d]
                        + u * biases.knots.get(bj + 1).map_or(0.0, |k| k[d])
                };
                let (sn, cs) = th.sin_cos();
                ImuStep {
                    t,
                    acc: [cs * ax + sn * ay + b(0), -sn * ax + cs * ay + b(1)],
                    gyr: dth + b(2),
                    up: None,
                }
            })
            .collect();
        let (nc, nb) = (coef.len(), bias.len());
        let mut h = Curvature::new(nc, nb);
        add_imu(&mut h, &spline, &biases, &steps, &coef, turn, &p);
        let grad = |x: &[f64]| {
            let (mut gc, mut gb, mut gt) = (vec![0.0; nc], vec![0.0; nb], vec![0.0; 2]);
            imu_term(
                &spline,
                &biases,
                &steps,
                &x[..nc],
                &x[nc..],
                turn,
                &p,
                Some((&mut gc, &mut gb, &mut gt)),
            );
            gc.extend(gb);
            gc
        };
        let x: Vec<f64> = coef.iter().chain(&bias).copied().collect();
        let v: Vec<f64> = (0..nc + nb).map(|_| rng.random_range(-1.0..1.0)).collect();
        let eps = 1e-6;
        let shifted = |s: f64| -> Vec<f64> { x.iter().zip(&v).map(|(a, b)| a + s * b).collect() };
        let (gp, gm) = (grad(&shifted(eps)), grad(&shifted(-eps)));
        let hv = dense(&h) * nalgebra::DVector::from_column_slice(&v);
        let scale = hv.iter().fold(0.0f64, |m, a| m.max(a.abs()));
        for i in 0..nc + nb {
            let fd = (gp[i] - gm[i]) / (2.0 * eps);
            assert!(
                (fd - hv[i]).abs() <= 1e-5 * scale,
                "entry {i}: finite differences {fd}, curvature {}",
                hv[i]
            );
        }
    }

    /// The Woodbury solve against a dense solve of S − YᵀY, two segments sharing Y's rows.
    #[test]
    fn the_step_solves_the_low_rank_corrected_system() {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(4);
        let mut hs = Vec::new();
        let mut ys = Vec::new();
        let m = 3;
        for (nc, nb) in [(24, 6), (18, 3)] {
            let mut h = Curvature::new(nc, nb);
            // Residuals over four consecutive knots and a bias, as the IMU's are.
            for _ in 0..200 {
                let i = rng.random_range(0..nc / 3 - 3);
                let mut row: Vec<(usize, f64)> = (0..12)
                    .map(|k| (3 * i + k, rng.random_range(-1.0..1.0)))
                    .collect();
                row.push((nc + rng.random_range(0..nb), rng.random_range(-1.0..1.0)));
                h.add_outer(&row, 1.0);
            }
            // Y small enough that S − YᵀY stays positive definite.
            let y = DMatrix::from_fn(m, nc + nb, |_, _| 0.05 * rng.random_range(-1.0..1.0));
            hs.push(h);
            ys.push(y);
        }
        let n: usize = hs.iter().map(Curvature::len).sum();
        let g: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let d = step(&hs, &ys, &g, 0.0).expect("a step");
        // Dense: blockdiag(S) − YᵀY with Y = [Y₁ Y₂].
        let mut big = DMatrix::<f64>::zeros(n, n);
        let mut yall = DMatrix::<f64>::zeros(m, n);
        let mut at = 0;
        for (h, y) in hs.iter().zip(&ys) {
            let k = h.len();
            big.view_mut((at, at), (k, k)).copy_from(&dense(h));
            yall.view_mut((0, at), (m, k)).copy_from(y);
            at += k;
        }
        let hfull = big - yall.transpose() * &yall;
        let hd = &hfull * nalgebra::DVector::from_column_slice(&d);
        let err = hd
            .iter()
            .zip(&g)
            .map(|(a, b)| (a + b).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-8, "H·d + g: {err}");
        assert!(matches!(
            step(&hs, &ys, &g[1..], 0.0),
            Err(NewtonError::Shape { .. })
        ));
    }
}
