//! The frame decoder under the conditions of a real serial line: bytes in pieces of any size,
//! noise between frames, flipped bits, frames too long, a port opened mid-frame.

use cirrus_protocol::frame::{self, FrameDecoder, FrameError, MAX_ENCODED};
use cirrus_protocol::link::LinkMessage;
use proptest::prelude::*;

use super::hex;
use super::strategies::link_message;

fn frames(msgs: &[LinkMessage]) -> Vec<Vec<u8>> {
    msgs.iter().map(|m| frame::to_frame(m).unwrap()).collect()
}

fn decode_all(decoder: &mut FrameDecoder, bytes: &[u8]) -> (Vec<LinkMessage>, Vec<FrameError>) {
    let (mut ok, mut err) = (Vec::new(), Vec::new());
    for r in decoder.feed(bytes) {
        match r {
            Ok(m) => ok.push(m),
            Err(e) => err.push(e),
        }
    }
    (ok, err)
}

proptest! {
    /// A UART delivers bytes one at a time or in bursts; the split must not matter.
    #[test]
    fn any_chunking_gives_the_same_messages(
        msgs in proptest::collection::vec(link_message(), 1..6),
        cuts in proptest::collection::vec(1usize..40, 1..200),
    ) {
        let stream: Vec<u8> = frames(&msgs).concat();
        let mut decoder = FrameDecoder::new();
        let mut out = Vec::new();
        let mut at = 0;
        for cut in cuts.iter().cycle() {
            if at >= stream.len() {
                break;
            }
            let end = (at + cut).min(stream.len());
            out.extend(decoder.feed(&stream[at..end]).map(Result::unwrap));
            at = end;
        }
        prop_assert_eq!(out, msgs);
    }

    /// Noise between frames costs nothing but an error count: every frame is still decoded.
    #[test]
    fn garbage_between_frames_loses_no_frame(
        msgs in proptest::collection::vec(link_message(), 1..6),
        garbage in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..600), 6),
    ) {
        let mut stream = Vec::new();
        for (f, g) in frames(&msgs).iter().zip(&garbage) {
            stream.extend(g);
            stream.extend(f);
        }
        let mut decoder = FrameDecoder::new();
        let (ok, _) = decode_all(&mut decoder, &stream);
        prop_assert_eq!(ok, msgs);
    }

    /// A flipped bit costs exactly the frame it hits (its delimiters included) and never yields
    /// a wrong message.
    #[test]
    fn bit_flips_cost_only_the_frame_they_hit(
        msgs in proptest::collection::vec(link_message(), 2..6),
        flips in proptest::collection::vec((any::<proptest::sample::Index>(), 0u8..8), 1..3),
    ) {
        let fs = frames(&msgs);
        let mut owner = Vec::new();
        let mut stream = Vec::new();
        for (i, f) in fs.iter().enumerate() {
            owner.extend(std::iter::repeat_n(i, f.len()));
            stream.extend(f);
        }
        let original = stream.clone();
        for (at, bit) in &flips {
            let at = at.index(stream.len());
            stream[at] ^= 1 << bit;
        }
        // A frame is hit when any of its bytes ended up changed (two flips of one bit cancel).
        let mut hit = vec![false; msgs.len()];
        for (i, (a, b)) in original.iter().zip(&stream).enumerate() {
            if a != b {
                hit[owner[i]] = true;
            }
        }
        let mut decoder = FrameDecoder::new();
        let (ok, _) = decode_all(&mut decoder, &stream);
        let intact: Vec<_> = msgs.iter().zip(&hit).filter(|(_, h)| !**h).map(|(m, _)| m.clone()).collect();
        prop_assert_eq!(ok, intact);
    }
}

#[test]
fn one_byte_at_a_time() {
    let msg = LinkMessage::Odometry(cirrus_protocol::link::Odometry {
        device: cirrus_protocol::DeviceId(4),
        dp_m: 0.01,
        dtheta_rad: 0.002,
        interval_us: 15_000,
    });
    let bytes = frame::to_frame(&msg).unwrap();
    let mut decoder = FrameDecoder::new();
    let mut out = Vec::new();
    for (i, b) in bytes.iter().enumerate() {
        let r = decoder.push_byte(*b);
        // Nothing comes out before the closing delimiter.
        assert_eq!(r.is_some(), i == bytes.len() - 1, "byte {i}");
        out.extend(r);
    }
    assert_eq!(out, vec![Ok(msg)]);
    assert_eq!(decoder.stats().frames, 1);
    assert_eq!(
        decoder.stats().empty,
        1,
        "the leading delimiter closes an empty frame"
    );
}

#[test]
fn oversize_frame_is_reported_once_and_the_next_frame_decodes() {
    let msg = LinkMessage::Imu(cirrus_protocol::link::ImuSample {
        device: cirrus_protocol::DeviceId(1),
        acc: [0.0, 0.0, 9.81],
        gyr: [0.0; 3],
    });
    let mut stream = vec![0x55; 3 * MAX_ENCODED];
    stream.extend(frame::to_frame(&msg).unwrap());
    let mut decoder = FrameDecoder::new();
    let (ok, err) = decode_all(&mut decoder, &stream);
    assert_eq!(err, vec![FrameError::Oversize]);
    assert_eq!(ok, vec![msg]);
    assert_eq!(decoder.stats().oversize, 1);
}

#[test]
fn a_frame_of_exactly_the_maximum_length_is_not_oversize() {
    // MAX_ENCODED non-zero bytes then a delimiter: too long for nothing, so it must fail on its
    // content (COBS or CRC), not be called oversize.
    let mut stream = vec![0xFF; MAX_ENCODED];
    stream.push(0);
    let mut decoder = FrameDecoder::new();
    let (_, err) = decode_all(&mut decoder, &stream);
    assert_eq!(err.len(), 1);
    assert_ne!(err[0], FrameError::Oversize);
}

#[test]
fn port_opened_mid_frame() {
    let msgs: Vec<LinkMessage> = (0..3)
        .map(|i| {
            LinkMessage::Odometry(cirrus_protocol::link::Odometry {
                device: cirrus_protocol::DeviceId(i),
                dp_m: 0.5,
                dtheta_rad: 0.0,
                interval_us: 1,
            })
        })
        .collect();
    let stream = frames(&msgs).concat();
    // Start reading in the middle of the first frame.
    let first_len = frame::to_frame(&msgs[0]).unwrap().len();
    let mut decoder = FrameDecoder::new();
    let (ok, err) = decode_all(&mut decoder, &stream[first_len / 2..]);
    assert_eq!(ok, msgs[1..].to_vec());
    assert_eq!(
        err.len(),
        1,
        "the partial first frame is one counted error: {err:?}"
    );
    assert_eq!(decoder.stats().errors(), 1);
}

#[test]
fn stats_count_every_outcome() {
    let msg = LinkMessage::Odometry(cirrus_protocol::link::Odometry {
        device: cirrus_protocol::DeviceId(4),
        dp_m: 0.0,
        dtheta_rad: 0.0,
        interval_us: 0,
    });
    let good = frame::to_frame(&msg).unwrap();
    let bad_crc = cobs_frame(&[1, 3, 4, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0xde, 0xad, 0xbe, 0xef]);
    let mut stream = Vec::new();
    stream.extend(&good);
    stream.extend(&bad_crc);
    stream.extend([0x02, 0x01, 0x00]); // COBS of [01]: too short for version, tag, CRC
    stream.extend(&good);
    let mut decoder = FrameDecoder::new();
    let (ok, err) = decode_all(&mut decoder, &stream);
    assert_eq!(ok.len(), 2);
    assert_eq!(err.len(), 2);
    let s = decoder.stats();
    assert_eq!((s.frames, s.crc, s.too_short), (2, 1, 1), "{s:?}");
    assert_eq!(s.errors(), 2);
}

/// `00 COBS(payload) 00`, built independently of the encoder under test.
fn cobs_frame(payload: &[u8]) -> Vec<u8> {
    let mut out = vec![0; payload.len() + 4];
    let n = cobs::encode(payload, &mut out[1..]);
    out.truncate(n + 1);
    out.push(0);
    out
}

#[test]
fn version_and_tag_are_checked_after_the_crc() {
    let mut decoder = FrameDecoder::new();
    for (payload, expected) in [
        // Version 2 of the link layout: a newer firmware than this decoder.
        (vec![2, 3, 9], FrameError::UnsupportedVersion(2)),
        // Tag 0x7f: a message this decoder does not know.
        (vec![1, 0x7f, 9], FrameError::UnknownTag(0x7f)),
    ] {
        let mut p = payload.clone();
        p.extend(crc32fast::hash(&payload).to_le_bytes());
        let (ok, err) = decode_all(&mut decoder, &cobs_frame(&p));
        assert!(ok.is_empty());
        assert_eq!(err, vec![expected]);
    }
}

/// COBS exactly as the C sketch of docs/serial-protocol.md writes it: a payload ending on a
/// full 254-byte run gets a final `01` code byte, which the Rust encoder omits.
fn c_sketch_cobs(payload: &[u8]) -> Vec<u8> {
    let mut out = vec![0u8];
    let mut code_at = out.len();
    out.push(0);
    let mut code = 1u8;
    for &b in payload {
        if b == 0 {
            out[code_at] = code;
            code_at = out.len();
            out.push(0);
            code = 1;
            continue;
        }
        out.push(b);
        code += 1;
        if code == 0xFF {
            out[code_at] = code;
            code_at = out.len();
            out.push(0);
            code = 1;
        }
    }
    out[code_at] = code;
    out.push(0);
    out
}

#[test]
fn frames_from_the_documented_c_encoder_decode() {
    // A 254-byte payload without zeros: version, an unknown tag (so reaching the tag check
    // proves COBS and CRC passed), filler, and a CRC chosen free of zero bytes.
    let mut decoder = FrameDecoder::new();
    let filler = (1u8..=255)
        .find(|&f| {
            let mut p = vec![1, 0x7f];
            p.extend(std::iter::repeat_n(f, 248));
            !crc32fast::hash(&p).to_le_bytes().contains(&0)
        })
        .unwrap();
    let mut p = vec![1, 0x7f];
    p.extend(std::iter::repeat_n(filler, 248));
    p.extend(crc32fast::hash(&p).to_le_bytes());
    assert_eq!(p.len(), 254);
    let c_style = c_sketch_cobs(&p);
    assert_eq!(
        c_style[c_style.len() - 2],
        0x01,
        "the C form ends with an empty run"
    );
    let (_, err) = decode_all(&mut decoder, &c_style);
    assert_eq!(err, vec![FrameError::UnknownTag(0x7f)]);
    // And the documented example, through the same C-style encoder.
    let example = hex("01 03 09 00 00 80 3e 00 00 00 bf 98 75 2b 14 a3 22");
    assert_eq!(
        c_sketch_cobs(&example),
        hex("00 04 01 03 09 01 03 80 3e 01 01 08 bf 98 75 2b 14 a3 22 00")
    );
}
