//! The depth-sensor thread and the per-sweep aggregation of its frames.
//!
//! The sensor runs at its own rate (30 Hz for a Kinect V2) in a thread that pushes frames into a
//! bounded queue. When the sweep loop falls behind, the oldest queued frame is dropped and
//! counted: the sweep wants the newest depth, and nothing is ever dropped silently.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{bounded, Receiver, TrySendError};
use focusd_core::device::{DepthFrame, DepthSensor, DepthSensorError, DepthSensorInfo};

/// Counters shared with the sensor thread.
#[derive(Debug, Default)]
pub struct DepthCounters {
    /// Frames read from the sensor.
    pub frames: AtomicU64,
    /// Frames dropped because the queue was full (oldest first).
    pub dropped: AtomicU64,
    /// Sensor errors (each followed by a retry).
    pub errors: AtomicU64,
}

/// Handle on the running sensor thread.
#[derive(Debug)]
pub struct DepthThread {
    /// Sensor geometry.
    pub info: DepthSensorInfo,
    /// Frames, newest last.
    pub rx: Receiver<DepthFrame>,
    /// Counters.
    pub counters: Arc<DepthCounters>,
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl DepthThread {
    /// Starts reading `sensor` into a queue of `capacity` frames.
    ///
    /// # Errors
    /// When the thread cannot be spawned.
    pub fn spawn(mut sensor: Box<dyn DepthSensor>, capacity: usize) -> std::io::Result<Self> {
        let info = sensor.info();
        let (tx, rx) = bounded(capacity.max(1));
        let evict = rx.clone();
        let counters = Arc::new(DepthCounters::default());
        let stop = Arc::new(AtomicBool::new(false));
        let (c, s) = (Arc::clone(&counters), Arc::clone(&stop));
        let handle = std::thread::Builder::new()
            .name("depth-sensor".to_owned())
            .spawn(move || {
                let mut logged = false;
                while !s.load(Ordering::Relaxed) {
                    match sensor.next_frame() {
                        Ok(frame) => {
                            logged = false;
                            c.frames.fetch_add(1, Ordering::Relaxed);
                            if let Err(TrySendError::Full(frame)) = tx.try_send(frame) {
                                // Drop-oldest policy: make room, then queue the newest.
                                let _ = evict.try_recv();
                                c.dropped.fetch_add(1, Ordering::Relaxed);
                                let _ = tx.try_send(frame);
                            }
                        }
                        Err(e) => {
                            c.errors.fetch_add(1, Ordering::Relaxed);
                            if !logged {
                                tracing::warn!("depth sensor failed, retrying: {e}");
                                logged = true;
                            }
                            let pause = match e {
                                DepthSensorError::Disconnected(_) => Duration::from_secs(1),
                                DepthSensorError::Io(_) => Duration::from_millis(50),
                            };
                            std::thread::sleep(pause);
                        }
                    }
                }
            })?;
        Ok(Self {
            info,
            rx,
            counters,
            stop,
            handle: Some(handle),
        })
    }
}

impl Drop for DepthThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// Averages the valid depth of the frames taken during one sweep, per pixel.
#[derive(Debug, Clone)]
pub struct DepthAggregator {
    width: u32,
    height: u32,
    sum: Vec<f32>,
    count: Vec<u16>,
    frames: u32,
    first_nanos: u64,
    last_nanos: u64,
    latest: Option<DepthFrame>,
}

impl DepthAggregator {
    /// An empty aggregator for `width × height` frames.
    #[must_use]
    pub fn new(width: u32, height: u32) -> Self {
        let n = width as usize * height as usize;
        Self {
            width,
            height,
            sum: vec![0.0; n],
            count: vec![0; n],
            frames: 0,
            first_nanos: 0,
            last_nanos: 0,
            latest: None,
        }
    }

    /// Forgets the frames of the previous sweep (keeps the latest one as a fallback).
    pub fn reset(&mut self) {
        self.sum.fill(0.0);
        self.count.fill(0);
        self.frames = 0;
    }

    /// Adds a frame; frames of another size are ignored and reported as `false`.
    pub fn add(&mut self, frame: DepthFrame) -> bool {
        if frame.width != self.width
            || frame.height != self.height
            || frame.depth_m.len() != self.sum.len()
        {
            return false;
        }
        for ((s, c), &d) in self.sum.iter_mut().zip(&mut self.count).zip(&frame.depth_m) {
            if d.is_finite() && d > 0.0 {
                *s += d;
                *c = c.saturating_add(1);
            }
        }
        if self.frames == 0 {
            self.first_nanos = frame.timestamp_nanos;
        }
        self.last_nanos = frame.timestamp_nanos;
        self.frames += 1;
        self.latest = Some(frame);
        true
    }

    /// Writes the mean depth (0 where never valid) into `out`; falls back to the latest frame
    /// when none arrived during this sweep. Returns `(frames, first, last)` timestamps, or
    /// `None` when there is no depth at all yet.
    pub fn write_mean(&self, out: &mut [f32]) -> Option<(u32, u64, u64)> {
        if self.frames == 0 {
            let f = self.latest.as_ref()?;
            out.copy_from_slice(&f.depth_m);
            return Some((1, f.timestamp_nanos, f.timestamp_nanos));
        }
        for ((o, &s), &c) in out.iter_mut().zip(&self.sum).zip(&self.count) {
            *o = if c == 0 { 0.0 } else { s / f32::from(c) };
        }
        Some((self.frames, self.first_nanos, self.last_nanos))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(t: u64, d: &[f32]) -> DepthFrame {
        DepthFrame {
            timestamp_nanos: t,
            device_timestamp: t,
            width: 2,
            height: 1,
            depth_m: d.to_vec(),
        }
    }

    #[test]
    fn mean_ignores_invalid_pixels() {
        let mut a = DepthAggregator::new(2, 1);
        let mut out = [9.0f32; 2];
        assert_eq!(a.write_mean(&mut out), None);
        assert!(a.add(frame(10, &[1.0, 0.0])));
        assert!(a.add(frame(20, &[3.0, 0.0])));
        assert_eq!(a.write_mean(&mut out), Some((2, 10, 20)));
        assert!((out[0] - 2.0).abs() < 1e-6 && out[1].abs() < f32::EPSILON);
        a.reset();
        // No frame this sweep: the latest one stands in.
        assert_eq!(a.write_mean(&mut out), Some((1, 20, 20)));
        assert!((out[0] - 3.0).abs() < 1e-6);
        assert!(!a.add(DepthFrame {
            width: 3,
            ..frame(30, &[1.0, 1.0, 1.0])
        }));
    }
}
