//! Pure choices made while opening a device: which format, size and frame interval to ask
//! for, and which `/dev/video*` node carries a USB serial number.

use std::fmt::{self, Write as _};
use std::path::{Path, PathBuf};

use focusd_core::format::{fourcc_name, CaptureFormat};

/// A frame interval in seconds, `numerator / denominator`, as V4L2 spells it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interval {
    /// Numerator (seconds).
    pub numerator: u32,
    /// Denominator.
    pub denominator: u32,
}

impl Interval {
    /// Frames per second of this interval (`0.0` for a degenerate interval).
    #[must_use]
    pub fn fps(self) -> f64 {
        if self.numerator == 0 {
            0.0
        } else {
            f64::from(self.denominator) / f64::from(self.numerator)
        }
    }

    /// The interval for a frame rate, in milliseconds-precision fractions, reduced.
    #[must_use]
    pub fn from_fps(fps: f64) -> Self {
        let denominator = (fps * 1000.0).round().clamp(1.0, f64::from(u32::MAX));
        #[expect(
            clippy::cast_possible_truncation,
            clippy::cast_sign_loss,
            reason = "clamped to 1..=u32::MAX just above"
        )]
        let denominator = denominator as u32;
        let g = gcd(1000, denominator);
        Self {
            numerator: 1000 / g,
            denominator: denominator / g,
        }
    }
}

fn gcd(mut a: u32, mut b: u32) -> u32 {
    while b != 0 {
        (a, b) = (b, a % b);
    }
    a.max(1)
}

/// Frame sizes a device offers for one pixel format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SizeRange {
    /// Exactly this size.
    Discrete {
        /// Width in pixels.
        width_px: u32,
        /// Height in pixels.
        height_px: u32,
    },
    /// Any size on this grid (also used for continuous ranges, step 1).
    Stepwise {
        /// Smallest width.
        min_width_px: u32,
        /// Largest width.
        max_width_px: u32,
        /// Width granularity.
        step_width_px: u32,
        /// Smallest height.
        min_height_px: u32,
        /// Largest height.
        max_height_px: u32,
        /// Height granularity.
        step_height_px: u32,
    },
}

impl SizeRange {
    fn contains(&self, width_px: u32, height_px: u32) -> bool {
        match *self {
            Self::Discrete {
                width_px: w,
                height_px: h,
            } => w == width_px && h == height_px,
            Self::Stepwise {
                min_width_px,
                max_width_px,
                step_width_px,
                min_height_px,
                max_height_px,
                step_height_px,
            } => {
                let on_grid = |v: u32, min: u32, max: u32, step: u32| {
                    v >= min && v <= max && (v - min).is_multiple_of(step.max(1))
                };
                on_grid(width_px, min_width_px, max_width_px, step_width_px)
                    && on_grid(height_px, min_height_px, max_height_px, step_height_px)
            }
        }
    }
}

impl fmt::Display for SizeRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Discrete {
                width_px,
                height_px,
            } => write!(f, "{width_px}x{height_px}"),
            Self::Stepwise {
                min_width_px,
                max_width_px,
                step_width_px,
                min_height_px,
                max_height_px,
                step_height_px,
            } => write!(
                f,
                "{min_width_px}x{min_height_px}..{max_width_px}x{max_height_px} step {step_width_px}x{step_height_px}"
            ),
        }
    }
}

/// Frame intervals a device offers for one format and size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum IntervalRange {
    /// Exactly this interval.
    Discrete(Interval),
    /// Any interval between `min` (fastest) and `max` (slowest).
    Stepwise {
        /// Shortest interval (highest rate).
        min: Interval,
        /// Longest interval (lowest rate).
        max: Interval,
    },
}

impl IntervalRange {
    /// The interval to request for `fps`, when this range offers it within 1 %.
    fn matching(self, fps: f64) -> Option<Interval> {
        let close = |offered: f64| (offered - fps).abs() <= fps * 0.01;
        match self {
            Self::Discrete(interval) => close(interval.fps()).then_some(interval),
            Self::Stepwise { min, max } => {
                let (lo, hi) = (max.fps(), min.fps());
                (fps >= lo * 0.99 && fps <= hi * 1.01).then(|| Interval::from_fps(fps))
            }
        }
    }
}

impl fmt::Display for IntervalRange {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Discrete(interval) => write!(f, "{}", interval.fps()),
            Self::Stepwise { min, max } => write!(f, "{}..{}", max.fps(), min.fps()),
        }
    }
}

/// One size of one format, with its rates.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SizeOffer {
    /// The size or size range.
    pub size: SizeRange,
    /// Frame intervals offered at this size (for a stepwise size: at the requested size).
    pub intervals: Vec<IntervalRange>,
}

/// Everything a device offers for one pixel format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FormatOffer {
    /// The V4L2 four-character code.
    pub fourcc: [u8; 4],
    /// The driver's description.
    pub description: String,
    /// Sizes with their rates.
    pub sizes: Vec<SizeOffer>,
}

/// The format the backend will set.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Selection {
    /// Pixel format (and so the converter).
    pub pixel_format: CaptureFormat,
    /// Width in pixels.
    pub width_px: u32,
    /// Height in pixels.
    pub height_px: u32,
    /// Frame interval to set with `VIDIOC_S_PARM`.
    pub interval: Interval,
}

/// Picks the first format of `preferences` that the device offers at exactly
/// `width_px`×`height_px` and `fps` (within 1 %).
///
/// # Errors
/// A sentence stating the request and listing every format × size × rate the device offers.
pub fn select_format(
    offers: &[FormatOffer],
    preferences: &[CaptureFormat],
    width_px: u32,
    height_px: u32,
    fps: f64,
) -> Result<Selection, String> {
    for &pixel_format in preferences {
        let Some(offer) = offers.iter().find(|o| o.fourcc == pixel_format.code()) else {
            continue;
        };
        for size in offer
            .sizes
            .iter()
            .filter(|s| s.size.contains(width_px, height_px))
        {
            if let Some(interval) = size.intervals.iter().find_map(|r| r.matching(fps)) {
                return Ok(Selection {
                    pixel_format,
                    width_px,
                    height_px,
                    interval,
                });
            }
        }
    }
    Err(describe_offers(
        offers,
        preferences,
        &format!("{width_px}x{height_px} at {fps} fps"),
    ))
}

/// The error text: what was asked and everything that is offered.
#[must_use]
pub fn describe_offers(
    offers: &[FormatOffer],
    preferences: &[CaptureFormat],
    asked: &str,
) -> String {
    let wanted: Vec<String> = preferences.iter().map(ToString::to_string).collect();
    let mut text = format!(
        "the device offers none of the formats {} at {asked}; set [camera] width, height, fps or \
         pixel-formats to one of these (format: size @ fps):",
        wanted.join(", ")
    );
    let mut others = Vec::new();
    for offer in offers {
        if CaptureFormat::from_code(offer.fourcc).is_none() {
            others.push(fourcc_name(u32::from_le_bytes(offer.fourcc)));
            continue;
        }
        let _ = write!(
            text,
            "\n  {} ({}):",
            fourcc_name(u32::from_le_bytes(offer.fourcc)),
            offer.description
        );
        for size in &offer.sizes {
            let rates: Vec<String> = size.intervals.iter().map(ToString::to_string).collect();
            let _ = write!(text, " {} @ {};", size.size, rates.join(", "));
        }
    }
    if !others.is_empty() {
        let _ = write!(
            text,
            "\n  also offered, but this backend cannot convert them: {}",
            others.join(", ")
        );
    }
    text
}

/// Video nodes (`video3`, …) under `class_dir` (normally `/sys/class/video4linux`) whose USB
/// device reports `serial`, lowest sysfs `index` (the capture node of a UVC camera) first.
///
/// # Errors
/// When `class_dir` cannot be read.
pub fn nodes_with_serial(class_dir: &Path, serial: &str) -> std::io::Result<Vec<String>> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(class_dir)? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if !name.starts_with("video") {
            continue;
        }
        let Ok(device) = std::fs::canonicalize(entry.path().join("device")) else {
            continue;
        };
        // The interface directory has no serial; its parent (the USB device) does.
        let matches = device.ancestors().take(4).any(|dir| {
            std::fs::read_to_string(dir.join("serial")).is_ok_and(|s| s.trim() == serial)
        });
        if matches {
            let index = std::fs::read_to_string(entry.path().join("index"))
                .ok()
                .and_then(|s| s.trim().parse::<u32>().ok())
                .unwrap_or(u32::MAX);
            let number = name["video".len()..].parse::<u32>().unwrap_or(u32::MAX);
            found.push((index, number, name));
        }
    }
    found.sort();
    Ok(found.into_iter().map(|(_, _, name)| name).collect())
}

/// The serial numbers of every video node under `class_dir`, for the error message when no
/// node matches.
#[must_use]
pub fn all_serials(class_dir: &Path) -> Vec<(String, String)> {
    let Ok(entries) = std::fs::read_dir(class_dir) else {
        return Vec::new();
    };
    let mut out: Vec<(String, String)> = entries
        .filter_map(Result::ok)
        .filter_map(|entry| {
            let name = entry.file_name().to_string_lossy().into_owned();
            let device = std::fs::canonicalize(entry.path().join("device")).ok()?;
            let serial = device
                .ancestors()
                .take(4)
                .find_map(|dir| std::fs::read_to_string(dir.join("serial")).ok())?;
            Some((name, serial.trim().to_owned()))
        })
        .collect();
    out.sort();
    out
}

/// `/dev/` + node name.
#[must_use]
pub fn dev_path(node: &str) -> PathBuf {
    Path::new("/dev").join(node)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn discrete(w: u32, h: u32, fps: &[u32]) -> SizeOffer {
        SizeOffer {
            size: SizeRange::Discrete {
                width_px: w,
                height_px: h,
            },
            intervals: fps
                .iter()
                .map(|&f| {
                    IntervalRange::Discrete(Interval {
                        numerator: 1,
                        denominator: f,
                    })
                })
                .collect(),
        }
    }

    fn offers() -> Vec<FormatOffer> {
        vec![
            FormatOffer {
                fourcc: *b"MJPG",
                description: "Motion-JPEG".into(),
                sizes: vec![discrete(640, 480, &[30, 15]), discrete(1920, 1080, &[30])],
            },
            FormatOffer {
                fourcc: *b"YUYV",
                description: "YUYV 4:2:2".into(),
                sizes: vec![discrete(640, 480, &[30, 15]), discrete(1920, 1080, &[5])],
            },
            FormatOffer {
                fourcc: *b"RGGB",
                description: "Bayer".into(),
                sizes: vec![discrete(640, 480, &[30])],
            },
        ]
    }

    #[test]
    fn preference_order_wins_when_both_formats_fit() {
        let prefs = [CaptureFormat::Yuyv, CaptureFormat::Mjpg];
        let s = select_format(&offers(), &prefs, 640, 480, 30.0).unwrap();
        assert_eq!(s.pixel_format, CaptureFormat::Yuyv);
        assert_eq!(
            s.interval,
            Interval {
                numerator: 1,
                denominator: 30
            }
        );
    }

    #[test]
    fn falls_back_to_the_next_format_that_offers_the_rate() {
        // YUYV offers 1080p only at 5 fps; MJPEG has 30.
        let prefs = [CaptureFormat::Yuyv, CaptureFormat::Mjpg];
        let s = select_format(&offers(), &prefs, 1920, 1080, 30.0).unwrap();
        assert_eq!(s.pixel_format, CaptureFormat::Mjpg);
    }

    #[test]
    fn impossible_request_lists_formats_sizes_and_rates() {
        let prefs = [CaptureFormat::Yuyv, CaptureFormat::Mjpg];
        let err = select_format(&offers(), &prefs, 1280, 720, 60.0).unwrap_err();
        assert!(err.contains("1280x720 at 60 fps"), "{err}");
        assert!(
            err.contains("YUYV (YUYV 4:2:2): 640x480 @ 30, 15; 1920x1080 @ 5;"),
            "{err}"
        );
        assert!(err.contains("MJPG (Motion-JPEG)"), "{err}");
        assert!(err.contains("cannot convert them: RGGB"), "{err}");
    }

    #[test]
    fn stepwise_sizes_and_intervals_accept_points_on_the_grid() {
        let offer = FormatOffer {
            fourcc: *b"GREY",
            description: "Grey".into(),
            sizes: vec![SizeOffer {
                size: SizeRange::Stepwise {
                    min_width_px: 16,
                    max_width_px: 1920,
                    step_width_px: 16,
                    min_height_px: 16,
                    max_height_px: 1080,
                    step_height_px: 8,
                },
                intervals: vec![IntervalRange::Stepwise {
                    min: Interval {
                        numerator: 1,
                        denominator: 60,
                    },
                    max: Interval {
                        numerator: 1,
                        denominator: 1,
                    },
                }],
            }],
        };
        let prefs = [CaptureFormat::Grey];
        let s = select_format(std::slice::from_ref(&offer), &prefs, 640, 480, 12.5).unwrap();
        assert_eq!(
            s.interval,
            Interval {
                numerator: 2,
                denominator: 25
            }
        );
        assert!(select_format(std::slice::from_ref(&offer), &prefs, 641, 480, 10.0).is_err());
        assert!(select_format(&[offer], &prefs, 640, 480, 120.0).is_err());
    }

    #[test]
    fn serial_lookup_walks_up_to_the_usb_device_and_prefers_index_zero() {
        let root = std::env::temp_dir().join(format!("focusd-v4l2-sysfs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let usb = root.join("devices/usb1/1-2");
        for (node, iface, index) in [("video1", "1-2:1.0", "1"), ("video0", "1-2:1.0", "0")] {
            let iface_dir = usb.join(iface);
            std::fs::create_dir_all(&iface_dir).unwrap();
            let class = root.join("class").join(node);
            std::fs::create_dir_all(&class).unwrap();
            let _ = std::os::unix::fs::symlink(&iface_dir, class.join("device"));
            std::fs::write(class.join("index"), index).unwrap();
        }
        std::fs::write(usb.join("serial"), "ABCD1234\n").unwrap();
        let other = root.join("devices/platform/vivid");
        std::fs::create_dir_all(&other).unwrap();
        std::fs::create_dir_all(root.join("class/video7")).unwrap();
        std::os::unix::fs::symlink(&other, root.join("class/video7/device")).unwrap();

        let class_dir = root.join("class");
        assert_eq!(
            nodes_with_serial(&class_dir, "ABCD1234").unwrap(),
            vec!["video0".to_owned(), "video1".to_owned()]
        );
        assert!(nodes_with_serial(&class_dir, "NOPE").unwrap().is_empty());
        assert_eq!(
            all_serials(&class_dir),
            vec![
                ("video0".to_owned(), "ABCD1234".to_owned()),
                ("video1".to_owned(), "ABCD1234".to_owned())
            ]
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}
