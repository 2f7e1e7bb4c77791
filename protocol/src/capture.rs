//! Capture files: recordings and datasets in the `uwb-capture` version 1 JSON Lines format.
//!
//! The contract is `docs/capture-format.md`. In short: line 1 is a header naming the site, the
//! radio and its devices; every later line is one record (`cir`, `range`, `odometry`, `imu`) in
//! time order. Unknown record types are reported and skipped; unknown fields are ignored.
//!
//! Sans-io like the rest of this crate: [`CaptureReader`] is fed one line of text at a time and
//! [`CaptureWriter`] returns lines of text; the caller owns the file. Every bad line is reported
//! with its line number and the field at fault, and the caller chooses to skip it or stop
//! ([`OnBadLine`]).

use alloc::collections::BTreeSet;
use alloc::format;
use alloc::string::{String, ToString};
use alloc::vec::Vec;
use core::fmt;

use serde::ser::{SerializeSeq, Serializer};
use serde::Serialize;
use serde_json::{Map, Value};

use crate::link::{Complex16, FpIndex};
use crate::{DeviceId, Name, NameError};

/// The `format` member of every header.
pub const FORMAT: &str = "uwb-capture";

/// The version this module reads and writes.
pub const VERSION: u64 = 1;

/// How far (in samples) a `fp_index` may lie from the chip's 1/64-sample grid and still be
/// read, snapped to the grid. Tools that print four decimals (DecaRanging's logs, and the
/// converted public recordings) are off by at most 0.0001; a value further off was not reported
/// by the chip and is rejected.
pub const FP_GRID_TOLERANCE: f64 = 1e-3;

/// Line 1 of a capture.
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    /// Site the capture was recorded at.
    pub site: Name,
    /// Radio model, e.g. `dw1000`.
    pub radio: String,
    /// Accumulator sample period, nanoseconds.
    pub sample_period_ns: f64,
    /// Preamble length the radios were configured with, symbols.
    pub preamble_symbols: u32,
    /// Every device that appears in a record, with its surveyed position where known.
    pub devices: Vec<CaptureDevice>,
}

/// A device declared in the header.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct CaptureDevice {
    /// Its id.
    pub id: DeviceId,
    /// Surveyed position in metres, site frame, where known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pos: Option<[f64; 3]>,
    /// Surveyed attitude of its antenna, where known (only with `pos`): roll, pitch, yaw in
    /// radians, Z-Y-X: the antenna's frame is the site's turned by yaw about z, then pitch about
    /// the new y, then roll about the new x (R = R_z(yaw)·R_y(pitch)·R_x(roll) takes antenna
    /// coordinates to site coordinates).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub attitude: Option<[f64; 3]>,
}

/// The rotation of an [`CaptureDevice::attitude`] (roll, pitch, yaw, radians, Z-Y-X), row-major:
/// R = R_z(yaw)·R_y(pitch)·R_x(roll), which takes a vector in the antenna's frame to the site's
/// (its transpose takes a site vector into the antenna's frame).
#[must_use]
pub fn attitude_matrix(attitude: [f64; 3]) -> [[f64; 3]; 3] {
    let [roll, pitch, yaw] = attitude;
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// One channel impulse response.
#[derive(Debug, Clone, PartialEq)]
pub struct CirRecord {
    /// Reception time, seconds, on the capture's common clock.
    pub t: f64,
    /// Receiving device.
    pub rx: DeviceId,
    /// Transmitting device.
    pub tx: DeviceId,
    /// The chip's first-path index, accumulator samples from index 0.
    pub fp_index: FpIndex,
    /// Preamble symbols accumulated.
    pub rxpacc: u16,
    /// Accumulator index of `samples[0]`.
    pub first_index: u16,
    /// Raw accumulator samples.
    pub samples: Vec<Complex16>,
}

/// A range between two devices.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RangeRecord {
    /// Measurement time, seconds.
    pub t: f64,
    /// One device.
    pub a: DeviceId,
    /// The other device.
    pub b: DeviceId,
    /// Distance, metres.
    pub range_m: f64,
}

/// Wheel odometry over the interval ending at `t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OdometryRecord {
    /// End of the interval, seconds.
    pub t: f64,
    /// The tag.
    pub device: DeviceId,
    /// Distance travelled, metres.
    pub dp: f64,
    /// Heading change, radians.
    pub dtheta: f64,
}

/// One IMU sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuRecord {
    /// Sample time, seconds.
    pub t: f64,
    /// The tag.
    pub device: DeviceId,
    /// Specific force, m/s².
    pub acc: [f64; 3],
    /// Angular rate, rad/s.
    pub gyr: [f64; 3],
}

/// Any record after the header.
#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// `"type":"cir"`.
    Cir(CirRecord),
    /// `"type":"range"`.
    Range(RangeRecord),
    /// `"type":"odometry"`.
    Odometry(OdometryRecord),
    /// `"type":"imu"`.
    Imu(ImuRecord),
}

impl Record {
    /// The record's time.
    pub fn t(&self) -> f64 {
        match self {
            Record::Cir(r) => r.t,
            Record::Range(r) => r.t,
            Record::Odometry(r) => r.t,
            Record::Imu(r) => r.t,
        }
    }
}

/// What is wrong with a line (or with a record about to be written).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum Problem {
    /// Not valid JSON.
    #[error("not valid JSON: {0}")]
    Json(String),
    /// Valid JSON, but not an object.
    #[error("not a JSON object")]
    NotAnObject,
    /// A required member is absent.
    #[error("missing")]
    Missing,
    /// A member has the wrong JSON type.
    #[error("expected {0}")]
    WrongType(&'static str),
    /// A number outside its range.
    #[error("expected {0}")]
    OutOfRange(&'static str),
    /// `re` and `im` differ in length.
    #[error("`re` has {re} samples but `im` has {im}")]
    LengthMismatch {
        /// Length of `re`.
        re: usize,
        /// Length of `im`.
        im: usize,
    },
    /// The record is earlier than the one before it.
    #[error("time {t} is earlier than the previous record's {previous}")]
    NotInTimeOrder {
        /// Time of the previous record.
        previous: f64,
        /// Time of this one.
        t: f64,
    },
    /// A device the header does not declare.
    #[error("device {0} is not declared in the header")]
    UnknownDevice(DeviceId),
    /// A device declared twice in the header.
    #[error("device {0} is declared twice")]
    DuplicateDevice(DeviceId),
    /// Both ends of a channel or range are the same device.
    #[error("both ends are device {0}")]
    SelfChannel(DeviceId),
    /// An `fp_index` farther than [`FP_GRID_TOLERANCE`] from a multiple of 1/64 sample.
    #[error("{0} is not on the chip's 1/64-sample grid")]
    OffGrid(f64),
    /// An invalid site name.
    #[error("{0}")]
    BadName(NameError),
    /// The first line is not a header.
    #[error("line 1 must be the header (`\"type\":\"header\"`)")]
    MissingHeader,
    /// A second header.
    #[error("a capture has exactly one header, on line 1")]
    DuplicateHeader,
    /// Not a `uwb-capture` file.
    #[error("format is {0:?}, expected \"{FORMAT}\"")]
    WrongFormat(String),
    /// A version this reader does not know.
    #[error("version {0} is not supported (this reader knows version {VERSION})")]
    UnsupportedVersion(u64),
    /// A device's attitude without its position.
    #[error("device {0} has an `attitude` but no `pos`")]
    AttitudeWithoutPosition(DeviceId),
}

/// A bad line: where, which field, what is wrong.
#[derive(Debug, Clone, PartialEq)]
pub struct LineError {
    /// 1-based line number (0 for a problem found when writing).
    pub line: u64,
    /// The member at fault, e.g. `rx` or `re[17]`; `None` for the line as a whole.
    pub field: Option<String>,
    /// What is wrong.
    pub problem: Problem,
}

impl LineError {
    fn new(line: u64, field: Option<&str>, problem: Problem) -> Self {
        Self {
            line,
            field: field.map(ToString::to_string),
            problem,
        }
    }

    /// A header that cannot be read makes every later line unreadable: skipping is no option.
    pub fn is_fatal(&self) -> bool {
        matches!(
            self.problem,
            Problem::MissingHeader | Problem::WrongFormat(_) | Problem::UnsupportedVersion(_)
        ) || self.line == 1
    }
}

impl fmt::Display for LineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.line, &self.field) {
            (0, Some(field)) => write!(f, "field `{field}`: {}", self.problem),
            (0, None) => write!(f, "{}", self.problem),
            (line, Some(field)) => write!(f, "line {line}, field `{field}`: {}", self.problem),
            (line, None) => write!(f, "line {line}: {}", self.problem),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for LineError {}

/// What one line held.
#[derive(Debug, Clone, PartialEq)]
pub enum Line {
    /// The header (line 1); see [`CaptureReader::header`].
    Header,
    /// A record.
    Record(Record),
    /// A record of a type this reader does not know, skipped. The caller should warn.
    Unknown {
        /// Its `type`.
        type_name: String,
    },
    /// An empty or whitespace-only line.
    Blank,
}

/// Reads a capture one line at a time.
#[derive(Debug, Clone, Default)]
pub struct CaptureReader {
    header: Option<Header>,
    line: u64,
    checker: Checker,
}

impl CaptureReader {
    /// A reader expecting the header.
    pub fn new() -> Self {
        Self::default()
    }

    /// The header, once line 1 has been read.
    pub fn header(&self) -> Option<&Header> {
        self.header.as_ref()
    }

    /// Lines read so far.
    pub fn lines_read(&self) -> u64 {
        self.line
    }

    /// Read the next line (without its line terminator; a trailing `\r` is tolerated).
    pub fn read_line(&mut self, text: &str) -> Result<Line, LineError> {
        self.line += 1;
        let line = self.line;
        let text = text.trim_end_matches('\r');
        if text.trim().is_empty() && line > 1 {
            return Ok(Line::Blank);
        }
        let value: Value = serde_json::from_str(text)
            .map_err(|e| LineError::new(line, None, Problem::Json(e.to_string())))?;
        let map = value
            .as_object()
            .ok_or(LineError::new(line, None, Problem::NotAnObject))?;
        let obj = Obj { map, line };
        let type_name = obj.str("type");
        if self.header.is_none() {
            if line > 1 {
                return Err(LineError::new(line, None, Problem::MissingHeader));
            }
            if type_name? != "header" {
                return Err(LineError::new(line, Some("type"), Problem::MissingHeader));
            }
            let header = parse_header(&obj)?;
            self.checker =
                Checker::new(&header).map_err(|(f, p)| LineError::new(line, Some(f), p))?;
            self.header = Some(header);
            return Ok(Line::Header);
        }
        let record = match type_name? {
            "header" => return Err(LineError::new(line, Some("type"), Problem::DuplicateHeader)),
            "cir" => Record::Cir(parse_cir(&obj)?),
            "range" => Record::Range(RangeRecord {
                t: obj.f64("t")?,
                a: obj.id("a")?,
                b: obj.id("b")?,
                range_m: obj.f64("range_m")?,
            }),
            "odometry" => Record::Odometry(OdometryRecord {
                t: obj.f64("t")?,
                device: obj.id("device")?,
                dp: obj.f64("dp")?,
                dtheta: obj.f64("dtheta")?,
            }),
            "imu" => Record::Imu(ImuRecord {
                t: obj.f64("t")?,
                device: obj.id("device")?,
                acc: obj.f64_3("acc")?,
                gyr: obj.f64_3("gyr")?,
            }),
            other => {
                return Ok(Line::Unknown {
                    type_name: other.into(),
                })
            }
        };
        self.checker
            .accept(&record)
            .map_err(|(f, p)| LineError::new(line, Some(f), p))?;
        Ok(Line::Record(record))
    }
}

/// What to do with a bad record line. A bad header always stops the read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnBadLine {
    /// Return the first error.
    Stop,
    /// Collect the error and go on with the next line.
    Skip,
}

/// A whole capture read into memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Capture {
    /// Line 1.
    pub header: Header,
    /// Every good record, in file order.
    pub records: Vec<Record>,
    /// Lines skipped under [`OnBadLine::Skip`].
    pub bad_lines: Vec<LineError>,
    /// Records of unknown types skipped, with their type names.
    pub unknown: Vec<(u64, String)>,
}

/// Read a whole capture held in `text`.
pub fn read_str(text: &str, policy: OnBadLine) -> Result<Capture, LineError> {
    let mut reader = CaptureReader::new();
    let mut records = Vec::new();
    let mut bad_lines = Vec::new();
    let mut unknown = Vec::new();
    for line in text.split('\n') {
        match reader.read_line(line) {
            Ok(Line::Record(r)) => records.push(r),
            Ok(Line::Unknown { type_name }) => unknown.push((reader.lines_read(), type_name)),
            Ok(Line::Header | Line::Blank) => {}
            Err(e) if policy == OnBadLine::Skip && !e.is_fatal() => bad_lines.push(e),
            Err(e) => return Err(e),
        }
    }
    let header = reader
        .header
        .ok_or_else(|| LineError::new(1, None, Problem::MissingHeader))?;
    Ok(Capture {
        header,
        records,
        bad_lines,
        unknown,
    })
}

/// Writes a capture as lines of text, checking each record as the reader would, so that every
/// file it writes reads back.
#[derive(Debug, Clone)]
pub struct CaptureWriter {
    checker: Checker,
}

impl CaptureWriter {
    /// A writer for a capture with `header`, and the header's line (no line terminator).
    pub fn new(header: &Header) -> Result<(Self, String), LineError> {
        let checker = Checker::new(header).map_err(|(f, p)| LineError::new(0, Some(f), p))?;
        finite_header(header).map_err(|(f, p)| LineError::new(0, Some(f), p))?;
        let line = serde_json::to_string(&HeaderOut {
            r#type: "header",
            format: FORMAT,
            version: VERSION,
            site: header.site.as_str(),
            radio: &header.radio,
            sample_period_ns: header.sample_period_ns,
            preamble_symbols: header.preamble_symbols,
            devices: &header.devices,
        })
        .map_err(|e| LineError::new(0, None, Problem::Json(e.to_string())))?;
        Ok((Self { checker }, line))
    }

    /// The line of `record` (no line terminator), or why it cannot be written.
    pub fn record(&mut self, record: &Record) -> Result<String, LineError> {
        finite_record(record).map_err(|(f, p)| LineError::new(0, Some(f), p))?;
        self.checker
            .accept(record)
            .map_err(|(f, p)| LineError::new(0, Some(f), p))?;
        let json = match record {
            Record::Cir(r) => serde_json::to_string(&CirOut {
                r#type: "cir",
                t: r.t,
                rx: r.rx,
                tx: r.tx,
                fp_index: r.fp_index.to_samples(),
                rxpacc: r.rxpacc,
                first_index: r.first_index,
                re: Part(&r.samples, |z| z.re),
                im: Part(&r.samples, |z| z.im),
            }),
            Record::Range(r) => serde_json::to_string(&RangeOut {
                r#type: "range",
                t: r.t,
                a: r.a,
                b: r.b,
                range_m: r.range_m,
            }),
            Record::Odometry(r) => serde_json::to_string(&OdometryOut {
                r#type: "odometry",
                t: r.t,
                device: r.device,
                dp: r.dp,
                dtheta: r.dtheta,
            }),
            Record::Imu(r) => serde_json::to_string(&ImuOut {
                r#type: "imu",
                t: r.t,
                device: r.device,
                acc: r.acc,
                gyr: r.gyr,
            }),
        };
        json.map_err(|e| LineError::new(0, None, Problem::Json(e.to_string())))
    }
}

/// Checks shared by reader and writer: declared devices, distinct channel ends, time order.
#[derive(Debug, Clone, Default)]
struct Checker {
    devices: BTreeSet<DeviceId>,
    last_t: Option<f64>,
}

type Fault = (&'static str, Problem);

impl Checker {
    fn new(header: &Header) -> Result<Self, Fault> {
        let mut devices = BTreeSet::new();
        for d in &header.devices {
            if !devices.insert(d.id) {
                return Err(("devices", Problem::DuplicateDevice(d.id)));
            }
            if d.attitude.is_some() && d.pos.is_none() {
                return Err(("devices", Problem::AttitudeWithoutPosition(d.id)));
            }
        }
        if !(header.sample_period_ns.is_finite() && header.sample_period_ns > 0.0) {
            return Err(("sample_period_ns", Problem::OutOfRange("a positive number")));
        }
        if header.preamble_symbols == 0 {
            return Err((
                "preamble_symbols",
                Problem::OutOfRange("a positive integer"),
            ));
        }
        if header.radio.is_empty() {
            return Err(("radio", Problem::WrongType("a non-empty string")));
        }
        Ok(Self {
            devices,
            last_t: None,
        })
    }

    fn accept(&mut self, record: &Record) -> Result<(), Fault> {
        let known = |field: &'static str, id: DeviceId| {
            if self.devices.contains(&id) {
                Ok(())
            } else {
                Err((field, Problem::UnknownDevice(id)))
            }
        };
        match record {
            Record::Cir(r) => {
                known("rx", r.rx)?;
                known("tx", r.tx)?;
                if r.rx == r.tx {
                    return Err(("tx", Problem::SelfChannel(r.rx)));
                }
            }
            Record::Range(r) => {
                known("a", r.a)?;
                known("b", r.b)?;
                if r.a == r.b {
                    return Err(("b", Problem::SelfChannel(r.a)));
                }
            }
            Record::Odometry(r) => known("device", r.device)?,
            Record::Imu(r) => known("device", r.device)?,
        }
        let t = record.t();
        if let Some(previous) = self.last_t {
            if t < previous {
                return Err(("t", Problem::NotInTimeOrder { previous, t }));
            }
        }
        self.last_t = Some(t);
        Ok(())
    }
}

fn finite(field: &'static str, v: f64) -> Result<(), Fault> {
    if v.is_finite() {
        Ok(())
    } else {
        Err((field, Problem::OutOfRange("a finite number")))
    }
}

fn finite_header(h: &Header) -> Result<(), Fault> {
    h.devices
        .iter()
        .filter_map(|d| d.pos)
        .flatten()
        .try_for_each(|v| finite("devices[].pos", v))?;
    h.devices
        .iter()
        .filter_map(|d| d.attitude)
        .flatten()
        .try_for_each(|v| finite("devices[].attitude", v))
}

fn finite_record(r: &Record) -> Result<(), Fault> {
    finite("t", r.t())?;
    match r {
        Record::Cir(_) => Ok(()),
        Record::Range(r) => finite("range_m", r.range_m),
        Record::Odometry(r) => {
            finite("dp", r.dp)?;
            finite("dtheta", r.dtheta)
        }
        Record::Imu(r) => {
            r.acc.iter().try_for_each(|&v| finite("acc", v))?;
            r.gyr.iter().try_for_each(|&v| finite("gyr", v))
        }
    }
}

/// Typed access to the members of one line's object, with errors naming the member.
struct Obj<'a> {
    map: &'a Map<String, Value>,
    line: u64,
}

impl<'a> Obj<'a> {
    fn err(&self, field: &str, problem: Problem) -> LineError {
        LineError::new(self.line, Some(field), problem)
    }

    fn get(&self, field: &str) -> Result<&'a Value, LineError> {
        self.map
            .get(field)
            .ok_or_else(|| self.err(field, Problem::Missing))
    }

    fn str(&self, field: &str) -> Result<&'a str, LineError> {
        self.get(field)?
            .as_str()
            .ok_or_else(|| self.err(field, Problem::WrongType("a string")))
    }

    fn f64(&self, field: &str) -> Result<f64, LineError> {
        self.get(field)?
            .as_f64()
            .ok_or_else(|| self.err(field, Problem::WrongType("a number")))
    }

    fn uint(&self, field: &str, max: u64, expected: &'static str) -> Result<u64, LineError> {
        let v = self.get(field)?;
        match v.as_u64() {
            Some(n) if n <= max => Ok(n),
            Some(_) => Err(self.err(field, Problem::OutOfRange(expected))),
            None if v.is_number() => Err(self.err(field, Problem::OutOfRange(expected))),
            None => Err(self.err(field, Problem::WrongType("an integer"))),
        }
    }

    fn u16(&self, field: &str) -> Result<u16, LineError> {
        let n = self.uint(field, u16::MAX.into(), "an integer 0..=65535")?;
        Ok(u16::try_from(n).unwrap_or(u16::MAX))
    }

    fn id(&self, field: &str) -> Result<DeviceId, LineError> {
        self.u16(field).map(DeviceId)
    }

    fn array(&self, field: &str) -> Result<&'a Vec<Value>, LineError> {
        self.get(field)?
            .as_array()
            .ok_or_else(|| self.err(field, Problem::WrongType("an array")))
    }

    fn f64_3(&self, field: &str) -> Result<[f64; 3], LineError> {
        let a = self.array(field)?;
        let mut out = [0.0; 3];
        if a.len() != 3 {
            return Err(self.err(field, Problem::WrongType("an array of 3 numbers")));
        }
        for (i, v) in a.iter().enumerate() {
            out[i] = v.as_f64().ok_or_else(|| {
                self.err(&format!("{field}[{i}]"), Problem::WrongType("a number"))
            })?;
        }
        Ok(out)
    }

    fn i16s(&self, field: &str) -> Result<Vec<i16>, LineError> {
        let a = self.array(field)?;
        a.iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_i64()
                    .and_then(|n| i16::try_from(n).ok())
                    .ok_or_else(|| {
                        let problem = if v.is_number() {
                            Problem::OutOfRange("an integer -32768..=32767")
                        } else {
                            Problem::WrongType("an integer")
                        };
                        self.err(&format!("{field}[{i}]"), problem)
                    })
            })
            .collect()
    }
}

fn parse_header(obj: &Obj<'_>) -> Result<Header, LineError> {
    let format = obj.str("format")?;
    if format != FORMAT {
        return Err(obj.err("format", Problem::WrongFormat(format.into())));
    }
    let version = obj.uint("version", u64::MAX, "an integer")?;
    if version != VERSION {
        return Err(obj.err("version", Problem::UnsupportedVersion(version)));
    }
    let site = Name::new(obj.str("site")?).map_err(|e| obj.err("site", Problem::BadName(e)))?;
    let radio = obj.str("radio")?.to_string();
    let sample_period_ns = obj.f64("sample_period_ns")?;
    let preamble_symbols = obj.uint(
        "preamble_symbols",
        u32::MAX.into(),
        "an integer 1..=4294967295",
    )?;
    let mut devices = Vec::new();
    for (i, d) in obj.array("devices")?.iter().enumerate() {
        let field = format!("devices[{i}]");
        let map = d
            .as_object()
            .ok_or_else(|| obj.err(&field, Problem::WrongType("an object")))?;
        let dev = Obj {
            map,
            line: obj.line,
        };
        let prefixed = |e: LineError| LineError {
            field: e.field.map(|f| format!("{field}.{f}")),
            ..e
        };
        let id = dev.id("id").map_err(prefixed)?;
        let pos = if map.contains_key("pos") {
            Some(dev.f64_3("pos").map_err(prefixed)?)
        } else {
            None
        };
        let attitude = if map.contains_key("attitude") {
            Some(dev.f64_3("attitude").map_err(prefixed)?)
        } else {
            None
        };
        devices.push(CaptureDevice { id, pos, attitude });
    }
    Ok(Header {
        site,
        radio,
        sample_period_ns,
        preamble_symbols: u32::try_from(preamble_symbols).unwrap_or(u32::MAX),
        devices,
    })
}

fn parse_cir(obj: &Obj<'_>) -> Result<CirRecord, LineError> {
    // Members are checked in the documented order, so the first one reported is the first one
    // a reader of the line would look at.
    let t = obj.f64("t")?;
    let rx = obj.id("rx")?;
    let tx = obj.id("tx")?;
    let fp = obj.f64("fp_index")?;
    let fp_index = match FpIndex::from_samples(fp) {
        None => {
            return Err(obj.err(
                "fp_index",
                Problem::OutOfRange("a number of samples in [0, 1024)"),
            ))
        }
        Some(q) if (q.to_samples() - fp).abs() <= FP_GRID_TOLERANCE => q,
        Some(_) => return Err(obj.err("fp_index", Problem::OffGrid(fp))),
    };
    let rxpacc = obj.u16("rxpacc")?;
    let first_index = obj.u16("first_index")?;
    let re = obj.i16s("re")?;
    let im = obj.i16s("im")?;
    if re.len() != im.len() {
        return Err(obj.err(
            "im",
            Problem::LengthMismatch {
                re: re.len(),
                im: im.len(),
            },
        ));
    }
    Ok(CirRecord {
        t,
        rx,
        tx,
        fp_index,
        rxpacc,
        first_index,
        samples: re
            .into_iter()
            .zip(im)
            .map(|(re, im)| Complex16 { re, im })
            .collect(),
    })
}

#[derive(Serialize)]
struct HeaderOut<'a> {
    r#type: &'static str,
    format: &'static str,
    version: u64,
    site: &'a str,
    radio: &'a str,
    sample_period_ns: f64,
    preamble_symbols: u32,
    devices: &'a [CaptureDevice],
}

/// One component of a sample slice, serialized as a JSON array without copying.
struct Part<'a>(&'a [Complex16], fn(&Complex16) -> i16);

impl Serialize for Part<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut seq = s.serialize_seq(Some(self.0.len()))?;
        for z in self.0 {
            seq.serialize_element(&(self.1)(z))?;
        }
        seq.end()
    }
}

#[derive(Serialize)]
struct CirOut<'a> {
    r#type: &'static str,
    t: f64,
    rx: DeviceId,
    tx: DeviceId,
    fp_index: f64,
    rxpacc: u16,
    first_index: u16,
    re: Part<'a>,
    im: Part<'a>,
}

#[derive(Serialize)]
struct RangeOut {
    r#type: &'static str,
    t: f64,
    a: DeviceId,
    b: DeviceId,
    range_m: f64,
}

#[derive(Serialize)]
struct OdometryOut {
    r#type: &'static str,
    t: f64,
    device: DeviceId,
    dp: f64,
    dtheta: f64,
}

#[derive(Serialize)]
struct ImuOut {
    r#type: &'static str,
    t: f64,
    device: DeviceId,
    acc: [f64; 3],
    gyr: [f64; 3],
}
