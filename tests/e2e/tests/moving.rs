//! Moving scenes end to end: the daemon renders a scenario's approaching box (or its moving
//! camera's whole view) per frame, the stacks carry each frame's exact depth, and focus-dff
//! updates a rolling stack's depth by measuring only its new slice.
#![expect(
    clippy::unwrap_used,
    reason = "test helpers fail the test on any error"
)]

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use focusd_node::ipc::create_node;
use focusd_node::{Next, StackSubscriber};
use focusd_shm_schema::ServiceNames;
use focusd_test_support::{bin, TestEnv};

const APPROACH: &str = r#"description = "a 0.3 m box approaching from 2.5 m at 0.5 m/s"
[background]
kind = "wall"
depth-m = 3.0
[[objects]]
name = "box"
size-m = [0.3, 0.3]
texture = "dead-leaves"
start-m = [0.0, 0.0, 2.5]
velocity-m-per-s = [0.0, 0.0, -0.5]
start-s = 0.5
duration-s = 3.0
"#;

fn config(dir: &Path, scenario: &str, mode: &str) -> String {
    let scenario_path = dir.join("approach.toml");
    std::fs::write(&scenario_path, scenario).unwrap();
    let cfg = dir.join("focusd.toml");
    std::fs::write(
        &cfg,
        format!(
            "[camera]\nwidth = 160\nheight = 120\n\n[sweep]\nslices = 8\nmode = \"{mode}\"\n\n\
             [depth-sensor]\nbackend = \"none\"\n\n[sim]\nscene = \"scenario\"\n\
             scenario = \"{}\"\n",
            scenario_path.display()
        ),
    )
    .unwrap();
    cfg.display().to_string()
}

#[test]
fn an_approaching_box_reaches_the_stacks_frame_by_frame_and_focus_dff_measures_one_slice_per_rolling_stack(
) {
    let env = TestEnv::new("moving");
    let cfg = config(&env.dir, APPROACH, "rolling");
    let mut daemon = env.spawn_daemon("focusd", &["--config", &cfg]);
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let mut dff = env.spawn(
        "focus-dff",
        "dff",
        &["--config", &cfg, "--prefix", &env.prefix],
    );
    // The box's exact depth at the image centre, per stack, with the stack's newest frame.
    let centre = truth_by_newest_frame(&env, 60 * 160 + 80, 40);
    // Every stack's truth is its newest frame's: the box comes nearer at 0.5 m/s of scene
    // time (frame / 30 fps), never jumps back.
    let moving: Vec<&(u64, f32)> = centre
        .iter()
        .filter(|(_, z)| *z < 2.5 - 1e-3 && *z > 1.0 + 1e-3)
        .collect();
    assert!(
        moving.len() >= 10,
        "the box moved in {} of 40 stacks: {centre:?}",
        moving.len()
    );
    for pair in moving.windows(2) {
        let ((f0, z0), (f1, z1)) = (pair[0], pair[1]);
        assert!(z1 <= z0, "{centre:?}");
        #[expect(clippy::cast_precision_loss, reason = "frame counts")]
        let dz = f64::from(z0 - z1) - 0.5 * (*f1 - *f0) as f64 / 30.0;
        assert!(dz.abs() < 1e-3, "{f0}→{f1}: {z0} → {z1}");
    }
    std::thread::sleep(Duration::from_secs(1));
    let stats = env.stats("focus-dff");
    let measured = stats["slices_measured"].as_f64().unwrap();
    let processed = stats["stacks_processed"].as_f64().unwrap();
    assert!(processed >= 20.0, "{stats}");
    // One new slice per rolling stack (two or three when focus-dff fell behind).
    assert!((1.0..=3.0).contains(&measured), "{stats}");
    dff.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(10));
}

/// `count` stacks' exact depth at pixel `at`, each with the stack's newest camera frame.
fn truth_by_newest_frame(env: &TestEnv, at: usize, count: usize) -> Vec<(u64, f32)> {
    let (node, _) = create_node("e2e-moving", &env.config()).unwrap();
    let mut sub = StackSubscriber::new(&ServiceNames::new(&env.prefix).unwrap(), 4);
    let mut out: Vec<(u64, f32)> = Vec::new();
    let deadline = Instant::now() + Duration::from_mins(1);
    while out.len() < count {
        assert!(
            Instant::now() < deadline,
            "only {} stacks in a minute",
            out.len()
        );
        if let Next::Stack(s) = sub.next(&node, Duration::from_millis(200)).unwrap() {
            let v = s.view();
            let gt = v
                .ground_truth_m()
                .expect("the simulator sends ground truth");
            let newest = v
                .slice_meta()
                .iter()
                .map(|m| m.camera_sequence)
                .max()
                .unwrap();
            out.push((newest, gt[at]));
        }
    }
    out
}

#[test]
fn a_driving_camera_brings_the_whole_view_nearer_frame_by_frame() {
    // No object: the wall alone, the camera driving toward it at 0.5 m/s.
    let drive =
        "description = \"the camera drives toward a wall\"\n[background]\nkind = \"wall\"\n\
                 depth-m = 3.0\n[camera]\nvelocity-m-per-s = [0.0, 0.0, 0.5]\nstart-s = 0.5\n\
                 duration-s = 3.0\n";
    let env = TestEnv::new("driving");
    let cfg = config(&env.dir, drive, "rolling");
    let mut daemon = env.spawn_daemon("focusd", &["--config", &cfg]);
    daemon.wait_for_log("services created", Duration::from_mins(1));
    // A corner pixel: the wall, which a still camera would see at 3 m in every frame.
    let corner = truth_by_newest_frame(&env, 0, 40);
    let moving: Vec<&(u64, f32)> = corner
        .iter()
        .filter(|(_, z)| *z < 3.0 - 1e-3 && *z > 1.5 + 1e-3)
        .collect();
    assert!(
        moving.len() >= 10,
        "the wall neared in {} of 40 stacks: {corner:?}",
        moving.len()
    );
    for pair in moving.windows(2) {
        let ((f0, z0), (f1, z1)) = (pair[0], pair[1]);
        #[expect(clippy::cast_precision_loss, reason = "frame counts")]
        let dz = f64::from(z0 - z1) - 0.5 * (*f1 - *f0) as f64 / 30.0;
        assert!(dz.abs() < 1e-3, "{f0}→{f1}: {z0} → {z1}");
    }
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn a_bad_scenario_is_refused_naming_the_file_and_the_fix() {
    let env = TestEnv::new("bad-scenario");
    for (scenario, needle) in [
        (
            APPROACH.replace("depth-m = 3.0", "depth-m = 2.0"),
            "not in front of the background wall",
        ),
        (APPROACH.replace("duration-s = 3.0\n", ""), "no duration-s"),
        (APPROACH.replace("size-m", "sise-m"), "sise-m"),
        (
            format!(
                "{}\n[camera]\nvelocity-m-per-s = [0.0, 0.0, 0.5]\nduration-s = 1.0\n",
                APPROACH.replace("kind = \"wall\"\ndepth-m = 3.0", "kind = \"procedural\"")
            ),
            "needs [background] kind = \"wall\"",
        ),
    ] {
        let cfg = config(&env.dir, &scenario, "sweep");
        for cmd in [
            vec!["validate", cfg.as_str()],
            vec!["run", "--config", cfg.as_str(), "--prefix", &env.prefix],
        ] {
            let out = Command::new(bin("focusd"))
                .args(&cmd)
                .env("FOCUSD_IPC_ROOT", &env.ipc_root)
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&out.stderr);
            assert_eq!(out.status.code(), Some(2), "{cmd:?}: {err}");
            assert!(
                err.contains(needle) && err.contains("approach.toml"),
                "{cmd:?}: {err}"
            );
        }
    }
}
