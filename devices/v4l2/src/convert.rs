//! Pixel formats the backend accepts and their conversion straight into packed RGB24.
//!
//! YUYV goes through the AVX-512 kernel of [`crate::yuyv_simd`] where the CPU has it, else through the
//! `yuv` crate (successor of `yuvutils-rs`; SSE/AVX2/NEON, runtime dispatch); MJPEG through `zune-jpeg`
//! (which supplies the default Huffman tables webcams leave out); GREY and RGB3 are copies.

use focusd_core::format::CaptureFormat;

use crate::yuyv_simd;

use yuv::{YuvPackedImage, YuvRange, YuvStandardMatrix};
use zune_jpeg::zune_core::bytestream::ZCursor;
use zune_jpeg::zune_core::colorspace::ColorSpace;
use zune_jpeg::zune_core::options::DecoderOptions;
use zune_jpeg::JpegDecoder;

/// How YUV maps to RGB (from the negotiated format's colorimetry).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct YuvColorimetry {
    /// Limited (16–235) or full range.
    pub full_range: bool,
    /// BT.709 instead of BT.601 coefficients.
    pub bt709: bool,
}

impl Default for YuvColorimetry {
    /// BT.601 limited range: what webcams send and what `OpenCV`'s `COLOR_YUV2RGB_YUYV` assumes.
    fn default() -> Self {
        Self {
            full_range: false,
            bt709: false,
        }
    }
}

/// Why a buffer could not be converted.
#[derive(Debug, thiserror::Error)]
pub enum ConvertError {
    /// The buffer holds fewer bytes than the format needs.
    #[error("the {format} buffer holds {got} bytes but {width_px}x{height_px} needs {need}; the driver sent a short frame")]
    ShortBuffer {
        /// Pixel format.
        format: CaptureFormat,
        /// Bytes in the buffer.
        got: usize,
        /// Bytes needed.
        need: usize,
        /// Width.
        width_px: u32,
        /// Height.
        height_px: u32,
    },
    /// The output slice is not `width * height * 3` bytes.
    #[error("the RGB24 output holds {got} bytes but {width_px}x{height_px} needs {need}")]
    OutputSize {
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        need: usize,
        /// Width.
        width_px: u32,
        /// Height.
        height_px: u32,
    },
    /// A JPEG did not decode or has another size.
    #[error("the MJPEG frame does not decode to {width_px}x{height_px} RGB: {reason}")]
    Jpeg {
        /// What the decoder said.
        reason: String,
        /// Width.
        width_px: u32,
        /// Height.
        height_px: u32,
    },
    /// The YUV converter refused the geometry.
    #[error("YUYV conversion failed: {0}")]
    Yuv(String),
}

/// Converts one `format` buffer of `width_px`×`height_px` with rows `bytes_per_line` apart into
/// packed RGB24 in `out` (exactly `width_px * height_px * 3` bytes).
///
/// YUYV of even width goes through the AVX-512 kernel of [`crate::yuyv_simd`] where the CPU has
/// it, otherwise (and for odd widths) through the `yuv` crate.
///
/// # Errors
/// [`ConvertError`] for short buffers, a wrong output size or an undecodable JPEG.
pub fn to_rgb24(
    format: CaptureFormat,
    colorimetry: YuvColorimetry,
    src: &[u8],
    bytes_per_line: usize,
    width_px: u32,
    height_px: u32,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    check_output(out, width_px, height_px)?;
    if format == CaptureFormat::Mjpg {
        return decode_jpeg(src, width_px, height_px, out);
    }
    let stride = check_source(format, src, bytes_per_line, width_px, height_px)?;
    let w = width_px as usize;
    match format {
        CaptureFormat::Yuyv => {
            if w % 2 == 1 || !yuyv_simd::avx512_available() {
                return yuyv_with_yuv_crate(colorimetry, src, stride, width_px, height_px, out);
            }
            let coefficients =
                yuyv_simd::Coefficients::new(colorimetry.full_range, colorimetry.bt709);
            let packed = w * 2;
            let h = height_px as usize;
            if stride == packed {
                // Contiguous rows on both sides: one call, so the scalar tail is paid once.
                yuyv_simd::convert_avx512(&coefficients, &src[..packed * h], out);
            } else {
                for (row_out, row_in) in out.chunks_exact_mut(w * 3).zip(src.chunks(stride)) {
                    yuyv_simd::convert_avx512(&coefficients, &row_in[..packed], row_out);
                }
            }
            Ok(())
        }
        CaptureFormat::Grey => {
            for (row_out, row_in) in out.chunks_exact_mut(w * 3).zip(src.chunks(stride)) {
                for (px, &y) in row_out.chunks_exact_mut(3).zip(&row_in[..w]) {
                    px.fill(y);
                }
            }
            Ok(())
        }
        CaptureFormat::Rgb3 => {
            for (row_out, row_in) in out.chunks_exact_mut(w * 3).zip(src.chunks(stride)) {
                row_out.copy_from_slice(&row_in[..w * 3]);
            }
            Ok(())
        }
        CaptureFormat::Mjpg => unreachable!("handled above"),
    }
}

/// YUYV → RGB24 through the `yuv` crate alone: what [`to_rgb24`] falls back to on CPUs without
/// AVX-512 (public for the benchmark, which times both).
///
/// # Errors
/// [`ConvertError`] for a short buffer or a wrong output size.
pub fn yuyv_to_rgb24_yuv_crate(
    colorimetry: YuvColorimetry,
    src: &[u8],
    bytes_per_line: usize,
    width_px: u32,
    height_px: u32,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    check_output(out, width_px, height_px)?;
    let stride = check_source(
        CaptureFormat::Yuyv,
        src,
        bytes_per_line,
        width_px,
        height_px,
    )?;
    yuyv_with_yuv_crate(colorimetry, src, stride, width_px, height_px, out)
}

fn check_output(out: &[u8], width_px: u32, height_px: u32) -> Result<(), ConvertError> {
    let need = width_px as usize * height_px as usize * 3;
    if out.len() == need {
        Ok(())
    } else {
        Err(ConvertError::OutputSize {
            got: out.len(),
            need,
            width_px,
            height_px,
        })
    }
}

/// The row stride to use, once `src` is known to hold every row.
fn check_source(
    format: CaptureFormat,
    src: &[u8],
    bytes_per_line: usize,
    width_px: u32,
    height_px: u32,
) -> Result<usize, ConvertError> {
    let h = height_px as usize;
    let stride = bytes_per_line.max(format.min_bytes_per_line(width_px));
    let need = if h == 0 {
        0
    } else {
        stride * (h - 1) + format.min_bytes_per_line(width_px)
    };
    if src.len() < need {
        return Err(ConvertError::ShortBuffer {
            format,
            got: src.len(),
            need,
            width_px,
            height_px,
        });
    }
    Ok(stride)
}

fn yuyv_with_yuv_crate(
    colorimetry: YuvColorimetry,
    src: &[u8],
    stride: usize,
    width_px: u32,
    height_px: u32,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    let (w, h) = (width_px as usize, height_px as usize);
    let range = if colorimetry.full_range {
        YuvRange::Full
    } else {
        YuvRange::Limited
    };
    let matrix = if colorimetry.bt709 {
        YuvStandardMatrix::Bt709
    } else {
        YuvStandardMatrix::Bt601
    };
    let packed = w * 2;
    let yuv_err = |e: yuv::YuvError| ConvertError::Yuv(e.to_string());
    let packed_u32 = u32::try_from(packed).map_err(|e| ConvertError::Yuv(e.to_string()))?;
    if stride == packed && w % 2 == 0 {
        // Rows are contiguous on both sides, and each pixel pair converts on its
        // own: hand the frame over as one long row. The SIMD kernels leave the last
        // 32..64 pixels of every row to scalar code; as one row that tail is paid
        // once per frame instead of once per row.
        let pixels = u32::try_from(w * h).map_err(|e| ConvertError::Yuv(e.to_string()))?;
        let image = YuvPackedImage {
            yuy: &src[..packed * h],
            yuy_stride: pixels * 2,
            width: pixels,
            height: 1,
        };
        yuv::yuyv422_to_rgb(&image, out, pixels * 3, range, matrix).map_err(yuv_err)
    } else {
        // `yuv` 0.8 wants a tightly packed image: convert padded rows one by one.
        for (row_out, row_in) in out.chunks_exact_mut(w * 3).zip(src.chunks(stride)) {
            let image = YuvPackedImage {
                yuy: &row_in[..packed],
                yuy_stride: packed_u32,
                width: width_px,
                height: 1,
            };
            yuv::yuyv422_to_rgb(&image, row_out, width_px * 3, range, matrix).map_err(yuv_err)?;
        }
        Ok(())
    }
}

fn decode_jpeg(
    src: &[u8],
    width_px: u32,
    height_px: u32,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    let jpeg_err = |reason: String| ConvertError::Jpeg {
        reason,
        width_px,
        height_px,
    };
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = JpegDecoder::new_with_options(ZCursor::new(src), options);
    decoder
        .decode_headers()
        .map_err(|e| jpeg_err(format!("{e:?}")))?;
    let (w, h) = decoder
        .dimensions()
        .ok_or_else(|| jpeg_err("no frame header".into()))?;
    if (w, h) != (width_px as usize, height_px as usize) {
        return Err(jpeg_err(format!("the frame is {w}x{h}")));
    }
    decoder
        .decode_into(out)
        .map_err(|e| jpeg_err(format!("{e:?}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::yuyv_simd::bt601_limited_reference as reference;

    #[test]
    #[expect(clippy::many_single_char_names, reason = "Y, U, V and image sizes")]
    fn yuyv_matches_the_bt601_limited_formula_with_padding_rows() {
        let (w, h, stride) = (8u32, 2u32, 20usize);
        let mut src = vec![0xAAu8; stride * 2];
        let samples = [
            (16u8, 128u8, 128u8),
            (235, 128, 128),
            (81, 90, 240),
            (145, 54, 34),
        ];
        for row in 0..2 {
            for pair in 0..4 {
                let (y, u, v) = samples[(pair + row) % 4];
                let o = row * stride + pair * 4;
                src[o..o + 4].copy_from_slice(&[y, u, y, v]);
            }
        }
        let mut out = vec![0u8; (w * h * 3) as usize];
        to_rgb24(
            CaptureFormat::Yuyv,
            YuvColorimetry::default(),
            &src,
            stride,
            w,
            h,
            &mut out,
        )
        .unwrap();
        for row in 0..2 {
            for x in 0..8 {
                let (y, u, v) = samples[(x / 2 + row) % 4];
                let want = reference(y, u, v);
                let got = &out[(row * 8 + x) * 3..][..3];
                for c in 0..3 {
                    assert!(
                        (f64::from(got[c]) - want[c]).abs() <= 2.0,
                        "pixel ({x},{row}) channel {c}: got {} want {:.1}",
                        got[c],
                        want[c]
                    );
                }
            }
        }
    }

    #[test]
    fn contiguous_frames_convert_like_padded_rows() {
        // The contiguous path hands the frame over as one long row: the result must match
        // the row-by-row path used for padded strides.
        let (w, h) = (70u32, 5u32);
        // Valid limited-range samples (luma 16..=235, chroma 16..=240): out-of-range input is
        // clamped at different stages by the SIMD and scalar code.
        let packed: Vec<u8> = (0..w * h * 2)
            .map(|i| {
                let span = if i % 2 == 0 { 220 } else { 225 };
                u8::try_from(16 + (i * 37 + i / 7) % span).unwrap()
            })
            .collect();
        let mut padded = Vec::new();
        for row in packed.chunks(140) {
            padded.extend_from_slice(row);
            padded.extend_from_slice(&[0xEE; 12]);
        }
        let mut whole = vec![0u8; (w * h * 3) as usize];
        let mut by_row = whole.clone();
        to_rgb24(
            CaptureFormat::Yuyv,
            YuvColorimetry::default(),
            &packed,
            140,
            w,
            h,
            &mut whole,
        )
        .unwrap();
        to_rgb24(
            CaptureFormat::Yuyv,
            YuvColorimetry::default(),
            &padded,
            152,
            w,
            h,
            &mut by_row,
        )
        .unwrap();
        for out in [&whole, &by_row] {
            for px in 0..(w * h) as usize {
                let pair = px / 2 * 4;
                let want = reference(
                    packed[pair + (px % 2) * 2],
                    packed[pair + 1],
                    packed[pair + 3],
                );
                for c in 0..3 {
                    let err = (f64::from(out[px * 3 + c]) - want[c]).abs();
                    assert!(
                        err <= 2.5,
                        "pixel {px} channel {c}: {} vs {:.1}",
                        out[px * 3 + c],
                        want[c]
                    );
                }
            }
        }
        let max_diff = whole
            .iter()
            .zip(&by_row)
            .map(|(x, y)| x.abs_diff(*y))
            .max()
            .unwrap();
        assert!(max_diff <= 2, "max difference {max_diff}");
        assert!(whole.iter().any(|&v| v > 0));
    }

    #[test]
    fn default_path_agrees_with_the_yuv_crate_on_a_noise_frame() {
        // 64x6 plus a row tail: valid limited-range samples, independent chroma per pair.
        let (w, h) = (70u32, 6u32);
        let mut state = 0x2545_f491_4f6c_dd1d_u64;
        let src: Vec<u8> = (0..w * h * 2)
            .map(|i| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                let span = if i % 2 == 0 { 220 } else { 225 };
                u8::try_from(16 + state % span).unwrap()
            })
            .collect();
        let mut ours = vec![0u8; (w * h * 3) as usize];
        let mut theirs = ours.clone();
        let colorimetry = YuvColorimetry::default();
        to_rgb24(CaptureFormat::Yuyv, colorimetry, &src, 140, w, h, &mut ours).unwrap();
        yuyv_to_rgb24_yuv_crate(colorimetry, &src, 140, w, h, &mut theirs).unwrap();
        let max_diff = ours
            .iter()
            .zip(&theirs)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        // The crate rounds its coefficients to 6 bits (luma 75/64 for 1.164): up to 2 off the
        // exact value, and the kernel up to 1.
        assert!(max_diff <= 3, "max difference {max_diff}");
        assert!(ours.iter().any(|&v| v > 200) && ours.iter().any(|&v| v < 50));
    }

    #[test]
    fn grey_and_rgb3_honour_the_stride() {
        let src = [1u8, 2, 0, 3, 4, 0];
        let mut out = vec![0u8; 12];
        to_rgb24(
            CaptureFormat::Grey,
            YuvColorimetry::default(),
            &src,
            3,
            2,
            2,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, vec![1, 1, 1, 2, 2, 2, 3, 3, 3, 4, 4, 4]);
        let src = [1u8, 2, 3, 4, 5, 6, 9, 7, 8, 9, 10, 11, 12, 9];
        let mut out = vec![0u8; 12];
        to_rgb24(
            CaptureFormat::Rgb3,
            YuvColorimetry::default(),
            &src,
            7,
            2,
            2,
            &mut out,
        )
        .unwrap();
        assert_eq!(out, vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]);
    }

    #[test]
    fn short_buffers_and_wrong_outputs_are_errors() {
        let mut out = vec![0u8; 4 * 2 * 3];
        let err = to_rgb24(
            CaptureFormat::Yuyv,
            YuvColorimetry::default(),
            &[0; 10],
            8,
            4,
            2,
            &mut out,
        )
        .unwrap_err();
        assert!(
            matches!(err, ConvertError::ShortBuffer { need: 16, .. }),
            "{err}"
        );
        let err = to_rgb24(
            CaptureFormat::Grey,
            YuvColorimetry::default(),
            &[0; 8],
            4,
            4,
            2,
            &mut out[..5],
        )
        .unwrap_err();
        assert!(
            matches!(err, ConvertError::OutputSize { need: 24, .. }),
            "{err}"
        );
    }

    #[test]
    fn mjpeg_decodes_into_the_output_and_checks_its_size() {
        let (w, h) = (32u16, 16u16);
        let mut rgb = Vec::new();
        for y in 0..h {
            for x in 0..w {
                rgb.extend_from_slice(&[
                    u8::try_from(x * 8).unwrap(),
                    u8::try_from(y * 16).unwrap(),
                    100,
                ]);
            }
        }
        let mut jpeg = Vec::new();
        jpeg_encoder::Encoder::new(&mut jpeg, 95)
            .encode(&rgb, w, h, jpeg_encoder::ColorType::Rgb)
            .unwrap();
        let mut out = vec![0u8; rgb.len()];
        to_rgb24(
            CaptureFormat::Mjpg,
            YuvColorimetry::default(),
            &jpeg,
            0,
            32,
            16,
            &mut out,
        )
        .unwrap();
        let max_err = out
            .iter()
            .zip(&rgb)
            .map(|(a, b)| a.abs_diff(*b))
            .max()
            .unwrap();
        assert!(max_err < 24, "max error {max_err}");
        let mut small = vec![0u8; 16 * 16 * 3];
        let err = to_rgb24(
            CaptureFormat::Mjpg,
            YuvColorimetry::default(),
            &jpeg,
            0,
            16,
            16,
            &mut small,
        )
        .unwrap_err();
        assert!(err.to_string().contains("the frame is 32x16"), "{err}");
    }
}
