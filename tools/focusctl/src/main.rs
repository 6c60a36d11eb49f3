//! `focusctl`: look into a running focusd from the command line.
//!
//! * `status`: the figures every focusd process publishes on `{prefix}/stats/*`;
//! * `dump`: receive one stack and write it as a stack record (`focusd_record`): slices as PNG,
//!   depth and ground truth as `.npy` with previews, the header's facts as `stack.json`;
//! * `score`: score the depth results of stack records against their ground truth;
//! * `demo`: the README's quick start — start the daemon on the simulator (and the depth
//!   consumers that are installed beside it), print live rates and drops, write pictures;
//! * `collect`: the dataset recipe — N captures of distinct seeded scenes on the simulator,
//!   through `focus-register` into `focus-dataset`'s shards, with a progress line.
#![forbid(unsafe_code)]

mod children;
mod collect;
mod demo;
mod dump;
mod score;
mod status;

use std::path::PathBuf;
use std::process::ExitCode;

use std::time::Duration;

use clap::{Parser, Subcommand};
use focusd_node::process::{self, Exit, Failure};

#[derive(Debug, Parser)]
#[command(name = "focusctl", version, about = "Inspect a running focusd")]
struct Cli {
    /// Configuration file (for publish.prefix and publish.ipc-root).
    #[arg(long, short, global = true)]
    config: Option<PathBuf>,
    /// Override publish.prefix.
    #[arg(long, global = true)]
    prefix: Option<String>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Print the statistics of every focusd process on the prefix.
    Status {
        /// Print JSON instead of text.
        #[arg(long)]
        json: bool,
        /// Seconds to wait for every process's next report.
        #[arg(long, default_value_t = 4.0)]
        wait: f64,
    },
    /// Receive one stack and write it as a stack record (PNG slices, .npy depth, stack.json).
    Dump {
        /// Output directory (created, or replaced whole).
        #[arg(long, short, default_value = "focusd-dump")]
        out: PathBuf,
        /// Seconds to wait for a stack.
        #[arg(long, default_value_t = 30.0)]
        timeout: f64,
    },
    /// Write the webcam intrinsics the stacks carry as a ROS `camera_info` YAML file (what
    /// `[camera] intrinsics-file` and `[register] camera-info` read).
    CameraInfo {
        /// Output file; without it, standard output.
        #[arg(long, short)]
        out: Option<PathBuf>,
        /// `camera_name` in the file.
        #[arg(long, default_value = "webcam")]
        name: String,
        /// Seconds to wait for a stack.
        #[arg(long, default_value_t = 30.0)]
        timeout: f64,
    },
    /// Run the simulator demo (the README's quick start).
    Demo(demo::DemoArgs),
    /// Collect a dataset on the simulator: N captures of distinct seeded scenes through
    /// focus-register into focus-dataset's shards, with a progress line.
    Collect(collect::CollectArgs),
    /// Score depth results in stack records (`focus-dff offline`) against their ground truth:
    /// `AbsRel`, RMSE, MAE, MSE, δ<1.25, coverage, bias by true depth; Markdown, JSON, pictures.
    Score(score::ScoreArgs),
}

/// A duration of `value` seconds from the command line's `flag`.
///
/// # Errors
/// [`Exit::Config`] for a negative, infinite or NaN value, or one beyond a day.
pub fn seconds(flag: &str, value: f64) -> Result<Duration, Failure> {
    if !(value.is_finite() && (0.0..=86_400.0).contains(&value)) {
        return Err(Failure::new(
            Exit::Config,
            anyhow::anyhow!("{flag} {value} is not a number of seconds from 0 to 86400"),
        ));
    }
    Ok(Duration::from_secs_f64(value))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    process::main("warn", || {
        let cfg = process::load_config(cli.config.as_deref(), cli.prefix.as_deref())?;
        match &cli.command {
            Command::Status { json, wait } => status::run(&cfg, *json, *wait),
            Command::Dump { out, timeout } => dump::run(&cfg, out, *timeout),
            Command::CameraInfo { out, name, timeout } => {
                dump::camera_info(&cfg, out.as_deref(), name, *timeout)
            }
            Command::Demo(args) => demo::run(&cfg, cli.config.as_deref(), args),
            Command::Collect(args) => collect::run(&cfg, cli.config.as_deref(), args),
            Command::Score(args) => score::run(args),
        }
    })
}
