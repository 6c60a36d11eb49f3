//! YUYV → RGB24 at 640×480: the backend's converter (`yuv` (the successor of `yuvutils-rs`)) against `OpenCV`'s
//! `cv2.cvtColor(COLOR_YUV2RGB_YUYV)` on the same frame, in the same run.
//!
//! `cargo bench -p focusd-v4l2 --bench yuyv_to_rgb`
//!
//! The `OpenCV` side is `benches/opencv_yuyv.py`, run with the Python of `FOCUSD_BENCH_PYTHON`
//! (default `/work/venvs/bench/bin/python`, a venv with `opencv-python-headless` and `numpy`).
//! Prints a table of median times and the ratio, and the largest per-channel difference
//! between the two outputs.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::Instant;

use focusd_v4l2::convert::{to_rgb24, YuvColorimetry};
use focusd_v4l2::PixelFormat;

const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;
const ITERATIONS: usize = 300;

/// A deterministic frame of valid limited-range samples (luma 16..=235, chroma 16..=240)
/// from xorshift noise: independent chroma per pixel pair, so a misplaced chroma sample
/// or a precision shortcut shows in the output comparison.
fn test_frame() -> Vec<u8> {
    let mut state = 0x2545_f491_4f6c_dd1d_u64;
    (0..WIDTH * HEIGHT * 2)
        .map(|i| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let span = if i % 2 == 0 { 220 } else { 225 };
            u8::try_from(16 + state % span).unwrap_or(u8::MAX)
        })
        .collect()
}

fn median_ns(mut samples: Vec<u128>) -> u128 {
    samples.sort_unstable();
    samples[samples.len() / 2]
}

fn run_rust(src: &[u8], out: &mut [u8]) -> u128 {
    let convert = |out: &mut [u8]| {
        to_rgb24(
            PixelFormat::Yuyv,
            YuvColorimetry::default(),
            src,
            (WIDTH * 2) as usize,
            WIDTH,
            HEIGHT,
            out,
        )
        .expect("640x480 YUYV converts");
    };
    for _ in 0..10 {
        convert(out);
    }
    let samples = (0..ITERATIONS)
        .map(|_| {
            let t0 = Instant::now();
            convert(out);
            t0.elapsed().as_nanos()
        })
        .collect();
    median_ns(samples)
}

struct OpenCv {
    median_ns: u128,
    line: String,
    output: Vec<u8>,
}

fn run_opencv(
    python: &Path,
    script: &Path,
    input: &Path,
    threads: i32,
    dir: &Path,
) -> Result<OpenCv, String> {
    let output_path = dir.join(format!("opencv-{}.rgb", threads.max(0)));
    let out = Command::new(python)
        .arg(script)
        .arg(input)
        .args([
            WIDTH.to_string(),
            HEIGHT.to_string(),
            ITERATIONS.to_string(),
            threads.to_string(),
        ])
        .arg(&output_path)
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python.display()))?;
    if !out.status.success() {
        return Err(format!(
            "{} failed: {}",
            script.display(),
            String::from_utf8_lossy(&out.stderr)
        ));
    }
    let line = String::from_utf8_lossy(&out.stdout).trim().to_owned();
    let median_ns = line
        .split_whitespace()
        .find_map(|w| w.strip_prefix("median_ns="))
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| format!("unexpected output: {line}"))?;
    let output = std::fs::read(&output_path)
        .map_err(|e| format!("reading {}: {e}", output_path.display()))?;
    Ok(OpenCv {
        median_ns,
        line,
        output,
    })
}

#[expect(clippy::cast_precision_loss, reason = "nanosecond medians")]
fn ms(ns: u128) -> f64 {
    ns as f64 / 1e6
}

const ROUNDS: usize = 3;

fn main() -> ExitCode {
    let src = test_frame();
    let mut rust_out = vec![0u8; (WIDTH * HEIGHT * 3) as usize];

    let python = std::env::var_os("FOCUSD_BENCH_PYTHON").map_or_else(
        || PathBuf::from("/work/venvs/bench/bin/python"),
        PathBuf::from,
    );
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("benches/opencv_yuyv.py");
    let dir = std::env::temp_dir().join(format!("focusd-yuyv-bench-{}", std::process::id()));
    let input = dir.join("frame.yuyv");
    if let Err(e) = std::fs::create_dir_all(&dir).and_then(|()| std::fs::write(&input, &src)) {
        eprintln!("cannot write {}: {e}", input.display());
        return ExitCode::from(1);
    }

    // Rounds alternate the two sides so that load from other processes hits both alike;
    // each side keeps its best median.
    let mut rust_ns = u128::MAX;
    let mut single: Option<OpenCv> = None;
    let mut default: Option<OpenCv> = None;
    let mut code = ExitCode::SUCCESS;
    for round in 1..=ROUNDS {
        let r = run_rust(&src, &mut rust_out);
        rust_ns = rust_ns.min(r);
        let mut line = format!("round {round}: yuv {:.3} ms", ms(r));
        for (threads, best) in [(1i32, &mut single), (-1, &mut default)] {
            match run_opencv(&python, &script, &input, threads, &dir) {
                Ok(cv) => {
                    line.push_str("; ");
                    line.push_str(&cv.line);
                    if best.as_ref().is_none_or(|b| cv.median_ns < b.median_ns) {
                        *best = Some(cv);
                    }
                }
                Err(e) => {
                    eprintln!(
                        "OpenCV side unavailable ({e}); create the venv: python3 -m venv \
                         /work/venvs/bench && /work/venvs/bench/bin/pip install \
                         opencv-python-headless numpy"
                    );
                    code = ExitCode::from(2);
                }
            }
        }
        println!("{line}");
    }

    #[expect(clippy::cast_precision_loss, reason = "nanosecond medians")]
    let ratio = |a: u128, b: u128| a as f64 / b as f64;
    println!("\nYUYV -> RGB24 {WIDTH}x{HEIGHT}: best of {ROUNDS} medians of {ITERATIONS} runs");
    println!("| implementation | median ms | yuv / this |");
    println!("|---|---|---|");
    for (label, cv) in [
        ("OpenCV cvtColor, 1 thread", &single),
        ("OpenCV cvtColor, default threads", &default),
    ] {
        if let Some(cv) = cv {
            println!(
                "| {label} | {:.3} | {:.2} |",
                ms(cv.median_ns),
                ratio(rust_ns, cv.median_ns)
            );
        }
    }
    println!(
        "| yuv crate (focusd-v4l2), 1 thread | {:.3} | 1.00 |",
        ms(rust_ns)
    );
    if let Some(cv) = &single {
        let max_diff = rust_out
            .iter()
            .zip(&cv.output)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap_or(0);
        println!("largest per-channel difference to OpenCV's output: {max_diff}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    code
}
