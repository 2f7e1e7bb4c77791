//! The site's tags in the fusion core: one [`TagTracker`] per configured tag, fed with the
//! tag's wheel odometry, its ranges to located anchors and — with an angle-of-arrival model —
//! the AOA distribution of every CIR window it received from a located anchor. A tag that
//! sends IMU samples also gets an [`ImuTagFilter`] (ranges + IMU + AOA, its biases
//! estimated); while the tag sends no odometry, its pose is that filter's once it has
//! started. Ranges that involve a tag never reach the network map (a tag moves; the map is of
//! fixed radios).
//!
//! A model is used only while it is trusted: from the start if its metadata's validation
//! score reaches [`TagsParams::min_accuracy`], and — when learning on the go
//! ([`crate::aoa::learn`]) — as long as it scores that on the most recent labelled windows.
//! For learning, each tag also runs a range + odometry filter whose settled estimates label
//! the windows (thesis P4 §6.3, eq. 4.27) — for a tag with an IMU and no odometry, a range +
//! IMU filter; the AOA-fed filters never label their own input.

use std::collections::BTreeMap;
use std::sync::Arc;

use cirrus_protocol::mesh::{CirWindow, Imu, Odometry, Range, TagPose};
use cirrus_protocol::DeviceId;
use rand::Rng;
use serde_json::{json, Value};

use crate::aoa::data::angle_of;
use crate::aoa::features;
use crate::aoa::learn::{Job, LearnParams, Learner, Outcome, Verdict};
use crate::aoa::model::AoaNet;
use crate::aoa::train::Sample;
use crate::imu_level::RawImu;
use crate::imu_tag_filter::{ImuFilterParams, ImuInput, ImuTagFilter};
use crate::range_model::{PairModel, RangeModel};
use crate::tag_tracker::{TagInput, TagParams, TagTracker};
use crate::thesis_tracker::Area;

/// Anchors whose antennas span less than this in height draw a warning where tags' heights are
/// estimated ([`Tags::flat_anchors`]), m: as `calibrate-range --estimate-height`'s.
pub const MIN_ANCHOR_HEIGHT_SPREAD_M: f64 = 0.5;

/// Tag parameters of the core.
#[derive(Debug, Clone, PartialEq)]
pub struct TagsParams {
    /// The tags (from the configuration): their ranges are kept out of the map.
    pub ids: Vec<DeviceId>,
    /// The tag filter.
    pub filter: TagParams,
    /// The filter of tags with an IMU.
    pub imu_filter: ImuFilterParams,
    /// Standard deviation used for a range whose message gives none, m.
    pub range_std_m: f64,
    /// A tag without input for this long is no longer reported, s.
    pub stale_s: f64,
    /// Height of the tags' antennas above the floor, m (a robot vacuum's: about 0.1); ranges
    /// are slant ranges to anchors at their mapped height.
    pub height_m: f64,
    /// Height of the anchors' antennas, m, where the map does not know it (a 2-D map puts every
    /// radio at z = 0); `None`: the map's z.
    pub anchor_height_m: Option<f64>,
    /// A model is used only while its share of AOA estimates within 15° reaches this: its
    /// metadata's validation share at first, its score on recent labelled windows when learning.
    pub min_accuracy: f64,
    /// Learning on the go; `None`: off.
    pub learn: Option<LearnParams>,
    /// The range model (thesis P1/P2): the ranges of the tags it was fitted on weigh by its
    /// pose-dependent mean and standard deviation instead of the geometric range and the
    /// message's std (tempered, once the filter knows its pose: [`TagParams`]); `None`: off.
    pub range_model: Option<Arc<RangeModel>>,
}

impl Default for TagsParams {
    fn default() -> Self {
        Self {
            ids: Vec::new(),
            filter: TagParams::default(),
            imu_filter: ImuFilterParams::default(),
            range_std_m: 0.1,
            stale_s: 5.0,
            height_m: 0.1,
            anchor_height_m: None,
            min_accuracy: 0.5,
            learn: None,
            range_model: None,
        }
    }
}

/// Counters of the tags' inputs.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TagCounts {
    /// AOA updates made.
    pub aoa: u64,
    /// Range updates made.
    pub ranges: u64,
    /// Odometry records applied.
    pub odometry: u64,
    /// IMU samples applied.
    pub imu: u64,
    /// AOA updates that moved an IMU filter's best hypothesis (of the `aoa` ones).
    pub imu_aoa: u64,
    /// Inputs dropped: no map yet, the anchor not located, no model in use and no learning,
    /// or bad values.
    pub dropped: u64,
}

struct TagState {
    filter: TagTracker,
    /// Range + odometry only, labelling windows for learning.
    label: Option<TagTracker>,
    /// Ranges + IMU (+ AOA), from the tag's first IMU sample on.
    imu: Option<ImuTagFilter>,
    /// Ranges + IMU only, labelling the windows of a tag without odometry when learning.
    imu_label: Option<ImuTagFilter>,
    first_input: f64,
    last_input: f64,
    last_odometry: Option<f64>,
}

/// Every tag of a site.
pub struct Tags {
    p: TagsParams,
    net: Option<Arc<AoaNet>>,
    /// Whether `net` is trusted now.
    in_use: bool,
    learner: Option<Learner>,
    /// The training handed out and not yet judged.
    job: Option<Arc<Job>>,
    area: Option<Area>,
    tags: BTreeMap<DeviceId, TagState>,
    counts: TagCounts,
}

impl std::fmt::Debug for Tags {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tags")
            .field("ids", &self.p.ids)
            .field("model", &self.net.is_some())
            .field("in_use", &self.in_use)
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

impl Tags {
    /// Tags of `p`, with the AOA model `net` if any (used if its metadata's validation share
    /// below 15° reaches `p.min_accuracy`).
    pub fn new(p: TagsParams, net: Option<Arc<AoaNet>>) -> Self {
        let in_use = net
            .as_ref()
            .is_some_and(|n| n.meta.training.validation_below_15deg >= p.min_accuracy);
        Self {
            learner: p.learn.clone().map(Learner::new),
            job: None,
            in_use,
            p,
            net,
            area: None,
            tags: BTreeMap::new(),
            counts: TagCounts::default(),
        }
    }

    /// Whether `d` is a tag.
    pub fn is_tag(&self, d: DeviceId) -> bool {
        self.p.ids.contains(&d)
    }

    /// Where the IMU filter estimates tags' heights (`estimate_height`) but the anchors of
    /// `map` (its devices that are not tags, three at least) span less than
    /// [`MIN_ANCHOR_HEIGHT_SPREAD_M`] in height: their lowest and highest antenna, m. The
    /// ranges then barely tell a tag's height, nor above from below (the daemon warns).
    pub fn flat_anchors(&self, map: &cirrus_protocol::mesh::DevicePositions) -> Option<(f64, f64)> {
        self.p.imu_filter.height?;
        let zs: Vec<f64> = map
            .devices
            .iter()
            .filter(|d| !self.is_tag(d.id))
            .map(|d| d.z)
            .collect();
        let lo = zs.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = zs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (zs.len() >= 3 && hi - lo < MIN_ANCHOR_HEIGHT_SPREAD_M).then_some((lo, hi))
    }

    /// The counters.
    pub fn counts(&self) -> TagCounts {
        self.counts
    }

    /// The model, if any, and whether it is in use.
    pub fn model(&self) -> Option<(&Arc<AoaNet>, bool)> {
        self.net.as_ref().map(|n| (n, self.in_use))
    }

    /// A training to run, if learning and one is due at `t`.
    pub fn poll(&mut self, t: f64, rng: &mut impl Rng) -> Option<Arc<Job>> {
        let job = Arc::new(self.learner.as_mut()?.poll(t, self.net.as_ref(), rng)?);
        self.job = Some(job.clone());
        Some(job)
    }

    /// What job `id` made, or why it made nothing. The new network replaces the model if it
    /// scored better on the job's held-out windows (and at least `min_accuracy`); the model
    /// stops being used if it scored below `min_accuracy` there. `None`: not the job awaited.
    pub fn trained(
        &mut self,
        id: u64,
        outcome: Result<Outcome, String>,
    ) -> Option<(Verdict, Option<Arc<AoaNet>>)> {
        self.job.take_if(|j| j.id == id)?;
        let learner = self.learner.as_mut()?;
        let scores = outcome.as_ref().map(|o| (o.candidate, o.current));
        let v = learner.judge(
            id,
            scores.map_err(Clone::clone),
            self.p.min_accuracy,
            self.in_use,
        )?;
        let accepted = match outcome {
            Ok(o) if v.accepted => {
                self.net = Some(o.net.0.clone());
                Some(o.net.0)
            }
            _ => None,
        };
        self.in_use = v.in_use;
        Some((v, accepted))
    }

    /// Where the filters start their particles (the first map's floor).
    pub fn set_area(&mut self, area: Area) {
        self.area.get_or_insert(area);
    }

    fn entry(&mut self, tag: DeviceId, t: f64, rng: &mut impl Rng) -> Option<&mut TagState> {
        let area = self.area?;
        if !self.is_tag(tag) {
            return None;
        }
        let filter = self.p.filter;
        let learning = self.learner.is_some();
        let s = self.tags.entry(tag).or_insert_with(|| TagState {
            filter: TagTracker::new(filter, area, rng),
            label: learning.then(|| TagTracker::new(label_filter(filter), area, rng)),
            imu: None,
            imu_label: None,
            first_input: t,
            last_input: t,
            last_odometry: None,
        });
        s.last_input = s.last_input.max(t);
        Some(s)
    }

    /// A range between `r.a` and `r.b`, one of them a tag; `anchor` locates the other (x, y, z).
    pub fn range(
        &mut self,
        r: &Range,
        anchor: impl Fn(DeviceId) -> Option<[f64; 3]>,
        rng: &mut impl Rng,
    ) {
        let (tag, other) = if self.is_tag(r.a) {
            (r.a, r.b)
        } else {
            (r.b, r.a)
        };
        let std = if r.std_m.is_finite() && r.std_m > 0.0 {
            f64::from(r.std_m)
        } else {
            self.p.range_std_m
        };
        let range = f64::from(r.range_m);
        let height = self.p.height_m;
        let anchor_height = self.p.anchor_height_m;
        let Some(pos) = anchor(other).filter(|_| range.is_finite() && range >= 0.0) else {
            self.counts.dropped += 1;
            return;
        };
        let anchor_pos = [pos[0], pos[1], anchor_height.unwrap_or(pos[2])];
        let model = self.p.range_model.clone();
        // A model describes the tags it was fitted on; another tag's ranges stay geometric.
        let pair = model
            .as_deref()
            .filter(|m| m.knows_tag(tag))
            .and_then(|m| PairModel::new(m, tag, other, anchor_pos, height));
        match self.entry(tag, r.t, rng) {
            Some(s) => {
                let input = TagInput::Range {
                    t: r.t,
                    anchor: [pos[0], pos[1]],
                    range_m: range,
                    std_m: std,
                    height_m: anchor_pos[2] - height,
                    model: pair
                        .as_ref()
                        .map(|p| p as &dyn crate::tag_tracker::RangeExpectation),
                };
                s.filter.update(input, rng);
                if let Some(l) = s.label.as_mut() {
                    l.update(input, rng);
                }
                if let Some(r) = ImuInput::of(input) {
                    for f in [s.imu.as_mut(), s.imu_label.as_mut()].into_iter().flatten() {
                        f.update(r);
                    }
                }
                self.counts.ranges += 1;
            }
            None => self.counts.dropped += 1,
        }
    }

    /// A CIR window the tag `w.rx` received from anchor `w.tx`: labelled for learning, and
    /// an AOA update with the model in use.
    pub fn cir(
        &mut self,
        w: &CirWindow,
        anchor: impl Fn(DeviceId) -> Option<[f64; 2]>,
        rng: &mut impl Rng,
    ) {
        let Some(pos) = anchor(w.tx) else {
            self.counts.dropped += 1;
            return;
        };
        if let (Some(learner), Some(s)) = (self.learner.as_mut(), self.tags.get(&w.rx)) {
            let lp = learner.params();
            let settled = w.t - s.first_input >= lp.settle_s;
            // A tag without odometry is labelled by its range + IMU filter, once started. The
            // estimate (a thousand particles' for the other) only for the windows kept.
            let imu = s.imu_label.as_ref().filter(|_| s.last_odometry.is_none());
            let ready = match imu {
                Some(f) => f.hypotheses() > 0,
                None => s.label.is_some(),
            };
            if settled && ready && learner.wants() {
                let e = match imu {
                    Some(f) => f.estimate(),
                    None => s.label.as_ref().map(TagTracker::estimate),
                };
                let lp = learner.params();
                if let Some(e) = e.filter(|e| {
                    e.pos_std_m < lp.max_pos_std_m && e.heading_std_rad < lp.max_heading_std_rad
                }) {
                    learner.keep(Sample {
                        features: features::raw(&w.samples),
                        angle: angle_of([e.x, e.y, e.heading], pos),
                    });
                }
            }
        }
        let Some(net) = self.net.clone().filter(|_| self.in_use) else {
            if self.learner.is_none() {
                self.counts.dropped += 1;
            }
            return;
        };
        let Ok(mut p) = net.predict(&[features::raw(&w.samples)]) else {
            self.counts.dropped += 1;
            return;
        };
        let dist = p.pop().unwrap_or_default();
        match self.entry(w.rx, w.t, rng) {
            Some(s) => {
                let input = TagInput::Aoa {
                    t: w.t,
                    anchor: pos,
                    dist: &dist,
                };
                s.filter.update(input, rng);
                if let (Some(f), Some(a)) = (s.imu.as_mut(), ImuInput::of(input)) {
                    let before = f.counts.aoa;
                    f.update(a);
                    self.counts.imu_aoa += f.counts.aoa - before;
                }
                self.counts.aoa += 1;
            }
            None => self.counts.dropped += 1,
        }
    }

    /// Wheel odometry of a tag.
    pub fn odometry(&mut self, o: &Odometry, rng: &mut impl Rng) {
        let (dp, dth, dt) = (
            f64::from(o.dp_m),
            f64::from(o.dtheta_rad),
            f64::from(o.dt_s),
        );
        if ![dp, dth, dt].iter().all(|v| v.is_finite()) {
            self.counts.dropped += 1;
            return;
        }
        match self.entry(o.device, o.t, rng) {
            Some(s) => {
                s.last_odometry = Some(o.t);
                let input = TagInput::Odometry {
                    t: o.t,
                    dp_m: dp,
                    dtheta_rad: dth,
                    dt_s: dt,
                };
                s.filter.update(input, rng);
                if let Some(l) = s.label.as_mut() {
                    l.update(input, rng);
                }
                self.counts.odometry += 1;
            }
            None => self.counts.dropped += 1,
        }
    }

    /// One IMU sample of a tag (three axes; the IMU filters level it).
    pub fn imu(&mut self, m: &Imu, rng: &mut impl Rng) {
        let step = RawImu::from(m);
        if !step.is_finite() {
            self.counts.dropped += 1;
            return;
        }
        let p = self.p.imu_filter;
        let learning = self.learner.is_some();
        match self.entry(m.device, m.t, rng) {
            Some(s) => {
                s.imu
                    .get_or_insert_with(|| ImuTagFilter::new(p))
                    .update(ImuInput::Raw(step));
                if learning {
                    s.imu_label
                        .get_or_insert_with(|| {
                            ImuTagFilter::new(ImuFilterParams {
                                use_aoa: false,
                                ..p
                            })
                        })
                        .update(ImuInput::Raw(step));
                }
                self.counts.imu += 1;
            }
            None => self.counts.dropped += 1,
        }
    }

    /// The pose of every tag heard from within `stale_s` of `t`, the filter it is from
    /// (`"particles"` or `"imu"`) and, where that filter estimates it (`estimate_height`),
    /// the antenna's height above the floor.
    fn poses_from(&self, t: f64) -> Vec<(TagPose, &'static str, Option<f64>)> {
        self.tags
            .iter()
            .filter(|(_, s)| t - s.last_input <= self.p.stale_s)
            .map(|(id, s)| {
                let imu = s
                    .imu
                    .as_ref()
                    .filter(|_| s.last_odometry.is_none())
                    .and_then(|f| Some((f.estimate()?, f.covariance()?)));
                let (e, cov, from) = match imu {
                    Some((e, cov)) => (e, cov, "imu"),
                    None => (s.filter.estimate(), s.filter.covariance(), "particles"),
                };
                (
                    TagPose {
                        tag: *id,
                        t,
                        x: e.x,
                        y: e.y,
                        heading_rad: e.heading,
                        cov,
                    },
                    from,
                    e.raised_m.map(|r| self.p.height_m + r),
                )
            })
            .collect()
    }

    /// The pose of every tag heard from within `stale_s` of `t`.
    pub fn poses(&self, t: f64) -> Vec<TagPose> {
        self.poses_from(t).into_iter().map(|(p, ..)| p).collect()
    }

    /// `state/tags`: every tag's pose, and whether a model is loaded.
    pub fn state(&self, t: f64, site: &str) -> Value {
        let tags: Vec<Value> = self
            .poses_from(t)
            .iter()
            .map(|(p, from, z)| {
                let mut v = json!({"id": p.tag.0, "t": p.t, "x": p.x, "y": p.y, "heading": p.heading_rad, "cov": p.cov, "filter": from});
                if let Some(z) = z {
                    v["z"] = json!(z);
                }
                v
            })
            .collect();
        let c = self.counts;
        let model = self.net.as_ref().map(|n| {
            let t = &n.meta.training;
            json!({"antenna": n.meta.antenna, "labels": t.labels, "samples": t.samples,
                   "validation_below_15deg": t.validation_below_15deg, "in_use": self.in_use})
        });
        json!({"v": 1, "site": site, "model": model,
               "learning": self.learner.as_ref().map(Learner::status_json),
               "tags": tags,
               "updates": {"aoa": c.aoa, "imu_aoa": c.imu_aoa, "ranges": c.ranges, "odometry": c.odometry, "imu": c.imu, "dropped": c.dropped}})
    }
}

/// The labelling filter of the tags' filter `f`: odometry process, ranges only.
fn label_filter(f: TagParams) -> TagParams {
    TagParams {
        process: crate::tag_tracker::Process::Odometry,
        use_aoa: false,
        use_range: true,
        ..f
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    const ANCHORS: [(u16, [f64; 3]); 4] = [
        (1, [0.0, 0.0, 0.0]),
        (2, [4.0, 0.0, 0.0]),
        (3, [4.0, 4.0, 0.0]),
        (4, [0.0, 4.0, 0.0]),
    ];

    /// Tag 9 walking along +x at 0.5 m/s from (1, 2) for `seconds`: IMU samples at 200 Hz
    /// (level, facing +x, at rest but for a bias), a range to each anchor every 40 ms, and
    /// with `odometry` wheel odometry every 15 ms too. The tags and the tag's true position.
    fn walk(seconds: f64, odometry: bool) -> (Tags, [f64; 2]) {
        walk_with(
            seconds,
            odometry,
            TagsParams {
                ids: vec![DeviceId(9)],
                height_m: 0.0,
                ..TagsParams::default()
            },
        )
    }

    /// [`walk`] with the tags' parameters `p`.
    #[allow(clippy::cast_possible_truncation)] // the mesh's f32 fields
    fn walk_with(seconds: f64, odometry: bool, p: TagsParams) -> (Tags, [f64; 2]) {
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let mut tags = Tags::new(p, None);
        tags.set_area(Area {
            min: [-0.5, -0.5],
            max: [4.5, 4.5],
        });
        let anchor = |d: DeviceId| ANCHORS.iter().find(|a| a.0 == d.0).map(|a| a.1);
        let mut pos = [1.0, 2.0];
        for i in 0..(seconds * 200.0) as u32 {
            let t = f64::from(i) / 200.0;
            pos = [1.0 + 0.5 * t, 2.0];
            tags.imu(
                &Imu {
                    t,
                    device: DeviceId(9),
                    acc: [0.03, -0.02, 9.81],
                    gyr: [0.0, 0.0, 0.004],
                },
                &mut rng,
            );
            if odometry && i % 3 == 0 {
                tags.odometry(
                    &Odometry {
                        t,
                        device: DeviceId(9),
                        dp_m: (0.5 * 0.015) as f32,
                        dtheta_rad: 0.0,
                        dt_s: 0.015,
                    },
                    &mut rng,
                );
            }
            if i % 8 == 0 {
                for &(d, a) in &ANCHORS {
                    tags.range(
                        &Range {
                            t,
                            a: DeviceId(d),
                            b: DeviceId(9),
                            range_m: (pos[0] - a[0]).hypot(pos[1] - a[1]) as f32,
                            std_m: 0.05,
                        },
                        anchor,
                        &mut rng,
                    );
                }
            }
        }
        (tags, pos)
    }

    #[test]
    fn a_tag_with_an_imu_and_no_odometry_is_placed_by_the_imu_filter() {
        let (tags, pos) = walk(6.0, false);
        let c = tags.counts();
        assert_eq!(c.imu, 1200);
        assert_eq!(c.dropped, 0);
        let s = tags.state(6.0, "home");
        assert_eq!(s["tags"][0]["filter"], "imu", "{s}");
        assert_eq!(s["updates"]["imu"], 1200, "{s}");
        // The height is reported only where the filter estimates it (about `height_m`). The
        // walk's ranges are horizontal distances to anchors on the floor: the antenna is on
        // the floor too, not at the 0.5 m the filter starts from.
        assert!(s["tags"][0].get("z").is_none(), "{s}");
        let estimating = TagsParams {
            ids: vec![DeviceId(9)],
            height_m: 0.5,
            imu_filter: ImuFilterParams {
                height: Some(crate::imu_tag_filter::ImuHeightParams::default()),
                ..ImuFilterParams::default()
            },
            ..TagsParams::default()
        };
        let s = walk_with(6.0, false, estimating).0.state(6.0, "home");
        let z = s["tags"][0]["z"].as_f64().expect("a height");
        assert!(z.abs() < 0.15, "{s}");
        let p = &tags.poses(6.0)[0];
        assert!(
            (p.x - pos[0]).hypot(p.y - pos[1]) < 0.05,
            "{p:?} vs {pos:?}"
        );
        // The IMU filter's covariance: symmetric, its position part small once started.
        assert!((p.cov[0][1] - p.cov[1][0]).abs() < 1e-12);
        assert!(p.cov[0][0] > 0.0 && p.cov[0][0] < 0.01, "{:?}", p.cov);
        // A bad sample is dropped and counted.
        let mut tags = tags;
        tags.imu(
            &Imu {
                t: 6.0,
                device: DeviceId(9),
                acc: [f32::NAN, 0.0, 9.81],
                gyr: [0.0; 3],
            },
            &mut Pcg64Mcg::seed_from_u64(1),
        );
        assert_eq!(tags.counts().dropped, 1);
    }

    #[test]
    fn anchors_at_one_height_are_named_where_heights_are_estimated() {
        use cirrus_protocol::mesh::{DevicePosition, DevicePositions};
        let map = |zs: [f64; 4]| DevicePositions {
            t: 0.0,
            devices: (1..=4u16)
                .zip(zs)
                .map(|(id, z)| DevicePosition {
                    id: DeviceId(id),
                    x: f64::from(id),
                    y: 0.0,
                    z,
                    std_m: 0.01,
                })
                .collect(),
        };
        let estimating = |ids: Vec<DeviceId>| {
            Tags::new(
                TagsParams {
                    ids,
                    imu_filter: ImuFilterParams {
                        height: Some(crate::imu_tag_filter::ImuHeightParams::default()),
                        ..ImuFilterParams::default()
                    },
                    ..TagsParams::default()
                },
                None,
            )
        };
        let tags = estimating(vec![DeviceId(9)]);
        assert_eq!(
            tags.flat_anchors(&map([0.9, 0.9, 1.2, 0.9])),
            Some((0.9, 1.2))
        );
        assert_eq!(tags.flat_anchors(&map([0.3, 2.2, 0.3, 2.2])), None);
        // A tag among the devices is no anchor: device 4 at 2.2 m is the tag here, so the
        // three anchors lie within 0.3 m.
        let tag_in_map = estimating(vec![DeviceId(4)]);
        assert_eq!(
            tag_in_map.flat_anchors(&map([0.9, 1.0, 1.2, 2.2])),
            Some((0.9, 1.2))
        );
        // Fewer than three anchors (devices 1 and 2 beside tag 3), or heights held: nothing
        // to say.
        let mut three = map([0.9, 0.9, 0.9, 0.9]);
        three.devices.truncate(3);
        assert_eq!(estimating(vec![DeviceId(3)]).flat_anchors(&three), None);
        assert_eq!(tags.flat_anchors(&three), Some((0.9, 0.9)));
        let holding = Tags::new(TagsParams::default(), None);
        assert_eq!(holding.flat_anchors(&map([0.9, 0.9, 0.9, 0.9])), None);
    }

    #[test]
    fn a_tag_with_odometry_stays_with_the_particle_filter() {
        let (tags, pos) = walk(6.0, true);
        let s = tags.state(6.0, "home");
        assert_eq!(s["tags"][0]["filter"], "particles", "{s}");
        let p = &tags.poses(6.0)[0];
        assert!(
            (p.x - pos[0]).hypot(p.y - pos[1]) < 0.15,
            "{p:?} vs {pos:?}"
        );
    }
}
