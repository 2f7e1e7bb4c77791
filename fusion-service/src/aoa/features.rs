//! The network's input (thesis P4 §3.3): from the 11-sample window around the first path, the
//! magnitudes of the first ten samples and the phase differences of the ten consecutive pairs
//! — phase differences, not phases, because every CIR carries an arbitrary carrier phase. The
//! 20 values are then standardised with the training set's mean and deviation.

#![allow(clippy::cast_possible_truncation)] // the network computes in f32

use cirrus_protocol::link::Complex16;
use cirrus_protocol::mesh::CIR_WINDOW_LEN;
use serde::{Deserialize, Serialize};

/// Inputs of the network.
pub const N_FEATURES: usize = 20;

/// The 20 raw features of a window: `[|h₀|…|h₉|, arg(h₁h₀*)…arg(h₁₀h₉*)]`, phases in (−π, π].
pub fn raw(window: &[Complex16; CIR_WINDOW_LEN]) -> [f32; N_FEATURES] {
    let mut f = [0.0f32; N_FEATURES];
    let c = |s: Complex16| (f64::from(s.re), f64::from(s.im));
    for k in 0..10 {
        let (a_re, a_im) = c(window[k]);
        let (b_re, b_im) = c(window[k + 1]);
        f[k] = a_re.hypot(a_im) as f32;
        // b · conj(a)
        let re = b_re * a_re + b_im * a_im;
        let im = b_im * a_re - b_re * a_im;
        f[10 + k] = if re == 0.0 && im == 0.0 {
            0.0
        } else {
            im.atan2(re) as f32
        };
    }
    f
}

/// Per-feature standardisation, fitted on the training set and stored with the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalisation {
    /// Mean of each feature.
    pub mean: Vec<f32>,
    /// Standard deviation of each feature (1 where the data had none).
    pub std: Vec<f32>,
}

impl Normalisation {
    /// Mean and standard deviation of `rows`; `None` without rows.
    pub fn fit(rows: &[[f32; N_FEATURES]]) -> Option<Self> {
        if rows.is_empty() {
            return None;
        }
        let n = rows.len() as f64;
        let mut mean = [0.0f64; N_FEATURES];
        for r in rows {
            for (m, x) in mean.iter_mut().zip(r) {
                *m += f64::from(*x) / n;
            }
        }
        let mut var = [0.0f64; N_FEATURES];
        for r in rows {
            for ((v, m), x) in var.iter_mut().zip(&mean).zip(r) {
                *v += (f64::from(*x) - m).powi(2) / n;
            }
        }
        Some(Self {
            mean: mean.iter().map(|m| *m as f32).collect(),
            std: var
                .iter()
                .map(|v| if *v > 1e-12 { v.sqrt() as f32 } else { 1.0 })
                .collect(),
        })
    }

    /// `row` standardised.
    pub fn apply(&self, row: &[f32; N_FEATURES]) -> [f32; N_FEATURES] {
        let mut out = [0.0; N_FEATURES];
        for (k, o) in out.iter_mut().enumerate() {
            *o = (row[k] - self.mean[k]) / self.std[k];
        }
        out
    }

    /// Whether it has one finite mean and one finite, positive deviation per feature.
    pub fn is_valid(&self) -> bool {
        self.mean.len() == N_FEATURES
            && self.std.len() == N_FEATURES
            && self.mean.iter().all(|m| m.is_finite())
            && self.std.iter().all(|s| s.is_finite() && *s > 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn magnitudes_and_phase_differences_by_hand() {
        let mut w = [Complex16::new(0, 0); CIR_WINDOW_LEN];
        // Magnitude 5 throughout; steps of +90°, +90°, then 180°.
        w[0] = Complex16::new(3, 4);
        w[1] = Complex16::new(-4, 3); // (−4+3i)(3−4i) = 25i: +90°
        w[2] = Complex16::new(-3, -4); // (−3−4i)(−4−3i) = 25i: +90°
        w[3] = Complex16::new(3, 4); // (3+4i)(−3+4i) = −25: 180°
        let f = raw(&w);
        assert!((f[0] - 5.0).abs() < 1e-6 && (f[1] - 5.0).abs() < 1e-6);
        let q = std::f32::consts::FRAC_PI_2;
        assert!((f[10] - q).abs() < 1e-6, "{}", f[10]);
        assert!((f[11] - q).abs() < 1e-6, "{}", f[11]);
        assert!((f[12] - std::f32::consts::PI).abs() < 1e-6, "{}", f[12]);
        // A zero sample has no phase: 0 by convention.
        assert_eq!(f[14], 0.0);
        // Only the first ten magnitudes are inputs: the last sample's is not.
        w[10] = Complex16::new(100, 0);
        assert_eq!(raw(&w)[..10], f[..10]);
    }

    #[test]
    fn a_common_phase_rotation_changes_nothing() {
        // Multiplying every sample by i (a carrier phase of 90°) keeps magnitudes and
        // differences.
        let w: [Complex16; CIR_WINDOW_LEN] =
            std::array::from_fn(|k| Complex16::new(100 + 7 * k as i16, -30 + 11 * k as i16));
        let r: [Complex16; CIR_WINDOW_LEN] =
            std::array::from_fn(|k| Complex16::new(-w[k].im, w[k].re));
        let (a, b) = (raw(&w), raw(&r));
        for k in 0..N_FEATURES {
            assert!(
                (a[k] - b[k]).abs() < 1e-5,
                "feature {k}: {} vs {}",
                a[k],
                b[k]
            );
        }
    }

    #[test]
    fn standardisation_gives_zero_mean_unit_deviation() {
        let rows: Vec<[f32; N_FEATURES]> = (0..100)
            .map(|i| std::array::from_fn(|k| (i as f32) * (k as f32 + 1.0) + 3.0))
            .collect();
        let n = Normalisation::fit(&rows).unwrap();
        assert!(n.is_valid());
        let z: Vec<[f32; N_FEATURES]> = rows.iter().map(|r| n.apply(r)).collect();
        for k in 0..N_FEATURES {
            let m: f32 = z.iter().map(|r| r[k]).sum::<f32>() / 100.0;
            let v: f32 = z.iter().map(|r| (r[k] - m).powi(2)).sum::<f32>() / 100.0;
            assert!(m.abs() < 1e-4 && (v - 1.0).abs() < 1e-3, "{k}: {m} {v}");
        }
        // A constant feature keeps deviation 1 (no division by zero).
        let flat = vec![[2.0f32; N_FEATURES]; 5];
        assert!(Normalisation::fit(&flat)
            .unwrap()
            .std
            .iter()
            .all(|s| *s == 1.0));
        assert!(Normalisation::fit(&[]).is_none());
    }
}
