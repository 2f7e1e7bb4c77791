//! The whole thesis pipeline on the simulated radio: self-localization, the edge filters and
//! the P5 §5.2 particle filter track a walking person. `cargo bench -p cirrus-tests --bench
//! sim_pipeline` prints the figures for every scene.

use cirrus_edge::cir_filter::Params;
use cirrus_tests::pipeline::{scene, track_thesis};

#[test]
fn the_thesis_pipeline_tracks_a_walker() {
    let run = track_thesis(
        scene("four-devices-walker.toml"),
        &Params::default(),
        30.0,
        1,
    );
    assert!(run.map_error_m < 0.05, "map error {:.3} m", run.map_error_m);
    // After warm-up (5.3 s of CIRs at 188 Hz) and convergence.
    let e: Vec<f64> = run
        .errors
        .iter()
        .filter(|(t, _)| *t > 8.0)
        .map(|(_, e)| *e)
        .collect();
    let rmse = (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
    // The thesis reports 0.33–0.42 m RMSE on its real network (§6.2).
    assert!(e.len() > 1000, "{} estimates", e.len());
    assert!(rmse < 0.6, "RMSE {rmse:.3} m");
}
