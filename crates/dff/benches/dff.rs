//! Speed of depth from focus per focus measure on 640×480 stacks of 52 and 10 slices, against a
//! numpy/OpenCV implementation of the same pipeline run in the same process tree.
//!
//! Run: `FOCUSD_BENCH_PYTHON=<python with numpy + opencv-python-headless> cargo bench -p
//! focusd-dff --bench dff` (without the variable the reference column is skipped). The
//! reference script is `benches/dff_reference.py`. Each measure runs twice: with the fixed
//! noise floor and with the noise estimated from the stack (`DffParams::estimate_noise`); the
//! reference is the same for both.
#![forbid(unsafe_code)]

use std::path::PathBuf;
use std::process::Command;
use std::time::Instant;

use focusd_core::optics::LensModel;
use focusd_dff::synthetic::{render_stack, texture};
use focusd_dff::{DepthFromFocus, DffParams, FocalStack, FocusMeasure};

const WIDTH: usize = 640;
const HEIGHT: usize = 480;
const WIDTH_U32: u32 = 640;
const HEIGHT_U32: u32 = 480;

/// (median, min) of the samples.
fn median_min_ms(mut v: Vec<f64>) -> (f64, f64) {
    v.sort_by(f64::total_cmp);
    (v[v.len() / 2], v[0])
}

fn json_number(text: &str, key: &str) -> Option<f64> {
    let pat = format!("\"{key}\":");
    let start = text.find(&pat)? + pat.len();
    let rest = text[start..].trim_start();
    let end = rest
        .find(|c: char| !(c.is_ascii_digit() || "+-.eE".contains(c)))
        .unwrap_or(rest.len());
    rest[..end].parse().ok()
}

struct Reference {
    median_ms: f64,
    min_ms: f64,
    agreement: f64,
}

#[expect(clippy::too_many_arguments, reason = "bench plumbing")]
fn run_reference(
    python: &str,
    stack_path: &std::path::Path,
    controls: &[i32],
    cfg: &DffParams,
    lens: &LensModel,
    reps: usize,
    rust_control: &[f32],
    out_dir: &std::path::Path,
) -> Result<Reference, String> {
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/dff_reference.py");
    let out = out_dir.join("reference_control.f32");
    let list: Vec<String> = controls.iter().map(ToString::to_string).collect();
    let output = Command::new(python)
        .arg(&script)
        .arg(stack_path)
        .args([WIDTH.to_string(), HEIGHT.to_string(), list.join(",")])
        .arg(cfg.measure.pertuz_name())
        .args([
            cfg.window_px.to_string(),
            cfg.min_energy.to_string(),
            cfg.min_confidence.to_string(),
            lens.lens.focal_length_mm.to_string(),
            lens.focus.sensor_distance_at_min_mm.to_string(),
            lens.focus.sensor_distance_at_max_mm.to_string(),
            lens.focus.control_min.to_string(),
            lens.focus.control_max.to_string(),
            reps.to_string(),
        ])
        .arg(&out)
        .arg(cfg.step_px.to_string())
        .output()
        .map_err(|e| format!("could not run {python}: {e}"))?;
    if !output.status.success() {
        return Err(format!(
            "reference failed: {}",
            String::from_utf8_lossy(&output.stderr)
        ));
    }
    let text = String::from_utf8_lossy(&output.stdout);
    let median_ms = json_number(&text, "median_ms").ok_or("no median_ms in the output")?;
    let min_ms = json_number(&text, "min_ms").ok_or("no min_ms in the output")?;
    let bytes = std::fs::read(&out).map_err(|e| format!("reading {}: {e}", out.display()))?;
    let theirs: Vec<f32> = bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    // Agreement: same validity, and within half a control unit where both are valid.
    let agree = rust_control
        .iter()
        .zip(&theirs)
        .filter(|(a, b)| match (a.is_finite(), b.is_finite()) {
            (true, true) => (*a - *b).abs() <= 0.5,
            (false, false) => true,
            _ => false,
        })
        .count();
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let agreement = agree as f64 / rust_control.len() as f64;
    Ok(Reference {
        median_ms,
        min_ms,
        agreement,
    })
}

#[expect(clippy::too_many_lines, reason = "one table, one loop")]
fn main() {
    let lens = focusd_dff::synthetic::lens(250);
    let tex = texture(WIDTH, HEIGHT, 1);
    // Three vertical bands of depth.
    let truth: Vec<f32> = (0..WIDTH * HEIGHT)
        .map(|i| match (i % WIDTH) * 3 / WIDTH {
            0 => 0.45,
            1 => 0.9,
            _ => 1.8,
        })
        .collect();
    let python = std::env::var("FOCUSD_BENCH_PYTHON").ok();
    let tmp = std::env::temp_dir().join(format!("focus-dff-bench-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).expect("temp dir");
    let threads = DffParams::default().threads;
    println!(
        "focus-dff: {WIDTH}x{HEIGHT}, window 9, LAPM step 2, Gaussian interpolation, {threads} threads; \
         reference: {}",
        python
            .as_deref()
            .unwrap_or("skipped (set FOCUSD_BENCH_PYTHON)")
    );
    println!(
        "| slices | measure | rust ms (median / min) | numpy/OpenCV ms (median / min) | ratio (median / min) | agree | coverage | AbsRel |"
    );
    println!("|---:|---|---:|---:|---:|---:|---:|---:|");
    // Optional filters for profiling: FOCUSD_BENCH_SLICES=52, FOCUSD_BENCH_MEASURES=LAPM,TENG.
    let slice_filter = std::env::var("FOCUSD_BENCH_SLICES").ok();
    let measure_filter = std::env::var("FOCUSD_BENCH_MEASURES").ok();
    for slices in [52_i32, 10] {
        if slice_filter
            .as_deref()
            .is_some_and(|f| !f.split(',').any(|s| s == slices.to_string()))
        {
            continue;
        }
        let controls: Vec<i32> = (0..slices).map(|i| i * 250 / (slices - 1)).collect();
        let stack = render_stack(&tex, WIDTH, HEIGHT, &truth, &lens, &controls, 1.0, 2);
        let stack_path = tmp.join(format!("stack{slices}.u8"));
        if python.is_some() {
            std::fs::write(&stack_path, &stack).expect("write stack");
        }
        let view =
            FocalStack::packed(&stack, WIDTH_U32, HEIGHT_U32, &controls).expect("stack view");
        let reps = if slices > 20 { 15 } else { 40 };
        for measure in FocusMeasure::ALL {
            if measure_filter
                .as_deref()
                .is_some_and(|f| !f.split(',').any(|m| m == measure.pertuz_name()))
            {
                continue;
            }
            for estimate_noise in [false, true] {
                let cfg = DffParams {
                    estimate_noise,
                    ..DffParams::for_measure(measure)
                };
                let mut dff =
                    DepthFromFocus::new(WIDTH_U32, HEIGHT_U32, cfg.clone()).expect("config");
                let mut depth = vec![0.0; WIDTH * HEIGHT];
                let mut conf = vec![0.0; WIDTH * HEIGHT];
                let mut stats = dff
                    .compute(&view, &lens, &mut depth, &mut conf)
                    .expect("dff");
                let mut times = Vec::with_capacity(reps);
                for _ in 0..reps {
                    let t0 = Instant::now();
                    stats = dff
                        .compute(&view, &lens, &mut depth, &mut conf)
                        .expect("dff");
                    times.push(t0.elapsed().as_secs_f64() * 1e3);
                }
                let (rust_ms, rust_min) = median_min_ms(times);
                let (mut err, mut n) = (0.0, 0_u32);
                for (&d, &t) in depth.iter().zip(&truth) {
                    if d > 0.0 {
                        err += f64::from((d - t).abs() / t);
                        n += 1;
                    }
                }
                let abs_rel = err / f64::from(n.max(1));
                let reference = python.as_deref().map(|py| {
                    run_reference(
                        py,
                        &stack_path,
                        &controls,
                        &cfg,
                        &lens,
                        (reps / 3).max(3),
                        dff.peak_control(),
                        &tmp,
                    )
                });
                let (ref_ms, ratio, agree) = match &reference {
                    Some(Ok(r)) => (
                        format!("{:.1} / {:.1}", r.median_ms, r.min_ms),
                        format!("{:.2} / {:.2}", rust_ms / r.median_ms, rust_min / r.min_ms),
                        format!("{:.1} %", 100.0 * r.agreement),
                    ),
                    Some(Err(e)) => {
                        eprintln!("{e}");
                        ("error".into(), "-".into(), "-".into())
                    }
                    None => ("-".into(), "-".into(), "-".into()),
                };
                println!(
                "| {slices} | {}{} | {rust_ms:.1} / {rust_min:.1} | {ref_ms} | {ratio} | {agree} | {:.1} % | {abs_rel:.4} |",
                measure.pertuz_name(),
                if estimate_noise { " + noise estimate" } else { "" },
                100.0 * stats.coverage(),
            );
            }
        }
    }
    let _ = std::fs::remove_dir_all(&tmp);
}
