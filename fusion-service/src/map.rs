//! Self-localization: where the radios are, from the ranges they measure to each other.
//!
//! 1. **Robust per-pair statistics**: the last `window` ranges of each pair; samples farther
//!    than `outlier_mads` robust standard deviations (1.4826·MAD) from the median are dropped
//!    (NLOS, multipath, bad exchanges); the pair's distance is the inliers' mean and its
//!    uncertainty their standard error (plus a floor for model error).
//! 2. **Start**: classical multidimensional scaling of the distance matrix (double-centred
//!    squared distances, top eigenvectors), missing pairs filled by shortest paths.
//! 3. **Refinement**: weighted nonlinear least squares on ‖xₐ − x_b‖ − d_ab (Levenberg–Marquardt,
//!    the `levenberg-marquardt` crate), with Huber weights re-estimated a few times so that a
//!    pair that still disagrees cannot pull the map.
//! 4. **Frame**: by default a canonical one — the lowest id at the origin, the second on +x, the
//!    third on the +y side; or an origin and x-axis device from config; or a best rigid fit
//!    (rotation, translation and, if needed, reflection) onto surveyed positions.
//! 5. **Report**: residual per pair, RMS residual, per-device 1-σ position uncertainty from the
//!    weighted Jacobian.
//!
//! Pure: ranges in, a solution out; no clock, no I/O.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use cirrus_protocol::DeviceId;
use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Owned, SymmetricEigen, Vector3};

/// Planar or spatial map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dims {
    /// x, y: ranges are taken as planar distances (radios at one height).
    Two,
    /// x, y, z.
    Three,
}

impl Dims {
    fn n(self) -> usize {
        match self {
            Dims::Two => 2,
            Dims::Three => 3,
        }
    }
}

/// How the map is placed in space.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    /// Lowest id at the origin, second lowest on +x, third on +y (+z: fourth above the plane).
    Canonical,
    /// `origin` at the origin, `x_axis` on +x, the remaining devices' mean on +y.
    Anchored {
        /// The device at the origin.
        origin: DeviceId,
        /// The device on the +x axis.
        x_axis: DeviceId,
    },
    /// Best rigid fit onto surveyed positions of some devices (at least 3, not collinear).
    Surveyed(BTreeMap<DeviceId, [f64; 3]>),
}

/// Parameters; `Default` is what the service uses.
#[derive(Debug, Clone, PartialEq)]
pub struct MapParams {
    /// Planar or spatial.
    pub dims: Dims,
    /// Ranges kept per pair.
    pub window: usize,
    /// A pair enters the map with at least this many ranges.
    pub min_samples: usize,
    /// Samples beyond this many robust standard deviations from the pair's median are outliers.
    pub outlier_mads: f64,
    /// Uncertainty floor of a pair's distance, metres (model error: antenna offsets, heights).
    pub floor_m: f64,
    /// Huber threshold in units of a pair's uncertainty.
    pub huber_k: f64,
    /// Where the map is placed.
    pub reference: Reference,
    /// Estimate each device's range offset b (an uncalibrated antenna delay makes every range
    /// of device i read bᵢ too long: r_ab = ‖x_a − x_b‖ + b_a + b_b) jointly with the
    /// positions, under a zero-mean Gaussian prior of this standard deviation, m; `None`: the
    /// offsets are taken as zero (calibrated radios).
    pub offset_prior_m: Option<f64>,
    /// With offsets estimated and a surveyed reference, the surveyed positions enter the fit as
    /// measurements of this standard deviation, m: with few devices they are what separates
    /// the offsets from the geometry.
    pub survey_std_m: f64,
    /// Known range offsets per device, m, subtracted from its ranges before the fit (r_ab −
    /// c_a − c_b): the relative antenna delays a calibrated range model found
    /// ([`RangeModel::anchor_delays`](crate::range_model::RangeModel::anchor_delays)). They
    /// are known only up to one constant shared by all, so they are used only when every
    /// located device has one; otherwise none is.
    pub range_corrections_m: BTreeMap<DeviceId, f64>,
}

impl Default for MapParams {
    fn default() -> Self {
        Self {
            dims: Dims::Two,
            window: 200,
            min_samples: 5,
            outlier_mads: 3.0,
            floor_m: 0.01,
            huber_k: 3.0,
            reference: Reference::Canonical,
            offset_prior_m: None,
            survey_std_m: 0.02,
            range_corrections_m: BTreeMap::new(),
        }
    }
}

/// The robust distance of one pair.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PairEstimate {
    /// Distance, metres.
    pub distance_m: f64,
    /// Its standard uncertainty, metres.
    pub std_m: f64,
    /// Inlier samples used.
    pub inliers: usize,
    /// Samples dropped as outliers.
    pub outliers: usize,
}

/// A located network.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// Positions, metres (z = 0 in a planar map).
    pub positions: BTreeMap<DeviceId, Vector3<f64>>,
    /// 1-σ position uncertainty per device, metres.
    pub std_m: BTreeMap<DeviceId, f64>,
    /// Fitted minus measured distance per pair (offsets included; measured less the range
    /// corrections), metres.
    pub residuals: BTreeMap<(DeviceId, DeviceId), f64>,
    /// Per device, its estimated range offset and that estimate's 1-σ uncertainty, metres;
    /// empty unless `MapParams::offset_prior_m` is set.
    pub offsets_m: BTreeMap<DeviceId, (f64, f64)>,
    /// RMS of the residuals, metres.
    pub rms_residual_m: f64,
    /// The range corrections applied per device, metres: `MapParams::range_corrections_m`
    /// when every located device had one, else empty.
    pub range_corrections_m: BTreeMap<DeviceId, f64>,
}

/// Why no map can be made yet.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum MapError {
    /// Fewer devices with enough ranges than the dimension needs (3 for 2-D, 4 for 3-D).
    #[error("{have} devices with enough ranges; a {dims}-D map needs at least {need}")]
    TooFewDevices {
        /// Devices usable.
        have: usize,
        /// Devices needed.
        need: usize,
        /// 2 or 3.
        dims: usize,
    },
    /// The ranges do not connect all devices into one network.
    #[error("the ranged pairs do not connect every device")]
    Disconnected,
    /// Too few ranged pairs to fix the devices' relative positions (a chain or a tree of
    /// pairs can flex, a device ranged with only k others can be mirrored): a k-D map of n
    /// devices needs k·n − k(k+1)/2 pairs at least and k + 1 neighbours for each device
    /// (all pairs of k + 1 devices).
    #[error("{have} ranged pairs among {devices} devices; at least {need} are needed to fix them")]
    TooFewPairs {
        /// Pairs usable.
        have: usize,
        /// Devices they connect.
        devices: usize,
        /// Pairs needed.
        need: usize,
    },
    /// The geometry does not fix the map (devices collinear, or coplanar in 3-D).
    #[error("the devices are collinear (or coplanar in 3-D): the map is not determined")]
    Degenerate,
    /// A reference device of the configuration has no position in the map.
    #[error("reference device {0} is not in the map")]
    MissingReference(DeviceId),
}

/// How many devices the pairs involve.
fn devices(est: &BTreeMap<(DeviceId, DeviceId), PairEstimate>) -> usize {
    est.keys()
        .flat_map(|&(a, b)| [a, b])
        .collect::<BTreeSet<_>>()
        .len()
}

/// Whether the pairs connect all their devices (true for none).
fn connected(est: &BTreeMap<(DeviceId, DeviceId), PairEstimate>) -> bool {
    let Some(&(first, _)) = est.keys().next() else {
        return true;
    };
    let mut seen = BTreeSet::from([first]);
    let mut todo = vec![first];
    while let Some(d) = todo.pop() {
        for &(a, b) in est.keys() {
            let other = match (a == d, b == d) {
                (true, _) => b,
                (_, true) => a,
                _ => continue,
            };
            if seen.insert(other) {
                todo.push(other);
            }
        }
    }
    seen.len() == devices(est)
}

/// Drop the pairs of devices ranged with fewer than `min` others, repeatedly.
fn prune(est: &mut BTreeMap<(DeviceId, DeviceId), PairEstimate>, min: usize) {
    loop {
        let mut degree: BTreeMap<DeviceId, usize> = BTreeMap::new();
        for &(a, b) in est.keys() {
            *degree.entry(a).or_default() += 1;
            *degree.entry(b).or_default() += 1;
        }
        let before = est.len();
        est.retain(|(a, b), _| degree[a] >= min && degree[b] >= min);
        if est.len() == before {
            break;
        }
    }
}

/// The self-localization state: per-pair ranges and the latest solution.
#[derive(Debug, Clone)]
pub struct NetworkMap {
    p: MapParams,
    pairs: BTreeMap<(DeviceId, DeviceId), VecDeque<f64>>,
}

fn key(a: DeviceId, b: DeviceId) -> (DeviceId, DeviceId) {
    if a < b {
        (a, b)
    } else {
        (b, a)
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

impl NetworkMap {
    /// An empty map.
    pub fn new(params: MapParams) -> Self {
        Self {
            p: params,
            pairs: BTreeMap::new(),
        }
    }

    /// Add a range between `a` and `b` (either direction); non-finite or negative ranges and
    /// self-ranges are ignored.
    pub fn add_range(&mut self, a: DeviceId, b: DeviceId, range_m: f64) {
        if a == b || !range_m.is_finite() || range_m < 0.0 {
            return;
        }
        let q = self.pairs.entry(key(a, b)).or_default();
        if q.len() == self.p.window {
            q.pop_front();
        }
        q.push_back(range_m);
    }

    /// Forget a device (it left the network).
    pub fn remove_device(&mut self, d: DeviceId) {
        self.pairs.retain(|&(a, b), _| a != d && b != d);
    }

    /// The robust estimate of one pair, once it has enough ranges.
    pub fn pair(&self, a: DeviceId, b: DeviceId) -> Option<PairEstimate> {
        let q = self.pairs.get(&key(a, b))?;
        if q.len() < self.p.min_samples {
            return None;
        }
        let mut v: Vec<f64> = q.iter().copied().collect();
        let med = median(&mut v);
        let mut dev: Vec<f64> = v.iter().map(|x| (x - med).abs()).collect();
        let sigma = 1.4826 * median(&mut dev);
        let limit = self.p.outlier_mads * sigma.max(1e-4);
        let inl: Vec<f64> = v
            .iter()
            .copied()
            .filter(|x| (x - med).abs() <= limit)
            .collect();
        let n = inl.len() as f64;
        let mean = inl.iter().sum::<f64>() / n;
        let var = if inl.len() > 1 {
            inl.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)
        } else {
            0.0
        };
        let std_m = (var / n + self.p.floor_m * self.p.floor_m).sqrt();
        Some(PairEstimate {
            distance_m: mean,
            std_m,
            inliers: inl.len(),
            outliers: v.len() - inl.len(),
        })
    }

    /// Locate every device that has enough ranges.
    pub fn solve(&self) -> Result<Solution, MapError> {
        let k = self.p.dims.n();
        let mut est: BTreeMap<(DeviceId, DeviceId), PairEstimate> = BTreeMap::new();
        for &(a, b) in self.pairs.keys() {
            if let Some(e) = self.pair(a, b) {
                est.insert((a, b), e);
            }
        }
        let all = est
            .keys()
            .flat_map(|&(a, b)| [a, b])
            .collect::<BTreeSet<_>>()
            .len();
        if all < k + 1 {
            return Err(MapError::TooFewDevices {
                have: all,
                need: k + 1,
                dims: k,
            });
        }
        let pairs_before = est.len();
        // A device ranged with fewer than k others could be anywhere on a circle (a sphere);
        // one ranged with exactly k others has a mirror image across the line (plane) through
        // them, which fits its ranges as well: leave such devices out, and the devices that
        // then have too few, until none is left to drop. The one exception is the simplex —
        // k + 1 devices all ranged with each other (a triangle in 2-D) — which is fixed up to
        // a reflection of the whole map. (k + 1 neighbours each and Laman's count are
        // necessary for a unique map, not sufficient: two rigid groups sharing only k devices
        // can still fold; a home's radios, ranging all they hear, rarely form that.)
        let simplex = est.clone();
        prune(&mut est, k + 1);
        if devices(&est) < k + 2 {
            est = simplex;
            prune(&mut est, k);
            if !connected(&est) {
                return Err(MapError::Disconnected);
            }
            if devices(&est) != k + 1 || est.len() != (k + 1) * k / 2 {
                est.clear();
            }
        }
        let ids: Vec<DeviceId> = est
            .keys()
            .flat_map(|&(a, b)| [a, b])
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        let n = ids.len();
        // Laman's count: k·n − k(k+1)/2 independent distances fix n points in k dimensions.
        let laman = |n: usize| k * n - k * (k + 1) / 2;
        // What n devices need at least: the simplex's pairs, or Laman's count and k + 1
        // neighbours each.
        let need = |n: usize| {
            if n <= k + 1 {
                n * (n - 1) / 2
            } else {
                laman(n).max((n * (k + 1)).div_ceil(2))
            }
        };
        if n < k + 1 {
            return Err(MapError::TooFewPairs {
                have: pairs_before,
                devices: all,
                need: need(all),
            });
        }
        // Known range offsets, all or none: they share an unknown constant.
        let known = &self.p.range_corrections_m;
        let corrections: BTreeMap<DeviceId, f64> =
            if !known.is_empty() && ids.iter().all(|d| known.contains_key(d)) {
                ids.iter().map(|d| (*d, known[d])).collect()
            } else {
                BTreeMap::new()
            };
        if !corrections.is_empty() {
            for (&(a, b), e) in &mut est {
                e.distance_m -= corrections[&a] + corrections[&b];
            }
        }
        let index: BTreeMap<DeviceId, usize> =
            ids.iter().enumerate().map(|(i, &d)| (d, i)).collect();
        // Distances, missing ones by shortest path (Floyd–Warshall) for the start only.
        let mut d = DMatrix::from_element(n, n, f64::INFINITY);
        for i in 0..n {
            d[(i, i)] = 0.0;
        }
        for (&(a, b), e) in &est {
            let (i, j) = (index[&a], index[&b]);
            d[(i, j)] = e.distance_m;
            d[(j, i)] = e.distance_m;
        }
        for m in 0..n {
            for i in 0..n {
                for j in 0..n {
                    let via = d[(i, m)] + d[(m, j)];
                    if via < d[(i, j)] {
                        d[(i, j)] = via;
                    }
                }
            }
        }
        if d.iter().any(|v| !v.is_finite()) {
            return Err(MapError::Disconnected);
        }
        if est.len() < laman(n) {
            return Err(MapError::TooFewPairs {
                have: est.len(),
                devices: n,
                need: need(n),
            });
        }
        let x0 = classical_mds(&d, k).ok_or(MapError::Degenerate)?;
        let pairs: Vec<(usize, usize, f64, f64)> = est
            .iter()
            .map(|(&(a, b), e)| (index[&a], index[&b], e.distance_m, e.std_m))
            .collect();
        let survey = match &self.p.reference {
            Reference::Surveyed(known) => surveyed_indices(known, &ids, k),
            Reference::Canonical | Reference::Anchored { .. } => Vec::new(),
        };
        let survey = if survey.len() >= 3 {
            survey
        } else {
            Vec::new()
        };
        let ctx = Context {
            ids: &ids,
            index: &index,
            est: &est,
            pairs: &pairs,
            survey: &survey,
        };
        let plain = Fit {
            k,
            n,
            offset_prior_m: None,
            survey: &[],
            survey_std_m: self.p.survey_std_m,
        };
        let (mut solution, chi2_plain) = self.refine(&ctx, &plain, x0.clone())?;
        solution.range_corrections_m = corrections.clone();
        let Some(prior) = self.p.offset_prior_m else {
            return Ok(solution);
        };
        // With offsets: surveyed positions are measurements, so the fit runs in their frame,
        // from the start moved onto them.
        let mut x = x0;
        if !survey.is_empty() {
            let mut start = positions(&x, n, k);
            rigid_fit(&mut start, &survey);
            for (i, p) in start.iter().enumerate() {
                for c in 0..k {
                    x[i * k + c] = p[c];
                }
            }
        }
        let with = Fit {
            k,
            n,
            offset_prior_m: Some(prior),
            survey: &survey,
            survey_std_m: self.p.survey_std_m,
        };
        let (mut offset, chi2_offset) =
            self.refine(&ctx, &with, x.resize_vertically(n * k + n, 0.0))?;
        offset.range_corrections_m = corrections;
        // The offsets are used only when the ranges and the survey call for them: n more
        // parameters must lower the misfit by more than χ²(n) would by chance (its 99.9 %
        // point, ≈ n + 3√(2n) + 3). Otherwise they would soak up what bodies and noise do to
        // the ranges, and a radio in a corner, ranged only from one side, would trade its
        // offset against its distance from the others.
        // And only when the data, not the prior, determine each of them: a posterior standard
        // deviation below half the prior's.
        let nf = n as f64;
        let threshold = nf + 3.0 * (2.0 * nf).sqrt() + 3.0;
        let determined = offset
            .offsets_m
            .values()
            .all(|&(_, sd)| sd.is_finite() && sd < 0.5 * prior);
        Ok(if determined && chi2_plain - chi2_offset > threshold {
            offset
        } else {
            solution
        })
    }

    /// Levenberg–Marquardt with Huber re-weighting from `x`, then the frame, the residuals and
    /// the uncertainties; with the misfit: Σ Huber loss of the pairs' residuals in units of
    /// their uncertainty, plus Σ ‖xᵢ − sᵢ‖²/σ_s² of the surveyed devices after the frame.
    fn refine(
        &self,
        ctx: &Context<'_>,
        fit: &Fit<'_>,
        mut x: DVector<f64>,
    ) -> Result<(Solution, f64), MapError> {
        let (n, k) = (fit.n, fit.k);
        let pairs = ctx.pairs;
        let huber = self.p.huber_k;
        let mut robust = vec![1.0; pairs.len()];
        for _ in 0..4 {
            let problem = Problem {
                pairs,
                robust: &robust,
                fit,
                x: x.clone(),
            };
            let (solved, _report) = LevenbergMarquardt::new().minimize(problem);
            x = solved.x;
            for (w, &(i, j, dist, std)) in robust.iter_mut().zip(pairs) {
                let r = (fit.range(&x, i, j) - dist) / std;
                *w = if r.abs() <= huber {
                    1.0
                } else {
                    huber / r.abs()
                };
            }
        }
        // Uncertainty from the weighted Jacobian at the solution (pseudo-inverse: without a
        // survey in the fit the map's position and orientation are free).
        let problem = Problem {
            pairs,
            robust: &robust,
            fit,
            x: x.clone(),
        };
        let cov = problem.jacobian().map(|j| {
            let jtj = j.transpose() * &j;
            let m = jtj.nrows();
            jtj.pseudo_inverse(1e-9)
                .unwrap_or_else(|_| DMatrix::zeros(m, m))
        });
        let std: Option<Vec<f64>> = cov.as_ref().map(|cov| {
            (0..n)
                .map(|i| {
                    (0..k)
                        .map(|c| cov[(i * k + c, i * k + c)].max(0.0))
                        .sum::<f64>()
                        .sqrt()
                })
                .collect()
        });
        let offsets_m: BTreeMap<DeviceId, (f64, f64)> = if fit.offset_prior_m.is_some() {
            ctx.ids
                .iter()
                .enumerate()
                .map(|(i, &dev)| {
                    let sd = cov
                        .as_ref()
                        .map_or(f64::NAN, |c| c[(n * k + i, n * k + i)].max(0.0).sqrt());
                    (dev, (x[n * k + i], sd))
                })
                .collect()
        } else {
            BTreeMap::new()
        };
        let mut pos = positions(&x, n, k);
        place(&mut pos, ctx.ids, &self.p.reference, k)?;
        let mut residuals = BTreeMap::new();
        let mut ss = 0.0;
        let mut chi2 = 0.0;
        for (&(a, b), e) in ctx.est {
            let offset = |dev: DeviceId| offsets_m.get(&dev).map_or(0.0, |o| o.0);
            let r = (pos[ctx.index[&a]] - pos[ctx.index[&b]]).norm() + offset(a) + offset(b)
                - e.distance_m;
            ss += r * r;
            let u = (r / e.std_m).abs();
            chi2 += if u <= huber {
                u * u
            } else {
                2.0 * huber * u - huber * huber
            };
            residuals.insert((a, b), r);
        }
        for (i, p) in ctx.survey {
            chi2 += (pos[*i] - p).norm_squared() / self.p.survey_std_m.powi(2);
        }
        let solution = Solution {
            positions: ctx.ids.iter().zip(&pos).map(|(&d, p)| (d, *p)).collect(),
            std_m: ctx
                .ids
                .iter()
                .enumerate()
                .map(|(i, &d)| (d, std.as_ref().map_or(f64::NAN, |s| s[i])))
                .collect(),
            rms_residual_m: (ss / ctx.est.len() as f64).sqrt(),
            residuals,
            offsets_m,
            range_corrections_m: BTreeMap::new(),
        };
        Ok((solution, chi2))
    }
}

fn distance(x: &DVector<f64>, i: usize, j: usize, k: usize) -> f64 {
    (0..k)
        .map(|c| (x[i * k + c] - x[j * k + c]).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// Classical MDS: coordinates (n·k, row-major by device) whose distances best match `d`.
fn classical_mds(d: &DMatrix<f64>, k: usize) -> Option<DVector<f64>> {
    let n = d.nrows();
    let d2 = d.map(|v| v * v);
    let j = DMatrix::identity(n, n) - DMatrix::from_element(n, n, 1.0 / n as f64);
    let b = -0.5 * &j * d2 * &j;
    let eig = SymmetricEigen::new(b);
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&a, &c| eig.eigenvalues[c].total_cmp(&eig.eigenvalues[a]));
    let mut x = DVector::zeros(n * k);
    let scale = eig.eigenvalues[order[0]].max(0.0);
    for (c, &o) in order.iter().take(k).enumerate() {
        let lambda = eig.eigenvalues[o];
        // A vanishing eigenvalue: all devices on a line (or a plane in 3-D).
        if lambda.is_nan() || lambda <= 1e-6 * scale.max(1e-12) {
            return None;
        }
        for i in 0..n {
            x[i * k + c] = eig.eigenvectors[(i, o)] * lambda.sqrt();
        }
    }
    Some(x)
}

/// The positions (the first n·k parameters) as points.
fn positions(x: &DVector<f64>, n: usize, k: usize) -> Vec<Vector3<f64>> {
    (0..n)
        .map(|i| {
            Vector3::new(
                x[i * k],
                x[i * k + 1],
                if k == 3 { x[i * k + 2] } else { 0.0 },
            )
        })
        .collect()
}

/// The surveyed devices that are in the map, by index, in the map's dimension.
fn surveyed_indices(
    known: &BTreeMap<DeviceId, [f64; 3]>,
    ids: &[DeviceId],
    k: usize,
) -> Vec<(usize, Vector3<f64>)> {
    known
        .iter()
        .filter_map(|(d, p)| {
            ids.iter()
                .position(|x| x == d)
                .map(|i| (i, Vector3::new(p[0], p[1], if k == 3 { p[2] } else { 0.0 })))
        })
        .collect()
}

/// What both fits of one solve share.
struct Context<'a> {
    ids: &'a [DeviceId],
    index: &'a BTreeMap<DeviceId, usize>,
    est: &'a BTreeMap<(DeviceId, DeviceId), PairEstimate>,
    pairs: &'a [(usize, usize, f64, f64)],
    survey: &'a [(usize, Vector3<f64>)],
}

/// What the least-squares fit estimates: n positions in k dimensions, then (with a prior) n
/// range offsets; surveyed positions as measurements.
struct Fit<'a> {
    k: usize,
    n: usize,
    offset_prior_m: Option<f64>,
    survey: &'a [(usize, Vector3<f64>)],
    survey_std_m: f64,
}

impl Fit<'_> {
    /// The range the parameters predict for devices i and j.
    fn range(&self, x: &DVector<f64>, i: usize, j: usize) -> f64 {
        let o = match self.offset_prior_m {
            Some(_) => x[self.n * self.k + i] + x[self.n * self.k + j],
            None => 0.0,
        };
        distance(x, i, j, self.k) + o
    }

    /// Rows besides the pairs: one prior per offset, k per surveyed device.
    fn extra_rows(&self) -> usize {
        match self.offset_prior_m {
            Some(_) => self.n + self.survey.len() * self.k,
            None => 0,
        }
    }
}

/// The weighted residuals (r̂ᵢⱼ − d)·w/σ of every pair, then the offsets' priors bᵢ/σ_b and
/// the surveyed positions' (xᵢ − sᵢ)/σ_s, for Levenberg–Marquardt.
struct Problem<'a> {
    pairs: &'a [(usize, usize, f64, f64)],
    robust: &'a [f64],
    fit: &'a Fit<'a>,
    x: DVector<f64>,
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Problem<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.x.copy_from(x);
    }

    fn params(&self) -> DVector<f64> {
        self.x.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let f = self.fit;
        let (n, k) = (f.n, f.k);
        let mut r: Vec<f64> = self
            .pairs
            .iter()
            .zip(self.robust)
            .map(|(&(i, j, d, s), &w)| (f.range(&self.x, i, j) - d) * w.sqrt() / s)
            .collect();
        if let Some(prior) = f.offset_prior_m {
            r.extend((0..n).map(|i| self.x[n * k + i] / prior));
            for (i, p) in f.survey {
                r.extend((0..k).map(|c| (self.x[i * k + c] - p[c]) / f.survey_std_m));
            }
        }
        Some(DVector::from_vec(r))
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        let f = self.fit;
        let (n, k) = (f.n, f.k);
        let rows = self.pairs.len() + f.extra_rows();
        let mut jac = DMatrix::zeros(rows, self.x.len());
        for (row, (&(i, j, _, s), &w)) in self.pairs.iter().zip(self.robust).enumerate() {
            let dist = distance(&self.x, i, j, k).max(1e-9);
            let scale = w.sqrt() / s;
            for c in 0..k {
                let g = (self.x[i * k + c] - self.x[j * k + c]) / dist * scale;
                jac[(row, i * k + c)] = g;
                jac[(row, j * k + c)] = -g;
            }
            if f.offset_prior_m.is_some() {
                jac[(row, n * k + i)] = scale;
                jac[(row, n * k + j)] = scale;
            }
        }
        if let Some(prior) = f.offset_prior_m {
            let mut row = self.pairs.len();
            for i in 0..n {
                jac[(row, n * k + i)] = 1.0 / prior;
                row += 1;
            }
            for (i, _) in f.survey {
                for c in 0..k {
                    jac[(row, i * k + c)] = 1.0 / f.survey_std_m;
                    row += 1;
                }
            }
        }
        Some(jac)
    }
}

/// Move the map into the reference frame.
fn place(
    pos: &mut [Vector3<f64>],
    ids: &[DeviceId],
    reference: &Reference,
    k: usize,
) -> Result<(), MapError> {
    let at = |d: DeviceId| {
        ids.iter()
            .position(|&x| x == d)
            .ok_or(MapError::MissingReference(d))
    };
    match reference {
        Reference::Canonical => frame(pos, 0, 1, k),
        Reference::Anchored { origin, x_axis } => frame(pos, at(*origin)?, at(*x_axis)?, k),
        Reference::Surveyed(known) => {
            let pairs = surveyed_indices(known, ids, k);
            if pairs.len() < 3 {
                return Err(MapError::MissingReference(
                    *known
                        .keys()
                        .find(|d| !ids.contains(d))
                        .unwrap_or(&DeviceId(0)),
                ));
            }
            rigid_fit(pos, &pairs);
            Ok(())
        }
    }
}

/// Canonical frame: `o` at the origin, `x` on +x, the first other device with y > 0 (and, in
/// 3-D, the first device off the plane with z > 0).
fn frame(pos: &mut [Vector3<f64>], o: usize, x: usize, k: usize) -> Result<(), MapError> {
    let origin = pos[o];
    for p in pos.iter_mut() {
        *p -= origin;
    }
    let ex = pos[x].normalize();
    // The first device not on the x axis fixes the +y side.
    let third = (0..pos.len())
        .find(|&i| i != o && i != x && pos[i].cross(&ex).norm() > 1e-6)
        .ok_or(MapError::Degenerate)?;
    let mut ey = pos[third] - ex * pos[third].dot(&ex);
    if k == 2 {
        ey.z = 0.0;
    }
    let ey = ey.normalize();
    let ez = ex.cross(&ey);
    let mut rotated: Vec<Vector3<f64>> = pos
        .iter()
        .map(|p| {
            Vector3::new(
                p.dot(&ex),
                p.dot(&ey),
                if k == 3 { p.dot(&ez) } else { 0.0 },
            )
        })
        .collect();
    if k == 3 {
        // The first device off the x–y plane goes to +z.
        if let Some(f) = rotated.iter().find(|p| p.z.abs() > 1e-6) {
            if f.z < 0.0 {
                for p in &mut rotated {
                    p.z = -p.z;
                }
            }
        }
    }
    pos.copy_from_slice(&rotated);
    Ok(())
}

/// Kabsch fit (rotation or reflection, and translation) of `pos` onto the surveyed points.
fn rigid_fit(pos: &mut [Vector3<f64>], known: &[(usize, Vector3<f64>)]) {
    let n = known.len() as f64;
    let cm = known.iter().map(|(i, _)| pos[*i]).sum::<Vector3<f64>>() / n;
    let cs = known.iter().map(|(_, p)| *p).sum::<Vector3<f64>>() / n;
    let mut h = nalgebra::Matrix3::zeros();
    for (i, s) in known {
        h += (pos[*i] - cm) * (s - cs).transpose();
    }
    let svd = h.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return;
    };
    // A reflection is allowed: a self-localised map may come out mirrored.
    let r = vt.transpose() * u.transpose();
    for p in pos.iter_mut() {
        *p = r * (*p - cm) + cs;
    }
}

#[cfg(test)]
// Device indices in tests are small.
#[allow(clippy::cast_possible_truncation)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    fn d(i: u16) -> DeviceId {
        DeviceId(i)
    }

    /// A map fed `samples` ranges per pair of the true positions, with Gaussian noise.
    fn fed(
        truth: &[[f64; 3]],
        noise: f64,
        samples: usize,
        params: MapParams,
        seed: u64,
    ) -> NetworkMap {
        fed_offset(truth, &vec![0.0; truth.len()], noise, samples, params, seed)
    }

    /// Like `fed`, every range of device i long by `offsets[i]` (an antenna delay).
    fn fed_offset(
        truth: &[[f64; 3]],
        offsets: &[f64],
        noise: f64,
        samples: usize,
        params: MapParams,
        seed: u64,
    ) -> NetworkMap {
        let mut m = NetworkMap::new(params);
        let mut rng = rand_pcg::Pcg64Mcg::seed_from_u64(seed);
        let n = Normal::new(0.0, noise.max(1e-12)).unwrap();
        for _ in 0..samples {
            for a in 0..truth.len() {
                for b in a + 1..truth.len() {
                    let (p, q) = (Vector3::from(truth[a]), Vector3::from(truth[b]));
                    let e = if noise > 0.0 { n.sample(&mut rng) } else { 0.0 };
                    let r = (p - q).norm() + offsets[a] + offsets[b] + e;
                    m.add_range(d(a as u16 + 1), d(b as u16 + 1), r);
                }
            }
        }
        m
    }

    /// Largest error after the best rigid fit onto the truth (frame-independent).
    fn aligned_error(s: &Solution, truth: &[[f64; 3]]) -> f64 {
        let mut pos: Vec<Vector3<f64>> = (1..=truth.len())
            .map(|i| s.positions[&d(i as u16)])
            .collect();
        let known: Vec<(usize, Vector3<f64>)> = truth
            .iter()
            .enumerate()
            .map(|(i, t)| (i, Vector3::from(*t)))
            .collect();
        rigid_fit(&mut pos, &known);
        pos.iter()
            .zip(truth)
            .map(|(p, t)| (p - Vector3::from(*t)).norm())
            .fold(0.0, f64::max)
    }

    /// Six radios around a 5.4 m × 4.4 m room: the corners and the middles of the long walls.
    const SIX: [[f64; 3]; 6] = [
        [0.3, 0.3, 0.0],
        [5.7, 0.3, 0.0],
        [5.7, 4.7, 0.0],
        [0.3, 4.7, 0.0],
        [3.0, 0.3, 0.0],
        [3.0, 4.7, 0.0],
    ];

    const SQUARE: [[f64; 3]; 4] = [
        [0.4, 0.4, 0.0],
        [4.6, 0.4, 0.0],
        [4.6, 3.6, 0.0],
        [0.4, 3.6, 0.0],
    ];

    #[test]
    fn exact_ranges_give_the_exact_geometry() {
        let m = fed(&SQUARE, 0.0, 5, MapParams::default(), 1);
        let s = m.solve().unwrap();
        assert!(aligned_error(&s, &SQUARE) < 1e-6);
        assert!(s.rms_residual_m < 1e-6);
        // Canonical frame: device 1 at the origin, device 2 on +x, device 3 at y > 0.
        assert!(s.positions[&d(1)].norm() < 1e-9);
        assert!(s.positions[&d(2)].y.abs() < 1e-9 && s.positions[&d(2)].x > 0.0);
        assert!(s.positions[&d(3)].y > 0.0);
        assert!((s.positions[&d(2)].x - 4.2).abs() < 1e-6);
    }

    #[test]
    fn three_devices_are_enough_two_are_not() {
        let tri = [[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [1.0, 3.0, 0.0]];
        let s = fed(&tri, 0.0, 5, MapParams::default(), 1).solve().unwrap();
        assert!(aligned_error(&s, &tri) < 1e-6);
        let two = fed(&tri[..2], 0.0, 5, MapParams::default(), 1);
        assert_eq!(
            two.solve(),
            Err(MapError::TooFewDevices {
                have: 2,
                need: 3,
                dims: 2
            })
        );
        // Collinear devices do not fix a plane.
        let line = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        assert_eq!(
            fed(&line, 0.0, 5, MapParams::default(), 1).solve(),
            Err(MapError::Degenerate)
        );
    }

    #[test]
    fn noisy_ranges_locate_within_centimetres() {
        // 3 cm range noise, 100 ranges per pair: each pair's mean is good to 3 mm.
        let six = SIX;
        let s = fed(&six, 0.03, 100, MapParams::default(), 7)
            .solve()
            .unwrap();
        let e = aligned_error(&s, &six);
        assert!(e < 0.02, "error {e}");
        // The reported uncertainty is of the right order: millimetres, not metres or zero.
        for (&id, &u) in &s.std_m {
            assert!(u > 1e-4 && u < 0.05, "{id}: {u}");
        }
    }

    #[test]
    fn outlying_ranges_do_not_move_the_map() {
        // 13 % of the ranges of four pairs come back 0.5–2 m long (NLOS, bad exchanges).
        let mut m = fed(&SQUARE, 0.02, 100, MapParams::default(), 3);
        for k in 0..60 {
            let extra = 0.5 + 1.5 * (k as f64 / 60.0);
            let (a, b) = ((k % 4) as usize, ((k + 1) % 4) as usize);
            let r = (Vector3::from(SQUARE[a]) - Vector3::from(SQUARE[b])).norm() + extra;
            m.add_range(d(a as u16 + 1), d(b as u16 + 1), r);
        }
        let s = m.solve().unwrap();
        assert!(
            aligned_error(&s, &SQUARE) < 0.02,
            "{}",
            aligned_error(&s, &SQUARE)
        );
        let p = m.pair(d(1), d(2)).unwrap();
        assert!(p.outliers > 0);
    }

    #[test]
    fn a_persistently_wrong_pair_is_down_weighted() {
        // One pair reads 40 cm long every time (a wall in the way): its median is wrong, the
        // per-pair filter cannot help; with six devices (15 pairs for 9 unknowns) the Huber
        // weights keep the other pairs in charge. (Four devices, 6 pairs for 5 unknowns, leave
        // too little redundancy to tell which pair is wrong.)
        let six = SIX;
        let mut m = fed(&six, 0.02, 100, MapParams::default(), 5);
        m.pairs.remove(&key(d(1), d(3)));
        let diag = (Vector3::from(six[0]) - Vector3::from(six[2])).norm();
        for _ in 0..100 {
            m.add_range(d(1), d(3), diag + 0.4);
        }
        let s = m.solve().unwrap();
        assert!(
            aligned_error(&s, &six) < 0.05,
            "{}",
            aligned_error(&s, &six)
        );
        assert!(
            s.residuals[&(d(1), d(3))].abs() > 0.3,
            "the bad pair shows in its residual"
        );
    }

    #[test]
    fn surveyed_positions_fix_rotation_translation_and_reflection() {
        let truth = [
            [1.0, 2.0, 0.0],
            [5.0, 2.5, 0.0],
            [4.0, 6.0, 0.0],
            [0.5, 5.0, 0.0],
        ];
        let surveyed: BTreeMap<DeviceId, [f64; 3]> =
            (1..=3).map(|i| (d(i), truth[usize::from(i) - 1])).collect();
        let params = MapParams {
            reference: Reference::Surveyed(surveyed),
            ..MapParams::default()
        };
        let s = fed(&truth, 0.0, 5, params, 1).solve().unwrap();
        for (i, t) in truth.iter().enumerate() {
            let e = (s.positions[&d(i as u16 + 1)] - Vector3::from(*t)).norm();
            assert!(e < 1e-6, "device {}: {e}", i + 1);
        }
    }

    #[test]
    fn anchored_frame() {
        let params = MapParams {
            reference: Reference::Anchored {
                origin: d(3),
                x_axis: d(4),
            },
            ..MapParams::default()
        };
        let s = fed(&SQUARE, 0.0, 5, params, 1).solve().unwrap();
        assert!(s.positions[&d(3)].norm() < 1e-9);
        assert!((s.positions[&d(4)] - Vector3::new(4.2, 0.0, 0.0)).norm() < 1e-6);
        let bad = MapParams {
            reference: Reference::Anchored {
                origin: d(9),
                x_axis: d(4),
            },
            ..MapParams::default()
        };
        assert_eq!(
            fed(&SQUARE, 0.0, 5, bad, 1).solve(),
            Err(MapError::MissingReference(d(9)))
        );
    }

    #[test]
    fn three_dimensional_map() {
        let truth = [
            [0.0, 0.0, 0.5],
            [4.0, 0.0, 2.2],
            [4.0, 3.0, 1.0],
            [0.0, 3.0, 2.4],
            [2.0, 1.5, 0.3],
        ];
        let params = MapParams {
            dims: Dims::Three,
            ..MapParams::default()
        };
        let s = fed(&truth, 0.01, 50, params, 2).solve().unwrap();
        assert!(
            aligned_error(&s, &truth) < 0.03,
            "{}",
            aligned_error(&s, &truth)
        );
        let four_coplanar = [
            [0.0, 0.0, 1.0],
            [4.0, 0.0, 1.0],
            [4.0, 3.0, 1.0],
            [0.0, 3.0, 1.0],
        ];
        let params = MapParams {
            dims: Dims::Three,
            ..MapParams::default()
        };
        assert_eq!(
            fed(&four_coplanar, 0.0, 5, params, 1).solve(),
            Err(MapError::Degenerate)
        );
    }

    #[test]
    fn devices_join_and_leave() {
        let mut m = fed(&SQUARE, 0.0, 5, MapParams::default(), 1);
        assert_eq!(m.solve().unwrap().positions.len(), 4);
        // Device 5 joins, ranging to two others only: located through them.
        for _ in 0..5 {
            m.add_range(
                d(5),
                d(1),
                (Vector3::new(2.5, 2.0, 0.0) - Vector3::from(SQUARE[0])).norm(),
            );
            m.add_range(
                d(5),
                d(2),
                (Vector3::new(2.5, 2.0, 0.0) - Vector3::from(SQUARE[1])).norm(),
            );
            m.add_range(
                d(5),
                d(3),
                (Vector3::new(2.5, 2.0, 0.0) - Vector3::from(SQUARE[2])).norm(),
            );
        }
        assert_eq!(m.solve().unwrap().positions.len(), 5);
        m.remove_device(d(5));
        m.remove_device(d(4));
        let s = m.solve().unwrap();
        assert_eq!(
            s.positions.keys().copied().collect::<Vec<_>>(),
            vec![d(1), d(2), d(3)]
        );
        // A device ranging to one other only could be anywhere on a circle: left out.
        for _ in 0..5 {
            m.add_range(d(6), d(1), 2.0);
        }
        assert!(!m.solve().unwrap().positions.contains_key(&d(6)));
        // A split network is an error.
        let mut split = NetworkMap::new(MapParams::default());
        for _ in 0..5 {
            for (a, b) in [(1, 2), (2, 3), (1, 3), (4, 5), (5, 6), (4, 6)] {
                split.add_range(d(a), d(b), 3.0);
            }
        }
        assert_eq!(split.solve(), Err(MapError::Disconnected));
    }

    /// Four devices ranged around a cycle only (the square without its diagonals) can flex:
    /// 4 pairs where 2·4 − 3 = 5 are needed. With one diagonal the square no longer flexes
    /// but folds: the two devices off the diagonal, ranged with two others each, fit their
    /// ranges as well mirrored across it (a CI run of the demo published device 2 at
    /// (5.5, −5.4) instead of (7.7, 0.3) so). No map rather than a wrong one; both diagonals
    /// fix it.
    /// `fed_offset` with 200 ranges per pair.
    fn fed_with_offsets(
        truth: &[[f64; 3]],
        offsets: &[f64],
        noise: f64,
        params: MapParams,
    ) -> NetworkMap {
        fed_offset(truth, offsets, noise, 200, params, 4)
    }

    fn surveyed(truth: &[[f64; 3]], ids: std::ops::RangeInclusive<u16>) -> Reference {
        Reference::Surveyed(ids.map(|i| (d(i), truth[usize::from(i) - 1])).collect())
    }

    #[test]
    fn range_offsets_are_estimated_against_surveyed_positions() {
        // Four radios, three surveyed, antenna delays of −3 to +4.5 cm: 6 ranges against 6
        // unknowns (4 offsets, the free radio's x and y) once the survey fixes the rest.
        let offsets = [0.045, 0.0, -0.03, 0.02];
        let plain = MapParams {
            reference: surveyed(&SQUARE, 1..=3),
            ..MapParams::default()
        };
        let with = MapParams {
            offset_prior_m: Some(0.1),
            survey_std_m: 0.002,
            ..plain.clone()
        };
        let worst = |s: &Solution| {
            (1..=4)
                .map(|i| (s.positions[&d(i)] - Vector3::from(SQUARE[usize::from(i) - 1])).norm())
                .fold(0.0, f64::max)
        };
        let before = fed_with_offsets(&SQUARE, &offsets, 0.005, plain)
            .solve()
            .unwrap();
        assert!(before.offsets_m.is_empty());
        assert!(worst(&before) > 0.02, "{}", worst(&before));
        let after = fed_with_offsets(&SQUARE, &offsets, 0.005, with)
            .solve()
            .unwrap();
        assert!(worst(&after) < 0.01, "{}", worst(&after));
        for (i, want) in offsets.iter().enumerate() {
            let (got, sd) = after.offsets_m[&d(i as u16 + 1)];
            assert!(
                (got - want).abs() < 0.01,
                "device {}: {got} for {want}",
                i + 1
            );
            assert!(sd > 0.0 && sd < 0.05, "device {}: std {sd}", i + 1);
        }
        assert!(after.rms_residual_m < 0.005, "{}", after.rms_residual_m);
    }

    #[test]
    fn offsets_are_left_out_when_the_ranges_do_not_call_for_them() {
        // Calibrated radios: four more parameters would only fit the noise.
        let plain = MapParams {
            reference: surveyed(&SQUARE, 1..=3),
            ..MapParams::default()
        };
        let with = MapParams {
            offset_prior_m: Some(0.1),
            ..plain.clone()
        };
        let zero = [0.0; 4];
        let a = fed_with_offsets(&SQUARE, &zero, 0.005, plain)
            .solve()
            .unwrap();
        let b = fed_with_offsets(&SQUARE, &zero, 0.005, with)
            .solve()
            .unwrap();
        assert!(b.offsets_m.is_empty());
        assert_eq!(a, b);
    }

    #[test]
    fn seven_radios_separate_offsets_from_geometry_without_a_survey() {
        // 21 ranges against 11 free coordinates and 7 offsets.
        let seven = [
            [0.3, 0.3, 0.0],
            [5.7, 0.3, 0.0],
            [5.7, 4.7, 0.0],
            [0.3, 4.7, 0.0],
            [3.0, 0.3, 0.0],
            [3.0, 4.7, 0.0],
            [1.5, 2.6, 0.0],
        ];
        let offsets = [0.04, -0.02, 0.03, 0.0, -0.04, 0.01, 0.02];
        // The ranges are good to 2 mm and nothing else is wrong with them: a 3 mm floor for
        // model error instead of the default 1 cm.
        let params = MapParams {
            offset_prior_m: Some(0.1),
            floor_m: 0.003,
            ..MapParams::default()
        };
        let s = fed_with_offsets(&seven, &offsets, 0.002, params)
            .solve()
            .unwrap();
        // The corner radios' offsets are the least determined; each estimate lies within 3σ of
        // the truth.
        assert!(
            aligned_error(&s, &seven) < 0.01,
            "{}",
            aligned_error(&s, &seven)
        );
        for (i, want) in offsets.iter().enumerate() {
            let (got, sd) = s.offsets_m[&d(i as u16 + 1)];
            assert!(
                (got - want).abs() < 3.0 * sd && sd < 0.1,
                "device {}: {got} ± {sd} for {want}",
                i + 1
            );
        }
        // Without the offsets the same ranges bend the map.
        let plain = fed_with_offsets(
            &seven,
            &offsets,
            0.002,
            MapParams {
                floor_m: 0.003,
                ..MapParams::default()
            },
        )
        .solve()
        .unwrap();
        let e = aligned_error(&plain, &seven);
        assert!(e > 0.04, "{e}");
    }

    #[test]
    fn too_few_pairs_to_fix_the_geometry_give_no_map() {
        let mut m = NetworkMap::new(MapParams::default());
        let dist =
            |i: usize, j: usize| (Vector3::from(SQUARE[i]) - Vector3::from(SQUARE[j])).norm();
        for _ in 0..5 {
            for (i, j) in [(0, 1), (1, 2), (2, 3), (3, 0)] {
                m.add_range(d(i as u16 + 1), d(j as u16 + 1), dist(i, j));
            }
        }
        assert_eq!(
            m.solve(),
            Err(MapError::TooFewPairs {
                have: 4,
                devices: 4,
                need: 6
            })
        );
        for _ in 0..5 {
            m.add_range(d(1), d(3), dist(0, 2));
        }
        assert_eq!(
            m.solve(),
            Err(MapError::TooFewPairs {
                have: 5,
                devices: 4,
                need: 6
            })
        );
        for _ in 0..5 {
            m.add_range(d(2), d(4), dist(1, 3));
        }
        let s = m.solve().unwrap();
        assert_eq!(s.positions.len(), 4);
        // The shape is the square's, whatever the frame: every pair at its distance.
        for i in 0..4 {
            for j in 0..i {
                let p = |k: usize| s.positions[&d(k as u16 + 1)];
                assert!(((p(i) - p(j)).norm() - dist(i, j)).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn known_relative_range_offsets_straighten_the_map_and_apply_only_to_all() {
        // The five anchors of the simulated vacuum's room, antenna delays of −4.5 to +4.5 cm.
        let five = [
            [0.2, 0.2, 0.0],
            [4.0, 0.2, 0.0],
            [4.0, 4.1, 0.0],
            [0.2, 4.1, 0.0],
            [2.1, 4.1, 0.0],
        ];
        let offsets = [0.045, -0.03, 0.037, -0.045, 0.015];
        // What a range model gives: the offsets less their mean (here 4.4 mm).
        let mean = offsets.iter().sum::<f64>() / 5.0;
        let known: BTreeMap<DeviceId, f64> = offsets
            .iter()
            .enumerate()
            .map(|(i, o)| (d(i as u16 + 1), o - mean))
            .collect();
        let run = |corrections: BTreeMap<DeviceId, f64>| {
            fed_with_offsets(
                &five,
                &offsets,
                0.002,
                MapParams {
                    range_corrections_m: corrections,
                    ..MapParams::default()
                },
            )
            .solve()
            .unwrap()
        };
        let plain = run(BTreeMap::new());
        let corrected = run(known.clone());
        let (e_plain, e_corrected) = (
            aligned_error(&plain, &five),
            aligned_error(&corrected, &five),
        );
        // Left: every range 2·4.4 mm long, which moves no device by more than about that.
        assert!(
            e_plain > 0.02 && e_corrected < 0.01,
            "{e_plain} → {e_corrected}"
        );
        assert_eq!(corrected.range_corrections_m, known);
        assert!(plain.range_corrections_m.is_empty());
        // The corrected ranges fit to about their 2 mm noise: the geometry takes up most of
        // the common 8.8 mm.
        assert!(
            corrected.rms_residual_m < 0.004,
            "{}",
            corrected.rms_residual_m
        );
        // With one device's correction unknown, the others' mean is no longer the one shared
        // constant: none is applied.
        let mut partial = known;
        partial.remove(&d(5));
        let without = run(partial);
        assert!(without.range_corrections_m.is_empty());
        assert_eq!(without.positions, plain.positions);
    }
}
