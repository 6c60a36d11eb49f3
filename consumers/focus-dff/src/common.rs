//! What the consumer loop and the calibrations share: the stack checks that turn a received
//! stack into the algorithm's input, and the wait for calibration stacks.

use anyhow::{bail, Result};
use focusd_core::optics::LensModel;
use focusd_dff::{FocalStack, SliceAlignment};
use focusd_node::ipc::IpcNode;
use focusd_node::{ConsumerError, Next, ReceivedStack, StackSubscriber};
use focusd_shm_schema::StackView;

/// The focus control of each slice (the value the device reported back), checked: at least
/// three slices sweeping in one direction.
pub fn controls(view: &StackView<'_>) -> Result<Vec<i32>> {
    checked_controls(view.focus_controls())
}

/// `CLOCK_MONOTONIC` ns of the oldest frame a depth rests on whose focus peak lies at
/// `peak_control`: the slice nearest that control and its two neighbours (the three the peak
/// fit reads). `controls` and `slice_nanos` are the stack's, slice by slice; 0 when the control
/// is not a number.
#[must_use]
pub fn evidence_nanos(controls: &[i32], slice_nanos: &[u64], peak_control: f32) -> u64 {
    if !peak_control.is_finite() || controls.is_empty() {
        return 0;
    }
    let nearest = controls
        .iter()
        .enumerate()
        .min_by(|(_, a), (_, b)| {
            let d = |c: i32| (f64::from(c) - f64::from(peak_control)).abs();
            d(**a).total_cmp(&d(**b))
        })
        .map_or(0, |(i, _)| i);
    let (lo, hi) = (
        nearest.saturating_sub(1),
        (nearest + 1).min(controls.len() - 1),
    );
    slice_nanos
        .get(lo..=hi)
        .and_then(|s| s.iter().copied().min())
        .unwrap_or(0)
}

/// [`controls`]' check on any list of focus controls (a stack's or a record's).
pub fn checked_controls(c: Vec<i32>) -> Result<Vec<i32>> {
    if c.len() < 3 {
        bail!(
            "the stack has {} slices; depth from focus needs at least 3 (raise sweep.slices)",
            c.len()
        );
    }
    let up = c[1] > c[0];
    if let Some(i) = c
        .windows(2)
        .position(|p| if up { p[1] <= p[0] } else { p[1] >= p[0] })
    {
        bail!(
            "focus readbacks {:?} do not sweep in one direction (slice {} is {} after {}); depth \
             from focus needs distinct, monotonic focus positions",
            c,
            i + 1,
            c[i + 1],
            c[i]
        );
    }
    Ok(c)
}

/// The algorithm's view of a stack's slices at `controls`.
pub fn focal_stack<'a>(view: &StackView<'a>, controls: &'a [i32]) -> Result<FocalStack<'a>> {
    let h = view.header();
    Ok(FocalStack::with_format(
        view.slices_bytes(),
        h.width,
        h.height,
        h.row_stride_bytes as usize,
        controls,
        view.slice_format(),
    )?)
}

/// The lens model a stack carries, or the sentence that says how to give it one. A model
/// that puts none of the stack's focus controls at a finite distance is refused as well: its
/// depth map would be all invalid.
pub fn lens(view: &StackView<'_>) -> Result<(LensModel, f64)> {
    checked_lens(view.lens(), &view.focus_controls())
}

/// [`lens`]' check on any lens model and focus controls (a stack's or a record's).
pub fn checked_lens(lens: Option<(LensModel, f64)>, controls: &[i32]) -> Result<(LensModel, f64)> {
    let (lens, breathing) = lens.ok_or_else(|| {
        anyhow::anyhow!(
            "the stack carries no lens focus model (FLAG_LENS): calibrate it with `focus-dff \
             calibrate --config FILE --write` (needs a depth sensor) or write [camera.lens] by \
             hand, then restart focusd"
        )
    })?;
    let any_finite = controls.iter().any(|&c| {
        let d = lens.in_focus_distance_m(f64::from(c));
        d.is_finite() && d > 0.0
    });
    if !(lens.lens.focal_length_mm.is_finite() && lens.lens.focal_length_mm > 0.0 && any_finite) {
        bail!(
            "the stack's lens model (focal length {} mm, sensor distance {} – {} mm over \
             controls {} – {}) puts none of its focus controls at a finite distance: \
             recalibrate with `focus-dff calibrate --config FILE --write`",
            lens.lens.focal_length_mm,
            lens.focus.sensor_distance_at_min_mm,
            lens.focus.sensor_distance_at_max_mm,
            lens.focus.control_min,
            lens.focus.control_max
        );
    }
    Ok((lens, breathing))
}

/// The focus controls of `controls` outside the range the lens model was fitted over (their
/// distances are extrapolated), as `(lowest, highest)` of the offenders.
pub fn outside_lens_range(lens: &LensModel, controls: &[i32]) -> Option<(i32, i32)> {
    let (lo, hi) = (
        lens.focus.control_min.min(lens.focus.control_max),
        lens.focus.control_min.max(lens.focus.control_max),
    );
    let out: Vec<i32> = controls
        .iter()
        .copied()
        .filter(|c| !(lo..=hi).contains(c))
        .collect();
    Some((*out.iter().min()?, *out.iter().max()?))
}

/// The focus-breathing alignment a stack's lens asks for, about the principal point (the
/// image centre without intrinsics), from the lens model's `control_min`; `None` without
/// breathing.
pub fn breathing_alignment(
    view: &StackView<'_>,
    lens: &LensModel,
    breathing_per_control: f64,
    controls: &[i32],
) -> Option<SliceAlignment> {
    let h = view.header();
    let principal = view
        .intrinsics()
        .map_or((f64::from(h.width) / 2.0, f64::from(h.height) / 2.0), |k| {
            (k.cx, k.cy)
        });
    alignment_about(principal, lens, breathing_per_control, controls)
}

/// [`breathing_alignment`] about a given principal point (a stack's or a record's).
pub fn alignment_about(
    (cx, cy): (f64, f64),
    lens: &LensModel,
    breathing_per_control: f64,
    controls: &[i32],
) -> Option<SliceAlignment> {
    if breathing_per_control == 0.0 {
        return None;
    }
    #[expect(clippy::cast_possible_truncation, reason = "pixel coordinates")]
    Some(SliceAlignment::for_breathing(
        [cx as f32, cy as f32],
        breathing_per_control,
        lens.focus.control_min,
        controls,
    ))
}

/// The next stack for a calibration command, waiting at most until `deadline`. `Ok(None)`:
/// nothing yet, call again. After the deadline the error is `too_late()`'s sentence (what did
/// not arrive and what to check); SIGTERM/SIGINT end the wait with "interrupted".
pub fn next_calibration_stack(
    sub: &mut StackSubscriber,
    node: &IpcNode,
    deadline: std::time::Instant,
    too_late: impl FnOnce() -> String,
) -> Result<Option<ReceivedStack>> {
    if std::time::Instant::now() > deadline {
        bail!("{}", too_late());
    }
    match sub.next(node, std::time::Duration::from_millis(500)) {
        Ok(Next::Stack(s)) => Ok(Some(s)),
        Ok(Next::Idle) => Ok(None),
        Err(ConsumerError::Terminated) => bail!("interrupted before the fit"),
        Err(e) => Err(e.into()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_depth_rests_on_the_peak_slice_and_its_neighbours() {
        let controls = [0, 50, 100, 150, 200];
        // A rolling stack: slice 2 is the newest, slice 3 the oldest.
        let nanos = [400, 500, 900, 100, 300];
        assert_eq!(evidence_nanos(&controls, &nanos, 60.0), 400, "slices 0–2");
        assert_eq!(evidence_nanos(&controls, &nanos, 105.0), 100, "slices 1–3");
        assert_eq!(
            evidence_nanos(&controls, &nanos, 0.0),
            400,
            "slices 0–1 at the end"
        );
        assert_eq!(
            evidence_nanos(&controls, &nanos, 199.0),
            100,
            "slices 3–4 at the end"
        );
        assert_eq!(evidence_nanos(&controls, &nanos, f32::NAN), 0);
        // A descending sweep reads the same way.
        let down = [200, 150, 100, 50, 0];
        assert_eq!(evidence_nanos(&down, &nanos, 140.0), 400, "slices 0–2");
    }
}
