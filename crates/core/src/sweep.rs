//! Sweep scheduling: which focus values a stack visits, in which order, and (in rolling mode)
//! which slice each new frame replaces.

use crate::device::ControlRange;
use crate::optics::LensModel;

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
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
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
    /// A depth range the planner cannot use.
    #[error("sweep.near-m = {near_m} and sweep.far-m = {far_m} are not a depth range; use 0 < near-m < far-m (far-m may be inf) and a circle of confusion > 0")]
    DepthRange {
        /// Near end.
        near_m: f64,
        /// Far end.
        far_m: f64,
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

/// What the depth-of-field planner is asked for (`sweep.near-m`, `sweep.far-m`,
/// `sweep.circle-of-confusion-px`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRange {
    /// Nearest depth the sweep must cover, metres (finite, > 0).
    pub near_m: f64,
    /// Farthest depth the sweep must cover, metres (> `near_m`; may be infinite).
    pub far_m: f64,
    /// Blur diameter, pixels, at which two neighbouring slices' depths of field meet.
    pub circle_of_confusion_px: f64,
}

/// A planned sweep: the controls and what each one focuses at.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepPlan {
    /// Focus controls, ascending and distinct, each on the control's step.
    pub controls: Vec<i32>,
    /// In-focus distance of each control, metres (infinite at or beyond infinity), when the
    /// lens model is known.
    pub in_focus_m: Option<Vec<f64>>,
    /// Slices the depth range needs for neighbouring depths of field to meet (the
    /// depth-of-field plan only).
    pub slices_needed: Option<usize>,
    /// What the plan could not do as asked, in sentences (e.g. too few slices for the range).
    pub warnings: Vec<String>,
}

/// Plans `slices` focus positions over `range` so that they are even in inverse distance
/// between `depth.far_m` and `depth.near_m` (the thin lens's blur is linear in inverse
/// distance, so even spacing there gives every slice the same depth of field to cover), plus
/// one guard slice beyond each end (so both ends peak inside the sweep), each snapped to the
/// control's step, distinct, ascending. Where that would put more than
/// [`SLICES_PER_DEPTH_OF_FIELD`] slices in one depth of field (a webcam's deep one), the
/// spacing stays at that and the sweep reaches nearer instead.
///
/// When the depth range holds fewer distinct control values than `slices`, the plan takes the
/// nearest values outside it (with a warning); when `slices` is fewer than the range needs at
/// the circle of confusion, it warns and still spreads the slices over the whole range.
///
/// # Errors
/// [`SweepError::SliceCount`] for 0 or more than [`MAX_SLICES`] slices,
/// [`SweepError::TooFine`] when the whole control has fewer values than `slices`,
/// [`SweepError::DepthRange`] for a range that is not `0 < near < far`.
pub fn plan_depth_of_field(
    lens: &LensModel,
    range: ControlRange,
    slices: usize,
    depth: &DepthRange,
) -> Result<SweepPlan, SweepError> {
    if slices == 0 || slices > MAX_SLICES {
        return Err(SweepError::SliceCount(slices));
    }
    if !(depth.near_m.is_finite()
        && depth.near_m > 0.0
        && depth.far_m > depth.near_m
        && depth.circle_of_confusion_px.is_finite()
        && depth.circle_of_confusion_px > 0.0)
    {
        return Err(SweepError::DepthRange {
            near_m: depth.near_m,
            far_m: depth.far_m,
        });
    }
    let grid = Grid::new(lens, range);
    if slices > grid.len {
        return Err(SweepError::TooFine {
            requested: slices,
            available: grid.len,
            range: range.to_string(),
        });
    }
    let mut warnings = Vec::new();
    let reach = grid.reach();
    let (u_far, u_near) = clip_to_lens(reach, depth, &mut warnings);
    let covered = DepthRange {
        near_m: 1.0 / u_near,
        far_m: if u_far > 0.0 {
            1.0 / u_far
        } else {
            f64::INFINITY
        },
        ..*depth
    };
    let (a, b) = guarded_span(lens, reach, slices, &covered, &mut warnings);
    let (k_a, k_b) = (grid.index_of(a), grid.index_of(b));
    if u_near < reach.0 || u_far > reach.1 || (k_a - k_b).abs() < f64::EPSILON {
        warnings.push(format!(
            "the control range {range} cannot focus anywhere in {:.2}–{} m; every slice \
             focuses at {}",
            depth.near_m,
            show_m(depth.far_m),
            grid.describe(k_a)
        ));
    }
    // Targets even in inverse distance, as fractional grid indices (in either control order).
    #[expect(clippy::cast_precision_loss, reason = "slices ≤ 64")]
    let mut targets: Vec<f64> = (0..slices)
        .map(|i| {
            let t = if slices == 1 {
                0.5
            } else {
                i as f64 / (slices - 1) as f64
            };
            grid.index_of(a + t * (b - a))
        })
        .collect();
    targets.sort_by(f64::total_cmp);
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "indices in [0, grid.len)"
    )]
    let (mut lo, mut hi) = (k_a.min(k_b).round() as usize, k_a.max(k_b).round() as usize);
    let inside = hi - lo + 1;
    if inside < slices {
        (lo, hi) = widen(lo, hi, slices, grid.len);
        warnings.push(format!(
            "{:.2}–{} m holds only {inside} distinct focus values of control {range}; {} of \
             the {slices} slices lie outside it (the sweep now focuses from {} to {}): lower \
             sweep.slices or widen the range",
            depth.near_m,
            show_m(depth.far_m),
            slices - inside,
            grid.describe(index_f64(lo)),
            grid.describe(index_f64(hi)),
        ));
    }
    let controls: Vec<i32> = distinct_indices(&targets, lo, hi)
        .into_iter()
        .map(|k| grid.control(k))
        .collect();
    let needed = slices_needed(lens, &covered);
    if slices < needed {
        warnings.push(format!(
            "{slices} slices leave gaps in {:.2}–{} m: at a circle of confusion of {} px the \
             range needs {needed} slices for neighbouring depths of field to meet (raise \
             sweep.slices, narrow the range or raise sweep.circle-of-confusion-px)",
            covered.near_m,
            show_m(covered.far_m),
            depth.circle_of_confusion_px
        ));
    }
    Ok(SweepPlan {
        in_focus_m: Some(in_focus_distances_m(lens, &controls)),
        controls,
        slices_needed: Some(needed),
        warnings,
    })
}

/// The control's values as grid indices `k` (`control = min + k · step`).
struct Grid<'a> {
    lens: &'a LensModel,
    range: ControlRange,
    step: i32,
    len: usize,
}

impl<'a> Grid<'a> {
    fn new(lens: &'a LensModel, range: ControlRange) -> Self {
        let step = range.step.max(1);
        Self {
            lens,
            range,
            step,
            len: usize::try_from((range.max - range.min) / step + 1).unwrap_or(0),
        }
    }

    /// The fractional grid index that focuses at inverse distance `u`, clamped to the grid.
    fn index_of(&self, u: f64) -> f64 {
        let control = self.lens.control_for_inverse_distance(u);
        ((control - f64::from(self.range.min)) / f64::from(self.step))
            .clamp(0.0, index_f64(self.len.saturating_sub(1)))
    }

    fn control(&self, k: usize) -> i32 {
        self.range.min + i32::try_from(k).unwrap_or(i32::MAX) * self.step
    }

    /// Where grid index `k` focuses, for messages.
    fn describe(&self, k: f64) -> String {
        let u = self
            .lens
            .in_focus_inverse_m(f64::from(self.range.min) + k * f64::from(self.step));
        if u <= 0.0 {
            "infinity".to_owned()
        } else {
            format!("{:.2} m", 1.0 / u)
        }
    }

    /// What the lens can focus at over the control's range: (farthest, nearest) inverse
    /// distance, 1/m (the farthest no less than 0, infinity).
    fn reach(&self) -> (f64, f64) {
        let (a, b) = (
            self.lens.in_focus_inverse_m(f64::from(self.range.min)),
            self.lens.in_focus_inverse_m(f64::from(self.range.max)),
        );
        (a.min(b).max(0.0), a.max(b))
    }
}

/// The depth range in inverse distance (far, near), clipped to what the lens can focus at,
/// with a warning for each end it moved.
fn clip_to_lens(
    (lens_far, lens_near): (f64, f64),
    depth: &DepthRange,
    warnings: &mut Vec<String>,
) -> (f64, f64) {
    let (mut u_far, mut u_near) = (1.0 / depth.far_m, 1.0 / depth.near_m);
    if u_near > lens_near && lens_near > u_far {
        warnings.push(format!(
            "the lens focuses no nearer than {:.2} m, so the sweep covers {:.2}–{} m rather \
             than from sweep.near-m = {}",
            1.0 / lens_near,
            1.0 / lens_near,
            show_m(depth.far_m),
            depth.near_m
        ));
        u_near = lens_near;
    }
    if u_far < lens_far && lens_far < u_near {
        warnings.push(format!(
            "the lens focuses no farther than {:.2} m, so the sweep's farthest slice focuses \
             there rather than at sweep.far-m = {}",
            1.0 / lens_far,
            show_m(depth.far_m)
        ));
        u_far = lens_far;
    }
    (u_far, u_near)
}

/// The inverse-distance span (a, b) the slices spread evenly over: the range plus one guard
/// slice beyond each end, so that depths at both ends peak inside the sweep (a peak on an end
/// slice says only "beyond it"). A sweep denser than [`SLICES_PER_DEPTH_OF_FIELD`] per depth
/// of field learns little from its extra slices: it reaches nearer instead (with a warning).
fn guarded_span(
    lens: &LensModel,
    (lens_far, lens_near): (f64, f64),
    slices: usize,
    covered: &DepthRange,
    warnings: &mut Vec<String>,
) -> (f64, f64) {
    let (u_far, u_near) = (1.0 / covered.far_m, 1.0 / covered.near_m);
    if slices < 4 {
        return (u_far, u_near);
    }
    let dof = 2.0 * narrowest_half_width(lens, covered);
    #[expect(clippy::cast_precision_loss, reason = "slices ≤ 64")]
    let spacing = ((u_near - u_far) / (slices - 3) as f64).max(dof / SLICES_PER_DEPTH_OF_FIELD);
    let a = (u_far - spacing).max(lens_far);
    #[expect(clippy::cast_precision_loss, reason = "slices ≤ 64")]
    let b = (a + spacing * (slices - 1) as f64)
        .min(lens_near)
        .max(u_near.min(lens_near));
    if b > u_near + 1.5 * spacing {
        warnings.push(format!(
            "{:.2}–{} m needs fewer slices than {slices} ({} at {} px): the sweep extends \
             nearer, to {:.2} m, rather than sample a deep depth of field more than \
             {SLICES_PER_DEPTH_OF_FIELD} times",
            covered.near_m,
            show_m(covered.far_m),
            slices_needed(lens, covered),
            covered.circle_of_confusion_px,
            1.0 / b
        ));
    }
    (a, b)
}

/// `[lo, hi]` widened alternately on both sides, inside `[0, len)`, until it holds `slices`.
fn widen(mut lo: usize, mut hi: usize, slices: usize, len: usize) -> (usize, usize) {
    while hi - lo + 1 < slices {
        if lo > 0 && (hi + 1 >= len || (hi - lo).is_multiple_of(2)) {
            lo -= 1;
        } else {
            hi += 1;
        }
    }
    (lo, hi)
}

/// The grid index nearest each (sorted) target, forced strictly increasing inside
/// `[lo, hi]` (which holds at least as many indices as there are targets).
fn distinct_indices(targets: &[f64], lo: usize, hi: usize) -> Vec<usize> {
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "targets are clamped grid indices"
    )]
    let mut ks: Vec<usize> = targets
        .iter()
        .map(|&t| (t.round() as usize).clamp(lo, hi))
        .collect();
    let n = ks.len();
    for i in 0..n {
        let floor = if i == 0 { lo } else { ks[i - 1] + 1 };
        ks[i] = ks[i].max(floor);
    }
    for i in (0..n).rev() {
        let ceiling = if i + 1 == n { hi } else { ks[i + 1] - 1 };
        ks[i] = ks[i].min(ceiling);
    }
    ks
}

/// Where each control focuses, metres (infinite at or beyond infinity).
#[must_use]
pub fn in_focus_distances_m(lens: &LensModel, controls: &[i32]) -> Vec<f64> {
    controls
        .iter()
        .map(|&c| {
            let u = lens.in_focus_inverse_m(f64::from(c));
            if u <= 0.0 {
                f64::INFINITY
            } else {
                1.0 / u
            }
        })
        .collect()
}

/// How many slices `[near, far]` needs for neighbouring depths of field to meet at the
/// circle of confusion, with the first slice at `far` and the last at `near`: the span in
/// inverse distance over the narrowest depth of field in it (the one focused nearest, where
/// the sensor sits farthest from the lens), plus one.
#[must_use]
pub fn slices_needed(lens: &LensModel, depth: &DepthRange) -> usize {
    let (u_far, u_near) = (1.0 / depth.far_m, 1.0 / depth.near_m);
    let half = narrowest_half_width(lens, depth);
    let gaps = ((u_near - u_far) / (2.0 * half)).ceil();
    if gaps.is_finite() && gaps >= 0.0 {
        #[expect(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            reason = "a finite, non-negative slice count"
        )]
        let n = gaps as usize;
        n + 1
    } else {
        usize::MAX
    }
}

#[expect(clippy::cast_precision_loss, reason = "grid indices are small")]
fn index_f64(k: usize) -> f64 {
    k as f64
}

/// The narrowest depth-of-field half-width (1/m) at either end of a range.
fn narrowest_half_width(lens: &LensModel, depth: &DepthRange) -> f64 {
    [1.0 / depth.far_m, 1.0 / depth.near_m]
        .iter()
        .map(|&u| {
            lens.depth_of_field_half_width_inverse_m(
                lens.control_for_inverse_distance(u),
                depth.circle_of_confusion_px,
            )
        })
        .fold(f64::INFINITY, f64::min)
}

/// Most slices the depth-of-field plan puts in one depth of field before it extends the
/// sweep's range instead.
pub const SLICES_PER_DEPTH_OF_FIELD: f64 = 4.0;

fn show_m(m: f64) -> String {
    if m.is_finite() {
        format!("{m:.2}")
    } else {
        "infinity".to_owned()
    }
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

    fn depth(near_m: f64, far_m: f64) -> DepthRange {
        DepthRange {
            near_m,
            far_m,
            circle_of_confusion_px: 1.0,
        }
    }

    fn check_plan(plan: &SweepPlan, range: ControlRange, n: usize) {
        assert_eq!(plan.controls.len(), n);
        assert!(plan.controls.windows(2).all(|w| w[1] > w[0]), "{plan:?}");
        assert!(plan
            .controls
            .iter()
            .all(|&c| c >= range.min && c <= range.max && (c - range.min) % range.step == 0));
    }

    #[test]
    fn the_depth_of_field_plan_is_even_in_inverse_distance_over_the_range() {
        let lens = LensModel::dslr();
        let plan = plan_depth_of_field(&lens, C920, 16, &depth(0.5, 4.0)).unwrap();
        check_plan(&plan, C920, 16);
        let u: Vec<f64> = plan
            .controls
            .iter()
            .map(|&c| lens.in_focus_inverse_m(f64::from(c)))
            .collect();
        // A guard slice beyond each end; the second and the second-last within one control
        // step (≈ 0.05 1/m here) of the range's ends.
        assert!(u[0] < 0.25 && u[15] > 2.0, "{u:?}");
        assert!(
            (u[1] - 0.25).abs() < 0.06 && (u[14] - 2.0).abs() < 0.06,
            "{u:?}"
        );
        // Spacing even up to the step's snapping.
        let gaps: Vec<f64> = u.windows(2).map(|w| w[1] - w[0]).collect();
        let mean = gaps.iter().sum::<f64>() / 15.0;
        assert!(gaps.iter().all(|g| (g - mean).abs() < 0.06), "{gaps:?}");
        // 16 slices 0.117 1/m apart cannot meet at 1 px (a depth of field of ≈ 0.05 1/m):
        // the plan says how many it would take, and warns.
        let needed = plan.slices_needed.unwrap();
        assert!((30..=45).contains(&needed), "{needed}");
        assert!(plan
            .warnings
            .iter()
            .any(|w| w.contains(&format!("needs {needed} slices"))));
        let enough = plan_depth_of_field(&lens, C920, needed.min(40), &depth(0.5, 4.0)).unwrap();
        check_plan(&enough, C920, needed.min(40));
        assert!(!enough.warnings.iter().any(|w| w.contains("leave gaps")) || needed > 40);
    }

    #[test]
    fn the_even_in_control_plan_wastes_the_webcams_slices_and_the_planner_does_not() {
        let lens = LensModel::c920();
        let even = plan_positions(C920, 16, &[]).unwrap();
        let near_30cm = |c: &i32| lens.in_focus_distance_m(f64::from(*c)) < 0.3;
        // The finding: 12 of 16 even-in-control slices focus nearer than 0.3 m.
        assert_eq!(even.iter().filter(|c| near_30cm(c)).count(), 12);
        let plan = plan_depth_of_field(&lens, C920, 8, &depth(0.3, 5.0)).unwrap();
        check_plan(&plan, C920, 8);
        // The C920's depth of field is ≈ 1.75 1/m wide at 1 px: three slices span 0.3–5 m.
        assert_eq!(plan.slices_needed, Some(3));
        // Eight would put six in one depth of field: the spacing stays at a quarter of one
        // and the sweep reaches nearer, with a warning, rather than crowd 0.3–5 m.
        assert!(
            plan.warnings.iter().any(|w| w.contains("extends nearer")),
            "{plan:?}"
        );
        let u: Vec<f64> = plan
            .controls
            .iter()
            .map(|&c| lens.in_focus_inverse_m(f64::from(c)))
            .collect();
        assert!(u.windows(2).all(|w| w[1] - w[0] > 0.35), "{u:?}");
        assert!(u[7] < 1.0 / 0.2, "{u:?}");
        // More slices than the range holds control values (0.5–4 m on the dslr lens holds
        // about 35 of its 51): the plan widens to the nearest outside values, says so, and
        // stays distinct.
        let wide = plan_depth_of_field(&LensModel::dslr(), C920, 44, &depth(0.5, 4.0)).unwrap();
        check_plan(&wide, C920, 44);
        assert!(
            wide.warnings
                .iter()
                .any(|w| w.contains("distinct focus values")),
            "{:?}",
            wide.warnings
        );
    }

    #[test]
    fn impossible_depth_of_field_requests_are_errors() {
        let lens = LensModel::dslr();
        assert!(matches!(
            plan_depth_of_field(&lens, C920, 52, &depth(0.5, 4.0)),
            Err(SweepError::TooFine { available: 51, .. })
        ));
        assert!(matches!(
            plan_depth_of_field(&lens, C920, 0, &depth(0.5, 4.0)),
            Err(SweepError::SliceCount(0))
        ));
        for (near, far) in [(0.0, 4.0), (2.0, 1.0), (f64::INFINITY, f64::INFINITY)] {
            assert!(matches!(
                plan_depth_of_field(&lens, C920, 8, &depth(near, far)),
                Err(SweepError::DepthRange { .. })
            ));
        }
        // A range the lens cannot focus in at all: still a plan, with the reason.
        let plan = plan_depth_of_field(&lens, C920, 4, &depth(20.0, 50.0)).unwrap();
        check_plan(&plan, C920, 4);
        assert!(
            plan.warnings.iter().any(|w| w.contains("cannot focus")),
            "{plan:?}"
        );
        // Infinity is a valid far end.
        let c920 = LensModel::c920();
        let plan = plan_depth_of_field(&c920, C920, 4, &depth(0.3, f64::INFINITY)).unwrap();
        assert_eq!(plan.controls[0], 0);
        assert!(plan.in_focus_m.unwrap()[0].is_infinite());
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
