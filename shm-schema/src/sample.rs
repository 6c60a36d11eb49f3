//! Registered samples: what a learned depth model eats, published by `focus-register` on
//! `{prefix}/sample` (notified on `{prefix}/sample/ready`).
//!
//! A [`SampleHeader`] + `[u8]` payload of 64-byte aligned blocks:
//!
//! * `slices`: the stack's N slices cropped (`crop_*`) and resized to the model input,
//!   RGB24 `[N][input_height][input_width][3]`;
//! * `depth`: registered, cleaned depth-sensor depth at the model output,
//!   `f32` metres `[output_height][output_width]`, [`focusd_core::depthmap::INVALID_DEPTH_M`]
//!   where invalid;
//! * `mask`: `u8`, 1 where `depth` is valid, 0 elsewhere;
//! * `support`: `u16`, how many webcam pixels of each output pixel's footprint its depth
//!   averages;
//! * `full_depth` (flag [`SAMPLE_FLAG_FULL_DEPTH`]): the registered, cleaned depth over the
//!   crop at full webcam resolution, `f32 [crop_height][crop_width]`.
//!
//! The header carries the source stack's sequence and timestamps, the crop, the webcam
//! intrinsics of the full image, the lens model and each slice's focus control and in-focus
//! distance.

use iceoryx2::prelude::ZeroCopySend;

use crate::{
    align_up, BlockRef, CameraIntrinsics, LensMeta, LAYOUT_VERSION, MAX_IMAGE_SIDE, MAX_SLICES,
};

/// Magic of a [`SampleHeader`]: `b"FDSA"`.
pub const SAMPLE_MAGIC: u32 = u32::from_le_bytes(*b"FDSA");
/// The `full_depth` block is present.
pub const SAMPLE_FLAG_FULL_DEPTH: u32 = 1;
/// `lens` holds the stack's lens model.
pub const SAMPLE_FLAG_LENS: u32 = 1 << 1;

/// Header of a registered sample.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("focusd::SampleHeader")]
#[repr(C)]
pub struct SampleHeader {
    /// [`SAMPLE_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// Sequence of the source stack.
    pub source_sequence: u64,
    /// The source stack's sweep start, `CLOCK_MONOTONIC` ns.
    pub sweep_start_nanos: u64,
    /// The source stack's sweep end.
    pub sweep_end_nanos: u64,
    /// When the source stack was sent.
    pub stack_sent_nanos: u64,
    /// When this sample was sent.
    pub published_nanos: u64,
    /// Number of slices, 1..=[`MAX_SLICES`].
    pub slice_count: u32,
    /// `SAMPLE_FLAG_*` bits.
    pub flags: u32,
    /// Model input width, pixels.
    pub input_width: u32,
    /// Model input height.
    pub input_height: u32,
    /// Model output (depth) width.
    pub output_width: u32,
    /// Model output height.
    pub output_height: u32,
    /// Left column of the crop in the webcam image.
    pub crop_x0: u32,
    /// Top row of the crop.
    pub crop_y0: u32,
    /// Crop width, webcam pixels.
    pub crop_width: u32,
    /// Crop height.
    pub crop_height: u32,
    /// Output pixels whose depth is valid.
    pub valid_outputs: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// The resized slices.
    pub slices: BlockRef,
    /// Depth at the output size.
    pub depth: BlockRef,
    /// Validity mask at the output size.
    pub mask: BlockRef,
    /// Support count at the output size.
    pub support: BlockRef,
    /// Full-resolution depth over the crop (flag [`SAMPLE_FLAG_FULL_DEPTH`]).
    pub full_depth: BlockRef,
    /// Webcam intrinsics of the full image the crop is taken from.
    pub intrinsics: CameraIntrinsics,
    /// The lens model (flag [`SAMPLE_FLAG_LENS`]).
    pub lens: LensMeta,
    /// Focus control of each slice (as read back); the rest zero.
    pub focus_controls: [i32; MAX_SLICES],
    /// In-focus distance of each slice by the lens model, metres: +inf for a slice focused at
    /// or beyond infinity, 0 without a lens model.
    pub focus_distances_m: [f32; MAX_SLICES],
}

impl Default for SampleHeader {
    fn default() -> Self {
        Self {
            magic: SAMPLE_MAGIC,
            layout_version: LAYOUT_VERSION,
            source_sequence: 0,
            sweep_start_nanos: 0,
            sweep_end_nanos: 0,
            stack_sent_nanos: 0,
            published_nanos: 0,
            slice_count: 0,
            flags: 0,
            input_width: 0,
            input_height: 0,
            output_width: 0,
            output_height: 0,
            crop_x0: 0,
            crop_y0: 0,
            crop_width: 0,
            crop_height: 0,
            valid_outputs: 0,
            reserved: 0,
            slices: BlockRef::default(),
            depth: BlockRef::default(),
            mask: BlockRef::default(),
            support: BlockRef::default(),
            full_depth: BlockRef::default(),
            intrinsics: CameraIntrinsics::default(),
            lens: LensMeta::default(),
            focus_controls: [0; MAX_SLICES],
            focus_distances_m: [0.0; MAX_SLICES],
        }
    }
}

/// Why a sample message was rejected.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SampleError {
    /// Wrong magic.
    #[error(
        "sample header magic is {0:#010x}, expected \"FDSA\": the publisher is not focus-register"
    )]
    BadMagic(u32),
    /// Other version.
    #[error("sample layout version {found} is not supported by this reader (it reads version {supported}); run daemon and consumers from the same focusd release")]
    UnsupportedVersion {
        /// Found.
        found: u32,
        /// Supported.
        supported: u32,
    },
    /// A count or size out of range.
    #[error("sample header field `{field}` is {value}, outside {range}")]
    OutOfRange {
        /// Field.
        field: &'static str,
        /// Value.
        value: u64,
        /// Accepted range.
        range: &'static str,
    },
    /// A block does not match or fit.
    #[error("sample block `{block}` (offset {offset}, length {length}) does not match a {expected}-byte block at a 64-byte aligned offset inside a {payload_len}-byte payload")]
    Block {
        /// Block name.
        block: &'static str,
        /// Offset.
        offset: u64,
        /// Length.
        length: u64,
        /// Expected length.
        expected: u64,
        /// Payload length.
        payload_len: u64,
    },
    /// Blocks overlap.
    #[error("sample blocks `{0}` and `{1}` overlap")]
    Overlap(&'static str, &'static str),
    /// Flags this reader does not know.
    #[error("sample header flags {0:#x} hold bits this reader does not know")]
    Flags(u32),
    /// Payload not aligned for its `f32`/`u16` blocks.
    #[error(
        "sample payload is not 4-byte aligned in memory, so its f32 blocks cannot be read in place"
    )]
    Misaligned,
}

/// Geometry of a sample message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleLayout {
    /// Slices.
    pub slice_count: u32,
    /// Model input width.
    pub input_width: u32,
    /// Model input height.
    pub input_height: u32,
    /// Model output width.
    pub output_width: u32,
    /// Model output height.
    pub output_height: u32,
    /// The full-resolution depth block's size (the crop), when carried.
    pub full_depth: Option<(u32, u32)>,
}

/// The blocks of a sample payload and its length.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleBlocks {
    /// Slices.
    pub slices: BlockRef,
    /// Depth.
    pub depth: BlockRef,
    /// Mask.
    pub mask: BlockRef,
    /// Support.
    pub support: BlockRef,
    /// Full-resolution depth (empty when absent).
    pub full_depth: BlockRef,
    /// Payload bytes.
    pub payload_len: u64,
}

fn side(field: &'static str, v: u32) -> Result<u64, SampleError> {
    if (1..=MAX_IMAGE_SIDE).contains(&v) {
        Ok(u64::from(v))
    } else {
        Err(SampleError::OutOfRange {
            field,
            value: u64::from(v),
            range: "1..=8192",
        })
    }
}

impl SampleLayout {
    /// The block table.
    ///
    /// # Errors
    /// [`SampleError::OutOfRange`] for a size or count out of range.
    pub fn blocks(&self) -> Result<SampleBlocks, SampleError> {
        if self.slice_count == 0 || self.slice_count as usize > MAX_SLICES {
            return Err(SampleError::OutOfRange {
                field: "slice_count",
                value: u64::from(self.slice_count),
                range: "1..=64",
            });
        }
        let input =
            side("input_width", self.input_width)? * side("input_height", self.input_height)?;
        let output =
            side("output_width", self.output_width)? * side("output_height", self.output_height)?;
        let mut end = 0u64;
        let mut next = |len: u64| {
            // Sizes ≤ 64 · 8192² · 3 bytes: no overflow.
            let offset = align_up(end).unwrap_or(end);
            end = offset + len;
            BlockRef {
                offset,
                length: len,
            }
        };
        let slices = next(u64::from(self.slice_count) * input * 3);
        let depth = next(output * 4);
        let mask = next(output);
        let support = next(output * 2);
        let full_depth = match self.full_depth {
            Some((w, h)) => next(side("crop_width", w)? * side("crop_height", h)? * 4),
            None => BlockRef::default(),
        };
        Ok(SampleBlocks {
            slices,
            depth,
            mask,
            support,
            full_depth,
            payload_len: end,
        })
    }

    /// Writes magic, version, geometry, flag and block table into `header`.
    ///
    /// # Errors
    /// As [`SampleLayout::blocks`].
    pub fn write_into(&self, header: &mut SampleHeader) -> Result<(), SampleError> {
        let b = self.blocks()?;
        header.magic = SAMPLE_MAGIC;
        header.layout_version = LAYOUT_VERSION;
        header.slice_count = self.slice_count;
        header.input_width = self.input_width;
        header.input_height = self.input_height;
        header.output_width = self.output_width;
        header.output_height = self.output_height;
        header.slices = b.slices;
        header.depth = b.depth;
        header.mask = b.mask;
        header.support = b.support;
        header.full_depth = b.full_depth;
        header.flags &= !SAMPLE_FLAG_FULL_DEPTH;
        if let Some((w, h)) = self.full_depth {
            header.flags |= SAMPLE_FLAG_FULL_DEPTH;
            header.crop_width = w;
            header.crop_height = h;
        }
        Ok(())
    }
}

impl SampleHeader {
    /// The layout this header claims.
    fn layout(&self) -> SampleLayout {
        SampleLayout {
            slice_count: self.slice_count,
            input_width: self.input_width,
            input_height: self.input_height,
            output_width: self.output_width,
            output_height: self.output_height,
            full_depth: (self.flags & SAMPLE_FLAG_FULL_DEPTH != 0)
                .then_some((self.crop_width, self.crop_height)),
        }
    }

    /// Checks magic, version, sizes, flags and every block against `payload_len`.
    ///
    /// # Errors
    /// [`SampleError`] naming the first thing that is wrong.
    pub fn validate(&self, payload_len: usize) -> Result<(), SampleError> {
        if self.magic != SAMPLE_MAGIC {
            return Err(SampleError::BadMagic(self.magic));
        }
        if self.layout_version != LAYOUT_VERSION {
            return Err(SampleError::UnsupportedVersion {
                found: self.layout_version,
                supported: LAYOUT_VERSION,
            });
        }
        if self.flags & !(SAMPLE_FLAG_FULL_DEPTH | SAMPLE_FLAG_LENS) != 0 {
            return Err(SampleError::Flags(self.flags));
        }
        let expected = self.layout().blocks()?;
        let payload_len = payload_len as u64;
        let blocks = [
            ("slices", self.slices, expected.slices.length),
            ("depth", self.depth, expected.depth.length),
            ("mask", self.mask, expected.mask.length),
            ("support", self.support, expected.support.length),
            ("full_depth", self.full_depth, expected.full_depth.length),
        ];
        for (block, r, len) in blocks {
            let fits = r
                .offset
                .checked_add(r.length)
                .is_some_and(|e| e <= payload_len);
            let absent_ok = len == 0 && r == BlockRef::default();
            if !absent_ok && (r.length != len || !fits || !r.offset.is_multiple_of(64)) {
                return Err(SampleError::Block {
                    block,
                    offset: r.offset,
                    length: r.length,
                    expected: len,
                    payload_len,
                });
            }
        }
        for (i, (na, a, _)) in blocks.iter().enumerate() {
            for (nb, b, _) in &blocks[i + 1..] {
                if a.length != 0
                    && b.length != 0
                    && a.offset < b.offset + b.length
                    && b.offset < a.offset + a.length
                {
                    return Err(SampleError::Overlap(na, nb));
                }
            }
        }
        let outputs = u64::from(self.output_width) * u64::from(self.output_height);
        if u64::from(self.valid_outputs) > outputs {
            return Err(SampleError::OutOfRange {
                field: "valid_outputs",
                value: u64::from(self.valid_outputs),
                range: "0..=output_width·output_height",
            });
        }
        Ok(())
    }
}

#[expect(
    clippy::cast_possible_truncation,
    reason = "validate() has checked offset + length <= payload.len(), a usize"
)]
fn range(r: BlockRef) -> core::ops::Range<usize> {
    r.offset as usize..(r.offset + r.length) as usize
}

/// A validated, borrowed view of one sample.
#[derive(Debug, Clone, Copy)]
pub struct SampleView<'a> {
    header: &'a SampleHeader,
    payload: &'a [u8],
}

impl<'a> SampleView<'a> {
    /// Validates `header` against `payload`.
    ///
    /// # Errors
    /// [`SampleError`] when the message is malformed or the payload misaligned.
    pub fn new(header: &'a SampleHeader, payload: &'a [u8]) -> Result<Self, SampleError> {
        header.validate(payload.len())?;
        if payload.as_ptr().align_offset(4) != 0 {
            return Err(SampleError::Misaligned);
        }
        Ok(Self { header, payload })
    }

    /// The header.
    #[must_use]
    pub fn header(&self) -> &'a SampleHeader {
        self.header
    }

    /// The resized slices, RGB24 `[N][input_height][input_width][3]`.
    #[must_use]
    pub fn slices(&self) -> &'a [u8] {
        &self.payload[range(self.header.slices)]
    }

    /// Depth at the output size, metres.
    #[must_use]
    pub fn depth_m(&self) -> &'a [f32] {
        bytemuck::try_cast_slice(&self.payload[range(self.header.depth)]).unwrap_or(&[])
    }

    /// 1 where the depth is valid.
    #[must_use]
    pub fn mask(&self) -> &'a [u8] {
        &self.payload[range(self.header.mask)]
    }

    /// Webcam pixels each output depth averages.
    #[must_use]
    pub fn support(&self) -> &'a [u16] {
        bytemuck::try_cast_slice(&self.payload[range(self.header.support)]).unwrap_or(&[])
    }

    /// Full-resolution depth over the crop, when carried.
    #[must_use]
    pub fn full_depth_m(&self) -> Option<&'a [f32]> {
        (self.header.flags & SAMPLE_FLAG_FULL_DEPTH != 0).then(|| {
            bytemuck::try_cast_slice(&self.payload[range(self.header.full_depth)]).unwrap_or(&[])
        })
    }
}

/// The writable blocks of one sample (the loaned payload, validated with its header first).
#[derive(Debug)]
pub struct SampleMut<'a> {
    /// Resized slices.
    pub slices: &'a mut [u8],
    /// Depth at the output size.
    pub depth_m: &'a mut [f32],
    /// Validity mask.
    pub mask: &'a mut [u8],
    /// Support counts.
    pub support: &'a mut [u16],
    /// Full-resolution depth, when the layout carries it.
    pub full_depth_m: Option<&'a mut [f32]>,
}

impl<'a> SampleMut<'a> {
    /// Splits `payload` into the blocks `header` describes.
    ///
    /// # Errors
    /// [`SampleError`] when the header does not describe this payload or it is misaligned.
    pub fn new(header: &SampleHeader, payload: &'a mut [u8]) -> Result<Self, SampleError> {
        header.validate(payload.len())?;
        if payload.as_ptr().align_offset(4) != 0 {
            return Err(SampleError::Misaligned);
        }
        // The blocks are in this order, non-overlapping (validated): split off one by one.
        let mut rest = payload;
        let mut at = 0usize;
        let mut take = |r: BlockRef| -> &'a mut [u8] {
            let range = range(r);
            let tail = core::mem::take(&mut rest);
            let (_, tail) = tail.split_at_mut(range.start - at);
            let (block, tail) = tail.split_at_mut(range.len());
            rest = tail;
            at = range.end;
            block
        };
        let slices = take(header.slices);
        let depth_m = bytemuck::cast_slice_mut(take(header.depth));
        let mask = take(header.mask);
        let support = bytemuck::cast_slice_mut(take(header.support));
        let full_depth_m = (header.flags & SAMPLE_FLAG_FULL_DEPTH != 0)
            .then(|| bytemuck::cast_slice_mut(take(header.full_depth)));
        Ok(Self {
            slices,
            depth_m,
            mask,
            support,
            full_depth_m,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    type Mutation = Box<dyn Fn(&mut SampleHeader)>;

    fn layout() -> SampleLayout {
        SampleLayout {
            slice_count: 2,
            input_width: 4,
            input_height: 4,
            output_width: 3,
            output_height: 2,
            full_depth: Some((5, 5)),
        }
    }

    #[test]
    fn what_the_write_view_writes_the_read_view_reads_and_bad_headers_are_named() {
        let l = layout();
        let mut h = SampleHeader::default();
        l.write_into(&mut h).unwrap();
        let len = usize::try_from(l.blocks().unwrap().payload_len).unwrap();
        let mut words = vec![0u32; len.div_ceil(4)];
        let bytes: &mut [u8] = &mut bytemuck::cast_slice_mut(&mut words)[..len];
        {
            let w = SampleMut::new(&h, bytes).unwrap();
            assert_eq!(w.slices.len(), 2 * 4 * 4 * 3);
            w.slices[5] = 9;
            w.depth_m[2] = 1.5;
            w.mask[2] = 1;
            w.support[2] = 7;
            w.full_depth_m.unwrap()[24] = 2.5;
        }
        h.valid_outputs = 1;
        let v = SampleView::new(&h, bytes).unwrap();
        assert_eq!(v.slices()[5], 9);
        assert!((v.depth_m()[2] - 1.5).abs() < f32::EPSILON);
        assert_eq!((v.mask()[2], v.support()[2]), (1, 7));
        assert!((v.full_depth_m().unwrap()[24] - 2.5).abs() < f32::EPSILON);
        let cases: [(&str, Mutation); 7] = [
            ("magic", Box::new(|h| h.magic = 1)),
            ("version", Box::new(|h| h.layout_version = 1)),
            ("`slice_count`", Box::new(|h| h.slice_count = 65)),
            ("`depth`", Box::new(|h| h.depth.length += 4)),
            ("overlap", Box::new(|h| h.mask.offset = h.depth.offset)),
            ("flags", Box::new(|h| h.flags |= 1 << 9)),
            ("`valid_outputs`", Box::new(|h| h.valid_outputs = 7)),
        ];
        for (what, mutate) in cases {
            let mut bad = h;
            mutate(&mut bad);
            let msg = bad.validate(len).expect_err(what).to_string();
            assert!(
                msg.contains(what.trim_matches('`')) || what == "overlap" && msg.contains("`mask`"),
                "{what}: {msg}"
            );
        }
        assert!(matches!(
            h.validate(len - 1),
            Err(SampleError::Block {
                block: "full_depth",
                ..
            })
        ));
    }
}
