//! How far behind the person the pipeline is, on the simulated four-device room
//! (docs/fusion.md, "Lag"): `cargo bench -p cirrus-tests --bench lag`.
//!
//! 1. Target paths of the edge filter (Table 1 and the tracking profile) against the excess
//!    delay of the person's position `shift` seconds earlier: the shift with the smallest error
//!    is the filter's lag.
//! 2. Tracks of both modes against the person `shift` seconds earlier, split into the error
//!    along the walking direction (its mean is the lag times the speed) and across it.

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]

use std::collections::BTreeMap;

use cirrus_edge::bank::Receivers;
use cirrus_edge::cir_filter::{Cir, Outcome, Params, Radio};
use cirrus_edge::sim::{Event, Simulator};
use cirrus_fusion::eval::{EvalEvent, Evaluator};
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{median, scene, TORSO_Z_M};
use cirrus_tests::tracking::config_for;

const SHIFTS: [f64; 6] = [0.0, 0.1, 0.2, 0.3, 0.4, 0.6];

/// (t, x, y) of the one person, 100 Hz.
type Truth = Vec<(f64, f64, f64)>;

fn at(truth: &Truth, t: f64) -> Option<(f64, f64)> {
    let i = truth.partition_point(|p| p.0 <= t);
    (i > 0).then(|| (truth[i - 1].1, truth[i - 1].2))
}

fn target_paths(params: &Params, label: &str) {
    let sc = scene("four-devices-walker.toml");
    let pos: BTreeMap<DeviceId, [f64; 3]> =
        sc.devices.iter().map(|d| (DeviceId(d.id), d.pos)).collect();
    let radio = Radio::dw1000(sc.radio.preamble_symbols);
    let mut sim = Simulator::new(sc).expect("a valid scene");
    let mut receivers = Receivers::new(params.clone(), radio).expect("valid parameters");
    let mut truth: Truth = Vec::new();
    let mut found: Vec<(f64, DeviceId, DeviceId, f64)> = Vec::new();
    sim.run_until(40.0, &mut |e| match e {
        Event::Person(p) => truth.push((p.t, p.x, p.y)),
        Event::Cir(r) => {
            if let Outcome::Target(d) = receivers.update(r.rx, r.tx, &Cir::from(&r)) {
                if r.t > 8.0 {
                    found.push((r.t, r.tx, r.rx, d.delay_ns));
                }
            }
        }
        _ => {}
    });
    let c = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;
    let d = |u: [f64; 3], v: [f64; 3]| {
        ((u[0] - v[0]).powi(2) + (u[1] - v[1]).powi(2) + (u[2] - v[2]).powi(2)).sqrt()
    };
    println!("target paths, {label}: median |detected − true excess delay| against the position");
    for shift in SHIFTS {
        let errors: Vec<f64> = found
            .iter()
            .filter_map(|&(t, tx, rx, delay)| {
                let (x, y) = at(&truth, t - shift)?;
                let p = [x, y, TORSO_Z_M];
                let (a, b) = (pos[&tx], pos[&rx]);
                Some((delay - (d(a, p) + d(p, b) - d(a, b)) / c).abs())
            })
            .collect();
        println!("  {shift:.1} s earlier: {:.3} ns", median(errors));
    }
}

fn tracks(mode: &str) {
    let sc = scene("four-devices-walker.toml");
    let config = config_for(&sc, mode, "");
    let mut ev = Evaluator::new(&config, &sc.capture_header().expect("a valid scene"))
        .expect("valid parameters");
    let mut sim = Simulator::new(sc).expect("a valid scene");
    let mut truth: Truth = Vec::new();
    let mut events = Vec::new();
    sim.run_until(60.0, &mut |e| {
        if let Event::Person(p) = &e {
            truth.push((p.t, p.x, p.y));
        }
        if let Some(r) = e.into_record() {
            ev.update(&r, &mut events);
        }
    });
    println!("tracks, {mode} mode: error against the position, m (along the walk: mean, rms; across: rms)");
    for shift in SHIFTS {
        let (mut n, mut se, mut along, mut along2, mut across2, mut moving) =
            (0usize, 0.0, 0.0, 0.0, 0.0, 0usize);
        for e in &events {
            let EvalEvent::Track {
                t,
                x,
                y,
                present: true,
                ..
            } = e
            else {
                continue;
            };
            let (Some((px, py)), Some((qx, qy))) =
                (at(&truth, t - shift), at(&truth, t - shift + 0.05))
            else {
                continue;
            };
            let (dx, dy) = (x - px, y - py);
            if *t < 10.0 || dx * dx + dy * dy > 1.0 {
                continue;
            }
            n += 1;
            se += dx * dx + dy * dy;
            let (vx, vy) = ((qx - px) / 0.05, (qy - py) / 0.05);
            let v = (vx * vx + vy * vy).sqrt();
            if v > 0.3 {
                let a = (dx * vx + dy * vy) / v;
                along += a;
                along2 += a * a;
                across2 += ((dx * vy - dy * vx) / v).powi(2);
                moving += 1;
            }
        }
        let m = moving.max(1) as f64;
        println!(
            "  {shift:.1} s earlier: RMSE {:.3}, along {:+.3} / {:.3}, across {:.3}",
            (se / n.max(1) as f64).sqrt(),
            along / m,
            (along2 / m).sqrt(),
            (across2 / m).sqrt()
        );
    }
}

fn main() {
    target_paths(&Params::default(), "thesis Table 1");
    target_paths(&Params::tracking(), "tracking profile");
    tracks("thesis");
    tracks("default");
}
