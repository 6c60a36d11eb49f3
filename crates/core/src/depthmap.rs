//! What every depth producer derives from a depth map, written once: the invalid value, the
//! obstacle bands the robot's avoidance loop reads (nearest confident depth, coverage and
//! angles per vertical band, like a laser scan), and the score against ground truth.
//!
//! "Nearest" is a low percentile of the valid depths in a band rather than the minimum, so a
//! handful of wrong pixels (a mis-focused edge, a reflection) cannot stop the robot.

use crate::geometry::Intrinsics;

/// The one invalid depth value, in every message and file (metres).
pub const INVALID_DEPTH_M: f32 = 0.0;

/// The confidence of a pixel with no depth ([`INVALID_DEPTH_M`]) that is known to lie at least
/// a stated bound away: its focus is beyond the sweep's farthest finite slice. The bound
/// travels with the map (`DepthHeader::far_bound_m`).
pub const FARTHER_THAN_BOUND: f32 = -1.0;

/// Whether `d` is a usable depth: finite and above [`INVALID_DEPTH_M`].
#[inline]
#[must_use]
pub fn is_valid(d: f32) -> bool {
    d.is_finite() && d > INVALID_DEPTH_M
}

/// Most bands an obstacle scan carries.
pub const MAX_BANDS: usize = 32;

/// Obstacle band settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BandConfig {
    /// Number of vertical bands across the image (0 turns the summary off; at most
    /// [`MAX_BANDS`], and never more than the image has columns).
    pub count: u32,
    /// Which quantile of a band's valid depths is reported, in `[0, 1]` (0 is the minimum).
    pub quantile: f32,
    /// A band reports a depth only when at least this fraction of its pixels (in `rows`) is
    /// valid, and at least one is; else [`INVALID_DEPTH_M`]. A fraction, so maps of any size
    /// mean the same by it.
    pub min_valid_fraction: f32,
    /// Rows `[first, last)` to look at (e.g. leave out the floor); `None` is every row.
    pub rows: Option<(u32, u32)>,
    /// A band reporting a depth of at most this many metres is flagged in
    /// [`ObstacleBands::closer_mask`] (the simplest avoidance loop's test); 0 turns it off.
    pub closer_than_m: f32,
}

impl Default for BandConfig {
    fn default() -> Self {
        Self {
            count: 16,
            quantile: 0.05,
            min_valid_fraction: 0.0025,
            rows: None,
            closer_than_m: 0.0,
        }
    }
}

/// The obstacle summary of one depth map.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ObstacleBands {
    /// Per band, left to right: the configured low quantile of its valid depths (metres), or
    /// [`INVALID_DEPTH_M`] where too few pixels are valid.
    pub nearest_m: Vec<f32>,
    /// Per band: the fraction of its pixels (all rows) with a valid depth.
    pub coverage: Vec<f32>,
    /// Horizontal angle of the left image edge, radians (0 when the intrinsics are unknown).
    pub angle_min_rad: f32,
    /// Horizontal angle of the right image edge, radians (0 when the intrinsics are unknown).
    pub angle_max_rad: f32,
    /// The configured band count was larger than the image is wide (or than [`MAX_BANDS`])
    /// and was lowered to fit.
    pub clamped: bool,
    /// Per band: the pixel (row-major index into the depth map) whose depth the band reports,
    /// for its producer to say how old that depth's evidence is; `None` without a depth.
    pub nearest_pixel: Vec<Option<u32>>,
    /// Per band: `CLOCK_MONOTONIC` ns of the oldest frame the reported depth rests on, filled
    /// in by the producer (0: unknown, or no depth).
    pub evidence_nanos: Vec<u64>,
    /// Bit `b` set: band `b` reports a depth of at most [`BandConfig::closer_than_m`].
    pub closer_mask: u32,
    /// The threshold of `closer_mask`, metres (0: off).
    pub closer_than_m: f32,
}

/// Computes [`ObstacleBands`] from depth maps; keeps its scratch between calls so the steady
/// state does not allocate.
#[derive(Debug, Clone, Default)]
pub struct ObstacleScanner {
    cfg: BandConfig,
    /// A band's valid depths and their pixels.
    scratch: Vec<(f32, u32)>,
}

impl ObstacleScanner {
    /// A scanner with these settings.
    #[must_use]
    pub fn new(cfg: BandConfig) -> Self {
        Self {
            cfg,
            scratch: Vec::new(),
        }
    }

    /// The settings.
    #[must_use]
    pub fn config(&self) -> &BandConfig {
        &self.cfg
    }

    /// The bands of a `width × height` depth map (row-major, metres). Band `k` of `K` covers
    /// columns `[k·W/K, (k+1)·W/K)`; `K` is the configured count, lowered to the width and to
    /// [`MAX_BANDS`] when larger (reported in [`ObstacleBands::clamped`]).
    ///
    /// # Panics
    /// When `depth_m` is shorter than `width · height`.
    #[must_use]
    pub fn scan(
        &mut self,
        depth_m: &[f32],
        width: u32,
        height: u32,
        intrinsics: Option<&Intrinsics>,
    ) -> ObstacleBands {
        let wanted = self
            .cfg
            .count
            .min(u32::try_from(MAX_BANDS).unwrap_or(u32::MAX));
        let bands = wanted.min(width) as usize;
        let (cols, rows) = (width as usize, height as usize);
        let (first_row, end_row) = self.cfg.rows.map_or((0, rows), |(a, b)| {
            ((a as usize).min(rows), (b as usize).min(rows))
        });
        let mut out = ObstacleBands {
            nearest_m: vec![INVALID_DEPTH_M; bands],
            coverage: vec![0.0; bands],
            clamped: bands != self.cfg.count as usize,
            nearest_pixel: vec![None; bands],
            evidence_nanos: vec![0; bands],
            closer_than_m: self.cfg.closer_than_m,
            ..ObstacleBands::default()
        };
        for band in 0..bands {
            let (x0, x1) = (band * cols / bands, (band + 1) * cols / bands);
            let valid = &mut self.scratch;
            valid.clear();
            let mut valid_all_rows = 0usize;
            for y in 0..rows {
                let row = &depth_m[y * cols + x0..y * cols + x1];
                if (first_row..end_row).contains(&y) {
                    let at = y * cols + x0;
                    valid.extend(
                        row.iter()
                            .zip(at..)
                            .filter(|(d, _)| is_valid(**d))
                            .map(|(&d, p)| (d, u32::try_from(p).unwrap_or(u32::MAX))),
                    );
                }
                valid_all_rows += row.iter().filter(|&&d| is_valid(d)).count();
            }
            #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
            {
                out.coverage[band] = valid_all_rows as f32 / ((x1 - x0) * rows).max(1) as f32;
            }
            #[expect(
                clippy::cast_precision_loss,
                clippy::cast_possible_truncation,
                clippy::cast_sign_loss,
                reason = "pixel counts"
            )]
            let needed = ((x1 - x0) as f32
                * end_row.saturating_sub(first_row) as f32
                * self.cfg.min_valid_fraction.clamp(0.0, 1.0))
            .ceil() as usize;
            if valid.is_empty() || valid.len() < needed {
                continue;
            }
            #[expect(
                clippy::cast_precision_loss,
                clippy::cast_possible_truncation,
                clippy::cast_sign_loss,
                reason = "a rank inside the band's pixel count"
            )]
            let rank =
                ((valid.len() - 1) as f32 * self.cfg.quantile.clamp(0.0, 1.0)).round() as usize;
            let (_, &mut (v, pixel), _) =
                valid.select_nth_unstable_by(rank, |a, b| a.0.total_cmp(&b.0));
            out.nearest_m[band] = v;
            out.nearest_pixel[band] = Some(pixel);
            if self.cfg.closer_than_m > 0.0 && v <= self.cfg.closer_than_m {
                out.closer_mask |= 1 << band;
            }
        }
        if let Some(cam) = intrinsics.filter(|c| c.is_usable()) {
            let (lo, hi) = cam.scaled_to(width, height).horizontal_extent_rad();
            #[expect(clippy::cast_possible_truncation, reason = "angles in f32")]
            {
                out.angle_min_rad = lo as f32;
                out.angle_max_rad = hi as f32;
            }
        }
        out
    }
}

/// A depth map scored against ground truth.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Score {
    /// Mean of |d − t| / t over pixels with both a depth and a ground truth (NaN when none).
    pub abs_rel: f64,
    /// Pixels with a depth over all pixels.
    pub coverage: f64,
    /// Pixels scored (with both).
    pub scored: u64,
    /// Root mean squared error, metres.
    pub rmse_m: f64,
    /// Mean absolute error, metres.
    pub mae_m: f64,
    /// Mean squared error, square metres.
    pub mse_m2: f64,
    /// Fraction of scored pixels with `max(d/t, t/d) < 1.25`.
    pub delta_1_25: f64,
    /// Mean of (d − t) / t: negative when the depth reads too near.
    pub signed_rel: f64,
}

/// Scores `depth` against `truth` ([`INVALID_DEPTH_M`] or non-finite: invalid in both).
/// Pixels whose `confidence` (when given) is below `min_confidence` count as having no depth.
#[must_use]
pub fn score(
    depth: &[f32],
    confidence: Option<&[f32]>,
    min_confidence: f32,
    truth: &[f32],
) -> Score {
    score_where(depth, confidence, min_confidence, truth, |_| true)
}

/// [`score`] over the pixels whose true depth `keep` accepts (coverage over those pixels).
#[must_use]
pub fn score_where(
    depth: &[f32],
    confidence: Option<&[f32]>,
    min_confidence: f32,
    truth: &[f32],
    keep: impl Fn(f32) -> bool,
) -> Score {
    let (mut rel, mut signed, mut abs, mut sq, mut within) = (0.0_f64, 0.0, 0.0, 0.0, 0_u64);
    let (mut scored, mut covered, mut considered) = (0_u64, 0_u64, 0_u64);
    for (i, (&d, &t)) in depth.iter().zip(truth).enumerate() {
        if is_valid(t) && !keep(t) {
            continue;
        }
        considered += 1;
        let confident = confidence.is_none_or(|c| c.get(i).is_some_and(|&c| c >= min_confidence));
        if !is_valid(d) || !confident {
            continue;
        }
        covered += 1;
        if is_valid(t) {
            let (d, t) = (f64::from(d), f64::from(t));
            rel += (d - t).abs() / t;
            signed += (d - t) / t;
            abs += (d - t).abs();
            sq += (d - t) * (d - t);
            within += u64::from((d / t).max(t / d) < 1.25);
            scored += 1;
        }
    }
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let (n, all) = (scored as f64, considered.max(1) as f64);
    let mean = |v: f64| if scored == 0 { f64::NAN } else { v / n };
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    Score {
        abs_rel: mean(rel),
        coverage: covered as f64 / all,
        scored,
        rmse_m: mean(sq).sqrt(),
        mae_m: mean(abs),
        mse_m2: mean(sq),
        delta_1_25: mean(within as f64),
        signed_rel: mean(signed),
    }
}

/// [`score_where`] per true-depth bin `[edges[i], edges[i+1])`, metres: where a method reads
/// too near or too far (`signed_rel`) and how well it covers each range.
#[must_use]
pub fn score_by_depth(
    depth: &[f32],
    confidence: Option<&[f32]>,
    min_confidence: f32,
    truth: &[f32],
    edges_m: &[f32],
) -> Vec<(f32, f32, Score)> {
    edges_m
        .windows(2)
        .map(|e| {
            let (lo, hi) = (e[0], e[1]);
            let s = score_where(depth, confidence, min_confidence, truth, |t| {
                t >= lo && t < hi
            });
            (lo, hi, s)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_count_every_metric_and_split_by_true_depth() {
        // Truth 1 m and 2 m; depth reads 1.1 m (10 % far), 1.5 m (25 % near), none, 2 m.
        let truth = [1.0, 2.0, 2.0, 2.0];
        let depth = [1.1, 1.5, INVALID_DEPTH_M, 2.0];
        let s = score(&depth, None, 0.0, &truth);
        assert_eq!(s.scored, 3);
        assert!((s.coverage - 0.75).abs() < 1e-12);
        assert!((s.abs_rel - (0.1 + 0.25 + 0.0) / 3.0).abs() < 1e-6, "{s:?}");
        assert!((s.signed_rel - (0.1 - 0.25) / 3.0).abs() < 1e-6, "{s:?}");
        assert!((s.mae_m - 0.6 / 3.0).abs() < 1e-6, "{s:?}");
        assert!((s.mse_m2 - (0.01 + 0.25) / 3.0).abs() < 1e-6, "{s:?}");
        assert!((s.rmse_m - s.mse_m2.sqrt()).abs() < 1e-12);
        // 1.1/1 and 2/2 are within 1.25; 2/1.5 = 1.33 is not.
        assert!((s.delta_1_25 - 2.0 / 3.0).abs() < 1e-12);
        let bins = score_by_depth(&depth, None, 0.0, &truth, &[0.5, 1.5, 3.0]);
        assert_eq!(bins.len(), 2);
        assert_eq!(bins[0].2.scored, 1);
        assert!((bins[0].2.signed_rel - 0.1).abs() < 1e-6);
        // The 2 m bin: three pixels, two with a depth.
        assert!((bins[1].2.coverage - 2.0 / 3.0).abs() < 1e-12);
        assert!((bins[1].2.signed_rel + 0.125).abs() < 1e-6, "{:?}", bins[1]);
        assert!(score(&[INVALID_DEPTH_M], None, 0.0, &[1.0])
            .abs_rel
            .is_nan());
    }

    fn scanner(
        count: u32,
        quantile: f32,
        min_valid_fraction: f32,
        rows: Option<(u32, u32)>,
    ) -> ObstacleScanner {
        ObstacleScanner::new(BandConfig {
            count,
            quantile,
            min_valid_fraction,
            rows,
            closer_than_m: 0.0,
        })
    }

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
        let bands = scanner(4, 0.05, 0.1, None).scan(&depth, 40, 10, None);
        assert_eq!(bands.nearest_m, vec![3.0, 1.0, 3.0, INVALID_DEPTH_M]);
        assert_eq!(bands.coverage, vec![1.0, 1.0, 1.0, 0.0]);
        assert!(!bands.clamped);
        let min = scanner(4, 0.0, 0.1, None).scan(&depth, 40, 10, None);
        assert!((min.nearest_m[1] - 0.1).abs() < 1e-6);
        // Each band names the pixel it reports (for its evidence's age), and none without
        // a depth; the evidence itself is the producer's to fill in.
        for (b, p) in bands.nearest_pixel.iter().enumerate() {
            match p {
                Some(p) => assert_eq!(
                    depth[*p as usize].to_bits(),
                    bands.nearest_m[b].to_bits(),
                    "band {b}"
                ),
                None => assert_eq!(b, 3),
            }
        }
        assert!([12, w + 13].contains(&(min.nearest_pixel[1].unwrap() as usize)));
        assert_eq!(bands.evidence_nanos, vec![0; 4]);
        assert_eq!(bands.closer_mask, 0, "off by default");
        let mut cfg = *scanner(4, 0.05, 0.1, None).config();
        cfg.closer_than_m = 1.2;
        let flagged = ObstacleScanner::new(cfg).scan(&depth, 40, 10, None);
        assert_eq!(flagged.closer_mask, 0b0010, "only band 1 is within 1.2 m");
        assert!((flagged.closer_than_m - 1.2).abs() < f32::EPSILON);
    }

    #[test]
    fn the_valid_fraction_means_the_same_at_any_size() {
        // Half of the left band valid, none of the right: a 0.4 fraction keeps the left
        // band's depth at 8×8 and at 64×64 alike, and 0.6 drops it at both.
        for side in [8usize, 64] {
            let mut depth = vec![INVALID_DEPTH_M; side * side];
            for y in 0..side / 2 {
                depth[y * side..y * side + side / 2].fill(1.5);
            }
            #[expect(clippy::cast_possible_truncation, reason = "small sides")]
            let s = side as u32;
            let kept = scanner(2, 0.0, 0.4, None).scan(&depth, s, s, None);
            assert_eq!(kept.nearest_m, vec![1.5, INVALID_DEPTH_M], "{side}");
            let dropped = scanner(2, 0.0, 0.6, None).scan(&depth, s, s, None);
            assert_eq!(dropped.nearest_m, vec![INVALID_DEPTH_M; 2], "{side}");
        }
    }

    #[test]
    fn row_range_limits_the_depths_but_not_the_coverage() {
        let (w, h) = (8, 10);
        let mut depth = vec![2.0_f32; w * h];
        depth[9 * w..].fill(0.5); // the floor row
        depth[..4].fill(INVALID_DEPTH_M);
        let bands = scanner(2, 0.0, 0.0, Some((0, 9))).scan(&depth, 8, 10, None);
        assert_eq!(bands.nearest_m, vec![2.0, 2.0]);
        assert!(
            (bands.coverage[0] - 0.9).abs() < 1e-6,
            "{:?}",
            bands.coverage
        );
    }

    #[test]
    fn more_bands_than_columns_are_clamped_not_refused() {
        let bands = scanner(32, 0.05, 0.0, None).scan(&[1.5], 1, 1, None);
        assert_eq!(bands.nearest_m, vec![1.5]);
        assert!(bands.clamped);
    }

    #[test]
    fn angles_come_from_the_intrinsics_at_the_map_size() {
        let k = Intrinsics::pinhole(640, 480, 320.0);
        let bands = scanner(4, 0.0, 0.0, None).scan(&[1.0; 32 * 24], 32, 24, Some(&k));
        let quarter = std::f32::consts::FRAC_PI_4;
        assert!((bands.angle_min_rad + quarter).abs() < 1e-6);
        assert!((bands.angle_max_rad - quarter).abs() < 1e-6);
    }

    #[test]
    fn score_counts_invalid_and_unconfident_as_uncovered() {
        let s = score(&[1.0, 0.0, 2.2, 0.0], None, 0.0, &[1.0, 1.0, 2.0, 0.0]);
        assert!((s.abs_rel - 0.05).abs() < 1e-6, "{s:?}");
        assert!((s.coverage - 0.5).abs() < 1e-9);
        let s = score(&[1.0, 3.0], Some(&[0.9, 0.1]), 0.5, &[1.0, 1.0]);
        assert!(s.abs_rel.abs() < 1e-9 && (s.coverage - 0.5).abs() < 1e-9 && s.scored == 1);
    }
}
