//! The shard format of `focus-dataset` (the binary is `src/main.rs`): crash-safe
//! `WebDataset` tar shards and their `manifest.json`, a library so that its benchmark writes
//! exactly what the consumer writes, and its reader ([`read`]) what offline depth runs on.
#![forbid(unsafe_code)]

pub mod read;
pub mod shards;
