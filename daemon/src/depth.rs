//! The depth-sensor thread and the per-stack temporal median of its frames.
//!
//! One thread owns the sensor: it reads frames (30 Hz for a Kinect V2), unwraps the device
//! clock, counts the frames the device lost (sequence gaps), and pushes frames into a bounded
//! queue. When the sweep loop falls behind, the oldest queued frame is dropped and counted:
//! the sweep wants the newest depth, and nothing is ever dropped silently. When the sensor is
//! gone it closes and reopens it with the webcam's backoff, counting `depth_reconnects`;
//! stacks keep flowing meanwhile, flagged as missing depth.
//!
//! [`DepthWindow`] pairs frames with stacks by their host stamps: a stack's depth is the
//! per-pixel median of the valid values of every frame stamped inside its sweep, with the
//! number of valid frames per pixel beside it. A median, not a mean: a flying pixel that reads
//! a depth between two surfaces in some frames would be smeared into a phantom surface by a
//! mean; the median keeps the surface it reads most of the time.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{bounded, Receiver, TrySendError};
use focusd_core::depth_sensor::{Backoff, SequenceGaps, TickUnwrapper};
use focusd_core::device::{DepthFrame, DepthSensor, DepthSensorError, DepthSensorInfo};
use focusd_node::RateLimiter;

/// Counters shared with the sensor thread.
#[derive(Debug, Default)]
pub struct DepthCounters {
    /// Frames read from the sensor.
    pub frames: AtomicU64,
    /// Frames dropped because the queue was full (oldest first).
    pub dropped: AtomicU64,
    /// Frames the device or its USB link lost (gaps in the device's sequence numbers).
    pub device_dropped: AtomicU64,
    /// Sensor errors other than unplugs (each followed by a retry).
    pub errors: AtomicU64,
    /// Times the sensor was reopened after it was gone.
    pub reconnects: AtomicU64,
    /// 1 while the sensor delivers, 0 while it is gone.
    pub connected: AtomicU64,
}

/// A depth frame with its device clock unwrapped.
#[derive(Debug, Clone, PartialEq)]
pub struct TimedDepth {
    /// The frame as the sensor delivered it.
    pub frame: DepthFrame,
    /// The device clock, unwrapped ([`TickUnwrapper`]).
    pub device_ticks: u64,
}

/// Opens the depth sensor; run on the sensor's own thread, which then owns the device.
pub type OpenSensor = Box<dyn FnOnce() -> anyhow::Result<Box<dyn DepthSensor>> + Send>;

/// Handle on the running sensor thread.
#[derive(Debug)]
pub struct DepthThread {
    /// Sensor geometry.
    pub info: DepthSensorInfo,
    /// Frames, newest last.
    pub rx: Receiver<TimedDepth>,
    /// Counters.
    pub counters: Arc<DepthCounters>,
    /// Frames one stack's median may hold (`depth-sensor.max-frames-per-stack`).
    pub max_frames_per_stack: usize,
    stop: Arc<AtomicBool>,
    go: Option<crossbeam_channel::Sender<()>>,
    handle: Option<JoinHandle<()>>,
}

/// How long the sensor may take to open (a Kinect V2 enumerates, may reset and retries).
const OPEN_TIMEOUT: Duration = Duration::from_secs(30);

impl DepthThread {
    /// Starts the sensor thread, which opens the sensor with `open` and owns it from then on;
    /// returns once it is open. Frames flow into a queue of `capacity` after
    /// [`DepthThread::start_reading`].
    ///
    /// # Errors
    /// What `open` failed with, or when the thread cannot be spawned or the sensor does not
    /// open within 30 s.
    pub fn spawn(
        open: OpenSensor,
        capacity: usize,
        max_frames_per_stack: usize,
    ) -> anyhow::Result<Self> {
        let (tx, rx) = bounded(capacity.max(1));
        let evict = rx.clone();
        let counters = Arc::new(DepthCounters::default());
        counters.connected.store(1, Ordering::Relaxed);
        let stop = Arc::new(AtomicBool::new(false));
        let (c, s) = (Arc::clone(&counters), Arc::clone(&stop));
        let (opened_tx, opened_rx) = bounded::<anyhow::Result<DepthSensorInfo>>(1);
        let (go_tx, go_rx) = bounded::<()>(1);
        let handle = std::thread::Builder::new()
            .name("depth-sensor".to_owned())
            .spawn(move || {
                let sensor = match open() {
                    Ok(sensor) => {
                        let _ = opened_tx.send(Ok(sensor.info()));
                        sensor
                    }
                    Err(e) => {
                        let _ = opened_tx.send(Err(e));
                        return;
                    }
                };
                // Wait for the sweep to be ready (or the handle to go), so no frame is queued
                // only to be dropped.
                if go_rx.recv().is_err() {
                    return;
                }
                let mut reader = SensorReader::new(sensor, c, s);
                while let Some(frame) = reader.next() {
                    if let Err(TrySendError::Full(frame)) = tx.try_send(frame) {
                        // Drop-oldest policy: make room, then queue the newest.
                        let _ = evict.try_recv();
                        reader.counters.dropped.fetch_add(1, Ordering::Relaxed);
                        let _ = tx.try_send(frame);
                    }
                }
            })?;
        let info = match opened_rx.recv_timeout(OPEN_TIMEOUT) {
            Ok(Ok(info)) => info,
            Ok(Err(e)) => {
                let _ = handle.join();
                return Err(e);
            }
            Err(_) => {
                // The thread is stuck inside the device library: leave it, stop it later.
                stop.store(true, Ordering::Relaxed);
                anyhow::bail!(
                    "the depth sensor did not open within {} s",
                    OPEN_TIMEOUT.as_secs()
                );
            }
        };
        Ok(Self {
            info,
            rx,
            counters,
            max_frames_per_stack,
            stop,
            go: Some(go_tx),
            handle: Some(handle),
        })
    }

    /// Lets frames flow into the queue.
    pub fn start_reading(&mut self) {
        if let Some(go) = self.go.take() {
            let _ = go.send(());
        }
    }
}

impl Drop for DepthThread {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // Unblocks a thread still waiting to start.
        self.go = None;
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// The sensor thread's loop body: frames out, errors and unplugs handled in here.
struct SensorReader {
    sensor: Box<dyn DepthSensor>,
    counters: Arc<DepthCounters>,
    stop: Arc<AtomicBool>,
    clock: TickUnwrapper,
    gaps: SequenceGaps,
    error_log: RateLimiter,
}

impl SensorReader {
    fn new(
        sensor: Box<dyn DepthSensor>,
        counters: Arc<DepthCounters>,
        stop: Arc<AtomicBool>,
    ) -> Self {
        Self {
            sensor,
            counters,
            stop,
            clock: TickUnwrapper::default(),
            gaps: SequenceGaps::default(),
            error_log: RateLimiter::new(Duration::from_secs(5)),
        }
    }

    /// The next frame, or `None` once asked to stop.
    fn next(&mut self) -> Option<TimedDepth> {
        while !self.stop.load(Ordering::Relaxed) {
            match self.sensor.next_frame() {
                Ok(frame) => {
                    // Invalid depth needs no rewriting here: the median counts only
                    // `depthmap::is_valid` values and writes the invalid value elsewhere.
                    self.counters.frames.fetch_add(1, Ordering::Relaxed);
                    let lost = self.gaps.observe(frame.device_sequence);
                    self.counters
                        .device_dropped
                        .fetch_add(u64::from(lost), Ordering::Relaxed);
                    let device_ticks = self.clock.unwrap(frame.device_ticks);
                    return Some(TimedDepth {
                        frame,
                        device_ticks,
                    });
                }
                Err(DepthSensorError::Disconnected(why)) => self.reconnect(&why),
                Err(e @ DepthSensorError::Io(_)) => {
                    self.counters.errors.fetch_add(1, Ordering::Relaxed);
                    if let Some(suppressed) = self.error_log.allow() {
                        tracing::warn!(suppressed, "{e}; retrying");
                    }
                    self.pause(Duration::from_millis(50));
                }
            }
        }
        None
    }

    /// Reopens the sensor with backoff until it is back (or the thread is asked to stop).
    fn reconnect(&mut self, why: &str) {
        self.counters.connected.store(0, Ordering::Relaxed);
        tracing::warn!(
            "depth sensor lost ({why}); stacks go out without depth (flagged) while it is \
             reopened with backoff"
        );
        let mut backoff = Backoff::new();
        while !self.stop.load(Ordering::Relaxed) {
            self.pause(backoff.next_pause());
            match self.sensor.reopen() {
                Ok(()) => {
                    self.counters.reconnects.fetch_add(1, Ordering::Relaxed);
                    self.counters.connected.store(1, Ordering::Relaxed);
                    // A reopened device restarts its clock and sequence.
                    self.clock.reset();
                    self.gaps.reset();
                    tracing::info!("depth sensor is back");
                    return;
                }
                Err(e) => tracing::debug!("depth sensor still absent: {e}"),
            }
        }
    }

    /// Sleeps `d`, waking early when asked to stop.
    fn pause(&self, d: Duration) {
        let step = Duration::from_millis(20);
        let mut left = d;
        while !left.is_zero() && !self.stop.load(Ordering::Relaxed) {
            let now = left.min(step);
            std::thread::sleep(now);
            left -= now;
        }
    }
}

/// What a stack's depth median was made of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DepthSpan {
    /// Frames inside the sweep window.
    pub frames: u32,
    /// Host stamp of the first, `CLOCK_MONOTONIC` ns.
    pub first_nanos: u64,
    /// Host stamp of the last.
    pub last_nanos: u64,
    /// Device clock of the first, unwrapped ticks.
    pub first_device_ticks: u64,
    /// Device clock of the last.
    pub last_device_ticks: u64,
}

/// A held frame and whether any stack has used it yet.
#[derive(Debug)]
struct Held {
    stamp_nanos: u64,
    device_ticks: u64,
    depth_m: Vec<f32>,
    used: bool,
}

/// The depth frames of the current sweep window, and their per-pixel temporal median.
#[derive(Debug)]
pub struct DepthWindow {
    width: u32,
    height: u32,
    capacity: usize,
    held: VecDeque<Held>,
    /// Frames of another size than the sensor's (never expected; counted).
    pub wrong_size: u64,
    /// Frames thinned out because a sweep held more than `capacity`.
    pub thinned: u64,
    /// Frames that fell between two sweeps (no stack's window contained them).
    pub unpaired: u64,
    scratch: Vec<f32>,
}

impl DepthWindow {
    /// An empty window for `width × height` frames, holding at most `capacity` (≥ 2).
    #[must_use]
    pub fn new(width: u32, height: u32, capacity: usize) -> Self {
        Self {
            width,
            height,
            capacity: capacity.max(2),
            held: VecDeque::new(),
            wrong_size: 0,
            thinned: 0,
            unpaired: 0,
            scratch: Vec::new(),
        }
    }

    /// Adds a frame (frames arrive in stamp order). When the window is full, every other
    /// held frame is dropped (counted in [`Self::thinned`]), so a long sweep's median still
    /// spans the whole sweep, at half the rate.
    pub fn push(&mut self, t: TimedDepth) {
        let f = t.frame;
        let n = self.width as usize * self.height as usize;
        if f.width != self.width || f.height != self.height || f.depth_m.len() != n {
            self.wrong_size += 1;
            return;
        }
        if self.held.len() >= self.capacity {
            let mut i = 0usize;
            self.held.retain(|_| {
                i += 1;
                i % 2 == 1
            });
            self.thinned += (self.capacity - self.held.len()) as u64;
        }
        self.held.push_back(Held {
            stamp_nanos: f.timestamp_nanos,
            device_ticks: t.device_ticks,
            depth_m: f.depth_m,
            used: false,
        });
    }

    /// Forgets every frame stamped before `t_nanos`, counting those no stack used.
    pub fn forget_before(&mut self, t_nanos: u64) {
        while let Some(h) = self.held.front() {
            if h.stamp_nanos >= t_nanos {
                break;
            }
            if !h.used {
                self.unpaired += 1;
            }
            self.held.pop_front();
        }
    }

    /// Writes the per-pixel median of the valid depth of every frame stamped in
    /// `[start_nanos, end_nanos]` into `depth_m` (0 where no frame was valid) and the number
    /// of valid frames into `valid_frames`. Of an even number of values the lower middle one is
    /// taken: always a depth some frame measured, never a blend of two surfaces.
    ///
    /// Returns `None` (and writes nothing) when no frame falls inside the window.
    ///
    /// # Panics
    /// When `depth_m` or `valid_frames` is not one value per pixel.
    pub fn median_into(
        &mut self,
        start_nanos: u64,
        end_nanos: u64,
        depth_m: &mut [f32],
        valid_frames: &mut [u16],
    ) -> Option<DepthSpan> {
        let n = self.width as usize * self.height as usize;
        assert!(
            depth_m.len() == n && valid_frames.len() == n,
            "one value per pixel"
        );
        let inside: Vec<usize> = (0..self.held.len())
            .filter(|&i| (start_nanos..=end_nanos).contains(&self.held[i].stamp_nanos))
            .collect();
        let (&first, &last) = (inside.first()?, inside.last()?);
        let frames: Vec<&[f32]> = inside
            .iter()
            .map(|&i| self.held[i].depth_m.as_slice())
            .collect();
        let vals = &mut self.scratch;
        for (px, (out, count)) in depth_m.iter_mut().zip(valid_frames.iter_mut()).enumerate() {
            vals.clear();
            vals.extend(
                frames
                    .iter()
                    .map(|f| f[px])
                    .filter(|&d| focusd_core::depthmap::is_valid(d)),
            );
            *count = u16::try_from(vals.len()).unwrap_or(u16::MAX);
            *out = if vals.is_empty() {
                focusd_core::depthmap::INVALID_DEPTH_M
            } else {
                let mid = (vals.len() - 1) / 2;
                *vals.select_nth_unstable_by(mid, f32::total_cmp).1
            };
        }
        for &i in &inside {
            self.held[i].used = true;
        }
        let (a, b) = (&self.held[first], &self.held[last]);
        Some(DepthSpan {
            frames: u32::try_from(inside.len()).unwrap_or(u32::MAX),
            first_nanos: a.stamp_nanos,
            last_nanos: b.stamp_nanos,
            first_device_ticks: a.device_ticks,
            last_device_ticks: b.device_ticks,
        })
    }
}

#[cfg(test)]
#[expect(clippy::float_cmp, reason = "medians pick exact input values")]
mod tests {
    use super::*;

    fn frame(t: u64, d: &[f32]) -> TimedDepth {
        TimedDepth {
            frame: DepthFrame {
                timestamp_nanos: t,
                device_ticks: 0,
                device_sequence: 0,
                width: u32::try_from(d.len()).unwrap(),
                height: 1,
                depth_m: d.to_vec(),
            },
            device_ticks: t * 10,
        }
    }

    #[test]
    fn the_median_drops_flying_pixels_a_mean_would_smear_and_counts_valid_frames() {
        let mut w = DepthWindow::new(3, 1, 16);
        // Pixel 0: a wall at 2 m with a flying reading at 1.1 m in one frame of three.
        // Pixel 1: valid in two frames only (the rest invalid: 0 and NaN never count).
        // Pixel 2: never valid.
        w.push(frame(10, &[2.0, 0.0, 0.0]));
        w.push(frame(20, &[1.1, 3.0, f32::NAN]));
        w.push(frame(30, &[2.002, 3.5, 0.0]));
        let (mut d, mut n) = ([9.0f32; 3], [9u16; 3]);
        let span = w.median_into(0, 100, &mut d, &mut n).unwrap();
        assert_eq!(d[0], 2.0, "the flying 1.1 m is gone (a mean says 1.70 m)");
        assert_eq!(
            d[1], 3.0,
            "even count: the lower middle value, never a blend"
        );
        assert_eq!(d[2], 0.0);
        assert_eq!(n, [3, 2, 0]);
        assert_eq!(
            span,
            DepthSpan {
                frames: 3,
                first_nanos: 10,
                last_nanos: 30,
                first_device_ticks: 100,
                last_device_ticks: 300,
            }
        );
    }

    #[test]
    fn on_the_fake_kinect_the_median_keeps_flying_pixels_on_their_surface_and_a_mean_does_not() {
        use focusd_sim::{SimKinect, SimRig};
        let rig = SimRig {
            width: 160,
            height: 120,
            realtime: false,
            ..SimRig::default()
        };
        let mut kinect = SimKinect::new(&rig).unwrap();
        let k = kinect.info().intrinsics;
        let mut w = DepthWindow::new(k.width, k.height, 64);
        let mut sum = vec![0.0f64; (k.width * k.height) as usize];
        let frames = 20;
        for _ in 0..frames {
            let f = kinect.next_frame().unwrap();
            for (s, &d) in sum.iter_mut().zip(&f.depth_m) {
                *s += f64::from(d);
            }
            w.push(TimedDepth {
                frame: f,
                device_ticks: 0,
            });
        }
        let n = sum.len();
        let (mut median, mut valid) = (vec![0.0f32; n], vec![0u16; n]);
        let span = w.median_into(0, u64::MAX, &mut median, &mut valid).unwrap();
        assert_eq!(span.frames, frames);
        let (surface, flying) = (kinect.surface_depth_m(), kinect.flying_mask());
        let (mut n_fly, mut median_off, mut mean_off) = (0usize, 0usize, 0usize);
        for i in (0..n).filter(|&i| flying[i] && surface[i] > 0.0 && valid[i] == 20) {
            n_fly += 1;
            let (z, tol) = (f64::from(surface[i]), 0.02 * f64::from(surface[i]));
            median_off += usize::from((f64::from(median[i]) - z).abs() > tol);
            mean_off += usize::from((sum[i] / f64::from(frames) - z).abs() > tol);
        }
        eprintln!(
            "{n_fly} flying pixels over {frames} frames: {median_off} medians and {mean_off} \
             means more than 2 % off the surface"
        );
        assert!(n_fly > 100, "{n_fly}");
        assert!(
            median_off * 20 < n_fly,
            "the median leaves {median_off} of {n_fly} off"
        );
        assert!(
            mean_off * 2 > n_fly,
            "a mean would leave {mean_off} of {n_fly} off"
        );
    }

    #[test]
    fn frames_pair_with_the_sweep_whose_window_holds_their_stamp() {
        let mut w = DepthWindow::new(1, 1, 16);
        for (t, d) in [(5, 1.0), (15, 2.0), (25, 3.0), (35, 4.0), (45, 5.0)] {
            w.push(frame(t, &[d]));
        }
        let (mut d, mut n) = ([0.0f32], [0u16]);
        // Sweep 1 ran over [10, 30]: frames at 15 and 25.
        w.forget_before(10);
        assert_eq!(
            w.unpaired, 1,
            "the frame before the sweep belongs to no stack"
        );
        let s = w.median_into(10, 30, &mut d, &mut n).unwrap();
        assert_eq!((s.frames, d[0], n[0]), (2, 2.0, 2));
        // Sweep 2 over [40, 60]: the frame at 35 fell between sweeps.
        w.forget_before(40);
        assert_eq!(w.unpaired, 2);
        let s = w.median_into(40, 60, &mut d, &mut n).unwrap();
        assert_eq!((s.frames, d[0]), (1, 5.0));
        // A sweep no frame fell into: nothing written.
        w.forget_before(61);
        d[0] = 7.0;
        assert_eq!(w.median_into(61, 90, &mut d, &mut n), None);
        assert_eq!(d[0], 7.0);
        assert!(w.held.is_empty());
        assert_eq!(w.unpaired, 2, "used frames are not unpaired");
    }

    #[test]
    fn a_full_window_thins_to_every_other_frame_and_keeps_its_span() {
        let mut w = DepthWindow::new(1, 1, 4);
        for t in 0..10u64 {
            w.push(frame(t, &[1.0 + f32::from(u8::try_from(t).unwrap())]));
        }
        assert!(w.held.len() <= 4, "{}", w.held.len());
        assert_eq!(w.thinned + w.held.len() as u64, 10);
        let (mut d, mut n) = ([0.0f32], [0u16]);
        let s = w.median_into(0, 100, &mut d, &mut n).unwrap();
        assert_eq!(s.last_nanos, 9, "the newest frame stays");
        assert!(
            s.first_nanos <= 4,
            "the window still reaches back: {}",
            s.first_nanos
        );
        let mut odd = DepthWindow::new(1, 1, 4);
        odd.push(TimedDepth {
            frame: DepthFrame {
                width: 2,
                ..frame(0, &[1.0, 1.0]).frame
            },
            device_ticks: 0,
        });
        assert_eq!((odd.wrong_size, odd.held.len()), (1, 0));
    }
}
