//! The `daemon` check on the emulated UVC camera: the real `udevd` applies the shipped rules
//! (`/dev/focusd/webcam`, group `focusd`, mode 0660), then the README's bring-up sequence
//! runs against the camera — `focusd validate`; the intrinsics as a `camera_info` YAML
//! (`camera.intrinsics-file`, the simulator's exact ones standing in for a checkerboard
//! tool's); `focusd calibrate-settle --write` (which must find the settle the camera was
//! started with); the lens: `focusd` on a calibration sweep with the simulated depth sensor
//! (the guest has no Kinect), `focus-dff calibrate --write` (within 10 % of the simulator's
//! lens), the sweep set back; `focusd run` for the measured window, `focusctl status` and
//! `focusctl dump` (every slice the simulator's rendering at its focus; the intrinsics and the
//! fitted lens in the stack), `focus-dff calibrate-breathing --write` (must find
//! the lens's breathing within 10 %) — then an unplug by detaching the camera mid-run and a
//! replug, and SIGTERM.

use std::fs::File;
use std::os::unix::fs::MetadataExt as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context as _, Result};
use focusd_vivid_guest::{
    daemon_stats, field, log_tail, mount_shm, no_spaces, output, report, terminate,
};

use focusd_core::config::Config;
use focusd_core::optics::LensModel;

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
    // The distribution's defaults, as on a robot: they import the USB properties ours use.
    let default_rules = bin_dir.join("../etc/50-udev-default.rules");
    if default_rules.is_file() {
        std::fs::copy(&default_rules, "/etc/udev/rules.d/50-udev-default.rules")?;
    }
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

/// The bring-up's lens step sweeps where the scene is (0.6–6 m: controls 0 to about 30 on
/// this lens) with slices beyond it, so near pixels peak inside the sweep; the even sweep of
/// the run puts four of its six slices nearer than 0.2 m.
pub(crate) const CALIBRATION_SWEEP: [i32; 12] = [0, 5, 10, 15, 20, 25, 30, 35, 40, 50, 60, 70];
/// Largest median in-focus distance error of the fitted lens against the simulator's over
/// the whole control range (the simulator's own frames of this scene give 7 %).
const MAX_LENS_ERROR: f64 = 0.10;

/// The configuration before the bring-up's calibrations write into it: `sweep` (the
/// `[sweep]` lines), the webcam's intrinsics from `intrinsics_file`, and with
/// `depth` the simulated depth sensor — the guest has no Kinect; `[sim]` gives it the scene
/// the emulated camera shows (seed 0, the C920 lens, 640×480) and it knows its own pose.
/// The depth sensor runs for the lens step only: rendering 30 depth frames a second on the
/// guest's two emulated CPUs starves the daemon (it then drops about 200 camera frames a
/// stack of the lens step's 12 slices, counted), which would make the measured run measure the emulation.
fn config_text(sweep: &str, depth: bool, intrinsics_file: &Path) -> String {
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
intrinsics-file = "{intrinsics}"

[sim]
seed = 0
preset = "c920"

{tail}"#,
        fps = super::FPS,
        intrinsics = intrinsics_file.display(),
        tail = focusd_vivid_guest::daemon_sections(
            sweep,
            if depth {
                "backend = \"sim\""
            } else {
                "backend = \"none\""
            },
            "uvc",
            super::WORK
        ),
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
    // The camera's USB device (the capture node's interface's parent): autosuspend off.
    let name = target.file_name().unwrap_or_default();
    let power = Path::new("/sys/class/video4linux")
        .join(name)
        .join("device/../power/control");
    let autosuspend =
        std::fs::read_to_string(&power).with_context(|| format!("reading {}", power.display()))?;
    ensure!(
        autosuspend.trim() == "on",
        "{} is {:?}, not \"on\": the rules left autosuspend on",
        power.display(),
        autosuspend.trim()
    );
    Ok(format!(
        "link_target={} mode=0660 group=focusd power_control=on",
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
    // Step 2: the intrinsics a checkerboard calibration would write, as its camera_info YAML
    // (the simulator's exact ones: the guest has no checkerboard tool).
    let intrinsics_file = work.join("webcam.yaml");
    std::fs::write(
        &intrinsics_file,
        focusd_core::config::camera_info::to_yaml(&physics.intrinsics, "focusd_emulated_c920"),
    )?;
    let config = work.join("focusd.toml");
    let slices = SWEEP.len();
    std::fs::write(
        &config,
        config_text(
            &format!("slices = {slices}\nsettle-frames = 0"),
            false,
            &intrinsics_file,
        ),
    )?;
    // Step 1 and 3, on the run's even sweep: its large steps show the lens settling (the
    // calibration sweep's 5-control steps barely change a frame).
    output(Command::new(&focusd).arg("validate").arg(&config)).context("focusd validate")?;
    let phase = cam.events().len();
    let settle_out = output(
        Command::new(&focusd)
            .args(["calibrate-settle", "--config"])
            .arg(&config)
            .arg("--write"),
    )
    .context("focusd calibrate-settle")?;
    let measured = Config::load(&config)?.sweep.settle_frames;
    let settle_line = settle_out
        .lines()
        .find(|l| l.starts_with("settle-frames"))
        .unwrap_or_default()
        .to_owned();
    println!("VIVID info calibrate_settle={}", no_spaces(&settle_line));
    let calibration_sets = sets(&cam.events()[phase..]);
    let calibration = work.join("calibration.toml");
    let sweep = CALIBRATION_SWEEP.map(|v| v.to_string()).join(", ");
    std::fs::write(
        &calibration,
        config_text(
            &format!("values = [{sweep}]\nsettle-frames = {measured}"),
            true,
            &intrinsics_file,
        ),
    )?;
    // Step 4: the lens, on the running daemon's stacks with depth; then the fitted
    // `[camera.lens]` moved into the run's file (its sweep and settle as they were) with the
    // write-back every calibration uses.
    let (lens_fields, lens_ok) = calibrate_lens(&focusd, &focusctl, &calibration, physics)?;
    let fitted: focusd_core::config::edit::Document =
        std::fs::read_to_string(&calibration)?.parse()?;
    let lens_table = fitted
        .get("camera")
        .and_then(|c| c.get("lens"))
        .context("focus-dff calibrate --write left no [camera.lens]")?
        .clone();
    let lens = LensModel::from(
        focusd_core::config::edit::edit(&config, |doc| {
            focusd_core::config::edit::table(doc, "camera").insert("lens", lens_table);
        })?
        .camera
        .lens
        .context("the run's configuration holds no [camera.lens] after the copy")?,
    );
    output(Command::new(&focusd).arg("validate").arg(&config)).context("focusd validate")?;

    let log_path = work.join("focusd.log");
    let t0 = Instant::now();
    let mut child = focusd_vivid_guest::spawn_focusd(&focusd, &config, &log_path)?;
    let result = watch(cam, &focusctl, &config, &mut child, run_s, physics, &lens);
    let before_exit = cam.events().len();
    let exit = terminate(&mut child, Duration::from_secs(10))?;
    let closing_sets = sets(&cam.events()[before_exit..]);
    let restored = has_all(&closing_sets, &RESTORES);
    for line in log_tail(&log_path).lines() {
        println!("VIVID info focusd_log={}", no_spaces(line));
    }
    let (fields, watched_ok) =
        result.unwrap_or_else(|e| (format!("reason={}", no_spaces(&format!("{e:#}"))), false));
    let steps = settle_steps(&settle_out);
    let settle_ok = settle_found(&steps, measured, camera_settle)
        && calibration_sets.last().is_some_and(|s| s == "focus_auto=1");
    let ok = watched_ok && settle_ok && lens_ok && exit == Some(0) && restored;
    if !ok {
        print_events(&cam.events()[phase..]);
    }
    Ok(report(
        "daemon",
        ok,
        &format!(
            "{udev} calibrated_settle={measured} calibrate_settle_steps={} camera_settle={camera_settle} {lens_fields} {fields} exit_code={} restored={} restores={} run_s={:.1}",
            steps.iter().map(u32::to_string).collect::<Vec<_>>().join(","),
            exit.map_or_else(|| "none_killed".to_owned(), |c| c.to_string()),
            u8::from(restored),
            closing_sets.join(","),
            t0.elapsed().as_secs_f64()
        ),
    ))
}

/// The frames each step of `focusd calibrate-settle` took to settle, from its table (`step
/// focus frames_to_settle changes…`).
fn settle_steps(table: &str) -> Vec<u32> {
    table
        .lines()
        .filter_map(|l| {
            let cols: Vec<&str> = l.split_whitespace().collect();
            let step = cols.first()?.parse::<u32>().ok();
            step.and(cols.get(2)?.parse().ok())
        })
        .collect()
}

/// Whether `calibrate-settle` found the camera's settle: most steps took `camera_settle`
/// frames and `written` is the largest step. A control transfer that ends after the next
/// exposure began (TCG stretches its ~50 ms) makes a step look one frame slower, and the
/// largest step is what is written: one frame more is safe, fewer never is.
fn settle_found(steps: &[u32], written: u32, camera_settle: u32) -> bool {
    let mut sorted = steps.to_vec();
    sorted.sort_unstable();
    sorted.get(sorted.len() / 2) == Some(&camera_settle)
        && sorted.last() == Some(&written)
        && written <= camera_settle + 1
}

/// What the camera saw, in order, apart from frames: for the reader of a failure.
fn print_events(events: &[serde_json::Value]) {
    let seen: Vec<String> = events
        .iter()
        .filter(|e| e["event"] != "frame")
        .map(|e| match e["event"].as_str() {
            Some("set_cur") => format!("{}={}", e["control"], e["value"]),
            Some(other) => other.to_owned(),
            None => "?".to_owned(),
        })
        .collect();
    println!("VIVID info daemon_camera_events={}", seen.join(","));
}

/// Step 4 of the bring-up: `focusd` on the calibration sweep with the depth sensor,
/// `focus-dff calibrate --write` on its stacks, `focusd` stopped. Returns the report's fields
/// and whether the lens written is within [`MAX_LENS_ERROR`] of the simulator's.
fn calibrate_lens(
    focusd: &Path,
    focusctl: &Path,
    calibration: &Path,
    physics: &physics::Reference,
) -> Result<(String, bool)> {
    let log_path = Path::new(super::WORK).join("calibration.log");
    let t0 = Instant::now();
    let mut child = focusd_vivid_guest::spawn_focusd(focusd, calibration, &log_path)?;
    let fit = output(
        Command::new(focusctl.with_file_name("focus-dff"))
            .arg("--config")
            .arg(calibration)
            .args([
                "calibrate",
                "--stacks",
                "3",
                "--write",
                // On a busy host the daemon took 100 s to start and 70 s a stack (the
                // simulated depth sensor's rendering under TCG starves it): 240 s ran out.
                "--timeout-s",
                "480",
            ])
            // The datasheet's focal length: a webcam's stacks carry none before this step.
            .arg("--focal-length-mm")
            .arg(physics.lens.lens.focal_length_mm.to_string()),
    );
    let exit = terminate(&mut child, Duration::from_secs(10))?;
    for line in log_tail(&log_path).lines() {
        println!("VIVID info calibration_focusd_log={}", no_spaces(line));
    }
    let fit = fit.with_context(|| {
        format!(
            "focus-dff calibrate (focusd: {})",
            no_spaces(&log_tail(&log_path))
        )
    })?;
    let lens = LensModel::from(
        Config::load(calibration)?
            .camera
            .lens
            .context("focus-dff calibrate --write left no [camera.lens]")?,
    );
    let error = focusd_dff::calib::model_depth_error(&lens, &physics.lens, 50);
    let samples = fit
        .lines()
        .find(|l| l.trim_start().starts_with("samples"))
        .unwrap_or_default();
    // The simulator's sensor distances at the fitted range's ends (the swept controls).
    let got = lens.focus;
    let want = |c: i32| physics.lens.sensor_distance_mm(f64::from(c));
    let fields = format!(
        "lens_error={error:.4} max_lens_error={MAX_LENS_ERROR} lens_fit={} lens_controls={}..{} lens_v_mm={:.6}..{:.6} true_v_mm={:.6}..{:.6} lens_step_s={:.1} lens_step_exit={}",
        no_spaces(samples.trim()),
        got.control_min,
        got.control_max,
        got.sensor_distance_at_min_mm,
        got.sensor_distance_at_max_mm,
        want(got.control_min),
        want(got.control_max),
        t0.elapsed().as_secs_f64(),
        exit.map_or_else(|| "none_killed".to_owned(), |c| c.to_string()),
    );
    Ok((fields, error <= MAX_LENS_ERROR && exit == Some(0)))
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
    lens: &LensModel,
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
    let (intrinsics_ok, lens_stamped) = stamped(&record.meta, physics, lens);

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
        && intrinsics_ok
        && lens_stamped
        && breathing_ok
        && relocked
        && field(&stats, "frames_corrupt") == 0.0
        && efficiency > 0.0
        && delta("stacks_published") >= 1.0;
    Ok((
        format!(
            "window_s={window_s:.1} stacks_in_window={} frames_in_window={} frames_dropped_in_window={} stacks_dropped_in_window={} frames_discarded_in_window={} sweep_efficiency={efficiency:.3} sweep_period_s={:.3} dumped_nearest_render={} intrinsics_stamped={} lens_stamped={} breathing_per_control={breathing:.3e} breathing_expected={expected:.3e} reconnects_after_replug={} resumed_after_replug_s={resumed_s:.1} relocked={}",
            delta("stacks_published"),
            delta("frames_captured"),
            delta("frames_dropped"),
            delta("stacks_dropped"),
            delta("frames_discarded"),
            field(&stats, "sweep_period_s"),
            shown.join(","),
            u8::from(intrinsics_ok),
            u8::from(lens_stamped),
            field(&after, "reconnects"),
            u8::from(relocked),
        ),
        ok,
    ))
}

/// Whether what the bring-up configured travels in the stack: the intrinsics file's
/// intrinsics, and the fitted lens.
fn stamped(
    m: &focusd_record::RecordMeta,
    physics: &physics::Reference,
    lens: &LensModel,
) -> (bool, bool) {
    let k = &physics.intrinsics;
    let intrinsics = m.intrinsics.is_some_and(|r| {
        (r.width, r.height) == (k.width, k.height)
            && [r.fx - k.fx, r.fy - k.fy, r.cx - k.cx, r.cy - k.cy]
                .iter()
                .all(|d| d.abs() < 1e-9)
    });
    let lens = m
        .lens
        .as_ref()
        .is_some_and(|l| l.model().focus == lens.focus);
    (intrinsics, lens)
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
                "240",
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

#[cfg(test)]
mod tests {
    use super::{settle_found, settle_steps};

    #[test]
    fn the_settle_table_gives_each_steps_frames() {
        let out =
            "step  focus  frames_to_settle  changes (mean |Δluma| between consecutive frames)\n\
                   \x20  0      0                 2  9.10 4.20 0.00 0.00 0.00\n\
                   \x20  1     50                 3  8.00 6.50 3.10 0.00 0.00\n\
                   \x20  2    100                 2  7.70 3.90 0.00 0.00 0.00\n\
                   settle-frames = 3  (the largest over 3 steps)\n";
        assert_eq!(settle_steps(out), [2, 3, 2]);
        assert!(settle_steps("settle-frames = 3").is_empty());
    }

    #[test]
    fn one_slow_step_is_tolerated_a_fast_one_or_a_slow_camera_is_not() {
        assert!(settle_found(&[2, 2, 2, 2, 2, 2], 2, 2));
        assert!(settle_found(&[2, 3, 2, 2, 2, 2], 3, 2));
        // Too few frames, most steps slow, two frames more, or not the largest written.
        assert!(!settle_found(&[1, 1, 1, 1, 2, 2], 2, 2));
        assert!(!settle_found(&[3, 3, 3, 3, 2, 2], 3, 2));
        assert!(!settle_found(&[2, 2, 4, 2, 2, 2], 4, 2));
        assert!(!settle_found(&[2, 3, 2, 2, 2, 2], 2, 2));
        assert!(!settle_found(&[], 2, 2));
    }
}
