//! The network's output as an angle-of-arrival distribution (thesis P4 eq. 4.4–4.8): 256 bins
//! over [0, 2π), the maximum a-posteriori estimate from one CIR or from the summed
//! distributions of consecutive CIRs of one transmitter, and how well calibrated the
//! distributions are.

#![allow(clippy::cast_possible_truncation)] // bin indices from angles and confidences in [0, 1]

use std::f64::consts::{PI, TAU};

/// Bins over [0, 2π) (thesis: N_bin = 256).
pub const N_BINS: usize = 256;

/// `a` wrapped into [0, 2π).
pub fn wrap(a: f64) -> f64 {
    let w = a.rem_euclid(TAU);
    if w >= TAU {
        0.0
    } else {
        w
    }
}

/// The absolute difference of two angles, in [0, π].
pub fn angle_error(a: f64, b: f64) -> f64 {
    let d = wrap(a - b);
    d.min(TAU - d)
}

/// The bin of angle `a` among `n` bins (bin i covers [2πi/n, 2π(i+1)/n)).
pub fn bin_of(a: f64, n: usize) -> usize {
    ((wrap(a) / TAU * n as f64) as usize).min(n - 1)
}

/// The centre of bin `i` of `n`. (Eq. 4.7 writes the bin's lower edge; its text, and this
/// function, the centre: half a bin, 0.7°, apart.)
pub fn bin_centre(i: usize, n: usize) -> f64 {
    (i as f64 + 0.5) * TAU / n as f64
}

/// The maximum a-posteriori angle of distribution `p` (eq. 4.6–4.7).
pub fn map_estimate(p: &[f32]) -> f64 {
    let best = p
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i);
    bin_centre(best, p.len())
}

/// The probability `p` gives to angles within `radius` of `centre`.
pub fn mass_within(p: &[f32], centre: f64, radius: f64) -> f64 {
    let n = p.len();
    (0..n)
        .filter(|&i| angle_error(bin_centre(i, n), centre) <= radius)
        .map(|i| f64::from(p[i]))
        .sum()
}

/// Calibration of predicted distributions against the truth, over the event "the MAP error is
/// below `radius`": each prediction's confidence is the probability it gives to angles within
/// `radius` of its own MAP estimate; the expected calibration error is the
/// sample-weighted mean gap between confidence and the observed rate of that event, over
/// `bins` equal confidence bins. A calibrated network has ECE near 0; an over-confident one
/// predicts more mass near its MAP than its hit rate.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Expected calibration error, in [0, 1].
    pub ece: f64,
    /// Per confidence bin: (mean confidence, observed rate, samples).
    pub bins: Vec<(f64, f64, usize)>,
}

/// [`Calibration`] of `predictions` (distribution, true angle) for MAP errors below `radius`.
pub fn calibration<'a>(
    predictions: impl IntoIterator<Item = (&'a [f32], f64)>,
    radius: f64,
    bins: usize,
) -> Calibration {
    let mut acc = vec![(0.0f64, 0.0f64, 0usize); bins];
    let mut total = 0usize;
    for (p, truth) in predictions {
        let map = map_estimate(p);
        let conf = mass_within(p, map, radius).clamp(0.0, 1.0);
        let hit = angle_error(map, truth) < radius;
        let b = ((conf * bins as f64) as usize).min(bins - 1);
        acc[b].0 += conf;
        acc[b].1 += f64::from(u8::from(hit));
        acc[b].2 += 1;
        total += 1;
    }
    let bins: Vec<(f64, f64, usize)> = acc
        .into_iter()
        .map(|(c, h, n)| {
            if n == 0 {
                (0.0, 0.0, 0)
            } else {
                (c / n as f64, h / n as f64, n)
            }
        })
        .collect();
    let ece = if total == 0 {
        0.0
    } else {
        bins.iter()
            .map(|(c, h, n)| *n as f64 / total as f64 * (c - h).abs())
            .sum()
    };
    Calibration { ece, bins }
}

/// 15°, the thesis' error bound.
pub const FIFTEEN_DEG: f64 = 15.0 * PI / 180.0;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_wrap_and_centres() {
        assert_eq!(bin_of(0.0, 256), 0);
        assert_eq!(bin_of(TAU - 1e-9, 256), 255);
        assert_eq!(bin_of(-1e-9, 256), 255);
        assert_eq!(bin_of(PI, 256), 128);
        assert_eq!(bin_of(3.0 * TAU + 0.01, 256), 0);
        assert!((bin_centre(0, 256) - TAU / 512.0).abs() < 1e-12);
        for i in [0, 17, 128, 255] {
            assert_eq!(bin_of(bin_centre(i, 256), 256), i);
        }
        assert!((angle_error(0.1, TAU - 0.1) - 0.2).abs() < 1e-12);
        assert!((angle_error(-PI / 2.0, PI / 2.0) - PI).abs() < 1e-12);
    }

    #[test]
    fn map_of_one_and_of_summed_distributions() {
        let mut p = vec![0.0f32; 256];
        p[10] = 0.6;
        p[200] = 0.4;
        assert_eq!(map_estimate(&p), bin_centre(10, 256));
        // Eq. 4.8: the sum of ten CIRs' distributions picks the mode they share.
        let mut sum = vec![0.0f32; 256];
        for j in 0..10 {
            let mut q = vec![0.0f32; 256];
            q[if j < 4 { 10 } else { 200 }] = 0.55;
            q[if j < 4 { 200 } else { 10 }] = 0.45;
            for (s, x) in sum.iter_mut().zip(&q) {
                *s += x;
            }
        }
        assert_eq!(map_estimate(&sum), bin_centre(200, 256));
    }

    #[test]
    fn a_calibrated_predictor_has_small_ece_an_overconfident_one_large() {
        use rand::{RngExt, SeedableRng};
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        let mut calibrated = Vec::new();
        let mut overconfident = Vec::new();
        for _ in 0..4000 {
            // The truth lies at bin 64 with probability 0.7, else uniformly elsewhere; a
            // calibrated predictor says so, an over-confident one claims certainty.
            let truth_bin = if rng.random::<f64>() < 0.7 {
                64
            } else {
                rng.random_range(0..256)
            };
            let truth = bin_centre(truth_bin, 256);
            let mut p = vec![0.3f32 / 255.0; 256];
            p[64] = 0.7;
            calibrated.push((p, truth));
            let mut q = vec![0.0f32; 256];
            q[64] = 1.0;
            overconfident.push((q, truth));
        }
        let c = calibration(
            calibrated.iter().map(|(p, t)| (p.as_slice(), *t)),
            FIFTEEN_DEG,
            10,
        );
        let o = calibration(
            overconfident.iter().map(|(p, t)| (p.as_slice(), *t)),
            FIFTEEN_DEG,
            10,
        );
        // Bins are 1.41° wide: 15° spans bin 64 and 10 on each side. Confidence 0.7 + 20 ×
        // 0.3/255 ≈ 0.7235; hit rate 0.7 + 0.3 × 21/256 ≈ 0.7246; the over-confident one
        // claims 1.
        assert!(c.ece < 0.03, "calibrated ECE {}", c.ece);
        assert!((o.ece - 0.275).abs() < 0.03, "over-confident ECE {}", o.ece);
    }
}
