//! Occlusion-aware layered defocus.
//!
//! The all-in-focus view (radiance + exact depth per pixel) is cut into depth layers in
//! inverse depth, where thin-lens blur is linear (`c = A·v·|1/s − 1/d|`), so a fixed layer
//! spacing gives a fixed blur step (`layer_step_px` of diameter, i.e. half that in radius).
//! Depth values shared by many pixels (fronto-parallel planes, quantised depth maps) get a
//! layer centred exactly on them, so a plane at the focus distance is rendered with zero
//! blur. For one focus setting every layer's premultiplied colour and coverage is convolved
//! with its own disc of the thin-lens diameter. Consecutive layers whose blur radii agree
//! within [`slab_tolerance_px`] form a slab and are summed (adjacent strips of one slanted
//! surface do not occlude each other; "over" between them would bias the blur towards the
//! near side); slabs are composited back to front with the "over" operator, so a sharp
//! foreground still hides a blurred background. The result is normalised by the accumulated
//! coverage (which undoes the darkening behind holes of the single-view input). Renders
//! are made with a margin beyond the frame (ray-cast for procedural scenes, edge-replicated
//! for RGB-D) so blur reaching in from outside the frame is right.
//!
//! The disc kernel is the exact pixel-integrated disc: the disc convolved with the bilinear
//! (tent) reconstruction of the pixel grid, integrated numerically, so blur changes smoothly
//! even for radii below one pixel and becomes the identity at radius zero. Radii above
//! [`DIRECT_RADIUS_PX`] are convolved on a grid reduced by `k = ⌈r / DIRECT_RADIUS_PX⌉`
//! (box reduction, bilinear expansion) with the reduced radius chosen so the kernel's
//! variance matches the full-resolution disc exactly.
//!
//! Known approximations: surfaces hidden behind a foreground object in the pinhole view are
//! unknown (as in every single-view layered renderer), so a blurred foreground edge spreads
//! outwards over the background but not "inwards" over the hidden background; and at an
//! occluding edge between surfaces whose blur radii differ by about the slab tolerance the
//! sum/over choice can flip between nearby focus settings. Against a per-pixel scatter
//! reference a slanted plane is within 0.44 DN mean absolute error (0.67 DN with "over"
//! between all layers); see the tests.

use focusd_core::optics::LensModel;

/// Largest blur radius (px) convolved at full resolution.
pub const DIRECT_RADIUS_PX: f64 = 6.0;
/// Largest blur radius (px) of a moving object convolved at full resolution: it is blurred
/// afresh every frame, so larger radii take the reduced grid (whose kernel variance still
/// matches the disc's exactly) to keep a frame within a 30 fps budget.
pub const MOVING_DIRECT_RADIUS_PX: f64 = 2.0;
/// Radii below this (px) are rendered as perfectly sharp (bit-exact copy of the layer).
pub const SHARP_RADIUS_PX: f64 = 1e-3;

/// An all-in-focus pinhole view: linear radiance and exact z-depth per pixel, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Linear radiance, `[0, 1]` = 0–255 DN.
    pub rgb: Vec<[f32; 3]>,
    /// z-depth in metres (> 0, finite).
    pub depth_m: Vec<f32>,
}

impl View {
    /// Copy with `margin` extra pixels on every side, replicating the edge pixels (for
    /// RGB-D input, whose content beyond the frame is unknown).
    #[must_use]
    pub fn padded(&self, margin: usize) -> View {
        let (w, h) = (self.width, self.height);
        let (pw, ph) = (w + 2 * margin, h + 2 * margin);
        let mut rgb = Vec::with_capacity(pw * ph);
        let mut depth_m = Vec::with_capacity(pw * ph);
        for y in 0..ph {
            let sy = y.saturating_sub(margin).min(h - 1);
            for x in 0..pw {
                let sx = x.saturating_sub(margin).min(w - 1);
                rgb.push(self.rgb[sy * w + sx]);
                depth_m.push(self.depth_m[sy * w + sx]);
            }
        }
        View {
            width: pw,
            height: ph,
            rgb,
            depth_m,
        }
    }

    /// The centre crop without `margin` pixels on every side.
    #[must_use]
    pub fn cropped(&self, margin: usize) -> View {
        let (w, h) = (self.width - 2 * margin, self.height - 2 * margin);
        let mut rgb = Vec::with_capacity(w * h);
        let mut depth_m = Vec::with_capacity(w * h);
        for y in 0..h {
            let row = (y + margin) * self.width + margin;
            rgb.extend_from_slice(&self.rgb[row..row + w]);
            depth_m.extend_from_slice(&self.depth_m[row..row + w]);
        }
        View {
            width: w,
            height: h,
            rgb,
            depth_m,
        }
    }

    /// Nearest and farthest depth in metres.
    #[must_use]
    pub fn depth_range_m(&self) -> (f64, f64) {
        self.depth_m
            .iter()
            .fold((f64::MAX, 0.0f64), |(lo, hi), &d| {
                (lo.min(f64::from(d)), hi.max(f64::from(d)))
            })
    }
}

/// Margin (px) a render needs beyond the frame so that blur from outside reaches in: the
/// largest blur radius over the focus range for depths in `[near_m, far_m]`, plus 2,
/// capped at 128.
#[must_use]
pub fn blur_margin_px(lens: &LensModel, near_m: f64, far_m: f64) -> usize {
    let (c0, c1) = (
        f64::from(lens.focus.control_min),
        f64::from(lens.focus.control_max),
    );
    let r = [1.0 / near_m, 1.0 / far_m]
        .iter()
        .flat_map(|&q| [c0, c1].map(|c| lens.blur_diameter_px_at_inverse_depth(q, c) / 2.0))
        .fold(0.0f64, f64::max);
    ((r.ceil() as usize) + 2).min(128)
}

/// One depth layer: pixels whose inverse depth lies within half a layer step of `inverse_depth`.
#[derive(Debug, Clone)]
struct Layer {
    inverse_depth_per_m: f64,
    /// Content bounding box `[x0, y0, x1, y1)`.
    bbox: [usize; 4],
    pixels: Vec<u32>,
    /// Premultiplied colour and coverage (1 for the view's own pixels).
    colours: Vec<[f32; 4]>,
}

/// A pixel-integrated disc kernel: rows of taps `(dy, dx_first, weights)`, total weight 1.
#[derive(Debug, Clone)]
pub struct DiscKernel {
    /// Half size: taps lie within `[-half, half]` in both axes.
    pub half: usize,
    rows: Vec<(isize, isize, Vec<f32>)>,
}

impl DiscKernel {
    /// The disc of radius `radius_px` convolved with the bilinear reconstruction filter.
    #[must_use]
    pub fn new(radius_px: f64) -> Self {
        let r = radius_px.max(0.0);
        let half = r.ceil() as usize + 1;
        let size = 2 * half + 1;
        let mut dense = vec![0.0f64; size * size];
        // Sample the disc on a fine symmetric grid and splat each sample bilinearly.
        let per_px = (48.0 / r.max(1e-6)).clamp(8.0, 64.0);
        let m = ((2.0 * r * per_px).ceil() as usize).max(1);
        let step = 2.0 * r / m as f64;
        let c = half as f64;
        for j in 0..m {
            let y = -r + (j as f64 + 0.5) * step;
            for i in 0..m {
                let x = -r + (i as f64 + 0.5) * step;
                if x * x + y * y > r * r && m > 1 {
                    continue;
                }
                let (gx, gy) = (x + c, y + c);
                let (x0, y0) = (gx.floor(), gy.floor());
                let (fx, fy) = (gx - x0, gy - y0);
                let (x0, y0) = (x0 as usize, y0 as usize);
                dense[y0 * size + x0] += (1.0 - fx) * (1.0 - fy);
                dense[y0 * size + x0 + 1] += fx * (1.0 - fy);
                dense[(y0 + 1) * size + x0] += (1.0 - fx) * fy;
                dense[(y0 + 1) * size + x0 + 1] += fx * fy;
            }
        }
        let total: f64 = dense.iter().sum();
        let mut rows = Vec::new();
        for dy in 0..size {
            let row = &dense[dy * size..(dy + 1) * size];
            let Some(first) = row.iter().position(|&v| v > 1e-12 * total) else {
                continue;
            };
            let last = row
                .iter()
                .rposition(|&v| v > 1e-12 * total)
                .unwrap_or(first);
            let taps = row[first..=last]
                .iter()
                .map(|&v| (v / total) as f32)
                .collect();
            rows.push((
                dy as isize - half as isize,
                first as isize - half as isize,
                taps,
            ));
        }
        Self { half, rows }
    }

    /// Per-axis variance of the kernel in px² (for tests: `r²/4 + 1/6`).
    #[must_use]
    pub fn variance_x(&self) -> f64 {
        let mut v = 0.0;
        for (_, first, taps) in &self.rows {
            for (k, &w) in taps.iter().enumerate() {
                let dx = (*first + k as isize) as f64;
                v += f64::from(w) * dx * dx;
            }
        }
        v
    }

    /// `out[y][x] = Σ K[dy][dx] · src[y + half + dy][x + half + dx]`; `src` is
    /// `(ow + 2·half) × (oh + 2·half)`.
    fn convolve(&self, src: &[[f32; 4]], ow: usize, oh: usize, out: &mut Vec<[f32; 4]>) {
        let sw = ow + 2 * self.half;
        let h = self.half as isize;
        out.clear();
        out.resize(ow * oh, [0.0; 4]);
        for y in 0..oh {
            let orow = &mut out[y * ow..(y + 1) * ow];
            for (dy, first, taps) in &self.rows {
                let sy = (y as isize + h + dy) as usize;
                let srow = &src[sy * sw..(sy + 1) * sw];
                for (k, &wk) in taps.iter().enumerate() {
                    let off = (h + first + k as isize) as usize;
                    for (o, s) in orow.iter_mut().zip(&srow[off..off + ow]) {
                        for c in 0..4 {
                            o[c] += wk * s[c];
                        }
                    }
                }
            }
        }
    }
}

impl DiscKernel {
    /// The kernel's marginal along one axis (it is symmetric): taps for `-half..=half`.
    fn marginal(&self) -> Vec<f32> {
        let mut g = vec![0.0f32; 2 * self.half + 1];
        for (_, first, taps) in &self.rows {
            for (k, &w) in taps.iter().enumerate() {
                g[(first + self.half as isize) as usize + k] += w;
            }
        }
        g
    }

    /// [`Self::convolve`] with the marginal along x and then along y instead of the disc.
    fn convolve_separable(
        &self,
        src: &[[f32; 4]],
        ow: usize,
        oh: usize,
        tmp: &mut Vec<[f32; 4]>,
        out: &mut Vec<[f32; 4]>,
    ) {
        let g = self.marginal();
        let (sw, sh) = (ow + 2 * self.half, oh + 2 * self.half);
        tmp.clear();
        tmp.resize(ow * sh, [0.0; 4]);
        for y in 0..sh {
            let srow = &src[y * sw..(y + 1) * sw];
            let trow = &mut tmp[y * ow..(y + 1) * ow];
            for (k, &wk) in g.iter().enumerate() {
                for (t, s) in trow.iter_mut().zip(&srow[k..k + ow]) {
                    for c in 0..4 {
                        t[c] += wk * s[c];
                    }
                }
            }
        }
        out.clear();
        out.resize(ow * oh, [0.0; 4]);
        for y in 0..oh {
            let orow = &mut out[y * ow..(y + 1) * ow];
            for (k, &wk) in g.iter().enumerate() {
                let trow = &tmp[(y + k) * ow..(y + k + 1) * ow];
                for (o, t) in orow.iter_mut().zip(trow) {
                    for c in 0..4 {
                        o[c] += wk * t[c];
                    }
                }
            }
        }
    }
}

/// Reusable buffers of one render.
#[derive(Debug, Default)]
struct Scratch {
    src: Vec<[f32; 4]>,
    tmp: Vec<[f32; 4]>,
    out: Vec<[f32; 4]>,
}

/// A view cut into depth layers for one lens, ready to render any focus setting.
#[derive(Debug, Clone)]
pub struct LayeredRenderer {
    width: usize,
    height: usize,
    margin: usize,
    lens: LensModel,
    layers: Vec<Layer>,
}

/// Groups sorted `(inverse depth, count)` runs into layers no wider than `step`, each
/// centred on its representative: a dominant repeated value where there is one (≥ 64
/// pixels and ≥ 25 % of the candidate span), otherwise the span's midpoint.
fn group_layers(runs: &[(f64, usize)], step: f64) -> Vec<(f64, f64, f64)> {
    let mut groups = Vec::new(); // (lo, hi, rep), inclusive bounds
    let mut i = 0;
    let half = step / 2.0;
    while i < runs.len() {
        let qs = runs[i].0;
        let mut j = i;
        let (mut total, mut best) = (0usize, i);
        while j < runs.len() && runs[j].0 <= qs + step {
            total += runs[j].1;
            if runs[j].1 > runs[best].1 {
                best = j;
            }
            j += 1;
        }
        let (m, mc) = runs[best];
        let dominant = mc >= 64 && mc * 4 >= total;
        let (lo, hi, rep) = if dominant && m - qs > half {
            // Values below the mass point's window form their own (narrower) layer.
            (qs, m - half, qs + (m - half - qs) / 2.0)
        } else if dominant {
            (qs, m + half, m)
        } else {
            (qs, qs + step, qs + half)
        };
        let mut k = i;
        let exclusive_hi = dominant && m - qs > half;
        while k < runs.len() && (runs[k].0 < hi || (!exclusive_hi && runs[k].0 <= hi)) {
            k += 1;
        }
        groups.push((lo, hi, rep));
        i = k.max(i + 1);
    }
    groups
}

/// The coarsest layer spacing in inverse depth (m⁻¹), whatever the blur step. A small aperture
/// blurs little per dioptre — on the `c920` preset one pixel of blur diameter spans 0.9 m⁻¹, so
/// 0.5–2 m would be two layers and every depth in a layer would come into focus at the same
/// control, a depth quantisation no lens has. 0.05 m⁻¹ is a depth step of 0.05·d (1 % at
/// 0.2 m, 5 % at 1 m, 20 % at 4 m), finer than depth from focus resolves on such a lens.
pub const MAX_LAYER_INVERSE_DEPTH_STEP_PER_M: f64 = 0.05;

impl LayeredRenderer {
    /// Cuts `view` into layers for `lens` with a blur-diameter step of `layer_step_px` (and at
    /// most [`MAX_LAYER_INVERSE_DEPTH_STEP_PER_M`] apart in inverse depth).
    /// Content beyond the frame is taken as empty (see [`Self::with_margin`]).
    #[must_use]
    pub fn new(view: &View, lens: &LensModel, layer_step_px: f64) -> Self {
        Self::with_margin(view, 0, lens, layer_step_px)
    }

    /// Like [`Self::new`] for a view rendered (or padded) `margin` pixels beyond the frame
    /// on every side; [`Self::render`] returns the frame without the margin.
    #[must_use]
    pub fn with_margin(view: &View, margin: usize, lens: &LensModel, layer_step_px: f64) -> Self {
        let n = view.width * view.height;
        let slope = lens.blur_px_per_inverse_m().max(1e-9);
        let step = (layer_step_px / slope).min(MAX_LAYER_INVERSE_DEPTH_STEP_PER_M);
        let inv: Vec<f64> = view.depth_m.iter().map(|&d| 1.0 / f64::from(d)).collect();
        let mut order: Vec<u32> = (0..n as u32).collect();
        order.sort_by(|&a, &b| inv[a as usize].total_cmp(&inv[b as usize]));
        let mut runs: Vec<(f64, usize)> = Vec::new();
        for &p in &order {
            let q = inv[p as usize];
            match runs.last_mut() {
                // Bit-identical depths (fronto-parallel planes, quantised maps) form one run.
                Some((v, c)) if v.to_bits() == q.to_bits() => *c += 1,
                _ => runs.push((q, 1)),
            }
        }
        let groups = group_layers(&runs, step);
        let mut layers: Vec<Layer> = groups
            .iter()
            .map(|&(_, _, rep)| Layer {
                inverse_depth_per_m: rep,
                bbox: [usize::MAX, usize::MAX, 0, 0],
                pixels: Vec::new(),
                colours: Vec::new(),
            })
            .collect();
        // Walk pixels in sorted order alongside the groups.
        let mut g = 0;
        for &p in &order {
            let q = inv[p as usize];
            while g + 1 < groups.len() && q >= groups[g + 1].0 {
                g += 1;
            }
            let l = &mut layers[g];
            let (x, y) = (p as usize % view.width, p as usize / view.width);
            l.bbox = [
                l.bbox[0].min(x),
                l.bbox[1].min(y),
                l.bbox[2].max(x + 1),
                l.bbox[3].max(y + 1),
            ];
            l.pixels.push(p);
            let [r, g, b] = view.rgb[p as usize];
            l.colours.push([r, g, b, 1.0]);
        }
        layers.retain(|l| !l.pixels.is_empty());
        Self {
            width: view.width,
            height: view.height,
            margin,
            lens: *lens,
            layers,
        }
    }

    /// Number of depth layers.
    #[must_use]
    pub fn layer_count(&self) -> usize {
        self.layers.len()
    }

    /// The lens this renderer blurs with.
    #[must_use]
    pub fn lens(&self) -> &LensModel {
        &self.lens
    }

    /// Noise-free linear image at focus `control` (fractional values allowed).
    #[must_use]
    pub fn render(&self, control: f64) -> Vec<[f32; 3]> {
        let (w, h) = (self.width, self.height);
        let mut acc = vec![[0.0f32; 4]; w * h];
        let mut slab = vec![[0.0f32; 4]; w * h];
        let mut scratch = Scratch::default();
        let radii: Vec<f64> = self
            .layers
            .iter()
            .map(|l| {
                self.lens
                    .blur_diameter_px_at_inverse_depth(l.inverse_depth_per_m, control)
                    / 2.0
            })
            .collect();
        let mut i = 0;
        while i < self.layers.len() {
            // A slab: consecutive layers (far to near) whose blur radii agree within
            // SLAB_TOLERANCE; they are summed, slabs are composited with "over".
            let (mut lo, mut hi) = (radii[i], radii[i]);
            let mut j = i + 1;
            while j < self.layers.len() {
                let (l2, h2) = (lo.min(radii[j]), hi.max(radii[j]));
                if h2 - l2 > slab_tolerance_px(l2) {
                    break;
                }
                (lo, hi) = (l2, h2);
                j += 1;
            }
            let mut region = [usize::MAX, usize::MAX, 0, 0];
            for (layer, &r) in self.layers[i..j].iter().zip(&radii[i..j]) {
                let got = self.blur_layer(layer, r, false, &mut scratch, &mut slab);
                region = [
                    region[0].min(got[0]),
                    region[1].min(got[1]),
                    region[2].max(got[2]),
                    region[3].max(got[3]),
                ];
            }
            for y in region[1]..region[3] {
                let span = y * w + region[0]..y * w + region[2];
                for (a, sl) in acc[span.clone()].iter_mut().zip(&mut slab[span]) {
                    // Coverage above 1 where summed layers overlap: renormalise.
                    let mut o = *sl;
                    if o[3] > 1.0 {
                        let inv = 1.0 / o[3];
                        o = o.map(|v| v * inv);
                    }
                    over(a, o);
                    *sl = [0.0; 4];
                }
            }
            i = j;
        }
        let m = self.margin;
        let mut out = Vec::with_capacity((w - 2 * m) * (h - 2 * m));
        for y in m..h - m {
            out.extend(acc[y * w + m..(y + 1) * w - m].iter().map(|a| {
                if a[3] > 1e-6 {
                    let inv = 1.0 / a[3];
                    [a[0] * inv, a[1] * inv, a[2] * inv]
                } else {
                    [0.0; 3]
                }
            }));
        }
        out
    }

    /// Adds `layer` blurred with a disc of radius `r` into `slab`; returns the part inside
    /// the image as `[x0, y0, x1, y1)`.
    fn blur_layer(
        &self,
        layer: &Layer,
        r: f64,
        moving: bool,
        s: &mut Scratch,
        slab: &mut [[f32; 4]],
    ) -> [usize; 4] {
        let direct_up_to_px = if moving {
            MOVING_DIRECT_RADIUS_PX
        } else {
            DIRECT_RADIUS_PX
        };
        if r < SHARP_RADIUS_PX {
            for (&p, c) in layer.pixels.iter().zip(&layer.colours) {
                let d = &mut slab[p as usize];
                for k in 0..4 {
                    d[k] += c[k];
                }
            }
            layer.bbox
        } else if r <= direct_up_to_px {
            self.blur_direct(layer, r, moving, s, slab)
        } else {
            self.blur_reduced(layer, r, direct_up_to_px, s, slab)
        }
    }

    /// Composites `moving` (far to near), each defocused for focus `control`, over `mean`:
    /// the frame's noise-free image (no margin) in the camera's 1/256-DN RGB format, as this
    /// renderer made it for the static scene. The layers hold their pixels in the renderer's
    /// padded grid ([`MovingLayer::new`]); `work` is reusable scratch.
    pub(crate) fn composite_over(
        &self,
        moving: &[MovingLayer],
        control: f64,
        mean: &mut [u16],
        work: &mut CompositeScratch,
    ) {
        let (w, h, m) = (self.width, self.height, self.margin);
        if work.slab.len() != w * h {
            work.slab = vec![[0.0; 4]; w * h];
        }
        let fw = w - 2 * m;
        for layer in moving {
            let layer = &layer.0;
            if layer.pixels.is_empty() {
                continue;
            }
            let r = self
                .lens
                .blur_diameter_px_at_inverse_depth(layer.inverse_depth_per_m, control)
                / 2.0;
            let region = self.blur_layer(layer, r, true, &mut work.scratch, &mut work.slab);
            for y in region[1]..region[3] {
                for x in region[0]..region[2] {
                    let sl = &mut work.slab[y * w + x];
                    let inside = (m..w - m).contains(&x) && (m..h - m).contains(&y);
                    if inside {
                        let mut o = *sl;
                        if o[3] > 1.0 {
                            let inv = 1.0 / o[3];
                            o = o.map(|v| v * inv);
                        }
                        let keep = 1.0 - o[3].clamp(0.0, 1.0);
                        let at = ((y - m) * fw + (x - m)) * 3;
                        for c in 0..3 {
                            let bg = f32::from(mean[at + c]);
                            let v = o[c] * (255.0 * 256.0) + keep * bg;
                            mean[at + c] = (v + 0.5).clamp(0.0, 65535.0) as u16;
                        }
                    }
                    *sl = [0.0; 4];
                }
            }
        }
    }

    /// Adds a blurred region `out` (origin `(ox, oy)`, `ow` wide) into `slab`; returns the
    /// part inside the image as `[x0, y0, x1, y1)`.
    fn deposit(
        &self,
        out: &[[f32; 4]],
        ox: isize,
        oy: isize,
        ow: usize,
        slab: &mut [[f32; 4]],
    ) -> [usize; 4] {
        let oh = out.len() / ow;
        let (w, h) = (self.width as isize, self.height as isize);
        let x_lo = ox.max(0);
        let x_hi = (ox + ow as isize).min(w);
        let y_lo = oy.max(0);
        let y_hi = (oy + oh as isize).min(h);
        for y in y_lo..y_hi {
            if x_lo >= x_hi {
                break;
            }
            let j = y - oy;
            let srow = &mut slab[(y * w + x_lo) as usize..(y * w + x_hi) as usize];
            let start = (j * ow as isize + x_lo - ox) as usize;
            let orow = &out[start..start + srow.len()];
            for (d, o) in srow.iter_mut().zip(orow) {
                for c in 0..4 {
                    d[c] += o[c];
                }
            }
        }
        [x_lo, y_lo, x_hi.max(x_lo), y_hi.max(y_lo)].map(|v| v as usize)
    }

    /// `separable`: the disc's marginal along x, then along y (a moving layer's cheap path:
    /// the same variance per axis, a square instead of a round support).
    fn blur_direct(
        &self,
        layer: &Layer,
        r: f64,
        separable: bool,
        s: &mut Scratch,
        slab: &mut [[f32; 4]],
    ) -> [usize; 4] {
        let k = DiscKernel::new(r);
        let hk = k.half as isize;
        let [x0, y0, x1, y1] = layer.bbox.map(|v| v as isize);
        // Output covers the bbox dilated by half; the source another half beyond.
        let (ow, oh) = ((x1 - x0 + 2 * hk) as usize, (y1 - y0 + 2 * hk) as usize);
        let (ox, oy) = (x0 - hk, y0 - hk);
        let sw = ow + 2 * k.half;
        let (sx, sy) = (ox - hk, oy - hk);
        s.src.clear();
        s.src.resize(sw * (oh + 2 * k.half), [0.0; 4]);
        for (&p, c) in layer.pixels.iter().zip(&layer.colours) {
            let (x, y) = (
                (p as usize % self.width) as isize,
                (p as usize / self.width) as isize,
            );
            s.src[((y - sy) as usize) * sw + (x - sx) as usize] = *c;
        }
        if separable {
            k.convolve_separable(&s.src, ow, oh, &mut s.tmp, &mut s.out);
        } else {
            k.convolve(&s.src, ow, oh, &mut s.out);
        }
        self.deposit(&s.out, ox, oy, ow, slab)
    }

    fn blur_reduced(
        &self,
        layer: &Layer,
        r: f64,
        direct_up_to_px: f64,
        s: &mut Scratch,
        slab: &mut [[f32; 4]],
    ) -> [usize; 4] {
        let k = (r / direct_up_to_px).ceil().max(2.0);
        let ki = k as isize;
        // Variance match: full-res kernel r²/4 + 1/6 per axis; reduced path adds the box
        // (k²/12), its own tent (k²/6) and the bilinear expansion (k²/6).
        let rho = ((r * r + 2.0 / 3.0) / (k * k) - 5.0 / 3.0).max(0.0).sqrt();
        let kern = DiscKernel::new(rho);
        let hk = kern.half as isize;
        let [x0, y0, x1, y1] = layer.bbox.map(|v| v as isize);
        let cw = (x1 - x0 + ki - 1) / ki; // content in reduced pixels
        let ch = (y1 - y0 + ki - 1) / ki;
        let margin = hk + 1;
        let (lw, lh) = ((cw + 2 * margin) as usize, (ch + 2 * margin) as usize);
        // Reduced output pixel (i, j) covers full-res [lox + i·k, lox + (i + 1)·k).
        let (lox, loy) = (x0 - margin * ki, y0 - margin * ki);
        let sw = lw + 2 * kern.half;
        let (sox, soy) = (lox - hk * ki, loy - hk * ki);
        s.src.clear();
        s.src.resize(sw * (lh + 2 * kern.half), [0.0; 4]);
        let norm = 1.0 / (k * k) as f32;
        for (&p, c) in layer.pixels.iter().zip(&layer.colours) {
            let (x, y) = (
                (p as usize % self.width) as isize,
                (p as usize / self.width) as isize,
            );
            let i = ((x - sox) / ki) as usize;
            let j = ((y - soy) / ki) as usize;
            let d = &mut s.src[j * sw + i];
            for k in 0..4 {
                d[k] += c[k] * norm;
            }
        }
        kern.convolve(&s.src, lw, lh, &mut s.out);
        // Bilinear expansion straight into the slab.
        let (w, h) = (self.width as isize, self.height as isize);
        let fx_lo = lox.max(0);
        let fx_hi = (lox + lw as isize * ki).min(w);
        let fy_lo = loy.max(0);
        let fy_hi = (loy + lh as isize * ki).min(h);
        let centre = (k - 1.0) / 2.0;
        let coord = |f: isize, o: isize, n: usize| {
            let u = ((f - o) as f64 - centre) / k;
            let u = u.clamp(0.0, (n - 1) as f64);
            let i0 = (u.floor() as usize).min(n.saturating_sub(2));
            let t = (u - i0 as f64) as f32;
            (i0, (i0 + 1).min(n - 1), t)
        };
        let cols: Vec<(usize, usize, f32)> = (fx_lo..fx_hi).map(|x| coord(x, lox, lw)).collect();
        for y in fy_lo..fy_hi {
            let (j0, j1, ty) = coord(y, loy, lh);
            let r0 = &s.out[j0 * lw..(j0 + 1) * lw];
            let r1 = &s.out[j1 * lw..(j1 + 1) * lw];
            let srow = &mut slab[(y * w + fx_lo) as usize..(y * w + fx_hi) as usize];
            for (d, &(i0, i1, tx)) in srow.iter_mut().zip(&cols) {
                for c in 0..4 {
                    let top = r0[i0][c] + tx * (r0[i1][c] - r0[i0][c]);
                    let bot = r1[i0][c] + tx * (r1[i1][c] - r1[i0][c]);
                    d[c] += top + ty * (bot - top);
                }
            }
        }
        [fx_lo, fy_lo, fx_hi.max(fx_lo), fy_hi.max(fy_lo)].map(|v| v as usize)
    }
}

/// A moving object as one depth layer of premultiplied colour and coverage, in a
/// [`LayeredRenderer`]'s padded grid, ready for [`LayeredRenderer::composite_over`]. Its
/// buffers are kept from frame to frame.
#[derive(Debug, Clone)]
pub(crate) struct MovingLayer(Layer);

impl Default for MovingLayer {
    fn default() -> Self {
        Self(Layer {
            inverse_depth_per_m: 0.0,
            bbox: [usize::MAX, usize::MAX, 0, 0],
            pixels: Vec::new(),
            colours: Vec::new(),
        })
    }
}

impl MovingLayer {
    /// Empties the layer for a face at `depth_m`, keeping its buffers.
    pub(crate) fn reset(&mut self, depth_m: f64) {
        let l = &mut self.0;
        l.inverse_depth_per_m = 1.0 / depth_m;
        l.bbox = [usize::MAX, usize::MAX, 0, 0];
        l.pixels.clear();
        l.colours.clear();
    }

    /// Adds padded-grid pixel `(x, y)` of a grid `padded_width` wide with premultiplied RGBA
    /// `c`.
    #[inline]
    pub(crate) fn push(&mut self, x: usize, y: usize, padded_width: usize, c: [f32; 4]) {
        let l = &mut self.0;
        l.bbox = [
            l.bbox[0].min(x),
            l.bbox[1].min(y),
            l.bbox[2].max(x + 1),
            l.bbox[3].max(y + 1),
        ];
        l.pixels.push((y * padded_width + x) as u32);
        l.colours.push(c);
    }
}

/// Reusable buffers of [`LayeredRenderer::composite_over`].
#[derive(Debug, Default)]
pub(crate) struct CompositeScratch {
    slab: Vec<[f32; 4]>,
    scratch: Scratch,
}

/// Blur radii (px) within which consecutive depth layers are summed instead of occluding
/// each other: `max(1, 0.25 · r)`.
///
/// "Over" between adjacent layers of one continuous surface (a slanted plane cut into
/// strips) would wrongly let each strip occlude the next and bias the blur towards the
/// near side; summing is exact there. Occluding edges separate layers whose blur differs
/// much more (a sharp foreground over a blurred background), and those still occlude.
#[must_use]
pub fn slab_tolerance_px(r_px: f64) -> f64 {
    (0.25 * r_px).max(1.0)
}

/// Premultiplied "over": `a ← o + (1 − o.α) · a`.
#[inline]
fn over(a: &mut [f32; 4], o: [f32; 4]) {
    let t = 1.0 - o[3].clamp(0.0, 1.0);
    for c in 0..4 {
        a[c] = o[c] + t * a[c];
    }
}

/// Lanczos-3 taps for resampling a line of `len` samples at `src(i)` for every output `i`:
/// (first source index, six normalised weights), edges clamped by the caller.
fn lanczos_taps(len: usize, src: impl Fn(usize) -> f64) -> Vec<(isize, [f32; 6])> {
    let sinc = |x: f64| {
        if x.abs() < 1e-9 {
            1.0
        } else {
            let px = std::f64::consts::PI * x;
            px.sin() / px
        }
    };
    (0..len)
        .map(|i| {
            let p = src(i);
            let base = p.floor();
            let mut wts = [0.0f64; 6];
            for (k, wt) in wts.iter_mut().enumerate() {
                let d = p - (base + k as f64 - 2.0);
                *wt = if d.abs() < 3.0 {
                    sinc(d) * sinc(d / 3.0)
                } else {
                    0.0
                };
            }
            let sum: f64 = wts.iter().sum();
            (base as isize - 2, wts.map(|v| (v / sum) as f32))
        })
        .collect()
}

/// Magnifies `img` by `m` about `(cx, cy)` (focus breathing), edges clamped.
///
/// Separable Lanczos-3: bilinear interpolation would low-pass the image by an amount that
/// varies with the sub-pixel phase (none at phase 0, a [½, ½] average at phase ½), a blur
/// pattern no lens makes and one that a focus measure — a high-pass energy — picks up.
#[must_use]
pub fn magnify(img: &[[f32; 3]], w: usize, h: usize, cx: f64, cy: f64, m: f64) -> Vec<[f32; 3]> {
    let xs = lanczos_taps(w, |x| cx + (x as f64 - cx) / m);
    let ys = lanczos_taps(h, |y| cy + (y as f64 - cy) / m);
    let mut rows = vec![[0.0f32; 3]; w * h];
    for y in 0..h {
        let src = &img[y * w..(y + 1) * w];
        for (x, &taps) in xs.iter().enumerate() {
            rows[y * w + x] = tap_sum(taps, w, |i| src[i]);
        }
    }
    let mut out = vec![[0.0f32; 3]; w * h];
    for (y, &taps) in ys.iter().enumerate() {
        for x in 0..w {
            // Lanczos rings a little at hard edges; radiance stays non-negative.
            out[y * w + x] = tap_sum(taps, h, |i| rows[i * w + x]).map(|c| c.max(0.0));
        }
    }
    out
}

/// The weighted sum of six taps from `first` along a line of `len` samples (`at(i)`), indices
/// clamped to the line.
#[inline]
fn tap_sum(
    (first, wts): (isize, [f32; 6]),
    len: usize,
    at: impl Fn(usize) -> [f32; 3],
) -> [f32; 3] {
    let mut v = [0.0f32; 3];
    for (k, &wt) in wts.iter().enumerate() {
        let p = at((first + k as isize).clamp(0, len as isize - 1) as usize);
        for c in 0..3 {
            v[c] += wt * p[c];
        }
    }
    v
}

/// Nearest-neighbour version of [`magnify`] for depth maps.
#[must_use]
pub fn magnify_nearest(img: &[f32], w: usize, h: usize, cx: f64, cy: f64, m: f64) -> Vec<f32> {
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        let sy = (cy + (y as f64 - cy) / m)
            .round()
            .clamp(0.0, (h - 1) as f64) as usize;
        for x in 0..w {
            let sx = (cx + (x as f64 - cx) / m)
                .round()
                .clamp(0.0, (w - 1) as f64) as usize;
            out.push(img[sy * w + sx]);
        }
    }
    out
}

#[cfg(test)]
#[expect(clippy::float_cmp, reason = "the tests assert bit-exact copies")]
mod tests {
    use super::*;
    use crate::scene::{Plane, Scene};
    use crate::texture::{Texture, TextureKind};
    use crate::LensPreset;
    use focusd_core::geometry::Intrinsics;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// The dslr preset at a small test width (blur in pixels scales down with it).
    fn small_dslr(width: u32) -> (LensModel, Intrinsics) {
        let lens = LensPreset::Dslr.lens_model(width);
        let f = lens.lens.focal_length_px();
        let height = width * 3 / 4;
        let k = Intrinsics {
            width,
            height,
            fx: f,
            fy: f,
            cx: (f64::from(width) - 1.0) / 2.0,
            cy: (f64::from(height) - 1.0) / 2.0,
            distortion: [0.0; 5],
        };
        (lens, k)
    }

    fn textured(kind: TextureKind, seed: u64) -> Texture {
        Texture::generate(kind, 256, 256, true, &mut ChaCha8Rng::seed_from_u64(seed))
    }

    /// Fronto-parallel rectangle covering image columns `[x0, x1)` fully in height.
    fn fronto(k: &Intrinsics, depth: f64, x0: f64, x1: f64, texture: usize) -> Plane {
        let u0 = (x0 - 0.5 - k.cx) / k.fx * depth;
        let u1 = (x1 - 0.5 - k.cx) / k.fx * depth;
        let half_v = f64::from(k.height) / k.fy * depth;
        let mut p = Plane::oriented(
            [f64::midpoint(u0, u1), 0.0, depth],
            0.0,
            0.0,
            Some([(u1 - u0) / 2.0, half_v]),
            texture,
        );
        p.texture_span_m = [0.05, 0.05];
        p.half_extent_m = Some([(u1 - u0) / 2.0, half_v]);
        // Let the texture tile at a fixed physical scale instead of stretching.
        p.texture_span_m = [0.3 * depth / 1.0, 0.3 * depth / 1.0];
        p
    }

    /// Mean squared 4-neighbour Laplacian of the green channel inside `[x0, x1) × [y0, y1)`.
    fn laplacian_energy(img: &[[f32; 3]], w: usize, rect: [usize; 4]) -> f64 {
        let [x0, y0, x1, y1] = rect;
        let mut e = 0.0;
        let mut n = 0.0;
        for y in y0..y1 {
            for x in x0..x1 {
                let c = f64::from(img[y * w + x][1]);
                let l = f64::from(img[y * w + x - 1][1])
                    + f64::from(img[y * w + x + 1][1])
                    + f64::from(img[(y - 1) * w + x][1])
                    + f64::from(img[(y + 1) * w + x][1])
                    - 4.0 * c;
                e += l * l;
                n += 1.0;
            }
        }
        e / n
    }

    #[test]
    fn disc_kernel_is_normalised_symmetric_and_has_the_disc_variance() {
        let mut last_var = 0.0;
        for r in [0.05, 0.3, 0.8, 1.7, 3.2, 5.9] {
            let k = DiscKernel::new(r);
            let sum: f64 = k
                .rows
                .iter()
                .flat_map(|(_, _, t)| t)
                .map(|&w| f64::from(w))
                .sum();
            assert!((sum - 1.0).abs() < 1e-5, "r={r}: sum {sum}");
            // Sampled at pixel centres, the variance grows monotonically from 0 and tends to
            // the continuous disc ⊛ tent value r²/4 + 1/6 once the disc spans pixels.
            let v = k.variance_x();
            assert!(v > last_var, "r={r}: {v} <= {last_var}");
            last_var = v;
            if r > 1.5 {
                let expect = r * r / 4.0 + 1.0 / 6.0;
                assert!((v - expect).abs() < 0.02 * expect, "r={r}: {v} vs {expect}");
            }
            for (dy, first, taps) in &k.rows {
                // Mirror symmetry in x within every row.
                assert_eq!(*first, -(*first + taps.len() as isize - 1), "r={r} dy={dy}");
            }
        }
        // Radius 0 is the identity.
        let k = DiscKernel::new(0.0);
        assert_eq!(k.rows.len(), 1);
        assert!((k.rows[0].2.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!(k.rows[0].2.iter().filter(|&&w| w > 1e-6).count() == 1);
    }

    /// Blur variance of a single bright pixel on a dark layer at the same depth.
    fn point_spread_variance(lens: &LensModel, depth: f32, control: f64) -> f64 {
        let (w, h) = (96usize, 96usize);
        let mut rgb = vec![[0.0f32; 3]; w * h];
        rgb[48 * w + 48] = [1.0; 3];
        let view = View {
            width: w,
            height: h,
            rgb,
            depth_m: vec![depth; w * h],
        };
        let img = LayeredRenderer::new(&view, lens, 0.5).render(control);
        let (mut s, mut v) = (0.0, 0.0);
        for y in 0..h {
            for x in 0..w {
                let p = f64::from(img[y * w + x][0]);
                s += p;
                v += p * (x as f64 - 48.0).powi(2);
            }
        }
        assert!((s - 1.0).abs() < 1e-3, "energy is conserved: {s}");
        v / s
    }

    #[test]
    fn reduced_resolution_blur_matches_the_full_resolution_variance() {
        let (lens, _) = small_dslr(640);
        let ctl = 100.0;
        let s = lens.in_focus_distance_m(ctl);
        for target_r in [2.0, 5.9, 6.1, 9.0, 17.0] {
            // Depth behind focus with blur radius target_r.
            let inv = 1.0 / s
                - 2.0 * target_r / lens.blur_diameter_px_at_inverse_depth(0.0, ctl) * (1.0 / s);
            let d = (1.0 / inv) as f32;
            let r = lens.blur_diameter_px(f64::from(d), ctl) / 2.0;
            let v = point_spread_variance(&lens, d, ctl);
            let expect = r * r / 4.0 + 1.0 / 6.0;
            assert!((v - expect).abs() < 0.04 * expect, "r={r}: {v} vs {expect}");
        }
    }

    fn three_plane_scene(k: &Intrinsics, depths: [f64; 3]) -> Scene {
        let w = f64::from(k.width);
        let mut planes = vec![Plane::oriented([0.0, 0.0, 4.0], 0.0, 0.0, None, 3)];
        planes[0].texture_span_m = [1.0, 1.0];
        for (i, d) in depths.iter().enumerate() {
            let x0 = w * i as f64 / 3.0;
            planes.push(fronto(k, *d, x0, x0 + w / 3.0, i));
        }
        Scene {
            planes,
            textures: vec![
                textured(TextureKind::DeadLeaves, 1),
                textured(TextureKind::Fractal, 2),
                textured(TextureKind::DeadLeaves, 3),
                textured(TextureKind::Fractal, 4),
            ],
        }
    }

    #[test]
    fn plane_at_focus_is_exactly_sharp_and_blur_grows_with_inverse_depth_offset() {
        let (lens, k) = small_dslr(160);
        let depths = [0.7, 1.3, 2.6];
        let scene = three_plane_scene(&k, depths);
        let view = scene.render_pinhole(&k);
        let r = LayeredRenderer::new(&view, &lens, 1.0);
        let w = view.width;
        let ctl = lens.control_for_distance(1.3);
        let img = r.render(ctl);
        // The middle plane is at the focus distance: its pixels are the all-in-focus ones.
        let third = w / 3;
        // Away from the neighbours, whose blur spreads over this plane's edges.
        let rect = [third + 12, 4, 2 * third - 12, view.height - 4];
        for y in rect[1]..rect[3] {
            for x in rect[0]..rect[2] {
                assert_eq!(img[y * w + x], view.rgb[y * w + x], "({x},{y})");
            }
        }
        let sharp = laplacian_energy(&view.rgb, w, rect);
        assert!(
            sharp > 2e-5,
            "the texture has high-frequency energy: {sharp}"
        );
        // Moving the focus away either side (in equal steps of 1/s) loses energy
        // monotonically, and symmetrically in inverse depth.
        let inv_d = 1.0 / 1.3;
        let mut last_near = sharp;
        let mut last_far = sharp;
        for k_step in 1..=6 {
            let delta = 0.04 * f64::from(k_step);
            let c_near = lens.control_for_distance(1.0 / (inv_d + delta));
            let c_far = lens.control_for_distance(1.0 / (inv_d - delta));
            let e_near = laplacian_energy(&r.render(c_near), w, rect);
            let e_far = laplacian_energy(&r.render(c_far), w, rect);
            assert!(e_near < last_near && e_far < last_far, "step {k_step}");
            assert!(
                (e_near - e_far).abs() < 0.15 * e_near.max(e_far),
                "{e_near} {e_far}"
            );
            last_near = e_near;
            last_far = e_far;
        }
        assert!(last_near < 0.2 * sharp);
    }

    #[test]
    fn sharpest_slice_of_each_plane_matches_its_depth() {
        let (lens, k) = small_dslr(160);
        let depths = [0.6, 1.1, 2.4];
        let scene = three_plane_scene(&k, depths);
        let view = scene.render_pinhole(&k);
        let r = LayeredRenderer::new(&view, &lens, 1.0);
        let w = view.width;
        let third = w / 3;
        let controls: Vec<i32> = (0..=50).map(|i| i * 5).collect();
        let slices: Vec<Vec<[f32; 3]>> = controls.iter().map(|&c| r.render(f64::from(c))).collect();
        for (i, &d) in depths.iter().enumerate() {
            let rect = [i * third + 5, 5, (i + 1) * third - 5, view.height - 5];
            let energies: Vec<f64> = slices
                .iter()
                .map(|s| laplacian_energy(s, w, rect))
                .collect();
            let best = energies
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .map(|(j, _)| controls[j])
                .unwrap();
            let truth = lens.control_for_distance(d);
            assert!(
                (f64::from(best) - truth).abs() <= 5.0,
                "plane at {d} m: sharpest slice at control {best}, depth says {truth:.1}"
            );
        }
    }

    #[test]
    fn background_does_not_bleed_through_a_sharp_foreground_edge() {
        let (lens, k) = small_dslr(160);
        let w = k.width as usize;
        let fg_depth = 0.8;
        let make = |bright: bool| {
            let mut bg = Plane::oriented([0.0, 0.0, 3.0], 0.0, 0.0, None, 1);
            bg.texture_span_m = [1.0, 1.0];
            let fg = fronto(&k, fg_depth, -60.0, f64::from(k.width) / 2.0, 0);
            let mut rng = ChaCha8Rng::seed_from_u64(8);
            let bg_tex = Texture::generate(TextureKind::Flat, 8, 8, true, &mut rng);
            let bg_tex = if bright {
                let mut t = bg_tex;
                t.paint_flat_patch([0.0, 0.0, 1.0, 1.0], [1.0, 1.0, 1.0]);
                t
            } else {
                let mut t = bg_tex;
                t.paint_flat_patch([0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 0.0]);
                t
            };
            Scene {
                planes: vec![bg, fg],
                textures: vec![textured(TextureKind::DeadLeaves, 5), bg_tex],
            }
        };
        // Render 8 px beyond the frame so blur from outside the frame is right too.
        let margin = 8;
        let mut kp = k;
        kp.width += 2 * margin as u32;
        kp.height += 2 * margin as u32;
        kp.cx += margin as f64;
        kp.cy += margin as f64;
        let (bright_p, dark_p) = (
            make(true).render_pinhole(&kp),
            make(false).render_pinhole(&kp),
        );
        let bright = bright_p.cropped(margin);
        let rb = LayeredRenderer::with_margin(&bright_p, margin, &lens, 1.0);
        let rd = LayeredRenderer::with_margin(&dark_p, margin, &lens, 1.0);
        // Exactly in focus: every foreground pixel, even at the edge, is untouched by the
        // (blurred, bright) background.
        let at_fg = lens.control_for_distance(fg_depth);
        let (ib, id) = (rb.render(at_fg), rd.render(at_fg));
        let edge = w / 2; // first background column
        for y in 0..k.height as usize {
            for x in 0..edge {
                assert_eq!(ib[y * w + x], bright.rgb[y * w + x], "({x},{y})");
                assert_eq!(ib[y * w + x], id[y * w + x]);
            }
            // The background side is blurred (the bright wall is far out of focus), so it
            // differs from the all-in-focus image right next to the edge.
        }
        // Slightly out of focus (r ≈ 0.7 px): beyond the kernel's reach the foreground does
        // not depend on the background at all.
        let inv = 1.0 / fg_depth + 1.4 / lens.blur_px_per_inverse_m();
        let ctl = lens.control_for_distance(1.0 / inv);
        let r_px = lens.blur_diameter_px(fg_depth, ctl) / 2.0;
        assert!(r_px > 0.5 && r_px < 1.0, "{r_px}");
        let (ib, id) = (rb.render(ctl), rd.render(ctl));
        let reach = DiscKernel::new(r_px).half;
        for y in 0..k.height as usize {
            for x in 0..edge - reach {
                let (a, b) = (ib[y * w + x], id[y * w + x]);
                for c in 0..3 {
                    assert!((a[c] - b[c]).abs() < 1e-6, "({x},{y}): {a:?} vs {b:?}");
                }
            }
        }
    }

    #[test]
    fn slanted_plane_matches_a_per_pixel_scatter_reference() {
        let (lens, k) = small_dslr(160);
        let margin = 14usize;
        let mut kp = k;
        kp.width += 2 * margin as u32;
        kp.height += 2 * margin as u32;
        kp.cx += margin as f64;
        kp.cy += margin as f64;
        let mut plane = Plane::oriented([0.0, 0.0, 1.2], 50f64.to_radians(), 0.0, None, 0);
        plane.texture_span_m = [0.3, 0.3];
        let scene = Scene {
            planes: vec![plane],
            textures: vec![textured(TextureKind::DeadLeaves, 11)],
        };
        let padded = scene.render_pinhole(&kp);
        let ctl = lens.control_for_distance(0.55);
        let layered = LayeredRenderer::with_margin(&padded, margin, &lens, 1.0).render(ctl);
        // Reference: every source pixel spreads its own exact disc (no layers, no occlusion:
        // a plane does not occlude itself).
        let (pw, ph) = (padded.width, padded.height);
        let mut reference = vec![[0.0f64; 3]; pw * ph];
        let mut kernels = std::collections::HashMap::<u64, DiscKernel>::default();
        let mut max_r: f64 = 0.0;
        for q in 0..pw * ph {
            let r = lens.blur_diameter_px(f64::from(padded.depth_m[q]), ctl) / 2.0;
            max_r = max_r.max(r);
            let kern = kernels
                .entry((r * 200.0).round() as u64)
                .or_insert_with(|| DiscKernel::new((r * 200.0).round() / 200.0));
            let (qx, qy) = ((q % pw) as isize, (q / pw) as isize);
            for (dy, first, taps) in &kern.rows {
                let y = qy + dy;
                if y < 0 || y >= ph as isize {
                    continue;
                }
                for (i, &wt) in taps.iter().enumerate() {
                    let x = qx + first + i as isize;
                    if x < 0 || x >= pw as isize {
                        continue;
                    }
                    let o = &mut reference[y as usize * pw + x as usize];
                    for (oc, &sc) in o.iter_mut().zip(&padded.rgb[q]) {
                        *oc += f64::from(wt) * f64::from(sc);
                    }
                }
            }
        }
        assert!(
            max_r > 4.0 && max_r + 2.0 < margin as f64,
            "blur up to {max_r} px"
        );
        let (w, h) = (k.width as usize, k.height as usize);
        let (mut abs, mut signed, mut n) = (0.0, 0.0, 0.0);
        for y in 0..h {
            for x in 0..w {
                let a = layered[y * w + x];
                let b = reference[(y + margin) * pw + x + margin];
                for c in 0..3 {
                    let e = f64::from(a[c]) - b[c];
                    abs += e.abs();
                    signed += e;
                    n += 1.0;
                }
            }
        }
        let (mae, bias) = (abs / n * 255.0, signed / n * 255.0);
        eprintln!("slanted plane: mean |error| {mae:.3} DN, bias {bias:.3} DN");
        assert!(mae < 0.55, "mean |layered − reference| = {mae} DN");
        assert!(bias.abs() < 0.1, "bias {bias} DN");
    }
}
