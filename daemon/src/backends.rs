//! Opens the configured camera and depth sensor. The simulator is always built; hardware
//! backends left out by a feature fail with "built without feature `…`".

use anyhow::{Context, Result};
use focusd_core::config::{CameraBackend, Config, DepthBackend, SimScene};
use focusd_core::device::{Camera, DepthSensor};
use focusd_sim::{Scenario, SceneKind, SimCamera, SimKinect, SimRig};

use crate::depth::OpenSensor;

/// The simulated rig the `[sim]` and `[camera]` sections describe.
///
/// # Errors
/// When `sim.scenario`'s file cannot be read or is not a valid scenario.
pub fn sim_rig(cfg: &Config) -> Result<SimRig> {
    Ok(SimRig {
        seed: cfg.sim.seed,
        width: cfg.camera.width,
        height: cfg.camera.height,
        preset: cfg.sim.preset,
        fps: cfg.camera.fps,
        realtime: cfg.sim.realtime,
        settle_frames: cfg.sim.lens_settle_frames,
        focus_breathing: cfg.sim.focus_breathing,
        unplug_every_frames: cfg.sim.unplug_every_frames,
        unplug_reopen_failures: cfg.sim.unplug_reopen_failures,
        kinect_unplug_every_frames: cfg.sim.depth_unplug_every_frames,
        scene: sim_scene(cfg)?,
        ..SimRig::default()
    })
}

/// `[sim] scene` (and `[sim.rgbd]`, `sim.scenario`) as the simulator's scene.
fn sim_scene(cfg: &Config) -> Result<SceneKind> {
    if let (SimScene::Scenario, Some(path)) = (&cfg.sim.scene, &cfg.sim.scenario) {
        let s = Scenario::load(path, cfg.sim.seed).context("sim.scenario")?;
        return Ok(SceneKind::Scenario(s));
    }
    Ok(match (&cfg.sim.scene, &cfg.sim.rgbd) {
        (SimScene::Rgbd, Some(r)) => {
            let (w, h) = (cfg.camera.width, cfg.camera.height);
            let f = r
                .fx_px
                .unwrap_or_else(|| cfg.sim.preset.lens_model(w).lens.focal_length_px());
            SceneKind::rgbd(
                r.rgb.clone(),
                r.depth.clone(),
                (w, h),
                f,
                (r.cx_px, r.cy_px),
            )
        }
        _ => SceneKind::Planes,
    })
}

/// The backends this binary was built with.
#[must_use]
pub fn built() -> Vec<&'static str> {
    let mut b = vec!["sim"];
    if cfg!(feature = "v4l2") {
        b.push("v4l2");
    }
    if cfg!(feature = "kinect2") {
        b.push("kinect2");
    }
    b
}

/// Opens the webcam.
///
/// # Errors
/// When the device is missing or lacks a control, or the backend was not built.
pub fn open_camera(cfg: &Config) -> Result<Box<dyn Camera>> {
    match cfg.camera.backend {
        CameraBackend::Sim => Ok(Box::new(
            SimCamera::new(&sim_rig(cfg)?).context("cannot start the simulated webcam")?,
        )),
        CameraBackend::V4l2 => open_v4l2(cfg),
    }
}

/// The V4L2 backend's settings from `[camera]`.
#[cfg(feature = "v4l2")]
fn v4l2_config(cfg: &Config) -> focusd_v4l2::V4l2Config {
    use focusd_core::format::CaptureFormat;
    use focusd_v4l2::{DeviceSelector, ExposureSetting, V4l2Config};
    let c = &cfg.camera;
    let device = if c.serial.is_empty() {
        DeviceSelector::Path(c.device.clone())
    } else {
        DeviceSelector::Serial(c.serial.clone())
    };
    // The configured format first, the others as fallbacks (the error lists what the device
    // offers when none fits).
    let mut pixel_formats = vec![c.pixel_format];
    pixel_formats.extend(
        CaptureFormat::ALL
            .into_iter()
            .filter(|f| *f != c.pixel_format),
    );
    let exposure = match c.exposure_micros {
        // exposure_time_absolute counts 100 µs units.
        Some(us) => ExposureSetting::Fixed(i32::try_from(us.div_ceil(100)).unwrap_or(i32::MAX)),
        None => ExposureSetting::LockCurrent,
    };
    V4l2Config {
        device,
        width_px: c.width,
        height_px: c.height,
        fps: c.fps,
        pixel_formats,
        sweep_control: c.sweep_control.clone(),
        exposure,
        buffers: c.buffers,
        ..V4l2Config::default()
    }
}

#[cfg(feature = "v4l2")]
fn open_v4l2(cfg: &Config) -> Result<Box<dyn Camera>> {
    let cam = focusd_v4l2::V4l2Camera::open(v4l2_config(cfg))
        .with_context(|| format!("cannot open webcam {}", cfg.camera.device.display()))?;
    Ok(Box::new(cam))
}

#[cfg(not(feature = "v4l2"))]
fn open_v4l2(_cfg: &Config) -> Result<Box<dyn Camera>> {
    anyhow::bail!(
        "camera.backend = \"v4l2\" but this focusd was built without feature `v4l2`; rebuild with \
         `cargo build --release -p focusd --features v4l2` (needs libclang-dev) or set \
         camera.backend = \"sim\""
    )
}

/// How to open the depth sensor (on the thread that will own it), or `None` when
/// `[depth-sensor] backend = "none"`. Opening fails when the device is missing or the backend
/// was not built.
#[must_use]
pub fn open_depth(cfg: &Config) -> Option<OpenSensor> {
    match cfg.depth_sensor.backend {
        DepthBackend::None => None,
        DepthBackend::Sim => {
            // The simulated Kinect always paces at its 30 Hz, even when the webcam runs as fast
            // as possible, so it never steals a core from the sweep.
            let rig = sim_rig(cfg);
            Some(Box::new(move || {
                let mut rig = rig?;
                rig.realtime = true;
                let k = SimKinect::new(&rig).context("cannot start the simulated Kinect")?;
                Ok(Box::new(k) as Box<dyn DepthSensor>)
            }))
        }
        DepthBackend::Kinect2 => Some(open_kinect2(cfg)),
    }
}

#[cfg(feature = "kinect2")]
fn open_kinect2(cfg: &Config) -> OpenSensor {
    let k = focusd_kinect2::Kinect2Config::from(&cfg.depth_sensor);
    Box::new(move || {
        let s = focusd_kinect2::Kinect2Sensor::open(k).context("cannot open the Kinect V2")?;
        Ok(Box::new(s) as Box<dyn DepthSensor>)
    })
}

#[cfg(not(feature = "kinect2"))]
fn open_kinect2(_cfg: &Config) -> OpenSensor {
    Box::new(|| {
        anyhow::bail!(
            "depth-sensor.backend = \"kinect2\" but this focusd was built without feature \
             `kinect2`; rebuild with `cargo build --release -p focusd --features kinect2` (needs \
             libfreenect2, see the README) or set depth-sensor.backend = \"sim\" or \"none\""
        )
    })
}
