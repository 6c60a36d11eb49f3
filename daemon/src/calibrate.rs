//! `focusd calibrate-settle`: sweeps the lens and measures how many frames each focus change
//! needs before the image stops changing, then (with `--write`) stores the answer as
//! `sweep.settle-frames` in the configuration file.

use std::path::Path;

use anyhow::{Context, Result};
use focusd_core::config::{edit, Config};
use focusd_core::device::{Camera, CameraError};
use focusd_core::luma::sample_luma;
use focusd_core::settle::{settle_frames, settle_frames_for_step};
use focusd_node::process::{Exit, Failure, OrExit};

use crate::backends;

/// Mean absolute difference of two luma samplings.
fn mean_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    let s: f64 = a.iter().zip(b).map(|(x, y)| f64::from((x - y).abs())).sum();
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let n = a.len().max(1) as f64;
    s / n
}

/// The frames each step of the sweep needs; prints a line per step.
fn measure(cam: &mut dyn Camera, positions: &[i32], frames_per_step: usize) -> Result<Vec<usize>> {
    let info = cam.info();
    let width = info.width as usize;
    let mut buf = vec![0u8; width * info.height as usize * 3];
    println!("step  focus  frames_to_settle  changes (mean |Δluma| between consecutive frames)");
    let mut per_step = Vec::with_capacity(positions.len());
    for (i, &value) in positions.iter().enumerate() {
        cam.set_sweep_control(value)
            .with_context(|| format!("cannot set the sweep control to {value}"))?;
        let mut frames: Vec<Vec<f32>> = Vec::with_capacity(frames_per_step);
        while frames.len() < frames_per_step {
            match cam.next_frame(&mut buf) {
                Ok(meta) if meta.corrupt || meta.stale => {}
                Ok(_) => frames.push(sample_luma(&buf, width, 2)),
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
    Ok(per_step)
}

/// Runs the measurement and, with `write_to`, stores `sweep.settle-frames` there.
///
/// # Errors
/// [`Exit::Device`] when the camera fails, [`Exit::Config`] when the sweep cannot be planned
/// or the edited file would be invalid, [`Exit::Runtime`] when it cannot be written.
pub fn run(cfg: &Config, frames_per_step: usize, write_to: Option<&Path>) -> Result<(), Failure> {
    let mut cam = backends::open_camera(cfg).or_exit(Exit::Device)?;
    let info = cam.info();
    let lens = crate::facts::camera(cfg, &info).lens;
    let positions = cfg
        .sweep
        .plan(info.sweep_control, lens.as_ref())
        .context("cannot plan the sweep")
        .or_exit(Exit::Config)?
        .controls;
    let per_step =
        measure(cam.as_mut(), &positions, frames_per_step.max(6)).or_exit(Exit::Device)?;
    let settle = settle_frames(&per_step);
    println!(
        "settle-frames = {settle}  (the largest over {} steps)",
        per_step.len()
    );
    if let Some(path) = write_to {
        let value = i64::try_from(settle).unwrap_or(i64::MAX);
        edit::edit(path, |doc| {
            edit::table(doc, "sweep")["settle-frames"] = edit::integer(value);
        })
        .map_err(|e| {
            let exit = match e {
                edit::EditError::Io { .. } => Exit::Runtime,
                edit::EditError::Syntax { .. } | edit::EditError::Invalid { .. } => Exit::Config,
            };
            Failure::new(exit, e)
        })?;
        println!(
            "wrote sweep.settle-frames = {settle} into {}",
            path.display()
        );
    }
    Ok(())
}
