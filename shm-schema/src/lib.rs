//! The byte layout of every message focusd sends over iceoryx2 shared memory.
//!
//! This crate is deliberately tiny and hardware-free: `#[repr(C)]` headers that iceoryx2 can
//! place in shared memory (`ZeroCopySend`, explicit `type_name`s so Python and other languages
//! can match them), a magic and a layout version in every message, a byte-offset table for every
//! variable-size block, and `validate()` functions that check every size and offset against the
//! payload length before a reader touches a byte. Both the daemon and every consumer depend on
//! it; it depends on nothing that talks to a device.
//!
//! # Messages
//!
//! | service                         | pattern            | header / payload                          |
//! |---------------------------------|--------------------|-------------------------------------------|
//! | `{prefix}/stack`                | publish-subscribe  | [`StackHeader`] + `[u8]` (see below)      |
//! | `{prefix}/stack/ready`          | event              | notified after every stack is sent        |
//! | `{prefix}/slice`                | publish-subscribe  | [`StackHeader`] + `[u8]`, one slice (below) |
//! | `{prefix}/slice/ready`          | event              | notified after every slice and every stack |
//! | `{prefix}/stats/{name}`         | publish-subscribe  | [`StatsMessage`]                          |
//! | `{prefix}/depth/{method}`       | publish-subscribe  | [`DepthHeader`] + `[u8]`                  |
//! | `{prefix}/depth/{method}/ready` | event              | notified after every depth map            |
//! | `{prefix}/obstacles/{method}`   | publish-subscribe  | [`ObstacleScan`]                          |
//! | `{prefix}/sample`               | publish-subscribe  | [`SampleHeader`] + `[u8]` (registered samples) |
//! | `{prefix}/sample/ready`         | event              | notified after every sample               |
//!
//! # Stack payload
//!
//! The payload is a byte slice that starts 8-byte aligned (it follows iceoryx2's headers; the
//! service sets no `payload_alignment`, which iceoryx2 0.10 would apply to every `u8` element).
//! Blocks are located by the [`BlockRef`] table in the header, each starting at an offset that is
//! a multiple of [`PAYLOAD_ALIGNMENT`] from the payload start:
//!
//! * `slices`: `slice_count` images, slice-major `[N][height][row_stride_bytes]`, pixels as given
//!   by `pixel_format` (RGB24 canonical: `[N][H][W][3]` when `row_stride_bytes == 3 * width`);
//! * `depth` (flag [`FLAG_DEPTH`]): depth-sensor depth in its own frame, `f32` little-endian
//!   metres, `depth_meta.width * depth_meta.height` values row-major,
//!   [`focusd_core::depthmap::INVALID_DEPTH_M`] where invalid: the per-pixel temporal median of
//!   the sensor's frames during the sweep;
//! * `depth_valid_frames` (with `depth`): per depth pixel, `u16`, how many of those frames
//!   were valid there (0 where the depth is invalid);
//! * `ground_truth` (flag [`FLAG_GROUND_TRUTH`], simulator only): exact depth in the webcam frame,
//!   `f32` metres, `width * height` values.
//!
//! All integers and floats are little-endian (the only byte order iceoryx2 shares memory in
//! practice). The Python mirror of every struct is `python/focusd/shm.py`; the unit
//! test `layout_table` prints the offsets both sides are checked against.
//!
//! # Slices ahead of their stack
//!
//! In sweep mode (with `publish.slices`) each kept slice is also sent on `{prefix}/slice` the
//! moment it is captured, as a one-slice stack message: the stack's camera facts and flags
//! (`FLAG_INTRINSICS`, `FLAG_LENS`; no depth, ground truth or checksum), `slice_meta[0]` the
//! frame, `sequence` counting slices (gaps are slices a subscriber missed),
//! `sweep_start_nanos` the start of the sweep it belongs to. Its place in the coming stack is
//! the slot whose focus value it carries; it is the same frame, byte for byte, as that slot
//! (same `camera_sequence` and `timestamp_nanos`). A consumer that preprocesses slices as
//! they come has only the last one left when the stack arrives.
//!
//! # Reading and writing
//!
//! Readers get validated views ([`StackView`], [`DepthView`]); writers fill messages through
//! validated write views ([`StackMut`], [`DepthMut`]), so no producer computes an offset by
//! hand. The conversions between these wire structs and the working types of `focusd-core`
//! (intrinsics, lens model, transforms, obstacle bands) are `From` impls here.
#![deny(unsafe_code)]

use core::fmt;

use iceoryx2::prelude::ZeroCopySend;

mod convert;
mod depth;
mod names;
mod sample;
mod stack;
mod stats;

pub use depth::{
    DepthError, DepthHeader, DepthLayout, DepthMut, DepthView, ObstacleScan,
    DEPTH_FARTHER_THAN_BOUND, DEPTH_FLAG_FAR_BOUND,
};
pub use focusd_core::depthmap::MAX_BANDS;
pub use focusd_core::format::{fourcc_name, FOURCC_RGB24, FOURCC_YUYV};
pub use focusd_core::sweep::{MAX_IMAGE_SIDE, MAX_SLICES};
pub use names::{ServiceNameError, ServiceNames};
pub use sample::{
    SampleBlocks, SampleError, SampleHeader, SampleLayout, SampleMut, SampleView,
    SAMPLE_FLAG_FULL_DEPTH, SAMPLE_FLAG_LENS, SAMPLE_MAGIC,
};
pub use stack::{StackBlocks, StackError, StackLayout, StackMut, StackView};
pub use stats::{StatEntry, StatsMessage, MAX_STAT_ENTRIES};

/// Version of every layout in this crate; bumped on any change of a `#[repr(C)]` struct.
///
/// 2: [`LensMeta::breathing_per_control`] and [`FLAG_DEPTH_POSE`] (camera facts travel with
/// every stack).
/// 3: the depth block is a temporal median with its `depth_valid_frames` block, the device
/// clock of its first and last frame in [`DepthMeta`], and [`FLAG_DEPTH_MISSING`]; the
/// registered sample ([`SampleHeader`]).
/// 4: [`DepthHeader::model_id`] and [`DepthHeader::preprocessed_nanos`] (a network's depth
/// says which model made it, and when its input was ready).
pub const LAYOUT_VERSION: u32 = 6;
/// Magic of a [`StackHeader`]: `b"FDST"` little-endian.
pub const STACK_MAGIC: u32 = u32::from_le_bytes(*b"FDST");
/// Magic of a [`StatsMessage`]: `b"FDSS"`.
pub const STATS_MAGIC: u32 = u32::from_le_bytes(*b"FDSS");
/// Magic of a [`DepthHeader`]: `b"FDDP"`.
pub const DEPTH_MAGIC: u32 = u32::from_le_bytes(*b"FDDP");
/// Magic of an [`ObstacleScan`]: `b"FDOB"`.
pub const OBSTACLE_MAGIC: u32 = u32::from_le_bytes(*b"FDOB");
/// Alignment of every block's offset inside a payload.
pub const PAYLOAD_ALIGNMENT: usize = 64;

/// The stack is a rolling window (latest slice per focus position), not one sweep.
pub const FLAG_ROLLING: u32 = 1 << 0;
/// `intrinsics` holds calibrated webcam intrinsics.
pub const FLAG_INTRINSICS: u32 = 1 << 1;
/// `lens` holds a lens focus model.
pub const FLAG_LENS: u32 = 1 << 2;
/// The `depth` block and `depth_meta` are present.
pub const FLAG_DEPTH: u32 = 1 << 3;
/// The `ground_truth` block is present (simulator).
pub const FLAG_GROUND_TRUTH: u32 = 1 << 4;
/// `payload_crc32` holds the CRC-32 (zlib polynomial) of the whole payload.
pub const FLAG_CHECKSUM: u32 = 1 << 5;
/// `depth_meta.webcam_from_kinect` is known (calibrated, or exact on the simulator); without
/// it the depth block cannot be registered into the webcam grid.
pub const FLAG_DEPTH_POSE: u32 = 1 << 6;
/// A depth sensor is configured but its depth is missing from this stack: no depth frame
/// arrived during the sweep (the sensor was unplugged or late). [`FLAG_DEPTH`] is clear and
/// the depth blocks are absent; the daemon counts such stacks (`stacks_without_depth`).
pub const FLAG_DEPTH_MISSING: u32 = 1 << 7;

/// Bytes per pixel of a supported pixel format, or `None`.
#[must_use]
pub fn bytes_per_pixel(pixel_format: u32) -> Option<u32> {
    focusd_core::format::SliceFormat::from_fourcc(pixel_format)
        .and_then(|f| u32::try_from(f.bytes_per_pixel()).ok())
}

/// Location of a block inside a payload.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("focusd::BlockRef")]
#[repr(C)]
pub struct BlockRef {
    /// Byte offset from the start of the payload.
    pub offset: u64,
    /// Length in bytes; 0 when absent.
    pub length: u64,
}

/// Pinhole intrinsics with plumb-bob distortion (`OpenCV` order k1, k2, p1, p2, k3).
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("focusd::CameraIntrinsics")]
#[repr(C)]
pub struct CameraIntrinsics {
    /// Focal length x, pixels.
    pub fx: f64,
    /// Focal length y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// k1, k2, p1, p2, k3.
    pub distortion: [f64; 5],
    /// Width of the image these intrinsics describe.
    pub width: u32,
    /// Height of that image.
    pub height: u32,
}

/// The lens of a stack's camera: thin-lens constants and the focus model (the focus control
/// maps linearly to the lens-to-sensor distance); the wire form of
/// [`focusd_core::optics::LensModel`].
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("focusd::LensMeta")]
#[repr(C)]
pub struct LensMeta {
    /// Focal length, mm.
    pub focal_length_mm: f64,
    /// Aperture f-number.
    pub f_number: f64,
    /// Pixel pitch at the output resolution, µm.
    pub pixel_pitch_um: f64,
    /// Lens-to-sensor distance at `control_min`, mm.
    pub sensor_distance_at_min_mm: f64,
    /// Lens-to-sensor distance at `control_max`, mm.
    pub sensor_distance_at_max_mm: f64,
    /// Focus control value of the first calibration point.
    pub control_min: i32,
    /// Focus control value of the second calibration point.
    pub control_max: i32,
    /// Focus breathing: relative image magnification per focus-control unit from
    /// `control_min` (0 = none).
    pub breathing_per_control: f64,
}

/// A rigid transform `a_from_b`: `p_a = R · p_b + t`.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("focusd::Transform")]
#[repr(C)]
pub struct Transform {
    /// Row-major 3×3 rotation.
    pub rotation: [f64; 9],
    /// Translation, metres.
    pub translation_m: [f64; 3],
}

/// Metadata of the depth-sensor block of a stack.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("focusd::DepthMeta")]
#[repr(C)]
pub struct DepthMeta {
    /// Depth image width, pixels (512 for a Kinect V2).
    pub width: u32,
    /// Depth image height, pixels (424 for a Kinect V2).
    pub height: u32,
    /// Depth frames whose host stamp fell inside the sweep: the frames of the median.
    pub frames_aggregated: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Host stamp of the first of those frames, `CLOCK_MONOTONIC` ns.
    pub first_timestamp_nanos: u64,
    /// Host stamp of the last of those frames, `CLOCK_MONOTONIC` ns.
    pub last_timestamp_nanos: u64,
    /// The device's own clock at the first of those frames, unwrapped (Kinect V2: ticks of
    /// 0.125 ms since the device started).
    pub first_device_ticks: u64,
    /// The device's own clock at the last of those frames, unwrapped.
    pub last_device_ticks: u64,
    /// IR camera intrinsics and distortion.
    pub ir_intrinsics: CameraIntrinsics,
    /// Maps points in the depth sensor's frame into the webcam's frame.
    pub webcam_from_kinect: Transform,
}

/// Per-slice metadata.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("focusd::SliceMeta")]
#[repr(C)]
pub struct SliceMeta {
    /// Focus control value requested.
    pub focus_requested: i32,
    /// Focus control value the device reported back.
    pub focus_readback: i32,
    /// Exposure in effect, µs.
    pub exposure_micros: u32,
    /// Frames discarded before this one while the lens settled (stale buffers + settle frames).
    pub frames_discarded: u32,
    /// Buffer timestamp, `CLOCK_MONOTONIC` ns.
    pub timestamp_nanos: u64,
    /// Device frame sequence number.
    pub camera_sequence: u64,
}

/// Header of a focal-stack message. The payload layout is described in the crate docs.
#[derive(Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("focusd::StackHeader")]
#[repr(C)]
pub struct StackHeader {
    /// [`STACK_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// Stack sequence number, starting at 0 for each daemon start; consumers count gaps.
    pub sequence: u64,
    /// `CLOCK_MONOTONIC` ns when the sweep (or, rolling, the oldest slice) started.
    pub sweep_start_nanos: u64,
    /// `CLOCK_MONOTONIC` ns when the last slice was captured.
    pub sweep_end_nanos: u64,
    /// `CLOCK_MONOTONIC` ns just before the sample was sent.
    pub publish_nanos: u64,
    /// Number of slices, 1..=[`MAX_SLICES`].
    pub slice_count: u32,
    /// Slice width, pixels.
    pub width: u32,
    /// Slice height, pixels.
    pub height: u32,
    /// Bytes from one row to the next.
    pub row_stride_bytes: u32,
    /// Pixel format fourcc ([`FOURCC_RGB24`] or [`FOURCC_YUYV`]).
    pub pixel_format: u32,
    /// `FLAG_*` bits.
    pub flags: u32,
    /// Camera frames the daemon has counted as dropped since it started.
    pub frames_dropped_total: u64,
    /// Stacks the daemon could not publish since it started (no free sample).
    pub stacks_dropped_total: u64,
    /// CRC-32 (zlib) of the whole payload when [`FLAG_CHECKSUM`] is set.
    pub payload_crc32: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// The slices block.
    pub slices: BlockRef,
    /// The depth-sensor block.
    pub depth: BlockRef,
    /// The ground-truth block.
    pub ground_truth: BlockRef,
    /// Valid frames per depth pixel (`u16`), present with the depth block.
    pub depth_valid_frames: BlockRef,
    /// Webcam intrinsics (flag [`FLAG_INTRINSICS`]).
    pub intrinsics: CameraIntrinsics,
    /// Lens focus model (flag [`FLAG_LENS`]).
    pub lens: LensMeta,
    /// Depth-sensor metadata (flag [`FLAG_DEPTH`]).
    pub depth_meta: DepthMeta,
    /// Metadata of slices `0..slice_count`; the rest is zero.
    pub slice_meta: [SliceMeta; MAX_SLICES],
}

impl Default for StackHeader {
    // Hand-written: arrays longer than 32 have no derived Default, and iceoryx2's
    // `loan_slice_uninit` needs one.
    fn default() -> Self {
        Self {
            magic: STACK_MAGIC,
            layout_version: LAYOUT_VERSION,
            sequence: 0,
            sweep_start_nanos: 0,
            sweep_end_nanos: 0,
            publish_nanos: 0,
            slice_count: 0,
            width: 0,
            height: 0,
            row_stride_bytes: 0,
            pixel_format: FOURCC_RGB24,
            flags: 0,
            frames_dropped_total: 0,
            stacks_dropped_total: 0,
            payload_crc32: 0,
            reserved: 0,
            slices: BlockRef::default(),
            depth: BlockRef::default(),
            ground_truth: BlockRef::default(),
            depth_valid_frames: BlockRef::default(),
            intrinsics: CameraIntrinsics::default(),
            lens: LensMeta::default(),
            depth_meta: DepthMeta::default(),
            slice_meta: [SliceMeta::default(); MAX_SLICES],
        }
    }
}

impl fmt::Debug for StackHeader {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = (self.slice_count as usize).min(MAX_SLICES);
        f.debug_struct("StackHeader")
            .field("magic", &fourcc_name(self.magic))
            .field("layout_version", &self.layout_version)
            .field("sequence", &self.sequence)
            .field("sweep_start_nanos", &self.sweep_start_nanos)
            .field("sweep_end_nanos", &self.sweep_end_nanos)
            .field("slice_count", &self.slice_count)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("pixel_format", &fourcc_name(self.pixel_format))
            .field("flags", &format_args!("{:#x}", self.flags))
            .field("slices", &self.slices)
            .field("depth", &self.depth)
            .field("ground_truth", &self.ground_truth)
            .field("depth_valid_frames", &self.depth_valid_frames)
            .field("slice_meta", &&self.slice_meta[..n])
            .finish_non_exhaustive()
    }
}

/// Copies `text` into a fixed, NUL-padded byte array, truncating at a char boundary.
#[must_use]
pub fn fixed_str<const N: usize>(text: &str) -> [u8; N] {
    let mut out = [0u8; N];
    let mut end = text.len().min(N);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    out[..end].copy_from_slice(&text.as_bytes()[..end]);
    out
}

/// Reads a NUL-padded fixed string; invalid UTF-8 is replaced.
#[must_use]
pub fn read_fixed_str(bytes: &[u8]) -> String {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    String::from_utf8_lossy(&bytes[..end]).into_owned()
}

/// `text` with every control character (terminal escape sequences among them) shown as `?`:
/// for names and keys other processes wrote, before they reach a terminal or a log.
#[must_use]
pub fn printable(text: &str) -> String {
    text.chars()
        .map(|c| if c.is_control() { '?' } else { c })
        .collect()
}

/// Rounds `n` up to the next multiple of [`PAYLOAD_ALIGNMENT`], or `None` on overflow.
#[must_use]
pub fn align_up(n: u64) -> Option<u64> {
    let a = PAYLOAD_ALIGNMENT as u64;
    n.checked_add(a - 1).map(|v| v / a * a)
}

#[cfg(test)]
mod layout_tests;
