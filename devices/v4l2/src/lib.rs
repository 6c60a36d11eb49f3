//! V4L2 webcam backend of focusd: the real capture path.
//!
//! [`V4l2Camera`] implements [`focusd_core::device::Camera`] with the `v4l` crate: it opens a
//! node by path, `/dev/v4l/by-id` link or USB serial, negotiates YUYV / MJPEG / GREY / RGB3 at
//! the configured size and rate, streams through at least 4 mmap buffers, locks autofocus,
//! exposure and white balance for the sweep, and converts each buffer straight into the
//! caller's RGB24 slice (the loaned shared-memory sample).
//!
//! Time base: `FrameMeta::timestamp_nanos` is the frame's start from the buffer timestamp
//! (`CLOCK_MONOTONIC`, checked from the buffer flags; an end-of-frame stamp is moved back one
//! frame interval, a start-of-exposure stamp kept — except `uvcvideo`'s, which is when the
//! frame's first packet arrived, an exposure time after it began: [`seq::StampRule`]). A
//! frame whose start is earlier than
//! `focusd_core::clock::monotonic_nanos` read right after `set_sweep_control` returned
//! ([`V4l2Camera::last_control_change_nanos`]) is reported `FrameMeta::stale` and not converted.
//!
//! The pure parts (format choice, sequence-gap accounting, control locking and restore,
//! conversion) are unit-tested on the host; the device path is verified against the kernel's
//! `vivid` driver and against an emulated C920 through the kernel's `uvcvideo` under qemu
//! (`tests/vivid/` and `tests/uvc/` of the repository).
//!
//! Control originals are read before STREAMON ([`controls::ControlState::remember_originals`]):
//! `uvcvideo`'s C920 quirk rewrites its cached controls at stream start, and a refused
//! rewrite leaves the cache stale.

#![deny(unsafe_code)]

pub mod camera;
pub mod config;
pub mod controls;
pub mod convert;
pub mod select;
pub mod seq;
#[expect(
    unsafe_code,
    reason = "ioctl and mmap FFI; every block carries a SAFETY comment"
)]
pub mod sys;
#[expect(
    unsafe_code,
    reason = "AVX-512 intrinsics (loads, stores, the feature-gated call); every block carries a SAFETY comment"
)]
pub mod yuyv_simd;

pub use camera::{get_control_on, set_control_on, NamedControl, V4l2Camera};
pub use config::{DeviceSelector, ExposureSetting, V4l2Config};
