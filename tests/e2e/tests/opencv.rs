//! The project's one camera model against `OpenCV`'s, on the same points and calibration:
//! `Intrinsics::project` after a `RigidTransform` against `cv2.projectPoints`, and
//! `Intrinsics::ray` (the undistortion registration relies on) against
//! `cv2.undistortPoints` (iterated to convergence), each to 1e-3 px. `OpenCV` comes from the
//! Python package's requirements (`opencv-python-headless`).
#![expect(
    clippy::many_single_char_names,
    reason = "camera notation: k, a, b, c, x, y, d"
)]

use std::io::Write as _;
use std::process::{Command, Stdio};

use focusd_core::geometry::{Intrinsics, RigidTransform};
use focusd_test_support::python_interpreter;

const SCRIPT: &str = r"
import json, sys
import numpy as np, cv2
d = json.load(sys.stdin)
K = np.array(d['K'], dtype=np.float64)
dist = np.array(d['dist'], dtype=np.float64)
R = np.array(d['R'], dtype=np.float64)
rvec, _ = cv2.Rodrigues(R)
tvec = np.array(d['t'], dtype=np.float64)
pts = np.array(d['points'], dtype=np.float64).reshape(-1, 1, 3)
proj, _ = cv2.projectPoints(pts, rvec, tvec, K, dist)
pix = np.array(d['pixels'], dtype=np.float64).reshape(-1, 1, 2)
crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
und = cv2.undistortPoints(pix, K, dist, None, None, None, crit)
json.dump({'projected': proj.reshape(-1, 2).tolist(), 'undistorted': und.reshape(-1, 2).tolist()}, sys.stdout)
";

/// A pose with a rotation about every axis and a translation like a webcam's from a Kinect.
fn pose() -> RigidTransform {
    let (a, b, c) = (0.05_f64, -0.08_f64, 0.03_f64);
    let rx = [
        [1.0, 0.0, 0.0],
        [0.0, a.cos(), -a.sin()],
        [0.0, a.sin(), a.cos()],
    ];
    let ry = [
        [b.cos(), 0.0, b.sin()],
        [0.0, 1.0, 0.0],
        [-b.sin(), 0.0, b.cos()],
    ];
    let rz = [
        [c.cos(), -c.sin(), 0.0],
        [c.sin(), c.cos(), 0.0],
        [0.0, 0.0, 1.0],
    ];
    let mul = |p: [[f64; 3]; 3], q: [[f64; 3]; 3]| {
        let mut m = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = (0..3).map(|l| p[i][l] * q[l][j]).sum();
            }
        }
        m
    };
    RigidTransform {
        rotation: mul(rz, mul(ry, rx)),
        translation_m: [0.052, -0.011, 0.018],
    }
}

#[test]
fn projection_and_undistortion_match_opencv_to_a_thousandth_of_a_pixel() {
    let Some(python) = python_interpreter(
        "projection_and_undistortion_match_opencv_to_a_thousandth_of_a_pixel",
        "cv2, numpy",
    ) else {
        return;
    };
    // A Kinect V2-like IR camera's factory distortion with some tangential terms.
    let k = Intrinsics {
        width: 512,
        height: 424,
        fx: 365.5,
        fy: 364.9,
        cx: 256.3,
        cy: 207.4,
        distortion: [0.092, -0.27, 0.0012, -0.0009, 0.095],
    };
    let pose = pose();
    // Points spread over the view, 0.5–4.5 m away, out to the corners.
    let mut points = Vec::new();
    for i in 0..15 {
        for j in 0..12 {
            let x = -0.75 + 1.5 * f64::from(i) / 14.0;
            let y = -0.6 + 1.2 * f64::from(j) / 11.0;
            let z = 0.5 + 4.0 * f64::from((i * 7 + j * 3) % 11) / 10.0;
            points.push([x * z, y * z, z]);
        }
    }
    let pixels: Vec<[f64; 2]> = (0..=16)
        .flat_map(|i| (0..=14).map(move |j| [f64::from(i) * 32.0, f64::from(j) * 30.0]))
        .collect();
    let input = serde_json::json!({
        "K": [[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]],
        "dist": k.distortion,
        "R": pose.rotation,
        "t": pose.translation_m,
        "points": points,
        "pixels": pixels,
    });
    let mut child = Command::new(python)
        .args(["-c", SCRIPT])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(input.to_string().as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let mut worst_proj = 0.0f64;
    for (p, cv) in points.iter().zip(v["projected"].as_array().unwrap()) {
        let (u, w) = k.project(pose.apply(*p)).unwrap();
        let cv = cv.as_array().unwrap();
        let d = (u - cv[0].as_f64().unwrap()).hypot(w - cv[1].as_f64().unwrap());
        worst_proj = worst_proj.max(d);
    }
    let mut worst_ray = 0.0f64;
    for (px, cv) in pixels.iter().zip(v["undistorted"].as_array().unwrap()) {
        let (x, y) = k.ray(px[0], px[1]);
        let cv = cv.as_array().unwrap();
        // In pixels: the normalised difference times the focal length.
        let d = ((x - cv[0].as_f64().unwrap()) * k.fx).hypot((y - cv[1].as_f64().unwrap()) * k.fy);
        worst_ray = worst_ray.max(d);
    }
    println!(
        "against OpenCV: projection worst {worst_proj:.2e} px over {} points, undistortion worst \
         {worst_ray:.2e} px over {} pixels",
        points.len(),
        pixels.len()
    );
    assert!(worst_proj <= 1e-3, "projection differs by {worst_proj} px");
    assert!(worst_ray <= 1e-3, "undistortion differs by {worst_ray} px");
}
