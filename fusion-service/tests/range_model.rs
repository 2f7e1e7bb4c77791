//! The range model (thesis P1/P2) on the simulated robot vacuum, whose ranges carry an
//! angle-dependent bias (up to about 0.19 m where its body is in the way, with extra noise
//! there) and per-device antenna delays: `calibrate-range` fits it on one capture, with ground
//! truth and without (from the tag's ranges and odometry), and `eval-range` shows on another
//! the error's spread shrink, the model's predicted confidence sort the ranges by how large
//! their errors are, and the tag filter follow the vacuum closer with the model.

mod common;

use common::fusion;

/// What `eval-range` printed.
struct Scores {
    before: f64,
    after: f64,
    /// The error std after correction in each bin, from the most confident.
    bins: Vec<f64>,
    /// The tag filter's position RMSE without and with the model (NaN when not scored).
    tag_without: f64,
    tag_with: f64,
}

fn scores(out: &str) -> Scores {
    let num = |after: &str| -> f64 {
        let at = out
            .find(after)
            .unwrap_or_else(|| panic!("{after:?} in {out}"));
        out[at + after.len()..]
            .trim_start()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let num_or_nan = |after: &str| {
        if out.contains(after) {
            num(after)
        } else {
            f64::NAN
        }
    };
    let bins = out
        .lines()
        .filter(|l| l.trim_start().starts_with("predicted"))
        .map(|l| {
            l.rsplit("→ ")
                .next()
                .unwrap()
                .trim_end_matches(" m")
                .parse()
                .unwrap()
        })
        .collect();
    Scores {
        before: num("error std"),
        after: num("m →"),
        bins,
        tag_without: num_or_nan("without the model"),
        tag_with: num_or_nan("with it"),
    }
}

/// `calibrate-range CAPTURE --out MODEL` without ground truth, small (M = 15, one start, 60
/// iterations, 3 000 ranges for the first fit), the tag's antenna `tag_height` m up: its
/// standard error, after checking that it wrote a model made that way.
fn calibrate_without_truth(
    capture: &std::path::Path,
    out: &std::path::Path,
    tag_height: f64,
    extra: &[&str],
) -> String {
    let height = tag_height.to_string();
    let mut args: Vec<&std::ffi::OsStr> = vec![
        "calibrate-range".as_ref(),
        capture.as_os_str(),
        "--out".as_ref(),
        out.as_os_str(),
        "--tag-height".as_ref(),
        height.as_ref(),
        "--pseudo".as_ref(),
        "15".as_ref(),
        "--starts".as_ref(),
        "1".as_ref(),
        "--max-iters".as_ref(),
        "60".as_ref(),
        "--max-ranges".as_ref(),
        "3000".as_ref(),
    ];
    args.extend(extra.iter().map(|a| std::ffi::OsStr::new(*a)));
    let (ok, _, err) = fusion(&args);
    assert!(ok, "{err}");
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out).unwrap()).unwrap();
    assert_eq!(file["training"]["poses"], "joint");
    err
}

/// `eval-range MODEL CAPTURE --truth TRUTH` and `extra` flags: (success, stdout, stderr).
fn eval_range(
    model: &std::path::Path,
    capture: &std::path::Path,
    truth: &std::path::Path,
    extra: &[&str],
) -> (bool, String, String) {
    let mut args: Vec<&std::ffi::OsStr> = vec![
        "eval-range".as_ref(),
        model.as_os_str(),
        capture.as_os_str(),
        "--truth".as_ref(),
        truth.as_os_str(),
    ];
    args.extend(extra.iter().map(|a| std::ffi::OsStr::new(*a)));
    fusion(&args)
}

#[test]
fn a_calibrated_model_removes_most_of_the_pose_dependent_error() {
    let dir = std::env::temp_dir().join(format!("cirrus-range-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c1, t1) = common::vacuum::write_capture(&dir, 60.0, 41);
    let (c2, t2) = common::vacuum::write_capture(&dir, 30.0, 42);
    let model = dir.join("range.json");
    let (ok, _, err) = fusion(&[
        "calibrate-range".as_ref(),
        c1.as_os_str(),
        "--truth".as_ref(),
        t1.as_os_str(),
        "--out".as_ref(),
        model.as_os_str(),
        "--pseudo".as_ref(),
        "15".as_ref(),
        "--starts".as_ref(),
        "2".as_ref(),
        "--max-ranges".as_ref(),
        "3000".as_ref(),
    ]);
    assert!(ok, "{err}");
    assert!(err.contains("fitted in"), "{err}");
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&model).unwrap()).unwrap();
    assert_eq!(file["format"], "cirrus-range-model");
    assert_eq!(file["pseudo"].as_array().unwrap().len(), 15);
    assert_eq!(file["pairs"].as_array().unwrap().len(), 5, "five anchors");

    let (ok, out, err) = eval_range(&model, &c2, &t2, &[]);
    assert!(ok, "{err}");
    let s = scores(&out);
    // The target: at least 30 % lower (thesis P1: 0.133 → 0.067–0.100 m); the
    // simulator's noise alone (3 cm, 8 cm more behind the body) leaves about 0.040 m.
    assert!(s.after < 0.75 * s.before, "{out}");
    // The least and the most confident bins: the model knows where it is unsure.
    assert_eq!(s.bins.len(), 5, "{out}");
    assert!(
        s.bins[4] > 1.5 * s.bins[0],
        "errors grow with the predicted std: {out}"
    );
    // The tag filter (ranges + odometry) follows the vacuum closer with the model.
    assert!(s.tag_with < 0.7 * s.tag_without, "{out}");

    // Without ground truth (P2 §4): the trajectory from ranges and odometry, refined with the
    // model; scored against the truth of the other capture.
    let blind = dir.join("blind.json");
    let err = calibrate_without_truth(&c1, &blind, 0.1, &[]);
    assert!(err.contains("refined together"), "{err}");
    let (ok, out, err) = eval_range(&blind, &c2, &t2, &[]);
    assert!(ok, "{err}");
    let b = scores(&out);
    // Sixty iterations here (the bench runs to convergence): most of the gain already.
    assert!(b.after < 0.85 * b.before, "{out}");
    assert!(b.tag_with < 0.9 * b.tag_without, "{out}");

    // A damaged model is refused with the reason.
    std::fs::write(&model, "{\"format\": \"cirrus-range-model\"}").unwrap();
    let (ok, _, err) = eval_range(&model, &c2, &t2, &[]);
    assert!(!ok && err.contains("range.json"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_model_calibrated_from_ranges_and_an_imu_alone_corrects_the_ranges() {
    // The hand-held tag: no odometry, no ground truth, an IMU with biases (P2 §4 with the IMU
    // as the only motion sensor). Scored on another capture against its truth.
    let dir = std::env::temp_dir().join(format!("cirrus-range-imu-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // Held level: read as level, its trajectory takes Gauss–Newton steps
    // (`JointParams::newton_iters`).
    let (c1, _) = common::vacuum::write_scene_capture(&dir, "hand-held-tag", 40.0, 71);
    let (c2, t2) = common::vacuum::write_scene_capture(&dir, "hand-held-tag", 30.0, 81);
    let blind = dir.join("imu.json");
    let err = calibrate_without_truth(&c1, &blind, 1.0, &[]);
    // 40 s at 200 Hz.
    let imu: usize = err
        .split(" IMU samples")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{err}"));
    assert!(
        err.contains(" 0 odometry records") && (7990..=8000).contains(&imu),
        "{err}"
    );
    assert!(err.contains("tag 9: its IMU stays level"), "{err}");
    let (ok, out, err) = eval_range(&blind, &c2, &t2, &["--tag-height", "1.0"]);
    assert!(ok, "{err}");
    let s = scores(&out);
    assert!(s.after < 0.8 * s.before, "{out}");
    assert_eq!(s.bins.len(), 5, "{out}");
    assert!(s.bins[4] > 1.5 * s.bins[0], "{out}");
    // The tag filter with the IMU (no odometry) follows the tag closer with the model.
    assert!(out.contains("(ranges + IMU)"), "{out}");
    assert!(s.tag_with < 0.6 * s.tag_without, "{out}");

    // Rolling and pitching by up to 0.25 rad as it is carried: levelled along its gyroscope,
    // whose simulated x and y bias is (+0.002, −0.001) rad/s.
    let (c1, _) = common::vacuum::write_scene_capture(&dir, "hand-held-tilted-tag", 40.0, 71);
    let (c2, t2) = common::vacuum::write_scene_capture(&dir, "hand-held-tilted-tag", 30.0, 81);
    let tilted = dir.join("imu-tilted.json");
    let err = calibrate_without_truth(&c1, &tilted, 1.0, &[]);
    assert!(!err.contains("stays level"), "{err}");
    let gyro = err
        .lines()
        .find_map(|l| l.split_once("bias came out at [")?.1.split_once(']'))
        .map(|(b, _)| {
            b.split(',')
                .map(|v| v.trim().parse::<f64>())
                .collect::<Result<Vec<_>, _>>()
        });
    let Some(Ok(b)) = gyro else {
        panic!("no gyroscope bias printed: {err}");
    };
    assert!(
        (b[0] - 0.002).abs() < 0.0005 && (b[1] + 0.001).abs() < 0.0005,
        "{err}"
    );
    let (ok, out, err) = eval_range(&tilted, &c2, &t2, &["--tag-height", "1.0"]);
    assert!(ok, "{err}");
    let s = scores(&out);
    assert!(s.after < 0.8 * s.before, "{out}");
    assert!(s.tag_with < 0.6 * s.tag_without, "{out}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `calibrate-range --kernel p1-anchor` (P1 eq. 1.7) with ground truth on the vacuum among
/// directional anchors, whose attitudes the capture header surveys; refused, naming the anchor,
/// where the header has none.
#[test]
fn the_anchor_frame_kernel_calibrates_with_surveyed_attitudes_and_refuses_without() {
    let dir = std::env::temp_dir().join(format!("cirrus-range-anchor-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c1, t1) = common::vacuum::write_scene_capture(&dir, "vacuum-anchors", 40.0, 41);
    let (c2, t2) = common::vacuum::write_scene_capture(&dir, "vacuum-anchors", 30.0, 42);
    let (plain, plain_truth) = common::vacuum::write_capture(&dir, 15.0, 43);
    let model = dir.join("anchor.json");
    let calibrate = |capture: &std::path::Path, truth: &std::path::Path| {
        fusion(&[
            "calibrate-range".as_ref(),
            capture.as_os_str(),
            "--truth".as_ref(),
            truth.as_os_str(),
            "--out".as_ref(),
            model.as_os_str(),
            "--kernel".as_ref(),
            "p1-anchor".as_ref(),
            "--pseudo".as_ref(),
            "15".as_ref(),
            "--starts".as_ref(),
            "1".as_ref(),
            "--max-ranges".as_ref(),
            "2000".as_ref(),
            "--max-iters".as_ref(),
            "80".as_ref(),
        ])
    };
    let (ok, _, err) = calibrate(&plain, &plain_truth);
    assert!(!ok && err.contains("has no surveyed attitude"), "{err}");
    assert!(!model.exists());

    let (ok, _, err) = calibrate(&c1, &t1);
    assert!(ok, "{err}");
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&model).unwrap()).unwrap();
    assert_eq!(file["kernel"], "p1-anchor");
    assert_eq!(file["theta"].as_array().unwrap().len(), 4);
    assert_eq!(file["pseudo"][0].as_array().unwrap().len(), 6);
    assert_eq!(file["anchors"].as_array().unwrap().len(), 5, "five anchors");
    let (ok, out, err) = eval_range(&model, &c2, &t2, &[]);
    assert!(ok, "{err}");
    let s = scores(&out);
    assert!(s.after < 0.75 * s.before, "{out}");
    assert!(s.tag_with < 0.8 * s.tag_without, "{out}");
    // Ranges without the anchors' attitudes cannot be scored by it.
    let (ok, _, err) = eval_range(&model, &plain, &plain_truth, &[]);
    assert!(!ok && err.contains("has no surveyed attitude"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_tag_raised_and_lowered_gets_its_height_from_the_ranges_and_its_accelerometer() {
    // The hand-held tag raised and lowered by 0.3 m about 1.0 m (hand-held-rising.toml,
    // anchors at 0.3 and 2.2 m), no ground truth: with its height estimated the starting
    // trajectory follows the swing (0.21 m RMS about the mean; 0.04 m off), and its
    // horizontal positions are closer than those of a start that takes the tag to stay at
    // 1.0 m (0.027 against 0.047 m).
    use cirrus_fusion::range_model::imu::ImuParams;
    use cirrus_fusion::range_model::joint::{segments, Segment, TagHeight};
    use rand::SeedableRng;
    let (capture, truth) = common::vacuum::simulate_scene("hand-held-rising", 30.0, None);
    let track = &truth[&cirrus_protocol::DeviceId(9)];
    let start = |h: TagHeight| {
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        segments(
            std::slice::from_ref(&capture),
            0.1,
            h,
            &ImuParams::default(),
            &mut rng,
        )
        .expect("a start")
        .segments
    };
    // RMS height and horizontal error over the ranges' times, after the first 2 s.
    let errors = |segs: &[Segment]| {
        let (mut sz, mut sp, mut n) = (0.0, 0.0, 0.0);
        for r in segs[0].ranges.iter().filter(|r| r.t > 2.0) {
            let (Some(q), Some(z)) = (track.at(r.t, 0.1), track.height_at(r.t)) else {
                continue;
            };
            let e = segs[0].spline.at(r.t);
            sz += (segs[0].height_at(r.t, 1.0) - z).powi(2);
            sp += (e[0] - q[0]).powi(2) + (e[1] - q[1]).powi(2);
            n += 1.0;
        }
        ((sz / n).sqrt(), (sp / n).sqrt())
    };
    let (z_est, p_est) = errors(&start(TagHeight::Estimated(1.0)));
    let (z_fixed, p_fixed) = errors(&start(TagHeight::Fixed(1.0)));
    assert!(z_fixed > 0.19, "the swing is {z_fixed} m RMS");
    assert!(
        z_est < 0.25 * z_fixed,
        "height {z_est} m RMS off (held at 1.0 m: {z_fixed} m)"
    );
    assert!(
        p_est < 0.8 * p_fixed,
        "horizontal {p_est} m estimated, {p_fixed} m at a fixed height"
    );

    // `calibrate-range --estimate-height` says what height it found (0.7–1.3 m here), and
    // warns where the anchors are all at one height (hand-held-tag.toml: 0.9 m).
    let dir = std::env::temp_dir().join(format!("cirrus-range-height-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c, _) = common::vacuum::write_scene_capture(&dir, "hand-held-rising", 20.0, 71);
    let err = calibrate_without_truth(&c, &dir.join("m.json"), 1.0, &["--estimate-height"]);
    let span = err
        .lines()
        .find_map(|l| {
            l.split_once("height estimated at ")?
                .1
                .split_once(" m")?
                .0
                .split_once('–')
        })
        .map(|(lo, hi)| (lo.parse::<f64>(), hi.parse::<f64>()));
    let Some((Ok(lo), Ok(hi))) = span else {
        panic!("no height printed: {err}");
    };
    assert!(lo > 0.55 && lo < 0.85 && hi > 1.15 && hi < 1.45, "{err}");
    // The model records the heights' mean, which the service's [tags] height_m must match.
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("m.json")).unwrap()).unwrap();
    let h = file["training"]["tag_height_m"].as_f64().unwrap();
    assert!((h - 1.0).abs() < 0.05, "recorded {h} m");
    assert!(
        err.contains(&format!("records a tag height of {h:.2} m")),
        "{err}"
    );
    assert!(!err.contains("warning: --estimate-height"), "{err}");
    // `eval-range --estimate-height`: the tag filter estimates the height too, on a held-out
    // capture, and follows the tag closer than held at 1.0 m (measured: 0.043 and 0.022 m
    // without and with the model, height 0.108 and 0.051 m off; held, 0.067 and 0.063 m).
    let (held, held_truth) =
        common::vacuum::write_scene_capture(&dir, "hand-held-rising", 25.0, 81);
    let model = dir.join("m.json");
    let run = |extra: &[&str]| {
        let mut args = vec!["--tag-height", "1.0"];
        args.extend_from_slice(extra);
        let (ok, out, err) = eval_range(&model, &held, &held_truth, &args);
        assert!(ok, "{out}\n{err}");
        out
    };
    let estimated = run(&["--estimate-height"]);
    let fixed = run(&[]);
    // Without the model, then with it.
    let heights: Vec<f64> = estimated
        .split("(height ")
        .skip(1)
        .filter_map(|r| r.split_once(" m)")?.0.parse().ok())
        .collect();
    assert!(!fixed.contains("(height "), "{fixed}");
    let (est, fix) = (scores(&estimated), scores(&fixed));
    let [plain, corrected] = heights[..] else {
        panic!("two heights scored: {estimated}");
    };
    // The swing is 0.21 m RMS. Without the model, the ranges' pose-dependent bias (±6 cm)
    // passes into the height, which they tell only through the anchors' height spread.
    assert!(
        plain < 0.15,
        "height {plain} m RMS off without the model: {estimated}"
    );
    assert!(
        corrected < 0.1,
        "height {corrected} m RMS off with it: {estimated}"
    );
    assert!(
        est.tag_without < 0.8 * fix.tag_without && est.tag_with < 0.5 * fix.tag_with,
        "{} / {} m with the height estimated, {} / {} m held",
        est.tag_without,
        est.tag_with,
        fix.tag_without,
        fix.tag_with
    );
    let (c, _) = common::vacuum::write_scene_capture(&dir, "hand-held-tag", 20.0, 71);
    let err = calibrate_without_truth(&c, &dir.join("m2.json"), 1.0, &["--estimate-height"]);
    assert!(
        err.contains("warning: --estimate-height: the anchors' antennas lie within 0.00 m"),
        "{err}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
