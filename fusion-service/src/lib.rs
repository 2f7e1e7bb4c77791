//! The fusion service's pure core: `map`, self-localization of the radios from their pairwise
//! ranges; `thesis_tracker`, the person tracker of thesis P5 §5.2; `tracker`, the default
//! multi-person tracker; `trail`, each track smoothed with the next half second of reports;
//! `presence`, zones with hold time and counts; and `core`, which ties
//! them into one state machine per site for the zenoh service and the offline evaluator;
//! `daemon`, the zenoh shell around the core (`fusion-service run`); `aoa`, angle of arrival
//! from one antenna (thesis P3/P4), and `tag_tracker`, the tag particle filter that fuses it
//! with ranges and odometry; `persist`, the map file that survives a restart.

pub mod aoa;
pub mod config;
pub mod core;
pub mod daemon;
pub mod demo;
pub mod eval;
pub mod imu_level;
pub mod imu_tag_filter;
pub mod map;
pub mod mqtt;
pub mod persist;
pub mod presence;
pub mod range_model;
pub mod tag_tracker;
pub mod tags;
pub mod thesis_tracker;
pub mod tracker;
pub mod trail;
pub mod web;
pub mod wire;
