//! `fusion-service train-aoa` and `eval-aoa`: the angle-of-arrival network from captures.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cirrus_fusion::aoa::data::{label, read_truth, tag_cirs, TagCir};
use cirrus_fusion::aoa::eval::{score, AoaScores};
use cirrus_fusion::aoa::fused::{fused_poses, imu_fused_poses, FusedParams};
use cirrus_fusion::aoa::model::AoaNet;
use cirrus_fusion::aoa::train::{train, EpochReport, Provenance, Sample, TrainParams};
use cirrus_protocol::capture::{read_str, Capture, OnBadLine};
use cirrus_protocol::DeviceId;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

/// Where the labels come from.
pub(crate) enum Labels {
    /// One truth file per capture (`edge-node sim --truth`).
    Truth(Vec<PathBuf>),
    /// The range + odometry filter's estimates (P4 §6.3).
    Fused,
}

/// Training options of the command line.
pub(crate) struct TrainOptions {
    /// Hidden layer widths.
    pub(crate) hidden: Vec<usize>,
    /// Epochs at most.
    pub max_epochs: usize,
    /// Seed of the split, the initial weights, the batches and the dropout.
    pub seed: u64,
    /// The tag's antenna, for the metadata.
    pub antenna: String,
}

pub(crate) fn load_capture(path: &Path) -> Result<Capture> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let c = read_str(&text, OnBadLine::Skip).with_context(|| format!("{}", path.display()))?;
    if !c.bad_lines.is_empty() {
        eprintln!(
            "{}: {} bad lines skipped (first: {})",
            path.display(),
            c.bad_lines.len(),
            c.bad_lines[0]
        );
    }
    Ok(c)
}

/// The labelled windows of one capture.
fn labelled(
    capture_path: &Path,
    labels: &Labels,
    index: usize,
    seed: u64,
) -> Result<Vec<(TagCir, Sample)>> {
    let capture = load_capture(capture_path)?;
    let (poses, tags): (_, Vec<DeviceId>) = match labels {
        Labels::Truth(files) => {
            let f = &files[index];
            let text = std::fs::read_to_string(f).with_context(|| format!("{}", f.display()))?;
            let poses = read_truth(&text).with_context(|| format!("{}", f.display()))?;
            let tags = poses.keys().copied().collect();
            (poses, tags)
        }
        Labels::Fused => {
            // The tags are the devices with wheel odometry, labelled by the range + odometry
            // filter, and those with an IMU and no odometry, by the range + IMU filter.
            let wheels = cirrus_fusion::aoa::data::odometry_devices(&capture);
            let mut imus = cirrus_fusion::range_model::joint::imu_devices(&capture);
            for (d, pitch) in cirrus_fusion::range_model::imu::imu_pitches(&capture) {
                if pitch > cirrus_fusion::range_model::imu::MAX_PITCH_RAD && !wheels.contains(&d) {
                    eprintln!(
                        "{}: tag {}'s IMU's x axis points {:.0}° up or down, and the range + IMU filter's heading is that of the x axis on the floor: not labelled",
                        capture_path.display(),
                        d.0,
                        pitch.to_degrees()
                    );
                    imus.remove(&d);
                }
            }
            let mut rng = Pcg64Mcg::seed_from_u64(seed ^ 0x5eed);
            let mut poses = std::collections::BTreeMap::new();
            let p = FusedParams::default();
            for &t in wheels.union(&imus) {
                let track = if wheels.contains(&t) {
                    fused_poses(&capture, t, &p, &mut rng)
                } else {
                    imu_fused_poses(&capture, t, &p)
                };
                let track = track.with_context(|| format!("{}", capture_path.display()))?;
                poses.insert(t, track);
            }
            let tags = poses.keys().copied().collect();
            (poses, tags)
        }
    };
    if tags.is_empty() {
        bail!(
            "{}: no tag in it (truth lines of type \"tag\", or odometry or IMU records)",
            capture_path.display()
        );
    }
    let (cirs, short) =
        tag_cirs(&capture, &tags).with_context(|| format!("{}", capture_path.display()))?;
    let out = label(&cirs, &poses, 0.1);
    eprintln!(
        "{}: {} CIR windows of tag(s) {:?}, {} labelled{}",
        capture_path.display(),
        cirs.len(),
        tags.iter().map(|d| d.0).collect::<Vec<_>>(),
        out.len(),
        if short > 0 {
            format!(", {short} CIRs too short for a window")
        } else {
            String::new()
        }
    );
    Ok(out)
}

fn check_truths(captures: &[PathBuf], labels: &Labels) -> Result<()> {
    if let Labels::Truth(t) = labels {
        if t.len() != captures.len() {
            bail!(
                "{} captures but {} truth files: give one --truth per capture, in order",
                captures.len(),
                t.len()
            );
        }
    }
    Ok(())
}

fn progress(e: &EpochReport, started: Instant, samples: f64) {
    let rate = samples * e.epoch as f64 / started.elapsed().as_secs_f64().max(1e-9);
    eprintln!(
        "epoch {:3}: train loss {:.3}, validation loss {:.3}, {:5.1} % of MAP errors < 15°{} ({:.0} samples/s)",
        e.epoch,
        e.train_loss,
        e.validation_loss,
        100.0 * e.validation_below_15deg,
        if e.best { ", best" } else { "" },
        rate
    );
}

fn fit(samples: &[Sample], o: &TrainOptions, labels: &str, captures: &[PathBuf]) -> Result<AoaNet> {
    let p = TrainParams {
        hidden: o.hidden.clone(),
        max_epochs: o.max_epochs,
        ..TrainParams::default()
    };
    let provenance = Provenance {
        antenna: o.antenna.clone(),
        device: "dw1000".into(),
        labels: labels.into(),
        captures: captures.iter().map(|c| c.display().to_string()).collect(),
    };
    let started = Instant::now();
    let n_train = samples.len() as f64 * (1.0 - p.validation);
    let net = train(
        samples,
        &p,
        &provenance,
        &mut Pcg64Mcg::seed_from_u64(o.seed),
        &mut |e| {
            progress(e, started, n_train);
            std::ops::ControlFlow::Continue(())
        },
    )?;
    eprintln!(
        "trained in {:.1} s: {} epochs, validation loss {:.3}, {:.1} % < 15°",
        started.elapsed().as_secs_f64(),
        net.meta.training.epochs,
        net.meta.training.validation_loss,
        100.0 * net.meta.training.validation_below_15deg
    );
    Ok(net)
}

/// `train-aoa CAPTURE… (--truth TRUTH… | --fused) --out MODEL`.
pub(crate) fn train_aoa(
    captures: &[PathBuf],
    labels: Labels,
    out: &Path,
    o: &TrainOptions,
) -> Result<()> {
    check_truths(captures, &labels)?;
    let mut samples = Vec::new();
    for (i, c) in captures.iter().enumerate() {
        samples.extend(labelled(c, &labels, i, o.seed)?.into_iter().map(|(_, s)| s));
    }
    let kind = match labels {
        Labels::Truth(_) => "truth",
        Labels::Fused => "fused",
    };
    let net = fit(&samples, o, kind, captures)?;
    net.save(out)
        .with_context(|| format!("saving {}", out.display()))?;
    eprintln!(
        "wrote {} and {}",
        out.display(),
        cirrus_fusion::aoa::model::metadata_path(out).display()
    );
    Ok(())
}

#[allow(clippy::print_stdout)]
fn print_scores(name: &str, s: &AoaScores) {
    println!(
        "{name}: {} CIRs, MAP error < 15°: {:.1} % from one CIR, {:.1} % from {} CIRs; median error {:.1}°; calibration error {:.3}",
        s.samples,
        100.0 * s.below_15_single,
        100.0 * s.below_15_ten,
        cirrus_fusion::aoa::eval::CONSECUTIVE,
        s.median_error_deg,
        s.ece
    );
}

/// `eval-aoa MODEL CAPTURE… --truth TRUTH…`, or with `--leave-one-out` (no MODEL): train on
/// all captures but one, score on that one, for each.
pub(crate) fn eval_aoa(
    model: Option<&Path>,
    captures: &[PathBuf],
    truths: Vec<PathBuf>,
    leave_one_out: Option<&TrainOptions>,
) -> Result<()> {
    let labels = Labels::Truth(truths);
    check_truths(captures, &labels)?;
    let sets: Vec<Vec<(TagCir, Sample)>> = captures
        .iter()
        .enumerate()
        .map(|(i, c)| labelled(c, &labels, i, 0))
        .collect::<Result<_>>()?;
    match (model, leave_one_out) {
        (Some(m), None) => {
            let net = AoaNet::load(m).with_context(|| format!("loading {}", m.display()))?;
            let t = Instant::now();
            let all: Vec<(TagCir, Sample)> = sets.into_iter().flatten().collect();
            let s = score(&net, &all)?;
            eprintln!(
                "scored in {:.2} s ({:.1} µs per CIR, batched)",
                t.elapsed().as_secs_f64(),
                t.elapsed().as_secs_f64() * 1e6 / all.len().max(1) as f64
            );
            print_scores(&m.display().to_string(), &s);
        }
        (None, Some(o)) => {
            if captures.len() < 2 {
                bail!("--leave-one-out needs at least two captures");
            }
            let mut totals = Vec::new();
            for (i, held) in captures.iter().enumerate() {
                let train_on: Vec<Sample> = sets
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .flat_map(|(_, s)| s.iter().map(|(_, x)| *x))
                    .collect();
                let others: Vec<PathBuf> = captures
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, c)| c.clone())
                    .collect();
                eprintln!("fold {}: held out {}", i + 1, held.display());
                let net = fit(&train_on, o, "truth", &others)?;
                let s = score(&net, &sets[i])?;
                print_scores(&format!("held out {}", held.display()), &s);
                totals.push(s);
            }
            let n = totals.len() as f64;
            let mean = |f: fn(&AoaScores) -> f64| totals.iter().map(f).sum::<f64>() / n;
            print_scores(
                "mean over folds",
                &AoaScores {
                    samples: totals.iter().map(|s| s.samples).sum(),
                    below_15_single: mean(|s| s.below_15_single),
                    below_15_ten: mean(|s| s.below_15_ten),
                    median_error_deg: mean(|s| s.median_error_deg),
                    ece: mean(|s| s.ece),
                },
            );
        }
        _ => bail!("give a MODEL, or --leave-one-out (which trains its own)"),
    }
    Ok(())
}
