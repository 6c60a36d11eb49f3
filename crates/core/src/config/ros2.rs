//! `[ros2]`: the ROS 2 bridge (`focus-ros2`), which republishes depth maps and obstacle scans
//! as ROS 2 topics over DDS.

use serde::{Deserialize, Serialize};

use super::{invalid, ConfigError, PoseKeys};

/// The highest DDS domain id ROS 2 accepts (`ROS_DOMAIN_ID`): the RTPS port formula runs out
/// of ports above it.
pub const MAX_DOMAIN_ID: u16 = 232;

/// The most `[[ros2.sources]]`: with the stack images, their figures fill the bridge's one
/// statistics message (32 figures).
pub const MAX_SOURCES: usize = 2;

/// The longest method a source may name: `{method}.{figure}` must fit a statistics key
/// (24 bytes).
pub const MAX_SOURCE_METHOD_BYTES: usize = 6;

/// How the bridge's publishers deliver.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Reliability {
    /// Resent until acknowledged: what Nav2's `depthimage_to_laserscan` and most subscribers
    /// ask for (a best-effort publisher never matches a reliable subscriber).
    Reliable,
    /// Sent once: matches every subscriber, a reliable one excepted.
    BestEffort,
}

/// The ROS 2 middleware the bridge speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Middleware {
    /// DDS (RTPS over UDP): the default of ROS 2 Humble and Jazzy.
    Dds,
    /// Zenoh, as `rmw_zenoh` uses it (a build with feature `zenoh`).
    Zenoh,
}

/// What an invalid depth pixel becomes in the `32FC1` image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InvalidDepth {
    /// NaN, the REP 118 convention for "no return".
    Nan,
    /// 0.0, what some older consumers expect.
    Zero,
}

/// What a `LaserScan`'s `intensities` carry (the message's field for device-specific values
/// per range, in the ranges' order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScanIntensities {
    /// How old each band's evidence is, seconds before the scan's stamp (the oldest frame its
    /// nearest depth rests on; 0 where the band has no return): an avoidance loop can trust
    /// a fresh range more than one a sweep old.
    EvidenceAge,
    /// None (an empty array).
    None,
}

/// One depth producer the bridge republishes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct Ros2Source {
    /// The producer's method: the bridge reads `{prefix}/depth/{method}` and
    /// `{prefix}/obstacles/{method}` (`dff` for focus-dff, `onnx` for focus-infer).
    pub method: String,
    /// `sensor_msgs/msg/Image`, `32FC1` metres.
    pub depth_topic: String,
    /// `sensor_msgs/msg/CameraInfo` of the depth image.
    pub camera_info_topic: String,
    /// `sensor_msgs/msg/LaserScan` from the obstacle bands; empty: not published.
    pub scan_topic: String,
    /// What its `intensities` carry.
    pub scan_intensities: ScanIntensities,
    /// `sensor_msgs/msg/Image`, `32FC1` confidence 0–1; empty: not published.
    pub confidence_topic: String,
}

impl Default for Ros2Source {
    fn default() -> Self {
        Self {
            method: "dff".to_owned(),
            depth_topic: "focusd/depth/image".to_owned(),
            camera_info_topic: "focusd/depth/camera_info".to_owned(),
            scan_topic: "focusd/scan".to_owned(),
            scan_intensities: ScanIntensities::EvidenceAge,
            confidence_topic: String::new(),
        }
    }
}

/// A static transform the bridge publishes on `/tf_static`: where the camera's optical frame
/// sits on the robot (`p_parent = R · p_camera + t`), its rotation given as in
/// `[register.webcam-from-kinect]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, rename_all = "kebab-case")]
pub struct StaticTransform {
    /// The robot frame, e.g. `base_link`.
    pub parent_frame: String,
    /// The camera frame's origin in the parent frame, metres.
    pub translation_m: [f64; 3],
    /// Rotation as a unit quaternion `[x, y, z, w]`.
    pub quaternion: Option<[f64; 4]>,
    /// Rotation as `[roll, pitch, yaw]` radians (ROS's fixed-axis convention).
    pub rpy_rad: Option<[f64; 3]>,
}

impl StaticTransform {
    /// The pose, in the form every configured pose shares.
    #[must_use]
    pub fn pose(&self) -> PoseKeys {
        PoseKeys {
            translation_m: self.translation_m,
            quaternion: self.quaternion,
            rpy_rad: self.rpy_rad,
        }
    }
}

/// `[ros2]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields, rename_all = "kebab-case")]
pub struct Ros2Config {
    /// The middleware: `dds`, or `zenoh` for a robot on `rmw_zenoh`.
    pub middleware: Middleware,
    /// ROS 2 domain (the robot's `ROS_DOMAIN_ID`), 0–232.
    pub domain_id: u16,
    /// The ROS 2 node's name.
    pub node_name: String,
    /// The node's namespace; relative topic names resolve under it.
    pub namespace: String,
    /// Delivery of every topic but `/tf_static` (which is always reliable and kept for late
    /// joiners).
    pub reliability: Reliability,
    /// The camera's body frame (x forward, y left, z up): the laser scan's `frame_id`, and
    /// the child of `static-transform`.
    pub frame_id: String,
    /// The camera's optical frame (x right, y down, z forward) at the same origin: the
    /// images' and camera info's `frame_id`. The bridge publishes `frame-id →
    /// optical-frame-id` on `/tf_static`.
    pub optical_frame_id: String,
    /// What an invalid depth pixel becomes.
    pub invalid_depth: InvalidDepth,
    /// The depth producers to republish.
    pub sources: Vec<Ros2Source>,
    /// `sensor_msgs/msg/Image` of each stack's sharpest slice (`rgb8`, or `yuv422_yuy2` for a
    /// YUYV stream) at full resolution; empty: not published (the bridge then does not read
    /// the stacks at all).
    pub image_topic: String,
    /// Its `sensor_msgs/msg/CameraInfo` (the webcam's intrinsics); empty: not published.
    pub image_camera_info_topic: String,
    /// `parent-frame → frame-id` on `/tf_static`; absent: none is published.
    pub static_transform: Option<StaticTransform>,
}

impl Default for Ros2Config {
    fn default() -> Self {
        Self {
            middleware: Middleware::Dds,
            domain_id: 0,
            node_name: "focusd".to_owned(),
            namespace: "/".to_owned(),
            reliability: Reliability::Reliable,
            frame_id: "focusd_camera_link".to_owned(),
            optical_frame_id: "focusd_camera_optical_frame".to_owned(),
            invalid_depth: InvalidDepth::Nan,
            sources: vec![Ros2Source::default()],
            image_topic: String::new(),
            image_camera_info_topic: String::new(),
            static_transform: None,
        }
    }
}

/// Why `name` is not a ROS 2 name made of `/`-separated tokens (letters, digits, `_`; a token
/// starts with a letter or `_`, no `__`), optionally absolute (leading `/`).
fn name_problem(name: &str) -> Option<String> {
    let rel = name.strip_prefix('/').unwrap_or(name);
    if rel.is_empty() {
        return Some("is empty".to_owned());
    }
    for token in rel.split('/') {
        if token.is_empty() {
            return Some("has an empty token (`//` or a trailing `/`)".to_owned());
        }
        if let Some(c) = token
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || *c == '_'))
        {
            return Some(format!("has `{c}`: use letters, digits, `_` and `/`"));
        }
        if token.starts_with(|c: char| c.is_ascii_digit()) {
            return Some(format!("has token `{token}` starting with a digit"));
        }
        if token.contains("__") {
            return Some(format!("has `__` in `{token}` (reserved by ROS 2)"));
        }
    }
    None
}

fn check_name(key: &str, name: &str) -> Result<(), ConfigError> {
    match name_problem(name) {
        Some(p) => invalid(key, format!("`{name}` {p}")),
        None => Ok(()),
    }
}

impl Ros2Config {
    /// Every topic a ROS 2 name, and none used twice.
    fn validate_topics(&self) -> Result<(), ConfigError> {
        let mut topics: Vec<&str> = Vec::new();
        for (i, s) in self.sources.iter().enumerate() {
            let key = |k: &str| format!("ros2.sources[{i}].{k}");
            if s.method.is_empty() || s.method.len() > MAX_SOURCE_METHOD_BYTES {
                return invalid(
                    key("method"),
                    format!(
                        "`{}` must be 1–{MAX_SOURCE_METHOD_BYTES} bytes (it names the source's \
                         statistics), e.g. dff or onnx",
                        s.method
                    ),
                );
            }
            check_name(&key("depth-topic"), &s.depth_topic)?;
            check_name(&key("camera-info-topic"), &s.camera_info_topic)?;
            for (k, t) in [
                ("scan-topic", &s.scan_topic),
                ("confidence-topic", &s.confidence_topic),
            ] {
                if !t.is_empty() {
                    check_name(&key(k), t)?;
                }
            }
            for t in [
                &s.depth_topic,
                &s.camera_info_topic,
                &s.scan_topic,
                &s.confidence_topic,
            ] {
                if t.is_empty() {
                    continue;
                }
                if topics.contains(&t.as_str()) {
                    return invalid(
                        key("topics"),
                        format!("topic `{t}` is used twice; give each message its own topic"),
                    );
                }
                topics.push(t);
            }
        }
        for (key, t) in [
            ("ros2.image-topic", &self.image_topic),
            (
                "ros2.image-camera-info-topic",
                &self.image_camera_info_topic,
            ),
        ] {
            if !t.is_empty() {
                check_name(key, t)?;
                if topics.contains(&t.as_str()) {
                    return invalid(
                        key,
                        format!("topic `{t}` is used twice; give each message its own topic"),
                    );
                }
                topics.push(t);
            }
        }
        if self.image_topic.is_empty() && !self.image_camera_info_topic.is_empty() {
            return invalid(
                "ros2.image-camera-info-topic",
                "is set without ros2.image-topic; set both, or neither",
            );
        }
        Ok(())
    }

    pub(crate) fn validate(&self) -> Result<(), ConfigError> {
        if self.domain_id > MAX_DOMAIN_ID {
            return invalid(
                "ros2.domain-id",
                format!(
                    "is {}; use 0–{MAX_DOMAIN_ID} (the robot's ROS_DOMAIN_ID)",
                    self.domain_id
                ),
            );
        }
        if self.node_name.contains('/') {
            return invalid(
                "ros2.node-name",
                "contains `/`; put the path in ros2.namespace",
            );
        }
        check_name("ros2.node-name", &self.node_name)?;
        if self.namespace != "/" {
            if !self.namespace.starts_with('/') {
                return invalid(
                    "ros2.namespace",
                    format!("`{}` is relative; start it with `/`", self.namespace),
                );
            }
            check_name("ros2.namespace", &self.namespace)?;
        }
        for (key, f) in [
            ("ros2.frame-id", &self.frame_id),
            ("ros2.optical-frame-id", &self.optical_frame_id),
        ] {
            if f.is_empty() || f.contains(char::is_whitespace) {
                return invalid(key, format!("is `{f}`; name the frame, e.g. camera_link"));
            }
        }
        if self.frame_id == self.optical_frame_id {
            return invalid(
                "ros2.optical-frame-id",
                "equals ros2.frame-id; the optical frame is a second frame (x right, y down, z \
                 forward) beside the body frame",
            );
        }
        if self.sources.is_empty() {
            return invalid(
                "ros2.sources",
                "is empty; add one [[ros2.sources]] with method = \"dff\" (or \"onnx\")",
            );
        }
        if self.sources.len() > MAX_SOURCES {
            return invalid(
                "ros2.sources",
                format!(
                    "has {} entries; one bridge republishes at most {MAX_SOURCES} (focus-dff's \
                     and focus-infer's): run a second focus-ros2 with its own config for more",
                    self.sources.len()
                ),
            );
        }
        self.validate_topics()?;
        if let Some(t) = &self.static_transform {
            if t.parent_frame.is_empty() || t.parent_frame == self.frame_id {
                return invalid(
                    "ros2.static-transform.parent-frame",
                    format!(
                        "is `{}`; name the robot frame the camera is mounted on, e.g. base_link",
                        t.parent_frame
                    ),
                );
            }
            t.pose().validate(
                "ros2.static-transform",
                "the camera's offset from the parent frame",
            )?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ros2_names_follow_the_ros_rules() {
        for good in ["scan", "/scan", "focusd/depth/image", "_private", "a1/b_2"] {
            assert_eq!(name_problem(good), None, "{good}");
        }
        for (bad, why) in [
            ("", "empty"),
            ("/", "empty"),
            ("a//b", "empty token"),
            ("a/", "empty token"),
            ("depth-image", "`-`"),
            ("1scan", "digit"),
            ("a/__b", "`__`"),
            ("a b", "` `"),
        ] {
            let p = name_problem(bad).unwrap_or_default();
            assert!(p.contains(why), "{bad}: {p}");
        }
    }
}
