//! fusion-service's configuration: a TOML file (every key optional but `site`), validated into
//! a [`Config`] before anything is opened. Every error names the key and the file.
//!
//! ```toml
//! site = "home"
//! mode = "default"            # or "thesis"
//! seed = 1                    # of the particle filters
//! log = "info"
//! state_dir = "/var/lib/cirrus"  # the map survives restarts here (map-<site>.json)
//!
//! [map]
//! dims = 2                    # or 3
//! period_s = 1.0
//! # reference = { origin = 1, x_axis = 2 }
//! # reference = { surveyed = { "1" = [0.4, 0.4, 1.2], "2" = [4.6, 0.4, 1.2], "3" = [4.6, 3.6, 1.2] } }
//! # offset_prior_m = 0.05     # fit a range offset per device (off by default)
//! # range_model_delays = true # with tags.range_model: take the anchors' relative antenna
//! #                           # delays it found off their ranges to one another
//!
//! [tracker]                   # default-mode tracker; any field of TrackerParams
//! particles = 300
//!
//! [floor]                     # where people can be; default: the devices' box + 0.5 m
//! min = [0.0, 0.0]            # a box, or instead the home's outline (default mode keeps
//! max = [5.0, 4.0]            # people inside it): outline = [[0, 0], [6, 0], [6, 3], [0, 3]]
//! wall_margin_m = 0.3         # people's centres stay this far inside those walls
//!
//! [presence]
//! hold_s = 60.0
//! period_s = 10.0
//!
//! [trail]                     # each track smoothed with later reports (trail/<id>)
//! lag_s = 0.5                 # how late; 0: no trails
//! window_s = 0.8              # how far back the fit reaches
//!
//! [[zone]]
//! name = "living-room"
//! polygon = [[0.0, 0.0], [5.0, 0.0], [5.0, 4.0], [0.0, 4.0]]
//!
//! [filter]                    # the edge filters `eval` runs (edge-node's [filter] keys);
//!                             # `profile` defaults to "tracking" in default mode, "thesis"
//!                             # (Table 1) in thesis mode
//! [zenoh]                     # as edge-node's
//! [mqtt]                      # a broker for home automation; absent: no MQTT
//! host = "127.0.0.1"          # port = 1883 (8883 with TLS), username/password,
//!                             # client_id, discovery_prefix
//! # [mqtt.tls]                # TLS to the broker; paths relative to this file
//! # root_ca = "ca.pem"        # default: the system's bundle /etc/ssl/certs/ca-certificates.crt
//! # cert = "client.pem"       # client certificate and key, for brokers that ask
//! # key = "client-key.pem"
//! [tags]                      # tags (robot vacuums, …) tracked by thesis P4's filter
//! ids = [9]                   # their ranges stay out of the map
//! # model = "vacuum.safetensors"  # angle-of-arrival network (train-aoa); absent: no AOA
//! # process = "odometry"      # or "random-walk"; particles = 1000, aoa/ranges = true,
//! #                           # range_std_m = 0.1 for ranges that carry none; height_m = 0.1
//! #                           # (the tag's antenna), anchor_height_m (where the map is 2-D)
//! # aoa_evidence_hz = 10.0    # AOA evidence metered per second (0: aoa_tempering per CIR);
//! #                           # aoa_floor = 0.3 (these three: the IMU filter's too),
//! #                           # resample_below = 0.5
//! # range_model = "vacuum-range.json"  # pose-dependent range bias and noise
//! #                           # (calibrate-range, docs/range-model.md); absent: geometric
//! # range_model_tempering = 0.05 # exponent of the model's range likelihood
//! # min_accuracy = 0.5        # a model is used only while ≥ this share of its estimates
//! #                           # fall within 15° (metadata; recent windows when learning)
//! # [tags.learn]              # learning on the go (docs/aoa.md); absent: off
//! # out = "/var/lib/cirrus/aoa-learnt.safetensors"  # the accepted models; loaded at start
//! #                           # in place of `model` when present
//! # capacity = 50000, keep_every = 5, min_samples = 20000, retrain_after = 20000,
//! # min_interval_s = 1800, holdout = 0.2, margin = 0.02, hidden = [800, 400, 400],
//! # max_epochs = 30, batch = 500, antenna = "…"
//! [web]                       # the live map; absent: not served
//! listen = "127.0.0.1:8480"
//! ```

use std::collections::BTreeMap;
use std::path::Path;

use cirrus_edge::cir_filter::Params;
use cirrus_edge::config::{filter_section, toml_error, ConfigError, Zenoh, ZenohSection};
use cirrus_protocol::{DeviceId, Name};
use serde::Deserialize;

use crate::core::{CoreParams, Mode};
use crate::map::{Dims, Reference};
use crate::presence::Zone;
use crate::thesis_tracker::Area;
use crate::tracker::{Floor, TrackerParams, DEFAULT_WALL_MARGIN_M};

/// The web map's address when `[web]` gives none: this machine only.
pub const DEFAULT_WEB: &str = "127.0.0.1:8480";

/// A validated configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// The fusion core's parameters (site, map, tracker, zones).
    pub core: CoreParams,
    /// Seed of the particle filters' random generator.
    pub seed: u64,
    /// The edge filters the offline evaluator runs.
    pub filter: Params,
    /// Log filter (`tracing` env-filter syntax).
    pub log: String,
    /// The zenoh session.
    pub zenoh: Zenoh,
    /// Where the web map is served (`[web]`); `None`: not served.
    pub web: Option<std::net::SocketAddr>,
    /// The MQTT broker (`[mqtt]`); `None`: no MQTT.
    pub mqtt: Option<crate::mqtt::MqttSettings>,
    /// The tags' angle-of-arrival model (`[tags] model`, or `[tags.learn] out` when that
    /// exists), loaded and checked.
    pub aoa: Option<AoaModel>,
    /// Where learning on the go saves the models it accepts (`[tags.learn] out`).
    pub learn_out: Option<std::path::PathBuf>,
    /// Where the daemon keeps what must survive a restart (`state_dir`: the map); `None`:
    /// nothing is kept.
    pub state_dir: Option<std::path::PathBuf>,
}

/// A loaded angle-of-arrival model and where it came from.
#[derive(Debug, Clone)]
pub struct AoaModel {
    /// The weights file.
    pub path: std::path::PathBuf,
    /// The network.
    pub net: std::sync::Arc<crate::aoa::model::AoaNet>,
}

impl PartialEq for AoaModel {
    fn eq(&self, other: &Self) -> bool {
        self.path == other.path
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct Raw {
    site: Option<String>,
    mode: Option<String>,
    seed: Option<u64>,
    state_dir: Option<std::path::PathBuf>,
    log: Option<String>,
    #[serde(default)]
    map: RawMap,
    tracker: Option<toml::Table>,
    thesis: Option<RawThesis>,
    floor: Option<RawFloor>,
    #[serde(default)]
    presence: RawPresence,
    #[serde(default)]
    trail: RawTrail,
    #[serde(default)]
    zone: Vec<RawZone>,
    filter: Option<toml::Table>,
    #[serde(default)]
    zenoh: ZenohSection,
    web: Option<RawWeb>,
    mqtt: Option<RawMqtt>,
    tags: Option<RawTags>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTags {
    ids: Vec<u16>,
    model: Option<std::path::PathBuf>,
    process: Option<String>,
    particles: Option<usize>,
    aoa: Option<bool>,
    ranges: Option<bool>,
    range_std_m: Option<f64>,
    resample_below: Option<f64>,
    aoa_floor: Option<f64>,
    aoa_tempering: Option<f64>,
    aoa_evidence_hz: Option<f64>,
    height_m: Option<f64>,
    estimate_height: Option<bool>,
    anchor_height_m: Option<f64>,
    min_accuracy: Option<f64>,
    range_model: Option<std::path::PathBuf>,
    range_model_tempering: Option<f64>,
    learn: Option<RawLearn>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLearn {
    out: std::path::PathBuf,
    capacity: Option<usize>,
    keep_every: Option<usize>,
    min_samples: Option<usize>,
    retrain_after: Option<usize>,
    min_interval_s: Option<f64>,
    holdout: Option<f64>,
    margin: Option<f64>,
    hidden: Option<Vec<usize>>,
    max_epochs: Option<usize>,
    batch: Option<usize>,
    antenna: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMqtt {
    host: String,
    port: Option<u16>,
    username: Option<String>,
    password: Option<String>,
    client_id: Option<String>,
    discovery_prefix: Option<String>,
    tls: Option<RawMqttTls>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMqttTls {
    root_ca: Option<std::path::PathBuf>,
    cert: Option<std::path::PathBuf>,
    key: Option<std::path::PathBuf>,
}

/// The certificate bundle of Debian and Raspberry Pi OS (package `ca-certificates`): the MQTT
/// client trusts it when `[mqtt.tls]` names no `root_ca`.
pub const SYSTEM_ROOTS: &str = "/etc/ssl/certs/ca-certificates.crt";

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawWeb {
    listen: Option<String>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawMap {
    dims: Option<u8>,
    period_s: Option<f64>,
    reference: Option<RawReference>,
    offset_prior_m: Option<f64>,
    survey_std_m: Option<f64>,
    range_model_delays: Option<bool>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawReference {
    origin: Option<u16>,
    x_axis: Option<u16>,
    surveyed: Option<BTreeMap<String, Vec<f64>>>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawThesis {
    particles: Option<usize>,
    sigma_eta: Option<f64>,
    gamma_ns: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFloor {
    min: Option<[f64; 2]>,
    max: Option<[f64; 2]>,
    outline: Option<Vec<[f64; 2]>>,
    wall_margin_m: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPresence {
    hold_s: Option<f64>,
    period_s: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawTrail {
    lag_s: Option<f64>,
    window_s: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawZone {
    name: String,
    polygon: Vec<[f64; 2]>,
}

/// Command-line overrides.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--site`.
    pub site: Option<String>,
    /// `--mode`.
    pub mode: Option<String>,
    /// `--listen`.
    pub listen: Vec<String>,
    /// `--connect`.
    pub connect: Vec<String>,
}

impl Config {
    /// Read `file` (or only defaults and flags when `None`).
    pub fn load(file: Option<&Path>, flags: &Overrides) -> Result<Self, ConfigError> {
        let text = match file {
            None => String::new(),
            Some(f) => std::fs::read_to_string(f).map_err(|e| ConfigError {
                file: Some(f.to_path_buf()),
                key: "(file)".into(),
                reason: e.to_string(),
            })?,
        };
        Self::from_toml_str(&text, file, flags)
    }

    /// Parse `text` as if read from `file`, apply `flags`, validate.
    pub fn from_toml_str(
        text: &str,
        file: Option<&Path>,
        flags: &Overrides,
    ) -> Result<Self, ConfigError> {
        let raw: Raw = toml::from_str(text).map_err(|e| toml_error(text, file, &e))?;
        build(raw, file, flags)
    }
}

fn positive(x: f64) -> bool {
    x.is_finite() && x > 0.0
}

fn build(raw: Raw, file: Option<&Path>, flags: &Overrides) -> Result<Config, ConfigError> {
    let in_file = |key: &str, reason: String| ConfigError {
        file: file.map(Path::to_path_buf),
        key: key.into(),
        reason,
    };
    let site_text = flags.site.clone().or(raw.site).ok_or_else(|| ConfigError {
        file: None,
        key: "site".into(),
        reason: "is required (in the file or --site)".into(),
    })?;
    let site = Name::new(site_text).map_err(|e| in_file("site", e.to_string()))?;
    let mut core = CoreParams::new(site);
    let mode = flags
        .mode
        .clone()
        .or(raw.mode)
        .unwrap_or_else(|| "default".into());
    core.mode = match mode.as_str() {
        "default" => Mode::Default,
        "thesis" => Mode::Thesis,
        other => {
            return Err(in_file(
                "mode",
                format!("{other:?} is not default or thesis"),
            ))
        }
    };
    // Map.
    core.map.dims = match raw.map.dims.unwrap_or(2) {
        2 => Dims::Two,
        3 => Dims::Three,
        d => return Err(in_file("map.dims", format!("{d} is not 2 or 3"))),
    };
    if let Some(p) = raw.map.period_s {
        if !positive(p) {
            return Err(in_file("map.period_s", "must be positive".into()));
        }
        core.map_period_s = p;
    }
    if let Some(o) = raw.map.offset_prior_m {
        if !positive(o) {
            return Err(in_file("map.offset_prior_m", "must be positive".into()));
        }
        core.map.offset_prior_m = Some(o);
    }
    if let Some(s) = raw.map.survey_std_m {
        if !positive(s) {
            return Err(in_file("map.survey_std_m", "must be positive".into()));
        }
        core.map.survey_std_m = s;
    }
    let range_model_delays = raw.map.range_model_delays.unwrap_or(true);
    if let Some(r) = raw.map.reference {
        core.map.reference = match (r.origin, r.x_axis, r.surveyed) {
            (Some(o), Some(x), None) if o != x => Reference::Anchored {
                origin: DeviceId(o),
                x_axis: DeviceId(x),
            },
            (None, None, Some(s)) => {
                let mut surveyed = BTreeMap::new();
                for (id, pos) in s {
                    let key = format!("map.reference.surveyed.{id}");
                    let d: u16 = id
                        .parse()
                        .map_err(|_| in_file(&key, "is not a device id".into()))?;
                    let p = match pos.as_slice() {
                        [x, y] => [*x, *y, 0.0],
                        [x, y, z] => [*x, *y, *z],
                        _ => return Err(in_file(&key, "must be [x, y] or [x, y, z]".into())),
                    };
                    if !p.iter().all(|v| v.is_finite()) {
                        return Err(in_file(&key, "must be finite".into()));
                    }
                    surveyed.insert(DeviceId(d), p);
                }
                if surveyed.len() < 3 {
                    return Err(in_file(
                        "map.reference.surveyed",
                        "needs at least 3 devices".into(),
                    ));
                }
                if collinear(surveyed.values()) {
                    return Err(in_file(
                        "map.reference.surveyed",
                        "the devices lie on one line: they cannot tell the map from its mirror \
                         image; survey one off that line"
                            .into(),
                    ));
                }
                Reference::Surveyed(surveyed)
            }
            _ => {
                return Err(in_file(
                    "map.reference",
                    "give either origin and x_axis (two different devices) or surveyed".into(),
                ))
            }
        };
    }
    // Trackers.
    if let Some(t) = raw.tracker {
        core.tracker = tracker_params(&t).map_err(|(k, r)| in_file(&format!("tracker.{k}"), r))?;
    }
    if let Some(t) = raw.thesis {
        if let Some(n) = t.particles {
            core.thesis.particles = n;
        }
        if let Some(x) = t.sigma_eta {
            core.thesis.sigma_eta = x;
        }
        if let Some(x) = t.gamma_ns {
            core.thesis.gamma_ns = x;
        }
        if core.thesis.particles == 0 || core.thesis.particles > 1_000_000 {
            return Err(in_file(
                "thesis.particles",
                "must lie in 1..=1000000".into(),
            ));
        }
        if !positive(core.thesis.sigma_eta) || !positive(core.thesis.gamma_ns) {
            return Err(in_file(
                "thesis",
                "sigma_eta and gamma_ns must be positive".into(),
            ));
        }
    }
    if let Some(f) = raw.floor {
        let margin = f.wall_margin_m.unwrap_or(DEFAULT_WALL_MARGIN_M);
        if !(margin.is_finite() && (0.0..=1.0).contains(&margin)) {
            return Err(in_file("floor.wall_margin_m", "must lie in 0..=1 m".into()));
        }
        let floor = match (f.min, f.max, f.outline) {
            (Some(min), Some(max), None) => {
                let ok = min.iter().chain(&max).all(|v| v.is_finite())
                    && min[0] < max[0]
                    && min[1] < max[1];
                if !ok {
                    return Err(in_file("floor", "min must lie below max, finite".into()));
                }
                Floor::from(Area { min, max })
            }
            (None, None, Some(outline)) => {
                let finite = outline.iter().flatten().all(|v| v.is_finite());
                match Floor::outline(outline) {
                    Some(f)
                        if finite
                            && cirrus_edge::sim::scene::polygon_area(
                                f.outline.as_deref().unwrap_or(&[]),
                            )
                            .abs()
                                > 0.01 =>
                    {
                        f
                    }
                    _ => {
                        return Err(in_file(
                            "floor.outline",
                            "must have at least three finite corners enclosing some floor".into(),
                        ))
                    }
                }
            }
            _ => {
                return Err(in_file(
                    "floor",
                    "give either min and max (a box) or outline (a polygon)".into(),
                ))
            }
        };
        core.floor = Some(floor.with_margin(margin).ok_or_else(|| {
            in_file(
                "floor.wall_margin_m",
                format!("{margin} m along the walls leaves no floor"),
            )
        })?);
    }
    // Presence.
    if let Some(h) = raw.presence.hold_s {
        if !(h.is_finite() && h >= 0.0) {
            return Err(in_file("presence.hold_s", "must be 0 or more".into()));
        }
        core.hold_s = h;
    }
    if let Some(p) = raw.presence.period_s {
        if !positive(p) {
            return Err(in_file("presence.period_s", "must be positive".into()));
        }
        core.presence_period_s = p;
    }
    // Trails: a few seconds at most, so that what they hold stays small.
    if let Some(l) = raw.trail.lag_s {
        if !(l.is_finite() && (0.0..=10.0).contains(&l)) {
            return Err(in_file("trail.lag_s", "must be 0 to 10 s".into()));
        }
        core.trail.lag_s = l;
    }
    if let Some(w) = raw.trail.window_s {
        if !(positive(w) && w <= 10.0) {
            return Err(in_file(
                "trail.window_s",
                "must be above 0 and at most 10 s".into(),
            ));
        }
        core.trail.window_s = w;
    }
    // Tags.
    let mut aoa = None;
    let mut learn_out = None;
    let state_dir = match raw.state_dir {
        None => None,
        Some(d) => {
            let d = match (file.and_then(Path::parent), d.is_relative()) {
                (Some(dir), true) if !dir.as_os_str().is_empty() => dir.join(d),
                _ => d,
            };
            if d.exists() && !d.is_dir() {
                return Err(in_file(
                    "state_dir",
                    format!("{} is not a directory", d.display()),
                ));
            }
            Some(d)
        }
    };
    if let Some(t) = raw.tags {
        if t.ids.is_empty() {
            return Err(in_file("tags.ids", "name at least one tag".into()));
        }
        core.tags.ids = t.ids.iter().map(|&d| DeviceId(d)).collect();
        let f = &mut core.tags.filter;
        match t.process.as_deref() {
            None | Some("odometry") => f.process = crate::tag_tracker::Process::Odometry,
            Some("random-walk") => f.process = crate::tag_tracker::Process::RandomWalk,
            Some(other) => {
                return Err(in_file(
                    "tags.process",
                    format!("{other:?} is not odometry or random-walk"),
                ))
            }
        }
        if let Some(n) = t.particles {
            if !(10..=100_000).contains(&n) {
                return Err(in_file("tags.particles", "must lie in 10..=100000".into()));
            }
            f.particles = n;
        }
        for (key, v, slot) in [
            (
                "tags.resample_below",
                t.resample_below,
                &mut f.resample_below,
            ),
            ("tags.aoa_floor", t.aoa_floor, &mut f.aoa_floor),
            ("tags.aoa_tempering", t.aoa_tempering, &mut f.aoa_tempering),
        ] {
            if let Some(v) = v {
                if !(v.is_finite() && (0.0..=1.0).contains(&v)) {
                    return Err(in_file(key, "must lie in [0, 1]".into()));
                }
                *slot = v;
            }
        }
        if let Some(hz) = t.aoa_evidence_hz {
            if !(hz.is_finite() && (0.0..=10_000.0).contains(&hz)) {
                return Err(in_file(
                    "tags.aoa_evidence_hz",
                    "must lie in 0..=10000 (0: aoa_tempering for every CIR)".into(),
                ));
            }
            f.aoa_evidence_hz = (hz > 0.0).then_some(hz);
        }
        f.use_aoa = t.aoa.unwrap_or(true);
        f.use_range = t.ranges.unwrap_or(true);
        // The IMU tags' filter weighs AOA evidence the same way.
        let imu = &mut core.tags.imu_filter;
        imu.use_aoa = f.use_aoa;
        imu.aoa_floor = f.aoa_floor;
        imu.aoa_tempering = f.aoa_tempering;
        imu.aoa_evidence_hz = f.aoa_evidence_hz;
        if let Some(r) = t.range_std_m {
            if !positive(r) {
                return Err(in_file("tags.range_std_m", "must be positive".into()));
            }
            core.tags.range_std_m = r;
        }
        if let Some(h) = t.height_m {
            if !(h.is_finite() && (0.0..=3.0).contains(&h)) {
                return Err(in_file("tags.height_m", "must lie in 0..=3 m".into()));
            }
            core.tags.height_m = h;
        }
        // IMU tags: the height estimated about `height_m` (a phone raised and lowered).
        if t.estimate_height == Some(true) {
            if t.anchor_height_m.is_some() {
                return Err(in_file(
                    "tags.estimate_height",
                    "needs anchors at different heights, and tags.anchor_height_m puts them all at one"
                        .into(),
                ));
            }
            core.tags.imu_filter.height = Some(crate::imu_tag_filter::ImuHeightParams::default());
        }
        if let Some(h) = t.anchor_height_m {
            if !(h.is_finite() && (0.0..=10.0).contains(&h)) {
                return Err(in_file(
                    "tags.anchor_height_m",
                    "must lie in 0..=10 m".into(),
                ));
            }
            core.tags.anchor_height_m = Some(h);
        }
        if let Some(a) = t.min_accuracy {
            if !(a.is_finite() && (0.0..=1.0).contains(&a)) {
                return Err(in_file("tags.min_accuracy", "must lie in [0, 1]".into()));
            }
            core.tags.min_accuracy = a;
        }
        let relative = |m: std::path::PathBuf| match (file.and_then(Path::parent), m.is_relative())
        {
            (Some(dir), true) if !dir.as_os_str().is_empty() => dir.join(m),
            _ => m,
        };
        let load = |key: &str, path: std::path::PathBuf, hint: &str| {
            let net = crate::aoa::model::AoaNet::load(&path)
                .map_err(|e| in_file(key, format!("{e}{hint}")))?;
            Ok::<_, ConfigError>(AoaModel {
                path,
                net: std::sync::Arc::new(net),
            })
        };
        if let Some(k) = t.range_model_tempering {
            if !(k.is_finite() && k > 0.0 && k <= 1.0) {
                return Err(in_file(
                    "tags.range_model_tempering",
                    "must lie in (0, 1]".into(),
                ));
            }
            core.tags.filter.range_model_tempering = k;
        }
        if let Some(m) = t.range_model {
            let path = relative(m);
            let model = crate::range_model::RangeModel::load(&path)
                .map_err(|e| in_file("tags.range_model", format!("{}: {e}", path.display())))?;
            let h = model.file().training.tag_height_m;
            if (h - core.tags.height_m).abs() > 0.01 {
                return Err(in_file(
                    "tags.range_model",
                    format!(
                        "{} was calibrated for tag antennas {h} m above the floor, tags.height_m is {} m",
                        path.display(),
                        core.tags.height_m
                    ),
                ));
            }
            // The anchor-frame kernel's attitudes are in the frame the anchors were surveyed
            // in: the map must be that frame, not one of its own choosing.
            if model.kind().uses_anchor_frame()
                && !matches!(core.map.reference, crate::map::Reference::Surveyed(_))
            {
                return Err(in_file(
                    "tags.range_model",
                    format!(
                        "{} is an anchor-frame model (p1-anchor): its anchors' attitudes are in the surveyed frame, so it needs map.reference.surveyed",
                        path.display()
                    ),
                ));
            }
            if range_model_delays {
                // The anchors' relative antenna delays, as the tags' ranges showed them,
                // taken off the anchors' ranges to one another.
                core.map.range_corrections_m = model.anchor_delays();
            }
            core.tags.range_model = Some(std::sync::Arc::new(model));
        }
        if let Some(l) = t.learn {
            let out = relative(l.out.clone());
            core.tags.learn = Some(learn_params(l).map_err(|(key, why)| in_file(key, why))?);
            if out.exists() {
                // A model learnt here before replaced the configured one.
                aoa = Some(load(
                    "tags.learn.out",
                    out.clone(),
                    " (remove the file to start again from tags.model)",
                )?);
            }
            learn_out = Some(out);
        }
        if aoa.is_none() {
            if let Some(m) = t.model {
                aoa = Some(load("tags.model", relative(m), "")?);
            }
        }
        if aoa.is_none() && core.tags.learn.is_none() {
            // Without a model there is no angle of arrival: ranges and odometry only.
            core.tags.filter.use_aoa = false;
        }
    }
    for (i, z) in raw.zone.into_iter().enumerate() {
        let key = format!("zone[{i}]");
        let name = Name::new(z.name).map_err(|e| in_file(&format!("{key}.name"), e.to_string()))?;
        if core.zones.iter().any(|o| o.name == name) {
            return Err(in_file(
                &format!("{key}.name"),
                format!("{name} appears twice"),
            ));
        }
        if z.polygon.len() < 3 || !z.polygon.iter().flatten().all(|v| v.is_finite()) {
            return Err(in_file(
                &format!("{key}.polygon"),
                "needs at least 3 finite corners".into(),
            ));
        }
        core.zones.push(Zone {
            name,
            polygon: z.polygon,
        });
    }
    // The edge filters `eval` runs: as configured, or the profile each tracker was measured
    // with.
    let mut table = raw.filter.unwrap_or_default();
    if !table.contains_key("profile") {
        let profile = match core.mode {
            Mode::Default => "tracking",
            Mode::Thesis => "thesis",
        };
        table.insert("profile".into(), toml::Value::String(profile.into()));
    }
    let filter = filter_section(Some(table), file)?;
    let zenoh = raw.zenoh.resolve(file, &flags.listen, &flags.connect)?;
    let web = match raw.web {
        None => None,
        Some(w) => {
            let text = w.listen.unwrap_or_else(|| DEFAULT_WEB.into());
            Some(text.parse().map_err(|_| {
                in_file(
                    "web.listen",
                    format!("{text:?} is not an address like 127.0.0.1:8480"),
                )
            })?)
        }
    };
    let mqtt = match raw.mqtt {
        None => None,
        Some(m) => {
            if m.host.trim().is_empty() {
                return Err(in_file("mqtt.host", "must name the broker".into()));
            }
            let credentials = match (m.username, m.password) {
                (Some(u), Some(p)) => Some((u, p)),
                (None, None) => None,
                _ => {
                    return Err(in_file(
                        "mqtt.password",
                        "give username and password together".into(),
                    ))
                }
            };
            let prefix = m.discovery_prefix.unwrap_or_else(|| "homeassistant".into());
            if prefix.is_empty() || prefix.contains(['#', '+']) {
                return Err(in_file(
                    "mqtt.discovery_prefix",
                    "must be a topic level without # or +".into(),
                ));
            }
            let tls = match m.tls {
                None => None,
                Some(t) => Some(mqtt_tls(t, file)?),
            };
            let default_port = if tls.is_some() { 8883 } else { 1883 };
            Some(crate::mqtt::MqttSettings {
                host: m.host,
                port: m.port.unwrap_or(default_port),
                tls,
                credentials,
                client_id: m
                    .client_id
                    .unwrap_or_else(|| format!("cirrus-{}", core.site)),
                discovery_prefix: prefix,
            })
        }
    };
    Ok(Config {
        core,
        seed: raw.seed.unwrap_or(1),
        filter,
        log: raw.log.unwrap_or_else(|| "info".into()),
        zenoh,
        web,
        mqtt,
        aoa,
        learn_out,
        state_dir,
    })
}

/// `[mqtt.tls]`: read the PEM files now, so that a wrong path or a file that holds no
/// certificate (or no key) stops the start with the key's name, not a retry loop later.
fn mqtt_tls(t: RawMqttTls, file: Option<&Path>) -> Result<crate::mqtt::MqttTls, ConfigError> {
    let rel = |p: std::path::PathBuf| match (file.and_then(Path::parent), p.is_relative()) {
        (Some(dir), true) if !dir.as_os_str().is_empty() => dir.join(p),
        _ => p,
    };
    let read = |key: &str, path: std::path::PathBuf, marker: &str| {
        let err = |reason: String| ConfigError {
            file: file.map(Path::to_path_buf),
            key: key.into(),
            reason,
        };
        let bytes = std::fs::read(&path)
            .map_err(|e| err(format!("cannot read {}: {e}", path.display())))?;
        let text = String::from_utf8_lossy(&bytes);
        if !text.contains("-----BEGIN ") || !text.contains(marker) {
            return Err(err(format!(
                "{} holds no PEM {}",
                path.display(),
                marker.trim_matches('-').trim()
            )));
        }
        Ok(bytes)
    };
    let root_ca = t.root_ca.map(rel).unwrap_or_else(|| SYSTEM_ROOTS.into());
    let ca = read("mqtt.tls.root_ca", root_ca, "CERTIFICATE-----")?;
    let client_auth = match (t.cert, t.key) {
        (None, None) => None,
        (Some(c), Some(k)) => Some((
            read("mqtt.tls.cert", rel(c), "CERTIFICATE-----")?,
            read("mqtt.tls.key", rel(k), "PRIVATE KEY-----")?,
        )),
        (Some(_), None) => {
            return Err(ConfigError {
                file: file.map(Path::to_path_buf),
                key: "mqtt.tls.key".into(),
                reason: "a client certificate needs its key".into(),
            })
        }
        (None, Some(_)) => {
            return Err(ConfigError {
                file: file.map(Path::to_path_buf),
                key: "mqtt.tls.cert".into(),
                reason: "a client key needs its certificate".into(),
            })
        }
    };
    Ok(crate::mqtt::MqttTls { ca, client_auth })
}

/// `[tracker]` keys onto the defaults: (key, reason) for the first bad one.
fn tracker_params(t: &toml::Table) -> Result<TrackerParams, (String, String)> {
    let mut p = TrackerParams::default();
    for (k, v) in t {
        let num = || -> Result<f64, (String, String)> {
            let x = match v {
                toml::Value::Float(x) => *x,
                #[allow(clippy::cast_precision_loss)]
                toml::Value::Integer(i) => *i as f64,
                _ => return Err((k.clone(), "must be a number".into())),
            };
            if x.is_finite() && x >= 0.0 {
                Ok(x)
            } else {
                Err((k.clone(), "must be a finite number, 0 or more".into()))
            }
        };
        let count = || -> Result<usize, (String, String)> {
            match v {
                toml::Value::Integer(i) if (1..=1_000_000).contains(i) => {
                    Ok(usize::try_from(*i).unwrap_or(1))
                }
                _ => Err((k.clone(), "must be a whole number in 1..=1000000".into())),
            }
        };
        match k.as_str() {
            "particles" => p.particles = count()?,
            "searcher_particles" => p.searcher_particles = count()?,
            "birth_support" => p.birth_support = count()?,
            "birth_channels" => p.birth_channels = count()?,
            "max_tracks" => p.max_tracks = count()?,
            "gamma_ns" => p.gamma_ns = num()?,
            "tempering" => p.tempering = num()?,
            "occlusion_weight" => p.occlusion_weight = num()?,
            "clutter" => p.clutter = num()?,
            "clutter_window_ns" => p.clutter_window_ns = num()?,
            "sigma_v" => p.sigma_v = num()?,
            "tau_v" => p.tau_v = num()?,
            "sigma_pos" => p.sigma_pos = num()?,
            "searcher_sigma" => p.searcher_sigma = num()?,
            "searcher_reseed" => p.searcher_reseed = num()?,
            "predict_step_s" => p.predict_step_s = num()?,
            "late_s" => p.late_s = num()?,
            "measurement_lag_s" => p.measurement_lag_s = num()?,
            "assoc_ratio" => p.assoc_ratio = num()?,
            "support_ns" => p.support_ns = num()?,
            "birth_window_s" => p.birth_window_s = num()?,
            "birth_spread_m" => p.birth_spread_m = num()?,
            "min_separation_m" => p.min_separation_m = num()?,
            "support_tau_s" => p.support_tau_s = num()?,
            "present_rate" => p.present_rate = num()?,
            "death_rate" => p.death_rate = num()?,
            "ellipse_rate" => p.ellipse_rate = num()?,
            "merge_distance_m" => p.merge_distance_m = num()?,
            "merge_s" => p.merge_s = num()?,
            "lost_spread_m" => p.lost_spread_m = num()?,
            "offset_gain_ns" => p.offset_gain_ns = num()?,
            "max_offset_ns" => p.max_offset_ns = num()?,
            "soft_association" => p.soft_association = num()?,
            "contradiction_ratio" => p.contradiction_ratio = num()?,
            "encounter_m" => p.encounter_m = num()?,
            "encounter_speed" => p.encounter_speed = num()?,
            "encounter_exit_m" => p.encounter_exit_m = num()?,
            "encounter_s" => p.encounter_s = num()?,
            "encounter_tempering" => p.encounter_tempering = num()?,
            _ => return Err((k.clone(), "is not a tracker parameter".into())),
        }
    }
    let positive_keys = [
        ("gamma_ns", p.gamma_ns),
        ("clutter_window_ns", p.clutter_window_ns),
        ("tau_v", p.tau_v),
        ("support_tau_s", p.support_tau_s),
        ("predict_step_s", p.predict_step_s),
    ];
    if let Some((k, _)) = positive_keys.iter().find(|(_, v)| *v <= 0.0) {
        return Err(((*k).into(), "must be positive".into()));
    }
    if p.clutter >= 1.0 || p.searcher_reseed >= 1.0 {
        return Err((
            "clutter".into(),
            "clutter and searcher_reseed must be below 1".into(),
        ));
    }
    if p.encounter_m > 0.0 && p.encounter_exit_m < p.encounter_m {
        return Err((
            "encounter_exit_m".into(),
            format!(
                "must be at least encounter_m ({} m): an encounter ends farther apart than it begins",
                p.encounter_m
            ),
        ));
    }
    Ok(p)
}

/// `[tags.learn]`'s parameters; an error names the key.
fn learn_params(l: RawLearn) -> Result<crate::aoa::learn::LearnParams, (&'static str, String)> {
    let mut p = crate::aoa::learn::LearnParams::default();
    let count = |key: &'static str, v: Option<usize>, slot: &mut usize| {
        if let Some(v) = v {
            if v == 0 || v > 10_000_000 {
                return Err((key, "must lie in 1..=10000000".to_string()));
            }
            *slot = v;
        }
        Ok(())
    };
    count("tags.learn.capacity", l.capacity, &mut p.capacity)?;
    count("tags.learn.keep_every", l.keep_every, &mut p.keep_every)?;
    count("tags.learn.min_samples", l.min_samples, &mut p.min_samples)?;
    count(
        "tags.learn.retrain_after",
        l.retrain_after,
        &mut p.retrain_after,
    )?;
    count(
        "tags.learn.max_epochs",
        l.max_epochs,
        &mut p.train.max_epochs,
    )?;
    count("tags.learn.batch", l.batch, &mut p.train.batch)?;
    if p.min_samples < 50 || p.min_samples > p.capacity {
        return Err((
            "tags.learn.min_samples",
            format!("must lie in 50..=capacity ({})", p.capacity),
        ));
    }
    if let Some(v) = l.min_interval_s {
        if !(v.is_finite() && v >= 0.0) {
            return Err(("tags.learn.min_interval_s", "must be 0 or more".into()));
        }
        p.min_interval_s = v;
    }
    for (key, v, slot, range) in [
        ("tags.learn.holdout", l.holdout, &mut p.holdout, 0.05..=0.5),
        ("tags.learn.margin", l.margin, &mut p.margin, 0.0..=1.0),
    ] {
        if let Some(v) = v {
            if !(v.is_finite() && range.contains(&v)) {
                return Err((
                    key,
                    format!("must lie in [{}, {}]", range.start(), range.end()),
                ));
            }
            *slot = v;
        }
    }
    if let Some(h) = l.hidden {
        if h.is_empty() || h.len() > 8 || h.iter().any(|&w| w == 0 || w > 4096) {
            return Err((
                "tags.learn.hidden",
                "1 to 8 layer widths, each 1..=4096".into(),
            ));
        }
        p.train.hidden = h;
    }
    if let Some(a) = l.antenna {
        p.antenna = a;
    }
    Ok(p)
}

/// Whether all points lie on one line (within 1 mm² of cross product).
fn collinear<'a>(points: impl IntoIterator<Item = &'a [f64; 3]>) -> bool {
    let p: Vec<[f64; 3]> = points.into_iter().copied().collect();
    let sub = |a: [f64; 3], b: [f64; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let Some(&first) = p.first() else {
        return true;
    };
    let Some(dir) = p
        .iter()
        .map(|q| sub(*q, first))
        .find(|v| v.iter().any(|c| c.abs() > 1e-3))
    else {
        return true;
    };
    p.iter().all(|q| {
        let v = sub(*q, first);
        let cross = [
            dir[1] * v[2] - dir[2] * v[1],
            dir[2] * v[0] - dir[0] * v[2],
            dir[0] * v[1] - dir[1] * v[0],
        ];
        cross.iter().map(|c| c * c).sum::<f64>().sqrt() <= 1e-3
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_floor_keeps_a_wall_margin_named_in_its_errors() {
        let box_floor = "site = \"home\"\n[floor]\nmin = [0.0, 0.0]\nmax = [4.0, 3.0]\n";
        let c = Config::from_toml_str(box_floor, None, &Overrides::default()).unwrap();
        let f = c.core.floor.unwrap();
        assert_eq!(f.margin_m, DEFAULT_WALL_MARGIN_M);
        assert!(!f.contains([0.1, 1.0]) && f.contains([0.5, 1.0]));
        let none = format!("{box_floor}wall_margin_m = 0.0\n");
        let c = Config::from_toml_str(&none, None, &Overrides::default()).unwrap();
        assert!(c.core.floor.unwrap().contains([0.0, 1.0]));
        for bad in ["-0.1", "1.5", "nan"] {
            let text = format!("{box_floor}wall_margin_m = {bad}\n");
            let e = Config::from_toml_str(&text, None, &Overrides::default())
                .unwrap_err()
                .to_string();
            assert!(e.contains("floor.wall_margin_m"), "{bad}: {e}");
        }
        // 1 m along the walls of a 1.5 m wide corridor leaves no floor.
        let narrow =
            "site = \"home\"\n[floor]\nmin = [0.0, 0.0]\nmax = [1.5, 6.0]\nwall_margin_m = 1.0\n";
        let e = Config::from_toml_str(narrow, None, &Overrides::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("floor.wall_margin_m") && e.contains("leaves no floor"),
            "{e}"
        );
    }

    #[test]
    fn encounters_are_set_and_checked_under_tracker() {
        let read = |keys: &str| {
            Config::from_toml_str(
                &format!("site = \"home\"\n[tracker]\n{keys}"),
                None,
                &Overrides::default(),
            )
        };
        let c =
            read("encounter_m = 0.8\nencounter_exit_m = 1.2\nencounter_tempering = 0.1\n").unwrap();
        let p = c.core.tracker;
        assert_eq!(
            (p.encounter_m, p.encounter_exit_m, p.encounter_tempering),
            (0.8, 1.2, 0.1)
        );
        // Off needs no exit distance; an exit nearer than the start is refused, by name.
        assert_eq!(
            read("encounter_m = 0\n").unwrap().core.tracker.encounter_m,
            0.0
        );
        let e = read("encounter_m = 1.5\n").unwrap_err().to_string();
        assert!(e.contains("tracker.encounter_exit_m"), "{e}");
        let e = read("encounter_speed = -1\n").unwrap_err().to_string();
        assert!(e.contains("tracker.encounter_speed"), "{e}");
    }

    #[test]
    fn trail_settings_are_checked_and_named() {
        let c = Config::from_toml_str("site = \"home\"\n", None, &Overrides::default()).unwrap();
        assert_eq!(c.core.trail, crate::trail::TrailParams::default());
        let text = "site = \"home\"\n[trail]\nlag_s = 0\nwindow_s = 1.5\n";
        let c = Config::from_toml_str(text, None, &Overrides::default()).unwrap();
        assert_eq!((c.core.trail.lag_s, c.core.trail.window_s), (0.0, 1.5));
        for (key, bad) in [
            ("lag_s", "-0.5"),
            ("lag_s", "11"),
            ("lag_s", "nan"),
            ("window_s", "0"),
            ("window_s", "inf"),
        ] {
            let text = format!("site = \"home\"\n[trail]\n{key} = {bad}\n");
            let e = Config::from_toml_str(&text, None, &Overrides::default())
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("trail.{key}")), "{key} = {bad}: {e}");
        }
        let e = Config::from_toml_str(
            "site = \"home\"\n[trail]\nlag = 1\n",
            None,
            &Overrides::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("lag"), "{e}");
    }

    #[test]
    fn the_tags_aoa_settings_apply_to_both_filters() {
        let text = "site = \"lab\"\n[tags]\nids = [9]\naoa = false\naoa_floor = 0.1\n\
                    aoa_tempering = 0.5\naoa_evidence_hz = 0\n";
        let c = Config::from_toml_str(text, None, &Overrides::default()).unwrap();
        let (f, imu) = (&c.core.tags.filter, &c.core.tags.imu_filter);
        assert!(!f.use_aoa && !imu.use_aoa);
        assert_eq!((f.aoa_floor, imu.aoa_floor), (0.1, 0.1));
        assert_eq!((f.aoa_tempering, imu.aoa_tempering), (0.5, 0.5));
        assert_eq!((f.aoa_evidence_hz, imu.aoa_evidence_hz), (None, None));
        // Defaults: the same in both.
        let c = Config::from_toml_str("site = \"lab\"\n", None, &Overrides::default()).unwrap();
        let (f, imu) = (&c.core.tags.filter, &c.core.tags.imu_filter);
        assert_eq!(f.aoa_floor, imu.aoa_floor);
        assert_eq!(f.aoa_evidence_hz, imu.aoa_evidence_hz);
        assert_eq!(f.use_aoa, imu.use_aoa);
        assert_eq!(imu.height, None);
    }

    #[test]
    fn an_imu_tags_height_is_estimated_when_asked() {
        let text = "site = \"lab\"\n[tags]\nids = [9]\nheight_m = 1.0\nestimate_height = true\n";
        let c = Config::from_toml_str(text, None, &Overrides::default()).unwrap();
        assert_eq!(c.core.tags.height_m, 1.0);
        assert_eq!(
            c.core.tags.imu_filter.height,
            Some(crate::imu_tag_filter::ImuHeightParams::default())
        );
        let off = text.replace("true", "false");
        let c = Config::from_toml_str(&off, None, &Overrides::default()).unwrap();
        assert_eq!(c.core.tags.imu_filter.height, None);
        let one = format!("{text}anchor_height_m = 1.2\n");
        let e = Config::from_toml_str(&one, None, &Overrides::default()).unwrap_err();
        assert!(e.to_string().contains("tags.estimate_height"), "{e}");
        let bad = text.replace("true", "1");
        let e = Config::from_toml_str(&bad, None, &Overrides::default()).unwrap_err();
        assert!(e.to_string().contains("estimate_height"), "{e}");
    }
}
