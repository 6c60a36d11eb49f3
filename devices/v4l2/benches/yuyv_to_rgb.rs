//! YUYV → RGB24 at 640×480: the backend's converter (the AVX-512 kernel of `yuyv_simd` where the CPU
//! has it) and the `yuv` crate (the successor of `yuvutils-rs`, the fallback) against `OpenCV`'s
//! `cv2.cvtColor(COLOR_YUV2RGB_YUYV)` on the same frame, in the same run. Every side writes into
//! a preallocated output; ours run on one thread, `OpenCV` on one and on its default threads.
//!
//! `cargo bench -p focusd-v4l2 --bench yuyv_to_rgb`
//!
//! The `OpenCV` side is `benches/opencv_yuyv.py`, run with the Python of `FOCUSD_BENCH_PYTHON`
//! (default `/work/venvs/bench/bin/python`, a venv with `opencv-python-headless` and `numpy`).
//! Prints a table of median times and the ratio, and the largest per-channel difference
//! between the outputs: on the noise frame, and over every (Y, U, V) triple (one 8192×4096
//! frame converted once by each side).

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode};
use std::time::Instant;

use focusd_core::format::CaptureFormat as PixelFormat;
use focusd_v4l2::convert::{to_rgb24, yuyv_to_rgb24_yuv_crate, YuvColorimetry};
use focusd_v4l2::yuyv_simd;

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

type Converter = fn(&[u8], u32, u32, &mut [u8]);

fn ours(src: &[u8], width_px: u32, height_px: u32, out: &mut [u8]) {
    to_rgb24(
        PixelFormat::Yuyv,
        YuvColorimetry::default(),
        src,
        (width_px * 2) as usize,
        width_px,
        height_px,
        out,
    )
    .expect("YUYV converts");
}

fn yuv_crate(src: &[u8], width_px: u32, height_px: u32, out: &mut [u8]) {
    yuyv_to_rgb24_yuv_crate(
        YuvColorimetry::default(),
        src,
        (width_px * 2) as usize,
        width_px,
        height_px,
        out,
    )
    .expect("YUYV converts");
}

fn run_rust(convert: Converter, src: &[u8], out: &mut [u8]) -> u128 {
    for _ in 0..10 {
        convert(src, WIDTH, HEIGHT, out);
    }
    let samples = (0..ITERATIONS)
        .map(|_| {
            let t0 = Instant::now();
            convert(src, WIDTH, HEIGHT, out);
            t0.elapsed().as_nanos()
        })
        .collect();
    median_ns(samples)
}

/// Every (Y, U, V): pair `v·65536 + u·256 + y` is `y, u, 255 − y, v`, 8192×4096 pixels.
const ALL_WIDTH: u32 = 8192;
const ALL_HEIGHT: u32 = 4096;

fn all_triples_frame() -> Vec<u8> {
    (0..=255u8)
        .flat_map(|v| {
            (0..=255u8).flat_map(move |u| (0..=255u8).flat_map(move |y| [y, u, 255 - y, v]))
        })
        .collect()
}

/// Largest per-channel difference to `OpenCV` over [`all_triples_frame`]: ours, the crate's.
fn compare_all_triples(python: &Path, script: &Path, dir: &Path) -> Result<(u8, u8), String> {
    let all = all_triples_frame();
    let input = dir.join("all.yuyv");
    std::fs::write(&input, &all).map_err(|e| format!("writing {}: {e}", input.display()))?;
    let geometry = Geometry {
        width_px: ALL_WIDTH,
        height_px: ALL_HEIGHT,
        iterations: 1,
    };
    let cv = run_opencv(python, script, &input, &geometry, 1, dir)?;
    let mut out = vec![0u8; all.len() / 2 * 3];
    ours(&all, ALL_WIDTH, ALL_HEIGHT, &mut out);
    let ours_diff = max_diff(&out, &cv.output);
    yuv_crate(&all, ALL_WIDTH, ALL_HEIGHT, &mut out);
    Ok((ours_diff, max_diff(&out, &cv.output)))
}

fn max_diff(a: &[u8], b: &[u8]) -> u8 {
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap_or(0)
}

struct OpenCv {
    median_ns: u128,
    line: String,
    output: Vec<u8>,
}

struct Geometry {
    width_px: u32,
    height_px: u32,
    iterations: usize,
}

const BENCH: Geometry = Geometry {
    width_px: WIDTH,
    height_px: HEIGHT,
    iterations: ITERATIONS,
};

fn run_opencv(
    python: &Path,
    script: &Path,
    input: &Path,
    geometry: &Geometry,
    threads: i32,
    dir: &Path,
) -> Result<OpenCv, String> {
    let output_path = dir.join(format!("opencv-{}.rgb", threads.max(0)));
    let out = Command::new(python)
        .arg(script)
        .arg(input)
        .args([
            geometry.width_px.to_string(),
            geometry.height_px.to_string(),
            geometry.iterations.to_string(),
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

/// The table of best medians; `opencv` is the 1-thread and the default-threads side.
fn print_table(ours_ns: u128, crate_ns: u128, opencv: [&Option<OpenCv>; 2], kernel: &str) {
    #[expect(clippy::cast_precision_loss, reason = "nanosecond medians")]
    let ratio = |a: u128, b: u128| a as f64 / b as f64;
    println!("\nYUYV -> RGB24 {WIDTH}x{HEIGHT}: best of {ROUNDS} medians of {ITERATIONS} runs");
    println!("| implementation | median ms | ours / this |");
    println!("|---|---|---|");
    for (label, cv) in [
        "OpenCV cvtColor, 1 thread",
        "OpenCV cvtColor, default threads",
    ]
    .into_iter()
    .zip(opencv)
    {
        if let Some(cv) = cv {
            let threads = cv
                .line
                .split_whitespace()
                .find_map(|w| w.strip_prefix("threads="))
                .unwrap_or("?");
            println!(
                "| {label} ({threads}) | {:.3} | {:.2} |",
                ms(cv.median_ns),
                ratio(ours_ns, cv.median_ns)
            );
        }
    }
    println!(
        "| yuv crate 0.8 (fallback), 1 thread | {:.3} | {:.2} |",
        ms(crate_ns),
        ratio(ours_ns, crate_ns)
    );
    println!(
        "| focusd-v4l2 to_rgb24 ({kernel}), 1 thread | {:.3} | 1.00 |",
        ms(ours_ns)
    );
}

fn main() -> ExitCode {
    let src = test_frame();
    let mut ours_out = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    let mut crate_out = ours_out.clone();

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
    let kernel = if yuyv_simd::avx512_available() {
        "AVX-512 kernel"
    } else {
        "no AVX-512: yuv crate"
    };

    // Rounds alternate the sides so that load from other processes hits all alike; each side
    // keeps its best median.
    let mut ours_ns = u128::MAX;
    let mut crate_ns = u128::MAX;
    let mut single: Option<OpenCv> = None;
    let mut default: Option<OpenCv> = None;
    let mut code = ExitCode::SUCCESS;
    let unavailable = |e: &str| {
        eprintln!(
            "OpenCV side unavailable ({e}); create the venv: python3 -m venv \
             /work/venvs/bench && /work/venvs/bench/bin/pip install \
             opencv-python-headless numpy"
        );
    };
    for round in 1..=ROUNDS {
        let r = run_rust(ours, &src, &mut ours_out);
        ours_ns = ours_ns.min(r);
        let c = run_rust(yuv_crate, &src, &mut crate_out);
        crate_ns = crate_ns.min(c);
        let mut line = format!(
            "round {round}: ours {:.3} ms; yuv crate {:.3} ms",
            ms(r),
            ms(c)
        );
        for (threads, best) in [(1i32, &mut single), (-1, &mut default)] {
            match run_opencv(&python, &script, &input, &BENCH, threads, &dir) {
                Ok(cv) => {
                    line.push_str("; ");
                    line.push_str(&cv.line);
                    if best.as_ref().is_none_or(|b| cv.median_ns < b.median_ns) {
                        *best = Some(cv);
                    }
                }
                Err(e) => {
                    unavailable(&e);
                    code = ExitCode::from(2);
                }
            }
        }
        println!("{line}");
    }

    print_table(ours_ns, crate_ns, [&single, &default], kernel);
    if let Some(cv) = &single {
        println!(
            "largest per-channel difference to OpenCV on the noise frame: ours {}, yuv crate {}",
            max_diff(&ours_out, &cv.output),
            max_diff(&crate_out, &cv.output)
        );
    }

    match compare_all_triples(&python, &script, &dir) {
        Ok((ours_diff, crate_diff)) => println!(
            "largest per-channel difference to OpenCV over every (Y, U, V): ours {ours_diff}, \
             yuv crate {crate_diff}"
        ),
        Err(e) => {
            unavailable(&e);
            code = ExitCode::from(2);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    code
}
