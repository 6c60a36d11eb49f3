//! Sensor noise: photon shot noise plus read noise, then 8-bit quantisation, cheap enough
//! to apply afresh to every 640×480 frame (a few ms on one core).
//!
//! Noise-free renderings are kept as `u16` in units of 1/256 DN. A frame draws one standard
//! normal variate per sample from a 4096-entry table of normal quantiles (12 bits of a
//! `ChaCha8` stream each) and scales it by `σ(mean) = sqrt(read² + mean / gain)` looked up
//! per 1/16 DN of the mean.

use rand::RngCore;
use rand_chacha::ChaCha8Rng;

/// Entries of the normal-quantile table (a power of two; 12 random bits index it).
const GAUSS_BITS: u32 = 12;
const GAUSS_LEN: usize = 1 << GAUSS_BITS;

/// Standard-normal quantiles at `(i + 0.5) / n`, from a numerically integrated CDF: `n`
/// equally likely standard normal variates (a table to index with random bits).
#[must_use]
pub fn normal_quantiles(n: usize) -> Vec<f32> {
    // Cumulative trapezoid of the pdf on [-8, 8]; then invert by linear interpolation.
    let steps = 64_000usize;
    let lo = -8.0f64;
    let dx = 16.0 / steps as f64;
    let pdf = |x: f64| (-0.5 * x * x).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let mut cdf = Vec::with_capacity(steps + 1);
    let mut acc = 0.0;
    cdf.push(0.0);
    for i in 0..steps {
        let x0 = lo + i as f64 * dx;
        acc += 0.5 * (pdf(x0) + pdf(x0 + dx)) * dx;
        cdf.push(acc);
    }
    let total = acc;
    let mut out = Vec::with_capacity(n);
    let mut j = 0usize;
    for i in 0..n {
        let p = (i as f64 + 0.5) / n as f64 * total;
        while j + 1 < cdf.len() && cdf[j + 1] < p {
            j += 1;
        }
        let (c0, c1) = (cdf[j], cdf[(j + 1).min(steps)]);
        let t = if c1 > c0 { (p - c0) / (c1 - c0) } else { 0.0 };
        out.push((lo + (j as f64 + t) * dx) as f32);
    }
    out
}

/// Shot + read noise and quantisation for one sensor.
#[derive(Debug, Clone)]
pub(crate) struct SensorNoise {
    gauss: Vec<f32>,
    /// σ in DN for a mean of `(i << 4) / 256` DN.
    sigma_lut: Vec<f32>,
    enabled: bool,
}

impl SensorNoise {
    pub(crate) fn new(read_noise_dn: f64, shot_noise: bool, electrons_per_dn: f64) -> Self {
        let sigma_lut = (0..4096u32)
            .map(|i| {
                let mean_dn = f64::from(i * 16 + 8) / 256.0;
                let shot = if shot_noise {
                    mean_dn / electrons_per_dn
                } else {
                    0.0
                };
                (read_noise_dn * read_noise_dn + shot).sqrt() as f32
            })
            .collect();
        Self {
            gauss: normal_quantiles(GAUSS_LEN),
            sigma_lut,
            enabled: read_noise_dn > 0.0 || shot_noise,
        }
    }

    /// One exposure of the noise-free `mean` (1/256 DN units) into 8-bit `out`.
    pub(crate) fn expose(&self, mean: &[u16], out: &mut [u8], rng: &mut ChaCha8Rng) {
        debug_assert_eq!(mean.len(), out.len());
        if !self.enabled {
            for (o, &m) in out.iter_mut().zip(mean) {
                *o = ((u32::from(m) + 128) >> 8).min(255) as u8;
            }
            return;
        }
        let mut bits = 0u64;
        let mut left = 0u32;
        for (o, &m) in out.iter_mut().zip(mean) {
            if left == 0 {
                bits = rng.next_u64();
                left = 5;
            }
            let z = self.gauss[(bits as usize) & (GAUSS_LEN - 1)];
            bits >>= GAUSS_BITS;
            left -= 1;
            let v = f32::from(m) * (1.0 / 256.0) + self.sigma_lut[usize::from(m >> 4)] * z;
            *o = (v + 0.5).clamp(0.0, 255.0) as u8;
        }
    }

    /// One exposure of the blend `(1 - w) · a + w · b` (an unsettled lens).
    pub(crate) fn expose_blend(
        &self,
        a: &[u16],
        b: &[u16],
        w: f32,
        out: &mut [u8],
        rng: &mut ChaCha8Rng,
        scratch: &mut Vec<u16>,
    ) {
        blend_into(a, b, w, scratch);
        self.expose(scratch, out, rng);
    }
}

/// `out = (1 - w) · a + w · b`, rounded: the noise-free frame of an unsettled lens.
pub(crate) fn blend_into(a: &[u16], b: &[u16], w: f32, out: &mut Vec<u16>) {
    out.clear();
    out.extend(a.iter().zip(b).map(|(&x, &y)| {
        let v = f32::from(x) + w * (f32::from(y) - f32::from(x));
        (v + 0.5) as u16
    }));
}

/// Converts a linear image in `[0, 1]` (1 = 255 DN) to the 1/256-DN `u16` cache format.
pub(crate) fn to_mean_u16(rgb: &[[f32; 3]]) -> Vec<u16> {
    rgb.iter()
        .flat_map(|p| {
            p.iter()
                .map(|&v| (v * 255.0 * 256.0 + 0.5).clamp(0.0, 65535.0) as u16)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn quantile_table_is_standard_normal() {
        let q = normal_quantiles(GAUSS_LEN);
        let n = q.len() as f64;
        let mean = q.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = q.iter().map(|&v| f64::from(v).powi(2)).sum::<f64>() / n;
        assert!(mean.abs() < 1e-4, "{mean}");
        assert!((var - 1.0).abs() < 0.01, "{var}");
        // The median region: quantile at 0.8413 is about +1.
        let i = (0.8413 * n) as usize;
        assert!((q[i] - 1.0).abs() < 0.01, "{}", q[i]);
    }

    #[test]
    fn noise_has_the_modelled_variance() {
        let s = SensorNoise::new(2.0, true, 4.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mean_dn = 100.0;
        let m = vec![(mean_dn * 256.0) as u16; 200_000];
        let mut out = vec![0u8; m.len()];
        s.expose(&m, &mut out, &mut rng);
        let n = out.len() as f64;
        let mu = out.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let var = out
            .iter()
            .map(|&v| (f64::from(v) - mu).powi(2))
            .sum::<f64>()
            / n;
        // read² + mean/gain + quantisation 1/12.
        let expect = 4.0 + mean_dn / 4.0 + 1.0 / 12.0;
        assert!((mu - mean_dn).abs() < 0.05, "{mu}");
        assert!((var - expect).abs() / expect < 0.03, "{var} vs {expect}");
    }

    #[test]
    fn noiseless_exposure_rounds() {
        let s = SensorNoise::new(0.0, false, 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let m = [0u16, 127, 128, 256 * 10 + 200, 65535];
        let mut out = [0u8; 5];
        s.expose(&m, &mut out, &mut rng);
        assert_eq!(out, [0, 0, 1, 11, 255]);
    }
}
