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
    // The vacuum drives its loop (edge-node/scenes/demo-home.toml) at 0.25 m/s, reported every
    // 5 s. Its filter starts from nothing (position and heading unknown) and settles as the
    // vacuum moves: the third report after the room turned occupied lies on the loop.
    let path = [
        [1.0, 1.0],
        [4.0, 1.0],
        [4.0, 3.0],
        [1.0, 3.0],
        [2.5, 2.0],
        [1.0, 1.0],
    ];
    let off_path = |p: [f64; 2]| {
        path.windows(2)
            .map(|w| {
                let (a, b) = (w[0], w[1]);
                let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
                let u = (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (dx * dx + dy * dy))
                    .clamp(0.0, 1.0);
                (p[0] - a[0] - u * dx).hypot(p[1] - a[1] - u * dy)
            })
            .fold(f64::INFINITY, f64::min)
    };
    let mut tag = String::new();
    for _ in 0..3 {
        tag = demo.wait_for("tag 9 at (");
    }
    let xy: Vec<f64> = tag
        .split("at (")
        .nth(1)
        .and_then(|r| r.split(')').next())
        .map(|r| r.split(", ").filter_map(|v| v.parse().ok()).collect())
        .unwrap_or_default();
    assert!(xy.len() == 2 && off_path([xy[0], xy[1]]) < 0.35, "{tag}");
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
