//! Target-path accuracy of the edge node's filter on the simulated radio: every example scene
//! with people, 60 simulated seconds each, thesis parameters and CFAR. Errors are detected minus
//! true excess delay of the nearest person's ellipse. A second table runs the whole thesis
//! pipeline — self-localization from the simulated ranges, the edge filters, the P5 §5.2
//! particle filter — and scores its estimates against the nearest person after 8 s. Run with
//! `cargo bench -p cirrus-tests --bench sim_pipeline`.

// Printing the table is this program's purpose.
#![allow(clippy::print_stdout)]

use cirrus_edge::cir_filter::Params;
use cirrus_tests::pipeline::{median, run, scene, track_thesis};

fn main() {
    let mut cfar = Params::default();
    cfar.extensions.cfar.enabled = true;
    println!(
        "{:<28} {:<8} {:>8} {:>9} {:>10} {:>10}",
        "scene (60 s)", "filter", "det/CIR", "med err", "med |err|", "|err|<1 ns"
    );
    for name in [
        "four-devices-walker.toml",
        "three-devices.toml",
        "two-people.toml",
        "empty-room.toml",
    ] {
        for (label, p) in [("thesis", Params::default()), ("CFAR", cfar.clone())] {
            let d = run(scene(name), &p, 60.0);
            if d.errors_ns.is_empty() {
                // Nobody in the room: every detection is a false alarm.
                println!(
                    "{:<28} {:<8} {:>7.1}%  (false alarms: nobody is there)",
                    name,
                    label,
                    100.0 * d.rate()
                );
                continue;
            }
            let n = d.errors_ns.len() as f64;
            println!(
                "{:<28} {:<8} {:>7.1}% {:>6.2} ns {:>7.2} ns {:>9.1}%",
                name,
                label,
                100.0 * d.rate(),
                median(d.errors_ns.clone()),
                median(d.errors_ns.iter().map(|e| e.abs()).collect()),
                100.0 * d.errors_ns.iter().filter(|e| e.abs() < 1.0).count() as f64 / n,
            );
        }
    }
    println!();
    println!(
        "{:<28} {:>9} {:>9} {:>9} {:>10} {:>10}",
        "thesis pipeline (60 s)", "RMSE", "median", "max", "estimates", "map error"
    );
    for name in [
        "four-devices-walker.toml",
        "three-devices.toml",
        "two-people.toml",
    ] {
        let r = track_thesis(scene(name), &Params::default(), 60.0, 1);
        let e: Vec<f64> = r
            .errors
            .iter()
            .filter(|(t, _)| *t > 8.0)
            .map(|(_, e)| *e)
            .collect();
        let rmse = (e.iter().map(|x| x * x).sum::<f64>() / e.len().max(1) as f64).sqrt();
        println!(
            "{:<28} {:>7.2} m {:>7.2} m {:>7.2} m {:>10} {:>8.3} m",
            name,
            rmse,
            median(e.clone()),
            e.iter().copied().fold(0.0, f64::max),
            e.len(),
            r.map_error_m,
        );
    }
}
