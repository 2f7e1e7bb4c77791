//! The fusion service's pure core. Today: `map`, self-localization of the radios from their
//! pairwise ranges. Person tracking, presence, state queries and the zenoh service are not
//! built yet.

pub mod map;
