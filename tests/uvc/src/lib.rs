//! An emulated USB webcam for tests, driven by the kernel's own `uvcvideo`.
//!
//! The camera is a USB/IP device ([`usbip`]): the kernel's virtual host controller
//! `vhci-hcd` is handed one end of a loopback TCP connection and this process answers on
//! the other, so the guest kernel enumerates a high-speed USB device and binds `uvcvideo`
//! to it exactly as it binds a Logitech C920 (same USB ids, so the shipped udev rules name
//! it). What it is ([`model`], [`descriptors`]): a camera terminal with auto-exposure mode,
//! exposure time, focus and autofocus, a processing unit with brightness and white balance
//! (temperature and auto), YUYV and MJPEG at 640×480 and 320×240, a serial number. How it
//! streams ([`stream`]): probe/commit, alternate setting 1's isochronous endpoint, payload
//! headers. The frames come from the simulator ([`focusd_sim::SimCamera`]) at the focus
//! the host last set, blended while the lens settles; every class control transfer takes a
//! configurable latency ([`device`]).
//!
//! The kernel's UVC gadget function on `usbip-vudc` would be the other way to make such a
//! camera; this one was chosen because the device side is then ordinary code — the control
//! latency, the settle and the exact moment each frame is exposed are the test's to set,
//! and what the host sent is logged from the camera's side — and the guest needs only
//! `vhci-hcd` and `uvcvideo` (no gadget configfs, no gadget program in between).

#![forbid(unsafe_code)]

pub mod descriptors;
pub mod device;
pub mod model;
pub mod stream;
pub mod usbip;
