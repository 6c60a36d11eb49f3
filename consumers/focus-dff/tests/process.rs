//! `focus-dff` as a process beside the real `focusd` on the simulator, over real shared memory
//! under a private root and prefix: depth maps arrive, match the ground truth on the planes
//! and carry consistent sequences and timestamps; `focus-dff calibrate` recovers the
//! simulator's lens focus model and writes it into the config as `[camera.lens]`, and a daemon
//! started from that file stamps it into every stack (likewise `calibrate-breathing` and
//! `camera.breathing-per-control`). The binaries are built fresh by the test support.
#![expect(
    clippy::unwrap_used,
    reason = "test helpers fail the test on any error"
)]

use std::collections::HashMap;
use std::time::{Duration, Instant};

use focusd_core::config::Config;
use focusd_core::optics::LensModel;
use focusd_node::ipc::{create_node, service_name, IpcNode};
use focusd_node::{DepthSubscriber, Next, StackSubscriber};
use focusd_shm_schema::{DepthView, ObstacleScan, ServiceNames};
use focusd_test_support::TestEnv;

const SIZE: (u32, u32) = (320, 240);

fn write_config(env: &TestEnv, name: &str) -> String {
    let path = env.dir.join(name);
    std::fs::write(
        &path,
        format!(
            "# test robot\n[camera]\nwidth = {}\nheight = {}\n\n[sim]\nseed = 1\nrealtime = false\npreset = \"dslr\"\n\n[sweep]\nslices = 16\n\n[dff]\nwindow-px = 9\n",
            SIZE.0, SIZE.1
        ),
    )
    .unwrap();
    path.display().to_string()
}

/// Runs `focus-dff SUBCOMMAND --config CFG --prefix … --stacks 2 --write` to completion against
/// the running daemon; asserts it succeeds and returns its log.
fn run_calibration(env: &TestEnv, subcommand: &str, cfg: &str) -> String {
    let mut calib = env.spawn(
        "focus-dff",
        subcommand,
        &[
            subcommand,
            "--config",
            cfg,
            "--prefix",
            &env.prefix,
            "--stacks",
            "2",
            "--write",
        ],
    );
    let status = calib
        .wait_timeout(Duration::from_mins(2))
        .unwrap_or_else(|| panic!("{subcommand} finishes"));
    let log = calib.log_text();
    assert!(status.success(), "{subcommand} exit {status}:\n{log}");
    eprintln!("{log}");
    log
}

/// The lens model and breathing of the next stack on the prefix.
fn next_stack_lens(node: &IpcNode, names: &ServiceNames) -> (LensModel, f64) {
    let mut sub = StackSubscriber::new(names, 2);
    let deadline = Instant::now() + Duration::from_mins(1);
    while Instant::now() < deadline {
        if let Next::Stack(s) = sub.next(node, Duration::from_millis(200)).unwrap() {
            return s.view().lens().expect("the stacks carry a lens model");
        }
    }
    panic!("no stack within 60 s");
}

/// Relative errors of `depth` against `truth` where both are valid.
fn rel_errors(depth: &[f32], truth: &[f32]) -> Vec<f32> {
    let mut e: Vec<f32> = depth
        .iter()
        .zip(truth)
        .filter(|&(&d, &t)| d > 0.0 && t > 0.0)
        .map(|(&d, &t)| (d - t).abs() / t)
        .collect();
    e.sort_by(f32::total_cmp);
    e
}

#[test]
#[expect(
    clippy::too_many_lines,
    reason = "one scenario: daemon, consumer, reader, calibration, shutdown"
)]
fn depth_maps_from_the_process_match_ground_truth_and_calibration_recovers_the_lens() {
    let env = TestEnv::new("dff");
    let cfg_path = write_config(&env, "focusd.toml");
    let mut daemon = env.spawn_daemon("focusd", &["--config", &cfg_path]);
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let mut dff = env.spawn(
        "focus-dff",
        "focus-dff",
        &["--config", &cfg_path, "--prefix", &env.prefix],
    );
    dff.wait_for_log("services created", Duration::from_secs(30));

    let cfg = env.config();
    let names = ServiceNames::new(&env.prefix).unwrap();
    let (node, _) = create_node("dff-test", &cfg).unwrap();
    let depth_sub = DepthSubscriber::open(&node, &names, "dff")
        .expect("depth service exists once focus-dff is ready");
    let obstacles = node
        .service_builder(&service_name(&names.obstacles("dff").unwrap()).unwrap())
        .publish_subscribe::<ObstacleScan>()
        .open()
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    let mut stack_sub = StackSubscriber::new(&names, 4);

    // Stacks seen here: sequence → publish time, plus the (static scene's) ground truth and lens.
    let mut sent: HashMap<u64, u64> = HashMap::new();
    let mut truth: Option<Vec<f32>> = None;
    let mut sim_lens = None;
    let mut maps = 0;
    let mut last_seq = None;
    let deadline = Instant::now() + Duration::from_mins(2);
    while maps < 3 {
        assert!(
            Instant::now() < deadline,
            "only {maps} depth maps within 120 s:\n{}",
            dff.log_text()
        );
        while let Next::Stack(s) = stack_sub.next(&node, Duration::from_millis(10)).unwrap() {
            let h = s.header();
            sent.insert(h.sequence, h.publish_nanos);
            if truth.is_none() {
                truth = s.view().ground_truth_m().map(<[f32]>::to_vec);
                sim_lens = s.view().lens().map(|(l, _)| l);
            }
        }
        let Some(sample) = depth_sub.next(Duration::from_millis(200)).unwrap() else {
            continue;
        };
        let v = DepthView::new(sample.user_header(), sample.payload()).unwrap();
        let h = v.header();
        assert_eq!((h.width, h.height), SIZE);
        assert_eq!(h.method(), "dff");
        assert!(h.stack_sent_nanos > 0);
        assert!(
            h.stack_sent_nanos <= h.stack_received_nanos
                && h.stack_received_nanos <= h.preprocessed_nanos
                && h.preprocessed_nanos <= h.computed_nanos
                && h.computed_nanos <= h.published_nanos,
            "stage timestamps in order: {h:?}"
        );
        if let Some(&p) = sent.get(&h.source_sequence) {
            assert_eq!(
                p, h.stack_sent_nanos,
                "stack_sent_nanos is the stack's publish time"
            );
        }
        if let Some(prev) = last_seq {
            assert!(h.source_sequence > prev, "source sequences increase");
        }
        last_seq = Some(h.source_sequence);
        assert!(h.intrinsics.fx > 0.0, "intrinsics forwarded");
        let Some(gt) = &truth else { continue };
        let errs = rel_errors(v.depth_m(), gt);
        #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
        let coverage = errs.len() as f32 / gt.len() as f32;
        let median = errs[errs.len() / 2];
        let p80 = errs[errs.len() * 4 / 5];
        eprintln!(
            "depth map {}: coverage {coverage:.3}, median rel err {median:.4}, p80 {p80:.4}",
            h.source_sequence
        );
        assert!(coverage > 0.2, "coverage {coverage}");
        assert!(median < 0.05, "median relative error {median}");
        assert!(p80 < 0.15, "80th percentile relative error {p80}");
        assert!(
            v.confidence()
                .iter()
                .zip(v.depth_m())
                .all(|(&c, &d)| (d > 0.0) == (c > 0.0)),
            "confidence is zero exactly where depth is invalid"
        );
        maps += 1;
    }
    let scan = obstacles.receive().unwrap().expect("an obstacle scan");
    let scan = *scan.payload();
    assert!(scan.is_valid());
    assert_eq!(scan.band_count, 16);
    assert!(
        scan.angle_min_rad < 0.0 && scan.angle_max_rad > 0.0,
        "{scan:?}"
    );
    assert!(
        scan.nearest_m[..16].iter().any(|&d| d > 0.0),
        "some band has a depth"
    );

    // Calibration, into a copy of the config.
    let calib_cfg = write_config(&env, "calib.toml");
    let log = run_calibration(&env, "calibrate", &calib_cfg);
    let written = Config::load(std::path::Path::new(&calib_cfg)).unwrap();
    let lens = written.camera.lens.expect("[camera.lens] written");
    assert_eq!(written.sim.seed, 1, "the rest of the file is kept");
    let truth_lens = sim_lens.expect("stacks carry the simulator's lens");
    let mut fitted = truth_lens;
    fitted.focus.sensor_distance_at_min_mm = lens.sensor_distance_at_min_mm;
    fitted.focus.sensor_distance_at_max_mm = lens.sensor_distance_at_max_mm;
    assert_eq!(
        (lens.control_min, lens.control_max),
        (truth_lens.focus.control_min, truth_lens.focus.control_max)
    );
    let err = focusd_dff::calib::model_depth_error(&fitted, &truth_lens, 50);
    assert!(err < 0.02, "median in-focus distance error {err}:\n{log}");

    dff.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(10));

    // The calibration has a home: a daemon started from the written file stamps the fitted lens
    // (not the simulator's own) into every stack.
    let mut daemon = env.spawn_daemon("focusd-calibrated", &["--config", &calib_cfg]);
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let (stamped, _) = next_stack_lens(&node, &names);
    assert_eq!(
        stamped,
        LensModel::from(lens),
        "the stacks carry [camera.lens]"
    );
    assert_ne!(stamped.focus, truth_lens.focus, "not the simulator's own");
    daemon.terminate_cleanly(Duration::from_secs(10));
}

/// `focus-dff calibrate-breathing` measures the simulator's focus breathing from the stacks
/// alone and writes it; a daemon started from the written file stamps it into every stack, and
/// the consumer runs with the alignment.
#[test]
fn breathing_calibration_measures_the_simulated_lens_and_the_consumer_uses_it() {
    let env = TestEnv::new("dffbr");
    let path = env.dir.join("focusd.toml");
    let breathing = 0.08;
    std::fs::write(
        &path,
        format!(
            "# breathing lens\n[camera]\nwidth = {}\nheight = {}\n\n[sim]\nseed = 2\nrealtime = false\npreset = \"dslr\"\nfocus-breathing = {breathing}\n\n[sweep]\nslices = 26\n",
            SIZE.0, SIZE.1
        ),
    )
    .unwrap();
    let cfg_path = path.display().to_string();
    let mut daemon = env.spawn_daemon("focusd", &["--config", &cfg_path]);
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let log = run_calibration(&env, "calibrate-breathing", &cfg_path);
    assert!(
        log.contains("against the stacks' own breathing-per-control"),
        "{log}"
    );
    let written = Config::load(&path).unwrap();
    let exact = breathing / 250.0;
    let k = written.camera.breathing_per_control;
    // The stacks alone give the constant to within a few tens of percent on this scene (the
    // sim's occlusion edges bias single tiles); the depth a wrong sign or a missing alignment
    // costs is far larger.
    assert!(
        (k - exact).abs() < 0.35 * exact,
        "measured {k}, exact {exact}:\n{log}"
    );
    assert_eq!(written.sim.seed, 2, "the rest of the file is kept");
    daemon.terminate_cleanly(Duration::from_secs(10));

    let mut daemon = env.spawn_daemon("focusd-calibrated", &["--config", &cfg_path]);
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let cfg = env.config();
    let names = ServiceNames::new(&env.prefix).unwrap();
    let (node, _) = create_node("dffbr-test", &cfg).unwrap();
    let (_, stamped) = next_stack_lens(&node, &names);
    assert!(
        (stamped - k).abs() < 1e-12,
        "the stacks carry the calibrated breathing {k}, not {stamped}"
    );
    let mut dff = env.spawn(
        "focus-dff",
        "focus-dff",
        &["--config", &cfg_path, "--prefix", &env.prefix],
    );
    dff.wait_for_log("services created", Duration::from_secs(30));
    let depth_sub = DepthSubscriber::open(&node, &names, "dff").unwrap();
    let deadline = Instant::now() + Duration::from_mins(1);
    let mut got = None;
    while got.is_none() && Instant::now() < deadline {
        let Some(sample) = depth_sub.next(Duration::from_millis(500)).unwrap() else {
            continue;
        };
        let v = DepthView::new(sample.user_header(), sample.payload()).unwrap();
        got = Some(v.depth_m().iter().filter(|&&d| d > 0.0).count());
    }
    let valid = got.expect("a depth map with the alignment on");
    assert!(
        valid * 2 > (SIZE.0 * SIZE.1) as usize,
        "coverage {valid} px with alignment"
    );
    dff.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(10));
}

/// The lens of a webcam with little blur — the simulator's Logitech C920, 3.7 mm f/2 at
/// 640×480 — calibrated as the README's bring-up does it: a sweep dense over the depths the
/// depth sensor sees (controls 0–70: infinity to 0.26 m; the scene lies at 0.6–6 m), where
/// the live depth gate keeps almost no pixel.
#[test]
fn calibration_recovers_a_webcam_lens_with_little_blur() {
    let env = TestEnv::new("dff-calib-c920");
    let cfg = env.dir.join("c920.toml");
    std::fs::write(
        &cfg,
        "[camera]\nwidth = 640\nheight = 480\n\n[sim]\nseed = 3\nrealtime = false\npreset = \"c920\"\n\n[sweep]\nvalues = [0, 5, 10, 15, 20, 25, 30, 35, 40, 50, 60, 70]\n",
    )
    .unwrap();
    let cfg = cfg.display().to_string();
    let mut daemon = env.spawn_daemon("focusd", &["--config", &cfg]);
    daemon.wait_for_log("services created", Duration::from_mins(1));
    let names = ServiceNames::new(&env.prefix).unwrap();
    let (node, _) = create_node("dffc920-test", &env.config()).unwrap();
    let (truth_lens, _) = next_stack_lens(&node, &names);
    let log = run_calibration(&env, "calibrate", &cfg);
    daemon.terminate_cleanly(Duration::from_secs(10));
    let lens = Config::load(std::path::Path::new(&cfg))
        .unwrap()
        .camera
        .lens
        .expect("[camera.lens] written");
    let mut fitted = truth_lens;
    fitted.focus.sensor_distance_at_min_mm = lens.sensor_distance_at_min_mm;
    fitted.focus.sensor_distance_at_max_mm = lens.sensor_distance_at_max_mm;
    let err = focusd_dff::calib::model_depth_error(&fitted, &truth_lens, 50);
    eprintln!("c920 median in-focus distance error {err}");
    assert!(err < 0.05, "median in-focus distance error {err}:\n{log}");
}
