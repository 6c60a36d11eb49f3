//! The ROS 2 bridge against a DDS implementation that is not its own: the daemon on the
//! simulator → focus-dff → focus-ros2 (`RustDDS`) → a Python subscriber on Eclipse Cyclone DDS
//! (`consumers/focus-ros2/scripts/ros2_listen.py`) with the ROS 2 message types declared as IDL. The DDS
//! traffic stays on loopback inside a network namespace the test creates.
//!
//! What the subscriber decoded is checked against the depth maps and scans this test reads
//! from shared memory itself: the image equals the depth map (NaN where there is none), the
//! camera info holds the map's intrinsics, the scan's ranges are the bands along their rays,
//! every stamp lies inside its sweep, `/tf_static` holds the mount; and the subscriber keeps
//! receiving across a restart of the bridge and one of the daemon. The latency from the depth
//! map's publication on shared memory to its arrival in the subscriber is printed. With
//! `reliability = "best-effort"`, best-effort subscribers receive and a reliable one matches
//! nothing (but `/tf_static`, which stays reliable).
//!
//! Needs root (`unshare --net`, `nsenter`, `ip`) and `FOCUSD_PYTHON` with `cyclonedds`; it is
//! skipped without them unless `FOCUSD_REQUIRE_PRIVILEGED` / `FOCUSD_REQUIRE_PYTHON` are set.
#![expect(
    clippy::unwrap_used,
    clippy::cast_precision_loss,
    reason = "test helpers fail the test on any error; band indices as floats"
)]

use std::collections::HashMap;
use std::path::Path;
use std::time::{Duration, Instant};

use focusd_core::clock::{monotonic_nanos, RealtimeOffset};
use focusd_core::depthmap::is_valid;
use focusd_node::ipc::create_node;
use focusd_node::{DepthSubscriber, ObstacleSubscriber};
use focusd_shm_schema::{DepthHeader, DepthView, ObstacleScan, ServiceNames};
use focusd_test_support::{
    python_interpreter, ros2_events, Listen, NetNamespace, Proc, Ros2Topics, TestEnv,
};
use serde_json::Value;

const DOMAIN: u16 = 42;
const DEPTH_TOPIC: &str = "focusd/depth/image";
const INFO_TOPIC: &str = "focusd/depth/camera_info";
const SCAN_TOPIC: &str = "focusd/scan";
const CONFIDENCE_TOPIC: &str = "focusd/depth/confidence";
const SLICE_TOPIC: &str = "focusd/image";
const SLICE_INFO_TOPIC: &str = "focusd/camera_info";

fn netns(test: &str) -> Option<NetNamespace> {
    let root = rustix::process::geteuid().is_root();
    let ns = if root {
        NetNamespace::new()
    } else {
        Err("not root".to_owned())
    };
    match ns {
        Ok(ns) => Some(ns),
        Err(why) => {
            assert!(
                std::env::var_os("FOCUSD_REQUIRE_PRIVILEGED").is_none(),
                "{test} needs a network namespace ({why}), and FOCUSD_REQUIRE_PRIVILEGED is set"
            );
            eprintln!("skipping {test}: it needs a network namespace: {why}");
            None
        }
    }
}

/// What a bridge test needs, or `None` (skipped) without Cyclone DDS or a network namespace:
/// the listener's interpreter, the namespace, the test's environment and the path of its
/// configuration file, which holds `config`.
fn bridge_test(
    test: &str,
    name: &str,
    config: &str,
) -> Option<(std::path::PathBuf, NetNamespace, TestEnv, String)> {
    let python = python_interpreter(test, "cyclonedds, numpy")?;
    let ns = netns(test)?;
    let env = TestEnv::new(name);
    let cfg_path = env.dir.join("focusd.toml");
    std::fs::write(&cfg_path, config).unwrap();
    let cfg = cfg_path.display().to_string();
    Some((python, ns, env, cfg))
}

/// `--config CFG --prefix PREFIX`: what every process of a bridge test is given.
fn common_args<'a>(cfg: &'a str, env: &'a TestEnv) -> [&'a str; 4] {
    ["--config", cfg, "--prefix", env.prefix.as_str()]
}

/// What the test read from shared memory: each depth map (header and depth) and each scan.
#[derive(Default)]
struct Truth {
    maps: Vec<(DepthHeader, Vec<f32>)>,
    /// By source sequence: the daemon restarts, and its sequences with it.
    scans: HashMap<u64, Vec<ObstacleScan>>,
}

impl Truth {
    fn collect(&mut self, depth: &DepthSubscriber, obstacles: Option<&ObstacleSubscriber>) {
        while let Ok(Some(s)) = depth.next(Duration::from_millis(20)) {
            let v = DepthView::new(s.user_header(), s.payload()).unwrap();
            // Only the first maps' pixels are kept: the images saved are the first ones.
            let pixels = if self.maps.len() < 40 {
                v.depth_m().to_vec()
            } else {
                Vec::new()
            };
            self.maps.push((*v.header(), pixels));
        }
        if let Some(o) = obstacles {
            while let Ok(Some(s)) = o.try_next() {
                self.scans.entry(s.source_sequence).or_default().push(s);
            }
        }
    }

    /// The scan made from the map `h`: of its sequence, the first published after it.
    fn scan_of(&self, h: &DepthHeader) -> Option<&ObstacleScan> {
        self.scans
            .get(&h.source_sequence)?
            .iter()
            .filter(|s| s.published_nanos >= h.published_nanos)
            .min_by_key(|s| s.published_nanos)
    }

    /// The map a stamp was made from: its sweep's middle, on the wall clock.
    fn by_stamp(&self, stamp_ns: i128, clock: &RealtimeOffset) -> Option<usize> {
        self.maps.iter().position(|(h, _)| {
            (clock.to_realtime_nanos(h.captured_nanos()) - stamp_ns).abs() < 2_000_000
        })
    }
}

fn count(events: &[Value], topic: &str, after_ns: u64) -> usize {
    events
        .iter()
        .filter(|e| e["topic"] == topic && e["recv_ns"].as_u64().unwrap_or(0) > after_ns)
        .count()
}

/// Reads the depth maps and scans of `prefix` on its own thread (so none is missed while the
/// test restarts processes) until `stop`.
fn collect_truth(
    cfg: focusd_core::config::Config,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    ready: std::sync::mpsc::Sender<()>,
) -> std::thread::JoinHandle<Truth> {
    std::thread::spawn(move || {
        let names = ServiceNames::new(&cfg.publish.prefix).unwrap();
        let (node, _) = create_node("ros2-test", &cfg).unwrap();
        let deadline = Instant::now() + Duration::from_mins(1);
        let (depth, obstacles) = loop {
            let d = DepthSubscriber::open(&node, &names, "dff");
            let o = ObstacleSubscriber::open(&node, &names, "dff");
            if let (Ok(d), Ok(o)) = (d, o) {
                break (d, o);
            }
            assert!(Instant::now() < deadline, "no depth or obstacle service");
            std::thread::sleep(Duration::from_millis(50));
        };
        let _ = ready.send(());
        let mut truth = Truth::default();
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            truth.collect(&depth, Some(&obstacles));
        }
        truth.collect(&depth, Some(&obstacles));
        truth
    })
}

/// Waits until the subscriber has `n` more images and scans than at `since_ns`.
fn wait_for(out: &Path, n: usize, since_ns: u64, what: &str, procs: &[&Proc]) {
    let deadline = Instant::now() + Duration::from_secs(90);
    loop {
        let ev = ros2_events(out);
        if count(&ev, "image", since_ns) >= n && count(&ev, "scan", since_ns) >= n {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{what}: {} images and {} scans within 90 s\n{}",
            count(&ev, "image", since_ns),
            count(&ev, "scan", since_ns),
            procs
                .iter()
                .map(|p| p.log_text())
                .collect::<Vec<_>>()
                .join("\n-----\n")
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "an index into a short list"
    )]
    let i = ((v.len() as f64 - 1.0) * q).round() as usize;
    v.get(i).copied().unwrap_or(f64::NAN)
}

fn f32_file(path: &str) -> Vec<f32> {
    std::fs::read(path)
        .unwrap()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// Checks the images saved by the subscriber against the maps they were made from.
fn check_images(ev: &[Value], truth: &Truth, clock: &RealtimeOffset) -> usize {
    let mut checked = 0;
    for e in ev.iter().filter(|e| e["topic"] == "image") {
        let stamp = i128::from(e["stamp_ns"].as_i64().unwrap());
        let i = truth
            .by_stamp(stamp, clock)
            .unwrap_or_else(|| {
                let nearest = truth
                    .maps
                    .iter()
                    .map(|(h, _)| clock.to_realtime_nanos(h.captured_nanos()) - stamp)
                    .min_by_key(|d| d.abs());
                panic!(
                    "image stamped {stamp} matches no depth map's sweep (of {}; nearest {nearest:?} ns away)",
                    truth.maps.len()
                )
            });
        let (h, depth) = &truth.maps[i];
        assert_eq!(e["frame_id"], "focusd_camera_optical_frame");
        assert_eq!(e["encoding"], "32FC1");
        assert_eq!(
            (e["width"].as_u64(), e["height"].as_u64()),
            (Some(u64::from(h.width)), Some(u64::from(h.height)))
        );
        assert_eq!(e["step"].as_u64(), Some(u64::from(h.width) * 4));
        // The stamp is inside the sweep it stands for.
        let stamp_mono = stamp - clock.offset_nanos;
        assert!(
            i128::from(h.sweep_start_nanos) - 2_000_000 <= stamp_mono
                && stamp_mono <= i128::from(h.sweep_end_nanos) + 2_000_000,
            "stamp {stamp_mono} outside sweep {}..{}",
            h.sweep_start_nanos,
            h.sweep_end_nanos
        );
        let Some(file) = e["file"].as_str() else {
            continue;
        };
        assert!(!depth.is_empty(), "the saved image's map was not kept");
        let got = f32_file(file);
        assert_eq!(got.len(), depth.len());
        let mut valid = 0;
        for (g, d) in got.iter().zip(depth) {
            if is_valid(*d) {
                assert!((g - d).abs() <= 0.0, "{g} vs {d}");
                valid += 1;
            } else {
                assert!(g.is_nan() || g.is_infinite(), "invalid pixel became {g}");
            }
        }
        assert!(valid > depth.len() / 4, "only {valid} valid pixels");
        checked += 1;
    }
    checked
}

/// Checks every scan against the bands it was made from.
fn check_scans(ev: &[Value], truth: &Truth, clock: &RealtimeOffset) -> usize {
    let mut checked = 0;
    for e in ev.iter().filter(|e| e["topic"] == "scan") {
        let stamp = i128::from(e["stamp_ns"].as_i64().unwrap());
        let Some(index) = truth.by_stamp(stamp, clock) else {
            panic!("scan stamped {stamp} matches no depth map's sweep");
        };
        let h = &truth.maps[index].0;
        let Some(s) = truth.scan_of(h) else {
            continue;
        };
        assert_eq!(e["frame_id"], "focusd_camera_link");
        let n = s.band_count as usize;
        let ranges = e["ranges"].as_array().unwrap();
        assert_eq!(ranges.len(), n);
        let step = f64::from(s.angle_max_rad - s.angle_min_rad) / n as f64;
        // ranges[0] is the rightmost band (the body frame's angles turn left).
        for (k, r) in ranges.iter().enumerate() {
            let band = n - 1 - k;
            let z = s.nearest_m[band];
            let theta = f64::from(s.angle_min_rad) + (band as f64 + 0.5) * step;
            if is_valid(z) {
                let expect = f64::from(z) / theta.cos();
                let got = r.as_f64().unwrap();
                assert!(
                    (got - expect).abs() < 1e-4 * expect,
                    "band {band}: {got} vs {expect}"
                );
            } else {
                assert_eq!(r, "inf", "band {band} has no return");
            }
        }
        // Intensities: each band's evidence age from the stamp (the sweep's middle), in the
        // ranges' order; 0 for a band with no return.
        let ages = e["intensities"].as_array().unwrap();
        assert_eq!(ages.len(), n);
        let middle = i128::from(h.captured_nanos());
        for (k, a) in ages.iter().enumerate() {
            let band = n - 1 - k;
            #[expect(clippy::cast_precision_loss, reason = "nanoseconds as seconds")]
            let expect = match s.evidence_nanos[band] {
                0 => 0.0,
                ev => (middle - i128::from(ev)) as f64 * 1e-9,
            };
            let got = a.as_f64().unwrap();
            assert!(
                (got - expect).abs() < 1e-6,
                "band {band} age {got} vs {expect}"
            );
        }
        let amin = e["angle_min"].as_f64().unwrap();
        assert!((amin + (f64::from(s.angle_min_rad) + (n as f64 - 0.5) * step)).abs() < 1e-5);
        let (near, far) = h
            .focus_range_m()
            .expect("the simulator's stacks carry a lens");
        assert!((e["range_min"].as_f64().unwrap() - f64::from(near)).abs() < 1e-5);
        assert!(e["range_max"].as_f64().unwrap() >= f64::from(far));
        checked += 1;
    }
    checked
}

/// Latency from the depth map's publication on shared memory to the subscriber, ms.
fn latencies(ev: &[Value], topic: &str, truth: &Truth, clock: &RealtimeOffset) -> Vec<f64> {
    ev.iter()
        .filter(|e| e["topic"] == topic)
        .filter_map(|e| {
            let stamp = i128::from(e["stamp_ns"].as_i64()?);
            let i = truth.by_stamp(stamp, clock)?;
            let recv = e["recv_ns"].as_u64()?;
            let ms = recv.saturating_sub(truth.maps[i].0.published_nanos) as f64 / 1e6;
            Some(ms)
        })
        .collect()
}

#[test]
#[expect(
    clippy::too_many_lines,
    reason = "one scenario: start, check, restart twice"
)]
fn a_cyclone_dds_subscriber_reads_the_bridge_across_restarts() {
    let test = "a_cyclone_dds_subscriber_reads_the_bridge_across_restarts";
    let config = format!(
            "[sim]\nrealtime = false\n\n[ros2]\ndomain-id = {DOMAIN}\nimage-topic = \"{SLICE_TOPIC}\"\n\
             image-camera-info-topic = \"{SLICE_INFO_TOPIC}\"\n\n[[ros2.sources]]\n\
             method = \"dff\"\ndepth-topic = \"{DEPTH_TOPIC}\"\ncamera-info-topic = \
             \"{INFO_TOPIC}\"\nscan-topic = \"{SCAN_TOPIC}\"\nconfidence-topic = \
             \"{CONFIDENCE_TOPIC}\"\n\n[ros2.static-transform]\nparent-frame = \"base_link\"\n\
             translation-m = [0.1, 0.0, 0.3]\nrpy-rad = [0.0, 0.2, 0.0]\n"
        );
    let Some((python, ns, env, cfg_arg)) = bridge_test(test, "ros2", &config) else {
        return;
    };
    let common = common_args(&cfg_arg, &env);
    let out = env.dir.join("listener");
    let topics = Ros2Topics {
        domain: DOMAIN,
        depth: DEPTH_TOPIC,
        info: INFO_TOPIC,
        scan: SCAN_TOPIC,
        confidence: CONFIDENCE_TOPIC,
        slice: SLICE_TOPIC,
        slice_info: SLICE_INFO_TOPIC,
    };
    let mut listener = env.spawn_ros2_listener(&ns, &python, &out, topics, Listen::default());
    let mut daemon = env.spawn_daemon("focusd", &["--config", &cfg_arg]);
    let mut dff = env.spawn("focus-dff", "dff", &common);
    dff.wait_for_log("services created", Duration::from_mins(1));
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (ready_tx, ready) = std::sync::mpsc::channel();
    let collector = collect_truth(env.config(), stop.clone(), ready_tx);
    ready
        .recv_timeout(Duration::from_mins(1))
        .expect("the test's subscribers are up");
    // The bridge starts after this test's own subscribers, so every map it sends is seen here.
    let bridge_bin = focusd_test_support::bin("focus-ros2");
    let mut bridge = env.spawn_wrapped(&ns.wrapper(), &bridge_bin, "ros2", &common, &[]);
    bridge.wait_for_log("ROS 2 publishers up", Duration::from_secs(30));
    wait_for(&out, 4, 0, "at start", &[&daemon, &dff, &bridge, &listener]);

    // The bridge restarts: SIGTERM stops it cleanly, and the subscriber hears the new one.
    bridge.terminate_cleanly(Duration::from_secs(10));
    let restarted = monotonic_nanos();
    let mut bridge = env.spawn_wrapped(&ns.wrapper(), &bridge_bin, "ros2-again", &common, &[]);
    wait_for(
        &out,
        2,
        restarted,
        "after the bridge restarted",
        &[&bridge, &listener],
    );

    // The daemon restarts: focus-dff and the bridge carry on.
    daemon.terminate_cleanly(Duration::from_secs(20));
    let restarted = monotonic_nanos();
    let mut daemon = env.spawn_daemon("focusd-again", &["--config", &cfg_arg]);
    wait_for(
        &out,
        2,
        restarted,
        "after the daemon restarted",
        &[&daemon, &dff, &bridge, &listener],
    );

    let stats = env.stats("focus-ros2");
    listener.terminate_cleanly(Duration::from_secs(10));
    bridge.terminate_cleanly(Duration::from_secs(10));
    dff.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(20));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let truth = collector.join().expect("the collector thread");

    let clock = RealtimeOffset::measure();
    let ev = ros2_events(&out);
    let images = check_images(&ev, &truth, &clock);
    assert!(images >= 3, "{images} saved images checked");
    let scans = check_scans(&ev, &truth, &clock);
    assert!(scans >= 6, "{scans} scans checked");
    // Camera info: the map's intrinsics.
    let info = ev
        .iter()
        .find(|e| e["topic"] == "info")
        .expect("camera info");
    let i = truth
        .by_stamp(i128::from(info["stamp_ns"].as_i64().unwrap()), &clock)
        .expect("camera info matches a map");
    let k = truth.maps[i].0.intrinsics;
    let got: Vec<f64> = info["k"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    assert_eq!(got, vec![k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0]);
    assert!(count(&ev, "confidence", 0) >= 4);
    // The stacks' sharpest slices: full-resolution rgb8 of the sweeps the maps came from.
    let slices: Vec<&Value> = ev.iter().filter(|e| e["topic"] == "slice").collect();
    assert!(slices.len() >= 4, "{} slice images", slices.len());
    let (w, h) = (
        u64::from(truth.maps[0].0.width),
        u64::from(truth.maps[0].0.height),
    );
    let mut matched = 0;
    for s in &slices {
        assert_eq!(s["encoding"], "rgb8");
        assert_eq!(
            (s["width"].as_u64(), s["height"].as_u64()),
            (Some(w), Some(h))
        );
        assert_eq!(
            (s["step"].as_u64(), s["bytes"].as_u64()),
            (Some(w * 3), Some(w * h * 3))
        );
        assert!(s["mean"].as_f64().unwrap() > 5.0, "a black slice: {s}");
        let stamp = i128::from(s["stamp_ns"].as_i64().unwrap());
        matched += usize::from(truth.by_stamp(stamp, &clock).is_some());
    }
    // focus-dff takes every stack here; a stack arriving during a restart may have no map.
    assert!(
        matched * 10 >= slices.len() * 8,
        "{matched} of {} slices match a map's sweep",
        slices.len()
    );
    let si = ev
        .iter()
        .find(|e| e["topic"] == "slice_info")
        .expect("the slices' camera info");
    assert_eq!(si["width"].as_u64(), Some(w));
    // /tf_static: the mount and the optical frame (kept for a subscriber that joined late).
    let tf: Vec<&Value> = ev.iter().filter(|e| e["topic"] == "tf").collect();
    assert!(
        tf.iter()
            .any(|t| t["frame_id"] == "base_link" && t["child"] == "focusd_camera_link"),
        "{tf:?}"
    );
    assert!(tf.iter().any(|t| t["frame_id"] == "focusd_camera_link"
        && t["child"] == "focusd_camera_optical_frame"
        && t["rotation"] == serde_json::json!([-0.5, 0.5, -0.5, 0.5])));
    assert!(
        stats["dff.images_sent"].as_f64().unwrap_or(0.0) >= 2.0,
        "{stats}"
    );

    let mut img = latencies(&ev, "image", &truth, &clock);
    let mut scan = latencies(&ev, "scan", &truth, &clock);
    let h = &truth.maps[0].0;
    println!(
        "ROS 2 latency, depth on shared memory → Cyclone subscriber ({}×{} depth): image \
         median {:.2} ms p99 {:.2} ms (n={}); scan median {:.2} ms p99 {:.2} ms (n={})",
        h.width,
        h.height,
        percentile(&mut img, 0.5),
        percentile(&mut img, 0.99),
        img.len(),
        percentile(&mut scan, 0.5),
        percentile(&mut scan, 0.99),
        scan.len()
    );
}

/// `reliability = "best-effort"`: best-effort subscribers receive the maps and scans; a
/// reliable subscriber (Nav2's kind) matches none of them — which is why reliable is the
/// default — though it does receive the reliable `/tf_static`, so it was there and listening.
#[test]
fn a_best_effort_bridge_reaches_best_effort_subscribers_only() {
    let test = "a_best_effort_bridge_reaches_best_effort_subscribers_only";
    let config = format!(
        "[sim]\nrealtime = false\n\n[ros2]\ndomain-id = {}\nreliability = \"best-effort\"\n\n\
         [[ros2.sources]]\nmethod = \"dff\"\ndepth-topic = \"{DEPTH_TOPIC}\"\n\
         camera-info-topic = \"{INFO_TOPIC}\"\nscan-topic = \"{SCAN_TOPIC}\"\n",
        DOMAIN + 1
    );
    let Some((python, ns, env, cfg_arg)) = bridge_test(test, "ros2-best-effort", &config) else {
        return;
    };
    let common = common_args(&cfg_arg, &env);
    let topics = Ros2Topics {
        domain: DOMAIN + 1,
        depth: DEPTH_TOPIC,
        info: INFO_TOPIC,
        scan: SCAN_TOPIC,
        confidence: CONFIDENCE_TOPIC,
        slice: "",
        slice_info: "",
    };
    let (best_out, reliable_out) = (env.dir.join("best-effort"), env.dir.join("reliable"));
    let listen = |name, best_effort| Listen {
        name,
        best_effort,
        ..Listen::default()
    };
    let mut best = env.spawn_ros2_listener(&ns, &python, &best_out, topics, listen("best", true));
    let mut reliable = env.spawn_ros2_listener(
        &ns,
        &python,
        &reliable_out,
        topics,
        listen("reliable", false),
    );
    let mut daemon = env.spawn_daemon("focusd", &["--config", &cfg_arg]);
    let mut dff = env.spawn("focus-dff", "dff", &common);
    dff.wait_for_log("services created", Duration::from_mins(1));
    for out in [&best_out, &reliable_out] {
        // Two Python interpreters importing Cyclone DDS on a loaded two-core machine.
        let deadline = Instant::now() + Duration::from_mins(2);
        while !out.join("ready").exists() {
            assert!(
                Instant::now() < deadline,
                "a listener did not subscribe within 120 s"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    let bridge_bin = focusd_test_support::bin("focus-ros2");
    let mut bridge = env.spawn_wrapped(&ns.wrapper(), &bridge_bin, "ros2", &common, &[]);
    bridge.wait_for_log("ROS 2 publishers up", Duration::from_secs(30));
    wait_for(
        &best_out,
        6,
        0,
        "best-effort",
        &[&daemon, &dff, &bridge, &best],
    );
    // Best-effort may lose a message on a loaded machine, and the reliable subscriber matches
    // only the reliable /tf_static: wait for six camera infos at the one and that at the other
    // (it was listening all along).
    let deadline = Instant::now() + Duration::from_secs(90);
    let ev = loop {
        let (best_ev, ev) = (ros2_events(&best_out), ros2_events(&reliable_out));
        let heard_tf = ev.iter().any(|e| e["topic"] == "tf");
        let infos = count(&best_ev, "info", 0);
        if infos >= 6 && heard_tf {
            break ev;
        }
        assert!(
            Instant::now() < deadline,
            "within 90 s: {infos} camera infos at the best-effort subscriber (6 wanted), \
             /tf_static heard by the reliable one: {heard_tf}"
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    let sent = env.stats("focus-ros2");
    for p in [&mut reliable, &mut best] {
        p.terminate_cleanly(Duration::from_secs(10));
    }
    bridge.terminate_cleanly(Duration::from_secs(10));
    dff.terminate_cleanly(Duration::from_secs(10));
    daemon.terminate_cleanly(Duration::from_secs(20));
    let best_ev = ros2_events(&best_out);
    for topic in ["image", "scan", "info"] {
        assert_eq!(
            count(&ev, topic, 0),
            0,
            "a reliable subscriber matched a best-effort {topic}"
        );
    }
    println!(
        "best-effort: {} images and {} scans reached the best-effort subscriber by its end, 0 the reliable one (the bridge counted {} images sent when the test first asked)",
        count(&best_ev, "image", 0),
        count(&best_ev, "scan", 0),
        sent["dff.images_sent"]
    );
}

/// A bad `[ros2]` section stops the bridge before it touches DDS: exit 2, the key and the fix.
#[test]
fn a_bad_ros2_section_is_refused_naming_the_key() {
    let env = TestEnv::new("ros2-config");
    for (i, (toml, extra, expect)) in [
        ("[ros2]\nreliability = \"sometimes\"\n", None, "reliability"),
        ("[ros2]\ndomain-id = 300\n", None, "ros2.domain-id"),
        ("", Some("233"), "ros2.domain-id"),
        (
            "[[ros2.sources]]\nmethod = \"dff\"\ndepth-topic = \"depth image\"\n",
            None,
            "ros2.sources[0].depth-topic",
        ),
        ("[ros2]\nnamespace = \"robot\"\n", None, "start it with `/`"),
        ("[ros2]\nmiddleware = \"mqtt\"\n", None, "middleware"),
        // The default build speaks DDS only.
        (
            "[ros2]\nmiddleware = \"zenoh\"\n",
            None,
            "built without feature `zenoh`",
        ),
    ]
    .into_iter()
    .enumerate()
    {
        let path = env.dir.join(format!("bad-{i}.toml"));
        std::fs::write(&path, toml).unwrap();
        let mut cmd = std::process::Command::new(focusd_test_support::bin("focus-ros2"));
        cmd.args([
            "--config",
            &path.display().to_string(),
            "--prefix",
            &env.prefix,
        ])
        .env("FOCUSD_IPC_ROOT", &env.ipc_root);
        if let Some(d) = extra {
            cmd.args(["--domain-id", d]);
        }
        let out = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{toml}: {err}");
        assert!(err.contains(expect), "{toml}: {err}");
    }
}
