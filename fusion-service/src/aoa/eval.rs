//! Scoring a network against labelled windows (thesis P4 §5): the share of maximum
//! a-posteriori errors below 15° from one CIR (eq. 4.6–4.7) and from the summed distributions
//! of the 10 latest CIRs of the same transmitter (eq. 4.8), the median error, and the expected
//! calibration error of the distributions (the thesis' future-work chapter asks for
//! calibrated distributions).

#![allow(clippy::cast_possible_truncation)] // the network computes in f32

use std::collections::{BTreeMap, VecDeque};

use cirrus_protocol::DeviceId;

use super::data::TagCir;
use super::dist::{angle_error, calibration, map_estimate, FIFTEEN_DEG};
use super::features;
use super::model::{AoaNet, ModelError};
use super::train::Sample;

/// CIRs summed for the multi-CIR estimate (thesis: 10).
pub const CONSECUTIVE: usize = 10;

/// How well a network does on a set of windows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AoaScores {
    /// Windows scored.
    pub samples: usize,
    /// Share of single-CIR MAP errors below 15°.
    pub below_15_single: f64,
    /// Share of 10-CIR MAP errors below 15° (scored once 10 CIRs of the transmitter are in).
    pub below_15_ten: f64,
    /// Median single-CIR MAP error, degrees.
    pub median_error_deg: f64,
    /// Expected calibration error (10 bins) of the single-CIR distributions for the event
    /// "MAP error below 15°".
    pub ece: f64,
}

/// Score `net` on `labelled` windows (in time order).
pub fn score(net: &AoaNet, labelled: &[(TagCir, Sample)]) -> Result<AoaScores, ModelError> {
    let rows: Vec<[f32; features::N_FEATURES]> = labelled.iter().map(|(_, s)| s.features).collect();
    let mut probs = Vec::with_capacity(rows.len());
    for chunk in rows.chunks(4096) {
        probs.extend(net.predict(chunk)?);
    }
    let mut errors = Vec::with_capacity(rows.len());
    let mut recent: BTreeMap<(DeviceId, DeviceId), VecDeque<usize>> = BTreeMap::new();
    let (mut ten_hits, mut ten_n) = (0usize, 0usize);
    for (i, ((c, s), p)) in labelled.iter().zip(&probs).enumerate() {
        errors.push(angle_error(map_estimate(p), s.angle));
        let q = recent.entry((c.tag, c.tx)).or_default();
        q.push_back(i);
        if q.len() > CONSECUTIVE {
            q.pop_front();
        }
        if q.len() == CONSECUTIVE {
            let mut sum = vec![0.0f32; p.len()];
            for &j in q.iter() {
                for (a, b) in sum.iter_mut().zip(&probs[j]) {
                    *a += b;
                }
            }
            ten_n += 1;
            if angle_error(map_estimate(&sum), s.angle) < FIFTEEN_DEG {
                ten_hits += 1;
            }
        }
    }
    let n = errors.len();
    let below = errors.iter().filter(|e| **e < FIFTEEN_DEG).count();
    let mut sorted = errors.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted.get(n / 2).copied().unwrap_or(f64::NAN);
    let cal = calibration(
        probs
            .iter()
            .zip(labelled)
            .map(|(p, (_, s))| (p.as_slice(), s.angle)),
        FIFTEEN_DEG,
        10,
    );
    let share = |k: usize, n: usize| {
        if n == 0 {
            f64::NAN
        } else {
            k as f64 / n as f64
        }
    };
    Ok(AoaScores {
        samples: n,
        below_15_single: share(below, n),
        below_15_ten: share(ten_hits, ten_n),
        median_error_deg: median.to_degrees(),
        ece: cal.ece,
    })
}
