//! Labelled CIR windows for training and evaluating the network: each CIR a tag received is
//! cut to the 11-sample window the mesh carries (edge-node's [`cirrus_edge::node::window`],
//! the same function the live node uses) and labelled with the angle at which the tag saw the
//! transmitting anchor, from a pose of the tag: ground truth (`--truth`) or the tag filter's
//! estimate (`--fused`, thesis P4 §6.3).

use std::collections::BTreeMap;

use cirrus_protocol::capture::{Capture, Record};
use cirrus_protocol::link::Complex16;
use cirrus_protocol::mesh::CIR_WINDOW_LEN;
use cirrus_protocol::DeviceId;
use serde::Deserialize;

use super::features;
use super::train::Sample;

/// What is wrong with the data.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum DataError {
    /// A truth line is not a truth record.
    #[error("truth line {line}: {reason}")]
    Truth {
        /// 1-based.
        line: usize,
        /// Why.
        reason: String,
    },
    /// An anchor's position is needed but the capture's header has none.
    #[error("the capture gives no position for device {0}: survey it in the header")]
    NoPosition(DeviceId),
    /// The network failed on the windows.
    #[error("the network: {0}")]
    Model(String),
}

/// The positions (x, y, z) of the devices the capture's header surveys.
pub fn surveyed(capture: &Capture) -> BTreeMap<DeviceId, [f64; 3]> {
    capture
        .header
        .devices
        .iter()
        .filter_map(|d| d.pos.map(|p| (d.id, p)))
        .collect()
}

/// The devices with wheel odometry in a capture: its tags.
pub fn odometry_devices(capture: &Capture) -> std::collections::BTreeSet<DeviceId> {
    capture
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Odometry(o) => Some(o.device),
            _ => None,
        })
        .collect()
}

/// Poses of one tag over time, for interpolation.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PoseTrack {
    /// (t, x, y, heading), by time.
    pub poses: Vec<(f64, [f64; 3])>,
    /// (t, height of the antenna), by time, where the truth gives it (empty where it does
    /// not: the tag was at the height it is told to be at).
    pub heights: Vec<(f64, f64)>,
}

impl PoseTrack {
    /// The antenna's height at `t`, linear between the two around it and held beyond the
    /// first and last; `None` where the truth gave no heights.
    pub fn height_at(&self, t: f64) -> Option<f64> {
        let h = &self.heights;
        let i = h.partition_point(|(s, _)| *s <= t);
        match (i.checked_sub(1).map(|k| h[k]), h.get(i)) {
            (Some((ta, a)), Some(&(tb, b))) if tb > ta => Some(a + (t - ta) / (tb - ta) * (b - a)),
            (Some((_, a)), _) => Some(a),
            (None, b) => b.map(|(_, z)| *z),
        }
    }

    /// The pose at `t`, linear between the two poses around it (heading along the shorter
    /// arc); `None` outside the track or across a gap longer than `max_gap_s`.
    pub fn at(&self, t: f64, max_gap_s: f64) -> Option<[f64; 3]> {
        let i = self.poses.partition_point(|(s, _)| *s <= t);
        if i == 0 || i == self.poses.len() {
            return (i == self.poses.len() && i > 0 && self.poses[i - 1].0 == t)
                .then(|| self.poses[i - 1].1);
        }
        let (t0, a) = self.poses[i - 1];
        let (t1, b) = self.poses[i];
        if t1 - t0 > max_gap_s {
            return None;
        }
        let u = if t1 > t0 { (t - t0) / (t1 - t0) } else { 0.0 };
        let dth = crate::tag_tracker::wrap_pi(b[2] - a[2]);
        Some([
            a[0] + u * (b[0] - a[0]),
            a[1] + u * (b[1] - a[1]),
            crate::tag_tracker::wrap_pi(a[2] + u * dth),
        ])
    }
}

#[derive(Deserialize)]
struct TruthLine {
    r#type: String,
    t: Option<f64>,
    id: Option<String>,
    x: Option<f64>,
    y: Option<f64>,
    heading: Option<f64>,
    z: Option<f64>,
}

/// The tags' tracks of a truth file (`edge-node sim --truth`): `{"type":"tag",…}` lines;
/// other types (people) are skipped.
pub fn read_truth(text: &str) -> Result<BTreeMap<DeviceId, PoseTrack>, DataError> {
    let mut out: BTreeMap<DeviceId, PoseTrack> = BTreeMap::new();
    for (k, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let bad = |reason: String| DataError::Truth {
            line: k + 1,
            reason,
        };
        let l: TruthLine = serde_json::from_str(line).map_err(|e| bad(e.to_string()))?;
        if l.r#type != "tag" {
            continue;
        }
        let (Some(t), Some(id), Some(x), Some(y), Some(h)) = (l.t, l.id, l.x, l.y, l.heading)
        else {
            return Err(bad("a tag line needs t, id, x, y and heading".into()));
        };
        if ![t, x, y, h].iter().all(|v| v.is_finite()) {
            return Err(bad("non-finite value".into()));
        }
        let id: u16 = id
            .parse()
            .map_err(|_| bad(format!("id {id:?} is not a device id")))?;
        let track = out.entry(DeviceId(id)).or_default();
        track.poses.push((t, [x, y, h]));
        if let Some(z) = l.z {
            if !z.is_finite() {
                return Err(bad("non-finite value".into()));
            }
            track.heights.push((t, z));
        }
    }
    for track in out.values_mut() {
        track.poses.sort_by(|a, b| a.0.total_cmp(&b.0));
        track.heights.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    Ok(out)
}

/// `seconds` of the simulated `scene` (edge-node's simulator): the capture its radios' hosts
/// would write, and the true poses of its tags.
pub fn simulate(
    scene: cirrus_edge::sim::Scene,
    seconds: f64,
) -> Result<(Capture, BTreeMap<DeviceId, PoseTrack>), cirrus_edge::sim::SceneError> {
    use cirrus_edge::sim::{Event, Simulator};
    let header = scene.capture_header()?;
    let mut sim = Simulator::new(scene)?;
    let mut records = Vec::new();
    let mut truth: BTreeMap<DeviceId, PoseTrack> = BTreeMap::new();
    sim.run_until(seconds, &mut |e| match e {
        Event::Tag(p) => {
            let track = truth.entry(p.id).or_default();
            track.poses.push((p.t, [p.x, p.y, p.heading]));
            track.heights.push((p.t, p.z));
        }
        other => records.extend(other.into_record()),
    });
    let capture = Capture {
        header,
        records,
        bad_lines: Vec::new(),
        unknown: Vec::new(),
    };
    Ok((capture, truth))
}

/// One CIR window a tag received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagCir {
    /// Reception time, s.
    pub t: f64,
    /// The tag.
    pub tag: DeviceId,
    /// The anchor that sent it.
    pub tx: DeviceId,
    /// The anchor's position.
    pub anchor: [f64; 2],
    /// The window.
    pub window: [Complex16; CIR_WINDOW_LEN],
}

/// Every CIR window received by one of `tags` in `capture`, in order. Windows the CIR does
/// not fully hold are skipped (counted in the second value).
pub fn tag_cirs(capture: &Capture, tags: &[DeviceId]) -> Result<(Vec<TagCir>, usize), DataError> {
    let pos: BTreeMap<DeviceId, Option<[f64; 3]>> = capture
        .header
        .devices
        .iter()
        .map(|d| (d.id, d.pos))
        .collect();
    let mut out = Vec::new();
    let mut short = 0;
    for r in &capture.records {
        let Record::Cir(c) = r else { continue };
        if !tags.contains(&c.rx) {
            continue;
        }
        let Some(anchor) = pos.get(&c.tx).copied().flatten() else {
            return Err(DataError::NoPosition(c.tx));
        };
        match cirrus_edge::node::window(c.fp_index, c.first_index, &c.samples) {
            Some((_, window)) => out.push(TagCir {
                t: c.t,
                tag: c.rx,
                tx: c.tx,
                anchor: [anchor[0], anchor[1]],
                window,
            }),
            None => short += 1,
        }
    }
    Ok((out, short))
}

/// The angle at which a tag at `pose` (x, y, θ) sees `anchor` (eq. 4.24, 4.27).
pub fn angle_of(pose: [f64; 3], anchor: [f64; 2]) -> f64 {
    (anchor[1] - pose[1]).atan2(anchor[0] - pose[0]) - pose[2]
}

/// Training samples from `cirs` labelled by `poses`; CIRs outside the tracks are dropped.
pub fn label(
    cirs: &[TagCir],
    poses: &BTreeMap<DeviceId, PoseTrack>,
    max_gap_s: f64,
) -> Vec<(TagCir, Sample)> {
    cirs.iter()
        .filter_map(|c| {
            let pose = poses.get(&c.tag)?.at(c.t, max_gap_s)?;
            Some((
                *c,
                Sample {
                    features: features::raw(&c.window),
                    angle: angle_of(pose, c.anchor),
                },
            ))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    #[test]
    fn truth_lines_interpolate_across_the_heading_wrap() {
        let text = "{\"type\":\"person\",\"t\":0.0,\"id\":\"ann\",\"x\":1,\"y\":1,\"moving\":true}\n\
                    {\"type\":\"tag\",\"t\":0.0,\"id\":\"9\",\"x\":1.0,\"y\":2.0,\"heading\":3.0}\n\
                    {\"type\":\"tag\",\"t\":0.1,\"id\":\"9\",\"x\":2.0,\"y\":2.0,\"heading\":-3.0}\n";
        let t = read_truth(text).unwrap();
        let track = &t[&DeviceId(9)];
        let p = track.at(0.05, 1.0).unwrap();
        assert!((p[0] - 1.5).abs() < 1e-12);
        // Halfway from 3.0 to −3.0 the short way is ±π, not 0.
        assert!((p[2].abs() - PI).abs() < 1e-9, "{}", p[2]);
        assert!(track.at(0.2, 1.0).is_none() && track.at(-0.1, 1.0).is_none());
        assert!(track.at(0.05, 0.01).is_none(), "a gap longer than allowed");
        assert!(read_truth("{\"type\":\"tag\",\"t\":0}\n").is_err());
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(2000))]
        /// Any text: an error naming the line, or tracks of finite, time-ordered poses.
        #[test]
        fn any_truth_text_is_read_or_refused(text in "(\\PC{0,80}\n){0,6}|\\{\"type\":\"tag\",\"t\":[-0-9.e]{1,6},\"id\":\"[0-9a]{1,5}\",\"x\":[-0-9.]{1,4},\"y\":1,\"heading\":[0-9.]{1,4}\\}\n") {
            if let Ok(tracks) = read_truth(&text) {
                for t in tracks.values() {
                    assert!(t.poses.windows(2).all(|w| w[0].0 <= w[1].0));
                    assert!(t.poses.iter().all(|(t, p)| t.is_finite() && p.iter().all(|v| v.is_finite())));
                }
            }
        }
    }

    #[test]
    fn the_angle_is_the_anchor_bearing_minus_the_heading() {
        // Facing +x at the origin, an anchor at (0, 1) is at +90°; facing +y, at 0°.
        assert!((angle_of([0.0, 0.0, 0.0], [0.0, 1.0]) - PI / 2.0).abs() < 1e-12);
        assert!(angle_of([0.0, 0.0, PI / 2.0], [0.0, 1.0]).abs() < 1e-12);
    }
}
