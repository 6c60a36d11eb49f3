//! Self-describing statistics: every process publishes named counters, so `focusctl status`
//! can print any process's figures without knowing them in advance.

use iceoryx2::prelude::ZeroCopySend;

use crate::{fixed_str, read_fixed_str, LAYOUT_VERSION, STATS_MAGIC};

/// Most counters one [`StatsMessage`] carries.
pub const MAX_STAT_ENTRIES: usize = 32;

/// One named figure.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("focusd::StatEntry")]
#[repr(C)]
pub struct StatEntry {
    /// NUL-padded UTF-8 key, e.g. `frames_dropped`.
    pub key: [u8; 24],
    /// Value (counts are exact up to 2^53).
    pub value: f64,
}

/// Statistics of one process, published every few seconds on `{prefix}/stats/{name}`.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("focusd::StatsMessage")]
#[repr(C)]
pub struct StatsMessage {
    /// [`STATS_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// Publishing process id.
    pub process_id: u32,
    /// Valid entries in `entries`.
    pub entry_count: u32,
    /// `CLOCK_MONOTONIC` ns when the figures were taken.
    pub timestamp_nanos: u64,
    /// Seconds since the process started.
    pub uptime_s: f64,
    /// NUL-padded process name, e.g. `focusd` or `focus-dff`.
    pub name: [u8; 32],
    /// The figures.
    pub entries: [StatEntry; MAX_STAT_ENTRIES],
}

impl Default for StatsMessage {
    fn default() -> Self {
        Self {
            magic: STATS_MAGIC,
            layout_version: LAYOUT_VERSION,
            process_id: 0,
            entry_count: 0,
            timestamp_nanos: 0,
            uptime_s: 0.0,
            name: [0; 32],
            entries: [StatEntry::default(); MAX_STAT_ENTRIES],
        }
    }
}

impl StatsMessage {
    /// A message for process `name` holding `entries` (extra entries beyond
    /// [`MAX_STAT_ENTRIES`] are cut; keys longer than 24 bytes are truncated).
    #[must_use]
    pub fn new(name: &str, entries: &[(&str, f64)]) -> Self {
        let mut m = Self {
            name: fixed_str(name),
            ..Self::default()
        };
        for (slot, (k, v)) in m.entries.iter_mut().zip(entries) {
            *slot = StatEntry {
                key: fixed_str(k),
                value: *v,
            };
        }
        m.entry_count = u32::try_from(entries.len().min(MAX_STAT_ENTRIES)).unwrap_or(0);
        m
    }

    /// Whether magic and version match this reader.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        self.magic == STATS_MAGIC
            && self.layout_version == LAYOUT_VERSION
            && self.entry_count as usize <= MAX_STAT_ENTRIES
    }

    /// Process name.
    #[must_use]
    pub fn name(&self) -> String {
        read_fixed_str(&self.name)
    }

    /// The valid `(key, value)` pairs.
    pub fn entries(&self) -> impl Iterator<Item = (String, f64)> + '_ {
        let n = (self.entry_count as usize).min(MAX_STAT_ENTRIES);
        self.entries[..n]
            .iter()
            .map(|e| (read_fixed_str(&e.key), e.value))
    }

    /// The value of `key`, if present.
    #[must_use]
    pub fn get(&self, key: &str) -> Option<f64> {
        self.entries().find(|(k, _)| k == key).map(|(_, v)| v)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn entries_round_trip_and_are_capped() {
        let many: Vec<(String, f64)> = (0..40).map(|i| (format!("k{i}"), f64::from(i))).collect();
        let refs: Vec<(&str, f64)> = many.iter().map(|(k, v)| (k.as_str(), *v)).collect();
        let m = StatsMessage::new("focusd", &refs);
        assert!(m.is_valid());
        assert_eq!(m.name(), "focusd");
        assert_eq!(m.entries().count(), MAX_STAT_ENTRIES);
        assert_eq!(m.get("k31"), Some(31.0));
        assert_eq!(m.get("k32"), None);
    }
}
