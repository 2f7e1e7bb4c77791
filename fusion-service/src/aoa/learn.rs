//! Learning on the go (thesis P4 §6.3 and its outlook): while the service runs, every tag's
//! range + odometry filter labels the CIR windows the tag receives (eq. 4.27), the labelled
//! windows are kept, and from time to time a network is trained on them. A new network
//! replaces the one in use only if it scores better on the most recent windows, which neither
//! was trained on; a network that scores below a floor there is not used at all.
//!
//! [`Learner`] is the bookkeeping — which windows to keep, when to train, on what, and the
//! verdict — as a plain state machine. It never trains or scores: it hands out a [`Job`] and
//! is given the [`Outcome`] — the new network and both networks' scores on the held-out
//! windows — that [`run_job`] made of it, in the daemon's worker thread or in-line in the
//! offline evaluator.

#![allow(clippy::cast_possible_truncation)] // sample counts from shares

use std::collections::VecDeque;
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use rand::{Rng, RngExt, SeedableRng};
use serde_json::{json, Value};

use super::dist::{angle_error, map_estimate, FIFTEEN_DEG};
use super::model::{AoaNet, ModelError};
use super::train::{train, EpochReport, Provenance, Sample, TrainError, TrainParams};

/// Learning parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct LearnParams {
    /// Labelled windows kept at most (the oldest go first).
    pub capacity: usize,
    /// Keep one labelled window of every this many (consecutive windows are nearly alike).
    pub keep_every: usize,
    /// Windows needed before the first training.
    pub min_samples: usize,
    /// New windows needed since the last training before the next.
    pub retrain_after: usize,
    /// Seconds at least from one training's start to the next.
    pub min_interval_s: f64,
    /// Share of the kept windows, the newest, held out to judge the networks.
    pub holdout: f64,
    /// A new network must score this much better (share below 15°) than the one in use.
    pub margin: f64,
    /// Labels count only once the label filter has run this long, s.
    pub settle_s: f64,
    /// … and while its position's standard deviation is below this, m.
    pub max_pos_std_m: f64,
    /// … and its heading's below this, rad.
    pub max_heading_std_rad: f64,
    /// How the networks are trained.
    pub train: TrainParams,
    /// Recorded in the learnt models' metadata.
    pub antenna: String,
}

impl Default for LearnParams {
    fn default() -> Self {
        Self {
            capacity: 50_000,
            keep_every: 5,
            min_samples: 20_000,
            retrain_after: 20_000,
            min_interval_s: 1800.0,
            holdout: 0.2,
            margin: 0.02,
            settle_s: 5.0,
            max_pos_std_m: 0.15,
            max_heading_std_rad: 15f64.to_radians(),
            // The thesis' batch of 2000 suits its large offline sets; on the go there are
            // fewer windows, and more, smaller steps learn more from them.
            train: TrainParams {
                max_epochs: 30,
                batch: 500,
                ..TrainParams::default()
            },
            antenna: "learnt on the go".into(),
        }
    }
}

/// A network shared between the core and its shell (equal when it is the same network).
#[derive(Debug, Clone)]
pub struct SharedNet(pub Arc<AoaNet>);

impl PartialEq for SharedNet {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}

/// A training for the shell to run.
#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    /// Which training this is (the verdict must name it).
    pub id: u64,
    /// When it was handed out, s (message time).
    pub t: f64,
    /// The windows to train on (older than the held-out ones).
    pub train: Vec<Sample>,
    /// The newest windows, held out.
    pub holdout: Vec<Sample>,
    /// How to train.
    pub params: TrainParams,
    /// Seeds the training's generator.
    pub seed: u64,
    /// For the metadata.
    pub provenance: Provenance,
    /// The network in use when the job was handed out (scored on the same windows).
    pub current: Option<SharedNet>,
}

/// What a job made: the new network and the shares of the held-out windows within 15° for it
/// and for the network in use.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The new network.
    pub net: SharedNet,
    /// Its score.
    pub candidate: f64,
    /// The score of the job's `current` network, if it had one.
    pub current: Option<f64>,
}

/// What came of a training.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    /// The job.
    pub job: u64,
    /// Share of the held-out windows below 15° for the new network; `None`: training failed.
    pub candidate: Option<f64>,
    /// … for the network in use before, if any.
    pub current: Option<f64>,
    /// Whether the new network replaces it.
    pub accepted: bool,
    /// Whether a network is in use now (a network below the floor is not).
    pub in_use: bool,
    /// Why training failed.
    pub error: Option<String>,
}

/// The learner's counters and latest verdict, for `state/tags`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LearnStatus {
    /// Labelled windows kept now.
    pub samples: usize,
    /// Labelled windows offered so far.
    pub offered: u64,
    /// Trainings handed out.
    pub trainings: u64,
    /// New networks accepted.
    pub accepted: u64,
    /// A training is running.
    pub training: bool,
    /// The latest verdict.
    pub last: Option<Verdict>,
}

/// The learner.
#[derive(Debug)]
pub struct Learner {
    p: LearnParams,
    kept: VecDeque<Sample>,
    offered: u64,
    new_since_job: usize,
    next_allowed: f64,
    pending: Option<u64>,
    next_id: u64,
    status: LearnStatus,
}

impl Learner {
    /// Nothing collected yet.
    pub fn new(p: LearnParams) -> Self {
        Self {
            kept: VecDeque::with_capacity(p.capacity.min(1 << 16)),
            p,
            offered: 0,
            new_since_job: 0,
            next_allowed: f64::NEG_INFINITY,
            pending: None,
            next_id: 1,
            status: LearnStatus::default(),
        }
    }

    /// The parameters.
    pub fn params(&self) -> &LearnParams {
        &self.p
    }

    /// Whether the next labelled window would be kept (so the caller labels only those).
    pub fn wants(&mut self) -> bool {
        self.offered += 1;
        (self.offered - 1).is_multiple_of(self.p.keep_every.max(1) as u64)
    }

    /// Keep a labelled window the caller was [`wants`](Self::wants)-told to label.
    pub fn keep(&mut self, s: Sample) {
        if !s.angle.is_finite() || s.features.iter().any(|v| !v.is_finite()) {
            return;
        }
        if self.kept.len() >= self.p.capacity.max(1) {
            self.kept.pop_front();
        }
        self.kept.push_back(s);
        self.new_since_job += 1;
    }

    /// A training, if one is due at `now`: enough windows, enough new ones, long enough since
    /// the last, and none running. `current` is the network in use, to be judged with the new.
    pub fn poll(
        &mut self,
        now: f64,
        current: Option<&Arc<AoaNet>>,
        rng: &mut impl Rng,
    ) -> Option<Job> {
        let due = self.pending.is_none()
            && self.kept.len() >= self.p.min_samples.max(1)
            && self.new_since_job >= self.p.retrain_after
            && now >= self.next_allowed;
        if !due {
            return None;
        }
        let n = self.kept.len();
        let n_hold = ((n as f64 * self.p.holdout).round() as usize).clamp(1, n - 1);
        let (older, newest): (Vec<Sample>, Vec<Sample>) = {
            let all: Vec<Sample> = self.kept.iter().copied().collect();
            let (a, b) = all.split_at(n - n_hold);
            (a.to_vec(), b.to_vec())
        };
        let id = self.next_id;
        self.next_id += 1;
        self.pending = Some(id);
        self.new_since_job = 0;
        self.next_allowed = now + self.p.min_interval_s;
        self.status.trainings += 1;
        Some(Job {
            id,
            t: now,
            train: older,
            holdout: newest,
            params: self.p.train.clone(),
            seed: rng.random(),
            provenance: Provenance {
                antenna: self.p.antenna.clone(),
                device: "dw1000".into(),
                labels: "fused-online".into(),
                captures: Vec::new(),
            },
            current: current.map(|n| SharedNet(n.clone())),
        })
    }

    /// The verdict on job `job`'s outcome — the new network's score and the current one's
    /// on the held-out windows — or on why there is none. The new network replaces the one in
    /// use if it scores at least `floor` and `margin` more; the one in use stays in use only if
    /// it scores at least `floor` (after a failed training, as it was: `in_use`). `None`: not
    /// the training this learner awaits.
    pub fn judge(
        &mut self,
        job: u64,
        outcome: Result<(f64, Option<f64>), String>,
        floor: f64,
        in_use: bool,
    ) -> Option<Verdict> {
        if self.pending != Some(job) {
            return None;
        }
        self.pending = None;
        let (candidate, current, error) = match outcome {
            Ok((c, cur)) => (Some(c), cur, None),
            Err(e) => (None, None, Some(e)),
        };
        let accepted = candidate
            .is_some_and(|c| c >= floor && current.is_none_or(|cur| c >= cur + self.p.margin));
        let v = Verdict {
            job,
            candidate,
            current,
            accepted,
            in_use: if error.is_some() {
                in_use
            } else {
                accepted || current.is_some_and(|s| s >= floor)
            },
            error,
        };
        if accepted {
            self.status.accepted += 1;
        }
        self.status.last = Some(v.clone());
        Some(v)
    }

    /// The counters and the latest verdict.
    pub fn status(&self) -> LearnStatus {
        LearnStatus {
            samples: self.kept.len(),
            offered: self.offered,
            training: self.pending.is_some(),
            ..self.status.clone()
        }
    }

    /// [`status`](Self::status) as JSON.
    pub fn status_json(&self) -> Value {
        let s = self.status();
        json!({
            "samples": s.samples, "offered": s.offered, "trainings": s.trainings,
            "accepted": s.accepted, "training": s.training,
            "last": s.last.map(|v| json!({
                "job": v.job, "candidate": v.candidate, "current": v.current,
                "accepted": v.accepted, "in_use": v.in_use, "error": v.error,
            })),
        })
    }
}

/// Share of `samples` whose MAP estimate (one CIR) is within 15° of the label.
pub fn score(net: &AoaNet, samples: &[Sample]) -> Result<f64, ModelError> {
    if samples.is_empty() {
        return Ok(0.0);
    }
    let mut hits = 0usize;
    for chunk in samples.chunks(4096) {
        let rows: Vec<_> = chunk.iter().map(|s| s.features).collect();
        for (p, s) in net.predict(&rows)?.iter().zip(chunk) {
            if angle_error(map_estimate(p), s.angle) < FIFTEEN_DEG {
                hits += 1;
            }
        }
    }
    Ok(hits as f64 / samples.len() as f64)
}

/// Train the network `job` asks for, deterministically for its seed, and score it and the
/// job's current network on the held-out windows; stops early (with
/// [`TrainError::Cancelled`]) once `cancel` is set. `progress` sees every epoch.
pub fn run_job(
    job: &Job,
    cancel: &AtomicBool,
    progress: &mut dyn FnMut(&EpochReport),
) -> Result<Outcome, TrainError> {
    let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(job.seed);
    let mut epoch = |e: &EpochReport| {
        progress(e);
        if cancel.load(Ordering::Relaxed) {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let net = train(
        &job.train,
        &job.params,
        &job.provenance,
        &mut rng,
        &mut epoch,
    )?;
    let candidate = score(&net, &job.holdout)?;
    let current = match &job.current {
        Some(c) => Some(score(&c.0, &job.holdout)?),
        None => None,
    };
    Ok(Outcome {
        net: SharedNet(Arc::new(net)),
        candidate,
        current,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::aoa::features::N_FEATURES;
    use std::f64::consts::TAU;

    /// A window whose features say its angle plainly (cos and sin in the first two).
    fn plain(angle: f64) -> Sample {
        let mut features = [0.0f32; N_FEATURES];
        features[0] = angle.cos() as f32;
        features[1] = angle.sin() as f32;
        Sample { features, angle }
    }

    fn small() -> LearnParams {
        LearnParams {
            capacity: 1000,
            keep_every: 3,
            min_samples: 600,
            retrain_after: 300,
            min_interval_s: 100.0,
            train: TrainParams {
                hidden: vec![32],
                bins: 32,
                batch: 200,
                max_epochs: 200,
                patience: 10,
                learning_rate: 1e-2,
                ..TrainParams::default()
            },
            ..LearnParams::default()
        }
    }

    #[test]
    fn one_window_in_keep_every_is_wanted_and_the_oldest_go_first() {
        let mut l = Learner::new(small());
        let wanted: Vec<bool> = (0..7).map(|_| l.wants()).collect();
        assert_eq!(
            wanted,
            [true, false, false, true, false, false, true],
            "1 in 3"
        );
        for i in 0..1500 {
            l.keep(plain(f64::from(i) * 1e-3));
        }
        l.keep(plain(f64::NAN));
        let s = l.status();
        assert_eq!((s.samples, s.offered), (1000, 7), "capacity; NaN refused");
        assert!((l.kept[0].angle - 0.5).abs() < 1e-12, "the first 500 went");
    }

    #[test]
    fn a_training_is_due_with_enough_new_windows_and_holds_out_the_newest() {
        let mut l = Learner::new(small());
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(1);
        for i in 0..599 {
            l.keep(plain(f64::from(i) * 1e-3));
        }
        assert!(l.poll(0.0, None, &mut rng).is_none(), "599 < min_samples");
        l.keep(plain(0.599));
        let job = l.poll(0.0, None, &mut rng).expect("due");
        assert_eq!((job.train.len(), job.holdout.len()), (480, 120));
        assert!(
            job.train.iter().all(|s| s.angle < job.holdout[0].angle),
            "the held-out windows are the newest"
        );
        for i in 0..400 {
            l.keep(plain(f64::from(i)));
        }
        assert!(l.poll(200.0, None, &mut rng).is_none(), "one at a time");
        assert!(l
            .judge(job.id, Err("stopped".into()), 0.5, false)
            .is_some_and(|v| !v.accepted && !v.in_use && v.error.is_some()));
        assert!(l.poll(50.0, None, &mut rng).is_none(), "min_interval_s");
        let next = l.poll(100.0, None, &mut rng).expect("due again");
        assert_eq!(next.id, job.id + 1);
        assert!(
            l.judge(job.id, Err("late".into()), 0.5, false).is_none(),
            "stale"
        );
        assert_eq!(l.status().trainings, 2);
    }

    #[test]
    fn a_better_network_replaces_the_current_one_and_a_poor_one_is_refused() {
        let p = small();
        let mut l = Learner::new(p.clone());
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(2);
        let keep_all = |l: &mut Learner, rng: &mut rand_pcg::Pcg64Mcg, shuffle: bool| {
            for _ in 0..600 {
                let a = rng.random_range(0.0..TAU);
                let mut s = plain(a);
                if shuffle {
                    // Labels unrelated to the features: nothing to learn.
                    s.angle = rng.random_range(0.0..TAU);
                }
                l.keep(s);
            }
        };
        keep_all(&mut l, &mut rng, false);
        let job = l.poll(0.0, None, &mut rng).unwrap();
        let good = run_job(&job, &AtomicBool::new(false), &mut |_| {}).unwrap();
        assert_eq!(good.current, None);
        let v = l
            .judge(job.id, Ok((good.candidate, None)), 0.5, false)
            .unwrap();
        assert!(v.accepted && v.in_use, "{v:?}");
        assert!(v.candidate.unwrap() > 0.9, "{v:?}");

        // The same windows again: the next network is no better by the margin, and the one in
        // use stays.
        keep_all(&mut l, &mut rng, false);
        let job = l.poll(1000.0, Some(&good.net.0), &mut rng).unwrap();
        let again = run_job(&job, &AtomicBool::new(false), &mut |_| {}).unwrap();
        let current = again.current.expect("the network in use is scored too");
        assert!(current > 0.9, "{current}");
        let v = l
            .judge(job.id, Ok((again.candidate, Some(current))), 0.5, true)
            .unwrap();
        assert_eq!(v.accepted, again.candidate >= current + p.margin, "{v:?}");
        assert!(v.in_use, "{v:?}");

        // Labels that carry nothing: the new network scores near 30°/360° and is refused,
        // and the good one — judged on the same nonsense — drops below the floor too.
        keep_all(&mut l, &mut rng, true);
        let job = l.poll(2000.0, Some(&good.net.0), &mut rng).unwrap();
        let poor = run_job(&job, &AtomicBool::new(false), &mut |_| {}).unwrap();
        let v = l
            .judge(job.id, Ok((poor.candidate, poor.current)), 0.5, true)
            .unwrap();
        assert!(v.candidate.unwrap() < 0.3, "{v:?}");
        assert!(v.current.unwrap() < 0.3, "{v:?}");
        assert!(!v.accepted && !v.in_use, "{v:?}");
        assert!(l.status().accepted >= 1);
    }

    #[test]
    fn a_cancelled_training_stops() {
        let mut l = Learner::new(small());
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(3);
        for _ in 0..600 {
            l.keep(plain(rng.random_range(0.0..TAU)));
        }
        let job = l.poll(0.0, None, &mut rng).unwrap();
        let cancel = AtomicBool::new(false);
        let mut epochs = 0;
        let r = run_job(&job, &cancel, &mut |_| {
            epochs += 1;
            cancel.store(true, Ordering::Relaxed);
        });
        assert!(matches!(r, Err(TrainError::Cancelled)), "{r:?}");
        assert_eq!(epochs, 1);
    }
}
