//! The IMU as the trajectory's prior in calibration without ground truth (thesis P2 §4.2–4.3):
//! accelerometer and gyroscope samples are measurements of the trajectory's second and first
//! derivatives (eq. 2.15–2.16, the models of P2 Appendix B), and their biases follow a random
//! walk (eq. 2.19–2.20, the only prior P2 §6.2 put on the state).
//!
//! The trajectory here is the planar pose (x, y, θ) of [`super::joint::Spline`], so the IMU is
//! taken as level — a tag carried flat, or a ground robot without wheel encoders: the
//! accelerometer's x and y read the acceleration rotated into the tag's frame,
//! a = Rᵀ(θ)·p̈ + b_a, and the gyroscope's z reads θ̇ + b_g. Gravity and the other axes
//! carry no planar information and are not used. The biases (three: a_x, a_y, g_z) are
//! piecewise linear over knots `bias_knot_s` apart (P2: cubic B-splines at 5 s).
//!
//! The starting trajectory needs no model and no motion capture: positions from the ranges
//! (least squares over a short window, with a velocity), the heading from the integrated
//! gyroscope, its unknown start and the gyroscope's bias found by aligning the accelerometer's
//! readings, rotated, with the accelerations of those positions, and then the positions made
//! to agree with the accelerometer (a linear least-squares problem once the headings are
//! fixed) ([`start`]).

use super::band::Band;
use super::joint::{Spline, TimedRange};
use crate::imu_level::{level, LevelParams, Levelled, RawImu};

/// How far an IMU's x axis may point up or down before its heading is doubtful, rad (70°:
/// levelling, [`crate::imu_level`], turns any roll and pitch into the heading frame, but the
/// heading is that of the x axis projected onto the floor, which vanishes as it stands up).
pub const MAX_PITCH_RAD: f64 = 1.22;

/// Per device with IMU samples in `capture`: the angle between its x axis and the floor,
/// from its mean specific force (at rest or on average, gravity: pitch = asin(−f_x/|f|)), rad,
/// as a magnitude.
pub fn imu_pitches(
    capture: &cirrus_protocol::capture::Capture,
) -> std::collections::BTreeMap<cirrus_protocol::DeviceId, f64> {
    use cirrus_protocol::capture::Record;
    let mut sums: std::collections::BTreeMap<cirrus_protocol::DeviceId, [f64; 3]> =
        std::collections::BTreeMap::new();
    for r in &capture.records {
        if let Record::Imu(i) = r {
            if i.acc.iter().all(|v| v.is_finite()) {
                let s = sums.entry(i.device).or_default();
                for (sd, ad) in s.iter_mut().zip(i.acc) {
                    *sd += ad;
                }
            }
        }
    }
    sums.into_iter()
        .map(|(id, s)| {
            let n = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt();
            let pitch = if n > 0.0 {
                (s[0] / n).clamp(-1.0, 1.0).asin().abs()
            } else {
                std::f64::consts::FRAC_PI_2
            };
            (id, pitch)
        })
        .collect()
}

/// A tag is read as level ([`steady_and_level`]) when its levelled up vector stays within
/// this of the tag's z axis on average, rad: the gyroscope's z then reads the rate of turn to
/// 0.1 % (cos 0.05), and the tilt reads as an accelerometer bias of up to g·0.05 = 0.5 m/s²,
/// which the calibration estimates.
pub const LEVEL_MEAN_TILT_RAD: f64 = 0.05;
/// … and when it moves by no more than this (RMS about its mean), rad: g·0.01 = 0.1 m/s² of
/// slow acceleration error at most, where the simulated tilting tag moves by 0.1–0.2 rad.
pub const LEVEL_TILT_SPREAD_RAD: f64 = 0.01;

/// Whether a tag whose levelled samples are `levelled` is level enough to be read as level:
/// its mean up vector within [`LEVEL_MEAN_TILT_RAD`] of its z axis and the up vector's RMS
/// angle from that mean within [`LEVEL_TILT_SPREAD_RAD`]. `false` without samples.
pub fn steady_and_level(levelled: &[Levelled]) -> bool {
    let mut mean = [0.0; 3];
    for l in levelled {
        for (m, u) in mean.iter_mut().zip(l.up) {
            *m += u;
        }
    }
    let n = (mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]).sqrt();
    if levelled.is_empty() || !(n > 0.0 && n.is_finite()) {
        return false;
    }
    let mean = mean.map(|m| m / n);
    let tilt = mean[2].clamp(-1.0, 1.0).acos();
    // |u × ū|² = sin² of the angle between them.
    let spread = (levelled
        .iter()
        .map(|l| {
            let u = l.up;
            let c = [
                u[1] * mean[2] - u[2] * mean[1],
                u[2] * mean[0] - u[0] * mean[2],
                u[0] * mean[1] - u[1] * mean[0],
            ];
            c[0] * c[0] + c[1] * c[1] + c[2] * c[2]
        })
        .sum::<f64>()
        / levelled.len() as f64)
        .sqrt();
    tilt <= LEVEL_MEAN_TILT_RAD && spread <= LEVEL_TILT_SPREAD_RAD
}

/// One IMU sample as the calibration uses it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuStep {
    /// Time, s.
    pub t: f64,
    /// Specific force along the tag's x (forward) and y (left) axes, m/s².
    pub acc: [f64; 2],
    /// Angular rate about the tag's z axis (up), rad/s.
    pub gyr: f64,
    /// Specific force along the vertical (up), m/s², where the reading gives it: gravity
    /// plus the vertical acceleration ([`super::height`]).
    pub up: Option<f64>,
}

impl ImuStep {
    /// A raw sample read as level: its x and y axes horizontal, its z the vertical.
    pub fn as_level(s: &RawImu) -> Self {
        Self {
            t: s.t,
            acc: [s.acc[0], s.acc[1]],
            gyr: s.gyr[2],
            up: Some(s.acc[2]),
        }
    }
}

impl From<Levelled> for ImuStep {
    fn from(l: Levelled) -> Self {
        Self {
            t: l.t,
            acc: l.acc,
            gyr: l.yaw_rate,
            up: Some(l.acc_up),
        }
    }
}

/// Noise and bias model of the IMU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuParams {
    /// Accelerometer noise per axis and sample, m/s².
    pub acc_std: f64,
    /// Gyroscope noise per sample, rad/s.
    pub gyr_std: f64,
    /// Random walk of the accelerometer's bias, m/s² per √s.
    pub acc_bias_walk: f64,
    /// Random walk of the gyroscope's bias, rad/s per √s.
    pub gyr_bias_walk: f64,
    /// Spacing of the biases' knots, s.
    pub bias_knot_s: f64,
    /// How the IMU is levelled ([`crate::imu_level`]): `None` takes it as level (its x and y
    /// read the acceleration in the heading frame, its z the turn).
    pub level: Option<LevelParams>,
}

impl Default for ImuParams {
    fn default() -> Self {
        // A consumer MEMS IMU sampled at 200 Hz (MPU-9250 class): about 0.05 m/s² and
        // 0.005 rad/s per sample, biases drifting slowly.
        Self {
            acc_std: 0.05,
            gyr_std: 0.005,
            acc_bias_walk: 0.002,
            gyr_bias_walk: 0.0002,
            bias_knot_s: 5.0,
            level: Some(LevelParams::default()),
        }
    }
}

/// The biases (a_x, a_y, g_z) over a segment: linear between knots `dt` apart from `t0`.
#[derive(Debug, Clone, PartialEq)]
pub struct Biases {
    /// Start, s.
    pub t0: f64,
    /// Knot spacing, s.
    pub dt: f64,
    /// The knots.
    pub knots: Vec<[f64; 3]>,
}

impl Biases {
    /// Knots covering [t0, t1], all `value`.
    pub fn constant(t0: f64, t1: f64, dt: f64, value: [f64; 3]) -> Self {
        // Callers bound the span; a non-finite ratio gives two knots.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let n = (((t1 - t0) / dt).ceil().max(1.0) as usize) + 1;
        Self {
            t0,
            dt,
            knots: vec![value; n],
        }
    }

    /// The knot at or below `t` and the weight of the next one.
    pub(crate) fn locate(&self, t: f64) -> (usize, f64) {
        let s = ((t - self.t0) / self.dt).clamp(0.0, (self.knots.len() - 1) as f64);
        // Clamped into the knots' range.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let j = (s.floor() as usize).min(self.knots.len().saturating_sub(2));
        (j, s - j as f64)
    }
}

/// −log p(IMU | trajectory) − log p(biases) of one segment (up to a constant): `coef` the
/// spline's coefficients (3 per knot) and `bias` the biases' knots (3 each), both flat, laid
/// out as `spline` and `biases`; `turn` = (Δθ₀, Δb) adds Δθ₀ + Δb·(t − t₀) to the heading and
/// takes Δb from the gyroscope's bias. With `grad` (coefficients, biases, turn) the gradient
/// is added into it.
#[allow(clippy::too_many_arguments)]
pub(crate) fn imu_term(
    spline: &Spline,
    biases: &Biases,
    steps: &[ImuStep],
    coef: &[f64],
    bias: &[f64],
    turn: [f64; 2],
    p: &ImuParams,
    mut grad: Option<(&mut [f64], &mut [f64], &mut [f64])>,
) -> f64 {
    let mut f = 0.0;
    for s in steps {
        let (i, w, dw, ddw) = spline.basis_derivs(s.t);
        let (mut th, mut dth, mut ax, mut ay) = (0.0, 0.0, 0.0, 0.0);
        for k in 0..4 {
            let c = &coef[3 * (i + k)..3 * (i + k) + 3];
            ax += ddw[k] * c[0];
            ay += ddw[k] * c[1];
            th += w[k] * c[2];
            dth += dw[k] * c[2];
        }
        // The gyroscope sees θ̇ + Δb with bias b − Δb: Δb cancels in its residual.
        th += turn[0] + turn[1] * (s.t - spline.t0);
        let (j, u) = biases.locate(s.t);
        let b =
            |d: usize| (1.0 - u) * bias[3 * j + d] + u * bias.get(3 * (j + 1) + d).unwrap_or(&0.0);
        let (sn, cs) = th.sin_cos();
        let (bx, by) = (cs * ax + sn * ay, -sn * ax + cs * ay);
        let ex = (bx + b(0) - s.acc[0]) / p.acc_std;
        let ey = (by + b(1) - s.acc[1]) / p.acc_std;
        let eg = (dth + b(2) - s.gyr) / p.gyr_std;
        f += 0.5 * (ex * ex + ey * ey + eg * eg);
        let Some((gc, gb, gt)) = grad.as_mut() else {
            continue;
        };
        let (gx, gy, gg) = (ex / p.acc_std, ey / p.acc_std, eg / p.gyr_std);
        // ∂/∂(p̈x, p̈y, θ, θ̇).
        let gax = gx * cs - gy * sn;
        let gay = gx * sn + gy * cs;
        let gth = gx * by - gy * bx;
        gt[0] += gth;
        gt[1] += gth * (s.t - spline.t0);
        for k in 0..4 {
            let c = 3 * (i + k);
            gc[c] += ddw[k] * gax;
            gc[c + 1] += ddw[k] * gay;
            gc[c + 2] += w[k] * gth + dw[k] * gg;
        }
        for (d, e) in [gx, gy, gg].into_iter().enumerate() {
            gb[3 * j + d] += (1.0 - u) * e;
            if let Some(v) = gb.get_mut(3 * (j + 1) + d) {
                *v += u * e;
            }
        }
    }
    // The random walk between knots.
    let walk = [p.acc_bias_walk, p.acc_bias_walk, p.gyr_bias_walk];
    let n = biases.knots.len();
    for j in 1..n {
        for d in 0..3 {
            let var = walk[d] * walk[d] * biases.dt;
            let delta = bias[3 * j + d] - bias[3 * (j - 1) + d];
            f += 0.5 * delta * delta / var;
            if let Some((_, gb, _)) = grad.as_mut() {
                gb[3 * j + d] += delta / var;
                gb[3 * (j - 1) + d] -= delta / var;
            }
        }
    }
    f
}

/// Positions every this often for the starting trajectory, s.
const FIX_STEP_S: f64 = 0.1;
/// Ranges within this of a fix's time enter it, s.
const FIX_HALF_WINDOW_S: f64 = 0.25;
/// Accelerations of the fixes are velocity differences over twice this, s.
const ACC_HALF_SPAN_S: f64 = 0.3;
/// Gyroscope biases searched for the start, rad/s (± this, in 201 steps).
const GYR_BIAS_SEARCH: f64 = 0.05;

/// A position and velocity from the ranges within a window around `t` (15 Gauss–Newton steps
/// at most from `guess`), or `None` with fewer than three anchors in it, a singular system or
/// a non-finite result.
fn fix(ranges: &[TimedRange], t: f64, height: f64, guess: [f64; 4]) -> Option<[f64; 4]> {
    let lo = ranges.partition_point(|r| r.t < t - FIX_HALF_WINDOW_S);
    let hi = ranges.partition_point(|r| r.t <= t + FIX_HALF_WINDOW_S);
    let window = &ranges[lo..hi];
    let mut anchors: Vec<[u64; 2]> = window
        .iter()
        .map(|r| [r.anchor[0].to_bits(), r.anchor[1].to_bits()])
        .collect();
    anchors.sort_unstable();
    anchors.dedup();
    if anchors.len() < 3 {
        return None;
    }
    let mut x = guess;
    for _ in 0..15 {
        let mut jtj = nalgebra::Matrix4::<f64>::zeros();
        let mut jtr = nalgebra::Vector4::<f64>::zeros();
        for r in window {
            let dt = r.t - t;
            let px = x[0] + x[2] * dt;
            let py = x[1] + x[3] * dt;
            let d = [r.anchor[0] - px, r.anchor[1] - py, r.anchor[2] - height];
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-6);
            let res = n - r.z;
            let j = nalgebra::Vector4::new(-d[0] / n, -d[1] / n, -d[0] / n * dt, -d[1] / n * dt);
            jtj += j * j.transpose();
            jtr += j * res;
        }
        // A little damping on the velocity: a window is short.
        jtj[(2, 2)] += 1e-3;
        jtj[(3, 3)] += 1e-3;
        let step = jtj.cholesky()?.solve(&(-jtr));
        for (k, v) in x.iter_mut().enumerate() {
            *v += step[k];
        }
        if step.norm() < 1e-6 {
            break;
        }
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// The calibration's IMU samples from a tag's three-axis ones (by time): levelled with
/// `p.level` — with the heading-frame acceleration of `along` where given (a starting
/// trajectory), blind otherwise — or read as level.
pub fn steps(raw: &[RawImu], p: &ImuParams, along: Option<&Spline>) -> Vec<ImuStep> {
    let Some(lp) = p.level else {
        return raw
            .iter()
            .filter(|s| s.is_finite())
            .map(ImuStep::as_level)
            .collect();
    };
    let hint = |t: f64| along.and_then(|sp| sp.heading_frame_acc(t));
    level(raw, lp, &hint)
        .into_iter()
        .map(ImuStep::from)
        .collect()
}

/// The starting trajectory of a segment (a spline with knots `knot_s` apart over [t0, t1]) and
/// its biases, from `ranges` (by time) and `steps` (by time), the tag's antenna at `height(t)`:
/// see the module's documentation. `None` when the ranges fix too few positions.
pub fn start(
    ranges: &[TimedRange],
    steps: &[ImuStep],
    height: &dyn Fn(f64) -> f64,
    t0: f64,
    t1: f64,
    knot_s: f64,
    p: &ImuParams,
) -> Option<(Spline, Biases)> {
    // Positions and velocities.
    let mut fixes: Vec<(f64, [f64; 4])> = Vec::new();
    let centre = {
        let n = ranges.len().max(1) as f64;
        let sx: f64 = ranges.iter().map(|r| r.anchor[0]).sum();
        let sy: f64 = ranges.iter().map(|r| r.anchor[1]).sum();
        [sx / n, sy / n, 0.0, 0.0]
    };
    let mut t = t0;
    while t <= t1 {
        let guess = fixes.last().map_or(centre, |f| f.1);
        if let Some(x) = fix(ranges, t, height(t), guess) {
            fixes.push((t, x));
        }
        t += FIX_STEP_S;
    }
    if fixes.len() < 10 {
        return None;
    }
    // The integrated gyroscope, G(t), at the IMU's times.
    let mut integral = Vec::with_capacity(steps.len());
    let mut g = 0.0;
    for (k, s) in steps.iter().enumerate() {
        if k > 0 {
            let prev = &steps[k - 1];
            g += 0.5 * (s.gyr + prev.gyr) * (s.t - prev.t);
        }
        integral.push(g);
    }
    let interp = |t: f64| -> Option<(f64, [f64; 2])> {
        let k = steps.partition_point(|s| s.t <= t);
        if k == 0 || k >= steps.len() {
            return None;
        }
        let (a, b) = (&steps[k - 1], &steps[k]);
        let u = (t - a.t) / (b.t - a.t).max(1e-9);
        Some((
            integral[k - 1] + u * (integral[k] - integral[k - 1]),
            [
                a.acc[0] + u * (b.acc[0] - a.acc[0]),
                a.acc[1] + u * (b.acc[1] - a.acc[1]),
            ],
        ))
    };
    // The fixes' state at `t`, linear between the two around it, with their time apart.
    let between = |t: f64| -> Option<([f64; 4], f64)> {
        let k = fixes.partition_point(|f| f.0 <= t);
        let ((ta, a), (tb, b)) = (*fixes.get(k.checked_sub(1)?)?, *fixes.get(k)?);
        let u = (t - ta) / (tb - ta);
        Some(([0, 1, 2, 3].map(|d| a[d] + u * (b[d] - a[d])), tb - ta))
    };
    // A velocity only between fixes no more than two steps apart.
    let at_fix = |t: f64| between(t).and_then(|(x, gap)| (gap <= 2.5 * FIX_STEP_S).then_some(x));
    // (t, G(t), body acceleration, world acceleration) wherever all are known.
    let mut pairs: Vec<(f64, f64, [f64; 2], [f64; 2])> = Vec::new();
    for &(t, _) in &fixes {
        let (Some(before), Some(after), Some((gt, body))) = (
            at_fix(t - ACC_HALF_SPAN_S),
            at_fix(t + ACC_HALF_SPAN_S),
            interp(t),
        ) else {
            continue;
        };
        let span = 2.0 * ACC_HALF_SPAN_S;
        let world = [(after[2] - before[2]) / span, (after[3] - before[3]) / span];
        pairs.push((t, gt, body, world));
    }
    // The start heading θ0 and the gyroscope's bias b: R(θ0 + G(t) − b·(t − t0)) rotates the
    // body accelerations onto the world ones.
    let mut best = (f64::NEG_INFINITY, 0.0, 0.0);
    for k in -100..=100 {
        let b = GYR_BIAS_SEARCH * f64::from(k) / 100.0;
        let (mut dot, mut cross) = (0.0, 0.0);
        for &(t, gt, body, world) in &pairs {
            let (sn, cs) = (gt - b * (t - t0)).sin_cos();
            let u = [cs * body[0] - sn * body[1], sn * body[0] + cs * body[1]];
            dot += u[0] * world[0] + u[1] * world[1];
            cross += u[0] * world[1] - u[1] * world[0];
        }
        let score = dot.hypot(cross);
        if score > best.0 {
            best = (score, cross.atan2(dot), b);
        }
    }
    let (_, theta0, b) = best;
    let heading = |t: f64| {
        let gt = interp(t).map_or_else(
            || {
                if t <= steps.first().map_or(t, |s| s.t) {
                    0.0
                } else {
                    g
                }
            },
            |v| v.0,
        );
        theta0 + gt - b * (t - t0)
    };
    // Positions across any gap, held at the first and last fix beyond them.
    let position = |t: f64| {
        let x = between(t).map_or_else(
            || fixes[if t < fixes[0].0 { 0 } else { fixes.len() - 1 }].1,
            |(x, _)| x,
        );
        [x[0], x[1]]
    };
    let mut spline = Spline::sample(t0, t1, knot_s, |t| {
        let q = position(t);
        [q[0], q[1], heading(t)]
    });
    let acc_bias = smooth_positions(&mut spline, &fixes, steps, p).unwrap_or([0.0; 2]);
    let biases = Biases::constant(t0, t1, p.bias_knot_s, [acc_bias[0], acc_bias[1], b]);
    Some((spline, biases))
}

/// A fix's position error for [`smooth_positions`], m.
const FIX_STD_M: f64 = 0.05;
/// [`smooth_positions`] weighs the accelerometer as if this much noisier: the start's headings
/// are still degrees off, and a heading error turns its readings into wrong accelerations (at
/// the sensor's own noise the positions followed them: 0.030 → 0.057 m RMSE on the hand-held
/// tag's 40 s captures; at 10× they went to 0.023 m).
const START_ACC_INFLATION: f64 = 10.0;

/// Make the start's positions agree with the accelerometer: with the headings fixed, the
/// position coefficients and a constant accelerometer bias that best explain both the fixes
/// (std [`FIX_STD_M`]) and the accelerometer's readings (std inflated by
/// [`START_ACC_INFLATION`]) are a linear least-squares problem,
/// banded but for the two bias columns — solved by a banded Cholesky factorisation and the
/// biases' Schur complement, O(knots). Without it the start's accelerations are the fixes'
/// noise differentiated twice, and the joint refinement spends its iterations smoothing them.
/// Returns the accelerometer bias, or `None` (the spline left as it was) if the system is
/// singular.
fn smooth_positions(
    spline: &mut Spline,
    fixes: &[(f64, [f64; 4])],
    steps: &[ImuStep],
    p: &ImuParams,
) -> Option<[f64; 2]> {
    // Unknowns: (x_k, y_k) of every coefficient interleaved, then (b_x, b_y).
    let n = 2 * spline.coef.len();
    let mut band = Band::new(n, 7);
    let mut border = vec![[0.0; 2]; n];
    let mut corner = [[0.0; 2]; 2];
    let mut rhs = vec![0.0; n];
    let mut rhs_b = [0.0; 2];
    let wf = 1.0 / (FIX_STD_M * FIX_STD_M);
    for &(t, f) in fixes {
        let (i, w) = spline.basis(t);
        for (d, fd) in f.iter().take(2).enumerate() {
            for (k, wk) in w.iter().enumerate() {
                let r = 2 * (i + k) + d;
                rhs[r] += wf * wk * fd;
                for (l, wl) in w.iter().enumerate().skip(k) {
                    band.add(r, 2 * (i + l) + d, wf * wk * wl);
                }
            }
        }
    }
    let sa = p.acc_std * START_ACC_INFLATION;
    let wa = 1.0 / (sa * sa);
    for s in steps {
        let (i, w, _, ddw) = spline.basis_derivs(s.t);
        let th: f64 = (0..4).map(|k| w[k] * spline.coef[i + k][2]).sum();
        let (sn, cs) = th.sin_cos();
        // Body x reads c·p̈x + s·p̈y + b_x; body y reads −s·p̈x + c·p̈y + b_y.
        for (axis, rot) in [[cs, sn], [-sn, cs]].into_iter().enumerate() {
            let mut row = [(0usize, 0.0f64); 8];
            for k in 0..4 {
                row[2 * k] = (2 * (i + k), ddw[k] * rot[0]);
                row[2 * k + 1] = (2 * (i + k) + 1, ddw[k] * rot[1]);
            }
            for (a, &(ra, va)) in row.iter().enumerate() {
                rhs[ra] += wa * va * s.acc[axis];
                border[ra][axis] += wa * va;
                for &(rb, vb) in &row[a..] {
                    band.add(ra.min(rb), ra.max(rb), wa * va * vb);
                }
            }
            corner[axis][axis] += wa;
            rhs_b[axis] += wa * s.acc[axis];
        }
    }
    for i in 0..n {
        band.add(i, i, 1e-9);
    }
    band.factor()?;
    // [A B; Bᵀ C][x; b] = [r; r_b]: b = (C − BᵀA⁻¹B)⁻¹(r_b − BᵀA⁻¹r), x = A⁻¹(r − B b).
    let ar = band.solve(rhs.clone());
    let ab: Vec<Vec<f64>> = (0..2)
        .map(|c| band.solve(border.iter().map(|v| v[c]).collect()))
        .collect();
    let mut schur = corner;
    let mut y = rhs_b;
    for c in 0..2 {
        for d in 0..2 {
            schur[c][d] -= (0..n).map(|i| border[i][c] * ab[d][i]).sum::<f64>();
        }
        y[c] -= (0..n).map(|i| border[i][c] * ar[i]).sum::<f64>();
    }
    let det = schur[0][0] * schur[1][1] - schur[0][1] * schur[1][0];
    if !(det.abs() > 1e-12 && det.is_finite()) {
        return None;
    }
    let bias = [
        (schur[1][1] * y[0] - schur[0][1] * y[1]) / det,
        (schur[0][0] * y[1] - schur[1][0] * y[0]) / det,
    ];
    let x: Vec<f64> = (0..n)
        .map(|i| ar[i] - ab[0][i] * bias[0] - ab[1][i] * bias[1])
        .collect();
    if !x.iter().chain(&bias).all(|v| v.is_finite()) {
        return None;
    }
    for (k, c) in spline.coef.iter_mut().enumerate() {
        c[0] = x[2 * k];
        c[1] = x[2 * k + 1];
    }
    Some(bias)
}

#[cfg(test)]
mod tests {
    use super::*;

    use proptest::prelude::*;

    fn cases() -> u32 {
        // Each case runs a start over a few hundred samples: a tenth of the decoders' count.
        std::env::var("CIRRUS_FUZZ_CASES")
            .ok()
            .and_then(|v| v.parse::<u32>().ok())
            .unwrap_or(2000)
            / 10
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(cases()))]

        /// Whatever the ranges and IMU samples (in any order, repeated times, wild values),
        /// the start returns, and what it returns is finite.
        #[test]
        fn the_start_never_panics_and_returns_finite_values(
            ranges in proptest::collection::vec(
                (0.0f64..10.0, 0usize..4, -1.0f64..12.0), 0..120),
            steps in proptest::collection::vec(
                (0.0f64..10.0, -50.0f64..50.0, -50.0f64..50.0, -10.0f64..10.0), 0..300),
        ) {
            let anchors = [[0.2, 0.2, 0.9], [4.0, 0.2, 0.9], [4.0, 4.1, 0.9], [0.2, 4.1, 0.9]];
            let mut ranges: Vec<TimedRange> = ranges
                .into_iter()
                .map(|(t, a, z)| TimedRange {
                    t,
                    anchor: anchors[a],
                    frame: None,
                    z,
                    pair: a,
                })
                .collect();
            ranges.sort_by(|a, b| a.t.total_cmp(&b.t));
            let steps: Vec<ImuStep> = steps
                .into_iter()
                .map(|(t, ax, ay, g)| ImuStep {
                    t,
                    acc: [ax, ay],
                    gyr: g,
                    up: None,
                })
                .collect();
            if let Some((spline, biases)) =
                start(&ranges, &steps, &|_| 0.1, 0.0, 10.0, 0.1, &ImuParams::default())
            {
                prop_assert!(spline.coef.iter().flatten().all(|v| v.is_finite()));
                prop_assert!(biases.knots.iter().flatten().all(|v| v.is_finite()));
            }
        }
    }

    #[test]
    fn only_a_steady_and_nearly_level_tag_is_read_as_level() {
        // Up vectors tilted by `tilt` toward x, swaying by `sway`·sin about y.
        let run = |tilt: f64, sway: f64| {
            let levelled: Vec<Levelled> = (0..2000)
                .map(|k| {
                    let t = 0.005 * f64::from(k);
                    let (a, b) = (tilt + sway * (1.3 * t).sin(), 0.5 * sway * (0.7 * t).cos());
                    Levelled {
                        t,
                        acc: [0.0; 2],
                        yaw_rate: 0.0,
                        acc_up: 9.8,
                        up: [a.sin() * b.cos(), b.sin(), a.cos() * b.cos()],
                    }
                })
                .collect();
            steady_and_level(&levelled)
        };
        assert!(run(0.0, 0.0));
        assert!(run(0.04, 0.005));
        // Tilted beyond the mean bound, or swaying beyond the spread's.
        assert!(!run(0.07, 0.0));
        assert!(!run(0.0, 0.03));
        assert!(!run(0.0, 0.2));
        assert!(!steady_and_level(&[]));
    }

    #[test]
    fn an_imu_standing_on_its_x_axis_is_told_from_a_tilted_one() {
        // The simulated hand-held tag's IMU is level (its biases and 5 s of walking
        // accelerations tilt the mean by a degree or two); the same samples rolled 40° about
        // the x axis still have their x axis on the floor, pitched 80° about y they do not.
        let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../edge-node/scenes/hand-held-tag.toml");
        let scene = cirrus_edge::sim::Scene::from_toml_str(&std::fs::read_to_string(path).unwrap())
            .unwrap();
        let (capture, _) = crate::aoa::data::simulate(scene, 5.0).unwrap();
        let tag = cirrus_protocol::DeviceId(9);
        let turned = |about_y: bool, deg: f64| {
            let (s, c) = deg.to_radians().sin_cos();
            let mut capture = capture.clone();
            for r in &mut capture.records {
                if let cirrus_protocol::capture::Record::Imu(i) = r {
                    let [x, y, z] = i.acc;
                    i.acc = if about_y {
                        [c * x + s * z, y, -s * x + c * z]
                    } else {
                        [x, c * y - s * z, s * y + c * z]
                    };
                }
            }
            imu_pitches(&capture)[&tag]
        };
        let level = imu_pitches(&capture)[&tag];
        assert!(level < 0.05, "{level} rad");
        let rolled = turned(false, 40.0);
        assert!(rolled < 0.05, "{rolled} rad");
        let pitched = turned(true, 80.0);
        assert!((pitched - 80f64.to_radians()).abs() < 0.05, "{pitched} rad");
        assert!(pitched > MAX_PITCH_RAD && rolled < MAX_PITCH_RAD);
    }
}
