//! `[camera]`: the webcam, and the facts about it that calibration finds (intrinsics, lens
//! model, focus breathing).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};
use crate::format::CaptureFormat;
use crate::geometry::Intrinsics;
use crate::optics::{FocusModel, LensModel, ThinLens, MIN_SENSOR_DISTANCE_PER_FOCAL_LENGTH};

/// Which webcam backend.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum CameraBackend {
    /// The physically based simulator (always built).
    #[default]
    Sim,
    /// A V4L2 device (feature `v4l2`).
    V4l2,
}

/// `[camera]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct CameraConfig {
    /// `sim` or `v4l2`.
    pub backend: CameraBackend,
    /// Device node or `/dev/v4l/by-id/…` link (V4L2).
    pub device: PathBuf,
    /// USB serial to match instead of `device` (V4L2); empty = use `device`.
    pub serial: String,
    /// Frame width, pixels.
    pub width: u32,
    /// Frame height, pixels.
    pub height: u32,
    /// Frame rate.
    pub fps: f64,
    /// Capture pixel format: `YUYV`, `MJPG`, `GREY` or `RGB3`.
    pub pixel_format: CaptureFormat,
    /// Name of the V4L2 control the sweep drives.
    pub sweep_control: String,
    /// Fixed exposure in µs; absent = lock the exposure the camera has at start.
    pub exposure_micros: Option<u32>,
    /// Streaming buffers (4–32).
    pub buffers: u32,
    /// Calibrated intrinsics (pinhole + plumb-bob distortion) at some resolution; scaled to the
    /// capture size. Absent: the backend's own (the simulator knows them exactly).
    pub intrinsics: Option<Intrinsics>,
    /// A ROS `camera_info` YAML file (as `camera_calibration` writes it) with the intrinsics,
    /// instead of `[camera.intrinsics]`; relative to this file's directory.
    pub intrinsics_file: Option<PathBuf>,
    /// The lens focus model (`focus-dff calibrate --write` fills it in). Absent: the backend's
    /// own (the simulator knows it exactly).
    pub lens: Option<LensConfig>,
    /// Focus breathing: relative image magnification per focus-control unit, measured from the
    /// lens model's `control-min` (`focus-dff calibrate-breathing --write` fills it in); 0 =
    /// none (or, on the simulator, its exact value).
    pub breathing_per_control: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            backend: CameraBackend::Sim,
            device: PathBuf::from("/dev/focusd/webcam"),
            serial: String::new(),
            width: 640,
            height: 480,
            fps: 30.0,
            pixel_format: CaptureFormat::Yuyv,
            sweep_control: "focus_absolute".to_owned(),
            exposure_micros: None,
            buffers: 4,
            intrinsics: None,
            intrinsics_file: None,
            lens: None,
            breathing_per_control: 0.0,
        }
    }
}

/// Checks intrinsics from the configuration; `keys` names their table in messages.
pub(crate) fn validate_intrinsics(
    k: &Intrinsics,
    keys: &IntrinsicsKeys,
) -> Result<(), ConfigError> {
    if !(1..=crate::sweep::MAX_IMAGE_SIDE).contains(&k.width) {
        return invalid(keys.width, format!("is {}; use 1–8192 pixels", k.width));
    }
    if !(1..=crate::sweep::MAX_IMAGE_SIDE).contains(&k.height) {
        return invalid(keys.height, format!("is {}; use 1–8192 pixels", k.height));
    }
    for (key, v) in [(keys.fx, k.fx), (keys.fy, k.fy)] {
        if !(v.is_finite() && v > 0.0) {
            return invalid(
                key,
                format!("is {v}; a focal length is a positive number of pixels"),
            );
        }
    }
    for (key, v, side) in [(keys.cx, k.cx, k.width), (keys.cy, k.cy, k.height)] {
        if !(v.is_finite() && (0.0..=f64::from(side)).contains(&v)) {
            return invalid(
                key,
                format!("is {v}; the principal point lies inside the image (0–{side})"),
            );
        }
    }
    if k.distortion
        .iter()
        .any(|d| !d.is_finite() || d.abs() > 100.0)
    {
        return invalid(
            keys.distortion,
            format!("is {:?}; give finite plumb-bob coefficients", k.distortion),
        );
    }
    Ok(())
}

/// Dotted keys of an intrinsics table, for messages.
pub(crate) struct IntrinsicsKeys {
    pub width: &'static str,
    pub height: &'static str,
    pub fx: &'static str,
    pub fy: &'static str,
    pub cx: &'static str,
    pub cy: &'static str,
    pub distortion: &'static str,
}

const CAMERA_INTRINSICS_KEYS: IntrinsicsKeys = IntrinsicsKeys {
    width: "camera.intrinsics.width",
    height: "camera.intrinsics.height",
    fx: "camera.intrinsics.fx",
    fy: "camera.intrinsics.fy",
    cx: "camera.intrinsics.cx",
    cy: "camera.intrinsics.cy",
    distortion: "camera.intrinsics.distortion",
};

/// `[camera.lens]`: a lens focus model: the focus control maps linearly to the lens-to-sensor
/// distance, which the thin-lens equation turns into the in-focus distance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct LensConfig {
    /// Focal length in mm (datasheet; the calibration keeps it fixed).
    pub focal_length_mm: f64,
    /// Aperture f-number (informational; depth does not use it).
    #[serde(default)]
    pub f_number: Option<f64>,
    /// Pixel pitch at the capture resolution in µm (gives pinhole intrinsics when
    /// `[camera.intrinsics]` is absent).
    #[serde(default)]
    pub pixel_pitch_um: Option<f64>,
    /// Focus control value of the first model point.
    pub control_min: i32,
    /// Focus control value of the second model point.
    pub control_max: i32,
    /// Lens-to-sensor distance at `control-min`, mm.
    pub sensor_distance_at_min_mm: f64,
    /// Lens-to-sensor distance at `control-max`, mm.
    pub sensor_distance_at_max_mm: f64,
}

impl From<LensConfig> for LensModel {
    /// Unknown f-number and pixel pitch become NaN (depth from focus does not use them).
    fn from(l: LensConfig) -> Self {
        Self {
            lens: ThinLens {
                focal_length_mm: l.focal_length_mm,
                f_number: l.f_number.unwrap_or(f64::NAN),
                pixel_pitch_um: l.pixel_pitch_um.unwrap_or(f64::NAN),
            },
            focus: FocusModel {
                control_min: l.control_min,
                control_max: l.control_max,
                sensor_distance_at_min_mm: l.sensor_distance_at_min_mm,
                sensor_distance_at_max_mm: l.sensor_distance_at_max_mm,
            },
        }
    }
}

impl From<LensModel> for LensConfig {
    /// NaN (unknown) f-number and pixel pitch are left out.
    fn from(m: LensModel) -> Self {
        let known = |v: f64| v.is_finite().then_some(v);
        Self {
            focal_length_mm: m.lens.focal_length_mm,
            f_number: known(m.lens.f_number),
            pixel_pitch_um: known(m.lens.pixel_pitch_um),
            control_min: m.focus.control_min,
            control_max: m.focus.control_max,
            sensor_distance_at_min_mm: m.focus.sensor_distance_at_min_mm,
            sensor_distance_at_max_mm: m.focus.sensor_distance_at_max_mm,
        }
    }
}

impl LensConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        let f = self.focal_length_mm;
        if !(f.is_finite() && f > 0.0 && f < 1000.0) {
            return invalid(
                "camera.lens.focal-length-mm",
                format!("is {f}; give the lens's focal length in mm (0–1000)"),
            );
        }
        for (key, v) in [
            ("camera.lens.f-number", self.f_number),
            ("camera.lens.pixel-pitch-um", self.pixel_pitch_um),
        ] {
            if v.is_some_and(|v| !(v.is_finite() && v > 0.0 && v < 1000.0)) {
                return invalid(
                    key,
                    format!("is {v:?}; give a positive value or leave it out"),
                );
            }
        }
        for (key, v) in [
            (
                "camera.lens.sensor-distance-at-min-mm",
                self.sensor_distance_at_min_mm,
            ),
            (
                "camera.lens.sensor-distance-at-max-mm",
                self.sensor_distance_at_max_mm,
            ),
        ] {
            let nearest = MIN_SENSOR_DISTANCE_PER_FOCAL_LENGTH * f;
            if !(v.is_finite() && v >= nearest && v < 100.0 * f) {
                return invalid(
                    key,
                    format!(
                        "is {v:?}; a lens-to-sensor distance is about the focal length ({f} mm) or \
                         more (at least {nearest} mm, a little beyond infinity focus) and not far \
                         beyond it: run `focus-dff calibrate --write`"
                    ),
                );
            }
        }
        Ok(())
    }
}

/// Largest |breathing| per control unit: a lens breathes by a fraction of a percent per step.
pub const MAX_BREATHING_PER_CONTROL: f64 = 1e-3;

impl CameraConfig {
    /// Reads `intrinsics-file` (relative to `dir`) into `intrinsics`.
    pub(crate) fn resolve_files(&mut self, dir: &Path) -> Result<(), ConfigError> {
        let Some(file) = &self.intrinsics_file else {
            return Ok(());
        };
        if self.intrinsics.is_some() {
            return invalid(
                "camera.intrinsics-file",
                "is set together with [camera.intrinsics]; keep one of them",
            );
        }
        self.intrinsics = Some(super::camera_info::read(
            "camera.intrinsics-file",
            file,
            dir,
        )?);
        Ok(())
    }

    /// The intrinsics the configuration gives, at the capture size.
    #[must_use]
    pub fn intrinsics_at_capture_size(&self) -> Option<Intrinsics> {
        self.intrinsics
            .map(|k| k.scaled_to(self.width, self.height))
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        let max = crate::sweep::MAX_IMAGE_SIDE;
        if !(16..=max).contains(&self.width) {
            return invalid(
                "camera.width",
                format!("is {}; use 16–{max} pixels", self.width),
            );
        }
        if !(16..=max).contains(&self.height) {
            return invalid(
                "camera.height",
                format!("is {}; use 16–{max} pixels", self.height),
            );
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= 1000.0) {
            return invalid(
                "camera.fps",
                format!("is {}; use a rate in (0, 1000]", self.fps),
            );
        }
        if self.sweep_control.is_empty() {
            return invalid(
                "camera.sweep-control",
                "is empty; name a V4L2 control such as \"focus_absolute\"",
            );
        }
        if !(4..=32).contains(&self.buffers) {
            return invalid(
                "camera.buffers",
                format!("is {}; use 4–32 streaming buffers", self.buffers),
            );
        }
        if self.exposure_micros == Some(0) {
            return invalid(
                "camera.exposure-micros",
                "is 0; give the exposure in µs, or leave it out to lock the current one",
            );
        }
        if let Some(k) = &self.intrinsics {
            validate_intrinsics(k, &CAMERA_INTRINSICS_KEYS)?;
            let (a, b) = (
                f64::from(k.width) / f64::from(k.height),
                f64::from(self.width) / f64::from(self.height),
            );
            if (a - b).abs() > 0.01 * b {
                return invalid(
                    "camera.intrinsics.width",
                    format!(
                        "{}×{} has another aspect ratio than the capture size {}×{}; calibrate at \
                         the capture size (or one scaled from it)",
                        k.width, k.height, self.width, self.height
                    ),
                );
            }
        }
        if let Some(l) = &self.lens {
            l.validate()?;
        }
        let k = self.breathing_per_control;
        if !(k.is_finite() && k.abs() < MAX_BREATHING_PER_CONTROL) {
            return invalid(
                "camera.breathing-per-control",
                format!(
                    "is {k}; a lens breathes by a fraction of a percent per control step \
                     (|k| < {MAX_BREATHING_PER_CONTROL}); run `focus-dff calibrate-breathing` or \
                     set 0"
                ),
            );
        }
        Ok(())
    }
}
