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

use focusd_test_support::{bin, repo_root, TestEnv};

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

#[test]
fn a_pipeline_dataset_trains_exports_with_parity_and_evaluates() {
    let Some(python) = training_python() else {
        return;
    };
    let env = TestEnv::new("training");
    let cfg = env.dir.join("focusd.toml");
    std::fs::write(
        &cfg,
        "[register]\ninput-width = 64\ninput-height = 64\noutput-width = 8\noutput-height = 8\n\
         [dataset]\nshard-max-samples = 4\ntest-fraction = 0.34\nraw-stacks = true\n\
         [publish]\nstats-interval-ms = 200\n",
    )
    .unwrap();
    let data = env.dir.join("data");
    let out = Command::new(bin("focusctl"))
        .args(["--config", &cfg.display().to_string(), "collect"])
        .args(["--dir", &data.display().to_string(), "--captures", "3"])
        .args(["--samples", "6", "--slices", "5", "--size", "160x120"])
        .env("FOCUSD_IPC_ROOT", &env.ipc_root)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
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
        runs.push(run_dir);
    }
    // The classical baseline is this build's focus-dff on the same test stacks.
    let dff = bin("focus-dff").display().to_string();
    let mut args = vec!["evaluate", "--data", &d, "--device", "cpu"];
    args.extend(["--classical", "on", "--focus-dff", &dff]);
    let table = env.dir.join("eval").display().to_string();
    args.extend(["--out", &table]);
    args.extend(runs.iter().map(String::as_str));
    let text = run(&python, &args);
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
