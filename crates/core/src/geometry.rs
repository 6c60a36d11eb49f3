//! The one camera model of the project: pinhole intrinsics with `OpenCV`'s plumb-bob
//! distortion, rigid transforms between camera frames, and registration of a depth sensor's
//! image into the webcam's pixel grid.
//!
//! Frames follow `OpenCV` (x right, y down, z forward); a transform `a_from_b` maps points in
//! frame `b` to frame `a` (`webcam_from_kinect`). Intrinsics are in pixels of the image they
//! describe, distortion in the order `k1, k2, p1, p2, k3`. The simulator renders with these
//! functions and the calibration and registration consumers undo them, so both sides agree by
//! construction.

/// Pinhole intrinsics plus plumb-bob distortion, `OpenCV` convention. The same keys in the
/// configuration (`[camera.intrinsics]`) and in a stack record's JSON.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    /// Image width in pixels the intrinsics describe.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
    /// Focal length in pixels, x.
    pub fx: f64,
    /// Focal length in pixels, y.
    pub fy: f64,
    /// Principal point x in pixels.
    pub cx: f64,
    /// Principal point y in pixels.
    pub cy: f64,
    /// k1, k2, p1, p2, k3 (zero when left out).
    #[serde(default)]
    pub distortion: [f64; 5],
}

impl Intrinsics {
    /// A distortion-free pinhole of focal length `f_px`, principal point at the image centre.
    #[must_use]
    pub fn pinhole(width: u32, height: u32, f_px: f64) -> Self {
        Self {
            width,
            height,
            fx: f_px,
            fy: f_px,
            cx: f64::from(width) / 2.0,
            cy: f64::from(height) / 2.0,
            distortion: [0.0; 5],
        }
    }

    /// The same camera at another resolution (focal lengths and principal point scaled;
    /// distortion, which acts on normalised coordinates, unchanged).
    #[must_use]
    pub fn scaled_to(&self, width: u32, height: u32) -> Self {
        if (width, height) == (self.width, self.height) {
            return *self;
        }
        let sx = f64::from(width) / f64::from(self.width.max(1));
        let sy = f64::from(height) / f64::from(self.height.max(1));
        Self {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            distortion: self.distortion,
        }
    }

    /// Whether the focal lengths are positive and finite (a usable camera).
    #[must_use]
    pub fn is_usable(&self) -> bool {
        self.fx.is_finite() && self.fy.is_finite() && self.fx > 0.0 && self.fy > 0.0
    }

    /// Whether any distortion coefficient is non-zero.
    #[must_use]
    pub fn is_distorted(&self) -> bool {
        self.distortion.iter().any(|&c| c != 0.0)
    }

    /// The undistorted normalised coordinates `(x, y)` (z = 1) of pixel `(u, v)`.
    #[must_use]
    pub fn ray(&self, u: f64, v: f64) -> (f64, f64) {
        undistort(
            &self.distortion,
            (u - self.cx) / self.fx,
            (v - self.cy) / self.fy,
        )
    }

    /// The pixel `(u, v)` a point in this camera's frame projects to (distortion applied), or
    /// `None` for a point at or behind the camera.
    #[must_use]
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64)> {
        if p[2] <= 1e-9 {
            return None;
        }
        let (mut x, mut y) = (p[0] / p[2], p[1] / p[2]);
        if self.is_distorted() {
            (x, y) = distort(&self.distortion, x, y);
        }
        Some((self.fx * x + self.cx, self.fy * y + self.cy))
    }

    /// Horizontal angles (radians, positive to the right) of the left edge of column 0 and the
    /// right edge of the last column, seen through the principal point.
    #[must_use]
    pub fn horizontal_extent_rad(&self) -> (f64, f64) {
        (
            ((0.0 - self.cx) / self.fx).atan(),
            ((f64::from(self.width) - self.cx) / self.fx).atan(),
        )
    }
}

/// Applies plumb-bob distortion (k1, k2, p1, p2, k3) to normalised coordinates.
#[must_use]
pub fn distort(d: &[f64; 5], x: f64, y: f64) -> (f64, f64) {
    let [k1, k2, p1, p2, k3] = *d;
    let r2 = x * x + y * y;
    let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
    (
        x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
        y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
    )
}

/// Inverts [`distort`] by fixed-point iteration, as `OpenCV`'s `undistortPoints` does; it
/// converges for the mild distortion of real cameras and stops once a step moves less than
/// 1e-14 (at most 100 steps).
#[must_use]
pub fn undistort(d: &[f64; 5], xd: f64, yd: f64) -> (f64, f64) {
    let [k1, k2, p1, p2, k3] = *d;
    let (mut x, mut y) = (xd, yd);
    for _ in 0..100 {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let (nx, ny) = ((xd - dx) / radial, (yd - dy) / radial);
        let step = (nx - x).abs().max((ny - y).abs());
        (x, y) = (nx, ny);
        if step < 1e-14 {
            break;
        }
    }
    (x, y)
}

/// A rigid transform `a_from_b`: `p_a = rotation * p_b + translation_m`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidTransform {
    /// Row-major 3x3 rotation.
    pub rotation: [[f64; 3]; 3],
    /// Translation in metres.
    pub translation_m: [f64; 3],
}

impl RigidTransform {
    /// The identity transform.
    #[must_use]
    pub const fn identity() -> Self {
        Self {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation_m: [0.0; 3],
        }
    }

    /// Rotates a direction (no translation).
    #[must_use]
    pub fn rotate(&self, v: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
    }

    /// Applies the transform to a point.
    #[must_use]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = self.rotate(p);
        std::array::from_fn(|i| r[i] + self.translation_m[i])
    }

    /// `b_from_a` given `a_from_b` (the rotation must be orthonormal).
    #[must_use]
    pub fn inverse(&self) -> Self {
        let r = self.rotation;
        let rotation = std::array::from_fn(|i| std::array::from_fn(|j| r[j][i]));
        let inv = Self {
            rotation,
            translation_m: [0.0; 3],
        };
        let p = inv.rotate(self.translation_m);
        Self {
            rotation,
            translation_m: [-p[0], -p[1], -p[2]],
        }
    }

    /// How far the rotation is from orthonormal: the largest entry of `RᵀR − I`.
    #[must_use]
    pub fn orthonormality_error(&self) -> f64 {
        let r = &self.rotation;
        let mut worst = 0.0_f64;
        for i in 0..3 {
            for j in 0..3 {
                let dot: f64 = (0..3).map(|k| r[k][i] * r[k][j]).sum();
                let target = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((dot - target).abs());
            }
        }
        worst
    }
}

/// Why registration could not run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegisterError {
    /// The depth image does not have the size its intrinsics describe.
    #[error("depth image has {got} values but its intrinsics describe {width}×{height}; the stack's depth_meta and depth block disagree")]
    DepthSize {
        /// Values found.
        got: usize,
        /// Intrinsics width.
        width: u32,
        /// Intrinsics height.
        height: u32,
    },
    /// The output buffer does not match the webcam intrinsics.
    #[error("registered depth buffer has {got} values but the webcam intrinsics describe {width}×{height}")]
    OutputSize {
        /// Values found.
        got: usize,
        /// Intrinsics width.
        width: u32,
        /// Intrinsics height.
        height: u32,
    },
    /// Focal lengths that are not positive.
    #[error("camera intrinsics have focal lengths fx = {fx}, fy = {fy}; set [camera.intrinsics] (or camera.intrinsics-file) from a camera calibration")]
    Intrinsics {
        /// fx.
        fx: f64,
        /// fy.
        fy: f64,
    },
}

/// Moves a depth sensor's image into the webcam's pixel grid.
///
/// Each depth pixel `(u, v)` with depth `z` is back-projected with the sensor's intrinsics,
/// **with the plumb-bob distortion undone** (a depth camera delivers its raw, distorted grid),
/// scaled by `z`, moved into the webcam frame with `webcam_from_sensor`, and projected with the
/// webcam intrinsics (their distortion applied forward). The nearest point wins where several
/// land on one webcam pixel (a z-buffer), so a background seen past a foreground edge cannot
/// overwrite it. The registered depth is the webcam-frame `z` (distance along the optical axis,
/// what the thin-lens equation wants).
///
/// Webcam pixels no depth pixel lands on stay invalid (`0.0`): at a finer webcam resolution
/// than the depth sensor's this leaves holes; nothing is interpolated across them. The
/// undistorted rays of the depth camera are cached between calls with the same intrinsics.
#[derive(Debug, Default)]
pub struct Registration {
    /// Rays through every depth pixel's centre.
    centres: RayGrid,
    /// Rays through every depth pixel's corners (`(width + 1) × (height + 1)`).
    corners: RayGrid,
}

/// Undistorted rays of a depth camera on a grid, cached for the intrinsics they were made for.
#[derive(Debug, Default)]
struct RayGrid {
    made_for: Option<Intrinsics>,
    rays: Vec<(f32, f32)>,
}

impl RayGrid {
    /// The rays through `(u, v) + offset` for `u in 0..width + extra`, `v in 0..height +
    /// extra`, row-major: pixel centres with `(0.0, 0)`, pixel corners with `(-0.5, 1)`.
    fn get(&mut self, k: &Intrinsics, offset: f64, extra: u32) -> &[(f32, f32)] {
        if self.made_for.as_ref() != Some(k) {
            self.rays.clear();
            for v in 0..k.height + extra {
                for u in 0..k.width + extra {
                    let (x, y) = k.ray(f64::from(u) + offset, f64::from(v) + offset);
                    #[expect(
                        clippy::cast_possible_truncation,
                        reason = "normalised coordinates are small"
                    )]
                    self.rays.push((x as f32, y as f32));
                }
            }
            self.made_for = Some(*k);
        }
        &self.rays
    }
}

/// Widest splat [`Registration::register_dense`] draws, webcam pixels per side: a depth pixel
/// seen at a grazing angle would otherwise smear across the image.
pub const MAX_SPLAT_PX: f64 = 6.0;

fn check_intrinsics(k: &Intrinsics) -> Result<(), RegisterError> {
    if k.is_usable() {
        Ok(())
    } else {
        Err(RegisterError::Intrinsics { fx: k.fx, fy: k.fy })
    }
}

/// Both cameras usable, the depth image the sensor's size and `out` the webcam's.
fn check_sizes(
    depth_m: &[f32],
    sensor: &Intrinsics,
    webcam: &Intrinsics,
    out: &[f32],
) -> Result<(), RegisterError> {
    check_intrinsics(sensor)?;
    check_intrinsics(webcam)?;
    if depth_m.len() != sensor.width as usize * sensor.height as usize {
        return Err(RegisterError::DepthSize {
            got: depth_m.len(),
            width: sensor.width,
            height: sensor.height,
        });
    }
    if out.len() != webcam.width as usize * webcam.height as usize {
        return Err(RegisterError::OutputSize {
            got: out.len(),
            width: webcam.width,
            height: webcam.height,
        });
    }
    Ok(())
}

impl Registration {
    /// A registration with an empty ray cache.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Like [`Registration::register`], but each depth pixel covers the webcam pixels its own
    /// footprint projects onto (its four corners at its depth, at most [`MAX_SPLAT_PX`] a
    /// side), so a webcam finer than the depth sensor gets a dense map. The nearest surface
    /// wins every pixel (z-buffer); a footprint is the surface patch its depth pixel measured,
    /// so nothing is drawn across an occlusion edge beyond that patch.
    ///
    /// # Errors
    /// [`RegisterError`] when a size or the intrinsics do not add up.
    pub fn register_dense(
        &mut self,
        depth_m: &[f32],
        sensor: &Intrinsics,
        webcam_from_sensor: &RigidTransform,
        webcam: &Intrinsics,
        out: &mut [f32],
    ) -> Result<usize, RegisterError> {
        check_sizes(depth_m, sensor, webcam, out)?;
        let (sw, sh) = (sensor.width as usize, sensor.height as usize);
        let (ww, wh) = (webcam.width as usize, webcam.height as usize);
        out.fill(crate::depthmap::INVALID_DEPTH_M);
        let centres = self.centres.get(sensor, 0.0, 0);
        let corners = self.corners.get(sensor, -0.5, 1);
        #[expect(clippy::cast_precision_loss, reason = "image sides ≤ 8192")]
        let (wmax, hmax) = ((ww - 1) as f64, (wh - 1) as f64);
        for v in 0..sh {
            for u in 0..sw {
                let z_m = depth_m[v * sw + u];
                if !crate::depthmap::is_valid(z_m) {
                    continue;
                }
                let z = f64::from(z_m);
                let at = |(x, y): (f32, f32)| {
                    webcam_from_sensor.apply([f64::from(x) * z, f64::from(y) * z, z])
                };
                let centre = at(centres[v * sw + u]);
                let Some((cu, cv)) = webcam.project(centre) else {
                    continue;
                };
                let (mut u0, mut u1, mut v0, mut v1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
                for (du, dv) in [(0, 0), (1, 0), (0, 1), (1, 1)] {
                    let Some((pu, pv)) = webcam.project(at(corners[(v + dv) * (sw + 1) + u + du]))
                    else {
                        continue;
                    };
                    (u0, u1, v0, v1) = (u0.min(pu), u1.max(pu), v0.min(pv), v1.max(pv));
                }
                // Pixel centres inside the footprint; a footprint smaller than a pixel still
                // covers the pixel its centre falls in.
                let span = |lo: f64, hi: f64, c: f64, max: f64| {
                    let (mut a, mut b) = (lo.ceil(), hi.floor());
                    if a > b || hi - lo > MAX_SPLAT_PX {
                        a = c.round();
                        b = a;
                    }
                    (a.max(0.0), b.min(max), c.round() >= 0.0 && c.round() <= max)
                };
                let (xa, xb, x_in) = span(u0, u1, cu, wmax);
                let (ya, yb, y_in) = span(v0, v1, cv, hmax);
                if !(x_in && y_in) && (xa > xb || ya > yb) {
                    continue;
                }
                #[expect(clippy::cast_possible_truncation, reason = "depths in metres")]
                let zq = centre[2] as f32;
                #[expect(
                    clippy::cast_possible_truncation,
                    clippy::cast_sign_loss,
                    reason = "clamped to the image"
                )]
                for y in ya as usize..=yb as usize {
                    for x in xa as usize..=xb as usize {
                        let cell = &mut out[y * ww + x];
                        if *cell == crate::depthmap::INVALID_DEPTH_M || zq < *cell {
                            *cell = zq;
                        }
                    }
                }
            }
        }
        Ok(out
            .iter()
            .filter(|&&d| crate::depthmap::is_valid(d))
            .count())
    }

    /// Writes into `out` (the webcam grid of `webcam`, row-major) the depth in metres of the
    /// nearest depth-sensor point landing on each pixel, `0.0` where none does. `depth_m` is the
    /// depth sensor's image (`sensor` grid; `0.0` or non-finite is invalid). Returns the number
    /// of webcam pixels that received a depth.
    ///
    /// # Errors
    /// [`RegisterError`] when a size or the intrinsics do not add up.
    pub fn register(
        &mut self,
        depth_m: &[f32],
        sensor: &Intrinsics,
        webcam_from_sensor: &RigidTransform,
        webcam: &Intrinsics,
        out: &mut [f32],
    ) -> Result<usize, RegisterError> {
        check_sizes(depth_m, sensor, webcam, out)?;
        let (ww, wh) = (webcam.width as usize, webcam.height as usize);
        out.fill(crate::depthmap::INVALID_DEPTH_M);
        let rays = self.centres.get(sensor, 0.0, 0);
        let mut filled = 0;
        for (&z_m, &(ray_x, ray_y)) in depth_m.iter().zip(rays) {
            if !crate::depthmap::is_valid(z_m) {
                continue;
            }
            let p_sensor = [
                f64::from(ray_x * z_m),
                f64::from(ray_y * z_m),
                f64::from(z_m),
            ];
            let p_web = webcam_from_sensor.apply(p_sensor);
            let Some((u, v)) = webcam.project(p_web) else {
                continue;
            };
            let (u, v) = (u.round(), v.round());
            #[expect(clippy::cast_precision_loss, reason = "image sides ≤ 8192")]
            let inside = u >= 0.0 && v >= 0.0 && u < ww as f64 && v < wh as f64;
            if !inside {
                continue;
            }
            #[expect(
                clippy::cast_possible_truncation,
                clippy::cast_sign_loss,
                reason = "u, v are checked to lie in the image"
            )]
            let i = v as usize * ww + u as usize;
            #[expect(clippy::cast_possible_truncation, reason = "depths in metres")]
            let zq = p_web[2] as f32;
            let cell = &mut out[i];
            if *cell == crate::depthmap::INVALID_DEPTH_M {
                filled += 1;
                *cell = zq;
            } else if zq < *cell {
                *cell = zq;
            }
        }
        Ok(filled)
    }
}

#[cfg(test)]
#[expect(
    clippy::float_cmp,
    clippy::many_single_char_names,
    reason = "exact zeros mark invalid pixels; camera notation in tests"
)]
mod tests {
    use super::*;

    fn cam(w: u32, h: u32, f: f64, distortion: [f64; 5]) -> Intrinsics {
        Intrinsics {
            distortion,
            ..Intrinsics::pinhole(w, h, f)
        }
    }

    #[test]
    fn undistort_inverts_distort() {
        // A Kinect V2's factory distortion (plus some tangential), out to the image corners.
        let d = [0.092, -0.27, 0.001, -0.002, 0.095];
        for &(x, y) in &[
            (0.0, 0.0),
            (0.3, -0.2),
            (-0.6, 0.45),
            (0.1, 0.7),
            (-0.7, 0.55),
        ] {
            let (xd, yd) = distort(&d, x, y);
            let (xu, yu) = undistort(&d, xd, yd);
            assert!((xu - x).abs() < 1e-9 && (yu - y).abs() < 1e-9, "{x},{y}");
        }
    }

    #[test]
    fn a_transform_and_its_inverse_cancel() {
        let (s, c) = (0.3_f64.sin(), 0.3_f64.cos());
        let t = RigidTransform {
            rotation: [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
            translation_m: [0.1, 0.05, -0.2],
        };
        assert!(t.orthonormality_error() < 1e-12);
        let p = [0.4, -0.3, 2.0];
        let q = t.inverse().apply(t.apply(p));
        assert!((0..3).all(|i| (q[i] - p[i]).abs() < 1e-12), "{q:?}");
        let skewed = RigidTransform {
            rotation: [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            ..t
        };
        assert!(skewed.orthonormality_error() > 0.05);
    }

    #[test]
    fn intrinsics_scale_with_the_image_and_project_their_rays_back() {
        let k = cam(640, 480, 600.0, [0.1, -0.05, 0.001, 0.0, 0.0]);
        let half = k.scaled_to(320, 240);
        assert_eq!((half.fx, half.cx, half.cy), (300.0, 160.0, 120.0));
        let (x, y) = k.ray(100.0, 400.0);
        let (u, v) = k.project([x * 3.0, y * 3.0, 3.0]).expect("in front");
        assert!(
            (u - 100.0).abs() < 1e-6 && (v - 400.0).abs() < 1e-6,
            "{u},{v}"
        );
        assert_eq!(k.project([0.0, 0.0, -1.0]), None);
    }

    #[test]
    fn a_shifted_plane_lands_shifted_and_at_its_webcam_depth() {
        // Same camera, sensor 0.1 m behind the webcam along z: points come out 0.1 m nearer.
        let k = cam(40, 30, 50.0, [0.0; 5]);
        let pose = RigidTransform {
            translation_m: [0.0, 0.0, -0.1],
            ..RigidTransform::identity()
        };
        let depth = vec![1.1_f32; 40 * 30];
        let mut out = vec![0.0; 40 * 30];
        let mut reg = Registration::new();
        let n = reg
            .register(&depth, &k, &pose, &k, &mut out)
            .expect("register");
        // The plane is 1.1 m from the depth camera and 1.0 m from the webcam: its points spread
        // outward by 1.1 in the webcam image, every registered pixel at 1.0 m.
        assert!(n > 0);
        for &d in out.iter().filter(|&&d| d != 0.0) {
            assert!((d - 1.0).abs() < 1e-5, "{d}");
        }
        assert!(out[15 * 40 + 20] != 0.0, "centre pixel registered");
    }

    #[test]
    fn distortion_round_trip_and_zbuffer_keep_the_nearest() {
        // Identity pose, distorted depth camera: undistorting puts each point on its own
        // pinhole pixel of an undistorted webcam with the same focal length.
        let ir = cam(64, 48, 60.0, [0.2, 0.0, 0.0, 0.0, 0.0]);
        let web = cam(64, 48, 60.0, [0.0; 5]);
        let mut depth = vec![2.0_f32; 64 * 48];
        // One near pixel at the centre (no distortion there).
        depth[24 * 64 + 32] = 0.5;
        let mut out = vec![0.0; 64 * 48];
        let mut reg = Registration::new();
        reg.register(&depth, &ir, &RigidTransform::identity(), &web, &mut out)
            .expect("register");
        assert_eq!(out[24 * 64 + 32], 0.5, "nearest point wins at the centre");
        // A pixel towards the corner: with k1 > 0 the raw image pushed it outward, so the webcam
        // pixel it lands on (undistorted) lies farther in than its raw position.
        let (x, y) = ir.ray(60.0, 44.0);
        let (u, v) = ((60.0 * x + 32.0_f64).round(), (60.0 * y + 24.0_f64).round());
        assert!(u < 60.0 || v < 44.0, "undistortion moved the corner pixel");
        #[expect(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            reason = "test pixel indices"
        )]
        let i = v as usize * 64 + u as usize;
        assert_eq!(out[i], 2.0);
        let bad = reg.register(
            &depth[1..],
            &ir,
            &RigidTransform::identity(),
            &web,
            &mut out,
        );
        assert!(matches!(bad, Err(RegisterError::DepthSize { .. })));
    }

    #[test]
    fn dense_registration_fills_a_finer_grid_and_keeps_the_nearer_surface() {
        // A 64×48 depth camera looking at a wall at 2 m with a 1 m box in its left half,
        // registered into a 160×120 webcam 3 cm to its right: the sparse splat leaves holes,
        // the dense one none, and the box stays in front.
        let sensor = cam(64, 48, 60.0, [0.05, -0.02, 0.0, 0.0, 0.0]);
        let webcam = cam(160, 120, 140.0, [0.0; 5]);
        let pose = RigidTransform {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation_m: [-0.03, 0.0, 0.0],
        };
        let depth: Vec<f32> = (0..64 * 48)
            .map(|i| if (i % 64) < 24 { 1.0 } else { 2.0 })
            .collect();
        let mut reg = Registration::new();
        let (mut sparse, mut dense) = (vec![0.0f32; 160 * 120], vec![0.0f32; 160 * 120]);
        let n_sparse = reg
            .register(&depth, &sensor, &pose, &webcam, &mut sparse)
            .unwrap();
        let n_dense = reg
            .register_dense(&depth, &sensor, &pose, &webcam, &mut dense)
            .unwrap();
        assert!(n_sparse < 160 * 120 / 2, "sparse: {n_sparse}");
        // Away from the image border and the box's edge every pixel is filled, with exactly
        // the depth of the surface there. Right of the box's edge (u ≈ 57–59) the webcam sees
        // wall the sensor could not: that gap stays empty.
        for y in 20..100 {
            for x in (10..150).filter(|x| !(56..=60).contains(x)) {
                let z = dense[y * 160 + x];
                assert!(z == 1.0 || z == 2.0, "({x},{y}) = {z}");
            }
            assert_eq!(dense[y * 160 + 58], 0.0, "the disocclusion at row {y}");
        }
        // The sensor sees a little less than the webcam at the border.
        assert!(n_dense > 160 * 120 * 8 / 10, "dense: {n_dense}");
        assert_eq!(dense[60 * 160 + 20], 1.0, "the box");
        assert_eq!(dense[60 * 160 + 140], 2.0, "the wall");
        // Where the sparse one has a depth, the dense one agrees.
        for (s, d) in sparse.iter().zip(&dense) {
            if *s > 0.0 {
                assert_eq!(s, d);
            }
        }
    }
}
