//! The simulator's own rendering of the scene the camera shows, noise-free, at each focus
//! of the sweep: a captured frame is the physics end to end (thin-lens defocus through USB,
//! `uvcvideo` and the backend's conversion) when its nearest rendering is the one at the
//! focus it was taken at.

use anyhow::Result;
use focusd_sim::{SimCamera, SimRig};

/// Renderings at each sweep focus, 8-bit RGB.
pub struct Reference {
    renders: Vec<(i32, Vec<u8>)>,
    /// The lens's magnification change per focus control unit.
    pub breathing_per_control: f64,
    /// The lens (what `focus-dff calibrate` fits from depth-sensor stacks).
    pub lens: focusd_core::optics::LensModel,
}

impl Reference {
    /// `[camera.lens]` for the configuration: the bring-up's lens step, which needs a depth
    /// sensor the guest does not have, taken from the simulator's exact lens instead.
    #[must_use]
    pub fn lens_section(&self) -> String {
        let (l, f) = (self.lens.lens, self.lens.focus);
        format!(
            "[camera.lens]\nfocal-length-mm = {}\nf-number = {}\npixel-pitch-um = {}\ncontrol-min = {}\ncontrol-max = {}\nsensor-distance-at-min-mm = {}\nsensor-distance-at-max-mm = {}\n",
            l.focal_length_mm,
            l.f_number,
            l.pixel_pitch_um,
            f.control_min,
            f.control_max,
            f.sensor_distance_at_min_mm,
            f.sensor_distance_at_max_mm
        )
    }
}

impl Reference {
    /// Renders `values` with the camera's rig (same seed and lens), without noise.
    pub fn new(values: &[i32]) -> Result<Self> {
        let rig = SimRig {
            fps: super::FPS,
            realtime: false,
            read_noise: 0.0,
            shot_noise: false,
            focus_breathing: super::FOCUS_BREATHING,
            ..SimRig::default()
        };
        let mut sim = SimCamera::new(&rig)?;
        let breathing_per_control = sim.breathing_per_control();
        let lens = sim.config().lens_model();
        let renders = values
            .iter()
            .map(|&v| {
                let mut out = vec![0u8; 640 * 480 * 3];
                sim.expose_at(v, &mut out);
                (v, out)
            })
            .collect();
        Ok(Self {
            renders,
            breathing_per_control,
            lens,
        })
    }

    /// Mean absolute difference to the rendering at `value`, DN, on every 4th pixel of
    /// every 4th row (the guest runs under TCG).
    pub fn mean_abs_diff(&self, frame: &[u8], value: i32) -> f64 {
        let Some((_, r)) = self.renders.iter().find(|(v, _)| *v == value) else {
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

    /// The sweep focus whose rendering is nearest `frame`.
    pub fn nearest(&self, frame: &[u8], values: &[i32]) -> i32 {
        values
            .iter()
            .copied()
            .min_by(|a, b| {
                self.mean_abs_diff(frame, *a)
                    .total_cmp(&self.mean_abs_diff(frame, *b))
            })
            .unwrap_or(i32::MIN)
    }
}
