//! Labels without motion capture (thesis P4 §6.3): run the tag filter with the odometry model
//! and range updates only over a capture, and take its estimates as the tag's poses; the
//! angle of each CIR then follows from eq. 4.27. The heading is observable from odometry and
//! ranges once the tag has moved, so estimates count only once the filter has settled.

use cirrus_protocol::capture::{Capture, Record};
use cirrus_protocol::DeviceId;
use rand::Rng;

use super::data::{DataError, PoseTrack};
use crate::tag_tracker::{Process, TagInput, TagParams, TagTracker};
use crate::thesis_tracker::Area;

/// How the fused labels are made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedParams {
    /// The filter (its process is forced to odometry, AOA updates off).
    pub filter: TagParams,
    /// Standard deviation assumed for every range, m.
    pub range_std_m: f64,
    /// Seconds from the first record before estimates count.
    pub settle_s: f64,
    /// Estimates count only while the position's standard deviation is below this, m.
    pub max_pos_std_m: f64,
    /// … and the heading's below this, rad.
    pub max_heading_std_rad: f64,
    /// Margin around the anchors' box where the filter starts its particles, m.
    pub margin_m: f64,
}

impl Default for FusedParams {
    fn default() -> Self {
        Self {
            filter: TagParams::default(),
            range_std_m: 0.1,
            settle_s: 5.0,
            max_pos_std_m: 0.1,
            max_heading_std_rad: 10f64.to_radians(),
            margin_m: 0.5,
        }
    }
}

/// The poses of `tag` as a range + odometry filter estimates them over `capture`, one per
/// input once settled. Anchors' positions come from the capture's header.
pub fn fused_poses(
    capture: &Capture,
    tag: DeviceId,
    p: &FusedParams,
    rng: &mut impl Rng,
) -> Result<PoseTrack, DataError> {
    let pos = |d: DeviceId| -> Result<[f64; 2], DataError> {
        capture
            .header
            .devices
            .iter()
            .find(|c| c.id == d)
            .and_then(|c| c.pos)
            .map(|q| [q[0], q[1]])
            .ok_or(DataError::NoPosition(d))
    };
    let anchors: Vec<[f64; 2]> = capture
        .header
        .devices
        .iter()
        .filter(|d| d.id != tag)
        .filter_map(|d| d.pos.map(|q| [q[0], q[1]]))
        .collect();
    let area = Area::around(anchors, p.margin_m).ok_or(DataError::NoPosition(tag))?;
    let filter = TagParams {
        process: Process::Odometry,
        use_aoa: false,
        use_range: true,
        ..p.filter
    };
    let mut f = TagTracker::new(filter, area, rng);
    let mut track = PoseTrack::default();
    let mut last_odometry: Option<f64> = None;
    let t0 = capture.records.first().map_or(0.0, Record::t);
    for r in &capture.records {
        let input = match r {
            Record::Odometry(o) if o.device == tag => {
                let dt = last_odometry.map_or(filter.step_s, |l| (o.t - l).max(0.0));
                last_odometry = Some(o.t);
                TagInput::Odometry {
                    t: o.t,
                    dp_m: o.dp,
                    dtheta_rad: o.dtheta,
                    dt_s: dt,
                }
            }
            Record::Range(g) if g.a == tag || g.b == tag => {
                let other = if g.a == tag { g.b } else { g.a };
                TagInput::Range {
                    t: g.t,
                    anchor: pos(other)?,
                    range_m: g.range_m,
                    std_m: p.range_std_m,
                }
            }
            _ => continue,
        };
        let e = f.update(input, rng);
        if e.t - t0 >= p.settle_s
            && e.pos_std_m < p.max_pos_std_m
            && e.heading_std_rad < p.max_heading_std_rad
        {
            track.poses.push((e.t, [e.x, e.y, e.heading]));
        }
    }
    Ok(track)
}
