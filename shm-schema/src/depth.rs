//! Depth maps (from focus measures or a network) and the obstacle summary derived from them.
//!
//! Every depth producer publishes the same [`DepthHeader`] + `[u8]` payload on
//! `{prefix}/depth/{method}`: payload = `depth` block (`f32` metres, [`focusd_core::depthmap::INVALID_DEPTH_M`]
//! where invalid) followed by a `confidence` block (`f32` in `[0, 1]`, or
//! [`DEPTH_FARTHER_THAN_BOUND`] for a pixel known only to be farther than the header's
//! `far_bound_m`), each `width * height` values row-major, each 64-byte aligned.

use iceoryx2::prelude::ZeroCopySend;

use crate::{
    align_up, fixed_str, read_fixed_str, BlockRef, CameraIntrinsics, DEPTH_MAGIC, LAYOUT_VERSION,
    MAX_IMAGE_SIDE, OBSTACLE_MAGIC,
};

/// [`DepthHeader::flags`]: `far_bound_m` holds the lower bound of the pixels marked
/// [`DEPTH_FARTHER_THAN_BOUND`].
pub const DEPTH_FLAG_FAR_BOUND: u32 = 1;

/// The confidence of a pixel with no depth that is known to lie at least
/// [`DepthHeader::far_bound_m`] away (its focus is beyond the sweep's farthest slice); its
/// depth is [`focusd_core::depthmap::INVALID_DEPTH_M`] like any other pixel without a depth.
pub const DEPTH_FARTHER_THAN_BOUND: f32 = focusd_core::depthmap::FARTHER_THAN_BOUND;

/// Most bands an [`ObstacleScan`] carries.
pub const MAX_BANDS: usize = 32;

/// Header of a depth map.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend)]
#[type_name("focusd::DepthHeader")]
#[repr(C)]
pub struct DepthHeader {
    /// [`DEPTH_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// Sequence of the stack this depth map was computed from.
    pub source_sequence: u64,
    /// NUL-padded method name, e.g. `dff-sml` or `onnx`.
    pub method: [u8; 16],
    /// NUL-padded id of the model that made the map (`focusd.model_id` of an exported
    /// network: its name and a hash of its weights); empty for a classical method.
    pub model_id: [u8; 32],
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
    /// [`DEPTH_FLAG_FAR_BOUND`] or zero.
    pub flags: u32,
    /// With [`DEPTH_FLAG_FAR_BOUND`]: every pixel whose confidence is
    /// [`DEPTH_FARTHER_THAN_BOUND`] is at least this far, metres (finite, > 0); else zero.
    pub far_bound_m: f32,
    /// Nearest in-focus distance of the source sweep's slices, metres (the depth range the
    /// sweep can measure); zero when the stack carried no lens model.
    pub focus_near_m: f32,
    /// Farthest in-focus distance of the source sweep's slices, metres; zero without a lens.
    pub focus_far_m: f32,
    /// Depth block (`f32` metres).
    pub depth: BlockRef,
    /// Confidence block (`f32`, 0..1).
    pub confidence: BlockRef,
    /// When the source sweep started (its stack's `sweep_start_nanos`), `CLOCK_MONOTONIC` ns.
    pub sweep_start_nanos: u64,
    /// When the source sweep's last slice was captured, `CLOCK_MONOTONIC` ns.
    pub sweep_end_nanos: u64,
    /// When the source stack was sent (its `publish_nanos`), `CLOCK_MONOTONIC` ns.
    pub stack_sent_nanos: u64,
    /// When the producer received the stack.
    pub stack_received_nanos: u64,
    /// When the stack was in the method's input form (a network's input tensor filled; for
    /// depth from focus, when the computation started).
    pub preprocessed_nanos: u64,
    /// When the depth map was computed (a network: when inference returned).
    pub computed_nanos: u64,
    /// When this message was sent.
    pub published_nanos: u64,
    /// Intrinsics of the depth map's pixel grid (the webcam's, scaled if resized).
    pub intrinsics: CameraIntrinsics,
}

/// Why a depth message was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DepthError {
    /// Wrong magic.
    #[error("depth header magic is {0:#010x}, expected \"FDDP\": the publisher is not a focusd depth producer")]
    BadMagic(u32),
    /// Other version.
    #[error("depth layout version {found} is not supported by this reader (it reads version {supported})")]
    UnsupportedVersion {
        /// Found.
        found: u32,
        /// Supported.
        supported: u32,
    },
    /// Bad geometry.
    #[error("depth map size {width}×{height} is outside 1..=8192 per side")]
    Size {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// A block does not match or fit.
    #[error("depth block `{block}` (offset {offset}, length {length}) does not match a {expected}-byte block inside a {payload_len}-byte payload")]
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
    /// Payload not 4-byte aligned in memory.
    #[error(
        "depth payload is not 4-byte aligned in memory, so its f32 blocks cannot be read in place"
    )]
    Misaligned,
    /// Flags this reader does not know.
    #[error("depth header flags {0:#x} hold bits this reader does not know (it knows DEPTH_FLAG_FAR_BOUND = 1)")]
    Flags(u32),
    /// A far bound that is not a distance, or one without its flag.
    #[error("depth header far_bound_m is {0}: it must be a finite distance > 0 with DEPTH_FLAG_FAR_BOUND set and 0 without")]
    FarBound(f32),
    /// An in-focus range that is not one.
    #[error("depth header focus range is {near_m}..{far_m} m: it must be 0 < near ≤ far (finite), or both 0 when the sweep had no lens model")]
    FocusRange {
        /// `focus_near_m`.
        near_m: f32,
        /// `focus_far_m`.
        far_m: f32,
    },
    /// A sweep that ends before it starts.
    #[error("depth header sweep ends at {end_nanos} ns, before it starts at {start_nanos} ns")]
    Sweep {
        /// `sweep_start_nanos`.
        start_nanos: u64,
        /// `sweep_end_nanos`.
        end_nanos: u64,
    },
}

/// Geometry of a depth map message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DepthLayout {
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
}

impl DepthLayout {
    /// `(depth, confidence, payload_len)`.
    #[must_use]
    pub fn blocks(&self) -> (BlockRef, BlockRef, u64) {
        let n = u64::from(self.width) * u64::from(self.height) * 4;
        let depth = BlockRef {
            offset: 0,
            length: n,
        };
        // n ≤ 8192² · 4 so this cannot overflow.
        let conf_off = align_up(n).unwrap_or(n);
        let confidence = BlockRef {
            offset: conf_off,
            length: n,
        };
        (depth, confidence, conf_off + n)
    }

    /// Writes magic, version, geometry and block table into `header`.
    pub fn write_into(&self, header: &mut DepthHeader, method: &str) {
        let (depth, confidence, _) = self.blocks();
        header.magic = DEPTH_MAGIC;
        header.layout_version = LAYOUT_VERSION;
        header.method = fixed_str(method);
        header.width = self.width;
        header.height = self.height;
        header.depth = depth;
        header.confidence = confidence;
    }
}

impl DepthHeader {
    /// The method name.
    #[must_use]
    pub fn method(&self) -> String {
        read_fixed_str(&self.method)
    }

    /// The model id (empty for a classical method).
    #[must_use]
    pub fn model_id(&self) -> String {
        read_fixed_str(&self.model_id)
    }

    /// Copies what a depth map carries of its source stack: its sequence, sweep times, send
    /// time and in-focus range ([`crate::StackView::in_focus_range_m`]).
    pub fn set_source(&mut self, stack: &crate::StackView<'_>) {
        let h = stack.header();
        self.source_sequence = h.sequence;
        self.sweep_start_nanos = h.sweep_start_nanos;
        self.sweep_end_nanos = h.sweep_end_nanos;
        self.stack_sent_nanos = h.publish_nanos;
        let (near, far) = stack.in_focus_range_m().unwrap_or((0.0, 0.0));
        self.focus_near_m = near;
        self.focus_far_m = far;
    }

    /// The in-focus range of the source sweep, metres, when it had a lens model.
    #[must_use]
    pub fn focus_range_m(&self) -> Option<(f32, f32)> {
        (self.focus_far_m > 0.0).then_some((self.focus_near_m, self.focus_far_m))
    }

    /// The time the source stack stands for: the middle of its sweep, `CLOCK_MONOTONIC` ns
    /// ([`focusd_core::clock::sweep_middle_nanos`]).
    #[must_use]
    pub fn captured_nanos(&self) -> u64 {
        focusd_core::clock::sweep_middle_nanos(self.sweep_start_nanos, self.sweep_end_nanos)
    }

    /// The source facts' rules: a real in-focus range or none, a sweep that ends after it
    /// starts.
    fn validate_source(&self) -> Result<(), DepthError> {
        let (near, far) = (self.focus_near_m, self.focus_far_m);
        let none = near == 0.0 && far == 0.0;
        let range = near.is_finite() && far.is_finite() && near > 0.0 && near <= far;
        if !(none || range) {
            return Err(DepthError::FocusRange {
                near_m: near,
                far_m: far,
            });
        }
        if self.sweep_end_nanos < self.sweep_start_nanos {
            return Err(DepthError::Sweep {
                start_nanos: self.sweep_start_nanos,
                end_nanos: self.sweep_end_nanos,
            });
        }
        Ok(())
    }

    /// Sets the model id; longer than 32 bytes is truncated at a character boundary.
    pub fn set_model_id(&mut self, id: &str) {
        self.model_id = fixed_str(id);
    }

    /// Checks magic, version, size and blocks against `payload_len`.
    ///
    /// # Errors
    /// [`DepthError`] naming what is wrong.
    pub fn validate(&self, payload_len: usize) -> Result<(), DepthError> {
        if self.magic != DEPTH_MAGIC {
            return Err(DepthError::BadMagic(self.magic));
        }
        if self.layout_version != LAYOUT_VERSION {
            return Err(DepthError::UnsupportedVersion {
                found: self.layout_version,
                supported: LAYOUT_VERSION,
            });
        }
        let side_ok = |v: u32| (1..=MAX_IMAGE_SIDE).contains(&v);
        if !side_ok(self.width) || !side_ok(self.height) {
            return Err(DepthError::Size {
                width: self.width,
                height: self.height,
            });
        }
        let expected = u64::from(self.width) * u64::from(self.height) * 4;
        let payload_len = payload_len as u64;
        for (block, r) in [("depth", self.depth), ("confidence", self.confidence)] {
            let fits = r
                .offset
                .checked_add(r.length)
                .is_some_and(|e| e <= payload_len);
            if r.length != expected || !fits || !r.offset.is_multiple_of(64) {
                return Err(DepthError::Block {
                    block,
                    offset: r.offset,
                    length: r.length,
                    expected,
                    payload_len,
                });
            }
        }
        if self.flags & !DEPTH_FLAG_FAR_BOUND != 0 {
            return Err(DepthError::Flags(self.flags));
        }
        let bound_ok = if self.flags & DEPTH_FLAG_FAR_BOUND == 0 {
            self.far_bound_m == 0.0
        } else {
            self.far_bound_m.is_finite() && self.far_bound_m > 0.0
        };
        if !bound_ok {
            return Err(DepthError::FarBound(self.far_bound_m));
        }
        self.validate_source()?;
        let (d, c) = (self.depth, self.confidence);
        if d.offset < c.offset + c.length && c.offset < d.offset + d.length {
            return Err(DepthError::Block {
                block: "confidence",
                offset: c.offset,
                length: c.length,
                expected,
                payload_len,
            });
        }
        Ok(())
    }
}

/// A validated view of a depth message.
#[derive(Debug, Clone, Copy)]
pub struct DepthView<'a> {
    header: &'a DepthHeader,
    depth: &'a [f32],
    confidence: &'a [f32],
}

impl<'a> DepthView<'a> {
    /// Validates and views.
    ///
    /// # Errors
    /// [`DepthError`] when malformed.
    pub fn new(header: &'a DepthHeader, payload: &'a [u8]) -> Result<Self, DepthError> {
        header.validate(payload.len())?;
        let get = |r: BlockRef| -> Result<&'a [f32], DepthError> {
            let start = usize::try_from(r.offset).map_err(|_| DepthError::Misaligned)?;
            let end = usize::try_from(r.offset + r.length).map_err(|_| DepthError::Misaligned)?;
            bytemuck::try_cast_slice(&payload[start..end]).map_err(|_| DepthError::Misaligned)
        };
        Ok(Self {
            header,
            depth: get(header.depth)?,
            confidence: get(header.confidence)?,
        })
    }

    /// Header.
    #[must_use]
    pub fn header(&self) -> &'a DepthHeader {
        self.header
    }

    /// Depth in metres.
    #[must_use]
    pub fn depth_m(&self) -> &'a [f32] {
        self.depth
    }

    /// Confidence, 0..1.
    #[must_use]
    pub fn confidence(&self) -> &'a [f32] {
        self.confidence
    }
}

/// A depth message being written: header and loaned payload validated together, so the depth
/// and confidence blocks are written without an offset computed by hand.
#[derive(Debug)]
pub struct DepthMut<'a> {
    header: &'a mut DepthHeader,
    depth: &'a mut [f32],
    confidence: &'a mut [f32],
}

impl<'a> DepthMut<'a> {
    /// Validates `header` (filled by [`DepthLayout::write_into`]) against `payload`.
    ///
    /// # Errors
    /// [`DepthError`] when they disagree or the payload is not 4-byte aligned.
    pub fn new(header: &'a mut DepthHeader, payload: &'a mut [u8]) -> Result<Self, DepthError> {
        header.validate(payload.len())?;
        let (d, c) = (header.depth, header.confidence);
        let range = |r: BlockRef| -> Result<(usize, usize), DepthError> {
            let start = usize::try_from(r.offset).map_err(|_| DepthError::Misaligned)?;
            let end = usize::try_from(r.offset + r.length).map_err(|_| DepthError::Misaligned)?;
            Ok((start, end))
        };
        let ((d0, d1), (c0, c1)) = (range(d)?, range(c)?);
        // validate() has checked both blocks fit and do not overlap; split between them.
        let (depth, confidence) = if d0 < c0 {
            let (a, b) = payload.split_at_mut(c0);
            (&mut a[d0..d1], &mut b[..c1 - c0])
        } else {
            let (a, b) = payload.split_at_mut(d0);
            (&mut b[..d1 - d0], &mut a[c0..c1])
        };
        let cast = |b: &'a mut [u8]| -> Result<&'a mut [f32], DepthError> {
            bytemuck::try_cast_slice_mut(b).map_err(|_| DepthError::Misaligned)
        };
        Ok(Self {
            header,
            depth: cast(depth)?,
            confidence: cast(confidence)?,
        })
    }

    /// The header (to fill in sequence, timestamps and intrinsics), the depth block (metres)
    /// and the confidence block (0..1), `width * height` values each.
    pub fn parts_mut(&mut self) -> (&mut DepthHeader, &mut [f32], &mut [f32]) {
        (self.header, self.depth, self.confidence)
    }
}

/// Nearest confident depth per vertical image band, like a laser scan, for an avoidance loop.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("focusd::ObstacleScan")]
#[repr(C)]
pub struct ObstacleScan {
    /// [`OBSTACLE_MAGIC`].
    pub magic: u32,
    /// [`LAYOUT_VERSION`].
    pub layout_version: u32,
    /// Sequence of the source stack.
    pub source_sequence: u64,
    /// Method of the depth map it came from.
    pub method: [u8; 16],
    /// Valid bands.
    pub band_count: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Horizontal angle of the left edge of band 0, radians (x right positive).
    pub angle_min_rad: f32,
    /// Horizontal angle of the right edge of the last band.
    pub angle_max_rad: f32,
    /// `CLOCK_MONOTONIC` ns when sent.
    pub published_nanos: u64,
    /// Nearest confident depth per band, metres; [`focusd_core::depthmap::INVALID_DEPTH_M`] when none.
    pub nearest_m: [f32; MAX_BANDS],
    /// Fraction of the band's pixels that were confident.
    pub coverage: [f32; MAX_BANDS],
    /// The threshold of `closer_mask`, metres (`[obstacles] closer-than-m`; 0: off).
    pub closer_than_m: f32,
    /// Bit `b` set: band `b`'s depth is at most `closer_than_m`.
    pub closer_mask: u32,
    /// Per band: `CLOCK_MONOTONIC` ns of the oldest frame its depth rests on (how fresh it
    /// is: `now − evidence_nanos`); 0 where unknown or without a depth.
    pub evidence_nanos: [u64; MAX_BANDS],
}

impl Default for ObstacleScan {
    fn default() -> Self {
        Self {
            magic: OBSTACLE_MAGIC,
            layout_version: LAYOUT_VERSION,
            source_sequence: 0,
            method: [0; 16],
            band_count: 0,
            reserved: 0,
            angle_min_rad: 0.0,
            angle_max_rad: 0.0,
            published_nanos: 0,
            nearest_m: [0.0; MAX_BANDS],
            coverage: [0.0; MAX_BANDS],
            closer_than_m: 0.0,
            closer_mask: 0,
            evidence_nanos: [0; MAX_BANDS],
        }
    }
}

impl ObstacleScan {
    /// Whether magic, version and band count are valid.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        self.magic == OBSTACLE_MAGIC
            && self.layout_version == LAYOUT_VERSION
            && self.band_count as usize <= MAX_BANDS
    }
}
