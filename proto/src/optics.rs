//! Thin-lens optics and the focus-control model.
//!
//! The webcam's focus control (`focus_absolute`, e.g. 0–250 on a C920) drives a voice-coil
//! actuator that moves the lens; we model the lens-to-sensor distance `v` as linear in the
//! control value. The in-focus object distance then follows from the thin-lens equation
//! `1/f = 1/s + 1/v`, and an object at depth `d` is imaged as a blur circle of diameter
//! `c = (f/N) · f · |d − s| / (d · (s − f))` on the sensor.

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
        m.sensor_distance_at_min_mm + t * (m.sensor_distance_at_max_mm - m.sensor_distance_at_min_mm)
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
        let f = self.lens.focal_length_mm;
        let s = distance_m * 1000.0;
        let v = f * s / (s - f);
        let m = &self.focus;
        let dv = m.sensor_distance_at_max_mm - m.sensor_distance_at_min_mm;
        f64::from(m.control_min)
            + (v - m.sensor_distance_at_min_mm) / dv * f64::from(m.control_max - m.control_min)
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
