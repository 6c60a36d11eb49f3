//! The sweep loop: set focus, discard stale and settling frames, write each kept frame straight
//! into the loaned shared-memory sample, attach depth and ground truth, publish.

use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use focusd_core::capture::{Discard, SliceCapture, Step, MAX_CONSECUTIVE_ERRORS};
use focusd_core::config::{Config, SweepMode};
use focusd_core::device::{Camera, CameraError, FrameMeta};
use focusd_core::sweep::{plan_positions, RollingWindow, SweepOrder};
use focusd_node::convert::{intrinsics_to_schema, lens_to_schema, transform_to_schema};
use focusd_node::ipc::{now_nanos, termination_requested, Ipc};
use focusd_node::{systemd, RateLimiter, StatsPublisher};
use focusd_shm_schema::{
    SliceMeta, StackHeader, StackLayout, FLAG_CHECKSUM, FLAG_INTRINSICS, FLAG_LENS, FLAG_ROLLING,
};
use iceoryx2::prelude::*;

use crate::depth::{DepthAggregator, DepthThread};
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
}

/// How a capture attempt for one slice ended.
enum SliceOutcome {
    /// Frame metadata, frames discarded before it, focus value read back.
    Kept(FrameMeta, u32, i32),
    Disconnected(String),
    /// SIGTERM/SIGINT arrived while frames were being discarded.
    Terminated,
}

/// The running capture loop and its state.
pub struct Capture<'a> {
    cfg: &'a Config,
    node: &'a Node<Ipc>,
    camera: Box<dyn Camera>,
    depth: Option<DepthThread>,
    publisher: StackPublisher,
    stats: StatsPublisher,
    layout: StackLayout,
    positions: Vec<i32>,
    template: StackHeader,
    counters: Counters,
    sequence: u64,
    error_log: RateLimiter,
}

impl std::fmt::Debug for Capture<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Capture")
            .field("positions", &self.positions)
            .field("counters", &self.counters)
            .finish_non_exhaustive()
    }
}

impl<'a> Capture<'a> {
    /// Plans the sweep and prepares the header template.
    ///
    /// # Errors
    /// When the sweep cannot be planned on this camera's control.
    pub fn new(
        cfg: &'a Config,
        node: &'a Node<Ipc>,
        camera: Box<dyn Camera>,
        depth: Option<DepthThread>,
        publisher: StackPublisher,
        stats: StatsPublisher,
        layout: StackLayout,
    ) -> Result<Self> {
        let info = camera.info();
        let positions = plan_positions(info.sweep_control, cfg.sweep.slices, &cfg.sweep.values)
            .with_context(|| format!("cannot plan the sweep on camera {}", info.description))?;
        let mut template = StackHeader::default();
        layout.write_into(&mut template).context("stack layout")?;
        if let Some(k) = &info.intrinsics {
            template.intrinsics = intrinsics_to_schema(k);
            template.flags |= FLAG_INTRINSICS;
        }
        if let Some(m) = camera.lens_model() {
            template.lens = lens_to_schema(&m);
            template.flags |= FLAG_LENS;
        }
        if let Some(d) = &depth {
            template.depth_meta.ir_intrinsics = intrinsics_to_schema(&d.info.intrinsics);
            template.depth_meta.webcam_from_kinect =
                transform_to_schema(&d.info.webcam_from_kinect);
        }
        if cfg.sweep.mode == SweepMode::Rolling {
            template.flags |= FLAG_ROLLING;
        }
        if cfg.publish.checksum {
            template.flags |= FLAG_CHECKSUM;
        }
        Ok(Self {
            cfg,
            node,
            camera,
            depth,
            publisher,
            stats,
            layout,
            positions,
            template,
            counters: Counters::default(),
            sequence: 0,
            error_log: RateLimiter::new(Duration::from_secs(5)),
        })
    }

    /// Focus positions of one stack, ascending.
    #[must_use]
    pub fn positions(&self) -> &[i32] {
        &self.positions
    }

    /// Counters so far.
    #[must_use]
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    fn slice_bytes(&self) -> usize {
        usize::try_from(self.layout.slice_bytes()).unwrap_or(0)
    }

    /// Captures one slice at `value` into `out`, discarding stale, settling and corrupt frames.
    fn capture_slice(&mut self, value: i32, out: &mut [u8]) -> Result<SliceOutcome> {
        let node = self.node;
        capture_slice(
            self.camera.as_mut(),
            self.cfg.sweep.settle_frames,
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
        tracing::warn!("camera lost ({why}); reopening with backoff until it is back");
        let mut backoff = Duration::from_millis(100);
        loop {
            systemd::watchdog();
            systemd::status(&format!("camera lost, reconnecting: {why}"));
            if self.node.wait(backoff).is_err() {
                return false;
            }
            match self.camera.reopen() {
                Ok(()) => {
                    self.counters.reconnects += 1;
                    tracing::info!("camera is back; resuming the sweep");
                    return true;
                }
                Err(e) => {
                    tracing::debug!("camera still absent: {e}");
                    backoff = (backoff * 2).min(Duration::from_secs(5));
                }
            }
        }
    }

    fn drain_depth(&self, agg: &mut Option<DepthAggregator>) {
        if let (Some(d), Some(a)) = (&self.depth, agg.as_mut()) {
            while let Ok(f) = d.rx.try_recv() {
                a.add(f);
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
            ("slices", f(self.positions.len() as u64)),
        ];
        if let Some(d) = &self.depth {
            use std::sync::atomic::Ordering::Relaxed;
            e.push(("depth_frames", f(d.counters.frames.load(Relaxed))));
            e.push(("depth_dropped", f(d.counters.dropped.load(Relaxed))));
            e.push(("depth_errors", f(d.counters.errors.load(Relaxed))));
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

    /// Runs until SIGTERM/SIGINT or `sweep.max-stacks`.
    ///
    /// # Errors
    /// On a failure retrying cannot fix.
    #[expect(
        clippy::too_many_lines,
        reason = "the sweep loop reads best in one piece: loan, capture N slices, send"
    )]
    pub fn run(&mut self) -> Result<()> {
        let n = self.positions.len();
        let n_f64 = f64::from(u32::try_from(n).unwrap_or(u32::MAX));
        let slice_bytes = self.slice_bytes();
        let info = self.camera.info();
        let mut order = SweepOrder::new(n, self.cfg.sweep.direction.into());
        let mut agg = self
            .depth
            .as_ref()
            .map(|d| DepthAggregator::new(d.info.intrinsics.width, d.info.intrinsics.height));
        let rolling = self.cfg.sweep.mode == SweepMode::Rolling;
        let mut window = RollingWindow::new(n);
        let mut ring = if rolling {
            vec![0u8; self.publisher.payload_len()]
        } else {
            Vec::new()
        };
        let mut metas = [SliceMeta::default(); focusd_shm_schema::MAX_SLICES];
        let stats_every = Duration::from_millis(self.cfg.publish.stats_interval_ms);
        let mut last_stats = Instant::now();
        let ideal_s = n_f64 * f64::from(self.cfg.sweep.settle_frames + 1) / info.fps;
        'sweeps: loop {
            if termination_requested(self.node) {
                break;
            }
            let mut sample = if rolling {
                None
            } else {
                match self.publisher.loan_zeroed() {
                    Ok(s) => Some(s),
                    Err(e) => {
                        self.counters.stacks_dropped += 1;
                        if let Some(suppressed) = self.error_log.allow() {
                            tracing::warn!(suppressed, "{e:#}");
                        }
                        if self.node.wait(Duration::from_millis(20)).is_err() {
                            break;
                        }
                        continue;
                    }
                }
            };
            if let Some(a) = agg.as_mut() {
                if !rolling {
                    a.reset();
                }
            }
            let sweep_start = now_nanos();
            let t0 = Instant::now();
            let mut capture_s = 0.0;
            for _ in 0..n {
                let (idx, _) = order.next_index();
                let value = self.positions[idx];
                let t_slice = Instant::now();
                let outcome = {
                    let range = idx * slice_bytes..(idx + 1) * slice_bytes;
                    let out: &mut [u8] = match sample.as_mut() {
                        Some(s) => &mut s.payload_mut()[range],
                        None => &mut ring[range],
                    };
                    self.capture_slice(value, out)?
                };
                capture_s += t_slice.elapsed().as_secs_f64();
                match outcome {
                    SliceOutcome::Kept(meta, discarded, readback) => {
                        metas[idx] = SliceMeta {
                            focus_requested: value,
                            focus_readback: readback,
                            exposure_micros: meta.exposure_micros,
                            frames_discarded: discarded,
                            timestamp_nanos: meta.timestamp_nanos,
                            camera_sequence: meta.sequence,
                        };
                        window.update(idx, meta.timestamp_nanos);
                    }
                    SliceOutcome::Terminated => break 'sweeps,
                    SliceOutcome::Disconnected(why) => {
                        self.counters.stacks_aborted += 1;
                        drop(sample.take());
                        if !self.reconnect(&why) {
                            break 'sweeps;
                        }
                        continue 'sweeps;
                    }
                }
                self.drain_depth(&mut agg);
                systemd::watchdog();
                if last_stats.elapsed() >= stats_every {
                    self.report();
                    last_stats = Instant::now();
                }
                if rolling && window.complete() {
                    let start = window.oldest_nanos().unwrap_or(sweep_start);
                    self.publish_rolling(&ring, &metas, start, agg.as_ref());
                    if self.done() {
                        break 'sweeps;
                    }
                }
                if termination_requested(self.node) {
                    break 'sweeps;
                }
            }
            let period = t0.elapsed().as_secs_f64();
            self.counters.sweep_period_s = period;
            self.counters.capture_s_per_slice = capture_s / n_f64;
            self.counters.sweep_efficiency = if ideal_s > 0.0 { period / ideal_s } else { 0.0 };
            if let Some(s) = sample.take() {
                self.finish_and_send(s, &metas, sweep_start, agg.as_ref());
                if self.done() {
                    break;
                }
            }
        }
        self.report();
        Ok(())
    }

    fn done(&self) -> bool {
        self.cfg.sweep.max_stacks > 0 && self.counters.stacks_published >= self.cfg.sweep.max_stacks
    }

    fn fill_header(
        &self,
        h: &mut StackHeader,
        metas: &[SliceMeta; focusd_shm_schema::MAX_SLICES],
        sweep_start: u64,
        payload: &mut [u8],
        agg: Option<&DepthAggregator>,
    ) {
        *h = self.template;
        h.sequence = self.sequence;
        h.sweep_start_nanos = sweep_start;
        h.sweep_end_nanos = metas[..self.positions.len()]
            .iter()
            .map(|m| m.timestamp_nanos)
            .max()
            .unwrap_or(sweep_start);
        h.slice_meta = *metas;
        h.frames_dropped_total = self.counters.frames_dropped;
        h.stacks_dropped_total = self.counters.stacks_dropped;
        if let Some(a) = agg {
            let r = h.depth;
            let block = &mut payload[usize::try_from(r.offset).unwrap_or(0)
                ..usize::try_from(r.offset + r.length).unwrap_or(0)];
            if let Ok(out) = bytemuck_f32(block) {
                if let Some((frames, first, last)) = a.write_mean(out) {
                    h.depth_meta.frames_aggregated = frames;
                    h.depth_meta.first_timestamp_nanos = first;
                    h.depth_meta.last_timestamp_nanos = last;
                }
            }
        }
        if let Some(gt) = self.camera.ground_truth_depth_m() {
            let r = h.ground_truth;
            if r.length != 0 {
                let block = &mut payload[usize::try_from(r.offset).unwrap_or(0)
                    ..usize::try_from(r.offset + r.length).unwrap_or(0)];
                if let Ok(out) = bytemuck_f32(block) {
                    if out.len() == gt.len() {
                        out.copy_from_slice(gt);
                    }
                }
            }
        }
        if h.flags & FLAG_CHECKSUM != 0 {
            h.payload_crc32 = crc32fast::hash(payload);
        }
        h.publish_nanos = now_nanos();
    }

    fn finish_and_send(
        &mut self,
        mut sample: iceoryx2::sample_mut::SampleMut<Ipc, [u8], StackHeader>,
        metas: &[SliceMeta; focusd_shm_schema::MAX_SLICES],
        sweep_start: u64,
        agg: Option<&DepthAggregator>,
    ) {
        let t = Instant::now();
        let mut h = StackHeader::default();
        self.fill_header(&mut h, metas, sweep_start, sample.payload_mut(), agg);
        *sample.user_header_mut() = h;
        self.send(sample, &h, t);
    }

    fn publish_rolling(
        &mut self,
        ring: &[u8],
        metas: &[SliceMeta; focusd_shm_schema::MAX_SLICES],
        sweep_start: u64,
        agg: Option<&DepthAggregator>,
    ) {
        let t = Instant::now();
        let mut sample = match self.publisher.loan_from(ring) {
            Ok(s) => s,
            Err(e) => {
                self.counters.stacks_dropped += 1;
                if let Some(suppressed) = self.error_log.allow() {
                    tracing::warn!(suppressed, "{e:#}");
                }
                return;
            }
        };
        let mut h = StackHeader::default();
        self.fill_header(&mut h, metas, sweep_start, sample.payload_mut(), agg);
        *sample.user_header_mut() = h;
        self.send(sample, &h, t);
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
            Err(e) => {
                self.counters.stacks_dropped += 1;
                if let Some(suppressed) = self.error_log.allow() {
                    tracing::warn!(suppressed, "{e:#}");
                }
            }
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

fn bytemuck_f32(bytes: &mut [u8]) -> Result<&mut [f32], bytemuck::PodCastError> {
    bytemuck::try_cast_slice_mut(bytes)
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
            }
        }

        fn set_sweep_control(&mut self, value: i32) -> Result<i32, CameraError> {
            self.request_nanos = now_nanos();
            std::thread::sleep(Duration::from_nanos(self.control_nanos));
            self.changed_nanos = now_nanos();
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
