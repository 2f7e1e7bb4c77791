//! The daemon's configuration: a TOML file, overridden by command-line flags, validated into a
//! [`Config`] before anything is opened. Every error names the key (and the file it came from).

use std::path::{Path, PathBuf};

use cirrus_protocol::{DeviceId, Name};
use serde::Deserialize;

use crate::cir_filter::Params;

/// Where the node's radio data comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum Source {
    /// A DW1000-class radio's host on a serial port.
    Serial {
        /// Device path, e.g. `/dev/ttyACM0`.
        port: String,
        /// Baud rate.
        baud: u32,
    },
    /// A capture file played back.
    Replay {
        /// The capture (format v1).
        capture: PathBuf,
        /// Playback speed factor; `None` = as fast as possible.
        speed: Option<f64>,
        /// Start again at the end.
        looping: bool,
        /// Publish for every receiver in the capture, not only `device`.
        all_devices: bool,
    },
    /// The simulated radio.
    Sim {
        /// The scene.
        scene: PathBuf,
        /// Shared start, Unix seconds; `None` = when this process starts.
        start: Option<f64>,
        /// Simulate every device of the scene in this process.
        all_devices: bool,
    },
}

/// The zenoh session's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct Zenoh {
    /// `peer` or `client`.
    pub mode: String,
    /// Endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Endpoints to connect to.
    pub connect: Vec<String>,
    /// Find peers by UDP multicast on the local network.
    pub multicast_scouting: bool,
    /// TLS: root CA, certificate and key files (for `tls/` endpoints).
    pub tls: Option<Tls>,
}

impl Zenoh {
    /// A peer that connects to `endpoint` only: no listening, no scouting (a local client of
    /// one service, as the demo and the benchmarks use).
    pub fn peer_of(endpoint: String) -> Self {
        Zenoh {
            mode: "peer".into(),
            listen: Vec::new(),
            connect: vec![endpoint],
            multicast_scouting: false,
            tls: None,
        }
    }
}

/// TLS files.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Tls {
    /// Root certificate authority (PEM).
    pub root_ca: PathBuf,
    /// This node's certificate (PEM).
    pub cert: PathBuf,
    /// This node's private key (PEM).
    pub key: PathBuf,
}

/// Recording of everything the radio reported.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// The capture to write; rotated to `.1`, `.2`, … by size.
    pub path: PathBuf,
    /// Rotate when a file exceeds this many bytes.
    pub max_bytes: u64,
    /// Rotated files kept.
    pub keep: u32,
}

/// Anchor or tag.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// A fixed radio: its CIRs feed the radar filter.
    Anchor,
    /// A moving tag: it publishes CIR windows (angle of arrival) and odometry.
    Tag,
}

/// A validated configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// Site name.
    pub site: Name,
    /// This node's device.
    pub device: DeviceId,
    /// Anchor or tag.
    pub role: Role,
    /// The radio source.
    pub source: Source,
    /// Preamble length of the radios.
    pub preamble_symbols: u32,
    /// CIR filter parameters.
    pub filter: Params,
    /// Standard deviation published with each range, metres.
    pub range_std_m: f64,
    /// Seconds between status messages.
    pub status_interval_s: f64,
    /// Log filter (`RUST_LOG` syntax), unless `RUST_LOG` is set.
    pub log: String,
    /// The zenoh session.
    pub zenoh: Zenoh,
    /// Recording, if on.
    pub record: Option<Record>,
}

/// A configuration that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}key `{key}`: {reason}", file.as_ref().map(|f| format!("{}: ", f.display())).unwrap_or_default())]
pub struct ConfigError {
    /// The file the key came from (`None` for flags or a missing key).
    pub file: Option<PathBuf>,
    /// The key, dotted.
    pub key: String,
    /// What is wrong.
    pub reason: String,
}

/// The file as written: every key optional, unknown keys refused.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawConfig {
    site: Option<String>,
    device: Option<u16>,
    role: Option<Role>,
    status_interval_s: Option<f64>,
    log: Option<String>,
    #[serde(default)]
    source: RawSource,
    #[serde(default)]
    radio: RawRadio,
    filter: Option<toml::Table>,
    #[serde(default)]
    ranging: RawRanging,
    #[serde(default)]
    zenoh: ZenohSection,
    record: Option<RawRecord>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSource {
    kind: Option<String>,
    port: Option<String>,
    baud: Option<u32>,
    capture: Option<PathBuf>,
    speed: Option<toml::Value>,
    #[serde(rename = "loop")]
    looping: Option<bool>,
    all_devices: Option<bool>,
    scene: Option<PathBuf>,
    start: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRadio {
    preamble_symbols: Option<u32>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRanging {
    std_m: Option<f64>,
}

/// A `[zenoh]` table as written (shared with fusion-service's configuration): every key
/// optional, unknown keys refused; [`ZenohSection::resolve`] validates it.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ZenohSection {
    mode: Option<String>,
    listen: Option<Vec<String>>,
    connect: Option<Vec<String>>,
    multicast_scouting: Option<bool>,
    tls: Option<Tls>,
}

impl ZenohSection {
    /// Validate, with command-line `listen` / `connect` endpoints replacing the file's when
    /// given; relative TLS paths are taken from the directory of `file`.
    pub fn resolve(
        self,
        file: Option<&Path>,
        flag_listen: &[String],
        flag_connect: &[String],
    ) -> Result<Zenoh, ConfigError> {
        let err = |key: &str, reason: String| ConfigError {
            file: file.map(Path::to_path_buf),
            key: key.into(),
            reason,
        };
        let rel = |p: PathBuf| match (file.and_then(Path::parent), p.is_relative()) {
            (Some(dir), true) if !dir.as_os_str().is_empty() => dir.join(p),
            _ => p,
        };
        let z = self;
        let mode = z.mode.unwrap_or_else(|| "peer".into());
        if mode != "peer" && mode != "client" {
            return Err(err("zenoh.mode", format!("{mode:?} is not peer or client")));
        }
        let listen = if flag_listen.is_empty() {
            z.listen.unwrap_or_default()
        } else {
            flag_listen.to_vec()
        };
        let connect = if flag_connect.is_empty() {
            z.connect.unwrap_or_default()
        } else {
            flag_connect.to_vec()
        };
        for (key, list) in [("zenoh.listen", &listen), ("zenoh.connect", &connect)] {
            if let Some(bad) = list.iter().find(|e| !e.contains('/')) {
                return Err(err(
                    key,
                    format!("{bad:?} is not an endpoint like tcp/192.168.1.10:7447"),
                ));
            }
        }
        if mode == "client" && connect.is_empty() {
            return Err(err(
                "zenoh.connect",
                "client mode needs at least one router to connect to".into(),
            ));
        }
        let tls = z.tls.map(|t| Tls {
            root_ca: rel(t.root_ca),
            cert: rel(t.cert),
            key: rel(t.key),
        });
        Ok(Zenoh {
            mode,
            listen,
            connect,
            multicast_scouting: z.multicast_scouting.unwrap_or(false),
            tls,
        })
    }
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRecord {
    path: PathBuf,
    max_bytes: Option<u64>,
    keep: Option<u32>,
}

/// Command-line overrides (each `None` leaves the file's value).
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--site`.
    pub site: Option<String>,
    /// `--device`.
    pub device: Option<u16>,
    /// `--source`.
    pub source: Option<String>,
    /// `--port`.
    pub port: Option<String>,
    /// `--capture`.
    pub capture: Option<PathBuf>,
    /// `--speed` (a factor or `max`).
    pub speed: Option<String>,
    /// `--scene`.
    pub scene: Option<PathBuf>,
    /// `--listen` (replaces the file's list when given).
    pub listen: Vec<String>,
    /// `--connect` (replaces the file's list when given).
    pub connect: Vec<String>,
    /// `--all-devices`: a replay or sim source publishes for every device.
    pub all_devices: bool,
}

impl Config {
    /// Read `file` (if any), apply `flags`, validate. Paths in the file are relative to it.
    pub fn load(file: Option<&Path>, flags: &Overrides) -> Result<Self, ConfigError> {
        let (raw, file) = match file {
            Some(path) => {
                let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
                    file: Some(path.to_path_buf()),
                    key: "(file)".into(),
                    reason: format!("cannot read: {e}"),
                })?;
                (Self::parse(&text, Some(path))?, Some(path.to_path_buf()))
            }
            None => (RawConfig::default(), None),
        };
        Self::build(raw, file.as_deref(), flags)
    }

    /// Parse `text` as if read from `file`, apply `flags`, validate.
    pub fn from_toml_str(
        text: &str,
        file: Option<&Path>,
        flags: &Overrides,
    ) -> Result<Self, ConfigError> {
        let raw = Self::parse(text, file)?;
        Self::build(raw, file, flags)
    }

    fn parse(text: &str, file: Option<&Path>) -> Result<RawConfig, ConfigError> {
        toml::from_str(text).map_err(|e| toml_error(text, file, &e))
    }

    fn build(raw: RawConfig, file: Option<&Path>, flags: &Overrides) -> Result<Self, ConfigError> {
        let err = |from_file: bool, key: &str, reason: String| ConfigError {
            file: if from_file {
                file.map(Path::to_path_buf)
            } else {
                None
            },
            key: key.into(),
            reason,
        };
        let rel = |p: PathBuf| match (file.and_then(Path::parent), p.is_relative()) {
            (Some(dir), true) if !dir.as_os_str().is_empty() => dir.join(p),
            _ => p,
        };
        let site_text = flags
            .site
            .clone()
            .or(raw.site.clone())
            .ok_or_else(|| err(false, "site", "is required (in the file or --site)".into()))?;
        let site =
            Name::new(site_text).map_err(|e| err(flags.site.is_none(), "site", e.to_string()))?;
        let device = DeviceId(flags.device.or(raw.device).ok_or_else(|| {
            err(
                false,
                "device",
                "is required (in the file or --device)".into(),
            )
        })?);
        let role = raw.role.unwrap_or(Role::Anchor);
        let s = raw.source;
        let kind = flags
            .source
            .clone()
            .or(s.kind.clone())
            .unwrap_or_else(|| "serial".into());
        let source = match kind.as_str() {
            "serial" => Source::Serial {
                port: flags.port.clone().or(s.port.clone()).ok_or_else(|| {
                    err(
                        false,
                        "source.port",
                        "a serial source needs a port (or --port)".into(),
                    )
                })?,
                baud: s.baud.unwrap_or(115_200),
            },
            "replay" => {
                let capture = match (&flags.capture, s.capture.clone()) {
                    (Some(c), _) => c.clone(),
                    (None, Some(c)) => rel(c),
                    (None, None) => {
                        return Err(err(
                            false,
                            "source.capture",
                            "a replay source needs a capture (or --capture)".into(),
                        ))
                    }
                };
                let speed = match (&flags.speed, &s.speed) {
                    (Some(text), _) => parse_speed(text).map_err(|r| err(false, "--speed", r))?,
                    (None, Some(toml::Value::String(text))) => {
                        parse_speed(text).map_err(|r| err(true, "source.speed", r))?
                    }
                    (None, Some(toml::Value::Float(x))) => {
                        parse_speed(&x.to_string()).map_err(|r| err(true, "source.speed", r))?
                    }
                    (None, Some(toml::Value::Integer(x))) => {
                        parse_speed(&x.to_string()).map_err(|r| err(true, "source.speed", r))?
                    }
                    (None, Some(_)) => {
                        return Err(err(
                            true,
                            "source.speed",
                            "must be a number or \"max\"".into(),
                        ))
                    }
                    (None, None) => Some(1.0),
                };
                Source::Replay {
                    capture,
                    speed,
                    looping: s.looping.unwrap_or(false),
                    all_devices: flags.all_devices || s.all_devices.unwrap_or(false),
                }
            }
            "sim" => {
                let scene = match (&flags.scene, s.scene.clone()) {
                    (Some(c), _) => c.clone(),
                    (None, Some(c)) => rel(c),
                    (None, None) => {
                        return Err(err(
                            false,
                            "source.scene",
                            "a sim source needs a scene (or --scene)".into(),
                        ))
                    }
                };
                if let Some(t) = s.start {
                    if !(t.is_finite() && t >= 0.0) {
                        return Err(err(true, "source.start", "must be Unix seconds".into()));
                    }
                }
                Source::Sim {
                    scene,
                    start: s.start,
                    all_devices: flags.all_devices || s.all_devices.unwrap_or(false),
                }
            }
            other => {
                return Err(err(
                    flags.source.is_none(),
                    "source.kind",
                    format!("{other:?} is not one of serial, replay, sim"),
                ));
            }
        };
        if let Source::Serial { baud, .. } = &source {
            if *baud == 0 {
                return Err(err(true, "source.baud", "must be positive".into()));
            }
        }
        let preamble_symbols = raw.radio.preamble_symbols.unwrap_or(128);
        if preamble_symbols == 0 || preamble_symbols > 4096 {
            return Err(err(
                true,
                "radio.preamble_symbols",
                "must lie in 1..=4096".into(),
            ));
        }
        let filter = filter_section(raw.filter, file)?;
        let range_std_m = raw.ranging.std_m.unwrap_or(0.1);
        if !(range_std_m.is_finite() && range_std_m > 0.0) {
            return Err(err(true, "ranging.std_m", "must be positive".into()));
        }
        let status_interval_s = raw.status_interval_s.unwrap_or(5.0);
        if !(status_interval_s.is_finite() && (0.1..=3600.0).contains(&status_interval_s)) {
            return Err(err(
                true,
                "status_interval_s",
                "must lie in [0.1, 3600]".into(),
            ));
        }
        let zenoh = raw.zenoh.resolve(file, &flags.listen, &flags.connect)?;
        let record = match raw.record {
            None => None,
            Some(r) => {
                let max_bytes = r.max_bytes.unwrap_or(100_000_000);
                if max_bytes < 4096 {
                    return Err(err(
                        true,
                        "record.max_bytes",
                        "must be at least 4096".into(),
                    ));
                }
                Some(Record {
                    path: rel(r.path),
                    max_bytes,
                    keep: r.keep.unwrap_or(5),
                })
            }
        };
        Ok(Config {
            site,
            device,
            role,
            source,
            preamble_symbols,
            filter,
            range_std_m,
            status_interval_s,
            log: raw.log.unwrap_or_else(|| "info".into()),
            zenoh,
            record,
        })
    }
}

/// A `[filter]` table (edge-node's, and the one fusion-service's evaluator runs) as filter
/// parameters; `None` gives the defaults (thesis P5 Table 1).
pub fn filter_section(
    table: Option<toml::Table>,
    file: Option<&Path>,
) -> Result<Params, ConfigError> {
    let Some(table) = table else {
        return Ok(Params::default());
    };
    let text = toml::to_string(&table).unwrap_or_default();
    Params::from_toml_str(&text).map_err(|e| {
        let reason = e.to_string();
        let key = match &e {
            crate::cir_filter::ParamsError::Invalid { key, .. } => format!("filter.{key}"),
            _ => format!("filter.{}", reason.split('`').nth(1).unwrap_or("")),
        };
        ConfigError {
            file: file.map(Path::to_path_buf),
            key,
            reason,
        }
    })
}

/// A TOML parse or type error of `text` (read from `file`) as a [`ConfigError`] naming the key.
pub fn toml_error(text: &str, file: Option<&Path>, e: &toml::de::Error) -> ConfigError {
    let key = e
        .span()
        .map(|span| key_at(text, span.start))
        .unwrap_or_else(|| "(syntax)".into());
    let reason = e.message().trim().replace('\n', " ");
    ConfigError {
        file: file.map(Path::to_path_buf),
        key,
        reason,
    }
}

/// The dotted key whose line holds byte `offset` of a TOML document (its table header
/// included), or the header itself.
fn key_at(text: &str, offset: usize) -> String {
    let upto = &text[..offset.min(text.len())];
    let line_start = upto.rfind('\n').map_or(0, |i| i + 1);
    let line = text[line_start..].lines().next().unwrap_or("").trim();
    let table = upto[..line_start]
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.trim_matches(|c| c == '[' || c == ']').trim().to_string());
    if line.starts_with('[') {
        return line
            .trim_matches(|c| c == '[' || c == ']')
            .trim()
            .to_string();
    }
    let name = line.split('=').next().unwrap_or("").trim().to_string();
    match table {
        Some(t) if !name.is_empty() => format!("{t}.{name}"),
        _ if !name.is_empty() => name,
        _ => "(syntax)".into(),
    }
}

fn parse_speed(text: &str) -> Result<Option<f64>, String> {
    if text == "max" {
        return Ok(None);
    }
    match text.parse::<f64>() {
        Ok(x) if x.is_finite() && x > 0.0 => Ok(Some(x)),
        _ => Err(format!("{text:?} is not a positive factor or \"max\"")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> Result<Config, ConfigError> {
        Config::from_toml_str(
            text,
            Some(Path::new("/etc/cirrus/edge-node.toml")),
            &Overrides::default(),
        )
    }

    #[test]
    fn minimal_serial_node() {
        let c = load("site = \"home\"\ndevice = 3\n[source]\nport = \"/dev/ttyACM0\"\n").unwrap();
        assert_eq!(
            c.source,
            Source::Serial {
                port: "/dev/ttyACM0".into(),
                baud: 115_200
            }
        );
        assert_eq!(
            (c.device, c.role, c.preamble_symbols),
            (DeviceId(3), Role::Anchor, 128)
        );
        assert_eq!(c.filter, Params::default());
        assert_eq!(c.zenoh.mode, "peer");
        assert!(!c.zenoh.multicast_scouting);
    }

    #[test]
    fn flags_override_the_file_and_paths_are_relative_to_it() {
        let flags = Overrides {
            device: Some(9),
            source: Some("replay".into()),
            speed: Some("max".into()),
            listen: vec!["tcp/127.0.0.1:7000".into()],
            ..Overrides::default()
        };
        let c = Config::from_toml_str(
            "site = \"home\"\ndevice = 3\n[source]\ncapture = \"rec.jsonl\"\n",
            Some(Path::new("/etc/cirrus/e.toml")),
            &flags,
        )
        .unwrap();
        assert_eq!(c.device, DeviceId(9));
        assert_eq!(
            c.source,
            Source::Replay {
                capture: "/etc/cirrus/rec.jsonl".into(),
                speed: None,
                looping: false,
                all_devices: false
            }
        );
        assert_eq!(c.zenoh.listen, vec!["tcp/127.0.0.1:7000".to_string()]);
        let all = Overrides {
            all_devices: true,
            ..flags
        };
        let c = Config::from_toml_str(
            "site = \"home\"\ndevice = 3\n[source]\ncapture = \"rec.jsonl\"\n",
            Some(Path::new("/etc/cirrus/e.toml")),
            &all,
        )
        .unwrap();
        assert!(matches!(
            c.source,
            Source::Replay {
                all_devices: true,
                ..
            }
        ));
    }

    #[test]
    fn every_error_names_its_key_and_file() {
        for (text, key) in [
            ("site = \"my home\"\ndevice = 1\n[source]\nport = \"x\"", "site"),
            ("site = \"h\"\ndevice = 1\n[source]\nkind = \"usb\"", "source.kind"),
            ("site = \"h\"\ndevice = 1\n[source]\nkind = \"replay\"\ncapture = \"c\"\nspeed = -2", "source.speed"),
            ("site = \"h\"\ndevice = 1\n[source]\nport = \"x\"\n[filter]\nbeta = -1.0", "filter.beta"),
            ("site = \"h\"\ndevice = 1\n[source]\nport = \"x\"\n[filter]\nbetta = 1.0", "filter.betta"),
            ("site = \"h\"\ndevice = 1\n[source]\nport = \"x\"\n[zenoh]\nmode = \"router\"", "zenoh.mode"),
            ("site = \"h\"\ndevice = 1\n[source]\nport = \"x\"\n[zenoh]\nlisten = [\"7447\"]", "zenoh.listen"),
            ("site = \"h\"\ndevice = 1\n[source]\nport = \"x\"\nsped = 3", "source.sped"),
            ("site = \"h\"\ndevice = 1\nrole = \"router\"\n[source]\nport = \"x\"", "role"),
            ("site = \"h\"\ndevice = 70000\n", "device"),
        ] {
            let e = load(text).unwrap_err();
            assert_eq!(e.key, key, "{text}: {e}");
            assert!(e.to_string().contains("/etc/cirrus/edge-node.toml"), "{e}");
        }
        let e = Config::from_toml_str("", None, &Overrides::default()).unwrap_err();
        assert_eq!(e.key, "site");
    }
}
