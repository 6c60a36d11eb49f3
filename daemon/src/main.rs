//! `focusd`: the capture daemon.
//!
//! Sweeps a webcam's focus (V4L2, or the physically based simulator), reads a depth sensor
//! (Kinect V2, or its simulation) and publishes every focal stack zero-copy on
//! `{prefix}/stack` over iceoryx2 shared memory. Lifecycle: logging → config → devices →
//! services → `READY=1` → watchdog pings from the capture loop → clean exit on SIGTERM.
#![forbid(unsafe_code)]

mod backends;
mod calibrate;
mod capture;
mod depth;
mod publisher;

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use focusd_core::config::{CameraBackend, Config, DepthBackend, SweepMode};
use focusd_node::ipc::create_node;
use focusd_node::{systemd, StatsPublisher};
use focusd_shm_schema::{ServiceNames, StackLayout, FOURCC_RGB24};

/// Default configuration file.
const DEFAULT_CONFIG: &str = "/etc/focusd/focusd.toml";

/// Exit codes.
mod exit {
    /// Bad configuration or command line.
    pub const CONFIG: u8 = 2;
    /// A device could not be opened.
    pub const DEVICE: u8 = 3;
    /// Shared memory could not be set up (no space, another daemon on the prefix).
    pub const IPC: u8 = 4;
    /// Failure while running.
    pub const RUNTIME: u8 = 1;
}

#[derive(Debug, Parser)]
#[command(name = "focusd", version = VERSION, about = "Focal-stack capture daemon")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// `focusd --version`: the version and the backends this binary was built with (the simulator
/// always; the hardware ones by feature), so an installed binary says what it can drive.
#[cfg(all(feature = "v4l2", feature = "kinect2"))]
const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (backends: sim, v4l2, kinect2)");
#[cfg(all(feature = "v4l2", not(feature = "kinect2")))]
const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (backends: sim, v4l2)");
#[cfg(all(not(feature = "v4l2"), feature = "kinect2"))]
const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (backends: sim, kinect2)");
#[cfg(not(any(feature = "v4l2", feature = "kinect2")))]
const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), " (backends: sim)");

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the daemon in the foreground (systemd Type=notify).
    Run(RunArgs),
    /// Check a configuration file and print what is wrong, naming the key.
    Validate {
        /// The TOML file.
        file: PathBuf,
    },
    /// Measure the frames the lens needs to settle after a focus change (frame-to-frame change
    /// converging) and, with --write, store it as sweep.settle-frames in --config.
    CalibrateSettle {
        #[command(flatten)]
        run: RunArgs,
        /// Frames captured after each focus change.
        #[arg(long, default_value_t = 12)]
        frames_per_step: usize,
        /// Write the result into the --config file.
        #[arg(long)]
        write: bool,
    },
}

#[derive(Debug, clap::Args)]
struct RunArgs {
    /// Configuration file; without it, /etc/focusd/focusd.toml if present, else defaults.
    #[arg(long, short)]
    config: Option<PathBuf>,
    /// Override publish.prefix.
    #[arg(long)]
    prefix: Option<String>,
    /// Override camera.backend (sim or v4l2).
    #[arg(long, value_parser = ["sim", "v4l2"])]
    camera: Option<String>,
    /// Override depth-sensor.backend (none, sim or kinect2).
    #[arg(long, value_parser = ["none", "sim", "kinect2"])]
    depth_sensor: Option<String>,
    /// Override sweep.slices.
    #[arg(long)]
    slices: Option<usize>,
    /// Override sweep.mode (sweep or rolling).
    #[arg(long, value_parser = ["sweep", "rolling"])]
    mode: Option<String>,
    /// Override sweep.max-stacks (exit after that many stacks).
    #[arg(long)]
    max_stacks: Option<u64>,
    /// Override sim.realtime.
    #[arg(long)]
    realtime: Option<bool>,
    /// Override sim.preset (dslr or c920).
    #[arg(long)]
    preset: Option<String>,
    /// Override camera.width and camera.height, e.g. 320x240.
    #[arg(long)]
    size: Option<String>,
    /// Override publish.checksum.
    #[arg(long)]
    checksum: Option<bool>,
}

fn load_config(args: &RunArgs) -> Result<Config> {
    let mut cfg = match &args.config {
        Some(p) => Config::load(p)?,
        None if std::path::Path::new(DEFAULT_CONFIG).exists() => {
            Config::load(std::path::Path::new(DEFAULT_CONFIG))?
        }
        None => {
            tracing::info!(
                "no --config and no {DEFAULT_CONFIG}: using built-in defaults (simulator)"
            );
            Config::default()
        }
    };
    if let Some(p) = &args.prefix {
        cfg.publish.prefix.clone_from(p);
    }
    if let Some(c) = &args.camera {
        cfg.camera.backend = if c == "v4l2" {
            CameraBackend::V4l2
        } else {
            CameraBackend::Sim
        };
    }
    if let Some(d) = &args.depth_sensor {
        cfg.depth_sensor.backend = match d.as_str() {
            "none" => DepthBackend::None,
            "kinect2" => DepthBackend::Kinect2,
            _ => DepthBackend::Sim,
        };
    }
    if let Some(n) = args.slices {
        cfg.sweep.slices = n;
        cfg.sweep.values.clear();
    }
    if let Some(m) = &args.mode {
        cfg.sweep.mode = if m == "rolling" {
            SweepMode::Rolling
        } else {
            SweepMode::Sweep
        };
    }
    if let Some(n) = args.max_stacks {
        cfg.sweep.max_stacks = n;
    }
    if let Some(r) = args.realtime {
        cfg.sim.realtime = r;
    }
    if let Some(p) = &args.preset {
        cfg.sim.preset.clone_from(p);
    }
    if let Some(s) = &args.size {
        let (w, h) = s
            .split_once('x')
            .and_then(|(w, h)| Some((w.parse().ok()?, h.parse().ok()?)))
            .with_context(|| format!("--size {s:?} is not WIDTHxHEIGHT, e.g. 640x480"))?;
        cfg.camera.width = w;
        cfg.camera.height = h;
    }
    if let Some(c) = args.checksum {
        cfg.publish.checksum = c;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// A failure with the exit code it maps to.
struct Failure(u8, anyhow::Error);

fn run(args: &RunArgs) -> Result<(), Failure> {
    let cfg = load_config(args).map_err(|e| Failure(exit::CONFIG, e))?;
    let names =
        ServiceNames::new(&cfg.publish.prefix).map_err(|e| Failure(exit::CONFIG, e.into()))?;
    let camera = backends::open_camera(&cfg).map_err(|e| Failure(exit::DEVICE, e))?;
    let info = camera.info();
    tracing::info!(
        camera = %info.description,
        width = info.width,
        height = info.height,
        fps = info.fps,
        control = %info.sweep_control,
        "camera open"
    );
    let depth = backends::open_depth(&cfg)
        .map_err(|e| Failure(exit::DEVICE, e))?
        .map(|s| depth::DepthThread::spawn(s, cfg.depth_sensor.queue_frames))
        .transpose()
        .map_err(|e| Failure(exit::RUNTIME, anyhow::Error::new(e).context("depth thread")))?;

    let (node, cleaned) = create_node("focusd", &cfg).map_err(|e| Failure(exit::IPC, e.into()))?;
    if cleaned > 0 {
        tracing::info!(
            cleaned,
            "removed the shared-memory leftovers of dead processes"
        );
    }
    let slices =
        focusd_core::sweep::plan_positions(info.sweep_control, cfg.sweep.slices, &cfg.sweep.values)
            .map_err(|e| Failure(exit::CONFIG, e.into()))?
            .len();
    let layout = StackLayout {
        slice_count: u32::try_from(slices).unwrap_or(0),
        width: info.width,
        height: info.height,
        row_stride_bytes: info.width * 3,
        pixel_format: FOURCC_RGB24,
        depth_size: depth
            .as_ref()
            .map(|d| (d.info.intrinsics.width, d.info.intrinsics.height)),
        ground_truth: camera.ground_truth_depth_m().is_some(),
    };
    let publisher = publisher::StackPublisher::new(&node, &names, &layout, &cfg.publish)
        .map_err(|e| Failure(exit::IPC, e))?;
    let stats = StatsPublisher::new(&node, &names, "focusd")
        .map_err(|e| Failure(exit::IPC, anyhow::anyhow!(e)))?;
    let mut capture = capture::Capture::new(&cfg, &node, camera, depth, publisher, stats, layout)
        .map_err(|e| Failure(exit::CONFIG, e))?;
    tracing::info!(
        prefix = %names.prefix(),
        slices,
        positions = ?capture.positions(),
        mode = ?cfg.sweep.mode,
        "services created; sweeping"
    );
    systemd::ready();
    let result = capture.run();
    systemd::stopping();
    let c = capture.counters().clone();
    tracing::info!(
        stacks = c.stacks_published,
        frames_dropped = c.frames_dropped,
        stacks_dropped = c.stacks_dropped,
        "focusd stopped"
    );
    result.map_err(|e| Failure(exit::RUNTIME, e))
}

fn main() -> ExitCode {
    focusd_node::logging::init("info");
    let cli = Cli::parse();
    match cli.command {
        Command::Validate { file } => match Config::load(&file) {
            Ok(_) => {
                println!("{}: ok", file.display());
                ExitCode::SUCCESS
            }
            Err(e) => {
                eprintln!("focusd: {e:#}");
                ExitCode::from(exit::CONFIG)
            }
        },
        Command::CalibrateSettle {
            run: args,
            frames_per_step,
            write,
        } => {
            let cfg = match load_config(&args) {
                Ok(c) => c,
                Err(e) => {
                    eprintln!("focusd: {e:#}");
                    return ExitCode::from(exit::CONFIG);
                }
            };
            if write && args.config.is_none() {
                eprintln!("focusd: --write needs --config FILE to write into");
                return ExitCode::from(exit::CONFIG);
            }
            let target = if write { args.config.as_deref() } else { None };
            match calibrate::run(&cfg, frames_per_step, target) {
                Ok(_) => ExitCode::SUCCESS,
                Err(e) => {
                    eprintln!("focusd: {e:#}");
                    ExitCode::from(exit::DEVICE)
                }
            }
        }
        Command::Run(args) => match run(&args) {
            Ok(()) => ExitCode::SUCCESS,
            Err(Failure(code, e)) => {
                tracing::error!("{e:#}");
                eprintln!("focusd: {e:#}");
                ExitCode::from(code)
            }
        },
    }
}
