//! The angle-of-arrival network on the simulated robot vacuum (edge-node/scenes/vacuum-tag.toml:
//! its antenna shapes the first pulse by the angle of arrival): windows cut as the live node
//! cuts them and labelled from ground truth train a small network well above chance; the model
//! round-trips through safetensors + JSON, and a model that does not match its metadata is
//! refused with the reason; training is deterministic for a seed.

use std::collections::BTreeMap;
use std::path::PathBuf;

use cirrus_edge::sim::{Event, Scene, Simulator};
use cirrus_fusion::aoa::data::{label, tag_cirs, PoseTrack};
use cirrus_fusion::aoa::model::{metadata_path, AoaNet, ModelError};
use cirrus_fusion::aoa::train::{train, Provenance, Sample, TrainParams};
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;

/// `seconds` of the vacuum scene: its capture and the tags' true poses.
fn simulate(seconds: f64) -> (Capture, BTreeMap<DeviceId, PoseTrack>) {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../edge-node/scenes/vacuum-tag.toml");
    let scene = Scene::from_toml_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let header = scene.capture_header().unwrap();
    let mut sim = Simulator::new(scene).unwrap();
    let mut records = Vec::new();
    let mut truth: BTreeMap<DeviceId, PoseTrack> = BTreeMap::new();
    sim.run_until(seconds, &mut |e| match e {
        Event::Tag(p) => truth
            .entry(p.id)
            .or_default()
            .poses
            .push((p.t, [p.x, p.y, p.heading])),
        other => records.extend(other.into_record()),
    });
    let capture = Capture {
        header,
        records,
        bad_lines: Vec::new(),
        unknown: Vec::new(),
    };
    (capture, truth)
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
        &mut |e| epochs.push(*e),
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
            &mut |e| v.push(e.validation_loss),
        )
        .unwrap();
        v
    };
    assert_eq!(run(7), run(7));
    assert_ne!(run(7), run(8));
}
