//! What the end-to-end tests (`tests/e2e/`) and the accuracy benchmarks (`benches/`) share:
//! a synthetic DW1000 channel and an independent reference implementation of the thesis' CIR
//! filter. Nothing in the product depends on this crate.

pub mod pipeline;
pub mod reference_filter;
pub mod synthetic;
pub mod tracking;
