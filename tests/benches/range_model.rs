//! The range model (thesis P1/P2) on the simulated robot vacuum (edge-node/scenes/vacuum-tag.toml),
//! whose ranges carry an angle-dependent bias (the tag's body in the way behind it) and
//! per-device antenna delays: `cargo bench -p cirrus-tests --bench range_model`.
//!
//! Simulates three training captures (scene seeds 51–53, `CIRRUS_RANGE_SECONDS` each, default
//! 90 s: about 27 000 ranges, of which 25 000 are fitted) and two held-out ones (seeds 61, 62,
//! 60 s), fits the model with ground-truth poses (P2 kernel with 30 and 70 pseudo-inputs, P1
//! kernel with 30), and for each prints the fit's time, the held-out ranges' error std before
//! and after correction (overall and in five bins of predicted std, P1 Fig. 1.6), the cost of
//! one prediction, and the range + odometry tag filter's RMSE on the held-out captures without
//! and with the model (for the first model, over a sweep of `range_model_tempering`). Then
//! calibrates without ground truth (P2 §4) on the same training captures: the model fitted to
//! the range + odometry filter's trajectories, and the trajectories and model refined together,
//! scored the same way, with the trajectories' error against the truth.
//! `CIRRUS_RANGE_STARTS` sets the random starts (default 3; the 70-pseudo-input fit uses one).
//! `CIRRUS_HELD_PATH=reversed` walks the held-out captures' tags along their path the other
//! way round (`cirrus_tests::pipeline::held_out`; without it they retrace the training path).

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]
#![allow(clippy::cast_precision_loss)] // counts

use std::time::Instant;

use cirrus_fusion::range_model::eval::score;
use cirrus_fusion::range_model::fit::{fit, FitParams};
use cirrus_fusion::range_model::imu::ImuParams;
use cirrus_fusion::range_model::joint::{refine, samples, segments, JointParams, TagHeight};
use cirrus_fusion::range_model::kernel::KernelKind;
use cirrus_fusion::range_model::RangeModel;
use cirrus_fusion::tag_tracker::TagParams;
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{
    env_or, held_out_tag_rmse, range_data, timed_fit, trajectory_rmse, ModelSource, RangeData,
};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

const TAG: DeviceId = DeviceId(9);
const TAG_HEIGHT_M: f64 = 0.1;

const SCENE: &str = "vacuum-tag.toml";

fn main() {
    let seconds: f64 = env_or("CIRRUS_RANGE_SECONDS", 90.0);
    let starts: usize = env_or("CIRRUS_RANGE_STARTS", 3);
    let t = Instant::now();
    let RangeData {
        train: train_captures,
        held,
        set: train,
        test,
    } = range_data(
        SCENE,
        seconds,
        (51..=53, [61, 62]),
        TAG_HEIGHT_M,
        25_000,
        &mut Pcg64Mcg::seed_from_u64(1),
    );
    println!(
        "simulated in {:.1} s: {} training ranges (seeds 51–53, {seconds} s each), {} held-out (seeds 61, 62, 60 s each), {} pairs",
        t.elapsed().as_secs_f64(),
        train.samples.len(),
        test.samples.len(),
        train.pairs.len()
    );

    let base = TagParams::default();
    let rmse = |model: Option<&RangeModel>, filter: TagParams| {
        held_out_tag_rmse(&held, TAG, model, filter, TAG_HEIGHT_M)
    };
    let (p0, h0) = rmse(None, base);
    println!(
        "tag filter without a model (geometric ranges, std {} m): RMSE {p0:.3} m / {h0:.1}°",
        cirrus_fusion::tags::TagsParams::default().range_std_m
    );

    println!();
    println!("| kernel | M | starts | fit time | error std before → after | mean before → after | prediction | tag RMSE without → with |");
    println!("|---|---|---|---|---|---|---|---|");
    let report = |label: &str, m: usize, k: usize, secs: f64, model: &RangeModel| {
        let s = score(model, &test, 5);
        // Prediction cost: every held-out range, repeated.
        let t = Instant::now();
        let mut sink = 0.0;
        let reps = 5;
        for _ in 0..reps {
            for r in &test.samples {
                let (tag, anchor) = test.pairs[r.pair];
                sink += model.correct(tag, anchor, &r.x).std_m;
            }
        }
        let per = t.elapsed().as_secs_f64() / (reps * test.samples.len()) as f64;
        assert!(sink.is_finite());
        let (p1, h1) = rmse(Some(model), base);
        println!(
            "| {label} | {m} | {k} | {secs:.0} s | {:.3} → {:.3} m ({:+.0} %) | {:+.3} → {:+.3} m | {:.1} µs | {p0:.3} m / {h0:.1}° → {p1:.3} m / {h1:.1}° |",
            s.before_std_m,
            s.after_std_m,
            100.0 * (s.after_std_m / s.before_std_m - 1.0),
            s.before_mean_m,
            s.after_mean_m,
            per * 1e6
        );
        let f = model.file();
        eprintln!(
            "  {label} M = {m}: θ = ({:.4}, {:.3}, {:.2}), σ = {:.3} m",
            f.theta[0],
            f.theta[1],
            f.theta[2],
            f.noise.sqrt(),
        );
        s
    };
    let source = ModelSource {
        captures: "vacuum-tag seeds 51-53",
        tag_height_m: TAG_HEIGHT_M,
        attitudes: std::collections::BTreeMap::new(),
    };
    let mut first = None;
    for (kind, m, k) in [
        (KernelKind::P2, 30, starts),
        (KernelKind::P1, 30, starts),
        (KernelKind::P2, 70, 1),
    ] {
        let p = FitParams {
            kind,
            pseudo: m,
            starts: k,
            ..FitParams::default()
        };
        let (fitted, secs) = timed_fit(&train, &p);
        let model = source.model(&fitted, &train.samples, &train.pairs, "truth");
        let s = report(&format!("{kind:?}, ground truth"), m, k, secs, &model);
        if first.is_none() {
            first = Some((model, s));
        }
    }

    // Without ground truth (P2 §4): the range + odometry filter's trajectories, a model
    // fitted to them, then both refined together.
    let t = Instant::now();
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    let captures: Vec<Capture> = train_captures.iter().map(|(c, _)| c.clone()).collect();
    let seg = segments(
        &captures,
        0.1,
        TagHeight::Fixed(TAG_HEIGHT_M),
        &ImuParams::default(),
        &mut rng,
    )
    .expect("trajectories");
    let truths: Vec<_> = train_captures.iter().map(|(_, t)| t).collect();
    let traj_rmse =
        |segs: &[cirrus_fusion::range_model::joint::Segment]| trajectory_rmse(segs, &truths, TAG);
    let mut first_samples = samples(&seg.segments, TAG_HEIGHT_M);
    first_samples.shuffle(&mut rng);
    first_samples.truncate(25_000);
    let p = FitParams {
        starts,
        ..FitParams::default()
    };
    let stage1 = fit(&first_samples, seg.pairs.len(), &p, &mut rng).expect("a fit");
    let secs1 = t.elapsed().as_secs_f64();
    let (tp0, th0) = traj_rmse(&seg.segments);
    let model1 = source.model(&stage1, &first_samples, &seg.pairs, "filter");
    report("P2, filter's trajectory", 30, starts, secs1, &model1);
    let joint =
        refine(&stage1, seg.segments.clone(), &JointParams::default()).expect("a joint fit");
    let secs = t.elapsed().as_secs_f64();
    let all = samples(&joint.segments, TAG_HEIGHT_M);
    let model2 = source.model(&joint.fitted, &all, &seg.pairs, "joint");
    report("P2, no ground truth (joint MAP)", 30, starts, secs, &model2);
    let (tp1, th1) = traj_rmse(&joint.segments);
    println!();
    println!(
        "without ground truth: {} ranges, {} odometry records; the trajectory's RMSE against the truth {tp0:.3} m / {th0:.1}° (filter) → {tp1:.3} m / {th1:.1}° (joint, {} iterations, objective {:.0} → {:.0})",
        all.len(),
        seg.segments.iter().map(|s| s.odometry.len()).sum::<usize>(),
        joint.iterations,
        joint.objective.0,
        joint.objective.1
    );

    let (model, s) = first.expect("a model");
    println!();
    println!("P2, M = 30, held-out ranges by predicted standard deviation (equal-count bins):");
    println!();
    println!("| predicted std | mean predicted | ranges | error std before | after |");
    println!("|---|---|---|---|---|");
    for b in &s.bins {
        println!(
            "| {:.3}–{:.3} m | {:.3} m | {} | {:.3} m | {:.3} m |",
            b.low_m, b.high_m, b.predicted_std_m, b.count, b.before_std_m, b.after_std_m
        );
    }
    println!();
    println!(
        "P2, M = 30, tag filter RMSE by range_model_tempering (default {}):",
        base.range_model_tempering
    );
    println!();
    println!("| κ | RMSE position / heading |");
    println!("|---|---|");
    for kappa in [0.01, 0.03, 0.05, 0.1, 0.3, 1.0] {
        let (p, h) = rmse(
            Some(&model),
            TagParams {
                range_model_tempering: kappa,
                ..base
            },
        );
        println!("| {kappa} | {p:.3} m / {h:.1}° |");
    }
}
