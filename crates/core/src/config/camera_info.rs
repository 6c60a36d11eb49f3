//! ROS `camera_info` YAML (as the `camera_calibration` package writes it), read into
//! `[camera.intrinsics]`: `image_width`, `image_height`, `camera_matrix.data` (row-major 3×3),
//! `distortion_model: plumb_bob` and `distortion_coefficients.data` (k1, k2, p1, p2, k3).

use serde::Deserialize;

use crate::geometry::Intrinsics;

#[derive(Deserialize)]
struct Matrix {
    data: Vec<f64>,
}

#[derive(Deserialize)]
struct CameraInfo {
    image_width: u32,
    image_height: u32,
    camera_matrix: Matrix,
    #[serde(default)]
    distortion_model: Option<String>,
    #[serde(default)]
    distortion_coefficients: Option<Matrix>,
}

/// Parses the YAML text; the error is a sentence fragment naming the field.
pub(crate) fn parse(text: &str) -> Result<Intrinsics, String> {
    let info: CameraInfo = serde_yaml_ng::from_str(text)
        .map_err(|e| format!("is not a ROS camera_info YAML file: {e}"))?;
    let m = &info.camera_matrix.data;
    if m.len() != 9 {
        return Err(format!(
            "has a camera_matrix of {} values; a 3×3 matrix has 9",
            m.len()
        ));
    }
    let model = info.distortion_model.as_deref().unwrap_or("plumb_bob");
    if model != "plumb_bob" {
        return Err(format!(
            "uses distortion_model {model:?}; focusd models plumb_bob (k1, k2, p1, p2, k3): \
             recalibrate with that model"
        ));
    }
    let mut distortion = [0.0; 5];
    if let Some(d) = &info.distortion_coefficients {
        if d.data.len() > 5 {
            return Err(format!(
                "has {} distortion coefficients; plumb_bob has 5",
                d.data.len()
            ));
        }
        distortion[..d.data.len()].copy_from_slice(&d.data);
    }
    Ok(Intrinsics {
        width: info.image_width,
        height: info.image_height,
        fx: m[0],
        fy: m[4],
        cx: m[2],
        cy: m[5],
        distortion,
    })
}

#[cfg(test)]
#[expect(
    clippy::float_cmp,
    reason = "decimal literals parse to the very same f64 as the file's text"
)]
mod tests {
    use super::*;

    const ROS_FILE: &str = "\
image_width: 640
image_height: 480
camera_name: webcam
camera_matrix:
  rows: 3
  cols: 3
  data: [615.2, 0.0, 321.4, 0.0, 616.9, 238.7, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.11, -0.23, 0.001, -0.0005, 0.05]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [615.2, 0.0, 321.4, 0.0, 0.0, 616.9, 238.7, 0.0, 0.0, 0.0, 1.0, 0.0]
";

    #[test]
    fn a_ros_calibration_file_gives_the_intrinsics() {
        let k = parse(ROS_FILE).unwrap();
        assert_eq!((k.width, k.height), (640, 480));
        assert_eq!((k.fx, k.fy, k.cx, k.cy), (615.2, 616.9, 321.4, 238.7));
        assert_eq!(k.distortion, [0.11, -0.23, 0.001, -0.0005, 0.05]);
    }

    #[test]
    fn other_models_and_broken_files_are_refused_with_the_reason() {
        let fisheye = ROS_FILE.replace("plumb_bob", "equidistant");
        assert!(parse(&fisheye).unwrap_err().contains("equidistant"));
        assert!(parse("image_width: 640\n")
            .unwrap_err()
            .contains("camera_info"));
        let short = ROS_FILE.replace("615.2, 0.0, 321.4, 0.0, 616.9", "615.2, 0.0, 321.4");
        assert!(parse(&short).unwrap_err().contains('9'));
    }
}
