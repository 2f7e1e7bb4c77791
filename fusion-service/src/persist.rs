//! The network map kept across restarts: `fusion-service run` with `state_dir` writes each new
//! map to `<state_dir>/map-<site>.json` and, at start, takes that file's map as the current
//! one until the ranges give a new solution — so tracking resumes at once instead of waiting
//! for every pair to collect its ranges again.
//!
//! The file is the `state/map` answer (docs/mesh-messages.md) with a format tag:
//!
//! ```json
//! {"format": "cirrus-map", "v": 1, "site": "home", "t": 1765000000.0,
//!  "devices": [{"id": 1, "x": 0.4, "y": 0.4, "z": 0.0, "std_m": 0.01}, …],
//!  "residuals": [{"a": 1, "b": 2, "residual_m": 0.002}, …], "rms_residual_m": 0.004}
//! ```
//!
//! Devices may also carry `offset_m` and `offset_std_m` (the map's range offsets) and
//! `range_correction_m` (the range model's relative antenna delay taken off; versions before
//! it refuse such a file, warn and wait for the ranges). Reading
//! checks everything (format, version, site, finite numbers, distinct ids, at least three
//! devices) and says what is wrong; it never panics on any input. Pure: text in, text out;
//! the daemon does the file I/O.

use std::collections::BTreeMap;

use cirrus_protocol::{DeviceId, Name};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use crate::map::Solution;

/// The format tag of a map file.
pub const FORMAT: &str = "cirrus-map";
/// Its version.
pub const VERSION: u32 = 1;

/// Why a map file was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PersistError {
    /// Not JSON of the expected shape.
    #[error("not a map file: {0}")]
    Json(String),
    /// Another format or version.
    #[error("format {format:?} version {v}, expected {FORMAT:?} version {VERSION}")]
    Format {
        /// The file's format tag.
        format: String,
        /// The file's version.
        v: u32,
    },
    /// The map of another site.
    #[error("the map of site {found:?}, not {expected:?}")]
    Site {
        /// The file's site.
        found: String,
        /// The configured site.
        expected: String,
    },
    /// A number is not finite, an id repeats, or fewer than three devices.
    #[error("invalid map: {0}")]
    Invalid(String),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileDevice {
    id: u16,
    x: f64,
    y: f64,
    z: f64,
    std_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    offset_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    offset_std_m: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    range_correction_m: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileResidual {
    a: u16,
    b: u16,
    residual_m: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct MapFile {
    format: String,
    v: u32,
    site: String,
    t: f64,
    devices: Vec<FileDevice>,
    residuals: Vec<FileResidual>,
    rms_residual_m: f64,
}

/// The map file of `site`'s solution `s`, made at time `t`.
pub fn to_json(site: &Name, t: f64, s: &Solution) -> String {
    let file = MapFile {
        format: FORMAT.into(),
        v: VERSION,
        site: site.as_str().into(),
        t,
        devices: s
            .positions
            .iter()
            .map(|(d, p)| FileDevice {
                id: d.0,
                x: p.x,
                y: p.y,
                z: p.z,
                std_m: s.std_m.get(d).copied().filter(|v| v.is_finite()),
                offset_m: s.offsets_m.get(d).map(|o| o.0),
                offset_std_m: s.offsets_m.get(d).map(|o| o.1).filter(|v| v.is_finite()),
                range_correction_m: s.range_corrections_m.get(d).copied(),
            })
            .collect(),
        residuals: s
            .residuals
            .iter()
            .map(|(&(a, b), &r)| FileResidual {
                a: a.0,
                b: b.0,
                residual_m: r,
            })
            .collect(),
        rms_residual_m: s.rms_residual_m,
    };
    // Plain data of strings and numbers: serialising cannot fail (non-finite numbers become
    // null, which reading refuses).
    serde_json::to_string_pretty(&file).unwrap_or_default()
}

/// The solution and its time from a map file's `text`, which must be `site`'s.
pub fn from_json(site: &Name, text: &str) -> Result<(Solution, f64), PersistError> {
    let f: MapFile = serde_json::from_str(text).map_err(|e| PersistError::Json(e.to_string()))?;
    if f.format != FORMAT || f.v != VERSION {
        return Err(PersistError::Format {
            format: f.format,
            v: f.v,
        });
    }
    if f.site != site.as_str() {
        return Err(PersistError::Site {
            found: f.site,
            expected: site.as_str().into(),
        });
    }
    let bad = |what: String| Err(PersistError::Invalid(what));
    if !f.t.is_finite() || !f.rms_residual_m.is_finite() {
        return bad("t and rms_residual_m must be finite".into());
    }
    if f.devices.len() < 3 {
        return bad(format!("{} devices, a map has at least 3", f.devices.len()));
    }
    let mut s = Solution {
        positions: BTreeMap::new(),
        std_m: BTreeMap::new(),
        residuals: BTreeMap::new(),
        rms_residual_m: f.rms_residual_m,
        offsets_m: BTreeMap::new(),
        range_corrections_m: BTreeMap::new(),
    };
    for d in &f.devices {
        let id = DeviceId(d.id);
        let numbers = [
            Some(d.x),
            Some(d.y),
            Some(d.z),
            d.std_m,
            d.offset_m,
            d.offset_std_m,
            d.range_correction_m,
        ];
        if !numbers.iter().flatten().all(|v| v.is_finite()) {
            return bad(format!("device {}: a number is not finite", d.id));
        }
        if s.positions
            .insert(id, Vector3::new(d.x, d.y, d.z))
            .is_some()
        {
            return bad(format!("device {} appears twice", d.id));
        }
        s.std_m.insert(id, d.std_m.unwrap_or(f64::NAN));
        if let Some(o) = d.offset_m {
            s.offsets_m
                .insert(id, (o, d.offset_std_m.unwrap_or(f64::NAN)));
        }
        if let Some(c) = d.range_correction_m {
            s.range_corrections_m.insert(id, c);
        }
    }
    for r in &f.residuals {
        let (a, b) = (DeviceId(r.a), DeviceId(r.b));
        if !r.residual_m.is_finite()
            || !s.positions.contains_key(&a)
            || !s.positions.contains_key(&b)
        {
            return bad(format!(
                "residual {}–{}: unknown device or not finite",
                r.a, r.b
            ));
        }
        s.residuals.insert((a.min(b), a.max(b)), r.residual_m);
    }
    Ok((s, f.t))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn site() -> Name {
        Name::new("home").unwrap()
    }

    fn solution() -> Solution {
        let mut s = Solution {
            positions: BTreeMap::new(),
            std_m: BTreeMap::new(),
            residuals: BTreeMap::new(),
            rms_residual_m: 0.004,
            offsets_m: BTreeMap::new(),
            range_corrections_m: BTreeMap::new(),
        };
        for (i, p) in [[0.4, 0.4], [4.6, 0.4], [4.6, 3.6], [0.4, 3.6]]
            .iter()
            .enumerate()
        {
            let d = DeviceId(u16::try_from(i + 1).unwrap());
            s.positions.insert(d, Vector3::new(p[0], p[1], 0.0));
            s.std_m.insert(d, if i == 0 { f64::NAN } else { 0.01 });
        }
        s.offsets_m.insert(DeviceId(2), (0.045, 0.01));
        s.range_corrections_m.insert(DeviceId(3), -0.021);
        s.residuals.insert((DeviceId(1), DeviceId(2)), 0.002);
        s.residuals.insert((DeviceId(3), DeviceId(4)), -0.001);
        s
    }

    #[test]
    fn a_map_round_trips() {
        let s = solution();
        let text = to_json(&site(), 1234.5, &s);
        let (back, t) = from_json(&site(), &text).unwrap();
        assert_eq!(t, 1234.5);
        assert_eq!(back.positions, s.positions);
        assert_eq!(back.residuals, s.residuals);
        assert_eq!(back.offsets_m, s.offsets_m);
        assert_eq!(back.range_corrections_m, s.range_corrections_m);
        assert!(
            back.std_m[&DeviceId(1)].is_nan(),
            "a frame-fixed device keeps no std"
        );
        assert_eq!(back.std_m[&DeviceId(2)], 0.01);
    }

    #[test]
    fn the_file_is_the_documented_json() {
        let text = to_json(&site(), 10.0, &solution());
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        assert_eq!(v["format"], "cirrus-map");
        assert_eq!(v["v"], 1);
        assert_eq!(v["site"], "home");
        assert_eq!(
            v["devices"][0],
            serde_json::json!({"id": 1, "x": 0.4, "y": 0.4, "z": 0.0, "std_m": null})
        );
        assert_eq!(v["devices"][1]["offset_m"], 0.045);
        assert_eq!(v["devices"][2]["range_correction_m"], -0.021);
        assert_eq!(
            v["residuals"][0],
            serde_json::json!({"a": 1, "b": 2, "residual_m": 0.002})
        );
    }

    #[test]
    fn bad_files_are_refused_with_the_reason() {
        let good = to_json(&site(), 10.0, &solution());
        let other = Name::new("cabin").unwrap();
        assert!(matches!(
            from_json(&other, &good),
            Err(PersistError::Site { .. })
        ));
        let cases = [
            (good.replace("cirrus-map", "cirrus-range-model"), "format"),
            (good.replace("\"v\": 1", "\"v\": 2"), "version"),
            (good.replace("\"x\": 4.6", "\"x\": null"), "not a map file"),
            (good.replace("\"id\": 2", "\"id\": 1"), "twice"),
            (good.replace("\"b\": 2", "\"b\": 9"), "unknown device"),
            (
                good.replace("\"t\": 10.0", "\"t\": 1e999"),
                "not a map file",
            ),
            ("{}".to_string(), "not a map file"),
            (String::new(), "not a map file"),
        ];
        for (text, why) in cases {
            let e = from_json(&site(), &text).unwrap_err().to_string();
            assert!(e.contains(why), "{why}: {e}");
        }
    }

    /// `CIRRUS_FUZZ_CASES` inputs per property (2000 by default).
    fn cases() -> u32 {
        std::env::var("CIRRUS_FUZZ_CASES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(2000)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(cases()))]
        /// Any bytes: an answer, never a panic.
        #[test]
        fn arbitrary_text_never_panics(text in ".*") {
            let _ = from_json(&site(), &text);
        }

        /// A valid file with one character changed: an answer, never a panic.
        #[test]
        fn mutated_files_never_panic(at in 0usize..2000, c in any::<char>()) {
            let mut text: Vec<char> = to_json(&site(), 10.0, &solution()).chars().collect();
            let i = at % text.len();
            text[i] = c;
            let _ = from_json(&site(), &text.into_iter().collect::<String>());
        }
    }
}
