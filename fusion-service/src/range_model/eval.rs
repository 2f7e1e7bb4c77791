//! How well a range model corrects ranges (thesis P1 Table 1, Fig. 1.6): the standard
//! deviation of the range error before (z − ‖r‖) and after (z − the model's expected range)
//! correction, overall and in bins of the model's predicted standard deviation — a model that
//! knows when it is unsure shows larger errors in its less confident bins.

use super::data::RangeSet;
use super::RangeModel;

/// One bin of predicted standard deviation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConfidenceBin {
    /// Predicted standard deviations in [low, high), m.
    pub low_m: f64,
    /// …
    pub high_m: f64,
    /// Ranges in the bin.
    pub count: usize,
    /// Standard deviation of the error before correction, m.
    pub before_std_m: f64,
    /// … after.
    pub after_std_m: f64,
    /// Mean predicted standard deviation in the bin, m.
    pub predicted_std_m: f64,
}

/// The scores.
#[derive(Debug, Clone, PartialEq)]
pub struct RangeScores {
    /// Ranges scored.
    pub count: usize,
    /// Standard deviation of z − ‖r‖, m.
    pub before_std_m: f64,
    /// … of z − expected, m.
    pub after_std_m: f64,
    /// Mean of z − ‖r‖ and of z − expected, m.
    pub before_mean_m: f64,
    /// …
    pub after_mean_m: f64,
    /// Bins of predicted standard deviation (quantiles: about equal counts).
    pub bins: Vec<ConfidenceBin>,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    if v.is_empty() {
        return (0.0, 0.0);
    }
    let m = v.iter().sum::<f64>() / v.len() as f64;
    (
        m,
        (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len() as f64).sqrt(),
    )
}

/// Score `model` on `set`, with `bins` bins of predicted standard deviation.
pub fn score(model: &RangeModel, set: &RangeSet, bins: usize) -> RangeScores {
    // (predicted std, error before, error after)
    let mut rows: Vec<(f64, f64, f64)> = set
        .samples
        .iter()
        .map(|s| {
            let (tag, anchor) = set.pairs[s.pair];
            let c = model.correct(tag, anchor, &s.x);
            let n = super::norm(&s.x);
            (c.std_m, s.z - n, s.z - c.expected_m)
        })
        .collect();
    let before: Vec<f64> = rows.iter().map(|r| r.1).collect();
    let after: Vec<f64> = rows.iter().map(|r| r.2).collect();
    let (bm, bs) = mean_std(&before);
    let (am, as_) = mean_std(&after);
    rows.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = rows.len();
    let bins = bins.max(1).min(n.max(1));
    let mut out = Vec::new();
    for b in 0..bins {
        let (lo, hi) = (b * n / bins, (b + 1) * n / bins);
        let chunk = &rows[lo..hi];
        if chunk.is_empty() {
            continue;
        }
        let before: Vec<f64> = chunk.iter().map(|r| r.1).collect();
        let after: Vec<f64> = chunk.iter().map(|r| r.2).collect();
        out.push(ConfidenceBin {
            low_m: chunk[0].0,
            high_m: rows.get(hi).map_or(chunk[chunk.len() - 1].0, |r| r.0),
            count: chunk.len(),
            before_std_m: mean_std(&before).1,
            after_std_m: mean_std(&after).1,
            predicted_std_m: chunk.iter().map(|r| r.0).sum::<f64>() / chunk.len() as f64,
        });
    }
    RangeScores {
        count: n,
        before_std_m: bs,
        after_std_m: as_,
        before_mean_m: bm,
        after_mean_m: am,
        bins: out,
    }
}

/// The tag filter's error over a capture against its true poses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagRmse {
    /// Position RMSE, m.
    pub pos_m: f64,
    /// Heading RMSE, rad.
    pub heading_rad: f64,
    /// Estimates scored.
    pub count: usize,
    /// Height RMSE, m, where the filter estimates the height and the truth gives it.
    pub height_m: Option<f64>,
}

/// The squared errors of a tag filter's estimates against the truth, from [`TAG_SETTLE_S`]
/// after the capture's first record.
struct Scoring<'a> {
    truth: &'a crate::aoa::data::PoseTrack,
    /// The height the filter's ranges are given for, m.
    tag_height_m: f64,
    t0: f64,
    se_pos: f64,
    se_heading: f64,
    n: usize,
    se_height: f64,
    n_height: usize,
}

impl<'a> Scoring<'a> {
    fn new(
        capture: &cirrus_protocol::capture::Capture,
        truth: &'a crate::aoa::data::PoseTrack,
        tag_height_m: f64,
    ) -> Self {
        Self {
            truth,
            tag_height_m,
            t0: capture
                .records
                .first()
                .map_or(0.0, cirrus_protocol::capture::Record::t),
            se_pos: 0.0,
            se_heading: 0.0,
            n: 0,
            se_height: 0.0,
            n_height: 0,
        }
    }

    fn add(&mut self, e: &crate::tag_tracker::TagEstimate) {
        if e.t - self.t0 < TAG_SETTLE_S {
            return;
        }
        if let Some(q) = self.truth.at(e.t, 0.1) {
            self.se_pos += (e.x - q[0]).powi(2) + (e.y - q[1]).powi(2);
            self.se_heading += crate::tag_tracker::wrap_pi(e.heading - q[2]).powi(2);
            self.n += 1;
            if let (Some(raised), Some(z)) = (e.raised_m, self.truth.height_at(e.t)) {
                self.se_height += (self.tag_height_m + raised - z).powi(2);
                self.n_height += 1;
            }
        }
    }

    fn rmse(&self) -> TagRmse {
        let k = self.n.max(1) as f64;
        TagRmse {
            pos_m: (self.se_pos / k).sqrt(),
            heading_rad: (self.se_heading / k).sqrt(),
            count: self.n,
            height_m: (self.n_height > 0).then(|| (self.se_height / self.n_height as f64).sqrt()),
        }
    }
}

/// Seconds after a capture's first record before [`tag_rmse`] scores: the filter starts
/// from particles spread over the whole area.
pub const TAG_SETTLE_S: f64 = 10.0;

/// Run the range + odometry tag filter `base` (thesis P4 §6.2; AOA off, its process the
/// random walk where the capture has no odometry of `tag`) over `capture`, with `model` or with the geometric range
/// and [`TagsParams`](crate::tags::TagsParams)' default std (0.1 m), and score its estimates
/// from [`TAG_SETTLE_S`] after the first record against `truth`. Deterministic for a `seed`.
pub fn tag_rmse(
    capture: &cirrus_protocol::capture::Capture,
    tag: cirrus_protocol::DeviceId,
    truth: &crate::aoa::data::PoseTrack,
    model: Option<&RangeModel>,
    base: crate::tag_tracker::TagParams,
    tag_height_m: f64,
    seed: u64,
) -> Result<TagRmse, crate::aoa::data::DataError> {
    use crate::aoa::fused::{track_capture, TrackSetup};
    use crate::tag_tracker::{Process, TagParams};
    use cirrus_protocol::capture::Record;
    use rand::SeedableRng;

    let odometry = capture
        .records
        .iter()
        .any(|r| matches!(r, Record::Odometry(o) if o.device == tag));
    let filter = TagParams {
        process: if odometry {
            Process::Odometry
        } else {
            Process::RandomWalk
        },
        use_aoa: false,
        use_range: true,
        ..base
    };
    let setup = TrackSetup {
        range_model: model,
        range_std_m: crate::tags::TagsParams::default().range_std_m,
        tag_height_m,
        ..TrackSetup::new(filter)
    };
    let mut scoring = Scoring::new(capture, truth, tag_height_m);
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    track_capture(capture, tag, &setup, &mut rng, |e| scoring.add(e))?;
    Ok(scoring.rmse())
}

/// Run the range + IMU tag filter [`crate::imu_tag_filter`] over `capture` as `setup` says
/// and score its estimates from [`TAG_SETTLE_S`] after the first record against `truth` (the
/// height too, where the filter estimates it and the truth gives it). For tags with an IMU
/// and no odometry; deterministic.
pub fn imu_tag_rmse(
    capture: &cirrus_protocol::capture::Capture,
    tag: cirrus_protocol::DeviceId,
    truth: &crate::aoa::data::PoseTrack,
    setup: &crate::imu_tag_filter::ImuTrackSetup<'_>,
) -> Result<TagRmse, crate::aoa::data::DataError> {
    let mut scoring = Scoring::new(capture, truth, setup.tag_height_m);
    crate::imu_tag_filter::track_capture(capture, tag, setup, |e| scoring.add(e))?;
    Ok(scoring.rmse())
}
