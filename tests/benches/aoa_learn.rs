//! Learning on the go on the simulated robot vacuum (edge-node/scenes/vacuum-tag.toml):
//! `cargo bench -p cirrus-tests --bench aoa_learn`.
//!
//! One long capture (scene seed 31, `CIRRUS_LEARN_SECONDS`, default 300 s) goes through the
//! offline evaluator — the live code path, training in-line — with the tag configured, no
//! model, and learning on with its defaults (the thesis network; one window in five kept; the
//! first training after 20 000 windows) except `min_interval_s` (`CIRRUS_LEARN_INTERVAL`,
//! default 60 s) and `retrain_after` (`CIRRUS_LEARN_RETRAIN`, default 10 000), so that several
//! trainings fit in the capture. Prints every verdict, the tag filter's RMSE (position /
//! heading) against the truth before and after the first accepted network, and the accepted
//! network's score on another capture (seed 24, 40 s, as the `aoa` bench's held-out one) that
//! the service never saw, against ground truth.

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]
#![allow(
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss,
    clippy::cast_precision_loss
)] // time bins and counts

use std::time::Instant;

use cirrus_fusion::aoa::data::{label, tag_cirs};
use cirrus_fusion::aoa::eval::score;
use cirrus_fusion::config::{Config, Overrides};
use cirrus_fusion::eval::{EvalEvent, Evaluator};
use cirrus_fusion::tag_tracker::wrap_pi;
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{env_or, scene};

const TAG: DeviceId = DeviceId(9);

fn main() {
    let seconds: f64 = env_or("CIRRUS_LEARN_SECONDS", 300.0);
    let interval: f64 = env_or("CIRRUS_LEARN_INTERVAL", 60.0);
    let retrain: usize = env_or("CIRRUS_LEARN_RETRAIN", 10_000);
    let extra: String = env_or("CIRRUS_LEARN_TAGS", String::new());
    let mut sc = scene("vacuum-tag.toml");
    sc.seed = 31;
    let started = Instant::now();
    let (capture, truth) = cirrus_fusion::aoa::data::simulate(sc, seconds).expect("a valid scene");
    eprintln!(
        "simulated {seconds} s in {:.0} s",
        started.elapsed().as_secs_f64()
    );
    let surveyed: Vec<String> = capture
        .header
        .devices
        .iter()
        .filter(|d| d.id != TAG)
        .filter_map(|d| {
            d.pos
                .map(|p| format!("\"{}\" = [{}, {}]", d.id.0, p[0], p[1]))
        })
        .collect();
    let toml = format!(
        "site = \"lab\"\n[map]\nreference = {{ surveyed = {{ {} }} }}\n[tags]\nids = [{}]\n\
         anchor_height_m = 0.9\n{extra}\n[tags.learn]\nout = \"unused.safetensors\"\n\
         min_interval_s = {interval}\nretrain_after = {retrain}\n",
        surveyed.join(", "),
        TAG.0
    );
    let config = Config::from_toml_str(&toml, None, &Overrides::default()).expect("config");
    let learn = config.core.tags.learn.clone().expect("learning on");
    println!(
        "vacuum-tag seed 31, {seconds} s; learning: network 20-{:?}-256, keep 1 in {}, first training at {} windows, then every {} new windows and ≥ {} s, newest {:.0} % held out, margin {:.0} points, floor {:.0} %",
        learn.train.hidden,
        learn.keep_every,
        learn.min_samples,
        learn.retrain_after,
        learn.min_interval_s,
        100.0 * learn.holdout,
        100.0 * learn.margin,
        100.0 * config.core.tags.min_accuracy
    );
    println!();
    let mut ev = Evaluator::new(&config, &capture.header).expect("evaluator");
    let tr = &truth[&TAG];
    let mut out = Vec::new();
    let mut first_accept: Option<f64> = None;
    // (squared position error, squared heading error, n) before and after the first accepted
    // network, from 10 s on.
    let mut err = [(0.0, 0.0, 0usize); 2];
    // The same per 30 s.
    let mut bins = vec![(0.0, 0.0, 0usize); (seconds / 30.0).ceil() as usize + 1];
    let started = Instant::now();
    println!("| t, s | job | new network, % < 15° on the newest windows | network in use | accepted | in use after |");
    println!("|---|---|---|---|---|---|");
    for r in &capture.records {
        ev.update(r, &mut out);
        for e in out.drain(..) {
            match e {
                EvalEvent::AoaModel { t, verdict: v } => {
                    let pct = |s: Option<f64>| {
                        s.map_or("—".to_string(), |s| format!("{:.1}", 100.0 * s))
                    };
                    println!(
                        "| {t:.0} | {} | {} | {} | {} | {} |",
                        v.job,
                        pct(v.candidate),
                        pct(v.current),
                        v.accepted,
                        v.in_use
                    );
                    if v.accepted && first_accept.is_none() {
                        first_accept = Some(t);
                    }
                }
                EvalEvent::Tag {
                    t, x, y, heading, ..
                } if t >= 10.0 => {
                    if let Some(q) = tr.at(t, 0.1) {
                        let e = &mut err[usize::from(first_accept.is_some())];
                        e.0 += (x - q[0]).powi(2) + (y - q[1]).powi(2);
                        e.1 += wrap_pi(heading - q[2]).powi(2);
                        e.2 += 1;
                        let b = &mut bins[(t / 30.0) as usize];
                        b.0 += (x - q[0]).powi(2) + (y - q[1]).powi(2);
                        b.1 += wrap_pi(heading - q[2]).powi(2);
                        b.2 += 1;
                    }
                }
                _ => {}
            }
        }
    }
    let wall = started.elapsed().as_secs_f64();
    println!();
    println!("evaluator with in-line training: {wall:.0} s for {seconds} s of capture");
    for (name, (p, h, n)) in ["before the first accepted network", "after it"]
        .iter()
        .zip(err)
    {
        if n > 0 {
            println!(
                "tag filter RMSE {name}: {:.3} m / {:.1}° ({n} poses)",
                (p / n as f64).sqrt(),
                (h / n as f64).sqrt().to_degrees()
            );
        }
    }
    let per: Vec<String> = bins
        .iter()
        .enumerate()
        .filter(|(_, b)| b.2 > 0)
        .map(|(i, b)| {
            format!(
                "{}–{} s {:.3} m / {:.1}°",
                i * 30,
                i * 30 + 30,
                (b.0 / b.2 as f64).sqrt(),
                (b.1 / b.2 as f64).sqrt().to_degrees()
            )
        })
        .collect();
    println!("per 30 s: {}", per.join("; "));
    let Some((net, in_use)) = ev.core().tag_model() else {
        println!("no network was accepted");
        return;
    };
    let mut held = scene("vacuum-tag.toml");
    held.seed = 24;
    let (hc, ht) = cirrus_fusion::aoa::data::simulate(held, 40.0).expect("a valid scene");
    let (cirs, _) = tag_cirs(&hc, &[TAG]).expect("surveyed anchors");
    let s = score(net, &label(&cirs, &ht, 0.1)).expect("scores");
    println!(
        "the network in use at the end (in use: {in_use}), on seed 24 against ground truth: {:.1} % < 15° from one CIR, {:.1} % from ten, median {:.1}°, calibration error {:.3}",
        100.0 * s.below_15_single,
        100.0 * s.below_15_ten,
        s.median_error_deg,
        s.ece
    );
}
