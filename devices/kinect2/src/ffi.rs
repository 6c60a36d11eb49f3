//! The one module that calls `libfreenect2-sys`: owned handles with safe methods, so the rest
//! of the crate holds no `unsafe`. Every call passes buffers with their true lengths; the shim
//! catches every C++ exception and NUL-terminates what it writes.

use std::ffi::{c_char, c_int, c_void, CStr, CString};
use std::ptr::NonNull;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Once, OnceLock};

use libfreenect2_sys as sys;

pub(crate) use sys::{fn2_depth_info as DepthInfo, fn2_ir_params as IrParams};
pub(crate) use sys::{
    FN2_DEPTH_HEIGHT, FN2_DEPTH_WIDTH, FN2_LOG_DEBUG, FN2_LOG_ERROR, FN2_LOG_INFO, FN2_LOG_NONE,
    FN2_LOG_WARNING, FN2_PIPELINE_CL, FN2_PIPELINE_CPU, FN2_PIPELINE_CUDA, FN2_PIPELINE_GL,
};

/// A failed shim call: the sentence it wrote.
pub(crate) type CallError = String;

/// Bits of the pipelines compiled into the linked libfreenect2.
pub(crate) fn pipeline_bits() -> u32 {
    // SAFETY: no arguments, no state: returns a constant of the compiled library.
    unsafe { sys::fn2_pipelines() }
}

/// The libfreenect2 version the shim was compiled against.
pub(crate) fn version() -> String {
    // SAFETY: returns a pointer to a static NUL-terminated string literal in the shim.
    unsafe { CStr::from_ptr(sys::fn2_version()) }
        .to_string_lossy()
        .into_owned()
}

/// Set by the log callback when libusb reports the device gone; taken by the sensor.
static NO_DEVICE_LOGGED: AtomicBool = AtomicBool::new(false);
static LOGGER: Once = Once::new();
static LOGGER_RESULT: OnceLock<Result<(), CallError>> = OnceLock::new();

/// Whether libfreenect2 logged the no-device line since the last call (and forgets it).
pub(crate) fn take_no_device_logged() -> bool {
    NO_DEVICE_LOGGED.swap(false, Ordering::Relaxed)
}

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

/// Routes libfreenect2's log to `tracing` at `level` (an `FN2_LOG_*`); the first call wins:
/// libfreenect2 has one global logger, set once at start-up.
pub(crate) fn install_logger(level: c_int) -> Result<(), CallError> {
    LOGGER.call_once(|| {
        let mut err = ErrBuf::new();
        // SAFETY: `on_log` matches `fn2_log_fn` and lives for the whole program; the user
        // pointer is unused (null); `err` is writable for its length.
        let rc = unsafe {
            sys::fn2_set_logger(level, on_log, std::ptr::null_mut(), err.ptr(), err.len())
        };
        let _ = LOGGER_RESULT.set(if rc == sys::FN2_OK {
            Ok(())
        } else {
            Err(err.message())
        });
    });
    LOGGER_RESULT.get().cloned().unwrap_or(Ok(()))
}

/// A buffer the shim writes sentences into.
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
        // SAFETY: the buffer starts zeroed and the shim always NUL-terminates within its
        // length, so a NUL lies inside the array.
        unsafe { CStr::from_ptr(self.0.as_ptr()) }
            .to_string_lossy()
            .into_owned()
    }
}

/// A libfreenect2 context (USB context, enumeration). Not `Send`: it stays in the thread that
/// made it.
pub(crate) struct Context(NonNull<sys::fn2_context>);

impl Context {
    pub(crate) fn new() -> Result<Self, CallError> {
        let mut err = ErrBuf::new();
        // SAFETY: `err` is writable for its length.
        let p = unsafe { sys::fn2_context_new(err.ptr(), err.len()) };
        NonNull::new(p).map(Self).ok_or_else(|| err.message())
    }

    /// Enumerates the bus; the serials found, in libfreenect2's order.
    pub(crate) fn serials(&mut self) -> Result<Vec<String>, CallError> {
        let mut err = ErrBuf::new();
        // SAFETY: a live context; `err` as above.
        let n = unsafe { sys::fn2_enumerate(self.0.as_ptr(), err.ptr(), err.len()) };
        if n < 0 {
            return Err(err.message());
        }
        let mut out = Vec::new();
        for i in 0..n {
            let mut serial = ErrBuf::new();
            // SAFETY: a live, enumerated context; both buffers writable for their lengths.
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
                return Err(err.message());
            }
            out.push(serial.message());
        }
        Ok(out)
    }

    /// Opens the device with `serial` and one `FN2_PIPELINE_*` bit. The device must be
    /// dropped before this context.
    pub(crate) fn open(&mut self, serial: &str, pipeline: u32) -> Result<Device, CallError> {
        let serial =
            CString::new(serial).map_err(|_| format!("serial {serial:?} holds a NUL byte"))?;
        let mut err = ErrBuf::new();
        // SAFETY: a live, enumerated context; `serial` outlives the call; `err` as above. The
        // shim hands the pipeline it creates to libfreenect2, which owns it from then on.
        let p = unsafe {
            sys::fn2_open(
                self.0.as_ptr(),
                serial.as_ptr(),
                0,
                pipeline,
                err.ptr(),
                err.len(),
            )
        };
        NonNull::new(p).map(Device).ok_or_else(|| err.message())
    }
}

impl Drop for Context {
    fn drop(&mut self) {
        // SAFETY: made by fn2_context_new and freed once; its owner drops every device first
        // (the context deletes devices still open).
        unsafe { sys::fn2_context_free(self.0.as_ptr()) }
    }
}

/// An open Kinect V2 with its frame listener. Not `Send`.
pub(crate) struct Device(NonNull<sys::fn2_device>);

/// How a wait for a depth frame ended.
pub(crate) enum Wait {
    /// A frame was copied into the buffer.
    Frame(DepthInfo),
    /// None within the timeout.
    Timeout,
}

impl Device {
    fn check(rc: c_int, err: &ErrBuf) -> Result<c_int, CallError> {
        if rc == sys::FN2_ERROR {
            Err(err.message())
        } else {
            Ok(rc)
        }
    }

    /// libfreenect2's depth processing configuration.
    pub(crate) fn configure(
        &mut self,
        min_depth_m: f32,
        max_depth_m: f32,
        bilateral_filter: bool,
        edge_aware_filter: bool,
    ) -> Result<(), CallError> {
        let mut err = ErrBuf::new();
        // SAFETY: a live device; `err` writable for its length.
        let rc = unsafe {
            sys::fn2_configure(
                self.0.as_ptr(),
                min_depth_m,
                max_depth_m,
                c_int::from(bilateral_filter),
                c_int::from(edge_aware_filter),
                err.ptr(),
                err.len(),
            )
        };
        Self::check(rc, &err).map(drop)
    }

    /// Starts the depth stream alone (once per open).
    pub(crate) fn start_depth(&mut self) -> Result<(), CallError> {
        let mut err = ErrBuf::new();
        // SAFETY: a live device; `err` as above; colour off.
        let rc = unsafe { sys::fn2_start(self.0.as_ptr(), 0, err.ptr(), err.len()) };
        Self::check(rc, &err).map(drop)
    }

    /// The IR camera's parameters (valid after [`Device::start_depth`]).
    pub(crate) fn ir_params(&mut self) -> Result<IrParams, CallError> {
        let mut err = ErrBuf::new();
        let mut ir = IrParams::default();
        // SAFETY: a live device; `ir` is a writable fn2_ir_params; `err` as above.
        let rc =
            unsafe { sys::fn2_get_ir_params(self.0.as_ptr(), &raw mut ir, err.ptr(), err.len()) };
        Self::check(rc, &err).map(|_| ir)
    }

    /// Waits up to `timeout_ms` for a depth frame and copies it (millimetres) into
    /// `depth_mm`, which must hold a 512×424 frame.
    pub(crate) fn wait_depth(
        &mut self,
        timeout_ms: c_int,
        depth_mm: &mut [f32],
    ) -> Result<Wait, CallError> {
        let mut err = ErrBuf::new();
        let mut info = DepthInfo::default();
        // SAFETY: a started device; `depth_mm` is writable for `depth_mm.len()` floats (the
        // shim copies no more); `info` and `err` are writable.
        let rc = unsafe {
            sys::fn2_wait_depth(
                self.0.as_ptr(),
                timeout_ms,
                depth_mm.as_mut_ptr(),
                depth_mm.len(),
                &raw mut info,
                err.ptr(),
                err.len(),
            )
        };
        match Self::check(rc, &err)? {
            sys::FN2_TIMEOUT => Ok(Wait::Timeout),
            _ => Ok(Wait::Frame(info)),
        }
    }
}

impl Drop for Device {
    fn drop(&mut self) {
        // SAFETY: made by fn2_open and freed once, before its context.
        unsafe { sys::fn2_device_free(self.0.as_ptr()) }
    }
}
