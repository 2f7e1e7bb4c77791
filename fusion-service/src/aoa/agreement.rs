//! Whether a network's AOA distributions agree with what a tag filter already believes: a
//! network used where it was not trained (a place passed facing another way) is confidently
//! wrong, and a filter that multiplies its distributions in follows it. Each raw distribution
//! is scored by the filter's prior expectation of it, relative to a uniform distribution's —
//! the predictive likelihood ratio, 1 when the distribution says nothing the filter can check —
//! and the filter applies the AOA only while the running mean of the scores' logs stays above a
//! threshold. Scoring goes on while the AOA is not applied, so a network that agrees again is
//! used again.
//!
//! A plain state machine: scores and their times come in.

/// The range of the log score one AOA distribution adds to the agreement.
pub const AGREEMENT_CLAMP: [f64; 2] = [-1.0, 3.0];

/// How the agreement is kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AgreementParams {
    /// Time constant of the running mean, s.
    pub tau_s: f64,
    /// The AOA is applied while the mean is at least this (0: the network must beat a uniform
    /// distribution; −∞: always).
    pub min: f64,
    /// The mean before the first distribution.
    pub start: f64,
}

impl Default for AgreementParams {
    fn default() -> Self {
        Self {
            tau_s: 5.0,
            min: 0.0,
            start: 0.0,
        }
    }
}

/// The running mean of the log scores.
#[derive(Debug, Clone, PartialEq)]
pub struct Agreement {
    p: AgreementParams,
    /// The mean and the time of the latest score; `None` before the first.
    state: Option<(f64, f64)>,
}

impl Agreement {
    /// No distribution scored yet.
    pub fn new(p: AgreementParams) -> Self {
        Self { p, state: None }
    }

    /// Fold in one distribution scored at `t`: `ratio` is the filter's prior expectation of
    /// the raw distribution relative to a uniform one's, `None` when the filter could not form
    /// it (then nothing changes). Whether the network may be used now.
    pub fn update(&mut self, t: f64, ratio: Option<f64>) -> bool {
        let Some(ratio) = ratio.filter(|r| *r > 0.0 && r.is_finite()) else {
            return self.trusted();
        };
        // The logs are averaged, each clamped to [−1, 3]: a confident miss costs a third of
        // what a confident hit gains, so a network must be right about a quarter of the time
        // to score above zero. A weak network learnt on the go does; one used off its training
        // path does not.
        let score = ratio.ln().clamp(AGREEMENT_CLAMP[0], AGREEMENT_CLAMP[1]);
        let a = match self.state {
            None => self.p.start,
            Some((a, at)) => {
                let gain = ((t - at).max(0.0) / self.p.tau_s.max(1e-9)).min(1.0);
                a + gain * (score - a)
            }
        };
        self.state = Some((a, t));
        self.trusted()
    }

    /// Whether the network may be used (before any distribution: whether `start` passes).
    pub fn trusted(&self) -> bool {
        self.state.map_or(self.p.start, |(a, _)| a) >= self.p.min
    }

    /// The running mean; `None` before the first distribution.
    pub fn value(&self) -> Option<f64> {
        self.state.map(|(a, _)| a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_network_that_misses_is_dropped_and_taken_back_when_it_agrees_again() {
        let mut a = Agreement::new(AgreementParams::default());
        assert!(a.trusted() && a.value().is_none());
        // The first distribution sets the clock: the mean is `start` (0), which passes.
        assert!(a.update(0.0, Some(0.1)));
        // Ten a second, each giving the truth a tenth of a uniform one's mass: log 0.1 = −2.3,
        // clamped to −1. Each step moves the mean 0.1/5 = 2 % of the way: −0.02 after one.
        let mut t = 0.1;
        assert!(!a.update(t, Some(0.1)));
        assert!((a.value().unwrap() + 0.02).abs() < 1e-12);
        for _ in 1..50 {
            t += 0.1;
            a.update(t, Some(0.1));
        }
        let low = -(1.0 - 0.98_f64.powi(50));
        assert!((a.value().unwrap() - low).abs() < 1e-9, "{:?}", a.value());
        // Then right (20× a uniform one: log 20 = 3.0, clamped to 3): after k steps the mean is
        // 3 − (3 − low)·0.98^k, back above 0 from the first k with 0.98^k ≤ 3/(3 − low).
        let want = ((3.0 / (3.0 - low)).ln() / 0.98_f64.ln()).ceil();
        let mut crossed = None;
        for k in 1..=50 {
            t += 0.1;
            if a.update(t, Some(20.0)) && crossed.is_none() {
                crossed = Some(f64::from(k));
            }
        }
        assert_eq!(crossed, Some(want));
    }

    #[test]
    fn a_distribution_the_filter_cannot_score_changes_nothing() {
        let mut a = Agreement::new(AgreementParams::default());
        a.update(0.0, Some(0.5));
        let before = a.clone();
        for r in [
            None,
            Some(0.0),
            Some(f64::NAN),
            Some(f64::INFINITY),
            Some(-1.0),
        ] {
            a.update(1.0, r);
            assert_eq!(a, before, "{r:?}");
        }
    }

    #[test]
    fn the_first_score_starts_from_the_parameters_mean() {
        let p = AgreementParams {
            start: 0.5,
            ..AgreementParams::default()
        };
        let mut a = Agreement::new(p);
        // The first distribution sets the time; its score enters from the next one on.
        a.update(0.0, Some(0.01));
        assert_eq!(a.value(), Some(0.5));
        a.update(5.0, Some(0.01));
        assert_eq!(a.value(), Some(-1.0));
        let never = AgreementParams {
            min: f64::NEG_INFINITY,
            ..AgreementParams::default()
        };
        let mut b = Agreement::new(never);
        b.update(0.0, Some(1e-9));
        assert!(b.update(5.0, Some(1e-9)));
    }
}
