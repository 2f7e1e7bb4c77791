//! The anchor-frame kernel of thesis P1 eq. 1.7 against the tag-frame ones (P1 eq. 1.5, P2
//! eq. 2.7) on the simulated robot vacuum among directional anchors
//! (edge-node/scenes/vacuum-anchors.toml: each anchor's attitude surveyed in the capture
//! header, its antenna biasing every range by the direction it sees the tag in, on top of the
//! tag's own pose-dependent bias): `cargo bench -p cirrus-tests --bench range_model_anchor`.
//!
//! Simulates three training captures (scene seeds 51–53, `CIRRUS_RANGE_SECONDS` each, default
//! 90 s; 25 000 ranges fitted) and two held-out ones (seeds 61, 62, 60 s). Fits each kernel
//! with ground-truth poses (M = 30, `CIRRUS_RANGE_STARTS` random starts, default 3) and prints
//! its time, the held-out ranges' error std before and after correction (overall and for the
//! least and most confident fifth) and the range + odometry tag filter's RMSE on the held-out
//! captures without and with the model; then calibrates without ground truth (P2 §4: the
//! filter's trajectories, a model fitted to them, both refined together, then again from the
//! refined trajectories: `CIRRUS_RANGE_ROUNDS` rounds, default 3, `joint::calibrate`) with P2
//! and with the anchor-frame kernel, scored the same way after each round.
//! `CIRRUS_RANGE_ITERS` sets the joint's L-BFGS iterations per round (default 200);
//! `CIRRUS_RANGE_TRUTH=false` skips the fits with ground truth.
//! `CIRRUS_HELD_PATH=reversed` walks the held-out captures' tags along their path the other
//! way round (`cirrus_tests::pipeline::held_out`; without it they retrace the training path).

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]

use std::time::Instant;

use cirrus_fusion::range_model::data::anchor_attitudes;
use cirrus_fusion::range_model::eval::score;
use cirrus_fusion::range_model::fit::FitParams;
use cirrus_fusion::range_model::imu::ImuParams;
use cirrus_fusion::range_model::joint::{
    calibrate, samples, segments, CalibrateParams, JointParams, TagHeight,
};
use cirrus_fusion::range_model::kernel::KernelKind;
use cirrus_fusion::range_model::RangeModel;
use cirrus_fusion::tag_tracker::TagParams;
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{
    env_or, held_out_tag_rmse, range_data, timed_fit, trajectory_rmse, ModelSource, RangeData,
};
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

const TAG: DeviceId = DeviceId(9);
const TAG_HEIGHT_M: f64 = 0.1;
const MAX_RANGES: usize = 25_000;

const SCENE: &str = "vacuum-anchors.toml";

fn main() {
    let seconds: f64 = env_or("CIRRUS_RANGE_SECONDS", 90.0);
    let starts: usize = env_or("CIRRUS_RANGE_STARTS", 3);
    let iters: u64 = env_or("CIRRUS_RANGE_ITERS", 200);
    let rounds: usize = env_or("CIRRUS_RANGE_ROUNDS", 3);
    let with_truth: bool = env_or("CIRRUS_RANGE_TRUTH", true);
    let t = Instant::now();
    let RangeData {
        train,
        held,
        set,
        test,
    } = range_data(
        SCENE,
        seconds,
        (51..=53, [61, 62]),
        TAG_HEIGHT_M,
        MAX_RANGES,
        &mut Pcg64Mcg::seed_from_u64(1),
    );
    let source = ModelSource {
        captures: "vacuum-anchors seeds 51-53",
        tag_height_m: TAG_HEIGHT_M,
        attitudes: anchor_attitudes(
            set.pairs.iter().map(|&(_, a)| a),
            train.iter().map(|(c, _)| c),
        )
        .expect("surveyed attitudes"),
    };
    println!(
        "simulated in {:.1} s: {} training ranges (seeds 51–53, {seconds} s each), {} held-out (seeds 61, 62, 60 s each), {} pairs, {} anchors with surveyed attitudes",
        t.elapsed().as_secs_f64(),
        set.samples.len(),
        test.samples.len(),
        set.pairs.len(),
        source.attitudes.len()
    );
    let base = TagParams::default();
    let (p0, h0) = held_out_tag_rmse(&held, TAG, None, base, TAG_HEIGHT_M);
    println!("tag filter without a model: RMSE {p0:.3} m / {h0:.1}°");
    println!();
    println!("| kernel | poses | time | error std before → after | most / least confident fifth after | tag RMSE with the model |");
    println!("|---|---|---|---|---|---|");
    let report = |kind: KernelKind, poses: &str, secs: f64, model: &RangeModel| {
        let s = score(model, &test, 5);
        let (p1, h1) = held_out_tag_rmse(&held, TAG, Some(model), base, TAG_HEIGHT_M);
        println!(
            "| {kind:?} | {poses} | {secs:.0} s | {:.3} → {:.3} m ({:+.0} %) | {:.3} / {:.3} m | {p1:.3} m / {h1:.1}° |",
            s.before_std_m,
            s.after_std_m,
            100.0 * (s.after_std_m / s.before_std_m - 1.0),
            s.bins.first().map_or(f64::NAN, |b| b.after_std_m),
            s.bins.last().map_or(f64::NAN, |b| b.after_std_m),
        );
        let f = model.file();
        eprintln!(
            "  {kind:?} ({poses}): θ = {:?}, σ = {:.3} m",
            f.theta,
            f.noise.sqrt()
        );
    };
    let kinds = [KernelKind::P2, KernelKind::P1, KernelKind::P1Anchor];
    for kind in kinds.into_iter().filter(|_| with_truth) {
        let p = FitParams {
            kind,
            starts,
            ..FitParams::default()
        };
        let (fitted, secs) = timed_fit(&set, &p);
        report(
            kind,
            "ground truth",
            secs,
            &source.model(&fitted, &set.samples, &set.pairs, "truth"),
        );
    }

    // Without ground truth (P2 §4), the same starting trajectories for both kernels.
    let t = Instant::now();
    let captures: Vec<Capture> = train.iter().map(|(c, _)| c.clone()).collect();
    let seg = segments(
        &captures,
        0.1,
        TagHeight::Fixed(TAG_HEIGHT_M),
        &ImuParams::default(),
        &mut Pcg64Mcg::seed_from_u64(3),
    )
    .expect("trajectories");
    let start_secs = t.elapsed().as_secs_f64();
    let truths: Vec<_> = train.iter().map(|(_, t)| t).collect();
    let mut trajectories = Vec::new();
    let jp = JointParams {
        max_iters: iters,
        ..JointParams::default()
    };
    for kind in [KernelKind::P2, KernelKind::P1Anchor] {
        let t = Instant::now();
        let p = CalibrateParams {
            fit: FitParams {
                kind,
                starts,
                ..FitParams::default()
            },
            joint: jp,
            rounds,
            max_ranges: MAX_RANGES,
        };
        calibrate(
            seg.segments.clone(),
            seg.pairs.len(),
            &p,
            &mut Pcg64Mcg::seed_from_u64(5),
            |round, joint| {
                let all = samples(&joint.segments, TAG_HEIGHT_M);
                report(
                    kind,
                    &format!("none (joint MAP, round {round})"),
                    start_secs + t.elapsed().as_secs_f64(),
                    &source.model(&joint.fitted, &all, &seg.pairs, "joint"),
                );
                let (tp, th) = trajectory_rmse(&joint.segments, &truths, TAG);
                trajectories.push(format!("{kind:?} round {round} {tp:.3} m / {th:.1}°"));
            },
        )
        .expect("a calibration");
    }
    let (tp0, th0) = trajectory_rmse(&seg.segments, &truths, TAG);
    println!();
    println!(
        "without ground truth: the trajectories' RMSE against the truth {tp0:.3} m / {th0:.1}° (filter) → {} (joint)",
        trajectories.join(", ")
    );
}
