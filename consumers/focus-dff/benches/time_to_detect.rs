//! How soon the obstacle scan reports an approaching box, per sweep mode.
//!
//! The release `focusd` (simulator at its real pace, 640×480 at 30 fps, the `dslr` lens, no
//! depth sensor) renders `devices/sim/scenarios/approach.toml`: a 0.5 × 0.5 m textured box
//! approaching from 3 m at 0.5 m/s in front of a wall at 4 m, restarting every 7.3 s with a
//! seeded random delay so each approach starts at another phase of the sweep. `focus-dff`
//! computes depth and the obstacle scan; this process subscribes to the scans, the depth
//! maps and the stacks (for their ground truth and the frame grid the scene's time runs on).
//!
//! Time-to-detect, per approach: from the moment the box's centre crosses 1.0 m (the
//! scenario's motion on the camera's frame grid, placed on `CLOCK_MONOTONIC` by the stacks'
//! slice stamps) to the receipt here of the first scan with a band at ≤ 1.2 m. Median and
//! worst over the approaches, for `sweep.mode = "sweep"` (the baseline) and `"rolling"`, in
//! the same run; beside them the depth error (`AbsRel`) on the box's pixels and on the
//! wall's, the depth update rate, focus-dff's compute time per map and the stacks it dropped.
//! Goals: the fast path's median ≤ 0.4× sweep mode's and ≤ 300 ms.
//!
//! `FOCUSD_TTD_SCENARIO=drive-toward.toml` runs the ego-motion case instead: the camera
//! drives toward a still box (`devices/sim/scenarios/drive-toward.toml`), the box coming
//! nearer exactly as in `approach.toml` while the wall behind it comes nearer too, every pixel
//! changing depth from frame to frame.
//!
//! Run: `cargo build --release --bins && cargo bench -p focus-dff --bench time_to_detect`
//! (`FOCUSD_TTD_APPROACHES`, default 20, sets the approaches per configuration, 7.3 s each;
//! `FOCUSD_TTD_TRADEOFFS=1` adds rolling sweeps of fewer slices, no settle frame and the
//! depth-of-field plan over 0.3–2 m, the range an avoidance loop cares about).
#![forbid(unsafe_code)]

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use focusd_core::clock::monotonic_nanos;
use focusd_node::ipc::create_node;
use focusd_node::{DepthSubscriber, Next, ObstacleSubscriber, StackSubscriber};
use focusd_shm_schema::{DepthView, ServiceNames};
use focusd_sim::Scenario;
use focusd_test_support::{quantile, Proc, TestEnv};

const SEED: u64 = 11;
const FPS: f64 = 30.0;
const CROSS_M: f64 = 1.0;
const DETECT_M: f32 = 1.2;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// `devices/sim/scenarios/` and the file `$FOCUSD_TTD_SCENARIO` names (default
/// `approach.toml`).
fn scenario_path() -> PathBuf {
    let file = std::env::var("FOCUSD_TTD_SCENARIO").unwrap_or_else(|_| "approach.toml".into());
    repo().join("devices/sim/scenarios").join(file)
}

/// What the watcher saw.
#[derive(Debug, Default)]
struct Seen {
    /// `CLOCK_MONOTONIC` ns of frame 0 of the camera's frame grid.
    epoch_nanos: Option<u64>,
    /// (received ns, nearest depth of any band, the oldest frame of its stack in ns).
    scans: Vec<(u64, f32, u64)>,
    /// Per scan: `evidence_nanos` of the band with the nearest depth.
    evidence: Vec<u64>,
    /// Per depth map: (Σ|d−g|/g, n) on the box, on the wall.
    box_err: (f64, u64),
    wall_err: (f64, u64),
    maps: u64,
    first_map_nanos: u64,
    last_map_nanos: u64,
}

/// Ground truth of the last stacks, by sequence, with the wall's depth at the stack's newest
/// frame.
type Truths = VecDeque<(u64, Vec<f32>, f32)>;

/// `wall_m`: the wall's depth in that frame (a moving camera brings it nearer; the box may
/// fill the frame, so the frame's farthest depth is not it).
fn add_errors(seen: &mut Seen, depth: &[f32], truth: &[f32], wall_m: f32) {
    let wall_m = wall_m - 1e-3;
    for (&d, &g) in depth.iter().zip(truth) {
        if d <= 0.0 || !d.is_finite() || g <= 0.0 {
            continue;
        }
        let e = f64::from((d - g).abs() / g);
        let acc = if g >= wall_m {
            &mut seen.wall_err
        } else {
            &mut seen.box_err
        };
        acc.0 += e;
        acc.1 += 1;
    }
}

fn watch(
    cfg: focusd_core::config::Config,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<Result<Seen>> {
    std::thread::spawn(move || {
        let scenario = Scenario::load(&scenario_path(), SEED)?;
        let names = ServiceNames::new(&cfg.publish.prefix)?;
        let (node, _) = create_node("ttd-bench", &cfg)?;
        let deadline = Instant::now() + Duration::from_mins(3);
        let (depth, scans) = loop {
            if let (Ok(d), Ok(s)) = (
                DepthSubscriber::open(&node, &names, "dff"),
                ObstacleSubscriber::open(&node, &names, "dff"),
            ) {
                break (d, s);
            }
            if Instant::now() > deadline {
                bail!("focus-dff created no depth service within 3 minutes");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let mut stacks = StackSubscriber::new(&names, 4);
        let mut truths = Truths::new();
        let mut seen = Seen::default();
        let period = 1e9 / FPS;
        while !stop.load(Ordering::Relaxed) {
            while let Next::Stack(s) = stacks.next(&node, Duration::ZERO)? {
                let v = s.view();
                let m = v.slice_meta()[0];
                #[expect(
                    clippy::cast_possible_truncation,
                    clippy::cast_sign_loss,
                    clippy::cast_precision_loss,
                    reason = "nanoseconds on the frame grid"
                )]
                let epoch = m.timestamp_nanos - (m.camera_sequence as f64 * period) as u64;
                seen.epoch_nanos.get_or_insert(epoch);
                if let Some(gt) = v.ground_truth_m() {
                    let newest = v.slice_meta().iter().map(|m| m.camera_sequence).max();
                    #[expect(
                        clippy::cast_precision_loss,
                        clippy::cast_possible_truncation,
                        reason = "frame counts and metres"
                    )]
                    let wall_m = newest
                        .and_then(|f| scenario.wall_depth_m(f as f64 / FPS))
                        .map_or(f32::INFINITY, |d| d as f32);
                    truths.push_back((v.header().sequence, gt.to_vec(), wall_m));
                    while truths.len() > 8 {
                        truths.pop_front();
                    }
                }
            }
            let Some(map) = depth.next(Duration::from_millis(5))? else {
                continue;
            };
            let received = monotonic_nanos();
            let view = DepthView::new(map.user_header(), map.payload())?;
            let seq = view.header().source_sequence;
            while let Some(scan) = scans.try_next()? {
                let n = scan.band_count as usize;
                let (nearest, evidence) = scan.nearest_m[..n]
                    .iter()
                    .zip(&scan.evidence_nanos)
                    .filter(|(d, _)| **d > 0.0)
                    .fold(
                        (f32::INFINITY, 0),
                        |(m, e), (&d, &de)| {
                            if d < m {
                                (d, de)
                            } else {
                                (m, e)
                            }
                        },
                    );
                seen.evidence.push(evidence);
                // A scan belongs to the map of its stack (sent just before it).
                let oldest = if scan.source_sequence == seq {
                    view.header().sweep_start_nanos
                } else {
                    0
                };
                seen.scans.push((received, nearest, oldest));
            }
            if let Some((_, gt, wall_m)) = truths.iter().find(|(s, ..)| *s == seq) {
                let (gt, wall_m) = (gt.clone(), *wall_m);
                add_errors(&mut seen, view.depth_m(), &gt, wall_m);
            }
            if seen.maps == 0 {
                seen.first_map_nanos = received;
            }
            seen.maps += 1;
            seen.last_map_nanos = received;
        }
        Ok(seen)
    })
}

/// One configuration's results.
struct ModeResult {
    ttd_ms: Vec<f64>,
    /// At each detection: how old the detecting band's evidence was.
    age_ms: Vec<f64>,
    /// Per approach: the first report of ≤ 1.2 m relative to the crossing.
    lead_ms: Vec<f64>,
    missed: usize,
    /// Scans reporting ≤ 1.2 m while the box was beyond 2 m, and all such scans.
    early: usize,
    judged: usize,
    box_abs_rel: f64,
    wall_abs_rel: f64,
    rate_hz: f64,
    compute_ms: String,
    dropped: String,
}

fn stat(stats: &serde_json::Value, key: &str) -> String {
    stats
        .get(key)
        .map_or_else(|| format!("? (no {key} in {stats})"), ToString::to_string)
}

/// Seconds as nanoseconds.
fn nanos(s: f64) -> u64 {
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "positive spans of a few minutes"
    )]
    let n = (s * 1e9) as u64;
    n
}

/// One configuration of the sweep.
struct Setup {
    /// `sweep.mode`.
    mode: &'static str,
    /// `sweep.slices`.
    slices: u32,
    /// `sweep.settle-frames`, and the simulated lens's own settle frames.
    settle_frames: u32,
    /// `sweep.plan = "depth-of-field"` over this range (m); `None`: even in control.
    depth_of_field_m: Option<(f64, f64)>,
}

impl Setup {
    fn name(&self) -> String {
        let plan = self.depth_of_field_m.map_or_else(
            || "even control 0.3–5 m".to_owned(),
            |(n, f)| format!("depth of field {n}–{f} m"),
        );
        format!(
            "{} · {} slices · {} settle · {plan}",
            self.mode, self.slices, self.settle_frames
        )
    }

    fn toml(&self) -> String {
        let plan = self.depth_of_field_m.map_or_else(String::new, |(n, f)| {
            format!("plan = \"depth-of-field\"\nnear-m = {n}\nfar-m = {f}\n")
        });
        format!(
            "[camera]\nfps = {FPS}\n\n[sweep]\nslices = {}\nsettle-frames = {}\nmode = \"{}\"\n{plan}\n\
             [depth-sensor]\nbackend = \"none\"\n\n[sim]\nseed = {SEED}\nscene = \"scenario\"\n\
             lens-settle-frames = {}\nscenario = \"{}\"\n",
            self.slices,
            self.settle_frames,
            self.mode,
            self.settle_frames,
            scenario_path().display()
        )
    }
}

/// Runs the pipeline as `setup` says for `until_s` of scene time; what the watcher saw and
/// focus-dff's statistics at the end.
fn run_pipeline(setup: &Setup, until_s: f64) -> Result<(Seen, serde_json::Value)> {
    let env = TestEnv::new(&format!("ttd-{}", setup.mode));
    let cfg = env.dir.join("focusd.toml");
    std::fs::write(&cfg, setup.toml())?;
    let cfg_arg = cfg.display().to_string();
    let release = |name: &str| repo().join("target/release").join(name);
    let daemon = [
        "run",
        "--config",
        &cfg_arg,
        "--prefix",
        &env.prefix,
        "--camera",
        "sim",
    ];
    let common = [
        "--config",
        cfg_arg.as_str(),
        "--prefix",
        env.prefix.as_str(),
    ];
    let mut procs: Vec<Proc> = vec![
        env.spawn_program(&release("focusd"), "focusd", &daemon),
        env.spawn_program(&release("focus-dff"), "dff", &common),
    ];
    let stop = Arc::new(AtomicBool::new(false));
    let watcher = watch(env.config(), stop.clone());
    let started = Instant::now();
    // The frame grid starts when the daemon opens the camera, within seconds of now.
    let wall = Duration::from_secs_f64(until_s + 8.0);
    while started.elapsed() < wall {
        if procs
            .iter_mut()
            .any(|p| p.wait_timeout(Duration::from_millis(1)).is_some())
        {
            bail!(
                "a process exited early:\n{}",
                procs
                    .iter()
                    .map(Proc::log_text)
                    .collect::<Vec<_>>()
                    .join("\n---\n")
            );
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    let dff_stats = env.stats("focus-dff");
    stop.store(true, Ordering::Relaxed);
    let seen = watcher
        .join()
        .map_err(|_| anyhow::anyhow!("the watcher panicked"))??;
    for p in procs.iter_mut().rev() {
        p.terminate_cleanly(Duration::from_secs(20));
    }
    Ok((seen, dff_stats))
}

fn run(setup: &Setup, approaches: usize) -> Result<ModeResult> {
    let scenario = Scenario::load(&scenario_path(), SEED)?;
    let repeat = scenario.repeat_every_s().context("the scenario repeats")?;
    let until_s = repeat * f64::from(u32::try_from(approaches)?);
    let (seen, dff_stats) = run_pipeline(setup, until_s)?;
    let epoch = seen.epoch_nanos.context("no stack arrived")?;
    let (first_scan, last_scan) = (
        seen.scans.first().map_or(u64::MAX, |s| s.0),
        seen.scans.last().map_or(0, |s| s.0),
    );
    let (mut ttd_ms, mut age_ms, mut lead_ms) = (Vec::new(), Vec::new(), Vec::new());
    let (mut missed, mut early, mut judged) = (0, 0, 0);
    for (k, t) in (0u32..).zip(scenario.crossings_s(0, CROSS_M, until_s)) {
        let cross = epoch + nanos(t);
        // Only the part of the run the scans cover (focus-dff settles in for 2 s).
        if cross > last_scan || cross < first_scan.saturating_add(nanos(2.0)) {
            continue;
        }
        // The approach ends when the next repetition puts the box back at 3 m.
        let reset = epoch + nanos(repeat * f64::from(k + 1));
        match seen
            .scans
            .iter()
            .zip(&seen.evidence)
            .find(|((at, d, _), _)| *at >= cross && *at < reset && *d <= DETECT_M)
        {
            #[expect(clippy::cast_precision_loss, reason = "milliseconds")]
            Some(((at, _, _), &evidence)) => {
                ttd_ms.push((at - cross) as f64 / 1e6);
                age_ms.push(at.saturating_sub(evidence) as f64 / 1e6);
            }
            None => missed += 1,
        }
        // The first report of ≤ 1.2 m of this approach, relative to the crossing (negative:
        // before it), from stacks entirely after the reset.
        if let Some((at, _, _)) = seen.scans.iter().find(|(at, d, oldest)| {
            *oldest >= epoch + nanos(repeat * f64::from(k)) && *at < reset && *d <= DETECT_M
        }) {
            #[expect(clippy::cast_precision_loss, reason = "milliseconds")]
            lead_ms.push((*at as f64 - cross as f64) / 1e6);
        }
        // A report of ≤ 1.2 m from a stack whose every frame came after the box went back to
        // 3 m, while it was still beyond 2.0 m (two seconds before the crossing at 0.5 m/s),
        // is a false alarm. (Stacks straddling the reset rightly still see the last
        // approach's box at 0.5 m.)
        let (from, far_until) = (epoch + nanos(repeat * f64::from(k)), cross - nanos(2.0));
        early += seen
            .scans
            .iter()
            .filter(|(at, d, oldest)| *oldest >= from && *at < far_until && *d <= DETECT_M)
            .count();
        judged += seen
            .scans
            .iter()
            .filter(|(at, _, oldest)| *oldest >= from && *at < far_until)
            .count();
    }
    #[expect(clippy::cast_precision_loss, reason = "counts")]
    let mean = |(s, n): (f64, u64)| if n == 0 { f64::NAN } else { s / n as f64 };
    #[expect(clippy::cast_precision_loss, reason = "counts and nanoseconds")]
    let rate_hz = (seen.maps.saturating_sub(1)) as f64
        / ((seen.last_map_nanos - seen.first_map_nanos).max(1) as f64 / 1e9);
    Ok(ModeResult {
        ttd_ms,
        age_ms,
        lead_ms,
        missed,
        early,
        judged,
        box_abs_rel: mean(seen.box_err),
        wall_abs_rel: mean(seen.wall_err),
        rate_hz,
        compute_ms: stat(&dff_stats, "compute_ms"),
        dropped: stat(&dff_stats, "stacks_missed"),
    })
}

fn main() -> ExitCode {
    match bench() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("time_to_detect bench: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn bench() -> Result<()> {
    for b in ["focusd", "focus-dff"] {
        if !repo().join("target/release").join(b).exists() {
            bail!("target/release/{b} is missing: run `cargo build --release --bins` first");
        }
    }
    let approaches = std::env::var("FOCUSD_TTD_APPROACHES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(20);
    // The baseline and the fast path, then the trade-offs (FOCUSD_TTD_TRADEOFFS=1).
    let mut setups = vec![
        Setup {
            mode: "sweep",
            slices: 16,
            settle_frames: 1,
            depth_of_field_m: None,
        },
        Setup {
            mode: "rolling",
            slices: 16,
            settle_frames: 1,
            depth_of_field_m: None,
        },
    ];
    if std::env::var_os("FOCUSD_TTD_TRADEOFFS").is_some() {
        for (slices, settle_frames, dof) in [
            (16, 0, None),
            (8, 0, None),
            (8, 0, Some((0.3, 2.0))),
            (12, 0, Some((0.3, 2.0))),
        ] {
            setups.push(Setup {
                mode: "rolling",
                slices,
                settle_frames,
                depth_of_field_m: dof,
            });
        }
    }
    println!(
        "| sweep (30 fps; lens settle = sweep settle) | approaches | time-to-detect median ms | worst ms | missed | false alarms / scans (box beyond 2 m) | evidence age at detection, median ms | first ≤ 1.2 m report − crossing, median ms | AbsRel box | AbsRel wall | depth maps/s | focus-dff compute ms | stacks missed |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    let mut results = Vec::new();
    for setup in &setups {
        let mut r = run(setup, approaches)?;
        println!(
            "| {} | {} | {:.0} | {:.0} | {} | {} / {} | {:.0} | {:.0} | {:.3} | {:.3} | {:.1} | {} | {} |",
            setup.name(),
            r.ttd_ms.len(),
            quantile(&mut r.ttd_ms, 0.5),
            quantile(&mut r.ttd_ms, 1.0),
            r.missed,
            r.early,
            r.judged,
            quantile(&mut r.age_ms, 0.5),
            quantile(&mut r.lead_ms, 0.5),
            r.box_abs_rel,
            r.wall_abs_rel,
            r.rate_hz,
            r.compute_ms,
            r.dropped
        );
        results.push(r);
    }
    let (base, fast) = (
        quantile(&mut results[0].ttd_ms, 0.5),
        quantile(&mut results[1].ttd_ms, 0.5),
    );
    println!(
        "\nrolling / sweep median time-to-detect: {:.2} (goal ≤ 0.4; and ≤ 300 ms)",
        fast / base
    );
    Ok(())
}
