//! The rules of capturing one slice, free of I/O: which frames after a focus change are
//! discarded (stale, settling, corrupt), and when transient errors mean the camera is gone.
//!
//! The sweep loop feeds every frame's [`FrameMeta`] (and every failed frame) to a
//! [`SliceCapture`] and does what the returned [`Step`] says, so the rules are unit-tested here
//! without a device and hold the same for every backend.

use crate::device::FrameMeta;

/// Transient frame errors in a row after which the camera counts as lost (reopened).
pub const MAX_CONSECUTIVE_ERRORS: u32 = 50;

/// Why a frame was not kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Discard {
    /// Exposed (at least partly) before the focus change took effect; the backend did not
    /// write it.
    Stale,
    /// Exposed after the change while the lens was still settling (`sweep.settle-frames`).
    Settling,
    /// Flagged corrupt or undecodable.
    Corrupt,
}

/// What the sweep loop does next.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Keep this frame: it is the slice.
    Keep,
    /// Drop this frame and read the next one.
    Discard(Discard),
    /// The frame failed transiently: read the next one.
    Retry,
    /// Too many failures in a row: treat the camera as unplugged and reopen it.
    Reconnect,
}

/// The state of capturing one slice after its focus change.
#[derive(Debug, Clone)]
pub struct SliceCapture {
    settle_left: u32,
    discarded: u32,
    consecutive_errors: u32,
}

impl SliceCapture {
    /// Starts a slice whose focus change has just returned; `settle_frames` frames exposed after
    /// it are discarded on top of stale ones.
    #[must_use]
    pub const fn new(settle_frames: u32) -> Self {
        Self {
            settle_left: settle_frames,
            discarded: 0,
            consecutive_errors: 0,
        }
    }

    /// Decides about one delivered frame.
    pub fn on_frame(&mut self, meta: &FrameMeta) -> Step {
        self.consecutive_errors = 0;
        let reason = if meta.corrupt {
            Discard::Corrupt
        } else if meta.stale {
            Discard::Stale
        } else if self.settle_left > 0 {
            self.settle_left -= 1;
            Discard::Settling
        } else {
            return Step::Keep;
        };
        self.discarded += 1;
        Step::Discard(reason)
    }

    /// Decides about a frame that failed with a transient error.
    pub fn on_error(&mut self) -> Step {
        self.consecutive_errors += 1;
        if self.consecutive_errors >= MAX_CONSECUTIVE_ERRORS {
            Step::Reconnect
        } else {
            Step::Retry
        }
    }

    /// Frames discarded so far for this slice (stale, settling and corrupt).
    #[must_use]
    pub const fn discarded(&self) -> u32 {
        self.discarded
    }

    /// Transient errors in a row so far.
    #[must_use]
    pub const fn consecutive_errors(&self) -> u32 {
        self.consecutive_errors
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(stale: bool, corrupt: bool) -> FrameMeta {
        FrameMeta {
            corrupt,
            stale,
            ..FrameMeta::default()
        }
    }

    #[test]
    fn with_no_settle_frames_the_first_fresh_frame_is_kept() {
        let mut c = SliceCapture::new(0);
        assert_eq!(
            c.on_frame(&frame(true, false)),
            Step::Discard(Discard::Stale)
        );
        assert_eq!(c.on_frame(&frame(false, false)), Step::Keep);
        assert_eq!(c.discarded(), 1);
    }

    #[test]
    fn settle_frames_count_only_frames_exposed_after_the_change() {
        let mut c = SliceCapture::new(2);
        let steps: Vec<Step> = [true, true, false, true, false, false]
            .iter()
            .map(|&stale| c.on_frame(&frame(stale, false)))
            .collect();
        // Stale frames (even one after a fresh one: a late buffer) never use up settle frames.
        assert_eq!(
            steps,
            [
                Step::Discard(Discard::Stale),
                Step::Discard(Discard::Stale),
                Step::Discard(Discard::Settling),
                Step::Discard(Discard::Stale),
                Step::Discard(Discard::Settling),
                Step::Keep,
            ]
        );
        assert_eq!(c.discarded(), 5);
    }

    #[test]
    fn a_corrupt_frame_is_retaken_and_uses_no_settle_frame() {
        let mut c = SliceCapture::new(1);
        assert_eq!(
            c.on_frame(&frame(false, true)),
            Step::Discard(Discard::Corrupt)
        );
        assert_eq!(
            c.on_frame(&frame(true, true)),
            Step::Discard(Discard::Corrupt)
        );
        assert_eq!(
            c.on_frame(&frame(false, false)),
            Step::Discard(Discard::Settling)
        );
        assert_eq!(c.on_frame(&frame(false, false)), Step::Keep);
    }

    #[test]
    fn fifty_errors_in_a_row_mean_the_camera_is_gone_but_a_frame_resets_the_count() {
        let mut c = SliceCapture::new(0);
        for _ in 0..MAX_CONSECUTIVE_ERRORS - 1 {
            assert_eq!(c.on_error(), Step::Retry);
        }
        assert_eq!(
            c.on_frame(&frame(true, false)),
            Step::Discard(Discard::Stale)
        );
        assert_eq!(c.consecutive_errors(), 0);
        for _ in 0..MAX_CONSECUTIVE_ERRORS - 1 {
            assert_eq!(c.on_error(), Step::Retry);
        }
        assert_eq!(c.on_error(), Step::Reconnect);
    }
}
