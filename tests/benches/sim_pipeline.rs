//! Target-path accuracy of the edge node's filter on the simulated radio: every example scene
//! with people, 60 simulated seconds each, thesis parameters and CFAR. Errors are detected minus
//! true excess delay of the nearest person's ellipse. Run with
//! `cargo bench -p cirrus-tests --bench sim_pipeline`.

// Printing the table is this program's purpose.
#![allow(clippy::print_stdout)]

use cirrus_edge::cir_filter::Params;
use cirrus_tests::pipeline::{median, run, scene};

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
}
