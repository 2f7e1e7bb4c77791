//! The home router configuration of the deploy kit (`deploy/zenohd.json5`) run as a zenoh
//! router on loopback, with certificates made by `deploy/make-certs.sh`: an edge node in client
//! mode reaches a reader in client mode through it over mutual TLS, and a machine whose
//! certificate comes from another authority, or that has none, cannot join; its access control
//! (written by `deploy/make-acl.sh`) lets a node publish only as itself and home automation only
//! read.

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

/// The deploy file, with the test's certificates in `pki` and a free port: the port and the
/// router's configuration (written to `dir`).
fn deploy_router(dir: &Path, pki: &Path) -> (u16, zenoh::Config) {
    let port = free_port();
    let text = std::fs::read_to_string(deploy("zenohd.json5"))
        .unwrap()
        .replace("/etc/cirrus/pki", pki.to_str().unwrap())
        .replace("tls/0.0.0.0:7447", &format!("tls/127.0.0.1:{port}"));
    let router_file = dir.join("zenohd.json5");
    std::fs::write(&router_file, text).unwrap();
    (
        port,
        zenoh::Config::from_file(&router_file).expect("a valid zenoh config"),
    )
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap()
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

    let (port, router_config) = deploy_router(&dir, &pki);
    runtime().block_on(async {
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

/// The next sample of `sub` within `wait`, as (key, payload text).
async fn next(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    wait: Duration,
) -> Option<(String, String)> {
    let s = tokio::time::timeout(wait, sub.recv_async())
        .await
        .ok()?
        .ok()?;
    Some((
        s.key_expr().to_string(),
        String::from_utf8_lossy(&s.payload().to_bytes()).into_owned(),
    ))
}

/// Each of `forbidden` (session, key, payload) puts first, then `allowed`: the allowed one is
/// the next sample `sub` sees, and nothing follows it.
async fn only_allowed_arrives(
    sub: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    forbidden: &[(&zenoh::Session, &str, &str)],
    allowed: (&zenoh::Session, &str, &str),
) {
    for (session, key, payload) in forbidden.iter().chain([&allowed]) {
        session.put(*key, *payload).await.unwrap();
    }
    assert_eq!(
        next(sub, Duration::from_secs(5)).await,
        Some((allowed.1.to_string(), allowed.2.to_string()))
    );
    assert_eq!(next(sub, Duration::from_millis(500)).await, None);
}

#[test]
fn the_deploy_access_control_lets_each_machine_do_only_its_part() {
    let dir = std::env::temp_dir().join(format!("cirrus-acl-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let pki = dir.join("pki");
    make_certs(
        &pki,
        &[
            "router=DNS:localhost,IP:127.0.0.1",
            "edge-1",
            "fusion",
            "homeassistant",
            // From the home's CA, but not in the access control.
            "guest",
        ],
    );
    let (port, router_config) = deploy_router(&dir, &pki);
    runtime().block_on(async {
        let router = zenoh::open(router_config).await.unwrap();
        let open = |name: &str| zenoh::open(client(&pki, port, Some((&pki, name))));
        let node = open("edge-1").await.unwrap();
        let fusion = open("fusion").await.unwrap();
        let ha = open("homeassistant").await.unwrap();
        let guest = open("guest").await.unwrap();
        let settle = || tokio::time::sleep(Duration::from_millis(500));

        // The service hears node 1 under its own keys, and nobody who publishes as node 2 or
        // as the service: each forbidden put goes first, the allowed one after it is the next
        // sample.
        let from_nodes = fusion
            .declare_subscriber("cirrus/home/node/**")
            .await
            .unwrap();
        settle().await;
        only_allowed_arrives(
            &from_nodes,
            &[
                (&node, "cirrus/home/node/2/tp/1", "node 1 as node 2"),
                (&ha, "cirrus/home/node/1/tp/2", "home automation as node 1"),
                (&guest, "cirrus/home/node/1/tp/2", "guest as node 1"),
            ],
            (&node, "cirrus/home/node/1/tp/2", "node 1"),
        )
        .await;

        // Home automation reads presence; only the service writes it. (The reader is another
        // session: a session's own puts reach its own subscribers without the router.)
        let ha_reader = open("homeassistant").await.unwrap();
        let presence = ha_reader
            .declare_subscriber("cirrus/home/presence/*")
            .await
            .unwrap();
        settle().await;
        only_allowed_arrives(
            &presence,
            &[
                (&ha, "cirrus/home/presence/kitchen", "home automation"),
                (&node, "cirrus/home/presence/kitchen", "node 1"),
                (&guest, "cirrus/home/presence/kitchen", "guest"),
            ],
            (&fusion, "cirrus/home/presence/kitchen", "fusion"),
        )
        .await;

        // Home automation may not listen to the nodes, nor a guest to anything.
        let eavesdrop = ha.declare_subscriber("cirrus/home/node/**").await.unwrap();
        let guest_presence = guest
            .declare_subscriber("cirrus/home/presence/*")
            .await
            .unwrap();
        settle().await;
        // (Put until the service hears it: a CI run once lost this one sample, on a loaded
        // machine; what is tested here is that the others never hear it.)
        let mut heard = false;
        for _ in 0..25 {
            node.put("cirrus/home/node/1/tp/2", "again").await.unwrap();
            fusion
                .put("cirrus/home/presence/kitchen", "again")
                .await
                .unwrap();
            if next(&from_nodes, Duration::from_millis(200))
                .await
                .is_some()
            {
                heard = true;
                break;
            }
        }
        assert!(heard, "the service hears node 1");
        assert_eq!(next(&eavesdrop, Duration::from_millis(500)).await, None);
        assert_eq!(
            next(&guest_presence, Duration::from_millis(500)).await,
            None
        );

        // Liveliness: the service sees node 1's token, not one it holds as node 2 — as they
        // appear, and in the history a late subscriber asks for (as the service's does).
        let alive = fusion
            .liveliness()
            .declare_subscriber("cirrus/home/node/*/alive")
            .await
            .unwrap();
        settle().await;
        let _as_2 = node
            .liveliness()
            .declare_token("cirrus/home/node/2/alive")
            .await
            .unwrap();
        let _as_1 = node
            .liveliness()
            .declare_token("cirrus/home/node/1/alive")
            .await
            .unwrap();
        assert_eq!(
            next(&alive, Duration::from_secs(5)).await.map(|s| s.0),
            Some("cirrus/home/node/1/alive".into())
        );
        assert_eq!(next(&alive, Duration::from_millis(500)).await, None);
        let late = fusion
            .liveliness()
            .declare_subscriber("cirrus/home/node/*/alive")
            .history(true)
            .await
            .unwrap();
        assert_eq!(
            next(&late, Duration::from_secs(5)).await.map(|s| s.0),
            Some("cirrus/home/node/1/alive".into())
        );
        assert_eq!(next(&late, Duration::from_millis(500)).await, None);

        // State queries: home automation asks, the service answers; a guest gets nothing.
        let state = fusion
            .declare_queryable("cirrus/home/state/**")
            .callback(|q| {
                let key = q.key_expr().clone();
                tokio::spawn(async move {
                    let _ = q.reply(key, "{\"v\": 1}").await;
                });
            })
            .await
            .unwrap();
        settle().await;
        let answers = |s: zenoh::Session| async move {
            let replies = s
                .get("cirrus/home/state/zones")
                .timeout(Duration::from_secs(2))
                .await
                .unwrap();
            let mut ok = Vec::new();
            while let Ok(r) = replies.recv_async().await {
                if let Ok(sample) = r.result() {
                    ok.push(String::from_utf8_lossy(&sample.payload().to_bytes()).into_owned());
                }
            }
            ok
        };
        assert_eq!(answers(ha.clone()).await, vec!["{\"v\": 1}".to_string()]);
        assert!(answers(guest.clone()).await.is_empty());

        state.undeclare().await.unwrap();
        for s in [node, fusion, ha, ha_reader, guest] {
            s.close().await.unwrap();
        }
        router.close().await.unwrap();
    });
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_shipped_access_control_is_what_make_acl_writes() {
    let file = std::fs::read_to_string(deploy("zenohd.json5")).unwrap();
    let begin = file
        .lines()
        .find(|l| l.starts_with("  // BEGIN access_control: deploy/make-acl.sh "))
        .expect("a BEGIN line");
    let args: Vec<&str> = begin
        .trim_start_matches("  // BEGIN access_control: deploy/make-acl.sh ")
        .split(' ')
        .collect();
    let out = Command::new("bash")
        .arg(deploy("make-acl.sh"))
        .args(&args)
        .output()
        .unwrap();
    assert!(out.status.success(), "{out:?}");
    let block = String::from_utf8(out.stdout).unwrap();
    assert!(
        file.contains(&block),
        "deploy/zenohd.json5 is not what make-acl.sh writes"
    );

    // --into replaces the block in place: the file, rewritten, is the same.
    let dir = std::env::temp_dir().join(format!("cirrus-make-acl-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let copy = dir.join("zenohd.json5");
    std::fs::write(&copy, &file).unwrap();
    let into = Command::new("bash")
        .arg(deploy("make-acl.sh"))
        .arg("--into")
        .arg(&copy)
        .args(&args)
        .output()
        .unwrap();
    assert!(into.status.success(), "{into:?}");
    assert_eq!(std::fs::read_to_string(&copy).unwrap(), file);

    // Mistakes are named and exit 64.
    for (bad, says) in [
        (vec!["home", "node=edge-1:1"], "fusion=NAME is needed"),
        (vec!["home", "fusion=f", "node=edge-1:07"], "device id '07'"),
        (vec!["home", "fusion=f", "node=f:1"], "used twice"),
        (vec!["my home", "fusion=f"], "bad site"),
        (
            vec!["home", "fusion=f", "node=e:1", "reader=e"],
            "a reader and a publisher",
        ),
    ] {
        let out = Command::new("bash")
            .arg(deploy("make-acl.sh"))
            .args(&bad)
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(64), "{bad:?}");
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(e.contains(says), "{bad:?}: {e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
// How long the way back took is printed for the record (`-- --nocapture`).
#[allow(clippy::print_stdout)]
fn client_mode_nodes_and_readers_come_back_after_the_router_restarts() {
    let dir = std::env::temp_dir().join(format!("cirrus-router-restart-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let pki = dir.join("pki");
    make_certs(
        &pki,
        &["router=DNS:localhost,IP:127.0.0.1", "edge-1", "fusion"],
    );
    let (port, router_config) = deploy_router(&dir, &pki);
    runtime().block_on(async {
        let router = zenoh::open(router_config.clone()).await.unwrap();
        let scene =
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("scenes/four-devices-walker.toml");
        let toml = format!(
            "site = \"home\"\ndevice = 1\nlog = \"warn\"\n[source]\nkind = \"sim\"\nscene = {scene:?}\n\
             [zenoh]\nmode = \"client\"\nconnect = [\"tls/localhost:{port}\"]\n\
             [zenoh.tls]\nroot_ca = \"{p}/ca.pem\"\ncert = \"{p}/edge-1.pem\"\nkey = \"{p}/edge-1-key.pem\"\n",
            p = pki.display(),
        );
        let config = Config::from_toml_str(&toml, None, &Overrides::default()).unwrap();
        let (stop, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let node = tokio::spawn(cirrus_edge::daemon::run(config, async {
            let _ = stop_rx.await;
        }));
        let reader = zenoh::open(client(&pki, port, Some((&pki, "fusion"))))
            .await
            .unwrap();
        let sub = reader
            .declare_subscriber("cirrus/home/node/1/tp/**")
            .await
            .unwrap();
        assert!(
            next(&sub, Duration::from_secs(15)).await.is_some(),
            "target paths through the router"
        );

        // The router goes away for two seconds and comes back on the same address.
        router.close().await.unwrap();
        drop(router);
        tokio::time::sleep(Duration::from_secs(2)).await;
        while sub.try_recv().ok().flatten().is_some() {}
        let restarted = std::time::Instant::now();
        let router = zenoh::open(router_config).await.unwrap();
        let back = next(&sub, Duration::from_secs(30)).await;
        assert!(back.is_some(), "no target path within 30 s of the router's restart");
        let took = restarted.elapsed();
        println!("target paths again {:.1} s after the router restarted", took.as_secs_f64());

        stop.send(()).unwrap();
        tokio::time::timeout(Duration::from_secs(3), node)
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        reader.close().await.unwrap();
        router.close().await.unwrap();
    });
    let _ = std::fs::remove_dir_all(&dir);
}
