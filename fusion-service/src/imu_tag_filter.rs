//! The tag filter for a tag whose only motion sensor is an IMU (a hand-held tag, thesis P2's
//! setting): its pose from ranges to anchors and a level IMU, with the IMU's biases in the
//! state. [`crate::tag_tracker::TagTracker`] fuses wheel odometry; an IMU measures
//! acceleration, not displacement, so its errors integrate twice and its biases must be
//! estimated, which a particle filter over (x, y, θ) cannot do (a first try, with the biases
//! as noise, kept the position but lost the heading by 21–99°: docs/range-model.md).
//!
//! - **State**: x = (p_x, p_y, v_x, v_y, θ, b_ax, b_ay, b_g, l_x, l_y, z, v_z, b_up):
//!   position and velocity in the room's frame, heading, the accelerometer's x and y biases,
//!   the gyroscope's z bias, the levelling's error; with [`ImuHeightParams`], the antenna's
//!   height above the one the ranges are given for, its vertical velocity and the vertical
//!   reading's bias (z̈ = f_up − g − b_up; without, the three stay 0).
//! - **Process** (every IMU sample, the previous sample held): the IMU as in
//!   [`crate::range_model::imu`] — specific force a = Rᵀ(θ)·p̈ + b_a along the tag's x and y,
//!   angular rate ω = θ̇ + b_g — inverted: p̈ = R(θ)·(a − b_a), θ̇ = ω − b_g; the sensor's
//!   noise per sample, an unmodelled acceleration (white, `unmodelled_acc`), and the biases'
//!   random walks ([`ImuParams`]). Without a recent IMU sample the velocity is held and the
//!   unmodelled acceleration is `no_imu_acc`.
//! - **Range update** (extended Kalman): the slant range ‖p − p_A‖ with the measurement's std,
//!   or with a range model (thesis P1/P2, [`RangeExpectation`]) its pose-dependent mean μ(x, y,
//!   θ, z) (Jacobian by central differences) and std σ(pose) times `range_model_inflation`.
//!   Innovations beyond `gate` standard deviations are not applied (a range through the body).
//! - **Start**: ranges alone do not show the heading. Once ranges from `min_anchors` anchors
//!   span `init_window_s`, a least-squares fit of a position and a velocity over them starts
//!   `headings` hypotheses (a Gaussian sum), one per sector of heading; each weighs by its
//!   ranges' likelihood (its innovations, capped at the gate), and hypotheses fall away below
//!   `prune_below` of the best as the tag's accelerations, rotated by the wrong heading,
//!   disagree with its ranges. When most of the best hypothesis' recent ranges fail the
//!   gate (`lost_share` of about `lost_window`), the filter starts again.
//! - **AOA update** (thesis P4's network, a distribution over the angle at which the tag sees
//!   the anchor): assumed-density filtering. Each hypothesis' state gives the angle a
//!   Gaussian prior; times the distribution (floored and tempered as in
//!   [`crate::tag_tracker::TagParams`]) on its bins, that is the angle's posterior, whose mean
//!   and variance a Gaussian measurement of the angle reproduces — applied as an extended
//!   Kalman update. The hypothesis weighs by the prior's expectation of the likelihood, so a
//!   wrong heading loses weight at once: the AOA sees the heading that ranges do not.
//!   A network used where it was not trained is confidently wrong; the filter averages how
//!   well each raw distribution agrees with its hypotheses (`aoa_agreement`,
//!   [`crate::aoa::agreement`]) and applies the AOA only while that beats a uniform
//!   distribution.
//!
//! A plain state machine: inputs and their times come in, nothing else.

use nalgebra::{SMatrix, SVector};

use std::f64::consts::TAU;

use crate::aoa::agreement::{Agreement, AgreementParams};
use crate::aoa::dist::bin_centre;
use crate::imu_level::{Leveller, RawImu};
use crate::range_model::imu::{ImuParams, ImuStep};
use crate::tag_tracker::{wrap_pi, RangeExpectation, TagEstimate};

type State = SVector<f64, 13>;
type Cov = SMatrix<f64, 13, 13>;
type Row = SMatrix<f64, 1, 13>;

const PX: usize = 0;
const PY: usize = 1;
const VX: usize = 2;
const VY: usize = 3;
const TH: usize = 4;
const BAX: usize = 5;
const BAY: usize = 6;
const BG: usize = 7;
/// The levelling's error, as the acceleration it adds in the room's frame (x, y).
const LX: usize = 8;
const LY: usize = 9;
/// With [`ImuHeightParams`]: the antenna's height above the one the ranges are given for (the
/// setup's tag height), its vertical velocity and the vertical reading's bias. Without, they
/// stay 0 with no variance.
const PZ: usize = 10;
const VZ: usize = 11;
const BUP: usize = 12;

/// The tag's height estimated with its pose ([`ImuFilterParams::height`]): a phone raised
/// and lowered as it is carried. Ranges to anchors at different heights see the height; the
/// IMU's vertical specific force (gravity plus the vertical acceleration, less a bias in the
/// state) carries it between them, as in the calibration's [`crate::range_model::height`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuHeightParams {
    /// Prior standard deviation of the height about the setup's, m.
    pub start_std_m: f64,
    /// … of the vertical velocity, m/s.
    pub start_vel_std: f64,
    /// … of the vertical reading's bias, m/s².
    pub bias0: f64,
    /// Vertical acceleration the vertical reading does not explain, white, m/s² per √Hz.
    pub unmodelled_acc: f64,
    /// Vertical acceleration without a vertical reading (no recent IMU sample, or one that
    /// gives none), white, m/s² per √Hz: the height then follows the ranges alone.
    pub no_up_acc: f64,
}

impl Default for ImuHeightParams {
    fn default() -> Self {
        Self {
            start_std_m: 0.3,
            start_vel_std: 0.3,
            bias0: 0.2,
            unmodelled_acc: 0.1,
            no_up_acc: 0.5,
        }
    }
}

/// Parameters of [`ImuTagFilter`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuFilterParams {
    /// The IMU's noise per sample and its biases' random walks (the same model as the
    /// calibration's prior; its knot spacing is not used here).
    pub imu: ImuParams,
    /// Acceleration the level IMU does not see (a hand's jolts, a tilt's share of gravity),
    /// white, m/s² per √Hz.
    pub unmodelled_acc: f64,
    /// Turning the level IMU's gyroscope does not see (a tilted tag's z axis is not the
    /// vertical), white, rad/s per √Hz: without it the heading's variance shrinks without
    /// bound under AOA updates, and a confident mistake can no longer be undone.
    pub unmodelled_turn: f64,
    /// The same without an IMU sample for `max_imu_gap_s`: the velocity is then held.
    pub no_imu_acc: f64,
    /// An IMU sample older than this no longer drives the process, s.
    pub max_imu_gap_s: f64,
    /// Heading noise while no IMU sample drives the process, rad per √s (the hand may turn).
    pub no_imu_turn: f64,
    /// With no input for this long, or an input this far back in time, the filter starts
    /// again, s.
    pub max_gap_s: f64,
    /// Prior standard deviation of the accelerometer's biases, m/s².
    pub acc_bias0: f64,
    /// … of the gyroscope's bias, rad/s.
    pub gyr_bias0: f64,
    /// With levelling (`imu.level`): prior standard deviation of the levelling's error, as the
    /// horizontal acceleration a wrong vertical adds (g per radian), in the room's frame,
    /// m/s². A tilt error stays put in the room as the tag turns about the vertical, and the
    /// levelling's slow pull and the gyroscope's biases move it: a random walk.
    pub level_err0: f64,
    /// … its random walk, m/s² per √s.
    pub level_err_walk: f64,
    /// With levelling, the IMU is still read as level until it shows a tilt: over a window
    /// of `level_window_s`, its mean specific force leaning more than `level_lean_rad` from
    /// its z axis, or its x and y rates' RMS above `level_rate_rad_s`. From then on the filter
    /// levels it. Levelling an IMU that is level only adds the levelling's own errors: its
    /// start takes the vertical from the first samples, tilted by the walk's acceleration
    /// then, and the heading takes longer to find (measured: the first 10 s' heading RMSE
    /// 14–22° read as level, 47–51° levelled).
    pub level_lean_rad: f64,
    /// See `level_lean_rad`.
    pub level_rate_rad_s: f64,
    /// See `level_lean_rad`, s.
    pub level_window_s: f64,
    /// Floor of the starting position's and velocity's standard deviations, m and m/s.
    pub start_pos_std: f64,
    /// …
    pub start_vel_std: f64,
    /// Ranges for the start: from this many anchors at least …
    pub min_anchors: usize,
    /// … over this long, s.
    pub init_window_s: f64,
    /// Heading hypotheses at the start (sectors of 360°/n, each a Gaussian of the sector's
    /// half-width).
    pub headings: usize,
    /// A hypothesis whose weight falls below this share of the best one's is dropped.
    pub prune_below: f64,
    /// A hypothesis within this heading and …
    pub merge_heading_rad: f64,
    /// … this distance of a better one is dropped (two sectors that found the same pose), m.
    pub merge_pos_m: f64,
    /// Innovations beyond this many standard deviations are not applied.
    pub gate: f64,
    /// The filter starts again when the best hypothesis' share of gated ranges, averaged
    /// over about `lost_window` ranges (exponentially), exceeds `lost_share`.
    pub lost_window: f64,
    /// See `lost_window`.
    pub lost_share: f64,
    /// The range model's σ is multiplied by this: consecutive ranges of one anchor from nearly
    /// one pose share the model's remaining error, which a Kalman update takes as independent.
    pub range_model_inflation: f64,
    /// The range model is used only from this long after the start, s, and while the heading
    /// is known to within `range_model_max_heading_std_rad` (as in
    /// [`crate::tag_tracker::TagParams`]: the model's bias depends on the heading).
    pub range_model_after_s: f64,
    /// See `range_model_after_s`.
    pub range_model_max_heading_std_rad: f64,
    /// Use angle-of-arrival updates.
    pub use_aoa: bool,
    /// Share of a uniform distribution mixed into every AOA distribution (as in
    /// [`crate::tag_tracker::TagParams`]): one confident mistake cannot move the state far.
    pub aoa_floor: f64,
    /// Full AOA updates' worth of evidence per second, however many CIRs arrive: each
    /// distribution is raised to this times the time since the previous AOA update (at most
    /// 1), as in [`crate::tag_tracker::TagParams`]; a network's mistakes repeat from one CIR to
    /// the next. `None`: every distribution raised to `aoa_tempering`.
    pub aoa_evidence_hz: Option<f64>,
    /// See `aoa_evidence_hz`.
    pub aoa_tempering: f64,
    /// The AOA moves the state only while the prior standard deviation of the angle is below
    /// this (rad): beyond it the angle's prior wraps around the circle and is no Gaussian on a
    /// line; the hypothesis still weighs by the distribution.
    pub aoa_max_prior_std_rad: f64,
    /// The network's agreement with the filter ([`crate::aoa::agreement`]): the log of the
    /// hypotheses' (weighted) prior expectation of each raw distribution relative to a
    /// uniform one, averaged. A network used where it was not trained (a place passed facing
    /// another way) puts its mass away from the angle ranges and IMU say; its AOA then only
    /// scores, and moves nothing, until the average is back above the threshold.
    pub aoa_agreement: AgreementParams,
    /// Estimate the tag's height with its pose; `None`: the height is the setup's (each
    /// range's `height_m` is the anchor's height above the tag's antenna).
    pub height: Option<ImuHeightParams>,
}

impl Default for ImuFilterParams {
    fn default() -> Self {
        Self {
            imu: ImuParams::default(),
            unmodelled_acc: 0.1,
            unmodelled_turn: 0.02,
            no_imu_acc: 2.0,
            max_imu_gap_s: 0.1,
            no_imu_turn: 0.5,
            max_gap_s: 2.0,
            acc_bias0: 0.2,
            gyr_bias0: 0.02,
            level_err0: 0.2,
            level_err_walk: 0.03,
            // A walk's accelerations (up to about 1 m/s² on its curves) lean a level IMU's
            // mean specific force by up to 6°; its x and y rates are its biases and noise.
            level_lean_rad: 6f64.to_radians(),
            level_rate_rad_s: 0.05,
            level_window_s: 0.2,
            start_pos_std: 0.1,
            start_vel_std: 0.3,
            min_anchors: 3,
            init_window_s: 0.5,
            headings: 12,
            prune_below: 1e-4,
            merge_heading_rad: 5f64.to_radians(),
            merge_pos_m: 0.1,
            gate: 4.0,
            lost_window: 50.0,
            lost_share: 0.5,
            range_model_inflation: 2.0,
            range_model_after_s: 5.0,
            range_model_max_heading_std_rad: 20f64.to_radians(),
            use_aoa: true,
            aoa_floor: 0.3,
            aoa_evidence_hz: Some(10.0),
            aoa_agreement: AgreementParams::default(),
            aoa_tempering: 1.0,
            aoa_max_prior_std_rad: 45f64.to_radians(),
            height: None,
        }
    }
}

/// An input of [`ImuTagFilter`].
#[derive(Debug, Clone, Copy)]
pub enum ImuInput<'a> {
    /// One IMU sample, levelled: the heading frame's acceleration and turn, and the vertical
    /// specific force where given (used with [`ImuHeightParams`]).
    Imu(ImuStep),
    /// One three-axis IMU sample in the tag's frame, levelled by the filter
    /// ([`crate::imu_level`], the settings `imu.level`; read as level without them).
    Raw(RawImu),
    /// A range to an anchor.
    Range {
        /// Measurement time, s.
        t: f64,
        /// The anchor's position.
        anchor: [f64; 2],
        /// Measured range, m.
        range_m: f64,
        /// Its standard deviation without a model, m.
        std_m: f64,
        /// Height of the anchor's antenna above the tag's, m.
        height_m: f64,
        /// The range model of this tag–anchor pair; `None`: the geometric range with `std_m`.
        model: Option<&'a dyn RangeExpectation>,
    },
    /// The network's distribution of the angle at which the tag sees `anchor`, in the tag's
    /// frame (thesis P4 eq. 4.24).
    Aoa {
        /// Reception time, s.
        t: f64,
        /// The transmitting anchor's position.
        anchor: [f64; 2],
        /// Probabilities over the bins of [0, 2π), summing to 1.
        dist: &'a [f32],
    },
}

impl<'a> ImuInput<'a> {
    /// The particle filter's range or AOA input as this filter's; `None` for odometry.
    pub fn of(input: crate::tag_tracker::TagInput<'a>) -> Option<Self> {
        match input {
            crate::tag_tracker::TagInput::Aoa { t, anchor, dist } => {
                Some(Self::Aoa { t, anchor, dist })
            }
            crate::tag_tracker::TagInput::Range {
                t,
                anchor,
                range_m,
                std_m,
                height_m,
                model,
            } => Some(Self::Range {
                t,
                anchor,
                range_m,
                std_m,
                height_m,
                model,
            }),
            _ => None,
        }
    }
}

#[derive(Debug, Clone)]
struct Hypothesis {
    x: State,
    p: Cov,
    /// Log weight, the best one's 0 after every update.
    log_w: f64,
    /// Share of gated ranges, exponentially averaged over `lost_window` ranges.
    gated: f64,
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    t: f64,
    anchor: [f64; 2],
    height_m: f64,
    range_m: f64,
}

/// Counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ImuFilterCounts {
    /// Range updates applied (in the best hypothesis).
    pub ranges: u64,
    /// Ranges beyond the gate (in the best hypothesis).
    pub gated: u64,
    /// AOA updates that moved the best hypothesis.
    pub aoa: u64,
    /// Starts (the first, and one after each loss).
    pub starts: u64,
}

/// The filter.
#[derive(Debug, Clone)]
pub struct ImuTagFilter {
    p: ImuFilterParams,
    hyps: Vec<Hypothesis>,
    pending: Vec<Pending>,
    /// Time the state is at.
    t: f64,
    /// The latest IMU sample.
    imu: Option<ImuStep>,
    /// The IMU's sample period, s (the latest gap between samples).
    imu_period: f64,
    /// Time of the latest start.
    started: f64,
    /// Time of the latest AOA input.
    last_aoa: Option<f64>,
    /// The network's agreement (`aoa_agreement`).
    agreement: Agreement,
    /// The levelling of raw samples, once the IMU has shown a tilt (`level_lean_rad`).
    leveller: Option<Leveller>,
    /// The window watching for a tilt: start time, sums of the specific force and of the x
    /// and y rates' squares, samples.
    tilt_watch: Option<(f64, [f64; 3], f64, f64)>,
    /// Counters.
    pub counts: ImuFilterCounts,
}

impl ImuTagFilter {
    /// A filter waiting for its first ranges.
    pub fn new(p: ImuFilterParams) -> Self {
        Self {
            p,
            hyps: Vec::new(),
            pending: Vec::new(),
            t: f64::NAN,
            imu: None,
            imu_period: 0.005,
            started: f64::NAN,
            last_aoa: None,
            agreement: Agreement::new(p.aoa_agreement),
            leveller: None,
            tilt_watch: None,
            counts: ImuFilterCounts::default(),
        }
    }

    /// A raw sample levelled, or read as level (without `imu.level`, or until the IMU shows
    /// a tilt: `level_lean_rad`); `None` when it is not finite. The levelling runs blind (its
    /// slow time constant): what it gets wrong, the state's levelling error (`LX`, `LY`)
    /// takes up from the ranges.
    fn level(&mut self, raw: RawImu) -> Option<ImuStep> {
        if !raw.is_finite() {
            return None;
        }
        let as_level = ImuStep::as_level(&raw);
        let Some(lp) = self.p.imu.level else {
            return Some(as_level);
        };
        if self.leveller.is_none() {
            if !self.shows_tilt(&raw) {
                return Some(as_level);
            }
            self.leveller = Some(Leveller::new(lp));
            let var = self.p.level_err0.powi(2);
            for h in &mut self.hyps {
                level_err_prior(&mut h.p, var);
            }
        }
        // The up vector turns by the gyroscope less the z bias the state has found.
        let bz = self.best().map_or(0.0, |h| h.x[BG]);
        let leveller = self.leveller.as_mut()?;
        leveller.set_gyr_bias([0.0, 0.0, bz]);
        leveller.update(raw, None).map(ImuStep::from)
    }

    /// Whether the IMU has shown a tilt over the window that `raw` completes.
    fn shows_tilt(&mut self, raw: &RawImu) -> bool {
        let (t0, mut f, mut w2, mut n) = self.tilt_watch.unwrap_or((raw.t, [0.0; 3], 0.0, 0.0));
        if raw.t < t0 {
            self.tilt_watch = None;
            return false;
        }
        for (fi, ai) in f.iter_mut().zip(raw.acc) {
            *fi += ai;
        }
        w2 += raw.gyr[0].powi(2) + raw.gyr[1].powi(2);
        n += 1.0;
        if raw.t - t0 < self.p.level_window_s {
            self.tilt_watch = Some((t0, f, w2, n));
            return false;
        }
        self.tilt_watch = None;
        let norm = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        let lean = if norm > 0.0 {
            (f[2] / norm).clamp(-1.0, 1.0).acos()
        } else {
            0.0
        };
        lean > self.p.level_lean_rad || (w2 / n).sqrt() > self.p.level_rate_rad_s
    }

    /// Whether the filter levels its raw IMU samples (it has seen a tilt, `level_lean_rad`).
    pub fn levelling(&self) -> bool {
        self.leveller.is_some()
    }

    /// The parameters.
    pub fn params(&self) -> &ImuFilterParams {
        &self.p
    }

    /// Heading hypotheses alive (0 before the start).
    pub fn hypotheses(&self) -> usize {
        self.hyps.len()
    }

    /// The estimated biases (accelerometer x, y in m/s², gyroscope in rad/s) of the best
    /// hypothesis; `None` before the start.
    pub fn biases(&self) -> Option<[f64; 3]> {
        self.best().map(|h| [h.x[BAX], h.x[BAY], h.x[BG]])
    }

    /// The estimated velocity in the room's frame, m/s; `None` before the start.
    pub fn velocity(&self) -> Option<[f64; 2]> {
        self.best().map(|h| [h.x[VX], h.x[VY]])
    }

    /// With [`ImuHeightParams`], the best hypothesis' height of the antenna above the one
    /// the ranges are given for and its standard deviation, m; `None` before the start or
    /// when the height is held.
    pub fn raised(&self) -> Option<(f64, f64)> {
        self.p.height?;
        self.best()
            .map(|h| (h.x[PZ], h.p[(PZ, PZ)].max(0.0).sqrt()))
    }

    /// Feed one input; the estimate after it, once started.
    pub fn update(&mut self, input: ImuInput<'_>) -> Option<TagEstimate> {
        match input {
            ImuInput::Raw(raw) => {
                return match self.level(raw) {
                    Some(step) => self.update(ImuInput::Imu(step)),
                    None => self.estimate(),
                };
            }
            ImuInput::Imu(s) => {
                if !(s.t.is_finite()
                    && s.acc.iter().all(|v| v.is_finite())
                    && s.gyr.is_finite()
                    && s.up.is_none_or(f64::is_finite))
                {
                    return self.estimate();
                }
                self.check_gap(s.t);
                if !self.hyps.is_empty() {
                    self.advance(s.t);
                }
                if let Some(l) = self.imu {
                    let gap = s.t - l.t;
                    if gap > 0.0 && gap <= self.p.max_imu_gap_s {
                        self.imu_period = gap;
                    }
                }
                // A sample older than the latest is dropped, unless the clock went back.
                if self
                    .imu
                    .is_none_or(|l| s.t >= l.t || l.t - s.t > self.p.max_imu_gap_s)
                {
                    self.imu = Some(s);
                }
            }
            ImuInput::Range {
                t,
                anchor,
                range_m,
                std_m,
                height_m,
                model,
            } => {
                if !(t.is_finite()
                    && range_m.is_finite()
                    && height_m.is_finite()
                    && anchor.iter().all(|v| v.is_finite()))
                {
                    return self.estimate();
                }
                self.check_gap(t);
                if self.hyps.is_empty() {
                    self.pending.push(Pending {
                        t,
                        anchor,
                        height_m,
                        range_m,
                    });
                    self.try_start();
                } else {
                    // Without a model, a range whose std is not positive is not applied
                    // (`range`).
                    self.advance(t);
                    self.range(anchor, range_m, std_m, height_m, model);
                }
            }
            ImuInput::Aoa { t, anchor, dist } => {
                if !(t.is_finite()
                    && anchor.iter().all(|v| v.is_finite())
                    && !dist.is_empty()
                    && dist.iter().all(|q| q.is_finite() && *q >= 0.0))
                {
                    return self.estimate();
                }
                self.check_gap(t);
                // Before the start there is no pose to see the anchor from.
                if self.hyps.is_empty() || !self.p.use_aoa {
                    return self.estimate();
                }
                self.advance(t);
                let kappa = match self.p.aoa_evidence_hz {
                    Some(hz) => {
                        let dt = self.last_aoa.map_or(0.0, |l| (t - l).max(0.0));
                        (hz * dt).min(1.0)
                    }
                    None => self.p.aoa_tempering,
                };
                self.last_aoa = Some(self.last_aoa.map_or(t, |l| l.max(t)));
                let agrees = self.score_aoa(t, anchor, dist);
                if kappa > 0.0 && agrees {
                    self.aoa(anchor, dist, kappa);
                }
            }
        }
        self.estimate()
    }

    /// The estimate: the best hypothesis' position and heading; the standard deviations
    /// include the other hypotheses' spread about it. `None` before the start.
    pub fn estimate(&self) -> Option<TagEstimate> {
        let b = self.best()?;
        let c = self.covariance()?;
        Some(TagEstimate {
            t: self.t,
            x: b.x[PX],
            y: b.x[PY],
            heading: wrap_pi(b.x[TH]),
            pos_std_m: (c[0][0] + c[1][1]).sqrt(),
            heading_std_rad: c[2][2].sqrt(),
            raised_m: self.p.height.map(|_| b.x[PZ]),
        })
    }

    /// Covariance of (x, y, θ): the best hypothesis' plus the others' spread about it, each
    /// weighed by its weight; `None` before the start.
    pub fn covariance(&self) -> Option<[[f64; 3]; 3]> {
        let b = self.best()?;
        let total: f64 = self.hyps.iter().map(|h| h.log_w.exp()).sum();
        let idx = [PX, PY, TH];
        let mut c = [[0.0; 3]; 3];
        for h in &self.hyps {
            let w = h.log_w.exp() / total;
            let d = [
                h.x[PX] - b.x[PX],
                h.x[PY] - b.x[PY],
                wrap_pi(h.x[TH] - b.x[TH]),
            ];
            for i in 0..3 {
                for j in 0..3 {
                    c[i][j] += w * (h.p[(idx[i], idx[j])] + d[i] * d[j]);
                }
            }
        }
        Some(c)
    }

    /// Start again after `max_gap_s` without input, or at an input that far back in time.
    fn check_gap(&mut self, t: f64) {
        if !self.hyps.is_empty() && (t - self.t).abs() > self.p.max_gap_s {
            self.restart();
        }
    }

    fn restart(&mut self) {
        self.hyps.clear();
        self.pending.clear();
        self.imu = None;
    }

    fn best(&self) -> Option<&Hypothesis> {
        self.hyps.iter().max_by(|a, b| a.log_w.total_cmp(&b.log_w))
    }

    /// Start from the pending ranges (those of the last `init_window_s`) once they come from
    /// `min_anchors` anchors (3 at least) and span 80 % of the window: position and velocity
    /// by Gauss–Newton, one hypothesis per heading sector.
    fn try_start(&mut self) {
        let Some(last) = self.pending.iter().map(|r| r.t).reduce(f64::max) else {
            return;
        };
        let window = self.p.init_window_s;
        self.pending.retain(|r| last - r.t <= window && r.t <= last);
        let first = self.pending.iter().map(|r| r.t).fold(last, f64::min);
        let mut anchors: Vec<[f64; 2]> = Vec::new();
        for r in &self.pending {
            if !anchors.iter().any(|a| a == &r.anchor) {
                anchors.push(r.anchor);
            }
        }
        if anchors.len() < self.p.min_anchors.max(3) || last - first < 0.8 * window {
            return;
        }
        let Some((pos, vel, cov)) = fit_start(&self.pending, &anchors, last) else {
            return;
        };
        if !cov.iter().all(|v| v.is_finite()) {
            return;
        }
        let n = self.p.headings.max(1);
        #[allow(clippy::cast_precision_loss)] // a handful of hypotheses
        let sector = std::f64::consts::TAU / n as f64;
        let pos_var = [
            cov[0].max(self.p.start_pos_std.powi(2)),
            cov[1].max(self.p.start_pos_std.powi(2)),
        ];
        let vel_var = [
            cov[2].max(self.p.start_vel_std.powi(2)),
            cov[3].max(self.p.start_vel_std.powi(2)),
        ];
        self.hyps = (0..n)
            .map(|k| {
                #[allow(clippy::cast_precision_loss)]
                let th = -std::f64::consts::PI + (k as f64 + 0.5) * sector;
                let mut x = State::zeros();
                x[PX] = pos[0];
                x[PY] = pos[1];
                x[VX] = vel[0];
                x[VY] = vel[1];
                x[TH] = th;
                let mut p = Cov::zeros();
                p[(PX, PX)] = pos_var[0];
                p[(PY, PY)] = pos_var[1];
                p[(VX, VX)] = vel_var[0];
                p[(VY, VY)] = vel_var[1];
                p[(TH, TH)] = (sector / 2.0).powi(2);
                p[(BAX, BAX)] = self.p.acc_bias0.powi(2);
                p[(BAY, BAY)] = self.p.acc_bias0.powi(2);
                p[(BG, BG)] = self.p.gyr_bias0.powi(2);
                if let Some(hp) = self.p.height {
                    p[(PZ, PZ)] = hp.start_std_m.powi(2);
                    p[(VZ, VZ)] = hp.start_vel_std.powi(2);
                    p[(BUP, BUP)] = hp.bias0.powi(2);
                }
                if self.leveller.is_some() {
                    level_err_prior(&mut p, self.p.level_err0.powi(2));
                }
                Hypothesis {
                    x,
                    p,
                    log_w: 0.0,
                    gated: 0.0,
                }
            })
            .collect();
        self.t = last;
        self.started = last;
        self.pending.clear();
        self.counts.starts += 1;
    }

    /// Run the process from the state's time to `t`.
    fn advance(&mut self, t: f64) {
        let dt = t - self.t;
        if dt.is_nan() || dt <= 0.0 {
            return;
        }
        let imu = self
            .imu
            .filter(|s| t - s.t <= self.p.max_imu_gap_s && s.t <= t);
        let p = &self.p;
        let sample_dt = self.imu_period;
        let levelling = self.leveller.is_some();
        for h in &mut self.hyps {
            propagate(h, imu.as_ref(), dt, p, sample_dt, levelling);
        }
        self.t = t;
    }

    fn range(
        &mut self,
        anchor: [f64; 2],
        range_m: f64,
        std_m: f64,
        height_m: f64,
        model: Option<&dyn RangeExpectation>,
    ) {
        let settled = self.t - self.started >= self.p.range_model_after_s;
        let sure = self
            .estimate()
            .is_some_and(|e| e.heading_std_rad < self.p.range_model_max_heading_std_rad);
        let model = model.filter(|_| settled && sure);
        let with_height = self.p.height.is_some();
        let best = self.best_index();
        let gate2 = self.p.gate * self.p.gate;
        let decay = 1.0 / self.p.lost_window.max(1.0);
        for (i, h) in self.hyps.iter_mut().enumerate() {
            let (expected, jac, r_var) = match model {
                Some(m) => {
                    let pose = [h.x[PX], h.x[PY], h.x[TH]];
                    let raised = h.x[PZ];
                    let (mu, s) = m.expect(pose, raised);
                    let mut jac = Row::zeros();
                    let step = 1e-4;
                    for (d, idx) in [PX, PY, TH].into_iter().enumerate() {
                        let (mut up, mut down) = (pose, pose);
                        up[d] += step;
                        down[d] -= step;
                        jac[idx] =
                            (m.expect(up, raised).0 - m.expect(down, raised).0) / (2.0 * step);
                    }
                    if with_height {
                        jac[PZ] = (m.expect(pose, raised + step).0
                            - m.expect(pose, raised - step).0)
                            / (2.0 * step);
                    }
                    (mu, jac, (s * self.p.range_model_inflation).powi(2))
                }
                None => {
                    let (dx, dy) = (h.x[PX] - anchor[0], h.x[PY] - anchor[1]);
                    // The anchor's height above the antenna, which the state may have raised.
                    let dz = height_m - h.x[PZ];
                    // Non-finite states give a non-finite r (max would hide a NaN).
                    let r = if dx.is_finite() && dy.is_finite() && dz.is_finite() {
                        dx.hypot(dy).hypot(dz).max(1e-6)
                    } else {
                        f64::NAN
                    };
                    let mut jac = Row::zeros();
                    jac[PX] = dx / r;
                    jac[PY] = dy / r;
                    jac[PZ] = -dz / r;
                    if std_m.is_nan() || std_m <= 0.0 {
                        continue;
                    }
                    (r, jac, std_m * std_m)
                }
            };
            if !(expected.is_finite()
                && r_var > 0.0
                && r_var.is_finite()
                && jac.iter().all(|v| v.is_finite()))
            {
                // A state or model gone wrong: the hypothesis is dropped below.
                h.log_w = f64::NEG_INFINITY;
                continue;
            }
            let nu = range_m - expected;
            let ph = h.p * jac.transpose();
            let s = (jac * ph)[(0, 0)] + r_var;
            let d2 = nu * nu / s;
            h.log_w += -0.5 * d2.min(gate2) - 0.5 * s.ln();
            h.gated *= 1.0 - decay;
            if d2 > gate2 {
                h.gated += decay;
                if Some(i) == best {
                    self.counts.gated += 1;
                }
                continue;
            }
            if Some(i) == best {
                self.counts.ranges += 1;
            }
            let k = ph / s;
            h.x += k * nu;
            h.x[TH] = wrap_pi(h.x[TH]);
            // Joseph form: stays symmetric and positive.
            let ikh = Cov::identity() - k * jac;
            h.p = ikh * h.p * ikh.transpose() + k * k.transpose() * r_var;
        }
        self.settle();
    }

    /// Fold `dist`'s agreement with the hypotheses into the running average
    /// (`aoa_agreement`); whether the network agrees well enough to be used.
    fn score_aoa(&mut self, t: f64, anchor: [f64; 2], dist: &[f32]) -> bool {
        let nb = dist.len();
        #[allow(clippy::cast_precision_loss)] // 256 bins
        let nbf = nb as f64;
        let (mut num, mut den) = (0.0, 0.0);
        for h in &self.hyps {
            let Some((predicted, _, _, prior)) = angle_prior(h, anchor) else {
                continue;
            };
            let (mut g0, mut gq) = (0.0, 0.0);
            for (b, &q) in dist.iter().enumerate() {
                let d = wrap_pi(bin_centre(b, nb) - predicted);
                let g = (-0.5 * d * d / prior).exp();
                g0 += g;
                gq += g * f64::from(q) * nbf;
            }
            if g0 > 0.0 {
                let w = h.log_w.exp();
                num += w * gq / g0;
                den += w;
            }
        }
        let ratio = (den > 0.0).then(|| num / den);
        self.agreement.update(t, ratio)
    }

    /// The network's agreement with the filter (`aoa_agreement`); `None` before any AOA.
    pub fn aoa_agreement(&self) -> Option<f64> {
        self.agreement.value()
    }

    /// An AOA update of every hypothesis with `dist` raised to `kappa` (module docs).
    fn aoa(&mut self, anchor: [f64; 2], dist: &[f32], kappa: f64) {
        let nb = dist.len();
        #[allow(clippy::cast_precision_loss)] // 256 bins
        let (nbf, bin) = (nb as f64, TAU / nb as f64);
        let floor = self.p.aoa_floor.clamp(0.0, 1.0);
        // The likelihood of each bin relative to a uniform distribution's, floored, tempered.
        let lik: Vec<f64> = dist
            .iter()
            .map(|&q| ((1.0 - floor) * f64::from(q) * nbf + floor).powf(kappa))
            .collect();
        if !lik.iter().all(|l| l.is_finite()) {
            return;
        }
        // A bin is no finer than its width: the variance of a uniform spread over it.
        let quantum = bin * bin / 12.0;
        let max_prior = self.p.aoa_max_prior_std_rad.powi(2);
        let best = self.best_index();
        for (i, h) in self.hyps.iter_mut().enumerate() {
            let Some((predicted, jac, ph, prior)) = angle_prior(h, anchor) else {
                continue;
            };
            let grid = prior + quantum;
            // The angle's prior and posterior on the bins, as offsets from the predicted
            // angle: their weights' sums and first and second moments.
            let (mut g0, mut g1, mut g2) = (0.0, 0.0, 0.0);
            let (mut w0, mut w1, mut w2) = (0.0, 0.0, 0.0);
            for (b, l) in lik.iter().enumerate() {
                let d = wrap_pi(bin_centre(b, nb) - predicted);
                let g = (-0.5 * d * d / grid).exp();
                g0 += g;
                g1 += g * d;
                g2 += g * d * d;
                w0 += g * l;
                w1 += g * l * d;
                w2 += g * l * d * d;
            }
            if !(g0 > 0.0 && w0 > 0.0) {
                continue;
            }
            // The prior's expectation of the likelihood.
            h.log_w += (w0 / g0).ln();
            let (m0, v0) = (g1 / g0, g2 / g0 - (g1 / g0).powi(2));
            let mean = w1 / w0;
            let var = (w2 / w0 - mean * mean).max(quantum);
            if grid > max_prior || var >= v0 * (1.0 - 1e-9) {
                continue;
            }
            // The Gaussian measurement z ~ N(angle, r) whose update of the prior N(m0, v0)
            // gives the posterior N(mean, var): 1/var = 1/v0 + 1/r, mean = m0 + v0/(v0 + r)·(z − m0).
            let r_var = v0 * var / (v0 - var);
            let nu = m0 + (mean - m0) * (v0 + r_var) / v0;
            let k = ph / (prior + r_var);
            h.x += k * nu;
            h.x[TH] = wrap_pi(h.x[TH]);
            let ikh = Cov::identity() - k * jac;
            h.p = ikh * h.p * ikh.transpose() + k * k.transpose() * r_var;
            if Some(i) == best {
                self.counts.aoa += 1;
            }
        }
        self.settle();
    }

    fn best_index(&self) -> Option<usize> {
        self.hyps
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.log_w.total_cmp(&b.1.log_w))
            .map(|(i, _)| i)
    }

    /// Normalise the weights, prune, drop twins, and start again when the best hypothesis has
    /// lost its ranges.
    fn settle(&mut self) {
        let top = self
            .hyps
            .iter()
            .map(|h| h.log_w)
            .fold(f64::NEG_INFINITY, f64::max);
        let floor = self.p.prune_below.max(f64::MIN_POSITIVE).ln();
        if top.is_finite() {
            for h in &mut self.hyps {
                h.log_w -= top;
            }
        }
        self.hyps.retain(|h| {
            h.log_w >= floor && h.log_w.is_finite() && h.x.iter().all(|v| v.is_finite())
        });
        self.hyps.sort_by(|a, b| b.log_w.total_cmp(&a.log_w));
        let mut kept: Vec<Hypothesis> = Vec::with_capacity(self.hyps.len());
        for h in self.hyps.drain(..) {
            let twin = kept.iter().any(|k| {
                wrap_pi(k.x[TH] - h.x[TH]).abs() < self.p.merge_heading_rad
                    && (k.x[PX] - h.x[PX]).hypot(k.x[PY] - h.x[PY]) < self.p.merge_pos_m
            });
            if !twin {
                kept.push(h);
            }
        }
        self.hyps = kept;
        if self.best().is_none_or(|h| h.gated > self.p.lost_share) {
            self.restart();
        }
    }
}

/// One process step of `dt` with the IMU sample `imu` held (or none).
/// The levelling error's prior variance `var` on both axes of covariance `p`.
fn level_err_prior(p: &mut Cov, var: f64) {
    p[(LX, LX)] = var;
    p[(LY, LY)] = var;
}

fn propagate(
    h: &mut Hypothesis,
    imu: Option<&ImuStep>,
    dt: f64,
    p: &ImuFilterParams,
    sample_dt: f64,
    levelling: bool,
) {
    let x = &mut h.x;
    let mut f = Cov::identity();
    f[(PX, VX)] = dt;
    f[(PY, VY)] = dt;
    let mut q = Cov::zeros();
    let white_acc = |q: &mut Cov, density2: f64, axes: &[(usize, usize)]| {
        // Continuous white acceleration of `density2` (m²/s³) on each (position, velocity).
        for &(pi, vi) in axes {
            q[(pi, pi)] += density2 * dt.powi(3) / 3.0;
            q[(pi, vi)] += density2 * dt.powi(2) / 2.0;
            q[(vi, pi)] += density2 * dt.powi(2) / 2.0;
            q[(vi, vi)] += density2 * dt;
        }
    };
    match imu {
        Some(s) => {
            let (sn, cs) = x[TH].sin_cos();
            let (bx, by) = (s.acc[0] - x[BAX], s.acc[1] - x[BAY]);
            // The levelling's error adds (x[LX], x[LY]) in the room's frame.
            let aw = [cs * bx - sn * by - x[LX], sn * bx + cs * by - x[LY]];
            let half = 0.5 * dt * dt;
            x[PX] += x[VX] * dt + half * aw[0];
            x[PY] += x[VY] * dt + half * aw[1];
            x[VX] += aw[0] * dt;
            x[VY] += aw[1] * dt;
            x[TH] = wrap_pi(x[TH] + (s.gyr - x[BG]) * dt);
            // ∂aw/∂θ = (−R(θ)b)_y, (R(θ)b)_x; ∂aw/∂b_a = −R(θ); ∂aw/∂l = −I.
            let d_th = [-(sn * bx + cs * by), cs * bx - sn * by];
            let rot = [[cs, -sn], [sn, cs]];
            for (axis, (pi, vi)) in [(PX, VX), (PY, VY)].into_iter().enumerate() {
                f[(pi, TH)] = half * d_th[axis];
                f[(vi, TH)] = dt * d_th[axis];
                f[(pi, BAX)] = -half * rot[axis][0];
                f[(pi, BAY)] = -half * rot[axis][1];
                f[(vi, BAX)] = -dt * rot[axis][0];
                f[(vi, BAY)] = -dt * rot[axis][1];
            }
            f[(PX, LX)] = -half;
            f[(PY, LY)] = -half;
            f[(VX, LX)] = -dt;
            f[(VY, LY)] = -dt;
            f[(TH, BG)] = -dt;
            // The sensor's white noise: its per-sample variance over a sample period.
            let acc2 = p.imu.acc_std.powi(2) * sample_dt + p.unmodelled_acc.powi(2);
            white_acc(&mut q, acc2, &[(PX, VX), (PY, VY)]);
            q[(TH, TH)] += (p.imu.gyr_std.powi(2) * sample_dt + p.unmodelled_turn.powi(2)) * dt;
        }
        None => {
            x[PX] += x[VX] * dt;
            x[PY] += x[VY] * dt;
            white_acc(&mut q, p.no_imu_acc.powi(2), &[(PX, VX), (PY, VY)]);
            q[(TH, TH)] += p.no_imu_turn.powi(2) * dt;
        }
    }
    if let Some(hp) = p.height {
        // z̈ = f_up − g − b_up with a vertical reading; the vertical velocity held without.
        f[(PZ, VZ)] = dt;
        match imu.and_then(|s| s.up) {
            Some(up) => {
                let az = up - crate::imu_level::GRAVITY_M_S2 - x[BUP];
                x[PZ] += x[VZ] * dt + 0.5 * dt * dt * az;
                x[VZ] += az * dt;
                f[(PZ, BUP)] = -0.5 * dt * dt;
                f[(VZ, BUP)] = -dt;
                let acc2 = p.imu.acc_std.powi(2) * sample_dt + hp.unmodelled_acc.powi(2);
                white_acc(&mut q, acc2, &[(PZ, VZ)]);
            }
            None => {
                x[PZ] += x[VZ] * dt;
                white_acc(&mut q, hp.no_up_acc.powi(2), &[(PZ, VZ)]);
            }
        }
        q[(BUP, BUP)] += p.imu.acc_bias_walk.powi(2) * dt;
    }
    q[(BAX, BAX)] += p.imu.acc_bias_walk.powi(2) * dt;
    q[(BAY, BAY)] += p.imu.acc_bias_walk.powi(2) * dt;
    q[(BG, BG)] += p.imu.gyr_bias_walk.powi(2) * dt;
    if levelling {
        q[(LX, LX)] += p.level_err_walk.powi(2) * dt;
        q[(LY, LY)] += p.level_err_walk.powi(2) * dt;
    }
    h.p = f * h.p * f.transpose() + q;
}

/// Least-squares position (at `t_ref`) and velocity from `ranges` (Gauss–Newton from the
/// anchors' centroid); the variances of (p_x, p_y, v_x, v_y) from the residuals.
fn fit_start(
    ranges: &[Pending],
    anchors: &[[f64; 2]],
    t_ref: f64,
) -> Option<([f64; 2], [f64; 2], [f64; 4])> {
    #[allow(clippy::cast_precision_loss)]
    let n_a = anchors.len() as f64;
    let mut z = SVector::<f64, 4>::new(
        anchors.iter().map(|a| a[0]).sum::<f64>() / n_a,
        anchors.iter().map(|a| a[1]).sum::<f64>() / n_a,
        0.0,
        0.0,
    );
    let residuals =
        |z: &SVector<f64, 4>, jtj: &mut SMatrix<f64, 4, 4>, jtr: &mut SVector<f64, 4>| {
            *jtj = SMatrix::zeros();
            *jtr = SVector::zeros();
            let mut ss = 0.0;
            for r in ranges {
                let dt = r.t - t_ref;
                let (px, py) = (z[0] + z[2] * dt, z[1] + z[3] * dt);
                let (dx, dy) = (px - r.anchor[0], py - r.anchor[1]);
                let d = dx.hypot(dy).hypot(r.height_m).max(1e-6);
                let e = d - r.range_m;
                let j = SVector::<f64, 4>::new(dx / d, dy / d, dx / d * dt, dy / d * dt);
                *jtj += j * j.transpose();
                *jtr += j * e;
                ss += e * e;
            }
            ss
        };
    let (mut jtj, mut jtr) = (SMatrix::zeros(), SVector::zeros());
    for _ in 0..30 {
        residuals(&z, &mut jtj, &mut jtr);
        // A little damping: a velocity over half a second is poorly determined.
        let mut a = jtj;
        for i in 0..4 {
            a[(i, i)] += 1e-6 + if i >= 2 { 1e-3 } else { 0.0 };
        }
        let step = a.cholesky()?.solve(&jtr);
        z -= step;
        if step.norm() < 1e-7 {
            break;
        }
    }
    let ss = residuals(&z, &mut jtj, &mut jtr);
    #[allow(clippy::cast_precision_loss)]
    let dof = (ranges.len() as f64 - 4.0).max(1.0);
    let cov = (jtj + SMatrix::<f64, 4, 4>::identity() * 1e-3).try_inverse()? * (ss / dof);
    if !z.iter().all(|v| v.is_finite()) {
        return None;
    }
    Some((
        [z[0], z[1]],
        [z[2], z[3]],
        [cov[(0, 0)], cov[(1, 1)], cov[(2, 2)], cov[(3, 3)]],
    ))
}

/// How [`track_capture`] runs the filter.
#[derive(Debug, Clone, Copy)]
pub struct ImuTrackSetup<'a> {
    /// The filter.
    pub filter: ImuFilterParams,
    /// With a range model: the ranges of the tags it knows weigh by its mean and std.
    pub range_model: Option<&'a crate::range_model::RangeModel>,
    /// Standard deviation of every range without a model, m.
    pub range_std_m: f64,
    /// Height of the tag's antenna above the floor, m.
    pub tag_height_m: f64,
    /// With an AOA network: the distribution of every CIR window the tag received.
    pub net: Option<&'a crate::aoa::model::AoaNet>,
}

impl<'a> ImuTrackSetup<'a> {
    /// `filter` without a range model or a network, ranges of [`TagsParams`]' default std
    /// (0.1 m), the tag's antenna `tag_height_m` above the floor.
    ///
    /// [`TagsParams`]: crate::tags::TagsParams
    pub fn new(filter: ImuFilterParams, tag_height_m: f64) -> Self {
        Self {
            filter,
            range_model: None,
            range_std_m: crate::tags::TagsParams::default().range_std_m,
            tag_height_m,
            net: None,
        }
    }
}

/// Run the filter over `capture` for `tag`: its IMU samples (all three axes, levelled as
/// [`ImuInput::Raw`] says), its ranges to the anchors the capture's header surveys and, with a
/// network, the AOA distributions of the CIRs it received from them. `estimate`
/// sees the estimate after every input once the filter has started. The filter, for its
/// counters.
pub fn track_capture(
    capture: &cirrus_protocol::capture::Capture,
    tag: cirrus_protocol::DeviceId,
    setup: &ImuTrackSetup<'_>,
    mut estimate: impl FnMut(&TagEstimate),
) -> Result<ImuTagFilter, crate::aoa::data::DataError> {
    use crate::aoa::data::DataError;
    use crate::range_model::PairModel;
    use cirrus_protocol::capture::Record;

    let surveyed = crate::aoa::data::surveyed(capture);
    let mut f = ImuTagFilter::new(setup.filter);
    let model = setup.range_model.filter(|m| m.knows_tag(tag));
    let mut dists = crate::aoa::fused::CirDists::new(capture, tag, setup.net)?;
    let mut pairs = std::collections::BTreeMap::new();
    for r in &capture.records {
        let e = match r {
            Record::Imu(i) if i.device == tag => f.update(ImuInput::Raw(RawImu::from(i))),
            Record::Range(g) if g.a == tag || g.b == tag => {
                let other = if g.a == tag { g.b } else { g.a };
                let q = *surveyed.get(&other).ok_or(DataError::NoPosition(other))?;
                let pair = pairs.entry(other).or_insert_with(|| {
                    model.and_then(|m| PairModel::new(m, tag, other, q, setup.tag_height_m))
                });
                f.update(ImuInput::Range {
                    t: g.t,
                    anchor: [q[0], q[1]],
                    range_m: g.range_m,
                    std_m: setup.range_std_m,
                    height_m: q[2] - setup.tag_height_m,
                    model: pair.as_ref().map(|p| p as &dyn RangeExpectation),
                })
            }
            Record::Cir(c) if c.rx == tag => {
                let Some(d) = dists.next(c) else { continue };
                let q = *surveyed.get(&c.tx).ok_or(DataError::NoPosition(c.tx))?;
                f.update(ImuInput::Aoa {
                    t: c.t,
                    anchor: [q[0], q[1]],
                    dist: &d,
                })
            }
            _ => continue,
        };
        if let Some(e) = e {
            estimate(&e);
        }
    }
    Ok(f)
}

/// The angle at which hypothesis `h` sees `anchor` in its frame, the angle's Jacobian in the
/// state, P·Jᵀ and its prior variance J·P·Jᵀ; `None` at the anchor (or from a non-finite
/// state), where the angle is not defined.
fn angle_prior(h: &Hypothesis, anchor: [f64; 2]) -> Option<(f64, Row, State, f64)> {
    let (dx, dy) = (anchor[0] - h.x[PX], anchor[1] - h.x[PY]);
    let r2 = dx * dx + dy * dy;
    if !(r2 > 1e-4 && r2.is_finite()) {
        return None;
    }
    let mut jac = Row::zeros();
    jac[PX] = dy / r2;
    jac[PY] = -dx / r2;
    jac[TH] = -1.0;
    let ph = h.p * jac.transpose();
    let prior = (jac * ph)[(0, 0)];
    (prior.is_finite() && prior > 0.0).then(|| (dy.atan2(dx) - h.x[TH], jac, ph, prior))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    use rand_pcg::Pcg64Mcg;

    const ANCHORS: [[f64; 2]; 5] = [[0.2, 0.2], [4.0, 0.2], [4.0, 4.1], [0.2, 4.1], [2.1, 4.1]];
    /// Anchors' antennas above the tag's, m.
    const HEIGHT: f64 = -0.1;
    const BIAS: [f64; 3] = [0.08, -0.05, 0.012];

    /// A figure of eight about the room's centre (1.4 m × 1.0 m, 0.6–1.0 m/s), the tag
    /// swaying ±0.3 rad about the walking direction, `phase` rad along: position, velocity,
    /// acceleration, heading, heading rate at `t`; from `turn_t` on the whole walk is turned
    /// by π about the centre (the IMU reads the same, the ranges do not: another tag's).
    struct Walk {
        phase: f64,
        turn_t: f64,
    }

    impl Walk {
        fn new(phase: f64) -> Self {
            Self {
                phase,
                turn_t: f64::INFINITY,
            }
        }

        #[allow(clippy::type_complexity)]
        fn at(&self, t: f64) -> ([f64; 2], [f64; 2], [f64; 2], f64, f64) {
            let w = 0.4;
            let a = self.phase + w * t;
            let k = if t >= self.turn_t { -1.0 } else { 1.0 };
            let pos = [2.1 + k * 1.4 * a.sin(), 2.15 + k * 1.0 * (2.0 * a).sin()];
            let vel = [k * 1.4 * w * a.cos(), k * 2.0 * w * (2.0 * a).cos()];
            let acc = [
                -k * 1.4 * w * w * a.sin(),
                -k * 4.0 * w * w * (2.0 * a).sin(),
            ];
            // Turned by π with the velocity.
            let th = vel[1].atan2(vel[0]) + 0.3 * (0.9 * t).sin();
            let dth = (vel[0] * acc[1] - vel[1] * acc[0]) / (vel[0].powi(2) + vel[1].powi(2))
                + 0.27 * (0.9 * t).cos();
            (pos, vel, acc, th, dth)
        }
    }

    /// A pose-dependent bias of the kind the range model learns: 0.1·cos α, α the anchor's
    /// direction in the tag's frame.
    fn bias(pose: [f64; 3], anchor: [f64; 2]) -> f64 {
        0.1 * ((anchor[1] - pose[1]).atan2(anchor[0] - pose[0]) - pose[2]).cos()
    }

    #[derive(Debug)]
    struct Exact {
        anchor: [f64; 2],
    }

    impl RangeExpectation for Exact {
        fn expect(&self, pose: [f64; 3], raised_m: f64) -> (f64, f64) {
            let r = (pose[0] - self.anchor[0])
                .hypot(pose[1] - self.anchor[1])
                .hypot(HEIGHT - raised_m);
            (r + bias(pose, self.anchor), 0.03)
        }
    }

    struct Run {
        /// Position and heading RMSE after 10 s, m and rad.
        rmse: (f64, f64),
        filter: ImuTagFilter,
    }

    /// `seconds` of `walk`: a 200 Hz IMU with `BIAS` and noise (0.05 m/s², 0.005 rad/s), 100
    /// ranges a second in turn to the five anchors with 3 cm noise and `biased` by `bias`;
    /// the filter told of that bias with `model`. `extra` is fed at its time.
    fn run(
        walk: &Walk,
        seconds: f64,
        biased: bool,
        model: bool,
        extra: Option<(f64, [f64; 2], f64)>,
        p: ImuFilterParams,
    ) -> Run {
        run_tilted(walk, seconds, biased, model, extra, p, None, None)
    }

    /// [`run`], the IMU's three axes fed raw with the tag rolling by up to `tilt` rad (period
    /// 4.3 s) and pitching by 0.8 of it (6.1 s), the gyroscope's x and y biased by 0.002 and
    /// −0.001 rad/s; with `aoa_off`, each range followed by an AOA distribution of 5° std
    /// centred that far (per anchor) from the angle the tag sees the anchor at.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // sample counts
    #[allow(clippy::too_many_arguments)] // a test helper's knobs
    fn run_tilted(
        walk: &Walk,
        seconds: f64,
        biased: bool,
        model: bool,
        extra: Option<(f64, [f64; 2], f64)>,
        p: ImuFilterParams,
        tilt: Option<f64>,
        aoa_off: Option<[f64; 5]>,
    ) -> Run {
        let mut rng = Pcg64Mcg::seed_from_u64(7);
        let mut n = || -> f64 { StandardNormal.sample(&mut rng) };
        let mut f = ImuTagFilter::new(p);
        let exact: Vec<Exact> = ANCHORS.iter().map(|&anchor| Exact { anchor }).collect();
        let (mut se_p, mut se_h, mut k) = (0.0, 0.0, 0usize);
        let mut extra = extra;
        for i in 0..(seconds * 200.0) as usize {
            let t = i as f64 / 200.0;
            let (pos, _, acc, th, dth) = walk.at(t);
            let (s, c) = th.sin_cos();
            match tilt {
                None => {
                    let imu = ImuStep {
                        t,
                        acc: [
                            c * acc[0] + s * acc[1] + BIAS[0] + 0.05 * n(),
                            -s * acc[0] + c * acc[1] + BIAS[1] + 0.05 * n(),
                        ],
                        gyr: dth + BIAS[2] + 0.005 * n(),
                        up: None,
                    };
                    f.update(ImuInput::Imu(imu));
                }
                Some(tilt) => {
                    use std::f64::consts::TAU;
                    let (wr, wp) = (TAU / 4.3, TAU / 6.1);
                    let (roll, droll) = (tilt * (wr * t).sin(), tilt * wr * (wr * t).cos());
                    let (pitch, dpitch) = (
                        0.8 * tilt * (wp * t + 1.0).sin(),
                        0.8 * tilt * wp * (wp * t + 1.0).cos(),
                    );
                    // R = R_z(θ)·R_y(pitch)·R_x(roll); the IMU reads Rᵀ·(p̈ + g) and the
                    // Z-Y-X angles' body rates.
                    let (sp, cp) = pitch.sin_cos();
                    let (sr, cr) = roll.sin_cos();
                    let r = cirrus_protocol::capture::attitude_matrix([roll, pitch, th]);
                    let fw = [acc[0], acc[1], crate::imu_level::GRAVITY_M_S2];
                    let bias = [BIAS[0], BIAS[1], 0.0];
                    let acc = [0, 1, 2].map(|j| {
                        r[0][j] * fw[0] + r[1][j] * fw[1] + r[2][j] * fw[2] + bias[j] + 0.05 * n()
                    });
                    let rates = [
                        droll - dth * sp + 0.002,
                        dpitch * cr + dth * sr * cp - 0.001,
                        -dpitch * sr + dth * cr * cp + BIAS[2],
                    ];
                    let gyr = rates.map(|w| w + 0.005 * n());
                    f.update(ImuInput::Raw(RawImu { t, acc, gyr }));
                }
            }
            if i % 2 == 1 {
                let a = (i / 2) % ANCHORS.len();
                let anchor = ANCHORS[a];
                let mut r =
                    (pos[0] - anchor[0]).hypot(pos[1] - anchor[1]).hypot(HEIGHT) + 0.03 * n();
                if biased {
                    r += bias([pos[0], pos[1], th], anchor);
                }
                let e = f.update(ImuInput::Range {
                    t,
                    anchor,
                    range_m: r,
                    std_m: 0.1,
                    height_m: HEIGHT,
                    model: model.then_some(&exact[a] as &dyn RangeExpectation),
                });
                if let Some(off) = aoa_off {
                    let angle = (anchor[1] - pos[1]).atan2(anchor[0] - pos[0]) - th;
                    let dist = gaussian_dist(angle + off[a], 5f64.to_radians());
                    f.update(ImuInput::Aoa {
                        t,
                        anchor,
                        dist: &dist,
                    });
                }
                if let (Some(e), true) = (e, t >= 10.0) {
                    se_p += (e.x - pos[0]).powi(2) + (e.y - pos[1]).powi(2);
                    se_h += wrap_pi(e.heading - th).powi(2);
                    k += 1;
                }
            }
            if let Some((te, anchor, r)) = extra.filter(|x| x.0 <= t) {
                f.update(ImuInput::Range {
                    t: te,
                    anchor,
                    range_m: r,
                    std_m: 0.1,
                    height_m: HEIGHT,
                    model: None,
                });
                extra = None;
            }
        }
        let k = k.max(1) as f64;
        Run {
            rmse: ((se_p / k).sqrt(), (se_h / k).sqrt()),
            filter: f,
        }
    }

    #[test]
    fn follows_a_walk_and_finds_its_heading_and_the_imus_biases() {
        // Start headings in different sectors of the hypotheses, one near a sector's edge.
        for phase in [0.1, 2.0, -2.6, std::f64::consts::FRAC_PI_6 - 0.01] {
            let r = run(
                &Walk::new(phase),
                30.0,
                false,
                false,
                None,
                ImuFilterParams::default(),
            );
            let (pos, th) = r.rmse;
            // About the ranges' noise over five anchors (3 cm / √5 per fix, smoothed).
            assert!(pos < 0.03, "phase {phase}: position RMSE {pos} m");
            assert!(
                th < 3f64.to_radians(),
                "phase {phase}: heading RMSE {}°",
                th.to_degrees()
            );
            let b = r.filter.biases().expect("started");
            // The accelerometer's biases to 0.01 m/s²; the gyroscope's, which only the slow
            // drift of the heading shows, to 0.003 rad/s (a quarter of it).
            assert!(
                (b[0] - BIAS[0]).abs() < 0.01 && (b[1] - BIAS[1]).abs() < 0.01,
                "{b:?}"
            );
            assert!((b[2] - BIAS[2]).abs() < 0.003, "{b:?}");
            assert_eq!(r.filter.counts.starts, 1);
            // The wrong sectors have fallen away (a twin of a better one dropped).
            assert!(r.filter.hypotheses() <= 2, "{}", r.filter.hypotheses());
            let v = r.filter.velocity().expect("started");
            let (_, truth, ..) = Walk::new(phase).at(30.0 - 0.005);
            assert!(
                (v[0] - truth[0]).hypot(v[1] - truth[1]) < 0.05,
                "{v:?} vs {truth:?}"
            );
        }
    }

    #[test]
    fn a_tilting_imu_is_levelled_and_tracked_as_well_as_a_level_one() {
        // Rolled by up to 0.25 rad and pitched by up to 0.2: up to 2.4 m/s² of gravity on the
        // accelerometer's x and y, which read as level would swamp the walk's accelerations.
        let walk = Walk::new(0.1);
        let p = ImuFilterParams::default();
        let level = run(&walk, 40.0, false, false, None, p).rmse;
        let tilted = run_tilted(&walk, 40.0, false, false, None, p, Some(0.25), None).rmse;
        let unlevelled = ImuFilterParams {
            imu: ImuParams {
                level: None,
                ..p.imu
            },
            ..p
        };
        let misread = run_tilted(
            &walk,
            40.0,
            false,
            false,
            None,
            unlevelled,
            Some(0.25),
            None,
        )
        .rmse;
        // Raw samples of a level IMU are read as level: levelling would only add its errors.
        let raw_level = run_tilted(&walk, 40.0, false, false, None, p, Some(0.0), None);
        assert!(!raw_level.filter.levelling());
        let (pos, th) = raw_level.rmse;
        assert!(pos < 0.03 && th < 3f64.to_radians(), "{pos} m / {th} rad");
        assert!(
            run_tilted(&walk, 5.0, false, false, None, p, Some(0.25), None)
                .filter
                .levelling()
        );
        assert!(
            tilted.0 < 0.03 && tilted.1 < 3f64.to_radians(),
            "tilted: {} m / {}° (level {} m / {}°)",
            tilted.0,
            tilted.1.to_degrees(),
            level.0,
            level.1.to_degrees()
        );
        assert!(
            misread.1 > 10f64.to_radians(),
            "read as level: {} m / {}°",
            misread.0,
            misread.1.to_degrees()
        );
    }

    /// The tag's height above 1.0 m, and its vertical acceleration, at `t`: ±0.3 m, period
    /// 5.7 s (a phone raised and lowered as it is carried).
    fn rising(t: f64) -> (f64, f64) {
        let w = TAU / 5.7;
        (0.3 * (w * t).sin(), -0.3 * w * w * (w * t).sin())
    }

    /// The vertical reading's bias, m/s².
    const UP_BIAS: f64 = 0.06;

    /// The anchors' antennas above the rising tag's mean height, m.
    const RISING_ANCHORS: [f64; 5] = [-0.7, 1.2, -0.7, 1.2, 1.2];

    /// [`Exact`] for an anchor `height` above the tag's mean height: the slant range from the
    /// raised antenna, plus [`bias`].
    #[derive(Debug)]
    struct ExactRaised {
        anchor: [f64; 2],
        height: f64,
    }

    impl RangeExpectation for ExactRaised {
        fn expect(&self, pose: [f64; 3], raised_m: f64) -> (f64, f64) {
            let r = (pose[0] - self.anchor[0])
                .hypot(pose[1] - self.anchor[1])
                .hypot(self.height - raised_m);
            (r + bias(pose, self.anchor), 0.03)
        }
    }

    /// 30 s of the walk of [`run`] (level IMU) with the tag [`rising`], the anchors' antennas
    /// alternately 0.7 m below and 1.2 m above its mean height (0.3 and 2.2 m over a floor);
    /// the IMU's vertical specific force given (`UP_BIAS`, 0.05 m/s² noise) when `with_up`;
    /// with `model`, the ranges biased by [`bias`] and the filter told of it by
    /// [`ExactRaised`]. Position and height RMSE after 10 s, and the filter.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // sample counts
    fn run_rising(p: ImuFilterParams, with_up: bool, model: bool) -> (f64, f64, ImuTagFilter) {
        let mut rng = Pcg64Mcg::seed_from_u64(11);
        let mut n = || -> f64 { StandardNormal.sample(&mut rng) };
        let walk = Walk::new(0.7);
        let heights = RISING_ANCHORS;
        let exact: Vec<ExactRaised> = ANCHORS
            .iter()
            .zip(heights)
            .map(|(&anchor, height)| ExactRaised { anchor, height })
            .collect();
        let mut f = ImuTagFilter::new(p);
        let (mut se_p, mut se_z, mut k) = (0.0, 0.0, 0usize);
        for i in 0..6000 {
            let t = f64::from(i) / 200.0;
            let (pos, _, acc, th, dth) = walk.at(t);
            let (z, az) = rising(t);
            let (s, c) = th.sin_cos();
            f.update(ImuInput::Imu(ImuStep {
                t,
                acc: [
                    c * acc[0] + s * acc[1] + BIAS[0] + 0.05 * n(),
                    -s * acc[0] + c * acc[1] + BIAS[1] + 0.05 * n(),
                ],
                gyr: dth + BIAS[2] + 0.005 * n(),
                up: with_up.then(|| az + crate::imu_level::GRAVITY_M_S2 + UP_BIAS + 0.05 * n()),
            }));
            if i % 2 == 1 {
                let a = (i / 2) as usize % ANCHORS.len();
                let anchor = ANCHORS[a];
                let mut r = (pos[0] - anchor[0])
                    .hypot(pos[1] - anchor[1])
                    .hypot(heights[a] - z)
                    + 0.03 * n();
                if model {
                    r += bias([pos[0], pos[1], th], anchor);
                }
                let e = f.update(ImuInput::Range {
                    t,
                    anchor,
                    range_m: r,
                    std_m: 0.1,
                    height_m: heights[a],
                    model: model.then_some(&exact[a] as &dyn RangeExpectation),
                });
                if let (Some(e), true) = (e, t >= 10.0) {
                    se_p += (e.x - pos[0]).powi(2) + (e.y - pos[1]).powi(2);
                    let raised = f.raised().map_or(0.0, |r| r.0);
                    se_z += (raised - z).powi(2);
                    k += 1;
                }
            }
        }
        let k = k.max(1) as f64;
        ((se_p / k).sqrt(), (se_z / k).sqrt(), f)
    }

    #[test]
    fn a_tag_raised_and_lowered_is_tracked_with_its_height() {
        let held = ImuFilterParams::default();
        let estimated = ImuFilterParams {
            height: Some(ImuHeightParams::default()),
            ..held
        };
        let (pos_held, _, f) = run_rising(held, true, false);
        assert!(f.raised().is_none());
        let (pos, z, f) = run_rising(estimated, true, false);
        let (pos_ranges, z_ranges, _) = run_rising(estimated, false, false);
        // Held at its mean, a range's error of up to 0.3·|Δz|/r pulls the position off.
        // Estimated, the height is found to a few cm and the position is as good as with a
        // tag at a constant height (3 cm of range noise over five anchors; measured 1.2 cm
        // against 6.9 cm held, height 1.1 cm).
        assert!(z < 0.02, "height RMSE {z} m");
        assert!(
            pos < 0.02 && pos < 0.3 * pos_held,
            "{pos} m, held {pos_held} m"
        );
        let (raised, std) = f.raised().expect("started");
        let truth = rising(29.995).0;
        assert!(
            (raised - truth).abs() < 3.0 * std + 0.01,
            "{raised} ± {std} vs {truth}"
        );
        assert!((f.best().unwrap().x[BUP] - UP_BIAS).abs() < 0.02);
        // Without the vertical reading the ranges alone follow the height, less well
        // (measured 2.2 cm).
        assert!(z_ranges < 0.04 && z_ranges > z, "{z_ranges} m");
        assert!(pos_ranges < 0.5 * pos_held, "{pos_ranges} m");
    }

    #[test]
    fn a_range_model_takes_the_estimated_height() {
        // Ranges biased by ±0.1 m with the heading, the model that knows the bias and the
        // height (its Jacobian in the height by central differences): nearly as good as the
        // unbiased ranges without a model (measured 1.4 cm and height 1.3 cm, against 1.2
        // and 1.1 cm; with the height's Jacobian of the wrong sign, 0.21 m and 0.46 m).
        let p = ImuFilterParams {
            height: Some(ImuHeightParams::default()),
            ..ImuFilterParams::default()
        };
        let (pos, z, _) = run_rising(p, true, true);
        assert!(pos < 0.02 && z < 0.02, "{pos} m, height {z} m");
    }

    #[test]
    fn a_range_model_removes_a_pose_dependent_bias() {
        let walk = Walk::new(0.4);
        let p = ImuFilterParams::default();
        let plain = run(&walk, 30.0, true, false, None, p);
        let with = run(&walk, 30.0, true, true, None, p);
        let unbiased = run(&walk, 30.0, false, false, None, p);
        // ±0.1 m of bias, depending on the heading, pulls the plain filter off; the model
        // that knows it brings the error back to the unbiased ranges' (3 cm noise).
        assert!(
            plain.rmse.0 > 1.5 * unbiased.rmse.0,
            "{} vs {}",
            plain.rmse.0,
            unbiased.rmse.0
        );
        assert!(
            with.rmse.0 < 0.7 * plain.rmse.0,
            "{} vs {}",
            with.rmse.0,
            plain.rmse.0
        );
        assert!(
            with.rmse.0 < 1.3 * unbiased.rmse.0 + 0.003,
            "{} vs {}",
            with.rmse.0,
            unbiased.rmse.0
        );
    }

    #[test]
    fn a_range_beyond_the_gate_is_not_applied() {
        let walk = Walk::new(0.4);
        let p = ImuFilterParams::default();
        let before = run(&walk, 12.0, false, false, None, p);
        // One range 1.5 m too long to the first anchor, at the run's last instant (11.995 s).
        let (pos, ..) = walk.at(11.995);
        let r = (pos[0] - ANCHORS[0][0])
            .hypot(pos[1] - ANCHORS[0][1])
            .hypot(HEIGHT)
            + 1.5;
        let after = run(&walk, 12.0, false, false, Some((11.995, ANCHORS[0], r)), p);
        let (a, b) = (
            before.filter.estimate().expect("started"),
            after.filter.estimate().expect("started"),
        );
        // Not applied at all: the same state as without it.
        assert_eq!((a.x, a.y, a.heading), (b.x, b.y, b.heading));
        assert_eq!(after.filter.counts.gated, before.filter.counts.gated + 1);
    }

    #[test]
    fn starts_again_when_the_ranges_no_longer_fit() {
        // From 15 s the ranges are those of the walk turned by π about the room's centre:
        // up to 2.4 m from where the IMU says the tag is. Most ranges fail the gate, the
        // filter gives up and starts again.
        let walk = Walk {
            turn_t: 15.0,
            ..Walk::new(0.4)
        };
        let r = run(&walk, 40.0, false, false, None, ImuFilterParams::default());
        assert_eq!(r.filter.counts.starts, 2);
        let e = r.filter.estimate().expect("started again");
        let (pos, _, _, th, _) = walk.at(e.t);
        assert!(
            (e.x - pos[0]).hypot(e.y - pos[1]) < 0.05,
            "{e:?} vs {pos:?}"
        );
        assert!(
            wrap_pi(e.heading - th).abs() < 5f64.to_radians(),
            "{e:?} vs {th}"
        );
    }

    #[test]
    fn waits_for_three_anchors_and_ignores_non_finite_input() {
        let mut f = ImuTagFilter::new(ImuFilterParams::default());
        for i in 0..200 {
            let t = f64::from(i) * 0.01;
            let anchor = ANCHORS[i as usize % 2];
            assert!(f
                .update(ImuInput::Range {
                    t,
                    anchor,
                    range_m: 2.0,
                    std_m: 0.1,
                    height_m: 0.0,
                    model: None,
                })
                .is_none());
        }
        let mut f = ImuTagFilter::new(ImuFilterParams::default());
        let walk = Walk::new(0.0);
        for i in 0..150 {
            let t = f64::from(i) * 0.01;
            let anchor = ANCHORS[i as usize % 5];
            let (pos, ..) = walk.at(t);
            let r = (pos[0] - anchor[0]).hypot(pos[1] - anchor[1]);
            f.update(ImuInput::Range {
                t,
                anchor,
                range_m: r,
                std_m: 0.1,
                height_m: 0.0,
                model: None,
            });
        }
        let e = f.estimate().expect("started from five anchors");
        for bad in [
            ImuInput::Imu(ImuStep {
                t: 1.6,
                acc: [f64::NAN, 0.0],
                gyr: 0.0,
                up: None,
            }),
            ImuInput::Range {
                t: 1.6,
                anchor: ANCHORS[0],
                range_m: f64::INFINITY,
                std_m: 0.1,
                height_m: 0.0,
                model: None,
            },
            ImuInput::Range {
                t: f64::NAN,
                anchor: ANCHORS[0],
                range_m: 1.0,
                std_m: 0.1,
                height_m: 0.0,
                model: None,
            },
        ] {
            assert_eq!(f.update(bad), Some(e));
        }
        let mut nan = vec![1.0 / 256.0; 256];
        nan[3] = f32::NAN;
        let mut negative = vec![1.0 / 256.0; 256];
        negative[3] = -0.5;
        for dist in [&nan[..], &negative[..], &[]] {
            let bad = ImuInput::Aoa {
                t: 1.6,
                anchor: ANCHORS[1],
                dist,
            };
            assert_eq!(f.update(bad), Some(e));
        }
        let bad = ImuInput::Aoa {
            t: 1.6,
            anchor: [f64::NAN, 0.0],
            dist: &[1.0 / 256.0; 256],
        };
        assert_eq!(f.update(bad), Some(e));
    }

    /// Ranges from the five anchors to `walk` at 100 Hz over [t0, t1), no IMU.
    fn ranges(f: &mut ImuTagFilter, walk: &Walk, t0: f64, t1: f64) -> Option<TagEstimate> {
        let mut e = None;
        let mut i = 0usize;
        loop {
            #[allow(clippy::cast_precision_loss)]
            let t = t0 + i as f64 * 0.01;
            if t >= t1 {
                return e;
            }
            let anchor = ANCHORS[i % 5];
            let (pos, ..) = walk.at(t);
            e = f.update(ImuInput::Range {
                t,
                anchor,
                range_m: (pos[0] - anchor[0]).hypot(pos[1] - anchor[1]),
                std_m: 0.1,
                height_m: 0.0,
                model: None,
            });
            i += 1;
        }
    }

    #[test]
    fn starts_again_after_a_silence_or_a_clock_step() {
        let walk = Walk::new(0.3);
        let mut f = ImuTagFilter::new(ImuFilterParams::default());
        assert!(ranges(&mut f, &walk, 0.0, 3.0).is_some());
        assert_eq!(f.counts.starts, 1);
        // Ten seconds of silence: the state is too old to carry on from.
        assert!(ranges(&mut f, &walk, 13.0, 13.1).is_none());
        assert!(ranges(&mut f, &walk, 13.1, 14.0).is_some());
        assert_eq!(f.counts.starts, 2);
        // The clock goes back by 10 s (a restarted source).
        assert!(ranges(&mut f, &walk, 4.0, 4.1).is_none());
        let e = ranges(&mut f, &walk, 4.1, 5.0).expect("started again");
        assert_eq!(f.counts.starts, 3);
        let (pos, ..) = walk.at(e.t);
        assert!((e.x - pos[0]).hypot(e.y - pos[1]) < 0.2, "{e:?} vs {pos:?}");
    }

    #[derive(Debug)]
    struct Broken;

    impl RangeExpectation for Broken {
        fn expect(&self, _: [f64; 3], _: f64) -> (f64, f64) {
            (f64::NAN, 0.03)
        }
    }

    #[test]
    fn a_model_that_returns_nan_drops_its_hypotheses_and_the_filter_starts_again() {
        let walk = Walk::new(0.3);
        let p = ImuFilterParams {
            range_model_after_s: 0.0,
            range_model_max_heading_std_rad: f64::INFINITY,
            ..ImuFilterParams::default()
        };
        let mut f = ImuTagFilter::new(p);
        let e = ranges(&mut f, &walk, 0.0, 2.0).expect("started");
        assert!(f
            .update(ImuInput::Range {
                t: e.t + 0.01,
                anchor: ANCHORS[0],
                range_m: 2.0,
                std_m: 0.1,
                height_m: 0.0,
                model: Some(&Broken),
            })
            .is_none());
        assert!(ranges(&mut f, &walk, e.t + 0.02, e.t + 1.0).is_some());
        assert_eq!(f.counts.starts, 2);
    }

    /// A discretised von Mises–like Gaussian over 256 bins of [0, 2π): N(`mean`, `std`²)
    /// wrapped, normalised to sum 1.
    fn gaussian_dist(mean: f64, std: f64) -> Vec<f32> {
        let v: Vec<f64> = (0..256)
            .map(|b| {
                let d = wrap_pi(bin_centre(b, 256) - mean);
                (-0.5 * d * d / (std * std)).exp()
            })
            .collect();
        let sum: f64 = v.iter().sum();
        #[allow(clippy::cast_possible_truncation)] // probabilities
        v.iter().map(|x| (x / sum) as f32).collect()
    }

    /// A started filter of one hypothesis per heading in `headings`, at (1, 1), its position
    /// known to 0.1 mm and its heading to `th_std`; every AOA distribution at full weight and
    /// without a floor; no twins dropped.
    fn posed(headings: &[f64], th_std: f64) -> ImuTagFilter {
        let mut f = ImuTagFilter::new(ImuFilterParams {
            aoa_floor: 0.0,
            aoa_evidence_hz: None,
            merge_heading_rad: 0.0,
            ..ImuFilterParams::default()
        });
        f.hyps = headings
            .iter()
            .map(|&th| {
                let mut x = State::zeros();
                x[PX] = 1.0;
                x[PY] = 1.0;
                x[TH] = th;
                let mut p = Cov::identity() * 1e-8;
                p[(TH, TH)] = th_std * th_std;
                Hypothesis {
                    x,
                    p,
                    log_w: 0.0,
                    gated: 0.0,
                }
            })
            .collect();
        f.t = 0.0;
        f.started = 0.0;
        f
    }

    #[test]
    fn an_aoa_update_is_the_product_of_the_heading_prior_and_the_distribution() {
        // The tag at (1, 1) heading 0.3 rad, known to 10°; the anchor straight along +x, so
        // the predicted angle is −0.3 rad. A distribution N(−0.3 + 8°, (5°)²) says the
        // heading is 8° less, to 5°: the posterior of two Gaussians has mean 8°·100/125 =
        // 6.4° below 0.3 rad and variance 100·25/125 = 20 deg².
        let deg = 1f64.to_radians();
        let mut f = posed(&[0.3], 10.0 * deg);
        let dist = gaussian_dist(-0.3 + 8.0 * deg, 5.0 * deg);
        f.update(ImuInput::Aoa {
            t: 0.0,
            anchor: [3.0, 1.0],
            dist: &dist,
        });
        let h = &f.hyps[0];
        let mean = (h.x[TH] - 0.3) / deg;
        let std = h.p[(TH, TH)].sqrt() / deg;
        assert!((mean + 6.4).abs() < 0.1, "{mean}°");
        assert!((std - 20f64.sqrt()).abs() < 0.05 * 20f64.sqrt(), "{std}°");
        // The position, known to 0.1 mm, stays.
        assert!((h.x[PX] - 1.0).abs() < 1e-6 && (h.x[PY] - 1.0).abs() < 1e-6);
        assert_eq!(f.counts.aoa, 1);
    }

    #[test]
    fn an_aoa_update_weighs_each_heading_by_the_distributions_expectation() {
        // Two hypotheses 20° apart, the distribution 8° and 28° from their predicted angles:
        // the expectation of N(α; μ, σa²) under N(α; α̂, σ0²) is N(μ − α̂; 0, σ0² + σa²), so
        // their log weights part by (28² − 8²)/(2·125) = 2.88.
        let deg = 1f64.to_radians();
        let mut f = posed(&[0.3, 0.3 + 20.0 * deg], 10.0 * deg);
        let dist = gaussian_dist(-0.3 + 8.0 * deg, 5.0 * deg);
        f.update(ImuInput::Aoa {
            t: 0.0,
            anchor: [3.0, 1.0],
            dist: &dist,
        });
        assert_eq!(f.hyps.len(), 2);
        let gap = f.hyps[0].log_w - f.hyps[1].log_w;
        assert!((gap - 2.88).abs() < 0.02, "{gap}");
        assert!((f.hyps[0].x[TH] - 0.3).abs() < 10.0 * deg);
    }

    #[test]
    fn a_uniform_distribution_changes_nothing() {
        let mut f = posed(&[0.3, 1.3], 0.2);
        let before: Vec<(State, Cov, f64)> = f.hyps.iter().map(|h| (h.x, h.p, h.log_w)).collect();
        f.update(ImuInput::Aoa {
            t: 0.0,
            anchor: [3.0, 1.0],
            dist: &[1.0 / 256.0; 256],
        });
        let after: Vec<(State, Cov, f64)> = f.hyps.iter().map(|h| (h.x, h.p, h.log_w)).collect();
        assert_eq!(before, after);
        assert_eq!(f.counts.aoa, 0);
    }

    /// A tag standing still at (1.5, 2.5) heading `th` for `seconds`: a 200 Hz IMU reading
    /// its biases and noise, 100 ranges a second in turn to the five anchors (3 cm noise)
    /// and, with `aoa`, as many AOA distributions — N(true angle, (5°)²), one in five instead
    /// about a wrong angle — evidence metered as by default.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)] // sample counts
    fn standing(th: f64, seconds: f64, aoa: bool) -> ImuTagFilter {
        let mut rng = Pcg64Mcg::seed_from_u64(11);
        let mut f = ImuTagFilter::new(ImuFilterParams::default());
        let pos = [1.5, 2.5];
        for i in 0..(seconds * 200.0) as usize {
            let t = i as f64 / 200.0;
            let mut n = || -> f64 { StandardNormal.sample(&mut rng) };
            f.update(ImuInput::Imu(ImuStep {
                t,
                acc: [BIAS[0] + 0.05 * n(), BIAS[1] + 0.05 * n()],
                gyr: BIAS[2] + 0.005 * n(),
                up: None,
            }));
            if i % 2 == 1 {
                let anchor = ANCHORS[(i / 2) % 5];
                let r = (pos[0] - anchor[0]).hypot(pos[1] - anchor[1]).hypot(HEIGHT) + 0.03 * n();
                f.update(ImuInput::Range {
                    t,
                    anchor,
                    range_m: r,
                    std_m: 0.1,
                    height_m: HEIGHT,
                    model: None,
                });
                if aoa {
                    let angle = (anchor[1] - pos[1]).atan2(anchor[0] - pos[0]) - th;
                    let centre = if (i / 2) % 5 == 0 { angle + 2.0 } else { angle };
                    let dist = gaussian_dist(centre, 5f64.to_radians());
                    f.update(ImuInput::Aoa {
                        t,
                        anchor,
                        dist: &dist,
                    });
                }
            }
        }
        f
    }

    #[test]
    fn a_network_that_disagrees_with_the_ranges_and_the_imu_is_not_used() {
        // A network used where it was not trained puts its distributions away from the angle,
        // confidently and differently for each anchor (it mistakes the places). Walking, the
        // ranges and the IMU show the heading: the network's agreement with them falls below a
        // uniform distribution's, and its AOA stops moving the state. A network that is right
        // keeps helping.
        let walk = Walk::new(0.3);
        let p = ImuFilterParams::default();
        let aoa = |off: Option<[f64; 5]>, p: ImuFilterParams| {
            run_tilted(&walk, 40.0, false, false, None, p, None, off)
        };
        let mistaken = [2.1, -1.7, 0.9, 2.6, -2.4];
        let plain = aoa(None, p).rmse.1.to_degrees();
        let wrong = aoa(Some(mistaken), p);
        let right = aoa(Some([0.0; 5]), p);
        let ungated = aoa(
            Some(mistaken),
            ImuFilterParams {
                aoa_agreement: AgreementParams {
                    min: f64::NEG_INFINITY,
                    ..AgreementParams::default()
                },
                ..p
            },
        )
        .rmse
        .1
        .to_degrees();
        let agreement = |r: &Run| r.filter.aoa_agreement().expect("AOA seen");
        assert!(agreement(&wrong) < -0.5, "{}", agreement(&wrong));
        assert!(agreement(&right) > 1.0, "{}", agreement(&right));
        let (wrong, right) = (wrong.rmse.1.to_degrees(), right.rmse.1.to_degrees());
        assert!(wrong < plain + 0.5, "{wrong}° against {plain}° without AOA");
        assert!(ungated > plain + 5.0, "ungated {ungated}° against {plain}°");
        assert!(right <= plain, "{right}° against {plain}°");
    }

    #[test]
    fn the_aoa_finds_the_heading_of_a_tag_that_stands_still() {
        // Standing still, neither the ranges nor the IMU show the heading; the AOA does,
        // even with a fifth of its distributions confidently wrong.
        for th in [-2.0, 0.4, 2.9] {
            let without = standing(th, 10.0, false).estimate().expect("started");
            assert!(
                without.heading_std_rad > 30f64.to_radians(),
                "{}°",
                without.heading_std_rad.to_degrees()
            );
            let f = standing(th, 10.0, true);
            let e = f.estimate().expect("started");
            let err = wrap_pi(e.heading - th).abs().to_degrees();
            assert!(err < 3.0, "heading {th}: {err}° off");
            assert!(e.heading_std_rad < 3f64.to_radians(), "{e:?}");
            assert!((e.x - 1.5).hypot(e.y - 2.5) < 0.05, "{e:?}");
            assert_eq!(f.hypotheses(), 1);
        }
    }
}
