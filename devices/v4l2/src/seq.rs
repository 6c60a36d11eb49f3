//! Frame-sequence gap accounting: the driver's 32-bit `sequence` counts every frame it
//! produced, so a gap between two dequeued buffers is the number of frames dropped between
//! them (by the device, or because no buffer was queued).

/// `V4L2_BUF_FLAG_TSTAMP_SRC_MASK`.
pub const TSTAMP_SRC_MASK: u32 = 0x0007_0000;
/// `V4L2_BUF_FLAG_TSTAMP_SRC_SOE`: the timestamp is the start of exposure.
pub const TSTAMP_SRC_SOE: u32 = 0x0001_0000;

/// What a driver's buffer timestamp marks, decided once per open
/// ([`StampRule::for_driver`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StampRule {
    /// As the buffer flags say: a start-of-exposure stamp as it is, an end-of-frame stamp
    /// (the V4L2 default) moved back by one frame interval.
    Flags,
    /// `uvcvideo` without hardware timestamps: the driver flags its stamps start of
    /// exposure, but the stamp is the host's clock when the frame's first packet arrived,
    /// and a camera sends a frame only once its exposure has ended. Moved back by the
    /// exposure time (at most one frame interval; the whole interval when the exposure is
    /// unknown).
    FirstPacket {
        /// The locked exposure time, 0 when unknown.
        exposure_nanos: u64,
    },
}

impl StampRule {
    /// The rule for `driver` (`VIDIOC_QUERYCAP`'s name) at exposure `exposure_micros`
    /// (0: unknown); `hw_timestamps` is `uvcvideo`'s `hwtimestamps` module parameter, under
    /// which it converts the camera's own start-of-exposure clock and the flags hold.
    #[must_use]
    pub fn for_driver(driver: &str, exposure_micros: u32, hw_timestamps: bool) -> Self {
        if driver == "uvcvideo" && !hw_timestamps {
            Self::FirstPacket {
                exposure_nanos: u64::from(exposure_micros) * 1000,
            }
        } else {
            Self::Flags
        }
    }

    /// How far before the buffer's stamp the frame's exposure began, for a stamp with
    /// `flags` at frame interval `interval_nanos`.
    #[must_use]
    pub const fn lead_nanos(self, flags: u32, interval_nanos: u64) -> u64 {
        match self {
            Self::Flags if flags & TSTAMP_SRC_MASK == TSTAMP_SRC_SOE => 0,
            Self::FirstPacket { exposure_nanos }
                if exposure_nanos > 0 && exposure_nanos < interval_nanos =>
            {
                exposure_nanos
            }
            // End-of-frame stamps; an exposure unknown or as long as the frame.
            Self::Flags | Self::FirstPacket { .. } => interval_nanos,
        }
    }
}

/// The start of a frame's exposure from its buffer timestamp, flags and the driver's
/// [`StampRule`].
///
/// A control changed at `t` can only affect frames that start after `t`; comparing a stamp
/// taken later in the frame instead lets a frame exposed just before the change pass as
/// fresh (vivid stamps `fill start + 0.9 period`; a UVC camera's frame reaches the host an
/// exposure time after it began). Exposure longer than the frame interval is left to the
/// settle frames.
#[must_use]
pub const fn frame_start_nanos(
    timestamp_nanos: u64,
    flags: u32,
    interval_nanos: u64,
    rule: StampRule,
) -> u64 {
    timestamp_nanos.saturating_sub(rule.lead_nanos(flags, interval_nanos))
}

/// Turns the driver's 32-bit sequence numbers into 64-bit ones and counts the gaps.
#[derive(Debug, Clone, Copy, Default)]
pub struct SequenceTracker {
    last: Option<u64>,
}

/// What one observation tells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SequenceStep {
    /// Sequence extended to 64 bits across 32-bit wraps.
    pub sequence: u64,
    /// Frames missing between the previous buffer and this one.
    pub dropped_before: u32,
}

impl SequenceTracker {
    /// A tracker that has seen nothing (the first frame is never counted as a drop).
    #[must_use]
    pub const fn new() -> Self {
        Self { last: None }
    }

    /// Forgets the history: call after STREAMON, where the driver restarts at 0.
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// Accounts for a dequeued buffer's `sequence`.
    pub fn observe(&mut self, raw: u32) -> SequenceStep {
        let Some(last) = self.last else {
            let sequence = u64::from(raw);
            self.last = Some(sequence);
            return SequenceStep {
                sequence,
                dropped_before: 0,
            };
        };
        #[expect(
            clippy::cast_possible_truncation,
            reason = "only the low 32 bits are compared with the driver's counter"
        )]
        let low = last as u32;
        let ahead = raw.wrapping_sub(low);
        if ahead == 0 || ahead > u32::MAX / 2 {
            // Repeated or going backwards: the driver restarted; resynchronise.
            let sequence = (last & !u64::from(u32::MAX)) | u64::from(raw);
            self.last = Some(sequence);
            return SequenceStep {
                sequence,
                dropped_before: 0,
            };
        }
        let sequence = last + u64::from(ahead);
        self.last = Some(sequence);
        SequenceStep {
            sequence,
            dropped_before: ahead - 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consecutive_frames_drop_nothing_and_gaps_count_exactly() {
        let mut t = SequenceTracker::new();
        let drops: Vec<u32> = [5, 6, 7, 10, 11, 15]
            .iter()
            .map(|&s| t.observe(s).dropped_before)
            .collect();
        assert_eq!(drops, vec![0, 0, 0, 2, 0, 3]);
    }

    #[test]
    fn end_of_frame_stamps_move_back_one_interval_start_of_exposure_stamps_stay() {
        let eof_flags = 0x0000_2000; // monotonic, source EOF (0)
        let flags = StampRule::Flags;
        assert_eq!(
            frame_start_nanos(1_000_000_000, eof_flags, 100_000_000, flags),
            900_000_000
        );
        assert_eq!(
            frame_start_nanos(
                1_000_000_000,
                eof_flags | TSTAMP_SRC_SOE,
                100_000_000,
                flags
            ),
            1_000_000_000
        );
        assert_eq!(frame_start_nanos(5, eof_flags, 100, flags), 0);
    }

    #[test]
    fn uvc_first_packet_stamps_move_back_by_the_exposure_within_one_interval() {
        let soe = 0x0000_2000 | TSTAMP_SRC_SOE;
        let rule = StampRule::for_driver("uvcvideo", 25_000, false);
        assert_eq!(
            rule,
            StampRule::FirstPacket {
                exposure_nanos: 25_000_000
            }
        );
        assert_eq!(
            frame_start_nanos(1_000_000_000, soe, 100_000_000, rule),
            975_000_000
        );
        // Longer than the frame, or unknown: one interval.
        let long = StampRule::for_driver("uvcvideo", 200_000, false);
        assert_eq!(
            frame_start_nanos(1_000_000_000, soe, 100_000_000, long),
            900_000_000
        );
        let unknown = StampRule::for_driver("uvcvideo", 0, false);
        assert_eq!(unknown.lead_nanos(soe, 33_000_000), 33_000_000);
        // The camera's own clock converted, or another driver: the flags hold.
        assert_eq!(
            StampRule::for_driver("uvcvideo", 25_000, true),
            StampRule::Flags
        );
        assert_eq!(
            StampRule::for_driver("vivid", 25_000, false).lead_nanos(soe, 1),
            0
        );
    }

    #[test]
    fn wrap_of_the_32_bit_counter_is_a_normal_step() {
        let mut t = SequenceTracker::new();
        assert_eq!(t.observe(u32::MAX - 1).dropped_before, 0);
        let s = t.observe(1);
        assert_eq!(s.dropped_before, 2);
        assert_eq!(s.sequence, u64::from(u32::MAX) + 2);
    }

    #[test]
    fn restart_after_reopen_is_not_a_drop() {
        let mut t = SequenceTracker::new();
        t.observe(100);
        assert_eq!(t.observe(3).dropped_before, 0);
        t.reset();
        assert_eq!(
            t.observe(0),
            SequenceStep {
                sequence: 0,
                dropped_before: 0
            }
        );
        assert_eq!(t.observe(1).dropped_before, 0);
    }
}
