//! Conversions between the wire types of `shm-schema` and the working types of `focusd-core`
//! (intrinsics, lens model, rigid transforms), written once for every process.

use focusd_core::device::{Intrinsics, RigidTransform};
use focusd_core::optics::{FocusModel, LensModel, ThinLens};
use focusd_shm_schema::{CameraIntrinsics, Transform};

/// Wire intrinsics from working intrinsics.
#[must_use]
pub fn intrinsics_to_schema(k: &Intrinsics) -> CameraIntrinsics {
    CameraIntrinsics {
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        distortion: k.distortion,
        width: k.width,
        height: k.height,
    }
}

/// Working intrinsics from wire intrinsics.
#[must_use]
pub fn intrinsics_from_schema(k: &CameraIntrinsics) -> Intrinsics {
    Intrinsics {
        width: k.width,
        height: k.height,
        fx: k.fx,
        fy: k.fy,
        cx: k.cx,
        cy: k.cy,
        distortion: k.distortion,
    }
}

/// Wire lens model from the optics lens model.
#[must_use]
pub fn lens_to_schema(m: &LensModel) -> focusd_shm_schema::LensModel {
    focusd_shm_schema::LensModel {
        focal_length_mm: m.lens.focal_length_mm,
        f_number: m.lens.f_number,
        pixel_pitch_um: m.lens.pixel_pitch_um,
        sensor_distance_at_min_mm: m.focus.sensor_distance_at_min_mm,
        sensor_distance_at_max_mm: m.focus.sensor_distance_at_max_mm,
        control_min: m.focus.control_min,
        control_max: m.focus.control_max,
    }
}

/// The optics lens model a stack header carries.
#[must_use]
pub fn lens_from_schema(l: &focusd_shm_schema::LensModel) -> LensModel {
    LensModel {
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

/// Wire transform (row-major 3×3 + t) from a rigid transform.
#[must_use]
pub fn transform_to_schema(t: &RigidTransform) -> Transform {
    let r = &t.rotation;
    Transform {
        rotation: [
            r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
        ],
        translation_m: t.translation_m,
    }
}

/// Rigid transform from a wire transform.
#[must_use]
pub fn transform_from_schema(t: &Transform) -> RigidTransform {
    let r = &t.rotation;
    RigidTransform {
        rotation: [[r[0], r[1], r[2]], [r[3], r[4], r[5]], [r[6], r[7], r[8]]],
        translation_m: t.translation_m,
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
        assert_eq!(transform_from_schema(&transform_to_schema(&t)), t);
        let m = LensModel::dslr();
        assert_eq!(lens_from_schema(&lens_to_schema(&m)), m);
        let k = Intrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 601.0,
            cx: 319.5,
            cy: 239.5,
            distortion: [0.1, -0.2, 0.0, 0.0, 0.01],
        };
        assert_eq!(intrinsics_from_schema(&intrinsics_to_schema(&k)), k);
    }
}
