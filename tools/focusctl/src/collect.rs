//! `focusctl collect`: the dataset recipe in one command. The simulator daemon (as fast as it
//! renders) → `focus-register` → `focus-dataset`, for N captures of distinct seeded scenes,
//! with a progress line.
//!
//! Each capture is one daemon run on one scene seed: the daemon starts with `--seed S`, and
//! once a sample of *that* run has come through `focus-register` (its sweep began after the
//! daemon started), `focus-dataset --capture seed-S --max-samples M` writes M samples and
//! exits, finishing and listing its shard; then the daemon stops and the next seed begins.
//! Capture ids are `seed-S-NNN`, so the train/test split (by capture) never puts one scene on
//! both sides.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context};
use focusd_core::clock::monotonic_nanos;
use focusd_core::config::{Config, FrameSize, LensPreset};
use focusd_node::ipc::IpcNode;
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::SampleSubscriber;
use focusd_shm_schema::{SampleView, ServiceNames};

use crate::children::{spawn, ChildGuard};
use crate::status::{collect_from, Report};

#[derive(Debug, clap::Args)]
pub struct CollectArgs {
    /// The dataset directory (created owner-only; an existing one is added to).
    #[arg(long, short)]
    dir: PathBuf,
    /// Captures: distinct scenes, one per seed.
    #[arg(long, default_value_t = 10)]
    captures: u64,
    /// Samples written per capture.
    #[arg(long, default_value_t = 20)]
    samples: u64,
    /// The first scene seed; capture i renders seed + i.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Focus positions per stack.
    #[arg(long, default_value_t = 16)]
    slices: usize,
    /// Lens preset of the simulated webcam.
    #[arg(long, value_enum, default_value = "dslr")]
    preset: LensPreset,
    /// Webcam frame size, e.g. 640x480 (default: the configuration's).
    #[arg(long)]
    size: Option<FrameSize>,
    /// Give up on a capture that has not written its samples after this many seconds.
    #[arg(long, default_value_t = 600.0)]
    capture_timeout: f64,
}

/// What one capture wrote, from `focus-dataset`'s statistics.
#[derive(Debug, Default, Clone, Copy)]
struct Written {
    samples: f64,
    missing: f64,
    refused: f64,
}

fn latest(node: &IpcNode, service: &str) -> Option<Written> {
    let reports = collect_from(node, &[service.to_owned()], Duration::from_millis(300)).ok()?;
    match reports.get(service)? {
        Report::Message(m) => {
            let mut w = Written::default();
            for (k, v) in m.entries() {
                match k.as_str() {
                    "samples_written" => w.samples = v,
                    "samples_missing" => w.missing = v,
                    "samples_refused" => w.refused = v,
                    _ => {}
                }
            }
            Some(w)
        }
        _ => None,
    }
}

/// What `manifest.json` in `dir` lists for the captures named `seed-{seed}-*`: samples in
/// listed shards and samples recorded missing (zeros where there is no manifest yet).
fn on_disk(dir: &Path, seed: u64) -> Result<Written, Failure> {
    let path = dir.join("manifest.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Written::default()),
        Err(e) => {
            return Err(Failure::new(
                Exit::Runtime,
                anyhow!("cannot read {}: {e}", path.display()),
            ))
        }
    };
    let m: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| {
            format!(
                "{} is not JSON; is this a focus-dataset directory?",
                path.display()
            )
        })
        .or_exit(Exit::Config)?;
    let ours = |c: &serde_json::Value| {
        c.as_str()
            .is_some_and(|c| c.starts_with(&format!("seed-{seed}-")))
    };
    let mut w = Written::default();
    for s in m["shards"].as_array().into_iter().flatten() {
        if s["captures"].as_array().into_iter().flatten().any(ours) {
            w.samples += s["samples"].as_f64().unwrap_or(0.0);
        }
    }
    for g in m["gaps"].as_array().into_iter().flatten() {
        if ours(&g["capture"]) {
            w.missing += g["missing"].as_f64().unwrap_or(0.0);
        }
    }
    Ok(w)
}

/// Waits for a sample whose sweep began after `since_nanos` (so from the daemon run just
/// started), or fails with where to look.
fn wait_for_fresh_sample(
    node: &IpcNode,
    names: &ServiceNames,
    since_nanos: u64,
    timeout: Duration,
    logs: &Path,
) -> Result<(), Failure> {
    let deadline = Instant::now() + timeout;
    let mut sub: Option<SampleSubscriber> = None;
    while Instant::now() < deadline {
        if sub.is_none() {
            sub = SampleSubscriber::open(node, names).ok();
        }
        if let Some(s) = &sub {
            while let Ok(Some(sample)) = s.next(Duration::from_millis(100)) {
                if let Ok(v) = SampleView::new(sample.user_header(), sample.payload()) {
                    if v.header().sweep_start_nanos > since_nanos {
                        return Ok(());
                    }
                }
            }
        } else if focusd_node::ipc::wait(node, Duration::from_millis(200)).is_err() {
            break;
        }
    }
    Err(Failure::new(
        Exit::Runtime,
        anyhow!(
            "no sample came through focus-register within {} s; see the logs in {}",
            timeout.as_secs(),
            logs.display()
        ),
    ))
}

#[expect(
    clippy::too_many_lines,
    reason = "a linear script: start, per capture run and watch, stop"
)]
pub fn run(base: &Config, config_path: Option<&Path>, args: &CollectArgs) -> Result<(), Failure> {
    let timeout = crate::seconds("--capture-timeout", args.capture_timeout)?;
    if args.captures == 0 || args.samples == 0 {
        return Err(Failure::new(
            Exit::Config,
            anyhow!("--captures and --samples must be at least 1"),
        ));
    }
    for seed in args.seed..args.seed + args.captures {
        if on_disk(&args.dir, seed)?.samples > 0.0 {
            return Err(Failure::new(
                Exit::Config,
                anyhow!(
                    "{} already holds scene seed {seed}: a second capture of the same scene \
                     could land on the other side of the train/test split; give a --seed past \
                     the seeds already collected",
                    args.dir.display()
                ),
            ));
        }
    }
    let logs = PathBuf::from(format!("{}-logs", args.dir.display()));
    focusd_record::files::create_private_dir(&logs)
        .with_context(|| format!("cannot create {}", logs.display()))
        .or_exit(Exit::Runtime)?;
    let prefix = format!("collect-{}", std::process::id());
    let mut cfg = base.clone();
    cfg.publish.prefix.clone_from(&prefix);
    let mut common = vec!["--prefix".to_owned(), prefix.clone()];
    if let Some(p) = config_path {
        common.extend(["--config".to_owned(), p.display().to_string()]);
    }
    let node = process::node(&format!("focusctl-collect-{}", std::process::id()), &cfg)?;
    let names = ServiceNames::new(&prefix).or_exit(Exit::Config)?;
    let stats_service = format!("{prefix}/stats/focus-dataset");
    let dir = args.dir.display().to_string();
    let started = Instant::now();
    let mut register: Option<ChildGuard> = None;
    let mut total = Written::default();
    println!(
        "collecting {} captures x {} samples into {} (logs in {})",
        args.captures,
        args.samples,
        args.dir.display(),
        logs.display()
    );
    for i in 0..args.captures {
        let seed = args.seed + i;
        let mut daemon_args = vec!["run".to_owned()];
        daemon_args.extend(common.iter().cloned());
        daemon_args.extend(
            [
                "--camera",
                "sim",
                "--depth-sensor",
                "sim",
                "--realtime",
                "false",
                "--slices",
                &args.slices.to_string(),
                "--preset",
                args.preset.name(),
                "--seed",
                &seed.to_string(),
            ]
            .map(str::to_owned),
        );
        if let Some(s) = args.size {
            daemon_args.extend(["--size".to_owned(), format!("{}x{}", s.width, s.height)]);
        }
        let since = monotonic_nanos();
        let daemon = spawn(
            "focusd",
            &daemon_args,
            &logs.join(format!("focusd-{seed}.log")),
        )
        .or_exit(Exit::Runtime)?;
        if register.is_none() {
            register = Some(
                spawn("focus-register", &common, &logs.join("focus-register.log"))
                    .or_exit(Exit::Runtime)?,
            );
        }
        wait_for_fresh_sample(&node, &names, since, timeout, &logs)?;
        let mut ds_args = common.clone();
        ds_args.extend(
            [
                "--dir",
                &dir,
                "--capture",
                &format!("seed-{seed}"),
                "--max-samples",
                &args.samples.to_string(),
            ]
            .map(str::to_owned),
        );
        let mut writer = spawn(
            "focus-dataset",
            &ds_args,
            &logs.join(format!("focus-dataset-{seed}.log")),
        )
        .or_exit(Exit::Runtime)?;
        let capture_start = Instant::now();
        let mut now = Written::default();
        let status = loop {
            if let Some(status) = writer.try_wait().or_exit(Exit::Runtime)? {
                break status;
            }
            if capture_start.elapsed() > timeout {
                return Err(Failure::new(
                    Exit::Runtime,
                    anyhow!(
                        "capture {} (seed {seed}) wrote {} of {} samples in {} s; see {}",
                        i + 1,
                        now.samples,
                        args.samples,
                        timeout.as_secs(),
                        logs.display()
                    ),
                ));
            }
            if let Some(w) = latest(&node, &stats_service) {
                now = w;
            }
            #[expect(clippy::cast_precision_loss, reason = "counts")]
            let done = (total.samples + now.samples) / (args.samples * args.captures) as f64;
            let elapsed = started.elapsed().as_secs_f64();
            let rate = (total.samples + now.samples) / elapsed.max(1e-3);
            println!(
                "capture {}/{} seed {seed}: {}/{} samples | total {} written, {} stacks without \
                 a sample, {} refused | {rate:.2} samples/s, {:.0}% in {elapsed:.0} s",
                i + 1,
                args.captures,
                now.samples,
                args.samples,
                total.samples + now.samples,
                total.missing + now.missing,
                total.refused + now.refused,
                done * 100.0
            );
            std::thread::sleep(Duration::from_millis(700));
        };
        if !status.success() {
            return Err(Failure::new(
                Exit::Runtime,
                anyhow!(
                    "focus-dataset stopped with {status} during capture {} (seed {seed}); see {}",
                    i + 1,
                    logs.join(format!("focus-dataset-{seed}.log")).display()
                ),
            ));
        }
        let listed = on_disk(&args.dir, seed)?;
        #[expect(clippy::cast_precision_loss, reason = "counts")]
        if listed.samples < args.samples as f64 {
            return Err(Failure::new(
                Exit::Runtime,
                anyhow!(
                    "focus-dataset exited after capture {} (seed {seed}) but manifest.json lists \
                     {} of its {} samples; see {}",
                    i + 1,
                    listed.samples,
                    args.samples,
                    logs.display()
                ),
            ));
        }
        total.samples += listed.samples;
        total.missing += listed.missing;
        total.refused += now.refused;
        drop(daemon);
    }
    drop(register);
    println!(
        "collected {} captures, {} samples in {:.0} s into {}; {} stacks between them got no \
         sample (skipped by focus-register while it was busy, or lost on the way: the gaps in \
         manifest.json), {} samples refused; manifest.json lists the shards and the split",
        args.captures,
        total.samples,
        started.elapsed().as_secs_f64(),
        args.dir.display(),
        total.missing,
        total.refused,
    );
    Ok(())
}
