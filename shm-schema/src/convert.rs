//! Conversions between the wire structs and the working types of `focusd-core`, written once
//! for every process.

use focusd_core::depthmap::ObstacleBands;
use focusd_core::geometry::{Intrinsics, RigidTransform};
use focusd_core::optics::{FocusModel, LensModel, ThinLens};

use crate::{CameraIntrinsics, LensMeta, ObstacleScan, Transform, MAX_BANDS};

impl From<Intrinsics> for CameraIntrinsics {
    fn from(k: Intrinsics) -> Self {
        Self {
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            distortion: k.distortion,
            width: k.width,
            height: k.height,
        }
    }
}

impl From<CameraIntrinsics> for Intrinsics {
    fn from(k: CameraIntrinsics) -> Self {
        Self {
            width: k.width,
            height: k.height,
            fx: k.fx,
            fy: k.fy,
            cx: k.cx,
            cy: k.cy,
            distortion: k.distortion,
        }
    }
}

impl LensMeta {
    /// The wire form of a lens model and its focus breathing per control unit.
    #[must_use]
    pub fn new(m: LensModel, breathing_per_control: f64) -> Self {
        Self {
            focal_length_mm: m.lens.focal_length_mm,
            f_number: m.lens.f_number,
            pixel_pitch_um: m.lens.pixel_pitch_um,
            sensor_distance_at_min_mm: m.focus.sensor_distance_at_min_mm,
            sensor_distance_at_max_mm: m.focus.sensor_distance_at_max_mm,
            control_min: m.focus.control_min,
            control_max: m.focus.control_max,
            breathing_per_control,
        }
    }
}

impl From<LensMeta> for LensModel {
    fn from(l: LensMeta) -> Self {
        Self {
            lens: ThinLens {
                focal_length_mm: l.focal_length_mm,
                f_number: l.f_number,
                pixel_pitch_um: l.pixel_pitch_um,
            },
            focus: FocusModel {
                control_min: l.control_min,
                control_max: l.control_max,
                sensor_distance_at_min_mm: l.sensor_distance_at_min_mm,
                sensor_distance_at_max_mm: l.sensor_distance_at_max_mm,
            },
        }
    }
}

impl From<RigidTransform> for Transform {
    fn from(t: RigidTransform) -> Self {
        let r = &t.rotation;
        Self {
            rotation: [
                r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
            ],
            translation_m: t.translation_m,
        }
    }
}

impl From<Transform> for RigidTransform {
    fn from(t: Transform) -> Self {
        let r = &t.rotation;
        Self {
            rotation: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
            translation_m: t.translation_m,
        }
    }
}

impl ObstacleScan {
    /// The scan message of `bands`, computed from the depth map of stack `source_sequence`
    /// (method and send time are stamped by the publisher).
    #[must_use]
    pub fn from_bands(source_sequence: u64, bands: &ObstacleBands) -> Self {
        let mut scan = Self {
            source_sequence,
            angle_min_rad: bands.angle_min_rad,
            angle_max_rad: bands.angle_max_rad,
            ..Self::default()
        };
        let n = bands.nearest_m.len().min(MAX_BANDS);
        scan.band_count = u32::try_from(n).unwrap_or(0);
        scan.nearest_m[..n].copy_from_slice(&bands.nearest_m[..n]);
        scan.coverage[..n].copy_from_slice(&bands.coverage[..n]);
        let m = bands.evidence_nanos.len().min(n);
        scan.evidence_nanos[..m].copy_from_slice(&bands.evidence_nanos[..m]);
        scan.closer_than_m = bands.closer_than_m;
        scan.closer_mask = bands.closer_mask;
        scan
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_are_exact() {
        let t = RigidTransform {
            rotation: [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
            translation_m: [0.1, 0.05, -0.2],
        };
        assert_eq!(RigidTransform::from(Transform::from(t)), t);
        let m = LensModel::dslr();
        let meta = LensMeta::new(m, 2e-4);
        assert_eq!(LensModel::from(meta), m);
        assert!((meta.breathing_per_control - 2e-4).abs() < f64::EPSILON);
        let k = Intrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 601.0,
            cx: 319.5,
            cy: 239.5,
            distortion: [0.1, -0.2, 0.0, 0.0, 0.01],
        };
        assert_eq!(Intrinsics::from(CameraIntrinsics::from(k)), k);
    }

    #[test]
    fn a_scan_carries_every_band() {
        let bands = ObstacleBands {
            nearest_m: vec![1.0, 0.0, 2.5],
            coverage: vec![0.5, 0.0, 1.0],
            angle_min_rad: -0.5,
            angle_max_rad: 0.5,
            clamped: false,
            nearest_pixel: vec![Some(3), None, Some(9)],
            evidence_nanos: vec![1_000, 0, 2_000],
            closer_mask: 0b001,
            closer_than_m: 1.2,
        };
        let scan = ObstacleScan::from_bands(7, &bands);
        assert!(scan.is_valid());
        assert_eq!((scan.source_sequence, scan.band_count), (7, 3));
        assert_eq!(&scan.nearest_m[..3], &[1.0, 0.0, 2.5]);
        assert_eq!(&scan.coverage[..3], &[0.5, 0.0, 1.0]);
        assert_eq!(&scan.evidence_nanos[..4], &[1_000, 0, 2_000, 0]);
        assert_eq!((scan.closer_mask, scan.closer_than_m), (0b001, 1.2));
    }
}
