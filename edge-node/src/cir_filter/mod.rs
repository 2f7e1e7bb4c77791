//! The CIR target-path filter of thesis P5 §4: one pure state machine per channel
//! (transmitter → this receiver) that turns each CIR into a target-path delay.
//!
//! Per accepted CIR (Fig. 5.5): outlier rejection against the state before the update (§4.4),
//! the piecewise-linear mean (eq. 5.2–5.10, Appendix A), the current and background variance
//! metrics (eq. 5.11–5.12), background subtraction and leading-edge detection (eq. 5.13–5.14).
//!
//! Where the text leaves a choice open, this module reads it as follows (and an independent
//! implementation written from the text with the same reading agrees detection by detection,
//! `tests/tests/e2e/filter_agreement.rs`):
//! - Δτ_knots = Ts/m, Ts the radio's sample period; N_knots = round((τ_end − τ_start)/Δτ_knots) + 1;
//!   a sample is used when τ_start ≤ τ < τ_start + (N_knots − 1)·Δτ_knots, τ measured from the
//!   CIR's own first-path index.
//! - The measured value z_j is the magnitude of complex sample j.
//! - Innovations use the coefficients before the update.
//! - The first accepted CIR only initialises h (eq. 5.10). The first `warmup` accepted CIRs (that
//!   one included) use α̃B = `alpha_bg_warmup` and report no target; detection runs from the next.
//! - Eq. 5.14 counts the N_win + 1 segments l ..= l + N_win, truncated at the last segment; the
//!   delay reported is the knot time τ_start + l·Δτ_knots of the first qualifying segment
//!   (the `constant_fraction` extension times it between knots instead).
//! - Outlier rule 2 checks the used samples with τ < −`guard_ns`; rule 3 the largest used sample.
//!
//! No heap allocation happens per update: every buffer is sized from the parameters when the
//! filter is created.

mod params;

use cirrus_protocol::link::{Complex16, FpIndex};

pub use params::{
    Cfar, ConstantFraction, Extensions, MultiTarget, Params, ParamsError, RxpaccRelative,
    StillPerson, TRACKING_PROFILE,
};

/// What the filter needs to know about the radio.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Radio {
    /// Accumulator sample period Ts, ns (1.0016025641 for the DW1000).
    pub sample_period_ns: f64,
    /// Preamble length the radios are configured with, symbols.
    pub preamble_symbols: u32,
}

impl Radio {
    /// A DW1000 with `preamble_symbols` of preamble.
    pub fn dw1000(preamble_symbols: u32) -> Self {
        Self {
            sample_period_ns: cirrus_protocol::DW1000_SAMPLE_PERIOD_NS,
            preamble_symbols,
        }
    }
}

/// One CIR as the filter sees it.
#[derive(Debug, Clone, Copy)]
pub struct Cir<'a> {
    /// The chip's first-path index, accumulator samples.
    pub fp_index: FpIndex,
    /// Preamble symbols accumulated.
    pub rxpacc: u16,
    /// Accumulator index of `samples[0]`.
    pub first_index: u16,
    /// Consecutive accumulator samples from `first_index`, of any length.
    pub samples: &'a [Complex16],
}

impl<'a> From<&'a cirrus_protocol::capture::CirRecord> for Cir<'a> {
    /// The CIR of a capture record.
    fn from(r: &'a cirrus_protocol::capture::CirRecord) -> Self {
        Self {
            fp_index: r.fp_index,
            rxpacc: r.rxpacc,
            first_index: r.first_index,
            samples: &r.samples,
        }
    }
}

/// Why a CIR was not used (thesis P5 §4.4, plus a CIR that has no sample in the window).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Rejection {
    /// Rule 1: RXPACC too low — too few preamble symbols accumulated (collision, weak signal).
    Rxpacc,
    /// Rule 2: a sample before the first path exceeds the noise floor — first path detected late.
    PreFirstPath,
    /// Rule 3: the largest sample is far below or above the largest mean coefficient.
    Amplitude,
    /// No sample of the CIR falls in the filter's window: the first path lies outside what was
    /// read from the accumulator.
    OutOfWindow,
}

/// A detected target path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    /// τ̂_TP − τ_FP, ns: delay of the target path after the first path.
    pub delay_ns: f64,
    /// Positive segments in the detection window (≥ N_seg).
    pub segments: u8,
    /// Largest value of the detection statistic (s̃ = h̃ − βh̃B by default) in that window.
    pub peak: f64,
}

/// The outcome of one update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Outcome {
    /// The CIR was rejected and changed nothing.
    Rejected(Rejection),
    /// Accepted, but the channel is still in warm-up.
    WarmingUp,
    /// Accepted; no target path.
    NoTarget,
    /// Accepted; a target path.
    Target(Detection),
}

/// Counts of outcomes since the filter was created.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Stats {
    /// CIRs seen.
    pub cirs: u64,
    /// Rejected by rule 1.
    pub rejected_rxpacc: u64,
    /// Rejected by rule 2.
    pub rejected_pre_first_path: u64,
    /// Rejected by rule 3.
    pub rejected_amplitude: u64,
    /// Rejected for having no sample in the window.
    pub rejected_out_of_window: u64,
    /// Target paths detected.
    pub detections: u64,
}

impl Stats {
    fn count(&mut self, outcome: &Outcome) {
        self.cirs += 1;
        match outcome {
            Outcome::Rejected(Rejection::Rxpacc) => self.rejected_rxpacc += 1,
            Outcome::Rejected(Rejection::PreFirstPath) => self.rejected_pre_first_path += 1,
            Outcome::Rejected(Rejection::Amplitude) => self.rejected_amplitude += 1,
            Outcome::Rejected(Rejection::OutOfWindow) => self.rejected_out_of_window += 1,
            Outcome::Target(_) => self.detections += 1,
            Outcome::WarmingUp | Outcome::NoTarget => {}
        }
    }

    /// Add another filter's counts (for a bank's totals).
    pub fn add(&mut self, other: &Stats) {
        self.cirs += other.cirs;
        self.rejected_rxpacc += other.rejected_rxpacc;
        self.rejected_pre_first_path += other.rejected_pre_first_path;
        self.rejected_amplitude += other.rejected_amplitude;
        self.rejected_out_of_window += other.rejected_out_of_window;
        self.detections += other.detections;
    }
}

/// The used samples of one CIR, located on the knot grid.
#[derive(Debug, Clone, Copy)]
struct Placement {
    /// Index into `Cir::samples` of the first used sample.
    first: usize,
    /// Number of used samples.
    count: usize,
    /// Knot index i of the first used sample; sample k of the used run is at knot i + k·m.
    knot: usize,
    /// f = (τ − τ_i)/Δτ_knots, the same for every sample of one CIR (Appendix A).
    frac: f64,
}

/// The filter of one channel.
#[derive(Debug, Clone)]
pub struct ChannelFilter {
    p: Params,
    radio: Radio,
    /// Δτ_knots, ns.
    knot_ns: f64,
    n_knots: usize,
    /// Mean coefficients h, one per knot.
    h: Box<[f64]>,
    /// Current variance metric h̃, one per segment (N_knots − 1).
    var: Box<[f64]>,
    /// Background variance metric h̃B, one per segment.
    var_bg: Box<[f64]>,
    /// Background mean h_B (still-person extension; empty otherwise).
    mean_bg: Box<[f64]>,
    /// Scratch: magnitudes, then innovations, of the used samples.
    z: Box<[f64]>,
    /// Scratch: which tests count each segment in eq. 5.14 (bits `CHANGE`, `MEAN`).
    flags: Box<[u8]>,
    /// Scratch: the CFAR ratios and a copy to take their median (CFAR extension; else empty).
    ratio: Box<[f64]>,
    ratio_sorted: Box<[f64]>,
    /// Typical RXPACC of accepted CIRs (relative-RXPACC extension).
    rxpacc_typical: f64,
    /// Accepted CIRs so far.
    accepted: u64,
    /// Leading edges after the first of the last update (multi-target extension).
    later: [Option<Detection>; 3],
    stats: Stats,
}

/// The largest value, with comparisons the compiler can vectorise (the inputs are finite).
fn max(values: &[f64]) -> f64 {
    let mut lanes = [f64::NEG_INFINITY; 4];
    let mut chunks = values.chunks_exact(4);
    for c in &mut chunks {
        for (m, &v) in lanes.iter_mut().zip(c) {
            *m = if v > *m { v } else { *m };
        }
    }
    let tail = chunks
        .remainder()
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, |m, v| if v > m { v } else { m });
    lanes
        .iter()
        .copied()
        .fold(tail, |m, v| if v > m { v } else { m })
}

/// Fractions this close to 1 are treated as the next knot, so that a sample lying exactly on a
/// knot is placed on it whatever the rounding of Ts/m.
const KNOT_SNAP: f64 = 1e-9;

/// A segment's flag bit: the published change test (or CFAR's) counts it (eq. 5.13).
const CHANGE: u8 = 1;
/// A segment's flag bit: the still-person extension's background-mean test counts it.
const MEAN: u8 = 2;

impl ChannelFilter {
    /// A filter for one channel of `radio`. `params` must have passed [`Params::validate`]
    /// (parsing from TOML does this); invalid parameters are reported here too.
    pub fn new(params: Params, radio: Radio) -> Result<Self, ParamsError> {
        params.validate()?;
        if !(radio.sample_period_ns.is_finite() && radio.sample_period_ns > 0.0) {
            return Err(ParamsError::Invalid {
                key: "sample_period_ns",
                reason: "must be positive",
            });
        }
        let knot_ns = radio.sample_period_ns / f64::from(params.knots_per_sample);
        let span = (params.before_fp_ns + params.after_fp_ns) / knot_ns;
        if span > 100_000.0 {
            return Err(ParamsError::Invalid {
                key: "after_fp_ns",
                reason: "window too long (over 100 000 knots)",
            });
        }
        // In range by the check above.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let n_knots = (span.round() as usize + 1).max(2);
        let segments = n_knots - 1;
        let m = params.knots_per_sample as usize;
        let max_used = segments.div_ceil(m) + 1;
        let x = &params.extensions;
        Ok(Self {
            knot_ns,
            n_knots,
            h: vec![0.0; n_knots].into(),
            var: vec![params.var_init; segments].into(),
            var_bg: vec![params.var_init; segments].into(),
            mean_bg: if x.still_person.enabled {
                vec![0.0; n_knots].into()
            } else {
                Box::new([])
            },
            z: vec![0.0; max_used].into(),
            flags: vec![0; segments].into(),
            ratio: if x.cfar.enabled {
                vec![0.0; segments].into()
            } else {
                Box::new([])
            },
            ratio_sorted: if x.cfar.enabled {
                vec![0.0; segments].into()
            } else {
                Box::new([])
            },
            rxpacc_typical: 0.0,
            accepted: 0,
            later: [None; 3],
            stats: Stats::default(),
            p: params,
            radio,
        })
    }

    /// Number of knots, N_knots.
    pub fn n_knots(&self) -> usize {
        self.n_knots
    }

    /// Knot spacing Δτ_knots, ns.
    pub fn knot_ns(&self) -> f64 {
        self.knot_ns
    }

    /// The mean coefficients h.
    pub fn mean(&self) -> &[f64] {
        &self.h
    }

    /// The current variance metric h̃.
    pub fn variance(&self) -> &[f64] {
        &self.var
    }

    /// The background variance metric h̃B.
    pub fn background_variance(&self) -> &[f64] {
        &self.var_bg
    }

    /// Accepted CIRs so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    /// Outcome counts.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// Bytes of state this filter holds, buffers included.
    pub fn state_bytes(&self) -> usize {
        let floats = self.h.len()
            + self.var.len()
            + self.var_bg.len()
            + self.mean_bg.len()
            + self.z.len()
            + self.ratio.len()
            + self.ratio_sorted.len();
        core::mem::size_of::<Self>() + floats * core::mem::size_of::<f64>() + self.flags.len()
    }

    /// The leading edges after the first that the last update found (multi-target extension;
    /// empty otherwise), in delay order.
    pub fn later_targets(&self) -> impl Iterator<Item = Detection> + '_ {
        self.later.iter().map_while(|d| *d)
    }

    /// Feed one CIR.
    pub fn update(&mut self, cir: &Cir<'_>) -> Outcome {
        let outcome = self.update_inner(cir);
        self.stats.count(&outcome);
        outcome
    }

    fn update_inner(&mut self, cir: &Cir<'_>) -> Outcome {
        if let Some(r) = self.check_rxpacc(cir.rxpacc) {
            return Outcome::Rejected(r);
        }
        let Some(place) = self.place(cir) else {
            return Outcome::Rejected(Rejection::OutOfWindow);
        };
        let used = &cir.samples[place.first..place.first + place.count];
        for (z, s) in self.z.iter_mut().zip(used) {
            *z = f64::from(s.norm_sqr()).sqrt();
        }
        if self.accepted == 0 {
            self.initialise(&place);
            self.accept(cir.rxpacc);
            return Outcome::WarmingUp;
        }
        if let Some(r) = self.check_shape(cir, &place) {
            return Outcome::Rejected(r);
        }
        self.accept(cir.rxpacc);
        let warm = self.accepted <= self.p.warmup;
        self.update_mean_and_variance(&place, warm);
        if warm {
            return Outcome::WarmingUp;
        }
        match self.detect() {
            Some(d) => Outcome::Target(d),
            None => Outcome::NoTarget,
        }
    }

    fn accept(&mut self, rxpacc: u16) {
        self.accepted += 1;
        let x = &self.p.extensions.rxpacc_relative;
        if x.enabled {
            let r = f64::from(rxpacc);
            self.rxpacc_typical = if self.accepted == 1 {
                r
            } else {
                self.rxpacc_typical + x.alpha * (r - self.rxpacc_typical)
            };
        }
    }

    /// Rule 1, or its relative variant.
    fn check_rxpacc(&self, rxpacc: u16) -> Option<Rejection> {
        let x = &self.p.extensions.rxpacc_relative;
        let min = if x.enabled {
            // The first CIR of a channel sets the typical value.
            if self.accepted == 0 {
                return None;
            }
            x.fraction * self.rxpacc_typical
        } else {
            self.p.min_rxpacc_fraction * f64::from(self.radio.preamble_symbols)
        };
        (f64::from(rxpacc) < min).then_some(Rejection::Rxpacc)
    }

    /// Locate the samples that fall in the window on the knot grid.
    fn place(&self, cir: &Cir<'_>) -> Option<Placement> {
        if cir.samples.is_empty() {
            return None;
        }
        let m = self.p.knots_per_sample as usize;
        let segments = self.n_knots - 1;
        // Position of samples[0] in knots from τ_start: u = (τ − τ_start)/Δτ_knots with
        // τ = (first_index − fp_index)·Ts. Later samples are m knots apart, so f is shared.
        let tau0 =
            (f64::from(cir.first_index) - cir.fp_index.to_samples()) * self.radio.sample_period_ns;
        let u0 = (tau0 + self.p.before_fp_ns) / self.knot_ns;
        let mut base = u0.floor();
        let mut frac = u0 - base;
        if frac > 1.0 - KNOT_SNAP {
            base += 1.0;
            frac = 0.0;
        }
        // The first sample index j with knot base + j·m ≥ 0.
        let first = if base >= 0.0 {
            0.0
        } else {
            (-base / m as f64).ceil()
        };
        if first >= cir.samples.len() as f64 {
            return None;
        }
        let knot = base + first * m as f64;
        if knot > (segments - 1) as f64 {
            return None;
        }
        // Both are small non-negative integers here.
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let (first, knot) = (first as usize, knot as usize);
        let in_window = (segments - 1 - knot) / m + 1;
        let count = in_window.min(cir.samples.len() - first).min(self.z.len());
        Some(Placement {
            first,
            count,
            knot,
            frac,
        })
    }

    /// Eq. 5.10: initialise h from the first accepted CIR.
    fn initialise(&mut self, place: &Placement) {
        let m = self.p.knots_per_sample as usize;
        let z = &self.z[..place.count];
        // Sample j sits at knot position knot + j·m + frac. A knot i takes the value of the last
        // sample at or before it, z_0 before the first and z_last after the last.
        for (i, h) in self.h.iter_mut().enumerate() {
            let at_or_after_first = i > place.knot || (i == place.knot && place.frac == 0.0);
            let j = if !at_or_after_first {
                0
            } else {
                // Largest j with knot + j·m + frac ≤ i.
                let d = i - place.knot;
                let j = if place.frac == 0.0 {
                    d / m
                } else {
                    (d - 1) / m
                };
                j.min(z.len() - 1)
            };
            *h = z[j];
        }
        if !self.mean_bg.is_empty() {
            self.mean_bg.copy_from_slice(&self.h);
        }
    }

    /// Rules 2 and 3, against the state before the update.
    fn check_shape(&self, cir: &Cir<'_>, place: &Placement) -> Option<Rejection> {
        let z = &self.z[..place.count];
        let floor = self.p.pre_fp_factor * self.h[0];
        let fp = cir.fp_index.to_samples();
        for (j, &zj) in z.iter().enumerate() {
            let index = f64::from(cir.first_index) + (place.first + j) as f64;
            let tau = (index - fp) * self.radio.sample_period_ns;
            if tau >= -self.p.guard_ns {
                break;
            }
            if zj > floor {
                return Some(Rejection::PreFirstPath);
            }
        }
        let peak = max(z);
        let h_max = max(&self.h);
        if peak < self.p.min_peak_ratio * h_max || peak > self.p.max_peak_ratio * h_max {
            return Some(Rejection::Amplitude);
        }
        None
    }

    /// Eq. 5.8, 5.20–5.21, 5.11–5.12 (and the background mean of the still-person extension).
    fn update_mean_and_variance(&mut self, place: &Placement, warm: bool) {
        let m = self.p.knots_per_sample as usize;
        let f = place.frac;
        let n = place.count;
        // Innovations with the coefficients before the update (eq. 5.8).
        for j in 0..n {
            let i = place.knot + j * m;
            let predicted = (1.0 - f) * self.h[i] + f * self.h[i + 1];
            self.z[j] -= predicted;
        }
        let a2 = 2.0 * self.p.alpha;
        let av = self.p.alpha_var;
        let ab = if warm {
            self.p.alpha_bg_warmup
        } else {
            self.p.alpha_bg
        };
        for j in 0..n {
            let i = place.knot + j * m;
            let y = self.z[j];
            self.h[i] += a2 * (1.0 - f) * y;
            self.h[i + 1] += a2 * f * y;
            let ay = y.abs();
            self.var[i] += av * (ay - self.var[i]);
            self.var_bg[i] += ab * (ay - self.var_bg[i]);
        }
        if !self.mean_bg.is_empty() {
            let a = if warm {
                self.p.alpha_bg_warmup
            } else {
                self.p.extensions.still_person.alpha_mean_bg
            };
            for (b, h) in self.mean_bg.iter_mut().zip(self.h.iter()) {
                *b += a * (h - *b);
            }
        }
    }

    /// The detection statistic of segment l: positive where the segment counts (eq. 5.13).
    /// With `with_mean_test`, the still-person extension's test of the background mean counts
    /// too.
    fn statistic(&self, l: usize, median_ratio: f64, with_mean_test: bool) -> f64 {
        let x = &self.p.extensions;
        let s = if x.cfar.enabled {
            self.ratio[l] - x.cfar.factor * median_ratio
        } else {
            self.var[l] - self.p.beta * self.var_bg[l]
        };
        if with_mean_test {
            s.max(self.displaced(l))
        } else {
            s
        }
    }

    /// The still-person extension's test at segment l: positive where the mean has moved
    /// from the background mean h_B by more than `factor`·h̃B.
    fn displaced(&self, l: usize) -> f64 {
        debug_assert!(!self.mean_bg.is_empty(), "the still-person mode keeps h_B");
        (self.h[l] - self.mean_bg[l]).abs() - self.p.extensions.still_person.factor * self.var_bg[l]
    }

    /// Eq. 5.14: the first segment l with s̃_l > 0 and ≥ N_seg positive segments in l ..= l + N_win.
    fn detect(&mut self) -> Option<Detection> {
        self.later = [None; 3];
        let segments = self.n_knots - 1;
        let x = &self.p.extensions;
        let mut median_ratio = 0.0;
        if x.cfar.enabled {
            for ((r, v), b) in self
                .ratio
                .iter_mut()
                .zip(self.var.iter())
                .zip(self.var_bg.iter())
            {
                // Guard the division: an all-zero channel has a zero background.
                *r = v / b.max(f64::MIN_POSITIVE);
            }
            self.ratio_sorted.copy_from_slice(&self.ratio);
            let (_, median, _) = self
                .ratio_sorted
                .select_nth_unstable_by(segments / 2, f64::total_cmp);
            median_ratio = *median;
        }
        // Each flag holds a bit per test: CHANGE for the published one (or CFAR's), MEAN for
        // the still-person extension's; `mask` says which of them count.
        let still = x.still_person.enabled;
        let mask = if still { CHANGE | MEAN } else { CHANGE };
        if x.cfar.enabled || still {
            for l in 0..segments {
                let change = self.statistic(l, median_ratio, false) > 0.0;
                let mean = still && self.displaced(l) > 0.0;
                self.flags[l] = (u8::from(change) * CHANGE) | (u8::from(mean) * MEAN);
            }
        } else {
            // The published method, as one tight loop: s̃_l = h̃_l − β·h̃B_l > 0.
            let beta = self.p.beta;
            for ((f, v), b) in self
                .flags
                .iter_mut()
                .zip(self.var.iter())
                .zip(self.var_bg.iter())
            {
                *f = u8::from(v - beta * b > 0.0) * CHANGE;
            }
        }
        // Fewer positive segments in all than one window needs: no target (the common case).
        // (The published test's flags are 0 or 1, and summed as they are this stays one fast
        // loop.)
        let positive: usize = if still {
            self.flags.iter().map(|&f| usize::from(f != 0)).sum()
        } else {
            self.flags.iter().map(|&f| usize::from(f)).sum()
        };
        if positive < self.p.n_seg {
            return None;
        }
        let mut first = self.leading_edge(0, median_ratio, mask)?;
        if still && self.p.extensions.still_person.skip_vacated {
            // Where someone stood until recently, h_B still holds their echo and h has lost
            // it: |h − h_B| is high there, but nobody is. An edge only the background mean's
            // test sees, over a window that lost amplitude, is passed over.
            while let Some(next) = self.vacated(first.1) {
                first = self.leading_edge(next, median_ratio, mask)?;
            }
        }
        let gap_ns = self.p.extensions.still_person.change_gap_ns;
        if still && gap_ns.is_finite() {
            // The background mean also holds whoever stood somewhere until recently: where they
            // left, |h − h_B| stays high for as long as h_B takes to forget them. An edge well
            // before the change test's own is taken for that imprint.
            // Later edges, past the change's, may be either test's (a person standing
            // farther away).
            if let Some(change) = self.leading_edge(0, median_ratio, CHANGE) {
                if first.0.delay_ns < change.0.delay_ns - gap_ns {
                    first = change;
                }
            }
        }
        let x = &self.p.extensions.multi_target;
        if x.enabled {
            // Later changes: past the first window, after `gap_ns` of quiet.
            let gap = (x.gap_ns / self.knot_ns).ceil().max(1.0);
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let gap = gap as usize;
            let (max, n_win) = (x.max, self.p.n_win);
            let mut from = first.1 + n_win + 1;
            let mut k = 0;
            while k + 1 < max && from < segments {
                let mut quiet = 0;
                while from < segments && quiet < gap {
                    quiet = if self.flags[from] & mask == 0 {
                        quiet + 1
                    } else {
                        0
                    };
                    from += 1;
                }
                let Some(next) = self.leading_edge(from, median_ratio, mask) else {
                    break;
                };
                self.later[k] = Some(next.0);
                k += 1;
                from = next.1 + n_win + 1;
            }
        }
        Some(first.0)
    }

    /// Whether the leading edge at segment l is a vacated spot: no segment of its window
    /// l ..= l + N_win flagged by the change test, and the mean below the background mean
    /// there in sum. Then the segment after the window, where the search goes on.
    fn vacated(&self, l: usize) -> Option<usize> {
        let end = (l + self.p.n_win).min(self.n_knots - 2);
        let change = (l..=end).any(|n| self.flags[n] & CHANGE != 0);
        let gained: f64 = (l..=end).map(|n| self.h[n] - self.mean_bg[n]).sum();
        (!change && gained < 0.0).then_some(end + 1)
    }

    /// The constant-fraction time of the leading edge at segment l whose window ends at `end`,
    /// in segments (fractional), when that extension is on: where the echo's height, read back
    /// from its largest value in the window, last lies below `fraction` of that value,
    /// interpolated linearly between segments, at most N_win segments before l. A threshold
    /// crossing comes earlier on a strong echo's rise than on a weak one's; a fixed fraction
    /// of the echo's own height does not depend on its strength. The height is that of the
    /// test that found the edge (segment l and at least N_seg of the window flagged by it):
    /// the excess variance h̃ − h̃B for the change test (someone moving), the mean's
    /// displacement |h − h_B| for the still-person test (someone standing). `None` (the edge
    /// stays at l) when neither test holds the window alone.
    fn constant_fraction_edge(&self, l: usize, end: usize) -> Option<f64> {
        let cf = &self.p.extensions.constant_fraction;
        if !cf.enabled {
            return None;
        }
        let holds = |test: u8| {
            self.flags[l] & test != 0
                && (l..=end).filter(|&n| self.flags[n] & test != 0).count() >= self.p.n_seg
        };
        if holds(CHANGE) {
            self.fraction_crossing(l, end, cf.fraction, |n| self.var[n] - self.var_bg[n])
        } else if holds(MEAN) {
            self.fraction_crossing(l, end, cf.fraction, |n| (self.h[n] - self.mean_bg[n]).abs())
        } else {
            None
        }
    }

    /// Where `height`, read back from its first largest value in l ..= end, last lies below
    /// `fraction` of it (no further back than N_win segments before l), in segments,
    /// interpolated linearly; `None` for a window with no positive height.
    fn fraction_crossing(
        &self,
        l: usize,
        end: usize,
        fraction: f64,
        height: impl Fn(usize) -> f64,
    ) -> Option<f64> {
        let top = (l..=end).fold(l, |m, n| if height(n) > height(m) { n } else { m });
        let level = fraction * height(top);
        if level <= 0.0 {
            return None;
        }
        let lowest = l.saturating_sub(self.p.n_win);
        let mut k = top;
        while k > lowest && height(k - 1) >= level {
            k -= 1;
        }
        if k == 0 || height(k - 1) >= level {
            // Still above the level where the search stops: the edge is no earlier than that.
            return Some(k as f64);
        }
        // height(k − 1) < level ≤ height(k): the crossing lies between them.
        let (a, b) = (height(k - 1), height(k));
        Some((k - 1) as f64 + (level - a) / (b - a))
    }

    /// The first segment l ≥ `from` with a positive flag and ≥ N_seg positive segments in
    /// l ..= l + N_win (eq. 5.14 from `from` on): its detection and l. A flag is positive when
    /// it holds a test of `mask` (`CHANGE`, `MEAN`).
    fn leading_edge(&self, from: usize, median_ratio: f64, mask: u8) -> Option<(Detection, usize)> {
        let segments = self.n_knots - 1;
        let (n_win, n_seg) = (self.p.n_win, self.p.n_seg);
        let on = |l: usize| usize::from(self.flags[l] & mask != 0);
        if from >= segments {
            return None;
        }
        // Sliding count of positive segments over l ..= min(l + n_win, last).
        let mut count: usize = (from..=(from + n_win).min(segments - 1)).map(on).sum();
        for l in from..segments {
            if on(l) == 1 && count >= n_seg {
                let end = (l + n_win).min(segments - 1);
                let peak = (l..=end)
                    .map(|n| self.statistic(n, median_ratio, mask & MEAN != 0))
                    .fold(f64::NEG_INFINITY, f64::max);
                let at = self.constant_fraction_edge(l, end).unwrap_or(l as f64);
                return Some((
                    Detection {
                        delay_ns: -self.p.before_fp_ns + at * self.knot_ns,
                        // At most n_win + 1 segments; saturate for absurd windows.
                        segments: u8::try_from(count).unwrap_or(u8::MAX),
                        peak,
                    },
                    l,
                ));
            }
            // Slide the window: drop l, take in l + n_win + 1.
            count -= on(l);
            if l + n_win + 1 < segments {
                count += on(l + n_win + 1);
            }
        }
        None
    }
}

#[cfg(test)]
mod tests;
