//! Tracking accuracy of the whole pipeline (simulated radio → edge filters → fusion core), scored
//! against the simulator's ground truth. The fusion side is `cirrus_fusion::eval::Evaluator`,
//! the code path of `fusion-service eval`.

use std::collections::BTreeMap;

use cirrus_edge::sim::{Event, Scene, Simulator};
use cirrus_fusion::config::{Config, Overrides};
use cirrus_fusion::eval::{EvalEvent, Evaluator};

/// The configuration a user of `scene`'s home would write: its site, a map frame surveyed from
/// three devices (so that errors compare with the scene's coordinates), the room's outline as
/// the floor and the room as one zone. `extra` is appended (TOML).
pub fn config_for(scene: &Scene, mode: &str, extra: &str) -> Config {
    let corners = scene.room.corners();
    // The first two devices and the next one off the line through them: three collinear
    // ones would leave the map's reflection open.
    let (a, b) = (&scene.devices[0], &scene.devices[1]);
    let third = scene.devices[2..]
        .iter()
        .find(|c| {
            let cross = (b.pos[0] - a.pos[0]) * (c.pos[1] - a.pos[1])
                - (b.pos[1] - a.pos[1]) * (c.pos[0] - a.pos[0]);
            cross.abs() > 1e-3
        })
        .expect("a scene whose devices are not all on one line");
    let surveyed: Vec<String> = [a, b, third]
        .iter()
        .map(|d| format!("\"{}\" = [{}, {}, 0.0]", d.id, d.pos[0], d.pos[1]))
        .collect();
    let polygon: Vec<String> = corners
        .iter()
        .map(|c| format!("[{}, {}]", c[0], c[1]))
        .collect();
    let text = format!(
        "site = \"{site}\"\nmode = \"{mode}\"\n\
         [map]\nreference = {{ surveyed = {{ {surveyed} }} }}\n\
         [floor]\noutline = [{polygon}]\n\
         [[zone]]\nname = \"room\"\npolygon = [{polygon}]\n{extra}\n",
        site = scene.site,
        surveyed = surveyed.join(", "),
        polygon = polygon.join(", "),
    );
    Config::from_toml_str(&text, None, &Overrides::default())
        .unwrap_or_else(|e| panic!("{e}\n{text}"))
}

/// `scene` with each of `seeds` (people walk other ways, noise differs), scored together:
/// errors pooled, coverage per person averaged, counts summed, the worst map error (tracks
/// and trails alike).
pub fn evaluate_seeds(
    scene: &Scene,
    config: &Config,
    seconds: f64,
    converge_s: f64,
    seeds: &[u64],
) -> Scores {
    let runs: Vec<Scores> = seeds
        .iter()
        .map(|&seed| {
            evaluate(
                &Scene {
                    seed,
                    ..scene.clone()
                },
                config,
                seconds,
                converge_s,
            )
        })
        .collect();
    Scores {
        tracks: pool(runs.iter().map(|r| &r.tracks)),
        trails: pool(runs.iter().map(|r| &r.trails)),
    }
}

/// Runs' scores pooled: errors pooled, coverage per person averaged, counts summed, the worst
/// map error.
fn pool<'a>(runs: impl Iterator<Item = &'a Score>) -> Score {
    let mut all = Score::default();
    let mut coverage: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for s in runs {
        all.errors.extend(&s.errors);
        for (k, c) in &s.coverage {
            coverage.entry(k.clone()).or_default().push(*c);
        }
        all.false_occupied_samples += s.false_occupied_samples;
        all.empty_samples += s.empty_samples;
        all.track_ids += s.track_ids;
        all.samples += s.samples;
        all.ghosts += s.ghosts;
        all.id_switches += s.id_switches;
        for (a, o) in all.outcomes.iter_mut().zip(s.outcomes) {
            *a += o;
        }
        all.map_error_m = all.map_error_m.max(s.map_error_m);
        all.gaps.extend(&s.gaps);
    }
    all.coverage = coverage
        .into_iter()
        .map(|(k, v)| (k, v.iter().sum::<f64>() / v.len() as f64))
        .collect();
    all
}

/// Scores of one run.
#[derive(Debug, Clone, Default)]
pub struct Score {
    /// Error of each (sample, person) with a matched present track after convergence, metres.
    pub errors: Vec<f64>,
    /// Per person: share of samples after convergence with a present track within 1 m.
    pub coverage: BTreeMap<String, f64>,
    /// Samples (10 Hz) after convergence with a zone occupied while nobody is in the scene.
    pub false_occupied_samples: usize,
    /// Samples after convergence with nobody in the scene.
    pub empty_samples: usize,
    /// Distinct track ids seen.
    pub track_ids: usize,
    /// Samples scored (10 Hz after convergence).
    pub samples: usize,
    /// Present tracks matched to nobody, summed over the samples.
    pub ghosts: usize,
    /// Identity switches (CLEAR MOT): samples at which a person covered by a track within 1 m
    /// is covered by another id than the last track that covered them, while that track is
    /// no longer within 1 m of them ([`identity_switched`]).
    pub id_switches: usize,
    /// Per (sample, person), where it went, counted by [`Outcome`] in its order.
    pub outcomes: [usize; Outcome::ALL.len()],
    /// Worst device position error of the final map, metres.
    pub map_error_m: f64,
    /// Length (samples) of each stretch in which a person was not covered, one entry per
    /// stretch and person, a stretch still open at the end included.
    pub gaps: Vec<usize>,
}

impl Score {
    /// Root-mean-square error, m.
    pub fn rmse(&self) -> f64 {
        (self.errors.iter().map(|e| e * e).sum::<f64>() / self.errors.len().max(1) as f64).sqrt()
    }

    /// Median error, m.
    pub fn median(&self) -> f64 {
        crate::pipeline::median(self.errors.clone())
    }

    /// Largest error, m.
    pub fn max(&self) -> f64 {
        self.errors.iter().copied().fold(0.0, f64::max)
    }

    /// Present tracks matched to nobody, per sample.
    pub fn ghosts_per_sample(&self) -> f64 {
        self.ghosts as f64 / self.samples.max(1) as f64
    }

    /// Share of the uncovered samples that lie in stretches of at least `len` samples.
    pub fn uncovered_in_gaps_of(&self, len: usize) -> f64 {
        let all: usize = self.gaps.iter().sum();
        let long: usize = self.gaps.iter().filter(|g| **g >= len).sum();
        long as f64 / all.max(1) as f64
    }

    /// The smallest coverage over the people (1 with nobody).
    pub fn min_coverage(&self) -> f64 {
        self.coverage.values().copied().fold(1.0, f64::min)
    }
}

/// Where a person's sample went: covered, or why not (the first that applies, in this order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// A present track within 1 m is matched to them.
    Covered,
    /// A present track within 1 m of them covers another person: two people, one track.
    Shared,
    /// A track within 1 m of them, live but not present (too little support).
    NotPresent,
    /// The nearest present track is 1–2 m away.
    Off,
    /// No track within 2 m.
    Lost,
}

impl Outcome {
    /// Every outcome, in order.
    pub const ALL: [Outcome; 5] = [
        Outcome::Covered,
        Outcome::Shared,
        Outcome::NotPresent,
        Outcome::Off,
        Outcome::Lost,
    ];

    /// Classify a person at `person`: `own`, the distance to the present track matched to
    /// them; `shared`, the present tracks that cover someone else; `present`, every present
    /// track; `not_present`, the live tracks that are not present.
    pub fn of(
        person: [f64; 2],
        own: Option<f64>,
        shared: &[[f64; 2]],
        present: &[[f64; 2]],
        not_present: &[[f64; 2]],
    ) -> Outcome {
        let within = |set: &[[f64; 2]], r: f64| set.iter().any(|q| dist(person, *q) <= r);
        if own.is_some_and(|d| d <= 1.0) {
            Outcome::Covered
        } else if within(shared, 1.0) {
            Outcome::Shared
        } else if within(not_present, 1.0) {
            Outcome::NotPresent
        } else if within(present, 2.0) {
            Outcome::Off
        } else {
            Outcome::Lost
        }
    }
}

/// The least total distance matching of people to tracks (brute force: a home holds few
/// people): for each person, the index of its track or `None`.
fn assign(people: &[[f64; 2]], tracks: &[[f64; 2]]) -> Vec<Option<usize>> {
    fn go(
        i: usize,
        people: &[[f64; 2]],
        tracks: &[[f64; 2]],
        used: &mut Vec<bool>,
        cur: &mut Vec<Option<usize>>,
        best: &mut (f64, Vec<Option<usize>>),
        cost: f64,
    ) {
        if cost >= best.0 {
            return;
        }
        if i == people.len() {
            *best = (cost, cur.clone());
            return;
        }
        // A person with no track costs a fixed 1 m (the coverage gate).
        cur[i] = None;
        go(i + 1, people, tracks, used, cur, best, cost + 1.0);
        for j in 0..tracks.len() {
            if !used[j] {
                let d = dist(people[i], tracks[j]);
                used[j] = true;
                cur[i] = Some(j);
                go(i + 1, people, tracks, used, cur, best, cost + d.min(1.0));
                used[j] = false;
            }
        }
        cur[i] = None;
    }
    let mut best = (f64::INFINITY, vec![None; people.len()]);
    go(
        0,
        people,
        tracks,
        &mut vec![false; tracks.len()],
        &mut vec![None; people.len()],
        &mut best,
        0.0,
    );
    best.1
}

/// CLEAR MOT's identity switch, for a person the assignment covers with track `id`: a
/// correspondence that still holds (`held`: the person's last track is live and within the
/// threshold of them) is kept whatever the assignment says, so two people close together whose
/// assignment flips between samples switch nothing; otherwise a track other than the last is
/// a switch and becomes the person's track.
fn identity_switched(last: &mut Option<u32>, id: u32, held: impl Fn(u32) -> bool) -> bool {
    match *last {
        Some(l) if l == id || held(l) => false,
        previous => {
            *last = Some(id);
            previous.is_some()
        }
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The people and the zones at one scoring instant (10 Hz after convergence).
#[derive(Debug, Clone)]
struct Sample {
    t: f64,
    /// Each person's position, by name.
    people: BTreeMap<String, [f64; 2]>,
    /// How many events the evaluator had written then.
    fed: usize,
    /// Whether any zone was occupied then.
    occupied: bool,
}

/// One position report of a track or a trail: (track id, position, present, time it describes).
type Report = (u32, [f64; 2], bool, f64);

/// Each trail's points in time order: (time, position, present), by track id.
type TrailPoints = BTreeMap<u32, Vec<(f64, [f64; 2], bool)>>;

/// Run `scene` for `seconds` through the evaluator with `config`; score its tracks and its
/// trails after `converge_s`.
pub fn evaluate(scene: &Scene, config: &Config, seconds: f64, converge_s: f64) -> Scores {
    let header = scene.capture_header().expect("a valid scene");
    let mut ev = Evaluator::new(config, &header).expect("valid parameters");
    let mut sim = Simulator::new(scene.clone()).expect("a valid scene");
    let mut people: BTreeMap<String, [f64; 2]> = BTreeMap::new();
    let mut occupied: BTreeMap<String, bool> = BTreeMap::new();
    let mut events = Vec::new();
    let mut samples = Vec::new();
    let mut next_sample = converge_s;
    let mut fed = 0;
    sim.run_until(seconds, &mut |e| {
        let t = e.t();
        if let Event::Person(p) = &e {
            people.insert(p.id.clone(), [p.x, p.y]);
        }
        if let Some(r) = e.into_record() {
            ev.update(&r, &mut events);
        }
        for x in &events[fed..] {
            if let EvalEvent::Presence {
                zone, occupied: o, ..
            } = x
            {
                occupied.insert(zone.clone(), *o);
            }
        }
        fed = events.len();
        while t >= next_sample {
            samples.push(Sample {
                t: next_sample,
                people: people.clone(),
                fed,
                occupied: occupied.values().any(|o| *o),
            });
            next_sample += 0.1;
        }
    });
    ev.finish(&mut events);
    // Tracks as the scorer had them at each sample (every event written by then); trails
    // at the time they describe, since they are written later: each trail's points joined by
    // straight lines, as a path is drawn, and read at the samples.
    let mut tracks: Vec<(f64, Report)> = Vec::new();
    let mut trails = TrailPoints::new();
    for (i, e) in events.iter().enumerate() {
        match e {
            EvalEvent::Track {
                t,
                id,
                x,
                y,
                present,
            } => tracks.push((i as f64, (*id, [*x, *y], *present, *t))),
            EvalEvent::Trail {
                t,
                id,
                x,
                y,
                present,
            } => trails
                .entry(*id)
                .or_default()
                .push((*t, [*x, *y], *present)),
            _ => {}
        }
    }
    let trails = on_grid(&trails, &samples);
    let map_error_m = map_error(scene, &events);
    let mut tracks = score_reports(scene, &samples, &tracks, |s| s.fed as f64 - 0.5);
    let mut trails = score_reports(scene, &samples, &trails, |s| s.t + 1e-9);
    tracks.map_error_m = map_error_m;
    trails.map_error_m = map_error_m;
    Scores { tracks, trails }
}

/// Each trail's points (in time order) read at the samples' times between its first and
/// last: the straight line between the points before and after, present as the one before.
/// Reports ordered by time.
fn on_grid(trails: &TrailPoints, samples: &[Sample]) -> Vec<(f64, Report)> {
    let mut out = Vec::new();
    for (id, points) in trails {
        let mut k = 0;
        for s in samples {
            while k + 1 < points.len() && points[k + 1].0 <= s.t {
                k += 1;
            }
            let (t0, p0, present) = points[k];
            if s.t < t0 {
                continue;
            }
            let Some(&(t1, p1, _)) = points.get(k + 1) else {
                if s.t == t0 {
                    out.push((s.t, (*id, p0, present, s.t)));
                }
                break;
            };
            let w = (s.t - t0) / (t1 - t0);
            let p = [p0[0] + w * (p1[0] - p0[0]), p0[1] + w * (p1[1] - p0[1])];
            out.push((s.t, (*id, p, present, s.t)));
        }
    }
    out.sort_by(|a, b| a.0.total_cmp(&b.0));
    out
}

/// A run's tracks and trails, scored alike ([`Score`]).
#[derive(Debug, Clone, Default)]
pub struct Scores {
    /// The tracks, as they are reported.
    pub tracks: Score,
    /// The tracks' trails (smoothed, reported later; scored at the time they describe).
    pub trails: Score,
}

/// The worst device's distance from its true position in the last map of `events`.
fn map_error(scene: &Scene, events: &[EvalEvent]) -> f64 {
    let truth: BTreeMap<u16, [f64; 2]> = scene
        .devices
        .iter()
        .map(|d| (d.id, [d.pos[0], d.pos[1]]))
        .collect();
    events
        .iter()
        .rev()
        .find_map(|e| match e {
            EvalEvent::Devices { positions, .. } => Some(
                truth
                    .iter()
                    .map(|(id, t)| {
                        positions
                            .get(id)
                            .map_or(f64::INFINITY, |p| dist([p[0], p[1]], *t))
                    })
                    .fold(0.0, f64::max),
            ),
            _ => None,
        })
        .unwrap_or(f64::INFINITY)
}

/// Score `reports` (ordered by their key) at each sample: a sample sees the reports whose key
/// is at most `seen_by(sample)`, each track at its latest one, when that is less than 0.25 s
/// older than the sample.
fn score_reports(
    scene: &Scene,
    samples: &[Sample],
    reports: &[(f64, Report)],
    seen_by: impl Fn(&Sample) -> f64,
) -> Score {
    let mut score = Score::default();
    let mut tracks: BTreeMap<u32, ([f64; 2], bool, f64)> = BTreeMap::new();
    let mut covered: BTreeMap<String, (usize, usize)> = scene
        .people
        .iter()
        .map(|p| (p.id.clone(), (0, 0)))
        .collect();
    let mut ids = std::collections::BTreeSet::new();
    let mut last_id: BTreeMap<String, Option<u32>> = BTreeMap::new();
    // Per person, the length of the uncovered stretch they are in (0: covered).
    let mut gap: BTreeMap<String, usize> = BTreeMap::new();
    let mut next = 0;
    for sample in samples {
        let by = seen_by(sample);
        while next < reports.len() && reports[next].0 <= by {
            let (id, pos, present, t) = reports[next].1;
            ids.insert(id);
            tracks.insert(id, (pos, present, t));
            next += 1;
        }
        let at = sample.t;
        let (live_ids, live): (Vec<u32>, Vec<[f64; 2]>) = tracks
            .iter()
            .filter(|(_, (_, present, seen))| *present && *seen > at - 0.25)
            .map(|(id, (p, _, _))| (*id, *p))
            .unzip();
        let names: Vec<&String> = sample.people.keys().collect();
        let pos: Vec<[f64; 2]> = sample.people.values().copied().collect();
        let matching = assign(&pos, &live);
        let matched = matching.iter().flatten().count();
        let not_present: Vec<[f64; 2]> = tracks
            .values()
            .filter(|(_, present, seen)| !*present && *seen > at - 0.25)
            .map(|(p, _, _)| *p)
            .collect();
        for (i, m) in matching.iter().enumerate() {
            let own = m.map(|j| dist(pos[i], live[j]));
            let shared: Vec<[f64; 2]> = matching
                .iter()
                .enumerate()
                .filter_map(|(k, n)| match n {
                    Some(j) if k != i && dist(pos[k], live[*j]) <= 1.0 => Some(live[*j]),
                    _ => None,
                })
                .collect();
            let o = Outcome::of(pos[i], own, &shared, &live, &not_present);
            score.outcomes[o as usize] += 1;
        }
        score.samples += 1;
        score.ghosts += live.len() - matched;
        for (i, m) in matching.into_iter().enumerate() {
            let c = covered.entry(names[i].clone()).or_default();
            c.1 += 1;
            let hit = m.is_some_and(|j| dist(pos[i], live[j]) <= 1.0);
            let g = gap.entry(names[i].clone()).or_insert(0);
            if hit && *g > 0 {
                score.gaps.push(*g);
                *g = 0;
            } else if !hit {
                *g += 1;
            }
            if let Some(j) = m {
                let d = dist(pos[i], live[j]);
                score.errors.push(d);
                if d <= 1.0 {
                    c.0 += 1;
                    let last = last_id.entry(names[i].clone()).or_insert(None);
                    let held = |l: u32| {
                        live_ids
                            .iter()
                            .zip(&live)
                            .any(|(k, q)| *k == l && dist(pos[i], *q) <= 1.0)
                    };
                    if identity_switched(last, live_ids[j], held) {
                        score.id_switches += 1;
                    }
                }
            }
        }
        if scene.people.is_empty() {
            score.empty_samples += 1;
            if sample.occupied {
                score.false_occupied_samples += 1;
            }
        }
    }
    // Reports after the last sample still count as ids.
    ids.extend(reports[next..].iter().map(|r| r.1 .0));
    score.gaps.extend(gap.into_values().filter(|g| *g > 0));
    score.coverage = covered
        .into_iter()
        .map(|(k, (hit, n))| (k, hit as f64 / n.max(1) as f64))
        .collect();
    score.track_ids = ids.len();
    score
}

#[cfg(test)]
mod tests {
    use super::{identity_switched, Outcome};

    #[test]
    fn a_persons_sample_goes_to_the_first_outcome_that_applies() {
        let me = [0.0, 0.0];
        let near = [0.6, 0.0];
        let far = [1.5, 0.0];
        assert_eq!(
            Outcome::of(me, Some(0.6), &[], &[near], &[]),
            Outcome::Covered
        );
        // Matched only at 1.5 m, while someone else's track is 0.6 m away: shared.
        assert_eq!(
            Outcome::of(me, Some(1.5), &[near], &[near, far], &[near]),
            Outcome::Shared
        );
        assert_eq!(
            Outcome::of(me, None, &[], &[far], &[near]),
            Outcome::NotPresent
        );
        assert_eq!(Outcome::of(me, Some(1.5), &[], &[far], &[]), Outcome::Off);
        assert_eq!(
            Outcome::of(me, None, &[], &[[2.5, 0.0]], &[far]),
            Outcome::Lost
        );
    }

    #[test]
    fn an_identity_switches_only_when_the_last_correspondence_no_longer_holds() {
        let mut last = None;
        // The first track to cover a person is no switch, nor is the same track again.
        assert!(!identity_switched(&mut last, 7, |_| false));
        assert!(!identity_switched(&mut last, 7, |_| false));
        // Another track while track 7 is still within the threshold: kept, no switch.
        assert!(!identity_switched(&mut last, 9, |l| l == 7));
        assert_eq!(last, Some(7));
        // Track 7 gone or too far: track 9 is a switch, and the person's track from then on.
        assert!(identity_switched(&mut last, 9, |_| false));
        assert_eq!(last, Some(9));
        assert!(!identity_switched(&mut last, 9, |_| false));
    }
}
