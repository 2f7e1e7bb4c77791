//! The simulated radio run through the edge node's filter banks, with every detection compared
//! to the ellipse of the true person position (thesis P5 eq. 5.1).

use std::collections::BTreeMap;

use cirrus_edge::bank::Receivers;
use cirrus_edge::cir_filter::{Cir, Outcome, Params, Radio};
use cirrus_edge::sim::{Event, Scene, Simulator};
use cirrus_protocol::DeviceId;

/// Height of a standing person's torso in the simulator, m (`cirrus_edge::sim::motion`): where
/// the truth puts a person's echo.
pub const TORSO_Z_M: f64 = 1.25;

/// A scene of `edge-node/scenes/`.
pub fn scene(name: &str) -> Scene {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../edge-node/scenes")
        .join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Scene::from_toml_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The environment variable `key` parsed, or `default` (the benches' knobs).
pub fn env_or<T: std::str::FromStr>(key: &str, default: T) -> T {
    std::env::var(key)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// `seconds` of scene `name` with `seed`: the capture and the tags' true poses.
pub fn simulate_tags(
    name: &str,
    seconds: f64,
    seed: u64,
) -> (
    cirrus_protocol::capture::Capture,
    std::collections::BTreeMap<cirrus_protocol::DeviceId, cirrus_fusion::aoa::data::PoseTrack>,
) {
    let mut sc = scene(name);
    sc.seed = seed;
    cirrus_fusion::aoa::data::simulate(sc, seconds).expect("a valid scene")
}

/// A held-out capture's scene: `scene` with `seed`, and with `CIRRUS_HELD_PATH=reversed` its
/// tags' waypoints in reverse order. The tags' motion does not depend on the seed, so without
/// it held-out captures retrace the training captures' path (new noise, the same poses); reversed,
/// the tags pass the same places facing the other way.
pub fn held_out(scene_name: &str, seed: u64) -> cirrus_edge::sim::Scene {
    let mut sc = scene(scene_name);
    sc.seed = seed;
    if std::env::var("CIRRUS_HELD_PATH").is_ok_and(|v| v == "reversed") {
        for t in &mut sc.tags {
            t.waypoints.reverse();
        }
    }
    sc
}

/// What a bench's range models record of their making: the captures they came from (named),
/// the tags' antenna height, and for an anchor-frame fit the anchors' attitudes.
#[derive(Debug, Clone)]
pub struct ModelSource<'a> {
    /// The training captures, as the model file names them.
    pub captures: &'a str,
    /// The tags' antenna height, m.
    pub tag_height_m: f64,
    /// The anchors' attitudes (empty for the tag-frame kernels).
    pub attitudes: std::collections::BTreeMap<cirrus_protocol::DeviceId, [f64; 3]>,
}

impl ModelSource<'_> {
    /// The model of a fit on `samples` (pairs `pairs`), its training named after the poses it
    /// used ("truth", "joint", …).
    pub fn model(
        &self,
        fitted: &cirrus_fusion::range_model::fit::Fitted,
        samples: &[cirrus_fusion::range_model::fit::RangeSample],
        pairs: &[(cirrus_protocol::DeviceId, cirrus_protocol::DeviceId)],
        poses: &str,
    ) -> cirrus_fusion::range_model::RangeModel {
        #[allow(clippy::cast_precision_loss)] // a count of ranges
        let per_range = fitted.nll / samples.len().max(1) as f64;
        cirrus_fusion::range_model::RangeModel::from_fit(
            fitted,
            samples,
            pairs,
            &self.attitudes,
            cirrus_fusion::range_model::RangeTraining {
                poses: poses.into(),
                captures: vec![self.captures.into()],
                samples: samples.len(),
                nll_per_range: per_range,
                tag_height_m: self.tag_height_m,
            },
        )
        .expect("a model")
    }
}

/// The true poses of a capture's tags.
pub type TagTruth = BTreeMap<DeviceId, cirrus_fusion::aoa::data::PoseTrack>;

/// Simulated tag captures with their truth, as `simulate_tags` gives them.
pub type TagCaptures = Vec<(cirrus_protocol::capture::Capture, TagTruth)>;

/// A range bench's data: training and held-out captures of one scene, and their ranges with
/// the true poses.
pub struct RangeData {
    /// The training captures.
    pub train: TagCaptures,
    /// The held-out ones.
    pub held: TagCaptures,
    /// The training ranges: at most `max_ranges` of them, a random subset beyond.
    pub set: cirrus_fusion::range_model::data::RangeSet,
    /// The held-out ranges, indexed by the training set's pairs.
    pub test: cirrus_fusion::range_model::data::RangeSet,
}

/// `scene` simulated `seconds` for each of `train` seeds and 60 s for each of `held`, the
/// tags' antennas `tag_height_m` up; the training ranges shuffled with `rng`.
pub fn range_data(
    scene: &str,
    seconds: f64,
    (train, held): (impl IntoIterator<Item = u64>, impl IntoIterator<Item = u64>),
    tag_height_m: f64,
    max_ranges: usize,
    rng: &mut impl rand::Rng,
) -> RangeData {
    use cirrus_fusion::range_model::data::{add_ranges, RangeSet};
    use rand::seq::SliceRandom;
    let train: TagCaptures = train
        .into_iter()
        .map(|s| simulate_tags(scene, seconds, s))
        .collect();
    let held: TagCaptures = held
        .into_iter()
        .map(|s| {
            cirrus_fusion::aoa::data::simulate(held_out(scene, s), 60.0).expect("a valid scene")
        })
        .collect();
    let mut set = RangeSet::default();
    for (c, truth) in &train {
        add_ranges(&mut set, c, truth, tag_height_m, 0.1);
    }
    let mut test = RangeSet {
        pairs: set.pairs.clone(),
        ..RangeSet::default()
    };
    for (c, truth) in &held {
        add_ranges(&mut test, c, truth, tag_height_m, 0.1);
    }
    set.samples.shuffle(rng);
    set.samples.truncate(max_ranges);
    RangeData {
        train,
        held,
        set,
        test,
    }
}

/// A range model fitted to `set` with the random starts of seed 2, and the seconds it took.
pub fn timed_fit(
    set: &cirrus_fusion::range_model::data::RangeSet,
    p: &cirrus_fusion::range_model::fit::FitParams,
) -> (cirrus_fusion::range_model::fit::Fitted, f64) {
    use rand::SeedableRng;
    let t = std::time::Instant::now();
    let fitted = cirrus_fusion::range_model::fit::fit(
        &set.samples,
        set.pairs.len(),
        p,
        &mut rand_pcg::Pcg64Mcg::seed_from_u64(2),
    )
    .expect("a fit");
    (fitted, t.elapsed().as_secs_f64())
}

/// The range + odometry tag filter's RMSE over held-out captures (seed 1 each), position (m)
/// and heading (°), with `model` or without.
pub fn held_out_tag_rmse(
    held: &TagCaptures,
    tag: cirrus_protocol::DeviceId,
    model: Option<&cirrus_fusion::range_model::RangeModel>,
    filter: cirrus_fusion::tag_tracker::TagParams,
    tag_height_m: f64,
) -> (f64, f64) {
    let (p, h, _) = held_out_scores(held, tag, |c, truth| {
        cirrus_fusion::range_model::eval::tag_rmse(c, tag, truth, model, filter, tag_height_m, 1)
    });
    (p, h)
}

/// The range + IMU tag filter's RMSE over held-out captures, position (m) and heading (°),
/// with `model` or without; and the height's (m) where the filter estimates it.
pub fn held_out_imu_tag_rmse(
    held: &TagCaptures,
    tag: cirrus_protocol::DeviceId,
    model: Option<&cirrus_fusion::range_model::RangeModel>,
    filter: cirrus_fusion::imu_tag_filter::ImuFilterParams,
    tag_height_m: f64,
) -> (f64, f64, Option<f64>) {
    held_out_scores(held, tag, |c, truth| {
        let setup = cirrus_fusion::imu_tag_filter::ImuTrackSetup {
            range_model: model,
            ..cirrus_fusion::imu_tag_filter::ImuTrackSetup::new(filter, tag_height_m)
        };
        cirrus_fusion::range_model::eval::imu_tag_rmse(c, tag, truth, &setup)
    })
}

/// The RMS over `held` of what `score` gives for each capture and `tag`'s truth: position,
/// heading, and the height where every capture scored it.
fn held_out_scores(
    held: &TagCaptures,
    tag: cirrus_protocol::DeviceId,
    score: impl Fn(
        &cirrus_protocol::capture::Capture,
        &cirrus_fusion::aoa::data::PoseTrack,
    ) -> Result<
        cirrus_fusion::range_model::eval::TagRmse,
        cirrus_fusion::aoa::data::DataError,
    >,
) -> (f64, f64, Option<f64>) {
    let (mut p, mut h) = (0.0, 0.0);
    let mut z = (!held.is_empty()).then_some(0.0);
    for (c, truth) in held {
        let r = score(c, &truth[&tag]).expect("surveyed anchors");
        p += r.pos_m.powi(2);
        h += r.heading_rad.powi(2);
        z = z.zip(r.height_m).map(|(z, e)| z + e * e);
    }
    #[allow(clippy::cast_precision_loss)] // a few captures
    let n = held.len().max(1) as f64;
    (
        (p / n).sqrt(),
        (h / n).sqrt().to_degrees(),
        z.map(|z| (z / n).sqrt()),
    )
}

/// Each estimated pose (x, y, θ) at a range's time with the true one, where the truth has it.
/// Segment i belongs to `truths[i]`, tag `tag`.
fn against_truth<'a>(
    segments: &'a [cirrus_fusion::range_model::joint::Segment],
    truths: &'a [&TagTruth],
    tag: DeviceId,
) -> impl Iterator<Item = ([f64; 3], [f64; 3])> + 'a {
    segments.iter().zip(truths).flat_map(move |(s, truth)| {
        s.ranges.iter().filter_map(move |r| {
            let q = truth.get(&tag).and_then(|p| p.at(r.t, 0.1))?;
            Some((s.spline.at(r.t), q))
        })
    })
}

/// The RMSE of estimated trajectories against the truth at their ranges' times: position (m)
/// and heading (°). Segment i belongs to `truths[i]`, tag `tag`.
pub fn trajectory_rmse(
    segments: &[cirrus_fusion::range_model::joint::Segment],
    truths: &[&TagTruth],
    tag: DeviceId,
) -> (f64, f64) {
    let (mut se, mut sh, mut n) = (0.0, 0.0, 0usize);
    for (e, q) in against_truth(segments, truths, tag) {
        se += (e[0] - q[0]).powi(2) + (e[1] - q[1]).powi(2);
        sh += cirrus_fusion::tag_tracker::wrap_pi(e[2] - q[2]).powi(2);
        n += 1;
    }
    #[allow(clippy::cast_precision_loss)] // a count of ranges
    let n = n.max(1) as f64;
    ((se / n).sqrt(), (sh / n).sqrt().to_degrees())
}

/// Mean error of the segments' positions in the tag's true frame (forward, left) against
/// `truths` at the ranges' times, m: a lever arm the trajectory took on
/// (`JointParams::lever_std_m`).
pub fn body_frame_offset(
    segments: &[cirrus_fusion::range_model::joint::Segment],
    truths: &[&TagTruth],
    tag: DeviceId,
) -> [f64; 2] {
    let (mut m, mut n) = ([0.0; 2], 0usize);
    for (e, q) in against_truth(segments, truths, tag) {
        let (sn, cs) = q[2].sin_cos();
        let (dx, dy) = (e[0] - q[0], e[1] - q[1]);
        m[0] += cs * dx + sn * dy;
        m[1] += -sn * dx + cs * dy;
        n += 1;
    }
    #[allow(clippy::cast_precision_loss)] // a count of ranges
    let n = n.max(1) as f64;
    m.map(|v| v / n)
}

/// RMS and mean error of the segments' tag heights against `truths`' at the ranges' times, m
/// (`fixed_m` for a segment whose height is not estimated; truths without heights skipped).
pub fn height_error(
    segments: &[cirrus_fusion::range_model::joint::Segment],
    truths: &[&TagTruth],
    tag: DeviceId,
    fixed_m: f64,
) -> (f64, f64) {
    let (mut se, mut sum, mut n) = (0.0, 0.0, 0usize);
    for (s, truth) in segments.iter().zip(truths) {
        for r in &s.ranges {
            if let Some(z) = truth.get(&tag).and_then(|p| p.height_at(r.t)) {
                let e = s.height_at(r.t, fixed_m) - z;
                se += e * e;
                sum += e;
                n += 1;
            }
        }
    }
    #[allow(clippy::cast_precision_loss)] // a count of ranges
    let n = n.max(1) as f64;
    ((se / n).sqrt(), sum / n)
}

/// `segments` with each trajectory replaced by the truth: the spline's coefficients are the
/// true poses at its knots (`joint::unwrapped_path`: heading unwrapped, held at the ends
/// beyond the truth). Used to
/// start a joint estimate from the true trajectory, to tell the optimiser's limits from the
/// posterior's.
pub fn true_trajectories(
    segments: &[cirrus_fusion::range_model::joint::Segment],
    truths: &[&TagTruth],
    tag: DeviceId,
) -> Vec<cirrus_fusion::range_model::joint::Segment> {
    segments
        .iter()
        .zip(truths)
        .map(|(s, truth)| {
            let mut s = s.clone();
            let path = truth
                .get(&tag)
                .and_then(|track| cirrus_fusion::range_model::joint::unwrapped_path(&track.poses));
            if let Some(path) = path {
                s.spline = s.spline.resampled(path);
            }
            // An estimated height starts from the truth's too (at the knots, as
            // `Spline::sample` places them), its bias from 0.
            let track = truth.get(&tag);
            if let (Some(h), Some(track)) = (s.height.as_mut(), track) {
                let (t0, dt) = (s.spline.t0, s.spline.dt);
                for (k, c) in h.coef.iter_mut().enumerate() {
                    #[allow(clippy::cast_precision_loss)] // a knot's index
                    let t = t0 + (k as f64 - 1.0) * dt;
                    if let Some(z) = track.height_at(t) {
                        *c = z;
                    }
                }
                h.acc_bias = 0.0;
            }
            s
        })
        .collect()
}

/// What the filters found over a simulated run.
#[derive(Debug, Clone, Default)]
pub struct Detections {
    /// detected − true excess delay, ns, one per target path; the true delay is that of the
    /// nearest person's ellipse (torso height).
    pub errors_ns: Vec<f64>,
    /// Target paths detected (with or without a person in the room).
    pub detections: usize,
    /// CIRs accepted by channels past warm-up.
    pub accepted: usize,
}

impl Detections {
    /// Share of accepted CIRs (after warm-up) that yielded a target path.
    pub fn rate(&self) -> f64 {
        self.detections as f64 / self.accepted.max(1) as f64
    }
}

/// Run `scene` for `seconds` with one filter bank per receiver.
pub fn run(scene: Scene, params: &Params, seconds: f64) -> Detections {
    let pos: BTreeMap<DeviceId, [f64; 3]> = scene
        .devices
        .iter()
        .map(|d| (DeviceId(d.id), d.pos))
        .collect();
    let radio = Radio::dw1000(scene.radio.preamble_symbols);
    let warmup = params.warmup;
    let mut sim = Simulator::new(scene).expect("a valid scene");
    let mut receivers = Receivers::new(params.clone(), radio).expect("valid parameters");
    let mut people: BTreeMap<String, [f64; 3]> = BTreeMap::new();
    let mut out = Detections::default();
    let c = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;
    let dist = |u: [f64; 3], v: [f64; 3]| {
        ((u[0] - v[0]).powi(2) + (u[1] - v[1]).powi(2) + (u[2] - v[2]).powi(2)).sqrt()
    };
    sim.run_until(seconds, &mut |e| match e {
        Event::Person(p) => {
            people.insert(p.id, [p.x, p.y, TORSO_Z_M]);
        }
        Event::Cir(r) => {
            let (Some(&a), Some(&b)) = (pos.get(&r.tx), pos.get(&r.rx)) else {
                return;
            };
            let outcome = receivers.update(r.rx, r.tx, &Cir::from(&r));
            let accepted = receivers
                .bank(r.rx)
                .and_then(|b| b.channel(r.tx))
                .map_or(0, |f| f.accepted());
            if accepted > warmup && !matches!(outcome, Outcome::Rejected(_)) {
                out.accepted += 1;
            }
            if let Outcome::Target(d) = outcome {
                out.detections += 1;
                let best = people
                    .values()
                    .map(|&p| d.delay_ns - (dist(a, p) + dist(p, b) - dist(a, b)) / c)
                    .min_by(|x, y| x.abs().total_cmp(&y.abs()));
                if let Some(e) = best {
                    out.errors_ns.push(e);
                }
            }
        }
        _ => {}
    });
    out
}

/// Per person of `people` (standing, torso at [`TORSO_Z_M`]), on how many ellipses (pairs of
/// `radios`) they are the nearest, i.e. have the smallest path radio → person → radio, so that
/// the first echo there is theirs. A tie goes to the later person.
pub fn nearest_on_ellipses(radios: &[[f64; 3]], people: &[[f64; 2]]) -> Vec<usize> {
    let d = |a: [f64; 3], q: [f64; 2]| {
        ((a[0] - q[0]).powi(2) + (a[1] - q[1]).powi(2) + (a[2] - TORSO_Z_M).powi(2)).sqrt()
    };
    let mut counts = vec![0usize; people.len()];
    for (i, a) in radios.iter().enumerate() {
        for b in &radios[i + 1..] {
            let path = |q: [f64; 2]| d(*a, q) + d(*b, q);
            let nearest = (0..people.len()).reduce(|best, k| {
                if path(people[k]) <= path(people[best]) {
                    k
                } else {
                    best
                }
            });
            if let Some(k) = nearest {
                counts[k] += 1;
            }
        }
    }
    counts
}

/// The median of `v`.
pub fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Tracking errors of the thesis pipeline over a simulated run: self-localization from the
/// simulated ranges, the edge filters, then the thesis particle filter on every target path.
#[derive(Debug, Clone, Default)]
pub struct TrackRun {
    /// (time, error in metres) of the estimate after each target path, against the nearest
    /// person (the thesis tracker follows one).
    pub errors: Vec<(f64, f64)>,
    /// Worst anchor position error of the self-localized map, metres (after a rigid fit).
    pub map_error_m: f64,
}

/// Run `scene` for `seconds` through self-localization, the edge filters and the thesis tracker.
pub fn track_thesis(scene: Scene, params: &Params, seconds: f64, seed: u64) -> TrackRun {
    use cirrus_fusion::map::{MapParams, NetworkMap, Reference};
    use cirrus_fusion::thesis_tracker::{Area, Observation, ThesisParams, ThesisTracker};
    use rand::SeedableRng;

    let truth: BTreeMap<DeviceId, [f64; 3]> = scene
        .devices
        .iter()
        .map(|d| (DeviceId(d.id), d.pos))
        .collect();
    // Surveyed frame from three devices, so that errors compare with the scene's coordinates.
    let surveyed = scene
        .devices
        .iter()
        .take(3)
        .map(|d| (DeviceId(d.id), [d.pos[0], d.pos[1], 0.0]))
        .collect();
    let area = Area::around(scene.room.corners(), 0.0).expect("a room with corners");
    let radio = Radio::dw1000(scene.radio.preamble_symbols);
    // First the map, from the first 5 s of ranges (the devices do not move).
    let mut map = NetworkMap::new(MapParams {
        reference: Reference::Surveyed(surveyed),
        ..MapParams::default()
    });
    let mut sim = Simulator::new(scene.clone()).expect("a valid scene");
    sim.run_until(5.0, &mut |e| {
        if let Event::Range(r) = e {
            if truth.contains_key(&r.a) && truth.contains_key(&r.b) {
                map.add_range(r.a, r.b, r.range_m);
            }
        }
    });
    let solved = map.solve().expect("the scene's devices can be located");
    let pos: BTreeMap<DeviceId, [f64; 2]> = solved
        .positions
        .iter()
        .map(|(d, p)| (*d, [p.x, p.y]))
        .collect();
    let map_error_m = truth
        .iter()
        .map(|(d, t)| ((pos[d][0] - t[0]).powi(2) + (pos[d][1] - t[1]).powi(2)).sqrt())
        .fold(0.0, f64::max);
    // Then tracking, on a fresh run of the same scene.
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
    let mut tracker = ThesisTracker::new(ThesisParams::default(), area, &mut rng);
    let mut receivers = Receivers::new(params.clone(), radio).expect("valid parameters");
    let mut people: BTreeMap<String, [f64; 2]> = BTreeMap::new();
    let mut out = TrackRun {
        errors: Vec::new(),
        map_error_m,
    };
    let mut sim = Simulator::new(scene).expect("a valid scene");
    sim.run_until(seconds, &mut |e| match e {
        Event::Person(p) => {
            people.insert(p.id, [p.x, p.y]);
        }
        Event::Cir(r) => {
            let (Some(&tx), Some(&rx)) = (pos.get(&r.tx), pos.get(&r.rx)) else {
                return;
            };
            if let Outcome::Target(d) = receivers.update(r.rx, r.tx, &Cir::from(&r)) {
                let est = tracker.update(
                    &Observation {
                        t: r.t,
                        channel: (r.tx, r.rx),
                        tx,
                        rx,
                        delay_ns: d.delay_ns,
                    },
                    &mut rng,
                );
                let err = people
                    .values()
                    .map(|p| ((est.pos[0] - p[0]).powi(2) + (est.pos[1] - p[1]).powi(2)).sqrt())
                    .fold(f64::INFINITY, f64::min);
                if err.is_finite() {
                    out.errors.push((r.t, err));
                }
            }
        }
        _ => {}
    });
    out
}

/// The thesis' AOA network (hidden layers `hidden`, at most `epochs` epochs, seed 1) trained
/// on `samples`, its provenance saying `labels` and `captures`; the epochs' progress on
/// stderr. The network, the training's seconds and its samples per second.
pub fn train_aoa(
    samples: &[cirrus_fusion::aoa::train::Sample],
    hidden: &[usize],
    epochs: usize,
    labels: &str,
    captures: &str,
) -> (cirrus_fusion::aoa::model::AoaNet, f64, f64) {
    use cirrus_fusion::aoa::train::{train, Provenance, TrainParams};
    use rand::SeedableRng;
    let p = TrainParams {
        hidden: hidden.to_vec(),
        max_epochs: epochs,
        ..TrainParams::default()
    };
    let provenance = Provenance {
        antenna: "sim three-pulse".into(),
        device: "dw1000".into(),
        labels: labels.into(),
        captures: vec![captures.into()],
    };
    let t = std::time::Instant::now();
    let mut done = 0;
    let net = train(
        samples,
        &p,
        &provenance,
        &mut rand_pcg::Pcg64Mcg::seed_from_u64(1),
        &mut |e| {
            done = e.epoch;
            eprintln!(
                "  epoch {:3}: validation loss {:.3}, {:.1} % < 15°",
                e.epoch,
                e.validation_loss,
                100.0 * e.validation_below_15deg
            );
            std::ops::ControlFlow::Continue(())
        },
    )
    .expect("training runs");
    let secs = t.elapsed().as_secs_f64();
    #[allow(clippy::cast_precision_loss)] // counts
    let rate = samples.len() as f64 * (1.0 - p.validation) * done as f64 / secs;
    (net, secs, rate)
}

/// The AOA network's hidden layers from `CIRRUS_AOA_HIDDEN` (e.g. `128,128`), the thesis'
/// 800-400-400 without it; and their name as the benches print it ("800-400-400").
pub fn hidden_layers() -> (Vec<usize>, String) {
    let hidden: Vec<usize> = std::env::var("CIRRUS_AOA_HIDDEN")
        .ok()
        .map(|s| s.split(',').filter_map(|x| x.trim().parse().ok()).collect())
        .unwrap_or_else(|| vec![800, 400, 400]);
    let name = hidden
        .iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join("-");
    (hidden, name)
}
