//! Procedural textures with natural-image statistics: 1/f ("pink") fractal noise, dead
//! leaves (occluding discs and rectangles with a scale-invariant size law: edges at all
//! scales), square-wave stripes, checkers, and flat (textureless) patches.
//!
//! Values are linear reflectances in `[0, 1]`, stored as 8-bit texels.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// Which generator made a texture (kebab-case in scenario files: `dead-leaves`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TextureKind {
    /// Sum of value-noise octaves of equal amplitude: equal contrast per octave, the 1/f
    /// amplitude spectrum of natural images (Field 1987).
    Fractal,
    /// Dead leaves: random discs and rectangles, radii with density ∝ r⁻³.
    DeadLeaves,
    /// Square-wave grating at a random orientation and period, over faint noise.
    Stripes,
    /// Checkerboard at a random scale.
    Checker,
    /// One constant colour: no texture at all.
    Flat,
}

/// A texture image sampled bilinearly.
#[derive(Debug, Clone)]
pub struct Texture {
    width: usize,
    height: usize,
    texels: Vec<[u8; 3]>,
    /// The generator, for tests and metadata.
    pub kind: TextureKind,
    /// Whether it tiles (for unbounded planes) or clamps at its border.
    pub wrap: bool,
}

impl Texture {
    /// Samples at normalised coordinates `(u, v)` (`[0, 1]` spans the texture).
    #[must_use]
    pub fn sample(&self, u: f64, v: f64) -> [f32; 3] {
        self.sample_taps(self.axis_taps(u, true), self.axis_taps(v, false))
    }

    /// The bilinear taps of normalised coordinate `u` along one axis (`along_x`: the
    /// width): both texel indices and the second one's weight, as [`Self::sample`] uses them.
    pub(crate) fn axis_taps(&self, u: f64, along_x: bool) -> (usize, usize, f32) {
        let n = if along_x { self.width } else { self.height };
        let x = u * n as f64 - 0.5;
        let x0 = x.floor();
        let f = (x - x0) as f32;
        let at = |i: f64| {
            let i = i as i64;
            let n = n as i64;
            (if self.wrap {
                i.rem_euclid(n)
            } else {
                i.clamp(0, n - 1)
            }) as usize
        };
        (at(x0), at(x0 + 1.0), f)
    }

    /// The bilinear sample at precomputed taps ([`Self::axis_taps`]): what [`Self::sample`]
    /// returns at the coordinates they came from.
    pub(crate) fn sample_taps(
        &self,
        (x0, x1, fx): (usize, usize, f32),
        (y0, y1, fy): (usize, usize, f32),
    ) -> [f32; 3] {
        let (r0, r1) = (y0 * self.width, y1 * self.width);
        let (t00, t10, t01, t11) = (
            self.texels[r0 + x0],
            self.texels[r0 + x1],
            self.texels[r1 + x0],
            self.texels[r1 + x1],
        );
        let mut out = [0.0f32; 3];
        for c in 0..3 {
            let top = f32::from(t00[c]) + fx * (f32::from(t10[c]) - f32::from(t00[c]));
            let bot = f32::from(t01[c]) + fx * (f32::from(t11[c]) - f32::from(t01[c]));
            out[c] = (top + fy * (bot - top)) * (1.0 / 255.0);
        }
        out
    }

    /// Size in texels.
    #[must_use]
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Generates a texture of `kind`, `width × height` texels.
    #[must_use]
    pub fn generate(
        kind: TextureKind,
        width: usize,
        height: usize,
        wrap: bool,
        rng: &mut ChaCha8Rng,
    ) -> Self {
        let (w, h) = (width.max(4), height.max(4));
        let mut img = vec![[0.0f32; 3]; w * h];
        match kind {
            TextureKind::Fractal => fractal(&mut img, w, h, rng),
            TextureKind::DeadLeaves => dead_leaves(&mut img, w, h, rng),
            TextureKind::Stripes => stripes(&mut img, w, h, rng),
            TextureKind::Checker => checker(&mut img, w, h, rng),
            TextureKind::Flat => {
                let c = random_colour(rng);
                img.fill(c);
            }
        }
        let texels = img
            .iter()
            .map(|p| p.map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8))
            .collect();
        Self {
            width: w,
            height: h,
            texels,
            kind,
            wrap,
        }
    }

    /// Paints a constant-colour rectangle (a textureless patch), in normalised coordinates.
    pub fn paint_flat_patch(&mut self, rect: [f64; 4], colour: [f32; 3]) {
        let x0 = (rect[0] * self.width as f64) as usize;
        let y0 = (rect[1] * self.height as f64) as usize;
        let x1 = ((rect[2] * self.width as f64) as usize).min(self.width);
        let y1 = ((rect[3] * self.height as f64) as usize).min(self.height);
        let c = colour.map(|v| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8);
        for y in y0..y1 {
            for x in x0..x1 {
                self.texels[y * self.width + x] = c;
            }
        }
    }
}

/// A random colour of moderate saturation with reflectance in about 0.1–0.85.
pub(crate) fn random_colour(rng: &mut ChaCha8Rng) -> [f32; 3] {
    let grey: f32 = rng.gen_range(0.12..0.8);
    let mut c = [0.0f32; 3];
    for v in &mut c {
        *v = (grey * rng.gen_range(0.75..1.25f32)).clamp(0.05, 0.9);
    }
    c
}

/// A colour clearly lighter or darker than `a` (a factor of 2–5 in reflectance).
fn contrasting(a: [f32; 3], rng: &mut ChaCha8Rng) -> [f32; 3] {
    let mean = (a[0] + a[1] + a[2]) / 3.0;
    let f: f32 = if mean > 0.35 {
        rng.gen_range(0.2..0.5)
    } else {
        rng.gen_range(2.0..3.5)
    };
    a.map(|v| (v * f).clamp(0.03, 0.95))
}

/// Value noise on a lattice of `cell` texels, smoothly interpolated, values in `[-1, 1]`.
fn value_noise_octave(w: usize, h: usize, cell: f64, wrap: bool, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let gw = (w as f64 / cell).ceil() as usize + 2;
    let gh = (h as f64 / cell).ceil() as usize + 2;
    let grid: Vec<f32> = (0..gw * gh).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let (pw, ph) = (
        ((w as f64 / cell).round() as usize).max(1),
        ((h as f64 / cell).round() as usize).max(1),
    );
    let at = |gx: usize, gy: usize| {
        let (gx, gy) = if wrap { (gx % pw, gy % ph) } else { (gx, gy) };
        grid[gy.min(gh - 1) * gw + gx.min(gw - 1)]
    };
    let smooth = |t: f32| t * t * (3.0 - 2.0 * t);
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        let gyf = y as f64 / cell;
        let gy = gyf.floor() as usize;
        let ty = smooth((gyf - gyf.floor()) as f32);
        for x in 0..w {
            let gxf = x as f64 / cell;
            let gx = gxf.floor() as usize;
            let tx = smooth((gxf - gxf.floor()) as f32);
            let top = at(gx, gy) + tx * (at(gx + 1, gy) - at(gx, gy));
            let bot = at(gx, gy + 1) + tx * (at(gx + 1, gy + 1) - at(gx, gy + 1));
            out[y * w + x] = top + ty * (bot - top);
        }
    }
    out
}

/// 1/f noise: octaves from a quarter of the texture down to 1 texel, all of one amplitude.
///
/// A 2-D amplitude spectrum ∝ 1/f is a power density ∝ 1/f², whose integral over an octave
/// (`∫ 2πf df / f²` from f to 2f) is the same for every octave: equal variance per octave.
/// (Weighting octaves by their wavelength instead gives a 1/f² amplitude spectrum: a surface far
/// smoother than natural ones, with almost no contrast at the pixel scale.)
fn pink_noise(w: usize, h: usize, rng: &mut ChaCha8Rng) -> Vec<f32> {
    let mut acc = vec![0.0f32; w * h];
    let mut cell = (w.max(h) as f64 / 4.0).max(2.0);
    while cell >= 1.0 {
        let oct = value_noise_octave(w, h, cell, true, rng);
        for (a, o) in acc.iter_mut().zip(oct) {
            *a += o;
        }
        cell /= 2.0;
    }
    let (lo, hi) = acc
        .iter()
        .fold((f32::MAX, f32::MIN), |(lo, hi), &v| (lo.min(v), hi.max(v)));
    let span = (hi - lo).max(1e-6);
    for a in &mut acc {
        *a = (*a - lo) / span;
    }
    acc
}

fn fractal(img: &mut [[f32; 3]], w: usize, h: usize, rng: &mut ChaCha8Rng) {
    let lum = pink_noise(w, h, rng);
    let chroma = pink_noise(w, h, rng);
    let a = random_colour(rng);
    let b = random_colour(rng);
    let contrast: f32 = rng.gen_range(0.6..1.0);
    for ((p, &l), &c) in img.iter_mut().zip(&lum).zip(&chroma) {
        let l = 0.5 + contrast * (l - 0.5);
        for k in 0..3 {
            let base = a[k] + c * (b[k] - a[k]);
            p[k] = (base * (0.25 + 1.5 * l)).clamp(0.02, 0.95);
        }
    }
}

fn dead_leaves(img: &mut [[f32; 3]], w: usize, h: usize, rng: &mut ChaCha8Rng) {
    img.fill(random_colour(rng));
    let (r_min, r_max) = (1.5f64, w.max(h) as f64 / 5.0);
    let n = (w * h) / 60 + 50;
    for _ in 0..n {
        // Inverse CDF of p(r) ∝ r^-3 on [r_min, r_max].
        let u: f64 = rng.gen();
        let r = (r_min.powi(-2) - u * (r_min.powi(-2) - r_max.powi(-2))).powf(-0.5);
        let cx = rng.gen_range(0.0..w as f64);
        let cy = rng.gen_range(0.0..h as f64);
        let colour = random_colour(rng);
        let rect = rng.gen_bool(0.4);
        let aspect: f64 = rng.gen_range(0.4..2.5);
        let (rx, ry) = if rect {
            (r * aspect.sqrt(), r / aspect.sqrt())
        } else {
            (r, r)
        };
        let x0 = (cx - rx).floor().max(0.0) as usize;
        let x1 = ((cx + rx).ceil() as usize).min(w);
        let y0 = (cy - ry).floor().max(0.0) as usize;
        let y1 = ((cy + ry).ceil() as usize).min(h);
        for y in y0..y1 {
            for x in x0..x1 {
                let dx = x as f64 + 0.5 - cx;
                let dy = y as f64 + 0.5 - cy;
                if rect || dx * dx + dy * dy <= r * r {
                    img[y * w + x] = colour;
                }
            }
        }
    }
}

fn stripes(img: &mut [[f32; 3]], w: usize, h: usize, rng: &mut ChaCha8Rng) {
    let period: f64 = rng.gen_range(3.0..30.0);
    let theta: f64 = rng.gen_range(0.0..std::f64::consts::PI);
    let (s, c) = theta.sin_cos();
    let a = random_colour(rng);
    let b = contrasting(a, rng);
    let noise = pink_noise(w, h, rng);
    for y in 0..h {
        for x in 0..w {
            let t = (x as f64 * c + y as f64 * s) / period;
            let on = t.rem_euclid(1.0) < 0.5;
            let base = if on { a } else { b };
            let n = 0.85 + 0.3 * noise[y * w + x];
            img[y * w + x] = base.map(|v| (v * n).clamp(0.02, 0.95));
        }
    }
}

fn checker(img: &mut [[f32; 3]], w: usize, h: usize, rng: &mut ChaCha8Rng) {
    let cell = rng.gen_range(6..40usize);
    let a = random_colour(rng);
    let b = contrasting(a, rng);
    for y in 0..h {
        for x in 0..w {
            img[y * w + x] = if (x / cell + y / cell) % 2 == 0 { a } else { b };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Mean squared horizontal gradient at lag `lag` (a band-pass energy measure).
    fn lag_energy(t: &Texture, lag: usize) -> f64 {
        let (w, h) = t.size();
        let mut e = 0.0;
        for y in 0..h {
            for x in 0..w - lag {
                let a = f64::from(t.texels[y * w + x][1]);
                let b = f64::from(t.texels[y * w + x + lag][1]);
                e += (a - b).powi(2);
            }
        }
        e / (h * (w - lag)) as f64
    }

    #[test]
    fn pink_noise_has_structure_at_all_scales() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let t = Texture::generate(TextureKind::Fractal, 256, 256, true, &mut rng);
        // With equal variance per octave (a 1/f amplitude spectrum) the structure function
        // grows by about the same step for every doubling of the lag (logarithmically): not
        // flat as for white noise, and far slower than for a 1/f² spectrum, where it grows
        // about in proportion to the lag (×4 per two doublings), or smooth noise (∝ lag²).
        let e1 = lag_energy(&t, 1);
        let e4 = lag_energy(&t, 4);
        let e16 = lag_energy(&t, 16);
        assert!(e1 > 20.0, "fine detail present: {e1}");
        assert!(e4 > 1.3 * e1 && e16 > 1.3 * e4, "{e1} {e4} {e16}");
        assert!(
            e4 < 3.0 * e1 && e16 < 3.0 * e4,
            "scale invariant: {e1} {e4} {e16}"
        );
    }

    #[test]
    fn flat_texture_is_constant_and_textures_are_deterministic() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let t = Texture::generate(TextureKind::Flat, 32, 32, false, &mut rng);
        assert!(t.texels.iter().all(|&p| p == t.texels[0]));
        for kind in [
            TextureKind::DeadLeaves,
            TextureKind::Stripes,
            TextureKind::Checker,
        ] {
            let a = Texture::generate(kind, 64, 64, false, &mut ChaCha8Rng::seed_from_u64(9));
            let b = Texture::generate(kind, 64, 64, false, &mut ChaCha8Rng::seed_from_u64(9));
            assert_eq!(a.texels, b.texels);
            assert!(lag_energy(&a, 1) > 1.0, "{kind:?} has edges");
        }
    }
}
