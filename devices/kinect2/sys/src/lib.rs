//! Hand-written Rust declarations of focusd's C ABI over libfreenect2
//! (`shim/focusd_freenect2.h`, compiled by `build.rs`). No bindgen: the header is small and
//! the quick start must not need libclang.
//!
//! Everything here is raw and `unsafe` to call; `focusd-kinect2` is the safe wrapper (and the
//! `DepthSensor` implementation). Conventions of every function: handles are opaque; a
//! fallible call returns [`FN2_OK`], [`FN2_TIMEOUT`] or [`FN2_ERROR`] and on error writes a
//! NUL-terminated sentence into `err` (at most `err_len` bytes); no C++ exception crosses the
//! boundary.
#![no_std]
#![expect(non_camel_case_types, reason = "the C names of the shim's types")]

use core::ffi::{c_char, c_int, c_void};

/// Success.
pub const FN2_OK: c_int = 0;
/// A wait ended without a frame.
pub const FN2_TIMEOUT: c_int = 1;
/// Failure; `err` holds why.
pub const FN2_ERROR: c_int = -1;

/// The CPU packet pipeline (always compiled in).
pub const FN2_PIPELINE_CPU: u32 = 1;
/// `OpenGL`.
pub const FN2_PIPELINE_GL: u32 = 2;
/// `OpenCL`.
pub const FN2_PIPELINE_CL: u32 = 4;
/// CUDA.
pub const FN2_PIPELINE_CUDA: u32 = 8;

/// No log lines.
pub const FN2_LOG_NONE: c_int = 0;
/// Errors.
pub const FN2_LOG_ERROR: c_int = 1;
/// Warnings and errors.
pub const FN2_LOG_WARNING: c_int = 2;
/// Informational lines too.
pub const FN2_LOG_INFO: c_int = 3;
/// Everything.
pub const FN2_LOG_DEBUG: c_int = 4;

/// Width of a Kinect V2 depth frame.
pub const FN2_DEPTH_WIDTH: usize = 512;
/// Height of a Kinect V2 depth frame.
pub const FN2_DEPTH_HEIGHT: usize = 424;

/// A libfreenect2 context (`Freenect2`): owns the USB context and every device opened from it.
#[repr(C)]
#[derive(Debug)]
pub struct fn2_context {
    _opaque: [u8; 0],
    _not_send: core::marker::PhantomData<*mut u8>,
}

/// An open Kinect V2 with its frame listener.
#[repr(C)]
#[derive(Debug)]
pub struct fn2_device {
    _opaque: [u8; 0],
    _not_send: core::marker::PhantomData<*mut u8>,
}

/// The IR camera's parameters as the device stores them.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct fn2_ir_params {
    /// Focal length x, pixels.
    pub fx: f32,
    /// Focal length y, pixels.
    pub fy: f32,
    /// Principal point x, pixels.
    pub cx: f32,
    /// Principal point y, pixels.
    pub cy: f32,
    /// Radial distortion, first order.
    pub k1: f32,
    /// Radial distortion, second order.
    pub k2: f32,
    /// Radial distortion, third order.
    pub k3: f32,
    /// Tangential distortion.
    pub p1: f32,
    /// Tangential distortion.
    pub p2: f32,
}

/// What came with a depth frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct fn2_depth_info {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Device clock, ticks of 0.125 ms, wrapping.
    pub timestamp: u32,
    /// Frame sequence number.
    pub sequence: u32,
    /// Zero when the device reported no error.
    pub status: u32,
}

/// Receives library log lines (from libfreenect2's own threads).
pub type fn2_log_fn = unsafe extern "C" fn(user: *mut c_void, level: c_int, message: *const c_char);

// The shim is compiled and linked by build.rs (static `focusd_freenect2_shim`, then
// `freenect2` and the C++ runtime).
extern "C" {
    /// The libfreenect2 version the shim was compiled against (static string).
    pub fn fn2_version() -> *const c_char;
    /// Bits of the pipelines compiled into the library.
    pub fn fn2_pipelines() -> u32;
    /// Installs the global logger; once, before any context.
    pub fn fn2_set_logger(
        level: c_int,
        callback: fn2_log_fn,
        user: *mut c_void,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    /// A new context, or null.
    pub fn fn2_context_new(err: *mut c_char, err_len: usize) -> *mut fn2_context;
    /// Frees a context; its devices must be freed first.
    pub fn fn2_context_free(ctx: *mut fn2_context);
    /// Enumerates the bus: the number of Kinect V2, or `FN2_ERROR`.
    pub fn fn2_enumerate(ctx: *mut fn2_context, err: *mut c_char, err_len: usize) -> c_int;
    /// The serial of device `index` of the last enumeration.
    pub fn fn2_serial(
        ctx: *mut fn2_context,
        index: c_int,
        out: *mut c_char,
        out_len: usize,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    /// Opens by serial (non-null) or index with one pipeline bit; null on failure.
    pub fn fn2_open(
        ctx: *mut fn2_context,
        serial: *const c_char,
        index: c_int,
        pipeline: u32,
        err: *mut c_char,
        err_len: usize,
    ) -> *mut fn2_device;
    /// Depth processing configuration.
    pub fn fn2_configure(
        dev: *mut fn2_device,
        min_depth_m: f32,
        max_depth_m: f32,
        bilateral_filter: c_int,
        edge_aware_filter: c_int,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    /// Starts the depth stream (colour when `color` ≠ 0); once per open.
    pub fn fn2_start(dev: *mut fn2_device, color: c_int, err: *mut c_char, err_len: usize)
        -> c_int;
    /// The IR camera parameters (after `fn2_start`).
    pub fn fn2_get_ir_params(
        dev: *mut fn2_device,
        out: *mut fn2_ir_params,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    /// Waits up to `timeout_ms` for a depth frame, copies it (mm) into `depth_mm` and
    /// releases it.
    pub fn fn2_wait_depth(
        dev: *mut fn2_device,
        timeout_ms: c_int,
        depth_mm: *mut f32,
        capacity: usize,
        info: *mut fn2_depth_info,
        err: *mut c_char,
        err_len: usize,
    ) -> c_int;
    /// Stops the streams.
    pub fn fn2_stop(dev: *mut fn2_device, err: *mut c_char, err_len: usize) -> c_int;
    /// Stops, closes and frees a device, then its listener.
    pub fn fn2_device_free(dev: *mut fn2_device);
}
