//! The Python consumer of docs/consumers.md (`docs/examples/cirrus_client.py`, eclipse-zenoh
//! from PyPI, installed by `.ci/run`) against a running service: it gets the five state parts
//! and presence changes.

mod common;

use std::path::PathBuf;
use std::process::Command;

use common::{free_port, Demo};

#[test]
fn the_python_client_queries_the_state_and_hears_presence() {
    let python_ok = Command::new("python3")
        .args(["-c", "import zenoh"])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        python_ok,
        "python3 with eclipse-zenoh is needed: `pip install eclipse-zenoh==1.10.2` (.ci/run does it)"
    );
    let port = free_port();
    let mut demo = Demo::start(&["--port", &port.to_string()]);
    // Wait until a room is occupied, so that every part has something to say.
    demo.wait_for(": occupied, 1 person");
    let script =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/examples/cirrus_client.py");
    // Zones are reported at least every 10 s: 11 s hears each at least once.
    let out = Command::new("python3")
        .arg(&script)
        .args([
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--site",
            "home",
            "--seconds",
            "11",
        ])
        .output()
        .unwrap();
    demo.kill();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let mut parts: Vec<&str> = lines.iter().filter_map(|l| l["state"].as_str()).collect();
    parts.sort_unstable();
    assert_eq!(parts, vec!["map", "nodes", "tags", "tracks", "zones"]);
    for l in lines.iter().filter(|l| l["state"].is_string()) {
        assert_eq!(l["v"], 1, "{l}");
        assert_eq!(l["site"], "home", "{l}");
    }
    let map = lines.iter().find(|l| l["state"] == "map").unwrap();
    assert_eq!(map["devices"].as_array().unwrap().len(), 4);
    let presence: Vec<&serde_json::Value> =
        lines.iter().filter(|l| l["presence"].is_object()).collect();
    let zones: std::collections::BTreeSet<&str> = presence
        .iter()
        .filter_map(|l| l["presence"]["zone"].as_str())
        .collect();
    assert_eq!(
        zones.into_iter().collect::<Vec<_>>(),
        vec!["kitchen", "living-room"],
        "{presence:?}"
    );
    assert!(presence.iter().any(|l| l["presence"]["occupied"] == true));
}
