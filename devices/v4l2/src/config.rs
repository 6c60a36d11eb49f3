//! What the daemon's `[camera]` section asks of a V4L2 camera.

use std::fmt;
use std::path::PathBuf;

use focusd_core::format::CaptureFormat;

/// Which device node to open.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum DeviceSelector {
    /// A device node or a link to one (`/dev/video0`, `/dev/v4l/by-id/usb-…-video-index0`).
    Path(PathBuf),
    /// The USB serial number as sysfs reports it (`serial` of the USB device); every
    /// `/dev/video*` capture node is scanned for it.
    Serial(String),
}

impl DeviceSelector {
    /// Parses the config value: anything containing a `/` is a path, `serial:XYZ` or a bare
    /// word is a USB serial number.
    #[must_use]
    pub fn parse(text: &str) -> Self {
        if let Some(serial) = text.strip_prefix("serial:") {
            Self::Serial(serial.to_owned())
        } else if text.contains('/') {
            Self::Path(PathBuf::from(text))
        } else {
            Self::Serial(text.to_owned())
        }
    }
}

impl fmt::Display for DeviceSelector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Path(path) => write!(f, "{}", path.display()),
            Self::Serial(serial) => write!(f, "USB serial {serial}"),
        }
    }
}

/// How exposure is locked for the whole sweep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ExposureSetting {
    /// Switch auto exposure to manual and keep the value the device is using now.
    #[default]
    LockCurrent,
    /// Switch to manual at this `exposure_time_absolute` value (driver units, 100 µs).
    Fixed(i32),
}

/// Everything the backend needs to open and lock a camera.
#[derive(Debug, Clone, PartialEq)]
pub struct V4l2Config {
    /// Device to open.
    pub device: DeviceSelector,
    /// Requested width in pixels.
    pub width_px: u32,
    /// Requested height in pixels.
    pub height_px: u32,
    /// Requested frame rate; the device must offer it within 1 %.
    pub fps: f64,
    /// Pixel formats to try, most preferred first.
    pub pixel_formats: Vec<CaptureFormat>,
    /// Name of the swept control as the driver reports it (`v4l2-ctl -L` spelling).
    pub sweep_control: String,
    /// Exposure lock.
    pub exposure: ExposureSetting,
    /// mmap buffers to request (at least 4).
    pub buffers: u32,
    /// How long `next_frame` waits for a buffer before it reports an I/O error.
    pub frame_timeout_ms: u32,
}

impl Default for V4l2Config {
    fn default() -> Self {
        Self {
            device: DeviceSelector::Path(PathBuf::from("/dev/video0")),
            width_px: 640,
            height_px: 480,
            fps: 30.0,
            pixel_formats: vec![
                CaptureFormat::Yuyv,
                CaptureFormat::Mjpg,
                CaptureFormat::Rgb3,
                CaptureFormat::Grey,
            ],
            sweep_control: "focus_absolute".to_owned(),
            exposure: ExposureSetting::LockCurrent,
            buffers: 4,
            frame_timeout_ms: 2000,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selector_parses_paths_links_and_serials() {
        assert_eq!(
            DeviceSelector::parse("/dev/video2"),
            DeviceSelector::Path("/dev/video2".into())
        );
        assert_eq!(
            DeviceSelector::parse("/dev/v4l/by-id/usb-046d_HD_Pro_Webcam_C920_ABCD-video-index0"),
            DeviceSelector::Path(
                "/dev/v4l/by-id/usb-046d_HD_Pro_Webcam_C920_ABCD-video-index0".into()
            )
        );
        assert_eq!(
            DeviceSelector::parse("serial:ABCD1234"),
            DeviceSelector::Serial("ABCD1234".into())
        );
        assert_eq!(
            DeviceSelector::parse("ABCD1234"),
            DeviceSelector::Serial("ABCD1234".into())
        );
    }
}
