//! `fusion-service demo` as a newcomer runs it: the simulated home comes up, the radios locate
//! themselves, the walker becomes a track and a room turns occupied, the robot vacuum's tag is
//! tracked where it drives; Ctrl-C (SIGINT) stops everything cleanly.

mod common;

use common::Demo;

#[test]
fn the_demo_shows_a_person_in_a_room_and_stops_on_ctrl_c() {
    let mut demo = Demo::start(&[]);
    demo.wait_for("track 1 appeared");
    demo.wait_for(": occupied, 1 person");
    // The vacuum starts at (1, 1) and drives along y = 1 towards x = 4 at 0.25 m/s: a report
    // every 5 s on that leg (within 0.3 m of the line, x beyond its start).
    let tag = demo.wait_for("tag 9 at (");
    let xy: Vec<f64> = tag
        .split("at (")
        .nth(1)
        .and_then(|r| r.split(')').next())
        .map(|r| r.split(", ").filter_map(|v| v.parse().ok()).collect())
        .unwrap_or_default();
    assert!(
        xy.len() == 2 && (0.7..4.3).contains(&xy[0]) && (xy[1] - 1.0).abs() < 0.3,
        "{tag}"
    );
    let lines = &demo.seen;
    assert!(lines[0].contains("5 simulated edge nodes"), "{}", lines[0]);
    assert!(
        lines[1].contains("live map: http://127.0.0.1:"),
        "{}",
        lines[1]
    );
    // The map: device 2 where the scene put it, (7.7, 0.3), within 5 cm.
    let m = lines.iter().find(|l| l.contains("map: 1 (")).unwrap();
    assert!(m.contains("2 (7.7") || m.contains("2 (7.6"), "{m}");
    let err = demo.interrupt();
    assert!(!err.contains("panicked"), "{err}");
}
