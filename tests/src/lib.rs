//! End-to-end tests of the Cirrus workspace live in `tests/`; this library holds what they share.
