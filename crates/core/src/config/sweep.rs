//! `[sweep]`: which focus positions a stack visits and how stacks are formed.

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};
use crate::sweep::{Direction, MAX_SLICES};

/// Sweep or rolling.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum SweepMode {
    /// One stack per complete sweep.
    #[default]
    Sweep,
    /// After every new slice, publish the latest slice of every position.
    Rolling,
}

/// The order a sweep visits its positions in (`sweep.direction`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SweepDirection {
    /// Ascending.
    #[default]
    Up,
    /// Descending.
    Down,
    /// Alternating.
    PingPong,
}

impl From<SweepDirection> for Direction {
    fn from(d: SweepDirection) -> Self {
        match d {
            SweepDirection::Up => Direction::Up,
            SweepDirection::Down => Direction::Down,
            SweepDirection::PingPong => Direction::PingPong,
        }
    }
}

/// `[sweep]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct SweepConfig {
    /// Number of focus positions, evenly spaced over the control's range.
    pub slices: usize,
    /// Explicit focus values instead (overrides `slices`).
    pub values: Vec<i32>,
    /// `up`, `down` or `ping-pong`.
    pub direction: SweepDirection,
    /// `sweep` or `rolling`.
    pub mode: SweepMode,
    /// Frames discarded after each focus change, on top of stale buffers.
    pub settle_frames: u32,
    /// Stop after this many stacks (0 = run forever); for tests and dataset runs.
    pub max_stacks: u64,
}

impl Default for SweepConfig {
    fn default() -> Self {
        Self {
            slices: 10,
            values: Vec::new(),
            direction: SweepDirection::Up,
            mode: SweepMode::Sweep,
            settle_frames: 1,
            max_stacks: 0,
        }
    }
}

/// Most frames a sweep discards after each focus change.
pub const MAX_SETTLE_FRAMES: u32 = 100;

impl SweepConfig {
    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if self.values.is_empty() && !(1..=MAX_SLICES).contains(&self.slices) {
            return invalid(
                "sweep.slices",
                format!(
                    "is {}; use 1–{MAX_SLICES} (the stack message's cap)",
                    self.slices
                ),
            );
        }
        if self.values.len() > MAX_SLICES {
            return invalid(
                "sweep.values",
                format!(
                    "has {} entries; at most {MAX_SLICES} fit a stack",
                    self.values.len()
                ),
            );
        }
        let mut sorted = self.values.clone();
        sorted.sort_unstable();
        if let Some(twice) = sorted
            .windows(2)
            .find_map(|w| (w[0] == w[1]).then_some(w[0]))
        {
            return invalid(
                "sweep.values",
                format!("contains {twice} twice; every focus position must be distinct"),
            );
        }
        if self.settle_frames > MAX_SETTLE_FRAMES {
            return invalid(
                "sweep.settle-frames",
                format!(
                    "is {}; more than {MAX_SETTLE_FRAMES} frames per step is surely a mistake",
                    self.settle_frames
                ),
            );
        }
        Ok(())
    }
}

/// A frame size on the command line: `WIDTHxHEIGHT`, e.g. `640x480`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSize {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
}

impl std::str::FromStr for FrameSize {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        s.split_once('x')
            .and_then(|(w, h)| {
                Some(Self {
                    width: w.parse().ok()?,
                    height: h.parse().ok()?,
                })
            })
            .ok_or_else(|| format!("{s:?} is not WIDTHxHEIGHT, e.g. 640x480"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse_from_the_command_line_form() {
        assert_eq!(
            "320x240".parse::<FrameSize>(),
            Ok(FrameSize {
                width: 320,
                height: 240
            })
        );
        assert!("320*240"
            .parse::<FrameSize>()
            .unwrap_err()
            .contains("WIDTHxHEIGHT"));
    }
}
