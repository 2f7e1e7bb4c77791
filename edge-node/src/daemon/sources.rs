//! Radio sources: threads that read a serial port, a capture file or the simulator and hand
//! what they read to the daemon over a channel. Each stops when its `stop` flag is set.

use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use cirrus_protocol::capture::{CaptureReader, Line, Record};
use cirrus_protocol::frame::FrameDecoder;
use cirrus_protocol::link::LinkMessage;
use cirrus_protocol::DeviceId;
use tokio::sync::mpsc::Sender;
use tracing::{debug, info, warn};

use crate::sim::SimRadio;

/// What a source read, stamped on the site clock (Unix seconds).
#[derive(Debug, Clone)]
pub enum Reading {
    /// A radio-link message, stamped on arrival.
    Link {
        /// Arrival time.
        t: f64,
        /// The message (boxed: a CIR report is large and the channel holds thousands).
        msg: Box<LinkMessage>,
    },
    /// A capture record (replay, sim), its time already on the site clock.
    Record(Record),
    /// The source has nothing more (a replay that does not loop).
    Finished,
}

/// Serial link counters, shared with the status reporter.
#[derive(Debug, Default)]
pub struct LinkCounters {
    /// Frames decoded.
    pub frames: AtomicU64,
    /// Frames dropped.
    pub errors: AtomicU64,
    /// Port reopened after the device disappeared.
    pub reconnects: AtomicU64,
    /// Whether the port is open now.
    pub connected: AtomicBool,
}

/// Seconds since the Unix epoch, now.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Sleep up to `d`, waking early when `stop` is set.
fn nap(d: Duration, stop: &AtomicBool) {
    let end = Instant::now() + d;
    while !stop.load(Ordering::Relaxed) {
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        std::thread::sleep(left.min(Duration::from_millis(50)));
    }
}

/// Read a serial radio until `stop`: frames are decoded, bad ones counted; when the device
/// disappears the port is reopened with exponential backoff (0.1 s doubling to 5 s).
pub fn serial(
    port: String,
    baud: u32,
    tx: Sender<Reading>,
    stop: Arc<AtomicBool>,
    counters: Arc<LinkCounters>,
) {
    let mut backoff = Duration::from_millis(100);
    let mut opened_before = false;
    let mut warned = false;
    while !stop.load(Ordering::Relaxed) {
        let mut p = match serialport::new(&port, baud)
            .timeout(Duration::from_millis(100))
            .open()
        {
            Ok(p) => p,
            Err(e) => {
                if !warned {
                    warn!(port, error = %e, "cannot open the radio's serial port; retrying");
                    warned = true;
                }
                nap(backoff, &stop);
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        if opened_before {
            counters.reconnects.fetch_add(1, Ordering::Relaxed);
            info!(port, "serial port reopened");
        } else {
            info!(port, baud, "serial port open");
        }
        opened_before = true;
        warned = false;
        counters.connected.store(true, Ordering::Relaxed);
        backoff = Duration::from_millis(100);
        let mut decoder = FrameDecoder::new();
        let mut buf = [0u8; 4096];
        while !stop.load(Ordering::Relaxed) {
            match p.read(&mut buf) {
                Ok(0) => {
                    // End of file: the other side went away.
                    warn!(port, "serial port closed by the device");
                    break;
                }
                Ok(n) => {
                    for r in decoder.feed(&buf[..n]) {
                        match r {
                            Ok(msg) => {
                                counters.frames.fetch_add(1, Ordering::Relaxed);
                                if tx
                                    .blocking_send(Reading::Link {
                                        t: unix_now(),
                                        msg: Box::new(msg),
                                    })
                                    .is_err()
                                {
                                    return;
                                }
                            }
                            Err(e) => {
                                counters.errors.fetch_add(1, Ordering::Relaxed);
                                debug!(port, error = %e, "bad frame");
                            }
                        }
                    }
                }
                Err(e)
                    if e.kind() == std::io::ErrorKind::TimedOut
                        || e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    warn!(port, error = %e, "serial port lost; reopening");
                    break;
                }
            }
        }
        counters.connected.store(false, Ordering::Relaxed);
    }
}

/// Which receivers a source speaks for.
#[derive(Debug, Clone, Copy)]
pub enum Devices {
    /// Only this one.
    One(DeviceId),
    /// Every device in the data.
    All,
}

impl Devices {
    fn keeps(&self, r: &Record) -> bool {
        let Devices::One(d) = *self else { return true };
        match r {
            Record::Cir(c) => c.rx == d,
            Record::Range(x) => x.a == d,
            Record::Odometry(o) => o.device == d,
            Record::Imu(i) => i.device == d,
        }
    }
}

fn shift(r: &mut Record, by: f64) {
    match r {
        Record::Cir(c) => c.t += by,
        Record::Range(x) => x.t += by,
        Record::Odometry(o) => o.t += by,
        Record::Imu(i) => i.t += by,
    }
}

/// Play a capture back: at its recorded pace times `speed` (`None`: as fast as possible),
/// once or looping. Times are moved onto the site clock: the first record happens `start`.
pub fn replay(
    path: PathBuf,
    speed: Option<f64>,
    looping: bool,
    devices: Devices,
    start: f64,
    tx: Sender<Reading>,
    stop: Arc<AtomicBool>,
) {
    let wall0 = Instant::now();
    let mut last_at = start;
    let mut first_pass = true;
    loop {
        let file = match std::fs::File::open(&path) {
            Ok(f) => f,
            Err(e) => {
                warn!(path = %path.display(), error = %e, "cannot open the capture");
                return;
            }
        };
        let mut reader = CaptureReader::new();
        let mut bad = 0u64;
        // Shift of this pass onto the site clock: the first pass starts at `start`, each
        // further pass 1 s after the previous one's last record.
        let mut pass_shift = None::<f64>;
        for line in BufReader::new(file).lines() {
            if stop.load(Ordering::Relaxed) {
                return;
            }
            let Ok(line) = line else { break };
            let mut record = match reader.read_line(&line) {
                Ok(Line::Record(r)) => r,
                Ok(_) => continue,
                Err(e) if e.is_fatal() => {
                    warn!(path = %path.display(), error = %e, "cannot replay this capture");
                    return;
                }
                Err(e) => {
                    bad += 1;
                    debug!(error = %e, "skipping a bad line");
                    continue;
                }
            };
            if !devices.keeps(&record) {
                continue;
            }
            let t = record.t();
            let by = *pass_shift.get_or_insert(if first_pass {
                start - t
            } else {
                last_at + 1.0 - t
            });
            let at = t + by;
            if let Some(s) = speed {
                let due = Duration::from_secs_f64(((at - start) / s).max(0.0));
                let now = wall0.elapsed();
                if due > now {
                    nap(due - now, &stop);
                }
            }
            shift(&mut record, by);
            if tx.blocking_send(Reading::Record(record)).is_err() {
                return;
            }
            last_at = last_at.max(at);
        }
        if bad > 0 {
            warn!(path = %path.display(), bad, "skipped bad lines");
        }
        if !looping || pass_shift.is_none() || stop.load(Ordering::Relaxed) {
            info!(path = %path.display(), "replay finished");
            let _ = tx.blocking_send(Reading::Finished);
            return;
        }
        first_pass = false;
    }
}

/// Run the simulated radio in real time from `start` (Unix seconds), polling every 10 ms.
pub fn sim(mut radio: SimRadio, start: f64, tx: Sender<Reading>, stop: Arc<AtomicBool>) {
    while !stop.load(Ordering::Relaxed) {
        let elapsed = unix_now() - start;
        let mut closed = false;
        radio.poll(elapsed.max(0.0), &mut |e| {
            if closed {
                return;
            }
            let Some(mut record) = e.into_record() else {
                return;
            };
            shift(&mut record, start);
            closed = tx.blocking_send(Reading::Record(record)).is_err();
        });
        if closed {
            return;
        }
        nap(Duration::from_millis(10), &stop);
    }
}
