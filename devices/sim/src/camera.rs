//! The simulated focus-sweeping webcam.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

use focusd_core::device::{Camera, CameraError, CameraInfo, FrameMeta};
use focusd_core::geometry::Intrinsics;
use focusd_core::optics::LensModel;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::clock::Pacer;
use crate::moving::Movers;
use crate::noise::{blend_into, to_mean_u16, SensorNoise};
use crate::render::{blur_margin_px, magnify, magnify_nearest, LayeredRenderer, View};
use crate::rgbd::RgbdImage;
use crate::scene::{Scene, FAR_WALL_DEPTH_M, OBJECT_MIN_DEPTH_M};
use crate::{SceneKind, SimError, SimRig};

/// The world both simulated sensors look at: the webcam's all-in-focus view and, for
/// procedural scenes, the geometry itself.
pub(crate) struct World {
    /// Exactly the frame.
    pub(crate) view: View,
    /// The frame plus `margin` pixels on every side, for the renderer.
    pub(crate) render_view: View,
    pub(crate) margin: usize,
    pub(crate) scene: Option<Scene>,
    pub(crate) intrinsics: Intrinsics,
    /// Exact depth of every pixel, metres; 0 where an RGB-D input had none.
    pub(crate) truth_m: Vec<f32>,
}

pub(crate) fn build_world(cfg: &SimRig) -> Result<World, SimError> {
    cfg.validate()?;
    let intrinsics = cfg.webcam_intrinsics();
    let lens = cfg.lens_model();
    match &cfg.scene {
        SceneKind::Planes | SceneKind::Scenario(_) => {
            let (scene, near_m) = match &cfg.scene {
                SceneKind::Scenario(s) => {
                    let near = s.nearest_object_depth_m().unwrap_or(f64::INFINITY);
                    (s.static_scene(&intrinsics), near.min(OBJECT_MIN_DEPTH_M))
                }
                _ => (Scene::generate(cfg.seed, &intrinsics), OBJECT_MIN_DEPTH_M),
            };
            let margin = blur_margin_px(&lens, near_m, FAR_WALL_DEPTH_M);
            // The same rays as the frame's pixels, `margin` more on every side.
            let mut padded = intrinsics;
            padded.width += 2 * margin as u32;
            padded.height += 2 * margin as u32;
            padded.cx += margin as f64;
            padded.cy += margin as f64;
            let render_view = scene.render_pinhole(&padded);
            let view = render_view.cropped(margin);
            Ok(World {
                truth_m: view.depth_m.clone(),
                view,
                render_view,
                margin,
                scene: Some(scene),
                intrinsics,
            })
        }
        SceneKind::Rgbd { rgb, depth, .. } => {
            let img = RgbdImage::load(rgb, depth)?;
            let (w, h) = (img.view.width, img.view.height);
            if (w, h) != (cfg.width as usize, cfg.height as usize)
                || (intrinsics.width as usize, intrinsics.height as usize) != (w, h)
            {
                return Err(SimError::SizeMismatch(format!(
                    "the RGB-D input {} is {w}x{h} but the configuration says {}x{} \
                     (intrinsics {}x{}); set width/height (and intrinsics) to the input's size",
                    rgb.display(),
                    cfg.width,
                    cfg.height,
                    intrinsics.width,
                    intrinsics.height
                )));
            }
            let (near, far) = img.view.depth_range_m();
            let margin = blur_margin_px(&lens, near, far);
            Ok(World {
                truth_m: img.truth_m,
                render_view: img.view.padded(margin),
                view: img.view,
                margin,
                scene: None,
                intrinsics,
            })
        }
    }
}

/// A webcam whose frames are rendered with thin-lens defocus for the commanded focus value.
///
/// Implements [`Camera`]; see the crate docs for the model. Noise-free renderings are cached
/// per control value (up to [`SimRig::cache_slices`]), so after one sweep every frame
/// costs only noise and quantisation.
pub struct SimCamera {
    cfg: SimRig,
    lens: LensModel,
    intrinsics: Intrinsics,
    view: View,
    scene: Option<Scene>,
    renderer: LayeredRenderer,
    /// Exact depth at control min (0 where unknown).
    truth_m: Vec<f32>,
    gt_depth_m: Vec<f32>,
    cache: HashMap<i32, Arc<Vec<u16>>>,
    cache_order: VecDeque<i32>,
    noise: SensorNoise,
    rng: ChaCha8Rng,
    pacer: Pacer,
    control: i32,
    from_control: i32,
    frames_since_change: u32,
    /// `CLOCK_MONOTONIC` when the last `set_sweep_control` returned.
    changed_nanos: u64,
    blend_scratch: Vec<u16>,
    unplugged: bool,
    reopen_failures_left: u32,
    /// Frames left before the next scheduled unplug ([`SimRig::unplug_every_frames`]).
    frames_until_unplug: u64,
    /// A scenario's moving objects, composited per frame.
    moving: Option<Movers>,
    /// Scene time of the last frame, seconds: its index on the frame grid over the frame
    /// rate, counted across reopens.
    scene_time_s: f64,
    /// Frame-grid slots of the streams before the last reopen.
    frames_before_reopen: u64,
    /// The last slot index of the current stream.
    last_slot: Option<u64>,
}

impl std::fmt::Debug for SimCamera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimCamera")
            .field("preset", &self.cfg.preset.name())
            .field("seed", &self.cfg.seed)
            .field("control", &self.control)
            .field("layers", &self.renderer.layer_count())
            .field("cached", &self.cache.len())
            .finish_non_exhaustive()
    }
}

impl SimCamera {
    /// Builds the scene (or loads the RGB-D pair) and the layered renderer.
    ///
    /// # Errors
    /// [`SimError`] for an invalid configuration or unreadable RGB-D input.
    pub fn new(cfg: &SimRig) -> Result<Self, SimError> {
        let world = build_world(cfg)?;
        let lens = cfg.lens_model();
        let renderer = LayeredRenderer::with_margin(
            &world.render_view,
            world.margin,
            &lens,
            cfg.layer_step_px,
        );
        let default = cfg.sweep_control().default;
        let mut cam = Self {
            cfg: cfg.clone(),
            lens,
            intrinsics: world.intrinsics,
            gt_depth_m: world.truth_m.clone(),
            truth_m: world.truth_m,
            view: world.view,
            scene: world.scene,
            renderer,
            cache: HashMap::new(),
            cache_order: VecDeque::new(),
            noise: SensorNoise::new(cfg.read_noise, cfg.shot_noise, cfg.electrons_per_dn),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed ^ 0xca3e_7a00_0000_0001),
            pacer: Pacer::new(cfg.fps, cfg.realtime),
            control: default,
            from_control: default,
            frames_since_change: u32::MAX,
            changed_nanos: 0,
            blend_scratch: Vec::new(),
            unplugged: false,
            reopen_failures_left: 0,
            frames_until_unplug: cfg.unplug_every_frames,
            moving: match &cfg.scene {
                SceneKind::Scenario(sc) if !sc.objects.is_empty() || sc.camera.is_some() => {
                    Some(Movers::new(sc.clone(), world.intrinsics, world.margin))
                }
                _ => None,
            },
            scene_time_s: 0.0,
            frames_before_reopen: 0,
            last_slot: None,
        };
        cam.update_ground_truth();
        Ok(cam)
    }

    /// The configuration this camera was built from.
    #[must_use]
    pub fn config(&self) -> &SimRig {
        &self.cfg
    }

    /// The procedural scene (`None` for RGB-D input).
    #[must_use]
    pub fn scene(&self) -> Option<&Scene> {
        self.scene.as_ref()
    }

    /// The all-in-focus pinhole view (linear radiance and exact depth, no breathing).
    #[must_use]
    pub fn all_in_focus(&self) -> &View {
        &self.view
    }

    /// Exact depth of every pixel at control min (no breathing), metres; 0 where an RGB-D
    /// input had no depth (the all-in-focus view fills those for rendering only).
    #[must_use]
    pub fn truth_depth_m(&self) -> &[f32] {
        &self.truth_m
    }

    /// Webcam intrinsics (at control min when focus breathing is on).
    #[must_use]
    pub fn intrinsics(&self) -> Intrinsics {
        self.intrinsics
    }

    /// Number of depth layers the renderer uses.
    #[must_use]
    pub fn layer_count(&self) -> usize {
        self.renderer.layer_count()
    }

    /// The currently commanded focus value.
    #[must_use]
    pub fn control(&self) -> i32 {
        self.control
    }

    /// Focus breathing per control unit from the lens model's `control_min` (the exact value
    /// of [`SimCamera::magnification`]'s slope).
    #[must_use]
    pub fn breathing_per_control(&self) -> f64 {
        let f = self.lens.focus;
        self.cfg.focus_breathing / f64::from(f.control_max - f.control_min)
    }

    /// Image magnification at `control` relative to control min (focus breathing).
    #[must_use]
    pub fn magnification(&self, control: f64) -> f64 {
        let f = self.lens.focus;
        let t = (control - f64::from(f.control_min)) / f64::from(f.control_max - f.control_min);
        1.0 + self.cfg.focus_breathing * t
    }

    /// Renders the noise-free linear image at any (fractional) focus value, uncached,
    /// including focus breathing.
    #[must_use]
    pub fn render_noise_free(&self, control: f64) -> Vec<[f32; 3]> {
        let img = self.renderer.render(control);
        let m = self.magnification(control);
        if (m - 1.0).abs() < 1e-12 {
            img
        } else {
            let k = &self.intrinsics;
            magnify(&img, self.view.width, self.view.height, k.cx, k.cy, m)
        }
    }

    /// The cached noise-free rendering for `control` (1/256 DN, RGB interleaved).
    fn cached(&mut self, control: i32) -> Arc<Vec<u16>> {
        if let Some(c) = self.cache.get(&control) {
            return Arc::clone(c);
        }
        let img = Arc::new(to_mean_u16(&self.render_noise_free(f64::from(control))));
        while self.cache.len() >= self.cfg.cache_slices.max(1) {
            let Some(old) = self.cache_order.pop_front() else {
                break;
            };
            self.cache.remove(&old);
        }
        self.cache.insert(control, Arc::clone(&img));
        self.cache_order.push_back(control);
        img
    }

    /// Renders every value of the sweep range into the cache now (so the first sweep runs
    /// at full rate). Values beyond [`SimRig::cache_slices`] evict the oldest.
    pub fn prewarm(&mut self) {
        let values = self.every_control();
        self.prewarm_values(&values);
    }

    /// Renders just `values` into the cache (the positions a sweep will visit).
    pub fn prewarm_values(&mut self, values: &[i32]) {
        for &v in values {
            let _ = self.cached(v);
        }
    }

    /// One noisy 8-bit exposure at `control` without pacing, settling or state change
    /// (for dataset generation and benchmarks).
    pub fn expose_at(&mut self, control: i32, out: &mut [u8]) {
        let mean = self.cached(control);
        if self.moving.is_some() {
            self.composite_moving(&mean, control);
            if let Some(mv) = &self.moving {
                self.noise.expose(&mv.target, out, &mut self.rng);
            }
        } else {
            self.noise.expose(&mean, out, &mut self.rng);
        }
    }

    /// Scene time, seconds, of the last frame (0 before the first): a scenario's objects
    /// are where they were at this time.
    #[must_use]
    pub fn scene_time_s(&self) -> f64 {
        self.scene_time_s
    }

    /// Composites the scenario's objects at the current scene time over `background` (the
    /// static scene at `control`) into the movers' target buffer.
    fn composite_moving(&mut self, background: &[u16], control: i32) {
        let mag = self.magnification(f64::from(control));
        let t = self.scene_time_s;
        if let Some(mv) = self.moving.as_mut() {
            mv.composite(&self.renderer, background, f64::from(control), t, mag);
        }
    }

    /// Every value of the sweep control's range, min to max in its steps.
    #[must_use]
    pub fn every_control(&self) -> Vec<i32> {
        let r = self.cfg.sweep_control();
        let step = usize::try_from(r.step.max(1)).unwrap_or(1);
        (r.min..=r.max).step_by(step).collect()
    }

    /// One noisy exposure per control in `controls` ([`Self::expose_at`]), packed slice-major
    /// RGB24: a focal stack laid out as the daemon publishes one.
    #[must_use]
    pub fn expose_stack(&mut self, controls: &[i32]) -> Vec<u8> {
        let frame = self.view.width * self.view.height * 3;
        let mut pixels = vec![0_u8; frame * controls.len()];
        for (slice, &c) in pixels.chunks_exact_mut(frame).zip(controls) {
            self.expose_at(c, slice);
        }
        pixels
    }

    /// One noisy 8-bit exposure of any noise-free linear image (e.g. from
    /// [`Self::render_noise_free`] at a fractional focus value) with this sensor's noise.
    ///
    /// # Panics
    /// When `out` is not three bytes per pixel of `img`.
    pub fn expose_image(&mut self, img: &[[f32; 3]], out: &mut [u8]) {
        assert_eq!(out.len(), img.len() * 3, "out must hold RGB24 of img");
        let mean = to_mean_u16(img);
        self.noise.expose(&mean, out, &mut self.rng);
    }

    /// Simulates an unplug: calls fail with [`CameraError::Disconnected`] until
    /// [`Camera::reopen`] succeeds, which it does after `reopen_failures` failed attempts.
    pub fn unplug(&mut self, reopen_failures: u32) {
        self.unplugged = true;
        self.reopen_failures_left = reopen_failures;
    }

    fn snap(&self, value: i32) -> i32 {
        let r = self.cfg.sweep_control();
        let v = value.clamp(r.min, r.max);
        let k = (f64::from(v - r.min) / f64::from(r.step)).round() as i32;
        let mut s = r.min + k * r.step;
        if s > r.max {
            s -= r.step;
        }
        s
    }

    /// One exposure of a scenario frame: the objects composited over the static scene at
    /// the commanded focus (and at the previous one, blended, while the lens settles), and
    /// the frame's exact depth.
    ///
    /// While the lens settles the static background is the blend of the two cached states,
    /// as for a static scene, and the objects are defocused for the lens position in between
    /// (one composite per frame instead of two).
    fn expose_moving(&mut self, target: &Arc<Vec<u16>>, settling: bool, out: &mut [u8]) {
        let (control, blended) = if settling {
            let w = self.settle_weight();
            let from = self.cached(self.from_control);
            blend_into(&from, target, w, &mut self.blend_scratch);
            let (a, b) = (f64::from(self.from_control), f64::from(self.control));
            (a + f64::from(w) * (b - a), true)
        } else {
            (f64::from(self.control), false)
        };
        let mag = self.magnification(control);
        let truth_mag = self.magnification(f64::from(self.control));
        let t = self.scene_time_s;
        let background: &[u16] = if blended { &self.blend_scratch } else { target };
        let Some(mv) = self.moving.as_mut() else {
            return;
        };
        mv.composite(&self.renderer, background, control, t, mag);
        self.noise.expose(&mv.target, out, &mut self.rng);
        mv.update_truth(&self.gt_depth_m, t, truth_mag);
    }

    /// The new focus state's weight in the frame while the lens settles.
    fn settle_weight(&self) -> f32 {
        (self.frames_since_change + 1) as f32 / (self.cfg.settle_frames + 1) as f32
    }

    fn update_ground_truth(&mut self) {
        let m = self.magnification(f64::from(self.control));
        let k = &self.intrinsics;
        self.gt_depth_m = if (m - 1.0).abs() < 1e-12 {
            self.truth_m.clone()
        } else {
            magnify_nearest(
                &self.truth_m,
                self.view.width,
                self.view.height,
                k.cx,
                k.cy,
                m,
            )
        };
    }
}

impl Camera for SimCamera {
    fn info(&self) -> CameraInfo {
        CameraInfo {
            description: format!(
                "focusd-sim webcam (preset {}, seed {}, {}x{}, {})",
                self.cfg.preset.name(),
                self.cfg.seed,
                self.cfg.width,
                self.cfg.height,
                match self.cfg.scene {
                    SceneKind::Planes => "planes scene",
                    SceneKind::Rgbd { .. } => "RGB-D scene",
                    SceneKind::Scenario(_) => "scenario",
                }
            ),
            width: self.cfg.width,
            height: self.cfg.height,
            fps: self.cfg.fps,
            sweep_control: self.cfg.sweep_control(),
            intrinsics: Some(self.intrinsics),
            lens: Some(self.lens),
            breathing_per_control: Some(self.breathing_per_control()),
        }
    }

    fn set_sweep_control(&mut self, value: i32) -> Result<i32, CameraError> {
        if self.unplugged {
            return Err(CameraError::Disconnected("simulated unplug".into()));
        }
        let snapped = self.snap(value);
        // The simulated lens starts moving at once; frames exposed before now saw the old
        // focus (a realtime reader that fell behind still has some queued).
        self.changed_nanos = focusd_core::clock::monotonic_nanos();
        if snapped != self.control {
            self.from_control = self.control;
            self.control = snapped;
            self.frames_since_change = 0;
            if self.cfg.focus_breathing != 0.0 {
                self.update_ground_truth();
            }
        }
        Ok(snapped)
    }

    fn next_frame(&mut self, out: &mut [u8]) -> Result<FrameMeta, CameraError> {
        if self.unplugged {
            return Err(CameraError::Disconnected("simulated unplug".into()));
        }
        let every = self.cfg.unplug_every_frames;
        if every > 0 {
            self.frames_until_unplug = self.frames_until_unplug.saturating_sub(1);
            if self.frames_until_unplug == 0 {
                self.frames_until_unplug = every;
                self.unplug(self.cfg.unplug_reopen_failures);
                return Err(CameraError::Disconnected("simulated unplug".into()));
            }
        }
        let expected = self.view.width * self.view.height * 3;
        if out.len() != expected {
            return Err(CameraError::Unsupported(format!(
                "frame buffer is {} bytes but {}x{} RGB24 needs {expected}",
                out.len(),
                self.cfg.width,
                self.cfg.height
            )));
        }
        let slot = self.pacer.next();
        if slot.stamp_nanos < self.changed_nanos {
            return Ok(FrameMeta {
                timestamp_nanos: slot.stamp_nanos,
                sequence: slot.index,
                dropped_before: u32::try_from(slot.skipped).unwrap_or(u32::MAX),
                exposure_micros: self.cfg.exposure_micros,
                corrupt: false,
                stale: true,
            });
        }
        let grid = self.frames_before_reopen + slot.index;
        self.last_slot = Some(slot.index);
        self.scene_time_s = grid as f64 / self.cfg.fps;
        let target = self.cached(self.control);
        let settling =
            self.frames_since_change < self.cfg.settle_frames && self.from_control != self.control;
        if self.moving.is_some() {
            self.expose_moving(&target, settling, out);
        } else if settling {
            let from = self.cached(self.from_control);
            let w = self.settle_weight();
            self.noise.expose_blend(
                &from,
                &target,
                w,
                out,
                &mut self.rng,
                &mut self.blend_scratch,
            );
        } else {
            self.noise.expose(&target, out, &mut self.rng);
        }
        self.frames_since_change = self.frames_since_change.saturating_add(1);
        Ok(FrameMeta {
            timestamp_nanos: slot.stamp_nanos,
            sequence: slot.index,
            dropped_before: u32::try_from(slot.skipped).unwrap_or(u32::MAX),
            exposure_micros: self.cfg.exposure_micros,
            corrupt: false,
            stale: false,
        })
    }

    fn reopen(&mut self) -> Result<(), CameraError> {
        if self.reopen_failures_left > 0 {
            self.reopen_failures_left -= 1;
            return Err(CameraError::Disconnected(
                "simulated unplug: device still absent".into(),
            ));
        }
        self.unplugged = false;
        // Streaming starts afresh, as after a real reopen: nothing queued from before. The
        // scene's clock goes on from the old stream's last frame.
        if let Some(last) = self.last_slot.take() {
            self.frames_before_reopen += last + 1;
        }
        self.pacer = Pacer::new(self.cfg.fps, self.cfg.realtime);
        Ok(())
    }

    fn prepare_sweep(&mut self, positions: &[i32]) {
        self.prewarm_values(positions);
    }

    fn ground_truth_depth_m(&self) -> Option<&[f32]> {
        match &self.moving {
            Some(mv) if !mv.truth_m.is_empty() => Some(&mv.truth_m),
            _ => Some(&self.gt_depth_m),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{LensPreset, SimKinect};
    use focusd_core::device::DepthSensor;

    fn small(seed: u64, preset: LensPreset) -> SimRig {
        SimRig {
            seed,
            width: 160,
            height: 120,
            preset,
            realtime: false,
            ..SimRig::default()
        }
    }

    fn frames(cfg: &SimRig, controls: &[i32]) -> Vec<Vec<u8>> {
        let mut cam = SimCamera::new(cfg).unwrap();
        let mut out = Vec::new();
        for &c in controls {
            cam.set_sweep_control(c).unwrap();
            let mut buf = vec![0u8; 160 * 120 * 3];
            cam.next_frame(&mut buf).unwrap();
            out.push(buf);
        }
        out
    }

    #[test]
    fn same_seed_gives_the_same_bytes_and_another_seed_does_not() {
        let controls = [0, 0, 50, 50, 50, 120];
        let a = frames(&small(7, LensPreset::Dslr), &controls);
        let b = frames(&small(7, LensPreset::Dslr), &controls);
        assert_eq!(a, b);
        let c = frames(&small(8, LensPreset::Dslr), &controls);
        assert_ne!(a, c);
        // Fresh noise every frame: two frames of the same settled slice differ.
        assert_ne!(a[3], a[4]);
    }

    #[test]
    fn controls_snap_and_clamp_like_a_c920() {
        let mut cam = SimCamera::new(&small(1, LensPreset::C920)).unwrap();
        let info = cam.info();
        assert_eq!(
            (
                info.sweep_control.min,
                info.sweep_control.max,
                info.sweep_control.step
            ),
            (0, 250, 5)
        );
        assert_eq!(info.sweep_control.default, 0);
        assert!(info.intrinsics.is_some());
        assert_eq!(cam.info().lens, Some(LensPreset::C920.lens_model(160)));
        for (ask, got) in [(7, 5), (8, 10), (2, 0), (-10, 0), (999, 250), (125, 125)] {
            assert_eq!(cam.set_sweep_control(ask).unwrap(), got, "asked {ask}");
        }
        let mut wrong = vec![0u8; 10];
        assert!(matches!(
            cam.next_frame(&mut wrong),
            Err(CameraError::Unsupported(_))
        ));
    }

    #[test]
    fn frames_after_a_focus_change_blend_until_the_lens_settles() {
        let cfg = SimRig {
            read_noise: 0.0,
            shot_noise: false,
            settle_frames: 3,
            ..small(2, LensPreset::Dslr)
        };
        let mut cam = SimCamera::new(&cfg).unwrap();
        let a = cam.cached(0);
        let b = cam.cached(200);
        let mut buf = vec![0u8; 160 * 120 * 3];
        let m0 = cam.next_frame(&mut buf).unwrap();
        let round = |v: f32| ((v / 256.0) + 0.5).floor().clamp(0.0, 255.0) as u8;
        assert!(buf
            .iter()
            .zip(a.iter())
            .all(|(&o, &m)| o == round(f32::from(m))));
        cam.set_sweep_control(200).unwrap();
        for k in 1..=4u32 {
            let meta = cam.next_frame(&mut buf).unwrap();
            assert_eq!(meta.sequence, m0.sequence + u64::from(k));
            assert!(meta.timestamp_nanos > m0.timestamp_nanos);
            let w = (k.min(4) as f32 / 4.0).min(1.0);
            let w = if k == 4 { 1.0 } else { w };
            let mut worst = 0i32;
            for ((&o, &x), &y) in buf.iter().zip(a.iter()).zip(b.iter()) {
                let expect = f32::from(x) + w * (f32::from(y) - f32::from(x));
                worst = worst.max((i32::from(o) - i32::from(round(expect))).abs());
            }
            assert!(worst <= 1, "frame {k} after the change: off by {worst} DN");
        }
        // The blends really are between the states (the slices differ).
        assert!(a
            .iter()
            .zip(b.iter())
            .any(|(&x, &y)| x.abs_diff(y) > 2 * 256));
    }

    #[test]
    fn expose_stack_lays_out_one_exposure_per_control() {
        let mut cam = SimCamera::new(&small(4, LensPreset::Dslr)).unwrap();
        let controls = cam.every_control();
        let r = cam.info().sweep_control;
        assert_eq!(controls.first(), Some(&r.min));
        assert_eq!(controls.last(), Some(&r.max));
        assert!(controls.windows(2).all(|p| p[1] - p[0] == r.step));
        let picked = [controls[0], controls[controls.len() / 2], r.max];
        let stack = cam.expose_stack(&picked);
        let frame = 160 * 120 * 3;
        assert_eq!(stack.len(), 3 * frame);
        // Slice n is an exposure at picked[n]: closer to a fresh exposure at that control
        // (noise only) than to one at any other picked control (different blur).
        let diff = |a: &[u8], b: &[u8]| {
            a.iter()
                .zip(b)
                .map(|(&x, &y)| f64::from(x.abs_diff(y)))
                .sum::<f64>()
                / a.len() as f64
        };
        let fresh: Vec<Vec<u8>> = picked
            .iter()
            .map(|&c| {
                let mut one = vec![0_u8; frame];
                cam.expose_at(c, &mut one);
                one
            })
            .collect();
        for n in 0..picked.len() {
            let slice = &stack[n * frame..(n + 1) * frame];
            let own = diff(slice, &fresh[n]);
            for (m, other) in fresh.iter().enumerate().filter(|&(m, _)| m != n) {
                assert!(own < diff(slice, other), "slice {n}: {own} vs control {m}");
            }
        }
    }

    #[test]
    fn ground_truth_depth_is_exact_and_follows_focus_breathing() {
        let cfg = small(4, LensPreset::Dslr);
        let cam = SimCamera::new(&cfg).unwrap();
        let gt = cam.ground_truth_depth_m().unwrap();
        assert_eq!(gt.len(), 160 * 120);
        let scene = cam.scene().unwrap();
        let k = cam.intrinsics();
        for (x, y) in [(0usize, 0usize), (80, 60), (159, 119), (33, 97)] {
            let dir = [(x as f64 - k.cx) / k.fx, (y as f64 - k.cy) / k.fy, 1.0];
            let hit = scene.cast([0.0; 3], dir).unwrap();
            assert!((f64::from(gt[y * 160 + x]) - hit.point_m[2]).abs() < 1e-6);
        }
        let mut breathing = SimCamera::new(&SimRig {
            focus_breathing: 0.05,
            ..cfg
        })
        .unwrap();
        breathing.set_sweep_control(250).unwrap();
        let gt_b = breathing.ground_truth_depth_m().unwrap().to_vec();
        // Magnified 5 % about the centre: pixel x shows what x' = cx + (x − cx)/1.05 showed.
        let src = |x: f64| (k.cx + (x - k.cx) / 1.05).round() as usize;
        for (x, y) in [(2usize, 3usize), (150, 110), (80, 60)] {
            let (sx, sy) = (
                src(x as f64),
                (k.cy + (y as f64 - k.cy) / 1.05).round() as usize,
            );
            assert_eq!(gt_b[y * 160 + x].to_bits(), gt[sy * 160 + sx].to_bits());
        }
    }

    #[test]
    fn unplug_fails_until_reopen_succeeds() {
        let mut cam = SimCamera::new(&small(1, LensPreset::C920)).unwrap();
        cam.unplug(2);
        let mut buf = vec![0u8; 160 * 120 * 3];
        assert!(matches!(
            cam.next_frame(&mut buf),
            Err(CameraError::Disconnected(_))
        ));
        assert!(cam.reopen().is_err());
        assert!(cam.reopen().is_err());
        cam.reopen().unwrap();
        cam.next_frame(&mut buf).unwrap();
    }

    #[test]
    fn kinect_sees_the_same_scene_as_the_webcam() {
        let mut cfg = small(5, LensPreset::C920);
        cfg.kinect.noise_base_m = 0.0;
        cfg.kinect.noise_quadratic_per_m = 0.0;
        let cam = SimCamera::new(&cfg).unwrap();
        let mut kinect = SimKinect::new(&cfg).unwrap();
        let info = kinect.info();
        let frame = kinect.next_frame().unwrap();
        assert_eq!((frame.width, frame.height), (512, 424));
        let flying = kinect.flying_mask();
        let gt = cam.ground_truth_depth_m().unwrap();
        let k = cam.intrinsics();
        let mut diffs = Vec::new();
        for v in 0..424usize {
            for u in 0..512usize {
                let z = frame.depth_m[v * 512 + u];
                if z == 0.0 || flying[v * 512 + u] {
                    continue;
                }
                let p = crate::kinect_pixel_to_webcam(
                    &info.intrinsics,
                    &info
                        .webcam_from_kinect
                        .expect("the simulator knows its pose"),
                    u as f64,
                    v as f64,
                    f64::from(z),
                );
                let x = (k.fx * p[0] / p[2] + k.cx).round();
                let y = (k.fy * p[1] / p[2] + k.cy).round();
                if x < 0.0 || y < 0.0 || x >= 160.0 || y >= 120.0 {
                    continue;
                }
                diffs.push((f64::from(gt[y as usize * 160 + x as usize]) - p[2]).abs());
            }
        }
        assert!(diffs.len() > 5000, "{} overlapping pixels", diffs.len());
        diffs.sort_by(f64::total_cmp);
        let median = diffs[diffs.len() / 2];
        assert!(
            median < 0.005,
            "median |webcam GT − registered Kinect| = {median} m"
        );
    }

    #[test]
    #[expect(
        clippy::too_many_lines,
        reason = "one end-to-end scenario over both depth formats"
    )]
    fn rgbd_input_renders_like_the_scene_it_came_from() {
        let cfg = SimRig {
            read_noise: 0.0,
            shot_noise: false,
            ..small(6, LensPreset::Dslr)
        };
        let cam = SimCamera::new(&cfg).unwrap();
        let view = cam.all_in_focus();
        let dir = std::env::temp_dir().join(format!("focusd-sim-rgbd-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rgb_path = dir.join("rgb.png");
        let rgb8: Vec<u8> = view
            .rgb
            .iter()
            .flat_map(|p| p.map(|v| (v * 255.0 + 0.5) as u8))
            .collect();
        image::RgbImage::from_raw(160, 120, rgb8)
            .unwrap()
            .save(&rgb_path)
            .unwrap();
        let mm: Vec<u16> = view
            .depth_m
            .iter()
            .map(|&d| (d * 1000.0).round() as u16)
            .collect();
        let depth_png = dir.join("depth.png");
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(160, 120, mm)
            .unwrap()
            .save(&depth_png)
            .unwrap();
        let depth_npy = dir.join("depth.npy");
        let depth = ndarray::Array2::from_shape_vec((120, 160), view.depth_m.clone()).unwrap();
        ndarray_npy::write_npy(&depth_npy, &depth).unwrap();
        for depth in [depth_png, depth_npy] {
            let rgbd_cfg = SimRig {
                scene: SceneKind::Rgbd {
                    rgb: rgb_path.clone(),
                    depth: depth.clone(),
                    intrinsics: None,
                },
                ..cfg.clone()
            };
            let rgbd = SimCamera::new(&rgbd_cfg).unwrap();
            for control in [0.0, 120.0, 250.0] {
                let a = cam.render_noise_free(control);
                let b = rgbd.render_noise_free(control);
                // Away from the borders (where the RGB-D path can only replicate edges).
                let mut worst = 0.0f32;
                for y in 20..100 {
                    for x in 20..140 {
                        for c in 0..3 {
                            worst = worst.max((a[y * 160 + x][c] - b[y * 160 + x][c]).abs());
                        }
                    }
                }
                // With exact (npy) depth the two agree to within the 8-bit quantisation of the
                // input; millimetre depth moves some layer boundaries, which changes a few
                // occlusion-edge pixels (where the slab rule flips between sum and over).
                let mut bad = 0;
                for y in 20..100 {
                    for x in 20..140 {
                        if (0..3).any(|c| (a[y * 160 + x][c] - b[y * 160 + x][c]).abs() > 0.01) {
                            bad += 1;
                        }
                    }
                }
                let is_npy = depth.extension().is_some_and(|e| e == "npy");
                if is_npy {
                    assert!(
                        worst < 0.02,
                        "{}: control {control}: {worst}",
                        depth.display()
                    );
                } else {
                    assert!(
                        bad * 100 < 120 * 80,
                        "{}: control {control}: {bad}",
                        depth.display()
                    );
                }
            }
            // The Kinect splats the webcam's points: where it sees them, depth agrees with
            // the ray-cast Kinect.
            let mut quiet = rgbd_cfg.clone();
            quiet.kinect.noise_base_m = 0.0;
            quiet.kinect.noise_quadratic_per_m = 0.0;
            let splat = SimKinect::new(&quiet).unwrap();
            let mut cast_cfg = cfg.clone();
            cast_cfg.kinect = quiet.kinect.clone();
            let cast = SimKinect::new(&cast_cfg).unwrap();
            let mut diffs: Vec<f32> = splat
                .noise_free_depth_m()
                .iter()
                .zip(cast.noise_free_depth_m())
                .filter(|(a, b)| **a > 0.0 && **b > 0.0)
                .map(|(a, b)| (a - b).abs())
                .collect();
            assert!(diffs.len() > 1000);
            diffs.sort_by(f32::total_cmp);
            assert!(
                diffs[diffs.len() / 2] < 0.002,
                "median {}",
                diffs[diffs.len() / 2]
            );
        }
        let missing = SimRig {
            scene: SceneKind::Rgbd {
                rgb: dir.join("nope.png"),
                depth: dir.join("depth.png"),
                intrinsics: None,
            },
            ..cfg
        };
        let err = SimCamera::new(&missing).unwrap_err().to_string();
        assert!(err.contains("nope.png"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
