//! Self-localization with a range model's anchor delays (docs/fusion.md, "Network map"):
//! `cargo bench -p cirrus-tests --bench map_delays` (≈ 2 min).
//!
//! The simulated vacuum's room (`edge-node/scenes/vacuum-tag.toml`) with uncalibrated antenna
//! delays on its five anchors (`DELAYS_NS`, −4.5 to +4.5 cm on every range). A P2 range model
//! (M = 30, one start) is fitted with ground-truth poses on the tag's ranges of two 60 s
//! captures (seeds 51, 52; 12 000 ranges); its pair offsets give each anchor's delay relative
//! to the anchors' mean (`RangeModel::anchor_delays`), printed against the truth. Then the
//! anchors' ranges to one another in each of two other captures (seeds 61, 62, 60 s) are
//! located, three anchors surveyed, without and with those delays taken off
//! (`MapParams::range_corrections_m`): the worst anchor's position error. Then the same with a model calibrated without ground truth (P2 §4: the
//! ranges and the wheel odometry alone, one round of `joint::calibrate`). Last, what
//! directional anchors' antenna patterns do to their map (`vacuum-anchors.toml`) and how far
//! the directions between anchors lie from those a tag shows them.

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]
#![allow(clippy::cast_precision_loss)] // counts

use std::collections::BTreeMap;

use cirrus_edge::sim::channel::anchor_range_bias;
use cirrus_fusion::map::{MapParams, NetworkMap, Reference};
use cirrus_fusion::range_model::data::{add_ranges, RangeSet};
use cirrus_fusion::range_model::fit::{fit, FitParams};
use cirrus_fusion::range_model::imu::ImuParams;
use cirrus_fusion::range_model::joint::{
    calibrate, samples, segments, CalibrateParams, JointParams, TagHeight,
};
use cirrus_fusion::range_model::RangeModel;
use cirrus_protocol::capture::{attitude_matrix, Capture, Record};
use cirrus_protocol::DeviceId;
use cirrus_tests::pipeline::{scene, ModelSource};
use rand::seq::SliceRandom;
use rand::SeedableRng;

const DELAYS_NS: [f64; 5] = [0.3, -0.2, 0.25, -0.3, 0.1];
const TAG: DeviceId = DeviceId(9);
const TAG_HEIGHT_M: f64 = 0.1;

fn main() {
    let truth: BTreeMap<DeviceId, [f64; 3]> = delayed_scene(0)
        .devices
        .iter()
        .map(|d| (DeviceId(d.id), d.pos))
        .collect();
    let mut set = RangeSet::default();
    let mut captures = Vec::new();
    for seed in [51, 52] {
        let (capture, poses) = simulate(seed);
        add_ranges(&mut set, &capture, &poses, TAG_HEIGHT_M, 0.1);
        captures.push(capture);
    }
    // The maps are made from captures the model did not see.
    let held: Vec<Capture> = [61, 62].into_iter().map(|seed| simulate(seed).0).collect();
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
    set.samples.shuffle(&mut rng);
    set.samples.truncate(12_000);
    let started = std::time::Instant::now();
    let fitted = fit(
        &set.samples,
        set.pairs.len(),
        &FitParams {
            starts: 1,
            ..FitParams::default()
        },
        &mut rng,
    )
    .expect("a fit");
    let source = ModelSource {
        captures: "simulated",
        tag_height_m: TAG_HEIGHT_M,
        attitudes: BTreeMap::new(),
    };
    let model = source.model(&fitted, &set.samples, &set.pairs, "truth");
    println!(
        "P2 model, M = 30, {} ranges of tag {} ({:.0} s)",
        set.samples.len(),
        TAG.0,
        started.elapsed().as_secs_f64()
    );
    report(&model, &held, &truth);

    // Without ground truth (P2 §4, as `calibrate-range` does it): the trajectories from the
    // ranges and the odometry, the model and the trajectories refined together, one round.
    let started = std::time::Instant::now();
    let seg = segments(
        &captures,
        0.1,
        TagHeight::Fixed(TAG_HEIGHT_M),
        &ImuParams::default(),
        &mut rand_pcg::Pcg64Mcg::seed_from_u64(3),
    )
    .expect("trajectories");
    let p = CalibrateParams {
        fit: FitParams {
            starts: 1,
            ..FitParams::default()
        },
        joint: JointParams::default(),
        rounds: 1,
        max_ranges: 12_000,
    };
    let joint = calibrate(
        seg.segments,
        seg.pairs.len(),
        &p,
        &mut rand_pcg::Pcg64Mcg::seed_from_u64(5),
        |_, _| {},
    )
    .expect("a calibration");
    let all = samples(&joint.segments, TAG_HEIGHT_M);
    let model = source.model(&joint.fitted, &all, &seg.pairs, "joint");
    println!();
    println!(
        "P2 model without ground truth (joint MAP with the odometry, one round; {:.0} s)",
        started.elapsed().as_secs_f64()
    );
    report(&model, &held, &truth);
    println!();
    directional_anchors();
}

/// What directional anchors do to the map, and why the range model cannot take it off: the
/// vacuum among anchors with directional antennas (`vacuum-anchors.toml`, each range also
/// carrying both antennas' patterns in the direction of the other end), its anchors' ranges to
/// one another located as ranged and with the simulator's own patterns taken off (what an
/// anchor-pattern term would have to supply); then, per anchor pair, how far the direction
/// to the other anchor is from every direction a tag's 90 s walk shows any anchor (the
/// antennas are one model: a pattern learnt from tag ranges is shared).
fn directional_anchors() {
    let sc = scene("vacuum-anchors.toml");
    let truth: BTreeMap<DeviceId, [f64; 3]> =
        sc.devices.iter().map(|d| (DeviceId(d.id), d.pos)).collect();
    let frames: BTreeMap<DeviceId, [[f64; 3]; 3]> = sc
        .devices
        .iter()
        .filter_map(|d| {
            let a = d.attitude_deg?;
            Some((DeviceId(d.id), attitude_matrix(a.map(f64::to_radians))))
        })
        .collect();
    // The unit vector from anchor `a` toward `p`, in a's antenna frame.
    let toward = |a: DeviceId, p: [f64; 3]| -> [f64; 3] {
        let (o, r) = (truth[&a], frames[&a]);
        let v = [0, 1, 2].map(|i| p[i] - o[i]);
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        [0, 1, 2].map(|j| (r[0][j] * v[0] + r[1][j] * v[1] + r[2][j] * v[2]) / n)
    };
    // Both ends' patterns on a range between anchors a and b.
    let pattern = |a: DeviceId, b: DeviceId| {
        anchor_range_bias(toward(a, truth[&b])) + anchor_range_bias(toward(b, truth[&a]))
    };
    println!("Directional anchors (vacuum-anchors.toml, three surveyed):");
    for seed in [61, 62] {
        let capture = cirrus_fusion::aoa::data::simulate(
            cirrus_edge::sim::Scene { seed, ..sc.clone() },
            60.0,
        )
        .expect("a scene")
        .0;
        for (label, off) in [("as ranged", false), ("the true patterns taken off", true)] {
            let surveyed: BTreeMap<DeviceId, [f64; 3]> =
                truth.iter().take(3).map(|(d, p)| (*d, *p)).collect();
            let mut map = NetworkMap::new(MapParams {
                reference: Reference::Surveyed(surveyed),
                ..MapParams::default()
            });
            for r in &capture.records {
                if let Record::Range(g) = r {
                    if frames.contains_key(&g.a) && frames.contains_key(&g.b) {
                        let c = if off { pattern(g.a, g.b) } else { 0.0 };
                        map.add_range(g.a, g.b, g.range_m - c);
                    }
                }
            }
            let s = map.solve().expect("a map");
            let worst = worst_error(&s.positions, &truth);
            println!(
                "seed {seed}, {label}: worst anchor {:.1} mm, rms residual {:.1} mm",
                1000.0 * worst,
                1000.0 * s.rms_residual_m
            );
        }
    }
    let (_, poses) = cirrus_fusion::aoa::data::simulate(
        cirrus_edge::sim::Scene {
            seed: 51,
            ..sc.clone()
        },
        90.0,
    )
    .expect("a scene");
    let h = sc.tags.first().map_or(0.1, |t| t.height);
    let seen: Vec<[f64; 3]> = poses
        .values()
        .flat_map(|track| track.poses.iter().step_by(10))
        .flat_map(|(_, p)| frames.keys().map(|&a| toward(a, [p[0], p[1], h])))
        .collect();
    println!(
        "| anchors | both patterns on their range | nearest direction a tag shows, from each end |"
    );
    println!("|---|---|---|");
    for &a in frames.keys() {
        for &b in frames.keys().filter(|&&b| b > a) {
            let gap = |from: DeviceId, to: DeviceId| {
                let u = toward(from, truth[&to]);
                seen.iter()
                    .map(|s| {
                        (s[0] * u[0] + s[1] * u[1] + s[2] * u[2])
                            .clamp(-1.0, 1.0)
                            .acos()
                    })
                    .fold(f64::INFINITY, f64::min)
                    .to_degrees()
            };
            println!(
                "| {}–{} | {:+.0} mm | {:.0}°, {:.0}° |",
                a.0,
                b.0,
                1000.0 * pattern(a, b),
                gap(a, b),
                gap(b, a)
            );
        }
    }
}

/// The worst device's horizontal distance from its true position, m.
fn worst_error(
    positions: &BTreeMap<DeviceId, nalgebra::Vector3<f64>>,
    truth: &BTreeMap<DeviceId, [f64; 3]>,
) -> f64 {
    truth
        .iter()
        .map(|(id, t)| {
            let q = positions[id];
            ((q.x - t[0]).powi(2) + (q.y - t[1]).powi(2)).sqrt()
        })
        .fold(0.0, f64::max)
}

/// The room of `vacuum-tag.toml` with `DELAYS_NS` on its anchors, walked with `seed`.
fn delayed_scene(seed: u64) -> cirrus_edge::sim::Scene {
    let mut sc = scene("vacuum-tag.toml");
    sc.seed = seed;
    for (d, x) in sc.devices.iter_mut().zip(DELAYS_NS) {
        d.antenna_delay_ns = x;
    }
    sc
}

/// 60 s of [`delayed_scene`]: the capture and the tag's true poses.
fn simulate(
    seed: u64,
) -> (
    Capture,
    BTreeMap<DeviceId, cirrus_fusion::aoa::data::PoseTrack>,
) {
    cirrus_fusion::aoa::data::simulate(delayed_scene(seed), 60.0).expect("a scene")
}

/// The model's relative delays against the truth, and each held-out capture's map without
/// and with them.
fn report(model: &RangeModel, captures: &[Capture], truth: &BTreeMap<DeviceId, [f64; 3]>) {
    let delays = model.anchor_delays();
    // The simulator's delay of device i lengthens each of its ranges by c·δᵢ/2.
    let c = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;
    let true_m: Vec<f64> = DELAYS_NS.iter().map(|d| c * d / 2.0).collect();
    let mean = true_m.iter().sum::<f64>() / true_m.len() as f64;
    println!("| anchor | relative delay, true | from the model |");
    println!("|---|---|---|");
    for ((id, got), t) in delays.iter().zip(&true_m) {
        println!(
            "| {} | {:+.1} mm | {:+.1} mm |",
            id.0,
            1000.0 * (t - mean),
            1000.0 * got
        );
    }
    for (k, capture) in captures.iter().enumerate() {
        for (label, corrections) in [
            ("as ranged", BTreeMap::new()),
            ("corrected", delays.clone()),
        ] {
            let surveyed: BTreeMap<DeviceId, [f64; 3]> =
                truth.iter().take(3).map(|(d, p)| (*d, *p)).collect();
            let mut map = NetworkMap::new(MapParams {
                reference: Reference::Surveyed(surveyed),
                range_corrections_m: corrections,
                ..MapParams::default()
            });
            let mut n = 0;
            for r in &capture.records {
                if let Record::Range(g) = r {
                    if g.a != TAG && g.b != TAG {
                        map.add_range(g.a, g.b, g.range_m);
                        n += 1;
                    }
                }
            }
            let s = map.solve().expect("a map");
            let worst = worst_error(&s.positions, truth);
            println!(
                "capture {}: {n} anchor ranges, {label}: worst anchor {:.1} mm, rms residual {:.1} mm",
                k + 1,
                1000.0 * worst,
                1000.0 * s.rms_residual_m
            );
        }
    }
}
