//! Calibration of the range model without ground truth with an IMU as the only motion sensor
//! (thesis P2 §4), on the simulated hand-held tag (edge-node/scenes/hand-held-tag.toml: level
//! IMU at 200 Hz with biases, ranges with the tag's angle-dependent bias):
//! `cargo bench -p cirrus-tests --bench range_model_imu`.
//!
//! Simulates three training captures (scene seeds 71–73, `CIRRUS_RANGE_SECONDS` each, default
//! 90 s) and two held-out ones (seeds 81, 82, 60 s). Prints, for the model fitted with the
//! ground-truth poses (the reference), fitted to the starting trajectory (ranges + IMU, no
//! model), and refined jointly with the trajectories and the IMU's biases (P2 eq. 2.14): the
//! time, the held-out ranges' error std before and after correction, and the trajectories'
//! error against the truth, and the range + IMU tag filter's RMSE on the held-out captures
//! without a model and with each. `CIRRUS_RANGE_STARTS` sets the random starts (default 3),
//! `CIRRUS_RANGE_KNOT` the spline's knot spacing (default 0.1 s, as `calibrate-range`),
//! `CIRRUS_RANGE_ITERS` the joint's L-BFGS iterations (default 200), `CIRRUS_RANGE_NEWTON`
//! the Gauss–Newton steps on the trajectories before them (default `JointParams`'),
//! `CIRRUS_RANGE_ROUNDS`
//! the rounds of model fit and joint refinement (default 1; `joint::calibrate`).
//! `CIRRUS_SCENE=hand-held-tilted-tag.toml` runs the tag that rolls and pitches;
//! `CIRRUS_IMU_LEVEL=off` reads its IMU as level (no levelling, `ImuParams::level`; with it,
//! a steady and nearly level tag is read as level too, `imu::steady_and_level`),
//! `CIRRUS_LEVEL_TAU` sets the levelling's time constant with the starting trajectory's
//! accelerations (default 2 s).
//! `CIRRUS_RANGE_FROM_TRUTH=1` also runs the joint estimate from the true trajectories (with
//! the same starting model and biases): where it ends, against the run from the start, tells
//! whether what is left of the trajectory's error is the optimiser's or the posterior's.
//! `CIRRUS_RANGE_KERNEL=p1-anchor` fits the anchor-frame kernel (P1 eq. 1.7) instead of P2's,
//! with the anchors' attitudes from the capture headers: with
//! `CIRRUS_SCENE=hand-held-anchors.toml` (anchors whose antennas bias the ranges too) and
//! `CIRRUS_RANGE_ROUNDS=3`, as `calibrate-range` runs that kernel.
//! `CIRRUS_RANGE_HEIGHT=estimate` estimates the tag's height with its trajectory
//! (`joint::TagHeight::Estimated`, from 1.0 m): with `CIRRUS_SCENE=hand-held-rising.toml`, a
//! tag raised and lowered among anchors at two heights; the tag filter then estimates the
//! height too (`ImuFilterParams::height`).
//! `CIRRUS_ACC_STD` and `CIRRUS_GYR_STD` set the IMU's noise per sample that the calibration
//! and the tag filter take (`calibrate-range --acc-std`, `--gyr-std`; defaults 0.05 m/s² and
//! 0.005 rad/s): `CIRRUS_SCENE=flying-tag.toml CIRRUS_RANGE_HEIGHT=estimate
//! CIRRUS_ACC_STD=0.5` runs the flying tag, whose accelerometer the motors shake.
//! `CIRRUS_RANGE_LEVER` sets the std of the prior that holds each trajectory's mean lever arm
//! to its start's (`JointParams::lever_std_m`, metres; `off` drops it).
//! `CIRRUS_HELD_PATH=reversed` walks the held-out captures' tags along their path the other
//! way round (`cirrus_tests::pipeline::held_out`; without it they retrace the training path).

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]
#![allow(clippy::cast_precision_loss)] // counts

use std::time::Instant;

use cirrus_fusion::imu_level::LevelParams;
use cirrus_fusion::imu_tag_filter::{ImuFilterParams, ImuHeightParams};
use cirrus_fusion::range_model::data::anchor_attitudes;
use cirrus_fusion::range_model::eval::score;
use cirrus_fusion::range_model::fit::{fit, FitParams};
use cirrus_fusion::range_model::imu::ImuParams;
use cirrus_fusion::range_model::joint::{
    calibrate, refine, samples, segments, CalibrateParams, ImuReading, JointParams, Segment,
    TagHeight,
};
use cirrus_fusion::range_model::kernel::KernelKind;
use cirrus_fusion::range_model::RangeModel;
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{
    body_frame_offset, env_or, height_error, held_out_imu_tag_rmse, range_data, trajectory_rmse,
    true_trajectories, ModelSource, RangeData,
};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

const TAG: DeviceId = DeviceId(9);
const TAG_HEIGHT_M: f64 = 1.0;
const MAX_RANGES: usize = 25_000;

fn main() {
    let scene: String = env_or("CIRRUS_SCENE", "hand-held-tag.toml".to_string());
    let scene = scene.as_str();
    let level = std::env::var("CIRRUS_IMU_LEVEL").map_or(true, |v| v != "off");
    let seconds: f64 = env_or("CIRRUS_RANGE_SECONDS", 90.0);
    let starts: usize = env_or("CIRRUS_RANGE_STARTS", 3);
    let knot_s: f64 = env_or("CIRRUS_RANGE_KNOT", 0.1);
    let iters: u64 = env_or("CIRRUS_RANGE_ITERS", 200);
    let newton: usize = env_or("CIRRUS_RANGE_NEWTON", JointParams::default().newton_iters);
    let rounds: usize = env_or("CIRRUS_RANGE_ROUNDS", 1);
    let from_truth = std::env::var("CIRRUS_RANGE_FROM_TRUTH").is_ok_and(|v| v == "1");
    let height = match env_or("CIRRUS_RANGE_HEIGHT", "fixed".to_string()).as_str() {
        "fixed" => TagHeight::Fixed(TAG_HEIGHT_M),
        "estimate" => TagHeight::Estimated(TAG_HEIGHT_M),
        other => panic!("CIRRUS_RANGE_HEIGHT={other:?}: fixed or estimate"),
    };
    let kernel: String = env_or("CIRRUS_RANGE_KERNEL", "p2".to_string());
    let kind = match kernel.as_str() {
        "p2" => KernelKind::P2,
        "p1-anchor" => KernelKind::P1Anchor,
        other => panic!("CIRRUS_RANGE_KERNEL={other:?}: p2 or p1-anchor"),
    };
    let t = Instant::now();
    let mut rng = Pcg64Mcg::seed_from_u64(1);
    let RangeData {
        train,
        held,
        set: truth_set,
        test,
    } = range_data(
        scene,
        seconds,
        (71..=73, [81, 82]),
        TAG_HEIGHT_M,
        MAX_RANGES,
        &mut rng,
    );
    println!(
        "simulated in {:.1} s: {} training ranges with true poses (seeds 71–73, {seconds} s each), {} held-out (seeds 81, 82, 60 s each)",
        t.elapsed().as_secs_f64(),
        truth_set.samples.len(),
        test.samples.len(),
    );
    let captures = format!("{} seeds 71-73", scene.trim_end_matches(".toml"));
    let source = ModelSource {
        captures: &captures,
        tag_height_m: TAG_HEIGHT_M,
        attitudes: if kind == KernelKind::P1Anchor {
            anchor_attitudes(
                truth_set.pairs.iter().map(|&(_, a)| a),
                train.iter().map(|(c, _)| c),
            )
            .expect("surveyed attitudes (CIRRUS_SCENE=hand-held-anchors.toml)")
        } else {
            std::collections::BTreeMap::new()
        },
    };
    let p = FitParams {
        kind,
        starts,
        ..FitParams::default()
    };
    let imu = ImuParams {
        level: ImuParams::default()
            .level
            .filter(|_| level)
            .map(|l| LevelParams {
                tau_hinted_s: env_or("CIRRUS_LEVEL_TAU", l.tau_hinted_s),
                ..l
            }),
        acc_std: env_or("CIRRUS_ACC_STD", ImuParams::default().acc_std),
        gyr_std: env_or("CIRRUS_GYR_STD", ImuParams::default().gyr_std),
        ..ImuParams::default()
    };
    println!(
        "scene {scene}, IMU levelled: {level}, noise taken {} m/s², {} rad/s",
        imu.acc_std, imu.gyr_std
    );
    // The tag filter estimates the height where the calibration does.
    let held_height = ImuFilterParams {
        imu,
        ..ImuFilterParams::default()
    };
    let filter = ImuFilterParams {
        height: matches!(height, TagHeight::Estimated(_)).then(ImuHeightParams::default),
        ..held_height
    };
    let rmse_with = |filter: ImuFilterParams, model: Option<&RangeModel>| {
        let (p, h, z) = held_out_imu_tag_rmse(&held, TAG, model, filter, TAG_HEIGHT_M);
        match z {
            Some(z) => format!("{p:.3} m / {h:.1}° (height {z:.3} m)"),
            None => format!("{p:.3} m / {h:.1}°"),
        }
    };
    // With the height estimated, the filter's figures with it held at TAG_HEIGHT_M follow.
    let tag_rmse = |model: Option<&RangeModel>| match filter.height {
        Some(_) => format!(
            "{}; held at {TAG_HEIGHT_M} m: {}",
            rmse_with(filter, model),
            rmse_with(held_height, model)
        ),
        None => rmse_with(filter, model),
    };
    println!(
        "tag filter (ranges + IMU, extended Kalman) without a model (geometric ranges, std 0.1 m), held out, after 10 s: {}",
        tag_rmse(None)
    );
    println!();
    println!("| model ({kind:?} kernel, M = 30) | time | held-out range error std before → after | mean before → after | trajectory RMSE | tag filter RMSE with the model |");
    println!("|---|---|---|---|---|---|");
    let report = |label: &str, secs: f64, model: &RangeModel, traj: &str| {
        let s = score(model, &test, 5);
        println!(
            "| {label} | {secs:.0} s | {:.3} → {:.3} m ({:+.0} %) | {:+.3} → {:+.3} m | {traj} | {} |",
            s.before_std_m,
            s.after_std_m,
            100.0 * (s.after_std_m / s.before_std_m - 1.0),
            s.before_mean_m,
            s.after_mean_m,
            tag_rmse(Some(model)),
        );
    };
    let t = Instant::now();
    let reference = fit(&truth_set.samples, truth_set.pairs.len(), &p, &mut rng).expect("a fit");
    let reference = source.model(&reference, &truth_set.samples, &truth_set.pairs, "truth");
    report(
        "ground-truth poses (P1)",
        t.elapsed().as_secs_f64(),
        &reference,
        "–",
    );

    let truths: Vec<_> = train.iter().map(|(_, t)| t).collect();
    let traj_rmse = |segs: &[Segment]| {
        let (p, h) = trajectory_rmse(segs, &truths, TAG);
        let (z, mean) = height_error(segs, &truths, TAG, TAG_HEIGHT_M);
        let [fx, fy] = body_frame_offset(segs, &truths, TAG);
        format!(
            "{p:.3} m / {h:.1}° (height {z:.3} m, mean {mean:+.3} m; in the tag's frame {fx:+.3}, {fy:+.3} m)"
        )
    };
    let t = Instant::now();
    let mut rng = Pcg64Mcg::seed_from_u64(3);
    let captures: Vec<Capture> = train.iter().map(|(c, _)| c.clone()).collect();
    let seg = segments(&captures, knot_s, height, &imu, &mut rng).expect("trajectories");
    // Levelling on, a steady and nearly level tag is read as level (`imu::steady_and_level`),
    // any other along its gyroscope's tilt (`imu_level::fit_gyro_tilt`).
    for s in &seg.segments {
        match s.imu_reading {
            ImuReading::Gyro(g) => println!(
                "IMU levelled along its gyroscope (simulated biases: gyroscope \
                 [+0.0020, −0.0010] rad/s on x, y for the tilting tag): \
                 x, y bias [{:+.4}, {:+.4}] rad/s, accelerometer [{:+.3}, {:+.3}] m/s²",
                g.gyr_bias[0], g.gyr_bias[1], g.acc_bias[0], g.acc_bias[1]
            ),
            r => println!("IMU reading: {r:?}"),
        }
    }
    let start_secs = t.elapsed().as_secs_f64();
    let mut first_samples = samples(&seg.segments, TAG_HEIGHT_M);
    first_samples.shuffle(&mut rng);
    first_samples.truncate(MAX_RANGES);
    let stage1 = fit(&first_samples, seg.pairs.len(), &p, &mut rng).expect("a fit");
    let model1 = source.model(&stage1, &first_samples, &seg.pairs, "start");
    report(
        "starting trajectory (ranges + IMU, no model)",
        t.elapsed().as_secs_f64(),
        &model1,
        &traj_rmse(&seg.segments),
    );
    let jp = JointParams {
        tag_height_m: TAG_HEIGHT_M,
        imu,
        max_iters: iters,
        newton_iters: newton,
        lever_std_m: match std::env::var("CIRRUS_RANGE_LEVER").as_deref() {
            Ok("off") => None,
            Ok(v) => Some(v.parse().expect("CIRRUS_RANGE_LEVER: metres or off")),
            Err(_) => JointParams::default().lever_std_m,
        },
        ..JointParams::default()
    };
    let joint = refine(&stage1, seg.segments.clone(), &jp).expect("a joint fit");
    let secs = t.elapsed().as_secs_f64();
    let all = samples(&joint.segments, TAG_HEIGHT_M);
    let model2 = source.model(&joint.fitted, &all, &seg.pairs, "joint");
    report(
        "**no ground truth: joint MAP with the IMU (P2 §4)**",
        secs,
        &model2,
        &traj_rmse(&joint.segments),
    );
    let objectives = |j: &cirrus_fusion::range_model::joint::Joint| {
        format!(
            "{} iterations, objective {:.0} → {:.0}",
            j.iterations, j.objective.0, j.objective.1
        )
    };
    let mut notes = vec![format!("joint from the start: {}", objectives(&joint))];
    if from_truth {
        let t = Instant::now();
        let truth_start = true_trajectories(&seg.segments, &truths, TAG);
        let from = refine(&stage1, truth_start.clone(), &jp).expect("a joint fit");
        let all = samples(&from.segments, TAG_HEIGHT_M);
        report(
            "the same, started from the true trajectories",
            t.elapsed().as_secs_f64(),
            &source.model(&from.fitted, &all, &seg.pairs, "joint"),
            &traj_rmse(&from.segments),
        );
        notes.push(format!(
            "joint from the true trajectories ({} at the start): {}",
            traj_rmse(&truth_start),
            objectives(&from)
        ));
    }
    // Further rounds: a model fitted afresh to the refined trajectories, refined again.
    let joint = if rounds > 1 {
        let more = CalibrateParams {
            fit: p.clone(),
            joint: jp,
            rounds: rounds - 1,
            max_ranges: MAX_RANGES,
        };
        calibrate(joint.segments, seg.pairs.len(), &more, &mut rng, |k, again| {
            let all = samples(&again.segments, TAG_HEIGHT_M);
            report(
                &format!("the same, round {} (a model refitted to the refined trajectories, refined again)", k + 1),
                t.elapsed().as_secs_f64(),
                &source.model(&again.fitted, &all, &seg.pairs, "joint"),
                &traj_rmse(&again.segments),
            );
        })
        .expect("a joint fit")
    } else {
        joint
    };
    let bias = |segs: &[Segment]| -> String {
        segs.iter()
            .filter_map(|s| s.biases.as_ref())
            .map(|b| {
                let n = b.knots.len() as f64;
                let m = |d: usize| b.knots.iter().map(|k| k[d]).sum::<f64>() / n;
                format!("[{:+.3}, {:+.3}] m/s², {:+.4} rad/s", m(0), m(1), m(2))
            })
            .collect::<Vec<_>>()
            .join("; ")
    };
    println!();
    for n in &notes {
        println!("{n}");
    }
    println!(
        "{} ranges, {} IMU samples, {} spline knots; starting trajectories in {start_secs:.1} s; joint: {} iterations, objective {:.0} → {:.0}",
        all.len(),
        seg.segments.iter().map(|s| s.imu.len()).sum::<usize>(),
        seg.segments.iter().map(|s| s.spline.coef.len()).sum::<usize>(),
        joint.iterations,
        joint.objective.0,
        joint.objective.1
    );
    let acc_note = match seg.segments.first().map(|s| s.imu_reading) {
        Some(ImuReading::Levelled) => {
            "; levelled readings carry no constant horizontal accelerometer bias: it reads as a tilt"
        }
        Some(ImuReading::Gyro(_)) => {
            "; readings levelled along the gyroscope have the bias its fit found taken out: these are what is left"
        }
        _ => "",
    };
    println!("IMU biases (mean over each capture's knots; simulated [+0.080, −0.050] m/s², +0.0120 rad/s{acc_note}): start {}; joint {}", bias(&seg.segments), bias(&joint.segments));
}
