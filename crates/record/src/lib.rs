//! Files people and programs read: focal-stack records on disk ([`Record`]: PNG slices, `.npy`
//! depth, JSON facts — one format for `focusctl dump`, `focus-sim render` and offline runs),
//! the pictures drawn from them, and owner-only file writing (camera frames are private data).
#![forbid(unsafe_code)]

pub mod files;
pub mod npy;
pub mod pictures;
mod record;

pub use record::{
    slice_file, DepthMap, DepthSensorRecord, LensRecord, Record, RecordError, RecordMeta,
    SliceRecord, TransformRecord, FORMAT, VERSION,
};
