//! Diagnostic pictures of one simulated capture: ground truth, depth-from-focus depth,
//! confidence and relative error as greyscale PNGs, plus errors binned by true depth.
//!
//! `cargo run --release -p focus-dff --example sim_diagnose -- dslr|c920 SEED OUT_DIR [MEASURE] [WINDOW]`
#![forbid(unsafe_code)]
#![expect(
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss,
    clippy::cast_precision_loss,
    clippy::many_single_char_names,
    clippy::too_many_lines,
    reason = "a diagnostic tool converting pixel values and counts"
)]

use focusd_core::config::LensPreset;
use focusd_core::device::Camera;
use focusd_dff::{DepthFromFocus, DffParams, FocalStack, FocusMeasure};
use focusd_sim::{SimCamera, SimRig};

fn save(path: &std::path::Path, w: u32, h: u32, v: impl Fn(usize) -> f32) {
    let img = image::GrayImage::from_fn(w, h, |x, y| {
        let i = (y * w + x) as usize;
        #[expect(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            reason = "grey"
        )]
        let g = (v(i).clamp(0.0, 1.0) * 255.0) as u8;
        image::Luma([g])
    });
    img.save(path).expect("write png");
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let preset = if args.get(1).map(String::as_str) == Some("c920") {
        LensPreset::C920
    } else {
        LensPreset::Dslr
    };
    let seed: u64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(0);
    let out = std::path::PathBuf::from(args.get(3).cloned().unwrap_or("/tmp/dff".into()));
    let measure = args
        .get(4)
        .and_then(|m| m.parse::<FocusMeasure>().ok())
        .unwrap_or_default();
    let window: u32 = args.get(5).and_then(|s| s.parse().ok()).unwrap_or(9);
    let step: u32 = args.get(6).and_then(|s| s.parse().ok()).unwrap_or(1);
    let interpolation = match args.get(7).map(String::as_str) {
        Some("none") => focusd_dff::PeakInterpolation::None,
        Some("parabolic") => focusd_dff::PeakInterpolation::Parabolic,
        Some("reciprocal") => focusd_dff::PeakInterpolation::Reciprocal,
        _ => focusd_dff::PeakInterpolation::Gaussian,
    };
    std::fs::create_dir_all(&out).expect("out dir");
    let cfg = SimRig {
        seed,
        preset,
        realtime: false,
        ..SimRig::default()
    };
    let mut cam = SimCamera::new(&cfg).expect("sim");
    let info = cam.info();
    let controls = cam.every_control();
    let (w, h) = (info.width, info.height);
    let frame = (w * h * 3) as usize;
    let px = cam.expose_stack(&controls);
    let truth = cam.ground_truth_depth_m().expect("gt").to_vec();
    let lens = cam.info().lens.expect("lens");
    let view = FocalStack::packed(&px, w, h, &controls).expect("view");
    let cfg = DffParams {
        window_px: window,
        step_px: step,
        interpolation,
        min_confidence: 0.0,
        ..DffParams::for_measure(measure)
    };
    let mut dff = DepthFromFocus::new(w, h, cfg).expect("dff");
    let n = (w * h) as usize;
    let (mut d, mut c) = (vec![0.0; n], vec![0.0; n]);
    let stats = dff.compute(&view, &lens, &mut d, &mut c).expect("compute");
    println!("{stats:?}");
    let inv = |x: f32| if x > 0.0 { 0.35 / x } else { 0.0 };
    save(&out.join("truth.png"), w, h, |i| inv(truth[i]));
    save(&out.join("depth.png"), w, h, |i| inv(d[i]));
    save(&out.join("confidence.png"), w, h, |i| c[i]);
    save(&out.join("error.png"), w, h, |i| {
        if d[i] > 0.0 {
            ((d[i] - truth[i]).abs() / truth[i]) * 5.0
        } else {
            0.0
        }
    });
    save(&out.join("slice_mid.png"), w, h, |i| {
        f32::from(px[frame * 25 + 3 * i]) / 255.0
    });
    let aif = cam.all_in_focus();
    save(&out.join("aif.png"), w, h, |i| aif.rgb[i][1]);
    // Texture in the all-in-focus image: LAPM window mean of the noise-free AIF.
    let aif_rgb: Vec<u8> = aif
        .rgb
        .iter()
        .flat_map(|p| p.map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8))
        .collect();
    let tex = focusd_dff::measure::measure_image(
        &aif_rgb,
        w as usize,
        h as usize,
        measure,
        window as usize,
        step as usize,
    );
    save(&out.join("aif_texture.png"), w, h, |i| tex[i] / 20.0);
    for thr in [1.0_f32, 2.0, 4.0, 8.0] {
        let textured: Vec<usize> = (0..n).filter(|&i| tex[i] > thr).collect();
        let valid: Vec<usize> = textured
            .iter()
            .copied()
            .filter(|&i| d[i] > 0.0 && c[i] >= 0.3)
            .collect();
        let err: f64 = valid
            .iter()
            .map(|&i| f64::from((d[i] - truth[i]).abs() / truth[i]))
            .sum();
        println!(
            "AIF texture > {thr}: {:.1} % of pixels; coverage there {:.1} %, AbsRel {:.4}",
            100.0 * textured.len() as f64 / n as f64,
            100.0 * valid.len() as f64 / textured.len().max(1) as f64,
            err / valid.len().max(1) as f64
        );
    }
    let mut rel: Vec<f32> = (0..n)
        .filter(|&i| d[i] > 0.0 && c[i] >= 0.3)
        .map(|i| (d[i] - truth[i]) / truth[i])
        .collect();
    rel.sort_by(f32::total_cmp);
    let q = |f: f64| rel[((rel.len() - 1) as f64 * f) as usize];
    println!(
        "signed rel error quantiles 5/25/50/75/95 %: {:.3} {:.3} {:.3} {:.3} {:.3}; |err| > 0.25: {:.1} %",
        q(0.05), q(0.25), q(0.5), q(0.75), q(0.95),
        100.0 * rel.iter().filter(|e| e.abs() > 0.25).count() as f64 / rel.len() as f64
    );
    println!("| true depth | pixels | valid | AbsRel (conf>=0.3) | valid | median conf |");
    for (lo, hi) in [
        (0.0, 0.6),
        (0.6, 1.0),
        (1.0, 1.5),
        (1.5, 2.5),
        (2.5, 3.7),
        (3.7, 4.5),
        (4.5, 9.0),
    ] {
        let idx: Vec<usize> = (0..n)
            .filter(|&i| truth[i] >= lo && truth[i] < hi)
            .collect();
        let v: Vec<usize> = idx
            .iter()
            .copied()
            .filter(|&i| d[i] > 0.0 && c[i] >= 0.3)
            .collect();
        let err: f64 = v
            .iter()
            .map(|&i| f64::from((d[i] - truth[i]).abs() / truth[i]))
            .sum();
        let mut cs: Vec<f32> = idx.iter().map(|&i| c[i]).collect();
        cs.sort_by(f32::total_cmp);
        println!(
            "| {lo}-{hi} m | {} | {} | {:.4} | {:.1} % | {:.2} |",
            idx.len(),
            v.len(),
            err / v.len().max(1) as f64,
            100.0 * v.len() as f64 / idx.len().max(1) as f64,
            cs.get(cs.len() / 2).copied().unwrap_or(0.0)
        );
    }
    // A few focus curves.
    let _ = (&lens, &controls);
}
