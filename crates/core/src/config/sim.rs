//! `[sim]`: the simulated webcam and Kinect.

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};
use crate::optics::LensModel;

/// Lens of the simulated webcam (`sim.preset`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum LensPreset {
    /// 50 mm f/1.8 on APS-C ([`LensModel::dslr`]): shallow depth of field.
    #[default]
    Dslr,
    /// A Logitech C920 (3.7 mm, f/2.0, [`LensModel::c920`]): little blur.
    C920,
}

impl LensPreset {
    /// The lens model at an output `width` in pixels. The presets are defined at 640 px
    /// across; at other widths their pixel pitch scales so the field of view stays the same.
    #[must_use]
    pub fn lens_model(self, width: u32) -> LensModel {
        let mut m = match self {
            Self::C920 => LensModel::c920(),
            Self::Dslr => LensModel::dslr(),
        };
        m.lens.pixel_pitch_um *= 640.0 / f64::from(width.max(1));
        m
    }

    /// The name in the configuration (`dslr`, `c920`).
    #[must_use]
    pub const fn name(self) -> &'static str {
        match self {
            Self::C920 => "c920",
            Self::Dslr => "dslr",
        }
    }
}

/// `[sim]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct SimConfig {
    /// Lens preset: `dslr` or `c920`.
    pub preset: LensPreset,
    /// Scene seed.
    pub seed: u64,
    /// Pace frames at `camera.fps` (true) or render as fast as possible (false).
    pub realtime: bool,
    /// Frames the simulated lens needs to settle after a focus change.
    pub lens_settle_frames: u32,
    /// Relative magnification change across the focus range (0 = off).
    pub focus_breathing: f64,
    /// Fault injection: the simulated webcam unplugs itself every this many frames (0 = never).
    pub unplug_every_frames: u64,
    /// Failed reopen attempts after each simulated unplug before the camera is back.
    pub unplug_reopen_failures: u32,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            preset: LensPreset::Dslr,
            seed: 7,
            realtime: true,
            lens_settle_frames: 1,
            focus_breathing: 0.0,
            unplug_every_frames: 0,
            unplug_reopen_failures: 2,
        }
    }
}

impl SimConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if !(0.0..0.5).contains(&self.focus_breathing) {
            return invalid(
                "sim.focus-breathing",
                format!("is {}; use a fraction in [0, 0.5)", self.focus_breathing),
            );
        }
        if self.lens_settle_frames > super::sweep::MAX_SETTLE_FRAMES {
            return invalid(
                "sim.lens-settle-frames",
                format!(
                    "is {}; use 0–{} frames",
                    self.lens_settle_frames,
                    super::sweep::MAX_SETTLE_FRAMES
                ),
            );
        }
        if self.unplug_reopen_failures > 1000 {
            return invalid(
                "sim.unplug-reopen-failures",
                format!("is {}; use 0–1000", self.unplug_reopen_failures),
            );
        }
        Ok(())
    }
}
