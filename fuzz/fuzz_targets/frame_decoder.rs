//! Arbitrary bytes into the serial frame decoder: no panic, and every yielded item counted.
#![no_main]

use cirrus_protocol::frame::{self, FrameDecoder};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut decoder = FrameDecoder::new();
    let mut yielded = 0u64;
    // Feed in two pieces so that frames straddling calls are exercised too.
    let (a, b) = data.split_at(data.len() / 2);
    yielded += decoder.feed(a).count() as u64;
    yielded += decoder.feed(b).count() as u64;
    let s = decoder.stats();
    assert_eq!(yielded, s.frames + s.errors());
    // Whatever decoded must encode again and decode to the same message.
    let _ = frame::decode_payload(data).map(|m| {
        let again = frame::to_frame(&m).expect("a decoded message must re-encode");
        let back: Vec<_> = FrameDecoder::new().feed(&again).collect();
        assert_eq!(back, vec![Ok(m)]);
    });
});
