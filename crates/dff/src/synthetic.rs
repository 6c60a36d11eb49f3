//! Small synthetic focal stacks with exact ground truth, for tests and benchmarks: a random
//! texture blurred per slice by a Gaussian whose width follows the thin-lens blur circle of each
//! pixel's depth at that slice's focus.
//!
//! Depth maps here are piecewise constant (a few planes); each distinct depth is rendered with
//! a space-invariant blur and composited by mask, which is exact inside each region and only
//! approximate within a blur radius of a boundary.

use focusd_core::optics::{FocusModel, LensModel, ThinLens};

use crate::measure::gaussian_blur;

/// The lens the synthetic stacks of the tests, benchmarks and examples are rendered with: 16 mm
/// f/2.8, 10 µm pixels, focus control `0..=control_max` from ≈ 3 m down to ≈ 0.3 m.
#[must_use]
pub fn lens(control_max: i32) -> LensModel {
    LensModel {
        lens: ThinLens {
            focal_length_mm: 16.0,
            f_number: 2.8,
            pixel_pitch_um: 10.0,
        },
        focus: FocusModel {
            control_min: 0,
            control_max,
            sensor_distance_at_min_mm: 16.0858,
            sensor_distance_at_max_mm: 16.901,
        },
    }
}

/// Deterministic `SplitMix64` noise source.
#[derive(Debug, Clone)]
pub struct Noise(u64);

impl Noise {
    /// A generator for `seed`.
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    #[expect(
        clippy::cast_precision_loss,
        reason = "53 random bits into an f64 mantissa"
    )]
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1_u64 << 53) as f64
    }

    /// Standard normal (Box–Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = self.uniform().max(1e-300);
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// A random texture in grey levels (mean 128, roughly ±60): white noise lightly smoothed so it
/// is not pure Nyquist energy.
#[must_use]
pub fn texture(width: usize, height: usize, seed: u64) -> Vec<f32> {
    let mut noise = Noise::new(seed);
    #[expect(clippy::cast_possible_truncation, reason = "grey levels")]
    let raw: Vec<f32> = (0..width * height)
        .map(|_| (noise.uniform() * 255.0) as f32)
        .collect();
    let mut out = vec![0.0; width * height];
    gaussian_blur(&raw, width, height, 0.8, &mut out);
    // Stretch back to a useful contrast.
    for v in &mut out {
        *v = (128.0 + 2.2 * (*v - 128.0)).clamp(0.0, 255.0);
    }
    out
}

/// Gaussian σ in pixels for a blur circle of `diameter_px`: a uniform disc of radius `R` has a
/// per-axis standard deviation of `R/2`.
#[must_use]
pub fn sigma_for_blur_diameter(diameter_px: f64) -> f32 {
    #[expect(clippy::cast_possible_truncation, reason = "pixel blur widths")]
    let s = (diameter_px / 4.0) as f32;
    s
}

/// Renders a grey focal stack (packed RGB24, `[N][H][W][3]`) of `texture` at per-pixel
/// `depth_m` (piecewise constant: at most 16 distinct values) for each control in `controls`,
/// with additive Gaussian noise of `noise_sigma` grey levels.
///
/// # Panics
/// When the depth map has more than 16 distinct values or the sizes disagree.
#[must_use]
#[expect(
    clippy::too_many_arguments,
    reason = "a test helper; each argument is one property of the scene"
)]
pub fn render_stack(
    texture: &[f32],
    width: usize,
    height: usize,
    depth_m: &[f32],
    lens: &LensModel,
    controls: &[i32],
    noise_sigma: f32,
    seed: u64,
) -> Vec<u8> {
    let n = width * height;
    assert_eq!(texture.len(), n);
    assert_eq!(depth_m.len(), n);
    let mut depths: Vec<f32> = Vec::new();
    for &d in depth_m {
        if !depths.contains(&d) {
            depths.push(d);
        }
    }
    assert!(depths.len() <= 16, "render_stack takes at most 16 depths");
    let mut noise = Noise::new(seed);
    let mut blurred = vec![0.0; n];
    let mut slice = vec![0.0_f32; n];
    let mut out = Vec::with_capacity(controls.len() * n * 3);
    for &c in controls {
        for &d in &depths {
            let sigma = sigma_for_blur_diameter(lens.blur_diameter_px(f64::from(d), f64::from(c)));
            gaussian_blur(texture, width, height, sigma, &mut blurred);
            for ((s, &b), &dd) in slice.iter_mut().zip(&blurred).zip(depth_m) {
                if dd.to_bits() == d.to_bits() {
                    *s = b;
                }
            }
        }
        for &v in &slice {
            #[expect(
                clippy::cast_possible_truncation,
                clippy::cast_sign_loss,
                reason = "clamped to 0..=255"
            )]
            let b = (f64::from(v) + f64::from(noise_sigma) * noise.normal())
                .round()
                .clamp(0.0, 255.0) as u8;
            out.extend_from_slice(&[b, b, b]);
        }
    }
    out
}
