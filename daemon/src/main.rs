//! `focusd`: the capture daemon.
//!
//! Sweeps a webcam's focus (V4L2, or the physically based simulator), reads a depth sensor
//! (Kinect V2, or its simulation) and publishes every focal stack zero-copy on
//! `{prefix}/stack` over iceoryx2 shared memory, each with the camera facts (intrinsics, lens
//! model, focus breathing, depth-sensor pose) in its header. Lifecycle: logging → config →
//! devices → room in /dev/shm → services → `READY=1` → watchdog pings from the capture loop →
//! clean exit on SIGTERM. Exit codes are `focusd_node::process`'s.
#![forbid(unsafe_code)]

mod backends;
mod calibrate;
mod capture;
mod depth;
mod facts;
mod publisher;

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use focusd_core::config::{CameraBackend, Config, DepthBackend, FrameSize, LensPreset, SweepMode};
use focusd_core::optics::LensModel;
use focusd_core::sweep::SweepPlan;
use focusd_node::ipc::reserve_segments;
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{systemd, StatsPublisher};
use focusd_shm_schema::{
    LensMeta, ServiceNames, StackHeader, StackLayout, FLAG_CHECKSUM, FLAG_DEPTH_POSE,
    FLAG_INTRINSICS, FLAG_LENS, FLAG_ROLLING, FOURCC_RGB24,
};

use crate::facts::{CameraFacts, DepthFacts, Origin};

#[derive(Debug, Parser)]
#[command(name = "focusd", version = version(), about = "Focal-stack capture daemon")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// `focusd --version`: the version and the backends this binary was built with (the simulator
/// always; the hardware ones by feature), so an installed binary says what it can drive.
fn version() -> &'static str {
    static VERSION: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    VERSION.get_or_init(|| {
        format!(
            "{} (backends: {})",
            env!("CARGO_PKG_VERSION"),
            backends::built().join(", ")
        )
    })
}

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
    /// Override camera.backend.
    #[arg(long, value_enum)]
    camera: Option<CameraBackend>,
    /// Override depth-sensor.backend.
    #[arg(long, value_enum)]
    depth_sensor: Option<DepthBackend>,
    /// Override sweep.slices (and clear sweep.values).
    #[arg(long)]
    slices: Option<usize>,
    /// Override sweep.mode.
    #[arg(long, value_enum)]
    mode: Option<SweepMode>,
    /// Override sweep.max-stacks (exit after that many stacks).
    #[arg(long)]
    max_stacks: Option<u64>,
    /// Override sim.realtime.
    #[arg(long)]
    realtime: Option<bool>,
    /// Override sim.preset.
    #[arg(long, value_enum)]
    preset: Option<LensPreset>,
    /// Override sim.seed (which procedural scene the simulator renders).
    #[arg(long)]
    seed: Option<u64>,
    /// Override camera.width and camera.height, e.g. 320x240.
    #[arg(long)]
    size: Option<FrameSize>,
    /// Override publish.checksum.
    #[arg(long)]
    checksum: Option<bool>,
}

/// The configuration with the command line's overrides, validated as a whole.
fn load_config(args: &RunArgs) -> Result<Config, Failure> {
    let mut cfg = process::load_config(args.config.as_deref(), args.prefix.as_deref())?;
    if let Some(c) = args.camera {
        cfg.camera.backend = c;
    }
    if let Some(d) = args.depth_sensor {
        cfg.depth_sensor.backend = d;
    }
    if let Some(n) = args.slices {
        cfg.sweep.slices = n;
        cfg.sweep.values.clear();
    }
    if let Some(m) = args.mode {
        cfg.sweep.mode = m;
    }
    if let Some(n) = args.max_stacks {
        cfg.sweep.max_stacks = n;
    }
    if let Some(r) = args.realtime {
        cfg.sim.realtime = r;
    }
    if let Some(p) = args.preset {
        cfg.sim.preset = p;
    }
    if let Some(s) = args.seed {
        cfg.sim.seed = s;
    }
    if let Some(s) = args.size {
        cfg.camera.width = s.width;
        cfg.camera.height = s.height;
    }
    if let Some(c) = args.checksum {
        cfg.publish.checksum = c;
    }
    cfg.validate()
        .context("the command line's overrides")
        .or_exit(Exit::Config)?;
    Ok(cfg)
}

/// The header every stack starts from: layout, camera facts and mode flags.
fn header_template(
    layout: &StackLayout,
    camera: &CameraFacts,
    depth: Option<&DepthFacts>,
    cfg: &Config,
) -> anyhow::Result<StackHeader> {
    let mut h = StackHeader::default();
    layout.write_into(&mut h).context("stack layout")?;
    if let Some(k) = camera.intrinsics {
        h.intrinsics = k.into();
        h.flags |= FLAG_INTRINSICS;
    }
    if let Some(l) = camera.lens {
        h.lens = LensMeta::new(l, camera.breathing_per_control);
        h.flags |= FLAG_LENS;
    }
    if let Some(d) = depth {
        h.depth_meta.ir_intrinsics = d.intrinsics.into();
        if let Some(p) = d.webcam_from_kinect {
            h.depth_meta.webcam_from_kinect = p.into();
            h.flags |= FLAG_DEPTH_POSE;
        }
    }
    if cfg.sweep.mode == SweepMode::Rolling {
        h.flags |= FLAG_ROLLING;
    }
    if cfg.publish.checksum {
        h.flags |= FLAG_CHECKSUM;
    }
    Ok(h)
}

/// The plan's controls and distances, for `validate`.
fn print_plan(plan: &SweepPlan) {
    let at = |i: usize| {
        plan.in_focus_m
            .as_ref()
            .map_or_else(String::new, |m| match m[i] {
                d if d.is_finite() => format!(" ({d:.2} m)"),
                _ => " (infinity)".to_owned(),
            })
    };
    let shown: Vec<String> = plan
        .controls
        .iter()
        .enumerate()
        .map(|(i, c)| format!("{c}{}", at(i)))
        .collect();
    println!("sweep: focus {}", shown.join(", "));
    if let Some(n) = plan.slices_needed {
        println!("sweep: the depth range needs {n} slices for its depths of field to meet");
    }
    for w in &plan.warnings {
        println!("warning: {w}");
    }
}

/// The plan, at start.
fn log_plan(plan: &SweepPlan) {
    tracing::info!(
        controls = ?plan.controls,
        in_focus_m = ?plan.in_focus_m.as_ref().map(|m| {
            m.iter().map(|d| (d * 100.0).round() / 100.0).collect::<Vec<_>>()
        }),
        slices_needed = plan.slices_needed,
        "sweep planned"
    );
    for w in &plan.warnings {
        tracing::warn!("{w}");
    }
}

fn log_facts(camera: &CameraFacts, depth: Option<&DepthFacts>) {
    let said = |o: Origin| match o {
        Origin::Config => "from the configuration",
        Origin::Device => "from the device",
        Origin::Lens => "a pinhole from the lens's focal length and pixel pitch",
        Origin::Unknown => "unknown",
    };
    tracing::info!(
        intrinsics = said(camera.intrinsics_origin),
        lens = said(camera.lens_origin),
        breathing_per_control = camera.breathing_per_control,
        "camera facts stamped into every stack"
    );
    if camera.lens.is_none() {
        tracing::warn!(
            "the stacks carry no lens focus model, so depth from focus cannot run: calibrate it \
             with `focus-dff calibrate --config FILE --write` (needs a depth sensor) or write \
             [camera.lens] by hand"
        );
    }
    if camera.intrinsics.is_none() {
        tracing::warn!(
            "the stacks carry no webcam intrinsics: set [camera.intrinsics] or \
             camera.intrinsics-file (a ROS camera_info YAML) from a camera calibration"
        );
    }
    if let Some(d) = depth {
        if d.webcam_from_kinect.is_none() {
            tracing::warn!(
                "the depth sensor's pose relative to the webcam is unknown, so its depth cannot \
                 be registered into the webcam grid: set [depth-sensor.pose] (webcam_from_kinect)"
            );
        } else {
            tracing::info!(pose = said(d.pose_origin), "depth-sensor pose");
        }
    }
}

/// What the configuration alone says about the stacks. `validate` and `run` share it, and
/// `run` checks it before any device is opened or any memory touched, so a geometry that
/// cannot fit is refused at once instead of after the simulator has rendered it.
struct Preflight {
    /// The largest stack the configuration asks for (the device may settle on less).
    layout: StackLayout,
    /// The sweep, when the configuration alone decides it (the simulator); then `layout` is
    /// what the daemon will publish rather than what it asks a device for.
    plan: Option<SweepPlan>,
}

fn preflight(cfg: &Config) -> Result<Preflight, Failure> {
    let (slices, plan) = match cfg.camera.backend {
        CameraBackend::Sim => {
            let rig = backends::sim_rig(cfg)
                .context("the simulated scene ([sim])")
                .or_exit(Exit::Config)?;
            rig.validate()
                .context("the simulated webcam ([camera] and [sim])")
                .or_exit(Exit::Config)?;
            let lens = cfg
                .camera
                .lens
                .map_or_else(|| rig.lens_model(), LensModel::from);
            let plan = cfg
                .sweep
                .plan(rig.sweep_control(), Some(&lens))
                .context("cannot plan the sweep on the simulated webcam")
                .or_exit(Exit::Config)?;
            (plan.controls.len(), Some(plan))
        }
        // The device's control range is known once it is open; `run` plans then.
        CameraBackend::V4l2 if cfg.sweep.values.is_empty() => (cfg.sweep.slices, None),
        CameraBackend::V4l2 => (cfg.sweep.values.len(), None),
    };
    // Both depth backends deliver the Kinect V2's 512×424 depth image.
    let kinect = focusd_sim::kinect_v2_intrinsics();
    let layout = StackLayout {
        slice_count: u32::try_from(slices).or_exit(Exit::Config)?,
        width: cfg.camera.width,
        height: cfg.camera.height,
        row_stride_bytes: cfg.camera.width.saturating_mul(3),
        pixel_format: FOURCC_RGB24,
        depth_size: (cfg.depth_sensor.backend != DepthBackend::None)
            .then_some((kinect.width, kinect.height)),
        ground_truth: cfg.camera.backend == CameraBackend::Sim,
    };
    layout
        .payload_len()
        .context("the configured stack geometry")
        .or_exit(Exit::Config)?;
    Ok(Preflight { layout, plan })
}

fn validate(file: &std::path::Path) -> Result<(), Failure> {
    let cfg = Config::load(file).or_exit(Exit::Config)?;
    let pre = preflight(&cfg)?;
    let stack_mib = pre.layout.payload_len().map_or(0, |n| n.div_ceil(1 << 20));
    println!(
        "{}: ok ({} slices of {}x{}{}, {stack_mib} MiB per stack)",
        file.display(),
        pre.layout.slice_count,
        pre.layout.width,
        pre.layout.height,
        if pre.plan.is_some() {
            ""
        } else {
            " at most, as the device allows"
        },
    );
    if let Some(plan) = &pre.plan {
        print_plan(plan);
    }
    if let Err(e) = publisher::check_room(&cfg, &pre.layout) {
        // The file may be meant for another machine: say so, but it is not invalid.
        println!("note: on this machine: {e:#}");
    }
    Ok(())
}

fn run(args: &RunArgs) -> Result<(), Failure> {
    let cfg = load_config(args)?;
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    // Everything the configuration alone decides, before any device is opened.
    let pre = preflight(&cfg)?;
    publisher::check_room(&cfg, &pre.layout).or_exit(Exit::Ipc)?;
    // The depth sensor first: a webcam streams from the moment it opens, and every frame it
    // delivers while a slow sensor (a Kinect takes seconds) opens would be counted dropped.
    let mut depth = backends::open_depth(&cfg)
        .map(|open| {
            depth::DepthThread::spawn(
                open,
                cfg.depth_sensor.queue_frames,
                cfg.depth_sensor.max_frames_per_stack,
            )
        })
        .transpose()
        .or_exit(Exit::Device)?;
    let mut camera = backends::open_camera(&cfg).or_exit(Exit::Device)?;
    let info = camera.info();
    tracing::info!(
        camera = %info.description,
        width = info.width,
        height = info.height,
        fps = info.fps,
        control = %info.sweep_control,
        "camera open"
    );
    let camera_facts = facts::camera(&cfg, &info);
    let plan = cfg
        .sweep
        .plan(info.sweep_control, camera_facts.lens.as_ref())
        .with_context(|| format!("cannot plan the sweep on camera {}", info.description))
        .or_exit(Exit::Config)?;
    log_plan(&plan);
    let positions = plan.controls;
    let depth_facts = depth.as_ref().map(|d| facts::depth(&cfg, &d.info));
    log_facts(&camera_facts, depth_facts.as_ref());
    let layout = StackLayout {
        slice_count: u32::try_from(positions.len()).or_exit(Exit::Config)?,
        width: info.width,
        height: info.height,
        row_stride_bytes: info.width * 3,
        pixel_format: FOURCC_RGB24,
        depth_size: depth_facts
            .as_ref()
            .map(|d| (d.intrinsics.width, d.intrinsics.height)),
        ground_truth: camera.ground_truth_depth_m().is_some(),
    };
    let template = header_template(&layout, &camera_facts, depth_facts.as_ref(), &cfg)
        .or_exit(Exit::Config)?;
    // Before any shared memory is touched: a full /dev/shm must be an error, not a SIGBUS.
    publisher::check_room(&cfg, &layout).or_exit(Exit::Ipc)?;
    let node = process::node("focusd", &cfg)?;
    let publisher = publisher::StackPublisher::new(
        &node,
        &names,
        &layout,
        &template,
        &cfg.publish,
        publisher::publishes_slices(&cfg),
    )
    .or_exit(Exit::Ipc)?;
    let stats = StatsPublisher::new(&node, &names, "focusd").or_exit(Exit::Ipc)?;
    // Every chunk backed by memory now: a /dev/shm that fills later cannot SIGBUS the sweep.
    let reserved = reserve_segments(&cfg, "the stack service").or_exit(Exit::Ipc)?;
    tracing::info!(reserved_mib = reserved >> 20, "shared memory reserved");
    camera.prepare_sweep(&positions);
    if let Some(d) = depth.as_mut() {
        d.start_reading();
    }
    tracing::info!(
        prefix = %names.prefix(),
        slices = positions.len(),
        ?positions,
        mode = ?cfg.sweep.mode,
        "services created; sweeping"
    );
    let settings = capture::SweepSettings {
        positions,
        direction: cfg.sweep.direction.into(),
        mode: cfg.sweep.mode,
        settle_frames: cfg.sweep.settle_frames,
        max_stacks: cfg.sweep.max_stacks,
        stats_interval: Duration::from_millis(cfg.publish.stats_interval_ms),
        fps: info.fps,
    };
    let mut capture =
        capture::Capture::new(&node, settings, camera, depth, publisher, stats, &template);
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
    result.or_exit(Exit::Runtime)
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    process::main("info", || match cli.command {
        Command::Validate { file } => validate(&file),
        Command::CalibrateSettle {
            run: args,
            frames_per_step,
            write,
        } => {
            let cfg = load_config(&args)?;
            let target = if write {
                Some(args.config.as_deref().ok_or_else(|| {
                    Failure::new(
                        Exit::Config,
                        anyhow::anyhow!("--write needs --config FILE to write into"),
                    )
                })?)
            } else {
                None
            };
            calibrate::run(&cfg, frames_per_step, target)
        }
        Command::Run(args) => run(&args),
    })
}
