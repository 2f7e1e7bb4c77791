//! The `fusion-service run` daemon end to end, on loopback with scouting off: the binary answers
//! state queries and exits 0 on SIGTERM; ranges of a known square published over zenoh become
//! the network map; liveliness tokens say which nodes are online; target paths of a person
//! become a track near the person; bad configuration exits 64; the example configuration in
//! `deploy/` parses.

mod common;

use std::path::PathBuf;
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use cirrus_fusion::config::{Config, Overrides};
use cirrus_fusion::core::Mode;
use cirrus_fusion::daemon::DaemonError;
use cirrus_fusion::map::Reference;
use cirrus_fusion::thesis_tracker::excess_delay_ns;
use cirrus_protocol::keyspace::Key;
use cirrus_protocol::mesh::{self, DevicePositions, TargetPath, TpQuality, Track};
use cirrus_protocol::{DeviceId, Name};
use serde_json::Value;

use common::{free_port, runtime};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cirrus-fusion-daemon-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn site() -> Name {
    Name::new("home").unwrap()
}

/// The devices of the test site: a 3 m square, ids 1…4 counter-clockwise from the origin, so the
/// map's canonical frame (1 at the origin, 2 on +x, 3 at +y) is the square's own.
const SQUARE: [(u16, [f64; 2]); 4] = [
    (1, [0.0, 0.0]),
    (2, [3.0, 0.0]),
    (3, [3.0, 3.0]),
    (4, [0.0, 3.0]),
];

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

/// Wait until something accepts TCP connections on `port`, at most 10 s.
async fn listening(port: u16) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .is_err()
    {
        assert!(Instant::now() < deadline, "nothing listens on {port}");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

fn client_config(port: u16) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""peer""#).unwrap();
    c.insert_json5("listen/endpoints", "[]").unwrap();
    c.insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("scouting/gossip/enabled", "false").unwrap();
    c
}

/// The service running in-process.
struct Service {
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<(), DaemonError>>,
}

impl Service {
    /// Start the service from `toml` (listening on `port`) and wait until it listens.
    async fn start(toml: &str, port: u16) -> Service {
        let config = Config::from_toml_str(toml, None, &Overrides::default()).unwrap();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(cirrus_fusion::daemon::run(config, async {
            let _ = stop_rx.await;
        }));
        listening(port).await;
        Service { stop, task }
    }

    async fn stop(self) {
        self.stop.send(()).unwrap();
        tokio::time::timeout(Duration::from_secs(2), self.task)
            .await
            .expect("the service stops within 2 s")
            .unwrap()
            .unwrap();
    }
}

fn toml(port: u16, extra: &str) -> String {
    format!("site = \"home\"\n{extra}\n[zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n")
}

/// One round of `get(selector)`: the replies' keys and JSON.
async fn get(session: &zenoh::Session, selector: &str) -> Vec<(String, Value)> {
    let replies = session.get(selector).await.unwrap();
    let mut got = Vec::new();
    while let Ok(Ok(reply)) =
        tokio::time::timeout(Duration::from_secs(5), replies.recv_async()).await
    {
        let sample = reply.result().expect("an Ok reply");
        assert_eq!(sample.encoding().to_string(), "application/json");
        let json: Value =
            serde_json::from_slice(&sample.payload().to_bytes()).expect("replies are valid JSON");
        got.push((sample.key_expr().to_string(), json));
    }
    got
}

/// Query `selector` until `done` accepts the replies (the queryable's declaration reaches a new
/// client a moment after it connects), at most `within`.
async fn get_until(
    session: &zenoh::Session,
    selector: &str,
    within: Duration,
    done: impl Fn(&[(String, Value)]) -> bool,
) -> Vec<(String, Value)> {
    let deadline = Instant::now() + within;
    loop {
        let got = get(session, selector).await;
        if done(&got) {
            return got;
        }
        assert!(
            Instant::now() < deadline,
            "{selector}: no satisfying answer within {within:?}; last {got:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Wait until the service's subscriber on the nodes' keys of `site` is known to `session`:
/// zenoh drops a put that no subscriber it knows of matches.
async fn subscribed(session: &zenoh::Session, site: &str) {
    let publisher = session
        .declare_publisher(format!("cirrus/{site}/node/1/range/2"))
        .await
        .unwrap();
    let listener = publisher.matching_listener().await.unwrap();
    if !publisher.matching_status().await.unwrap().matching() {
        let status = tokio::time::timeout(Duration::from_secs(10), listener.recv_async())
            .await
            .expect("the service subscribes within 10 s")
            .unwrap();
        assert!(status.matching());
    }
}

/// Publish `payload` on `key`, as an edge node does, but waiting for room in the session's
/// queue rather than dropping (zenoh's default for puts): what the service does with each
/// message is under test, not zenoh's congestion (a loaded CI machine once lost the two puts
/// after the megabyte).
/// A subscriber on `selector` and the (key, payload) of each sample it receives.
async fn samples_of(
    session: &zenoh::Session,
    selector: &str,
) -> (
    zenoh::pubsub::Subscriber<()>,
    tokio::sync::mpsc::UnboundedReceiver<(String, Vec<u8>)>,
) {
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let sub = session
        .declare_subscriber(selector)
        .callback(move |s| {
            let _ = tx.send((s.key_expr().to_string(), s.payload().to_bytes().to_vec()));
        })
        .await
        .unwrap();
    (sub, rx)
}

/// Read `Track` messages until one lies within 0.2 m of `person` (panics at `deadline`),
/// each on the key `key(id)` of its id.
async fn near_until(
    rx: &mut tokio::sync::mpsc::UnboundedReceiver<(String, Vec<u8>)>,
    key: impl Fn(u32) -> Key,
    person: [f64; 2],
    deadline: Instant,
) {
    let mut nearest = f64::INFINITY;
    while nearest > 0.2 {
        let Ok(Some((k, json))) = tokio::time::timeout_at(deadline.into(), rx.recv()).await else {
            panic!(
                "nothing on {} within 0.2 m of {person:?} in time (nearest {nearest} m)",
                key(0)
            );
        };
        let track: Track = mesh::from_json(&json).expect("a v1 Track");
        assert_eq!(k, key(track.id).to_string());
        nearest = nearest.min(dist([track.x, track.y], person));
    }
}

async fn put(session: &zenoh::Session, key: &Key, payload: Vec<u8>) {
    session
        .put(key.to_string(), payload)
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .unwrap();
}

/// Publish ranges of [`SQUARE`] from both ends of every pair, 10 rounds 0.2 s apart in message
/// time from `t0`, with ±1 cm of deterministic noise; wait for a map of all four devices.
/// Returns the map and the last message time sent.
async fn square_map(session: &zenoh::Session, t0: f64) -> (DevicePositions, f64) {
    let (tx, mut maps) = tokio::sync::mpsc::unbounded_channel();
    let _sub = session
        .declare_subscriber(Key::DeviceMap { site: site() }.to_string())
        .callback(move |s| {
            let _ = tx.send(s.payload().to_bytes().to_vec());
        })
        .await
        .unwrap();
    subscribed(session, "home").await;
    let mut t = t0;
    for round in 0..10 {
        for (i, &(a, pa)) in SQUARE.iter().enumerate() {
            for &(b, pb) in &SQUARE[i + 1..] {
                for (me, peer) in [(a, b), (b, a)] {
                    let noise = 0.01 * f64::from((round + me + peer) % 3) - 0.01;
                    #[allow(clippy::cast_possible_truncation)]
                    let range = mesh::Range {
                        t,
                        a: DeviceId(me),
                        b: DeviceId(peer),
                        range_m: (dist(pa, pb) + noise) as f32,
                        std_m: 0.05,
                    };
                    let key = Key::Range {
                        site: site(),
                        device: DeviceId(me),
                        peer: DeviceId(peer),
                    };
                    put(session, &key, mesh::encode(&range).unwrap()).await;
                    t += 0.2 / 12.0;
                }
            }
        }
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        let json = tokio::time::timeout_at(deadline.into(), maps.recv())
            .await
            .expect("a map of four devices within 10 s")
            .unwrap();
        let map: DevicePositions = mesh::from_json(&json).expect("map/devices is a v1 message");
        if map.devices.len() == 4 {
            return (map, t);
        }
    }
}

/// A child process that is killed if the test fails before it ends.
struct Running(Child);

impl Drop for Running {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

#[test]
fn the_binary_answers_state_queries_and_exits_0_on_sigterm() {
    let port = free_port();
    let cfg = scratch("state.toml");
    std::fs::write(
        &cfg,
        "site = \"home\"\n[[zone]]\nname = \"hall\"\npolygon = [[0, 0], [1, 0], [1, 1]]\n",
    )
    .unwrap();
    let mut child = Running(
        Command::new(env!("CARGO_BIN_EXE_fusion-service"))
            .args(["run", "--config", cfg.to_str().unwrap()])
            .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
            .env("RUST_LOG", "warn")
            .spawn()
            .unwrap(),
    );
    runtime().block_on(async {
        listening(port).await;
        let session = zenoh::open(client_config(port)).await.unwrap();
        let replies = get_until(
            &session,
            "cirrus/home/state/**",
            Duration::from_secs(10),
            |r| !r.is_empty(),
        )
        .await;
        let mut keys: Vec<&str> = replies.iter().map(|(k, _)| k.as_str()).collect();
        keys.sort_unstable();
        assert_eq!(
            keys,
            [
                "cirrus/home/state/map",
                "cirrus/home/state/nodes",
                "cirrus/home/state/tags",
                "cirrus/home/state/tracks",
                "cirrus/home/state/zones"
            ]
        );
        for (key, json) in &replies {
            assert_eq!(json["v"], 1, "{key}: {json}");
            assert_eq!(json["site"], "home", "{key}: {json}");
        }
        let zones = &replies
            .iter()
            .find(|(k, _)| k.ends_with("/zones"))
            .unwrap()
            .1;
        assert_eq!(zones["zones"][0]["zone"], "hall");
        // One part alone.
        let nodes = get(&session, "cirrus/home/state/nodes").await;
        assert_eq!(nodes.len(), 1);
        session.close().await.unwrap();
    });
    let t0 = Instant::now();
    let status = Command::new("kill")
        .args(["-TERM", &child.0.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let code = loop {
        if let Some(s) = child.0.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(3),
            "still running after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(10));
    };
    assert_eq!(code.code(), Some(0));
    assert!(t0.elapsed() < Duration::from_secs(1), "{:?}", t0.elapsed());
}

#[test]
fn ranges_of_a_square_become_the_map_and_liveliness_says_who_is_online() {
    let port = free_port();
    runtime().block_on(async {
        let service = Service::start(&toml(port, ""), port).await;
        let session = zenoh::open(client_config(port)).await.unwrap();
        // Each node's liveliness token, as the edge daemon holds one.
        let mut tokens = Vec::new();
        for (d, _) in SQUARE {
            let key = Key::Alive {
                site: site(),
                device: DeviceId(d),
            };
            tokens.push(
                session
                    .liveliness()
                    .declare_token(key.to_string())
                    .await
                    .unwrap(),
            );
        }
        let (map, _) = square_map(&session, 1000.0).await;
        // The map's geometry is the square's: every pairwise distance within 5 cm.
        let at = |id: u16| {
            let p = map.devices.iter().find(|d| d.id == DeviceId(id)).unwrap();
            assert_eq!(p.z, 0.0);
            [p.x, p.y]
        };
        for (i, &(a, pa)) in SQUARE.iter().enumerate() {
            for &(b, pb) in &SQUARE[i + 1..] {
                let (want, got) = (dist(pa, pb), dist(at(a), at(b)));
                assert!((got - want).abs() < 0.05, "{a}–{b}: {got} m, not {want} m");
            }
        }
        // state/nodes lists all four online, once the service has taken every range (each
        // node measured 3 pairs 10 times; a range also marks its node online, so the
        // liveliness check below must come after the last).
        let nodes_field = |nodes: &[(String, Value)], field: &str| -> Vec<(u64, Value)> {
            nodes.first().map_or_else(Vec::new, |(_, j)| {
                j["nodes"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|n| (n["id"].as_u64().unwrap(), n[field].clone()))
                    .collect()
            })
        };
        let online = |nodes: &[(String, Value)]| -> Vec<(u64, bool)> {
            nodes_field(nodes, "online")
                .into_iter()
                .map(|(d, v)| (d, v.as_bool().unwrap()))
                .collect()
        };
        let nodes = get_until(
            &session,
            "cirrus/home/state/nodes",
            Duration::from_secs(5),
            |n| nodes_field(n, "ranges").iter().all(|(_, r)| r == 30),
        )
        .await;
        assert_eq!(
            online(&nodes),
            vec![(1, true), (2, true), (3, true), (4, true)]
        );
        // Node 4 goes away: offline within 3 s, the others stay online.
        let t0 = Instant::now();
        tokens.pop().unwrap().undeclare().await.unwrap();
        let nodes = get_until(
            &session,
            "cirrus/home/state/nodes",
            Duration::from_secs(3),
            |n| online(n).contains(&(4, false)),
        )
        .await;
        assert!(t0.elapsed() < Duration::from_secs(3));
        assert_eq!(
            online(&nodes),
            vec![(1, true), (2, true), (3, true), (4, false)]
        );
        // state/map has the solved map.
        let m = get(&session, "cirrus/home/state/map").await;
        assert_eq!(m[0].1["solved"], true);
        assert_eq!(m[0].1["devices"].as_array().unwrap().len(), 4);
        drop(tokens);
        session.close().await.unwrap();
        service.stop().await;
    });
}

#[test]
fn target_paths_of_a_person_become_a_track_near_the_person() {
    let port = free_port();
    let person = [1.2, 1.9];
    runtime().block_on(async {
        let service = Service::start(&toml(port, ""), port).await;
        let session = zenoh::open(client_config(port)).await.unwrap();
        let (_sub, mut tracks) = samples_of(&session, "cirrus/home/track/*").await;
        let (_trail_sub, mut trails) = samples_of(&session, "cirrus/home/trail/*").await;
        let sent = Instant::now();
        let (_, t_last) = square_map(&session, 1000.0).await;
        // Target paths run on from the ranges' clock (the service's clock moved on with the
        // wall time meanwhile): 20 per second on each of the 12 channels for 4 s, the exact
        // excess delays of the person (thesis eq. 5.1).
        let mut t = t_last + sent.elapsed().as_secs_f64() + 0.5;
        let quality = TpQuality {
            segments: 5,
            peak: 10.0,
        };
        for _ in 0..80 {
            for &(rx, prx) in &SQUARE {
                for &(txd, ptx) in &SQUARE {
                    if rx == txd {
                        continue;
                    }
                    #[allow(clippy::cast_possible_truncation)]
                    let tp = TargetPath {
                        t,
                        rx: DeviceId(rx),
                        tx: DeviceId(txd),
                        delay_ns: excess_delay_ns(ptx, prx, person) as f32,
                        quality,
                    };
                    let key = Key::TargetPath {
                        site: site(),
                        device: DeviceId(rx),
                        tx: DeviceId(txd),
                    };
                    put(&session, &key, mesh::encode(&tp).unwrap()).await;
                    t += 0.05 / 12.0;
                }
            }
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        let track_key = |id| Key::Track { site: site(), id };
        near_until(&mut tracks, track_key, person, deadline).await;
        // The track's trail follows on its own key, half a second behind.
        let trail_key = |id| Key::Trail { site: site(), id };
        near_until(&mut trails, trail_key, person, deadline).await;
        session.close().await.unwrap();
        service.stop().await;
    });
}

#[test]
fn bad_configuration_exits_64_naming_key_and_file() {
    for (name, text, key) in [
        (
            "bad-mode.toml",
            "site = \"home\"\nmode = \"fast\"\n",
            "mode",
        ),
        (
            "bad-zenoh.toml",
            "site = \"home\"\n[zenoh]\nmode = \"router\"\n",
            "zenoh.mode",
        ),
        (
            "bad-zone.toml",
            "site = \"home\"\n[[zone]]\nname = \"hall\"\npolygon = [[0, 0], [1, 0]]\n",
            "zone[0].polygon",
        ),
        (
            // Three corners on one line enclose no floor.
            "bad-floor-outline.toml",
            "site = \"home\"\n[floor]\noutline = [[0, 0], [1, 0], [2, 0]]\n",
            "floor.outline",
        ),
        (
            "bad-survey-line.toml",
            "site = \"home\"\n[map]\nreference = { surveyed = { \"1\" = [0, 0], \"2\" = [3, 0], \"3\" = [6, 0] } }\n",
            "map.reference.surveyed",
        ),
        (
            // A file where the directory should be (the configuration itself).
            "bad-state-dir.toml",
            "site = \"home\"\nstate_dir = \"bad-state-dir.toml\"\n",
            "state_dir",
        ),
        (
            "bad-offset-prior.toml",
            "site = \"home\"\n[map]\noffset_prior_m = -0.1\n",
            "map.offset_prior_m",
        ),
        (
            "bad-floor-both.toml",
            "site = \"home\"\n[floor]\nmin = [0, 0]\nmax = [1, 1]\noutline = [[0, 0], [1, 0], [0, 1]]\n",
            "floor",
        ),
        (
            "bad-mqtt-ca.toml",
            "site = \"home\"\n[mqtt]\nhost = \"b\"\n[mqtt.tls]\nroot_ca = \"no-such-ca.pem\"\n",
            "mqtt.tls.root_ca",
        ),
        (
            // A certificate where the key should be.
            "bad-mqtt-key.toml",
            "site = \"home\"\n[mqtt]\nhost = \"b\"\n[mqtt.tls]\nroot_ca = \"ca.pem\"\n\
             cert = \"ca.pem\"\nkey = \"ca.pem\"\n",
            "mqtt.tls.key",
        ),
        (
            "bad-learn.toml",
            "site = \"home\"\n[tags]\nids = [9]\n[tags.learn]\nout = \"m.safetensors\"\n\
             capacity = 1000\nmin_samples = 5000\n",
            "tags.learn.min_samples",
        ),
        (
            // Not a range model (the CA certificate written below).
            "bad-range-model.toml",
            "site = \"home\"\n[tags]\nids = [9]\nrange_model = \"ca.pem\"\n",
            "tags.range_model",
        ),
        (
            "bad-range-tempering.toml",
            "site = \"home\"\n[tags]\nids = [9]\nrange_model_tempering = 0.0\n",
            "tags.range_model_tempering",
        ),
        (
            "bad-min-accuracy.toml",
            "site = \"home\"\n[tags]\nids = [9]\nmin_accuracy = 1.5\n",
            "tags.min_accuracy",
        ),
        (
            "bad-mqtt-cert.toml",
            "site = \"home\"\n[mqtt]\nhost = \"b\"\n[mqtt.tls]\nroot_ca = \"ca.pem\"\n\
             key = \"ca.pem\"\n",
            "mqtt.tls.cert",
        ),
    ] {
        // Paths in [mqtt.tls] are relative to the configuration file.
        std::fs::write(
            scratch("ca.pem"),
            "-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n",
        )
        .unwrap();
        let cfg = scratch(name);
        std::fs::write(&cfg, text).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
            .args(["run", "--config", cfg.to_str().unwrap()])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(64), "{name}");
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(
            e.contains(&format!("`{key}`")) && e.contains(name),
            "{name}: {e}"
        );
    }
    // No site at all, neither in a file nor as a flag.
    let out = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
        .args(["run", "--listen", "tcp/127.0.0.1:1"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&out.stderr).contains("`site`"));
}

/// An anchor-frame range model (P1 eq. 1.7) keeps its anchors' attitudes in the frame they
/// were surveyed in: the service takes it only with `map.reference.surveyed`.
#[test]
fn an_anchor_frame_range_model_needs_a_surveyed_map() {
    use cirrus_fusion::range_model::kernel::KernelKind;
    let model = scratch("anchor-range-model.json");
    std::fs::write(
        &model,
        r#"{"format":"cirrus-range-model","version":1,"kernel":"p1-anchor",
            "theta":[0.01,0.5,2.0,0.7],"noise":0.001,
            "pseudo":[[1.0,0.0,0.8,-1.0,0.0,-0.8],[0.0,2.0,0.8,0.5,1.9,-0.8]],
            "alpha":[0.1,-0.2],"p":[[1.0,0.1],[0.1,1.0]],
            "pairs":[{"tag":9,"anchor":1,"offset":0.05}],
            "anchors":[{"anchor":1,"attitude":[0.0,0.0,0.8]}],
            "training":{"poses":"truth","captures":[],"samples":2,"nll_per_range":0.0,"tag_height_m":0.1}}"#,
    )
    .unwrap();
    let cfg = scratch("anchor-model.toml");
    let text = "site = \"home\"\n[tags]\nids = [9]\nrange_model = \"anchor-range-model.json\"\n";
    let e = Config::from_toml_str(text, Some(&cfg), &Overrides::default()).unwrap_err();
    let shown = e.to_string();
    assert!(
        shown.contains("`tags.range_model`") && shown.contains("map.reference.surveyed"),
        "{shown}"
    );
    let surveyed = format!(
        "{text}[map]\nreference = {{ surveyed = {{ \"1\" = [0.2, 0.2, 0.9], \"2\" = [4.0, 0.2, 0.9], \"3\" = [4.0, 4.1, 0.9] }} }}\n"
    );
    let c = Config::from_toml_str(&surveyed, Some(&cfg), &Overrides::default()).unwrap();
    let m = c.core.tags.range_model.expect("the model");
    assert_eq!(m.kind(), KernelKind::P1Anchor);
    assert!(m.anchor_frame(DeviceId(1)).is_some() && m.anchor_frame(DeviceId(2)).is_none());
}

/// A range model's pair offsets carry the anchors' antenna delays: the map takes their
/// differences off the anchors' ranges to one another, unless told not to.
#[test]
fn a_range_model_gives_the_map_its_anchors_relative_delays() {
    let model = scratch("p2-range-model.json");
    std::fs::write(
        &model,
        r#"{"format":"cirrus-range-model","version":1,"kernel":"p2",
            "theta":[0.01,0.5,2.0],"noise":0.001,
            "pseudo":[[1.0,0.0,0.8],[0.0,2.0,0.8]],
            "alpha":[0.1,-0.2],"p":[[1.0,0.1],[0.1,1.0]],
            "pairs":[{"tag":9,"anchor":1,"offset":-0.05},{"tag":9,"anchor":2,"offset":-0.01}],
            "training":{"poses":"truth","captures":[],"samples":2,"nll_per_range":0.0,"tag_height_m":0.1}}"#,
    )
    .unwrap();
    let cfg = scratch("p2-model.toml");
    let text = "site = \"home\"\n[tags]\nids = [9]\nrange_model = \"p2-range-model.json\"\n";
    let c = Config::from_toml_str(text, Some(&cfg), &Overrides::default()).unwrap();
    // Ranges to anchor 1 read 5 cm long, to anchor 2 1 cm: ±2 cm about their mean.
    let got = &c.core.map.range_corrections_m;
    assert_eq!(got.len(), 2);
    assert!((got[&DeviceId(1)] - 0.02).abs() < 1e-9, "{got:?}");
    assert!((got[&DeviceId(2)] + 0.02).abs() < 1e-9, "{got:?}");
    let off = format!("{text}[map]\nrange_model_delays = false\n");
    let c = Config::from_toml_str(&off, Some(&cfg), &Overrides::default()).unwrap();
    assert!(c.core.map.range_corrections_m.is_empty());
    assert!(c.core.tags.range_model.is_some());
}

#[test]
fn the_commented_example_configuration_parses() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../deploy/fusion-service.toml");
    let c = Config::load(Some(&path), &Overrides::default()).unwrap();
    assert_eq!(c.core.site.as_str(), "home");
    assert_eq!(c.core.mode, Mode::Default);
    assert_eq!(c.core.map.reference, Reference::Canonical);
    assert!(c.core.zones.is_empty() && c.core.floor.is_none());
    assert_eq!(
        c.state_dir.as_deref(),
        Some(std::path::Path::new("/var/lib/cirrus"))
    );
    assert_eq!(c.zenoh.listen, vec!["tcp/0.0.0.0:7448".to_string()]);
    assert!(c.zenoh.connect.is_empty() && !c.zenoh.multicast_scouting);
    let defaults = Config::from_toml_str("site = \"home\"", None, &Overrides::default()).unwrap();
    assert_eq!(c.core, defaults.core);
    // Every commented-out key is a real key: uncommenting them all still parses (indented
    // lines are alternatives and stay comments).
    let text = std::fs::read_to_string(&path).unwrap();
    let uncommented: String = text
        .lines()
        .map(|l| match l.strip_prefix("# ") {
            Some(rest)
                if !rest.starts_with(' ') && (rest.contains(" = ") || rest.starts_with('[')) =>
            {
                rest.to_string()
            }
            _ => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    // [mqtt.tls] reads its PEM files when loaded: stand-ins in a scratch directory.
    let pki = scratch("pki");
    std::fs::create_dir_all(&pki).unwrap();
    let pem = |kind: &str| format!("-----BEGIN {kind}-----\nMIIB\n-----END {kind}-----\n");
    for (file, kind) in [
        ("ca.pem", "CERTIFICATE"),
        ("fusion.pem", "CERTIFICATE"),
        ("fusion-key.pem", "PRIVATE KEY"),
    ] {
        std::fs::write(pki.join(file), pem(kind)).unwrap();
    }
    let uncommented = uncommented.replace("/etc/cirrus/pki", pki.to_str().unwrap());
    let c = Config::from_toml_str(&uncommented, Some(&path), &Overrides::default()).unwrap();
    let tls = c.mqtt.as_ref().and_then(|m| m.tls.as_ref()).unwrap();
    assert_eq!(
        c.mqtt.as_ref().unwrap().port,
        1883,
        "the file names the port"
    );
    assert!(tls.client_auth.is_some());
    // The values the file shows for the trackers, tags, learning and filters are the
    // defaults. (No model is given — its line is an indented alternative — but learning is
    // on, so AOA is too, for the models it will learn.)
    assert_eq!(
        c.core.tags.filter,
        cirrus_fusion::tag_tracker::TagParams::default()
    );
    assert_eq!(
        c.core.tags.learn,
        Some(cirrus_fusion::aoa::learn::LearnParams::default())
    );
    assert_eq!(c.core.tags.min_accuracy, defaults.core.tags.min_accuracy);
    assert_eq!(
        c.learn_out.as_deref(),
        Some(std::path::Path::new(
            "/var/lib/cirrus/aoa-learnt.safetensors"
        ))
    );
    assert_eq!(c.core.tags.ids, vec![DeviceId(9)]);
    assert_eq!(c.core.tracker, defaults.core.tracker);
    assert_eq!(c.core.thesis, defaults.core.thesis);
    assert_eq!(c.filter, defaults.filter);
    assert_eq!(
        c.core.map.reference,
        Reference::Anchored {
            origin: DeviceId(1),
            x_axis: DeviceId(2)
        }
    );
    assert_eq!(c.core.zones.len(), 2);
    assert!(c.core.floor.is_some() && c.zenoh.tls.is_some());
    assert_eq!(c.zenoh.connect.len(), 3);
    // The surveyed alternative is a valid reference too.
    let surveyed = text
        .lines()
        .find_map(|l| l.strip_prefix("#   reference = "))
        .expect("the surveyed alternative");
    let c = Config::from_toml_str(
        &format!("site = \"home\"\n[map]\nreference = {surveyed}\n"),
        Some(&path),
        &Overrides::default(),
    )
    .unwrap();
    assert!(matches!(c.core.map.reference, Reference::Surveyed(s) if s.len() == 3));
}

/// A range from each radio of `SQUARE` to tag 9 at `pos`, at `t` (5 cm std).
async fn tag_ranges(session: &zenoh::Session, t: f64, pos: [f64; 2]) {
    for &(d, p) in &SQUARE {
        #[allow(clippy::cast_possible_truncation)]
        let r = mesh::Range {
            t,
            a: DeviceId(d),
            b: DeviceId(9),
            range_m: dist(p, pos) as f32,
            std_m: 0.05,
        };
        let key = Key::Range {
            site: site(),
            device: DeviceId(d),
            peer: DeviceId(9),
        };
        put(session, &key, mesh::encode(&r).unwrap()).await;
    }
}

#[test]
fn a_tags_ranges_and_odometry_become_its_pose_and_stay_out_of_the_map() {
    use cirrus_protocol::mesh::{Odometry, TagPose};
    let port = free_port();
    runtime().block_on(async {
        let service = Service::start(&toml(port, "[tags]\nids = [9]\n"), port).await;
        let session = zenoh::open(client_config(port)).await.unwrap();
        let (tx, mut poses) = tokio::sync::mpsc::unbounded_channel();
        let _sub = session
            .declare_subscriber("cirrus/home/tag/*/pose")
            .callback(move |s| {
                let _ = tx.send((s.key_expr().to_string(), s.payload().to_bytes().to_vec()));
            })
            .await
            .unwrap();
        let sent = Instant::now();
        let (map, t_last) = square_map(&session, 1000.0).await;
        // The tag drives along +x at 0.2 m/s from (1, 1.5), facing +x: odometry every 15 ms,
        // a range to each radio every 60 ms.
        let mut t = t_last + sent.elapsed().as_secs_f64() + 0.5;
        let mut pos = [1.0, 1.5];
        for k in 0..200 {
            t += 0.015;
            pos[0] += 0.2 * 0.015;
            #[allow(clippy::cast_possible_truncation)]
            let o = Odometry {
                t,
                device: DeviceId(9),
                dp_m: (0.2 * 0.015) as f32,
                dtheta_rad: 0.0,
                dt_s: 0.015,
            };
            let key = Key::Odometry {
                site: site(),
                device: DeviceId(9),
            };
            put(&session, &key, mesh::encode(&o).unwrap()).await;
            if k % 4 == 0 {
                tag_ranges(&session, t, pos).await;
            }
        }
        // A pose from after 2 s of driving, near where the tag was then.
        let t_start = t - 200.0 * 0.015;
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let Ok(Some((key, json))) =
                tokio::time::timeout_at(deadline.into(), poses.recv()).await
            else {
                panic!("no tag pose after 2 s of driving within 10 s");
            };
            assert_eq!(key, "cirrus/home/tag/9/pose");
            let p: TagPose = mesh::from_json(&json).expect("tag/<id>/pose is a v1 message");
            assert_eq!(p.tag, DeviceId(9));
            if p.t < t_start + 2.0 {
                continue;
            }
            let x = 1.0 + 0.2 * (p.t - t_start).min(3.0);
            let e = dist([p.x, p.y], [x, 1.5]);
            assert!(
                e < 0.15,
                "pose ({:.2}, {:.2}) at {:.2} s, the tag at ({x:.2}, 1.5)",
                p.x,
                p.y,
                p.t - t_start
            );
            break;
        }
        // The tag's ranges did not make it a device of the map; state/tags has it.
        let m = get(&session, "cirrus/home/state/map").await;
        assert_eq!(m[0].1["devices"].as_array().unwrap().len(), 4, "{}", m[0].1);
        assert_eq!(map.devices.len(), 4);
        let tags = get_until(
            &session,
            "cirrus/home/state/tags",
            Duration::from_secs(10),
            |r| {
                r.first()
                    .is_some_and(|(_, j)| j["updates"]["odometry"].as_u64() >= Some(200))
            },
        )
        .await;
        let s = &tags[0].1;
        assert_eq!(s["tags"][0]["id"], 9, "{s}");
        assert!(s["updates"]["odometry"].as_u64().unwrap() > 100, "{s}");
        assert!(s["updates"]["ranges"].as_u64().unwrap() > 100, "{s}");
        session.close().await.unwrap();
        service.stop().await;
    });
}

#[test]
fn a_tag_with_an_imu_and_no_odometry_is_placed_by_the_imu_filter() {
    use cirrus_protocol::mesh::Imu;
    let port = free_port();
    runtime().block_on(async {
        let service = Service::start(&toml(port, "[tags]\nids = [9]\n"), port).await;
        let session = zenoh::open(client_config(port)).await.unwrap();
        let sent = Instant::now();
        let (_, t_last) = square_map(&session, 1000.0).await;
        // The tag walks along +x at 0.5 m/s from (1, 1.5): a level IMU at 100 Hz (reading
        // only its biases: no acceleration), a range to each radio every 40 ms. (Few samples:
        // the unoptimised core runs twelve heading hypotheses on a loaded CI machine.)
        let t0 = t_last + sent.elapsed().as_secs_f64() + 0.5;
        let mut pos = [1.0, 1.5];
        let n: u32 = 300;
        for k in 0..n {
            let t = t0 + f64::from(k) * 0.01;
            pos[0] = 1.0 + 0.5 * (t - t0);
            let m = Imu {
                t,
                device: DeviceId(9),
                acc: [0.03, -0.02, 9.81],
                gyr: [0.0, 0.0, 0.004],
            };
            let key = Key::Imu {
                site: site(),
                device: DeviceId(9),
            };
            put(&session, &key, mesh::encode(&m).unwrap()).await;
            if k % 4 == 0 {
                tag_ranges(&session, t, pos).await;
            }
        }
        let tags = get_until(
            &session,
            "cirrus/home/state/tags",
            Duration::from_secs(30),
            |r| {
                r.first()
                    .is_some_and(|(_, j)| j["updates"]["imu"].as_u64() >= Some(u64::from(n)))
            },
        )
        .await;
        let s = &tags[0].1;
        assert_eq!(s["updates"]["imu"], n, "{s}");
        let tag = &s["tags"][0];
        assert_eq!(tag["id"], 9, "{s}");
        assert_eq!(tag["filter"], "imu", "{s}");
        let (x, y) = (tag["x"].as_f64().unwrap(), tag["y"].as_f64().unwrap());
        assert!(
            dist([x, y], pos) < 0.1,
            "({x:.2}, {y:.2}), the tag at {pos:?}: {s}"
        );
        session.close().await.unwrap();
        service.stop().await;
    });
}

#[test]
// The flood's figures are printed for the record (`-- --nocapture`).
#[allow(clippy::print_stdout)]
fn bad_and_flooding_samples_are_dropped_and_counted_and_the_others_still_heard() {
    let port = free_port();
    runtime().block_on(async {
        let service = Service::start(&toml(port, ""), port).await;
        let session = zenoh::open(client_config(port)).await.unwrap();
        let (_, t_last) = square_map(&session, 1000.0).await;
        let tp = |t: f64, rx: u16, tx: u16, delay_ns: f32| TargetPath {
            t,
            rx: DeviceId(rx),
            tx: DeviceId(tx),
            delay_ns,
            quality: TpQuality {
                segments: 5,
                peak: 10.0,
            },
        };
        let key = |rx: u16, tx: u16| Key::TargetPath {
            site: site(),
            device: DeviceId(rx),
            tx: DeviceId(tx),
        };
        let t = t_last + 1.0;
        // Bytes that are no message; a message naming other devices than its key; an unknown
        // key under node/; a megabyte; a target path from a device the map does not know.
        put(&session, &key(1, 2), vec![0xff; 40]).await;
        put(
            &session,
            &key(1, 2),
            mesh::encode(&tp(t, 3, 2, 1.0)).unwrap(),
        )
        .await;
        session
            .put("cirrus/home/node/1/bogus", vec![1, 2, 3])
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .await
            .unwrap();
        put(&session, &key(1, 2), vec![1; 1 << 20]).await;
        put(
            &session,
            &key(9, 2),
            mesh::encode(&tp(t, 9, 2, 1.0)).unwrap(),
        )
        .await;
        // A NaN delay (our encoder refuses one, so it is patched into the bytes).
        let mut nan = mesh::encode(&tp(t, 1, 2, 1234.5)).unwrap();
        let marker = 1234.5f32.to_le_bytes();
        let at = nan.windows(4).position(|w| w == marker).unwrap();
        nan[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
        put(&session, &key(1, 2), nan).await;

        let dropped = |n: &[(String, Value)], what: &str| -> u64 {
            n.first()
                .map_or(0, |(_, j)| j["dropped"][what].as_u64().unwrap_or(0))
        };
        let nodes = get_until(
            &session,
            "cirrus/home/state/nodes",
            Duration::from_secs(5),
            |n| {
                dropped(n, "oversize") == 1
                    && dropped(n, "unlocated") == 1
                    && dropped(n, "undecodable") >= 4
            },
        )
        .await;
        assert_eq!(dropped(&nodes, "oversize"), 1, "{nodes:?}");
        // The bytes, the mismatch, the unknown key and the NaN.
        assert_eq!(dropped(&nodes, "undecodable"), 4, "{nodes:?}");
        assert_eq!(dropped(&nodes, "unlocated"), 1, "{nodes:?}");

        // Node 4 floods: 50 000 target paths as fast as zenoh takes them. Node 2, sending its
        // usual 20 a second meanwhile, is still heard, and queries are still answered.
        let heard = |n: &[(String, Value)], id: u64| -> u64 {
            n.first().map_or(0, |(_, j)| {
                j["nodes"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .find(|x| x["id"].as_u64() == Some(id))
                    .map_or(0, |x| x["target_paths"].as_u64().unwrap_or(0))
            })
        };
        let before = heard(&nodes, 2);
        let flooder = zenoh::open(client_config(port)).await.unwrap();
        let flood = tokio::spawn(async move {
            let body = mesh::encode(&tp(t, 4, 1, 2.0)).unwrap();
            let k = Key::TargetPath {
                site: site(),
                device: DeviceId(4),
                tx: DeviceId(1),
            }
            .to_string();
            for _ in 0..50_000 {
                flooder.put(&k, body.clone()).await.unwrap();
            }
            flooder.close().await.unwrap();
        });
        for i in 0..40 {
            let m = tp(t + f64::from(i) * 0.05, 2, 1, 2.0);
            put(&session, &key(2, 1), mesh::encode(&m).unwrap()).await;
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let asked = Instant::now();
        let during = get(&session, "cirrus/home/state/nodes").await;
        assert!(!during.is_empty(), "state/nodes answered during the flood");
        println!(
            "state/nodes answered in {:?} during the flood",
            asked.elapsed()
        );
        flood.await.unwrap();
        let after = get_until(
            &session,
            "cirrus/home/state/nodes",
            Duration::from_secs(10),
            |n| heard(n, 2) >= before + 40,
        )
        .await;
        let flooded = heard(&after, 4);
        println!(
            "flood: {flooded} of 50000 taken, {} dropped on overflow; node 2: {} of 40",
            dropped(&after, "overflow"),
            heard(&after, 2) - before
        );
        assert_eq!(heard(&after, 2) - before, 40, "node 2 was starved");
        session.close().await.unwrap();
        service.stop().await;
    });
}

#[test]
fn two_services_split_the_sites_between_them_by_configuration() {
    // Two fusion-service processes, one per site, on one zenoh network: each takes only its
    // site's keys (`cirrus/<site>/node/**`) and answers only its site's state.
    let (pn, ps) = (free_port(), free_port());
    let spawn = |site: &str, port: u16| {
        Running(
            Command::new(env!("CARGO_BIN_EXE_fusion-service"))
                .args(["run", "--site", site])
                .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
                .env("RUST_LOG", "warn")
                .spawn()
                .unwrap(),
        )
    };
    let north = spawn("north", pn);
    let south = spawn("south", ps);
    runtime().block_on(async {
        listening(pn).await;
        listening(ps).await;
        let mut c = client_config(pn);
        c.insert_json5(
            "connect/endpoints",
            &format!(r#"["tcp/127.0.0.1:{pn}", "tcp/127.0.0.1:{ps}"]"#),
        )
        .unwrap();
        let session = zenoh::open(c).await.unwrap();
        subscribed(&session, "north").await;
        subscribed(&session, "south").await;
        // The same four radios at each site, the south's room half as big again.
        let scale = |site: &str| if site == "south" { 1.5 } else { 1.0 };
        let mut sent = 0;
        for round in 0..10 {
            for site in ["north", "south"] {
                let name = Name::new(site).unwrap();
                for &(a, pa) in &SQUARE {
                    for &(b, pb) in &SQUARE {
                        if a == b {
                            continue;
                        }
                        #[allow(clippy::cast_possible_truncation)]
                        let r = mesh::Range {
                            t: 1000.0 + f64::from(round) * 0.2,
                            a: DeviceId(a),
                            b: DeviceId(b),
                            range_m: (dist(pa, pb) * scale(site)) as f32,
                            std_m: 0.05,
                        };
                        let key = Key::Range {
                            site: name.clone(),
                            device: DeviceId(a),
                            peer: DeviceId(b),
                        };
                        put(&session, &key, mesh::encode(&r).unwrap()).await;
                        if site == "north" {
                            sent += 1;
                        }
                    }
                }
            }
        }
        let side = |m: &[(String, Value)]| -> Option<f64> {
            let d = m.first()?.1["devices"].as_array()?.clone();
            let at = |id: u64| {
                d.iter()
                    .find(|x| x["id"].as_u64() == Some(id))
                    .map(|x| [x["x"].as_f64().unwrap(), x["y"].as_f64().unwrap()])
            };
            Some(dist(at(1)?, at(2)?))
        };
        let want = dist(SQUARE[0].1, SQUARE[1].1);
        for (site, s) in [("north", 1.0), ("south", 1.5)] {
            let m = get_until(
                &session,
                &format!("cirrus/{site}/state/map"),
                Duration::from_secs(10),
                |m| side(m).is_some(),
            )
            .await;
            assert_eq!(m.len(), 1, "one service answers for {site}: {m:?}");
            let got = side(&m).unwrap();
            assert!((got - want * s).abs() < 0.01, "{site}: side {got} m");
        }
        // Each counted only its own site's ranges: once it has taken in as many as were sent
        // to it (the map can come before the last of them is counted), there are no more.
        let counted = |m: &[(String, Value)]| -> Option<u64> {
            m.first()?.1["nodes"]
                .as_array()?
                .iter()
                .map(|n| n["ranges"].as_u64())
                .sum()
        };
        let nodes = get_until(
            &session,
            "cirrus/north/state/nodes",
            Duration::from_secs(10),
            |m| counted(m).is_some_and(|r| r >= sent),
        )
        .await;
        assert_eq!(counted(&nodes), Some(sent));
        // A query for every site's map gets one answer from each service.
        let all = get(&session, "cirrus/*/state/map").await;
        let mut keys: Vec<&str> = all.iter().map(|(k, _)| k.as_str()).collect();
        keys.sort_unstable();
        assert_eq!(keys, ["cirrus/north/state/map", "cirrus/south/state/map"]);
        session.close().await.unwrap();
    });
    drop((north, south));
}
