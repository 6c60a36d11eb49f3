//! The geometry of a learning sample, free of I/O: the crop of the webcam image a model sees,
//! slices resized into it, and depth-sensor depth (already registered into the webcam grid)
//! cleaned and brought to the model's output size.
//!
//! Depth cleaning follows the report the project starts from (erosion then dilation of the
//! valid region, a Gaussian blur of the valid depth), plus removal of the time-of-flight
//! camera's flying pixels at depth discontinuities. None of it invents depth: an invalid pixel
//! stays invalid, the blur averages only valid neighbours on the same surface, and
//! downsampling averages only the valid pixels of a footprint that lie on its dominant
//! surface, marking the output valid only when enough of the footprint did.

#![expect(
    clippy::many_single_char_names,
    reason = "image notation: w, h, x, y, z, n, r"
)]

use crate::depthmap::{is_valid, INVALID_DEPTH_M};

/// A rectangle of the webcam image, pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Crop {
    /// Left column.
    pub x0: u32,
    /// Top row.
    pub y0: u32,
    /// Width.
    pub width: u32,
    /// Height.
    pub height: u32,
}

impl Crop {
    /// The largest centred crop of a `width × height` image with the aspect ratio
    /// `aspect_w : aspect_h` (a square for a 224×224 model input).
    #[must_use]
    pub fn centred(width: u32, height: u32, aspect_w: u32, aspect_h: u32) -> Self {
        let (w, h) = (u64::from(width), u64::from(height));
        let (aw, ah) = (u64::from(aspect_w.max(1)), u64::from(aspect_h.max(1)));
        // Keep the full height when the image is wider than the aspect, else the full width.
        let (cw, ch) = if w * ah >= h * aw {
            (h * aw / ah, h)
        } else {
            (w, w * ah / aw)
        };
        let cw = u32::try_from(cw.clamp(1, w)).unwrap_or(width);
        let ch = u32::try_from(ch.clamp(1, h)).unwrap_or(height);
        Self {
            x0: (width - cw) / 2,
            y0: (height - ch) / 2,
            width: cw,
            height: ch,
        }
    }

    /// The source rows or columns `[start, end)` output index `i` of `n` covers along a side
    /// of `len` pixels starting at `origin` (every source pixel belongs to one output pixel).
    fn footprint(origin: u32, len: u32, n: u32, i: u32) -> (usize, usize) {
        let a = u64::from(len) * u64::from(i) / u64::from(n);
        let b = (u64::from(len) * u64::from(i + 1) / u64::from(n)).max(a + 1);
        let o = u64::from(origin);
        (
            usize::try_from(o + a).unwrap_or(usize::MAX),
            usize::try_from(o + b.min(u64::from(len))).unwrap_or(usize::MAX),
        )
    }
}

/// Resizes the `crop` of a packed RGB24 image (`src_width` pixels a row) to `out_w × out_h`
/// by averaging each output pixel's footprint (an area filter: no aliasing of the fine
/// texture focus depends on when shrinking). `out` holds `out_w * out_h * 3` bytes.
///
/// # Panics
/// When `out` has another size, or the crop lies outside `src`.
pub fn resize_rgb(src: &[u8], src_width: u32, crop: Crop, out_w: u32, out_h: u32, out: &mut [u8]) {
    assert_eq!(out.len(), out_w as usize * out_h as usize * 3, "out size");
    resize_rgb_each(src, src_width, crop, (out_w, out_h), |i, px| {
        out[i * 3..i * 3 + 3].copy_from_slice(&px);
    });
}

/// [`resize_rgb`] handing each output pixel (row-major index, RGB) to `put` instead of
/// writing bytes: the same values, for a caller that stores them in another layout (a
/// network's planar float input) without a second pass.
///
/// # Panics
/// When the crop lies outside `src`.
pub fn resize_rgb_each(
    src: &[u8],
    src_width: u32,
    crop: Crop,
    (out_w, out_h): (u32, u32),
    mut put: impl FnMut(usize, [u8; 3]),
) {
    let sw = src_width as usize;
    let ow = out_w as usize;
    let cols: Vec<(usize, usize)> = (0..out_w)
        .map(|ox| Crop::footprint(crop.x0, crop.width, out_w, ox))
        .collect();
    let (cx0, cw) = (crop.x0 as usize, crop.width as usize);
    // Rows first: the footprint's rows of the crop added into one row of sums (a plain loop
    // the compiler vectorises), then each output pixel sums its columns of that row. The same
    // integers as summing footprint by footprint.
    let mut rows = vec![0u32; cw * 3];
    for oy in 0..out_h {
        let (y0, y1) = Crop::footprint(crop.y0, crop.height, out_h, oy);
        rows.fill(0);
        for y in y0..y1 {
            let start = (y * sw + cx0) * 3;
            for (acc, &v) in rows.iter_mut().zip(&src[start..start + cw * 3]) {
                *acc += u32::from(v);
            }
        }
        for (ox, &(x0, x1)) in cols.iter().enumerate() {
            let mut sum = [0u32; 3];
            for px in rows[(x0 - cx0) * 3..(x1 - cx0) * 3].chunks_exact(3) {
                sum[0] += px[0];
                sum[1] += px[1];
                sum[2] += px[2];
            }
            let n = u32::try_from((y1 - y0) * (x1 - x0)).unwrap_or(u32::MAX);
            let avg = |c: usize| u8::try_from((sum[c] + n / 2) / n).unwrap_or(u8::MAX);
            put(oy as usize * ow + ox, [avg(0), avg(1), avg(2)]);
        }
    }
}

/// How registered depth is cleaned and brought to the model's output size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CleanParams {
    /// Neighbours whose depths differ by more than this fraction of the pixel's depth lie on
    /// another surface (a depth discontinuity).
    pub edge_rel: f32,
    /// Radius of the erosion then dilation of the valid region, pixels (0 = off).
    pub open_radius_px: u32,
    /// Standard deviation of the Gaussian blur of valid depth, pixels (0 = off).
    pub blur_sigma_px: f32,
    /// An output pixel is valid when at least this fraction of its footprint was valid and on
    /// its dominant surface.
    pub min_support: f32,
}

impl Default for CleanParams {
    fn default() -> Self {
        Self {
            edge_rel: 0.05,
            open_radius_px: 1,
            blur_sigma_px: 1.0,
            min_support: 0.5,
        }
    }
}

/// What cleaning removed, pixels.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CleanStats {
    /// Valid pixels before.
    pub valid_in: usize,
    /// Removed as flying pixels (between two surfaces).
    pub flying: usize,
    /// Removed by the opening (specks thinner than the radius).
    pub opened: usize,
}

/// Removes flying pixels: a valid pixel with valid neighbours both nearer and farther than
/// it by more than `edge_rel` (it reads a depth between two surfaces, where nothing is), or
/// with no valid neighbour on its own surface at all. Returns how many were removed.
pub fn remove_flying(depth: &mut [f32], width: u32, height: u32, edge_rel: f32) -> usize {
    let (w, h) = (width as usize, height as usize);
    let src = depth.to_vec();
    let mut removed = 0;
    for y in 0..h {
        for x in 0..w {
            let z = src[y * w + x];
            if !is_valid(z) {
                continue;
            }
            let tol = edge_rel * z;
            let (mut nearer, mut farther, mut same, mut any) = (false, false, false, false);
            for (dx, dy) in NEIGHBOURS_8 {
                let (Some(nx), Some(ny)) = (x.checked_add_signed(dx), y.checked_add_signed(dy))
                else {
                    continue;
                };
                if nx >= w || ny >= h {
                    continue;
                }
                let n = src[ny * w + nx];
                if !is_valid(n) {
                    continue;
                }
                any = true;
                if n < z - tol {
                    nearer = true;
                } else if n > z + tol {
                    farther = true;
                } else {
                    same = true;
                }
            }
            if (nearer && farther) || (any && !same) {
                depth[y * w + x] = INVALID_DEPTH_M;
                removed += 1;
            }
        }
    }
    removed
}

const NEIGHBOURS_8: [(isize, isize); 8] = [
    (-1, -1),
    (0, -1),
    (1, -1),
    (-1, 0),
    (1, 0),
    (-1, 1),
    (0, 1),
    (1, 1),
];

/// The valid region opened (eroded, then dilated) with a square of `radius`: specks and
/// strands thinner than `2·radius + 1` pixels go; what the dilation would add back beyond the
/// original valid region is not added (no pixel becomes valid). Returns how many pixels the
/// opening invalidated.
pub fn open_valid(depth: &mut [f32], width: u32, height: u32, radius: u32) -> usize {
    if radius == 0 {
        return 0;
    }
    let (w, h, r) = (width as usize, height as usize, radius as usize);
    let valid: Vec<bool> = depth.iter().map(|&z| is_valid(z)).collect();
    let window = |mask: &[bool], x: usize, y: usize, want_all: bool| {
        let (xa, xb) = (x.saturating_sub(r), (x + r).min(w - 1));
        let (ya, yb) = (y.saturating_sub(r), (y + r).min(h - 1));
        let mut hit = want_all;
        'rows: for yy in ya..=yb {
            for xx in xa..=xb {
                if mask[yy * w + xx] != want_all {
                    hit = !want_all;
                    break 'rows;
                }
            }
        }
        hit
    };
    let eroded: Vec<bool> = (0..w * h)
        .map(|i| valid[i] && window(&valid, i % w, i / w, true))
        .collect();
    let mut removed = 0;
    for i in 0..w * h {
        if valid[i] && !window(&eroded, i % w, i / w, false) {
            depth[i] = INVALID_DEPTH_M;
            removed += 1;
        }
    }
    removed
}

/// Gaussian blur of valid depth, each pixel averaging only valid neighbours within
/// `edge_rel` of its own depth (so no surface bleeds across an occlusion edge); invalid pixels
/// stay invalid.
pub fn blur_valid(depth: &mut [f32], width: u32, height: u32, sigma_px: f32, edge_rel: f32) {
    if sigma_px.is_nan() || sigma_px <= 0.0 {
        return;
    }
    let (w, h) = (width as usize, height as usize);
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "a small positive radius"
    )]
    let r = (3.0 * sigma_px).ceil() as usize;
    #[expect(clippy::cast_precision_loss, reason = "small offsets")]
    let weights: Vec<f32> = (0..=r)
        .map(|d| (-(d as f32).powi(2) / (2.0 * sigma_px * sigma_px)).exp())
        .collect();
    let src = depth.to_vec();
    for y in 0..h {
        for x in 0..w {
            let z = src[y * w + x];
            if !is_valid(z) {
                continue;
            }
            let tol = edge_rel * z;
            let (mut sum, mut wsum) = (0.0f32, 0.0f32);
            for yy in y.saturating_sub(r)..=(y + r).min(h - 1) {
                let wy = weights[yy.abs_diff(y)];
                for xx in x.saturating_sub(r)..=(x + r).min(w - 1) {
                    let n = src[yy * w + xx];
                    if is_valid(n) && (n - z).abs() <= tol {
                        let wt = wy * weights[xx.abs_diff(x)];
                        sum += wt * n;
                        wsum += wt;
                    }
                }
            }
            depth[y * w + x] = sum / wsum;
        }
    }
}

/// Cleans registered depth in place: flying pixels, then the opening, then the blur.
pub fn clean(depth: &mut [f32], width: u32, height: u32, p: &CleanParams) -> CleanStats {
    let valid_in = depth.iter().filter(|&&z| is_valid(z)).count();
    let flying = remove_flying(depth, width, height, p.edge_rel);
    let opened = open_valid(depth, width, height, p.open_radius_px);
    blur_valid(depth, width, height, p.blur_sigma_px, p.edge_rel);
    CleanStats {
        valid_in,
        flying,
        opened,
    }
}

/// Brings the `crop` of `depth` (`width` pixels a row) to `out_w × out_h`: each output pixel
/// averages the valid pixels of its footprint that lie within `edge_rel` of the footprint's
/// median valid depth (its dominant surface; a footprint straddling an occlusion edge takes
/// one side, never their mean). `support` gets how many pixels that was; the output is valid
/// only when they are at least `min_support` of the footprint. Returns the valid outputs.
///
/// # Panics
/// When `out` or `support` is not `out_w * out_h` long, or the crop lies outside `depth`.
#[expect(
    clippy::too_many_arguments,
    reason = "image, crop, size and the two outputs"
)]
pub fn downsample_valid(
    depth: &[f32],
    width: u32,
    crop: Crop,
    out_w: u32,
    out_h: u32,
    p: &CleanParams,
    out: &mut [f32],
    support: &mut [u16],
) -> usize {
    let n_out = out_w as usize * out_h as usize;
    assert!(out.len() == n_out && support.len() == n_out, "output sizes");
    let w = width as usize;
    let mut vals: Vec<f32> = Vec::new();
    let mut valid_out = 0;
    for oy in 0..out_h {
        let (y0, y1) = Crop::footprint(crop.y0, crop.height, out_h, oy);
        for ox in 0..out_w {
            let (x0, x1) = Crop::footprint(crop.x0, crop.width, out_w, ox);
            vals.clear();
            for y in y0..y1 {
                vals.extend(
                    depth[y * w + x0..y * w + x1]
                        .iter()
                        .copied()
                        .filter(|&z| is_valid(z)),
                );
            }
            let o = oy as usize * out_w as usize + ox as usize;
            out[o] = INVALID_DEPTH_M;
            support[o] = 0;
            if vals.is_empty() {
                continue;
            }
            let mid = (vals.len() - 1) / 2;
            let median = *vals.select_nth_unstable_by(mid, f32::total_cmp).1;
            let tol = p.edge_rel * median;
            let (mut sum, mut n) = (0.0f64, 0usize);
            for &z in &vals {
                if (z - median).abs() <= tol {
                    sum += f64::from(z);
                    n += 1;
                }
            }
            support[o] = u16::try_from(n).unwrap_or(u16::MAX);
            #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
            let enough = n as f32 >= p.min_support * ((y1 - y0) * (x1 - x0)) as f32;
            if enough {
                #[expect(
                    clippy::cast_possible_truncation,
                    clippy::cast_precision_loss,
                    reason = "depths in metres, pixel counts"
                )]
                {
                    out[o] = (sum / n as f64) as f32;
                }
                valid_out += 1;
            }
        }
    }
    valid_out
}

/// A learned model's input and output sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleShape {
    /// Input width, pixels.
    pub input_width: u32,
    /// Input height.
    pub input_height: u32,
    /// Output (depth) width.
    pub output_width: u32,
    /// Output height.
    pub output_height: u32,
}

/// Where one sample is written (a loaned shared-memory sample's blocks, or buffers).
#[derive(Debug)]
pub struct SampleOut<'a> {
    /// Slices at the input size, RGB24, slice after slice.
    pub slices: &'a mut [u8],
    /// Depth at the output size.
    pub depth_m: &'a mut [f32],
    /// 1 where `depth_m` is valid.
    pub mask: &'a mut [u8],
    /// Webcam pixels each output depth averages.
    pub support: &'a mut [u16],
    /// The cleaned depth over the crop at full resolution, when wanted.
    pub full_depth_m: Option<&'a mut [f32]>,
}

/// Registers `depth_m` (the depth sensor's grid `sensor`) densely into the webcam grid
/// `webcam` as `registered`, then cleans it: the depth half of a sample.
///
/// # Errors
/// [`crate::geometry::RegisterError`] when sizes or intrinsics do not add up.
pub fn registered_depth(
    registration: &mut crate::geometry::Registration,
    (depth_m, sensor): (&[f32], &crate::geometry::Intrinsics),
    webcam_from_sensor: &crate::geometry::RigidTransform,
    webcam: &crate::geometry::Intrinsics,
    params: &CleanParams,
    registered: &mut [f32],
) -> Result<CleanStats, crate::geometry::RegisterError> {
    registration.register_dense(depth_m, sensor, webcam_from_sensor, webcam, registered)?;
    Ok(clean(registered, webcam.width, webcam.height, params))
}

/// Fills `out` from the stack's packed RGB24 `slices` (`width` pixels a row) and its cleaned,
/// registered depth: the slices' `crop` resized to the input, depth brought to the output with
/// mask and support, and the full-resolution crop when asked. Returns the valid outputs.
///
/// # Panics
/// When a buffer of `out` does not have the size `shape` (and the crop) give it.
pub fn fill_sample<'s>(
    slices: impl Iterator<Item = &'s [u8]>,
    width: u32,
    registered: &[f32],
    (crop, shape): (Crop, SampleShape),
    params: &CleanParams,
    out: SampleOut<'_>,
) -> usize {
    let per_slice = shape.input_width as usize * shape.input_height as usize * 3;
    for (slice, dst) in slices.zip(out.slices.chunks_exact_mut(per_slice)) {
        resize_rgb(
            slice,
            width,
            crop,
            shape.input_width,
            shape.input_height,
            dst,
        );
    }
    let valid = downsample_valid(
        registered,
        width,
        crop,
        shape.output_width,
        shape.output_height,
        params,
        out.depth_m,
        out.support,
    );
    for (m, &z) in out.mask.iter_mut().zip(out.depth_m.iter()) {
        *m = u8::from(is_valid(z));
    }
    if let Some(full) = out.full_depth_m {
        let cw = crop.width as usize;
        for (row, dst) in full.chunks_exact_mut(cw).enumerate() {
            let at = (crop.y0 as usize + row) * width as usize + crop.x0 as usize;
            dst.copy_from_slice(&registered[at..at + cw]);
        }
    }
    valid
}

#[cfg(test)]
#[expect(clippy::float_cmp, reason = "exact zeros mark invalid pixels")]
mod tests {
    use super::*;

    #[test]
    fn the_centred_crop_keeps_the_aspect_and_the_middle() {
        assert_eq!(
            Crop::centred(640, 480, 1, 1),
            Crop {
                x0: 80,
                y0: 0,
                width: 480,
                height: 480
            }
        );
        assert_eq!(
            Crop::centred(480, 640, 1, 1),
            Crop {
                x0: 0,
                y0: 80,
                width: 480,
                height: 480
            }
        );
        assert_eq!(Crop::centred(640, 480, 4, 3).width, 640);
        // Footprints tile the crop exactly.
        let mut covered = 0;
        for i in 0..224 {
            let (a, b) = Crop::footprint(80, 480, 224, i);
            assert_eq!(a, 80 + covered);
            covered = b - 80;
        }
        assert_eq!(covered, 480);
    }

    #[test]
    fn the_area_resize_averages_each_footprint() {
        // 4×2 image: left half 10, right half 200 (one channel pattern in all three).
        let mut src = Vec::new();
        for _ in 0..2 {
            for x in 0..4 {
                let v = if x < 2 { 10 } else { 200 };
                src.extend_from_slice(&[v, v, v]);
            }
        }
        let crop = Crop::centred(4, 2, 2, 1);
        let mut out = [0u8; 6];
        resize_rgb(&src, 4, crop, 2, 1, &mut out);
        assert_eq!(out, [10, 10, 10, 200, 200, 200]);
        let mut one = [0u8; 3];
        resize_rgb(&src, 4, crop, 1, 1, &mut one);
        assert_eq!(one, [105, 105, 105]);
    }

    #[test]
    fn the_row_pass_gives_the_footprint_means_exactly() {
        // Each output pixel is the rounded mean of its footprint, computed here footprint by
        // footprint, for shrinking by non-integer ratios, by nothing, and for enlarging.
        let (w, h) = (37u32, 23u32);
        let src: Vec<u8> = (0..w * h * 3)
            .map(|i| u8::try_from((i * 7919 + i / 5) % 251).unwrap_or(0))
            .collect();
        for (aw, ah, ow, oh) in [(1, 1, 7, 7), (4, 3, 9, 5), (1, 1, 23, 23), (3, 2, 45, 30)] {
            let crop = Crop::centred(w, h, aw, ah);
            let mut got = vec![0u8; (ow * oh * 3) as usize];
            resize_rgb(&src, w, crop, ow, oh, &mut got);
            for oy in 0..oh {
                let (y0, y1) = Crop::footprint(crop.y0, crop.height, oh, oy);
                for ox in 0..ow {
                    let (x0, x1) = Crop::footprint(crop.x0, crop.width, ow, ox);
                    for c in 0..3 {
                        let (mut sum, mut n) = (0u32, 0u32);
                        for y in y0..y1 {
                            for x in x0..x1 {
                                sum += u32::from(src[(y * w as usize + x) * 3 + c]);
                                n += 1;
                            }
                        }
                        let want = u8::try_from((sum + n / 2) / n).unwrap_or(0);
                        let at = ((oy * ow + ox) * 3) as usize + c;
                        assert_eq!(got[at], want, "{ow}×{oh} at ({ox}, {oy}) channel {c}");
                    }
                }
            }
        }
    }

    /// A 12×8 depth image: a foreground at 1 m on the left, a wall at 3 m on the right, and a
    /// column of flying pixels at 2 m between them.
    fn edge_scene() -> Vec<f32> {
        let (w, h) = (12, 8);
        let mut d = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                d[y * w + x] = match x {
                    0..=4 => 1.0,
                    5 => 2.0,
                    _ => 3.0,
                };
            }
        }
        d
    }

    #[test]
    fn flying_pixels_between_two_surfaces_are_removed_and_surfaces_kept() {
        let mut d = edge_scene();
        let removed = remove_flying(&mut d, 12, 8, 0.05);
        assert_eq!(removed, 8, "the whole 2 m column");
        for y in 0..8 {
            assert_eq!(d[y * 12 + 5], 0.0);
            assert_eq!(d[y * 12 + 4], 1.0, "the foreground edge stays");
            assert_eq!(d[y * 12 + 6], 3.0, "the wall edge stays");
        }
        // An isolated reading with no neighbour on its surface goes too.
        let mut speck = vec![0.0f32; 9];
        speck[4] = 2.0;
        speck[0] = 4.0;
        assert_eq!(remove_flying(&mut speck, 3, 3, 0.05), 2);
    }

    #[test]
    fn the_opening_drops_specks_and_never_adds_pixels() {
        let (w, h) = (9usize, 9usize);
        let mut d = vec![0.0f32; w * h];
        // A 5×5 block and a lone pixel.
        for y in 2..7 {
            for x in 2..7 {
                d[y * w + x] = 2.0;
            }
        }
        d[0] = 2.0;
        let before = d.clone();
        let removed = open_valid(&mut d, 9, 9, 1);
        assert_eq!(removed, 1);
        assert_eq!(d[0], 0.0);
        for i in 0..w * h {
            assert!(
                d[i] == before[i] || d[i] == 0.0,
                "pixel {i} changed to {}",
                d[i]
            );
        }
    }

    #[test]
    fn the_blur_smooths_a_surface_but_not_across_an_occlusion_edge() {
        let mut d = edge_scene();
        remove_flying(&mut d, 12, 8, 0.05);
        // Noise on the foreground.
        d[3 * 12 + 2] = 1.02;
        blur_valid(&mut d, 12, 8, 1.0, 0.05);
        assert!(d[3 * 12 + 2] < 1.02 && d[3 * 12 + 2] > 1.0);
        for y in 0..8 {
            assert!(
                (d[y * 12 + 4] - 1.0).abs() < 0.005,
                "foreground edge {}",
                d[y * 12 + 4]
            );
            assert!(
                (d[y * 12 + 6] - 3.0).abs() < 1e-5,
                "no foreground bled into the wall"
            );
            assert_eq!(d[y * 12 + 5], 0.0, "invalid stays invalid");
        }
    }

    #[test]
    fn downsampling_takes_one_side_of_an_edge_and_needs_enough_support() {
        let mut d = edge_scene();
        let p = CleanParams::default();
        // Left as it is, the flying column is the median of the straddling footprint, but too
        // few pixels lie on it for a valid output.
        let crop = Crop::centred(12, 8, 3, 2);
        let (mut out, mut support) = ([0.0f32; 6], [0u16; 6]);
        downsample_valid(&d, 12, crop, 3, 2, &p, &mut out, &mut support);
        assert_eq!((out[1], support[1]), (0.0, 4));
        // Cleaned: 12×8 → 3×2, footprints of 4×4. The middle column's footprint (x 4..8)
        // straddles the edge: 1 m at x = 4, 3 m at 6..8 — the wall wins, at exactly 3 m.
        remove_flying(&mut d, 12, 8, p.edge_rel);
        let valid = downsample_valid(&d, 12, crop, 3, 2, &p, &mut out, &mut support);
        assert_eq!(valid, 6);
        assert_eq!(out[0], 1.0);
        assert_eq!(out[1], 3.0, "never the 1.5–2 m a mean would invent");
        assert_eq!(support[1], 8);
        assert_eq!(out[2], 3.0);
        // With 60 % needed, the straddling footprint (50 % wall) is invalid.
        let strict = CleanParams {
            min_support: 0.6,
            ..p
        };
        downsample_valid(&d, 12, crop, 3, 2, &strict, &mut out, &mut support);
        assert_eq!(out[1], 0.0);
        assert_eq!(support[1], 8, "the support is reported either way");
        // All invalid in, all invalid out.
        let empty = vec![0.0f32; 96];
        assert_eq!(
            downsample_valid(&empty, 12, crop, 3, 2, &p, &mut out, &mut support),
            0
        );
        assert!(out.iter().all(|&z| z == 0.0) && support.iter().all(|&n| n == 0));
    }
}
