//! `fusion-service demo`: a simulated home in one process — an edge-node daemon per radio of
//! the scene (each a zenoh peer simulating its own radio, `edge-node run --source sim`), the
//! fusion daemon they connect to on loopback (multicast scouting off) serving the web map, and a
//! subscriber that reports what home automation would see. No router, broker or hardware.
//!
//! The scene is `edge-node/scenes/demo-home.toml` (built in) or one given; with the built-in
//! scene the zones are its living room and kitchen, with another the whole room is one zone.
//! `people` walkers wander the scene (the first is the scene's, the others copies of it that
//! start elsewhere).

use std::future::Future;
use std::path::{Path, PathBuf};
use std::time::Duration;

use cirrus_edge::sim::scene::{PersonKind, PersonSpec};
use cirrus_edge::sim::Scene;
use cirrus_protocol::keyspace::{selector, Key};
use cirrus_protocol::mesh::{self, DevicePositions, Occupancy, TagPose, Track};
use cirrus_protocol::{DeviceId, Name};

use cirrus_edge::config::Zenoh;

use crate::config::{Config, Overrides};

/// The built-in scene.
pub const DEMO_SCENE: &str = include_str!("../../edge-node/scenes/demo-home.toml");

/// The built-in scene's zones: TOML `[[zone]]` tables.
const DEMO_ZONES: &str = "[[zone]]\nname = \"living-room\"\n\
    polygon = [[0.0, 0.0], [5.0, 0.0], [5.0, 4.0], [0.0, 4.0]]\n\
    [[zone]]\nname = \"kitchen\"\n\
    polygon = [[5.0, 0.0], [8.0, 0.0], [8.0, 4.0], [5.0, 4.0]]\n";

/// What the demo runs.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoOptions {
    /// A scene file instead of the built-in home.
    pub scene: Option<PathBuf>,
    /// Walkers in the scene (at least 1).
    pub people: usize,
    /// The fusion service's loopback port (the nodes connect to it).
    pub port: u16,
    /// The web map's loopback port.
    pub web_port: u16,
    /// An MQTT broker to publish to, `host:port`.
    pub mqtt: Option<String>,
}

/// What the demo reports, as it happens.
#[derive(Debug, Clone, PartialEq)]
pub enum DemoEvent {
    /// Everything is running.
    Started {
        /// Where the fusion service listens.
        endpoint: String,
        /// The web map.
        url: String,
        /// The nodes started.
        nodes: usize,
        /// The site.
        site: Name,
    },
    /// The radios located themselves (reported again only when the number of devices changes).
    Map(DevicePositions),
    /// A track appeared (the first report of a new id).
    NewTrack(Track),
    /// A zone's occupancy or count changed.
    Presence(Occupancy),
    /// A tag's pose (reported every 5 s per tag).
    Tag(TagPose),
}

/// Why the demo could not run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DemoError {
    /// The scene cannot be read or is invalid.
    #[error("scene: {0}")]
    Scene(String),
    /// A generated configuration was refused (a bug).
    #[error("configuration: {0}")]
    Config(String),
    /// A daemon failed.
    #[error("{0}")]
    Daemon(String),
    /// zenoh failed.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The scratch scene file could not be written.
    #[error("cannot write {path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What happened.
        error: std::io::Error,
    },
}

fn zerr(e: impl std::fmt::Display) -> DemoError {
    DemoError::Zenoh(e.to_string())
}

/// The scene with `people` walkers.
pub fn demo_scene(text: &str, people: usize) -> Result<Scene, DemoError> {
    let mut scene = Scene::from_toml_str(text).map_err(|e| DemoError::Scene(e.to_string()))?;
    let template = scene.people.first().cloned().unwrap_or(PersonSpec {
        id: "person-1".into(),
        kind: PersonKind::Walker,
        speed: 1.0,
        pause_s: [0.5, 3.0],
        start: None,
        waypoints: Vec::new(),
        pos: None,
        posture: Default::default(),
        tag: None,
    });
    scene.people.truncate(people.max(1));
    while scene.people.len() < people.max(1) {
        let n = scene.people.len() + 1;
        scene.people.push(PersonSpec {
            id: format!("person-{n}"),
            // A random start (the simulator draws it from the scene's seed and the index).
            start: None,
            ..template.clone()
        });
    }
    scene
        .validate()
        .map_err(|e| DemoError::Scene(e.to_string()))?;
    Ok(scene)
}

/// The fusion service's configuration for `scene`: its site, the surveyed devices as the
/// map's frame, the room as the floor, zones.
fn fusion_config(
    scene: &Scene,
    zones: &str,
    port: u16,
    web_port: u16,
    mqtt: Option<&str>,
) -> Result<Config, DemoError> {
    let mqtt = match mqtt {
        None => String::new(),
        Some(broker) => {
            let (host, port) = broker.rsplit_once(':').unwrap_or((broker, "1883"));
            format!("[mqtt]\nhost = {host:?}\nport = {port}\n")
        }
    };
    let surveyed: Vec<String> = scene
        .devices
        .iter()
        .map(|d| format!("\"{}\" = [{}, {}, {}]", d.id, d.pos[0], d.pos[1], d.pos[2]))
        .collect();
    let corners = scene.room.corners();
    if corners.len() < 3 {
        return Err(DemoError::Scene("the room has no corners".into()));
    }
    let outline: Vec<String> = corners
        .iter()
        .map(|c| format!("[{}, {}]", c[0], c[1]))
        .collect();
    let text = format!(
        "site = \"{site}\"\nlog = \"warn\"\n\
         [map]\nreference = {{ surveyed = {{ {surveyed} }} }}\n\
         [floor]\noutline = [{outline}]\n\
         [presence]\nhold_s = 10.0\n\
         {zones}\n\
         {tags}\
         [zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n\
         [web]\nlisten = \"127.0.0.1:{web_port}\"\n{mqtt}",
        tags = if scene.tags.is_empty() {
            String::new()
        } else {
            let ids: Vec<String> = scene.tags.iter().map(|t| t.id.to_string()).collect();
            // The map is 2-D: the radios' height (the scene's, surveyed) for the slant ranges.
            let z =
                scene.devices.iter().map(|d| d.pos[2]).sum::<f64>() / scene.devices.len() as f64;
            let h = scene.tags.first().map_or(0.1, |t| t.height);
            format!(
                "[tags]\nids = [{}]\nheight_m = {h}\nanchor_height_m = {z}\n",
                ids.join(", ")
            )
        },
        site = scene.site,
        surveyed = surveyed.join(", "),
        outline = outline.join(", "),
    );
    Config::from_toml_str(&text, None, &Overrides::default())
        .map_err(|e| DemoError::Config(e.to_string()))
}

/// An edge node's configuration: device `id` of the scene in `scene_file`, started at `start`
/// (Unix seconds), connecting to the fusion service.
fn node_config(
    site: &Name,
    id: u16,
    scene_file: &Path,
    start: f64,
    port: u16,
) -> Result<cirrus_edge::config::Config, DemoError> {
    let text = format!(
        "site = \"{site}\"\ndevice = {id}\nlog = \"warn\"\n\
         [source]\nkind = \"sim\"\nscene = {scene:?}\nstart = {start}\n\
         [filter]\nprofile = \"tracking\"\n\
         [zenoh]\nconnect = [\"tcp/127.0.0.1:{port}\"]\n",
        scene = scene_file.display().to_string(),
    );
    cirrus_edge::config::Config::from_toml_str(
        &text,
        None,
        &cirrus_edge::config::Overrides::default(),
    )
    .map_err(|e| DemoError::Config(e.to_string()))
}

/// Run the demo until `shutdown` resolves; `report` hears what happens.
pub async fn run(
    options: DemoOptions,
    shutdown: impl Future<Output = ()>,
    mut report: impl FnMut(DemoEvent) + Send + 'static,
) -> Result<(), DemoError> {
    let (text, zones) = match &options.scene {
        None => (DEMO_SCENE.to_string(), DEMO_ZONES.to_string()),
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| DemoError::Scene(format!("{}: {e}", path.display())))?;
            let scene = Scene::from_toml_str(&text)
                .map_err(|e| DemoError::Scene(format!("{}: {e}", path.display())))?;
            let polygon: Vec<String> = scene
                .room
                .corners()
                .iter()
                .map(|c| format!("[{}, {}]", c[0], c[1]))
                .collect();
            let zones = format!(
                "[[zone]]\nname = \"home\"\npolygon = [{}]\n",
                polygon.join(", ")
            );
            (text, zones)
        }
    };
    let scene = demo_scene(&text, options.people)?;
    let site = Name::new(scene.site.clone()).map_err(|e| DemoError::Scene(e.to_string()))?;
    // The nodes read their scene from a file: the demo's, with its people.
    let scene_file = std::env::temp_dir().join(format!("cirrus-demo-{}.toml", std::process::id()));
    std::fs::write(&scene_file, scene.to_toml_string()).map_err(|error| DemoError::Io {
        path: scene_file.clone(),
        error,
    })?;
    let port = options.port;
    let fusion = fusion_config(
        &scene,
        &zones,
        port,
        options.web_port,
        options.mqtt.as_deref(),
    )?;
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let stopped = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
        let _ = rx.wait_for(|s| *s).await;
    };
    let service = tokio::spawn(crate::daemon::run(fusion, stopped(stop_rx.clone())));
    // A session of our own, to report what home automation sees; it waits for the service.
    let zc = cirrus_edge::daemon::zenoh_config(&Zenoh::peer_of(format!("tcp/127.0.0.1:{port}")))
        .map_err(zerr)?;
    let session = loop {
        match zenoh::open(zc.clone()).await {
            Ok(s) => break s,
            Err(_) if !service.is_finished() => {
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Err(e) => return Err(zerr(e)),
        }
    };
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<DemoEvent>();
    let mut subscribers = Vec::new();
    for (key, kind) in [
        (Key::DeviceMap { site: site.clone() }.to_string(), 0u8),
        (selector::tracks(&site), 1),
        (selector::presence(&site), 2),
        (selector::tag_poses(&site), 3),
    ] {
        let tx = tx.clone();
        subscribers.push(
            session
                .declare_subscriber(key)
                .callback(move |s| {
                    let bytes = s.payload().to_bytes();
                    let event = match kind {
                        0 => mesh::from_json::<DevicePositions>(&bytes)
                            .ok()
                            .map(DemoEvent::Map),
                        1 => mesh::from_json::<Track>(&bytes)
                            .ok()
                            .map(DemoEvent::NewTrack),
                        2 => mesh::from_json::<Occupancy>(&bytes)
                            .ok()
                            .map(DemoEvent::Presence),
                        _ => mesh::from_json::<TagPose>(&bytes).ok().map(DemoEvent::Tag),
                    };
                    if let Some(e) = event {
                        let _ = tx.send(e);
                    }
                })
                .await
                .map_err(zerr)?,
        );
    }
    // The nodes share one start, a moment ahead, so that their simulated radios agree.
    let start = cirrus_edge::daemon::sources::unix_now() + 0.5;
    let mut nodes = Vec::new();
    let radios = scene
        .devices
        .iter()
        .map(|d| d.id)
        .chain(scene.tags.iter().map(|t| t.id));
    for id in radios {
        let config = node_config(&site, id, &scene_file, start, port)?;
        nodes.push(tokio::spawn(cirrus_edge::daemon::run(
            config,
            stopped(stop_rx.clone()),
        )));
    }
    report(DemoEvent::Started {
        endpoint: format!("tcp/127.0.0.1:{port}"),
        url: format!("http://127.0.0.1:{}/", options.web_port),
        nodes: nodes.len(),
        site,
    });
    tokio::pin!(shutdown);
    let mut tracks = std::collections::BTreeSet::new();
    let mut zones = std::collections::BTreeMap::new();
    let mut located = 0;
    let mut tag_reported: std::collections::BTreeMap<DeviceId, f64> = Default::default();
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            Some(e) = rx.recv() => match e {
                // Tracks come ten times a second, every zone every 10 s, the map whenever a
                // radio's estimate moves a centimetre: report what is new.
                DemoEvent::NewTrack(t) if !tracks.insert(t.id) => {}
                DemoEvent::Presence(o)
                    if zones.insert(o.zone.clone(), (o.occupied, o.count))
                        == Some((o.occupied, o.count)) => {}
                DemoEvent::Tag(p)
                    if tag_reported.get(&p.tag).is_some_and(|t| p.t - t < 5.0) => {}
                DemoEvent::Tag(p) => {
                    tag_reported.insert(p.tag, p.t);
                    report(DemoEvent::Tag(p));
                }
                DemoEvent::Map(m) if m.devices.len() == located => {}
                DemoEvent::Map(m) => {
                    located = m.devices.len();
                    report(DemoEvent::Map(m));
                }
                e => report(e),
            },
        }
    }
    let _ = stop_tx.send(true);
    let mut failure = None;
    for n in nodes {
        if let Ok(Err(e)) = n.await {
            failure.get_or_insert(DemoError::Daemon(format!("edge node: {e}")));
        }
    }
    if let Ok(Err(e)) = service.await {
        failure.get_or_insert(DemoError::Daemon(format!("fusion service: {e}")));
    }
    drop(subscribers);
    let _ = session.close().await;
    let _ = std::fs::remove_file(&scene_file);
    failure.map_or(Ok(()), Err)
}
