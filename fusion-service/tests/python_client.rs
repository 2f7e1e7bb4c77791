//! The Python consumer of docs/consumers.md (`docs/examples/cirrus_client.py`, eclipse-zenoh
//! from PyPI, installed by `.ci/run`) against a running service: it gets the four state parts
//! and presence changes.

use std::io::{BufRead, BufReader};
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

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
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let mut demo = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
        .args(["demo", "--port", &port.to_string(), "--duration", "60"])
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Wait until a room is occupied, so that every part has something to say.
    let stdout = demo.stdout.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(40);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok(l) if l.contains(": occupied, 1 person") => break,
            Ok(_) => {}
            Err(_) => {
                let _ = demo.kill();
                panic!("the demo found nobody within 40 s");
            }
        }
    }
    std::thread::spawn(move || while rx.recv().is_ok() {});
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
    let _ = demo.kill();
    let _ = demo.wait();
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
    assert_eq!(parts, vec!["map", "nodes", "tracks", "zones"]);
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
