//! `focus-sim`: renders a focal stack of the simulated rig as a stack record (`focusd_record`:
//! slice PNGs, exact ground-truth depth and one fake Kinect frame as `.npy` float32 metres with
//! previews, the exact calibration in `stack.json`) from a seeded procedural scene or from any
//! RGB-D pair. The focus positions come from the daemon's own sweep planner
//! (`SweepConfig::plan`, from `--config`'s `[sweep]` and the flags), so a rendered stack holds
//! what the daemon would publish; `--values` renders explicit controls.
//!
//! ```text
//! focus-sim render --preset dslr --slices 16 --plan depth-of-field --seed 7 --out DIR
//! focus-sim render --rgb X.png --depth D.png --fx 525 --preset dslr --out DIR
//! focus-sim render --values 0,50,100,150,200,250 --out DIR
//! ```

#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use focusd_core::config::{Config, LensPreset, SweepConfig, SweepPlanKind};
use focusd_core::device::{Camera, DepthSensor};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_record::{
    slice_file, DepthSensorRecord, LensRecord, Record, RecordMeta, SliceRecord, TransformRecord,
};
use focusd_sim::{SceneKind, SimCamera, SimKinect, SimRig};

#[derive(Parser)]
#[command(
    version,
    about = "Render focal stacks with exact ground truth from the focusd simulator"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a focal stack plus ground truth and calibration into a directory.
    Render(RenderArgs),
}

#[derive(clap::Args)]
struct RenderArgs {
    /// Lens preset: c920 (a Logitech C920, 3.7 mm f/2.0: little blur) or dslr (50 mm f/1.8
    /// on APS-C: shallow depth of field).
    #[arg(long, value_enum, default_value = "c920")]
    preset: LensPreset,
    /// Daemon configuration whose `[sweep]` plans the slices (default: the built-in one).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Number of slices (overrides sweep.slices).
    #[arg(long)]
    slices: Option<usize>,
    /// Sweep plan (overrides sweep.plan): even-control or depth-of-field.
    #[arg(long, value_enum)]
    plan: Option<SweepPlanKind>,
    /// Nearest depth of the depth-of-field plan, m (overrides sweep.near-m).
    #[arg(long)]
    near_m: Option<f64>,
    /// Farthest depth of the depth-of-field plan, m (overrides sweep.far-m; inf allowed).
    #[arg(long)]
    far_m: Option<f64>,
    /// Explicit focus controls, comma-separated (overrides the plan), e.g. 0,25,50.
    #[arg(long, value_delimiter = ',')]
    values: Vec<i32>,
    /// Seed of the scene and the noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output width (procedural scenes; RGB-D input uses the image's size).
    #[arg(long)]
    width: Option<u32>,
    /// Output height (procedural scenes; RGB-D input uses the image's size).
    #[arg(long)]
    height: Option<u32>,
    /// All-in-focus 8-bit PNG of an RGB-D pair (needs --depth).
    #[arg(long)]
    rgb: Option<PathBuf>,
    /// Depth of the RGB-D pair: 16-bit PNG in mm or .npy float32 in m (needs --rgb).
    #[arg(long)]
    depth: Option<PathBuf>,
    /// Focal length in px of the RGB-D image (default: the lens preset's).
    #[arg(long)]
    fx: Option<f64>,
    /// Principal point x of the RGB-D image (default: image centre).
    #[arg(long)]
    cx: Option<f64>,
    /// Principal point y of the RGB-D image (default: image centre).
    #[arg(long)]
    cy: Option<f64>,
    /// Write noise-free slices (no shot or read noise, only 8-bit rounding).
    #[arg(long)]
    no_noise: bool,
    /// Focus breathing: magnification change across the control range (e.g. 0.02).
    #[arg(long, default_value_t = 0.0)]
    breathing: f64,
    /// Output directory (created if missing).
    #[arg(long)]
    out: PathBuf,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    process::main("warn", || match &cli.command {
        Command::Render(args) => render(args),
    })
}

fn build_config(a: &RenderArgs) -> Result<SimRig> {
    let mut cfg = SimRig {
        seed: a.seed,
        preset: a.preset,
        realtime: false,
        focus_breathing: a.breathing,
        ..SimRig::default()
    };
    if a.no_noise {
        cfg.read_noise = 0.0;
        cfg.shot_noise = false;
        cfg.kinect.noise_base_m = 0.0;
        cfg.kinect.noise_quadratic_per_m = 0.0;
    }
    match (&a.rgb, &a.depth) {
        (None, None) => {
            if a.fx.is_some() || a.cx.is_some() || a.cy.is_some() {
                bail!("--fx/--cx/--cy describe an RGB-D input; pass them with --rgb and --depth");
            }
            cfg.width = a.width.unwrap_or(640);
            cfg.height = a.height.unwrap_or(480);
        }
        (Some(rgb), Some(depth)) => {
            let (w, h) = image::image_dimensions(rgb).with_context(|| {
                format!(
                    "--rgb {}: cannot read the PNG header; pass an 8-bit PNG",
                    rgb.display()
                )
            })?;
            if a.width.is_some_and(|x| x != w) || a.height.is_some_and(|y| y != h) {
                bail!(
                    "--width/--height disagree with --rgb {} ({w}x{h}); drop them, the size \
                     comes from the image",
                    rgb.display()
                );
            }
            cfg.width = w;
            cfg.height = h;
            let f =
                a.fx.unwrap_or_else(|| cfg.lens_model().lens.focal_length_px());
            cfg.scene = SceneKind::rgbd(rgb.clone(), depth.clone(), (w, h), f, (a.cx, a.cy));
        }
        (Some(_), None) => bail!("--rgb needs --depth D.png (16-bit mm) or D.npy (float32 m)"),
        (None, Some(_)) => bail!("--depth needs --rgb X.png (the all-in-focus image)"),
    }
    Ok(cfg)
}

/// The sweep the daemon would run: `--config`'s `[sweep]` (or the defaults) with the flags on
/// top, validated like any configuration.
fn sweep_config(a: &RenderArgs) -> Result<SweepConfig> {
    let mut cfg = match &a.config {
        Some(path) => {
            Config::load(path)
                .with_context(|| format!("--config {}", path.display()))?
                .sweep
        }
        None => SweepConfig::default(),
    };
    if let Some(n) = a.slices {
        cfg.slices = n;
        cfg.values.clear();
    }
    if let Some(p) = a.plan {
        cfg.plan = p;
    }
    if let Some(v) = a.near_m {
        cfg.near_m = v;
    }
    if let Some(v) = a.far_m {
        cfg.far_m = v;
    }
    if !a.values.is_empty() {
        cfg.values.clone_from(&a.values);
    }
    let whole = Config {
        sweep: cfg,
        ..Config::default()
    };
    whole
        .validate()
        .context("the sweep asked for (flags over --config)")?;
    Ok(whole.sweep)
}

#[expect(
    clippy::too_many_lines,
    reason = "one linear recipe (render every slice, the ground truth and a Kinect frame, \
              write)"
)]
fn render(a: &RenderArgs) -> Result<(), Failure> {
    let cfg = build_config(a).or_exit(Exit::Config)?;
    let mut cam = SimCamera::new(&cfg)
        .context("cannot build the simulated webcam")
        .or_exit(Exit::Config)?;
    let mut kinect = SimKinect::new(&cfg)
        .context("cannot build the simulated Kinect")
        .or_exit(Exit::Config)?;
    let info = cam.info();
    let lens = info
        .lens
        .context("the simulator always knows its lens")
        .or_exit(Exit::Runtime)?;
    let breathing = info.breathing_per_control.unwrap_or(0.0);
    let (w, h) = (info.width, info.height);
    let plan = sweep_config(a)
        .and_then(|sweep| {
            sweep
                .plan(info.sweep_control, Some(&lens))
                .context("cannot plan the sweep on the simulated webcam")
        })
        .or_exit(Exit::Config)?;
    for w in &plan.warnings {
        eprintln!("focus-sim: warning: {w}");
    }
    let n = plan.controls.len();
    let mut slices = Vec::new();
    let mut slice_meta = Vec::new();
    let mut buf = vec![0u8; (w * h * 3) as usize];
    for (i, &control) in plan.controls.iter().enumerate() {
        let img = cam.render_noise_free(f64::from(control));
        cam.expose_image(&img, &mut buf);
        slices.push(std::borrow::Cow::Owned(buf.clone()));
        slice_meta.push(SliceRecord {
            file: slice_file(i),
            focus_requested: control,
            focus_control: f64::from(control),
            in_focus_distance_m: Some(lens.in_focus_distance_m(f64::from(control)))
                .filter(|d| d.is_finite()),
            exposure_micros: cfg.exposure_micros,
            frames_discarded: 0,
            timestamp_nanos: 0,
            camera_sequence: i as u64,
        });
        eprint!("\rfocus-sim: slice {}/{n}", i + 1);
    }
    eprintln!();
    let truth = cam.truth_depth_m().to_vec();
    let frame = kinect
        .next_frame()
        .context("fake Kinect frame")
        .or_exit(Exit::Runtime)?;
    let kinfo = kinect.info();
    let scene = match &cfg.scene {
        SceneKind::Planes => "planes scene".to_owned(),
        SceneKind::Rgbd { rgb, .. } => format!("RGB-D scene {}", rgb.display()),
        SceneKind::Scenario(sc) => format!("the static part of scenario \"{}\"", sc.description),
    };
    let record = Record {
        meta: RecordMeta {
            format: focusd_record::FORMAT.to_owned(),
            version: focusd_record::VERSION,
            source: format!(
                "focus-sim render (preset {}, seed {}, {scene}, read noise {} DN, shot noise {})",
                cfg.preset.name(),
                cfg.seed,
                cfg.read_noise,
                if cfg.shot_noise { "on" } else { "off" }
            ),
            sequence: 0,
            sweep_start_nanos: 0,
            sweep_end_nanos: 0,
            publish_nanos: 0,
            width: w,
            height: h,
            rolling: false,
            frames_dropped_total: 0,
            stacks_dropped_total: 0,
            slices: slice_meta,
            intrinsics: Some(cam.intrinsics()),
            lens: Some(LensRecord::new(&lens, breathing)),
            depth_sensor: Some(DepthSensorRecord {
                width: frame.width,
                height: frame.height,
                frames_aggregated: 1,
                first_timestamp_nanos: frame.timestamp_nanos,
                last_timestamp_nanos: frame.timestamp_nanos,
                first_device_ticks: u64::from(frame.device_ticks),
                last_device_ticks: u64::from(frame.device_ticks),
                intrinsics: kinfo.intrinsics,
                webcam_from_kinect: kinfo.webcam_from_kinect.map(|p| TransformRecord {
                    rotation: p.rotation,
                    translation_m: p.translation_m,
                }),
            }),
            ground_truth: true,
            depth_method: None,
            depth_far_bound_m: None,
        },
        slices,
        ground_truth_m: Some(std::borrow::Cow::Owned(truth)),
        depth_sensor_m: Some(std::borrow::Cow::Borrowed(&frame.depth_m)),
        depth: None,
    };
    record
        .write(&a.out)
        .with_context(|| format!("--out {}: cannot write the record", a.out.display()))
        .or_exit(Exit::Runtime)?;
    println!(
        "focus-sim: wrote a stack record of {n} slices with ground truth to {}",
        a.out.display()
    );
    Ok(())
}
