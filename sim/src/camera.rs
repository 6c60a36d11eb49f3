//! The simulated focus-sweeping webcam.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

use focusd_proto::device::{Camera, CameraError, CameraInfo, FrameMeta, Intrinsics};
use focusd_proto::optics::LensModel;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::clock::Pacer;
use crate::noise::{to_mean_u16, SensorNoise};
use crate::render::{blur_margin_px, magnify, magnify_nearest, LayeredRenderer, View};
use crate::rgbd::RgbdImage;
use crate::scene::{Scene, FAR_WALL_DEPTH_M, OBJECT_MIN_DEPTH_M};
use crate::{SceneKind, SimConfig, SimError};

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
}

pub(crate) fn build_world(cfg: &SimConfig) -> Result<World, SimError> {
    cfg.validate()?;
    let intrinsics = cfg.webcam_intrinsics();
    let lens = cfg.lens_model();
    match &cfg.scene {
        SceneKind::Planes => {
            let scene = Scene::generate(cfg.seed, &intrinsics);
            let margin = blur_margin_px(&lens, OBJECT_MIN_DEPTH_M, FAR_WALL_DEPTH_M);
            // The same rays as the frame's pixels, `margin` more on every side.
            let mut padded = intrinsics;
            padded.width += 2 * margin as u32;
            padded.height += 2 * margin as u32;
            padded.cx += margin as f64;
            padded.cy += margin as f64;
            let render_view = scene.render_pinhole(&padded);
            let view = render_view.cropped(margin);
            Ok(World {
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
/// per control value (up to [`SimConfig::cache_slices`]), so after one sweep every frame
/// costs only noise and quantisation.
pub struct SimCamera {
    cfg: SimConfig,
    lens: LensModel,
    intrinsics: Intrinsics,
    view: View,
    scene: Option<Scene>,
    renderer: LayeredRenderer,
    gt_depth_m: Vec<f32>,
    cache: HashMap<i32, Arc<Vec<u16>>>,
    cache_order: VecDeque<i32>,
    noise: SensorNoise,
    rng: ChaCha8Rng,
    pacer: Pacer,
    control: i32,
    from_control: i32,
    frames_since_change: u32,
    blend_scratch: Vec<u16>,
    unplugged: bool,
    reopen_failures_left: u32,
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
    pub fn new(cfg: &SimConfig) -> Result<Self, SimError> {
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
            gt_depth_m: world.view.depth_m.clone(),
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
            blend_scratch: Vec::new(),
            unplugged: false,
            reopen_failures_left: 0,
        };
        cam.update_ground_truth();
        Ok(cam)
    }

    /// The configuration this camera was built from.
    #[must_use]
    pub fn config(&self) -> &SimConfig {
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
    /// at full rate). Values beyond [`SimConfig::cache_slices`] evict the oldest.
    pub fn prewarm(&mut self) {
        let r = self.cfg.sweep_control();
        let mut v = r.min;
        while v <= r.max {
            let _ = self.cached(v);
            v += r.step;
        }
    }

    /// One noisy 8-bit exposure at `control` without pacing, settling or state change
    /// (for dataset generation and benchmarks).
    pub fn expose_at(&mut self, control: i32, out: &mut [u8]) {
        let mean = self.cached(control);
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

    fn update_ground_truth(&mut self) {
        let m = self.magnification(f64::from(self.control));
        let k = &self.intrinsics;
        self.gt_depth_m = if (m - 1.0).abs() < 1e-12 {
            self.view.depth_m.clone()
        } else {
            magnify_nearest(
                &self.view.depth_m,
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
                }
            ),
            width: self.cfg.width,
            height: self.cfg.height,
            fps: self.cfg.fps,
            sweep_control: self.cfg.sweep_control(),
            intrinsics: Some(self.intrinsics),
        }
    }

    fn set_sweep_control(&mut self, value: i32) -> Result<i32, CameraError> {
        if self.unplugged {
            return Err(CameraError::Disconnected("simulated unplug".into()));
        }
        let snapped = self.snap(value);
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
        let target = self.cached(self.control);
        let settling =
            self.frames_since_change < self.cfg.settle_frames && self.from_control != self.control;
        if settling {
            let from = self.cached(self.from_control);
            let w = (self.frames_since_change + 1) as f32 / (self.cfg.settle_frames + 1) as f32;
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
        Ok(())
    }

    fn lens_model(&self) -> Option<LensModel> {
        Some(self.lens)
    }

    fn ground_truth_depth_m(&self) -> Option<&[f32]> {
        Some(&self.gt_depth_m)
    }
}
