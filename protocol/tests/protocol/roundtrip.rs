//! Random round trips: every value that encodes decodes back to itself, through every encoding.

use cirrus_protocol::capture::{
    self, CaptureDevice, CaptureWriter, CirRecord, Header, OnBadLine, Record,
};
use cirrus_protocol::frame::{self, FrameDecoder};
use cirrus_protocol::keyspace::Key;
use cirrus_protocol::link::FpIndex;
use cirrus_protocol::mesh::{self, Occupancy, Track};
use cirrus_protocol::{DeviceId, Name};
use proptest::prelude::*;

use super::strategies::*;

fn name() -> impl Strategy<Value = Name> {
    "[a-zA-Z0-9_.äöüé-]{1,20}".prop_map(|s| Name::new(s).unwrap())
}

proptest! {
    #[test]
    fn link_messages_survive_framing(msgs in proptest::collection::vec(link_message(), 1..8)) {
        let mut stream = Vec::new();
        for m in &msgs {
            stream.extend(frame::to_frame(m).unwrap());
        }
        let mut decoder = FrameDecoder::new();
        let out: Vec<_> = decoder.feed(&stream).collect::<Result<_, _>>().unwrap();
        prop_assert_eq!(out, msgs);
        prop_assert_eq!(decoder.stats().errors(), 0);
    }

    #[test]
    fn target_paths(m in target_path()) {
        prop_assert_eq!(mesh::decode::<mesh::TargetPath>(&mesh::encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn ranges(m in range()) {
        prop_assert_eq!(mesh::decode::<mesh::Range>(&mesh::encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn cir_windows(m in cir_window()) {
        prop_assert_eq!(mesh::decode::<mesh::CirWindow>(&mesh::encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn odometry(m in mesh_odometry()) {
        prop_assert_eq!(mesh::decode::<mesh::Odometry>(&mesh::encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn imu(m in mesh_imu()) {
        prop_assert_eq!(mesh::decode::<mesh::Imu>(&mesh::encode(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn occupancy_json(zone in name(), occupied in any::<bool>(), count in any::<u32>(), since in f64_finite()) {
        let m = Occupancy { zone, occupied, count, since };
        prop_assert_eq!(mesh::from_json::<Occupancy>(&mesh::to_json(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn track_json(id in any::<u32>(), v in proptest::array::uniform9(f64_finite()), confidence in 0.0f64..=1.0) {
        let m = Track { id, t: v[0], x: v[1], y: v[2], vx: v[3], vy: v[4], cov: [[v[5], v[6]], [v[7], v[8]]], confidence };
        prop_assert_eq!(mesh::from_json::<Track>(&mesh::to_json(&m).unwrap()).unwrap(), m);
    }

    #[test]
    fn keys(site in name(), zone in name(), d in device(), tx in device(), id in any::<u32>()) {
        for key in [
            Key::TargetPath { site: site.clone(), device: d, tx },
            Key::Range { site: site.clone(), device: d, peer: tx },
            Key::Track { site: site.clone(), id },
            Key::Trail { site: site.clone(), id },
            Key::Presence { site: site.clone(), zone: zone.clone() },
            Key::State { site: site.clone(), path: vec![zone.clone(), site.clone()] },
        ] {
            prop_assert_eq!(key.to_string().parse::<Key>().unwrap(), key);
        }
    }

    #[test]
    fn captures(
        site in name(),
        mut times in proptest::collection::vec(-1e6f64..1e9, 1..20),
        cirs in proptest::collection::vec((proptest::collection::vec(sample(), 0..40), 0u16..u16::MAX, any::<u16>(), any::<u16>()), 1..20),
        ranges in proptest::collection::vec(f64_finite(), 0..5),
    ) {
        times.sort_by(f64::total_cmp);
        let header = Header {
            site,
            radio: "dw1000".into(),
            sample_period_ns: cirrus_protocol::DW1000_SAMPLE_PERIOD_NS,
            preamble_symbols: 128,
            devices: vec![
                CaptureDevice { id: DeviceId(1), pos: None, attitude: None },
                CaptureDevice { id: DeviceId(2), pos: Some([0.5, -1.25, 1.2]), attitude: Some([0.0, -0.1, 2.356]) },
            ],
        };
        let mut records = Vec::new();
        for (i, t) in times.iter().enumerate() {
            let (samples, fp, rxpacc, first_index) = cirs[i % cirs.len()].clone();
            records.push(Record::Cir(CirRecord {
                t: *t, rx: DeviceId(2), tx: DeviceId(1), fp_index: FpIndex::from_raw(fp), rxpacc, first_index, samples,
            }));
            if let Some(r) = ranges.get(i) {
                records.push(Record::Range(capture::RangeRecord { t: *t, a: DeviceId(1), b: DeviceId(2), range_m: *r }));
            }
        }
        let (mut writer, mut text) = CaptureWriter::new(&header).unwrap();
        text.push('\n');
        for r in &records {
            text.push_str(&writer.record(r).unwrap());
            text.push('\n');
        }
        let back = capture::read_str(&text, OnBadLine::Stop).unwrap();
        prop_assert_eq!(back.header, header);
        prop_assert_eq!(back.records, records);
        prop_assert!(back.bad_lines.is_empty());
    }
}
