//! The one configuration file (`/etc/focusd/focusd.toml`) every focusd process reads.
//!
//! TOML, kebab-case keys, a section per part, every key with a default, unknown keys refused
//! (`deny_unknown_fields`) so a typo never silently falls back to a default. Values that name a
//! choice are enums, parsed by serde, so no string is checked twice; each section validates
//! itself (`validate`, run once when the file is loaded), and errors name the dotted key and the
//! fix. The daemon reads `[camera]`, `[sweep]`, `[depth-sensor]`, `[sim]` and `[publish]`;
//! each consumer reads its own section plus `[publish]` for the service prefix, so one file
//! describes one robot.
//!
//! Camera facts live with the camera: intrinsics, lens model and focus breathing under
//! `[camera]`, the depth sensor's pose and intrinsics under `[depth-sensor]`. The daemon stamps
//! them into every stack header; consumers read calibration from the stacks, never from
//! another consumer's section. The calibration commands write them back here ([`edit`]).

mod camera;
pub mod camera_info;
mod dataset;
mod depth_sensor;
mod dff;
pub mod edit;
mod infer;
mod obstacles;
mod publish;
mod register;
mod ros2;
mod sim;
mod sweep;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use camera::{CameraBackend, CameraConfig, LensConfig};
pub use dataset::DatasetConfig;
pub use depth_sensor::{DepthBackend, DepthSensorConfig, DeviceLogLevel, PoseConfig};
pub use dff::{DffConfig, FocusMeasure, PeakInterpolation, STEP_PX, WINDOW_PX};
pub use infer::{ExecutionProvider, InferConfig};
pub use obstacles::ObstaclesConfig;
pub use publish::PublishConfig;
pub use register::{PoseKeys, RegisterConfig};
pub use ros2::{
    InvalidDepth, Middleware, Reliability, Ros2Config, Ros2Source, ScanIntensities,
    StaticTransform, MAX_DOMAIN_ID, MAX_SOURCES, MAX_SOURCE_METHOD_BYTES,
};
pub use sim::{LensPreset, RgbdSceneConfig, SimConfig, SimScene};
pub use sweep::{FrameSize, SweepConfig, SweepDirection, SweepMode, SweepPlanKind};

/// The configuration file of an installed robot.
pub const DEFAULT_PATH: &str = "/etc/focusd/focusd.toml";

/// Environment variable that overrides `publish.ipc-root`.
pub const IPC_ROOT_ENV: &str = "FOCUSD_IPC_ROOT";

/// Why a configuration was refused. Messages name the key and the fix.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {io}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error (in the message, so not also a `source`).
        io: std::io::Error,
    },
    /// TOML syntax error, unknown key or wrong type.
    #[error("config file {path} is invalid{at}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// " at \`key\`" when the parser knows the key, else empty.
        at: String,
        /// What the parser said (names the line and column).
        message: String,
    },
    /// A key from an older release that now lives elsewhere.
    #[error("config file {path}: `{old}` has moved to `{new}`; {why}")]
    Moved {
        /// The file.
        path: PathBuf,
        /// The old dotted key.
        old: &'static str,
        /// The new dotted key.
        new: &'static str,
        /// Why, as a sentence.
        why: &'static str,
    },
    /// A value that parses but is not acceptable.
    #[error("config key `{key}` {reason}")]
    Invalid {
        /// Dotted key, e.g. `sweep.slices`.
        key: String,
        /// Why, as a sentence fragment.
        reason: String,
    },
    /// A file the configuration names (e.g. `camera.intrinsics-file`) is unusable.
    #[error("config key `{key}` names {path}, which {reason}")]
    File {
        /// Dotted key.
        key: &'static str,
        /// The file.
        path: PathBuf,
        /// Why, as a sentence fragment.
        reason: String,
    },
}

/// Shorthand for a [`ConfigError::Invalid`].
pub(crate) fn invalid<T>(
    key: impl Into<String>,
    reason: impl Into<String>,
) -> Result<T, ConfigError> {
    Err(ConfigError::Invalid {
        key: key.into(),
        reason: reason.into(),
    })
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
    /// The obstacle scan of every depth producer.
    pub obstacles: ObstaclesConfig,
    /// Registration consumer.
    pub register: RegisterConfig,
    /// Dataset writer.
    pub dataset: DatasetConfig,
    /// ONNX Runtime inference consumer.
    pub infer: InferConfig,
    /// The ROS 2 bridge.
    pub ros2: Ros2Config,
}

/// Where a loaded configuration came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// The file given on the command line.
    Given(PathBuf),
    /// [`DEFAULT_PATH`], found without being named.
    Default(PathBuf),
    /// No file: built-in defaults (the simulator).
    BuiltIn,
}

/// Keys of older releases (section, key, dotted) and where they went.
const MOVED: [(&str, &str, &str, &str, &str); 2] = [
    (
        "dff",
        "lens",
        "dff.lens",
        "camera.lens",
        "the lens is a fact of the camera, stamped into every stack for every consumer",
    ),
    (
        "dff",
        "breathing-per-control",
        "dff.breathing-per-control",
        "camera.breathing-per-control",
        "focus breathing is a fact of the camera's lens, stamped into every stack",
    ),
];

impl Config {
    /// Parses TOML text; `origin` names the file in errors and relative paths in it are taken
    /// from its directory.
    ///
    /// # Errors
    /// [`ConfigError`] naming the key.
    pub fn from_toml(text: &str, origin: &Path) -> Result<Self, ConfigError> {
        let parse_err = |at: String, message: String| ConfigError::Parse {
            path: origin.to_owned(),
            at,
            message: message.trim_end().replace('\n', " | "),
        };
        let table: toml::Table =
            toml::from_str(text).map_err(|e| parse_err(String::new(), e.to_string()))?;
        for (section, key, old, new, why) in MOVED {
            if table
                .get(section)
                .and_then(toml::Value::as_table)
                .is_some_and(|t| t.contains_key(key))
            {
                return Err(ConfigError::Moved {
                    path: origin.to_owned(),
                    old,
                    new,
                    why,
                });
            }
        }
        let mut cfg: Self =
            serde_path_to_error::deserialize(toml::Value::Table(table)).map_err(|e| {
                let path = e.path().to_string();
                let at = if path == "." {
                    String::new()
                } else {
                    format!(" at `{path}`")
                };
                parse_err(at, e.into_inner().to_string())
            })?;
        let dir = origin.parent().unwrap_or(Path::new("."));
        cfg.camera.resolve_files(dir)?;
        cfg.register.resolve_files(dir)?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Reads and parses a file.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file and key.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = read_regular_file(path).map_err(|io| ConfigError::Read {
            path: path.to_owned(),
            io,
        })?;
        Self::from_toml(&text, path)
    }

    /// The file every binary reads: `path` when given, else [`DEFAULT_PATH`] when it exists,
    /// else the built-in defaults (which run the simulator).
    ///
    /// # Errors
    /// [`ConfigError`] when the file that applies is unreadable or invalid.
    pub fn load_or_default(path: Option<&Path>) -> Result<(Self, Source), ConfigError> {
        match path {
            Some(p) => Ok((Self::load(p)?, Source::Given(p.to_owned()))),
            None if Path::new(DEFAULT_PATH).exists() => {
                let p = Path::new(DEFAULT_PATH);
                Ok((Self::load(p)?, Source::Default(p.to_owned())))
            }
            None => Ok((Self::default(), Source::BuiltIn)),
        }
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

    /// Checks values that parse but make no sense: every section, then what sections must
    /// agree on.
    ///
    /// # Errors
    /// [`ConfigError::Invalid`] naming the first bad key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.camera.validate()?;
        self.sweep.validate()?;
        self.depth_sensor.validate()?;
        self.sim.validate()?;
        self.publish.validate()?;
        self.dff.validate()?;
        self.obstacles.validate()?;
        self.register.validate()?;
        self.dataset.validate()?;
        self.infer.validate()?;
        self.ros2.validate()?;
        if let Some(l) = &self.camera.lens {
            if l.control_min == l.control_max {
                return invalid(
                    "camera.lens.control-max",
                    format!(
                        "equals control-min ({}); the two model points need different controls",
                        l.control_min
                    ),
                );
            }
        }
        if self.camera.breathing_per_control != 0.0
            && self.camera.lens.is_none()
            && self.camera.backend != CameraBackend::Sim
        {
            return invalid(
                "camera.breathing-per-control",
                "is set but [camera.lens] is not: breathing is measured from the lens model's \
                 control-min; run `focus-dff calibrate --write` first, or set it to 0",
            );
        }
        Ok(())
    }
}

/// Reads a config file, refusing anything but a regular file (a FIFO would block forever).
fn read_regular_file(path: &Path) -> std::io::Result<String> {
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "it is not a regular file",
        ));
    }
    std::fs::read_to_string(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    pub(super) fn parse(text: &str) -> Result<Config, ConfigError> {
        Config::from_toml(text, Path::new("test.toml"))
    }

    #[test]
    fn empty_file_gives_defaults() {
        assert_eq!(parse("").unwrap(), Config::default());
    }

    #[test]
    fn a_lens_fitted_a_little_beyond_infinity_is_kept() {
        // What `focus-dff calibrate` fits for a webcam focused at infinity at control 0.
        let c = parse(
            "[camera.lens]\nfocal-length-mm = 3.7\ncontrol-min = 0\ncontrol-max = 250\n\
             sensor-distance-at-min-mm = 3.69975\nsensor-distance-at-max-mm = 3.897\n",
        )
        .unwrap();
        let lens = crate::optics::LensModel::from(c.camera.lens.unwrap());
        assert!(lens.in_focus_distance_m(0.0).is_infinite());
        assert!(lens.in_focus_distance_m(250.0) < 0.1);
    }

    #[test]
    fn kebab_case_keys_parse_into_types() {
        let c = parse(
            "[sweep]\nslices = 5\nsettle-frames = 3\ndirection = \"ping-pong\"\nmode = \"rolling\"\n\
             [publish]\nprefix = \"robot/a\"\n[depth-sensor]\nbackend = \"none\"\n\
             [camera]\npixel-format = \"MJPG\"\n[sim]\npreset = \"c920\"\n[dff]\nmeasure = \"tenengrad\"\n",
        )
        .unwrap();
        assert_eq!(c.sweep.slices, 5);
        assert_eq!(c.sweep.settle_frames, 3);
        assert_eq!(c.sweep.direction, SweepDirection::PingPong);
        assert_eq!(c.sweep.mode, SweepMode::Rolling);
        assert_eq!(c.depth_sensor.backend, DepthBackend::None);
        assert_eq!(c.camera.pixel_format, crate::format::CaptureFormat::Mjpg);
        assert_eq!(c.sim.preset, LensPreset::C920);
        assert_eq!(c.dff.measure, FocusMeasure::Tenengrad);
        let k = parse(
            "[depth-sensor]\nbackend = \"kinect2\"\npipeline = \"cl\"\nlog-level = \"debug\"\n\
             index = 1\nmax-frames-per-stack = 100\n",
        )
        .unwrap()
        .depth_sensor;
        assert_eq!(k.backend, DepthBackend::Kinect2);
        assert_eq!(k.pipeline, crate::depth_sensor::PacketPipeline::Cl);
        assert_eq!(k.log_level, DeviceLogLevel::Debug);
        assert_eq!((k.index, k.max_frames_per_stack), (1, 100));
    }

    #[test]
    fn bad_configs_name_the_key_and_the_fix() {
        let cases = [
            ("[sweep]\nslices = 0\n", "sweep.slices"),
            ("[sweep]\nslices = 65\n", "sweep.slices"),
            ("[sweep]\nsetle-frames = 2\n", "setle-frames"),
            ("[sweep]\nvalues = [10, 20, 10]\n", "sweep.values"),
            ("[camera]\nwidth = 8\n", "camera.width"),
            ("[camera]\nfps = -1.0\n", "camera.fps"),
            ("[camera]\npixel-format = \"NV12\"\n", "`camera.pixel-format`"),
            ("[camera]\nbackend = \"usb\"\n", "`camera.backend`"),
            ("[camera]\nbuffers = 2\n", "camera.buffers"),
            ("[register]\noutput-width = 0\n", "register.output-width"),
            ("[register]\nedge-rel = 1.5\n", "register.edge-rel"),
            ("[register]\nmin-support = 0.0\n", "register.min-support"),
            ("[dataset]\ncapture = \"a b\"\n", "dataset.capture"),
            ("[dataset]\nshard-max-samples = 0\n", "dataset.shard-max-samples"),
            ("[infer]\nintra-threads = 0\n", "infer.intra-threads"),
            ("[infer]\npreprocess-threads = 0\n", "infer.preprocess-threads"),
            ("[obstacles]\nbands = 33\n", "obstacles.bands"),
            ("[obstacles]\nmin-valid-fraction = 2.0\n", "obstacles.min-valid-fraction"),
            ("[dff]\nbands = 16\n", "bands"),
            ("[infer]\nexecution-providers = []\n", "infer.execution-providers"),
            ("[infer]\nexecution-providers = [\"gpu\"]\n", "`infer.execution-providers`"),
            (
                "[register.webcam-from-kinect]\ntranslation-m = [0.0, 0.05, 0.0]\n",
                "exactly one of quaternion",
            ),
            (
                "[register.webcam-from-kinect]\ntranslation-m = [0.0, 0.05, 0.0]\nquaternion = [0.0, 0.0, 0.0, 2.0]\n",
                "register.webcam-from-kinect.quaternion",
            ),
            (
                "[register]\ncamera-info = \"/nonexistent/webcam.yaml\"\n",
                "register.camera-info",
            ),
            (
                "[depth-sensor]\nmax-frames-per-stack = 1\n",
                "depth-sensor.max-frames-per-stack",
            ),
            (
                "[depth-sensor]\nmin-depth-m = 3.0\nmax-depth-m = 2.0\n",
                "depth-sensor.max-depth-m",
            ),
            (
                "[depth-sensor]\npipeline = \"vulkan\"\n",
                "`depth-sensor.pipeline`",
            ),
            (
                "[depth-sensor]\nlog-level = \"loud\"\n",
                "`depth-sensor.log-level`",
            ),
            ("[publish]\nprefix = \"a b\"\n", "publish.prefix"),
            ("[publish]\nprefix = \"\"\n", "publish.prefix"),
            (
                "[publish]\nsubscriber-buffer = 0\n",
                "publish.subscriber-buffer",
            ),
            ("[publish]\nipc-root = \"run/x\"\n", "publish.ipc-root"),
            ("[sim]\npreset = \"phone\"\n", "`sim.preset`"),
            ("[dff]\nwindow-px = 4\n", "dff.window-px"),
            ("[dff]\nmeasure = \"fft\"\n", "`dff.measure`"),
            ("[dff]\nstep-px = 9\n", "dff.step-px"),
            ("[camera]\nbreathing-per-control = 0.5\n", "camera.breathing-per-control"),
            (
                "[camera.lens]\nfocal-length-mm = 4.0\ncontrol-min = 0\ncontrol-max = 250\nsensor-distance-at-min-mm = 3.0\nsensor-distance-at-max-mm = 4.2\n",
                "camera.lens.sensor-distance-at-min-mm",
            ),
            (
                "[camera.intrinsics]\nwidth = 640\nheight = 480\nfx = -1.0\nfy = 600.0\ncx = 320.0\ncy = 240.0\n",
                "camera.intrinsics.fx",
            ),
            (
                "[depth-sensor.pose]\nrotation = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\ntranslation-m = [0.0, 0.05, 0.0]\n",
                "depth-sensor.pose.rotation",
            ),
            ("[dff.lens]\nfocal-length-mm = 4.0\n", "`camera.lens`"),
            ("[dff]\nbreathing-per-control = 0.0\n", "camera.breathing-per-control"),
            ("[bogus]\n", "bogus"),
            ("[sweep]\nslices = \"ten\"\n", "`sweep.slices`"),
            ("[sweep\n", "test.toml"),
        ];
        for (text, key) in cases {
            let msg = parse(text).expect_err(text).to_string();
            assert!(msg.contains(key), "{text:?} → {msg}");
        }
    }

    #[test]
    fn bad_ros2_sections_name_the_key_and_the_fix() {
        let cases = [
            ("[ros2]\ndomain-id = 233\n", "ros2.domain-id"),
            ("[ros2]\nimage-camera-info-topic = \"info\"\n", "ros2.image-camera-info-topic"),
            ("[ros2]\nimage-topic = \"focusd/scan\"\n", "used twice"),
            ("[ros2]\nmiddleware = \"mqtt\"\n", "`ros2.middleware`"),
            (
                "[[ros2.sources]]\nmethod = \"dff-tenengrad\"\n",
                "ros2.sources[0].method",
            ),
            ("[ros2]\nreliability = \"sometimes\"\n", "`ros2.reliability`"),
            ("[ros2]\nnamespace = \"robot\"\n", "ros2.namespace"),
            (
                "[[ros2.sources]]\nmethod = \"dff\"\ndepth-topic = \"depth image\"\n",
                "ros2.sources[0].depth-topic",
            ),
            (
                "[[ros2.sources]]\nmethod = \"dff\"\nscan-topic = \"focusd/depth/image\"\n",
                "used twice",
            ),
            (
                "[ros2.static-transform]\nparent-frame = \"base_link\"\ntranslation-m = [0.1, 0.0, 0.2]\n",
                "exactly one of quaternion",
            ),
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

    #[test]
    fn the_shipped_config_shows_every_default_but_its_three_robot_lines() {
        let text = include_str!("../../../../daemon/focusd.toml");
        let shipped = Config::from_toml(text, Path::new("daemon/focusd.toml")).unwrap();
        let mut expected = Config::default();
        expected.camera.backend = CameraBackend::V4l2;
        expected.depth_sensor.backend = DepthBackend::None;
        expected.publish.ipc_root = PathBuf::from("/run/focusd/iceoryx2");
        assert_eq!(shipped, expected);
        assert_eq!(text.matches("# robot:").count(), 3);
    }

    #[test]
    fn intrinsics_come_from_a_ros_camera_info_file_beside_the_config() {
        let dir = std::env::temp_dir().join(format!("focusd-caminfo-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("webcam.yaml"),
            "image_width: 1280\nimage_height: 960\ncamera_matrix:\n  rows: 3\n  cols: 3\n  \
             data: [1200.0, 0.0, 640.0, 0.0, 1201.0, 480.0, 0.0, 0.0, 1.0]\n\
             distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  \
             data: [0.1, -0.2, 0.0, 0.0, 0.0]\n",
        )
        .unwrap();
        let toml = dir.join("focusd.toml");
        std::fs::write(&toml, "[camera]\nintrinsics-file = \"webcam.yaml\"\n").unwrap();
        let cfg = Config::load(&toml).unwrap();
        let k = cfg.camera.intrinsics_at_capture_size().unwrap();
        assert_eq!((k.width, k.height), (640, 480));
        assert!(
            (k.fx - 600.0).abs() < 1e-9 && (k.cy - 240.0).abs() < 1e-9,
            "{k:?}"
        );
        std::fs::write(&toml, "[camera]\nintrinsics-file = \"missing.yaml\"\n").unwrap();
        let err = Config::load(&toml).unwrap_err().to_string();
        assert!(
            err.contains("camera.intrinsics-file") && err.contains("missing.yaml"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_config_that_is_not_a_regular_file_is_refused() {
        let err = Config::load(Path::new("/")).unwrap_err().to_string();
        assert!(err.contains("not a regular file"), "{err}");
    }
}

#[cfg(test)]
mod round_trip {
    use super::*;

    #[test]
    fn a_config_written_back_reads_the_same() {
        let shipped = concat!(env!("CARGO_MANIFEST_DIR"), "/../../daemon/focusd.toml");
        let text = std::fs::read_to_string(shipped).unwrap();
        for t in [
            text.as_str(),
            "",
            "[sweep]\nvalues = [0, 50]\n[camera]\nbackend = \"v4l2\"\n",
        ] {
            let cfg = Config::from_toml(t, Path::new("/nonexistent/x.toml")).unwrap();
            let back = toml::to_string(&cfg).unwrap();
            let again = Config::from_toml(&back, Path::new("/nonexistent/x.toml"))
                .unwrap_or_else(|e| panic!("{e}\n{back}"));
            assert_eq!(cfg, again, "{back}");
        }
    }
}
