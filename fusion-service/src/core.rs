//! The fusion core: one site's measurements in, the network map, tracks and presence out.
//!
//! A plain state machine. The zenoh shell, the offline evaluator and the tests feed it the same
//! [`Input`]s and get the same [`Output`]s; the random generator is passed in at construction
//! and time comes only from the inputs: the core's clock is the latest measurement time seen,
//! moved on by [`Input::Tick`] when the mesh falls silent.
//!
//! - **Ranges** go to the [`NetworkMap`]; it is solved every `map_period_s` when new ranges came,
//!   and a [`DevicePositions`] goes out when the device set changes or a device moved more than
//!   `map_move_m`.
//! - **Target paths** of channels whose two devices are located go to the tracker (default or
//!   thesis mode); before the first map they are counted and dropped.
//! - Every `track_period_s` each live track goes out ([`Output::Track`]), and the present ones
//!   feed [`Presence`]; zone changes go out at once, every zone again every
//!   `presence_period_s`.
//! - Each track's reports also feed its **trail** ([`crate::trail`]): the same path smoothed
//!   with the next `lag_s` of reports, out ([`Output::Trail`]) that much later.
//! - **Node status and liveliness** update the node table that `state/nodes` answers with.

use std::collections::BTreeMap;
use std::sync::Arc;

use cirrus_protocol::mesh::{
    self, CirWindow, DevicePosition, DevicePositions, Imu, NodeStatus, Occupancy, Odometry,
    TagPose, TargetPath, Track,
};
use cirrus_protocol::{DeviceId, Name};
use rand::Rng;
use serde_json::{json, Value};

pub use crate::aoa::learn::SharedNet;
use crate::aoa::learn::{Job, Outcome, Verdict};
use crate::aoa::model::AoaNet;
use crate::map::{MapParams, NetworkMap, Solution};
use crate::presence::{Person, Presence, Zone};
use crate::tags::{Tags, TagsParams};
use crate::thesis_tracker::{Area, Observation, ThesisParams, ThesisTracker};
use crate::tracker::{Floor, Tracker, TrackerParams};
use crate::trail::{TrailOutput, TrailParams, Trails};

/// Which person tracker runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// The multi-person tracker of [`crate::tracker`].
    Default,
    /// Thesis P5 §5.2 exactly: one person, always reported.
    Thesis,
}

/// Parameters of the core; `Default` is what the service uses.
#[derive(Debug, Clone, PartialEq)]
pub struct CoreParams {
    /// The site.
    pub site: Name,
    /// Self-localization.
    pub map: MapParams,
    /// Solve the map at most this often, s.
    pub map_period_s: f64,
    /// Publish a new map when a device moved more than this, m.
    pub map_move_m: f64,
    /// The tracker.
    pub mode: Mode,
    /// Default-mode tracker parameters.
    pub tracker: TrackerParams,
    /// Thesis-mode tracker parameters.
    pub thesis: ThesisParams,
    /// The floor the tracker searches; `None`: the devices' bounding box plus `margin_m`.
    pub floor: Option<Floor>,
    /// Margin around the devices when no area is given, m.
    pub margin_m: f64,
    /// Zones (rooms).
    pub zones: Vec<Zone>,
    /// A zone stays occupied this long after its last person left, s.
    pub hold_s: f64,
    /// Tracks are reported this often, s.
    pub track_period_s: f64,
    /// Tracks' trails (the smoothed path, a little late).
    pub trail: TrailParams,
    /// Every zone is reported this often, s.
    pub presence_period_s: f64,
    /// A measurement this far ahead of the site clock, or behind it, is dropped unless other
    /// devices step with it, s.
    pub max_clock_step_s: f64,
    /// The tags.
    pub tags: TagsParams,
}

impl CoreParams {
    /// Defaults for `site`.
    pub fn new(site: Name) -> Self {
        Self {
            site,
            map: MapParams::default(),
            map_period_s: 1.0,
            map_move_m: 0.01,
            mode: Mode::Default,
            tracker: TrackerParams::default(),
            thesis: ThesisParams::default(),
            floor: None,
            margin_m: 0.5,
            zones: Vec::new(),
            hold_s: 60.0,
            track_period_s: 0.1,
            trail: TrailParams::default(),
            presence_period_s: 10.0,
            max_clock_step_s: 5.0,
            tags: TagsParams::default(),
        }
    }
}

/// What the core is fed.
#[derive(Debug, Clone, PartialEq)]
pub enum Input {
    /// A target path from an edge node.
    TargetPath(TargetPath),
    /// A range between two devices.
    Range(mesh::Range),
    /// A node's status report.
    Status(NodeStatus),
    /// A node's liveliness token appeared (`true`) or vanished.
    Alive {
        /// The device.
        device: DeviceId,
        /// Whether it is online.
        alive: bool,
    },
    /// A CIR window a tag received (angle of arrival).
    CirWindow(CirWindow),
    /// Wheel odometry of a tag.
    Odometry(Odometry),
    /// An IMU sample of a tag.
    Imu(Imu),
    /// What [`Output::AoaTraining`] job `job` made, or why it made nothing.
    AoaTrained {
        /// The job's id.
        job: u64,
        /// The new network and the scores.
        outcome: Result<Outcome, String>,
    },
    /// Time passes without measurements (the shell's estimate of the site clock now).
    Tick(f64),
}

/// What the core reports.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// The network map changed.
    Devices(DevicePositions),
    /// A live track, every `track_period_s`; `present` says whether its evidence is current.
    Track {
        /// The estimate.
        track: Track,
        /// Whether a person is there now (the last report of a track that died says `false`).
        present: bool,
    },
    /// A track died; its key should be deleted.
    TrackEnded {
        /// The track.
        id: u32,
        /// When.
        t: f64,
    },
    /// A point of a track's trail: the track at `track.t`, smoothed with the reports of the
    /// next `lag_s` (so it goes out that much later).
    Trail {
        /// The estimate.
        track: Track,
        /// Whether the track was present at `track.t`.
        present: bool,
    },
    /// A track's trail is complete (after its track ended); its key should be deleted.
    TrailEnded {
        /// The track.
        id: u32,
        /// The time of its last point.
        t: f64,
    },
    /// A zone's occupancy changed, or its periodic report.
    Presence(Occupancy),
    /// A tag's pose, every `track_period_s` while the tag is heard from.
    TagPose(TagPose),
    /// Learning on the go: train a network on this (the shell does, off the core's thread,
    /// and feeds it back as [`Input::AoaTrained`]).
    AoaTraining(Arc<Job>),
    /// What came of a training; `accepted` is the new model, now in use (the shell saves it).
    AoaModel {
        /// The verdict.
        verdict: Verdict,
        /// The accepted network.
        accepted: Option<SharedNet>,
    },
}

impl From<TrailOutput> for Output {
    fn from(o: TrailOutput) -> Self {
        match o {
            TrailOutput::Point { track, present } => Output::Trail { track, present },
            TrailOutput::Ended { id, t } => Output::TrailEnded { id, t },
        }
    }
}

/// Counters of what the core received and dropped.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CoreCounts {
    /// Target paths given to the tracker.
    pub target_paths: u64,
    /// Target paths dropped: no map yet, or a device the map does not have.
    pub unlocated: u64,
    /// Target paths dropped: older than the tracker's clock.
    pub late: u64,
    /// Target paths dropped: not finite or absurd.
    pub invalid: u64,
    /// Ranges given to the map.
    pub ranges: u64,
    /// Map solutions computed.
    pub solves: u64,
    /// Measurements dropped: their device's clock is ahead of the site's by more than
    /// `max_clock_step_s`.
    pub ahead: u64,
    /// ... behind it.
    pub behind: u64,
    /// Steps of the site clock that devices agreed on.
    pub clock_steps: u64,
    /// Target paths and ranges dropped: the same message again (same channel, time and value).
    pub duplicate: u64,
    /// Target paths that are a later leading edge of their CIR (the edge filter's
    /// `multi_target`): the default tracker takes them as such (they count in `target_paths`
    /// too), the thesis tracker does not take them (P5 has one target path per CIR).
    pub later_edges: u64,
}

/// A channel's last four target paths as (time, delay) bits, and where the next goes.
type Recent = ([(u64, u32); 4], usize);

/// A target path against its channel's recent ones ([`Core::remember_tp`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Edge {
    /// The same message again.
    Repeat,
    /// The first leading edge of a CIR.
    First,
    /// A later leading edge of the CIR of the channel's last target path.
    Later,
}

/// One node as `state/nodes` reports it.
#[derive(Debug, Clone, PartialEq, Default)]
struct NodeInfo {
    online: bool,
    last_seen: Option<f64>,
    status: Option<NodeStatus>,
    target_paths: u64,
    ranges: u64,
}

enum People {
    Default(Box<Tracker>),
    Thesis(
        ThesisTracker,
        Option<(f64, crate::thesis_tracker::Estimate)>,
    ),
}

/// The fusion core of one site.
pub struct Core<R: Rng> {
    p: CoreParams,
    rng: R,
    map: NetworkMap,
    solution: Option<Solution>,
    /// The latest time of each device whose clock disagrees with the site's.
    off_clock: BTreeMap<DeviceId, f64>,
    /// Per channel (tx, rx), the last few target paths' (time, delay) bits, and per measuring
    /// pair the last range's: what a repeated message would repeat, and which target path is a
    /// later leading edge of its CIR.
    recent_tps: BTreeMap<(DeviceId, DeviceId), Recent>,
    recent_ranges: BTreeMap<(DeviceId, DeviceId), (u64, u32)>,
    /// Whether `solution` came from an earlier run and no solve replaced it yet.
    restored: bool,
    published: Option<DevicePositions>,
    new_ranges: bool,
    next_solve: f64,
    people: Option<People>,
    presence: Presence,
    nodes: BTreeMap<DeviceId, NodeInfo>,
    now: f64,
    next_track: f64,
    next_presence: f64,
    last_tracks: Vec<(Track, bool)>,
    trails: Trails,
    counts: CoreCounts,
    /// The latest target path per channel (tx, rx): its time and delay, ns (first edge).
    latest_paths: BTreeMap<(DeviceId, DeviceId), (f64, f64)>,
    tags: Tags,
}

impl<R: Rng> std::fmt::Debug for Core<R> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Core")
            .field("site", &self.p.site)
            .field("now", &self.now)
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

/// Target paths beyond this delay are not a person in a home, ns.
const MAX_DELAY_NS: f64 = 200.0;

impl<R: Rng> Core<R> {
    /// A core with nothing known yet; `rng` drives the particle filters.
    pub fn new(p: CoreParams, rng: R) -> Self {
        Self::with_aoa(p, rng, None)
    }

    /// A core whose tags use the angle-of-arrival model `aoa`.
    pub fn with_aoa(p: CoreParams, rng: R, aoa: Option<std::sync::Arc<AoaNet>>) -> Self {
        Self {
            tags: Tags::new(p.tags.clone(), aoa),
            map: NetworkMap::new(p.map.clone()),
            presence: Presence::new(p.zones.clone(), p.hold_s, 0.0),
            trails: Trails::new(p.trail),
            p,
            rng,
            solution: None,
            off_clock: BTreeMap::new(),
            recent_tps: BTreeMap::new(),
            recent_ranges: BTreeMap::new(),
            restored: false,
            published: None,
            new_ranges: false,
            next_solve: f64::NEG_INFINITY,
            people: None,
            nodes: BTreeMap::new(),
            now: f64::NEG_INFINITY,
            next_track: f64::NEG_INFINITY,
            next_presence: f64::NEG_INFINITY,
            last_tracks: Vec::new(),
            counts: CoreCounts::default(),
            latest_paths: BTreeMap::new(),
        }
    }

    /// The parameters.
    pub fn params(&self) -> &CoreParams {
        &self.p
    }

    /// What was received and dropped.
    pub fn counts(&self) -> CoreCounts {
        self.counts
    }

    /// What the tags received and dropped.
    pub fn tag_counts(&self) -> crate::tags::TagCounts {
        self.tags.counts()
    }

    /// Where tags' heights are estimated, the lowest and highest antenna of `map`'s anchors
    /// when they span too little height to tell it ([`Tags::flat_anchors`]).
    pub fn flat_anchors(&self, map: &cirrus_protocol::mesh::DevicePositions) -> Option<(f64, f64)> {
        self.tags.flat_anchors(map)
    }

    /// The tags' AOA model, if any, and whether it is in use.
    pub fn tag_model(&self) -> Option<(&AoaNet, bool)> {
        self.tags.model().map(|(n, used)| (n.as_ref(), used))
    }

    /// The core's clock: the latest time seen, s.
    pub fn now(&self) -> f64 {
        self.now
    }

    /// The latest map solution.
    pub fn solution(&self) -> Option<&Solution> {
        self.solution.as_ref()
    }

    /// The default tracker's delay offset estimate, ns (`None` in thesis mode or before a map).
    pub fn offset_ns(&self) -> Option<f64> {
        match &self.people {
            Some(People::Default(t)) => Some(t.offset_ns()),
            _ => None,
        }
    }

    /// Feed one input; what it caused is appended to `out`.
    pub fn update(&mut self, input: Input, out: &mut Vec<Output>) {
        match input {
            Input::TargetPath(tp) if !self.admit(tp.rx, tp.t, out) => {}
            Input::Range(r) if !self.admit(r.a, r.t, out) => {}
            Input::CirWindow(w) if !self.admit(w.rx, w.t, out) => {}
            Input::Odometry(o) if !self.admit(o.device, o.t, out) => {}
            Input::Imu(m) if !self.admit(m.device, m.t, out) => {}
            Input::TargetPath(tp) => match self.remember_tp(&tp) {
                Edge::Repeat => self.counts.duplicate += 1,
                edge => {
                    self.seen(tp.rx, tp.t, |n| n.target_paths += 1);
                    self.target_path(&tp, edge == Edge::Later, out);
                }
            },
            Input::Range(r) if self.repeated_range(&r) => self.counts.duplicate += 1,
            Input::Range(r) if self.tags.is_tag(r.a) || self.tags.is_tag(r.b) => {
                self.seen(r.a, r.t, |n| n.ranges += 1);
                let sol = self.solution.as_ref();
                let anchor = |d: DeviceId| {
                    sol.and_then(|s| s.positions.get(&d))
                        .map(|p| [p.x, p.y, p.z])
                };
                self.tags.range(&r, anchor, &mut self.rng);
                self.clock(r.t, out);
            }
            Input::CirWindow(w) => {
                self.seen(w.rx, w.t, |_| {});
                let sol = self.solution.as_ref();
                let anchor =
                    |d: DeviceId| sol.and_then(|s| s.positions.get(&d)).map(|p| [p.x, p.y]);
                if self.tags.is_tag(w.rx) {
                    self.tags.cir(&w, anchor, &mut self.rng);
                }
                self.clock(w.t, out);
            }
            Input::Odometry(o) => {
                self.seen(o.device, o.t, |_| {});
                self.tags.odometry(&o, &mut self.rng);
                self.clock(o.t, out);
            }
            Input::Imu(m) => {
                self.seen(m.device, m.t, |_| {});
                self.tags.imu(&m, &mut self.rng);
                self.clock(m.t, out);
            }
            Input::AoaTrained { job, outcome } => {
                if let Some((verdict, accepted)) = self.tags.trained(job, outcome) {
                    out.push(Output::AoaModel {
                        verdict,
                        accepted: accepted.map(SharedNet),
                    });
                }
            }
            Input::Range(r) => {
                self.seen(r.a, r.t, |n| n.ranges += 1);
                if r.range_m.is_finite() && r.range_m > 0.0 && r.range_m < 1000.0 {
                    self.map.add_range(r.a, r.b, f64::from(r.range_m));
                    self.counts.ranges += 1;
                    self.new_ranges = true;
                }
                self.clock(r.t, out);
            }
            Input::Status(s) => {
                let d = s.device;
                let n = self.nodes.entry(d).or_default();
                n.status = Some(s);
                n.online = true;
                if self.now.is_finite() {
                    n.last_seen = Some(n.last_seen.map_or(self.now, |l| l.max(self.now)));
                }
            }
            Input::Alive { device, alive } => {
                let n = self.nodes.entry(device).or_default();
                n.online = alive;
            }
            Input::Tick(t) => self.clock(t, out),
        }
    }

    fn seen(&mut self, device: DeviceId, t: f64, f: impl FnOnce(&mut NodeInfo)) {
        let n = self.nodes.entry(device).or_default();
        if t.is_finite() {
            n.last_seen = Some(n.last_seen.map_or(t, |l| l.max(t)));
        }
        n.online = true;
        f(n);
    }

    fn position(&self, d: DeviceId) -> Option<[f64; 2]> {
        self.solution
            .as_ref()
            .and_then(|s| s.positions.get(&d))
            .map(|p| [p.x, p.y])
    }

    /// A target path that is not a repeat; `later_edge`: a later leading edge of its CIR
    /// ([`Core::remember_tp`]).
    fn target_path(&mut self, tp: &TargetPath, later_edge: bool, out: &mut Vec<Output>) {
        let delay = f64::from(tp.delay_ns);
        if later_edge {
            self.counts.later_edges += 1;
        }
        if !tp.t.is_finite() || !delay.is_finite() || !(0.0..MAX_DELAY_NS).contains(&delay) {
            self.counts.invalid += 1;
            return;
        }
        self.clock(tp.t, out);
        let (Some(tx), Some(rx)) = (self.position(tp.tx), self.position(tp.rx)) else {
            self.counts.unlocated += 1;
            return;
        };
        // For display: the first edge of each CIR.
        if !later_edge {
            let latest = self
                .latest_paths
                .entry((tp.tx, tp.rx))
                .or_insert((tp.t, delay));
            if tp.t > latest.0 {
                *latest = (tp.t, delay);
            }
        }
        let o = Observation {
            t: tp.t,
            channel: (tp.tx, tp.rx),
            tx,
            rx,
            delay_ns: delay,
        };
        match self.people.as_mut() {
            Some(People::Default(t)) => {
                let (a, dead) = if later_edge {
                    t.update_later(&o, &mut self.rng)
                } else {
                    t.update(&o, &mut self.rng)
                };
                if a == crate::tracker::Assignment::Late {
                    self.counts.late += 1;
                } else {
                    self.counts.target_paths += 1;
                }
                for id in dead {
                    out.push(Output::TrackEnded { id, t: tp.t });
                }
            }
            Some(People::Thesis(_, _)) if later_edge => {}
            Some(People::Thesis(t, last)) => {
                *last = Some((tp.t, t.update(&o, &mut self.rng)));
                self.counts.target_paths += 1;
            }
            _ => self.counts.unlocated += 1,
        }
    }

    /// Move the clock to `t` and do what is due.
    fn clock(&mut self, t: f64, out: &mut Vec<Output>) {
        if !t.is_finite() || t <= self.now {
            return;
        }
        self.now = t;
        if self.new_ranges && t >= self.next_solve {
            self.next_solve = t + self.p.map_period_s;
            self.new_ranges = false;
            self.solve(t, out);
        }
        if let Some(People::Default(tr)) = self.people.as_mut() {
            for id in tr.advance(t, &mut self.rng) {
                out.push(Output::TrackEnded { id, t });
            }
        }
        if t >= self.next_track {
            self.next_track = if self.next_track.is_finite() {
                (self.next_track + self.p.track_period_s).max(t)
            } else {
                t + self.p.track_period_s
            };
            self.report_tracks(t, out);
            out.extend(self.tags.poses(t).into_iter().map(Output::TagPose));
            if let Some(job) = self.tags.poll(t, &mut self.rng) {
                out.push(Output::AoaTraining(job));
            }
        }
        if t >= self.next_presence {
            self.next_presence = t + self.p.presence_period_s;
            out.extend(self.presence.snapshot().into_iter().map(Output::Presence));
        }
    }

    fn solve(&mut self, t: f64, out: &mut Vec<Output>) {
        let Ok(s) = self.map.solve() else {
            return;
        };
        self.counts.solves += 1;
        self.restored = false;
        self.adopt(s, t, out);
    }

    /// Take the map of an earlier run (the daemon's map file) as the current one: published at
    /// once, and the trackers start with it; the next solution of the ranges replaces it.
    pub fn restore_map(&mut self, s: Solution, t: f64, out: &mut Vec<Output>) {
        if self.solution.is_some() {
            return;
        }
        self.restored = true;
        self.adopt(s, t, out);
    }

    /// Whether the current map is a restored one that no solution has replaced yet.
    pub fn map_restored(&self) -> bool {
        self.restored
    }

    /// Make `s` the current map: publish it if it moved, start the trackers with the first.
    fn adopt(&mut self, s: Solution, t: f64, out: &mut Vec<Output>) {
        let msg = DevicePositions {
            t,
            devices: s
                .positions
                .iter()
                .map(|(d, p)| DevicePosition {
                    id: *d,
                    x: p.x,
                    y: p.y,
                    z: p.z,
                    // A device without an uncertainty is one the frame fixes (0 by definition).
                    std_m: s
                        .std_m
                        .get(d)
                        .copied()
                        .filter(|v| v.is_finite())
                        .unwrap_or(0.0),
                })
                .collect(),
        };
        let changed = match &self.published {
            None => true,
            Some(old) => {
                old.devices.len() != msg.devices.len()
                    || old.devices.iter().zip(&msg.devices).any(|(a, b)| {
                        a.id != b.id
                            || ((a.x - b.x).powi(2) + (a.y - b.y).powi(2) + (a.z - b.z).powi(2))
                                .sqrt()
                                > self.p.map_move_m
                    })
            }
        };
        // The tracker starts with the first map: on the configured floor, or the box around the
        // devices (a solved map has at least three).
        if self.people.is_none() {
            self.start_people(msg.devices.iter().map(|d| [d.x, d.y]));
        }
        self.solution = Some(s);
        if changed {
            self.published = Some(msg.clone());
            out.push(Output::Devices(msg));
        }
    }

    /// Whether `tp` repeats one of the last four target paths of its channel (the same CIR's
    /// later leading edges share its time but not its delay), and otherwise whether it is a
    /// later leading edge of the CIR of the channel's last one (the same time); remembers it.
    /// Per channel, since the nodes' target paths interleave; before any other check, so a
    /// first edge the core drops still makes its CIR's next edges later ones.
    fn remember_tp(&mut self, tp: &TargetPath) -> Edge {
        let me = (tp.t.to_bits(), tp.delay_ns.to_bits());
        let (ring, next) = self
            .recent_tps
            .entry((tp.tx, tp.rx))
            .or_insert(([(u64::MAX, u32::MAX); 4], 0));
        if ring.contains(&me) {
            return Edge::Repeat;
        }
        let last_t = ring[(*next + ring.len() - 1) % ring.len()].0;
        ring[*next] = me;
        *next = (*next + 1) % ring.len();
        if last_t == me.0 {
            Edge::Later
        } else {
            Edge::First
        }
    }

    /// Whether `r` repeats the last range of its measuring pair; remembers it otherwise.
    fn repeated_range(&mut self, r: &mesh::Range) -> bool {
        let me = (r.t.to_bits(), r.range_m.to_bits());
        self.recent_ranges.insert((r.a, r.b), me) == Some(me)
    }

    /// A tracker on the configured floor, or the box around `devices`.
    fn start_people(&mut self, devices: impl Iterator<Item = [f64; 2]>) {
        let floor = self
            .p
            .floor
            .clone()
            .or_else(|| Area::around(devices, self.p.margin_m).map(Floor::from));
        if let Some(floor) = floor {
            let area = floor.area;
            self.tags.set_area(area);
            self.people = Some(match self.p.mode {
                Mode::Default => {
                    People::Default(Box::new(Tracker::new(self.p.tracker, floor, &mut self.rng)))
                }
                // The thesis filter searches the box, as P5 §5.2.
                Mode::Thesis => {
                    People::Thesis(ThesisTracker::new(self.p.thesis, area, &mut self.rng), None)
                }
            });
        }
    }

    /// Whether a measurement of `device` at `t` agrees with the site clock. One more than
    /// `max_clock_step_s` away (ahead, or behind) is dropped and counted, unless other devices
    /// (two at least, and half of those online; one if it is the only one online) have stepped
    /// with it, within a second of each other: then the site clock follows (a step back starts the tracks and zones afresh, as
    /// their times would otherwise run backwards).
    fn admit(&mut self, device: DeviceId, t: f64, out: &mut Vec<Output>) -> bool {
        if !t.is_finite() || !self.now.is_finite() {
            return true;
        }
        let step = t - self.now;
        if step.abs() <= self.p.max_clock_step_s {
            self.off_clock.remove(&device);
            return true;
        }
        self.off_clock.insert(device, t);
        let agree = self
            .off_clock
            .values()
            .filter(|&&u| (u - t).abs() <= 1.0)
            .count();
        // (A site with one node online has nobody to confirm: it follows that node.)
        let online = self.nodes.values().filter(|n| n.online).count();
        if agree >= 2.min(online.max(1)) && 2 * agree >= online {
            self.off_clock.clear();
            self.counts.clock_steps += 1;
            if step < 0.0 {
                self.restart_clock(t, out);
            }
            return true;
        }
        if step > 0.0 {
            self.counts.ahead += 1;
        } else {
            self.counts.behind += 1;
        }
        false
    }

    /// The site clock stepped back to `t`: the tracks end, the tracker and the zones start
    /// again at `t`, and what is due is rescheduled.
    fn restart_clock(&mut self, t: f64, out: &mut Vec<Output>) {
        for (k, _) in self.last_tracks.drain(..) {
            out.push(Output::TrackEnded { id: k.id, t });
        }
        self.finish_trails(out);
        if self.people.is_some() {
            let devices: Vec<[f64; 2]> = self
                .solution
                .as_ref()
                .map(|s| s.positions.values().map(|p| [p.x, p.y]).collect())
                .unwrap_or_default();
            self.start_people(devices.into_iter());
        }
        self.presence = Presence::new(self.p.zones.clone(), self.p.hold_s, t);
        self.now = t;
        self.next_solve = f64::NEG_INFINITY;
        self.next_track = f64::NEG_INFINITY;
        self.next_presence = f64::NEG_INFINITY;
    }

    /// Complete every trail with the reports it has (the capture ended, or the clock stepped
    /// back): their last points, then [`Output::TrailEnded`].
    pub fn finish_trails(&mut self, out: &mut Vec<Output>) {
        let mut trail = Vec::new();
        self.trails.finish(&mut trail);
        out.extend(trail.into_iter().map(Output::from));
    }

    fn report_tracks(&mut self, t: f64, out: &mut Vec<Output>) {
        self.last_tracks.clear();
        match &self.people {
            Some(People::Default(tr)) => {
                for k in tr.tracks() {
                    self.last_tracks.push((
                        Track {
                            id: k.id,
                            t,
                            x: k.pos[0],
                            y: k.pos[1],
                            vx: k.vel[0],
                            vy: k.vel[1],
                            cov: k.cov,
                            confidence: k.confidence,
                        },
                        k.present,
                    ));
                }
            }
            Some(People::Thesis(_, Some((_, e)))) => {
                // The thesis filter has one estimate, always reported, with no notion of
                // confidence or absence.
                self.last_tracks.push((
                    Track {
                        id: 1,
                        t,
                        x: e.pos[0],
                        y: e.pos[1],
                        vx: 0.0,
                        vy: 0.0,
                        cov: e.cov,
                        confidence: 1.0,
                    },
                    true,
                ));
            }
            _ => {}
        }
        let people: Vec<Person> = self
            .last_tracks
            .iter()
            .filter(|(_, present)| *present)
            .map(|(k, _)| Person { pos: [k.x, k.y] })
            .collect();
        for (track, present) in &self.last_tracks {
            out.push(Output::Track {
                track: *track,
                present: *present,
            });
        }
        let mut trail = Vec::new();
        self.trails.update(t, &self.last_tracks, &mut trail);
        out.extend(trail.into_iter().map(Output::from));
        out.extend(
            self.presence
                .update(t, &people)
                .into_iter()
                .map(Output::Presence),
        );
    }

    /// `state/map`: the latest map with residuals and uncertainties.
    pub fn state_map(&self) -> Value {
        let Some(s) = &self.solution else {
            return json!({"v": 1, "site": self.p.site.as_str(), "devices": [], "solved": false});
        };
        let devices: Vec<Value> = s
            .positions
            .iter()
            .map(|(d, p)| {
                let mut v = json!({"id": d.0, "x": p.x, "y": p.y, "z": p.z,
                       "std_m": s.std_m.get(d).copied().filter(|v| v.is_finite())});
                if let Some((o, sd)) = s.offsets_m.get(d) {
                    v["offset_m"] = json!(o);
                    v["offset_std_m"] = json!(Some(*sd).filter(|v| v.is_finite()));
                }
                if let Some(c) = s.range_corrections_m.get(d) {
                    v["range_correction_m"] = json!(c);
                }
                v
            })
            .collect();
        let residuals: Vec<Value> = s
            .residuals
            .iter()
            .map(|((a, b), r)| json!({"a": a.0, "b": b.0, "residual_m": r}))
            .collect();
        json!({"v": 1, "site": self.p.site.as_str(), "solved": true, "restored": self.restored,
               "t": self.published.as_ref().map(|p| p.t),
               "devices": devices, "residuals": residuals, "rms_residual_m": s.rms_residual_m})
    }

    /// `state/tracks`: the live tracks as last reported.
    pub fn state_tracks(&self) -> Value {
        let trails: BTreeMap<u32, &Track> = self.trails.latest().map(|k| (k.id, k)).collect();
        let tracks: Vec<Value> = self
            .last_tracks
            .iter()
            .map(|(k, present)| {
                let trail = trails
                    .get(&k.id)
                    .map(|p| json!({"t": p.t, "x": p.x, "y": p.y}));
                json!({"id": k.id, "t": k.t, "x": k.x, "y": k.y, "vx": k.vx, "vy": k.vy,
                       "cov": k.cov, "confidence": k.confidence, "present": present,
                       "trail": trail})
            })
            .collect();
        json!({"v": 1, "site": self.p.site.as_str(),
               "mode": match self.p.mode { Mode::Default => "default", Mode::Thesis => "thesis" },
               "offset_ns": self.offset_ns(), "tracks": tracks})
    }

    /// `state/zones`: every zone's occupancy and outline.
    pub fn state_zones(&self) -> Value {
        let zones: Vec<Value> = self
            .presence
            .snapshot()
            .into_iter()
            .zip(self.presence.zones())
            .map(|(o, z)| {
                json!({"zone": o.zone.as_str(), "occupied": o.occupied, "count": o.count,
                       "since": o.since, "polygon": z.polygon})
            })
            .collect();
        json!({"v": 1, "site": self.p.site.as_str(), "hold_s": self.p.hold_s, "zones": zones})
    }

    /// `state/nodes`: every node heard of, online or not, with its last status.
    pub fn state_nodes(&self) -> Value {
        let nodes: Vec<Value> = self
            .nodes
            .iter()
            .map(|(d, n)| {
                let status = n.status.as_ref().map(|s| {
                    json!({"uptime_s": s.uptime_s, "cir_rate_hz": s.cir_rate_hz, "cirs": s.cirs,
                           "detections": s.detections, "link_errors": s.link.errors,
                           "radio": s.radio.radio})
                });
                json!({"id": d.0, "online": n.online, "last_seen": n.last_seen,
                       "target_paths": n.target_paths, "ranges": n.ranges, "status": status})
            })
            .collect();
        let c = self.counts;
        json!({"v": 1, "site": self.p.site.as_str(), "nodes": nodes,
               "dropped": {"unlocated": c.unlocated, "late": c.late, "invalid": c.invalid,
                           "ahead": c.ahead, "behind": c.behind, "duplicate": c.duplicate},
               "clock_steps": c.clock_steps, "later_edges": c.later_edges})
    }

    /// What the filters see, for the web map's detail view: each particle cloud (at most
    /// `max_particles` points each, evenly strided) and the ellipse of each channel's latest
    /// target path heard within `max_age_s`. An ellipse is given by its foci `a` (transmitter)
    /// and `b` (receiver) and the path length `sum_m` = |a b| + c·(delay − offset): the points
    /// whose distances to the foci add up to it are where the echo could come from.
    pub fn state_detail(&self, max_particles: usize, max_age_s: f64) -> Value {
        let stride = |n: usize| n.div_ceil(max_particles.max(1)).max(1);
        let sample = |pts: Vec<[f64; 2]>| -> Vec<[f64; 2]> {
            let k = stride(pts.len());
            pts.into_iter().step_by(k).collect()
        };
        let clouds: Vec<Value> = match &self.people {
            Some(People::Default(t)) => {
                let mut v: Vec<Value> = t
                    .tracks()
                    .iter()
                    .filter_map(|k| {
                        let pts = t.track_particles(k.id)?;
                        Some(json!({"track": k.id, "points": sample(pts)}))
                    })
                    .collect();
                v.push(json!({"track": null, "points": sample(t.searcher_particles().collect())}));
                v
            }
            Some(People::Thesis(t, _)) => {
                vec![json!({"track": 1, "points": sample(t.particles().to_vec())})]
            }
            None => Vec::new(),
        };
        let offset = self.offset_ns().unwrap_or(0.0);
        let c = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;
        let ellipses: Vec<Value> = self
            .latest_paths
            .iter()
            .filter(|(_, (t, _))| self.now - t <= max_age_s)
            .filter_map(|((tx, rx), (t, delay))| {
                let (a, b) = (self.position(*tx)?, self.position(*rx)?);
                let d = (a[0] - b[0]).hypot(a[1] - b[1]);
                let sum = d + c * (delay - offset).max(0.0);
                Some(json!({"tx": tx.0, "rx": rx.0, "a": a, "b": b, "sum_m": sum,
                            "age_s": self.now - t}))
            })
            .collect();
        json!({"v": 1, "site": self.p.site.as_str(), "t": self.now.is_finite().then_some(self.now),
               "offset_ns": offset, "particles": clouds, "ellipses": ellipses})
    }

    /// `state/tags`: every tag's latest pose.
    pub fn state_tags(&self) -> Value {
        self.tags.state(self.now, self.p.site.as_str())
    }

    /// Answer `state/<what>`; `None` for an unknown part.
    pub fn state(&self, what: &str) -> Option<Value> {
        match what {
            "map" => Some(self.state_map()),
            "tracks" => Some(self.state_tracks()),
            "zones" => Some(self.state_zones()),
            "nodes" => Some(self.state_nodes()),
            "tags" => Some(self.state_tags()),
            _ => None,
        }
    }
}

/// The parts of `state/` the core answers.
pub const STATE_PARTS: [&str; 5] = ["map", "tracks", "zones", "nodes", "tags"];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::thesis_tracker::excess_delay_ns;
    use cirrus_protocol::mesh::{Range, TpQuality};
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    const C_M_PER_NS: f64 = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;

    fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
        (a[0] - b[0]).hypot(a[1] - b[1])
    }

    const RECT: [(u16, [f64; 2]); 4] = [
        (1, [0.0, 0.0]),
        (2, [4.0, 0.0]),
        (3, [4.0, 3.0]),
        (4, [0.0, 3.0]),
    ];

    /// A target path of the channel `tx` → 1 at `t`.
    fn tp_at(t: f64, tx: u16, delay_ns: f32) -> TargetPath {
        TargetPath {
            t,
            rx: DeviceId(1),
            tx: DeviceId(tx),
            delay_ns,
            quality: TpQuality {
                segments: 5,
                peak: 10.0,
            },
        }
    }

    /// A core with the map of `RECT` (ranges during 0–2 s).
    #[allow(clippy::cast_possible_truncation)] // f32 on the wire
    fn mapped() -> (Core<Pcg64Mcg>, Vec<Output>) {
        mapped_with(CoreParams::new(Name::new("home").unwrap()))
    }

    /// [`mapped`] with other parameters.
    #[allow(clippy::cast_possible_truncation)] // f32 on the wire
    fn mapped_with(p: CoreParams) -> (Core<Pcg64Mcg>, Vec<Output>) {
        let mut core = Core::new(p, Pcg64Mcg::seed_from_u64(5));
        let mut out = Vec::new();
        for k in 0..20 {
            for (i, &(a, pa)) in RECT.iter().enumerate() {
                for &(b, pb) in &RECT[i + 1..] {
                    let r = Range {
                        t: f64::from(k) * 0.1,
                        a: DeviceId(a),
                        b: DeviceId(b),
                        range_m: dist(pa, pb) as f32,
                        std_m: 0.05,
                    };
                    core.update(Input::Range(r), &mut out);
                }
            }
        }
        assert!(core.solution().is_some());
        (core, out)
    }

    /// `seconds` of target paths of a person standing at (1.5, 1.2), 50 CIRs a second per
    /// channel from true time `t0`, each receiver stamping its own clock: true time plus
    /// `skew(rx)`. Returns how many instants (of 12 target paths) it sent.
    #[allow(clippy::cast_possible_truncation)] // f32 on the wire
    fn watch(
        core: &mut Core<Pcg64Mcg>,
        out: &mut Vec<Output>,
        t0: f64,
        seconds: f64,
        skew: impl Fn(u16) -> f64,
    ) -> u64 {
        let person = [1.5, 1.2];
        let mut t = t0;
        let mut instants = 0;
        while t < t0 + seconds {
            instants += 1;
            for &(tx, ptx) in &RECT {
                for &(rx, prx) in &RECT {
                    if tx != rx {
                        let tp = TargetPath {
                            t: t + skew(rx),
                            rx: DeviceId(rx),
                            tx: DeviceId(tx),
                            delay_ns: excess_delay_ns(ptx, prx, person) as f32,
                            quality: TpQuality {
                                segments: 5,
                                peak: 10.0,
                            },
                        };
                        core.update(Input::TargetPath(tp), out);
                    }
                }
            }
            t += 0.02;
        }
        instants
    }

    fn tracked(core: &Core<Pcg64Mcg>) -> bool {
        core.last_tracks.iter().any(|(_, present)| *present)
    }

    #[test]
    fn a_node_whose_clock_jumps_is_dropped_and_the_others_still_tracked() {
        let (mut core, mut out) = mapped();
        let _ = watch(&mut core, &mut out, 2.0, 4.0, |_| 0.0);
        assert!(tracked(&core));
        // Node 3's clock jumps an hour ahead.
        let n = watch(&mut core, &mut out, 6.0, 4.0, |rx| {
            if rx == 3 {
                3600.0
            } else {
                0.0
            }
        });
        let c = core.counts();
        assert_eq!(c.ahead, 3 * n, "node 3's target paths of 4 s: {c:?}");
        assert_eq!(c.clock_steps, 0);
        assert!(core.now() < 10.0, "the site clock stayed: {}", core.now());
        assert!(tracked(&core), "the others keep the person tracked");
        assert_eq!(core.state_nodes()["dropped"]["ahead"], 3 * n);
    }

    #[test]
    fn repeated_messages_are_dropped_and_counted_later_edges_are_not() {
        let (mut core, mut out) = mapped();
        let ranges = core.counts().ranges;
        let r = Range {
            t: 3.0,
            a: DeviceId(1),
            b: DeviceId(2),
            range_m: 4.0,
            std_m: 0.05,
        };
        core.update(Input::Range(r), &mut out);
        core.update(Input::Range(r), &mut out);
        assert_eq!(core.counts().ranges, ranges + 1);
        // The first edge, a later edge of the same CIR, and the first edge again.
        for d in [2.0, 5.0, 2.0] {
            core.update(Input::TargetPath(tp_at(3.0, 2, d)), &mut out);
        }
        let c = core.counts();
        assert_eq!(c.target_paths, 2, "{c:?}");
        assert_eq!(c.duplicate, 2, "{c:?}");
    }

    #[test]
    fn later_edges_are_told_per_channel_and_after_a_dropped_first_edge() {
        let (mut core, mut out) = mapped();
        // One instant of three channels: 2's first edge, 3's first edge, 2's later edge (the
        // nodes' target paths interleave), 4's first edge before the first path (dropped) and
        // its later edge.
        for (tx, d) in [(2, 2.0), (3, 3.0), (2, 6.0), (4, -0.5), (4, 5.0)] {
            core.update(Input::TargetPath(tp_at(3.0, tx, d)), &mut out);
        }
        let c = core.counts();
        assert_eq!(c.later_edges, 2, "{c:?}");
        assert_eq!(c.invalid, 1, "{c:?}");
        assert_eq!(c.target_paths, 4, "{c:?}");
        assert_eq!(core.state_nodes()["later_edges"], 2);
        // The display shows each channel's first edge only.
        assert_eq!(core.latest_paths[&(DeviceId(2), DeviceId(1))], (3.0, 2.0));
        assert!(!core.latest_paths.contains_key(&(DeviceId(4), DeviceId(1))));
    }

    #[test]
    fn the_thesis_tracker_takes_only_a_cirs_first_edge() {
        let mut p = CoreParams::new(Name::new("home").unwrap());
        p.mode = Mode::Thesis;
        let (mut core, mut out) = mapped_with(p);
        // A first edge and a later one; then a first edge before the first path (dropped as
        // out of range) and its CIR's later edge, which is still a later edge.
        for (t, d) in [
            (3.0, 2.0),
            (3.0, 5.0),
            (3.02, -0.5),
            (3.02, 5.0),
            (3.04, 2.0),
        ] {
            core.update(Input::TargetPath(tp_at(t, 2, d)), &mut out);
        }
        let c = core.counts();
        assert_eq!(c.target_paths, 2, "{c:?}");
        assert_eq!(c.later_edges, 2, "{c:?}");
        assert_eq!(c.invalid, 1, "{c:?}");
    }

    #[test]
    fn the_site_clock_follows_a_step_the_devices_agree_on_forward_or_back() {
        for step in [3600.0, -3600.0] {
            let (mut core, mut out) = mapped();
            let _ = watch(&mut core, &mut out, 2.0, 4.0, |_| 0.0);
            assert!(tracked(&core));
            out.clear();
            // Every node's clock steps (a time server corrected them all).
            let _ = watch(&mut core, &mut out, 6.0, 4.0, |_| step);
            let c = core.counts();
            assert_eq!(c.clock_steps, 1, "{step}: {c:?}");
            // Until a second node confirmed it, the first stepped measurements were dropped.
            assert!(
                c.ahead + c.behind > 0 && c.ahead + c.behind < 10,
                "{step}: {c:?}"
            );
            assert!(
                (core.now() - (10.0 + step)).abs() < 0.1,
                "{step}: {}",
                core.now()
            );
            assert!(tracked(&core), "{step}: tracked again on the new clock");
            if step < 0.0 {
                assert!(
                    out.iter().any(|o| matches!(o, Output::TrackEnded { .. })),
                    "stepping back ends the tracks of the old clock"
                );
            }
        }
    }

    #[test]
    fn each_track_report_gets_its_trail_point_lag_later_and_a_step_back_completes_the_trails() {
        let (mut core, mut out) = mapped();
        let _ = watch(&mut core, &mut out, 2.0, 4.0, |_| 0.0);
        let lag = core.params().trail.lag_s;
        let times = |out: &[Output], trail: bool| -> Vec<(u32, f64)> {
            out.iter()
                .filter_map(|o| match (o, trail) {
                    (Output::Track { track, .. }, false) | (Output::Trail { track, .. }, true) => {
                        Some((track.id, track.t))
                    }
                    _ => None,
                })
                .collect()
        };
        let reports = times(&out, false);
        let points = times(&out, true);
        assert!(reports.len() > 20, "{} reports", reports.len());
        // A point for each report of a live track at least `lag` old, for no later one; every
        // report of a track that ended has its point.
        let last = reports
            .iter()
            .map(|r| r.1)
            .fold(f64::NEG_INFINITY, f64::max);
        let live: Vec<u32> = core.last_tracks.iter().map(|(k, _)| k.id).collect();
        let due: Vec<(u32, f64)> = reports
            .iter()
            .copied()
            .filter(|r| r.1 + lag <= last || !live.contains(&r.0))
            .collect();
        let mut sorted = points.clone();
        sorted.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        let mut want = due;
        want.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)));
        assert_eq!(sorted, want);
        // state/tracks gives each live track its trail's last point, `lag` or more behind.
        let state = core.state_tracks();
        for k in state["tracks"].as_array().unwrap() {
            let (t, trail) = (k["t"].as_f64().unwrap(), &k["trail"]);
            let tt = trail["t"].as_f64().expect("a trail point");
            assert!(tt <= t - lag + 1e-9 && tt > t - lag - 0.2, "{k}");
            let id = k["id"].as_u64().unwrap();
            let last_point = points
                .iter()
                .filter(|p| u64::from(p.0) == id)
                .map(|p| p.1)
                .fold(f64::NEG_INFINITY, f64::max);
            assert_eq!(tt, last_point, "{k}");
        }
        // Every node's clock steps back: the old clock's tracks end, and their trails are
        // completed (a point for every report) and end too.
        let ids: std::collections::BTreeSet<u32> = reports.iter().map(|r| r.0).collect();
        let _ = watch(&mut core, &mut out, 6.0, 4.0, |_| -3600.0);
        let ended: std::collections::BTreeSet<u32> = out
            .iter()
            .filter_map(|o| match o {
                Output::TrailEnded { id, .. } => Some(*id),
                _ => None,
            })
            .collect();
        assert!(ids.is_subset(&ended), "{ids:?} ended {ended:?}");
        let old_points = times(&out, true).into_iter().filter(|p| p.1 > 0.0).count();
        let old_reports = times(&out, false).into_iter().filter(|p| p.1 > 0.0).count();
        assert_eq!(old_points, old_reports);
    }

    #[test]
    #[allow(clippy::cast_possible_truncation)] // f32 on the wire
    fn the_detail_view_draws_each_channels_ellipse_through_the_person_and_bounded_clouds() {
        // The map's canonical frame is the rectangle's own (1 at the origin, 2 on +x).
        let (mut core, mut out) = mapped();
        let radios = RECT;
        let solved = |d: u16| core.position(DeviceId(d)).expect("solved");
        let at: Vec<(u16, [f64; 2])> = radios.iter().map(|&(d, _)| (d, solved(d))).collect();
        let person = [1.5, 1.2];
        let quality = TpQuality {
            segments: 5,
            peak: 10.0,
        };
        let mut t = 2.0;
        for _ in 0..200 {
            t += 0.02;
            for &(tx, ptx) in &at {
                for &(rx, prx) in &at {
                    if tx != rx {
                        let tp = TargetPath {
                            t,
                            rx: DeviceId(rx),
                            tx: DeviceId(tx),
                            delay_ns: excess_delay_ns(ptx, prx, person) as f32,
                            quality,
                        };
                        core.update(Input::TargetPath(tp), &mut out);
                    }
                }
            }
        }
        let d = core.state_detail(50, 0.5);
        let offset = d["offset_ns"].as_f64().unwrap();
        let ellipses = d["ellipses"].as_array().unwrap();
        assert_eq!(ellipses.len(), 12, "one per channel");
        for e in ellipses {
            let p = |k: &str| [e[k][0].as_f64().unwrap(), e[k][1].as_f64().unwrap()];
            let sum = e["sum_m"].as_f64().unwrap();
            // The person is on the ellipse, up to the estimated offset (and f32 delays).
            let off = (dist(person, p("a")) + dist(person, p("b")) - sum).abs();
            assert!(off <= C_M_PER_NS * offset.abs() + 1e-3, "{e}: {off} m off");
        }
        let clouds = d["particles"].as_array().unwrap();
        let tracked: Vec<&Value> = clouds.iter().filter(|c| !c["track"].is_null()).collect();
        assert_eq!(tracked.len(), 1, "one person, one track: {d}");
        for c in clouds {
            assert!(c["points"].as_array().unwrap().len() <= 50);
        }
        let pts = tracked[0]["points"].as_array().unwrap();
        let n = pts.len() as f64;
        let mean = [0, 1].map(|i| pts.iter().map(|q| q[i].as_f64().unwrap()).sum::<f64>() / n);
        assert!(dist(mean, person) < 0.3, "cloud at {mean:?}");
        // Old target paths are not drawn.
        core.update(Input::Tick(t + 1.0), &mut out);
        assert!(core.state_detail(50, 0.5)["ellipses"]
            .as_array()
            .unwrap()
            .is_empty());
    }
}
