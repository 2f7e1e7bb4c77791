//! The home router configuration of the deploy kit (`deploy/zenohd.json5`) run as a zenoh
//! router on loopback, with certificates made by `deploy/make-certs.sh`: an edge node in client
//! mode reaches a reader in client mode through it over mutual TLS, and a machine whose
//! certificate comes from another authority, or that has none, cannot join.

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use cirrus_edge::config::{Config, Overrides};
use cirrus_protocol::mesh::{self, TargetPath};

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn deploy(file: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy")
        .join(file)
}

/// `deploy/make-certs.sh DIR NAMES…`.
fn make_certs(dir: &Path, names: &[&str]) {
    let out = Command::new("bash")
        .arg(deploy("make-certs.sh"))
        .arg(dir)
        .args(names)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "make-certs.sh: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A client-mode zenoh config for the router on `port`, trusting the CA in `pki`, presenting
/// the certificate `name` from directory `identity` (or none).
fn client(pki: &Path, port: u16, identity: Option<(&Path, &str)>) -> zenoh::Config {
    let q = |dir: &Path, f: &str| format!("{:?}", dir.join(f).display().to_string());
    let p = |f: &str| q(pki, f);
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", r#""client""#).unwrap();
    c.insert_json5("connect/endpoints", &format!(r#"["tls/localhost:{port}"]"#))
        .unwrap();
    c.insert_json5("scouting/multicast/enabled", "false")
        .unwrap();
    c.insert_json5("transport/link/tls/root_ca_certificate", &p("ca.pem"))
        .unwrap();
    if let Some((dir, n)) = identity {
        c.insert_json5(
            "transport/link/tls/connect_certificate",
            &q(dir, &format!("{n}.pem")),
        )
        .unwrap();
        c.insert_json5(
            "transport/link/tls/connect_private_key",
            &q(dir, &format!("{n}-key.pem")),
        )
        .unwrap();
        c.insert_json5("transport/link/tls/enable_mtls", "true")
            .unwrap();
    }
    // Give up on a router that will not have us within a few seconds.
    c.insert_json5("connect/timeout_ms", "3000").unwrap();
    c.insert_json5("connect/exit_on_failure", "true").unwrap();
    c
}

#[test]
fn the_deploy_router_routes_nodes_over_mutual_tls_and_shuts_strangers_out() {
    let dir = std::env::temp_dir().join(format!("cirrus-router-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let pki = dir.join("pki");
    make_certs(
        &pki,
        &["router=DNS:localhost,IP:127.0.0.1", "edge-1", "fusion"],
    );
    let strangers = dir.join("strangers");
    make_certs(&strangers, &["edge-1"]);

    // The deploy file, with the test's directory and port.
    let port = free_port();
    let text = std::fs::read_to_string(deploy("zenohd.json5"))
        .unwrap()
        .replace("/etc/cirrus/pki", pki.to_str().unwrap())
        .replace("tls/0.0.0.0:7447", &format!("tls/127.0.0.1:{port}"));
    let router_file = dir.join("zenohd.json5");
    std::fs::write(&router_file, text).unwrap();
    let router_config = zenoh::Config::from_file(&router_file).expect("a valid zenoh config");

    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let router = zenoh::open(router_config).await.unwrap();

        // An edge node in client mode, as the router file's comment tells.
        let scene = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/four-devices-walker.toml");
        let toml = format!(
            "site = \"home\"\ndevice = 1\n[source]\nkind = \"sim\"\nscene = {scene:?}\n\
             [zenoh]\nmode = \"client\"\nconnect = [\"tls/localhost:{port}\"]\n\
             [zenoh.tls]\nroot_ca = \"{p}/ca.pem\"\ncert = \"{p}/edge-1.pem\"\nkey = \"{p}/edge-1-key.pem\"\n",
            p = pki.display(),
        );
        let config = Config::from_toml_str(&toml, None, &Overrides::default()).unwrap();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let node = tokio::spawn(cirrus_edge::daemon::run(config, async {
            let _ = stop_rx.await;
        }));

        // The fusion service's side: a reader in client mode with its own certificate.
        let reader = zenoh::open(client(&pki, port, Some((&pki, "fusion")))).await.unwrap();
        let sub = reader
            .declare_subscriber("cirrus/home/node/1/tp/**")
            .await
            .unwrap();
        let sample = tokio::time::timeout(Duration::from_secs(15), sub.recv_async())
            .await
            .expect("a target path through the router within 15 s")
            .unwrap();
        let tp: TargetPath = mesh::decode(&sample.payload().to_bytes()).unwrap();
        assert_eq!(tp.rx.0, 1, "published by the node under its own key");

        stop.send(()).unwrap();
        tokio::time::timeout(Duration::from_secs(3), node)
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        reader.close().await.unwrap();
        // A certificate from another authority, or none: the router will not have it (these
        // clients trust the router; it is the router that refuses them). Tried after the
        // reader has closed: in one process, a refused session left the reader's close to
        // time out.
        for (label, cfg) in [
            ("another CA", client(&pki, port, Some((&strangers, "edge-1")))),
            ("no certificate", client(&pki, port, None)),
        ] {
            let joined = tokio::time::timeout(Duration::from_secs(10), zenoh::open(cfg)).await;
            assert!(
                matches!(joined, Ok(Err(_))),
                "{label}: a client joined the router"
            );
        }

        router.close().await.unwrap();
    });
    let _ = std::fs::remove_dir_all(&dir);
}
