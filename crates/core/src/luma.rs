//! ITU-R BT.601 luma, the one brightness every part measures (focus measures, settle and
//! breathing calibration, test checks), on the 0–255 scale of 8-bit RGB.

#![expect(
    clippy::inline_always,
    reason = "the focus measures call these from inside a pulp-dispatched SIMD pass; a plain \
              #[inline] would leave them at the SSE2 baseline"
)]

use crate::format::SliceFormat;

/// The BT.601 weights of R, G and B.
pub const BT601_WEIGHTS: [f32; 3] = [0.299, 0.587, 0.114];

/// Luma of one 8-bit RGB pixel, grey levels 0–255.
#[inline(always)]
#[must_use]
pub fn luma(r: u8, g: u8, b: u8) -> f32 {
    BT601_WEIGHTS[0] * f32::from(r)
        + BT601_WEIGHTS[1] * f32::from(g)
        + BT601_WEIGHTS[2] * f32::from(b)
}

/// Luma of a BT.601 limited-range `Y` byte (16–235), rescaled to the 0–255 scale of
/// [`luma`] so noise floors mean the same for RGB and YUYV slices.
#[inline(always)]
#[must_use]
pub fn luma_from_limited_y(y: u8) -> f32 {
    const SCALE: f32 = 255.0 / 219.0;
    (f32::from(y) - 16.0) * SCALE
}

/// The limited-range `Y` byte of a luma value (the inverse of [`luma_from_limited_y`], rounded).
#[must_use]
pub fn limited_y(luma: f32) -> u8 {
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "clamped to 16..=235 first"
    )]
    let y = (16.0 + luma * 219.0 / 255.0).round().clamp(16.0, 235.0) as u8;
    y
}

/// Converts one packed row of `out.len()` pixels to luma. The chroma bytes of YUYV are never
/// read.
#[inline(always)]
pub fn luma_row(format: SliceFormat, bytes: &[u8], out: &mut [f32]) {
    match format {
        SliceFormat::Rgb24 => {
            for (o, px) in out.iter_mut().zip(bytes.chunks_exact(3)) {
                *o = luma(px[0], px[1], px[2]);
            }
        }
        SliceFormat::Yuyv => {
            for (o, px) in out.iter_mut().zip(bytes.chunks_exact(2)) {
                *o = luma_from_limited_y(px[0]);
            }
        }
    }
}

/// Luma of every `step`-th pixel of every `step`-th row of a packed RGB24 image `width_px`
/// wide, row-major.
#[must_use]
pub fn sample_luma(rgb: &[u8], width_px: usize, step: usize) -> Vec<f32> {
    let step = step.max(1);
    if width_px == 0 {
        return Vec::new();
    }
    rgb.chunks_exact(width_px * 3)
        .step_by(step)
        .flat_map(|row| {
            row.chunks_exact(3)
                .step_by(step)
                .map(|p| luma(p[0], p[1], p[2]))
        })
        .collect()
}

/// Mean luma of a packed RGB24 image `width_px` wide over every `step`-th pixel of every
/// `step`-th row (0 for an empty image).
#[must_use]
pub fn mean_luma(rgb: &[u8], width_px: usize, step: usize) -> f64 {
    let samples = sample_luma(rgb, width_px, step);
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let n = samples.len().max(1) as f64;
    samples.iter().map(|&l| f64::from(l)).sum::<f64>() / n
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_colours_have_their_bt601_luma() {
        assert!((luma(255, 255, 255) - 255.0).abs() < 1e-3);
        assert!((luma(255, 0, 0) - 76.245).abs() < 1e-3);
        assert!((luma(0, 255, 0) - 149.685).abs() < 1e-3);
        assert!((luma(0, 0, 255) - 29.07).abs() < 1e-3);
        let rgb = [255, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255];
        assert!((mean_luma(&rgb, 2, 1) - 127.5).abs() < 1e-3);
        assert_eq!(sample_luma(&rgb, 2, 2).len(), 1);
    }

    #[test]
    fn limited_range_y_maps_to_the_rgb_scale_and_back() {
        assert!(luma_from_limited_y(16).abs() < 1e-6);
        assert!((luma_from_limited_y(235) - 255.0).abs() < 1e-3);
        for y in 16..=235u8 {
            assert_eq!(limited_y(luma_from_limited_y(y)), y);
        }
        let mut out = [0.0; 2];
        luma_row(SliceFormat::Yuyv, &[235, 128, 16, 128], &mut out);
        assert!((out[0] - 255.0).abs() < 1e-3 && out[1].abs() < 1e-6);
    }
}
