//! The sensor's noise, estimated from the stack itself, and what it does to a focus measure.
//!
//! **Estimate** (no calibration target): Immerkær's operator
//! `[1 −2 1; −2 4 −2; 1 −2 1]` on luma cancels every image structure up to a plane (and most
//! of any smooth texture) and turns white noise of standard deviation `σ` into a zero-mean
//! signal of standard deviation `6σ`. Its median absolute value over a sparse grid of the
//! slice, divided by `6 · 0.6745` (the median of `|N(0, 1)|`), is a robust `σ`: edges and
//! texture raise only the tail the median ignores, though a slice whose whole view is sharp
//! and finely textured still reads high. A second estimate per pair of neighbouring slices,
//! from the difference of their responses, sees no texture wherever the focus change did not
//! alter the image (`pair_sigma`). Each slice reports the smallest of its own and its two
//! pairs' (texture can only raise either); the stack's noise is the median over the pairs,
//! which the few pairs whose focus change altered most of the image cannot move.
//!
//! **Response**: what each focus measure's window mean reads on white noise of `σ` alone,
//! from the measure's stencil: the modified Laplacian `2 · √6 · √(2/π) · σ` (each of its two
//! terms is a normal of variance `6σ²`), Tenengrad `24 σ²` (two Sobel kernels with squared
//! weights summing to 12), the variance of the 4-neighbour Laplacian `20 σ²`, the grey-level
//! variance `σ²`. The depth-from-focus driver subtracts it from the focus curve before the
//! confidence and scales the noise floor with it.

use focusd_core::config::FocusMeasure;
use focusd_core::luma::luma_row;

use crate::measure::ImageGeom;

/// Rows between sampled rows of the estimate, at most (fewer on small images, so that an
/// estimate rests on about [`TARGET_SAMPLES`] samples where the image has them).
const ROW_STRIDE: usize = 6;
/// Samples an estimate aims for.
const TARGET_SAMPLES: usize = 20_000;
/// Columns between sampled pixels of a sampled row.
const COL_STRIDE: usize = 2;
/// The median of `|N(0, 1)|`.
const MEDIAN_ABS_NORMAL: f32 = 0.674_49;

/// Scratch for [`estimate_sigma`]: three luma rows, the operator's response at every sample
/// and the absolute values being ranked.
#[derive(Debug, Default)]
pub(crate) struct NoiseScratch {
    rows: [Vec<f32>; 3],
    /// Immerkær's response at each sample point, signed (kept for [`pair_sigma`]).
    pub(crate) response: Vec<f32>,
    samples: Vec<f32>,
}

/// Robust standard deviation (grey levels of luma) of the white noise in one slice; `None`
/// for an image smaller than 3×3. Leaves the operator's response at every sample in
/// `scratch.response` for [`pair_sigma`].
#[expect(
    clippy::many_single_char_names,
    reason = "the image's w, h, x, y and the response r"
)]
pub(crate) fn estimate_sigma(
    slice: &[u8],
    geom: ImageGeom,
    scratch: &mut NoiseScratch,
) -> Option<f32> {
    let (w, h) = (geom.width, geom.height);
    scratch.response.clear();
    if w < 3 || h < 3 {
        return None;
    }
    for row in &mut scratch.rows {
        row.resize(w, 0.0);
    }
    let row_stride = (h * (w / COL_STRIDE) / TARGET_SAMPLES).clamp(1, ROW_STRIDE);
    let mut y = 1;
    while y + 1 < h {
        for (k, row) in scratch.rows.iter_mut().enumerate() {
            luma_row(geom.format, geom.row(slice, y + k - 1), row);
        }
        let [up, mid, down] = &scratch.rows;
        let mut x = 1;
        while x + 1 < w {
            let r = (up[x - 1] + up[x + 1] + down[x - 1] + down[x + 1])
                - 2.0 * (up[x] + down[x] + mid[x - 1] + mid[x + 1])
                + 4.0 * mid[x];
            scratch.response.push(r);
            x += COL_STRIDE;
        }
        y += row_stride;
    }
    scratch.samples.clear();
    scratch
        .samples
        .extend(scratch.response.iter().map(|r| r.abs()));
    median(&mut scratch.samples).map(|m| m / (6.0 * MEDIAN_ABS_NORMAL))
}

/// The same estimate from the difference of two slices of one sweep: the scene is the same
/// and only the focus moved, so wherever the blur barely changed between them (most pixels,
/// in a fine sweep or with a webcam's deep depth of field) the difference is the two frames'
/// noise alone, `√2 σ`, free of the texture that biases a single slice. `None` when the two
/// responses differ in length.
pub(crate) fn pair_sigma(a: &[f32], b: &[f32], samples: &mut Vec<f32>) -> Option<f32> {
    if a.len() != b.len() {
        return None;
    }
    samples.clear();
    samples.extend(a.iter().zip(b).map(|(x, y)| (x - y).abs()));
    median(samples).map(|m| m / (6.0 * MEDIAN_ABS_NORMAL * std::f32::consts::SQRT_2))
}

/// The median (upper middle) of `v`, reordering it; `None` when empty.
pub(crate) fn median(v: &mut [f32]) -> Option<f32> {
    let n = v.len();
    if n == 0 {
        return None;
    }
    let (_, m, _) = v.select_nth_unstable_by(n / 2, f32::total_cmp);
    Some(*m)
}

/// The window mean a focus measure reads on white luma noise of `sigma` grey levels alone.
#[must_use]
pub fn noise_response(measure: FocusMeasure, sigma: f32) -> f32 {
    match measure {
        // 2 · √6 · √(2/π)
        FocusMeasure::ModifiedLaplacian => 3.908_8 * sigma,
        FocusMeasure::Tenengrad => 24.0 * sigma * sigma,
        FocusMeasure::VarianceOfLaplacian => 20.0 * sigma * sigma,
        FocusMeasure::GreyLevelVariance => sigma * sigma,
    }
}

/// How many times [`noise_response`] a pixel's peak must exceed to count as texture: 15 %
/// above the largest window mean (9 pixels) measured on 300 000 pixels of white noise — 1.41×
/// for the modified Laplacian, 2.04× Tenengrad, 2.18× variance of Laplacian, 1.75× grey-level
/// variance (the squared measures fluctuate more).
#[must_use]
pub fn noise_floor_ratio(measure: FocusMeasure) -> f32 {
    match measure {
        FocusMeasure::ModifiedLaplacian => 1.6,
        FocusMeasure::Tenengrad => 2.35,
        FocusMeasure::VarianceOfLaplacian => 2.5,
        FocusMeasure::GreyLevelVariance => 2.0,
    }
}

/// Standard deviation of a focus measure's window mean on white noise, in units of its mean
/// ([`noise_response`]), for a window of `window_px`: measured at 9 pixels on 300 000 pixels
/// (modified Laplacian 0.098, Tenengrad 0.22, variance of Laplacian 0.24, grey-level variance
/// 0.17) and scaled with the window's side (the number of independent samples grows with its
/// area). How much a focus curve wanders from slice to slice on a noisy sensor.
#[must_use]
pub fn noise_fluctuation(measure: FocusMeasure, window_px: u32) -> f32 {
    let at_9 = match measure {
        FocusMeasure::ModifiedLaplacian => 0.098,
        FocusMeasure::Tenengrad => 0.22,
        FocusMeasure::VarianceOfLaplacian => 0.24,
        FocusMeasure::GreyLevelVariance => 0.17,
    };
    #[expect(clippy::cast_precision_loss, reason = "window sides ≤ 63")]
    let scale = 9.0 / window_px.max(1) as f32;
    at_9 * scale
}

#[cfg(test)]
#[expect(
    clippy::cast_precision_loss,
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss,
    reason = "test arithmetic on small images"
)]
mod tests {
    use super::*;
    use crate::measure::measure_image;
    use focusd_core::format::SliceFormat;

    /// Deterministic standard normals (Box–Muller over a 64-bit LCG).
    fn normals(seed: u64) -> impl Iterator<Item = f32> {
        let mut s = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        let mut next = move || {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((s >> 11) as f64 + 0.5) / (1u64 << 53) as f64
        };
        std::iter::from_fn(move || {
            let (u, v) = (next(), next());
            Some(((-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()) as f32)
        })
    }

    /// A grey RGB image: `base(x, y)` plus noise of `sigma` on every channel (the same value
    /// on all three, so luma noise is `sigma` too), rounded to 8 bits.
    fn image(w: usize, h: usize, sigma: f32, base: impl Fn(usize, usize) -> f32) -> Vec<u8> {
        let mut noise = normals(7);
        let mut out = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let v = (base(x, y) + sigma * noise.next().unwrap())
                    .round()
                    .clamp(0.0, 255.0) as u8;
                out.extend([v, v, v]);
            }
        }
        out
    }

    fn geom(w: usize, h: usize) -> ImageGeom {
        ImageGeom {
            width: w,
            height: h,
            row_stride_bytes: 3 * w,
            format: SliceFormat::Rgb24,
        }
    }

    #[test]
    fn the_estimate_recovers_the_noise_on_flat_and_on_textured_images() {
        let (w, h) = (320, 240);
        let mut scratch = NoiseScratch::default();
        for sigma in [1.5_f32, 3.0, 6.0] {
            let flat = image(w, h, sigma, |_, _| 128.0);
            let est = estimate_sigma(&flat, geom(w, h), &mut scratch).unwrap();
            assert!((est / sigma - 1.0).abs() < 0.1, "flat σ {sigma}: {est}");
            // Smooth texture (a slice out of focus) and sharp edges on a fifth of the image
            // move the robust estimate little.
            let textured = image(w, h, sigma, |x, y| {
                let smooth = 128.0 + 60.0 * ((x as f32) * 0.05).sin() * ((y as f32) * 0.04).cos();
                if x < w / 5 && (x / 4 + y / 4) % 2 == 0 {
                    smooth + 50.0
                } else {
                    smooth
                }
            });
            let est = estimate_sigma(&textured, geom(w, h), &mut scratch).unwrap();
            assert!((est / sigma - 1.0).abs() < 0.2, "textured σ {sigma}: {est}");
        }
        assert_eq!(estimate_sigma(&[0; 6], geom(2, 1), &mut scratch), None);
    }

    #[test]
    fn every_measure_wanders_by_its_stated_fluctuation_on_noise() {
        let (w, h) = (320, 240);
        let noisy = image(w, h, 4.0, |_, _| 128.0);
        for measure in FocusMeasure::ALL {
            for window in [9_usize, 15] {
                let m = measure_image(&noisy, w, h, measure, window, 2);
                // Window means on a grid a window apart: independent samples.
                let v: Vec<f32> = (window..h - window)
                    .step_by(window)
                    .flat_map(|y| (window..w - window).step_by(window).map(move |x| (x, y)))
                    .map(|(x, y)| m[y * w + x])
                    .collect();
                let mean = v.iter().sum::<f32>() / v.len() as f32;
                let sd =
                    (v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / v.len() as f32).sqrt();
                let stated =
                    noise_fluctuation(measure, window as u32) * noise_response(measure, 4.0);
                assert!(
                    (sd / stated - 1.0).abs() < 0.35,
                    "{measure:?} window {window}: measured {sd}, stated {stated}"
                );
            }
        }
    }

    #[test]
    fn every_measure_reads_its_stated_response_on_noise() {
        let (w, h) = (200, 160);
        for sigma in [2.0_f32, 5.0] {
            let noisy = image(w, h, sigma, |_, _| 128.0);
            for measure in FocusMeasure::ALL {
                let m = measure_image(&noisy, w, h, measure, 9, 2);
                // Away from the replicated borders.
                let inner: Vec<f32> = (10..h - 10)
                    .flat_map(|y| m[y * w + 10..y * w + w - 10].to_vec())
                    .collect();
                let mean = inner.iter().sum::<f32>() / inner.len() as f32;
                let expected = noise_response(measure, sigma);
                assert!(
                    (mean / expected - 1.0).abs() < 0.12,
                    "{measure:?} σ {sigma}: measured {mean}, stated {expected}"
                );
            }
        }
    }
}
