//! Video streaming, free of I/O: the probe/commit negotiation (UVC 1.0's 26-byte
//! structure), frames encoded as YUYV or JPEG, and a frame cut into isochronous payloads,
//! each with its two-byte payload header (frame id toggling per frame, end of frame on the
//! last).

use crate::descriptors::ISO_PACKET_BYTES;
use crate::model::{CameraModel, Encoding, Size};

/// Bytes of the UVC 1.0 probe and commit structure.
pub const PROBE_BYTES: usize = 26;
/// `VS_PROBE_CONTROL`.
pub const VS_PROBE: u8 = 0x01;
/// `VS_COMMIT_CONTROL`.
pub const VS_COMMIT: u8 = 0x02;
/// Payload header bytes.
pub const PAYLOAD_HEADER_BYTES: usize = 2;

/// A negotiated stream: which format, size and interval.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StreamParams {
    /// 1-based format index.
    pub format_index: u8,
    /// 1-based frame (size) index.
    pub frame_index: u8,
    /// Frame interval, 100 ns units.
    pub interval_100ns: u32,
}

impl StreamParams {
    /// The camera's default: its first format, size and interval.
    #[must_use]
    pub fn default_for(model: &CameraModel) -> Self {
        Self {
            format_index: 1,
            frame_index: 1,
            interval_100ns: model.intervals_100ns[0],
        }
    }

    /// What the camera makes of a host's proposal: unknown indices become the first, the
    /// interval the nearest offered one.
    #[must_use]
    pub fn negotiate(model: &CameraModel, proposal: &[u8]) -> Self {
        let mut p = [0u8; PROBE_BYTES];
        let n = proposal.len().min(PROBE_BYTES);
        p[..n].copy_from_slice(&proposal[..n]);
        let fmt = if (1..=model.encodings.len()).contains(&usize::from(p[2])) {
            p[2]
        } else {
            1
        };
        let frame = if (1..=model.sizes.len()).contains(&usize::from(p[3])) {
            p[3]
        } else {
            1
        };
        let asked = u32::from_le_bytes([p[4], p[5], p[6], p[7]]);
        let interval = model
            .intervals_100ns
            .iter()
            .copied()
            .min_by_key(|v| v.abs_diff(asked))
            .unwrap_or(333_333);
        Self {
            format_index: fmt,
            frame_index: frame,
            interval_100ns: if asked == 0 {
                model.intervals_100ns[0]
            } else {
                interval
            },
        }
    }

    /// The encoding.
    #[must_use]
    pub fn encoding(&self, model: &CameraModel) -> Encoding {
        model.encodings[usize::from(self.format_index - 1)]
    }

    /// The frame size.
    #[must_use]
    pub fn size(&self, model: &CameraModel) -> Size {
        model.sizes[usize::from(self.frame_index - 1)]
    }

    /// Frames per second.
    #[must_use]
    pub fn fps(&self) -> f64 {
        1e7 / f64::from(self.interval_100ns.max(1))
    }

    /// The probe/commit structure the camera answers with.
    #[must_use]
    pub fn encode(&self, model: &CameraModel) -> Vec<u8> {
        let size = self.size(model);
        let frame_bytes = size.width * size.height * 2;
        let mut p = Vec::with_capacity(PROBE_BYTES);
        p.extend_from_slice(&1u16.to_le_bytes()); // bmHint: frame interval fixed
        p.push(self.format_index);
        p.push(self.frame_index);
        p.extend_from_slice(&self.interval_100ns.to_le_bytes());
        p.extend_from_slice(&[0; 10]); // key/P-frame rate, quality, window, delay
        p.extend_from_slice(&frame_bytes.to_le_bytes());
        p.extend_from_slice(&u32::try_from(ISO_PACKET_BYTES).unwrap_or(0).to_le_bytes());
        p
    }
}

/// RGB24 → YUYV, BT.601 limited range (the colour matching descriptor's matrix); each
/// pair's chroma is the mean of its two pixels. Integer arithmetic (coefficients × 2¹⁶,
/// rounded): the guest runs under TCG, where floating point is emulated.
#[must_use]
pub fn rgb_to_yuyv(rgb: &[u8], width: usize, height: usize) -> Vec<u8> {
    // 219/255 and 224/255 of the BT.601 weights (0.299, 0.587, 0.114), × 65536.
    const YR: i32 = 16_829;
    const YG: i32 = 33_039;
    const YB: i32 = 6_416;
    const UR: i32 = -9_714;
    const UG: i32 = -19_071;
    const UB: i32 = 28_784;
    const VR: i32 = 28_784;
    const VG: i32 = -24_103;
    const VB: i32 = -4_681;
    const HALF: i32 = 1 << 15;
    let to_u8 = |v: i32| u8::try_from(v.clamp(0, 255)).unwrap_or(u8::MAX);
    let mut out = Vec::with_capacity(width * height * 2);
    for pair in rgb[..width * height * 3].chunks_exact(6) {
        let [r0, g0, b0, r1, g1, b1] = [0, 1, 2, 3, 4, 5].map(|i| i32::from(pair[i]));
        let y0 = 16 + ((YR * r0 + YG * g0 + YB * b0 + HALF) >> 16);
        let y1 = 16 + ((YR * r1 + YG * g1 + YB * b1 + HALF) >> 16);
        // Sums of the pair: one more bit, removed with the shift.
        let (red, green, blue) = (r0 + r1, g0 + g1, b0 + b1);
        let cb = 128 + ((UR * red + UG * green + UB * blue + (1 << 16)) >> 17);
        let cr = 128 + ((VR * red + VG * green + VB * blue + (1 << 16)) >> 17);
        out.extend_from_slice(&[to_u8(y0), to_u8(cb), to_u8(y1), to_u8(cr)]);
    }
    out
}

/// RGB24 → baseline JPEG at `quality`.
///
/// # Errors
/// The encoder's message (a size beyond JPEG's 65535 pixels per side).
pub fn rgb_to_jpeg(rgb: &[u8], width: u32, height: u32, quality: u8) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    let enc = jpeg_encoder::Encoder::new(&mut out, quality);
    let (w, h) = (
        u16::try_from(width).map_err(|e| e.to_string())?,
        u16::try_from(height).map_err(|e| e.to_string())?,
    );
    enc.encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| e.to_string())?;
    Ok(out)
}

/// A frame being sent: its bytes cut into payloads on demand.
#[derive(Debug, Clone)]
pub struct FramePayloads {
    data: Vec<u8>,
    sent: usize,
    fid: bool,
    done: bool,
}

impl FramePayloads {
    /// A frame with frame id `fid` (the bit toggles from one frame to the next).
    #[must_use]
    pub fn new(data: Vec<u8>, fid: bool) -> Self {
        Self {
            data,
            sent: 0,
            fid,
            done: false,
        }
    }

    /// Whether every payload has been taken.
    #[must_use]
    pub fn is_done(&self) -> bool {
        self.done
    }

    /// The next payload of at most `room` bytes (header included), or `None` when the
    /// frame is complete.
    pub fn next_payload(&mut self, room: usize) -> Option<Vec<u8>> {
        if self.done || room <= PAYLOAD_HEADER_BYTES {
            return None;
        }
        let n = (self.data.len() - self.sent).min(room - PAYLOAD_HEADER_BYTES);
        let end = self.sent + n == self.data.len();
        // bmHeaderInfo: EOH, then EOF on the last payload, FID.
        let info = 0x80 | if end { 0x02 } else { 0 } | u8::from(self.fid);
        let mut p = Vec::with_capacity(PAYLOAD_HEADER_BYTES + n);
        p.extend_from_slice(&[2, info]);
        p.extend_from_slice(&self.data[self.sent..self.sent + n]);
        self.sent += n;
        self.done = end;
        Some(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn negotiation_clamps_to_what_is_offered() {
        let m = CameraModel::default();
        let mut ask = vec![0u8; PROBE_BYTES];
        ask[2] = 2;
        ask[3] = 2;
        ask[4..8].copy_from_slice(&990_000u32.to_le_bytes());
        let p = StreamParams::negotiate(&m, &ask);
        assert_eq!(
            (p.format_index, p.frame_index, p.interval_100ns),
            (2, 2, 1_000_000)
        );
        assert_eq!(p.encoding(&m), Encoding::Mjpeg);
        assert!((p.fps() - 10.0).abs() < 1e-9);
        ask[2] = 9;
        ask[3] = 0;
        let p = StreamParams::negotiate(&m, &ask);
        assert_eq!((p.format_index, p.frame_index), (1, 1));
        let e = p.encode(&m);
        assert_eq!(e.len(), PROBE_BYTES);
        assert_eq!(
            u32::from_le_bytes([e[18], e[19], e[20], e[21]]),
            640 * 480 * 2
        );
    }

    #[test]
    fn a_frame_is_cut_into_payloads_with_one_end_of_frame() {
        let mut f = FramePayloads::new((0..10u8).collect(), true);
        let a = f.next_payload(6).expect("first");
        assert_eq!(a, vec![2, 0x81, 0, 1, 2, 3]);
        let b = f.next_payload(6).expect("second");
        assert_eq!(b[1], 0x81);
        let c = f.next_payload(6).expect("last");
        assert_eq!(c, vec![2, 0x83, 8, 9]);
        assert!(f.is_done());
        assert!(f.next_payload(6).is_none());
    }

    #[test]
    fn yuyv_is_bt601_limited_range() {
        let rgb = [255u8, 255, 255, 0, 0, 0];
        let y = rgb_to_yuyv(&rgb, 2, 1);
        assert_eq!(y, vec![235, 128, 16, 128]);
        // Pure red: Y = 16 + 219·0.299, Cr = 128 + 112 (the floating-point definition).
        let red = rgb_to_yuyv(&[255, 0, 0, 255, 0, 0], 2, 1);
        assert_eq!(red, vec![81, 90, 81, 240]);
        let jpeg = rgb_to_jpeg(&[128u8; 16 * 16 * 3], 16, 16, 90).expect("encodes");
        assert_eq!(&jpeg[..2], &[0xFF, 0xD8]);
    }
}
