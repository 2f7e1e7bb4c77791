//! Load: many sites at the thesis' rate through one zenoh router on loopback, each site served
//! by its own fusion daemon (`cirrus_fusion::daemon::run`, what `fusion-service run` runs, in
//! client mode), against zenoh's own throughput for the same payload on this machine:
//! `cargo bench -p cirrus-fusion --bench load` (about a minute; `-- --sites 1,2,4` picks the
//! site counts).
//!
//! Each site is a four-radio room with one person walking a circle: its map from ranges first,
//! then target paths of every channel at the thesis' rate (4 radios × 3 peers × 188 CIRs/s,
//! about two thirds with a target path: 1 500 per second) for `SECONDS`, stamped with the wall
//! clock. Measured per run: target paths sent and taken by the services (`state/nodes`), so
//! lost; the sustained rate; and track latency, from the wall-clock instant a track's time
//! names to its arrival at a subscriber (a track is published when the message clock crosses a
//! 0.1 s boundary, so this is how long the target path that crossed it took through zenoh and
//! the core, plus publishing).

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]

use std::net::TcpListener;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use cirrus_fusion::config::{Config, Overrides};
use cirrus_fusion::thesis_tracker::excess_delay_ns;
use cirrus_protocol::keyspace::Key;
use cirrus_protocol::mesh::{self, TargetPath, TpQuality, Track};
use cirrus_protocol::{DeviceId, Name};

const SECONDS: f64 = 8.0;
/// Target paths per second and site: 4 radios × 3 peers × 188 Hz × 2/3.
const RATE: f64 = 1500.0;
const RADIOS: [(u16, [f64; 2]); 4] = [
    (1, [0.4, 0.4]),
    (2, [4.6, 0.4]),
    (3, [4.6, 3.6]),
    (4, [0.4, 3.6]),
];

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("a tokio runtime")
}

fn client(port: u16) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""client""#).expect("mode");
    c.insert_json5("connect/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .expect("endpoints");
    c.insert_json5("scouting/multicast/enabled", "false")
        .expect("scouting");
    c
}

fn router(port: u16) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""router""#).expect("mode");
    c.insert_json5("listen/endpoints", &format!(r#"["tcp/127.0.0.1:{port}"]"#))
        .expect("endpoints");
    c.insert_json5("scouting/multicast/enabled", "false")
        .expect("scouting");
    c
}

/// `state/nodes` of `site`: target paths taken, summed over its nodes.
async fn taken(session: &zenoh::Session, site: &str) -> u64 {
    let Ok(replies) = session
        .get(format!("cirrus/{site}/state/nodes"))
        .timeout(Duration::from_secs(2))
        .await
    else {
        return 0;
    };
    let Ok(reply) = replies.recv_async().await else {
        return 0;
    };
    let Ok(sample) = reply.result() else {
        return 0;
    };
    let v: serde_json::Value =
        serde_json::from_slice(&sample.payload().to_bytes()).unwrap_or_default();
    v["nodes"].as_array().map_or(0, |n| {
        n.iter()
            .map(|x| x["target_paths"].as_u64().unwrap_or(0))
            .sum()
    })
}

/// Ranges of the square from both ends, enough for a map, stamped from `t0`.
async fn map_ranges(session: &zenoh::Session, site: &Name, t0: f64) {
    let mut t = t0;
    for _ in 0..10 {
        for &(a, pa) in &RADIOS {
            for &(b, pb) in &RADIOS {
                if a == b {
                    continue;
                }
                #[allow(clippy::cast_possible_truncation)]
                let r = mesh::Range {
                    t,
                    a: DeviceId(a),
                    b: DeviceId(b),
                    range_m: (pa[0] - pb[0]).hypot(pa[1] - pb[1]) as f32,
                    std_m: 0.05,
                };
                let key = Key::Range {
                    site: site.clone(),
                    device: DeviceId(a),
                    peer: DeviceId(b),
                };
                let _ = session
                    .put(key.to_string(), mesh::encode(&r).expect("a valid range"))
                    .await;
                t += 0.001;
            }
        }
    }
}

/// One run: `sites` sites; prints its line.
#[allow(clippy::too_many_lines)]
fn run(sites: usize) {
    let port = free_port();
    let rt = runtime();
    rt.block_on(async move {
        let hub = zenoh::open(router(port)).await.expect("the router");
        let names: Vec<Name> = (0..sites)
            .map(|i| Name::new(format!("site{i}")).expect("a site name"))
            .collect();
        let mut stops = Vec::new();
        let mut services = Vec::new();
        for site in &names {
            let config = Config::from_toml_str(
                &format!(
                    "site = \"{site}\"\nlog = \"warn\"\n\
                     [map]\nreference = {{ surveyed = {{ \"1\" = [0.4, 0.4], \"2\" = [4.6, 0.4], \"3\" = [4.6, 3.6] }} }}\n\
                     [floor]\nmin = [0.0, 0.0]\nmax = [5.0, 4.0]\n\
                     [zenoh]\nmode = \"client\"\nconnect = [\"tcp/127.0.0.1:{port}\"]\n"
                ),
                None,
                &Overrides::default(),
            )
            .expect("a valid configuration");
            let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
            stops.push(stop);
            services.push(tokio::spawn(cirrus_fusion::daemon::run(config, async {
                let _ = stop_rx.await;
            })));
        }
        let nodes = zenoh::open(client(port)).await.expect("the nodes' session");
        let reader = zenoh::open(client(port)).await.expect("the reader's session");
        // Wait until every service answers.
        for site in &names {
            let t0 = Instant::now();
            while reader
                .get(format!("cirrus/{site}/state/nodes"))
                .timeout(Duration::from_millis(500))
                .await
                .ok()
                .and_then(|r| r.recv().ok())
                .is_none()
            {
                assert!(t0.elapsed() < Duration::from_secs(20), "{site} answers");
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
        }
        let latencies: Arc<Mutex<Vec<f64>>> = Arc::default();
        let tracks = Arc::new(AtomicU64::new(0));
        let (l2, t2) = (latencies.clone(), tracks.clone());
        let _sub = reader
            .declare_subscriber("cirrus/*/track/*")
            .callback(move |s| {
                let now = unix_now();
                if let Ok(track) = mesh::from_json::<Track>(&s.payload().to_bytes()) {
                    t2.fetch_add(1, Ordering::Relaxed);
                    if let Ok(mut l) = l2.lock() {
                        l.push((now - track.t) * 1e3);
                    }
                }
            })
            .await
            .expect("a track subscriber");
        let t_map = unix_now();
        for site in &names {
            map_ranges(&nodes, site, t_map).await;
        }
        tokio::time::sleep(Duration::from_secs(2)).await;
        if let Ok(mut l) = latencies.lock() {
            l.clear();
        }

        // Target paths in real time: every 10 ms, each site's share of its rate.
        let quality = TpQuality {
            segments: 5,
            peak: 10.0,
        };
        let channels: Vec<(u16, [f64; 2], u16, [f64; 2])> = RADIOS
            .iter()
            .flat_map(|&(rx, prx)| {
                RADIOS
                    .iter()
                    .filter(move |(tx, _)| *tx != rx)
                    .map(move |&(tx, ptx)| (rx, prx, tx, ptx))
            })
            .collect();
        let keys: Vec<Vec<String>> = names
            .iter()
            .map(|site| {
                channels
                    .iter()
                    .map(|&(rx, _, tx, _)| {
                        Key::TargetPath {
                            site: site.clone(),
                            device: DeviceId(rx),
                            tx: DeviceId(tx),
                        }
                        .to_string()
                    })
                    .collect()
            })
            .collect();
        let before: Vec<u64> = {
            let mut v = Vec::new();
            for site in &names {
                v.push(taken(&reader, site.as_str()).await);
            }
            v
        };
        let started = Instant::now();
        let mut sent = 0u64;
        let mut owed = 0.0;
        let mut k = 0usize;
        let mut tick = tokio::time::interval(Duration::from_millis(10));
        while started.elapsed().as_secs_f64() < SECONDS {
            tick.tick().await;
            owed += RATE * 0.01;
            #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
            let n = owed.floor() as usize;
            owed -= n as f64;
            for _ in 0..n {
                let t = unix_now();
                let w = t * 0.5;
                let person = [2.5 + 1.2 * w.cos(), 2.0 + 1.2 * w.sin()];
                let (rx, prx, tx, ptx) = channels[k % channels.len()];
                #[allow(clippy::cast_possible_truncation)]
                let tp = TargetPath {
                    t,
                    rx: DeviceId(rx),
                    tx: DeviceId(tx),
                    delay_ns: excess_delay_ns(ptx, prx, person) as f32,
                    quality,
                };
                let body = mesh::encode(&tp).expect("a valid target path");
                for site_keys in &keys {
                    let _ = nodes.put(&site_keys[k % channels.len()], body.clone()).await;
                    sent += 1;
                }
                k += 1;
            }
        }
        let elapsed = started.elapsed().as_secs_f64();
        tokio::time::sleep(Duration::from_millis(500)).await;
        let mut got = 0;
        for (site, b) in names.iter().zip(&before) {
            got += taken(&reader, site.as_str()).await - b;
        }
        let mut l = latencies.lock().map(|l| l.clone()).unwrap_or_default();
        l.sort_by(f64::total_cmp);
        println!(
            "| {sites} | {:.0} | {got} of {sent} ({} lost) | {} | {:.2} | {:.2} | {:.2} |",
            got as f64 / elapsed,
            sent - got.min(sent),
            l.len(),
            percentile(&l, 0.5),
            percentile(&l, 0.99),
            l.last().copied().unwrap_or(f64::NAN),
        );
        for s in stops {
            let _ = s.send(());
        }
        for s in services {
            let _ = s.await;
        }
        let _ = nodes.close().await;
        let _ = reader.close().await;
        let _ = hub.close().await;
    });
}

/// zenoh alone: a client putting `bytes`-byte payloads as fast as it can through the router to
/// a client subscriber for `seconds`; messages received per second.
fn zenoh_alone(bytes: usize, seconds: f64) -> f64 {
    let port = free_port();
    let rt = runtime();
    rt.block_on(async move {
        let hub = zenoh::open(router(port)).await.expect("the router");
        let publisher_session = zenoh::open(client(port)).await.expect("a publisher");
        let subscriber_session = zenoh::open(client(port)).await.expect("a subscriber");
        let got = Arc::new(AtomicU64::new(0));
        let g2 = got.clone();
        let _sub = subscriber_session
            .declare_subscriber("cirrus/bench/node/1/tp/2")
            .callback(move |_| {
                g2.fetch_add(1, Ordering::Relaxed);
            })
            .await
            .expect("a subscriber");
        let publisher = publisher_session
            .declare_publisher("cirrus/bench/node/1/tp/2")
            .await
            .expect("a publisher");
        while !publisher
            .matching_status()
            .await
            .map(|m| m.matching())
            .unwrap_or(false)
        {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        let payload = vec![7u8; bytes];
        let started = Instant::now();
        let mut sent = 0u64;
        while started.elapsed().as_secs_f64() < seconds {
            let _ = publisher.put(payload.clone()).await;
            sent += 1;
        }
        let elapsed = started.elapsed().as_secs_f64();
        tokio::time::sleep(Duration::from_millis(500)).await;
        let received = got.load(Ordering::Relaxed);
        let _ = publisher_session.close().await;
        let _ = subscriber_session.close().await;
        let _ = hub.close().await;
        println!("zenoh alone, {bytes}-byte payloads: {sent} sent, {received} received");
        received as f64 / elapsed
    })
}

fn main() {
    let quick = !std::env::args().any(|a| a == "--bench");
    let sites: Vec<usize> = std::env::args()
        .skip_while(|a| a != "--sites")
        .nth(1)
        .map_or_else(
            || if quick { vec![1] } else { vec![1, 2, 4, 8] },
            |s| s.split(',').filter_map(|x| x.parse().ok()).collect(),
        );
    let size = mesh::encode(&TargetPath {
        t: 1.0,
        rx: DeviceId(1),
        tx: DeviceId(2),
        delay_ns: 1.0,
        quality: TpQuality {
            segments: 5,
            peak: 10.0,
        },
    })
    .map_or(0, |b| b.len());
    println!(
        "{SECONDS} s of target paths at {RATE}/s per site (4 radios, one walker), one fusion daemon per site, all through one zenoh router on loopback; latency from the instant a track names to its arrival, ms"
    );
    println!("| sites | taken/s | target paths taken | tracks | latency p50 | p99 | max |");
    println!("|---|---|---|---|---|---|---|");
    for &n in &sites {
        run(n);
    }
    let alone = zenoh_alone(size, if quick { 1.0 } else { 5.0 });
    println!(
        "zenoh's own throughput for {size}-byte payloads through the router: {alone:.0} messages/s"
    );
}
