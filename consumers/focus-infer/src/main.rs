//! `focus-infer`: an exported depth network (`python -m focusd_training export`) run by ONNX
//! Runtime.
//!
//! * `focus-infer` (no subcommand): the live consumer. Every stack it gets to (the newest one
//!   waiting: latest wins, the ones passed over counted) is cropped and resized into the
//!   model's input, run, and published on `{prefix}/depth/onnx` (`DepthHeader` with the model
//!   id and the stage timestamps) with its obstacle scan on `{prefix}/obstacles/onnx`; the
//!   first stack is checked against the model (slices, focus distances), and a stream that
//!   does not fit ends it with the sentence naming both sides;
//! * `focus-infer check`: loads the library and the model of `[infer]` and prints what the
//!   model says about itself (id, slices, selection, sizes, distances, outputs);
//! * `focus-infer offline INPUT… --out DIR`: runs the model on every sample of a dataset's
//!   split (the samples' own model-input slices and in-focus distances) and writes, per sample,
//!   `KEY.depth.npy` (and `KEY.confidence.npy`) at the output grid, plus `offline.json` with
//!   each sample's error against its registered depth and the inference time; or on a stack
//!   record (`focusctl dump`, `focus-sim render`), cropped and resized as the live consumer
//!   does: `depth.npy`, `confidence.npy`, `depth.png` and `offline.json` with the error against
//!   the record's ground truth where the depth sensor sees.
//!
//! The library comes from `[infer] onnxruntime`, else `$ORT_DYLIB_PATH`, else next to the
//! binary. Exit codes are `focusd_node::process`'s: 2 for a missing or unloadable library, a
//! model that cannot be opened or lacks its metadata, or a stream it does not fit.
#![forbid(unsafe_code)]

mod live;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{anyhow, Context};
use clap::{Parser, Subcommand};
use focus_dataset::read::{DatasetReader, ShardSample, SplitChoice, Visit};
use focus_infer::preprocess::{distances_input, push_planar, Preprocess};
use focus_infer::runtime::{Inferred, Model, Runtime};
use focusd_core::config::Config;
use focusd_core::depthmap::score;
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_record::files::{
    check_output_dir, create_private_dir, save_png_private, write_json_private, write_private,
};
use focusd_record::pictures::depth_picture;
use focusd_record::Record;

#[derive(Debug, Parser)]
#[command(
    name = "focus-infer",
    version,
    about = "Depth from an exported network run by ONNX Runtime on focusd's stacks"
)]
struct Cli {
    /// Configuration file; without it, /etc/focusd/focusd.toml if present, else defaults.
    #[arg(long, short, global = true)]
    config: Option<PathBuf>,
    /// Override infer.model.
    #[arg(long, global = true)]
    model: Option<PathBuf>,
    /// Override publish.prefix.
    #[arg(long, global = true)]
    prefix: Option<String>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Load ONNX Runtime and the model, check the model's metadata and shapes, print them.
    Check,
    /// Run the model on a dataset's samples, or on stack records (cropped and resized as the
    /// live consumer does); write depth (and confidence) and offline.json under --out, with the
    /// error against ground truth where there is one.
    Offline {
        /// Dataset directories (from focus-dataset or focusctl collect) or stack records (from
        /// focusctl dump or focus-sim render).
        #[arg(required = true)]
        datasets: Vec<PathBuf>,
        /// Which captures.
        #[arg(long, value_enum, default_value_t = SplitChoice::Test)]
        split: SplitChoice,
        /// Output directory: one directory per dataset, named like it.
        #[arg(long, short)]
        out: PathBuf,
    },
}

fn open(cfg: &Config, model: Option<&Path>) -> Result<Model, Failure> {
    let rt = Runtime::load(cfg.infer.onnxruntime.as_deref()).or_exit(Exit::Config)?;
    tracing::info!(library = %rt.library.display(), origin = %rt.origin, "ONNX Runtime loaded");
    let path = model.unwrap_or(&cfg.infer.model);
    let threads = cfg.infer.intra_threads as usize;
    let m = rt
        .open_on(path, threads, &cfg.infer.execution_providers)
        .or_exit(Exit::Config)?;
    for (p, why) in &m.declined {
        tracing::warn!("infer.execution-providers asks for {p:?}: {why}; trying the next one");
    }
    tracing::info!(provider = ?m.provider, "the model runs on {:?}", m.provider);
    Ok(m)
}

fn check(cfg: &Config, model: Option<&Path>) -> Result<(), Failure> {
    let m = open(cfg, model)?;
    let f = &m.facts;
    println!("model {} ({})", f.model_id, f.model);
    println!("execution provider: {:?}", m.provider);
    println!("slices: {:?}, selection {:?}", f.slices, f.selection);
    println!(
        "input {}x{}, output {}x{}, distances {}, confidence {}",
        f.input.0,
        f.input.1,
        f.output.0,
        f.output.1,
        if f.takes_distances { "in" } else { "ignored" },
        if f.gives_confidence { "out" } else { "none" }
    );
    Ok(())
}

/// What `offline.json` says of one sample.
#[derive(Debug, serde::Serialize)]
struct SampleResult {
    key: String,
    capture: String,
    /// Against the sample's registered depth: mean relative error over its valid cells.
    abs_rel_out: Option<f64>,
    /// The model alone, milliseconds.
    infer_millis: f64,
}

#[derive(Debug, serde::Serialize)]
struct DatasetResult {
    dataset: PathBuf,
    split: &'static str,
    model_id: String,
    output: [usize; 2],
    samples: Vec<SampleResult>,
}

/// The model's input of one sample: the selected slices as float32 `[n, 3, h, w]` / 255 and
/// their in-focus distances.
fn inputs(model: &Model, sample: &ShardSample) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
    let (n, h, w, bytes) = sample.model_stack()?;
    let (mw, mh) = model.facts.input;
    anyhow::ensure!(
        (w, h) == (mw, mh),
        "its slices are {w}×{h}, the model {} takes {mw}×{mh}: make the dataset with \
         [register] input-width/input-height of the model",
        model.facts.model_id
    );
    let distances = sample.focus_distances_m()?;
    anyhow::ensure!(
        distances.len() == n,
        "{n} slices but {} focus distances",
        distances.len()
    );
    model.facts.check_stream(n, &distances)?;
    let sel = model.facts.selected(n);
    let mut out = Vec::with_capacity(sel.len() * 3 * h * w);
    for i in sel.clone() {
        push_planar(&bytes[i * h * w * 3..(i + 1) * h * w * 3], &mut out);
    }
    let dist = distances_input(&distances[sel]).collect();
    Ok((out, dist))
}

fn offline(
    cfg: &Config,
    model: Option<&Path>,
    datasets: &[PathBuf],
    split: SplitChoice,
    out: &Path,
) -> Result<(), Failure> {
    let mut m = open(cfg, model)?;
    for ds in datasets {
        let name = ds
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(std::borrow::ToOwned::to_owned))
            .ok_or_else(|| anyhow!("{} names no directory", ds.display()))
            .or_exit(Exit::Config)?;
        let dest = out.join(name);
        check_output_dir(&dest)
            .map_err(|e| anyhow!("{} {}", dest.display(), e.0))
            .or_exit(Exit::Config)?;
        if !DatasetReader::is_dataset(ds) {
            record(cfg, &mut m, ds, &dest)?;
            continue;
        }
        let reader = DatasetReader::open(ds, split).or_exit(Exit::Config)?;
        create_private_dir(&dest)
            .with_context(|| format!("cannot create {}", dest.display()))
            .or_exit(Exit::Runtime)?;
        let (ow, oh) = m.facts.output;
        let mut result = DatasetResult {
            dataset: ds.clone(),
            split: split.name(),
            model_id: m.facts.model_id.clone(),
            output: [ow, oh],
            samples: Vec::new(),
        };
        reader
            .visit(|s| {
                result.samples.push(one(&mut m, &s, &dest)?);
                Ok(())
            })
            .map_err(|v| match v {
                Visit::Read(e) => Failure::new(
                    Exit::Config,
                    e.context(format!("cannot read the dataset {}", ds.display())),
                ),
                Visit::Visitor(f) => f,
            })?;
        let summary = dest.join("offline.json");
        write_json_private(&summary, &result)
            .with_context(|| format!("cannot write {}", summary.display()))
            .or_exit(Exit::Runtime)?;
        println!(
            "{}: {} samples ({} split) → {}",
            ds.display(),
            result.samples.len(),
            result.split,
            summary.display()
        );
    }
    Ok(())
}

/// `{prefix}depth.npy` and (when the model gives it) `{prefix}confidence.npy` in `dest`.
fn write_maps(
    dest: &Path,
    prefix: &str,
    (ow, oh): (usize, usize),
    inferred: &Inferred,
) -> Result<(), Failure> {
    let mut files = vec![("depth.npy", &inferred.depth_m)];
    if let Some(c) = &inferred.confidence {
        files.push(("confidence.npy", c));
    }
    for (file, values) in files {
        let p = dest.join(format!("{prefix}{file}"));
        write_private(&p, &focusd_record::npy::to_bytes(ow, oh, values))
            .with_context(|| format!("cannot write {}", p.display()))
            .or_exit(Exit::Runtime)?;
    }
    Ok(())
}

fn one(model: &mut Model, sample: &ShardSample, dest: &Path) -> Result<SampleResult, Failure> {
    let bad = |e: anyhow::Error| {
        Failure::new(
            Exit::Config,
            e.context(format!("{}: sample {}", sample.shard, sample.key)),
        )
    };
    let (stack, distances) = inputs(model, sample).map_err(bad)?;
    let started = std::time::Instant::now();
    let inferred = model
        .run(&stack, &distances)
        .map_err(|e| Failure::new(Exit::Runtime, e))?;
    let infer_millis = started.elapsed().as_secs_f64() * 1e3;
    let (ow, oh) = model.facts.output;
    let (th, tw, truth) = sample.registered_depth().map_err(bad)?;
    let abs_rel_out = ((tw, th) == (ow, oh))
        .then(|| score(&inferred.depth_m, None, 0.0, &truth).abs_rel)
        .filter(|a| a.is_finite());
    write_maps(dest, &format!("{}.", sample.key), (ow, oh), &inferred)?;
    Ok(SampleResult {
        key: sample.key.clone(),
        capture: sample.capture.clone(),
        abs_rel_out,
        infer_millis,
    })
}

/// What `offline.json` says of one stack record.
#[derive(Debug, serde::Serialize)]
struct RecordResult {
    record: PathBuf,
    model_id: String,
    output: [usize; 2],
    /// The crop of the slices the model saw: x0, y0, width, height.
    crop: [u32; 4],
    /// Against the record's ground truth at the output grid, where the depth sensor the model
    /// learnt from sees: mean relative error.
    abs_rel: Option<f64>,
    /// The output cells scored.
    scored: u64,
    /// Cropping and resizing, then the model alone, milliseconds.
    preprocess_millis: f64,
    infer_millis: f64,
}

/// One stack record through the live consumer's preprocessing and the model: `depth.npy`,
/// `confidence.npy`, `depth.png` and `offline.json` in `dest`.
fn record(cfg: &Config, model: &mut Model, path: &Path, dest: &Path) -> Result<(), Failure> {
    let bad = |e: anyhow::Error| {
        Failure::new(
            Exit::Config,
            e.context(format!(
                "{}: not a dataset, and no stack record",
                path.display()
            )),
        )
    };
    let rec = Record::read(path).map_err(|e| bad(e.into()))?;
    let m = &rec.meta;
    let n = m.slices.len();
    // A record with a lens model leaves infinite distances out; without one, it has none.
    let distances: Vec<Option<f64>> = m.slices.iter().map(|s| s.in_focus_distance_m).collect();
    let facts = model.facts.clone();
    if m.lens.is_none() && facts.needs_distances() {
        return Err(Failure::new(
            Exit::Config,
            anyhow!(
                "{}: the record carries no lens model, and the model {} needs each slice's \
                 in-focus distance: dump a stack that carries one (calibrate the lens first)",
                path.display(),
                facts.model_id
            ),
        ));
    }
    facts
        .check_stream(n, &distances)
        .map_err(|e| bad(anyhow!(e)))?;
    let (ow, oh) = facts.output;
    let pre = Preprocess::for_model(m.width, m.height, &facts);
    let packed: Vec<u8> = rec.slices.iter().flat_map(|s| s.iter().copied()).collect();
    let sel = facts.selected(n);
    let started = std::time::Instant::now();
    let mut tensor = Vec::new();
    pre.fill(
        &packed,
        sel.clone(),
        cfg.infer.preprocess_threads as usize,
        &mut tensor,
    );
    let preprocess_millis = started.elapsed().as_secs_f64() * 1e3;
    let focus_m: Vec<f32> = distances_input(&distances[sel]).collect();
    let started = std::time::Instant::now();
    let inferred = model
        .run(&tensor, &focus_m)
        .map_err(|e| Failure::new(Exit::Runtime, e))?;
    let infer_millis = started.elapsed().as_secs_f64() * 1e3;
    let ds = &cfg.depth_sensor;
    let scored = rec.ground_truth_m.as_deref().map(|t| {
        pre.score_against_truth(
            &inferred.depth_m,
            t,
            &cfg.register.clean_params(),
            (ds.min_depth_m, ds.max_depth_m),
        )
    });
    create_private_dir(dest)
        .with_context(|| format!("cannot create {}", dest.display()))
        .or_exit(Exit::Runtime)?;
    write_maps(dest, "", (ow, oh), &inferred)?;
    #[expect(clippy::cast_possible_truncation, reason = "model sizes are small")]
    let picture = depth_picture(&inferred.depth_m, ow as u32, oh as u32, Some((0.4, 4.5)));
    save_png_private(&picture, &dest.join("depth.png"))
        .context("cannot write depth.png")
        .or_exit(Exit::Runtime)?;
    let crop = pre.crop();
    let result = RecordResult {
        record: path.to_owned(),
        model_id: facts.model_id.clone(),
        output: [ow, oh],
        crop: [crop.x0, crop.y0, crop.width, crop.height],
        abs_rel: scored.map(|s| s.abs_rel).filter(|a| a.is_finite()),
        scored: scored.map_or(0, |s| s.scored),
        preprocess_millis,
        infer_millis,
    };
    write_json_private(&dest.join("offline.json"), &result)
        .context("cannot write offline.json")
        .or_exit(Exit::Runtime)?;
    println!(
        "{}: {n} slices → {ow}×{oh}{} → {}",
        path.display(),
        result.abs_rel.map_or(String::new(), |a| format!(
            ", AbsRel {a:.4} against ground truth"
        )),
        dest.display()
    );
    Ok(())
}

fn main_inner(cli: &Cli) -> Result<(), Failure> {
    let cfg = process::load_config(cli.config.as_deref(), cli.prefix.as_deref())?;
    match &cli.command {
        None => live::run(&cfg, open(&cfg, cli.model.as_deref())?),
        Some(Command::Check) => check(&cfg, cli.model.as_deref()),
        Some(Command::Offline {
            datasets,
            split,
            out,
        }) => offline(&cfg, cli.model.as_deref(), datasets, *split, out),
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    process::main("info", || main_inner(&cli))
}
