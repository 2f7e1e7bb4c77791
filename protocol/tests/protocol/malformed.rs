//! Malformed inputs, each with the mistake or attack it stands for. Every one must come back as
//! an error value that says what is wrong — never a panic, never a silently altered value.

use cirrus_protocol::capture::{self, CaptureReader, Line, OnBadLine, Problem};
use cirrus_protocol::frame::{self, FrameError, LINK_VERSION};
use cirrus_protocol::mesh::{self, MeshError, Occupancy, TargetPath, TpQuality, Track};
use cirrus_protocol::{DeviceId, Invalid, Name};

use super::hex;

/// Payload with a correct CRC around `tag` and `body`, so only the body is at fault.
fn payload(tag: u8, body: &[u8]) -> Vec<u8> {
    let mut p = vec![LINK_VERSION, tag];
    p.extend(body);
    let crc = crc32fast::hash(&p);
    p.extend(crc.to_le_bytes());
    p
}

fn body_error(tag: u8, body: &str) -> FrameError {
    frame::decode_payload(&payload(tag, &hex(body))).unwrap_err()
}

#[test]
fn cir_with_65_samples() {
    // A firmware bug (or a hostile sender) claims more samples than a report can hold: the
    // fixed-capacity vector must refuse rather than overflow or truncate.
    let mut body = String::from("01 02 00 00 00 00 00 41 "); // rx, tx, seq, time, fp, rxpacc, first, len 65
    body.push_str(&"00 00 ".repeat(65));
    body.push_str("00");
    assert!(matches!(
        body_error(frame::tag::CIR, &body),
        FrameError::Body { tag: 1, .. }
    ));
}

#[test]
fn timestamp_wider_than_40_bits() {
    // 2^40 as a varint: a sender that forgot to mask the 40-bit counter read into a u64.
    let e = body_error(frame::tag::CIR, "01 02 00 80 80 80 80 80 20 00 00 00 00 00");
    assert!(matches!(e, FrameError::Body { .. }), "{e:?}");
}

#[test]
fn body_cut_short() {
    // The line dropped bytes but the CRC was computed over what remained (a buggy sender):
    // the body ends in the middle of the transmitter id's varint.
    assert!(matches!(
        body_error(frame::tag::CIR, "01 ac"),
        FrameError::Body { .. }
    ));
}

#[test]
fn overlong_varint() {
    // A u16 spread over four varint bytes: not canonical postcard, and a classic way to smuggle
    // values past length checks.
    assert!(matches!(
        body_error(
            frame::tag::ODOMETRY,
            "80 80 80 01 00 00 00 00 00 00 00 00 00"
        ),
        FrameError::Body { .. }
    ));
}

#[test]
fn trailing_bytes_after_the_body() {
    // Firmware one version ahead appended a field: the decoder must not silently drop it.
    let e = body_error(frame::tag::ODOMETRY, "09 00 00 80 3e 00 00 00 bf 98 75 ff");
    assert_eq!(
        e,
        FrameError::TrailingBytes {
            tag: frame::tag::ODOMETRY,
            extra: 1
        }
    );
}

#[test]
fn nan_odometry() {
    // Wheel encoders divided by a zero interval: NaN must not enter the particle filter.
    let e = body_error(frame::tag::ODOMETRY, "09 00 00 c0 7f 00 00 00 00 00");
    assert!(
        matches!(e, FrameError::Invalid(Invalid { field: "dp_m", .. })),
        "{e:?}"
    );
}

#[test]
fn cir_from_itself() {
    // rx == tx: the host mislabelled the report; as a channel it would be an ellipse of zero size.
    let e = body_error(frame::tag::CIR, "05 05 00 00 00 00 00 00 00");
    assert!(
        matches!(e, FrameError::Invalid(Invalid { field: "tx", .. })),
        "{e:?}"
    );
}

#[test]
fn mesh_version_and_framing_faults() {
    let good = mesh::encode(&TargetPath {
        t: 1.0,
        rx: DeviceId(1),
        tx: DeviceId(2),
        delay_ns: 3.0,
        quality: TpQuality {
            segments: 5,
            peak: 1.0,
        },
    })
    .unwrap();
    // An empty zenoh payload, e.g. a put with no body.
    assert_eq!(mesh::decode::<TargetPath>(&[]), Err(MeshError::Empty));
    // A node running a newer release: refuse, do not guess.
    let mut newer = good.clone();
    newer[0] = 2;
    assert_eq!(
        mesh::decode::<TargetPath>(&newer),
        Err(MeshError::UnsupportedVersion { found: 2 })
    );
    // Truncated in transit.
    assert!(matches!(
        mesh::decode::<TargetPath>(&good[..good.len() - 1]),
        Err(MeshError::Body(_))
    ));
    // A longer message decoded as a shorter one: a publisher on the wrong key.
    let mut longer = good.clone();
    longer.push(0);
    assert_eq!(
        mesh::decode::<TargetPath>(&longer),
        Err(MeshError::TrailingBytes(1))
    );
}

#[test]
fn mesh_non_finite_values_are_refused_both_ways() {
    let mut tp = TargetPath {
        t: 1.0,
        rx: DeviceId(1),
        tx: DeviceId(2),
        delay_ns: f32::NAN,
        quality: TpQuality {
            segments: 5,
            peak: 1.0,
        },
    };
    assert!(matches!(
        mesh::encode(&tp),
        Err(MeshError::Invalid(Invalid {
            field: "delay_ns",
            ..
        }))
    ));
    // Hand-made bytes with an infinite delay (0x7f800000).
    let bytes = hex("01 00 00 00 00 00 00 f0 3f 01 02 00 00 80 7f 05 00 00 80 3f");
    assert!(matches!(
        mesh::decode::<TargetPath>(&bytes),
        Err(MeshError::Invalid(_))
    ));
    tp.delay_ns = 3.0;
    tp.tx = DeviceId(1);
    assert!(matches!(
        mesh::encode(&tp),
        Err(MeshError::Invalid(Invalid { field: "tx", .. }))
    ));
}

#[test]
fn mesh_imu_faults() {
    // t 1.5, device 9, acc [0, 0, 9.81], gyr [0, 0, 0.02].
    let good = hex(concat!(
        "01 00 00 00 00 00 00 f8 3f 09 ",
        "00 00 00 00 00 00 00 00 c3 f5 1c 41 ",
        "00 00 00 00 00 00 00 00 0a d7 a3 3c",
    ));
    assert!(mesh::decode::<mesh::Imu>(&good).is_ok());
    // A saturated or broken sensor: NaN (0x7fc00000) in the gyro's x, +inf in the
    // accelerometer's z. Refused on the way in, naming the field.
    let mut nan_gyr = good.clone();
    nan_gyr[22..26].copy_from_slice(&hex("00 00 c0 7f"));
    assert!(
        matches!(
            mesh::decode::<mesh::Imu>(&nan_gyr),
            Err(MeshError::Invalid(Invalid { field: "gyr", .. }))
        ),
        "{:?}",
        mesh::decode::<mesh::Imu>(&nan_gyr)
    );
    let mut inf_acc = good.clone();
    inf_acc[18..22].copy_from_slice(&hex("00 00 80 7f"));
    assert!(matches!(
        mesh::decode::<mesh::Imu>(&inf_acc),
        Err(MeshError::Invalid(Invalid { field: "acc", .. }))
    ));
    // ... and on the way out.
    let m = mesh::Imu {
        t: f64::INFINITY,
        device: DeviceId(9),
        acc: [0.0, 0.0, 9.81],
        gyr: [0.0; 3],
    };
    assert!(matches!(
        mesh::encode(&m),
        Err(MeshError::Invalid(Invalid { field: "t", .. }))
    ));
    // Cut short: a sample with only the accelerometer.
    assert!(matches!(
        mesh::decode::<mesh::Imu>(&good[..22]),
        Err(MeshError::Body(_))
    ));
    // A longer message on the IMU key: bytes left over.
    let mut longer = good.clone();
    longer.extend([0, 0]);
    assert_eq!(
        mesh::decode::<mesh::Imu>(&longer),
        Err(MeshError::TrailingBytes(2))
    );
}

#[test]
fn json_faults() {
    // No version: a hand-written message from a script that skipped the contract.
    assert!(matches!(
        mesh::from_json::<Occupancy>(br#"{"zone":"kitchen","occupied":true,"count":1,"since":0.0}"#),
        Err(MeshError::Json(m)) if m.contains("`v`")
    ));
    // A future version.
    assert_eq!(
        mesh::from_json::<Occupancy>(
            br#"{"v":2,"zone":"kitchen","occupied":true,"count":1,"since":0.0}"#
        ),
        Err(MeshError::UnsupportedVersion { found: 2 })
    );
    // A zone that would split an MQTT topic in two.
    assert!(matches!(
        mesh::from_json::<Occupancy>(
            br#"{"v":1,"zone":"a/b","occupied":true,"count":1,"since":0.0}"#
        ),
        Err(MeshError::Json(_))
    ));
    // A count as a string, as some home-automation templates produce.
    assert!(matches!(
        mesh::from_json::<Occupancy>(
            br#"{"v":1,"zone":"k","occupied":true,"count":"1","since":0.0}"#
        ),
        Err(MeshError::Json(_))
    ));
    // Confidence outside [0, 1].
    let track = br#"{"v":1,"id":3,"t":2.0,"x":1.0,"y":-0.5,"vx":0.25,"vy":0.0,"cov":[[0.01,0.0],[0.0,0.02]],"confidence":1.5}"#;
    assert!(matches!(
        mesh::from_json::<Track>(track),
        Err(MeshError::Invalid(Invalid {
            field: "confidence",
            ..
        }))
    ));
    // NaN would be written as `null` by a JSON encoder: refuse to send it instead.
    let occ = Occupancy {
        zone: Name::new("k").unwrap(),
        occupied: false,
        count: 0,
        since: f64::NAN,
    };
    assert!(matches!(mesh::to_json(&occ), Err(MeshError::Invalid(_))));
    // Not JSON at all.
    assert!(matches!(
        mesh::from_json::<Occupancy>(b"\xff\xfe"),
        Err(MeshError::Json(_))
    ));
}

const HEADER: &str = r#"{"type":"header","format":"uwb-capture","version":1,"site":"lab","radio":"dw1000","sample_period_ns":1.0016025641,"preamble_symbols":128,"devices":[{"id":1},{"id":2,"pos":[0,0,1.2]}]}"#;

fn cir(fields: &str) -> String {
    format!(r#"{{"type":"cir",{fields}}}"#)
}

const GOOD_CIR: &str =
    r#""t":1.0,"rx":2,"tx":1,"fp_index":3.5,"rxpacc":120,"first_index":0,"re":[1,2],"im":[3,4]"#;

/// Read HEADER then `line`; the outcome of line 2.
fn line2(line: &str) -> Result<Line, capture::LineError> {
    let mut r = CaptureReader::new();
    assert_eq!(r.read_line(HEADER), Ok(Line::Header));
    r.read_line(line)
}

fn fault(line: &str) -> (Option<String>, Problem) {
    let e = line2(line).unwrap_err();
    assert_eq!(e.line, 2);
    (e.field, e.problem)
}

#[test]
fn capture_reports_line_and_field() {
    assert!(matches!(line2(&cir(GOOD_CIR)), Ok(Line::Record(_))));
    let field = |s: &str| Some(s.to_string());
    // Each bad line names the member a person must fix.
    let cases: Vec<(String, Option<String>, Problem)> = vec![
        // A converter wrote ids as strings.
        (
            cir(&GOOD_CIR.replace(r#""rx":2"#, r#""rx":"2""#)),
            field("rx"),
            Problem::WrongType("an integer"),
        ),
        // An id wider than the radio's 16-bit address.
        (
            cir(&GOOD_CIR.replace(r#""rx":2"#, r#""rx":70000"#)),
            field("rx"),
            Problem::OutOfRange("an integer 0..=65535"),
        ),
        // A sample outside i16: the converter read the wrong register width.
        (
            cir(&GOOD_CIR.replace("[1,2]", "[1,40000]")),
            field("re[1]"),
            Problem::OutOfRange("an integer -32768..=32767"),
        ),
        // I and Q of different lengths: one of them was truncated.
        (
            cir(&GOOD_CIR.replace("[3,4]", "[3]")),
            field("im"),
            Problem::LengthMismatch { re: 2, im: 1 },
        ),
        // A first-path index off the chip's 1/64 grid: not what the chip reported. (3.3 is
        // 0.003 samples from 3.296875, beyond the tolerance for values printed with 4 decimals.)
        (
            cir(&GOOD_CIR.replace("3.5", "3.3")),
            field("fp_index"),
            Problem::OffGrid(3.3),
        ),
        // Negative first-path index.
        (
            cir(&GOOD_CIR.replace("3.5", "-1")),
            field("fp_index"),
            Problem::OutOfRange("a number of samples in [0, 1024)"),
        ),
        // A device the header never declared: records from another capture mixed in.
        (
            cir(&GOOD_CIR.replace(r#""tx":1"#, r#""tx":3"#)),
            field("tx"),
            Problem::UnknownDevice(DeviceId(3)),
        ),
        // A receiver hearing itself.
        (
            cir(&GOOD_CIR.replace(r#""tx":1"#, r#""tx":2"#)),
            field("tx"),
            Problem::SelfChannel(DeviceId(2)),
        ),
        // A missing member.
        (
            cir(&GOOD_CIR.replace(r#""rxpacc":120,"#, "")),
            field("rxpacc"),
            Problem::Missing,
        ),
        // A second header: two captures concatenated.
        (HEADER.to_string(), field("type"), Problem::DuplicateHeader),
        // Not an object.
        ("[1,2,3]".to_string(), None, Problem::NotAnObject),
        // Range from a device to itself.
        (
            r#"{"type":"range","t":1,"a":1,"b":1,"range_m":2.0}"#.to_string(),
            field("b"),
            Problem::SelfChannel(DeviceId(1)),
        ),
        // IMU with two axes.
        (
            r#"{"type":"imu","t":1,"device":1,"acc":[0,0],"gyr":[0,0,0]}"#.to_string(),
            field("acc"),
            Problem::WrongType("an array of 3 numbers"),
        ),
    ];
    for (line, field, problem) in cases {
        assert_eq!(fault(&line), (field, problem), "{line}");
    }
    // Broken JSON: the line as a whole.
    assert!(matches!(
        fault(r#"{"type":"cir","t":"#),
        (None, Problem::Json(_))
    ));
}

#[test]
fn capture_snaps_four_decimal_first_path_indices() {
    // 814.7188 is how a 4-decimal log prints the chip's 814.71875 (= 814 + 46/64).
    let Ok(Line::Record(capture::Record::Cir(c))) =
        line2(&cir(&GOOD_CIR.replace("3.5", "814.7188")))
    else {
        panic!("a 4-decimal fp_index must be read");
    };
    assert_eq!(c.fp_index.raw(), 814 * 64 + 46);
}

#[test]
fn capture_time_order() {
    let mut r = CaptureReader::new();
    r.read_line(HEADER).unwrap();
    r.read_line(&cir(GOOD_CIR)).unwrap();
    // The same time again is fine (two radios, one timestamp).
    r.read_line(&cir(GOOD_CIR)).unwrap();
    let e = r
        .read_line(&cir(&GOOD_CIR.replace(r#""t":1.0"#, r#""t":0.5"#)))
        .unwrap_err();
    assert_eq!((e.line, e.field.as_deref()), (4, Some("t")));
    assert_eq!(
        e.problem,
        Problem::NotInTimeOrder {
            previous: 1.0,
            t: 0.5
        }
    );
    assert_eq!(
        e.to_string(),
        "line 4, field `t`: time 0.5 is earlier than the previous record's 1"
    );
}

#[test]
fn capture_header_faults_are_fatal() {
    for (text, field, problem) in [
        // Someone fed a different JSON Lines file.
        (
            HEADER.replace("uwb-capture", "other"),
            Some("format"),
            Problem::WrongFormat("other".into()),
        ),
        // A newer capture format: refuse rather than misread.
        (
            HEADER.replace(r#""version":1"#, r#""version":2"#),
            Some("version"),
            Problem::UnsupportedVersion(2),
        ),
        // A site that cannot become a key.
        (
            HEADER.replace(r#""site":"lab""#, r#""site":"my lab""#),
            Some("site"),
            Problem::BadName(cirrus_protocol::NameError::ForbiddenChar { found: ' ' }),
        ),
        // Two devices with one id.
        (
            HEADER.replace(r#"{"id":2,"#, r#"{"id":1,"#),
            Some("devices"),
            Problem::DuplicateDevice(DeviceId(1)),
        ),
        // A device position with two coordinates, named down to the member.
        (
            HEADER.replace("[0,0,1.2]", "[0,0]"),
            Some("devices[1].pos"),
            Problem::WrongType("an array of 3 numbers"),
        ),
        // An attitude with two angles, named down to the member.
        (
            HEADER.replace("\"pos\":[0,0,1.2]", "\"pos\":[0,0,1.2],\"attitude\":[0,0]"),
            Some("devices[1].attitude"),
            Problem::WrongType("an array of 3 numbers"),
        ),
        // An attitude for a device whose position is not known: it cannot be used.
        (
            HEADER.replace("{\"id\":1}", "{\"id\":1,\"attitude\":[0,0,1.5]}"),
            Some("devices"),
            Problem::AttitudeWithoutPosition(DeviceId(1)),
        ),
        // A record first: the header is missing.
        (cir(GOOD_CIR), Some("type"), Problem::MissingHeader),
    ] {
        let text = format!("{text}\n{}\n", cir(GOOD_CIR));
        // Even when skipping bad lines, a bad header stops the read: nothing after it can be
        // interpreted.
        let e = capture::read_str(&text, OnBadLine::Skip).unwrap_err();
        assert_eq!(
            (e.line, e.field.as_deref(), &e.problem),
            (1, field, &problem),
            "{text}"
        );
        assert!(e.is_fatal());
    }
    assert_eq!(capture::read_str("", OnBadLine::Skip).unwrap_err().line, 1);
}

/// The header of docs/capture-format.md with a surveyed attitude: read, and written back byte
/// for byte.
#[test]
fn a_header_with_a_surveyed_attitude_reads_and_writes_back_byte_for_byte() {
    let line = r#"{"type":"header","format":"uwb-capture","version":1,"site":"lab","radio":"dw1000","sample_period_ns":1.0016025641,"preamble_symbols":128,"devices":[{"id":1},{"id":2,"pos":[3.9,0.1,1.2],"attitude":[0.0,-0.1,2.356]}]}"#;
    let c = capture::read_str(&format!("{line}\n"), OnBadLine::Stop).unwrap();
    let d = &c.header.devices[1];
    assert_eq!(
        (d.id, d.pos, d.attitude),
        (DeviceId(2), Some([3.9, 0.1, 1.2]), Some([0.0, -0.1, 2.356]))
    );
    assert_eq!(c.header.devices[0].attitude, None);
    let (_, written) = capture::CaptureWriter::new(&c.header).unwrap();
    assert_eq!(written, line);
    // The writer refuses what the reader refuses.
    let mut h = c.header.clone();
    h.devices[0].attitude = Some([0.0, 0.0, 1.0]);
    let e = capture::CaptureWriter::new(&h).unwrap_err();
    assert_eq!(e.problem, Problem::AttitudeWithoutPosition(DeviceId(1)));
    h.devices[0].attitude = None;
    h.devices[1].attitude = Some([0.0, f64::NAN, 1.0]);
    let e = capture::CaptureWriter::new(&h).unwrap_err();
    assert_eq!(e.field.as_deref(), Some("devices[].attitude"));
}

/// The attitude's convention by hand: yaw alone turns the antenna's x axis (its boresight)
/// toward the site's y; pitch alone tips it down (toward −z); roll alone turns its y toward z.
#[test]
fn attitude_rotations_by_hand() {
    let apply = |a: [f64; 3], v: [f64; 3]| {
        let r = capture::attitude_matrix(a);
        [0, 1, 2].map(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
    };
    let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
    let q = std::f64::consts::FRAC_PI_2;
    assert!(close(
        apply([0.0, 0.0, q], [1.0, 0.0, 0.0]),
        [0.0, 1.0, 0.0]
    ));
    assert!(close(
        apply([0.0, q, 0.0], [1.0, 0.0, 0.0]),
        [0.0, 0.0, -1.0]
    ));
    assert!(close(
        apply([q, 0.0, 0.0], [0.0, 1.0, 0.0]),
        [0.0, 0.0, 1.0]
    ));
    // Z-Y-X: yaw 90° then pitch 90° points the boresight straight down, its y along −x.
    assert!(close(apply([0.0, q, q], [1.0, 0.0, 0.0]), [0.0, 0.0, -1.0]));
    assert!(close(apply([0.0, q, q], [0.0, 1.0, 0.0]), [-1.0, 0.0, 0.0]));
    // A rotation: orthonormal, determinant 1.
    let r = capture::attitude_matrix([0.3, -0.7, 2.1]);
    for i in 0..3 {
        for j in 0..3 {
            let d: f64 = (0..3).map(|k| r[i][k] * r[j][k]).sum();
            assert!((d - f64::from(u8::from(i == j))).abs() < 1e-12);
        }
    }
}

#[test]
fn capture_policy_skip_or_stop() {
    let bad = cir(&GOOD_CIR.replace(r#""rx":2"#, r#""rx":-2"#));
    let text = format!(
        "{HEADER}\r\n{}\r\n{bad}\r\n\r\n{{\"type\":\"uwb-future-thing\",\"t\":2}}\r\n{}\r\n",
        cir(GOOD_CIR),
        cir(GOOD_CIR)
    );
    let c = capture::read_str(&text, OnBadLine::Skip).unwrap();
    assert_eq!(c.records.len(), 2);
    assert_eq!(c.bad_lines.len(), 1);
    assert_eq!(
        (c.bad_lines[0].line, c.bad_lines[0].field.as_deref()),
        (3, Some("rx"))
    );
    // The unknown type is skipped and reported, with its line, for the caller to warn about.
    assert_eq!(c.unknown, vec![(5, "uwb-future-thing".to_string())]);
    let e = capture::read_str(&text, OnBadLine::Stop).unwrap_err();
    assert_eq!(e.line, 3);
}

#[test]
fn non_minimal_varint_within_the_maximal_length() {
    // Documented in docs/serial-protocol.md: `e9 80 00` is 105 written in three bytes. postcard
    // accepts it (the value is unambiguous); four bytes for a u16 are refused (`overlong_varint`).
    let msg = frame::decode_payload(&payload(
        frame::tag::ODOMETRY,
        &hex("e9 80 00 00 00 00 00 00 00 00 00 00"),
    ))
    .unwrap();
    let cirrus_protocol::link::LinkMessage::Odometry(o) = msg else {
        panic!("{msg:?}")
    };
    assert_eq!(o.device, DeviceId(105));
}
