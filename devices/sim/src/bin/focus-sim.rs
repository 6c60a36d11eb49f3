//! `focus-sim`: renders a focal stack of the simulated rig to files — slice PNGs, exact
//! ground-truth depth (16-bit PNG in mm and `.npy` float32 in m), one fake Kinect frame and
//! the exact calibration as JSON — from a seeded procedural scene or from any RGB-D pair.
//!
//! ```text
//! focus-sim render --preset dslr --slices 52 --seed 7 --out DIR
//! focus-sim render --rgb X.png --depth D.png --preset dslr --out DIR
//! ```

#![forbid(unsafe_code)]
#![expect(
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss,
    reason = "pixel values are clamped to the target range before each cast"
)]

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use focusd_core::device::{Camera, DepthSensor, Intrinsics};
use focusd_sim::{write_npy_f32, LensPreset, SceneKind, SimCamera, SimConfig, SimKinect};
use serde_json::json;

#[derive(Parser)]
#[command(
    version,
    about = "Render focal stacks with exact ground truth from the focusd simulator"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Preset {
    /// Logitech C920-like: 3.7 mm f/2.0 (little blur).
    C920,
    /// 50 mm f/1.8 on APS-C (shallow depth of field).
    Dslr,
}

#[derive(Subcommand)]
enum Command {
    /// Render a focal stack plus ground truth and calibration into a directory.
    Render(RenderArgs),
}

#[derive(clap::Args)]
struct RenderArgs {
    /// Lens preset.
    #[arg(long, value_enum, default_value = "c920")]
    preset: Preset,
    /// Number of slices, evenly spaced over the focus control range (fractional controls).
    #[arg(long, default_value_t = 52)]
    slices: u32,
    /// Snap slice controls to the device's integer step (5), as a real sweep would.
    #[arg(long)]
    snap: bool,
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
    let result = match cli.command {
        Command::Render(args) => render(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("focus-sim: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn build_config(a: &RenderArgs) -> Result<SimConfig> {
    let preset = match a.preset {
        Preset::C920 => LensPreset::C920,
        Preset::Dslr => LensPreset::Dslr,
    };
    let mut cfg = SimConfig {
        seed: a.seed,
        preset,
        realtime: false,
        focus_breathing: a.breathing,
        ..SimConfig::default()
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
            let intrinsics = Intrinsics {
                width: w,
                height: h,
                fx: f,
                fy: f,
                cx: a.cx.unwrap_or((f64::from(w) - 1.0) / 2.0),
                cy: a.cy.unwrap_or((f64::from(h) - 1.0) / 2.0),
                distortion: [0.0; 5],
            };
            cfg.scene = SceneKind::Rgbd {
                rgb: rgb.clone(),
                depth: depth.clone(),
                intrinsics: Some(intrinsics),
            };
        }
        (Some(_), None) => bail!("--rgb needs --depth D.png (16-bit mm) or D.npy (float32 m)"),
        (None, Some(_)) => bail!("--depth needs --rgb X.png (the all-in-focus image)"),
    }
    if a.slices == 0 {
        bail!("--slices must be at least 1");
    }
    Ok(cfg)
}

fn save_rgb(path: &Path, w: u32, h: u32, data: Vec<u8>) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, data).context("RGB buffer has the wrong size")?;
    img.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

fn save_depth_mm(path: &Path, w: u32, h: u32, depth_m: &[f32]) -> Result<()> {
    let mm: Vec<u16> = depth_m
        .iter()
        .map(|&d| (f64::from(d) * 1000.0).round().clamp(0.0, 65535.0) as u16)
        .collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, mm)
        .context("depth buffer has the wrong size")?;
    img.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

fn finite(v: f64) -> serde_json::Value {
    if v.is_finite() {
        json!(v)
    } else {
        serde_json::Value::Null
    }
}

fn intrinsics_json(k: &Intrinsics) -> serde_json::Value {
    json!({
        "width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
        "distortion_k1_k2_p1_p2_k3": k.distortion,
    })
}

#[expect(
    clippy::too_many_lines,
    clippy::many_single_char_names,
    reason = "one linear recipe writing every output file, with the textbook w, h, k, n"
)]
fn render(a: &RenderArgs) -> Result<()> {
    let cfg = build_config(a)?;
    std::fs::create_dir_all(&a.out).with_context(|| {
        format!(
            "--out {}: cannot create the output directory",
            a.out.display()
        )
    })?;
    let mut cam = SimCamera::new(&cfg).context("cannot build the simulated webcam")?;
    let mut kinect = SimKinect::new(&cfg).context("cannot build the simulated Kinect")?;
    let info = cam.info();
    let lens = cam
        .lens_model()
        .context("the simulator always knows its lens")?;
    let (w, h) = (info.width, info.height);
    let range = info.sweep_control;
    let n = a.slices;
    let mut slices = Vec::new();
    let mut buf = vec![0u8; (w * h * 3) as usize];
    for i in 0..n {
        let t = if n == 1 {
            0.0
        } else {
            f64::from(i) / f64::from(n - 1)
        };
        let mut control = f64::from(range.min) + t * f64::from(range.max - range.min);
        if a.snap {
            control = f64::from(range.min)
                + ((control - f64::from(range.min)) / f64::from(range.step)).round()
                    * f64::from(range.step);
        }
        let img = cam.render_noise_free(control);
        cam.expose_image(&img, &mut buf);
        let file = format!("slice_{i:03}.png");
        save_rgb(&a.out.join(&file), w, h, buf.clone())?;
        slices.push(json!({
            "index": i,
            "file": file,
            "control": control,
            "in_focus_distance_m": finite(lens.in_focus_distance_m(control)),
            "magnification": cam.magnification(control),
        }));
        eprint!("\rfocus-sim: slice {}/{n}", i + 1);
    }
    eprintln!();
    let view = cam.all_in_focus();
    let aif: Vec<u8> = view
        .rgb
        .iter()
        .flat_map(|p| p.map(|v| (v * 255.0 + 0.5).clamp(0.0, 255.0) as u8))
        .collect();
    save_rgb(&a.out.join("all_in_focus.png"), w, h, aif)?;
    save_depth_mm(&a.out.join("depth_mm.png"), w, h, &view.depth_m)?;
    let npy = a.out.join("depth_m.npy");
    write_npy_f32(&npy, w as usize, h as usize, &view.depth_m)
        .with_context(|| format!("cannot write {}", npy.display()))?;
    let frame = kinect.next_frame().context("fake Kinect frame")?;
    save_depth_mm(
        &a.out.join("kinect_depth_mm.png"),
        frame.width,
        frame.height,
        &frame.depth_m,
    )?;
    let npy = a.out.join("kinect_depth_m.npy");
    write_npy_f32(
        &npy,
        frame.width as usize,
        frame.height as usize,
        &frame.depth_m,
    )
    .with_context(|| format!("cannot write {}", npy.display()))?;
    let kinfo = kinect.info();
    let k = cam.intrinsics();
    let calib = json!({
        "generator": "focus-sim",
        "preset": cfg.preset.name(),
        "seed": cfg.seed,
        "scene": match &cfg.scene {
            SceneKind::Planes => json!("planes"),
            SceneKind::Rgbd { rgb, depth, .. } =>
                json!({"rgb": rgb.display().to_string(), "depth": depth.display().to_string()}),
        },
        "frames": "OpenCV: x right, y down, z forward; pixel centres at integer coordinates",
        "webcam": {
            "intrinsics": intrinsics_json(&k),
            "sweep_control": {"min": range.min, "max": range.max, "step": range.step,
                              "default": range.default},
            "focus_breathing": cfg.focus_breathing,
        },
        "lens": {
            "focal_length_mm": lens.lens.focal_length_mm,
            "f_number": lens.lens.f_number,
            "pixel_pitch_um": lens.lens.pixel_pitch_um,
            "focus": {
                "control_min": lens.focus.control_min,
                "control_max": lens.focus.control_max,
                "sensor_distance_at_min_mm": lens.focus.sensor_distance_at_min_mm,
                "sensor_distance_at_max_mm": lens.focus.sensor_distance_at_max_mm,
            },
            "blur_formula": "c = (f/N) * f * |d - s| / (d * (s - f)), pixels = c / pitch",
        },
        "noise": {
            "read_noise_dn": cfg.read_noise, "shot_noise": cfg.shot_noise,
            "electrons_per_dn": cfg.electrons_per_dn,
        },
        "kinect": {
            "intrinsics": intrinsics_json(&kinfo.intrinsics),
            "webcam_from_kinect": {
                "rotation": kinfo.webcam_from_kinect.rotation,
                "translation_m": kinfo.webcam_from_kinect.translation_m,
            },
            "min_range_m": cfg.kinect.min_range_m,
            "max_range_m": cfg.kinect.max_range_m,
            "invalid": 0.0,
        },
        "ground_truth": {
            "depth_mm_png": "depth_mm.png", "depth_m_npy": "depth_m.npy",
            "depth_is": "z in the webcam frame, metres, at control min magnification",
            "kinect_depth_mm_png": "kinect_depth_mm.png", "kinect_depth_m_npy": "kinect_depth_m.npy",
            "all_in_focus_png": "all_in_focus.png",
        },
        "slices": slices,
    });
    let path = a.out.join("calibration.json");
    let text = serde_json::to_string_pretty(&calib).context("serialise calibration")?;
    std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
    println!(
        "focus-sim: wrote {n} slices, ground truth and calibration.json to {}",
        a.out.display()
    );
    Ok(())
}
