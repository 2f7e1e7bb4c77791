//! The zenoh keyspace: the only place that builds or parses key expressions.
//!
//! ```text
//! cirrus/<site>/node/<device>/tp/<tx>        TargetPath   postcard
//! cirrus/<site>/node/<device>/range/<peer>   Range        postcard
//! cirrus/<site>/node/<device>/cir/<tx>       CirWindow    postcard
//! cirrus/<site>/node/<device>/odom           Odometry     postcard
//! cirrus/<site>/node/<device>/imu            Imu          postcard
//! cirrus/<site>/node/<device>/status         NodeStatus   JSON (also a queryable)
//! cirrus/<site>/node/<device>/alive          liveliness token
//! cirrus/<site>/map/devices                  DevicePositions JSON
//! cirrus/<site>/track/<id>                   Track        JSON
//! cirrus/<site>/trail/<id>                   Track        JSON (the track smoothed, late)
//! cirrus/<site>/tag/<id>/pose                TagPose      JSON
//! cirrus/<site>/presence/<zone>              Occupancy    JSON
//! cirrus/<site>/state/<path…>                queries answered in JSON
//! ```
//!
//! Device and track ids are canonical decimal numbers (`7`, never `07`), so one device has
//! exactly one key. Sites and zones are [`Name`]s.

use alloc::format;
use alloc::string::String;
use alloc::vec::Vec;
use core::fmt;
use core::str::FromStr;

use crate::{DeviceId, Name, NameError};

/// First chunk of every Cirrus key.
pub const ROOT: &str = "cirrus";

/// Most chunks a state query path may have.
pub const MAX_STATE_DEPTH: usize = 8;

/// One concrete Cirrus key.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum Key {
    /// Target paths detected by `device` on the channel from `tx`.
    TargetPath {
        /// Site.
        site: Name,
        /// Receiving device.
        device: DeviceId,
        /// Transmitting device.
        tx: DeviceId,
    },
    /// Ranges measured by `device` to `peer`.
    Range {
        /// Site.
        site: Name,
        /// Measuring device.
        device: DeviceId,
        /// The other device.
        peer: DeviceId,
    },
    /// CIR windows received by the tag `device` from `tx`.
    Cir {
        /// Site.
        site: Name,
        /// Receiving device.
        device: DeviceId,
        /// Transmitting device.
        tx: DeviceId,
    },
    /// Odometry of the tag `device`.
    Odometry {
        /// Site.
        site: Name,
        /// The tag.
        device: DeviceId,
    },
    /// IMU samples of the tag `device`.
    Imu {
        /// Site.
        site: Name,
        /// The tag.
        device: DeviceId,
    },
    /// Health of the node beside `device`.
    Status {
        /// Site.
        site: Name,
        /// The node's device.
        device: DeviceId,
    },
    /// Liveliness token of the node beside `device`.
    Alive {
        /// Site.
        site: Name,
        /// The node's device.
        device: DeviceId,
    },
    /// The network map.
    DeviceMap {
        /// Site.
        site: Name,
    },
    /// One person track.
    Track {
        /// Site.
        site: Name,
        /// Track id.
        id: u32,
    },
    /// One person track's trail (its path smoothed, a little late).
    Trail {
        /// Site.
        site: Name,
        /// Track id.
        id: u32,
    },
    /// Pose of one tag.
    TagPose {
        /// Site.
        site: Name,
        /// The tag.
        tag: DeviceId,
    },
    /// Occupancy of one zone.
    Presence {
        /// Site.
        site: Name,
        /// The zone.
        zone: Name,
    },
    /// A state query, `cirrus/<site>/state/<path…>`.
    State {
        /// Site.
        site: Name,
        /// One to [`MAX_STATE_DEPTH`] chunks after `state`.
        path: Vec<Name>,
    },
}

/// Why a string is not a Cirrus key.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum KeyError {
    /// The key does not start with `cirrus/`.
    #[error("key does not start with `{ROOT}/`")]
    NotCirrus,
    /// The chunks after the site match no key of the keyspace.
    #[error("`{0}` is not a key of the Cirrus keyspace")]
    UnknownShape(String),
    /// A site, zone or state chunk is not a valid name.
    #[error("invalid {what} {value:?}: {error}")]
    Name {
        /// Which chunk.
        what: &'static str,
        /// Its text.
        value: String,
        /// What is wrong with it.
        error: NameError,
    },
    /// A device or track id is not a canonical decimal number in range.
    #[error("invalid {what} {value:?}: expected a decimal number 0..={max} without leading zeros")]
    Id {
        /// Which chunk.
        what: &'static str,
        /// Its text.
        value: String,
        /// Largest allowed value.
        max: u64,
    },
    /// A state query with no path or more than [`MAX_STATE_DEPTH`] chunks.
    #[error("state query paths have 1 to {MAX_STATE_DEPTH} chunks, this one has {0}")]
    StateDepth(usize),
}

impl Key {
    /// The site the key belongs to.
    pub fn site(&self) -> &Name {
        match self {
            Key::TargetPath { site, .. }
            | Key::Range { site, .. }
            | Key::Cir { site, .. }
            | Key::Odometry { site, .. }
            | Key::Imu { site, .. }
            | Key::Status { site, .. }
            | Key::Alive { site, .. }
            | Key::DeviceMap { site }
            | Key::Track { site, .. }
            | Key::Trail { site, .. }
            | Key::TagPose { site, .. }
            | Key::Presence { site, .. }
            | Key::State { site, .. } => site,
        }
    }
}

impl fmt::Display for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{ROOT}/{}/", self.site())?;
        match self {
            Key::TargetPath { device, tx, .. } => write!(f, "node/{device}/tp/{tx}"),
            Key::Range { device, peer, .. } => write!(f, "node/{device}/range/{peer}"),
            Key::Cir { device, tx, .. } => write!(f, "node/{device}/cir/{tx}"),
            Key::Odometry { device, .. } => write!(f, "node/{device}/odom"),
            Key::Imu { device, .. } => write!(f, "node/{device}/imu"),
            Key::Status { device, .. } => write!(f, "node/{device}/status"),
            Key::Alive { device, .. } => write!(f, "node/{device}/alive"),
            Key::DeviceMap { .. } => f.write_str("map/devices"),
            Key::Track { id, .. } => write!(f, "track/{id}"),
            Key::Trail { id, .. } => write!(f, "trail/{id}"),
            Key::TagPose { tag, .. } => write!(f, "tag/{tag}/pose"),
            Key::Presence { zone, .. } => write!(f, "presence/{zone}"),
            Key::State { path, .. } => {
                f.write_str("state")?;
                path.iter().try_for_each(|c| write!(f, "/{c}"))
            }
        }
    }
}

fn name(what: &'static str, value: &str) -> Result<Name, KeyError> {
    Name::new(value).map_err(|error| KeyError::Name {
        what,
        value: value.into(),
        error,
    })
}

fn canonical_decimal(what: &'static str, value: &str, max: u64) -> Result<u64, KeyError> {
    let err = || KeyError::Id {
        what,
        value: value.into(),
        max,
    };
    let canonical = !value.is_empty()
        && value.len() <= 10
        && value.bytes().all(|b| b.is_ascii_digit())
        && (value == "0" || !value.starts_with('0'));
    if !canonical {
        return Err(err());
    }
    let n: u64 = value.parse().map_err(|_| err())?;
    if n > max {
        return Err(err());
    }
    Ok(n)
}

fn device(what: &'static str, value: &str) -> Result<DeviceId, KeyError> {
    let n = canonical_decimal(what, value, u16::MAX.into())?;
    // In range by the check above.
    Ok(DeviceId(u16::try_from(n).unwrap_or(u16::MAX)))
}

fn track_id(value: &str) -> Result<u32, KeyError> {
    let n = canonical_decimal("track id", value, u32::MAX.into())?;
    Ok(u32::try_from(n).unwrap_or(u32::MAX))
}

impl FromStr for Key {
    type Err = KeyError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let rest = s
            .strip_prefix(ROOT)
            .and_then(|r| r.strip_prefix('/'))
            .ok_or(KeyError::NotCirrus)?;
        let mut chunks = rest.split('/');
        let site = name("site", chunks.next().unwrap_or(""))?;
        let tail: Vec<&str> = chunks.collect();
        let unknown = || KeyError::UnknownShape(s.into());
        Ok(match tail.as_slice() {
            ["node", d, "tp", tx] => Key::TargetPath {
                site,
                device: device("device", d)?,
                tx: device("tx", tx)?,
            },
            ["node", d, "range", p] => Key::Range {
                site,
                device: device("device", d)?,
                peer: device("peer", p)?,
            },
            ["node", d, "cir", tx] => Key::Cir {
                site,
                device: device("device", d)?,
                tx: device("tx", tx)?,
            },
            ["node", d, "odom"] => Key::Odometry {
                site,
                device: device("device", d)?,
            },
            ["node", d, "imu"] => Key::Imu {
                site,
                device: device("device", d)?,
            },
            ["node", d, "status"] => Key::Status {
                site,
                device: device("device", d)?,
            },
            ["node", d, "alive"] => Key::Alive {
                site,
                device: device("device", d)?,
            },
            ["map", "devices"] => Key::DeviceMap { site },
            ["track", id] => Key::Track {
                site,
                id: track_id(id)?,
            },
            ["trail", id] => Key::Trail {
                site,
                id: track_id(id)?,
            },
            ["tag", t, "pose"] => Key::TagPose {
                site,
                tag: device("tag", t)?,
            },
            ["presence", z] => Key::Presence {
                site,
                zone: name("zone", z)?,
            },
            ["state", path @ ..] => {
                if path.is_empty() || path.len() > MAX_STATE_DEPTH {
                    return Err(KeyError::StateDepth(path.len()));
                }
                let path = path
                    .iter()
                    .map(|c| name("state chunk", c))
                    .collect::<Result<_, _>>()?;
                Key::State { site, path }
            }
            _ => return Err(unknown()),
        })
    }
}

/// Key expressions with wildcards, for subscribers, queryables and liveliness queries.
/// Each takes a validated site, so the result is always a valid zenoh key expression.
pub mod selector {
    use super::*;

    /// Everything the edge nodes of `site` publish: `cirrus/<site>/node/**`.
    pub fn nodes(site: &Name) -> String {
        format!("{ROOT}/{site}/node/**")
    }

    /// Target paths of every node: `cirrus/<site>/node/*/tp/*`.
    pub fn target_paths(site: &Name) -> String {
        format!("{ROOT}/{site}/node/*/tp/*")
    }

    /// Ranges of every node: `cirrus/<site>/node/*/range/*`.
    pub fn ranges(site: &Name) -> String {
        format!("{ROOT}/{site}/node/*/range/*")
    }

    /// Liveliness tokens of every node: `cirrus/<site>/node/*/alive`.
    pub fn alive(site: &Name) -> String {
        format!("{ROOT}/{site}/node/*/alive")
    }

    /// Status of every node: `cirrus/<site>/node/*/status`.
    pub fn statuses(site: &Name) -> String {
        format!("{ROOT}/{site}/node/*/status")
    }

    /// Every person track: `cirrus/<site>/track/*`.
    pub fn tracks(site: &Name) -> String {
        format!("{ROOT}/{site}/track/*")
    }

    /// Every person track's trail: `cirrus/<site>/trail/*`.
    pub fn trails(site: &Name) -> String {
        format!("{ROOT}/{site}/trail/*")
    }

    /// Every tag pose: `cirrus/<site>/tag/*/pose`.
    pub fn tag_poses(site: &Name) -> String {
        format!("{ROOT}/{site}/tag/*/pose")
    }

    /// Occupancy of every zone: `cirrus/<site>/presence/*`.
    pub fn presence(site: &Name) -> String {
        format!("{ROOT}/{site}/presence/*")
    }

    /// All state queries: `cirrus/<site>/state/**`.
    pub fn state(site: &Name) -> String {
        format!("{ROOT}/{site}/state/**")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use alloc::string::ToString;
    use alloc::vec;

    fn site() -> Name {
        Name::new("home").unwrap()
    }

    #[test]
    fn every_key_formats_as_documented_and_parses_back() {
        let s = site();
        let cases = [
            (
                Key::TargetPath {
                    site: s.clone(),
                    device: DeviceId(3),
                    tx: DeviceId(12),
                },
                "cirrus/home/node/3/tp/12",
            ),
            (
                Key::Range {
                    site: s.clone(),
                    device: DeviceId(3),
                    peer: DeviceId(4),
                },
                "cirrus/home/node/3/range/4",
            ),
            (
                Key::Cir {
                    site: s.clone(),
                    device: DeviceId(9),
                    tx: DeviceId(1),
                },
                "cirrus/home/node/9/cir/1",
            ),
            (
                Key::Odometry {
                    site: s.clone(),
                    device: DeviceId(9),
                },
                "cirrus/home/node/9/odom",
            ),
            (
                Key::Imu {
                    site: s.clone(),
                    device: DeviceId(9),
                },
                "cirrus/home/node/9/imu",
            ),
            (
                Key::Status {
                    site: s.clone(),
                    device: DeviceId(0),
                },
                "cirrus/home/node/0/status",
            ),
            (
                Key::Alive {
                    site: s.clone(),
                    device: DeviceId(65535),
                },
                "cirrus/home/node/65535/alive",
            ),
            (
                Key::DeviceMap { site: s.clone() },
                "cirrus/home/map/devices",
            ),
            (
                Key::Track {
                    site: s.clone(),
                    id: 4_000_000_000,
                },
                "cirrus/home/track/4000000000",
            ),
            (
                Key::Trail {
                    site: s.clone(),
                    id: 7,
                },
                "cirrus/home/trail/7",
            ),
            (
                Key::TagPose {
                    site: s.clone(),
                    tag: DeviceId(9),
                },
                "cirrus/home/tag/9/pose",
            ),
            (
                Key::Presence {
                    site: s.clone(),
                    zone: Name::new("küche").unwrap(),
                },
                "cirrus/home/presence/küche",
            ),
            (
                Key::State {
                    site: s.clone(),
                    path: vec![Name::new("tracks").unwrap(), Name::new("7").unwrap()],
                },
                "cirrus/home/state/tracks/7",
            ),
        ];
        for (key, text) in cases {
            assert_eq!(key.to_string(), text);
            assert_eq!(text.parse::<Key>(), Ok(key), "{text}");
        }
    }

    #[test]
    fn ids_must_be_canonical() {
        // Two spellings of one device would give it two keys, and subscribers keyed on the
        // text would see two devices.
        for bad in [
            "cirrus/home/node/07/odom",
            "cirrus/home/node/+7/odom",
            "cirrus/home/node//odom",
            "cirrus/home/node/09/imu",
        ] {
            assert!(
                matches!(bad.parse::<Key>(), Err(KeyError::Id { what: "device", .. })),
                "{bad}"
            );
        }
        // One past u16::MAX.
        assert!(matches!(
            "cirrus/home/node/65536/odom".parse::<Key>(),
            Err(KeyError::Id { .. })
        ));
        assert!(matches!(
            "cirrus/home/track/4294967296".parse::<Key>(),
            Err(KeyError::Id { .. })
        ));
        assert!(matches!(
            "cirrus/home/track/-1".parse::<Key>(),
            Err(KeyError::Id { .. })
        ));
    }

    #[test]
    fn rejects_foreign_and_malformed_keys() {
        assert_eq!(
            "other/home/map/devices".parse::<Key>(),
            Err(KeyError::NotCirrus)
        );
        assert_eq!("cirrus".parse::<Key>(), Err(KeyError::NotCirrus));
        assert!(matches!(
            "cirrus/home/map".parse::<Key>(),
            Err(KeyError::UnknownShape(_))
        ));
        assert!(matches!(
            "cirrus/home/node/3/tp".parse::<Key>(),
            Err(KeyError::UnknownShape(_))
        ));
        assert!(matches!(
            "cirrus/home/map/devices/".parse::<Key>(),
            Err(KeyError::UnknownShape(_))
        ));
        // A wildcard is an expression, not a key.
        assert!(matches!(
            "cirrus/*/map/devices".parse::<Key>(),
            Err(KeyError::Name { what: "site", .. })
        ));
        assert!(matches!(
            "cirrus/home/presence/**".parse::<Key>(),
            Err(KeyError::Name { what: "zone", .. })
        ));
        assert_eq!(
            "cirrus/home/state".parse::<Key>(),
            Err(KeyError::StateDepth(0))
        );
        assert_eq!(
            "cirrus/home/state/a/b/c/d/e/f/g/h/i".parse::<Key>(),
            Err(KeyError::StateDepth(9))
        );
    }

    #[test]
    fn selectors_cover_the_keys_they_name() {
        let s = site();
        assert_eq!(selector::nodes(&s), "cirrus/home/node/**");
        assert_eq!(selector::target_paths(&s), "cirrus/home/node/*/tp/*");
        assert_eq!(selector::ranges(&s), "cirrus/home/node/*/range/*");
        assert_eq!(selector::alive(&s), "cirrus/home/node/*/alive");
        assert_eq!(selector::statuses(&s), "cirrus/home/node/*/status");
        assert_eq!(selector::tracks(&s), "cirrus/home/track/*");
        assert_eq!(selector::trails(&s), "cirrus/home/trail/*");
        assert_eq!(selector::tag_poses(&s), "cirrus/home/tag/*/pose");
        assert_eq!(selector::presence(&s), "cirrus/home/presence/*");
        assert_eq!(selector::state(&s), "cirrus/home/state/**");
    }
}
