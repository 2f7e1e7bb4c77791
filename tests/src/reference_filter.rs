//! Independent reference implementation of the CIR filter of paper P5, §4 "CIR Filtering"
//! (equations 5.2–5.14, Table 1) with the gradient gain of Appendix A (equations 5.19–5.21).
//!
//! It is written from the thesis text alone, for cross-checking the implementation under test
//! detection by detection. It favours clarity over speed: every sample's time and knot index
//! are computed on their own, in floating point, as the text reads.
//!
//! Readings fixed where the text leaves a choice open:
//! - the measured value z_j is the magnitude of complex sample j; its time relative to the
//!   CIR's own first path is tau_j = (first_index + j − fp_index) · Ts;
//! - knots tau_i = −(tau_FP − tau_start) + i·Δ with Δ = Ts/m and
//!   N_knots = round((tau_end − tau_start)/Δ) + 1; a sample is used only when it lies in
//!   [tau_0, tau_{N_knots−1});
//! - all innovations of a CIR are computed with the coefficients from before that CIR;
//! - outlier rules are checked against the state before the update, in the order of §4.4,
//!   and a rejected CIR changes nothing;
//! - the first accepted CIR only initialises the mean (eq. 5.10); the first `warmup` accepted
//!   CIRs use the warm-up background gain and report no detection.

/// Parameters of the reference filter (Table 1 of P5 for [`RefParams::thesis`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RefParams {
    /// CIR sample period Ts in ns (1.001602564102564 for the DW1000).
    pub sample_period_ns: f64,
    /// Number of preamble symbols transmitted (from the capture header).
    pub preamble_symbols: u32,
    /// tau_FP − tau_start in ns.
    pub before_fp_ns: f64,
    /// tau_end − tau_FP in ns.
    pub after_fp_ns: f64,
    /// Knots per sample period: Δ = Ts / m (eq. 5.5).
    pub m: u32,
    /// Gradient step size α of the mean (eq. 5.20–5.21).
    pub alpha: f64,
    /// Gain α̃ of the current variance metric (eq. 5.11).
    pub alpha_var: f64,
    /// Gain α̃B of the background variance metric during warm-up (eq. 5.12).
    pub alpha_bg_warmup: f64,
    /// Gain α̃B of the background variance metric after warm-up (eq. 5.12).
    pub alpha_bg: f64,
    /// Number of accepted CIRs (the initialising one included) in warm-up.
    pub warmup: u64,
    /// Initial value h̃_init of both variance metrics.
    pub var_init: f64,
    /// Window length N_win of the leading-edge detection (eq. 5.14).
    pub n_win: usize,
    /// Segments N_seg that must be positive in the window (eq. 5.14).
    pub n_seg: usize,
    /// Sensitivity factor β of the background subtraction (eq. 5.13).
    pub beta: f64,
    /// Samples earlier than −guard_ns (relative to the first path) count as "before the first
    /// path" for the pre-first-path outlier rule.
    pub guard_ns: f64,
}

impl RefParams {
    /// The parameters of Table 1 of P5 for a given sample period and preamble length.
    pub fn thesis(sample_period_ns: f64, preamble_symbols: u32) -> Self {
        Self {
            sample_period_ns,
            preamble_symbols,
            before_fp_ns: 4.0,
            after_fp_ns: 36.0,
            m: 4,
            alpha: 0.05,
            alpha_var: 0.1,
            alpha_bg_warmup: 0.1,
            alpha_bg: 0.001,
            warmup: 1000,
            var_init: 4.0,
            n_win: 8,
            n_seg: 5,
            beta: 1.3,
            guard_ns: 1.0,
        }
    }
}

/// One CIR measurement as the reference filter sees it.
#[derive(Debug, Clone, Copy)]
pub struct RefCir<'a> {
    /// First-path index in accumulator samples (1/64-sample steps).
    pub fp_index: f64,
    /// Number of accumulated preamble symbols (RXPACC).
    pub rxpacc: u32,
    /// Accumulator index of `samples[0]`.
    pub first_index: u32,
    /// Raw complex samples (re, im).
    pub samples: &'a [(i16, i16)],
}

/// What the reference filter did with one CIR.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum RefOutcome {
    /// Fewer accumulated preamble symbols than half the transmitted ones.
    RejectedRxpacc,
    /// A sample before the first path exceeds five times the noise floor h_0.
    RejectedPreFirstPath,
    /// The largest sample is below a fifth or above twice the largest knot coefficient.
    RejectedAmplitude,
    /// No sample of the CIR falls within the knot span.
    NoSamples,
    /// Accepted, but still in warm-up (no detection).
    WarmingUp,
    /// Accepted, detection ran, no cluster of high-variance segments found.
    NoTarget,
    /// Accepted, detection found a target path.
    Target {
        /// Target path location relative to the first path, in ns (tau_l of eq. 5.14).
        tp_ns: f64,
        /// Number of positive segments in the window starting at the detected segment.
        segments: usize,
    },
}

/// One sample of a CIR that falls within the knot span.
#[derive(Debug, Clone, Copy)]
struct UsedSample {
    /// Time relative to the CIR's own first path, ns.
    tau: f64,
    /// Magnitude z_j.
    z: f64,
    /// Knot index i with tau_i ≤ tau < tau_{i+1} (also the segment index l).
    i: usize,
    /// Fractional position f = (tau − tau_i) / Δ in [0, 1).
    f: f64,
}

/// Reference CIR filter for one channel (transmitter → receiver).
#[derive(Debug, Clone)]
pub struct RefFilter {
    /// Parameters.
    p: RefParams,
    /// Knot spacing Δ in ns.
    delta: f64,
    /// Number of knots N_knots.
    n_knots: usize,
    /// Mean coefficients h_0..h_{N_knots−1} (empty until initialised).
    h: Vec<f64>,
    /// Current variance metric h̃_0..h̃_{N_knots−2}.
    var: Vec<f64>,
    /// Background variance metric h̃B_0..h̃B_{N_knots−2}.
    var_bg: Vec<f64>,
    /// Accepted CIRs so far.
    accepted: u64,
}

/// floor(x) as an index; `x` must be finite and non-negative.
#[allow(clippy::cast_possible_truncation)] // x is checked to be a small non-negative number
fn floor_index(x: f64) -> usize {
    assert!(x.is_finite() && x >= 0.0, "index out of range: {x}");
    x.floor() as usize
}

/// round(x) as a count; `x` must be finite and non-negative.
#[allow(clippy::cast_possible_truncation)] // x is checked to be a small non-negative number
fn round_count(x: f64) -> usize {
    assert!(x.is_finite() && x >= 0.0, "count out of range: {x}");
    x.round() as usize
}

impl RefFilter {
    /// A new, uninitialised filter.
    pub fn new(p: RefParams) -> Self {
        let delta = p.sample_period_ns / f64::from(p.m);
        let n_knots = round_count((p.before_fp_ns + p.after_fp_ns) / delta) + 1;
        assert!(n_knots >= 2, "need at least two knots");
        Self {
            p,
            delta,
            n_knots,
            h: Vec::new(),
            var: vec![p.var_init; n_knots - 1],
            var_bg: vec![p.var_init; n_knots - 1],
            accepted: 0,
        }
    }

    /// Knot time tau_i relative to the first path (eq. 5.3).
    fn knot_tau(&self, i: usize) -> f64 {
        -self.p.before_fp_ns + i as f64 * self.delta
    }

    /// The samples of `cir` within [tau_0, tau_{N_knots−1}), in order of sample index.
    fn used_samples(&self, cir: &RefCir<'_>) -> Vec<UsedSample> {
        let ts = self.p.sample_period_ns;
        let start = -self.p.before_fp_ns;
        let end = start + (self.n_knots - 1) as f64 * self.delta;
        let mut used = Vec::new();
        for (j, &(re, im)) in cir.samples.iter().enumerate() {
            let tau = (f64::from(cir.first_index) + j as f64 - cir.fp_index) * ts;
            if !(start <= tau && tau < end) {
                continue;
            }
            // Floating point can put a sample just below tau_{N_knots−1} onto the last knot;
            // its segment is then the last one.
            let i = floor_index((tau + self.p.before_fp_ns) / self.delta).min(self.n_knots - 2);
            let f = (tau - self.knot_tau(i)) / self.delta;
            let (re, im) = (f64::from(re), f64::from(im));
            let z = (re * re + im * im).sqrt();
            used.push(UsedSample { tau, z, i, f });
        }
        used
    }

    /// Mean h(tau) of a used sample (eq. 5.2).
    fn mean_at(&self, s: &UsedSample) -> f64 {
        (1.0 - s.f) * self.h[s.i] + s.f * self.h[s.i + 1]
    }

    /// Initialise the mean from the first accepted CIR (eq. 5.10).
    fn initialise(&mut self, used: &[UsedSample]) {
        let first = used[0];
        let last = used[used.len() - 1];
        let mut h = Vec::with_capacity(self.n_knots);
        for i in 0..self.n_knots {
            let tau_i = self.knot_tau(i);
            let value = if tau_i < first.tau {
                first.z
            } else if tau_i >= last.tau {
                last.z
            } else {
                // The j with tau_j ≤ tau_i < tau_{j+1}.
                used.windows(2)
                    .find(|w| w[0].tau <= tau_i && tau_i < w[1].tau)
                    .map(|w| w[0].z)
                    .expect("used samples are increasing in time")
            };
            h.push(value);
        }
        self.h = h;
    }

    /// Outlier rules 2 and 3 of §4.4 against the current state.
    fn outlier(&self, used: &[UsedSample]) -> Option<RefOutcome> {
        let h0 = self.h[0];
        if used
            .iter()
            .any(|s| s.tau < -self.p.guard_ns && s.z > 5.0 * h0)
        {
            return Some(RefOutcome::RejectedPreFirstPath);
        }
        let h_max = self.h.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let z_max = used.iter().map(|s| s.z).fold(f64::NEG_INFINITY, f64::max);
        if z_max < h_max / 5.0 || z_max > 2.0 * h_max {
            return Some(RefOutcome::RejectedAmplitude);
        }
        None
    }

    /// Leading-edge detection on the background-subtracted variance metric (eq. 5.13–5.14).
    fn detect(&self) -> RefOutcome {
        let n_seg_total = self.n_knots - 1;
        let s: Vec<f64> = (0..n_seg_total)
            .map(|l| self.var[l] - self.p.beta * self.var_bg[l])
            .collect();
        for l in 0..n_seg_total {
            if s[l] <= 0.0 {
                continue;
            }
            let last = (l + self.p.n_win).min(n_seg_total - 1);
            let count = (l..=last).filter(|&n| s[n] > 0.0).count();
            if count >= self.p.n_seg {
                return RefOutcome::Target {
                    tp_ns: self.knot_tau(l),
                    segments: count,
                };
            }
        }
        RefOutcome::NoTarget
    }

    /// Process one CIR.
    pub fn update(&mut self, cir: &RefCir<'_>) -> RefOutcome {
        // Rule 1: at least half the transmitted preamble symbols accumulated.
        if f64::from(cir.rxpacc) < f64::from(self.p.preamble_symbols) / 2.0 {
            return RefOutcome::RejectedRxpacc;
        }
        let used = self.used_samples(cir);
        if used.is_empty() {
            return RefOutcome::NoSamples;
        }
        if self.h.is_empty() {
            self.initialise(&used);
            self.accepted = 1;
            return RefOutcome::WarmingUp;
        }
        if let Some(rejected) = self.outlier(&used) {
            return rejected;
        }
        self.accepted += 1;
        let in_warmup = self.accepted <= self.p.warmup;
        let alpha_bg = if in_warmup {
            self.p.alpha_bg_warmup
        } else {
            self.p.alpha_bg
        };

        // Innovations with the coefficients from before this CIR (eq. 5.8).
        let y: Vec<f64> = used.iter().map(|s| s.z - self.mean_at(s)).collect();

        // Mean: gradient step (eq. 5.20–5.21).
        for (s, &yj) in used.iter().zip(&y) {
            self.h[s.i] += self.p.alpha * (1.0 - s.f) * 2.0 * yj;
            self.h[s.i + 1] += self.p.alpha * s.f * 2.0 * yj;
        }

        // Variance metrics (eq. 5.11–5.12).
        for (s, &yj) in used.iter().zip(&y) {
            let l = s.i;
            self.var[l] += self.p.alpha_var * (yj.abs() - self.var[l]);
            self.var_bg[l] += alpha_bg * (yj.abs() - self.var_bg[l]);
        }

        if in_warmup {
            RefOutcome::WarmingUp
        } else {
            self.detect()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Tolerance for comparing hand-computed values.
    const EPS: f64 = 1e-12;

    /// Parameters with Ts = 1 ns so that sample times are exact in floating point.
    fn unit_params() -> RefParams {
        RefParams::thesis(1.0, 128)
    }

    /// A CIR with one sample at time `tau_ns` (a multiple of 1/64 ns with Ts = 1 ns).
    fn one_sample(samples: &[(i16, i16)], tau_ns: f64) -> RefCir<'_> {
        RefCir {
            fp_index: 100.0 - tau_ns,
            rxpacc: 128,
            first_index: 100,
            samples,
        }
    }

    #[test]
    fn reference_knot_count_thesis() {
        let f = RefFilter::new(RefParams::thesis(1.001602564102564, 128));
        assert_eq!(f.n_knots, 161);
        assert_eq!(f.var.len(), 160);
        assert!((f.delta - 0.250_400_641_025_641).abs() < EPS);
    }

    #[test]
    fn reference_rxpacc_rule_applies_to_first_cir() {
        let mut f = RefFilter::new(unit_params());
        let s = [(3, 4)];
        let mut cir = one_sample(&s, 0.0);
        cir.rxpacc = 63;
        assert_eq!(f.update(&cir), RefOutcome::RejectedRxpacc);
        assert!(f.h.is_empty());
        assert_eq!(f.accepted, 0);
        cir.rxpacc = 64; // exactly half is enough
        assert_eq!(f.update(&cir), RefOutcome::WarmingUp);
        assert_eq!(f.accepted, 1);
    }

    #[test]
    fn reference_no_samples_changes_nothing() {
        let mut f = RefFilter::new(unit_params());
        let s = [(3, 4)];
        // Before tau_start = −4 ns and at tau_end = 36 ns (excluded): nothing used.
        assert_eq!(f.update(&one_sample(&s, -4.015625)), RefOutcome::NoSamples);
        assert_eq!(f.update(&one_sample(&s, 36.0)), RefOutcome::NoSamples);
        assert!(f.h.is_empty());
        assert_eq!(f.accepted, 0);
        // tau_start itself is used.
        assert_eq!(f.update(&one_sample(&s, -4.0)), RefOutcome::WarmingUp);
        assert!(f.h.iter().all(|&h| (h - 5.0).abs() < EPS));
    }

    #[test]
    fn reference_initialisation_eq_5_10() {
        let mut f = RefFilter::new(unit_params());
        // Samples at tau = 0.5, 1.5, 2.5 ns with magnitudes 5, 10, 15.
        let s = [(3, 4), (6, 8), (9, 12)];
        let cir = RefCir {
            fp_index: 99.5,
            rxpacc: 128,
            first_index: 100,
            samples: &s,
        };
        assert_eq!(f.update(&cir), RefOutcome::WarmingUp);
        // Knots are at −4 + 0.25·i.
        assert!((f.h[0] - 5.0).abs() < EPS); // tau −4 < tau_0
        assert!((f.h[18] - 5.0).abs() < EPS); // tau 0.5 = tau_0
        assert!((f.h[21] - 5.0).abs() < EPS); // tau 1.25 in [0.5, 1.5)
        assert!((f.h[22] - 10.0).abs() < EPS); // tau 1.5 in [1.5, 2.5)
        assert!((f.h[25] - 10.0).abs() < EPS); // tau 2.25
        assert!((f.h[26] - 15.0).abs() < EPS); // tau 2.5 = tau_last
        assert!((f.h[160] - 15.0).abs() < EPS);
        // Variance metrics are untouched by the initialisation.
        assert!(f
            .var
            .iter()
            .chain(&f.var_bg)
            .all(|&v| (v - 4.0).abs() < EPS));
    }

    #[test]
    fn reference_single_knot_update_by_hand() {
        let mut f = RefFilter::new(unit_params());
        // tau = 0.0625 ns: (tau + 4)/0.25 = 16.25, so i = 16 and f = 0.25.
        let s0 = [(60, 80)]; // |z| = 100
        assert_eq!(f.update(&one_sample(&s0, 0.0625)), RefOutcome::WarmingUp);
        let s1 = [(66, 88)]; // |z| = 110, y = 10
        assert_eq!(f.update(&one_sample(&s1, 0.0625)), RefOutcome::WarmingUp);
        // h_16 += 0.05·0.75·2·10, h_17 += 0.05·0.25·2·10.
        assert!((f.h[16] - 100.75).abs() < EPS);
        assert!((f.h[17] - 100.25).abs() < EPS);
        assert!((f.h[15] - 100.0).abs() < EPS);
        assert!((f.h[18] - 100.0).abs() < EPS);
        // h̃_16 and h̃B_16 (warm-up gain 0.1): 4 + 0.1·(10 − 4).
        assert!((f.var[16] - 4.6).abs() < EPS);
        assert!((f.var_bg[16] - 4.6).abs() < EPS);
        assert!((f.var[15] - 4.0).abs() < EPS);
        assert!((f.var[17] - 4.0).abs() < EPS);
        assert_eq!(f.accepted, 2);
    }

    #[test]
    fn reference_warmup_count() {
        let mut p = unit_params();
        p.warmup = 3;
        let mut f = RefFilter::new(p);
        let s = [(60, 80)];
        let cir = one_sample(&s, 0.0625);
        for _ in 0..3 {
            assert_eq!(f.update(&cir), RefOutcome::WarmingUp);
        }
        // Zero innovation: h̃ and h̃B decay alike, so s̃ = h̃ − 1.3·h̃B < 0 everywhere.
        assert_eq!(f.update(&cir), RefOutcome::NoTarget);
        assert_eq!(f.accepted, 4);
    }

    #[test]
    fn reference_outlier_rules() {
        let mut f = RefFilter::new(unit_params());
        let base = [(60, 80)]; // 100
        assert_eq!(f.update(&one_sample(&base, 0.0)), RefOutcome::WarmingUp);
        // Before −guard (−1 ns) and above 5·h_0 = 500 → rejected; within the guard it is only
        // the amplitude rule that applies (and 501 > 2·100).
        let big = [(0, 501)];
        assert_eq!(
            f.update(&one_sample(&big, -1.015625)),
            RefOutcome::RejectedPreFirstPath
        );
        assert_eq!(
            f.update(&one_sample(&big, -1.0)),
            RefOutcome::RejectedAmplitude
        );
        // Amplitude bounds: 19 < 100/5, 201 > 2·100; 20 and 200 are accepted.
        assert_eq!(
            f.update(&one_sample(&[(0, 19)], 0.0)),
            RefOutcome::RejectedAmplitude
        );
        assert_eq!(
            f.update(&one_sample(&[(0, 201)], 0.0)),
            RefOutcome::RejectedAmplitude
        );
        assert_eq!(f.accepted, 1);
        assert!(f.h.iter().all(|&h| (h - 100.0).abs() < EPS));
        // 20 is accepted and lowers h_16 to 92 (h_max stays 100), so 200 is still accepted.
        assert_eq!(
            f.update(&one_sample(&[(0, 20)], 0.0)),
            RefOutcome::WarmingUp
        );
        assert!((f.h[16] - 92.0).abs() < EPS);
        assert_eq!(
            f.update(&one_sample(&[(0, 200)], 0.0)),
            RefOutcome::WarmingUp
        );
        assert_eq!(f.accepted, 3);
    }

    #[test]
    fn reference_detection_eq_5_14() {
        let mut f = RefFilter::new(unit_params());
        // h̃B = 1 so s̃_l = h̃_l − 1.3; mark segments positive with h̃_l = 2.
        f.var_bg.iter_mut().for_each(|v| *v = 1.0);
        f.var.iter_mut().for_each(|v| *v = 1.0);
        // Four positives in 3..=11 (not enough), then five in 20..=28.
        for l in [3, 5, 7, 11, 20, 22, 24, 26, 28] {
            f.var[l] = 2.0;
        }
        match f.detect() {
            RefOutcome::Target { tp_ns, segments } => {
                // l = 3 sees 3..=11 with four positives, l = 5 three, l = 7 two, l = 11 one;
                // l = 20 sees 20..=28 with five: the first qualifying segment.
                assert!((tp_ns - (-4.0 + 20.0 * 0.25)).abs() < EPS);
                assert_eq!(segments, 5);
            }
            other => panic!("expected a target, got {other:?}"),
        }
        // Four positives only → no target.
        f.var[28] = 1.0;
        assert_eq!(f.detect(), RefOutcome::NoTarget);
        // The window is clipped at the last segment (159): five positives in 155..=159.
        for l in 155..=159 {
            f.var[l] = 2.0;
        }
        match f.detect() {
            RefOutcome::Target { tp_ns, segments } => {
                assert!((tp_ns - (-4.0 + 155.0 * 0.25)).abs() < EPS);
                assert_eq!(segments, 5);
            }
            other => panic!("expected a target, got {other:?}"),
        }
    }

    #[test]
    #[allow(clippy::cast_possible_truncation)] // synthetic magnitudes are well within i16
    fn reference_synthetic_variance_burst_is_detected() {
        // A fixed CIR shape plus small noise, then a burst of high variance at 12–15 ns after the
        // first path once warm-up is over. Before the burst nothing is detected; after it the
        // detection lands near the burst (the mean's interpolation spreads the burst's innovation
        // into the segments just before it, and the window lets an early positive segment lead,
        // so it may come up to about 2 ns early).
        let mut state: u64 = 0x2545_f491_4f6c_dd1d;
        let mut uniform = move || {
            state = state
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let p = RefParams::thesis(1.001602564102564, 128);
        let mut f = RefFilter::new(p);
        let mut last = RefOutcome::NoSamples;
        for n in 0..1300 {
            let fp_index = 740.0 + (uniform() * 64.0).floor() / 64.0;
            let first_index = 735;
            let mut samples = Vec::new();
            for j in 0..48u32 {
                let tau = (f64::from(first_index + j) - fp_index) * p.sample_period_ns;
                let shape = if tau < -1.0 {
                    20.0
                } else {
                    20.0 + 1000.0 * (-(tau + 1.0) / 6.0).exp()
                };
                let burst = n >= 1100 && (12.0..15.0).contains(&tau);
                let spread = if burst { 150.0 } else { 4.0 };
                let z = shape + spread * (2.0 * uniform() - 1.0);
                samples.push((z.round() as i16, 0));
            }
            last = f.update(&RefCir {
                fp_index,
                rxpacc: 100,
                first_index,
                samples: &samples,
            });
            if n < 1000 {
                assert_eq!(last, RefOutcome::WarmingUp, "CIR {n}");
            } else if n < 1100 {
                assert_eq!(last, RefOutcome::NoTarget, "CIR {n}");
            }
        }
        match last {
            RefOutcome::Target { tp_ns, segments } => {
                assert!((9.5..15.0).contains(&tp_ns), "tp {tp_ns}");
                assert!(segments >= 5);
            }
            other => panic!("expected a target, got {other:?}"),
        }
    }
}
