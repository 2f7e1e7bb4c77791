//! Faults, with real processes on loopback: an edge node killed (SIGKILL, no goodbye) and
//! restarted while `fusion-service` runs.
//!
//! The edge nodes are this test binary itself, re-run as `faults --edge-node CONFIG` (a
//! harness-less test target, so that a child can be an edge daemon — `cirrus_edge::daemon::run`,
//! what the `edge-node` binary runs — in a process of its own that can be killed);
//! `fusion-service` is the real binary.

// A harness-less test prints its own progress.
#![allow(clippy::print_stdout)]

use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::Value;

mod common;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    if let Some(i) = args.iter().position(|a| a == "--edge-node") {
        edge_node(&args[i + 1]);
        return;
    }
    // `cargo test NAME` passes a filter: run the tests it names (all without one).
    let tests: [(&str, fn()); 2] = [
        (
            "an_edge_node_killed_is_offline_within_3_s_and_taken_back_when_it_returns",
            an_edge_node_killed_is_offline_within_3_s_and_taken_back_when_it_returns,
        ),
        (
            "fusion_service_killed_and_restarted_has_its_map_at_once_and_tracks_again",
            fusion_service_killed_and_restarted_has_its_map_at_once_and_tracks_again,
        ),
    ];
    let filters: Vec<&String> = args[1..].iter().filter(|a| !a.starts_with('-')).collect();
    for (name, test) in tests {
        if filters.is_empty() || filters.iter().any(|f| name.contains(f.as_str())) {
            println!("test {name} ...");
            test();
            println!("test {name} ... ok");
        }
    }
}

/// The body of an edge-node child process: the edge daemon with the configuration `toml`,
/// until the process is killed.
fn edge_node(toml: &str) {
    let config = cirrus_edge::config::Config::from_toml_str(
        toml,
        None,
        &cirrus_edge::config::Overrides::default(),
    )
    .unwrap();
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(cirrus_edge::daemon::run(
        config,
        std::future::pending::<()>(),
    ))
    .unwrap();
}

fn scene() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../edge-node/scenes/four-devices-walker.toml")
}

/// Device `id` of the four-device room, simulated from the shared `start`, publishing to the
/// service on `port`.
fn spawn_node(id: u16, start: f64, port: u16) -> Child {
    let toml = format!(
        "site = \"home\"\ndevice = {id}\nlog = \"warn\"\n\
         [source]\nkind = \"sim\"\nscene = {scene:?}\nstart = {start}\n\
         [filter]\nprofile = \"tracking\"\n\
         [zenoh]\nconnect = [\"tcp/127.0.0.1:{port}\"]\n",
        scene = scene().display().to_string(),
    );
    Command::new(std::env::current_exe().unwrap())
        .args(["--edge-node", &toml])
        .stdout(Stdio::null())
        .spawn()
        .unwrap()
}

/// A fresh scratch directory for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cirrus-faults-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// fusion-service's configuration for the four-device room on `port`, with `extra` keys at
/// the top level; written to `dir`.
fn service_config(dir: &Path, port: u16, extra: &str) -> PathBuf {
    let config = dir.join("fusion.toml");
    std::fs::write(
        &config,
        format!(
            "site = \"home\"\nlog = \"warn\"\n{extra}\n\
             [map]\nreference = {{ surveyed = {{ \"1\" = [0.4, 0.4], \"2\" = [4.6, 0.4], \"3\" = [4.6, 3.6] }} }}\n\
             [floor]\nmin = [0.0, 0.0]\nmax = [5.0, 4.0]\n\
             [zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n"
        ),
    )
    .unwrap();
    config
}

/// The fusion-service binary with `config`, once it listens on `port`.
fn start_service(config: &Path, port: u16) -> Child {
    let service = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
        .args(["run", "--config", config.to_str().unwrap()])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "fusion-service listens"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    service
}

fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// Kill `children`, stop `service` with SIGTERM (it must exit 0), remove `dir`; then re-raise
/// the test's panic, if any.
fn clean_up(
    outcome: std::thread::Result<()>,
    children: Vec<Child>,
    mut service: Child,
    dir: &Path,
) {
    for mut n in children {
        let _ = n.kill();
        let _ = n.wait();
    }
    let _ = Command::new("kill")
        .args(["-TERM", &service.id().to_string()])
        .status();
    let status = service.wait().unwrap();
    let _ = std::fs::remove_dir_all(dir);
    if let Err(e) = outcome {
        std::panic::resume_unwind(e);
    }
    assert!(
        status.success(),
        "fusion-service exits 0 on SIGTERM: {status}"
    );
}

/// A zenoh client of the service on `port`.
fn client(port: u16) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""client""#).unwrap();
    c.insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c
}

/// `state/<what>`'s answer, if any.
async fn state(session: &zenoh::Session, what: &str) -> Option<Value> {
    let replies = session
        .get(format!("cirrus/home/state/{what}"))
        .timeout(Duration::from_secs(1))
        .await
        .ok()?;
    let reply = replies.recv_async().await.ok()?;
    let sample = reply.result().ok()?;
    serde_json::from_slice(&sample.payload().to_bytes()).ok()
}

/// Poll `state/<what>` every 100 ms until `ok` holds; the answer and when, or a panic naming
/// `what_for` after `within`.
async fn until(
    session: &zenoh::Session,
    what: &str,
    within: Duration,
    what_for: &str,
    ok: impl Fn(&Value) -> bool,
) -> (Value, Instant) {
    let t0 = Instant::now();
    let mut last = Value::Null;
    while t0.elapsed() < within {
        if let Some(v) = state(session, what).await {
            if ok(&v) {
                return (v, Instant::now());
            }
            last = v;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    panic!("{what_for}: not within {within:?}; last state/{what}: {last}");
}

/// Node `id`'s entry of a `state/nodes` answer.
fn node(nodes: &Value, id: u64) -> Option<&Value> {
    nodes["nodes"]
        .as_array()?
        .iter()
        .find(|n| n["id"].as_u64() == Some(id))
}

fn online(nodes: &Value, id: u64) -> bool {
    node(nodes, id).is_some_and(|n| n["online"] == true)
}

fn target_paths(nodes: &Value, id: u64) -> u64 {
    node(nodes, id).map_or(0, |n| n["target_paths"].as_u64().unwrap_or(0))
}

/// Poll until a track is present (see `until`); when it was.
async fn tracked(session: &zenoh::Session, within: Duration, what_for: &str) -> Instant {
    until(session, "tracks", within, what_for, |t| {
        present_tracks(t) > 0
    })
    .await
    .1
}

fn present_tracks(tracks: &Value) -> usize {
    tracks["tracks"]
        .as_array()
        .map_or(0, |t| t.iter().filter(|k| k["present"] == true).count())
}

fn an_edge_node_killed_is_offline_within_3_s_and_taken_back_when_it_returns() {
    let dir = scratch("node-killed");
    let port = common::free_port();
    let config = service_config(&dir, port, "");
    let service = start_service(&config, port);
    let start = unix_now();
    let mut nodes: Vec<Child> = (1..=4).map(|id| spawn_node(id, start, port)).collect();
    let rt = common::runtime();
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        rt.block_on(async {
            let session = zenoh::open(client(port)).await.unwrap();
            until(
                &session,
                "nodes",
                Duration::from_secs(30),
                "all four nodes online",
                |n| (1..=4).all(|id| online(n, id) && target_paths(n, id) > 0),
            )
            .await;
            tracked(&session, Duration::from_secs(60), "the walker tracked").await;

            // SIGKILL: the node cannot say goodbye; its liveliness token goes with its link.
            nodes[3].kill().unwrap();
            nodes[3].wait().unwrap();
            let killed = Instant::now();
            let (after, offline_at) = until(
                &session,
                "nodes",
                Duration::from_secs(5),
                "node 4 offline",
                |n| !online(n, 4),
            )
            .await;
            let took = offline_at - killed;
            println!("node 4 offline {:.2} s after SIGKILL", took.as_secs_f64());
            assert!(took < Duration::from_secs(3), "offline after {took:?}");
            assert!((1..=3).all(|id| online(&after, id)), "{after}");

            // The others go on: their target paths keep coming and the walker stays tracked.
            let before: Vec<u64> = (1..=3).map(|id| target_paths(&after, id)).collect();
            tokio::time::sleep(Duration::from_secs(3)).await;
            let (later, _) = until(
                &session,
                "nodes",
                Duration::from_secs(2),
                "state/nodes",
                |_| true,
            )
            .await;
            for (i, id) in (1..=3).enumerate() {
                assert!(
                    target_paths(&later, id) > before[i],
                    "node {id} still heard: {later}"
                );
            }
            assert!(!online(&later, 4), "{later}");
            tracked(
                &session,
                Duration::from_secs(10),
                "the walker still tracked",
            )
            .await;

            // Back: the same node, started again, is online and heard.
            let gone = target_paths(&later, 4);
            nodes[3] = spawn_node(4, start, port);
            let back = Instant::now();
            until(
                &session,
                "nodes",
                Duration::from_secs(20),
                "node 4 back",
                |n| online(n, 4) && target_paths(n, 4) > gone,
            )
            .await;
            println!(
                "node 4 back and heard {:.2} s after restart",
                back.elapsed().as_secs_f64()
            );
            session.close().await.unwrap();
        });
    }));
    clean_up(outcome, nodes, service, &dir);
}

fn fusion_service_killed_and_restarted_has_its_map_at_once_and_tracks_again() {
    let dir = scratch("service-restarted");
    let port = common::free_port();
    let state = dir.join("state");
    let config = service_config(
        &dir,
        port,
        &format!("state_dir = {:?}", state.display().to_string()),
    );
    let mut service = start_service(&config, port);
    let start = unix_now();
    let nodes: Vec<Child> = (1..=4).map(|id| spawn_node(id, start, port)).collect();
    let rt = common::runtime();
    let map_file = state.join("map-home.json");
    let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        rt.block_on(async {
            let session = zenoh::open(client(port)).await.unwrap();
            let (map, _) = until(&session, "map", Duration::from_secs(30), "a map", |m| {
                m["solved"] == true
            })
            .await;
            assert_eq!(map["restored"], false, "{map}");
            tracked(&session, Duration::from_secs(60), "the walker tracked").await;
            session.close().await.unwrap();
            map
        });
        assert!(
            map_file.exists(),
            "the map is kept in {}",
            map_file.display()
        );

        // SIGKILL: nothing is written on the way out; the file is what the last map left.
        service.kill().unwrap();
        service.wait().unwrap();
        let kept: Value =
            serde_json::from_str(&std::fs::read_to_string(&map_file).unwrap()).unwrap();
        let restarted = Instant::now();
        service = start_service(&config, port);
        rt.block_on(async {
            let session = zenoh::open(client(port)).await.unwrap();
            // The first answer already has the map, from the file: no range has been solved.
            let (map, at) = until(
                &session,
                "map",
                Duration::from_secs(5),
                "the map back",
                |m| m["solved"] == true,
            )
            .await;
            println!(
                "map back {:.2} s after the restart, restored = {}",
                (at - restarted).as_secs_f64(),
                map["restored"]
            );
            assert_eq!(map["restored"], true, "{map}");
            assert!(at - restarted < Duration::from_secs(2));
            let xy = |m: &Value| -> Vec<(u64, f64, f64)> {
                m["devices"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|d| {
                        (
                            d["id"].as_u64().unwrap(),
                            d["x"].as_f64().unwrap(),
                            d["y"].as_f64().unwrap(),
                        )
                    })
                    .collect()
            };
            // It is the map the file kept.
            assert_eq!(xy(&map), xy(&kept));
            assert_eq!(xy(&map).len(), 4);
            let again = tracked(
                &session,
                Duration::from_secs(30),
                "the walker tracked again",
            )
            .await;
            println!(
                "walker tracked again {:.2} s after the restart",
                (again - restarted).as_secs_f64()
            );
            // The ranges solve again and replace the kept map.
            until(
                &session,
                "map",
                Duration::from_secs(30),
                "a new solution",
                |m| m["restored"] == false,
            )
            .await;
            session.close().await.unwrap();
        });
    }));
    clean_up(outcome, nodes, service, &dir);
}
