//! The default person tracker: several people at once, with stable ids, births and deaths, an
//! estimated delay offset and a confidence per track.
//!
//! It keeps the thesis' measurement model (P5 §5.2: a target path τ̂ on channel tx → rx is the
//! person's excess delay plus heavy-tailed noise) and changes what the thesis names as its
//! weaknesses (§6.2–§7):
//!
//! - **One particle filter per person** over (x, y, vx, vy) with a velocity that reverts to
//!   zero (Ornstein–Uhlenbeck, stationary speed `sigma_v`, time constant `tau_v`) instead of a
//!   10 m/s random walk: people walk smoothly and stop, and a track coasts in place.
//! - **The delay offset is estimated, not assumed**: the thesis measured a 0.5–0.8 ns median
//!   offset and suggests re-centring the likelihood; the offset `b` (one per site) follows the
//!   median of the residuals τ̂ − τ(track) of confident tracks by stochastic approximation, and
//!   every likelihood is centred on τ̂ − b.
//! - **A clutter floor** in the likelihood, ℓ(r) = (1 − ε)·Cauchy(r; γ) + ε/W: a false
//!   detection (W wide window) cannot annihilate a track's particles.
//! - **Association**: each target path goes to the track that explains it best (predictive
//!   likelihood Σ w·ℓ), if that beats the clutter density 1/W by `assoc_ratio`; otherwise it goes
//!   to the *searcher*.
//! - **Later leading edges**: with the edge filter's multi-target extension a CIR can yield
//!   several target paths (the same time and channel, in delay order); the later ones are
//!   associated like any other but carry no negative evidence.
//! - **Births**: the searcher is a thesis-style filter spread over the floor that sees only the
//!   unexplained target paths. When its particles have gathered (spread < `birth_spread_m`) and
//!   at least `birth_support` of the recent unexplained target paths, from at least
//!   `birth_channels` channels, agree with its mean within `support_ns`, a track is born there
//!   and the searcher starts again — a second person appears this way while the first is
//!   tracked.
//! - **Confidence and death**: a track's support is the rate of target paths it explains
//!   (exponentially weighted, time constant `support_tau_s`); it is *present* above
//!   `present_rate`, unless the first edges that contradict it (a person where it is would
//!   have been the first echo) come more often than `contradiction_ratio` times that, and it
//!   dies below `death_rate`. Two tracks that stay closer than
//!   `merge_distance_m` for `merge_s` are one person: the weaker one is dropped.
//! - **Encounters**: two tracks with a present track's support that close in on each other
//!   (nearer than `encounter_m`, at `encounter_speed` or more) are people passing each other,
//!   whose echoes cannot be told apart while they are near. Until they are `encounter_exit_m`
//!   apart (at most `encounter_s`) their particles keep their velocities and target paths
//!   weigh them with `encounter_tempering` in place of α, so that each track leaves the
//!   crossing on the walk it came in with, instead of both stopping where the two met and
//!   following one of them.
//! - **Tempered updates** (ℓ^α, α = `tempering`): the errors of consecutive target paths of a
//!   channel are strongly correlated (lag-10 autocorrelation 0.3–0.7 on the simulated radio,
//!   the body's limbs swing through the gait), so treating each as independent evidence makes
//!   the cloud overconfident; α = 0.2 counts about five of them as one.
//! - **Resampling** only when the effective sample size falls below half, with a small
//!   roughening jitter, so that hundreds of target paths per second do not collapse the cloud.
//!
//! Pure: the random generator and the measurement times are passed in.

use std::collections::VecDeque;

use cirrus_protocol::DeviceId;
use rand::{Rng, RngExt};
use rand_distr::{Distribution, StandardNormal};

use cirrus_edge::sim::scene::{distance_to_outline, point_in_polygon};

use crate::thesis_tracker::{cauchy, excess_delay_ns, systematic_resample, Area, Observation};

/// Parameters; `Default` is what the service uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerParams {
    /// Particles per track.
    pub particles: usize,
    /// Particles of the searcher.
    pub searcher_particles: usize,
    /// Cauchy scale γ of the target-path error, ns.
    pub gamma_ns: f64,
    /// Exponent α of the likelihood in a track's update (ℓ^α): consecutive target paths of a
    /// channel have correlated errors, so each carries less than independent evidence.
    pub tempering: f64,
    /// Negative evidence: a target path explained by one track says that no other person was
    /// nearer its ellipse (the filter reports the first echo); another track's particles with
    /// an excess delay more than `support_ns` below it are down-weighted by this factor (before
    /// tempering). 1 turns it off.
    pub occlusion_weight: f64,
    /// Share ε of target paths that are clutter.
    pub clutter: f64,
    /// Width W of the delays clutter spreads over, ns.
    pub clutter_window_ns: f64,
    /// Stationary walking speed per axis, m/s.
    pub sigma_v: f64,
    /// Time constant of the velocity's return to zero, s.
    pub tau_v: f64,
    /// Position diffusion, m/√s (what the velocity model misses).
    pub sigma_pos: f64,
    /// Random-walk speed of the searcher's particles, m/s per √s.
    pub searcher_sigma: f64,
    /// Share of the searcher's particles redrawn over the floor per target path.
    pub searcher_reseed: f64,
    /// How far behind the person the tracks are, s: the edge filter detects the change against
    /// a recursive mean through a variance metric, both exponential averages, and the
    /// tempered filter averages again; a track is reported at its mean position plus its mean
    /// velocity times this lag.
    pub measurement_lag_s: f64,
    /// Particles are moved at most this often, s.
    pub predict_step_s: f64,
    /// Target paths up to this much older than the newest one still count (nodes publish
    /// independently, so their messages interleave out of order), s.
    pub late_s: f64,
    /// A target path joins a track whose predictive likelihood beats the clutter density by
    /// this factor.
    pub assoc_ratio: f64,
    /// A target path "agrees" with a position within this many ns (after the offset).
    pub support_ns: f64,
    /// Unexplained target paths that must agree with the searcher for a birth.
    pub birth_support: usize,
    /// ... on at least this many distinct ellipses (device pairs).
    pub birth_channels: usize,
    /// ... within this window, s.
    pub birth_window_s: f64,
    /// The searcher's spread (largest standard deviation) must be below this, m.
    pub birth_spread_m: f64,
    /// No birth nearer than this to a live track, m.
    pub min_separation_m: f64,
    /// Time constant of a track's support rate, s.
    pub support_tau_s: f64,
    /// Support (target paths per second) above which a track is present.
    pub present_rate: f64,
    /// A track is present only while at least `birth_channels` ellipses each support it at
    /// this rate (target paths per second): a ghost that a real person's echoes feed on one or
    /// two ellipses is not a person.
    pub ellipse_rate: f64,
    /// Support below which a track dies.
    pub death_rate: f64,
    /// A track whose largest position standard deviation exceeds this is lost, m.
    pub lost_spread_m: f64,
    /// Two tracks closer than this ...
    pub merge_distance_m: f64,
    /// ... for this long are merged, s.
    pub merge_s: f64,
    /// Most tracks at once.
    pub max_tracks: usize,
    /// Gain of the offset's stochastic approximation, ns per residual; 0 keeps the offset at 0.
    pub offset_gain_ns: f64,
    /// Largest offset the estimate may reach, ns.
    pub max_offset_ns: f64,
    /// Soft association (JPDA-style), 0–1. A target path that joins a track (its best
    /// explains it by `assoc_ratio` over the clutter density) weighs every track by a mixture:
    /// with the probability β that it is this track's, its likelihood; otherwise that of
    /// someone else's target path, which says nothing about this person but, for a first edge,
    /// that they were not nearer (`occlusion_weight`). β is each track's predictive likelihood
    /// over the sum of all of them and of `assoc_ratio / clutter_window_ns`
    /// (`association_probabilities`), blended by this share with hard association (β = 1 for
    /// the best, 0 for the others; 0 turns the mixture off). Support and the offset follow the
    /// best track only.
    pub soft_association: f64,
    /// A track is present only while the first edges that contradict it arrive at no more than
    /// this many times its support rate. A first edge contradicts a track when it came more
    /// than `support_ns` later than the track's own excess delay on that channel: had a person
    /// stood at the track's mean, theirs would have been the first echo. A track that has
    /// left its person, or a ghost near a radio (where every channel of that radio has a small
    /// excess delay), is contradicted by the people's first edges; a tracked person is only when
    /// their own echo is missed. Same time constant as the support; a large value (1e9) turns
    /// the rule off; 0 withholds presence from any track once it has been contradicted.
    pub contradiction_ratio: f64,
    /// Encounters, people passing each other: two tracks with a present track's support
    /// (`present_rate`) that are nearer than this, m, and closing in at `encounter_speed` or
    /// more. Their target paths cannot then be told apart (each CIR's first echo is either
    /// person's, and together the echoes pull both clouds to where the two meet, where the
    /// velocities they came with return to zero), so during the encounter each one's particles
    /// keep their velocities (no return to zero, no velocity diffusion) and target paths weigh it
    /// with `encounter_tempering` instead of `tempering`. 0 turns encounters off.
    pub encounter_m: f64,
    /// Closing speed that starts an encounter, m/s.
    pub encounter_speed: f64,
    /// An encounter goes on while the tracks stay this near, m ...
    pub encounter_exit_m: f64,
    /// ... for at most this long, s (a new one begins if they are still closing in).
    pub encounter_s: f64,
    /// The likelihood's exponent α for a track in an encounter.
    pub encounter_tempering: f64,
}

impl Default for TrackerParams {
    fn default() -> Self {
        Self {
            particles: 300,
            searcher_particles: 500,
            gamma_ns: 0.75,
            tempering: 0.2,
            occlusion_weight: 0.3,
            clutter: 0.1,
            clutter_window_ns: 40.0,
            sigma_v: 0.8,
            tau_v: 1.0,
            sigma_pos: 0.15,
            searcher_sigma: 3.0,
            searcher_reseed: 0.02,
            measurement_lag_s: 0.2,
            predict_step_s: 0.005,
            late_s: 0.25,
            assoc_ratio: 0.7,
            support_ns: 1.5,
            birth_support: 40,
            birth_channels: 3,
            birth_window_s: 0.5,
            birth_spread_m: 0.4,
            min_separation_m: 0.7,
            support_tau_s: 1.0,
            present_rate: 20.0,
            ellipse_rate: 3.0,
            death_rate: 3.0,
            lost_spread_m: 1.5,
            merge_distance_m: 0.4,
            merge_s: 1.0,
            max_tracks: 8,
            offset_gain_ns: 0.002,
            max_offset_ns: 3.0,
            soft_association: 1.0,
            contradiction_ratio: 1.5,
            encounter_m: 1.0,
            encounter_speed: 0.4,
            encounter_exit_m: 1.3,
            encounter_s: 1.5,
            encounter_tempering: 0.05,
        }
    }
}

/// A track as the service reports it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackState {
    /// Stable id, from 1 in order of birth.
    pub id: u32,
    /// Position (weighted particle mean), metres.
    pub pos: [f64; 2],
    /// Velocity, m/s.
    pub vel: [f64; 2],
    /// Position covariance, m².
    pub cov: [[f64; 2]; 2],
    /// Target paths per second it explains (exponentially weighted).
    pub support: f64,
    /// 0–1: support relative to what a walking person gives (`present_rate` maps to 0.5).
    pub confidence: f64,
    /// Whether its support says a person is there now.
    pub present: bool,
    /// Time of birth, s.
    pub born: f64,
}

/// What became of one target path.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Assignment {
    /// Explained by this track.
    Track(u32),
    /// Unexplained: given to the searcher.
    Searcher,
    /// A later leading edge that no track explains: dropped.
    Unexplained,
    /// Older than the tracker's time by more than `late_s`: ignored.
    Late,
}

#[derive(Debug, Clone, Copy)]
struct Particle {
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
}

#[derive(Debug, Clone)]
struct Cloud {
    particles: Vec<Particle>,
    weights: Vec<f64>,
    scratch: Vec<Particle>,
    picks: Vec<usize>,
}

impl Cloud {
    fn uniform(n: usize, floor: &Floor, rng: &mut impl Rng) -> Self {
        let particles = (0..n).map(|_| uniform_particle(floor, rng)).collect();
        Self {
            particles,
            weights: vec![1.0 / n.max(1) as f64; n],
            scratch: Vec::new(),
            picks: Vec::new(),
        }
    }

    fn mean(&self) -> Particle {
        let mut m = Particle {
            x: 0.0,
            y: 0.0,
            vx: 0.0,
            vy: 0.0,
        };
        for (q, w) in self.particles.iter().zip(&self.weights) {
            m.x += w * q.x;
            m.y += w * q.y;
            m.vx += w * q.vx;
            m.vy += w * q.vy;
        }
        m
    }

    fn cov(&self, m: &Particle) -> [[f64; 2]; 2] {
        let (mut xx, mut xy, mut yy) = (0.0, 0.0, 0.0);
        for (q, w) in self.particles.iter().zip(&self.weights) {
            let (dx, dy) = (q.x - m.x, q.y - m.y);
            xx += w * dx * dx;
            xy += w * dx * dy;
            yy += w * dy * dy;
        }
        [[xx, xy], [xy, yy]]
    }

    /// Each particle's excess delay on the target path's channel, ns.
    fn delays(&self, o: &Observation) -> Vec<f64> {
        self.particles
            .iter()
            .map(|q| excess_delay_ns(o.tx, o.rx, [q.x, q.y]))
            .collect()
    }

    /// Σ w·ℓ: the predictive likelihood of a target path, from the particles' `delays`.
    fn likelihood(&self, delays: &[f64], o: &Observation, offset: f64, p: &TrackerParams) -> f64 {
        delays
            .iter()
            .zip(&self.weights)
            .map(|(e, w)| w * lik_at(o, offset, *e, p))
            .sum()
    }

    /// Weight by the target path; normalise; resample if the effective size fell below half.
    fn weigh(
        &mut self,
        o: &Observation,
        offset: f64,
        p: &TrackerParams,
        floor: &Floor,
        rng: &mut impl Rng,
    ) {
        let mut total = 0.0;
        for (q, w) in self.particles.iter().zip(self.weights.iter_mut()) {
            let l = lik(o, offset, [q.x, q.y], p);
            *w *= if p.tempering == 1.0 {
                l
            } else {
                l.powf(p.tempering)
            };
            total += *w;
        }
        self.normalise(total, floor, rng);
    }

    /// Weigh by a mixture: with probability `beta` the target path is this track's (ℓ over its
    /// predictive likelihood `l`), otherwise someone else's, which says nothing here but, with
    /// `cut`, that this person was not nearer (particles below `cut` weighted
    /// `occlusion_weight`, over the cloud's mean of that weight). `delays`: the particles'
    /// excess delays on the channel ([`Cloud::delays`]). Tempered as a whole; normalise;
    /// resample if the effective size fell below half.
    #[allow(clippy::too_many_arguments)]
    fn weigh_mixture(
        &mut self,
        delays: &[f64],
        o: &Observation,
        offset: f64,
        p: &TrackerParams,
        beta: f64,
        l: f64,
        cut: Option<f64>,
        floor: &Floor,
        rng: &mut impl Rng,
    ) {
        let occ = |e: f64| match cut {
            Some(c) if e < c => p.occlusion_weight,
            _ => 1.0,
        };
        let mean_occ: f64 = delays
            .iter()
            .zip(&self.weights)
            .map(|(e, w)| w * occ(*e))
            .sum();
        let mut total = 0.0;
        for (e, w) in delays.iter().zip(self.weights.iter_mut()) {
            let own = if beta > 0.0 && l > 0.0 {
                beta * lik_at(o, offset, *e, p) / l
            } else {
                0.0
            };
            let other = if mean_occ > 0.0 {
                (1.0 - beta) * occ(*e) / mean_occ
            } else {
                0.0
            };
            *w *= (own + other).powf(p.tempering);
            total += *w;
        }
        self.normalise(total, floor, rng);
    }

    /// Divide the weights by their `total` (uniform if it is 0 or not finite); resample if the
    /// effective size fell below half.
    fn normalise(&mut self, total: f64, floor: &Floor, rng: &mut impl Rng) {
        let n = self.particles.len();
        if !(total > 0.0 && total.is_finite()) {
            self.weights.fill(1.0 / n.max(1) as f64);
            return;
        }
        let mut sq = 0.0;
        for w in &mut self.weights {
            *w /= total;
            sq += *w * *w;
        }
        if 1.0 / sq < 0.5 * n as f64 {
            self.resample(rng, floor, 0.02, 0.05);
        }
    }

    /// Down-weight by `w` the particles whose excess delay on the channel is below `cut`.
    fn occlude(&mut self, o: &Observation, cut: f64, w: f64, floor: &Floor, rng: &mut impl Rng) {
        let mut any = false;
        for (q, wt) in self.particles.iter().zip(self.weights.iter_mut()) {
            if excess_delay_ns(o.tx, o.rx, [q.x, q.y]) < cut {
                *wt *= w;
                any = true;
            }
        }
        if any {
            let total: f64 = self.weights.iter().sum();
            if total > 0.0 && total.is_finite() {
                let mut sq = 0.0;
                for wt in &mut self.weights {
                    *wt /= total;
                    sq += *wt * *wt;
                }
                if 1.0 / sq < 0.5 * self.particles.len() as f64 {
                    self.resample(rng, floor, 0.02, 0.05);
                }
            }
        }
    }

    /// Systematic resampling; each copy jittered by `jitter_pos` (m) and `jitter_vel` (m/s),
    /// except in position where that would put it off the floor.
    fn resample(&mut self, rng: &mut impl Rng, floor: &Floor, jitter_pos: f64, jitter_vel: f64) {
        systematic_resample(&self.weights, rng.random::<f64>(), &mut self.picks);
        self.scratch.clear();
        for &i in &self.picks {
            let mut q = self.particles[i];
            let to = [
                q.x + jitter_pos * normal(rng),
                q.y + jitter_pos * normal(rng),
            ];
            if floor.contains(to) {
                [q.x, q.y] = to;
            }
            q.vx += jitter_vel * normal(rng);
            q.vy += jitter_vel * normal(rng);
            self.scratch.push(q);
        }
        std::mem::swap(&mut self.particles, &mut self.scratch);
        let n = self.particles.len();
        self.weights.fill(1.0 / n.max(1) as f64);
    }
}

fn normal(rng: &mut impl Rng) -> f64 {
    StandardNormal.sample(rng)
}

fn uniform_particle(floor: &Floor, rng: &mut impl Rng) -> Particle {
    let [x, y] = floor.sample(rng);
    Particle {
        x,
        y,
        vx: 0.0,
        vy: 0.0,
    }
}

/// Where people can be: a box, and optionally the home's outline inside it (an L-shaped flat's
/// box holds floor nobody can stand on), less a margin along its walls.
#[derive(Debug, Clone, PartialEq)]
pub struct Floor {
    /// The box.
    pub area: Area,
    /// The outline, metres, in order (at least three corners); `None`: the whole box.
    pub outline: Option<Vec<[f64; 2]>>,
    /// How far a person's centre stays from the walls (the box's sides, or the outline), m:
    /// half a body's width when the walls are what the floor was given as; 0 for a floor that
    /// is not made of walls (the devices' box).
    pub margin_m: f64,
}

/// Default of `[floor] wall_margin_m`: a person's centre stays about half a body's width
/// (shoulders ≈ 0.4–0.5 m) and a hand's clearance from a wall (docs/fusion.md, "Two people").
pub const DEFAULT_WALL_MARGIN_M: f64 = 0.3;

impl From<Area> for Floor {
    fn from(area: Area) -> Self {
        Floor {
            area,
            outline: None,
            margin_m: 0.0,
        }
    }
}

impl Floor {
    /// The outline and its bounding box; `None` for fewer than three corners.
    pub fn outline(outline: Vec<[f64; 2]>) -> Option<Floor> {
        if outline.len() < 3 {
            return None;
        }
        Some(Floor {
            area: Area::around(outline.iter().copied(), 0.0)?,
            outline: Some(outline),
            margin_m: 0.0,
        })
    }

    /// This floor less `margin_m` along its walls; `None` if the margin is negative or not
    /// finite, or if it leaves less than a 10 cm wide box, or less than 1 % of that box (points
    /// of a 5 cm grid) on the floor: particles would find no room.
    pub fn with_margin(self, margin_m: f64) -> Option<Floor> {
        if !(margin_m.is_finite() && margin_m >= 0.0) {
            return None;
        }
        let f = Floor { margin_m, ..self };
        let a = f.inner();
        if a.max[0] - a.min[0] < 0.1 || a.max[1] - a.min[1] < 0.1 {
            return None;
        }
        // Grid steps of 5 cm, or coarser over a box wider than 500 m.
        let step = |lo: f64, hi: f64| ((hi - lo) / 10_000.0).max(0.05);
        let (sx, sy) = (step(a.min[0], a.max[0]), step(a.min[1], a.max[1]));
        let (mut on, mut all) = (0usize, 0usize);
        let mut x = a.min[0];
        while x <= a.max[0] {
            let mut y = a.min[1];
            while y <= a.max[1] {
                all += 1;
                on += usize::from(f.contains([x, y]));
                y += sy;
            }
            x += sx;
        }
        (on > 0 && on * 100 >= all).then_some(f)
    }

    /// The box less the margin on every side: the floor lies inside it (a point of an outline
    /// within `margin_m` of its box is within `margin_m` of the outline).
    pub fn inner(&self) -> Area {
        let (a, m) = (self.area, self.margin_m);
        Area {
            min: [a.min[0] + m, a.min[1] + m],
            max: [a.max[0] - m, a.max[1] - m],
        }
    }

    /// Whether `p` is on the floor: at least `margin_m` inside its walls (with no margin, the
    /// edge included: particles stopped at a wall of the box lie exactly on it).
    pub fn contains(&self, p: [f64; 2]) -> bool {
        let a = self.inner();
        (a.min[0]..=a.max[0]).contains(&p[0])
            && (a.min[1]..=a.max[1]).contains(&p[1])
            && self.outline.as_deref().is_none_or(|o| {
                if self.margin_m > 0.0 {
                    point_in_polygon(p, o) && distance_to_outline(p, o) >= self.margin_m
                } else {
                    point_in_polygon(p, o) || distance_to_outline(p, o) <= 1e-9
                }
            })
    }

    /// A point drawn uniformly over the floor (by rejection from the box less the margin; a
    /// floor covering less than a thousandth of that gets points off the floor after 1000
    /// draws, which `with_margin` refuses).
    fn sample(&self, rng: &mut impl Rng) -> [f64; 2] {
        let a = self.inner();
        let mut draw = || {
            [
                rng.random_range(a.min[0]..=a.max[0]),
                rng.random_range(a.min[1]..=a.max[1]),
            ]
        };
        for _ in 0..1000 {
            let p = draw();
            if self.contains(p) {
                return p;
            }
        }
        draw()
    }
}

/// The probability that a target path is each track's (JPDA with one measurement): track j's
/// predictive likelihood `ls[j]` against the sum of all of them and of `clutter`, the density
/// of target paths nobody tracked explains; blended by `soft` (0–1) with hard association, all
/// to the `best` track.
fn association_probabilities(ls: &[f64], best: usize, clutter: f64, soft: f64) -> Vec<f64> {
    let total: f64 = ls.iter().sum::<f64>() + clutter;
    ls.iter()
        .enumerate()
        .map(|(j, l)| {
            let hard = if j == best { 1.0 } else { 0.0 };
            let shared = if total > 0.0 { l / total } else { hard };
            soft * shared + (1.0 - soft) * hard
        })
        .collect()
}

/// The likelihood of a target path at a position: Cauchy with a clutter floor.
fn lik(o: &Observation, offset: f64, pos: [f64; 2], p: &TrackerParams) -> f64 {
    lik_at(o, offset, excess_delay_ns(o.tx, o.rx, pos), p)
}

/// [`lik`] at a position of this excess delay on the channel, ns.
fn lik_at(o: &Observation, offset: f64, excess_ns: f64, p: &TrackerParams) -> f64 {
    let r = o.delay_ns - offset - excess_ns;
    (1.0 - p.clutter) * cauchy(r, p.gamma_ns) + p.clutter / p.clutter_window_ns
}

#[derive(Debug, Clone)]
struct Track {
    id: u32,
    cloud: Cloud,
    support: f64,
    support_t: f64,
    /// Per ellipse (device pair, lower id first): support rate and its time.
    ellipses: Vec<((DeviceId, DeviceId), f64, f64)>,
    born: f64,
    close_since: Option<f64>,
    /// Since when it is in an encounter (`TrackerParams::encounter_m`).
    encounter_since: Option<f64>,
    /// Rate of the first edges that contradict it (`TrackerParams::contradiction_ratio`), and
    /// its time.
    contradiction: f64,
    contradiction_t: f64,
}

/// The ellipse of a channel: its device pair, lower id first.
fn ellipse(channel: (DeviceId, DeviceId)) -> (DeviceId, DeviceId) {
    let (a, b) = channel;
    if a < b {
        (a, b)
    } else {
        (b, a)
    }
}

impl Track {
    /// Ellipses whose support rate at `t` is at least `rate`.
    fn ellipses_at(&self, t: f64, tau: f64, rate: f64) -> usize {
        self.ellipses
            .iter()
            .filter(|(_, r, at)| r * (-(t - at).max(0.0) / tau).exp() >= rate)
            .count()
    }

    /// The support rate decayed to `t`.
    fn support_at(&self, t: f64, tau: f64) -> f64 {
        self.support * (-(t - self.support_t).max(0.0) / tau).exp()
    }

    /// The parameters its update uses now: `p`, with `encounter_tempering` during an encounter.
    fn params_now(&self, p: &TrackerParams) -> TrackerParams {
        match self.encounter_since {
            Some(_) => TrackerParams {
                tempering: p.encounter_tempering,
                ..*p
            },
            None => *p,
        }
    }

    /// The contradiction rate decayed to `t`.
    fn contradiction_at(&self, t: f64, tau: f64) -> f64 {
        self.contradiction * (-(t - self.contradiction_t).max(0.0) / tau).exp()
    }
}

#[derive(Debug, Clone, Copy)]
struct Recent {
    t: f64,
    channel: (DeviceId, DeviceId),
    tx: [f64; 2],
    rx: [f64; 2],
    delay_ns: f64,
}

/// The default tracker.
#[derive(Debug, Clone)]
pub struct Tracker {
    p: TrackerParams,
    floor: Floor,
    tracks: Vec<Track>,
    searcher: Cloud,
    recent: VecDeque<Recent>,
    next_id: u32,
    offset_ns: f64,
    /// Time the particles were last moved to.
    moved_t: Option<f64>,
    /// Latest time seen.
    now: f64,
}

impl Tracker {
    /// No tracks; the searcher spread over `floor`.
    pub fn new(p: TrackerParams, floor: Floor, rng: &mut impl Rng) -> Self {
        Self {
            searcher: Cloud::uniform(p.searcher_particles, &floor, rng),
            p,
            floor,
            tracks: Vec::new(),
            recent: VecDeque::new(),
            next_id: 1,
            offset_ns: 0.0,
            moved_t: None,
            now: f64::NEG_INFINITY,
        }
    }

    /// The parameters.
    pub fn params(&self) -> &TrackerParams {
        &self.p
    }

    /// The estimated delay offset of the site, ns.
    pub fn offset_ns(&self) -> f64 {
        self.offset_ns
    }

    /// The live tracks, oldest first.
    pub fn tracks(&self) -> Vec<TrackState> {
        self.tracks.iter().map(|k| self.state(k)).collect()
    }

    /// The searcher's particle positions (for display).
    pub fn searcher_particles(&self) -> impl Iterator<Item = [f64; 2]> + '_ {
        self.searcher.particles.iter().map(|q| [q.x, q.y])
    }

    /// A track's particle positions (for display).
    pub fn track_particles(&self, id: u32) -> Option<Vec<[f64; 2]>> {
        self.tracks
            .iter()
            .find(|k| k.id == id)
            .map(|k| k.cloud.particles.iter().map(|q| [q.x, q.y]).collect())
    }

    fn state(&self, k: &Track) -> TrackState {
        let m = k.cloud.mean();
        let tau = self.p.support_tau_s;
        let support = k.support_at(self.now, tau);
        let lag = self.p.measurement_lag_s;
        TrackState {
            id: k.id,
            pos: [m.x + m.vx * lag, m.y + m.vy * lag],
            vel: [m.vx, m.vy],
            cov: k.cloud.cov(&m),
            support,
            confidence: support / (support + self.p.present_rate),
            present: support >= self.p.present_rate
                && k.ellipses_at(self.now, tau, self.p.ellipse_rate) >= self.p.birth_channels
                && k.contradiction_at(self.now, tau) <= self.p.contradiction_ratio * support,
            born: k.born,
        }
    }

    /// Move time on to `t`: predict the particles, let tracks fade, die and merge. Returns the
    /// ids of the tracks that died.
    pub fn advance(&mut self, t: f64, rng: &mut impl Rng) -> Vec<u32> {
        if t > self.now {
            self.now = t;
        }
        let Some(from) = self.moved_t else {
            self.moved_t = Some(t);
            return Vec::new();
        };
        let dt = t - from;
        if dt < self.p.predict_step_s {
            return Vec::new();
        }
        self.moved_t = Some(t);
        let a = (-dt / self.p.tau_v).exp();
        let sv = self.p.sigma_v * (1.0 - a * a).sqrt();
        let sp = self.p.sigma_pos * dt.sqrt();
        let floor = &self.floor;
        // Within the margin of the box's sides: a particle that walks into a wall slides along
        // it.
        let area = floor.inner();
        for k in &mut self.tracks {
            // In an encounter a track goes on as it came.
            let (a, sv) = if k.encounter_since.is_some() {
                (1.0, 0.0)
            } else {
                (a, sv)
            };
            for q in &mut k.cloud.particles {
                let from = [q.x, q.y];
                q.x += q.vx * dt + sp * normal(rng);
                q.y += q.vy * dt + sp * normal(rng);
                q.vx = a * q.vx + sv * normal(rng);
                q.vy = a * q.vy + sv * normal(rng);
                // People stay on the floor: a particle that walks into a wall stops there.
                if q.x < area.min[0] || q.x > area.max[0] {
                    q.x = q.x.clamp(area.min[0], area.max[0]);
                    q.vx = 0.0;
                }
                if q.y < area.min[1] || q.y > area.max[1] {
                    q.y = q.y.clamp(area.min[1], area.max[1]);
                    q.vy = 0.0;
                }
                if !floor.contains([q.x, q.y]) {
                    [q.x, q.y] = from;
                    q.vx = 0.0;
                    q.vy = 0.0;
                }
            }
        }
        let ss = self.p.searcher_sigma * dt.sqrt();
        for q in &mut self.searcher.particles {
            let from = [q.x, q.y];
            q.x = (q.x + ss * normal(rng)).clamp(area.min[0], area.max[0]);
            q.y = (q.y + ss * normal(rng)).clamp(area.min[1], area.max[1]);
            if !floor.contains([q.x, q.y]) {
                [q.x, q.y] = from;
            }
        }
        self.cull(t)
    }

    /// Each track's mean position, in track order.
    fn track_means(&self) -> Vec<[f64; 2]> {
        self.tracks
            .iter()
            .map(|k| {
                let m = k.cloud.mean();
                [m.x, m.y]
            })
            .collect()
    }

    fn cull(&mut self, t: f64) -> Vec<u32> {
        let tau = self.p.support_tau_s;
        let mut dead = Vec::new();
        // Fading: a track lives a little while (one time constant) before it can die; a track
        // whose cloud has spread over more than `lost_spread_m` is lost. Each live track's
        // cloud mean is kept, in track order, for merging and encounters below.
        let mut means: Vec<Particle> = Vec::with_capacity(self.tracks.len());
        let mut live = Vec::with_capacity(self.tracks.len());
        for k in std::mem::take(&mut self.tracks) {
            let m = k.cloud.mean();
            let alive = (t - k.born < tau || k.support_at(t, tau) >= self.p.death_rate)
                && largest_std(k.cloud.cov(&m)) <= self.p.lost_spread_m;
            if alive {
                live.push(k);
                means.push(m);
            } else {
                dead.push(k.id);
            }
        }
        self.tracks = live;
        // Merging: two tracks on one person.
        let at = |m: &Particle| [m.x, m.y];
        let mut drop = Vec::new();
        for i in 0..self.tracks.len() {
            let near = (0..self.tracks.len()).find(|&j| {
                j != i
                    && dist(at(&means[i]), at(&means[j])) < self.p.merge_distance_m
                    && !drop.contains(&j)
            });
            match near {
                Some(j) => {
                    let since = *self.tracks[i].close_since.get_or_insert(t);
                    let weaker =
                        self.tracks[i].support_at(t, tau) < self.tracks[j].support_at(t, tau);
                    if t - since >= self.p.merge_s && weaker {
                        drop.push(i);
                    }
                }
                None => self.tracks[i].close_since = None,
            }
        }
        for &i in drop.iter().rev() {
            dead.push(self.tracks.remove(i).id);
            means.remove(i);
        }
        self.mark_encounters(t, &means);
        dead
    }

    /// Which tracks are in an encounter at `t` (`TrackerParams::encounter_m`); `means`: each
    /// track's cloud mean, in track order.
    fn mark_encounters(&mut self, t: f64, means: &[Particle]) {
        let p = self.p;
        if p.encounter_m <= 0.0 {
            return;
        }
        let strong: Vec<bool> = self
            .tracks
            .iter()
            .map(|k| k.support_at(t, p.support_tau_s) >= p.present_rate)
            .collect();
        for i in 0..self.tracks.len() {
            let inside = self.tracks[i].encounter_since.is_some();
            let within = if inside {
                p.encounter_exit_m
            } else {
                p.encounter_m
            };
            let m = means[i];
            let met = strong[i]
                && (0..self.tracks.len())
                    .filter(|&j| j != i && strong[j])
                    .any(|j| {
                        let n = means[j];
                        let (dx, dy) = (m.x - n.x, m.y - n.y);
                        let d = dx.hypot(dy);
                        // The rate at which their distance shrinks, m/s.
                        let closing = -(dx * (m.vx - n.vx) + dy * (m.vy - n.vy)) / d.max(1e-9);
                        d < within && (inside || closing >= p.encounter_speed)
                    });
            let k = &mut self.tracks[i];
            k.encounter_since = match k.encounter_since {
                _ if !met => None,
                Some(since) if t - since >= p.encounter_s => None,
                Some(since) => Some(since),
                None => Some(t),
            };
        }
    }

    /// One target path, the first leading edge of its CIR: predict to its time, associate it,
    /// update.
    pub fn update(&mut self, o: &Observation, rng: &mut impl Rng) -> (Assignment, Vec<u32>) {
        self.take(o, false, rng)
    }

    /// A later leading edge of a CIR (the edge filter's multi-target extension), after its
    /// first: associated like a first edge, but it says nothing of who was nearer and starts
    /// no search. The caller tells the edges apart (the core, by time and channel).
    pub fn update_later(&mut self, o: &Observation, rng: &mut impl Rng) -> (Assignment, Vec<u32>) {
        self.take(o, true, rng)
    }

    fn take(
        &mut self,
        o: &Observation,
        later_edge: bool,
        rng: &mut impl Rng,
    ) -> (Assignment, Vec<u32>) {
        if o.t < self.now - self.p.late_s {
            return (Assignment::Late, Vec::new());
        }
        let dead = self.advance(o.t, rng);
        let floor = 1.0 / self.p.clutter_window_ns;
        let offset = self.offset_ns;
        // Each track's excess delay at its mean, for its contradictions and its support.
        let at_mean = self.excess_at_means(o);
        if !later_edge {
            self.count_contradictions(o, &at_mean);
        }
        // Each track's particles' excess delays, for its predictive likelihood and its update.
        let delays: Vec<Vec<f64>> = self.tracks.iter().map(|k| k.cloud.delays(o)).collect();
        let ls: Vec<f64> = self
            .tracks
            .iter()
            .zip(&delays)
            .map(|(k, d)| k.cloud.likelihood(d, o, offset, &self.p))
            .collect();
        let best = ls
            .iter()
            .copied()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((i, l)) = best {
            if l > self.p.assoc_ratio * floor {
                let tau = self.p.support_tau_s;
                let p = self.p;
                // Support counts only target paths that agree with the track's position (a
                // lost track that still wins stray target paths fades) and that no older track
                // explains as well (a ghost living on a tracked person's echoes fades).
                let agrees = |j: usize| (o.delay_ns - offset - at_mean[j]).abs() <= p.support_ns;
                let born = self.tracks[i].born;
                let shared = self
                    .tracks
                    .iter()
                    .enumerate()
                    .any(|(j, other)| j != i && other.born < born && agrees(j));
                let agree = agrees(i);
                let k = &mut self.tracks[i];
                k.support = k.support_at(o.t, tau);
                if agree && !shared {
                    k.support += 1.0 / tau;
                    let e = ellipse(o.channel);
                    match k.ellipses.iter_mut().find(|x| x.0 == e) {
                        Some(x) => {
                            x.1 = x.1 * (-(o.t - x.2).max(0.0) / tau).exp() + 1.0 / tau;
                            x.2 = o.t;
                        }
                        None => k.ellipses.push((e, 1.0 / tau, o.t)),
                    }
                }
                k.support_t = o.t;
                if p.soft_association > 0.0 {
                    let betas = association_probabilities(
                        &ls,
                        i,
                        p.assoc_ratio * floor,
                        p.soft_association,
                    );
                    let cut = (p.occlusion_weight < 1.0 && !later_edge)
                        .then_some(o.delay_ns - offset - p.support_ns);
                    for (((k, d), beta), l) in
                        self.tracks.iter_mut().zip(&delays).zip(betas).zip(&ls)
                    {
                        let pk = k.params_now(&p);
                        k.cloud
                            .weigh_mixture(d, o, offset, &pk, beta, *l, cut, &self.floor, rng);
                    }
                } else {
                    let pk = self.tracks[i].params_now(&p);
                    self.tracks[i].cloud.weigh(o, offset, &pk, &self.floor, rng);
                }
                let k = &self.tracks[i];
                if p.offset_gain_ns > 0.0 && k.support >= p.present_rate {
                    let m = k.cloud.mean();
                    let r = o.delay_ns - offset - excess_delay_ns(o.tx, o.rx, [m.x, m.y]);
                    if r.abs() < 3.0 * p.gamma_ns {
                        self.offset_ns = (self.offset_ns + p.offset_gain_ns * r.signum())
                            .clamp(-p.max_offset_ns, p.max_offset_ns);
                    }
                }
                // Only the first leading edge of a CIR says that nobody was nearer.
                if p.occlusion_weight < 1.0 && !later_edge && p.soft_association == 0.0 {
                    let cut = o.delay_ns - offset - p.support_ns;
                    let w = p.occlusion_weight.powf(p.tempering);
                    for (j, other) in self.tracks.iter_mut().enumerate() {
                        if j != i {
                            other.cloud.occlude(o, cut, w, &self.floor, rng);
                        }
                    }
                }
                return (Assignment::Track(self.tracks[i].id), dead);
            }
        }
        if later_edge {
            // A later edge nobody explains is more often the body's own later echo than a new
            // person: it does not feed the searcher.
            return (Assignment::Unexplained, dead);
        }
        self.search(o, rng);
        (Assignment::Searcher, dead)
    }

    /// Each track's excess delay on `o`'s channel at the track's mean, ns, in track order.
    fn excess_at_means(&self, o: &Observation) -> Vec<f64> {
        self.track_means()
            .into_iter()
            .map(|m| excess_delay_ns(o.tx, o.rx, m))
            .collect()
    }

    /// A first edge contradicts each track nearer than it (`TrackerParams::contradiction_ratio`);
    /// `at_mean`: [`Tracker::excess_at_means`].
    fn count_contradictions(&mut self, o: &Observation, at_mean: &[f64]) {
        let (tau, cut) = (
            self.p.support_tau_s,
            o.delay_ns - self.offset_ns - self.p.support_ns,
        );
        for (k, x) in self.tracks.iter_mut().zip(at_mean) {
            // A late edge (nodes' messages interleave) counts, decayed, at the rate's own time.
            let t = k.contradiction_t.max(o.t);
            k.contradiction = k.contradiction_at(t, tau);
            k.contradiction_t = t;
            if *x < cut {
                k.contradiction += (-(t - o.t) / tau).exp() / tau;
            }
        }
    }

    fn search(&mut self, o: &Observation, rng: &mut impl Rng) {
        let p = self.p;
        self.recent.push_back(Recent {
            t: o.t,
            channel: o.channel,
            tx: o.tx,
            rx: o.rx,
            delay_ns: o.delay_ns,
        });
        while self
            .recent
            .front()
            .is_some_and(|r| r.t < o.t - p.birth_window_s)
        {
            self.recent.pop_front();
        }
        // The searcher is the thesis filter: weigh and resample at every target path, and keep
        // a few particles searching the whole floor. It looks for someone not tracked yet, so
        // the floor around every track is nearly closed to it.
        let offset = self.offset_ns;
        let tracked = self.track_means();
        for (q, w) in self
            .searcher
            .particles
            .iter()
            .zip(self.searcher.weights.iter_mut())
        {
            *w = lik(o, offset, [q.x, q.y], &p);
            if tracked
                .iter()
                .any(|t| dist(*t, [q.x, q.y]) < p.min_separation_m)
            {
                *w *= 0.05;
            }
        }
        self.searcher.resample(rng, &self.floor, 0.0, 0.0);
        for q in &mut self.searcher.particles {
            if rng.random::<f64>() < p.searcher_reseed {
                *q = uniform_particle(&self.floor, rng);
            }
        }
        if self.tracks.len() >= p.max_tracks || self.recent.len() < p.birth_support {
            return;
        }
        let m = self.searcher.mean();
        let c = self.searcher.cov(&m);
        let spread = largest_std(c);
        if spread > p.birth_spread_m {
            return;
        }
        let here = [m.x, m.y];
        if tracked.iter().any(|t| dist(*t, here) < p.min_separation_m) {
            // It found someone already tracked: search again elsewhere.
            self.searcher = Cloud::uniform(p.searcher_particles, &self.floor, rng);
            return;
        }
        let mut channels: Vec<(DeviceId, DeviceId)> = Vec::new();
        let mut agree = 0;
        for r in &self.recent {
            let res = r.delay_ns - self.offset_ns - excess_delay_ns(r.tx, r.rx, here);
            if res.abs() <= p.support_ns {
                agree += 1;
                // tx → rx and rx → tx are one ellipse: count ellipses, not directions.
                let e = ellipse(r.channel);
                if !channels.contains(&e) {
                    channels.push(e);
                }
            }
        }
        if agree < p.birth_support || channels.len() < p.birth_channels {
            return;
        }
        // A birth: the track starts from the searcher's particles, at rest.
        let mut cloud = Cloud::uniform(p.particles, &self.floor, rng);
        for q in &mut cloud.particles {
            let i = rng.random_range(0..self.searcher.particles.len());
            let s = self.searcher.particles[i];
            *q = Particle {
                x: s.x,
                y: s.y,
                vx: 0.0,
                vy: 0.0,
            };
        }
        let id = self.next_id;
        self.next_id += 1;
        self.tracks.push(Track {
            id,
            cloud,
            support: agree as f64 / p.birth_window_s.max(p.support_tau_s),
            support_t: o.t,
            ellipses: channels.iter().map(|&e| (e, p.ellipse_rate, o.t)).collect(),
            born: o.t,
            close_since: None,
            encounter_since: None,
            contradiction: 0.0,
            contradiction_t: o.t,
        });
        self.recent.clear();
        self.searcher = Cloud::uniform(p.searcher_particles, &self.floor, rng);
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// √ of the larger eigenvalue of a 2×2 covariance.
fn largest_std(c: [[f64; 2]; 2]) -> f64 {
    let tr = c[0][0] + c[1][1];
    let det = c[0][0] * c[1][1] - c[0][1] * c[1][0];
    let l = 0.5 * tr + (0.25 * tr * tr - det).max(0.0).sqrt();
    l.max(0.0).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_pcg::Pcg64Mcg;

    /// Six radios around a 5 m × 4 m room: corners and the middles of the long walls.
    const RADIOS: [[f64; 2]; 6] = [
        [0.4, 0.4],
        [2.5, 0.4],
        [4.6, 0.4],
        [4.6, 3.6],
        [2.5, 3.6],
        [0.4, 3.6],
    ];
    const AREA: Area = Area {
        min: [0.0, 0.0],
        max: [5.0, 4.0],
    };

    fn channels() -> Vec<(usize, usize)> {
        let n = RADIOS.len();
        (0..n)
            .flat_map(|a| (0..n).filter(move |&b| b != a).map(move |b| (a, b)))
            .collect()
    }

    /// The target path the edge filter would report for `people` on channel k: the first
    /// leading edge, i.e. the smallest excess delay, plus a little Gaussian noise; `None` when
    /// nobody is there.
    fn observe(k: usize, t: f64, people: &[[f64; 2]], rng: &mut Pcg64Mcg) -> Option<Observation> {
        let c = channels();
        let (a, b) = c[k % c.len()];
        let delay = people
            .iter()
            .map(|p| excess_delay_ns(RADIOS[a], RADIOS[b], *p))
            .min_by(f64::total_cmp)?;
        let id = |i: usize| DeviceId(u16::try_from(i).unwrap_or(0));
        Some(Observation {
            t,
            channel: (id(a), id(b)),
            tx: RADIOS[a],
            rx: RADIOS[b],
            delay_ns: delay + 0.3 * normal(rng),
        })
    }

    fn near(tracks: &[TrackState], p: [f64; 2], within: f64) -> Option<u32> {
        tracks
            .iter()
            .filter(|k| k.present && dist(k.pos, p) < within)
            .min_by(|a, b| dist(a.pos, p).total_cmp(&dist(b.pos, p)))
            .map(|k| k.id)
    }

    #[test]
    fn a_walker_is_born_tracked_and_dies_when_the_evidence_stops() {
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        let mut tr = Tracker::new(TrackerParams::default(), AREA.into(), &mut rng);
        let walk = |t: f64| [2.5 + 1.2 * (t / 1.2).cos(), 2.0 + 1.2 * (t / 1.2).sin()];
        let mut born = None;
        let mut errors = Vec::new();
        // 600 target paths per second for 10 s.
        for k in 0..6000 {
            let t = f64::from(k) / 600.0;
            let o = observe(k as usize, t, &[walk(t)], &mut rng).unwrap();
            tr.update(&o, &mut rng);
            let tracks = tr.tracks();
            if born.is_none() && !tracks.is_empty() {
                born = Some(t);
            }
            if t > 3.0 {
                assert_eq!(tracks.len(), 1, "one person, one track at {t:.2} s");
                errors.push(dist(tracks[0].pos, walk(t)));
            }
        }
        let born = born.expect("a track was born");
        assert!(born < 1.0, "born after {born:.2} s");
        let rmse = (errors.iter().map(|e| e * e).sum::<f64>() / errors.len() as f64).sqrt();
        assert!(rmse < 0.15, "RMSE {rmse:.3} m");
        assert_eq!(tr.tracks()[0].id, 1);
        assert!(tr.tracks()[0].present);
        // Silence: the supports decay with a 1 s time constant. Present while the total (about
        // 600/s) stays above 20/s (ln 30 ≈ 3.4 s) and three ellipses each above 3/s: spread
        // over the 15 ellipses of six radios that is 40/s each, ln(40/3) ≈ 2.6 s. Dead when the
        // total falls below 3/s (ln 200 ≈ 5.3 s).
        let mut gone_present = None;
        let mut died = None;
        for k in 1..=100 {
            let t = 10.0 + f64::from(k) * 0.1;
            let dead = tr.advance(t, &mut rng);
            if gone_present.is_none() && tr.tracks().iter().all(|k| !k.present) {
                gone_present = Some(t - 10.0);
            }
            if !dead.is_empty() {
                assert_eq!(dead, vec![1]);
                died = Some(t - 10.0);
                break;
            }
        }
        let (gone, died) = (gone_present.unwrap(), died.expect("the track died"));
        assert!((2.3..3.0).contains(&gone), "not present after {gone:.1} s");
        assert!((4.8..6.0).contains(&died), "died after {died:.1} s");
        assert!(tr.tracks().is_empty());
    }

    #[test]
    fn clutter_alone_gives_no_track() {
        // 60 false target paths per second at uniform delays over 0–30 ns, for 30 s.
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        let mut tr = Tracker::new(TrackerParams::default(), AREA.into(), &mut rng);
        for k in 0..1800 {
            let t = f64::from(k) / 60.0;
            let mut o = observe(k as usize, t, &[[2.0, 2.0]], &mut rng).unwrap();
            o.delay_ns = rng.random_range(0.0..30.0);
            tr.update(&o, &mut rng);
            assert!(tr.tracks().is_empty(), "a track from clutter at {t:.1} s");
        }
    }

    #[test]
    fn two_people_walking_in_two_corners_keep_their_ids() {
        // Alice circles in the lower left, Bob in the upper right, never nearer than 1.6 m;
        // each channel reports only the nearer one. (People walking through each other:
        // `two_people_crossing_keep_their_ids`.)
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let mut tr = Tracker::new(TrackerParams::default(), AREA.into(), &mut rng);
        let alice = |t: f64| [1.4 + 0.6 * (t * 1.2).cos(), 1.3 + 0.6 * (t * 1.2).sin()];
        let bob = |t: f64| [3.7 + 0.5 * (t * 0.9).sin(), 2.7 + 0.5 * (t * 0.9).cos()];
        let mut ids: Option<(u32, u32)> = None;
        let (mut both, mut n) = (0, 0);
        for k in 0..12_000 {
            let t = f64::from(k) / 600.0;
            let o = observe(k as usize, t, &[alice(t), bob(t)], &mut rng).unwrap();
            tr.update(&o, &mut rng);
            if t < 4.0 || k % 60 != 0 {
                continue;
            }
            let tracks = tr.tracks();
            n += 1;
            if let (Some(a), Some(b)) = (near(&tracks, alice(t), 0.5), near(&tracks, bob(t), 0.5)) {
                assert_ne!(a, b);
                both += 1;
                match ids {
                    None => ids = Some((a, b)),
                    Some(first) => assert_eq!((a, b), first, "ids swapped at {t:.1} s"),
                }
            }
        }
        let share = f64::from(both) / f64::from(n);
        assert!(
            share > 0.9,
            "both tracked {:.0} % of the time",
            100.0 * share
        );
    }

    /// Alice and Bob walk to and fro along the diagonals of a 3.4 m × 2.4 m rectangle at about
    /// 1 m/s and pass each other in its middle every 4 s, 0.3 s apart; each channel reports
    /// only the nearer one. Whether the tracker, with `p`, follows both for 14 s under the ids
    /// it first gave them (sampled at 10 Hz while they are more than 1.5 m apart; each covered
    /// by a present track within 0.6 m in 70 % of those samples at least).
    fn crossing_keeps_ids(p: TrackerParams, seed: u64) -> bool {
        let mut rng = Pcg64Mcg::seed_from_u64(100 + seed);
        let mut tr = Tracker::new(p, AREA.into(), &mut rng);
        let to_and_fro = |a: [f64; 2], b: [f64; 2], t: f64| {
            let u = (t / 4.0) % 2.0;
            let s = if u < 1.0 { u } else { 2.0 - u };
            [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])]
        };
        let start = 0.5 + 0.1 * seed as f64;
        let alice = |t: f64| to_and_fro([0.8, 0.8], [4.2, 3.2], t + start);
        let bob = |t: f64| to_and_fro([0.8, 3.2], [4.2, 0.8], t + start + 0.3);
        let (mut ids, mut kept, mut both, mut n) = (None, true, 0, 0);
        for k in 0..600 * 14 {
            let t = f64::from(k) / 600.0;
            let o = observe(k as usize, t, &[alice(t), bob(t)], &mut rng).unwrap();
            tr.update(&o, &mut rng);
            if t < 2.0 || k % 60 != 0 || dist(alice(t), bob(t)) < 1.5 {
                continue;
            }
            n += 1;
            let tracks = tr.tracks();
            if let (Some(a), Some(b)) = (near(&tracks, alice(t), 0.6), near(&tracks, bob(t), 0.6)) {
                both += 1;
                kept &= a != b && *ids.get_or_insert((a, b)) == (a, b);
            }
        }
        kept && f64::from(both) > 0.7 * f64::from(n)
    }

    #[test]
    fn two_people_crossing_keep_their_ids() {
        // Through an encounter both tracks go on as they came; without encounters they stop
        // where the two meet and then both follow whoever's echoes pull harder (measured over
        // twenty seeds: ids kept through three crossings in 19 runs with encounters, in none
        // without).
        let runs = |p: TrackerParams| (0..6).filter(|&s| crossing_keeps_ids(p, s)).count();
        let with = runs(TrackerParams::default());
        let without = runs(TrackerParams {
            encounter_m: 0.0,
            ..TrackerParams::default()
        });
        assert!(with >= 5, "ids kept in {with} of 6 runs with encounters");
        assert!(without <= 2, "ids kept in {without} of 6 runs without");
    }

    #[test]
    fn the_offset_is_estimated() {
        // Every target path arrives 0.6 ns early (the thesis' median offset, sign as measured):
        // the offset converges near −0.6 ns and the track stays on the person.
        let mut rng = Pcg64Mcg::seed_from_u64(4);
        let mut tr = Tracker::new(TrackerParams::default(), AREA.into(), &mut rng);
        let walk = |t: f64| [2.5 + 1.2 * (t / 1.2).cos(), 2.0 + 1.2 * (t / 1.2).sin()];
        for k in 0..24_000 {
            let t = f64::from(k) / 600.0;
            let mut o = observe(k as usize, t, &[walk(t)], &mut rng).unwrap();
            o.delay_ns -= 0.6;
            tr.update(&o, &mut rng);
        }
        assert!(
            (tr.offset_ns() + 0.6).abs() < 0.15,
            "offset {:.3} ns",
            tr.offset_ns()
        );
        let e = dist(tr.tracks()[0].pos, walk(40.0));
        assert!(e < 0.25, "error {e:.3} m");
    }

    #[test]
    fn a_later_edge_of_a_cir_never_starts_a_search() {
        let mut rng = Pcg64Mcg::seed_from_u64(5);
        let mut tr = Tracker::new(TrackerParams::default(), AREA.into(), &mut rng);
        let first = observe(0, 1.0, &[[2.0, 2.0]], &mut rng).unwrap();
        assert_eq!(tr.update(&first, &mut rng).0, Assignment::Searcher);
        // The same CIR's later leading edge, farther, explained by nobody.
        let later = Observation {
            delay_ns: first.delay_ns + 8.0,
            ..first
        };
        assert_eq!(tr.update_later(&later, &mut rng).0, Assignment::Unexplained);
        // Given as a first edge, the same target path goes to the searcher.
        let next = Observation { t: 1.01, ..later };
        assert_eq!(tr.update(&next, &mut rng).0, Assignment::Searcher);
    }

    /// The 5 m × 4 m room without its corner x > 2.5, y > 2 (an L).
    fn l_floor() -> Floor {
        Floor::outline(vec![
            [0.0, 0.0],
            [5.0, 0.0],
            [5.0, 2.0],
            [2.5, 2.0],
            [2.5, 4.0],
            [0.0, 4.0],
        ])
        .unwrap()
    }

    #[test]
    fn the_floor_outline_includes_its_edges_and_excludes_the_cut_corner() {
        let f = l_floor();
        assert_eq!(f.area, AREA);
        for inside in [
            [1.0, 1.0],
            [4.0, 1.0],
            [1.0, 3.0],
            [0.0, 0.0],
            [5.0, 1.0],
            [2.5, 3.0],
        ] {
            assert!(f.contains(inside), "{inside:?}");
        }
        for outside in [[4.0, 3.0], [2.6, 2.1], [-0.1, 1.0], [5.0, 4.0]] {
            assert!(!f.contains(outside), "{outside:?}");
        }
        assert!(Floor::outline(vec![[0.0, 0.0], [1.0, 0.0]]).is_none());
        let mut rng = Pcg64Mcg::seed_from_u64(2);
        let drawn: Vec<[f64; 2]> = (0..4000).map(|_| f.sample(&mut rng)).collect();
        assert!(drawn.iter().all(|p| f.contains(*p)));
        // Uniform over the L: its arm x > 2.5 is 2.5 × 2 of its 15 m².
        let arm = drawn.iter().filter(|p| p[0] > 2.5).count() as f64 / 4000.0;
        assert!((arm - 5.0 / 15.0).abs() < 0.03, "{arm}");
    }

    #[test]
    fn a_wall_margin_keeps_the_floor_that_far_inside_every_wall() {
        // The L of 5 × 4 m less its 2.5 × 2 m corner, with 0.3 m along its walls.
        let f = l_floor().with_margin(0.3).unwrap();
        for inside in [
            [0.35, 0.35],
            [1.0, 1.0],
            [4.65, 1.0],
            [2.1, 3.6],
            [2.0, 1.7],
        ] {
            assert!(f.contains(inside), "{inside:?}");
        }
        // 0.2 m from an outer wall, 0.2 m from each inner wall of the cut corner, 0.28 m from
        // the inner corner itself (though 0.2 m from the line of each wall), and the cut
        // corner's floor.
        for outside in [
            [0.2, 1.0],
            [4.8, 1.0],
            [2.7, 1.8],
            [2.3, 2.5],
            [2.3, 1.8],
            [4.0, 3.0],
        ] {
            assert!(!f.contains(outside), "{outside:?}");
        }
        // A box: its sides move in by the margin.
        let b = Floor::from(AREA).with_margin(0.5).unwrap();
        assert!(b.contains([0.5, 0.5]) && b.contains([4.5, 3.5]));
        assert!(!b.contains([0.49, 2.0]) && !b.contains([2.0, 3.51]));
        // Drawn particles keep the margin too.
        let mut rng = Pcg64Mcg::seed_from_u64(4);
        assert!((0..2000).all(|_| f.contains(f.sample(&mut rng))));
        // A margin that leaves nothing, or a negative one, is refused.
        assert!(Floor::from(AREA).with_margin(2.1).is_none());
        // A box 1.2 m wide less 0.6 m leaves a line, 1.99 m of a 4 m box a 2 cm strip.
        let square = |w: f64| {
            Floor::from(Area {
                min: [0.0, 0.0],
                max: [w, w],
            })
        };
        assert!(square(1.2).with_margin(0.6).is_none());
        assert!(square(4.0).with_margin(1.99).is_none());
        assert!(square(2.0).with_margin(0.9).is_some());
        assert!(l_floor().with_margin(-0.1).is_none());
        assert!(l_floor().with_margin(f64::NAN).is_none());
        assert_eq!(l_floor().with_margin(0.0), Some(l_floor()));
    }

    #[test]
    fn no_particle_enters_floor_outside_the_outline() {
        // Target paths that only a person standing in the cut-out corner would give: in the
        // box a track is born there; on the L no particle ever goes there.
        let corner = [4.0, 3.0];
        let with_margin = l_floor().with_margin(0.3).unwrap();
        for (floor, expect_track_there) in [
            (Floor::from(AREA), true),
            (l_floor(), false),
            (with_margin, false),
        ] {
            let mut rng = Pcg64Mcg::seed_from_u64(3);
            let mut tr = Tracker::new(TrackerParams::default(), floor.clone(), &mut rng);
            let mut there = false;
            for k in 0..3000 {
                let t = f64::from(k) / 600.0;
                let o = observe(k as usize, t, &[corner], &mut rng).unwrap();
                tr.update(&o, &mut rng);
                there |= near(&tr.tracks(), corner, 0.5).is_some();
                let clouds = tr.tracks.iter().map(|k| &k.cloud).chain([&tr.searcher]);
                for c in clouds {
                    assert!(
                        c.particles.iter().all(|q| floor.contains([q.x, q.y])),
                        "a particle left the floor at {t:.2} s"
                    );
                }
            }
            assert_eq!(there, expect_track_there);
        }
    }

    #[test]
    fn association_probabilities_by_hand() {
        // Likelihoods 3 and 1 against a clutter density of 1: 3/5 and 1/5, the rest clutter.
        let soft = association_probabilities(&[3.0, 1.0], 0, 1.0, 1.0);
        assert!((soft[0] - 0.6).abs() < 1e-12 && (soft[1] - 0.2).abs() < 1e-12);
        assert_eq!(
            association_probabilities(&[3.0, 1.0], 0, 1.0, 0.0),
            [1.0, 0.0]
        );
        let half = association_probabilities(&[3.0, 1.0], 0, 1.0, 0.5);
        assert!((half[0] - 0.8).abs() < 1e-12 && (half[1] - 0.1).abs() < 1e-12);
    }

    /// Four particles on two ellipses of the channel (0, 0) → (4, 0): two where the excess
    /// delay is 1 m / c (at (2, 1.5): 2 × 2.5 m − 4 m), two at (2, 0.75) (2 × 2.136 m − 4 m).
    fn two_ellipse_cloud() -> (Cloud, Observation, f64, f64) {
        let q = |x, y| Particle {
            x,
            y,
            vx: 0.0,
            vy: 0.0,
        };
        let cloud = Cloud {
            particles: vec![q(2.0, 1.5), q(2.0, 1.5), q(2.0, 0.75), q(2.0, 0.75)],
            weights: vec![0.25; 4],
            scratch: Vec::new(),
            picks: Vec::new(),
        };
        let c = 0.299_792_458; // m/ns
        let far = 1.0 / c;
        let near = (2.0 * (4.0f64 + 0.5625).sqrt() - 4.0) / c;
        let o = Observation {
            t: 0.0,
            channel: (DeviceId(0), DeviceId(1)),
            tx: [0.0, 0.0],
            rx: [4.0, 0.0],
            delay_ns: far,
        };
        (cloud, o, far, near)
    }

    #[test]
    fn a_track_contradicted_by_first_edges_more_than_supported_is_not_present() {
        // τ = 1 s: each contradiction adds exactly 1/τ = 1, so the counts below are exact.
        let p = TrackerParams {
            support_tau_s: 1.0,
            ..TrackerParams::default()
        };
        let mut rng = Pcg64Mcg::seed_from_u64(5);
        let mut tr = Tracker::new(p, Floor::from(AREA), &mut rng);
        // A track at (2, 0.75), supported at 40/s on three ellipses, at t = 0.
        let (cloud, o, far, near) = two_ellipse_cloud();
        let mut cloud = cloud;
        cloud.particles.truncate(0);
        cloud.particles.extend([2.0; 4].map(|x| Particle {
            x,
            y: 0.75,
            vx: 0.0,
            vy: 0.0,
        }));
        let e = |a, b| (DeviceId(a), DeviceId(b));
        tr.tracks.push(Track {
            id: 1,
            cloud,
            support: 40.0,
            support_t: 0.0,
            ellipses: vec![
                (e(0, 1), 10.0, 0.0),
                (e(0, 2), 10.0, 0.0),
                (e(1, 2), 10.0, 0.0),
            ],
            born: -10.0,
            close_since: None,
            encounter_since: None,
            contradiction: 0.0,
            contradiction_t: 0.0,
        });
        tr.now = 0.0;
        let present = |tr: &Tracker| tr.state(&tr.tracks[0]).present;
        let count = |tr: &mut Tracker, o: &Observation| {
            let at_mean = tr.excess_at_means(o);
            tr.count_contradictions(o, &at_mean);
        };
        assert!(present(&tr));
        // A first edge at the far ellipse (1 m of excess path) came more than support_ns after
        // the track's own excess delay (near, 0.27 m): it contradicts the track, 1/τ each.
        assert!(far - p.support_ns > near);
        for _ in 0..60 {
            count(&mut tr, &o);
        }
        assert_eq!(tr.tracks[0].contradiction, 60.0);
        // 60/s against 1.5 × 40/s: still present; one more and it is not.
        assert!(present(&tr));
        count(&mut tr, &o);
        assert!(!present(&tr));
        // A first edge at the track's own delay, or one within support_ns after it, does not
        // contradict it; the rate decays with the support's time constant.
        for delay_ns in [near, near + 0.9 * p.support_ns] {
            count(&mut tr, &Observation { delay_ns, ..o });
        }
        assert_eq!(tr.tracks[0].contradiction, 61.0);
        let k = &tr.tracks[0];
        let later = k.contradiction_at(p.support_tau_s, p.support_tau_s);
        assert!((later - 61.0 / std::f64::consts::E).abs() < 1e-9);
        // A late first edge counts decayed to the rate's time: 0.1 s late, e^−0.1.
        count(&mut tr, &Observation { t: -0.1, ..o });
        let late = 61.0 + (-0.1f64).exp();
        assert!((tr.tracks[0].contradiction - late).abs() < 1e-12);
        assert_eq!(tr.tracks[0].contradiction_t, 0.0);
        // A later leading edge says nothing of who was nearer: it contradicts nobody.
        let (a, _) = tr.update_later(&o, &mut rng);
        assert_ne!(a, Assignment::Late);
        assert!((tr.tracks[0].contradiction - late).abs() < 1e-12);
        // A first edge through `update` is counted.
        let (a, _) = tr.update(&o, &mut rng);
        assert_ne!(a, Assignment::Late);
        assert!((tr.tracks[0].contradiction - (late + 1.0)).abs() < 1e-12);
    }

    #[test]
    fn a_target_path_surely_a_tracks_weighs_it_by_its_tempered_likelihood() {
        let p = TrackerParams::default();
        let (mut cloud, o, far, near) = two_ellipse_cloud();
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        // The Cauchy likelihood with its clutter floor, written out.
        let l = |r: f64| {
            let g = p.gamma_ns;
            (1.0 - p.clutter) / (std::f64::consts::PI * g * (1.0 + (r / g).powi(2)))
                + p.clutter / p.clutter_window_ns
        };
        let d = cloud.delays(&o);
        let total = cloud.likelihood(&d, &o, 0.0, &p);
        assert!((total - 0.5 * (l(0.0) + l(far - near))).abs() < 1e-12);
        cloud.weigh_mixture(&d, &o, 0.0, &p, 1.0, total, None, &AREA.into(), &mut rng);
        let ratio = (l(0.0) / l(far - near)).powf(p.tempering);
        assert!((cloud.weights[0] / cloud.weights[2] - ratio).abs() < 1e-9);
        assert!((cloud.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn a_target_path_surely_someone_elses_only_says_this_person_was_not_nearer() {
        let p = TrackerParams::default();
        let (mut cloud, o, far, near) = two_ellipse_cloud();
        let mut rng = Pcg64Mcg::seed_from_u64(3);
        let d = cloud.delays(&o);
        let l = cloud.likelihood(&d, &o, 0.0, &p);
        // Without a cut (a later edge) it says nothing: the weights stay equal.
        cloud.weigh_mixture(&d, &o, 0.0, &p, 0.0, l, None, &AREA.into(), &mut rng);
        assert!(cloud.weights.iter().all(|w| (w - 0.25).abs() < 1e-12));
        // A first edge at `far`: the particles nearer than it lose `occlusion_weight`^α
        // against the others.
        let cut = 0.5 * (far + near);
        cloud.weigh_mixture(&d, &o, 0.0, &p, 0.0, l, Some(cut), &AREA.into(), &mut rng);
        let ratio = p.occlusion_weight.powf(p.tempering);
        assert!((cloud.weights[2] / cloud.weights[0] - ratio).abs() < 1e-9);
    }

    #[test]
    fn largest_std_by_hand() {
        // Diagonal: the larger standard deviation. Rotated 45°: eigenvalues of
        // [[2.5, 1.5], [1.5, 2.5]] are 4 and 1.
        assert!((largest_std([[4.0, 0.0], [0.0, 1.0]]) - 2.0).abs() < 1e-12);
        assert!((largest_std([[2.5, 1.5], [1.5, 2.5]]) - 2.0).abs() < 1e-12);
    }
}
