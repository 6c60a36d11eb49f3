//! The ROS 2 bridge's library: the ROS 2 messages it publishes ([`msg`]) and how focusd's depth
//! maps and obstacle scans become them ([`convert`], free of I/O). The `focus-ros2` binary
//! moves them from shared memory onto DDS.
#![forbid(unsafe_code)]

pub mod convert;
pub mod msg;
