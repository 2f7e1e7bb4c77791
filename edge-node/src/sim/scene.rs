//! The scene of a simulation: room, devices, people, tags and radio settings, read from TOML.
//!
//! Every field has a documented default where one makes sense; unknown keys are refused so a
//! typo cannot silently fall back to a default. See `edge-node/scenes/` for examples.

use cirrus_protocol::capture::{CaptureDevice, Header};
use cirrus_protocol::{DeviceId, Name};
use serde::{Deserialize, Serialize};

/// A whole scene.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Site name written into captures.
    #[serde(default = "default_site")]
    pub site: String,
    /// Seed of every random draw: the same scene and seed give identical output.
    #[serde(default)]
    pub seed: u64,
    /// The room.
    pub room: Room,
    /// Radio settings shared by all devices.
    #[serde(default)]
    pub radio: RadioSettings,
    /// Propagation and receiver settings.
    #[serde(default)]
    pub channel: ChannelSettings,
    /// Two-way ranging between devices.
    #[serde(default)]
    pub ranging: RangingSettings,
    /// The fixed radios.
    #[serde(rename = "device")]
    pub devices: Vec<Device>,
    /// Static scatterers: furniture, appliances.
    #[serde(default, rename = "clutter", skip_serializing_if = "Vec::is_empty")]
    pub clutter: Vec<Scatterer>,
    /// People.
    #[serde(default, rename = "person", skip_serializing_if = "Vec::is_empty")]
    pub people: Vec<PersonSpec>,
    /// Tagged, moving devices (a robot vacuum).
    #[serde(default, rename = "tag", skip_serializing_if = "Vec::is_empty")]
    pub tags: Vec<TagSpec>,
}

fn default_site() -> String {
    "sim".into()
}

/// The room: a polygon of walls (or a rectangle) with a floor and a ceiling.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Room {
    /// A rectangle from (0, 0) to (width, depth), metres. Give this or `walls`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<[f64; 2]>,
    /// Wall corners in order, metres (a simple polygon). Give this or `size`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub walls: Option<Vec<[f64; 2]>>,
    /// Ceiling height, metres.
    #[serde(default = "default_height")]
    pub height: f64,
    /// Amplitude reflection coefficient of the walls.
    #[serde(default = "default_wall")]
    pub wall_reflection: f64,
    /// Amplitude reflection coefficient of the floor.
    #[serde(default = "default_floor")]
    pub floor_reflection: f64,
    /// Amplitude reflection coefficient of the ceiling.
    #[serde(default = "default_ceiling")]
    pub ceiling_reflection: f64,
}

fn default_height() -> f64 {
    2.5
}
fn default_wall() -> f64 {
    0.4
}
fn default_floor() -> f64 {
    0.3
}
fn default_ceiling() -> f64 {
    0.25
}

impl Room {
    /// The wall polygon's corners.
    pub fn corners(&self) -> Vec<[f64; 2]> {
        match (&self.walls, self.size) {
            (Some(w), _) => w.clone(),
            (None, Some([w, d])) => vec![[0.0, 0.0], [w, 0.0], [w, d], [0.0, d]],
            (None, None) => Vec::new(),
        }
    }
}

/// A fixed radio.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Device {
    /// Its id (16-bit short address).
    pub id: u16,
    /// Antenna position, metres.
    pub pos: [f64; 3],
    /// Uncalibrated antenna delay (transmit + receive), ns: biases every range by c·delay/2.
    #[serde(default)]
    pub antenna_delay_ns: f64,
    /// Clock frequency offset, parts per million.
    #[serde(default)]
    pub clock_ppm: f64,
    /// Whether the capture header gives its position (as if surveyed).
    #[serde(default)]
    pub surveyed: bool,
    /// The attitude of its antenna, degrees: roll, pitch, yaw (Z-Y-X, as a capture header's
    /// `attitude`, docs/capture-format.md). With it the antenna is directional: every range
    /// of this device carries the bias of [`super::channel::anchor_range_bias`] in the
    /// direction of the other device, seen in this frame; a surveyed device's header gives it.
    /// Without it the antenna adds no direction-dependent bias.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub attitude_deg: Option<[f64; 3]>,
    /// Frames this device broadcasts per second, overriding `radio.rate_hz`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
}

/// A point scatterer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scatterer {
    /// Position, metres.
    pub pos: [f64; 3],
    /// Bistatic reflectivity (amplitude, metres: the path amplitude is this / (d₁·d₂)
    /// relative to a direct path's 1/d).
    pub reflectivity: f64,
}

/// How a person moves.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PersonKind {
    /// Random waypoints in the room with pauses between them.
    Walker,
    /// A scripted path through `waypoints`.
    Path,
    /// Standing or sitting still at `pos`.
    Still,
    /// Carrying the hand-held tag `tag`: they walk its smooth path at its speed, the tag's
    /// position on the floor theirs. A calibration walk: the tag's positions tell where the
    /// person is. The tag is then inside their body, so every range it makes passes through
    /// it (`ranging.body_extra_m`): the range + IMU filter places such a tag about 0.66 m rms
    /// off, against 0.07 m with `body_extra_m = 0` (docs/fusion.md, "Against a carried tag").
    Carrier,
}

/// Standing or sitting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Posture {
    /// Standing.
    #[default]
    Standing,
    /// Sitting (the torso lower, legs still).
    Sitting,
}

/// One person.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PersonSpec {
    /// Name in the ground truth.
    pub id: String,
    /// How they move.
    pub kind: PersonKind,
    /// Walking speed, m/s (walker, path).
    #[serde(default = "default_speed")]
    pub speed: f64,
    /// Pause at each waypoint, seconds: [min, max] (walker, path).
    #[serde(default = "default_pause")]
    pub pause_s: [f64; 2],
    /// Start position (walker; default: a random point).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start: Option<[f64; 2]>,
    /// Waypoints (path), walked in order and looped.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub waypoints: Vec<[f64; 2]>,
    /// Position (still).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pos: Option<[f64; 2]>,
    /// Posture (still).
    #[serde(default)]
    pub posture: Posture,
    /// The id of the hand-held tag they carry (carrier).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tag: Option<u16>,
}

fn default_speed() -> f64 {
    1.0
}
fn default_pause() -> [f64; 2] {
    [0.0, 3.0]
}

/// How a tag moves.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TagMotion {
    /// A robot vacuum: differential drive, straight between the waypoints and turning on the
    /// spot at each, with wheel odometry.
    #[default]
    Robot,
    /// Carried by hand at a fixed height: a smooth path (the uniform cubic B-spline whose
    /// control points are the waypoints, looped, one segment per `mean leg / speed`), pointed
    /// `sway_rad` either side of the walking direction (period 7 s), rolled and pitched by up
    /// to `tilt_rad` (level by default), with an IMU.
    HandHeld,
    /// A small multirotor (thesis P2's quadcopter): the hand-held tag's smooth path at
    /// `height` ± `height_swing_m`, yawing about its thrust axis at `turn_rate` (plus
    /// `sway_rad`'s sway), and tilted so that the thrust axis (its z) lies along p̈ + g: its
    /// accelerometer reads the thrust alone, plus the motors' vibration (`acc_noise`).
    Flying,
}

/// A tag: a robot vacuum (differential drive through waypoints, wheel odometry), or a hand-held
/// or flying tag with an IMU.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagSpec {
    /// Its device id.
    pub id: u16,
    /// How it moves.
    #[serde(default)]
    pub motion: TagMotion,
    /// Waypoints, driven in order and looped (hand-held: the path's control points).
    pub waypoints: Vec<[f64; 2]>,
    /// Driving speed, m/s.
    #[serde(default = "default_tag_speed")]
    pub speed: f64,
    /// Turning rate on the spot, rad/s (flying: its steady rate of yaw).
    #[serde(default = "default_turn")]
    pub turn_rate: f64,
    /// Antenna height, metres.
    #[serde(default = "default_tag_height")]
    pub height: f64,
    /// Wheel-odometry rate, Hz.
    #[serde(default = "default_odo_rate")]
    pub odometry_hz: f64,
    /// Odometry noise: standard deviation as a fraction of the distance travelled.
    #[serde(default = "default_odo_noise")]
    pub odometry_noise: f64,
    /// Odometry heading noise, radians per radian turned (plus a small floor per step).
    #[serde(default = "default_odo_heading_noise")]
    pub heading_noise: f64,
    /// Uncalibrated antenna delay, ns.
    #[serde(default)]
    pub antenna_delay_ns: f64,
    /// Clock frequency offset, ppm.
    #[serde(default)]
    pub clock_ppm: f64,
    /// Frames the tag broadcasts per second, overriding `radio.rate_hz`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rate_hz: Option<f64>,
    /// Hand-held: how far the tag is turned either side of the walking direction, rad.
    #[serde(default = "default_sway")]
    pub sway_rad: f64,
    /// Hand-held: how far the tag rolls and pitches, rad (0: held level). Roll sways with a
    /// 4.3 s period, pitch by 0.8 of it with a 6.1 s period.
    #[serde(default)]
    pub tilt_rad: f64,
    /// Hand-held: how far the tag is raised and lowered about `height`, m (0: held at
    /// `height`). It follows a sine of period 5.7 s, as a hand lifts and lowers a phone.
    #[serde(default)]
    pub height_swing_m: f64,
    /// Hand-held: IMU samples per second.
    #[serde(default = "default_imu_hz")]
    pub imu_hz: f64,
    /// Hand-held: accelerometer noise per axis and sample, m/s².
    #[serde(default = "default_acc_noise")]
    pub acc_noise: f64,
    /// Hand-held: gyroscope noise per axis and sample, rad/s.
    #[serde(default = "default_gyr_noise")]
    pub gyr_noise: f64,
    /// Hand-held: accelerometer bias (tag frame: forward, left, up), m/s².
    #[serde(default)]
    pub acc_bias: [f64; 3],
    /// Hand-held: gyroscope bias, rad/s.
    #[serde(default)]
    pub gyr_bias: [f64; 3],
}

impl TagSpec {
    /// Whether the tag carries an IMU (hand-held or flying) rather than wheel odometry.
    pub fn has_imu(&self) -> bool {
        matches!(self.motion, TagMotion::HandHeld | TagMotion::Flying)
    }

    /// Whether the tag rolls and pitches (its IMU's axes are not level).
    pub fn tilts(&self) -> bool {
        self.motion == TagMotion::Flying || self.tilt_rad > 0.0
    }
}

fn default_sway() -> f64 {
    0.5
}
fn default_imu_hz() -> f64 {
    200.0
}
fn default_acc_noise() -> f64 {
    0.05
}
fn default_gyr_noise() -> f64 {
    0.005
}
fn default_tag_speed() -> f64 {
    0.25
}
fn default_turn() -> f64 {
    1.0
}
fn default_tag_height() -> f64 {
    0.1
}
fn default_odo_rate() -> f64 {
    66.0
}
fn default_odo_noise() -> f64 {
    0.02
}
fn default_odo_heading_noise() -> f64 {
    0.02
}

/// Radio settings shared by all devices.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RadioSettings {
    /// UWB channel: 1, 2, 3, 4, 5 or 7.
    pub channel: u8,
    /// Pulse repetition frequency, MHz: 16 or 64.
    pub prf_mhz: u32,
    /// Preamble length, symbols.
    pub preamble_symbols: u32,
    /// Data rate, kbit/s: 110, 850 or 6800.
    pub data_rate_kbps: u32,
    /// Payload of each broadcast frame, bytes.
    pub payload_bytes: u32,
    /// Frames each device broadcasts per second (Poisson, ALOHA).
    pub rate_hz: f64,
    /// Probability that a frame overlapped by another device's is lost rather than received
    /// corrupted.
    pub collision_loss: f64,
}

impl Default for RadioSettings {
    /// The DW1000 settings of thesis P5 (Table 3) at its 188 Hz per channel.
    fn default() -> Self {
        Self {
            channel: 2,
            prf_mhz: 64,
            preamble_symbols: 128,
            data_rate_kbps: 6800,
            payload_bytes: 20,
            rate_hz: 188.0,
            collision_loss: 0.5,
        }
    }
}

impl RadioSettings {
    /// Carrier frequency of the channel, GHz.
    pub fn carrier_ghz(&self) -> f64 {
        match self.channel {
            1 => 3.4944,
            2 => 3.9936,
            3 => 4.4928,
            4 => 3.9936,
            5 => 6.4896,
            _ => 6.4896,
        }
    }

    /// Air time of one frame, seconds: preamble and SFD symbols, PHY header, payload.
    pub fn frame_seconds(&self) -> f64 {
        // Preamble symbol: 496 chips of 499.2 MHz at 16 MHz PRF (993.6 ns), 508 at 64 MHz
        // (1017.6 ns) (DW1000 user manual).
        let chips = if self.prf_mhz == 16 { 496.0 } else { 508.0 };
        let symbol = chips / 499.2e6;
        let sfd = if self.data_rate_kbps == 110 {
            64.0
        } else {
            8.0
        };
        // PHR: 21 bits at 850 kbit/s (110 kbit/s for the 110 kbit/s mode).
        let phr_rate = if self.data_rate_kbps == 110 {
            110e3
        } else {
            850e3
        };
        let data_bits = f64::from(self.payload_bytes) * 8.0 * 1.2; // with Reed–Solomon parity
        (f64::from(self.preamble_symbols) + sfd) * symbol
            + 21.0 / phr_rate
            + data_bits / (f64::from(self.data_rate_kbps) * 1e3)
    }
}

/// Propagation and receiver settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChannelSettings {
    /// Accumulator amplitude of a direct path at 1 m for a full 128-symbol accumulation.
    pub amplitude_at_1m: f64,
    /// Receiver noise, standard deviation per I/Q component, accumulator units (128 symbols).
    pub noise_sigma: f64,
    /// Standard deviation of the chip's first-path estimate, samples, on a clear line of sight.
    pub fp_error_samples: f64,
    /// Probability that the first path is detected 2–6 samples late.
    pub late_fp_probability: f64,
    /// Width (standard deviation of the envelope) of the received pulse, ns.
    pub pulse_sigma_ns: f64,
    /// How much a body on the line of sight attenuates the direct path (amplitude factor).
    pub body_shadow: f64,
}

impl Default for ChannelSettings {
    fn default() -> Self {
        Self {
            amplitude_at_1m: 15_000.0,
            noise_sigma: 25.0,
            fp_error_samples: 0.08,
            late_fp_probability: 0.002,
            pulse_sigma_ns: 0.8,
            body_shadow: 0.25,
        }
    }
}

/// Two-way ranging between every pair of devices (tags included).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RangingSettings {
    /// Exchanges per second per pair; 0 turns ranging off.
    pub rate_hz: f64,
    /// Standard deviation of a range, metres, on a clear line of sight.
    pub std_m: f64,
    /// Extra range when a body blocks the line of sight, metres (at full blockage).
    pub body_extra_m: f64,
}

impl Default for RangingSettings {
    fn default() -> Self {
        Self {
            rate_hz: 5.0,
            std_m: 0.03,
            body_extra_m: 0.25,
        }
    }
}

/// A scene that cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SceneError {
    /// Not TOML, an unknown key, or a wrong type.
    #[error("{0}")]
    Toml(String),
    /// A value out of range.
    #[error("`{key}` {reason}")]
    Invalid {
        /// The key, dotted, with an index for repeated tables.
        key: String,
        /// What is wrong.
        reason: String,
    },
}

fn invalid(key: impl Into<String>, reason: impl Into<String>) -> SceneError {
    SceneError::Invalid {
        key: key.into(),
        reason: reason.into(),
    }
}

impl Scene {
    /// Parse and validate a scene.
    pub fn from_toml_str(text: &str) -> Result<Self, SceneError> {
        let s: Scene = toml::from_str(text).map_err(|e| SceneError::Toml(e.to_string()))?;
        s.validate()?;
        Ok(s)
    }

    /// The tag a person of the scene names (`person.tag`), if the scene has it.
    pub fn carried_tag(&self, person: &PersonSpec) -> Option<&TagSpec> {
        person
            .tag
            .and_then(|id| self.tags.iter().find(|t| t.id == id))
    }

    /// The scene as TOML (reads back to an equal scene).
    pub fn to_toml_string(&self) -> String {
        // Serialising plain data with string keys cannot fail.
        toml::to_string(self).unwrap_or_default()
    }

    /// The header of a capture of this scene: every device and tag, with the positions of the
    /// devices marked `surveyed`.
    pub fn capture_header(&self) -> Result<Header, SceneError> {
        Ok(Header {
            site: Name::new(self.site.clone()).map_err(|e| invalid("site", e.to_string()))?,
            radio: "dw1000".into(),
            sample_period_ns: cirrus_protocol::DW1000_SAMPLE_PERIOD_NS,
            preamble_symbols: self.radio.preamble_symbols,
            devices: self
                .devices
                .iter()
                .map(|d| CaptureDevice {
                    id: DeviceId(d.id),
                    pos: d.surveyed.then_some(d.pos),
                    attitude: d
                        .attitude_deg
                        .filter(|_| d.surveyed)
                        .map(|a| a.map(f64::to_radians)),
                })
                .chain(self.tags.iter().map(|t| CaptureDevice {
                    id: DeviceId(t.id),
                    pos: None,
                    attitude: None,
                }))
                .collect(),
        })
    }

    /// Check every value.
    pub fn validate(&self) -> Result<(), SceneError> {
        cirrus_protocol::Name::new(self.site.clone())
            .map_err(|e| invalid("site", e.to_string()))?;
        let corners = self.room.corners();
        match (&self.room.walls, self.room.size) {
            (Some(_), Some(_)) => return Err(invalid("room", "give `size` or `walls`, not both")),
            (None, None) => return Err(invalid("room", "needs `size` or `walls`")),
            _ => {}
        }
        if corners.len() < 3 || polygon_area(&corners).abs() < 1e-6 {
            return Err(invalid(
                "room.walls",
                "needs at least 3 corners enclosing an area",
            ));
        }
        if corners.iter().flatten().any(|v| !v.is_finite()) {
            return Err(invalid("room.walls", "must be finite"));
        }
        if !(self.room.height.is_finite() && self.room.height > 0.5) {
            return Err(invalid("room.height", "must exceed 0.5 m"));
        }
        for (key, v) in [
            ("room.wall_reflection", self.room.wall_reflection),
            ("room.floor_reflection", self.room.floor_reflection),
            ("room.ceiling_reflection", self.room.ceiling_reflection),
            ("radio.collision_loss", self.radio.collision_loss),
            (
                "channel.late_fp_probability",
                self.channel.late_fp_probability,
            ),
            ("channel.body_shadow", self.channel.body_shadow),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(invalid(key, "must lie in [0, 1]"));
            }
        }
        if ![1, 2, 3, 4, 5, 7].contains(&self.radio.channel) {
            return Err(invalid("radio.channel", "must be 1, 2, 3, 4, 5 or 7"));
        }
        if ![16, 64].contains(&self.radio.prf_mhz) {
            return Err(invalid("radio.prf_mhz", "must be 16 or 64"));
        }
        if ![64, 128, 256, 512, 1024, 1536, 2048, 4096].contains(&self.radio.preamble_symbols) {
            return Err(invalid(
                "radio.preamble_symbols",
                "must be a DW1000 preamble length (64 … 4096)",
            ));
        }
        if ![110, 850, 6800].contains(&self.radio.data_rate_kbps) {
            return Err(invalid("radio.data_rate_kbps", "must be 110, 850 or 6800"));
        }
        if !(self.radio.rate_hz.is_finite()
            && self.radio.rate_hz >= 0.0
            && self.radio.rate_hz <= 2000.0)
        {
            return Err(invalid("radio.rate_hz", "must lie in [0, 2000]"));
        }
        let c = &self.channel;
        for (key, v) in [
            ("channel.amplitude_at_1m", c.amplitude_at_1m),
            ("channel.pulse_sigma_ns", c.pulse_sigma_ns),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(key, "must be positive"));
            }
        }
        for (key, v) in [
            ("channel.noise_sigma", c.noise_sigma),
            ("channel.fp_error_samples", c.fp_error_samples),
            ("ranging.rate_hz", self.ranging.rate_hz),
            ("ranging.std_m", self.ranging.std_m),
            ("ranging.body_extra_m", self.ranging.body_extra_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(key, "must be a non-negative number"));
            }
        }
        for (i, r) in self.radio_rates().into_iter().enumerate() {
            if !(r.is_finite() && (0.0..=2000.0).contains(&r)) {
                return Err(invalid(
                    format!("radio {i}: rate_hz"),
                    "must lie in [0, 2000]",
                ));
            }
        }
        let inside = |p: [f64; 2]| point_in_polygon(p, &corners);
        let mut ids = std::collections::BTreeSet::new();
        if self.devices.len() + self.tags.len() < 2 {
            return Err(invalid("device", "a scene needs at least two radios"));
        }
        for (i, d) in self.devices.iter().enumerate() {
            if !ids.insert(d.id) {
                return Err(invalid(
                    format!("device[{i}].id"),
                    format!("{} is used twice", d.id),
                ));
            }
            if !inside([d.pos[0], d.pos[1]]) || !(0.0..=self.room.height).contains(&d.pos[2]) {
                return Err(invalid(
                    format!("device[{i}].pos"),
                    "must lie inside the room",
                ));
            }
            if !(d.antenna_delay_ns.is_finite()
                && d.clock_ppm.is_finite()
                && d.clock_ppm.abs() <= 100.0)
            {
                return Err(invalid(
                    format!("device[{i}].clock_ppm"),
                    "must be finite, |ppm| ≤ 100",
                ));
            }
            if d.attitude_deg
                .is_some_and(|a| !a.iter().all(|v| v.is_finite()))
            {
                return Err(invalid(
                    format!("device[{i}].attitude_deg"),
                    "must be three finite angles",
                ));
            }
        }
        for (i, t) in self.tags.iter().enumerate() {
            if !ids.insert(t.id) {
                return Err(invalid(
                    format!("tag[{i}].id"),
                    format!("{} is used twice", t.id),
                ));
            }
            if t.waypoints.len() < 2 || !t.waypoints.iter().all(|&w| inside(w)) {
                return Err(invalid(
                    format!("tag[{i}].waypoints"),
                    "needs at least 2 points inside the room",
                ));
            }
            if !(t.speed > 0.0
                && t.turn_rate > 0.0
                && t.odometry_hz > 0.0
                && t.odometry_noise >= 0.0
                && t.heading_noise >= 0.0)
            {
                return Err(invalid(
                    format!("tag[{i}]"),
                    "speed, turn_rate, odometry_hz must be positive",
                ));
            }
            if t.motion == TagMotion::Flying && t.tilt_rad != 0.0 {
                return Err(invalid(
                    format!("tag[{i}].tilt_rad"),
                    "a flying tag's tilt follows its thrust: leave tilt_rad out",
                ));
            }
            if t.has_imu() {
                if t.waypoints.len() < 3 {
                    return Err(invalid(
                        format!("tag[{i}].waypoints"),
                        "a hand-held or flying tag's path needs at least 3 control points",
                    ));
                }
                let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
                if !(t.imu_hz > 0.0
                    && t.imu_hz <= 2000.0
                    && t.acc_noise >= 0.0
                    && t.gyr_noise >= 0.0
                    && t.sway_rad.abs() <= 1.5
                    && (0.0..=0.8).contains(&t.tilt_rad)
                    && finite(&t.acc_bias)
                    && finite(&t.gyr_bias))
                {
                    return Err(invalid(
                        format!("tag[{i}]"),
                        "imu_hz must lie in (0, 2000], noises must be ≥ 0, |sway_rad| ≤ 1.5, tilt_rad in [0, 0.8], biases finite",
                    ));
                }
                let (lo, hi) = (t.height - t.height_swing_m, t.height + t.height_swing_m);
                if t.height_swing_m != 0.0
                    && !((0.0..=1.0).contains(&t.height_swing_m)
                        && lo >= 0.05
                        && hi <= self.room.height)
                {
                    return Err(invalid(
                        format!("tag[{i}].height_swing_m"),
                        "must lie in [0, 1] m and keep the tag between 0.05 m and the ceiling",
                    ));
                }
            } else if t.height_swing_m != 0.0 {
                return Err(invalid(
                    format!("tag[{i}].height_swing_m"),
                    "only a hand-held or flying tag is raised and lowered",
                ));
            }
        }
        for (i, p) in self.people.iter().enumerate() {
            let key = |k: &str| format!("person[{i}].{k}");
            if !(p.speed.is_finite() && p.speed > 0.0 && p.speed < 3.0) {
                return Err(invalid(key("speed"), "must lie in (0, 3) m/s"));
            }
            if !(p.pause_s[0] >= 0.0 && p.pause_s[1] >= p.pause_s[0]) {
                return Err(invalid(
                    key("pause_s"),
                    "must be [min, max] with 0 ≤ min ≤ max",
                ));
            }
            match p.kind {
                PersonKind::Walker => {
                    if let Some(s) = p.start {
                        if !inside(s) {
                            return Err(invalid(key("start"), "must lie inside the room"));
                        }
                    }
                }
                PersonKind::Path => {
                    if p.waypoints.len() < 2 || !p.waypoints.iter().all(|&w| inside(w)) {
                        return Err(invalid(
                            key("waypoints"),
                            "needs at least 2 points inside the room",
                        ));
                    }
                }
                PersonKind::Still => match p.pos {
                    Some(pos) if inside(pos) => {}
                    _ => {
                        return Err(invalid(
                            key("pos"),
                            "a still person needs a position inside the room",
                        ))
                    }
                },
                PersonKind::Carrier => {
                    if !self
                        .carried_tag(p)
                        .is_some_and(|t| t.motion == TagMotion::HandHeld)
                    {
                        return Err(invalid(
                            key("tag"),
                            "a carrier needs the id of a hand-held tag of the scene",
                        ));
                    }
                }
            }
            if p.tag.is_some() && p.kind != PersonKind::Carrier {
                return Err(invalid(key("tag"), "only a carrier carries a tag"));
            }
        }
        Ok(())
    }

    /// Broadcast rate of every radio, fixed devices first, Hz.
    pub fn radio_rates(&self) -> Vec<f64> {
        let r = self.radio.rate_hz;
        self.devices
            .iter()
            .map(|d| d.rate_hz.unwrap_or(r))
            .chain(self.tags.iter().map(|t| t.rate_hz.unwrap_or(r)))
            .collect()
    }

    /// Every radio's id, fixed devices first.
    pub fn radio_ids(&self) -> Vec<u16> {
        self.devices
            .iter()
            .map(|d| d.id)
            .chain(self.tags.iter().map(|t| t.id))
            .collect()
    }
}

/// Signed area of a polygon (shoelace).
pub fn polygon_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            a[0] * b[1] - b[0] * a[1]
        })
        .sum::<f64>()
        / 2.0
}

/// Distance from `q` to the nearest edge of the polygon `p` (∞ for no corners).
pub fn distance_to_outline(q: [f64; 2], p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    (0..n)
        .map(|i| {
            let (a, b) = (p[i], p[(i + 1) % n]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len2 = dx * dx + dy * dy;
            let u = if len2 > 0.0 {
                (((q[0] - a[0]) * dx + (q[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (px, py) = (a[0] + u * dx, a[1] + u * dy);
            ((q[0] - px).powi(2) + (q[1] - py).powi(2)).sqrt()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Whether `q` lies inside the polygon `p` (even–odd rule).
pub fn point_in_polygon(q: [f64; 2], p: &[[f64; 2]]) -> bool {
    let n = p.len();
    let mut inside = false;
    for i in 0..n {
        let (a, b) = (p[i], p[(i + 1) % n]);
        if (a[1] > q[1]) != (b[1] > q[1]) {
            let x = a[0] + (q[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
            if q[0] < x {
                inside = !inside;
            }
        }
    }
    inside
}
