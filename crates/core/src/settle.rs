//! Estimating how many frames a lens needs to settle after a focus change, from the
//! frame-to-frame change converging (`focusd calibrate-settle`).

/// For one focus step: `diffs[i]` is the mean absolute change between frame `i` and frame
/// `i + 1` after the change (frame 0 = the first frame exposed after it). Returns the index of
/// the first frame after which every change is at the noise level — the number of frames to
/// discard. The noise level is taken from the last `tail` changes, which must lie well after
/// the lens has settled.
#[must_use]
pub fn settle_frames_for_step(diffs: &[f64], tail: usize) -> usize {
    if diffs.len() <= tail || tail == 0 {
        return 0;
    }
    let mut t: Vec<f64> = diffs[diffs.len() - tail..].to_vec();
    t.sort_unstable_by(f64::total_cmp);
    let noise = t[t.len() / 2];
    // Means over thousands of pixels fluctuate by a few per cent, so 10 % above the settled
    // level is a change the lens made, not noise.
    let threshold = noise * 1.1 + 0.02;
    // The last change above the threshold ends the settling: frame i + 1 is the first clean one.
    diffs
        .iter()
        .rposition(|&d| d > threshold)
        .map_or(0, |i| i + 1)
}

/// The settle count for a whole sweep: the largest per-step count, so every step is clean.
#[must_use]
pub fn settle_frames(per_step: &[usize]) -> usize {
    per_step.iter().copied().max().unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_lens_moving_for_two_frames_needs_two_discarded() {
        // Frames 0 and 1 are blends, frame 2 is settled: changes 0→1 and 1→2 are large.
        let diffs = [6.0, 5.5, 1.0, 1.1, 0.9, 1.0, 1.05];
        assert_eq!(settle_frames_for_step(&diffs, 3), 2);
    }

    #[test]
    fn a_settled_lens_needs_none() {
        let diffs = [1.0, 0.9, 1.1, 1.0, 0.95, 1.0];
        assert_eq!(settle_frames_for_step(&diffs, 3), 0);
        assert_eq!(settle_frames(&[0, 2, 1]), 2);
        assert_eq!(settle_frames(&[]), 0);
    }

    #[test]
    fn too_few_frames_say_nothing() {
        assert_eq!(settle_frames_for_step(&[5.0, 1.0], 3), 0);
    }
}
