//! Camera facts for the stack header, resolved once at start: what the configuration says
//! (calibration), else what the device knows, else nothing (and the header says so).

use focusd_core::config::Config;
use focusd_core::device::{CameraInfo, DepthSensorInfo};
use focusd_core::geometry::{Intrinsics, RigidTransform};
use focusd_core::optics::LensModel;

/// Where a fact came from, for the start-up log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// The configuration file (a calibration).
    Config,
    /// The device (exact on the simulator).
    Device,
    /// Derived: pinhole intrinsics from the lens's focal length and pixel pitch.
    Lens,
    /// Not known.
    Unknown,
}

/// The webcam's facts every stack carries.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFacts {
    /// Intrinsics at the capture size.
    pub intrinsics: Option<Intrinsics>,
    /// Where they came from.
    pub intrinsics_origin: Origin,
    /// The lens focus model.
    pub lens: Option<LensModel>,
    /// Where it came from.
    pub lens_origin: Origin,
    /// Focus breathing per control unit (0 = none).
    pub breathing_per_control: f64,
}

/// The depth sensor's facts every stack with depth carries.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthFacts {
    /// The depth camera's intrinsics.
    pub intrinsics: Intrinsics,
    /// `webcam_from_kinect`, when known.
    pub webcam_from_kinect: Option<RigidTransform>,
    /// Where the pose came from.
    pub pose_origin: Origin,
}

/// Resolves the webcam's facts: `[camera.intrinsics]` / `[camera.lens]` /
/// `camera.breathing-per-control` win over the device's; intrinsics fall back to a pinhole
/// from the lens when its pixel pitch is known.
#[must_use]
pub fn camera(cfg: &Config, info: &CameraInfo) -> CameraFacts {
    let c = &cfg.camera;
    let (lens, lens_origin) = match (c.lens, info.lens) {
        (Some(l), _) => (Some(LensModel::from(l)), Origin::Config),
        (None, Some(l)) => (Some(l), Origin::Device),
        (None, None) => (None, Origin::Unknown),
    };
    let configured = c.intrinsics.map(|k| k.scaled_to(info.width, info.height));
    let from_lens = lens.and_then(|l| {
        let f_px = l.lens.focal_length_px();
        (f_px.is_finite() && f_px > 0.0).then(|| Intrinsics::pinhole(info.width, info.height, f_px))
    });
    let (intrinsics, intrinsics_origin) = match (configured, info.intrinsics, from_lens) {
        (Some(k), _, _) => (Some(k), Origin::Config),
        (None, Some(k), _) => (Some(k.scaled_to(info.width, info.height)), Origin::Device),
        (None, None, Some(k)) => (Some(k), Origin::Lens),
        (None, None, None) => (None, Origin::Unknown),
    };
    // 0 in the file means "not calibrated": the device's own value (exact on the simulator).
    let breathing_per_control = if c.breathing_per_control == 0.0 {
        info.breathing_per_control.unwrap_or(0.0)
    } else {
        c.breathing_per_control
    };
    CameraFacts {
        intrinsics,
        intrinsics_origin,
        lens,
        lens_origin,
        breathing_per_control,
    }
}

/// Resolves the depth sensor's facts: `[depth-sensor.pose]` and `[depth-sensor.intrinsics]`
/// win over the device's.
#[must_use]
pub fn depth(cfg: &Config, info: &DepthSensorInfo) -> DepthFacts {
    let d = &cfg.depth_sensor;
    let (webcam_from_kinect, pose_origin) = match (d.pose, info.webcam_from_kinect) {
        (Some(p), _) => (Some(RigidTransform::from(p)), Origin::Config),
        (None, Some(p)) => (Some(p), Origin::Device),
        (None, None) => (None, Origin::Unknown),
    };
    DepthFacts {
        intrinsics: d.intrinsics.unwrap_or(info.intrinsics),
        webcam_from_kinect,
        pose_origin,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use focusd_core::config::{LensConfig, PoseConfig};
    use focusd_core::device::ControlRange;

    fn webcam(intrinsics: Option<Intrinsics>, lens: Option<LensModel>) -> CameraInfo {
        CameraInfo {
            description: "test".into(),
            width: 640,
            height: 480,
            fps: 30.0,
            sweep_control: ControlRange {
                min: 0,
                max: 250,
                step: 5,
                default: 0,
            },
            intrinsics,
            lens,
            breathing_per_control: Some(1e-4),
        }
    }

    #[test]
    fn calibration_in_the_config_wins_over_the_device() {
        let mut cfg = Config::default();
        cfg.camera.intrinsics = Some(Intrinsics {
            width: 1280,
            height: 960,
            fx: 1200.0,
            fy: 1200.0,
            cx: 640.0,
            cy: 480.0,
            distortion: [0.1, 0.0, 0.0, 0.0, 0.0],
        });
        cfg.camera.lens = Some(LensConfig::from(LensModel::c920()));
        cfg.camera.breathing_per_control = 2e-4;
        let f = camera(
            &cfg,
            &webcam(
                Some(Intrinsics::pinhole(640, 480, 500.0)),
                Some(LensModel::dslr()),
            ),
        );
        let k = f.intrinsics.unwrap();
        assert_eq!(
            (k.fx, k.cx, k.width),
            (600.0, 320.0, 640),
            "scaled to the capture size"
        );
        assert_eq!(f.intrinsics_origin, Origin::Config);
        assert_eq!(f.lens.map(|l| l.focus), Some(LensModel::c920().focus));
        assert_eq!(f.lens_origin, Origin::Config);
        assert!((f.breathing_per_control - 2e-4).abs() < 1e-12);
    }

    #[test]
    fn without_calibration_the_device_or_the_lens_gives_the_facts() {
        let cfg = Config::default();
        let f = camera(&cfg, &webcam(None, Some(LensModel::c920())));
        assert_eq!(f.intrinsics_origin, Origin::Lens);
        let k = f.intrinsics.unwrap();
        assert!((k.fx - LensModel::c920().lens.focal_length_px()).abs() < 1e-9);
        assert!((f.breathing_per_control - 1e-4).abs() < 1e-12);
        let none = camera(&cfg, &webcam(None, None));
        assert_eq!((none.intrinsics, none.lens), (None, None));
        assert_eq!(none.lens_origin, Origin::Unknown);
    }

    #[test]
    fn the_depth_sensor_pose_comes_from_the_config_or_stays_unknown() {
        let info = DepthSensorInfo {
            intrinsics: Intrinsics::pinhole(512, 424, 365.0),
            webcam_from_kinect: None,
        };
        let mut cfg = Config::default();
        assert_eq!(depth(&cfg, &info).pose_origin, Origin::Unknown);
        cfg.depth_sensor.pose = Some(PoseConfig {
            rotation: RigidTransform::identity().rotation,
            translation_m: [0.0, 0.05, 0.0],
        });
        let d = depth(&cfg, &info);
        assert_eq!(d.pose_origin, Origin::Config);
        let t = d.webcam_from_kinect.unwrap().translation_m;
        assert!((t[1] - 0.05).abs() < 1e-12 && t[0] == 0.0 && t[2] == 0.0);
    }
}
