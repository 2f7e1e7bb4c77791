//! What the edge filter's multi-target extension finds on the simulated two-person flat:
//! `cargo bench -p cirrus-tests --bench multi_target`. For every CIR with a target path
//! (tracking profile, 40 s, after 8 s), the later leading edges are compared with the excess
//! delays of the two people: near the person the first edge did not match ("the other
//! person"), near the same person, or neither (within 1.5 ns). First, from the ground truth
//! alone: how often each person is the nearer one (smaller excess path) on enough ellipses
//! for first echoes to locate them (seeds 100–111, 10–60 s; the flat's four radios, then the
//! same flat with six, `two-people-six-devices.toml`); then, through the edge filters,
//! how often every edge reported (first and later) matched each person on enough ellipses.

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]

use std::collections::BTreeMap;

use cirrus_edge::bank::Receivers;
use cirrus_edge::cir_filter::{Cir, Outcome, Params, Radio};
use cirrus_edge::sim::{Event, Simulator};
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{nearest_on_ellipses, scene, TORSO_Z_M};

/// Share of 10 Hz samples in which both people are the nearer one on at least three ellipses,
/// and per person the distribution of that count, in scene `name`.
fn first_echo_visibility(name: &str) {
    let mut counts = [[0usize; 7]; 2];
    let (mut both, mut n) = (0usize, 0usize);
    for seed in 100..112u64 {
        let mut sc = scene(name);
        sc.seed = seed;
        let devs: Vec<[f64; 3]> = sc.devices.iter().map(|d| d.pos).collect();
        let mut sim = Simulator::new(sc).expect("a valid scene");
        let mut people: BTreeMap<String, [f64; 2]> = BTreeMap::new();
        let mut next = 10.0;
        sim.run_until(60.0, &mut |e| {
            let Event::Person(p) = e else {
                return;
            };
            people.insert(p.id, [p.x, p.y]);
            if p.t < next || people.len() != 2 {
                return;
            }
            next += 0.1;
            n += 1;
            let pos: Vec<[f64; 2]> = people.values().copied().collect();
            let first = nearest_on_ellipses(&devs, &pos);
            for k in 0..2 {
                counts[k][first[k].min(6)] += 1;
            }
            both += usize::from(first.iter().all(|&f| f >= 3));
        });
    }
    let pct = |v: usize| 100.0 * v as f64 / n.max(1) as f64;
    println!(
        "{name}, first echoes, from the truth ({n} samples): both people the nearer one on ≥ 3 ellipses in {:.1} % of them",
        pct(both)
    );
    per_person(&counts, n, "are the nearer");
}

/// Per person, the share of the `n` samples with each count of ellipses (6: six or more).
fn per_person(counts: &[[usize; 7]; 2], n: usize, what: &str) {
    for (k, c) in counts.iter().enumerate() {
        let s: Vec<String> = c
            .iter()
            .enumerate()
            .map(|(e, v)| {
                let more = if e + 1 == c.len() { "+" } else { "" };
                format!("{e}{more}: {:.0} %", 100.0 * *v as f64 / n.max(1) as f64)
            })
            .collect();
        println!(
            "  person {k}, ellipses on which they {what}: {}",
            s.join(", ")
        );
    }
    println!();
}

/// What a tracker could see of each person with every edge the tracking profile reports
/// (first and later): per 10 Hz sample, on how many ellipses some edge of the last 0.2 s lay
/// within 1.5 ns of that person's excess delay (0.1 s earlier, the filters' lag); seeds
/// 100–111, 10–60 s. An upper bound on what later edges can add to the first echoes.
fn edge_visibility() {
    let c = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;
    let d = |u: [f64; 3], v: [f64; 3]| {
        ((u[0] - v[0]).powi(2) + (u[1] - v[1]).powi(2) + (u[2] - v[2]).powi(2)).sqrt()
    };
    let mut counts = [[0usize; 7]; 2];
    let (mut both, mut both_first, mut n) = (0usize, 0usize, 0usize);
    for seed in 100..112u64 {
        let mut sc = scene("two-people.toml");
        sc.seed = seed;
        let ids: Vec<DeviceId> = sc.devices.iter().map(|d| DeviceId(d.id)).collect();
        let pos: BTreeMap<DeviceId, [f64; 3]> =
            sc.devices.iter().map(|d| (DeviceId(d.id), d.pos)).collect();
        // Index of the unordered pair among the n(n−1)/2; `None` for a device not in the
        // scene or a device with itself.
        let ellipse = |a: DeviceId, b: DeviceId| -> Option<usize> {
            let (u, v) = (
                ids.iter().position(|x| *x == a)?,
                ids.iter().position(|x| *x == b)?,
            );
            let (i, j) = (u.min(v), u.max(v));
            (i < j).then(|| i * ids.len() - i * (i + 1) / 2 + (j - i - 1))
        };
        let pairs = ids.len() * ids.len().saturating_sub(1) / 2;
        let radio = Radio::dw1000(sc.radio.preamble_symbols);
        let params = Params::from_toml_str("profile = \"tracking\"").expect("valid parameters");
        let mut receivers = Receivers::new(params, radio).expect("valid parameters");
        let mut sim = Simulator::new(sc).expect("a valid scene");
        // Each person's positions, newest last, to look 0.1 s back.
        let mut people: BTreeMap<String, Vec<(f64, [f64; 3])>> = BTreeMap::new();
        // Per person and ellipse: the last time an edge (any / a first edge) matched them.
        let mut seen = vec![vec![(f64::NEG_INFINITY, f64::NEG_INFINITY); pairs]; 2];
        let mut next = 10.0;
        sim.run_until(60.0, &mut |e| match e {
            Event::Person(p) => {
                let h = people.entry(p.id).or_default();
                h.push((p.t, [p.x, p.y, TORSO_Z_M]));
                if h.len() > 64 {
                    h.remove(0);
                }
                if p.t < next || people.len() != 2 {
                    return;
                }
                next += 0.1;
                n += 1;
                let (mut any, mut first) = ([0usize; 2], [0usize; 2]);
                for (k, s) in seen.iter().enumerate() {
                    any[k] = s.iter().filter(|(t, _)| p.t - t <= 0.2).count();
                    first[k] = s.iter().filter(|(_, t)| p.t - t <= 0.2).count();
                    counts[k][any[k].min(6)] += 1;
                }
                both += usize::from(any.iter().all(|&f| f >= 3));
                both_first += usize::from(first.iter().all(|&f| f >= 3));
            }
            Event::Cir(r) => {
                let Outcome::Target(first) = receivers.update(r.rx, r.tx, &Cir::from(&r)) else {
                    return;
                };
                if people.len() < 2 {
                    return;
                }
                let (Some(e), Some(a), Some(b)) =
                    (ellipse(r.tx, r.rx), pos.get(&r.tx), pos.get(&r.rx))
                else {
                    return;
                };
                let (a, b) = (*a, *b);
                // Where each person was 0.1 s before this CIR.
                let ex: Vec<f64> = people
                    .values()
                    .map(|h| {
                        let q = h
                            .iter()
                            .rev()
                            .find(|(t, _)| *t <= r.t - 0.1)
                            .or(h.first())
                            .map(|(_, q)| *q)
                            .unwrap_or([0.0; 3]);
                        (d(a, q) + d(q, b) - d(a, b)) / c
                    })
                    .collect();
                let later: Vec<f64> = receivers
                    .bank(r.rx)
                    .and_then(|b| b.channel(r.tx))
                    .map(|f| f.later_targets().map(|l| l.delay_ns).collect())
                    .unwrap_or_default();
                for (k, x) in ex.iter().enumerate() {
                    if (first.delay_ns - x).abs() <= 1.5 {
                        seen[k][e] = (r.t, r.t);
                    } else if later.iter().any(|l| (l - x).abs() <= 1.5) {
                        seen[k][e].0 = r.t;
                    }
                }
            }
            _ => {}
        });
    }
    let pct = |v: usize| 100.0 * v as f64 / n.max(1) as f64;
    println!(
        "every edge, tracking profile ({n} samples): both people seen on ≥ 3 ellipses within \
         0.2 s in {:.1} % of them (first edges alone: {:.1} %)",
        pct(both),
        pct(both_first)
    );
    per_person(&counts, n, "were seen");
}

fn main() {
    first_echo_visibility("two-people.toml");
    first_echo_visibility("two-people-six-devices.toml");
    edge_visibility();
    let sc = scene("two-people.toml");
    let pos: BTreeMap<DeviceId, [f64; 3]> =
        sc.devices.iter().map(|d| (DeviceId(d.id), d.pos)).collect();
    let radio = Radio::dw1000(sc.radio.preamble_symbols);
    let c = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;
    let d = |u: [f64; 3], v: [f64; 3]| {
        ((u[0] - v[0]).powi(2) + (u[1] - v[1]).powi(2) + (u[2] - v[2]).powi(2)).sqrt()
    };
    println!("two-person flat, 40 s, tracking profile (multi_target's gap_ns varied):");
    for gap in [0.5, 1.0, 2.0] {
        let params = Params::from_toml_str(&format!(
            "profile = \"tracking\"\n[extensions.multi_target]\ngap_ns = {gap}\n"
        ))
        .expect("valid parameters");
        let mut receivers = Receivers::new(params, radio).expect("valid parameters");
        let mut sim = Simulator::new(sc.clone()).expect("a valid scene");
        let mut people: BTreeMap<String, [f64; 3]> = BTreeMap::new();
        let (mut firsts, mut unseen, mut later, mut other, mut same) = (0, 0, 0, 0, 0);
        sim.run_until(40.0, &mut |e| match e {
            Event::Person(p) => {
                people.insert(p.id, [p.x, p.y, TORSO_Z_M]);
            }
            Event::Cir(r) => {
                let (a, b) = (pos[&r.tx], pos[&r.rx]);
                let Outcome::Target(first) = receivers.update(r.rx, r.tx, &Cir::from(&r)) else {
                    return;
                };
                if r.t < 8.0 || people.len() < 2 {
                    return;
                }
                firsts += 1;
                let ex: Vec<f64> = people
                    .values()
                    .map(|p| (d(a, *p) + d(*p, b) - d(a, b)) / c)
                    .collect();
                let near =
                    usize::from((first.delay_ns - ex[1]).abs() < (first.delay_ns - ex[0]).abs());
                if (ex[1 - near] - first.delay_ns).abs() > 1.5 {
                    unseen += 1;
                }
                if let Some(f) = receivers.bank(r.rx).and_then(|b| b.channel(r.tx)) {
                    for l in f.later_targets() {
                        later += 1;
                        if (l.delay_ns - ex[1 - near]).abs() <= 1.5 {
                            other += 1;
                        } else if (l.delay_ns - ex[near]).abs() <= 1.5 {
                            same += 1;
                        }
                    }
                }
            }
            _ => {}
        });
        let pct = |x: usize| 100.0 * x as f64 / later.max(1) as f64;
        println!(
            "  gap {gap} ns: {firsts} first edges, {unseen} of them not the other person; \
             {later} later edges: {:.0} % the other person, {:.0} % the same, {:.0} % neither",
            pct(other),
            pct(same),
            pct(later - other - same)
        );
    }
}
