//! `focus-dff`: the classical depth-from-focus consumer process.
//!
//! Subscribes to `{prefix}/stack`, computes depth and confidence for every stack straight into
//! a loaned shared-memory sample and publishes it on `{prefix}/depth/{method}`, with the
//! obstacle scan on `{prefix}/obstacles/{method}` and statistics on `{prefix}/stats/focus-dff`.
//! Every calibration fact (lens model, focus breathing, intrinsics) comes from the stacks: the
//! daemon stamps them from `[camera]`. `focus-dff calibrate` fits the lens focus model from
//! stacks that carry depth-sensor depth and can write it into the config file as
//! `[camera.lens]`; `calibrate-breathing` does the same for `camera.breathing-per-control`.
//! `focus-dff offline INPUT… --out DIR` runs the same computation on stack records or on a
//! dataset's source stacks.
//! Lifecycle: logging → config → node → services → `READY=1` → a watchdog ping per stack (or
//! per idle second) → clean exit 0 on SIGTERM. Exit codes are `focusd_node::process`'s.
#![forbid(unsafe_code)]

mod breathing;
mod calibrate;
mod common;
mod offline;
mod run;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::{Parser, Subcommand};
use focus_dataset::read::SplitChoice;
use focusd_node::process::{self, Exit, Failure};

#[derive(Debug, Parser)]
#[command(
    name = "focus-dff",
    version,
    about = "Depth from focus: publishes depth maps computed from focusd's focal stacks"
)]
struct Cli {
    /// Configuration file; without it, /etc/focusd/focusd.toml if present, else defaults.
    #[arg(long, short, global = true)]
    config: Option<PathBuf>,
    /// Override publish.prefix.
    #[arg(long, global = true)]
    prefix: Option<String>,
    /// Method name: the depth service is {prefix}/depth/{method}.
    #[arg(long, default_value = "dff")]
    method: String,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Fit the lens focus model from stacks carrying depth-sensor depth; print it (and, on the
    /// simulator, its error against the exact model); with --write, store it as [camera.lens].
    Calibrate {
        /// Stacks with depth to collect.
        #[arg(long, default_value_t = 3)]
        stacks: usize,
        /// Write the fitted model into the --config file (other keys and comments are kept).
        #[arg(long)]
        write: bool,
        /// Use every N-th registered pixel in both directions.
        #[arg(long, default_value_t = 2)]
        stride: usize,
        /// Focal length in mm, when neither [dff.lens] nor the stacks carry one.
        #[arg(long)]
        focal_length_mm: Option<f64>,
        /// Inlier threshold of the robust fit, in focus-control units.
        #[arg(long, default_value_t = 3.0)]
        inlier_threshold: f64,
        /// Confidence a pixel's focus peak needs to become a sample, in place of
        /// `dff.min-confidence` (the live gate for depth output): the robust fit, not this
        /// gate, rejects wrong peaks, and a lens with little blur (a webcam's) swept densely
        /// over the depths the sensor sees keeps every pixel below the live gate.
        #[arg(long, default_value_t = calibrate::MIN_CONFIDENCE)]
        min_confidence: f32,
        /// Give up after this many seconds without enough stacks.
        #[arg(long, default_value_t = 120)]
        timeout_s: u64,
    },
    /// Run the consumer's depth from focus on stack records (from `focusctl dump` or
    /// `focus-sim render`) or on the source stacks of a dataset (from focus-dataset with
    /// `[dataset] raw-stacks`) with this configuration's `[dff]`; write each result (depth and
    /// confidence as .npy and PNG; for a dataset also at its output grid, with offline.json)
    /// under --out. `focusctl score` scores record results, `python -m focusd_training
    /// evaluate` dataset results.
    Offline {
        /// Stack record or dataset directories.
        #[arg(required = true)]
        records: Vec<PathBuf>,
        /// Which captures of a dataset.
        #[arg(long, value_enum, default_value_t = SplitChoice::Test)]
        split: SplitChoice,
        /// Output directory: one record per input, named like it.
        #[arg(long, short)]
        out: PathBuf,
    },
    /// Measure the lens's focus breathing (image scale against focus control) from the stacks
    /// alone — no depth sensor needed, a textured static scene is; print it (and its error
    /// against the breathing the stacks carry, exact on the simulator); with --write, store it
    /// as camera.breathing-per-control.
    CalibrateBreathing {
        /// Stacks to measure.
        #[arg(long, default_value_t = 2)]
        stacks: usize,
        /// Write the result into the --config file (other keys and comments are kept).
        #[arg(long)]
        write: bool,
        /// Give up after this many seconds without enough stacks.
        #[arg(long, default_value_t = 120)]
        timeout_s: u64,
    },
}

/// Longest wait a calibration accepts, seconds.
const MAX_TIMEOUT_S: u64 = 86_400;

/// Refuses a `--timeout-s` beyond a day (it would overflow the deadline).
///
/// # Errors
/// [`Exit::Config`] naming the flag.
pub fn check_timeout(timeout: Duration) -> Result<(), Failure> {
    if timeout.as_secs() > MAX_TIMEOUT_S {
        return Err(Failure::new(
            Exit::Config,
            anyhow::anyhow!(
                "--timeout-s {} is more than a day; use 1–{MAX_TIMEOUT_S}",
                timeout.as_secs()
            ),
        ));
    }
    Ok(())
}

/// The config file `--write` writes `what` into: `--config`, which it needs.
fn write_target(cli: &Cli, write: bool, what: &str) -> Result<Option<PathBuf>, Failure> {
    if !write {
        return Ok(None);
    }
    cli.config.clone().map(Some).ok_or_else(|| {
        Failure::new(
            Exit::Config,
            anyhow::anyhow!("--write needs --config FILE: the file to write {what} into"),
        )
    })
}

fn main_inner(cli: &Cli) -> Result<(), Failure> {
    let cfg = process::load_config(cli.config.as_deref(), cli.prefix.as_deref())?;
    match &cli.command {
        None => run::run(&cfg, &cli.method),
        Some(Command::Calibrate {
            stacks,
            write,
            stride,
            focal_length_mm,
            inlier_threshold,
            min_confidence,
            timeout_s,
        }) => {
            let write = write_target(cli, *write, "[camera.lens]")?;
            calibrate::calibrate(
                &cfg,
                &calibrate::CalibrateOptions {
                    stacks: *stacks,
                    stride: *stride,
                    focal_length_mm: *focal_length_mm,
                    inlier_threshold: *inlier_threshold,
                    min_confidence: *min_confidence,
                    timeout: Duration::from_secs(*timeout_s),
                    write,
                },
            )
        }
        Some(Command::Offline {
            records,
            out,
            split,
        }) => offline::offline(
            &cfg,
            &offline::OfflineOptions {
                records: records.clone(),
                out: out.clone(),
                method: cli.method.clone(),
                split: *split,
            },
        ),
        Some(Command::CalibrateBreathing {
            stacks,
            write,
            timeout_s,
        }) => {
            let write = write_target(cli, *write, "camera.breathing-per-control")?;
            breathing::calibrate_breathing(
                &cfg,
                &breathing::BreathingOptions {
                    stacks: *stacks,
                    timeout: Duration::from_secs(*timeout_s),
                    write,
                },
            )
        }
    }
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    process::main("info", || main_inner(&cli))
}
