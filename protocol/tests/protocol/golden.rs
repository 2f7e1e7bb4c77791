//! Golden bytes: the exact encoding of every wire message, written out by hand from the
//! postcard specification (LEB128 varints for unsigned integers, zigzag varints for signed ones,
//! little-endian IEEE floats, a varint length before sequences, none before fixed arrays, a
//! 0/1 byte before an option, a varint variant index before an enum) and, for frames, from
//! COBS and the zlib CRC-32.
//!
//! A failure here means the bytes on the wire changed. That is a breaking change for every
//! radio firmware and every deployed node: bump the version byte and document it, never just
//! update the expectation.

use super::hex;
use cirrus_protocol::frame::{self, FrameDecoder};
use cirrus_protocol::link::{
    CirDiagnostics, CirReport, Complex16, DsTwr, FirmwareRange, FpIndex, ImuSample, LinkMessage,
    Odometry, TwrReport,
};
use cirrus_protocol::mesh::{self, CirWindow, Occupancy, TargetPath, TpQuality};
use cirrus_protocol::{mesh::Range, DeviceId, DeviceTime, Name};

fn t(ticks: u64) -> DeviceTime {
    DeviceTime::new(ticks).unwrap()
}

fn cir_report() -> CirReport {
    let mut samples = heapless::Vec::new();
    samples.push(Complex16::new(-1, 100)).unwrap();
    samples.push(Complex16::new(-300, 32767)).unwrap();
    CirReport {
        rx: DeviceId(1),
        tx: DeviceId(300),
        seq: 7,
        rx_time: t(0x12_3456_789A),
        fp_index: FpIndex::from_raw(47_976), // 749.625 samples
        rxpacc: 120,
        first_index: 745,
        samples,
        diagnostics: Some(CirDiagnostics {
            fp_ampl1: 1000,
            fp_ampl2: 2000,
            fp_ampl3: 3000,
            std_noise: 50,
            cir_pwr: 12345,
        }),
    }
}

#[test]
fn cir_report_body() {
    let expected = hex(concat!(
        "01 ",                // rx 1
        "ac 02 ",             // tx 300 = 0x2c | 0x80, 300 >> 7 = 2
        "07 ",                // seq
        "9a f1 d9 a2 a3 02 ", // rx_time 0x12_3456_789a, 40 bits in 6 varint bytes
        "e8 f6 02 ",          // fp_index raw 47 976
        "78 ",                // rxpacc 120
        "e9 05 ",             // first_index 745
        "02 ",                // 2 samples
        "01 c8 01 ",          // re −1 → zigzag 1, im 100 → zigzag 200
        "d7 04 fe ff 03 ",    // re −300 → 599, im 32 767 → 65 534
        "01 ",                // diagnostics: Some
        "e8 07 d0 0f b8 17 ", // fp_ampl1..3 = 1000, 2000, 3000
        "32 b9 60",           // std_noise 50, cir_pwr 12 345
    ));
    assert_eq!(postcard::to_allocvec(&cir_report()).unwrap(), expected);
}

#[test]
fn twr_report_bodies() {
    let ds = TwrReport::DsTwr(DsTwr {
        initiator: DeviceId(1),
        responder: DeviceId(2),
        seq: 5,
        poll_tx: t(0),
        poll_rx: t(1000),
        resp_tx: t(2000),
        resp_rx: t(3000),
        final_tx: t(12345),
        final_rx: t(0xFF_FFFF_FFFF),
    });
    let expected = hex(concat!(
        "00 ",                   // variant 0: DsTwr
        "01 02 05 ",             // initiator, responder, seq
        "00 e8 07 d0 0f b8 17 ", // 0, 1000, 2000, 3000
        "b9 60 ",                // 12 345
        "ff ff ff ff ff 1f",     // 2^40 − 1
    ));
    assert_eq!(postcard::to_allocvec(&ds).unwrap(), expected);

    let fw = TwrReport::Range(FirmwareRange {
        initiator: DeviceId(3),
        responder: DeviceId(4),
        seq: 9,
        range_m: 3.25,
    });
    // Variant 1, ids, seq, 3.25f32 = 0x40500000 little-endian.
    assert_eq!(
        postcard::to_allocvec(&fw).unwrap(),
        hex("01 03 04 09 00 00 50 40")
    );
}

#[test]
fn odometry_and_imu_bodies() {
    let odo = Odometry {
        device: DeviceId(9),
        dp_m: 0.25,
        dtheta_rad: -0.5,
        interval_us: 15_000,
    };
    // 0.25f32 = 0x3e800000, −0.5f32 = 0xbf000000, 15 000 = 0x98 0x75.
    assert_eq!(
        postcard::to_allocvec(&odo).unwrap(),
        hex("09 00 00 80 3e 00 00 00 bf 98 75")
    );

    let imu = ImuSample {
        device: DeviceId(9),
        acc: [0.5, -1.0, 9.81],
        gyr: [0.0, 0.01, 4.5],
    };
    let expected = hex(concat!(
        "09 ",
        "00 00 00 3f 00 00 80 bf c3 f5 1c 41 ", // 0.5, −1.0, 9.81 (0x411cf5c3)
        "00 00 00 00 0a d7 23 3c 00 00 90 40",  // 0.0, 0.01 (0x3c23d70a), 4.5
    ));
    assert_eq!(postcard::to_allocvec(&imu).unwrap(), expected);
}

/// The worked example of `docs/serial-protocol.md`, byte for byte.
#[test]
fn odometry_frame_matches_the_documented_example() {
    let msg = LinkMessage::Odometry(Odometry {
        device: DeviceId(9),
        dp_m: 0.25,
        dtheta_rad: -0.5,
        interval_us: 15_000,
    });
    // payload = 01 (version) 03 (tag) body 2b 14 a3 22 (CRC-32 0x22a3142b of the 13 bytes
    // before it, little-endian); COBS replaces each zero by the distance to the next one;
    // a delimiter 00 on each side.
    let expected = hex("00 04 01 03 09 01 03 80 3e 01 01 08 bf 98 75 2b 14 a3 22 00");
    let framed = frame::to_frame(&msg).unwrap();
    assert_eq!(framed, expected);
    let mut decoder = FrameDecoder::new();
    let out: Vec<_> = decoder.feed(&expected).collect();
    assert_eq!(out, vec![Ok(msg)]);
}

#[test]
fn worst_case_cir_frame_fits() {
    // 64 samples of maximal varint length and all diagnostics: the size docs/serial-protocol.md
    // states. rx/tx/first_index/rxpacc/fp 3 bytes each, seq 1, time 6, length 1,
    // 64 · 6 sample bytes, option 1 + 5 · 3 → 423 body bytes + 6 overhead = 429.
    let mut samples = heapless::Vec::new();
    for _ in 0..64 {
        samples.push(Complex16::new(i16::MIN, i16::MIN)).unwrap();
    }
    let report = CirReport {
        rx: DeviceId(u16::MAX),
        tx: DeviceId(u16::MAX - 1),
        seq: 255,
        rx_time: t(0xFF_FFFF_FFFF),
        fp_index: FpIndex::from_raw(u16::MAX),
        rxpacc: u16::MAX,
        first_index: u16::MAX,
        samples,
        diagnostics: Some(CirDiagnostics {
            fp_ampl1: u16::MAX,
            fp_ampl2: u16::MAX,
            fp_ampl3: u16::MAX,
            std_noise: u16::MAX,
            cir_pwr: u16::MAX,
        }),
    };
    let body = postcard::to_allocvec(&report).unwrap();
    assert_eq!(body.len() + frame::PAYLOAD_OVERHEAD, 429);
    assert!(body.len() + frame::PAYLOAD_OVERHEAD <= frame::MAX_PAYLOAD);
    let framed = frame::to_frame(&LinkMessage::Cir(report.clone())).unwrap();
    assert!(framed.len() <= frame::MAX_FRAME);
    let mut decoder = FrameDecoder::new();
    assert_eq!(
        decoder.feed(&framed).collect::<Vec<_>>(),
        vec![Ok(LinkMessage::Cir(report))]
    );
}

#[test]
fn mesh_target_path() {
    let tp = TargetPath {
        t: 1.5,
        rx: DeviceId(2),
        tx: DeviceId(300),
        delay_ns: 2.5,
        quality: TpQuality {
            segments: 7,
            peak: 0.75,
        },
    };
    let expected = hex(concat!(
        "01 ",                      // mesh version
        "00 00 00 00 00 00 f8 3f ", // t 1.5f64
        "02 ac 02 ",                // rx 2, tx 300
        "00 00 20 40 ",             // delay 2.5f32
        "07 00 00 40 3f",           // segments 7, peak 0.75f32
    ));
    assert_eq!(mesh::encode(&tp).unwrap(), expected);
    assert_eq!(mesh::decode::<TargetPath>(&expected).unwrap(), tp);
}

#[test]
fn mesh_range() {
    let r = Range {
        t: 100.25,
        a: DeviceId(1),
        b: DeviceId(2),
        range_m: 3.25,
        std_m: 0.125,
    };
    let expected = hex("01 00 00 00 00 00 10 59 40 01 02 00 00 50 40 00 00 00 3e");
    assert_eq!(mesh::encode(&r).unwrap(), expected);
    assert_eq!(mesh::decode::<Range>(&expected).unwrap(), r);
}

#[test]
fn mesh_cir_window() {
    let mut samples = [Complex16::default(); 11];
    samples[2] = Complex16::new(-1, 100);
    samples[10] = Complex16::new(1, -1);
    let w = CirWindow {
        t: 1.5,
        rx: DeviceId(9),
        tx: DeviceId(1),
        fp_offset: 0.25,
        samples,
    };
    let expected = hex(concat!(
        "01 00 00 00 00 00 00 f8 3f 09 01 ",
        "00 00 80 3e ",                               // fp_offset 0.25f32
        "00 00 00 00 01 c8 01 ", // samples 0, 1 are zero; sample 2 = (−1, 100); no length
        "00 00 00 00 00 00 00 00 00 00 00 00 00 00 ", // samples 3..=9
        "02 01",                 // sample 10 = (1, −1) → zigzag 2, 1
    ));
    assert_eq!(mesh::encode(&w).unwrap(), expected);
    assert_eq!(mesh::decode::<CirWindow>(&expected).unwrap(), w);
}

#[test]
fn mesh_odometry() {
    let o = mesh::Odometry {
        t: 1.5,
        device: DeviceId(9),
        dp_m: 0.25,
        dtheta_rad: -0.5,
        dt_s: 0.5,
    };
    let expected = hex("01 00 00 00 00 00 00 f8 3f 09 00 00 80 3e 00 00 00 bf 00 00 00 3f");
    assert_eq!(mesh::encode(&o).unwrap(), expected);
    assert_eq!(mesh::decode::<mesh::Odometry>(&expected).unwrap(), o);
}

#[test]
fn mesh_imu() {
    let m = mesh::Imu {
        t: 1.5,
        device: DeviceId(300),
        acc: [0.5, -1.0, 9.81],
        gyr: [0.0, 0.01, 4.5],
    };
    let expected = hex(concat!(
        "01 ",                                  // version
        "00 00 00 00 00 00 f8 3f ",             // t 1.5
        "ac 02 ",                               // device 300 = 0x2c | 0x80, 300 >> 7 = 2
        "00 00 00 3f 00 00 80 bf c3 f5 1c 41 ", // acc 0.5, −1.0, 9.81 (0x411cf5c3)
        "00 00 00 00 0a d7 23 3c 00 00 90 40",  // gyr 0.0, 0.01 (0x3c23d70a), 4.5
    ));
    assert_eq!(mesh::encode(&m).unwrap(), expected);
    assert_eq!(mesh::decode::<mesh::Imu>(&expected).unwrap(), m);
}

#[test]
fn json_messages() {
    use mesh::{
        DevicePosition, DevicePositions, LinkCounts, NodeStatus, RadioInfo, RejectionCounts,
        TagPose, Track, ZenohState,
    };

    fn check<T: mesh::JsonMessage + PartialEq + std::fmt::Debug>(msg: T, text: &str) {
        assert_eq!(
            String::from_utf8(mesh::to_json(&msg).unwrap()).unwrap(),
            text
        );
        assert_eq!(mesh::from_json::<T>(text.as_bytes()).unwrap(), msg);
    }

    check(
        Occupancy {
            zone: Name::new("kitchen").unwrap(),
            occupied: true,
            count: 1,
            since: 12.5,
        },
        r#"{"v":1,"zone":"kitchen","occupied":true,"count":1,"since":12.5}"#,
    );
    check(
        Track {
            id: 3,
            t: 2.0,
            x: 1.0,
            y: -0.5,
            vx: 0.25,
            vy: 0.0,
            cov: [[0.01, 0.0], [0.0, 0.02]],
            confidence: 0.9,
        },
        r#"{"v":1,"id":3,"t":2.0,"x":1.0,"y":-0.5,"vx":0.25,"vy":0.0,"cov":[[0.01,0.0],[0.0,0.02]],"confidence":0.9}"#,
    );
    check(
        DevicePositions {
            t: 5.0,
            devices: vec![
                DevicePosition {
                    id: DeviceId(1),
                    x: 0.0,
                    y: 0.0,
                    z: 1.2,
                    std_m: 0.03,
                },
                DevicePosition {
                    id: DeviceId(2),
                    x: 4.0,
                    y: 0.0,
                    z: 1.2,
                    std_m: 0.03,
                },
            ],
        },
        r#"{"v":1,"t":5.0,"devices":[{"id":1,"x":0.0,"y":0.0,"z":1.2,"std_m":0.03},{"id":2,"x":4.0,"y":0.0,"z":1.2,"std_m":0.03}]}"#,
    );
    check(
        TagPose {
            tag: DeviceId(9),
            t: 1.0,
            x: 2.0,
            y: 3.0,
            heading_rad: 0.5,
            cov: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.1]],
        },
        r#"{"v":1,"tag":9,"t":1.0,"x":2.0,"y":3.0,"heading_rad":0.5,"cov":[[1.0,0.0,0.0],[0.0,1.0,0.0],[0.0,0.0,0.1]]}"#,
    );
    check(
        NodeStatus {
            device: DeviceId(4),
            uptime_s: 60.0,
            cir_rate_hz: 188.0,
            cirs: 11280,
            rejections: RejectionCounts {
                rxpacc: 1,
                pre_first_path: 2,
                amplitude: 3,
                out_of_window: 0,
            },
            detections: 5000,
            radio: RadioInfo {
                radio: "dw1000".into(),
                sample_period_ns: 1.001602564102564,
                preamble_symbols: 128,
            },
            link: LinkCounts {
                frames: 11290,
                errors: 2,
                reconnects: 1,
            },
            zenoh: ZenohState {
                mode: "peer".into(),
                peers: 3,
                routers: 0,
            },
        },
        r#"{"v":1,"device":4,"uptime_s":60.0,"cir_rate_hz":188.0,"cirs":11280,"rejections":{"rxpacc":1,"pre_first_path":2,"amplitude":3,"out_of_window":0},"detections":5000,"radio":{"radio":"dw1000","sample_period_ns":1.001602564102564,"preamble_symbols":128},"link":{"frames":11290,"errors":2,"reconnects":1},"zenoh":{"mode":"peer","peers":3,"routers":0}}"#,
    );
}
