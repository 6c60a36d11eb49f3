//! `[sim]`: the simulated webcam and Kinect.

use std::path::PathBuf;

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

/// What the simulated webcam looks at (`sim.scene`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SimScene {
    /// Seeded textured planes over a wall with a doorway, with exact depth.
    #[default]
    Procedural,
    /// An RGB-D pair (`[sim.rgbd]`): an all-in-focus image and its depth.
    Rgbd,
    /// A scenario file (`sim.scenario`): a static background with objects moving through
    /// it at configured speeds, rendered per frame.
    Scenario,
}

/// `[sim.rgbd]`: the RGB-D pair the simulator renders when `sim.scene = "rgbd"`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct RgbdSceneConfig {
    /// All-in-focus 8-bit PNG, absolute path; `camera.width`/`height` must be its size.
    pub rgb: PathBuf,
    /// Its depth: 16-bit PNG in millimetres or `.npy` float32 metres, absolute path; 0 (or
    /// NaN) where unknown, which stays unknown in the ground truth.
    pub depth: PathBuf,
    /// Focal length of the image in pixels (default: the lens preset's).
    pub fx_px: Option<f64>,
    /// Principal point x, pixels (default: the image centre).
    pub cx_px: Option<f64>,
    /// Principal point y, pixels (default: the image centre).
    pub cy_px: Option<f64>,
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
    /// Failed reopen attempts after each simulated unplug before the device is back.
    pub unplug_reopen_failures: u32,
    /// Fault injection: the simulated Kinect unplugs itself every this many depth frames
    /// (0 = never); it is back after `unplug-reopen-failures` failed reopens.
    pub depth_unplug_every_frames: u64,
    /// `procedural` or `rgbd`.
    pub scene: SimScene,
    /// The RGB-D pair of `scene = "rgbd"`.
    pub rgbd: Option<RgbdSceneConfig>,
    /// The scenario file of `scene = "scenario"` (TOML, absolute path; its format is the
    /// simulator's `scenario` module's).
    pub scenario: Option<PathBuf>,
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
            depth_unplug_every_frames: 0,
            scene: SimScene::Procedural,
            rgbd: None,
            scenario: None,
        }
    }
}

impl RgbdSceneConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        for (key, p) in [("sim.rgbd.rgb", &self.rgb), ("sim.rgbd.depth", &self.depth)] {
            if !p.is_absolute() {
                return invalid(
                    key,
                    format!(
                        "is {}; give an absolute path (the daemon runs as a service, from /)",
                        p.display()
                    ),
                );
            }
        }
        for (key, v) in [
            ("sim.rgbd.fx-px", self.fx_px),
            ("sim.rgbd.cx-px", self.cx_px),
            ("sim.rgbd.cy-px", self.cy_px),
        ] {
            if v.is_some_and(|v| !(v.is_finite() && v > 0.0 && v < 1e6)) {
                return invalid(key, format!("is {v:?}; use a positive number of pixels"));
            }
        }
        Ok(())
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
        match (self.scene, &self.scenario) {
            (SimScene::Scenario, None) => {
                return invalid(
                    "sim.scene",
                    "is \"scenario\" but sim.scenario names no file; set scenario = \
                     \"/absolute/path/to/scenario.toml\"",
                )
            }
            (SimScene::Scenario, Some(p)) if !p.is_absolute() => {
                return invalid(
                    "sim.scenario",
                    format!(
                        "is {}; give an absolute path (the daemon runs as a service, from /)",
                        p.display()
                    ),
                )
            }
            (SimScene::Procedural | SimScene::Rgbd, Some(_)) => {
                return invalid(
                    "sim.scenario",
                    "is set but sim.scene is not \"scenario\"; set scene = \"scenario\" to \
                     use it",
                )
            }
            _ => {}
        }
        match (self.scene, &self.rgbd) {
            (SimScene::Rgbd, None) => {
                return invalid(
                    "sim.scene",
                    "is \"rgbd\" but there is no [sim.rgbd] with rgb = and depth = paths",
                )
            }
            (SimScene::Procedural | SimScene::Scenario, Some(_)) => {
                return invalid(
                    "sim.rgbd",
                    "is set but sim.scene is not \"rgbd\"; set scene = \"rgbd\" to use it",
                )
            }
            (SimScene::Rgbd, Some(r)) => r.validate()?,
            (SimScene::Procedural | SimScene::Scenario, None) => {}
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

#[cfg(test)]
mod tests {
    use crate::config::Config;
    use std::path::Path;

    #[test]
    fn a_scenario_scene_needs_its_file_by_absolute_path_and_only_then() {
        let parse = |text: &str| Config::from_toml(text, Path::new("t.toml")).map(|_| ());
        parse("[sim]\nscene = \"scenario\"\nscenario = \"/srv/approach.toml\"\n").unwrap();
        for (text, key, why) in [
            (
                "[sim]\nscene = \"scenario\"\n",
                "sim.scene",
                "names no file",
            ),
            (
                "[sim]\nscene = \"scenario\"\nscenario = \"approach.toml\"\n",
                "sim.scenario",
                "absolute",
            ),
            (
                "[sim]\nscenario = \"/srv/approach.toml\"\n",
                "sim.scenario",
                "not \"scenario\"",
            ),
        ] {
            let e = parse(text).unwrap_err().to_string();
            assert!(e.contains(key) && e.contains(why), "{text}: {e}");
        }
    }
}
