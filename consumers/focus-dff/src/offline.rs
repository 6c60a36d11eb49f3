//! `focus-dff offline INPUT… --out DIR`: the consumer's depth from focus on recorded stacks,
//! with the consumer's own checks and the same `[dff]` → [`DffParams`] mapping, so an offline
//! result is what the live consumer would have published for that stack. An input is
//!
//! * a stack record (from `focusctl dump` or `focus-sim render`): its result is the record
//!   plus `depth.npy`, `confidence.npy` (and previews, an error picture when the record has
//!   ground truth) under `DIR/<record's name>`; `focusctl score` scores them;
//! * a dataset directory (from `focus-dataset` with `[dataset] raw-stacks`): every sample of
//!   the chosen split (`--split`, the test captures by default) is run on its source stack,
//!   and `DIR/<dataset's name>/` gets per sample `KEY.depth.npy` and `KEY.confidence.npy`
//!   (full resolution), `KEY.depth.png`, and `KEY.depth_out.npy` (the depth brought to the
//!   sample's output grid by the registration's own [`downsample_valid`], so it compares with
//!   the sample's `depth.npy` and a model's output), plus `offline.json` listing them with
//!   coverage, relative error and time per sample. `python -m focusd_training evaluate` scores these.

use std::borrow::Cow;
use std::collections::HashSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context};
use focus_dataset::read::{DatasetReader, RawSlices, ShardSample, SplitChoice, Visit};
use focusd_core::config::Config;
use focusd_core::depthmap::score;
use focusd_core::geometry::Intrinsics;
use focusd_core::sample::{downsample_valid, Crop};
use focusd_dff::{DepthFromFocus, DffParams, FocalStack};
use focusd_node::process::{Exit, Failure, OrExit};
use focusd_record::files::{
    check_output_dir, create_private_dir, save_png_private, write_json_private, write_private,
};
use focusd_record::{pictures, DepthMap, LensRecord, Record};

use crate::common;

/// What `offline` was asked for.
pub struct OfflineOptions {
    /// Record directories.
    pub records: Vec<PathBuf>,
    /// Where the results go.
    pub out: PathBuf,
    /// Method name written into each result.
    pub method: String,
    /// Which captures of a dataset input to run on.
    pub split: SplitChoice,
}

/// Runs depth from focus on every record.
///
/// # Errors
/// [`Exit::Config`] for an unusable record (named, with the reason) or two records of one
/// name; [`Exit::Runtime`] when a result cannot be written.
pub fn offline(cfg: &Config, opts: &OfflineOptions) -> Result<(), Failure> {
    if opts.records.is_empty() {
        return Err(Failure::new(
            Exit::Config,
            anyhow!(
                "give at least one stack record directory (from focusctl dump or focus-sim \
                 render) or dataset directory (from focus-dataset with [dataset] raw-stacks)"
            ),
        ));
    }
    let mut seen = HashSet::new();
    let mut names = Vec::with_capacity(opts.records.len());
    for r in &opts.records {
        let name = record_name(r).or_exit(Exit::Config)?;
        if !seen.insert(name.clone()) {
            return Err(Failure::new(
                Exit::Config,
                anyhow!(
                    "two records are named {name:?}: their results would land in the same \
                     directory under --out; rename one"
                ),
            ));
        }
        names.push(name);
    }
    let params = DffParams::from_config(&cfg.dff);
    let mut dff: Option<DepthFromFocus> = None;
    for (path, name) in opts.records.iter().zip(&names) {
        if DatasetReader::is_dataset(path) {
            dataset(cfg, path, &opts.out.join(name), opts, (&params, &mut dff))?;
            continue;
        }
        let rec = Record::read(path)
            .with_context(|| format!("cannot read the stack record {}", path.display()))
            .or_exit(Exit::Config)?;
        let result = run_one(&rec, &params, &mut dff)
            .with_context(|| format!("{}: no depth from focus", path.display()))
            .or_exit(Exit::Config)?;
        let (map, far_bound, line) = result;
        let mut out = rec;
        out.meta.source = format!("{} → focus-dff offline", out.meta.source);
        out.meta.depth_method = Some(opts.method.clone());
        out.meta.depth_far_bound_m = far_bound;
        out.depth = Some(map);
        let dest = opts.out.join(name);
        out.write(&dest)
            .with_context(|| format!("cannot write {}", dest.display()))
            .or_exit(Exit::Runtime)?;
        println!("{}: {line} → {}", path.display(), dest.display());
    }
    Ok(())
}

type OneResult = (DepthMap<'static>, Option<f32>, String);

/// What one stack's depth from focus gave, with its summary line.
struct Computed {
    depth: Vec<f32>,
    /// Share of pixels with a depth.
    coverage: f64,
    confidence: Vec<f32>,
    far_bound_m: Option<f32>,
    line: String,
}

/// The checked focus controls of slices taken at `controls` (integers, as stacks carry them).
fn integer_controls(controls: &[f64], what: impl Fn(usize) -> String) -> anyhow::Result<Vec<i32>> {
    if let Some((i, c)) = controls
        .iter()
        .enumerate()
        .find(|(_, c)| (**c - c.round()).abs() > 1e-6)
    {
        anyhow::bail!(
            "{} was taken at the fractional focus control {c}, which no stack can carry; \
             render it again with this focus-sim (it plans integer controls)",
            what(i)
        );
    }
    #[expect(
        clippy::cast_possible_truncation,
        reason = "controls are small integers"
    )]
    let rounded = controls.iter().map(|c| c.round() as i32).collect();
    common::checked_controls(rounded)
}

/// The consumer's depth from focus on one stack: the lens checks, breathing alignment about
/// the principal point, the computation, and a summary line (scored when `truth` is given).
fn compute(
    slices: &FocalStack<'_>,
    lens: Option<LensRecord>,
    principal: (f64, f64),
    truth: Option<&[f32]>,
    (params, slot): (&DffParams, &mut Option<DepthFromFocus>),
) -> anyhow::Result<Computed> {
    let controls = slices.controls();
    let (lens, breathing) =
        common::checked_lens(lens.map(|l| (l.model(), l.breathing_per_control)), controls)?;
    let (width, height) = (slices.width(), slices.height());
    let dff = match slot {
        Some(d) if (d.width(), d.height()) == (width, height) => d,
        slot => slot.insert(DepthFromFocus::new(width, height, params.clone())?),
    };
    dff.set_alignment(common::alignment_about(
        principal, &lens, breathing, controls,
    ));
    let n = width as usize * height as usize;
    let (mut depth, mut confidence) = (vec![0.0_f32; n], vec![0.0_f32; n]);
    let stats = dff.compute(slices, &lens, &mut depth, &mut confidence)?;
    let mut line = format!(
        "{} slices, coverage {:.1} %",
        controls.len(),
        100.0 * stats.coverage()
    );
    if let Some(s) = dff.noise_sigma() {
        let _ = write!(line, ", noise σ {s:.2} DN");
    }
    if let (Some(b), true) = (dff.far_bound_m(), stats.farther > 0) {
        #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
        let share = 100.0 * stats.farther as f64 / stats.pixels.max(1) as f64;
        let _ = write!(line, ", {share:.1} % farther than {b:.2} m");
    }
    if let Some(t) = truth {
        let s = score(&depth, None, 0.0, t);
        let _ = write!(line, ", AbsRel {:.4} against ground truth", s.abs_rel);
    }
    Ok(Computed {
        coverage: stats.coverage(),
        depth,
        confidence,
        far_bound_m: dff.far_bound_m().filter(|_| stats.farther > 0),
        line,
    })
}

/// Depth and confidence of one record, through the consumer's checks.
fn run_one(
    rec: &Record<'_>,
    params: &DffParams,
    slot: &mut Option<DepthFromFocus>,
) -> anyhow::Result<OneResult> {
    let m = &rec.meta;
    let focus: Vec<f64> = m.slices.iter().map(|s| s.focus_control).collect();
    let controls = integer_controls(&focus, |i| format!("slice {}", m.slices[i].file))?;
    let principal = m
        .intrinsics
        .map_or((f64::from(m.width) / 2.0, f64::from(m.height) / 2.0), |k| {
            (k.cx, k.cy)
        });
    let packed: Vec<u8> = rec.slices.iter().flat_map(|s| s.iter().copied()).collect();
    let stack = FocalStack::packed(&packed, m.width, m.height, &controls)?;
    let c = compute(
        &stack,
        m.lens,
        principal,
        rec.ground_truth_m.as_deref(),
        (params, slot),
    )?;
    Ok((
        DepthMap {
            depth_m: Cow::Owned(c.depth),
            confidence: Cow::Owned(c.confidence),
        },
        c.far_bound_m,
        c.line,
    ))
}

/// The name a record's result gets under `--out`: its directory's name.
fn record_name(path: &Path) -> anyhow::Result<String> {
    let canonical = path
        .canonicalize()
        .with_context(|| format!("stack record {}", path.display()))?;
    canonical
        .file_name()
        .and_then(|n| n.to_str())
        .map(str::to_owned)
        .ok_or_else(|| {
            anyhow!(
                "{} has no directory name to name its result by",
                path.display()
            )
        })
}

/// What `offline.json` says of one sample.
#[derive(Debug, serde::Serialize)]
struct SampleResult {
    key: String,
    capture: String,
    /// Share of the full-resolution pixels with a depth.
    coverage: f64,
    /// Against the simulator's exact depth over the sample's crop (full resolution), when the
    /// dataset kept it: mean relative error over the pixels with a depth.
    abs_rel_full: Option<f64>,
    /// Share of the output grid with a depth.
    coverage_out: f64,
    /// Against the sample's registered depth at the output grid: mean relative error over the
    /// cells both have.
    abs_rel_out: Option<f64>,
    /// Depth from focus alone, milliseconds.
    compute_millis: f64,
}

/// `offline.json`.
#[derive(Debug, serde::Serialize)]
struct DatasetResult {
    dataset: PathBuf,
    split: &'static str,
    method: String,
    /// Output grid (width, height) of `KEY.depth_out.npy`.
    output: Option<[usize; 2]>,
    samples: Vec<SampleResult>,
    /// Samples of the split that were written without their source stack (the dataset's
    /// `raw_stacks_missing`): no depth from focus for them.
    without_raw_stack: u64,
}

/// Runs every sample of a dataset's split; see the module documentation for what lands in
/// `dest`.
fn dataset(
    cfg: &Config,
    path: &Path,
    dest: &Path,
    opts: &OfflineOptions,
    (params, slot): (&DffParams, &mut Option<DepthFromFocus>),
) -> Result<(), Failure> {
    let reader = DatasetReader::open(path, opts.split).or_exit(Exit::Config)?;
    check_output_dir(dest)
        .map_err(|e| anyhow!("{} {}", dest.display(), e.0))
        .or_exit(Exit::Config)?;
    create_private_dir(dest)
        .with_context(|| format!("cannot create {}", dest.display()))
        .or_exit(Exit::Runtime)?;
    let mut result = DatasetResult {
        dataset: path.to_owned(),
        split: opts.split.name(),
        method: opts.method.clone(),
        output: None,
        samples: Vec::new(),
        without_raw_stack: 0,
    };
    let clean = cfg.register.clean_params();
    reader
        .visit(|s| {
            match one_sample(&s, dest, &clean, (params, &mut *slot))? {
                Some((r, out)) => {
                    result.output = Some(out);
                    result.samples.push(r);
                }
                None => result.without_raw_stack += 1,
            }
            Ok(())
        })
        .map_err(|v| match v {
            Visit::Read(e) => Failure::new(
                Exit::Config,
                e.context(format!("cannot read the dataset {}", path.display())),
            ),
            Visit::Visitor(f) => f,
        })?;
    if result.samples.is_empty() {
        return Err(Failure::new(
            Exit::Config,
            anyhow!(
                "{} has no {} sample with its source stack ({} without): depth from focus \
                 needs the stacks themselves; collect the dataset with `[dataset] raw-stacks = \
                 true`",
                path.display(),
                result.split,
                result.without_raw_stack
            ),
        ));
    }
    if result.without_raw_stack > 0 {
        tracing::warn!(
            samples = result.without_raw_stack,
            "samples of {} were written without their source stack: no depth from focus for them",
            path.display()
        );
    }
    let summary = dest.join("offline.json");
    write_json_private(&summary, &result)
        .with_context(|| format!("cannot write {}", summary.display()))
        .or_exit(Exit::Runtime)?;
    println!(
        "{}: {} samples ({} split, {} without their stack) → {}",
        path.display(),
        result.samples.len(),
        result.split,
        result.without_raw_stack,
        summary.display()
    );
    Ok(())
}

/// A sample's JSON field, parsed.
fn field<T: serde::de::DeserializeOwned>(s: &ShardSample, name: &str) -> anyhow::Result<T> {
    serde_json::from_value(s.meta[name].clone())
        .with_context(|| format!("{}: sample {}'s json field {name:?}", s.shard, s.key))
}

/// One sample: `None` when it has no source stack.
fn one_sample(
    sample: &ShardSample,
    dest: &Path,
    clean: &focusd_core::sample::CleanParams,
    dff: (&DffParams, &mut Option<DepthFromFocus>),
) -> Result<Option<(SampleResult, [usize; 2])>, Failure> {
    let bad = |e: anyhow::Error| {
        Failure::new(
            Exit::Config,
            e.context(format!("{}: sample {}", sample.shard, sample.key)),
        )
    };
    let Some(raw) = sample.raw_slices().map_err(bad)? else {
        return Ok(None);
    };
    let (controls, lens, principal, crop) = stack_facts(sample, &raw).map_err(bad)?;
    let (width, height) = (raw.width, raw.height);
    let (oh, ow, registered) = sample.registered_depth().map_err(bad)?;
    let truth = sample.f32_2d("raw_ground_truth.npy").map_err(bad)?;
    let stack = FocalStack::with_format(
        &raw.bytes,
        width,
        height,
        width as usize * raw.format.bytes_per_pixel(),
        &controls,
        raw.format,
    )
    .map_err(|e| bad(e.into()))?;
    if stack.slices() != raw.slices {
        return Err(bad(anyhow!(
            "raw.npy has {} slices, focus_controls {}",
            raw.slices,
            stack.slices()
        )));
    }
    let started = std::time::Instant::now();
    let computed = compute(&stack, lens, principal, None, dff).map_err(bad)?;
    let compute_millis = started.elapsed().as_secs_f64() * 1e3;
    let in_crop = |v: &[f32]| cropped(v, width, crop);
    let abs_rel_full = match &truth {
        Some((th, tw, t)) if (*tw, *th) == (width as usize, height as usize) => {
            Some(score(&in_crop(&computed.depth), None, 0.0, &in_crop(t)).abs_rel)
        }
        _ => None,
    };
    let (mut out, mut support) = (vec![0.0_f32; ow * oh], vec![0_u16; ow * oh]);
    #[expect(clippy::cast_possible_truncation, reason = "output grids are small")]
    let valid_out = downsample_valid(
        &computed.depth,
        width,
        crop,
        ow as u32,
        oh as u32,
        clean,
        &mut out,
        &mut support,
    );
    let abs_rel_out = score(&out, None, 0.0, &registered).abs_rel;
    write_results(
        dest,
        &sample.key,
        (width, height, &computed),
        (ow, oh, &out),
    )?;
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let coverage_out = valid_out as f64 / (ow * oh).max(1) as f64;
    println!(
        "{}: {}, AbsRel {} full resolution, {} at {ow}×{oh} ({:.0} % covered), {compute_millis:.0} ms",
        sample.key,
        computed.line,
        abs_rel_full.map_or("–".to_owned(), |a| format!("{a:.4}")),
        if abs_rel_out.is_finite() { format!("{abs_rel_out:.4}") } else { "–".to_owned() },
        100.0 * coverage_out
    );
    Ok(Some((
        SampleResult {
            key: sample.key.clone(),
            capture: sample.capture.clone(),
            coverage: computed.coverage,
            abs_rel_full: abs_rel_full.filter(|a| a.is_finite()),
            coverage_out,
            abs_rel_out: Some(abs_rel_out).filter(|a| a.is_finite()),
            compute_millis,
        },
        [ow, oh],
    )))
}

/// A dataset sample's result files under `dest` (see the module documentation).
fn write_results(
    dest: &Path,
    key: &str,
    (width, height, computed): (u32, u32, &Computed),
    (ow, oh, out): (usize, usize, &[f32]),
) -> Result<(), Failure> {
    let (w, h) = (width as usize, height as usize);
    let files = [
        (
            "depth.npy",
            focusd_record::npy::to_bytes(w, h, &computed.depth),
        ),
        (
            "confidence.npy",
            focusd_record::npy::to_bytes(w, h, &computed.confidence),
        ),
        ("depth_out.npy", focusd_record::npy::to_bytes(ow, oh, out)),
    ];
    for (suffix, bytes) in files {
        let p = dest.join(format!("{key}.{suffix}"));
        write_private(&p, &bytes)
            .with_context(|| format!("cannot write {}", p.display()))
            .or_exit(Exit::Runtime)?;
    }
    let png = dest.join(format!("{key}.depth.png"));
    save_png_private(
        &pictures::depth_picture(&computed.depth, width, height, None),
        &png,
    )
    .with_context(|| format!("cannot write {}", png.display()))
    .or_exit(Exit::Runtime)
}

/// Focus controls, lens, principal point (x, y) and crop.
type StackFacts = (Vec<i32>, Option<LensRecord>, (f64, f64), Crop);

/// What a sample's JSON says of its source stack: the checked focus controls, the lens, the
/// principal point and the crop (checked against `raw`).
fn stack_facts(sample: &ShardSample, raw: &RawSlices) -> anyhow::Result<StackFacts> {
    let focus: Vec<f64> = field(sample, "focus_controls")?;
    let controls = integer_controls(&focus, |i| format!("slice {i}"))?;
    let lens: Option<LensRecord> = field(sample, "lens")?;
    let intrinsics: Option<Intrinsics> = field(sample, "intrinsics")?;
    let [x0, y0, cw, ch]: [u32; 4] = field(sample, "crop")?;
    let crop = Crop {
        x0,
        y0,
        width: cw,
        height: ch,
    };
    let (width, height) = (raw.width, raw.height);
    if crop.x0 + crop.width > width || crop.y0 + crop.height > height {
        anyhow::bail!(
            "its crop {:?} lies outside its {width}×{height} slices",
            [x0, y0, cw, ch]
        );
    }
    let principal = intrinsics.map_or((f64::from(width) / 2.0, f64::from(height) / 2.0), |k| {
        (k.cx, k.cy)
    });
    Ok((controls, lens, principal, crop))
}

/// The `crop` of a row-major image `width` pixels wide.
fn cropped(v: &[f32], width: u32, crop: Crop) -> Vec<f32> {
    (crop.y0..crop.y0 + crop.height)
        .flat_map(|y| {
            let row = y as usize * width as usize;
            v[row + crop.x0 as usize..row + (crop.x0 + crop.width) as usize]
                .iter()
                .copied()
        })
        .collect()
}
