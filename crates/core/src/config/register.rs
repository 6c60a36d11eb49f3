//! `[register]`: the registration consumer (`focus-register`): depth-sensor depth in the
//! webcam's pixel grid, cleaned, at the learned model's input and output sizes.

#![expect(
    clippy::many_single_char_names,
    reason = "quaternion and rotation notation: x, y, z, w, n"
)]

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};
use crate::geometry::{Intrinsics, RigidTransform};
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
    /// The webcam's intrinsics from a ROS `camera_info` YAML file (relative to this config
    /// file), overriding those the stacks carry; its image size must be the stream's.
    pub camera_info: Option<PathBuf>,
    /// `camera-info`, read when the file was loaded.
    #[serde(skip)]
    pub webcam_intrinsics: Option<Intrinsics>,
    /// `webcam_from_kinect`, overriding the pose the stacks carry.
    pub webcam_from_kinect: Option<PoseKeys>,
}

/// `[register.webcam-from-kinect]`: where the depth sensor sits relative to the webcam, as a
/// translation and either a unit quaternion or roll-pitch-yaw (ROS conventions; `OpenCV`
/// frames: x right, y down, z forward; `p_webcam = R · p_kinect + t`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct PoseKeys {
    /// Translation, metres.
    pub translation_m: [f64; 3],
    /// Rotation as a unit quaternion `[x, y, z, w]` (ROS order).
    pub quaternion: Option<[f64; 4]>,
    /// Rotation as `[roll, pitch, yaw]` radians: `R = Rz(yaw) · Ry(pitch) · Rx(roll)` (ROS's
    /// fixed-axis convention).
    pub rpy_rad: Option<[f64; 3]>,
}

impl PoseKeys {
    /// The transform (the quaternion normalised).
    #[must_use]
    pub fn transform(&self) -> RigidTransform {
        let rotation = match (self.quaternion, self.rpy_rad) {
            (Some([x, y, z, w]), _) => {
                let n = (x * x + y * y + z * z + w * w).sqrt();
                let (x, y, z, w) = (x / n, y / n, z / n, w / n);
                [
                    [
                        1.0 - 2.0 * (y * y + z * z),
                        2.0 * (x * y - z * w),
                        2.0 * (x * z + y * w),
                    ],
                    [
                        2.0 * (x * y + z * w),
                        1.0 - 2.0 * (x * x + z * z),
                        2.0 * (y * z - x * w),
                    ],
                    [
                        2.0 * (x * z - y * w),
                        2.0 * (y * z + x * w),
                        1.0 - 2.0 * (x * x + y * y),
                    ],
                ]
            }
            (None, Some([roll, pitch, yaw])) => {
                let (sr, cr) = roll.sin_cos();
                let (sp, cp) = pitch.sin_cos();
                let (sy, cy) = yaw.sin_cos();
                [
                    [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                    [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                    [-sp, cp * sr, cp * cr],
                ]
            }
            (None, None) => [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        };
        RigidTransform {
            rotation,
            translation_m: self.translation_m,
        }
    }
}

impl PoseKeys {
    /// The rotation as a unit quaternion `[x, y, z, w]` (ROS order): the one given,
    /// normalised, or the one of the roll-pitch-yaw.
    #[must_use]
    pub fn quaternion_xyzw(&self) -> [f64; 4] {
        match (self.quaternion, self.rpy_rad) {
            (Some([x, y, z, w]), _) => {
                let n = (x * x + y * y + z * z + w * w).sqrt();
                [x / n, y / n, z / n, w / n]
            }
            (None, Some([roll, pitch, yaw])) => {
                let (sr, cr) = (roll / 2.0).sin_cos();
                let (sp, cp) = (pitch / 2.0).sin_cos();
                let (sy, cy) = (yaw / 2.0).sin_cos();
                [
                    sr * cp * cy - cr * sp * sy,
                    cr * sp * cy + sr * cp * sy,
                    cr * cp * sy - sr * sp * cy,
                    cr * cp * cy + sr * sp * sy,
                ]
            }
            (None, None) => [0.0, 0.0, 0.0, 1.0],
        }
    }

    /// Checks the pose under `key` (a TOML table): exactly one rotation, a unit quaternion or
    /// finite angles, a translation under 10 m (`what` says what it is the offset of).
    pub(crate) fn validate(&self, key: &str, what: &str) -> Result<(), ConfigError> {
        match (self.quaternion, self.rpy_rad) {
            (Some(_), Some(_)) | (None, None) => {
                return invalid(
                    key,
                    "needs exactly one of quaternion = [x, y, z, w] and rpy-rad = [roll, \
                     pitch, yaw]",
                )
            }
            (Some(q), None) => {
                let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
                if !(n.is_finite() && (n - 1.0).abs() < 1e-3) {
                    return invalid(
                        format!("{key}.quaternion"),
                        format!("{q:?} has norm {n}; give a unit quaternion [x, y, z, w]"),
                    );
                }
            }
            (None, Some(r)) => {
                if r.iter().any(|v| !v.is_finite()) {
                    return invalid(
                        format!("{key}.rpy-rad"),
                        format!("is {r:?}; give finite angles in radians"),
                    );
                }
            }
        }
        if self
            .translation_m
            .iter()
            .any(|v| !(v.is_finite() && v.abs() < 10.0))
        {
            return invalid(
                format!("{key}.translation-m"),
                format!(
                    "is {:?}; give {what} in metres (|t| < 10)",
                    self.translation_m
                ),
            );
        }
        Ok(())
    }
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
            camera_info: None,
            webcam_intrinsics: None,
            webcam_from_kinect: None,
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

    /// Reads `camera-info` (relative to `dir`).
    pub(crate) fn resolve_files(&mut self, dir: &Path) -> Result<(), ConfigError> {
        if let Some(file) = &self.camera_info {
            self.webcam_intrinsics =
                Some(super::camera_info::read("register.camera-info", file, dir)?);
        }
        Ok(())
    }

    /// What is in force, for the log: the intrinsics' and the pose's source.
    #[must_use]
    pub fn calibration_sources(&self) -> (String, &'static str) {
        (
            self.camera_info.as_ref().map_or_else(
                || "the stacks".to_owned(),
                |p| format!("register.camera-info ({})", p.display()),
            ),
            if self.webcam_from_kinect.is_some() {
                "[register.webcam-from-kinect]"
            } else {
                "the stacks"
            },
        )
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if let Some(p) = &self.webcam_from_kinect {
            p.validate(
                "register.webcam-from-kinect",
                "the sensor's offset from the webcam",
            )?;
        }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_quaternion_and_the_same_roll_pitch_yaw_give_the_same_rotation() {
        // 90° about z (yaw): x → y.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let q = PoseKeys {
            translation_m: [0.1, 0.0, 0.0],
            quaternion: Some([0.0, 0.0, h, h]),
            rpy_rad: None,
        };
        let r = PoseKeys {
            quaternion: None,
            rpy_rad: Some([0.0, 0.0, std::f64::consts::FRAC_PI_2]),
            ..q
        };
        let (a, b) = (q.transform(), r.transform());
        for i in 0..3 {
            for j in 0..3 {
                assert!((a.rotation[i][j] - b.rotation[i][j]).abs() < 1e-12);
            }
        }
        let p = a.apply([1.0, 0.0, 0.0]);
        assert!(
            (p[0] - 0.1).abs() < 1e-12 && (p[1] - 1.0).abs() < 1e-12,
            "{p:?}"
        );
        // A general roll-pitch-yaw is a rotation.
        let g = PoseKeys {
            rpy_rad: Some([0.3, -0.2, 1.1]),
            ..r
        };
        assert!(g.transform().orthonormality_error() < 1e-12);
        // Its quaternion is the same rotation.
        let from_q = PoseKeys {
            quaternion: Some(g.quaternion_xyzw()),
            rpy_rad: None,
            ..g
        };
        let (a, b) = (g.transform(), from_q.transform());
        for i in 0..3 {
            for j in 0..3 {
                assert!(
                    (a.rotation[i][j] - b.rotation[i][j]).abs() < 1e-12,
                    "{a:?} {b:?}"
                );
            }
        }
        let qq = q.quaternion_xyzw();
        assert!(
            qq.iter()
                .zip([0.0, 0.0, h, h])
                .all(|(a, b)| (a - b).abs() < 1e-15),
            "{qq:?}"
        );
    }
}
