//! `[register]`: the registration consumer (`focus-register`): depth-sensor depth in the
//! webcam's pixel grid, cleaned, at the learned model's input and output sizes.

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};
use crate::sample::CleanParams;

/// `[register]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct RegisterConfig {
    /// Model input, pixels: the slices are centre-cropped to this aspect and resized.
    pub input_width: u32,
    /// Model input height.
    pub input_height: u32,
    /// Model output (depth) width, pixels.
    pub output_width: u32,
    /// Model output height.
    pub output_height: u32,
    /// Also carry the cleaned depth over the crop at full webcam resolution.
    pub full_resolution: bool,
    /// Neighbours differing by more than this fraction of a pixel's depth lie on another
    /// surface: flying pixels between two such are removed, and neither the blur nor the
    /// downsampling averages across them.
    pub edge_rel: f32,
    /// Radius of the erosion then dilation of the valid region, pixels (0 = off).
    pub open_radius_px: u32,
    /// Standard deviation of the Gaussian blur of valid depth, pixels (0 = off).
    pub blur_sigma_px: f32,
    /// An output pixel is valid when at least this fraction of its footprint holds valid depth
    /// on its dominant surface.
    pub min_support: f32,
}

impl Default for RegisterConfig {
    fn default() -> Self {
        let c = CleanParams::default();
        Self {
            input_width: 224,
            input_height: 224,
            output_width: 24,
            output_height: 24,
            full_resolution: false,
            edge_rel: c.edge_rel,
            open_radius_px: c.open_radius_px,
            blur_sigma_px: c.blur_sigma_px,
            min_support: c.min_support,
        }
    }
}

impl RegisterConfig {
    /// The cleaning parameters.
    #[must_use]
    pub fn clean_params(&self) -> CleanParams {
        CleanParams {
            edge_rel: self.edge_rel,
            open_radius_px: self.open_radius_px,
            blur_sigma_px: self.blur_sigma_px,
            min_support: self.min_support,
        }
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        for (key, v) in [
            ("register.input-width", self.input_width),
            ("register.input-height", self.input_height),
            ("register.output-width", self.output_width),
            ("register.output-height", self.output_height),
        ] {
            if !(1..=4096).contains(&v) {
                return invalid(key, format!("is {v}; use 1–4096 pixels"));
            }
        }
        if !(self.edge_rel > 0.0 && self.edge_rel < 1.0) {
            return invalid(
                "register.edge-rel",
                format!(
                    "is {}; use a fraction between 0 and 1 (e.g. 0.05)",
                    self.edge_rel
                ),
            );
        }
        if self.open_radius_px > 16 {
            return invalid(
                "register.open-radius-px",
                format!("is {}; use 0–16", self.open_radius_px),
            );
        }
        if !(self.blur_sigma_px >= 0.0 && self.blur_sigma_px <= 16.0) {
            return invalid(
                "register.blur-sigma-px",
                format!("is {}; use 0–16 pixels", self.blur_sigma_px),
            );
        }
        if !(self.min_support > 0.0 && self.min_support <= 1.0) {
            return invalid(
                "register.min-support",
                format!("is {}; use a fraction in (0, 1]", self.min_support),
            );
        }
        Ok(())
    }
}
