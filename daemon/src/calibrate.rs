//! `focusd calibrate-settle`: sweeps the lens and measures how many frames each focus change
//! needs before the image stops changing, then (with `--write`) stores the answer as
//! `sweep.settle-frames` in the configuration file.

use std::path::Path;

use anyhow::{Context, Result};
use focusd_core::config::Config;
use focusd_core::device::CameraError;
use focusd_core::settle::{settle_frames, settle_frames_for_step};
use focusd_core::sweep::plan_positions;

use crate::backends;

/// Mean absolute difference of two luma samplings.
fn mean_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    let s: f64 = a.iter().zip(b).map(|(x, y)| f64::from((x - y).abs())).sum();
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let n = a.len().max(1) as f64;
    s / n
}

/// Luma of every 2nd pixel of every 2nd row.
fn sample_luma(rgb: &[u8], width: usize) -> Vec<f32> {
    rgb.chunks_exact(width * 3)
        .step_by(2)
        .flat_map(|row| {
            row.chunks_exact(3).step_by(2).map(|p| {
                0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2])
            })
        })
        .collect()
}

/// Runs the measurement; returns the settle count.
///
/// # Errors
/// When the camera fails or the configuration cannot be written.
pub fn run(cfg: &Config, frames_per_step: usize, write_to: Option<&Path>) -> Result<usize> {
    let mut cam = backends::open_camera(cfg)?;
    let info = cam.info();
    let positions = plan_positions(info.sweep_control, cfg.sweep.slices, &cfg.sweep.values)
        .context("cannot plan the sweep")?;
    let width = info.width as usize;
    let mut buf = vec![0u8; width * info.height as usize * 3];
    let frames_per_step = frames_per_step.max(6);
    println!("step  focus  frames_to_settle  changes (mean |Δluma| between consecutive frames)");
    let mut per_step = Vec::with_capacity(positions.len());
    for (i, &value) in positions.iter().enumerate() {
        cam.set_sweep_control(value)
            .with_context(|| format!("cannot set the sweep control to {value}"))?;
        let mut frames: Vec<Vec<f32>> = Vec::with_capacity(frames_per_step);
        while frames.len() < frames_per_step {
            match cam.next_frame(&mut buf) {
                Ok(meta) if meta.corrupt || meta.stale => {}
                Ok(_) => frames.push(sample_luma(&buf, width)),
                Err(CameraError::Disconnected(e)) => anyhow::bail!("camera lost: {e}"),
                Err(e) => tracing::warn!("frame failed, retrying: {e}"),
            }
        }
        let diffs: Vec<f64> = frames
            .windows(2)
            .map(|w| mean_abs_diff(&w[0], &w[1]))
            .collect();
        let n = settle_frames_for_step(&diffs, 3);
        let shown: Vec<String> = diffs.iter().map(|d| format!("{d:.2}")).collect();
        println!("{i:>4}  {value:>5}  {n:>16}  {}", shown.join(" "));
        per_step.push(n);
    }
    let settle = settle_frames(&per_step);
    println!(
        "settle-frames = {settle}  (the largest over {} steps)",
        per_step.len()
    );
    if let Some(path) = write_to {
        write_settle(path, settle)?;
        println!(
            "wrote sweep.settle-frames = {settle} into {}",
            path.display()
        );
    }
    Ok(settle)
}

/// Sets `sweep.settle-frames` in a TOML file, keeping every other line and comment.
fn write_settle(path: &Path, settle: usize) -> Result<()> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut doc: toml_edit::DocumentMut = text
        .parse()
        .with_context(|| format!("{} is not valid TOML", path.display()))?;
    if !doc.contains_table("sweep") {
        doc["sweep"] = toml_edit::table();
    }
    doc["sweep"]["settle-frames"] = toml_edit::value(i64::try_from(settle).unwrap_or(i64::MAX));
    let new_text = doc.to_string();
    // Refuse to write something the daemon would then reject.
    Config::from_toml(&new_text, path)?;
    let tmp = path.with_extension("toml.tmp");
    std::fs::write(&tmp, new_text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    Ok(())
}
