//! Messages that cross zenoh: between edge nodes and the fusion service, and from the fusion
//! service to home automation.
//!
//! Two encodings, chosen by who reads the key (see `docs/mesh-messages.md`):
//! - **High-rate node keys** (`…/node/<id>/tp|range|cir|odom|imu`) carry [`NodeMessage`]s as one
//!   format-version byte ([`MESH_VERSION`]) followed by the postcard body. Compact, for the
//!   hundreds of messages per second per node.
//! - **Keys home automation reads** (status, map, tracks, tag poses, presence, state answers)
//!   carry [`JsonMessage`]s as a JSON object with a `"v"` version member beside the fields, sent
//!   with zenoh's JSON encoding so any client in any language can read them.
//!
//! Times `t` are seconds on the site's common clock (Unix time on NTP-synchronised hosts).
//! Decoding never panics: an unknown version, a malformed body, trailing bytes or a non-finite
//! number is a [`MeshError`].

use alloc::string::String;
use alloc::vec::Vec;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::link::Complex16;
use crate::{DeviceId, Invalid, Name};

/// Format version of every mesh message, postcard and JSON alike.
pub const MESH_VERSION: u8 = 1;

/// Samples in a [`CirWindow`]: 2 before the first-path sample to 8 after it (thesis P4 §3.1).
pub const CIR_WINDOW_LEN: usize = 11;

/// Index of the first-path sample within a [`CirWindow`].
pub const CIR_WINDOW_FP: usize = 2;

/// Why a mesh message could not be encoded or decoded.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum MeshError {
    /// A zero-length payload: not even a version byte.
    #[error("empty payload")]
    Empty,
    /// A format version this build does not speak.
    #[error("unsupported message version {found} (this build speaks version {MESH_VERSION})")]
    UnsupportedVersion {
        /// The version the payload carries.
        found: u64,
    },
    /// The postcard body does not decode as the expected message.
    #[error("malformed body: {0}")]
    Body(postcard::Error),
    /// The body decoded but bytes were left over: sender and receiver disagree on the layout.
    #[error("{0} unexpected trailing bytes after the body")]
    TrailingBytes(usize),
    /// The JSON does not decode as the expected message.
    #[error("malformed JSON: {0}")]
    Json(String),
    /// The message breaks an invariant (non-finite number, self-channel, …).
    #[error("invalid message: {0}")]
    Invalid(Invalid),
}

/// A message of the high-rate node keys, sent as version byte + postcard.
pub trait NodeMessage: Serialize + DeserializeOwned {
    /// Check what the type cannot express.
    fn validate(&self) -> Result<(), Invalid>;
}

/// Encode a node message: [`MESH_VERSION`] followed by its postcard body.
pub fn encode<T: NodeMessage>(msg: &T) -> Result<Vec<u8>, MeshError> {
    msg.validate().map_err(MeshError::Invalid)?;
    let mut out = Vec::with_capacity(64);
    out.push(MESH_VERSION);
    postcard::to_extend(msg, out).map_err(MeshError::Body)
}

/// Decode a node message written by [`encode`].
pub fn decode<T: NodeMessage>(bytes: &[u8]) -> Result<T, MeshError> {
    let (&version, body) = bytes.split_first().ok_or(MeshError::Empty)?;
    if version != MESH_VERSION {
        return Err(MeshError::UnsupportedVersion {
            found: version.into(),
        });
    }
    let (msg, rest) = postcard::take_from_bytes::<T>(body).map_err(MeshError::Body)?;
    if !rest.is_empty() {
        return Err(MeshError::TrailingBytes(rest.len()));
    }
    msg.validate().map_err(MeshError::Invalid)?;
    Ok(msg)
}

/// How strongly a target path stood out (thesis P5 eq. 5.14).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TpQuality {
    /// Segments of the detection window with a positive background-subtracted variance.
    pub segments: u8,
    /// Peak of the background-subtracted variance metric s̃ in that window.
    pub peak: f32,
}

/// A target-path delay detected on the channel `tx → rx` (thesis P5 §4.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TargetPath {
    /// Reception time of the CIR that yielded it.
    pub t: f64,
    /// Receiving device.
    pub rx: DeviceId,
    /// Transmitting device.
    pub tx: DeviceId,
    /// Delay of the target path after the first path, nanoseconds.
    pub delay_ns: f32,
    /// Detection strength.
    pub quality: TpQuality,
}

/// A distance measured between two devices.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Range {
    /// Measurement time.
    pub t: f64,
    /// One device (the initiator of the exchange).
    pub a: DeviceId,
    /// The other device.
    pub b: DeviceId,
    /// Distance, metres.
    pub range_m: f32,
    /// Standard deviation of `range_m`, metres.
    pub std_m: f32,
}

/// The 11 CIR samples around the first path that angle-of-arrival estimation uses
/// (thesis P4 §3.1): `samples[CIR_WINDOW_FP]` is the sample at floor(first-path index).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CirWindow {
    /// Reception time.
    pub t: f64,
    /// Receiving device.
    pub rx: DeviceId,
    /// Transmitting device.
    pub tx: DeviceId,
    /// First-path index minus its floor, in samples: in [0, 1).
    pub fp_offset: f32,
    /// Raw accumulator samples, from 2 before to 8 after the first-path sample.
    pub samples: [Complex16; CIR_WINDOW_LEN],
}

/// Wheel odometry of a tag over one interval, on the mesh clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    /// End of the interval.
    pub t: f64,
    /// The tag.
    pub device: DeviceId,
    /// Distance travelled, metres.
    pub dp_m: f32,
    /// Heading change, radians, counter-clockwise positive.
    pub dtheta_rad: f32,
    /// Length of the interval, seconds.
    pub dt_s: f32,
}

/// One inertial sample of a tag, on the mesh clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Imu {
    /// Sample time.
    pub t: f64,
    /// The tag.
    pub device: DeviceId,
    /// Specific force, m/s², in the tag's frame (x forward, y left, z up).
    pub acc: [f32; 3],
    /// Angular rate, rad/s, in the tag's frame.
    pub gyr: [f32; 3],
}

fn distinct(field: &'static str, a: DeviceId, b: DeviceId) -> Result<(), Invalid> {
    if a == b {
        Err(Invalid::new(field, "a channel needs two different devices"))
    } else {
        Ok(())
    }
}

impl NodeMessage for TargetPath {
    fn validate(&self) -> Result<(), Invalid> {
        Invalid::finite("t", self.t)?;
        distinct("tx", self.rx, self.tx)?;
        Invalid::finite("delay_ns", self.delay_ns)?;
        Invalid::finite("quality.peak", self.quality.peak)
    }
}

impl NodeMessage for Range {
    fn validate(&self) -> Result<(), Invalid> {
        Invalid::finite("t", self.t)?;
        distinct("b", self.a, self.b)?;
        Invalid::finite("range_m", self.range_m)?;
        Invalid::finite("std_m", self.std_m)?;
        if self.std_m < 0.0 {
            return Err(Invalid::new(
                "std_m",
                "a standard deviation cannot be negative",
            ));
        }
        Ok(())
    }
}

impl NodeMessage for CirWindow {
    fn validate(&self) -> Result<(), Invalid> {
        Invalid::finite("t", self.t)?;
        distinct("tx", self.rx, self.tx)?;
        if !(0.0..1.0).contains(&self.fp_offset) {
            return Err(Invalid::new("fp_offset", "must lie in [0, 1)"));
        }
        Ok(())
    }
}

impl NodeMessage for Odometry {
    fn validate(&self) -> Result<(), Invalid> {
        Invalid::finite("t", self.t)?;
        Invalid::finite("dp_m", self.dp_m)?;
        Invalid::finite("dtheta_rad", self.dtheta_rad)?;
        Invalid::finite("dt_s", self.dt_s)?;
        if self.dt_s < 0.0 {
            return Err(Invalid::new("dt_s", "an interval cannot be negative"));
        }
        Ok(())
    }
}

impl NodeMessage for Imu {
    fn validate(&self) -> Result<(), Invalid> {
        Invalid::finite("t", self.t)?;
        self.acc
            .iter()
            .try_for_each(|&v| Invalid::finite("acc", v))?;
        self.gyr.iter().try_for_each(|&v| Invalid::finite("gyr", v))
    }
}

/// CIRs rejected by each outlier rule of thesis P5 §4.4 (and for lying outside the window).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RejectionCounts {
    /// RXPACC too low: the preamble was not fully accumulated (collision, weak signal).
    pub rxpacc: u64,
    /// Energy before the first path: the first path was detected late.
    pub pre_first_path: u64,
    /// The CIR's peak is far below or above the running mean's.
    pub amplitude: u64,
    /// No sample of the CIR in the filter's window.
    #[serde(default)]
    pub out_of_window: u64,
}

/// The radio link's health, for nodes reading a serial radio.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct LinkCounts {
    /// Frames decoded.
    pub frames: u64,
    /// Frames dropped (CRC, COBS, oversize, undecodable, invalid).
    pub errors: u64,
    /// Times the port was reopened after the device disappeared.
    pub reconnects: u64,
}

/// The node's zenoh session.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ZenohState {
    /// `peer` or `client`.
    pub mode: String,
    /// Peers connected now.
    pub peers: u32,
    /// Routers connected now.
    pub routers: u32,
}

/// What radio an edge node drives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RadioInfo {
    /// Radio model, e.g. `dw1000`.
    pub radio: String,
    /// Accumulator sample period, nanoseconds.
    pub sample_period_ns: f64,
    /// Preamble length in symbols.
    pub preamble_symbols: u32,
}

/// Health of one edge node, published periodically on `…/node/<id>/status` and answered by a
/// queryable on the same key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodeStatus {
    /// The node's device.
    pub device: DeviceId,
    /// Seconds since the node process started.
    pub uptime_s: f64,
    /// CIRs received per second over the last reporting interval.
    pub cir_rate_hz: f64,
    /// CIRs received since start.
    #[serde(default)]
    pub cirs: u64,
    /// CIRs rejected, by rule, since start.
    pub rejections: RejectionCounts,
    /// Target paths detected since start.
    #[serde(default)]
    pub detections: u64,
    /// The radio.
    pub radio: RadioInfo,
    /// The serial link (zero for replayed or simulated radios).
    #[serde(default)]
    pub link: LinkCounts,
    /// The zenoh session.
    #[serde(default)]
    pub zenoh: ZenohState,
}

/// Where one device is, as self-localization estimated it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DevicePosition {
    /// The device.
    pub id: DeviceId,
    /// Metres, site frame.
    pub x: f64,
    /// Metres, site frame.
    pub y: f64,
    /// Metres, site frame.
    pub z: f64,
    /// Position uncertainty: one standard deviation, metres.
    pub std_m: f64,
}

/// The network map, published on `cirrus/<site>/map/devices` when it changes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DevicePositions {
    /// Time of the estimate.
    pub t: f64,
    /// One entry per located device, in ascending id order.
    pub devices: Vec<DevicePosition>,
}

/// A tracked person, published on `cirrus/<site>/track/<id>`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Track {
    /// Track id, stable while the track lives.
    pub id: u32,
    /// Time of the estimate.
    pub t: f64,
    /// Metres, site frame.
    pub x: f64,
    /// Metres, site frame.
    pub y: f64,
    /// m/s.
    pub vx: f64,
    /// m/s.
    pub vy: f64,
    /// Position covariance, m², row-major `[[xx, xy], [yx, yy]]`.
    pub cov: [[f64; 2]; 2],
    /// Confidence that the track is a real person, in [0, 1].
    pub confidence: f64,
}

/// Occupancy of one zone, published on `cirrus/<site>/presence/<zone>`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Occupancy {
    /// The zone.
    pub zone: Name,
    /// Whether someone is (or, within the hold time, was just) in the zone.
    pub occupied: bool,
    /// People counted in the zone now.
    pub count: u32,
    /// Time `occupied` last changed.
    pub since: f64,
}

/// Pose of a tagged device, published on `cirrus/<site>/tag/<id>/pose`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TagPose {
    /// The tag.
    pub tag: DeviceId,
    /// Time of the estimate.
    pub t: f64,
    /// Metres, site frame.
    pub x: f64,
    /// Metres, site frame.
    pub y: f64,
    /// Radians, counter-clockwise from the x axis.
    pub heading_rad: f64,
    /// Covariance of (x, y, heading), row-major.
    pub cov: [[f64; 3]; 3],
}

/// A message of the keys home automation reads, sent as JSON with a `"v"` member.
pub trait JsonMessage: Serialize + DeserializeOwned {
    /// Check what the type cannot express.
    fn validate(&self) -> Result<(), Invalid>;
}

fn all_finite<'a>(
    field: &'static str,
    vs: impl IntoIterator<Item = &'a f64>,
) -> Result<(), Invalid> {
    vs.into_iter().try_for_each(|&v| Invalid::finite(field, v))
}

impl JsonMessage for NodeStatus {
    fn validate(&self) -> Result<(), Invalid> {
        Invalid::finite("uptime_s", self.uptime_s)?;
        Invalid::finite("cir_rate_hz", self.cir_rate_hz)?;
        Invalid::finite("radio.sample_period_ns", self.radio.sample_period_ns)
    }
}

impl JsonMessage for DevicePositions {
    fn validate(&self) -> Result<(), Invalid> {
        Invalid::finite("t", self.t)?;
        for d in &self.devices {
            all_finite("devices[].x/y/z/std_m", [&d.x, &d.y, &d.z, &d.std_m])?;
        }
        if self.devices.windows(2).any(|w| w[0].id >= w[1].id) {
            return Err(Invalid::new("devices", "ids must be unique and ascending"));
        }
        Ok(())
    }
}

impl JsonMessage for Track {
    fn validate(&self) -> Result<(), Invalid> {
        all_finite(
            "t/x/y/vx/vy",
            [&self.t, &self.x, &self.y, &self.vx, &self.vy],
        )?;
        all_finite("cov", self.cov.iter().flatten())?;
        if !(0.0..=1.0).contains(&self.confidence) {
            return Err(Invalid::new("confidence", "must lie in [0, 1]"));
        }
        Ok(())
    }
}

impl JsonMessage for Occupancy {
    fn validate(&self) -> Result<(), Invalid> {
        Invalid::finite("since", self.since)
    }
}

impl JsonMessage for TagPose {
    fn validate(&self) -> Result<(), Invalid> {
        all_finite(
            "t/x/y/heading_rad",
            [&self.t, &self.x, &self.y, &self.heading_rad],
        )?;
        all_finite("cov", self.cov.iter().flatten())
    }
}

#[cfg(feature = "json")]
mod json {
    use super::*;

    #[derive(Serialize)]
    struct Envelope<'a, T> {
        v: u8,
        #[serde(flatten)]
        body: &'a T,
    }

    #[derive(Deserialize)]
    struct Version {
        v: Option<u64>,
    }

    #[derive(Deserialize)]
    struct Body<T> {
        #[serde(flatten)]
        body: T,
    }

    fn json_err(e: serde_json::Error) -> MeshError {
        MeshError::Json(alloc::string::ToString::to_string(&e))
    }

    /// Encode a message as a JSON object: `{"v":1, …fields}`.
    pub fn to_json<T: JsonMessage>(msg: &T) -> Result<Vec<u8>, MeshError> {
        msg.validate().map_err(MeshError::Invalid)?;
        serde_json::to_vec(&Envelope {
            v: MESH_VERSION,
            body: msg,
        })
        .map_err(json_err)
    }

    /// Decode a message written by [`to_json`]. Unknown members are ignored, so newer senders
    /// may add fields; a missing or different `"v"` is an error.
    pub fn from_json<T: JsonMessage>(bytes: &[u8]) -> Result<T, MeshError> {
        let version: Version = serde_json::from_slice(bytes).map_err(json_err)?;
        match version.v {
            Some(v) if v == u64::from(MESH_VERSION) => {}
            Some(found) => return Err(MeshError::UnsupportedVersion { found }),
            None => {
                return Err(MeshError::Json(
                    "missing field `v` (message version)".into(),
                ))
            }
        }
        let Body { body } = serde_json::from_slice::<Body<T>>(bytes).map_err(json_err)?;
        body.validate().map_err(MeshError::Invalid)?;
        Ok(body)
    }
}

#[cfg(feature = "json")]
pub use json::{from_json, to_json};
