//! The simulated radio through the edge node's filter: the target paths detected on every
//! channel of a simulated room lie on the ellipses the true position of the person defines
//! (thesis P5 eq. 5.1).

use std::collections::BTreeMap;

use cirrus_edge::bank::FilterBank;
use cirrus_edge::cir_filter::{Cir, Outcome, Params, Radio};
use cirrus_edge::sim::{Event, Scene, Simulator};
use cirrus_protocol::DeviceId;

fn scene(name: &str) -> Scene {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../edge-node/scenes")
        .join(name);
    Scene::from_toml_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn detected_target_paths_lie_on_the_true_ellipses() {
    let s = scene("four-devices-walker.toml");
    let pos: BTreeMap<DeviceId, [f64; 3]> =
        s.devices.iter().map(|d| (DeviceId(d.id), d.pos)).collect();
    let radio = Radio::dw1000(s.radio.preamble_symbols);
    let mut sim = Simulator::new(s).unwrap();
    let mut banks: BTreeMap<DeviceId, FilterBank> = BTreeMap::new();
    let mut person = None;
    let (mut errors, mut accepted_after_warmup) = (Vec::new(), 0usize);
    let c = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;
    sim.run_until(30.0, &mut |e| match e {
        Event::Person(p) => person = Some((p.x, p.y)),
        Event::Cir(r) => {
            let bank = banks
                .entry(r.rx)
                .or_insert_with(|| FilterBank::new(Params::default(), radio).unwrap());
            let out = bank.update(
                r.tx,
                &Cir {
                    fp_index: r.fp_index,
                    rxpacc: r.rxpacc,
                    first_index: r.first_index,
                    samples: &r.samples,
                },
            );
            if bank.channel(r.tx).is_some_and(|f| f.accepted() > 1000)
                && !matches!(out, Outcome::Rejected(_))
            {
                accepted_after_warmup += 1;
            }
            if let (Outcome::Target(d), Some((x, y))) = (out, person) {
                let (a, b) = (pos[&r.tx], pos[&r.rx]);
                let p = [x, y, 1.25];
                let dist = |u: [f64; 3], v: [f64; 3]| {
                    ((u[0] - v[0]).powi(2) + (u[1] - v[1]).powi(2) + (u[2] - v[2]).powi(2)).sqrt()
                };
                let excess_ns = (dist(a, p) + dist(p, b) - dist(a, b)) / c;
                errors.push(d.delay_ns - excess_ns);
            }
        }
        _ => {}
    });
    let rate = errors.len() as f64 / accepted_after_warmup as f64;
    let med = median(errors.clone());
    let abs_med = median(errors.iter().map(|e| e.abs()).collect());
    // The thesis measured a 0.8 ns median target-path error on its real network (§6.2).
    assert!(
        rate > 0.3,
        "target paths in {:.0}% of CIRs after warm-up",
        rate * 100.0
    );
    assert!(med.abs() < 0.7, "median error {med:.2} ns");
    assert!(
        abs_med < 1.2,
        "median |error| {abs_med:.2} ns over {} detections",
        errors.len()
    );
}
