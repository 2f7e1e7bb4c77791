//! The language every part of Cirrus speaks: wire types, key expressions, serial framing and
//! the capture file format.
//!
//! This crate does no I/O. It turns values into bytes and bytes (or text lines) into values, and
//! rejects bad input with an error value — never a panic. It is `no_std` + `alloc` unless the
//! default feature `std` is on, so radio firmware can share the radio-link types and the framing.
//!
//! Layers, from the radio outwards:
//! - [`link`]: what the host microcontroller of a DW1000-class radio reports (CIRs, two-way
//!   ranging timestamps, odometry, IMU samples) and the conversions of its units;
//! - [`frame`]: COBS-delimited, CRC-checked frames carrying [`link`] messages over a serial line,
//!   with a sans-io decoder that is *fed* bytes;
//! - [`mesh`]: messages that cross zenoh between edge nodes, the fusion service and home
//!   automation;
//! - [`keyspace`]: the one place that builds and parses zenoh key expressions;
//! - [`capture`] (feature `json`): the `uwb-capture` v1 JSON Lines format of recordings.
//!
//! ```
//! use cirrus_protocol::keyspace::Key;
//! use cirrus_protocol::mesh::{self, TargetPath, TpQuality};
//! use cirrus_protocol::{DeviceId, Name};
//!
//! // An edge node publishing a detected target path ...
//! let site = Name::new("home")?;
//! let key = Key::TargetPath { site, device: DeviceId(2), tx: DeviceId(1) };
//! let tp = TargetPath {
//!     t: 12.5,
//!     rx: DeviceId(2),
//!     tx: DeviceId(1),
//!     delay_ns: 3.25,
//!     quality: TpQuality { segments: 6, peak: 41.0 },
//! };
//! let payload = mesh::encode(&tp)?;
//! assert_eq!(key.to_string(), "cirrus/home/node/2/tp/1");
//!
//! // ... and the fusion service receiving it.
//! let parsed: Key = "cirrus/home/node/2/tp/1".parse()?;
//! assert_eq!(parsed, key);
//! assert_eq!(mesh::decode::<TargetPath>(&payload)?, tp);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
//!
//! Every format is versioned and documented in `docs/`; any change to bytes on the wire is a
//! breaking change and shows up in the golden-bytes tests.

#![cfg_attr(not(feature = "std"), no_std)]

extern crate alloc;

pub mod frame;
pub mod keyspace;
pub mod link;
pub mod mesh;
mod name;
mod time;

#[cfg(feature = "json")]
pub mod capture;

/// Re-exported: [`link::CirReport`] holds a `heapless::Vec`.
pub use heapless;
pub use name::{Name, NameError, MAX_NAME_LEN};
pub use time::{DeviceTime, TICKS_PER_SECOND, TICK_SECONDS, WRAP_TICKS};

/// Identifier of a radio device (its 16-bit short address on the UWB link).
///
/// In key expressions and JSON it is written as a plain decimal number.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize, serde::Deserialize,
)]
#[serde(transparent)]
pub struct DeviceId(pub u16);

impl core::fmt::Display for DeviceId {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "{}", self.0)
    }
}

/// Accumulator (CIR) sample period of the DW1000, Ts = 1/(2·499.2 MHz), in nanoseconds.
pub const DW1000_SAMPLE_PERIOD_NS: f64 = 1.0e3 / (2.0 * 499.2);

/// Speed of light in vacuum, m/s.
pub const SPEED_OF_LIGHT: f64 = 299_792_458.0;

/// A decoded value that breaks an invariant its type cannot express (a non-finite number, a
/// radio that receives itself, …).
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("field `{field}`: {reason}")]
pub struct Invalid {
    /// The offending field.
    pub field: &'static str,
    /// What is wrong with it.
    pub reason: &'static str,
}

impl Invalid {
    pub(crate) const fn new(field: &'static str, reason: &'static str) -> Self {
        Self { field, reason }
    }

    /// `Ok` for a finite `v`, else the error every message reports for it.
    pub(crate) fn finite(field: &'static str, v: impl Into<f64>) -> Result<(), Self> {
        if v.into().is_finite() {
            Ok(())
        } else {
            Err(Self::new(field, "not a finite number"))
        }
    }
}
