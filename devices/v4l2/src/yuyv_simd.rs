//! YUYV → RGB24 with AVX-512BW + VBMI, because the `yuv` crate has no AVX-512 path on stable
//! Rust (its `nightly_avx512` feature needs `#![feature]`), and its AVX2 path is slower than
//! `OpenCV`'s `cvtColor` (the speed goal of this conversion, measured by `benches/yuyv_to_rgb.rs`).
//!
//! The arithmetic is 16-bit fixed point with 6 fractional bits, defined once by
//! [`Coefficients::pixel`] (the scalar code, used for the tail of every row and on CPUs without
//! AVX-512) and reproduced bit for bit by the vector kernel:
//!
//! - luma: `yv = mulhi_u16((max(Y, floor) − floor) << 8, y_mul) + 32` (the `+ 32` rounds the
//!   final `>> 6`; like `OpenCV`, luma below the limited-range floor is clamped to it);
//! - chroma: `c = (C − 128) << 8` as `i16`, each term `mulhrs(c, k)` with `k = coefficient · 8192`
//!   (`mulhrs(a, b) = (a·b + 2¹⁴) >> 15`), so a term is `(C − 128) · coefficient · 64`;
//! - `R = sat(yv + v·r_v) >> 6`, `G = sat(sat(yv + u·g_u) + v·g_v) >> 6`, `B = sat(yv + u·b_u) >> 6`
//!   with saturating 16-bit adds, then clamped to 0..=255.
//!
//! A block of 64 pixels is two 64-byte loads; the three channels are packed with `packus` (whose
//! lane order is folded into the interleave tables) and interleaved into 192 bytes of RGB with two
//! byte permutes per 64-byte store.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::{
    __m512i, _mm512_add_epi16, _mm512_adds_epi16, _mm512_loadu_si512, _mm512_mask_permutexvar_epi8,
    _mm512_mulhi_epu16, _mm512_mulhrs_epi16, _mm512_packus_epi16, _mm512_permutex2var_epi8,
    _mm512_set1_epi16, _mm512_shuffle_epi8, _mm512_slli_epi16, _mm512_srai_epi16,
    _mm512_storeu_si512, _mm512_subs_epu8, _mm512_xor_si512,
};

/// Pixels per vector block.
const BLOCK_PX: usize = 64;

/// Fixed-point coefficients of one YUV → RGB mapping (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Coefficients {
    /// Luma floor (16 for limited range, 0 for full range).
    y_floor: u8,
    /// Luma scale · 2¹⁴, applied to `Y << 8` with an unsigned high multiply.
    y_mul: u16,
    /// Cr → R coefficient · 8192.
    r_v: i16,
    /// Cb → G coefficient · 8192 (negative).
    g_u: i16,
    /// Cr → G coefficient · 8192 (negative).
    g_v: i16,
    /// Cb → B coefficient · 8192.
    b_u: i16,
}

impl Coefficients {
    /// The mapping for BT.601 or BT.709, limited or full range.
    #[must_use]
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "the luma scale is positive and every scaled coefficient is below 2^15 by construction (largest: BT.709 limited Cb→B, 17302)"
    )]
    pub fn new(full_range: bool, bt709: bool) -> Self {
        let (kr, kb) = if bt709 {
            (0.2126, 0.0722)
        } else {
            (0.299, 0.114)
        };
        let kg = 1.0 - kr - kb;
        let (y_scale, c_scale, y_floor) = if full_range {
            (1.0, 1.0, 0)
        } else {
            (255.0 / 219.0, 255.0 / 224.0, 16)
        };
        let fixed = |coefficient: f64| (coefficient * c_scale * 8192.0).round() as i16;
        Self {
            y_floor,
            y_mul: (y_scale * 16384.0_f64).round() as u16,
            r_v: fixed(2.0 * (1.0 - kr)),
            g_u: fixed(-2.0 * (1.0 - kb) * kb / kg),
            g_v: fixed(-2.0 * (1.0 - kr) * kr / kg),
            b_u: fixed(2.0 * (1.0 - kb)),
        }
    }

    /// One pixel, exactly as the vector kernel computes it.
    #[must_use]
    pub fn pixel(&self, y: u8, u: u8, v: u8) -> [u8; 3] {
        let sat = |x: i32| x.clamp(i32::from(i16::MIN), i32::from(i16::MAX));
        let mulhrs = |a: i32, k: i16| (a * i32::from(k) + 0x4000) >> 15;
        let to_u8 = |x: i32| u8::try_from((x >> 6).clamp(0, 255)).unwrap_or(u8::MAX);
        let luma = u32::from(y.saturating_sub(self.y_floor)) << 8;
        let yv = i32::try_from((luma * u32::from(self.y_mul)) >> 16).unwrap_or(i32::MAX) + 32;
        let (u, v) = ((i32::from(u) - 128) << 8, (i32::from(v) - 128) << 8);
        [
            to_u8(sat(yv + mulhrs(v, self.r_v))),
            to_u8(sat(sat(yv + mulhrs(u, self.g_u)) + mulhrs(v, self.g_v))),
            to_u8(sat(yv + mulhrs(u, self.b_u))),
        ]
    }

    /// Scalar conversion of whole pixel pairs: `src` holds `Y0 U Y1 V` groups, `out` six
    /// bytes for each.
    pub fn convert_scalar(&self, src: &[u8], out: &mut [u8]) {
        for (rgb, yuyv) in out.chunks_exact_mut(6).zip(src.chunks_exact(4)) {
            rgb[..3].copy_from_slice(&self.pixel(yuyv[0], yuyv[1], yuyv[3]));
            rgb[3..].copy_from_slice(&self.pixel(yuyv[2], yuyv[1], yuyv[3]));
        }
    }
}

/// Whether this CPU runs the vector kernel (AVX-512F, AVX-512BW and AVX-512VBMI).
#[must_use]
pub fn avx512_available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bw")
            && std::arch::is_x86_feature_detected!("avx512vbmi")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Converts `min(src.len() / 4, out.len() / 6)` pixel pairs with the AVX-512 kernel (the tail
/// of fewer than 64 pixels with [`Coefficients::convert_scalar`]). Returns `false`, leaving `out`
/// untouched, when [`avx512_available`] is false.
pub fn convert_avx512(coefficients: &Coefficients, src: &[u8], out: &mut [u8]) -> bool {
    if !avx512_available() {
        return false;
    }
    let pairs = (src.len() / 4).min(out.len() / 6);
    let blocks = pairs * 2 / BLOCK_PX;
    let (src_blocks, src_tail) = src[..pairs * 4].split_at(blocks * BLOCK_PX * 2);
    let (out_blocks, out_tail) = out[..pairs * 6].split_at_mut(blocks * BLOCK_PX * 3);
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the CPU supports every target feature `convert_blocks` enables (checked by
    // `avx512_available` above); the function touches memory only through the two slices.
    unsafe {
        convert_blocks(coefficients, src_blocks, out_blocks);
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (src_blocks, out_blocks);
    coefficients.convert_scalar(src_tail, out_tail);
    true
}

/// Byte position of pixel `pixel` (0..64) in `packus_epi16(a, b)` of the two 32-pixel halves:
/// 128-bit lane `l` holds pixels `8l..8l+8` of `a`, then the same of `b`.
const fn packed_position(pixel: usize) -> usize {
    let (half, k) = (pixel / 32, pixel % 32);
    16 * (k / 8) + 8 * half + k % 8
}

/// For output vector `chunk` (bytes `64·chunk..`): indices into (R, G) for `permutex2var`,
/// indices into B, and the mask of the bytes that take B.
const fn interleave_tables(chunk: usize) -> ([u8; 64], [u8; 64], u64) {
    let mut rg = [0u8; 64];
    let mut b = [0u8; 64];
    let mut mask = 0u64;
    let mut o = 0;
    while o < 64 {
        let byte = 64 * chunk + o;
        #[expect(
            clippy::cast_possible_truncation,
            reason = "positions are below 64, plus the 64 that selects the second table"
        )]
        let position = packed_position(byte / 3) as u8;
        match byte % 3 {
            0 => rg[o] = position,
            1 => rg[o] = position | 64,
            _ => {
                b[o] = position;
                mask |= 1 << o;
            }
        }
        o += 1;
    }
    (rg, b, mask)
}

const INTERLEAVE: [([u8; 64], [u8; 64], u64); 3] = [
    interleave_tables(0),
    interleave_tables(1),
    interleave_tables(2),
];

/// `pshufb` indices putting the `U` (`offset` 1) or `V` (`offset` 3) byte of each pixel pair into
/// the high byte of both of its 16-bit lanes (0x80 zeroes the low byte).
const fn chroma_shuffle(offset: u8) -> [u8; 64] {
    let mut t = [0x80u8; 64];
    let mut i = 0;
    while i < 64 {
        #[expect(clippy::cast_possible_truncation, reason = "i % 16 is below 16")]
        let pair_start = (i % 16 / 4 * 4) as u8;
        t[i + 1] = pair_start + offset;
        t[i + 3] = pair_start + offset;
        i += 4;
    }
    t
}

const SHUFFLE_U: [u8; 64] = chroma_shuffle(1);
const SHUFFLE_V: [u8; 64] = chroma_shuffle(3);

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn load(bytes: &[u8; 64]) -> __m512i {
    // SAFETY: reads exactly the 64 bytes of `bytes`; `loadu` has no alignment requirement.
    unsafe { _mm512_loadu_si512(bytes.as_ptr().cast()) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn store(bytes: &mut [u8; 64], value: __m512i) {
    // SAFETY: writes exactly the 64 bytes of `bytes`; `storeu` has no alignment requirement.
    unsafe { _mm512_storeu_si512(bytes.as_mut_ptr().cast(), value) }
}

#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct Vectors {
    y_floor: __m512i,
    chroma_flip: __m512i,
    y_mul: __m512i,
    round: __m512i,
    r_v: __m512i,
    g_u: __m512i,
    g_v: __m512i,
    b_u: __m512i,
    shuffle_u: __m512i,
    shuffle_v: __m512i,
}

/// R, G, B of the 32 pixels in 64 bytes of YUYV, as 16-bit lanes not yet clamped to 0..=255.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw")]
#[expect(
    clippy::many_single_char_names,
    reason = "the textbook channel names Y, U, V, R, G, B"
)]
fn channels(k: &Vectors, yuyv: __m512i) -> [__m512i; 3] {
    let a = _mm512_xor_si512(_mm512_subs_epu8(yuyv, k.y_floor), k.chroma_flip);
    let y = _mm512_slli_epi16::<8>(a);
    let u = _mm512_shuffle_epi8(a, k.shuffle_u);
    let v = _mm512_shuffle_epi8(a, k.shuffle_v);
    let yv = _mm512_add_epi16(_mm512_mulhi_epu16(y, k.y_mul), k.round);
    let r = _mm512_adds_epi16(yv, _mm512_mulhrs_epi16(v, k.r_v));
    let g = _mm512_adds_epi16(
        _mm512_adds_epi16(yv, _mm512_mulhrs_epi16(u, k.g_u)),
        _mm512_mulhrs_epi16(v, k.g_v),
    );
    let b = _mm512_adds_epi16(yv, _mm512_mulhrs_epi16(u, k.b_u));
    [
        _mm512_srai_epi16::<6>(r),
        _mm512_srai_epi16::<6>(g),
        _mm512_srai_epi16::<6>(b),
    ]
}

/// Converts whole 64-pixel blocks: `src.len()` must be `128·n` and `out.len()` `192·n`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512vbmi")]
#[expect(
    clippy::cast_possible_wrap,
    reason = "bit patterns handed to set1_epi16"
)]
#[expect(
    clippy::many_single_char_names,
    reason = "the textbook channel names R, G, B"
)]
fn convert_blocks(c: &Coefficients, src: &[u8], out: &mut [u8]) {
    let k = Vectors {
        y_floor: _mm512_set1_epi16(i16::from(c.y_floor)),
        chroma_flip: _mm512_set1_epi16(i16::MIN),
        y_mul: _mm512_set1_epi16(c.y_mul as i16),
        round: _mm512_set1_epi16(32),
        r_v: _mm512_set1_epi16(c.r_v),
        g_u: _mm512_set1_epi16(c.g_u),
        g_v: _mm512_set1_epi16(c.g_v),
        b_u: _mm512_set1_epi16(c.b_u),
        shuffle_u: load(&SHUFFLE_U),
        shuffle_v: load(&SHUFFLE_V),
    };
    let tables = INTERLEAVE.map(|(rg, b, mask)| (load(&rg), load(&b), mask));
    let (src_vectors, _) = src.as_chunks::<64>();
    let (out_vectors, _) = out.as_chunks_mut::<64>();
    for (yuyv, rgb) in src_vectors
        .chunks_exact(2)
        .zip(out_vectors.chunks_exact_mut(3))
    {
        let [r0, g0, b0] = channels(&k, load(&yuyv[0]));
        let [r1, g1, b1] = channels(&k, load(&yuyv[1]));
        let r = _mm512_packus_epi16(r0, r1);
        let g = _mm512_packus_epi16(g0, g1);
        let b = _mm512_packus_epi16(b0, b1);
        for (dst, &(rg_index, b_index, mask)) in rgb.iter_mut().zip(&tables) {
            let rg = _mm512_permutex2var_epi8(r, rg_index, g);
            store(dst, _mm512_mask_permutexvar_epi8(rg, mask, b_index, b));
        }
    }
}

/// The exact BT.601 limited-range conversion of one pixel (`OpenCV`'s formula: luma clamped to
/// the range floor), for the tests of this module and of `convert`.
#[cfg(test)]
pub(crate) fn bt601_limited_reference(y: u8, u: u8, v: u8) -> [f64; 3] {
    let l = f64::from(y.max(16) - 16) * 255.0 / 219.0;
    let cb = (f64::from(u) - 128.0) * 255.0 / 224.0;
    let cr = (f64::from(v) - 128.0) * 255.0 / 224.0;
    [
        l + 1.402 * cr,
        l - 0.344_136 * cb - 0.714_136 * cr,
        l + 1.772 * cb,
    ]
    .map(|x| x.clamp(0.0, 255.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalar_is_within_one_of_the_exact_formula_for_every_yuv_triple() {
        let c = Coefficients::new(false, false);
        let mut worst = 0.0f64;
        for y in 0..=255u8 {
            for u in 0..=255u8 {
                for v in 0..=255u8 {
                    let got = c.pixel(y, u, v);
                    let want = bt601_limited_reference(y, u, v);
                    for ch in 0..3 {
                        worst = worst.max((f64::from(got[ch]) - want[ch]).abs());
                    }
                }
            }
        }
        assert!(worst <= 1.0, "largest error {worst}");
    }

    #[test]
    fn vector_kernel_equals_scalar_for_every_yuv_triple() {
        if !avx512_available() {
            eprintln!("skipped: this CPU has no AVX-512BW/VBMI");
            return;
        }
        for (full, bt709) in [(false, false), (true, false), (false, true), (true, true)] {
            let c = Coefficients::new(full, bt709);
            // One frame per V value: every (U, Y) with the second pixel's luma reversed, so both
            // pixel positions of a pair see every luma; 65536 pairs is 1024 blocks, no tail.
            // Every V for BT.601 limited range (what webcams send), every 15th for the others.
            let step = if (full, bt709) == (false, false) {
                1
            } else {
                15
            };
            for v in (0..=255u8).step_by(step) {
                let src: Vec<u8> = (0..=255u8)
                    .flat_map(|u| (0..=255u8).flat_map(move |y| [y, u, 255 - y, v]))
                    .collect();
                let mut simd = vec![0u8; src.len() / 4 * 6];
                let mut scalar = vec![1u8; simd.len()];
                assert!(convert_avx512(&c, &src, &mut simd));
                c.convert_scalar(&src, &mut scalar);
                if let Some(i) = (0..simd.len()).find(|&i| simd[i] != scalar[i]) {
                    let pair = &src[i / 6 * 4..][..4];
                    panic!(
                        "full {full} bt709 {bt709}: byte {i} (pair {pair:?}, channel {}): vector {} scalar {}",
                        i % 3,
                        simd[i],
                        scalar[i]
                    );
                }
            }
        }
    }

    #[test]
    fn vector_kernel_handles_tails_and_leaves_the_rest_of_out_alone() {
        if !avx512_available() {
            eprintln!("skipped: this CPU has no AVX-512BW/VBMI");
            return;
        }
        let c = Coefficients::new(false, false);
        let mut state = 0x9e37_79b9_7f4a_7c15_u64;
        for pairs in [0usize, 1, 31, 32, 33, 95, 160, 1000] {
            let src: Vec<u8> = (0..pairs * 4)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 7;
                    state ^= state << 17;
                    state.to_le_bytes()[3]
                })
                .collect();
            let mut simd = vec![7u8; pairs * 6 + 5];
            let mut scalar = simd.clone();
            assert!(convert_avx512(&c, &src, &mut simd));
            c.convert_scalar(&src, &mut scalar);
            assert_eq!(simd, scalar, "{pairs} pairs");
            assert_eq!(&simd[pairs * 6..], &[7; 5]);
        }
    }

    #[test]
    fn interleave_tables_cover_every_channel_of_every_pixel_once() {
        let mut seen = [[false; 3]; 64];
        for (chunk, (rg, b, mask)) in INTERLEAVE.iter().enumerate() {
            for o in 0..64 {
                let byte = 64 * chunk + o;
                let (pixel, channel) = (byte / 3, byte % 3);
                let taken_from_b = mask >> o & 1 == 1;
                assert_eq!(taken_from_b, channel == 2);
                let index = if taken_from_b { b[o] } else { rg[o] };
                assert_eq!(usize::from(index >> 6), usize::from(channel == 1));
                assert_eq!(usize::from(index & 63), packed_position(pixel));
                assert!(!seen[pixel][channel]);
                seen[pixel][channel] = true;
            }
        }
        let mut positions: Vec<usize> = (0..64).map(packed_position).collect();
        positions.sort_unstable();
        assert_eq!(positions, (0..64).collect::<Vec<_>>());
    }
}
