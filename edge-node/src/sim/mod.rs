//! A simulated DW1000 network in a furnished room, with ground truth: the `sim` radio.
//!
//! [`Simulator`] is a pure, deterministic state machine: a [`Scene`] (with its seed) in, time
//! passed in by the caller, events out — CIRs as the receivers' hosts would read them, ranges
//! from simulated DS-TWR timestamps, wheel odometry of tags, and the true positions of people
//! and tags at 100 Hz. The same scene and seed give identical events whatever the chunks of time
//! the caller asks for, so every process of a site can run the same scene and agree.
//!
//! What is modelled (see `channel` and `motion` for the physics):
//! - paths: direct, wall/floor/ceiling images, clutter, six body points per person moved by
//!   gait and breathing; a body near the line of sight shadows the direct path;
//! - each reception: a random sub-sample sampling offset and common phase, the chip's
//!   first-path estimate with its error (larger when the direct path is weak, now and then
//!   detected late) quantised to 1/64 sample, RXPACC as the chip reports it;
//! - medium access: every device broadcasts as a Poisson process (pure ALOHA); a frame that
//!   overlaps another device's is lost, or received with a short accumulation and the other
//!   frame's CIR on top at a random shift; a receiver that is itself transmitting hears nothing;
//! - ranging: six DS-TWR timestamps per exchange on 40-bit device clocks with drift and offsets,
//!   antenna delays, noise, extra delay through bodies and the tag's angle-dependent bias;
//! - the tag's antenna shapes the first path by angle of arrival.

pub mod channel;
pub mod motion;
pub mod scene;

use std::f64::consts::TAU;

use cirrus_protocol::capture::{CirRecord, ImuRecord, OdometryRecord, RangeRecord, Record};
use cirrus_protocol::link::{Complex16, DsTwr, FpIndex};
use cirrus_protocol::{DeviceId, DeviceTime, TICKS_PER_SECOND};
use nalgebra::Complex;
use rand::{RngExt, SeedableRng};
use rand_distr::{Distribution, Exp, Normal};
use rand_pcg::Pcg64Mcg;

use channel::{Path, PathKind, C_M_PER_NS};
use motion::{body, body_height, wrap_angle, Person, Robot, BODY_RADIUS};
use scene::TagMotion;
pub use scene::{Scene, SceneError};

/// Standard gravity, m/s² (what a level accelerometer at rest reads upwards).
pub const GRAVITY_M_S2: f64 = 9.806_65;

/// Accumulator index around which the chip places the first path (DW1000, 64 MHz PRF).
pub const FIRST_PATH_INDEX: f64 = 745.0;

/// Samples each simulated CIR carries, from 8 before the first-path sample.
pub const CIR_SAMPLES: usize = 64;

/// Accumulator length at 64 MHz PRF: a colliding frame's CIR lands anywhere in it.
const ACCUMULATOR_LEN: f64 = 1016.0;

/// Ground truth of one person at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct PersonTruth {
    /// Time, seconds.
    pub t: f64,
    /// The person's name.
    pub id: String,
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Walking or still.
    pub moving: bool,
}

/// Ground truth of one tag at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagTruth {
    /// Time, seconds.
    pub t: f64,
    /// The tag.
    pub id: DeviceId,
    /// Metres.
    pub x: f64,
    /// Metres.
    pub y: f64,
    /// Radians.
    pub heading: f64,
    /// Height of its antenna, metres.
    pub z: f64,
}

/// Something that happened in the simulation.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// A CIR read by a receiver's host.
    Cir(CirRecord),
    /// A range from a DS-TWR exchange (computed from its six timestamps).
    Range(RangeRecord),
    /// Wheel odometry of a tag.
    Odometry(OdometryRecord),
    /// An IMU sample of a hand-held or flying tag.
    Imu(ImuRecord),
    /// Where a person is.
    Person(PersonTruth),
    /// Where a tag is.
    Tag(TagTruth),
}

impl Event {
    /// The event as a capture record: what the radios' hosts report. `None` for ground
    /// truth, which no capture holds.
    pub fn into_record(self) -> Option<Record> {
        match self {
            Event::Cir(r) => Some(Record::Cir(r)),
            Event::Range(r) => Some(Record::Range(r)),
            Event::Odometry(r) => Some(Record::Odometry(r)),
            Event::Imu(r) => Some(Record::Imu(r)),
            Event::Person(_) | Event::Tag(_) => None,
        }
    }

    /// The event's time, seconds.
    pub fn t(&self) -> f64 {
        match self {
            Event::Cir(r) => r.t,
            Event::Range(r) => r.t,
            Event::Odometry(r) => r.t,
            Event::Imu(r) => r.t,
            Event::Person(p) => p.t,
            Event::Tag(p) => p.t,
        }
    }
}

/// Counts of what the medium did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SimStats {
    /// Frames broadcast.
    pub frames: u64,
    /// (frame, receiver) pairs: every frame is heard by every other radio unless lost.
    pub receptions: u64,
    /// Receptions overlapped by another device's frame (the ALOHA collisions).
    pub overlapped: u64,
    /// Receptions lost because the receiver was transmitting.
    pub lost_receiver_busy: u64,
    /// Receptions lost to a collision.
    pub lost_collision: u64,
    /// Receptions that came through a collision corrupted.
    pub corrupted: u64,
    /// CIRs whose first path the chip detected late.
    pub late_first_path: u64,
    /// CIRs delivered.
    pub cirs: u64,
    /// Ranges delivered.
    pub ranges: u64,
}

/// One radio of the scene: a fixed device or a tag on a robot.
#[derive(Debug, Clone)]
struct RadioDev {
    id: DeviceId,
    fixed: Option<[f64; 3]>,
    robot: Option<usize>,
    antenna_delay_ns: f64,
    /// The antenna's attitude (a fixed device with `attitude_deg`): antenna to site frame.
    attitude: Option<[[f64; 3]; 3]>,
    clock_ppm: f64,
    clock_offset_ticks: f64,
}

/// A broadcast frame.
#[derive(Debug, Clone, Copy)]
struct Tx {
    t: f64,
    radio: usize,
}

/// Length of the time chunks processed at once, seconds. Fixed, so that output does not
/// depend on how the caller slices time.
const CHUNK: f64 = 0.25;

/// Ground truth rate, Hz.
const TRUTH_HZ: f64 = 100.0;

/// The simulator.
#[derive(Debug)]
pub struct Simulator {
    scene: Scene,
    room: channel::Room,
    people: Vec<Person>,
    robots: Vec<Robot>,
    radios: Vec<RadioDev>,
    mac_rng: Pcg64Mcg,
    rx_rng: Pcg64Mcg,
    range_rng: Pcg64Mcg,
    odo_rng: Pcg64Mcg,
    frame_s: f64,
    ts_ns: f64,
    next_tx: Vec<f64>,
    rates: Vec<f64>,
    pending: Vec<Tx>,
    next_range: Vec<((usize, usize), f64)>,
    next_sensor: Vec<f64>,
    next_truth: u64,
    horizon: f64,
    events: Vec<Event>,
    stats: SimStats,
    paths: Vec<Path>,
}

/// A random stream for one purpose, independent of the others.
fn stream(seed: u64, purpose: u64) -> Pcg64Mcg {
    Pcg64Mcg::seed_from_u64(seed ^ purpose.wrapping_mul(0x9E37_79B9_7F4A_7C15))
}

impl Simulator {
    /// A simulator of `scene` at time 0.
    pub fn new(scene: Scene) -> Result<Self, SceneError> {
        scene.validate()?;
        let corners = scene.room.corners();
        let people = scene
            .people
            .iter()
            .enumerate()
            .map(|(i, p)| {
                Person::new(
                    p.clone(),
                    corners.clone(),
                    stream(scene.seed, 100 + i as u64),
                    scene.carried_tag(p),
                )
            })
            .collect();
        let robots: Vec<Robot> = scene.tags.iter().cloned().map(Robot::new).collect();
        let mut clock_rng = stream(scene.seed, 1);
        let mut radios: Vec<RadioDev> = scene
            .devices
            .iter()
            .map(|d| RadioDev {
                id: DeviceId(d.id),
                fixed: Some(d.pos),
                robot: None,
                antenna_delay_ns: d.antenna_delay_ns,
                attitude: d
                    .attitude_deg
                    .map(|a| cirrus_protocol::capture::attitude_matrix(a.map(f64::to_radians))),
                clock_ppm: d.clock_ppm,
                clock_offset_ticks: 0.0,
            })
            .collect();
        radios.extend(scene.tags.iter().enumerate().map(|(i, t)| RadioDev {
            id: DeviceId(t.id),
            fixed: None,
            robot: Some(i),
            antenna_delay_ns: t.antenna_delay_ns,
            attitude: None,
            clock_ppm: t.clock_ppm,
            clock_offset_ticks: 0.0,
        }));
        for r in &mut radios {
            // Clocks start at arbitrary counter values.
            r.clock_offset_ticks = clock_rng.random_range(0.0..cirrus_protocol::WRAP_TICKS as f64);
        }
        let mut mac_rng = stream(scene.seed, 2);
        let rates = scene.radio_rates();
        let next_tx = rates
            .iter()
            .map(|&rate| match Exp::new(rate) {
                Ok(e) if rate > 0.0 => e.sample(&mut mac_rng),
                _ => f64::INFINITY,
            })
            .collect();
        let mut range_rng = stream(scene.seed, 3);
        let mut next_range = Vec::new();
        if scene.ranging.rate_hz > 0.0 {
            for a in 0..radios.len() {
                for b in a + 1..radios.len() {
                    next_range.push((
                        (a, b),
                        range_rng.random_range(0.0..1.0 / scene.ranging.rate_hz),
                    ));
                }
            }
        }
        let next_sensor = scene
            .tags
            .iter()
            .map(|t| match t.motion {
                TagMotion::Robot => 1.0 / t.odometry_hz,
                TagMotion::HandHeld | TagMotion::Flying => 1.0 / t.imu_hz,
            })
            .collect();
        Ok(Self {
            room: channel::Room::new(&scene.room, scene.radio.carrier_ghz()),
            frame_s: scene.radio.frame_seconds(),
            ts_ns: cirrus_protocol::DW1000_SAMPLE_PERIOD_NS,
            people,
            robots,
            radios,
            mac_rng,
            rx_rng: stream(scene.seed, 4),
            range_rng,
            odo_rng: stream(scene.seed, 5),
            next_tx,
            rates,
            pending: Vec::new(),
            next_range,
            next_sensor,
            next_truth: 0,
            horizon: 0.0,
            events: Vec::new(),
            stats: SimStats::default(),
            paths: Vec::new(),
            scene,
        })
    }

    /// The scene.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// What the medium did so far.
    pub fn stats(&self) -> &SimStats {
        &self.stats
    }

    /// Air time of one frame, seconds.
    pub fn frame_seconds(&self) -> f64 {
        self.frame_s
    }

    /// Ids of every radio, fixed devices first.
    pub fn radio_ids(&self) -> Vec<DeviceId> {
        self.radios.iter().map(|r| r.id).collect()
    }

    /// Hand every event with time `< t_end` to `out`, in time order (ties in a fixed order).
    pub fn run_until(&mut self, t_end: f64, out: &mut impl FnMut(Event)) {
        while self.horizon < t_end {
            let (c0, c1) = (self.horizon, self.horizon + CHUNK);
            self.process_chunk(c0, c1);
            self.horizon = c1;
        }
        // Events of later chunks are never earlier than their chunk's start, so everything
        // before the horizon is final.
        self.events.sort_by(|a, b| a.t().total_cmp(&b.t()));
        let n = self.events.partition_point(|e| e.t() < t_end);
        for e in self.events.drain(..n) {
            out(e);
        }
    }

    fn radio_pos(&mut self, r: usize, t: f64) -> ([f64; 3], Option<f64>) {
        let dev = &self.radios[r];
        match (dev.fixed, dev.robot) {
            (Some(p), _) => (p, None),
            (None, Some(i)) => {
                let pose = self.robots[i].at(t);
                let h = self.robots[i].height(t);
                ([pose.pos[0], pose.pos[1], h], Some(pose.heading))
            }
            (None, None) => ([0.0; 3], None),
        }
    }

    /// The azimuth of `other` in the frame of tag radio `r` at `me`, heading `heading`: in
    /// its tilted frame when it is a hand-held tag that tilts or a flying tag.
    fn azimuth(&self, r: usize, t: f64, me: [f64; 3], other: [f64; 3], heading: f64) -> f64 {
        let tilted = self.radios[r]
            .robot
            .filter(|&i| self.robots[i].spec().tilts())
            .and_then(|i| self.robots[i].hand_state(t));
        match tilted {
            Some(h) => {
                let m = h.rotation();
                let d = [0, 1, 2].map(|i| other[i] - me[i]);
                let body = [0, 1, 2].map(|j| m[0][j] * d[0] + m[1][j] * d[1] + m[2][j] * d[2]);
                body[1].atan2(body[0])
            }
            None => wrap_angle((other[1] - me[1]).atan2(other[0] - me[0]) - heading),
        }
    }

    fn process_chunk(&mut self, c0: f64, c1: f64) {
        for p in &mut self.people {
            p.forget_before(c0 - 1.0);
        }
        for r in &mut self.robots {
            r.forget_before(c0 - 1.0);
        }
        // Transmissions up to a frame past the chunk, so overlaps across its end are seen.
        let lookahead = c1 + 2.0 * self.frame_s;
        for r in 0..self.radios.len() {
            let Ok(exp) = Exp::new(self.rates[r]) else {
                continue;
            };
            while self.next_tx[r] < lookahead {
                self.pending.push(Tx {
                    t: self.next_tx[r],
                    radio: r,
                });
                self.next_tx[r] += exp.sample(&mut self.mac_rng);
            }
        }
        self.pending
            .sort_by(|a, b| a.t.total_cmp(&b.t).then(a.radio.cmp(&b.radio)));
        let frame = self.frame_s;
        let txs: Vec<Tx> = self
            .pending
            .iter()
            .copied()
            .filter(|x| x.t >= c0 && x.t < c1)
            .collect();
        for tx in txs {
            self.stats.frames += 1;
            let overlapping: Vec<Tx> = self
                .pending
                .iter()
                .copied()
                .filter(|o| o.radio != tx.radio && (o.t - tx.t).abs() < frame)
                .collect();
            for rx in 0..self.radios.len() {
                if rx == tx.radio {
                    continue;
                }
                self.stats.receptions += 1;
                if !overlapping.is_empty() {
                    self.stats.overlapped += 1;
                }
                if overlapping.iter().any(|o| o.radio == rx) {
                    self.stats.lost_receiver_busy += 1;
                    continue;
                }
                let interferer = overlapping.first().copied();
                if interferer.is_some() && self.rx_rng.random_bool(self.scene.radio.collision_loss)
                {
                    self.stats.lost_collision += 1;
                    continue;
                }
                if interferer.is_some() {
                    self.stats.corrupted += 1;
                }
                let cir = self.receive(tx.radio, rx, tx.t, tx.t + frame, interferer);
                self.stats.cirs += 1;
                self.events.push(Event::Cir(cir));
            }
        }
        // Keep what can still overlap the next chunk's frames.
        self.pending.retain(|x| x.t >= c1 - 2.0 * frame);
        self.ranging(c0, c1);
        self.odometry(c0, c1);
        self.truth(c0, c1);
    }

    /// Every path from radio `tx` to radio `rx` at time `t`, with the direct path shadowed by
    /// bodies and shaped by a tag's antenna. Returns (direct delay, shadowing 0..1, angle of
    /// arrival in the receiving tag's frame).
    fn trace(&mut self, tx: usize, rx: usize, t: f64) -> (f64, f64, Option<f64>) {
        let (ptx, _) = self.radio_pos(tx, t);
        let (prx, heading) = self.radio_pos(rx, t);
        let mut paths = std::mem::take(&mut self.paths);
        paths.clear();
        self.room.static_paths(ptx, prx, &mut paths);
        for c in &self.scene.clutter {
            paths.push(
                self.room
                    .scatter_path(ptx, prx, c.pos, c.reflectivity, PathKind::Clutter),
            );
        }
        let mut unshadowed = 1.0;
        for (n, p) in self.people.iter_mut().enumerate() {
            let s = p.at(t);
            self.room.body_paths(ptx, prx, n, &body(&s, t), &mut paths);
            let cover = channel::shadowing(ptx, prx, s.pos, BODY_RADIUS, body_height(s.posture));
            unshadowed *= 1.0 - (1.0 - self.scene.channel.body_shadow) * cover;
        }
        let direct_delay = paths[0].delay_ns;
        paths[0].gain *= unshadowed;
        let alpha = heading.map(|h| self.azimuth(rx, t, prx, ptx, h));
        if let Some(a) = alpha {
            // The tag's antenna turns the direct pulse into its angle-dependent cluster; its
            // body attenuates what arrives from behind.
            let d = paths[0];
            let block = 1.0 - 0.6 * channel::tag_body_blockage(a);
            let cluster = channel::tag_antenna(a);
            paths[0].gain = d.gain * cluster[0].1 * block;
            for &(extra, g) in &cluster[1..] {
                paths.push(Path {
                    delay_ns: d.delay_ns + extra,
                    gain: d.gain * g * block,
                    kind: PathKind::Direct,
                });
            }
        }
        self.paths = paths;
        (direct_delay, 1.0 - unshadowed, alpha)
    }

    /// Synthesize the CIR `rx` reads of a frame sent by `tx` at `t_tx`.
    fn receive(
        &mut self,
        tx: usize,
        rx: usize,
        t_tx: f64,
        t_rx: f64,
        interferer: Option<Tx>,
    ) -> CirRecord {
        let (direct_delay, shadow, _) = self.trace(tx, rx, t_tx);
        let ch = self.scene.channel.clone();
        let preamble = f64::from(self.scene.radio.preamble_symbols);
        let rng = &mut self.rx_rng;
        let accumulated = if interferer.is_some() {
            rng.random_range(0.15..0.45)
        } else {
            rng.random_range(0.9..0.97)
        };
        // Rounded and in 1..=preamble ≤ 4096 by the scene's validation.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let rxpacc = (preamble * accumulated).round().max(1.0) as u16;
        let gain = ch.amplitude_at_1m * f64::from(rxpacc) / 128.0;
        let noise = ch.noise_sigma * (f64::from(rxpacc) / 128.0).sqrt();
        // Where the first path truly lies in the accumulator, and where the chip says it is.
        let true_fp = FIRST_PATH_INDEX + rng.random::<f64>();
        let lead_ns = 2.0 * ch.pulse_sigma_ns;
        let sigma_fp = ch.fp_error_samples * (1.0 + 5.0 * shadow);
        let mut reported = true_fp + sigma_fp * standard_normal(rng);
        if rng.random_bool(ch.late_fp_probability) {
            reported += rng.random_range(2.0..6.0);
            self.stats.late_first_path += 1;
        }
        let fp_index =
            FpIndex::from_samples(reported).unwrap_or_else(|| FpIndex::from_raw(745 * 64));
        let first_index = (fp_index.raw() / 64).saturating_sub(8);
        let common = rng.random_range(0.0..TAU);
        let mut acc = vec![Complex::new(0.0, 0.0); CIR_SAMPLES];
        // Sample k lies at (first_index + k − true_fp)·Ts − lead after the direct pulse's peak.
        let origin = (f64::from(first_index) - true_fp) * self.ts_ns - lead_ns;
        add_paths(
            &mut acc,
            &self.paths,
            direct_delay,
            origin,
            self.ts_ns,
            ch.pulse_sigma_ns,
            gain,
            common,
        );
        if let Some(other) = interferer {
            // The colliding frame's CIR lands at a random shift within the accumulator.
            let (other_delay, _, _) = self.trace(other.radio, rx, other.t);
            let rng = &mut self.rx_rng;
            let shift = rng.random_range(0.0..ACCUMULATOR_LEN) * self.ts_ns;
            let phase = rng.random_range(0.0..TAU);
            add_paths(
                &mut acc,
                &self.paths,
                other_delay,
                origin - shift,
                self.ts_ns,
                ch.pulse_sigma_ns,
                gain,
                phase,
            );
        }
        let rng = &mut self.rx_rng;
        let samples = acc
            .iter()
            .map(|z| {
                let re = z.re + noise * standard_normal(rng);
                let im = z.im + noise * standard_normal(rng);
                Complex16::new(saturate(re), saturate(im))
            })
            .collect();
        CirRecord {
            t: t_rx,
            rx: self.radios[rx].id,
            tx: self.radios[tx].id,
            fp_index,
            rxpacc,
            first_index,
            samples,
        }
    }

    fn ranging(&mut self, c0: f64, c1: f64) {
        let rate = self.scene.ranging.rate_hz;
        if rate <= 0.0 {
            return;
        }
        for k in 0..self.next_range.len() {
            while self.next_range[k].1 < c1 {
                let ((a, b), t) = self.next_range[k];
                if t >= c0 {
                    let r = self.exchange(a, b, t);
                    self.stats.ranges += 1;
                    self.events.push(Event::Range(r));
                }
                // Periodic with a little jitter, as a scheduler would run it.
                let jitter = self.range_rng.random_range(-0.1..0.1);
                self.next_range[k].1 += (1.0 + jitter) / rate;
            }
        }
    }

    /// One DS-TWR exchange initiated by `a` at `t`.
    fn exchange(&mut self, a: usize, b: usize, t: f64) -> RangeRecord {
        let (pa, ha) = self.radio_pos(a, t);
        let (pb, hb) = self.radio_pos(b, t);
        let d =
            ((pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2) + (pa[2] - pb[2]).powi(2)).sqrt();
        let mut extra_m = 0.0;
        for p in &mut self.people {
            let s = p.at(t);
            let cover = channel::shadowing(pa, pb, s.pos, BODY_RADIUS, body_height(s.posture));
            extra_m += self.scene.ranging.body_extra_m * cover;
        }
        let alphas = [(a, ha, pb, pa), (b, hb, pa, pb)]
            .map(|(r, heading, other, me)| heading.map(|h| self.azimuth(r, t, me, other, h)));
        let rng = &mut self.range_rng;
        // A tag's angle-dependent bias (thesis P1/P2), repeatable except through its body.
        for alpha in alphas.into_iter().flatten() {
            let block = channel::tag_body_blockage(alpha);
            extra_m += channel::tag_range_bias(alpha) + 0.08 * block * standard_normal(rng);
        }
        // A directional anchor antenna's bias toward the other end, in its own frame.
        for (me, here, there) in [(a, pa, pb), (b, pb, pa)] {
            if let Some(r) = self.radios[me].attitude.filter(|_| d > 0.0) {
                let v = [0, 1, 2].map(|i| there[i] - here[i]);
                let u = [0, 1, 2].map(|j| (r[0][j] * v[0] + r[1][j] * v[1] + r[2][j] * v[2]) / d);
                extra_m += channel::anchor_range_bias(u);
            }
        }
        let delays_ns = (self.radios[a].antenna_delay_ns + self.radios[b].antenna_delay_ns) / 2.0;
        let noise_m = self.scene.ranging.std_m * standard_normal(rng);
        let tof_s = ((d + extra_m + noise_m) / C_M_PER_NS + delays_ns).max(0.0) * 1e-9;
        // Replies are scheduled on each device's own clock.
        let (ea, eb) = (
            self.radios[a].clock_ppm * 1e-6,
            self.radios[b].clock_ppm * 1e-6,
        );
        let poll_tx = t;
        let poll_rx = poll_tx + tof_s;
        let resp_tx = poll_rx + 400e-6 / (1.0 + eb);
        let resp_rx = resp_tx + tof_s;
        let final_tx = resp_rx + 500e-6 / (1.0 + ea);
        let final_rx = final_tx + tof_s;
        let stamp = |dev: &RadioDev, t: f64| {
            let ticks =
                dev.clock_offset_ticks + (1.0 + dev.clock_ppm * 1e-6) * t * TICKS_PER_SECOND;
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            DeviceTime::wrapping(ticks.rem_euclid(cirrus_protocol::WRAP_TICKS as f64).round() as u64)
        };
        let (da, db) = (&self.radios[a], &self.radios[b]);
        let twr = DsTwr {
            initiator: da.id,
            responder: db.id,
            seq: 0,
            poll_tx: stamp(da, poll_tx),
            poll_rx: stamp(db, poll_rx),
            resp_tx: stamp(db, resp_tx),
            resp_rx: stamp(da, resp_rx),
            final_tx: stamp(da, final_tx),
            final_rx: stamp(db, final_rx),
        };
        // Consistent by construction: replies are shorter than round trips.
        let range_m = twr.range_m().unwrap_or(d);
        RangeRecord {
            t: final_rx,
            a: da.id,
            b: db.id,
            range_m,
        }
    }

    /// Wheel odometry of robots, IMU samples of hand-held and flying tags.
    fn odometry(&mut self, c0: f64, c1: f64) {
        for i in 0..self.robots.len() {
            if self.robots[i].spec().has_imu() {
                self.imu(i, c0, c1);
                continue;
            }
            let dt = 1.0 / self.robots[i].spec().odometry_hz;
            while self.next_sensor[i] < c1 {
                let t = self.next_sensor[i];
                if t >= c0 {
                    let (dp, dth) = self.robots[i].motion_between(t - dt, t);
                    let spec = self.robots[i].spec();
                    let (n_dp, n_th) = (spec.odometry_noise, spec.heading_noise);
                    let rng = &mut self.odo_rng;
                    let dp = dp * (1.0 + n_dp * standard_normal(rng));
                    let dtheta = dth + (n_th * dth.abs() + 2e-4) * standard_normal(rng);
                    self.events.push(Event::Odometry(OdometryRecord {
                        t,
                        device: DeviceId(spec.id),
                        dp,
                        dtheta,
                    }));
                }
                self.next_sensor[i] += dt;
            }
        }
    }

    /// The IMU of a hand-held or flying tag: specific force and angular rate in the tag's frame
    /// (x where it points, y to its left, z up; rolled and pitched when it tilts), plus the
    /// spec's biases and white noise.
    fn imu(&mut self, i: usize, c0: f64, c1: f64) {
        let spec = self.robots[i].spec().clone();
        let dt = 1.0 / spec.imu_hz;
        while self.next_sensor[i] < c1 {
            let t = self.next_sensor[i];
            self.next_sensor[i] += dt;
            if t < c0 {
                continue;
            }
            let Some(h) = self.robots[i].hand_state(t) else {
                return;
            };
            let (truth_acc, truth_gyr) = if spec.tilts() {
                // Rᵀ·(p̈ + g), and the body rates of the Z-Y-X angles.
                let m = h.rotation();
                let f = [h.acc[0], h.acc[1], h.az + GRAVITY_M_S2];
                let acc = [0, 1, 2].map(|j| m[0][j] * f[0] + m[1][j] * f[1] + m[2][j] * f[2]);
                (acc, h.body_rate())
            } else {
                let (s, c) = h.heading.sin_cos();
                let acc = [
                    c * h.acc[0] + s * h.acc[1],
                    -s * h.acc[0] + c * h.acc[1],
                    h.az + GRAVITY_M_S2,
                ];
                (acc, [0.0, 0.0, h.yaw_rate])
            };
            let rng = &mut self.odo_rng;
            let mut acc = [0.0; 3];
            let mut gyr = [0.0; 3];
            for a in 0..3 {
                acc[a] = truth_acc[a] + spec.acc_bias[a] + spec.acc_noise * standard_normal(rng);
                gyr[a] = truth_gyr[a] + spec.gyr_bias[a] + spec.gyr_noise * standard_normal(rng);
            }
            self.events.push(Event::Imu(ImuRecord {
                t,
                device: DeviceId(spec.id),
                acc,
                gyr,
            }));
        }
    }

    fn truth(&mut self, c0: f64, c1: f64) {
        loop {
            #[allow(clippy::cast_precision_loss)]
            let t = self.next_truth as f64 / TRUTH_HZ;
            if t >= c1 {
                break;
            }
            self.next_truth += 1;
            if t < c0 {
                continue;
            }
            for p in &mut self.people {
                let s = p.at(t);
                self.events.push(Event::Person(PersonTruth {
                    t,
                    id: p.id().to_string(),
                    x: s.pos[0],
                    y: s.pos[1],
                    moving: s.moving,
                }));
            }
            for r in &mut self.robots {
                let pose = r.at(t);
                self.events.push(Event::Tag(TagTruth {
                    t,
                    id: DeviceId(r.id()),
                    x: pose.pos[0],
                    y: pose.pos[1],
                    heading: pose.heading,
                    z: r.height(t),
                }));
            }
        }
    }
}

fn standard_normal(rng: &mut Pcg64Mcg) -> f64 {
    // Normal(0, 1) cannot fail to construct.
    Normal::new(0.0, 1.0).map(|n| n.sample(rng)).unwrap_or(0.0)
}

fn saturate(v: f64) -> i16 {
    // Clamped into range first, so the cast is exact.
    #[allow(clippy::cast_possible_truncation)]
    let q = v.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
    q
}

/// Add each path's pulse to the accumulator samples: sample k lies at `origin + k·ts` ns after
/// the peak of a pulse arriving at `reference` ns.
#[allow(clippy::too_many_arguments)]
fn add_paths(
    acc: &mut [Complex<f64>],
    paths: &[Path],
    reference: f64,
    origin: f64,
    ts: f64,
    sigma: f64,
    gain: f64,
    phase: f64,
) {
    let rot = Complex::from_polar(gain, phase);
    let reach = 5.0 * sigma;
    let inv = -1.0 / (2.0 * sigma * sigma);
    for p in paths {
        let at = p.delay_ns - reference;
        // Only the samples within 5σ of this pulse.
        let k0 = ((at - reach - origin) / ts).ceil().max(0.0);
        let k1 = ((at + reach - origin) / ts)
            .floor()
            .min(acc.len() as f64 - 1.0);
        if k1 < k0 {
            continue;
        }
        let g = p.gain * rot;
        // Both bounds lie in 0..acc.len() here.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (k0, k1) = (k0 as usize, k1 as usize);
        for (k, a) in acc.iter_mut().enumerate().take(k1 + 1).skip(k0) {
            let x = origin + k as f64 * ts - at;
            *a += g * (x * x * inv).exp();
        }
    }
}

/// The simulator as a live radio source: what the hosts of some devices would receive, released
/// as time passes. Every process of a site that runs the same scene (same seed) from the same
/// start time sees the same world, so one `SimRadio` per edge-node process, each for its own
/// device, agrees with one `SimRadio` for every device.
#[derive(Debug)]
pub struct SimRadio {
    sim: Simulator,
    device: Option<DeviceId>,
}

impl SimRadio {
    /// A source for `device`'s host, or for every device of the scene when `None`.
    pub fn new(scene: Scene, device: Option<DeviceId>) -> Result<Self, SceneError> {
        let sim = Simulator::new(scene)?;
        if let Some(d) = device {
            if !sim.radio_ids().contains(&d) {
                return Err(SceneError::Invalid {
                    key: "device".into(),
                    reason: format!("{d} is not a radio of the scene"),
                });
            }
        }
        Ok(Self { sim, device })
    }

    /// The simulator behind the source.
    pub fn simulator(&self) -> &Simulator {
        &self.sim
    }

    /// Hand `out` every radio event that happened before `elapsed` seconds since the shared
    /// start: CIRs the device received, ranges it initiated, its own odometry and IMU samples.
    /// Ground truth is not radio output and is left out.
    pub fn poll(&mut self, elapsed: f64, out: &mut impl FnMut(Event)) {
        let device = self.device;
        let mine = |id: DeviceId| device.is_none_or(|d| d == id);
        self.sim.run_until(elapsed, &mut |e| {
            let keep = match &e {
                Event::Cir(c) => mine(c.rx),
                Event::Range(r) => mine(r.a),
                Event::Odometry(o) => mine(o.device),
                Event::Imu(o) => mine(o.device),
                Event::Person(_) | Event::Tag(_) => false,
            };
            if keep {
                out(e);
            }
        });
    }
}
