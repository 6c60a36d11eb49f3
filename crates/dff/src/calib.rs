//! Lens focus calibration: fit the focus-control → lens-to-sensor distance model from pairs of
//! (focus-peak control, true depth) gathered over many pixels and stacks.
//!
//! The model ([`FocusModel`]) says the lens-to-sensor distance `v` is linear in the control.
//! A true depth `s` (from the depth sensor) gives the `v` that focuses it through the thin-lens
//! equation, `v = f·s / (s − f)`, so each pair is one point `(v, c)` on a straight line
//! `c = α + β·v`. The error lives in the control (where depth from focus found the peak), so the
//! line is fitted with residuals in control units: RANSAC on pairs of samples picks the line
//! with the most inliers (deterministic seed), then least squares on the inliers, re-selecting
//! inliers until they no longer change. The line then gives `v` at the two ends of the control
//! range.

use focusd_core::optics::{FocusModel, LensModel, MIN_SENSOR_DISTANCE_PER_FOCAL_LENGTH};

/// One observation: the focus control at which a pixel was sharpest and its true depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocusSample {
    /// Focus control at the peak (fractional, interpolated).
    pub control: f64,
    /// True depth of the pixel in metres (depth sensor, in the webcam frame).
    pub depth_m: f64,
}

/// Fit settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocusFitConfig {
    /// A sample is an inlier when its control is within this of the line.
    pub inlier_threshold_control: f64,
    /// RANSAC hypotheses.
    pub iterations: u32,
    /// Seed of the sample picker (the fit is deterministic for a seed).
    pub seed: u64,
    /// The fit fails when fewer than this fraction of the samples are inliers.
    pub min_inlier_fraction: f64,
}

impl Default for FocusFitConfig {
    fn default() -> Self {
        Self {
            inlier_threshold_control: 3.0,
            iterations: 256,
            seed: 0x5eed_f0c5,
            min_inlier_fraction: 0.3,
        }
    }
}

/// A fitted focus model and how well it explains the samples.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocusFit {
    /// The model, over the given control range.
    pub model: FocusModel,
    /// Samples within the inlier threshold of the final line.
    pub inliers: usize,
    /// Samples that entered the fit (finite, beyond the focal length).
    pub usable: usize,
    /// Root-mean-square control residual over the inliers.
    pub rms_residual_control: f64,
}

/// Why the focus model could not be fitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FocusFitError {
    /// Not enough usable samples.
    #[error("only {usable} usable focus samples (finite control, depth beyond the {focal_length_mm} mm focal length); collect samples from more pixels or stacks")]
    TooFewSamples {
        /// Usable samples.
        usable: usize,
        /// Focal length used.
        focal_length_mm: f64,
    },
    /// All samples at (nearly) one depth or one control: the line is undetermined.
    #[error("the focus samples span no range of depth or control; calibrate against a scene with objects at several distances")]
    Degenerate,
    /// The best line explains too few samples.
    #[error("the best focus line explains only {inliers} of {usable} samples (threshold {threshold} control units); check the depth-sensor registration or raise the threshold")]
    TooFewInliers {
        /// Inliers of the best line.
        inliers: usize,
        /// Usable samples.
        usable: usize,
        /// Inlier threshold.
        threshold: f64,
    },
    /// The control range is empty.
    #[error("the control range [{0}, {1}] is empty; give the camera's focus control range")]
    ControlRange(i32, i32),
}

/// Lens-to-sensor distance (mm) that focuses at `depth_m` for focal length `f_mm`.
fn sensor_distance_mm(f_mm: f64, depth_m: f64) -> f64 {
    let s = depth_m * 1000.0;
    f_mm * s / (s - f_mm)
}

/// Small deterministic generator (`SplitMix64`) for picking RANSAC samples.
struct SplitMix(u64);

impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: usize) -> usize {
        // n is a sample count; the modulo bias is irrelevant here.
        usize::try_from(self.next() % (n as u64)).unwrap_or(0)
    }
}

/// Least-squares line `c = a + b·v` through the selected points; `None` when degenerate.
fn least_squares(
    points: &[(f64, f64)],
    weights: &[f64],
    select: impl Fn(usize) -> bool,
) -> Option<(f64, f64)> {
    let (mut n, mut sw, mut sv, mut sc) = (0.0, 0.0, 0.0, 0.0);
    for (i, (&(v, c), &wt)) in points.iter().zip(weights).enumerate() {
        if select(i) {
            n += 1.0;
            sw += wt;
            sv += wt * v;
            sc += wt * c;
        }
    }
    if n < 2.0 || sw <= 0.0 {
        return None;
    }
    let (mv, mc) = (sv / sw, sc / sw);
    let (mut svv, mut svc) = (0.0, 0.0);
    for (i, (&(v, c), &wt)) in points.iter().zip(weights).enumerate() {
        if select(i) {
            svv += wt * (v - mv) * (v - mv);
            svc += wt * (v - mv) * (c - mc);
        }
    }
    if svv <= f64::EPSILON * mv * mv * sw {
        return None;
    }
    let b = svc / svv;
    Some((mc - b * mv, b))
}

/// Per-sample weights that give every well-populated range of inverse depth the same say:
/// samples are binned by sensor distance (linear in inverse depth) into [`DEPTH_BINS`] bins and
/// weighted by one over their bin's count, but never more than one over a quarter of an even
/// share (so a bin of a few stray samples does not outvote a plane). A scene is rarely spread
/// evenly in depth — a far wall can hold 80 % of the pixels — and an unweighted robust fit
/// then follows the crowd.
fn balance_weights(points: &[(f64, f64)]) -> Vec<f64> {
    let (lo, hi) = points
        .iter()
        .fold((f64::MAX, f64::MIN), |(lo, hi), &(v, _)| {
            (lo.min(v), hi.max(v))
        });
    let span = (hi - lo).max(f64::MIN_POSITIVE);
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        clippy::cast_precision_loss,
        reason = "bin indices of a small table"
    )]
    let bin = |v: f64| (((v - lo) / span) * (DEPTH_BINS as f64 - 1e-9)) as usize;
    let mut counts = [0_u32; DEPTH_BINS];
    for &(v, _) in points {
        counts[bin(v)] += 1;
    }
    #[expect(clippy::cast_precision_loss, reason = "sample counts")]
    let floor = (points.len() as f64 / (4.0 * DEPTH_BINS as f64)).max(1.0);
    points
        .iter()
        .map(|&(v, _)| 1.0 / f64::from(counts[bin(v)]).max(floor))
        .collect()
}

/// Bins of [`balance_weights`].
const DEPTH_BINS: usize = 24;

/// Whether the line `control = a + b · v` describes a lens that can exist: the control range
/// maps to sensor distances from a little beyond infinity focus (the configuration's own
/// lower bound) to unit magnification (v = 2f). Without this a nearly flat line through the
/// crowd of far pixels (whose peaks all sit within a few controls of infinity on a short
/// lens) puts v in the centimetres.
fn plausible_line(a: f64, b: f64, focal_length_mm: f64, controls: [i32; 2]) -> bool {
    let range = MIN_SENSOR_DISTANCE_PER_FOCAL_LENGTH * focal_length_mm..=2.0 * focal_length_mm;
    controls
        .iter()
        .all(|&c| range.contains(&((f64::from(c) - a) / b)))
}

/// Fits the focus model for a lens of focal length `focal_length_mm` whose control runs from
/// `control_min` to `control_max`.
///
/// # Errors
/// [`FocusFitError`] when the samples cannot determine the line.
pub fn fit_focus_model(
    samples: &[FocusSample],
    focal_length_mm: f64,
    control_min: i32,
    control_max: i32,
    cfg: &FocusFitConfig,
) -> Result<FocusFit, FocusFitError> {
    if control_min == control_max {
        return Err(FocusFitError::ControlRange(control_min, control_max));
    }
    let points: Vec<(f64, f64)> = samples
        .iter()
        .filter(|s| {
            s.control.is_finite() && s.depth_m.is_finite() && s.depth_m * 1000.0 > focal_length_mm
        })
        .map(|s| (sensor_distance_mm(focal_length_mm, s.depth_m), s.control))
        .collect();
    let usable = points.len();
    if usable < 2 {
        return Err(FocusFitError::TooFewSamples {
            usable,
            focal_length_mm,
        });
    }
    let thr = cfg.inlier_threshold_control;
    let weights = balance_weights(&points);
    let score = |a: f64, b: f64| -> f64 {
        points
            .iter()
            .zip(&weights)
            .filter(|&(&(v, c), _)| (c - a - b * v).abs() <= thr)
            .map(|(_, &wt)| wt)
            .sum()
    };
    let plausible =
        |a: f64, b: f64| plausible_line(a, b, focal_length_mm, [control_min, control_max]);
    let mut rng = SplitMix(cfg.seed);
    let mut best: Option<(f64, f64, f64)> = None;
    for _ in 0..cfg.iterations {
        let (first, second) = (rng.below(usable), rng.below(usable));
        let ((vi, ci), (vj, cj)) = (points[first], points[second]);
        let dv = vj - vi;
        if dv.abs() < 1e-9 {
            continue;
        }
        let slope = (cj - ci) / dv;
        let intercept = ci - slope * vi;
        if !plausible(intercept, slope) {
            continue;
        }
        let count = score(intercept, slope);
        if best.is_none_or(|(bn, _, _)| count > bn) {
            best = Some((count, intercept, slope));
        }
    }
    let (_, mut a, mut b) = best.ok_or(FocusFitError::Degenerate)?;
    let mut inlier = vec![false; usable];
    for _ in 0..20 {
        let mut changed = false;
        for (flag, &(v, c)) in inlier.iter_mut().zip(&points) {
            let now = (c - a - b * v).abs() <= thr;
            changed |= now != *flag;
            *flag = now;
        }
        if !changed {
            break;
        }
        match least_squares(&points, &weights, |i| inlier[i]) {
            Some((na, nb)) if plausible(na, nb) => (a, b) = (na, nb),
            // The refit left the lenses that exist: keep the last plausible line.
            Some(_) => break,
            None => return Err(FocusFitError::Degenerate),
        }
    }
    let inliers = inlier.iter().filter(|&&f| f).count();
    #[expect(clippy::cast_precision_loss, reason = "sample counts")]
    let fraction = inliers as f64 / usable as f64;
    if inliers < 2 || fraction < cfg.min_inlier_fraction || b == 0.0 {
        return Err(FocusFitError::TooFewInliers {
            inliers,
            usable,
            threshold: thr,
        });
    }
    let ss: f64 = points
        .iter()
        .zip(&inlier)
        .filter(|(_, &f)| f)
        .map(|(&(v, c), _)| (c - a - b * v).powi(2))
        .sum();
    #[expect(clippy::cast_precision_loss, reason = "sample counts")]
    let rms = (ss / inliers as f64).sqrt();
    let v_at = |c: i32| (f64::from(c) - a) / b;
    Ok(FocusFit {
        model: FocusModel {
            control_min,
            control_max,
            sensor_distance_at_min_mm: v_at(control_min),
            sensor_distance_at_max_mm: v_at(control_max),
        },
        inliers,
        usable,
        rms_residual_control: rms,
    })
}

/// Appends calibration samples from one depth-from-focus result and the registered true depth
/// (same pixel grid; `0.0` or non-finite is invalid), taking every `stride`-th pixel in both
/// directions where both are valid.
///
/// # Panics
/// When the three images are not all `width · height` long or `stride` is 0.
pub fn collect_samples(
    peak_control: &[f32],
    true_depth_m: &[f32],
    width: usize,
    stride: usize,
    out: &mut Vec<FocusSample>,
) {
    assert!(stride > 0, "stride must be at least 1");
    assert_eq!(peak_control.len(), true_depth_m.len());
    let height = peak_control.len() / width;
    for y in (0..height).step_by(stride) {
        for x in (0..width).step_by(stride) {
            let (c, d) = (peak_control[y * width + x], true_depth_m[y * width + x]);
            if c.is_finite() && d.is_finite() && d > 0.0 {
                out.push(FocusSample {
                    control: f64::from(c),
                    depth_m: f64::from(d),
                });
            }
        }
    }
}

/// Median relative depth error of `fitted` against `reference` over the focus distances of a
/// grid of controls across the range: a one-number summary of how well a calibration recovered
/// a known model.
#[must_use]
pub fn model_depth_error(fitted: &LensModel, reference: &LensModel, steps: u32) -> f64 {
    let (c0, c1) = (reference.focus.control_min, reference.focus.control_max);
    let mut errs: Vec<f64> = (0..=steps)
        .map(|k| f64::from(c0) + f64::from(c1 - c0) * f64::from(k) / f64::from(steps.max(1)))
        .filter_map(|c| {
            let (a, b) = (
                fitted.in_focus_distance_m(c),
                reference.in_focus_distance_m(c),
            );
            (a.is_finite() && b.is_finite()).then(|| ((a - b) / b).abs())
        })
        .collect();
    if errs.is_empty() {
        return f64::INFINITY;
    }
    errs.sort_by(f64::total_cmp);
    errs[errs.len() / 2]
}

#[cfg(test)]
#[expect(
    clippy::cast_precision_loss,
    reason = "test arithmetic on small images"
)]
mod tests {
    use super::*;
    use focusd_core::optics::ThinLens;

    fn webcam() -> LensModel {
        LensModel {
            lens: ThinLens {
                focal_length_mm: 3.67,
                f_number: 2.0,
                pixel_pitch_um: 3.0,
            },
            focus: FocusModel {
                control_min: 0,
                control_max: 250,
                sensor_distance_at_min_mm: 3.672,
                sensor_distance_at_max_mm: 3.80,
            },
        }
    }

    #[test]
    fn recovers_a_known_model_from_noisy_samples_with_outliers() {
        let truth = webcam();
        let mut rng = SplitMix(42);
        let mut uniform = || (rng.next() >> 11) as f64 / (1_u64 << 53) as f64;
        let mut samples = Vec::new();
        for i in 0..4000 {
            let depth_m = 0.15 + 3.0 * uniform();
            let c = truth.control_for_distance(depth_m);
            if !(0.0..=250.0).contains(&c) {
                continue;
            }
            let sample = if i % 3 == 0 {
                // A third are outliers: a peak anywhere in the range.
                FocusSample {
                    control: 250.0 * uniform(),
                    depth_m,
                }
            } else {
                FocusSample {
                    control: c + 2.0 * (uniform() - 0.5),
                    depth_m,
                }
            };
            samples.push(sample);
        }
        let fit = fit_focus_model(&samples, 3.67, 0, 250, &FocusFitConfig::default())
            .expect("fit succeeds");
        let m = fit.model;
        assert!((m.sensor_distance_at_min_mm - 3.672).abs() < 1e-3, "{m:?}");
        assert!((m.sensor_distance_at_max_mm - 3.80).abs() < 1e-3, "{m:?}");
        let fitted = LensModel { focus: m, ..truth };
        let err = model_depth_error(&fitted, &truth, 50);
        assert!(err < 0.01, "median depth error {err}");
        assert!(fit.rms_residual_control < 1.5, "{fit:?}");
        assert!(fit.inliers > samples.len() / 2, "{fit:?}");
    }

    #[test]
    fn far_pixels_crowding_near_infinity_do_not_flatten_the_fit() {
        // A short lens where most of the scene is far: beyond ~1.5 m everything peaks on the
        // first slices after infinity (control 5 of a 5-step sweep), whatever its depth; only
        // a few near pixels resolve.
        let truth = webcam();
        let mut rng = SplitMix(7);
        let mut uniform = || (rng.next() >> 11) as f64 / (1_u64 << 53) as f64;
        let mut samples = Vec::new();
        for i in 0..6000 {
            let near = i % 5 == 0;
            let depth_m = if near {
                0.15 + 0.6 * uniform()
            } else {
                1.5 + 6.0 * uniform()
            };
            let control = if near {
                truth.control_for_distance(depth_m) + 2.0 * (uniform() - 0.5)
            } else {
                5.0 + uniform() - 0.5
            };
            samples.push(FocusSample { control, depth_m });
        }
        let fit = fit_focus_model(&samples, 3.67, 0, 250, &FocusFitConfig::default())
            .expect("fit succeeds");
        let fitted = LensModel {
            focus: fit.model,
            ..truth
        };
        let err = model_depth_error(&fitted, &truth, 50);
        assert!(err < 0.05, "median depth error {err}: {:?}", fit.model);
        assert!(
            fit.model.sensor_distance_at_max_mm < 2.0 * 3.67,
            "{:?}",
            fit.model
        );
    }

    #[test]
    fn refuses_degenerate_samples() {
        let one_depth: Vec<FocusSample> = (0..10)
            .map(|i| FocusSample {
                control: f64::from(i),
                depth_m: 1.0,
            })
            .collect();
        assert!(fit_focus_model(&one_depth, 4.0, 0, 250, &FocusFitConfig::default()).is_err());
        assert!(matches!(
            fit_focus_model(&one_depth[..1], 4.0, 0, 250, &FocusFitConfig::default()),
            Err(FocusFitError::TooFewSamples { .. })
        ));
        assert!(matches!(
            fit_focus_model(&one_depth, 4.0, 5, 5, &FocusFitConfig::default()),
            Err(FocusFitError::ControlRange(5, 5))
        ));
    }

    #[test]
    fn collects_valid_pairs_only() {
        let pc = [1.0, f32::NAN, 3.0, 4.0];
        let td = [0.5, 0.6, 0.0, 0.8];
        let mut out = Vec::new();
        collect_samples(&pc, &td, 2, 1, &mut out);
        assert_eq!(out.len(), 2);
        assert!((out[1].control - 4.0).abs() < 1e-9 && (out[1].depth_m - 0.8).abs() < 1e-6);
    }
}
