//! Throughput of the CIR target-path filter: updates per second on one core, and bytes of state
//! per channel. Run with `cargo bench -p cirrus-edge --bench cir_filter`.
//!
//! The input is a stream of DW1000-like CIRs (a first path, three static echoes, a fluctuating
//! target echo, noise; the first-path index moving on its 1/64 grid), generated once up front so
//! that only the filter is timed. Each filter is run past its 1000-CIR warm-up first, so the
//! figures include leading-edge detection on every update. (The target echo stays at one delay,
//! so the background variance absorbs it within a few thousand CIRs and most timed updates scan
//! all 160 segments without finding a target: the worst case for detection.)

// Printing the figures is this program's purpose; the casts build i16 samples and a u16 index
// from values in range by construction.
#![allow(
    clippy::print_stdout,
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss
)]

use std::hint::black_box;
use std::time::Instant;

use cirrus_edge::cir_filter::{ChannelFilter, Cir, Outcome, Params, Radio};
use cirrus_protocol::link::{Complex16, FpIndex};

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn uniform(&mut self) -> f64 {
        (self.next() >> 11) as f64 / (1u64 << 53) as f64
    }
}

struct Stream {
    fp: Vec<FpIndex>,
    first: Vec<u16>,
    samples: Vec<Vec<Complex16>>,
}

fn stream(n: usize, len: usize, target_amplitude: f64, rng: &mut Rng) -> Stream {
    let pulse = |t: f64| (-t * t / (2.0 * 0.8 * 0.8)).exp();
    let mut s = Stream {
        fp: Vec::new(),
        first: Vec::new(),
        samples: Vec::new(),
    };
    for _ in 0..n {
        let true_fp = 745.0 + rng.uniform();
        let fp = FpIndex::from_samples(true_fp).unwrap();
        let first = (true_fp.floor() as u16) - 4;
        let phase = rng.uniform() * std::f64::consts::TAU;
        let target = target_amplitude * (0.5 + rng.uniform());
        let cir: Vec<Complex16> = (0..len)
            .map(|k| {
                // The chip's first-path index marks the leading edge: the direct pulse peaks
                // about 1.5 ns later.
                let tau = (f64::from(first) + k as f64 - true_fp) * 1.0016 - 1.5;
                let re = 1000.0 * pulse(tau)
                    + 400.0 * pulse(tau - 6.0)
                    + 300.0 * pulse(tau - 15.0)
                    + target * phase.cos() * pulse(tau - 10.0)
                    + 40.0 * (rng.uniform() - 0.5);
                let im = target * phase.sin() * pulse(tau - 10.0) + 40.0 * (rng.uniform() - 0.5);
                Complex16::new(re as i16, im as i16)
            })
            .collect();
        s.fp.push(fp);
        s.first.push(first);
        s.samples.push(cir);
    }
    s
}

fn bench(len: usize, rounds: usize) -> (f64, usize, u64) {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    // Warm up on an empty room, then time a room with a person moving in it.
    let empty = stream(2000, len, 0.0, &mut rng);
    let s = stream(4096, len, 150.0, &mut rng);
    let mut filter = ChannelFilter::new(Params::default(), Radio::dw1000(128)).unwrap();
    for i in 0..2000 {
        let c = Cir {
            fp_index: empty.fp[i],
            rxpacc: 120,
            first_index: empty.first[i],
            samples: &empty.samples[i],
        };
        filter.update(&c);
    }
    let cir = |i: usize| Cir {
        fp_index: s.fp[i],
        rxpacc: 120,
        first_index: s.first[i],
        samples: &s.samples[i],
    };
    let mut best = 0.0f64;
    let mut detections = 0;
    for _ in 0..rounds {
        let n = 400_000;
        let start = Instant::now();
        for i in 0..n {
            if let Outcome::Target(_) = black_box(filter.update(black_box(&cir(i % s.fp.len())))) {
                detections += 1;
            }
        }
        best = best.max(n as f64 / start.elapsed().as_secs_f64());
    }
    let st = filter.stats();
    // The stream must exercise the whole filter, not stop at an outlier rule.
    let rejected = st.rejected_rxpacc
        + st.rejected_pre_first_path
        + st.rejected_amplitude
        + st.rejected_out_of_window;
    assert!(rejected * 1000 < st.cirs, "{st:?}");
    (best, filter.state_bytes(), detections)
}

fn main() {
    // `cargo test --benches` runs this with `--bench` absent: keep that quick.
    let rounds = if std::env::args().any(|a| a == "--bench") {
        7
    } else {
        1
    };
    println!("CIR filter, thesis parameters (Table 1), one core, best of {rounds}:");
    for len in [40, 64] {
        let (rate, bytes, det) = bench(len, rounds);
        println!(
            "  {len:>2}-sample windows: {:>5.2} M updates/s, {bytes} bytes of state per channel ({:.2}% of updates detected a target)",
            rate / 1e6,
            100.0 * det as f64 / (rounds as f64 * 400_000.0)
        );
    }
}
