//! `[obstacles]`: the obstacle scan every depth producer publishes beside its depth map
//! (`focus-dff` and `focus-infer` alike, with the same settings, through
//! [`crate::depthmap::ObstacleScanner`]).

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};
use crate::depthmap::{BandConfig, MAX_BANDS};

/// `[obstacles]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct ObstaclesConfig {
    /// Vertical bands across the depth map (1–32; a narrower map gets one per column).
    pub bands: u32,
    /// Which quantile of a band's valid depths is reported (0 = the minimum).
    pub quantile: f32,
    /// The fraction of a band's pixels that must hold a depth before it reports one: a
    /// fraction, so a 640×480 depth map and a network's 24×24 one mean the same by it.
    pub min_valid_fraction: f32,
    /// Flag every band whose depth is at most this many metres (the scan's `closer_mask`:
    /// the simplest avoidance loop stops on any set bit); 0 = no flags.
    pub closer_than_m: f32,
}

impl Default for ObstaclesConfig {
    fn default() -> Self {
        Self {
            bands: 16,
            quantile: 0.05,
            min_valid_fraction: 0.0025,
            closer_than_m: 0.0,
        }
    }
}

impl ObstaclesConfig {
    /// The scanner's settings.
    #[must_use]
    pub fn band_config(&self) -> BandConfig {
        BandConfig {
            count: self.bands,
            quantile: self.quantile,
            min_valid_fraction: self.min_valid_fraction,
            rows: None,
            closer_than_m: self.closer_than_m,
        }
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=MAX_BANDS).contains(&(self.bands as usize)) {
            return invalid(
                "obstacles.bands",
                format!("is {}; use 1–{MAX_BANDS}", self.bands),
            );
        }
        if !(0.0..=1.0).contains(&self.quantile) {
            return invalid(
                "obstacles.quantile",
                format!("is {}; use 0–1 (0.05 is a good start)", self.quantile),
            );
        }
        if !(0.0..=1.0).contains(&self.min_valid_fraction) {
            return invalid(
                "obstacles.min-valid-fraction",
                format!(
                    "is {}; use 0–1 (0.0025: 48 of a 640×480 map's 16 bands' 19 200 pixels)",
                    self.min_valid_fraction
                ),
            );
        }
        if !(self.closer_than_m.is_finite() && (0.0..=100.0).contains(&self.closer_than_m)) {
            return invalid(
                "obstacles.closer-than-m",
                format!(
                    "is {}; use 0–100 metres (0 turns the flags off)",
                    self.closer_than_m
                ),
            );
        }
        Ok(())
    }
}
