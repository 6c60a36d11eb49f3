//! The camera's USB descriptors: a composite device with an interface association, a
//! video control interface (camera terminal → processing unit → streaming output terminal)
//! and a video streaming interface whose alternate setting 1 has one isochronous IN
//! endpoint. UVC 1.0 layouts throughout (the 26-byte probe structure).

use crate::model::{CameraModel, Encoding};

/// The streaming endpoint's address (IN, number 1).
pub const STREAM_ENDPOINT: u8 = 0x81;
/// High-speed isochronous `wMaxPacketSize`: 1024 bytes, three transactions per microframe.
pub const ISO_MAX_PACKET_FIELD: u16 = 0x1400;
/// The bytes one isochronous packet holds (what `wMaxPacketSize` says).
pub const ISO_PACKET_BYTES: usize = 3 * 1024;
/// Entity ids.
pub const CAMERA_TERMINAL_ID: u8 = 1;
/// The processing unit's id.
pub const PROCESSING_UNIT_ID: u8 = 2;
/// The output terminal's id.
pub const OUTPUT_TERMINAL_ID: u8 = 3;
/// Interface numbers.
pub const CONTROL_INTERFACE: u8 = 0;
/// The streaming interface.
pub const STREAMING_INTERFACE: u8 = 1;

/// Camera terminal `bmControls`: auto-exposure mode (D1), exposure time absolute (D3), focus
/// absolute (D5), focus auto (D17).
pub const CAMERA_CONTROLS: [u8; 3] = [0b0010_1010, 0, 0b0000_0010];
/// Processing unit `bmControls`: brightness (D0), white balance temperature (D6), white
/// balance temperature auto (D12).
pub const PROCESSING_CONTROLS: [u8; 2] = [0b0100_0001, 0b0001_0000];

const YUY2_GUID: [u8; 16] = [
    b'Y', b'U', b'Y', b'2', 0x00, 0x00, 0x10, 0x00, 0x80, 0x00, 0x00, 0xAA, 0x00, 0x38, 0x9B, 0x71,
];

fn le16(v: usize) -> [u8; 2] {
    u16::try_from(v).unwrap_or(u16::MAX).to_le_bytes()
}

/// The 18-byte device descriptor.
#[must_use]
pub fn device(model: &CameraModel) -> Vec<u8> {
    let mut d = vec![18, 1, 0x00, 0x02, 0xEF, 0x02, 0x01, 64];
    d.extend_from_slice(&model.vendor_id.to_le_bytes());
    d.extend_from_slice(&model.product_id.to_le_bytes());
    d.extend_from_slice(&0x0011u16.to_le_bytes());
    d.extend_from_slice(&[1, 2, 3, 1]);
    d
}

/// A string descriptor: index 0 is the language list (US English), 1 the manufacturer, 2
/// the product, 3 the serial number; `None` for any other.
#[must_use]
pub fn string(model: &CameraModel, index: u8) -> Option<Vec<u8>> {
    let text = match index {
        0 => return Some(vec![4, 3, 0x09, 0x04]),
        1 => "focusd",
        2 => model.product.as_str(),
        3 => model.serial.as_str(),
        _ => return None,
    };
    let mut d = vec![0, 3];
    for unit in text.encode_utf16() {
        d.extend_from_slice(&unit.to_le_bytes());
    }
    d[0] = u8::try_from(d.len()).unwrap_or(u8::MAX);
    Some(d)
}

fn video_control(out: &mut Vec<u8>) {
    // Camera terminal (15 + 3), processing unit (9 + 2, UVC 1.0), output terminal (9).
    let mut units = vec![
        18,
        0x24,
        0x02,
        CAMERA_TERMINAL_ID,
        0x01,
        0x02,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        0,
        3,
    ];
    units.extend_from_slice(&CAMERA_CONTROLS);
    units.extend_from_slice(&[
        11,
        0x24,
        0x05,
        PROCESSING_UNIT_ID,
        CAMERA_TERMINAL_ID,
        0,
        0,
        2,
    ]);
    units.extend_from_slice(&PROCESSING_CONTROLS);
    units.push(0);
    units.extend_from_slice(&[
        9,
        0x24,
        0x03,
        OUTPUT_TERMINAL_ID,
        0x01,
        0x01,
        0,
        PROCESSING_UNIT_ID,
        0,
    ]);
    let total = 13 + units.len();
    out.extend_from_slice(&[9, 4, CONTROL_INTERFACE, 0, 0, 0x0E, 0x01, 0x00, 0]);
    out.extend_from_slice(&[13, 0x24, 0x01, 0x00, 0x01]);
    out.extend_from_slice(&le16(total));
    out.extend_from_slice(&48_000_000u32.to_le_bytes());
    out.extend_from_slice(&[1, STREAMING_INTERFACE]);
    out.extend_from_slice(&units);
}

fn frames(model: &CameraModel, subtype: u8) -> Vec<u8> {
    let mut out = Vec::new();
    for (i, size) in model.sizes.iter().enumerate() {
        let bytes = size.width as usize * size.height as usize * 2;
        let intervals = &model.intervals_100ns;
        let fastest = intervals.iter().copied().min().unwrap_or(333_333);
        let bits = |interval: u32| -> u32 {
            let per_s = 10_000_000 / interval.max(1);
            u32::try_from(bytes * 8)
                .unwrap_or(u32::MAX)
                .saturating_mul(per_s)
        };
        let slowest = intervals.iter().copied().max().unwrap_or(fastest);
        let len = 26 + 4 * intervals.len();
        out.extend_from_slice(&[
            u8::try_from(len).unwrap_or(u8::MAX),
            0x24,
            subtype,
            u8::try_from(i + 1).unwrap_or(u8::MAX),
            0,
        ]);
        out.extend_from_slice(&u16::try_from(size.width).unwrap_or(0).to_le_bytes());
        out.extend_from_slice(&u16::try_from(size.height).unwrap_or(0).to_le_bytes());
        out.extend_from_slice(&bits(slowest).to_le_bytes());
        out.extend_from_slice(&bits(fastest).to_le_bytes());
        out.extend_from_slice(&u32::try_from(bytes).unwrap_or(u32::MAX).to_le_bytes());
        out.extend_from_slice(&intervals[0].to_le_bytes());
        out.push(u8::try_from(intervals.len()).unwrap_or(u8::MAX));
        for v in intervals {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

fn video_streaming(model: &CameraModel, out: &mut Vec<u8>) {
    let n_sizes = u8::try_from(model.sizes.len()).unwrap_or(u8::MAX);
    let mut formats = Vec::new();
    for (i, encoding) in model.encodings.iter().enumerate() {
        let index = u8::try_from(i + 1).unwrap_or(u8::MAX);
        match encoding {
            Encoding::Yuyv => {
                formats.extend_from_slice(&[27, 0x24, 0x04, index, n_sizes]);
                formats.extend_from_slice(&YUY2_GUID);
                formats.extend_from_slice(&[16, 1, 0, 0, 0, 0]);
                formats.extend(frames(model, 0x05));
            }
            Encoding::Mjpeg => {
                formats.extend_from_slice(&[11, 0x24, 0x06, index, n_sizes, 1, 1, 0, 0, 0, 0]);
                formats.extend(frames(model, 0x07));
            }
        }
        // Colour matching: BT.709 primaries and transfer, BT.601 (SMPTE 170M) matrix — what
        // the frames are encoded with.
        formats.extend_from_slice(&[6, 0x24, 0x0D, 1, 1, 4]);
    }
    let n_formats = model.encodings.len();
    let header_len = 13 + n_formats;
    out.extend_from_slice(&[9, 4, STREAMING_INTERFACE, 0, 0, 0x0E, 0x02, 0x00, 0]);
    out.extend_from_slice(&[
        u8::try_from(header_len).unwrap_or(u8::MAX),
        0x24,
        0x01,
        u8::try_from(n_formats).unwrap_or(u8::MAX),
    ]);
    out.extend_from_slice(&le16(header_len + formats.len()));
    out.extend_from_slice(&[STREAM_ENDPOINT, 0, OUTPUT_TERMINAL_ID, 0, 0, 0, 1]);
    out.extend(std::iter::repeat_n(0u8, n_formats));
    out.extend_from_slice(&formats);
    // Alternate setting 1: the isochronous endpoint.
    out.extend_from_slice(&[9, 4, STREAMING_INTERFACE, 1, 1, 0x0E, 0x02, 0x00, 0]);
    out.extend_from_slice(&[7, 5, STREAM_ENDPOINT, 0x05]);
    out.extend_from_slice(&ISO_MAX_PACKET_FIELD.to_le_bytes());
    out.push(1);
}

/// The whole configuration descriptor set (`wTotalLength` bytes).
#[must_use]
pub fn configuration(model: &CameraModel) -> Vec<u8> {
    let mut body = vec![8, 0x0B, CONTROL_INTERFACE, 2, 0x0E, 0x03, 0x00, 2];
    video_control(&mut body);
    video_streaming(model, &mut body);
    let mut d = vec![9, 2];
    d.extend_from_slice(&le16(9 + body.len()));
    d.extend_from_slice(&[2, 1, 0, 0x80, 250]);
    d.extend_from_slice(&body);
    d
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Walks the descriptor chain: every length is in bounds and adds up.
    fn walk(d: &[u8]) -> Vec<(u8, u8)> {
        let mut at = 0;
        let mut seen = Vec::new();
        while at < d.len() {
            let len = d[at] as usize;
            assert!(
                len >= 2 && at + len <= d.len(),
                "descriptor at {at} of length {len} overruns"
            );
            seen.push((d[at + 1], d[at + 2]));
            at += len;
        }
        assert_eq!(at, d.len());
        seen
    }

    #[test]
    fn the_configuration_adds_up() {
        let m = CameraModel::default();
        let c = configuration(&m);
        assert_eq!(u16::from_le_bytes([c[2], c[3]]) as usize, c.len());
        let seen = walk(&c);
        // Two alternate settings of the streaming interface, one endpoint.
        assert_eq!(seen.iter().filter(|(t, _)| *t == 4).count(), 3);
        assert_eq!(seen.iter().filter(|(t, _)| *t == 5).count(), 1);
        // One uncompressed and one MJPEG format, a frame per size each.
        assert_eq!(
            seen.iter()
                .filter(|&&(t, s)| t == 0x24 && s == 0x05)
                .count(),
            m.sizes.len() + 1
        );
        assert_eq!(
            seen.iter()
                .filter(|&&(t, s)| t == 0x24 && s == 0x07)
                .count(),
            m.sizes.len()
        );
        // The class-specific VC header's total covers the header and the three entities.
        let vc = c
            .windows(3)
            .position(|w| w == [13, 0x24, 0x01])
            .expect("VC header");
        let total = u16::from_le_bytes([c[vc + 5], c[vc + 6]]) as usize;
        assert_eq!(total, 13 + 18 + 11 + 9);
    }

    #[test]
    fn strings_are_utf16_with_their_length() {
        let m = CameraModel {
            serial: "AB1".into(),
            ..CameraModel::default()
        };
        let s = string(&m, 3).expect("serial");
        assert_eq!(s, vec![8, 3, b'A', 0, b'B', 0, b'1', 0]);
        assert!(string(&m, 9).is_none());
        assert_eq!(device(&m).len(), 18);
    }
}
