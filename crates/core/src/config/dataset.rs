//! `[dataset]`: the dataset writer (`focus-dataset`).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};

/// `[dataset]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct DatasetConfig {
    /// Directory of the shards and `manifest.json` (created 0700; absolute, or relative to the
    /// working directory).
    pub dir: PathBuf,
    /// A shard is closed after this many samples …
    pub shard_max_samples: u32,
    /// … or once it holds this many MiB, whichever comes first.
    pub shard_max_mib: u32,
    /// Name of the captures this run records; the writer numbers them (`NAME-000`, `NAME-001`,
    /// …), starting a new one whenever the daemon restarts (a new scene).
    pub capture: String,
    /// Fraction of captures set aside for testing (split by capture, never by sample).
    pub test_fraction: f64,
    /// Seed of that split.
    pub split_seed: u64,
    /// Also keep each sample's source stack as the daemon published it: the slices at full
    /// resolution in their wire format, the depth sensor's depth and the simulator's ground
    /// truth (`raw*.npy` members).
    pub raw_stacks: bool,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self {
            dir: PathBuf::from("/var/lib/focusd/dataset"),
            shard_max_samples: 1000,
            shard_max_mib: 512,
            capture: "capture".to_owned(),
            test_fraction: 0.15,
            split_seed: 0,
            raw_stacks: false,
        }
    }
}

impl DatasetConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if self.dir.as_os_str().is_empty() {
            return invalid("dataset.dir", "is empty; name the directory of the shards");
        }
        if !(1..=1_000_000).contains(&self.shard_max_samples) {
            return invalid(
                "dataset.shard-max-samples",
                format!("is {}; use 1–1000000", self.shard_max_samples),
            );
        }
        if !(1..=65_536).contains(&self.shard_max_mib) {
            return invalid(
                "dataset.shard-max-mib",
                format!("is {}; use 1–65536", self.shard_max_mib),
            );
        }
        let name_ok = !self.capture.is_empty()
            && self.capture.len() <= 64
            && self
                .capture
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !name_ok {
            return invalid(
                "dataset.capture",
                format!(
                    "is {:?}; use 1–64 letters, digits, '-' or '_' (it names the samples' keys)",
                    self.capture
                ),
            );
        }
        if !(0.0..1.0).contains(&self.test_fraction) {
            return invalid(
                "dataset.test-fraction",
                format!("is {}; use a fraction in [0, 1)", self.test_fraction),
            );
        }
        Ok(())
    }
}
