//! Arbitrary text into the capture reader and the key parser.
#![no_main]

use cirrus_protocol::capture::{self, OnBadLine};
use cirrus_protocol::keyspace::Key;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let _ = capture::read_str(text, OnBadLine::Skip);
    if let Ok(key) = text.parse::<Key>() {
        assert_eq!(key.to_string(), text, "keys are canonical");
    }
});
