//! `focus-dff calibrate-breathing`: measures the focus breathing of the lens from the stacks
//! alone (neighbouring slices' relative scale) and optionally writes
//! `dff.breathing-per-control` into the config file.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{anyhow, Context, Result};
use focus_dff::breathing::{fit_breathing, stack_estimates};
use focusd_core::config::{CameraBackend, Config};
use focusd_node::ipc::create_node;
use focusd_node::StackSubscriber;
use focusd_shm_schema::ServiceNames;

use crate::common;
use crate::{exit, Failure};

/// Options of `focus-dff calibrate-breathing`.
#[derive(Debug, Clone)]
pub struct BreathingOptions {
    /// Stacks to measure.
    pub stacks: usize,
    /// Give up after this long without enough stacks.
    pub timeout: Duration,
    /// Write the result into this config file.
    pub write: Option<std::path::PathBuf>,
}

fn runtime(e: impl Into<anyhow::Error>) -> Failure {
    Failure(exit::RUNTIME, e.into())
}

/// `focus-dff calibrate-breathing`.
pub fn calibrate_breathing(cfg: &Config, opts: &BreathingOptions) -> Result<(), Failure> {
    if opts.stacks == 0 {
        return Err(Failure(
            exit::CONFIG,
            anyhow!("--stacks must be at least 1"),
        ));
    }
    let names =
        ServiceNames::new(&cfg.publish.prefix).map_err(|e| Failure(exit::CONFIG, e.into()))?;
    let (node, _) =
        create_node("focus-dff-breathing", cfg).map_err(|e| Failure(exit::IPC, e.into()))?;
    let mut sub = StackSubscriber::new(names, cfg.publish.subscriber_buffer);
    tracing::info!(stacks = opts.stacks, prefix = %cfg.publish.prefix, "measuring focus breathing");
    let deadline = Instant::now() + opts.timeout;
    let mut estimates = Vec::new();
    let mut stacks = 0;
    let mut range: Option<(i32, i32, i32)> = None;
    let mut lens_range: Option<(i32, i32)> = None;
    while stacks < opts.stacks {
        let Some(stack) = common::next_calibration_stack(&mut sub, &node, deadline, || {
            format!(
                "only {stacks} of {} stacks arrived within {:?}; is focusd running on prefix {:?}?",
                opts.stacks, opts.timeout, cfg.publish.prefix
            )
        })
        .map_err(runtime)?
        else {
            continue;
        };
        let view = stack.view();
        let h = view.header();
        let controls = common::controls(&view).map_err(runtime)?;
        let sv = common::stack_view(&view, &controls).map_err(runtime)?;
        let lens = common::lens_for(&cfg.dff, h).map(|(l, _)| l);
        let reference = lens.map_or_else(
            || controls.iter().copied().min().unwrap_or(0),
            |l| l.focus.control_min,
        );
        lens_range = lens
            .map(|l| (l.focus.control_min, l.focus.control_max))
            .or(lens_range);
        let cam = common::webcam_intrinsics(h, lens.as_ref());
        let (cx, cy) = cam.map_or((f64::from(h.width) / 2.0, f64::from(h.height) / 2.0), |k| {
            (k.cx, k.cy)
        });
        #[expect(clippy::cast_possible_truncation, reason = "pixel coordinates")]
        let e = stack_estimates(&sv, [cx as f32, cy as f32], reference);
        tracing::info!(
            sequence = h.sequence,
            slice_pairs = controls.len() - 1,
            tile_estimates = e.len(),
            "stack measured"
        );
        estimates.extend(e);
        let (lo, hi) = (
            controls.iter().copied().min().unwrap_or(0),
            controls.iter().copied().max().unwrap_or(0),
        );
        range = Some(range.map_or((lo, hi, reference), |(a, b, r)| (a.min(lo), b.max(hi), r)));
        stacks += 1;
    }
    let fit = fit_breathing(&estimates).ok_or_else(|| {
        runtime(anyhow!(
            "no slice pair gave a scale estimate: the scene needs texture (point the camera at a textured, static scene)"
        ))
    })?;
    let k = fit.per_control;
    print_report(cfg, &fit, stacks, range.unwrap_or((0, 0, 0)), lens_range);
    if let Some(path) = &opts.write {
        write_breathing(path, k).map_err(|e| Failure(exit::CONFIG, e))?;
        println!("wrote dff.breathing-per-control into {}", path.display());
    }
    Ok(())
}

/// Prints the fit; on the simulator also its error against `sim.focus-breathing`.
fn print_report(
    cfg: &Config,
    fit: &focus_dff::breathing::BreathingFit,
    stacks: usize,
    (lo, hi, reference): (i32, i32, i32),
    lens_range: Option<(i32, i32)>,
) {
    let k = fit.per_control;
    println!(
        "focus breathing measured from {stacks} stacks ({} estimates: 12 tiles per neighbouring slice pair):",
        fit.estimates
    );
    println!(
        "  breathing-per-control = {k:.4e}  (median absolute deviation of the estimates {:.2e})",
        fit.mad
    );
    println!(
        "  magnification over the swept controls {lo}–{hi}: {:+.3} % (reference control {reference})",
        100.0 * k * f64::from(hi - lo)
    );
    if cfg.camera.backend == CameraBackend::Sim {
        if let Some(l) = lens_range {
            let span = f64::from(l.1 - l.0);
            let exact = cfg.sim.focus_breathing / span;
            let err = if exact == 0.0 {
                k.abs() * span
            } else {
                (k - exact).abs() / exact.abs()
            };
            if exact == 0.0 {
                println!(
                    "  simulator: sim.focus-breathing = 0 (no breathing); measured total {:.4} % over the lens range",
                    100.0 * err
                );
            } else {
                println!(
                    "  simulator: sim.focus-breathing = {} over controls {}–{} → exact {exact:.4e}; error {:.2} %",
                    cfg.sim.focus_breathing,
                    l.0,
                    l.1,
                    100.0 * err
                );
            }
        }
    }
}

/// Writes `breathing-per-control` into `[dff]` of the TOML file at `path`, keeping every other
/// line and comment; refuses a result that does not validate.
pub fn write_breathing(path: &Path, per_control: f64) -> Result<()> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read config file {}", path.display()))?;
    let mut doc: toml_edit::DocumentMut = text
        .parse()
        .with_context(|| format!("config file {} is not valid TOML", path.display()))?;
    let dff = doc
        .entry("dff")
        .or_insert_with(|| toml_edit::Item::Table(toml_edit::Table::new()))
        .as_table_mut()
        .context("`dff` in the config is not a table")?;
    dff["breathing-per-control"] = toml_edit::value(per_control);
    let new_text = doc.to_string();
    Config::from_toml(&new_text, path).context("the updated config does not validate")?;
    let tmp = path.with_extension("toml.breathing-tmp");
    std::fs::write(&tmp, &new_text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn write_breathing_keeps_comments_and_refuses_nonsense() {
        let dir = std::env::temp_dir().join(format!("focus-dff-breathing-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("focusd.toml");
        std::fs::write(&path, "# mine\n[dff]\n# keep\nwindow-px = 11\n").unwrap();
        write_breathing(&path, 2.0e-4).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("# mine") && text.contains("# keep") && text.contains("window-px = 11")
        );
        let cfg = Config::from_toml(&text, &path).unwrap();
        assert!((cfg.dff.breathing_per_control - 2.0e-4).abs() < 1e-12);
        let e = write_breathing(&path, 0.5).unwrap_err();
        assert!(format!("{e:#}").contains("breathing-per-control"), "{e:#}");
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            text,
            "file untouched"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
