//! focusd's messages as ROS 2 messages: decisions only, no I/O, so every rule is unit-tested.
//!
//! Conventions (REP 103, 117, 118):
//! * The depth image and its camera info are in the camera's **optical** frame (x right,
//!   y down, z forward); the laser scan is in the camera's **body** frame at the same origin
//!   (x forward, y left, z up), so its angles turn counter-clockwise seen from above.
//! * Depth is `32FC1`, metres along the optical axis. A pixel with no depth is NaN (or 0.0 with
//!   `invalid-depth = "zero"`); a pixel known only to be farther than the sweep's far bound is
//!   `+inf`.
//! * A scan range is the band's nearest depth turned into a distance along the band's centre
//!   ray (`z / cos θ`); a band with no confident depth is `+inf` (no return). The bands are
//!   equal column widths of the image, placed at equal angle steps across its field of view.
//! * Every stamp is the middle of the source sweep on the wall clock.

use focusd_core::clock::RealtimeOffset;
use focusd_core::config::{InvalidDepth, ScanIntensities, StaticTransform};
use focusd_core::depthmap::{is_valid, FARTHER_THAN_BOUND};
use focusd_core::format::SliceFormat;
use focusd_core::luma::luma_row;
use focusd_shm_schema::{CameraIntrinsics, DepthHeader, ObstacleScan, StackView};

use crate::msg::{
    CameraInfo, Header, Image, LaserScan, Quaternion, RegionOfInterest, TfMessage, Time, Transform,
    TransformStamped, Vector3,
};

/// `topic` resolved against the node's `namespace` (absolute, `/`-led): a name starting with
/// `/` is kept, any other is put under the namespace.
#[must_use]
pub fn resolve_topic(namespace: &str, topic: &str) -> String {
    if topic.starts_with('/') {
        topic.to_owned()
    } else {
        format!("{}/{topic}", namespace.trim_end_matches('/'))
    }
}

/// The stamp of every message made from `depth`: the middle of its sweep on the wall clock.
#[must_use]
pub fn stamp(depth: &DepthHeader, clock: &RealtimeOffset) -> Time {
    Time::from_unix_nanos(clock.to_realtime_nanos(depth.captured_nanos()))
}

/// `32FC1` little-endian image of `values` (`width × height`, row-major).
fn float_image(
    header: Header,
    width: u32,
    height: u32,
    values: impl Iterator<Item = f32>,
) -> Image {
    let n = width as usize * height as usize;
    let mut data = Vec::with_capacity(n * 4);
    for v in values.take(n) {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Image {
        header,
        height,
        width,
        encoding: "32FC1".to_owned(),
        is_bigendian: 0,
        step: width * 4,
        data,
    }
}

/// The depth map as a `32FC1` image in metres.
#[must_use]
pub fn depth_image(
    header: Header,
    depth: &DepthHeader,
    depth_m: &[f32],
    confidence: &[f32],
    invalid: InvalidDepth,
) -> Image {
    let none = match invalid {
        InvalidDepth::Nan => f32::NAN,
        InvalidDepth::Zero => 0.0,
    };
    let far_bound = depth.flags & focusd_shm_schema::DEPTH_FLAG_FAR_BOUND != 0;
    let values = depth_m.iter().zip(confidence).map(|(&d, &c)| {
        if is_valid(d) {
            d
        } else if far_bound && c == FARTHER_THAN_BOUND {
            f32::INFINITY
        } else {
            none
        }
    });
    float_image(header, depth.width, depth.height, values)
}

/// The confidence map as a `32FC1` image, 0–1 (a pixel known only to be farther than the
/// far bound has confidence 0: its depth is not measured).
#[must_use]
pub fn confidence_image(header: Header, depth: &DepthHeader, confidence: &[f32]) -> Image {
    let values = confidence.iter().map(|&c| c.clamp(0.0, 1.0));
    float_image(header, depth.width, depth.height, values)
}

/// The camera info of the depth image: its pinhole and plumb-bob distortion; all zero when
/// the depth map carries no intrinsics (`fx = 0`), which ROS reads as "uncalibrated".
#[must_use]
pub fn camera_info(header: Header, depth: &DepthHeader) -> CameraInfo {
    camera_info_of(header, depth.width, depth.height, &depth.intrinsics)
}

/// The camera info of a `width × height` image with intrinsics `k` (all zero when `fx = 0`).
#[must_use]
pub fn camera_info_of(header: Header, width: u32, height: u32, k: &CameraIntrinsics) -> CameraInfo {
    let CameraIntrinsics {
        fx,
        fy,
        cx,
        cy,
        distortion,
        ..
    } = *k;
    let known = fx > 0.0 && fy > 0.0;
    CameraInfo {
        header,
        height,
        width,
        distortion_model: "plumb_bob".to_owned(),
        d: if known {
            distortion.to_vec()
        } else {
            Vec::new()
        },
        k: if known {
            [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
        } else {
            [0.0; 9]
        },
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: if known {
            [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
        } else {
            [0.0; 12]
        },
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}

/// The stamp of a stack's messages: the middle of its sweep on the wall clock.
#[must_use]
pub fn stack_stamp(stack: &StackView<'_>, clock: &RealtimeOffset) -> Time {
    let h = stack.header();
    let mid = focusd_core::clock::sweep_middle_nanos(h.sweep_start_nanos, h.sweep_end_nanos);
    Time::from_unix_nanos(clock.to_realtime_nanos(mid))
}

/// Rows apart that [`sharpest_slice`] samples.
const SHARPNESS_ROW_STEP: usize = 4;

/// The slice in best focus overall: the one whose luma has the most gradient energy (squared
/// differences to the right and downward neighbours, on every fourth row pair).
#[must_use]
pub fn sharpest_slice(stack: &StackView<'_>) -> Option<usize> {
    let h = stack.header();
    let (w, rows) = (h.width as usize, h.height as usize);
    let format = stack.slice_format();
    let bpp = format.bytes_per_pixel();
    let stride = h.row_stride_bytes as usize;
    let (mut upper, mut lower) = (vec![0f32; w], vec![0f32; w]);
    let mut best: Option<(usize, f64)> = None;
    for i in 0..stack.len() {
        let s = stack.slice(i)?;
        let mut energy = 0f64;
        for y in (0..rows.saturating_sub(1)).step_by(SHARPNESS_ROW_STEP) {
            let row = |y: usize| s.get(y * stride..y * stride + w * bpp);
            let (Some(r0), Some(r1)) = (row(y), row(y + 1)) else {
                break;
            };
            luma_row(format, r0, &mut upper);
            luma_row(format, r1, &mut lower);
            for x in 0..w.saturating_sub(1) {
                let dx = upper[x + 1] - upper[x];
                let dy = lower[x] - upper[x];
                energy += f64::from(dx * dx + dy * dy);
            }
        }
        if best.is_none_or(|(_, e)| energy > e) {
            best = Some((i, energy));
        }
    }
    best.map(|(i, _)| i)
}

/// Slice `i` as an image: `rgb8` for RGB24 stacks, `yuv422_yuy2` for YUYV ones (ROS's name
/// for the same bytes), rows packed.
#[must_use]
pub fn slice_image(header: Header, stack: &StackView<'_>, i: usize) -> Option<Image> {
    let h = stack.header();
    let format = stack.slice_format();
    let encoding = match format {
        SliceFormat::Rgb24 => "rgb8",
        SliceFormat::Yuyv => "yuv422_yuy2",
    };
    let data = stack.packed_slice(i)?.into_owned();
    let step = u32::try_from(h.width as usize * format.bytes_per_pixel()).ok()?;
    Some(Image {
        header,
        height: h.height,
        width: h.width,
        encoding: encoding.to_owned(),
        is_bigendian: 0,
        step,
        data,
    })
}

/// Why a scan cannot be a `LaserScan`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ScanSkip {
    /// No bands.
    NoBands,
    /// The depth map had no intrinsics, so the bands have no angles.
    NoAngles,
}

/// The obstacle scan as a `LaserScan` in the camera's body frame (`header.frame_id`), with
/// the range limits of the sweep's in-focus range; `intensities` as `what` says (each band's
/// evidence age counted back from the depth map's capture time, which stamps the scan).
///
/// # Errors
/// [`ScanSkip`] when the scan has no bands or no angles.
pub fn laser_scan(
    header: Header,
    depth: &DepthHeader,
    scan: &ObstacleScan,
    what: ScanIntensities,
) -> Result<LaserScan, ScanSkip> {
    let n = (scan.band_count as usize).min(scan.nearest_m.len());
    if n == 0 {
        return Err(ScanSkip::NoBands);
    }
    let (left, right) = (f64::from(scan.angle_min_rad), f64::from(scan.angle_max_rad));
    if !(left.is_finite() && right.is_finite() && right > left) {
        return Err(ScanSkip::NoAngles);
    }
    #[expect(clippy::cast_precision_loss, reason = "at most 32 bands")]
    let step = (right - left) / n as f64;
    // Optical angle (x right positive) of band i's centre; the body frame's angle is its
    // negative, so ranges run from the rightmost band to the leftmost.
    #[expect(clippy::cast_precision_loss, reason = "at most 32 bands")]
    let centre = |i: usize| left + (i as f64 + 0.5) * step;
    let ranges = (0..n)
        .rev()
        .map(|i| {
            let z = scan.nearest_m[i];
            if is_valid(z) {
                #[expect(clippy::cast_possible_truncation, reason = "metres in f32")]
                let r = (f64::from(z) / centre(i).cos()) as f32;
                r
            } else {
                f32::INFINITY
            }
        })
        .collect();
    let edge_cos = left.abs().max(right.abs()).cos();
    let (range_min, range_max) = match depth.focus_range_m() {
        #[expect(clippy::cast_possible_truncation, reason = "metres in f32")]
        Some((near, far)) => (near, (f64::from(far) / edge_cos) as f32),
        None => (0.0, f32::INFINITY),
    };
    let sweep_nanos = depth
        .sweep_end_nanos
        .saturating_sub(depth.sweep_start_nanos);
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_precision_loss,
        reason = "angles and seconds in f32"
    )]
    Ok(LaserScan {
        header,
        angle_min: (-centre(n - 1)) as f32,
        angle_max: (-centre(0)) as f32,
        angle_increment: step as f32,
        time_increment: 0.0,
        scan_time: sweep_nanos as f32 * 1e-9,
        range_min,
        range_max,
        ranges,
        intensities: match what {
            ScanIntensities::None => Vec::new(),
            ScanIntensities::EvidenceAge => {
                // Signed: the stamp is the sweep's middle, and a rolling stack's newest
                // evidence comes after it.
                let stamp = i128::from(depth.captured_nanos());
                (0..n)
                    .rev()
                    .map(|i| match scan.evidence_nanos[i] {
                        0 => 0.0,
                        e => (stamp - i128::from(e)) as f32 * 1e-9,
                    })
                    .collect()
            }
        },
    })
}

/// The rotation from the camera's body frame (x forward, y left, z up) to its optical frame
/// (x right, y down, z forward): roll −90°, yaw −90°.
pub const OPTICAL_IN_BODY: Quaternion = Quaternion {
    x: -0.5,
    y: 0.5,
    z: -0.5,
    w: 0.5,
};

/// `/tf_static`: `body → optical` always, and `parent → body` when configured.
#[must_use]
pub fn static_transforms(
    stamp: Time,
    body_frame: &str,
    optical_frame: &str,
    mount: Option<&StaticTransform>,
) -> TfMessage {
    let at = |parent: &str, child: &str, transform: Transform| TransformStamped {
        header: Header {
            stamp,
            frame_id: parent.to_owned(),
        },
        child_frame_id: child.to_owned(),
        transform,
    };
    let mut transforms = vec![at(
        body_frame,
        optical_frame,
        Transform {
            translation: Vector3::default(),
            rotation: OPTICAL_IN_BODY,
        },
    )];
    if let Some(m) = mount {
        let [x, y, z, w] = m.pose().quaternion_xyzw();
        let [tx, ty, tz] = m.translation_m;
        transforms.push(at(
            &m.parent_frame,
            body_frame,
            Transform {
                translation: Vector3 {
                    x: tx,
                    y: ty,
                    z: tz,
                },
                rotation: Quaternion { x, y, z, w },
            },
        ));
    }
    TfMessage { transforms }
}

#[cfg(test)]
#[expect(
    clippy::float_cmp,
    clippy::cast_precision_loss,
    reason = "values written exactly are read back exactly"
)]
mod tests {
    use super::*;
    use focusd_shm_schema::{DepthLayout, DEPTH_FLAG_FAR_BOUND};

    fn depth_header(width: u32, height: u32) -> DepthHeader {
        let mut h = DepthHeader::default();
        DepthLayout { width, height }.write_into(&mut h, "dff");
        h
    }

    fn floats(img: &Image) -> Vec<f32> {
        img.data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect()
    }

    #[test]
    fn depth_pixels_keep_metres_and_mark_none_and_farther() {
        let mut h = depth_header(2, 2);
        h.flags = DEPTH_FLAG_FAR_BOUND;
        h.far_bound_m = 4.0;
        let depth = [1.25, 0.0, 0.0, 3.5];
        let conf = [0.9, 0.0, FARTHER_THAN_BOUND, 0.5];
        let img = depth_image(Header::default(), &h, &depth, &conf, InvalidDepth::Nan);
        assert_eq!((img.width, img.height, img.step), (2, 2, 8));
        assert_eq!((img.encoding.as_str(), img.is_bigendian), ("32FC1", 0));
        let v = floats(&img);
        assert_eq!(v[0], 1.25);
        assert!(v[1].is_nan());
        assert_eq!(v[2], f32::INFINITY);
        assert_eq!(v[3], 3.5);
        let img = depth_image(Header::default(), &h, &depth, &conf, InvalidDepth::Zero);
        assert_eq!(floats(&img)[1], 0.0);
        // Without the far-bound flag a farther-marked pixel is just invalid.
        h.flags = 0;
        let img = depth_image(Header::default(), &h, &depth, &conf, InvalidDepth::Nan);
        assert!(floats(&img)[2].is_nan());
        let c = floats(&confidence_image(Header::default(), &h, &conf));
        assert_eq!(c, vec![0.9, 0.0, 0.0, 0.5]);
    }

    #[test]
    fn camera_info_is_the_depth_grids_pinhole() {
        let mut h = depth_header(64, 48);
        h.intrinsics = CameraIntrinsics {
            fx: 60.0,
            fy: 61.0,
            cx: 31.5,
            cy: 23.5,
            distortion: [0.1, -0.01, 0.0, 0.0, 0.001],
            width: 64,
            height: 48,
        };
        let ci = camera_info(Header::default(), &h);
        assert_eq!((ci.width, ci.height), (64, 48));
        assert_eq!(ci.k, [60.0, 0.0, 31.5, 0.0, 61.0, 23.5, 0.0, 0.0, 1.0]);
        assert_eq!(ci.p[..4], [60.0, 0.0, 31.5, 0.0]);
        assert_eq!(ci.d, vec![0.1, -0.01, 0.0, 0.0, 0.001]);
        h.intrinsics = CameraIntrinsics::default();
        let ci = camera_info(Header::default(), &h);
        assert_eq!((ci.k, ci.d.len()), ([0.0; 9], 0));
    }

    #[test]
    fn scan_runs_right_to_left_along_the_rays_within_the_focus_range() {
        let mut h = depth_header(8, 8);
        (h.focus_near_m, h.focus_far_m) = (0.5, 4.0);
        (h.sweep_start_nanos, h.sweep_end_nanos) = (0, 250_000_000);
        let mut s = ObstacleScan {
            band_count: 4,
            angle_min_rad: -0.4,
            angle_max_rad: 0.4,
            ..ObstacleScan::default()
        };
        s.nearest_m[..4].copy_from_slice(&[1.0, 0.0, 2.0, 3.0]);
        let l = laser_scan(Header::default(), &h, &s, ScanIntensities::None).unwrap();
        // Band centres at −0.3, −0.1, 0.1, 0.3 (optical): body angles 0.3 … −0.3.
        assert!((l.angle_min + 0.3).abs() < 1e-6 && (l.angle_max - 0.3).abs() < 1e-6);
        assert!((l.angle_increment - 0.2).abs() < 1e-6);
        let expect = [
            3.0 / 0.3f32.cos(),
            2.0 / 0.1f32.cos(),
            f32::INFINITY,
            1.0 / 0.3f32.cos(),
        ];
        for (r, e) in l.ranges.iter().zip(expect) {
            assert!(
                (r - e).abs() < 1e-5 || (r.is_infinite() && e.is_infinite()),
                "{r} {e}"
            );
        }
        assert_eq!(l.range_min, 0.5);
        assert!((l.range_max - 4.0 / 0.4f32.cos()).abs() < 1e-5);
        assert!((l.scan_time - 0.25).abs() < 1e-6);
        assert!(l.intensities.is_empty());
        // Evidence ages, in the ranges' order, from the sweep's middle (125 ms): band 3 rests
        // on a frame of 25 ms, band 0 on one of 200 ms (after the middle), band 1 on none.
        s.evidence_nanos[..4].copy_from_slice(&[200_000_000, 0, 100_000_000, 25_000_000]);
        let aged = laser_scan(Header::default(), &h, &s, ScanIntensities::EvidenceAge).unwrap();
        assert_eq!(aged.ranges, l.ranges);
        for (a, e) in aged.intensities.iter().zip([0.1, 0.025, 0.0, -0.075]) {
            assert!((a - e).abs() < 1e-6, "{:?}", aged.intensities);
        }
        // The last range is at angle_max: the count agrees with the increment.
        let last = l.angle_min + l.angle_increment * (l.ranges.len() - 1) as f32;
        assert!((last - l.angle_max).abs() < 1e-6);
        // No lens: no limits. No intrinsics: no scan.
        (h.focus_near_m, h.focus_far_m) = (0.0, 0.0);
        let l = laser_scan(Header::default(), &h, &s, ScanIntensities::None).unwrap();
        assert_eq!((l.range_min, l.range_max), (0.0, f32::INFINITY));
        s.angle_max_rad = s.angle_min_rad;
        assert_eq!(
            laser_scan(Header::default(), &h, &s, ScanIntensities::None),
            Err(ScanSkip::NoAngles)
        );
        s.band_count = 0;
        assert_eq!(
            laser_scan(Header::default(), &h, &s, ScanIntensities::None),
            Err(ScanSkip::NoBands)
        );
    }

    #[test]
    fn the_optical_frame_looks_along_the_body_frames_x() {
        // Rotating optical z (forward) by the quaternion gives body x; optical x (right)
        // gives body −y; optical y (down) gives body −z.
        let q = OPTICAL_IN_BODY;
        let pose = focusd_core::config::PoseKeys {
            translation_m: [0.0; 3],
            quaternion: Some([q.x, q.y, q.z, q.w]),
            rpy_rad: None,
        };
        let rotate = |v: [f64; 3]| pose.transform().apply(v);
        let close = |a: [f64; 3], b: [f64; 3]| a.iter().zip(b).all(|(p, q)| (p - q).abs() < 1e-12);
        assert!(close(rotate([0.0, 0.0, 1.0]), [1.0, 0.0, 0.0]));
        assert!(close(rotate([1.0, 0.0, 0.0]), [0.0, -1.0, 0.0]));
        assert!(close(rotate([0.0, 1.0, 0.0]), [0.0, 0.0, -1.0]));
        let tf = static_transforms(Time::default(), "cam", "cam_optical", None);
        assert_eq!(tf.transforms.len(), 1);
        assert_eq!(tf.transforms[0].header.frame_id, "cam");
        assert_eq!(tf.transforms[0].child_frame_id, "cam_optical");
    }

    #[test]
    fn the_sharpest_slice_is_the_one_with_the_most_detail() {
        use focusd_shm_schema::{StackHeader, StackLayout, FOURCC_RGB24};
        let layout = StackLayout {
            slice_count: 3,
            width: 16,
            height: 12,
            row_stride_bytes: 16 * 3,
            pixel_format: FOURCC_RGB24,
            depth_size: None,
            ground_truth: false,
        };
        let mut h = StackHeader::default();
        layout.write_into(&mut h).unwrap();
        (h.sweep_start_nanos, h.sweep_end_nanos) = (1_000, 3_000);
        let len = usize::try_from(layout.payload_len().unwrap()).unwrap();
        let mut words = vec![0u32; len.div_ceil(4)];
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut words);
        let n = 16 * 12 * 3;
        // Slice 0 flat, slice 1 a checkerboard (sharp), slice 2 a gentle ramp (blurred).
        for px in 0..16 * 12 {
            let (x, y) = (px % 16, px / 16);
            let sharp = if (x + y) % 2 == 0 { 220 } else { 30 };
            let ramp = u8::try_from(100 + x * 4).unwrap();
            for c in 0..3 {
                bytes[px * 3 + c] = 128;
                bytes[n + px * 3 + c] = sharp;
                bytes[2 * n + px * 3 + c] = ramp;
            }
        }
        let view = StackView::new(&h, &bytes[..len]).unwrap();
        assert_eq!(sharpest_slice(&view), Some(1));
        let img = slice_image(Header::default(), &view, 1).unwrap();
        assert_eq!(
            (img.encoding.as_str(), img.step, img.data.len()),
            ("rgb8", 48, n)
        );
        assert_eq!(&img.data[..3], &[220, 220, 220]);
        let clock = RealtimeOffset {
            offset_nanos: 10,
            uncertainty_nanos: 0,
            measured_at_nanos: 0,
        };
        assert_eq!(stack_stamp(&view, &clock).unix_nanos(), 2_010);
    }

    #[test]
    fn topics_resolve_under_the_namespace() {
        assert_eq!(resolve_topic("/", "focusd/scan"), "/focusd/scan");
        assert_eq!(resolve_topic("/robot1", "scan"), "/robot1/scan");
        assert_eq!(resolve_topic("/robot1", "/tf_static"), "/tf_static");
    }

    #[test]
    fn stamps_are_the_middle_of_the_sweep_on_the_wall_clock() {
        let mut h = depth_header(1, 1);
        (h.sweep_start_nanos, h.sweep_end_nanos) = (10_000_000_000, 10_200_000_000);
        let clock = RealtimeOffset {
            offset_nanos: 1_700_000_000_000_000_000,
            uncertainty_nanos: 0,
            measured_at_nanos: 0,
        };
        let t = stamp(&h, &clock);
        assert_eq!(t.unix_nanos(), 1_700_000_010_100_000_000);
        assert_eq!((t.sec, t.nanosec), (1_700_000_010, 100_000_000));
        assert_eq!(Time::from_unix_nanos(-5), Time::default());
    }
}
