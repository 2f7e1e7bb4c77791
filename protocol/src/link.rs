//! Radio-link reports: what the host microcontroller of a DW1000-class radio sends to its edge
//! node, and the conversions of the chip's units.
//!
//! These types are carried by the serial framing of [`crate::frame`]; their postcard encoding is
//! part of that contract (see `docs/serial-protocol.md`).

use serde::{Deserialize, Serialize};

use crate::{DeviceId, DeviceTime, Invalid, SPEED_OF_LIGHT, TICK_SECONDS};

/// Most complex samples one [`CirReport`] carries.
pub const MAX_CIR_SAMPLES: usize = 64;

/// One complex accumulator sample as the chip stores it: signed 16-bit I and Q.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash, Serialize, Deserialize)]
pub struct Complex16 {
    /// In-phase part.
    pub re: i16,
    /// Quadrature part.
    pub im: i16,
}

impl Complex16 {
    /// A sample from its parts.
    pub const fn new(re: i16, im: i16) -> Self {
        Self { re, im }
    }

    /// Squared magnitude, exact.
    pub const fn norm_sqr(self) -> u32 {
        let re = self.re as i32;
        let im = self.im as i32;
        // Both squares are at most 2^30, so the sum fits in u32.
        (re * re) as u32 + (im * im) as u32
    }
}

/// The chip's first-path index (register FP_INDEX): accumulator samples in unsigned 10.6 fixed
/// point, i.e. in steps of 1/64 sample.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize,
)]
#[serde(transparent)]
pub struct FpIndex(u16);

impl FpIndex {
    /// Steps per accumulator sample.
    pub const STEPS_PER_SAMPLE: u16 = 64;

    /// The register value as read from the chip.
    pub const fn from_raw(raw: u16) -> Self {
        Self(raw)
    }

    /// The register value.
    pub const fn raw(self) -> u16 {
        self.0
    }

    /// The index in (fractional) accumulator samples: raw / 64.
    pub fn to_samples(self) -> f64 {
        f64::from(self.0) / f64::from(Self::STEPS_PER_SAMPLE)
    }

    /// The index nearest to `samples`, or `None` if it is not finite or outside
    /// [0, 1024) samples, the range of the 10.6 format.
    pub fn from_samples(samples: f64) -> Option<Self> {
        let steps = samples * f64::from(Self::STEPS_PER_SAMPLE);
        if !(steps.is_finite() && steps >= 0.0) {
            return None;
        }
        // Round half up; the cast truncates a non-negative value towards zero.
        #[allow(clippy::cast_possible_truncation)]
        let rounded = (steps + 0.5) as u64;
        u16::try_from(rounded).ok().map(Self)
    }
}

/// The chip's first-path and noise diagnostics, reported with a CIR when the firmware reads them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash, Serialize, Deserialize)]
pub struct CirDiagnostics {
    /// FP_AMPL1 (register RX_TIME): magnitude of the first of the three accumulator samples
    /// around the first path that the chip reports.
    pub fp_ampl1: u16,
    /// FP_AMPL2 (register RX_FQUAL): the second of those magnitudes.
    pub fp_ampl2: u16,
    /// FP_AMPL3 (register RX_FQUAL): the third.
    pub fp_ampl3: u16,
    /// STD_NOISE: standard deviation of the noise in the accumulator.
    pub std_noise: u16,
    /// CIR_PWR: total channel-impulse-response power.
    pub cir_pwr: u16,
}

/// One channel impulse response as received by `rx` from `tx`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CirReport {
    /// The receiving device (the one whose host sends this report).
    pub rx: DeviceId,
    /// The transmitting device.
    pub tx: DeviceId,
    /// The frame's sequence number as sent by `tx`.
    pub seq: u8,
    /// Reception timestamp, receiver's clock.
    pub rx_time: DeviceTime,
    /// First-path index, in accumulator samples from accumulator index 0.
    pub fp_index: FpIndex,
    /// RXPACC: preamble symbols accumulated.
    pub rxpacc: u16,
    /// Accumulator index of `samples[0]`.
    pub first_index: u16,
    /// Consecutive accumulator samples from `first_index`, at most [`MAX_CIR_SAMPLES`].
    pub samples: heapless::Vec<Complex16, MAX_CIR_SAMPLES>,
    /// Diagnostics, when the firmware reads them.
    pub diagnostics: Option<CirDiagnostics>,
}

/// The six timestamps of one asymmetric double-sided two-way ranging exchange.
///
/// The initiator A sends POLL, the responder B answers RESPONSE, A sends FINAL (carrying its
/// timestamps); each side stamps its own transmissions and receptions with its own clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct DsTwr {
    /// A: the device that sent POLL.
    pub initiator: DeviceId,
    /// B: the device that answered.
    pub responder: DeviceId,
    /// Sequence number of the exchange.
    pub seq: u8,
    /// POLL sent (A's clock).
    pub poll_tx: DeviceTime,
    /// POLL received (B's clock).
    pub poll_rx: DeviceTime,
    /// RESPONSE sent (B's clock).
    pub resp_tx: DeviceTime,
    /// RESPONSE received (A's clock).
    pub resp_rx: DeviceTime,
    /// FINAL sent (A's clock).
    pub final_tx: DeviceTime,
    /// FINAL received (B's clock).
    pub final_rx: DeviceTime,
}

/// Why a two-way ranging exchange yields no time of flight.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum TwrError {
    /// A round trip is not longer than the other side's reply time, so the timestamps cannot
    /// belong to one exchange (or more than one wrap period passed).
    #[error("inconsistent timestamps: round trip {round_trip} ticks is not longer than reply {reply} ticks")]
    Inconsistent {
        /// The offending round-trip interval.
        round_trip: u64,
        /// The reply interval it should exceed.
        reply: u64,
    },
}

impl DsTwr {
    /// Time of flight in ticks by the asymmetric DS-TWR formula
    /// ToF = (Ra·Rb − Da·Db) / (Ra + Rb + Da + Db), where Ra = resp_rx − poll_tx and
    /// Da = final_tx − resp_rx are intervals on A's clock, Rb = final_rx − resp_tx and
    /// Db = resp_tx − poll_rx on B's. Each interval is taken modulo 2⁴⁰, so a counter that
    /// wraps once between two timestamps does not matter. The products are computed in exact
    /// integer arithmetic; the formula cancels first-order clock drift between A and B.
    pub fn time_of_flight_ticks(&self) -> Result<f64, TwrError> {
        let ra = self.resp_rx.ticks_since(self.poll_tx);
        let da = self.final_tx.ticks_since(self.resp_rx);
        let rb = self.final_rx.ticks_since(self.resp_tx);
        let db = self.resp_tx.ticks_since(self.poll_rx);
        if ra <= db {
            return Err(TwrError::Inconsistent {
                round_trip: ra,
                reply: db,
            });
        }
        if rb <= da {
            return Err(TwrError::Inconsistent {
                round_trip: rb,
                reply: da,
            });
        }
        // Each interval is below 2^40: products fit in 2^80, the sum in 2^42.
        let num = i128::from(ra) * i128::from(rb) - i128::from(da) * i128::from(db);
        let den = i128::from(ra) + i128::from(rb) + i128::from(da) + i128::from(db);
        // Quotient and remainder separately, so the result keeps full precision even when the
        // products exceed f64's 53-bit mantissa.
        let (q, r) = (num / den, num % den);
        Ok(q as f64 + r as f64 / den as f64)
    }

    /// Time of flight in seconds.
    pub fn time_of_flight_seconds(&self) -> Result<f64, TwrError> {
        Ok(self.time_of_flight_ticks()? * TICK_SECONDS)
    }

    /// Distance in metres (time of flight · c). Not corrected for antenna delays: those are
    /// calibrated per device and subtracted from the timestamps by the firmware.
    pub fn range_m(&self) -> Result<f64, TwrError> {
        Ok(self.time_of_flight_seconds()? * SPEED_OF_LIGHT)
    }
}

/// A range the radio firmware computed itself.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FirmwareRange {
    /// The device that initiated the exchange.
    pub initiator: DeviceId,
    /// The device that responded.
    pub responder: DeviceId,
    /// Sequence number of the exchange.
    pub seq: u8,
    /// Distance, metres.
    pub range_m: f32,
}

/// The outcome of one two-way ranging exchange as reported by a radio.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum TwrReport {
    /// The raw timestamps; the edge node computes the time of flight.
    DsTwr(DsTwr),
    /// A range computed by the firmware.
    Range(FirmwareRange),
}

/// Wheel odometry of a tag's platform (e.g. a robot vacuum) over one interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Odometry {
    /// The tag.
    pub device: DeviceId,
    /// Distance travelled, metres (negative when reversing).
    pub dp_m: f32,
    /// Heading change, radians, counter-clockwise positive.
    pub dtheta_rad: f32,
    /// Length of the interval, microseconds.
    pub interval_us: u32,
}

/// One inertial sample of a tag.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ImuSample {
    /// The tag.
    pub device: DeviceId,
    /// Specific force, m/s², sensor frame.
    pub acc: [f32; 3],
    /// Angular rate, rad/s, sensor frame.
    pub gyr: [f32; 3],
}

/// Any message on the radio link. The frame's tag byte says which.
///
/// The CIR variant is much larger than the others; it is not boxed because firmware builds this
/// type without an allocator and handles one message at a time.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)]
pub enum LinkMessage {
    /// A channel impulse response.
    Cir(CirReport),
    /// A two-way ranging outcome.
    Twr(TwrReport),
    /// Wheel odometry.
    Odometry(Odometry),
    /// An IMU sample.
    Imu(ImuSample),
}

impl LinkMessage {
    /// Check the invariants the type system does not: finite numbers, a receiver that is not
    /// its own transmitter.
    pub fn validate(&self) -> Result<(), Invalid> {
        match self {
            LinkMessage::Cir(c) => {
                if c.rx == c.tx {
                    return Err(Invalid::new("tx", "a radio cannot receive its own frame"));
                }
                Ok(())
            }
            LinkMessage::Twr(TwrReport::DsTwr(t)) => {
                if t.initiator == t.responder {
                    return Err(Invalid::new("responder", "a radio cannot range to itself"));
                }
                Ok(())
            }
            LinkMessage::Twr(TwrReport::Range(r)) => {
                if r.initiator == r.responder {
                    return Err(Invalid::new("responder", "a radio cannot range to itself"));
                }
                Invalid::finite("range_m", r.range_m)
            }
            LinkMessage::Odometry(o) => {
                Invalid::finite("dp_m", o.dp_m)?;
                Invalid::finite("dtheta_rad", o.dtheta_rad)
            }
            LinkMessage::Imu(i) => {
                i.acc.iter().try_for_each(|&v| Invalid::finite("acc", v))?;
                i.gyr.iter().try_for_each(|&v| Invalid::finite("gyr", v))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(ticks: u64) -> DeviceTime {
        DeviceTime::new(ticks).unwrap()
    }

    #[test]
    fn fp_index_is_10_6_fixed_point() {
        // 749.625 samples = 749·64 + 40 = 47 976.
        let fp = FpIndex::from_samples(749.625).unwrap();
        assert_eq!(fp.raw(), 47_976);
        assert_eq!(FpIndex::from_raw(47_976).to_samples(), 749.625);
        // The largest value: 0xFFFF / 64 = 1023.984375.
        assert_eq!(FpIndex::from_raw(u16::MAX).to_samples(), 1_023.984_375);
        assert_eq!(FpIndex::from_samples(1024.0), None);
        assert_eq!(FpIndex::from_samples(-0.1), None);
        // Rounding to the nearest 1/64: 10.01 · 64 = 640.64 → 641.
        assert_eq!(FpIndex::from_samples(10.01).unwrap().raw(), 641);
    }

    #[test]
    fn ds_twr_symmetric_exchange() {
        // ToF 1000 ticks, both replies 100 000 ticks, clocks aligned:
        // Ra = Rb = 102 000, Da = Db = 100 000,
        // ToF = (102000² − 100000²)/(2·102000 + 2·100000) = 404 000 000 / 404 000 = 1000.
        let x = DsTwr {
            initiator: DeviceId(1),
            responder: DeviceId(2),
            seq: 0,
            poll_tx: t(0),
            poll_rx: t(1_000),
            resp_tx: t(101_000),
            resp_rx: t(102_000),
            final_tx: t(202_000),
            final_rx: t(203_000),
        };
        assert_eq!(x.time_of_flight_ticks(), Ok(1000.0));
        // 1000 ticks · 15.65 ps · c = 4.6918... m.
        let expected = 1000.0 * TICK_SECONDS * SPEED_OF_LIGHT;
        assert!((x.range_m().unwrap() - expected).abs() < 1e-12);
        assert!((expected - 4.691_8).abs() < 1e-3);
    }

    #[test]
    fn ds_twr_asymmetric_with_offset_clocks_and_wrap() {
        // B's clock is offset by 2^40 − 30 000 ticks, so it wraps between POLL and RESPONSE.
        // Replies: Db = 50 000, Da = 300 000; ToF = 640 ticks.
        // A: poll_tx 10 000, resp_rx 10 000 + 640 + 50 000 + 640 = 61 280, final_tx 361 280.
        // B (offset o): poll_rx o + 10 640, resp_tx o + 60 640, final_rx o + 361 920.
        // Ra = 51 280, Rb = 301 280, Da = 300 000, Db = 50 000:
        // (51280·301280 − 300000·50000)/(702 560) = (15 449 638 400 − 15 000 000 000)/702 560
        //  = 449 638 400 / 702 560 = 640.
        let o = crate::WRAP_TICKS - 30_000;
        let b = |ticks: u64| DeviceTime::wrapping(o + ticks);
        let x = DsTwr {
            initiator: DeviceId(1),
            responder: DeviceId(2),
            seq: 7,
            poll_tx: t(10_000),
            poll_rx: b(10_640),
            resp_tx: b(60_640),
            resp_rx: t(61_280),
            final_tx: t(361_280),
            final_rx: b(361_920),
        };
        assert!(
            x.poll_rx.ticks() > x.resp_tx.ticks(),
            "the test must cross a wrap"
        );
        assert_eq!(x.time_of_flight_ticks(), Ok(640.0));
    }

    #[test]
    fn ds_twr_cancels_clock_drift() {
        // B's clock runs 20 ppm fast. True ToF 700 ticks, true replies 80 000 (B) and
        // 90 000 (A) ticks. B measures its intervals scaled by k = 1 + 20e-6. The asymmetric
        // formula's error is ToF·(k − 1)/2-ish: far below one tick here.
        let k = 1.0 + 20e-6;
        let tof = 700.0;
        let (rep_b, rep_a) = (80_000.0, 90_000.0);
        let ra = 2.0 * tof + rep_b;
        let da = rep_a;
        let rb = (2.0 * tof + rep_a) * k;
        let db = rep_b * k;
        let sb = 1_000.0; // B's clock reading when POLL arrives
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let r = |x: f64| DeviceTime::new(x.round() as u64).unwrap();
        let x = DsTwr {
            initiator: DeviceId(3),
            responder: DeviceId(4),
            seq: 1,
            poll_tx: t(0),
            poll_rx: r(sb),
            resp_tx: r(sb + db),
            resp_rx: r(ra),
            final_tx: r(ra + da),
            final_rx: r(sb + db + rb),
        };
        let got = x.time_of_flight_ticks().unwrap();
        assert!((got - tof).abs() < 1.0, "{got}");
    }

    #[test]
    fn ds_twr_rejects_timestamps_of_different_exchanges() {
        let x = DsTwr {
            initiator: DeviceId(1),
            responder: DeviceId(2),
            seq: 0,
            poll_tx: t(0),
            poll_rx: t(0),
            resp_tx: t(500_000), // B replied after 500 000 ticks ...
            resp_rx: t(1_000),   // ... but A saw the answer after 1000.
            final_tx: t(2_000),
            final_rx: t(502_000),
        };
        assert!(matches!(
            x.time_of_flight_ticks(),
            Err(TwrError::Inconsistent { .. })
        ));
    }

    #[test]
    fn norm_sqr_does_not_overflow_at_extremes() {
        let z = Complex16::new(i16::MIN, i16::MIN);
        assert_eq!(z.norm_sqr(), 2 * (1u32 << 30));
    }
}
