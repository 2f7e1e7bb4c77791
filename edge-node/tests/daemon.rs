//! The `edge-node run` daemon end to end: a replayed capture reaches an in-process zenoh
//! subscriber on the documented keys; status answers queries; liveliness tokens exist; the
//! serial source survives garbage and an unplugged radio; bad configuration and SIGTERM exit as
//! documented.

use std::io::Write;
use std::net::TcpListener;
use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cirrus_edge::config::{Config, Overrides};
use cirrus_edge::daemon::sources::{self, LinkCounters, Reading};
use cirrus_edge::sim::{Scene, Simulator};
use cirrus_protocol::capture::{CaptureDevice, CaptureWriter, Header, Record};
use cirrus_protocol::frame;
use cirrus_protocol::keyspace::Key;
use cirrus_protocol::link::{LinkMessage, Odometry};
use cirrus_protocol::mesh::{self, NodeStatus, TargetPath};
use cirrus_protocol::{DeviceId, Name};

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cirrus-daemon-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A 12 s capture of the simulated four-device room, made once per test process (tests run in
/// parallel: a lazily written file could be read half-written).
fn sim_capture() -> PathBuf {
    static CAPTURE: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    CAPTURE.get_or_init(|| make_sim_capture(12.0)).clone()
}

fn make_sim_capture(seconds: f64) -> PathBuf {
    let path = scratch(&format!("room-{seconds}.jsonl"));
    let scene_path =
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/four-devices-walker.toml");
    let scene = Scene::from_toml_str(&std::fs::read_to_string(scene_path).unwrap()).unwrap();
    let header = Header {
        site: Name::new("home").unwrap(),
        radio: "dw1000".into(),
        sample_period_ns: cirrus_protocol::DW1000_SAMPLE_PERIOD_NS,
        preamble_symbols: 128,
        devices: scene
            .devices
            .iter()
            .map(|d| CaptureDevice {
                id: DeviceId(d.id),
                pos: None,
                attitude: None,
            })
            .collect(),
    };
    let (mut w, mut text) = CaptureWriter::new(&header).unwrap();
    text.push('\n');
    let mut sim = Simulator::new(scene).unwrap();
    sim.run_until(seconds, &mut |e| {
        let Some(r) = e.into_record() else { return };
        text.push_str(&w.record(&r).unwrap());
        text.push('\n');
    });
    std::fs::write(&path, text).unwrap();
    path
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
}

/// Wait until something accepts TCP connections on `port` (the node listens), at most 10 s.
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

/// A node running in-process.
struct Node {
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<(), cirrus_edge::daemon::DaemonError>>,
}

impl Node {
    /// Start a node from `toml` (listening on `port`) and wait until it listens.
    async fn start(toml: &str, port: u16) -> Node {
        let config = Config::from_toml_str(toml, None, &Overrides::default()).unwrap();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(cirrus_edge::daemon::run(config, async {
            let _ = stop_rx.await;
        }));
        listening(port).await;
        Node { stop, task }
    }

    /// Stop it; how long that took.
    async fn stop(self) -> Duration {
        let t0 = Instant::now();
        self.stop.send(()).unwrap();
        tokio::time::timeout(Duration::from_secs(2), self.task)
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        t0.elapsed()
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
    c
}

#[test]
fn replay_reaches_a_subscriber_on_the_documented_keys() {
    let capture = sim_capture();
    let port = free_port();
    let toml = format!(
        "site = \"home\"\ndevice = 2\nstatus_interval_s = 0.5\n[source]\nkind = \"replay\"\ncapture = \"{}\"\nspeed = 4.0\n\
         [filter]\nwarmup = 300\n[zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n",
        capture.display()
    );
    runtime().block_on(async {
        let node = Node::start(&toml, port).await;
        let session = zenoh::open(client_config(port)).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let _sub = session
            .declare_subscriber("cirrus/home/node/**")
            .callback(move |s| {
                let _ = tx.send((
                    s.key_expr().to_string(),
                    s.payload().to_bytes().to_vec(),
                    s.encoding().to_string(),
                ));
            })
            .await
            .unwrap();
        let (mut tps, mut ranges, mut statuses) = (0, 0, 0);
        let deadline = Instant::now() + Duration::from_secs(20);
        while (tps < 20 || ranges < 5 || statuses < 1) && Instant::now() < deadline {
            let Ok(Some((key, payload, encoding))) =
                tokio::time::timeout(Duration::from_secs(5), rx.recv()).await
            else {
                break;
            };
            match key.parse::<Key>().unwrap() {
                Key::TargetPath { site, device, tx } => {
                    assert_eq!((site.as_str(), device), ("home", DeviceId(2)));
                    let tp: TargetPath = mesh::decode(&payload).unwrap();
                    assert_eq!((tp.rx, tp.tx), (device, tx));
                    assert!((-4.0..36.1).contains(&tp.delay_ns));
                    tps += 1;
                }
                Key::Range { device, peer, .. } => {
                    let r: mesh::Range = mesh::decode(&payload).unwrap();
                    assert_eq!((r.a, r.b), (device, peer));
                    assert_eq!(device, DeviceId(2), "only this node's ranges");
                    assert!((1.0..8.0).contains(&r.range_m), "{}", r.range_m);
                    ranges += 1;
                }
                Key::Status { device, .. } => {
                    assert_eq!(encoding, "application/json");
                    let st: NodeStatus = mesh::from_json(&payload).unwrap();
                    assert_eq!(st.device, device);
                    statuses += 1;
                }
                other => panic!("unexpected key {other}"),
            }
        }
        assert!(
            tps >= 20 && ranges >= 5 && statuses >= 1,
            "tp {tps}, ranges {ranges}, status {statuses}"
        );
        // The status answers queries, as JSON.
        let replies = session.get("cirrus/home/node/2/status").await.unwrap();
        let reply = tokio::time::timeout(Duration::from_secs(5), replies.recv_async())
            .await
            .unwrap()
            .unwrap();
        let sample = reply.result().unwrap();
        let st: NodeStatus = mesh::from_json(&sample.payload().to_bytes()).unwrap();
        assert!(st.cirs > 0 && st.detections > 0, "{st:?}");
        assert_eq!(st.zenoh.mode, "peer");
        // The liveliness token is there.
        let alive = session
            .liveliness()
            .get("cirrus/home/node/*/alive")
            .await
            .unwrap();
        let token = tokio::time::timeout(Duration::from_secs(5), alive.recv_async())
            .await
            .unwrap()
            .unwrap();
        assert_eq!(
            token.result().unwrap().key_expr().as_str(),
            "cirrus/home/node/2/alive"
        );
        // Shutdown is prompt.
        let took = node.stop().await;
        assert!(took < Duration::from_secs(1), "{took:?}");
        session.close().await.unwrap();
    });
}

#[test]
fn serial_source_survives_garbage_and_an_unplugged_radio() {
    use serialport::TTYPort;
    // The daemon opens the radio through a symlink, as through /dev/serial/by-id/…; unplugging
    // removes the pseudo-terminal, plugging in makes a new one the link points to.
    let link = scratch("radio");
    let plug = |link: &PathBuf| {
        let (master, slave) = TTYPort::pair().unwrap();
        let name = serialport::SerialPort::name(&slave).unwrap();
        drop(slave);
        let _ = std::fs::remove_file(link);
        std::os::unix::fs::symlink(&name, link).unwrap();
        master
    };
    let msg = |i: u16| {
        LinkMessage::Odometry(Odometry {
            device: DeviceId(9),
            dp_m: f32::from(i),
            dtheta_rad: 0.0,
            interval_us: 15_000,
        })
    };
    let mut master = plug(&link);
    let (tx, mut rx) = tokio::sync::mpsc::channel(1024);
    let stop = Arc::new(AtomicBool::new(false));
    let counters = Arc::new(LinkCounters::default());
    let source = {
        let (port, stop, counters) = (link.display().to_string(), stop.clone(), counters.clone());
        std::thread::spawn(move || sources::serial(port, 115_200, tx, stop, counters))
    };
    let wait_for = |rx: &mut tokio::sync::mpsc::Receiver<Reading>, n: usize| {
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(10);
        while got.len() < n && Instant::now() < deadline {
            match rx.try_recv() {
                Ok(Reading::Link { msg, .. }) => got.push(*msg),
                Ok(_) => {}
                Err(_) => std::thread::sleep(Duration::from_millis(10)),
            }
        }
        got
    };
    // Wait until the source has the port open, then write.
    let until = |what: &str, cond: &dyn Fn() -> bool| {
        let deadline = Instant::now() + Duration::from_secs(10);
        while !cond() {
            assert!(Instant::now() < deadline, "timed out waiting for {what}");
            std::thread::sleep(Duration::from_millis(5));
        }
    };
    until("the port to open", &|| {
        counters.connected.load(Ordering::Relaxed)
    });
    for i in 0..10 {
        master
            .write_all(&frame::to_frame(&msg(i)).unwrap())
            .unwrap();
        // Line noise between frames.
        master
            .write_all(&[0x13, 0x37, 0x00, 0xff, 0xfe, 0x00])
            .unwrap();
    }
    master.flush().unwrap();
    let first = wait_for(&mut rx, 10);
    assert_eq!(first, (0..10).map(msg).collect::<Vec<_>>());
    // Unplug: the pseudo-terminal disappears; the source notices and retries.
    drop(master);
    until("the loss to be noticed", &|| {
        !counters.connected.load(Ordering::Relaxed)
    });
    // Plug in again: a new pseudo-terminal behind the same link.
    let mut master = plug(&link);
    until("the reconnect", &|| {
        counters.connected.load(Ordering::Relaxed)
    });
    assert_eq!(counters.reconnects.load(Ordering::Relaxed), 1);
    for i in 10..15 {
        master
            .write_all(&frame::to_frame(&msg(i)).unwrap())
            .unwrap();
    }
    master.flush().unwrap();
    let second = wait_for(&mut rx, 5);
    assert_eq!(second, (10..15).map(msg).collect::<Vec<_>>());
    assert_eq!(counters.frames.load(Ordering::Relaxed), 15);
    // Each noise burst is two bad frames (COBS, then too short).
    assert!(
        counters.errors.load(Ordering::Relaxed) >= 10,
        "{}",
        counters.errors.load(Ordering::Relaxed)
    );
    stop.store(true, Ordering::Relaxed);
    drop(rx);
    source.join().unwrap();
}

#[test]
fn bad_configuration_exits_64_naming_key_and_file() {
    let cfg = scratch("bad.toml");
    std::fs::write(&cfg, "site = \"home\"\ndevice = 2\n[source]\nkind = \"replay\"\ncapture = \"x.jsonl\"\nspeed = \"fast\"\n").unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_edge-node"))
        .args(["run", "--config", cfg.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(64));
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("source.speed") && e.contains("bad.toml"), "{e}");
    let out = Command::new(env!("CARGO_BIN_EXE_edge-node"))
        .args(["run", "--site", "home"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(64));
    assert!(String::from_utf8_lossy(&out.stderr).contains("device"));
}

#[test]
fn sigterm_exits_0_within_a_second() {
    let capture = sim_capture();
    let port = free_port();
    let mut child = Command::new(env!("CARGO_BIN_EXE_edge-node"))
        .args([
            "run",
            "--site",
            "home",
            "--device",
            "1",
            "--source",
            "replay",
            "--capture",
            capture.to_str().unwrap(),
        ])
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
        .env("RUST_LOG", "warn")
        .spawn()
        .unwrap();
    // Wait until it listens (a connection succeeds), then ask it to stop.
    let deadline = Instant::now() + Duration::from_secs(10);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    let t0 = Instant::now();
    let status = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let code = loop {
        if let Some(s) = child.try_wait().unwrap() {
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

/// Run a node from `toml` in-process; collect the keys published under `cirrus/home/node/**`
/// until `enough` says so (or 20 s pass); stop the node.
fn keys_published(
    toml: &str,
    port: u16,
    enough: impl Fn(&std::collections::BTreeSet<String>) -> bool,
) -> std::collections::BTreeSet<String> {
    runtime().block_on(async {
        let node = Node::start(toml, port).await;
        let session = zenoh::open(client_config(port)).await.unwrap();
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let _sub = session
            .declare_subscriber("cirrus/home/node/**")
            .callback(move |s| {
                let _ = tx.send(s.key_expr().to_string());
            })
            .await
            .unwrap();
        let mut keys = std::collections::BTreeSet::new();
        let deadline = Instant::now() + Duration::from_secs(20);
        while !enough(&keys) && Instant::now() < deadline {
            if let Ok(Some(k)) = tokio::time::timeout(Duration::from_secs(5), rx.recv()).await {
                keys.insert(k);
            }
        }
        node.stop().await;
        session.close().await.unwrap();
        keys
    })
}

#[test]
fn one_process_replays_a_whole_network() {
    let capture = sim_capture();
    let port = free_port();
    let recording = scratch("recording.jsonl");
    let _ = std::fs::remove_file(&recording);
    let toml = format!(
        "site = \"home\"\ndevice = 1\n[source]\nkind = \"replay\"\ncapture = \"{}\"\nspeed = \"max\"\nall_devices = true\n\
         [filter]\nwarmup = 300\n[zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n[record]\npath = \"{}\"\n",
        capture.display(),
        recording.display()
    );
    let receivers = |keys: &std::collections::BTreeSet<String>| {
        keys.iter()
            .filter(|k| k.contains("/tp/"))
            .map(|k| k.split('/').nth(3).unwrap_or("").to_string())
            .collect::<std::collections::BTreeSet<_>>()
    };
    let keys = keys_published(&toml, port, |k| receivers(k).len() >= 4);
    assert_eq!(
        receivers(&keys).len(),
        4,
        "target paths from every receiver: {keys:?}"
    );
}

#[test]
fn a_simulated_tag_publishes_cir_windows_and_odometry() {
    let scene = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/vacuum-tag.toml");
    let port = free_port();
    let toml = format!(
        "site = \"home\"\ndevice = 9\nrole = \"tag\"\n[source]\nkind = \"sim\"\nscene = \"{}\"\nall_devices = true\n\
         [zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n",
        scene.display()
    );
    let want = [
        "cirrus/home/node/9/odom",
        "cirrus/home/node/9/cir/1",
        "cirrus/home/node/1/range/9",
    ];
    let keys = keys_published(&toml, port, |k| want.iter().all(|w| k.contains(*w)));
    for w in want {
        assert!(keys.contains(w), "{w} missing from {keys:?}");
    }
    // The tag is not run through the radar filter.
    assert!(!keys.iter().any(|k| k.starts_with("cirrus/home/node/9/tp/")));
}

#[test]
fn a_node_serves_over_mutual_tls() {
    let tls = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/tls");
    let capture = sim_capture();
    let port = free_port();
    let toml = format!(
        "site = \"home\"\ndevice = 3\nstatus_interval_s = 0.3\n[source]\nkind = \"replay\"\ncapture = \"{}\"\n\
         [zenoh]\nlisten = [\"tls/127.0.0.1:{port}\"]\n[zenoh.tls]\nroot_ca = \"{t}/ca.pem\"\ncert = \"{t}/node.pem\"\nkey = \"{t}/node.key\"\n",
        capture.display(),
        t = tls.display()
    );
    runtime().block_on(async {
        let node = Node::start(&toml, port).await;
        let mut c = zenoh::Config::default();
        let p = |f: &str| format!("\"{}\"", tls.join(f).display());
        c.insert_json5("mode", r#""peer""#).unwrap();
        c.insert_json5("listen/endpoints", "[]").unwrap();
        c.insert_json5("connect/endpoints", &format!(r#"["tls/localhost:{port}"]"#))
            .unwrap();
        c.insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        c.insert_json5("transport/link/tls/root_ca_certificate", &p("ca.pem"))
            .unwrap();
        c.insert_json5("transport/link/tls/connect_certificate", &p("node.pem"))
            .unwrap();
        c.insert_json5("transport/link/tls/connect_private_key", &p("node.key"))
            .unwrap();
        c.insert_json5("transport/link/tls/enable_mtls", "true")
            .unwrap();
        let session = zenoh::open(c).await.unwrap();
        let replies = session.get("cirrus/home/node/3/status").await.unwrap();
        let reply = tokio::time::timeout(Duration::from_secs(5), replies.recv_async())
            .await
            .unwrap()
            .unwrap();
        let st: NodeStatus =
            mesh::from_json(&reply.result().unwrap().payload().to_bytes()).unwrap();
        assert_eq!(st.device, DeviceId(3));
        assert_eq!(st.zenoh.peers, 1, "the TLS client is connected");
        node.stop().await;
        session.close().await.unwrap();
    });
}

#[test]
fn replay_paces_and_loops() {
    use cirrus_edge::daemon::sources::Devices;
    // A 2 s capture: 4 frames per second from device 1 to device 2.
    let path = scratch("loop.jsonl");
    let header = Header {
        site: Name::new("home").unwrap(),
        radio: "dw1000".into(),
        sample_period_ns: cirrus_protocol::DW1000_SAMPLE_PERIOD_NS,
        preamble_symbols: 128,
        devices: vec![
            CaptureDevice {
                id: DeviceId(1),
                pos: None,
                attitude: None,
            },
            CaptureDevice {
                id: DeviceId(2),
                pos: None,
                attitude: None,
            },
        ],
    };
    let (mut w, mut text) = CaptureWriter::new(&header).unwrap();
    text.push('\n');
    for k in 0..8 {
        let r = Record::Range(cirrus_protocol::capture::RangeRecord {
            t: 100.0 + f64::from(k) * 0.25,
            a: DeviceId(1),
            b: DeviceId(2),
            range_m: 3.0,
        });
        text.push_str(&w.record(&r).unwrap());
        text.push('\n');
    }
    std::fs::write(&path, text).unwrap();
    let times = |speed: Option<f64>, looping: bool, want: usize| {
        let (tx, mut rx) = tokio::sync::mpsc::channel(64);
        let stop = Arc::new(AtomicBool::new(false));
        let worker = {
            let (path, stop) = (path.clone(), stop.clone());
            std::thread::spawn(move || {
                sources::replay(path, speed, looping, Devices::All, 1000.0, tx, stop)
            })
        };
        let t0 = Instant::now();
        let mut got = Vec::new();
        while got.len() < want {
            match rx.blocking_recv() {
                Some(Reading::Record(Record::Range(r))) => {
                    got.push((r.t, t0.elapsed().as_secs_f64()))
                }
                Some(Reading::Finished) | None => break,
                Some(_) => {}
            }
        }
        stop.store(true, Ordering::Relaxed);
        drop(rx);
        worker.join().unwrap();
        got
    };
    // Once, as fast as possible: the capture's times moved to start at 1000.
    let once = times(None, false, 100);
    assert_eq!(
        once.iter().map(|x| x.0).collect::<Vec<_>>(),
        (0..8)
            .map(|k| 1000.0 + f64::from(k) * 0.25)
            .collect::<Vec<_>>()
    );
    // Looping: the second pass follows the first's last record after 1 s, times keep rising.
    let looped = times(None, true, 20);
    assert_eq!(looped.len(), 20);
    assert!(
        (looped[8].0 - (looped[7].0 + 1.0)).abs() < 1e-9,
        "{:?}",
        &looped[6..10]
    );
    assert!(looped.windows(2).all(|w| w[1].0 > w[0].0));
    // At 4× the recorded pace, 1.75 s of capture take ≈ 0.44 s.
    let paced = times(Some(4.0), false, 100);
    let wall = paced.last().unwrap().1 - paced[0].1;
    assert!((0.35..0.8).contains(&wall), "{wall} s");
}
