//! The Kinect V2 as a [`DepthSensor`], through focusd's own `libfreenect2-sys`.
//!
//! * [`Kinect2Sensor::open`] enumerates, opens by serial or index with the configured packet
//!   pipeline (an error names the ones compiled in), configures depth processing, starts the
//!   depth stream alone and only then reads the IR camera parameters (libfreenect2 reads them
//!   from the device inside `start`; before, they are garbage).
//! * Frames: depth in millimetres → metres (≤ 0, NaN, inf → invalid `0.0`), stamped with the
//!   host's `CLOCK_MONOTONIC` on arrival beside the device's wrapping clock and sequence.
//! * Unplug: libfreenect2 has no unplug callback. [`LinkWatch`] calls the device gone after
//!   [`TIMEOUTS_TO_GONE`] silent waits of [`WAIT_MS`] or on the library's
//!   `LIBUSB_ERROR_NO_DEVICE` log line; everything is then closed and [`DepthSensor::reopen`]
//!   enumerates again (streams cannot be restarted, so every reopen is a fresh open).
//! * The library's log goes to `tracing` (target `libfreenect2`) at the level asked for.
//!
//! Two layers over the C API: `libfreenect2-sys` declares it raw; the private `ffi` module
//! here (the crate's only `unsafe`) owns its handles behind safe methods; the rest is the
//! sensor. The handles are not `Send`: the thread that opens the sensor is the one that
//! reads it.

#![deny(unsafe_code)]

#[expect(unsafe_code, reason = "the one module that calls libfreenect2-sys")]
mod ffi;

use focusd_core::clock::monotonic_nanos;
use focusd_core::config::{DepthSensorConfig, DeviceLogLevel};
use focusd_core::depth_sensor::{
    choose_pipeline, LinkState, LinkWatch, PacketPipeline, PipelineError,
};
use focusd_core::device::{DepthFrame, DepthSensor, DepthSensorError, DepthSensorInfo};
use focusd_core::geometry::Intrinsics;

use crate::ffi::{Context, Device, Wait};

/// One wait for a depth frame, milliseconds (a frame is due every 33 ms).
pub const WAIT_MS: i32 = 500;
/// Silent waits in a row after which the device counts as unplugged (1.5 s).
pub const TIMEOUTS_TO_GONE: u32 = 3;

/// How to open the Kinect (`[depth-sensor]`).
#[derive(Debug, Clone, PartialEq)]
pub struct Kinect2Config {
    /// Open this serial; `None`: the device at `index`.
    pub serial: Option<String>,
    /// Position in libfreenect2's enumeration when no serial is given.
    pub index: u32,
    /// Depth packet pipeline.
    pub pipeline: PacketPipeline,
    /// Depth nearer than this is invalid, metres.
    pub min_depth_m: f32,
    /// Depth farther than this is invalid, metres.
    pub max_depth_m: f32,
    /// libfreenect2's bilateral filter.
    pub bilateral_filter: bool,
    /// libfreenect2's edge-aware filter.
    pub edge_aware_filter: bool,
    /// Library log lines at this level or more severe reach `tracing`.
    pub log_level: DeviceLogLevel,
}

impl From<&DepthSensorConfig> for Kinect2Config {
    fn from(d: &DepthSensorConfig) -> Self {
        #[expect(
            clippy::cast_possible_truncation,
            reason = "the section validates both to 0–20 m"
        )]
        let (min_depth_m, max_depth_m) = (d.min_depth_m as f32, d.max_depth_m as f32);
        Self {
            serial: (!d.serial.is_empty()).then(|| d.serial.clone()),
            index: d.index,
            pipeline: d.pipeline,
            min_depth_m,
            max_depth_m,
            bilateral_filter: d.bilateral_filter,
            edge_aware_filter: d.edge_aware_filter,
            log_level: d.log_level,
        }
    }
}

/// Why the Kinect could not be opened.
#[derive(Debug, thiserror::Error)]
pub enum Kinect2Error {
    /// Nothing on the bus.
    #[error(
        "no Kinect V2 found ({count} devices): check that it is plugged into a USB 3 port \
         and powered, and that the udev rules give focusd access to it"
    )]
    NotFound {
        /// Devices found (0).
        count: usize,
    },
    /// `serial` is not among the devices found.
    #[error("no Kinect V2 with serial {serial} (found: {found}); set depth-sensor.serial to one of those")]
    SerialNotFound {
        /// The serial asked for.
        serial: String,
        /// The serials found, comma-separated.
        found: String,
    },
    /// `index` is past the devices found.
    #[error("depth-sensor.index = {index}, but only {count} Kinect V2 were found")]
    IndexOutOfRange {
        /// The index asked for.
        index: u32,
        /// Devices found.
        count: usize,
    },
    /// The pipeline asked for is not compiled in.
    #[error(transparent)]
    Pipeline(#[from] PipelineError),
    /// A libfreenect2 call failed.
    #[error("libfreenect2: {0}")]
    Library(String),
}

/// The pipelines compiled into the linked libfreenect2.
#[must_use]
pub fn available_pipelines() -> Vec<PacketPipeline> {
    let bits = ffi::pipeline_bits();
    [
        (ffi::FN2_PIPELINE_CPU, PacketPipeline::Cpu),
        (ffi::FN2_PIPELINE_GL, PacketPipeline::Gl),
        (ffi::FN2_PIPELINE_CL, PacketPipeline::Cl),
        (ffi::FN2_PIPELINE_CUDA, PacketPipeline::Cuda),
    ]
    .into_iter()
    .filter(|(bit, _)| bits & bit != 0)
    .map(|(_, p)| p)
    .collect()
}

/// The libfreenect2 version the shim was built against.
#[must_use]
pub fn library_version() -> String {
    ffi::version()
}

/// A Kinect V2 read through libfreenect2.
pub struct Kinect2Sensor {
    // Field order is drop order: the device before the context that owns it.
    device: Option<Device>,
    context: Context,
    cfg: Kinect2Config,
    pipeline: PacketPipeline,
    serial: String,
    info: DepthSensorInfo,
    link: LinkWatch,
    depth_mm: Vec<f32>,
}

impl std::fmt::Debug for Kinect2Sensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Kinect2Sensor")
            .field("serial", &self.serial)
            .field("pipeline", &self.pipeline)
            .field("open", &self.device.is_some())
            .finish_non_exhaustive()
    }
}

impl Kinect2Sensor {
    /// Opens and starts the Kinect `cfg` names.
    ///
    /// # Errors
    /// [`Kinect2Error`]: none found, the serial or index not found, the pipeline not compiled
    /// in, or a libfreenect2 failure.
    pub fn open(cfg: Kinect2Config) -> Result<Self, Kinect2Error> {
        ffi::install_logger(match cfg.log_level {
            DeviceLogLevel::None => ffi::FN2_LOG_NONE,
            DeviceLogLevel::Error => ffi::FN2_LOG_ERROR,
            DeviceLogLevel::Warning => ffi::FN2_LOG_WARNING,
            DeviceLogLevel::Info => ffi::FN2_LOG_INFO,
            DeviceLogLevel::Debug => ffi::FN2_LOG_DEBUG,
        })
        .map_err(Kinect2Error::Library)?;
        let pipeline = choose_pipeline(cfg.pipeline, &available_pipelines())?;
        let mut context = Context::new().map_err(Kinect2Error::Library)?;
        let (device, serial, info) = open_device(&mut context, &cfg, pipeline)?;
        tracing::info!(
            serial,
            pipeline = pipeline.name(),
            version = library_version(),
            "Kinect V2 streaming depth"
        );
        Ok(Self {
            device: Some(device),
            context,
            cfg,
            pipeline,
            serial,
            info,
            link: LinkWatch::new(TIMEOUTS_TO_GONE),
            depth_mm: vec![0.0; ffi::FN2_DEPTH_WIDTH * ffi::FN2_DEPTH_HEIGHT],
        })
    }

    /// The serial of the open device.
    #[must_use]
    pub fn serial(&self) -> &str {
        &self.serial
    }

    fn gone(&mut self, why: String) -> DepthSensorError {
        // Close everything now; reopen() opens afresh.
        self.device = None;
        DepthSensorError::Disconnected(why)
    }
}

/// Enumerates, opens, configures and starts; reads the IR parameters after the start.
fn open_device(
    context: &mut Context,
    cfg: &Kinect2Config,
    pipeline: PacketPipeline,
) -> Result<(Device, String, DepthSensorInfo), Kinect2Error> {
    let lib = Kinect2Error::Library;
    let serials = context.serials().map_err(lib)?;
    if serials.is_empty() {
        return Err(Kinect2Error::NotFound { count: 0 });
    }
    let serial = match &cfg.serial {
        Some(s) if serials.contains(s) => s.clone(),
        Some(s) => {
            return Err(Kinect2Error::SerialNotFound {
                serial: s.clone(),
                found: serials.join(", "),
            })
        }
        None => serials
            .get(cfg.index as usize)
            .cloned()
            .ok_or(Kinect2Error::IndexOutOfRange {
                index: cfg.index,
                count: serials.len(),
            })?,
    };
    let bit = match pipeline {
        PacketPipeline::Gl => ffi::FN2_PIPELINE_GL,
        PacketPipeline::Cl => ffi::FN2_PIPELINE_CL,
        PacketPipeline::Cuda => ffi::FN2_PIPELINE_CUDA,
        PacketPipeline::Cpu | PacketPipeline::Auto => ffi::FN2_PIPELINE_CPU,
    };
    let mut device = context.open(&serial, bit).map_err(lib)?;
    device
        .configure(
            cfg.min_depth_m,
            cfg.max_depth_m,
            cfg.bilateral_filter,
            cfg.edge_aware_filter,
        )
        .map_err(lib)?;
    device.start_depth().map_err(lib)?;
    // Only now are they the device's: libfreenect2 reads them inside start.
    let ir = device.ir_params().map_err(lib)?;
    let info = DepthSensorInfo {
        intrinsics: Intrinsics {
            width: u32::try_from(ffi::FN2_DEPTH_WIDTH).unwrap_or(512),
            height: u32::try_from(ffi::FN2_DEPTH_HEIGHT).unwrap_or(424),
            fx: f64::from(ir.fx),
            fy: f64::from(ir.fy),
            cx: f64::from(ir.cx),
            cy: f64::from(ir.cy),
            // Plumb-bob order: k1, k2, p1, p2, k3.
            distortion: [
                f64::from(ir.k1),
                f64::from(ir.k2),
                f64::from(ir.p1),
                f64::from(ir.p2),
                f64::from(ir.k3),
            ],
        },
        // The Kinect does not know where the webcam is: `[depth-sensor.pose]` says.
        webcam_from_kinect: None,
    };
    Ok((device, serial, info))
}

impl DepthSensor for Kinect2Sensor {
    fn info(&self) -> DepthSensorInfo {
        self.info
    }

    fn next_frame(&mut self) -> Result<DepthFrame, DepthSensorError> {
        if ffi::take_no_device_logged() {
            self.link
                .log_line(focusd_core::depth_sensor::NO_DEVICE_LOG_MARK);
        }
        let Some(device) = self.device.as_mut() else {
            return Err(DepthSensorError::Disconnected(
                "the Kinect V2 is closed after an unplug; reopen it".into(),
            ));
        };
        let waited = device.wait_depth(WAIT_MS, &mut self.depth_mm);
        let stamp = monotonic_nanos();
        match waited {
            Ok(Wait::Timeout) => match self.link.timeout() {
                LinkState::Gone(why) => Err(self.gone(why)),
                LinkState::Up => Err(DepthSensorError::Io(format!(
                    "no depth frame from the Kinect V2 within {WAIT_MS} ms"
                ))),
            },
            Ok(Wait::Frame(meta)) => {
                if let LinkState::Gone(why) = self.link.frame() {
                    return Err(self.gone(why));
                }
                let n = (meta.width as usize * meta.height as usize).min(self.depth_mm.len());
                let depth_m = self.depth_mm[..n]
                    .iter()
                    .map(|&mm| {
                        let m = mm / 1000.0;
                        if focusd_core::depthmap::is_valid(m) {
                            m
                        } else {
                            focusd_core::depthmap::INVALID_DEPTH_M
                        }
                    })
                    .collect();
                Ok(DepthFrame {
                    timestamp_nanos: stamp,
                    device_ticks: meta.timestamp,
                    device_sequence: meta.sequence,
                    width: meta.width,
                    height: meta.height,
                    depth_m,
                })
            }
            Err(e) => Err(DepthSensorError::Io(format!("libfreenect2: {e}"))),
        }
    }

    fn reopen(&mut self) -> Result<(), DepthSensorError> {
        self.device = None;
        self.link.reset();
        let _ = ffi::take_no_device_logged();
        match open_device(&mut self.context, &self.cfg, self.pipeline) {
            Ok((device, serial, info)) => {
                self.device = Some(device);
                self.serial = serial;
                self.info = info;
                Ok(())
            }
            Err(e) => Err(DepthSensorError::Disconnected(e.to_string())),
        }
    }
}
