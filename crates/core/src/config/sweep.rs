//! `[sweep]`: which focus positions a stack visits and how stacks are formed.

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError};
use crate::device::ControlRange;
use crate::optics::LensModel;
use crate::sweep::{
    in_focus_distances_m, plan_depth_of_field, plan_positions, DepthRange, Direction, SweepError,
    SweepPlan, MAX_SLICES,
};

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

/// How the focus positions are chosen (`sweep.plan`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum SweepPlanKind {
    /// Even in inverse distance over `near-m`–`far-m` (neighbouring depths of field meet),
    /// from the camera's lens model; even in control where no lens model is known.
    DepthOfField,
    /// Even in control value over the whole control range (the default until the
    /// depth-of-field plan beats it; see README, "Depth from focus").
    #[default]
    EvenControl,
}

/// `[sweep]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct SweepConfig {
    /// Number of focus positions.
    pub slices: usize,
    /// `even-control` (default) or `depth-of-field`.
    pub plan: SweepPlanKind,
    /// Nearest depth the depth-of-field plan covers, metres.
    pub near_m: f64,
    /// Farthest depth it covers, metres (`inf` for infinity); farther pixels are reported as
    /// "farther than" a bound, never as a number.
    pub far_m: f64,
    /// Blur diameter (pixels) at which neighbouring slices' depths of field meet; the
    /// planner says how many slices the range needs at it.
    pub circle_of_confusion_px: f64,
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
            plan: SweepPlanKind::EvenControl,
            near_m: 0.3,
            far_m: 5.0,
            circle_of_confusion_px: 1.0,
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
        if !(self.near_m.is_finite() && self.near_m > 0.0) {
            return invalid(
                "sweep.near-m",
                format!("is {}; use a distance in metres > 0, e.g. 0.3", self.near_m),
            );
        }
        if self.far_m.is_nan() || self.far_m <= self.near_m {
            return invalid(
                "sweep.far-m",
                format!(
                    "is {}; use a distance beyond sweep.near-m ({}), or inf",
                    self.far_m, self.near_m
                ),
            );
        }
        if !(self.circle_of_confusion_px.is_finite()
            && (0.05..=100.0).contains(&self.circle_of_confusion_px))
        {
            return invalid(
                "sweep.circle-of-confusion-px",
                format!(
                    "is {}; use a blur diameter of 0.05–100 pixels (1 is a good start)",
                    self.circle_of_confusion_px
                ),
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

impl SweepConfig {
    /// The depth range of the depth-of-field plan.
    #[must_use]
    pub fn depth_range(&self) -> DepthRange {
        DepthRange {
            near_m: self.near_m,
            far_m: self.far_m,
            circle_of_confusion_px: self.circle_of_confusion_px,
        }
    }

    /// Plans the sweep on a control range: `values` when given, else `plan` — the
    /// depth-of-field plan needs the camera's lens model and falls back to even-in-control
    /// (with a warning in the plan) without one. The daemon, `validate` and `focus-sim render`
    /// all plan through here, so a rendered stack holds what the daemon would publish.
    ///
    /// # Errors
    /// [`SweepError`] when the control cannot meet the request.
    pub fn plan(
        &self,
        range: ControlRange,
        lens: Option<&LensModel>,
    ) -> Result<SweepPlan, SweepError> {
        let in_focus = |controls: &[i32]| lens.map(|l| in_focus_distances_m(l, controls));
        let even = |warnings: Vec<String>| {
            plan_positions(range, self.slices, &self.values).map(|controls| SweepPlan {
                in_focus_m: in_focus(&controls),
                controls,
                slices_needed: None,
                warnings,
            })
        };
        if !self.values.is_empty() {
            return even(Vec::new());
        }
        match (self.plan, lens) {
            (SweepPlanKind::EvenControl, _) => even(Vec::new()),
            (SweepPlanKind::DepthOfField, Some(lens)) => {
                plan_depth_of_field(lens, range, self.slices, &self.depth_range())
            }
            (SweepPlanKind::DepthOfField, None) => even(vec![
                "no lens model is known for this camera, so the sweep is even in control value \
                 rather than by depth of field; calibrate one with `focus-dff calibrate --write`"
                    .to_owned(),
            ]),
        }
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
    fn the_plan_follows_the_config_and_falls_back_without_a_lens() {
        let range = ControlRange {
            min: 0,
            max: 250,
            step: 5,
            default: 0,
        };
        let lens = LensModel::dslr();
        let cfg = SweepConfig {
            slices: 8,
            plan: SweepPlanKind::DepthOfField,
            ..SweepConfig::default()
        };
        let by_dof = cfg.plan(range, Some(&lens)).unwrap();
        assert!(by_dof.slices_needed.is_some());
        assert_ne!(by_dof.controls, plan_positions(range, 8, &[]).unwrap());
        let no_lens = cfg.plan(range, None).unwrap();
        assert_eq!(no_lens.controls, plan_positions(range, 8, &[]).unwrap());
        assert!(no_lens.warnings[0].contains("no lens model"));
        let even = SweepConfig {
            plan: SweepPlanKind::EvenControl,
            ..cfg.clone()
        };
        let p = even.plan(range, Some(&lens)).unwrap();
        assert_eq!(p.controls, plan_positions(range, 8, &[]).unwrap());
        assert!(p.warnings.is_empty() && p.in_focus_m.is_some());
        let explicit = SweepConfig {
            values: vec![10, 0, 5],
            ..cfg
        };
        assert_eq!(
            explicit.plan(range, Some(&lens)).unwrap().controls,
            [0, 5, 10]
        );
    }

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
