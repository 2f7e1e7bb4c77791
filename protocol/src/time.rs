//! DW1000 system time: a 40-bit counter of 1/(128·499.2 MHz) ticks that wraps every ≈ 17.2 s.

use core::fmt;

/// Ticks of the DW1000 system clock per second: 128 · 499.2 MHz.
pub const TICKS_PER_SECOND: f64 = 128.0 * 499.2e6;

/// Duration of one tick, in seconds (≈ 15.65 ps).
pub const TICK_SECONDS: f64 = 1.0 / TICKS_PER_SECOND;

/// Number of distinct counter values: the counter wraps to 0 after `WRAP_TICKS − 1`.
pub const WRAP_TICKS: u64 = 1 << 40;

const MASK: u64 = WRAP_TICKS - 1;

/// A 40-bit DW1000 timestamp, in ticks of [`TICK_SECONDS`].
///
/// The value is always below 2⁴⁰: construction and decoding reject anything larger, because a
/// larger value means the sender got its register layout wrong, and silently masking it would
/// hide that.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Default,
    serde::Serialize,
    serde::Deserialize,
)]
#[serde(try_from = "u64", into = "u64")]
pub struct DeviceTime(u64);

/// A timestamp that does not fit in 40 bits.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("device timestamp {0} does not fit in 40 bits")]
pub struct TimestampOverflow(pub u64);

impl DeviceTime {
    /// The timestamp `ticks`, or an error if it does not fit in 40 bits.
    pub const fn new(ticks: u64) -> Result<Self, TimestampOverflow> {
        if ticks > MASK {
            Err(TimestampOverflow(ticks))
        } else {
            Ok(Self(ticks))
        }
    }

    /// The timestamp `ticks mod 2⁴⁰`, for counters read as wider integers.
    pub const fn wrapping(ticks: u64) -> Self {
        Self(ticks & MASK)
    }

    /// The counter value in ticks.
    pub const fn ticks(self) -> u64 {
        self.0
    }

    /// Ticks elapsed from `earlier` to `self`, assuming less than one wrap period
    /// (≈ 17.2 s) passed between them: the counter may have wrapped once.
    pub const fn ticks_since(self, earlier: DeviceTime) -> u64 {
        self.0.wrapping_sub(earlier.0) & MASK
    }

    /// Seconds elapsed from `earlier` to `self`, with the same wrap assumption as
    /// [`ticks_since`](Self::ticks_since).
    pub fn seconds_since(self, earlier: DeviceTime) -> f64 {
        ticks_to_seconds(self.ticks_since(earlier))
    }

    /// The counter value as seconds since the counter last read zero.
    pub fn as_seconds(self) -> f64 {
        ticks_to_seconds(self.0)
    }

    /// The counter value reached `seconds` after zero, rounded to the nearest tick and wrapped
    /// to 40 bits. Returns `None` for negative or non-finite input.
    pub fn from_seconds(seconds: f64) -> Option<Self> {
        if !seconds.is_finite() || seconds < 0.0 {
            return None;
        }
        let ticks = seconds * TICKS_PER_SECOND;
        // Whole wrap periods do not change a wrapped value: reduce before converting so that
        // the integer conversion below cannot saturate.
        let rem = ticks % WRAP_TICKS as f64;
        // Round half up; `as` truncates towards zero and `rem` is non-negative.
        #[allow(clippy::cast_possible_truncation)]
        let rounded = (rem + 0.5) as u64;
        Some(Self::wrapping(rounded))
    }

    /// Add `ticks`, wrapping at 2⁴⁰.
    pub const fn wrapping_add(self, ticks: u64) -> Self {
        Self::wrapping(self.0.wrapping_add(ticks))
    }
}

fn ticks_to_seconds(ticks: u64) -> f64 {
    // Exact below 2⁵³ ticks, which a 40-bit count always is.
    ticks as f64 * TICK_SECONDS
}

impl TryFrom<u64> for DeviceTime {
    type Error = TimestampOverflow;
    fn try_from(value: u64) -> Result<Self, Self::Error> {
        Self::new(value)
    }
}

impl From<DeviceTime> for u64 {
    fn from(value: DeviceTime) -> Self {
        value.0
    }
}

impl fmt::Display for DeviceTime {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} ticks", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_is_about_15_65_picoseconds() {
        // 1 / (128 · 499.2e6) = 1 / 63.8976e9 = 15.6500...e-12 s.
        assert!((TICK_SECONDS - 15.650_040_064e-12).abs() < 1e-20);
    }

    #[test]
    fn wrap_period_is_about_17_2_seconds() {
        // 2^40 / 63.8976e9 = 17.2074... s.
        let period = WRAP_TICKS as f64 * TICK_SECONDS;
        assert!((period - 17.207_401_025).abs() < 1e-6, "{period}");
    }

    #[test]
    fn rejects_values_above_40_bits() {
        assert!(DeviceTime::new(MASK).is_ok());
        assert_eq!(DeviceTime::new(MASK + 1), Err(TimestampOverflow(MASK + 1)));
    }

    #[test]
    fn interval_across_wrap() {
        // 100 ticks before the wrap to 50 ticks after it: 150 ticks elapsed.
        let before = DeviceTime::new(WRAP_TICKS - 100).unwrap();
        let after = DeviceTime::new(50).unwrap();
        assert_eq!(after.ticks_since(before), 150);
        assert_eq!(before.wrapping_add(150), after);
    }

    #[test]
    fn seconds_round_trip() {
        // One millisecond is 63 897 600 ticks exactly.
        let t = DeviceTime::from_seconds(1e-3).unwrap();
        assert_eq!(t.ticks(), 63_897_600);
        assert!((t.as_seconds() - 1e-3).abs() < 1e-15);
        // 20 s is past one wrap: 20 · 63.8976e9 − 2^40 = 1_277_952_000_000 − 1_099_511_627_776.
        let t = DeviceTime::from_seconds(20.0).unwrap();
        assert_eq!(t.ticks(), 1_277_952_000_000 - WRAP_TICKS);
        assert_eq!(DeviceTime::from_seconds(-1.0), None);
        assert_eq!(DeviceTime::from_seconds(f64::NAN), None);
        assert_eq!(DeviceTime::from_seconds(f64::INFINITY), None);
    }
}
