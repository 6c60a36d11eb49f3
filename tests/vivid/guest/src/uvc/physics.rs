//! The simulator's own view of the scene the camera shows: its noise-free renderings at
//! each focus the checks sweep (a captured frame is the physics end to end — thin-lens
//! defocus through USB, `uvcvideo` and the backend's conversion — when its nearest rendering
//! is the one at the focus it was taken at), its exact depth, lens and intrinsics, the sweep
//! planned over the scene's depths, and the judgement of where each slice is sharpest.

use anyhow::Result;
use focusd_sim::{SimCamera, SimRig};

/// The emulated camera's rig: its frame rate, breathing, seed and lens (with the
/// simulator's default sensor noise; the camera adds its own read noise instead).
fn rig() -> SimRig {
    SimRig {
        fps: super::FPS,
        realtime: false,
        focus_breathing: super::FOCUS_BREATHING,
        ..SimRig::default()
    }
}

/// Renderings at each sweep focus, 8-bit RGB, and the scene's exact depth.
pub struct Reference {
    renders: Vec<(i32, Vec<u8>)>,
    /// The scene's exact depth per pixel, m.
    pub truth_m: Vec<f32>,
    /// The sweep planned by depth of field over the scene's own depths (see
    /// [`Reference::depth_sweep`]).
    pub depth_sweep: Vec<i32>,
    /// The lens's magnification change per focus control unit.
    pub breathing_per_control: f64,
    /// The lens (what `focus-dff calibrate` fits from depth-sensor stacks).
    pub lens: focusd_core::optics::LensModel,
    /// The webcam's intrinsics (what a checkerboard calibration finds).
    pub intrinsics: focusd_core::geometry::Intrinsics,
}

impl Reference {
    /// Renders `values` and the depth sweep with the camera's rig (same seed and lens),
    /// without noise.
    pub fn new(values: &[i32]) -> Result<Self> {
        let mut sim = SimCamera::new(&SimRig {
            read_noise: 0.0,
            shot_noise: false,
            ..rig()
        })?;
        let breathing_per_control = sim.breathing_per_control();
        let lens = sim.config().lens_model();
        let truth_m = sim.truth_depth_m().to_vec();
        let depth_sweep = depth_sweep(&truth_m, &lens, sim.config().sweep_control())?;
        let mut all: Vec<i32> = values.iter().chain(&depth_sweep).copied().collect();
        all.sort_unstable();
        all.dedup();
        let renders = all
            .iter()
            .map(|&v| {
                let mut out = vec![0u8; 640 * 480 * 3];
                sim.expose_at(v, &mut out);
                (v, out)
            })
            .collect();
        Ok(Self {
            renders,
            truth_m,
            depth_sweep,
            breathing_per_control,
            lens,
            intrinsics: sim.intrinsics(),
        })
    }

    /// Mean absolute difference to the rendering at `value`, DN, on every 4th pixel of
    /// every 4th row (the guest runs under TCG).
    pub fn mean_abs_diff(&self, frame: &[u8], value: i32) -> f64 {
        let Some(r) = self.render(value) else {
            return f64::INFINITY;
        };
        let (mut sum, mut n) = (0u64, 0u64);
        for y in (0..480).step_by(4) {
            for x in (0..640).step_by(4) {
                let i = (y * 640 + x) * 3;
                for c in 0..3 {
                    sum += u64::from(frame[i + c].abs_diff(r[i + c]));
                    n += 1;
                }
            }
        }
        #[expect(clippy::cast_precision_loss, reason = "small sums")]
        let mean = sum as f64 / n.max(1) as f64;
        mean
    }

    /// The noise-free rendering at `value` (one of the rendered focuses).
    pub fn render(&self, value: i32) -> Option<&[u8]> {
        self.renders
            .iter()
            .find(|(v, _)| *v == value)
            .map(|(_, r)| r.as_slice())
    }

    /// The sweep focus whose rendering is nearest `frame`.
    pub fn nearest(&self, frame: &[u8], values: &[i32]) -> i32 {
        values
            .iter()
            .map(|&v| (v, self.mean_abs_diff(frame, v)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(i32::MIN, |(v, _)| v)
    }
}

/// The sweep the physics check captures: by depth of field (half-pixel circle of confusion)
/// from the scene's nearest depth (its 1st percentile) to infinity, in as many slices as
/// that needs — so every slice's depth of field holds some of the scene. The even sweep of
/// the other checks focuses mostly nearer than anything the scene holds.
fn depth_sweep(
    truth_m: &[f32],
    lens: &focusd_core::optics::LensModel,
    range: focusd_core::device::ControlRange,
) -> Result<Vec<i32>> {
    use focusd_core::config::{SweepConfig, SweepPlanKind};
    let mut depths: Vec<f32> = truth_m
        .iter()
        .copied()
        .filter(|d| d.is_finite() && *d > 0.0)
        .collect();
    depths.sort_by(f32::total_cmp);
    let near_m = f64::from(depths.get(depths.len() / 100).copied().unwrap_or(0.5));
    let mut cfg = SweepConfig {
        slices: 2,
        plan: SweepPlanKind::DepthOfField,
        near_m,
        far_m: f64::INFINITY,
        circle_of_confusion_px: 0.5,
        ..SweepConfig::default()
    };
    if let Some(needed) = cfg.plan(range, Some(lens))?.slices_needed {
        cfg.slices = needed.max(2);
    }
    Ok(cfg.plan(range, Some(lens))?.controls)
}

/// Where one slice of a sweep is sharpest, against the scene's exact depth.
#[derive(Debug, Clone)]
pub struct SliceSharpest {
    /// The slice's focus control.
    pub value: i32,
    /// Its in-focus distance, m.
    pub in_focus_m: f64,
    /// Share of the judged pixels whose sharpest slice this is.
    pub share: f64,
    /// The median exact depth of those pixels, m (NaN for none).
    pub median_truth_m: f64,
    /// Whether the lens makes this slice the sharpest (least blur) at that median depth.
    pub matches: bool,
}

/// Each slice's sharpest pixels against the scene's exact depth.
#[derive(Debug, Clone)]
pub struct Sharpest {
    /// Per slice, in sweep order.
    pub slices: Vec<SliceSharpest>,
    /// Pixels judged: a focus curve above the measure's noise floor, varying across the
    /// sweep by at least 30 % of its peak.
    pub judged: usize,
    /// Share of those whose sharpest slice is the one with the least blur at their depth.
    pub exact: f64,
    /// Share within one slice of it.
    pub within_one: f64,
}

/// A slice holding less than this share of the judged pixels is not judged: nothing of the
/// scene lies in its depth of field, and its few pixels (0.2 % of them for an empty one on
/// the simulator's own frames) are edges and noise.
const MIN_SHARE: f64 = 0.005;

impl Sharpest {
    /// Slices holding at least [`MIN_SHARE`] of the judged pixels.
    pub fn populated(&self) -> impl Iterator<Item = &SliceSharpest> {
        self.slices.iter().filter(|s| s.share >= MIN_SHARE)
    }

    /// Every populated slice's median depth is one it makes sharpest, at least three are
    /// populated, and at least `min_exact` of the pixels agree with the lens.
    pub fn ok(&self, min_exact: f64) -> bool {
        self.populated().all(|s| s.matches)
            && self.populated().count() >= 3
            && self.exact >= min_exact
    }

    /// `value:in_focus_m:share:median_m:matches,...` for the report.
    pub fn summary(&self) -> String {
        self.slices
            .iter()
            .map(|s| {
                format!(
                    "{}:{:.2}:{:.3}:{:.2}:{}",
                    s.value,
                    s.in_focus_m,
                    s.share,
                    s.median_truth_m,
                    u8::from(s.matches)
                )
            })
            .collect::<Vec<_>>()
            .join(",")
    }
}

/// Per pixel, the slice with the largest focus measure (`sml`, 9 px window, the consumer's
/// default) against the slice with the least blur at the pixel's exact depth.
pub fn sharpest(
    frames: &[&[u8]],
    values: &[i32],
    truth_m: &[f32],
    lens: &focusd_core::optics::LensModel,
) -> Sharpest {
    use focusd_core::config::FocusMeasure;
    let measure = FocusMeasure::ModifiedLaplacian;
    let maps: Vec<Vec<f32>> = frames
        .iter()
        .map(|f| focusd_dff::measure::measure_image(f, 640, 480, measure, 9, 1))
        .collect();
    let least_blur = |d: f64| {
        values
            .iter()
            .map(|&v| lens.blur_diameter_px(d, f64::from(v)))
            .enumerate()
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map_or(0, |(k, _)| k)
    };
    let mut depths: Vec<Vec<f32>> = vec![Vec::new(); values.len()];
    let (mut judged, mut exact, mut within_one) = (0usize, 0usize, 0usize);
    for (i, &d) in truth_m.iter().enumerate() {
        if !(d.is_finite() && d > 0.0) {
            continue;
        }
        let (mut k, mut peak, mut low) = (0, f32::MIN, f32::MAX);
        for (j, m) in maps.iter().enumerate() {
            if m[i] > peak {
                (k, peak) = (j, m[i]);
            }
            low = low.min(m[i]);
        }
        if peak < measure.default_min_energy() || peak - low < 0.3 * peak {
            continue;
        }
        judged += 1;
        let p = least_blur(f64::from(d));
        exact += usize::from(p == k);
        within_one += usize::from(p.abs_diff(k) <= 1);
        depths[k].push(d);
    }
    #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
    let share = |n: usize| n as f64 / judged.max(1) as f64;
    let slices = values
        .iter()
        .zip(&mut depths)
        .enumerate()
        .map(|(k, (&v, ds))| {
            ds.sort_by(f32::total_cmp);
            let median = ds.get(ds.len() / 2).map_or(f64::NAN, |&d| f64::from(d));
            SliceSharpest {
                value: v,
                in_focus_m: lens.in_focus_distance_m(f64::from(v)),
                share: share(ds.len()),
                median_truth_m: median,
                matches: median.is_finite() && least_blur(median) == k,
            }
        })
        .collect();
    Sharpest {
        slices,
        judged,
        exact: share(exact),
        within_one: share(within_one),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The camera's frames at `values`: the rig's read and shot noise on.
    fn noisy(values: &[i32]) -> Vec<Vec<u8>> {
        let mut sim = SimCamera::new(&rig()).unwrap();
        values
            .iter()
            .map(|&v| {
                let mut out = vec![0u8; 640 * 480 * 3];
                sim.expose_at(v, &mut out);
                out
            })
            .collect()
    }

    #[test]
    fn the_simulators_own_sweep_is_sharpest_where_the_lens_says() {
        let reference = Reference::new(&[]).unwrap();
        let values = reference.depth_sweep.clone();
        let frames = noisy(&values);
        let frames: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
        let r = sharpest(&frames, &values, &reference.truth_m, &reference.lens);
        println!(
            "{values:?} {} exact {:.3} within one {:.3}",
            r.summary(),
            r.exact,
            r.within_one
        );
        assert!(r.ok(super::super::MIN_EXACT), "{r:#?}");
        let clean: Vec<&[u8]> = values
            .iter()
            .map(|&v| reference.render(v).unwrap())
            .collect();
        let c = sharpest(&clean, &values, &reference.truth_m, &reference.lens);
        println!("noise-free {} exact {:.3}", c.summary(), c.exact);
        assert!(c.ok(super::super::MIN_EXACT), "{c:#?}");
    }

    #[test]
    fn a_sweep_taken_at_other_focuses_fails() {
        let reference = Reference::new(&[]).unwrap();
        let values = reference.depth_sweep.clone();
        let mut shuffled = values.clone();
        shuffled.reverse();
        let frames = noisy(&shuffled);
        let frames: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
        let r = sharpest(&frames, &values, &reference.truth_m, &reference.lens);
        assert!(!r.ok(super::super::MIN_EXACT), "{r:#?}");
    }
}
