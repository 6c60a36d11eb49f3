//! What the consumer loop and the calibration share: configuration mapping, schema ↔ optics
//! conversions, the stack checks and the ground-truth score.

use anyhow::{bail, Context, Result};
use focus_dff::{BandConfig, DffConfig, FocusMeasure};
use focusd_core::config::{self, Config, DffLensConfig};
use focusd_core::device::Intrinsics;
use focusd_core::optics::{FocusModel, LensModel, ThinLens};
use focusd_node::convert::{intrinsics_from_schema, lens_from_schema};
use focusd_shm_schema::{StackHeader, FLAG_INTRINSICS, FLAG_LENS};

/// Default configuration file.
pub const DEFAULT_CONFIG: &str = "/etc/focusd/focusd.toml";

/// Loads `path`, else the default file when present, else built-in defaults; applies `prefix`.
pub fn load_config(path: Option<&std::path::Path>, prefix: Option<&str>) -> Result<Config> {
    let mut cfg = match path {
        Some(p) => Config::load(p)?,
        None if std::path::Path::new(DEFAULT_CONFIG).exists() => {
            Config::load(std::path::Path::new(DEFAULT_CONFIG))?
        }
        None => {
            tracing::info!("no --config and no {DEFAULT_CONFIG}: using built-in defaults");
            Config::default()
        }
    };
    if let Some(p) = prefix {
        p.clone_into(&mut cfg.publish.prefix);
    }
    cfg.validate()?;
    Ok(cfg)
}

/// The focus measure a `[dff] measure` name means.
pub fn measure(name: &str) -> Result<FocusMeasure> {
    Ok(match name {
        "sml" => FocusMeasure::ModifiedLaplacian,
        "tenengrad" => FocusMeasure::Tenengrad,
        "laplacian-variance" => FocusMeasure::VarianceOfLaplacian,
        "grey-variance" => FocusMeasure::GreyLevelVariance,
        other => FocusMeasure::from_name(other).with_context(|| {
            format!("dff.measure {other:?} is unknown; use sml, tenengrad, laplacian-variance or grey-variance")
        })?,
    })
}

/// The depth-from-focus settings `[dff]` describes.
pub fn dff_config(d: &config::DffConfig) -> Result<DffConfig> {
    let m = measure(&d.measure)?;
    let base = DffConfig::for_measure(m);
    Ok(DffConfig {
        window_px: d.window_px,
        step_px: d.step_px,
        min_energy: d.min_energy.unwrap_or(base.min_energy),
        min_confidence: d.min_confidence,
        bands: BandConfig {
            count: d.bands,
            quantile: d.band_quantile,
            min_pixels: d.band_min_pixels,
            rows: None,
        },
        threads: d.threads,
        ..base
    })
}

/// The optics lens model of `[dff.lens]` (unknown f-number / pixel pitch are NaN: depth does
/// not use them).
pub fn lens_from_config(l: &DffLensConfig) -> LensModel {
    LensModel {
        lens: ThinLens {
            focal_length_mm: l.focal_length_mm,
            f_number: l.f_number.unwrap_or(f64::NAN),
            pixel_pitch_um: l.pixel_pitch_um.unwrap_or(f64::NAN),
        },
        focus: FocusModel {
            control_min: l.control_min,
            control_max: l.control_max,
            sensor_distance_at_min_mm: l.sensor_distance_at_min_mm,
            sensor_distance_at_max_mm: l.sensor_distance_at_max_mm,
        },
    }
}

/// Where the lens model of a stack came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LensSource {
    /// `[dff.lens]` in the config (calibrated).
    Config,
    /// The stack header (the simulator, or a daemon that knows its lens).
    Stack,
}

/// The lens model to use for a stack: `[dff.lens]` overrides the stack's own.
pub fn lens_for(cfg: &config::DffConfig, h: &StackHeader) -> Option<(LensModel, LensSource)> {
    if let Some(l) = &cfg.lens {
        return Some((lens_from_config(l), LensSource::Config));
    }
    (h.flags & FLAG_LENS != 0).then(|| (lens_from_schema(&h.lens), LensSource::Stack))
}

/// The webcam intrinsics of a `width × height` image: the stack's (scaled if they describe
/// another resolution), else a pinhole from the lens (focal length / pixel pitch, centred).
pub fn webcam_intrinsics(h: &StackHeader, lens: Option<&LensModel>) -> Option<Intrinsics> {
    let (w, ht) = (h.width, h.height);
    if h.flags & FLAG_INTRINSICS != 0 && h.intrinsics.fx > 0.0 && h.intrinsics.width > 0 {
        let mut k = intrinsics_from_schema(&h.intrinsics);
        if k.width != w || k.height != ht {
            let (sx, sy) = (
                f64::from(w) / f64::from(k.width),
                f64::from(ht) / f64::from(k.height.max(1)),
            );
            k.fx *= sx;
            k.cx *= sx;
            k.fy *= sy;
            k.cy *= sy;
            k.width = w;
            k.height = ht;
        }
        return Some(k);
    }
    let f_px = lens?.lens.focal_length_px();
    (f_px.is_finite() && f_px > 0.0).then(|| Intrinsics {
        width: w,
        height: ht,
        fx: f_px,
        fy: f_px,
        cx: f64::from(w) / 2.0,
        cy: f64::from(ht) / 2.0,
        distortion: [0.0; 5],
    })
}

/// The next stack for a calibration command, waiting at most until `deadline`. `Ok(None)`:
/// nothing yet, call again. After the deadline the error is `too_late()`'s sentence (what did
/// not arrive and what to check); SIGTERM/SIGINT end the wait with "interrupted".
pub fn next_calibration_stack(
    sub: &mut focusd_node::StackSubscriber,
    node: &focusd_node::ipc::IpcNode,
    deadline: std::time::Instant,
    too_late: impl FnOnce() -> String,
) -> Result<Option<focusd_node::ReceivedStack>> {
    if std::time::Instant::now() > deadline {
        bail!("{}", too_late());
    }
    match sub.next(node, std::time::Duration::from_millis(500)) {
        Ok(focusd_node::Next::Stack(s)) => Ok(Some(s)),
        Ok(focusd_node::Next::Idle) => Ok(None),
        Err(focusd_node::ConsumerError::Terminated) => bail!("interrupted before the fit"),
        Err(e) => Err(e.into()),
    }
}

/// The focus-breathing alignment `[dff] breathing-per-control` asks for, about the principal
/// point of `cam` (the image centre without intrinsics), from the lens model's `control_min`.
pub fn breathing_alignment(
    d: &config::DffConfig,
    lens: &LensModel,
    cam: Option<&Intrinsics>,
    width: u32,
    height: u32,
    controls: &[i32],
) -> Option<focus_dff::SliceAlignment> {
    if d.breathing_per_control == 0.0 {
        return None;
    }
    let (cx, cy) = cam.map_or((f64::from(width) / 2.0, f64::from(height) / 2.0), |k| {
        (k.cx, k.cy)
    });
    #[expect(clippy::cast_possible_truncation, reason = "pixel coordinates")]
    Some(focus_dff::SliceAlignment::for_breathing(
        [cx as f32, cy as f32],
        d.breathing_per_control,
        lens.focus.control_min,
        controls,
    ))
}

/// The depth-from-focus pixel format of a stack's fourcc, or a sentence naming the fix.
pub fn pixel_format(fourcc: u32) -> Result<focus_dff::PixelFormat> {
    match fourcc {
        focusd_shm_schema::FOURCC_RGB24 => Ok(focus_dff::PixelFormat::Rgb24),
        focusd_shm_schema::FOURCC_YUYV => Ok(focus_dff::PixelFormat::Yuyv),
        other => Err(anyhow::anyhow!(
            "pixel format {} is neither RGB3 nor YUYV; set camera.pixel-format to one of them",
            focusd_shm_schema::fourcc_name(other)
        )),
    }
}

/// A depth-from-focus view of a stack's slices.
pub fn stack_view<'a>(
    view: &focusd_shm_schema::StackView<'a>,
    controls: &'a [i32],
) -> Result<focus_dff::StackView<'a>> {
    let h = view.header();
    let format = pixel_format(h.pixel_format)?;
    Ok(focus_dff::StackView::with_format(
        view.slices_bytes(),
        h.width,
        h.height,
        h.row_stride_bytes as usize,
        controls,
        format,
    )?)
}

/// The focus control of each slice (the value the device reported back), checked: at least
/// three slices sweeping in one direction.
pub fn controls(view: &focusd_shm_schema::StackView<'_>) -> Result<Vec<i32>> {
    let c: Vec<i32> = view.slice_meta().iter().map(|m| m.focus_readback).collect();
    if c.len() < 3 {
        bail!(
            "the stack has {} slices; depth from focus needs at least 3 (raise sweep.slices)",
            c.len()
        );
    }
    let up = c[1] > c[0];
    if let Some(i) = c
        .windows(2)
        .position(|p| if up { p[1] <= p[0] } else { p[1] >= p[0] })
    {
        bail!(
            "focus readbacks {:?} do not sweep in one direction (slice {} is {} after {}); depth from focus needs distinct, monotonic focus positions",
            c,
            i + 1,
            c[i + 1],
            c[i]
        );
    }
    Ok(c)
}

/// `AbsRel` over pixels with a depth and a ground truth, and the fraction of all pixels that
/// have a depth.
#[derive(Debug, Clone, Copy, Default)]
pub struct Score {
    /// Mean of |d − t| / t over scored pixels.
    pub abs_rel: f64,
    /// Pixels with a depth over all pixels.
    pub coverage: f64,
}

/// Scores `depth` against `truth` (`0.0` invalid in both).
pub fn score(depth: &[f32], truth: &[f32]) -> Score {
    let (mut err, mut n, mut valid) = (0.0_f64, 0_u64, 0_u64);
    for (&d, &t) in depth.iter().zip(truth) {
        if d > 0.0 {
            valid += 1;
            if t > 0.0 && t.is_finite() {
                err += f64::from((d - t).abs() / t);
                n += 1;
            }
        }
    }
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    Score {
        abs_rel: if n == 0 { f64::NAN } else { err / n as f64 },
        coverage: valid as f64 / depth.len().max(1) as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_names_map_to_measures() {
        assert_eq!(measure("sml").unwrap(), FocusMeasure::ModifiedLaplacian);
        assert_eq!(
            measure("laplacian-variance").unwrap(),
            FocusMeasure::VarianceOfLaplacian
        );
        assert_eq!(
            measure("grey-variance").unwrap(),
            FocusMeasure::GreyLevelVariance
        );
        assert!(measure("fft").is_err());
    }

    #[test]
    fn score_counts_invalid_as_uncovered() {
        let s = score(&[1.0, 0.0, 2.2, 0.0], &[1.0, 1.0, 2.0, 0.0]);
        assert!((s.abs_rel - 0.05).abs() < 1e-6, "{s:?}");
        assert!((s.coverage - 0.5).abs() < 1e-9);
    }
}
