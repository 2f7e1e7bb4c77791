//! End-to-end tests of the Cirrus workspace, one module per area. Test data lives in
//! `tests/data/`, each set with its source and licence.

mod bad_config;
mod default_tracking;
mod deploy_units;
mod filter_agreement;
mod filter_behaviour;
mod real_captures;
mod self_localization;
mod sim_pipeline;
mod thesis_tracking;

use std::path::PathBuf;

/// Path of a file under `tests/data/`.
fn data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("data")
        .join(rel)
}
