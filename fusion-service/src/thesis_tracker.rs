//! The person tracker of thesis P5 §5.2, exactly: a bootstrap particle filter over the
//! person's floor position.
//!
//! - **Prediction** (eq. 5.15–5.16): every particle moves by Δt·η, η ~ N(0, σ_η²) per axis, with
//!   Δt the time since the previous target path.
//! - **Update** (eq. 5.17–5.18): each target path τ̂ (ns after the first path) on the channel
//!   tx → rx weights particle p by a Cauchy density of τ̂ − τ_p with scale γ, where
//!   τ_p = (‖p_tx − p‖ + ‖p_rx − p‖ − ‖p_tx − p_rx‖)/c is the particle's excess delay.
//! - **Resampling** after every update (systematic); the **estimate** is the particle mean.
//!
//! Where the text is silent: particles start uniformly over the given floor area; resampling is
//! systematic (one uniform draw); a target path whose likelihood vanishes for every particle
//! (all weights underflow) leaves the particles as they are.
//!
//! Pure: the random generator and the measurement times are passed in.

use cirrus_protocol::DeviceId;
use rand::{Rng, RngExt};
use rand_distr::{Distribution, Normal};

/// Speed of light, metres per nanosecond.
const C_M_PER_NS: f64 = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;

/// Parameters; the default is thesis P5 Table 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThesisParams {
    /// Particles, N_p.
    pub particles: usize,
    /// Random-walk speed σ_η, m/s.
    pub sigma_eta: f64,
    /// Cauchy scale γ of the target-path error, ns.
    pub gamma_ns: f64,
}

impl Default for ThesisParams {
    fn default() -> Self {
        Self {
            particles: 200,
            sigma_eta: 10.0,
            gamma_ns: 1.0,
        }
    }
}

/// One target path with the geometry of its channel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    /// Time, seconds.
    pub t: f64,
    /// The channel: (transmitter, receiver).
    pub channel: (DeviceId, DeviceId),
    /// Transmitter position, metres.
    pub tx: [f64; 2],
    /// Receiver position, metres.
    pub rx: [f64; 2],
    /// Detected target-path delay after the first path, ns.
    pub delay_ns: f64,
}

/// The floor area particles start in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Area {
    /// Lower corner, metres.
    pub min: [f64; 2],
    /// Upper corner, metres.
    pub max: [f64; 2],
}

impl Area {
    /// The bounding box of `points` grown by `margin` on every side; `None` without points.
    pub fn around(points: impl IntoIterator<Item = [f64; 2]>, margin: f64) -> Option<Area> {
        let mut it = points.into_iter();
        let first = it.next()?;
        let (mut min, mut max) = (first, first);
        for p in it {
            for i in 0..2 {
                min[i] = min[i].min(p[i]);
                max[i] = max[i].max(p[i]);
            }
        }
        Some(Area {
            min: [min[0] - margin, min[1] - margin],
            max: [max[0] + margin, max[1] + margin],
        })
    }
}

/// The tracker's estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Particle mean, metres.
    pub pos: [f64; 2],
    /// Particle covariance, m², [[xx, xy], [xy, yy]].
    pub cov: [[f64; 2]; 2],
}

/// Excess delay of a point on the channel tx → rx, ns (thesis eq. 5.1 minus the direct path).
pub fn excess_delay_ns(tx: [f64; 2], rx: [f64; 2], p: [f64; 2]) -> f64 {
    let d = |a: [f64; 2], b: [f64; 2]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
    (d(tx, p) + d(p, rx) - d(tx, rx)) / C_M_PER_NS
}

/// The Cauchy density with scale γ at `residual` (eq. 5.17 with a Cauchy error).
pub fn cauchy(residual: f64, gamma: f64) -> f64 {
    1.0 / (std::f64::consts::PI * gamma * (1.0 + (residual / gamma).powi(2)))
}

/// Systematic resampling: indices of the particles to keep, for normalised or unnormalised
/// `weights`, with the single uniform draw `u0` in [0, 1).
pub fn systematic_resample(weights: &[f64], u0: f64, out: &mut Vec<usize>) {
    out.clear();
    let n = weights.len();
    let total: f64 = weights.iter().sum();
    if n == 0 || total.is_nan() || total <= 0.0 {
        out.extend(0..n);
        return;
    }
    let step = total / n as f64;
    let mut cumulative = weights[0];
    let mut i = 0;
    for k in 0..n {
        let u = (u0 + k as f64) * step;
        while u > cumulative && i + 1 < n {
            i += 1;
            cumulative += weights[i];
        }
        out.push(i);
    }
}

/// The thesis tracker.
#[derive(Debug, Clone)]
pub struct ThesisTracker {
    p: ThesisParams,
    particles: Vec<[f64; 2]>,
    scratch: Vec<[f64; 2]>,
    weights: Vec<f64>,
    picks: Vec<usize>,
    last_t: Option<f64>,
}

impl ThesisTracker {
    /// Particles spread uniformly over `area`.
    pub fn new(p: ThesisParams, area: Area, rng: &mut impl Rng) -> Self {
        let particles = (0..p.particles)
            .map(|_| {
                [
                    rng.random_range(area.min[0]..=area.max[0]),
                    rng.random_range(area.min[1]..=area.max[1]),
                ]
            })
            .collect();
        Self {
            p,
            particles,
            scratch: Vec::new(),
            weights: vec![1.0; p.particles],
            picks: Vec::new(),
            last_t: None,
        }
    }

    /// The particles.
    pub fn particles(&self) -> &[[f64; 2]] {
        &self.particles
    }

    /// Predict to the observation's time, weight, resample; the new estimate.
    pub fn update(&mut self, o: &Observation, rng: &mut impl Rng) -> Estimate {
        let dt = self.last_t.map_or(0.0, |t| (o.t - t).max(0.0));
        self.last_t = Some(self.last_t.map_or(o.t, |t| t.max(o.t)));
        if dt > 0.0 {
            if let Ok(n) = Normal::new(0.0, self.p.sigma_eta * dt) {
                for q in &mut self.particles {
                    q[0] += n.sample(rng);
                    q[1] += n.sample(rng);
                }
            }
        }
        for (w, q) in self.weights.iter_mut().zip(&self.particles) {
            *w = cauchy(
                o.delay_ns - excess_delay_ns(o.tx, o.rx, *q),
                self.p.gamma_ns,
            );
        }
        systematic_resample(&self.weights, rng.random::<f64>(), &mut self.picks);
        self.scratch.clear();
        self.scratch
            .extend(self.picks.iter().map(|&i| self.particles[i]));
        std::mem::swap(&mut self.particles, &mut self.scratch);
        self.estimate()
    }

    /// Particle mean and covariance.
    pub fn estimate(&self) -> Estimate {
        let n = self.particles.len().max(1) as f64;
        let mx = self.particles.iter().map(|q| q[0]).sum::<f64>() / n;
        let my = self.particles.iter().map(|q| q[1]).sum::<f64>() / n;
        let (mut xx, mut xy, mut yy) = (0.0, 0.0, 0.0);
        for q in &self.particles {
            let (dx, dy) = (q[0] - mx, q[1] - my);
            xx += dx * dx;
            xy += dx * dy;
            yy += dy * dy;
        }
        Estimate {
            pos: [mx, my],
            cov: [[xx / n, xy / n], [xy / n, yy / n]],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn excess_delay_is_the_ellipse() {
        // Radios 4 m apart; a point 2 m off the midpoint: 2·√8 − 4 = 1.657 m of excess path.
        let e = excess_delay_ns([0.0, 0.0], [4.0, 0.0], [2.0, 2.0]);
        assert!((e - (2.0 * 8f64.sqrt() - 4.0) / C_M_PER_NS).abs() < 1e-12);
        assert!((e - 5.527).abs() < 1e-3);
        // On the line of sight between them: no excess.
        assert!(excess_delay_ns([0.0, 0.0], [4.0, 0.0], [1.0, 0.0]).abs() < 1e-12);
    }

    #[test]
    fn cauchy_by_hand() {
        // 1/(πγ(1 + (r/γ)²)): at r = 0, 1/π; at r = γ, half of that; at r = 3γ, a tenth.
        assert!((cauchy(0.0, 1.0) - 1.0 / std::f64::consts::PI).abs() < 1e-15);
        assert!((cauchy(1.0, 1.0) / cauchy(0.0, 1.0) - 0.5).abs() < 1e-15);
        assert!((cauchy(3.0, 1.0) / cauchy(0.0, 1.0) - 0.1).abs() < 1e-15);
        assert!((cauchy(-2.0, 2.0) - 1.0 / (std::f64::consts::PI * 2.0 * 2.0)).abs() < 1e-15);
    }

    #[test]
    fn systematic_resampling_by_hand() {
        // Weights 0.1, 0.2, 0.7 (cumulative 0.1, 0.3, 1.0); u0 = 0.5 gives the points
        // 0.5/3, 1.5/3, 2.5/3 = 0.167, 0.5, 0.833 → particles 1, 2, 2.
        let mut out = Vec::new();
        systematic_resample(&[0.1, 0.2, 0.7], 0.5, &mut out);
        assert_eq!(out, vec![1, 2, 2]);
        // Unnormalised weights resample the same.
        systematic_resample(&[1.0, 2.0, 7.0], 0.5, &mut out);
        assert_eq!(out, vec![1, 2, 2]);
        // u0 = 0: the points 0, 1/3, 2/3 → 0, 2, 2.
        systematic_resample(&[0.1, 0.2, 0.7], 0.0, &mut out);
        assert_eq!(out, vec![0, 2, 2]);
        // All weights zero: keep everyone.
        systematic_resample(&[0.0, 0.0], 0.3, &mut out);
        assert_eq!(out, vec![0, 1]);
    }

    #[test]
    fn follows_a_walk_from_exact_target_paths() {
        // Four radios in a 4.2 m × 3.2 m rectangle; a person walks a circle at 1 m/s; every
        // 5 ms one channel reports the exact excess delay.
        let radios = [[0.4, 0.4], [4.6, 0.4], [4.6, 3.6], [0.4, 3.6]];
        let channels: Vec<(usize, usize)> = (0..4)
            .flat_map(|a| (0..4).filter(move |&b| b != a).map(move |b| (a, b)))
            .collect();
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        let area = Area {
            min: [0.0, 0.0],
            max: [5.0, 4.0],
        };
        let mut tracker = ThesisTracker::new(ThesisParams::default(), area, &mut rng);
        let (mut se, mut n) = (0.0, 0usize);
        for k in 0..4000 {
            let t = k as f64 * 0.005;
            let phase = t / 1.2; // 1 m/s on a 1.2 m radius
            let truth = [2.5 + 1.2 * phase.cos(), 2.0 + 1.2 * phase.sin()];
            let (a, b) = channels[k % channels.len()];
            let o = Observation {
                t,
                channel: (
                    DeviceId(u16::try_from(a).unwrap_or(u16::MAX)),
                    DeviceId(u16::try_from(b).unwrap_or(u16::MAX)),
                ),
                tx: radios[a],
                rx: radios[b],
                delay_ns: excess_delay_ns(radios[a], radios[b], truth),
            };
            let e = tracker.update(&o, &mut rng);
            if t > 2.0 {
                se += (e.pos[0] - truth[0]).powi(2) + (e.pos[1] - truth[1]).powi(2);
                n += 1;
            }
        }
        let rmse = (se / n as f64).sqrt();
        assert!(rmse < 0.15, "RMSE {rmse:.3} m");
    }

    #[test]
    fn same_seed_same_track() {
        let area = Area {
            min: [0.0, 0.0],
            max: [5.0, 4.0],
        };
        let run = |seed| {
            let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
            let mut t = ThesisTracker::new(ThesisParams::default(), area, &mut rng);
            let mut last = None;
            for k in 0..200 {
                let o = Observation {
                    t: f64::from(k) * 0.01,
                    channel: (DeviceId(1), DeviceId(2)),
                    tx: [0.0, 0.0],
                    rx: [4.0, 0.0],
                    delay_ns: 5.0,
                };
                last = Some(t.update(&o, &mut rng));
            }
            last.unwrap()
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }
}
