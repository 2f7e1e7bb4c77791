//! The edge node: the process beside each UWB radio. This library holds its pure core — the CIR
//! target-path filter of thesis P5 §4 and the filter bank of one receiver — so that the daemon,
//! replay, the offline evaluator and the tests all run the same code.

pub mod bank;
pub mod cir_filter;
pub mod config;
pub mod daemon;
pub mod node;
pub mod sim;
