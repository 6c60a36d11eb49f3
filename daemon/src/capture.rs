//! The sweep loop: set focus, discard stale and settling frames, write each kept frame straight
//! into the loaned shared-memory sample through its write view, attach depth and ground truth,
//! publish.
//!
//! The rules of one slice (stale, settle, corrupt, give-up) are `focusd_core::capture`'s; the
//! loop only performs what they decide. It knows nothing of the configuration file: it gets
//! resolved [`SweepSettings`] and the header template with the camera facts.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use focusd_core::capture::{Discard, SliceCapture, Step, MAX_CONSECUTIVE_ERRORS};
use focusd_core::clock::monotonic_nanos;
use focusd_core::config::SweepMode;
use focusd_core::depth_sensor::Backoff;
use focusd_core::device::{Camera, CameraError, FrameMeta};
use focusd_core::sweep::{Direction, RollingWindow, SweepOrder};
use focusd_node::ipc::{termination_requested, Ipc};
use focusd_node::{systemd, RateLimiter, StatsPublisher};
use focusd_shm_schema::{SliceMeta, StackHeader, StackMut, FLAG_CHECKSUM, MAX_SLICES};
use iceoryx2::prelude::*;

use crate::depth::{DepthThread, DepthWindow};
use crate::publisher::StackPublisher;

/// Everything counted by the daemon; published on `{prefix}/stats/focusd`.
#[derive(Debug, Default, Clone)]
pub struct Counters {
    /// Frames delivered by the camera.
    pub frames_captured: u64,
    /// Frames discarded while the lens settled (stale buffers and settle frames).
    pub frames_discarded: u64,
    /// Of those, frames exposed before the focus change took effect (stale).
    pub frames_stale: u64,
    /// Frames the camera skipped (sequence gaps).
    pub frames_dropped: u64,
    /// Frames flagged corrupt and retaken.
    pub frames_corrupt: u64,
    /// Stacks sent.
    pub stacks_published: u64,
    /// Stacks that could not be loaned or sent.
    pub stacks_dropped: u64,
    /// Slices sent ahead of their stack (`{prefix}/slice`, sweep mode).
    pub slices_published: u64,
    /// Slices that could not be loaned or sent there (their stack still carries them).
    pub slices_dropped: u64,
    /// Stacks abandoned half-way (camera unplugged mid-sweep).
    pub stacks_aborted: u64,
    /// Camera reconnections.
    pub reconnects: u64,
    /// Transient camera errors.
    pub camera_errors: u64,
    /// Last sweep period, seconds.
    pub sweep_period_s: f64,
    /// Mean capture time per kept slice in the last sweep, seconds.
    pub capture_s_per_slice: f64,
    /// Time from sweep end to send, seconds.
    pub publish_s: f64,
    /// Sweep period over the ideal `N·(settle+1)/fps`.
    pub sweep_efficiency: f64,
    /// Sequence of the last stack sent.
    pub last_sequence: u64,
    /// Stacks sent without depth although a depth sensor is configured (no depth frame
    /// during their sweep: the sensor was gone or late), flagged `FLAG_DEPTH_MISSING`.
    pub stacks_without_depth: u64,
    /// Depth frames in the last stack's median.
    pub depth_frames_per_stack: u64,
    /// Time the last stack's depth median took, seconds.
    pub depth_median_s: f64,
}

/// What the sweep loop needs to know, resolved from the configuration once.
#[derive(Debug, Clone, PartialEq)]
pub struct SweepSettings {
    /// Focus positions of one stack, ascending (the planned sweep).
    pub positions: Vec<i32>,
    /// Order of the visits.
    pub direction: Direction,
    /// One stack per sweep, or a rolling window.
    pub mode: SweepMode,
    /// Frames discarded after each focus change, on top of stale ones.
    pub settle_frames: u32,
    /// Stop after this many stacks (0 = never).
    pub max_stacks: u64,
    /// Statistics period.
    pub stats_interval: Duration,
    /// The camera's frame rate (for the sweep efficiency).
    pub fps: f64,
}

/// How a capture attempt for one slice ended.
enum SliceOutcome {
    /// Frame metadata, frames discarded before it, focus value read back.
    Kept(FrameMeta, u32, i32),
    Disconnected(String),
    /// SIGTERM/SIGINT arrived while frames were being discarded.
    Terminated,
}

/// How one sweep into a stack ended.
enum SweepEnd {
    Complete,
    Aborted(String),
    Terminated,
}

/// The running capture loop and its state.
pub struct Capture<'a> {
    node: &'a Node<Ipc>,
    settings: SweepSettings,
    camera: Box<dyn Camera>,
    depth: Option<DepthThread>,
    depth_window: Option<DepthWindow>,
    publisher: StackPublisher,
    stats: StatsPublisher,
    template: StackHeader,
    counters: Counters,
    sequence: u64,
    metas: [SliceMeta; MAX_SLICES],
    error_log: RateLimiter,
    reconnect_log: RateLimiter,
}

impl std::fmt::Debug for Capture<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Capture")
            .field("settings", &self.settings)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl<'a> Capture<'a> {
    /// A capture loop for `settings`, publishing stacks that start from `template` (layout,
    /// camera facts and flags filled in).
    #[must_use]
    pub fn new(
        node: &'a Node<Ipc>,
        settings: SweepSettings,
        camera: Box<dyn Camera>,
        depth: Option<DepthThread>,
        publisher: StackPublisher,
        stats: StatsPublisher,
        template: &StackHeader,
    ) -> Self {
        let depth_window = depth.as_ref().map(|d| {
            let k = d.info.intrinsics;
            DepthWindow::new(k.width, k.height, d.max_frames_per_stack)
        });
        Self {
            node,
            settings,
            camera,
            depth,
            depth_window,
            publisher,
            stats,
            template: *template,
            counters: Counters::default(),
            sequence: 0,
            metas: [SliceMeta::default(); MAX_SLICES],
            error_log: RateLimiter::new(Duration::from_secs(5)),
            reconnect_log: RateLimiter::new(Duration::from_secs(10)),
        }
    }

    /// Counters so far.
    #[must_use]
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Captures one slice at `value` into `out`, discarding stale, settling and corrupt frames.
    fn capture_slice(&mut self, value: i32, out: &mut [u8]) -> Result<SliceOutcome> {
        let node = self.node;
        capture_slice(
            self.camera.as_mut(),
            self.settings.settle_frames,
            value,
            out,
            &mut self.counters,
            &mut self.error_log,
            &|| termination_requested(node),
        )
    }

    /// Closes and reopens the camera with backoff until it is back (or SIGTERM).
    /// Returns false when terminated.
    fn reconnect(&mut self, why: &str) -> bool {
        self.counters.stacks_aborted += 1;
        let logged = self.reconnect_log.allow();
        if let Some(suppressed) = logged {
            tracing::warn!(
                suppressed,
                reconnects = self.counters.reconnects,
                "camera lost ({why}); reopening with backoff until it is back"
            );
        }
        let mut backoff = Backoff::new();
        loop {
            systemd::watchdog();
            systemd::status(&format!("camera lost, reconnecting: {why}"));
            if focusd_node::ipc::wait(self.node, backoff.next_pause()).is_err() {
                return false;
            }
            match self.camera.reopen() {
                Ok(()) => {
                    self.counters.reconnects += 1;
                    if logged.is_some() {
                        tracing::info!("camera is back; resuming the sweep");
                    }
                    return true;
                }
                Err(e) => {
                    tracing::debug!("camera still absent: {e}");
                }
            }
        }
    }

    /// Moves every queued depth frame into the window.
    fn drain_depth(&mut self) {
        if let (Some(d), Some(w)) = (&self.depth, self.depth_window.as_mut()) {
            while let Ok(f) = d.rx.try_recv() {
                w.push(f);
            }
        }
    }

    fn stats_entries(&self) -> Vec<(&'static str, f64)> {
        #[expect(clippy::cast_precision_loss, reason = "counters stay far below 2^52")]
        let f = |v: u64| v as f64;
        let c = &self.counters;
        let mut e = vec![
            ("frames_captured", f(c.frames_captured)),
            ("frames_discarded", f(c.frames_discarded)),
            ("frames_stale", f(c.frames_stale)),
            ("frames_dropped", f(c.frames_dropped)),
            ("frames_corrupt", f(c.frames_corrupt)),
            ("stacks_published", f(c.stacks_published)),
            ("stacks_dropped", f(c.stacks_dropped)),
            ("slices_published", f(c.slices_published)),
            ("slices_dropped", f(c.slices_dropped)),
            ("stacks_aborted", f(c.stacks_aborted)),
            ("reconnects", f(c.reconnects)),
            ("camera_errors", f(c.camera_errors)),
            ("sweep_period_s", c.sweep_period_s),
            (
                "stack_rate_hz",
                if c.sweep_period_s > 0.0 {
                    1.0 / c.sweep_period_s
                } else {
                    0.0
                },
            ),
            ("capture_s_per_slice", c.capture_s_per_slice),
            ("publish_s", c.publish_s),
            ("sweep_efficiency", c.sweep_efficiency),
            ("last_sequence", f(c.last_sequence)),
            ("slices", f(self.settings.positions.len() as u64)),
        ];
        if let (Some(d), Some(w)) = (&self.depth, &self.depth_window) {
            use std::sync::atomic::Ordering::Relaxed;
            let dc = &d.counters;
            e.push(("depth_frames", f(dc.frames.load(Relaxed))));
            e.push(("depth_dropped", f(dc.dropped.load(Relaxed))));
            e.push(("depth_device_dropped", f(dc.device_dropped.load(Relaxed))));
            e.push(("depth_errors", f(dc.errors.load(Relaxed))));
            e.push(("depth_reconnects", f(dc.reconnects.load(Relaxed))));
            e.push(("depth_connected", f(dc.connected.load(Relaxed))));
            e.push(("depth_frames_per_stack", f(c.depth_frames_per_stack)));
            e.push(("depth_median_s", c.depth_median_s));
            e.push(("depth_frames_unpaired", f(w.unpaired)));
            e.push(("depth_frames_thinned", f(w.thinned)));
            e.push(("depth_frames_wrong_size", f(w.wrong_size)));
            e.push(("stacks_without_depth", f(c.stacks_without_depth)));
        }
        e
    }

    fn report(&self) {
        let e = self.stats_entries();
        if let Err(err) = self.stats.publish(&e) {
            tracing::warn!("{err}");
        }
        let c = &self.counters;
        let rate = if c.sweep_period_s > 0.0 {
            1.0 / c.sweep_period_s
        } else {
            0.0
        };
        let line = format!(
            "stacks={} rate={rate:.2}/s frames={} dropped={} discarded={} corrupt={} stacks_dropped={} reconnects={} efficiency={:.3}",
            c.stacks_published,
            c.frames_captured,
            c.frames_dropped,
            c.frames_discarded,
            c.frames_corrupt,
            c.stacks_dropped,
            c.reconnects,
            c.sweep_efficiency,
        );
        tracing::info!("{line}");
        systemd::status(&line);
    }

    fn warn_dropped(&mut self, e: &anyhow::Error) {
        self.counters.stacks_dropped += 1;
        if let Some(suppressed) = self.error_log.allow() {
            tracing::warn!(suppressed, "{e:#}");
        }
    }

    /// Runs until SIGTERM/SIGINT or `sweep.max-stacks`.
    ///
    /// # Errors
    /// On a failure retrying cannot fix.
    pub fn run(&mut self) -> Result<()> {
        let result = match self.settings.mode {
            SweepMode::Sweep => self.run_sweeps(),
            SweepMode::Rolling => self.run_rolling(),
        };
        self.report();
        result
    }

    /// Sweep mode: one loaned sample per sweep, every slice written straight into it.
    fn run_sweeps(&mut self) -> Result<()> {
        let mut order = SweepOrder::new(self.settings.positions.len(), self.settings.direction);
        let mut last_stats = Instant::now();
        while !termination_requested(self.node) {
            let mut sample = match self.publisher.loan_zeroed() {
                Ok(s) => s,
                Err(e) => {
                    self.warn_dropped(&e);
                    if focusd_node::ipc::wait(self.node, Duration::from_millis(20)).is_err() {
                        break;
                    }
                    continue;
                }
            };
            let mut header = self.template;
            let t_sent = Instant::now();
            let end = {
                let mut stack = StackMut::new(&mut header, sample.payload_mut())
                    .context("internal: the stack layout does not fit its sample")?;
                let sweep_start = monotonic_nanos();
                self.drain_depth();
                if let Some(w) = self.depth_window.as_mut() {
                    w.forget_before(sweep_start);
                }
                let end = self.sweep(&mut order, &mut stack, &mut last_stats, None)?;
                if matches!(end, SweepEnd::Complete) {
                    self.finish(&mut stack, sweep_start);
                }
                end
            };
            match end {
                SweepEnd::Complete => {
                    *sample.user_header_mut() = header;
                    self.send(sample, &header, t_sent);
                    if self.done() {
                        break;
                    }
                }
                SweepEnd::Aborted(why) => {
                    drop(sample);
                    if !self.reconnect(&why) {
                        break;
                    }
                }
                SweepEnd::Terminated => break,
            }
        }
        Ok(())
    }

    /// Rolling mode: the latest slice of every position in a private buffer with the stack's
    /// layout, copied into a fresh sample after every new slice once all are filled.
    fn run_rolling(&mut self) -> Result<()> {
        let n = self.settings.positions.len();
        let mut order = SweepOrder::new(n, self.settings.direction);
        let mut last_stats = Instant::now();
        let mut ring = vec![0u8; self.publisher.payload_len()];
        let mut ring_header = self.template;
        let mut window = RollingWindow::new(n);
        let mut ring_stack = StackMut::new(&mut ring_header, &mut ring)
            .context("internal: the stack layout does not fit the rolling buffer")?;
        while !termination_requested(self.node) {
            match self.sweep(
                &mut order,
                &mut ring_stack,
                &mut last_stats,
                Some(&mut window),
            )? {
                SweepEnd::Complete => {
                    if self.done() {
                        break;
                    }
                }
                SweepEnd::Aborted(why) => {
                    if !self.reconnect(&why) {
                        break;
                    }
                }
                SweepEnd::Terminated => break,
            }
        }
        Ok(())
    }

    /// One sweep over every position into `stack`; in rolling mode (`window`) a stack is
    /// published after every slice once the window is full.
    fn sweep(
        &mut self,
        order: &mut SweepOrder,
        stack: &mut StackMut<'_>,
        last_stats: &mut Instant,
        mut window: Option<&mut RollingWindow>,
    ) -> Result<SweepEnd> {
        let n = self.settings.positions.len();
        let n_f64 = f64::from(u32::try_from(n).unwrap_or(u32::MAX));
        let ideal_s = n_f64 * f64::from(self.settings.settle_frames + 1) / self.settings.fps;
        let t0 = Instant::now();
        let sweep_start = monotonic_nanos();
        let mut capture_s = 0.0;
        for _ in 0..n {
            let (idx, _) = order.next_index();
            let value = self.settings.positions[idx];
            let t_slice = Instant::now();
            let out = stack
                .slice_mut(idx)
                .context("internal: a sweep position outside the stack")?;
            let outcome = self.capture_slice(value, out)?;
            capture_s += t_slice.elapsed().as_secs_f64();
            match outcome {
                SliceOutcome::Kept(meta, discarded, readback) => {
                    self.metas[idx] = SliceMeta {
                        focus_requested: value,
                        focus_readback: readback,
                        exposure_micros: meta.exposure_micros,
                        frames_discarded: discarded,
                        timestamp_nanos: meta.timestamp_nanos,
                        camera_sequence: meta.sequence,
                    };
                    if let Some(w) = window.as_deref_mut() {
                        w.update(idx, meta.timestamp_nanos);
                    } else {
                        self.send_slice(stack, idx, sweep_start);
                    }
                }
                SliceOutcome::Terminated => return Ok(SweepEnd::Terminated),
                SliceOutcome::Disconnected(why) => return Ok(SweepEnd::Aborted(why)),
            }
            self.drain_depth();
            systemd::watchdog();
            if last_stats.elapsed() >= self.settings.stats_interval {
                self.report();
                *last_stats = Instant::now();
            }
            if let Some(w) = window.as_deref_mut() {
                if w.complete() {
                    let start = w.oldest_nanos().unwrap_or(sweep_start);
                    self.publish_rolling(stack, start);
                    // No later rolling stack starts before this one's oldest slice.
                    if let Some(w) = self.depth_window.as_mut() {
                        w.forget_before(start);
                    }
                    if self.done() {
                        return Ok(SweepEnd::Complete);
                    }
                }
            }
            if termination_requested(self.node) {
                return Ok(SweepEnd::Terminated);
            }
        }
        let period = t0.elapsed().as_secs_f64();
        self.counters.sweep_period_s = period;
        self.counters.capture_s_per_slice = capture_s / n_f64;
        self.counters.sweep_efficiency = if ideal_s > 0.0 { period / ideal_s } else { 0.0 };
        Ok(SweepEnd::Complete)
    }

    /// Sends slice `idx` of the sweep in progress on the slice service (when the daemon
    /// publishes slices), counting a failure.
    fn send_slice(&mut self, stack: &mut StackMut<'_>, idx: usize, sweep_start: u64) {
        let Some(pixels) = stack.slice_mut(idx) else {
            return;
        };
        match self
            .publisher
            .send_slice(pixels, self.metas[idx], sweep_start)
        {
            Ok(true) => self.counters.slices_published += 1,
            Ok(false) => {}
            Err(e) => {
                self.counters.slices_dropped += 1;
                if let Some(suppressed) = self.error_log.allow() {
                    tracing::warn!(suppressed, "{e:#}; its stack still carries it");
                }
            }
        }
    }

    fn done(&self) -> bool {
        self.settings.max_stacks > 0 && self.counters.stacks_published >= self.settings.max_stacks
    }

    /// Fills the header's per-stack fields and the depth and ground-truth blocks, then the
    /// checksum.
    fn finish(&mut self, stack: &mut StackMut<'_>, sweep_start: u64) {
        let n = self.settings.positions.len();
        let h = stack.header_mut();
        h.sequence = self.sequence;
        h.sweep_start_nanos = sweep_start;
        h.sweep_end_nanos = self.metas[..n]
            .iter()
            .map(|m| m.timestamp_nanos)
            .max()
            .unwrap_or(sweep_start);
        h.slice_meta = self.metas;
        h.frames_dropped_total = self.counters.frames_dropped;
        h.stacks_dropped_total = self.counters.stacks_dropped;
        let sweep_end = h.sweep_end_nanos;
        self.drain_depth();
        if let Some(w) = self.depth_window.as_mut() {
            let t = Instant::now();
            let span = stack
                .depth_mut()
                .and_then(|(depth, valid)| w.median_into(sweep_start, sweep_end, depth, valid));
            self.counters.depth_median_s = t.elapsed().as_secs_f64();
            if let Some(s) = span {
                let m = &mut stack.header_mut().depth_meta;
                m.frames_aggregated = s.frames;
                m.first_timestamp_nanos = s.first_nanos;
                m.last_timestamp_nanos = s.last_nanos;
                m.first_device_ticks = s.first_device_ticks;
                m.last_device_ticks = s.last_device_ticks;
                self.counters.depth_frames_per_stack = u64::from(s.frames);
            } else {
                stack.mark_depth_missing();
                self.counters.stacks_without_depth += 1;
                self.counters.depth_frames_per_stack = 0;
            }
        }
        if let (Some(gt), Some(out)) = (
            self.camera.ground_truth_depth_m(),
            stack.ground_truth_m_mut(),
        ) {
            // Both are width × height of the same camera; a mismatch leaves zeros (invalid).
            if out.len() == gt.len() {
                out.copy_from_slice(gt);
            }
        }
        if stack.header().flags & FLAG_CHECKSUM != 0 {
            let crc = crc32fast::hash(stack.payload());
            stack.header_mut().payload_crc32 = crc;
        }
        stack.header_mut().publish_nanos = monotonic_nanos();
    }

    fn publish_rolling(&mut self, ring: &StackMut<'_>, sweep_start: u64) {
        let t = Instant::now();
        let mut sample = match self.publisher.loan_from(ring.payload()) {
            Ok(s) => s,
            Err(e) => {
                self.warn_dropped(&e);
                return;
            }
        };
        let mut header = self.template;
        match StackMut::new(&mut header, sample.payload_mut()) {
            Ok(mut stack) => self.finish(&mut stack, sweep_start),
            Err(e) => {
                self.warn_dropped(&anyhow::Error::new(e).context("internal: rolling stack"));
                return;
            }
        }
        *sample.user_header_mut() = header;
        self.send(sample, &header, t);
    }

    fn send(
        &mut self,
        sample: iceoryx2::sample_mut::SampleMut<Ipc, [u8], StackHeader>,
        h: &StackHeader,
        t: Instant,
    ) {
        match self.publisher.send(sample) {
            Ok(_) => {
                self.counters.stacks_published += 1;
                self.counters.last_sequence = h.sequence;
                self.counters.publish_s = t.elapsed().as_secs_f64();
                if h.flags & FLAG_CHECKSUM != 0 {
                    tracing::info!(
                        sequence = h.sequence,
                        crc32 = format!("{:08x}", h.payload_crc32),
                        "published stack"
                    );
                } else {
                    tracing::debug!(sequence = h.sequence, "published stack");
                }
            }
            Err(e) => self.warn_dropped(&e),
        }
        self.sequence += 1;
    }
}

/// Captures one slice at `value` into `out`: sets the focus, then reads frames until
/// [`SliceCapture`] keeps one, counting every frame it discards.
fn capture_slice(
    camera: &mut dyn Camera,
    settle_frames: u32,
    value: i32,
    out: &mut [u8],
    counters: &mut Counters,
    error_log: &mut RateLimiter,
    terminated: &dyn Fn() -> bool,
) -> Result<SliceOutcome> {
    let readback = match camera.set_sweep_control(value) {
        Ok(v) => v,
        Err(CameraError::Disconnected(e)) => return Ok(SliceOutcome::Disconnected(e)),
        Err(e) => return Err(e).context("cannot set the sweep control"),
    };
    let mut slice = SliceCapture::new(settle_frames);
    loop {
        let step = match camera.next_frame(out) {
            Ok(meta) => {
                counters.frames_captured += 1;
                counters.frames_dropped += u64::from(meta.dropped_before);
                match slice.on_frame(&meta) {
                    Step::Keep => {
                        return Ok(SliceOutcome::Kept(meta, slice.discarded(), readback));
                    }
                    step => step,
                }
            }
            Err(CameraError::Disconnected(e)) => return Ok(SliceOutcome::Disconnected(e)),
            Err(e) => {
                counters.camera_errors += 1;
                if let Some(suppressed) = error_log.allow() {
                    tracing::warn!(suppressed, "camera frame failed, retrying: {e}");
                }
                match slice.on_error() {
                    Step::Reconnect => {
                        return Ok(SliceOutcome::Disconnected(format!(
                            "{MAX_CONSECUTIVE_ERRORS} consecutive frame errors, last: {e}"
                        )));
                    }
                    step => step,
                }
            }
        };
        match step {
            Step::Discard(Discard::Corrupt) => counters.frames_corrupt += 1,
            Step::Discard(Discard::Stale) => {
                counters.frames_stale += 1;
                counters.frames_discarded += 1;
            }
            Step::Discard(Discard::Settling) => counters.frames_discarded += 1,
            Step::Retry | Step::Keep | Step::Reconnect => {}
        }
        if terminated() {
            return Ok(SliceOutcome::Terminated);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use focusd_core::device::{CameraInfo, ControlRange};

    /// A webcam with the timing of a UVC camera: a control transfer takes milliseconds, and the
    /// sensor keeps exposing meanwhile. Like the V4L2 backend, it converts only frames that
    /// started after the control change returned, and reports the others as stale.
    struct SlowControlCamera {
        /// Frames whose exposure starts this long after the control request was issued.
        frame_offsets_nanos: Vec<u64>,
        /// How long the control transfer takes.
        control_nanos: u64,
        request_nanos: u64,
        changed_nanos: u64,
        next: usize,
    }

    impl Camera for SlowControlCamera {
        fn info(&self) -> CameraInfo {
            CameraInfo {
                description: "slow-control test camera".into(),
                width: 4,
                height: 2,
                fps: 30.0,
                sweep_control: ControlRange {
                    min: 0,
                    max: 250,
                    step: 5,
                    default: 0,
                },
                intrinsics: None,
                lens: None,
                breathing_per_control: None,
            }
        }

        fn set_sweep_control(&mut self, value: i32) -> Result<i32, CameraError> {
            self.request_nanos = monotonic_nanos();
            std::thread::sleep(Duration::from_nanos(self.control_nanos));
            self.changed_nanos = monotonic_nanos();
            Ok(value)
        }

        fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, CameraError> {
            let start = self.request_nanos + self.frame_offsets_nanos[self.next];
            self.next += 1;
            let stale = start < self.changed_nanos;
            if !stale {
                out.fill(200);
            }
            Ok(FrameMeta {
                timestamp_nanos: start,
                sequence: self.next as u64,
                stale,
                ..FrameMeta::default()
            })
        }

        fn reopen(&mut self) -> Result<(), CameraError> {
            Ok(())
        }
    }

    #[test]
    fn a_frame_exposed_during_the_control_change_is_never_published_unconverted() {
        // The first frame starts 2 ms into a 10 ms control transfer, the next one a frame later.
        let mut cam = SlowControlCamera {
            frame_offsets_nanos: vec![2_000_000, 35_000_000],
            control_nanos: 10_000_000,
            request_nanos: 0,
            changed_nanos: 0,
            next: 0,
        };
        let mut out = [0u8; 4 * 2 * 3];
        let mut counters = Counters::default();
        let mut log = RateLimiter::new(Duration::from_secs(5));
        let outcome = capture_slice(&mut cam, 0, 100, &mut out, &mut counters, &mut log, &|| {
            false
        })
        .unwrap();
        let SliceOutcome::Kept(meta, discarded, readback) = outcome else {
            panic!("the camera did not disconnect");
        };
        assert_eq!(readback, 100);
        assert!(
            out.iter().all(|&b| b == 200),
            "the kept frame (sequence {}) was never converted: {out:?}",
            meta.sequence
        );
        assert_eq!((meta.sequence, discarded), (2, 1));
        assert_eq!((counters.frames_stale, counters.frames_discarded), (1, 1));
    }
}
