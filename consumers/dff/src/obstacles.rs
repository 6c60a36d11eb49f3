//! Obstacle summary: the nearest confident depth in each of K vertical bands of the image, like
//! a laser scan for the robot's avoidance loop.
//!
//! "Nearest" is a low percentile of the valid depths in the band rather than the minimum, so a
//! handful of wrong pixels (a mis-focused edge, a reflection) cannot stop the robot.

use crate::dff::INVALID_DEPTH_M;

/// Obstacle band settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BandConfig {
    /// Number of vertical bands across the image (0 turns the summary off).
    pub count: u32,
    /// Which quantile of a band's valid depths is reported, in `[0, 1]` (0 is the minimum).
    pub quantile: f32,
    /// A band needs at least this many valid pixels, else it reports [`INVALID_DEPTH_M`].
    pub min_pixels: u32,
    /// Rows `[first, last)` to look at (e.g. leave out the floor); `None` is every row.
    pub rows: Option<(u32, u32)>,
}

impl Default for BandConfig {
    fn default() -> Self {
        Self {
            count: 16,
            quantile: 0.05,
            min_pixels: 50,
            rows: None,
        }
    }
}

/// Why band settings are unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BandConfigError {
    /// More bands than columns.
    #[error(
        "{count} obstacle bands do not fit in an image {width} pixels wide; use at most {width}"
    )]
    TooManyBands {
        /// Bands asked for.
        count: u32,
        /// Image width.
        width: u32,
    },
    /// Quantile out of range.
    #[error("obstacle band quantile {0} is outside [0, 1]; 0.05 is a good start")]
    Quantile(f32),
    /// Empty row range.
    #[error("obstacle band rows [{0}, {1}) are empty; give first < last")]
    Rows(u32, u32),
}

impl BandConfig {
    /// Checks the settings against an image width.
    ///
    /// # Errors
    /// [`BandConfigError`] naming the bad setting.
    pub fn validate(&self, width: u32) -> Result<(), BandConfigError> {
        if self.count > width {
            return Err(BandConfigError::TooManyBands {
                count: self.count,
                width,
            });
        }
        if !(0.0..=1.0).contains(&self.quantile) {
            return Err(BandConfigError::Quantile(self.quantile));
        }
        if let Some((a, b)) = self.rows {
            if a >= b {
                return Err(BandConfigError::Rows(a, b));
            }
        }
        Ok(())
    }
}

/// Fills `out` (one value per band, left to right) with the configured low quantile of the
/// valid depths in each band. Band `k` covers columns `[k·W/K, (k+1)·W/K)`. `scratch` is reused
/// between calls so the steady state does not allocate.
///
/// # Panics
/// When `depth_m` is shorter than `width · height` or `out` is shorter than `cfg.count`.
pub fn nearest_per_band(
    depth_m: &[f32],
    width: usize,
    height: usize,
    cfg: &BandConfig,
    scratch: &mut Vec<f32>,
    out: &mut [f32],
) {
    let k = cfg.count as usize;
    let (y0, y1) = cfg.rows.map_or((0, height), |(a, b)| {
        ((a as usize).min(height), (b as usize).min(height))
    });
    for (band, o) in out[..k].iter_mut().enumerate() {
        let (x0, x1) = (band * width / k, (band + 1) * width / k);
        scratch.clear();
        for y in y0..y1 {
            scratch.extend(
                depth_m[y * width + x0..y * width + x1]
                    .iter()
                    .copied()
                    .filter(|&d| d > INVALID_DEPTH_M && d.is_finite()),
            );
        }
        if scratch.is_empty() || scratch.len() < cfg.min_pixels as usize {
            *o = INVALID_DEPTH_M;
            continue;
        }
        #[expect(
            clippy::cast_precision_loss,
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            reason = "a rank inside the band's pixel count"
        )]
        let rank = ((scratch.len() - 1) as f32 * cfg.quantile).round() as usize;
        let (_, v, _) = scratch.select_nth_unstable_by(rank, f32::total_cmp);
        *o = *v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_report_a_low_quantile_and_ignore_outliers() {
        let (w, h) = (40, 10);
        let mut depth = vec![3.0_f32; w * h];
        // Band 1 (x 10..20): an obstacle at 1.0 m over half of it, plus two bogus 0.1 m pixels.
        for y in 0..h {
            for x in 10..15 {
                depth[y * w + x] = 1.0;
            }
        }
        depth[12] = 0.1;
        depth[w + 13] = 0.1;
        // Band 3 (x 30..40): nothing valid.
        for y in 0..h {
            for x in 30..40 {
                depth[y * w + x] = INVALID_DEPTH_M;
            }
        }
        let cfg = BandConfig {
            count: 4,
            quantile: 0.05,
            min_pixels: 10,
            rows: None,
        };
        let mut out = vec![0.0; 4];
        nearest_per_band(&depth, w, h, &cfg, &mut Vec::new(), &mut out);
        assert_eq!(out, vec![3.0, 1.0, 3.0, INVALID_DEPTH_M]);
        let min_cfg = BandConfig {
            quantile: 0.0,
            ..cfg
        };
        nearest_per_band(&depth, w, h, &min_cfg, &mut Vec::new(), &mut out);
        assert!((out[1] - 0.1).abs() < 1e-6);
    }

    #[test]
    fn row_range_limits_the_bands() {
        let (w, h) = (8, 10);
        let mut depth = vec![2.0_f32; w * h];
        depth[9 * w..].fill(0.5); // the floor row
        let cfg = BandConfig {
            count: 2,
            quantile: 0.0,
            min_pixels: 1,
            rows: Some((0, 9)),
        };
        let mut out = vec![0.0; 2];
        nearest_per_band(&depth, w, h, &cfg, &mut Vec::new(), &mut out);
        assert_eq!(out, vec![2.0, 2.0]);
    }

    #[test]
    fn bad_settings_are_refused() {
        let c = BandConfig {
            count: 100,
            ..BandConfig::default()
        };
        assert!(c.validate(64).is_err());
        let c = BandConfig {
            quantile: 1.5,
            ..BandConfig::default()
        };
        assert!(c.validate(64).is_err());
        assert!(BandConfig::default().validate(64).is_ok());
    }
}
