//! A 10 Hz timeline of one simulated run: where each person is and every track the fusion core
//! reports, side by side (docs/fusion.md, "Accuracy, measured"). For reading how tracks are
//! born, follow, stray and end, where the tracking bench only counts.
//!
//! ```sh
//! cargo run --release -p cirrus-tests --example timeline -- two-people.toml 100 [FROM TO] [thesis]
//! ```
//!
//! Arguments: a scene of `edge-node/scenes/`, the seed, optionally the stretch to print (s;
//! default 5 to 60) and the mode (default `default`). `CIRRUS_TRACKER` appends TOML to the
//! default mode's configuration, as in the tracking bench.
//!
//! Each line: the time; per person `P<k>(x, y)n<e>`, e the ellipses (pairs of radios) on which
//! that person is the nearest, i.e. whose first echo is theirs; per track
//! `T<id>(x, y)` with `*` when present, its distance to each person `d[…]` and its confidence
//! `c`.

// Printing the timeline is this program's purpose.
#![allow(clippy::print_stdout)]

use std::collections::BTreeMap;

use cirrus_edge::sim::{Event, Scene, Simulator};
use cirrus_fusion::eval::Evaluator;
use cirrus_tests::pipeline::{nearest_on_ellipses, scene};
use cirrus_tests::tracking::config_for;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = args
        .first()
        .cloned()
        .unwrap_or_else(|| "two-people.toml".into());
    let number = |i: usize, default: f64| {
        args.get(i).map_or(default, |s| {
            s.parse()
                .unwrap_or_else(|_| panic!("argument {}: {s:?} is not a number", i + 1))
        })
    };
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let seed = number(1, 100.0) as u64;
    let (from, to) = (number(2, 5.0), number(3, 60.0));
    let mode = args.get(4).map_or("default", String::as_str);
    let extra = match mode {
        "default" => std::env::var("CIRRUS_TRACKER").unwrap_or_default(),
        _ => String::new(),
    };
    let sc = Scene {
        seed,
        ..scene(&name)
    };
    let config = config_for(&sc, mode, &extra);
    let header = sc.capture_header().expect("a valid scene");
    let radios: Vec<[f64; 3]> = sc.devices.iter().map(|d| d.pos).collect();
    let mut ev = Evaluator::new(&config, &header).expect("a valid configuration");
    let mut sim = Simulator::new(sc).expect("a valid scene");
    let mut people: BTreeMap<String, [f64; 2]> = BTreeMap::new();
    let mut events = Vec::new();
    let mut next = from;
    sim.run_until(to, &mut |e| {
        let t = e.t();
        if let Event::Person(p) = &e {
            people.insert(p.id.clone(), [p.x, p.y]);
        }
        if let Some(r) = e.into_record() {
            ev.update(&r, &mut events);
        }
        events.clear();
        while t >= next {
            next += 0.1;
            let pos: Vec<[f64; 2]> = people.values().copied().collect();
            let mut line = format!("{:5.1}", next - 0.1);
            let nearest = nearest_on_ellipses(&radios, &pos);
            for (k, (p, n)) in pos.iter().zip(&nearest).enumerate() {
                line += &format!(" P{k}({:4.1},{:4.1})n{n}", p[0], p[1]);
            }
            let state = ev.core().state_tracks();
            for tr in state["tracks"].as_array().into_iter().flatten() {
                let (x, y) = (
                    tr["x"].as_f64().unwrap_or(f64::NAN),
                    tr["y"].as_f64().unwrap_or(f64::NAN),
                );
                let d: Vec<String> = pos
                    .iter()
                    .map(|p| format!("{:.1}", (p[0] - x).hypot(p[1] - y)))
                    .collect();
                line += &format!(
                    " | T{}{}({x:4.1},{y:4.1}) d[{}] c{:.2}",
                    tr["id"],
                    if tr["present"].as_bool() == Some(true) {
                        "*"
                    } else {
                        " "
                    },
                    d.join(","),
                    tr["confidence"].as_f64().unwrap_or(f64::NAN)
                );
            }
            println!("{line}");
        }
    });
}
