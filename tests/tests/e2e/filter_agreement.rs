//! The edge node's CIR filter against an independent implementation of thesis P5 §4
//! (`reference_filter.rs`, written from the thesis text and the readings of the issue without
//! seeing the edge node's code): with the published parameters they must agree outcome by
//! outcome — every rejection, every detection and its delay — on the same CIRs.

use cirrus_edge::cir_filter::{ChannelFilter, Cir, Outcome, Params, Radio, Rejection};
use cirrus_protocol::capture::{self, OnBadLine, Record};
use cirrus_protocol::DW1000_SAMPLE_PERIOD_NS;

use super::data;
use cirrus_tests::reference_filter::{RefCir, RefFilter, RefOutcome, RefParams};
use cirrus_tests::synthetic::{script, Channel};

fn same(ours: &Outcome, theirs: &RefOutcome) -> bool {
    match (ours, theirs) {
        (Outcome::Rejected(Rejection::Rxpacc), RefOutcome::RejectedRxpacc)
        | (Outcome::Rejected(Rejection::PreFirstPath), RefOutcome::RejectedPreFirstPath)
        | (Outcome::Rejected(Rejection::Amplitude), RefOutcome::RejectedAmplitude)
        | (Outcome::Rejected(Rejection::OutOfWindow), RefOutcome::NoSamples)
        | (Outcome::WarmingUp, RefOutcome::WarmingUp)
        | (Outcome::NoTarget, RefOutcome::NoTarget) => true,
        (Outcome::Target(d), RefOutcome::Target { tp_ns, segments }) => {
            (d.delay_ns - tp_ns).abs() < 1e-9 && usize::from(d.segments) == *segments
        }
        _ => false,
    }
}

struct Tally {
    cirs: usize,
    detections: usize,
    rejections: usize,
}

/// Run both over the CIRs and fail on the first disagreement.
fn agree<'a>(
    params: Params,
    reference: RefParams,
    radio: Radio,
    cirs: impl Iterator<Item = Cir<'a>>,
) -> Tally {
    let mut ours = ChannelFilter::new(params, radio).unwrap();
    let mut theirs = RefFilter::new(reference);
    let mut t = Tally {
        cirs: 0,
        detections: 0,
        rejections: 0,
    };
    for (n, c) in cirs.enumerate() {
        let samples: Vec<(i16, i16)> = c.samples.iter().map(|z| (z.re, z.im)).collect();
        let r = RefCir {
            fp_index: c.fp_index.to_samples(),
            rxpacc: u32::from(c.rxpacc),
            first_index: u32::from(c.first_index),
            samples: &samples,
        };
        let a = ours.update(&c);
        let b = theirs.update(&r);
        assert!(
            same(&a, &b),
            "CIR {n}: edge node says {a:?}, reference says {b:?}"
        );
        t.cirs += 1;
        t.detections += usize::from(matches!(a, Outcome::Target(_)));
        t.rejections += usize::from(matches!(a, Outcome::Rejected(_)));
    }
    t
}

#[test]
fn agree_on_a_walking_person() {
    // 1200 CIRs of empty room (warm-up is 1000), 3000 walking, 800 standing.
    let radio = Radio::dw1000(128);
    let mut ch = Channel::room(1);
    let cirs: Vec<_> = script(1200, 3000, 800)
        .into_iter()
        .map(|p| ch.next(p))
        .collect();
    let t = agree(
        Params::default(),
        RefParams::thesis(DW1000_SAMPLE_PERIOD_NS, 128),
        radio,
        cirs.iter().map(|c| c.as_cir()),
    );
    // The comparison only means something if both filters detected plenty.
    assert!(
        t.detections > 1000,
        "{} detections in {} CIRs",
        t.detections,
        t.cirs
    );
}

#[test]
fn agree_on_corrupted_cirs() {
    // Every outlier rule must fire on the same CIRs: short accumulations, late first paths
    // (energy before the reported index), collisions that double the amplitude or cut it.
    let radio = Radio::dw1000(128);
    let mut ch = Channel::room(2);
    let mut cirs: Vec<_> = script(1100, 1500, 0)
        .into_iter()
        .map(|p| ch.next(p))
        .collect();
    for (n, c) in cirs.iter_mut().enumerate() {
        match n % 37 {
            3 => c.rxpacc = 40,
            // The chip detected the first path 3 samples late.
            5 => c.fp_index = cirrus_protocol::link::FpIndex::from_raw(c.fp_index.raw() + 3 * 64),
            7 => c.samples.iter_mut().for_each(|z| {
                *z = cirrus_protocol::link::Complex16::new(
                    z.re.saturating_mul(3),
                    z.im.saturating_mul(3),
                )
            }),
            11 => c
                .samples
                .iter_mut()
                .for_each(|z| *z = cirrus_protocol::link::Complex16::new(z.re / 8, z.im / 8)),
            13 => c.first_index += 60, // the window misses the first path entirely
            _ => {}
        }
    }
    let t = agree(
        Params::default(),
        RefParams::thesis(DW1000_SAMPLE_PERIOD_NS, 128),
        radio,
        cirs.iter().map(|c| c.as_cir()),
    );
    assert!(
        t.rejections > 4 * t.cirs / 37,
        "{} rejections",
        t.rejections
    );
    assert!(t.detections > 100);
}

#[test]
fn agree_on_real_recordings() {
    // Kolakowski et al. (CC BY 4.0): full 1016-sample accumulators of a long-preamble radio.
    // Their RXPACC (≈ 260–445) sits below half of the 1024-symbol preamble, so both filters are
    // told the preamble is 512 symbols to get past rule 1; warm-up is shortened to 50 CIRs so
    // that detection runs on these short files.
    for file in [
        "kolakowski2018/los-file1.jsonl",
        "kolakowski2018/ndp-nlos-file3.jsonl",
        "kolakowski2018/nlos-file6.jsonl",
    ] {
        let text = std::fs::read_to_string(data(file)).unwrap();
        let c = capture::read_str(&text, OnBadLine::Stop).unwrap();
        let radio = Radio {
            sample_period_ns: c.header.sample_period_ns,
            preamble_symbols: 512,
        };
        let params = Params {
            warmup: 50,
            ..Params::default()
        };
        let reference = RefParams {
            warmup: 50,
            ..RefParams::thesis(c.header.sample_period_ns, 512)
        };
        let cirs = c.records.iter().filter_map(|r| match r {
            Record::Cir(r) => Some(Cir::from(r)),
            _ => None,
        });
        let t = agree(params, reference, radio, cirs);
        assert!(t.cirs > 100, "{file}");
    }
}
