//! Frame pacing of the simulated sensors on the project's time base
//! ([`focusd_core::clock`]).

use focusd_core::clock::{monotonic_nanos, sleep_until};

/// Frame pacing against a fixed slot grid `start + n * period`, as a free-running sensor
/// does: if the reader is late, whole slots are skipped and counted.
#[derive(Debug, Clone)]
pub(crate) struct Pacer {
    start_nanos: u64,
    period_nanos: f64,
    next_slot: u64,
    last_stamp: u64,
    realtime: bool,
}

/// Buffers a free-running sensor keeps for a late reader before it overwrites the oldest.
const QUEUE_DEPTH: u64 = 4;

/// The slot a frame was exposed in.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Slot {
    pub(crate) index: u64,
    pub(crate) skipped: u64,
    pub(crate) stamp_nanos: u64,
}

impl Pacer {
    pub(crate) fn new(rate_hz: f64, realtime: bool) -> Self {
        Self {
            start_nanos: monotonic_nanos(),
            period_nanos: 1e9 / rate_hz,
            next_slot: 0,
            last_stamp: 0,
            realtime,
        }
    }

    /// Waits for the next slot (realtime) and returns it; without realtime, slots are
    /// consecutive and stamped with the current (strictly increasing) monotonic time.
    pub(crate) fn next(&mut self) -> Slot {
        if !self.realtime {
            let stamp = monotonic_nanos().max(self.last_stamp + 1);
            self.last_stamp = stamp;
            let index = self.next_slot;
            self.next_slot += 1;
            return Slot {
                index,
                skipped: 0,
                stamp_nanos: stamp,
            };
        }
        let slot_time = |n: u64| self.start_nanos + (n as f64 * self.period_nanos) as u64;
        let now = monotonic_nanos();
        // The latest slot whose exposure has begun; like a V4L2 queue of QUEUE_DEPTH
        // buffers, frames older than the queue were overwritten and count as skipped.
        let current = ((now - self.start_nanos) as f64 / self.period_nanos) as u64;
        let index = self
            .next_slot
            .max((current + 1).saturating_sub(QUEUE_DEPTH));
        let skipped = index - self.next_slot;
        let stamp = slot_time(index);
        sleep_until(stamp);
        self.next_slot = index + 1;
        self.last_stamp = stamp;
        Slot {
            index,
            skipped,
            stamp_nanos: stamp,
        }
    }
}
