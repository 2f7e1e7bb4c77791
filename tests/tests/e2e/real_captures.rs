//! Real DW1000 recordings (Kolakowski et al., "UWB CIRs 2018", CC BY 4.0; see
//! `tests/data/kolakowski2018/README.md`) read through the capture reader, checked against what
//! the recording is known to hold and against the physics of a first path, then written back
//! and read again.

use cirrus_protocol::capture::{self, CaptureWriter, OnBadLine, Record};
use cirrus_protocol::DW1000_SAMPLE_PERIOD_NS;

use super::data;

struct Expect {
    file: &'static str,
    cirs: usize,
    ranges: usize,
}

/// Counts from the dataset's README table.
const FILES: [Expect; 3] = [
    Expect {
        file: "kolakowski2018/los-file1.jsonl",
        cirs: 252,
        ranges: 126,
    },
    Expect {
        file: "kolakowski2018/ndp-nlos-file3.jsonl",
        cirs: 278,
        ranges: 139,
    },
    Expect {
        file: "kolakowski2018/nlos-file6.jsonl",
        cirs: 108,
        ranges: 54,
    },
];

fn read(file: &str) -> (String, capture::Capture) {
    let text = std::fs::read_to_string(data(file)).unwrap();
    let c = capture::read_str(&text, OnBadLine::Stop).unwrap_or_else(|e| panic!("{file}: {e}"));
    (text, c)
}

#[test]
fn every_line_reads_and_counts_match_the_dataset() {
    for e in FILES {
        let (_, c) = read(e.file);
        assert!(c.bad_lines.is_empty() && c.unknown.is_empty());
        let cirs = c
            .records
            .iter()
            .filter(|r| matches!(r, Record::Cir(_)))
            .count();
        let ranges = c
            .records
            .iter()
            .filter(|r| matches!(r, Record::Range(_)))
            .count();
        assert_eq!((cirs, ranges), (e.cirs, e.ranges), "{}", e.file);
        // Channel 2, PRF 64 MHz, preamble 1024: DW1000 timing.
        assert_eq!(c.header.radio, "dw1000");
        assert_eq!(c.header.preamble_symbols, 1024);
        assert!((c.header.sample_period_ns - DW1000_SAMPLE_PERIOD_NS).abs() < 1e-9);
    }
}

#[test]
fn first_paths_look_like_first_paths() {
    // Independent of our code: in a DW1000 accumulator dump the strongest sample follows the
    // chip's first-path index by a few samples (the pulse is ≈ 2 ns wide; in NLOS a later path
    // may dominate, but within ≈ 10 ns here), and the samples well before it are noise, far
    // weaker than the peak. Swapped I/Q, misaligned sample indices or a mis-scaled fp_index
    // would break one of these.
    for e in FILES {
        let (_, c) = read(e.file);
        for r in &c.records {
            let Record::Cir(cir) = r else { continue };
            assert_eq!(cir.samples.len(), 1016, "a full 64 MHz-PRF accumulator");
            assert_eq!(cir.first_index, 0);
            let mag: Vec<f64> = cir
                .samples
                .iter()
                .map(|z| f64::from(z.norm_sqr()).sqrt())
                .collect();
            let (peak_at, peak) =
                mag.iter()
                    .copied()
                    .enumerate()
                    .fold((0, 0.0), |a, (i, m)| if m > a.1 { (i, m) } else { a });
            let fp = cir.fp_index.to_samples();
            let lead = peak_at as f64 - fp;
            assert!(
                (-1.0..=10.0).contains(&lead),
                "{}: peak {peak_at} vs first path {fp}",
                e.file
            );
            let noise_end = usize::from(cir.fp_index.raw() / 64).saturating_sub(20);
            let noise = mag[..noise_end].iter().sum::<f64>() / noise_end as f64;
            assert!(
                peak > 10.0 * noise,
                "{}: peak {peak} vs noise {noise}",
                e.file
            );
        }
    }
}

#[test]
fn ranges_agree_with_each_other() {
    // One static pair per file: every range within a few decimetres of the file's median.
    for e in FILES {
        let (_, c) = read(e.file);
        let mut r: Vec<f64> = c
            .records
            .iter()
            .filter_map(|r| match r {
                Record::Range(r) => Some(r.range_m),
                _ => None,
            })
            .collect();
        r.sort_by(f64::total_cmp);
        let median = r[r.len() / 2];
        assert!((1.0..10.0).contains(&median), "{}: {median}", e.file);
        assert!(r.iter().all(|x| (x - median).abs() < 0.3), "{}", e.file);
    }
}

#[test]
fn write_then_read_gives_the_same_capture() {
    for e in FILES {
        let (_, c) = read(e.file);
        let (mut w, mut text) = CaptureWriter::new(&c.header).unwrap();
        text.push('\n');
        for r in &c.records {
            text.push_str(&w.record(r).unwrap());
            text.push('\n');
        }
        let back = capture::read_str(&text, OnBadLine::Stop).unwrap();
        assert_eq!(back, c, "{}", e.file);
        // Our writer is compact and exact: its fp_index values lie on the 1/64 grid.
        assert!(text.lines().count() == c.records.len() + 1);
    }
}

#[test]
fn relative_rxpacc_rule_suits_a_long_preamble_radio() {
    use cirrus_edge::cir_filter::{ChannelFilter, Cir, Outcome, Params, Radio, Rejection};
    // These radios accumulated ≈ 260–445 of 1024 preamble symbols: the published rule (half
    // the preamble) rejects every CIR; judged against the channel's own typical RXPACC they
    // pass.
    for e in FILES {
        let (_, c) = read(e.file);
        let radio = Radio {
            sample_period_ns: c.header.sample_period_ns,
            preamble_symbols: c.header.preamble_symbols,
        };
        let mut relative = Params::default();
        relative.extensions.rxpacc_relative.enabled = true;
        let mut thesis = ChannelFilter::new(Params::default(), radio).unwrap();
        let mut ours = ChannelFilter::new(relative, radio).unwrap();
        let (mut n, mut thesis_rxpacc, mut ours_rxpacc) = (0, 0, 0);
        for r in &c.records {
            let Record::Cir(r) = r else { continue };
            let cir = Cir::from(r);
            n += 1;
            thesis_rxpacc +=
                usize::from(thesis.update(&cir) == Outcome::Rejected(Rejection::Rxpacc));
            ours_rxpacc += usize::from(ours.update(&cir) == Outcome::Rejected(Rejection::Rxpacc));
        }
        assert_eq!(thesis_rxpacc, n, "{}", e.file);
        assert!(
            ours_rxpacc * 20 < n,
            "{}: {ours_rxpacc} of {n} rejected",
            e.file
        );
    }
}
