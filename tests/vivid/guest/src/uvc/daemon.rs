//! The `daemon` check on the emulated UVC camera: the real `udevd` applies the shipped rules
//! (`/dev/focusd/webcam`, group `focusd`, mode 0660), then the README's bring-up sequence
//! runs against the camera — `[camera.lens]` written from the simulator's lens (the step
//! that fits it needs a depth sensor), `focusd validate`, `focusd calibrate-settle --write` (which
//! must find the settle the camera was started with), `focusd run` for the measured window,
//! `focusctl status` and `focusctl dump` (every slice the simulator's rendering at its
//! focus), `focus-dff calibrate-breathing --write` (must find the lens's breathing within
//! 10 %) — then an unplug by detaching the camera mid-run and a replug, and SIGTERM.

use std::fs::File;
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context as _, Result};
use focusd_vivid_guest::{
    daemon_stats, field, log_tail, mount_shm, no_spaces, output, report, terminate,
};

use super::{has_all, physics, sets, EmulatedCamera, LOCKS, RESTORES, SWEEP};

/// The shipped rules, as installed by the package.
const RULES: &str = include_str!("../../../../../udev/72-focusd.rules");
/// The group the rules give the camera to (the package's sysusers entry creates it).
const FOCUSD_GID: u32 = 990;
const LINK: &str = "/dev/focusd/webcam";

/// Starts `systemd-udevd` with the shipped rules, when `udevadm` is in `bin_dir`.
///
/// # Errors
/// The files cannot be written or the daemon does not come up.
pub fn start_udev(bin_dir: &Path, work: &Path) -> Result<Option<Child>> {
    let udevadm = bin_dir.join("udevadm");
    if !udevadm.is_file() {
        return Ok(None);
    }
    for dir in ["/etc/udev/rules.d", "/run/udev", "/tmp/udevd"] {
        std::fs::create_dir_all(dir)?;
    }
    std::fs::write("/etc/udev/rules.d/72-focusd.rules", RULES)?;
    std::fs::write("/etc/passwd", "root:x:0:0:root:/root:/bin/sh\n")?;
    std::fs::write("/etc/group", format!("root:x:0:\nfocusd:x:{FOCUSD_GID}:\n"))?;
    // udevadm is the daemon when called systemd-udevd.
    let daemon = Path::new("/tmp/udevd/systemd-udevd");
    if !daemon.exists() {
        std::os::unix::fs::symlink(&udevadm, daemon)?;
    }
    let log = File::create(work.join("udevd.log"))?;
    let child = Command::new(daemon)
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("starting systemd-udevd")?;
    let t0 = Instant::now();
    while !Path::new("/run/udev/control").exists() {
        ensure!(
            t0.elapsed() < Duration::from_secs(20),
            "systemd-udevd did not open /run/udev/control within 20 s: {}",
            log_tail(&work.join("udevd.log"))
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    Ok(Some(child))
}

fn config_text(lens_section: &str) -> String {
    format!(
        r#"[camera]
backend = "v4l2"
device = "{LINK}"
width = 640
height = 480
fps = {fps:.1}
pixel-format = "YUYV"
sweep-control = "focus_absolute"
buffers = 4

{lens_section}
{tail}"#,
        fps = super::FPS,
        tail = focusd_vivid_guest::daemon_sections(SWEEP.len(), "uvc", super::WORK),
    )
}

/// The link the rules made, its target, mode and group.
fn webcam_link() -> Result<String> {
    let t0 = Instant::now();
    while !Path::new(LINK).exists() {
        ensure!(
            t0.elapsed() < Duration::from_secs(20),
            "{LINK} did not appear within 20 s"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let target = std::fs::canonicalize(LINK)?;
    let meta = std::fs::metadata(&target)?;
    let mode = meta.mode() & 0o777;
    ensure!(
        mode == 0o660 && meta.gid() == FOCUSD_GID,
        "{} is mode {mode:o} group {}, not 0660 group focusd ({FOCUSD_GID})",
        target.display(),
        meta.gid()
    );
    Ok(format!(
        "link_target={} mode=0660 group=focusd",
        target.display()
    ))
}

/// The whole check; prints `VIVID check=daemon ...` and returns whether it passed.
pub fn check_daemon(
    cam: &EmulatedCamera,
    bin_dir: &Path,
    run_s: u64,
    camera_settle: u32,
    physics: &physics::Reference,
) -> Result<bool> {
    let (focusd, focusctl) = (bin_dir.join("focusd"), bin_dir.join("focusctl"));
    for bin in [&focusd, &focusctl] {
        ensure!(bin.is_file(), "{} is missing", bin.display());
    }
    let work = PathBuf::from(super::WORK);
    let udev = webcam_link()?;
    mount_shm()?;
    let config = work.join("focusd.toml");
    std::fs::write(&config, config_text(&physics.lens_section()))?;
    output(Command::new(&focusd).arg("validate").arg(&config)).context("focusd validate")?;
    let phase = cam.events().len();
    let calibration = output(
        Command::new(&focusd)
            .args(["calibrate-settle", "--config"])
            .arg(&config)
            .arg("--write"),
    )
    .context("focusd calibrate-settle")?;
    let measured = std::fs::read_to_string(&config)?
        .lines()
        .find_map(|l| l.trim().strip_prefix("settle-frames = ").map(str::to_owned))
        .and_then(|v| v.parse::<u32>().ok());
    let settle_line = calibration
        .lines()
        .find(|l| l.starts_with("settle-frames"))
        .unwrap_or_default()
        .to_owned();
    println!("VIVID info calibrate_settle={}", no_spaces(&settle_line));
    let calibration_sets = sets(&cam.events()[phase..]);

    let log_path = work.join("focusd.log");
    let t0 = Instant::now();
    let mut child = focusd_vivid_guest::spawn_focusd(&focusd, &config, &log_path)?;
    let result = watch(cam, &focusctl, &config, &mut child, run_s, physics);
    let before_exit = cam.events().len();
    let exit = terminate(&mut child, Duration::from_secs(10))?;
    let closing_sets = sets(&cam.events()[before_exit..]);
    let restored = has_all(&closing_sets, &RESTORES);
    for line in log_tail(&log_path).lines() {
        println!("VIVID info focusd_log={}", no_spaces(line));
    }
    let (fields, watched_ok) =
        result.unwrap_or_else(|e| (format!("reason={}", no_spaces(&format!("{e:#}"))), false));
    let settle_ok = measured == Some(camera_settle)
        && calibration_sets.last().is_some_and(|s| s == "focus_auto=1");
    let ok = watched_ok && settle_ok && exit == Some(0) && restored;
    Ok(report(
        "daemon",
        ok,
        &format!(
            "{udev} calibrated_settle={} camera_settle={camera_settle} {fields} exit_code={} restored={} restores={} run_s={:.1}",
            measured.map_or_else(|| "none".to_owned(), |v| v.to_string()),
            exit.map_or_else(|| "none_killed".to_owned(), |c| c.to_string()),
            u8::from(restored),
            closing_sets.join(","),
            t0.elapsed().as_secs_f64()
        ),
    ))
}

/// Stacks until `run_s` have passed, a dumped stack checked against the physics, then the
/// unplug and replug: the result fields and whether they pass.
fn watch(
    cam: &EmulatedCamera,
    focusctl: &Path,
    config: &Path,
    child: &mut Child,
    run_s: u64,
    physics: &physics::Reference,
) -> Result<(String, bool)> {
    let t0 = Instant::now();
    // Under TCG every focusctl start costs the daemon CPU: ask rarely.
    std::thread::sleep(Duration::from_secs(6));
    let first = loop {
        if let Some(status) = child.try_wait()? {
            bail!("focusd exited early with {status}");
        }
        let stats = daemon_stats(focusctl, config).ok();
        if let Some(s) = stats.filter(|s| field(s, "stacks_published") >= 1.0) {
            break s;
        }
        ensure!(
            t0.elapsed() < Duration::from_mins(1),
            "no stack within 60 s"
        );
        std::thread::sleep(Duration::from_secs(2));
    };
    let window = Instant::now();
    std::thread::sleep(Duration::from_secs(run_s));
    let stats = daemon_stats(focusctl, config)?;
    let window_s = window.elapsed().as_secs_f64();
    let delta = |k: &str| field(&stats, k) - field(&first, k);
    let dump = Path::new(super::WORK).join("dump");
    output(
        Command::new(focusctl)
            .arg("--config")
            .arg(config)
            .arg("dump")
            .arg("--out")
            .arg(&dump)
            .args(["--timeout", "20"]),
    )
    .context("focusctl dump")?;
    let record = focusd_record::Record::read(&dump).context("reading the dumped stack record")?;
    let mut nearest = Vec::new();
    for (pixels, s) in record.slices.iter().zip(&record.meta.slices) {
        nearest.push((s.focus_requested, physics.nearest(pixels, &SWEEP)));
    }
    let physics_ok = nearest.len() == SWEEP.len() && nearest.iter().all(|(want, got)| want == got);

    let expected = physics.breathing_per_control;
    let breathing = calibrate_breathing(focusctl, config)?;
    let breathing_ok = (breathing - expected).abs() <= 0.1 * expected.abs();

    // Unplug mid-run, replug: the daemon reconnects and the camera is locked again.
    let before = cam.events().len();
    cam.plug(false)?;
    std::thread::sleep(Duration::from_secs(3));
    cam.plug(true)?;
    let replug = Instant::now();
    let after = loop {
        let s = daemon_stats(focusctl, config).ok();
        if let Some(s) = s.filter(|s| {
            field(s, "reconnects") >= field(&stats, "reconnects") + 1.0
                && field(s, "stacks_published") >= field(&stats, "stacks_published") + 2.0
        }) {
            break s;
        }
        ensure!(
            replug.elapsed() < Duration::from_secs(90),
            "no reconnect and two new stacks within 90 s of the replug"
        );
        std::thread::sleep(Duration::from_secs(2));
    };
    let resumed_s = replug.elapsed().as_secs_f64();
    let relocks = sets(&cam.events()[before..]);
    let relocked = has_all(&relocks, &LOCKS);
    let shown: Vec<String> = nearest.iter().map(|(w, g)| format!("{w}:{g}")).collect();
    let efficiency = field(&stats, "sweep_efficiency");
    let ok = physics_ok
        && breathing_ok
        && relocked
        && field(&stats, "frames_corrupt") == 0.0
        && efficiency > 0.0
        && delta("stacks_published") >= 1.0;
    Ok((
        format!(
            "window_s={window_s:.1} stacks_in_window={} frames_in_window={} frames_dropped_in_window={} stacks_dropped_in_window={} frames_discarded_in_window={} sweep_efficiency={efficiency:.3} sweep_period_s={:.3} dumped_nearest_render={} breathing_per_control={breathing:.3e} breathing_expected={expected:.3e} reconnects_after_replug={} resumed_after_replug_s={resumed_s:.1} relocked={}",
            delta("stacks_published"),
            delta("frames_captured"),
            delta("frames_dropped"),
            delta("stacks_dropped"),
            delta("frames_discarded"),
            field(&stats, "sweep_period_s"),
            shown.join(","),
            field(&after, "reconnects"),
            u8::from(relocked),
        ),
        ok,
    ))
}

/// The bring-up's breathing step on the running daemon's stacks of a static scene: the
/// `camera.breathing-per-control` it wrote (NaN when none).
fn calibrate_breathing(focusctl: &Path, config: &Path) -> Result<f64> {
    let focus_dff = focusctl.with_file_name("focus-dff");
    output(
        Command::new(&focus_dff)
            .args(["--config"])
            .arg(config)
            .args([
                "calibrate-breathing",
                "--stacks",
                "2",
                "--write",
                "--timeout-s",
                "120",
            ]),
    )
    .context("focus-dff calibrate-breathing")?;
    Ok(std::fs::read_to_string(config)?
        .lines()
        .find_map(|l| {
            l.trim()
                .strip_prefix("breathing-per-control = ")
                .map(str::to_owned)
        })
        .and_then(|v| v.parse::<f64>().ok())
        .unwrap_or(f64::NAN))
}
