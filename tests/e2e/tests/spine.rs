//! The spine end to end: the real `focusd` on the simulator in one process, subscribers in
//! this one, over real iceoryx2 shared memory under a private root and prefix per test.
#![expect(
    clippy::unwrap_used,
    reason = "test helpers fail the test on any error"
)]
#![expect(
    clippy::many_single_char_names,
    reason = "image maths: w, h, x, y, r, d"
)]

use std::time::{Duration, Instant};

use focusd_core::device::ControlRange;
use focusd_core::luma::sample_luma;
use focusd_core::sweep::plan_positions;
use focusd_node::ipc::{create_node, IpcNode};
use focusd_node::{Next, ReceivedStack, StackSubscriber};
use focusd_shm_schema::{
    ServiceNames, FLAG_DEPTH, FLAG_DEPTH_MISSING, FLAG_GROUND_TRUTH, FLAG_LENS,
};
use focusd_test_support::TestEnv;
use rustix::process::Signal;

const C920_RANGE: ControlRange = ControlRange {
    min: 0,
    max: 250,
    step: 5,
    default: 0,
};

/// A small, fast sweep for the lifecycle tests: 4 slices of 64×48, no depth sensor.
const SMALL: [&str; 6] = ["--slices", "4", "--size", "64x48", "--depth-sensor", "none"];

/// `SMALL` after `extra`.
fn small_with<'a>(extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = extra.to_vec();
    v.extend_from_slice(&SMALL);
    v
}

/// Receives `n` stacks, calling `check` on each, panicking after `timeout`.
fn take<F: FnMut(&ReceivedStack)>(
    node: &IpcNode,
    sub: &mut StackSubscriber,
    n: usize,
    timeout: Duration,
    mut check: F,
) {
    let deadline = Instant::now() + timeout;
    let mut got = 0;
    while got < n {
        assert!(
            Instant::now() < deadline,
            "only {got} of {n} stacks within {timeout:?}"
        );
        if let Next::Stack(s) = sub.next(node, Duration::from_millis(200)).unwrap() {
            check(&s);
            got += 1;
        }
    }
}

fn subscriber(env: &TestEnv, tag: &str) -> (IpcNode, StackSubscriber) {
    let cfg = env.config();
    let (node, _) = create_node(tag, &cfg).unwrap();
    let sub = StackSubscriber::new(&ServiceNames::new(&env.prefix).unwrap(), 4);
    (node, sub)
}

/// Sum of squared Laplacian of luma over a `(2r+1)²` window, per pixel (border: 0).
fn focus_energy(l: &[f32], w: usize, h: usize, r: usize) -> Vec<f32> {
    let mut lap = vec![0f32; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let c = l[y * w + x];
            let v = l[y * w + x - 1] + l[y * w + x + 1] + l[(y - 1) * w + x] + l[(y + 1) * w + x]
                - 4.0 * c;
            lap[y * w + x] = v * v;
        }
    }
    let mut out = vec![0f32; w * h];
    for y in r..h - r {
        for x in r..w - r {
            let mut s = 0.0;
            for yy in y - r..=y + r {
                for xx in x - r..=x + r {
                    s += lap[yy * w + xx];
                }
            }
            out[y * w + x] = s;
        }
    }
    out
}

#[test]
fn stacks_reach_a_subscriber_process_with_physics_intact() {
    let env = TestEnv::new("flow");
    // Seed 1 puts four textured surfaces at distinct focus slices (seed 7, the default, has
    // one large textureless background).
    let seed = 1;
    let cfg_path = env.dir.join("focusd.toml");
    std::fs::write(&cfg_path, format!("[sim]\nseed = {seed}\n")).unwrap();
    let cfg_arg = cfg_path.display().to_string();
    let mut daemon = env.spawn_daemon(
        "focusd",
        &[
            "--config",
            &cfg_arg,
            "--slices",
            "10",
            "--size",
            "320x240",
            "--realtime",
            "false",
        ],
    );
    let (node, mut sub) = subscriber(&env, "e2e-flow");
    let expected = plan_positions(C920_RANGE, 10, &[]).unwrap();
    let mut sequences = Vec::new();
    let mut physics_checked = false;
    take(&node, &mut sub, 3, Duration::from_mins(2), |s| {
        let v = s.view();
        let h = v.header();
        sequences.push(h.sequence);
        assert_eq!(h.slice_count, 10);
        assert_eq!((h.width, h.height), (320, 240));
        let focus: Vec<i32> = v.slice_meta().iter().map(|m| m.focus_requested).collect();
        assert_eq!(focus, expected, "focus values as configured");
        let ts: Vec<u64> = v.slice_meta().iter().map(|m| m.timestamp_nanos).collect();
        assert!(
            ts.windows(2).all(|w| w[1] > w[0]),
            "monotonic timestamps {ts:?}"
        );
        assert!(h.sweep_start_nanos <= ts[0] && ts[9] <= h.sweep_end_nanos);
        assert!(h.sweep_end_nanos <= h.publish_nanos);
        assert_ne!(h.flags & FLAG_GROUND_TRUTH, 0, "ground truth present");
        // Faster than real time a sweep may see no frame of the 30 Hz fake Kinect: then the
        // stack says so, and otherwise carries the depth block.
        assert_ne!(
            h.flags & (FLAG_DEPTH | FLAG_DEPTH_MISSING),
            0,
            "Kinect depth present, or flagged missing"
        );
        assert_ne!(h.flags & FLAG_LENS, 0, "lens model present");
        if !physics_checked {
            check_sharpest_slice_matches_depth(&v);
            physics_checked = true;
        }
    });
    assert!(sequences.windows(2).all(|w| w[1] > w[0]), "{sequences:?}");
    assert_eq!(sub.counters().malformed, 0);
    daemon.terminate_cleanly(Duration::from_secs(10));
}

/// For the pixels of a plane at depth d, the sharpest slice is the one whose in-focus
/// distance is nearest d (in dioptres). Pixels are grouped by that nearest slice, keeping only
/// those whose neighbourhood lies on the same surface (no depth edge within the window).
fn check_sharpest_slice_matches_depth(v: &focusd_shm_schema::StackView<'_>) {
    let h = v.header();
    let (w, ht) = (h.width as usize, h.height as usize);
    let gt = v.ground_truth_m().unwrap();
    let (lens, _) = v.lens().expect("the simulator stamps its lens");
    let dioptre: Vec<f64> = v
        .slice_meta()
        .iter()
        .map(|m| 1.0 / lens.in_focus_distance_m(f64::from(m.focus_readback)))
        .collect();
    let nearest = |d: f64| {
        (0..dioptre.len())
            .min_by(|&a, &b| {
                (dioptre[a] - 1.0 / d)
                    .abs()
                    .total_cmp(&(dioptre[b] - 1.0 / d).abs())
            })
            .unwrap()
    };
    let energies: Vec<Vec<f32>> = (0..v.len())
        .map(|i| focus_energy(&sample_luma(v.slice(i).unwrap(), w, 1), w, ht, 4))
        .collect();
    let r = 10;
    let mut groups: Vec<Vec<usize>> = vec![Vec::new(); v.len()];
    for y in r..ht - r {
        for x in r..w - r {
            let d = gt[y * w + x];
            let smooth = [(r, 0), (0, r), (r, r)].iter().all(|&(dx, dy)| {
                [gt[(y - dy) * w + x - dx], gt[(y + dy) * w + x + dx]]
                    .iter()
                    .all(|&o| (o - d).abs() < 0.02 * d)
            });
            if smooth && d > 0.0 {
                groups[nearest(f64::from(d))].push(y * w + x);
            }
        }
    }
    let mut checked = 0;
    let mut report = Vec::new();
    for (k, pixels) in groups.iter().enumerate() {
        if pixels.len() < w * ht / 100 {
            report.push(format!("slice {k}: only {} px", pixels.len()));
            continue;
        }
        let median = |e: &Vec<f32>| {
            let mut v: Vec<f32> = pixels.iter().map(|&p| e[p]).collect();
            v.sort_unstable_by(f32::total_cmp);
            v[v.len() / 2]
        };
        let med: Vec<f32> = energies.iter().map(median).collect();
        let best = (0..med.len())
            .max_by(|&a, &b| med[a].total_cmp(&med[b]))
            .unwrap();
        let (lo, hi) = med
            .iter()
            .fold((f32::MAX, 0f32), |(l, h), &m| (l.min(m), h.max(m)));
        if hi < 2.0 * lo.max(1e-3) {
            report.push(format!(
                "slice {k}: {} px textureless {med:?}",
                pixels.len()
            ));
            continue; // textureless: no focus cue, nothing to check
        }
        report.push(format!(
            "{} px focused best by slice {k} ({:.2} m): sharpest slice {best}",
            pixels.len(),
            1.0 / dioptre[k]
        ));
        assert!(
            best.abs_diff(k) <= 1,
            "pixels nearest in focus at slice {k} ({:.3} m) are sharpest in slice {best} \
             ({:.3} m); median energies {med:?}",
            1.0 / dioptre[k],
            1.0 / dioptre[best]
        );
        checked += 1;
    }
    assert!(
        checked >= 3,
        "too few textured depth groups to check: {report:?}"
    );
    eprintln!("{}", report.join("\n"));
}

#[test]
fn a_consumer_survives_kill_9_of_the_daemon_and_stale_files_are_removed() {
    let env = TestEnv::new("restart");
    let args = SMALL;
    let mut first = env.spawn_daemon("focusd-1", &args);
    first.wait_for_log("services created", Duration::from_mins(1));
    let (node, mut sub) = subscriber(&env, "e2e-restart");
    take(&node, &mut sub, 2, Duration::from_mins(1), |_| {});
    let dead_ports = daemon_ports(&env);
    assert!(!dead_ports.is_empty(), "the daemon's ports are visible");
    first.signal(Signal::KILL);
    let _ = first.wait_timeout(Duration::from_secs(5)).expect("killed");
    assert!(
        !segments_of(&dead_ports).is_empty(),
        "kill -9 leaves its segments behind"
    );
    let mut second = env.spawn_daemon("focusd-2", &args);
    second.wait_for_log("services created", Duration::from_mins(1));
    take(&node, &mut sub, 3, Duration::from_mins(1), |_| {});
    let c = sub.counters();
    assert_eq!(
        c.publisher_restarts, 1,
        "the consumer reports the restart: {c:?}"
    );
    assert!(c.received >= 5);
    // The killed daemon's data segments are gone from /dev/shm.
    let stale = segments_of(&dead_ports);
    assert!(
        stale.is_empty(),
        "stale shared memory after restart: {stale:?}"
    );
    // Its node directory is gone too: only the new daemon and this test remain.
    let nodes = std::fs::read_dir(env.ipc_root.join("nodes"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().is_dir())
        .count();
    assert_eq!(nodes, 2, "node directories of live processes only");
}

/// Port ids of the `focusd` node in the test's iceoryx2 root (from its node directory).
fn daemon_ports(env: &TestEnv) -> Vec<String> {
    // Every file iceoryx2 makes starts with the deployment's prefix.
    let prefix = focusd_node::ipc::shm_prefix(&env.ipc_root);
    let mut ports = Vec::new();
    for e in std::fs::read_dir(env.ipc_root.join("nodes")).unwrap() {
        let dir = e.unwrap().path();
        let details =
            std::fs::read_to_string(dir.join(format!("{prefix}node.details"))).unwrap_or_default();
        if !dir.is_dir() || !details.contains("focusd") || details.contains("e2e-") {
            continue;
        }
        for f in std::fs::read_dir(&dir).unwrap() {
            let name = f.unwrap().file_name().to_string_lossy().into_owned();
            if let Some(id) = name
                .strip_prefix(&prefix)
                .and_then(|n| n.strip_suffix(".port_tag"))
            {
                ports.push(id.to_owned());
            }
        }
    }
    ports
}

/// Files in /dev/shm that belong to the given ports.
fn segments_of(ports: &[String]) -> Vec<String> {
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|f| ports.iter().any(|p| f.contains(&format!("_{p}."))))
        .collect()
}

#[test]
fn a_second_daemon_on_the_same_prefix_is_refused() {
    let env = TestEnv::new("second");
    let args = SMALL;
    let mut first = env.spawn_daemon("focusd-1", &args);
    first.wait_for_log("services created", Duration::from_mins(1));
    let mut second = env.spawn_daemon("focusd-2", &args);
    let status = second
        .wait_timeout(Duration::from_mins(1))
        .expect("second exits");
    assert_eq!(status.code(), Some(4), "{}", second.log_text());
    assert!(second
        .log_text()
        .contains("another focusd is probably running"));
    assert!(
        first.child.try_wait().unwrap().is_none(),
        "the first keeps running"
    );
}

#[test]
fn sigterm_exits_cleanly_and_removes_the_shared_memory() {
    let env = TestEnv::new("sigterm");
    let mut d = env.spawn_daemon("focusd", &SMALL);
    d.wait_for_log("services created", Duration::from_mins(1));
    std::thread::sleep(Duration::from_millis(300));
    let ports = daemon_ports(&env);
    assert!(
        !segments_of(&ports).is_empty(),
        "the daemon created shared memory"
    );
    d.terminate_cleanly(Duration::from_secs(10));
    let left = segments_of(&ports);
    assert!(left.is_empty(), "left behind: {left:?}");
    assert!(d.log_text().contains("focusd stopped"));
}

/// Sweep mode: each slice goes out on `{prefix}/slice` as it is captured, a one-slice message
/// with the stack's camera facts, and is the very frame, byte for byte, its stack later holds
/// in the slot of its focus value.
#[test]
fn sweep_mode_sends_each_slice_ahead_of_its_stack_as_the_stack_holds_it() {
    use std::collections::HashMap;

    let env = TestEnv::new("slices");
    let mut d = env.spawn_daemon("focusd", &SMALL);
    d.wait_for_log("services created", Duration::from_mins(1));
    let names = ServiceNames::new(&env.prefix).unwrap();
    let (node, _) = create_node("e2e-slices", &env.config()).unwrap();
    let mut stacks = StackSubscriber::new(&names, 4).waking_on_slices(&names);
    let mut slices = StackSubscriber::slices(&names, 4);
    // Slices by their frame: (focus value, pixels).
    let mut ahead: HashMap<(u64, u64), (i32, Vec<u8>)> = HashMap::new();
    let (mut matched, mut stacks_seen) = (0, 0);
    let deadline = Instant::now() + Duration::from_mins(1);
    while matched < 3 {
        assert!(
            Instant::now() < deadline,
            "{matched} of {stacks_seen} stacks found every slot among the slices sent ahead"
        );
        let next = stacks.next(&node, Duration::from_millis(200)).unwrap();
        // The stack's last slice was sent just before it: take every slice first.
        while let Some(m) = slices.poll(&node).unwrap() {
            let v = m.view();
            let h = v.header();
            assert_eq!(v.len(), 1, "one slice a message");
            assert_ne!(h.flags & FLAG_LENS, 0, "the camera facts travel with it");
            assert_eq!(h.flags & (FLAG_GROUND_TRUTH | FLAG_DEPTH), 0);
            let meta = v.slice_meta()[0];
            assert!(h.sweep_start_nanos <= meta.timestamp_nanos);
            ahead.insert(
                (meta.camera_sequence, meta.timestamp_nanos),
                (meta.focus_requested, v.slices_bytes().to_vec()),
            );
        }
        if let Next::Stack(s) = next {
            stacks_seen += 1;
            let v = s.view();
            let all = v.slice_meta().iter().enumerate().all(|(i, m)| {
                ahead
                    .get(&(m.camera_sequence, m.timestamp_nanos))
                    .is_some_and(|(control, pixels)| {
                        assert_eq!(*control, m.focus_requested, "slot {i}'s focus value");
                        assert_eq!(pixels.as_slice(), v.slice(i).unwrap(), "slot {i}'s pixels");
                        true
                    })
            });
            if all && s.missed_before == 0 {
                matched += 1;
            }
        }
    }
    std::thread::sleep(Duration::from_millis(2500));
    let stats = env.stats("focusd");
    d.terminate_cleanly(Duration::from_secs(10));
    assert!(
        stats["slices_published"].as_f64().unwrap() >= 4.0 * 3.0
            && stats["slices_dropped"].as_f64() == Some(0.0),
        "{stats}"
    );
}

#[test]
fn rolling_mode_publishes_after_every_new_slice() {
    let env = TestEnv::new("rolling");
    let mut d = env.spawn_daemon("focusd", &small_with(&["--mode", "rolling"]));
    d.wait_for_log("services created", Duration::from_mins(1));
    let (node, mut sub) = subscriber(&env, "e2e-rolling");
    let mut previous: Option<Vec<u64>> = None;
    let mut compared = 0;
    take(&node, &mut sub, 10, Duration::from_mins(1), |s| {
        let v = s.view();
        assert_ne!(v.header().flags & focusd_shm_schema::FLAG_ROLLING, 0);
        let ts: Vec<u64> = v.slice_meta().iter().map(|m| m.timestamp_nanos).collect();
        assert!(
            ts.iter().all(|&t| t > 0),
            "a rolling stack is published only when full"
        );
        if let (Some(p), 0) = (&previous, s.missed_before) {
            let changed = p.iter().zip(&ts).filter(|(a, b)| a != b).count();
            assert_eq!(
                changed, 1,
                "exactly the newest slice differs: {p:?} → {ts:?}"
            );
            compared += 1;
        }
        previous = Some(ts);
    });
    assert!(compared >= 5, "only {compared} consecutive pairs compared");
}

#[test]
fn the_daemon_survives_camera_unplugs_and_counts_them() {
    let env = TestEnv::new("unplug");
    let cfg_path = env.dir.join("focusd.toml");
    std::fs::write(
        &cfg_path,
        "[sim]\nunplug-every-frames = 30\nunplug-reopen-failures = 2\n\
         [publish]\nstats-interval-ms = 200\n",
    )
    .unwrap();
    let cfg_arg = cfg_path.display().to_string();
    let mut d = env.spawn_daemon("focusd", &small_with(&["--config", &cfg_arg]));
    d.wait_for_log("services created", Duration::from_mins(1));
    let (node, mut sub) = subscriber(&env, "e2e-unplug");
    let mut sequences = Vec::new();
    // 30 frames between unplugs, 8 frames a stack: several unplugs happen while these arrive.
    take(&node, &mut sub, 12, Duration::from_mins(1), |s| {
        sequences.push(s.header().sequence);
    });
    assert!(sequences.windows(2).all(|w| w[1] > w[0]), "{sequences:?}");
    let log = d.wait_for_log("camera is back", Duration::from_secs(10));
    assert!(log.contains("camera lost (simulated unplug)"), "{log}");
    // The figures through the real focusctl, as a user would read them.
    let stats = &env.stats("focusd");
    let reconnects = stats["reconnects"].as_f64().unwrap();
    let aborted = stats["stacks_aborted"].as_f64().unwrap();
    assert!(reconnects >= 1.0, "{stats}");
    assert!(
        aborted >= 1.0,
        "a stack interrupted by the unplug is counted: {stats}"
    );
    assert!(
        d.child.try_wait().unwrap().is_none(),
        "the daemon keeps running"
    );
    d.terminate_cleanly(Duration::from_secs(10));
}

#[test]
fn a_depth_sensor_unplug_leaves_stacks_flowing_flagged_and_each_stack_holds_its_sweeps_median() {
    let env = TestEnv::new("depth-unplug");
    let cfg_path = env.dir.join("focusd.toml");
    // The fake Kinect (30 Hz) unplugs after 45 frames (its clock wraps after 30) and is back
    // after 3 failed reopens (backoff 100 + 200 + 400 + 800 ms); a 4-slice stack takes
    // ≈ 0.27 s.
    std::fs::write(
        &cfg_path,
        "[sim]\ndepth-unplug-every-frames = 45\nunplug-reopen-failures = 3\n\
         [publish]\nstats-interval-ms = 200\n",
    )
    .unwrap();
    let cfg_arg = cfg_path.display().to_string();
    let mut d = env.spawn_daemon(
        "focusd",
        &[
            "--config",
            &cfg_arg,
            "--slices",
            "4",
            "--size",
            "64x48",
            "--depth-sensor",
            "sim",
        ],
    );
    d.wait_for_log("services created", Duration::from_mins(1));
    let (node, mut sub) = subscriber(&env, "e2e-depth-unplug");
    let (mut with, mut without, mut after_wrap) = (0, 0, 0);
    take(&node, &mut sub, 30, Duration::from_secs(90), |s| {
        let h = s.header();
        let v = s.view();
        if h.flags & FLAG_DEPTH_MISSING != 0 {
            assert_eq!(h.flags & FLAG_DEPTH, 0);
            assert!(v.depth_m().is_none() && v.depth_valid_frames().is_none());
            without += 1;
            return;
        }
        assert_ne!(h.flags & FLAG_DEPTH, 0, "a depth sensor is configured");
        with += 1;
        let m = &h.depth_meta;
        assert!(m.frames_aggregated >= 1);
        // Every frame of the median was stamped inside the sweep.
        assert!(
            h.sweep_start_nanos <= m.first_timestamp_nanos
                && m.first_timestamp_nanos <= m.last_timestamp_nanos
                && m.last_timestamp_nanos <= h.sweep_end_nanos,
            "{m:?} outside [{}, {}]",
            h.sweep_start_nanos,
            h.sweep_end_nanos
        );
        // The device clock (0.125 ms ticks) spans what the host clock spans, give or take.
        // The fake Kinect's clock starts a second before its u32 wraps: the unwrapped clock
        // keeps counting across the wrap.
        let host_span = m.last_timestamp_nanos - m.first_timestamp_nanos;
        let device_span = (m.last_device_ticks - m.first_device_ticks) * 125_000;
        assert!(host_span.abs_diff(device_span) < 2_000_000, "{m:?}");
        after_wrap += usize::from(m.last_device_ticks > u64::from(u32::MAX));
        let depth = v.depth_m().unwrap();
        let counts = v.depth_valid_frames().unwrap();
        let mut valid = 0usize;
        for (&z, &n) in depth.iter().zip(counts) {
            assert!(u32::from(n) <= m.frames_aggregated);
            assert_eq!(z > 0.0, n > 0, "depth {z} with {n} valid frames");
            valid += usize::from(n > 0);
        }
        assert!(valid > depth.len() / 4, "{valid} valid depth pixels");
    });
    assert!(with >= 3, "{with} stacks with depth");
    assert!(without >= 1, "{without} stacks flagged as missing depth");
    assert!(after_wrap >= 1, "no stack after the device clock wrapped");
    let log = d.wait_for_log("depth sensor is back", Duration::from_secs(10));
    assert!(
        log.contains("depth sensor lost (simulated unplug)"),
        "{log}"
    );
    let stats = &env.stats("focusd");
    assert!(
        stats["depth_reconnects"].as_f64().unwrap() >= 1.0,
        "{stats}"
    );
    assert!(
        stats["stacks_without_depth"].as_f64().unwrap() >= 1.0,
        "{stats}"
    );
    assert!(stats["depth_frames"].as_f64().unwrap() >= 20.0, "{stats}");
    assert!(
        stats["reconnects"].as_f64().unwrap() < 0.5,
        "the webcam stayed: {stats}"
    );
    assert!(
        d.child.try_wait().unwrap().is_none(),
        "the daemon keeps running"
    );
    d.terminate_cleanly(Duration::from_secs(10));
}
