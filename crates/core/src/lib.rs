//! Pure logic shared by the daemon, the simulator and the consumers: lens optics, sweep
//! scheduling and the small device traits the daemon's backends implement.
//!
//! Nothing here touches a device, a file or shared memory (like `ntp-proto` in ntpd-rs), so it
//! can be unit-tested exhaustively and linked by consumers without pulling in V4L2, the Kinect
//! shim or ONNX Runtime.
#![forbid(unsafe_code)]

pub mod capture;
pub mod clock;
pub mod config;
pub mod depth_sensor;
pub mod depthmap;
pub mod device;
pub mod format;
pub mod geometry;
pub mod luma;
pub mod optics;
pub mod sample;
pub mod settle;
pub mod sweep;
