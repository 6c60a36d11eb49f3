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
//! The handles are not `Send`: the thread that opens the sensor is the one that reads it.

use std::ffi::{c_char, c_int, c_void, CStr, CString};
use std::ptr::NonNull;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, Once, OnceLock};

use focusd_core::clock::monotonic_nanos;
use focusd_core::config::{DepthSensorConfig, DeviceLogLevel};
use focusd_core::depth_sensor::{
    choose_pipeline, LinkState, LinkWatch, PacketPipeline, PipelineError,
};
use focusd_core::device::{DepthFrame, DepthSensor, DepthSensorError, DepthSensorInfo};
use focusd_core::geometry::Intrinsics;
use libfreenect2_sys as sys;

/// One wait for a depth frame, milliseconds (a frame is due every 33 ms).
pub const WAIT_MS: c_int = 500;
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
    // SAFETY: no arguments, no state: returns a constant of the compiled library.
    let bits = unsafe { sys::fn2_pipelines() };
    [
        (sys::FN2_PIPELINE_CPU, PacketPipeline::Cpu),
        (sys::FN2_PIPELINE_GL, PacketPipeline::Gl),
        (sys::FN2_PIPELINE_CL, PacketPipeline::Cl),
        (sys::FN2_PIPELINE_CUDA, PacketPipeline::Cuda),
    ]
    .into_iter()
    .filter(|(bit, _)| bits & bit != 0)
    .map(|(_, p)| p)
    .collect()
}

/// The libfreenect2 version the shim was built against.
#[must_use]
pub fn library_version() -> String {
    // SAFETY: returns a pointer to a static NUL-terminated string literal in the shim.
    unsafe { CStr::from_ptr(sys::fn2_version()) }
        .to_string_lossy()
        .into_owned()
}

/// Set by the log callback when libusb reports the device gone.
static NO_DEVICE_LOGGED: AtomicBool = AtomicBool::new(false);
static LOGGER: Once = Once::new();
static LOGGER_ERROR: OnceLock<Mutex<Option<String>>> = OnceLock::new();

unsafe extern "C" fn on_log(_user: *mut c_void, level: c_int, message: *const c_char) {
    if message.is_null() {
        return;
    }
    // SAFETY: the shim passes the `c_str()` of a live std::string for the call's duration.
    let line = unsafe { CStr::from_ptr(message) }.to_string_lossy();
    if line.contains(focusd_core::depth_sensor::NO_DEVICE_LOG_MARK) {
        NO_DEVICE_LOGGED.store(true, Ordering::Relaxed);
    }
    match level {
        sys::FN2_LOG_ERROR => tracing::error!(target: "libfreenect2", "{line}"),
        sys::FN2_LOG_WARNING => tracing::warn!(target: "libfreenect2", "{line}"),
        sys::FN2_LOG_INFO => tracing::info!(target: "libfreenect2", "{line}"),
        _ => tracing::debug!(target: "libfreenect2", "{line}"),
    }
}

/// Routes libfreenect2's log to `tracing` at `level`; the first call wins (libfreenect2 has
/// one global logger, set once at start-up).
fn install_logger(level: DeviceLogLevel) -> Result<(), Kinect2Error> {
    LOGGER.call_once(|| {
        let level = match level {
            DeviceLogLevel::None => sys::FN2_LOG_NONE,
            DeviceLogLevel::Error => sys::FN2_LOG_ERROR,
            DeviceLogLevel::Warning => sys::FN2_LOG_WARNING,
            DeviceLogLevel::Info => sys::FN2_LOG_INFO,
            DeviceLogLevel::Debug => sys::FN2_LOG_DEBUG,
        };
        let mut err = ErrBuf::new();
        // SAFETY: `on_log` matches `fn2_log_fn` and is valid for the program's lifetime; the
        // user pointer is unused (null); `err` is a writable buffer of the stated length.
        let rc = unsafe {
            sys::fn2_set_logger(level, on_log, std::ptr::null_mut(), err.ptr(), err.len())
        };
        let failed = (rc != sys::FN2_OK).then(|| err.message());
        let _ = LOGGER_ERROR.set(Mutex::new(failed));
    });
    match LOGGER_ERROR
        .get()
        .and_then(|m| m.lock().ok().and_then(|g| g.clone()))
    {
        Some(e) => Err(Kinect2Error::Library(e)),
        None => Ok(()),
    }
}

/// A buffer the shim writes its error sentences into.
struct ErrBuf([c_char; 512]);

impl ErrBuf {
    fn new() -> Self {
        Self([0; 512])
    }
    fn ptr(&mut self) -> *mut c_char {
        self.0.as_mut_ptr()
    }
    fn len(&self) -> usize {
        self.0.len()
    }
    fn message(&self) -> String {
        // SAFETY: the buffer starts zeroed and the shim always NUL-terminates within it, so
        // there is a NUL inside the array.
        unsafe { CStr::from_ptr(self.0.as_ptr()) }
            .to_string_lossy()
            .into_owned()
    }
}

/// The libfreenect2 context (USB context, enumeration).
struct Context(NonNull<sys::fn2_context>);

impl Context {
    fn new() -> Result<Self, Kinect2Error> {
        let mut err = ErrBuf::new();
        // SAFETY: `err` is a writable buffer of the stated length.
        let p = unsafe { sys::fn2_context_new(err.ptr(), err.len()) };
        NonNull::new(p)
            .map(Self)
            .ok_or_else(|| Kinect2Error::Library(err.message()))
    }

    /// Enumerates the bus; the serials found.
    fn serials(&mut self) -> Result<Vec<String>, Kinect2Error> {
        let mut err = ErrBuf::new();
        // SAFETY: a live context; `err` as above.
        let n = unsafe { sys::fn2_enumerate(self.0.as_ptr(), err.ptr(), err.len()) };
        if n < 0 {
            return Err(Kinect2Error::Library(err.message()));
        }
        let mut out = Vec::new();
        for i in 0..n {
            let mut serial = ErrBuf::new();
            // SAFETY: a live, enumerated context; both buffers writable with their lengths.
            let rc = unsafe {
                sys::fn2_serial(
                    self.0.as_ptr(),
                    i,
                    serial.ptr(),
                    serial.len(),
                    err.ptr(),
                    err.len(),
                )
            };
            if rc != sys::FN2_OK {
                return Err(Kinect2Error::Library(err.message()));
            }
            out.push(serial.message());
        }
        Ok(out)
    }
}

impl Drop for Context {
    fn drop(&mut self) {
        // SAFETY: created by fn2_context_new and freed once; `Kinect2Sensor` drops its device
        // first (field order), so no device of this context is still open.
        unsafe { sys::fn2_context_free(self.0.as_ptr()) }
    }
}

/// An open, started device.
struct Device(NonNull<sys::fn2_device>);

impl Device {
    fn call(
        &mut self,
        f: impl FnOnce(*mut sys::fn2_device, &mut ErrBuf) -> c_int,
    ) -> Result<c_int, Kinect2Error> {
        let mut err = ErrBuf::new();
        let rc = f(self.0.as_ptr(), &mut err);
        if rc == sys::FN2_ERROR {
            return Err(Kinect2Error::Library(err.message()));
        }
        Ok(rc)
    }
}

impl Drop for Device {
    fn drop(&mut self) {
        // SAFETY: opened by fn2_open and freed once, before its context (field order).
        unsafe { sys::fn2_device_free(self.0.as_ptr()) }
    }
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
        install_logger(cfg.log_level)?;
        let pipeline = choose_pipeline(cfg.pipeline, &available_pipelines())?;
        let mut context = Context::new()?;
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
            depth_mm: vec![0.0; sys::FN2_DEPTH_WIDTH * sys::FN2_DEPTH_HEIGHT],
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
    let serials = context.serials()?;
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
        PacketPipeline::Gl => sys::FN2_PIPELINE_GL,
        PacketPipeline::Cl => sys::FN2_PIPELINE_CL,
        PacketPipeline::Cuda => sys::FN2_PIPELINE_CUDA,
        PacketPipeline::Cpu | PacketPipeline::Auto => sys::FN2_PIPELINE_CPU,
    };
    let c_serial = CString::new(serial.clone())
        .map_err(|_| Kinect2Error::Library(format!("serial {serial:?} holds a NUL byte")))?;
    let mut err = ErrBuf::new();
    // SAFETY: a live, enumerated context; `c_serial` outlives the call; `err` as above. The
    // shim hands the pipeline it creates to libfreenect2, which owns it from then on.
    let p = unsafe {
        sys::fn2_open(
            context.0.as_ptr(),
            c_serial.as_ptr(),
            0,
            bit,
            err.ptr(),
            err.len(),
        )
    };
    let mut device = Device(NonNull::new(p).ok_or_else(|| Kinect2Error::Library(err.message()))?);
    device.call(|d, e| {
        // SAFETY: a live device; `e` is a writable buffer of its length.
        unsafe {
            sys::fn2_configure(
                d,
                cfg.min_depth_m,
                cfg.max_depth_m,
                c_int::from(cfg.bilateral_filter),
                c_int::from(cfg.edge_aware_filter),
                e.ptr(),
                e.len(),
            )
        }
    })?;
    // SAFETY: as above; depth only (colour is not used).
    device.call(|d, e| unsafe { sys::fn2_start(d, 0, e.ptr(), e.len()) })?;
    let mut ir = sys::fn2_ir_params::default();
    // SAFETY: a started device; `ir` is a writable fn2_ir_params.
    device.call(|d, e| unsafe { sys::fn2_get_ir_params(d, &raw mut ir, e.ptr(), e.len()) })?;
    let info = DepthSensorInfo {
        intrinsics: Intrinsics {
            width: u32::try_from(sys::FN2_DEPTH_WIDTH).unwrap_or(512),
            height: u32::try_from(sys::FN2_DEPTH_HEIGHT).unwrap_or(424),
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
        if NO_DEVICE_LOGGED.swap(false, Ordering::Relaxed) {
            self.link
                .log_line(focusd_core::depth_sensor::NO_DEVICE_LOG_MARK);
        }
        let Some(device) = self.device.as_mut() else {
            return Err(DepthSensorError::Disconnected(
                "the Kinect V2 is closed after an unplug; reopen it".into(),
            ));
        };
        let mut meta = sys::fn2_depth_info::default();
        let buf = &mut self.depth_mm;
        let rc = device.call(|d, e| {
            // SAFETY: a started device; `buf` holds `buf.len()` floats; `meta` is writable.
            unsafe {
                sys::fn2_wait_depth(
                    d,
                    WAIT_MS,
                    buf.as_mut_ptr(),
                    buf.len(),
                    &raw mut meta,
                    e.ptr(),
                    e.len(),
                )
            }
        });
        let stamp = monotonic_nanos();
        match rc {
            Ok(sys::FN2_TIMEOUT) => match self.link.timeout() {
                LinkState::Gone(why) => Err(self.gone(why)),
                LinkState::Up => Err(DepthSensorError::Io(format!(
                    "no depth frame from the Kinect V2 within {WAIT_MS} ms"
                ))),
            },
            Ok(_) => {
                if let LinkState::Gone(why) = self.link.frame() {
                    return Err(self.gone(why));
                }
                let n = meta.width as usize * meta.height as usize;
                let depth_m = self.depth_mm[..n.min(self.depth_mm.len())]
                    .iter()
                    .map(|&mm| {
                        let m = mm / 1000.0;
                        if m.is_finite() && m > 0.0 {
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
            Err(e) => Err(DepthSensorError::Io(e.to_string())),
        }
    }

    fn reopen(&mut self) -> Result<(), DepthSensorError> {
        self.device = None;
        self.link.reset();
        NO_DEVICE_LOGGED.store(false, Ordering::Relaxed);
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
