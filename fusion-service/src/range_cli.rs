//! `fusion-service calibrate-range` and `eval-range`: the range model (thesis P1/P2) from
//! captures, with the tags' true poses or without them (P2 §4), and its scores.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use cirrus_fusion::aoa::data::{read_truth, PoseTrack};
use cirrus_fusion::range_model::data::{self, add_ranges, RangeSet};
use cirrus_fusion::range_model::eval::{imu_tag_rmse, score, tag_rmse, TAG_SETTLE_S};
use cirrus_fusion::range_model::fit::{fit, FitParams};
use cirrus_fusion::range_model::imu::{imu_pitches, ImuParams, MAX_PITCH_RAD};
use cirrus_fusion::range_model::joint::{
    calibrate, samples, segments, CalibrateParams, ImuReading, JointParams, Segments, TagHeight,
};
use cirrus_fusion::range_model::kernel::KernelKind;
use cirrus_fusion::range_model::{RangeModel, RangeTraining};
use cirrus_fusion::tag_tracker::TagParams;
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

use crate::aoa_cli::load_capture;

/// Fitting options of the command line.
pub(crate) struct CalibrateOptions {
    /// Pseudo-inputs.
    pub(crate) pseudo: usize,
    /// Random starts.
    pub(crate) starts: usize,
    /// L-BFGS iterations per start at most.
    pub(crate) max_iters: u64,
    /// The angle term.
    pub(crate) kernel: KernelKind,
    /// Ranges used at most (a random subset beyond).
    pub(crate) max_ranges: usize,
    /// Seed of the starts and the subset.
    pub(crate) seed: u64,
    /// The tags' antenna height, m.
    pub(crate) tag_height_m: f64,
    /// Without ground truth: IMU tags' heights estimated (from `tag_height_m`).
    pub(crate) estimate_height: bool,
    /// Without ground truth: the trajectory's knot spacing, s.
    pub(crate) knot_s: f64,
    /// Without ground truth: a tag's IMU.
    pub(crate) imu: ImuParams,
    /// Without ground truth: rounds of model fit + joint refinement (`None`: the kernel's
    /// default, [`default_rounds`]).
    pub(crate) rounds: Option<usize>,
}

/// With `--estimate-height`, anchors whose antennas span less than this in height draw a
/// warning, m: the ranges then barely show a tag's height (the service's threshold too).
use cirrus_fusion::tags::MIN_ANCHOR_HEIGHT_SPREAD_M;

/// Rounds without ground truth unless asked: three for the anchor-frame kernel, whose first
/// fit, on the starting trajectory, switches its anchor term off (docs/range-model.md: on the
/// vacuum among directional anchors −24 %, −32 %, −36 % after one, two, three rounds); one for
/// the others, which a second round made worse there (bench `range_model_anchor`).
pub(crate) fn default_rounds(kind: KernelKind) -> usize {
    if kind.uses_anchor_frame() {
        3
    } else {
        1
    }
}

impl CalibrateOptions {
    fn fit_params(&self) -> FitParams {
        FitParams {
            kind: self.kernel,
            pseudo: self.pseudo,
            starts: self.starts,
            max_iters: self.max_iters,
            ..FitParams::default()
        }
    }
}

/// The anchors' attitudes an anchor-frame kernel needs (`data::anchor_attitudes`, with the
/// capture named); nothing for the tag-frame kernels.
fn anchor_attitudes<'a>(
    kind: KernelKind,
    pairs: &[(DeviceId, DeviceId)],
    captures: impl IntoIterator<Item = &'a Capture>,
    paths: &[PathBuf],
) -> Result<BTreeMap<DeviceId, [f64; 3]>> {
    if !kind.uses_anchor_frame() {
        return Ok(BTreeMap::new());
    }
    data::anchor_attitudes(pairs.iter().map(|&(_, a)| a), captures).map_err(|e| {
        anyhow::anyhow!(
            "{}: {e}; --kernel p1-anchor needs one attitude for every anchor, the same in every capture (the header's devices[].attitude, docs/capture-format.md)",
            paths[e.capture()].display()
        )
    })
}

/// θ as printed.
fn theta_text(f: &cirrus_fusion::range_model::fitc::Fitc) -> String {
    let k = &f.kernel.theta[..f.kernel.kind.n_theta()];
    let parts: Vec<String> = k
        .iter()
        .enumerate()
        .map(|(i, v)| {
            if i == 0 {
                format!("{v:.4}")
            } else {
                format!("{v:.3}")
            }
        })
        .collect();
    format!("θ = ({}), σ = {:.3} m", parts.join(", "), f.noise.sqrt())
}

/// Truth files whose heights (`z`) lie farther than this from `--tag-height` on average draw a
/// warning, m: the ranges are taken at the truth's heights, a tag filter at `--tag-height`.
const TRUTH_HEIGHT_TOLERANCE_M: f64 = 0.05;

/// A capture and its tags' true poses.
type Loaded = (Capture, BTreeMap<DeviceId, PoseTrack>);

fn ranges(
    captures: &[PathBuf],
    truth: &[PathBuf],
    tag_height_m: f64,
) -> Result<(RangeSet, Vec<Loaded>)> {
    if truth.len() != captures.len() {
        bail!(
            "{} captures but {} truth files: give one --truth per capture, in order",
            captures.len(),
            truth.len()
        );
    }
    let mut set = RangeSet::default();
    let mut loaded = Vec::new();
    for (c, t) in captures.iter().zip(truth) {
        let capture = load_capture(c)?;
        let text = std::fs::read_to_string(t).with_context(|| format!("{}", t.display()))?;
        let poses = read_truth(&text).with_context(|| format!("{}", t.display()))?;
        for (tag, track) in &poses {
            let (sum, n) = track.heights.iter().fold((0.0, 0.0), |(s, n), &(_, z)| {
                (s + (z - tag_height_m).abs(), n + 1.0)
            });
            if n > 0.0 && sum / n > TRUTH_HEIGHT_TOLERANCE_M {
                eprintln!(
                    "warning: {}: tag {}'s true heights lie {:.2} m from --tag-height {tag_height_m} m on average; the ranges are taken at the truth's heights",
                    t.display(),
                    tag.0,
                    sum / n
                );
            }
        }
        let before = (set.samples.len(), set.dropped);
        add_ranges(&mut set, &capture, &poses, tag_height_m, 0.1);
        eprintln!(
            "{}: {} ranges to tag(s) {:?}{}",
            c.display(),
            set.samples.len() - before.0,
            poses.keys().map(|d| d.0).collect::<Vec<_>>(),
            match set.dropped - before.1 {
                0 => String::new(),
                n => format!(", {n} without a pose or a surveyed anchor"),
            }
        );
        loaded.push((capture, poses));
    }
    if set.samples.is_empty() {
        bail!("no range between a tag of the truth files and a surveyed anchor");
    }
    Ok((set, loaded))
}

/// `calibrate-range CAPTURE… --truth TRUTH… --out MODEL`.
pub(crate) fn calibrate_range(
    captures: &[PathBuf],
    truth: &[PathBuf],
    out: &Path,
    o: &CalibrateOptions,
) -> Result<()> {
    if truth.is_empty() {
        return calibrate_without_truth(captures, out, o);
    }
    let (mut set, loaded) = ranges(captures, truth, o.tag_height_m)?;
    let attitudes = anchor_attitudes(
        o.kernel,
        &set.pairs,
        loaded.iter().map(|(c, _)| c),
        captures,
    )?;
    let mut rng = Pcg64Mcg::seed_from_u64(o.seed);
    if set.samples.len() > o.max_ranges {
        set.samples.shuffle(&mut rng);
        set.samples.truncate(o.max_ranges);
    }
    let p = o.fit_params();
    let started = Instant::now();
    eprintln!(
        "fitting {} ranges of {} pairs: {} pseudo-inputs, {} starts",
        set.samples.len(),
        set.pairs.len(),
        p.pseudo,
        p.starts
    );
    let fitted = fit(&set.samples, set.pairs.len(), &p, &mut rng)?;
    let secs = started.elapsed().as_secs_f64();
    for (i, s) in fitted.starts.iter().enumerate() {
        match s {
            Some(nll) => eprintln!(
                "start {}: −log likelihood {:.1} ({:.3} per range)",
                i + 1,
                nll,
                nll / set.samples.len() as f64
            ),
            None => eprintln!("start {}: failed", i + 1),
        }
    }
    let model = RangeModel::from_fit(
        &fitted,
        &set.samples,
        &set.pairs,
        &attitudes,
        RangeTraining {
            poses: "truth".into(),
            captures: captures.iter().map(|c| c.display().to_string()).collect(),
            samples: set.samples.len(),
            nll_per_range: fitted.nll / set.samples.len() as f64,
            tag_height_m: o.tag_height_m,
        },
    )?;
    eprintln!("fitted in {secs:.1} s: {}", theta_text(&fitted.fitc));
    model
        .save(out)
        .with_context(|| format!("saving {}", out.display()))?;
    eprintln!("wrote {}", out.display());
    Ok(())
}

/// `calibrate-range CAPTURE… --out MODEL` without `--truth` (thesis P2 §4).
fn calibrate_without_truth(captures: &[PathBuf], out: &Path, o: &CalibrateOptions) -> Result<()> {
    if !(o.knot_s.is_finite() && (0.01..=1.0).contains(&o.knot_s)) {
        bail!("--knot {}: give 0.01–1 s", o.knot_s);
    }
    if o.rounds == Some(0) {
        bail!("--rounds 0: give at least one round");
    }
    for (flag, v) in [("--acc-std", o.imu.acc_std), ("--gyr-std", o.imu.gyr_std)] {
        if !(v.is_finite() && v > 0.0) {
            bail!("{flag} {v}: give a positive standard deviation");
        }
    }
    let loaded: Vec<Capture> = captures
        .iter()
        .map(|c| load_capture(c))
        .collect::<Result<_>>()?;
    let mut rng = Pcg64Mcg::seed_from_u64(o.seed);
    let started = Instant::now();
    for (capture, path) in loaded.iter().zip(captures) {
        for (tag, pitch) in imu_pitches(capture) {
            if pitch > MAX_PITCH_RAD {
                eprintln!(
                    "warning: {} tag {}: its IMU's x axis points {:.0}° up or down on average; the calibration's heading is that of the x axis on the floor, so it will be doubtful",
                    path.display(),
                    tag.0,
                    pitch.to_degrees()
                );
            }
        }
    }
    let Segments {
        segments,
        pairs,
        tags,
        ..
    } = segments(
        &loaded,
        o.knot_s,
        if o.estimate_height {
            TagHeight::Estimated(o.tag_height_m)
        } else {
            TagHeight::Fixed(o.tag_height_m)
        },
        &o.imu,
        &mut rng,
    )
    .context("the starting trajectories")?;
    if o.imu.level.is_some() {
        for (seg, tag) in segments.iter().zip(&tags) {
            match seg.imu_reading {
                ImuReading::AsLevel => eprintln!(
                    "tag {}: its IMU stays level (tilt within {} rad, steady to {} rad): read as level",
                    tag.0,
                    cirrus_fusion::range_model::imu::LEVEL_MEAN_TILT_RAD,
                    cirrus_fusion::range_model::imu::LEVEL_TILT_SPREAD_RAD
                ),
                ImuReading::Gyro(g) => eprintln!(
                    "tag {}: its IMU tilts: levelled along its gyroscope, whose x and y bias \
                     came out at [{:+.4}, {:+.4}] rad/s",
                    tag.0, g.gyr_bias[0], g.gyr_bias[1]
                ),
                ImuReading::Levelled => eprintln!(
                    "tag {}: its IMU tilts and its gyroscope's tilt could not be fitted (a gap \
                     in its samples): levelled by the complementary filter",
                    tag.0
                ),
                ImuReading::None => {}
            }
        }
    }
    if o.estimate_height {
        let heights = segments
            .iter()
            .flat_map(|s| s.ranges.iter().map(|r| r.anchor[2]))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), z| {
                (lo.min(z), hi.max(z))
            });
        if heights.1 - heights.0 < MIN_ANCHOR_HEIGHT_SPREAD_M {
            eprintln!(
                "warning: --estimate-height: the anchors' antennas lie within {:.2} m of one height ({:.2}–{:.2} m); the ranges barely tell a tag's height near them, nor above from below",
                heights.1 - heights.0,
                heights.0,
                heights.1
            );
        }
    }
    let attitudes = anchor_attitudes(o.kernel, &pairs, &loaded, captures)?;
    let n: usize = segments.iter().map(|s| s.ranges.len()).sum();
    eprintln!(
        "{} starting trajectories of tag(s) {:?} (range + odometry filter, or ranges + IMU): {n} ranges, {} odometry records, {} IMU samples, {} knots",
        segments.len(),
        tags.iter().map(|d| d.0).collect::<Vec<_>>(),
        segments.iter().map(|s| s.odometry.len()).sum::<usize>(),
        segments.iter().map(|s| s.imu.len()).sum::<usize>(),
        segments.iter().map(|s| s.spline.coef.len()).sum::<usize>()
    );
    let p = o.fit_params();
    let jp = JointParams {
        tag_height_m: o.tag_height_m,
        max_iters: o.max_iters,
        imu: o.imu,
        ..JointParams::default()
    };
    let rounds = o.rounds.unwrap_or(default_rounds(o.kernel));
    let cp = CalibrateParams {
        fit: p,
        joint: jp,
        rounds,
        max_ranges: o.max_ranges,
    };
    let joint = calibrate(segments, pairs.len(), &cp, &mut rng, |round, joint| {
        eprintln!(
                "round {round} of {rounds}: a model fitted to the trajectories, then trajectories and model refined together, in {:.1} s ({} iterations): objective {:.1} → {:.1}; {}",
                started.elapsed().as_secs_f64(),
                joint.iterations,
                joint.objective.0,
                joint.objective.1,
                theta_text(&joint.fitted.fitc)
            );
    })?;
    // The model records the estimated heights' mean (to the centimetre, as the service's
    // configuration compares it with `[tags] height_m`): the height the tag filter takes.
    let (mut sum, mut count) = (0.0, 0usize);
    for (seg, tag) in joint.segments.iter().zip(&tags) {
        if seg.height.is_none() {
            continue;
        }
        let z: Vec<f64> = seg
            .ranges
            .iter()
            .map(|r| seg.height_at(r.t, o.tag_height_m))
            .collect();
        #[allow(clippy::cast_precision_loss)] // a count of ranges
        let mean = z.iter().sum::<f64>() / z.len().max(1) as f64;
        let (lo, hi) = z
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
                (l.min(v), h.max(v))
            });
        eprintln!(
            "tag {}: its antenna's height estimated at {lo:.2}–{hi:.2} m (mean {mean:.2} m)",
            tag.0
        );
        sum += z.iter().sum::<f64>();
        count += z.len();
    }
    #[allow(clippy::cast_precision_loss)] // a count of ranges
    let recorded_height_m = if count > 0 {
        let mean = (100.0 * sum / count as f64).round() / 100.0;
        eprintln!(
            "the model records a tag height of {mean:.2} m, the estimated heights' mean: the service's [tags] height_m must match it"
        );
        mean
    } else {
        if o.estimate_height {
            eprintln!("--estimate-height: no tag with an IMU and no odometry: no height estimated");
        }
        o.tag_height_m
    };
    let all = samples(&joint.segments, o.tag_height_m);
    let model = RangeModel::from_fit(
        &joint.fitted,
        &all,
        &pairs,
        &attitudes,
        RangeTraining {
            poses: "joint".into(),
            captures: captures.iter().map(|c| c.display().to_string()).collect(),
            samples: all.len(),
            nll_per_range: joint.fitted.nll / all.len() as f64,
            tag_height_m: recorded_height_m,
        },
    )?;
    model
        .save(out)
        .with_context(|| format!("saving {}", out.display()))?;
    eprintln!("wrote {}", out.display());
    Ok(())
}

/// `eval-range MODEL CAPTURE… --truth TRUTH…`.
#[allow(clippy::print_stdout)]
pub(crate) fn eval_range(
    model: &Path,
    captures: &[PathBuf],
    truth: &[PathBuf],
    tag_height_m: f64,
    estimate_height: bool,
) -> Result<()> {
    let m = RangeModel::load(model).with_context(|| format!("{}", model.display()))?;
    let (set, loaded) = ranges(captures, truth, tag_height_m)?;
    if m.kind().uses_anchor_frame() {
        // Each capture's ranges go in with its own header's attitudes: they must be there,
        // and be the ones the model was fitted with.
        let surveyed = anchor_attitudes(
            m.kind(),
            &set.pairs,
            loaded.iter().map(|(c, _)| c),
            captures,
        )?;
        for (a, att) in &surveyed {
            let kept = m.file().anchors.iter().find(|k| k.anchor == a.0);
            if kept.is_some_and(|k| k.attitude != *att) {
                bail!(
                    "anchor {}: the captures survey its attitude as {att:?}, the model was fitted with {:?}",
                    a.0,
                    kept.map(|k| k.attitude)
                );
            }
        }
    }
    let unknown = set.pairs.iter().filter(|(t, a)| !m.knows(*t, *a)).count();
    if unknown > 0 {
        eprintln!("{unknown} pairs the model was not fitted on: corrected without an offset");
    }
    let s = score(&m, &set, 5);
    println!(
        "{} ranges: error std {:.3} m → {:.3} m ({:+.0} %), mean {:+.3} m → {:+.3} m",
        s.count,
        s.before_std_m,
        s.after_std_m,
        100.0 * (s.after_std_m / s.before_std_m - 1.0),
        s.before_mean_m,
        s.after_mean_m
    );
    println!("by predicted standard deviation (equal-count bins):");
    for b in &s.bins {
        println!(
            "  predicted {:.3}–{:.3} m (mean {:.3}): {} ranges, error std {:.3} → {:.3} m",
            b.low_m, b.high_m, b.predicted_std_m, b.count, b.before_std_m, b.after_std_m
        );
    }
    println!(
        "tag filter (ranges + odometry, N = 1000; or ranges + IMU, extended Kalman), RMSE position / heading after {TAG_SETTLE_S} s:"
    );
    let filter = TagParams::default();
    let plain = cirrus_fusion::imu_tag_filter::ImuTrackSetup::new(
        cirrus_fusion::imu_tag_filter::ImuFilterParams {
            height: estimate_height.then(cirrus_fusion::imu_tag_filter::ImuHeightParams::default),
            ..Default::default()
        },
        tag_height_m,
    );
    let with_model = cirrus_fusion::imu_tag_filter::ImuTrackSetup {
        range_model: Some(&m),
        ..plain
    };
    for ((capture, poses), path) in loaded.iter().zip(captures) {
        let with_odometry = cirrus_fusion::aoa::data::odometry_devices(capture);
        let pitches = imu_pitches(capture);
        for (tag, truth) in poses {
            let (without, with, kind) = if with_odometry.contains(tag) {
                (
                    tag_rmse(capture, *tag, truth, None, filter, tag_height_m, 1)?,
                    tag_rmse(capture, *tag, truth, Some(&m), filter, tag_height_m, 1)?,
                    "ranges + odometry",
                )
            } else if let Some(pitch) = pitches.get(tag) {
                if *pitch > MAX_PITCH_RAD {
                    println!(
                        "  {} tag {}: its IMU's x axis points {:.0}° up or down, and the IMU filter's heading is that of the x axis on the floor (not scored)",
                        path.display(),
                        tag.0,
                        pitch.to_degrees()
                    );
                    continue;
                }
                (
                    imu_tag_rmse(capture, *tag, truth, &plain)?,
                    imu_tag_rmse(capture, *tag, truth, &with_model)?,
                    "ranges + IMU",
                )
            } else {
                println!(
                    "  {} tag {}: neither odometry nor an IMU in the capture, and the tag filter needs one (not scored)",
                    path.display(),
                    tag.0
                );
                continue;
            };
            if without.count == 0 || with.count == 0 {
                println!(
                    "  {} tag {}: no estimate to score (shorter than {TAG_SETTLE_S} s, or no truth then)",
                    path.display(),
                    tag.0
                );
                continue;
            }
            let height = |r: &cirrus_fusion::range_model::eval::TagRmse| {
                r.height_m
                    .map_or(String::new(), |z| format!(" (height {z:.3} m)"))
            };
            println!(
                "  {} tag {} ({kind}): without the model {:.3} m / {:.1}°{}, with it {:.3} m / {:.1}°{}",
                path.display(),
                tag.0,
                without.pos_m,
                without.heading_rad.to_degrees(),
                height(&without),
                with.pos_m,
                with.heading_rad.to_degrees(),
                height(&with)
            );
        }
    }
    Ok(())
}
