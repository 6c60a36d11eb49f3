//! Focus measures (Pertuz et al. 2013) on luma, over a square window, with O(1) window cost.
//!
//! Every measure is a per-pixel "energy" `e(x, y)` from a 3×3 neighbourhood of the luma image,
//! averaged over a `window × window` box (two energies for the variance measures). The box is
//! separable: a vertical running sum over rows (one add and one subtract per pixel, vectorised
//! across the row) followed by a horizontal running sum (split into independent segments so the
//! adds do not form one long dependency chain). Borders replicate the edge pixel, like `OpenCV`'s
//! `BORDER_REPLICATE`, both for the 3×3 kernels and for the box.
//!
//! The code here works on a horizontal strip of output rows `[r0, r1)` and hands each finished
//! row of the focus measure to a sink; the depth-from-focus driver uses this to fuse the
//! measure with the running per-pixel argmax so no full measure image is ever stored.

#![expect(
    clippy::inline_always,
    reason = "the kernels must be inlined into the pulp-dispatched strip pass to be compiled \
              with its SIMD target features; a plain #[inline] leaves them at the SSE2 baseline"
)]

use focusd_core::config::FocusMeasure;
use focusd_core::format::SliceFormat;
use focusd_core::luma::luma_row;

/// Whether the measure needs two box sums (mean and mean of squares).
#[inline(always)]
pub(crate) const fn is_variance(measure: FocusMeasure) -> bool {
    matches!(
        measure,
        FocusMeasure::VarianceOfLaplacian | FocusMeasure::GreyLevelVariance
    )
}

/// Geometry and pixel format of one image.
#[derive(Debug, Clone, Copy)]
pub(crate) struct ImageGeom {
    pub width: usize,
    pub height: usize,
    pub row_stride_bytes: usize,
    pub format: SliceFormat,
}

impl ImageGeom {
    /// The bytes of row `y` that hold pixels.
    #[inline(always)]
    pub(crate) fn row<'a>(&self, slice: &'a [u8], y: usize) -> &'a [u8] {
        let o = y * self.row_stride_bytes;
        &slice[o..o + self.format.bytes_per_pixel() * self.width]
    }
}

/// Scratch buffers for one strip; sized once for the largest strip.
#[derive(Debug, Default)]
pub(crate) struct StripScratch {
    /// Luma rows with one replicated column on each side (stride `width + 2`).
    luma: Vec<f32>,
    /// Energy rows (stride `width`), first and (variance measures) second channel.
    e0: Vec<f32>,
    e1: Vec<f32>,
    /// Vertical running sums with `half` replicated columns on each side.
    acc0: Vec<f32>,
    acc1: Vec<f32>,
    /// Buffers for the doubling passes of the horizontal box.
    tmp: Vec<f32>,
    tmp2: Vec<f32>,
    /// Horizontal box results.
    box0: Vec<f32>,
    box1: Vec<f32>,
    /// One output row for callers that resample measure rows.
    out_row: Vec<f32>,
}

impl StripScratch {
    /// A row buffer of `width` values (contents unspecified).
    pub(crate) fn row_buffer(&mut self, width: usize) -> &mut [f32] {
        self.out_row.resize(width, 0.0);
        &mut self.out_row
    }
}

#[inline(always)]
fn clamp_row(y: isize, height: usize) -> usize {
    // `height` is at least 1 and far below isize::MAX (checked at construction).
    y.clamp(0, height.cast_signed() - 1).cast_unsigned()
}

/// Receives the rows of one slice's focus measure. A trait rather than a closure so the
/// implementation can be `#[inline(always)]` into the SIMD-dispatched kernel.
pub(crate) trait RowSink {
    /// Row `y` of the measure (`width` window sums).
    fn row(&mut self, y: usize, row: &[f32]);
}

/// Copies rows into a full image.
struct CopySink<'a> {
    out: &'a mut [f32],
    width: usize,
}

impl RowSink for CopySink<'_> {
    #[inline(always)]
    fn row(&mut self, y: usize, row: &[f32]) {
        self.out[y * self.width..(y + 1) * self.width].copy_from_slice(row);
    }
}

/// Computes one slice's focus measure for output rows `[r0, r1)` and calls `sink.row(y, row)` for
/// every output row `y` in order, `row` holding `width` window *sums* (the window mean times
/// the window area; for the variance measures the area times the variance), so the hot loop
/// spends no multiply on a scale that the argmax does not need.
///
/// Always inlined so that it is compiled with the SIMD features of the caller's
/// [`pulp::Arch::dispatch`].
#[inline(always)]
#[expect(
    clippy::too_many_arguments,
    reason = "internal kernel entry; grouping the arguments would only add a struct"
)]
#[expect(
    clippy::cast_precision_loss,
    reason = "window areas are tiny integers, exact in f32"
)]
#[expect(clippy::many_single_char_names, reason = "image code: w, h, p, s, …")]
#[expect(
    clippy::too_many_lines,
    reason = "one fused pass (luma, energy, vertical and horizontal box, sink); splitting it \
              would only move the ring-buffer index arithmetic apart"
)]
pub(crate) fn measure_strip(
    slice: &[u8],
    geom: ImageGeom,
    measure: FocusMeasure,
    half: usize,
    step: usize,
    r0: usize,
    r1: usize,
    scratch: &mut StripScratch,
    sink: &mut impl RowSink,
) {
    let w = geom.width;
    let h = geom.height;
    // Luma padding (rows and columns): the modified Laplacian reaches `step` pixels, the
    // other kernels one.
    let p = if measure == FocusMeasure::ModifiedLaplacian {
        step.max(1)
    } else {
        1
    };
    let lw = w + 2 * p;
    let hi = half.cast_signed();
    let pi = p.cast_signed();
    // Luma rows needed: [llo, lhi); energy rows: [mlo, mhi).
    let llo = clamp_row(r0.cast_signed() - hi - pi, h);
    let lhi = (r1 + half + p).min(h);
    let mlo = clamp_row(r0.cast_signed() - hi, h);
    let mhi = (r1 + half).min(h);
    let luma_rows = lhi - llo;
    let s = scratch;
    s.luma.resize(luma_rows * lw, 0.0);
    fill_luma(slice, geom, p, llo, lhi, &mut s.luma);

    let energy_rows = mhi - mlo;
    let two = is_variance(measure);
    s.e0.resize(energy_rows * w, 0.0);
    if two {
        s.e1.resize(energy_rows * w, 0.0);
    }
    for y in mlo..mhi {
        let row = |yy: isize| -> &[f32] {
            let r = clamp_row(yy, h) - llo;
            &s.luma[r * lw..(r + 1) * lw]
        };
        let yi = y.cast_signed();
        let off = (y - mlo) * w;
        let e0 = &mut s.e0[off..off + w];
        if measure == FocusMeasure::ModifiedLaplacian {
            energy_ml(row(yi - pi), row(yi), row(yi + pi), p, e0);
            continue;
        }
        // 3×3 kernels: rows y ± 1, columns x ± 1 of the padded rows.
        let core = p - 1..p + w + 1;
        let (up, mid, down) = (
            &row(yi - 1)[core.clone()],
            &row(yi)[core.clone()],
            &row(yi + 1)[core],
        );
        match measure {
            FocusMeasure::ModifiedLaplacian => {}
            FocusMeasure::Tenengrad => energy_sobel(up, mid, down, e0),
            FocusMeasure::VarianceOfLaplacian => {
                energy_lap(up, mid, down, e0, &mut s.e1[off..off + w]);
            }
            FocusMeasure::GreyLevelVariance => {
                energy_grey(mid, e0, &mut s.e1[off..off + w]);
            }
        }
    }

    // Vertical running sums, kept with `half` replicated columns on each side so the
    // horizontal pass reads them in place.
    let erow = |yy: isize| -> std::ops::Range<usize> {
        let r = clamp_row(yy, h) - mlo;
        r * w..(r + 1) * w
    };
    let padded = w + 2 * half;
    s.acc0.clear();
    s.acc0.resize(padded, 0.0);
    if two {
        s.acc1.clear();
        s.acc1.resize(padded, 0.0);
    }
    let r0i = r0.cast_signed();
    for k in -hi..=hi {
        let rg = erow(r0i + k);
        add_row(&mut s.acc0[half..half + w], &s.e0[rg.clone()]);
        if two {
            add_row(&mut s.acc1[half..half + w], &s.e1[rg]);
        }
    }
    let win = 2 * half + 1;
    let inv_area = 1.0 / (win * win) as f32;
    s.tmp.resize(padded, 0.0);
    s.tmp2.resize(padded, 0.0);
    s.box0.resize(w, 0.0);
    if two {
        s.box1.resize(w, 0.0);
    }
    for y in r0..r1 {
        if y > r0 {
            let yi = y.cast_signed();
            let add = erow(yi + hi);
            let sub = erow(yi - hi - 1);
            slide_row(
                &mut s.acc0[half..half + w],
                &s.e0[add.clone()],
                &s.e0[sub.clone()],
            );
            if two {
                slide_row(&mut s.acc1[half..half + w], &s.e1[add], &s.e1[sub]);
            }
        }
        replicate_borders(&mut s.acc0, half);
        box_row(&s.acc0, half, &mut s.tmp, &mut s.tmp2, &mut s.box0);
        if two {
            replicate_borders(&mut s.acc1, half);
            box_row(&s.acc1, half, &mut s.tmp, &mut s.tmp2, &mut s.box1);
            // Σe² − (Σe)²/A = A · variance.
            for (m0, &m1) in s.box0.iter_mut().zip(&s.box1) {
                *m0 = (m1 - *m0 * *m0 * inv_area).max(0.0);
            }
        }
        sink.row(y, &s.box0);
    }
}

/// Copies the first and last real values of a padded row into its `half`-wide borders.
#[inline(always)]
fn replicate_borders(row: &mut [f32], half: usize) {
    let w = row.len() - 2 * half;
    let (first, last) = (row[half], row[half + w - 1]);
    row[..half].fill(first);
    row[half + w..].fill(last);
}

/// Luma rows `[lo, hi)` into `out` (stride `width + 2·pad`, `pad` replicated columns each
/// side).
#[inline(always)]
fn fill_luma(slice: &[u8], geom: ImageGeom, pad: usize, lo: usize, hi: usize, out: &mut [f32]) {
    let w = geom.width;
    let lw = w + 2 * pad;
    for y in lo..hi {
        let o = &mut out[(y - lo) * lw..(y - lo + 1) * lw];
        luma_row(geom.format, geom.row(slice, y), &mut o[pad..pad + w]);
        replicate_borders(o, pad);
    }
}

/// Bilinear taps for a source coordinate, clamped to `[0, len − 1]`: (left, right, weight of
/// right).
#[inline(always)]
pub(crate) fn bilinear_tap(pos: f32, len: usize) -> (usize, usize, f32) {
    #[expect(clippy::cast_precision_loss, reason = "image sizes are far below 2^24")]
    let max = (len - 1) as f32;
    let p = pos.clamp(0.0, max);
    let f = p.floor();
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "p is clamped to [0, len − 1]"
    )]
    let a = f as usize;
    let b = (a + 1).min(len - 1);
    (a, b, p - f)
}

/// Modified-Laplacian energy for one row with tap distance `step`; `up`/`mid`/`down` are the
/// luma rows `y − step`, `y`, `y + step`, padded by `step` columns.
#[inline(always)]
#[expect(
    clippy::many_single_char_names,
    reason = "stencil taps named by position"
)]
fn energy_ml(up: &[f32], mid: &[f32], down: &[f32], step: usize, out: &mut [f32]) {
    let n = out.len();
    let (l, c, r) = (
        &mid[0..n],
        &mid[step..step + n],
        &mid[2 * step..2 * step + n],
    );
    let (u, d) = (&up[step..step + n], &down[step..step + n]);
    for i in 0..n {
        let c2 = 2.0 * c[i];
        out[i] = (c2 - l[i] - r[i]).abs() + (c2 - u[i] - d[i]).abs();
    }
}

/// Sobel gradient energy `Gx² + Gy²` for one row.
#[inline(always)]
fn energy_sobel(up: &[f32], mid: &[f32], down: &[f32], out: &mut [f32]) {
    let n = out.len();
    let (ul, uc, ur) = (&up[0..n], &up[1..=n], &up[2..n + 2]);
    let (ml, mr) = (&mid[0..n], &mid[2..n + 2]);
    let (dl, dc, dr) = (&down[0..n], &down[1..=n], &down[2..n + 2]);
    for i in 0..n {
        let gx = (ur[i] + 2.0 * mr[i] + dr[i]) - (ul[i] + 2.0 * ml[i] + dl[i]);
        let gy = (dl[i] + 2.0 * dc[i] + dr[i]) - (ul[i] + 2.0 * uc[i] + ur[i]);
        out[i] = gx * gx + gy * gy;
    }
}

/// 4-neighbour Laplacian and its square for one row.
#[inline(always)]
#[expect(
    clippy::many_single_char_names,
    reason = "stencil taps named by position"
)]
fn energy_lap(up: &[f32], mid: &[f32], down: &[f32], out0: &mut [f32], out1: &mut [f32]) {
    let n = out0.len();
    let (l, c, r) = (&mid[0..n], &mid[1..=n], &mid[2..n + 2]);
    let (u, d) = (&up[1..=n], &down[1..=n]);
    let out1 = &mut out1[..n];
    for i in 0..n {
        let lap = u[i] + d[i] + l[i] + r[i] - 4.0 * c[i];
        out0[i] = lap;
        out1[i] = lap * lap;
    }
}

/// Grey level (centred on 128 to keep the squares small in f32) and its square for one row.
#[inline(always)]
fn energy_grey(mid: &[f32], out0: &mut [f32], out1: &mut [f32]) {
    let n = out0.len();
    let c = &mid[1..=n];
    let out1 = &mut out1[..n];
    for i in 0..n {
        let g = c[i] - 128.0;
        out0[i] = g;
        out1[i] = g * g;
    }
}

#[inline(always)]
fn add_row(acc: &mut [f32], row: &[f32]) {
    for (a, &v) in acc.iter_mut().zip(row) {
        *a += v;
    }
}

#[inline(always)]
fn slide_row(acc: &mut [f32], add: &[f32], sub: &[f32]) {
    for ((a, &p), &m) in acc.iter_mut().zip(add).zip(sub) {
        *a += p - m;
    }
}

/// Horizontal box sum of one padded row: `out[x] = Σ_{k<w} pad[x + k]`, `w = 2·half + 1`,
/// `pad` holding `out.len() + 2·half` values.
///
/// A running sum along the row is one long chain of dependent adds; instead the window sum is
/// built by doubling (`s₂[i] = s₁[i] + s₁[i+1]`, `s₄[i] = s₂[i] + s₂[i+2]`, …) and adding the
/// partial sums for the set bits of the window size. Every pass is a plain vectorisable loop,
/// `⌊log₂ w⌋ + popcount(w) − 1` of them (4 for a 9-pixel window), and unlike a running sum it
/// does not accumulate rounding drift along the row.
#[inline(always)]
fn box_row(pad: &[f32], half: usize, tmp_a: &mut [f32], tmp_b: &mut [f32], out: &mut [f32]) {
    let w = out.len();
    let win = 2 * half + 1;
    let len0 = w + 2 * half;
    let pad = &pad[..len0];
    // win is odd: bit 0 is always set, so the sum starts with s₁ at offset 0.
    out.copy_from_slice(&pad[..w]);
    let mut offset = 1;
    let mut step = 1;
    // Which buffer holds s_step: 0 = pad, 1 = tmp_a, 2 = tmp_b.
    let mut at = 0_u8;
    while 2 * step <= win {
        let valid = len0 - 2 * step + 1;
        let (src, dst): (&[f32], &mut [f32]) = match at {
            0 => (pad, &mut *tmp_a),
            1 => (&*tmp_a, &mut *tmp_b),
            _ => (&*tmp_b, &mut *tmp_a),
        };
        let (a, b) = (&src[..valid], &src[step..step + valid]);
        for ((d, &x), &y) in dst[..valid].iter_mut().zip(a).zip(b) {
            *d = x + y;
        }
        at = if at == 1 { 2 } else { 1 };
        step *= 2;
        if (win & step) != 0 {
            let cur: &[f32] = if at == 1 { tmp_a } else { tmp_b };
            for (o, &v) in out.iter_mut().zip(&cur[offset..offset + w]) {
                *o += v;
            }
            offset += step;
        }
    }
}

/// Computes the focus measure of a whole luma-from-RGB image (window means), for tests and
/// tools that want to look at one measure image. `out` must hold `width · height` values.
///
/// # Panics
/// When `rgb` or `out` is smaller than the image, or the window is even.
#[must_use]
pub fn measure_image(
    rgb: &[u8],
    width: usize,
    height: usize,
    measure: FocusMeasure,
    window_px: usize,
    step_px: usize,
) -> Vec<f32> {
    assert!(window_px % 2 == 1, "the focus window must be odd");
    let geom = ImageGeom {
        width,
        height,
        row_stride_bytes: 3 * width,
        format: SliceFormat::Rgb24,
    };
    let mut out = vec![0.0; width * height];
    let mut scratch = StripScratch::default();
    measure_strip(
        rgb,
        geom,
        measure,
        window_px / 2,
        step_px,
        0,
        height,
        &mut scratch,
        &mut CopySink {
            out: &mut out,
            width,
        },
    );
    #[expect(clippy::cast_precision_loss, reason = "window areas are small")]
    let inv_area = 1.0 / (window_px * window_px) as f32;
    for v in &mut out {
        *v *= inv_area;
    }
    out
}

/// Separable Gaussian blur with replicated borders (`sigma ≤ 0.05` copies).
///
/// # Panics
/// When `src` or `out` is smaller than `width · height`.
#[expect(
    clippy::cast_possible_truncation,
    clippy::cast_sign_loss,
    clippy::cast_precision_loss,
    clippy::cast_possible_wrap,
    reason = "kernel radii and pixel indices are small"
)]
pub fn gaussian_blur(src: &[f32], width: usize, height: usize, sigma: f32, out: &mut [f32]) {
    let n = width * height;
    if sigma <= 0.05 {
        out[..n].copy_from_slice(&src[..n]);
        return;
    }
    let radius = (3.0 * sigma).ceil() as usize;
    let mut kernel: Vec<f32> = (0..=2 * radius)
        .map(|i| {
            let x = i as f32 - radius as f32;
            (-x * x / (2.0 * sigma * sigma)).exp()
        })
        .collect();
    let total: f32 = kernel.iter().sum();
    for k in &mut kernel {
        *k /= total;
    }
    let r = radius as isize;
    let mut tmp = vec![0.0; n];
    let (wi, hi) = (width as isize, height as isize);
    for y in 0..height {
        let row = &src[y * width..(y + 1) * width];
        for x in 0..width {
            let mut acc = 0.0;
            for (k, &kv) in kernel.iter().enumerate() {
                let xx = (x as isize + k as isize - r).clamp(0, wi - 1) as usize;
                acc += kv * row[xx];
            }
            tmp[y * width + x] = acc;
        }
    }
    for y in 0..height {
        for x in 0..width {
            let mut acc = 0.0;
            for (k, &kv) in kernel.iter().enumerate() {
                let yy = (y as isize + k as isize - r).clamp(0, hi - 1) as usize;
                acc += kv * tmp[yy * width + x];
            }
            out[y * width + x] = acc;
        }
    }
}

#[cfg(test)]
#[expect(
    clippy::cast_precision_loss,
    clippy::cast_sign_loss,
    clippy::cast_possible_wrap,
    clippy::many_single_char_names,
    clippy::similar_names,
    reason = "test arithmetic on small images"
)]
mod tests {
    use super::*;

    fn grey_rgb(values: &[f32]) -> Vec<u8> {
        values
            .iter()
            .flat_map(|&v| {
                #[expect(
                    clippy::cast_possible_truncation,
                    clippy::cast_sign_loss,
                    reason = "test values are in 0..=255"
                )]
                let b = v.round().clamp(0.0, 255.0) as u8;
                [b, b, b]
            })
            .collect()
    }

    /// Naive reference: replicate borders, direct window sums in f64.
    fn naive(
        luma: &[f64],
        w: usize,
        h: usize,
        measure: FocusMeasure,
        window: usize,
        step: isize,
    ) -> Vec<(f64, f64)> {
        let at = |x: isize, y: isize| -> f64 {
            let xc = x.clamp(0, w as isize - 1) as usize;
            let yc = y.clamp(0, h as isize - 1) as usize;
            luma[yc * w + xc]
        };
        let energy = |x: isize, y: isize| -> (f64, f64) {
            let c = at(x, y);
            match measure {
                FocusMeasure::ModifiedLaplacian => (
                    (2.0 * c - at(x - step, y) - at(x + step, y)).abs()
                        + (2.0 * c - at(x, y - step) - at(x, y + step)).abs(),
                    0.0,
                ),
                FocusMeasure::Tenengrad => {
                    let gx = at(x + 1, y - 1) + 2.0 * at(x + 1, y) + at(x + 1, y + 1)
                        - at(x - 1, y - 1)
                        - 2.0 * at(x - 1, y)
                        - at(x - 1, y + 1);
                    let gy = at(x - 1, y + 1) + 2.0 * at(x, y + 1) + at(x + 1, y + 1)
                        - at(x - 1, y - 1)
                        - 2.0 * at(x, y - 1)
                        - at(x + 1, y - 1);
                    (gx * gx + gy * gy, 0.0)
                }
                FocusMeasure::VarianceOfLaplacian => {
                    let l = at(x - 1, y) + at(x + 1, y) + at(x, y - 1) + at(x, y + 1) - 4.0 * c;
                    (l, l * l)
                }
                FocusMeasure::GreyLevelVariance => (c, c * c),
            }
        };
        let hf = (window / 2) as isize;
        let mut out = vec![(0.0, 0.0); w * h];
        for y in 0..h as isize {
            for x in 0..w as isize {
                let (mut s0, mut s1) = (0.0, 0.0);
                for dy in -hf..=hf {
                    for dx in -hf..=hf {
                        let xx = (x + dx).clamp(0, w as isize - 1);
                        let yy = (y + dy).clamp(0, h as isize - 1);
                        let (a, b) = energy(xx, yy);
                        s0 += a;
                        s1 += b;
                    }
                }
                let area = (window * window) as f64;
                let v = if is_variance(measure) {
                    (s1 / area - (s0 / area).powi(2)).max(0.0)
                } else {
                    s0 / area
                };
                out[y as usize * w + x as usize] = (v, s1 / area);
            }
        }
        out
    }

    fn pseudo_random_image(w: usize, h: usize, seed: u64) -> Vec<f32> {
        let mut state = seed;
        (0..w * h)
            .map(|_| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                ((state >> 33) % 256) as f32
            })
            .collect()
    }

    #[test]
    fn strip_kernel_matches_naive_reference_for_every_measure_and_window() {
        for &(w, h) in &[(37, 23), (5, 4), (64, 3)] {
            let luma = pseudo_random_image(w, h, (w * h) as u64);
            let rgb = grey_rgb(&luma);
            let luma64: Vec<f64> = luma.iter().map(|&v| f64::from(v)).collect();
            for measure in FocusMeasure::ALL {
                for (window, step) in [(1, 1), (3, 1), (5, 2), (9, 1), (9, 3), (15, 1), (31, 2)] {
                    let fast = measure_image(&rgb, w, h, measure, window, step);
                    let slow = naive(&luma64, w, h, measure, window, step.cast_signed());
                    // Running sums in f32 carry an error of a few ulps of the largest sum
                    // seen along the row, and variances cancel E[e²] − E[e]²: allow for it.
                    let scale = slow.iter().map(|&(_, m)| m).fold(0.0, f64::max);
                    for (i, (&a, &(b, _))) in fast.iter().zip(&slow).enumerate() {
                        let tol = 1e-3 * b.abs().max(1.0) + 1e-6 * scale;
                        assert!(
                            (f64::from(a) - b).abs() <= tol,
                            "{measure} window {window} {w}x{h} pixel {i}: fast {a} vs naive {b}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn strips_agree_with_whole_image() {
        let (w, h) = (29, 31);
        let luma = pseudo_random_image(w, h, 7);
        let rgb = grey_rgb(&luma);
        let geom = ImageGeom {
            width: w,
            height: h,
            row_stride_bytes: 3 * w,
            format: SliceFormat::Rgb24,
        };
        for measure in FocusMeasure::ALL {
            let whole = measure_image(&rgb, w, h, measure, 7, 1);
            let mut pieces = vec![0.0; w * h];
            let mut scratch = StripScratch::default();
            for (r0, r1) in [(0, 4), (4, 5), (5, 17), (17, 31)] {
                measure_strip(
                    &rgb,
                    geom,
                    measure,
                    3,
                    1,
                    r0,
                    r1,
                    &mut scratch,
                    &mut CopySink {
                        out: &mut pieces,
                        width: w,
                    },
                );
            }
            // measure_strip hands out window sums; measure_image means.
            for (a, b) in whole.iter().zip(&pieces) {
                let b = b / 49.0;
                assert!(
                    (a - b).abs() <= 1e-3 * a.abs().max(1.0),
                    "{measure}: {a} vs {b}"
                );
            }
        }
    }

    /// Pixel-period checkerboard `B ± A`: analytic interior responses.
    #[test]
    fn checkerboard_responses_match_analytic_values() {
        let (w, h, a, b) = (24, 24, 40.0_f32, 128.0_f32);
        let luma: Vec<f32> = (0..w * h)
            .map(|i| {
                if (i % w + i / w) % 2 == 0 {
                    b + a
                } else {
                    b - a
                }
            })
            .collect();
        let rgb = grey_rgb(&luma);
        let window = 5;
        let inner = |img: &[f32]| -> Vec<f32> {
            let mut v = Vec::new();
            for y in 4..h - 4 {
                for x in 4..w - 4 {
                    v.push(img[y * w + x]);
                }
            }
            v
        };
        // SML: each axis |2(B±A) − 2(B∓A)| = 4A → 8A.
        for v in inner(&measure_image(
            &rgb,
            w,
            h,
            FocusMeasure::ModifiedLaplacian,
            window,
            1,
        )) {
            assert!((v - 8.0 * a).abs() < 1e-3, "LAPM {v}");
        }
        // Tenengrad: the x±1 columns have equal values, so Gx = Gy = 0 at Nyquist.
        for v in inner(&measure_image(
            &rgb,
            w,
            h,
            FocusMeasure::Tenengrad,
            window,
            1,
        )) {
            assert!(v.abs() < 1e-3, "TENG {v}");
        }
        // LAPV: L = ∓8A; an odd window holds one more of one sign: mean ±8A/w², so the
        // variance is 64A²(1 − 1/w⁴).
        let w4 = (window as f32).powi(4);
        let lapv = 64.0 * a * a * (1.0 - 1.0 / w4);
        for v in inner(&measure_image(
            &rgb,
            w,
            h,
            FocusMeasure::VarianceOfLaplacian,
            window,
            1,
        )) {
            assert!((v - lapv).abs() < 1e-2 * lapv, "LAPV {v} vs {lapv}");
        }
        let glva = a * a * (1.0 - 1.0 / w4);
        for v in inner(&measure_image(
            &rgb,
            w,
            h,
            FocusMeasure::GreyLevelVariance,
            window,
            1,
        )) {
            assert!((v - glva).abs() < 1e-2 * glva, "GLVA {v} vs {glva}");
        }
    }

    /// Horizontal ramp `I = s·x`: Sobel Gx = 8s, Laplacians vanish, grey variance is that of
    /// the window's x positions.
    #[test]
    fn ramp_responses_match_analytic_values() {
        let (w, h, slope) = (40, 12, 3.0_f32);
        let luma: Vec<f32> = (0..w * h).map(|i| 60.0 + slope * (i % w) as f32).collect();
        let rgb = grey_rgb(&luma);
        let window = 7;
        let px = |img: &[f32]| img[6 * w + 20];
        let teng = px(&measure_image(
            &rgb,
            w,
            h,
            FocusMeasure::Tenengrad,
            window,
            1,
        ));
        assert!((teng - 64.0 * slope * slope).abs() < 1e-2, "TENG {teng}");
        let lapm = px(&measure_image(
            &rgb,
            w,
            h,
            FocusMeasure::ModifiedLaplacian,
            window,
            1,
        ));
        assert!(lapm.abs() < 1e-3, "LAPM {lapm}");
        let lapv = px(&measure_image(
            &rgb,
            w,
            h,
            FocusMeasure::VarianceOfLaplacian,
            window,
            1,
        ));
        assert!(lapv.abs() < 1e-3, "LAPV {lapv}");
        let glva = px(&measure_image(
            &rgb,
            w,
            h,
            FocusMeasure::GreyLevelVariance,
            window,
            1,
        ));
        let expected = slope * slope * ((window * window) as f32 - 1.0) / 12.0;
        assert!(
            (glva - expected).abs() < 1e-2 * expected,
            "GLVA {glva} vs {expected}"
        );
    }

    /// Slice magnified by `m` about `c` (content at reference p shows at c + m(p − c)); the
    /// scaled luma source must give the reference image back.
    #[test]
    fn flat_image_has_zero_energy() {
        let rgb = vec![77_u8; 16 * 16 * 3];
        for m in FocusMeasure::ALL {
            let img = measure_image(&rgb, 16, 16, m, 5, 1);
            assert!(img.iter().all(|&v| v.abs() < 1e-3), "{m}");
        }
    }
}
