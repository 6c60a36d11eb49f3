//! `focus-register`: depth-sensor depth in the webcam's pixel grid, cleaned, at a learned
//! model's sizes — the first stage of the learned pipeline.
//!
//! Subscribes to `{prefix}/stack`; for every stack that carries depth-sensor depth, its IR
//! intrinsics and pose (`webcam_from_kinect`) and the webcam's intrinsics, it registers the
//! depth into the webcam grid (`core::geometry::Registration`), cleans it (`core::sample`:
//! flying pixels, erosion then dilation of the valid region, an edge-preserving Gaussian blur),
//! centre-crops to the model input's aspect, resizes the slices to `[register] input-*`,
//! brings depth to `output-*` with a validity mask and a support count per pixel, and
//! publishes the sample on `{prefix}/sample`. Statistics on `{prefix}/stats/focus-register`
//! (on the simulator, with the registered depth scored against its exact ground truth).
//! Lifecycle: logging → config → node → services → `READY=1` → a watchdog ping per stack (or
//! per idle second) → clean exit 0 on SIGTERM. Exit codes are `focusd_node::process`'s.
#![forbid(unsafe_code)]

mod register;

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use focusd_node::process;

#[derive(Debug, Parser)]
#[command(
    name = "focus-register",
    version,
    about = "Registers depth-sensor depth into the webcam grid and publishes learning samples"
)]
struct Cli {
    /// Configuration file; without it, /etc/focusd/focusd.toml if present, else defaults.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Override publish.prefix.
    #[arg(long)]
    prefix: Option<String>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    process::main("info", || {
        let cfg = process::load_config(cli.config.as_deref(), cli.prefix.as_deref())?;
        register::run(&cfg)
    })
}
