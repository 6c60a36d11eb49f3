//! Layout computation and validation of focal-stack messages.

use focusd_core::format::SliceFormat;
use focusd_core::geometry::{Intrinsics, RigidTransform};
use focusd_core::optics::LensModel;

use crate::{
    align_up, bytes_per_pixel, fourcc_name, BlockRef, SliceMeta, StackHeader, FLAG_DEPTH,
    FLAG_DEPTH_MISSING, FLAG_DEPTH_POSE, FLAG_GROUND_TRUTH, FLAG_INTRINSICS, FLAG_LENS,
    LAYOUT_VERSION, MAX_IMAGE_SIDE, MAX_SLICES, STACK_MAGIC,
};

/// Why a stack message was rejected. Every variant names the field and the values involved.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StackError {
    /// Not a focusd stack at all.
    #[error("stack header magic is {found:#010x}, expected {expected:#010x} (\"FDST\"): the publisher is not a focusd stack producer")]
    BadMagic {
        /// Magic found.
        found: u32,
        /// Magic expected.
        expected: u32,
    },
    /// Produced by another version of focusd.
    #[error("stack layout version {found} is not supported by this reader (it reads version {supported}); run daemon and consumers from the same focusd release")]
    UnsupportedVersion {
        /// Version found.
        found: u32,
        /// Version this reader implements.
        supported: u32,
    },
    /// A geometry field is out of range.
    #[error("stack header field `{field}` is {value}, outside the accepted range {range}")]
    OutOfRange {
        /// Field name.
        field: &'static str,
        /// Value found.
        value: u64,
        /// Accepted range, as text.
        range: &'static str,
    },
    /// Unknown pixel format.
    #[error("stack pixel format {0} is not supported (expected RGB3 or YUYV)")]
    PixelFormat(String),
    /// Row stride smaller than a row.
    #[error(
        "stack row stride {stride} bytes is smaller than a row of {width} pixels × {bpp} bytes"
    )]
    Stride {
        /// Stride found.
        stride: u32,
        /// Width.
        width: u32,
        /// Bytes per pixel.
        bpp: u32,
    },
    /// A block's length does not match the geometry.
    #[error("stack block `{block}` is {found} bytes long, but its geometry needs {expected}")]
    BlockLength {
        /// Block name.
        block: &'static str,
        /// Length found.
        found: u64,
        /// Length expected.
        expected: u64,
    },
    /// A block extends past the payload or is misaligned.
    #[error("stack block `{block}` at offset {offset} with length {length} does not fit a payload of {payload_len} bytes aligned to 64")]
    BlockBounds {
        /// Block name.
        block: &'static str,
        /// Offset.
        offset: u64,
        /// Length.
        length: u64,
        /// Payload length.
        payload_len: u64,
    },
    /// Two blocks overlap.
    #[error("stack blocks `{0}` and `{1}` overlap")]
    Overlap(&'static str, &'static str),
    /// A flag promises a block the table leaves empty, or the reverse.
    #[error("stack block `{block}` is {state} but its flag says {flag}")]
    FlagMismatch {
        /// Block name.
        block: &'static str,
        /// "present" or "absent".
        state: &'static str,
        /// "set" or "clear".
        flag: &'static str,
    },
    /// [`FLAG_DEPTH`] and [`FLAG_DEPTH_MISSING`] are both set.
    #[error(
        "stack flags say both that depth is present (FLAG_DEPTH) and that it is missing \
         (FLAG_DEPTH_MISSING): the publisher is broken"
    )]
    DepthFlags,
    /// The payload is not 4-byte aligned in memory, so f32 blocks cannot be viewed in place.
    #[error(
        "stack payload is not 4-byte aligned in memory, so its f32 blocks cannot be read in place"
    )]
    Misaligned,
}

/// Where every block of a stack payload sits ([`StackLayout::blocks`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StackBlocks {
    /// The slices.
    pub slices: BlockRef,
    /// Depth-sensor depth (empty without a depth sensor).
    pub depth: BlockRef,
    /// Valid frames per depth pixel (empty without a depth sensor).
    pub depth_valid_frames: BlockRef,
    /// Ground truth (empty unless simulated).
    pub ground_truth: BlockRef,
    /// Total payload bytes.
    pub payload_len: u64,
}

/// Geometry of one stack, from which every offset follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StackLayout {
    /// Number of slices.
    pub slice_count: u32,
    /// Slice width, pixels.
    pub width: u32,
    /// Slice height, pixels.
    pub height: u32,
    /// Bytes per row.
    pub row_stride_bytes: u32,
    /// Pixel format fourcc.
    pub pixel_format: u32,
    /// Depth-sensor image size, when a depth block is carried.
    pub depth_size: Option<(u32, u32)>,
    /// Whether a ground-truth block (width × height f32) is carried.
    pub ground_truth: bool,
}

impl StackLayout {
    /// Bytes of one slice.
    #[must_use]
    pub fn slice_bytes(&self) -> u64 {
        u64::from(self.row_stride_bytes) * u64::from(self.height)
    }

    /// The block table and the total payload length.
    ///
    /// # Errors
    /// [`StackError`] when the geometry is out of range.
    pub fn blocks(&self) -> Result<StackBlocks, StackError> {
        check_geometry(
            self.slice_count,
            self.width,
            self.height,
            self.row_stride_bytes,
            self.pixel_format,
        )?;
        let slices_len = self.slice_bytes() * u64::from(self.slice_count);
        let slices = BlockRef {
            offset: 0,
            length: slices_len,
        };
        let mut end = slices_len;
        let next = |end: u64, length: u64| {
            let offset = align_up(end).ok_or(StackError::OutOfRange {
                field: "payload length",
                value: end,
                range: "< 2^64",
            })?;
            Ok::<_, StackError>(BlockRef { offset, length })
        };
        let mut depth = BlockRef::default();
        let mut depth_valid_frames = BlockRef::default();
        if let Some((w, h)) = self.depth_size {
            check_side("depth_meta.width", w)?;
            check_side("depth_meta.height", h)?;
            let pixels = u64::from(w) * u64::from(h);
            depth = next(end, pixels * 4)?;
            end = depth.offset + depth.length;
            depth_valid_frames = next(end, pixels * 2)?;
            end = depth_valid_frames.offset + depth_valid_frames.length;
        }
        let mut gt = BlockRef::default();
        if self.ground_truth {
            let offset = align_up(end).ok_or(StackError::OutOfRange {
                field: "payload length",
                value: end,
                range: "< 2^64",
            })?;
            gt = BlockRef {
                offset,
                length: u64::from(self.width) * u64::from(self.height) * 4,
            };
            end = offset + gt.length;
        }
        Ok(StackBlocks {
            slices,
            depth,
            depth_valid_frames,
            ground_truth: gt,
            payload_len: end,
        })
    }

    /// Total payload bytes.
    ///
    /// # Errors
    /// [`StackError`] when the geometry is out of range.
    pub fn payload_len(&self) -> Result<u64, StackError> {
        Ok(self.blocks()?.payload_len)
    }

    /// Writes geometry, block table and the matching flags into `header` (leaving every other
    /// field as it is).
    ///
    /// # Errors
    /// [`StackError`] when the geometry is out of range.
    pub fn write_into(&self, header: &mut StackHeader) -> Result<(), StackError> {
        let b = self.blocks()?;
        header.magic = STACK_MAGIC;
        header.layout_version = LAYOUT_VERSION;
        header.slice_count = self.slice_count;
        header.width = self.width;
        header.height = self.height;
        header.row_stride_bytes = self.row_stride_bytes;
        header.pixel_format = self.pixel_format;
        header.slices = b.slices;
        header.depth = b.depth;
        header.depth_valid_frames = b.depth_valid_frames;
        header.ground_truth = b.ground_truth;
        header.flags &= !(FLAG_DEPTH | FLAG_GROUND_TRUTH | FLAG_DEPTH_MISSING);
        if let Some((w, h)) = self.depth_size {
            header.flags |= FLAG_DEPTH;
            header.depth_meta.width = w;
            header.depth_meta.height = h;
        }
        if self.ground_truth {
            header.flags |= FLAG_GROUND_TRUTH;
        }
        Ok(())
    }
}

fn check_side(field: &'static str, v: u32) -> Result<(), StackError> {
    if v == 0 || v > MAX_IMAGE_SIDE {
        return Err(StackError::OutOfRange {
            field,
            value: u64::from(v),
            range: "1..=8192",
        });
    }
    Ok(())
}

fn check_geometry(
    slice_count: u32,
    width: u32,
    height: u32,
    stride: u32,
    pixel_format: u32,
) -> Result<(), StackError> {
    if slice_count == 0 || slice_count as usize > MAX_SLICES {
        return Err(StackError::OutOfRange {
            field: "slice_count",
            value: u64::from(slice_count),
            range: "1..=64",
        });
    }
    check_side("width", width)?;
    check_side("height", height)?;
    let bpp = bytes_per_pixel(pixel_format)
        .ok_or_else(|| StackError::PixelFormat(fourcc_name(pixel_format)))?;
    if u64::from(stride) < u64::from(width) * u64::from(bpp) {
        return Err(StackError::Stride { stride, width, bpp });
    }
    Ok(())
}

fn check_block(
    block: &'static str,
    r: BlockRef,
    expected_len: u64,
    payload_len: u64,
) -> Result<(), StackError> {
    if r.length != expected_len {
        return Err(StackError::BlockLength {
            block,
            found: r.length,
            expected: expected_len,
        });
    }
    let fits = r
        .offset
        .checked_add(r.length)
        .is_some_and(|end| end <= payload_len);
    if !fits || !r.offset.is_multiple_of(crate::PAYLOAD_ALIGNMENT as u64) {
        return Err(StackError::BlockBounds {
            block,
            offset: r.offset,
            length: r.length,
            payload_len,
        });
    }
    Ok(())
}

fn check_flagged(block: &'static str, flag_set: bool, r: BlockRef) -> Result<bool, StackError> {
    match (flag_set, r.length != 0 || r.offset != 0) {
        (true, false) => Err(StackError::FlagMismatch {
            block,
            state: "absent",
            flag: "set",
        }),
        (false, true) => Err(StackError::FlagMismatch {
            block,
            state: "present",
            flag: "clear",
        }),
        (present, _) => Ok(present),
    }
}

fn overlaps(a: BlockRef, b: BlockRef) -> bool {
    a.length != 0
        && b.length != 0
        && a.offset < b.offset + b.length
        && b.offset < a.offset + a.length
}

impl StackHeader {
    /// Checks magic, version, geometry and every block against `payload_len` bytes.
    ///
    /// # Errors
    /// [`StackError`] naming the first field that is wrong.
    pub fn validate(&self, payload_len: usize) -> Result<(), StackError> {
        if self.magic != STACK_MAGIC {
            return Err(StackError::BadMagic {
                found: self.magic,
                expected: STACK_MAGIC,
            });
        }
        if self.layout_version != LAYOUT_VERSION {
            return Err(StackError::UnsupportedVersion {
                found: self.layout_version,
                supported: LAYOUT_VERSION,
            });
        }
        check_geometry(
            self.slice_count,
            self.width,
            self.height,
            self.row_stride_bytes,
            self.pixel_format,
        )?;
        let payload_len = payload_len as u64;
        let slices_len =
            u64::from(self.row_stride_bytes) * u64::from(self.height) * u64::from(self.slice_count);
        check_block("slices", self.slices, slices_len, payload_len)?;
        let depth = self.flags & FLAG_DEPTH != 0;
        if depth && self.flags & FLAG_DEPTH_MISSING != 0 {
            return Err(StackError::DepthFlags);
        }
        let present = check_flagged("depth", depth, self.depth)?;
        check_flagged("depth_valid_frames", depth, self.depth_valid_frames)?;
        if present {
            check_side("depth_meta.width", self.depth_meta.width)?;
            check_side("depth_meta.height", self.depth_meta.height)?;
            let pixels = u64::from(self.depth_meta.width) * u64::from(self.depth_meta.height);
            check_block("depth", self.depth, pixels * 4, payload_len)?;
            check_block(
                "depth_valid_frames",
                self.depth_valid_frames,
                pixels * 2,
                payload_len,
            )?;
        }
        if check_flagged(
            "ground_truth",
            self.flags & FLAG_GROUND_TRUTH != 0,
            self.ground_truth,
        )? {
            let len = u64::from(self.width) * u64::from(self.height) * 4;
            check_block("ground_truth", self.ground_truth, len, payload_len)?;
        }
        let blocks = [
            ("slices", self.slices),
            ("depth", self.depth),
            ("depth_valid_frames", self.depth_valid_frames),
            ("ground_truth", self.ground_truth),
        ];
        for (i, (na, a)) in blocks.iter().enumerate() {
            for (nb, b) in &blocks[i + 1..] {
                if overlaps(*a, *b) {
                    return Err(StackError::Overlap(na, nb));
                }
            }
        }
        Ok(())
    }
}

/// A validated, borrowed view of one stack message.
#[derive(Debug, Clone, Copy)]
pub struct StackView<'a> {
    header: &'a StackHeader,
    payload: &'a [u8],
}

impl<'a> StackView<'a> {
    /// Validates `header` against `payload` and returns a view.
    ///
    /// # Errors
    /// [`StackError`] when the message is malformed or truncated.
    pub fn new(header: &'a StackHeader, payload: &'a [u8]) -> Result<Self, StackError> {
        header.validate(payload.len())?;
        if header.flags & (FLAG_DEPTH | FLAG_GROUND_TRUTH) != 0
            && payload.as_ptr().align_offset(4) != 0
        {
            return Err(StackError::Misaligned);
        }
        Ok(Self { header, payload })
    }

    /// The header.
    #[must_use]
    pub fn header(&self) -> &'a StackHeader {
        self.header
    }

    /// Number of slices.
    #[must_use]
    pub fn len(&self) -> usize {
        self.header.slice_count as usize
    }

    /// Always false: a valid stack has at least one slice.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The whole slices block.
    #[must_use]
    pub fn slices_bytes(&self) -> &'a [u8] {
        block(self.payload, self.header.slices)
    }

    /// Slice `i` (`row_stride_bytes * height` bytes), or `None` past the end.
    #[must_use]
    pub fn slice(&self, i: usize) -> Option<&'a [u8]> {
        if i >= self.len() {
            return None;
        }
        let n = usize::try_from(self.header.slices.length).ok()? / self.len();
        self.slices_bytes().get(i * n..(i + 1) * n)
    }

    /// Slice `i` with its rows packed (`width × bytes per pixel` each, the stride's padding
    /// left out): borrowed when the rows have no padding, copied otherwise; `None` past the
    /// end.
    #[must_use]
    pub fn packed_slice(&self, i: usize) -> Option<std::borrow::Cow<'a, [u8]>> {
        let s = self.slice(i)?;
        let h = self.header;
        let row = h.width as usize * self.slice_format().bytes_per_pixel();
        let stride = h.row_stride_bytes as usize;
        if stride == row {
            return Some(std::borrow::Cow::Borrowed(s));
        }
        Some(std::borrow::Cow::Owned(
            s.chunks(stride.max(1))
                .take(h.height as usize)
                .flat_map(|r| r.get(..row).unwrap_or(r).iter().copied())
                .collect(),
        ))
    }

    /// Metadata of the valid slices.
    #[must_use]
    pub fn slice_meta(&self) -> &'a [SliceMeta] {
        &self.header.slice_meta[..self.len()]
    }

    /// Depth-sensor depth in metres, when present.
    #[must_use]
    pub fn depth_m(&self) -> Option<&'a [f32]> {
        (self.header.flags & FLAG_DEPTH != 0)
            .then(|| as_f32(block(self.payload, self.header.depth)))
    }

    /// Per depth pixel, how many of the sweep's depth frames were valid there, when the stack
    /// carries depth.
    #[must_use]
    pub fn depth_valid_frames(&self) -> Option<&'a [u16]> {
        (self.header.flags & FLAG_DEPTH != 0)
            .then(|| as_u16(block(self.payload, self.header.depth_valid_frames)))
    }

    /// Exact webcam-frame depth in metres, when present (simulator).
    #[must_use]
    pub fn ground_truth_m(&self) -> Option<&'a [f32]> {
        (self.header.flags & FLAG_GROUND_TRUTH != 0)
            .then(|| as_f32(block(self.payload, self.header.ground_truth)))
    }

    /// The whole payload.
    #[must_use]
    pub fn payload(&self) -> &'a [u8] {
        self.payload
    }

    /// The slices' pixel format (validated: RGB24 or YUYV).
    #[must_use]
    pub fn slice_format(&self) -> SliceFormat {
        SliceFormat::from_fourcc(self.header.pixel_format).unwrap_or_default()
    }

    /// Whether the slices are packed RGB24 (`[H][W][3]`, rows without padding): what the
    /// consumers that resize them read.
    #[must_use]
    pub fn is_packed_rgb24(&self) -> bool {
        self.slice_format() == SliceFormat::Rgb24
            && u64::from(self.header.row_stride_bytes) == 3 * u64::from(self.header.width)
    }

    /// The webcam intrinsics the stack carries ([`FLAG_INTRINSICS`]), at the slices' size.
    #[must_use]
    pub fn intrinsics(&self) -> Option<Intrinsics> {
        let k = Intrinsics::from(self.header.intrinsics);
        (self.header.flags & FLAG_INTRINSICS != 0 && k.is_usable() && k.width > 0 && k.height > 0)
            .then(|| k.scaled_to(self.header.width, self.header.height))
    }

    /// The lens focus model and its focus breathing per control unit ([`FLAG_LENS`]).
    #[must_use]
    pub fn lens(&self) -> Option<(LensModel, f64)> {
        (self.header.flags & FLAG_LENS != 0).then(|| {
            (
                LensModel::from(self.header.lens),
                self.header.lens.breathing_per_control,
            )
        })
    }

    /// The depth camera's intrinsics, when the stack carries depth.
    #[must_use]
    pub fn depth_intrinsics(&self) -> Option<Intrinsics> {
        (self.header.flags & FLAG_DEPTH != 0)
            .then(|| Intrinsics::from(self.header.depth_meta.ir_intrinsics))
    }

    /// `webcam_from_kinect`, when the stack carries depth and the pose is known
    /// ([`FLAG_DEPTH_POSE`]).
    #[must_use]
    pub fn depth_pose(&self) -> Option<RigidTransform> {
        (self.header.flags & (FLAG_DEPTH | FLAG_DEPTH_POSE) == FLAG_DEPTH | FLAG_DEPTH_POSE)
            .then(|| RigidTransform::from(self.header.depth_meta.webcam_from_kinect))
    }

    /// The focus control each slice was taken at, as the device read it back.
    #[must_use]
    pub fn focus_controls(&self) -> Vec<i32> {
        self.slice_meta().iter().map(|m| m.focus_readback).collect()
    }

    /// The nearest and farthest in-focus distance of the slices, metres, by the stack's lens
    /// model: the depth range the sweep can measure. `None` without a lens model or when no
    /// slice is focused at a finite distance (slices focused beyond infinity are left out).
    #[must_use]
    #[expect(
        clippy::cast_possible_truncation,
        reason = "distances of metres fit f32"
    )]
    pub fn in_focus_range_m(&self) -> Option<(f32, f32)> {
        let (lens, _) = self.lens()?;
        let finite = self.slice_meta().iter().filter_map(|m| {
            let d = lens.in_focus_distance_m(f64::from(m.focus_readback));
            (d.is_finite() && d > 0.0).then_some(d as f32)
        });
        finite.fold(None, |r, d| match r {
            None => Some((d, d)),
            Some((near, far)) => Some((near.min(d), far.max(d))),
        })
    }
}

/// A stack being written: its header (normally a local copy, stored into the sample when done)
/// and its payload (the loaned shared-memory sample, or a private buffer of the same layout),
/// validated together once, so that every block is written without an offset computed by
/// hand and an impossible layout is an error here, never a silently empty block.
///
/// The block table is taken from the header at construction; header fields changed later
/// through [`StackMut::header_mut`] (sequence, timestamps, metadata) do not move the blocks.
#[derive(Debug)]
pub struct StackMut<'a> {
    header: &'a mut StackHeader,
    payload: &'a mut [u8],
    slices: BlockRef,
    slice_len: usize,
    count: usize,
    depth: Option<(BlockRef, BlockRef)>,
    ground_truth: Option<BlockRef>,
}

impl<'a> StackMut<'a> {
    /// Validates `header` against `payload` (as a reader would) and returns the write view.
    ///
    /// # Errors
    /// [`StackError`] when the header does not describe this payload, or the payload is not
    /// 4-byte aligned while it carries `f32` blocks.
    pub fn new(header: &'a mut StackHeader, payload: &'a mut [u8]) -> Result<Self, StackError> {
        header.validate(payload.len())?;
        if header.flags & (FLAG_DEPTH | FLAG_GROUND_TRUTH) != 0
            && payload.as_ptr().align_offset(4) != 0
        {
            return Err(StackError::Misaligned);
        }
        let count = header.slice_count as usize;
        #[expect(
            clippy::cast_possible_truncation,
            reason = "validate() has checked the block fits the payload, a usize"
        )]
        let slice_len = header.slices.length as usize / count;
        Ok(Self {
            slices: header.slices,
            slice_len,
            count,
            depth: (header.flags & FLAG_DEPTH != 0)
                .then_some((header.depth, header.depth_valid_frames)),
            ground_truth: (header.flags & FLAG_GROUND_TRUTH != 0).then_some(header.ground_truth),
            header,
            payload,
        })
    }

    /// The header.
    #[must_use]
    pub fn header(&self) -> &StackHeader {
        self.header
    }

    /// The header, to fill in the fields that do not describe the layout.
    pub fn header_mut(&mut self) -> &mut StackHeader {
        self.header
    }

    /// Number of slices.
    #[must_use]
    pub fn len(&self) -> usize {
        self.count
    }

    /// Always false: a valid stack has at least one slice.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Slice `i` (`row_stride_bytes * height` bytes), or `None` past the end.
    pub fn slice_mut(&mut self, i: usize) -> Option<&mut [u8]> {
        if i >= self.count {
            return None;
        }
        let slices = block_mut(self.payload, self.slices);
        slices.get_mut(i * self.slice_len..(i + 1) * self.slice_len)
    }

    /// The depth-sensor block (metres) and its valid-frame counts, when the layout carries
    /// them.
    pub fn depth_mut(&mut self) -> Option<(&mut [f32], &mut [u16])> {
        let (d, n) = self.depth?;
        // The blocks do not overlap (validated): split the payload between them.
        let (lo, hi) = self.payload.split_at_mut(usize::try_from(n.offset).ok()?);
        let depth = as_f32_mut(block_mut(lo, d));
        let counts = as_u16_mut(block_mut(
            hi,
            BlockRef {
                offset: 0,
                length: n.length,
            },
        ));
        Some((depth, counts))
    }

    /// Marks this stack's depth as missing ([`FLAG_DEPTH_MISSING`]): [`FLAG_DEPTH`] cleared and
    /// both depth blocks dropped from the table (their bytes stay, unreferenced).
    pub fn mark_depth_missing(&mut self) {
        self.depth = None;
        let h = &mut *self.header;
        h.flags = (h.flags & !FLAG_DEPTH) | FLAG_DEPTH_MISSING;
        h.depth = BlockRef::default();
        h.depth_valid_frames = BlockRef::default();
        h.depth_meta.frames_aggregated = 0;
    }

    /// The ground-truth block (metres), when the layout carries one.
    pub fn ground_truth_m_mut(&mut self) -> Option<&mut [f32]> {
        self.ground_truth
            .map(|r| as_f32_mut(block_mut(self.payload, r)))
    }

    /// The whole payload (for its checksum).
    #[must_use]
    pub fn payload(&self) -> &[u8] {
        self.payload
    }

    /// The whole payload, writable (to copy a complete stack in at once).
    pub fn payload_mut(&mut self) -> &mut [u8] {
        self.payload
    }
}

#[expect(
    clippy::cast_possible_truncation,
    reason = "validate() has checked offset + length <= payload.len(), a usize"
)]
fn block_mut(payload: &mut [u8], r: BlockRef) -> &mut [u8] {
    &mut payload[r.offset as usize..(r.offset + r.length) as usize]
}

fn as_u16_mut(bytes: &mut [u8]) -> &mut [u16] {
    // As for f32: 64-aligned offsets in a 4-aligned payload, even lengths by construction.
    bytemuck::cast_slice_mut(bytes)
}

fn as_u16(bytes: &[u8]) -> &[u16] {
    bytemuck::try_cast_slice(bytes).unwrap_or(&[])
}

fn as_f32_mut(bytes: &mut [u8]) -> &mut [f32] {
    // Offsets are multiples of 64 and the payload start was checked to be 4-aligned; length is
    // a multiple of 4 by construction.
    bytemuck::cast_slice_mut(bytes)
}

#[expect(
    clippy::cast_possible_truncation,
    reason = "validate() has checked offset + length <= payload.len(), a usize"
)]
fn block(payload: &[u8], r: BlockRef) -> &[u8] {
    &payload[r.offset as usize..(r.offset + r.length) as usize]
}

fn as_f32(bytes: &[u8]) -> &[f32] {
    // Offsets are multiples of 64 and the payload start was checked to be 4-aligned; length is
    // a multiple of 4 by construction. `cast_slice` re-checks both and cannot fail here.
    bytemuck::try_cast_slice(bytes).unwrap_or(&[])
}
