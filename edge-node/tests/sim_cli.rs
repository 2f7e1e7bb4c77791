//! `edge-node sim` as a user runs it: a scene in, a readable capture and its ground truth out.

use std::path::PathBuf;
use std::process::Command;

use cirrus_protocol::capture::{self, OnBadLine, Record};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cirrus-sim-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn writes_a_capture_and_its_ground_truth() {
    let scene = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/vacuum-tag.toml");
    let (cap, truth) = (scratch("vac.jsonl"), scratch("vac-truth.jsonl"));
    let out = Command::new(env!("CARGO_BIN_EXE_edge-node"))
        .args([
            "sim",
            scene.to_str().unwrap(),
            "--duration",
            "2",
            "--capture",
            cap.to_str().unwrap(),
            "--truth",
            truth.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("real time"));
    // The capture reads back completely, in time order, with every record kind the scene makes.
    let c = capture::read_str(&std::fs::read_to_string(&cap).unwrap(), OnBadLine::Stop).unwrap();
    assert_eq!(c.header.site.as_str(), "lab");
    assert_eq!(c.header.devices.len(), 6);
    assert!(
        c.header.devices.iter().filter(|d| d.pos.is_some()).count() == 5,
        "the five surveyed anchors"
    );
    let kinds = |f: fn(&Record) -> bool| c.records.iter().filter(|r| f(r)).count();
    assert!(kinds(|r| matches!(r, Record::Cir(_))) > 1000);
    assert!(kinds(|r| matches!(r, Record::Range(_))) > 100);
    let odometry = kinds(|r| matches!(r, Record::Odometry(_)));
    assert!((130..=133).contains(&odometry), "66 Hz for 2 s: {odometry}");
    // Ground truth: the devices first, then the tag at 100 Hz.
    let text = std::fs::read_to_string(&truth).unwrap();
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines[0]["type"], "devices");
    assert_eq!(
        lines[0]["positions"]["3"],
        serde_json::json!([4.0, 4.1, 0.9])
    );
    let tags: Vec<&serde_json::Value> = lines[1..].iter().filter(|l| l["type"] == "tag").collect();
    assert_eq!(tags.len(), 200);
    assert_eq!(tags[0]["id"], "9");
    for l in &tags {
        for k in ["t", "x", "y", "heading"] {
            assert!(l[k].is_f64(), "{l}");
        }
    }
}

#[test]
fn a_bad_scene_names_the_key_and_the_file() {
    let scene = scratch("bad-scene.toml");
    std::fs::write(&scene, "[room]\nsize = [4.0, 4.0]\n[[device]]\nid = 1\npos = [1.0, 1.0, 9.0]\n[[device]]\nid = 2\npos = [2.0, 2.0, 1.0]\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_edge-node"))
        .args([
            "sim",
            scene.to_str().unwrap(),
            "--capture",
            "/dev/null",
            "--truth",
            "/dev/null",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(64));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("device[0].pos") && e.contains("bad-scene.toml"),
        "{e}"
    );
}
