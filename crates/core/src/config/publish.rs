//! `[publish]`: the shared-memory services.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};

/// `[publish]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct PublishConfig {
    /// Service name prefix: every service is `{prefix}/…`.
    pub prefix: String,
    /// iceoryx2 root directory (absolute); empty = iceoryx2's default. `FOCUSD_IPC_ROOT`
    /// overrides it.
    pub ipc_root: PathBuf,
    /// Subscribers the stack service admits.
    pub max_subscribers: usize,
    /// Stacks buffered per subscriber; when full the oldest is replaced (and counted by the
    /// subscriber as a sequence gap).
    pub subscriber_buffer: usize,
    /// Stacks one subscriber may hold at once.
    pub subscriber_borrowed: usize,
    /// Compute a CRC-32 of every payload into the header (costs ~10 ms per 48 MB stack).
    pub checksum: bool,
    /// Sweep mode: also publish every kept slice on `{prefix}/slice` as it is captured, so a
    /// consumer can work on a sweep's slices before its stack is complete (`focus-infer`
    /// preprocesses them). The service holds the same number of chunks as the stack
    /// service, each of one slice. Rolling mode publishes a stack per slice and ignores it.
    pub slices: bool,
    /// Statistics period, milliseconds.
    pub stats_interval_ms: u64,
}

impl Default for PublishConfig {
    fn default() -> Self {
        Self {
            prefix: "focusd".to_owned(),
            ipc_root: PathBuf::new(),
            max_subscribers: 8,
            subscriber_buffer: 2,
            subscriber_borrowed: 2,
            checksum: false,
            slices: true,
            stats_interval_ms: 2000,
        }
    }
}

fn prefix_invalid(p: &str) -> bool {
    p.is_empty()
        || p.len() > 100
        || p.split('/').any(|c| {
            c.is_empty()
                || !c
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-' || b == b'.')
        })
}

impl PublishConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if prefix_invalid(&self.prefix) {
            return invalid(
                "publish.prefix",
                format!(
                    "is {:?}; use [A-Za-z0-9_.-] components separated by '/', e.g. \"focusd\"",
                    self.prefix
                ),
            );
        }
        if !self.ipc_root.as_os_str().is_empty() && !self.ipc_root.is_absolute() {
            return invalid(
                "publish.ipc-root",
                format!(
                    "is {}; give an absolute directory such as /run/focusd/iceoryx2",
                    self.ipc_root.display()
                ),
            );
        }
        if std::fs::metadata(&self.ipc_root).is_ok_and(|m| !m.is_dir()) {
            return invalid(
                "publish.ipc-root",
                format!(
                    "is {}, which exists and is not a directory; give a directory",
                    self.ipc_root.display()
                ),
            );
        }
        for (key, v, max) in [
            ("publish.max-subscribers", self.max_subscribers, 64),
            ("publish.subscriber-buffer", self.subscriber_buffer, 16),
            ("publish.subscriber-borrowed", self.subscriber_borrowed, 16),
        ] {
            if v == 0 || v > max {
                return invalid(key, format!("is {v}; use 1–{max}"));
            }
        }
        if !(100..=3_600_000).contains(&self.stats_interval_ms) {
            return invalid(
                "publish.stats-interval-ms",
                format!("is {}; use 100–3600000", self.stats_interval_ms),
            );
        }
        Ok(())
    }
}
