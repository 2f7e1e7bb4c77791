//! The offline evaluator: a capture through the edge filters and the fusion core in one
//! process, on the live code paths.
//!
//! Each record goes into one edge [`NodeCore`] that speaks for every device of the capture (as
//! `edge-node run --all-devices` does); its publications are decoded from their keys and bytes
//! exactly as the zenoh shell decodes them ([`crate::wire::decode`]) and fed to the fusion
//! [`Core`]. Nothing depends on the wall clock or on thread timing, so the same capture and
//! configuration give the same output, byte for byte.
//!
//! Output ([`EvalEvent`], one JSON object per line):
//! - `{"type":"devices","t":…,"positions":{"<id>":[x,y] or [x,y,z],…}}` whenever the map
//!   changes (the last is the final map);
//! - `{"type":"track","t":…,"id":…,"x":…,"y":…,"present":…}` for each live track every
//!   `track_period_s` (default 0.1 s), and once with `"present":false` when it ends;
//! - `{"type":"trail","t":…,"id":…,"x":…,"y":…,"present":…}`: each track's trail
//!   ([`crate::trail`]), one point per track record, written `[trail] lag_s` later (so out of
//!   time order with the tracks) and its `t` the time it describes; at the end of the capture
//!   the trails are completed;
//! - `{"type":"presence","t":…,"zone":"…","occupied":…,"count":…}` when a zone changes;
//! - `{"type":"tag","t":…,"id":"…","x":…,"y":…,"heading":…}` for each tag heard from;
//! - `{"type":"aoa-model","t":…,"job":…,"candidate":…,"current":…,"accepted":…,"in_use":…}`
//!   after each training when learning on the go (`[tags.learn]`); the evaluator trains
//!   in-line, where the daemon trains beside its loop, and does not save the models.

use std::collections::BTreeMap;

use cirrus_edge::cir_filter::{ParamsError, Radio};
use cirrus_edge::node::{NodeCore, NodeSettings, Publication};
use cirrus_protocol::capture::{Header, Record};
use rand_pcg::Pcg64Mcg;
use serde_json::{json, Value};

use crate::aoa::learn::{run_job, Verdict};
use crate::config::Config;
use crate::core::{Core, Input, Output};
use crate::map::Dims;

/// One line of the evaluator's output.
#[derive(Debug, Clone, PartialEq)]
pub enum EvalEvent {
    /// The map changed.
    Devices {
        /// Time.
        t: f64,
        /// Device id → position (2 or 3 coordinates).
        positions: BTreeMap<u16, Vec<f64>>,
    },
    /// A live track.
    Track {
        /// Time.
        t: f64,
        /// Track id.
        id: u32,
        /// Metres.
        x: f64,
        /// Metres.
        y: f64,
        /// Whether its evidence says a person is there now.
        present: bool,
    },
    /// A point of a track's trail: where the track was at `t`, smoothed with later reports.
    Trail {
        /// The time it describes.
        t: f64,
        /// Track id.
        id: u32,
        /// Metres.
        x: f64,
        /// Metres.
        y: f64,
        /// Whether the track was present at `t`.
        present: bool,
    },
    /// A zone changed.
    Presence {
        /// Time.
        t: f64,
        /// Zone name.
        zone: String,
        /// Occupied (within the hold time).
        occupied: bool,
        /// People in it now.
        count: u32,
    },
    /// A tag's pose.
    Tag {
        /// Time.
        t: f64,
        /// The tag.
        id: u16,
        /// Metres.
        x: f64,
        /// Metres.
        y: f64,
        /// Radians.
        heading: f64,
    },
    /// What came of a training (learning on the go).
    AoaModel {
        /// Time.
        t: f64,
        /// The verdict.
        verdict: Verdict,
    },
}

impl EvalEvent {
    /// The JSON object of the output format.
    pub fn to_json(&self) -> Value {
        match self {
            EvalEvent::Devices { t, positions } => {
                let p: serde_json::Map<String, Value> = positions
                    .iter()
                    .map(|(id, v)| (id.to_string(), json!(v)))
                    .collect();
                json!({"type": "devices", "t": t, "positions": p})
            }
            EvalEvent::Track {
                t,
                id,
                x,
                y,
                present,
            } => json!({"type": "track", "t": t, "id": id, "x": x, "y": y, "present": present}),
            EvalEvent::Trail {
                t,
                id,
                x,
                y,
                present,
            } => json!({"type": "trail", "t": t, "id": id, "x": x, "y": y, "present": present}),
            EvalEvent::Tag {
                t,
                id,
                x,
                y,
                heading,
            } => {
                json!({"type": "tag", "t": t, "id": id.to_string(), "x": x, "y": y, "heading": heading})
            }
            EvalEvent::Presence {
                t,
                zone,
                occupied,
                count,
            } => json!({"type": "presence", "t": t, "zone": zone, "occupied": occupied,
                        "count": count}),
            EvalEvent::AoaModel { t, verdict: v } => {
                json!({"type": "aoa-model", "t": t, "job": v.job, "candidate": v.candidate,
                       "current": v.current, "accepted": v.accepted, "in_use": v.in_use,
                       "error": v.error})
            }
        }
    }
}

/// What went wrong before the run could start.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    /// The filter parameters do not suit the capture's radio.
    #[error("filter parameters: {0}")]
    Params(#[from] ParamsError),
}

/// The evaluator over one capture.
#[derive(Debug)]
pub struct Evaluator {
    node: NodeCore,
    core: Core<Pcg64Mcg>,
    dims: Dims,
    publications: Vec<Publication>,
    outputs: Vec<Output>,
    last_pos: BTreeMap<u32, (f64, f64)>,
    zones: BTreeMap<String, (bool, u32)>,
    /// Publications the fusion core could not decode (there should be none).
    pub undecodable: u64,
}

impl Evaluator {
    /// Ready for the records of a capture with `header`.
    pub fn new(config: &Config, header: &Header) -> Result<Self, EvalError> {
        let node = NodeCore::new(NodeSettings {
            site: config.core.site.clone(),
            tags: config.core.tags.ids.iter().copied().collect(),
            radio: Radio {
                sample_period_ns: header.sample_period_ns,
                preamble_symbols: header.preamble_symbols,
            },
            params: config.filter.clone(),
            range_std_m: 0.1,
        })?;
        let rng = <Pcg64Mcg as rand::SeedableRng>::seed_from_u64(config.seed);
        Ok(Self {
            node,
            core: Core::with_aoa(
                config.core.clone(),
                rng,
                config.aoa.as_ref().map(|m| m.net.clone()),
            ),
            dims: config.core.map.dims,
            publications: Vec::new(),
            outputs: Vec::new(),
            last_pos: BTreeMap::new(),
            zones: BTreeMap::new(),
            undecodable: 0,
        })
    }

    /// The fusion core (for its counters and state).
    pub fn core(&self) -> &Core<Pcg64Mcg> {
        &self.core
    }

    /// One capture record; the events it caused are appended to `out`.
    pub fn update(&mut self, r: &Record, out: &mut Vec<EvalEvent>) {
        self.publications.clear();
        self.node.update_record(r, None, &mut self.publications);
        let mut pubs = std::mem::take(&mut self.publications);
        for p in &pubs {
            match crate::wire::decode(&p.key, &p.payload) {
                Ok(Some(input)) => self.core.update(input, &mut self.outputs),
                Ok(None) => {}
                Err(_) => self.undecodable += 1,
            }
        }
        pubs.clear();
        self.publications = pubs;
        self.drain(out);
    }

    /// The end of the capture: the trails are completed and every live track is reported
    /// ended.
    pub fn finish(&mut self, out: &mut Vec<EvalEvent>) {
        self.core.finish_trails(&mut self.outputs);
        self.drain(out);
        let t = self.core.now();
        for (id, (x, y)) in std::mem::take(&mut self.last_pos) {
            out.push(EvalEvent::Track {
                t,
                id,
                x,
                y,
                present: false,
            });
        }
    }

    fn drain(&mut self, out: &mut Vec<EvalEvent>) {
        // A training's verdict is an output of its own: drain until nothing new comes.
        let mut more = std::mem::take(&mut self.outputs);
        while !more.is_empty() {
            let batch = std::mem::take(&mut more);
            for o in batch {
                self.event(o, &mut more, out);
            }
        }
    }

    fn event(&mut self, o: Output, more: &mut Vec<Output>, out: &mut Vec<EvalEvent>) {
        {
            match o {
                Output::AoaTraining(job) => {
                    // In-line and deterministic (the job carries its seed); the verdict's
                    // outputs join the queue.
                    let cancel = std::sync::atomic::AtomicBool::new(false);
                    let outcome = run_job(&job, &cancel, &mut |_| {}).map_err(|e| e.to_string());
                    self.core.update(
                        Input::AoaTrained {
                            job: job.id,
                            outcome,
                        },
                        more,
                    );
                }
                Output::AoaModel { verdict, .. } => out.push(EvalEvent::AoaModel {
                    t: self.core.now(),
                    verdict,
                }),
                Output::Devices(d) => out.push(EvalEvent::Devices {
                    t: d.t,
                    positions: d
                        .devices
                        .iter()
                        .map(|p| {
                            let v = match self.dims {
                                Dims::Two => vec![p.x, p.y],
                                Dims::Three => vec![p.x, p.y, p.z],
                            };
                            (p.id.0, v)
                        })
                        .collect(),
                }),
                Output::Track { track, present } => {
                    self.last_pos.insert(track.id, (track.x, track.y));
                    out.push(EvalEvent::Track {
                        t: track.t,
                        id: track.id,
                        x: track.x,
                        y: track.y,
                        present,
                    });
                }
                Output::TrackEnded { id, t } => {
                    if let Some((x, y)) = self.last_pos.remove(&id) {
                        out.push(EvalEvent::Track {
                            t,
                            id,
                            x,
                            y,
                            present: false,
                        });
                    }
                }
                Output::Trail { track, present } => out.push(EvalEvent::Trail {
                    t: track.t,
                    id: track.id,
                    x: track.x,
                    y: track.y,
                    present,
                }),
                // The trail's last point was its end.
                Output::TrailEnded { .. } => {}
                Output::TagPose(p) => out.push(EvalEvent::Tag {
                    t: p.t,
                    id: p.tag.0,
                    x: p.x,
                    y: p.y,
                    heading: p.heading_rad,
                }),
                Output::Presence(o) => {
                    let now = (o.occupied, o.count);
                    let before = self.zones.insert(o.zone.as_str().to_string(), now);
                    // The core also repeats every zone periodically; only changes are events.
                    if before != Some(now) && (before.is_some() || o.occupied || o.count > 0) {
                        out.push(EvalEvent::Presence {
                            t: self.core.now(),
                            zone: o.zone.as_str().to_string(),
                            occupied: o.occupied,
                            count: o.count,
                        });
                    }
                }
            }
        }
    }
}
