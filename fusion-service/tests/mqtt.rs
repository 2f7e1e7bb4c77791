//! MQTT and Home Assistant against a real mosquitto (Debian's, installed by `.ci/run`; these
//! tests start it on a loopback port): the demo publishes retained discovery for its zones,
//! availability `online`, presence state; when the fusion process is killed, the broker
//! publishes its last will, `offline`. Over TLS with client certificates (made by
//! `deploy/make-certs.sh`) and passwords, the service connects and publishes; a client without
//! a certificate, or with the wrong password, is turned away, and the service refuses a broker
//! its roots do not vouch for.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{free_port, Demo};

use rumqttc::{Client, Event, MqttOptions, Packet, QoS, TlsConfiguration, Transport};

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn mosquitto(port: u16) -> Killed {
    mosquitto_with(port, &["-p", &port.to_string()])
}

fn mosquitto_with(port: u16, args: &[&str]) -> Killed {
    let bin = ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists())
        .expect("mosquitto is needed: `apt-get install mosquitto` (.ci/run does it)");
    let child = Command::new(bin)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    // Listening?
    let t = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "mosquitto did not start"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    Killed(child)
}

#[test]
fn discovery_state_and_availability_reach_the_broker() {
    let port = free_port();
    let _broker = mosquitto(port);
    let demo = Demo::start(&["--mqtt", &format!("127.0.0.1:{port}")]);

    let mut opts = MqttOptions::new("cirrus-test", "127.0.0.1", port);
    opts.set_keep_alive(Duration::from_secs(5));
    let (client, mut connection) = Client::new(opts, 64);
    client
        .subscribe("homeassistant/#", QoS::AtLeastOnce)
        .unwrap();
    client.subscribe("cirrus/#", QoS::AtLeastOnce).unwrap();
    // topic → (last payload, retained)
    let mut seen: BTreeMap<String, (String, bool)> = BTreeMap::new();
    let mut occupied = false;
    let deadline = Instant::now() + Duration::from_secs(40);
    let mut demo = Some(demo);
    let mut killed_at = None;
    // Home Assistant restarting: once everything is seen, `online` on homeassistant/status
    // must bring the discovery messages again (counted after it is sent).
    let mut asked_again = false;
    let mut announced_again = 0;
    for event in connection.iter() {
        assert!(
            Instant::now() < deadline,
            "within 40 s saw only {:?}",
            seen.keys()
        );
        let Ok(Event::Incoming(Packet::Publish(p))) = event else {
            continue;
        };
        let payload = String::from_utf8_lossy(&p.payload).to_string();
        if p.topic.starts_with("cirrus/home/presence/") {
            let v: serde_json::Value = serde_json::from_str(&payload).unwrap();
            assert_eq!(v["v"], 1);
            occupied |= v["occupied"] == true && v["count"] == 1;
        }
        if p.topic == "cirrus/home/status" && payload == "offline" && killed_at.is_some() {
            // The last will, published by the broker for the killed process.
            break;
        }
        if asked_again && p.topic.ends_with("/config") && !p.retain {
            // Republished live (a retained copy is only sent to new subscriptions).
            announced_again += 1;
        }
        seen.insert(p.topic.clone(), (payload, p.retain));
        let ready = occupied
            && seen
                .get("cirrus/home/status")
                .is_some_and(|s| s.0 == "online")
            && seen
                .contains_key("homeassistant/binary_sensor/cirrus_home_kitchen_occupancy/config")
            && seen.contains_key("homeassistant/sensor/cirrus_home_living-room_people/config")
            && seen.contains_key("homeassistant/device_tracker/cirrus_home_tag_9/config")
            && seen.contains_key("cirrus/home/tag/9/pose");
        if ready && !asked_again {
            client
                .publish("homeassistant/status", QoS::AtLeastOnce, false, "online")
                .unwrap();
            asked_again = true;
        }
        // Five discovery messages: two per zone and the tag's tracker.
        if ready && announced_again >= 5 && killed_at.is_none() {
            if let Some(d) = demo.take() {
                d.kill(); // SIGKILL: no clean shutdown, the will must speak.
            }
            killed_at = Some(Instant::now());
        }
    }
    assert!(killed_at.is_some_and(|t| t.elapsed() < Duration::from_secs(20)));
    let (config, _) = &seen["homeassistant/binary_sensor/cirrus_home_living-room_occupancy/config"];
    let c: serde_json::Value = serde_json::from_str(config).unwrap();
    assert_eq!(c["device_class"], "occupancy");
    assert_eq!(c["state_topic"], "cirrus/home/presence/living-room");
    assert_eq!(c["availability_topic"], "cirrus/home/status");
    assert_eq!(c["device"]["identifiers"][0], "cirrus_home");
    // The robot vacuum's tag: a device tracker whose attributes come from its pose topic.
    let (config, _) = &seen["homeassistant/device_tracker/cirrus_home_tag_9/config"];
    let c: serde_json::Value = serde_json::from_str(config).unwrap();
    assert_eq!(c["json_attributes_topic"], "cirrus/home/tag/9/pose");
    assert_eq!(c["device"]["identifiers"][0], "cirrus_home");
    let (pose, retained) = &seen["cirrus/home/tag/9/pose"];
    let p: serde_json::Value = serde_json::from_str(pose).unwrap();
    assert_eq!(p["tag"], 9);
    assert!(!retained, "poses are a stream, not retained");
    // The map is a state topic too, mapping the zenoh key.
    let (map, _) = &seen["cirrus/home/map/devices"];
    let m: serde_json::Value = serde_json::from_str(map).unwrap();
    assert_eq!(m["devices"].as_array().unwrap().len(), 4);
}

fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("cirrus-mqtt-tls-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// `deploy/make-certs.sh DIR NAMES…`.
fn make_certs(dir: &Path, names: &[&str]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/make-certs.sh");
    let out = Command::new("bash")
        .arg(script)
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

/// A TLS client of the broker on `port`; `identity`: the certificate it presents; `password`:
/// its user's (the user is the client id).
fn tls_client(
    pki: &Path,
    port: u16,
    id: &str,
    identity: Option<&str>,
    password: &str,
) -> (Client, rumqttc::Connection) {
    let read = |f: &str| std::fs::read(pki.join(f)).unwrap();
    let mut opts = MqttOptions::new(id, "127.0.0.1", port);
    opts.set_keep_alive(Duration::from_secs(5));
    opts.set_credentials(id, password);
    opts.set_transport(Transport::tls_with_config(TlsConfiguration::Simple {
        ca: read("ca.pem"),
        alpn: None,
        client_auth: identity.map(|n| (read(&format!("{n}.pem")), read(&format!("{n}-key.pem")))),
    }));
    Client::new(opts, 64)
}

/// `fusion-service run` with MQTT over TLS to `port`, trusting `root_ca`; stderr captured.
fn service_over_tls(dir: &Path, port: u16, root_ca: &Path) -> (Child, PathBuf) {
    let config = dir.join(format!("fusion-{port}.toml"));
    std::fs::write(
        &config,
        format!(
            "site = \"home\"\n\
             [[zone]]\nname = \"kitchen\"\npolygon = [[0.0, 0.0], [3.0, 0.0], [3.0, 3.0], [0.0, 3.0]]\n\
             [zenoh]\nlisten = [\"tcp/127.0.0.1:{zport}\"]\n\
             [mqtt]\nhost = \"127.0.0.1\"\nport = {port}\nusername = \"cirrus\"\npassword = \"s3cret\"\n\
             [mqtt.tls]\nroot_ca = {root_ca:?}\ncert = \"pki/fusion.pem\"\nkey = \"pki/fusion-key.pem\"\n",
            zport = free_port(),
        ),
    )
    .unwrap();
    let log = dir.join(format!("fusion-{port}.log"));
    let child = Command::new(env!("CARGO_BIN_EXE_fusion-service"))
        .args(["run", "--config"])
        .arg(&config)
        .stdout(Stdio::null())
        .stderr(std::fs::File::create(&log).unwrap())
        .spawn()
        .unwrap();
    (child, log)
}

#[test]
fn tls_with_client_certificates() {
    let dir = scratch();
    let pki = dir.join("pki");
    make_certs(
        &pki,
        &["broker=IP:127.0.0.1,DNS:localhost", "fusion", "tester"],
    );
    let port = free_port();
    // Users and passwords too: the service's and the tester's.
    let passwords = dir.join("passwords");
    for (i, (user, password)) in [("cirrus", "s3cret"), ("cirrus-tester", "t3st")]
        .iter()
        .enumerate()
    {
        let mut cmd = Command::new("mosquitto_passwd");
        if i == 0 {
            cmd.arg("-c");
        }
        let ok = cmd
            .arg("-b")
            .arg(&passwords)
            .args([user, password])
            .status()
            .unwrap();
        assert!(ok.success(), "mosquitto_passwd");
    }
    let conf = dir.join("mosquitto.conf");
    std::fs::write(
        &conf,
        format!(
            "listener {port} 127.0.0.1\ncafile {ca}\ncertfile {cert}\nkeyfile {key}\n\
             require_certificate true\nallow_anonymous false\npassword_file {pw}\n\
             # Run as root, mosquitto would switch to its own user, who cannot read the keys.\n\
             user root\n",
            ca = pki.join("ca.pem").display(),
            cert = pki.join("broker.pem").display(),
            key = pki.join("broker-key.pem").display(),
            pw = passwords.display(),
        ),
    )
    .unwrap();
    let _broker = mosquitto_with(port, &["-c", conf.to_str().unwrap()]);

    // Without a client certificate the broker turns the connection away.
    let (_anon, mut anon_events) = tls_client(&pki, port, "cirrus-tester", None, "t3st");
    let first = anon_events
        .iter()
        .next()
        .expect("the connection yields an event");
    assert!(
        first.is_err(),
        "a client without certificate was accepted: {first:?}"
    );
    // With its certificate but the wrong password, too.
    let (_wrong, mut wrong_events) =
        tls_client(&pki, port, "cirrus-tester", Some("tester"), "guess");
    let first = wrong_events.iter().next().expect("an event");
    assert!(
        !matches!(first, Ok(Event::Incoming(Packet::ConnAck(ref a))) if a.code == rumqttc::ConnectReturnCode::Success),
        "a wrong password was accepted: {first:?}"
    );

    let (service, _log) = service_over_tls(&dir, port, Path::new("pki/ca.pem"));
    let _service = Killed(service);
    let (client, mut connection) = tls_client(&pki, port, "cirrus-tester", Some("tester"), "t3st");
    client
        .subscribe("homeassistant/#", QoS::AtLeastOnce)
        .unwrap();
    client.subscribe("cirrus/#", QoS::AtLeastOnce).unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let (mut online, mut discovery) = (false, false);
    for event in connection.iter() {
        assert!(
            Instant::now() < deadline,
            "within 30 s: online {online}, discovery {discovery}"
        );
        let event = event.expect("the tester's TLS connection holds");
        let Event::Incoming(Packet::Publish(p)) = event else {
            continue;
        };
        online |= p.topic == "cirrus/home/status" && p.payload.as_ref() == b"online";
        discovery |= p.topic == "homeassistant/binary_sensor/cirrus_home_kitchen_occupancy/config";
        if online && discovery {
            break;
        }
    }

    // A broker whose certificate chains to another authority is refused, and the log says why.
    let other = dir.join("other");
    make_certs(&other, &["nobody"]);
    let (refusing, log) = service_over_tls(&dir, port, &other.join("ca.pem"));
    let _refusing = Killed(refusing);
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        if text.contains("MQTT connection lost") {
            assert!(
                text.to_lowercase().contains("certificate"),
                "the log names no certificate problem:\n{text}"
            );
            assert!(!text.contains("MQTT connected"), "{text}");
            break;
        }
        assert!(Instant::now() < deadline, "no TLS refusal logged:\n{text}");
        std::thread::sleep(Duration::from_millis(100));
    }
    let _ = std::fs::remove_dir_all(&dir);
}
