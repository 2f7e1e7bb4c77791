//! The `edge-node run` daemon: a thin shell around [`NodeCore`](crate::node::NodeCore).
//!
//! A radio source thread (serial, replay or sim) sends readings over a channel; the async loop
//! feeds them to the core, puts its publications on zenoh, publishes `NodeStatus` every few
//! seconds, answers status queries, holds a liveliness token per device, and on shutdown stops
//! the source, flushes the recording, undeclares everything and closes the session.

pub mod process;
pub mod recorder;
pub mod sources;

use std::collections::{BTreeMap, BTreeSet};
use std::future::Future;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cirrus_protocol::capture::{self as cap, Record};
use cirrus_protocol::keyspace::Key;
use cirrus_protocol::mesh::{self, NodeStatus};
use cirrus_protocol::DeviceId;
use tracing::{info, warn};
use zenoh::bytes::Encoding;

use crate::cir_filter::Radio;
use crate::config::{Config, Role, Source, Zenoh};
use crate::node::{NodeCore, NodeSettings};
use crate::sim::{Scene, SimRadio};
use recorder::Recorder;
use sources::{Devices, LinkCounters, Reading};

/// Why the daemon could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DaemonError {
    /// The zenoh session could not be configured or opened.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The source could not be set up (scene, capture header).
    #[error("{0}")]
    Source(String),
    /// Filter parameters do not suit the radio.
    #[error("filter parameters: {0}")]
    Params(#[from] crate::cir_filter::ParamsError),
}

fn zerr(e: impl std::fmt::Display) -> DaemonError {
    DaemonError::Zenoh(e.to_string())
}

/// The zenoh configuration for the `[zenoh]` settings `z`.
pub fn zenoh_config(z: &Zenoh) -> Result<zenoh::Config, DaemonError> {
    let mut c = zenoh::Config::default();
    let json = |v: &dyn erased::Json| v.json();
    c.insert_json5("mode", &json(&z.mode)).map_err(zerr)?;
    c.insert_json5("listen/endpoints", &json(&z.listen))
        .map_err(zerr)?;
    c.insert_json5("connect/endpoints", &json(&z.connect))
        .map_err(zerr)?;
    c.insert_json5(
        "scouting/multicast/enabled",
        if z.multicast_scouting {
            "true"
        } else {
            "false"
        },
    )
    .map_err(zerr)?;
    if let Some(tls) = &z.tls {
        let p = |p: &std::path::Path| json(&p.display().to_string());
        c.insert_json5("transport/link/tls/root_ca_certificate", &p(&tls.root_ca))
            .map_err(zerr)?;
        c.insert_json5("transport/link/tls/listen_certificate", &p(&tls.cert))
            .map_err(zerr)?;
        c.insert_json5("transport/link/tls/listen_private_key", &p(&tls.key))
            .map_err(zerr)?;
        c.insert_json5("transport/link/tls/connect_certificate", &p(&tls.cert))
            .map_err(zerr)?;
        c.insert_json5("transport/link/tls/connect_private_key", &p(&tls.key))
            .map_err(zerr)?;
        c.insert_json5("transport/link/tls/enable_mtls", "true")
            .map_err(zerr)?;
    }
    Ok(c)
}

/// JSON text of config values, for `insert_json5`.
mod erased {
    pub(super) trait Json {
        fn json(&self) -> String;
    }
    impl<T: serde::Serialize> Json for T {
        fn json(&self) -> String {
            serde_json::to_string(self).unwrap_or_default()
        }
    }
}

/// Run the node until `shutdown` resolves.
pub async fn run(config: Config, shutdown: impl Future<Output = ()>) -> Result<(), DaemonError> {
    let started = Instant::now();
    let start_unix = sources::unix_now();
    let radio = Radio::dw1000(config.preamble_symbols);
    // Which devices this process speaks for, and which of them are tags.
    // A sim source's scene is read once, here: it also says which radios are tags.
    let mut scene = match &config.source {
        Source::Sim { scene, .. } => Some(load_scene(scene)?),
        _ => None,
    };
    let configured_tag = if config.role == Role::Tag {
        BTreeSet::from([config.device])
    } else {
        BTreeSet::new()
    };
    let this = BTreeSet::from([config.device]);
    // Which devices this process speaks for, and which of them are tags.
    let (devices, tags, source_devices): (BTreeSet<DeviceId>, BTreeSet<DeviceId>, Devices) =
        match (&config.source, &scene) {
            (
                Source::Sim {
                    all_devices: true, ..
                },
                Some(s),
            ) => (
                s.radio_ids().into_iter().map(DeviceId).collect(),
                s.tags.iter().map(|t| DeviceId(t.id)).collect(),
                Devices::All,
            ),
            (Source::Sim { .. }, Some(s)) => {
                let tags = s
                    .tags
                    .iter()
                    .map(|t| DeviceId(t.id))
                    .filter(|d| this.contains(d))
                    .collect();
                (this, tags, Devices::One(config.device))
            }
            (
                Source::Replay {
                    capture,
                    all_devices: true,
                    ..
                },
                _,
            ) => {
                let ids = capture_header(capture)?
                    .devices
                    .iter()
                    .map(|d| d.id)
                    .collect();
                (ids, configured_tag, Devices::All)
            }
            _ => (this, configured_tag, Devices::One(config.device)),
        };
    let mut core = NodeCore::new(NodeSettings {
        site: config.site.clone(),
        tags,
        radio,
        params: config.filter.clone(),
        #[allow(clippy::cast_possible_truncation)]
        range_std_m: config.range_std_m as f32,
    })?;

    let session = zenoh::open(zenoh_config(&config.zenoh)?)
        .await
        .map_err(zerr)?;
    info!(site = %config.site, device = %config.device, mode = %config.zenoh.mode, "zenoh session open");
    // Status queries are answered by the main loop, so the answer is always current.
    let (query_tx, mut queries) =
        tokio::sync::mpsc::unbounded_channel::<(DeviceId, zenoh::query::Query)>();
    let mut tokens = Vec::new();
    let mut queryables = Vec::new();
    for &d in &devices {
        let alive = Key::Alive {
            site: config.site.clone(),
            device: d,
        }
        .to_string();
        tokens.push(
            session
                .liveliness()
                .declare_token(alive)
                .await
                .map_err(zerr)?,
        );
        let key = Key::Status {
            site: config.site.clone(),
            device: d,
        }
        .to_string();
        let query_tx = query_tx.clone();
        let q = session
            .declare_queryable(key)
            .callback(move |query| {
                let _ = query_tx.send((d, query));
            })
            .await
            .map_err(zerr)?;
        queryables.push(q);
    }

    // The source thread.
    let (tx, mut rx) = tokio::sync::mpsc::channel::<Reading>(8192);
    let stop = Arc::new(AtomicBool::new(false));
    let link = Arc::new(LinkCounters::default());
    let source = {
        let (stop, link) = (stop.clone(), link.clone());
        match config.source.clone() {
            Source::Serial { port, baud } => {
                std::thread::spawn(move || sources::serial(port, baud, tx, stop, link))
            }
            Source::Replay {
                capture,
                speed,
                looping,
                ..
            } => std::thread::spawn(move || {
                sources::replay(
                    capture,
                    speed,
                    looping,
                    source_devices,
                    start_unix,
                    tx,
                    stop,
                )
            }),
            Source::Sim {
                scene: path,
                start,
                all_devices,
            } => {
                let scene = scene.take().ok_or_else(|| {
                    DaemonError::Source(format!("{}: not loaded", path.display()))
                })?;
                let who = if all_devices {
                    None
                } else {
                    Some(config.device)
                };
                let radio =
                    SimRadio::new(scene, who).map_err(|e| DaemonError::Source(e.to_string()))?;
                let start = start.unwrap_or(start_unix);
                std::thread::spawn(move || sources::sim(radio, start, tx, stop))
            }
        }
    };
    let mut recorder = config.record.as_ref().map(|r| {
        Recorder::new(
            r.path.clone(),
            r.max_bytes,
            r.keep,
            config.site.clone(),
            config.preamble_symbols,
            config.device,
        )
    });

    let mut tick = tokio::time::interval(Duration::from_secs_f64(config.status_interval_s));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_cirs: BTreeMap<DeviceId, (u64, Instant)> = BTreeMap::new();
    let mut out = Vec::new();
    let mut source_open = true;
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            reading = rx.recv(), if source_open => {
                let Some(reading) = reading else { source_open = false; continue };
                out.clear();
                feed(&mut core, &mut recorder, reading, &mut out, &mut source_open);
                for p in out.drain(..) {
                    if let Err(e) = session.put(p.key.to_string(), p.payload).encoding(Encoding::ZENOH_BYTES).await {
                        warn!(error = %e, "publish failed");
                    }
                }
            }
            Some((d, query)) = queries.recv() => {
                let st = status(&core, d, &config, started, &link, &session, &mut last_cirs, false).await;
                if let Ok(json) = mesh::to_json(&st) {
                    let key = Key::Status { site: config.site.clone(), device: d }.to_string();
                    if let Err(e) = query.reply(key, json).encoding(Encoding::APPLICATION_JSON).await {
                        warn!(error = %e, "status reply failed");
                    }
                }
            }
            _ = tick.tick() => {
                for &d in &devices {
                    let st = status(&core, d, &config, started, &link, &session, &mut last_cirs, true).await;
                    let Ok(json) = mesh::to_json(&st) else { continue };
                    let key = Key::Status { site: config.site.clone(), device: d }.to_string();
                    if let Err(e) = session.put(key, json).encoding(Encoding::APPLICATION_JSON).await {
                        warn!(error = %e, "status publish failed");
                    }
                }
                if let Some(r) = recorder.as_mut() {
                    if let Err(e) = r.flush() {
                        warn!(error = %e, "recording flush failed");
                    }
                }
            }
        }
    }

    info!("shutting down");
    stop.store(true, Ordering::Relaxed);
    // Unblock a source waiting on a full channel, then let it finish (it checks `stop` at least
    // every 100 ms).
    drop(rx);
    let _ = tokio::task::spawn_blocking(move || source.join()).await;
    if let Some(r) = recorder.as_mut() {
        if let Err(e) = r.flush() {
            warn!(path = %r.path().display(), error = %e, "recording flush failed");
        }
    }
    for q in queryables {
        let _ = q.undeclare().await;
    }
    for t in tokens {
        let _ = t.undeclare().await;
    }
    session.close().await.map_err(zerr)?;
    Ok(())
}

/// The status of device `d` now. `advance` starts a new interval for the CIR rate (the
/// periodic report does; a query does not).
#[allow(clippy::too_many_arguments)]
async fn status(
    core: &NodeCore,
    d: DeviceId,
    config: &Config,
    started: Instant,
    link: &LinkCounters,
    session: &zenoh::Session,
    last_cirs: &mut BTreeMap<DeviceId, (u64, Instant)>,
    advance: bool,
) -> NodeStatus {
    let mut st = core.status(d);
    st.uptime_s = started.elapsed().as_secs_f64();
    let now = Instant::now();
    let (n0, t0) = last_cirs.get(&d).copied().unwrap_or((0, started));
    let dt = now.duration_since(t0).as_secs_f64();
    st.cir_rate_hz = if dt > 0.0 {
        st.cirs.saturating_sub(n0) as f64 / dt
    } else {
        0.0
    };
    if advance {
        last_cirs.insert(d, (st.cirs, now));
    }
    st.link = mesh::LinkCounts {
        frames: link.frames.load(Ordering::Relaxed),
        errors: link.errors.load(Ordering::Relaxed),
        reconnects: link.reconnects.load(Ordering::Relaxed),
    };
    let peers = session.info().peers_zid().await.count();
    let routers = session.info().routers_zid().await.count();
    st.zenoh = mesh::ZenohState {
        mode: config.zenoh.mode.clone(),
        peers: u32::try_from(peers).unwrap_or(u32::MAX),
        routers: u32::try_from(routers).unwrap_or(u32::MAX),
    };
    st
}

fn feed(
    core: &mut NodeCore,
    recorder: &mut Option<Recorder>,
    reading: Reading,
    out: &mut Vec<crate::node::Publication>,
    source_open: &mut bool,
) {
    let record = match reading {
        Reading::Finished => {
            *source_open = false;
            return;
        }
        Reading::Link { t, msg } => core.update_link(t, *msg, out),
        Reading::Record(r) => {
            core.update_record(&r, None, out);
            Some(r)
        }
    };
    if let (Some(r), Some(rec)) = (recorder.as_mut(), record) {
        record_or_warn(r, &rec);
    }
}

fn record_or_warn(r: &mut Recorder, rec: &Record) {
    if let Err(e) = r.record(rec) {
        warn!(path = %r.path().display(), error = %e, "recording failed");
    }
}

fn load_scene(path: &std::path::Path) -> Result<Scene, DaemonError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| DaemonError::Source(format!("{}: {e}", path.display())))?;
    Scene::from_toml_str(&text).map_err(|e| DaemonError::Source(format!("{}: {e}", path.display())))
}

fn capture_header(path: &std::path::Path) -> Result<cap::Header, DaemonError> {
    use std::io::BufRead;
    let f = std::fs::File::open(path)
        .map_err(|e| DaemonError::Source(format!("{}: {e}", path.display())))?;
    let mut first = String::new();
    std::io::BufReader::new(f)
        .read_line(&mut first)
        .map_err(|e| DaemonError::Source(format!("{}: {e}", path.display())))?;
    let mut reader = cap::CaptureReader::new();
    reader
        .read_line(first.trim_end())
        .map_err(|e| DaemonError::Source(format!("{}: {e}", path.display())))?;
    reader
        .header()
        .cloned()
        .ok_or_else(|| DaemonError::Source(format!("{}: no header", path.display())))
}
