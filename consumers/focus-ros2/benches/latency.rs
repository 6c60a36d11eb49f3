//! How long a depth map takes from shared memory to a ROS 2 subscriber on another DDS.
//!
//! The release `focusd` (simulator, 640×480, at its real pace), `focus-dff` and `focus-ros2`
//! run as separate processes; the bridge and a Python subscriber on Eclipse Cyclone DDS
//! (`scripts/ros2_listen.py`, `$FOCUSD_PYTHON` with `cyclonedds`) share a network namespace
//! with loopback only. Per depth map, the latency from its `published_nanos` on shared memory
//! to the subscriber's data-available callback (`CLOCK_MONOTONIC`, the same clock), median and
//! p99, for:
//!
//! 1. the full set (depth image 640×480 `32FC1`, camera info, scan), the image's and the scan's;
//! 2. the scan alone (the subscriber asks for nothing else, so the bridge sends nothing else).
//!
//! Baseline, in the same run on the same maps: an iceoryx2 subscriber in this process (the
//! shared-memory hop every consumer pays). Goals: scan p99 ≤ 5 ms, image p99 ≤ 15 ms.
//!
//! Needs root (the network namespace). Run: `cargo build --release --bins &&
//! FOCUSD_PYTHON=… cargo bench -p focus-ros2 --bench latency`.
#![forbid(unsafe_code)]

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use focusd_core::clock::{monotonic_nanos, RealtimeOffset};
use focusd_node::ipc::create_node;
use focusd_node::DepthSubscriber;
use focusd_shm_schema::ServiceNames;
use focusd_test_support::{quantile, ros2_events, NetNamespace, Proc, Ros2Topics, TestEnv};

const MAPS: usize = 60;
const DOMAIN: u16 = 43;

/// Per depth map seen here: its sweep middle on the wall clock → (published, received here).
type Seen = HashMap<i128, (u64, u64)>;

fn watch(
    cfg: focusd_core::config::Config,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Result<Seen>> {
    std::thread::spawn(move || {
        let names = ServiceNames::new(&cfg.publish.prefix)?;
        let (node, _) = create_node("ros2-bench", &cfg)?;
        let deadline = Instant::now() + Duration::from_mins(1);
        let depth = loop {
            if let Ok(d) = DepthSubscriber::open(&node, &names, "dff") {
                break d;
            }
            if Instant::now() > deadline {
                bail!("focus-dff created no depth service within a minute");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let clock = RealtimeOffset::measure();
        let mut seen = Seen::new();
        while !stop.load(Ordering::Relaxed) {
            if let Some(s) = depth.next(Duration::from_millis(50))? {
                let received = monotonic_nanos();
                let h = s.user_header();
                let at = clock.to_realtime_nanos(h.captured_nanos());
                seen.insert(at / 1_000_000, (h.published_nanos, received));
            }
        }
        Ok(seen)
    })
}

struct Latencies {
    shm: Vec<f64>,
    image: Vec<f64>,
    scan: Vec<f64>,
}

fn ms(from: u64, to: u64) -> f64 {
    #[expect(clippy::cast_precision_loss, reason = "milliseconds")]
    let v = to.saturating_sub(from) as f64 / 1e6;
    v
}

/// One run of the pipeline with a listener (`only_scan` or everything), until `MAPS` scans.
fn run(python: &Path, only_scan: bool) -> Result<Latencies> {
    let ns = NetNamespace::new().map_err(anyhow::Error::msg)?;
    let env = TestEnv::new(if only_scan {
        "ros2-bench-scan"
    } else {
        "ros2-bench"
    });
    let cfg = env.dir.join("focusd.toml");
    std::fs::write(
        &cfg,
        format!(
            "[ros2]\ndomain-id = {DOMAIN}\n\n[[ros2.sources]]\nmethod = \"dff\"\n\
             depth-topic = \"bench/depth\"\ncamera-info-topic = \"bench/camera_info\"\n\
             scan-topic = \"bench/scan\"\n"
        ),
    )?;
    let cfg_arg = cfg.display().to_string();
    let common = [
        "--config",
        cfg_arg.as_str(),
        "--prefix",
        env.prefix.as_str(),
    ];
    let out = env.dir.join("listener");
    let topics = Ros2Topics {
        domain: DOMAIN,
        depth: "bench/depth",
        info: "bench/camera_info",
        scan: "bench/scan",
        confidence: "bench/confidence",
        slice: "",
        slice_info: "",
    };
    let release = |name: &str| repo().join("target/release").join(name);
    let listen = focusd_test_support::Listen {
        only_scan,
        ..focusd_test_support::Listen::default()
    };
    let mut listener = env.spawn_ros2_listener(&ns, python, &out, topics, listen);
    let mut procs: Vec<Proc> = Vec::new();
    let daemon = [
        "run",
        "--config",
        &cfg_arg,
        "--prefix",
        &env.prefix,
        "--camera",
        "sim",
    ];
    procs.push(env.spawn_program(&release("focusd"), "focusd", &daemon));
    procs.push(env.spawn_program(&release("focus-dff"), "dff", &common));
    let stop = Arc::new(AtomicBool::new(false));
    let watcher = watch(env.config(), stop.clone());
    std::thread::sleep(Duration::from_secs(2));
    procs.push(env.spawn_wrapped(&ns.wrapper(), &release("focus-ros2"), "ros2", &common, &[]));
    let deadline = Instant::now() + Duration::from_mins(3);
    let scans = |ev: &[serde_json::Value]| ev.iter().filter(|e| e["topic"] == "scan").count();
    // The first few maps find discovery still settling: they are left out.
    while scans(&ros2_events(&out)) < MAPS + 5 {
        if Instant::now() > deadline {
            bail!(
                "{} scans within 3 min:\n{}",
                scans(&ros2_events(&out)),
                procs
                    .iter()
                    .map(Proc::log_text)
                    .collect::<Vec<_>>()
                    .join("\n---\n")
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    stop.store(true, Ordering::Relaxed);
    let seen = watcher
        .join()
        .map_err(|_| anyhow::anyhow!("the watcher panicked"))??;
    listener.terminate_cleanly(Duration::from_secs(10));
    for p in procs.iter_mut().rev() {
        p.terminate_cleanly(Duration::from_secs(20));
    }
    Ok(latencies(&ros2_events(&out), &seen, only_scan))
}

/// Each message's latency, matched to its map by the stamp (the first maps left out).
fn latencies(ev: &[serde_json::Value], seen: &Seen, only_scan: bool) -> Latencies {
    let mut l = Latencies {
        shm: Vec::new(),
        image: Vec::new(),
        scan: Vec::new(),
    };
    for e in ev.iter().skip(5 * if only_scan { 1 } else { 3 }) {
        let (Some(stamp), Some(recv)) = (e["stamp_ns"].as_i64(), e["recv_ns"].as_u64()) else {
            continue;
        };
        let key = i128::from(stamp) / 1_000_000;
        let Some(&(published, here)) = [key, key - 1, key + 1].iter().find_map(|k| seen.get(k))
        else {
            continue;
        };
        match e["topic"].as_str() {
            Some("image") => l.image.push(ms(published, recv)),
            Some("scan") => {
                l.scan.push(ms(published, recv));
                l.shm.push(ms(published, here));
            }
            _ => {}
        }
    }
    l
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn main() -> ExitCode {
    match bench() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("latency bench: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn bench() -> Result<()> {
    // `cargo bench` passes --bench; nothing to filter.
    let python = std::env::var_os("FOCUSD_PYTHON")
        .map(PathBuf::from)
        .context("set FOCUSD_PYTHON to an interpreter with cyclonedds (bash .ci/setup)")?;
    for b in ["focusd", "focus-dff", "focus-ros2"] {
        if !repo().join("target/release").join(b).exists() {
            bail!("target/release/{b} is missing: run `cargo build --release --bins` first");
        }
    }
    let mut full = run(&python, false)?;
    let mut alone = run(&python, true)?;
    println!("| path (640×480 depth, loopback) | n | median ms | p99 ms | goal p99 |");
    println!("|---|---|---|---|---|");
    for (name, v, goal) in [
        (
            "baseline: shared memory → iceoryx2 subscriber",
            &mut full.shm,
            "—",
        ),
        (
            "depth image → Cyclone (with camera info, scan)",
            &mut full.image,
            "≤ 15 ms",
        ),
        ("scan → Cyclone (with the image)", &mut full.scan, "≤ 5 ms"),
        ("scan alone → Cyclone", &mut alone.scan, "≤ 5 ms"),
    ] {
        let n = v.len();
        println!(
            "| {name} | {n} | {:.2} | {:.2} | {goal} |",
            quantile(v, 0.5),
            quantile(v, 0.99)
        );
    }
    Ok(())
}
