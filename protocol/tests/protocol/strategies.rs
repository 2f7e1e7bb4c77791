//! proptest strategies for every wire type.

use cirrus_protocol::link::{
    CirDiagnostics, CirReport, Complex16, DsTwr, FirmwareRange, FpIndex, ImuSample, LinkMessage,
    Odometry, TwrReport,
};
use cirrus_protocol::mesh::{self, CirWindow, Range, TargetPath, TpQuality};
use cirrus_protocol::{DeviceId, DeviceTime, WRAP_TICKS};
use proptest::prelude::*;

pub(crate) fn device() -> impl Strategy<Value = DeviceId> {
    any::<u16>().prop_map(DeviceId)
}

/// Two different devices: the two ends of a channel.
pub(crate) fn channel() -> impl Strategy<Value = (DeviceId, DeviceId)> {
    (device(), device()).prop_filter("a channel needs two devices", |(a, b)| a != b)
}

pub(crate) fn time() -> impl Strategy<Value = DeviceTime> {
    (0..WRAP_TICKS).prop_map(|t| DeviceTime::new(t).unwrap())
}

/// Finite floats across many magnitudes, including zero, negatives and subnormals.
pub(crate) fn f32_finite() -> impl Strategy<Value = f32> {
    prop_oneof![
        -1e6f32..1e6f32,
        Just(0.0f32),
        Just(-0.0f32),
        Just(f32::MIN_POSITIVE / 2.0),
        Just(f32::MAX),
        Just(f32::MIN),
    ]
}

pub(crate) fn f64_finite() -> impl Strategy<Value = f64> {
    prop_oneof![
        -1e12f64..1e12f64,
        Just(0.0f64),
        Just(f64::MAX),
        Just(-f64::MIN_POSITIVE)
    ]
}

pub(crate) fn sample() -> impl Strategy<Value = Complex16> {
    (any::<i16>(), any::<i16>()).prop_map(|(re, im)| Complex16::new(re, im))
}

pub(crate) fn cir_report() -> impl Strategy<Value = CirReport> {
    let diag = (
        any::<u16>(),
        any::<u16>(),
        any::<u16>(),
        any::<u16>(),
        any::<u16>(),
    )
        .prop_map(
            |(fp_ampl1, fp_ampl2, fp_ampl3, std_noise, cir_pwr)| CirDiagnostics {
                fp_ampl1,
                fp_ampl2,
                fp_ampl3,
                std_noise,
                cir_pwr,
            },
        );
    (
        channel(),
        any::<u8>(),
        time(),
        any::<u16>(),
        any::<u16>(),
        any::<u16>(),
        proptest::collection::vec(sample(), 0..=64),
        proptest::option::of(diag),
    )
        .prop_map(
            |((rx, tx), seq, rx_time, fp, rxpacc, first_index, samples, diagnostics)| CirReport {
                rx,
                tx,
                seq,
                rx_time,
                fp_index: FpIndex::from_raw(fp),
                rxpacc,
                first_index,
                samples: heapless::Vec::from_slice(&samples).unwrap(),
                diagnostics,
            },
        )
}

pub(crate) fn twr_report() -> impl Strategy<Value = TwrReport> {
    let ds = (
        channel(),
        any::<u8>(),
        [time(), time(), time(), time(), time(), time()],
    )
        .prop_map(|((initiator, responder), seq, t)| {
            TwrReport::DsTwr(DsTwr {
                initiator,
                responder,
                seq,
                poll_tx: t[0],
                poll_rx: t[1],
                resp_tx: t[2],
                resp_rx: t[3],
                final_tx: t[4],
                final_rx: t[5],
            })
        });
    let fw = (channel(), any::<u8>(), f32_finite()).prop_map(
        |((initiator, responder), seq, range_m)| {
            TwrReport::Range(FirmwareRange {
                initiator,
                responder,
                seq,
                range_m,
            })
        },
    );
    prop_oneof![ds, fw]
}

pub(crate) fn link_message() -> impl Strategy<Value = LinkMessage> {
    prop_oneof![
        cir_report().prop_map(LinkMessage::Cir),
        twr_report().prop_map(LinkMessage::Twr),
        (device(), f32_finite(), f32_finite(), any::<u32>()).prop_map(
            |(device, dp_m, dtheta_rad, interval_us)| {
                LinkMessage::Odometry(Odometry {
                    device,
                    dp_m,
                    dtheta_rad,
                    interval_us,
                })
            }
        ),
        (
            device(),
            [f32_finite(), f32_finite(), f32_finite()],
            [f32_finite(), f32_finite(), f32_finite()]
        )
            .prop_map(|(device, acc, gyr)| LinkMessage::Imu(ImuSample {
                device,
                acc,
                gyr
            })),
    ]
}

pub(crate) fn target_path() -> impl Strategy<Value = TargetPath> {
    (
        f64_finite(),
        channel(),
        f32_finite(),
        any::<u8>(),
        f32_finite(),
    )
        .prop_map(|(t, (rx, tx), delay_ns, segments, peak)| TargetPath {
            t,
            rx,
            tx,
            delay_ns,
            quality: TpQuality { segments, peak },
        })
}

pub(crate) fn range() -> impl Strategy<Value = Range> {
    (f64_finite(), channel(), f32_finite(), 0.0f32..10.0).prop_map(|(t, (a, b), range_m, std_m)| {
        Range {
            t,
            a,
            b,
            range_m,
            std_m,
        }
    })
}

pub(crate) fn cir_window() -> impl Strategy<Value = CirWindow> {
    (
        f64_finite(),
        channel(),
        0.0f32..1.0,
        proptest::array::uniform11(sample()),
    )
        .prop_map(|(t, (rx, tx), fp_offset, samples)| CirWindow {
            t,
            rx,
            tx,
            fp_offset,
            samples,
        })
}

pub(crate) fn mesh_odometry() -> impl Strategy<Value = mesh::Odometry> {
    (
        f64_finite(),
        device(),
        f32_finite(),
        f32_finite(),
        0.0f32..1.0,
    )
        .prop_map(|(t, device, dp_m, dtheta_rad, dt_s)| mesh::Odometry {
            t,
            device,
            dp_m,
            dtheta_rad,
            dt_s,
        })
}

pub(crate) fn mesh_imu() -> impl Strategy<Value = mesh::Imu> {
    (
        f64_finite(),
        device(),
        [f32_finite(), f32_finite(), f32_finite()],
        [f32_finite(), f32_finite(), f32_finite()],
    )
        .prop_map(|(t, device, acc, gyr)| mesh::Imu {
            t,
            device,
            acc,
            gyr,
        })
}
