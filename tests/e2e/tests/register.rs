//! `focus-register` end to end: the real daemon on the simulator and the real consumer as
//! separate processes, samples read here over real iceoryx2 shared memory.
#![expect(
    clippy::unwrap_used,
    reason = "test helpers fail the test on any error"
)]

use std::time::{Duration, Instant};

use focusd_node::ipc::create_node;
use focusd_node::SampleSubscriber;
use focusd_shm_schema::{SampleView, ServiceNames, SAMPLE_FLAG_FULL_DEPTH, SAMPLE_FLAG_LENS};
use focusd_test_support::TestEnv;

/// A sample of the 320×240 6-slice stream at 64×48 in, 16×12 out, with full resolution.
fn check_sample(v: &SampleView<'_>) {
    let h = v.header();
    assert_eq!(h.slice_count, 6);
    assert_eq!(
        (
            h.input_width,
            h.input_height,
            h.output_width,
            h.output_height
        ),
        (64, 48, 16, 12)
    );
    // 320×240 has the model's 4:3 aspect: the crop is the whole image.
    assert_eq!(
        (h.crop_x0, h.crop_y0, h.crop_width, h.crop_height),
        (0, 0, 320, 240)
    );
    assert_ne!(h.flags & SAMPLE_FLAG_LENS, 0);
    assert!(
        h.focus_controls[..6].windows(2).all(|w| w[1] > w[0]),
        "{:?}",
        &h.focus_controls[..6]
    );
    assert!(h.focus_distances_m[..6].iter().all(|&d| d > 0.0));
    assert!(h.sweep_start_nanos < h.sweep_end_nanos && h.sweep_end_nanos <= h.stack_sent_nanos);
    assert!(h.stack_sent_nanos <= h.published_nanos);
    // Slices hold the scene, not zeros.
    assert!(v.slices().iter().filter(|&&b| b > 0).count() > v.slices().len() / 2);
    let (depth, mask, support) = (v.depth_m(), v.mask(), v.support());
    let valid: usize = mask.iter().map(|&m| usize::from(m)).sum();
    assert_eq!(valid, h.valid_outputs as usize);
    assert!(
        valid > depth.len() / 2,
        "{valid} of {} outputs valid",
        depth.len()
    );
    // Each output covers 20×20 webcam pixels; a valid one averages at least half.
    for ((&z, &m), &n) in depth.iter().zip(mask).zip(support) {
        assert_eq!(z > 0.0, m == 1);
        if m == 1 {
            assert!(
                n >= 200 && (0.4..=5.0).contains(&z),
                "{z} m from {n} pixels"
            );
        }
    }
    assert_ne!(h.flags & SAMPLE_FLAG_FULL_DEPTH, 0);
    let full = v.full_depth_m().unwrap();
    assert_eq!(full.len(), 320 * 240);
    assert!(full.iter().filter(|&&z| z > 0.0).count() > full.len() / 2);
}

#[test]
fn samples_carry_resized_slices_and_registered_depth_and_keep_up_with_the_daemon() {
    let env = TestEnv::new("register");
    let cfg_path = env.dir.join("focusd.toml");
    std::fs::write(
        &cfg_path,
        "[register]\ninput-width = 64\ninput-height = 48\noutput-width = 16\noutput-height = 12\n\
         full-resolution = true\n[publish]\nstats-interval-ms = 200\n",
    )
    .unwrap();
    let cfg = cfg_path.display().to_string();
    let mut daemon = env.spawn_daemon(
        "focusd",
        &[
            "--config",
            &cfg,
            "--slices",
            "6",
            "--size",
            "320x240",
            "--depth-sensor",
            "sim",
        ],
    );
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let mut reg = env.spawn(
        "focus-register",
        "focus-register",
        &["--config", &cfg, "--prefix", &env.prefix],
    );
    reg.wait_for_log("sample service ready", Duration::from_mins(1));
    let (node, _) = create_node("e2e-register", &env.config()).unwrap();
    let sub = SampleSubscriber::open(&node, &ServiceNames::new(&env.prefix).unwrap()).unwrap();
    let deadline = Instant::now() + Duration::from_mins(1);
    let mut got = 0;
    while got < 5 {
        assert!(Instant::now() < deadline, "only {got} samples");
        let Some(s) = sub.next(Duration::from_millis(500)).unwrap() else {
            continue;
        };
        check_sample(&SampleView::new(s.user_header(), s.payload()).unwrap());
        got += 1;
    }
    let s = env.stats("focus-register");
    assert!(s["samples_published"].as_f64().unwrap() >= 5.0, "{s}");
    // A daemon restart: focus-register rides it out and goes on with the new daemon's stacks.
    let daemon_args = [
        "--config",
        &cfg,
        "--slices",
        "6",
        "--size",
        "320x240",
        "--depth-sensor",
        "sim",
    ];
    daemon.terminate_cleanly(Duration::from_secs(10));
    let mut daemon = env.spawn_daemon("focusd-again", &daemon_args);
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let deadline = Instant::now() + Duration::from_mins(1);
    let mut after = 0;
    while after < 3 {
        assert!(
            Instant::now() < deadline,
            "only {after} samples after the restart"
        );
        if sub.next(Duration::from_millis(500)).unwrap().is_some() {
            after += 1;
        }
    }
    assert!(
        reg.child.try_wait().unwrap().is_none(),
        "focus-register kept running"
    );
    assert!(
        s["stacks_missed"].as_f64().unwrap() < 0.5,
        "kept up with the daemon: {s}"
    );
    // Against the simulator's exact depth (including what the Kinect cannot see).
    assert!(s["gt_full_median_rel"].as_f64().unwrap() < 0.01, "{s}");
    assert!(s["gt_out_median_rel"].as_f64().unwrap() < 0.01, "{s}");
    reg.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn stacks_without_depth_give_no_sample_and_are_counted() {
    let env = TestEnv::new("register-nodepth");
    let cfg_path = env.dir.join("focusd.toml");
    std::fs::write(&cfg_path, "[publish]\nstats-interval-ms = 200\n").unwrap();
    let cfg = cfg_path.display().to_string();
    let mut daemon = env.spawn_daemon(
        "focusd",
        &[
            "--config",
            &cfg,
            "--slices",
            "4",
            "--size",
            "64x48",
            "--depth-sensor",
            "none",
        ],
    );
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let mut reg = env.spawn(
        "focus-register",
        "focus-register",
        &["--config", &cfg, "--prefix", &env.prefix],
    );
    let log = reg.wait_for_log("no sample", Duration::from_mins(1));
    assert!(log.contains("no FLAG_DEPTH"), "{log}");
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let s = env.stats("focus-register");
        if s["stacks_without_depth"].as_f64().unwrap_or(0.0) >= 3.0 {
            assert!(s["samples_published"].as_f64().unwrap() < 0.5, "{s}");
            break;
        }
        assert!(Instant::now() < deadline, "{s}");
    }
    reg.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn calibration_from_a_camera_info_file_and_the_config_overrides_the_stacks_and_a_wrong_size_is_refused(
) {
    let env = TestEnv::new("register-calib");
    // One file per robot: the stream's size is the [camera] section's.
    let base = "[camera]\nwidth = 320\nheight = 240\n[publish]\nstats-interval-ms = 200\n";
    let cfg_path = env.dir.join("focusd.toml");
    std::fs::write(&cfg_path, base).unwrap();
    let cfg = cfg_path.display().to_string();
    let mut daemon = env.spawn_daemon(
        "focusd",
        &["--config", &cfg, "--slices", "4", "--depth-sensor", "sim"],
    );
    daemon.wait_for_log("services created", Duration::from_mins(1));
    // The webcam's intrinsics as the stacks carry them, written by the real focusctl.
    let yaml = env.dir.join("webcam.yaml");
    let out = std::process::Command::new(focusd_test_support::bin("focusctl"))
        .args(["--prefix", &env.prefix, "camera-info", "--out"])
        .arg(&yaml)
        .env("FOCUSD_IPC_ROOT", &env.ipc_root)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&yaml).unwrap();
    assert!(
        text.contains("image_width: 320") && text.contains("plumb_bob"),
        "{text}"
    );
    // focus-register with both from the config (the simulator's pose: the webcam 5 cm above).
    let reg_cfg = env.dir.join("register.toml");
    std::fs::write(
        &reg_cfg,
        format!(
            "{base}[register]\ncamera-info = \"webcam.yaml\"\n[register.webcam-from-kinect]\n\
             translation-m = [0.0, 0.05, 0.0]\nrpy-rad = [0.0, 0.0, 0.0]\n"
        ),
    )
    .unwrap();
    let reg_arg = reg_cfg.display().to_string();
    let mut reg = env.spawn(
        "focus-register",
        "focus-register",
        &["--config", &reg_arg, "--prefix", &env.prefix],
    );
    let log = reg.wait_for_log("sample service ready", Duration::from_mins(1));
    assert!(
        log.contains("register.camera-info (webcam.yaml)")
            && log.contains("[register.webcam-from-kinect]"),
        "the log says which calibration is in force: {log}"
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let s = env.stats("focus-register");
        if s["samples_published"].as_f64().unwrap_or(0.0) >= 2.0 {
            assert!(s["gt_full_median_rel"].as_f64().unwrap() < 0.01, "{s}");
            break;
        }
        assert!(Instant::now() < deadline, "{s}");
    }
    reg.terminate_cleanly(Duration::from_secs(10));
    // A calibration of another resolution than the stream's: refused, naming both.
    let wrong = text.replace("image_width: 320", "image_width: 640");
    std::fs::write(&yaml, wrong).unwrap();
    let out = std::process::Command::new(focusd_test_support::bin("focus-register"))
        .args(["--config", &reg_arg, "--prefix", &env.prefix])
        .env("FOCUSD_IPC_ROOT", &env.ipc_root)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("640×240") && err.contains("320×240"), "{err}");
    daemon.terminate_cleanly(Duration::from_secs(10));
}
