//! The consumer loop: stacks with depth in, registered samples out, statistics beside.

use std::time::Duration;

use focusd_core::clock::monotonic_nanos;
use focusd_core::config::Config;
use focusd_core::depthmap::is_valid;
use focusd_core::geometry::Registration;
use focusd_core::sample::{
    downsample_valid, fill_sample, registered_depth, CleanParams, CleanStats, Crop, SampleOut,
    SampleShape,
};
use focusd_core::sweep::in_focus_distances_m;
use focusd_node::ipc::{check_shm_room, reserve_segments, IpcNode};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{
    consume, RateLimiter, ReceivedStack, SamplePublisher, StackConsumer, StackSubscriber,
    StatsPublisher,
};
use focusd_shm_schema::{SampleLayout, ServiceNames, StackView, SAMPLE_FLAG_LENS};

/// The publisher and buffers for one stack geometry.
struct Work {
    key: (u32, u32, u32),
    crop: Crop,
    publisher: SamplePublisher,
    registered: Vec<f32>,
}

/// Figures of the last stack and running totals.
#[derive(Debug, Default)]
struct Totals {
    published: u64,
    skipped: u64,
    without_depth: u64,
    geometry_changes: u64,
    compute_ms: f64,
    latency_ms: f64,
    clean: CleanStats,
    valid_outputs: u32,
    gt: Option<GroundTruthScore>,
}

/// Registered depth against the simulator's exact webcam-frame depth.
#[derive(Debug, Clone, Copy, Default)]
struct GroundTruthScore {
    /// Median |registered − truth| / truth at full resolution, over the crop's pixels with a
    /// true depth inside the depth sensor's range (`[depth-sensor] min-depth-m`–`max-depth-m`)
    /// and away from occlusion edges.
    full_median_rel: f64,
    /// Of those pixels, the fraction with a registered depth.
    full_coverage: f64,
    /// The same at the output size, against truth downsampled the same way.
    out_median_rel: f64,
    /// Of the output pixels the downsampled truth holds, the fraction the sample holds.
    out_coverage: f64,
}

struct Warnings {
    no_depth: RateLimiter,
    no_calibration: RateLimiter,
    bad_stack: RateLimiter,
    publish: RateLimiter,
}

struct Consumer<'a> {
    cfg: &'a Config,
    node: &'a IpcNode,
    names: ServiceNames,
    params: CleanParams,
    registration: Registration,
    work: Option<Work>,
    totals: Totals,
    warn: Warnings,
}

fn warn_limited(limiter: &mut RateLimiter, seq: u64, e: &dyn std::fmt::Display) {
    if let Some(suppressed) = limiter.allow() {
        tracing::warn!(sequence = seq, suppressed, "{e}");
    }
}

/// The median of `v` (empty: NaN).
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mid = (v.len() - 1) / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Pixels of `truth` with a valid depth inside `range_m` and no neighbour within `radius` on
/// another surface.
fn away_from_edges(
    truth: &[f32],
    (w, h): (usize, usize),
    radius: usize,
    edge_rel: f32,
    range_m: (f32, f32),
) -> Vec<bool> {
    let mut keep = vec![false; w * h];
    for y in radius..h.saturating_sub(radius) {
        for x in radius..w.saturating_sub(radius) {
            let z = truth[y * w + x];
            if !is_valid(z) || z < range_m.0 || z > range_m.1 {
                continue;
            }
            let tol = edge_rel * z;
            keep[y * w + x] = (y - radius..=y + radius).all(|yy| {
                (x - radius..=x + radius).all(|xx| {
                    let n = truth[yy * w + xx];
                    is_valid(n) && (n - z).abs() <= tol
                })
            });
        }
    }
    keep
}

impl Consumer<'_> {
    fn layout(&self, view: &StackView<'_>, crop: Crop) -> SampleLayout {
        let r = &self.cfg.register;
        SampleLayout {
            slice_count: view.header().slice_count,
            input_width: r.input_width,
            input_height: r.input_height,
            output_width: r.output_width,
            output_height: r.output_height,
            full_depth: r.full_resolution.then_some((crop.width, crop.height)),
        }
    }

    /// The publisher for this stack's geometry, recreated when it changes.
    fn ensure_work(&mut self, view: &StackView<'_>) -> Result<(), Failure> {
        let h = view.header();
        let key = (h.width, h.height, h.slice_count);
        if self.work.as_ref().is_some_and(|w| w.key == key) {
            return Ok(());
        }
        if self.work.is_some() {
            self.totals.geometry_changes += 1;
            tracing::warn!(
                width = h.width,
                height = h.height,
                slices = h.slice_count,
                "the stack geometry changed; recreating the sample service"
            );
            // The old publisher must go first: the service admits one publisher.
            self.work = None;
        }
        let r = &self.cfg.register;
        let crop = Crop::centred(h.width, h.height, r.input_width, r.input_height);
        let layout = self.layout(view, crop);
        let bytes = SamplePublisher::shm_bytes_needed(layout).or_exit(Exit::Config)?;
        check_shm_room(self.cfg, bytes, "the sample service").or_exit(Exit::Ipc)?;
        let publisher = SamplePublisher::new(self.node, &self.names, layout).or_exit(Exit::Ipc)?;
        reserve_segments(self.cfg, "the sample service").or_exit(Exit::Ipc)?;
        tracing::info!(
            service = %self.names.sample(),
            slices = h.slice_count,
            input = format!("{}x{}", r.input_width, r.input_height),
            output = format!("{}x{}", r.output_width, r.output_height),
            crop = ?crop,
            "sample service ready"
        );
        self.work = Some(Work {
            key,
            crop,
            publisher,
            registered: vec![0.0; h.width as usize * h.height as usize],
        });
        Ok(())
    }
}

/// Scores the registered depth (full resolution, and at the output size) against the exact
/// depth of the simulator.
#[expect(
    clippy::too_many_arguments,
    reason = "both resolutions and their geometry"
)]
fn score_against_truth(
    truth: &[f32],
    registered: &[f32],
    small: &[f32],
    w: u32,
    h: u32,
    crop: Crop,
    r: &focusd_core::config::RegisterConfig,
    params: &CleanParams,
    range_m: (f32, f32),
) -> GroundTruthScore {
    let (wu, hu) = (w as usize, h as usize);
    let keep = away_from_edges(truth, (wu, hu), 2, params.edge_rel, range_m);
    let (mut rel, mut total) = (Vec::new(), 0usize);
    for y in crop.y0 as usize..(crop.y0 + crop.height) as usize {
        for x in crop.x0 as usize..(crop.x0 + crop.width) as usize {
            let i = y * wu + x;
            if !keep[i] {
                continue;
            }
            total += 1;
            if is_valid(registered[i]) {
                rel.push(f64::from((registered[i] - truth[i]).abs() / truth[i]));
            }
        }
    }
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let full_coverage = rel.len() as f64 / total.max(1) as f64;
    let full_median_rel = median(&mut rel);
    let n = r.output_width as usize * r.output_height as usize;
    let (mut truth_small, mut support) = (vec![0.0f32; n], vec![0u16; n]);
    downsample_valid(
        truth,
        w,
        crop,
        r.output_width,
        r.output_height,
        params,
        &mut truth_small,
        &mut support,
    );
    let (mut rel_out, mut total_out) = (Vec::new(), 0usize);
    for (&t, &s) in truth_small.iter().zip(small) {
        if !is_valid(t) || t < range_m.0 || t > range_m.1 {
            continue;
        }
        total_out += 1;
        if is_valid(s) {
            rel_out.push(f64::from((s - t).abs() / t));
        }
    }
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let out_coverage = rel_out.len() as f64 / total_out.max(1) as f64;
    GroundTruthScore {
        full_median_rel,
        full_coverage,
        out_median_rel: median(&mut rel_out),
        out_coverage,
    }
}

impl StackConsumer for Consumer<'_> {
    /// Processes one stack; `Err` only for failures that end the process.
    #[expect(
        clippy::too_many_lines,
        reason = "one stack's checks, steps and figures"
    )]
    fn process(&mut self, stack: &ReceivedStack) -> Result<(), Failure> {
        let view = stack.view();
        let h = *view.header();
        let seq = h.sequence;
        let Some(depth) = view.depth_m() else {
            self.totals.without_depth += 1;
            warn_limited(
                &mut self.warn.no_depth,
                seq,
                &"stack carries no depth-sensor depth (no FLAG_DEPTH: no sensor, or its sweep \
                  saw no depth frame): no sample",
            );
            return Ok(());
        };
        let rc = &self.cfg.register;
        let webcam = match rc.webcam_intrinsics {
            Some(k) if (k.width, k.height) != (h.width, h.height) => {
                return Err(Failure::new(
                    Exit::Config,
                    anyhow::anyhow!(
                        "register.camera-info describes a {}×{} image but the stacks are {}×{}: \
                         calibrate the webcam at the resolution it streams (or set camera.width \
                         and camera.height to {}×{})",
                        k.width,
                        k.height,
                        h.width,
                        h.height,
                        k.width,
                        k.height
                    ),
                ));
            }
            Some(k) => Some(k),
            None => view.intrinsics(),
        };
        let pose = rc
            .webcam_from_kinect
            .map(|p| p.transform())
            .or_else(|| view.depth_pose());
        let (webcam, sensor, pose) = match (webcam, view.depth_intrinsics(), pose) {
            (Some(w), Some(s), Some(p)) => (w, s, p),
            (w, _, p) => {
                self.totals.skipped += 1;
                let missing = if w.is_none() {
                    "the webcam's intrinsics (FLAG_INTRINSICS): set [camera.intrinsics] or \
                     camera.intrinsics-file (then restart focusd), or register.camera-info"
                } else if p.is_none() {
                    "the depth sensor's pose (FLAG_DEPTH_POSE): set [depth-sensor.pose] (then \
                     restart focusd), or [register.webcam-from-kinect]"
                } else {
                    "the depth sensor's intrinsics"
                };
                warn_limited(
                    &mut self.warn.no_calibration,
                    seq,
                    &format!("stack carries no {missing}; no sample"),
                );
                return Ok(());
            }
        };
        if !view.is_packed_rgb24() {
            self.totals.skipped += 1;
            warn_limited(
                &mut self.warn.bad_stack,
                seq,
                &"stack slices are not packed RGB24; no sample",
            );
            return Ok(());
        }
        self.ensure_work(&view)?;
        let Some(work) = self.work.as_mut() else {
            return Ok(());
        };
        let t0 = monotonic_nanos();
        let (w, ht) = (h.width, h.height);
        let stats = match registered_depth(
            &mut self.registration,
            (depth, &sensor),
            &pose,
            &webcam,
            &self.params,
            &mut work.registered,
        ) {
            Ok(s) => s,
            Err(e) => {
                self.totals.skipped += 1;
                warn_limited(
                    &mut self.warn.bad_stack,
                    seq,
                    &format!("cannot register: {e}; no sample"),
                );
                return Ok(());
            }
        };
        let (crop, params) = (work.crop, self.params);
        let registered = &work.registered;
        let lens = view.lens();
        let controls = view.focus_controls();
        let mut valid_outputs = 0;
        // The output depth is kept only to score it on the simulator.
        let with_truth = view.ground_truth_m().is_some();
        let mut small: Vec<f32> = Vec::new();
        let published = work.publisher.publish(|hdr, mut blocks| {
            let shape = SampleShape {
                input_width: rc.input_width,
                input_height: rc.input_height,
                output_width: rc.output_width,
                output_height: rc.output_height,
            };
            valid_outputs = fill_sample(
                (0..view.len()).filter_map(|i| view.slice(i)),
                w,
                registered,
                (crop, shape),
                &params,
                SampleOut {
                    slices: &mut *blocks.slices,
                    depth_m: &mut *blocks.depth_m,
                    mask: &mut *blocks.mask,
                    support: &mut *blocks.support,
                    full_depth_m: blocks.full_depth_m.as_deref_mut(),
                },
            );
            if with_truth {
                small = blocks.depth_m.to_vec();
            }
            hdr.source_sequence = seq;
            hdr.sweep_start_nanos = h.sweep_start_nanos;
            hdr.sweep_end_nanos = h.sweep_end_nanos;
            hdr.stack_sent_nanos = h.publish_nanos;
            hdr.crop_x0 = crop.x0;
            hdr.crop_y0 = crop.y0;
            hdr.crop_width = crop.width;
            hdr.crop_height = crop.height;
            hdr.valid_outputs = u32::try_from(valid_outputs).unwrap_or(u32::MAX);
            hdr.intrinsics = webcam.into();
            for (i, &c) in controls.iter().enumerate() {
                hdr.focus_controls[i] = c;
            }
            if let Some((l, breathing)) = &lens {
                hdr.flags |= SAMPLE_FLAG_LENS;
                hdr.lens = focusd_shm_schema::LensMeta::new(*l, *breathing);
                // Infinite for a slice focused at (or beyond) infinity: 0 means "no lens model".
                for (i, d) in in_focus_distances_m(l, &controls).into_iter().enumerate() {
                    #[expect(clippy::cast_possible_truncation, reason = "distances in metres")]
                    {
                        hdr.focus_distances_m[i] = d as f32;
                    }
                }
            }
        });
        let done = monotonic_nanos();
        if let Err(e) = published {
            self.totals.skipped += 1;
            warn_limited(&mut self.warn.publish, seq, &e);
            return Ok(());
        }
        let t = &mut self.totals;
        t.published += 1;
        t.clean = stats;
        t.valid_outputs = u32::try_from(valid_outputs).unwrap_or(u32::MAX);
        #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
        {
            t.compute_ms = (done - t0) as f64 / 1e6;
            t.latency_ms = done.saturating_sub(h.publish_nanos) as f64 / 1e6;
        }
        if let Some(truth) = view.ground_truth_m() {
            #[expect(clippy::cast_possible_truncation, reason = "ranges in metres")]
            let range_m = (
                self.cfg.depth_sensor.min_depth_m as f32,
                self.cfg.depth_sensor.max_depth_m as f32,
            );
            t.gt = Some(score_against_truth(
                truth, registered, &small, w, ht, crop, rc, &params, range_m,
            ));
        }
        tracing::debug!(
            sequence = seq,
            compute_ms = t.compute_ms,
            valid_outputs,
            "sample published"
        );
        Ok(())
    }

    fn stats(&self, sub: &StackSubscriber) -> Vec<(&'static str, f64)> {
        let t = &self.totals;
        let mut v = sub.counters().stats_entries();
        #[expect(clippy::cast_precision_loss, reason = "counters")]
        v.extend([
            ("samples_published", t.published as f64),
            ("stacks_skipped", t.skipped as f64),
            ("stacks_without_depth", t.without_depth as f64),
            ("geometry_changes", t.geometry_changes as f64),
            ("compute_ms", t.compute_ms),
            ("latency_ms", t.latency_ms),
            ("registered_px", t.clean.valid_in as f64),
            ("flying_removed_px", t.clean.flying as f64),
            ("opened_removed_px", t.clean.opened as f64),
            ("valid_outputs", f64::from(t.valid_outputs)),
        ]);
        if let Some(g) = &t.gt {
            v.push(("gt_full_median_rel", g.full_median_rel));
            v.push(("gt_full_coverage", g.full_coverage));
            v.push(("gt_out_median_rel", g.out_median_rel));
            v.push(("gt_out_coverage", g.out_coverage));
        }
        v
    }
}

/// `focus-register`.
pub fn run(cfg: &Config) -> Result<(), Failure> {
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    let node = process::node("focus-register", cfg)?;
    let stats = StatsPublisher::new(&node, &names, "focus-register").or_exit(Exit::Ipc)?;
    let mut sub = StackSubscriber::new(&names, cfg.publish.subscriber_buffer);
    let mut consumer = Consumer {
        cfg,
        node: &node,
        names,
        params: cfg.register.clean_params(),
        registration: Registration::new(),
        work: None,
        totals: Totals::default(),
        warn: Warnings {
            no_depth: RateLimiter::new(Duration::from_secs(10)),
            no_calibration: RateLimiter::new(Duration::from_secs(10)),
            bad_stack: RateLimiter::new(Duration::from_secs(5)),
            publish: RateLimiter::new(Duration::from_secs(5)),
        },
    };
    let (intrinsics_from, pose_from) = cfg.register.calibration_sources();
    if let Some(k) = cfg.register.webcam_intrinsics {
        if (k.width, k.height) != (cfg.camera.width, cfg.camera.height) {
            return Err(Failure::new(
                Exit::Config,
                anyhow::anyhow!(
                    "register.camera-info describes a {}×{} image but camera.width × \
                     camera.height is {}×{}: calibrate the webcam at the resolution it streams",
                    k.width,
                    k.height,
                    cfg.camera.width,
                    cfg.camera.height
                ),
            ));
        }
    }
    tracing::info!(
        webcam_intrinsics = intrinsics_from,
        webcam_from_kinect = pose_from,
        "registration calibration in force"
    );
    tracing::info!(
        prefix = %cfg.publish.prefix,
        input = format!("{}x{}", cfg.register.input_width, cfg.register.input_height),
        output = format!("{}x{}", cfg.register.output_width, cfg.register.output_height),
        "waiting for stacks with depth"
    );
    let interval = Duration::from_millis(cfg.publish.stats_interval_ms);
    let result = consume(&node, &mut sub, &stats, interval, &mut consumer);
    let c = sub.counters();
    tracing::info!(
        received = c.received,
        published = consumer.totals.published,
        missed = c.missed,
        skipped = consumer.totals.skipped,
        without_depth = consumer.totals.without_depth,
        malformed = c.malformed,
        checksum_mismatches = c.checksum_mismatches,
        "focus-register stopped"
    );
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use focusd_core::config::{LensPreset, RegisterConfig};
    use focusd_core::device::DepthSensor;
    use focusd_core::sample::clean;
    use focusd_sim::{SimCamera, SimKinect, SimRig};

    /// Registered, cleaned depth of the simulated Kinect (the median of 9 noisy frames, as the
    /// daemon sends) against the webcam's exact depth, over the pixels the Kinect can measure
    /// at all (its noise-free valid depth, registered the same way) inside the sensor's range
    /// and away from occlusion edges.
    fn accuracy(preset: LensPreset) -> (f64, f64, f64, f64) {
        let rig = SimRig {
            preset,
            realtime: false,
            ..SimRig::default()
        };
        let cam = SimCamera::new(&rig).unwrap();
        let mut kinect = SimKinect::new(&rig).unwrap();
        let (webcam, info) = (cam.intrinsics(), kinect.info());
        let pose = info.webcam_from_kinect.unwrap();
        let pixels = kinect.noise_free_depth_m().len();
        let frames: Vec<Vec<f32>> = (0..9)
            .map(|_| kinect.next_frame().unwrap().depth_m)
            .collect();
        let mut median_depth = vec![0.0f32; pixels];
        for (i, m) in median_depth.iter_mut().enumerate() {
            let mut v: Vec<f32> = frames
                .iter()
                .map(|f| f[i])
                .filter(|&z| is_valid(z))
                .collect();
            if !v.is_empty() {
                let mid = (v.len() - 1) / 2;
                *m = *v.select_nth_unstable_by(mid, f32::total_cmp).1;
            }
        }
        let (w, h) = (webcam.width, webcam.height);
        let mut reg = Registration::new();
        let mut seen = vec![0.0f32; (w * h) as usize];
        reg.register_dense(
            kinect.noise_free_depth_m(),
            &info.intrinsics,
            &pose,
            &webcam,
            &mut seen,
        )
        .unwrap();
        let mut registered = vec![0.0f32; (w * h) as usize];
        reg.register_dense(
            &median_depth,
            &info.intrinsics,
            &pose,
            &webcam,
            &mut registered,
        )
        .unwrap();
        let r = RegisterConfig::default();
        let params = r.clean_params();
        clean(&mut registered, w, h, &params);
        let crop = Crop::centred(w, h, r.input_width, r.input_height);
        // What the sensor cannot see is not the registration's to find.
        let truth: Vec<f32> = cam
            .truth_depth_m()
            .iter()
            .zip(&seen)
            .map(|(&t, &s)| if is_valid(s) { t } else { 0.0 })
            .collect();
        let no = (w * h) as usize;
        let mut small = vec![0.0f32; (r.output_width * r.output_height) as usize];
        let mut support = vec![0u16; small.len()];
        downsample_valid(
            &registered,
            w,
            crop,
            r.output_width,
            r.output_height,
            &params,
            &mut small,
            &mut support,
        );
        assert_eq!(truth.len(), no);
        let g = score_against_truth(
            &truth,
            &registered,
            &small,
            w,
            h,
            crop,
            &r,
            &params,
            (0.5, 4.5),
        );
        eprintln!(
            "{preset:?}: full resolution median rel error {:.5}, coverage {:.4}; {}x{} median rel \
             error {:.5}, coverage {:.4}",
            g.full_median_rel,
            g.full_coverage,
            r.output_width,
            r.output_height,
            g.out_median_rel,
            g.out_coverage
        );
        (
            g.full_median_rel,
            g.full_coverage,
            g.out_median_rel,
            g.out_coverage,
        )
    }

    #[test]
    fn registered_depth_matches_the_simulators_exact_depth_for_both_presets() {
        for preset in [LensPreset::Dslr, LensPreset::C920] {
            let (full_rel, full_cov, out_rel, out_cov) = accuracy(preset);
            assert!(
                full_rel <= 0.01 && full_cov >= 0.95,
                "{preset:?}: {full_rel} {full_cov}"
            );
            assert!(
                out_rel <= 0.01 && out_cov >= 0.95,
                "{preset:?}: {out_rel} {out_cov}"
            );
        }
    }
}
