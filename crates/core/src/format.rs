//! Pixel formats and their V4L2 four-character codes, named once for every crate: what a
//! camera delivers ([`CaptureFormat`], `camera.pixel-format`) and what a stack's slices hold
//! ([`SliceFormat`]).

use std::fmt;

use serde::{Deserialize, Serialize};

/// Builds a V4L2 fourcc code (little-endian, as V4L2 and the stack header store it).
#[must_use]
pub const fn fourcc(code: &[u8; 4]) -> u32 {
    u32::from_le_bytes(*code)
}

/// Renders a fourcc as text (`RGB3`; the padding spaces of codes like `Y8  ` trimmed),
/// escaping non-printable bytes.
#[must_use]
pub fn fourcc_name(code: u32) -> String {
    let text: String = code
        .to_le_bytes()
        .iter()
        .map(|&b| {
            if b.is_ascii_graphic() || b == b' ' {
                char::from(b).to_string()
            } else {
                format!("\\x{b:02x}")
            }
        })
        .collect();
    text.trim_end_matches(' ').to_owned()
}

/// A format a webcam delivers and the V4L2 backend converts (`camera.pixel-format`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum CaptureFormat {
    /// Packed 4:2:2 `Y0 U Y1 V` (`YUYV`).
    #[serde(rename = "YUYV")]
    Yuyv,
    /// Motion JPEG (`MJPG`), one JPEG per buffer.
    #[serde(rename = "MJPG")]
    Mjpg,
    /// 8-bit luma only (`GREY`).
    #[serde(rename = "GREY")]
    Grey,
    /// Packed `R G B` (`RGB3`).
    #[serde(rename = "RGB3")]
    Rgb3,
}

impl CaptureFormat {
    /// Every format, in the order the V4L2 backend prefers them.
    pub const ALL: [Self; 4] = [Self::Yuyv, Self::Mjpg, Self::Rgb3, Self::Grey];

    /// The four characters.
    #[must_use]
    pub const fn code(self) -> [u8; 4] {
        match self {
            Self::Yuyv => *b"YUYV",
            Self::Mjpg => *b"MJPG",
            Self::Grey => *b"GREY",
            Self::Rgb3 => *b"RGB3",
        }
    }

    /// The fourcc as a number.
    #[must_use]
    pub const fn fourcc(self) -> u32 {
        fourcc(&self.code())
    }

    /// The format of a four-character code, when the backend can convert it.
    #[must_use]
    pub fn from_code(code: [u8; 4]) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.code() == code)
    }

    /// Smallest number of bytes a row of `width_px` pixels occupies (0 for compressed).
    #[must_use]
    pub const fn min_bytes_per_line(self, width_px: u32) -> usize {
        let w = width_px as usize;
        match self {
            Self::Yuyv => w * 2,
            Self::Mjpg => 0,
            Self::Grey => w,
            Self::Rgb3 => w * 3,
        }
    }
}

impl fmt::Display for CaptureFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&fourcc_name(self.fourcc()))
    }
}

/// How the pixels of a stack's slices are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum SliceFormat {
    /// Packed 8-bit RGB, 3 bytes per pixel (`RGB3`): the canonical slice format.
    #[default]
    Rgb24,
    /// Packed 4:2:2 `Y0 U Y1 V`, 2 bytes per pixel (`YUYV`), BT.601 limited range.
    Yuyv,
}

/// Fourcc of [`SliceFormat::Rgb24`].
pub const FOURCC_RGB24: u32 = fourcc(b"RGB3");
/// Fourcc of [`SliceFormat::Yuyv`].
pub const FOURCC_YUYV: u32 = fourcc(b"YUYV");

impl SliceFormat {
    /// Bytes per pixel.
    #[must_use]
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            Self::Rgb24 => 3,
            Self::Yuyv => 2,
        }
    }

    /// The fourcc a stack header stores.
    #[must_use]
    pub const fn fourcc(self) -> u32 {
        match self {
            Self::Rgb24 => FOURCC_RGB24,
            Self::Yuyv => FOURCC_YUYV,
        }
    }

    /// The slice format of a header's fourcc.
    #[must_use]
    pub const fn from_fourcc(code: u32) -> Option<Self> {
        match code {
            FOURCC_RGB24 => Some(Self::Rgb24),
            FOURCC_YUYV => Some(Self::Yuyv),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_print() {
        for f in CaptureFormat::ALL {
            assert_eq!(CaptureFormat::from_code(f.code()), Some(f));
        }
        assert_eq!(CaptureFormat::from_code(*b"H264"), None);
        assert_eq!(CaptureFormat::Mjpg.to_string(), "MJPG");
        assert_eq!(
            fourcc_name(u32::from_le_bytes([b'A', 0, b'C', 0x7f])),
            "A\\x00C\\x7f"
        );
        assert_eq!(fourcc_name(fourcc(b"Y8  ")), "Y8");
        for f in [SliceFormat::Rgb24, SliceFormat::Yuyv] {
            assert_eq!(SliceFormat::from_fourcc(f.fourcc()), Some(f));
        }
        assert_eq!(SliceFormat::from_fourcc(CaptureFormat::Mjpg.fourcc()), None);
    }
}
