//! The one configuration file (`/etc/focusd/focusd.toml`) every focusd process reads.
//!
//! TOML, kebab-case keys, a section per part, every key with a default, unknown keys refused
//! (`deny_unknown_fields`) so a typo never silently falls back to a default. The daemon reads
//! `[camera]`, `[sweep]`, `[depth-sensor]`, `[sim]` and `[publish]`; each consumer reads its own
//! section plus `[publish]` for the service prefix, so one file describes one robot.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::sweep::Direction;

/// Why a configuration was refused. Messages name the key and the fix.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// TOML syntax error, unknown key or wrong type.
    #[error("config file {path} is invalid: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What the parser said (names the key, line and column).
        message: String,
    },
    /// A value that parses but is not acceptable.
    #[error("config key `{key}` {reason}")]
    Invalid {
        /// Dotted key, e.g. `sweep.slices`.
        key: &'static str,
        /// Why, as a sentence fragment.
        reason: String,
    },
}

/// The whole file.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct Config {
    /// The webcam.
    pub camera: CameraConfig,
    /// The focus sweep.
    pub sweep: SweepConfig,
    /// The ground-truth depth sensor.
    pub depth_sensor: DepthSensorConfig,
    /// The simulator backends.
    pub sim: SimConfig,
    /// Shared memory publication.
    pub publish: PublishConfig,
    /// Depth-from-focus consumer.
    pub dff: DffConfig,
}

/// Which webcam backend.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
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
    pub pixel_format: String,
    /// Name of the V4L2 control the sweep drives.
    pub sweep_control: String,
    /// Fixed exposure in µs; absent = lock the exposure the camera has at start.
    pub exposure_micros: Option<u32>,
    /// Streaming buffers (≥ 4).
    pub buffers: u32,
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
            pixel_format: "YUYV".to_owned(),
            sweep_control: "focus_absolute".to_owned(),
            exposure_micros: None,
            buffers: 4,
        }
    }
}

/// Sweep or rolling.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SweepMode {
    /// One stack per complete sweep.
    #[default]
    Sweep,
    /// After every new slice, publish the latest slice of every position.
    Rolling,
}

/// Serde mirror of [`Direction`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SweepDirection {
    /// Ascending.
    #[default]
    Up,
    /// Descending.
    Down,
    /// Alternating.
    PingPong,
}

impl From<SweepDirection> for Direction {
    fn from(d: SweepDirection) -> Self {
        match d {
            SweepDirection::Up => Direction::Up,
            SweepDirection::Down => Direction::Down,
            SweepDirection::PingPong => Direction::PingPong,
        }
    }
}

/// `[sweep]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct SweepConfig {
    /// Number of focus positions, evenly spaced over the control's range.
    pub slices: usize,
    /// Explicit focus values instead (overrides `slices`).
    pub values: Vec<i32>,
    /// `up`, `down` or `ping-pong`.
    pub direction: SweepDirection,
    /// `sweep` or `rolling`.
    pub mode: SweepMode,
    /// Frames discarded after each focus change, on top of stale buffers.
    pub settle_frames: u32,
    /// Stop after this many stacks (0 = run forever); for tests and dataset runs.
    pub max_stacks: u64,
}

impl Default for SweepConfig {
    fn default() -> Self {
        Self {
            slices: 10,
            values: Vec::new(),
            direction: SweepDirection::Up,
            mode: SweepMode::Sweep,
            settle_frames: 1,
            max_stacks: 0,
        }
    }
}

/// Which depth sensor.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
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
    /// Kinect serial; empty = first found.
    pub serial: String,
    /// Depth frames queued between the sensor thread and the sweep (oldest dropped, counted).
    pub queue_frames: usize,
}

impl Default for DepthSensorConfig {
    fn default() -> Self {
        Self {
            backend: DepthBackend::Sim,
            serial: String::new(),
            queue_frames: 4,
        }
    }
}

/// `[sim]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct SimConfig {
    /// Lens preset: `dslr` or `c920`.
    pub preset: String,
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
            preset: "dslr".to_owned(),
            seed: 7,
            realtime: true,
            lens_settle_frames: 1,
            focus_breathing: 0.0,
            unplug_every_frames: 0,
            unplug_reopen_failures: 2,
        }
    }
}

/// `[publish]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct PublishConfig {
    /// Service name prefix: every service is `{prefix}/…`.
    pub prefix: String,
    /// iceoryx2 root directory; empty = iceoryx2's default. `FOCUSD_IPC_ROOT` overrides it.
    pub ipc_root: PathBuf,
    /// Subscribers the stack service admits.
    pub max_subscribers: usize,
    /// Stacks buffered per subscriber; when full the oldest is replaced (and counted by the
    /// subscriber as a sequence gap).
    pub subscriber_buffer: usize,
    /// Stacks one subscriber may hold at once.
    pub subscriber_borrowed: usize,
    /// Compute a CRC-32 of every payload into the header (costs ~10 ms per 48 MB stack).
    pub checksum: bool,
    /// Statistics period, milliseconds.
    pub stats_interval_ms: u64,
}

impl Default for PublishConfig {
    fn default() -> Self {
        Self {
            prefix: "focusd".to_owned(),
            ipc_root: PathBuf::new(),
            max_subscribers: 8,
            subscriber_buffer: 2,
            subscriber_borrowed: 2,
            checksum: false,
            stats_interval_ms: 2000,
        }
    }
}

/// `[dff]`: the classical depth-from-focus consumer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct DffConfig {
    /// Focus measure: `sml`, `tenengrad`, `laplacian-variance` or `grey-variance`.
    pub measure: String,
    /// Window side in pixels (odd).
    pub window_px: u32,
    /// Pixels below this confidence are published as invalid.
    pub min_confidence: f32,
    /// Vertical bands of the obstacle summary.
    pub bands: u32,
    /// Tap distance of the modified Laplacian in pixels (1–4); larger steps see coarser texture.
    pub step_px: u32,
    /// Noise floor on the peak focus energy (window mean, grey levels); absent = the measure's
    /// own default. Raise it for noisy sensors.
    pub min_energy: Option<f32>,
    /// Which quantile of a band's valid depths the obstacle summary reports (0 = minimum).
    pub band_quantile: f32,
    /// Valid pixels a band needs before it reports a depth.
    pub band_min_pixels: u32,
    /// Worker threads of the depth computation (0 = one per core).
    pub threads: usize,
    /// Focus breathing: relative image magnification per focus-control unit, measured from the
    /// lens model's `control-min` (`focus-dff calibrate-breathing --write` fills it in). Each
    /// slice is rescaled about the principal point by `1 + k · (control − control-min)` before
    /// its focus is measured; 0 turns the alignment off.
    pub breathing_per_control: f64,
    /// Calibrated lens focus model (`focus-dff calibrate --write` fills it in); when present it
    /// overrides the lens model the stacks carry.
    pub lens: Option<DffLensConfig>,
}

impl Default for DffConfig {
    fn default() -> Self {
        Self {
            measure: "sml".to_owned(),
            window_px: 9,
            min_confidence: 0.4,
            bands: 16,
            step_px: 2,
            min_energy: None,
            band_quantile: 0.05,
            band_min_pixels: 50,
            threads: 2,
            breathing_per_control: 0.0,
            lens: None,
        }
    }
}

/// `[dff.lens]`: a lens focus model: the focus control maps linearly to the lens-to-sensor
/// distance, which the thin-lens equation turns into the in-focus distance.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct DffLensConfig {
    /// Focal length in mm (datasheet; the calibration keeps it fixed).
    pub focal_length_mm: f64,
    /// Aperture f-number (informational; depth does not use it).
    #[serde(default)]
    pub f_number: Option<f64>,
    /// Pixel pitch at the output resolution in µm (informational; depth does not use it).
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

/// Environment variable that overrides `publish.ipc-root`.
pub const IPC_ROOT_ENV: &str = "FOCUSD_IPC_ROOT";

impl Config {
    /// Parses TOML text; `origin` names the file in errors.
    ///
    /// # Errors
    /// [`ConfigError::Parse`] or [`ConfigError::Invalid`].
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        let cfg: Self = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: origin.to_owned(),
            message: e.to_string().trim_end().replace('\n', " | "),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads and parses a file.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file and key.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml(&text, path)
    }

    /// The iceoryx2 root to use: `FOCUSD_IPC_ROOT`, else `publish.ipc-root`, else `None`
    /// (iceoryx2's default).
    #[must_use]
    pub fn ipc_root(&self) -> Option<PathBuf> {
        match std::env::var_os(IPC_ROOT_ENV) {
            Some(v) if !v.is_empty() => Some(PathBuf::from(v)),
            _ if !self.publish.ipc_root.as_os_str().is_empty() => {
                Some(self.publish.ipc_root.clone())
            }
            _ => None,
        }
    }

    /// Checks values that parse but make no sense.
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first bad key.
    #[expect(clippy::too_many_lines, reason = "one flat check per key reads best")]
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key, reason: String| Err(ConfigError::Invalid { key, reason });
        let c = &self.camera;
        if !(16..=8192).contains(&c.width) {
            return bad(
                "camera.width",
                format!("is {}; use 16–8192 pixels", c.width),
            );
        }
        if !(16..=8192).contains(&c.height) {
            return bad(
                "camera.height",
                format!("is {}; use 16–8192 pixels", c.height),
            );
        }
        if !(c.fps.is_finite() && c.fps > 0.0 && c.fps <= 1000.0) {
            return bad(
                "camera.fps",
                format!("is {}; use a rate in (0, 1000]", c.fps),
            );
        }
        if !["YUYV", "MJPG", "GREY", "RGB3"].contains(&c.pixel_format.as_str()) {
            return bad(
                "camera.pixel-format",
                format!(
                    "is {:?}; use one of \"YUYV\", \"MJPG\", \"GREY\", \"RGB3\"",
                    c.pixel_format
                ),
            );
        }
        if c.sweep_control.is_empty() {
            return bad(
                "camera.sweep-control",
                "is empty; name a V4L2 control such as \"focus_absolute\"".to_owned(),
            );
        }
        if c.buffers < 4 || c.buffers > 32 {
            return bad(
                "camera.buffers",
                format!("is {}; use 4–32 streaming buffers", c.buffers),
            );
        }
        let s = &self.sweep;
        if s.values.is_empty() && !(1..=crate::sweep::MAX_SLICES).contains(&s.slices) {
            return bad(
                "sweep.slices",
                format!("is {}; use 1–64 (the stack message's cap)", s.slices),
            );
        }
        if s.values.len() > crate::sweep::MAX_SLICES {
            return bad(
                "sweep.values",
                format!("has {} entries; at most 64 fit a stack", s.values.len()),
            );
        }
        if s.settle_frames > 100 {
            return bad(
                "sweep.settle-frames",
                format!(
                    "is {}; more than 100 frames per step is surely a mistake",
                    s.settle_frames
                ),
            );
        }
        if !["dslr", "c920"].contains(&self.sim.preset.as_str()) {
            return bad(
                "sim.preset",
                format!("is {:?}; use \"dslr\" or \"c920\"", self.sim.preset),
            );
        }
        if !(0.0..0.5).contains(&self.sim.focus_breathing) {
            return bad(
                "sim.focus-breathing",
                format!(
                    "is {}; use a fraction in [0, 0.5)",
                    self.sim.focus_breathing
                ),
            );
        }
        if self.depth_sensor.queue_frames == 0 || self.depth_sensor.queue_frames > 64 {
            return bad(
                "depth-sensor.queue-frames",
                format!("is {}; use 1–64", self.depth_sensor.queue_frames),
            );
        }
        let p = &self.publish;
        if shm_prefix_invalid(&p.prefix) {
            return bad(
                "publish.prefix",
                format!(
                    "is {:?}; use [A-Za-z0-9_.-] components separated by '/', e.g. \"focusd\"",
                    p.prefix
                ),
            );
        }
        if p.max_subscribers == 0 || p.max_subscribers > 64 {
            return bad(
                "publish.max-subscribers",
                format!("is {}; use 1–64", p.max_subscribers),
            );
        }
        if p.subscriber_buffer == 0 || p.subscriber_buffer > 16 {
            return bad(
                "publish.subscriber-buffer",
                format!("is {}; use 1–16", p.subscriber_buffer),
            );
        }
        if p.subscriber_borrowed == 0 || p.subscriber_borrowed > 16 {
            return bad(
                "publish.subscriber-borrowed",
                format!("is {}; use 1–16", p.subscriber_borrowed),
            );
        }
        if p.stats_interval_ms < 100 {
            return bad(
                "publish.stats-interval-ms",
                format!("is {}; use at least 100", p.stats_interval_ms),
            );
        }
        let d = &self.dff;
        if !["sml", "tenengrad", "laplacian-variance", "grey-variance"]
            .contains(&d.measure.as_str())
        {
            return bad("dff.measure", format!("is {:?}; use \"sml\", \"tenengrad\", \"laplacian-variance\" or \"grey-variance\"", d.measure));
        }
        if d.window_px.is_multiple_of(2) || !(3..=31).contains(&d.window_px) {
            return bad(
                "dff.window-px",
                format!("is {}; use an odd size 3–31", d.window_px),
            );
        }
        if !(0.0..=1.0).contains(&d.min_confidence) {
            return bad(
                "dff.min-confidence",
                format!("is {}; use 0–1", d.min_confidence),
            );
        }
        if d.bands == 0 || d.bands > 32 {
            return bad("dff.bands", format!("is {}; use 1–32", d.bands));
        }
        if !(1..=4).contains(&d.step_px) {
            return bad("dff.step-px", format!("is {}; use 1–4", d.step_px));
        }
        if d.min_energy.is_some_and(|e| !e.is_finite() || e < 0.0) {
            return bad(
                "dff.min-energy",
                format!(
                    "is {:?}; use a finite value ≥ 0 or leave it out",
                    d.min_energy
                ),
            );
        }
        if !(0.0..=1.0).contains(&d.band_quantile) {
            return bad(
                "dff.band-quantile",
                format!("is {}; use 0–1 (0.05 is a good start)", d.band_quantile),
            );
        }
        if d.threads > 256 {
            return bad("dff.threads", format!("is {}; use 0–256", d.threads));
        }
        if !(d.breathing_per_control.is_finite() && d.breathing_per_control.abs() < 1e-3) {
            return bad(
                "dff.breathing-per-control",
                format!(
                    "is {}; a lens breathes by a fraction of a percent per control step (|k| < 0.001); run `focus-dff calibrate-breathing` or set 0",
                    d.breathing_per_control
                ),
            );
        }
        if let Some(l) = &d.lens {
            if !(l.focal_length_mm.is_finite() && l.focal_length_mm > 0.0) {
                return bad(
                    "dff.lens.focal-length-mm",
                    format!(
                        "is {}; give the lens's focal length in mm",
                        l.focal_length_mm
                    ),
                );
            }
            if l.control_min == l.control_max {
                return bad(
                    "dff.lens.control-max",
                    format!(
                        "equals control-min ({}); the two model points need different controls",
                        l.control_min
                    ),
                );
            }
            for (key, v) in [
                (
                    "dff.lens.sensor-distance-at-min-mm",
                    l.sensor_distance_at_min_mm,
                ),
                (
                    "dff.lens.sensor-distance-at-max-mm",
                    l.sensor_distance_at_max_mm,
                ),
            ] {
                if !(v.is_finite() && v >= l.focal_length_mm) {
                    return bad(
                        key,
                        format!("is {v}; a lens-to-sensor distance is at least the focal length ({} mm): run `focus-dff calibrate --write`", l.focal_length_mm),
                    );
                }
            }
        }
        Ok(())
    }
}

fn shm_prefix_invalid(p: &str) -> bool {
    p.is_empty()
        || p.len() > 100
        || p.split('/').any(|c| {
            c.is_empty()
                || !c
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::from_toml(text, Path::new("test.toml"))
    }

    #[test]
    fn empty_file_gives_defaults() {
        assert_eq!(parse("").unwrap(), Config::default());
    }

    #[test]
    fn kebab_case_keys_parse() {
        let c = parse(
            "[sweep]\nslices = 5\nsettle-frames = 3\ndirection = \"ping-pong\"\nmode = \"rolling\"\n\
             [publish]\nprefix = \"robot/a\"\n[depth-sensor]\nbackend = \"none\"\n",
        )
        .unwrap();
        assert_eq!(c.sweep.slices, 5);
        assert_eq!(c.sweep.settle_frames, 3);
        assert_eq!(c.sweep.direction, SweepDirection::PingPong);
        assert_eq!(c.sweep.mode, SweepMode::Rolling);
        assert_eq!(c.depth_sensor.backend, DepthBackend::None);
    }

    #[test]
    fn bad_configs_name_the_key_and_the_fix() {
        let cases = [
            ("[sweep]\nslices = 0\n", "sweep.slices"),
            ("[sweep]\nslices = 65\n", "sweep.slices"),
            ("[sweep]\nsetle-frames = 2\n", "setle-frames"),
            ("[camera]\nwidth = 8\n", "camera.width"),
            ("[camera]\nfps = -1.0\n", "camera.fps"),
            ("[camera]\npixel-format = \"NV12\"\n", "camera.pixel-format"),
            ("[camera]\nbackend = \"usb\"\n", "backend"),
            ("[camera]\nbuffers = 2\n", "camera.buffers"),
            ("[publish]\nprefix = \"a b\"\n", "publish.prefix"),
            ("[publish]\nprefix = \"\"\n", "publish.prefix"),
            (
                "[publish]\nsubscriber-buffer = 0\n",
                "publish.subscriber-buffer",
            ),
            ("[sim]\npreset = \"phone\"\n", "sim.preset"),
            ("[dff]\nwindow-px = 4\n", "dff.window-px"),
            ("[dff]\nmeasure = \"fft\"\n", "dff.measure"),
            ("[dff]\nstep-px = 9\n", "dff.step-px"),
            ("[dff]\nbreathing-per-control = 0.5\n", "dff.breathing-per-control"),
            (
                "[dff.lens]\nfocal-length-mm = 4.0\ncontrol-min = 0\ncontrol-max = 250\nsensor-distance-at-min-mm = 3.0\nsensor-distance-at-max-mm = 4.2\n",
                "dff.lens.sensor-distance-at-min-mm",
            ),
            ("[bogus]\n", "bogus"),
            ("[sweep]\nslices = \"ten\"\n", "slices"),
            ("[sweep\n", "test.toml"),
        ];
        for (text, key) in cases {
            let msg = parse(text).expect_err(text).to_string();
            assert!(msg.contains(key), "{text:?} → {msg}");
        }
    }

    #[test]
    fn ipc_root_falls_back_to_the_config_key() {
        let mut c = Config::default();
        c.publish.ipc_root = PathBuf::from("/run/x");
        // The environment variable is only read here; tests in this crate never set it.
        if std::env::var_os(IPC_ROOT_ENV).is_none() {
            assert_eq!(c.ipc_root(), Some(PathBuf::from("/run/x")));
        }
    }
}
