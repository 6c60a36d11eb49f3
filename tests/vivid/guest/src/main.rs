//! Guest side of the vivid harness: drives the real backend against the kernel's `vivid`
//! driver and prints one machine-readable line per check:
//! `VIVID check=<name> ok=<0|1> key=value ...` (values without spaces), then `VIVID done`.
//!
//! usage: `focusd-vivid-check [DEVICE] [--fps N] [--settle N] [--daemon BIN_DIR]` (default
//! `/dev/video0`, 10, 0). With `--daemon`, the `daemon` check ([`daemon`]) runs last: the
//! real `focusd` and `focusctl` in `BIN_DIR` sweep the device and read the stacks back.
//!
//! The sweep loop is the daemon's in miniature: set the control, discard frames stamped
//! before the change (stale queued buffers), discard `settle` more, keep the next one;
//! a frame flagged corrupt is retaken.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{bail, Context as _, Result};
use focusd_core::capture::{Discard, SliceCapture, Step};
use focusd_core::device::{Camera, CameraError, FrameMeta};
use focusd_v4l2::{get_control_on, set_control_on, NamedControl, V4l2Camera, V4l2Config};
use focusd_vivid_guest::{no_spaces, report};

mod daemon;

struct Args {
    device: PathBuf,
    fps: f64,
    settle: u32,
    daemon: Option<PathBuf>,
}

fn parse_args() -> Result<Args> {
    let mut args = Args {
        device: PathBuf::from("/dev/video0"),
        fps: 10.0,
        settle: 0,
        daemon: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--fps" => args.fps = it.next().context("--fps needs a value")?.parse()?,
            "--settle" => args.settle = it.next().context("--settle needs a value")?.parse()?,
            "--daemon" => {
                args.daemon = Some(PathBuf::from(it.next().context("--daemon needs a directory")?));
            }
            other if !other.starts_with('-') => args.device = PathBuf::from(other),
            other => bail!("unknown argument {other}; usage: focusd-vivid-check [DEVICE] [--fps N] [--settle N] [--daemon BIN_DIR]"),
        }
    }
    Ok(args)
}

/// Mean BT.601 luma of a 640-pixel-wide frame over every 8th pixel of every 8th row: the
/// guest runs under TCG, where a full-frame mean in a debug build costs more than a frame period.
fn mean_luma(rgb: &[u8]) -> f64 {
    focusd_core::luma::mean_luma(rgb, 640, 8)
}

/// One published slice of the mini sweep loop.
#[derive(Debug, Clone, Copy)]
struct Slice {
    value: i32,
    readback: i32,
    luma: f64,
    meta: FrameMeta,
    change_nanos: u64,
    stale: u32,
    corrupt_retaken: u32,
}

struct Rig {
    camera: V4l2Camera,
    frame: Vec<u8>,
}

impl Rig {
    fn frame(&mut self) -> Result<FrameMeta, CameraError> {
        self.camera.next_frame(&mut self.frame)
    }

    /// One slice by the daemon's own rules ([`SliceCapture`]). `inject` runs right after the
    /// control change.
    fn slice(&mut self, value: i32, settle: u32, inject: &dyn Fn()) -> Result<Slice> {
        let readback = self.camera.set_sweep_control(value)?;
        let change_nanos = self.camera.last_control_change_nanos();
        inject();
        let (mut stale, mut corrupt_retaken) = (0, 0);
        let mut capture = SliceCapture::new(settle);
        for _ in 0..64 {
            let meta = self.frame()?;
            match capture.on_frame(&meta) {
                Step::Discard(Discard::Stale) => stale += 1,
                Step::Discard(Discard::Corrupt) => corrupt_retaken += 1,
                Step::Discard(Discard::Settling) | Step::Retry | Step::Reconnect => {}
                Step::Keep => {
                    return Ok(Slice {
                        value,
                        readback,
                        luma: mean_luma(&self.frame),
                        meta,
                        change_nanos,
                        stale,
                        corrupt_retaken,
                    })
                }
            }
        }
        bail!("no usable frame for {value} within 64 frames")
    }
}

fn config(device: &Path, fps: f64, sweep: &str) -> V4l2Config {
    V4l2Config {
        device: focusd_v4l2::DeviceSelector::Path(device.to_owned()),
        width_px: 640,
        height_px: 480,
        fps,
        sweep_control: sweep.to_owned(),
        frame_timeout_ms: 3000,
        ..V4l2Config::default()
    }
}

fn check_missing_control(args: &Args) -> bool {
    match V4l2Camera::open(config(&args.device, args.fps, "focus_absolute")) {
        Ok(_) => report(
            "missing_control",
            false,
            "reason=opened_without_focus_absolute",
        ),
        Err(e) => {
            let text = e.to_string();
            let names = text.contains("focus_absolute");
            let lists =
                text.contains("brightness") && text.contains("percentage_of_dropped_buffers");
            println!("VIVID info missing_control_message={}", no_spaces(&text));
            report(
                "missing_control",
                matches!(e, CameraError::Unsupported(_)) && names && lists,
                &format!(
                    "names_it={} lists_controls={}",
                    u8::from(names),
                    u8::from(lists)
                ),
            )
        }
    }
}

fn check_bad_format(args: &Args) -> bool {
    let mut cfg = config(&args.device, args.fps, "brightness");
    cfg.width_px = 641;
    match V4l2Camera::open(cfg) {
        Ok(_) => report("bad_format", false, "reason=opened_641x480"),
        Err(e) => {
            let text = e.to_string();
            let lists = text.contains("YUYV") && text.contains("640x480 @") && text.contains("25");
            report(
                "bad_format",
                lists,
                &format!("lists_offers={} chars={}", u8::from(lists), text.len()),
            )
        }
    }
}

fn check_capture(rig: &mut Rig, fps: f64) -> Result<bool> {
    let sel = rig.camera.selection().context("camera closed")?;
    let info = rig.camera.info();
    let mut metas = Vec::new();
    for _ in 0..12 {
        metas.push(rig.frame()?);
    }
    let (first, last) = (metas[0], metas[metas.len() - 1]);
    let increasing = metas
        .windows(2)
        .all(|w| w[1].timestamp_nanos > w[0].timestamp_nanos && w[1].sequence > w[0].sequence);
    #[expect(
        clippy::cast_precision_loss,
        reason = "small counts and nanosecond spans"
    )]
    let measured = (last.sequence - first.sequence) as f64
        / ((last.timestamp_nanos - first.timestamp_nanos) as f64 * 1e-9);
    let corrupt = metas.iter().filter(|m| m.corrupt).count();
    let drops: u32 = metas.iter().skip(1).map(|m| m.dropped_before).sum();
    let luma = mean_luma(&rig.frame);
    // Guest-side cost of one conversion and of one luma measurement (TCG is slow).
    let yuyv = vec![128u8; 640 * 480 * 2];
    let t0 = std::time::Instant::now();
    for _ in 0..3 {
        focusd_v4l2::convert::to_rgb24(
            focusd_core::format::CaptureFormat::Yuyv,
            focusd_v4l2::convert::YuvColorimetry::default(),
            &yuyv,
            1280,
            640,
            480,
            &mut rig.frame,
        )?;
    }
    let convert_ms = t0.elapsed().as_secs_f64() * 1e3 / 3.0;
    let t0 = std::time::Instant::now();
    let _ = mean_luma(&rig.frame);
    let luma_ms = t0.elapsed().as_secs_f64() * 1e3;
    println!("VIVID info guest_convert_ms={convert_ms:.1} guest_luma_ms={luma_ms:.1}");
    let ok = sel.pixel_format == focusd_core::format::CaptureFormat::Yuyv
        && (sel.width_px, sel.height_px) == (640, 480)
        && (info.fps - fps).abs() < 0.01
        && (measured - fps).abs() < fps * 0.05
        && increasing
        && corrupt == 0
        && rig.camera.buffer_count() >= 4
        && luma > 1.0;
    Ok(report(
        "capture",
        ok,
        &format!(
            "format={} width={} height={} fps_set={} fps_measured={measured:.3} buffers={} frames={} drops={drops} corrupt={corrupt} mean_luma={luma:.2} locks={}",
            sel.pixel_format,
            sel.width_px,
            sel.height_px,
            info.fps,
            rig.camera.buffer_count(),
            metas.len(),
            rig.camera.lock_log().len()
        ),
    ))
}

fn check_sweep(rig: &mut Rig, fps: f64, settle: u32, name: &str) -> Result<(bool, Vec<Slice>)> {
    let values = [0, 51, 102, 153, 204, 255];
    let mut slices = Vec::new();
    // Two full sweeps plus the first slice of a third: the period is slice-0 to slice-0.
    for i in 0..=(2 * values.len()) {
        slices.push(rig.slice(values[i % values.len()], settle, &|| {})?);
    }
    let n = values.len();
    let monotonic = slices[..2 * n]
        .chunks(n)
        .all(|sweep| sweep.windows(2).all(|w| w[1].luma > w[0].luma + 1.0));
    let fresh = slices
        .iter()
        .all(|s| s.meta.timestamp_nanos >= s.change_nanos);
    let readback = slices.iter().all(|s| s.readback == s.value);
    let repeatable = (0..n).all(|i| (slices[i].luma - slices[i + n].luma).abs() < 1.0);
    #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
    let period_s =
        (slices[2 * n].meta.timestamp_nanos - slices[n].meta.timestamp_nanos) as f64 * 1e-9;
    let ideal_s = f64::from(u32::try_from(n).unwrap_or(0) * (settle + 1)) / fps;
    let efficiency = period_s / ideal_s;
    let stale: u32 = slices.iter().map(|s| s.stale).sum();
    let mut lumas = String::new();
    for s in &slices[..n] {
        let _ = write!(lumas, "{}:{:.1},", s.value, s.luma);
    }
    let ok = monotonic && fresh && readback && repeatable;
    let line = format!(
        "n={n} settle={settle} fps={fps} monotonic={} fresh={} readback={} repeatable={} stale_discarded={stale} period_ms={:.1} ideal_ms={:.1} efficiency={efficiency:.3} luma={}",
        u8::from(monotonic),
        u8::from(fresh),
        u8::from(readback),
        u8::from(repeatable),
        period_s * 1e3,
        ideal_s * 1e3,
        lumas.trim_end_matches(',')
    );
    Ok((report(name, ok, &line), slices))
}

fn check_drops(rig: &mut Rig, device: &Path) -> Result<bool> {
    set_control_on(device, "percentage_of_dropped_buffers", 40)?;
    let mut metas = Vec::new();
    for _ in 0..16 {
        metas.push(rig.frame()?);
    }
    set_control_on(device, "percentage_of_dropped_buffers", 0)?;
    let counted: u64 = metas
        .iter()
        .skip(1)
        .map(|m| u64::from(m.dropped_before))
        .sum();
    let span = metas[metas.len() - 1].sequence - metas[0].sequence + 1;
    let missing = span - metas.len() as u64;
    let ok = counted == missing && counted > 0;
    Ok(report(
        "drops",
        ok,
        &format!(
            "percent=40 frames={} sequence_span={span} missing={missing} counted={counted}",
            metas.len()
        ),
    ))
}

fn check_buf_error(rig: &mut Rig, device: &Path, reference: &[Slice]) -> Result<bool> {
    let value = 153;
    // Opened beforehand: the injection must land before the next frame is filled.
    let button = NamedControl::open(device, "inject_v4l2_buf_flag_error")?;
    let inject = || {
        if let Err(e) = button.set(1) {
            println!(
                "VIVID info inject_buf_error_failed={}",
                no_spaces(&e.to_string())
            );
        }
    };
    let slice = rig.slice(value, 0, &inject)?;
    let expected = reference
        .iter()
        .find(|s| s.value == value)
        .map_or(f64::NAN, |s| s.luma);
    let ok =
        slice.corrupt_retaken >= 1 && !slice.meta.corrupt && (slice.luma - expected).abs() < 1.0;
    Ok(report(
        "buf_error",
        ok,
        &format!(
            "retaken={} kept_corrupt={} luma={:.2} expected_luma={expected:.2}",
            slice.corrupt_retaken,
            u8::from(slice.meta.corrupt),
            slice.luma
        ),
    ))
}

/// Reads until the backend reports `Disconnected` (at most `limit` frames).
fn until_disconnected(rig: &mut Rig, limit: usize) -> Option<String> {
    for _ in 0..limit {
        match rig.frame() {
            Ok(_) => {}
            Err(CameraError::Disconnected(m)) => return Some(m),
            Err(e) => return Some(format!("WRONG_VARIANT:{e}")),
        }
    }
    None
}

/// Reopens with backoff; returns the number of attempts.
fn reopen_with_backoff(rig: &mut Rig) -> Result<u32> {
    let mut delay = Duration::from_millis(50);
    for attempt in 1..=40 {
        match rig.camera.reopen() {
            Ok(()) => return Ok(attempt),
            Err(CameraError::Disconnected(_)) => {
                std::thread::sleep(delay);
                delay = (delay * 2).min(Duration::from_millis(500));
            }
            Err(e) => return Err(e).context("reopen failed with a non-disconnect error"),
        }
    }
    bail!("the device did not come back after 40 attempts")
}

fn check_recovery(
    rig: &mut Rig,
    device: &Path,
    control: &str,
    name: &str,
    reference: &[Slice],
) -> Result<bool> {
    set_control_on(device, control, 1).or_else(|e| match e {
        // The disconnect button may tear the node down under the very ioctl that pressed it.
        CameraError::Disconnected(_) if control == "disconnect" => Ok(()),
        other => Err(other),
    })?;
    let Some(message) = until_disconnected(rig, 20) else {
        return Ok(report(name, false, "reason=no_disconnect_reported"));
    };
    let variant_ok = !message.starts_with("WRONG_VARIANT");
    let attempts = reopen_with_backoff(rig)?;
    let mut resumed = 0;
    for _ in 0..4 {
        let meta = rig.frame()?;
        if !meta.corrupt {
            resumed += 1;
        }
    }
    // The swept control is re-applied after the reopen (last value set: 153).
    let expected = reference
        .iter()
        .find(|s| s.value == 153)
        .map_or(f64::NAN, |s| s.luma);
    let luma = mean_luma(&rig.frame);
    let ok = variant_ok && resumed == 4 && (luma - expected).abs() < 1.0;
    Ok(report(
        name,
        ok,
        &format!(
            "reported_disconnected={} reopen_attempts={attempts} resumed_frames={resumed} luma_after={luma:.2} expected_luma={expected:.2} message={}",
            u8::from(variant_ok),
            no_spaces(&message)
        ),
    ))
}

/// The device conformance suite every `Camera` must pass, on the real driver; the unplug is
/// vivid's `disconnect` button.
fn check_conformance(rig: &mut Rig, device: &Path, fps: f64) -> bool {
    let idle = Duration::from_secs_f64(5.0 / fps);
    let mut unplug = |_: &mut V4l2Camera| {
        if let Err(e) = set_control_on(device, "disconnect", 1) {
            // The button may tear the node down under the very ioctl that pressed it.
            println!(
                "VIVID info conformance_unplug={}",
                no_spaces(&e.to_string())
            );
        }
    };
    match focusd_test_support::conformance::camera_suite(&mut rig.camera, idle, &mut unplug) {
        Ok(()) => report("conformance", true, "checks=6"),
        Err((check, why)) => report(
            "conformance",
            false,
            &format!("failed={check} reason={}", no_spaces(&why)),
        ),
    }
}

fn run(args: &Args) -> Result<bool> {
    let mut all = true;
    all &= check_missing_control(args);
    all &= check_bad_format(args);
    let original_brightness = get_control_on(&args.device, "brightness")?;
    let camera =
        V4l2Camera::open(config(&args.device, args.fps, "brightness")).context("opening vivid")?;
    for line in camera.lock_log() {
        println!("VIVID info lock={}", no_spaces(line));
    }
    let info = camera.info();
    let frame = vec![0u8; info.width as usize * info.height as usize * 3];
    let mut rig = Rig { camera, frame };
    all &= check_capture(&mut rig, args.fps)?;
    let (ok, reference) = check_sweep(&mut rig, args.fps, args.settle, "sweep")?;
    all &= ok;
    all &= check_sweep(&mut rig, args.fps, args.settle + 1, "sweep_settle")?.0;
    all &= check_drops(&mut rig, &args.device)?;
    all &= check_buf_error(&mut rig, &args.device, &reference)?;
    all &= check_recovery(
        &mut rig,
        &args.device,
        "inject_fatal_streaming_error",
        "fatal_error",
        &reference,
    )?;
    all &= check_recovery(
        &mut rig,
        &args.device,
        "disconnect",
        "disconnect",
        &reference,
    )?;
    all &= check_conformance(&mut rig, &args.device, args.fps);
    let failures = rig.camera.close();
    drop(rig);
    let after = get_control_on(&args.device, "brightness")?;
    all &= report(
        "restore",
        failures.is_empty() && after == original_brightness,
        &format!(
            "brightness_before={original_brightness} brightness_after={after} failures={}",
            failures.len()
        ),
    );
    if let Some(bin_dir) = &args.daemon {
        all &= daemon::check_daemon(&args.device, bin_dir)?;
    }
    Ok(all)
}

fn main() -> ExitCode {
    let result = parse_args().and_then(|args| run(&args));
    focusd_vivid_guest::finish(result)
}
