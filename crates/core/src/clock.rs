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
}
