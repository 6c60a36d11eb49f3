//! `[dff]`: the classical depth-from-focus consumer, and the focus measures it offers.

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};

/// A focus measure operator (Pertuz et al. 2013), by its configuration name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum FocusMeasure {
    /// Modified Laplacian summed over the window (`sml`: Nayar's sum-modified-Laplacian,
    /// Pertuz `LAPM`): `|2I − I(x−1) − I(x+1)| + |2I − I(y−1) − I(y+1)|`.
    #[default]
    #[serde(rename = "sml")]
    ModifiedLaplacian,
    /// Tenengrad (`tenengrad`, Pertuz `TENG`): Sobel gradient energy `Gx² + Gy²`.
    #[serde(rename = "tenengrad")]
    Tenengrad,
    /// Variance of the 4-neighbour Laplacian over the window (`laplacian-variance`, Pertuz
    /// `LAPV`).
    #[serde(rename = "laplacian-variance")]
    VarianceOfLaplacian,
    /// Grey-level variance over the window (`grey-variance`, Pertuz `GLVA`).
    #[serde(rename = "grey-variance")]
    GreyLevelVariance,
}

impl FocusMeasure {
    /// Every measure, in a fixed order (benchmarks and tests iterate over it).
    pub const ALL: [Self; 4] = [
        Self::ModifiedLaplacian,
        Self::Tenengrad,
        Self::VarianceOfLaplacian,
        Self::GreyLevelVariance,
    ];

    /// The name in the configuration (`sml`, `tenengrad`, `laplacian-variance`,
    /// `grey-variance`).
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::ModifiedLaplacian => "sml",
            Self::Tenengrad => "tenengrad",
            Self::VarianceOfLaplacian => "laplacian-variance",
            Self::GreyLevelVariance => "grey-variance",
        }
    }

    /// The abbreviation of Pertuz et al. (`LAPM`, `TENG`, `LAPV`, `GLVA`), which the
    /// benchmark's independent reference implementation names them by.
    #[must_use]
    pub const fn pertuz_name(self) -> &'static str {
        match self {
            Self::ModifiedLaplacian => "LAPM",
            Self::Tenengrad => "TENG",
            Self::VarianceOfLaplacian => "LAPV",
            Self::GreyLevelVariance => "GLVA",
        }
    }

    /// A noise floor for the peak focus energy (luma in 0–255 grey levels): roughly the response
    /// of the measure to sensor noise of 1–1.5 grey levels standard deviation on a flat patch
    /// (`dff.min-energy` when that is left out).
    #[must_use]
    pub const fn default_min_energy(self) -> f32 {
        match self {
            // E|ML| of white noise σ: 2·σ·√6·√(2/π) ≈ 3.9σ.
            Self::ModifiedLaplacian => 6.0,
            // E[Gx² + Gy²] of white noise σ: 24σ².
            Self::Tenengrad => 50.0,
            // Var[L] of white noise σ: 20σ².
            Self::VarianceOfLaplacian => 40.0,
            Self::GreyLevelVariance => 2.0,
        }
    }
}

impl std::fmt::Display for FocusMeasure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for FocusMeasure {
    type Err = String;

    /// The configuration name, or the Pertuz abbreviation (any case).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|m| m.name() == s || m.pertuz_name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                format!("{s:?} is not a focus measure; use sml, tenengrad, laplacian-variance or grey-variance")
            })
    }
}

/// How the focus curve's peak is refined between slices, from the peak `f0` and its two
/// neighbours `f−`, `f+` (`dff.interpolation`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PeakInterpolation {
    /// The best slice as it is.
    None,
    /// Parabola through the peak and its two neighbours.
    Parabolic,
    /// Gaussian through the peak and its two neighbours (parabola in `ln f`), falling back to
    /// the parabola where the logarithm is undefined or not concave.
    #[default]
    Gaussian,
    /// Parabola through `1/f` (the measure falling as the inverse of a blur that grows
    /// linearly away from focus, a heavier tail than the Gaussian's), falling back to the
    /// parabola where `1/f` is undefined or not convex. Measured better than `gaussian` on
    /// the simulator's noisy `c920` scenes and most noisy `dslr` ones, worse on noise-free
    /// `dslr` renders (README, "Depth from focus").
    Reciprocal,
}

/// Allowed focus window sides, pixels (odd).
pub const WINDOW_PX: std::ops::RangeInclusive<u32> = 1..=63;
/// Allowed tap distances of the modified Laplacian, pixels.
pub const STEP_PX: std::ops::RangeInclusive<u32> = 1..=4;

/// `[dff]`: the classical depth-from-focus consumer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct DffConfig {
    /// Focus measure: `sml`, `tenengrad`, `laplacian-variance` or `grey-variance`.
    pub measure: FocusMeasure,
    /// Window side in pixels (odd, 1–63).
    pub window_px: u32,
    /// Pixels below this confidence are published as invalid.
    pub min_confidence: f32,
    /// Tap distance of the modified Laplacian in pixels (1–4); larger steps see coarser texture.
    pub step_px: u32,
    /// Peak refinement between slices: `gaussian`, `reciprocal`, `parabolic` or `none`.
    pub interpolation: PeakInterpolation,
    /// Choose the tap distance from the sweep instead: the blur change between neighbouring
    /// slices, halved, within 2–4 pixels (a sparse sweep wants coarser texture).
    pub step_from_sweep: bool,
    /// Noise floor on the peak focus energy (window mean, grey levels); absent = the measure's
    /// own default. With `estimate-noise` the floor also rises with the stack's own noise.
    pub min_energy: Option<f32>,
    /// Estimate the sensor noise from every stack and make the noise floor and the confidence
    /// follow it (a webcam's noise changes with gain and light).
    pub estimate_noise: bool,
    /// Worker threads of the depth computation (0 = one per core).
    pub threads: usize,
}

impl Default for DffConfig {
    fn default() -> Self {
        Self {
            measure: FocusMeasure::ModifiedLaplacian,
            window_px: 9,
            min_confidence: 0.4,
            step_px: 2,
            interpolation: PeakInterpolation::Gaussian,
            step_from_sweep: true,
            min_energy: None,
            estimate_noise: false,
            threads: 2,
        }
    }
}

impl DffConfig {
    /// The noise floor in use: `min-energy`, else the measure's default.
    #[must_use]
    pub fn min_energy(&self) -> f32 {
        self.min_energy
            .unwrap_or_else(|| self.measure.default_min_energy())
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if self.window_px.is_multiple_of(2) || !WINDOW_PX.contains(&self.window_px) {
            return invalid(
                "dff.window-px",
                format!(
                    "is {}; use an odd size {}–{}",
                    self.window_px,
                    WINDOW_PX.start(),
                    WINDOW_PX.end()
                ),
            );
        }
        if !(0.0..=1.0).contains(&self.min_confidence) {
            return invalid(
                "dff.min-confidence",
                format!("is {}; use 0–1", self.min_confidence),
            );
        }
        if !STEP_PX.contains(&self.step_px) {
            return invalid(
                "dff.step-px",
                format!(
                    "is {}; use {}–{}",
                    self.step_px,
                    STEP_PX.start(),
                    STEP_PX.end()
                ),
            );
        }
        if self
            .min_energy
            .is_some_and(|e| !(e.is_finite() && (0.0..1e6).contains(&e)))
        {
            return invalid(
                "dff.min-energy",
                format!(
                    "is {:?}; use a finite value ≥ 0 or leave it out",
                    self.min_energy
                ),
            );
        }
        if self.threads > 256 {
            return invalid("dff.threads", format!("is {}; use 0–256", self.threads));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn measures_have_one_name_each_and_parse_from_it() {
        for m in FocusMeasure::ALL {
            assert_eq!(m.name().parse::<FocusMeasure>(), Ok(m));
            assert_eq!(
                m.pertuz_name().to_lowercase().parse::<FocusMeasure>(),
                Ok(m)
            );
            let toml = format!("measure = \"{m}\"\n");
            let d: DffConfig = toml::from_str(&toml).unwrap();
            assert_eq!(d.measure, m);
        }
        assert!("fft".parse::<FocusMeasure>().is_err());
    }

    #[test]
    fn interpolations_parse_from_their_kebab_case_names_and_nothing_else() {
        for (name, want) in [
            ("none", PeakInterpolation::None),
            ("parabolic", PeakInterpolation::Parabolic),
            ("gaussian", PeakInterpolation::Gaussian),
            ("reciprocal", PeakInterpolation::Reciprocal),
        ] {
            let d: DffConfig = toml::from_str(&format!("interpolation = \"{name}\"\n")).unwrap();
            assert_eq!(d.interpolation, want);
        }
        let e = toml::from_str::<DffConfig>("interpolation = \"cubic\"\n").unwrap_err();
        assert!(e.to_string().contains("reciprocal"), "{e}");
        assert_eq!(
            DffConfig::default().interpolation,
            PeakInterpolation::Gaussian
        );
    }
}
