//! The default tracker on the simulated radio, through the edge filters' tracking profile and
//! the fusion core (the path of `fusion-service eval`): better than the thesis mode on the same
//! scene, both of two people tracked where six radios see them, and silent in an empty room.
//! `cargo bench -p cirrus-tests --bench tracking` prints the figures for every scene.

use cirrus_tests::pipeline::scene;
use cirrus_tests::tracking::{config_for, evaluate, evaluate_seeds};

#[test]
fn the_default_mode_tracks_a_walker_better_than_the_thesis_mode() {
    let sc = scene("four-devices-walker.toml");
    // Three walks, pooled: one run's RMSE moves by ±0.05 m with the seed (docs/fusion.md).
    let seeds = [sc.seed, sc.seed + 1, sc.seed + 2];
    let thesis = evaluate_seeds(&sc, &config_for(&sc, "thesis", ""), 60.0, 10.0, &seeds).tracks;
    let both = evaluate_seeds(&sc, &config_for(&sc, "default", ""), 60.0, 10.0, &seeds);
    let (default, trail) = (&both.tracks, &both.trails);
    // 3 × 50 s scored at 10 Hz: about 1 500 samples each.
    assert!(
        default.errors.len() > 1300,
        "{} samples",
        default.errors.len()
    );
    assert!(default.rmse() < 0.3, "default RMSE {:.3} m", default.rmse());
    assert!(
        default.rmse() < 0.8 * thesis.rmse(),
        "default {:.3} m vs thesis {:.3} m",
        default.rmse(),
        thesis.rmse()
    );
    assert!(
        default.min_coverage() > 0.9,
        "coverage {:.2}",
        default.min_coverage()
    );
    // The trails use half a second more of the evidence for each point: a smoother must do
    // better than the filter it smooths (twelve seeds: a third less error, docs/fusion.md),
    // on as many samples.
    assert!(
        trail.rmse() < 0.85 * default.rmse(),
        "trail {:.3} m vs track {:.3} m",
        trail.rmse(),
        default.rmse()
    );
    assert!(
        trail.min_coverage() > 0.9,
        "trail coverage {:.2}",
        trail.min_coverage()
    );
}

#[test]
fn with_six_radios_both_of_two_people_are_tracked() {
    // The two-person flat with six radios: each person is the nearer one, so sends the first
    // echo, on enough ellipses most of the time (with four, only half of it; docs/fusion.md).
    let sc = scene("two-people-six-devices.toml");
    let seeds = [sc.seed, sc.seed + 1];
    let s = evaluate_seeds(&sc, &config_for(&sc, "default", ""), 40.0, 10.0, &seeds).tracks;
    // 2 × 30 s scored at 10 Hz; coverage is the worse-served person's share of them with a
    // present track within 1 m.
    assert!(s.samples > 550, "{} samples", s.samples);
    assert!(
        s.min_coverage() > 0.85,
        "the worse-tracked person covered {:.2}",
        s.min_coverage()
    );
    assert!(s.rmse() < 0.4, "RMSE {:.3} m", s.rmse());
    // A ghost track would count as a third person in a zone.
    let ghosts = s.ghosts_per_sample();
    assert!(ghosts < 0.2, "{ghosts:.2} ghost tracks per sample");
}

#[test]
fn an_empty_room_gets_no_track_and_no_occupancy() {
    let sc = scene("empty-room.toml");
    let s = evaluate(&sc, &config_for(&sc, "default", ""), 40.0, 5.0).tracks;
    assert!(s.empty_samples > 300);
    assert_eq!(s.track_ids, 0, "tracks born in an empty room");
    assert_eq!(s.false_occupied_samples, 0);
    // The thesis tracker, by construction, reports someone from its first target path on
    // (after the filters' 1000-CIR warm-up, about 5.3 s).
    let t = evaluate(&sc, &config_for(&sc, "thesis", ""), 40.0, 6.0).tracks;
    assert!(
        t.false_occupied_samples * 10 > t.empty_samples * 9,
        "{} of {}",
        t.false_occupied_samples,
        t.empty_samples
    );
}
