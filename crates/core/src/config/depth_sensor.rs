//! `[depth-sensor]`: the ground-truth depth sensor and where it sits relative to the webcam.

use serde::{Deserialize, Serialize};

use super::camera::{validate_intrinsics, IntrinsicsKeys};
use super::{invalid, ConfigError};
use crate::depth_sensor::PacketPipeline;
use crate::geometry::{Intrinsics, RigidTransform};

/// Which depth sensor.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum DepthBackend {
    /// No depth sensor: stacks carry no depth block.
    None,
    /// The simulated Kinect V2 (always built).
    #[default]
    Sim,
    /// A Kinect V2 through libfreenect2 (feature `kinect2`).
    Kinect2,
}

/// `[depth-sensor]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct DepthSensorConfig {
    /// `none`, `sim` or `kinect2`.
    pub backend: DepthBackend,
    /// Kinect serial; empty = the device at `index`.
    pub serial: String,
    /// Which Kinect when `serial` is empty: its position in libfreenect2's enumeration.
    pub index: u32,
    /// libfreenect2 depth packet pipeline: `auto` (fastest compiled in), `cpu`, `gl`, `cl`,
    /// `cuda`.
    pub pipeline: PacketPipeline,
    /// Depth nearer than this is invalid (libfreenect2's depth configuration), metres.
    pub min_depth_m: f64,
    /// Depth farther than this is invalid, metres (the Kinect V2 reaches ≈ 4.5 m reliably).
    pub max_depth_m: f64,
    /// libfreenect2's bilateral filter (removes some flying pixels).
    pub bilateral_filter: bool,
    /// libfreenect2's edge-aware filter (removes pixels on depth edges).
    pub edge_aware_filter: bool,
    /// The least severe libfreenect2 log line passed on to focusd's log.
    pub log_level: DeviceLogLevel,
    /// Depth frames queued between the sensor thread and the sweep (oldest dropped, counted).
    pub queue_frames: usize,
    /// Depth frames held for one stack's temporal median. A sweep longer than this many
    /// frames (≈ 2 s at 30 Hz for 64) thins what it holds to every other frame, counted as
    /// `depth_frames_thinned`, so the median still spans the whole sweep.
    pub max_frames_per_stack: usize,
    /// `webcam_from_kinect`: where the depth sensor sits relative to the webcam (extrinsic
    /// calibration). Absent: the backend's own (the simulator knows it exactly; a real sensor
    /// does not, and stacks then say the pose is unknown).
    pub pose: Option<PoseConfig>,
    /// The depth camera's intrinsics, overriding what the device reports.
    pub intrinsics: Option<Intrinsics>,
}

impl Default for DepthSensorConfig {
    fn default() -> Self {
        Self {
            backend: DepthBackend::Sim,
            serial: String::new(),
            index: 0,
            pipeline: PacketPipeline::Auto,
            min_depth_m: 0.5,
            max_depth_m: 4.5,
            bilateral_filter: true,
            edge_aware_filter: true,
            log_level: DeviceLogLevel::Warning,
            queue_frames: 4,
            max_frames_per_stack: 64,
            pose: None,
            intrinsics: None,
        }
    }
}

/// How much of a device library's own log reaches focusd's (`depth-sensor.log-level`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceLogLevel {
    /// Nothing.
    None,
    /// Errors only.
    Error,
    /// Warnings and errors.
    #[default]
    Warning,
    /// Informational lines too.
    Info,
    /// Everything.
    Debug,
}

/// `[depth-sensor.pose]`: a rigid transform `webcam_from_kinect` (`p_webcam = R · p_kinect +
/// t`), `OpenCV` frames (x right, y down, z forward).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct PoseConfig {
    /// Row-major 3×3 rotation (orthonormal).
    pub rotation: [[f64; 3]; 3],
    /// Translation, metres.
    pub translation_m: [f64; 3],
}

impl From<PoseConfig> for RigidTransform {
    fn from(p: PoseConfig) -> Self {
        Self {
            rotation: p.rotation,
            translation_m: p.translation_m,
        }
    }
}

impl From<RigidTransform> for PoseConfig {
    fn from(t: RigidTransform) -> Self {
        Self {
            rotation: t.rotation,
            translation_m: t.translation_m,
        }
    }
}

const SENSOR_INTRINSICS_KEYS: IntrinsicsKeys = IntrinsicsKeys {
    width: "depth-sensor.intrinsics.width",
    height: "depth-sensor.intrinsics.height",
    fx: "depth-sensor.intrinsics.fx",
    fy: "depth-sensor.intrinsics.fy",
    cx: "depth-sensor.intrinsics.cx",
    cy: "depth-sensor.intrinsics.cy",
    distortion: "depth-sensor.intrinsics.distortion",
};

impl DepthSensorConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if !(1..=64).contains(&self.queue_frames) {
            return invalid(
                "depth-sensor.queue-frames",
                format!("is {}; use 1–64", self.queue_frames),
            );
        }
        if !(2..=1024).contains(&self.max_frames_per_stack) {
            return invalid(
                "depth-sensor.max-frames-per-stack",
                format!("is {}; use 2–1024", self.max_frames_per_stack),
            );
        }
        if !(self.min_depth_m.is_finite() && self.min_depth_m >= 0.0) {
            return invalid(
                "depth-sensor.min-depth-m",
                format!("is {}; give a distance ≥ 0 in metres", self.min_depth_m),
            );
        }
        if !(self.max_depth_m.is_finite()
            && self.max_depth_m > self.min_depth_m
            && self.max_depth_m <= 20.0)
        {
            return invalid(
                "depth-sensor.max-depth-m",
                format!(
                    "is {}; give a distance above depth-sensor.min-depth-m ({}) and at most 20 m",
                    self.max_depth_m, self.min_depth_m
                ),
            );
        }
        if let Some(p) = &self.pose {
            let t = RigidTransform::from(*p);
            let err = t.orthonormality_error();
            if err.is_nan() || err >= 1e-3 {
                return invalid(
                    "depth-sensor.pose.rotation",
                    format!(
                        "is not a rotation (RᵀR differs from the identity by {err:.3}); give an \
                         orthonormal row-major 3×3 matrix"
                    ),
                );
            }
            if p.translation_m
                .iter()
                .any(|v| !(v.is_finite() && v.abs() < 10.0))
            {
                return invalid(
                    "depth-sensor.pose.translation-m",
                    format!(
                        "is {:?}; give the sensor's offset from the webcam in metres (|t| < 10)",
                        p.translation_m
                    ),
                );
            }
        }
        if let Some(k) = &self.intrinsics {
            validate_intrinsics(k, &SENSOR_INTRINSICS_KEYS)?;
        }
        Ok(())
    }
}
