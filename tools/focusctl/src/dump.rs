//! `focusctl dump`: one stack to a stack record on disk (see `focusd_record`).

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use focusd_core::config::Config;
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::{Next, StackSubscriber};
use focusd_record::Record;
use focusd_shm_schema::ServiceNames;

/// Receives one stack and writes the webcam intrinsics it carries as a ROS `camera_info`
/// YAML file at `out` (standard output without one).
///
/// # Errors
/// [`Exit::Device`] when no stack arrives within `timeout_s`, [`Exit::Runtime`] when the
/// stacks carry no intrinsics or the file cannot be written.
pub fn camera_info(
    cfg: &Config,
    out: Option<&Path>,
    name: &str,
    timeout_s: f64,
) -> Result<(), Failure> {
    let timeout = crate::seconds("--timeout", timeout_s)?;
    let node = process::node(&format!("focusctl-{}", std::process::id()), cfg)?;
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    let mut sub = StackSubscriber::new(&names, 1);
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Next::Stack(s) = sub
            .next(&node, Duration::from_millis(200))
            .or_exit(Exit::Runtime)?
        {
            let k = s
                .view()
                .intrinsics()
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "the stacks carry no webcam intrinsics (FLAG_INTRINSICS): calibrate the \
                         webcam and set [camera.intrinsics] or camera.intrinsics-file"
                    )
                })
                .or_exit(Exit::Runtime)?;
            let text = focusd_core::config::camera_info::to_yaml(&k, name);
            match out {
                Some(path) => {
                    std::fs::write(path, text)
                        .with_context(|| format!("cannot write {}", path.display()))
                        .or_exit(Exit::Runtime)?;
                    println!(
                        "wrote the {}×{} intrinsics of stack {} to {}",
                        k.width,
                        k.height,
                        s.header().sequence,
                        path.display()
                    );
                }
                None => print!("{text}"),
            }
            return Ok(());
        }
    }
    Err(Failure::new(
        Exit::Device,
        anyhow::anyhow!(
            "no stack on prefix {:?} within {timeout_s} s (is focusd running? `focusctl status`)",
            cfg.publish.prefix
        ),
    ))
}

/// Receives one stack and writes it as a record in `out`.
///
/// # Errors
/// [`Exit::Device`] when no stack arrives within `timeout_s`, else what failed.
pub fn run(cfg: &Config, out: &Path, timeout_s: f64) -> Result<(), Failure> {
    let timeout = crate::seconds("--timeout", timeout_s)?;
    // Refused before waiting for a stack, not after.
    focusd_record::files::check_output_dir(out)
        .map_err(|e| anyhow::anyhow!("--out {} {e}", out.display()))
        .or_exit(Exit::Config)?;
    let node = process::node(&format!("focusctl-{}", std::process::id()), cfg)?;
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    let mut sub = StackSubscriber::new(&names, 1);
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Next::Stack(s) = sub
            .next(&node, Duration::from_millis(200))
            .or_exit(Exit::Runtime)?
        {
            let view = s.view();
            Record::from_stack(&view, "focusctl dump")
                .and_then(|r| r.write(out))
                .with_context(|| format!("cannot write the stack to {}", out.display()))
                .or_exit(Exit::Runtime)?;
            println!(
                "wrote stack {} ({} slices, {}x{}) to {}",
                view.header().sequence,
                view.len(),
                view.header().width,
                view.header().height,
                out.display()
            );
            return Ok(());
        }
    }
    let why = sub.not_connected_because().map_or_else(
        || {
            "the stack service exists but sent nothing (is the daemon stalled? `focusctl status`)"
                .to_owned()
        },
        str::to_owned,
    );
    Err(Failure::new(
        Exit::Device,
        anyhow::anyhow!(
            "no stack on prefix {:?} within {timeout_s} s: {why}",
            cfg.publish.prefix
        ),
    ))
}
