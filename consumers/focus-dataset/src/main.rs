//! `focus-dataset`: registered samples (`{prefix}/sample`, from `focus-register`) into
//! `WebDataset` tar shards that numpy, PIL and Python's `tarfile` read with no project code.
//!
//! Each sample is `<key>.stack.npy`, `<key>.depth.npy`, `<key>.mask.npy`, `<key>.support.npy`
//! and `<key>.json`, keyed `<capture>-<source sequence>`; shards are `focusd-NNNNNN.tar`,
//! closed after `[dataset] shard-max-samples` samples or `shard-max-mib` MiB, and listed with
//! their sample count and SHA-256 in `manifest.json`, which also holds the calibration, the
//! train/test split by capture and every gap in the samples' sequence.
//!
//! Crash safety: see `shards`. A restart removes the unfinished shard a crash left, resumes
//! with a new shard and a new capture. **Disk full** (or any write error): the writer stops,
//! logs what failed, leaves every listed shard valid and exits 1; the unfinished shard is not
//! listed (and is removed at the next start). SIGTERM finishes and lists the open shard, exit 0,
//! as does reaching `--max-samples`.
#![forbid(unsafe_code)]

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use clap::Parser;
use focusd_core::config::Config;
use focusd_node::ipc::{termination_requested, IpcNode};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{systemd, RateLimiter, SampleSubscriber, StatsPublisher};
use focusd_node::{Next, StackSubscriber};
use focusd_shm_schema::{fourcc_name, SampleView, ServiceNames, StackView, SAMPLE_FLAG_LENS};
use ndarray_npy::WriteNpyExt;

use focus_dataset::shards::{self, shard_name, Gap, Manifest, ShardWriter};

#[derive(Debug, Parser)]
#[command(
    name = "focus-dataset",
    version,
    about = "Writes focus-register's samples into crash-safe WebDataset tar shards"
)]
struct Cli {
    /// Configuration file; without it, /etc/focusd/focusd.toml if present, else defaults.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Override publish.prefix.
    #[arg(long)]
    prefix: Option<String>,
    /// Override dataset.dir.
    #[arg(long)]
    dir: Option<PathBuf>,
    /// Override dataset.capture.
    #[arg(long)]
    capture: Option<String>,
    /// Stop after writing this many samples (the last shard finished and listed, exit 0).
    #[arg(long)]
    max_samples: Option<u64>,
}

/// The `.npy` bytes of an array.
fn npy<A, D>(a: &ndarray::ArrayBase<A, D>) -> Result<Vec<u8>>
where
    A: ndarray::Data,
    A::Elem: ndarray_npy::WritableElement,
    D: ndarray::Dimension,
{
    let mut out = Vec::new();
    a.write_npy(&mut out)
        .context("cannot encode an array as .npy")?;
    Ok(out)
}

/// A source stack kept for its sample (`[dataset] raw-stacks`): its members, encoded, and
/// what they hold for the sample's JSON.
#[derive(Debug)]
struct RawStack {
    sequence: u64,
    members: Vec<(&'static str, Vec<u8>)>,
    meta: serde_json::Value,
}

impl RawStack {
    /// The stack's slices (dense, in their wire format), the depth sensor's depth and the
    /// ground truth, as `.npy`.
    fn new(v: &StackView<'_>) -> Result<Self> {
        let h = v.header();
        let (n, width, height) = (v.len(), h.width as usize, h.height as usize);
        let format = v.slice_format();
        let bpp = format.bytes_per_pixel();
        let shape = (n, height, width, bpp);
        // Rows without padding are encoded straight from shared memory; padded ones packed once.
        let raw = if h.row_stride_bytes as usize == width * bpp {
            npy(&ndarray::ArrayView4::from_shape(shape, v.slices_bytes()).context("raw slices")?)?
        } else {
            let mut packed = Vec::with_capacity(n * width * height * bpp);
            for i in 0..n {
                packed
                    .extend_from_slice(&v.packed_slice(i).context("a slice the header promises")?);
            }
            npy(&ndarray::Array4::from_shape_vec(shape, packed).context("raw slices")?)?
        };
        let mut members = vec![("raw.npy", raw)];
        let (dw, dh) = (h.depth_meta.width as usize, h.depth_meta.height as usize);
        if let Some(d) = v.depth_m() {
            let d = ndarray::ArrayView2::from_shape((dh, dw), d).context("raw depth")?;
            members.push(("raw_depth.npy", npy(&d)?));
        }
        if let Some(t) = v.ground_truth_m() {
            let t = ndarray::ArrayView2::from_shape((height, width), t).context("ground truth")?;
            members.push(("raw_ground_truth.npy", npy(&t)?));
        }
        let meta = serde_json::json!({
            "format": fourcc_name(format.fourcc()),
            "shape": [n, height, width, bpp],
            "depth_sensor": v.depth_m().map(|_| [dh, dw]),
            "ground_truth": v.ground_truth_m().is_some(),
        });
        Ok(Self {
            sequence: h.sequence,
            members,
            meta,
        })
    }
}

/// The last source stacks, waiting for their samples (which come after them, once
/// `focus-register` is done): oldest first, at most [`RawCache::MAX_STACKS`] and
/// [`RawCache::MAX_BYTES`]. A daemon that publishes faster than `focus-register` registers
/// (the simulator unpaced) is many stacks ahead by the time a sample comes; what falls out
/// is counted as `raw_stacks_missing`.
#[derive(Debug, Default)]
struct RawCache {
    stacks: std::collections::VecDeque<RawStack>,
    bytes: usize,
}

impl RawCache {
    /// Stacks kept at most.
    const MAX_STACKS: usize = 64;
    /// Encoded bytes kept at most (the newest stack is kept whatever its size).
    const MAX_BYTES: usize = 256 << 20;

    fn size(r: &RawStack) -> usize {
        r.members.iter().map(|(_, m)| m.len()).sum()
    }

    fn push(&mut self, r: RawStack) {
        if self.stacks.back().is_some_and(|b| r.sequence <= b.sequence) {
            // The daemon restarted: what is kept belongs to its previous run.
            self.stacks.clear();
            self.bytes = 0;
        }
        self.bytes += Self::size(&r);
        self.stacks.push_back(r);
        while self.stacks.len() > 1
            && (self.stacks.len() > Self::MAX_STACKS || self.bytes > Self::MAX_BYTES)
        {
            self.pop_front();
        }
    }

    fn pop_front(&mut self) -> Option<RawStack> {
        let r = self.stacks.pop_front()?;
        self.bytes -= Self::size(&r);
        Some(r)
    }

    /// The stack of sample `sequence`; older ones are dropped (their samples will not come).
    fn take(&mut self, sequence: u64) -> Option<RawStack> {
        while self.stacks.front().is_some_and(|f| f.sequence < sequence) {
            self.pop_front();
        }
        if self.stacks.front().is_some_and(|f| f.sequence == sequence) {
            return self.pop_front();
        }
        None
    }
}

/// The members of one sample.
fn members(
    v: &SampleView<'_>,
    capture: &str,
    raw: Option<RawStack>,
) -> Result<Vec<(&'static str, Vec<u8>)>> {
    let h = v.header();
    let n = h.slice_count as usize;
    let (ih, iw) = (h.input_height as usize, h.input_width as usize);
    let (oh, ow) = (h.output_height as usize, h.output_width as usize);
    let stack = ndarray::ArrayView4::from_shape((n, ih, iw, 3), v.slices())
        .context("slices block against its header")?;
    let depth = ndarray::ArrayView2::from_shape((oh, ow), v.depth_m()).context("depth block")?;
    let mask = ndarray::ArrayView2::from_shape((oh, ow), v.mask()).context("mask block")?;
    let support = ndarray::ArrayView2::from_shape((oh, ow), v.support()).context("support")?;
    let lens = (h.flags & SAMPLE_FLAG_LENS != 0).then(|| {
        serde_json::json!({
            "focal_length_mm": h.lens.focal_length_mm,
            "f_number": h.lens.f_number,
            "pixel_pitch_um": h.lens.pixel_pitch_um,
            "sensor_distance_at_min_mm": h.lens.sensor_distance_at_min_mm,
            "sensor_distance_at_max_mm": h.lens.sensor_distance_at_max_mm,
            "control_min": h.lens.control_min,
            "control_max": h.lens.control_max,
            "breathing_per_control": h.lens.breathing_per_control,
        })
    });
    let k = &h.intrinsics;
    let meta = serde_json::json!({
        "schema_version": shards::SCHEMA_VERSION,
        "sequence": h.source_sequence,
        "capture": capture,
        "focus_controls": &h.focus_controls[..n],
        "focus_distances_m": &h.focus_distances_m[..n],
        "lens": lens,
        "intrinsics": {"width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy,
                       "cx": k.cx, "cy": k.cy, "distortion": k.distortion},
        "crop": [h.crop_x0, h.crop_y0, h.crop_width, h.crop_height],
        "valid_outputs": h.valid_outputs,
        "sweep_start_nanos": h.sweep_start_nanos,
        "sweep_end_nanos": h.sweep_end_nanos,
        "stack_sent_nanos": h.stack_sent_nanos,
        "sample_sent_nanos": h.published_nanos,
        "raw": raw.as_ref().map(|r| &r.meta),
    });
    let mut out = vec![
        ("stack.npy", npy(&stack)?),
        ("depth.npy", npy(&depth)?),
        ("mask.npy", npy(&mask)?),
        ("support.npy", npy(&support)?),
        ("json", serde_json::to_vec(&meta).context("sample JSON")?),
    ];
    out.extend(raw.into_iter().flat_map(|r| r.members));
    Ok(out)
}

/// The directory, created owner-only; unfinished shards of a crash removed.
fn prepare_dir(dir: &Path) -> Result<usize> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
        .with_context(|| format!("cannot make {} owner-only", dir.display()))?;
    let mut removed = 0;
    for e in std::fs::read_dir(dir).with_context(|| format!("cannot list {}", dir.display()))? {
        let path = e?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.ends_with(".tar.partial") || name == "manifest.json.tmp" {
            std::fs::remove_file(&path)
                .with_context(|| format!("cannot remove {}", path.display()))?;
            removed += 1;
        }
    }
    Ok(removed)
}

/// The writer's state.
struct Writer {
    dir: PathBuf,
    cfg: focusd_core::config::DatasetConfig,
    manifest: Manifest,
    shard: Option<ShardWriter>,
    capture_index: u64,
    capture: Option<String>,
    last_sequence: Option<u64>,
    written: u64,
    gaps_missing: u64,
    /// Samples refused by validation or failing to be received (warned, rate-limited).
    refused: u64,
    /// Source stacks kept for their samples, with `[dataset] raw-stacks`.
    raw: Option<RawCache>,
    /// Samples written without their source stack although `raw-stacks` asked for it.
    raw_missing: u64,
}

impl Writer {
    fn capture_name(&self) -> String {
        format!("{}-{:03}", self.cfg.capture, self.capture_index)
    }

    /// Writes one sample; `Err` ends the process (nothing listed is harmed).
    fn write(&mut self, v: &SampleView<'_>) -> Result<()> {
        let seq = v.header().source_sequence;
        let raw = self.raw.as_mut().and_then(|c| c.take(seq));
        if self.raw.is_some() && raw.is_none() {
            self.raw_missing += 1;
            self.manifest.raw_stacks_missing += 1;
        }
        match (self.capture.as_ref(), self.last_sequence) {
            (Some(_), Some(last)) if seq <= last => {
                // The daemon restarted: a new scene, a new capture.
                self.capture_index += 1;
                self.capture = None;
            }
            (Some(c), Some(last)) if seq > last + 1 => {
                let missing = seq - last - 1;
                self.gaps_missing += missing;
                self.manifest.gaps.push(Gap {
                    capture: c.clone(),
                    after_sequence: last,
                    missing,
                });
            }
            _ => {}
        }
        if self.capture.is_none() {
            let c = self.capture_name();
            tracing::info!(capture = c, "new capture");
            self.manifest.note_capture(&c);
            self.capture = Some(c);
        }
        self.last_sequence = Some(seq);
        let capture = self.capture.clone().unwrap_or_default();
        if self.manifest.calibration.is_null() {
            let h = v.header();
            let k = &h.intrinsics;
            self.manifest.calibration = serde_json::json!({
                "webcam_intrinsics": {"width": k.width, "height": k.height, "fx": k.fx,
                    "fy": k.fy, "cx": k.cx, "cy": k.cy, "distortion": k.distortion},
                "input": [h.input_width, h.input_height],
                "output": [h.output_width, h.output_height],
                "crop": [h.crop_x0, h.crop_y0, h.crop_width, h.crop_height],
                "slices": h.slice_count,
                "lens_focal_length_mm": h.lens.focal_length_mm,
                "lens_f_number": h.lens.f_number,
            });
        }
        let parts = members(v, &capture, raw)?;
        if self.shard.is_none() {
            let index = self.manifest.shards.len() as u64;
            self.shard = Some(ShardWriter::create(&self.dir, index)?);
        }
        let key = format!("{capture}-{seq:08}");
        if let Some(shard) = self.shard.as_mut() {
            shard.append(&key, &capture, parts)?;
            self.written += 1;
            let full = shard.samples() >= u64::from(self.cfg.shard_max_samples)
                || shard.bytes() >= u64::from(self.cfg.shard_max_mib) << 20;
            if full {
                self.close_shard()?;
            }
        }
        Ok(())
    }

    /// Finishes, lists and syncs the open shard (if it holds anything).
    fn close_shard(&mut self) -> Result<()> {
        let Some(shard) = self.shard.take() else {
            return Ok(());
        };
        if shard.samples() == 0 {
            return Ok(());
        }
        let entry = shard.finish(&self.dir)?;
        tracing::info!(shard = entry.name, samples = entry.samples, "shard written");
        self.manifest.shards.push(entry);
        self.manifest.store(&self.dir)
    }

    /// Keeps the source stacks that have arrived until their samples come (focus-register
    /// takes a while); a stack that cannot be read is warned about and its sample will be
    /// counted in `raw_stacks_missing`.
    fn keep_raw_stacks(&mut self, stacks: &mut StackSubscriber, node: &IpcNode) {
        while let Ok(Next::Stack(s)) = stacks.next(node, Duration::from_millis(1)) {
            match RawStack::new(&s.view()) {
                Ok(r) => {
                    if let Some(c) = self.raw.as_mut() {
                        c.push(r);
                    }
                }
                Err(e) => tracing::warn!("cannot keep stack {}: {e:#}", s.header().sequence),
            }
        }
    }

    fn stats(&self) -> Vec<(&'static str, f64)> {
        #[expect(clippy::cast_precision_loss, reason = "counters")]
        let v = vec![
            ("samples_written", self.written as f64),
            ("shards_written", self.manifest.shards.len() as f64),
            ("samples_missing", self.gaps_missing as f64),
            ("samples_refused", self.refused as f64),
            ("raw_stacks_missing", self.raw_missing as f64),
            ("capture_index", self.capture_index as f64),
        ];
        v
    }
}

fn open_samples(node: &IpcNode, names: &ServiceNames) -> Result<Option<SampleSubscriber>, Failure> {
    let mut log = RateLimiter::new(Duration::from_secs(30));
    loop {
        match SampleSubscriber::open(node, names) {
            Ok(s) => return Ok(Some(s)),
            Err(e) => {
                if log.allow().is_some() {
                    tracing::info!("waiting for focus-register's samples: {e}");
                }
            }
        }
        systemd::watchdog();
        if termination_requested(node)
            || focusd_node::ipc::wait(node, Duration::from_millis(500)).is_err()
        {
            return Ok(None);
        }
    }
}

/// The dataset directory made ready, its manifest, and the next capture's number: a restart
/// resumes with a new shard and a new capture after everything already listed.
fn resume(dcfg: &focusd_core::config::DatasetConfig) -> Result<(Manifest, u64), Failure> {
    let dir = &dcfg.dir;
    let removed = prepare_dir(dir).or_exit(Exit::Runtime)?;
    if removed > 0 {
        tracing::warn!(
            removed,
            "removed the unfinished files a crash left; listed shards are intact"
        );
    }
    let manifest = Manifest::load(dir)
        .or_exit(Exit::Config)?
        .unwrap_or_else(|| Manifest::new(dcfg.test_fraction, dcfg.split_seed));
    let prefix = format!("{}-", dcfg.capture);
    let capture_index = manifest
        .split
        .train
        .iter()
        .chain(&manifest.split.test)
        .filter(|c| c.starts_with(&prefix))
        .count() as u64;
    tracing::info!(
        dir = %dir.display(),
        shards = manifest.shards.len(),
        next_shard = shard_name(manifest.shards.len() as u64),
        "dataset ready"
    );
    Ok((manifest, capture_index))
}

/// `[dataset]` with the command line's overrides, validated with the rest.
fn dataset_config(cfg: &Config, cli: &Cli) -> Result<focusd_core::config::DatasetConfig, Failure> {
    let mut checked = cfg.clone();
    if let Some(d) = &cli.dir {
        checked.dataset.dir.clone_from(d);
    }
    if let Some(c) = &cli.capture {
        checked.dataset.capture.clone_from(c);
    }
    checked.validate().or_exit(Exit::Config)?;
    Ok(checked.dataset)
}

fn run(cfg: &Config, cli: &Cli) -> Result<(), Failure> {
    let dcfg = dataset_config(cfg, cli)?;
    let (manifest, capture_index) = resume(&dcfg)?;
    let dir = dcfg.dir.clone();
    let dcfg_raw = dcfg.raw_stacks;
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    let node = process::node("focus-dataset", cfg)?;
    let stats = StatsPublisher::new(&node, &names, "focus-dataset").or_exit(Exit::Ipc)?;
    let mut w = Writer {
        dir,
        cfg: dcfg,
        manifest,
        shard: None,
        capture_index,
        capture: None,
        last_sequence: None,
        written: 0,
        gaps_missing: 0,
        refused: 0,
        raw: dcfg_raw.then(RawCache::default),
        raw_missing: 0,
    };
    let mut refused_log = RateLimiter::new(Duration::from_secs(5));
    systemd::ready();
    let Some(sub) = open_samples(&node, &names)? else {
        return Ok(());
    };
    let mut raw_stacks = dcfg_raw.then(|| StackSubscriber::new(&names, 2));
    tracing::info!(
        service = %names.sample(),
        raw_stacks = dcfg_raw,
        "writing samples"
    );
    let interval = Duration::from_millis(cfg.publish.stats_interval_ms);
    let mut last_stats = Instant::now();
    let result = loop {
        if termination_requested(&node) {
            break Ok(());
        }
        if let Some(stacks) = raw_stacks.as_mut() {
            w.keep_raw_stacks(stacks, &node);
        }
        let wait = if raw_stacks.is_some() { 20 } else { 500 };
        match sub.next(Duration::from_millis(wait)) {
            Ok(Some(s)) => {
                let v = match SampleView::new(s.user_header(), s.payload()) {
                    Ok(v) => v,
                    Err(e) => break Err(Failure::new(Exit::Runtime, anyhow::anyhow!(e))),
                };
                if let Err(e) = w.write(&v) {
                    break Err(Failure::new(
                        Exit::Runtime,
                        e.context(
                            "stopped writing (a full disk?); every shard in manifest.json is \
                             complete, the unfinished one is not listed",
                        ),
                    ));
                }
                if cli.max_samples.is_some_and(|m| w.written >= m) {
                    tracing::info!(samples = w.written, "--max-samples reached");
                    break Ok(());
                }
            }
            Ok(None) => {}
            Err(e) => {
                w.refused += 1;
                if let Some(suppressed) = refused_log.allow() {
                    tracing::warn!(suppressed, refused = w.refused, "{e}");
                }
            }
        }
        systemd::watchdog();
        if last_stats.elapsed() >= interval {
            last_stats = Instant::now();
            let _ = stats.publish(&w.stats());
        }
    };
    systemd::stopping();
    let closed = if result.is_ok() {
        w.close_shard().or_exit(Exit::Runtime)
    } else {
        Ok(())
    };
    let _ = stats.publish(&w.stats());
    tracing::info!(
        samples = w.written,
        shards = w.manifest.shards.len(),
        missing = w.gaps_missing,
        refused = w.refused,
        raw_stacks_missing = w.raw_missing,
        "focus-dataset stopped"
    );
    result.and(closed)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    process::main("info", || {
        let cfg = process::load_config(cli.config.as_deref(), cli.prefix.as_deref())?;
        run(&cfg, &cli)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stack(sequence: u64, bytes: usize) -> RawStack {
        RawStack {
            sequence,
            members: vec![("raw.npy", vec![0; bytes])],
            meta: serde_json::Value::Null,
        }
    }

    #[test]
    fn the_raw_cache_keeps_the_newest_stacks_within_its_bounds() {
        let mut c = RawCache::default();
        for s in 0..100 {
            c.push(stack(s, 1000));
        }
        assert_eq!(c.stacks.len(), RawCache::MAX_STACKS);
        assert!(c.take(20).is_none(), "fell out");
        assert_eq!(c.take(90).map(|r| r.sequence), Some(90));
        // Older ones went with it; newer ones stay.
        assert_eq!(c.stacks.front().map(|r| r.sequence), Some(91));
        assert_eq!(c.bytes, 9 * 1000);
        // Large stacks: bounded by bytes, the newest always kept.
        let big = RawCache::MAX_BYTES / 3;
        for s in 100..110 {
            c.push(stack(s, big));
        }
        assert_eq!(c.stacks.len(), 3);
        c.push(stack(110, RawCache::MAX_BYTES * 2));
        assert_eq!(c.stacks.len(), 1);
        // A restarted daemon starts the cache over.
        c.push(stack(5, 10));
        assert_eq!((c.stacks.len(), c.bytes), (1, 10));
    }
}
