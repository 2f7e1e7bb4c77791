//! Trails: each track's path as it is known a little later, a fixed-lag smoother of the
//! tracker's reports.
//!
//! A track's report at time τ uses only the target paths up to τ. Those that come in the next
//! half second still say much about where the person was at τ: the tracker's estimate trails
//! the evidence, and its errors are not independent from one report to the next. A trail
//! point for τ is the least-squares straight line through the track's reports in
//! [τ − `window_s`, τ + `lag_s`], evaluated at τ (a local linear fit: it keeps a walker's
//! constant speed unbiased), and it goes out once `lag_s` has passed. So trails are the better
//! estimate of where people were, `lag_s` late; tracks are the estimate of where they are now.
//! docs/fusion.md ("Trails") has the measurements behind the defaults.
//!
//! Pure: reports and times are passed in. When a track ends, its trail is completed from the
//! reports it had and then ends too.

use std::collections::{BTreeMap, VecDeque};

use cirrus_protocol::mesh::Track;

/// Parameters; `Default` is what the service uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrailParams {
    /// How long after a report its trail point goes out, s (the later reports it may use);
    /// 0 turns trails off.
    pub lag_s: f64,
    /// How far before the point the fit reaches, s.
    pub window_s: f64,
}

impl Default for TrailParams {
    fn default() -> Self {
        Self {
            lag_s: 0.5,
            window_s: 0.8,
        }
    }
}

/// What the trails report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TrailOutput {
    /// A trail point: the track `track.id` at `track.t`, as known `lag_s` later; `present` is
    /// the track's presence then.
    Point {
        /// The smoothed estimate (velocity from the fit; covariance and confidence those
        /// the track reported for that time).
        track: Track,
        /// Whether the track was present at `track.t`.
        present: bool,
    },
    /// The track's trail is complete (its track ended).
    Ended {
        /// The track.
        id: u32,
        /// The time of its last point.
        t: f64,
    },
}

#[derive(Debug, Clone, Default)]
struct History {
    /// The track's reports, oldest first, from `window_s` before the next point to be emitted.
    reports: VecDeque<(Track, bool)>,
    /// How many of `reports` already have their point.
    emitted: usize,
    /// The last point out.
    last: Option<Track>,
}

/// Every live track's trail.
#[derive(Debug, Clone)]
pub struct Trails {
    p: TrailParams,
    tracks: BTreeMap<u32, History>,
}

impl Trails {
    /// No trails yet.
    pub fn new(p: TrailParams) -> Self {
        Self {
            p,
            tracks: BTreeMap::new(),
        }
    }

    /// The tracker's reports at time `now`: every live track, with whether it is present.
    /// Pushes the trail points that are due (reports at least `lag_s` old), and completes and
    /// ends the trails of the tracks that are no longer reported.
    pub fn update(&mut self, now: f64, reports: &[(Track, bool)], out: &mut Vec<TrailOutput>) {
        if self.p.lag_s <= 0.0 {
            return;
        }
        let ended: Vec<u32> = self
            .tracks
            .keys()
            .filter(|id| !reports.iter().any(|(k, _)| k.id == **id))
            .copied()
            .collect();
        for id in ended {
            self.end(id, out);
        }
        for (track, present) in reports {
            let h = self.tracks.entry(track.id).or_default();
            // A report at or before the last one (the clock stepped back) starts the trail
            // again; the caller ends trails before that.
            if h.reports.back().is_some_and(|(k, _)| k.t >= track.t) {
                continue;
            }
            h.reports.push_back((*track, *present));
        }
        let p = self.p;
        for h in self.tracks.values_mut() {
            while h.emitted < h.reports.len() && h.reports[h.emitted].0.t + p.lag_s <= now {
                let (track, present) = point(&p, h, h.emitted);
                out.push(TrailOutput::Point { track, present });
                h.last = Some(track);
                h.emitted += 1;
            }
            h.prune(p.window_s);
        }
    }

    /// The last point out of each live track's trail (a track's trail ends with it), by id.
    pub fn latest(&self) -> impl Iterator<Item = &Track> + '_ {
        self.tracks.values().filter_map(|h| h.last.as_ref())
    }

    /// Complete and end every trail (the capture ended, or the clock stepped back).
    pub fn finish(&mut self, out: &mut Vec<TrailOutput>) {
        let ids: Vec<u32> = self.tracks.keys().copied().collect();
        for id in ids {
            self.end(id, out);
        }
    }

    fn end(&mut self, id: u32, out: &mut Vec<TrailOutput>) {
        let Some(mut h) = self.tracks.remove(&id) else {
            return;
        };
        while h.emitted < h.reports.len() {
            let (track, present) = point(&self.p, &h, h.emitted);
            out.push(TrailOutput::Point { track, present });
            h.emitted += 1;
        }
        if let Some((k, _)) = h.reports.back() {
            out.push(TrailOutput::Ended { id, t: k.t });
        }
    }
}

impl History {
    /// Forget the reports that no point still to come can use: those more than `window_s`
    /// before the next report to get its point (or, when all have theirs, the last).
    fn prune(&mut self, window_s: f64) {
        let Some((anchor, _)) = self.reports.get(self.emitted).or(self.reports.back()) else {
            return;
        };
        let keep_from = anchor.t - window_s;
        // Times increase, so every report dropped lies before the anchor and has its point.
        while self.reports.front().is_some_and(|(k, _)| k.t < keep_from) {
            self.reports.pop_front();
            self.emitted -= 1;
        }
    }
}

/// The trail point of report `i`, with the report's presence: the least-squares line through
/// the reports within [τ − window, τ + lag], at τ. With fewer than three reports, or all at one
/// time, the report itself.
fn point(p: &TrailParams, h: &History, i: usize) -> (Track, bool) {
    let (at, present) = h.reports[i];
    let tau = at.t;
    let near: Vec<&Track> = h
        .reports
        .iter()
        .map(|(k, _)| k)
        .filter(|k| k.t >= tau - p.window_s && k.t <= tau + p.lag_s)
        .collect();
    let mut track = at;
    #[allow(clippy::cast_precision_loss)]
    let n = near.len() as f64;
    let mt = near.iter().map(|k| k.t).sum::<f64>() / n;
    let stt: f64 = near.iter().map(|k| (k.t - mt).powi(2)).sum();
    if near.len() >= 3 && stt > 0.0 {
        let fit = |c: fn(&Track) -> f64| {
            let m = near.iter().map(|k| c(k)).sum::<f64>() / n;
            let slope = near.iter().map(|k| (k.t - mt) * (c(k) - m)).sum::<f64>() / stt;
            (m + slope * (tau - mt), slope)
        };
        (track.x, track.vx) = fit(|k| k.x);
        (track.y, track.vy) = fit(|k| k.y);
    }
    (track, present)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(id: u32, t: f64, x: f64, y: f64) -> (Track, bool) {
        (
            Track {
                id,
                t,
                x,
                y,
                vx: 0.0,
                vy: 0.0,
                cov: [[0.01, 0.0], [0.0, 0.01]],
                confidence: 0.9,
            },
            true,
        )
    }

    fn points(out: &[TrailOutput]) -> Vec<Track> {
        out.iter()
            .filter_map(|o| match o {
                TrailOutput::Point { track, .. } => Some(*track),
                TrailOutput::Ended { .. } => None,
            })
            .collect()
    }

    /// Feed report `i` at `f(i, t)`, t = 0.1 i s, for i = 0..=`last`, one track; every
    /// output.
    fn run(p: TrailParams, last: u32, f: impl Fn(u32, f64) -> (f64, f64)) -> Vec<TrailOutput> {
        let mut trails = Trails::new(p);
        let mut out = Vec::new();
        for i in 0..=last {
            let t = f64::from(i) * 0.1;
            let (x, y) = f(i, t);
            trails.update(t, &[report(3, t, x, y)], &mut out);
        }
        out
    }

    #[test]
    fn a_point_goes_out_lag_after_its_report() {
        let p = TrailParams::default();
        let mut trails = Trails::new(p);
        let mut out = Vec::new();
        trails.update(0.0, &[report(1, 0.0, 1.0, 1.0)], &mut out);
        trails.update(0.4, &[report(1, 0.4, 1.0, 1.0)], &mut out);
        assert!(out.is_empty(), "{out:?}");
        trails.update(0.5, &[report(1, 0.5, 1.0, 1.0)], &mut out);
        let pts = points(&out);
        assert_eq!(pts.len(), 1);
        assert_eq!(pts[0].t, 0.0);
    }

    #[test]
    fn a_walker_at_constant_speed_is_on_the_line() {
        // x = 1 + 0.8 t: every fit through points on a line is that line, at the start and
        // end of a trail (fewer reports on one side) as in its middle.
        let out = run(TrailParams::default(), 50, |_, t| {
            (1.0 + 0.8 * t, 2.0 - 0.3 * t)
        });
        let pts = points(&out);
        assert_eq!(
            pts.len(),
            46,
            "5 s of reports at 10 Hz, the last 0.5 s not yet due"
        );
        for k in &pts {
            assert!((k.x - (1.0 + 0.8 * k.t)).abs() < 1e-9, "{k:?}");
            assert!((k.y - (2.0 - 0.3 * k.t)).abs() < 1e-9, "{k:?}");
            assert!(
                (k.vx - 0.8).abs() < 1e-9 && (k.vy + 0.3).abs() < 1e-9,
                "{k:?}"
            );
        }
    }

    #[test]
    fn noise_is_reduced_by_the_fit() {
        // Alternating ±0.1 m on a standing person: a window of 14 reports (0.8 s back, 0.5 s
        // ahead) averages it to within 0.1/14·(a little more for the slope) of the truth.
        let out = run(TrailParams::default(), 60, |i, _| {
            let s = if i % 2 == 0 { 0.1 } else { -0.1 };
            (2.0 + s, 1.0)
        });
        let pts = points(&out);
        let inner: Vec<&Track> = pts.iter().filter(|k| k.t >= 0.8 && k.t <= 5.5).collect();
        assert!(!inner.is_empty());
        for k in inner {
            assert!((k.x - 2.0).abs() < 0.02, "{k:?}");
            assert_eq!(k.y, 1.0);
        }
    }

    #[test]
    fn an_ended_track_completes_its_trail_then_ends() {
        let p = TrailParams::default();
        let mut trails = Trails::new(p);
        let mut out = Vec::new();
        for i in 0..=20 {
            let t = f64::from(i) * 0.1;
            trails.update(t, &[report(5, t, t, 0.0)], &mut out);
        }
        let before = points(&out).len();
        assert_eq!(before, 16, "points for 0.0..=1.5 s");
        // Track 5 is gone at 2.1 s: its points for 1.6..=2.0 s go out, then the end.
        trails.update(2.1, &[], &mut out);
        let pts = points(&out);
        assert_eq!(pts.len(), 21);
        assert!((pts[20].t - 2.0).abs() < 1e-12 && (pts[20].x - 2.0).abs() < 1e-9);
        assert_eq!(
            out.last(),
            Some(&TrailOutput::Ended { id: 5, t: 2.0 }),
            "{out:?}"
        );
        // And nothing more of it.
        let n = out.len();
        trails.update(2.2, &[], &mut out);
        assert_eq!(out.len(), n);
    }

    #[test]
    fn latest_is_each_live_trails_last_point() {
        let mut trails = Trails::new(TrailParams::default());
        let mut out = Vec::new();
        for i in 0..=10 {
            let t = f64::from(i) * 0.1;
            trails.update(t, &[report(1, t, t, 0.0)], &mut out);
        }
        let last = points(&out).pop().unwrap();
        assert_eq!(trails.latest().copied().collect::<Vec<_>>(), vec![last]);
        assert!((last.t - 0.5).abs() < 1e-12);
        trails.update(1.1, &[], &mut out);
        assert_eq!(
            trails.latest().count(),
            0,
            "an ended trail has no latest point"
        );
    }

    #[test]
    fn finish_completes_every_trail() {
        let mut trails = Trails::new(TrailParams::default());
        let mut out = Vec::new();
        for i in 0..10 {
            let t = f64::from(i) * 0.1;
            trails.update(
                t,
                &[report(1, t, 0.0, 0.0), report(2, t, 1.0, 1.0)],
                &mut out,
            );
        }
        trails.finish(&mut out);
        for id in [1, 2] {
            let n = out
                .iter()
                .filter(|o| matches!(o, TrailOutput::Point { track, .. } if track.id == id))
                .count();
            assert_eq!(n, 10, "track {id}: one point per report");
        }
        assert_eq!(
            out.iter()
                .filter(|o| matches!(o, TrailOutput::Ended { .. }))
                .count(),
            2
        );
    }

    #[test]
    fn points_keep_the_reports_presence_and_time_order() {
        let mut trails = Trails::new(TrailParams::default());
        let mut out = Vec::new();
        for i in 0..30 {
            let t = f64::from(i) * 0.1;
            let (k, _) = report(1, t, 0.0, 0.0);
            trails.update(t, &[(k, i >= 10)], &mut out);
        }
        let mut last = f64::NEG_INFINITY;
        for o in &out {
            if let TrailOutput::Point { track, present } = o {
                assert!(track.t > last);
                last = track.t;
                assert_eq!(*present, track.t >= 0.95, "{o:?}");
            }
        }
    }

    #[test]
    fn lag_zero_turns_trails_off() {
        let out = run(
            TrailParams {
                lag_s: 0.0,
                ..TrailParams::default()
            },
            30,
            |_, t| (t, 0.0),
        );
        assert!(out.is_empty());
    }

    #[test]
    fn memory_stays_bounded() {
        let p = TrailParams::default();
        let mut trails = Trails::new(p);
        let mut out = Vec::new();
        for i in 0..6000 {
            let t = f64::from(i) * 0.1;
            trails.update(t, &[report(1, t, 0.0, 0.0)], &mut out);
            out.clear();
        }
        // The window before the next point and the lag after it: 0.8 + 0.5 s at 10 Hz.
        assert!(
            trails.tracks[&1].reports.len() <= 15,
            "{}",
            trails.tracks[&1].reports.len()
        );
    }
}
