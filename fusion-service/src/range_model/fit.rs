//! Fitting the range model by maximum likelihood (thesis P1 §3, P2 §3.3 and §6.4): the
//! kernel's parameters, the noise, the pseudo-inputs and one offset per tag–anchor pair, by
//! L-BFGS (argmin) on the analytic gradient of [`Fitc::nll_grad`], from several random starts
//! drawn as in P2 §6.4; the best start wins.
//!
//! Positive parameters are optimised as logarithms. The measured range z of a range vector x
//! is modelled as z = ‖x‖ − o_pair + f(x) + η with f ~ FITC-GP (eq. 2.3, 2.6, 2.11).

use argmin::core::{CostFunction, Executor, Gradient, State};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;
use rand::{Rng, RngExt};

use super::fitc::{Fitc, FitcError};
use super::kernel::{Input, Kernel, KernelKind};
use super::norm;

/// One training range: the range vector (m), the measured range (m) and the index of its
/// tag–anchor pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeSample {
    /// From the tag's antenna to the anchor's, in the tag's frame, then in the anchor's (zero
    /// where the anchor's attitude is not known).
    pub x: Input,
    /// The measured range.
    pub z: f64,
    /// Its pair (index into the offsets).
    pub pair: usize,
}

impl RangeSample {
    /// z − (‖x‖ − o) with the pairs' `offsets`: what the GP models.
    pub fn residual(&self, offsets: &[f64]) -> f64 {
        super::residual(self.z, &self.x, offsets[self.pair])
    }
}

/// Length of the GP's part of a packed parameter vector with `m` pseudo-inputs: log θ
/// ([`KernelKind::n_theta`]), log σ², the pseudo-inputs ([`KernelKind::dim`] each). The pairs'
/// offsets follow it.
pub(super) fn gp_len(kind: KernelKind, m: usize) -> usize {
    kind.n_theta() + 1 + kind.dim() * m
}

/// The GP's part of a packed parameter vector.
pub(super) fn pack_gp(f: &Fitc) -> Vec<f64> {
    let kind = f.kernel.kind;
    let mut p: Vec<f64> = f.kernel.theta[..kind.n_theta()]
        .iter()
        .map(|t| t.ln())
        .collect();
    p.push(f.noise.ln());
    for q in &f.pseudo {
        p.extend(&q[..kind.dim()]);
    }
    p
}

/// The GP of a packed parameter vector with `m` pseudo-inputs.
pub(super) fn unpack_gp(kind: KernelKind, m: usize, p: &[f64]) -> Fitc {
    let (nt, dim) = (kind.n_theta(), kind.dim());
    let mut theta = [1.0; 4];
    for (t, v) in theta.iter_mut().zip(&p[..nt]) {
        *t = v.exp();
    }
    Fitc {
        kernel: Kernel { kind, theta },
        noise: p[nt].exp(),
        pseudo: (0..m)
            .map(|i| {
                let mut q = [0.0; 6];
                q[..dim].copy_from_slice(&p[nt + 1 + dim * i..nt + 1 + dim * (i + 1)]);
                q
            })
            .collect(),
    }
}

/// The GP's part of a gradient, written into the first [`gp_len`] entries of `out`.
pub(super) fn gp_gradient(kind: KernelKind, g: &super::fitc::NllGrad, out: &mut [f64]) {
    let (nt, dim) = (kind.n_theta(), kind.dim());
    out[..nt].copy_from_slice(&g.theta[..nt]);
    out[nt] = g.log_noise;
    for (i, q) in g.pseudo.iter().enumerate() {
        out[nt + 1 + dim * i..nt + 1 + dim * (i + 1)].copy_from_slice(&q[..dim]);
    }
}

/// Fitting parameters; the start ranges are P2 §6.4's.
#[derive(Debug, Clone, PartialEq)]
pub struct FitParams {
    /// The kernel.
    pub kind: KernelKind,
    /// Pseudo-inputs (thesis: 30–70).
    pub pseudo: usize,
    /// Random starts.
    pub starts: usize,
    /// L-BFGS iterations per start at most.
    pub max_iters: u64,
    /// θ0 is drawn from this range.
    pub theta0: (f64, f64),
    /// θ1 …
    pub theta1: (f64, f64),
    /// θ2 …
    pub theta2: (f64, f64),
    /// θ3 (the anchor-frame kernel's), as θ1.
    pub theta3: (f64, f64),
    /// The pseudo-inputs' norms, m (their directions are those of random training inputs).
    pub pseudo_norm: (f64, f64),
    /// The noise's starting standard deviation, m.
    pub noise_std: f64,
}

impl Default for FitParams {
    fn default() -> Self {
        Self {
            kind: KernelKind::P2,
            pseudo: 30,
            starts: 3,
            max_iters: 150,
            theta0: (0.1, 1.0),
            theta1: (0.1, 3.0),
            theta2: (1.0, 10.0),
            theta3: (0.1, 3.0),
            pseudo_norm: (1.0, 7.0),
            noise_std: 0.1,
        }
    }
}

/// A fitted model: the FITC parameters and the offsets.
#[derive(Debug, Clone, PartialEq)]
pub struct Fitted {
    /// The GP.
    pub fitc: Fitc,
    /// One offset per pair, m.
    pub offsets: Vec<f64>,
    /// Its negative log-likelihood on the training data.
    pub nll: f64,
    /// Negative log-likelihood of each start's result (`None`: that start failed).
    pub starts: Vec<Option<f64>>,
}

/// What can stop a fit.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum FitError {
    /// Too few samples for the pseudo-inputs asked for.
    #[error("{samples} ranges for {pseudo} pseudo-inputs: at least twice as many are needed")]
    TooFew {
        /// Samples given.
        samples: usize,
        /// Pseudo-inputs asked for.
        pseudo: usize,
    },
    /// A sample is not finite, or its pair is out of range.
    #[error("bad sample {0}")]
    Sample(usize),
    /// An estimated height that does not fit its trajectory's knots.
    #[error("an estimated height of {coefficients} coefficients for a trajectory of {knots} knots (or a non-finite bias)")]
    Height {
        /// Its coefficients.
        coefficients: usize,
        /// The trajectory's knots.
        knots: usize,
    },
    /// Every start failed.
    #[error("no start converged: {0}")]
    NoStart(String),
}

/// The packed parameter vector: the GP's ([`gp_len`]), then the offsets (P).
struct Problem<'a> {
    kind: KernelKind,
    samples: &'a [RangeSample],
    xs: Vec<Input>,
    m: usize,
}

impl Problem<'_> {
    fn unpack(&self, p: &[f64]) -> (Fitc, Vec<f64>) {
        (
            unpack_gp(self.kind, self.m, p),
            p[gp_len(self.kind, self.m)..].to_vec(),
        )
    }

    fn residuals(&self, offsets: &[f64]) -> Vec<f64> {
        self.samples.iter().map(|s| s.residual(offsets)).collect()
    }

    fn eval(&self, p: &[f64]) -> Result<(f64, Vec<f64>), FitcError> {
        let (fitc, offsets) = self.unpack(p);
        let g = fitc.nll_grad(&self.xs, &self.residuals(&offsets))?;
        let mut grad = vec![0.0; p.len()];
        gp_gradient(self.kind, &g, &mut grad);
        // r = z − ‖x‖ + o: ∂F/∂o = Σ over the pair's samples of ∂F/∂r.
        let off = gp_len(self.kind, self.m);
        for (s, gr) in self.samples.iter().zip(&g.residual) {
            grad[off + s.pair] += gr;
        }
        // Per range: L-BFGS's first step is the gradient itself, which for the sum over
        // thousands of ranges would throw the parameters to overflow.
        let scale = 1.0 / self.samples.len() as f64;
        grad.iter_mut().for_each(|v| *v *= scale);
        Ok((g.nll * scale, grad))
    }
}

fn argmin_error(e: FitcError) -> argmin::core::Error {
    argmin::core::Error::msg(e.to_string())
}

impl CostFunction for Problem<'_> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, p: &Self::Param) -> Result<f64, argmin::core::Error> {
        let (fitc, offsets) = self.unpack(p);
        // Out-of-range trial steps of the line search cost +∞ rather than stopping the fit.
        Ok(fitc
            .nll(&self.xs, &self.residuals(&offsets))
            .map_or(f64::INFINITY, |v| v / self.samples.len() as f64))
    }
}

impl Gradient for Problem<'_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;
    fn gradient(&self, p: &Self::Param) -> Result<Vec<f64>, argmin::core::Error> {
        self.eval(p).map(|(_, g)| g).map_err(argmin_error)
    }
}

/// Fit a model with `pairs` offsets to `samples`.
pub fn fit(
    samples: &[RangeSample],
    pairs: usize,
    p: &FitParams,
    rng: &mut impl Rng,
) -> Result<Fitted, FitError> {
    if samples.len() < 2 * p.pseudo.max(1) {
        return Err(FitError::TooFew {
            samples: samples.len(),
            pseudo: p.pseudo,
        });
    }
    if let Some(i) = samples.iter().position(|s| {
        s.pair >= pairs
            || !s.z.is_finite()
            || !s.x.iter().all(|v| v.is_finite())
            || norm(&s.x) == 0.0
            || (p.kind.uses_anchor_frame() && norm(&s.x[3..]) == 0.0)
    }) {
        return Err(FitError::Sample(i));
    }
    let problem = Problem {
        kind: p.kind,
        samples,
        xs: samples.iter().map(|s| s.x).collect(),
        m: p.pseudo,
    };
    // Each pair's offset starts at its mean error.
    let mut sums = vec![(0.0, 0usize); pairs];
    for s in samples {
        sums[s.pair].0 += norm(&s.x) - s.z;
        sums[s.pair].1 += 1;
    }
    let offsets: Vec<f64> = sums
        .iter()
        .map(|(s, n)| if *n > 0 { s / *n as f64 } else { 0.0 })
        .collect();
    let mut best: Option<(f64, Vec<f64>)> = None;
    let mut results = Vec::new();
    let mut last_error = String::new();
    for _ in 0..p.starts.max(1) {
        let mut start = vec![
            rng.random_range(p.theta0.0..=p.theta0.1).ln(),
            rng.random_range(p.theta1.0..=p.theta1.1).ln(),
            rng.random_range(p.theta2.0..=p.theta2.1).ln(),
        ];
        if p.kind.n_theta() == 4 {
            start.push(rng.random_range(p.theta3.0..=p.theta3.1).ln());
        }
        start.push((p.noise_std * p.noise_std).ln());
        for _ in 0..p.pseudo {
            // A training input's directions, turned a little (the P2 kernel has a kink where
            // two directions meet), at a norm from the range.
            let x = samples[rng.random_range(0..samples.len())].x;
            let to = rng.random_range(p.pseudo_norm.0..=p.pseudo_norm.1);
            for part in x[..p.kind.dim()].chunks(3) {
                let n = norm(part);
                let d: Vec<f64> = part
                    .iter()
                    .map(|v| v / n + rng.random_range(-0.05..0.05))
                    .collect();
                let s = to / norm(&d);
                start.extend(d.iter().map(|v| v * s));
            }
        }
        start.extend(&offsets);
        let solver = LBFGS::new(MoreThuenteLineSearch::new(), 7);
        let run = Executor::new(
            Problem {
                xs: problem.xs.clone(),
                ..problem
            },
            solver,
        )
        .configure(|s| s.param(start).max_iters(p.max_iters))
        .run();
        match run {
            Ok(r) => {
                tracing::debug!(
                    iterations = r.state().get_iter(),
                    cost = r.state().get_best_cost(),
                    status = %r.state().get_termination_status(),
                    "range model start done"
                );
                // Back to the sum over the ranges.
                let cost = r.state().get_best_cost() * samples.len() as f64;
                let param = r.state().get_best_param().cloned();
                match param.filter(|_| cost.is_finite()) {
                    Some(param) => {
                        results.push(Some(cost));
                        if best.as_ref().is_none_or(|b| cost < b.0) {
                            best = Some((cost, param));
                        }
                    }
                    None => results.push(None),
                }
            }
            Err(e) => {
                last_error = e.to_string();
                results.push(None);
            }
        }
    }
    let (nll, param) = best.ok_or(FitError::NoStart(last_error))?;
    let (fitc, offsets) = problem.unpack(&param);
    Ok(Fitted {
        fitc,
        offsets,
        nll,
        starts: results,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A tag seeing two anchors from all around at 1–5 m: the error is a smooth function of
    /// the direction in the tag's frame (its body shadows the back), each pair has an offset,
    /// and the noise is 2 cm.
    fn samples(n: usize, seed: u64) -> Vec<RangeSample> {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                let az: f64 = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
                let d: f64 = rng.random_range(1.0..5.0);
                let x = [d * az.cos(), d * az.sin(), 0.8, 0.0, 0.0, 0.0];
                let pair = i % 2;
                let offset = [0.05, -0.03][pair];
                let bias = 0.12 * (0.5 - 0.5 * az.cos()).powi(2);
                let z = norm(&x) - offset
                    + bias
                    + 0.02 * rng.sample::<f64, _>(rand_distr::StandardNormal);
                RangeSample { x, z, pair }
            })
            .collect()
    }

    #[test]
    fn a_fit_learns_the_direction_dependent_bias_and_the_offsets() {
        let train = samples(500, 1);
        let test = samples(300, 2);
        let p = FitParams {
            pseudo: 12,
            starts: 2,
            max_iters: 100,
            ..FitParams::default()
        };
        let f = fit(&train, 2, &p, &mut rand_pcg::Pcg64Mcg::seed_from_u64(3)).unwrap();
        assert_eq!(f.starts.len(), 2);
        let xs: Vec<Input> = train.iter().map(|s| s.x).collect();
        let r: Vec<f64> = train.iter().map(|s| s.residual(&f.offsets)).collect();
        let post = f.fitc.posterior(&xs, &r).unwrap();
        let std = |e: &[f64]| {
            let m = e.iter().sum::<f64>() / e.len() as f64;
            (e.iter().map(|v| (v - m).powi(2)).sum::<f64>() / e.len() as f64).sqrt()
        };
        let before: Vec<f64> = test.iter().map(|s| s.z - norm(&s.x)).collect();
        let after: Vec<f64> = test
            .iter()
            .map(|s| s.z - (norm(&s.x) - f.offsets[s.pair] + post.predict(&s.x).0))
            .collect();
        let (b, a) = (std(&before), std(&after));
        // The bias and offsets are most of the error before; after, little more than the noise.
        assert!(b > 0.04, "{b}");
        assert!(a < 0.03, "std of the error {b:.3} → {a:.3} m");
        // The noise is recovered — as the predicted spread of a measurement, σ² plus the
        // latent variance (FITC's Λ may carry part of it) — and the pairs' offset difference
        // (0.08 m) too.
        let predicted = test
            .iter()
            .map(|s| {
                let (_, var) = post.predict(&s.x);
                (var + f.fitc.noise).sqrt()
            })
            .sum::<f64>()
            / test.len() as f64;
        assert!(
            (predicted - 0.02).abs() < 0.008,
            "predicted σ = {predicted}"
        );
        let diff = f.offsets[0] - f.offsets[1];
        assert!((diff - 0.08).abs() < 0.02, "offset difference {diff}");
    }

    /// Ranges whose error depends on the direction the anchor sees the tag in (its antenna's
    /// pattern, P1 eq. 1.7's case), independent of the direction in the tag's frame.
    fn anchor_samples(n: usize, seed: u64) -> Vec<RangeSample> {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let az: f64 = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
                let seen: f64 = rng.random_range(-1.2..1.2);
                let d: f64 = rng.random_range(1.0..5.0);
                let e = 0.8 / d;
                let h = (1.0 - e * e).sqrt();
                let x = [
                    h * d * az.cos(),
                    h * d * az.sin(),
                    0.8,
                    h * d * seen.cos(),
                    h * d * seen.sin(),
                    -0.8,
                ];
                let bias = 0.06 * (2.0 * seen).cos();
                let z = norm(&x) + bias + 0.02 * rng.sample::<f64, _>(rand_distr::StandardNormal);
                RangeSample { x, z, pair: 0 }
            })
            .collect()
    }

    #[test]
    fn only_the_anchor_frame_kernel_learns_an_anchor_antennas_pattern() {
        let (train, test) = (anchor_samples(500, 6), anchor_samples(300, 7));
        let after = |kind: KernelKind| {
            let p = FitParams {
                kind,
                pseudo: 12,
                starts: 2,
                max_iters: 100,
                ..FitParams::default()
            };
            let f = fit(&train, 1, &p, &mut rand_pcg::Pcg64Mcg::seed_from_u64(3)).unwrap();
            let xs: Vec<Input> = train.iter().map(|s| s.x).collect();
            let r: Vec<f64> = train.iter().map(|s| s.residual(&f.offsets)).collect();
            let post = f.fitc.posterior(&xs, &r).unwrap();
            let e: Vec<f64> = test
                .iter()
                .map(|s| s.z - (norm(&s.x) - f.offsets[0] + post.predict(&s.x).0))
                .collect();
            let m = e.iter().sum::<f64>() / e.len() as f64;
            (e.iter().map(|v| (v - m).powi(2)).sum::<f64>() / e.len() as f64).sqrt()
        };
        // Before (the offset takes the pattern's mean): the pattern's std over ψ ~ U(−1.2, 1.2)
        // is 0.06·√(½ + sin 4.8/9.6 − (sin 2.4/2.4)²) = 0.034 m, with the 0.02 m noise 0.039 m.
        // The tag's frame says nothing of ψ: its kernel stays there; the anchor's frame reaches
        // the noise.
        let (tag_frame, anchor_frame) = (after(KernelKind::P2), after(KernelKind::P1Anchor));
        assert!(tag_frame > 0.036, "tag frame {tag_frame:.3} m");
        assert!(anchor_frame < 0.025, "anchor frame {anchor_frame:.3} m");
        // The anchor-frame kernel needs the anchor's part of every input.
        let mut bad = train.clone();
        bad[4].x[3..].fill(0.0);
        let p = FitParams {
            kind: KernelKind::P1Anchor,
            pseudo: 5,
            ..FitParams::default()
        };
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        assert!(matches!(
            fit(&bad, 1, &p, &mut rng),
            Err(FitError::Sample(4))
        ));
    }

    #[test]
    fn too_few_or_bad_samples_are_refused() {
        let s = samples(10, 4);
        let p = FitParams::default();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        assert!(matches!(
            fit(&s, 2, &p, &mut rng),
            Err(FitError::TooFew { .. })
        ));
        let mut s = samples(100, 5);
        s[7].z = f64::NAN;
        let p = FitParams { pseudo: 5, ..p };
        assert!(matches!(fit(&s, 2, &p, &mut rng), Err(FitError::Sample(7))));
        let s = samples(100, 5);
        assert!(matches!(fit(&s, 1, &p, &mut rng), Err(FitError::Sample(1))));
    }
}
