//! The pure core of the edge-node daemon: what the radio reported in, what to publish out.
//!
//! Radio sources hand over radio-link messages stamped with a time ([`NodeCore::update_link`],
//! serial) or capture records ([`NodeCore::update_record`], replay and sim); both become
//! [`Input`]s for [`NodeCore::update`], which runs the CIR filter banks, publishes ranges (DS-TWR
//! timestamps are turned into a time of flight on the way in), cuts angle-of-arrival windows for
//! tags, passes on tags' odometry and IMU samples, and returns [`Publication`]s — a key of the keyspace and its encoded payload. The daemon only moves those to zenoh. No I/O, no clock: the same core runs on a live
//! radio, in replay and in tests.

use std::collections::{BTreeMap, BTreeSet};

use cirrus_protocol::capture::{self, Record};
use cirrus_protocol::keyspace::Key;
use cirrus_protocol::link::{Complex16, FpIndex, LinkMessage, TwrReport};
use cirrus_protocol::mesh::{
    self, CirWindow, RadioInfo, RejectionCounts, TpQuality, CIR_WINDOW_FP, CIR_WINDOW_LEN,
};
use cirrus_protocol::{DeviceId, Name};

use crate::bank::Receivers;
use crate::cir_filter::{Cir, Detection, Outcome, Params, ParamsError, Radio, Stats};

/// What a radio source delivers.
#[derive(Debug, Clone, Copy)]
pub enum Input<'a> {
    /// A CIR received by `rx` from `tx` at `t` (seconds, site clock).
    Cir {
        /// Reception time.
        t: f64,
        /// Receiving device.
        rx: DeviceId,
        /// Transmitting device.
        tx: DeviceId,
        /// The CIR.
        cir: Cir<'a>,
    },
    /// A range already computed (a capture's `range` record), from `a` to `b`.
    Range {
        /// Time.
        t: f64,
        /// Initiator.
        a: DeviceId,
        /// Responder.
        b: DeviceId,
        /// Metres.
        range_m: f64,
    },
    /// Wheel odometry of `device` over the interval ending at `t`.
    Odometry {
        /// End of the interval.
        t: f64,
        /// The tag.
        device: DeviceId,
        /// Metres travelled.
        dp_m: f64,
        /// Heading change, radians.
        dtheta_rad: f64,
        /// Interval length, seconds, when the source knows it.
        dt_s: Option<f64>,
    },
    /// One IMU sample of `device` at `t`, in the tag's frame (x forward, y left, z up).
    Imu {
        /// Sample time.
        t: f64,
        /// The tag.
        device: DeviceId,
        /// Specific force, m/s².
        acc: [f64; 3],
        /// Angular rate, rad/s.
        gyr: [f64; 3],
    },
}

/// A message ready for zenoh.
#[derive(Debug, Clone, PartialEq)]
pub struct Publication {
    /// Where.
    pub key: Key,
    /// The encoded message (postcard behind a version byte for node keys).
    pub payload: Vec<u8>,
}

/// What the core needs to know about the node.
#[derive(Debug, Clone)]
pub struct NodeSettings {
    /// Site name.
    pub site: Name,
    /// Devices configured as tags: they publish CIR windows (and their odometry and IMU
    /// samples), not target paths.
    pub tags: BTreeSet<DeviceId>,
    /// The radio configuration.
    pub radio: Radio,
    /// CIR filter parameters.
    pub params: Params,
    /// Standard deviation attached to published ranges, metres.
    pub range_std_m: f32,
}

/// Counts the daemon reports in `NodeStatus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct NodeCounts {
    /// Target paths published.
    pub target_paths: u64,
    /// Ranges published.
    pub ranges: u64,
    /// Ranges dropped: inconsistent DS-TWR timestamps.
    pub bad_twr: u64,
    /// CIR windows published (tags).
    pub cir_windows: u64,
    /// Tag CIRs whose window around the first path was not fully read.
    pub short_windows: u64,
    /// Odometry messages published.
    pub odometry: u64,
    /// IMU samples published.
    pub imu: u64,
    /// Messages that could not be encoded (non-finite values from the radio).
    pub unencodable: u64,
}

/// The edge node's core.
#[derive(Debug)]
pub struct NodeCore {
    s: NodeSettings,
    receivers: Receivers,
    last_odometry: BTreeMap<DeviceId, f64>,
    counts: NodeCounts,
}

impl NodeCore {
    /// A core with no channels yet; `settings.params` are validated now.
    pub fn new(settings: NodeSettings) -> Result<Self, ParamsError> {
        Ok(Self {
            receivers: Receivers::new(settings.params.clone(), settings.radio)?,
            s: settings,
            last_odometry: BTreeMap::new(),
            counts: NodeCounts::default(),
        })
    }

    /// The settings.
    pub fn settings(&self) -> &NodeSettings {
        &self.s
    }

    /// Publication counts.
    pub fn counts(&self) -> &NodeCounts {
        &self.counts
    }

    /// Filter counts of receiver `device` (all zero before its first CIR).
    pub fn filter_stats(&self, device: DeviceId) -> Stats {
        self.receivers.stats(device)
    }

    /// Receivers heard so far.
    pub fn receivers(&self) -> impl Iterator<Item = DeviceId> + '_ {
        self.receivers.receivers()
    }

    /// The status of receiver `device` (the daemon fills in uptime, rate, link and zenoh).
    pub fn status(&self, device: DeviceId) -> mesh::NodeStatus {
        let f = self.filter_stats(device);
        mesh::NodeStatus {
            device,
            uptime_s: 0.0,
            cir_rate_hz: 0.0,
            cirs: f.cirs,
            rejections: RejectionCounts {
                rxpacc: f.rejected_rxpacc,
                pre_first_path: f.rejected_pre_first_path,
                amplitude: f.rejected_amplitude,
                out_of_window: f.rejected_out_of_window,
            },
            detections: f.detections,
            radio: RadioInfo {
                radio: "dw1000".into(),
                sample_period_ns: self.s.radio.sample_period_ns,
                preamble_symbols: self.s.radio.preamble_symbols,
            },
            link: mesh::LinkCounts::default(),
            zenoh: mesh::ZenohState::default(),
        }
    }

    fn push<T: mesh::NodeMessage>(
        &mut self,
        key: Key,
        msg: &T,
        out: &mut Vec<Publication>,
    ) -> bool {
        match mesh::encode(msg) {
            Ok(payload) => {
                out.push(Publication { key, payload });
                true
            }
            Err(_) => {
                self.counts.unencodable += 1;
                false
            }
        }
    }

    /// Feed one input; publications are appended to `out`.
    pub fn update(&mut self, input: Input<'_>, out: &mut Vec<Publication>) {
        match input {
            Input::Cir { t, rx, tx, cir } => {
                if self.s.tags.contains(&rx) {
                    self.cir_window(t, rx, tx, &cir, out);
                    return;
                }
                if let Outcome::Target(first) = self.receivers.update(rx, tx, &cir) {
                    // The first leading edge, then any later ones (multi-target extension),
                    // in delay order: consumers take the first of an instant as the nearest.
                    let mut later = [None::<Detection>; 3];
                    if let Some(f) = self.receivers.bank(rx).and_then(|b| b.channel(tx)) {
                        for (slot, d) in later.iter_mut().zip(f.later_targets()) {
                            *slot = Some(d);
                        }
                    }
                    for d in core::iter::once(first).chain(later.into_iter().flatten()) {
                        #[allow(clippy::cast_possible_truncation)]
                        let tp = mesh::TargetPath {
                            t,
                            rx,
                            tx,
                            delay_ns: d.delay_ns as f32,
                            quality: TpQuality {
                                segments: d.segments,
                                peak: d.peak as f32,
                            },
                        };
                        if self.push(
                            Key::TargetPath {
                                site: self.s.site.clone(),
                                device: rx,
                                tx,
                            },
                            &tp,
                            out,
                        ) {
                            self.counts.target_paths += 1;
                        }
                    }
                }
            }
            Input::Range { t, a, b, range_m } => self.range(t, a, b, range_m, out),
            Input::Odometry {
                t,
                device,
                dp_m,
                dtheta_rad,
                dt_s,
            } => {
                let previous = self.last_odometry.insert(device, t);
                let dt = dt_s.or(previous.map(|p| t - p)).unwrap_or(0.0).max(0.0);
                #[allow(clippy::cast_possible_truncation)]
                let msg = mesh::Odometry {
                    t,
                    device,
                    dp_m: dp_m as f32,
                    dtheta_rad: dtheta_rad as f32,
                    dt_s: dt as f32,
                };
                if self.push(
                    Key::Odometry {
                        site: self.s.site.clone(),
                        device,
                    },
                    &msg,
                    out,
                ) {
                    self.counts.odometry += 1;
                }
            }
            Input::Imu {
                t,
                device,
                acc,
                gyr,
            } => {
                #[allow(clippy::cast_possible_truncation)]
                let msg = mesh::Imu {
                    t,
                    device,
                    acc: acc.map(|v| v as f32),
                    gyr: gyr.map(|v| v as f32),
                };
                if self.push(
                    Key::Imu {
                        site: self.s.site.clone(),
                        device,
                    },
                    &msg,
                    out,
                ) {
                    self.counts.imu += 1;
                }
            }
        }
    }

    /// Feed a capture record (replay, sim). `dt_s` is the odometry interval when known.
    pub fn update_record(&mut self, r: &Record, dt_s: Option<f64>, out: &mut Vec<Publication>) {
        match r {
            Record::Cir(c) => {
                let cir = Cir::from(c);
                self.update(
                    Input::Cir {
                        t: c.t,
                        rx: c.rx,
                        tx: c.tx,
                        cir,
                    },
                    out,
                );
            }
            Record::Range(x) => self.update(
                Input::Range {
                    t: x.t,
                    a: x.a,
                    b: x.b,
                    range_m: x.range_m,
                },
                out,
            ),
            Record::Odometry(o) => {
                self.update(
                    Input::Odometry {
                        t: o.t,
                        device: o.device,
                        dp_m: o.dp,
                        dtheta_rad: o.dtheta,
                        dt_s,
                    },
                    out,
                );
            }
            Record::Imu(i) => self.update(
                Input::Imu {
                    t: i.t,
                    device: i.device,
                    acc: i.acc,
                    gyr: i.gyr,
                },
                out,
            ),
        }
    }

    /// Feed a radio-link message received at `t`; returns it as a capture record (DS-TWR
    /// timestamps as the range they give) for recording, or `None` for inconsistent timestamps.
    pub fn update_link(
        &mut self,
        t: f64,
        msg: LinkMessage,
        out: &mut Vec<Publication>,
    ) -> Option<Record> {
        let (record, dt) = match msg {
            LinkMessage::Cir(c) => (
                Record::Cir(capture::CirRecord {
                    t,
                    rx: c.rx,
                    tx: c.tx,
                    fp_index: c.fp_index,
                    rxpacc: c.rxpacc,
                    first_index: c.first_index,
                    samples: c.samples.to_vec(),
                }),
                None,
            ),
            LinkMessage::Twr(report) => {
                let (a, b, range_m) = match report {
                    TwrReport::DsTwr(x) => match x.range_m() {
                        Ok(r) => (x.initiator, x.responder, r),
                        Err(_) => {
                            self.counts.bad_twr += 1;
                            return None;
                        }
                    },
                    TwrReport::Range(r) => (r.initiator, r.responder, f64::from(r.range_m)),
                };
                (
                    Record::Range(capture::RangeRecord { t, a, b, range_m }),
                    None,
                )
            }
            LinkMessage::Odometry(o) => (
                Record::Odometry(capture::OdometryRecord {
                    t,
                    device: o.device,
                    dp: f64::from(o.dp_m),
                    dtheta: f64::from(o.dtheta_rad),
                }),
                Some(f64::from(o.interval_us) * 1e-6),
            ),
            LinkMessage::Imu(i) => (
                Record::Imu(capture::ImuRecord {
                    t,
                    device: i.device,
                    acc: i.acc.map(f64::from),
                    gyr: i.gyr.map(f64::from),
                }),
                None,
            ),
        };
        self.update_record(&record, dt, out);
        Some(record)
    }

    fn range(
        &mut self,
        t: f64,
        a: DeviceId,
        b: DeviceId,
        range_m: f64,
        out: &mut Vec<Publication>,
    ) {
        #[allow(clippy::cast_possible_truncation)]
        let msg = mesh::Range {
            t,
            a,
            b,
            range_m: range_m as f32,
            std_m: self.s.range_std_m,
        };
        let key = Key::Range {
            site: self.s.site.clone(),
            device: a,
            peer: b,
        };
        if self.push(key, &msg, out) {
            self.counts.ranges += 1;
        }
    }

    /// The 11 samples from 2 before to 8 after the first-path sample (thesis P4 §3.1).
    fn cir_window(
        &mut self,
        t: f64,
        rx: DeviceId,
        tx: DeviceId,
        cir: &Cir<'_>,
        out: &mut Vec<Publication>,
    ) {
        let Some(w) = window(cir.fp_index, cir.first_index, cir.samples) else {
            self.counts.short_windows += 1;
            return;
        };
        let (fp_offset, samples) = w;
        let msg = CirWindow {
            t,
            rx,
            tx,
            fp_offset,
            samples,
        };
        if self.push(
            Key::Cir {
                site: self.s.site.clone(),
                device: rx,
                tx,
            },
            &msg,
            out,
        ) {
            self.counts.cir_windows += 1;
        }
    }
}

/// Cut the angle-of-arrival window out of a CIR: `None` if it was not fully read.
pub fn window(
    fp: FpIndex,
    first_index: u16,
    samples: &[Complex16],
) -> Option<(f32, [Complex16; CIR_WINDOW_LEN])> {
    let fp_sample = usize::from(fp.raw() / FpIndex::STEPS_PER_SAMPLE);
    let start = fp_sample
        .checked_sub(CIR_WINDOW_FP)?
        .checked_sub(usize::from(first_index))?;
    let slice = samples.get(start..start + CIR_WINDOW_LEN)?;
    let mut w = [Complex16::default(); CIR_WINDOW_LEN];
    w.copy_from_slice(slice);
    let offset =
        f32::from(fp.raw() % FpIndex::STEPS_PER_SAMPLE) / f32::from(FpIndex::STEPS_PER_SAMPLE);
    Some((offset, w))
}

#[cfg(test)]
mod tests {
    use super::*;
    use cirrus_protocol::link::{DsTwr, FirmwareRange, ImuSample};
    use cirrus_protocol::DeviceTime;

    fn core(tags: &[u16]) -> NodeCore {
        NodeCore::new(NodeSettings {
            site: Name::new("home").unwrap(),
            tags: tags.iter().map(|&d| DeviceId(d)).collect(),
            radio: Radio::dw1000(128),
            params: Params {
                warmup: 5,
                ..Params::default()
            },
            range_std_m: 0.1,
        })
        .unwrap()
    }

    #[test]
    fn window_is_2_before_to_8_after_the_first_path_sample() {
        let s: Vec<Complex16> = (0..64).map(|k| Complex16::new(k, 0)).collect();
        // fp = 745.25 samples, read from 737: the fp sample 745 is s[8]; the window s[6..17].
        let (off, w) = window(FpIndex::from_raw(745 * 64 + 16), 737, &s).unwrap();
        assert_eq!(off, 0.25);
        assert_eq!(w[0].re, 6);
        assert_eq!(w[CIR_WINDOW_FP].re, 8);
        assert_eq!(w[10].re, 16);
        // Not read far enough on either side.
        assert!(window(FpIndex::from_raw(745 * 64), 744, &s).is_none());
        assert!(window(FpIndex::from_raw(800 * 64), 737, &s).is_none());
        assert!(window(FpIndex::from_raw(64), 0, &s).is_none());
    }

    #[test]
    fn ds_twr_becomes_a_range_on_the_initiators_key() {
        let mut c = core(&[]);
        let t = |x: u64| DeviceTime::new(x).unwrap();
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
        let mut out = Vec::new();
        c.update_link(5.0, LinkMessage::Twr(TwrReport::DsTwr(x)), &mut out);
        assert_eq!(out[0].key.to_string(), "cirrus/home/node/1/range/2");
        let r: mesh::Range = mesh::decode(&out[0].payload).unwrap();
        // 1000 ticks of flight: 4.6918 m.
        assert!((f64::from(r.range_m) - x.range_m().unwrap()).abs() < 1e-5);
        assert_eq!((r.t, r.std_m), (5.0, 0.1));
        // Firmware ranges pass through; inconsistent timestamps are counted, not published.
        let fw = FirmwareRange {
            initiator: DeviceId(3),
            responder: DeviceId(1),
            seq: 1,
            range_m: 2.5,
        };
        c.update_link(6.0, LinkMessage::Twr(TwrReport::Range(fw)), &mut out);
        assert_eq!(out[1].key.to_string(), "cirrus/home/node/3/range/1");
        let bad = DsTwr {
            resp_rx: t(10),
            ..x
        };
        assert_eq!(
            c.update_link(7.0, LinkMessage::Twr(TwrReport::DsTwr(bad)), &mut out),
            None
        );
        assert_eq!(out.len(), 2);
        assert_eq!(c.counts().bad_twr, 1);
    }

    #[test]
    fn tags_publish_windows_and_odometry_anchors_target_paths() {
        let mut c = core(&[9]);
        let s: Vec<Complex16> = (0..64).map(|k| Complex16::new(100 + k, 0)).collect();
        let cir = Cir {
            fp_index: FpIndex::from_raw(745 * 64),
            rxpacc: 120,
            first_index: 737,
            samples: &s,
        };
        let mut out = Vec::new();
        c.update(
            Input::Cir {
                t: 1.0,
                rx: DeviceId(9),
                tx: DeviceId(1),
                cir,
            },
            &mut out,
        );
        assert_eq!(out[0].key.to_string(), "cirrus/home/node/9/cir/1");
        let w: CirWindow = mesh::decode(&out[0].payload).unwrap();
        assert_eq!(w.samples[CIR_WINDOW_FP].re, 108);
        // An anchor's CIR goes to its filter bank: warm-up, no publication yet.
        c.update(
            Input::Cir {
                t: 1.0,
                rx: DeviceId(2),
                tx: DeviceId(1),
                cir,
            },
            &mut out,
        );
        assert_eq!(out.len(), 1);
        assert_eq!(c.filter_stats(DeviceId(2)).cirs, 1);
        // Odometry: dt from the previous message when the source does not give it.
        c.update(
            Input::Odometry {
                t: 2.0,
                device: DeviceId(9),
                dp_m: 0.01,
                dtheta_rad: 0.0,
                dt_s: None,
            },
            &mut out,
        );
        c.update(
            Input::Odometry {
                t: 2.015,
                device: DeviceId(9),
                dp_m: 0.01,
                dtheta_rad: 0.0,
                dt_s: None,
            },
            &mut out,
        );
        let o: mesh::Odometry = mesh::decode(&out[2].payload).unwrap();
        assert_eq!(out[2].key.to_string(), "cirrus/home/node/9/odom");
        assert!((o.dt_s - 0.015).abs() < 1e-6);
        // Non-finite odometry from a broken radio is counted, never published.
        c.update(
            Input::Odometry {
                t: 2.03,
                device: DeviceId(9),
                dp_m: f64::NAN,
                dtheta_rad: 0.0,
                dt_s: None,
            },
            &mut out,
        );
        assert_eq!(out.len(), 3);
        assert_eq!(c.counts().unencodable, 1);
    }

    #[test]
    fn imu_samples_are_published_on_the_tags_imu_key() {
        let mut c = core(&[9]);
        let mut out = Vec::new();
        // Serial: stamped with the arrival time, as odometry is, and returned for recording.
        let sample = ImuSample {
            device: DeviceId(9),
            acc: [0.5, -1.0, 9.81],
            gyr: [0.0, 0.01, 4.5],
        };
        let record = c.update_link(3.25, LinkMessage::Imu(sample), &mut out);
        assert!(matches!(record, Some(Record::Imu(r)) if r.t == 3.25 && r.device == DeviceId(9)));
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].key.to_string(), "cirrus/home/node/9/imu");
        assert_eq!(
            out[0].key,
            Key::Imu {
                site: Name::new("home").unwrap(),
                device: DeviceId(9),
            }
        );
        let m: mesh::Imu = mesh::decode(&out[0].payload).unwrap();
        assert_eq!(
            m,
            mesh::Imu {
                t: 3.25,
                device: DeviceId(9),
                acc: sample.acc,
                gyr: sample.gyr,
            }
        );
        // A capture record (replay, sim), on any device's key.
        c.update_record(
            &Record::Imu(capture::ImuRecord {
                t: 4.0,
                device: DeviceId(7),
                acc: [0.0, 0.0, 9.81],
                gyr: [0.0, 0.0, 0.02],
            }),
            None,
            &mut out,
        );
        assert_eq!(out[1].key.to_string(), "cirrus/home/node/7/imu");
        let m: mesh::Imu = mesh::decode(&out[1].payload).unwrap();
        assert_eq!((m.t, m.device), (4.0, DeviceId(7)));
        assert_eq!((m.acc, m.gyr), ([0.0, 0.0, 9.81], [0.0, 0.0, 0.02]));
        assert_eq!(c.counts().imu, 2);
        // A non-finite sample is counted, never published.
        c.update(
            Input::Imu {
                t: 4.01,
                device: DeviceId(9),
                acc: [f64::NAN, 0.0, 9.81],
                gyr: [0.0; 3],
            },
            &mut out,
        );
        assert_eq!(out.len(), 2);
        assert_eq!((c.counts().imu, c.counts().unencodable), (2, 1));
    }
}
