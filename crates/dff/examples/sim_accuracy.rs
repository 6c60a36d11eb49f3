//! Accuracy of depth from focus on the simulator, against its exact ground truth.
//!
//! For the `dslr` and `c920` presets and a few scene seeds: renders a full sweep (every control
//! step, 0–250 step 5 = 51 slices) of the procedural planes scene with `SimCamera`, runs every
//! focus measure, and prints `AbsRel` over the valid (confident) pixels with their coverage; then
//! the coverage/`AbsRel` trade-off over the confidence threshold, and the lens focus calibration
//! fitted from (peak control, true depth) pairs against the simulator's own model.
//!
//! `cargo run --release -p focus-dff --example sim_accuracy [SEEDS]` (default 2 seeds).
#![forbid(unsafe_code)]

use focusd_core::config::LensPreset;
use focusd_core::depthmap::Score;
use focusd_core::device::Camera;
use focusd_core::optics::LensModel;
use focusd_dff::calib::{collect_samples, fit_focus_model, model_depth_error, FocusFitConfig};
use focusd_dff::{DepthFromFocus, DffParams, FocalStack, FocusMeasure};
use focusd_sim::{SimCamera, SimRig};

fn score(depth: &[f32], conf: &[f32], truth: &[f32], min_conf: f32) -> Score {
    focusd_core::depthmap::score(depth, Some(conf), min_conf, truth)
}

struct Capture {
    pixels: Vec<u8>,
    controls: Vec<i32>,
    truth: Vec<f32>,
    lens: LensModel,
    width: u32,
    height: u32,
}

fn capture(preset: LensPreset, seed: u64) -> Capture {
    let cfg = SimRig {
        seed,
        preset,
        realtime: false,
        ..SimRig::default()
    };
    let mut cam = SimCamera::new(&cfg).expect("simulator config");
    let info = cam.info();
    let controls = cam.every_control();
    let pixels = cam.expose_stack(&controls);
    Capture {
        truth: cam
            .ground_truth_depth_m()
            .expect("sim ground truth")
            .to_vec(),
        lens: cam.info().lens.expect("sim lens model"),
        pixels,
        controls,
        width: info.width,
        height: info.height,
    }
}

#[expect(
    clippy::too_many_lines,
    reason = "one report: every table of the accuracy study in order"
)]
fn main() {
    let seeds: u64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    println!(
        "focus-dff accuracy on focusd-sim (planes scene, 640x480, full 0-250 step-5 sweep; defaults: LAPM step 2, confidence >= 0.4)"
    );
    println!("| preset | seed | measure | window | AbsRel | coverage |");
    println!("|---|---:|---|---:|---:|---:|");
    let mut tradeoff = Vec::new();
    let mut calib = Vec::new();
    let mut variants = Vec::new();
    for preset in [LensPreset::Dslr, LensPreset::C920] {
        for seed in 0..seeds {
            let cap = capture(preset, seed);
            let view = FocalStack::packed(&cap.pixels, cap.width, cap.height, &cap.controls)
                .expect("stack");
            let n = cap.width as usize * cap.height as usize;
            let (mut depth, mut conf) = (vec![0.0; n], vec![0.0; n]);
            let run = |step: u32, window: u32| {
                let cfg = DffParams {
                    window_px: window,
                    step_px: step,
                    // Every pixel out; the thresholds below are applied when scoring.
                    min_confidence: 0.0,
                    ..DffParams::for_measure(FocusMeasure::ModifiedLaplacian)
                };
                let mut dff = DepthFromFocus::new(cap.width, cap.height, cfg).expect("dff config");
                let (mut d, mut c) = (vec![0.0; n], vec![0.0; n]);
                dff.compute(&view, &cap.lens, &mut d, &mut c).expect("dff");
                (d, c)
            };
            let mut fine = None;
            for (step, window) in [(1, 9), (2, 9), (3, 9), (2, 15), (3, 15), (4, 21)] {
                let (d, c) = run(step, window);
                let (s3, s4) = (
                    score(&d, &c, &cap.truth, 0.3),
                    score(&d, &c, &cap.truth, 0.4),
                );
                variants.push((
                    preset.name(),
                    seed,
                    format!("step {step} window {window}"),
                    s3.abs_rel,
                    s3.coverage,
                    s4.abs_rel,
                    s4.coverage,
                ));
                if (step, window) == (1, 9) {
                    fine = Some((d, c));
                } else if let Some((fd, fc)) = &fine {
                    let (mut d2, mut c2) = (fd.clone(), fc.clone());
                    for i in 0..n {
                        if c[i] > c2[i] {
                            d2[i] = d[i];
                            c2[i] = c[i];
                        }
                    }
                    let (s3, s4) = (
                        score(&d2, &c2, &cap.truth, 0.3),
                        score(&d2, &c2, &cap.truth, 0.4),
                    );
                    variants.push((
                        preset.name(),
                        seed,
                        format!("fuse step 1 w 9 + step {step} w {window}"),
                        s3.abs_rel,
                        s3.coverage,
                        s4.abs_rel,
                        s4.coverage,
                    ));
                }
            }
            for measure in FocusMeasure::ALL {
                for window in [9_u32, 15] {
                    let default_cfg = DffParams::for_measure(measure);
                    let cfg = DffParams {
                        window_px: window,
                        min_confidence: 0.0,
                        ..default_cfg.clone()
                    };
                    let mut dff =
                        DepthFromFocus::new(cap.width, cap.height, cfg).expect("dff config");
                    dff.compute(&view, &cap.lens, &mut depth, &mut conf)
                        .expect("dff");
                    // The default pipeline: the measure's own confidence threshold.
                    let s = score(&depth, &conf, &cap.truth, default_cfg.min_confidence);
                    println!(
                        "| {} | {seed} | {} | {window} | {:.4} | {:.1} % |",
                        preset.name(),
                        measure.pertuz_name(),
                        s.abs_rel,
                        100.0 * s.coverage
                    );
                    if measure == FocusMeasure::ModifiedLaplacian && window == 9 {
                        for t in [0.3_f32, 0.4, 0.5, 0.6, 0.7, 0.8] {
                            let s = score(&depth, &conf, &cap.truth, t);
                            tradeoff.push((preset.name(), seed, t, s.abs_rel, s.coverage));
                        }
                        let mut samples = Vec::new();
                        collect_samples(
                            dff.peak_control(),
                            &cap.truth,
                            cap.width as usize,
                            4,
                            &mut samples,
                        );
                        let f = cap.lens.focus;
                        let fit = fit_focus_model(
                            &samples,
                            cap.lens.lens.focal_length_mm,
                            f.control_min,
                            f.control_max,
                            &FocusFitConfig::default(),
                        );
                        calib.push((preset.name(), seed, cap.lens, fit, samples.len()));
                    }
                }
            }
        }
    }
    println!();
    println!("Coarser scales and two-scale fusion (LAPM; fusion keeps, per pixel, the more confident of the two):");
    println!(
        "| preset | seed | variant | AbsRel @0.3 | coverage @0.3 | AbsRel @0.4 | coverage @0.4 |"
    );
    println!("|---|---:|---|---:|---:|---:|---:|");
    for (p, seed, name, a3, c3, a4, c4) in variants {
        println!(
            "| {p} | {seed} | {name} | {a3:.4} | {:.1} % | {a4:.4} | {:.1} % |",
            100.0 * c3,
            100.0 * c4
        );
    }
    println!();
    println!("Confidence threshold trade-off (LAPM, window 9):");
    println!("| preset | seed | min confidence | AbsRel | coverage |");
    println!("|---|---:|---:|---:|---:|");
    for (p, seed, t, a, c) in tradeoff {
        println!("| {p} | {seed} | {t:.1} | {a:.4} | {:.1} % |", 100.0 * c);
    }
    println!();
    println!("Lens focus calibration from (LAPM peak control, true depth), every 4th pixel:");
    println!(
        "| preset | seed | samples | inliers | rms ctrl | v@min true / fit mm | v@max true / fit mm | median depth err |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for (p, seed, lens, fit, n) in calib {
        match fit {
            Ok(fit) => {
                let fitted = LensModel {
                    focus: fit.model,
                    ..lens
                };
                println!(
                    "| {p} | {seed} | {n} | {} | {:.2} | {:.4} / {:.4} | {:.4} / {:.4} | {:.2} % |",
                    fit.inliers,
                    fit.rms_residual_control,
                    lens.focus.sensor_distance_at_min_mm,
                    fit.model.sensor_distance_at_min_mm,
                    lens.focus.sensor_distance_at_max_mm,
                    fit.model.sensor_distance_at_max_mm,
                    100.0 * model_depth_error(&fitted, &lens, 50)
                );
            }
            Err(e) => println!("| {p} | {seed} | {n} | fit failed: {e} | | | | |"),
        }
    }
}
