//! Levelling a tilting IMU: from a tag's three-axis accelerometer and gyroscope, the planar
//! readings the calibration (`range_model::imu`) and the tag filter (`imu_tag_filter`) use —
//! the acceleration in the *heading frame* (z up, x the tag's x axis projected onto the floor)
//! and the rate of turn of that frame.
//!
//! The tag's attitude below its heading is its *up vector* u, the room's vertical in the tag's
//! frame (R = R_z(ψ)·R_y(θ)·R_x(φ) gives u = Rᵀ·e_z = (−sin θ, cos θ sin φ, cos θ cos φ)). It
//! is tracked by a complementary filter, a state machine ([`Leveller`]): between samples u
//! turns against the gyroscope's rate, u̇ = u × ω; at each sample it is pulled, with time
//! constant τ, toward the direction of the specific force after the acceleration is taken out
//! of it, since the accelerometer reads a = Rᵀ·(p̈ + g·e_z) = R_tilt(u)ᵀ·(p̈_h + g·e_z), with
//! p̈_h the acceleration in the heading frame. Where that acceleration is known (from the
//! ranges: a starting trajectory, or the tag filter's velocity) the pull can be fast; where it
//! is not, a walk's accelerations tilt the estimate by about |p̈|/g, so the time constant must
//! be long, and the gyroscope's bias then drifts it by about τ·b.
//!
//! Offline ([`level`]) the filter runs forward and backward in time and the two estimates are
//! averaged: the gyroscope bias' drift has opposite signs in the two directions, and so has
//! the lag of the acceleration's leak, so both cancel to first order.
//!
//! A constant horizontal accelerometer bias is indistinguishable from a tilt (a level IMU's
//! gravity reading tilted by b/g), so the levelled readings carry none: the level model's
//! horizontal bias then only holds what changes faster than τ.
//!
//! The heading frame's rate of turn is ψ̇ = (q·sin φ + r·cos φ)/cos θ (Z-Y-X kinematics, ω =
//! (p, q, r)); the levelled acceleration is R_tilt·a − g·e_z.

/// Standard gravity, m/s².
pub const GRAVITY_M_S2: f64 = 9.806_65;

/// Settings of the levelling filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelParams {
    /// Time constant of the pull toward the accelerometer's vertical, s, when the
    /// acceleration is known (a hint is given).
    pub tau_hinted_s: f64,
    /// The same without a hint: long, so that a walk's accelerations barely tilt the estimate.
    pub tau_blind_s: f64,
    /// A sample whose specific force (after the hint) differs from g by more than this does not
    /// pull (a knock, a jolt), m/s².
    pub gate_m_s2: f64,
    /// A gap between samples longer than this restarts the filter from the accelerometer, s.
    pub max_gap_s: f64,
    /// For this long after a (re)start the pull is 1/(time since), a running mean of the
    /// verticals, rather than a first sample's vertical slowly forgotten, s.
    pub warmup_s: f64,
}

impl Default for LevelParams {
    fn default() -> Self {
        Self {
            tau_hinted_s: 2.0,
            tau_blind_s: 20.0,
            gate_m_s2: 3.0,
            max_gap_s: 0.5,
            warmup_s: 0.5,
        }
    }
}

/// One IMU sample, three axes, in the tag's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RawImu {
    /// Time, s.
    pub t: f64,
    /// Specific force, m/s².
    pub acc: [f64; 3],
    /// Angular rate, rad/s.
    pub gyr: [f64; 3],
}

impl From<&cirrus_protocol::capture::ImuRecord> for RawImu {
    fn from(r: &cirrus_protocol::capture::ImuRecord) -> Self {
        Self {
            t: r.t,
            acc: r.acc,
            gyr: r.gyr,
        }
    }
}

impl From<&cirrus_protocol::mesh::Imu> for RawImu {
    fn from(m: &cirrus_protocol::mesh::Imu) -> Self {
        Self {
            t: m.t,
            acc: m.acc.map(f64::from),
            gyr: m.gyr.map(f64::from),
        }
    }
}

impl RawImu {
    /// Whether every number is finite.
    pub fn is_finite(&self) -> bool {
        self.t.is_finite() && self.acc.iter().chain(&self.gyr).all(|v| v.is_finite())
    }
}

/// A levelled sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Levelled {
    /// Time, s.
    pub t: f64,
    /// Acceleration along the heading frame's x (forward) and y (left), m/s².
    pub acc: [f64; 2],
    /// Rate of turn of the heading frame, rad/s.
    pub yaw_rate: f64,
    /// Specific force along the vertical, m/s² (gravity plus the vertical acceleration).
    pub acc_up: f64,
    /// The up vector in the tag's frame (unit).
    pub up: [f64; 3],
}

/// The complementary filter on the up vector (module documentation).
#[derive(Debug, Clone, PartialEq)]
pub struct Leveller {
    p: LevelParams,
    /// The gyroscope's bias where known, taken out of the rate the up vector turns by.
    gyr_bias: [f64; 3],
    up: Option<[f64; 3]>,
    last: Option<RawImu>,
    /// Time since the (re)start, s (`warmup_s`).
    elapsed: f64,
}

impl Leveller {
    /// A filter that starts from the first sample's specific force.
    pub fn new(p: LevelParams) -> Self {
        Self {
            p,
            gyr_bias: [0.0; 3],
            up: None,
            last: None,
            elapsed: 0.0,
        }
    }

    /// A filter that starts from `up`, taken as settled.
    pub fn starting_at(p: LevelParams, up: [f64; 3]) -> Self {
        Self {
            p,
            gyr_bias: [0.0; 3],
            up: normalize(up),
            last: None,
            elapsed: f64::INFINITY,
        }
    }

    /// The current up vector.
    pub fn up(&self) -> Option<[f64; 3]> {
        self.up
    }

    /// Takes `b`, the gyroscope's bias as far as it is known, out of the rate the up vector
    /// turns by from now on (the levelled rate of turn stays the raw one's, so that whoever
    /// estimates the bias from it keeps seeing it). A tilted up vector turns about the tag's
    /// z axis too: a z bias b_z drifts a tilt θ by b_z·sin θ per second, which the pull holds
    /// at about that times τ.
    pub fn set_gyr_bias(&mut self, b: [f64; 3]) {
        if b.iter().all(|v| v.is_finite()) {
            self.gyr_bias = b;
        }
    }

    /// Takes sample `s` (in either direction of time, as long as it is monotone) and the
    /// acceleration in the heading frame at its time where known; returns it levelled.
    /// Non-finite samples are ignored (`None`).
    pub fn update(&mut self, s: RawImu, hint: Option<[f64; 2]>) -> Option<Levelled> {
        if !s.is_finite() || hint.is_some_and(|h| !h.iter().all(|v| v.is_finite())) {
            return None;
        }
        // A seeded filter's first sample only pulls; a gap restarts the filter.
        let dt = self.last.map_or(Some(0.0), |l| Some(s.t - l.t));
        let restart = dt.is_none_or(|d| d.abs() > self.p.max_gap_s);
        let up = match (self.up, restart) {
            (Some(u), false) => {
                // Midpoint rate over the step, the known bias out (u̇ = u × (ω − b)).
                let l = self.last.unwrap_or(s);
                let dt = dt.unwrap_or(0.0);
                let u = turn(u, &l, &s, self.gyr_bias);
                let tau = if hint.is_some() {
                    self.p.tau_hinted_s
                } else {
                    self.p.tau_blind_s
                };
                self.elapsed += dt.abs();
                let tau = if self.elapsed < self.p.warmup_s {
                    self.elapsed
                } else {
                    tau
                };
                let k = (dt.abs() / tau).min(1.0);
                match self.vertical(&s, u, hint) {
                    Some(m) => normalize([0, 1, 2].map(|i| (1.0 - k) * u[i] + k * m[i])),
                    None => Some(u),
                }
            }
            // A (re)start: the specific force's direction, or the last estimate.
            _ => {
                self.elapsed = 0.0;
                normalize(s.acc).or(self.up)
            }
        };
        self.last = Some(s);
        self.up = up;
        up.map(|u| levelled(&s, u))
    }

    /// The vertical the accelerometer shows at `s`, given the current estimate `u` and the
    /// heading-frame acceleration `hint`: a − R_tiltᵀ·(p̈_h, 0), normalised; `None` when its
    /// length is more than the gate from g.
    fn vertical(&self, s: &RawImu, u: [f64; 3], hint: Option<[f64; 2]>) -> Option<[f64; 3]> {
        let f = match hint {
            Some(h) => {
                let r = tilt(u);
                // R_tiltᵀ·(h, 0): rows of R_tilt are the heading frame's axes in the tag's.
                [0, 1, 2].map(|j| s.acc[j] - (r[0][j] * h[0] + r[1][j] * h[1]))
            }
            None => s.acc,
        };
        let n = norm(f);
        ((n - GRAVITY_M_S2).abs() <= self.p.gate_m_s2)
            .then(|| f.map(|v| v / n))
            .filter(|_| n > 0.0)
    }
}

/// Levels `samples` (sorted by time) offline: the filter forward and backward, the two up
/// vectors averaged (each pass started from the other's settled end, after a first forward
/// pass); `hint(t)` is the heading-frame acceleration at `t` where known.
pub fn level(
    samples: &[RawImu],
    p: LevelParams,
    hint: &dyn Fn(f64) -> Option<[f64; 2]>,
) -> Vec<Levelled> {
    let good: Vec<RawImu> = samples.iter().copied().filter(RawImu::is_finite).collect();
    let pass = |up: Option<[f64; 3]>, order: &mut dyn Iterator<Item = &RawImu>| {
        let mut f = match up {
            Some(u) => Leveller::starting_at(p, u),
            None => Leveller::new(p),
        };
        let ups: Vec<Option<[f64; 3]>> = order
            .map(|s| f.update(*s, hint(s.t)).map(|l| l.up))
            .collect();
        (ups, f.up)
    };
    // A first pass forward seeds the backward one with a settled estimate at the end, whose
    // own end then seeds the forward one: neither starts from a vertical a motion tilts.
    let (_, end) = pass(None, &mut good.iter());
    let (mut b, start) = pass(end, &mut good.iter().rev());
    let (f, _) = pass(start, &mut good.iter());
    b.reverse();
    good.iter()
        .zip(f.into_iter().zip(b))
        .filter_map(|(s, (f, b))| {
            let u = match (f, b) {
                (Some(f), Some(b)) => normalize([f[0] + b[0], f[1] + b[1], f[2] + b[2]]),
                (f, b) => f.or(b),
            }?;
            Some(levelled(s, u))
        })
        .collect()
}

/// A tilt that follows the gyroscope alone ([`fit_gyro_tilt`]): the up vector at the first
/// sample and the biases that the levelled readings ([`integrate`]) have taken out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GyroTilt {
    /// The up vector at the first sample (unit).
    pub up0: [f64; 3],
    /// The gyroscope's bias, rad/s.
    pub gyr_bias: [f64; 3],
    /// The accelerometer's constant horizontal bias, in the heading frame, m/s².
    pub acc_bias: [f64; 2],
}

/// `samples` (finite, sorted by time) levelled along the up vector the gyroscope gives, with
/// no pull toward the accelerometer: u̇ = u × (ω − b) from `tilt.up0` at the first sample.
/// The readings have `tilt`'s biases taken out (the gyroscope's from the rate of turn too).
pub fn integrate(samples: &[RawImu], tilt: &GyroTilt) -> Vec<Levelled> {
    let b = tilt.gyr_bias;
    let mut u = tilt.up0;
    let mut last: Option<RawImu> = None;
    samples
        .iter()
        .map(|s| {
            let s = RawImu {
                gyr: [0, 1, 2].map(|i| s.gyr[i] - b[i]),
                ..*s
            };
            if let Some(l) = last {
                u = normalize(turn(u, &l, &s, [0.0; 3])).unwrap_or(u);
            }
            last = Some(s);
            let mut out = levelled(&s, u);
            out.acc = [0, 1].map(|i| out.acc[i] - tilt.acc_bias[i]);
            out
        })
        .collect()
}

/// The up vector of pitch θ and roll φ: (−sin θ, cos θ sin φ, cos θ cos φ).
fn up_of(pitch: f64, roll: f64) -> [f64; 3] {
    [
        -pitch.sin(),
        pitch.cos() * roll.sin(),
        pitch.cos() * roll.cos(),
    ]
}

/// Unknowns of [`fit_gyro_tilt`]: starting pitch and roll, the gyroscope's x and y bias, the
/// accelerometer's horizontal bias.
const TILT_UNKNOWNS: usize = 6;

/// [`fit_gyro_tilt`] needs hinted samples over at least this, s: a gyroscope bias shows as a
/// tilt that grows, 0.01 rad in 5 s at 0.002 rad/s.
pub const MIN_TILT_FIT_S: f64 = 5.0;

/// The tilt from the gyroscope alone whose levelled accelerations come closest (least
/// squares) to `hint(t)`, the heading-frame acceleration where known (a starting trajectory's).
///
/// Six unknowns for the whole of `samples` (finite, sorted by time, no gap longer than
/// `max_gap_s`): the starting pitch and roll (from `up0`), the gyroscope's x and y bias (from
/// 0), and a horizontal accelerometer bias constant in the heading frame (from 0; a bias
/// constant in the tag's frame is that while the tilt stays small: within 3 % at 0.25 rad).
/// The gyroscope's z bias is given (`gyr_bias_z`: the starting trajectory's, which is the
/// bias of the levelled rate of turn, (b_y·sin φ + b_z·cos φ)/cos θ — close to b_z for a
/// small tilt; what it misses shifts the fitted x and y bias by about that times tan θ while
/// the readings stay right): turning about z moves a tilted up vector, so it must be out of
/// the integral too. With its bias out a gyroscope drifts only by its noise
/// (the simulated 200 Hz MEMS, 0.005 rad/s per sample: 0.003 rad in a minute), so the tilt
/// needs no pull toward the accelerometer's vertical — the pull through which a hinted
/// levelling ([`level`]) takes a starting trajectory's slow errors in as tilt. Six numbers
/// for a whole capture cannot follow those errors.
///
/// A wrong starting up vector is a fixed error of the vertical in the room, which turns with
/// the heading in the heading frame; a constant accelerometer bias stays put there; a
/// gyroscope bias's error grows while the heading holds and circles while the tag turns. At
/// a steady rate of turn ψ̇ that circle's centre, a tilt of about |b|/ψ̇ fixed in the heading
/// frame, reads exactly like an accelerometer bias: only a changing rate of turn or tilt (a
/// walk's) tells the gyroscope's x and y bias from the accelerometer's. Where it cannot, the
/// fitted biases trade along that valley, but the readings come out the same.
///
/// Gauss–Newton with Levenberg–Marquardt damping and forward-difference derivatives. `None`
/// with hinted samples spanning less than [`MIN_TILT_FIT_S`], across a gap or a step back in
/// time, with a non-finite cost at the start, or without a finite result.
pub fn fit_gyro_tilt(
    samples: &[RawImu],
    up0: [f64; 3],
    gyr_bias_z: f64,
    max_gap_s: f64,
    hint: &dyn Fn(f64) -> Option<[f64; 2]>,
) -> Option<GyroTilt> {
    const N: usize = TILT_UNKNOWNS;
    // A NaN time counts as a gap.
    let gap = |w: &[RawImu]| {
        let dt = w[1].t - w[0].t;
        !(0.0..=max_gap_s).contains(&dt)
    };
    if samples.windows(2).any(gap) {
        return None;
    }
    let hints: Vec<Option<[f64; 2]>> = samples.iter().map(|s| hint(s.t)).collect();
    let mut hinted = samples.iter().zip(&hints).filter(|(_, h)| h.is_some());
    let first = hinted.next().map(|(s, _)| s.t);
    let last = hinted.next_back().map(|(s, _)| s.t);
    if !matches!((first, last), (Some(a), Some(b)) if b - a >= MIN_TILT_FIT_S) {
        return None;
    }
    let tilt_of = |x: &[f64; N]| GyroTilt {
        up0: up_of(x[0], x[1]),
        gyr_bias: [x[2], x[3], gyr_bias_z],
        acc_bias: [x[4], x[5]],
    };
    let residuals = |x: &[f64; N]| -> Vec<f64> {
        integrate(samples, &tilt_of(x))
            .iter()
            .zip(&hints)
            .filter_map(|(l, h)| h.map(|h| [l.acc[0] - h[0], l.acc[1] - h[1]]))
            .flatten()
            .collect()
    };
    let cost = |r: &[f64]| r.iter().map(|v| v * v).sum::<f64>();
    let (pitch, roll) = angles(up0);
    let mut x = [pitch, roll, 0.0, 0.0, 0.0, 0.0];
    let mut r = residuals(&x);
    let mut c = cost(&r);
    if !c.is_finite() {
        return None;
    }
    let mut lambda = 1e-3;
    // Difference steps: rad, rad/s, m/s²; a step below a tenth of them ends the search.
    let h = [1e-5, 1e-5, 1e-6, 1e-6, 1e-4, 1e-4];
    for _ in 0..30 {
        let cols: Vec<Vec<f64>> = (0..N)
            .map(|k| {
                let mut xk = x;
                xk[k] += h[k];
                let rk = residuals(&xk);
                rk.iter().zip(&r).map(|(a, b)| (a - b) / h[k]).collect()
            })
            .collect();
        let mut jtj = nalgebra::SMatrix::<f64, N, N>::zeros();
        let mut jtr = nalgebra::SVector::<f64, N>::zeros();
        for i in 0..N {
            jtr[i] = cols[i].iter().zip(&r).map(|(a, b)| a * b).sum();
            for j in 0..=i {
                let v: f64 = cols[i].iter().zip(&cols[j]).map(|(a, b)| a * b).sum();
                jtj[(i, j)] = v;
                jtj[(j, i)] = v;
            }
        }
        // Damping added in proportion to each diagonal, with a floor, so that an unknown the
        // samples do not show stays put instead of making the system singular.
        let floor = 1e-12 * jtj.trace().max(f64::MIN_POSITIVE);
        let mut moved = false;
        while lambda < 1e8 {
            let mut a = jtj;
            for i in 0..N {
                a[(i, i)] += lambda * jtj[(i, i)].max(floor);
            }
            let Some(step) = a.cholesky().map(|ch| ch.solve(&(-jtr))) else {
                lambda *= 10.0;
                continue;
            };
            let xn: [f64; N] = std::array::from_fn(|i| x[i] + step[i]);
            let rn = residuals(&xn);
            let cn = cost(&rn);
            if cn < c {
                moved = (0..N).any(|i| step[i].abs() >= 0.1 * h[i]);
                (x, r, c) = (xn, rn, cn);
                lambda = (lambda * 0.1).max(1e-9);
                break;
            }
            lambda *= 10.0;
        }
        if !moved {
            break;
        }
    }
    x.iter().all(|v| v.is_finite()).then(|| tilt_of(&x))
}

/// The rotation from the tag's frame to its heading frame for up vector `u`: rows the heading
/// frame's x, y and z axes in the tag's frame (R_y(θ)·R_x(φ)).
pub fn tilt(u: [f64; 3]) -> [[f64; 3]; 3] {
    let (pitch, roll) = angles(u);
    let (sp, cp) = pitch.sin_cos();
    let (sr, cr) = roll.sin_cos();
    [
        [cp, sp * sr, sp * cr],
        [0.0, cr, -sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// (pitch θ, roll φ) of up vector `u`.
pub fn angles(u: [f64; 3]) -> (f64, f64) {
    ((-u[0]).clamp(-1.0, 1.0).asin(), u[1].atan2(u[2]))
}

fn levelled(s: &RawImu, u: [f64; 3]) -> Levelled {
    let r = tilt(u);
    let h = [0, 1, 2].map(|i| r[i][0] * s.acc[0] + r[i][1] * s.acc[1] + r[i][2] * s.acc[2]);
    let (pitch, roll) = angles(u);
    let (sr, cr) = roll.sin_cos();
    // cos θ > 0 as θ = asin(·) ∈ [−π/2, π/2]; near ±π/2 the heading is undefined.
    let yaw_rate = (s.gyr[1] * sr + s.gyr[2] * cr) / pitch.cos().max(1e-3);
    Levelled {
        t: s.t,
        acc: [h[0], h[1]],
        yaw_rate,
        acc_up: h[2],
        up: u,
    }
}

/// The up vector `u` at sample `l` carried to sample `s` (either direction of time): it turns
/// against the gyroscope's midpoint rate less `bias`, u̇ = u × (ω − b).
fn turn(u: [f64; 3], l: &RawImu, s: &RawImu, bias: [f64; 3]) -> [f64; 3] {
    let w = [0, 1, 2].map(|i| 0.5 * (l.gyr[i] + s.gyr[i]) - bias[i]);
    rotate(u, w, -(s.t - l.t))
}

/// `v` turned by angle |w|·dt about `w` (Rodrigues).
fn rotate(v: [f64; 3], w: [f64; 3], dt: f64) -> [f64; 3] {
    let n = norm(w);
    let th = n * dt;
    if n == 0.0 || th == 0.0 {
        return v;
    }
    let k = w.map(|x| x / n);
    let kxv = cross(k, v);
    let kv = k[0] * v[0] + k[1] * v[1] + k[2] * v[2];
    let (s, c) = th.sin_cos();
    [0, 1, 2].map(|i| v[i] * c + kxv[i] * s + k[i] * kv * (1.0 - c))
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn normalize(v: [f64; 3]) -> Option<[f64; 3]> {
    let n = norm(v);
    (n > 0.0 && n.is_finite()).then(|| v.map(|x| x / n))
}

#[cfg(test)]
// Sample counts and indices of 200 Hz series.
#[allow(
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss,
    clippy::cast_precision_loss
)]
mod tests {
    use super::*;

    /// The true heading-frame acceleration of `truth` at `t`.
    fn true_acc(truth: &[(RawImu, [f64; 2])], t: f64) -> [f64; 2] {
        truth[((t * 200.0).round() as usize).min(truth.len() - 1)].1
    }

    /// A tag held at a fixed tilt, turning at `rate` about the vertical and carried round a
    /// circle of radius 1 m at 1 rad/s, sampled at 200 Hz for `secs`: its IMU readings
    /// (biases added to the gyroscope) and the true heading-frame accelerations.
    fn carried(
        pitch: f64,
        roll: f64,
        rate: f64,
        gyr_bias: [f64; 3],
        secs: f64,
    ) -> Vec<(RawImu, [f64; 2])> {
        let n = (secs * 200.0) as usize;
        let up = up_of(pitch, roll);
        (0..n)
            .map(|k| {
                let t = k as f64 / 200.0;
                let yaw = rate * t;
                let r = cirrus_protocol::capture::attitude_matrix([roll, pitch, yaw]);
                // p = (cos t, sin t): p̈ = −p.
                let acc_w = [-t.cos(), -t.sin(), GRAVITY_M_S2];
                let acc = [0, 1, 2].map(|j| (0..3).map(|i| r[i][j] * acc_w[i]).sum());
                // ω = Rᵀ·Ṙ = R_tiltᵀ·(0, 0, ψ̇) = u·ψ̇.
                let gyr = [0, 1, 2].map(|j| up[j] * rate + gyr_bias[j]);
                let (s, c) = yaw.sin_cos();
                let h = [c * acc_w[0] + s * acc_w[1], -s * acc_w[0] + c * acc_w[1]];
                (RawImu { t, acc, gyr }, h)
            })
            .collect()
    }

    /// The worst errors of acceleration and turn over [from_s, to_s].
    fn worst(out: &[Levelled], truth: &[(RawImu, [f64; 2])], from_s: f64, to_s: f64) -> (f64, f64) {
        let mut w: (f64, f64) = (0.0, 0.0);
        for (l, (s, h)) in out.iter().zip(truth) {
            assert_eq!(l.t, s.t);
            if (from_s..=to_s).contains(&l.t) {
                w.0 = w.0.max((l.acc[0] - h[0]).hypot(l.acc[1] - h[1]));
                w.1 = w.1.max((l.yaw_rate - 0.4).abs());
            }
        }
        w
    }

    #[test]
    fn a_tilted_imu_is_levelled_to_the_heading_frames_acceleration_and_turn() {
        // Pitched 0.3 rad and rolled −0.25 rad: 3.8 m/s² of gravity on its x and y axes. With
        // the acceleration known (the hint), the levelled readings are the true ones.
        let truth = carried(0.3, -0.25, 0.4, [0.0; 3], 20.0);
        let raw: Vec<RawImu> = truth.iter().map(|s| s.0).collect();
        let by_t = |t: f64| true_acc(&truth, t);
        let out = level(&raw, LevelParams::default(), &|t| Some(by_t(t)));
        assert_eq!(out.len(), raw.len());
        let (acc, turn) = worst(&out, &truth, 0.0, 20.0);
        assert!(acc < 1e-6 && turn < 1e-9, "off by {acc} m/s², {turn} rad/s");
        let (pitch, roll) = angles(out[2000].up);
        assert!((pitch - 0.3).abs() < 1e-9 && (roll + 0.25).abs() < 1e-9);
    }

    #[test]
    fn without_the_acceleration_a_walk_tilts_the_estimate_by_about_its_share_of_gravity() {
        // Blind, the 1 m/s² of the circle leaks in, low-passed: the levelled acceleration
        // keeps most of it (τ = 5 s against the circle's 6.3 s period: |H| ≈ 0.8 of the
        // forward pass's gain is left; forward and backward together lose less), far better
        // than reading the tilted axes as level (3.8 m/s² of gravity).
        let truth = carried(0.3, -0.25, 0.4, [0.0; 3], 40.0);
        let raw: Vec<RawImu> = truth.iter().map(|s| s.0).collect();
        let out = level(&raw, LevelParams::default(), &|_| None);
        let (acc, turn) = worst(&out, &truth, 5.0, 35.0);
        assert!(acc < 0.35, "levelled acceleration off by {acc} m/s²");
        assert!(turn < 0.01, "rate of turn off by {turn} rad/s");
        let unlevelled = truth
            .iter()
            .map(|(s, h)| (s.acc[0] - h[0]).hypot(s.acc[1] - h[1]))
            .fold(0.0, f64::max);
        assert!(unlevelled > 3.0, "{unlevelled}");
    }

    #[test]
    fn forward_and_backward_cancel_the_gyroscopes_drift() {
        // A gyroscope bias b = 0.01 rad/s on x, the acceleration known (τ = 2 s). One pass
        // drifts u by u × b and pulls it back at 1/τ; turning about the vertical at ψ̇ turns
        // that error at ψ̇ in the tag's frame, so one pass settles |u × b|·τ/√(1 + ψ̇²τ²) off.
        // Backward in time the drift has the other sign and the turn the same: the average
        // keeps only |u × b|·ψ̇τ²/(1 + ψ̇²τ²), and nothing when the tag does not turn. The
        // levelled acceleration is off by g times that angle.
        let p = LevelParams::default();
        let tau = p.tau_hinted_s;
        for rate in [0.0, 0.4] {
            let truth = carried(0.2, 0.1, rate, [0.01, 0.0, 0.0], 40.0);
            let raw: Vec<RawImu> = truth.iter().map(|s| s.0).collect();
            let by_t = |t: f64| true_acc(&truth, t);
            let mut fwd = Leveller::new(p);
            let one: Vec<Levelled> = raw
                .iter()
                .filter_map(|s| fwd.update(*s, Some(by_t(s.t))))
                .collect();
            let both = level(&raw, p, &|t| Some(by_t(t)));
            // Away from the ends, where the passes have settled (within the last τ, the
            // backward pass still has the forward one's error it started from).
            let (acc_one, _) = worst(&one, &truth, 10.0, 30.0);
            let (acc_both, _) = worst(&both, &truth, 10.0, 30.0);
            let u = raw[0].acc.map(|a| a / norm(raw[0].acc));
            let drift = 0.01 * (1.0 - u[0] * u[0]).sqrt();
            let wt = rate * tau;
            let expect_one = GRAVITY_M_S2 * drift * tau / (1.0 + wt * wt).sqrt();
            let expect_both = GRAVITY_M_S2 * drift * rate * tau * tau / (1.0 + wt * wt);
            assert!(
                (acc_one / expect_one - 1.0).abs() < 0.1,
                "turning at {rate}: one pass off by {acc_one} m/s², expected {expect_one}"
            );
            assert!(
                (acc_both - expect_both).abs() < 0.1 * expect_one,
                "turning at {rate}: both off by {acc_both} m/s², expected {expect_both}"
            );
        }
    }

    #[test]
    fn a_known_z_bias_is_taken_out_of_the_up_vectors_turn_but_not_of_the_rate_of_turn() {
        // Pitched 0.2 rad, turning at 0.4 rad/s, gyroscope z bias 0.01 rad/s, the acceleration
        // known (τ = 2 s). The bias turns the up vector about the tag's z axis by
        // 0.01·sin 0.2 rad/s; one pass holds that at τ/√(1 + ψ̇²τ²) of it, g times that in
        // acceleration (0.034 m/s²). With the bias set, nothing is left.
        let p = LevelParams::default();
        let truth = carried(0.2, 0.0, 0.4, [0.0, 0.0, 0.01], 40.0);
        let by_t = |t: f64| Some(true_acc(&truth, t));
        let run = |bias: Option<[f64; 3]>| {
            let mut l = Leveller::new(p);
            if let Some(b) = bias {
                l.set_gyr_bias(b);
            }
            let out: Vec<Levelled> = truth
                .iter()
                .filter_map(|(s, _)| l.update(*s, by_t(s.t)))
                .collect();
            let acc = out
                .iter()
                .zip(&truth)
                .filter(|(l, _)| l.t >= 10.0)
                .map(|(l, (_, h))| (l.acc[0] - h[0]).hypot(l.acc[1] - h[1]))
                .fold(0.0, f64::max);
            (acc, out)
        };
        let wt = 0.4 * p.tau_hinted_s;
        let expect = GRAVITY_M_S2 * 0.01 * 0.2_f64.sin() * p.tau_hinted_s / (1.0 + wt * wt).sqrt();
        let (without, _) = run(None);
        assert!(
            (without / expect - 1.0).abs() < 0.15,
            "{without} m/s², expected {expect}"
        );
        let (with, out) = run(Some([0.0, 0.0, 0.01]));
        assert!(with < 0.05 * expect, "{with} m/s²");
        // The rate of turn keeps the bias (ψ̇ + b_z/cos θ, not rolled) for the filter to find.
        let rate = out[4000].yaw_rate;
        assert!((rate - (0.4 + 0.01 / 0.2_f64.cos())).abs() < 1e-6, "{rate}");
    }

    #[test]
    fn the_gyroscopes_tilt_is_fitted_with_its_biases() {
        // Pitched 0.3 rad and rolled −0.25 rad, turning at 0.4 rad/s while carried round the
        // circle; gyroscope bias (0.003, −0.002, 0.01) rad/s, accelerometer bias
        // (0.1, −0.05) m/s² on x and y. The z bias is given (a starting trajectory's); the
        // fit starts from a level up vector and must find the rest.
        let bias = [0.003, -0.002, 0.01];
        let truth = carried(0.3, -0.25, 0.4, bias, 60.0);
        let acc_bias = [0.1, -0.05, 0.0];
        let raw: Vec<RawImu> = truth
            .iter()
            .map(|(s, _)| RawImu {
                acc: [0, 1, 2].map(|i| s.acc[i] + acc_bias[i]),
                ..*s
            })
            .collect();
        let by_t = |t: f64| Some(true_acc(&truth, t));
        let tilt = fit_gyro_tilt(&raw, [0.0, 0.0, 1.0], bias[2], 0.5, &by_t).unwrap();
        // Turning at a constant rate, a steady tilt error that the x and y bias hold in the
        // tag's frame reads like the accelerometer's bias, so these three trade a little.
        let (pitch, roll) = angles(tilt.up0);
        assert!(
            (pitch - 0.3).abs() < 1e-3 && (roll + 0.25).abs() < 1e-3,
            "{tilt:?}"
        );
        assert!(
            (tilt.gyr_bias[0] - bias[0]).abs() < 2e-4 && (tilt.gyr_bias[1] - bias[1]).abs() < 2e-4,
            "{tilt:?}"
        );
        // The accelerometer's bias in the heading frame: R_tilt·b, horizontal part.
        let r = super::tilt(up_of(0.3, -0.25));
        let expect = [0, 1].map(|i| (0..3).map(|j| r[i][j] * acc_bias[j]).sum::<f64>());
        assert!(
            (tilt.acc_bias[0] - expect[0]).abs() < 0.01
                && (tilt.acc_bias[1] - expect[1]).abs() < 0.01,
            "{tilt:?} against {expect:?}"
        );
        // Its readings are the heading frame's: acceleration and rate of turn.
        let out = integrate(&raw, &tilt);
        let (acc, turn) = worst(&out, &truth, 0.0, 60.0);
        assert!(acc < 1e-4 && turn < 1e-4, "off by {acc} m/s², {turn} rad/s");
        // The hinted levelling of the same samples is further off: the z bias turns the tilted
        // up vector, the x and y bias tilt it, and the pull leaves a tilt error of up to
        // |b|·τ (its two passes cancel part of it), g times that in acceleration.
        let hinted = level(&raw, LevelParams::default(), &by_t);
        let (acc_hinted, _) = worst(&hinted, &truth, 10.0, 50.0);
        assert!(
            acc_hinted > 0.01,
            "hinted levelling off by only {acc_hinted} m/s²"
        );
    }

    #[test]
    fn the_gyroscopes_tilt_needs_finite_hints_over_a_span_and_no_gap() {
        let truth = carried(0.1, 0.1, 0.4, [0.0; 3], 10.0);
        let raw: Vec<RawImu> = truth.iter().map(|s| s.0).collect();
        let up = [0.0, 0.0, 1.0];
        let fit = |raw: &[RawImu], hint: &dyn Fn(f64) -> Option<[f64; 2]>| {
            fit_gyro_tilt(raw, up, 0.0, 0.5, hint)
        };
        let hint = |t: f64| Some(true_acc(&truth, t));
        assert!(fit(&raw, &hint).is_some());
        assert!(fit(&raw, &|_| None).is_none());
        // Hints over less than MIN_TILT_FIT_S, one sample, a non-finite hint.
        assert!(fit(&raw, &|t| (t < 1.0).then(|| true_acc(&truth, t))).is_none());
        assert!(fit(&raw[..1], &hint).is_none());
        assert!(fit(&raw, &|t| Some([f64::NAN, true_acc(&truth, t)[1]])).is_none());
        // A gap, and a step back in time.
        let mut gapped = raw.clone();
        for s in &mut gapped[500..] {
            s.t += 1.0;
        }
        assert!(fit(&gapped, &hint).is_none());
        let mut back = raw.clone();
        back.swap(100, 101);
        assert!(fit(&back, &hint).is_none());
    }

    #[test]
    fn a_level_imu_reads_as_it_is_and_bad_samples_are_skipped() {
        let mut l = Leveller::new(LevelParams::default());
        let s = RawImu {
            t: 0.0,
            acc: [0.3, -0.2, GRAVITY_M_S2],
            gyr: [0.0, 0.0, 0.7],
        };
        let out = l.update(s, None).unwrap();
        let u = out.up;
        assert!(
            u[0] > 0.0 && u[1] < 0.0,
            "the first sample's own vertical: {u:?}"
        );
        let mut l = Leveller::starting_at(LevelParams::default(), [0.0, 0.0, 1.0]);
        l.last = Some(s);
        let out = l
            .update(
                RawImu {
                    t: 0.005,
                    acc: [0.0, 0.0, GRAVITY_M_S2],
                    gyr: [0.0, 0.0, 0.7],
                },
                None,
            )
            .unwrap();
        assert!(out.acc[0].abs() < 1e-12 && out.acc[1].abs() < 1e-12);
        assert!((out.yaw_rate - 0.7).abs() < 1e-12);
        let bad = RawImu {
            t: 0.01,
            acc: [f64::NAN, 0.0, 9.8],
            gyr: [0.0; 3],
        };
        assert!(l.update(bad, None).is_none());
        assert!(l.update(s, Some([f64::INFINITY, 0.0])).is_none());
        assert_eq!(l.up(), Some([0.0, 0.0, 1.0]));
    }
}
