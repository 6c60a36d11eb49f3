//! `focus-dataset` end to end: the real daemon, `focus-register` and `focus-dataset` as
//! separate processes; the shards read back with nothing but Python's `tarfile`, `hashlib`
//! and numpy, and with the training package's reader (`training/focusd_training`), which
//! also refuses corrupt, truncated and wrong-version copies of them.
#![expect(
    clippy::unwrap_used,
    reason = "test helpers fail the test on any error"
)]

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use focusd_node::ipc::create_node;
use focusd_node::SampleSubscriber;
use focusd_shm_schema::{SampleView, ServiceNames};
use focusd_test_support::{bin, python_interpreter, training_script, Proc, TestEnv};

/// Checks `manifest.json` in `dir` the way a user's script would, with the standard library
/// and numpy: every listed shard exists, has its SHA-256, opens as a tar and holds five members
/// per sample whose arrays load. Prints `{"shards": n, "samples": n, "depth": {key: hex}}`.
const CHECK: &str = r#"
import hashlib, io, json, sys, tarfile
import numpy as np
d = sys.argv[1]
m = json.load(open(f"{d}/manifest.json"))
assert m["schema_version"] == 1, m["schema_version"]
depth = {}
total = 0
for s in m["shards"]:
    data = open(f"{d}/{s['name']}", "rb").read()
    assert hashlib.sha256(data).hexdigest() == s["sha256"], s["name"]
    assert len(data) == s["bytes"], s["name"]
    with tarfile.open(fileobj=io.BytesIO(data)) as t:
        names = t.getnames()
        assert len(names) == 5 * s["samples"], (s["name"], len(names), s["samples"])
        for n in names:
            if n.endswith(".depth.npy"):
                a = np.load(io.BytesIO(t.extractfile(n).read()))
                assert a.dtype == np.float32, a.dtype
                depth[n[: -len(".depth.npy")]] = a.tobytes().hex()
            elif n.endswith(".stack.npy"):
                a = np.load(io.BytesIO(t.extractfile(n).read()))
                assert a.dtype == np.uint8 and a.ndim == 4 and a.shape[3] == 3, a.shape
    total += s["samples"]
caps = m["split"]["train"] + m["split"]["test"]
assert len(caps) == len(set(caps)), caps
print(json.dumps({"shards": len(m["shards"]), "samples": total, "depth": depth}))
"#;

/// Reads `argv[1]` with `focusd_training.Dataset` (checksums verified) and prints
/// `{"samples": {key: [depth hex, stack hex]}, "errors": {damage: message}}`, the errors from
/// three damaged copies: a flipped byte, a truncated shard, a manifest of another version.
const READER: &str = r#"
import json, os, shutil, sys, tempfile
from focusd_training import Dataset, DatasetError
d = sys.argv[1]
out = {"samples": {}, "errors": {}}
for s in Dataset(d):
    out["samples"][s.key] = [s.depth.tobytes().hex(), s.stack.tobytes().hex()]
def damaged(name, hurt):
    with tempfile.TemporaryDirectory() as t:
        c = os.path.join(t, "ds")
        shutil.copytree(d, c)
        hurt(c, json.load(open(os.path.join(c, "manifest.json"))))
        try:
            list(Dataset(c))
            out["errors"][name] = None
        except DatasetError as e:
            out["errors"][name] = str(e).replace(c, "DIR")
def flip(c, m):
    with open(os.path.join(c, m["shards"][0]["name"]), "r+b") as f:
        f.seek(600); b = f.read(1); f.seek(600); f.write(bytes([b[0] ^ 1]))
def truncate(c, m):
    p = os.path.join(c, m["shards"][-1]["name"])
    os.truncate(p, os.path.getsize(p) - 100)
def version(c, m):
    m["schema_version"] = 2
    json.dump(m, open(os.path.join(c, "manifest.json"), "w"))
damaged("flip", flip)
damaged("truncate", truncate)
damaged("version", version)
print(json.dumps(out))
"#;

/// Runs `script` on `dir` with `python` (the training package importable) and parses the
/// JSON it prints.
fn python_json(python: &Path, script: &str, dir: &Path) -> serde_json::Value {
    serde_json::from_str(&training_script(python, script, &[dir.as_os_str()])).unwrap()
}

fn hex(bytes: impl IntoIterator<Item = u8>) -> String {
    bytes.into_iter().fold(String::new(), |mut s, b| {
        let _ = write!(s, "{b:02x}");
        s
    })
}

fn check(python: &Path, dir: &Path) -> serde_json::Value {
    python_json(python, CHECK, dir)
}

fn pipeline(env: &TestEnv, cfg: &str) -> (Proc, Proc) {
    let mut daemon = env.spawn_daemon(
        "focusd",
        &[
            "--config",
            cfg,
            "--slices",
            "4",
            "--size",
            "160x120",
            "--depth-sensor",
            "sim",
        ],
    );
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let mut reg = env.spawn(
        "focus-register",
        "focus-register",
        &["--config", cfg, "--prefix", &env.prefix],
    );
    reg.wait_for_log("sample service ready", Duration::from_mins(1));
    (daemon, reg)
}

const CONFIG: &str = "[register]\ninput-width = 32\ninput-height = 24\noutput-width = 8\n\
                      output-height = 6\n[dataset]\nshard-max-samples = 3\n\
                      [publish]\nstats-interval-ms = 200\n";

/// The training package's reader on `ds`: the same samples as the standard library found
/// (`count`), depth and slices byte for byte as published, and clear errors for damaged copies.
fn check_training_reader(
    python: &Path,
    ds: &Path,
    published: &BTreeMap<String, (String, String)>,
    count: usize,
) {
    let r = python_json(python, READER, ds);
    let read = r["samples"].as_object().unwrap();
    assert_eq!(read.len(), count, "{}", r["errors"]);
    let mut compared = 0;
    for (key, pair) in read {
        if let Some((depth, stack)) = published.get(key) {
            assert_eq!(pair[0].as_str().unwrap(), depth, "{key} depth");
            assert_eq!(pair[1].as_str().unwrap(), stack, "{key} slices");
            compared += 1;
        }
    }
    assert!(compared >= 5, "only {compared} samples compared");
    let e = &r["errors"];
    let flip = e["flip"].as_str().unwrap();
    assert!(
        flip.contains("focusd-000000.tar is corrupt: its SHA-256 is") && flip.contains("re-copy"),
        "{flip}"
    );
    let trunc = e["truncate"].as_str().unwrap();
    assert!(trunc.contains("is truncated:"), "{trunc}");
    let version = e["version"].as_str().unwrap();
    assert!(
        version.contains("schema version 2; this reader reads version 1"),
        "{version}"
    );
}

/// `focus-dataset` on `env`'s prefix writing into `dir`, logging to `log`.
fn spawn_writer(env: &TestEnv, log: &str, cfg: &str, dir: &str, extra: &[&str]) -> Proc {
    let mut args = vec!["--config", cfg, "--prefix", &env.prefix, "--dir", dir];
    args.extend(extra);
    env.spawn("focus-dataset", log, &args)
}

/// The interpreter (or `None`: skipped), a fresh environment and its config file holding
/// `config`.
fn setup(test: &str, tag: &str, config: &str) -> Option<(PathBuf, TestEnv, String)> {
    let python = python_interpreter(test, "numpy")?;
    let env = TestEnv::new(tag);
    let cfg_path = env.dir.join("focusd.toml");
    std::fs::write(&cfg_path, config).unwrap();
    let cfg = cfg_path.display().to_string();
    Some((python, env, cfg))
}

#[test]
fn a_written_dataset_reads_back_with_the_standard_library_byte_for_byte() {
    let Some((python, env, cfg)) = setup(
        "a_written_dataset_reads_back_with_the_standard_library_byte_for_byte",
        "dataset",
        CONFIG,
    ) else {
        return;
    };
    let (mut daemon, mut reg) = pipeline(&env, &cfg);
    let ds = env.dir.join("ds");
    let ds_arg = ds.display().to_string();
    // What focus-register publishes, as this process receives it.
    let (node, _) = create_node("e2e-dataset", &env.config()).unwrap();
    let sub = SampleSubscriber::open(&node, &ServiceNames::new(&env.prefix).unwrap()).unwrap();
    let mut writer = spawn_writer(
        &env,
        "focus-dataset",
        &cfg,
        &ds_arg,
        &["--capture", "scene"],
    );
    writer.wait_for_log("writing samples", Duration::from_mins(1));
    let mut published = BTreeMap::new();
    let deadline = Instant::now() + Duration::from_mins(1);
    while published.len() < 8 {
        assert!(Instant::now() < deadline, "{} samples", published.len());
        if let Some(s) = sub.next(Duration::from_millis(500)).unwrap() {
            let v = SampleView::new(s.user_header(), s.payload()).unwrap();
            published.insert(
                format!("scene-000-{:08}", v.header().source_sequence),
                (
                    hex(v.depth_m().iter().flat_map(|d| d.to_le_bytes())),
                    hex(v.slices().iter().copied()),
                ),
            );
        }
    }
    writer.terminate_cleanly(Duration::from_secs(10));
    let v = check(&python, &ds);
    let written = v["depth"].as_object().unwrap();
    assert!(written.len() >= 6, "{v}");
    let mut compared = 0;
    for (key, depth_hex) in written {
        if let Some((depth, _)) = published.get(key) {
            assert_eq!(depth_hex.as_str().unwrap(), depth, "{key}");
            compared += 1;
        }
    }
    assert!(compared >= 5, "only {compared} samples compared");
    check_training_reader(&python, &ds, &published, written.len());
    // Shards of three, the last one shorter: SIGTERM finishes and lists the open one.
    assert!(v["shards"].as_u64().unwrap() >= 2, "{v}");
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap();
    let caps = m["split"]["train"].as_array().unwrap().len()
        + m["split"]["test"].as_array().unwrap().len();
    assert_eq!(caps, 1, "{m}");
    assert!(
        m["calibration"]["webcam_intrinsics"]["fx"]
            .as_f64()
            .unwrap()
            > 0.0,
        "{m}"
    );
    // Camera data is private.
    assert_eq!(
        std::fs::metadata(&ds).unwrap().permissions().mode() & 0o777,
        0o700
    );
    let shard = ds.join(m["shards"][0]["name"].as_str().unwrap());
    assert_eq!(
        std::fs::metadata(shard).unwrap().permissions().mode() & 0o777,
        0o600
    );
    // Without its source stacks a dataset has nothing for depth from focus to run on.
    let out = Command::new(bin("focus-dff"))
        .args(["offline", &ds_arg, "--split", "all", "--out"])
        .arg(env.dir.join("offline"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("raw-stacks = true"), "{err}");
    reg.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn kill_9_at_20_moments_leaves_every_listed_shard_complete_and_a_restart_goes_on() {
    let Some((python, env, cfg)) = setup(
        "kill_9_at_20_moments_leaves_every_listed_shard_complete_and_a_restart_goes_on",
        "dataset-kill",
        &CONFIG.replace("shard-max-samples = 3", "shard-max-samples = 2"),
    ) else {
        return;
    };
    let (mut daemon, mut reg) = pipeline(&env, &cfg);
    let ds = env.dir.join("ds");
    let ds_arg = ds.display().to_string();
    // Deterministic "random" moments between 0.3 and 2.3 s after the writer starts.
    let mut state = 0x9e37_79b9_7f4a_7c15_u64;
    let mut listed = 0;
    for round in 0..20 {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let after = Duration::from_millis(300 + state % 2000);
        let mut writer = spawn_writer(&env, &format!("focus-dataset-{round}"), &cfg, &ds_arg, &[]);
        std::thread::sleep(after);
        writer.signal(rustix::process::Signal::KILL);
        let _ = writer.child.wait();
        if ds.join("manifest.json").exists() {
            let v = check(&python, &ds);
            let shards = v["shards"].as_u64().unwrap();
            assert!(
                shards >= listed,
                "round {round}: {shards} shards after {listed}"
            );
            listed = shards;
        }
    }
    assert!(
        listed >= 3,
        "only {listed} shards were listed over 20 rounds"
    );
    // A clean run after all that: it resumes with a new shard and a new capture.
    let mut writer = spawn_writer(&env, "focus-dataset-last", &cfg, &ds_arg, &[]);
    let log = writer.wait_for_log("shard written", Duration::from_mins(1));
    assert!(log.contains("dataset ready"), "{log}");
    writer.terminate_cleanly(Duration::from_secs(10));
    let v = check(&python, &ds);
    assert!(v["shards"].as_u64().unwrap() > listed, "{v}");
    reg.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn focusctl_collect_records_one_capture_per_seed_and_refuses_a_seed_twice() {
    let env = TestEnv::new("dataset-collect");
    let cfg_path = env.dir.join("focusd.toml");
    std::fs::write(&cfg_path, CONFIG).unwrap();
    let ds = env.dir.join("ds");
    let collect = |seed: &str| {
        Command::new(focusd_test_support::bin("focusctl"))
            .args(["--config", &cfg_path.display().to_string(), "collect"])
            .args(["--dir", &ds.display().to_string(), "--captures", "2"])
            .args(["--samples", "3", "--slices", "4", "--size", "160x120"])
            .args(["--seed", seed, "--capture-timeout", "120"])
            .env("FOCUSD_IPC_ROOT", &env.ipc_root)
            .output()
            .unwrap()
    };
    let out = collect("5");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("capture 2/2 seed 6: "), "{stdout}");
    assert!(
        stdout.contains("collected 2 captures, 6 samples in"),
        "{stdout}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap();
    let mut caps: Vec<String> = m["split"]["train"]
        .as_array()
        .unwrap()
        .iter()
        .chain(m["split"]["test"].as_array().unwrap())
        .map(|c| c.as_str().unwrap().to_owned())
        .collect();
    caps.sort();
    assert_eq!(caps, ["seed-5-000", "seed-6-000"], "{m}");
    let mut per_capture = BTreeMap::new();
    for s in m["shards"].as_array().unwrap() {
        let c = s["captures"].as_array().unwrap();
        assert_eq!(c.len(), 1, "one capture per shard: {s}");
        *per_capture
            .entry(c[0].as_str().unwrap().to_owned())
            .or_insert(0) += s["samples"].as_u64().unwrap();
    }
    assert_eq!(per_capture["seed-5-000"], 3, "{m}");
    assert_eq!(per_capture["seed-6-000"], 3, "{m}");
    // Stacks that focus-register skipped while busy (tiny stacks come faster than it
    // registers them) are gaps of their capture, counted in the summary.
    let mut missing = 0;
    for g in m["gaps"].as_array().unwrap() {
        assert!(
            per_capture.contains_key(g["capture"].as_str().unwrap()),
            "{g}"
        );
        missing += g["missing"].as_u64().unwrap();
    }
    assert!(
        stdout.contains(&format!("; {missing} stacks between them got no sample")),
        "{stdout}"
    );
    // Seed 6 again would put one scene in two captures: refused, exit 2, nothing written.
    let again = collect("6");
    assert_eq!(again.status.code(), Some(2));
    let stderr = String::from_utf8_lossy(&again.stderr);
    assert!(stderr.contains("already holds scene seed 6"), "{stderr}");
    let after: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ds.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(after, m);
}

/// Prints, per sample read by `focusd_training`, the SHA-256 of its raw members (or null) and
/// their shapes, plus the manifest's count of samples that went without.
const RAW_READER: &str = r#"
import hashlib, json, sys
from focusd_training import Dataset
d = Dataset(sys.argv[1])
out = {"samples": {}, "raw_stacks_missing": d.manifest["raw_stacks_missing"]}
for s in d:
    r = s.raw
    out["samples"][str(s.meta["sequence"])] = None if not r else {
        k: [hashlib.sha256(v.tobytes()).hexdigest(), list(v.shape)] for k, v in r.items()
    } | {"meta": s.meta["raw"]}
print(json.dumps(out))
"#;

fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest as _;
    hex(sha2::Sha256::digest(bytes))
}

/// SHA-256 of `n` stacks as this process receives them, by sequence: slices (dense rows),
/// the depth sensor's depth, the ground truth.
fn receive_stacks(
    node: &focusd_node::ipc::IpcNode,
    stacks: &mut focusd_node::StackSubscriber,
    n: usize,
) -> BTreeMap<u64, [String; 3]> {
    let mut published: BTreeMap<u64, [String; 3]> = BTreeMap::new();
    let deadline = Instant::now() + Duration::from_mins(1);
    while published.len() < n {
        assert!(Instant::now() < deadline, "{} stacks", published.len());
        if let Ok(focusd_node::Next::Stack(s)) = stacks.next(node, Duration::from_millis(200)) {
            let v = s.view();
            let h = v.header();
            let dense: Vec<u8> = (0..v.len())
                .flat_map(|i| v.packed_slice(i).unwrap().into_owned())
                .collect();
            let f32s = |d: &[f32]| d.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
            published.insert(
                h.sequence,
                [
                    sha256_hex(&dense),
                    sha256_hex(&f32s(v.depth_m().unwrap())),
                    sha256_hex(&f32s(v.ground_truth_m().unwrap())),
                ],
            );
        }
    }
    published
}

#[test]
fn raw_stacks_travel_with_their_samples_byte_for_byte() {
    let Some((python, env, cfg)) = setup(
        "raw_stacks_travel_with_their_samples_byte_for_byte",
        "dataset-raw",
        &CONFIG.replace(
            "shard-max-samples = 3\n",
            "shard-max-samples = 3\nraw-stacks = true\n",
        ),
    ) else {
        return;
    };
    let (mut daemon, mut reg) = pipeline(&env, &cfg);
    let ds = env.dir.join("ds");
    let (node, _) = create_node("e2e-dataset-raw", &env.config()).unwrap();
    let mut stacks = focusd_node::StackSubscriber::new(&ServiceNames::new(&env.prefix).unwrap(), 4);
    let mut writer = spawn_writer(&env, "focus-dataset", &cfg, &ds.display().to_string(), &[]);
    writer.wait_for_log("writing samples", Duration::from_mins(1));
    let published = receive_stacks(&node, &mut stacks, 12);
    writer.terminate_cleanly(Duration::from_secs(10));
    let r = python_json(&python, RAW_READER, &ds);
    let samples = r["samples"].as_object().unwrap();
    let without = samples.values().filter(|v| v.is_null()).count();
    assert_eq!(
        r["raw_stacks_missing"].as_u64().unwrap(),
        without as u64,
        "{r}"
    );
    let mut compared = 0;
    for (seq, raw) in samples {
        let Some(want) = published.get(&seq.parse::<u64>().unwrap()) else {
            continue;
        };
        if raw.is_null() {
            continue;
        }
        assert_eq!(raw["slices"][0].as_str().unwrap(), want[0], "{seq} slices");
        assert_eq!(raw["depth"][0].as_str().unwrap(), want[1], "{seq} depth");
        assert_eq!(
            raw["ground_truth"][0].as_str().unwrap(),
            want[2],
            "{seq} truth"
        );
        assert_eq!(
            raw["slices"][1],
            serde_json::json!([4, 120, 160, 3]),
            "{raw}"
        );
        assert_eq!(
            raw["ground_truth"][1],
            serde_json::json!([120, 160]),
            "{raw}"
        );
        assert_eq!(raw["depth"][1], raw["meta"]["depth_sensor"], "{raw}");
        assert_eq!(raw["meta"]["format"], "RGB3", "{raw}");
        compared += 1;
    }
    assert!(compared >= 4, "only {compared} raw stacks compared: {r}");
    offline_depth_runs_on_the_raw_stacks(&python, &env, &ds, samples.len() - without);
    reg.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(10));
}

/// `focus-dff offline` on a dataset with raw stacks: one result per sample that has its
/// stack, full-resolution depth and confidence, depth at the sample's output grid, private
/// files, and depth that matches the simulator's exact depth.
fn offline_depth_runs_on_the_raw_stacks(python: &Path, env: &TestEnv, ds: &Path, with_raw: usize) {
    let out_dir = env.dir.join("offline");
    let out = Command::new(bin("focus-dff"))
        .args(["offline", "--split", "all", "--out"])
        .arg(&out_dir)
        .arg(ds)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dest = out_dir.join("ds");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dest.join("offline.json")).unwrap()).unwrap();
    let results = summary["samples"].as_array().unwrap();
    assert_eq!(results.len(), with_raw, "{summary}");
    assert_eq!(summary["output"], serde_json::json!([8, 6]), "{summary}");
    assert_eq!(
        std::fs::metadata(&dest).unwrap().permissions().mode() & 0o777,
        0o700
    );
    let script = r#"
import json, sys, numpy as np
d = sys.argv[1]
s = json.load(open(d + "/offline.json"))
out = {}
for r in s["samples"]:
    k = r["key"]
    full, conf, grid = (np.load(f"{d}/{k}.{m}.npy") for m in ("depth", "confidence", "depth_out"))
    out[k] = [list(full.shape), list(conf.shape), list(grid.shape), str(full.dtype)]
print(json.dumps(out))
"#;
    let shapes = python_json(python, script, &dest);
    for r in results {
        let key = r["key"].as_str().unwrap();
        assert_eq!(
            shapes[key],
            serde_json::json!([[120, 160], [120, 160], [6, 8], "float32"]),
            "{key}"
        );
        let png = dest.join(format!("{key}.depth.png"));
        assert_eq!(
            std::fs::metadata(&png).unwrap().permissions().mode() & 0o777,
            0o600
        );
        assert!(r["coverage"].as_f64().unwrap() > 0.2, "{r}");
    }
    // Four slices of a small frame: coarse, but depth, not noise.
    let mut rel: Vec<f64> = results
        .iter()
        .filter_map(|r| r["abs_rel_full"].as_f64())
        .collect();
    assert_eq!(rel.len(), with_raw, "{summary}");
    rel.sort_by(f64::total_cmp);
    assert!(rel[rel.len() / 2] < 0.3, "median AbsRel {rel:?}");
}
