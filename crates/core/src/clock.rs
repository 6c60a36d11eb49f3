//! The time base of every message: `CLOCK_MONOTONIC` in nanoseconds, the clock V4L2 stamps
//! buffers with. Device clocks (Kinect ticks, V4L2 sequence numbers) are kept beside it, never
//! instead of it.

use std::time::Duration;

/// `CLOCK_MONOTONIC` now, in nanoseconds.
#[must_use]
pub fn monotonic_nanos() -> u64 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Monotonic);
    // CLOCK_MONOTONIC is never negative; the conversions cannot fail.
    let secs = u64::try_from(t.tv_sec).unwrap_or(0);
    let nanos = u64::try_from(t.tv_nsec).unwrap_or(0);
    secs * 1_000_000_000 + nanos
}

/// The time a sweep from `start_nanos` to `end_nanos` stands for: its middle (half-way between
/// the first slice's start and the last slice's capture).
#[must_use]
pub fn sweep_middle_nanos(start_nanos: u64, end_nanos: u64) -> u64 {
    start_nanos + end_nanos.saturating_sub(start_nanos) / 2
}

/// `CLOCK_REALTIME` now (the wall clock ROS 2 stamps messages with), nanoseconds since the
/// Unix epoch.
#[must_use]
pub fn realtime_nanos() -> i128 {
    let t = rustix::time::clock_gettime(rustix::time::ClockId::Realtime);
    i128::from(t.tv_sec) * 1_000_000_000 + i128::from(t.tv_nsec)
}

/// `CLOCK_REALTIME − CLOCK_MONOTONIC`, measured: what turns a focusd time into the robot's
/// wall-clock time. The wall clock can be stepped (NTP, a GPS fix), so it is measured again
/// every [`RealtimeOffset::REFRESH_NANOS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RealtimeOffset {
    /// Realtime minus monotonic, nanoseconds.
    pub offset_nanos: i128,
    /// The half-width of the window the two readings were taken in, nanoseconds: how far
    /// the offset can be off.
    pub uncertainty_nanos: u64,
    /// `CLOCK_MONOTONIC` when it was measured.
    pub measured_at_nanos: u64,
}

impl RealtimeOffset {
    /// How often the offset is measured again.
    pub const REFRESH_NANOS: u64 = 1_000_000_000;

    /// The offset from `(monotonic before, realtime, monotonic after)` triples: the one read
    /// in the shortest window, against the window's middle.
    #[must_use]
    pub fn from_readings(readings: &[(u64, i128, u64)]) -> Option<Self> {
        let &(a, r, b) = readings
            .iter()
            .min_by_key(|(a, _, b)| b.saturating_sub(*a))?;
        let mid = a + b.saturating_sub(a) / 2;
        Some(Self {
            offset_nanos: r - i128::from(mid),
            uncertainty_nanos: b.saturating_sub(a).div_ceil(2),
            measured_at_nanos: b,
        })
    }

    /// Measures the offset now (the best of a few readings).
    #[must_use]
    pub fn measure() -> Self {
        let readings: Vec<_> = (0..5)
            .map(|_| {
                let a = monotonic_nanos();
                let r = realtime_nanos();
                (a, r, monotonic_nanos())
            })
            .collect();
        // Five readings were taken, so there is a best one.
        Self::from_readings(&readings).unwrap_or(Self {
            offset_nanos: realtime_nanos() - i128::from(monotonic_nanos()),
            uncertainty_nanos: 0,
            measured_at_nanos: monotonic_nanos(),
        })
    }

    /// Whether it is due to be measured again at `now_nanos` (monotonic).
    #[must_use]
    pub fn is_stale(&self, now_nanos: u64) -> bool {
        now_nanos.saturating_sub(self.measured_at_nanos) >= Self::REFRESH_NANOS
    }

    /// `monotonic_nanos` on the wall clock, nanoseconds since the Unix epoch.
    #[must_use]
    pub fn to_realtime_nanos(&self, monotonic_nanos: u64) -> i128 {
        i128::from(monotonic_nanos) + self.offset_nanos
    }
}

/// Sleeps until `CLOCK_MONOTONIC` reaches `deadline_nanos` (returns at once if it has).
pub fn sleep_until(deadline_nanos: u64) {
    loop {
        let now = monotonic_nanos();
        if now >= deadline_nanos {
            return;
        }
        std::thread::sleep(Duration::from_nanos(deadline_nanos - now));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clock_moves_forward_and_sleeps_until_the_deadline() {
        let a = monotonic_nanos();
        sleep_until(a + 2_000_000);
        let b = monotonic_nanos();
        assert!(b >= a + 2_000_000, "{a} → {b}");
    }

    #[test]
    fn the_realtime_offset_uses_the_tightest_reading_and_goes_stale() {
        // The second reading's window (10 ns) is the tightest: realtime 5_000 at mid 1_005.
        let o = RealtimeOffset::from_readings(&[(0, 4_000, 1_000), (1_000, 5_000, 1_010)]).unwrap();
        assert_eq!(o.offset_nanos, 5_000 - 1_005);
        assert_eq!(o.uncertainty_nanos, 5);
        assert_eq!(o.to_realtime_nanos(2_005), 6_000);
        assert!(!o.is_stale(1_010 + RealtimeOffset::REFRESH_NANOS - 1));
        assert!(o.is_stale(1_010 + RealtimeOffset::REFRESH_NANOS));
        assert_eq!(RealtimeOffset::from_readings(&[]), None);
        // Measured, it agrees with the wall clock read now to well within a millisecond.
        let m = RealtimeOffset::measure();
        let err = m.to_realtime_nanos(monotonic_nanos()) - realtime_nanos();
        assert!(err.abs() < 1_000_000, "{err} ns");
    }
}
