//! Sweep scheduling: which focus values a stack visits, in which order, and (in rolling mode)
//! which slice each new frame replaces.

use crate::device::ControlRange;

/// Order in which a sweep visits the focus positions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Direction {
    /// Ascending control values.
    #[default]
    Up,
    /// Descending control values.
    Down,
    /// Alternate: up, then down, then up … (no jump of the lens back to the start).
    PingPong,
}

/// Why a sweep could not be planned.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SweepError {
    /// Zero or too many slices.
    #[error("sweep.slices is {0}; it must be between 1 and {max}", max = crate::sweep::MAX_SLICES)]
    SliceCount(usize),
    /// More distinct positions requested than the control offers.
    #[error("sweep.slices is {requested} but control range {range} has only {available} distinct values; lower sweep.slices or give sweep.values")]
    TooFine {
        /// Requested.
        requested: usize,
        /// Available.
        available: usize,
        /// The range, formatted.
        range: String,
    },
    /// An explicit value outside the control's range or off its step.
    #[error("sweep.values contains {value}, which is not a valid value of control range {range}")]
    BadValue {
        /// The value.
        value: i32,
        /// The range, formatted.
        range: String,
    },
    /// An explicit list with repeated values.
    #[error("sweep.values contains {0} twice; every focus position must be distinct")]
    Duplicate(i32),
}

/// Most slices a stack can carry (the paper used 52).
pub const MAX_SLICES: usize = 64;

/// Largest image side, pixels, anywhere in the project (stacks, depth maps, configuration).
pub const MAX_IMAGE_SIDE: u32 = 8192;

/// Plans the focus positions of one stack, in ascending order.
///
/// With `explicit` empty, `slices` positions evenly spaced over `[min, max]`, each snapped to
/// the control's step; otherwise the explicit list (validated, sorted).
///
/// # Errors
/// [`SweepError`] when the request cannot be met by the control.
pub fn plan_positions(
    range: ControlRange,
    slices: usize,
    explicit: &[i32],
) -> Result<Vec<i32>, SweepError> {
    let step = range.step.max(1);
    let range_text = range.to_string();
    if !explicit.is_empty() {
        if explicit.len() > MAX_SLICES {
            return Err(SweepError::SliceCount(explicit.len()));
        }
        let mut v = explicit.to_vec();
        for &x in &v {
            if x < range.min || x > range.max || (x - range.min) % step != 0 {
                return Err(SweepError::BadValue {
                    value: x,
                    range: range_text,
                });
            }
        }
        v.sort_unstable();
        if let Some(w) = v.windows(2).find(|w| w[0] == w[1]) {
            return Err(SweepError::Duplicate(w[0]));
        }
        return Ok(v);
    }
    if slices == 0 || slices > MAX_SLICES {
        return Err(SweepError::SliceCount(slices));
    }
    let available = usize::try_from((range.max - range.min) / step + 1).unwrap_or(0);
    if slices > available {
        return Err(SweepError::TooFine {
            requested: slices,
            available,
            range: range_text,
        });
    }
    if slices == 1 {
        return Ok(vec![range.min]);
    }
    let steps_total = f64::from((range.max - range.min) / step);
    let mut out: Vec<i32> = Vec::with_capacity(slices);
    for i in 0..slices {
        #[expect(
            clippy::cast_possible_truncation,
            clippy::cast_precision_loss,
            reason = "i < 64 and the step count fits an i32"
        )]
        let k = (steps_total * i as f64 / (slices - 1) as f64).round() as i32;
        let v = range.min + k * step;
        // Rounding can collide when slices is close to `available`: nudge up to stay distinct.
        let v = match out.last() {
            Some(&last) if v <= last => last + step,
            _ => v,
        };
        out.push(v);
    }
    Ok(out)
}

/// Yields the slice index to capture next, forever, following a [`Direction`].
#[derive(Debug, Clone)]
pub struct SweepOrder {
    n: usize,
    direction: Direction,
    /// Sweeps completed.
    sweep: u64,
    /// Position inside the current sweep.
    pos: usize,
}

impl SweepOrder {
    /// An order over `n` (≥ 1) slices.
    #[must_use]
    pub fn new(n: usize, direction: Direction) -> Self {
        Self {
            n: n.max(1),
            direction,
            sweep: 0,
            pos: 0,
        }
    }

    /// Whether the current sweep runs in ascending order.
    #[must_use]
    pub fn ascending(&self) -> bool {
        match self.direction {
            Direction::Up => true,
            Direction::Down => false,
            Direction::PingPong => self.sweep.is_multiple_of(2),
        }
    }

    /// The next slice index and whether it completes a sweep.
    pub fn next_index(&mut self) -> (usize, bool) {
        let idx = if self.ascending() {
            self.pos
        } else {
            self.n - 1 - self.pos
        };
        self.pos += 1;
        let last = self.pos == self.n;
        if last {
            self.pos = 0;
            self.sweep += 1;
        }
        (idx, last)
    }
}

/// Bookkeeping for rolling mode: the latest frame for each focus position and its capture time.
#[derive(Debug, Clone)]
pub struct RollingWindow {
    captured_nanos: Vec<Option<u64>>,
}

impl RollingWindow {
    /// A window over `n` positions, all empty.
    #[must_use]
    pub fn new(n: usize) -> Self {
        Self {
            captured_nanos: vec![None; n],
        }
    }

    /// Records a new frame for slice `index`.
    pub fn update(&mut self, index: usize, timestamp_nanos: u64) {
        if let Some(slot) = self.captured_nanos.get_mut(index) {
            *slot = Some(timestamp_nanos);
        }
    }

    /// Whether every position holds a frame (before that a rolling stack is not published).
    #[must_use]
    pub fn complete(&self) -> bool {
        self.captured_nanos.iter().all(Option::is_some)
    }

    /// The oldest capture time in the window.
    #[must_use]
    pub fn oldest_nanos(&self) -> Option<u64> {
        self.captured_nanos.iter().copied().min().flatten()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const C920: ControlRange = ControlRange {
        min: 0,
        max: 250,
        step: 5,
        default: 0,
    };

    #[test]
    fn evenly_spaced_positions_honour_the_step() {
        let p = plan_positions(C920, 51, &[]).unwrap();
        assert_eq!(p.len(), 51);
        assert_eq!(p[0], 0);
        assert_eq!(p[50], 250);
        assert!(p.iter().all(|v| v % 5 == 0));
        assert!(p.windows(2).all(|w| w[1] > w[0]));
        let p = plan_positions(C920, 10, &[]).unwrap();
        assert_eq!(p, vec![0, 30, 55, 85, 110, 140, 165, 195, 220, 250]);
    }

    #[test]
    fn too_many_slices_for_the_step_is_an_error() {
        let err = plan_positions(C920, 52, &[]).unwrap_err();
        assert!(err.to_string().contains("only 51 distinct values"), "{err}");
        let fine = ControlRange { step: 1, ..C920 };
        assert_eq!(plan_positions(fine, 52, &[]).unwrap().len(), 52);
        assert!(plan_positions(fine, 0, &[]).is_err());
        assert!(plan_positions(fine, 65, &[]).is_err());
    }

    #[test]
    fn explicit_values_are_checked_and_sorted() {
        assert_eq!(
            plan_positions(C920, 0, &[50, 0, 25]).unwrap(),
            vec![0, 25, 50]
        );
        assert!(matches!(
            plan_positions(C920, 0, &[0, 3]),
            Err(SweepError::BadValue { value: 3, .. })
        ));
        assert!(matches!(
            plan_positions(C920, 0, &[0, 300]),
            Err(SweepError::BadValue { value: 300, .. })
        ));
        assert_eq!(
            plan_positions(C920, 0, &[5, 5]),
            Err(SweepError::Duplicate(5))
        );
    }

    #[test]
    fn directions_visit_every_slice_once_per_sweep() {
        let collect = |d| {
            let mut o = SweepOrder::new(3, d);
            (0..6).map(|_| o.next_index()).collect::<Vec<_>>()
        };
        let ends = |v: &[(usize, bool)]| v.iter().map(|x| x.1).collect::<Vec<_>>();
        let up = collect(Direction::Up);
        assert_eq!(
            up.iter().map(|x| x.0).collect::<Vec<_>>(),
            [0, 1, 2, 0, 1, 2]
        );
        assert_eq!(ends(&up), [false, false, true, false, false, true]);
        let down = collect(Direction::Down);
        assert_eq!(
            down.iter().map(|x| x.0).collect::<Vec<_>>(),
            [2, 1, 0, 2, 1, 0]
        );
        let pp = collect(Direction::PingPong);
        assert_eq!(
            pp.iter().map(|x| x.0).collect::<Vec<_>>(),
            [0, 1, 2, 2, 1, 0]
        );
    }

    #[test]
    fn rolling_window_completes_and_tracks_the_oldest() {
        let mut w = RollingWindow::new(3);
        w.update(0, 10);
        w.update(1, 20);
        assert!(!w.complete());
        w.update(2, 30);
        assert!(w.complete());
        assert_eq!(w.oldest_nanos(), Some(10));
        w.update(0, 40);
        assert_eq!(w.oldest_nanos(), Some(20));
    }
}
