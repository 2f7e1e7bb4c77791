//! Tracking accuracy, thesis mode against default mode, over the simulated scenes: the table of
//! the README. `cargo bench -p cirrus-tests --bench tracking` (optionally followed by `--`
//! and scene file names of `edge-node/scenes/`); `CIRRUS_SEEDS=N` runs N seeds per scene
//! instead of 3 (the scene's seed and the N − 1 after it). Tuning runs: `CIRRUS_SEED_FROM=100`
//! starts the seeds there instead (the tuning seeds 100–111 of docs/fusion.md), and
//! `CIRRUS_MODES=default` runs only that mode. A second table says where each person's samples
//! went when they were not covered (`Outcome`). The last two columns score the tracks' trails
//! (`cirrus_fusion::trail`: smoothed, half a second late) at the times they describe.

// Printing the table is this program's purpose.
#![allow(clippy::print_stdout)]

use cirrus_tests::pipeline::{env_or, scene};
use cirrus_tests::tracking::{config_for, evaluate_seeds, Outcome, Score};

const SCENES: [&str; 9] = [
    "three-devices.toml",
    "four-devices-walker.toml",
    "five-devices.toml",
    "six-devices.toml",
    "long-pauses.toml",
    "two-people.toml",
    "two-people-six-devices.toml",
    "cluttered.toml",
    "empty-room.toml",
];

fn main() {
    let picked: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| a.ends_with(".toml"))
        .collect();
    let seconds = 60.0;
    let converge = 10.0;
    let n: u64 = env_or("CIRRUS_SEEDS", 3u64).max(1);
    let seed_from: Option<u64> = std::env::var("CIRRUS_SEED_FROM").ok().map(|s| {
        s.parse()
            .expect("CIRRUS_SEED_FROM: a seed (an unsigned integer)")
    });
    let modes = std::env::var("CIRRUS_MODES").unwrap_or_else(|_| "thesis,default".into());
    let modes: Vec<&str> = modes.split(',').map(str::trim).collect();
    if let Some(bad) = modes.iter().find(|m| !["thesis", "default"].contains(m)) {
        panic!("CIRRUS_MODES: {bad:?} is not a mode (thesis, default)");
    }
    println!(
        "{seconds} s per scene and seed, {n} seeds, scored at 10 Hz after {converge} s; errors in metres; tracks = distinct ids over the {n} runs; id switches = times a person covered within 1 m is covered by another track than before, summed over the runs"
    );
    println!(
        "| scene | mode | RMSE | median | max | coverage (worst person) | ghost tracks | tracks | id switches | false occupancy | map error | trail RMSE | trail coverage |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut outcomes = Vec::new();
    for name in SCENES
        .iter()
        .map(|s| s.to_string())
        .filter(|s| picked.is_empty() || picked.contains(s))
    {
        let sc = scene(&name);
        for &mode in &modes {
            let started = std::time::Instant::now();
            // Each mode runs the edge filters it was measured with (thesis: Table 1; default:
            // profile "tracking"); CIRRUS_TRACKER appends TOML to the default mode's
            // configuration (tuning runs).
            let extra = match mode {
                "default" => std::env::var("CIRRUS_TRACKER").unwrap_or_default(),
                _ => String::new(),
            };
            let first = seed_from.unwrap_or(sc.seed);
            let seeds: Vec<u64> = (0..n).map(|k| first + k).collect();
            let both = evaluate_seeds(
                &sc,
                &config_for(&sc, mode, &extra),
                seconds,
                converge,
                &seeds,
            );
            let (s, trail) = (&both.tracks, &both.trails);
            let fo = if sc.people.is_empty() {
                format!(
                    "{:.1} %",
                    100.0 * s.false_occupied_samples as f64 / s.empty_samples.max(1) as f64
                )
            } else {
                "–".into()
            };
            let m = |x: f64| {
                if s.errors.is_empty() {
                    "–".to_string()
                } else {
                    format!("{x:.3}")
                }
            };
            let coverage = |s: &Score| {
                if sc.people.is_empty() {
                    "–".to_string()
                } else {
                    format!("{:.1} %", 100.0 * s.min_coverage())
                }
            };
            let trail_rmse = if trail.errors.is_empty() {
                "–".to_string()
            } else {
                format!("{:.3}", trail.rmse())
            };
            println!(
                "| {} | {mode} | {} | {} | {} | {} | {:.2} | {} | {} | {fo} | {:.3} | {trail_rmse} | {} | ({:.1} s)",
                name.trim_end_matches(".toml"),
                m(s.rmse()),
                m(s.median()),
                m(s.max()),
                coverage(s),
                s.ghosts_per_sample(),
                s.track_ids,
                s.id_switches,
                s.map_error_m,
                coverage(trail),
                started.elapsed().as_secs_f64(),
            );
            let all: usize = s.outcomes.iter().sum();
            if all > 0 {
                let share = |o: Outcome| 100.0 * s.outcomes[o as usize] as f64 / all as f64;
                outcomes.push(format!(
                    "| {} | {mode} | {:.1} % | {:.1} % | {:.1} % | {:.1} % | {:.1} % | {} | {:.0} % | {:.0} % |",
                    name.trim_end_matches(".toml"),
                    share(Outcome::Covered),
                    share(Outcome::Shared),
                    share(Outcome::NotPresent),
                    share(Outcome::Off),
                    share(Outcome::Lost),
                    s.gaps.len(),
                    100.0 * s.uncovered_in_gaps_of(10),
                    100.0 * s.uncovered_in_gaps_of(50),
                ));
            }
        }
    }
    println!();
    println!("Where each person's samples went (the first that applies): covered by a present track within 1 m; shared = a present track within 1 m covers another person; not present = a live track within 1 m lacks support; off = the nearest present track is 1-2 m away; lost = no track within 2 m; gaps = stretches in which a person was not covered, and the share of the uncovered samples in stretches of 1 s or more and of 5 s or more");
    println!("| scene | mode | covered | shared | not present | off | lost | gaps | in gaps ≥ 1 s | ≥ 5 s |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for row in outcomes {
        println!("{row}");
    }
}
