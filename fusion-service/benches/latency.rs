//! Latency from a CIR entering the edge node to the track it causes leaving fusion-service,
//! over zenoh on loopback (multicast scouting off): `cargo bench -p cirrus-fusion --bench
//! latency`.
//!
//! The four-device living room is simulated and its records are fed in real time to an edge
//! `NodeCore` whose publications go out on a zenoh session, as `edge-node run` does; the fusion
//! daemon (`cirrus_fusion::daemon::run`, what `fusion-service run` runs) listens on loopback; a
//! subscriber on `track/*` in the edge's session receives the tracks. A track is published when
//! the message clock crosses a 0.1 s boundary, so each track names (by its time) the message
//! whose arrival published it: its latency is the time from that record entering `NodeCore`
//! to the track arriving back. Tracks the daemon's idle ticks publish match no record and are
//! not counted.

// Printing the figures is this program's purpose.
#![allow(clippy::print_stdout)]

use std::collections::HashMap;
use std::net::TcpListener;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use cirrus_edge::cir_filter::{Params, Radio};
use cirrus_edge::config::Zenoh;
use cirrus_edge::node::{NodeCore, NodeSettings};
use cirrus_edge::sim::{Scene, Simulator};
use cirrus_fusion::config::{Config, Overrides};
use cirrus_protocol::keyspace::selector;
use cirrus_protocol::mesh::{self, Track};
use cirrus_protocol::Name;

fn scene() -> Scene {
    let path = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../edge-node/scenes/four-devices-walker.toml");
    let text = std::fs::read_to_string(&path).expect("the scene file");
    Scene::from_toml_str(&text).expect("a valid scene")
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let i = ((sorted.len() - 1) as f64 * q).round() as usize;
    sorted[i]
}

fn main() {
    let quick = !std::env::args().any(|a| a == "--bench");
    let seconds = if quick { 4.0 } else { 30.0 };
    let port = TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port();
    let sc = scene();
    let site = Name::new(sc.site.clone()).expect("the scene's site");
    let config = Config::from_toml_str(
        &format!(
            "site = \"{site}\"\n[map]\nreference = {{ surveyed = {{ \"1\" = [0.4, 0.4], \
             \"2\" = [4.6, 0.4], \"3\" = [4.6, 3.6] }} }}\n[floor]\nmin = [0.0, 0.0]\n\
             max = [5.0, 4.0]\n[zenoh]\nlisten = [\"tcp/127.0.0.1:{port}\"]\n"
        ),
        None,
        &Overrides::default(),
    )
    .expect("a valid configuration");
    // The whole capture first (the simulator is much faster than real time).
    let mut records = Vec::new();
    let mut sim = Simulator::new(sc.clone()).expect("a valid scene");
    sim.run_until(seconds, &mut |e| records.extend(e.into_record()));
    let mut node = NodeCore::new(NodeSettings {
        site: site.clone(),
        tags: Default::default(),
        radio: Radio::dw1000(sc.radio.preamble_symbols),
        params: Params::tracking(),
        range_std_m: 0.1,
    })
    .expect("valid filter parameters");

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("a tokio runtime");
    let latencies = runtime.block_on(async move {
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let service = tokio::spawn(cirrus_fusion::daemon::run(config, async {
            let _ = stop_rx.await;
        }));
        let zc =
            cirrus_edge::daemon::zenoh_config(&Zenoh::peer_of(format!("tcp/127.0.0.1:{port}")))
                .expect("a zenoh configuration");
        // The service may need a moment to listen.
        let session = loop {
            match zenoh::open(zc.clone()).await {
                Ok(s) => break s,
                Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
            }
        };
        let fed: Arc<Mutex<HashMap<u64, Instant>>> = Arc::default();
        let got: Arc<Mutex<Vec<f64>>> = Arc::default();
        let (f2, g2) = (fed.clone(), got.clone());
        let _tracks = session
            .declare_subscriber(selector::tracks(&site))
            .callback(move |s| {
                let now = Instant::now();
                if let Ok(track) = mesh::from_json::<Track>(&s.payload().to_bytes()) {
                    let fed = f2.lock().map(|m| m.get(&track.t.to_bits()).copied());
                    if let Ok(Some(at)) = fed {
                        if let Ok(mut g) = g2.lock() {
                            g.push((now - at).as_secs_f64() * 1e3);
                        }
                    }
                }
            })
            .await
            .expect("a subscriber");
        // Wait until the service subscribes to the nodes' keys.
        let probe = session
            .declare_publisher(format!("cirrus/{site}/node/1/range/2"))
            .await
            .expect("a publisher");
        while !probe
            .matching_status()
            .await
            .map(|m| m.matching())
            .unwrap_or(false)
        {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        drop(probe);
        let start = tokio::time::Instant::now();
        let mut out = Vec::new();
        for r in &records {
            tokio::time::sleep_until(start + Duration::from_secs_f64(r.t().max(0.0))).await;
            let at = Instant::now();
            if let Ok(mut f) = fed.lock() {
                f.insert(r.t().to_bits(), at);
            }
            out.clear();
            node.update_record(r, None, &mut out);
            for p in out.drain(..) {
                let _ = session.put(p.key.to_string(), p.payload).await;
            }
        }
        tokio::time::sleep(Duration::from_millis(300)).await;
        let _ = stop.send(());
        let _ = service.await;
        let v = got.lock().map(|g| g.clone()).unwrap_or_default();
        v
    });
    let mut sorted = latencies;
    sorted.sort_by(f64::total_cmp);
    println!(
        "CIR → track over zenoh on loopback, {seconds} s of the four-device room in real time, \
         default mode:"
    );
    println!(
        "  {} tracks timed: p50 {:.2} ms, p99 {:.2} ms, max {:.2} ms",
        sorted.len(),
        percentile(&sorted, 0.5),
        percentile(&sorted, 0.99),
        sorted.last().copied().unwrap_or(f64::NAN)
    );
}
