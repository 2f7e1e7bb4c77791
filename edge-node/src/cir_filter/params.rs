//! Parameters of the CIR target-path filter, with the thesis' values (P5 Table 1) as defaults.

use serde::Deserialize;

/// Every parameter of the filter, in one place. `Params::default()` is thesis P5 Table 1, and
/// with it the filter is the published method exactly; the `extensions` go beyond the thesis and
/// are all off by default.
///
/// Loadable from TOML ([`Params::from_toml_str`]); every key is optional and unknown keys are
/// refused, so a typo cannot silently leave a default in force.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Params {
    /// τ_FP − τ_start, ns: how far before the first path the window starts (4 ns). Must exceed
    /// the ≈ 1 ns by which the CIR rises before τ_FP, so that h_0 measures the noise floor.
    pub before_fp_ns: f64,
    /// τ_end − τ_FP, ns: how far after the first path the window reaches (36 ns).
    pub after_fp_ns: f64,
    /// Knots per sample period, m ∈ {1, …, 64} (eq. 5.5): Δτ_knots = Ts / m (4).
    pub knots_per_sample: u32,
    /// Gradient step α of the mean coefficients (Appendix A, eq. 5.20–5.21) (0.05).
    pub alpha: f64,
    /// Gain α̃ of the current variance metric (eq. 5.11) (0.1).
    pub alpha_var: f64,
    /// Gain α̃B of the background variance metric during warm-up (0.1).
    pub alpha_bg_warmup: f64,
    /// Gain α̃B of the background variance metric after warm-up (eq. 5.12) (0.001).
    pub alpha_bg: f64,
    /// Accepted CIRs of warm-up, the initialising one included: no detection (1000).
    pub warmup: u64,
    /// Initial value h̃_init of both variance metrics (4).
    pub var_init: f64,
    /// N_win: the detection window spans segments l ..= l + N_win (8).
    pub n_win: usize,
    /// N_seg: positive segments the window needs (5).
    pub n_seg: usize,
    /// β > 1: sensitivity factor of the background subtraction (eq. 5.13) (1.3).
    pub beta: f64,
    /// Outlier rule 1 (§4.4): minimum RXPACC as a fraction of the preamble symbols (0.5).
    pub min_rxpacc_fraction: f64,
    /// Outlier rule 2: samples more than this many ns before the first path are checked
    /// against the noise floor (1 ns: the CIR starts to rise ≈ 1 ns before τ_FP, §4.1).
    pub guard_ns: f64,
    /// Outlier rule 2: such a sample may be at most this multiple of h_0 (5).
    pub pre_fp_factor: f64,
    /// Outlier rule 3: the CIR's largest sample must be at least this fraction of the
    /// largest knot coefficient (1/5).
    pub min_peak_ratio: f64,
    /// Outlier rule 3: … and at most this multiple of it (2).
    pub max_peak_ratio: f64,
    /// Beyond the thesis.
    pub extensions: Extensions,
}

/// Switches beyond the published method; each defaults to off.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Extensions {
    /// Keep a slow background mean and detect its change too, so a still person stays visible
    /// (thesis §7.1 suggests it).
    pub still_person: StillPerson,
    /// Compare the variance ratio with its median over the window (an ordered-statistic CFAR)
    /// instead of a fixed β, so the false-alarm rate stays bounded when the noise level moves.
    pub cfar: Cfar,
    /// Judge RXPACC against this channel's typical value instead of the preamble length.
    pub rxpacc_relative: RxpaccRelative,
    /// Report the leading edges of later changes too (a second person farther along the
    /// channel), not only the first.
    pub multi_target: MultiTarget,
    /// Time a leading edge at a constant fraction of its echo's largest height (the excess
    /// variance for the change test, the mean's displacement for the still-person test)
    /// instead of at the first segment above the threshold, so that the delay no longer
    /// depends on how strong the echo is against the threshold.
    pub constant_fraction: ConstantFraction,
}

/// See [`Extensions::constant_fraction`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConstantFraction {
    /// On or off.
    pub enabled: bool,
    /// f ∈ (0, 1): the edge is where the echo's height (h̃ − h̃B for the change test,
    /// |h − h_B| for the still-person test), read back from its largest value in the detection
    /// window, falls below f times that value.
    pub fraction: f64,
}

impl Default for ConstantFraction {
    fn default() -> Self {
        Self {
            enabled: false,
            fraction: 0.5,
        }
    }
}

/// See [`Extensions::multi_target`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MultiTarget {
    /// On or off.
    pub enabled: bool,
    /// Most target paths per CIR, the first included (at most 4).
    pub max: usize,
    /// A later leading edge counts only after this many ns without a positive segment after
    /// the previous detection window.
    pub gap_ns: f64,
}

impl Default for MultiTarget {
    fn default() -> Self {
        Self {
            enabled: false,
            max: 2,
            gap_ns: 1.0,
        }
    }
}

/// See [`Extensions::still_person`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StillPerson {
    /// On or off.
    pub enabled: bool,
    /// Gain of the background mean h_B ← h_B + a·(h − h_B) after warm-up (during warm-up it
    /// uses `alpha_bg_warmup`). 0.0005 per CIR is a time constant of ≈ 10 s at 188 CIRs/s.
    pub alpha_mean_bg: f64,
    /// A segment counts as changed when |h − h_B| at its first knot exceeds this multiple of the
    /// background variance metric h̃B there.
    pub factor: f64,
    /// A leading edge found with the background mean's test more than this many ns before
    /// the change test's own is taken for the imprint of someone who stood there until
    /// recently (h_B still holds them), and the change test's edge is reported instead.
    /// `inf`: never (the edge nearest the first path, whichever test found it).
    pub change_gap_ns: f64,
    /// A leading edge that only the background mean's test finds, where the mean h has lost
    /// amplitude against h_B over its window (Σ (h − h_B) < 0: an echo the background holds
    /// is gone, someone left that spot), is passed over for the next edge.
    pub skip_vacated: bool,
}

impl Default for StillPerson {
    fn default() -> Self {
        Self {
            enabled: false,
            alpha_mean_bg: 0.0005,
            factor: 3.0,
            change_gap_ns: 3.0,
            skip_vacated: true,
        }
    }
}

/// See [`Extensions::cfar`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Cfar {
    /// On or off.
    pub enabled: bool,
    /// A segment is positive when h̃_l / h̃B_l exceeds this multiple of the median of that ratio
    /// over all segments.
    pub factor: f64,
}

impl Default for Cfar {
    fn default() -> Self {
        Self {
            enabled: false,
            factor: 1.5,
        }
    }
}

/// See [`Extensions::rxpacc_relative`].
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RxpaccRelative {
    /// On or off.
    pub enabled: bool,
    /// Reject a CIR whose RXPACC is below this fraction of the channel's typical RXPACC.
    pub fraction: f64,
    /// Gain of the running typical RXPACC over accepted CIRs.
    pub alpha: f64,
}

impl Default for RxpaccRelative {
    fn default() -> Self {
        Self {
            enabled: false,
            fraction: 0.5,
            alpha: 0.01,
        }
    }
}

/// The parameters the default person tracker of fusion-service was measured with
/// (docs/fusion.md): Table 1 with recursive-mean and variance gains doubled (the target path
/// then lags the person by about half as much: 0.1 s instead of 0.2 s), the CFAR threshold (no
/// false tracks in an empty room), the still-person mode (a standing person stays visible;
/// with its imprint gap and vacated spots passed over, a person is not held where they stood),
/// later leading edges (a second person farther along an ellipse is seen too) and
/// constant-fraction timing of the leading edges (a weak echo is not timed later than a strong
/// one).
pub const TRACKING_PROFILE: &str = "alpha = 0.1
alpha_var = 0.2

[extensions.cfar]
enabled = true

[extensions.still_person]
enabled = true

[extensions.multi_target]
enabled = true

[extensions.constant_fraction]
enabled = true
";

/// `over` onto `base`, tables merged key by key.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

impl Default for Params {
    /// Thesis P5 Table 1.
    fn default() -> Self {
        Self {
            before_fp_ns: 4.0,
            after_fp_ns: 36.0,
            knots_per_sample: 4,
            alpha: 0.05,
            alpha_var: 0.1,
            alpha_bg_warmup: 0.1,
            alpha_bg: 0.001,
            warmup: 1000,
            var_init: 4.0,
            n_win: 8,
            n_seg: 5,
            beta: 1.3,
            min_rxpacc_fraction: 0.5,
            guard_ns: 1.0,
            pre_fp_factor: 5.0,
            min_peak_ratio: 0.2,
            max_peak_ratio: 2.0,
            extensions: Extensions::default(),
        }
    }
}

/// A parameter set that cannot work.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ParamsError {
    /// The TOML does not parse, or names a key that does not exist, or has the wrong type.
    #[error("{0}")]
    Toml(String),
    /// A value out of its range.
    #[error("`{key}` {reason}")]
    Invalid {
        /// The key, dotted for nested tables.
        key: &'static str,
        /// What it must be.
        reason: &'static str,
    },
}

impl Params {
    /// Parse a TOML document (every key optional) and validate it. The key `profile` picks
    /// the base the other keys change: `"thesis"` (the default: Table 1) or `"tracking"`
    /// ([`TRACKING_PROFILE`]).
    pub fn from_toml_str(text: &str) -> Result<Self, ParamsError> {
        let mut table: toml::Table =
            toml::from_str(text).map_err(|e| ParamsError::Toml(e.to_string()))?;
        let mut base = match table.remove("profile") {
            None => toml::Table::new(),
            Some(toml::Value::String(p)) if p == "thesis" => toml::Table::new(),
            Some(toml::Value::String(p)) if p == "tracking" => {
                toml::from_str(TRACKING_PROFILE).map_err(|e| ParamsError::Toml(e.to_string()))?
            }
            Some(_) => {
                return Err(ParamsError::Invalid {
                    key: "profile",
                    reason: "must be \"thesis\" or \"tracking\"",
                })
            }
        };
        merge(&mut base, table);
        let p: Params = toml::Value::Table(base)
            .try_into()
            .map_err(|e: toml::de::Error| ParamsError::Toml(e.to_string()))?;
        p.validate()?;
        Ok(p)
    }

    /// The `tracking` profile ([`TRACKING_PROFILE`]).
    pub fn tracking() -> Self {
        Self::from_toml_str("profile = \"tracking\"").unwrap_or_default()
    }

    /// Check every value against its range.
    pub fn validate(&self) -> Result<(), ParamsError> {
        let bad = |key, reason| Err(ParamsError::Invalid { key, reason });
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let gain = |v: f64| v.is_finite() && v > 0.0 && v <= 1.0;
        if !positive(self.before_fp_ns) {
            return bad("before_fp_ns", "must be a positive number of ns");
        }
        if !positive(self.after_fp_ns) {
            return bad("after_fp_ns", "must be a positive number of ns");
        }
        if self.guard_ns.is_nan() || self.guard_ns < 0.0 || self.guard_ns >= self.before_fp_ns {
            return bad("guard_ns", "must lie in [0, before_fp_ns)");
        }
        if !(1..=64).contains(&self.knots_per_sample) {
            return bad("knots_per_sample", "must lie in 1..=64");
        }
        // Gradient descent on the squared innovations is stable for steps below 1 (each knot's
        // weights from one CIR sum to at most 1).
        if !(self.alpha.is_finite() && self.alpha > 0.0 && self.alpha < 1.0) {
            return bad("alpha", "must lie in (0, 1)");
        }
        if !gain(self.alpha_var) {
            return bad("alpha_var", "must lie in (0, 1]");
        }
        if !gain(self.alpha_bg_warmup) {
            return bad("alpha_bg_warmup", "must lie in (0, 1]");
        }
        if !gain(self.alpha_bg) {
            return bad("alpha_bg", "must lie in (0, 1]");
        }
        if self.warmup == 0 {
            return bad("warmup", "must be at least 1 (the initialising CIR)");
        }
        if !(self.var_init.is_finite() && self.var_init >= 0.0) {
            return bad("var_init", "must be a non-negative number");
        }
        if self.n_seg == 0 || self.n_seg > self.n_win + 1 {
            return bad("n_seg", "must lie in 1..=n_win + 1");
        }
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            return bad("beta", "must be a non-negative number");
        }
        if !(self.min_rxpacc_fraction.is_finite()
            && (0.0..=1.0).contains(&self.min_rxpacc_fraction))
        {
            return bad("min_rxpacc_fraction", "must lie in [0, 1]");
        }
        if !positive(self.pre_fp_factor) {
            return bad("pre_fp_factor", "must be positive");
        }
        if !(self.min_peak_ratio.is_finite() && self.min_peak_ratio >= 0.0) {
            return bad("min_peak_ratio", "must be a non-negative number");
        }
        if !(self.max_peak_ratio.is_finite() && self.max_peak_ratio > self.min_peak_ratio) {
            return bad("max_peak_ratio", "must be a number above min_peak_ratio");
        }
        let x = &self.extensions;
        if !gain(x.still_person.alpha_mean_bg) {
            return bad(
                "extensions.still_person.alpha_mean_bg",
                "must lie in (0, 1]",
            );
        }
        if !positive(x.still_person.factor) {
            return bad("extensions.still_person.factor", "must be positive");
        }
        if x.still_person.change_gap_ns.is_nan() || x.still_person.change_gap_ns < 0.0 {
            return bad(
                "extensions.still_person.change_gap_ns",
                "must be a number of ns, 0 or more (inf: never)",
            );
        }
        if !positive(x.cfar.factor) {
            return bad("extensions.cfar.factor", "must be positive");
        }
        if !(x.rxpacc_relative.fraction.is_finite()
            && (0.0..=1.0).contains(&x.rxpacc_relative.fraction))
        {
            return bad("extensions.rxpacc_relative.fraction", "must lie in [0, 1]");
        }
        let f = x.constant_fraction.fraction;
        if !(f.is_finite() && f > 0.0 && f < 1.0) {
            return bad(
                "extensions.constant_fraction.fraction",
                "must lie in (0, 1)",
            );
        }
        if !(1..=4).contains(&x.multi_target.max) {
            return bad("extensions.multi_target.max", "must lie in 1..=4");
        }
        if !(x.multi_target.gap_ns.is_finite() && x.multi_target.gap_ns >= 0.0) {
            return bad("extensions.multi_target.gap_ns", "must be 0 or more ns");
        }
        if !gain(x.rxpacc_relative.alpha) {
            return bad("extensions.rxpacc_relative.alpha", "must lie in (0, 1]");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_thesis_table_1() {
        let p = Params::default();
        assert_eq!(
            (p.before_fp_ns, p.after_fp_ns, p.knots_per_sample),
            (4.0, 36.0, 4)
        );
        assert_eq!(
            (p.alpha, p.alpha_var, p.alpha_bg_warmup, p.alpha_bg),
            (0.05, 0.1, 0.1, 0.001)
        );
        assert_eq!((p.var_init, p.n_win, p.n_seg, p.beta), (4.0, 8, 5, 1.3));
        assert_eq!(p.warmup, 1000);
        assert!(p.validate().is_ok());
        assert_eq!(Params::from_toml_str("").unwrap(), p);
    }

    #[test]
    fn toml_overrides_and_typos() {
        let p = Params::from_toml_str("beta = 1.5\n[extensions.cfar]\nenabled = true\n").unwrap();
        assert_eq!(p.beta, 1.5);
        assert!(p.extensions.cfar.enabled);
        // A misspelt key must not silently leave the default in force.
        let e = Params::from_toml_str("betta = 1.5").unwrap_err();
        assert!(
            matches!(&e, ParamsError::Toml(m) if m.contains("betta")),
            "{e}"
        );
        let e = Params::from_toml_str("n_seg = 12").unwrap_err();
        assert_eq!(
            e,
            ParamsError::Invalid {
                key: "n_seg",
                reason: "must lie in 1..=n_win + 1"
            }
        );
        // The constant fraction must lie strictly between 0 and 1.
        for bad in ["0.0", "1.0", "-0.5", "nan"] {
            assert_eq!(
                Params::from_toml_str(&format!("[extensions.constant_fraction]\nfraction = {bad}")),
                Err(ParamsError::Invalid {
                    key: "extensions.constant_fraction.fraction",
                    reason: "must lie in (0, 1)"
                })
            );
        }
        // The imprint gap: inf switches it off, a negative or NaN gap is refused.
        let p = Params::from_toml_str("[extensions.still_person]\nchange_gap_ns = inf").unwrap();
        assert_eq!(p.extensions.still_person.change_gap_ns, f64::INFINITY);
        assert!(p.extensions.still_person.skip_vacated, "on by default");
        let p = Params::from_toml_str("[extensions.still_person]\nskip_vacated = false").unwrap();
        assert!(!p.extensions.still_person.skip_vacated);
        for bad in ["-1.0", "nan"] {
            let e =
                Params::from_toml_str(&format!("[extensions.still_person]\nchange_gap_ns = {bad}"))
                    .unwrap_err();
            assert!(matches!(
                e,
                ParamsError::Invalid {
                    key: "extensions.still_person.change_gap_ns",
                    ..
                }
            ));
        }
        let e = Params::from_toml_str("[extensions.cfar]\nfactor = -1.0").unwrap_err();
        assert!(matches!(
            e,
            ParamsError::Invalid {
                key: "extensions.cfar.factor",
                ..
            }
        ));
    }

    #[test]
    fn the_tracking_profile_is_table_1_with_six_changes() {
        let t = Params::tracking();
        let table1 = Params::default();
        assert_eq!((t.alpha, t.alpha_var), (0.1, 0.2));
        // The extensions it switches on, each with its own defaults (the imprint gap 3 ns).
        assert_eq!(
            t.extensions,
            Extensions {
                still_person: StillPerson {
                    enabled: true,
                    ..StillPerson::default()
                },
                cfar: Cfar {
                    enabled: true,
                    ..Cfar::default()
                },
                multi_target: MultiTarget {
                    enabled: true,
                    ..MultiTarget::default()
                },
                constant_fraction: ConstantFraction {
                    enabled: true,
                    fraction: 0.5,
                },
                ..Extensions::default()
            }
        );
        assert_eq!(t.extensions.still_person.change_gap_ns, 3.0);
        let undo = Params {
            alpha: table1.alpha,
            alpha_var: table1.alpha_var,
            extensions: Extensions::default(),
            ..t.clone()
        };
        assert_eq!(undo, table1, "nothing else differs");
        // Keys change the profile, nested tables key by key.
        let p = Params::from_toml_str(
            "profile = \"tracking\"\nbeta = 1.5\n[extensions.cfar]\nfactor = 2.0\n",
        )
        .unwrap();
        assert_eq!((p.beta, p.alpha), (1.5, 0.1));
        assert!(p.extensions.cfar.enabled);
        assert_eq!(p.extensions.cfar.factor, 2.0);
        assert_eq!(
            Params::from_toml_str("profile = \"thesis\"").unwrap(),
            table1
        );
        assert!(matches!(
            Params::from_toml_str("profile = \"fast\""),
            Err(ParamsError::Invalid { key: "profile", .. })
        ));
    }
}
