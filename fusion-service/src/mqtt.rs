//! MQTT for home automation (`[mqtt]`): the service connects to an existing broker as a client
//! and publishes
//!
//! - **state topics** mapping the zenoh keyspace one to one, with the same JSON:
//!   `cirrus/<site>/presence/<zone>` (retained), `cirrus/<site>/map/devices` (retained),
//!   `cirrus/<site>/track/<id>` (10 Hz while the track lives; an empty retained message clears
//!   it when it ends);
//! - **availability** on `cirrus/<site>/status`: `online` (retained) once connected, `offline`
//!   as the connection's last will and on a clean shutdown;
//! - **Home Assistant discovery** (retained) under `<prefix>/…` (default `homeassistant`): per
//!   zone a `binary_sensor` (device class `occupancy`) and a people-count `sensor`, per tag a
//!   `device_tracker` (`home` while it reports, x/y/heading as attributes), all under one
//!   device per site; published again whenever `<prefix>/status` says `online` (Home
//!   Assistant restarted) and on every reconnection.
//!
//! The connection is plain TCP, or TLS (rustls) with `[mqtt.tls]`: the broker's certificate
//! is checked against the configured roots (the system's by default), and a client
//! certificate is presented when configured.
//!
//! Publishing never waits for the broker: messages go into the client's bounded queue, and
//! when it is full (the broker is away) they are dropped and counted; the retained ones are
//! published again on reconnection by their next change or periodic report.

use std::time::Duration;

use cirrus_protocol::keyspace::Key;
use cirrus_protocol::{DeviceId, Name};
use rumqttc::{
    AsyncClient, Event, LastWill, MqttOptions, Packet, QoS, TlsConfiguration, Transport,
};
use serde_json::json;
use tracing::{info, warn};

/// The broker and how to talk to it.
#[derive(Debug, Clone, PartialEq)]
pub struct MqttSettings {
    /// Broker host.
    pub host: String,
    /// Broker port.
    pub port: u16,
    /// User name and password, if the broker wants them.
    pub credentials: Option<(String, String)>,
    /// MQTT client id.
    pub client_id: String,
    /// Home Assistant's discovery prefix.
    pub discovery_prefix: String,
    /// TLS to the broker (`[mqtt.tls]`); `None`: plain TCP.
    pub tls: Option<MqttTls>,
}

/// TLS to the broker: the PEM bytes, read when the configuration was loaded.
#[derive(Clone, PartialEq)]
pub struct MqttTls {
    /// The certificates the broker's must chain to.
    pub ca: Vec<u8>,
    /// Client certificate chain and private key, for brokers that authenticate clients.
    pub client_auth: Option<(Vec<u8>, Vec<u8>)>,
}

impl std::fmt::Debug for MqttTls {
    // Never print the private key (configurations are logged at debug level).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MqttTls")
            .field("ca_bytes", &self.ca.len())
            .field("client_auth", &self.client_auth.is_some())
            .finish()
    }
}

/// The client: hand it the service's messages; it keeps the connection.
#[derive(Debug)]
pub struct Mqtt {
    client: AsyncClient,
    site: Name,
    task: tokio::task::JoinHandle<()>,
    /// Messages dropped because the client's queue was full.
    pub dropped: u64,
}

/// The availability topic of `site`.
pub fn availability_topic(site: &Name) -> String {
    format!("cirrus/{site}/status")
}

/// The Home Assistant discovery messages for `site`, its `zones` and its `tags`: (topic, JSON).
pub fn discovery(
    prefix: &str,
    site: &Name,
    zones: &[Name],
    tags: &[DeviceId],
) -> Vec<(String, String)> {
    let device = json!({
        "identifiers": [format!("cirrus_{site}")],
        "name": format!("Cirrus {site}"),
        "manufacturer": "Cirrus",
        "model": "UWB sensing mesh",
    });
    let availability = availability_topic(site);
    let mut out = Vec::new();
    for zone in zones {
        let id = format!("cirrus_{site}_{zone}");
        let state = Key::Presence {
            site: site.clone(),
            zone: zone.clone(),
        }
        .to_string();
        out.push((
            format!("{prefix}/binary_sensor/{id}_occupancy/config"),
            json!({
                "name": format!("{zone} occupancy"),
                "unique_id": format!("{id}_occupancy"),
                "device_class": "occupancy",
                "state_topic": state,
                "value_template": "{{ 'ON' if value_json.occupied else 'OFF' }}",
                "availability_topic": availability,
                "device": device,
            })
            .to_string(),
        ));
        out.push((
            format!("{prefix}/sensor/{id}_people/config"),
            json!({
                "name": format!("{zone} people"),
                "unique_id": format!("{id}_people"),
                "state_topic": state,
                "value_template": "{{ value_json.count }}",
                "unit_of_measurement": "people",
                "state_class": "measurement",
                "availability_topic": availability,
                "device": device,
            })
            .to_string(),
        ));
    }
    for tag in tags {
        let id = format!("cirrus_{site}_tag_{tag}");
        let pose = Key::TagPose {
            site: site.clone(),
            tag: *tag,
        }
        .to_string();
        // A tag that reports is at home; its position in the site's frame rides along as
        // attributes.
        out.push((
            format!("{prefix}/device_tracker/{id}/config"),
            json!({
                "name": format!("Tag {tag}"),
                "unique_id": id,
                "state_topic": pose,
                "value_template": "home",
                "json_attributes_topic": pose,
                "json_attributes_template":
                    "{{ {'x': value_json.x, 'y': value_json.y, 'heading_rad': value_json.heading_rad} | tojson }}",
                "source_type": "bluetooth_le",
                "availability_topic": availability,
                "device": device,
            })
            .to_string(),
        ));
    }
    out
}

impl Mqtt {
    /// Connect (in the background, retrying) to the broker of `settings`.
    pub fn start(
        settings: &MqttSettings,
        site: &Name,
        zones: Vec<Name>,
        tags: Vec<DeviceId>,
    ) -> Self {
        let mut opts = MqttOptions::new(&settings.client_id, &settings.host, settings.port);
        opts.set_keep_alive(Duration::from_secs(10));
        if let Some((user, password)) = &settings.credentials {
            opts.set_credentials(user, password);
        }
        if let Some(tls) = &settings.tls {
            // rustls with ring, the provider zenoh's TLS already brings.
            opts.set_transport(Transport::tls_with_config(TlsConfiguration::Simple {
                ca: tls.ca.clone(),
                alpn: None,
                client_auth: tls.client_auth.clone(),
            }));
        }
        let availability = availability_topic(site);
        opts.set_last_will(LastWill::new(
            &availability,
            "offline",
            QoS::AtLeastOnce,
            true,
        ));
        let (client, mut events) = AsyncClient::new(opts, 256);
        let status_topic = format!("{}/status", settings.discovery_prefix);
        let announce = discovery(&settings.discovery_prefix, site, &zones, &tags);
        let c = client.clone();
        let broker = format!("{}:{}", settings.host, settings.port);
        let task = tokio::spawn(async move {
            let publish_all = |c: &AsyncClient| {
                let _ = c.try_publish(&availability, QoS::AtLeastOnce, true, "online");
                for (topic, payload) in &announce {
                    let _ = c.try_publish(topic, QoS::AtLeastOnce, true, payload.clone());
                }
            };
            loop {
                match events.poll().await {
                    Ok(Event::Incoming(Packet::ConnAck(_))) => {
                        info!(broker = %broker, "MQTT connected");
                        let _ = c.try_subscribe(&status_topic, QoS::AtLeastOnce);
                        publish_all(&c);
                    }
                    Ok(Event::Incoming(Packet::Publish(p)))
                        if p.topic == status_topic && p.payload.as_ref() == b"online" =>
                    {
                        publish_all(&c);
                    }
                    Ok(_) => {}
                    Err(e) => {
                        warn!(broker = %broker, error = %e, "MQTT connection lost; retrying in 2 s");
                        tokio::time::sleep(Duration::from_secs(2)).await;
                    }
                }
            }
        });
        Self {
            client,
            site: site.clone(),
            task,
            dropped: 0,
        }
    }

    /// Publish `payload` on the state topic mapping zenoh key `key`.
    pub fn publish(&mut self, key: &str, payload: Vec<u8>, retain: bool) {
        if self
            .client
            .try_publish(key, QoS::AtMostOnce, retain, payload)
            .is_err()
        {
            self.dropped += 1;
        }
    }

    /// Say `offline` and disconnect (a clean shutdown; the last will covers the rest).
    pub async fn stop(self) {
        let _ = self.client.try_publish(
            availability_topic(&self.site),
            QoS::AtLeastOnce,
            true,
            "offline",
        );
        let _ = self.client.try_disconnect();
        // Give the event loop a moment to send both.
        tokio::time::sleep(Duration::from_millis(200)).await;
        self.task.abort();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn discovery_names_one_device_and_two_entities_per_zone() {
        let site = Name::new("home").unwrap();
        let zones = vec![Name::new("kitchen").unwrap(), Name::new("hall").unwrap()];
        let d = discovery("homeassistant", &site, &zones, &[DeviceId(9)]);
        assert_eq!(d.len(), 5);
        let tracker: serde_json::Value = serde_json::from_str(&d[4].1).unwrap();
        assert_eq!(
            d[4].0,
            "homeassistant/device_tracker/cirrus_home_tag_9/config"
        );
        assert_eq!(tracker["json_attributes_topic"], "cirrus/home/tag/9/pose");
        assert_eq!(tracker["state_topic"], "cirrus/home/tag/9/pose");
        assert_eq!(
            d[0].0,
            "homeassistant/binary_sensor/cirrus_home_kitchen_occupancy/config"
        );
        let v: serde_json::Value = serde_json::from_str(&d[0].1).unwrap();
        assert_eq!(v["device_class"], "occupancy");
        assert_eq!(v["state_topic"], "cirrus/home/presence/kitchen");
        assert_eq!(v["availability_topic"], "cirrus/home/status");
        let people: serde_json::Value = serde_json::from_str(&d[1].1).unwrap();
        assert_eq!(people["value_template"], "{{ value_json.count }}");
        // One device for the site.
        let ids: std::collections::BTreeSet<String> = d
            .iter()
            .map(|(_, p)| {
                let v: serde_json::Value = serde_json::from_str(p).unwrap();
                v["device"]["identifiers"][0].as_str().unwrap().to_string()
            })
            .collect();
        assert_eq!(ids.into_iter().collect::<Vec<_>>(), vec!["cirrus_home"]);
    }
}
