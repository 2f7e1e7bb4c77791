//! The `fusion-service run` daemon: a thin zenoh shell around the fusion [`Core`].
//!
//! zenoh callbacks only hand over what arrives — node samples, liveliness changes, state
//! queries — to one loop that owns the core. The loop decodes samples ([`crate::wire::decode`])
//! into the core, moves the core's clock on while the mesh is silent, puts the core's outputs
//! on their keys and answers `state/…` queries from the core's current state. On shutdown it
//! undeclares everything and closes the session.
//!
//! The core's clock is message time. Every [`TICK`] the loop feeds [`Input::Tick`] with the
//! latest message time plus the wall time since that message arrived, so tracks fade and
//! presence holds expire when no measurements come.
//!
//! Learning on the go (`[tags.learn]`): when the core hands out a training
//! ([`Output::AoaTraining`]), a worker thread trains it and the loop feeds the network back;
//! an accepted network is saved to `[tags.learn] out` (written beside it, then renamed). On
//! shutdown a running training stops at its next epoch.

use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cirrus_protocol::keyspace::{selector, Key};
use cirrus_protocol::mesh::{self, MeshError};
use cirrus_protocol::Name;
use rand::SeedableRng;
use rand_pcg::Pcg64Mcg;
use tokio::sync::mpsc;
use tracing::{debug, info, warn};
use zenoh::bytes::Encoding;
use zenoh::key_expr::KeyExpr;
use zenoh::query::Query;
use zenoh::sample::{Sample, SampleKind};

use crate::aoa::learn::{run_job, Job, Outcome};
use crate::aoa::model::{metadata_path, AoaNet};
use crate::config::Config;
use crate::core::{Core, Input, Output, STATE_PARTS};

/// How often the core's clock is moved on without measurements.
pub const TICK: Duration = Duration::from_millis(100);

/// Node samples waiting for the loop; beyond this they are dropped and counted (a zenoh
/// callback must not block: a full channel would stall the whole session).
const SAMPLE_QUEUE: usize = 8192;
/// Node samples larger than this are dropped unread (and counted): the largest message, a
/// CIR window or a status, is well under a kilobyte.
pub const MAX_SAMPLE_BYTES: usize = 64 * 1024;
/// Samples of one device waiting in the queue at most: a node that floods fills its own share
/// (and loses the rest, counted as overflow), never the others'.
pub const PER_DEVICE_QUEUE: u32 = 1024;

/// The queue share a node sample's key belongs to: its device, or one share for keys without
/// a device id.
fn share(key: &str) -> usize {
    key.split('/')
        .nth(3)
        .and_then(|d| d.parse::<u16>().ok())
        .map_or(usize::from(u16::MAX) + 1, usize::from)
}

/// At most one log line per this interval for each kind of bad or dropped sample.
const LOG_EVERY: Duration = Duration::from_secs(10);

/// Why the daemon could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DaemonError {
    /// The zenoh configuration could not be built.
    #[error(transparent)]
    Config(#[from] cirrus_edge::daemon::DaemonError),
    /// The zenoh session could not be opened or a declaration failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The state directory could not be made.
    #[error("state_dir {dir}: {error}")]
    State {
        /// The configured directory.
        dir: std::path::PathBuf,
        /// What happened.
        error: std::io::Error,
    },
    /// The web map's address could not be bound.
    #[error("web map on {addr}: {error}")]
    Web {
        /// The configured address.
        addr: std::net::SocketAddr,
        /// What happened.
        error: std::io::Error,
    },
}

fn zerr(e: impl std::fmt::Display) -> DaemonError {
    DaemonError::Zenoh(e.to_string())
}

/// Run the service until `shutdown` resolves.
pub async fn run(config: Config, shutdown: impl Future<Output = ()>) -> Result<(), DaemonError> {
    let zenoh_config = cirrus_edge::daemon::zenoh_config(&config.zenoh)?;
    let site = config.core.site.clone();
    let mut shell = Shell::new(&config);
    let map_file = match &config.state_dir {
        None => None,
        Some(dir) => {
            std::fs::create_dir_all(dir).map_err(|error| DaemonError::State {
                dir: dir.clone(),
                error,
            })?;
            let file = dir.join(format!("map-{site}.json"));
            restore_map(&mut shell, &file);
            Some(file)
        }
    };
    let session = zenoh::open(zenoh_config).await.map_err(zerr)?;
    info!(site = %site, mode = %config.zenoh.mode, "zenoh session open");

    let dropped = shell.overflow.clone();
    let (sample_tx, mut samples) = mpsc::channel::<(Sample, Instant, usize)>(SAMPLE_QUEUE);
    // Samples queued per device (and one share for keys without a device).
    let queued: Arc<Vec<AtomicU32>> = Arc::new(
        (0..=usize::from(u16::MAX) + 1)
            .map(|_| AtomicU32::new(0))
            .collect(),
    );
    let subscriber = {
        let dropped = dropped.clone();
        let oversize = shell.oversize.clone();
        let queued = queued.clone();
        session
            .declare_subscriber(selector::nodes(&site))
            .callback(move |s| {
                if s.payload().len() > MAX_SAMPLE_BYTES {
                    oversize.fetch_add(1, Ordering::Relaxed);
                    return;
                }
                let i = share(s.key_expr().as_str());
                if queued[i].fetch_add(1, Ordering::Relaxed) >= PER_DEVICE_QUEUE {
                    queued[i].fetch_sub(1, Ordering::Relaxed);
                    dropped.fetch_add(1, Ordering::Relaxed);
                    return;
                }
                if let Err(mpsc::error::TrySendError::Full(_)) =
                    sample_tx.try_send((s, Instant::now(), i))
                {
                    queued[i].fetch_sub(1, Ordering::Relaxed);
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
            })
            .await
            .map_err(zerr)?
    };
    // Liveliness changes and queries are rare: unbounded, so none is lost.
    let (alive_tx, mut alive) = mpsc::unbounded_channel::<Sample>();
    let liveliness = session
        .liveliness()
        .declare_subscriber(selector::alive(&site))
        .history(true)
        .callback(move |s| {
            let _ = alive_tx.send(s);
        })
        .await
        .map_err(zerr)?;
    // Queries are answered by this loop, which owns the core, so answers are always current.
    // Declared last: a client that can query can also publish to the subscriber above.
    let (query_tx, mut queries) = mpsc::unbounded_channel::<Query>();
    let queryable = session
        .declare_queryable(selector::state(&site))
        .callback(move |q| {
            let _ = query_tx.send(q);
        })
        .await
        .map_err(zerr)?;

    // MQTT, when configured: it connects in the background and keeps retrying.
    let mut mqtt = config.mqtt.as_ref().map(|m| {
        crate::mqtt::Mqtt::start(
            m,
            &site,
            config.core.zones.iter().map(|z| z.name.clone()).collect(),
            config.core.tags.ids.clone(),
        )
    });
    // The web map, when configured: frames of the core's state every tick.
    let (frame_tx, frame_rx) = tokio::sync::watch::channel(shell.frame());
    let (detail_tx, detail_rx) = tokio::sync::watch::channel(String::new());
    let detail_viewers = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let (web_stop, web_stop_rx) = tokio::sync::oneshot::channel::<()>();
    let web = match config.web {
        None => None,
        Some(addr) => {
            let listener = tokio::net::TcpListener::bind(addr)
                .await
                .map_err(|error| DaemonError::Web { addr, error })?;
            info!(address = %addr, "web map at http://{addr}/");
            let frames = crate::web::Frames {
                state: frame_rx,
                detail: detail_rx,
                detail_viewers: detail_viewers.clone(),
            };
            Some(tokio::spawn(crate::web::serve(listener, frames, async {
                let _ = web_stop_rx.await;
            })))
        }
    };

    // Trainings run beside the loop; their networks come back here.
    let (trained_tx, mut trained) = mpsc::unbounded_channel::<Trained>();
    let cancel = Arc::new(AtomicBool::new(false));
    let learning = Learning {
        trained: trained_tx,
        cancel: cancel.clone(),
        out: config.learn_out.clone(),
    };

    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut dropped_log = Throttle::new(LOG_EVERY);
    let mut dropped_seen = 0;
    let mut flat_warned = false;
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            Some((s, at, i)) = samples.recv() => {
                queued[i].fetch_sub(1, Ordering::Relaxed);
                shell.sample(s.key_expr().as_str(), &s.payload().to_bytes(), at);
            }
            Some(s) = alive.recv() => shell.alive(s.key_expr().as_str(), s.kind() == SampleKind::Put),
            Some((job, outcome)) = trained.recv() => {
                shell.core.update(Input::AoaTrained { job, outcome }, &mut shell.out);
            }
            Some(query) = queries.recv() => {
                for (key, json) in shell.state(query.key_expr()) {
                    if let Err(e) = query.reply(key, json).encoding(Encoding::APPLICATION_JSON).await {
                        warn!(error = %e, "state reply failed");
                    }
                }
            }
            _ = tick.tick() => {
                shell.tick(Instant::now());
                if web.is_some() {
                    frame_tx.send_replace(shell.frame());
                    if detail_viewers.load(Ordering::Relaxed) > 0 {
                        detail_tx.send_replace(shell.detail_frame());
                    }
                }
                let n = dropped.load(Ordering::Relaxed);
                if n > dropped_seen && dropped_log.ready(Instant::now()) {
                    warn!(dropped = n, "node samples dropped: the fusion core falls behind");
                    dropped_seen = n;
                }
            }
        }
        learning.handle(&mut shell.out);
        if let Some(file) = &map_file {
            save_map(&shell, file);
        }
        warn_flat_anchors(&shell, &mut flat_warned);
        publish(&session, &site, &mut shell.out, &mut mqtt).await;
    }
    cancel.store(true, Ordering::Relaxed);

    let c = shell.core.counts();
    info!(
        ranges = c.ranges,
        target_paths = c.target_paths,
        undecodable = shell.undecodable,
        dropped = dropped.load(Ordering::Relaxed),
        "shutting down"
    );
    if let Some(m) = mqtt.take() {
        if m.dropped > 0 {
            warn!(
                dropped = m.dropped,
                "MQTT messages dropped while the broker was away"
            );
        }
        m.stop().await;
    }
    // Dropping the frames ends the browsers' event streams, so the server can stop.
    drop(frame_tx);
    drop(detail_tx);
    let _ = web_stop.send(());
    if let Some(w) = web {
        let _ = w.await;
    }
    let _ = queryable.undeclare().await;
    let _ = liveliness.undeclare().await;
    let _ = subscriber.undeclare().await;
    session.close().await.map_err(zerr)?;
    Ok(())
}

/// Take the map of the last run from `file`, if there is one the core can use.
fn restore_map(shell: &mut Shell, file: &std::path::Path) {
    let text = match std::fs::read_to_string(file) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return,
        Err(e) => {
            warn!(file = %file.display(), error = %e, "map file not read");
            return;
        }
    };
    match crate::persist::from_json(&shell.core.params().site, &text) {
        Ok((s, t)) => {
            info!(file = %file.display(), devices = s.positions.len(), "map of the last run restored");
            shell.core.restore_map(s, t, &mut shell.out);
        }
        Err(e) => warn!(file = %file.display(), error = %e, "map file not used"),
    }
}

/// Once, when a map puts the anchors within `MIN_ANCHOR_HEIGHT_SPREAD_M` of one height while
/// `[tags] estimate_height` is on.
fn warn_flat_anchors(shell: &Shell, warned: &mut bool) {
    if *warned {
        return;
    }
    for o in &shell.out {
        if let Output::Devices(d) = o {
            if let Some((lo, hi)) = shell.core.flat_anchors(d) {
                warn!(
                    lowest_m = lo,
                    highest_m = hi,
                    "tags.estimate_height: the anchors' antennas lie within {:.2} m of one height; the ranges barely tell a tag's height near them, nor above from below",
                    hi - lo
                );
                *warned = true;
                return;
            }
        }
    }
}

/// When the map changed, write it to `file` (beside it, then renamed: a crash leaves the old
/// file or the new one, never half of one).
fn save_map(shell: &Shell, file: &std::path::Path) {
    let Some(t) = shell.out.iter().find_map(|o| match o {
        Output::Devices(d) => Some(d.t),
        _ => None,
    }) else {
        return;
    };
    let Some(s) = shell.core.solution() else {
        return;
    };
    let text = crate::persist::to_json(&shell.core.params().site, t, s);
    let partial = file.with_extension("partial.json");
    let result = std::fs::write(&partial, text).and_then(|()| std::fs::rename(&partial, file));
    if let Err(e) = result {
        warn!(file = %file.display(), error = %e, "map not saved");
    }
}

/// Put the core's outputs on zenoh, and on MQTT when configured (emptying `outputs`).
async fn publish(
    session: &zenoh::Session,
    site: &Name,
    outputs: &mut Vec<Output>,
    mqtt: &mut Option<crate::mqtt::Mqtt>,
) {
    for o in outputs.drain(..) {
        let result = match action(site, &o) {
            Ok(Action::Put(key, json)) => {
                if let Some(m) = mqtt.as_mut() {
                    // Presence and the map are state: retained. Tracks, trails and tag poses
                    // are streams.
                    let retain = !matches!(
                        o,
                        Output::Track { .. } | Output::Trail { .. } | Output::TagPose(_)
                    );
                    m.publish(&key.to_string(), json.clone(), retain);
                }
                session
                    .put(key.to_string(), json)
                    .encoding(Encoding::APPLICATION_JSON)
                    .await
                    .map_err(|e| e.to_string())
            }
            Ok(Action::Delete(key)) => session
                .delete(key.to_string())
                .await
                .map_err(|e| e.to_string()),
            Ok(Action::None) => Ok(()),
            // The core's messages are finite by construction; say so if one is not.
            Err(e) => Err(e.to_string()),
        };
        if let Err(e) = result {
            warn!(error = %e, "publish failed");
        }
    }
}

/// What one core output does on zenoh.
#[derive(Debug, PartialEq)]
enum Action {
    /// Put this JSON on the key.
    Put(Key, Vec<u8>),
    /// Delete the key (a track or its trail ended).
    Delete(Key),
    /// Nothing to publish (the shell handles it: learning).
    None,
}

fn action(site: &Name, o: &Output) -> Result<Action, MeshError> {
    let site = site.clone();
    Ok(match o {
        Output::Devices(d) => Action::Put(Key::DeviceMap { site }, mesh::to_json(d)?),
        Output::Track { track, .. } => {
            Action::Put(Key::Track { site, id: track.id }, mesh::to_json(track)?)
        }
        Output::TrackEnded { id, .. } => Action::Delete(Key::Track { site, id: *id }),
        Output::Trail { track, .. } => {
            Action::Put(Key::Trail { site, id: track.id }, mesh::to_json(track)?)
        }
        Output::TrailEnded { id, .. } => Action::Delete(Key::Trail { site, id: *id }),
        Output::TagPose(p) => Action::Put(Key::TagPose { site, tag: p.tag }, mesh::to_json(p)?),
        Output::Presence(p) => Action::Put(
            Key::Presence {
                site,
                zone: p.zone.clone(),
            },
            mesh::to_json(p)?,
        ),
        Output::AoaTraining(_) | Output::AoaModel { .. } => Action::None,
    })
}

/// A training's job id and what it made, or why it made nothing.
type Trained = (u64, Result<Outcome, String>);

/// The shell's side of learning on the go.
struct Learning {
    trained: mpsc::UnboundedSender<Trained>,
    cancel: Arc<AtomicBool>,
    out: Option<std::path::PathBuf>,
}

impl Learning {
    /// Start the trainings and save the accepted networks among `outputs` (which keeps the
    /// rest).
    fn handle(&self, outputs: &mut Vec<Output>) {
        if !outputs
            .iter()
            .any(|o| matches!(o, Output::AoaTraining(_) | Output::AoaModel { .. }))
        {
            return;
        }
        for o in std::mem::take(outputs) {
            match o {
                Output::AoaTraining(job) => self.start(job),
                Output::AoaModel {
                    verdict: v,
                    accepted,
                } => {
                    let pct = |s: Option<f64>| s.map(|s| format!("{:.1} %", 100.0 * s));
                    if let Some(e) = &v.error {
                        warn!(job = v.job, error = %e, "AOA training failed");
                    } else if v.accepted {
                        info!(job = v.job, new = ?pct(v.candidate), old = ?pct(v.current),
                              "AOA model replaced: the new network scores better on recent windows");
                    } else {
                        info!(job = v.job, new = ?pct(v.candidate), old = ?pct(v.current), in_use = v.in_use,
                              "AOA model kept: the new network does not score better on recent windows");
                    }
                    if v.current.is_some() && !v.in_use {
                        warn!(score = ?pct(v.current), "the AOA model scores below tags.min_accuracy on recent windows: not used");
                    }
                    if let (Some(net), Some(path)) = (accepted, &self.out) {
                        match save(&net.0, path) {
                            Ok(()) => info!(path = %path.display(), "AOA model saved"),
                            Err(e) => {
                                warn!(path = %path.display(), error = %e, "AOA model not saved")
                            }
                        }
                    }
                }
                other => outputs.push(other),
            }
        }
    }

    /// Train `job` on a worker thread (not tokio's blocking pool: the runtime would wait for
    /// it at shutdown).
    fn start(&self, job: Arc<Job>) {
        info!(
            job = job.id,
            samples = job.train.len(),
            held_out = job.holdout.len(),
            "training an AOA network on the windows labelled by the range + odometry filter"
        );
        let (tx, cancel) = (self.trained.clone(), self.cancel.clone());
        let spawned = std::thread::Builder::new()
            .name("aoa-training".into())
            .spawn(move || {
                let started = Instant::now();
                let r = run_job(&job, &cancel, &mut |e| {
                    debug!(
                        job = job.id,
                        epoch = e.epoch,
                        validation_loss = e.validation_loss,
                        below_15deg = e.validation_below_15deg,
                        "AOA training"
                    );
                });
                debug!(
                    job = job.id,
                    seconds = started.elapsed().as_secs_f64(),
                    "AOA training ended"
                );
                let _ = tx.send((job.id, r.map_err(|e| e.to_string())));
            });
        if let Err(e) = spawned {
            warn!(error = %e, "AOA training thread not started");
        }
    }
}

/// Write `net` to `path` and its metadata beside it: both to temporary names first, then
/// renamed over the old ones (metadata first), so a reader never sees a half-written file.
fn save(net: &AoaNet, path: &std::path::Path) -> Result<(), String> {
    let name = path
        .file_stem()
        .and_then(|s| s.to_str())
        .ok_or("the path has no file name")?;
    let tmp = path.with_file_name(format!("{name}.partial.safetensors"));
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    net.save(&tmp).map_err(|e| e.to_string())?;
    std::fs::rename(metadata_path(&tmp), metadata_path(path)).map_err(|e| e.to_string())?;
    std::fs::rename(&tmp, path).map_err(|e| e.to_string())
}

/// The loop's state: the core and what the shell keeps around it.
struct Shell {
    core: Core<Pcg64Mcg>,
    /// `cirrus/<site>/state/<part>` for each part the core answers.
    parts: Vec<(&'static str, KeyExpr<'static>)>,
    /// The latest message time and when its message arrived.
    anchor: Option<(f64, Instant)>,
    /// Samples that were not a Cirrus key or did not decode as their key's message.
    undecodable: u64,
    undecodable_log: Throttle,
    /// Samples dropped because the loop fell behind (the queue was full).
    overflow: Arc<AtomicU64>,
    /// Samples dropped unread for their size (over `MAX_SAMPLE_BYTES`).
    oversize: Arc<AtomicU64>,
    /// What the core produced and the loop has not yet published.
    out: Vec<Output>,
}

impl Shell {
    fn new(config: &Config) -> Self {
        let site = &config.core.site;
        let parts = STATE_PARTS
            .iter()
            .filter_map(|&part| {
                let key = Key::State {
                    site: site.clone(),
                    path: vec![Name::new(part).ok()?],
                };
                Some((part, KeyExpr::try_from(key.to_string()).ok()?))
            })
            .collect();
        Self {
            core: Core::with_aoa(
                config.core.clone(),
                Pcg64Mcg::seed_from_u64(config.seed),
                config.aoa.as_ref().map(|m| m.net.clone()),
            ),
            parts,
            anchor: None,
            undecodable: 0,
            undecodable_log: Throttle::new(LOG_EVERY),
            overflow: Arc::new(AtomicU64::new(0)),
            oversize: Arc::new(AtomicU64::new(0)),
            out: Vec::new(),
        }
    }

    /// A sample of `cirrus/<site>/node/**` that arrived at `at`.
    fn sample(&mut self, key: &str, payload: &[u8], at: Instant) {
        let parsed = match key.parse::<Key>() {
            Ok(k) => k,
            Err(e) => return self.undecodable(key, &e),
        };
        match crate::wire::decode(&parsed, payload) {
            Ok(Some(input)) => {
                let t = match &input {
                    Input::TargetPath(tp) => Some(tp.t),
                    Input::Range(r) => Some(r.t),
                    _ => None,
                };
                let off_clock = |c: crate::core::CoreCounts| c.ahead + c.behind;
                let before = off_clock(self.core.counts());
                self.core.update(input, &mut self.out);
                // The site clock follows only the times the core took: a node whose clock
                // jumped must not drag the ticks along.
                let taken = off_clock(self.core.counts()) == before;
                if let Some(t) = t.filter(|t| t.is_finite() && taken) {
                    if self.anchor.is_none_or(|(latest, _)| t > latest) {
                        self.anchor = Some((t, at));
                    }
                }
            }
            Ok(None) => {}
            Err(e) => self.undecodable(key, &e),
        }
    }

    fn undecodable(&mut self, key: &str, error: &dyn std::fmt::Display) {
        self.undecodable += 1;
        if self.undecodable_log.ready(Instant::now()) {
            debug!(key, error = %error, total = self.undecodable, "undecodable sample");
        }
    }

    /// A liveliness token of the site appeared (`alive`) or vanished.
    fn alive(&mut self, key: &str, alive: bool) {
        if let Ok(Key::Alive { device, .. }) = key.parse::<Key>() {
            self.core
                .update(Input::Alive { device, alive }, &mut self.out);
        }
    }

    /// Move the core's clock to the site time at the wall time `now`.
    /// The web map's frame: every state part, as one JSON object.
    fn frame(&self) -> String {
        self.frame_with(None)
    }

    /// The frame with the filters' detail: particle clouds (at most 100 points each) and the
    /// ellipses of the target paths of the last half second.
    fn detail_frame(&self) -> String {
        self.frame_with(Some(self.core.state_detail(100, 0.5)))
    }

    fn frame_with(&self, detail: Option<serde_json::Value>) -> String {
        let mut frame = serde_json::json!({
            "map": self.core.state_map(),
            "tracks": self.core.state_tracks(),
            "zones": self.core.state_zones(),
            "nodes": self.core.state_nodes(),
            "tags": self.core.state_tags(),
        });
        if let Some(d) = detail {
            frame["detail"] = d;
        }
        frame.to_string()
    }

    fn tick(&mut self, now: Instant) {
        if let Some((t, at)) = self.anchor {
            let t = t + now.saturating_duration_since(at).as_secs_f64();
            self.core.update(Input::Tick(t), &mut self.out);
        }
    }

    /// The replies to a state query on `query`: each part whose key it intersects, with the
    /// part's JSON.
    fn state(&self, query: &KeyExpr<'_>) -> Vec<(KeyExpr<'static>, Vec<u8>)> {
        self.parts
            .iter()
            .filter(|(_, key)| query.intersects(key))
            .filter_map(|(part, key)| {
                let mut v = self.core.state(part)?;
                if *part == "nodes" {
                    // What the shell dropped before the core saw it.
                    if let Some(d) = v.get_mut("dropped") {
                        d["undecodable"] = self.undecodable.into();
                        d["overflow"] = self.overflow.load(Ordering::Relaxed).into();
                        d["oversize"] = self.oversize.load(Ordering::Relaxed).into();
                    }
                }
                let json = serde_json::to_vec(&v).ok()?;
                Some((key.clone(), json))
            })
            .collect()
    }
}

/// Lets one event through per period.
#[derive(Debug)]
struct Throttle {
    period: Duration,
    next: Option<Instant>,
}

impl Throttle {
    fn new(period: Duration) -> Self {
        Self { period, next: None }
    }

    /// Whether an event at `now` may be logged.
    fn ready(&mut self, now: Instant) -> bool {
        if self.next.is_some_and(|next| now < next) {
            return false;
        }
        self.next = Some(now + self.period);
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Overrides;
    use cirrus_protocol::mesh::Range;
    use cirrus_protocol::DeviceId;
    use serde_json::Value;

    #[test]
    fn each_device_has_its_queue_share() {
        assert_eq!(share("cirrus/home/node/7/tp/2"), 7);
        assert_eq!(share("cirrus/home/node/65535/status"), 65535);
        let none = usize::from(u16::MAX) + 1;
        for key in [
            "cirrus/home/node/x/tp/2",
            "cirrus/home/node/65536/tp/1",
            "cirrus/home",
        ] {
            assert_eq!(share(key), none, "{key}");
        }
    }

    /// The shell's half of learning on the go: a training runs on its worker thread and its
    /// network comes back on the channel; an accepted network is saved where the next start
    /// loads it in place of `[tags] model`; a damaged saved model stops the start with the key.
    #[test]
    #[allow(clippy::cast_possible_truncation)] // features are f32
    fn trainings_run_beside_the_loop_and_accepted_models_are_saved_and_reloaded() {
        use crate::aoa::learn::{LearnParams, Learner, Verdict};
        use crate::aoa::train::{Sample, TrainParams};
        use rand::RngExt;
        let dir = std::env::temp_dir().join(format!("cirrus-learn-shell-{}", std::process::id()));
        let out = dir.join("state/learnt.safetensors");
        let (tx, mut rx) = mpsc::unbounded_channel();
        let learning = Learning {
            trained: tx,
            cancel: Arc::new(AtomicBool::new(false)),
            out: Some(out.clone()),
        };
        let mut learner = Learner::new(LearnParams {
            min_samples: 200,
            retrain_after: 200,
            train: TrainParams {
                hidden: vec![8],
                bins: 16,
                batch: 50,
                max_epochs: 3,
                ..TrainParams::default()
            },
            ..LearnParams::default()
        });
        let mut rng = Pcg64Mcg::seed_from_u64(1);
        for _ in 0..200 {
            let angle = rng.random_range(0.0..std::f64::consts::TAU);
            let mut features = [0.0f32; crate::aoa::features::N_FEATURES];
            features[0] = angle.cos() as f32;
            features[1] = angle.sin() as f32;
            learner.keep(Sample { features, angle });
        }
        let job = Arc::new(learner.poll(0.0, None, &mut rng).unwrap());
        let ended = Output::TrackEnded { id: 1, t: 0.0 };
        let mut outputs = vec![Output::AoaTraining(job.clone()), ended.clone()];
        learning.handle(&mut outputs);
        assert_eq!(outputs, [ended], "the rest stays for publishing");
        let (id, outcome) = rx.blocking_recv().unwrap();
        assert_eq!(id, job.id);
        let outcome = outcome.unwrap();
        assert!((0.0..=1.0).contains(&outcome.candidate) && outcome.current.is_none());
        let net = outcome.net.0;
        let verdict = Verdict {
            job: id,
            candidate: Some(1.0),
            current: None,
            accepted: true,
            in_use: true,
            error: None,
        };
        learning.handle(&mut vec![Output::AoaModel {
            verdict,
            accepted: Some(crate::core::SharedNet(net.clone())),
        }]);
        assert!(out.exists() && metadata_path(&out).exists());
        assert!(!dir.join("state/learnt.partial.safetensors").exists());

        let toml = "site = \"home\"\n[tags]\nids = [9]\n[tags.learn]\nout = \"state/learnt.safetensors\"\n";
        let file = dir.join("fusion.toml");
        let c = Config::from_toml_str(toml, Some(&file), &Overrides::default()).unwrap();
        let loaded = c.aoa.expect("the saved model is loaded");
        assert_eq!(loaded.path, out);
        assert_eq!(loaded.net.meta, net.meta);
        assert_eq!(c.learn_out.as_deref(), Some(out.as_path()));
        std::fs::write(metadata_path(&out), "{}").unwrap();
        let e = Config::from_toml_str(toml, Some(&file), &Overrides::default()).unwrap_err();
        assert_eq!(e.key, "tags.learn.out", "{e}");
        assert!(e.to_string().contains("remove the file"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    fn shell() -> Shell {
        Shell::new(&Config::from_toml_str("site = \"home\"", None, &Overrides::default()).unwrap())
    }

    fn replies(shell: &Shell, query: &str) -> Vec<String> {
        shell
            .state(&KeyExpr::try_from(query).unwrap())
            .into_iter()
            .map(|(k, json)| {
                let v: Value = serde_json::from_slice(&json).unwrap();
                assert_eq!(v["v"], 1, "{k}");
                k.to_string()
            })
            .collect()
    }

    #[test]
    fn state_queries_get_the_parts_their_key_expression_intersects() {
        let s = shell();
        assert_eq!(
            replies(&s, "cirrus/home/state/**"),
            [
                "cirrus/home/state/map",
                "cirrus/home/state/tracks",
                "cirrus/home/state/zones",
                "cirrus/home/state/nodes",
                "cirrus/home/state/tags"
            ]
        );
        assert_eq!(replies(&s, "cirrus/home/state/*").len(), 5);
        assert_eq!(replies(&s, "cirrus/home/**").len(), 5);
        assert_eq!(
            replies(&s, "cirrus/home/state/nodes"),
            ["cirrus/home/state/nodes"]
        );
        assert!(replies(&s, "cirrus/home/state/nodes/7").is_empty());
        assert!(replies(&s, "cirrus/other/state/**").is_empty());
    }

    #[test]
    fn ticks_run_from_the_latest_message_time_plus_wall_time_since() {
        let mut s = shell();
        let t0 = Instant::now();
        // No message yet: no site time to tick from.
        s.tick(t0 + Duration::from_secs(5));
        assert_eq!(s.core.now(), f64::NEG_INFINITY);
        let range = |t: f64| {
            mesh::encode(&Range {
                t,
                a: DeviceId(1),
                b: DeviceId(2),
                range_m: 3.0,
                std_m: 0.1,
            })
            .unwrap()
        };
        s.sample("cirrus/home/node/1/range/2", &range(1000.0), t0);
        // An older message (another node's clock behind) does not move the anchor.
        s.sample(
            "cirrus/home/node/1/range/2",
            &range(999.0),
            t0 + Duration::from_secs(1),
        );
        s.tick(t0 + Duration::from_millis(2500));
        assert!((s.core.now() - 1002.5).abs() < 1e-9, "{}", s.core.now());
    }

    #[test]
    fn bad_samples_are_counted_not_fatal() {
        let mut s = shell();
        let t = Instant::now();
        s.sample("cirrus/home/node/1/range/2", b"\x01garbage", t);
        s.sample("cirrus/home/node/01/range/2", b"", t);
        s.sample("cirrus/home/node/1/cir/2", b"not a CIR window", t);
        // The service's own outputs are not inputs: not decoded at all.
        s.sample("cirrus/home/tag/9/pose", b"{}", t);
        s.alive("cirrus/home/node/x/alive", true);
        assert_eq!(s.undecodable, 3);
        assert!(s.out.is_empty());
    }

    #[test]
    fn outputs_map_to_their_keys() {
        let site = Name::new("home").unwrap();
        let track = mesh::Track {
            id: 7,
            t: 1.0,
            x: 1.0,
            y: 2.0,
            vx: 0.0,
            vy: 0.0,
            cov: [[0.1, 0.0], [0.0, 0.1]],
            confidence: 0.5,
        };
        let Action::Put(key, json) = action(
            &site,
            &Output::Track {
                track,
                present: true,
            },
        )
        .unwrap() else {
            panic!("a track is put")
        };
        assert_eq!(key.to_string(), "cirrus/home/track/7");
        assert_eq!(mesh::from_json::<mesh::Track>(&json).unwrap(), track);
        assert_eq!(
            action(&site, &Output::TrackEnded { id: 7, t: 2.0 }).unwrap(),
            Action::Delete(Key::Track {
                site: site.clone(),
                id: 7
            })
        );
        let Action::Put(key, json) = action(
            &site,
            &Output::Trail {
                track,
                present: true,
            },
        )
        .unwrap() else {
            panic!("a trail point is put")
        };
        assert_eq!(key.to_string(), "cirrus/home/trail/7");
        assert_eq!(mesh::from_json::<mesh::Track>(&json).unwrap(), track);
        assert_eq!(
            action(&site, &Output::TrailEnded { id: 7, t: 2.0 }).unwrap(),
            Action::Delete(Key::Trail { site, id: 7 })
        );
    }
}
