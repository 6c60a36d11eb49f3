//! Physically based simulator of the focusd rig: a focus-sweeping webcam and a Kinect V2,
//! both looking at the same seeded scene, with exact ground truth.
//!
//! It exists so that the daemon, CI and every accuracy goal of the project have a backend
//! that obeys optics: frames are rendered with the thin-lens blur of
//! [`focusd_core::optics::LensModel`], not merely filtered, so depth from focus can be
//! scored against the exact depth the scene was built from.
//!
//! * [`SimCamera`] implements [`focusd_core::device::Camera`]: it renders the scene with
//!   occlusion-aware layered defocus for the commanded focus value (cached per value; the
//!   scene is static), then adds fresh shot and read noise and quantises to 8 bits for every
//!   frame. Frames after a focus change blend the old and the new focus state while the
//!   lens "settles", and focus breathing can be switched on.
//! * [`SimKinect`] implements [`focusd_core::device::DepthSensor`]: 512×424 depth with
//!   Kinect V2-like intrinsics and distortion from the same geometry, seen from its own
//!   pose, with distance-dependent noise, emitter shadows, grazing-angle and range dropouts
//!   and flying pixels.
//! * Scenes are either procedural ([`SceneKind::Planes`]: textured planes, fronto-parallel
//!   and slanted, over a wall with a doorway) or any RGB-D pair ([`SceneKind::Rgbd`]).
//!
//! Frames: `OpenCV` camera convention (x right, y down, z forward), pixel centres at integer
//! coordinates, depth as z in metres. The renderer works in linear intensity (no tone curve
//! is applied; RGB-D inputs are taken as linear).
#![forbid(unsafe_code)]
#![expect(
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss,
    clippy::cast_precision_loss,
    clippy::cast_possible_wrap,
    reason = "pixel code converts between indices and f32/f64 coordinates throughout; every \
              conversion is of a value already clamped to the image (at most 8192 + 256 px \
              a side) or to 0..=255"
)]
#![expect(
    clippy::many_single_char_names,
    clippy::similar_names,
    reason = "optics and image code reads best with the textbook symbols (x, y, u, v, w, h, \
              k, r, fx/fy)"
)]

mod camera;
mod clock;
mod io;
mod kinect;
mod moving;
mod noise;
pub use noise::normal_quantiles;
pub mod render;
mod rgbd;
pub mod scenario;
pub mod scene;
mod texture;

use std::path::PathBuf;

use focusd_core::config::LensPreset;
use focusd_core::device::ControlRange;
use focusd_core::geometry::{Intrinsics, RigidTransform};
use focusd_core::optics::LensModel;

pub use camera::SimCamera;
pub use io::read_npy_f32;
pub use kinect::{
    distance_to_scene, kinect_pixel_to_webcam, kinect_v2_intrinsics, KinectConfig, SimKinect,
};
pub use rgbd::RgbdImage;
pub use scenario::{Background, MovingObject, Scenario, ScenarioError};
pub use texture::TextureKind;

/// What the cameras look at.
#[derive(Debug, Clone, PartialEq)]
pub enum SceneKind {
    /// Seeded procedural scene: 5–7 textured planes (fronto-parallel and slanted, 0.45–3.6 m,
    /// occluding each other; 1/f noise, dead leaves, stripes, checkers, one textureless) in
    /// front of a textured wall at 3.8–4.3 m with a doorway onto a far wall at 6 m.
    Planes,
    /// An all-in-focus image plus its depth map, seen by the webcam.
    Rgbd {
        /// 8-bit RGB (or grey) PNG, taken as linear intensity.
        rgb: PathBuf,
        /// Depth: 16-bit PNG in millimetres, or `.npy` float32/float64 in metres, same size
        /// as `rgb`; `0` (or non-finite) marks invalid pixels: the renderer draws them at the
        /// farthest depth, the ground truth and the fake Kinect keep them invalid.
        depth: PathBuf,
        /// Intrinsics of the RGB-D image; `None`: the lens's `fx = fy`, centred principal
        /// point.
        intrinsics: Option<Intrinsics>,
    },
    /// A [`Scenario`]: a static background with objects moving through it, rendered per
    /// frame at the frame's time.
    Scenario(Scenario),
}

impl SceneKind {
    /// An RGB-D scene of a `width × height` image with focal length `fx_px` (`fx = fy`) and a
    /// principal point that defaults to the image centre, no distortion.
    #[must_use]
    pub fn rgbd(
        rgb: PathBuf,
        depth: PathBuf,
        (width, height): (u32, u32),
        fx_px: f64,
        (cx_px, cy_px): (Option<f64>, Option<f64>),
    ) -> Self {
        Self::Rgbd {
            rgb,
            depth,
            intrinsics: Some(Intrinsics {
                width,
                height,
                fx: fx_px,
                fy: fx_px,
                cx: cx_px.unwrap_or((f64::from(width) - 1.0) / 2.0),
                cy: cy_px.unwrap_or((f64::from(height) - 1.0) / 2.0),
                distortion: [0.0; 5],
            }),
        }
    }
}

/// Everything that defines a simulated rig. Two objects built from equal configs produce
/// byte-identical frames for the same call sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct SimRig {
    /// Seed of the scene and of every noise stream.
    pub seed: u64,
    /// Webcam output width in pixels (must match the image for [`SceneKind::Rgbd`]).
    pub width: u32,
    /// Webcam output height in pixels.
    pub height: u32,
    /// Webcam lens.
    pub preset: LensPreset,
    /// Scene.
    pub scene: SceneKind,
    /// Webcam frame rate in frames per second.
    pub fps: f64,
    /// Pace `next_frame` to `fps` (and the Kinect to 30 Hz) against `CLOCK_MONOTONIC`;
    /// `false`: deliver as fast as possible.
    pub realtime: bool,
    /// Frames the lens needs to settle after a focus change: the first `settle_frames` frames
    /// after a change blend the old and new focus states with weights `k/(settle_frames+1)`,
    /// `k = 1..=settle_frames`.
    pub settle_frames: u32,
    /// Magnification change across the focus range (`0.02`: 2 % larger at control max than
    /// at control min, about the principal point); `0` = off.
    pub focus_breathing: f64,
    /// Read noise, standard deviation in 8-bit digital numbers (DN).
    pub read_noise: f64,
    /// Add photon shot noise (variance = signal / `electrons_per_dn`, in DN²).
    pub shot_noise: bool,
    /// Conversion gain for shot noise: electrons per DN (full scale 255 DN).
    pub electrons_per_dn: f64,
    /// Exposure reported in every [`focusd_core::device::FrameMeta`], microseconds.
    pub exposure_micros: u32,
    /// Granularity of the focus control (a C920 reports 5).
    pub control_step: i32,
    /// Blur-diameter step in pixels between adjacent depth layers of the renderer (a radius
    /// step of half that); smaller is more exact and slower.
    pub layer_step_px: f64,
    /// Most focus values whose noise-free rendering is kept (≈ 1.8 MB each at 640×480).
    pub cache_slices: usize,
    /// `webcam_from_kinect`: maps points in the Kinect's depth frame to the webcam frame.
    /// Default: identity rotation, translation `(0, +0.05, 0)` m — the webcam sits 5 cm
    /// *above* the Kinect, and with y pointing down the Kinect's origin is at y = +0.05 m in
    /// the webcam frame.
    pub kinect_pose: RigidTransform,
    /// Fake Kinect V2 parameters.
    pub kinect: KinectConfig,
    /// Fault injection: the camera unplugs itself every this many frames (0 = never), like a
    /// USB cable pulled mid-sweep, so the daemon's reconnect path runs on the simulator too.
    pub unplug_every_frames: u64,
    /// Failed `reopen` attempts after each simulated unplug before the device is back (webcam
    /// and Kinect alike).
    pub unplug_reopen_failures: u32,
    /// Fault injection: the fake Kinect unplugs itself every this many depth frames
    /// (0 = never).
    pub kinect_unplug_every_frames: u64,
}

impl Default for SimRig {
    fn default() -> Self {
        Self {
            seed: 0,
            width: 640,
            height: 480,
            preset: LensPreset::C920,
            scene: SceneKind::Planes,
            fps: 30.0,
            realtime: true,
            settle_frames: 2,
            focus_breathing: 0.0,
            read_noise: 1.0,
            shot_noise: true,
            electrons_per_dn: 8.0,
            exposure_micros: 20_000,
            control_step: 5,
            layer_step_px: 1.0,
            cache_slices: 64,
            kinect_pose: RigidTransform {
                rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
                translation_m: [0.0, 0.05, 0.0],
            },
            kinect: KinectConfig::default(),
            unplug_every_frames: 0,
            unplug_reopen_failures: 2,
            kinect_unplug_every_frames: 0,
        }
    }
}

impl SimRig {
    /// The webcam's lens model at the configured width (for an RGB-D input with intrinsics,
    /// the pixel pitch its `fx` implies).
    #[must_use]
    pub fn lens_model(&self) -> LensModel {
        let mut lens = self.preset.lens_model(self.width);
        // An RGB-D input's focal length in pixels sets the pixel pitch, so the blur in pixels
        // follows the image's own scale.
        if let SceneKind::Rgbd {
            intrinsics: Some(k),
            ..
        } = &self.scene
        {
            if k.fx.is_finite() && k.fx > 0.0 {
                lens.lens.pixel_pitch_um = lens.lens.focal_length_mm * 1000.0 / k.fx;
            }
        }
        lens
    }

    /// Pinhole intrinsics of the webcam: `fx = fy` from the lens (or the RGB-D input's),
    /// principal point at the image centre, no distortion.
    #[must_use]
    pub fn webcam_intrinsics(&self) -> Intrinsics {
        if let SceneKind::Rgbd {
            intrinsics: Some(k),
            ..
        } = &self.scene
        {
            return *k;
        }
        let f = self.lens_model().lens.focal_length_px();
        Intrinsics {
            width: self.width,
            height: self.height,
            fx: f,
            fy: f,
            cx: (f64::from(self.width) - 1.0) / 2.0,
            cy: (f64::from(self.height) - 1.0) / 2.0,
            distortion: [0.0; 5],
        }
    }

    /// The focus control range the simulated webcam reports.
    #[must_use]
    pub fn sweep_control(&self) -> ControlRange {
        let f = self.lens_model().focus;
        ControlRange {
            min: f.control_min.min(f.control_max),
            max: f.control_max.max(f.control_min),
            step: self.control_step.max(1),
            default: f.control_min.min(f.control_max),
        }
    }

    /// Checks the rig's parameters, as [`SimCamera::new`] does before building its world.
    ///
    /// # Errors
    /// [`SimError::InvalidConfig`] naming the bad parameter.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |what: String| Err(SimError::InvalidConfig(what));
        if self.width < 8 || self.height < 8 || self.width > 8192 || self.height > 8192 {
            return bad(format!(
                "width x height {}x{} is out of range; use 8..=8192 pixels per side",
                self.width, self.height
            ));
        }
        if !(self.fps.is_finite() && self.fps > 0.0) {
            return bad(format!("fps {} must be a positive number", self.fps));
        }
        if !(self.layer_step_px.is_finite() && self.layer_step_px >= 0.05) {
            return bad(format!(
                "layer_step_px {} must be at least 0.05 (1.0 is the default)",
                self.layer_step_px
            ));
        }
        if !(self.read_noise.is_finite() && self.read_noise >= 0.0) {
            return bad(format!("read_noise {} must be >= 0 DN", self.read_noise));
        }
        if self.shot_noise && !(self.electrons_per_dn.is_finite() && self.electrons_per_dn > 0.0) {
            return bad(format!(
                "electrons_per_dn {} must be > 0 when shot_noise is on",
                self.electrons_per_dn
            ));
        }
        if !(self.focus_breathing.is_finite() && self.focus_breathing.abs() < 0.5) {
            return bad(format!(
                "focus_breathing {} must be a small fraction (|x| < 0.5)",
                self.focus_breathing
            ));
        }
        let m = self.lens_model();
        let l = m.lens;
        if !(l.focal_length_mm > 0.0 && l.f_number > 0.0 && l.pixel_pitch_um > 0.0) {
            return bad(format!(
                "lens {l:?} needs positive focal length, f-number and pixel pitch"
            ));
        }
        if m.focus.control_min == m.focus.control_max
            || m.focus.sensor_distance_at_min_mm < l.focal_length_mm
            || m.focus.sensor_distance_at_max_mm < l.focal_length_mm
        {
            return bad(format!(
                "focus model {:?} needs distinct control ends and sensor distances >= the \
                 focal length {} mm",
                m.focus, l.focal_length_mm
            ));
        }
        if self.control_step < 1 {
            return bad(format!("control_step {} must be >= 1", self.control_step));
        }
        Ok(())
    }
}

/// Why a simulated device could not be built.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A configuration value is out of range; the message names it and the accepted range.
    #[error("invalid simulator configuration: {0}")]
    InvalidConfig(String),
    /// An input image could not be read or decoded.
    #[error("cannot read image {path}: {source}; pass an 8-bit RGB PNG (or 16-bit depth PNG)")]
    ReadImage {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        source: image::ImageError,
    },
    /// A `.npy` file could not be read or has an unsupported layout.
    #[error("cannot read {path}: {reason}")]
    ReadNpy {
        /// The file.
        path: PathBuf,
        /// What is wrong and what is expected.
        reason: String,
    },
    /// The RGB-D inputs disagree with each other or with the configuration.
    #[error("{0}")]
    SizeMismatch(String),
    /// The depth map has no valid pixel.
    #[error("depth map {0} has no valid (positive, finite) pixel")]
    NoValidDepth(PathBuf),
}
