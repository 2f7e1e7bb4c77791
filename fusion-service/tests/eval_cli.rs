//! `fusion-service eval` as a user runs it: a capture in, the map, tracks and presence out —
//! the same output on every run.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use cirrus_edge::sim::{Scene, Simulator};
use cirrus_protocol::capture::CaptureWriter;
use serde_json::Value;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cirrus-eval-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// `seconds` of the four-device living room as a capture file.
fn capture(name: &str, seconds: f64) -> PathBuf {
    let scene_path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../edge-node/scenes/four-devices-walker.toml");
    let scene = Scene::from_toml_str(&std::fs::read_to_string(scene_path).unwrap()).unwrap();
    let path = scratch(name);
    let mut file = std::io::BufWriter::new(std::fs::File::create(&path).unwrap());
    let (mut writer, header) = CaptureWriter::new(&scene.capture_header().unwrap()).unwrap();
    writeln!(file, "{header}").unwrap();
    let mut sim = Simulator::new(scene).unwrap();
    sim.run_until(seconds, &mut |e| {
        if let Some(r) = e.into_record() {
            writeln!(file, "{}", writer.record(&r).unwrap()).unwrap();
        }
    });
    file.flush().unwrap();
    path
}

fn eval(capture: &Path, config: &Path, out: &Path, mode: &str) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
        .args(["eval", capture.to_str().unwrap()])
        .args(["--out", out.to_str().unwrap()])
        .args(["--mode", mode])
        .args(["--config", config.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::read_to_string(out).unwrap()
}

#[test]
fn eval_is_deterministic_and_writes_the_documented_lines() {
    let cap = capture("walker.jsonl", 20.0);
    let config = scratch("fusion.toml");
    std::fs::write(
        &config,
        "site = \"home\"\n\
         [map]\nreference = { surveyed = { \"1\" = [0.4, 0.4], \"2\" = [4.6, 0.4], \
         \"3\" = [4.6, 3.6] } }\n\
         [floor]\nmin = [0.0, 0.0]\nmax = [5.0, 4.0]\n\
         [[zone]]\nname = \"living-room\"\n\
         polygon = [[0.0, 0.0], [5.0, 0.0], [5.0, 4.0], [0.0, 4.0]]\n\
         [filter.extensions.cfar]\nenabled = true\n",
    )
    .unwrap();
    let first = eval(&cap, &config, &scratch("a.jsonl"), "default");
    let second = eval(&cap, &config, &scratch("b.jsonl"), "default");
    assert_eq!(first, second, "same capture and configuration, same output");
    let lines: Vec<Value> = first
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    // The map: the last one has all four devices where the scene put them (surveyed frame).
    let map = lines.iter().rev().find(|l| l["type"] == "devices").unwrap();
    let p = &map["positions"];
    for (id, x, y) in [
        ("1", 0.4, 0.4),
        ("2", 4.6, 0.4),
        ("3", 4.6, 3.6),
        ("4", 0.4, 3.6),
    ] {
        let (mx, my) = (p[id][0].as_f64().unwrap(), p[id][1].as_f64().unwrap());
        assert!(
            ((mx - x).powi(2) + (my - y).powi(2)).sqrt() < 0.1,
            "device {id} at {mx}, {my}"
        );
    }
    // Tracks: one person, reported at 10 Hz once found, inside the room.
    let tracks: Vec<&Value> = lines.iter().filter(|l| l["type"] == "track").collect();
    let present = tracks.iter().filter(|l| l["present"] == true).count();
    assert!(present > 100, "{present} present track lines in 20 s");
    for l in &tracks {
        for k in ["t", "x", "y"] {
            assert!(l[k].is_f64(), "{l}");
        }
        assert!(l["id"].is_u64(), "{l}");
        let (x, y) = (l["x"].as_f64().unwrap(), l["y"].as_f64().unwrap());
        assert!((-0.5..5.5).contains(&x) && (-0.5..4.5).contains(&y), "{l}");
    }
    // Trails: a point per report of each track, at the report's time (the trails are
    // completed at the end), and nothing else; the track's last line, its end, is no report.
    let key = |l: &Value| {
        (
            l["id"].as_u64().unwrap(),
            l["t"].as_f64().unwrap().to_bits(),
        )
    };
    let trail: std::collections::BTreeSet<(u64, u64)> = lines
        .iter()
        .filter(|l| l["type"] == "trail")
        .map(key)
        .collect();
    let mut reports: std::collections::BTreeMap<u64, Vec<(u64, u64)>> = Default::default();
    for l in &tracks {
        reports.entry(key(l).0).or_default().push(key(l));
    }
    let mut all = std::collections::BTreeSet::new();
    for lines in reports.values() {
        let (_, before_end) = lines.split_last().unwrap();
        for k in before_end {
            assert!(trail.contains(k), "no trail point for report {k:?}");
        }
        all.extend(lines.iter().copied());
    }
    assert!(trail.is_subset(&all), "trail points at no report's time");
    for l in lines.iter().filter(|l| l["type"] == "trail") {
        let (x, y) = (l["x"].as_f64().unwrap(), l["y"].as_f64().unwrap());
        assert!((-0.5..5.5).contains(&x) && (-0.5..4.5).contains(&y), "{l}");
        assert!(l["present"].is_boolean(), "{l}");
    }
    // Presence: the living room became occupied with one person.
    assert!(lines.iter().any(|l| l["type"] == "presence"
        && l["zone"] == "living-room"
        && l["occupied"] == true
        && l["count"] == 1));
    // Thesis mode: one estimate, id 1, always present.
    let thesis = eval(&cap, &config, &scratch("c.jsonl"), "thesis");
    let ids: std::collections::BTreeSet<u64> = thesis
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .filter(|l| l["type"] == "track")
        .map(|l| l["id"].as_u64().unwrap())
        .collect();
    assert_eq!(ids.into_iter().collect::<Vec<_>>(), vec![1]);
}

#[test]
fn a_bad_configuration_exits_64_naming_the_key_and_the_file() {
    let cap = capture("short.jsonl", 1.0);
    let config = scratch("bad.toml");
    std::fs::write(&config, "site = \"home\"\n[tracker]\nparticles = 0\n").unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
        .args(["eval", cap.to_str().unwrap()])
        .args(["--out", scratch("x.jsonl").to_str().unwrap()])
        .args(["--config", config.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(64));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("tracker.particles") && err.contains("bad.toml"),
        "{err}"
    );
}
