//! The simulated radio through the edge node's filter: the target paths detected on every
//! channel of a simulated room lie on the ellipses the true position of the person defines
//! (thesis P5 eq. 5.1). `cargo bench -p cirrus-tests --bench sim_pipeline` gives the figures.

use cirrus_edge::cir_filter::Params;
use cirrus_tests::pipeline::{median, run, scene};

#[test]
fn detected_target_paths_lie_on_the_true_ellipses() {
    let d = run(scene("four-devices-walker.toml"), &Params::default(), 30.0);
    let med = median(d.errors_ns.clone());
    let abs_med = median(d.errors_ns.iter().map(|e| e.abs()).collect());
    // The thesis measured a 0.8 ns median target-path error on its real network (§6.2).
    assert!(
        d.rate() > 0.3,
        "target paths in {:.0}% of CIRs after warm-up",
        d.rate() * 100.0
    );
    assert!(med.abs() < 0.7, "median error {med:.2} ns");
    assert!(
        abs_med < 1.2,
        "median |error| {abs_med:.2} ns over {} detections",
        d.errors_ns.len()
    );
}

#[test]
fn an_empty_simulated_room_stays_mostly_quiet_with_cfar() {
    let mut p = Params::default();
    p.extensions.cfar.enabled = true;
    let d = run(scene("empty-room.toml"), &p, 20.0);
    assert!(d.accepted > 10_000);
    assert!(d.rate() < 0.02, "{:.1}% false alarms", d.rate() * 100.0);
}
