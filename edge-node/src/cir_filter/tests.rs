//! Each equation of thesis P5 §4 on hand-made CIRs. Most tests use Ts = 1 ns and m = 4, so knots
//! lie at τ_i = −4 + 0.25·i ns exactly and every expected value can be worked out by hand.

use super::*;
use proptest::prelude::*;

/// Ts = 1 ns, 128 preamble symbols.
fn radio() -> Radio {
    Radio {
        sample_period_ns: 1.0,
        preamble_symbols: 128,
    }
}

fn filter() -> ChannelFilter {
    ChannelFilter::new(Params::default(), radio()).unwrap()
}

/// Real samples with the given magnitudes.
fn samples(mags: &[f64]) -> Vec<Complex16> {
    #[allow(clippy::cast_possible_truncation)]
    mags.iter()
        .map(|&m| Complex16::new(m.round() as i16, 0))
        .collect()
}

fn fp(samples: f64) -> FpIndex {
    let f = FpIndex::from_samples(samples).unwrap();
    assert_eq!(
        f.to_samples(),
        samples,
        "test values must lie on the 1/64 grid"
    );
    f
}

fn cir(fp_index: f64, first_index: u16, s: &[Complex16]) -> Cir<'_> {
    Cir {
        fp_index: fp(fp_index),
        rxpacc: 120,
        first_index,
        samples: s,
    }
}

/// 48 samples starting 4 ns before the first path at index 10: sample j sits at τ = j − 4 ns,
/// i.e. on knot 4j, with f = 0. Magnitude `noise` before the first path, `path` from it on.
fn flat(noise: f64, path: f64) -> Vec<Complex16> {
    samples(
        &(0..48)
            .map(|j| if j < 4 { noise } else { path })
            .collect::<Vec<_>>(),
    )
}

#[test]
fn knot_grid_of_the_thesis() {
    // Table 1: Δτ_knots = Ts/4 and N_knots = 161 for the DW1000 (40 ns / 0.2504 ns = 159.74 → 160).
    let f = ChannelFilter::new(Params::default(), Radio::dw1000(128)).unwrap();
    assert_eq!(f.n_knots(), 161);
    assert!((f.knot_ns() - 1.001_602_564_102_564 / 4.0).abs() < 1e-15);
    assert_eq!(filter().n_knots(), 161);
    assert_eq!(filter().knot_ns(), 0.25);
}

#[test]
fn samples_outside_the_window_are_not_used() {
    let f = filter();
    let s = flat(10.0, 100.0);
    // τ_0 = 6 − 10 = −4 ns: the first sample sits on knot 0; τ of sample 39 is 35 ns (knot 156);
    // sample 40 at 36 ns = τ_start + 160·Δ is past the last segment.
    let p = f.place(&cir(10.0, 6, &s)).unwrap();
    assert_eq!((p.first, p.count, p.knot, p.frac), (0, 40, 0, 0.0));
    // Starting one sample earlier: τ_0 = −5 ns is before τ_start, so sample 0 is skipped.
    let p = f.place(&cir(11.0, 6, &s)).unwrap();
    assert_eq!((p.first, p.knot), (1, 0));
    // f = 0.5: τ_0 = 6 − 10.125 = −4.125 ns (u = −0.5 knots): sample 1 at −3.125 ns is on
    // knot 3 with f = 0.5.
    let p = f.place(&cir(10.125, 6, &s)).unwrap();
    assert_eq!((p.first, p.knot, p.frac), (1, 3, 0.5));
    // A first path far outside what was read.
    assert!(f.place(&cir(900.0, 6, &s)).is_none());
    assert!(f.place(&cir(0.0, 100, &s)).is_none());
    assert!(f.place(&cir(10.0, 6, &[])).is_none());
}

#[test]
fn initialisation_eq_5_10() {
    let mut f = filter();
    // Magnitudes 1, 2, …: sample j (τ = j − 4) on knot 4j.
    let s = samples(&(1..=48).map(f64::from).collect::<Vec<_>>());
    assert_eq!(f.update(&cir(10.0, 6, &s)), Outcome::WarmingUp);
    let h = f.mean();
    // τ_meas,j ≤ τ_i < τ_meas,j+1 → h_i = z_j: knots 0..=3 take z_0 = 1, 4..=7 take z_1 = 2, …
    assert_eq!(h[0], 1.0);
    assert_eq!(h[3], 1.0);
    assert_eq!(h[4], 2.0);
    assert_eq!(h[155], 39.0);
    // τ_i ≥ τ_meas,last (sample 39 at knot 156) → z_last = 40.
    assert_eq!(h[156], 40.0);
    assert_eq!(h[160], 40.0);
    // Only h is initialised.
    assert!(f.variance().iter().all(|&v| v == 4.0));
    assert!(f.background_variance().iter().all(|&v| v == 4.0));

    // With f = 0.5 (first used sample on knot 3.5): knots before it take z_first.
    let mut f = filter();
    f.update(&cir(10.125, 6, &s));
    let h = f.mean();
    // Sample 1 (z = 2) at knot position 3.5, sample 2 (z = 3) at 7.5.
    assert_eq!(&h[..9], &[2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0, 3.0]);
}

#[test]
fn knot_update_at_a_known_fraction() {
    // Appendix A, eq. 5.20–5.21. fp = 9.9375, first index 6: τ_0 = −3.9375 ns, u = 0.25 knots,
    // so sample j lies on knot 4j with f = 0.25.
    let mut f = filter();
    let base = vec![100.0; 48];
    f.update(&cir(9.9375, 6, &samples(&base)));
    assert!(f.mean().iter().all(|&h| h == 100.0));
    // Sample 4 (knot 16) 10 above the mean: y = 10.
    let mut bumped = base.clone();
    bumped[4] = 110.0;
    assert_eq!(
        f.update(&cir(9.9375, 6, &samples(&bumped))),
        Outcome::WarmingUp
    );
    let h = f.mean();
    // h_16 += α(1 − f)·2y = 0.05 · 0.75 · 20 = 0.75; h_17 += α·f·2y = 0.05 · 0.25 · 20 = 0.25.
    assert!((h[16] - 100.75).abs() < 1e-12, "{}", h[16]);
    assert!((h[17] - 100.25).abs() < 1e-12, "{}", h[17]);
    assert_eq!(h[15], 100.0);
    assert_eq!(h[18], 100.0);
    // Eq. 5.11–5.12 on segment 16: h̃ += 0.1(|10| − 4) = 4.6, h̃B likewise (warm-up gain 0.1).
    assert!((f.variance()[16] - 4.6).abs() < 1e-12);
    assert!((f.background_variance()[16] - 4.6).abs() < 1e-12);
    // Segment 20 (sample 5, y = 0): 4 + 0.1(0 − 4) = 3.6. Segment 17 holds no sample: unchanged.
    assert!((f.variance()[20] - 3.6).abs() < 1e-12);
    assert_eq!(f.variance()[17], 4.0);
}

#[test]
fn interpolation_eq_5_2() {
    // A ramp z_j = j + 1 at f = 0.25 (sample j at knot position 4j + 0.25). Eq. 5.10 gives
    // h_16 = z_3 = 4 and h_17 = z_4 = 5, so the mean at sample 4 is h(τ) = 0.75·4 + 0.25·5 = 4.25
    // and its innovation y = 5 − 4.25 = 0.75: h̃_16 = 4 + 0.1(0.75 − 4) = 3.675.
    let mut f = filter();
    let ramp = samples(&(1..=48).map(f64::from).collect::<Vec<_>>());
    f.update(&cir(9.9375, 6, &ramp));
    assert_eq!((f.mean()[16], f.mean()[17]), (4.0, 5.0));
    f.update(&cir(9.9375, 6, &ramp));
    assert!(
        (f.variance()[16] - 3.675).abs() < 1e-12,
        "{}",
        f.variance()[16]
    );
}

#[test]
fn innovations_use_the_coefficients_before_the_update() {
    // With m = 1 consecutive samples share a knot: sample j updates h_{i+1}, which is also the
    // left knot of sample j+1. Using the updated value for j+1 would change its innovation.
    let p = Params {
        knots_per_sample: 1,
        ..Params::default()
    };
    let mut f = ChannelFilter::new(p, radio()).unwrap();
    let base = vec![100.0; 48];
    // fp = 9.5, first 6: τ_0 = −3.5 ns, u = 0.5 knots → sample j on knot j with f = 0.5.
    f.update(&cir(9.5, 6, &samples(&base)));
    let mut bumped = base.clone();
    bumped[2] = 110.0; // knot 2.5: y = 10; neighbours have y = 0 against the old h.
    f.update(&cir(9.5, 6, &samples(&bumped)));
    let h = f.mean();
    // Knots 2 and 3 each get α·0.5·2·10 = 0.5 from sample 2 and nothing from samples 1 and 3.
    assert!(
        (h[2] - 100.5).abs() < 1e-12 && (h[3] - 100.5).abs() < 1e-12,
        "{:?}",
        &h[..6]
    );
    assert_eq!((h[1], h[4]), (100.0, 100.0));
}

#[test]
fn variance_metric_is_an_exponential_average_of_the_innovation() {
    // Alternate z = 90 and 110 around h = 100: h barely moves at f = 0, so |y| ≈ 10 and
    // h̃ → 10 as 10 + (4 − 10)(1 − α̃)^k.
    let mut f = filter();
    f.update(&cir(10.0, 6, &flat(100.0, 100.0)));
    let lo = flat(90.0, 90.0);
    let hi = flat(110.0, 110.0);
    for k in 0..30 {
        f.update(&cir(10.0, 6, if k % 2 == 0 { &lo } else { &hi }));
    }
    // The mean oscillates by ±1 around 100 (gain 2α = 0.1), so |y| stays within [9, 11].
    let v = f.variance()[40];
    let expected = 10.0 + (4.0 - 10.0) * 0.9f64.powi(30);
    assert!((v - expected).abs() < 1.0, "h̃ = {v}, expected ≈ {expected}");
    assert!(
        f.variance()[41] == 4.0,
        "segments without a sample are untouched"
    );
}

/// A filter past warm-up with h̃ and h̃B set by hand, to test eq. 5.13–5.14 alone.
fn detector(var: impl Fn(usize) -> f64) -> ChannelFilter {
    let mut f = filter();
    f.accepted = 2000;
    for l in 0..160 {
        f.var[l] = var(l);
        f.var_bg[l] = 1.0;
    }
    f
}

#[test]
fn leading_edge_at_the_n_seg_boundary() {
    // β = 1.3: a segment is positive when h̃ > 1.3 (h̃B = 1). Window l ..= l + 8, N_seg = 5.
    // Four positive segments at 40, 42, 44, 46: not enough.
    let four = |l: usize| {
        if [40, 42, 44, 46].contains(&l) {
            2.0
        } else {
            1.0
        }
    };
    assert_eq!(detector(four).detect(), None);
    // A fifth at 48 = 40 + N_win: inside the window (inclusive) → detected at segment 40.
    let five = |l: usize| {
        if [40, 42, 44, 46, 48].contains(&l) {
            2.0
        } else {
            1.0
        }
    };
    let d = detector(five).detect().unwrap();
    assert_eq!(d.segments, 5);
    // τ̂_TP = τ_start + 40·Δ = −4 + 10 = 6 ns after the first path.
    assert_eq!(d.delay_ns, 6.0);
    // s̃ = 2 − 1.3 = 0.7 at the peak.
    assert!((d.peak - 0.7).abs() < 1e-12);
    // The fifth one step too far (49 = 40 + N_win + 1): no longer in 40's window; 42's window
    // (42..=50) holds only four.
    let late = |l: usize| {
        if [40, 42, 44, 46, 49].contains(&l) {
            2.0
        } else {
            1.0
        }
    };
    assert_eq!(detector(late).detect(), None);
    // Exactly β·h̃B is not above it: s̃ must be strictly positive.
    let equal = |l: usize| if (40..49).contains(&l) { 1.3 } else { 1.0 };
    assert_eq!(detector(equal).detect(), None);
    // The window must start on a positive segment: 39 negative, 40..=44 positive → 40, not 36.
    let run = |l: usize| if (40..45).contains(&l) { 2.0 } else { 1.0 };
    assert_eq!(detector(run).detect().unwrap().delay_ns, 6.0);
}

#[test]
fn multi_target_reports_later_leading_edges_after_a_quiet_gap() {
    // Knots 0.25 ns apart. Two changes: segments 40..=47 and 90..=97 (12.5 ns further).
    let two = |l: usize| {
        if (40..48).contains(&l) || (90..98).contains(&l) {
            2.0
        } else {
            1.0
        }
    };
    // Off (the thesis): the first only.
    let mut f = detector(two);
    assert_eq!(f.detect().unwrap().delay_ns, 6.0);
    assert_eq!(f.later_targets().count(), 0);
    // On: the second too, at −4 + 90·0.25 = 18.5 ns.
    let mut f = detector(two);
    f.p.extensions.multi_target.enabled = true;
    assert_eq!(f.detect().unwrap().delay_ns, 6.0);
    let later: Vec<f64> = f.later_targets().map(|d| d.delay_ns).collect();
    assert_eq!(later, vec![18.5]);
    // A second change that starts before the first window ends plus 1 ns (4 knots) of quiet is
    // the same echo: 40..=47 then 51..=58 (the window of 40 ends at 48; 49, 50 quiet only).
    let close = |l: usize| {
        if (40..48).contains(&l) || (51..59).contains(&l) {
            2.0
        } else {
            1.0
        }
    };
    let mut f = detector(close);
    f.p.extensions.multi_target.enabled = true;
    f.detect().unwrap();
    assert_eq!(f.later_targets().count(), 0);
    // `max` bounds the count: three changes, max 2 → one later edge.
    let three = |l: usize| {
        if (20..28).contains(&l) || (60..68).contains(&l) || (100..108).contains(&l) {
            2.0
        } else {
            1.0
        }
    };
    let mut f = detector(three);
    f.p.extensions.multi_target.enabled = true;
    f.detect().unwrap();
    assert_eq!(f.later_targets().count(), 1);
    f.p.extensions.multi_target.max = 3;
    f.detect().unwrap();
    assert_eq!(
        f.later_targets().map(|d| d.delay_ns).collect::<Vec<_>>(),
        vec![-4.0 + 60.0 * 0.25, -4.0 + 100.0 * 0.25]
    );
}

/// A still-person filter past warm-up: h̃B = 1 everywhere, h̃ = 2 on the `change` segments
/// (half-open ranges of segments `(from, to)`)
/// (the change test counts where h̃ > 1.3), h − h_B = +4 on the `mean` ones (the background
/// mean's test counts where |h − h_B| exceeds 3·h̃B = 3: someone stands there), CFAR off.
fn still_detector(
    mean: &[(usize, usize)],
    change: &[(usize, usize)],
    gap_ns: f64,
) -> ChannelFilter {
    still_detector_vacated(mean, &[], change, gap_ns)
}

/// [`still_detector`] with h − h_B = −4 on the `vacated` segments too (the background holds an
/// echo the mean has lost: someone left there).
fn still_detector_vacated(
    mean: &[(usize, usize)],
    vacated: &[(usize, usize)],
    change: &[(usize, usize)],
    gap_ns: f64,
) -> ChannelFilter {
    let mut p = Params::default();
    p.extensions.still_person.enabled = true;
    p.extensions.still_person.change_gap_ns = gap_ns;
    let mut f = ChannelFilter::new(p, radio()).unwrap();
    f.accepted = 2000;
    let within = |r: &[(usize, usize)], l: usize| r.iter().any(|&(lo, hi)| (lo..hi).contains(&l));
    for l in 0..160 {
        f.var[l] = if within(change, l) { 2.0 } else { 1.0 };
        f.var_bg[l] = 1.0;
        f.h[l] = 10.0;
        f.mean_bg[l] = if within(mean, l) {
            6.0
        } else if within(vacated, l) {
            14.0
        } else {
            10.0
        };
    }
    f
}

#[test]
fn a_spot_someone_left_is_passed_over_for_the_person_standing_beyond_it() {
    let first = |mean: &[(usize, usize)], vacated: &[(usize, usize)], change: &[(usize, usize)]| {
        still_detector_vacated(mean, vacated, change, 3.0)
            .detect()
            .map(|d| d.delay_ns)
    };
    // Left at 20 (1 ns), standing at 60 (11 ns), no change anywhere: the person at 11 ns.
    assert_eq!(first(&[(60, 68)], &[(20, 28)], &[]), Some(11.0));
    // Nobody beyond the vacated spot: nothing.
    assert_eq!(first(&[], &[(20, 28)], &[]), None);
    // A change at the vacated spot (someone walks there again): it stands.
    assert_eq!(first(&[(60, 68)], &[(20, 28)], &[(20, 28)]), Some(1.0));
    // Switched off: the vacated spot is the first edge.
    let mut f = still_detector_vacated(&[(60, 68)], &[(20, 28)], &[], 3.0);
    f.p.extensions.still_person.skip_vacated = false;
    assert_eq!(f.detect().map(|d| d.delay_ns), Some(1.0));
    // Half gained, half lost over one window: the sum decides (here gained, 5 against 4
    // segments of the 9): the edge stands.
    assert_eq!(first(&[(24, 29)], &[(20, 24)], &[]), Some(1.0));
}

#[test]
fn a_background_mean_edge_well_before_the_change_is_taken_for_an_imprint() {
    // Knots 0.25 ns apart: segment l's edge lies at −4 + 0.25·l ns.
    let first = |mean: &[(usize, usize)], change: &[(usize, usize)], gap| {
        let d = still_detector(mean, change, gap).detect().unwrap();
        (d.delay_ns, d.peak)
    };
    // The background mean's edge at 20 (1 ns), the change's at 60 (11 ns): 10 ns apart,
    // beyond the 3 ns gap, so the change's edge, with the change test's peak 2 − 1.3.
    let (delay, peak) = first(&[(20, 28)], &[(60, 68)], 3.0);
    assert_eq!(delay, 11.0);
    assert!((peak - 0.7).abs() < 1e-12, "peak {peak}");
    // With the gap infinite, the first edge whichever test found it, with the background
    // mean's peak |10 − 14| − 3 = 1.
    assert_eq!(first(&[(20, 28)], &[(60, 68)], f64::INFINITY), (1.0, 1.0));
    // 2 ns before the change's edge (52: 9 ns), within the gap: the earlier edge stands.
    assert_eq!(first(&[(52, 60)], &[(60, 68)], 3.0).0, 9.0);
    // Exactly 3 ns before (48: 8 ns) is not more than the gap; 3.25 ns before (47) is.
    assert_eq!(first(&[(48, 56)], &[(60, 68)], 3.0).0, 8.0);
    assert_eq!(first(&[(47, 55)], &[(60, 68)], 3.0).0, 11.0);
    // No change anywhere (a person standing still): the background mean's edge.
    assert_eq!(first(&[(20, 28)], &[], 3.0), (1.0, 1.0));
}

#[test]
fn later_edges_past_an_imprint_count_either_test() {
    let later = |mean: &[(usize, usize)], change: &[(usize, usize)]| {
        let mut f = still_detector(mean, change, 3.0);
        f.p.extensions.multi_target.enabled = true;
        let first = f.detect().unwrap().delay_ns;
        (
            first,
            f.later_targets().map(|d| d.delay_ns).collect::<Vec<_>>(),
        )
    };
    // An imprint at 20 set aside for the change at 60 (11 ns); past it, a person standing at
    // 100 (21 ns), whom only the background mean's test sees, is a later edge.
    assert_eq!(
        later(&[(20, 28), (100, 108)], &[(60, 68)]),
        (11.0, vec![21.0])
    );
    // Without a switch (the mean's edge at 52 within the gap) the same later edge.
    assert_eq!(
        later(&[(52, 60), (100, 108)], &[(60, 68)]),
        (9.0, vec![21.0])
    );
}

#[test]
fn leading_edge_window_is_truncated_at_the_last_segment() {
    // Segments 155..=159 positive: 155's window would reach 163 but stops at 159; five count.
    let tail = |l: usize| if l >= 155 { 2.0 } else { 1.0 };
    let d = detector(tail).detect().unwrap();
    assert_eq!((d.segments, d.delay_ns), (5, -4.0 + 155.0 * 0.25));
    let short = |l: usize| if l >= 156 { 2.0 } else { 1.0 };
    assert_eq!(detector(short).detect(), None);
}

#[test]
fn rule_1_rxpacc_below_half_the_preamble() {
    let mut f = filter();
    let s = flat(10.0, 100.0);
    let mut c = cir(10.0, 6, &s);
    c.rxpacc = 63; // 63 < 128 / 2
    assert_eq!(f.update(&c), Outcome::Rejected(Rejection::Rxpacc));
    assert_eq!(f.accepted(), 0, "a rejected CIR does not initialise");
    c.rxpacc = 64;
    assert_eq!(f.update(&c), Outcome::WarmingUp);
    assert_eq!(f.stats().rejected_rxpacc, 1);
}

#[test]
fn rule_2_energy_before_the_first_path() {
    // Initialised with a noise floor of 10 before the first path (h_0 = 10) and 100 after.
    let mut f = filter();
    f.update(&cir(10.0, 6, &flat(10.0, 100.0)));
    let before = f.clone();
    // Sample 1 at τ = −3 ns < −1 ns: 50 = 5·h_0 passes, 51 does not.
    let mut s = flat(10.0, 100.0);
    s[1] = Complex16::new(51, 0);
    assert_eq!(
        f.update(&cir(10.0, 6, &s)),
        Outcome::Rejected(Rejection::PreFirstPath)
    );
    assert_eq!(f.mean(), before.mean(), "a rejected CIR changes nothing");
    assert_eq!(f.variance(), before.variance());
    s[1] = Complex16::new(50, 0);
    assert_eq!(f.update(&cir(10.0, 6, &s)), Outcome::WarmingUp);
    // Sample 3 at τ = −1 ns is not *more* than 1 ns before the first path: not checked, even at
    // 150 (still within 2× the largest coefficient, so rule 3 passes too).
    let mut s = flat(10.0, 100.0);
    s[3] = Complex16::new(150, 0);
    assert_eq!(f.update(&cir(10.0, 6, &s)), Outcome::WarmingUp);
    // With a finer first-path estimate (fp = 10.015625), sample 3 sits at −1.015625 ns: checked.
    let mut f = before.clone();
    assert_eq!(
        f.update(&cir(10.015_625, 6, &s)),
        Outcome::Rejected(Rejection::PreFirstPath)
    );
}

#[test]
fn rule_3_peak_against_the_largest_coefficient() {
    let mut f = filter();
    f.update(&cir(10.0, 6, &flat(2.0, 100.0)));
    // max h = 100: a peak of 20 (= 1/5) passes, 19 fails; 200 (= 2×) passes, 201 fails.
    for (peak, ok) in [(19.0, false), (20.0, true), (200.0, true), (201.0, false)] {
        let mut g = f.clone();
        let out = g.update(&cir(10.0, 6, &flat(2.0, peak)));
        assert_eq!(
            out == Outcome::Rejected(Rejection::Amplitude),
            !ok,
            "peak {peak}: {out:?}"
        );
    }
}

#[test]
fn background_gain_switches_after_the_1000th_accepted_cir() {
    // Identical CIRs: after initialisation h equals them exactly, so y = 0 and every variance
    // metric decays by (1 − gain) per CIR on the segments that hold a sample.
    let mut f = filter();
    let s = flat(10.0, 100.0);
    let c = cir(10.0, 6, &s);
    let mut low = c;
    low.rxpacc = 10;
    let mut previous = f.background_variance()[0];
    for n in 1..=1001u64 {
        // A rejected CIR in the middle must not count towards the 1000.
        if n == 500 {
            assert_eq!(f.update(&low), Outcome::Rejected(Rejection::Rxpacc));
        }
        let out = f.update(&c);
        let bg = f.background_variance()[0];
        match n {
            1 => assert_eq!(bg, 4.0, "the initialising CIR only sets h"),
            2..=1000 => {
                assert_eq!(out, Outcome::WarmingUp, "CIR {n}");
                assert!((bg / previous - 0.9).abs() < 1e-12, "CIR {n}: gain 0.1");
            }
            _ => {
                assert_eq!(out, Outcome::NoTarget, "CIR {n} is the first to detect");
                assert!((bg / previous - 0.999).abs() < 1e-12, "CIR {n}: gain 0.001");
            }
        }
        previous = bg;
    }
    assert_eq!(f.accepted(), 1001);
}

#[test]
fn relative_rxpacc_follows_the_channel() {
    // A long-preamble radio (1024 symbols) whose RXPACC sits near 280: the fixed rule rejects
    // everything, the relative one only the collision-like drop to 100.
    let radio = Radio {
        sample_period_ns: 1.0,
        preamble_symbols: 1024,
    };
    let s = flat(10.0, 100.0);
    let mut c = cir(10.0, 6, &s);
    c.rxpacc = 280;
    let mut fixed = ChannelFilter::new(Params::default(), radio).unwrap();
    assert_eq!(fixed.update(&c), Outcome::Rejected(Rejection::Rxpacc));
    let mut p = Params::default();
    p.extensions.rxpacc_relative.enabled = true;
    let mut rel = ChannelFilter::new(p, radio).unwrap();
    for _ in 0..50 {
        assert_eq!(rel.update(&c), Outcome::WarmingUp);
    }
    c.rxpacc = 141; // above half of 280
    assert_eq!(rel.update(&c), Outcome::WarmingUp);
    c.rxpacc = 100;
    assert_eq!(rel.update(&c), Outcome::Rejected(Rejection::Rxpacc));
}

#[test]
fn state_is_a_few_kib() {
    let f = ChannelFilter::new(Params::default(), Radio::dw1000(128)).unwrap();
    // 161 + 160 + 160 coefficients and a 41-sample scratch, 8 bytes each, plus flags.
    assert!(f.state_bytes() < 5 * 1024, "{} bytes", f.state_bytes());
}

fn any_params() -> impl Strategy<Value = Params> {
    (
        any::<bool>(),
        any::<bool>(),
        any::<bool>(),
        1u32..=8,
        1u64..30,
    )
        .prop_map(|(sp, cfar, rel, m, warmup)| {
            let mut p = Params {
                knots_per_sample: m,
                warmup,
                ..Params::default()
            };
            p.extensions.still_person.enabled = sp;
            p.extensions.cfar.enabled = cfar;
            p.extensions.rxpacc_relative.enabled = rel;
            p
        })
}

fn any_samples() -> impl Strategy<Value = Vec<Complex16>> {
    let value = prop_oneof![
        Just(0i16),
        Just(i16::MIN),
        Just(i16::MAX),
        any::<i16>(),
        -200i16..200
    ];
    proptest::collection::vec(
        (value.clone(), value).prop_map(|(re, im)| Complex16::new(re, im)),
        0..80,
    )
}

proptest! {
    /// Whatever arrives — all-zero, saturated, empty, first path anywhere, absurd RXPACC — the
    /// filter neither panics nor lets a non-finite number into its state or its output.
    #[test]
    fn arbitrary_input_keeps_the_state_finite(
        params in any_params(),
        cirs in proptest::collection::vec((any::<u16>(), any::<u16>(), any::<u16>(), any_samples()), 1..60),
    ) {
        let mut f = ChannelFilter::new(params, radio()).unwrap();
        for (fp_raw, rxpacc, first_index, s) in &cirs {
            let c = Cir { fp_index: FpIndex::from_raw(*fp_raw), rxpacc: *rxpacc, first_index: *first_index, samples: s };
            if let Outcome::Target(d) = f.update(&c) {
                prop_assert!(d.delay_ns.is_finite() && d.peak.is_finite());
            }
            prop_assert!(f.mean().iter().chain(f.variance()).chain(f.background_variance()).all(|v| v.is_finite()));
        }
    }

    /// The same stream of near-identical CIRs (the common case) keeps working with every
    /// extension switched on and off.
    #[test]
    fn realistic_stream_never_panics(params in any_params(), seed in any::<u64>()) {
        let mut f = ChannelFilter::new(params, radio()).unwrap();
        let mut x = seed | 1;
        for _ in 0..200 {
            // xorshift noise on a fixed shape.
            x ^= x << 13; x ^= x >> 7; x ^= x << 17;
            let jitter = (x % 64) as f64 / 64.0;
            let s = samples(&(0..48).map(|j| if j < 4 { 10.0 } else { 100.0 + (x >> (j % 32)) as f64 % 20.0 }).collect::<Vec<_>>());
            f.update(&Cir { fp_index: fp(10.0 + jitter), rxpacc: 120, first_index: 6, samples: &s });
        }
        prop_assert!(f.mean().iter().all(|v| v.is_finite()));
    }
}

#[test]
fn constant_fraction_times_an_edge_between_segments_by_hand() {
    // h̃B = 1, so the excess h̃ − h̃B is h̃ − 1; segments 40..=48 above β·h̃B = 1.3.
    let excess = [0.5, 1.0, 2.0, 4.0, 8.0, 8.0, 4.0, 2.0, 1.0];
    let var = |l: usize| {
        1.0 + if (40..49).contains(&l) {
            excess[l - 40]
        } else {
            0.0
        }
    };
    // Off: the first positive segment, −4 + 40·0.25 = 6 ns.
    assert_eq!(detector(var).detect().unwrap().delay_ns, 6.0);
    // On, f = 0.4: the window's first largest excess is 8 (segment 44), the level 3.2; read
    // back, segment 43 (4) is above it and 42 (2) below: 42 + (3.2 − 2)/(4 − 2) = 42.6 segments,
    // −4 + 42.6·0.25 = 6.65 ns.
    let mut f = detector(var);
    f.p.extensions.constant_fraction = ConstantFraction {
        enabled: true,
        fraction: 0.4,
    };
    let d = f.detect().unwrap();
    assert!((d.delay_ns - 6.65).abs() < 1e-12, "{}", d.delay_ns);
    // The window's count and peak are those of the published test.
    assert_eq!(d.segments, 9);
    assert!((d.peak - (9.0 - 1.3)).abs() < 1e-12);
}

#[test]
fn constant_fraction_timing_does_not_depend_on_the_echo_strength() {
    // An echo's excess variance A·exp(−(l − c)²/2s²), c = 50.3 segments, s = 4 segments (1 ns),
    // on h̃B = 1: the published test's edge is where A·g first exceeds 0.3, which a strong echo
    // reaches 2–3 s before its peak and a weak one 1.5 s before.
    let (c, s) = (50.3, 4.0);
    let echo =
        move |a: f64| move |l: usize| 1.0 + a * (-(l as f64 - c).powi(2) / (2.0 * s * s)).exp();
    let threshold = |a: f64| detector(echo(a)).detect().unwrap().delay_ns;
    let constant = |a: f64| {
        let mut f = detector(echo(a));
        f.p.extensions.constant_fraction.enabled = true;
        f.detect().unwrap().delay_ns
    };
    let (weak, strong) = (1.0, 10.0);
    // Threshold crossings: c − s·√(2 ln(A/0.3)), rounded up to a segment: 45 and 40.
    assert_eq!(threshold(weak), -4.0 + 45.0 * 0.25);
    assert_eq!(threshold(strong), -4.0 + 40.0 * 0.25);
    // At half height the weak echo's edge is c − s·√(2 ln(2·g(50))) segments, g(50) the
    // largest sampled value of its window (45..=53), up to the linear interpolation's error.
    let g50 = (-(0.3f64).powi(2) / (2.0 * s * s)).exp();
    let half = c - s * (2.0 * (2.0 * g50).ln()).sqrt();
    assert!(
        (constant(weak) - (-4.0 + half * 0.25)).abs() < 0.01,
        "{}",
        constant(weak)
    );
    // Ten times the strength moves the threshold's edge by 1.25 ns, the constant fraction's
    // by less than 0.15 ns (the strong echo's window, 40..=48, ends before its peak).
    assert!((threshold(weak) - threshold(strong)).abs() > 1.2);
    assert!(
        (constant(weak) - constant(strong)).abs() < 0.15,
        "{} {}",
        constant(weak),
        constant(strong)
    );
}

#[test]
fn constant_fraction_times_a_standing_persons_edge_at_the_means_displacement() {
    // Only the background mean's test sees someone at 60..=69 (|h − h_B| = 4 > 3·h̃B): h̃ is
    // flat, so the echo's height is the mean's displacement. Off: −4 + 60·0.25 = 11 ns.
    let still = || still_detector(&[(60, 70)], &[], 3.0);
    assert_eq!(still().detect().unwrap().delay_ns, 11.0);
    // On, f = 0.5: the displacement steps 0 → 4 between segments 59 and 60, so half of it lies
    // at 59 + (2 − 0)/(4 − 0) = 59.5 segments, −4 + 59.5·0.25 = 10.875 ns.
    let mut f = still();
    f.p.extensions.constant_fraction.enabled = true;
    assert_eq!(f.detect().unwrap().delay_ns, 10.875);
    // A ramp: displacement 3.2, 3.6, 4, 5, 6, 8, 8, … from segment 60 (all above 3): the first
    // largest is 8 at 65, half of it 4 at segment 62 exactly.
    let mut f = still();
    let ramp = [3.2, 3.6, 4.0, 5.0, 6.0, 8.0];
    for l in 60..70 {
        f.mean_bg[l] = 10.0 - ramp.get(l - 60).copied().unwrap_or(8.0);
    }
    f.p.extensions.constant_fraction.enabled = true;
    assert_eq!(f.detect().unwrap().delay_ns, -4.0 + 62.0 * 0.25);
    // A window the two tests share, neither holding N_seg of it alone: left on its segment.
    let mut f = still_detector(&[(60, 63)], &[(63, 66)], 3.0);
    f.p.extensions.constant_fraction.enabled = true;
    assert_eq!(f.detect().unwrap().delay_ns, 11.0);
}
