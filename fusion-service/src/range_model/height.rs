//! A tag's height, estimated with its trajectory: an IMU tag that is raised and lowered (a
//! phone in a hand) rather than carried at a height it is told.
//!
//! The height is a uniform cubic B-spline on the knots of the segment's (x, y, θ) spline
//! ([`super::joint::Spline`]). The IMU's vertical specific force, levelled
//! ([`super::imu::ImuStep::up`]), reads f_up = z̈ + g + b_up + noise, with one constant bias
//! b_up per segment (the accelerometer's, along the vertical). The ranges fix the height
//! where the anchors are at different heights; the IMU shapes it between them.
//!
//! [`fit_height`] is the height's own Gauss–Newton fit, the (x, y, θ) trajectory held: the
//! starting height from the ranges alone (no model yet), and again with a model's offsets
//! before the joint refinement, which then moves the height with everything else.

use super::band::Band;
use super::imu::ImuStep;
use super::joint::Spline;
use crate::imu_level::GRAVITY_M_S2;

/// A segment's estimated height.
#[derive(Debug, Clone, PartialEq)]
pub struct Height {
    /// The height's coefficients on the segment spline's knots (as many as it has), m.
    pub coef: Vec<f64>,
    /// The accelerometer's vertical bias, m/s².
    pub acc_bias: f64,
}

impl Height {
    /// A constant height `z` on `spline`'s knots, no bias.
    pub fn level(spline: &Spline, z: f64) -> Self {
        Self {
            coef: vec![z; spline.coef.len()],
            acc_bias: 0.0,
        }
    }

    /// The height at `t`, m.
    pub fn at(&self, spline: &Spline, t: f64) -> f64 {
        at(spline, &self.coef, t)
    }
}

/// The height at `t` of coefficients `coef` on `spline`'s knots.
pub(crate) fn at(spline: &Spline, coef: &[f64], t: f64) -> f64 {
    let (i, w) = spline.basis(t);
    (0..4).map(|k| w[k] * coef[i + k]).sum()
}

/// The first coefficient's index, the basis' second derivatives and the vertical
/// acceleration z̈ at `t` of coefficients `coef` on `spline`'s knots.
fn vertical_acc(spline: &Spline, coef: &[f64], t: f64) -> (usize, [f64; 4], f64) {
    let (i, _, _, ddw) = spline.basis_derivs(t);
    let zdd = (0..4).map(|k| ddw[k] * coef[i + k]).sum();
    (i, ddw, zdd)
}

/// −log p(vertical IMU | height) up to a constant: Σ ½((z̈ + g + b − f_up)/σ)² over the
/// samples that read the vertical. With `grad`, its gradient is added into (coefficients,
/// bias).
pub(crate) fn vertical_term(
    spline: &Spline,
    coef: &[f64],
    bias: f64,
    steps: &[ImuStep],
    acc_std: f64,
    mut grad: Option<(&mut [f64], &mut f64)>,
) -> f64 {
    let mut f = 0.0;
    for s in steps {
        let Some(up) = s.up else { continue };
        let (i, ddw, zdd) = vertical_acc(spline, coef, s.t);
        let e = (zdd + GRAVITY_M_S2 + bias - up) / acc_std;
        f += 0.5 * e * e;
        if let Some((gc, gb)) = grad.as_mut() {
            let g = e / acc_std;
            for k in 0..4 {
                gc[i + k] += ddw[k] * g;
            }
            **gb += g;
        }
    }
    f
}

/// One range as the height's fit sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeightRange {
    /// Time, s.
    pub t: f64,
    /// The anchor's antenna, m.
    pub anchor: [f64; 3],
    /// The distance the geometry should give: the measured range plus its pair's offset, m.
    pub target: f64,
    /// Its weight, 1/m² (one over its variance).
    pub weight: f64,
}

/// The ranges' part of the fit's objective, ½Σ w(‖a − p(t)‖ − target)², with p's horizontal
/// position from `spline`.
fn range_term(spline: &Spline, coef: &[f64], ranges: &[HeightRange]) -> f64 {
    ranges
        .iter()
        .map(|r| {
            let e = distance(spline, coef, r).0 - r.target;
            0.5 * r.weight * e * e
        })
        .sum()
}

/// ‖a − p(t)‖ and its derivative in the height.
fn distance(spline: &Spline, coef: &[f64], r: &HeightRange) -> (f64, f64) {
    let p = spline.at(r.t);
    let z = at(spline, coef, r.t);
    let d = [r.anchor[0] - p[0], r.anchor[1] - p[1], r.anchor[2] - z];
    let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-6);
    (n, -d[2] / n)
}

/// Half-bandwidth of the height's normal equations: a residual mixes four knots.
const WIDTH: usize = 3;

/// Up to `iters` Gauss–Newton steps (Levenberg–Marquardt damped, each kept only when the
/// objective falls) on the height's coefficients from `start`, the (x, y, θ) trajectory
/// `spline` held, minimising the ranges' squared misfit (weighted) plus the vertical IMU
/// term; the bias is the vertical readings' mean misfit after each step (closed form: the
/// ranges pin the height, so it barely trades with the bias). Returns the fit and its
/// objective.
pub fn fit_height(
    spline: &Spline,
    ranges: &[HeightRange],
    steps: &[ImuStep],
    acc_std: f64,
    start: Height,
    iters: usize,
) -> (Height, f64) {
    let n = spline.coef.len();
    let mut h = start;
    if h.coef.len() != n {
        return (h, f64::NAN);
    }
    h.acc_bias = mean_bias(spline, &h.coef, steps);
    let objective = |c: &[f64], b: f64| {
        range_term(spline, c, ranges) + vertical_term(spline, c, b, steps, acc_std, None)
    };
    let mut f = objective(&h.coef, h.acc_bias);
    let mut damping = 1e-6;
    for _ in 0..iters {
        let mut band = Band::new(n, WIDTH);
        let mut g = vec![0.0; n];
        for r in ranges {
            let (d, dz) = distance(spline, &h.coef, r);
            let (i, w) = spline.basis(r.t);
            let e = d - r.target;
            for a in 0..4 {
                g[i + a] += r.weight * e * dz * w[a];
                for b in a..4 {
                    band.add(i + a, i + b, r.weight * dz * dz * w[a] * w[b]);
                }
            }
        }
        let var = 1.0 / (acc_std * acc_std);
        let mut gb = 0.0;
        vertical_term(
            spline,
            &h.coef,
            h.acc_bias,
            steps,
            acc_std,
            Some((&mut g, &mut gb)),
        );
        for s in steps.iter().filter(|s| s.up.is_some()) {
            let (i, _, _, ddw) = spline.basis_derivs(s.t);
            for a in 0..4 {
                for b in a..4 {
                    band.add(i + a, i + b, var * ddw[a] * ddw[b]);
                }
            }
        }
        let scale = (0..n).map(|i| band.at(i, i)).fold(0.0, f64::max).max(1e-12);
        let mut accepted = false;
        for _ in 0..8 {
            let mut damped = band.clone();
            for i in 0..n {
                damped.add(i, i, damping * scale);
            }
            if damped.factor().is_none() {
                damping *= 10.0;
                continue;
            }
            let step = damped.solve(g.iter().map(|v| -v).collect());
            let trial: Vec<f64> = h.coef.iter().zip(&step).map(|(c, s)| c + s).collect();
            let b = mean_bias(spline, &trial, steps);
            let ft = objective(&trial, b);
            if ft < f {
                let gain = f - ft;
                h = Height {
                    coef: trial,
                    acc_bias: b,
                };
                f = ft;
                damping = (damping / 3.0).max(1e-12);
                accepted = gain > 1e-10 * f.abs();
                break;
            }
            damping *= 10.0;
        }
        if !accepted {
            break;
        }
    }
    (h, f)
}

/// The vertical bias that best explains the readings for this height: their mean misfit
/// (0 without vertical readings).
fn mean_bias(spline: &Spline, coef: &[f64], steps: &[ImuStep]) -> f64 {
    let (mut sum, mut count) = (0.0, 0.0);
    for s in steps {
        let Some(up) = s.up else { continue };
        sum += up - GRAVITY_M_S2 - vertical_acc(spline, coef, s.t).2;
        count += 1.0;
    }
    if count > 0.0 {
        sum / count
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A tag walking a circle of radius 1 m about (2, 2) in 20 s while raised and lowered
    /// by 0.3 m about 1.1 m (period 5.7 s); anchors at 0.3 m and 2.3 m.
    fn scene() -> (Spline, Vec<HeightRange>, Vec<ImuStep>, impl Fn(f64) -> f64) {
        use std::f64::consts::TAU;
        let truth_z = |t: f64| 1.1 + 0.3 * (TAU * t / 5.7).sin();
        let xy = |t: f64| {
            let a = TAU * t / 20.0;
            [
                2.0 + a.cos(),
                2.0 + a.sin(),
                a + std::f64::consts::FRAC_PI_2,
            ]
        };
        let spline = Spline::sample(0.0, 20.0, 0.1, xy);
        let anchors = [
            [0.0, 0.0, 0.3],
            [4.0, 0.0, 2.3],
            [4.0, 4.0, 0.3],
            [0.0, 4.0, 2.3],
        ];
        let mut ranges = Vec::new();
        let mut steps = Vec::new();
        for k in 0..4000u32 {
            let t = f64::from(k) * 0.005;
            let zdd = -0.3 * (TAU / 5.7).powi(2) * (TAU * t / 5.7).sin();
            steps.push(ImuStep {
                t,
                acc: [0.0, 0.0],
                gyr: 0.0,
                up: Some(zdd + GRAVITY_M_S2 + 0.07),
            });
            if k % 10 == 0 {
                let a = anchors[(k as usize / 10) % 4];
                let p = spline.at(t);
                let z = truth_z(t);
                let d = ((a[0] - p[0]).powi(2) + (a[1] - p[1]).powi(2) + (a[2] - z).powi(2)).sqrt();
                ranges.push(HeightRange {
                    t,
                    anchor: a,
                    target: d,
                    weight: 1.0 / 0.03f64.powi(2),
                });
            }
        }
        (spline, ranges, steps, truth_z)
    }

    #[test]
    fn the_height_and_its_bias_are_found_from_ranges_and_the_vertical_accelerometer() {
        // Exact ranges and readings with a 0.07 m/s² bias, started at a level 1.1 m: the fit
        // finds the true swing (to 5 mm over the inner span; the spline's ends are held by
        // fewer samples) and the bias.
        let (spline, ranges, steps, truth_z) = scene();
        let start = Height::level(&spline, 1.1);
        let (h, f) = fit_height(&spline, &ranges, &steps, 0.05, start, 20);
        assert!(f.is_finite());
        let worst = (20..180)
            .map(|k| f64::from(k) * 0.1)
            .map(|t| (h.at(&spline, t) - truth_z(t)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.005, "height off by {worst} m");
        assert!((h.acc_bias - 0.07).abs() < 0.005, "bias {}", h.acc_bias);
    }

    #[test]
    fn without_vertical_readings_the_ranges_alone_fix_the_height() {
        let (spline, ranges, mut steps, truth_z) = scene();
        for s in &mut steps {
            s.up = None;
        }
        let (h, _) = fit_height(
            &spline,
            &ranges,
            &steps,
            0.05,
            Height::level(&spline, 1.1),
            20,
        );
        let worst = (20..180)
            .map(|k| f64::from(k) * 0.1)
            .map(|t| (h.at(&spline, t) - truth_z(t)).abs())
            .fold(0.0, f64::max);
        assert!(worst < 0.01, "height off by {worst} m");
        assert_eq!(h.acc_bias, 0.0);
    }

    #[test]
    fn the_vertical_terms_gradient_matches_finite_differences() {
        let (spline, _, steps, _) = scene();
        let coef: Vec<f64> = (0..spline.coef.len())
            .map(|k| 1.0 + 0.01 * (f64::from(u32::try_from(k).unwrap()) * 0.7).sin())
            .collect();
        let (mut gc, mut gb) = (vec![0.0; coef.len()], 0.0);
        vertical_term(&spline, &coef, 0.02, &steps, 0.05, Some((&mut gc, &mut gb)));
        let f = |c: &[f64], b: f64| vertical_term(&spline, c, b, &steps, 0.05, None);
        let h = 1e-6;
        for k in [0, 5, 77, coef.len() - 1] {
            let mut up = coef.clone();
            up[k] += h;
            let mut dn = coef.clone();
            dn[k] -= h;
            let fd = (f(&up, 0.02) - f(&dn, 0.02)) / (2.0 * h);
            assert!(
                (fd - gc[k]).abs() < 1e-4 * fd.abs().max(1.0),
                "{k}: {fd} vs {}",
                gc[k]
            );
        }
        let fd = (f(&coef, 0.02 + h) - f(&coef, 0.02 - h)) / (2.0 * h);
        assert!((fd - gb).abs() < 1e-4 * fd.abs().max(1.0));
    }
}
