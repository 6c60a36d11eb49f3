//! `focusctl demo`: the quick start. Starts `focusd` on the simulator (and every depth
//! consumer installed beside it: `focus-dff`, and `focus-infer` when ONNX Runtime and the model
//! are found) under a private prefix, prints live rates and drops and, side by side, each
//! consumer's depth error against ground truth and latency, and writes a contact sheet, the
//! ground truth and each consumer's depth picture.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::Context;

use crate::children::{sibling, spawn, spawn_with_env};
use focusd_core::config::{Config, LensPreset};
use focusd_core::depthmap::score;
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{DepthSubscriber, Next, StackSubscriber};
use focusd_record::files::{create_private_dir, save_png_private};
use focusd_record::pictures::depth_picture;
use focusd_record::Record;
use focusd_shm_schema::{DepthView, ServiceNames, StatsMessage};

#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// How long to run, seconds.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Where to write the pictures.
    #[arg(long, short, default_value = "out")]
    out: PathBuf,
    /// Focus positions per stack.
    #[arg(long, default_value_t = 16)]
    slices: usize,
    /// Lens preset: dslr (shallow depth of field) or c920 (the paper's webcam).
    #[arg(long, value_enum, default_value = "dslr")]
    preset: LensPreset,
}

#[expect(
    clippy::too_many_lines,
    reason = "a linear script: start, watch, write, stop"
)]
pub fn run(base: &Config, config_path: Option<&Path>, args: &DemoArgs) -> Result<(), Failure> {
    let seconds = crate::seconds("--seconds", args.seconds)?.as_secs_f64();
    create_private_dir(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))
        .or_exit(Exit::Runtime)?;
    let prefix = format!("demo-{}", std::process::id());
    let mut cfg = base.clone();
    cfg.publish.prefix.clone_from(&prefix);
    let mut common = vec!["--prefix".to_owned(), prefix.clone()];
    if let Some(p) = config_path {
        common.extend(["--config".to_owned(), p.display().to_string()]);
    }
    let mut daemon_args = vec!["run".to_owned()];
    daemon_args.extend(common.iter().cloned());
    daemon_args.extend([
        "--camera".to_owned(),
        "sim".to_owned(),
        "--slices".to_owned(),
        args.slices.to_string(),
        "--preset".to_owned(),
        args.preset.name().to_owned(),
    ]);
    let daemon =
        spawn("focusd", &daemon_args, &args.out.join("focusd.log")).or_exit(Exit::Runtime)?;
    let dff = if sibling("focus-dff").is_some() {
        Some(spawn("focus-dff", &common, &args.out.join("focus-dff.log")).or_exit(Exit::Runtime)?)
    } else {
        println!("focus-dff is not built: running without live depth");
        None
    };
    let mut infer = Infer::start(&cfg, &common, &args.out)?;

    let node = process::node(&format!("focusctl-demo-{}", std::process::id()), &cfg)?;
    let names = ServiceNames::new(&prefix).or_exit(Exit::Config)?;
    let mut stacks = StackSubscriber::new(&names, 2);
    let mut depth_sub: Option<DepthSubscriber> = None;
    let start = Instant::now();
    let mut last_print = Instant::now();
    let mut wrote_stack = false;
    let mut last_depth: Option<(f64, f64, u64)> = None;
    let mut truth: Option<Vec<f32>> = None;
    let (mut received_at_print, mut depth_count) = (0u64, 0u64);
    println!(
        "demo on prefix {prefix} for {} s; pictures go to {}",
        seconds,
        args.out.display()
    );
    while start.elapsed().as_secs_f64() < seconds {
        match stacks.next(&node, Duration::from_millis(100)) {
            Ok(Next::Stack(s)) => {
                let view = s.view();
                if truth.is_none() {
                    truth = view.ground_truth_m().map(<[f32]>::to_vec);
                }
                if !wrote_stack || s.header().sequence % 5 == 0 {
                    Record::from_stack(&view, "focusctl demo")
                        .and_then(|r| r.write(&args.out.join("stack")))
                        .context("cannot write the stack record")
                        .or_exit(Exit::Runtime)?;
                    std::fs::copy(
                        args.out.join("stack/contact_sheet.png"),
                        args.out.join("contact-sheet.png"),
                    )
                    .context("cannot copy the contact sheet")
                    .or_exit(Exit::Runtime)?;
                    wrote_stack = true;
                }
            }
            Ok(Next::Idle) => {}
            Err(_) => break,
        }
        if dff.is_some() && depth_sub.is_none() {
            depth_sub = DepthSubscriber::open(&node, &names, "dff").ok();
        }
        if let Some(ds) = &depth_sub {
            while let Ok(Some(sample)) = ds.next(Duration::ZERO) {
                let Ok(view) = DepthView::new(sample.user_header(), sample.payload()) else {
                    continue;
                };
                depth_count += 1;
                let h = view.header();
                if let Some(t) = &truth {
                    let s = score(
                        view.depth_m(),
                        Some(view.confidence()),
                        cfg.dff.min_confidence,
                        t,
                    );
                    let (absrel, cov) = (s.abs_rel, s.coverage);
                    let latency_ms =
                        h.published_nanos.saturating_sub(h.stack_sent_nanos) / 1_000_000;
                    last_depth = Some((absrel, cov, latency_ms));
                }
                save_png_private(
                    &depth_picture(view.depth_m(), h.width, h.height, Some((0.4, 4.5))),
                    &args.out.join("depth.png"),
                )
                .context("cannot write depth.png")
                .or_exit(Exit::Runtime)?;
            }
        }
        if last_print.elapsed() >= Duration::from_secs(1) {
            let c = stacks.counters();
            #[expect(clippy::cast_precision_loss, reason = "counts")]
            let rate = (c.received - received_at_print) as f64 / last_print.elapsed().as_secs_f64();
            received_at_print = c.received;
            let mut line = format!(
                "t={:5.1}s stacks={} rate={rate:.2}/s missed={} malformed={} daemon_restarts={}",
                start.elapsed().as_secs_f64(),
                c.received,
                c.missed,
                c.malformed,
                c.publisher_restarts
            );
            if let Some((absrel, cov, lat)) = last_depth {
                let _ = write!(
                    line,
                    " | dff maps={depth_count} AbsRel={absrel:.3} coverage={:.0}% latency={lat}ms",
                    cov * 100.0
                );
            }
            infer.poll(&node, &names, &cfg, &mut line, &args.out)?;
            println!("{line}");
            last_print = Instant::now();
        }
    }
    drop(infer);
    drop(dff);
    drop(daemon);
    let c = stacks.counters();
    println!(
        "received {} stacks, missed {}, malformed {}; wrote {}",
        c.received,
        c.missed,
        c.malformed,
        args.out.join("contact-sheet.png").display()
    );
    if c.received == 0 {
        return Err(Failure::new(
            Exit::Runtime,
            anyhow::anyhow!(
                "no stack arrived; see {}",
                args.out.join("focusd.log").display()
            ),
        ));
    }
    Ok(())
}

/// The ONNX Runtime library of the newest training venv `bash .ci/setup training` made (in
/// `$FOCUSD_VENV_CACHE`, default `/var/cache/focusd/venvs`), if any.
fn training_venv_library() -> Option<PathBuf> {
    let cache = std::env::var_os("FOCUSD_VENV_CACHE")
        .map_or_else(|| PathBuf::from("/var/cache/focusd/venvs"), PathBuf::from);
    let dirs = |p: &Path| -> Vec<PathBuf> {
        std::fs::read_dir(p)
            .map(|d| d.flatten().map(|e| e.path()).collect())
            .unwrap_or_default()
    };
    let named = |p: &Path, prefix: &str| {
        p.file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with(prefix))
    };
    dirs(&cache)
        .into_iter()
        .filter(|v| named(v, "training-"))
        .flat_map(|v| dirs(&v.join("lib")))
        .filter(|p| named(p, "python3"))
        .map(|p| p.join("site-packages/onnxruntime/capi/libonnxruntime.so.1.31.1"))
        .filter(|l| l.is_file())
        .max_by_key(|l| std::fs::metadata(l).and_then(|m| m.modified()).ok())
}

/// `focus-infer` beside `focus-dff`: started when it is built and its model is found; its
/// error and latency come from its own statistics (it scores each map against the stacks'
/// ground truth where the depth sensor it learnt from sees), its picture from its depth
/// service.
struct Infer {
    child: Option<crate::children::ChildGuard>,
    log: PathBuf,
    depth: Option<DepthSubscriber>,
    stats: Option<iceoryx2::port::subscriber::Subscriber<focusd_node::ipc::Ipc, StatsMessage, ()>>,
    latest: Option<StatsMessage>,
    said_why: bool,
}

impl Infer {
    fn start(cfg: &Config, common: &[String], out: &Path) -> Result<Self, Failure> {
        let log = out.join("focus-infer.log");
        let mut me = Self {
            child: None,
            log: log.clone(),
            depth: None,
            stats: None,
            latest: None,
            said_why: false,
        };
        if sibling("focus-infer").is_none() {
            println!("focus-infer is not built: running without the network's depth");
            return Ok(me);
        }
        // A source checkout runs the committed default model when none is installed.
        let mut args = common.to_vec();
        let checkout = Path::new("training/models/focus-volume.onnx");
        if !cfg.infer.model.exists() && checkout.exists() {
            args.extend(["--model".to_owned(), checkout.display().to_string()]);
        }
        // Where none is configured, the ONNX Runtime of the training venv, if the tests' set-up
        // made one.
        let library = (cfg.infer.onnxruntime.is_none()
            && std::env::var_os("ORT_DYLIB_PATH").is_none())
        .then(training_venv_library)
        .flatten();
        let mut env = Vec::new();
        if let Some(l) = &library {
            println!(
                "ONNX Runtime for focus-infer: {} (the training venv's)",
                l.display()
            );
            env.push(("ORT_DYLIB_PATH", l.as_path()));
        }
        me.child = Some(spawn_with_env("focus-infer", &args, &env, &log).or_exit(Exit::Runtime)?);
        Ok(me)
    }

    /// Appends the network's figures to `line` (or, once, why it is not running).
    fn poll(
        &mut self,
        node: &focusd_node::ipc::IpcNode,
        names: &ServiceNames,
        cfg: &Config,
        line: &mut String,
        out: &Path,
    ) -> Result<(), Failure> {
        let Some(child) = self.child.as_mut() else {
            return Ok(());
        };
        if child.try_wait().or_exit(Exit::Runtime)?.is_some() {
            if !self.said_why {
                let text = std::fs::read_to_string(&self.log).unwrap_or_default();
                let why = text
                    .lines()
                    .rev()
                    .find(|l| l.contains("ERROR"))
                    .unwrap_or("see its log");
                println!("focus-infer stopped ({}): {why}", self.log.display());
                self.said_why = true;
            }
            return Ok(());
        }
        if self.depth.is_none() {
            self.depth = DepthSubscriber::open(node, names, "onnx").ok();
        }
        if self.stats.is_none() {
            let service = format!("{}/stats/focus-infer", cfg.publish.prefix);
            self.stats = focusd_node::ipc::service_name(&service)
                .ok()
                .and_then(|n| {
                    node.service_builder(&n)
                        .publish_subscribe::<StatsMessage>()
                        .open()
                        .ok()
                })
                .and_then(|svc| svc.subscriber_builder().create().ok());
        }
        if let Some(ds) = &self.depth {
            let mut last = None;
            while let Ok(Some(sample)) = ds.next(Duration::ZERO) {
                last = Some(sample);
            }
            if let Some(sample) = last {
                if let Ok(view) = DepthView::new(sample.user_header(), sample.payload()) {
                    let h = view.header();
                    save_png_private(
                        &depth_picture(view.depth_m(), h.width, h.height, Some((0.4, 4.5))),
                        &out.join("depth-onnx.png"),
                    )
                    .context("cannot write depth-onnx.png")
                    .or_exit(Exit::Runtime)?;
                }
            }
        }
        if let Some(sub) = &self.stats {
            while let Ok(Some(m)) = sub.receive() {
                if m.is_valid() {
                    self.latest = Some(*m);
                }
            }
        }
        if let Some(m) = &self.latest {
            let get = |k: &str| m.get(k).unwrap_or(f64::NAN);
            let _ = write!(
                line,
                " | onnx maps={} AbsRel={:.3} latency={:.0}ms (inference {:.0}ms)",
                get("stacks_processed"),
                get("gt_abs_rel"),
                get("latency_ms"),
                get("infer_ms")
            );
        }
        Ok(())
    }
}
