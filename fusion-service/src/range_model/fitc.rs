//! The sparse pseudo-input Gaussian process (FITC; thesis P1 §3.1, P2 eq. 2.10) on nalgebra:
//!
//! z ~ N(m, Q + Λ + σ²I),  Q = K_ΓΓ̄ K_Γ̄Γ̄⁻¹ K_Γ̄Γ,  Λ = diag(K_ΓΓ − Q),
//!
//! for N training range vectors Γ and M pseudo-inputs Γ̄. Everything goes through Cholesky
//! factors of M×M matrices (Woodbury form): O(N·M²) time, O(N·M) memory, never an N×N
//! matrix. The negative log-likelihood comes with its gradient with respect to the kernel's
//! log-parameters, log σ², every pseudo-input and the residuals (for the mean's offsets),
//! derived by hand below and checked against finite differences in the tests.
//!
//! Derivation (F = ½ rᵀC⁻¹r + ½ log|C| + N/2 log 2π, r = z − m, C = Q + D, D = diag(d − q) +
//! σ²I with d_n = k(x_n, x_n), q = diag Q): with W = C⁻¹ − γγᵀ, γ = C⁻¹r, w = diag W,
//! dF = ½ tr((W − diag w) dQ) + ½ Σ w_n (dd_n + dσ²). Writing B = K_Γ̄Γ̄ + K_Γ̄Γ D⁻¹ K_ΓΓ̄
//! (so K_Γ̄Γ C⁻¹ = K_Γ̄Γ̄ B⁻¹ K_Γ̄Γ D⁻¹), ½ tr((W − diag w) dQ) = Σ G1 ⊙ dK_Γ̄Γ − ½ Σ G2 ⊙ dK_Γ̄Γ̄
//! with G1 = B⁻¹K_Γ̄Γ D⁻¹ − u γᵀ − K_Γ̄Γ̄⁻¹K_Γ̄Γ diag w (u = K_Γ̄Γ̄⁻¹K_Γ̄Γ γ) and
//! G2 = G1 K_ΓΓ̄ K_Γ̄Γ̄⁻¹.

use nalgebra::{DMatrix, DVector};

use super::kernel::{Input, Kernel};

/// Added to K_Γ̄Γ̄'s diagonal, relative to θ0, so its Cholesky factor exists.
pub const JITTER: f64 = 1e-8;

/// Why a likelihood could not be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FitcError {
    /// A matrix that should be positive definite is not (parameters far out of range).
    #[error("{0} is not positive definite")]
    NotPositiveDefinite(&'static str),
    /// No training data or no pseudo-inputs, or inputs and residuals of different lengths.
    #[error("bad shapes: {0}")]
    Shape(String),
    /// A parameter or an input is not finite or not positive.
    #[error("bad value: {0}")]
    Value(String),
}

/// The FITC model's parameters: a kernel, the noise variance and the pseudo-inputs.
#[derive(Debug, Clone, PartialEq)]
pub struct Fitc {
    /// The covariance function.
    pub kernel: Kernel,
    /// σ², m².
    pub noise: f64,
    /// Γ̄.
    pub pseudo: Vec<Input>,
}

/// The negative log-likelihood and its gradient.
#[derive(Debug, Clone, PartialEq)]
pub struct NllGrad {
    /// −log p(z).
    pub nll: f64,
    /// ∂/∂ log θ0 … log θ3 (the last 0 for the tag-frame kernels).
    pub theta: [f64; 4],
    /// ∂/∂ log σ².
    pub log_noise: f64,
    /// ∂/∂ each pseudo-input.
    pub pseudo: Vec<Input>,
    /// ∂/∂ each residual r_n = z_n − m_n (γ = C⁻¹r).
    pub residual: Vec<f64>,
    /// ∂/∂ each training input (with [`Fitc::nll_grad_inputs`]; empty otherwise).
    pub inputs: Vec<Input>,
}

/// What prediction needs, computed once from the training data.
#[derive(Debug, Clone, PartialEq)]
pub struct Posterior {
    model: Fitc,
    /// B⁻¹ K_Γ̄Γ D⁻¹ r: the mean is k*ᵀα.
    alpha: DVector<f64>,
    /// K_Γ̄Γ̄⁻¹ − B⁻¹: the variance is θ0 − k*ᵀ P k* (+ σ² for a measurement).
    p: DMatrix<f64>,
}

impl Fitc {
    /// As [`Self::check_inputs`], and `r` is one finite residual per input.
    fn check(&self, xs: &[Input], r: &[f64]) -> Result<(), FitcError> {
        if xs.len() != r.len() {
            return Err(FitcError::Shape(format!(
                "{} inputs, {} residuals",
                xs.len(),
                r.len()
            )));
        }
        self.check_inputs(xs)?;
        if !r.iter().all(|v| v.is_finite()) {
            return Err(FitcError::Value("a non-finite residual".into()));
        }
        Ok(())
    }

    /// The model and the inputs `xs` (at least one) are usable: positive hyper-parameters,
    /// finite inputs and pseudo-inputs.
    fn check_inputs(&self, xs: &[Input]) -> Result<(), FitcError> {
        if xs.is_empty() || self.pseudo.is_empty() {
            return Err(FitcError::Shape(format!(
                "{} inputs, {} pseudo-inputs",
                xs.len(),
                self.pseudo.len()
            )));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !self.kernel.theta.iter().all(|&t| positive(t)) || !positive(self.noise) {
            return Err(FitcError::Value(format!(
                "θ = {:?}, σ² = {}",
                self.kernel.theta, self.noise
            )));
        }
        let finite = |p: &Input| p.iter().all(|v| v.is_finite());
        if !xs.iter().all(finite) || !self.pseudo.iter().all(finite) {
            return Err(FitcError::Value("a non-finite input".into()));
        }
        Ok(())
    }

    /// K_Γ̄Γ̄ with jitter, and its Cholesky factor.
    fn kmm(&self) -> Result<(DMatrix<f64>, DMatrix<f64>), FitcError> {
        let m = self.pseudo.len();
        let mut kmm =
            DMatrix::from_fn(m, m, |i, j| self.kernel.k(&self.pseudo[i], &self.pseudo[j]));
        for i in 0..m {
            kmm[(i, i)] += JITTER * self.kernel.diag();
        }
        let l = kmm
            .clone()
            .cholesky()
            .ok_or(FitcError::NotPositiveDefinite("K(Γ̄, Γ̄)"))?
            .unpack();
        Ok((kmm, l))
    }

    /// The shared factorisation for inputs `xs`.
    fn factor(&self, xs: &[Input]) -> Result<Factors, FitcError> {
        let (n, m) = (xs.len(), self.pseudo.len());
        let (kmm, l) = self.kmm()?;
        let kmn = DMatrix::from_fn(m, n, |i, j| self.kernel.k(&self.pseudo[i], &xs[j]));
        let v = l
            .solve_lower_triangular(&kmn)
            .ok_or(FitcError::NotPositiveDefinite("K(Γ̄, Γ̄)"))?;
        let t0 = self.kernel.diag();
        let lam: Vec<f64> = (0..n)
            .map(|j| {
                let q: f64 = v.column(j).iter().map(|x| x * x).sum();
                // d − q ≥ 0 in exact arithmetic.
                (t0 - q).max(0.0) + self.noise
            })
            .collect();
        // A = I + V D⁻¹ Vᵀ.
        let mut vs = v.clone();
        for (j, mut col) in vs.column_iter_mut().enumerate() {
            col /= lam[j].sqrt();
        }
        let a = DMatrix::identity(m, m) + &vs * vs.transpose();
        let la = a
            .cholesky()
            .ok_or(FitcError::NotPositiveDefinite("I + V D⁻¹ Vᵀ"))?
            .unpack();
        Ok(Factors {
            kmm,
            l,
            kmn,
            v,
            lam,
            la,
        })
    }

    /// −log N(r | 0, Q + D): `r` are the residuals z − m at the inputs `xs`.
    pub fn nll(&self, xs: &[Input], r: &[f64]) -> Result<f64, FitcError> {
        self.check(xs, r)?;
        let f = self.factor(xs)?;
        Ok(f.nll(r).0)
    }

    /// The negative log-likelihood and its gradient.
    pub fn nll_grad(&self, xs: &[Input], r: &[f64]) -> Result<NllGrad, FitcError> {
        self.gradient(xs, r, false)
    }

    /// … and its gradient with respect to the training inputs too (for calibration without
    /// ground truth, where the inputs follow the estimated trajectory). Since k(x, x) = θ0,
    /// the inputs enter only through K_Γ̄Γ: ∂F/∂x_n = Σ_i G1_in ∂k(Γ̄_i, x_n)/∂x_n.
    pub fn nll_grad_inputs(&self, xs: &[Input], r: &[f64]) -> Result<NllGrad, FitcError> {
        self.gradient(xs, r, true)
    }

    fn gradient(&self, xs: &[Input], r: &[f64], inputs: bool) -> Result<NllGrad, FitcError> {
        self.check(xs, r)?;
        let (n, m) = (xs.len(), self.pseudo.len());
        let f = self.factor(xs)?;
        let (nll, vdr) = f.nll(r);
        // t = A⁻¹ V D⁻¹ r; γ = D⁻¹ (r − Vᵀ t).
        let t = f.solve_a(&vdr);
        let vt_t = f.v.tr_mul(&t);
        let gamma: Vec<f64> = (0..n).map(|j| (r[j] - vt_t[j]) / f.lam[j]).collect();
        // Y = A⁻¹ V; diag C⁻¹ = 1/D − vᵀA⁻¹v / D².
        let y = f.solve_a_mat(&f.v);
        let w: Vec<f64> = (0..n)
            .map(|j| {
                let vay = f.v.column(j).dot(&y.column(j));
                1.0 / f.lam[j] - vay / (f.lam[j] * f.lam[j]) - gamma[j] * gamma[j]
            })
            .collect();
        // H = A⁻¹ V D⁻¹ − (Vγ) γᵀ − V diag w;  G1 = L⁻ᵀ H;  G2 = G1 Vᵀ L⁻¹.
        let vg = &f.v * DVector::from_column_slice(&gamma);
        let mut h = y;
        for j in 0..n {
            let mut col = h.column_mut(j);
            col /= f.lam[j];
            col -= &vg * gamma[j];
            col -= f.v.column(j) * w[j];
        }
        let g1 =
            f.l.tr_solve_lower_triangular(&h)
                .ok_or(FitcError::NotPositiveDefinite("K(Γ̄, Γ̄)"))?;
        let g1vt = &g1 * f.v.transpose();
        // G2 = (G1 Vᵀ) L⁻¹ = (L⁻ᵀ (G1 Vᵀ)ᵀ)ᵀ.
        let g2 =
            f.l.tr_solve_lower_triangular(&g1vt.transpose())
                .ok_or(FitcError::NotPositiveDefinite("K(Γ̄, Γ̄)"))?
                .transpose();
        let sum_w: f64 = w.iter().sum();
        let t0 = self.kernel.diag();
        let mut theta = [0.0; 4];
        // The diagonal d_n = θ0 and the jitter (∝ θ0) depend on θ0 only.
        theta[0] += 0.5 * sum_w * t0;
        let mut pseudo = vec![[0.0; 6]; m];
        let mut d_inputs = if inputs {
            vec![[0.0; 6]; n]
        } else {
            Vec::new()
        };
        for i in 0..m {
            for j in 0..n {
                let (_, dk) = self.kernel.k_dtheta(&self.pseudo[i], &xs[j]);
                let g = g1[(i, j)];
                for (a, d) in theta.iter_mut().zip(dk) {
                    *a += g * d;
                }
                let dx = self.kernel.dk_dx(&self.pseudo[i], &xs[j]);
                for (a, d) in pseudo[i].iter_mut().zip(dx) {
                    *a += g * d;
                }
                if inputs {
                    // k is symmetric: its slope in its second argument.
                    let dx = self.kernel.dk_dx(&xs[j], &self.pseudo[i]);
                    for (a, d) in d_inputs[j].iter_mut().zip(dx) {
                        *a += g * d;
                    }
                }
            }
            for j in 0..m {
                let g = g2[(i, j)];
                let (_, mut dk) = self.kernel.k_dtheta(&self.pseudo[i], &self.pseudo[j]);
                if i == j {
                    dk[0] = f.kmm[(i, i)];
                }
                for (a, d) in theta.iter_mut().zip(dk) {
                    *a -= 0.5 * g * d;
                }
                if i != j {
                    // Γ̄_i is in row i and column i of K(Γ̄, Γ̄); G2 and k are symmetric.
                    let dx = self.kernel.dk_dx(&self.pseudo[i], &self.pseudo[j]);
                    for (a, d) in pseudo[i].iter_mut().zip(dx) {
                        *a -= g * d;
                    }
                }
            }
        }
        Ok(NllGrad {
            nll,
            theta,
            log_noise: 0.5 * sum_w * self.noise,
            pseudo,
            residual: gamma,
            inputs: d_inputs,
        })
    }

    /// The residuals' precision at inputs `xs` in the parts a Gauss–Newton step needs: with
    /// C = Q + D (D diagonal) and A = I + V D⁻¹ Vᵀ = L_A L_Aᵀ, C⁻¹ = D⁻¹ − EᵀE for
    /// E = L_A⁻¹ V D⁻¹ (M × N, never N × N). Returns D's diagonal and E.
    pub(crate) fn precision_parts(
        &self,
        xs: &[Input],
    ) -> Result<(Vec<f64>, DMatrix<f64>), FitcError> {
        self.check_inputs(xs)?;
        let f = self.factor(xs)?;
        let mut vd = f.v;
        for (j, mut col) in vd.column_iter_mut().enumerate() {
            col /= f.lam[j];
        }
        let e =
            f.la.solve_lower_triangular(&vd)
                .ok_or(FitcError::NotPositiveDefinite("I + V D⁻¹ Vᵀ"))?;
        Ok((f.lam, e))
    }

    /// The posterior for predictions given training inputs `xs` and residuals `r`.
    pub fn posterior(&self, xs: &[Input], r: &[f64]) -> Result<Posterior, FitcError> {
        self.check(xs, r)?;
        let f = self.factor(xs)?;
        let m = self.pseudo.len();
        let (_, vdr) = f.nll(r);
        // α = B⁻¹ K_Γ̄Γ D⁻¹ r = L⁻ᵀ A⁻¹ V D⁻¹ r.
        let t = f.solve_a(&vdr);
        let alpha =
            f.l.tr_solve_lower_triangular(&t)
                .ok_or(FitcError::NotPositiveDefinite("K(Γ̄, Γ̄)"))?;
        // P = K⁻¹ − B⁻¹ = L⁻ᵀ (I − A⁻¹) L⁻¹.
        let inner = DMatrix::identity(m, m) - f.solve_a_mat(&DMatrix::identity(m, m));
        let left =
            f.l.tr_solve_lower_triangular(&inner)
                .ok_or(FitcError::NotPositiveDefinite("K(Γ̄, Γ̄)"))?;
        let p =
            f.l.tr_solve_lower_triangular(&left.transpose())
                .ok_or(FitcError::NotPositiveDefinite("K(Γ̄, Γ̄)"))?
                .transpose();
        Ok(Posterior {
            model: self.clone(),
            alpha,
            p: (&p + p.transpose()) * 0.5,
        })
    }
}

impl Posterior {
    /// The predicted residual's mean (O(M)) and the latent variance (O(M²)) at `x`; a
    /// measurement's variance adds [`Posterior::noise`].
    pub fn predict(&self, x: &Input) -> (f64, f64) {
        let ks = DVector::from_iterator(
            self.model.pseudo.len(),
            self.model.pseudo.iter().map(|q| self.model.kernel.k(q, x)),
        );
        let mean = ks.dot(&self.alpha);
        // kᵀ P k column by column: no M-vector for P k (this runs per particle).
        let quad: f64 = (0..ks.len())
            .map(|j| ks[j] * self.p.column(j).dot(&ks))
            .sum();
        let var = (self.model.kernel.diag() - quad).max(0.0);
        (mean, var)
    }

    /// σ².
    pub fn noise(&self) -> f64 {
        self.model.noise
    }

    /// A posterior from its parts (as saved).
    pub fn from_parts(model: Fitc, alpha: DVector<f64>, p: DMatrix<f64>) -> Self {
        Self { model, alpha, p }
    }

    /// α.
    pub fn alpha(&self) -> &DVector<f64> {
        &self.alpha
    }

    /// P.
    pub fn p(&self) -> &DMatrix<f64> {
        &self.p
    }

    /// The model.
    pub fn model(&self) -> &Fitc {
        &self.model
    }
}

struct Factors {
    kmm: DMatrix<f64>,
    l: DMatrix<f64>,
    #[allow(dead_code)] // kept with the factors it made (used by the tests' checks)
    kmn: DMatrix<f64>,
    v: DMatrix<f64>,
    lam: Vec<f64>,
    la: DMatrix<f64>,
}

impl Factors {
    /// The negative log-likelihood of `r`, and V D⁻¹ r.
    fn nll(&self, r: &[f64]) -> (f64, DVector<f64>) {
        let n = r.len();
        let rd = DVector::from_iterator(n, r.iter().zip(&self.lam).map(|(r, l)| r / l));
        let vdr = &self.v * &rd;
        let beta = self
            .la
            .solve_lower_triangular(&vdr)
            .unwrap_or_else(|| DVector::zeros(vdr.len()));
        let quad: f64 =
            r.iter().zip(&self.lam).map(|(r, l)| r * r / l).sum::<f64>() - beta.dot(&beta);
        let logdet: f64 = 2.0 * self.la.diagonal().iter().map(|d| d.ln()).sum::<f64>()
            + self.lam.iter().map(|l| l.ln()).sum::<f64>();
        (
            0.5 * (quad + logdet + n as f64 * (2.0 * std::f64::consts::PI).ln()),
            vdr,
        )
    }

    /// A⁻¹ b.
    fn solve_a(&self, b: &DVector<f64>) -> DVector<f64> {
        let y = self
            .la
            .solve_lower_triangular(b)
            .unwrap_or_else(|| DVector::zeros(b.len()));
        self.la
            .tr_solve_lower_triangular(&y)
            .unwrap_or_else(|| DVector::zeros(b.len()))
    }

    /// A⁻¹ B.
    fn solve_a_mat(&self, b: &DMatrix<f64>) -> DMatrix<f64> {
        let y = self
            .la
            .solve_lower_triangular(b)
            .unwrap_or_else(|| DMatrix::zeros(b.nrows(), b.ncols()));
        self.la
            .tr_solve_lower_triangular(&y)
            .unwrap_or_else(|| DMatrix::zeros(b.nrows(), b.ncols()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::range_model::kernel::KernelKind;
    use rand::{RngExt, SeedableRng};

    fn data(n: usize, seed: u64) -> (Vec<Input>, Vec<f64>) {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let xs: Vec<Input> = (0..n)
            .map(|_| {
                let a: f64 = rng.random_range(-3.0..3.0);
                let d: f64 = rng.random_range(1.0..5.0);
                // The anchor's frame: turned by another angle.
                let b: f64 = rng.random_range(-3.0..3.0);
                [
                    d * a.cos(),
                    d * a.sin(),
                    0.8,
                    d * b.cos(),
                    d * b.sin(),
                    -0.8,
                ]
            })
            .collect();
        // A smooth error depending on the direction in both frames, plus noise.
        let r = xs
            .iter()
            .map(|x| {
                0.1 * (x[1].atan2(x[0]) * 2.0).sin()
                    + 0.05 * x[4].atan2(x[3]).cos()
                    + rng.random_range(-0.02..0.02)
            })
            .collect();
        (xs, r)
    }

    fn model(kind: KernelKind, pseudo: Vec<Input>) -> Fitc {
        Fitc {
            kernel: Kernel {
                kind,
                theta: [0.01, 0.4, 1.5, 0.6],
            },
            noise: 0.0004,
            pseudo,
        }
    }

    /// The same likelihood from the dense N×N covariance, by the book.
    fn dense_nll(f: &Fitc, xs: &[Input], r: &[f64]) -> f64 {
        let (n, m) = (xs.len(), f.pseudo.len());
        let mut kmm = DMatrix::from_fn(m, m, |i, j| f.kernel.k(&f.pseudo[i], &f.pseudo[j]));
        for i in 0..m {
            kmm[(i, i)] += JITTER * f.kernel.diag();
        }
        let knm = DMatrix::from_fn(n, m, |i, j| f.kernel.k(&xs[i], &f.pseudo[j]));
        let q = &knm * kmm.try_inverse().unwrap() * knm.transpose();
        let mut c = q.clone();
        for i in 0..n {
            c[(i, i)] = f.kernel.diag() + f.noise;
        }
        let chol = c.cholesky().unwrap();
        let rv = DVector::from_column_slice(r);
        let quad = rv.dot(&chol.solve(&rv));
        let logdet = 2.0 * chol.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
        0.5 * (quad + logdet + n as f64 * (2.0 * std::f64::consts::PI).ln())
    }

    #[test]
    fn the_likelihood_equals_the_dense_computation() {
        let (xs, r) = data(60, 1);
        for kind in [KernelKind::P1, KernelKind::P2, KernelKind::P1Anchor] {
            let f = model(kind, xs.iter().step_by(7).copied().collect());
            let a = f.nll(&xs, &r).unwrap();
            let b = dense_nll(&f, &xs, &r);
            assert!(
                (a - b).abs() < 1e-6 * b.abs().max(1.0),
                "{kind:?}: {a} vs {b}"
            );
        }
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        let (xs, r) = data(50, 2);
        for kind in [KernelKind::P1, KernelKind::P2, KernelKind::P1Anchor] {
            let mut pseudo: Vec<Input> = xs.iter().step_by(9).copied().collect();
            // Off the data's directions, so the P2 kernel is smooth at them (its angle term has
            // a kink where two directions meet).
            for p in &mut pseudo {
                p[0] += 0.3;
                p[1] -= 0.2;
                p[2] += 0.4;
                p[3] -= 0.2;
                p[5] += 0.3;
            }
            let f = model(kind, pseudo);
            let g = f.nll_grad_inputs(&xs, &r).unwrap();
            assert!((g.nll - f.nll(&xs, &r).unwrap()).abs() < 1e-12);
            let h = 1e-6;
            let fd = |tweak: &dyn Fn(&mut Fitc, f64)| {
                let (mut up, mut down) = (f.clone(), f.clone());
                tweak(&mut up, h);
                tweak(&mut down, -h);
                (up.nll(&xs, &r).unwrap() - down.nll(&xs, &r).unwrap()) / (2.0 * h)
            };
            let close = |a: f64, b: f64, what: &str| {
                assert!(
                    (a - b).abs() < 1e-4 * b.abs().max(1.0),
                    "{kind:?} {what}: {a} vs {b}"
                );
            };
            for i in 0..kind.n_theta() {
                close(
                    g.theta[i],
                    fd(&|m, e| m.kernel.theta[i] *= e.exp()),
                    &format!("θ{i}"),
                );
            }
            close(g.log_noise, fd(&|m, e| m.noise *= e.exp()), "σ²");
            for (k, gp) in g.pseudo.iter().enumerate() {
                for (d, &gd) in gp.iter().enumerate() {
                    close(gd, fd(&|m, e| m.pseudo[k][d] += e), &format!("Γ̄{k}[{d}]"));
                }
            }
            for n in [0, 17, 49] {
                let (mut up, mut down) = (r.clone(), r.clone());
                up[n] += h;
                down[n] -= h;
                let d = (f.nll(&xs, &up).unwrap() - f.nll(&xs, &down).unwrap()) / (2.0 * h);
                close(g.residual[n], d, &format!("r{n}"));
                for d in 0..6 {
                    let (mut up, mut down) = (xs.clone(), xs.clone());
                    up[n][d] += h;
                    down[n][d] -= h;
                    let fd = (f.nll(&up, &r).unwrap() - f.nll(&down, &r).unwrap()) / (2.0 * h);
                    close(g.inputs[n][d], fd, &format!("x{n}[{d}]"));
                }
            }
        }
    }

    /// With a pseudo-input at every training input, FITC is the full GP: its predictions are
    /// the textbook ones, k*ᵀ(K + σ²I)⁻¹r and k** − k*ᵀ(K + σ²I)⁻¹k*.
    #[test]
    fn with_every_input_a_pseudo_input_it_predicts_as_the_full_gp() {
        let (xs, r) = data(25, 3);
        for kind in [KernelKind::P1, KernelKind::P1Anchor] {
            let f = model(kind, xs.clone());
            let post = f.posterior(&xs, &r).unwrap();
            let n = xs.len();
            let mut k = DMatrix::from_fn(n, n, |i, j| f.kernel.k(&xs[i], &xs[j]));
            for i in 0..n {
                k[(i, i)] += f.noise;
            }
            let chol = k.cholesky().unwrap();
            for probe in [
                [2.0, 1.0, 0.8, 1.0, 2.0, -0.8],
                [-1.0, 3.0, 0.8, 3.0, 1.0, -0.8],
                [0.5, -2.5, 0.8, -2.5, 0.5, -0.8],
            ] {
                let ks = DVector::from_iterator(n, xs.iter().map(|x| f.kernel.k(x, &probe)));
                let mean = ks.dot(&chol.solve(&DVector::from_column_slice(&r)));
                let var = f.kernel.diag() - ks.dot(&chol.solve(&ks));
                let (pm, pv) = post.predict(&probe);
                assert!((pm - mean).abs() < 1e-6, "{pm} vs {mean}");
                assert!((pv - var).abs() < 1e-6, "{pv} vs {var}");
            }
        }
    }

    #[test]
    fn the_precision_parts_give_the_inverse_covariance() {
        let (xs, _) = data(40, 5);
        let f = model(KernelKind::P2, xs.iter().step_by(8).copied().collect());
        let (lam, e) = f.precision_parts(&xs).expect("parts");
        // C from its definition, densely.
        let n = xs.len();
        let (kmm, _) = f.kmm().expect("K");
        let kinv = kmm.try_inverse().expect("invertible");
        let kmn = DMatrix::from_fn(f.pseudo.len(), n, |i, j| f.kernel.k(&f.pseudo[i], &xs[j]));
        let q = kmn.transpose() * &kinv * &kmn;
        let c = DMatrix::from_fn(n, n, |i, j| {
            let d = if i == j {
                f.kernel.diag() - q[(i, i)] + f.noise
            } else {
                0.0
            };
            q[(i, j)] + d
        });
        let from_parts =
            DMatrix::from_diagonal(&DVector::from_iterator(n, lam.iter().map(|l| 1.0 / l)))
                - e.transpose() * &e;
        let eye = &from_parts * &c;
        let err = (eye - DMatrix::<f64>::identity(n, n)).abs().max();
        assert!(err < 1e-6, "C⁻¹·C − I: {err}");
    }

    #[test]
    fn bad_parameters_are_errors_not_panics() {
        let (xs, r) = data(10, 4);
        let mut f = model(KernelKind::P1, xs[..3].to_vec());
        f.noise = -1.0;
        assert!(matches!(f.nll(&xs, &r), Err(FitcError::Value(_))));
        f.noise = 1e-4;
        assert!(matches!(f.nll(&xs, &r[..5]), Err(FitcError::Shape(_))));
        f.pseudo[0][1] = f64::NAN;
        assert!(matches!(f.nll(&xs, &r), Err(FitcError::Value(_))));
    }
}
