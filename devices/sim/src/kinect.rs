//! The simulated Kinect V2 depth sensor.
//!
//! Depth is the z coordinate in the Kinect's own (IR camera) frame, in the raw, distorted
//! pixel grid (as libfreenect2 delivers it before registration). For a procedural scene
//! each pixel's ray is undistorted, moved into the webcam frame through
//! `webcam_from_kinect` and cast against the same geometry the webcam sees. A pixel is
//! invalid (`0.0`) when its ray hits nothing, when the hit is outside `[min, max]` range,
//! when the surface is seen at more than `max_incidence_deg` from its normal, or when the
//! IR emitter (offset from the IR camera) cannot see the point: the time-of-flight shadow.
//! Where the 2×2 sub-pixel rays of a pixel land on surfaces more than `flying_edge_m` apart
//! the pixel mixes them (their mean): the flying pixels of a time-of-flight camera. Fresh
//! Gaussian noise `σ = noise_base_m + noise_quadratic_per_m · z²` is added to every frame.
//!
//! For RGB-D scenes there is no geometry beyond the webcam's depth map, so the webcam's
//! points are splatted into the Kinect image with a z-buffer instead: pixels the webcam did
//! not see (outside its view, disocclusions) are invalid, and only range limits apply.

use focusd_core::device::{DepthFrame, DepthSensor, DepthSensorError, DepthSensorInfo};
use focusd_core::geometry::{distort, Intrinsics, RigidTransform};
use rand::RngCore;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::camera::build_world;
use crate::clock::Pacer;
use crate::noise::normal_quantiles;
use crate::render::View;
use crate::scene::{dot, Scene};
use crate::{SimError, SimRig};

/// Kinect V2-like IR camera intrinsics at 512×424: `fx = fy = 365.5`, principal point
/// near the centre and the mild barrel distortion typical of factory calibrations.
#[must_use]
pub fn kinect_v2_intrinsics() -> Intrinsics {
    Intrinsics {
        width: 512,
        height: 424,
        fx: 365.5,
        fy: 365.5,
        cx: 256.3,
        cy: 207.4,
        distortion: [0.092, -0.27, 0.0, 0.0, 0.095],
    }
}

/// Parameters of the fake Kinect V2.
#[derive(Debug, Clone, PartialEq)]
pub struct KinectConfig {
    /// IR camera intrinsics and distortion (the frame size comes from here).
    pub intrinsics: Intrinsics,
    /// Nearest valid depth in metres.
    pub min_range_m: f64,
    /// Farthest valid depth in metres.
    pub max_range_m: f64,
    /// Surfaces seen at more than this angle from their normal return nothing (degrees).
    pub max_incidence_deg: f64,
    /// IR emitter position in the Kinect's frame (m); points it cannot see are shadows.
    pub emitter_offset_m: [f64; 3],
    /// Noise: `σ(z) = noise_base_m + noise_quadratic_per_m · z²` (m).
    pub noise_base_m: f64,
    /// See `noise_base_m` (1/m).
    pub noise_quadratic_per_m: f64,
    /// Mix depths across edges (flying pixels).
    pub flying_pixels: bool,
    /// Sub-pixel depth spread (m) above which a pixel counts as straddling an edge.
    pub flying_edge_m: f64,
    /// Frame rate in Hz.
    pub rate_hz: f64,
}

impl Default for KinectConfig {
    fn default() -> Self {
        Self {
            intrinsics: kinect_v2_intrinsics(),
            min_range_m: 0.5,
            max_range_m: 4.5,
            max_incidence_deg: 78.0,
            emitter_offset_m: [0.025, 0.0, 0.0],
            noise_base_m: 0.0008,
            noise_quadratic_per_m: 0.0004,
            flying_pixels: true,
            flying_edge_m: 0.05,
            rate_hz: 30.0,
        }
    }
}

/// Why a Kinect pixel is what it is (noise-free model).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum PixelState {
    Valid,
    Flying,
    NoHit,
    OutOfRange,
    Grazing,
    Shadow,
}

/// Noise-free depth and per-pixel state of a procedural scene.
fn cast_scene(scene: &Scene, cfg: &SimRig) -> (Vec<f32>, Vec<PixelState>) {
    let kc = &cfg.kinect;
    let k = &kc.intrinsics;
    let pose = &cfg.kinect_pose;
    let origin = pose.translation_m;
    let emitter = pose.apply(kc.emitter_offset_m);
    let cos_limit = kc.max_incidence_deg.to_radians().cos();
    let (w, h) = (k.width as usize, k.height as usize);
    let mut depth = vec![0.0f32; w * h];
    let mut state = vec![PixelState::NoHit; w * h];
    let ray = |u: f64, v: f64| {
        let (x, y) = k.ray(u, v);
        pose.rotate([x, y, 1.0])
    };
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let (uf, vf) = (u as f64, v as f64);
            let Some(hit) = scene.cast(origin, ray(uf, vf)) else {
                continue;
            };
            // z in the Kinect frame equals the ray parameter for a direction with z_k = 1.
            let mut z = hit.t;
            let mut st = PixelState::Valid;
            if kc.flying_pixels {
                let subs: Vec<f64> = [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)]
                    .iter()
                    .filter_map(|&(du, dv)| scene.cast(origin, ray(uf + du, vf + dv)).map(|s| s.t))
                    .collect();
                let lo = subs.iter().copied().fold(f64::MAX, f64::min);
                let hi = subs.iter().copied().fold(f64::MIN, f64::max);
                if !subs.is_empty() && hi - lo > kc.flying_edge_m {
                    z = subs.iter().sum::<f64>() / subs.len() as f64;
                    st = PixelState::Flying;
                }
            }
            if z < kc.min_range_m || z > kc.max_range_m {
                st = PixelState::OutOfRange;
            } else if hit.cos_incidence < cos_limit {
                st = PixelState::Grazing;
            } else if scene.occluded(hit.point_m, emitter) {
                st = PixelState::Shadow;
            }
            state[i] = st;
            if matches!(st, PixelState::Valid | PixelState::Flying) {
                depth[i] = z as f32;
            }
        }
    }
    (depth, state)
}

/// Noise-free depth of an RGB-D scene: the webcam's points splatted with a z-buffer.
fn splat_view(
    view: &View,
    truth_m: &[f32],
    webcam: &Intrinsics,
    cfg: &SimRig,
) -> (Vec<f32>, Vec<PixelState>) {
    let kc = &cfg.kinect;
    let k = &kc.intrinsics;
    let kinect_from_webcam = cfg.kinect_pose.inverse();
    let (w, h) = (k.width as usize, k.height as usize);
    let mut zbuf = vec![f64::INFINITY; w * h];
    for y in 0..view.height {
        for x in 0..view.width {
            let d = f64::from(truth_m[y * view.width + x]);
            if d <= 0.0 {
                // A hole in the input: nothing there to measure.
                continue;
            }
            let p = [
                (x as f64 - webcam.cx) / webcam.fx * d,
                (y as f64 - webcam.cy) / webcam.fy * d,
                d,
            ];
            let q = kinect_from_webcam.apply(p);
            if q[2] <= 1e-6 {
                continue;
            }
            let (xd, yd) = distort(&k.distortion, q[0] / q[2], q[1] / q[2]);
            let u = (k.fx * xd + k.cx).round();
            let v = (k.fy * yd + k.cy).round();
            if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                continue;
            }
            let i = v as usize * w + u as usize;
            zbuf[i] = zbuf[i].min(q[2]);
        }
    }
    let mut depth = vec![0.0f32; w * h];
    let mut state = vec![PixelState::NoHit; w * h];
    for i in 0..w * h {
        let z = zbuf[i];
        if z.is_infinite() {
            continue;
        }
        if z < kc.min_range_m || z > kc.max_range_m {
            state[i] = PixelState::OutOfRange;
        } else {
            state[i] = PixelState::Valid;
            depth[i] = z as f32;
        }
    }
    (depth, state)
}

/// A Kinect V2 looking at the same scene as the [`crate::SimCamera`] built from the same
/// config. Implements [`DepthSensor`].
pub struct SimKinect {
    cfg: SimRig,
    depth_m: Vec<f32>,
    state: Vec<PixelState>,
    gauss: Vec<f32>,
    rng: ChaCha8Rng,
    pacer: Pacer,
}

impl std::fmt::Debug for SimKinect {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimKinect")
            .field("seed", &self.cfg.seed)
            .field("intrinsics", &self.cfg.kinect.intrinsics)
            .finish_non_exhaustive()
    }
}

impl SimKinect {
    /// Builds the scene exactly as [`crate::SimCamera::new`] does and precomputes the
    /// noise-free depth.
    ///
    /// # Errors
    /// [`SimError`] for an invalid configuration or unreadable RGB-D input.
    pub fn new(cfg: &SimRig) -> Result<Self, SimError> {
        let kc = &cfg.kinect;
        if !(kc.rate_hz.is_finite() && kc.rate_hz > 0.0) {
            return Err(SimError::InvalidConfig(format!(
                "kinect.rate_hz {} must be a positive number",
                kc.rate_hz
            )));
        }
        if kc.intrinsics.width == 0 || kc.intrinsics.height == 0 {
            return Err(SimError::InvalidConfig(
                "kinect.intrinsics has a zero width or height; use kinect_v2_intrinsics()".into(),
            ));
        }
        let world = build_world(cfg)?;
        let (depth_m, state) = match &world.scene {
            Some(scene) => cast_scene(scene, cfg),
            None => splat_view(&world.view, &world.truth_m, &world.intrinsics, cfg),
        };
        Ok(Self {
            cfg: cfg.clone(),
            depth_m,
            state,
            gauss: normal_quantiles(4096),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x4b1e_c700_0000_0002),
            pacer: Pacer::new(kc.rate_hz, cfg.realtime),
        })
    }

    /// Noise-free depth (m, 0 = invalid) in the Kinect frame, row-major.
    #[must_use]
    pub fn noise_free_depth_m(&self) -> &[f32] {
        &self.depth_m
    }

    /// Which pixels are flying pixels (mixed across a depth edge) in the noise-free model.
    #[must_use]
    pub fn flying_mask(&self) -> Vec<bool> {
        self.state
            .iter()
            .map(|s| *s == PixelState::Flying)
            .collect()
    }

    /// One noisy frame without pacing.
    fn noisy(&mut self) -> Vec<f32> {
        let kc = &self.cfg.kinect;
        let mut out = Vec::with_capacity(self.depth_m.len());
        let mut bits = 0u64;
        let mut left = 0;
        for &z in &self.depth_m {
            if z <= 0.0 {
                out.push(0.0);
                continue;
            }
            if left == 0 {
                bits = self.rng.next_u64();
                left = 5;
            }
            let g = self.gauss[(bits & 4095) as usize];
            bits >>= 12;
            left -= 1;
            let zf = f64::from(z);
            let sigma = kc.noise_base_m + kc.noise_quadratic_per_m * zf * zf;
            out.push((zf + sigma * f64::from(g)).max(1e-3) as f32);
        }
        out
    }
}

impl DepthSensor for SimKinect {
    fn info(&self) -> DepthSensorInfo {
        DepthSensorInfo {
            intrinsics: self.cfg.kinect.intrinsics,
            webcam_from_kinect: Some(self.cfg.kinect_pose),
        }
    }

    fn next_frame(&mut self) -> Result<DepthFrame, DepthSensorError> {
        let slot = self.pacer.next();
        let depth_m = self.noisy();
        let k = &self.cfg.kinect.intrinsics;
        Ok(DepthFrame {
            timestamp_nanos: slot.stamp_nanos,
            // libfreenect2-style device clock: 0.1 ms ticks since the sensor started.
            device_timestamp: (slot.stamp_nanos - self.pacer.start_nanos()) / 100_000,
            width: k.width,
            height: k.height,
            depth_m,
        })
    }
}

/// Back-projects a Kinect pixel with depth `z_m` into the webcam frame (used by tests and
/// by anyone checking registration): undistort, scale by depth, apply `webcam_from_kinect`.
#[must_use]
pub fn kinect_pixel_to_webcam(
    k: &Intrinsics,
    webcam_from_kinect: &RigidTransform,
    u: f64,
    v: f64,
    z_m: f64,
) -> [f64; 3] {
    let (x, y) = k.ray(u, v);
    webcam_from_kinect.apply([x * z_m, y * z_m, z_m])
}

/// Signed distance (m) from `p` to the nearest plane of `scene` that contains it within its
/// bounds (for tests); `f64::INFINITY` when no plane's rectangle is near.
#[must_use]
pub fn distance_to_scene(scene: &Scene, p: [f64; 3]) -> f64 {
    let mut best = f64::INFINITY;
    for plane in &scene.planes {
        let rel = [
            p[0] - plane.centre_m[0],
            p[1] - plane.centre_m[1],
            p[2] - plane.centre_m[2],
        ];
        let d = dot(plane.normal, rel);
        let (u, v) = (dot(plane.axis_u, rel), dot(plane.axis_v, rel));
        let inside = plane
            .half_extent_m
            .is_none_or(|[hu, hv]| u.abs() <= hu + 0.01 && v.abs() <= hv + 0.01);
        if inside && d.abs() < best.abs() {
            best = d;
        }
    }
    best
}

#[cfg(test)]
#[expect(clippy::float_cmp, reason = "invalid pixels are exactly 0.0")]
mod tests {
    use super::*;
    use crate::scene::Plane;
    use crate::texture::{Texture, TextureKind};

    fn quiet_config() -> SimRig {
        let mut cfg = SimRig {
            seed: 21,
            width: 160,
            height: 120,
            realtime: false,
            ..SimRig::default()
        };
        cfg.kinect.noise_base_m = 0.0;
        cfg.kinect.noise_quadratic_per_m = 0.0;
        cfg
    }

    #[test]
    fn back_projected_depth_lands_on_the_scene_and_invalid_pixels_are_where_they_must_be() {
        let cfg = quiet_config();
        let world = build_world(&cfg).unwrap();
        let scene = world.scene.unwrap();
        let (depth, state) = cast_scene(&scene, &cfg);
        let k = cfg.kinect.intrinsics;
        let (w, h) = (k.width as usize, k.height as usize);
        let mut valid = 0;
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let z = f64::from(depth[i]);
                match state[i] {
                    PixelState::Valid => {
                        valid += 1;
                        assert!((cfg.kinect.min_range_m..=cfg.kinect.max_range_m).contains(&z));
                        let p = kinect_pixel_to_webcam(&k, &cfg.kinect_pose, u as f64, v as f64, z);
                        let d = distance_to_scene(&scene, p);
                        assert!(d.abs() < 1e-5, "pixel ({u},{v}) is {d} m off the geometry");
                    }
                    PixelState::Flying => assert!(z > 0.0),
                    _ => assert_eq!(z, 0.0, "invalid pixels are 0"),
                }
            }
        }
        assert!(valid > w * h / 3, "{valid} valid pixels");
        // The doorway shows the far wall at 6 m: beyond range, so invalid.
        let far_wall = state
            .iter()
            .enumerate()
            .filter(|&(i, _)| {
                let (u, v) = ((i % w) as f64, (i / w) as f64);
                let (x, y) = k.ray(u, v);
                scene
                    .cast(cfg.kinect_pose.translation_m, [x, y, 1.0])
                    .is_some_and(|hit| hit.plane == 0)
            })
            .map(|(_, s)| *s)
            .collect::<Vec<_>>();
        assert!(!far_wall.is_empty(), "the doorway is in view");
        // Out of range, except for pixels straddling the doorway's edge whose mixed
        // (flying) depth falls back into range: those are flying, shadowed or grazing.
        assert!(far_wall.iter().all(|s| *s != PixelState::Valid));
        assert!(
            far_wall
                .iter()
                .filter(|s| **s == PixelState::OutOfRange)
                .count()
                * 10
                > far_wall.len() * 9
        );
    }

    #[test]
    fn emitter_shadows_grazing_surfaces_and_flying_pixels() {
        let cfg = quiet_config();
        let k = cfg.kinect.intrinsics;
        let flat = Texture::generate(
            TextureKind::Flat,
            4,
            4,
            true,
            &mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1),
        );
        // Occluder at 1 m covering x > 0 (in the Kinect frame, which is 5 cm below the
        // webcam), a wall at 2 m, and a strip at (-0.5, 0.4, 1.5) turned to about 82° from
        // the line of sight (which is 18.4° off-axis there).
        let ky = cfg.kinect_pose.translation_m[1];
        let mut wall = Plane::oriented([0.0, 0.0, 2.0], 0.0, 0.0, None, 0);
        wall.texture_span_m = [1.0, 1.0];
        let occluder = Plane::oriented([1.0, ky, 1.0], 0.0, 0.0, Some([1.0, 0.3]), 0);
        let grazing = Plane::oriented(
            [-0.5, ky + 0.4, 1.5],
            63.6f64.to_radians(),
            0.0,
            Some([0.2, 0.1]),
            0,
        );
        let scene = Scene {
            planes: vec![wall, occluder, grazing.clone()],
            textures: vec![flat],
        };
        let (depth, state) = cast_scene(&scene, &cfg);
        let w = k.width as usize;
        let v = k.cy.round() as usize; // the row through the principal point
                                       // Emitter is 2.5 cm to the right (+x): the occluder's left edge casts a shadow of
                                       // about b · (Z_wall / Z_occ − 1) = 2.5 cm on the wall, ≈ 4.6 px at 2 m.
        let row: Vec<PixelState> = (0..w).map(|u| state[v * w + u]).collect();
        let edge = (0..w)
            .find(|&u| depth[v * w + u] > 0.0 && depth[v * w + u] < 1.5)
            .unwrap();
        let shadow = row[..edge]
            .iter()
            .filter(|s| **s == PixelState::Shadow)
            .count();
        assert!(
            (3..=7).contains(&shadow),
            "{shadow} shadow pixels left of the occluder"
        );
        assert!(
            row[edge - 12] == PixelState::Valid,
            "the wall beyond the shadow is seen"
        );
        // Flying pixels along the occluder's left edge lie between the two surfaces.
        let flying: Vec<f32> = (0..depth.len())
            .filter(|&i| state[i] == PixelState::Flying)
            .map(|i| depth[i])
            .collect();
        assert!(!flying.is_empty());
        assert!(
            flying.iter().all(|&z| z > 1.0 + 1e-3 && z < 2.0 - 1e-3),
            "{flying:?}"
        );
        // Pixels seeing the strip beyond the incidence limit are invalid, the others not.
        let cos_limit = cfg.kinect.max_incidence_deg.to_radians().cos();
        let mut grazed = 0;
        for (i, s) in state.iter().enumerate() {
            let (u, vv) = ((i % w) as f64, (i / w) as f64);
            let (x, y) = k.ray(u, vv);
            let Some(hit) = scene.cast(cfg.kinect_pose.translation_m, [x, y, 1.0]) else {
                continue;
            };
            if hit.plane == 2 && *s != PixelState::Flying {
                if hit.cos_incidence < cos_limit {
                    grazed += 1;
                    assert_eq!(*s, PixelState::Grazing);
                } else {
                    assert_ne!(*s, PixelState::Grazing);
                }
            }
        }
        assert!(
            grazed > 10,
            "{grazed} pixels see the strip at a grazing angle"
        );
    }

    #[test]
    fn noise_grows_with_distance_and_frames_are_stamped_at_30_hz_ticks() {
        let mut cfg = quiet_config();
        cfg.kinect.noise_base_m = 0.001;
        cfg.kinect.noise_quadratic_per_m = 0.001;
        let mut kinect = SimKinect::new(&cfg).unwrap();
        let a = kinect.next_frame().unwrap();
        let b = kinect.next_frame().unwrap();
        assert!(b.timestamp_nanos > a.timestamp_nanos);
        assert!(b.device_timestamp >= a.device_timestamp);
        let clean = kinect.noise_free_depth_m().to_vec();
        let (mut near, mut far) = (Vec::new(), Vec::new());
        for (i, &z) in clean.iter().enumerate() {
            if z <= 0.0 {
                assert_eq!(a.depth_m[i], 0.0);
                continue;
            }
            let r = f64::from(a.depth_m[i] - z);
            if z < 1.5 {
                near.push((r, f64::from(z)));
            } else if z > 3.0 {
                far.push((r, f64::from(z)));
            }
        }
        let ratio = |v: &[(f64, f64)]| {
            let var = v.iter().map(|(r, _)| r * r).sum::<f64>() / v.len() as f64;
            let model = v
                .iter()
                .map(|(_, z)| (0.001 + 0.001 * z * z).powi(2))
                .sum::<f64>()
                / v.len() as f64;
            (var / model).sqrt()
        };
        assert!(
            near.len() > 1000 && far.len() > 1000,
            "{} {}",
            near.len(),
            far.len()
        );
        assert!((ratio(&near) - 1.0).abs() < 0.1 && (ratio(&far) - 1.0).abs() < 0.1);
        // Same config, same frames.
        let mut again = SimKinect::new(&cfg).unwrap();
        assert_eq!(again.next_frame().unwrap().depth_m, a.depth_m);
    }
}
