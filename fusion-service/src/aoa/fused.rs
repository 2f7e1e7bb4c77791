//! Labels without motion capture (thesis P4 §6.3): run the tag filter with the odometry model
//! and range updates only over a capture, and take its estimates as the tag's poses; the
//! angle of each CIR then follows from eq. 4.27. The heading is observable from odometry and
//! ranges once the tag has moved, so estimates count only once the filter has settled. A tag
//! with an IMU instead of wheels is labelled the same way by the range + IMU filter.

use cirrus_protocol::capture::{Capture, Record};
use cirrus_protocol::DeviceId;
use rand::Rng;

use std::collections::BTreeMap;

use super::data::{tag_cirs, DataError, PoseTrack};
use super::features;
use super::model::AoaNet;
use crate::imu_tag_filter::{ImuFilterParams, ImuTrackSetup};
use crate::range_model::{PairModel, RangeModel};
use crate::tag_tracker::{Process, RangeExpectation, TagEstimate, TagInput, TagParams, TagTracker};
use crate::thesis_tracker::Area;

/// How the fused labels are made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedParams {
    /// The filter of a tag with wheel odometry (its process is forced to odometry, AOA
    /// updates off).
    pub filter: TagParams,
    /// The filter of a tag with an IMU and no odometry (AOA updates off).
    pub imu_filter: ImuFilterParams,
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
    /// Height of the tag's antenna above the floor, m.
    pub tag_height_m: f64,
}

impl Default for FusedParams {
    fn default() -> Self {
        Self {
            filter: TagParams::default(),
            imu_filter: ImuFilterParams::default(),
            range_std_m: 0.1,
            settle_s: 5.0,
            max_pos_std_m: 0.15,
            max_heading_std_rad: 15f64.to_radians(),
            margin_m: 0.5,
            tag_height_m: 0.1,
        }
    }
}

impl FusedParams {
    /// A track of the estimates that count as labels: from `settle_s` after `t0`, within the
    /// standard deviations.
    fn keep(&self, t0: f64, track: &mut PoseTrack, e: &TagEstimate) {
        if e.t - t0 >= self.settle_s
            && e.pos_std_m < self.max_pos_std_m
            && e.heading_std_rad < self.max_heading_std_rad
        {
            track.poses.push((e.t, [e.x, e.y, e.heading]));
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
    let filter = TagParams {
        process: Process::Odometry,
        use_aoa: false,
        use_range: true,
        ..p.filter
    };
    let mut track = PoseTrack::default();
    let t0 = capture.records.first().map_or(0.0, Record::t);
    let setup = TrackSetup {
        range_std_m: p.range_std_m,
        margin_m: p.margin_m,
        tag_height_m: p.tag_height_m,
        ..TrackSetup::new(filter)
    };
    track_capture(capture, tag, &setup, rng, |e| p.keep(t0, &mut track, e))?;
    Ok(track)
}

/// The poses of `tag`, a tag with an IMU and no odometry, as the range + IMU filter
/// ([`crate::imu_tag_filter`]) estimates them over `capture` without AOA, one per input once
/// settled: labels as [`fused_poses`]', the IMU in the odometry's place.
pub fn imu_fused_poses(
    capture: &Capture,
    tag: DeviceId,
    p: &FusedParams,
) -> Result<PoseTrack, DataError> {
    let filter = ImuFilterParams {
        use_aoa: false,
        ..p.imu_filter
    };
    let mut track = PoseTrack::default();
    let t0 = capture.records.first().map_or(0.0, Record::t);
    let setup = ImuTrackSetup {
        range_std_m: p.range_std_m,
        ..ImuTrackSetup::new(filter, p.tag_height_m)
    };
    crate::imu_tag_filter::track_capture(capture, tag, &setup, |e| p.keep(t0, &mut track, e))?;
    Ok(track)
}

/// How [`track_capture`] runs the tag filter.
#[derive(Debug, Clone, Copy)]
pub struct TrackSetup<'a> {
    /// The filter.
    pub filter: TagParams,
    /// With a network: an AOA update from every CIR window the tag received.
    pub net: Option<&'a AoaNet>,
    /// With a range model: ranges weigh by its mean and standard deviation.
    pub range_model: Option<&'a RangeModel>,
    /// Standard deviation of every range without a model, m.
    pub range_std_m: f64,
    /// The particles start uniform over the anchors' box grown by this, m.
    pub margin_m: f64,
    /// Height of the tag's antenna above the floor, m: ranges are slant ranges from the
    /// anchors' surveyed height.
    pub tag_height_m: f64,
}

impl<'a> TrackSetup<'a> {
    /// `filter` without a network or a range model, ranges of 0.1 m std, a 0.5 m margin, a
    /// 0.1 m antenna.
    pub fn new(filter: TagParams) -> Self {
        Self {
            filter,
            net: None,
            range_model: None,
            range_std_m: 0.1,
            margin_m: 0.5,
            tag_height_m: 0.1,
        }
    }
}

/// A network's distributions of the CIR windows one tag received in a capture, computed in
/// batches up front and handed out as the capture's records are read.
#[derive(Debug, Default)]
pub struct CirDists {
    dists: std::collections::VecDeque<Vec<f32>>,
}

impl CirDists {
    /// The distributions of `tag`'s CIR windows in `capture` by `net`; none without a net.
    pub fn new(capture: &Capture, tag: DeviceId, net: Option<&AoaNet>) -> Result<Self, DataError> {
        let mut dists = std::collections::VecDeque::new();
        if let Some(net) = net {
            let (cirs, _) = tag_cirs(capture, &[tag])?;
            let rows: Vec<_> = cirs.iter().map(|c| features::raw(&c.window)).collect();
            for chunk in rows.chunks(4096) {
                dists.extend(
                    net.predict(chunk)
                        .map_err(|e| DataError::Model(e.to_string()))?,
                );
            }
        }
        Ok(Self { dists })
    }

    /// The distribution of `c`, the next of the tag's CIRs in record order; `None` for a CIR
    /// whose window the CIR does not hold (`tag_cirs` skipped it), or without a net.
    pub fn next(&mut self, c: &cirrus_protocol::capture::CirRecord) -> Option<Vec<f32>> {
        cirrus_edge::node::window(c.fp_index, c.first_index, &c.samples)?;
        self.dists.pop_front()
    }
}

/// Run the tag filter over `capture` for `tag` as `setup` says: its odometry, its ranges to
/// the anchors and, with a network, the AOA distribution of every CIR it received.
/// `estimate` sees the filter's estimate after every input.
pub fn track_capture(
    capture: &Capture,
    tag: DeviceId,
    setup: &TrackSetup<'_>,
    rng: &mut impl Rng,
    mut estimate: impl FnMut(&TagEstimate),
) -> Result<(), DataError> {
    let TrackSetup {
        filter,
        net,
        range_model,
        range_std_m,
        margin_m,
        tag_height_m,
    } = *setup;
    let surveyed = super::data::surveyed(capture);
    let positions: BTreeMap<DeviceId, [f64; 2]> =
        surveyed.iter().map(|(d, q)| (*d, [q[0], q[1]])).collect();
    let pos = |d: DeviceId| positions.get(&d).copied().ok_or(DataError::NoPosition(d));
    let area = Area::around(
        positions
            .iter()
            .filter(|(d, _)| **d != tag)
            .map(|(_, p)| *p),
        margin_m,
    )
    .ok_or(DataError::NoPosition(tag))?;
    let mut dists = CirDists::new(capture, tag, net)?;
    let mut f = TagTracker::new(filter, area, rng);
    let mut last_odometry: Option<f64> = None;
    for r in &capture.records {
        let e = match r {
            Record::Odometry(o) if o.device == tag => {
                let dt = last_odometry.map_or(filter.step_s, |l| (o.t - l).max(0.0));
                last_odometry = Some(o.t);
                f.update(
                    TagInput::Odometry {
                        t: o.t,
                        dp_m: o.dp,
                        dtheta_rad: o.dtheta,
                        dt_s: dt,
                    },
                    rng,
                )
            }
            Record::Range(g) if g.a == tag || g.b == tag => {
                let other = if g.a == tag { g.b } else { g.a };
                let xy = pos(other)?;
                let z = surveyed.get(&other).map_or(0.0, |q| q[2]);
                let pair = range_model
                    .filter(|m| m.knows_tag(tag))
                    .and_then(|m| PairModel::new(m, tag, other, [xy[0], xy[1], z], tag_height_m));
                f.update(
                    TagInput::Range {
                        t: g.t,
                        anchor: xy,
                        range_m: g.range_m,
                        std_m: range_std_m,
                        height_m: z - tag_height_m,
                        model: pair.as_ref().map(|p| p as &dyn RangeExpectation),
                    },
                    rng,
                )
            }
            Record::Cir(c) if c.rx == tag => {
                let Some(d) = dists.next(c) else { continue };
                f.update(
                    TagInput::Aoa {
                        t: c.t,
                        anchor: pos(c.tx)?,
                        dist: &d,
                    },
                    rng,
                )
            }
            _ => continue,
        };
        estimate(&e);
    }
    Ok(())
}
