//! Focus breathing: the image scale changes as the lens moves to focus.
//!
//! A lens focused by moving it away from the sensor magnifies the image in proportion to the
//! lens-to-sensor distance, which the focus model makes linear in the focus control. So the
//! magnification of the slice taken at control `c`, relative to the image at the reference
//! control `c_ref` (the lens model's `control_min`), is modelled as
//!
//! `m(c) = 1 + k · (c − c_ref)`
//!
//! with one calibrated constant `k` (`dff.breathing-per-control`). Depth from focus then samples
//! slice `n` at `centre + m(c_n) · (p − centre)` ([`SliceAlignment`]) so that every slice is
//! measured in the reference image's pixel grid.
//!
//! Calibration ([`relative_scale`], [`per_control_from_pair`], [`fit_breathing`]) needs no depth
//! sensor: neighbouring slices of one stack differ a little in blur and a little in scale. The
//! scale is found by Gauss–Newton on the one parameter `s` of `b(centre + s · (p − centre)) ≈
//! a(p)`: the blur change contributes a term even in the image derivatives (∝ ∇²I) while the
//! scale term is `(p − centre) · ∇I`, odd, so over a textured image the two do not correlate and
//! the blur change does not bias the scale — in expectation, and where the blur changes evenly.
//! At occlusion edges it does not, so each pair is measured in 12 tiles and the fit is the
//! median of every tile's estimate of `k`.

#![expect(
    clippy::many_single_char_names,
    reason = "image arithmetic: w, h, x, y, a, b, s as in the formulas above"
)]

use crate::dff::SliceAlignment;
use crate::measure::gaussian_blur;
use crate::FocalStack;
use focusd_core::luma::luma_row;

/// Luma of slice `n` of a stack, reduced 2× in both directions (box average): the calibration
/// image, with the sensor noise halved.
#[must_use]
pub fn half_luma(stack: &FocalStack<'_>, n: usize) -> (Vec<f32>, usize, usize) {
    let (w, h) = (stack.width() as usize, stack.height() as usize);
    let (hw, hh) = (w / 2, h / 2);
    let mut row_a = vec![0.0_f32; w];
    let mut row_b = vec![0.0_f32; w];
    let mut out = vec![0.0_f32; hw * hh];
    let bpp = stack.format().bytes_per_pixel();
    let slice = stack.slice_bytes(n);
    let stride = stack.row_stride_bytes();
    for y in 0..hh {
        let ra = &slice[2 * y * stride..2 * y * stride + bpp * w];
        let rb = &slice[(2 * y + 1) * stride..(2 * y + 1) * stride + bpp * w];
        luma_row(stack.format(), ra, &mut row_a);
        luma_row(stack.format(), rb, &mut row_b);
        for x in 0..hw {
            out[y * hw + x] =
                0.25 * (row_a[2 * x] + row_a[2 * x + 1] + row_b[2 * x] + row_b[2 * x + 1]);
        }
    }
    (out, hw, hh)
}

/// Gaussian pre-filter of the scale estimate, in (calibration-image) pixels.
const PRE_BLUR_SIGMA_PX: f32 = 1.2;

/// Bilinear sample of `img` at (x, y); `None` outside `[0, w−1] × [0, h−1]`.
fn sample(img: &[f32], w: usize, h: usize, x: f32, y: f32) -> Option<f32> {
    #[expect(clippy::cast_precision_loss, reason = "image sizes are far below 2^24")]
    let (wmax, hmax) = ((w - 1) as f32, (h - 1) as f32);
    if !(x >= 0.0 && y >= 0.0 && x < wmax && y < hmax) {
        return None;
    }
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "x and y are inside the image"
    )]
    let (x0, y0) = (x as usize, y as usize);
    #[expect(clippy::cast_precision_loss, reason = "pixel indices < 2^24")]
    let (tx, ty) = (x - x0 as f32, y - y0 as f32);
    let i = y0 * w + x0;
    let top = img[i] + tx * (img[i + 1] - img[i]);
    let bot = img[i + w] + tx * (img[i + w + 1] - img[i + w]);
    Some(top + ty * (bot - top))
}

/// A pair of calibration images, band-limited, with the gradients of the second.
struct PreparedPair {
    a: Vec<f32>,
    b: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    w: usize,
    h: usize,
}

impl PreparedPair {
    fn new(a: &[f32], b: &[f32], w: usize, h: usize) -> Option<Self> {
        if w < 16 || h < 16 || a.len() < w * h || b.len() < w * h {
            return None;
        }
        // Band-limit both first: bilinear resampling smooths by an amount that depends on the
        // sub-pixel phase, which varies with the radius and is zero at s = 1, and would pull
        // the estimate towards 1; on band-limited images that smoothing is negligible.
        let (mut a_s, mut b_s) = (vec![0.0_f32; w * h], vec![0.0_f32; w * h]);
        gaussian_blur(&a[..w * h], w, h, PRE_BLUR_SIGMA_PX, &mut a_s);
        gaussian_blur(&b[..w * h], w, h, PRE_BLUR_SIGMA_PX, &mut b_s);
        // Central-difference gradients of b, sampled like b.
        let mut gx = vec![0.0_f32; w * h];
        let mut gy = vec![0.0_f32; w * h];
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let i = y * w + x;
                gx[i] = 0.5 * (b_s[i + 1] - b_s[i - 1]);
                gy[i] = 0.5 * (b_s[i + w] - b_s[i - w]);
            }
        }
        Some(Self {
            a: a_s,
            b: b_s,
            gx,
            gy,
            w,
            h,
        })
    }

    /// Gauss–Newton on the scale about `(cx, cy)` over the pixels `x0..x1 × y0..y1`.
    fn scale_in(
        &self,
        cx: f32,
        cy: f32,
        (x0, x1, y0, y1): (usize, usize, usize, usize),
    ) -> Option<f64> {
        let (w, h) = (self.w, self.h);
        let mut s = 1.0_f64;
        for _ in 0..12 {
            let (mut jtr, mut jtj) = (0.0_f64, 0.0_f64);
            #[expect(clippy::cast_possible_truncation, reason = "s is near 1")]
            let sf = s as f32;
            for y in y0..y1 {
                for x in x0..x1 {
                    #[expect(clippy::cast_precision_loss, reason = "pixel indices < 2^24")]
                    let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                    let (qx, qy) = (cx + sf * dx, cy + sf * dy);
                    let (Some(bv), Some(gxv), Some(gyv)) = (
                        sample(&self.b, w, h, qx, qy),
                        sample(&self.gx, w, h, qx, qy),
                        sample(&self.gy, w, h, qx, qy),
                    ) else {
                        continue;
                    };
                    let j = f64::from(gxv * dx + gyv * dy);
                    let r = f64::from(self.a[y * w + x] - bv);
                    jtr += j * r;
                    jtj += j * j;
                }
            }
            if jtj.is_nan() || jtj <= 1e-6 {
                return None;
            }
            let step = jtr / jtj;
            s += step;
            if !(0.8..1.25).contains(&s) {
                return None;
            }
            if step.abs() < 1e-7 {
                return Some(s);
            }
        }
        Some(s)
    }

    /// The interior: the outer 8 % of each side left out.
    fn interior(&self) -> (usize, usize, usize, usize) {
        let (mx, my) = (self.w * 8 / 100 + 1, self.h * 8 / 100 + 1);
        (mx, self.w - mx, my, self.h - my)
    }
}

/// The scale `s` with `b(centre + s · (p − centre)) ≈ a(p)`: the magnification of `b` relative
/// to `a`. Both images are `w × h` luma; the outer 8 % of each side is left out. `None` when
/// the images carry too little texture for an estimate or it does not converge.
#[must_use]
pub fn relative_scale(a: &[f32], b: &[f32], w: usize, h: usize, cx: f32, cy: f32) -> Option<f64> {
    let p = PreparedPair::new(a, b, w, h)?;
    p.scale_in(cx, cy, p.interior())
}

/// Like [`relative_scale`], one estimate per tile of a `grid × grid` split of the interior,
/// leaving out the tiles the centre touches (a scale barely moves pixels near the centre, so
/// their estimates are noise). Where focus changes abruptly — an occlusion edge between a
/// sharpening and a blurring surface — the change of blur is not symmetric and biases the
/// tile it falls in; a median over tiles ignores those.
#[must_use]
pub fn tile_scales(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    cx: f32,
    cy: f32,
    grid: usize,
) -> Vec<f64> {
    let Some(p) = PreparedPair::new(a, b, w, h) else {
        return Vec::new();
    };
    let (x0, x1, y0, y1) = p.interior();
    let grid = grid.max(1);
    let mut out = Vec::new();
    for ty in 0..grid {
        for tx in 0..grid {
            let rx = (x0 + (x1 - x0) * tx / grid, x0 + (x1 - x0) * (tx + 1) / grid);
            let ry = (y0 + (y1 - y0) * ty / grid, y0 + (y1 - y0) * (ty + 1) / grid);
            #[expect(clippy::cast_precision_loss, reason = "pixel indices < 2^24")]
            let touches_centre =
                |(lo, hi): (usize, usize), c: f32| (lo as f32 - 1.0..=hi as f32 + 1.0).contains(&c);
            if touches_centre(rx, cx) && touches_centre(ry, cy) {
                continue;
            }
            if let Some(s) = p.scale_in(cx, cy, (rx.0, rx.1, ry.0, ry.1)) {
                out.push(s);
            }
        }
    }
    out
}

/// The breathing constant `k` from the relative scale `r = m(c_b) / m(c_a)` of two slices:
/// solves `r · (1 + k (c_a − c_ref)) = 1 + k (c_b − c_ref)`. `None` when the two controls are
/// equal.
#[must_use]
pub fn per_control_from_pair(r: f64, c_a: i32, c_b: i32, c_ref: i32) -> Option<f64> {
    let (a, b) = (f64::from(c_a - c_ref), f64::from(c_b - c_ref));
    let den = b - r * a;
    (c_a != c_b && den.abs() > 1e-9).then(|| (r - 1.0) / den)
}

/// A fitted breathing constant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BreathingFit {
    /// `k`: relative magnification per focus-control unit.
    pub per_control: f64,
    /// Estimates used (one per tile and slice pair).
    pub estimates: usize,
    /// Median absolute deviation of the estimates from `k`.
    pub mad: f64,
}

/// The median of the pair estimates (robust against pairs on textureless or moving content).
/// `None` without estimates.
#[must_use]
pub fn fit_breathing(estimates: &[f64]) -> Option<BreathingFit> {
    let mut v: Vec<f64> = estimates
        .iter()
        .copied()
        .filter(|e| e.is_finite())
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let median = |v: &[f64]| {
        let n = v.len();
        if n % 2 == 1 {
            v[n / 2]
        } else {
            0.5 * (v[n / 2 - 1] + v[n / 2])
        }
    };
    let k = median(&v);
    let mut dev: Vec<f64> = v.iter().map(|e| (e - k).abs()).collect();
    dev.sort_by(f64::total_cmp);
    Some(BreathingFit {
        per_control: k,
        estimates: v.len(),
        mad: median(&dev),
    })
}

/// Tiles per side for the per-pair estimates.
const TILES: usize = 4;

/// Breathing estimates of `k` from every neighbouring pair of slices of one stack (one per
/// tile of [`tile_scales`]) (principal
/// point `centre_px` = (cx, cy) in full-resolution pixels); the reference control is `c_ref`.
#[must_use]
pub fn stack_estimates(stack: &FocalStack<'_>, centre_px: [f32; 2], c_ref: i32) -> Vec<f64> {
    let controls = stack.controls();
    let mut out = Vec::new();
    let mut prev = half_luma(stack, 0);
    // Pixel centres of the 2× reduced image: full-resolution x = 2·x' + 0.5.
    let (hcx, hcy) = (0.5 * centre_px[0] - 0.25, 0.5 * centre_px[1] - 0.25);
    for n in 1..stack.slices() {
        let cur = half_luma(stack, n);
        for r in tile_scales(&prev.0, &cur.0, cur.1, cur.2, hcx, hcy, TILES) {
            if let Some(k) = per_control_from_pair(r, controls[n - 1], controls[n], c_ref) {
                out.push(k);
            }
        }
        prev = cur;
    }
    out
}

impl SliceAlignment {
    /// The alignment of a stack taken at `controls` for the breathing model
    /// `m(c) = 1 + per_control · (c − reference_control)` about `centre_px` (the principal
    /// point).
    #[must_use]
    pub fn for_breathing(
        centre_px: [f32; 2],
        per_control: f64,
        reference_control: i32,
        controls: &[i32],
    ) -> Self {
        #[expect(
            clippy::cast_possible_truncation,
            reason = "magnifications are near 1, far inside f32"
        )]
        let scale = controls
            .iter()
            .map(|&c| (1.0 + per_control * f64::from(c - reference_control)) as f32)
            .collect();
        Self {
            cx_px: centre_px[0],
            cy_px: centre_px[1],
            scale,
        }
    }
}

#[cfg(test)]
#[expect(
    clippy::cast_precision_loss,
    reason = "test arithmetic on small images"
)]
mod tests {
    use super::*;
    use crate::synthetic;

    /// `tex` magnified by `m` about (cx, cy), blurred by `sigma`.
    fn view(tex: &[f32], w: usize, h: usize, m: f32, sigma: f32, cx: f32, cy: f32) -> Vec<f32> {
        let mut out = vec![0.0; w * h];
        for y in 0..h {
            for x in 0..w {
                // A point at p in the magnified image came from centre + (p − centre) / m.
                let sx = cx + (x as f32 - cx) / m;
                let sy = cy + (y as f32 - cy) / m;
                out[y * w + x] = sample(
                    tex,
                    w,
                    h,
                    sx.clamp(0.0, w as f32 - 1.01),
                    sy.clamp(0.0, h as f32 - 1.01),
                )
                .unwrap_or(0.0)
                    * 200.0;
            }
        }
        let mut blurred = vec![0.0; w * h];
        crate::measure::gaussian_blur(&out, w, h, sigma, &mut blurred);
        blurred
    }

    #[test]
    fn relative_scale_is_recovered_despite_a_blur_change() {
        let (w, h) = (160, 120);
        let tex = synthetic::texture(w, h, 2);
        let (cx, cy) = (80.0, 60.0);
        for (ma, mb) in [(1.0_f32, 1.002_f32), (1.01, 1.0), (1.0, 1.0)] {
            let a = view(&tex, w, h, ma, 1.0, cx, cy);
            let b = view(&tex, w, h, mb, 1.6, cx, cy);
            let s = relative_scale(&a, &b, w, h, cx, cy).expect("textured");
            let want = f64::from(mb / ma);
            // The blur change leaves a texture-dependent error of ~1e-4 (zero only in
            // expectation over textures); a breathing step between slices is ~1e-3.
            assert!((s - want).abs() < 2.5e-4, "{ma} {mb}: got {s}, want {want}");
        }
    }

    #[test]
    fn tiles_agree_on_a_uniform_scale_and_skip_the_centre() {
        let (w, h) = (160, 120);
        let tex = synthetic::texture(w, h, 8);
        let (cx, cy) = (80.0, 60.0);
        let a = view(&tex, w, h, 1.0, 1.0, cx, cy);
        let b = view(&tex, w, h, 1.003, 1.3, cx, cy);
        let mut t = tile_scales(&a, &b, w, h, cx, cy, 4);
        assert_eq!(t.len(), 12, "16 tiles less the 4 around the centre");
        t.sort_by(f64::total_cmp);
        let median = 0.5 * (t[5] + t[6]);
        assert!((median - 1.003).abs() < 2.5e-4, "{t:?}");
    }

    #[test]
    fn flat_images_give_no_estimate() {
        let flat = vec![100.0_f32; 64 * 48];
        assert_eq!(relative_scale(&flat, &flat, 64, 48, 32.0, 24.0), None);
        assert_eq!(relative_scale(&flat, &flat, 8, 8, 4.0, 4.0), None);
    }

    #[test]
    fn pair_constant_inverts_the_linear_model() {
        let k = 2.0e-4;
        let m = |c: i32| 1.0 + k * f64::from(c - 10);
        for (a, b) in [(10, 15), (100, 95), (200, 250)] {
            let got = per_control_from_pair(m(b) / m(a), a, b, 10).expect("distinct");
            assert!((got - k).abs() < 1e-12, "{a} {b}: {got}");
        }
        assert_eq!(per_control_from_pair(1.0, 5, 5, 0), None);
    }

    #[test]
    fn fit_is_the_median_and_ignores_outliers() {
        let fit = fit_breathing(&[1.0e-4, 1.1e-4, 0.9e-4, 5.0e-3, f64::NAN, -3.0e-3, 1.05e-4])
            .expect("estimates");
        // Six finite estimates: the median is the mean of the middle two.
        assert!((fit.per_control - 1.025e-4).abs() < 1e-12, "{fit:?}");
        assert_eq!(fit.estimates, 6);
        assert!(fit_breathing(&[]).is_none());
    }

    #[test]
    fn alignment_for_breathing_follows_the_model() {
        let a = SliceAlignment::for_breathing([320.0, 240.0], 1.0e-3, 0, &[0, 50, 100]);
        assert_eq!(a.scale, vec![1.0, 1.05, 1.1]);
    }
}
