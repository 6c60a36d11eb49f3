//! What focus-infer costs, against Python onnxruntime measured in the same run.
//!
//! 1. **Preprocessing**: a 16-slice 640×480 stack into the committed default model's input
//!    (crop, area resize, planar float), median of 30, on 1 and on 2 threads.
//! 2. **Inference**: the same input through the model in this crate (`ort`, the library of
//!    `$ORT_DYLIB_PATH`) and in Python onnxruntime (`$FOCUSD_TRAINING_PYTHON`, the training
//!    venv), same intra-op threads (`$FOCUSD_BENCH_THREADS`, default 1, `[infer]
//!    intra-threads`' default), 10 warm-up and 60 timed runs each, interleaved in blocks so both
//!    see the same machine; the outputs compared.
//! 3. **End to end**: the release `focusd` (simulator, 640×480, 16 slices) and `focus-infer`
//!    as separate processes; per depth map the stages from its header — stack sent → received →
//!    preprocessed → inferred → published — and what each map took beyond its inference,
//!    median and p99 over 40 maps; with sweep-mode stacks (every slice new, each sent ahead
//!    on `{prefix}/slice` as it is captured) and with rolling stacks (one new slice a stack,
//!    the others already in focus-infer's input tensor). Each twice: the simulated daemon at
//!    nice 10, then at focus-infer's priority. Its rendering of every frame (a camera's work,
//!    done in the camera) shares this machine's cores with the consumer: at equal priority a
//!    woken focus-infer can wait for the scheduler to hand it a core the simulator holds.
//!
//! Run: `cargo build --release --bins && ORT_DYLIB_PATH=… FOCUSD_TRAINING_PYTHON=… cargo
//! bench -p focus-infer --bench inference`.
#![forbid(unsafe_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context, Result};
use focus_infer::preprocess::Preprocess;
use focus_infer::runtime::{Model, Runtime};
use focusd_test_support::quantile;

const TIMED: usize = 60;
const WARMUP: usize = 10;
const BLOCK: usize = 10;
const SLICES: usize = 16;
const MAPS: usize = 40;

const PYTHON_TIMING: &str = r#"
import json, sys, time, numpy as np, onnxruntime as ort
model, stack, dist, n, threads, warmup, block = sys.argv[1:8]
o = ort.SessionOptions()
o.intra_op_num_threads = int(threads)
o.inter_op_num_threads = 1
sess = ort.InferenceSession(model, o, providers=["CPUExecutionProvider"])
x = np.fromfile(stack, np.float32).reshape(1, int(n), 3, 224, 224)
d = np.fromfile(dist, np.float32).reshape(1, int(n))
feeds = {"stack": x, "focus_distances_m": d}
for _ in range(int(warmup)):
    out = sess.run(None, feeds)
np.asarray(out[0], np.float32).tofile(stack + ".py-depth")
print("ready", flush=True)
for line in sys.stdin:
    times = []
    for _ in range(int(block)):
        t = time.perf_counter()
        sess.run(None, feeds)
        times.append((time.perf_counter() - t) * 1e3)
    print(json.dumps(times), flush=True)
"#;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A textured stack: every slice a different blur-free pattern (the cost does not depend on
/// the content).
fn stack() -> Vec<u8> {
    let (w, h) = (640usize, 480usize);
    let mut s = vec![0u8; SLICES * w * h * 3];
    for (i, v) in s.iter_mut().enumerate() {
        *v = u8::try_from((i * 2_654_435_761) >> 24 & 0xff).unwrap_or(0);
    }
    s
}

/// The median time of 30 preprocessings of one stack with 1 and with 2 threads.
fn preprocessing(model: &Model) -> (Vec<f32>, [f64; 2]) {
    let pre = Preprocess::for_model(640, 480, &model.facts);
    let s = stack();
    let mut tensor = Vec::new();
    let mut medians = [0.0; 2];
    for (threads, median) in [1, 2].into_iter().zip(&mut medians) {
        let mut times = Vec::new();
        for _ in 0..30 {
            let t = Instant::now();
            pre.fill(&s, 0..SLICES, threads, &mut tensor);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        *median = quantile(&mut times, 0.5);
    }
    (tensor, medians)
}

fn inference(model: &mut Model, python: &Path, threads: usize, tensor: &[f32]) -> Result<()> {
    let dist: Vec<f32> = model
        .facts
        .trained_focus_distances_m
        .iter()
        .map(|d| {
            d.map_or(f32::INFINITY, |v| {
                #[expect(clippy::cast_possible_truncation, reason = "metres")]
                let f = v as f32;
                f
            })
        })
        .collect();
    ensure!(
        dist.len() == SLICES,
        "the default model was trained on {SLICES} slices"
    );
    let dir = std::env::temp_dir().join(format!("focus-infer-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    let (stack_file, dist_file) = (dir.join("stack.f32"), dir.join("dist.f32"));
    std::fs::write(&stack_file, bytes(tensor))?;
    std::fs::write(&dist_file, bytes(&dist))?;
    let model_path = repo().join("training/models/focus-volume.onnx");
    let mut py = Command::new(python)
        .arg("-c")
        .arg(PYTHON_TIMING)
        .args([&model_path, &stack_file, &dist_file].map(|p| p.as_os_str().to_owned()))
        .args([SLICES, threads, WARMUP, BLOCK].map(|v| v.to_string()))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .context("cannot start the Python timing")?;
    let mut py_in = py.stdin.take().context("stdin")?;
    let mut py_out = std::io::BufReader::new(py.stdout.take().context("stdout")?);
    let mut line = String::new();
    std::io::BufRead::read_line(&mut py_out, &mut line)?;
    ensure!(
        line.trim() == "ready",
        "Python onnxruntime did not start: {line}"
    );
    for _ in 0..WARMUP {
        model.run(tensor, &dist)?;
    }
    let ours = model.run(tensor, &dist)?;
    let theirs: Vec<f32> = std::fs::read(stack_file.with_extension("f32.py-depth"))?
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    let worst = ours
        .depth_m
        .iter()
        .zip(&theirs)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    let (mut rust, mut python_ms) = (Vec::new(), Vec::new());
    for _ in 0..TIMED / BLOCK {
        for _ in 0..BLOCK {
            let t = Instant::now();
            model.run(tensor, &dist)?;
            rust.push(t.elapsed().as_secs_f64() * 1e3);
        }
        std::io::Write::write_all(&mut py_in, b"go\n")?;
        line.clear();
        std::io::BufRead::read_line(&mut py_out, &mut line)?;
        let block: Vec<f64> =
            serde_json::from_str(line.trim()).with_context(|| format!("Python said {line:?}"))?;
        python_ms.extend(block);
    }
    drop(py_in);
    let _ = py.wait();
    let _ = std::fs::remove_dir_all(&dir);
    let (r50, p50) = (quantile(&mut rust, 0.5), quantile(&mut python_ms, 0.5));
    let (r90, p90) = (quantile(&mut rust, 0.9), quantile(&mut python_ms, 0.9));
    println!("| inference, {threads} thread(s), {TIMED} runs | median ms | p90 ms |");
    println!("| --- | --- | --- |");
    println!("| focus-infer (ort) | {r50:.2} | {r90:.2} |");
    println!("| Python onnxruntime | {p50:.2} | {p90:.2} |");
    println!(
        "| ratio | {:.3}× | {:.3}× |   goal ≤ 1.05× median; outputs differ by at most {worst:.2e}",
        r50 / p50,
        r90 / p90
    );
    Ok(())
}

#[expect(
    clippy::too_many_lines,
    reason = "start, measure, stop, print: one linear script"
)]
/// One end-to-end run on `mode` stacks; `daemon_nice`: the simulated daemon's niceness (its
/// rendering stands in for a camera's hardware, and on two cores it otherwise holds the core a
/// woken consumer needs).
fn end_to_end(threads: usize, mode: &str, daemon_nice: u8) -> Result<()> {
    use focusd_core::config::Config;
    use focusd_node::ipc::create_node;
    use focusd_node::DepthSubscriber;
    use focusd_shm_schema::{DepthView, ServiceNames};

    let release = repo().join("target/release");
    for b in ["focusd", "focus-infer"] {
        ensure!(
            release.join(b).exists(),
            "{} is missing: run `cargo build --release --bins` first",
            release.join(b).display()
        );
    }
    let root = std::env::temp_dir().join(format!("focus-infer-bench-ipc-{}", std::process::id()));
    std::fs::create_dir_all(&root)?;
    std::fs::set_permissions(&root, std::os::unix::fs::PermissionsExt::from_mode(0o700))?;
    let prefix = format!("bench-{}", std::process::id());
    let cfg_file = root.join("bench.toml");
    std::fs::write(
        &cfg_file,
        format!(
            "[infer]\nmodel = {:?}\nintra-threads = {threads}\n[sweep]\nmode = \"{mode}\"\n",
            repo()
                .join("training/models/focus-volume.onnx")
                .display()
                .to_string()
        ),
    )?;
    let spawn = |bin: &str, nice: u8, args: &[&str]| {
        let mut c = Command::new("nice");
        c.args(["-n", &nice.to_string()]).arg(release.join(bin));
        c.args(args)
            .env("FOCUSD_IPC_ROOT", &root)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
    };
    let cfg_arg = cfg_file.display().to_string();
    let mut daemon = spawn(
        "focusd",
        daemon_nice,
        &[
            "run", "--config", &cfg_arg, "--prefix", &prefix, "--camera", "sim", "--seed", "8",
            "--slices", "16",
        ],
    )?;
    let mut infer = spawn(
        "focus-infer",
        0,
        &["--config", &cfg_arg, "--prefix", &prefix],
    )?;
    let mut cfg = Config::default();
    cfg.publish.ipc_root.clone_from(&root);
    cfg.publish.prefix.clone_from(&prefix);
    let names = ServiceNames::new(&prefix)?;
    let (node, _) = create_node("focus-infer-bench", &cfg)?;
    let deadline = Instant::now() + Duration::from_secs(30);
    let sub = loop {
        if let Ok(s) = DepthSubscriber::open(&node, &names, "onnx") {
            break s;
        }
        if Instant::now() > deadline {
            bail!("focus-infer did not create its depth service within 30 s");
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut stages: [Vec<f64>; 6] = Default::default();
    let deadline = Instant::now() + Duration::from_mins(3);
    let mut seen = 0;
    while seen < MAPS + 3 && Instant::now() < deadline {
        let Some(m) = sub.next(Duration::from_millis(500))? else {
            continue;
        };
        seen += 1;
        if seen <= 3 {
            continue; // first maps: connections and caches warming up
        }
        let h = *DepthView::new(m.user_header(), m.payload())?.header();
        let ms = |a: u64, b: u64| Duration::from_nanos(b.saturating_sub(a)).as_secs_f64() * 1e3;
        stages[0].push(ms(h.stack_sent_nanos, h.stack_received_nanos));
        stages[1].push(ms(h.stack_received_nanos, h.preprocessed_nanos));
        stages[2].push(ms(h.preprocessed_nanos, h.computed_nanos));
        stages[3].push(ms(h.computed_nanos, h.published_nanos));
        stages[4].push(ms(h.stack_sent_nanos, h.published_nanos));
        stages[5].push(
            ms(h.stack_sent_nanos, h.published_nanos) - ms(h.preprocessed_nanos, h.computed_nanos),
        );
    }
    drop(sub);
    drop(node);
    for child in [&mut infer, &mut daemon] {
        // SIGTERM: both stop cleanly and remove what they made under the root.
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
        let _ = child.wait();
    }
    let _ = std::fs::remove_dir_all(&root);
    ensure!(
        stages[4].len() >= 10,
        "only {} depth maps arrived",
        stages[4].len()
    );
    println!();
    println!(
        "| end to end, {mode} stacks, {} maps, 640×480 × 16 slices, {threads} thread(s), \
         simulator at nice {daemon_nice} | median ms | p99 ms |",
        stages[4].len()
    );
    println!("| --- | --- | --- |");
    let names = [
        "stack sent → received",
        "received → preprocessed",
        "preprocessed → inferred (inference)",
        "inferred → published",
        "stack sent → depth published",
        "beyond inference, per map (e2e − its inference)",
    ];
    let mut q = Vec::new();
    for (name, v) in names.iter().zip(stages.iter_mut()) {
        let (m, p) = (quantile(v, 0.5), quantile(v, 0.99));
        q.push((m, p));
        println!("| {name} | {m:.2} | {p:.2} |");
    }
    println!(
        "| e2e − inference (each quantile of one minus the other's) | {:.2} | {:.2} |   goal ≤ 2 ms",
        q[4].0 - q[2].0,
        q[4].1 - q[2].1
    );
    Ok(())
}

fn main() -> ExitCode {
    if std::env::args().any(|a| a == "--list") {
        return ExitCode::SUCCESS;
    }
    let (Some(_), Some(python)) = (
        std::env::var_os("ORT_DYLIB_PATH"),
        std::env::var_os("FOCUSD_TRAINING_PYTHON"),
    ) else {
        eprintln!(
            "skipped: set ORT_DYLIB_PATH (libonnxruntime.so of onnxruntime==1.31.1) and \
             FOCUSD_TRAINING_PYTHON (`bash .ci/setup training` prints it)"
        );
        return ExitCode::SUCCESS;
    };
    let threads = std::env::var("FOCUSD_BENCH_THREADS")
        .ok()
        .and_then(|t| t.parse().ok())
        .unwrap_or(1usize);
    let run = || -> Result<()> {
        let rt = Runtime::load(None)?;
        let mut model = rt.open(&repo().join("training/models/focus-volume.onnx"), threads)?;
        let (tensor, [one, two]) = preprocessing(&model);
        println!(
            "preprocessing, 16 slices 640×480 → 224×224 planar float: median {one:.2} ms on 1 \
             thread, {two:.2} ms on 2"
        );
        println!();
        inference(&mut model, Path::new(&python), threads, &tensor)?;
        drop(model);
        end_to_end(threads, "sweep", 10)?;
        end_to_end(threads, "rolling", 10)?;
        end_to_end(threads, "sweep", 0)?;
        end_to_end(threads, "rolling", 0)
    };
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("bench failed: {e:#}");
            ExitCode::FAILURE
        }
    }
}
