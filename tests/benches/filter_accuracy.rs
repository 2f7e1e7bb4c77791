//! Accuracy of the CIR target-path filter on the synthetic channel, for the published method
//! and each extension. Run with `cargo bench -p cirrus-tests --bench filter_accuracy`.
//!
//! Scenarios, each over 8 seeds (rooms with different echo phases and noise):
//! - walking: 1200 CIRs of empty room (the 1000-CIR warm-up included), then 3000 CIRs of a
//!   person whose echo sweeps 5 → 20 → 12 ns of excess delay; the detected delay is compared
//!   with the true one;
//! - standing: the same walk cut to 1500 CIRs, then 3000 CIRs standing still at 12 ns;
//! - empty: 3000 CIRs of empty room; false alarms counted after warm-up;
//! - noise jump: like empty, with the receiver noise tripled from CIR 1500 on.

// Printing the table is this program's purpose.
#![allow(clippy::print_stdout)]

use cirrus_edge::cir_filter::{ChannelFilter, Outcome, Params, Radio};
use cirrus_tests::synthetic::{script, Channel, Person};

const SEEDS: u64 = 8;

fn run(
    params: &Params,
    seed: u64,
    people: &[Person],
    noise_jump_at: Option<usize>,
) -> Vec<Outcome> {
    let mut ch = Channel::room(seed);
    let mut f = ChannelFilter::new(params.clone(), Radio::dw1000(128)).unwrap();
    people
        .iter()
        .enumerate()
        .map(|(n, &p)| {
            if Some(n) == noise_jump_at {
                ch.noise_sigma *= 3.0;
            }
            f.update(&ch.next(p).as_cir())
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn is_target(o: &Outcome) -> bool {
    matches!(o, Outcome::Target(_))
}

fn main() {
    let modes: Vec<(&str, Params)> = vec![
        ("thesis (Table 1)", Params::default()),
        ("+ still person", {
            let mut p = Params::default();
            p.extensions.still_person.enabled = true;
            p
        }),
        ("+ CFAR", {
            let mut p = Params::default();
            p.extensions.cfar.enabled = true;
            p
        }),
        ("+ both", {
            let mut p = Params::default();
            p.extensions.still_person.enabled = true;
            p.extensions.cfar.enabled = true;
            p
        }),
        ("+ both, half height", {
            let mut p = Params::default();
            p.extensions.still_person.enabled = true;
            p.extensions.cfar.enabled = true;
            p.extensions.constant_fraction.enabled = true;
            p
        }),
    ];
    println!("CIR filter on the synthetic channel, {SEEDS} seeds per scenario");
    println!(
        "{:<20} {:>9} {:>10} {:>10} {:>10} {:>9} {:>10} {:>9} {:>11}",
        "mode",
        "walk det",
        "med err",
        "med |err|",
        "spread",
        "|err|<1ns",
        "standing",
        "empty FA",
        "noise-jump FA"
    );
    let walk = script(1200, 3000, 0);
    let stand = script(1200, 1500, 3000);
    let empty = vec![Person::Absent; 3000];
    for (name, p) in &modes {
        let (mut det, mut walking, mut errors) = (0usize, 0usize, Vec::new());
        let (mut standing_det, mut standing) = (0usize, 0usize);
        let (mut fa, mut fa_n, mut jump_fa, mut jump_n) = (0usize, 0usize, 0usize, 0usize);
        for seed in 0..SEEDS {
            for (o, person) in run(p, seed, &walk, None).iter().zip(&walk) {
                if let Person::Walking(truth) = person {
                    walking += 1;
                    if let Outcome::Target(d) = o {
                        det += 1;
                        errors.push(d.delay_ns - truth);
                    }
                }
            }
            let out = run(p, seed, &stand, None);
            standing += 3000;
            standing_det += out[2700..].iter().filter(|o| is_target(o)).count();
            let out = run(p, seed, &empty, None);
            fa_n += 2000;
            fa += out[1000..].iter().filter(|o| is_target(o)).count();
            let out = run(p, seed, &empty, Some(1500));
            jump_n += 1500;
            jump_fa += out[1500..].iter().filter(|o| is_target(o)).count();
        }
        let pct = |a: usize, b: usize| 100.0 * a as f64 / b as f64;
        let within = errors.iter().filter(|e| e.abs() < 1.0).count();
        let med = median(errors.clone());
        println!(
            "{:<20} {:>8.1}% {:>7.2} ns {:>7.2} ns {:>7.2} ns {:>8.1}% {:>9.1}% {:>8.2}% {:>10.2}%",
            name,
            pct(det, walking),
            med,
            median(errors.iter().map(|e| e.abs()).collect()),
            median(errors.iter().map(|e| (e - med).abs()).collect()),
            pct(within, errors.len()),
            pct(standing_det, standing),
            pct(fa, fa_n),
            pct(jump_fa, jump_n),
        );
    }
}
