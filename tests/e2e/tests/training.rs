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
