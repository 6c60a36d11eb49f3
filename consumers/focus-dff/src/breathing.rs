//! `focus-dff calibrate-breathing`: measures the focus breathing of the lens from the stacks
//! alone (neighbouring slices' relative scale) and optionally writes
//! `camera.breathing-per-control` into the config file (the daemon stamps it into every stack
//! from its next start).

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::anyhow;
use focusd_core::config::{edit, Config};
use focusd_dff::breathing::{fit_breathing, stack_estimates, BreathingFit};
use focusd_node::process::{self, Exit, Failure, OrExit};
use focusd_node::StackSubscriber;
use focusd_shm_schema::ServiceNames;

use crate::common;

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
    Failure::new(Exit::Runtime, e)
}

/// What the stacks said about the lens and the sweep.
#[derive(Debug, Clone, Copy)]
struct Seen {
    /// Controls swept (min, max) and the reference control of the model.
    swept: (i32, i32, i32),
    /// The lens model's control range, when the stacks carry one.
    lens_range: Option<(i32, i32)>,
    /// The breathing the stacks already carry (exact on the simulator).
    stack_breathing: Option<f64>,
}

/// `focus-dff calibrate-breathing`.
pub fn calibrate_breathing(cfg: &Config, opts: &BreathingOptions) -> Result<(), Failure> {
    if opts.stacks == 0 {
        return Err(Failure::new(
            Exit::Config,
            anyhow!("--stacks must be at least 1"),
        ));
    }
    crate::check_timeout(opts.timeout)?;
    let names = ServiceNames::new(&cfg.publish.prefix).or_exit(Exit::Config)?;
    let node = process::node("focus-dff-breathing", cfg)?;
    let mut sub = StackSubscriber::new(&names, cfg.publish.subscriber_buffer);
    tracing::info!(stacks = opts.stacks, prefix = %cfg.publish.prefix, "measuring focus breathing");
    let deadline = Instant::now() + opts.timeout;
    let mut estimates = Vec::new();
    let mut stacks = 0;
    let mut seen: Option<Seen> = None;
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
        let sv = common::focal_stack(&view, &controls).map_err(runtime)?;
        let lens = view.lens();
        let reference = lens.map_or_else(
            || controls.iter().copied().min().unwrap_or(0),
            |(l, _)| l.focus.control_min,
        );
        let (cx, cy) = view
            .intrinsics()
            .map_or((f64::from(h.width) / 2.0, f64::from(h.height) / 2.0), |k| {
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
        seen = Some(Seen {
            swept: seen.map_or((lo, hi, reference), |s| {
                (s.swept.0.min(lo), s.swept.1.max(hi), reference)
            }),
            lens_range: lens.map(|(l, _)| (l.focus.control_min, l.focus.control_max)),
            stack_breathing: lens.map(|(_, b)| b),
        });
        stacks += 1;
    }
    let fit = fit_breathing(&estimates).ok_or_else(|| {
        runtime(anyhow!(
            "no slice pair gave a scale estimate: the scene needs texture (point the camera at a \
             textured, static scene)"
        ))
    })?;
    if let Some(s) = &seen {
        print_report(&fit, stacks, s);
    }
    if let Some(path) = &opts.write {
        write_breathing(path, fit.per_control).map_err(crate::calibrate::edit_failure)?;
        println!(
            "wrote camera.breathing-per-control into {}; restart focusd to stamp it into the stacks",
            path.display()
        );
    }
    Ok(())
}

/// Prints the fit, and its error against the breathing the stacks already carry (the exact
/// one on the simulator).
fn print_report(fit: &BreathingFit, stacks: usize, seen: &Seen) {
    let k = fit.per_control;
    let (lo, hi, reference) = seen.swept;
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
    if let (Some(exact), Some((c0, c1))) = (seen.stack_breathing, seen.lens_range) {
        let span = f64::from(c1 - c0);
        if exact == 0.0 {
            println!(
                "  the stacks carry no breathing; measured total {:.4} % over the lens range {c0}–{c1}",
                100.0 * k.abs() * span
            );
        } else {
            println!(
                "  against the stacks' own breathing-per-control {exact:.4e}: error {:.2} %",
                100.0 * (k - exact).abs() / exact.abs()
            );
        }
    }
}

/// Writes `camera.breathing-per-control` into the TOML file at `path`, keeping every other
/// line and comment; refuses a result that does not validate.
///
/// # Errors
/// [`edit::EditError`]; the file is unchanged then.
pub fn write_breathing(path: &Path, per_control: f64) -> Result<Config, edit::EditError> {
    edit::edit(path, |doc| {
        edit::table(doc, "camera")["breathing-per-control"] = edit::float(per_control);
    })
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
        let cfg = write_breathing(&path, 2.0e-4).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("# mine") && text.contains("# keep") && text.contains("window-px = 11")
        );
        assert!((cfg.camera.breathing_per_control - 2.0e-4).abs() < 1e-12);
        let e = write_breathing(&path, 0.5).unwrap_err();
        assert!(e.to_string().contains("breathing-per-control"), "{e}");
        assert_eq!(
            std::fs::read_to_string(&path).unwrap(),
            text,
            "file untouched"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
