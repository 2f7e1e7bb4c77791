//! The site's tags in the fusion core: one [`TagTracker`] per configured tag, fed with the
//! tag's wheel odometry, its ranges to located anchors and — with an angle-of-arrival model —
//! the AOA distribution of every CIR window it received from a located anchor. Ranges that
//! involve a tag never reach the network map (a tag moves; the map is of fixed radios).

use std::collections::BTreeMap;
use std::sync::Arc;

use cirrus_protocol::mesh::{CirWindow, Odometry, Range, TagPose};
use cirrus_protocol::DeviceId;
use rand::Rng;
use serde_json::{json, Value};

use crate::aoa::features;
use crate::aoa::model::AoaNet;
use crate::tag_tracker::{TagInput, TagParams, TagTracker};
use crate::thesis_tracker::Area;

/// Tag parameters of the core.
#[derive(Debug, Clone, PartialEq)]
pub struct TagsParams {
    /// The tags (from the configuration): their ranges are kept out of the map.
    pub ids: Vec<DeviceId>,
    /// The tag filter.
    pub filter: TagParams,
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
}

impl Default for TagsParams {
    fn default() -> Self {
        Self {
            ids: Vec::new(),
            filter: TagParams::default(),
            range_std_m: 0.1,
            stale_s: 5.0,
            height_m: 0.1,
            anchor_height_m: None,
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
    /// Inputs dropped: no map yet, the anchor not located, no model, or bad values.
    pub dropped: u64,
}

struct TagState {
    filter: TagTracker,
    last_input: f64,
    last_odometry: Option<f64>,
}

/// Every tag of a site.
pub struct Tags {
    p: TagsParams,
    net: Option<Arc<AoaNet>>,
    area: Option<Area>,
    tags: BTreeMap<DeviceId, TagState>,
    counts: TagCounts,
}

impl std::fmt::Debug for Tags {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tags")
            .field("ids", &self.p.ids)
            .field("model", &self.net.is_some())
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

impl Tags {
    /// Tags of `p`, with the AOA model `net` if any.
    pub fn new(p: TagsParams, net: Option<Arc<AoaNet>>) -> Self {
        Self {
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

    /// The counters.
    pub fn counts(&self) -> TagCounts {
        self.counts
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
        let s = self.tags.entry(tag).or_insert_with(|| TagState {
            filter: TagTracker::new(filter, area, rng),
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
        match self.entry(tag, r.t, rng) {
            Some(s) => {
                s.filter.update(
                    TagInput::Range {
                        t: r.t,
                        anchor: [pos[0], pos[1]],
                        range_m: range,
                        std_m: std,
                        height_m: anchor_height.unwrap_or(pos[2]) - height,
                    },
                    rng,
                );
                self.counts.ranges += 1;
            }
            None => self.counts.dropped += 1,
        }
    }

    /// A CIR window the tag `w.rx` received from anchor `w.tx`.
    pub fn cir(
        &mut self,
        w: &CirWindow,
        anchor: impl Fn(DeviceId) -> Option<[f64; 2]>,
        rng: &mut impl Rng,
    ) {
        let (Some(net), Some(pos)) = (self.net.clone(), anchor(w.tx)) else {
            self.counts.dropped += 1;
            return;
        };
        let Ok(mut p) = net.predict(&[features::raw(&w.samples)]) else {
            self.counts.dropped += 1;
            return;
        };
        let dist = p.pop().unwrap_or_default();
        match self.entry(w.rx, w.t, rng) {
            Some(s) => {
                s.filter.update(
                    TagInput::Aoa {
                        t: w.t,
                        anchor: pos,
                        dist: &dist,
                    },
                    rng,
                );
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
                s.filter.update(
                    TagInput::Odometry {
                        t: o.t,
                        dp_m: dp,
                        dtheta_rad: dth,
                        dt_s: dt,
                    },
                    rng,
                );
                self.counts.odometry += 1;
            }
            None => self.counts.dropped += 1,
        }
    }

    /// The pose of every tag heard from within `stale_s` of `t`.
    pub fn poses(&self, t: f64) -> Vec<TagPose> {
        self.tags
            .iter()
            .filter(|(_, s)| t - s.last_input <= self.p.stale_s)
            .map(|(id, s)| {
                let e = s.filter.estimate();
                TagPose {
                    tag: *id,
                    t,
                    x: e.x,
                    y: e.y,
                    heading_rad: e.heading,
                    cov: s.filter.covariance(),
                }
            })
            .collect()
    }

    /// `state/tags`: every tag's pose, and whether a model is loaded.
    pub fn state(&self, t: f64, site: &str) -> Value {
        let tags: Vec<Value> = self
            .poses(t)
            .iter()
            .map(|p| json!({"id": p.tag.0, "t": p.t, "x": p.x, "y": p.y, "heading": p.heading_rad, "cov": p.cov}))
            .collect();
        let c = self.counts;
        json!({"v": 1, "site": site, "model": self.net.as_ref().map(|n| n.meta.antenna.clone()),
               "tags": tags,
               "updates": {"aoa": c.aoa, "ranges": c.ranges, "odometry": c.odometry, "dropped": c.dropped}})
    }
}
