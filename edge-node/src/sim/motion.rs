//! How people and tags move: trajectories as legs (walk, pause, drive, turn) generated lazily
//! from each mover's own random stream, and the body scatterers of a walking person.

use std::f64::consts::{PI, TAU};

use rand::RngExt;
use rand_pcg::Pcg64Mcg;

use super::scene::{
    distance_to_outline, point_in_polygon, PersonKind, PersonSpec, Posture, TagMotion, TagSpec,
};

/// One straight stretch (or a pause, when `from == to`) of a person's trajectory.
#[derive(Debug, Clone, Copy)]
struct Leg {
    t0: f64,
    t1: f64,
    from: [f64; 2],
    to: [f64; 2],
    /// Distance walked before this leg (drives the gait phase).
    s0: f64,
}

/// Where a person is and what they do at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PersonState {
    /// Position on the floor, metres.
    pub pos: [f64; 2],
    /// Velocity, m/s.
    pub vel: [f64; 2],
    /// Heading, radians.
    pub heading: f64,
    /// Walking (true) or standing/sitting still.
    pub moving: bool,
    /// Distance walked so far (gait phase).
    pub walked: f64,
    /// Posture.
    pub posture: Posture,
}

/// A person's trajectory.
#[derive(Debug, Clone)]
pub struct Person {
    spec: PersonSpec,
    rng: Pcg64Mcg,
    corners: Vec<[f64; 2]>,
    legs: Vec<Leg>,
    next_waypoint: usize,
    last_heading: f64,
    /// A carrier's path: the one of the tag they carry.
    carried: Option<HandPath>,
}

/// Keep walkers this far from walls, metres.
const WALL_MARGIN: f64 = 0.35;

impl Person {
    /// A person of the scene with its own random stream; a carrier with the spec of the tag
    /// they carry (`carried`; ignored for the other kinds).
    pub fn new(
        spec: PersonSpec,
        corners: Vec<[f64; 2]>,
        rng: Pcg64Mcg,
        carried: Option<&TagSpec>,
    ) -> Self {
        let carried = (spec.kind == PersonKind::Carrier)
            .then_some(carried)
            .flatten()
            .map(HandPath::new);
        let mut p = Self {
            spec,
            rng,
            corners,
            legs: Vec::new(),
            next_waypoint: 1,
            last_heading: 0.0,
            carried,
        };
        let start = match p.spec.kind {
            PersonKind::Walker => p.spec.start.unwrap_or_else(|| p.random_point()),
            PersonKind::Path => p.spec.waypoints[0],
            PersonKind::Still => p.spec.pos.unwrap_or([0.0, 0.0]),
            PersonKind::Carrier => p.carried.as_ref().map_or([0.0; 2], |h| h.path_at(0.0).pos),
        };
        p.legs.push(Leg {
            t0: f64::NEG_INFINITY,
            t1: 0.0,
            from: start,
            to: start,
            s0: 0.0,
        });
        p
    }

    /// The person's name.
    pub fn id(&self) -> &str {
        &self.spec.id
    }

    fn random_point(&mut self) -> [f64; 2] {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for c in &self.corners {
            for k in 0..2 {
                lo[k] = lo[k].min(c[k]);
                hi[k] = hi[k].max(c[k]);
            }
        }
        for _ in 0..1000 {
            let q = [
                self.rng.random_range(lo[0]..hi[0]),
                self.rng.random_range(lo[1]..hi[1]),
            ];
            let clear = distance_to_outline(q, &self.corners) >= WALL_MARGIN;
            if point_in_polygon(q, &self.corners) && clear {
                return q;
            }
        }
        // A room too small for the margin: its first corner's neighbourhood will do.
        self.corners[0]
    }

    fn extend(&mut self) {
        let last = *self.legs.last().unwrap_or(&Leg {
            t0: 0.0,
            t1: 0.0,
            from: [0.0; 2],
            to: [0.0; 2],
            s0: 0.0,
        });
        let here = last.to;
        let walked = last.s0 + dist(last.from, last.to);
        let was_pause = last.from == last.to;
        match self.spec.kind {
            // A carrier's position comes from the tag's path: `at` answers before it reads
            // or extends the legs, which keep the one leg at its start.
            PersonKind::Still | PersonKind::Carrier => {
                self.legs.push(Leg {
                    t0: last.t1,
                    t1: last.t1 + 3600.0,
                    from: here,
                    to: here,
                    s0: walked,
                });
            }
            PersonKind::Walker | PersonKind::Path => {
                let [lo, hi] = self.spec.pause_s;
                if !was_pause && hi > 0.0 {
                    let pause = if hi > lo {
                        self.rng.random_range(lo..hi)
                    } else {
                        lo
                    };
                    self.legs.push(Leg {
                        t0: last.t1,
                        t1: last.t1 + pause,
                        from: here,
                        to: here,
                        s0: walked,
                    });
                    return;
                }
                let target = if self.spec.kind == PersonKind::Walker {
                    self.random_point()
                } else {
                    let w = self.spec.waypoints[self.next_waypoint % self.spec.waypoints.len()];
                    self.next_waypoint += 1;
                    w
                };
                // Walkers vary their pace a little from leg to leg.
                let speed = self.spec.speed
                    * if self.spec.kind == PersonKind::Walker {
                        self.rng.random_range(0.85..1.15)
                    } else {
                        1.0
                    };
                let d = dist(here, target).max(1e-3);
                self.legs.push(Leg {
                    t0: last.t1,
                    t1: last.t1 + d / speed,
                    from: here,
                    to: target,
                    s0: walked,
                });
            }
        }
    }

    /// State at time `t` (seconds, ≥ 0). Queries may go back in time within the trajectory.
    pub fn at(&mut self, t: f64) -> PersonState {
        if let Some(h) = &self.carried {
            let s = h.path_at(t);
            let speed = s.vel[0].hypot(s.vel[1]);
            // The path's speed varies little about the tag's nominal speed (one segment per
            // mean leg / speed): the gait's phase follows the nominal distance.
            return PersonState {
                pos: s.pos,
                vel: s.vel,
                heading: s.vel[1].atan2(s.vel[0]),
                moving: speed > 1e-3,
                walked: h.speed * t,
                posture: self.spec.posture,
            };
        }
        while self.legs.last().is_some_and(|l| l.t1 <= t) {
            self.extend();
        }
        let i = self
            .legs
            .partition_point(|l| l.t1 <= t)
            .min(self.legs.len() - 1);
        let leg = self.legs[i];
        let moving = leg.from != leg.to;
        let u = if moving {
            ((t - leg.t0) / (leg.t1 - leg.t0)).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let pos = [
            leg.from[0] + u * (leg.to[0] - leg.from[0]),
            leg.from[1] + u * (leg.to[1] - leg.from[1]),
        ];
        let (vel, heading) = if moving {
            let dt = leg.t1 - leg.t0;
            let v = [
                (leg.to[0] - leg.from[0]) / dt,
                (leg.to[1] - leg.from[1]) / dt,
            ];
            self.last_heading = v[1].atan2(v[0]);
            (v, self.last_heading)
        } else {
            ([0.0; 2], self.last_heading)
        };
        let walked = leg.s0 + u * dist(leg.from, leg.to);
        PersonState {
            pos,
            vel,
            heading,
            moving,
            walked,
            posture: self.spec.posture,
        }
    }

    /// Drop legs that ended before `t` (queries earlier than `t` are no longer possible).
    pub fn forget_before(&mut self, t: f64) {
        let keep_from = self.legs.partition_point(|l| l.t1 < t).saturating_sub(1);
        if keep_from > 0 {
            self.legs.drain(..keep_from);
        }
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// A point reflector on a body: position (metres) and bistatic reflectivity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyPoint {
    /// Position, metres.
    pub pos: [f64; 3],
    /// Reflectivity (see `Scatterer::reflectivity`).
    pub reflectivity: f64,
}

/// Stride length (two steps), metres: one gait cycle per stride.
const STRIDE_M: f64 = 1.4;

/// The body as six scatterers — torso, head, two arms, two legs — moved by the gait while
/// walking and by breathing and sway always. `t` drives breathing.
pub fn body(s: &PersonState, t: f64) -> [BodyPoint; 6] {
    let (ch, sh) = (s.heading.cos(), s.heading.sin());
    // Forward and left unit vectors.
    let fwd = [ch, sh];
    let left = [-sh, ch];
    let gait = TAU * s.walked / STRIDE_M;
    let m = if s.moving { 1.0 } else { 0.0 };
    let sitting = s.posture == Posture::Sitting;
    // Breathing (≈ 4 mm of chest motion at 0.25 Hz) and a slow sway when still.
    let breath = 0.004 * (TAU * 0.25 * t).sin();
    let sway = (1.0 - m) * 0.005 * (TAU * 0.2 * t + 1.0).sin();
    let at = |f: f64, l: f64, z: f64| {
        [
            s.pos[0] + f * fwd[0] + l * left[0],
            s.pos[1] + f * fwd[1] + l * left[1],
            z,
        ]
    };
    let bob = m * 0.02 * (2.0 * gait).sin().abs();
    let torso_z = if sitting { 0.85 } else { 1.25 } + bob;
    let head_z = if sitting { 1.2 } else { 1.65 } + bob;
    let arm = m * 0.25;
    let leg = m * 0.3;
    let (leg_z, leg_r) = if sitting { (0.45, 0.04) } else { (0.45, 0.05) };
    // In sitting posture the legs point forward, still.
    let leg_f = if sitting { 0.35 } else { 0.0 };
    [
        BodyPoint {
            pos: at(breath + sway, 0.0, torso_z),
            reflectivity: 0.15,
        },
        BodyPoint {
            pos: at(sway, 0.0, head_z),
            reflectivity: 0.04,
        },
        BodyPoint {
            pos: at(arm * gait.sin(), 0.2, torso_z - 0.25),
            reflectivity: 0.035,
        },
        BodyPoint {
            pos: at(arm * (gait + PI).sin(), -0.2, torso_z - 0.25),
            reflectivity: 0.035,
        },
        BodyPoint {
            pos: at(leg_f + leg * (gait + PI).sin(), 0.1, leg_z),
            reflectivity: leg_r,
        },
        BodyPoint {
            pos: at(leg_f + leg * gait.sin(), -0.1, leg_z),
            reflectivity: leg_r,
        },
    ]
}

/// Radius of the body cylinder that shadows a line of sight, metres.
pub const BODY_RADIUS: f64 = 0.22;

/// Height of the body cylinder, metres.
pub fn body_height(p: Posture) -> f64 {
    if p == Posture::Sitting {
        1.3
    } else {
        1.8
    }
}

/// One stretch of a robot's path: a straight drive or a turn on the spot.
#[derive(Debug, Clone, Copy)]
enum TagLeg {
    Drive {
        t0: f64,
        t1: f64,
        from: [f64; 2],
        to: [f64; 2],
        heading: f64,
    },
    Turn {
        t0: f64,
        t1: f64,
        pos: [f64; 2],
        from: f64,
        to: f64,
    },
}

impl TagLeg {
    fn t1(&self) -> f64 {
        match *self {
            TagLeg::Drive { t1, .. } | TagLeg::Turn { t1, .. } => t1,
        }
    }
}

/// Pose of a tag.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagPose {
    /// Position, metres.
    pub pos: [f64; 2],
    /// Heading, radians.
    pub heading: f64,
}

/// A hand-held or flying tag's motion at one instant, in the room's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HandState {
    /// Position, metres.
    pub pos: [f64; 2],
    /// Velocity, m/s.
    pub vel: [f64; 2],
    /// Acceleration, m/s².
    pub acc: [f64; 2],
    /// Height of its antenna, m.
    pub z: f64,
    /// Vertical velocity, m/s.
    pub vz: f64,
    /// Vertical acceleration, m/s².
    pub az: f64,
    /// Where the tag points (its x axis), radians, unwrapped.
    pub heading: f64,
    /// Its rate of turn, rad/s.
    pub yaw_rate: f64,
    /// Roll about its x axis, rad (Z-Y-X Euler angles: yaw `heading`, then pitch, then roll).
    pub roll: f64,
    /// Pitch about its y axis, rad.
    pub pitch: f64,
    /// Roll rate, rad/s.
    pub roll_rate: f64,
    /// Pitch rate, rad/s.
    pub pitch_rate: f64,
}

impl HandState {
    /// The tag's frame in the room's: columns its x, y and z axes (R = R_z(heading)·R_y(pitch)·R_x(roll)).
    pub fn rotation(&self) -> [[f64; 3]; 3] {
        cirrus_protocol::capture::attitude_matrix([self.roll, self.pitch, self.heading])
    }

    /// Angular rate in the tag's own frame (what a gyroscope reads), rad/s.
    pub fn body_rate(&self) -> [f64; 3] {
        let (sr, cr) = self.roll.sin_cos();
        let (sp, cp) = self.pitch.sin_cos();
        let (dr, dp, dy) = (self.roll_rate, self.pitch_rate, self.yaw_rate);
        [
            dr - dy * sp,
            dp * cr + dy * sr * cp,
            -dp * sr + dy * cr * cp,
        ]
    }
}

/// Periods of a hand-held tag's roll and pitch, s.
const ROLL_PERIOD_S: f64 = 4.3;
const PITCH_PERIOD_S: f64 = 6.1;

/// Period of a hand-held tag's sway about the walking direction, s.
const SWAY_PERIOD_S: f64 = 7.0;

/// Period of a hand-held tag's rise and fall (`height_swing_m`), s.
pub const HEIGHT_PERIOD_S: f64 = 5.7;

/// The smooth path of a hand-held tag: a looped uniform cubic B-spline over the waypoints
/// (continuous acceleration, so an IMU sees no impulses).
#[derive(Debug, Clone)]
struct HandPath {
    ctrl: Vec<[f64; 2]>,
    seg_s: f64,
    /// The nominal speed, m/s.
    speed: f64,
    sway: f64,
    tilt: f64,
    height: f64,
    swing: f64,
    /// A flying tag's steady rate of yaw, rad/s (`None`: carried by hand, pointed along the
    /// path).
    yaw_rate: Option<f64>,
}

/// The step of the central differences that give a flying tag's roll and pitch rates, s.
const TILT_RATE_STEP_S: f64 = 1e-4;

impl HandPath {
    fn new(spec: &TagSpec) -> Self {
        let n = spec.waypoints.len();
        let mean_leg = (0..n)
            .map(|i| dist(spec.waypoints[i], spec.waypoints[(i + 1) % n]))
            .sum::<f64>()
            / n as f64;
        Self {
            ctrl: spec.waypoints.clone(),
            seg_s: mean_leg / spec.speed,
            speed: spec.speed,
            sway: spec.sway_rad,
            tilt: spec.tilt_rad,
            height: spec.height,
            swing: spec.height_swing_m,
            yaw_rate: (spec.motion == TagMotion::Flying).then_some(spec.turn_rate),
        }
    }

    /// The state at `t`; a flying tag tilted along its thrust.
    fn at(&self, t: f64) -> HandState {
        let mut s = self.path_at(t);
        if self.yaw_rate.is_some() {
            let h = TILT_RATE_STEP_S;
            let ([r0, p0], [r1, p1]) = (
                Self::thrust_tilt(&self.path_at(t - h)),
                Self::thrust_tilt(&self.path_at(t + h)),
            );
            [s.roll, s.pitch] = Self::thrust_tilt(&s);
            s.roll_rate = (r1 - r0) / (2.0 * h);
            s.pitch_rate = (p1 - p0) / (2.0 * h);
        }
        s
    }

    /// Roll and pitch (Z-Y-X, under `s.heading`) that put the tag's z axis along the specific
    /// force p̈ + g: R·e_z = R_z(ψ)·(cos φ sin θ, −sin φ, cos φ cos θ).
    fn thrust_tilt(s: &HandState) -> [f64; 2] {
        let (sn, cs) = s.heading.sin_cos();
        let f = [
            cs * s.acc[0] + sn * s.acc[1],
            -sn * s.acc[0] + cs * s.acc[1],
            s.az + super::GRAVITY_M_S2,
        ];
        [(-f[1]).atan2(f[0].hypot(f[2])), f[0].atan2(f[2])]
    }

    /// The state at `t` along the path, rolled and pitched by the hand's sway.
    fn path_at(&self, t: f64) -> HandState {
        let n = self.ctrl.len();
        let s = (t / self.seg_s).rem_euclid(n as f64);
        // In [0, n): the segment index is exact.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let i = (s.floor() as usize).min(n - 1);
        let u = s - i as f64;
        let (u2, u3) = (u * u, u * u * u);
        let w = [
            (1.0 - u).powi(3) / 6.0,
            (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0,
            (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0,
            u3 / 6.0,
        ];
        let d = 1.0 / self.seg_s;
        let dw = [
            -0.5 * (1.0 - u).powi(2) * d,
            (1.5 * u2 - 2.0 * u) * d,
            (-1.5 * u2 + u + 0.5) * d,
            0.5 * u2 * d,
        ];
        let dd = d * d;
        let ddw = [
            (1.0 - u) * dd,
            (3.0 * u - 2.0) * dd,
            (1.0 - 3.0 * u) * dd,
            u * dd,
        ];
        let (mut pos, mut vel, mut acc) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        for k in 0..4 {
            let c = self.ctrl[(i + k) % n];
            for a in 0..2 {
                pos[a] += w[k] * c[a];
                vel[a] += dw[k] * c[a];
                acc[a] += ddw[k] * c[a];
            }
        }
        let v2 = vel[0] * vel[0] + vel[1] * vel[1];
        let (travel, turn) = if v2 > 1e-12 {
            (
                vel[1].atan2(vel[0]),
                (vel[0] * acc[1] - vel[1] * acc[0]) / v2,
            )
        } else {
            (0.0, 0.0)
        };
        let omega = TAU / SWAY_PERIOD_S;
        let (wr, wp) = (TAU / ROLL_PERIOD_S, TAU / PITCH_PERIOD_S);
        let (roll_amp, pitch_amp) = (self.tilt, 0.8 * self.tilt);
        let wz = TAU / HEIGHT_PERIOD_S;
        let (sz, cz) = (wz * t).sin_cos();
        HandState {
            pos,
            vel,
            acc,
            z: self.height + self.swing * sz,
            vz: self.swing * wz * cz,
            az: -self.swing * wz * wz * sz,
            heading: self.yaw_rate.map_or(travel, |w| w * t) + self.sway * (omega * t).sin(),
            yaw_rate: self.yaw_rate.unwrap_or(turn) + self.sway * omega * (omega * t).cos(),
            roll: roll_amp * (wr * t).sin(),
            pitch: pitch_amp * (wp * t + 1.0).sin(),
            roll_rate: roll_amp * wr * (wr * t).cos(),
            pitch_rate: pitch_amp * wp * (wp * t + 1.0).cos(),
        }
    }
}

/// A tag's carrier: a differential-drive robot (drives straight between waypoints, turns on
/// the spot at each), a hand or a multirotor (a smooth path, [`TagMotion::HandHeld`],
/// [`TagMotion::Flying`]).
#[derive(Debug, Clone)]
pub struct Robot {
    spec: TagSpec,
    legs: Vec<TagLeg>,
    next: usize,
    hand: Option<HandPath>,
}

/// `a` wrapped into [−π, π).
pub(crate) fn wrap_angle(a: f64) -> f64 {
    (a + PI).rem_euclid(TAU) - PI
}

impl Robot {
    /// The robot of a tag spec, starting at its first waypoint facing the second.
    pub fn new(spec: TagSpec) -> Self {
        let (a, b) = (spec.waypoints[0], spec.waypoints[1]);
        let h = (b[1] - a[1]).atan2(b[0] - a[0]);
        let legs = vec![TagLeg::Turn {
            t0: f64::NEG_INFINITY,
            t1: 0.0,
            pos: a,
            from: h,
            to: h,
        }];
        let hand = spec.has_imu().then(|| HandPath::new(&spec));
        Self {
            spec,
            legs,
            next: 1,
            hand,
        }
    }

    /// A hand-held or flying tag's motion at `t` (`None` for a robot).
    pub fn hand_state(&self, t: f64) -> Option<HandState> {
        self.hand.as_ref().map(|h| h.at(t))
    }

    /// The tag's id.
    pub fn id(&self) -> u16 {
        self.spec.id
    }

    /// Height of the tag's antenna at `t`, m: the spec's, or a hand-held tag's as it is
    /// raised and lowered.
    pub fn height(&self, t: f64) -> f64 {
        self.hand
            .as_ref()
            .map_or(self.spec.height, |h| h.path_at(t).z)
    }

    /// The spec.
    pub fn spec(&self) -> &TagSpec {
        &self.spec
    }

    fn extend(&mut self) {
        let last = *self.legs.last().expect("a robot always has a leg");
        let n = self.spec.waypoints.len();
        match last {
            TagLeg::Turn {
                t1,
                pos,
                to: heading,
                ..
            } => {
                let target = self.spec.waypoints[self.next % n];
                self.next += 1;
                let d = dist(pos, target);
                self.legs.push(TagLeg::Drive {
                    t0: t1,
                    t1: t1 + d / self.spec.speed,
                    from: pos,
                    to: target,
                    heading,
                });
            }
            TagLeg::Drive {
                t1, to, heading, ..
            } => {
                let target = self.spec.waypoints[self.next % n];
                let want = (target[1] - to[1]).atan2(target[0] - to[0]);
                let turn = wrap_angle(want - heading);
                self.legs.push(TagLeg::Turn {
                    t0: t1,
                    t1: t1 + turn.abs() / self.spec.turn_rate,
                    pos: to,
                    from: heading,
                    to: heading + turn,
                });
            }
        }
    }

    /// Pose at time `t` ≥ 0.
    pub fn at(&mut self, t: f64) -> TagPose {
        if let Some(h) = &self.hand {
            let s = h.path_at(t);
            return TagPose {
                pos: s.pos,
                heading: wrap_angle(s.heading),
            };
        }
        while self.legs.last().is_some_and(|l| l.t1() <= t) {
            self.extend();
        }
        let i = self
            .legs
            .partition_point(|l| l.t1() <= t)
            .min(self.legs.len() - 1);
        match self.legs[i] {
            TagLeg::Drive {
                t0,
                t1,
                from,
                to,
                heading,
            } => {
                let u = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
                TagPose {
                    pos: [
                        from[0] + u * (to[0] - from[0]),
                        from[1] + u * (to[1] - from[1]),
                    ],
                    heading: wrap_angle(heading),
                }
            }
            TagLeg::Turn {
                t0,
                t1,
                pos,
                from,
                to,
            } => {
                let u = if t1 > t0 {
                    ((t - t0) / (t1 - t0)).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                TagPose {
                    pos,
                    heading: wrap_angle(from + u * (to - from)),
                }
            }
        }
    }

    /// Distance driven and heading turned between `t0` and `t1` (the true odometry).
    pub fn motion_between(&mut self, t0: f64, t1: f64) -> (f64, f64) {
        let a = self.at(t0);
        let b = self.at(t1);
        // Legs are either straight or on the spot, and an odometry interval is short, so the
        // chord is the distance driven (exact unless the interval spans a corner).
        (dist(a.pos, b.pos), wrap_angle(b.heading - a.heading))
    }

    /// Drop legs that ended before `t`.
    pub fn forget_before(&mut self, t: f64) {
        let keep_from = self.legs.partition_point(|l| l.t1() < t).saturating_sub(1);
        if keep_from > 0 {
            self.legs.drain(..keep_from);
        }
    }
}
