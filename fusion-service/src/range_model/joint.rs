//! Calibration without ground truth (thesis P2 §4, eq. 2.14–2.20): the maximum a posteriori
//! estimate of the tag's trajectory and the range model's parameters together, with the tag's
//! own motion sensor as the trajectory's prior — here wheel odometry, for a ground robot.
//!
//! The trajectory of each capture is a uniform cubic B-spline over (x, y, θ) (P2: cubic
//! B-splines, 50 ms knots). The objective is
//!
//! F = −log p(z | trajectory, GP) − log p(odometry | trajectory),
//!
//! the first the FITC likelihood of [`super::fitc`] at the range vectors the trajectory gives
//! (its gradient with respect to those inputs chains back to the spline's coefficients), the
//! second Gaussian in each odometry record's residuals: forward distance, sideways slip (a
//! wheeled robot does not move sideways) and heading change, their standard deviations
//! proportional to the motion plus a floor ([`JointParams`]).
//!
//! It starts from a trajectory that needs no model — the range + odometry tag filter's
//! estimates (thesis P4 §6.3, [`segments`]) — and from a model fitted to that trajectory with
//! the random starts of P2 §6.4 ([`super::fit::fit`]); then everything moves together under
//! L-BFGS ([`refine`]), after Gauss–Newton steps with the model held on the trajectories of
//! IMU tags read as level or levelled along their gyroscope ([`super::newton`]). The anchors
//! are fixed (surveyed, or the network map), which fixes the frame. An IMU segment's mean move
//! from its start in the tag's frame has a Gaussian prior too ([`JointParams::lever_std_m`]).

use argmin::core::{CostFunction, Executor, Gradient, State};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;

use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;

use super::fit::{gp_gradient, gp_len, pack_gp, unpack_gp, FitError, Fitted, RangeSample};
use super::fitc::{Fitc, FitcError};
use super::height::{fit_height, vertical_term, Height, HeightRange};
use super::imu::{imu_term, Biases, ImuParams, ImuStep};
use super::kernel::{Input, KernelKind};
use super::norm;
#[cfg(test)]
use super::range_vector;
use super::{range_input, Rotation};
use crate::imu_level::RawImu;

/// A uniform cubic B-spline over (x, y, θ): segment i covers [t0 + iΔ, t0 + (i + 1)Δ) and
/// mixes coefficients i … i + 3.
#[derive(Debug, Clone, PartialEq)]
pub struct Spline {
    /// Start, s.
    pub t0: f64,
    /// Knot spacing Δ, s.
    pub dt: f64,
    /// The coefficients (segments + 3).
    pub coef: Vec<[f64; 3]>,
}

impl Spline {
    /// A spline over [t0, t1] whose coefficients are `f` at the knots (t0 + (k − 1)Δ): for a
    /// smooth f the spline follows it to O(Δ²).
    pub fn sample(t0: f64, t1: f64, dt: f64, f: impl Fn(f64) -> [f64; 3]) -> Self {
        // Callers check the span and spacing; a non-finite ratio gives one segment.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let segments = (((t1 - t0) / dt).ceil() as usize).max(1);
        Self {
            t0,
            dt,
            coef: vec![[0.0; 3]; segments + 3],
        }
        .resampled(f)
    }

    /// A spline with these knots whose coefficients are `f` at the knots, as
    /// [`Spline::sample`].
    pub fn resampled(&self, f: impl Fn(f64) -> [f64; 3]) -> Self {
        let coef = (0..self.coef.len())
            .map(|k| f(self.t0 + (k as f64 - 1.0) * self.dt))
            .collect();
        Self {
            t0: self.t0,
            dt: self.dt,
            coef,
        }
    }

    fn segments(&self) -> usize {
        self.coef.len() - 3
    }

    /// The first coefficient and the four basis weights at `t` (clamped to the span).
    pub fn basis(&self, t: f64) -> (usize, [f64; 4]) {
        let s = (t - self.t0) / self.dt;
        // Non-negative; beyond the span (or NaN) it clamps to the last (first) segment.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let i = (s.floor().max(0.0) as usize).min(self.segments() - 1);
        let u = (s - i as f64).clamp(0.0, 1.0);
        let (u2, u3) = (u * u, u * u * u);
        (
            i,
            [
                (1.0 - u).powi(3) / 6.0,
                (3.0 * u3 - 6.0 * u2 + 4.0) / 6.0,
                (-3.0 * u3 + 3.0 * u2 + 3.0 * u + 1.0) / 6.0,
                u3 / 6.0,
            ],
        )
    }

    /// As [`Spline::basis`], with the weights' first and second derivatives in t.
    pub fn basis_derivs(&self, t: f64) -> (usize, [f64; 4], [f64; 4], [f64; 4]) {
        let (i, w) = self.basis(t);
        let u = ((t - self.t0) / self.dt - i as f64).clamp(0.0, 1.0);
        let u2 = u * u;
        let d = 1.0 / self.dt;
        let dd = d * d;
        (
            i,
            w,
            [
                -0.5 * (1.0 - u).powi(2) * d,
                (1.5 * u2 - 2.0 * u) * d,
                (-1.5 * u2 + u + 0.5) * d,
                0.5 * u2 * d,
            ],
            [
                (1.0 - u) * dd,
                (3.0 * u - 2.0) * dd,
                (1.0 - 3.0 * u) * dd,
                u * dd,
            ],
        )
    }

    /// The acceleration at `t` in the heading frame (rotated by −θ), m/s²; `None` outside
    /// the spline's span.
    pub fn heading_frame_acc(&self, t: f64) -> Option<[f64; 2]> {
        let end = self.t0 + self.dt * self.segments() as f64;
        if !(self.t0..=end).contains(&t) {
            return None;
        }
        let (i, w, _, ddw) = self.basis_derivs(t);
        let (mut th, mut ax, mut ay) = (0.0, 0.0, 0.0);
        for k in 0..4 {
            let c = self.coef[i + k];
            ax += ddw[k] * c[0];
            ay += ddw[k] * c[1];
            th += w[k] * c[2];
        }
        let (sn, cs) = th.sin_cos();
        Some([cs * ax + sn * ay, -sn * ax + cs * ay])
    }

    /// The pose at `t` (heading unwrapped).
    pub fn at(&self, t: f64) -> [f64; 3] {
        let (i, w) = self.basis(t);
        let mut p = [0.0; 3];
        for (k, wk) in w.iter().enumerate() {
            for (d, v) in p.iter_mut().enumerate() {
                *v += wk * self.coef[i + k][d];
            }
        }
        p
    }
}

/// The path through `poses` (by time): the heading unwrapped, then linear between the poses,
/// held at the first and last beyond them; `None` without poses.
pub fn unwrapped_path(poses: &[(f64, [f64; 3])]) -> Option<impl Fn(f64) -> [f64; 3]> {
    let mut unwrapped: Vec<(f64, [f64; 3])> = Vec::with_capacity(poses.len());
    for &(t, q) in poses {
        let th = match unwrapped.last() {
            Some((_, p)) => p[2] + crate::tag_tracker::wrap_pi(q[2] - p[2]),
            None => q[2],
        };
        unwrapped.push((t, [q[0], q[1], th]));
    }
    if unwrapped.is_empty() {
        return None;
    }
    Some(move |t: f64| {
        let i = unwrapped.partition_point(|(s, _)| *s <= t);
        if i == 0 {
            return unwrapped[0].1;
        }
        if i == unwrapped.len() {
            return unwrapped[i - 1].1;
        }
        let ((ta, a), (tb, b)) = (unwrapped[i - 1], unwrapped[i]);
        let u = if tb > ta { (t - ta) / (tb - ta) } else { 0.0 };
        [0, 1, 2].map(|d| a[d] + u * (b[d] - a[d]))
    })
}

/// One range of a capture's tag: when, to which anchor (placed), the measured range, its pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedRange {
    /// Time, s.
    pub t: f64,
    /// The anchor's antenna (x, y, z), m.
    pub anchor: [f64; 3],
    /// The anchor's frame (anchor to site) where its attitude is surveyed.
    pub frame: Option<Rotation>,
    /// The measured range, m.
    pub z: f64,
    /// Index of its tag–anchor pair.
    pub pair: usize,
}

/// One odometry record: motion over (t0, t1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryStep {
    /// Start of the interval, s.
    pub t0: f64,
    /// End, s.
    pub t1: f64,
    /// Distance forward, m.
    pub dp: f64,
    /// Heading change, rad.
    pub dtheta: f64,
}

/// One tag over one capture: its ranges, its motion sensor's records (wheel odometry, or an
/// IMU with its biases) and the trajectory being estimated.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// The ranges.
    pub ranges: Vec<TimedRange>,
    /// The odometry.
    pub odometry: Vec<OdometryStep>,
    /// The IMU samples.
    pub imu: Vec<ImuStep>,
    /// How they were read from the IMU's three axes.
    pub imu_reading: ImuReading,
    /// With IMU samples, its biases (starting values on input, the estimate on output).
    pub biases: Option<Biases>,
    /// The trajectory (its starting value on input, the estimate on output).
    pub spline: Spline,
    /// The tag's height where it is estimated ([`super::height`]; starting value on input,
    /// the estimate on output); `None`: at [`JointParams::tag_height_m`].
    pub height: Option<Height>,
}

impl Segment {
    /// The tag's antenna height at `t`: estimated, or `fixed_m`.
    pub fn height_at(&self, t: f64, fixed_m: f64) -> f64 {
        self.height
            .as_ref()
            .map_or(fixed_m, |h| h.at(&self.spline, t))
    }
}

/// Where a tag's antenna is: at a height it is told, or estimated with its trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TagHeight {
    /// At this height, m (a robot's antenna, a tag held level at a known height).
    Fixed(f64),
    /// Estimated for IMU tags (raised and lowered as they are carried), from this starting
    /// height, m; tags with wheel odometry stay at it.
    Estimated(f64),
}

impl TagHeight {
    /// The height told, or the start of the estimate, m.
    pub fn metres(self) -> f64 {
        match self {
            TagHeight::Fixed(h) | TagHeight::Estimated(h) => h,
        }
    }
}

/// How a segment's IMU samples were read from the IMU's three axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ImuReading {
    /// No IMU (wheel odometry).
    None,
    /// The IMU's own x, y and z-rate ([`ImuStep::as_level`]): a steady, nearly level tag
    /// ([`super::imu::steady_and_level`]), or levelling turned off.
    AsLevel,
    /// Levelled along the tilt the gyroscope gives, fitted to the starting trajectory
    /// ([`crate::imu_level::fit_gyro_tilt`]), with the biases it found taken out.
    Gyro(crate::imu_level::GyroTilt),
    /// Levelled by the complementary filter along the starting trajectory
    /// ([`crate::imu_level::level`]): where the gyroscope's tilt could not be fitted.
    Levelled,
}

impl ImuReading {
    /// Whether [`refine`] takes Gauss–Newton steps on the segment's trajectory
    /// (`JointParams::newton_iters`): not for levelled readings, which carry the starting
    /// trajectory's slow accelerations (the levelling pulls the tilt along them) — converging
    /// on those moves the trajectory away from the truth. Readings along the gyroscope rest
    /// on six numbers fitted to the start, which cannot follow its errors.
    pub fn takes_steps(&self) -> bool {
        matches!(self, ImuReading::AsLevel | ImuReading::Gyro(_))
    }
}

/// Parameters of the joint estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointParams {
    /// L-BFGS iterations at most.
    pub max_iters: u64,
    /// Odometry's forward error: this share of the distance …
    pub dp_rel: f64,
    /// … plus this, m.
    pub dp_floor_m: f64,
    /// Sideways slip: this share of the distance …
    pub slip_rel: f64,
    /// … plus this, m.
    pub slip_floor_m: f64,
    /// Heading change error: this share of the turn …
    pub dtheta_rel: f64,
    /// … plus this, rad.
    pub dtheta_floor_rad: f64,
    /// Height of the tag's antenna above the floor, m.
    pub tag_height_m: f64,
    /// The IMU's noise and biases, for tags with one.
    pub imu: ImuParams,
    /// Gauss–Newton steps on the IMU segments' trajectories, the model held, before L-BFGS
    /// moves everything ([`super::newton`]) — taken only for segments whose readings do not
    /// follow the start's errors ([`ImuReading::takes_steps`]). Levelled readings carry the starting
    /// trajectory's slow accelerations (the levelling takes them out of the vertical,
    /// [`crate::imu_level`]), and converging on them moves the trajectory away from the
    /// truth: on the simulated level hand-held tag 0.024 → 0.034 m and −20 % where L-BFGS
    /// alone stays at 0.023 m and −29 %, against 0.023 → 0.007 m and −32 % read as level
    /// (docs/range-model.md).
    pub newton_iters: usize,
    /// How far an IMU segment's trajectory may move from its start on average in the tag's
    /// own frame, m (a prior of this std on that mean; `None`: no such prior). The model
    /// cannot tell a trajectory from the same one carried a fixed lever arm δ away in the
    /// tag's frame: each range moves by the direction's component along δ, a function of the
    /// direction in the tag's frame that the GP takes up, and the accelerometer then reads
    /// (Ω̇× + Ω×Ω×)·δ more — a constant, which its bias takes up, for a tag turning steadily
    /// about its z axis, as a multirotor yawing about its thrust does. With a noisy
    /// accelerometer nothing else holds it: the simulated flying tag slid 0.26 m along it
    /// (docs/range-model.md). The start, fitted to ranges without a model, fixes that lever
    /// arm; this keeps it. With several rounds ([`calibrate`]) each round's start is the
    /// trajectory the round before left, so the lever arm may move by about this std per round.
    pub lever_std_m: Option<f64>,
}

impl Default for JointParams {
    fn default() -> Self {
        // A robot vacuum's wheel odometry: a few per cent of the distance and of the turn, and
        // a floor per record for the encoders' resolution.
        Self {
            max_iters: 200,
            dp_rel: 0.03,
            dp_floor_m: 0.001,
            slip_rel: 0.02,
            slip_floor_m: 0.001,
            dtheta_rel: 0.03,
            dtheta_floor_rad: 5e-4,
            tag_height_m: 0.1,
            imu: ImuParams::default(),
            newton_iters: 10,
            lever_std_m: Some(0.005),
        }
    }
}

/// The joint estimate.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// The model, as [`super::fit::fit`] returns one.
    pub fitted: Fitted,
    /// The segments with their estimated trajectories.
    pub segments: Vec<Segment>,
    /// F at the start and at the end (sums over the data).
    pub objective: (f64, f64),
    /// Iterations run.
    pub iterations: u64,
}

/// The range samples a trajectory gives (range vectors at its poses), e.g. to build the final
/// [`super::RangeModel`].
pub fn samples(segments: &[Segment], tag_height_m: f64) -> Vec<RangeSample> {
    segments
        .iter()
        .flat_map(|s| {
            s.ranges.iter().map(|r| RangeSample {
                x: range_input(
                    s.spline.at(r.t),
                    s.height_at(r.t, tag_height_m),
                    r.anchor,
                    r.frame.as_ref(),
                ),
                z: r.z,
                pair: r.pair,
            })
        })
        .collect()
}

struct Problem<'a> {
    kind: KernelKind,
    m: usize,
    pairs: usize,
    segments: &'a [Segment],
    p: JointParams,
    /// Offset of each segment's coefficients in the parameter vector.
    starts: Vec<usize>,
    n: usize,
}

impl Problem<'_> {
    fn fitc(&self, p: &[f64]) -> Fitc {
        unpack_gp(self.kind, self.m, p)
    }

    fn offsets<'p>(&self, p: &'p [f64]) -> &'p [f64] {
        let off = gp_len(self.kind, self.m);
        &p[off..off + self.pairs]
    }

    /// Where the heading correction (Δθ₀, Δb) of an IMU segment sits in the parameter vector:
    /// after its coefficients and biases.
    fn turn_at(&self, s: usize) -> Option<usize> {
        let seg = &self.segments[s];
        seg.biases
            .as_ref()
            .map(|b| self.starts[s] + 3 * seg.spline.coef.len() + 3 * b.knots.len())
    }

    /// Where an estimated height's coefficients sit in the parameter vector (its bias after
    /// them): after everything else of the segment.
    fn height_at(&self, s: usize) -> Option<usize> {
        let seg = &self.segments[s];
        seg.height.as_ref()?;
        let nc = seg.spline.coef.len();
        let imu = seg.biases.as_ref().map_or(0, |b| 3 * b.knots.len() + 2);
        Some(self.starts[s] + 3 * nc + imu)
    }

    /// The tag's height in segment `s` at `t` from the parameter vector, with the index of
    /// its first coefficient and the basis weights (`None`: the fixed height).
    fn height(&self, p: &[f64], s: usize, t: f64) -> (f64, Option<(usize, [f64; 4])>) {
        let Some(h0) = self.height_at(s) else {
            return (self.p.tag_height_m, None);
        };
        let (i, w) = self.segments[s].spline.basis(t);
        let z = (0..4).map(|k| w[k] * p[h0 + i + k]).sum();
        (z, Some((h0 + i, w)))
    }

    /// The pose of segment `s` at `t` from the parameter vector, with its basis. An IMU
    /// segment's heading adds Δθ₀ + Δb·(t − t₀): a turn of the whole trajectory, and a drift
    /// that the gyroscope's bias takes back (so its residuals do not change), moved as one
    /// parameter each — the accelerometer and the ranges see them, and L-BFGS would otherwise
    /// have to find them as a collective move of thousands of coefficients.
    fn pose(&self, p: &[f64], s: usize, t: f64) -> ([f64; 3], usize, [f64; 4]) {
        let (i, w) = self.segments[s].spline.basis(t);
        let base = self.starts[s] + 3 * i;
        let mut q = [0.0; 3];
        for (k, wk) in w.iter().enumerate() {
            for (d, v) in q.iter_mut().enumerate() {
                *v += wk * p[base + 3 * k + d];
            }
        }
        if let Some(r) = self.turn_at(s) {
            q[2] += p[r] + p[r + 1] * (t - self.segments[s].spline.t0);
        }
        (q, base, w)
    }

    /// Inputs and residuals of every range.
    fn inputs(&self, p: &[f64]) -> (Vec<Input>, Vec<f64>) {
        let offsets = self.offsets(p);
        let mut xs = Vec::with_capacity(self.n);
        let mut r = Vec::with_capacity(self.n);
        for (s, seg) in self.segments.iter().enumerate() {
            for g in &seg.ranges {
                let (q, _, _) = self.pose(p, s, g.t);
                let (z, _) = self.height(p, s, g.t);
                let x = range_input(q, z, g.anchor, g.frame.as_ref());
                r.push(super::residual(g.z, &x, offsets[g.pair]));
                xs.push(x);
            }
        }
        (xs, r)
    }

    /// −log p(odometry | trajectory), optionally adding its gradient into `grad`.
    fn odometry(&self, p: &[f64], mut grad: Option<&mut [f64]>) -> f64 {
        let jp = &self.p;
        let mut f = 0.0;
        for (s, seg) in self.segments.iter().enumerate() {
            for o in &seg.odometry {
                let (a, ba, wa) = self.pose(p, s, o.t0);
                let (b, bb, wb) = self.pose(p, s, o.t1);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let th = 0.5 * (a[2] + b[2]);
                let (sn, cs) = th.sin_cos();
                let fwd = cs * dx + sn * dy;
                let lat = -sn * dx + cs * dy;
                let turn = b[2] - a[2];
                let s1 = jp.dp_rel * o.dp.abs() + jp.dp_floor_m;
                let s2 = jp.slip_rel * o.dp.abs() + jp.slip_floor_m;
                let s3 = jp.dtheta_rel * o.dtheta.abs() + jp.dtheta_floor_rad;
                let (e1, e2, e3) = ((fwd - o.dp) / s1, lat / s2, (turn - o.dtheta) / s3);
                f += 0.5 * (e1 * e1 + e2 * e2 + e3 * e3);
                let Some(g) = grad.as_deref_mut() else {
                    continue;
                };
                let (g1, g2, g3) = (e1 / s1, e2 / s2, e3 / s3);
                // ∂/∂(Δx, Δy, θ_mid, Δθ).
                let gdx = g1 * cs - g2 * sn;
                let gdy = g1 * sn + g2 * cs;
                let gth = g1 * lat - g2 * fwd;
                let gb = [gdx, gdy, 0.5 * gth + g3];
                let ga = [-gdx, -gdy, 0.5 * gth - g3];
                for k in 0..4 {
                    for d in 0..3 {
                        g[bb + 3 * k + d] += wb[k] * gb[d];
                        g[ba + 3 * k + d] += wa[k] * ga[d];
                    }
                }
            }
        }
        f
    }

    /// An IMU segment's biases and where its parameters sit: the first coefficient's index,
    /// then how many coefficients and biases (the two turn parameters follow them).
    fn imu_layout(&self, s: usize) -> Option<(&Biases, usize, usize, usize)> {
        let seg = &self.segments[s];
        let biases = seg.biases.as_ref()?;
        Some((
            biases,
            self.starts[s],
            3 * seg.spline.coef.len(),
            3 * biases.knots.len(),
        ))
    }

    /// −log p(IMU | trajectory) − log p(biases), optionally adding its gradient into `grad`.
    fn imu(&self, p: &[f64], mut grad: Option<&mut [f64]>) -> f64 {
        let mut f = 0.0;
        for (s, seg) in self.segments.iter().enumerate() {
            let Some((biases, c0, nc, nb)) = self.imu_layout(s) else {
                continue;
            };
            let (coef, rest) = p[c0..c0 + nc + nb + 2].split_at(nc);
            let (bias, turn) = rest.split_at(nb);
            let g = grad.as_deref_mut().map(|g| {
                let (gc, rest) = g[c0..c0 + nc + nb + 2].split_at_mut(nc);
                let (gb, gt) = rest.split_at_mut(nb);
                (gc, gb, gt)
            });
            f += imu_term(
                &seg.spline,
                biases,
                &seg.imu,
                coef,
                bias,
                [turn[0], turn[1]],
                &self.p.imu,
                g,
            );
        }
        for (s, seg) in self.segments.iter().enumerate() {
            let Some(h0) = self.height_at(s) else {
                continue;
            };
            let nc = seg.spline.coef.len();
            let (coef, bias) = (&p[h0..h0 + nc], p[h0 + nc]);
            let g = grad
                .as_deref_mut()
                .map(|g| g[h0..=h0 + nc].split_at_mut(nc));
            let g = g.map(|(gc, gb)| (gc, &mut gb[0]));
            f += vertical_term(&seg.spline, coef, bias, &seg.imu, self.p.imu.acc_std, g);
        }
        f
    }

    /// Up to `iters` Gauss–Newton steps on the coefficients and biases of the IMU segments
    /// whose readings do not follow the start's errors ([`ImuReading::takes_steps`]), the model,
    /// offsets, heading turns and other segments held ([`super::newton`]); a step is kept
    /// only when the objective falls. The curvature leaves out the lever arm's prior
    /// ([`JointParams::lever_std_m`]), which the gradient and that test include. Returns the
    /// steps kept.
    fn newton(&self, x: &mut [f64], iters: usize) -> Result<usize, FitcError> {
        let imu: Vec<usize> = (0..self.segments.len())
            .filter(|&s| {
                self.segments[s].biases.is_some() && self.segments[s].imu_reading.takes_steps()
            })
            .collect();
        if imu.is_empty() || iters == 0 {
            return Ok(0);
        }
        // Each range's column of E: ranges are numbered through the segments in order.
        let mut first = vec![0; self.segments.len() + 1];
        for (s, seg) in self.segments.iter().enumerate() {
            first[s + 1] = first[s] + seg.ranges.len();
        }
        let mut f = self.objective(x)?;
        let mut damping = 1e-4;
        let mut kept = 0;
        for _ in 0..iters {
            let grad = self.gradient(x)?;
            let (xs, _) = self.inputs(x);
            let (lam, e) = self.fitc(x).precision_parts(&xs)?;
            let m = e.nrows();
            let mut hs = Vec::with_capacity(imu.len());
            let mut ys = Vec::with_capacity(imu.len());
            let mut g = Vec::new();
            for &s in &imu {
                let seg = &self.segments[s];
                let Some((biases, c0, nc, nb)) = self.imu_layout(s) else {
                    continue;
                };
                let mut h = super::newton::Curvature::new(nc, nb);
                let turn = [x[c0 + nc + nb], x[c0 + nc + nb + 1]];
                super::newton::add_imu(
                    &mut h,
                    &seg.spline,
                    biases,
                    &seg.imu,
                    &x[c0..c0 + nc],
                    turn,
                    &self.p.imu,
                );
                let mut y = nalgebra::DMatrix::<f64>::zeros(m, nc + nb);
                for (k, rg) in seg.ranges.iter().enumerate() {
                    let n = first[s] + k;
                    let (q, base, w) = self.pose(x, s, rg.t);
                    let d = norm(&xs[n]);
                    let (dx, dy) = ((rg.anchor[0] - q[0]) / d, (rg.anchor[1] - q[1]) / d);
                    // r = z − ‖a − p‖ + o: ∂r/∂p = (a − p)/‖a − p‖.
                    let row: Vec<(usize, f64)> = (0..4)
                        .flat_map(|j| {
                            let c = base - c0 + 3 * j;
                            [(c, w[j] * dx), (c + 1, w[j] * dy)]
                        })
                        .collect();
                    h.add_outer(&row, 1.0 / lam[n]);
                    let col = e.column(n);
                    for &(c, v) in &row {
                        let mut yc = y.column_mut(c);
                        yc.axpy(v, &col, 1.0);
                    }
                }
                hs.push(h);
                ys.push(y);
                g.extend_from_slice(&grad[c0..c0 + nc + nb]);
            }
            let mut accepted = false;
            for _ in 0..8 {
                let Ok(d) = super::newton::step(&hs, &ys, &g, damping) else {
                    damping *= 10.0;
                    continue;
                };
                let mut trial = x.to_vec();
                let mut at = 0;
                for (&s, h) in imu.iter().zip(&hs) {
                    let len = h.len();
                    for (t, v) in trial[self.starts[s]..self.starts[s] + len]
                        .iter_mut()
                        .zip(&d[at..at + len])
                    {
                        *t += v;
                    }
                    at += len;
                }
                match self.objective(&trial) {
                    Ok(ft) if ft < f => {
                        x.copy_from_slice(&trial);
                        let gain = f - ft;
                        f = ft;
                        damping = (damping / 3.0).max(1e-9);
                        accepted = gain > 1e-9 * f.abs();
                        kept += 1;
                        break;
                    }
                    _ => damping *= 10.0,
                }
            }
            if !accepted {
                break;
            }
        }
        Ok(kept)
    }

    /// The estimated heights refitted to the model's offsets and its noise ([`fit_height`]:
    /// Gauss–Newton with everything else held), each kept only if the objective falls. The
    /// heights start from the ranges alone, which read long or short by their pairs' offsets.
    /// `f` is the objective at `x` on entry; returns it at `x` on exit.
    fn heights(&self, x: &mut [f64], mut f: f64) -> Result<f64, FitcError> {
        if (0..self.segments.len()).all(|s| self.height_at(s).is_none()) {
            return Ok(f);
        }
        let (xs, _) = self.inputs(x);
        let (lam, _) = self.fitc(x).precision_parts(&xs)?;
        let offsets = self.offsets(x).to_vec();
        let mut n = 0;
        for (s, seg) in self.segments.iter().enumerate() {
            let first = n;
            n += seg.ranges.len();
            let Some(h0) = self.height_at(s) else {
                continue;
            };
            // The spline with the heading corrections as they stand (they do not move the
            // positions the height's fit uses).
            let (i0, nc) = (self.starts[s], seg.spline.coef.len());
            let spline = Spline {
                t0: seg.spline.t0,
                dt: seg.spline.dt,
                coef: (0..nc)
                    .map(|k| [x[i0 + 3 * k], x[i0 + 3 * k + 1], x[i0 + 3 * k + 2]])
                    .collect(),
            };
            let ranges: Vec<HeightRange> = seg
                .ranges
                .iter()
                .zip(&lam[first..n])
                .map(|(r, l)| HeightRange {
                    t: r.t,
                    anchor: r.anchor,
                    target: r.z + offsets[r.pair],
                    weight: 1.0 / l,
                })
                .collect();
            let start = Height {
                coef: x[h0..h0 + nc].to_vec(),
                acc_bias: x[h0 + nc],
            };
            let (h, _) = fit_height(&spline, &ranges, &seg.imu, self.p.imu.acc_std, start, 20);
            let mut trial = x.to_vec();
            trial[h0..h0 + nc].copy_from_slice(&h.coef);
            trial[h0 + nc] = h.acc_bias;
            if let Some(ft) = self.objective(&trial).ok().filter(|ft| *ft < f) {
                x.copy_from_slice(&trial);
                f = ft;
            }
        }
        Ok(f)
    }

    /// The prior on each IMU segment's mean move from its start in the tag's frame
    /// ([`JointParams::lever_std_m`]): m = (1/K)·Σₖ Rᵀ(θ⁰ₖ)·(cₖ − c⁰ₖ) over the position
    /// coefficients, turned by the start's headings, and ½|m|²/σ². Optionally adds its
    /// gradient into `grad`.
    fn lever(&self, p: &[f64], mut grad: Option<&mut [f64]>) -> f64 {
        let Some(sigma) = self.p.lever_std_m else {
            return 0.0;
        };
        let mut f = 0.0;
        for (s, seg) in self.segments.iter().enumerate() {
            if seg.biases.is_none() || seg.spline.coef.is_empty() {
                continue;
            }
            let c0 = self.starts[s];
            let k = seg.spline.coef.len() as f64;
            let mut m = [0.0; 2];
            for (j, c) in seg.spline.coef.iter().enumerate() {
                let (sn, cs) = c[2].sin_cos();
                let (dx, dy) = (p[c0 + 3 * j] - c[0], p[c0 + 3 * j + 1] - c[1]);
                m[0] += (cs * dx + sn * dy) / k;
                m[1] += (-sn * dx + cs * dy) / k;
            }
            let v = 1.0 / (sigma * sigma);
            f += 0.5 * v * (m[0] * m[0] + m[1] * m[1]);
            if let Some(g) = grad.as_deref_mut() {
                for (j, c) in seg.spline.coef.iter().enumerate() {
                    let (sn, cs) = c[2].sin_cos();
                    g[c0 + 3 * j] += v * (cs * m[0] - sn * m[1]) / k;
                    g[c0 + 3 * j + 1] += v * (sn * m[0] + cs * m[1]) / k;
                }
            }
        }
        f
    }

    fn objective(&self, p: &[f64]) -> Result<f64, FitcError> {
        let (xs, r) = self.inputs(p);
        Ok(self.fitc(p).nll(&xs, &r)?
            + self.odometry(p, None)
            + self.imu(p, None)
            + self.lever(p, None))
    }

    fn gradient(&self, p: &[f64]) -> Result<Vec<f64>, FitcError> {
        let (xs, r) = self.inputs(p);
        let g = self.fitc(p).nll_grad_inputs(&xs, &r)?;
        let mut grad = vec![0.0; p.len()];
        gp_gradient(self.kind, &g, &mut grad);
        let off = gp_len(self.kind, self.m);
        let mut n = 0;
        for (s, seg) in self.segments.iter().enumerate() {
            for rg in &seg.ranges {
                let (q, base, w) = self.pose(p, s, rg.t);
                let x = &xs[n];
                let (gx, gr) = (g.inputs[n], g.residual[n]);
                // r = z − ‖x‖ + o: ∂F/∂o.
                grad[off + rg.pair] += gr;
                // x = Rᵀ(θ)(a − p), z-part fixed: ∂x/∂p_x = (−cos θ, sin θ), ∂x/∂p_y =
                // (−sin θ, −cos θ), ∂x/∂θ = (x1, −x0); ‖x‖ = ‖a − p‖: ∂r/∂p = (a − p)/‖x‖.
                let (sn, cs) = q[2].sin_cos();
                let nx = norm(x);
                let (dx, dy) = (rg.anchor[0] - q[0], rg.anchor[1] - q[1]);
                let mut gp = [
                    gx[0] * -cs + gx[1] * sn + gr * dx / nx,
                    gx[0] * -sn + gx[1] * -cs + gr * dy / nx,
                    gx[0] * x[1] - gx[1] * x[0],
                ];
                // The anchor's frame: ᴬx = Fᵀ(a − p), so ∂ᴬx_j/∂p_i = −F_ij; the heading does
                // not enter.
                if let Some(f) = rg.frame.as_ref().filter(|_| self.kind.uses_anchor_frame()) {
                    for j in 0..3 {
                        gp[0] -= gx[3 + j] * f[0][j];
                        gp[1] -= gx[3 + j] * f[1][j];
                    }
                }
                for k in 0..4 {
                    for d in 0..3 {
                        grad[base + 3 * k + d] += w[k] * gp[d];
                    }
                }
                // The height: ∂x/∂p_z = (0, 0, −1) in the tag's frame (the heading turns x
                // and y only), ∂ᴬx_j/∂p_z = −F_zj, ∂r/∂p_z = (a_z − p_z)/‖x‖.
                if let (z, Some((h, hw))) = self.height(p, s, rg.t) {
                    let mut gz = -gx[2] + gr * (rg.anchor[2] - z) / nx;
                    if let Some(f) = rg.frame.as_ref().filter(|_| self.kind.uses_anchor_frame()) {
                        for j in 0..3 {
                            gz -= gx[3 + j] * f[2][j];
                        }
                    }
                    for k in 0..4 {
                        grad[h + k] += hw[k] * gz;
                    }
                }
                if let Some(r) = self.turn_at(s) {
                    grad[r] += gp[2];
                    grad[r + 1] += gp[2] * (rg.t - seg.spline.t0);
                }
                n += 1;
            }
        }
        self.odometry(p, Some(&mut grad));
        self.imu(p, Some(&mut grad));
        self.lever(p, Some(&mut grad));
        Ok(grad)
    }
}

impl CostFunction for Problem<'_> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, p: &Self::Param) -> Result<f64, argmin::core::Error> {
        // Per range, as in `fit`; an out-of-range trial step costs +∞.
        Ok(self
            .objective(p)
            .map_or(f64::INFINITY, |v| v / self.n as f64))
    }
}

impl Gradient for Problem<'_> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;
    fn gradient(&self, p: &Self::Param) -> Result<Vec<f64>, argmin::core::Error> {
        let scale = 1.0 / self.n as f64;
        Problem::gradient(self, p)
            .map(|g| g.into_iter().map(|v| v * scale).collect())
            .map_err(|e| argmin::core::Error::msg(e.to_string()))
    }
}

/// How [`calibrate`] goes.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrateParams {
    /// Each round's model fit.
    pub fit: super::fit::FitParams,
    /// Each round's joint refinement.
    pub joint: JointParams,
    /// Rounds, at least one.
    pub rounds: usize,
    /// Ranges a round's fit uses at most (a random subset beyond).
    pub max_ranges: usize,
}

/// Calibration without ground truth from the segments' starting trajectories, in
/// `p.rounds` rounds: each fits a model to the current trajectories by maximum likelihood
/// with random starts, then refines model and trajectories together ([`refine`]); `round`
/// sees each result.
///
/// A later round re-draws the model's starts on the better trajectory the earlier one left:
/// the first fit sees the ranges through the start's errors (on the vacuum among directional
/// anchors, 0.15 m), where an anchor antenna's pattern looks like noise, and the anchor-frame
/// kernel switches its angle term off (θ3 → 90); refining from there does not switch it back
/// on, while a fit to the refined trajectory (0.04 m) does.
pub fn calibrate(
    segments: Vec<Segment>,
    pairs: usize,
    p: &CalibrateParams,
    rng: &mut impl rand::Rng,
    mut round: impl FnMut(usize, &Joint),
) -> Result<Joint, FitError> {
    use rand::seq::SliceRandom;
    let mut segments = segments;
    check_heights(&segments)?;
    let mut k = 1;
    loop {
        let mut on = samples(&segments, p.joint.tag_height_m);
        if on.len() > p.max_ranges {
            on.shuffle(rng);
            on.truncate(p.max_ranges);
        }
        let start = super::fit::fit(&on, pairs, &p.fit, rng)?;
        let result = refine(&start, segments, &p.joint)?;
        round(k, &result);
        if k >= p.rounds.max(1) {
            return Ok(result);
        }
        segments = result.segments;
        k += 1;
    }
}

/// An error unless every estimated height has a coefficient per knot of its segment's spline.
fn check_heights(segments: &[Segment]) -> Result<(), FitError> {
    for s in segments {
        if let Some(h) = &s.height {
            if h.coef.len() != s.spline.coef.len() || !h.acc_bias.is_finite() {
                return Err(FitError::Height {
                    coefficients: h.coef.len(),
                    knots: s.spline.coef.len(),
                });
            }
        }
    }
    Ok(())
}

/// Refine `start` (a model fitted to the segments' starting trajectories, whose pairs index
/// the ranges' `pair`) and the trajectories together.
pub fn refine(
    start: &Fitted,
    mut segments: Vec<Segment>,
    p: &JointParams,
) -> Result<Joint, FitError> {
    let pairs = start.offsets.len();
    let m = start.fitc.pseudo.len();
    let mut x0 = pack_gp(&start.fitc);
    x0.extend(&start.offsets);
    let mut starts = Vec::new();
    for s in &segments {
        if s.ranges.iter().any(|r| r.pair >= pairs) {
            return Err(FitError::Sample(0));
        }
        starts.push(x0.len());
        x0.extend(s.spline.coef.iter().flatten());
        if let Some(b) = &s.biases {
            x0.extend(b.knots.iter().flatten());
            x0.extend([0.0, 0.0]);
        }
        if let Some(h) = &s.height {
            check_heights(std::slice::from_ref(s))?;
            x0.extend(&h.coef);
            x0.push(h.acc_bias);
        }
    }
    let n: usize = segments.iter().map(|s| s.ranges.len()).sum();
    if n < 2 * m {
        return Err(FitError::TooFew {
            samples: n,
            pseudo: m,
        });
    }
    let problem = Problem {
        kind: start.fitc.kernel.kind,
        m,
        pairs,
        segments: &segments,
        p: *p,
        starts,
        n,
    };
    let before = problem
        .objective(&x0)
        .map_err(|e| FitError::NoStart(e.to_string()))?;
    // Estimated heights are refitted to the model first (the Gauss–Newton steps hold them).
    let no_start = |e: FitcError| FitError::NoStart(e.to_string());
    problem.heights(&mut x0, before).map_err(no_start)?;
    problem.newton(&mut x0, p.newton_iters).map_err(no_start)?;
    let res = Executor::new(
        Problem {
            starts: problem.starts.clone(),
            ..problem
        },
        LBFGS::new(MoreThuenteLineSearch::new(), 7),
    )
    .configure(|s| s.param(x0.clone()).max_iters(p.max_iters))
    .run()
    .map_err(|e| FitError::NoStart(e.to_string()))?;
    let state = res.state();
    let iterations = state.get_iter();
    let best = state.get_best_param().cloned().unwrap_or(x0);
    let after = problem
        .objective(&best)
        .map_err(|e| FitError::NoStart(e.to_string()))?;
    let fitc = problem.fitc(&best);
    let offsets = problem.offsets(&best).to_vec();
    let starts = problem.starts.clone();
    let heights: Vec<Option<usize>> = (0..segments.len()).map(|s| problem.height_at(s)).collect();
    for (s, seg) in segments.iter_mut().enumerate() {
        let k = seg.spline.coef.len();
        for (j, c) in seg.spline.coef.iter_mut().enumerate() {
            let b = starts[s] + 3 * j;
            debug_assert!(j < k);
            *c = [best[b], best[b + 1], best[b + 2]];
        }
        if let Some(biases) = &mut seg.biases {
            let b0 = starts[s] + 3 * k;
            let n = biases.knots.len();
            for (j, v) in biases.knots.iter_mut().enumerate() {
                *v = [best[b0 + 3 * j], best[b0 + 3 * j + 1], best[b0 + 3 * j + 2]];
            }
            // Fold the heading correction in: a cubic B-spline reproduces a linear function
            // with its values at t₀ + (j − 1)Δ as coefficients; the gyroscope's bias takes
            // the drift back.
            let (turn, drift) = (best[b0 + 3 * n], best[b0 + 3 * n + 1]);
            let dt = seg.spline.dt;
            for (j, c) in seg.spline.coef.iter_mut().enumerate() {
                c[2] += turn + drift * (j as f64 - 1.0) * dt;
            }
            for v in &mut biases.knots {
                v[2] -= drift;
            }
        }
        if let Some(h0) = heights[s] {
            let nc = seg.spline.coef.len();
            seg.height = Some(Height {
                coef: best[h0..h0 + nc].to_vec(),
                acc_bias: best[h0 + nc],
            });
        }
    }
    let ranges = samples(&segments, p.tag_height_m);
    let nll = fitc
        .nll(
            &ranges.iter().map(|r| r.x).collect::<Vec<_>>(),
            &ranges
                .iter()
                .map(|r| r.residual(&offsets))
                .collect::<Vec<_>>(),
        )
        .map_err(|e| FitError::NoStart(e.to_string()))?;
    Ok(Joint {
        fitted: Fitted {
            fitc,
            offsets,
            nll,
            starts: vec![Some(nll)],
        },
        segments,
        objective: (before, after),
        iterations,
    })
}

/// Why a calibration without ground truth could not be made.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum JointError {
    /// No device of the captures has odometry or an IMU: nothing to anchor the trajectory.
    #[error("no tag with odometry or an IMU in the captures: calibration without ground truth needs the tag's motion sensor")]
    NoOdometry,
    /// The starting trajectory could not be made.
    #[error(transparent)]
    Data(#[from] crate::aoa::data::DataError),
    /// A fit failed.
    #[error(transparent)]
    Fit(#[from] FitError),
    /// A trajectory would need too many knots (a capture's times are broken, or the knots
    /// too close).
    #[error("a trajectory of {seconds} s at {knot_s} s per knot: more than {MAX_KNOTS} knots")]
    Span {
        /// Its length, s.
        seconds: f64,
        /// The knot spacing, s.
        knot_s: f64,
    },
}

/// A range's error for [`start_height`], m: noise and the tag's pattern, before any model.
const START_RANGE_STD_M: f64 = 0.05;

/// A starting height along `spline` from `ranges` and the vertical readings of `imu`
/// ([`fit_height`] from a level `h0`; ranges weighed at [`START_RANGE_STD_M`]).
fn start_height(
    spline: &Spline,
    ranges: &[TimedRange],
    imu: &[ImuStep],
    p: &ImuParams,
    h0: f64,
) -> Height {
    let w = 1.0 / (START_RANGE_STD_M * START_RANGE_STD_M);
    let ranges: Vec<HeightRange> = ranges
        .iter()
        .map(|r| HeightRange {
            t: r.t,
            anchor: r.anchor,
            target: r.z,
            weight: w,
        })
        .collect();
    fit_height(
        spline,
        &ranges,
        imu,
        p.acc_std,
        Height::level(spline, h0),
        30,
    )
    .0
}

/// Knots of one trajectory at most (a day at 0.1 s is 864 000).
pub const MAX_KNOTS: f64 = 1e6;

/// The segments of some captures.
#[derive(Debug, Clone, PartialEq)]
pub struct Segments {
    /// One per tag and capture.
    pub segments: Vec<Segment>,
    /// (tag, anchor) of each pair index.
    pub pairs: Vec<(DeviceId, DeviceId)>,
    /// The tag of each segment.
    pub tags: Vec<DeviceId>,
}

/// Whether a trajectory over [t0, t1] gets a spline with knots `knot_s` apart: not when it is
/// shorter than four knots; an error when it would need more than [`MAX_KNOTS`].
fn worth_a_spline(t0: f64, t1: f64, knot_s: f64) -> Result<bool, JointError> {
    if t1 - t0 < 4.0 * knot_s {
        return Ok(false);
    }
    let knots = (t1 - t0) / knot_s;
    if knots.is_nan() || knots >= MAX_KNOTS {
        return Err(JointError::Span {
            seconds: t1 - t0,
            knot_s,
        });
    }
    Ok(true)
}

/// The devices with IMU samples in a capture.
pub fn imu_devices(capture: &Capture) -> std::collections::BTreeSet<DeviceId> {
    use cirrus_protocol::capture::Record;
    capture
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Imu(i) => Some(i.device),
            _ => None,
        })
        .collect()
}

/// The finite ranges of `tag` to surveyed anchors within `span`, by time.
fn tag_ranges(
    capture: &Capture,
    tag: DeviceId,
    span: (f64, f64),
    surveyed: &std::collections::BTreeMap<DeviceId, [f64; 3]>,
    frames: &std::collections::BTreeMap<DeviceId, Rotation>,
    set: &mut super::data::RangeSet,
) -> Vec<TimedRange> {
    use cirrus_protocol::capture::Record;
    let mut ranges: Vec<TimedRange> = capture
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Range(g)
                if (g.a == tag || g.b == tag)
                    && g.range_m.is_finite()
                    && g.t >= span.0
                    && g.t <= span.1 =>
            {
                let other = if g.a == tag { g.b } else { g.a };
                let anchor = *surveyed.get(&other)?;
                Some(TimedRange {
                    t: g.t,
                    anchor,
                    frame: frames.get(&other).copied(),
                    z: g.range_m,
                    pair: set.pair(tag, other),
                })
            }
            _ => None,
        })
        .collect();
    ranges.sort_by(|a, b| a.t.total_cmp(&b.t));
    ranges
}

/// The starting trajectory of each tag with a motion sensor in `captures`, as a spline with
/// knots every `knot_s`, with its ranges to surveyed anchors and its sensor's records over the
/// same span. With wheel odometry the start is the range + odometry filter's settled estimates
/// (P4 §6.3); with an IMU (and no odometry) it is [`super::imu::start`], and with
/// [`TagHeight::Estimated`] the IMU tags' heights start from [`start_height`].
pub fn segments(
    captures: &[Capture],
    knot_s: f64,
    height: TagHeight,
    imu_params: &ImuParams,
    rng: &mut impl rand::Rng,
) -> Result<Segments, JointError> {
    let tag_height_m = height.metres();
    use crate::aoa::fused::{fused_poses, FusedParams};
    use cirrus_protocol::capture::Record;

    let mut set = super::data::RangeSet::default();
    let mut out = Vec::new();
    let mut tags_out = Vec::new();
    for capture in captures {
        let surveyed = crate::aoa::data::surveyed(capture);
        let frames = super::data::frames(capture);
        for tag in crate::aoa::data::odometry_devices(capture) {
            let fp = FusedParams {
                tag_height_m,
                ..FusedParams::default()
            };
            let track = fused_poses(capture, tag, &fp, rng)?;
            let (Some(first), Some(last)) = (track.poses.first(), track.poses.last()) else {
                continue;
            };
            let (t0, t1) = (first.0, last.0);
            if !worth_a_spline(t0, t1, knot_s)? {
                continue;
            }
            let Some(at) = unwrapped_path(&track.poses) else {
                continue;
            };
            let spline = Spline::sample(t0, t1, knot_s, at);
            let ranges = tag_ranges(capture, tag, (t0, t1), &surveyed, &frames, &mut set);
            let mut odometry = Vec::new();
            let mut last_odometry: Option<f64> = None;
            for r in &capture.records {
                match r {
                    Record::Odometry(o) if o.device == tag => {
                        if let Some(prev) = last_odometry.filter(|p| *p >= t0 && o.t <= t1) {
                            if o.dp.is_finite() && o.dtheta.is_finite() && o.t > prev {
                                odometry.push(OdometryStep {
                                    t0: prev,
                                    t1: o.t,
                                    dp: o.dp,
                                    dtheta: o.dtheta,
                                });
                            }
                        }
                        last_odometry = Some(o.t);
                    }
                    _ => {}
                }
            }
            if ranges.is_empty() {
                continue;
            }
            out.push(Segment {
                ranges,
                odometry,
                imu: Vec::new(),
                imu_reading: ImuReading::None,
                biases: None,
                spline,
                height: None,
            });
            tags_out.push(tag);
        }
        let odometry_tags = crate::aoa::data::odometry_devices(capture);
        for tag in imu_devices(capture).difference(&odometry_tags) {
            let tag = *tag;
            let mut raw: Vec<RawImu> = capture
                .records
                .iter()
                .filter_map(|r| match r {
                    Record::Imu(i) if i.device == tag => Some(RawImu::from(i)),
                    _ => None,
                })
                .filter(RawImu::is_finite)
                .collect();
            // By time: a capture's records need not be.
            raw.sort_by(|a, b| a.t.total_cmp(&b.t));
            let (Some(first), Some(last)) = (raw.first(), raw.last()) else {
                continue;
            };
            let (t0, t1) = (first.t, last.t);
            if !worth_a_spline(t0, t1, knot_s)? {
                continue;
            }
            let ranges = tag_ranges(capture, tag, (t0, t1), &surveyed, &frames, &mut set);
            let start = |imu: &[ImuStep]| {
                super::imu::start(&ranges, imu, &|_| tag_height_m, t0, t1, knot_s, imu_params)
            };
            // Levelled blind first; then again with the starting trajectory's accelerations
            // taken out of the accelerometer's vertical, and started anew.
            let mut imu = super::imu::steps(&raw, imu_params, None);
            let Some(mut first) = start(&imu) else {
                continue;
            };
            let mut reading = if imu_params.level.is_none() {
                ImuReading::AsLevel
            } else {
                ImuReading::Levelled
            };
            if let Some(lp) = imu_params.level {
                let hint = |t: f64| first.0.heading_frame_acc(t);
                let levelled = crate::imu_level::level(&raw, lp, &hint);
                // A tag whose tilt neither changes nor is more than small (on a cart, a
                // robot) is read as level. Any other follows the tilt its gyroscope gives,
                // fitted to the starting trajectory; the levelling stays where that fails (a
                // gap in the samples). The z bias given is the start's, that of the levelled
                // rate of turn: close to the gyroscope's own for a small tilt.
                let gyro = || {
                    let k = &first.1.knots;
                    #[allow(clippy::cast_precision_loss)]
                    let bz = k.iter().map(|b| b[2]).sum::<f64>() / k.len().max(1) as f64;
                    let up0 = levelled.first()?.up;
                    crate::imu_level::fit_gyro_tilt(&raw, up0, bz, lp.max_gap_s, &hint)
                };
                if super::imu::steady_and_level(&levelled) {
                    reading = ImuReading::AsLevel;
                    imu = raw.iter().map(ImuStep::as_level).collect();
                } else if let Some(tilt) = gyro() {
                    reading = ImuReading::Gyro(tilt);
                    imu = crate::imu_level::integrate(&raw, &tilt)
                        .into_iter()
                        .map(ImuStep::from)
                        .collect();
                } else {
                    imu = levelled.into_iter().map(ImuStep::from).collect();
                }
                match start(&imu) {
                    Some(again) => first = again,
                    None => continue,
                }
            }
            let (mut spline, mut biases) = first;
            let mut estimated = None;
            if let TagHeight::Estimated(h0) = height {
                // The height from the ranges and the vertical readings along the start, then
                // the start again at that height, and its height once more.
                // Where the second start fails, the first stays, with its height.
                let h = start_height(&spline, &ranges, &imu, imu_params, h0);
                let at = |t: f64| h.at(&spline, t);
                if let Some(again) =
                    super::imu::start(&ranges, &imu, &at, t0, t1, knot_s, imu_params)
                {
                    (spline, biases) = again;
                    estimated = Some(start_height(&spline, &ranges, &imu, imu_params, h0));
                } else {
                    estimated = Some(h);
                }
            }
            out.push(Segment {
                ranges,
                odometry: Vec::new(),
                imu,
                imu_reading: reading,
                biases: Some(biases),
                spline,
                height: estimated,
            });
            tags_out.push(tag);
        }
    }
    if out.is_empty() {
        return Err(JointError::NoOdometry);
    }
    Ok(Segments {
        segments: out,
        pairs: set.pairs,
        tags: tags_out,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle(t: f64) -> [f64; 3] {
        // 0.25 m/s on a circle of 1 m radius around (2, 2), heading along it.
        let w = 0.25;
        [
            2.0 + (w * t).cos(),
            2.0 + (w * t).sin(),
            w * t + std::f64::consts::FRAC_PI_2,
        ]
    }

    #[test]
    fn a_sampled_spline_follows_a_smooth_path() {
        let s = Spline::sample(0.0, 10.0, 0.1, circle);
        for k in 0..100 {
            let t = 0.1 * k as f64 + 0.037;
            let (a, b) = (s.at(t), circle(t));
            for d in 0..3 {
                assert!((a[d] - b[d]).abs() < 1e-3, "{t}: {a:?} vs {b:?}");
            }
        }
        // The basis sums to 1 everywhere.
        for t in [0.0, 0.05, 3.33, 9.99, 10.0] {
            let (_, w) = s.basis(t);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
    }

    /// The four anchors of the tests' rooms.
    const ANCHORS: [[f64; 3]; 4] = [
        [0.2, 0.2, 0.9],
        [4.0, 0.2, 0.9],
        [4.0, 4.1, 0.9],
        [0.2, 4.1, 0.9],
    ];

    /// `count` exact ranges `dt` apart from a tag (antenna 0.1 m up) on `path` to the
    /// [`ANCHORS`] in turn.
    fn exact_ranges(path: impl Fn(f64) -> [f64; 3], count: u32, dt: f64) -> Vec<TimedRange> {
        (0..count)
            .map(|k| {
                let t = dt * f64::from(k);
                let pair = k as usize % 4;
                TimedRange {
                    t,
                    anchor: ANCHORS[pair],
                    frame: None,
                    z: norm(&range_vector(path(t), 0.1, ANCHORS[pair])),
                    pair,
                }
            })
            .collect()
    }

    /// A small problem: a tag on the circle ranging four anchors, with odometry.
    fn problem_data(seconds: f64) -> Vec<Segment> {
        let mut ranges = Vec::new();
        let mut odometry = Vec::new();
        let mut k = 0;
        let mut t = 0.0;
        while t < seconds {
            let a = ANCHORS[k % 4];
            let x = range_vector(circle(t), 0.1, a);
            // An error that depends on the direction in the tag's frame.
            let bias = 0.1 * (x[1].atan2(x[0])).cos();
            ranges.push(TimedRange {
                t,
                anchor: a,
                frame: None,
                z: norm(&x) + bias,
                pair: k % 4,
            });
            let (p0, p1) = (circle(t), circle(t + 0.05));
            odometry.push(OdometryStep {
                t0: t,
                t1: t + 0.05,
                dp: (p1[0] - p0[0]).hypot(p1[1] - p0[1]),
                dtheta: p1[2] - p0[2],
            });
            k += 1;
            t += 0.05;
        }
        // A start off the truth.
        let spline = Spline::sample(0.0, seconds, 0.1, |t| {
            let c = circle(t);
            [c[0] + 0.05, c[1] - 0.03, c[2] + 0.05]
        });
        vec![Segment {
            ranges,
            odometry,
            imu: Vec::new(),
            imu_reading: ImuReading::None,
            biases: None,
            spline,
            height: None,
        }]
    }

    /// The circle's tag with a level IMU instead of odometry: 200 Hz, biases (0.05, −0.03)
    /// m/s² and 0.01 rad/s, no noise; the start's heading off by 0.1 rad.
    fn imu_problem_data(seconds: f64) -> Vec<Segment> {
        let mut segs = problem_data(seconds);
        let seg = &mut segs[0];
        seg.odometry.clear();
        let w: f64 = 0.25;
        let mut t = 0.0;
        while t < seconds {
            let q = circle(t);
            // p̈ = −w²(cos wt, sin wt): in the tag frame (heading wt + π/2) it points left.
            let a = [-w * w * (w * t).cos(), -w * w * (w * t).sin()];
            let (sn, cs) = q[2].sin_cos();
            seg.imu.push(ImuStep {
                t,
                acc: [cs * a[0] + sn * a[1] + 0.05, -sn * a[0] + cs * a[1] - 0.03],
                gyr: w + 0.01,
                up: None,
            });
            t += 0.005;
        }
        seg.biases = Some(Biases::constant(0.0, seconds, 1.0, [0.0, 0.0, 0.005]));
        for c in &mut seg.spline.coef {
            c[2] += 0.1;
        }
        segs
    }

    /// The GP part of a parameter vector: log θ, log σ², `m` pseudo-inputs on a circle (angle
    /// `step`·i + `phase`), four offsets.
    fn gp_start(m: usize, step: f64, phase: f64) -> Vec<f64> {
        let mut x = vec![0.05f64.ln(), 0.5f64.ln(), 3.0f64.ln(), 0.0004f64.ln()];
        for i in 0..m {
            let a = step * i as f64 + phase;
            x.extend([2.0 * a.cos(), 2.0 * a.sin(), 0.8]);
        }
        x.extend([0.01, -0.02, 0.03, 0.0]);
        x
    }

    /// The problem of `segments` (four pairs, default parameters, one segment) for the
    /// gradient checks.
    fn test_problem<'a>(
        kind: KernelKind,
        m: usize,
        segments: &'a [Segment],
        starts: &[usize],
    ) -> Problem<'a> {
        Problem {
            kind,
            m,
            pairs: 4,
            segments,
            p: JointParams::default(),
            starts: starts.to_vec(),
            n: segments[0].ranges.len(),
        }
    }

    /// The four anchors' frames of the anchor-frame tests: each turned its own way, one tipped.
    fn anchor_frames() -> Vec<Rotation> {
        [
            [0.0, 0.0, 0.8],
            [0.0, 0.2, 2.4],
            [1.5, 0.0, -2.4],
            [0.0, -0.3, -0.8],
        ]
        .into_iter()
        .map(cirrus_protocol::capture::attitude_matrix)
        .collect()
    }

    /// The gradient against central differences at the `picks`.
    fn check_gradient(pr: &Problem<'_>, x: &[f64], picks: impl IntoIterator<Item = usize>) {
        let g = pr.gradient(x).unwrap();
        let h = 1e-6;
        for i in picks {
            let (mut up, mut down) = (x.to_vec(), x.to_vec());
            up[i] += h;
            down[i] -= h;
            let fd = (pr.objective(&up).unwrap() - pr.objective(&down).unwrap()) / (2.0 * h);
            assert!(
                (g[i] - fd).abs() < 1e-4 * fd.abs().max(1.0),
                "{:?} parameter {i} of {}: {} vs {fd}",
                pr.kind,
                x.len(),
                g[i]
            );
        }
    }

    /// The reason for [`JointParams::lever_std_m`]: on a steady turn, the trajectory carried a
    /// lever arm δ away in the tag's frame costs the IMU nothing once its accelerometer's bias
    /// takes up the −ψ̇²·δ it then reads, and the prior is what holds it.
    #[test]
    fn a_lever_arm_on_a_steady_turn_costs_the_imu_only_its_bias_and_the_prior_holds_it() {
        let mut segments = imu_problem_data(20.0);
        let seg = &mut segments[0];
        seg.spline = Spline::sample(0.0, 20.0, 0.1, circle);
        let (w, b) = (0.25, [0.05, -0.03, 0.01]);
        seg.biases = Some(Biases::constant(0.0, 20.0, 1.0, b));
        let nb = seg.biases.as_ref().unwrap().knots.len();
        let pr = test_problem(KernelKind::P2, 0, &segments, &[0]);
        let at = |lever: [f64; 2], bias: [f64; 3]| {
            let mut x: Vec<f64> = segments[0]
                .spline
                .coef
                .iter()
                .flat_map(|c| {
                    let (sn, cs) = c[2].sin_cos();
                    [
                        c[0] + cs * lever[0] - sn * lever[1],
                        c[1] + sn * lever[0] + cs * lever[1],
                        c[2],
                    ]
                })
                .collect();
            for _ in 0..nb {
                x.extend(bias);
            }
            x.extend([0.0, 0.0]);
            (pr.imu(&x, None), pr.lever(&x, None))
        };
        let d = [0.2, -0.1];
        let (f0, l0) = at([0.0; 2], b);
        // The accelerometer reads −ψ̇²·δ more than Rᵀp̈: the bias that reads the same.
        let (f1, l1) = at(d, [b[0] + w * w * d[0], b[1] + w * w * d[1], b[2]]);
        let (f2, _) = at(d, b);
        assert!(
            f2 - f0 > 100.0,
            "the lever arm with the bias held costs only {}",
            f2 - f0
        );
        assert!(
            (f1 - f0).abs() < 1e-3 * (f2 - f0),
            "{f0} → {f1} (bias held: {f2})"
        );
        let sigma = JointParams::default().lever_std_m.unwrap();
        let expect = 0.5 * (d[0] * d[0] + d[1] * d[1]) / (sigma * sigma);
        assert_eq!(l0, 0.0);
        assert!((l1 - expect).abs() < 1e-9 * expect, "{l1} against {expect}");
    }

    #[test]
    fn the_imu_terms_gradient_matches_finite_differences() {
        let segments = imu_problem_data(3.0);
        let m = 3;
        let mut x = gp_start(m, 1.7, 0.2);
        let starts = vec![x.len()];
        // Moved from the start, so that the lever arm's prior bites.
        x.extend(
            segments[0]
                .spline
                .coef
                .iter()
                .flat_map(|c| [c[0] + 0.004, c[1] - 0.003, c[2]]),
        );
        let biases = segments[0].biases.as_ref().unwrap();
        for (j, b) in biases.knots.iter().enumerate() {
            x.extend([b[0] + 0.01 * j as f64, b[1] - 0.02, b[2] + 0.001 * j as f64]);
        }
        x.extend([0.03, -0.004]);
        let pr = test_problem(KernelKind::P2, m, &segments, &starts);
        // A spread of coefficients, every bias and both turn parameters.
        let n = x.len();
        check_gradient(&pr, &x, (starts[0]..n - 14).step_by(5).chain(n - 14..n));
    }

    /// The IMU problem with the tag's height estimated (rising and falling by 0.2 m, its
    /// vertical readings biased), for the tag-frame kernel and with the anchors' frames.
    #[test]
    fn the_estimated_heights_gradient_matches_finite_differences() {
        let frames = anchor_frames();
        for (kind, vertical) in [
            (KernelKind::P2, false),
            (KernelKind::P2, true),
            (KernelKind::P1Anchor, false),
        ] {
            // Each case from scratch: vertical readings (biased) or none.
            let mut segments = imu_problem_data(3.0);
            let seg = &mut segments[0];
            for s in &mut seg.imu {
                s.up = vertical
                    .then(|| crate::imu_level::GRAVITY_M_S2 + 0.3 * (2.0 * s.t).sin() + 0.04);
            }
            let nc = seg.spline.coef.len();
            seg.height = Some(Height {
                coef: (0..nc)
                    .map(|k| 0.1 + 0.2 * (0.3 * k as f64).sin())
                    .collect(),
                acc_bias: 0.02,
            });
            if kind.uses_anchor_frame() {
                for r in &mut seg.ranges {
                    r.frame = Some(frames[r.pair]);
                }
            }
            let m = 3;
            // A GP variance large enough that its slope in the inputs shows.
            let mut x = vec![2.0f64.ln(), 0.5f64.ln(), 3.0f64.ln()];
            if kind.uses_anchor_frame() {
                x.push(0.7f64.ln());
            }
            x.push(0.0004f64.ln());
            for i in 0..m {
                let a = 1.7 * i as f64 + 0.2;
                x.extend([2.0 * a.cos(), 2.0 * a.sin(), 0.8]);
                if kind.uses_anchor_frame() {
                    x.extend([1.5 * a.sin(), -2.0 * a.cos(), -0.6]);
                }
            }
            x.extend([0.01, -0.02, 0.03, 0.0]);
            assert_eq!(x.len(), gp_len(kind, m) + 4);
            let starts = vec![x.len()];
            let seg = &segments[0];
            x.extend(seg.spline.coef.iter().flatten());
            for b in &seg.biases.as_ref().unwrap().knots {
                x.extend(b);
            }
            x.extend([0.03, -0.004]);
            let h0 = x.len();
            let h = seg.height.as_ref().unwrap();
            x.extend(&h.coef);
            x.push(h.acc_bias);
            let pr = test_problem(kind, m, &segments, &starts);
            assert_eq!(pr.height_at(0), Some(h0));
            // A spread of the height's coefficients, its bias, and some of the rest.
            let n = x.len();
            let picks = (h0..n - 1)
                .step_by(3)
                .chain([n - 1])
                .chain((starts[0]..h0).step_by(37));
            check_gradient(&pr, &x, picks);
        }
    }

    #[test]
    fn the_imu_start_finds_the_heading_and_the_gyroscopes_bias() {
        // Walking speed (1 m/s on a circle of 1 m, 1 m/s² inwards), exact ranges to four
        // anchors at 100 Hz, an exact IMU with biases (0.05, −0.03) m/s² and 0.01 rad/s: the
        // start's heading, known only from the IMU, follows the truth to a few degrees and
        // its gyroscope bias is within 2 mrad/s.
        let walk = |t: f64| {
            [
                2.0 + t.cos(),
                2.0 + t.sin(),
                t + std::f64::consts::FRAC_PI_2,
            ]
        };
        let seconds = 20.0;
        let ranges = exact_ranges(walk, 2000, 0.01);
        let mut imu = Vec::new();
        for k in 0..4000 {
            let t = f64::from(k) * 0.005;
            let q = walk(t);
            let acc = [-t.cos(), -t.sin()];
            let (sn, cs) = q[2].sin_cos();
            imu.push(ImuStep {
                t,
                acc: [
                    cs * acc[0] + sn * acc[1] + 0.05,
                    -sn * acc[0] + cs * acc[1] - 0.03,
                ],
                gyr: 1.0 + 0.01,
                up: None,
            });
        }
        let (spline, biases) = super::super::imu::start(
            &ranges,
            &imu,
            &|_| 0.1,
            0.0,
            seconds - 0.01,
            0.1,
            &ImuParams::default(),
        )
        .expect("a start");
        assert!(
            (biases.knots[0][2] - 0.01).abs() < 0.002,
            "{:?}",
            biases.knots[0]
        );
        for k in 1..19 {
            let t = f64::from(k);
            let (e, q) = (spline.at(t), walk(t));
            assert!(
                crate::tag_tracker::wrap_pi(e[2] - q[2]).abs() < 0.06,
                "{t} s: heading {} vs {}",
                e[2],
                q[2]
            );
            assert!(
                (e[0] - q[0]).hypot(e[1] - q[1]) < 0.03,
                "{t} s: {e:?} vs {q:?}"
            );
        }
    }

    /// A start that is off along the walk by a smooth 3 cm (as the ranges' pose-dependent
    /// error leaves it) against exact ranges and an exact level IMU: the Gauss–Newton steps
    /// take it to the truth, where L-BFGS alone barely moves it (`newton`'s documentation).
    #[test]
    fn gauss_newton_steps_remove_a_smooth_error_along_the_walk() {
        let seconds = 30.0;
        let w: f64 = 0.25;
        let ranges = exact_ranges(circle, 600, 0.05);
        let bias = [0.05, -0.03, 0.01];
        let imu: Vec<ImuStep> = (0..6000)
            .map(|k| {
                let t = 0.005 * f64::from(k);
                let q = circle(t);
                let a = [-w * w * (w * t).cos(), -w * w * (w * t).sin()];
                let (sn, cs) = q[2].sin_cos();
                ImuStep {
                    t,
                    acc: [
                        cs * a[0] + sn * a[1] + bias[0],
                        -sn * a[0] + cs * a[1] + bias[1],
                    ],
                    gyr: w + bias[2],
                    up: None,
                }
            })
            .collect();
        // Off along the tangent (the heading's direction) by 3 cm·sin(2πt / 7.5 s).
        let along = |t: f64| 0.03 * (2.0 * std::f64::consts::PI * t / 7.5).sin();
        let spline = Spline::sample(0.0, seconds, 0.1, |t| {
            let c = circle(t);
            [
                c[0] + along(t) * c[2].cos(),
                c[1] + along(t) * c[2].sin(),
                c[2],
            ]
        });
        let mut segments = vec![Segment {
            ranges,
            odometry: Vec::new(),
            imu,
            imu_reading: ImuReading::AsLevel,
            biases: Some(Biases::constant(0.0, seconds, 5.0, bias)),
            spline,
            height: None,
        }];
        // A model that is nearly the geometric range: a small GP variance, 2 cm noise.
        let pseudo: Vec<Input> = (0..4)
            .map(|i| range_input(circle(f64::from(i) * 6.0), 0.1, ANCHORS[i as usize], None))
            .collect();
        let start = Fitted {
            fitc: Fitc {
                kernel: super::super::kernel::Kernel {
                    kind: KernelKind::P2,
                    theta: [1e-4, 0.5, 3.0, 1.0],
                },
                noise: 0.02 * 0.02,
                pseudo,
            },
            offsets: vec![0.0; 4],
            nll: 0.0,
            starts: Vec::new(),
        };
        let rmse = |segs: &[Segment]| {
            let n = 280;
            let s: f64 = (0..n)
                .map(|k| {
                    let t = 1.0 + 0.1 * f64::from(k);
                    let (e, q) = (segs[0].spline.at(t), circle(t));
                    (e[0] - q[0]).powi(2) + (e[1] - q[1]).powi(2)
                })
                .sum();
            (s / f64::from(n)).sqrt()
        };
        let before = rmse(&segments);
        let run = |segments: &[Segment], newton_iters: usize, max_iters: u64| {
            let p = JointParams {
                tag_height_m: 0.1,
                newton_iters,
                max_iters,
                ..JointParams::default()
            };
            rmse(
                &refine(&start, segments.to_vec(), &p)
                    .expect("a refinement")
                    .segments,
            )
        };
        let newton = run(&segments, 10, 1);
        let lbfgs = run(&segments, 0, 30);
        assert!(before > 0.02, "{before}");
        assert!(newton < 0.1 * before, "{before} m → {newton} m");
        assert!(lbfgs > 0.6 * before, "L-BFGS alone: {before} m → {lbfgs} m");
        // With levelled readings the steps are not taken.
        segments[0].imu_reading = ImuReading::Levelled;
        assert_eq!(run(&segments, 10, 30), lbfgs);
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        let segments = problem_data(3.0);
        let m = 4;
        let mut x = gp_start(m, 1.3, 0.4);
        let starts = vec![x.len()];
        x.extend(segments[0].spline.coef.iter().flatten());
        for kind in [KernelKind::P1, KernelKind::P2] {
            let pr = test_problem(kind, m, &segments, &starts);
            // Every kernel parameter and offset, and a spread of coefficients.
            let picks = (0..4)
                .chain(4 + 3 * m..4 + 3 * m + 4)
                .chain((starts[0]..x.len()).step_by(7))
                .chain([5, 9]);
            check_gradient(&pr, &x, picks);
        }
    }

    /// Eq. 1.7: the same problem with the anchors' frames known (each turned its own way, one
    /// tipped), the GP's inputs 6-D and θ3 among its parameters.
    #[test]
    fn the_anchor_frame_kernels_gradient_matches_finite_differences() {
        let mut segments = problem_data(3.0);
        let frames = anchor_frames();
        for r in &mut segments[0].ranges {
            r.frame = Some(frames[r.pair]);
        }
        let m = 4;
        let mut x = vec![
            0.05f64.ln(),
            0.5f64.ln(),
            3.0f64.ln(),
            0.7f64.ln(),
            0.0004f64.ln(),
        ];
        for i in 0..m {
            let a = 1.3 * i as f64 + 0.4;
            x.extend([
                2.0 * a.cos(),
                2.0 * a.sin(),
                0.8,
                1.5 * a.sin(),
                -2.0 * a.cos(),
                -0.6,
            ]);
        }
        x.extend([0.01, -0.02, 0.03, 0.0]);
        let gp = gp_len(KernelKind::P1Anchor, m);
        assert_eq!(x.len(), gp + 4);
        let starts = vec![x.len()];
        x.extend(segments[0].spline.coef.iter().flatten());
        let pr = test_problem(KernelKind::P1Anchor, m, &segments, &starts);
        // Every kernel parameter (θ3 too), the noise, both halves of two pseudo-inputs, every
        // offset, and a spread of coefficients.
        let picks = (0..5)
            .chain(5..17)
            .chain(gp..gp + 4)
            .chain((starts[0]..x.len()).step_by(7));
        check_gradient(&pr, &x, picks);
    }
}
