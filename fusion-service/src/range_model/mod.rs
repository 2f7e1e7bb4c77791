//! The range measurement model of thesis P1/P2: a UWB range's error depends on the pose of the
//! tag's antenna relative to the anchor's (the platform's body shadows some directions), and
//! a sparse Gaussian process over the range vector in the tag's frame predicts it — a mean to
//! subtract and a variance that says how far to trust the measurement.
//!
//! - [`kernel`]: the covariance functions (P1 eq. 1.5, P2 eq. 2.7);
//! - [`fitc`]: the sparse pseudo-input GP (FITC), its likelihood with gradient, its posterior;
//! - [`fit`]: maximum-likelihood fitting of all parameters, with offsets per tag–anchor pair;
//! - [`joint`]: calibration without ground truth — the trajectory and the model together,
//!   with odometry as the trajectory's prior (P2 §4);
//! - [`imu`]: the IMU as that prior instead (P2 eq. 2.15–2.16, 2.19–2.20), for a level IMU;
//! - [`data`]: range vectors and measured ranges from captures and tag poses;
//! - [`eval`]: the error's standard deviation before and after correction, by confidence;
//! - [`RangeModel`]: a fitted model ready to correct ranges, saved as JSON.

mod band;
pub mod data;
pub mod eval;
pub mod fit;
pub mod fitc;
pub mod height;
pub mod imu;
pub mod joint;
pub mod kernel;
pub mod newton;

use std::collections::BTreeMap;

use cirrus_protocol::DeviceId;
use serde::{Deserialize, Serialize};

use fit::{Fitted, RangeSample};
use fitc::{Fitc, FitcError, Posterior};
use kernel::{Input, Kernel, KernelKind};

/// `format` of a model file.
pub const FORMAT: &str = "cirrus-range-model";
/// Its version.
pub const VERSION: u32 = 1;

/// Why a model file could not be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RangeModelError {
    /// Reading or writing.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: std::path::PathBuf,
        /// What happened.
        error: std::io::Error,
    },
    /// Not JSON of the expected shape.
    #[error("not a range model: {0}")]
    Json(#[from] serde_json::Error),
    /// The content is inconsistent.
    #[error("{0}")]
    Invalid(String),
    /// The GP could not be set up.
    #[error(transparent)]
    Fitc(#[from] FitcError),
}

/// One tag–anchor pair's offset.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PairOffset {
    /// The tag.
    pub tag: u16,
    /// The anchor.
    pub anchor: u16,
    /// o of eq. 2.11, m: the mean is ‖r‖ − o.
    pub offset: f64,
}

/// An anchor's surveyed attitude, as the anchor-frame kernel (P1 eq. 1.7) was fitted with it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorAttitude {
    /// The anchor.
    pub anchor: u16,
    /// Roll, pitch, yaw, radians, Z-Y-X, in the site's surveyed frame (as a capture header's
    /// `attitude`, docs/capture-format.md).
    pub attitude: [f64; 3],
}

/// How the model was made.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RangeTraining {
    /// Where the poses came from: "truth" (ground truth) or "joint" (estimated with the
    /// model, without ground truth).
    pub poses: String,
    /// The captures.
    pub captures: Vec<String>,
    /// Ranges fitted.
    pub samples: usize,
    /// Negative log-likelihood per range at the optimum.
    pub nll_per_range: f64,
    /// Height of the tags' antennas above the floor the range vectors assumed, m: a filter
    /// must use the same.
    pub tag_height_m: f64,
}

/// The file: everything prediction needs (the GP's parameters and its posterior's α and P).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeModelFile {
    /// [`FORMAT`].
    pub format: String,
    /// [`VERSION`].
    pub version: u32,
    /// The kernel.
    pub kernel: KernelKind,
    /// θ0, θ1, θ2 (and θ3 for `p1-anchor`).
    pub theta: Vec<f64>,
    /// σ², m².
    pub noise: f64,
    /// The pseudo-inputs (M), each of the kernel's dimension (3, or 6 for `p1-anchor`: the
    /// range vector in the tag's frame, then in the anchor's).
    pub pseudo: Vec<Vec<f64>>,
    /// The posterior's weights (M).
    pub alpha: Vec<f64>,
    /// The posterior's K⁻¹ − B⁻¹ (M × M, row-major).
    pub p: Vec<Vec<f64>>,
    /// The offsets.
    pub pairs: Vec<PairOffset>,
    /// The anchors' attitudes (`p1-anchor` only; one for every anchor of `pairs`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub anchors: Vec<AnchorAttitude>,
    /// Provenance.
    pub training: RangeTraining,
}

/// A fitted range model.
#[derive(Debug, Clone, PartialEq)]
pub struct RangeModel {
    post: Posterior,
    offsets: BTreeMap<(DeviceId, DeviceId), f64>,
    /// The anchors' frames (anchor to site), for the anchor-frame kernel.
    frames: BTreeMap<DeviceId, Rotation>,
    file: RangeModelFile,
}

/// A rotation matrix, row-major.
pub type Rotation = [[f64; 3]; 3];

/// A range corrected by the model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correction {
    /// The range the model expects for this range vector, m: ‖r‖ − o + μ(r).
    pub expected_m: f64,
    /// The predicted bias, m: expected − ‖r‖ (subtract it from a measurement).
    pub bias_m: f64,
    /// The measurement's predicted standard deviation, m.
    pub std_m: f64,
}

impl RangeModel {
    /// The model from a fit on `samples`, whose pair indices name `pairs` (tag, anchor); an
    /// anchor-frame model keeps the `attitudes` of its anchors.
    pub fn from_fit(
        fitted: &Fitted,
        samples: &[RangeSample],
        pairs: &[(DeviceId, DeviceId)],
        attitudes: &BTreeMap<DeviceId, [f64; 3]>,
        training: RangeTraining,
    ) -> Result<Self, RangeModelError> {
        let kind = fitted.fitc.kernel.kind;
        let xs: Vec<Input> = samples.iter().map(|s| s.x).collect();
        let r: Vec<f64> = samples
            .iter()
            .map(|s| s.residual(&fitted.offsets))
            .collect();
        let post = fitted.fitc.posterior(&xs, &r)?;
        let file = RangeModelFile {
            format: FORMAT.into(),
            version: VERSION,
            kernel: kind,
            theta: fitted.fitc.kernel.theta[..kind.n_theta()].to_vec(),
            noise: fitted.fitc.noise,
            pseudo: fitted
                .fitc
                .pseudo
                .iter()
                .map(|q| q[..kind.dim()].to_vec())
                .collect(),
            alpha: post.alpha().iter().copied().collect(),
            p: post
                .p()
                .row_iter()
                .map(|row| row.iter().copied().collect())
                .collect(),
            pairs: pairs
                .iter()
                .zip(&fitted.offsets)
                .map(|(&(t, a), &o)| PairOffset {
                    tag: t.0,
                    anchor: a.0,
                    offset: o,
                })
                .collect(),
            anchors: if kind.uses_anchor_frame() {
                let anchors: std::collections::BTreeSet<DeviceId> =
                    pairs.iter().map(|&(_, a)| a).collect();
                anchors
                    .into_iter()
                    .filter_map(|a| {
                        attitudes.get(&a).map(|&attitude| AnchorAttitude {
                            anchor: a.0,
                            attitude,
                        })
                    })
                    .collect()
            } else {
                Vec::new()
            },
            training,
        };
        Self::from_file(file)
    }

    /// A model from its file's content, checked.
    pub fn from_file(file: RangeModelFile) -> Result<Self, RangeModelError> {
        let bad = |m: String| Err(RangeModelError::Invalid(m));
        if file.format != FORMAT {
            return bad(format!("format {:?}, expected {FORMAT:?}", file.format));
        }
        if file.version != VERSION {
            return bad(format!("version {}, expected {VERSION}", file.version));
        }
        let m = file.pseudo.len();
        if m == 0 {
            return bad("no pseudo-inputs".into());
        }
        if file.alpha.len() != m || file.p.len() != m || file.p.iter().any(|row| row.len() != m) {
            return bad(format!(
                "{m} pseudo-inputs but alpha has {} and p is {}×{}",
                file.alpha.len(),
                file.p.len(),
                file.p.first().map_or(0, Vec::len)
            ));
        }
        let kind = file.kernel;
        if file.theta.len() != kind.n_theta() {
            return bad(format!(
                "kernel {kind:?} has {} parameters but theta has {}",
                kind.n_theta(),
                file.theta.len()
            ));
        }
        if let Some(q) = file.pseudo.iter().find(|q| q.len() != kind.dim()) {
            return bad(format!(
                "kernel {kind:?} takes {}-dimensional inputs but a pseudo-input has {}",
                kind.dim(),
                q.len()
            ));
        }
        let finite = file.theta.iter().all(|v| v.is_finite() && *v > 0.0)
            && file.noise.is_finite()
            && file.noise > 0.0
            && file.pseudo.iter().flatten().all(|v| v.is_finite())
            && file.alpha.iter().all(|v| v.is_finite())
            && file.p.iter().flatten().all(|v| v.is_finite())
            && file.pairs.iter().all(|p| p.offset.is_finite())
            && file
                .anchors
                .iter()
                .flat_map(|a| a.attitude)
                .all(f64::is_finite)
            && file.training.tag_height_m.is_finite();
        if !finite {
            return bad("a parameter is not finite (or θ, σ² not positive)".into());
        }
        let mut offsets = BTreeMap::new();
        for p in &file.pairs {
            if offsets
                .insert((DeviceId(p.tag), DeviceId(p.anchor)), p.offset)
                .is_some()
            {
                return bad(format!("pair {}–{} appears twice", p.tag, p.anchor));
            }
        }
        let mut frames = BTreeMap::new();
        if !kind.uses_anchor_frame() && !file.anchors.is_empty() {
            return bad(format!("kernel {kind:?} does not use anchor attitudes"));
        }
        for a in &file.anchors {
            let frame = cirrus_protocol::capture::attitude_matrix(a.attitude);
            if frames.insert(DeviceId(a.anchor), frame).is_some() {
                return bad(format!("anchor {} has two attitudes", a.anchor));
            }
        }
        if kind.uses_anchor_frame() {
            if let Some(p) = file
                .pairs
                .iter()
                .find(|p| !frames.contains_key(&DeviceId(p.anchor)))
            {
                return bad(format!(
                    "kernel {kind:?} needs every anchor's attitude, and anchor {} has none",
                    p.anchor
                ));
            }
        }
        let mut theta = [1.0; 4];
        theta[..kind.n_theta()].copy_from_slice(&file.theta);
        let fitc = Fitc {
            kernel: Kernel { kind, theta },
            noise: file.noise,
            pseudo: file
                .pseudo
                .iter()
                .map(|q| {
                    let mut x = [0.0; 6];
                    x[..q.len()].copy_from_slice(q);
                    x
                })
                .collect(),
        };
        let post = Posterior::from_parts(
            fitc,
            nalgebra::DVector::from_column_slice(&file.alpha),
            nalgebra::DMatrix::from_fn(m, m, |i, j| file.p[i][j]),
        );
        Ok(Self {
            post,
            offsets,
            frames,
            file,
        })
    }

    /// The file's content.
    pub fn file(&self) -> &RangeModelFile {
        &self.file
    }

    /// Whether the model knows the pair (its offset).
    pub fn knows(&self, tag: DeviceId, anchor: DeviceId) -> bool {
        self.offsets.contains_key(&(tag, anchor))
    }

    /// Whether the model was fitted on ranges of `tag`: it describes that tag's body and
    /// antenna, not another's.
    pub fn knows_tag(&self, tag: DeviceId) -> bool {
        self.offsets.keys().any(|&(t, _)| t == tag)
    }

    /// The kernel.
    pub fn kind(&self) -> KernelKind {
        self.file.kernel
    }

    /// The frame (anchor to site) an anchor-frame model knows for `anchor`.
    pub fn anchor_frame(&self, anchor: DeviceId) -> Option<&Rotation> {
        self.frames.get(&anchor)
    }

    /// The correction of a range between `tag` and `anchor` whose GP input is `x`
    /// ([`range_input`]); a pair the model was not fitted on gets no offset.
    pub fn correct(&self, tag: DeviceId, anchor: DeviceId, x: &Input) -> Correction {
        self.correct_with(self.offset(tag, anchor), x)
    }

    fn correct_with(&self, o: f64, x: &Input) -> Correction {
        let (mu, var) = self.post.predict(x);
        let n = norm(x);
        let expected = n - o + mu;
        Correction {
            expected_m: expected,
            bias_m: expected - n,
            std_m: (var + self.post.noise()).sqrt(),
        }
    }

    /// The offset of a pair, m (0 for a pair the model was not fitted on).
    pub fn offset(&self, tag: DeviceId, anchor: DeviceId) -> f64 {
        self.offsets.get(&(tag, anchor)).copied().unwrap_or(0.0)
    }

    /// Each anchor's range offset relative to the anchors' mean, m: what a map of the anchors
    /// can take off their ranges to one another (`MapParams::range_corrections_m`).
    ///
    /// A pair's offset o is −(b_t + b_a): the range reads long by an antenna delay at each end
    /// (plus the pair's mean bias the GP leaves to it). The b are found by least squares with
    /// Σ b_a = 0 (only differences between anchors are known; the tags' delays take the
    /// rest), over the anchors that tags connect to the most others: anchors ranged only by
    /// tags that range none of those have no common constant with them and are left out.
    pub fn anchor_delays(&self) -> BTreeMap<DeviceId, f64> {
        // Connected components of the tag–anchor graph (union–find over both ends' ids,
        // tags and anchors kept apart).
        let nodes: Vec<(bool, DeviceId)> = self
            .offsets
            .keys()
            .flat_map(|&(t, a)| [(true, t), (false, a)])
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect();
        let at = |n: (bool, DeviceId)| nodes.binary_search(&n).unwrap_or(0);
        let mut parent: Vec<usize> = (0..nodes.len()).collect();
        fn root(parent: &mut [usize], mut i: usize) -> usize {
            while parent[i] != i {
                parent[i] = parent[parent[i]];
                i = parent[i];
            }
            i
        }
        for &(t, a) in self.offsets.keys() {
            let (i, j) = (
                root(&mut parent, at((true, t))),
                root(&mut parent, at((false, a))),
            );
            parent[i] = j;
        }
        let mut anchors_in: BTreeMap<usize, usize> = BTreeMap::new();
        for (i, n) in nodes.iter().enumerate() {
            if !n.0 {
                *anchors_in.entry(root(&mut parent, i)).or_default() += 1;
            }
        }
        let Some((&best, _)) = anchors_in
            .iter()
            .max_by_key(|(r, c)| (**c, usize::MAX - **r))
        else {
            return BTreeMap::new();
        };
        let pairs: Vec<(DeviceId, DeviceId, f64)> = self
            .offsets
            .iter()
            .filter(|(&(t, _), _)| root(&mut parent, at((true, t))) == best)
            .map(|(&(t, a), &o)| (t, a, -o))
            .collect();
        // Alternating least squares: each b_a is the mean of (−o − b_t) over its tags and
        // each b_t of (−o − b_a) over its anchors. It converges geometrically (with one tag,
        // or tags that all range every anchor, in one sweep); a home's few tags and anchors
        // need far fewer than these sweeps.
        let mut b_tag: BTreeMap<DeviceId, f64> = pairs.iter().map(|p| (p.0, 0.0)).collect();
        let mut b_anchor: BTreeMap<DeviceId, f64> = pairs.iter().map(|p| (p.1, 0.0)).collect();
        for _ in 0..200 {
            b_anchor = means(pairs.iter().map(|&(t, a, v)| (a, v - b_tag[&t])));
            b_tag = means(pairs.iter().map(|&(t, a, v)| (t, v - b_anchor[&a])));
        }
        #[allow(clippy::cast_precision_loss)] // a count of anchors
        let mean = b_anchor.values().sum::<f64>() / b_anchor.len() as f64;
        b_anchor.into_iter().map(|(a, b)| (a, b - mean)).collect()
    }

    /// Save as JSON.
    pub fn save(&self, path: &std::path::Path) -> Result<(), RangeModelError> {
        let text = serde_json::to_string_pretty(&self.file)?;
        std::fs::write(path, text).map_err(|error| RangeModelError::Io {
            path: path.to_path_buf(),
            error,
        })
    }

    /// Load and check.
    pub fn load(path: &std::path::Path) -> Result<Self, RangeModelError> {
        let text = std::fs::read_to_string(path).map_err(|error| RangeModelError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        Self::from_file(serde_json::from_str(&text)?)
    }
}

/// The mean of the values given for each key.
fn means(items: impl Iterator<Item = (DeviceId, f64)>) -> BTreeMap<DeviceId, f64> {
    let mut sums: BTreeMap<DeviceId, (f64, f64)> = BTreeMap::new();
    for (k, v) in items {
        let e = sums.entry(k).or_default();
        e.0 += v;
        e.1 += 1.0;
    }
    sums.into_iter().map(|(k, (s, n))| (k, s / n)).collect()
}

/// The residual the GP models: a measured range `z` less the mean ‖x‖ − o (eq. 2.11).
pub(crate) fn residual(z: f64, x: &[f64], offset: f64) -> f64 {
    z - (norm(x) - offset)
}

/// ‖x‖ of a range vector's first three entries: the geometric range of a range vector or
/// an [`kernel::Input`].
pub(crate) fn norm(x: &[f64]) -> f64 {
    (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt()
}

/// One tag–anchor pair of a model with the anchor placed: what the tag filter asks of the
/// model for each particle's pose.
#[derive(Debug, Clone, Copy)]
pub struct PairModel<'a> {
    model: &'a RangeModel,
    offset: f64,
    anchor: [f64; 3],
    frame: Option<&'a Rotation>,
    tag_height_m: f64,
}

impl<'a> PairModel<'a> {
    /// The pair `tag`–`anchor` of `model`, the anchor's antenna at `anchor_pos` (x, y, z), the
    /// tag's `tag_height_m` above the floor; `None` when the model is an anchor-frame one that
    /// does not know this anchor's attitude.
    pub fn new(
        model: &'a RangeModel,
        tag: DeviceId,
        anchor: DeviceId,
        anchor_pos: [f64; 3],
        tag_height_m: f64,
    ) -> Option<Self> {
        let frame = model.anchor_frame(anchor);
        if model.kind().uses_anchor_frame() && frame.is_none() {
            return None;
        }
        Some(Self {
            model,
            offset: model.offset(tag, anchor),
            anchor: anchor_pos,
            frame,
            tag_height_m,
        })
    }
}

impl crate::tag_tracker::RangeExpectation for PairModel<'_> {
    fn expect(&self, pose: [f64; 3], raised_m: f64) -> (f64, f64) {
        let c = self.model.correct_with(
            self.offset,
            &range_input(pose, self.tag_height_m + raised_m, self.anchor, self.frame),
        );
        (c.expected_m, c.std_m)
    }
}

/// The range vector from a tag at `pose` (x, y, heading) with its antenna `tag_height_m` above
/// the floor to an anchor at `anchor` (x, y, z), in the tag's frame (x forward, y left, z up).
pub fn range_vector(pose: [f64; 3], tag_height_m: f64, anchor: [f64; 3]) -> [f64; 3] {
    let (dx, dy) = (anchor[0] - pose[0], anchor[1] - pose[1]);
    let (s, c) = pose[2].sin_cos();
    [c * dx + s * dy, -s * dx + c * dy, anchor[2] - tag_height_m]
}

/// The same vector in the frame of an anchor whose `frame` takes its coordinates to the
/// site's: Rᵀ(p_anchor − p_tag).
pub fn in_anchor_frame(
    pose: [f64; 3],
    tag_height_m: f64,
    anchor: [f64; 3],
    frame: &Rotation,
) -> [f64; 3] {
    let v = [
        anchor[0] - pose[0],
        anchor[1] - pose[1],
        anchor[2] - tag_height_m,
    ];
    [0, 1, 2].map(|j| frame[0][j] * v[0] + frame[1][j] * v[1] + frame[2][j] * v[2])
}

/// The GP input of a range: [`range_vector`], then [`in_anchor_frame`] when the anchor's
/// `frame` is known (zeros otherwise, which only the tag-frame kernels accept).
pub fn range_input(
    pose: [f64; 3],
    tag_height_m: f64,
    anchor: [f64; 3],
    frame: Option<&Rotation>,
) -> Input {
    let r = range_vector(pose, tag_height_m, anchor);
    let a = frame.map_or([0.0; 3], |f| in_anchor_frame(pose, tag_height_m, anchor, f));
    [r[0], r[1], r[2], a[0], a[1], a[2]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_range_vector_is_in_the_tag_frame() {
        // Facing +y at (1, 1), an anchor at (1, 3) 0.9 m up is 2 m ahead and 0.8 m above a
        // 0.1 m antenna; one at (3, 1) is 2 m to the right (−y in the tag's frame).
        let r = range_vector(
            [1.0, 1.0, std::f64::consts::FRAC_PI_2],
            0.1,
            [1.0, 3.0, 0.9],
        );
        assert!((r[0] - 2.0).abs() < 1e-12 && r[1].abs() < 1e-12 && (r[2] - 0.8).abs() < 1e-12);
        let r = range_vector(
            [1.0, 1.0, std::f64::consts::FRAC_PI_2],
            0.1,
            [3.0, 1.0, 0.9],
        );
        assert!(r[0].abs() < 1e-12 && (r[1] + 2.0).abs() < 1e-12);
    }

    #[test]
    fn the_range_vector_in_an_anchors_frame() {
        // An anchor at (3, 1, 0.9) facing −x (yaw 180°) has a tag at (1, 1), its antenna at
        // 0.1 m, straight ahead and 0.8 m below; the vector from the tag to the anchor,
        // (2, 0, 0.8) in the site's frame, is (−2, 0, 0.8) in the anchor's.
        let v = |att: [f64; 3]| {
            let f = cirrus_protocol::capture::attitude_matrix(att);
            in_anchor_frame([1.0, 1.0, 0.3], 0.1, [3.0, 1.0, 0.9], &f)
        };
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        let pi = std::f64::consts::PI;
        assert!(
            close(v([0.0, 0.0, pi]), [-2.0, 0.0, 0.8]),
            "{:?}",
            v([0.0, 0.0, pi])
        );
        // Level and facing +x: the site's own axes.
        assert!(close(v([0.0; 3]), [2.0, 0.0, 0.8]));
        // The tag's heading does not enter; its range is the same in either frame.
        let x = range_input(
            [1.0, 1.0, 2.0],
            0.1,
            [3.0, 1.0, 0.9],
            Some(&cirrus_protocol::capture::attitude_matrix([0.3, -0.2, 1.0])),
        );
        assert!((norm(&x) - norm(&x[3..])).abs() < 1e-12);
        assert_eq!(
            range_input([1.0, 1.0, 2.0], 0.1, [3.0, 1.0, 0.9], None)[3..],
            [0.0; 3]
        );
    }

    fn anchor_file() -> RangeModelFile {
        RangeModelFile {
            kernel: KernelKind::P1Anchor,
            theta: vec![0.01, 0.5, 2.0, 0.7],
            pseudo: vec![
                vec![1.0, 0.0, 0.8, -1.0, 0.0, -0.8],
                vec![0.0, 2.0, 0.8, 0.5, 1.9, -0.8],
            ],
            anchors: vec![AnchorAttitude {
                anchor: 1,
                attitude: [0.0, 0.0, 1.0],
            }],
            ..small_file()
        }
    }

    #[test]
    fn an_anchor_frame_model_keeps_its_anchors_attitudes_and_needs_them() {
        let f = anchor_file();
        let m = RangeModel::from_file(f.clone()).unwrap();
        let text = serde_json::to_string(m.file()).unwrap();
        assert!(text.contains("\"kernel\":\"p1-anchor\""), "{text}");
        assert_eq!(
            RangeModel::from_file(serde_json::from_str(&text).unwrap()).unwrap(),
            m
        );
        let frame = m.anchor_frame(DeviceId(1)).unwrap();
        assert_eq!(
            *frame,
            cirrus_protocol::capture::attitude_matrix([0.0, 0.0, 1.0])
        );
        // The tag filter's pair: known anchor yes, another anchor no (its range stays
        // geometric), and the tag-frame models need no attitude.
        assert!(PairModel::new(&m, DeviceId(9), DeviceId(1), [3.0, 1.0, 0.9], 0.1).is_some());
        assert!(PairModel::new(&m, DeviceId(9), DeviceId(2), [3.0, 1.0, 0.9], 0.1).is_none());
        let plain = RangeModel::from_file(small_file()).unwrap();
        assert!(PairModel::new(&plain, DeviceId(9), DeviceId(2), [3.0, 1.0, 0.9], 0.1).is_some());
        // A tag raised by 0.4 m is the pair set up 0.4 m higher, for both kinds of kernel:
        // the range vector's z (and the anchor frame's vector) follow the antenna.
        use crate::tag_tracker::RangeExpectation;
        for model in [&m, &plain] {
            let low = PairModel::new(model, DeviceId(9), DeviceId(1), [3.0, 1.0, 2.2], 0.6);
            let high = PairModel::new(model, DeviceId(9), DeviceId(1), [3.0, 1.0, 2.2], 1.0);
            let (low, high) = (low.unwrap(), high.unwrap());
            let pose = [1.0, 1.5, 0.4];
            assert_eq!(low.expect(pose, 0.4), high.expect(pose, 0.0));
            assert_ne!(low.expect(pose, 0.0), high.expect(pose, 0.0));
        }
        for (what, broken) in [
            (
                "θ3 missing",
                RangeModelFile {
                    theta: vec![0.01, 0.5, 2.0],
                    ..f.clone()
                },
            ),
            (
                "3-D pseudo-inputs",
                RangeModelFile {
                    pseudo: small_file().pseudo,
                    ..f.clone()
                },
            ),
            (
                "no attitude for the pair's anchor",
                RangeModelFile {
                    anchors: Vec::new(),
                    ..f.clone()
                },
            ),
            (
                "an attitude twice",
                RangeModelFile {
                    anchors: vec![f.anchors[0], f.anchors[0]],
                    ..f.clone()
                },
            ),
            (
                "attitudes for a tag-frame kernel",
                RangeModelFile {
                    anchors: f.anchors.clone(),
                    ..small_file()
                },
            ),
            (
                "6-D pseudo-inputs for a tag-frame kernel",
                RangeModelFile {
                    pseudo: f.pseudo.clone(),
                    ..small_file()
                },
            ),
        ] {
            assert!(
                matches!(
                    RangeModel::from_file(broken),
                    Err(RangeModelError::Invalid(_))
                ),
                "{what}"
            );
        }
    }

    fn small_file() -> RangeModelFile {
        RangeModelFile {
            format: FORMAT.into(),
            version: VERSION,
            kernel: KernelKind::P2,
            theta: vec![0.01, 0.5, 2.0],
            noise: 0.001,
            pseudo: vec![vec![1.0, 0.0, 0.8], vec![0.0, 2.0, 0.8]],
            alpha: vec![0.1, -0.2],
            p: vec![vec![1.0, 0.1], vec![0.1, 1.0]],
            pairs: vec![PairOffset {
                tag: 9,
                anchor: 1,
                offset: 0.05,
            }],
            anchors: Vec::new(),
            training: RangeTraining::default(),
        }
    }

    #[test]
    fn the_anchors_relative_delays_come_from_the_pair_offsets() {
        // Two tags sharing anchors 2 and 3, each pair's offset −(b_t + b_a); a third tag
        // ranged only anchor 7, which no other tag links to the rest.
        let b_anchor = [(1, 0.04), (2, -0.01), (3, 0.02), (4, -0.03)];
        let b_tag = [(9, 0.05), (10, -0.02)];
        let mut pairs = Vec::new();
        for (t, bt) in b_tag {
            for &(a, ba) in &b_anchor {
                if (t, a) != (9, 4) && (t, a) != (10, 1) {
                    pairs.push(PairOffset {
                        tag: t,
                        anchor: a,
                        offset: -(bt + ba),
                    });
                }
            }
        }
        pairs.push(PairOffset {
            tag: 11,
            anchor: 7,
            offset: 0.3,
        });
        let m = RangeModel::from_file(RangeModelFile {
            pairs,
            ..small_file()
        })
        .unwrap();
        let got = m.anchor_delays();
        // Known up to one constant: the anchors' mean (0.005) is taken off.
        let want: BTreeMap<DeviceId, f64> = b_anchor
            .iter()
            .map(|&(a, b)| (DeviceId(a), b - 0.005))
            .collect();
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>()
        );
        for (a, w) in &want {
            assert!(
                (got[a] - w).abs() < 1e-9,
                "anchor {}: {} for {w}",
                a.0,
                got[a]
            );
        }
        // One tag: its offsets, centred.
        let one = RangeModel::from_file(small_file()).unwrap();
        assert_eq!(one.anchor_delays(), BTreeMap::from([(DeviceId(1), 0.0)]));
    }

    #[test]
    fn a_model_file_round_trips_and_inconsistent_ones_are_refused() {
        let f = small_file();
        let m = RangeModel::from_file(f.clone()).unwrap();
        let text = serde_json::to_string(m.file()).unwrap();
        let back = RangeModel::from_file(serde_json::from_str(&text).unwrap()).unwrap();
        assert_eq!(back, m);
        // The offset applies to its pair only; far from every pseudo-input the bias is −o and
        // the variance is θ0 + σ².
        let far = [-30.0, -30.0, 0.8, 0.0, 0.0, 0.0];
        let c = m.correct(DeviceId(9), DeviceId(1), &far);
        assert!((c.bias_m + 0.05).abs() < 1e-6, "{c:?}");
        assert!((c.std_m - (0.01f64 + 0.001).sqrt()).abs() < 1e-6, "{c:?}");
        assert!(m.correct(DeviceId(9), DeviceId(2), &far).bias_m.abs() < 1e-6);
        // It knows the tag it was fitted on, and no other.
        assert!(m.knows_tag(DeviceId(9)) && !m.knows_tag(DeviceId(1)));
        for (what, broken) in [
            (
                "alpha",
                RangeModelFile {
                    alpha: vec![0.1],
                    ..f.clone()
                },
            ),
            (
                "p",
                RangeModelFile {
                    p: vec![vec![1.0, 0.0]],
                    ..f.clone()
                },
            ),
            (
                "theta",
                RangeModelFile {
                    theta: vec![0.0, 1.0, 1.0],
                    ..f.clone()
                },
            ),
            (
                "version",
                RangeModelFile {
                    version: 2,
                    ..f.clone()
                },
            ),
            (
                "pairs",
                RangeModelFile {
                    pairs: vec![f.pairs[0], f.pairs[0]],
                    ..f.clone()
                },
            ),
        ] {
            assert!(
                matches!(
                    RangeModel::from_file(broken),
                    Err(RangeModelError::Invalid(_))
                ),
                "{what}"
            );
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(2000))]
        /// Any text, and any small mutation of a valid file (of either kind of kernel): a model
        /// or an error, no panic.
        #[test]
        fn any_model_text_is_loaded_or_refused(
            text in "\\PC{0,200}",
            at in 0usize..600,
            with in "[-0-9.e\\]\\[,{}\":a-z]{0,3}",
            anchor_kernel in proptest::bool::ANY,
        ) {
            if let Ok(f) = serde_json::from_str::<RangeModelFile>(&text) {
                let _ = RangeModel::from_file(f);
            }
            let file = if anchor_kernel { anchor_file() } else { small_file() };
            let good = serde_json::to_string(&file).unwrap();
            let cut = at.min(good.len());
            if good.is_char_boundary(cut) {
                let mutated = format!("{}{}{}", &good[..cut], with, &good[cut..]);
                if let Ok(f) = serde_json::from_str::<RangeModelFile>(&mutated) {
                    if let Ok(m) = RangeModel::from_file(f) {
                        let c = m.correct(DeviceId(9), DeviceId(1), &[1.0, 1.0, 0.8, 1.0, -1.0, -0.8]);
                        proptest::prop_assert!(c.expected_m.is_finite() && c.std_m.is_finite());
                        if let Some(p) = PairModel::new(&m, DeviceId(9), DeviceId(1), [3.0, 1.0, 0.9], 0.1) {
                            use crate::tag_tracker::RangeExpectation;
                            let (e, sd) = p.expect([1.0, 1.0, 0.3], 0.2);
                            proptest::prop_assert!(e.is_finite() && sd.is_finite());
                        }
                    }
                }
            }
        }
    }
}
