//! Decisions about a depth sensor's frames and link, free of I/O: the Kinect V2's wrapping
//! device clock, its frame sequence, when a silent sensor counts as unplugged, the packet
//! pipeline to ask libfreenect2 for, and the reconnect backoff the webcam shares.
//!
//! The libfreenect2 backend and the simulated Kinect both go through these, so everything here
//! is tested in CI without a device.

use std::fmt;
use std::time::Duration;

use serde::{Deserialize, Serialize};

/// One tick of the Kinect V2's device clock: 0.125 ms. The counter is a `u32`, so it wraps
/// after 2^32 ticks (≈ 6.2 days).
pub const KINECT_TICK_NANOS: u64 = 125_000;

/// Unwraps a 32-bit device clock into a 64-bit one.
///
/// A step backwards by more than half the counter's range is a wrap; a smaller step backwards
/// is kept as it is (a reordered frame). [`TickUnwrapper::reset`] starts over after the device
/// was reopened (its clock restarts).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TickUnwrapper {
    last: Option<u32>,
    wraps: u64,
}

impl TickUnwrapper {
    /// The unwrapped value of `ticks`.
    pub fn unwrap(&mut self, ticks: u32) -> u64 {
        if let Some(last) = self.last {
            if ticks < last && last - ticks > u32::MAX / 2 {
                self.wraps += 1;
            } else if ticks > last && ticks - last > u32::MAX / 2 && self.wraps > 0 {
                // A frame from before the last wrap arriving late.
                return (self.wraps - 1) << 32 | u64::from(ticks);
            }
        }
        if self
            .last
            .is_none_or(|l| ticks >= l || l - ticks > u32::MAX / 2)
        {
            self.last = Some(ticks);
        }
        self.wraps << 32 | u64::from(ticks)
    }

    /// Forgets the history (the device restarted its clock).
    pub fn reset(&mut self) {
        *self = Self::default();
    }
}

/// Counts frames a device skipped from its frame sequence numbers.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SequenceGaps {
    last: Option<u32>,
}

/// Largest forward jump still read as lost frames; a bigger one (or a step back) is a device
/// restart, not ≈ 4 billion drops.
pub const MAX_SEQUENCE_GAP: u32 = 1 << 20;

impl SequenceGaps {
    /// Frames missing before `sequence` (0 for the first frame, a repeat or a restart).
    pub fn observe(&mut self, sequence: u32) -> u32 {
        let gap = match self.last {
            Some(last) => {
                let step = sequence.wrapping_sub(last);
                if step == 0 || step > MAX_SEQUENCE_GAP {
                    0
                } else {
                    step - 1
                }
            }
            None => 0,
        };
        self.last = Some(sequence);
        gap
    }

    /// Forgets the history (the device was reopened).
    pub fn reset(&mut self) {
        self.last = None;
    }
}

/// What a waiting sensor thread should make of the link.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkState {
    /// Frames arrive, or a short silence: keep waiting.
    Up,
    /// The device is gone: close it and reopen with backoff.
    Gone(String),
}

/// Decides when a depth sensor that stops delivering is unplugged.
///
/// libfreenect2 has no unplug callback: the device simply stops delivering, and the library
/// logs a `LIBUSB_ERROR_NO_DEVICE` line. Either that line or `timeouts_to_gone` waits in a row
/// without a frame mean the device is gone.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinkWatch {
    timeouts_to_gone: u32,
    timeouts: u32,
    no_device: bool,
}

/// The libusb error libfreenect2 logs once the device has left the bus.
pub const NO_DEVICE_LOG_MARK: &str = "LIBUSB_ERROR_NO_DEVICE";

impl LinkWatch {
    /// A watch that calls the device gone after `timeouts_to_gone` (at least 1) silent waits.
    #[must_use]
    pub fn new(timeouts_to_gone: u32) -> Self {
        Self {
            timeouts_to_gone: timeouts_to_gone.max(1),
            timeouts: 0,
            no_device: false,
        }
    }

    /// A frame arrived.
    pub fn frame(&mut self) -> LinkState {
        self.timeouts = 0;
        if self.no_device {
            return self.gone();
        }
        LinkState::Up
    }

    /// A wait ended without a frame.
    pub fn timeout(&mut self) -> LinkState {
        self.timeouts = self.timeouts.saturating_add(1);
        if self.no_device || self.timeouts >= self.timeouts_to_gone {
            return self.gone();
        }
        LinkState::Up
    }

    /// The library logged `line`; a [`NO_DEVICE_LOG_MARK`] line marks the device gone.
    pub fn log_line(&mut self, line: &str) {
        if line.contains(NO_DEVICE_LOG_MARK) {
            self.no_device = true;
        }
    }

    /// Back to the state of a freshly opened device.
    pub fn reset(&mut self) {
        self.timeouts = 0;
        self.no_device = false;
    }

    fn gone(&self) -> LinkState {
        LinkState::Gone(if self.no_device {
            format!("libusb reported {NO_DEVICE_LOG_MARK}")
        } else {
            format!("no depth frame in {} waits in a row", self.timeouts)
        })
    }
}

/// libfreenect2's depth packet pipelines (`depth-sensor.pipeline`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PacketPipeline {
    /// The fastest one compiled into the library: CUDA, then `OpenCL`, then `OpenGL`, then CPU.
    #[default]
    Auto,
    /// Plain CPU (always compiled in; ≈ 1 core at 30 Hz).
    Cpu,
    /// `OpenGL`.
    Gl,
    /// `OpenCL`.
    Cl,
    /// CUDA.
    Cuda,
}

impl PacketPipeline {
    /// Every concrete pipeline, fastest first (the order `auto` tries).
    pub const BY_PREFERENCE: [Self; 4] = [Self::Cuda, Self::Cl, Self::Gl, Self::Cpu];

    /// The config spelling.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Cpu => "cpu",
            Self::Gl => "gl",
            Self::Cl => "cl",
            Self::Cuda => "cuda",
        }
    }
}

impl fmt::Display for PacketPipeline {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The pipeline asked for is not in the library.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error(
    "depth-sensor.pipeline = \"{requested}\" is not compiled into this libfreenect2, which has: \
     {available}; choose one of those (or \"auto\"), or rebuild libfreenect2 with it"
)]
pub struct PipelineError {
    /// What the configuration asked for.
    pub requested: PacketPipeline,
    /// What the library has, comma-separated.
    pub available: String,
}

/// The pipeline to open with: `requested` when the library has it, the fastest it has for
/// [`PacketPipeline::Auto`].
///
/// # Errors
/// [`PipelineError`] naming what the library has, when it lacks `requested`.
pub fn choose_pipeline(
    requested: PacketPipeline,
    available: &[PacketPipeline],
) -> Result<PacketPipeline, PipelineError> {
    let pick = match requested {
        PacketPipeline::Auto => PacketPipeline::BY_PREFERENCE
            .into_iter()
            .find(|p| available.contains(p)),
        p => available.contains(&p).then_some(p),
    };
    pick.ok_or_else(|| PipelineError {
        requested,
        available: if available.is_empty() {
            "none".to_owned()
        } else {
            available
                .iter()
                .map(|p| p.name())
                .collect::<Vec<_>>()
                .join(", ")
        },
    })
}

/// Exponential backoff between reopen attempts of an unplugged device (webcam and depth
/// sensor alike): 100 ms, doubling, at most 5 s.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Backoff {
    next: Duration,
}

impl Backoff {
    /// First pause.
    pub const FIRST: Duration = Duration::from_millis(100);
    /// Longest pause.
    pub const MAX: Duration = Duration::from_secs(5);

    /// A fresh backoff.
    #[must_use]
    pub fn new() -> Self {
        Self { next: Self::FIRST }
    }

    /// The pause before the next attempt (each call doubles the one after, up to [`Self::MAX`]).
    pub fn next_pause(&mut self) -> Duration {
        let now = self.next;
        self.next = (self.next * 2).min(Self::MAX);
        now
    }
}

impl Default for Backoff {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_ticks_unwrap_across_the_wrap_and_restart_on_reset() {
        let mut u = TickUnwrapper::default();
        let near = u32::MAX - 300;
        assert_eq!(u.unwrap(near), u64::from(near));
        assert_eq!(u.unwrap(near + 266), u64::from(near + 266));
        // 266 ticks later the counter has wrapped: the unwrapped clock keeps counting.
        let after = near.wrapping_add(532);
        assert_eq!(u.unwrap(after), (1 << 32) + u64::from(after));
        assert_eq!(u.unwrap(after) - u64::from(near), 532);
        // A frame from before the wrap, arriving late, stays before it.
        assert_eq!(u.unwrap(near + 266), u64::from(near + 266));
        assert_eq!(u.unwrap(after + 266), (1 << 32) + u64::from(after + 266));
        // A small step back is not a wrap.
        assert_eq!(u.unwrap(after + 10), (1 << 32) + u64::from(after + 10));
        // Spanning ≈ 6.2 days of ticks, twice.
        let mut v = TickUnwrapper::default();
        let mut t = 0u32;
        let mut expect = 0u64;
        for _ in 0..40 {
            assert_eq!(v.unwrap(t), expect);
            t = t.wrapping_add(u32::MAX / 16);
            expect += u64::from(u32::MAX / 16);
        }
        assert!(expect > 2 * (1 << 32));
        u.reset();
        assert_eq!(u.unwrap(5), 5);
        assert!(u32::try_from(KINECT_TICK_NANOS).is_ok());
    }

    #[test]
    fn sequence_gaps_count_lost_frames_but_not_restarts() {
        let mut g = SequenceGaps::default();
        assert_eq!(g.observe(10), 0);
        assert_eq!(g.observe(11), 0);
        assert_eq!(g.observe(14), 2);
        assert_eq!(g.observe(14), 0);
        // Back to 0: the device restarted.
        assert_eq!(g.observe(0), 0);
        assert_eq!(g.observe(1), 0);
        // Across the u32 wrap.
        g.reset();
        assert_eq!(g.observe(u32::MAX - 1), 0);
        assert_eq!(g.observe(1), 2);
        // A jump past MAX_SEQUENCE_GAP is a restart, not billions of drops.
        assert_eq!(g.observe(1 + MAX_SEQUENCE_GAP + 5), 0);
    }

    #[test]
    fn the_link_is_gone_after_silent_waits_or_the_no_device_log_line() {
        let mut w = LinkWatch::new(3);
        assert_eq!(w.timeout(), LinkState::Up);
        assert_eq!(w.timeout(), LinkState::Up);
        // A frame resets the count.
        assert_eq!(w.frame(), LinkState::Up);
        assert_eq!(w.timeout(), LinkState::Up);
        assert_eq!(w.timeout(), LinkState::Up);
        match w.timeout() {
            LinkState::Gone(why) => assert!(why.contains("3 waits"), "{why}"),
            LinkState::Up => panic!("three silent waits must mean gone"),
        }
        w.reset();
        w.log_line("[Info] [UsbControl] something harmless");
        assert_eq!(w.timeout(), LinkState::Up);
        w.log_line("[Error] [TransferPool] failed to submit transfer: LIBUSB_ERROR_NO_DEVICE");
        match w.timeout() {
            LinkState::Gone(why) => assert!(why.contains(NO_DEVICE_LOG_MARK), "{why}"),
            LinkState::Up => panic!("the no-device line must mean gone"),
        }
        // Even a late frame does not bring a device back that libusb says is gone.
        assert!(matches!(w.frame(), LinkState::Gone(_)));
        w.reset();
        assert_eq!(w.frame(), LinkState::Up);
    }

    #[test]
    fn pipelines_are_chosen_from_what_the_library_has() {
        use PacketPipeline::{Auto, Cl, Cpu, Cuda, Gl};
        assert_eq!(choose_pipeline(Auto, &[Cpu]), Ok(Cpu));
        assert_eq!(choose_pipeline(Auto, &[Cpu, Gl, Cl]), Ok(Cl));
        assert_eq!(choose_pipeline(Auto, &[Cpu, Gl, Cl, Cuda]), Ok(Cuda));
        assert_eq!(choose_pipeline(Gl, &[Cpu, Gl]), Ok(Gl));
        let e = choose_pipeline(Cuda, &[Cpu, Gl]).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("\"cuda\"") && msg.contains("has: cpu, gl"),
            "{msg}"
        );
        assert!(choose_pipeline(Auto, &[])
            .unwrap_err()
            .to_string()
            .contains("has: none"));
    }

    #[test]
    fn backoff_doubles_up_to_five_seconds() {
        let mut b = Backoff::new();
        let pauses: Vec<u128> = (0..8).map(|_| b.next_pause().as_millis()).collect();
        assert_eq!(pauses, [100, 200, 400, 800, 1600, 3200, 5000, 5000]);
    }
}
