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
//! the pixel straddles a depth edge: the flying pixels of a time-of-flight camera. In a given
//! frame such a pixel reads the mix of both surfaces (their mean, a depth where nothing is)
//! with probability `flying_flicker`, else the surface its centre sees — real flying pixels
//! come and go from frame to frame with noise and vibration, which is why a per-pixel
//! temporal median removes them and a mean smears them into phantom surfaces. Fresh Gaussian
//! noise `σ = noise_base_m + noise_quadratic_per_m · z²` is added to every frame.
//!
//! Frames carry a libfreenect2-style device clock (`u32` ticks of 0.125 ms from
//! `tick_origin`, wrapping) and sequence number, and the sensor can unplug itself
//! ([`SimRig::kinect_unplug_every_frames`]) like a pulled USB cable.
//!
//! For RGB-D scenes there is no geometry beyond the webcam's depth map, so the webcam's
//! points are splatted into the Kinect image with a z-buffer instead: pixels the webcam did
//! not see (outside its view, disocclusions) are invalid, and only range limits apply.

use focusd_core::depth_sensor::KINECT_TICK_NANOS;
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
    /// Probability that a flying pixel reads the mixed depth in a given frame (else the
    /// surface at its centre).
    pub flying_flicker: f64,
    /// Device clock at the first frame delivered, ticks of 0.125 ms. The default starts one
    /// second before the `u32` counter wraps, so every simulated run crosses the wrap a real
    /// Kinect crosses after ≈ 6.2 days (after a reopen the clock restarts at 0).
    pub tick_origin: u32,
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
            flying_flicker: 0.3,
            tick_origin: u32::MAX - 8_000,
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

/// The noise-free model of every Kinect pixel.
struct Cast {
    /// Depth (m, 0 = invalid); for a flying pixel, the mix of the surfaces it straddles.
    depth_m: Vec<f32>,
    /// For a flying pixel, the surface its centre sees; else equal to `depth_m`.
    surface_m: Vec<f32>,
    state: Vec<PixelState>,
}

/// Noise-free depth and per-pixel state of a procedural scene.
fn cast_scene(scene: &Scene, cfg: &SimRig) -> Cast {
    let kc = &cfg.kinect;
    let k = &kc.intrinsics;
    let pose = &cfg.kinect_pose;
    let origin = pose.translation_m;
    let emitter = pose.apply(kc.emitter_offset_m);
    let cos_limit = kc.max_incidence_deg.to_radians().cos();
    let (w, h) = (k.width as usize, k.height as usize);
    let mut depth = vec![0.0f32; w * h];
    let mut surface = vec![0.0f32; w * h];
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
                surface[i] = if st == PixelState::Flying {
                    hit.t as f32
                } else {
                    z as f32
                };
            }
        }
    }
    Cast {
        depth_m: depth,
        surface_m: surface,
        state,
    }
}

/// Noise-free depth of an RGB-D scene: the webcam's points splatted with a z-buffer.
fn splat_view(view: &View, truth_m: &[f32], webcam: &Intrinsics, cfg: &SimRig) -> Cast {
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
    Cast {
        surface_m: depth.clone(),
        depth_m: depth,
        state,
    }
}

/// A Kinect V2 looking at the same scene as the [`crate::SimCamera`] built from the same
/// config. Implements [`DepthSensor`].
pub struct SimKinect {
    cfg: SimRig,
    depth_m: Vec<f32>,
    surface_m: Vec<f32>,
    state: Vec<PixelState>,
    gauss: Vec<f32>,
    rng: ChaCha8Rng,
    flicker_rng: ChaCha8Rng,
    pacer: Pacer,
    /// Device clock origin of the current session (restarts at reopen).
    tick_origin: u32,
    first_stamp_nanos: Option<u64>,
    sequence: u32,
    unplugged: bool,
    reopen_failures_left: u32,
    frames_until_unplug: u64,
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
        if !(0.0..=1.0).contains(&kc.flying_flicker) {
            return Err(SimError::InvalidConfig(format!(
                "kinect.flying_flicker {} must be a probability in [0, 1]",
                kc.flying_flicker
            )));
        }
        let cast = match &world.scene {
            Some(scene) => cast_scene(scene, cfg),
            None => splat_view(&world.view, &world.truth_m, &world.intrinsics, cfg),
        };
        Ok(Self {
            cfg: cfg.clone(),
            depth_m: cast.depth_m,
            surface_m: cast.surface_m,
            state: cast.state,
            gauss: normal_quantiles(4096),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x4b1e_c700_0000_0002),
            flicker_rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x4b1e_c700_0000_0003),
            pacer: Pacer::new(kc.rate_hz, cfg.realtime),
            tick_origin: kc.tick_origin,
            first_stamp_nanos: None,
            sequence: 0,
            unplugged: false,
            reopen_failures_left: 0,
            frames_until_unplug: cfg.kinect_unplug_every_frames,
        })
    }

    /// Simulates an unplug: [`DepthSensor::next_frame`] fails with
    /// [`DepthSensorError::Disconnected`] until [`DepthSensor::reopen`] succeeds, which it does
    /// after `reopen_failures` failed attempts.
    pub fn unplug(&mut self, reopen_failures: u32) {
        self.unplugged = true;
        self.reopen_failures_left = reopen_failures;
    }

    /// The surface each pixel's centre sees (m, 0 = invalid): equal to
    /// [`Self::noise_free_depth_m`] except at flying pixels, where that holds the mix.
    #[must_use]
    pub fn surface_depth_m(&self) -> &[f32] {
        &self.surface_m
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
        // Flicker draws come from their own stream so the noise of other pixels does not
        // depend on how many flying pixels there are.
        let flicker = (kc.flying_flicker * f64::from(u32::MAX)) as u32;
        for (i, &mixed) in self.depth_m.iter().enumerate() {
            if mixed <= 0.0 {
                out.push(0.0);
                continue;
            }
            let z = if self.state[i] == PixelState::Flying && self.flicker_rng.next_u32() >= flicker
            {
                self.surface_m[i]
            } else {
                mixed
            };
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
        if self.unplugged {
            // Like libfreenect2 after an unplug: nothing arrives. Do not spin.
            std::thread::sleep(std::time::Duration::from_millis(20));
            return Err(DepthSensorError::Disconnected("simulated unplug".into()));
        }
        let every = self.cfg.kinect_unplug_every_frames;
        if every > 0 {
            self.frames_until_unplug = self.frames_until_unplug.saturating_sub(1);
            if self.frames_until_unplug == 0 {
                self.frames_until_unplug = every;
                self.unplug(self.cfg.unplug_reopen_failures);
                return Err(DepthSensorError::Disconnected("simulated unplug".into()));
            }
        }
        let slot = self.pacer.next();
        let depth_m = self.noisy();
        let k = &self.cfg.kinect.intrinsics;
        // The device clock starts with the first frame delivered (after an open, nothing is
        // sent before anyone reads).
        let first = *self.first_stamp_nanos.get_or_insert(slot.stamp_nanos);
        let ticks = (slot.stamp_nanos - first) / KINECT_TICK_NANOS;
        // Slots the reader was too late for are frames the device sent and nobody read: the
        // sequence number skips them, as libfreenect2's does.
        self.sequence = self
            .sequence
            .wrapping_add(u32::try_from(slot.skipped).unwrap_or(u32::MAX));
        let sequence = self.sequence;
        self.sequence = self.sequence.wrapping_add(1);
        Ok(DepthFrame {
            timestamp_nanos: slot.stamp_nanos,
            // The device clock wraps at 2^32 ticks: keep only the low 32 bits, as the device.
            #[expect(clippy::cast_possible_truncation, reason = "the device clock wraps")]
            device_ticks: self.tick_origin.wrapping_add(ticks as u32),
            device_sequence: sequence,
            width: k.width,
            height: k.height,
            depth_m,
        })
    }

    fn reopen(&mut self) -> Result<(), DepthSensorError> {
        if self.reopen_failures_left > 0 {
            self.reopen_failures_left -= 1;
            return Err(DepthSensorError::Disconnected(
                "simulated unplug: device still absent".into(),
            ));
        }
        self.unplugged = false;
        // A reopened device starts its clock and sequence afresh.
        self.pacer = Pacer::new(self.cfg.kinect.rate_hz, self.cfg.realtime);
        self.tick_origin = 0;
        self.first_stamp_nanos = None;
        self.sequence = 0;
        Ok(())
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
        let Cast {
            depth_m: depth,
            state,
            ..
        } = cast_scene(&scene, &cfg);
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
        let Cast {
            depth_m: depth,
            state,
            ..
        } = cast_scene(&scene, &cfg);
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
    fn flying_pixels_flicker_the_device_clock_wraps_and_an_unplug_lasts_until_reopen() {
        let mut cfg = quiet_config();
        cfg.kinect.tick_origin = u32::MAX - 5;
        cfg.unplug_reopen_failures = 1;
        let mut kinect = SimKinect::new(&cfg).unwrap();
        let flying: Vec<usize> = (0..kinect.state.len())
            .filter(|&i| kinect.state[i] == PixelState::Flying && kinect.depth_m[i] > 0.0)
            .collect();
        assert!(flying.len() > 50, "{} flying pixels", flying.len());
        let frames: Vec<DepthFrame> = (0..40).map(|_| kinect.next_frame().unwrap()).collect();
        // Noise-free: a flying pixel reads either its centre's surface or the mix.
        let mut mixed = 0usize;
        for &i in &flying {
            for f in &frames {
                let z = f.depth_m[i];
                if z == kinect.depth_m[i] && z != kinect.surface_m[i] {
                    mixed += 1;
                } else {
                    assert_eq!(z, kinect.surface_m[i]);
                }
            }
        }
        let share = mixed as f64 / (flying.len() * frames.len()) as f64;
        assert!((share - 0.3).abs() < 0.05, "mixed in {share:.3} of frames");
        // 30 Hz at realtime = false still advances the clock by the frame stamps; it wraps.
        assert!(frames
            .windows(2)
            .all(|w| w[1].device_sequence == w[0].device_sequence + 1));
        assert!(
            frames.iter().any(|f| f.device_ticks < 1000),
            "the clock wrapped"
        );
        kinect.unplug(1);
        assert!(matches!(
            kinect.next_frame(),
            Err(DepthSensorError::Disconnected(_))
        ));
        assert!(kinect.reopen().is_err(), "still absent after one try");
        kinect.reopen().unwrap();
        let f = kinect.next_frame().unwrap();
        assert_eq!(
            f.device_sequence, 0,
            "a reopened device restarts its sequence"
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
        assert_eq!(b.device_sequence, a.device_sequence + 1);
        let clean = kinect.noise_free_depth_m().to_vec();
        let (mut near, mut far) = (Vec::new(), Vec::new());
        for (i, &z) in clean.iter().enumerate() {
            if z <= 0.0 {
                assert_eq!(a.depth_m[i], 0.0);
                continue;
            }
            if kinect.state[i] == PixelState::Flying {
                // Flickers between two depths (its own test).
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
