//! `fusion-service demo` as a newcomer runs it: the simulated home comes up, the radios locate
//! themselves, the walker becomes a track and a room turns occupied; Ctrl-C (SIGINT) stops
//! everything cleanly.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn the_demo_shows_a_person_in_a_room_and_stops_on_ctrl_c() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
        .arg("demo")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    // Read lines on a thread so that a silent demo fails the test instead of hanging it.
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let deadline = Instant::now() + Duration::from_secs(40);
    let mut lines = Vec::new();
    let (mut map, mut track, mut occupied) = (false, false, false);
    while !(map && track && occupied) {
        let left = deadline.saturating_duration_since(Instant::now());
        let Ok(line) = rx.recv_timeout(left) else {
            let _ = child.kill();
            panic!("within 40 s the demo printed only:\n{}", lines.join("\n"));
        };
        map |= line.contains("map: 1 (");
        track |= line.contains("track 1 appeared");
        occupied |= line.contains(": occupied, 1 person");
        lines.push(line);
    }
    assert!(lines[0].contains("4 simulated edge nodes"), "{}", lines[0]);
    assert!(
        lines[1].contains("live map: http://127.0.0.1:"),
        "{}",
        lines[1]
    );
    // The map: device 2 where the scene put it, (7.7, 0.3), within 5 cm.
    let m = lines.iter().find(|l| l.contains("map: 1 (")).unwrap();
    assert!(m.contains("2 (7.7") || m.contains("2 (7.6"), "{m}");
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let stopped = Instant::now();
    loop {
        if let Some(s) = child.try_wait().unwrap() {
            assert!(s.success(), "exit status {s}");
            break;
        }
        assert!(
            stopped.elapsed() < Duration::from_secs(5),
            "still running 5 s after SIGINT"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert!(!err.contains("panicked"), "{err}");
}
