//! Target-path updates per second on one core, at N_p = 200 (the thesis) and 2000: the thesis
//! particle filter, the default tracker, and the default tracker with hard association. Run with
//! `cargo bench -p cirrus-fusion --bench tracker`.

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]

use std::hint::black_box;
use std::time::{Duration, Instant};

use cirrus_fusion::thesis_tracker::{
    excess_delay_ns, Area, Observation, ThesisParams, ThesisTracker,
};
use cirrus_fusion::tracker::{Tracker, TrackerParams};
use cirrus_protocol::DeviceId;
use rand::SeedableRng;

const RADIOS: [[f64; 2]; 4] = [[0.4, 0.4], [4.6, 0.4], [4.6, 3.6], [0.4, 3.6]];

/// The k-th target path: 564 per second (thesis P5: 3 peers × 188 Hz) from a person walking a
/// circle, exact delays, the channels in turn.
fn observation(k: usize) -> Observation {
    let t = k as f64 / 564.0;
    let truth = [2.5 + 1.2 * (t / 1.2).cos(), 2.0 + 1.2 * (t / 1.2).sin()];
    let (a, b) = (k % 4, (k + 1 + k / 4 % 3) % 4);
    let id = |i: usize| DeviceId(u16::try_from(i).unwrap_or(u16::MAX));
    Observation {
        t,
        channel: (id(a), id(b)),
        tx: RADIOS[a],
        rx: RADIOS[b],
        delay_ns: excess_delay_ns(RADIOS[a], RADIOS[b], truth),
    }
}

/// Updates to time: fewer under `cargo test`'s quick run, fewer at more particles.
fn updates(quick: bool, particles: usize) -> usize {
    if quick {
        2_000
    } else {
        200_000 / (particles / 200)
    }
}

fn main() {
    let quick = !std::env::args().any(|a| a == "--bench");
    let area = Area {
        min: [0.0, 0.0],
        max: [5.0, 4.0],
    };
    println!(
        "thesis tracker, one core, 4 radios, a person on a circle, one target path per update:"
    );
    for particles in [200usize, 2000] {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        let mut tracker = ThesisTracker::new(
            ThesisParams {
                particles,
                ..ThesisParams::default()
            },
            area,
            &mut rng,
        );
        let n = updates(quick, particles);
        let start = Instant::now();
        for k in 0..n {
            let o = observation(k);
            black_box(tracker.update(&o, &mut rng));
        }
        let rate = n as f64 / start.elapsed().as_secs_f64();
        println!(
            "  N_p = {particles:>4}: {:>9.0} updates/s ({:.1} µs each)",
            rate,
            1e6 / rate
        );
    }
    // The default is soft association; hard association (`soft_association = 0`) is timed in
    // the same run so the two compare on the same machine load.
    for (name, soft) in [
        ("default tracker", 1.0),
        ("default tracker, hard association", 0.0),
    ] {
        println!("{name} (one person tracked, the searcher idle), same stream:");
        for particles in [200usize, 2000] {
            let rate = default_rate(quick, particles, soft, area);
            println!(
                "  N_p = {particles:>4}: {:>9.0} updates/s ({:.1} µs each)",
                rate,
                1e6 / rate
            );
        }
    }
}

/// Updates per second of the default tracker with this share of soft association, once the
/// person is found: the first 5000 target paths (searcher and birth) are not timed.
fn default_rate(quick: bool, particles: usize, soft: f64, area: Area) -> f64 {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
    let mut tracker = Tracker::new(
        TrackerParams {
            particles,
            soft_association: soft,
            ..TrackerParams::default()
        },
        area.into(),
        &mut rng,
    );
    let n = updates(quick, particles);
    let mut timed = Duration::ZERO;
    for k in 0..n + 5_000 {
        let o = observation(k);
        let start = Instant::now();
        black_box(tracker.update(&o, &mut rng));
        if k >= 5_000 {
            timed += start.elapsed();
        }
    }
    assert_eq!(tracker.tracks().len(), 1, "the walker is tracked, once");
    n as f64 / timed.as_secs_f64()
}
