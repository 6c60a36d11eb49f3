//! The small traits every capture backend implements (V4L2, libfreenect2, the simulator).
//!
//! The daemon owns the sweep loop; a backend only knows how to set a control, hand out the
//! next frame converted to packed RGB24 straight into the caller's buffer (which is the
//! loaned shared-memory slice), and reopen itself after an unplug.

use std::fmt;

use crate::geometry::{Intrinsics, RigidTransform};

/// Range of an integer V4L2-style control, as the driver reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ControlRange {
    /// Smallest accepted value.
    pub min: i32,
    /// Largest accepted value.
    pub max: i32,
    /// Granularity: valid values are `min + k * step`.
    pub step: i32,
    /// The driver's default value.
    pub default: i32,
}

/// What a camera backend reports about itself once opened.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    /// Human-readable identity (driver, card, bus, serial) for logs.
    pub description: String,
    /// Output width in pixels (frames are delivered as packed RGB24).
    pub width: u32,
    /// Output height in pixels.
    pub height: u32,
    /// Nominal frame rate.
    pub fps: f64,
    /// Range of the control the sweep drives (normally `focus_absolute`).
    pub sweep_control: ControlRange,
    /// Intrinsics, when the device knows them (the simulator does; a webcam's come from
    /// `[camera.intrinsics]`, which overrides these).
    pub intrinsics: Option<Intrinsics>,
    /// The lens focus model, when the device knows it (the simulator does; a webcam's comes
    /// from `[camera.lens]`, which overrides this).
    pub lens: Option<crate::optics::LensModel>,
    /// Focus breathing per control unit from the lens model's `control_min`, when the device
    /// knows it (the simulator does; `camera.breathing-per-control` overrides it).
    pub breathing_per_control: Option<f64>,
}

/// Metadata of one delivered frame.
///
/// A backend owns the one rule that decides which frames saw the focus it was last asked for:
/// a frame whose exposure began before the last [`Camera::set_sweep_control`] returned is
/// `stale` (the lens may have moved while it was exposed). The backend records that instant
/// itself, after its control call has taken effect, so the rule cannot drift from how long the
/// call takes (microseconds on vivid, milliseconds for a UVC control transfer).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FrameMeta {
    /// Buffer timestamp, `CLOCK_MONOTONIC` nanoseconds (start of exposure or driver stamp).
    pub timestamp_nanos: u64,
    /// Device frame sequence number (V4L2 `sequence`), kept beside the time base.
    pub sequence: u64,
    /// Frames the device skipped before this one (sequence gap), counted as drops.
    pub dropped_before: u32,
    /// Exposure in microseconds in effect for this frame.
    pub exposure_micros: u32,
    /// The driver flagged this buffer as corrupt (`V4L2_BUF_FLAG_ERROR`), or it could not be
    /// decoded: never publish it (`out` may hold part of it).
    pub corrupt: bool,
    /// Exposure began before the last [`Camera::set_sweep_control`] returned: the frame may
    /// show the old focus, and `out` was **not** written.
    pub stale: bool,
}

/// Why a camera call failed. The daemon reacts per variant.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// The device went away (ENODEV, fatal EIO): the daemon closes it and calls
    /// [`Camera::reopen`] with backoff until it is back.
    #[error("camera disconnected: {0}")]
    Disconnected(String),
    /// A control or format the configuration asks for does not exist or is out of range.
    #[error("{0}")]
    Unsupported(String),
    /// Any other I/O failure.
    #[error("camera I/O failed: {0}")]
    Io(String),
}

/// A focus-sweeping webcam.
pub trait Camera: Send {
    /// Identity, geometry and control range.
    fn info(&self) -> CameraInfo;

    /// Sets the swept control and returns the value read back from the device.
    ///
    /// # Errors
    /// [`CameraError`] when the device rejects it or is gone.
    fn set_sweep_control(&mut self, value: i32) -> Result<i32, CameraError>;

    /// Blocks for the next frame and writes it as packed RGB24 (`width * 3` bytes a row) into
    /// `out`, which is exactly `width * height * 3` bytes — unless the frame is
    /// [`FrameMeta::stale`], which leaves `out` as it was.
    ///
    /// # Errors
    /// [`CameraError`] when the device fails or is gone.
    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, CameraError>;

    /// The focus positions the sweep will visit, told once before the first sweep: a backend
    /// may get ready for them (the simulator renders each one now, so the first sweep runs in
    /// real time). The default does nothing.
    fn prepare_sweep(&mut self, _positions: &[i32]) {}

    /// Closes every handle and opens the device again (after an unplug).
    ///
    /// # Errors
    /// [`CameraError::Disconnected`] while the device is still absent.
    fn reopen(&mut self) -> Result<(), CameraError>;

    /// Exact depth in metres in the webcam frame for every pixel of the last frame, row-major:
    /// only a simulator knows it (real cameras keep the default `None`).
    fn ground_truth_depth_m(&self) -> Option<&[f32]> {
        None
    }
}

/// One frame from a depth sensor, in its own (IR camera) frame.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthFrame {
    /// `CLOCK_MONOTONIC` nanoseconds when the frame reached the host (the device clock has
    /// another origin, so the host stamps every frame on arrival).
    pub timestamp_nanos: u64,
    /// The device's own clock as it sent it: Kinect V2 ticks of
    /// [`crate::depth_sensor::KINECT_TICK_NANOS`], wrapping at 2^32 (the depth thread unwraps
    /// it with [`crate::depth_sensor::TickUnwrapper`]).
    pub device_ticks: u32,
    /// The device's frame sequence number; gaps are frames the device or the USB link lost.
    pub device_sequence: u32,
    /// Width in pixels (512 for a Kinect V2).
    pub width: u32,
    /// Height in pixels (424 for a Kinect V2).
    pub height: u32,
    /// Depth in metres, row-major; `0.0` is invalid.
    pub depth_m: Vec<f32>,
}

/// Geometry of a depth sensor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthSensorInfo {
    /// IR camera intrinsics and distortion (`[depth-sensor.intrinsics]` overrides them).
    pub intrinsics: Intrinsics,
    /// Maps points in the depth sensor's frame into the webcam's frame, when the device knows
    /// it (the simulator does; a real sensor does not: `[depth-sensor.pose]` gives it).
    pub webcam_from_kinect: Option<RigidTransform>,
}

/// Why a depth sensor call failed.
#[derive(Debug, thiserror::Error)]
pub enum DepthSensorError {
    /// The device went away; reopen with backoff.
    #[error("depth sensor disconnected: {0}")]
    Disconnected(String),
    /// Any other failure.
    #[error("depth sensor failed: {0}")]
    Io(String),
}

/// A ground-truth depth sensor (Kinect V2 or its simulation).
///
/// Not `Send`: a sensor is opened by the thread that reads it and never leaves it (libfreenect2's
/// handles stay in the thread that made them).
pub trait DepthSensor {
    /// Geometry.
    fn info(&self) -> DepthSensorInfo;

    /// Blocks for the next depth frame, or at most about a second: a sensor that delivers
    /// nothing returns an error rather than hanging, so the thread reading it can stop.
    ///
    /// # Errors
    /// [`DepthSensorError::Disconnected`] when the device is gone (the caller then calls
    /// [`DepthSensor::reopen`] with backoff); [`DepthSensorError::Io`] for anything else.
    fn next_frame(&mut self) -> Result<DepthFrame, DepthSensorError>;

    /// Closes every handle and opens the device again (after an unplug); its clock and frame
    /// sequence may restart.
    ///
    /// # Errors
    /// [`DepthSensorError::Disconnected`] while the device is still absent.
    fn reopen(&mut self) -> Result<(), DepthSensorError>;
}

impl fmt::Display for ControlRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "[{}, {}] step {} (default {})",
            self.min, self.max, self.step, self.default
        )
    }
}
