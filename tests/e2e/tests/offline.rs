//! The offline research workflow with the real binaries: `focus-sim render` plans its slices
//! with the daemon's planner and keeps the holes of an RGB-D input out of the ground truth,
//! `focus-dff offline` runs the consumer's depth from focus on the records, `focusctl score`
//! scores them; the daemon's simulator renders the same RGB-D pair live.

#![expect(
    clippy::float_cmp,
    reason = "depths the test wrote itself come back bit-exact"
)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use focusd_core::config::{SweepConfig, SweepPlanKind};
use focusd_core::device::ControlRange;
use focusd_core::optics::LensModel;
use focusd_record::Record;
use focusd_test_support::{bin, python_interpreter, repo_root, TestEnv};

const W: u32 = 160;
const H: u32 = 120;

/// An RGB-D pair: random texture, a plane at 0.6 m on the left and 1.5 m on the right, and a
/// hole (depth 0) in the middle of the left half.
fn rgbd_pair(dir: &Path) -> (PathBuf, PathBuf) {
    let mut state = 12_345_u64;
    let mut rgb = image::RgbImage::new(W, H);
    for p in rgb.pixels_mut() {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        let v = (state >> 56) as u8;
        *p = image::Rgb([v, v / 2 + 64, 255 - v]);
    }
    let depth: Vec<f32> = (0..W * H)
        .map(|i| {
            let (x, y) = (i % W, i / W);
            if (30..50).contains(&x) && (50..70).contains(&y) {
                0.0
            } else if x < W / 2 {
                0.6
            } else {
                1.5
            }
        })
        .collect();
    let (rgb_path, depth_path) = (dir.join("scene.png"), dir.join("scene_depth.npy"));
    rgb.save(&rgb_path).expect("write the RGB-D image");
    std::fs::write(
        &depth_path,
        focusd_record::npy::to_bytes(W as usize, H as usize, &depth),
    )
    .expect("write the RGB-D depth");
    (rgb_path, depth_path)
}

fn run(name: &str, args: &[&str]) -> (bool, String) {
    let out = Command::new(bin(name))
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("cannot run {name}: {e}"));
    (
        out.status.success(),
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().expect("utf-8 test path")
}

/// The hole stays invalid in the ground truth; everything else is the input's depth.
fn check_truth(rec: &Record<'_>) {
    let truth = rec.ground_truth_m.as_ref().expect("ground truth");
    for y in 0..H as usize {
        for x in 0..W as usize {
            let t = truth[y * W as usize + x];
            if (30..50).contains(&x) && (50..70).contains(&y) {
                assert_eq!(t, 0.0, "hole pixel ({x},{y})");
            } else {
                assert!(t == 0.6 || t == 1.5, "({x},{y}): {t}");
            }
        }
    }
}

#[test]
fn rendered_records_follow_the_daemons_plan_and_score_offline() {
    let env = TestEnv::new("offline");
    let (rgb, depth) = rgbd_pair(&env.dir);
    let render = |out: &Path, fx: &str| {
        let (ok, text) = run(
            "focus-sim",
            &[
                "render",
                "--rgb",
                s(&rgb),
                "--depth",
                s(&depth),
                "--fx",
                fx,
                "--preset",
                "dslr",
                "--slices",
                "12",
                "--plan",
                "depth-of-field",
                "--near-m",
                "0.4",
                "--far-m",
                "3",
                "--out",
                s(out),
            ],
        );
        assert!(ok, "{text}");
        Record::read(out).expect("the rendered record reads back")
    };
    let (r1, r2) = (env.dir.join("r1"), env.dir.join("r2"));
    let rec = render(&r1, "200");
    // The controls are the daemon's plan for that [sweep] on the simulator's control.
    let sweep = SweepConfig {
        slices: 12,
        plan: SweepPlanKind::DepthOfField,
        near_m: 0.4,
        far_m: 3.0,
        ..SweepConfig::default()
    };
    let range = ControlRange {
        min: 0,
        max: 250,
        step: 5,
        default: 0,
    };
    let mut lens = LensModel::dslr();
    lens.lens.pixel_pitch_um = lens.lens.focal_length_mm * 1000.0 / 200.0;
    let planned = sweep.plan(range, Some(&lens)).unwrap().controls;
    let got: Vec<f64> = rec.meta.slices.iter().map(|s| s.focus_control).collect();
    let want: Vec<f64> = planned.iter().map(|&c| f64::from(c)).collect();
    assert_eq!(got, want);
    // The lens the record carries has the pitch the image's fx implies.
    let carried = rec.meta.lens.unwrap();
    assert!((carried.pixel_pitch_um.unwrap() - lens.lens.pixel_pitch_um).abs() < 1e-9);
    check_truth(&rec);
    // Another fx is another pixel pitch: another blur, other slices.
    let other = render(&r2, "400");
    assert_ne!(
        rec.slices[0], other.slices[0],
        "--fx must change the rendering"
    );

    // Offline depth from focus, then the score.
    let out = env.dir.join("offline");
    let (ok, text) = run("focus-dff", &["offline", s(&r1), s(&r2), "--out", s(&out)]);
    assert!(ok, "{text}");
    assert!(text.contains("AbsRel"), "{text}");
    let result = Record::read(&out.join("r1")).expect("the offline result reads back");
    let d = result.depth.as_ref().expect("offline writes depth");
    assert_eq!(d.depth_m.len(), (W * H) as usize);
    assert!(d.depth_m.iter().any(|&v| v > 0.0), "some depth");
    let score_dir = env.dir.join("score");
    let (ok, text) = run(
        "focusctl",
        &[
            "score",
            s(&out.join("r1")),
            s(&out.join("r2")),
            "--out",
            s(&score_dir),
        ],
    );
    assert!(ok, "{text}");
    assert!(text.contains("| r1 |") && text.contains("δ<1.25"), "{text}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(score_dir.join("score.json")).unwrap()).unwrap();
    let abs_rel = json["records"][0]["score"]["abs_rel"].as_f64().unwrap();
    let coverage = json["records"][0]["score"]["coverage"].as_f64().unwrap();
    assert!(abs_rel.is_finite() && abs_rel < 0.5, "{json}");
    assert!(coverage > 0.1, "{json}");
    assert!(score_dir.join("r1_error.png").is_file());

    python_reads_the_same(&out.join("r1"), &result);
}

#[test]
fn inputs_that_cannot_be_used_are_named() {
    let env = TestEnv::new("offline-bad");
    let r1 = env.dir.join("r1");
    let (ok, text) = run(
        "focus-sim",
        &[
            "render",
            "--slices",
            "6",
            "--width",
            "64",
            "--height",
            "48",
            "--out",
            s(&r1),
        ],
    );
    assert!(ok, "{text}");
    // A record without a result, and a directory that is not a record.
    let (ok, text) = run("focusctl", &["score", s(&r1)]);
    assert!(!ok && text.contains("no depth result"), "{text}");
    let out = env.dir.join("offline");
    let (ok, text) = run("focus-dff", &["offline", s(&env.dir), "--out", s(&out)]);
    assert!(!ok && text.contains("stack.json"), "{text}");
    // Too many slices for the control are the planner's error, not a broken record.
    let (ok, text) = run(
        "focus-sim",
        &[
            "render",
            "--slices",
            "52",
            "--width",
            "64",
            "--height",
            "48",
            "--out",
            s(&env.dir.join("r3")),
        ],
    );
    assert!(!ok && text.contains("only 51 distinct values"), "{text}");
    // Score flags are checked.
    let (ok, text) = run("focusctl", &["score", s(&r1), "--bins-m", "2,1"]);
    assert!(!ok && text.contains("--bins-m"), "{text}");
}

/// The Python package reads the record at `dir` to the same numbers as Rust.
fn python_reads_the_same(dir: &Path, result: &Record<'_>) {
    let Some(python) = python_interpreter("offline record", "numpy, PIL") else {
        return;
    };
    let d = result.depth.as_ref().expect("a depth result");
    let out_py = Command::new(python)
        .env("PYTHONPATH", repo_root().join("python"))
        .args(["-m", "focusd.record", "--json"])
        .arg(dir)
        .output()
        .expect("run python");
    let text = String::from_utf8_lossy(&out_py.stdout);
    assert!(
        out_py.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out_py.stderr)
    );
    let py: serde_json::Value = serde_json::from_str(text.trim()).expect("json");
    let slices_sum: u64 = result
        .slices
        .iter()
        .flat_map(|s| s.iter())
        .map(|&b| u64::from(b))
        .sum();
    assert_eq!(py["slices_sum"].as_u64(), Some(slices_sum), "{py}");
    assert_eq!(py["slices_shape"], serde_json::json!([12, H, W, 3]));
    let valid = d.depth_m.iter().filter(|&&v| v > 0.0).count() as u64;
    assert_eq!(py["depth"]["valid"].as_u64(), Some(valid), "{py}");
    let sum: f64 = d
        .depth_m
        .iter()
        .filter(|&&v| v > 0.0)
        .map(|&v| f64::from(v))
        .sum();
    assert!(
        (py["depth"]["sum"].as_f64().expect("a depth sum") - sum).abs() < 1e-3 * sum,
        "{py}"
    );
    assert_eq!(
        py["ground_truth"]["valid"].as_u64(),
        Some(u64::from(W * H - 400))
    );
}

#[test]
fn the_daemons_simulator_renders_an_rgbd_pair_live() {
    let env = TestEnv::new("rgbd-live");
    let (rgb, depth) = rgbd_pair(&env.dir);
    let cfg = env.dir.join("rgbd.toml");
    std::fs::write(
        &cfg,
        format!(
            "[camera]\nwidth = {W}\nheight = {H}\n[sim]\nrealtime = false\nscene = \"rgbd\"\n\
             [sim.rgbd]\nrgb = \"{}\"\ndepth = \"{}\"\nfx-px = 200\n[sweep]\nslices = 6\n",
            s(&rgb),
            s(&depth)
        ),
    )
    .unwrap();
    let (ok, text) = run("focusd", &["validate", s(&cfg)]);
    assert!(ok, "{text}");
    let mut daemon = env.spawn_daemon("focusd", &["--config", s(&cfg), "--max-stacks", "3"]);
    let status = daemon
        .wait_timeout(Duration::from_mins(1))
        .expect("the daemon ends after --max-stacks");
    let log = daemon.log_text();
    assert!(status.success(), "{log}");
    assert!(log.contains("RGB-D scene"), "{log}");
    // A relative path is refused with the key and the fix.
    std::fs::write(
        &cfg,
        "[sim]\nscene = \"rgbd\"\n[sim.rgbd]\nrgb = \"scene.png\"\ndepth = \"d.npy\"\n",
    )
    .unwrap();
    let (ok, text) = run("focusd", &["validate", s(&cfg)]);
    assert!(
        !ok && text.contains("sim.rgbd.rgb") && text.contains("absolute"),
        "{text}"
    );
}
