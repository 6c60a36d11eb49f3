//! Focus breathing on the simulator: depth-from-focus accuracy with the slices left as they are,
//! aligned with the exact breathing model, and aligned with the one `focusd_dff::breathing`
//! measures from the same stack (plus the exact model negated and doubled, to show the
//! direction and size of the correction matter).
//!
//! `cargo run --release -p focus-dff --example breathing_accuracy [SEEDS] [BREATHING]`
//! (default 2 seeds, `sim.focus-breathing` 0.05: 5 % magnification over the focus range).
#![forbid(unsafe_code)]

use focusd_core::config::LensPreset;
use focusd_core::device::Camera;
use focusd_dff::breathing::{fit_breathing, stack_estimates};
use focusd_dff::{DepthFromFocus, DffParams, FocalStack, SliceAlignment};
use focusd_sim::{SimCamera, SimRig};

fn score(depth: &[f32], truth: &[f32]) -> (f64, f64) {
    let s = focusd_core::depthmap::score(depth, None, 0.0, truth);
    (s.abs_rel, s.coverage)
}

fn main() {
    let mut args = std::env::args().skip(1);
    let seeds: u64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(2);
    let breathing: f64 = args.next().and_then(|s| s.parse().ok()).unwrap_or(0.05);
    println!(
        "focus-dff with focus breathing (dslr, 640x480, 0-250 step 5 = 51 slices, sim.focus-breathing {breathing})"
    );
    println!("| seed | alignment | k per control | AbsRel | coverage |");
    println!("|---:|---|---:|---:|---:|");
    for seed in 0..seeds {
        let cfg = SimRig {
            seed,
            preset: LensPreset::Dslr,
            realtime: false,
            focus_breathing: breathing,
            ..SimRig::default()
        };
        let mut cam = SimCamera::new(&cfg).expect("simulator config");
        let info = cam.info();
        let controls = cam.every_control();
        let (w, h) = (info.width, info.height);
        let pixels = cam.expose_stack(&controls);
        // The reference frame is the image at control min, where the intrinsics hold.
        cam.set_sweep_control(info.sweep_control.min)
            .expect("control min");
        let truth = cam.ground_truth_depth_m().expect("ground truth").to_vec();
        let lens = cam.info().lens.expect("lens");
        let k_cam = cam.intrinsics();
        #[expect(clippy::cast_possible_truncation, reason = "pixel coordinates")]
        let centre = [k_cam.cx as f32, k_cam.cy as f32];
        let view = FocalStack::packed(&pixels, w, h, &controls).expect("stack");
        let exact = breathing / f64::from(lens.focus.control_max - lens.focus.control_min);
        let t0 = std::time::Instant::now();
        let estimates = stack_estimates(&view, centre, lens.focus.control_min);
        let fit = fit_breathing(&estimates).expect("textured scene");
        let calib_ms = t0.elapsed().as_secs_f64() * 1e3;
        let n = w as usize * h as usize;
        for (name, k) in [
            ("none", None),
            ("exact model", Some(exact)),
            ("measured from this stack", Some(fit.per_control)),
            ("minus exact", Some(-exact)),
            ("twice exact", Some(2.0 * exact)),
        ] {
            let mut dff = DepthFromFocus::new(w, h, DffParams::default()).expect("dff config");
            dff.set_alignment(k.map(|k| {
                SliceAlignment::for_breathing(centre, k, lens.focus.control_min, &controls)
            }));
            let (mut depth, mut conf) = (vec![0.0; n], vec![0.0; n]);
            dff.compute(&view, &lens, &mut depth, &mut conf)
                .expect("dff");
            let (abs_rel, coverage) = score(&depth, &truth);
            println!(
                "| {seed} | {name} | {} | {abs_rel:.4} | {:.1} % |",
                k.map_or("-".into(), |k| format!("{k:.3e}")),
                100.0 * coverage
            );
        }
        println!(
            "| {seed} | (calibration: {} tile estimates, error {:.1} % of the exact k, {calib_ms:.0} ms) | | | |",
            fit.estimates,
            100.0 * (fit.per_control - exact).abs() / exact.abs().max(1e-12)
        );
    }
}
