//! Tests of the wire contracts of `cirrus-protocol`, one module per area.

mod arbitrary_input;
mod framing;
mod golden;
mod malformed;
mod roundtrip;
mod strategies;

/// Parse "01 ab ..." into bytes.
fn hex(s: &str) -> Vec<u8> {
    s.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).unwrap())
        .collect()
}
