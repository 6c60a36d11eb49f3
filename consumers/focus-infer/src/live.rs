//! The live consumer: stacks in (latest wins), the network's depth map on
//! `{prefix}/depth/onnx` and its obstacle scan out, statistics beside.

use std::time::Duration;

use anyhow::anyhow;
use focus_infer::model::distances_text;
use focus_infer::preprocess::{distances_input, Preprocess};
use focus_infer::runtime::Model;
use focusd_core::clock::monotonic_nanos;
use focusd_core::config::Config;
use focusd_core::depthmap::{is_valid, ObstacleScanner, INVALID_DEPTH_M};
use focusd_core::sweep::in_focus_distances_m;
use focusd_node::ipc::{check_shm_room, reserve_segments, IpcNode};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{
    consume, DepthPublisher, RateLimiter, ReceivedStack, StackConsumer, StackSubscriber,
    StatsPublisher, TruthScores,
};
use focusd_shm_schema::{DepthLayout, ServiceNames, StackView};

/// The method name: the depth service is `{prefix}/depth/onnx`.
pub const METHOD: &str = "onnx";

/// Running figures, published as statistics.
#[derive(Debug, Default)]
struct Totals {
    processed: u64,
    skipped: u64,
    geometry_changes: u64,
    /// The last stack's stages, milliseconds.
    preprocess_ms: f64,
    infer_ms: f64,
    /// Slices the last stack needed preprocessed (the others were in the tensor already).
    slices_preprocessed: usize,
    /// Slices preprocessed ahead of their stack, from the slice service.
    slices_ahead: u64,
    /// Stack sent → depth published, the last stack.
    latency_ms: f64,
    truth: TruthScores,
}

struct Warnings {
    bad_stack: RateLimiter,
    publish: RateLimiter,
}

fn warn_limited(limiter: &mut RateLimiter, seq: u64, e: &dyn std::fmt::Display) {
    if let Some(suppressed) = limiter.allow() {
        tracing::warn!(sequence = seq, suppressed, "{e}");
    }
}

struct Consumer<'a> {
    cfg: &'a Config,
    node: &'a IpcNode,
    /// The daemon's slices as they are captured (sweep mode): preprocessed into their slot
    /// while the sweep goes on, so the stack finds them done.
    slices: StackSubscriber,
    /// Per tensor slot: the focus value the last stack had there (a slice's slot is the one
    /// of its focus value).
    slot_controls: Vec<i32>,
    model: Model,
    publisher: DepthPublisher,
    pre: Option<Preprocess>,
    scanner: ObstacleScanner,
    tensor: Vec<f32>,
    /// Per tensor slot: the camera sequence and timestamp of the frame it holds. A rolling
    /// stack repeats all but its newest frame, which alone is preprocessed again.
    tensor_frames: Vec<(u64, u64)>,
    distances: Vec<f32>,
    totals: Totals,
    warn: Warnings,
    /// Whether the last stack's sweep was not the model's training sweep (warned on change).
    off_sweep: Option<bool>,
}

#[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
fn millis(nanos: u64) -> f64 {
    nanos as f64 / 1e6
}

impl Consumer<'_> {
    fn skip(&mut self, seq: u64, why: &dyn std::fmt::Display) {
        self.totals.skipped += 1;
        warn_limited(&mut self.warn.bad_stack, seq, why);
    }

    /// Warns when the sweep stops or starts being the one the model was trained on.
    fn note_sweep(&mut self, distances: &[Option<f64>]) {
        let facts = &self.model.facts;
        let n = distances.len();
        let trained = !facts.needs_distances() || facts.trained_on(distances);
        if self.off_sweep != Some(!trained) {
            if !trained {
                tracing::warn!(
                    "the stacks sweep {n} slices at {} m; the model {} was trained on {} at \
                     {} m: it runs, but less accurately (its report measures the cost); sweep as \
                     in training, or retrain on this sweep",
                    distances_text(distances),
                    facts.model_id,
                    facts.trained_focus_distances_m.len(),
                    distances_text(&facts.trained_focus_distances_m)
                );
            }
            self.off_sweep = Some(!trained);
        }
    }

    /// The stack checked against the model and turned into its input (`self.tensor`,
    /// `self.distances`); `Ok(Some(when))`: ready at `when` (monotonic ns). `Ok(None)`:
    /// skipped (counted, warned); `Err`: the stream does not fit the model, which ends the
    /// process with the sentence naming both sides.
    fn prepare(&mut self, view: &StackView<'_>) -> Result<Option<u64>, Failure> {
        let h = view.header();
        let seq = h.sequence;
        if !view.is_packed_rgb24() {
            self.skip(
                seq,
                &format!(
                    "skipping stack: its slices are {} with {}-byte rows; focus-infer reads \
                     packed RGB24 slices",
                    focusd_core::format::fourcc_name(h.pixel_format),
                    h.row_stride_bytes
                ),
            );
            return Ok(None);
        }
        let controls = view.focus_controls();
        let n = controls.len();
        let facts = &self.model.facts;
        let distances: Vec<Option<f64>> = match view.lens() {
            Some((lens, _)) => in_focus_distances_m(&lens, &controls)
                .into_iter()
                .map(|d| d.is_finite().then_some(d))
                .collect(),
            None if facts.needs_distances() => {
                self.skip(
                    seq,
                    &format!(
                        "skipping stack: it carries no lens focus model (FLAG_LENS), and the \
                         model {} needs each slice's in-focus distance: calibrate it with \
                         `focus-dff calibrate --config FILE --write` or write [camera.lens], \
                         then restart focusd",
                        facts.model_id
                    ),
                );
                return Ok(None);
            }
            None => vec![None; n],
        };
        facts
            .check_stream(n, &distances)
            .map_err(|e| anyhow!(e).context("the stacks do not fit the model"))
            .or_exit(Exit::Config)?;
        self.note_sweep(&distances);
        let facts = &self.model.facts;
        let sel = facts.selected(n);
        let (iw, ih) = facts.input;
        let stale = self
            .pre
            .as_ref()
            .is_some_and(|p| p.stack_size() != (h.width, h.height));
        if stale {
            self.totals.geometry_changes += 1;
            tracing::warn!(
                width = h.width,
                height = h.height,
                "the stack size changed; cropping the new size"
            );
        }
        if stale || self.pre.is_none() {
            self.tensor_frames.clear();
            let p = Preprocess::for_model(h.width, h.height, facts);
            tracing::info!(crop = ?p.crop(), input = format!("{iw}x{ih}"), "stacks cropped for the model");
            self.pre = Some(p);
        }
        let Some(pre) = self.pre.as_ref() else {
            return Ok(None);
        };
        let frames: Vec<(u64, u64)> = view.slice_meta()[sel.clone()]
            .iter()
            .map(|m| (m.camera_sequence, m.timestamp_nanos))
            .collect();
        let refill: Vec<bool> = frames
            .iter()
            .enumerate()
            .map(|(j, f)| self.tensor_frames.get(j) != Some(f))
            .collect();
        self.totals.slices_preprocessed = pre.refill(
            view.slices_bytes(),
            sel.clone(),
            &refill,
            self.cfg.infer.preprocess_threads as usize,
            &mut self.tensor,
        );
        self.tensor_frames = frames;
        self.slot_controls = controls[sel.clone()].to_vec();
        self.distances.clear();
        self.distances.extend(distances_input(&distances[sel]));
        Ok(Some(monotonic_nanos()))
    }

    /// Preprocesses every slice waiting on the slice service into the slot of its focus
    /// value, unless that slot already holds the frame; a slice that fits no slot (another
    /// size, another sweep, no stack seen yet) is left for its stack.
    fn take_slices(&mut self) -> Result<(), Failure> {
        loop {
            let slice = match self.slices.poll(self.node) {
                Ok(Some(s)) => s,
                Ok(None) => return Ok(()),
                Err(e) => return Err(Failure::new(Exit::Runtime, e)),
            };
            let view = slice.view();
            let Some(pre) = self.pre.as_ref() else {
                continue;
            };
            let h = view.header();
            let Some(meta) = view.slice_meta().first() else {
                continue;
            };
            if !view.is_packed_rgb24() || pre.stack_size() != (h.width, h.height) {
                continue;
            }
            let Some(slot) = self
                .slot_controls
                .iter()
                .position(|&c| c == meta.focus_requested)
            else {
                continue;
            };
            let frame = (meta.camera_sequence, meta.timestamp_nanos);
            if self.tensor_frames.get(slot) == Some(&frame) {
                continue;
            }
            if pre.fill_slot(view.slices_bytes(), slot, &mut self.tensor) {
                self.tensor_frames[slot] = frame;
                self.totals.slices_ahead += 1;
            }
        }
    }
}

impl StackConsumer for Consumer<'_> {
    fn idle(&mut self) -> Result<(), Failure> {
        self.take_slices()
    }

    fn process(&mut self, stack: &ReceivedStack) -> Result<(), Failure> {
        let view = stack.view();
        let h = *view.header();
        let seq = h.sequence;
        let Some(preprocessed_nanos) = self.prepare(&view)? else {
            return Ok(());
        };
        let inferred = match self.model.run(&self.tensor, &self.distances) {
            Ok(i) => i,
            Err(e) => {
                self.skip(seq, &format!("skipping stack: inference failed: {e:#}"));
                return Ok(());
            }
        };
        let inferred_nanos = monotonic_nanos();
        let Some(pre) = self.pre.as_ref() else {
            return Ok(());
        };
        let (ow, oh) = self.model.facts.output;
        #[expect(clippy::cast_possible_truncation, reason = "model sizes are small")]
        let (map_w, map_h) = (ow as u32, oh as u32);
        let intrinsics = view.intrinsics().map(|k| pre.output_intrinsics(&k));
        let model_id = &self.model.facts.model_id;
        let mut bands = None;
        let scanner = &mut self.scanner;
        let published = self.publisher.publish(|hdr, depth, conf| {
            for (d, &v) in depth.iter_mut().zip(&inferred.depth_m) {
                *d = if is_valid(v) { v } else { INVALID_DEPTH_M };
            }
            match &inferred.confidence {
                Some(c) => {
                    for (o, &v) in conf.iter_mut().zip(c) {
                        *o = if v.is_finite() {
                            v.clamp(0.0, 1.0)
                        } else {
                            0.0
                        };
                    }
                }
                None => conf.fill(1.0),
            }
            hdr.set_source(&view);
            hdr.set_model_id(model_id);
            hdr.stack_received_nanos = stack.received_nanos;
            hdr.preprocessed_nanos = preprocessed_nanos;
            hdr.computed_nanos = inferred_nanos;
            if let Some(k) = &intrinsics {
                hdr.intrinsics = (*k).into();
            }
            let mut b = scanner.scan(depth, map_w, map_h, intrinsics.as_ref());
            // The network sees the whole stack: every band's depth rests on its oldest slice.
            let oldest = view.header().sweep_start_nanos;
            for (e, p) in b.evidence_nanos.iter_mut().zip(&b.nearest_pixel) {
                *e = if p.is_some() { oldest } else { 0 };
            }
            bands = Some(b);
        });
        let done = monotonic_nanos();
        if let Err(e) = published {
            warn_limited(&mut self.warn.publish, seq, &e);
            return Ok(());
        }
        if let Some(b) = &bands {
            if let Err(e) = self.publisher.publish_obstacles(seq, b) {
                warn_limited(&mut self.warn.publish, seq, &e);
            }
        }
        let t = &mut self.totals;
        t.processed += 1;
        t.preprocess_ms = millis(preprocessed_nanos.saturating_sub(stack.received_nanos));
        t.infer_ms = millis(inferred_nanos.saturating_sub(preprocessed_nanos));
        t.latency_ms = millis(done.saturating_sub(h.publish_nanos));
        if let Some(truth) = view.ground_truth_m() {
            let ds = &self.cfg.depth_sensor;
            t.truth.record(&pre.score_against_truth(
                &inferred.depth_m,
                truth,
                &self.cfg.register.clean_params(),
                (ds.min_depth_m, ds.max_depth_m),
            ));
        }
        tracing::debug!(
            sequence = seq,
            infer_ms = t.infer_ms,
            latency_ms = t.latency_ms,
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
            ("preprocess_ms", t.preprocess_ms),
            ("slices_preprocessed", t.slices_preprocessed as f64),
            ("slices_ahead", t.slices_ahead as f64),
            ("slices_missed", self.slices.counters().missed as f64),
            ("slices_malformed", self.slices.counters().malformed as f64),
            ("infer_ms", t.infer_ms),
            ("latency_ms", t.latency_ms),
        ]);
        v.extend(t.truth.entries());
        v
    }

    fn latest_wins(&self) -> bool {
        true
    }
}

/// `focus-infer` (the consumer): `model` on every stack it gets to, newest first.
pub fn run(cfg: &Config, model: Model) -> Result<(), Failure> {
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    let node = process::node("focus-infer", cfg)?;
    let stats = StatsPublisher::new(&node, &names, "focus-infer").or_exit(Exit::Ipc)?;
    let (ow, oh) = model.facts.output;
    let layout = DepthLayout {
        width: u32::try_from(ow).or_exit(Exit::Config)?,
        height: u32::try_from(oh).or_exit(Exit::Config)?,
    };
    check_shm_room(
        cfg,
        DepthPublisher::shm_bytes_needed(layout),
        "the depth service",
    )
    .or_exit(Exit::Ipc)?;
    let publisher = DepthPublisher::new(&node, &names, METHOD, layout).or_exit(Exit::Ipc)?;
    reserve_segments(cfg, "the depth service").or_exit(Exit::Ipc)?;
    tracing::info!(
        prefix = %cfg.publish.prefix,
        model = %model.facts.model_id,
        output = format!("{ow}x{oh}"),
        service = %names.depth(METHOD).unwrap_or_default(),
        "services created; waiting for stacks"
    );
    let slices = StackSubscriber::slices(&names, cfg.publish.subscriber_buffer);
    let mut sub =
        StackSubscriber::new(&names, cfg.publish.subscriber_buffer).waking_on_slices(&names);
    let mut consumer = Consumer {
        cfg,
        node: &node,
        slices,
        slot_controls: Vec::new(),
        model,
        publisher,
        pre: None,
        scanner: ObstacleScanner::new(cfg.obstacles.band_config()),
        tensor: Vec::new(),
        tensor_frames: Vec::new(),
        distances: Vec::new(),
        totals: Totals::default(),
        warn: Warnings {
            bad_stack: RateLimiter::new(Duration::from_secs(5)),
            publish: RateLimiter::new(Duration::from_secs(5)),
        },
        off_sweep: None,
    };
    let interval = Duration::from_millis(cfg.publish.stats_interval_ms);
    let result = consume(&node, &mut sub, &stats, interval, &mut consumer);
    let c = sub.counters();
    tracing::info!(
        received = c.received,
        processed = consumer.totals.processed,
        superseded = c.superseded,
        missed = c.missed,
        skipped = consumer.totals.skipped,
        malformed = c.malformed,
        "focus-infer stopped"
    );
    result
}
