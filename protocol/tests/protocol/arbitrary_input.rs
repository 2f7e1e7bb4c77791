//! Fuzzing in CI: arbitrary and mutated inputs to every decoder. Each must return a value or an
//! error — a panic fails the test — and the frame decoder's counters must account for every
//! frame it yielded. `CIRRUS_FUZZ_CASES` sets how many inputs each property runs (2000 by
//! default). (`fuzz/` holds cargo-fuzz targets for longer, coverage-guided runs.)

use cirrus_protocol::capture::{self, OnBadLine};
use cirrus_protocol::frame::{self, FrameDecoder};
use cirrus_protocol::keyspace::Key;
use cirrus_protocol::mesh::{
    self, CirWindow, DevicePositions, NodeStatus, Occupancy, Range, TagPose, TargetPath, Track,
};
use proptest::prelude::*;

use super::strategies::{cir_window, link_message, mesh_imu, target_path};

fn mesh_decoders(bytes: &[u8]) {
    let _ = mesh::decode::<TargetPath>(bytes);
    let _ = mesh::decode::<Range>(bytes);
    let _ = mesh::decode::<CirWindow>(bytes);
    let _ = mesh::decode::<mesh::Odometry>(bytes);
    let _ = mesh::decode::<mesh::Imu>(bytes);
    let _ = mesh::from_json::<NodeStatus>(bytes);
    let _ = mesh::from_json::<DevicePositions>(bytes);
    let _ = mesh::from_json::<Track>(bytes);
    let _ = mesh::from_json::<Occupancy>(bytes);
    let _ = mesh::from_json::<TagPose>(bytes);
}

fn cases() -> u32 {
    std::env::var("CIRRUS_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2000)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), ..ProptestConfig::default() })]

    #[test]
    fn frame_decoder_takes_any_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..2048)) {
        let mut decoder = FrameDecoder::new();
        let yielded = decoder.feed(&bytes).count() as u64;
        let s = *decoder.stats();
        prop_assert_eq!(yielded, s.frames + s.errors());
    }

    #[test]
    fn payload_decoder_takes_any_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let _ = frame::decode_payload(&bytes);
    }

    /// Valid payloads with their CRC fixed up after mutation reach the body decoders, which
    /// random bytes almost never do.
    #[test]
    fn body_decoders_take_mutated_bodies(
        msg in link_message(),
        flips in proptest::collection::vec((any::<proptest::sample::Index>(), any::<u8>()), 1..4),
        cut in any::<proptest::sample::Index>(),
    ) {
        let framed = frame::to_frame(&msg).unwrap();
        let mut payload = vec![0u8; framed.len()];
        let n = cobs::decode(&framed[1..framed.len() - 1], &mut payload).unwrap();
        payload.truncate(n - 4);
        for (at, x) in &flips {
            // Keep the version byte so the body is what gets exercised.
            let at = 1 + at.index(payload.len() - 1);
            payload[at] ^= x;
        }
        payload.truncate(2 + cut.index(payload.len() - 1));
        let crc = crc32fast::hash(&payload);
        payload.extend(crc.to_le_bytes());
        let _ = frame::decode_payload(&payload);
    }

    #[test]
    fn mesh_decoders_take_any_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..256)) {
        mesh_decoders(&bytes);
    }

    #[test]
    fn mesh_decoders_take_mutated_messages(
        tp in target_path(),
        w in cir_window(),
        imu in mesh_imu(),
        flips in proptest::collection::vec((any::<proptest::sample::Index>(), any::<u8>()), 1..4),
    ) {
        for mut bytes in [
            mesh::encode(&tp).unwrap(),
            mesh::encode(&w).unwrap(),
            mesh::encode(&imu).unwrap(),
        ] {
            for (at, x) in &flips {
                let at = at.index(bytes.len());
                bytes[at] ^= x;
            }
            mesh_decoders(&bytes);
        }
    }

    #[test]
    fn key_parser_takes_any_text(s in "\\PC{0,80}", tail in "(cirrus/[a-z*$?#+/]{0,6}/)?(node|map|track|tag|presence|state)?/?[0-9a-z/]{0,12}") {
        let _ = s.parse::<Key>();
        let _ = tail.parse::<Key>();
    }

    #[test]
    fn capture_reader_takes_any_text(lines in proptest::collection::vec("\\PC{0,60}", 0..6)) {
        let header = r#"{"type":"header","format":"uwb-capture","version":1,"site":"s","radio":"dw1000","sample_period_ns":1.0,"preamble_symbols":64,"devices":[{"id":1},{"id":2}]}"#;
        let text = format!("{header}\n{}", lines.join("\n"));
        let _ = capture::read_str(&text, OnBadLine::Skip);
        let _ = capture::read_str(&lines.join("\n"), OnBadLine::Stop);
    }
}
