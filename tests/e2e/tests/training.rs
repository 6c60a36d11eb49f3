//! The training smoke test: a tiny dataset made by the real pipeline (`focusctl collect`:
//! daemon on the simulator → `focus-register` → `focus-dataset`), a few training steps of
//! each model with the training package (the loss goes down), ONNX export with its parity
//! check against torch, and `evaluate` on the test captures beside the classical depth from
//! focus (this build's `focus-dff offline` on the same stacks), with its pictures.
//!
//! Needs the training venv (`bash .ci/setup training`): `FOCUSD_TRAINING_PYTHON` names its
//! interpreter; without it the test is skipped, unless `FOCUSD_REQUIRE_TRAINING=1` (CI).
#![expect(
    clippy::unwrap_used,
    reason = "test helpers fail the test on any error"
)]

use std::path::{Path, PathBuf};
use std::process::Command;

use focusd_test_support::{bin, repo_root, training_script, TestEnv};

fn training_python() -> Option<PathBuf> {
    let p = std::env::var_os("FOCUSD_TRAINING_PYTHON").map(PathBuf::from);
    if p.is_none() {
        assert!(
            std::env::var("FOCUSD_REQUIRE_TRAINING").as_deref() != Ok("1"),
            "FOCUSD_REQUIRE_TRAINING=1 but FOCUSD_TRAINING_PYTHON is not set; \
             `bash .ci/setup training` prints the interpreter"
        );
        eprintln!("skipped: FOCUSD_TRAINING_PYTHON is not set (`bash .ci/setup training`)");
    }
    p
}

fn run(python: &Path, args: &[&str]) -> String {
    let out = Command::new(python)
        .args(["-m", "focusd_training"])
        .args(args)
        .env("PYTHONPATH", repo_root().join("training"))
        .output()
        .unwrap();
    let text = format!(
        "{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "{args:?}: {text}");
    text
}

/// `focusctl collect` of `captures` × `samples` 5-slice stacks at 160×120 into `data`, with
/// `config` as the configuration.
fn collect(env: &TestEnv, config: &str, data: &Path, captures: &str, samples: &str) {
    let cfg = data.with_extension("toml");
    std::fs::write(&cfg, config).unwrap();
    let out = Command::new(bin("focusctl"))
        .args(["--config", &cfg.display().to_string(), "collect"])
        .args(["--dir", &data.display().to_string(), "--captures", captures])
        .args(["--samples", samples, "--slices", "5", "--size", "160x120"])
        .env("FOCUSD_IPC_ROOT", &env.ipc_root)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The committed default model (`training/models/focus-volume.onnx`, trained on 16-slice
/// stacks) runs in focus-infer on a pipeline dataset of another sweep (5 slices), equal to
/// Python onnxruntime within 1e-5.
#[test]
fn the_default_model_runs_in_focus_infer_like_onnxruntime() {
    let Some(python) = training_python() else {
        return;
    };
    let env = TestEnv::new("default-model");
    let data = env.dir.join("data");
    collect(
        &env,
        "[dataset]\ntest-fraction = 0.0\n[publish]\nstats-interval-ms = 200\n",
        &data,
        "1",
        "3",
    );
    let model = repo_root().join("training/models/focus-volume.onnx");
    infer_matches_onnxruntime(
        &python,
        &env,
        &model.display().to_string(),
        &data.display().to_string(),
        "default",
    );
}

#[test]
fn a_pipeline_dataset_trains_exports_with_parity_and_evaluates() {
    let Some(python) = training_python() else {
        return;
    };
    let env = TestEnv::new("training");
    let data = env.dir.join("data");
    collect(
        &env,
        "[register]\ninput-width = 64\ninput-height = 64\noutput-width = 8\noutput-height = 8\n\
         [dataset]\nshard-max-samples = 4\ntest-fraction = 0.34\nraw-stacks = true\n\
         [publish]\nstats-interval-ms = 200\n",
        &data,
        "3",
        "6",
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("manifest.json")).unwrap())
            .unwrap();
    assert!(
        !m["split"]["train"].as_array().unwrap().is_empty()
            && !m["split"]["test"].as_array().unwrap().is_empty(),
        "both sides of the split hold a capture: {}",
        m["split"]
    );
    let d = data.display().to_string();
    let mut runs = Vec::new();
    for model in ["paper", "paper-single", "focus-volume"] {
        let run_dir = env.dir.join(model).display().to_string();
        run(
            &python,
            &[
                "train", "--data", &d, "--model", model, "--out", &run_dir, "--epochs", "4",
                "--batch", "4", "--lr", "0.002", "--device", "cpu",
            ],
        );
        let h: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(Path::new(&run_dir).join("history.json")).unwrap(),
        )
        .unwrap();
        let epochs = h["history"].as_array().unwrap();
        assert_eq!(epochs.len(), 4, "{h}");
        let first = epochs[0]["train_loss"].as_f64().unwrap();
        let last = epochs[3]["train_loss"].as_f64().unwrap();
        assert!(last < first, "{model}: training loss {first} -> {last}");
        // Resuming a finished run goes on from its checkpoint (and has nothing left to do).
        let resumed = run(
            &python,
            &[
                "train", "--data", &d, "--model", model, "--out", &run_dir, "--epochs", "4",
                "--device", "cpu", "--resume",
            ],
        );
        assert!(resumed.contains("resuming"), "{resumed}");
        let onnx = env.dir.join(format!("{model}.onnx")).display().to_string();
        let exported = run(&python, &["export", &run_dir, "--out", &onnx, "--data", &d]);
        assert!(
            exported.contains("onnxruntime vs torch max |diff|"),
            "{exported}"
        );
        infer_matches_onnxruntime(&python, &env, &onnx, &d, model);
        runs.push(run_dir);
    }
    infer_refuses_what_it_cannot_run(&python, &env, &env.dir.join("focus-volume.onnx"));
    live_refuses_a_stream_the_model_does_not_fit(&python, &env, &env.dir.join("paper.onnx"));
    evaluate_beside_classical(&python, &env, &d, &runs);
}

/// `evaluate` on the test captures: the three models and the classical baseline (this
/// build's focus-dff on the same test stacks), the table, its JSON and its pictures.
fn evaluate_beside_classical(python: &Path, env: &TestEnv, d: &str, runs: &[String]) {
    // The classical baseline is this build's focus-dff on the same test stacks.
    let dff = bin("focus-dff").display().to_string();
    let mut args = vec!["evaluate", "--data", d, "--device", "cpu"];
    args.extend(["--classical", "on", "--focus-dff", &dff]);
    let table = env.dir.join("eval").display().to_string();
    args.extend(["--out", &table]);
    args.extend(runs.iter().map(String::as_str));
    let text = run(python, &args);
    for model in [
        "| paper |",
        "| paper-single |",
        "| focus-volume |",
        "| classical |",
        "| classical (full) |",
    ] {
        assert!(text.contains(model), "{text}");
    }
    let e: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(&table).join("evaluation.json")).unwrap(),
    )
    .unwrap();
    let rows = e["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 5, "{e}");
    for r in rows {
        let rel = r["abs_rel"].as_f64().unwrap();
        assert!(rel.is_finite() && rel > 0.0, "{r}");
        let coverage = r["coverage"].as_f64().unwrap();
        assert!(coverage > 0.0 && coverage <= 1.0, "{r}");
        if r["model"] != "classical" {
            // Every model is scored on the classical method's cells as well.
            assert!(
                r["on_classical_cells"]["pixels"].as_u64().unwrap() > 0,
                "{r}"
            );
        }
    }
    for picture in ["curves.png", "predictions.png"] {
        let bytes = std::fs::read(Path::new(&table).join(picture)).unwrap();
        assert!(
            bytes.starts_with(b"\x89PNG") && bytes.len() > 10_000,
            "{picture}: {} bytes",
            bytes.len()
        );
    }
}

/// The ONNX Runtime library of the training venv's onnxruntime wheel.
fn onnxruntime_library(python: &Path) -> PathBuf {
    let out = run_python(
        python,
        "import glob, os, onnxruntime\n\
         d = os.path.join(os.path.dirname(onnxruntime.__file__), 'capi')\n\
         print(sorted(glob.glob(os.path.join(d, 'libonnxruntime.so*')))[0])",
        &[],
    );
    PathBuf::from(out.trim())
}

fn run_python(python: &Path, script: &str, args: &[&str]) -> String {
    let args: Vec<&std::ffi::OsStr> = args.iter().map(std::ffi::OsStr::new).collect();
    training_script(python, script, &args)
}

/// Python onnxruntime on the inputs focus-infer builds from each sample (the selected slices
/// as RGB / 255, the in-focus distances with inf at infinity): the largest difference from
/// what focus-infer wrote, and how many samples were compared.
const PARITY: &str = r#"
import json, sys, numpy as np, onnxruntime as ort
from focusd_training import Dataset
model, data, out = sys.argv[1:4]
sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
meta = sess.get_modelmeta().custom_metadata_map
names = [i.name for i in sess.get_inputs()]
worst, n = 0.0, 0
for s in Dataset(data):
    stack = s.stack.transpose(0, 3, 1, 2).astype(np.float32) / 255.0
    dist = s.focus_distances_m
    if meta["focusd.slice_selection"] == "last":
        stack, dist = stack[-1:], dist[-1:]
    feeds = {"stack": stack[None], "focus_distances_m": dist[None].astype(np.float32)}
    got = sess.run(None, {k: feeds[k] for k in names})
    mine = np.load(f"{out}/{s.key}.depth.npy")
    worst = max(worst, float(np.abs(got[0][0] - mine).max()))
    if len(got) > 1:
        worst = max(worst, float(np.abs(got[1][0] - np.load(f"{out}/{s.key}.confidence.npy")).max()))
    n += 1
print(json.dumps({"worst": worst, "samples": n}))
"#;

/// `focus-infer offline` (real ONNX Runtime, loaded from the wheel's library) on every sample
/// of the dataset equals Python onnxruntime within 1e-5.
fn infer_matches_onnxruntime(python: &Path, env: &TestEnv, onnx: &str, data: &str, model: &str) {
    let out_dir = env.dir.join(format!("infer-{model}"));
    let out = Command::new(bin("focus-infer"))
        .args(["--model", onnx, "offline", data, "--split", "all", "--out"])
        .arg(&out_dir)
        .env("ORT_DYLIB_PATH", onnxruntime_library(python))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{model}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dest = out_dir.join("data");
    let r: serde_json::Value = serde_json::from_str(&run_python(
        python,
        PARITY,
        &[onnx, data, &dest.display().to_string()],
    ))
    .unwrap();
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dest.join("offline.json")).unwrap()).unwrap();
    assert_eq!(
        summary["samples"].as_array().unwrap().len() as u64,
        r["samples"].as_u64().unwrap(),
        "{summary}"
    );
    assert!(r["samples"].as_u64().unwrap() >= 3, "{r}");
    assert!(r["worst"].as_f64().unwrap() <= 1e-5, "{model}: {r}");
}

/// A model without its metadata, a missing model, a missing library: each its sentence and
/// exit code 2, no panic.
fn infer_refuses_what_it_cannot_run(python: &Path, env: &TestEnv, onnx: &Path) {
    let library = onnxruntime_library(python);
    let bare = env.dir.join("bare.onnx");
    run_python(
        python,
        "import onnx, sys\nm = onnx.load(sys.argv[1])\ndel m.metadata_props[:]\nonnx.save(m, sys.argv[2])",
        &[&onnx.display().to_string(), &bare.display().to_string()],
    );
    let cases: [(&Path, &Path, &str); 3] = [
        (&bare, &library, "has no metadata \"focusd.model_id\""),
        (
            Path::new("/nonexistent/model.onnx"),
            &library,
            "no such file",
        ),
        (
            onnx,
            Path::new("/nonexistent/libonnxruntime.so"),
            "cannot load ONNX Runtime from /nonexistent/libonnxruntime.so",
        ),
    ];
    // A provider the library lacks (the CPU wheel has no CUDA) is named once, with the
    // reason, and the CPU runs the model.
    let cfg = env.dir.join("cuda.toml");
    std::fs::write(&cfg, "[infer]\nexecution-providers = [\"cuda\", \"cpu\"]\n").unwrap();
    let out = Command::new(bin("focus-infer"))
        .arg("--config")
        .arg(&cfg)
        .arg("--model")
        .arg(onnx)
        .arg("check")
        .env("ORT_DYLIB_PATH", &library)
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr),
    );
    assert!(out.status.success(), "{stderr}");
    assert!(stdout.contains("execution provider: Cpu"), "{stdout}");
    assert_eq!(
        stderr.matches("has no CUDAExecutionProvider").count(),
        1,
        "{stderr}"
    );
    for (model, lib, want) in cases {
        let out = Command::new(bin("focus-infer"))
            .arg("--model")
            .arg(model)
            .arg("check")
            .env("ORT_DYLIB_PATH", lib)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{want}: {err}");
        assert!(err.contains(want), "{want}: {err}");
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// Python onnxruntime on a registered sample's slices (the dataset's bytes for a stack): the
/// largest difference from the depth and confidence focus-infer published live for the same
/// stack. Arguments: model, then per pair a file stem (`.slices` u8 `[n][h][w][3]`, `.dist`
/// f32, `.depth` / `.conf` f32 of the live map) and n, h, w.
const LIVE_PARITY: &str = r#"
import json, sys, numpy as np, onnxruntime as ort
sess = ort.InferenceSession(sys.argv[1], providers=["CPUExecutionProvider"])
names = [i.name for i in sess.get_inputs()]
worst, args = 0.0, sys.argv[2:]
for i in range(0, len(args), 4):
    stem, n, h, w = args[i], int(args[i + 1]), int(args[i + 2]), int(args[i + 3])
    s = np.fromfile(stem + ".slices", np.uint8).reshape(n, h, w, 3)
    feeds = {"stack": (s.transpose(0, 3, 1, 2).astype(np.float32) / 255.0)[None],
             "focus_distances_m": np.fromfile(stem + ".dist", np.float32)[None]}
    got = sess.run(None, {k: feeds[k] for k in names})
    worst = max(worst, float(np.abs(got[0][0].ravel() - np.fromfile(stem + ".depth", np.float32)).max()))
    worst = max(worst, float(np.abs(got[1][0].ravel() - np.fromfile(stem + ".conf", np.float32)).max()))
print(json.dumps({"worst": worst, "pairs": len(args) // 4}))
"#;

/// A depth map from focus-infer, kept until the sample of the same stack arrives.
struct LiveMap {
    depth: Vec<f32>,
    confidence: Vec<f32>,
    latency_nanos: u64,
}

/// The live consumer on the simulator, beside focus-register on the same stacks: each depth
/// map the committed default model publishes on `{prefix}/depth/onnx` carries the model id,
/// ordered stage timestamps and the output grid's intrinsics, with its obstacle scan beside;
/// it equals Python onnxruntime on the registered sample of the same stack (so the live
/// preprocessing is the dataset's, byte for byte); and its error against that sample's
/// registered depth — `evaluate`'s metric — is of the size the model's report gives.
#[test]
#[expect(
    clippy::too_many_lines,
    reason = "one pipeline, its checks and figures"
)]
fn live_focus_infer_equals_onnxruntime_on_the_registered_samples() {
    use std::collections::HashMap;
    use std::time::{Duration, Instant};

    use focusd_node::ipc::{create_node, service_name};
    use focusd_node::{DepthSubscriber, SampleSubscriber};
    use focusd_shm_schema::{DepthView, ObstacleScan, SampleView, ServiceNames};

    let Some(python) = training_python() else {
        return;
    };
    let library = onnxruntime_library(&python);
    let model = repo_root().join("training/models/focus-volume.onnx");
    let env = TestEnv::new("live-infer");
    let cfg_path = env.dir.join("infer.toml");
    std::fs::write(
        &cfg_path,
        format!(
            "[infer]\nmodel = {:?}\nonnxruntime = {:?}\n[publish]\nstats-interval-ms = 200\n\
             subscriber-buffer = 4\n",
            model.display().to_string(),
            library.display().to_string()
        ),
    )
    .unwrap();
    let cfg_arg = cfg_path.display().to_string();
    let check = Command::new(bin("focus-infer"))
        .args(["--config", &cfg_arg, "check"])
        .output()
        .unwrap();
    let check_text = String::from_utf8_lossy(&check.stdout).to_string();
    assert!(check.status.success(), "{check_text}");
    let model_id = check_text
        .split_whitespace()
        .nth(1)
        .expect("check prints the model id")
        .to_owned();

    // The training recipe's stream (dslr, 640×480, 16 slices) on seed 8, a scene of its kind
    // it never saw (it was trained on seeds 1000–1159).
    let mut daemon = env.spawn_daemon(
        "daemon",
        &[
            "--config", &cfg_arg, "--seed", "8", "--preset", "dslr", "--slices", "16",
        ],
    );
    daemon.wait_for_log("services created", Duration::from_secs(30));
    let args = [
        "--config",
        cfg_arg.as_str(),
        "--prefix",
        env.prefix.as_str(),
    ];
    let mut infer = env.spawn("focus-infer", "infer", &args);
    let mut register = env.spawn("focus-register", "register", &args);
    infer.wait_for_log("services created", Duration::from_secs(30));
    register.wait_for_log("sample service ready", Duration::from_mins(1));

    let cfg = env.config();
    let names = ServiceNames::new(&env.prefix).unwrap();
    let (node, _) = create_node("infer-test", &cfg).unwrap();
    let depth_sub = DepthSubscriber::open(&node, &names, "onnx").unwrap();
    let sample_sub = SampleSubscriber::open(&node, &names).unwrap();
    let obstacles = node
        .service_builder(&service_name(&names.obstacles("onnx").unwrap()).unwrap())
        .publish_subscribe::<ObstacleScan>()
        .open()
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();

    let mut live: HashMap<u64, LiveMap> = HashMap::new();
    let mut pairs: Vec<String> = Vec::new();
    let mut abs_rel = Vec::new();
    let deadline = Instant::now() + Duration::from_mins(4);
    while pairs.len() < 4 * 3 {
        assert!(
            Instant::now() < deadline,
            "{} matched maps within 240 s:\n{}\n{}",
            pairs.len() / 4,
            infer.log_text(),
            register.log_text()
        );
        while let Some(m) = depth_sub.next(Duration::from_millis(50)).unwrap() {
            let v = DepthView::new(m.user_header(), m.payload()).unwrap();
            let h = v.header();
            assert_eq!(h.method(), "onnx");
            assert_eq!(h.model_id(), model_id);
            assert_eq!((h.width, h.height), (24, 24));
            assert!(
                0 < h.stack_sent_nanos
                    && h.stack_sent_nanos <= h.stack_received_nanos
                    && h.stack_received_nanos <= h.preprocessed_nanos
                    && h.preprocessed_nanos <= h.computed_nanos
                    && h.computed_nanos <= h.published_nanos,
                "stage timestamps in order: {h:?}"
            );
            // The 480×480 centre crop of 640×480 at 24×24: focal length × 24 / 480.
            assert!(
                h.intrinsics.width == 24 && (h.intrinsics.cx - 12.0).abs() < 0.5,
                "{:?}",
                h.intrinsics
            );
            live.insert(
                h.source_sequence,
                LiveMap {
                    depth: v.depth_m().to_vec(),
                    confidence: v.confidence().to_vec(),
                    latency_nanos: h.published_nanos - h.stack_sent_nanos,
                },
            );
        }
        let Some(s) = sample_sub.next(Duration::from_millis(50)).unwrap() else {
            continue;
        };
        let v = SampleView::new(s.user_header(), s.payload()).unwrap();
        let h = v.header();
        let Some(map) = live.get(&h.source_sequence) else {
            continue;
        };
        let n = h.slice_count as usize;
        let stem = env.dir.join(format!("pair-{}", h.source_sequence));
        let write = |ext: &str, bytes: &[u8]| std::fs::write(stem.with_extension(ext), bytes);
        write("slices", v.slices()).unwrap();
        let f32s = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
        let dist: Vec<f32> = h.focus_distances_m[..n].to_vec();
        write("dist", &f32s(&dist)).unwrap();
        write("depth", &f32s(&map.depth)).unwrap();
        write("conf", &f32s(&map.confidence)).unwrap();
        pairs.extend([
            stem.display().to_string(),
            n.to_string(),
            h.input_height.to_string(),
            h.input_width.to_string(),
        ]);
        let truth: Vec<f32> = v
            .depth_m()
            .iter()
            .zip(v.mask())
            .map(|(&d, &m)| if m == 1 { d } else { 0.0 })
            .collect();
        let s = focusd_core::depthmap::score(&map.depth, None, 0.0, &truth);
        eprintln!(
            "stack {}: AbsRel {:.3} against its registered depth ({} cells), latency {:.1} ms",
            h.source_sequence,
            s.abs_rel,
            s.scored,
            Duration::from_nanos(map.latency_nanos).as_secs_f64() * 1e3
        );
        abs_rel.push(s.abs_rel);
    }
    let scan = obstacles.receive().unwrap().expect("an obstacle scan");
    let scan = *scan.payload();
    assert!(scan.is_valid());
    assert_eq!(scan.band_count, 16, "[obstacles] bands on the 24-wide map");
    assert!(
        scan.nearest_m[..16].iter().any(|&d| d > 0.0),
        "the bands see the scene: {scan:?}"
    );
    let stats = env.stats("focus-infer");
    assert!(
        stats["stacks_processed"].as_f64().unwrap() >= 3.0,
        "{stats}"
    );
    assert!(stats["infer_ms"].as_f64().unwrap() > 0.0, "{stats}");
    let live_truth = stats["gt_abs_rel_mean"].as_f64().unwrap();
    infer.terminate_cleanly(Duration::from_secs(20));
    register.terminate_cleanly(Duration::from_secs(20));
    daemon.terminate_cleanly(Duration::from_secs(20));

    // The same scene rendered as a stack record and run offline: the same code, the same
    // score against its ground truth as the live consumer's, within the noise of the renders.
    let rec = env.dir.join("seed-8");
    let rendered = Command::new(bin("focus-sim"))
        .args([
            "render", "--slices", "16", "--seed", "8", "--preset", "dslr", "--out",
        ])
        .arg(&rec)
        .output()
        .unwrap();
    assert!(
        rendered.status.success(),
        "{}",
        String::from_utf8_lossy(&rendered.stderr)
    );
    let off = env.dir.join("offline");
    let ran = Command::new(bin("focus-infer"))
        .args(["--config", &cfg_arg, "offline"])
        .arg(&rec)
        .arg("--out")
        .arg(&off)
        .output()
        .unwrap();
    assert!(
        ran.status.success(),
        "{}",
        String::from_utf8_lossy(&ran.stderr)
    );
    let result: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(off.join("seed-8/offline.json")).unwrap())
            .unwrap();
    for f in ["depth.npy", "confidence.npy", "depth.png"] {
        assert!(off.join("seed-8").join(f).is_file(), "{f}");
    }
    let offline_truth = result["abs_rel"].as_f64().unwrap();
    eprintln!("against ground truth: live {live_truth:.3}, offline on a record {offline_truth:.3}");
    assert!(
        (offline_truth - live_truth).abs() < 0.25 * live_truth,
        "offline {offline_truth} vs live {live_truth}: {result}"
    );

    let args: Vec<&str> = std::iter::once(model.to_str().unwrap())
        .chain(pairs.iter().map(String::as_str))
        .collect();
    let out = run_python(&python, LIVE_PARITY, &args);
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["pairs"], 3, "{out}");
    assert!(
        v["worst"].as_f64().unwrap() <= 1e-5,
        "live vs onnxruntime: {out}"
    );
    #[expect(clippy::cast_precision_loss, reason = "three maps")]
    let mean = abs_rel.iter().sum::<f64>() / abs_rel.len() as f64;
    let report = 0.197;
    eprintln!(
        "live AbsRel {mean:.3} against the registered depth (the report's test split: {report})"
    );
    assert!(
        (0.5 * report..1.5 * report).contains(&mean),
        "live AbsRel {mean:.3} is far from the report's {report}: {abs_rel:?}"
    );
}

/// The live consumer with a paper model (trained on 5 slices) on a 6-slice stream: exit 2 at
/// the first stack, with the sentence naming both sides.
fn live_refuses_a_stream_the_model_does_not_fit(python: &Path, env: &TestEnv, onnx: &Path) {
    use std::time::Duration;
    let cfg = env.dir.join("live-paper.toml");
    std::fs::write(
        &cfg,
        format!(
            "[infer]\nmodel = {:?}\nonnxruntime = {:?}\n",
            onnx.display().to_string(),
            onnxruntime_library(python).display().to_string()
        ),
    )
    .unwrap();
    let cfg_arg = cfg.display().to_string();
    let mut daemon = env.spawn_daemon(
        "daemon-6",
        &["--config", &cfg_arg, "--slices", "6", "--size", "160x120"],
    );
    daemon.wait_for_log("services created", Duration::from_secs(30));
    let mut infer = env.spawn(
        "focus-infer",
        "infer-paper",
        &["--config", &cfg_arg, "--prefix", &env.prefix],
    );
    let status = infer
        .wait_timeout(Duration::from_mins(1))
        .expect("focus-infer ends on a stream its model does not fit");
    let log = infer.log_text();
    assert_eq!(status.code(), Some(2), "{log}");
    assert!(
        log.contains("takes 5 slices, the stream has 6 slices"),
        "{log}"
    );
    assert!(!log.contains("panicked"), "{log}");
    daemon.terminate_cleanly(Duration::from_secs(20));
}

/// Latest wins: behind a daemon faster than it, focus-infer works on the newest stack each
/// time and counts every stack it passed over; nothing is unaccounted for.
#[test]
fn live_focus_infer_skips_and_counts_the_stacks_it_had_no_time_for() {
    use std::time::Duration;
    let Some(python) = training_python() else {
        return;
    };
    let env = TestEnv::new("latest-wins");
    let cfg = env.dir.join("infer.toml");
    std::fs::write(
        &cfg,
        format!(
            "[infer]\nmodel = {:?}\nonnxruntime = {:?}\n[publish]\nstats-interval-ms = 200\n\
             subscriber-buffer = 4\n",
            repo_root()
                .join("training/models/focus-volume.onnx")
                .display()
                .to_string(),
            onnxruntime_library(&python).display().to_string()
        ),
    )
    .unwrap();
    let cfg_arg = cfg.display().to_string();
    // Small stacks, as fast as the simulator renders them: far more than one inference each.
    let mut daemon = env.spawn_daemon(
        "daemon",
        &[
            "--config",
            &cfg_arg,
            "--size",
            "96x72",
            "--slices",
            "4",
            "--realtime",
            "false",
        ],
    );
    daemon.wait_for_log("services created", Duration::from_secs(30));
    let mut infer = env.spawn(
        "focus-infer",
        "infer",
        &["--config", &cfg_arg, "--prefix", &env.prefix],
    );
    infer.wait_for_log("stacks cropped for the model", Duration::from_mins(1));
    std::thread::sleep(Duration::from_secs(4));
    infer.terminate_cleanly(Duration::from_secs(20));
    let stats = env.stats("focusd");
    daemon.terminate_cleanly(Duration::from_secs(20));
    // The consumer's last report is in its log.
    let log = infer.log_text();
    let field = |name: &str| -> u64 {
        let at = log
            .rfind(&format!("{name}="))
            .unwrap_or_else(|| panic!("{name} in the last report: {log}"));
        log[at + name.len() + 1..]
            .split(|c: char| !c.is_ascii_digit())
            .next()
            .unwrap()
            .parse()
            .unwrap()
    };
    let (received, processed, superseded, skipped) = (
        field("received"),
        field("processed"),
        field("superseded"),
        field("skipped"),
    );
    eprintln!(
        "received {received}, processed {processed}, superseded {superseded}, skipped \
         {skipped}; the daemon: {stats}"
    );
    assert!(processed >= 2, "{log}");
    assert!(
        superseded > 0,
        "a faster daemon leaves stacks to pass over: {log}"
    );
    assert_eq!(received, processed + superseded + skipped, "{log}");
}

/// A stack as seen on the wire: its sequence, slices and in-focus distances.
struct SeenStack {
    sequence: u64,
    slices: Vec<u8>,
    distances_m: Vec<Option<f64>>,
}

/// Rolling stacks: focus-infer preprocesses only each stack's new slice (the others are in its
/// input tensor from the stack before), and every map it publishes equals the model run here,
/// in this process, on the whole stack preprocessed afresh.
#[test]
fn live_focus_infer_on_rolling_stacks_preprocesses_the_new_slice_and_infers_as_on_the_whole_stack()
{
    let Some(stats) = live_focus_infer_as_on_the_whole_stack("rolling") else {
        return;
    };
    let preprocessed = stats["slices_preprocessed"].as_f64().unwrap();
    assert!(
        (1.0..=3.0).contains(&preprocessed),
        "one new slice per rolling stack (two or three when it fell behind): {stats}"
    );
}

/// Sweep stacks: the daemon sends each slice ahead of its stack, focus-infer preprocesses it
/// into its slot during the sweep, and the stack then finds (nearly) every slot done; every
/// map still equals the model run here on the whole stack preprocessed afresh, so a slice
/// taken ahead is the stack's own frame in the stack's own slot.
#[test]
fn live_focus_infer_on_sweep_stacks_preprocesses_slices_ahead_and_infers_as_on_the_whole_stack() {
    let Some(stats) = live_focus_infer_as_on_the_whole_stack("sweep") else {
        return;
    };
    let ahead = stats["slices_ahead"].as_f64().unwrap();
    let preprocessed = stats["slices_preprocessed"].as_f64().unwrap();
    let processed = stats["stacks_processed"].as_f64().unwrap();
    // 8 slices a stack; a slice still queued when its stack arrives is taken from the stack.
    assert!(
        ahead >= 4.0 * processed && preprocessed <= 4.0,
        "slices preprocessed ahead of their stacks: {stats}"
    );
}

/// Runs the daemon (simulator, 160×120, 8 slices, `mode`) and the live focus-infer, checks
/// that each of 6 published maps equals the committed model run in this process on the whole
/// stack preprocessed afresh, and returns focus-infer's last statistics (`None` without the
/// training environment).
fn live_focus_infer_as_on_the_whole_stack(mode: &str) -> Option<serde_json::Value> {
    use std::collections::{HashMap, VecDeque};
    use std::time::{Duration, Instant};

    use focusd_core::sweep::in_focus_distances_m;
    use focusd_node::ipc::create_node;
    use focusd_node::{DepthSubscriber, Next, StackSubscriber};
    use focusd_shm_schema::{DepthView, ServiceNames};

    let python = training_python()?;
    let library = onnxruntime_library(&python);
    let model_path = repo_root().join("training/models/focus-volume.onnx");
    let env = TestEnv::new(&format!("{mode}-infer"));
    let cfg = env.dir.join("infer.toml");
    std::fs::write(
        &cfg,
        format!(
            "[infer]\nmodel = {:?}\nonnxruntime = {:?}\n[publish]\nstats-interval-ms = 200\n\
             subscriber-buffer = 4\n[sweep]\nmode = \"{mode}\"\n",
            model_path.display().to_string(),
            library.display().to_string()
        ),
    )
    .unwrap();
    let cfg_arg = cfg.display().to_string();
    let mut daemon = env.spawn_daemon(
        "daemon",
        &[
            "--config", &cfg_arg, "--size", "160x120", "--slices", "8", "--preset", "dslr",
        ],
    );
    daemon.wait_for_log("services created", Duration::from_secs(30));
    let mut infer = env.spawn(
        "focus-infer",
        "infer",
        &["--config", &cfg_arg, "--prefix", &env.prefix],
    );
    infer.wait_for_log("services created", Duration::from_secs(30));
    let names = ServiceNames::new(&env.prefix).unwrap();
    let (node, _) = create_node(&format!("{mode}-infer-test"), &env.config()).unwrap();
    let depth_sub = DepthSubscriber::open(&node, &names, "onnx").unwrap();
    let mut stacks = StackSubscriber::new(&names, 4);
    // The last stacks seen and the maps, by their stack's sequence.
    let mut seen: VecDeque<SeenStack> = VecDeque::new();
    let mut maps: HashMap<u64, Vec<f32>> = HashMap::new();
    let mut pairs: Vec<(SeenStack, Vec<f32>)> = Vec::new();
    let deadline = Instant::now() + Duration::from_mins(2);
    while pairs.len() < 6 {
        assert!(
            Instant::now() < deadline,
            "{} maps matched to their stacks in 120 s:\n{}",
            pairs.len(),
            infer.log_text()
        );
        if let Next::Stack(s) = stacks.next(&node, Duration::from_millis(20)).unwrap() {
            let v = s.view();
            let (lens, _) = v.lens().expect("the simulator's stacks carry the lens");
            seen.push_back(SeenStack {
                sequence: v.header().sequence,
                slices: v.slices_bytes().to_vec(),
                distances_m: in_focus_distances_m(&lens, &v.focus_controls())
                    .into_iter()
                    .map(|d| d.is_finite().then_some(d))
                    .collect(),
            });
            if seen.len() > 64 {
                seen.pop_front();
            }
        }
        while let Some(m) = depth_sub.next(Duration::from_millis(1)).unwrap() {
            let v = DepthView::new(m.user_header(), m.payload()).unwrap();
            maps.insert(v.header().source_sequence, v.depth_m().to_vec());
        }
        while let Some(at) = seen.iter().position(|s| maps.contains_key(&s.sequence)) {
            let stack = seen.remove(at).unwrap();
            let map = maps.remove(&stack.sequence).unwrap();
            pairs.push((stack, map));
        }
    }
    std::thread::sleep(Duration::from_millis(500));
    let stats = env.stats("focus-infer");
    infer.terminate_cleanly(Duration::from_secs(20));
    daemon.terminate_cleanly(Duration::from_secs(20));
    infer_here_as_live(&library, &model_path, (160, 120), &pairs);
    Some(stats)
}

/// Runs the model in this process on each stack, preprocessed afresh, and compares with the
/// live map of the same stack.
fn infer_here_as_live(
    library: &Path,
    model_path: &Path,
    (width, height): (u32, u32),
    pairs: &[(SeenStack, Vec<f32>)],
) {
    use focus_infer::preprocess::{distances_input, Preprocess};
    use focus_infer::runtime::Runtime;

    // ONNX Runtime is loaded once per process: the tests that call this run side by side.
    static RUNTIME: std::sync::OnceLock<Runtime> = std::sync::OnceLock::new();
    let runtime = RUNTIME.get_or_init(|| Runtime::load(Some(library)).unwrap());
    let mut model = runtime.open(model_path, 1).unwrap();
    let pre = Preprocess::for_model(width, height, &model.facts);
    let mut tensor = Vec::new();
    for (stack, live) in pairs {
        let sel = model.facts.selected(stack.distances_m.len());
        pre.fill(&stack.slices, sel.clone(), 1, &mut tensor);
        let dist: Vec<f32> = distances_input(&stack.distances_m[sel]).collect();
        let here = model.run(&tensor, &dist).unwrap();
        let diff = here
            .depth_m
            .iter()
            .zip(live)
            .filter(|(a, _)| a.is_finite() && **a > 0.0)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        let seq = stack.sequence;
        eprintln!("stack {seq}: live map vs the whole stack here: max |diff| {diff:.2e} m");
        assert!(diff <= 1e-5, "stack {seq}: {diff}");
    }
}
