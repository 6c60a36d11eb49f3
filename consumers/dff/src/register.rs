//! Depth-sensor registration: Kinect depth moved into the webcam's pixel grid, the input of the
//! lens focus calibration.
//!
//! Each depth pixel `(u, v)` with depth `z` is back-projected with the IR intrinsics, **with the
//! plumb-bob distortion undone** (iteratively, like `OpenCV`'s `undistortPoints`; the Kinect's
//! depth image is in its raw, distorted grid), scaled by `z`, moved into the webcam frame with
//! `webcam_from_kinect`, and projected with the webcam intrinsics (their distortion applied
//! forward). The nearest point wins where several land on one webcam pixel (a z-buffer), so a
//! background seen past a foreground edge cannot overwrite it. The registered depth is the
//! webcam-frame `z` (distance along the optical axis, what the thin-lens equation wants).
//!
//! Webcam pixels no depth pixel lands on stay invalid (`0.0`): at a finer webcam resolution
//! than the depth sensor's this leaves holes, which is fine for calibration (every valid pixel
//! is one sample); nothing is interpolated across them.

use focusd_core::device::{Intrinsics, RigidTransform};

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

/// Inverts [`distort`] by fixed-point iteration (converges for the mild distortion of real
/// depth cameras; 20 iterations bring it far below a pixel).
#[must_use]
pub fn undistort(d: &[f64; 5], xd: f64, yd: f64) -> (f64, f64) {
    let [k1, k2, p1, p2, k3] = *d;
    let (mut x, mut y) = (xd, yd);
    for _ in 0..20 {
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        x = (xd - dx) / radial;
        y = (yd - dy) / radial;
    }
    (x, y)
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
    #[error("camera intrinsics have focal lengths fx = {fx}, fy = {fy}; calibrate the camera intrinsics first")]
    Intrinsics {
        /// fx.
        fx: f64,
        /// fy.
        fy: f64,
    },
}

/// Registers depth-sensor images into the webcam grid; caches the undistorted rays of the
/// depth camera between calls with the same intrinsics.
#[derive(Debug, Default)]
pub struct Registration {
    rays_for: Option<Intrinsics>,
    rays: Vec<(f32, f32)>,
}

fn check_intrinsics(k: &Intrinsics) -> Result<(), RegisterError> {
    if k.fx > 0.0 && k.fy > 0.0 && k.fx.is_finite() && k.fy.is_finite() {
        Ok(())
    } else {
        Err(RegisterError::Intrinsics { fx: k.fx, fy: k.fy })
    }
}

impl Registration {
    /// A registration with an empty ray cache.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    fn rays(&mut self, k: &Intrinsics) -> &[(f32, f32)] {
        if self.rays_for.as_ref() != Some(k) {
            self.rays.clear();
            for v in 0..k.height {
                for u in 0..k.width {
                    let (x, y) = undistort(
                        &k.distortion,
                        (f64::from(u) - k.cx) / k.fx,
                        (f64::from(v) - k.cy) / k.fy,
                    );
                    #[expect(
                        clippy::cast_possible_truncation,
                        reason = "normalised coordinates are small"
                    )]
                    self.rays.push((x as f32, y as f32));
                }
            }
            self.rays_for = Some(*k);
        }
        &self.rays
    }

    /// Writes into `out` (the webcam grid of `webcam`, row-major) the depth in metres of the
    /// nearest depth-sensor point landing on each pixel, `0.0` where none does. `depth_m` is the
    /// depth sensor's image (`ir` grid; `0.0` or non-finite is invalid). Returns the number of
    /// webcam pixels that received a depth.
    ///
    /// # Errors
    /// [`RegisterError`] when a size or the intrinsics do not add up.
    pub fn register(
        &mut self,
        depth_m: &[f32],
        ir: &Intrinsics,
        webcam_from_ir: &RigidTransform,
        webcam: &Intrinsics,
        out: &mut [f32],
    ) -> Result<usize, RegisterError> {
        check_intrinsics(ir)?;
        check_intrinsics(webcam)?;
        if depth_m.len() != ir.width as usize * ir.height as usize {
            return Err(RegisterError::DepthSize {
                got: depth_m.len(),
                width: ir.width,
                height: ir.height,
            });
        }
        let (ww, wh) = (webcam.width as usize, webcam.height as usize);
        if out.len() != ww * wh {
            return Err(RegisterError::OutputSize {
                got: out.len(),
                width: webcam.width,
                height: webcam.height,
            });
        }
        out.fill(0.0);
        let rot = webcam_from_ir.rotation;
        let trans = webcam_from_ir.translation_m;
        let webcam_distorted = webcam.distortion.iter().any(|&c| c != 0.0);
        let rays = self.rays(ir);
        let mut filled = 0;
        for (&z_m, &(ray_x, ray_y)) in depth_m.iter().zip(rays) {
            if !(z_m.is_finite() && z_m > 0.0) {
                continue;
            }
            let p_ir = [
                f64::from(ray_x * z_m),
                f64::from(ray_y * z_m),
                f64::from(z_m),
            ];
            let p_web: [f64; 3] = std::array::from_fn(|row| {
                rot[row][0] * p_ir[0] + rot[row][1] * p_ir[1] + rot[row][2] * p_ir[2] + trans[row]
            });
            if p_web[2] <= 1e-6 {
                continue;
            }
            let (mut xn, mut yn) = (p_web[0] / p_web[2], p_web[1] / p_web[2]);
            if webcam_distorted {
                (xn, yn) = distort(&webcam.distortion, xn, yn);
            }
            let (u, v) = (
                (webcam.fx * xn + webcam.cx).round(),
                (webcam.fy * yn + webcam.cy).round(),
            );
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
            if *cell == 0.0 {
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
            width: w,
            height: h,
            fx: f,
            fy: f,
            cx: f64::from(w) / 2.0,
            cy: f64::from(h) / 2.0,
            distortion,
        }
    }

    #[test]
    fn undistort_inverts_distort() {
        let d = [0.092, -0.27, 0.001, -0.002, 0.095];
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.6, 0.45), (0.1, 0.7)] {
            let (xd, yd) = distort(&d, x, y);
            let (xu, yu) = undistort(&d, xd, yd);
            assert!((xu - x).abs() < 1e-9 && (yu - y).abs() < 1e-9, "{x},{y}");
        }
    }

    #[test]
    fn a_shifted_plane_lands_shifted_and_at_its_webcam_depth() {
        // Same camera, sensor 0.1 m behind the webcam along z: points come out 0.1 m nearer.
        let k = cam(40, 30, 50.0, [0.0; 5]);
        let pose = RigidTransform {
            rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            translation_m: [0.0, 0.0, -0.1],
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
        let (xd, yd) = ((60.0 - 32.0) / 60.0, (44.0 - 24.0) / 60.0);
        let (x, y) = undistort(&ir.distortion, xd, yd);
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
}
