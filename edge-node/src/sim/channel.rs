//! The propagation channel between two antennas and the CIR a DW1000 would report of it.
//!
//! Paths (first-order image method): the direct path, one reflection per wall, the floor and
//! the ceiling; every clutter scatterer; every body point of every person. A path of length L
//! with reflection coefficient Γ has amplitude A₁·Γ/L and carrier phase −2π·f_c·L/c; a
//! scatterer's bistatic path has amplitude A₁·ρ/(d₁·d₂). A body near the line of sight shadows
//! the direct path. The receiver sees each path as a Gaussian pulse envelope (≈ 2 ns wide).

use std::f64::consts::TAU;

use nalgebra::{Complex, Vector3};

use super::motion::BodyPoint;

/// Speed of light, metres per nanosecond.
pub const C_M_PER_NS: f64 = cirrus_protocol::SPEED_OF_LIGHT * 1e-9;

/// One propagation path.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Path {
    /// Propagation delay, ns.
    pub delay_ns: f64,
    /// Complex amplitude relative to a 1 m direct path (carrier phase included).
    pub gain: Complex<f64>,
    /// What the path is.
    pub kind: PathKind,
}

/// What a path is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PathKind {
    /// Line of sight.
    Direct,
    /// A wall, floor or ceiling reflection.
    Reflection,
    /// A static scatterer.
    Clutter,
    /// A point on person `n`'s body.
    Body(usize),
}

/// The room's static geometry.
#[derive(Debug, Clone)]
pub struct Room {
    /// Wall segments (x, y) pairs.
    walls: Vec<([f64; 2], [f64; 2])>,
    height: f64,
    wall_gamma: f64,
    floor_gamma: f64,
    ceiling_gamma: f64,
    carrier_ghz: f64,
}

fn v3(p: [f64; 3]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], p[2])
}

impl Room {
    /// The room of a scene.
    pub fn new(room: &super::scene::Room, carrier_ghz: f64) -> Self {
        let c = room.corners();
        let n = c.len();
        Self {
            walls: (0..n).map(|i| (c[i], c[(i + 1) % n])).collect(),
            height: room.height,
            wall_gamma: room.wall_reflection,
            floor_gamma: room.floor_reflection,
            ceiling_gamma: room.ceiling_reflection,
            carrier_ghz,
        }
    }

    fn path(&self, length_m: f64, gamma: f64, kind: PathKind) -> Path {
        let phase = -TAU * self.carrier_ghz * length_m / C_M_PER_NS;
        // Reflections flip the sign of the field (Γ < 0 for a dielectric at these angles).
        let g = if kind == PathKind::Reflection {
            -gamma
        } else {
            gamma
        };
        Path {
            delay_ns: length_m / C_M_PER_NS,
            gain: Complex::from_polar(g / length_m.max(0.05), phase),
            kind,
        }
    }

    /// The direct path and the first-order reflections between `tx` and `rx`.
    pub fn static_paths(&self, tx: [f64; 3], rx: [f64; 3], out: &mut Vec<Path>) {
        let (a, b) = (v3(tx), v3(rx));
        out.push(self.path((a - b).norm(), 1.0, PathKind::Direct));
        // Floor (z = 0) and ceiling (z = h): mirror the transmitter.
        let floor = Vector3::new(a.x, a.y, -a.z);
        out.push(self.path((floor - b).norm(), self.floor_gamma, PathKind::Reflection));
        let ceiling = Vector3::new(a.x, a.y, 2.0 * self.height - a.z);
        out.push(self.path(
            (ceiling - b).norm(),
            self.ceiling_gamma,
            PathKind::Reflection,
        ));
        for &(p, q) in &self.walls {
            // Mirror tx across the wall's line; the reflection is real only if the segment from
            // the image to rx crosses the wall segment itself.
            let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
            let len2 = dx * dx + dy * dy;
            if len2 <= 0.0 {
                continue;
            }
            let u = ((a.x - p[0]) * dx + (a.y - p[1]) * dy) / len2;
            let foot = [p[0] + u * dx, p[1] + u * dy];
            let image = Vector3::new(2.0 * foot[0] - a.x, 2.0 * foot[1] - a.y, a.z);
            if let Some(s) = segment_crossing([image.x, image.y], [b.x, b.y], p, q) {
                if (0.0..=1.0).contains(&s) {
                    out.push(self.path((image - b).norm(), self.wall_gamma, PathKind::Reflection));
                }
            }
        }
    }

    /// The bistatic path via a point scatterer.
    pub fn scatter_path(
        &self,
        tx: [f64; 3],
        rx: [f64; 3],
        at: [f64; 3],
        reflectivity: f64,
        kind: PathKind,
    ) -> Path {
        let (d1, d2) = (
            (v3(tx) - v3(at)).norm().max(0.1),
            (v3(at) - v3(rx)).norm().max(0.1),
        );
        let phase = -TAU * self.carrier_ghz * (d1 + d2) / C_M_PER_NS;
        Path {
            delay_ns: (d1 + d2) / C_M_PER_NS,
            gain: Complex::from_polar(reflectivity / (d1 * d2), phase),
            kind,
        }
    }

    /// Paths via the body points of person `n`.
    pub fn body_paths(
        &self,
        tx: [f64; 3],
        rx: [f64; 3],
        n: usize,
        body: &[BodyPoint],
        out: &mut Vec<Path>,
    ) {
        for b in body {
            out.push(self.scatter_path(tx, rx, b.pos, b.reflectivity, PathKind::Body(n)));
        }
    }
}

/// Where along p→q the segment a→b crosses it (0..1 on p→q), if it does.
fn segment_crossing(a: [f64; 2], b: [f64; 2], p: [f64; 2], q: [f64; 2]) -> Option<f64> {
    let r = [b[0] - a[0], b[1] - a[1]];
    let s = [q[0] - p[0], q[1] - p[1]];
    let den = r[0] * s[1] - r[1] * s[0];
    if den.abs() < 1e-12 {
        return None;
    }
    let ap = [p[0] - a[0], p[1] - a[1]];
    let t = (ap[0] * s[1] - ap[1] * s[0]) / den;
    let u = (ap[0] * r[1] - ap[1] * r[0]) / den;
    ((0.0..=1.0).contains(&t)).then_some(u)
}

/// How much a body cylinder (axis at `axis`, radius r, height h) covers the line of sight
/// tx→rx: 1 when the line passes through its axis, falling off smoothly outside the radius.
pub fn shadowing(tx: [f64; 3], rx: [f64; 3], axis: [f64; 2], radius: f64, height: f64) -> f64 {
    let (dx, dy) = (rx[0] - tx[0], rx[1] - tx[1]);
    let len2 = dx * dx + dy * dy;
    if len2 <= 0.0 {
        return 0.0;
    }
    let u = ((axis[0] - tx[0]) * dx + (axis[1] - tx[1]) * dy) / len2;
    if !(0.0..=1.0).contains(&u) {
        return 0.0;
    }
    let z = tx[2] + u * (rx[2] - tx[2]);
    if z > height {
        return 0.0;
    }
    let (px, py) = (tx[0] + u * dx, tx[1] + u * dy);
    let d = ((axis[0] - px).powi(2) + (axis[1] - py).powi(2)).sqrt();
    (-(d / radius).powi(2)).exp()
}

/// The first-path response of the tag's antenna (thesis P3/P4, Fig. 3.4 and 4.3): the antenna
/// and its mount turn one incoming pulse into a short angle-dependent cluster. Returned as
/// (extra delay ns, complex factor) of three sub-pulses for the angle of arrival `alpha` in the
/// tag's frame. The cluster is the same at every reception from one angle; angles mirrored
/// about the forward axis give similar (not equal) shapes, so the inverse is multimodal.
pub fn tag_antenna(alpha: f64) -> [(f64, Complex<f64>); 3] {
    let (c1, c2, c3, s1) = (
        alpha.cos(),
        (2.0 * alpha).cos(),
        (3.0 * alpha).cos(),
        alpha.sin(),
    );
    [
        (0.0, Complex::from_polar(1.0 + 0.25 * c1, 0.0)),
        (
            0.45,
            Complex::from_polar(0.45 * (0.6 + 0.4 * c2) + 0.06 * s1, 0.9 + 0.6 * c1),
        ),
        (
            0.95,
            Complex::from_polar(0.3 * (0.5 + 0.5 * c3), 1.8 - 0.5 * c2 + 0.15 * s1),
        ),
    ]
}

/// How much of a tag's own body the signal crosses when arriving from `alpha` (tag frame):
/// 1 straight from behind, 0 outside ±50° of it.
pub fn tag_body_blockage(alpha: f64) -> f64 {
    let off = (alpha.abs() - std::f64::consts::PI).abs();
    let half = 50f64.to_radians();
    if off >= half {
        0.0
    } else {
        0.5 * (1.0 + (std::f64::consts::PI * off / half).cos())
    }
}

/// A directional anchor antenna's range bias, metres, toward the unit direction `u` in the
/// antenna's own frame (x its boresight, z up): its phase centre moves with the direction, in
/// lobes of azimuth and with elevation — about ±5 cm, 11 cm at most; an anchor in a corner
/// sees it vary with a 3 cm spread over the room (the part P1 eq. 1.7 models with the range
/// vector in the anchor's frame). Smooth, and the same for every anchor of one model.
pub fn anchor_range_bias(u: [f64; 3]) -> f64 {
    let az = u[1].atan2(u[0]);
    let el = u[2].clamp(-1.0, 1.0).asin();
    0.05 * (4.0 * az).cos() + 0.03 * (2.0 * az).sin() + 0.03 * (3.0 * el).sin()
}

/// The tag's angle-dependent range bias, metres (thesis P1/P2: systematic, pose-dependent,
/// larger where the signal passes through the platform). The repeatable part; the caller adds
/// the less repeatable part in the blocked sector.
pub fn tag_range_bias(alpha: f64) -> f64 {
    0.04 * alpha.cos() + 0.025 * (2.0 * alpha - 0.5).cos() + 0.12 * tag_body_blockage(alpha)
}
