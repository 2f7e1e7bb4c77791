//! Angle of arrival on the simulated robot vacuum (edge-node/scenes/vacuum-tag.toml, whose
//! tag antenna shapes the first pulse by the angle of arrival, thesis P3/P4):
//! `cargo bench -p cirrus-tests --bench aoa`.
//!
//! Simulates four captures (scene seeds 21–24, 40 s each), trains the thesis' network
//! (800-400-400, batch 2000, Adam, dropout 0.1, early stop) on the first three with ground-truth
//! labels and again with fused labels (range + odometry filter, P4 §6.3), and scores both on
//! the fourth: MAP errors below 15° from one and from ten CIRs, calibration; training time and
//! speed; inference time per CIR. Then runs the tag filter (N = 1000) on the held-out capture
//! with each process model and update set, scoring position and heading RMSE after 10 s.
//!
//! `CIRRUS_AOA_SECONDS` changes the capture length (default 40), `CIRRUS_AOA_HIDDEN` (e.g.
//! `128,128`) the network, `CIRRUS_AOA_EPOCHS` the epochs at most (default 30; training stops
//! earlier when the validation loss stops falling). `CIRRUS_HELD_PATH=reversed` drives the
//! held-out capture's vacuum round its path the other way (without it, it retraces the
//! training captures' path: the tag's motion does not depend on the seed).

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]

use std::collections::BTreeMap;
use std::time::Instant;

use cirrus_fusion::aoa::data::{label, tag_cirs, PoseTrack, TagCir};
use cirrus_fusion::aoa::eval::score;
use cirrus_fusion::aoa::fused::{fused_poses, track_capture, FusedParams, TrackSetup};
use cirrus_fusion::aoa::train::Sample;
use cirrus_fusion::tag_tracker::{wrap_pi, Process, TagParams};
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{held_out, hidden_layers, simulate_tags, train_aoa};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

const TAG: DeviceId = DeviceId(9);

/// Seeds 21–23 train, seed 24 is held out (`CIRRUS_HELD_PATH=reversed` drives it the other
/// way round, `cirrus_tests::pipeline::held_out`).
fn simulate(seconds: f64, seed: u64) -> (Capture, BTreeMap<DeviceId, PoseTrack>) {
    if seed == 24 {
        cirrus_fusion::aoa::data::simulate(held_out("vacuum-tag.toml", seed), seconds)
            .expect("a valid scene")
    } else {
        simulate_tags("vacuum-tag.toml", seconds, seed)
    }
}

fn labelled(c: &Capture, poses: &BTreeMap<DeviceId, PoseTrack>) -> Vec<(TagCir, Sample)> {
    let (cirs, _) = tag_cirs(c, &[TAG]).expect("surveyed anchors");
    label(&cirs, poses, 0.1)
}

fn main() {
    let seconds: f64 = std::env::var("CIRRUS_AOA_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(40.0);
    let (hidden, layers) = hidden_layers();
    let max_epochs: usize = std::env::var("CIRRUS_AOA_EPOCHS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(30);
    let sets: Vec<(Capture, BTreeMap<DeviceId, PoseTrack>)> =
        (21..25).map(|seed| simulate(seconds, seed)).collect();
    let (held, held_truth) = &sets[3];
    let test = labelled(held, held_truth);
    let truth_train: Vec<Sample> = sets[..3]
        .iter()
        .flat_map(|(c, t)| labelled(c, t).into_iter().map(|(_, s)| s))
        .collect();
    let mut fused_rng = Pcg64Mcg::seed_from_u64(7);
    let fused_train: Vec<Sample> = sets[..3]
        .iter()
        .flat_map(|(c, _)| {
            let track =
                fused_poses(c, TAG, &FusedParams::default(), &mut fused_rng).expect("anchors");
            let poses = BTreeMap::from([(TAG, track)]);
            labelled(c, &poses).into_iter().map(|(_, s)| s)
        })
        .collect();
    println!(
        "vacuum-tag, {seconds} s per capture: train on seeds 21-23 ({} truth-labelled / {} fused-labelled CIRs), score on seed 24 ({} CIRs); network 20-{}-256",
        truth_train.len(),
        fused_train.len(),
        test.len(),
        layers
    );
    println!();
    println!("at most {max_epochs} epochs");
    println!();
    println!("| labels | % < 15° one CIR | % < 15° ten CIRs | median error | calibration error (ECE) | training | samples/s |");
    println!("|---|---|---|---|---|---|---|");
    let mut nets = Vec::new();
    for (name, data) in [("truth", &truth_train), ("fused", &fused_train)] {
        eprintln!("training on {name} labels");
        let (net, secs, rate) =
            train_aoa(data, &hidden, max_epochs, name, "vacuum-tag seeds 21-23");
        let s = score(&net, &test).expect("scores");
        println!(
            "| {name} | {:.1} % | {:.1} % | {:.1}° | {:.3} | {:.0} s, {} epochs | {:.0} |",
            100.0 * s.below_15_single,
            100.0 * s.below_15_ten,
            s.median_error_deg,
            s.ece,
            secs,
            net.meta.training.epochs,
            rate
        );
        nets.push(net);
    }

    // Inference cost per CIR: one at a time (as the live service) and batched.
    let rows: Vec<_> = test.iter().take(2000).map(|(_, s)| s.features).collect();
    let t = Instant::now();
    for r in rows.iter().take(500) {
        let _ = nets[0].predict(std::slice::from_ref(r)).expect("inference");
    }
    let single_us = t.elapsed().as_secs_f64() * 1e6 / 500.0;
    let t = Instant::now();
    let _ = nets[0].predict(&rows).expect("inference");
    let batch_us = t.elapsed().as_secs_f64() * 1e6 / rows.len() as f64;
    println!();
    println!("inference: {single_us:.0} µs per CIR one at a time, {batch_us:.1} µs per CIR in batches of {}", rows.len());

    // The tag filter on the held-out capture, with each network.
    println!();
    println!("tag filter, N = 1000, held-out capture, RMSE after 10 s (position / heading):");
    println!();
    println!("| network | process | AOA likelihood | AOA only | range only | AOA + range |");
    println!("|---|---|---|---|---|---|");
    let truth = &held_truth[&TAG];
    for (net, net_name) in nets.iter().zip(["truth-trained", "fused-trained"]) {
        for process in [Process::RandomWalk, Process::Odometry] {
            // The thesis' filter (every likelihood as is, resampled after every update); tempered
            // by a fixed exponent κ per CIR; and the default: 10 full updates' worth of AOA
            // evidence a second however many CIRs arrive, each distribution mixed with 30 % of a
            // uniform one; the last two resampled when the effective size halves.
            for (label, kappa, evidence, floor, resample) in [
                ("thesis (κ = 1)", 1.0, None, 0.0, 1.0),
                ("κ = 0.1 per CIR", 0.1, None, 0.0, 0.5),
                (
                    "10 Hz of evidence, 30 % floor (default)",
                    1.0,
                    Some(10.0),
                    0.3,
                    0.5,
                ),
            ] {
                let mut cells = Vec::new();
                for (aoa, range) in [(true, false), (false, true), (true, true)] {
                    let p = TagParams {
                        process,
                        use_aoa: aoa,
                        use_range: range,
                        aoa_tempering: kappa,
                        aoa_evidence_hz: evidence,
                        aoa_floor: floor,
                        resample_below: resample,
                        ..TagParams::thesis()
                    };
                    let (mut se_p, mut se_h, mut n) = (0.0, 0.0, 0usize);
                    let mut rng = Pcg64Mcg::seed_from_u64(3);
                    let setup = TrackSetup {
                        net: aoa.then_some(net),
                        ..TrackSetup::new(p)
                    };
                    track_capture(held, TAG, &setup, &mut rng, |e| {
                        if e.t < 10.0 {
                            return;
                        }
                        if let Some(q) = truth.at(e.t, 0.1) {
                            se_p += (e.x - q[0]).powi(2) + (e.y - q[1]).powi(2);
                            se_h += wrap_pi(e.heading - q[2]).powi(2);
                            n += 1;
                        }
                    })
                    .expect("anchors");
                    let n = n.max(1) as f64;
                    cells.push(format!(
                        "{:.3} m / {:.1}°",
                        (se_p / n).sqrt(),
                        (se_h / n).sqrt().to_degrees()
                    ));
                }
                let name = match process {
                    Process::RandomWalk => "random walk",
                    Process::Odometry => "odometry",
                };
                println!("| {net_name} | {name} | {label} | {} |", cells.join(" | "));
            }
        }
    }
}
