//! Serial framing of the radio link: COBS-delimited frames, each holding a version byte, a
//! message tag, the postcard body and a CRC-32.
//!
//! ```text
//! payload = version (1 byte, = LINK_VERSION) | tag (1 byte) | body (postcard) | crc32 (4 bytes LE)
//! frame   = 0x00 | COBS(payload) | 0x00
//! ```
//!
//! Both delimiters are sent so that line noise before a frame only ever corrupts itself: the
//! decoder treats the empty frame between two delimiters as nothing.
//!
//! The CRC is CRC-32/ISO-HDLC (the zlib/Ethernet CRC) over version, tag and body. The full
//! contract, with a worked example, is `docs/serial-protocol.md`.
//!
//! [`FrameDecoder`] is sans-io: it is *fed* whatever bytes the serial port produced, in pieces of
//! any size, and yields one result per delimited frame. Garbage, oversize frames and CRC errors
//! cost only the frame they hit — the decoder resynchronises on the next `0x00` — and each is
//! counted in [`FrameStats`].
//!
//! ```
//! use cirrus_protocol::frame::{self, FrameDecoder};
//! use cirrus_protocol::link::{LinkMessage, Odometry};
//! use cirrus_protocol::DeviceId;
//!
//! let msg = LinkMessage::Odometry(Odometry { device: DeviceId(9), dp_m: 0.25, dtheta_rad: -0.5, interval_us: 15_000 });
//! let bytes = frame::to_frame(&msg)?;
//!
//! // Line noise, then the frame split across two reads of the serial port.
//! let mut decoder = FrameDecoder::new();
//! let noise: Vec<_> = decoder.feed(&[0x13, 0x37, 0x00]).collect();
//! assert!(noise[0].is_err());
//! assert_eq!(decoder.feed(&bytes[..7]).count(), 0);
//! let got: Vec<_> = decoder.feed(&bytes[7..]).collect();
//! assert_eq!(got, vec![Ok(msg)]);
//! assert_eq!((decoder.stats().frames, decoder.stats().errors()), (1, 1));
//! # Ok::<(), frame::EncodeError>(())
//! ```

use crate::link::{CirReport, ImuSample, LinkMessage, Odometry, TwrReport};
use crate::Invalid;

/// Version of the frame layout and of the bodies it carries.
pub const LINK_VERSION: u8 = 1;

/// Bytes of a payload besides the body: version, tag and CRC.
pub const PAYLOAD_OVERHEAD: usize = 1 + 1 + 4;

/// Largest payload (version + tag + body + CRC) a frame may carry, in bytes.
///
/// The largest message, a [`CirReport`] with 64 samples and diagnostics, needs at most 429
/// bytes (see `docs/serial-protocol.md`).
pub const MAX_PAYLOAD: usize = 512;

/// Largest COBS-encoded frame, without its delimiter: COBS adds one byte per 254 and one more.
pub const MAX_ENCODED: usize = MAX_PAYLOAD + MAX_PAYLOAD.div_ceil(254) + 1;

/// Largest frame on the line: both delimiters and the COBS-encoded payload.
pub const MAX_FRAME: usize = MAX_ENCODED + 2;

/// Message tags: the second byte of every payload.
pub mod tag {
    /// [`LinkMessage::Cir`](crate::link::LinkMessage::Cir).
    pub const CIR: u8 = 0x01;
    /// [`LinkMessage::Twr`](crate::link::LinkMessage::Twr).
    pub const TWR: u8 = 0x02;
    /// [`LinkMessage::Odometry`](crate::link::LinkMessage::Odometry).
    pub const ODOMETRY: u8 = 0x03;
    /// [`LinkMessage::Imu`](crate::link::LinkMessage::Imu).
    pub const IMU: u8 = 0x04;
}

/// Why a received frame was dropped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    /// More than [`MAX_ENCODED`] bytes arrived without a delimiter; everything up to the next
    /// `0x00` is discarded.
    #[error("frame longer than {MAX_ENCODED} bytes; discarded up to the next delimiter")]
    Oversize,
    /// The bytes between two delimiters are not valid COBS.
    #[error("invalid COBS encoding")]
    Cobs,
    /// Too short to hold version, tag and CRC.
    #[error("frame payload of {len} bytes is shorter than the {PAYLOAD_OVERHEAD}-byte minimum")]
    TooShort {
        /// Decoded payload length.
        len: usize,
    },
    /// The CRC does not match: the frame was corrupted on the line.
    #[error("CRC mismatch: frame says {received:#010x}, content gives {computed:#010x}")]
    Crc {
        /// CRC carried by the frame.
        received: u32,
        /// CRC of the frame's content.
        computed: u32,
    },
    /// A frame layout this decoder does not know.
    #[error("unsupported link version {0} (this decoder speaks version {LINK_VERSION})")]
    UnsupportedVersion(u8),
    /// A message tag this decoder does not know.
    #[error("unknown message tag {0:#04x}")]
    UnknownTag(u8),
    /// The body does not decode as the message its tag names.
    #[error("body of message tag {tag:#04x} does not decode: {error}")]
    Body {
        /// The message tag.
        tag: u8,
        /// What postcard reported.
        error: postcard::Error,
    },
    /// The body decoded but bytes were left over: sender and receiver disagree on the layout.
    #[error("body of message tag {tag:#04x} has {extra} unexpected trailing bytes")]
    TrailingBytes {
        /// The message tag.
        tag: u8,
        /// Bytes left over.
        extra: usize,
    },
    /// The body decoded but breaks an invariant.
    #[error("invalid message: {0}")]
    Invalid(Invalid),
}

/// Why a message could not be framed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum EncodeError {
    /// The message breaks an invariant; sending it would only make the receiver drop it.
    #[error("invalid message: {0}")]
    Invalid(Invalid),
    /// The body does not fit in [`MAX_PAYLOAD`].
    #[error("message does not fit in a frame: {0}")]
    Body(postcard::Error),
    /// The output buffer is smaller than the encoded frame.
    #[error("output buffer too small for the frame")]
    BufferTooSmall,
}

/// Counts of what a [`FrameDecoder`] has seen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameStats {
    /// Frames decoded into messages.
    pub frames: u64,
    /// Empty frames (two delimiters in a row): legal, used to resynchronise.
    pub empty: u64,
    /// [`FrameError::Oversize`].
    pub oversize: u64,
    /// [`FrameError::Cobs`].
    pub cobs: u64,
    /// [`FrameError::TooShort`].
    pub too_short: u64,
    /// [`FrameError::Crc`].
    pub crc: u64,
    /// [`FrameError::UnsupportedVersion`].
    pub version: u64,
    /// [`FrameError::UnknownTag`].
    pub unknown_tag: u64,
    /// [`FrameError::Body`] and [`FrameError::TrailingBytes`].
    pub body: u64,
    /// [`FrameError::Invalid`].
    pub invalid: u64,
}

impl FrameStats {
    /// All dropped frames.
    pub fn errors(&self) -> u64 {
        self.oversize
            + self.cobs
            + self.too_short
            + self.crc
            + self.version
            + self.unknown_tag
            + self.body
            + self.invalid
    }

    fn count(&mut self, result: &Result<LinkMessage, FrameError>) {
        let slot = match result {
            Ok(_) => &mut self.frames,
            Err(FrameError::Oversize) => &mut self.oversize,
            Err(FrameError::Cobs) => &mut self.cobs,
            Err(FrameError::TooShort { .. }) => &mut self.too_short,
            Err(FrameError::Crc { .. }) => &mut self.crc,
            Err(FrameError::UnsupportedVersion(_)) => &mut self.version,
            Err(FrameError::UnknownTag(_)) => &mut self.unknown_tag,
            Err(FrameError::Body { .. } | FrameError::TrailingBytes { .. }) => &mut self.body,
            Err(FrameError::Invalid(_)) => &mut self.invalid,
        };
        *slot += 1;
    }
}

/// Frame `msg` into `out`, both delimiters included; returns the number of bytes written.
/// Allocation-free, for firmware. `out` needs at most [`MAX_FRAME`] bytes.
pub fn encode_frame(msg: &LinkMessage, out: &mut [u8]) -> Result<usize, EncodeError> {
    msg.validate().map_err(EncodeError::Invalid)?;
    let mut payload = [0u8; MAX_PAYLOAD];
    payload[0] = LINK_VERSION;
    let body_area = &mut payload[2..MAX_PAYLOAD - 4];
    let (tag, body_len) = match msg {
        LinkMessage::Cir(m) => (tag::CIR, postcard::to_slice(m, body_area).map(|b| b.len())),
        LinkMessage::Twr(m) => (tag::TWR, postcard::to_slice(m, body_area).map(|b| b.len())),
        LinkMessage::Odometry(m) => (
            tag::ODOMETRY,
            postcard::to_slice(m, body_area).map(|b| b.len()),
        ),
        LinkMessage::Imu(m) => (tag::IMU, postcard::to_slice(m, body_area).map(|b| b.len())),
    };
    let body_len = body_len.map_err(EncodeError::Body)?;
    payload[1] = tag;
    let crc_at = 2 + body_len;
    let crc = crc32fast::hash(&payload[..crc_at]);
    payload[crc_at..crc_at + 4].copy_from_slice(&crc.to_le_bytes());
    let payload = &payload[..crc_at + 4];
    let (first, rest) = out.split_first_mut().ok_or(EncodeError::BufferTooSmall)?;
    *first = 0;
    let n = cobs::try_encode(payload, rest).map_err(|_| EncodeError::BufferTooSmall)?;
    *rest.get_mut(n).ok_or(EncodeError::BufferTooSmall)? = 0;
    Ok(n + 2)
}

/// Frame `msg` into a new vector, both delimiters included.
pub fn to_frame(msg: &LinkMessage) -> Result<alloc::vec::Vec<u8>, EncodeError> {
    let mut out = alloc::vec![0u8; MAX_FRAME];
    let n = encode_frame(msg, &mut out)?;
    out.truncate(n);
    Ok(out)
}

/// Decode one payload (COBS already removed): check CRC, version and tag, decode the body.
pub fn decode_payload(payload: &[u8]) -> Result<LinkMessage, FrameError> {
    if payload.len() < PAYLOAD_OVERHEAD {
        return Err(FrameError::TooShort { len: payload.len() });
    }
    let (data, crc) = payload.split_at(payload.len() - 4);
    let received = u32::from_le_bytes([crc[0], crc[1], crc[2], crc[3]]);
    let computed = crc32fast::hash(data);
    if received != computed {
        return Err(FrameError::Crc { received, computed });
    }
    if data[0] != LINK_VERSION {
        return Err(FrameError::UnsupportedVersion(data[0]));
    }
    let (tag, body) = (data[1], &data[2..]);
    let msg = match tag {
        tag::CIR => LinkMessage::Cir(body_of::<CirReport>(tag, body)?),
        tag::TWR => LinkMessage::Twr(body_of::<TwrReport>(tag, body)?),
        tag::ODOMETRY => LinkMessage::Odometry(body_of::<Odometry>(tag, body)?),
        tag::IMU => LinkMessage::Imu(body_of::<ImuSample>(tag, body)?),
        other => return Err(FrameError::UnknownTag(other)),
    };
    msg.validate().map_err(FrameError::Invalid)?;
    Ok(msg)
}

fn body_of<T: serde::de::DeserializeOwned>(tag: u8, body: &[u8]) -> Result<T, FrameError> {
    let (value, rest) =
        postcard::take_from_bytes::<T>(body).map_err(|error| FrameError::Body { tag, error })?;
    if !rest.is_empty() {
        return Err(FrameError::TrailingBytes {
            tag,
            extra: rest.len(),
        });
    }
    Ok(value)
}

/// A sans-io frame accumulator: feed it bytes as they arrive, take messages and errors out.
#[derive(Debug, Clone)]
pub struct FrameDecoder {
    buf: [u8; MAX_ENCODED],
    len: usize,
    /// Set after an oversize frame: drop bytes until the next delimiter.
    discarding: bool,
    stats: FrameStats,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// A decoder waiting for the start of a frame.
    ///
    /// Bytes before the first delimiter are treated as a frame like any other: if a port is
    /// opened mid-frame, that first partial frame fails its CRC (or COBS) check and is counted,
    /// and every frame after it decodes.
    pub const fn new() -> Self {
        Self {
            buf: [0; MAX_ENCODED],
            len: 0,
            discarding: false,
            stats: FrameStats::default_const(),
        }
    }

    /// What this decoder has counted so far.
    pub fn stats(&self) -> &FrameStats {
        &self.stats
    }

    /// Feed `input`; iterate the result to get one item per frame completed by these bytes.
    /// Bytes of an unfinished frame stay buffered for the next call. Drive the iterator to its
    /// end: bytes it has not reached when dropped are not consumed.
    pub fn feed<'d, 'i>(&'d mut self, input: &'i [u8]) -> Frames<'d, 'i> {
        Frames {
            decoder: self,
            input,
        }
    }

    /// Feed one byte; returns a result when the byte completes a frame (or overflows one).
    pub fn push_byte(&mut self, byte: u8) -> Option<Result<LinkMessage, FrameError>> {
        let result = self.push_inner(byte)?;
        self.stats.count(&result);
        Some(result)
    }

    fn push_inner(&mut self, byte: u8) -> Option<Result<LinkMessage, FrameError>> {
        if byte == 0 {
            let len = core::mem::take(&mut self.len);
            if core::mem::take(&mut self.discarding) {
                // Already reported as oversize when it overflowed.
                return None;
            }
            if len == 0 {
                self.stats.empty += 1;
                return None;
            }
            return Some(match cobs::decode_in_place(&mut self.buf[..len]) {
                Ok(n) => decode_payload(&self.buf[..n]),
                Err(_) => Err(FrameError::Cobs),
            });
        }
        if self.discarding {
            return None;
        }
        if self.len == MAX_ENCODED {
            self.len = 0;
            self.discarding = true;
            return Some(Err(FrameError::Oversize));
        }
        self.buf[self.len] = byte;
        self.len += 1;
        None
    }
}

impl FrameStats {
    const fn default_const() -> Self {
        Self {
            frames: 0,
            empty: 0,
            oversize: 0,
            cobs: 0,
            too_short: 0,
            crc: 0,
            version: 0,
            unknown_tag: 0,
            body: 0,
            invalid: 0,
        }
    }
}

/// The frames completed by one [`FrameDecoder::feed`] call.
#[derive(Debug)]
pub struct Frames<'d, 'i> {
    decoder: &'d mut FrameDecoder,
    input: &'i [u8],
}

impl Frames<'_, '_> {
    /// Input bytes not yet consumed.
    pub fn remaining(&self) -> usize {
        self.input.len()
    }
}

impl Iterator for Frames<'_, '_> {
    type Item = Result<LinkMessage, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        while let Some((&byte, rest)) = self.input.split_first() {
            self.input = rest;
            if let Some(result) = self.decoder.push_byte(byte) {
                return Some(result);
            }
        }
        None
    }
}
