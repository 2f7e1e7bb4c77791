//! Angle of arrival for a tag whose only motion sensor is an IMU, on the simulated hand-held
//! tag (edge-node/scenes/hand-held-tag.toml: the tag held level and turned about its walking
//! direction, its antenna shaping the first pulse by the angle of arrival, a 200 Hz IMU with
//! biases): `cargo bench -p cirrus-tests --bench aoa_imu`.
//!
//! Simulates three training captures (scene seeds 71–73, `CIRRUS_AOA_SECONDS` each, default
//! 40 s) and two held-out ones (seeds 81, 82, 60 s). Trains the thesis' network on the
//! training captures twice: with ground-truth labels, and with fused labels — the range + IMU
//! filter's settled estimates (`aoa::fused::imu_fused_poses`, thesis P4 §6.3 with the IMU in
//! the odometry's place). Scores both on the held-out captures, then runs the range + IMU
//! filter over them without AOA and with each network: RMSE of position and heading after
//! 10 s, and over the first 10 s (the start, where ranges alone do not show the heading).
//! `CIRRUS_AOA_HIDDEN` (e.g. `128,128`) changes the network, `CIRRUS_AOA_EPOCHS` the epochs
//! at most (default 30), `CIRRUS_AOA_EVIDENCE` the filter's AOA evidence per second (default
//! 10). With `CIRRUS_AOA_NETS=DIR` the networks are saved there, and loaded instead of
//! trained when they are there (their training time then shows as 0 s). `CIRRUS_AOA_LABELS=truth`
//! trains only on ground truth; `CIRRUS_SWAY_RAD` and `CIRRUS_TAG_SPEED` change the tag's
//! turning about its walking direction (rad) and its speed (m/s) in every capture (what the
//! network's score depends on, docs/aoa.md); `CIRRUS_HELD_PATH=reversed` walks the held-out
//! captures' tag round its path the other way.

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]
#![allow(clippy::cast_precision_loss)] // counts

use std::collections::BTreeMap;
use std::time::Instant;

use cirrus_edge::sim::Scene;
use cirrus_fusion::aoa::data::{angle_of, label, tag_cirs, PoseTrack, TagCir};
use cirrus_fusion::aoa::dist::angle_error;
use cirrus_fusion::aoa::eval::score;
use cirrus_fusion::aoa::fused::{imu_fused_poses, FusedParams};
use cirrus_fusion::aoa::model::AoaNet;
use cirrus_fusion::aoa::train::Sample;
use cirrus_fusion::imu_tag_filter::{track_capture, ImuFilterParams, ImuTrackSetup};
use cirrus_fusion::tag_tracker::wrap_pi;
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{env_or, held_out, hidden_layers, median, scene, train_aoa};

const TAG: DeviceId = DeviceId(9);
const TAG_HEIGHT_M: f64 = 1.0;
const SCENE: &str = "hand-held-tag.toml";

type Set = (Capture, BTreeMap<DeviceId, PoseTrack>);

/// `seconds` of the hand-held scene with `seed` (a held-out capture's as
/// `cirrus_tests::pipeline::held_out` makes it when `held`), its tag's sway and speed as
/// `CIRRUS_SWAY_RAD` and `CIRRUS_TAG_SPEED` say.
fn hand_held(seconds: f64, seed: u64, held: bool) -> Set {
    let mut sc = if held {
        held_out(SCENE, seed)
    } else {
        Scene {
            seed,
            ..scene(SCENE)
        }
    };
    for t in &mut sc.tags {
        t.sway_rad = env_or("CIRRUS_SWAY_RAD", t.sway_rad);
        t.speed = env_or("CIRRUS_TAG_SPEED", t.speed);
    }
    cirrus_fusion::aoa::data::simulate(sc, seconds).expect("a valid scene")
}

fn labelled(c: &Capture, poses: &BTreeMap<DeviceId, PoseTrack>) -> Vec<(TagCir, Sample)> {
    let (cirs, _) = tag_cirs(c, &[TAG]).expect("surveyed anchors");
    label(&cirs, poses, 0.1)
}

/// RMSE (position m, heading °) of the filter's estimates before and after 10 s from the
/// capture's start, over `held`, and the seconds the runs took.
fn filter_rmse(held: &[Set], setup: &ImuTrackSetup<'_>) -> ((f64, f64), (f64, f64), f64) {
    let mut sums = [[0.0; 3]; 2];
    let t = Instant::now();
    for (c, truth) in held {
        let t0 = c
            .records
            .first()
            .map_or(0.0, cirrus_protocol::capture::Record::t);
        let truth = &truth[&TAG];
        track_capture(c, TAG, setup, |e| {
            if let Some(q) = truth.at(e.t, 0.1) {
                let s = &mut sums[usize::from(e.t - t0 >= 10.0)];
                s[0] += (e.x - q[0]).powi(2) + (e.y - q[1]).powi(2);
                s[1] += wrap_pi(e.heading - q[2]).powi(2);
                s[2] += 1.0;
            }
        })
        .expect("surveyed anchors");
    }
    let rmse = |s: [f64; 3]| {
        let n = s[2].max(1.0);
        ((s[0] / n).sqrt(), (s[1] / n).sqrt().to_degrees())
    };
    (rmse(sums[0]), rmse(sums[1]), t.elapsed().as_secs_f64())
}

fn main() {
    let seconds: f64 = env_or("CIRRUS_AOA_SECONDS", 40.0);
    let (hidden, layers) = hidden_layers();
    let max_epochs: usize = env_or("CIRRUS_AOA_EPOCHS", 30);
    let evidence: f64 = env_or("CIRRUS_AOA_EVIDENCE", 10.0);
    let labels = std::env::var("CIRRUS_AOA_LABELS").unwrap_or_else(|_| "truth,fused".into());
    let train_sets: Vec<Set> = (71..=73)
        .map(|seed| hand_held(seconds, seed, false))
        .collect();
    let held: Vec<Set> = [81, 82]
        .into_iter()
        .map(|seed| hand_held(60.0, seed, true))
        .collect();
    let test: Vec<(TagCir, Sample)> = held.iter().flat_map(|(c, t)| labelled(c, t)).collect();
    let truth_train: Vec<Sample> = train_sets
        .iter()
        .flat_map(|(c, t)| labelled(c, t).into_iter().map(|(_, s)| s))
        .collect();
    // Fused labels: the range + IMU filter's settled estimates, no AOA, no model.
    let fused = FusedParams {
        tag_height_m: TAG_HEIGHT_M,
        ..FusedParams::default()
    };
    let mut label_errors = Vec::new();
    let fused_train: Vec<Sample> = train_sets
        .iter()
        .filter(|_| labels.contains("fused"))
        .flat_map(|(c, truth)| {
            let track = imu_fused_poses(c, TAG, &fused).expect("surveyed anchors");
            let poses = BTreeMap::from([(TAG, track)]);
            let out = labelled(c, &poses);
            for (cir, s) in &out {
                if let Some(q) = truth[&TAG].at(cir.t, 0.1) {
                    label_errors.push(angle_error(s.angle, angle_of(q, cir.anchor)).to_degrees());
                }
            }
            out.into_iter().map(|(_, s)| s)
        })
        .collect();
    let within_5 =
        label_errors.iter().filter(|e| **e < 5.0).count() as f64 / label_errors.len().max(1) as f64;
    println!(
        "hand-held-tag, {seconds} s per training capture: seeds 71-73 ({} truth-labelled / {} fused-labelled CIRs), held out seeds 81, 82 (60 s, {} CIRs); network 20-{}-256, at most {max_epochs} epochs",
        truth_train.len(),
        fused_train.len(),
        test.len(),
        layers
    );
    println!(
        "fused labels against the truth: median error {:.2}°, {:.1} % within 5°",
        median(label_errors),
        100.0 * within_5
    );
    println!();
    println!("| labels | % < 15° one CIR | % < 15° ten CIRs | median error | calibration error (ECE) | training |");
    println!("|---|---|---|---|---|---|");
    let mut nets: Vec<(&str, AoaNet)> = Vec::new();
    let keep = std::env::var_os("CIRRUS_AOA_NETS").map(std::path::PathBuf::from);
    for (name, data) in [("truth", &truth_train), ("fused", &fused_train)]
        .into_iter()
        .filter(|(name, _)| labels.contains(name))
    {
        let path = keep
            .as_ref()
            .map(|d| d.join(format!("hand-held-{name}.safetensors")));
        let (net, secs) = match path.as_ref().filter(|p| p.exists()) {
            Some(p) => (AoaNet::load(p).expect("a saved network"), 0.0),
            None => {
                eprintln!("training on {name} labels");
                let (net, secs, _) =
                    train_aoa(data, &hidden, max_epochs, name, "hand-held-tag seeds 71-73");
                if let Some(p) = &path {
                    net.save(p).expect("saved");
                }
                (net, secs)
            }
        };
        let s = score(&net, &test).expect("scores");
        println!(
            "| {name} | {:.1} % | {:.1} % | {:.1}° | {:.3} | {:.0} s, {} epochs |",
            100.0 * s.below_15_single,
            100.0 * s.below_15_ten,
            s.median_error_deg,
            s.ece,
            secs,
            net.meta.training.epochs,
        );
        nets.push((name, net));
    }

    println!();
    println!(
        "range + IMU filter (extended Kalman, {evidence} Hz of AOA evidence, 30 % floor), held out, RMSE position / heading:"
    );
    println!();
    println!("| AOA | first 10 s | after 10 s | run time (2 × 60 s) |");
    println!("|---|---|---|---|");
    let filter = ImuFilterParams {
        aoa_evidence_hz: Some(evidence),
        ..ImuFilterParams::default()
    };
    let plain = ImuTrackSetup::new(filter, TAG_HEIGHT_M);
    let mut rows = vec![("none", plain)];
    for (name, net) in &nets {
        rows.push((
            if *name == "truth" {
                "truth-trained network"
            } else {
                "fused-trained network (no ground truth)"
            },
            ImuTrackSetup {
                net: Some(net),
                ..plain
            },
        ));
    }
    for (name, setup) in rows {
        let (early, late, secs) = filter_rmse(&held, &setup);
        println!(
            "| {name} | {:.3} m / {:.1}° | {:.3} m / {:.1}° | {secs:.1} s |",
            early.0, early.1, late.0, late.1
        );
    }
}
