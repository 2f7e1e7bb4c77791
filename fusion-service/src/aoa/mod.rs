//! Angle of arrival from a single antenna (thesis P3/P4): the network's input features, its
//! output distribution over 256 bins, and the estimates and calibration measures made from it.

pub mod agreement;
pub mod data;
pub mod dist;
pub mod eval;
pub mod features;
pub mod fused;
pub mod learn;
pub mod model;
pub mod train;
