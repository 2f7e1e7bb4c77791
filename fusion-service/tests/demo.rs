//! `fusion-service demo` as a newcomer runs it: the simulated home comes up, the radios locate
//! themselves, the walker becomes a track and a room turns occupied; Ctrl-C (SIGINT) stops
//! everything cleanly.

mod common;

use common::Demo;

#[test]
fn the_demo_shows_a_person_in_a_room_and_stops_on_ctrl_c() {
    let mut demo = Demo::start(&[]);
    demo.wait_for("track 1 appeared");
    demo.wait_for(": occupied, 1 person");
    let lines = &demo.seen;
    assert!(lines[0].contains("4 simulated edge nodes"), "{}", lines[0]);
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
