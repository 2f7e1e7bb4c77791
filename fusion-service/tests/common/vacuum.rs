//! Simulated captures of the robot vacuum (edge-node/scenes/vacuum-tag.toml), or of another
//! tag scene, and their truth.

use std::collections::BTreeMap;
use std::path::PathBuf;

use cirrus_edge::sim::Scene;
use cirrus_fusion::aoa::data::PoseTrack;
use cirrus_protocol::capture::Capture;
use cirrus_protocol::DeviceId;

/// `seconds` of the vacuum scene, with `seed` (its noise, clocks and medium access) or the
/// scene's own: the capture and the tags' true poses.
pub fn simulate_seed(seconds: f64, seed: Option<u64>) -> (Capture, BTreeMap<DeviceId, PoseTrack>) {
    simulate_scene("vacuum-tag", seconds, seed)
}

/// `seconds` of `edge-node/scenes/<name>.toml`, with `seed` or the scene's own.
pub fn simulate_scene(
    name: &str,
    seconds: f64,
    seed: Option<u64>,
) -> (Capture, BTreeMap<DeviceId, PoseTrack>) {
    let path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../edge-node/scenes/{name}.toml"));
    let mut scene = Scene::from_toml_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    if let Some(s) = seed {
        scene.seed = s;
    }
    cirrus_fusion::aoa::data::simulate(scene, seconds).unwrap()
}

/// A capture file and its truth file of `seconds` of the vacuum scene with `seed`.
pub fn write_capture(dir: &std::path::Path, seconds: f64, seed: u64) -> (PathBuf, PathBuf) {
    write_scene_capture(dir, "vacuum-tag", seconds, seed)
}

/// A capture file and its truth file of `seconds` of scene `name` with `seed`.
pub fn write_scene_capture(
    dir: &std::path::Path,
    name: &str,
    seconds: f64,
    seed: u64,
) -> (PathBuf, PathBuf) {
    use cirrus_protocol::capture::CaptureWriter;
    let (capture, truth) = simulate_scene(name, seconds, Some(seed));
    let (mut w, head) = CaptureWriter::new(&capture.header).unwrap();
    let mut text = head + "\n";
    for r in &capture.records {
        text.push_str(&w.record(r).unwrap());
        text.push('\n');
    }
    let c = dir.join(format!("{name}-{seed}.jsonl"));
    std::fs::write(&c, text).unwrap();
    let mut t = String::new();
    for (id, track) in &truth {
        for (time, p) in &track.poses {
            // The antenna's height, as the simulator's truth lines give it.
            let z = track
                .height_at(*time)
                .map_or(String::new(), |z| format!(",\"z\":{z}"));
            t.push_str(&format!(
                "{{\"type\":\"tag\",\"t\":{time},\"id\":\"{}\",\"x\":{},\"y\":{},\"heading\":{}{z}}}\n",
                id.0, p[0], p[1], p[2]
            ));
        }
    }
    let tp = dir.join(format!("{name}-{seed}.truth.jsonl"));
    std::fs::write(&tp, t).unwrap();
    (c, tp)
}
