//! The consumer loop: stacks in, depth maps and obstacle scans out, statistics beside.

use std::time::Duration;

use anyhow::anyhow;
use focusd_core::clock::monotonic_nanos;
use focusd_core::config::Config;
use focusd_core::depthmap::{score, ObstacleBands, ObstacleScanner, Score};
use focusd_core::optics::LensModel;
use focusd_dff::{ChangedStats, DepthFromFocus, DffParams, DffStats};
use focusd_node::ipc::{check_shm_room, reserve_segments, IpcNode};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{
    consume, DepthPublisher, RateLimiter, ReceivedStack, StackConsumer, StackSubscriber,
    StatsPublisher, TruthScores,
};
use focusd_shm_schema::{DepthLayout, ServiceNames, StackView, DEPTH_FLAG_FAR_BOUND};

use crate::common;

/// What depth from focus made of one stack.
type Computed = Result<(DffStats, ChangedStats), focusd_dff::DffError>;

/// Depth workspace and publisher for one stack geometry.
struct Pipeline {
    width: u32,
    height: u32,
    dff: DepthFromFocus,
    publisher: DepthPublisher,
    /// Per slice of the last computed stack: its frame's camera sequence and timestamp. A
    /// rolling stack repeats all but one, whose focus measures `dff` keeps.
    last_frames: Vec<(u64, u64)>,
}

impl Pipeline {
    /// Which slices of `view` hold other frames than the last computed stack's.
    fn changed(&self, view: &StackView<'_>) -> (Vec<bool>, Vec<(u64, u64)>) {
        let frames: Vec<(u64, u64)> = view
            .slice_meta()
            .iter()
            .map(|m| (m.camera_sequence, m.timestamp_nanos))
            .collect();
        let changed = frames
            .iter()
            .enumerate()
            .map(|(i, f)| self.last_frames.get(i) != Some(f))
            .collect();
        (changed, frames)
    }
}

/// Running totals published as statistics.
#[derive(Debug, Default)]
struct Totals {
    processed: u64,
    skipped: u64,
    geometry_changes: u64,
    compute_ms: f64,
    latency_ms: f64,
    coverage: f64,
    /// Pixels of the last stack marked farther than its far bound, as a fraction.
    farther: f64,
    /// The last stack's noise estimate, luma grey levels (NaN when not estimated).
    noise_sigma_dn: f64,
    /// Slices whose focus measure the last stack needed (the others were kept from the
    /// stack before: a rolling stack brings one new slice).
    slices_measured: usize,
    truth: TruthScores,
}

impl Totals {
    fn record(
        &mut self,
        compute_nanos: u64,
        latency_nanos: u64,
        (stats, noise_sigma): (&DffStats, Option<f32>),
        gt: Option<Score>,
    ) {
        self.processed += 1;
        #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
        {
            self.farther = stats.farther as f64 / stats.pixels.max(1) as f64;
        }
        self.noise_sigma_dn = noise_sigma.map_or(f64::NAN, f64::from);
        let coverage = stats.coverage();
        #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
        {
            self.compute_ms = compute_nanos as f64 / 1e6;
            self.latency_ms = latency_nanos as f64 / 1e6;
        }
        self.coverage = coverage;
        if let Some(g) = gt {
            self.truth.record(&g);
        }
    }
}

struct Warnings {
    no_lens: RateLimiter,
    extrapolated: RateLimiter,
    bad_stack: RateLimiter,
    publish: RateLimiter,
    bands: RateLimiter,
}

/// The consumer process.
struct Consumer<'a> {
    cfg: &'a Config,
    method: &'a str,
    node: &'a IpcNode,
    names: ServiceNames,
    pipeline: Option<Pipeline>,
    scanner: ObstacleScanner,
    totals: Totals,
    warn: Warnings,
    last_breathing: Option<f64>,
}

/// Publishes a stack's obstacle scan, warning (rate-limited) when its bands were clamped to
/// the image or the send failed.
fn send_obstacles(
    publisher: &DepthPublisher,
    warn: &mut Warnings,
    seq: u64,
    bands_wanted: u32,
    width: u32,
    b: &ObstacleBands,
) {
    if b.clamped {
        warn_limited(
            &mut warn.bands,
            seq,
            &format!(
                "obstacles.bands = {bands_wanted} is more than a {width}-pixel-wide stack has \
                 columns; publishing {} bands",
                b.nearest_m.len()
            ),
        );
    }
    if let Err(e) = publisher.publish_obstacles(seq, b) {
        warn_limited(&mut warn.publish, seq, &e);
    }
}

fn warn_limited(limiter: &mut RateLimiter, seq: u64, e: &dyn std::fmt::Display) {
    if let Some(suppressed) = limiter.allow() {
        tracing::warn!(sequence = seq, suppressed, "{e}");
    }
}

/// Counts a stack that was not processed and says why (rate-limited): nothing is dropped
/// silently.
fn skip(totals: &mut Totals, limiter: &mut RateLimiter, seq: u64, why: &dyn std::fmt::Display) {
    totals.skipped += 1;
    warn_limited(limiter, seq, why);
}

impl Consumer<'_> {
    /// Makes `self.pipeline` the depth workspace for `width × height`; `Ok(false)` (warned)
    /// when the algorithm cannot run at that size, an error only when the depth service cannot
    /// be created.
    fn ensure_pipeline(&mut self, width: u32, height: u32) -> Result<bool, Failure> {
        let stale = self
            .pipeline
            .as_ref()
            .is_some_and(|p| (p.width, p.height) != (width, height));
        if stale {
            self.totals.geometry_changes += 1;
            tracing::warn!(
                width,
                height,
                "the stack size changed; recreating the depth service"
            );
            // The old publisher must go first: the service admits one publisher.
            self.pipeline = None;
        }
        if self.pipeline.is_none() {
            let dff =
                match DepthFromFocus::new(width, height, DffParams::from_config(&self.cfg.dff)) {
                    Ok(d) => d,
                    Err(e) => {
                        warn_limited(
                            &mut self.warn.bad_stack,
                            0,
                            &format!("cannot run depth from focus on {width}×{height} stacks: {e}"),
                        );
                        return Ok(false);
                    }
                };
            let layout = DepthLayout { width, height };
            check_shm_room(
                self.cfg,
                DepthPublisher::shm_bytes_needed(layout),
                "the depth service",
            )
            .or_exit(Exit::Ipc)?;
            let publisher = DepthPublisher::new(self.node, &self.names, self.method, layout)
                .or_exit(Exit::Ipc)?;
            reserve_segments(self.cfg, "the depth service").or_exit(Exit::Ipc)?;
            tracing::info!(
                width,
                height,
                service = %self.names.depth(self.method).unwrap_or_default(),
                "depth service ready"
            );
            self.pipeline = Some(Pipeline {
                width,
                height,
                dff,
                publisher,
                last_frames: Vec::new(),
            });
        }
        Ok(true)
    }

    /// The checks before a stack is computed: a lens model and usable focus positions. `None`
    /// (with a rate-limited warning naming the fix) skips the stack.
    fn admit(&mut self, view: &StackView<'_>) -> Option<(LensModel, f64, Vec<i32>)> {
        let seq = view.header().sequence;
        let (lens, breathing) = match common::lens(view) {
            Ok(l) => l,
            Err(e) => {
                skip(
                    &mut self.totals,
                    &mut self.warn.no_lens,
                    seq,
                    &format!("skipping stack: {e:#}"),
                );
                return None;
            }
        };
        if self.last_breathing != Some(breathing) {
            tracing::info!(focus = ?lens.focus, focal_length_mm = lens.lens.focal_length_mm, breathing_per_control = breathing, "lens of the stacks");
            self.last_breathing = Some(breathing);
        }
        match common::controls(view) {
            Ok(c) => {
                if let Some((a, b)) = common::outside_lens_range(&lens, &c) {
                    warn_limited(
                        &mut self.warn.extrapolated,
                        seq,
                        &format!(
                            "focus controls {a}–{b} lie outside the lens model's range {}–{}: their \
                             distances are extrapolated; recalibrate over the whole sweep",
                            lens.focus.control_min, lens.focus.control_max
                        ),
                    );
                }
                Some((lens, breathing, c))
            }
            Err(e) => {
                skip(
                    &mut self.totals,
                    &mut self.warn.bad_stack,
                    seq,
                    &format!("skipping stack: {e:#}"),
                );
                None
            }
        }
    }
}

impl StackConsumer for Consumer<'_> {
    /// Processes one stack; `Err` only for failures that end the process.
    #[expect(
        clippy::too_many_lines,
        reason = "one linear recipe: admit, compute into the loaned map, publish, count"
    )]
    fn process(&mut self, stack: &ReceivedStack) -> Result<(), Failure> {
        let view = stack.view();
        let h = view.header();
        let seq = h.sequence;
        let Some((lens, breathing, controls)) = self.admit(&view) else {
            return Ok(());
        };
        let sv = match common::focal_stack(&view, &controls) {
            Ok(sv) => sv,
            Err(e) => {
                skip(
                    &mut self.totals,
                    &mut self.warn.bad_stack,
                    seq,
                    &format!("skipping stack: {e:#}"),
                );
                return Ok(());
            }
        };
        let cam = view.intrinsics();
        let truth = view.ground_truth_m();
        let (width, height) = (h.width, h.height);
        let received = stack.received_nanos;
        let alignment = common::breathing_alignment(&view, &lens, breathing, &controls);
        let ready = self.ensure_pipeline(width, height)?;
        let (Some(p), true) = (self.pipeline.as_mut(), ready) else {
            self.totals.skipped += 1;
            return Ok(());
        };
        p.dff.set_alignment(alignment);
        let (changed, frames) = p.changed(&view);
        let slice_nanos: Vec<u64> = frames.iter().map(|f| f.1).collect();
        let mut outcome: Option<(Computed, u64)> = None;
        let mut gt = None;
        let mut bands = None;
        let scanner = &mut self.scanner;
        let published = p.publisher.publish(|hdr, depth, conf| {
            let t0 = monotonic_nanos();
            let r = p.dff.compute_changed(&sv, &lens, &changed, depth, conf);
            let t1 = monotonic_nanos();
            hdr.set_source(&view);
            hdr.stack_received_nanos = received;
            hdr.preprocessed_nanos = t0;
            hdr.computed_nanos = t1;
            if let Some(k) = &cam {
                hdr.intrinsics = (*k).into();
            }
            // The bound describes the pixels marked farther; without any it says nothing.
            let marked = r.as_ref().is_ok_and(|(s, _)| s.farther > 0);
            if let Some(bound) = p.dff.far_bound_m().filter(|_| marked) {
                hdr.flags |= DEPTH_FLAG_FAR_BOUND;
                hdr.far_bound_m = bound;
            }
            if r.is_ok() {
                let mut b = scanner.scan(depth, width, height, cam.as_ref());
                let peak = p.dff.peak_control();
                for (e, px) in b.evidence_nanos.iter_mut().zip(&b.nearest_pixel) {
                    if let Some(&c) = px.and_then(|i| peak.get(i as usize)) {
                        *e = common::evidence_nanos(&controls, &slice_nanos, c);
                    }
                }
                bands = Some(b);
                gt = truth.map(|t| score(depth, None, 0.0, t));
            }
            outcome = Some((r, t1 - t0));
        });
        let done = monotonic_nanos();
        if let Err(e) = published {
            warn_limited(&mut self.warn.publish, seq, &e);
            return Ok(());
        }
        let Some((result, compute_nanos)) = outcome else {
            return Ok(());
        };
        let stats = match result {
            Ok((s, c)) => {
                p.last_frames = frames;
                self.totals.slices_measured = c.measured;
                s
            }
            Err(e) => {
                p.last_frames.clear();
                skip(
                    &mut self.totals,
                    &mut self.warn.bad_stack,
                    seq,
                    &format!("depth from focus failed ({e}); an all-invalid map was sent"),
                );
                return Ok(());
            }
        };
        if let Some(b) = &bands {
            send_obstacles(
                &p.publisher,
                &mut self.warn,
                seq,
                self.cfg.obstacles.bands,
                width,
                b,
            );
        }
        self.totals.record(
            compute_nanos,
            done.saturating_sub(h.publish_nanos),
            (&stats, p.dff.noise_sigma()),
            gt,
        );
        tracing::debug!(
            sequence = seq,
            compute_ms = self.totals.compute_ms,
            coverage = stats.coverage(),
            "depth published"
        );
        Ok(())
    }

    fn stats(&self, sub: &StackSubscriber) -> Vec<(&'static str, f64)> {
        let t = &self.totals;
        let mut v = sub.counters().stats_entries();
        #[expect(clippy::cast_precision_loss, reason = "counters")]
        v.extend([
            ("stacks_processed", t.processed as f64),
            ("stacks_skipped", t.skipped as f64),
            ("geometry_changes", t.geometry_changes as f64),
            ("compute_ms", t.compute_ms),
            ("latency_ms", t.latency_ms),
            ("coverage", t.coverage),
            ("farther_fraction", t.farther),
            ("slices_measured", t.slices_measured as f64),
        ]);
        if t.noise_sigma_dn.is_finite() {
            v.push(("noise_sigma_dn", t.noise_sigma_dn));
        }
        v.extend(t.truth.entries());
        v
    }
}

/// `focus-dff` (the consumer).
pub fn run(cfg: &Config, method: &str) -> Result<(), Failure> {
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    names
        .depth(method)
        .map_err(|e| anyhow!(e).context("--method"))
        .or_exit(Exit::Config)?;
    let node = process::node(&format!("focus-dff-{method}"), cfg)?;
    let stats = StatsPublisher::new(&node, &names, "focus-dff").or_exit(Exit::Ipc)?;
    let mut sub = StackSubscriber::new(&names, cfg.publish.subscriber_buffer);
    let mut consumer = Consumer {
        cfg,
        method,
        node: &node,
        names,
        pipeline: None,
        scanner: ObstacleScanner::new(cfg.obstacles.band_config()),
        totals: Totals::default(),
        warn: Warnings {
            no_lens: RateLimiter::new(Duration::from_secs(10)),
            extrapolated: RateLimiter::new(Duration::from_mins(1)),
            bad_stack: RateLimiter::new(Duration::from_secs(5)),
            publish: RateLimiter::new(Duration::from_secs(5)),
            bands: RateLimiter::new(Duration::from_mins(1)),
        },
        last_breathing: None,
    };
    // Create the depth service at the configured camera size now, so readers can open it before
    // the first stack; a stack of another size recreates it.
    consumer.ensure_pipeline(cfg.camera.width, cfg.camera.height)?;
    tracing::info!(
        prefix = %cfg.publish.prefix,
        method,
        measure = %cfg.dff.measure,
        window_px = cfg.dff.window_px,
        "services created; waiting for stacks"
    );
    let interval = Duration::from_millis(cfg.publish.stats_interval_ms);
    let result = consume(&node, &mut sub, &stats, interval, &mut consumer);
    let c = sub.counters();
    tracing::info!(
        received = c.received,
        processed = consumer.totals.processed,
        missed = c.missed,
        skipped = consumer.totals.skipped,
        malformed = c.malformed,
        checksum_mismatches = c.checksum_mismatches,
        sequence_jumps = c.sequence_jumps,
        sequence_regressions = c.sequence_regressions,
        "focus-dff stopped"
    );
    result
}
