//! The consumer loop: stacks in, depth maps and obstacle scans out, statistics beside.

use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};
use focus_dff::{DepthFromFocus, DffStats};
use focusd_core::config::Config;
use focusd_core::device::Intrinsics;
use focusd_core::optics::LensModel;
use focusd_node::ipc::{create_node, now_nanos, IpcNode};
use focusd_node::{
    ConsumerError, DepthPublisher, Next, RateLimiter, ReceivedStack, StackSubscriber,
    StatsPublisher,
};
use focusd_shm_schema::{DepthLayout, ObstacleScan, ServiceNames, StackHeader, MAX_BANDS};

use crate::common::{self, LensSource, Score};
use crate::{exit, Failure};
use focusd_node::systemd;

/// Depth workspace and publisher for one stack geometry.
struct Pipeline {
    width: u32,
    height: u32,
    dff: DepthFromFocus,
    publisher: DepthPublisher,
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
    abs_rel: f64,
    gt_stacks: u64,
    gt_abs_rel: f64,
    gt_coverage: f64,
}

impl Totals {
    fn record(&mut self, compute_nanos: u64, latency_nanos: u64, coverage: f64, gt: Option<Score>) {
        self.processed += 1;
        #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
        {
            self.compute_ms = compute_nanos as f64 / 1e6;
            self.latency_ms = latency_nanos as f64 / 1e6;
        }
        self.coverage = coverage;
        if let Some(g) = gt {
            self.abs_rel = g.abs_rel;
            self.gt_stacks += 1;
            self.gt_abs_rel += g.abs_rel;
            self.gt_coverage += g.coverage;
        }
    }
}

/// The obstacle scan of one depth map: band `k`'s nearest depth and coverage, the bands'
/// horizontal angles from the intrinsics (0 when unknown).
fn obstacle_scan(
    seq: u64,
    nearest_m: &[f32],
    coverage: &[f32],
    cam: Option<&Intrinsics>,
    width: u32,
) -> ObstacleScan {
    let mut scan = ObstacleScan {
        source_sequence: seq,
        band_count: u32::try_from(nearest_m.len().min(MAX_BANDS)).unwrap_or(0),
        ..ObstacleScan::default()
    };
    for (k, (&d, &c)) in nearest_m.iter().zip(coverage).take(MAX_BANDS).enumerate() {
        scan.nearest_m[k] = d;
        scan.coverage[k] = c;
    }
    if let Some(k) = cam {
        #[expect(clippy::cast_possible_truncation, reason = "angles in f32")]
        {
            scan.angle_min_rad = ((0.0 - k.cx) / k.fx).atan() as f32;
            scan.angle_max_rad = ((f64::from(width) - k.cx) / k.fx).atan() as f32;
        }
    }
    scan
}

fn warn_publish(limiter: &mut RateLimiter, seq: u64, e: &str) {
    if let Some(suppressed) = limiter.allow() {
        tracing::warn!(sequence = seq, suppressed, "{e}");
    }
}

struct Warnings {
    no_lens: RateLimiter,
    bad_stack: RateLimiter,
    publish: RateLimiter,
}

/// The consumer process.
struct Consumer<'a> {
    cfg: &'a Config,
    method: &'a str,
    node: &'a IpcNode,
    names: ServiceNames,
    pipeline: Option<Pipeline>,
    totals: Totals,
    warn: Warnings,
    last_lens_source: Option<LensSource>,
}

fn band_coverage(depth: &[f32], width: usize, bands: usize, out: &mut [f32]) {
    if bands == 0 || width == 0 {
        return;
    }
    let height = depth.len() / width;
    for (k, slot) in out.iter_mut().enumerate().take(bands) {
        let (x0, x1) = (k * width / bands, (k + 1) * width / bands);
        let valid = (0..height)
            .map(|y| {
                depth[y * width + x0..y * width + x1]
                    .iter()
                    .filter(|&&d| d > 0.0)
                    .count()
            })
            .sum::<usize>();
        #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
        {
            *slot = valid as f32 / ((x1 - x0) * height).max(1) as f32;
        }
    }
}

impl Consumer<'_> {
    fn pipeline_for(&mut self, width: u32, height: u32) -> Result<&mut Pipeline, Failure> {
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
            let dcfg = common::dff_config(&self.cfg.dff).map_err(|e| Failure(exit::CONFIG, e))?;
            let dff = DepthFromFocus::new(width, height, dcfg)
                .map_err(|e| Failure(exit::CONFIG, anyhow!(e).context("depth-from-focus setup")))?;
            let publisher = DepthPublisher::new(
                self.node,
                &self.names,
                self.method,
                DepthLayout { width, height },
            )
            .map_err(|e| Failure(exit::IPC, anyhow!(e)))?;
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
            });
        }
        self.pipeline
            .as_mut()
            .ok_or_else(|| Failure(exit::RUNTIME, anyhow!("depth pipeline missing")))
    }

    /// The checks before a stack is computed: RGB24 or YUYV slices, a lens model, usable focus
    /// positions. `None` (with a rate-limited warning naming the fix) skips the stack.
    fn admit(&mut self, view: &focusd_shm_schema::StackView<'_>) -> Option<(LensModel, Vec<i32>)> {
        let h: &StackHeader = view.header();
        let seq = h.sequence;
        let skip = |this: &mut Self, no_lens: bool, msg: &str| {
            this.totals.skipped += 1;
            let limiter = if no_lens {
                &mut this.warn.no_lens
            } else {
                &mut this.warn.bad_stack
            };
            if let Some(suppressed) = limiter.allow() {
                tracing::warn!(sequence = seq, suppressed, "skipping stack: {msg}");
            }
        };
        if let Err(e) = common::pixel_format(h.pixel_format) {
            skip(self, false, &format!("{e:#}"));
            return None;
        }
        let Some((lens, source)) = common::lens_for(&self.cfg.dff, h) else {
            skip(
                self,
                true,
                "the stack carries no lens focus model (FLAG_LENS) and the config has no [dff.lens]; \
                 calibrate with `focus-dff calibrate --config FILE --write` (needs a depth sensor) or \
                 write the lens model into [dff.lens] by hand",
            );
            return None;
        };
        if self.last_lens_source != Some(source) {
            tracing::info!(?source, focus = ?lens.focus, focal_length_mm = lens.lens.focal_length_mm, "lens focus model");
            self.last_lens_source = Some(source);
        }
        match common::controls(view) {
            Ok(c) => Some((lens, c)),
            Err(e) => {
                skip(self, false, &format!("{e:#}"));
                None
            }
        }
    }

    /// Processes one stack; `Err` only for failures that end the process.
    fn process(&mut self, stack: &ReceivedStack) -> Result<(), Failure> {
        let view = stack.view();
        let h: &StackHeader = view.header();
        let seq = h.sequence;
        let Some((lens, controls)) = self.admit(&view) else {
            return Ok(());
        };
        let sv = match common::stack_view(&view, &controls) {
            Ok(sv) => sv,
            Err(e) => {
                self.totals.skipped += 1;
                if let Some(suppressed) = self.warn.bad_stack.allow() {
                    tracing::warn!(sequence = seq, suppressed, "skipping stack: {e:#}");
                }
                return Ok(());
            }
        };
        let cam = common::webcam_intrinsics(h, Some(&lens));
        let truth = view.ground_truth_m();
        let (width, height) = (h.width, h.height);
        let bands = (self.cfg.dff.bands as usize).min(MAX_BANDS);
        let received = stack.received_nanos;
        let alignment = common::breathing_alignment(
            &self.cfg.dff,
            &lens,
            cam.as_ref(),
            width,
            height,
            &controls,
        );
        let p = self.pipeline_for(width, height)?;
        p.dff.set_alignment(alignment);
        let mut outcome: Option<(Result<DffStats, focus_dff::DffError>, u64)> = None;
        let mut gt = None;
        let mut coverage = [0.0_f32; MAX_BANDS];
        let published = p.publisher.publish(|hdr, depth, conf| {
            let t0 = now_nanos();
            let r = p.dff.compute(&sv, &lens, depth, conf);
            let t1 = now_nanos();
            hdr.source_sequence = seq;
            hdr.stack_sent_nanos = h.publish_nanos;
            hdr.stack_received_nanos = received;
            hdr.computed_nanos = t1;
            if let Some(k) = &cam {
                hdr.intrinsics = focusd_node::convert::intrinsics_to_schema(k);
            }
            if r.is_ok() {
                band_coverage(depth, width as usize, bands, &mut coverage);
                gt = truth.map(|t| common::score(depth, t));
            }
            outcome = Some((r, t1 - t0));
        });
        let done = now_nanos();
        if let Err(e) = published {
            warn_publish(&mut self.warn.publish, seq, &e);
            return Ok(());
        }
        let Some((result, compute_nanos)) = outcome else {
            return Ok(());
        };
        let stats = match result {
            Ok(s) => s,
            Err(e) => {
                self.totals.skipped += 1;
                if let Some(suppressed) = self.warn.bad_stack.allow() {
                    tracing::warn!(
                        sequence = seq,
                        suppressed,
                        "depth from focus failed ({e}); an all-invalid map was sent"
                    );
                }
                return Ok(());
            }
        };
        let scan = obstacle_scan(
            seq,
            &p.dff.obstacle_bands_m()[..bands.min(p.dff.obstacle_bands_m().len())],
            &coverage,
            cam.as_ref(),
            width,
        );
        if let Err(e) = p.publisher.publish_obstacles(scan) {
            warn_publish(&mut self.warn.publish, seq, &e);
        }
        self.totals.record(
            compute_nanos,
            done.saturating_sub(h.publish_nanos),
            stats.coverage(),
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
        let c = sub.counters();
        let t = &self.totals;
        #[expect(clippy::cast_precision_loss, reason = "counters")]
        let mut v = vec![
            ("stacks_received", c.received as f64),
            ("stacks_processed", t.processed as f64),
            ("stacks_skipped", t.skipped as f64),
            ("stacks_missed", c.missed as f64),
            ("publisher_restarts", c.publisher_restarts as f64),
            ("malformed", c.malformed as f64),
            ("geometry_changes", t.geometry_changes as f64),
            ("compute_ms", t.compute_ms),
            ("latency_ms", t.latency_ms),
            ("coverage", t.coverage),
        ];
        if t.gt_stacks > 0 {
            #[expect(clippy::cast_precision_loss, reason = "counters")]
            let n = t.gt_stacks as f64;
            v.push(("gt_abs_rel", t.abs_rel));
            v.push(("gt_abs_rel_mean", t.gt_abs_rel / n));
            v.push(("gt_coverage_mean", t.gt_coverage / n));
        }
        v
    }
}

/// `focus-dff` (the consumer).
pub fn run(cfg: &Config, method: &str) -> Result<(), Failure> {
    let names =
        ServiceNames::new(&cfg.publish.prefix).map_err(|e| Failure(exit::CONFIG, e.into()))?;
    names
        .depth(method)
        .map_err(|e| Failure(exit::CONFIG, anyhow!(e).context("--method")))?;
    common::dff_config(&cfg.dff).map_err(|e| Failure(exit::CONFIG, e))?;
    let node_name = format!("focus-dff-{method}");
    let (node, cleaned) = create_node(&node_name, cfg).map_err(|e| Failure(exit::IPC, e.into()))?;
    if cleaned > 0 {
        tracing::info!(
            cleaned,
            "removed the shared-memory leftovers of dead processes"
        );
    }
    let stats = StatsPublisher::new(&node, &names, "focus-dff")
        .map_err(|e| Failure(exit::IPC, anyhow!(e)))?;
    let mut sub = StackSubscriber::new(names.clone(), cfg.publish.subscriber_buffer);
    let mut consumer = Consumer {
        cfg,
        method,
        node: &node,
        names,
        pipeline: None,
        totals: Totals::default(),
        warn: Warnings {
            no_lens: RateLimiter::new(Duration::from_secs(10)),
            bad_stack: RateLimiter::new(Duration::from_secs(5)),
            publish: RateLimiter::new(Duration::from_secs(5)),
        },
        last_lens_source: None,
    };
    // Create the depth service at the configured camera size now, so readers can open it before
    // the first stack; a stack of another size recreates it.
    consumer.pipeline_for(cfg.camera.width, cfg.camera.height)?;
    tracing::info!(
        prefix = %cfg.publish.prefix,
        method,
        measure = %cfg.dff.measure,
        window_px = cfg.dff.window_px,
        "services created; waiting for stacks"
    );
    systemd::ready();
    let interval = Duration::from_millis(cfg.publish.stats_interval_ms);
    let mut last_stats = Instant::now();
    let result = loop {
        match sub.next(&node, Duration::from_secs(1)) {
            Ok(Next::Stack(s)) => {
                if let Err(f) = consumer.process(&s) {
                    break Err(f);
                }
            }
            Ok(Next::Idle) => {}
            Err(ConsumerError::Terminated) => break Ok(()),
            Err(e) => break Err(Failure(exit::RUNTIME, e.into())),
        }
        systemd::watchdog();
        if last_stats.elapsed() >= interval {
            last_stats = Instant::now();
            if let Err(e) = stats.publish(&consumer.stats(&sub)) {
                tracing::warn!("cannot publish statistics: {e}");
            }
        }
    };
    systemd::stopping();
    let _ = stats.publish(&consumer.stats(&sub));
    let c = sub.counters();
    tracing::info!(
        received = c.received,
        processed = consumer.totals.processed,
        missed = c.missed,
        skipped = consumer.totals.skipped,
        "focus-dff stopped"
    );
    result
}
