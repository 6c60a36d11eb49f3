//! ROS `camera_info` YAML (as the `camera_calibration` package writes it), read into
//! `[camera.intrinsics]`: `image_width`, `image_height`, `camera_matrix.data` (row-major 3×3),
//! `distortion_model: plumb_bob` and `distortion_coefficients.data` (k1, k2, p1, p2, k3).

use std::path::{Path, PathBuf};

use serde::Deserialize;

use super::ConfigError;
use crate::geometry::Intrinsics;

/// Reads the `camera_info` file `file` (relative to `dir`, the config file's directory) that
/// config key `key` names.
pub(crate) fn read(key: &'static str, file: &Path, dir: &Path) -> Result<Intrinsics, ConfigError> {
    let path: PathBuf = if file.is_absolute() {
        file.to_path_buf()
    } else {
        dir.join(file)
    };
    let text = std::fs::read_to_string(&path).map_err(|e| ConfigError::File {
        key,
        path: path.clone(),
        reason: format!("cannot be read: {e}"),
    })?;
    parse(&text).map_err(|reason| ConfigError::File { key, path, reason })
}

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

/// `k` as a ROS `camera_info` YAML file named `camera_name` (what the parser here and ROS's own
/// tools read back): no rectification, the projection matrix from the camera matrix.
#[must_use]
pub fn to_yaml(k: &Intrinsics, camera_name: &str) -> String {
    let d = k.distortion;
    format!(
        "image_width: {w}\nimage_height: {h}\ncamera_name: {name}\ncamera_matrix:\n  rows: 3\n  \
         cols: 3\n  data: [{fx:?}, 0.0, {cx:?}, 0.0, {fy:?}, {cy:?}, 0.0, 0.0, 1.0]\n\
         distortion_model: plumb_bob\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n  \
         data: [{d0:?}, {d1:?}, {d2:?}, {d3:?}, {d4:?}]\nrectification_matrix:\n  rows: 3\n  \
         cols: 3\n  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\nprojection_matrix:\n  \
         rows: 3\n  cols: 4\n  data: [{fx:?}, 0.0, {cx:?}, 0.0, 0.0, {fy:?}, {cy:?}, 0.0, 0.0, \
         0.0, 1.0, 0.0]\n",
        w = k.width,
        h = k.height,
        name = camera_name,
        fx = k.fx,
        fy = k.fy,
        cx = k.cx,
        cy = k.cy,
        d0 = d[0],
        d1 = d[1],
        d2 = d[2],
        d3 = d[3],
        d4 = d[4],
    )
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
    fn what_to_yaml_writes_parse_reads_back_exactly() {
        let k = parse(ROS_FILE).unwrap();
        let text = to_yaml(&k, "webcam");
        assert_eq!(parse(&text).unwrap(), k);
        assert!(text.contains("camera_name: webcam") && text.contains("plumb_bob"));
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
