//! What the guest programs share: result lines, running the real binaries, reading the
//! daemon's statistics.
//!
//! The guest programs are `focusd-vivid-check` (the backend and the daemon on vivid) and
//! `focusd-uvc-check` (the emulated UVC camera through `uvcvideo`).

use std::path::Path;
use std::process::{Child, Command, ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};

/// Prints a check line, `VIVID check=<name> ok=<0|1> <fields>`, and returns whether it
/// passed.
#[must_use]
pub fn report(name: &str, ok: bool, fields: &str) -> bool {
    println!("VIVID check={name} ok={} {fields}", u8::from(ok));
    ok
}

/// `s` with its whitespace as underscores (one field value).
#[must_use]
pub fn no_spaces(s: &str) -> String {
    s.replace(char::is_whitespace, "_")
}

/// Runs a command to completion; its stdout, or an error with its stderr.
///
/// # Errors
/// The command cannot start or exits unsuccessfully.
pub fn output(cmd: &mut Command) -> Result<String> {
    let out = cmd
        .output()
        .with_context(|| format!("cannot run {cmd:?}"))?;
    if !out.status.success() {
        bail!(
            "{cmd:?} exited with {}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// The daemon's figures from `focusctl status --json` (`{prefix}/stats/focusd`).
///
/// # Errors
/// `focusctl` fails or reports nothing from `focusd`.
pub fn daemon_stats(focusctl: &Path, config: &Path) -> Result<serde_json::Value> {
    let text = output(
        Command::new(focusctl)
            .arg("--config")
            .arg(config)
            .args(["status", "--json", "--wait", "3"]),
    )?;
    let all: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("status is not JSON: {text}"))?;
    all.as_object()
        .and_then(|m| m.iter().find(|(k, _)| k.ends_with("/stats/focusd")))
        .map(|(_, v)| v.clone())
        .filter(|v| !v.is_null())
        .with_context(|| format!("no report from focusd in {text}"))
}

/// One number of a statistics report (NaN when absent).
#[must_use]
pub fn field(stats: &serde_json::Value, key: &str) -> f64 {
    stats
        .get(key)
        .and_then(serde_json::Value::as_f64)
        .unwrap_or(f64::NAN)
}

/// SIGTERM (busybox `kill`), then the exit code within `limit` (None: still running, killed).
///
/// # Errors
/// `kill` or waiting fails.
pub fn terminate(child: &mut Child, limit: Duration) -> Result<Option<i32>> {
    output(Command::new("kill").args(["-TERM", &child.id().to_string()]))?;
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if let Some(status) = child.try_wait()? {
            return Ok(Some(status.code().unwrap_or(-1)));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    Ok(None)
}

/// The last 15 lines of a log file.
#[must_use]
pub fn log_tail(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(15)..].join("\n")
}

/// Mounts a tmpfs on `/dev/shm` for iceoryx2.
///
/// # Errors
/// `mount` fails.
pub fn mount_shm() -> Result<()> {
    std::fs::create_dir_all("/dev/shm")?;
    output(Command::new("mount").args(["-t", "tmpfs", "-o", "size=128m", "shm", "/dev/shm"]))
        .context("mounting /dev/shm for iceoryx2")?;
    Ok(())
}

/// Prints the closing line of a guest program and its exit code: 0 all passed, 1 a check
/// failed, 2 the program itself failed (the message as `VIVID error`).
#[must_use]
pub fn finish(result: Result<bool>) -> ExitCode {
    match result {
        Ok(all) => {
            println!("VIVID done ok={}", u8::from(all));
            if all {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            }
        }
        Err(e) => {
            println!("VIVID error message={}", no_spaces(&format!("{e:#}")));
            println!("VIVID done ok=0");
            ExitCode::from(2)
        }
    }
}

/// The `[sweep]`, `[depth-sensor]` and `[publish]` sections of a guest daemon's
/// configuration: `sweep` and `depth_sensor` are those sections' own lines (the positions
/// and settle; the backend), the direction up and a full sweep, services under `prefix`
/// with their IPC root in `work`.
#[must_use]
pub fn daemon_sections(sweep: &str, depth_sensor: &str, prefix: &str, work: &str) -> String {
    format!(
        r#"[sweep]
{sweep}
direction = "up"
mode = "sweep"

[depth-sensor]
{depth_sensor}

[publish]
prefix = "{prefix}"
ipc-root = "{work}/ipc"
max-subscribers = 2
subscriber-buffer = 1
subscriber-borrowed = 1
stats-interval-ms = 1000
"#
    )
}

/// Starts `focusd run --config CONFIG` with its log (info level) in `log_path`.
///
/// # Errors
/// The log cannot be created or the daemon not started.
pub fn spawn_focusd(focusd: &Path, config: &Path, log_path: &Path) -> Result<Child> {
    let log = std::fs::File::create(log_path)?;
    Command::new(focusd)
        .arg("run")
        .arg("--config")
        .arg(config)
        .env("RUST_LOG", "info")
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("starting focusd run")
}
