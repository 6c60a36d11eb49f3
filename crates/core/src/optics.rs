//! Thin-lens optics and the focus-control model.
//!
//! The webcam's focus control (`focus_absolute`, e.g. 0–250 on a C920) drives a voice-coil
//! actuator that moves the lens; we model the lens-to-sensor distance `v` as linear in the
//! control value. The in-focus object distance then follows from the thin-lens equation
//! `1/f = 1/s + 1/v`, and an object at depth `d` is imaged as a blur circle of diameter
//! `c = (f/N) · f · |d − s| / (d · (s − f))` on the sensor.

/// The nearest a lens-to-sensor distance may sit to the lens, as a fraction of the focal
/// length: focus lenses travel a little beyond infinity focus (`v < f`) so that infinity is
/// reached despite tolerances, and a focus model fitted to a webcam that focuses at infinity
/// at its lowest control lands there within the fit's noise. In-focus distances of such
/// controls are infinite.
pub const MIN_SENSOR_DISTANCE_PER_FOCAL_LENGTH: f64 = 0.98;

/// Lens constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThinLens {
    /// Focal length in millimetres.
    pub focal_length_mm: f64,
    /// Aperture f-number (focal length / aperture diameter).
    pub f_number: f64,
    /// Pixel pitch in micrometres at the output resolution.
    pub pixel_pitch_um: f64,
}

/// Linear map from the focus control value to the lens-to-sensor distance.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FocusModel {
    /// Control value at one end of the calibrated range.
    pub control_min: i32,
    /// Control value at the other end.
    pub control_max: i32,
    /// Lens-to-sensor distance (mm) at `control_min`.
    pub sensor_distance_at_min_mm: f64,
    /// Lens-to-sensor distance (mm) at `control_max`.
    pub sensor_distance_at_max_mm: f64,
}

/// A lens plus its focus-control model: everything needed to map a focus value to a depth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LensModel {
    /// Lens constants.
    pub lens: ThinLens,
    /// Control → sensor distance.
    pub focus: FocusModel,
}

/// Blur-circle diameter on the sensor (mm) for an object at `depth_mm` when the lens is
/// focused at `focus_mm`; all distances from the lens.
#[must_use]
pub fn blur_circle_diameter_mm(
    focal_length_mm: f64,
    f_number: f64,
    focus_mm: f64,
    depth_mm: f64,
) -> f64 {
    let f = focal_length_mm;
    (f / f_number) * f * (depth_mm - focus_mm).abs() / (depth_mm * (focus_mm - f))
}

impl LensModel {
    /// Lens-to-sensor distance in mm for a (possibly fractional) control value.
    #[must_use]
    pub fn sensor_distance_mm(&self, control: f64) -> f64 {
        let m = &self.focus;
        let span = f64::from(m.control_max - m.control_min);
        let t = if span == 0.0 {
            0.0
        } else {
            (control - f64::from(m.control_min)) / span
        };
        m.sensor_distance_at_min_mm
            + t * (m.sensor_distance_at_max_mm - m.sensor_distance_at_min_mm)
    }

    /// In-focus object distance in metres for a control value; `f64::INFINITY` when the sensor
    /// sits at (or inside) the focal length.
    #[must_use]
    pub fn in_focus_distance_m(&self, control: f64) -> f64 {
        let f = self.lens.focal_length_mm;
        let v = self.sensor_distance_mm(control);
        if v <= f {
            f64::INFINITY
        } else {
            f * v / (v - f) / 1000.0
        }
    }

    /// The (fractional) control value that focuses at `distance_m`.
    #[must_use]
    pub fn control_for_distance(&self, distance_m: f64) -> f64 {
        self.control_for_inverse_distance(1.0 / distance_m)
    }

    /// The (fractional) control value that focuses at inverse distance `inverse_m` (1/m; `0`
    /// is infinity): the thin-lens equation solved for the sensor distance, `v = 1 / (1/f − u)`.
    #[must_use]
    pub fn control_for_inverse_distance(&self, inverse_m: f64) -> f64 {
        let f = self.lens.focal_length_mm;
        let v = 1.0 / (1.0 / f - inverse_m / 1000.0);
        let m = &self.focus;
        let dv = m.sensor_distance_at_max_mm - m.sensor_distance_at_min_mm;
        f64::from(m.control_min)
            + (v - m.sensor_distance_at_min_mm) / dv * f64::from(m.control_max - m.control_min)
    }

    /// In-focus inverse distance (1/m) of a control value: `1/f − 1/v`, negative when the
    /// sensor sits inside the focal length ("beyond infinity").
    #[must_use]
    pub fn in_focus_inverse_m(&self, control: f64) -> f64 {
        self.in_focus_inverse_m_at_sensor_mm(self.sensor_distance_mm(control))
    }

    /// In-focus inverse distance (1/m) with the sensor `sensor_mm` behind the lens
    /// ([`Self::in_focus_inverse_m`] of a control): `1/f − 1/v` as one quotient, one
    /// division and no difference of two nearly equal reciprocals. The sensor distance is
    /// linear in the control, so a caller mapping many fractional controls of one sweep may
    /// interpolate its slices' sensor distances and map those.
    #[must_use]
    pub fn in_focus_inverse_m_at_sensor_mm(&self, sensor_mm: f64) -> f64 {
        let f = self.lens.focal_length_mm;
        (sensor_mm - f) / (f * sensor_mm) * 1000.0
    }

    /// Half-width of the depth of field in inverse distance (1/m) with the focus at `control`,
    /// for a circle of confusion of `coc_px` pixels: blur is `A · v · |1/s − 1/d|`, so the
    /// objects blurred by less than `coc_px` lie within `coc_px · pitch / (A · v)` of `1/s`.
    #[must_use]
    pub fn depth_of_field_half_width_inverse_m(&self, control: f64, coc_px: f64) -> f64 {
        coc_px * self.lens.pixel_pitch_um
            / (self.lens.aperture_mm() * self.sensor_distance_mm(control))
    }

    /// Blur-circle diameter in pixels of an object at `depth_m` with the focus control at
    /// `control`.
    #[must_use]
    pub fn blur_diameter_px(&self, depth_m: f64, control: f64) -> f64 {
        let s_mm = self.in_focus_distance_m(control) * 1000.0;
        let d_mm = depth_m * 1000.0;
        let c_mm = if s_mm.is_infinite() {
            // Focused at infinity: c = A · f / d.
            self.lens.focal_length_mm / self.lens.f_number * self.lens.focal_length_mm / d_mm
        } else {
            blur_circle_diameter_mm(self.lens.focal_length_mm, self.lens.f_number, s_mm, d_mm)
        };
        c_mm * 1000.0 / self.lens.pixel_pitch_um
    }
}

impl ThinLens {
    /// Aperture (entrance pupil) diameter in mm: focal length / f-number.
    #[must_use]
    pub fn aperture_mm(&self) -> f64 {
        self.focal_length_mm / self.f_number
    }

    /// Pinhole focal length in pixels (`fx = fy`) of this lens on its sensor at the output
    /// resolution: focal length / pixel pitch. (The tiny change of the lens-to-sensor distance
    /// with focus is modelled separately as focus breathing.)
    #[must_use]
    pub fn focal_length_px(&self) -> f64 {
        self.focal_length_mm * 1000.0 / self.pixel_pitch_um
    }
}

/// Focal length of the `c920` preset in mm (Logitech's published 3.67 mm, rounded).
pub const C920_FOCAL_LENGTH_MM: f64 = 3.7;
/// Closest in-focus distance of the `c920` preset in metres (control 250).
pub const C920_CLOSEST_FOCUS_M: f64 = 0.075;
/// Farthest in-focus distance of the `dslr` preset in metres (control 0).
pub const DSLR_FAR_FOCUS_M: f64 = 8.0;
/// Closest in-focus distance of the `dslr` preset in metres (control 250).
pub const DSLR_CLOSEST_FOCUS_M: f64 = 0.35;

/// Lens-to-sensor distance (mm) that focuses a thin lens of focal length `f_mm` at `s_m`
/// metres (`f` itself for infinity).
fn sensor_distance_for_mm(f_mm: f64, s_m: f64) -> f64 {
    if s_m.is_infinite() {
        f_mm
    } else {
        let s = s_m * 1000.0;
        f_mm * s / (s - f_mm)
    }
}

impl LensModel {
    /// Logitech C920-like webcam at 640×480: f = 3.7 mm, f/2.0, 6.0 µm pixels
    /// (so `fx ≈ 617 px`, a 55° horizontal field of view, in line with published C920
    /// calibrations at 640×480). Focus control 0 puts the sensor at the focal length
    /// (focused at infinity), 250 focuses at 7.5 cm; the sensor moves linearly in between,
    /// so 0.4–4 m is covered by controls ≈ 5–45 only and the blur stays below ≈ 3 px over
    /// the Kinect's range — the deep depth of field the paper complains about.
    #[must_use]
    pub fn c920() -> Self {
        let f = C920_FOCAL_LENGTH_MM;
        Self {
            lens: ThinLens {
                focal_length_mm: f,
                f_number: 2.0,
                pixel_pitch_um: 6.0,
            },
            focus: FocusModel {
                control_min: 0,
                control_max: 250,
                sensor_distance_at_min_mm: sensor_distance_for_mm(f, f64::INFINITY),
                sensor_distance_at_max_mm: sensor_distance_for_mm(f, C920_CLOSEST_FOCUS_M),
            },
        }
    }

    /// A 50 mm f/1.8 lens on an APS-C sensor (23.5 mm wide) read out at 640 px across:
    /// 36.7 µm pixels, `fx ≈ 1362 px`. Focus control 0 focuses at 8 m and 250 at 0.35 m
    /// (sensor 50.31 → 58.33 mm), so a 0–250 step-5 sweep covers the whole 0.4–4.5 m range
    /// in nearly uniform steps of inverse depth (≈ 2.2 px of blur diameter per step).
    #[must_use]
    pub fn dslr() -> Self {
        let f = 50.0;
        Self {
            lens: ThinLens {
                focal_length_mm: f,
                f_number: 1.8,
                pixel_pitch_um: 23.5 / 640.0 * 1000.0,
            },
            focus: FocusModel {
                control_min: 0,
                control_max: 250,
                sensor_distance_at_min_mm: sensor_distance_for_mm(f, DSLR_FAR_FOCUS_M),
                sensor_distance_at_max_mm: sensor_distance_for_mm(f, DSLR_CLOSEST_FOCUS_M),
            },
        }
    }

    /// Blur-circle diameter in pixels as a function of inverse depth: the thin-lens formula
    /// rewritten as `c = A · v · |1/s − 1/d|` (aperture `A`, sensor distance `v`), which is
    /// linear in inverse depth. `inverse_depth_per_m` is `1/d` in 1/m; `0` is infinity.
    #[must_use]
    pub fn blur_diameter_px_at_inverse_depth(&self, inverse_depth_per_m: f64, control: f64) -> f64 {
        let v_mm = self.sensor_distance_mm(control);
        let f = self.lens.focal_length_mm;
        // 1/s in 1/mm from the thin-lens equation; negative when the sensor sits inside f
        // (focused "beyond infinity"), which the formula handles consistently.
        let focus_inv_per_mm = 1.0 / f - 1.0 / v_mm;
        let depth_inv_per_mm = inverse_depth_per_m / 1000.0;
        self.lens.aperture_mm() * v_mm * (focus_inv_per_mm - depth_inv_per_mm).abs() * 1000.0
            / self.lens.pixel_pitch_um
    }

    /// Largest blur-diameter change in pixels per unit of inverse depth (px per 1/m) over the
    /// focus range, `A · v_max / pitch`: what a renderer needs to pick its depth-layer spacing.
    #[must_use]
    pub fn blur_px_per_inverse_m(&self) -> f64 {
        let v = self
            .focus
            .sensor_distance_at_min_mm
            .max(self.focus.sensor_distance_at_max_mm);
        self.lens.aperture_mm() * v / self.lens.pixel_pitch_um
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn blur_circle_matches_hand_computed_values() {
        // f = 50 mm, N = 2 (A = 25 mm), s = 1 m, d = 2 m:
        // c = 25 · 50 · 1000 / (2000 · 950) = 1 250 000 / 1 900 000 = 0.657 894 7 mm.
        let c = blur_circle_diameter_mm(50.0, 2.0, 1000.0, 2000.0);
        assert!(close(c, 0.657_894_7, 1e-6), "{c}");
        // Nearer than focus: d = 0.5 m → c = 25 · 50 · 500 / (500 · 950) = 1.315 789 mm.
        let c = blur_circle_diameter_mm(50.0, 2.0, 1000.0, 500.0);
        assert!(close(c, 1.315_789_5, 1e-6), "{c}");
        // C920: f = 3.7, N = 2, s = 0.4 m, d = 4 m:
        // c = 1.85 · 3.7 · 3600 / (4000 · 396.3) = 24 642 / 1 585 200 = 0.015 545 mm.
        let c = blur_circle_diameter_mm(3.7, 2.0, 400.0, 4000.0);
        assert!(close(c, 0.015_545_3, 1e-6), "{c}");
        assert!(blur_circle_diameter_mm(50.0, 2.0, 1000.0, 1000.0).abs() < 1e-15);
    }

    #[test]
    fn blur_in_pixels_uses_the_pitch_and_the_focus_model() {
        // Sensor fixed at v = 50·1000/950 mm (focus 1 m), 10 µm pixels: 65.789 px at 2 m.
        let v = 50.0 * 1000.0 / 950.0;
        let m = LensModel {
            lens: ThinLens {
                focal_length_mm: 50.0,
                f_number: 2.0,
                pixel_pitch_um: 10.0,
            },
            focus: FocusModel {
                control_min: 0,
                control_max: 100,
                sensor_distance_at_min_mm: v,
                sensor_distance_at_max_mm: v + 1.0,
            },
        };
        assert!(close(m.in_focus_distance_m(0.0), 1.0, 1e-12));
        assert!(close(m.blur_diameter_px(2.0, 0.0), 65.789_47, 1e-4));
        assert!(close(
            m.blur_diameter_px_at_inverse_depth(0.5, 0.0),
            65.789_47,
            1e-4
        ));
        // Blur is linear in inverse depth: equal steps of 1/d either side of 1/s match.
        let near = m.blur_diameter_px_at_inverse_depth(1.0 + 0.3, 0.0);
        let far = m.blur_diameter_px_at_inverse_depth(1.0 - 0.3, 0.0);
        assert!(close(near, far, 1e-9), "{near} vs {far}");
        assert!(close(m.control_for_distance(1.0), 0.0, 1e-9));
    }

    #[test]
    fn presets_span_their_documented_focus_ranges() {
        let c = LensModel::c920();
        assert!(c.in_focus_distance_m(0.0).is_infinite());
        assert!(close(
            c.in_focus_distance_m(250.0),
            C920_CLOSEST_FOCUS_M,
            1e-9
        ));
        assert!(close(c.lens.focal_length_px(), 616.666, 1e-2));
        // Focused at infinity an object at 0.4 m blurs by A·f/d = 1.85·3.7/400 mm = 2.85 px.
        assert!(close(
            c.blur_diameter_px(0.4, 0.0),
            1.85 * 3.7 / 400.0 * 1000.0 / 6.0,
            1e-9
        ));
        let d = LensModel::dslr();
        assert!(close(d.in_focus_distance_m(0.0), DSLR_FAR_FOCUS_M, 1e-9));
        assert!(close(
            d.in_focus_distance_m(250.0),
            DSLR_CLOSEST_FOCUS_M,
            1e-9
        ));
        // Monotonic: larger control focuses nearer, and the range covers 0.4–4.5 m.
        let mut last = f64::INFINITY;
        for k in 0..=50 {
            let s = d.in_focus_distance_m(f64::from(k * 5));
            assert!(s < last);
            last = s;
        }
        assert!(d.control_for_distance(4.5) > 0.0 && d.control_for_distance(0.4) < 250.0);
        for ctl in [0.0, 37.0, 125.0, 250.0] {
            let s = d.in_focus_distance_m(ctl);
            assert!(close(d.control_for_distance(s), ctl, 1e-6));
            assert!(d.blur_diameter_px(s, ctl) < 1e-6);
        }
    }

    #[test]
    fn blur_grows_monotonically_with_inverse_depth_distance() {
        let d = LensModel::dslr();
        let ctl = 120.0;
        let inv_s = 1.0 / d.in_focus_distance_m(ctl);
        let mut last = -1.0;
        for k in 0..40 {
            let delta = f64::from(k) * 0.05;
            let b = d.blur_diameter_px(1.0 / (inv_s + delta), ctl);
            assert!(b > last, "blur must grow with |1/d - 1/s|");
            last = b;
        }
    }
}
