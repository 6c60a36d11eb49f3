//! `focus-dff calibrate`: fits the lens focus model from stacks that carry depth-sensor depth,
//! and optionally writes it into the config file as `[camera.lens]` (the daemon stamps it
//! into every stack from its next start).

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use focusd_core::config::{edit, Config, LensConfig};
use focusd_core::geometry::Registration;
use focusd_core::optics::{FocusModel, LensModel, ThinLens};
use focusd_dff::calib::{collect_samples, fit_focus_model, FocusFit, FocusFitConfig, FocusSample};
use focusd_dff::{DepthFromFocus, DffParams};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{RateLimiter, StackSubscriber};
use focusd_shm_schema::{ServiceNames, StackView};

use crate::common;

/// Options of `focus-dff calibrate`.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    /// Stacks with depth to collect.
    pub stacks: usize,
    /// Every `stride`-th registered pixel (both directions) becomes a sample.
    pub stride: usize,
    /// Focal length in mm when the stacks carry no lens model.
    pub focal_length_mm: Option<f64>,
    /// Inlier threshold of the robust fit, control units.
    pub inlier_threshold: f64,
    /// The depth-from-focus confidence gate for samples (in place of `dff.min-confidence`).
    pub min_confidence: f32,
    /// Give up after this long without enough stacks.
    pub timeout: Duration,
    /// Write the fitted model into this config file.
    pub write: Option<std::path::PathBuf>,
}

/// The default sample gate: measured on the simulator's C920 lens (3.7 mm f/2, 640×480)
/// swept over controls 0–70 (infinity to 0.26 m) with the scene at 0.6–6 m, the live gate
/// of 0.4 keeps 1 pixel in 307 200 and 0.2 keeps 39 %, from which the fit recovers the lens
/// (`calibration_recovers_a_webcam_lens_with_little_blur` in this crate's process test).
pub const MIN_CONFIDENCE: f32 = 0.2;

/// What a stack contributed.
struct Collected {
    samples: Vec<FocusSample>,
    stacks: usize,
    /// The stacks' own lens model (the simulator's exact one), when they carried it.
    stack_lens: Option<LensModel>,
    /// Control values swept (min, max).
    swept: (i32, i32),
}

/// A lens to run depth from focus with when none is known yet: only the peak controls are used,
/// so any model that maps every control to a finite distance will do.
fn placeholder_lens(f_mm: f64, c0: i32, c1: i32) -> LensModel {
    LensModel {
        lens: ThinLens {
            focal_length_mm: f_mm,
            f_number: 2.0,
            pixel_pitch_um: 3.0,
        },
        focus: FocusModel {
            control_min: c0,
            control_max: c1,
            sensor_distance_at_min_mm: f_mm * 1.001,
            sensor_distance_at_max_mm: f_mm * 1.1,
        },
    }
}

/// Per-stack work of the calibration: depth from focus for the peak controls, registration of
/// the depth sensor, pairing.
struct Collector<'a> {
    opts: &'a CalibrateOptions,
    params: DffParams,
    dff: Option<DepthFromFocus>,
    reg: Registration,
    depth: Vec<f32>,
    conf: Vec<f32>,
    registered: Vec<f32>,
    out: Collected,
}

fn runtime(e: impl Into<anyhow::Error>) -> Failure {
    Failure::new(Exit::Runtime, e)
}

impl Collector<'_> {
    /// Adds the samples of one stack that carries depth-sensor depth `kinect`.
    fn add(&mut self, view: &StackView<'_>, kinect: &[f32]) -> Result<(), Failure> {
        let h = view.header();
        let controls = common::controls(view).map_err(runtime)?;
        let (cmin, cmax) = (
            controls.iter().copied().min().unwrap_or(0),
            controls.iter().copied().max().unwrap_or(0),
        );
        let out = &mut self.out;
        out.swept = (out.swept.0.min(cmin), out.swept.1.max(cmax));
        let stack_lens = view.lens().map(|(l, _)| l);
        out.stack_lens = out.stack_lens.or(stack_lens);
        let focal = focal_length(self.opts, stack_lens.as_ref()).or_exit(Exit::Config)?;
        let lens = placeholder_lens(focal, cmin, cmax);
        let webcam = view.intrinsics().ok_or_else(|| {
            Failure::new(
                Exit::Config,
                anyhow!(
                    "the stacks carry no webcam intrinsics (FLAG_INTRINSICS) to register the \
                     depth sensor with: set [camera.intrinsics] or camera.intrinsics-file (a ROS \
                     camera_info YAML) from a camera calibration and restart focusd"
                ),
            )
        })?;
        let pose = view.depth_pose().ok_or_else(|| {
            Failure::new(
                Exit::Config,
                anyhow!(
                    "the stacks do not say where the depth sensor sits (FLAG_DEPTH_POSE): set \
                     [depth-sensor.pose] (webcam_from_kinect) and restart focusd"
                ),
            )
        })?;
        let ir = view
            .depth_intrinsics()
            .ok_or_else(|| runtime(anyhow!("the stack carries no depth block")))?;
        let (w, ht) = (h.width, h.height);
        let n = w as usize * ht as usize;
        let d = match &mut self.dff {
            Some(d) if (d.width(), d.height()) == (w, ht) => d,
            slot => {
                slot.insert(DepthFromFocus::new(w, ht, self.params.clone()).or_exit(Exit::Config)?)
            }
        };
        self.depth.resize(n, 0.0);
        self.conf.resize(n, 0.0);
        self.registered.resize(n, 0.0);
        let sv = common::focal_stack(view, &controls).map_err(runtime)?;
        d.compute(&sv, &lens, &mut self.depth, &mut self.conf)
            .map_err(runtime)?;
        let filled = self
            .reg
            .register(kinect, &ir, &pose, &webcam, &mut self.registered)
            .map_err(runtime)?;
        let before = out.samples.len();
        collect_samples(
            d.peak_control(),
            &self.registered,
            w as usize,
            self.opts.stride,
            &mut out.samples,
        );
        out.stacks += 1;
        tracing::info!(
            sequence = h.sequence,
            registered_px = filled,
            samples = out.samples.len() - before,
            "stack {} of {}",
            out.stacks,
            self.opts.stacks
        );
        Ok(())
    }
}

fn collect(cfg: &Config, opts: &CalibrateOptions) -> Result<Collected, Failure> {
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    let node = process::node("focus-dff-calibrate", cfg)?;
    let mut sub = StackSubscriber::new(&names, cfg.publish.subscriber_buffer);
    let mut collector = Collector {
        opts,
        params: DffParams {
            min_confidence: opts.min_confidence,
            ..DffParams::from_config(&cfg.dff)
        },
        dff: None,
        reg: Registration::new(),
        depth: Vec::new(),
        conf: Vec::new(),
        registered: Vec::new(),
        out: Collected {
            samples: Vec::new(),
            stacks: 0,
            stack_lens: None,
            swept: (i32::MAX, i32::MIN),
        },
    };
    let mut no_depth = RateLimiter::new(Duration::from_secs(5));
    let deadline = Instant::now() + opts.timeout;
    while collector.out.stacks < opts.stacks {
        let got = collector.out.stacks;
        let Some(stack) = common::next_calibration_stack(&mut sub, &node, deadline, || {
            format!(
                "only {got} of {} stacks with depth-sensor depth arrived within {:?}; is focusd running with a depth sensor ([depth-sensor] backend) on prefix {:?}?",
                opts.stacks, opts.timeout, cfg.publish.prefix
            )
        })
        .map_err(runtime)?
        else {
            continue;
        };
        let view = stack.view();
        match view.depth_m() {
            Some(kinect) => collector.add(&view, kinect)?,
            None => {
                if no_depth.allow().is_some() {
                    let why = if view.header().flags & focusd_shm_schema::FLAG_DEPTH_MISSING != 0 {
                        "its sweep saw no depth frame (FLAG_DEPTH_MISSING: the depth sensor is \
                         reconnecting or late)"
                    } else {
                        "the daemon runs without a depth sensor (no FLAG_DEPTH)"
                    };
                    tracing::warn!(
                        sequence = view.header().sequence,
                        "stack carries no depth-sensor depth: {why}; waiting for one that does"
                    );
                }
            }
        }
    }
    Ok(collector.out)
}

/// The focal length to fit with: `--focal-length-mm`, else the stacks' lens's.
fn focal_length(opts: &CalibrateOptions, stack: Option<&LensModel>) -> Result<f64> {
    let f = opts
        .focal_length_mm
        .or(stack.map(|l| l.lens.focal_length_mm))
        .context("no focal length known: give --focal-length-mm (the lens datasheet value, e.g. 3.67 for a Logitech C920)")?;
    if !(f.is_finite() && f > 0.0) {
        bail!("focal length {f} mm is not positive");
    }
    Ok(f)
}

/// Relative in-focus-distance error of `fitted` against `truth` at every control of the swept
/// range: (median, max).
fn error_over_range(fitted: &LensModel, truth: &LensModel, swept: (i32, i32)) -> (f64, f64) {
    let mut errs: Vec<f64> = (swept.0..=swept.1)
        .filter_map(|c| {
            let (a, b) = (
                fitted.in_focus_distance_m(f64::from(c)),
                truth.in_focus_distance_m(f64::from(c)),
            );
            (a.is_finite() && b.is_finite()).then(|| ((a - b) / b).abs())
        })
        .collect();
    if errs.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    errs.sort_by(f64::total_cmp);
    (errs[errs.len() / 2], errs[errs.len() - 1])
}

/// Writes `[camera.lens]` into the TOML file at `path` (replacing an earlier one), keeping
/// every other line and comment.
///
/// # Errors
/// [`edit::EditError`]; the file is unchanged then.
pub fn write_lens(path: &Path, lens: &LensModel) -> Result<Config, edit::EditError> {
    let l = LensConfig::from(*lens);
    edit::edit(path, |doc| {
        edit::table(doc, "camera").remove("lens");
        let t = edit::table(doc, "camera.lens");
        t.decor_mut().set_prefix(
            "\n# Lens focus model fitted by `focus-dff calibrate`; focusd stamps it into every stack.\n",
        );
        t["focal-length-mm"] = edit::float(l.focal_length_mm);
        if let Some(n) = l.f_number {
            t["f-number"] = edit::float(n);
        }
        if let Some(p) = l.pixel_pitch_um {
            t["pixel-pitch-um"] = edit::float(p);
        }
        t["control-min"] = edit::integer(i64::from(l.control_min));
        t["control-max"] = edit::integer(i64::from(l.control_max));
        t["sensor-distance-at-min-mm"] = edit::float(l.sensor_distance_at_min_mm);
        t["sensor-distance-at-max-mm"] = edit::float(l.sensor_distance_at_max_mm);
    })
}

/// The exit code of a failed write-back.
pub fn edit_failure(e: edit::EditError) -> Failure {
    let exit = match e {
        edit::EditError::Io { .. } => Exit::Runtime,
        edit::EditError::Syntax { .. } | edit::EditError::Invalid { .. } => Exit::Config,
    };
    Failure::new(exit, e)
}

fn print_fit(fit: &FocusFit, lens: &LensModel, collected: &Collected) {
    let m = &fit.model;
    println!("lens focus model fitted from {} stacks:", collected.stacks);
    println!(
        "  samples {} usable, {} inliers, rms residual {:.2} control units",
        fit.usable, fit.inliers, fit.rms_residual_control
    );
    println!(
        "  focal-length-mm           = {}",
        lens.lens.focal_length_mm
    );
    println!("  control-min               = {}", m.control_min);
    println!("  control-max               = {}", m.control_max);
    println!(
        "  sensor-distance-at-min-mm = {:.6}",
        m.sensor_distance_at_min_mm
    );
    println!(
        "  sensor-distance-at-max-mm = {:.6}",
        m.sensor_distance_at_max_mm
    );
    println!(
        "  in focus: {:.3} m at control {} … {:.3} m at control {}",
        lens.in_focus_distance_m(f64::from(m.control_min)),
        m.control_min,
        lens.in_focus_distance_m(f64::from(m.control_max)),
        m.control_max
    );
    if let Some(truth) = &collected.stack_lens {
        let (median, max) = error_over_range(lens, truth, collected.swept);
        println!(
            "  against the stacks' own lens model (v@min {:.6} mm, v@max {:.6} mm): in-focus distance error over controls {}–{}: median {:.2} %, max {:.2} %",
            truth.focus.sensor_distance_at_min_mm,
            truth.focus.sensor_distance_at_max_mm,
            collected.swept.0,
            collected.swept.1,
            100.0 * median,
            100.0 * max
        );
    }
}

/// `focus-dff calibrate`.
pub fn calibrate(cfg: &Config, opts: &CalibrateOptions) -> Result<(), Failure> {
    if opts.stacks == 0 || opts.stride == 0 {
        return Err(Failure::new(
            Exit::Config,
            anyhow!("--stacks and --stride must be at least 1"),
        ));
    }
    crate::check_timeout(opts.timeout)?;
    if !(opts.inlier_threshold.is_finite() && opts.inlier_threshold > 0.0) {
        return Err(Failure::new(
            Exit::Config,
            anyhow!(
                "--inlier-threshold {} is not a positive number of focus-control units (3 is a good start)",
                opts.inlier_threshold
            ),
        ));
    }
    if !(opts.min_confidence.is_finite() && (0.0..1.0).contains(&opts.min_confidence)) {
        return Err(Failure::new(
            Exit::Config,
            anyhow!(
                "--min-confidence {} is not a confidence in [0, 1) ({} is the default)",
                opts.min_confidence,
                MIN_CONFIDENCE
            ),
        ));
    }
    if let Some(f) = opts.focal_length_mm {
        if !(f.is_finite() && f > 0.0 && f < 1000.0) {
            return Err(Failure::new(
                Exit::Config,
                anyhow!("--focal-length-mm {f} is not a focal length in mm (e.g. 3.67 for a Logitech C920)"),
            ));
        }
    }
    tracing::info!(stacks = opts.stacks, prefix = %cfg.publish.prefix, "collecting stacks with depth-sensor depth");
    let collected = collect(cfg, opts)?;
    let focal = focal_length(opts, collected.stack_lens.as_ref()).or_exit(Exit::Config)?;
    // The model spans the lens's control range where known, else the swept one.
    let (c0, c1) = collected.stack_lens.map_or(collected.swept, |l| {
        (l.focus.control_min, l.focus.control_max)
    });
    let fit_cfg = FocusFitConfig {
        inlier_threshold_control: opts.inlier_threshold,
        ..FocusFitConfig::default()
    };
    let fit = fit_focus_model(&collected.samples, focal, c0, c1, &fit_cfg)
        .context("lens focus fit")
        .or_exit(Exit::Runtime)?;
    let template = collected.stack_lens.map(|l| l.lens);
    let lens = LensModel {
        lens: ThinLens {
            focal_length_mm: focal,
            ..template.unwrap_or(ThinLens {
                focal_length_mm: focal,
                f_number: f64::NAN,
                pixel_pitch_um: f64::NAN,
            })
        },
        focus: fit.model,
    };
    print_fit(&fit, &lens, &collected);
    if let Some(path) = &opts.write {
        write_lens(path, &lens).map_err(edit_failure)?;
        println!(
            "wrote [camera.lens] into {}; restart focusd to stamp it into the stacks",
            path.display()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_lens_keeps_the_rest_of_the_file_and_replaces_an_earlier_lens() {
        let dir = std::env::temp_dir().join(format!("focus-dff-write-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("focusd.toml");
        std::fs::write(
            &path,
            "# my robot\n[sim]\nseed = 3 # keep me\n\n[dff]\nwindow-px = 11\n",
        )
        .unwrap();
        let lens = placeholder_lens(4.0, 0, 250);
        let cfg = write_lens(&path, &lens).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("# my robot") && text.contains("seed = 3 # keep me"),
            "{text}"
        );
        assert_eq!(cfg.dff.window_px, 11);
        let l = cfg.camera.lens.expect("lens written");
        assert!((l.sensor_distance_at_max_mm - 4.4).abs() < 1e-9);
        assert_eq!((l.control_min, l.control_max), (0, 250));
        // Writing again replaces, not duplicates.
        write_lens(&path, &lens).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.matches("[camera.lens]").count(), 1, "{text}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
