//! The fusion service's pure core. Today: `map`, self-localization of the radios from their
//! pairwise ranges, and `thesis_tracker`, the person tracker of thesis P5 §5.2. The default
//! multi-person tracker, state queries and the zenoh service are not built yet; `presence` (zones
//! with hold time and counts) is ready for the tracker to feed.

pub mod map;
pub mod presence;
pub mod thesis_tracker;
