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

/// Why captures' attitudes cannot serve an anchor-frame model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum AttitudeError {
    /// Capture `capture` (an index) declares `anchor` without a surveyed attitude.
    #[error("anchor {anchor} has no surveyed attitude")]
    Missing {
        /// Index of the capture.
        capture: usize,
        /// The anchor.
        anchor: DeviceId,
    },
    /// Capture `capture` surveys `anchor` otherwise than an earlier one.
    #[error("anchor {anchor}'s attitude {found:?} differs from {earlier:?} in an earlier capture")]
    Differs {
        /// Index of the capture.
        capture: usize,
        /// The anchor.
        anchor: DeviceId,
        /// Its attitude there.
        found: [f64; 3],
        /// Its attitude before.
        earlier: [f64; 3],
    },
}

impl AttitudeError {
    /// Index of the capture at fault.
    pub fn capture(&self) -> usize {
        match self {
            Self::Missing { capture, .. } | Self::Differs { capture, .. } => *capture,
        }
    }
}

/// The one attitude of each of `anchors` across `captures`, as an anchor-frame model keeps
/// them: every capture that declares an anchor must survey its attitude, and all the same (the
/// model is for anchors that stay put).
pub fn anchor_attitudes<'a>(
    anchors: impl IntoIterator<Item = DeviceId>,
    captures: impl IntoIterator<Item = &'a Capture>,
) -> Result<BTreeMap<DeviceId, [f64; 3]>, AttitudeError> {
    let anchors: std::collections::BTreeSet<DeviceId> = anchors.into_iter().collect();
    let mut out = BTreeMap::new();
    for (capture, c) in captures.into_iter().enumerate() {
        let here = attitudes(c);
        for &anchor in &anchors {
            match (here.get(&anchor), out.get(&anchor)) {
                (None, _) if c.header.devices.iter().any(|d| d.id == anchor) => {
                    return Err(AttitudeError::Missing { capture, anchor })
                }
                (Some(&found), Some(&earlier)) if found != earlier => {
                    return Err(AttitudeError::Differs {
                        capture,
                        anchor,
                        found,
                        earlier,
                    })
                }
                (Some(&found), _) => {
                    out.insert(anchor, found);
                }
                _ => {}
            }
        }
    }
    Ok(out)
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
/// the tag's antenna at the height its track gives ([`PoseTrack::height_at`]) or, where it
/// gives none, `tag_height_m` above the floor; poses count within `max_gap_s` of a pose of
/// the track.
pub fn add_ranges(
    set: &mut RangeSet,
    capture: &Capture,
    poses: &BTreeMap<DeviceId, PoseTrack>,
    tag_height_m: f64,
    max_gap_s: f64,
) {
    let surveyed = crate::aoa::data::surveyed(capture);
    let frames = frames(capture);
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
            x: range_input(
                pose,
                poses[&tag].height_at(g.t).unwrap_or(tag_height_m),
                *a,
                frames.get(&anchor),
            ),
            z: g.range_m,
            pair,
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A capture of a header only, devices given as `(id, pos, attitude)`.
    fn capture(devices: &str) -> Capture {
        let header = format!(
            r#"{{"type":"header","format":"uwb-capture","version":1,"site":"lab","radio":"dw1000","sample_period_ns":1.0,"preamble_symbols":128,"devices":[{devices}]}}"#
        );
        cirrus_protocol::capture::read_str(&header, cirrus_protocol::capture::OnBadLine::Stop)
            .unwrap()
    }

    #[test]
    fn anchor_attitudes_are_one_per_anchor_across_captures() {
        let a = capture(r#"{"id":1,"pos":[0,0,1],"attitude":[0,0,0.5]},{"id":9}"#);
        let same = capture(r#"{"id":1,"pos":[0,0,1],"attitude":[0,0,0.5]}"#);
        let without_anchor = capture(r#"{"id":9}"#);
        let got = anchor_attitudes([DeviceId(1)], [&a, &same, &without_anchor]).unwrap();
        assert_eq!(got, BTreeMap::from([(DeviceId(1), [0.0, 0.0, 0.5])]));
        // Declared without an attitude, or surveyed otherwise: refused, naming the capture.
        let bare = capture(r#"{"id":1,"pos":[0,0,1]}"#);
        let turned = capture(r#"{"id":1,"pos":[0,0,1],"attitude":[0,0,0.6]}"#);
        assert_eq!(
            anchor_attitudes([DeviceId(1)], [&a, &bare]),
            Err(AttitudeError::Missing {
                capture: 1,
                anchor: DeviceId(1)
            })
        );
        let e = anchor_attitudes([DeviceId(1)], [&a, &turned]).unwrap_err();
        assert_eq!(
            e,
            AttitudeError::Differs {
                capture: 1,
                anchor: DeviceId(1),
                found: [0.0, 0.0, 0.6],
                earlier: [0.0, 0.0, 0.5]
            }
        );
        assert_eq!(e.capture(), 1);
    }
}
