//! The `daemon` check: the real `focusd` binary (built with feature `v4l2`) sweeping vivid's
//! brightness, watched by the real `focusctl`.
//!
//! Both binaries come from the directory given with `--daemon` (the host test has the harness
//! put them in `/opt/focusd/bin` through `FOCUSD_VIVID_EXTRA_BINS`). Steps: tmpfs on
//! `/dev/shm`, `focusd validate`, `focusd run` with `camera.backend = "v4l2"` on the device,
//! `focusctl status --json` until stacks arrive, `focusctl dump` of one stack (mean luma of each
//! slice PNG must increase with its brightness value), and SIGTERM: exit code 0 and brightness
//! back to its value before.

use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context as _, Result};
use focusd_v4l2::get_control_on;
use focusd_vivid_guest::{
    daemon_stats, field, log_tail, mount_shm, no_spaces, output, report, terminate,
};

const WORK: &str = "/tmp/focusd-vivid";
const SLICES: usize = 6;
const FPS: f64 = 10.0;
/// Stacks to see published before dumping one.
const MIN_STACKS: f64 = 3.0;

fn config_text(device: &Path) -> String {
    format!(
        r#"[camera]
backend = "v4l2"
device = "{device}"
width = 640
height = 480
fps = {FPS:.1}
pixel-format = "YUYV"
sweep-control = "brightness"
buffers = 4

{tail}"#,
        device = device.display(),
        tail = focusd_vivid_guest::daemon_sections(
            &format!("slices = {SLICES}\nsettle-frames = 0"),
            "backend = \"none\"",
            "vivid",
            WORK
        ),
    )
}

/// `(brightness requested, read back, luma, frame start ns)` of every slice of the dumped
/// stack record, in order (luma: BT.601 mean over every 4th pixel of every 4th row).
fn dumped_slices(dir: &Path) -> Result<Vec<(i64, i64, f64, u64)>> {
    let record = focusd_record::Record::read(dir).context("reading the dumped stack record")?;
    let m = &record.meta;
    Ok(record
        .slices
        .iter()
        .zip(&m.slices)
        .map(|(pixels, s)| {
            #[expect(clippy::cast_possible_truncation, reason = "integer controls")]
            let readback = s.focus_control.round() as i64;
            (
                i64::from(s.focus_requested),
                readback,
                focusd_core::luma::mean_luma(pixels, m.width as usize, 4),
                s.timestamp_nanos,
            )
        })
        .collect())
}

/// The whole check; prints `VIVID check=daemon ...` and returns whether it passed.
pub fn check_daemon(device: &Path, bin_dir: &Path) -> Result<bool> {
    let (focusd, focusctl) = (bin_dir.join("focusd"), bin_dir.join("focusctl"));
    for bin in [&focusd, &focusctl] {
        ensure!(
            bin.is_file(),
            "{} is missing: --daemon names the directory that holds focusd and focusctl",
            bin.display()
        );
    }
    let work = PathBuf::from(WORK);
    std::fs::create_dir_all(&work)?;
    mount_shm()?;
    let config = work.join("focusd.toml");
    std::fs::write(&config, config_text(device))?;
    output(Command::new(&focusd).arg("validate").arg(&config)).context("focusd validate")?;

    let before = get_control_on(device, "brightness")?;
    let log_path = work.join("focusd.log");
    let t0 = Instant::now();
    let mut child = focusd_vivid_guest::spawn_focusd(&focusd, &config, &log_path)?;
    let result = watch(&focusctl, &config, &work, &mut child, t0);
    let exit = terminate(&mut child, Duration::from_secs(10))?;
    let after = get_control_on(device, "brightness")?;
    for line in log_tail(&log_path).lines() {
        println!("VIVID info focusd_log={}", no_spaces(line));
    }
    let (fields, watched_ok) = match result {
        Ok((fields, ok)) => (fields, ok),
        Err(e) => (format!("reason={}", no_spaces(&format!("{e:#}"))), false),
    };
    let ok = watched_ok && exit == Some(0) && after == before;
    Ok(report(
        "daemon",
        ok,
        &format!(
            "{fields} exit_code={} brightness_before={before} brightness_after={after}",
            exit.map_or_else(|| "none_killed".to_owned(), |c| c.to_string())
        ),
    ))
}

/// From start to a dumped stack: the result fields and whether they pass.
fn watch(
    focusctl: &Path,
    config: &Path,
    work: &Path,
    child: &mut Child,
    t0: Instant,
) -> Result<(String, bool)> {
    // Under TCG every focusctl start costs the daemon CPU: let it sweep undisturbed first,
    // then ask, then poll.
    std::thread::sleep(Duration::from_secs(6));
    let first;
    loop {
        if let Some(status) = child.try_wait()? {
            bail!("focusd exited early with {status}");
        }
        let stats = daemon_stats(focusctl, config).ok();
        if let Some(s) = stats
            .as_ref()
            .filter(|s| field(s, "stacks_published") >= MIN_STACKS)
        {
            first = (Instant::now(), field(s, "stacks_published"));
            break;
        }
        ensure!(
            t0.elapsed() < Duration::from_secs(40),
            "fewer than {MIN_STACKS} stacks within 40 s (last stats {stats:?})"
        );
        std::thread::sleep(Duration::from_secs(1));
    }
    let first_stats_s = t0.elapsed().as_secs_f64();
    let dump = work.join("dump");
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
    let slices = dumped_slices(&dump)?;
    let stats = daemon_stats(focusctl, config)?;
    // Stack cadence between the two reports (loan, sweep and publish), and the sweep within
    // the dumped stack from its frame timestamps: N−1 frame intervals from first to last slice.
    let stack_interval_s =
        first.0.elapsed().as_secs_f64() / (field(&stats, "stacks_published") - first.1).max(1.0);
    let timestamps: Vec<u64> = slices.iter().map(|s| s.3).collect();
    #[expect(clippy::cast_precision_loss, reason = "nanosecond spans")]
    let frame_efficiency = timestamps
        .first()
        .zip(timestamps.last())
        .map_or(f64::NAN, |(a, b)| {
            b.saturating_sub(*a) as f64 * 1e-9 * FPS / (slices.len().max(2) - 1) as f64
        });
    let mut sorted = slices.clone();
    sorted.sort_by_key(|s| s.0);
    let monotonic = sorted
        .windows(2)
        .all(|w| w[0].0 < w[1].0 && w[0].2 < w[1].2);
    let readback = slices.iter().all(|s| s.0 == s.1);
    let spread = sorted
        .first()
        .zip(sorted.last())
        .is_some_and(|(a, b)| b.0 - a.0 >= 200);
    let efficiency = field(&stats, "sweep_efficiency");
    let published = field(&stats, "stacks_published");
    let values: Vec<String> = slices.iter().map(|s| s.0.to_string()).collect();
    let lumas: Vec<String> = slices.iter().map(|s| format!("{:.1}", s.2)).collect();
    let ok = slices.len() == SLICES
        && monotonic
        && readback
        && spread
        && published >= MIN_STACKS
        && field(&stats, "frames_corrupt") == 0.0
        && efficiency > 0.0;
    Ok((
        format!(
            "stacks_published={published} sweep_efficiency={efficiency:.3} sweep_period_s={:.3} frame_timestamp_efficiency={frame_efficiency:.3} stack_interval_s={stack_interval_s:.3} capture_s_per_slice={:.3} publish_s={:.3} frames_captured={} frames_dropped={} frames_discarded={} frames_corrupt={} stacks_dropped={} reconnects={} slices={} values={} lumas={} readback_equal={} first_stats_s={first_stats_s:.1} run_s={:.1}",
            field(&stats, "sweep_period_s"),
            field(&stats, "capture_s_per_slice"),
            field(&stats, "publish_s"),
            field(&stats, "frames_captured"),
            field(&stats, "frames_dropped"),
            field(&stats, "frames_discarded"),
            field(&stats, "frames_corrupt"),
            field(&stats, "stacks_dropped"),
            field(&stats, "reconnects"),
            slices.len(),
            values.join(","),
            lumas.join(","),
            u8::from(readback),
            t0.elapsed().as_secs_f64(),
        ),
        ok,
    ))
}
