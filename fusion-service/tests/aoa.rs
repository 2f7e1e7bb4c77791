//! The angle-of-arrival network on the simulated robot vacuum (edge-node/scenes/vacuum-tag.toml:
//! its antenna shapes the first pulse by the angle of arrival): windows cut as the live node
//! cuts them and labelled from ground truth train a small network well above chance; the model
//! round-trips through safetensors + JSON, and a model that does not match its metadata is
//! refused with the reason; training is deterministic for a seed.

mod common;

use common::fusion;

use std::collections::BTreeMap;
use std::path::Path;

use cirrus_fusion::aoa::data::{label, tag_cirs, PoseTrack};
use cirrus_fusion::aoa::model::{metadata_path, AoaNet, ModelError};
use cirrus_fusion::aoa::train::{train, Provenance, Sample, TrainParams};
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

/// `seconds` of the vacuum scene: its capture and the tags' true poses.
fn simulate(seconds: f64) -> (Capture, BTreeMap<DeviceId, PoseTrack>) {
    common::vacuum::simulate_seed(seconds, None)
}

fn samples(seconds: f64) -> Vec<Sample> {
    let (capture, truth) = simulate(seconds);
    let (cirs, _) = tag_cirs(&capture, &[DeviceId(9)]).unwrap();
    label(&cirs, &truth, 0.1)
        .into_iter()
        .map(|(_, s)| s)
        .collect()
}

fn small() -> TrainParams {
    TrainParams {
        hidden: vec![64, 64],
        batch: 256,
        max_epochs: 25,
        patience: 4,
        ..TrainParams::default()
    }
}

fn provenance() -> Provenance {
    Provenance {
        antenna: "sim three-pulse".into(),
        device: "dw1000".into(),
        labels: "truth".into(),
        captures: vec!["vacuum-tag.toml".into()],
    }
}

#[test]
fn a_network_learns_the_simulated_antenna_and_round_trips() {
    let data = samples(30.0);
    assert!(data.len() > 3000, "{} samples", data.len());
    let mut epochs = Vec::new();
    let net = train(
        &data,
        &small(),
        &provenance(),
        &mut Pcg64Mcg::seed_from_u64(1),
        &mut |e| {
            epochs.push(*e);
            std::ops::ControlFlow::Continue(())
        },
    )
    .unwrap();
    let first = epochs[0];
    let best = net.meta.training.validation_below_15deg;
    eprintln!(
        "{} samples, {} epochs, {:.1} % below 15°",
        data.len(),
        epochs.len(),
        100.0 * best
    );
    // Chance is 30°/360° = 8 %; the loss starts near ln 256 = 5.5.
    assert!(best > 0.3, "{:.1} % of MAP errors below 15°", 100.0 * best);
    assert!(net.meta.training.validation_loss < first.validation_loss);
    assert!(first.validation_loss < 6.0);
    assert_eq!(net.meta.training.epochs, epochs.len());

    // Saved and loaded, it predicts the same.
    let dir = std::env::temp_dir().join(format!("cirrus-aoa-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("vacuum.safetensors");
    net.save(&path).unwrap();
    let back = AoaNet::load(&path).unwrap();
    let rows: Vec<_> = data.iter().take(20).map(|s| s.features).collect();
    assert_eq!(net.predict(&rows).unwrap(), back.predict(&rows).unwrap());
    for p in back.predict(&rows).unwrap() {
        assert_eq!(p.len(), 256);
        assert!((p.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    }

    // Metadata that does not describe the weights is refused, naming what is wrong.
    let meta = metadata_path(&path);
    let good = std::fs::read_to_string(&meta).unwrap();
    for ((from, to), expect) in [
        (
            ("\"bins\": 256", "\"bins\": 128"),
            "out.weight is [256, 64], the metadata makes it [128, 64]",
        ),
        (
            (
                "\"hidden\": [\n    64,\n    64\n  ]",
                "\"hidden\": [\n    64\n  ]",
            ),
            "is not part of this network",
        ),
    ] {
        assert!(good.contains(from), "{good}");
        std::fs::write(&meta, good.replace(from, to)).unwrap();
        let err = AoaNet::load(&path).unwrap_err();
        assert!(matches!(err, ModelError::Mismatch { .. }), "{err}");
        assert!(err.to_string().contains(expect), "{err}");
    }
    std::fs::write(&meta, good.replace("\"version\": 1", "\"version\": 2")).unwrap();
    let err = AoaNet::load(&path).unwrap_err().to_string();
    assert!(err.contains("version 2"), "{err}");
    std::fs::write(&meta, &good).unwrap();
    std::fs::write(&path, b"not a model").unwrap();
    assert!(matches!(
        AoaNet::load(&path),
        Err(ModelError::Mismatch { .. })
    ));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let data = samples(15.0);
    let p = TrainParams {
        max_epochs: 2,
        ..small()
    };
    let run = |seed| {
        let mut v = Vec::new();
        train(
            &data,
            &p,
            &provenance(),
            &mut Pcg64Mcg::seed_from_u64(seed),
            &mut |e| {
                v.push(e.validation_loss);
                std::ops::ControlFlow::Continue(())
            },
        )
        .unwrap();
        v
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7), run(8));
}

/// The AOA updates `eval` reports on stderr.
fn aoa_updates(stderr: &str) -> u64 {
    stderr
        .split("tags: ")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no tag counts in {stderr}"))
}

fn os<'a>(v: &[&'a str]) -> Vec<&'a std::ffi::OsStr> {
    v.iter().map(|s| std::ffi::OsStr::new(*s)).collect()
}

/// `fusion-service eval CAPTURE --config CONFIG --out TRACKS`, which must succeed: its stderr.
fn eval(capture: &Path, config: &Path, tracks: &Path) -> String {
    let mut args = os(&["eval"]);
    args.extend([
        capture.as_os_str(),
        "--config".as_ref(),
        config.as_os_str(),
        "--out".as_ref(),
        tracks.as_os_str(),
    ]);
    let (ok, _, err) = fusion(&args);
    assert!(ok, "{err}");
    err
}

/// The position RMSE of tag 9's `"tag"` lines in `tracks` after 10 s against the truth file
/// `truth`, and how many lines it is over.
fn tag_rmse(tracks: &Path, truth: &Path) -> (f64, u32) {
    let truth =
        cirrus_fusion::aoa::data::read_truth(&std::fs::read_to_string(truth).unwrap()).unwrap();
    let truth = &truth[&DeviceId(9)];
    let (mut se, mut n) = (0.0, 0);
    for line in std::fs::read_to_string(tracks).unwrap().lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        if v["type"] != "tag" || v["t"].as_f64().unwrap() < 10.0 {
            continue;
        }
        assert_eq!(v["id"], "9");
        let q = truth.at(v["t"].as_f64().unwrap(), 0.1).unwrap();
        se += (v["x"].as_f64().unwrap() - q[0]).powi(2) + (v["y"].as_f64().unwrap() - q[1]).powi(2);
        n += 1;
    }
    ((se / f64::from(n.max(1))).sqrt(), n)
}

#[test]
fn the_commands_train_with_truth_or_fused_labels_and_score() {
    let dir = std::env::temp_dir().join(format!("cirrus-aoa-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c1, t1) = common::vacuum::write_capture(&dir, 25.0, 11);
    let (c2, t2) = common::vacuum::write_capture(&dir, 10.0, 12);
    let model = dir.join("m.safetensors");
    let small = ["--hidden", "64,64", "--max-epochs", "6"];
    let mut args = os(&["train-aoa"]);
    args.extend([
        c1.as_os_str(),
        "--truth".as_ref(),
        t1.as_os_str(),
        "--out".as_ref(),
        model.as_os_str(),
    ]);
    args.extend(os(&small));
    let (ok, _, err) = fusion(&args);
    assert!(ok, "{err}");
    assert!(
        err.contains("epoch   1: train loss"),
        "progress is shown: {err}"
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("m.json")).unwrap()).unwrap();
    assert_eq!(meta["training"]["labels"], "truth");
    assert_eq!(meta["hidden"], serde_json::json!([64, 64]));

    // Scored on the other capture.
    let mut args = os(&["eval-aoa"]);
    args.extend([
        model.as_os_str(),
        c2.as_os_str(),
        "--truth".as_ref(),
        t2.as_os_str(),
    ]);
    let (ok, out, err) = fusion(&args);
    assert!(ok, "{err}");
    let share = |out: &str, key: &str| -> f64 {
        let at = out.find(key).unwrap_or_else(|| panic!("{key:?} in {out}"));
        out[at + key.len()..]
            .trim_start()
            .split(' ')
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let single = share(&out, "MAP error < 15°:");
    // Chance is 8.3 %; six epochs of a small network on 25 s do better.
    assert!(single > 15.0 && single <= 100.0, "{out}");
    assert!(out.contains("calibration error"), "{out}");

    // The live path, offline: `eval` with the tag configured tracks it on the self-localised
    // map (fixed to the surveyed anchors) near its true pose from its ranges and odometry;
    // with the model loaded, every CIR window of the tag becomes an AOA update. (How much
    // the AOA adds depends on the model: `cargo bench -p cirrus-tests --bench aoa`.)
    let tags_toml = |extra: &str| {
        format!(
            "site = \"lab\"\n[map]\nreference = {{ surveyed = {{ \"1\" = [0.2, 0.2], \"2\" = [4.0, 0.2], \
             \"3\" = [4.0, 4.1], \"4\" = [0.2, 4.1], \"5\" = [2.1, 4.1] }} }}\n[tags]\nids = [9]\n{extra}"
        )
    };
    let config = dir.join("tags.toml");
    let tracks = dir.join("tracks.jsonl");
    let run = |toml: String| {
        std::fs::write(&config, toml).unwrap();
        eval(&c1, &config, &tracks)
    };
    run(tags_toml(""));
    let (rmse, n) = tag_rmse(&tracks, &t1);
    assert!(n > 100, "{n} tag poses after 10 s");
    assert!(rmse < 0.2, "tag RMSE {rmse:.3} m over {n} poses");
    let err = run(tags_toml("model = \"m.safetensors\"\nmin_accuracy = 0.0\n"));
    assert!(aoa_updates(&err) > 10_000, "{err}");
    // The guard: a model whose validation share is below `min_accuracy` is not used.
    let err = run(tags_toml("model = \"m.safetensors\"\nmin_accuracy = 1.0\n"));
    assert_eq!(aoa_updates(&err), 0, "{err}");

    // Without motion capture: labels from the range + odometry filter.
    let fused = dir.join("fused.safetensors");
    let mut args = os(&["train-aoa"]);
    args.extend([
        c1.as_os_str(),
        "--fused".as_ref(),
        "--out".as_ref(),
        fused.as_os_str(),
    ]);
    args.extend(os(&small));
    let (ok, _, err) = fusion(&args);
    assert!(ok, "{err}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("fused.json")).unwrap()).unwrap();
    assert_eq!(meta["training"]["labels"], "fused");

    // Leave one capture out: a line per fold and the mean.
    let mut args = os(&["eval-aoa", "--leave-one-out"]);
    args.extend([
        c1.as_os_str(),
        c2.as_os_str(),
        "--truth".as_ref(),
        t1.as_os_str(),
        "--truth".as_ref(),
        t2.as_os_str(),
    ]);
    args.extend(os(&["--hidden", "32", "--max-epochs", "2"]));
    let (ok, out, err) = fusion(&args);
    assert!(ok, "{err}");
    assert_eq!(out.matches("held out").count(), 2, "{out}");
    assert!(out.contains("mean over folds"), "{out}");

    // Mistakes are named.
    let mut args = os(&["train-aoa"]);
    args.extend([
        c1.as_os_str(),
        c2.as_os_str(),
        "--truth".as_ref(),
        t1.as_os_str(),
        "--out".as_ref(),
        model.as_os_str(),
    ]);
    let (ok, _, err) = fusion(&args);
    assert!(!ok && err.contains("2 captures but 1 truth files"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Learning on the go, through `eval` (the live code path, training in-line): the tag starts
/// without a model; windows labelled by its range + odometry filter train networks; the first
/// that scores at least `min_accuracy` on the newest windows is used for AOA updates, and a
/// later one replaces it only if it scores `margin` better.
#[test]
fn the_service_learns_a_model_on_the_go() {
    let dir = std::env::temp_dir().join(format!("cirrus-aoa-learn-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c, _) = common::vacuum::write_capture(&dir, 30.0, 13);
    let config = dir.join("learn.toml");
    std::fs::write(
        &config,
        "site = \"lab\"\n[map]\nreference = { surveyed = { \"1\" = [0.2, 0.2], \"2\" = [4.0, 0.2], \
         \"3\" = [4.0, 4.1], \"4\" = [0.2, 4.1], \"5\" = [2.1, 4.1] } }\n[tags]\nids = [9]\n\
         min_accuracy = 0.3\n[tags.learn]\nout = \"learnt.safetensors\"\nkeep_every = 2\n\
         min_samples = 3000\nretrain_after = 3000\nmin_interval_s = 4\nhidden = [64, 64]\n\
         max_epochs = 30\nbatch = 256\n",
    )
    .unwrap();
    let tracks = dir.join("tracks.jsonl");
    let err = eval(&c, &config, &tracks);
    let verdicts: Vec<serde_json::Value> = std::fs::read_to_string(&tracks)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter(|v| v["type"] == "aoa-model")
        .collect();
    assert!(verdicts.len() >= 2, "{verdicts:?}");
    let mut in_use: Option<f64> = None;
    for v in &verdicts {
        let new = v["candidate"].as_f64().expect("trained and scored");
        // Chance is 30° of 360°: labels from the range + odometry filter teach the antenna.
        // Over ten random streams of the core (`seed` 0–9 in this configuration,
        // 2026-12-24) the first network scored 0.352–0.545, the second 0.386–0.430.
        assert!(new > 0.2, "{v}");
        let current = v["current"].as_f64();
        assert_eq!(current.is_some(), in_use.is_some(), "{v}");
        let better = new >= 0.3 && current.is_none_or(|c| new >= c + 0.02);
        assert_eq!(v["accepted"], better, "{v}");
        if better {
            in_use = Some(new);
        }
    }
    assert!(in_use.is_some(), "a network was accepted: {verdicts:?}");
    assert!(aoa_updates(&err) > 1000, "{err}");
    assert!(
        !dir.join("learnt.safetensors").exists(),
        "eval does not save models"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// A tag with an IMU and no odometry (the hand-held tag): `train-aoa --fused` labels its
/// windows with its range + IMU filter's estimates, and learning on the go in `eval` does the
/// same; the network learnt is then used by the IMU filter, which keeps the tag near its
/// true pose.
#[test]
fn a_tag_with_an_imu_is_labelled_by_its_imu_filter_and_learns_its_antenna() {
    let dir = std::env::temp_dir().join(format!("cirrus-aoa-imu-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (c, t) = common::vacuum::write_scene_capture(&dir, "hand-held-tag", 30.0, 71);
    let fused = dir.join("fused.safetensors");
    let mut args = os(&["train-aoa"]);
    args.extend([
        c.as_os_str(),
        "--fused".as_ref(),
        "--out".as_ref(),
        fused.as_os_str(),
    ]);
    args.extend(os(&["--hidden", "64,64", "--max-epochs", "6"]));
    let (ok, _, err) = fusion(&args);
    assert!(ok, "{err}");
    // "…: N CIR windows of tag(s) [9], M labelled": the IMU filter settles within seconds.
    let counts: Vec<u64> = err
        .split("CIR windows of tag(s) [9], ")
        .nth(1)
        .and_then(|s| s.split(" labelled").next())
        .into_iter()
        .filter_map(|s| s.parse().ok())
        .collect();
    assert!(counts.first().is_some_and(|n| *n > 5000), "{err}");
    let mut args = os(&["eval-aoa"]);
    args.extend([
        fused.as_os_str(),
        c.as_os_str(),
        "--truth".as_ref(),
        t.as_os_str(),
    ]);
    let (ok, out, err) = fusion(&args);
    assert!(ok, "{err}");
    let single: f64 = out
        .split("MAP error < 15°:")
        .nth(1)
        .and_then(|s| s.trim_start().split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{out}"));
    // Chance is 8.3 %: labels from ranges and the IMU teach the antenna.
    assert!(single > 15.0, "{out}");

    // On the go: no model at the start, the IMU filter's labels train one, and the IMU filter
    // takes its AOA updates. The core's random stream (the people's filters share it) moves
    // what the networks trained on these 20 s score: over ten streams (`seed` 0–9 in this
    // configuration, 2026-12-24) the first scored 0.237–0.316 of windows below 15° (chance
    // 0.083), the second 0.260–0.313, and the better of the two at least 0.269. Accepted from
    // 0.22, 2.6 times chance and 0.05 below the worst of those.
    let config = dir.join("learn.toml");
    std::fs::write(
        &config,
        "site = \"lab\"\n[map]\nreference = { surveyed = { \"1\" = [0.2, 0.2], \"2\" = [4.0, 0.2], \
         \"3\" = [4.0, 4.1], \"4\" = [0.2, 4.1], \"5\" = [2.1, 4.1] } }\n[tags]\nids = [9]\n\
         height_m = 1.0\nanchor_height_m = 0.9\nmin_accuracy = 0.22\n[tags.learn]\nout = \"learnt.safetensors\"\n\
         keep_every = 1\nmin_samples = 3000\nretrain_after = 3000\nmin_interval_s = 10\n\
         hidden = [64, 64]\nmax_epochs = 30\nbatch = 256\n",
    )
    .unwrap();
    let tracks = dir.join("tracks.jsonl");
    let err = eval(&c, &config, &tracks);
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&tracks)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let verdicts: Vec<_> = lines.iter().filter(|v| v["type"] == "aoa-model").collect();
    assert!(
        verdicts.iter().any(|v| v["accepted"] == true),
        "a network was accepted: {verdicts:?}\n{err}"
    );
    assert!(aoa_updates(&err) > 1000, "{err}");
    // "… AOA (N applied by IMU filters)": the tag's pose comes from its IMU filter, which
    // takes them.
    let by_imu: u64 = err
        .split("AOA (")
        .nth(1)
        .and_then(|s| s.split(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{err}"));
    assert!(by_imu > 1000, "{err}");
    let (rmse, n) = tag_rmse(&tracks, &t);
    assert!(n > 100, "{n} tag poses after 10 s");
    // The IMU filter alone reaches about 0.04 m here (docs/range-model.md).
    assert!(rmse < 0.1, "tag RMSE {rmse:.3} m over {n} poses");
    let _ = std::fs::remove_dir_all(&dir);
}
