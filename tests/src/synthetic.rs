//! A small synthetic DW1000 channel for filter tests: a direct path, static echoes, one person's
//! echo and receiver noise, sampled the way the chip samples.
//!
//! Enough physics for the filter to be tested against independent expectations, no more:
//! - pulses are Gaussian envelopes (σ = 0.75 ns, ≈ 1.8 ns wide at half height) on a carrier of
//!   3.9936 GHz (channel 2), so an echo's phase turns by 2π for every 25 cm of path;
//! - the person's echo sits at an excess delay d (ns) given per CIR; while they walk, the phase
//!   follows the changing path length and the amplitude fluctuates with the gait;
//! - every reception samples at a random sub-sample offset with a random common phase
//!   (unsynchronised clocks), and the chip reports its first-path index on the 1/64 grid with a
//!   small estimation error, 1.5 ns before the direct pulse peaks (the leading edge);
//! - complex Gaussian noise. The physically complete simulator is the `sim` radio of the
//!   edge node; this one exists so that the filter's tests do not depend on it.

use std::f64::consts::TAU;

use cirrus_protocol::link::{Complex16, FpIndex};

/// xorshift64* with Box–Muller normals: deterministic for a seed.
pub struct Rng(u64);

impl Rng {
    /// A generator for `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    /// Uniform on [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal.
    pub fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        (-2.0 * u.ln()).sqrt() * (TAU * self.uniform()).cos()
    }
}

const TS_NS: f64 = cirrus_protocol::DW1000_SAMPLE_PERIOD_NS;
const CARRIER_GHZ: f64 = 3.9936;
const PULSE_SIGMA_NS: f64 = 0.75;
/// The direct pulse peaks this long after the reported first path.
const PEAK_AFTER_FP_NS: f64 = 1.5;
/// Samples read per CIR, from 5 before the first-path sample.
pub const WINDOW: usize = 48;

/// What the person does in one CIR.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Person {
    /// Nobody in the room.
    Absent,
    /// Walking: their echo is at this excess delay, ns.
    Walking(f64),
    /// Standing still at this excess delay, ns (only breathing moves them).
    Still(f64),
}

/// One synthetic CIR.
pub struct SynthCir {
    /// First-path index as the chip reports it.
    pub fp_index: FpIndex,
    /// Preamble symbols accumulated.
    pub rxpacc: u16,
    /// Accumulator index of `samples[0]`.
    pub first_index: u16,
    /// [`WINDOW`] samples from 5 before the first-path sample.
    pub samples: Vec<Complex16>,
}

impl SynthCir {
    /// The CIR as the edge node's filter takes it.
    pub fn as_cir(&self) -> cirrus_edge::cir_filter::Cir<'_> {
        cirrus_edge::cir_filter::Cir {
            fp_index: self.fp_index,
            rxpacc: self.rxpacc,
            first_index: self.first_index,
            samples: &self.samples,
        }
    }
}

/// A channel: its static echoes, noise level and the state of the person's echo.
pub struct Channel {
    rng: Rng,
    /// (excess delay ns, amplitude, phase) of the direct path and static echoes.
    statics: Vec<(f64, f64, f64)>,
    /// Standard deviation of the receiver noise per I/Q component, accumulator units.
    pub noise_sigma: f64,
    person_amplitude: f64,
    /// Accumulated walking phase, radians.
    walk_phase: f64,
    last_delay: Option<f64>,
    breath: f64,
}

impl Channel {
    /// A furnished room: a direct path and four static echoes.
    pub fn room(seed: u64) -> Self {
        let mut rng = Rng::new(seed);
        let statics = vec![
            (0.0, 6000.0, 0.0),
            (4.2, 1800.0, rng.uniform() * TAU),
            (9.5, 1100.0, rng.uniform() * TAU),
            (17.0, 900.0, rng.uniform() * TAU),
            (26.0, 500.0, rng.uniform() * TAU),
        ];
        Self {
            rng,
            statics,
            noise_sigma: 25.0,
            person_amplitude: 700.0,
            walk_phase: 0.0,
            last_delay: None,
            breath: 0.0,
        }
    }

    /// The next CIR with the person doing `person`.
    pub fn next(&mut self, person: Person) -> SynthCir {
        let rng = &mut self.rng;
        // Where the first path truly is, in accumulator samples, and what the chip reports.
        let true_fp = 745.0 + rng.uniform();
        let reported = FpIndex::from_samples(true_fp + 0.05 * rng.normal()).expect("in range");
        let first_index = (reported.raw() / 64).saturating_sub(5);
        let common = rng.uniform() * TAU;
        let mut echoes = self.statics.clone();
        match person {
            Person::Absent => self.last_delay = None,
            Person::Walking(d) => {
                // The phase follows the path length; the gait modulates the amplitude.
                if let Some(prev) = self.last_delay {
                    self.walk_phase += TAU * CARRIER_GHZ * (d - prev);
                }
                self.walk_phase += 0.6 * rng.normal();
                self.last_delay = Some(d);
                let a = self.person_amplitude * (0.6 + 0.4 * rng.uniform());
                echoes.push((d, a, self.walk_phase));
            }
            Person::Still(d) => {
                self.breath += 0.02;
                self.last_delay = Some(d);
                // Breathing moves the chest by a few mm: a small phase wobble.
                let phase = self.walk_phase + 0.15 * self.breath.sin();
                echoes.push((d, self.person_amplitude * 0.8, phase));
            }
        }
        let samples = (0..WINDOW)
            .map(|k| {
                let tau = (f64::from(first_index) + k as f64 - true_fp) * TS_NS;
                let (mut re, mut im) = (0.0, 0.0);
                for &(delay, amp, phase) in &echoes {
                    let t = tau - PEAK_AFTER_FP_NS - delay;
                    let env = amp * (-t * t / (2.0 * PULSE_SIGMA_NS * PULSE_SIGMA_NS)).exp();
                    re += env * (phase + common).cos();
                    im += env * (phase + common).sin();
                }
                re += self.noise_sigma * rng.normal();
                im += self.noise_sigma * rng.normal();
                #[allow(clippy::cast_possible_truncation)]
                let q = |v: f64| v.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16;
                Complex16::new(q(re), q(im))
            })
            .collect();
        #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
        let rxpacc = (118.0 + 4.0 * rng.uniform()) as u16;
        SynthCir {
            fp_index: reported,
            rxpacc,
            first_index,
            samples,
        }
    }
}

/// A walk: `empty` CIRs of empty room, then a person walking for `walking` CIRs, their echo's
/// excess delay going 5 → 20 ns and back to 12 ns, then `still` CIRs standing there. 12 ns is
/// clear of the room's static echoes (their pulses would mask a still echo's magnitude).
pub fn script(empty: usize, walking: usize, still: usize) -> Vec<Person> {
    let mut out = vec![Person::Absent; empty];
    let mut d = 5.0;
    for k in 0..walking {
        let x = k as f64 / walking as f64;
        d = if x < 0.5 {
            5.0 + 30.0 * x
        } else {
            20.0 - 16.0 * (x - 0.5)
        };
        out.push(Person::Walking(d));
    }
    out.extend(std::iter::repeat_n(Person::Still(d), still));
    out
}
