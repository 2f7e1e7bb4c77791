//! MQTT and Home Assistant against a real mosquitto (Debian's, installed by `.ci/run`; this
//! test starts it on a loopback port): the demo publishes retained discovery for its zones,
//! availability `online`, presence state; when the fusion process is killed, the broker
//! publishes its last will, `offline`.

mod common;

use std::collections::BTreeMap;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::{free_port, Demo};

use rumqttc::{Client, Event, MqttOptions, Packet, QoS};

struct Killed(Child);
impl Drop for Killed {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn mosquitto(port: u16) -> Killed {
    let bin = ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists())
        .expect("mosquitto is needed: `apt-get install mosquitto` (.ci/run does it)");
    let child = Command::new(bin)
        .args(["-p", &port.to_string()])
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
        seen.insert(p.topic.clone(), (payload, p.retain));
        let ready = occupied
            && seen
                .get("cirrus/home/status")
                .is_some_and(|s| s.0 == "online")
            && seen
                .contains_key("homeassistant/binary_sensor/cirrus_home_kitchen_occupancy/config")
            && seen.contains_key("homeassistant/sensor/cirrus_home_living-room_people/config");
        if ready && killed_at.is_none() {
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
    // The map is a state topic too, mapping the zenoh key.
    let (map, _) = &seen["cirrus/home/map/devices"];
    let m: serde_json::Value = serde_json::from_str(map).unwrap();
    assert_eq!(m["devices"].as_array().unwrap().len(), 4);
}
