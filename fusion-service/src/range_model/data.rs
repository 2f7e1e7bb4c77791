//! Training and test ranges from a capture: each range between a tag and a surveyed anchor,
//! with the tag's pose at that time (from ground truth, or from a filter's estimates), becomes
//! a range vector in the tag's frame (and in the anchor's, where the header surveys the
//! anchor's attitude) and the measured range.

use std::collections::BTreeMap;

use cirrus_protocol::capture::{Capture, Record};
use cirrus_protocol::DeviceId;

use super::fit::RangeSample;
use super::{range_input, Rotation};
use crate::aoa::data::PoseTrack;

/// A capture's ranges to the tags, with their pairs.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RangeSet {
    /// The samples; `pair` indexes `pairs`.
    pub samples: Vec<RangeSample>,
    /// (tag, anchor) of each pair index.
    pub pairs: Vec<(DeviceId, DeviceId)>,
    /// Ranges dropped: no pose at that time, or the other device not surveyed.
    pub dropped: usize,
    /// The surveyed attitudes of the anchors (roll, pitch, yaw; from the captures' headers).
    pub attitudes: BTreeMap<DeviceId, [f64; 3]>,
}

/// The attitudes (roll, pitch, yaw) the capture's header surveys.
pub fn attitudes(capture: &Capture) -> BTreeMap<DeviceId, [f64; 3]> {
    capture
        .header
        .devices
        .iter()
        .filter_map(|d| d.attitude.map(|a| (d.id, a)))
        .collect()
}

/// The anchors' frames (anchor to site) of a capture's surveyed attitudes.
pub fn frames(capture: &Capture) -> BTreeMap<DeviceId, Rotation> {
    attitudes(capture)
        .into_iter()
        .map(|(d, a)| (d, cirrus_protocol::capture::attitude_matrix(a)))
        .collect()
}

impl RangeSet {
    /// The index of pair (tag, anchor), added if new.
    pub fn pair(&mut self, tag: DeviceId, anchor: DeviceId) -> usize {
        match self.pairs.iter().position(|&p| p == (tag, anchor)) {
            Some(i) => i,
            None => {
                self.pairs.push((tag, anchor));
                self.pairs.len() - 1
            }
        }
    }
}

/// Add the ranges of `capture` between one of `poses`' tags and a surveyed anchor to `set`,
/// the tag's antenna `tag_height_m` above the floor; poses count within `max_gap_s` of a
/// pose of the track.
pub fn add_ranges(
    set: &mut RangeSet,
    capture: &Capture,
    poses: &BTreeMap<DeviceId, PoseTrack>,
    tag_height_m: f64,
    max_gap_s: f64,
) {
    let surveyed = crate::aoa::data::surveyed(capture);
    let frames = frames(capture);
    set.attitudes.extend(attitudes(capture));
    for r in &capture.records {
        let Record::Range(g) = r else { continue };
        let (tag, anchor) = if poses.contains_key(&g.a) {
            (g.a, g.b)
        } else if poses.contains_key(&g.b) {
            (g.b, g.a)
        } else {
            continue;
        };
        let (Some(pose), Some(a)) = (poses[&tag].at(g.t, max_gap_s), surveyed.get(&anchor)) else {
            set.dropped += 1;
            continue;
        };
        if !g.range_m.is_finite() {
            set.dropped += 1;
            continue;
        }
        let pair = set.pair(tag, anchor);
        set.samples.push(RangeSample {
            x: range_input(pose, tag_height_m, *a, frames.get(&anchor)),
            z: g.range_m,
            pair,
        });
    }
}
