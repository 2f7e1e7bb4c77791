//! The tag particle filter of thesis P4 §6.2: the pose (x, y, θ) of a tag — a robot vacuum, a
//! hand-held device — from angle-of-arrival distributions, ranges to anchors and wheel
//! odometry.
//!
//! - **Process** (at the 15 ms odometry period): a random walk (eq. 4.14–4.17,
//!   Σ = diag((12 mm)², (12 mm)², (5.4°)²) per step), or the odometry model (eq. 4.18–4.21:
//!   x += cos θ·Δp, y += sin θ·Δp, θ += Δθ, Σ = diag((2 mm)², (2 mm)², (1.5°)²) per step).
//!   A gap of k steps adds k steps' noise.
//! - **AOA update** (eq. 4.23–4.24): each particle is weighted by the network's probability
//!   of the angle at which it would see the anchor, atan2(y_A − y, x_A − x) − θ.
//! - **Range update** (eq. 4.25–4.26): N(‖p − p_A‖ | r_meas, σ²); with a range model
//!   (thesis P1/P2, [`RangeExpectation`]) N(μ(x) | r_meas, σ(x)²), where the model's mean
//!   and standard deviation depend on the particle's pose, so a range the model is unsure
//!   of for that pose weighs less.
//! - After every update the particles are resampled (systematic); the estimate is the mean
//!   position and the circular mean heading.
//!
//! A plain state machine: measurements and the random generator come in, nothing else.

use std::f64::consts::{PI, TAU};

use rand::{Rng, RngExt};
use rand_distr::{Distribution, StandardNormal};

use crate::aoa::dist::bin_of;
use crate::thesis_tracker::{systematic_resample, Area};

/// How particles move between measurements.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Process {
    /// Eq. 4.14–4.17: noise only; odometry is ignored.
    RandomWalk,
    /// Eq. 4.18–4.21: pushed by wheel odometry.
    Odometry,
}

/// Parameters: thesis P4 §6.2's, except that by default the AOA evidence is metered — 10 full
/// updates' worth a second, however many CIRs arrive, each distribution mixed with 30 % of a
/// uniform one — and particles are resampled only when the effective size halves
/// ([`TagParams::thesis`] is the thesis exactly). The tag hears hundreds of CIRs a second from
/// five anchors, and a network's mistakes repeat from one CIR to the next: multiplied in as if
/// independent (the thesis), they collapse the cloud onto whatever the first confident mistake
/// favoured. Figures: `cargo bench -p cirrus-tests --bench aoa`, docs/aoa.md.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagParams {
    /// Particles (thesis: 1000).
    pub particles: usize,
    /// The process model.
    pub process: Process,
    /// Process step, s (thesis: 15 ms, the wheel encoders' period).
    pub step_s: f64,
    /// Random-walk noise per step: x, y (m), θ (rad) (eq. 4.17).
    pub walk_sigma: [f64; 3],
    /// Odometry-model noise per step (eq. 4.21).
    pub odometry_sigma: [f64; 3],
    /// Use angle-of-arrival updates.
    pub use_aoa: bool,
    /// Use range updates.
    pub use_range: bool,
    /// Resample when the effective sample size falls below this share of the particles
    /// (thesis: after every update, i.e. 1; weights otherwise carry over between updates).
    pub resample_below: f64,
    /// Share of a uniform distribution mixed into every AOA distribution, so that one wrong
    /// but confident distribution cannot empty the right part of the cloud (thesis: 0).
    pub aoa_floor: f64,
    /// Exponent of every AOA likelihood (thesis: 1), when `aoa_evidence_hz` is `None`.
    /// Consecutive CIRs of one anchor seen from nearly the same pose are far from
    /// independent; an exponent below 1 keeps the filter from counting the same evidence
    /// hundreds of times a second.
    pub aoa_tempering: f64,
    /// Full AOA updates' worth of evidence per second, however many CIRs arrive: each AOA
    /// likelihood's exponent is this times the time since the previous AOA update (at most
    /// 1). `None`: `aoa_tempering` for every update.
    pub aoa_evidence_hz: Option<f64>,
    /// Exponent of every range likelihood given by a range model (the whole density,
    /// N(r | μ(x), σ(x)²)^κ). The model's σ is the spread of one range (3–6 cm on the simulated
    /// vacuum), but a hundred ranges a second multiplied in as independent collapse the cloud
    /// and lose the heading; without a model the filter's fixed `std_m` (0.1 m) plays that
    /// part. Figures: docs/range-model.md.
    pub range_model_tempering: f64,
    /// The range model is used only from this long after the filter's first input, s, and
    /// then only while the cloud's heading is known to within
    /// `range_model_max_heading_std_rad`; otherwise ranges weigh as without a model. From
    /// particles spread over the room the cloud settles on some heading within 0.1 s, before
    /// any motion could show which (ranges alone do not see it), and the motion corrects it
    /// over the next seconds; the model's bias depends on the heading, and used that early it
    /// held a wrong heading in some runs (the tag then drove off the map).
    pub range_model_after_s: f64,
    /// See `range_model_after_s`.
    pub range_model_max_heading_std_rad: f64,
}

impl Default for TagParams {
    fn default() -> Self {
        let deg = PI / 180.0;
        Self {
            particles: 1000,
            process: Process::Odometry,
            step_s: 0.015,
            walk_sigma: [0.012, 0.012, 5.4 * deg],
            odometry_sigma: [0.002, 0.002, 1.5 * deg],
            use_aoa: true,
            use_range: true,
            resample_below: 0.5,
            aoa_floor: 0.3,
            aoa_tempering: 1.0,
            aoa_evidence_hz: Some(10.0),
            range_model_tempering: 0.05,
            range_model_after_s: 5.0,
            range_model_max_heading_std_rad: 20f64.to_radians(),
        }
    }
}

impl TagParams {
    /// Thesis P4 §6.2 exactly: every likelihood as is, resampling after every update.
    pub fn thesis() -> Self {
        Self {
            resample_below: 1.0,
            aoa_tempering: 1.0,
            aoa_evidence_hz: None,
            aoa_floor: 0.0,
            ..Self::default()
        }
    }
}

/// A measurement or input of the filter.
#[derive(Debug, Clone, Copy)]
pub enum TagInput<'a> {
    /// Wheel odometry over the `dt_s` ending at `t`.
    Odometry {
        /// End of the interval, s.
        t: f64,
        /// Distance travelled, m.
        dp_m: f64,
        /// Heading change, rad.
        dtheta_rad: f64,
        /// Interval length, s.
        dt_s: f64,
    },
    /// The network's distribution of the angle of arrival of a signal from `anchor`.
    Aoa {
        /// Reception time, s.
        t: f64,
        /// The transmitting anchor's position.
        anchor: [f64; 2],
        /// Probabilities over [0, 2π), summing to 1.
        dist: &'a [f32],
    },
    /// A range to `anchor`.
    Range {
        /// Measurement time, s.
        t: f64,
        /// The anchor's position.
        anchor: [f64; 2],
        /// Measured range, m.
        range_m: f64,
        /// Its standard deviation, m.
        std_m: f64,
        /// Height of the anchor's antenna above the tag's, m: the range is measured in 3-D,
        /// the filter's state is 2-D.
        height_m: f64,
        /// The range model of this tag–anchor pair; `None`: the geometric range with `std_m`.
        model: Option<&'a dyn RangeExpectation>,
    },
}

/// A pose-dependent range model for one tag–anchor pair (thesis P1/P2): the range a tag at
/// `pose` (x, y, heading) should measure, and that measurement's standard deviation.
pub trait RangeExpectation: std::fmt::Debug {
    /// (expected range, standard deviation), m, with the tag's antenna `raised_m` above the
    /// height the pair was set up for (0 for a tag held at it; the range + IMU filter's
    /// estimated height, [`crate::imu_tag_filter::ImuHeightParams`]).
    fn expect(&self, pose: [f64; 3], raised_m: f64) -> (f64, f64);
}

/// The filter's estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TagEstimate {
    /// Time of the latest input, s.
    pub t: f64,
    /// Position, m: the particles' mean ([`crate::imu_tag_filter`]: its best hypothesis').
    pub x: f64,
    /// …
    pub y: f64,
    /// Heading, rad in (−π, π]: the particles' circular mean (the best hypothesis').
    pub heading: f64,
    /// Standard deviation of the position (root of the covariance's trace), m.
    pub pos_std_m: f64,
    /// Circular standard deviation of the heading, rad.
    pub heading_std_rad: f64,
    /// Where the filter estimates the height ([`crate::imu_tag_filter::ImuHeightParams`]):
    /// the antenna's height above the one its ranges are given for, m; `None` where it is
    /// held there.
    pub raised_m: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Pose {
    x: f64,
    y: f64,
    th: f64,
}

/// The tag filter.
#[derive(Debug, Clone)]
pub struct TagTracker {
    p: TagParams,
    area: Area,
    particles: Vec<Pose>,
    weights: Vec<f64>,
    scratch: Vec<usize>,
    /// Reused buffers of `weigh`: each particle's likelihood, the resampled particles.
    likes: Vec<f64>,
    spare: Vec<Pose>,
    /// Time up to which the process has run.
    t: Option<f64>,
    /// Time of the latest AOA update.
    last_aoa: Option<f64>,
    /// Time of the first input.
    started: Option<f64>,
    /// Updates skipped because no particle had any likelihood.
    pub degenerate: u64,
}

impl TagTracker {
    /// Particles uniform over `area` with uniform headings (thesis P4 §6.2.4, step 1).
    pub fn new(p: TagParams, area: Area, rng: &mut impl Rng) -> Self {
        let particles = (0..p.particles)
            .map(|_| Pose {
                x: rng.random_range(area.min[0]..=area.max[0]),
                y: rng.random_range(area.min[1]..=area.max[1]),
                th: rng.random_range(-PI..PI),
            })
            .collect();
        Self {
            weights: vec![1.0 / p.particles.max(1) as f64; p.particles],
            p,
            area,
            particles,
            scratch: Vec::new(),
            likes: Vec::new(),
            spare: Vec::new(),
            t: None,
            last_aoa: None,
            started: None,
            degenerate: 0,
        }
    }

    /// The parameters.
    pub fn params(&self) -> &TagParams {
        &self.p
    }

    /// Particle poses (x, y, θ), for display.
    pub fn particles(&self) -> impl Iterator<Item = [f64; 3]> + '_ {
        self.particles.iter().map(|q| [q.x, q.y, q.th])
    }

    /// Feed one input; the estimate after it.
    pub fn update(&mut self, input: TagInput<'_>, rng: &mut impl Rng) -> TagEstimate {
        let t_in = match input {
            TagInput::Odometry { t, .. } | TagInput::Aoa { t, .. } | TagInput::Range { t, .. } => t,
        };
        if self.started.is_none() && t_in.is_finite() {
            self.started = Some(t_in);
        }
        match input {
            TagInput::Odometry {
                t,
                dp_m,
                dtheta_rad,
                dt_s,
            } => {
                if self.p.process == Process::Odometry && dp_m.is_finite() && dtheta_rad.is_finite()
                {
                    let steps = (dt_s / self.p.step_s).max(1.0);
                    let s = self.p.odometry_sigma.map(|v| v * steps.sqrt());
                    for q in &mut self.particles {
                        q.x += q.th.cos() * dp_m + s[0] * n(rng);
                        q.y += q.th.sin() * dp_m + s[1] * n(rng);
                        q.th = wrap_pi(q.th + dtheta_rad + s[2] * n(rng));
                    }
                    self.t = Some(self.t.map_or(t, |t0| t0.max(t)));
                } else {
                    self.advance(t, rng);
                }
            }
            TagInput::Aoa { t, anchor, dist } => {
                self.advance(t, rng);
                if self.p.use_aoa && !dist.is_empty() {
                    let nb = dist.len();
                    let floor = self.p.aoa_floor.clamp(0.0, 1.0);
                    let uniform = 1.0 / nb as f64;
                    let kappa = match self.p.aoa_evidence_hz {
                        Some(hz) => {
                            let dt = self.last_aoa.map_or(self.p.step_s, |l| (t - l).max(0.0));
                            (hz * dt).min(1.0)
                        }
                        None => self.p.aoa_tempering,
                    };
                    self.last_aoa = Some(self.last_aoa.map_or(t, |l| l.max(t)));
                    self.weigh(rng, |q| {
                        let alpha = (anchor[1] - q.y).atan2(anchor[0] - q.x) - q.th;
                        let l =
                            (1.0 - floor) * f64::from(dist[bin_of(alpha, nb)]) + floor * uniform;
                        if kappa == 1.0 {
                            l
                        } else {
                            l.powf(kappa)
                        }
                    });
                }
            }
            TagInput::Range {
                t,
                anchor,
                range_m,
                std_m,
                height_m,
                model,
            } => {
                self.advance(t, rng);
                let usable = self.p.use_range && range_m.is_finite() && height_m.is_finite();
                let kappa = self.p.range_model_tempering;
                let settled = self
                    .started
                    .is_some_and(|t0| t - t0 >= self.p.range_model_after_s);
                let model = model.filter(|_| {
                    settled
                        && self.estimate().heading_std_rad < self.p.range_model_max_heading_std_rad
                });
                match model {
                    Some(m) if usable => self.weigh(rng, |q| {
                        // The density, not just the exponent: σ differs between particles.
                        let (mu, s) = m.expect([q.x, q.y, q.th], 0.0);
                        let log_density = -(mu - range_m).powi(2) / (2.0 * s * s) - s.ln();
                        (kappa * log_density).exp()
                    }),
                    None if usable && std_m > 0.0 => {
                        let inv = 1.0 / (2.0 * std_m * std_m);
                        self.weigh(rng, |q| {
                            let r = (q.x - anchor[0]).hypot(q.y - anchor[1]).hypot(height_m);
                            (-(r - range_m).powi(2) * inv).exp()
                        });
                    }
                    _ => {}
                }
            }
        }
        self.estimate()
    }

    /// Run the process up to `t`: the random walk adds its noise per elapsed step; the
    /// odometry model waits for odometry (between two odometry records nothing moves).
    fn advance(&mut self, t: f64, rng: &mut impl Rng) {
        if !t.is_finite() {
            return;
        }
        let Some(t0) = self.t else {
            self.t = Some(t);
            return;
        };
        if t <= t0 {
            return;
        }
        if self.p.process == Process::RandomWalk {
            let steps = ((t - t0) / self.p.step_s).floor();
            if steps < 1.0 {
                return;
            }
            let s = self.p.walk_sigma.map(|v| v * steps.sqrt());
            for q in &mut self.particles {
                q.x += s[0] * n(rng);
                q.y += s[1] * n(rng);
                q.th = wrap_pi(q.th + s[2] * n(rng));
            }
            self.t = Some(t0 + steps * self.p.step_s);
        } else {
            self.t = Some(t);
        }
    }

    /// Multiply every particle's weight by `lik`, normalise, and resample when the effective
    /// sample size fell below `resample_below` of the particles; skipped (and counted) when
    /// no particle has any likelihood.
    fn weigh(&mut self, rng: &mut impl Rng, lik: impl Fn(&Pose) -> f64) {
        // Likelihoods first, so that a degenerate update leaves the weights untouched.
        self.likes.clear();
        self.likes.extend(self.particles.iter().map(|q| {
            let l = lik(q);
            if l.is_finite() && l > 0.0 {
                l
            } else {
                0.0
            }
        }));
        let total: f64 = self
            .weights
            .iter()
            .zip(&self.likes)
            .map(|(w, l)| w * l)
            .sum();
        if !(total.is_finite() && total > 0.0) {
            self.degenerate += 1;
            return;
        }
        let mut sq = 0.0;
        for (w, l) in self.weights.iter_mut().zip(&self.likes) {
            *w = *w * l / total;
            sq += *w * *w;
        }
        let n = self.particles.len() as f64;
        if 1.0 / sq < self.p.resample_below * n || self.p.resample_below >= 1.0 {
            systematic_resample(&self.weights, rng.random::<f64>(), &mut self.scratch);
            self.spare.clear();
            self.spare
                .extend(self.scratch.iter().map(|&i| self.particles[i]));
            std::mem::swap(&mut self.particles, &mut self.spare);
            self.weights.fill(1.0 / n);
        }
    }

    /// Weighted mean position and circular mean heading of the particles.
    pub fn estimate(&self) -> TagEstimate {
        let total: f64 = self.weights.iter().sum();
        let total = if total > 0.0 { total } else { 1.0 };
        let (mut sx, mut sy, mut sc, mut ss) = (0.0, 0.0, 0.0, 0.0);
        for (q, w) in self.particles.iter().zip(&self.weights) {
            let w = w / total;
            sx += w * q.x;
            sy += w * q.y;
            sc += w * q.th.cos();
            ss += w * q.th.sin();
        }
        let (x, y) = (sx, sy);
        let var: f64 = self
            .particles
            .iter()
            .zip(&self.weights)
            .map(|(q, w)| w / total * ((q.x - x).powi(2) + (q.y - y).powi(2)))
            .sum();
        let r = sc.hypot(ss).clamp(1e-12, 1.0);
        TagEstimate {
            t: self.t.unwrap_or(f64::NAN),
            x,
            y,
            heading: ss.atan2(sc),
            pos_std_m: var.sqrt(),
            heading_std_rad: (-2.0 * r.ln()).sqrt(),
            raised_m: None,
        }
    }

    /// Covariance of (x, y, θ) over the particles, θ's residuals taken about the circular mean.
    pub fn covariance(&self) -> [[f64; 3]; 3] {
        let e = self.estimate();
        let total: f64 = self.weights.iter().sum();
        let total = if total > 0.0 { total } else { 1.0 };
        let mut c = [[0.0; 3]; 3];
        for (q, w) in self.particles.iter().zip(&self.weights) {
            let r = [q.x - e.x, q.y - e.y, wrap_pi(q.th - e.heading)];
            for i in 0..3 {
                for j in 0..3 {
                    c[i][j] += w / total * r[i] * r[j];
                }
            }
        }
        c
    }

    /// The area the particles started in.
    pub fn area(&self) -> Area {
        self.area
    }
}

fn n(rng: &mut impl Rng) -> f64 {
    StandardNormal.sample(rng)
}

/// `a` wrapped into (−π, π].
pub fn wrap_pi(a: f64) -> f64 {
    let w = a.rem_euclid(TAU);
    if w > PI {
        w - TAU
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::aoa::dist::{bin_centre, N_BINS};
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    const ROOM: Area = Area {
        min: [0.0, 0.0],
        max: [4.2, 4.3],
    };
    const ANCHORS: [[f64; 2]; 5] = [[0.2, 0.2], [4.0, 0.2], [4.0, 4.1], [0.2, 4.1], [2.1, 4.1]];

    /// A sharp AOA distribution around `alpha` (a von Mises-like bump, κ large).
    #[allow(clippy::cast_possible_truncation)] // the network's distributions are f32
    fn bump(alpha: f64, width: f64) -> Vec<f32> {
        let mut p: Vec<f32> = (0..N_BINS)
            .map(|i| {
                let d = crate::aoa::dist::angle_error(bin_centre(i, N_BINS), alpha);
                (-(d / width).powi(2) / 2.0).exp() as f32 + 1e-4
            })
            .collect();
        let s: f32 = p.iter().sum();
        p.iter_mut().for_each(|x| *x /= s);
        p
    }

    /// A robot driving a square loop at 0.25 m/s: poses every 15 ms for `seconds`.
    fn drive(seconds: f64) -> Vec<(f64, [f64; 3])> {
        let mut out = Vec::new();
        let (mut x, mut y, mut th) = (1.0f64, 1.0f64, 0.0f64);
        let mut leg = 0.0;
        let mut t = 0.0;
        while t < seconds {
            out.push((t, [x, y, th]));
            t += 0.015;
            if leg < 2.0 {
                x += th.cos() * 0.25 * 0.015;
                y += th.sin() * 0.25 * 0.015;
                leg += 0.25 * 0.015;
            } else {
                th = wrap_pi(th + 0.015 * PI); // 90° in 0.5 s
                leg += 0.25 * 0.015;
                if leg >= 2.0 + 0.125 {
                    leg = 0.0;
                }
            }
        }
        out
    }

    fn run(p: TagParams, aoa: bool, range: bool, seed: u64) -> (f64, f64) {
        let mut rng = Pcg64Mcg::seed_from_u64(seed);
        let mut f = TagTracker::new(p, ROOM, &mut rng);
        let path = drive(40.0);
        let (mut se_pos, mut se_th, mut n) = (0.0, 0.0, 0);
        for (k, w) in path.windows(2).enumerate() {
            let ((_, a), (t, b)) = (w[0], w[1]);
            let dp = (b[0] - a[0]).hypot(b[1] - a[1]);
            f.update(
                TagInput::Odometry {
                    t,
                    dp_m: dp,
                    dtheta_rad: wrap_pi(b[2] - a[2]),
                    dt_s: 0.015,
                },
                &mut rng,
            );
            // One anchor in turn every 3 steps (≈ 22 Hz).
            if k % 3 == 0 {
                let anchor = ANCHORS[(k / 3) % ANCHORS.len()];
                if aoa {
                    let alpha = (anchor[1] - b[1]).atan2(anchor[0] - b[0]) - b[2];
                    let d = bump(alpha, 0.1);
                    f.update(
                        TagInput::Aoa {
                            t,
                            anchor,
                            dist: &d,
                        },
                        &mut rng,
                    );
                }
                if range {
                    let r = (anchor[0] - b[0]).hypot(anchor[1] - b[1]);
                    f.update(
                        TagInput::Range {
                            t,
                            anchor,
                            range_m: r,
                            std_m: 0.05,
                            height_m: 0.0,
                            model: None,
                        },
                        &mut rng,
                    );
                }
            }
            if t > 10.0 {
                let e = f.estimate();
                se_pos += (e.x - b[0]).powi(2) + (e.y - b[1]).powi(2);
                se_th += wrap_pi(e.heading - b[2]).powi(2);
                n += 1;
            }
        }
        ((se_pos / n as f64).sqrt(), (se_th / n as f64).sqrt())
    }

    #[test]
    fn expected_angle_by_hand() {
        // A particle at (1, 1) facing +y sees an anchor at (2, 1) at −90°, i.e. bin of 270°.
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let mut f = TagTracker::new(
            TagParams {
                particles: 2,
                ..TagParams::thesis()
            },
            ROOM,
            &mut rng,
        );
        f.particles = vec![
            Pose {
                x: 1.0,
                y: 1.0,
                th: PI / 2.0,
            },
            Pose {
                x: 3.0,
                y: 3.0,
                th: 0.0,
            },
        ];
        let mut d = vec![0.0f32; N_BINS];
        d[bin_of(1.5 * PI, N_BINS)] = 1.0;
        let e = f.update(
            TagInput::Aoa {
                t: 0.0,
                anchor: [2.0, 1.0],
                dist: &d,
            },
            &mut rng,
        );
        // Only the first particle had likelihood: both are it after resampling.
        assert_eq!((e.x, e.y), (1.0, 1.0));
        assert!((e.heading - PI / 2.0).abs() < 1e-12);
    }

    #[test]
    fn odometry_moves_particles_along_their_heading() {
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        let p = TagParams {
            particles: 500,
            odometry_sigma: [0.0; 3],
            ..TagParams::default()
        };
        let mut f = TagTracker::new(p, ROOM, &mut rng);
        let before: Vec<[f64; 3]> = f.particles().collect();
        f.update(
            TagInput::Odometry {
                t: 0.015,
                dp_m: 0.1,
                dtheta_rad: 0.2,
                dt_s: 0.015,
            },
            &mut rng,
        );
        for (a, b) in before.iter().zip(f.particles()) {
            assert!((b[0] - (a[0] + a[2].cos() * 0.1)).abs() < 1e-12);
            assert!((b[1] - (a[1] + a[2].sin() * 0.1)).abs() < 1e-12);
            assert!(wrap_pi(b[2] - a[2] - 0.2).abs() < 1e-12);
        }
    }

    #[test]
    fn range_update_concentrates_on_the_circle() {
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let mut f = TagTracker::new(TagParams::default(), ROOM, &mut rng);
        f.update(
            TagInput::Range {
                t: 0.0,
                anchor: [0.2, 0.2],
                range_m: 2.0,
                std_m: 0.05,
                height_m: 0.0,
                model: None,
            },
            &mut rng,
        );
        let within = on_circle(&f, 2.0);
        assert!(within > 950, "{within} of 1000 within 3σ");
    }

    /// Particles within 0.15 m (3σ of a 5 cm range) of the circle of radius `r` around the
    /// anchor at (0.2, 0.2).
    fn on_circle(f: &TagTracker, r: f64) -> usize {
        f.particles()
            .filter(|q| ((q[0] - 0.2).hypot(q[1] - 0.2) - r).abs() < 0.15)
            .count()
    }

    /// A range model that expects `bias` more than the geometric range from `anchor`, with
    /// standard deviation `std`.
    #[derive(Debug)]
    struct Biased {
        anchor: [f64; 2],
        bias: f64,
        std: f64,
    }

    impl RangeExpectation for Biased {
        fn expect(&self, pose: [f64; 3], _: f64) -> (f64, f64) {
            let r = (pose[0] - self.anchor[0]).hypot(pose[1] - self.anchor[1]);
            (r + self.bias, self.std)
        }
    }

    /// The defaults with the range model used from the first range, whatever the heading.
    fn ungated() -> TagParams {
        TagParams {
            range_model_after_s: 0.0,
            range_model_max_heading_std_rad: f64::INFINITY,
            ..TagParams::default()
        }
    }

    #[test]
    fn the_range_model_waits_for_the_filter_to_settle() {
        // A model expecting ranges 0.5 m long is ignored before 5 s and, after, while the
        // heading is unknown (a random walk from uniform headings): the 2 m range stays a 2 m
        // circle.
        let m = Biased {
            anchor: [0.2, 0.2],
            bias: 0.5,
            std: 0.05,
        };
        let p = TagParams {
            process: Process::RandomWalk,
            walk_sigma: [0.0, 0.0, 0.0],
            range_model_tempering: 1.0,
            ..TagParams::default()
        };
        for t in [0.0, 6.0] {
            let mut rng = Pcg64Mcg::seed_from_u64(7);
            let mut f = TagTracker::new(p, ROOM, &mut rng);
            f.update(
                TagInput::Odometry {
                    t: 0.0,
                    dp_m: 0.0,
                    dtheta_rad: 0.0,
                    dt_s: 0.015,
                },
                &mut rng,
            );
            f.update(
                TagInput::Range {
                    t,
                    anchor: [0.2, 0.2],
                    range_m: 2.0,
                    std_m: 0.05,
                    height_m: 0.0,
                    model: Some(&m),
                },
                &mut rng,
            );
            let near = on_circle(&f, 2.0);
            assert!(
                near > 950,
                "at {t} s: {near} of 1000 on the geometric circle"
            );
        }
    }

    #[test]
    fn a_range_model_moves_the_circle_by_its_bias() {
        // The model expects ranges 0.5 m long: a 2.5 m range puts the tag 2 m away.
        let mut rng = Pcg64Mcg::seed_from_u64(5);
        let p = TagParams {
            range_model_tempering: 1.0,
            ..ungated()
        };
        let mut f = TagTracker::new(p, ROOM, &mut rng);
        let m = Biased {
            anchor: [0.2, 0.2],
            bias: 0.5,
            std: 0.05,
        };
        f.update(
            TagInput::Range {
                t: 0.0,
                anchor: [0.2, 0.2],
                range_m: 2.5,
                std_m: 0.05,
                height_m: 0.0,
                model: Some(&m),
            },
            &mut rng,
        );
        let near = on_circle(&f, 2.0);
        assert!(near > 950, "{near} of 1000 within 3σ of the 2 m circle");
    }

    #[test]
    fn ranges_the_model_is_unsure_of_weigh_less() {
        // A tag standing at (1.5, 2.5); anchor 4's ranges are 0.6 m too long. A filter that
        // trusts every range equally is pulled off; one whose model knows anchor 4's ranges
        // are poor (std 1 m) stays close.
        let tag = [1.5, 2.5];
        let bad = 3;
        let run = |know: bool| {
            let mut rng = Pcg64Mcg::seed_from_u64(6);
            let p = TagParams {
                process: Process::RandomWalk,
                walk_sigma: [0.002, 0.002, 0.01],
                ..ungated()
            };
            let mut f = TagTracker::new(p, ROOM, &mut rng);
            let models: Vec<Biased> = ANCHORS[..4]
                .iter()
                .enumerate()
                .map(|(i, a)| Biased {
                    anchor: *a,
                    bias: 0.0,
                    std: if know && i == bad { 1.0 } else { 0.05 },
                })
                .collect();
            for k in 0..400 {
                let i = k % 4;
                let a = ANCHORS[i];
                let r = (tag[0] - a[0]).hypot(tag[1] - a[1])
                    + if i == bad { 0.6 } else { 0.0 }
                    + 0.03 * n(&mut rng);
                f.update(
                    TagInput::Range {
                        t: k as f64 * 0.015,
                        anchor: a,
                        range_m: r,
                        std_m: 0.05,
                        height_m: 0.0,
                        model: Some(&models[i]),
                    },
                    &mut rng,
                );
            }
            let e = f.estimate();
            (e.x - tag[0]).hypot(e.y - tag[1])
        };
        let (trusting, knowing) = (run(false), run(true));
        assert!(knowing < 0.1, "knowing the poor anchor: {knowing:.3} m off");
        assert!(
            trusting > 2.0 * knowing,
            "trusting it: {trusting:.3} m, knowing: {knowing:.3} m"
        );
    }

    #[test]
    fn a_range_from_a_higher_anchor_is_a_shorter_circle_on_the_floor() {
        // Anchor 1.1 m above the tag, 2.3 m slant range: 2.02 m on the floor.
        let mut rng = Pcg64Mcg::seed_from_u64(4);
        let mut f = TagTracker::new(TagParams::default(), ROOM, &mut rng);
        f.update(
            TagInput::Range {
                t: 0.0,
                anchor: [0.2, 0.2],
                range_m: 2.3,
                std_m: 0.05,
                height_m: 1.1,
                model: None,
            },
            &mut rng,
        );
        let floor = (2.3f64 * 2.3 - 1.1 * 1.1).sqrt();
        let near = on_circle(&f, floor);
        assert!(
            near > 950,
            "{near} of 1000 on the floor circle of {floor:.2} m"
        );
    }

    #[test]
    fn tracks_a_driving_robot_with_each_combination() {
        // The thesis' filter, with independent AOA measurements at 22 Hz.
        let odo = TagParams::thesis();
        let walk = TagParams {
            process: Process::RandomWalk,
            ..TagParams::thesis()
        };
        let deg = 180.0 / PI;
        // Odometry + AOA + range: tight in position and heading.
        let (pos, th) = run(odo, true, true, 1);
        assert!(
            pos < 0.1 && th * deg < 5.0,
            "odometry AOA+range: {pos:.3} m {:.1}°",
            th * deg
        );
        // AOA alone observes position and heading (the thesis' point), less tightly (thesis
        // P3 with a random walk: 0.37 m, 3.6°).
        let (pos, th) = run(walk, true, false, 2);
        assert!(
            pos < 0.45 && th * deg < 10.0,
            "walk AOA: {pos:.3} m {:.1}°",
            th * deg
        );
        // Range alone with a random walk locates the robot but cannot see its heading.
        let (pos, th) = run(walk, false, true, 3);
        assert!(pos < 0.15, "walk range: {pos:.3} m");
        assert!(
            th * deg > 30.0,
            "heading unobservable, yet {:.1}°",
            th * deg
        );
        // The default (tempered) filter still tracks with odometry, AOA and ranges.
        let (pos, th) = run(TagParams::default(), true, true, 4);
        assert!(
            pos < 0.1 && th * deg < 5.0,
            "default: {pos:.3} m {:.1}°",
            th * deg
        );
    }

    #[test]
    fn weights_carry_over_until_the_effective_size_halves() {
        let mut rng = Pcg64Mcg::seed_from_u64(5);
        let p = TagParams {
            aoa_evidence_hz: None,
            aoa_tempering: 0.1,
            aoa_floor: 0.0,
            ..TagParams::default()
        };
        let mut f = TagTracker::new(p, ROOM, &mut rng);
        let before: Vec<[f64; 3]> = f.particles().collect();
        // A flat AOA distribution changes no weight: nothing is resampled.
        let flat = vec![1.0f32 / N_BINS as f32; N_BINS];
        f.update(
            TagInput::Aoa {
                t: 0.0,
                anchor: [0.2, 0.2],
                dist: &flat,
            },
            &mut rng,
        );
        assert!(
            before == f.particles().collect::<Vec<_>>(),
            "resampled on a flat AOA"
        );
        // One sharp, tempered one re-weights without resampling; a run of them resamples.
        let sharp = bump(1.0, 0.05);
        let aoa = TagInput::Aoa {
            t: 0.0,
            anchor: [0.2, 0.2],
            dist: &sharp,
        };
        f.update(aoa, &mut rng);
        assert!(
            before == f.particles().collect::<Vec<_>>(),
            "resampled at once"
        );
        for _ in 0..30 {
            f.update(aoa, &mut rng);
        }
        assert!(
            before != f.particles().collect::<Vec<_>>(),
            "never resampled"
        );
    }

    /// Metered evidence: each AOA likelihood is raised to hz × (time since the previous AOA
    /// update), so CIRs arriving together share one update's worth, and the weight ratio of
    /// two particles after an update is the ratio of their floored likelihoods to that power.
    #[test]
    fn aoa_evidence_is_metered_by_time_not_by_count() {
        let mut rng = Pcg64Mcg::seed_from_u64(6);
        let p = TagParams {
            particles: 2,
            aoa_evidence_hz: Some(10.0),
            aoa_floor: 0.2,
            resample_below: 0.0,
            ..TagParams::default()
        };
        let mut f = TagTracker::new(p, ROOM, &mut rng);
        // Two particles at the origin facing +x: one sees the anchor at 0°, one (facing +y)
        // at −90°.
        f.particles = vec![
            Pose {
                x: 0.0,
                y: 0.0,
                th: 0.0,
            },
            Pose {
                x: 0.0,
                y: 0.0,
                th: PI / 2.0,
            },
        ];
        f.weights = vec![0.5, 0.5];
        let mut dist = vec![0.0f32; N_BINS];
        dist[0] = 0.9;
        dist[N_BINS * 3 / 4] = 0.1;
        let aoa = |t| TagInput::Aoa {
            t,
            anchor: [1.0, 0.0],
            dist: &dist,
        };
        let floored = |p: f32| 0.8 * f64::from(p) + 0.2 / N_BINS as f64;
        let ratio = |f: &TagTracker| f.weights[0] / f.weights[1];
        // The first update counts one process step (15 ms): exponent 0.15.
        f.update(aoa(1.0), &mut rng);
        let first = (floored(0.9f32) / floored(0.1f32)).powf(0.15);
        assert!((ratio(&f) - first).abs() < 1e-9 * first, "{}", ratio(&f));
        // At the same instant: no more evidence, however many.
        for _ in 0..100 {
            f.update(aoa(1.0), &mut rng);
        }
        assert!((ratio(&f) - first).abs() < 1e-9 * first);
        // 50 ms later: exponent 0.5.
        f.update(aoa(1.05), &mut rng);
        let second = first * (floored(0.9f32) / floored(0.1f32)).powf(0.5);
        assert!((ratio(&f) - second).abs() < 1e-9 * second, "{}", ratio(&f));
        // A second later: capped at one full update.
        f.update(aoa(2.05), &mut rng);
        let third = second * floored(0.9f32) / floored(0.1f32);
        assert!((ratio(&f) - third).abs() < 1e-9 * third, "{}", ratio(&f));
    }
}
