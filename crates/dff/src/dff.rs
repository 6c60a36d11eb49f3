//! The depth-from-focus driver: fused per-slice focus measure and running argmax, sub-slice
//! peak interpolation, confidence, and the control → metric depth map.
//!
//! # Memory and streaming
//!
//! The image is cut into horizontal strips (a few dozen rows). Each strip is one parallel task:
//! it walks every slice of the stack, computes that slice's focus measure for its rows (plus a
//! halo of `window/2 + 1` rows of luma and energy) and folds it into per-pixel running state:
//! the largest value so far, its slice index, the value one slice before it, the value one slice
//! after it (filled in when the next slice arrives) and the running sum. That is everything the
//! peak fit and the confidence need, so no full measure image is ever stored and the strip's
//! state (six `f32`/`u32` per pixel) stays in the core's cache for the whole stack.
//!
//! # Peak interpolation
//!
//! With the focus values `f−, f0, f+` at the best slice and its neighbours, the Gaussian fit
//! (Nayar & Nakagawa's choice) fits `ln f = a − (i − μ)² / 2σ²` through the three points:
//! `δ = (ln f− − ln f+) / (2 (ln f− − 2 ln f0 + ln f+))`. It needs all three values positive
//! and a strictly concave log-curve; otherwise, and when asked for, the parabolic fit
//! `δ = (f− − f+) / (2 (f− − 2 f0 + f+))` is used. The reciprocal fit
//! (`dff.interpolation = "reciprocal"`) puts the parabola through `1/f` instead: a measure
//! that falls as the inverse of a blur growing linearly away from focus has a heavier tail
//! than a Gaussian, and the Gaussian fit of such a curve pulls the peak toward the slice. `δ`
//! is clamped to `[−½, ½]` (with `f0` the maximum every fit stays inside that range anyway).
//! The fractional slice index `i0 + δ` maps to a control by linear interpolation between the
//! neighbouring slices' controls and then to metres through
//! [`LensModel::in_focus_distance_m`]. (Fitting at the slices' own controls or in-focus inverse
//! distances instead, for the unevenly spaced slices of a snapped plan, did not do better on
//! the simulator: `examples/depth_study`.)
//!
//! # Noise and confidence
//!
//! Each stack's sensor noise `σ` is estimated from the stack itself ([`crate::noise`]) and the
//! measure's response to it, `E(σ)`, taken off the focus curve:
//! `confidence = 1 − (mean(f) − E) / (max(f) − E)`: 0 for a flat curve (no focus cue:
//! textureless, or noise only), approaching 1 for a single sharp peak, and the same on a noisy
//! sensor as on a clean one (a raw `1 − mean/max` drops with every grey level of noise). A
//! pixel is invalid — depth [`INVALID_DEPTH_M`] and confidence 0 — when its peak less `E` is
//! below the floor `min_energy` or the peak below [`crate::noise::noise_floor_ratio`] `· E`,
//! when the confidence is below `min_confidence`, or when the peak lies on the nearest slice
//! (the true focus may be nearer; configurable).
//!
//! # Beyond the farthest slice
//!
//! A pixel whose peak lies on the farthest slice, or (with the farthest slice at infinity)
//! beyond the last finite one, has no depth but a known lower bound: its confidence is
//! [`FARTHER_THAN_BOUND`] and [`DepthFromFocus::far_bound_m`] says how far it is at least.
//! It is never given a number the sweep cannot support.

#![expect(
    clippy::inline_always,
    reason = "the kernels must be inlined into the pulp-dispatched strip pass to be compiled \
              with its SIMD target features; a plain #[inline] leaves them at the SSE2 baseline"
)]

pub use focusd_core::config::PeakInterpolation;
use focusd_core::config::{self, FocusMeasure};
use focusd_core::depthmap::{FARTHER_THAN_BOUND, INVALID_DEPTH_M};
use focusd_core::format::SliceFormat;
use focusd_core::optics::LensModel;
use rayon::prelude::*;

use crate::measure::{measure_strip, ImageGeom, RowSink, StripScratch};
use crate::noise::{
    estimate_sigma, median, noise_floor_ratio, noise_fluctuation, noise_response, pair_sigma,
    NoiseScratch,
};

mod incremental;
pub use incremental::ChangedStats;
use incremental::{PlanesKey, StripPlanes};

/// How many standard deviations of the noise's wander a peak must stand above the farthest
/// slice's value to be told apart from "as far as that slice, or farther".
pub const DISTINCT_FROM_FAR: f32 = 3.0;

/// How far, in units of the noise's own response, a peak must stand above the mean of its
/// focus curve (with the noise estimate on): less is the curve wandering with the noise.
pub const PEAK_PROMINENCE: f32 = 0.3;

/// Focus-breathing alignment: slice `n` is resampled at `c + scale[n] · (p − c)` (bilinear)
/// before measuring, where `c` is the principal point. `scale[n]` is the slice's magnification
/// relative to the reference slice (a calibrated input; `1.0` leaves a slice as it is).
#[derive(Debug, Clone, PartialEq)]
pub struct SliceAlignment {
    /// Principal point x in pixels.
    pub cx_px: f32,
    /// Principal point y in pixels.
    pub cy_px: f32,
    /// Magnification per slice, in stack order; each in `[0.8, 1.25]`.
    pub scale: Vec<f32>,
}

/// Depth-from-focus settings: the `[dff]` section ([`DffParams::from_config`]) plus the knobs
/// a configuration file does not set (edge peaks, the breathing alignment).
#[derive(Debug, Clone, PartialEq)]
pub struct DffParams {
    /// Focus measure operator.
    pub measure: FocusMeasure,
    /// Side of the square focus window in pixels; odd, within [`config::WINDOW_PX`].
    pub window_px: u32,
    /// Tap distance of the modified Laplacian (Nayar's `step`), 1–4 pixels: larger steps
    /// respond to coarser texture, which survives better in smooth or low-contrast surfaces.
    pub step_px: u32,
    /// Replace `step_px` per stack by [`sweep_step_px`] (the sweep's blur change per slice).
    pub step_from_sweep: bool,
    /// Peak refinement between slices.
    pub interpolation: PeakInterpolation,
    /// Noise floor on the peak focus energy (window mean, luma in grey levels); pixels below it
    /// are textureless and invalid. With `estimate_noise` the floor applies to the peak less the
    /// measure's response to the stack's own noise, and the peak must also exceed
    /// [`crate::noise::noise_floor_ratio`] times that response.
    pub min_energy: f32,
    /// Estimate the sensor noise from every stack ([`crate::noise`]), subtract its response
    /// from the focus curve before the confidence and raise the noise floor with it.
    pub estimate_noise: bool,
    /// Pixels with a lower confidence get [`INVALID_DEPTH_M`] and confidence 0.
    pub min_confidence: f32,
    /// Accept peaks on the first or last slice (depth clamped to that slice's focus distance).
    pub accept_edge_peaks: bool,
    /// Focus-breathing alignment, when calibrated.
    pub alignment: Option<SliceAlignment>,
    /// Worker threads (0: one per core).
    pub threads: usize,
}

impl DffParams {
    /// The settings a `[dff]` section gives (the consumer process and offline runs use
    /// exactly this mapping); no edge peaks, no alignment.
    #[must_use]
    pub fn from_config(d: &config::DffConfig) -> Self {
        Self {
            measure: d.measure,
            window_px: d.window_px,
            step_px: d.step_px,
            step_from_sweep: d.step_from_sweep,
            interpolation: d.interpolation,
            min_energy: d.min_energy(),
            estimate_noise: d.estimate_noise,
            min_confidence: d.min_confidence,
            accept_edge_peaks: false,
            alignment: None,
            threads: d.threads,
        }
    }

    /// Defaults for a measure: 9-pixel window, modified-Laplacian step 2, Gaussian
    /// interpolation, the measure's noise floor (no noise estimate), confidence ≥ 0.4, two
    /// threads (the best
    /// trade-off measured on the simulator's `dslr` scenes; see the `sim_accuracy` example).
    #[must_use]
    pub fn for_measure(measure: FocusMeasure) -> Self {
        Self {
            measure,
            window_px: 9,
            step_px: 2,
            step_from_sweep: false,
            interpolation: PeakInterpolation::Gaussian,
            min_energy: measure.default_min_energy(),
            estimate_noise: false,
            min_confidence: 0.4,
            accept_edge_peaks: false,
            alignment: None,
            threads: 2,
        }
    }
}

impl Default for DffParams {
    fn default() -> Self {
        Self::for_measure(FocusMeasure::default())
    }
}

/// A focal stack borrowed from a shared-memory sample or a buffer.
#[derive(Debug, Clone, Copy)]
pub struct FocalStack<'a> {
    pixels: &'a [u8],
    width: u32,
    height: u32,
    row_stride_bytes: usize,
    controls: &'a [i32],
    format: SliceFormat,
}

/// Why a [`FocalStack`] could not be made.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FocalStackError {
    /// Zero width or height.
    #[error("the stack is {width}x{height} pixels; both sides must be at least 1")]
    Empty {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// A row stride shorter than a packed row.
    #[error("row stride {stride} bytes is shorter than one {format:?} row of {width} pixels ({} bytes); pass at least that", format.bytes_per_pixel() as u64 * u64::from(*width))]
    Stride {
        /// Given stride.
        stride: usize,
        /// Width.
        width: u32,
        /// Pixel format.
        format: SliceFormat,
    },
    /// YUYV with an odd width (a 4:2:2 pair would be split).
    #[error("a YUYV stack must have an even width, not {width}; configure an even capture width")]
    OddYuyvWidth {
        /// Width.
        width: u32,
    },
    /// The pixel buffer does not hold `slices` images.
    #[error("the stack buffer holds {got} bytes but {slices} slices of {height} rows at {stride} bytes need {expected}; pass one control per slice and the whole buffer")]
    Size {
        /// Bytes given.
        got: usize,
        /// Bytes needed.
        expected: usize,
        /// Slices (one per control).
        slices: usize,
        /// Rows per slice.
        height: u32,
        /// Row stride.
        stride: usize,
    },
}

impl<'a> FocalStack<'a> {
    /// A stack of `controls.len()` slices, slice-major `[N][height][row_stride_bytes]` with
    /// packed RGB24 pixels; `controls[n]` is the focus control value slice `n` was taken at.
    ///
    /// # Errors
    /// [`FocalStackError`] when the sizes do not add up.
    pub fn new(
        pixels: &'a [u8],
        width: u32,
        height: u32,
        row_stride_bytes: usize,
        controls: &'a [i32],
    ) -> Result<Self, FocalStackError> {
        Self::with_format(
            pixels,
            width,
            height,
            row_stride_bytes,
            controls,
            SliceFormat::Rgb24,
        )
    }

    /// Like [`FocalStack::new`] for slices in `format`.
    ///
    /// # Errors
    /// [`FocalStackError`] when the sizes do not add up, or a YUYV width is odd.
    pub fn with_format(
        pixels: &'a [u8],
        width: u32,
        height: u32,
        row_stride_bytes: usize,
        controls: &'a [i32],
        format: SliceFormat,
    ) -> Result<Self, FocalStackError> {
        if width == 0 || height == 0 {
            return Err(FocalStackError::Empty { width, height });
        }
        if format == SliceFormat::Yuyv && width % 2 == 1 {
            return Err(FocalStackError::OddYuyvWidth { width });
        }
        if row_stride_bytes < format.bytes_per_pixel() * width as usize {
            return Err(FocalStackError::Stride {
                stride: row_stride_bytes,
                width,
                format,
            });
        }
        let expected = controls.len() * height as usize * row_stride_bytes;
        if pixels.len() < expected {
            return Err(FocalStackError::Size {
                got: pixels.len(),
                expected,
                slices: controls.len(),
                height,
                stride: row_stride_bytes,
            });
        }
        Ok(Self {
            pixels,
            width,
            height,
            row_stride_bytes,
            controls,
            format,
        })
    }

    /// A packed stack (`row_stride_bytes == 3 · width`).
    ///
    /// # Errors
    /// [`FocalStackError`] when the sizes do not add up.
    pub fn packed(
        pixels: &'a [u8],
        width: u32,
        height: u32,
        controls: &'a [i32],
    ) -> Result<Self, FocalStackError> {
        Self::new(pixels, width, height, 3 * width as usize, controls)
    }

    /// Number of slices.
    #[must_use]
    pub fn slices(&self) -> usize {
        self.controls.len()
    }

    /// Width in pixels.
    #[must_use]
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    #[must_use]
    pub fn height(&self) -> u32 {
        self.height
    }

    /// Focus control per slice.
    #[must_use]
    pub fn controls(&self) -> &'a [i32] {
        self.controls
    }

    /// Pixel format of the slices.
    #[must_use]
    pub fn format(&self) -> SliceFormat {
        self.format
    }

    /// Bytes from one row to the next.
    #[must_use]
    pub fn row_stride_bytes(&self) -> usize {
        self.row_stride_bytes
    }

    /// The bytes of slice `n` (`height` rows of `row_stride_bytes`).
    ///
    /// # Panics
    /// When `n` is not below [`FocalStack::slices`].
    #[must_use]
    #[inline(always)]
    pub fn slice_bytes(&self, n: usize) -> &'a [u8] {
        let bytes = self.height as usize * self.row_stride_bytes;
        &self.pixels[n * bytes..(n + 1) * bytes]
    }
}

/// Why a [`DepthFromFocus`] could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum DffParamsError {
    /// Zero-sized image.
    #[error("the image is {width}x{height} pixels; both sides must be at least 1")]
    Empty {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
    },
    /// Even or out-of-range window.
    #[error("focus window {0} px is not allowed; use an odd size from {lo} to {hi}", lo = config::WINDOW_PX.start(), hi = config::WINDOW_PX.end())]
    Window(u32),
    /// Laplacian step out of range.
    #[error("modified-Laplacian step {0} px is not allowed; use {lo} to {hi}", lo = config::STEP_PX.start(), hi = config::STEP_PX.end())]
    Step(u32),
    /// A threshold that is not a finite number in range.
    #[error("dff.{name} = {value} is not allowed; use a finite value {range}")]
    Threshold {
        /// Key name.
        name: &'static str,
        /// Value given.
        value: f32,
        /// Allowed range in words.
        range: &'static str,
    },
    /// A bad alignment table.
    #[error("focus-breathing scale {value} for slice {slice} is outside [0.8, 1.25]; recalibrate the alignment")]
    AlignmentScale {
        /// Slice index.
        slice: usize,
        /// Value given.
        value: f32,
    },
    /// The worker pool could not start.
    #[error("could not start {threads} depth-from-focus worker threads: {source}")]
    ThreadPool {
        /// Threads asked for.
        threads: usize,
        /// Cause.
        source: rayon::ThreadPoolBuildError,
    },
}

/// Why one [`DepthFromFocus::compute`] failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DffError {
    /// Stack size differs from the workspace's.
    #[error("the stack is {got_width}x{got_height} but this depth-from-focus workspace was made for {width}x{height}; make a new one for the new size")]
    Geometry {
        /// Stack width.
        got_width: u32,
        /// Stack height.
        got_height: u32,
        /// Workspace width.
        width: u32,
        /// Workspace height.
        height: u32,
    },
    /// Too few slices for a peak.
    #[error("the stack has {0} slices; depth from focus needs at least 3")]
    TooFewSlices(usize),
    /// Controls that do not sweep in one direction.
    #[error("focus controls must be strictly increasing or strictly decreasing along the stack, but slice {index} has {value} after {previous}; sort the slices by focus")]
    NotMonotonic {
        /// Slice index.
        index: usize,
        /// Its control.
        value: i32,
        /// The previous slice's control.
        previous: i32,
    },
    /// Output buffer of the wrong size.
    #[error("the {name} output holds {got} values but the image has {expected} pixels")]
    Output {
        /// Which output.
        name: &'static str,
        /// Values given.
        got: usize,
        /// Pixels.
        expected: usize,
    },
    /// A change list of the wrong length.
    #[error("the list of changed slices has {got} entries but the stack has {slices} slices; pass one flag per slice")]
    ChangedLength {
        /// Flags given.
        got: usize,
        /// Slices in the stack.
        slices: usize,
    },
    /// Alignment table of the wrong length.
    #[error("the focus-breathing alignment has {got} scales but the stack has {slices} slices; calibrate it for this sweep")]
    AlignmentLength {
        /// Scales configured.
        got: usize,
        /// Slices in the stack.
        slices: usize,
    },
}

/// Pixel counts of one depth map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DffStats {
    /// Pixels in the image.
    pub pixels: u64,
    /// Pixels with a depth.
    pub valid: u64,
    /// Peak focus energy below the noise floor (textureless).
    pub below_noise_floor: u64,
    /// Peak on the first or last slice (rejected).
    pub edge_peaks: u64,
    /// Confidence below `min_confidence`.
    pub low_confidence: u64,
    /// Focus at or beyond infinity according to the lens model.
    pub out_of_range: u64,
    /// Focus beyond the farthest finite slice: no depth, marked [`FARTHER_THAN_BOUND`] in the
    /// confidence (see [`DepthFromFocus::far_bound_m`]).
    pub farther: u64,
    /// A peak not clearly higher than the farthest slice (within [`DISTINCT_FROM_FAR`]
    /// standard deviations of the noise): no depth.
    pub indistinct_from_far: u64,
}

impl DffStats {
    /// Fraction of pixels with a depth.
    #[must_use]
    #[expect(clippy::cast_precision_loss, reason = "a ratio of pixel counts")]
    pub fn coverage(&self) -> f64 {
        if self.pixels == 0 {
            0.0
        } else {
            self.valid as f64 / self.pixels as f64
        }
    }

    fn add(&mut self, o: &Self) {
        self.pixels += o.pixels;
        self.valid += o.valid;
        self.below_noise_floor += o.below_noise_floor;
        self.edge_peaks += o.edge_peaks;
        self.low_confidence += o.low_confidence;
        self.out_of_range += o.out_of_range;
        self.farther += o.farther;
        self.indistinct_from_far += o.indistinct_from_far;
    }
}

/// Running per-pixel state of one strip.
#[derive(Debug, Default)]
struct Strip {
    r0: usize,
    r1: usize,
    scratch: StripScratch,
    best: Vec<f32>,
    best_idx: Vec<u32>,
    left: Vec<f32>,
    right: Vec<f32>,
    prev: Vec<f32>,
    sum: Vec<f32>,
    /// The first slice's value (the last one's is `prev` at the end).
    first: Vec<f32>,
    /// Measure rows of one slice in its own (breathing) geometry, before the warp.
    warp: Vec<f32>,
    /// Every pixel's peak mapped ([`PeakMap`]) in one tight pass after the fold.
    control: Vec<f32>,
    inverse_m: Vec<f32>,
}

impl Strip {
    /// The sink that folds slice `s`'s measure rows into this strip's state, and the scratch
    /// the measure needs (borrowed apart).
    #[inline(always)]
    fn state_sink(
        &mut self,
        width: usize,
        s: usize,
    ) -> (StateSink<'_>, &mut StripScratch, &mut Vec<f32>) {
        let Self {
            r0,
            scratch,
            best,
            best_idx,
            left,
            right,
            prev,
            sum,
            first,
            warp,
            ..
        } = self;
        (
            StateSink {
                width,
                r0: *r0,
                slice: u32::try_from(s).unwrap_or(u32::MAX),
                best,
                best_idx,
                left,
                right,
                prev,
                sum,
                first,
            },
            scratch,
            warp,
        )
    }
}

/// Rows per strip: small enough that a strip's state and scratch stay in a core's L2, large
/// enough that the halo (window/2 + 1 rows above and below) is a small overhead.
const STRIP_ROWS: usize = 64;

/// A reusable depth-from-focus workspace for one image size.
#[derive(Debug)]
pub struct DepthFromFocus {
    width: usize,
    height: usize,
    cfg: DffParams,
    strips: Vec<Strip>,
    pool: rayon::ThreadPool,
    /// SIMD level detected at construction.
    arch: pulp::Arch,
    /// Per-slice column tables for the alignment: left source column and right weight.
    align_x0: Vec<u32>,
    align_fx: Vec<f32>,
    peak_control: Vec<f32>,
    /// In-focus inverse distance (1/m) of every slice of the last stack.
    inverse_m: Vec<f32>,
    /// Noise estimate (luma grey levels) of every slice of the last stack.
    slice_noise: Vec<f32>,
    noise_scratch: Vec<NoiseScratch>,
    pair_samples: Vec<f32>,
    noise_sigma: Option<f32>,
    far_bound_m: Option<f32>,
    /// Per strip: every slice's measure, kept by [`DepthFromFocus::compute_changed`].
    planes: Vec<StripPlanes>,
    /// What those planes were measured with (`None`: nothing kept).
    planes_key: Option<PlanesKey>,
}

impl DepthFromFocus {
    /// A workspace for `width × height` stacks.
    ///
    /// # Errors
    /// [`DffParamsError`] for an unusable configuration.
    pub fn new(width: u32, height: u32, cfg: DffParams) -> Result<Self, DffParamsError> {
        if width == 0 || height == 0 {
            return Err(DffParamsError::Empty { width, height });
        }
        if cfg.window_px.is_multiple_of(2) || !config::WINDOW_PX.contains(&cfg.window_px) {
            return Err(DffParamsError::Window(cfg.window_px));
        }
        if !config::STEP_PX.contains(&cfg.step_px) {
            return Err(DffParamsError::Step(cfg.step_px));
        }
        if !(cfg.min_energy.is_finite() && cfg.min_energy >= 0.0) {
            return Err(DffParamsError::Threshold {
                name: "min-energy",
                value: cfg.min_energy,
                range: "≥ 0",
            });
        }
        if !(0.0..=1.0).contains(&cfg.min_confidence) {
            return Err(DffParamsError::Threshold {
                name: "min-confidence",
                value: cfg.min_confidence,
                range: "in [0, 1]",
            });
        }
        if let Some(a) = &cfg.alignment {
            if let Some((slice, &value)) = a
                .scale
                .iter()
                .enumerate()
                .find(|(_, s)| !(0.8..=1.25).contains(*s))
            {
                return Err(DffParamsError::AlignmentScale { slice, value });
            }
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.threads)
            .thread_name(|i| format!("focus-dff-{i}"))
            .build()
            .map_err(|source| DffParamsError::ThreadPool {
                threads: cfg.threads,
                source,
            })?;
        let (w, h) = (width as usize, height as usize);
        let strips = (0..h.div_ceil(STRIP_ROWS))
            .map(|i| {
                let r0 = i * STRIP_ROWS;
                let r1 = (r0 + STRIP_ROWS).min(h);
                let n = (r1 - r0) * w;
                Strip {
                    r0,
                    r1,
                    best: vec![0.0; n],
                    best_idx: vec![0; n],
                    left: vec![0.0; n],
                    right: vec![0.0; n],
                    prev: vec![0.0; n],
                    sum: vec![0.0; n],
                    first: vec![0.0; n],
                    ..Strip::default()
                }
            })
            .collect();
        Ok(Self {
            width: w,
            height: h,
            cfg,
            strips,
            pool,
            arch: pulp::Arch::new(),
            align_x0: Vec::new(),
            align_fx: Vec::new(),
            peak_control: vec![f32::NAN; w * h],
            inverse_m: Vec::new(),
            slice_noise: Vec::new(),
            noise_scratch: Vec::new(),
            pair_samples: Vec::new(),
            noise_sigma: None,
            far_bound_m: None,
            planes: Vec::new(),
            planes_key: None,
        })
    }

    /// Replaces the focus-breathing alignment (per stack, when the sweep changes). Checked by
    /// the next [`DepthFromFocus::compute`].
    pub fn set_alignment(&mut self, alignment: Option<SliceAlignment>) {
        self.cfg.alignment = alignment;
    }

    /// The configuration in use.
    #[must_use]
    pub fn config(&self) -> &DffParams {
        &self.cfg
    }

    /// Image width in pixels.
    #[must_use]
    pub fn width(&self) -> u32 {
        u32::try_from(self.width).unwrap_or(u32::MAX)
    }

    /// Image height in pixels.
    #[must_use]
    pub fn height(&self) -> u32 {
        u32::try_from(self.height).unwrap_or(u32::MAX)
    }

    /// The interpolated focus control at each pixel's peak from the last
    /// [`compute`](Self::compute) (NaN where the depth is invalid): the input of the lens focus
    /// calibration.
    #[must_use]
    pub fn peak_control(&self) -> &[f32] {
        &self.peak_control
    }

    /// The stack's noise from the last [`compute`](Self::compute): the smallest per-slice
    /// estimate, luma grey levels (`None` without `estimate_noise`).
    #[must_use]
    pub fn noise_sigma(&self) -> Option<f32> {
        self.noise_sigma
    }

    /// The lower bound, metres, of every pixel the last [`compute`](Self::compute) marked
    /// [`FARTHER_THAN_BOUND`]: the pixel is at least this far. With the farthest slice at a
    /// finite distance it is the distance halfway (in inverse distance) between that slice and
    /// its neighbour, beyond which the farthest slice is the sharpest; with the farthest slice
    /// at infinity, the last finite slice's distance. `None` when no such bound exists.
    #[must_use]
    pub fn far_bound_m(&self) -> Option<f32> {
        self.far_bound_m
    }

    /// Computes depth and confidence for one stack into the caller's buffers (e.g. a loaned
    /// shared-memory sample), each `width · height` values row-major.
    ///
    /// # Errors
    /// [`DffError`] when the stack or the buffers do not fit this workspace.
    pub fn compute(
        &mut self,
        stack: &FocalStack<'_>,
        lens: &LensModel,
        out_depth_m: &mut [f32],
        out_confidence: &mut [f32],
    ) -> Result<DffStats, DffError> {
        let pre = self.prologue(stack, lens, out_depth_m.len(), out_confidence.len())?;
        let w = self.width;
        let cfg = &self.cfg;
        let inputs = SliceInputs::new(stack, &pre, cfg, &self.align_x0, &self.align_fx);
        let chunk = STRIP_ROWS * w;
        let strips = &mut self.strips;
        let arch = self.arch;
        let finish = Finish::new(cfg, pre.noise_sum, pre.far, stack.slices());
        let map = PeakMap::new(stack.controls, lens, cfg.interpolation);
        let stats = self.pool.install(|| {
            strips
                .par_iter_mut()
                .zip(out_depth_m.par_chunks_mut(chunk))
                .zip(out_confidence.par_chunks_mut(chunk))
                .zip(self.peak_control.par_chunks_mut(chunk))
                .map(|(((strip, depth), conf), peak)| {
                    arch.dispatch(StripPass {
                        strip: &mut *strip,
                        inputs,
                        map: &map,
                    });
                    let pixels = (strip.r1 - strip.r0) * w;
                    let far = if finish.far.index == 0 {
                        &strip.first
                    } else {
                        &strip.prev
                    };
                    let summary = Summary {
                        best: &strip.best[..pixels],
                        idx: &strip.best_idx,
                        sum: &strip.sum,
                        far,
                        control: &strip.control,
                        inverse_m: &strip.inverse_m,
                    };
                    arch.dispatch(FinishPass {
                        summary: &summary,
                        cfg,
                        finish: &finish,
                        out: (depth, conf, peak),
                    })
                })
                .reduce(DffStats::default, |mut a, b| {
                    a.add(&b);
                    a
                })
        });
        Ok(stats)
    }

    /// The checks and per-stack inputs every computation starts with: the stack and the
    /// output sizes against the workspace, the alignment tables, the noise estimate, the
    /// far end, the measure's tap distance and half window.
    fn prologue(
        &mut self,
        stack: &FocalStack<'_>,
        lens: &LensModel,
        depth_len: usize,
        confidence_len: usize,
    ) -> Result<Prologue, DffError> {
        let (w, h) = (self.width, self.height);
        if stack.width as usize != w || stack.height as usize != h {
            return Err(DffError::Geometry {
                got_width: stack.width,
                got_height: stack.height,
                width: self.width(),
                height: self.height(),
            });
        }
        let n = stack.slices();
        if n < 3 {
            return Err(DffError::TooFewSlices(n));
        }
        check_monotonic(stack.controls)?;
        for (name, got) in [("depth", depth_len), ("confidence", confidence_len)] {
            if got != w * h {
                return Err(DffError::Output {
                    name,
                    got,
                    expected: w * h,
                });
            }
        }
        let aligned = self.prepare_alignment(n)?;
        let geom = ImageGeom {
            width: w,
            height: h,
            row_stride_bytes: stack.row_stride_bytes,
            format: stack.format,
        };
        let noise_sum = self.estimate_noise(stack, geom);
        let far = self.far_end(stack.controls, lens);
        let step = if self.cfg.step_from_sweep {
            sweep_step_px(lens, stack.controls)
        } else {
            self.cfg.step_px
        } as usize;
        Ok(Prologue {
            aligned,
            geom,
            noise_sum,
            far,
            step,
            half: (self.cfg.window_px / 2) as usize,
        })
    }

    /// The stack's far end from its slices' in-focus inverse distances (kept for the bound).
    fn far_end(&mut self, controls: &[i32], lens: &LensModel) -> FarEnd {
        self.inverse_m.clear();
        #[expect(
            clippy::cast_possible_truncation,
            reason = "inverse distances are small"
        )]
        self.inverse_m.extend(
            controls
                .iter()
                .map(|&c| lens.in_focus_inverse_m(f64::from(c)) as f32),
        );
        let far = FarEnd::new(&self.inverse_m);
        self.far_bound_m = far.bound_m;
        far
    }

    /// Estimates every slice's noise (in parallel) and returns the measure's response to the
    /// stack's noise in window-sum units (0 without `estimate_noise`).
    fn estimate_noise(&mut self, stack: &FocalStack<'_>, geom: ImageGeom) -> f32 {
        self.slice_noise.clear();
        self.noise_sigma = None;
        if !self.cfg.estimate_noise {
            return 0.0;
        }
        let n = stack.slices();
        self.noise_scratch.resize_with(n, NoiseScratch::default);
        self.slice_noise.resize(n, f32::NAN);
        let (scratch, out) = (&mut self.noise_scratch, &mut self.slice_noise);
        self.pool.install(|| {
            scratch
                .par_iter_mut()
                .zip(out.par_iter_mut())
                .enumerate()
                .for_each(|(s, (scratch, out))| {
                    *out = estimate_sigma(stack.slice_bytes(s), geom, scratch).unwrap_or(f32::NAN);
                });
        });
        let mut pairs = Vec::with_capacity(n);
        for s in 0..n.saturating_sub(1) {
            let (head, tail) = self.noise_scratch.split_at_mut(s + 1);
            if let Some(p) =
                pair_sigma(&head[s].response, &tail[0].response, &mut self.pair_samples)
            {
                self.slice_noise[s] = self.slice_noise[s].min(p);
                self.slice_noise[s + 1] = self.slice_noise[s + 1].min(p);
                pairs.push(p);
            }
        }
        // The stack's noise: the median over neighbouring pairs (robust to the few pairs whose
        // focus change altered much of the image), else the smallest single-slice estimate.
        let sigma = if pairs.is_empty() {
            self.slice_noise
                .iter()
                .copied()
                .filter(|v| v.is_finite())
                .fold(f32::INFINITY, f32::min)
        } else {
            median(&mut pairs).unwrap_or(f32::NAN)
        };
        if !sigma.is_finite() {
            return 0.0;
        }
        self.noise_sigma = Some(sigma);
        #[expect(clippy::cast_precision_loss, reason = "window areas are small")]
        let area = (self.cfg.window_px * self.cfg.window_px) as f32;
        noise_response(self.cfg.measure, sigma) * area
    }

    /// Fills the column tables for the alignment; returns whether to align.
    fn prepare_alignment(&mut self, slices: usize) -> Result<bool, DffError> {
        let Some(a) = &self.cfg.alignment else {
            return Ok(false);
        };
        if a.scale.len() != slices {
            return Err(DffError::AlignmentLength {
                got: a.scale.len(),
                slices,
            });
        }
        let w = self.width;
        self.align_x0.resize(slices * w, 0);
        self.align_fx.resize(slices * w, 0.0);
        for (s, &scale) in a.scale.iter().enumerate() {
            for x in 0..w {
                #[expect(clippy::cast_precision_loss, reason = "pixel indices < 2^24")]
                let xs = a.cx_px + scale * (x as f32 - a.cx_px);
                let (x0, _, t) = crate::measure::bilinear_tap(xs, w);
                self.align_x0[s * w + x] = u32::try_from(x0).unwrap_or(u32::MAX);
                self.align_fx[s * w + x] = t;
            }
        }
        Ok(true)
    }
}

/// The modified Laplacian's tap distance for a sweep: half the median blur change (pixels)
/// between neighbouring slices, within 2–4. The measure's response to a point then falls by
/// about half from one slice to the next, which the three-point peak fit needs: with steps of
/// ≈ 7 px of blur (16 slices on the `dslr` lens) a 2-pixel tap sees only the in-focus slice,
/// with ≈ 2 px (51 slices) a 4-pixel tap blurs neighbouring peaks together (measured with
/// `examples/depth_study`).
#[must_use]
pub fn sweep_step_px(lens: &LensModel, controls: &[i32]) -> u32 {
    let per_inverse_m = lens.blur_px_per_inverse_m();
    #[expect(
        clippy::cast_possible_truncation,
        reason = "blur changes in pixels are small"
    )]
    let mut steps: Vec<f32> = controls
        .windows(2)
        .map(|w| {
            let du =
                lens.in_focus_inverse_m(f64::from(w[1])) - lens.in_focus_inverse_m(f64::from(w[0]));
            (per_inverse_m * du.abs()) as f32
        })
        .filter(|b| b.is_finite())
        .collect();
    let Some(blur_px) = median(&mut steps) else {
        return 2;
    };
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "clamped to 2–4"
    )]
    let step = (blur_px / 2.0).round().clamp(2.0, 4.0) as u32;
    step
}

fn check_monotonic(controls: &[i32]) -> Result<(), DffError> {
    let increasing = controls[1] > controls[0];
    for (i, pair) in controls.windows(2).enumerate() {
        let ok = if increasing {
            pair[1] > pair[0]
        } else {
            pair[1] < pair[0]
        };
        if !ok {
            return Err(DffError::NotMonotonic {
                index: i + 1,
                value: pair[1],
                previous: pair[0],
            });
        }
    }
    Ok(())
}

/// One strip over every slice of a stack: the unit of parallel work. Dispatched through
/// [`pulp::Arch::dispatch`] so that it and every kernel inlined into it are compiled once per
/// SIMD level (AVX2 + FMA where the CPU has it; the crate's baseline target is plain SSE2).
struct StripPass<'a> {
    strip: &'a mut Strip,
    inputs: SliceInputs<'a>,
    map: &'a PeakMap,
}

/// What measuring one slice of a strip needs besides the strip: the stack, its geometry, the
/// measure and the breathing alignment's tables.
#[derive(Clone, Copy)]
struct SliceInputs<'a> {
    stack: &'a FocalStack<'a>,
    geom: ImageGeom,
    measure: FocusMeasure,
    half: usize,
    step: usize,
    alignment: Option<(f32, &'a [f32])>,
    x0_all: &'a [u32],
    fx_all: &'a [f32],
}

impl<'a> SliceInputs<'a> {
    /// The inputs of `stack` as [`DepthFromFocus::prologue`] prepared them (`align_x0`,
    /// `align_fx`: the workspace's alignment tables).
    fn new(
        stack: &'a FocalStack<'a>,
        pre: &Prologue,
        cfg: &'a DffParams,
        align_x0: &'a [u32],
        align_fx: &'a [f32],
    ) -> Self {
        Self {
            stack,
            geom: pre.geom,
            measure: cfg.measure,
            half: pre.half,
            step: pre.step,
            alignment: pre.alignment(cfg),
            x0_all: align_x0,
            fx_all: align_fx,
        }
    }

    /// Measures slice `s` for rows `[r0, r1)` into `sink`: in the slice's own geometry and
    /// resampled into the reference grid where the alignment scales it, as it is elsewhere.
    #[inline(always)]
    fn measure(
        &self,
        s: usize,
        rows: (usize, usize),
        scratch: &mut StripScratch,
        warp: &mut Vec<f32>,
        sink: &mut impl RowSink,
    ) {
        let w = self.geom.width;
        let slice = self.stack.slice_bytes(s);
        match self.alignment {
            Some((cy, scales)) if (scales[s] - 1.0).abs() > f32::EPSILON => warp_slice(
                rows,
                scratch,
                warp,
                slice,
                self.geom,
                self.measure,
                self.half,
                self.step,
                (
                    scales[s],
                    cy,
                    &self.x0_all[s * w..(s + 1) * w],
                    &self.fx_all[s * w..(s + 1) * w],
                ),
                sink,
            ),
            _ => measure_strip(
                slice,
                self.geom,
                self.measure,
                self.half,
                self.step,
                rows.0,
                rows.1,
                scratch,
                sink,
            ),
        }
    }
}

impl pulp::WithSimd for StripPass<'_> {
    type Output = ();

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) {
        let w = self.inputs.geom.width;
        for s in 0..self.inputs.stack.slices() {
            let rows = (self.strip.r0, self.strip.r1);
            let (mut state, scratch, warp) = self.strip.state_sink(w, s);
            self.inputs.measure(s, rows, scratch, warp, &mut state);
        }
        let len = (self.strip.r1 - self.strip.r0) * w;
        let strip = &mut *self.strip;
        strip.control.resize(len, f32::NAN);
        strip.inverse_m.resize(len, f32::NAN);
        // Every peak mapped in one tight pass (three logarithms each for the Gaussian fit,
        // and a division: inside the finish's branches they cost a third of the stack's
        // time).
        for i in 0..len {
            (strip.control[i], strip.inverse_m[i]) =
                self.map.peak(strip.best_idx[i], strip.best[i], || {
                    (strip.left[i], strip.right[i])
                });
        }
    }
}

/// Collects measure rows `[r0, r1)` of one slice into a buffer.
struct BufferSink<'a> {
    out: &'a mut [f32],
    width: usize,
    r0: usize,
}

impl RowSink for BufferSink<'_> {
    #[inline(always)]
    fn row(&mut self, y: usize, row: &[f32]) {
        let o = (y - self.r0) * self.width;
        self.out[o..o + self.width].copy_from_slice(row);
    }
}

/// Folds a breathing slice into the strip: its focus measure is computed on its own pixels
/// (no resampling of the image, whose interpolation would smooth away the very detail the
/// measure responds to, by an amount that varies with the sub-pixel phase) and the
/// window-averaged measure, which is smooth on the scale of a pixel, is resampled (bilinear) at
/// `c + scale · (p − c)` into the reference grid.
#[inline(always)]
#[expect(clippy::too_many_arguments, reason = "internal kernel entry")]
fn warp_slice(
    (r0, r1): (usize, usize),
    scratch: &mut StripScratch,
    warp: &mut Vec<f32>,
    slice: &[u8],
    geom: ImageGeom,
    measure: FocusMeasure,
    half: usize,
    step: usize,
    (scale, cy, x0, fx): (f32, f32, &[u32], &[f32]),
    sink: &mut impl RowSink,
) {
    let (w, h) = (geom.width, geom.height);
    #[expect(clippy::cast_precision_loss, reason = "row indices are far below 2^24")]
    let src_y = |y: usize| crate::measure::bilinear_tap(cy + scale * (y as f32 - cy), h);
    let (first, _, _) = src_y(r0);
    let (_, last, _) = src_y(r1 - 1);
    let (sr0, sr1) = (first.min(last), first.max(last) + 1);
    let rows = sr1 - sr0;
    warp.resize(rows * w, 0.0);
    let mut into_warp = BufferSink {
        out: warp,
        width: w,
        r0: sr0,
    };
    measure_strip(
        slice,
        geom,
        measure,
        half,
        step,
        sr0,
        sr1,
        scratch,
        &mut into_warp,
    );
    let row = scratch.row_buffer(w);
    for y in r0..r1 {
        let (ya, yb, ty) = src_y(y);
        let ra = &warp[(ya - sr0) * w..(ya - sr0 + 1) * w];
        let rb = &warp[(yb - sr0) * w..(yb - sr0 + 1) * w];
        for ((o, &xa), &tx) in row.iter_mut().zip(x0).zip(fx) {
            let xa = xa as usize;
            let xb = (xa + 1).min(w - 1);
            let top = ra[xa] + tx * (ra[xb] - ra[xa]);
            let bot = rb[xa] + tx * (rb[xb] - rb[xa]);
            *o = top + ty * (bot - top);
        }
        sink.row(y, row);
    }
}

/// Folds measure rows into the running per-pixel state.
struct StateSink<'a> {
    width: usize,
    r0: usize,
    slice: u32,
    best: &'a mut [f32],
    best_idx: &'a mut [u32],
    left: &'a mut [f32],
    right: &'a mut [f32],
    prev: &'a mut [f32],
    sum: &'a mut [f32],
    first: &'a mut [f32],
}

impl RowSink for StateSink<'_> {
    #[inline(always)]
    fn row(&mut self, y: usize, row: &[f32]) {
        let o = (y - self.r0) * self.width;
        let range = o..o + self.width;
        if self.slice == 0 {
            self.best[range.clone()].copy_from_slice(row);
            self.best_idx[range.clone()].fill(0);
            self.left[range.clone()].copy_from_slice(row);
            self.right[range.clone()].copy_from_slice(row);
            self.prev[range.clone()].copy_from_slice(row);
            self.first[range.clone()].copy_from_slice(row);
            self.sum[range].copy_from_slice(row);
            return;
        }
        update_row(
            row,
            self.slice,
            &mut self.best[range.clone()],
            &mut self.best_idx[range.clone()],
            &mut self.left[range.clone()],
            &mut self.right[range.clone()],
            &mut self.prev[range.clone()],
            &mut self.sum[range],
        );
    }
}

/// The streaming argmax step for one row; branch-free so it vectorises.
#[expect(clippy::too_many_arguments, reason = "one slice per state array")]
#[inline(always)]
fn update_row(
    row: &[f32],
    s: u32,
    best: &mut [f32],
    best_idx: &mut [u32],
    left: &mut [f32],
    right: &mut [f32],
    prev: &mut [f32],
    sum: &mut [f32],
) {
    let n = row.len();
    let (best, best_idx, left, right, prev, sum) = (
        &mut best[..n],
        &mut best_idx[..n],
        &mut left[..n],
        &mut right[..n],
        &mut prev[..n],
        &mut sum[..n],
    );
    // Selects as bit masks: the compiler keeps them branch-free and vectorises the loop
    // (with `if`s it emits unpredictable branches).
    let pick = |mask: u32, yes: f32, no: f32| {
        f32::from_bits((yes.to_bits() & mask) | (no.to_bits() & !mask))
    };
    for i in 0..n {
        let f = row[i];
        let next_mask = 0_u32.wrapping_sub(u32::from(best_idx[i].wrapping_add(1) == s));
        let better = 0_u32.wrapping_sub(u32::from(f > best[i]));
        let r = pick(next_mask, f, right[i]);
        left[i] = pick(better, prev[i], left[i]);
        right[i] = pick(better, f, r);
        best[i] = pick(better, f, best[i]);
        best_idx[i] = (s & better) | (best_idx[i] & !better);
        prev[i] = f;
        sum[i] += f;
    }
}

/// Sub-slice offset of the peak from the focus values at the best slice and its neighbours.
///
/// Every fit is the vertex of the parabola through `(−1, g(f−)), (0, g(f0)), (1, g(f+))` for
/// a transform `g` that turns the curve's peak into a maximum: `f` itself (parabolic), `ln f`
/// (Gaussian), `−1/f` (reciprocal). The last two need positive values and fall back to the
/// parabola where they have none or where the transformed curve is not concave.
#[must_use]
pub fn peak_offset(left: f32, peak: f32, right: f32, method: PeakInterpolation) -> f32 {
    let parabolic = || concave_vertex(left, peak, right).unwrap_or(0.0);
    let positive = left > 0.0 && peak > 0.0 && right > 0.0;
    match method {
        PeakInterpolation::None => 0.0,
        PeakInterpolation::Parabolic => parabolic(),
        PeakInterpolation::Gaussian => positive
            .then(|| concave_vertex(left.ln(), peak.ln(), right.ln()))
            .flatten()
            .unwrap_or_else(parabolic),
        PeakInterpolation::Reciprocal => positive
            .then(|| concave_vertex(-left.recip(), -peak.recip(), -right.recip()))
            .flatten()
            .unwrap_or_else(parabolic),
    }
}

/// The vertex, within ±½, of the parabola through `(−1, a), (0, b), (1, c)` when it is a
/// maximum (strictly concave); `None` otherwise.
#[inline(always)]
fn concave_vertex(a: f32, b: f32, c: f32) -> Option<f32> {
    let den = a - 2.0 * b + c;
    (den < 0.0).then(|| (0.5 * (a - c) / den).clamp(-0.5, 0.5))
}

/// The segment of a sweep of `slices` a fractional slice index falls in: its first slice and
/// the fraction of the way to the next (clamped to the sweep).
#[inline(always)]
fn segment_at(slices: usize, index: f32) -> (usize, f64) {
    let last = slices - 1;
    #[expect(clippy::cast_precision_loss, reason = "slice counts are tiny")]
    let pos = f64::from(index).clamp(0.0, last as f64);
    // `pos ≥ 0`: truncation is the floor.
    #[expect(
        clippy::cast_possible_truncation,
        clippy::cast_sign_loss,
        reason = "pos is clamped to [0, last]"
    )]
    let i0 = (pos as usize).min(last.saturating_sub(1));
    #[expect(clippy::cast_precision_loss, reason = "slice counts are tiny")]
    let t = pos - i0 as f64;
    (i0, t)
}

/// Which end of a stack focuses farthest, and what a pixel that peaks beyond it is known to be.
#[derive(Debug, Clone, Copy)]
struct FarEnd {
    /// Index of the slice focused farthest.
    index: u32,
    /// Whether that slice focuses at (or beyond) infinity.
    infinite: bool,
    /// Inverse distance of the farthest finite slice (its neighbour when `infinite`).
    last_finite_inverse_m: f32,
    /// The lower bound of pixels marked farther.
    bound_m: Option<f32>,
}

impl FarEnd {
    fn new(inverse_m: &[f32]) -> Self {
        let n = inverse_m.len();
        let (index, nb) = if inverse_m[0] <= inverse_m[n - 1] {
            (0, 1)
        } else {
            (n - 1, n - 2)
        };
        let (u_e, u_nb) = (inverse_m[index], inverse_m[nb]);
        let infinite = u_e <= 0.0;
        let bound_m = if infinite {
            (u_nb > 0.0).then(|| 1.0 / u_nb)
        } else {
            Some(2.0 / (u_e + u_nb))
        };
        Self {
            index: u32::try_from(index).unwrap_or(u32::MAX),
            infinite,
            last_finite_inverse_m: if infinite { u_nb } else { u_e },
            bound_m,
        }
    }
}

/// What [`DepthFromFocus::prologue`] found for one stack.
#[derive(Debug, Clone, Copy)]
struct Prologue {
    aligned: bool,
    geom: ImageGeom,
    noise_sum: f32,
    far: FarEnd,
    step: usize,
    half: usize,
}

impl Prologue {
    /// The alignment to measure with: its principal row and per-slice scales, when aligning.
    fn alignment(self, cfg: &DffParams) -> Option<(f32, &[f32])> {
        cfg.alignment
            .as_ref()
            .filter(|_| self.aligned)
            .map(|a| (a.cy_px, a.scale.as_slice()))
    }
}

/// Per-stack inputs of [`finish_strip`].
struct Finish {
    /// Noise floor on the peak window sum.
    floor_sum: f32,
    /// The noise's own response, window-sum units, subtracted from the focus curve.
    noise_sum: f32,
    far: FarEnd,
    /// How far a focus curve wanders with the noise (one standard deviation), window-sum
    /// units: the stack's estimate, or the one the fixed floor implies.
    wander_sum: f32,
    /// Slices in the stack.
    slices: usize,
}

impl Finish {
    /// The thresholds for one stack: `noise_sum` is the measure's response to the estimated
    /// noise (window-sum units; 0 without an estimate, when the fixed floor implies one).
    fn new(cfg: &DffParams, noise_sum: f32, far: FarEnd, slices: usize) -> Self {
        #[expect(clippy::cast_precision_loss, reason = "window areas are small")]
        let area = (cfg.window_px * cfg.window_px) as f32;
        let assumed_noise = if noise_sum > 0.0 {
            noise_sum
        } else {
            cfg.min_energy * area / noise_floor_ratio(cfg.measure)
        };
        Self {
            wander_sum: noise_fluctuation(cfg.measure, cfg.window_px) * assumed_noise,
            // The floor holds for the signal (the peak less the noise's response), and the
            // peak must stand clear of what noise alone can reach.
            floor_sum: (cfg.min_energy * area + noise_sum)
                .max(noise_floor_ratio(cfg.measure) * noise_sum),
            noise_sum,
            far,
            slices,
        }
    }
}

/// A sweep's peaks as focus control and in-focus inverse distance: each slice's control and
/// sensor distance, both linear between slices (the sensor distance is linear in the control).
#[derive(Debug)]
struct PeakMap {
    controls: Vec<f64>,
    sensor_mm: Vec<f64>,
    lens: LensModel,
    method: PeakInterpolation,
}

impl PeakMap {
    fn new(controls: &[i32], lens: &LensModel, method: PeakInterpolation) -> Self {
        Self {
            controls: controls.iter().map(|&c| f64::from(c)).collect(),
            sensor_mm: controls
                .iter()
                .map(|&c| lens.sensor_distance_mm(f64::from(c)))
                .collect(),
            lens: *lens,
            method,
        }
    }

    /// A pixel's peak `value` at slice `idx` ([`Self::map`]), offset between slices by the
    /// values `beside` it (read only off the ends of the sweep, where there is no offset).
    #[inline(always)]
    fn peak(&self, idx: u32, value: f32, beside: impl FnOnce() -> (f32, f32)) -> (f32, f32) {
        let at_end = idx == 0 || idx as usize + 1 == self.controls.len();
        let delta = if at_end {
            0.0
        } else {
            let (left, right) = beside();
            peak_offset(left, value, right, self.method)
        };
        self.map(idx, delta)
    }

    /// A peak at slice `idx` plus a sub-slice offset `delta`: its control and in-focus
    /// inverse distance (1/m), with one division. The costly part of the finish, done once
    /// per pixel where its peak changed ([`DepthFromFocus::compute_changed`] keeps them).
    #[inline(always)]
    fn map(&self, idx: u32, delta: f32) -> (f32, f32) {
        #[expect(clippy::cast_precision_loss, reason = "slice counts are tiny")]
        let (i0, t) = segment_at(self.controls.len(), idx as f32 + delta);
        let at = |v: &[f64]| v[i0] + t * (v[i0 + 1] - v[i0]);
        #[expect(
            clippy::cast_possible_truncation,
            reason = "controls are far inside f32 range, inverse distances small"
        )]
        (
            at(&self.controls) as f32,
            self.lens
                .in_focus_inverse_m_at_sensor_mm(at(&self.sensor_mm)) as f32,
        )
    }
}

/// A strip's focus-curve summaries, pixel by pixel, as [`finish_strip`] reads them.
struct Summary<'a> {
    /// The curve's maximum and its slice.
    best: &'a [f32],
    idx: &'a [u32],
    /// The sum over the slices.
    sum: &'a [f32],
    /// The value at the slice focused farthest.
    far: &'a [f32],
    /// The peak's control and in-focus inverse distance ([`PeakMap`]).
    control: &'a [f32],
    inverse_m: &'a [f32],
}

/// [`finish_strip`] dispatched like the strip pass, so that it compiles to the CPU's vectors.
struct FinishPass<'a, 'b> {
    summary: &'a Summary<'b>,
    cfg: &'a DffParams,
    finish: &'a Finish,
    /// Depth, confidence, peak control.
    out: (&'a mut [f32], &'a mut [f32], &'a mut [f32]),
}

impl pulp::WithSimd for FinishPass<'_, '_> {
    type Output = DffStats;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> DffStats {
        let (depth, conf, peak) = self.out;
        finish_strip(self.summary, self.cfg, self.finish, depth, conf, peak)
    }
}

/// Turns a strip's focus-curve summaries into depth, confidence and peak control.
///
/// Free of branches (selects and counts), so that it compiles to vector code: a rolling
/// update runs it over every pixel for one new slice, where branches on each pixel's outcome
/// cost more than the arithmetic.
#[inline(always)]
fn finish_strip(
    curve: &Summary<'_>,
    cfg: &DffParams,
    finish: &Finish,
    depth: &mut [f32],
    conf: &mut [f32],
    peak_control: &mut [f32],
) -> DffStats {
    let pixels = curve.best.len();
    let n = finish.slices;
    let last = u32::try_from(n - 1).unwrap_or(u32::MAX);
    #[expect(clippy::cast_precision_loss, reason = "slice counts are tiny")]
    let inv_n = 1.0 / n as f32;
    let (floor, noise) = (finish.floor_sum, finish.noise_sum);
    let prominence = PEAK_PROMINENCE * noise;
    let distinct = DISTINCT_FROM_FAR * finish.wander_sum;
    let far = finish.far;
    let bounded = far.bound_m.is_some();
    let beyond_last_finite = far.infinite && bounded;
    let refuse_edges = !cfg.accept_edge_peaks;
    let min_confidence = cfg.min_confidence;
    let (depth, conf, peak_control) = (
        &mut depth[..pixels],
        &mut conf[..pixels],
        &mut peak_control[..pixels],
    );
    let (idx, sum, far_value) = (
        &curve.idx[..pixels],
        &curve.sum[..pixels],
        &curve.far[..pixels],
    );
    let (control, inverse_m) = (&curve.control[..pixels], &curve.inverse_m[..pixels]);
    let mut counts = [0_u32; 7];
    for i in 0..pixels {
        let (f0, k) = (curve.best[i], idx[i]);
        // The noise lifts every slice of the curve by its own response: take it off, so a
        // noisy sensor's flat tails do not read as a flatter curve.
        let raw_mean = sum[i] * inv_n;
        let mean = (raw_mean - noise).max(0.0);
        let c = (1.0 - mean / (f0 - noise)).clamp(0.0, 1.0);
        // The gates in order; the first that holds decides. Below the noise floor (NaN too):
        let below = !(f0 > floor && f0 > 0.0);
        // A peak that stands above the curve's mean by less than the noise makes the curve
        // wander by is no peak (a deep depth of field seen through a noisy sensor).
        let low = !below && (c < min_confidence || f0 - raw_mean < prominence);
        // A peak no clearly higher than the farthest slice could as well be anywhere out to
        // it (a deep depth of field, or a noisy curve): no number for it.
        let passed = !below && !low;
        let indistinct = passed && k != far.index && f0 - far_value[i] < distinct;
        let passed = passed && !indistinct;
        let edge = passed && refuse_edges && (k == 0 || k == last);
        // An edge peak at the far end: farther than the bound.
        let far_edge = edge && k == far.index && bounded;
        let peak = passed && !edge;
        let u = inverse_m[i];
        let farther = peak && beyond_last_finite && u < far.last_finite_inverse_m;
        let valid = peak && !farther && u.is_finite() && u > 0.0;
        depth[i] = if valid { 1.0 / u } else { INVALID_DEPTH_M };
        conf[i] = if farther || far_edge {
            FARTHER_THAN_BOUND
        } else if valid {
            c
        } else {
            0.0
        };
        peak_control[i] = if peak { control[i] } else { f32::NAN };
        counts[0] += u32::from(below);
        counts[1] += u32::from(low);
        counts[2] += u32::from(indistinct);
        counts[3] += u32::from(edge && !far_edge);
        counts[4] += u32::from(farther || far_edge);
        counts[5] += u32::from(peak && !farther && !valid);
        counts[6] += u32::from(valid);
    }
    DffStats {
        pixels: pixels as u64,
        below_noise_floor: counts[0].into(),
        low_confidence: counts[1].into(),
        indistinct_from_far: counts[2].into(),
        edge_peaks: counts[3].into(),
        farther: counts[4].into(),
        out_of_range: counts[5].into(),
        valid: counts[6].into(),
    }
}

#[cfg(test)]
#[expect(
    clippy::cast_precision_loss,
    clippy::cast_possible_truncation,
    clippy::many_single_char_names,
    clippy::float_cmp,
    clippy::cast_sign_loss,
    reason = "test arithmetic on small images"
)]
mod tests {
    use super::*;
    use focusd_core::depthmap::{BandConfig, ObstacleScanner};

    #[test]
    fn gaussian_offset_is_exact_on_a_sampled_gaussian() {
        for mu in [-0.4_f32, -0.1, 0.0, 0.25, 0.45] {
            let g = |i: f32| 5.0 * (-(i - mu).powi(2) / (2.0 * 1.3_f32.powi(2))).exp();
            let d = peak_offset(g(-1.0), g(0.0), g(1.0), PeakInterpolation::Gaussian);
            assert!((d - mu).abs() < 1e-4, "mu {mu}: {d}");
        }
    }

    #[test]
    fn reciprocal_offset_is_exact_where_one_over_the_measure_is_a_parabola() {
        for mu in [-0.45_f32, -0.2, 0.0, 0.1, 0.4] {
            let f = |i: f32| 1.0 / (0.5 + 0.8 * (i - mu).powi(2));
            let d = peak_offset(f(-1.0), f(0.0), f(1.0), PeakInterpolation::Reciprocal);
            assert!((d - mu).abs() < 1e-5, "mu {mu}: {d}");
            // The Gaussian fit of the same heavy-tailed curve is biased toward the slice.
            let g = peak_offset(f(-1.0), f(0.0), f(1.0), PeakInterpolation::Gaussian);
            assert!(mu == 0.0 || g.abs() < mu.abs() - 0.01, "mu {mu}: {g}");
        }
        // A zero neighbour has no reciprocal: the parabola.
        let d = peak_offset(0.0, 4.0, 2.0, PeakInterpolation::Reciprocal);
        let e = peak_offset(0.0, 4.0, 2.0, PeakInterpolation::Parabolic);
        assert!((d - e).abs() < 1e-6 && d > 0.0, "{d} {e}");
        assert!(peak_offset(3.0, 3.0, 3.0, PeakInterpolation::Reciprocal).abs() < 1e-9);
    }

    #[test]
    fn the_configured_interpolation_reaches_the_parameters() {
        let d = config::DffConfig {
            interpolation: PeakInterpolation::Reciprocal,
            ..config::DffConfig::default()
        };
        assert_eq!(
            DffParams::from_config(&d).interpolation,
            PeakInterpolation::Reciprocal
        );
        assert_eq!(
            DffParams::from_config(&config::DffConfig::default()).interpolation,
            PeakInterpolation::Gaussian
        );
    }

    #[test]
    fn parabolic_offset_is_exact_on_a_parabola_and_gaussian_falls_back() {
        let p = |i: f32| 10.0 - (i - 0.3).powi(2);
        let d = peak_offset(p(-1.0), p(0.0), p(1.0), PeakInterpolation::Parabolic);
        assert!((d - 0.3).abs() < 1e-5, "{d}");
        // A zero neighbour has no logarithm: the Gaussian fit falls back to the parabola.
        let d = peak_offset(0.0, 4.0, 2.0, PeakInterpolation::Gaussian);
        let e = peak_offset(0.0, 4.0, 2.0, PeakInterpolation::Parabolic);
        assert!((d - e).abs() < 1e-6 && d > 0.0, "{d} {e}");
        // Flat curve: no offset.
        assert!(peak_offset(3.0, 3.0, 3.0, PeakInterpolation::Gaussian).abs() < 1e-9);
        assert!(peak_offset(1.0, 3.0, 2.0, PeakInterpolation::None).abs() < 1e-9);
    }

    #[test]
    fn streaming_argmax_keeps_the_neighbours_of_the_peak() {
        let curves: [&[f32]; 4] = [
            &[1.0, 3.0, 7.0, 4.0, 2.0],
            &[9.0, 3.0, 7.0, 4.0, 2.0],
            &[1.0, 3.0, 2.0, 4.0, 8.0],
            &[1.0, 5.0, 5.0, 4.0, 2.0],
        ];
        let expect = [(2, 3.0, 4.0), (0, 9.0, 3.0), (4, 4.0, 8.0), (1, 1.0, 5.0)];
        let k = curves.len();
        let (mut best, mut idx, mut left, mut right, mut prev, mut sum) = (
            vec![0.0; k],
            vec![0_u32; k],
            vec![0.0; k],
            vec![0.0; k],
            vec![0.0; k],
            vec![0.0; k],
        );
        for s in 0..5 {
            let row: Vec<f32> = curves.iter().map(|c| c[s]).collect();
            if s == 0 {
                best.copy_from_slice(&row);
                left.copy_from_slice(&row);
                right.copy_from_slice(&row);
                prev.copy_from_slice(&row);
                sum.copy_from_slice(&row);
            } else {
                update_row(
                    &row, s as u32, &mut best, &mut idx, &mut left, &mut right, &mut prev, &mut sum,
                );
            }
        }
        for (p, &(i, l, r)) in expect.iter().enumerate() {
            assert_eq!(idx[p], i, "curve {p}");
            if i != 0 {
                assert_eq!(left[p], l, "curve {p} left");
            }
            if i != 4 {
                assert_eq!(right[p], r, "curve {p} right");
            }
            let total: f32 = curves[p].iter().sum();
            assert!((sum[p] - total).abs() < 1e-6);
        }
    }

    #[test]
    fn peaks_map_between_slices_either_way_of_the_sweep() {
        assert_eq!(segment_at(3, 1.5), (1, 0.5));
        assert_eq!(segment_at(3, 0.25), (0, 0.25));
        // The last slice ends the last segment; beyond either end clamps.
        assert_eq!(segment_at(3, 2.0), (1, 1.0));
        assert_eq!(segment_at(3, 2.7), (1, 1.0));
        assert_eq!(segment_at(3, -0.4), (0, 0.0));
        let lens = test_lens();
        let map = |controls: &[i32], index: f32| {
            let (whole, frac) = (index.floor(), index.fract());
            #[expect(clippy::cast_sign_loss, reason = "non-negative test indices")]
            PeakMap::new(controls, &lens, PeakInterpolation::Gaussian).map(whole as u32, frac)
        };
        assert!((map(&[0, 10, 30], 1.5).0 - 20.0).abs() < 1e-5);
        assert!((map(&[30, 10, 0], 0.25).0 - 25.0).abs() < 1e-5);
        assert!((map(&[0, 10, 30], 2.0).0 - 30.0).abs() < 1e-5);
        // The inverse distance is the lens's at the interpolated control.
        let (c, u) = map(&[0, 40, 100], 1.3);
        let want = lens.in_focus_inverse_m(f64::from(c));
        assert!(
            (f64::from(u) - want).abs() < 1e-5 * want.abs().max(1.0),
            "{u} vs {want}"
        );
    }

    use crate::synthetic;

    /// A fast lens over 10 µm pixels: focus from about 3 m (control 0) to 0.3 m (control 100).
    fn test_lens() -> LensModel {
        synthetic::lens(100)
    }

    fn sweep(n: i32) -> Vec<i32> {
        (0..n).map(|i| i * 100 / (n - 1)).collect()
    }

    fn run(
        cfg: DffParams,
        w: usize,
        h: usize,
        depth: &[f32],
        tex: &[f32],
        controls: &[i32],
    ) -> (Vec<f32>, Vec<f32>, DffStats, DepthFromFocus) {
        let lens = test_lens();
        let stack = synthetic::render_stack(tex, w, h, depth, &lens, controls, 1.0, 3);
        let mut dff = DepthFromFocus::new(w as u32, h as u32, cfg).expect("config");
        let view = FocalStack::packed(&stack, w as u32, h as u32, controls).expect("view");
        let (mut d, mut c) = (vec![0.0; w * h], vec![0.0; w * h]);
        let stats = dff.compute(&view, &lens, &mut d, &mut c).expect("compute");
        (d, c, stats, dff)
    }

    /// `AbsRel` and the pixel count over the pixels `mask` keeps.
    fn abs_rel(depth: &[f32], truth: &[f32], mask: impl Fn(usize) -> bool) -> (f64, usize) {
        let masked: Vec<f32> = depth
            .iter()
            .enumerate()
            .map(|(i, &d)| if mask(i) { d } else { INVALID_DEPTH_M })
            .collect();
        let s = focusd_core::depthmap::score(&masked, None, 0.0, truth);
        (s.abs_rel, usize::try_from(s.scored).unwrap_or(usize::MAX))
    }

    /// Mean absolute peak-control error in units of the slice spacing.
    fn control_err_slices(depth: &[f32], truth: &[f32], spacing: f64) -> f64 {
        let lens = test_lens();
        let (mut sum, mut n) = (0.0, 0);
        for (&d, &t) in depth.iter().zip(truth) {
            if d > 0.0 {
                sum += (lens.control_for_distance(f64::from(d))
                    - lens.control_for_distance(f64::from(t)))
                .abs();
                n += 1;
            }
        }
        sum / f64::from(n.max(1)) / spacing
    }

    #[test]
    fn plane_depths_are_recovered_for_every_measure() {
        let (w, h) = (48, 40);
        let tex = synthetic::texture(w, h, 11);
        let controls = sweep(26);
        for plane_m in [0.45_f32, 0.9, 1.6] {
            let depth = vec![plane_m; w * h];
            for measure in FocusMeasure::ALL {
                let cfg = DffParams::for_measure(measure);
                let (d, c, stats, _) = run(cfg, w, h, &depth, &tex, &controls);
                let (err, n) = abs_rel(&d, &depth, |_| true);
                assert!(
                    stats.coverage() > 0.9,
                    "{measure} at {plane_m} m: coverage {stats:?}"
                );
                // Within a quarter of the slice spacing on average, and 5 % in depth.
                let slices = control_err_slices(&d, &depth, 4.0);
                assert!(slices < 0.25, "{measure} at {plane_m} m: {slices} slices");
                assert!(
                    err < 0.05,
                    "{measure} at {plane_m} m: AbsRel {err} over {n}"
                );
                assert!(c.iter().zip(&d).all(|(&c, &d)| (d > 0.0) == (c > 0.0)));
                let bands = ObstacleScanner::new(BandConfig {
                    count: 4,
                    ..BandConfig::default()
                })
                .scan(&d, 48, 40, None);
                for &b in &bands.nearest_m {
                    assert!((b - plane_m).abs() < 0.06 * plane_m, "{measure}: band {b}");
                }
            }
        }
    }

    /// Packed RGB24 grey slices → YUYV with BT.601 limited-range luma and neutral chroma.
    fn rgb_to_yuyv(rgb: &[u8]) -> Vec<u8> {
        rgb.chunks_exact(3)
            .flat_map(|px| {
                [
                    focusd_core::luma::limited_y(focusd_core::luma::luma(px[0], px[1], px[2])),
                    128,
                ]
            })
            .collect()
    }

    #[test]
    fn yuyv_stacks_give_the_depth_of_the_same_rgb_stack() {
        let (w, h) = (48, 40);
        let tex = synthetic::texture(w, h, 4);
        let controls = sweep(26);
        let lens = test_lens();
        let depth: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 0.6 } else { 1.3 })
            .collect();
        let rgb = synthetic::render_stack(&tex, w, h, &depth, &lens, &controls, 1.0, 3);
        let yuyv = rgb_to_yuyv(&rgb);
        let cfg = DffParams::default();
        let (mut d_rgb, mut c_rgb) = (vec![0.0; w * h], vec![0.0; w * h]);
        let (mut d_yuv, mut c_yuv) = (vec![0.0; w * h], vec![0.0; w * h]);
        let mut dff = DepthFromFocus::new(w as u32, h as u32, cfg).expect("config");
        let rgb_view = FocalStack::packed(&rgb, w as u32, h as u32, &controls).expect("view");
        dff.compute(&rgb_view, &lens, &mut d_rgb, &mut c_rgb)
            .expect("rgb");
        let yuv_view = FocalStack::with_format(
            &yuyv,
            w as u32,
            h as u32,
            2 * w,
            &controls,
            SliceFormat::Yuyv,
        )
        .expect("view");
        assert_eq!(yuv_view.format(), SliceFormat::Yuyv);
        let stats = dff
            .compute(&yuv_view, &lens, &mut d_yuv, &mut c_yuv)
            .expect("yuyv");
        assert!(stats.coverage() > 0.8, "{stats:?}");
        let (err, n) = abs_rel(&d_yuv, &depth, |_| true);
        assert!(err < 0.05, "YUYV AbsRel {err} over {n}");
        // Same luma up to 8-bit rounding: the depths agree pixel by pixel.
        let (mut both, mut close) = (0, 0);
        for (&a, &b) in d_rgb.iter().zip(&d_yuv) {
            if a > 0.0 && b > 0.0 {
                both += 1;
                close += usize::from((a - b).abs() < 0.02 * a);
            }
        }
        assert!(
            both > w * h * 3 / 4 && close * 100 > both * 95,
            "{close}/{both}"
        );
        // The chroma bytes are never read: changing them changes nothing.
        let tinted: Vec<u8> = yuyv
            .iter()
            .enumerate()
            .map(|(i, &v)| if i % 2 == 1 { (i * 37 % 256) as u8 } else { v })
            .collect();
        let view = FocalStack::with_format(
            &tinted,
            w as u32,
            h as u32,
            2 * w,
            &controls,
            SliceFormat::Yuyv,
        )
        .expect("view");
        let (mut d2, mut c2) = (vec![0.0; w * h], vec![0.0; w * h]);
        dff.compute(&view, &lens, &mut d2, &mut c2).expect("tinted");
        assert_eq!(d2, d_yuv);
        // Odd widths and short strides are refused with the reason.
        let e = FocalStack::with_format(&yuyv, 47, 40, 2 * w, &controls, SliceFormat::Yuyv)
            .expect_err("odd");
        assert!(e.to_string().contains("even width"), "{e}");
        let e = FocalStack::with_format(&yuyv, 48, 40, 2 * w - 2, &controls, SliceFormat::Yuyv)
            .expect_err("stride");
        assert!(e.to_string().contains("96 bytes"), "{e}");
    }

    #[test]
    fn interpolation_beats_the_bare_argmax_between_slices() {
        let (w, h) = (40, 32);
        let tex = synthetic::texture(w, h, 5);
        let controls = sweep(11);
        // 0.7 m focuses between two slices of this coarse sweep.
        let depth = vec![0.7_f32; w * h];
        let mut errs = Vec::new();
        for interpolation in [PeakInterpolation::None, PeakInterpolation::Gaussian] {
            let cfg = DffParams {
                interpolation,
                ..DffParams::default()
            };
            let (d, _, _, _) = run(cfg, w, h, &depth, &tex, &controls);
            errs.push(abs_rel(&d, &depth, |_| true).0);
        }
        assert!(
            errs[1] < 0.6 * errs[0],
            "argmax {} vs gaussian {}",
            errs[0],
            errs[1]
        );
        assert!(errs[1] < 0.03, "{errs:?}");
    }

    #[test]
    fn two_planes_and_a_textureless_patch() {
        let (w, h) = (64, 40);
        let mut tex = synthetic::texture(w, h, 9);
        let mut depth = vec![0.5_f32; w * h];
        for y in 0..h {
            for x in w / 2..w {
                depth[y * w + x] = 1.5;
            }
        }
        // A flat grey patch in the middle of the left plane.
        for y in 12..28 {
            for x in 6..24 {
                tex[y * w + x] = 120.0;
            }
        }
        let controls = sweep(21);
        let cfg = DffParams {
            estimate_noise: true,
            ..DffParams::default()
        };
        let (d, c, stats, dff) = run(cfg, w, h, &depth, &tex, &controls);
        // The test stack's noise is σ = 1 on every channel (luma σ 1): the estimate finds it.
        let sigma = dff.noise_sigma().unwrap();
        assert!((0.75..1.15).contains(&sigma), "{sigma}");
        // Inside the patch (away from its textured border by more than the window).
        for y in 18..22 {
            for x in 12..18 {
                let i = y * w + x;
                assert_eq!(d[i], INVALID_DEPTH_M, "patch pixel ({x},{y}) got {}", d[i]);
                assert_eq!(c[i], 0.0);
            }
        }
        assert!(
            stats.below_noise_floor + stats.low_confidence > 0,
            "{stats:?}"
        );
        let left = |i: usize| i % w < 24 && !(6..30).contains(&(i % w)) || i / w < 8;
        let (err_l, _) = abs_rel(&d, &depth, |i| i % w < w / 2 - 6 && left(i));
        let (err_r, n_r) = abs_rel(&d, &depth, |i| i % w >= w / 2 + 6);
        // 1.5 m is far for this lens: one slice step is about 0.35 m there.
        assert!(err_l < 0.04, "left plane AbsRel {err_l}");
        assert!(
            err_r < 0.07 && n_r > 300,
            "right plane AbsRel {err_r} over {n_r}"
        );
        // Confident pixels beat the textureless ones.
        let mean_conf = c.iter().filter(|&&v| v > 0.0).sum::<f32>()
            / c.iter().filter(|&&v| v > 0.0).count() as f32;
        assert!(mean_conf > 0.5, "{mean_conf}");
    }

    #[test]
    fn flat_noise_only_stack_is_invalid_everywhere() {
        let (w, h) = (32, 24);
        let tex = vec![100.0; w * h];
        let depth = vec![1.0_f32; w * h];
        let (d, c, stats, _) = run(DffParams::default(), w, h, &depth, &tex, &sweep(12));
        assert_eq!(stats.valid, 0, "{stats:?}");
        assert!(d.iter().all(|&v| v == INVALID_DEPTH_M));
        assert!(c.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn reversed_sweep_gives_the_same_depth() {
        let (w, h) = (40, 24);
        let tex = synthetic::texture(w, h, 21);
        let depth = vec![0.8_f32; w * h];
        let mut controls = sweep(16);
        let (d_up, _, _, _) = run(DffParams::default(), w, h, &depth, &tex, &controls);
        controls.reverse();
        let (d_down, _, _, _) = run(DffParams::default(), w, h, &depth, &tex, &controls);
        let (e_up, _) = abs_rel(&d_up, &depth, |_| true);
        let (e_down, _) = abs_rel(&d_down, &depth, |_| true);
        assert!(e_up < 0.03 && e_down < 0.03, "{e_up} {e_down}");
    }

    #[test]
    fn unit_alignment_changes_nothing() {
        let (w, h) = (40, 24);
        let tex = synthetic::texture(w, h, 8);
        let depth = vec![0.8_f32; w * h];
        let controls = sweep(12);
        let (plain, _, _, _) = run(DffParams::default(), w, h, &depth, &tex, &controls);
        let cfg = DffParams {
            alignment: Some(SliceAlignment {
                cx_px: 20.0,
                cy_px: 12.0,
                scale: vec![1.0; controls.len()],
            }),
            ..DffParams::default()
        };
        let (aligned, _, _, _) = run(cfg, w, h, &depth, &tex, &controls);
        assert_eq!(plain, aligned);
    }

    #[test]
    fn breathing_alignment_restores_the_depth_of_a_breathing_stack() {
        // Vertical bands 16 px wide at alternating depths; 15 % magnification over the sweep
        // moves the outer band edges by ~6 px between the first and last slice.
        let (w, h) = (96, 72);
        let tex = synthetic::texture(w, h, 12);
        let lens = test_lens();
        let depth: Vec<f32> = (0..w * h)
            .map(|i| if (i % w / 16) % 2 == 0 { 0.6 } else { 1.4 })
            .collect();
        let controls = sweep(26);
        let still = synthetic::render_stack(&tex, w, h, &depth, &lens, &controls, 1.0, 5);
        let k = 0.15 / 100.0;
        let (cx, cy) = (47.5_f32, 35.5_f32);
        let frame = w * h * 3;
        let mut breathing = Vec::with_capacity(still.len());
        for (slice, &c) in still.chunks_exact(frame).zip(&controls) {
            let img: Vec<[f32; 3]> = slice
                .chunks_exact(3)
                .map(|p| [f32::from(p[0]), f32::from(p[1]), f32::from(p[2])])
                .collect();
            let m = 1.0 + k * f64::from(c);
            let big = focusd_sim::render::magnify(&img, w, h, f64::from(cx), f64::from(cy), m);
            breathing.extend(
                big.iter()
                    .flat_map(|p| p.map(|v| v.round().clamp(0.0, 255.0) as u8)),
            );
        }
        let view = FocalStack::packed(&breathing, w as u32, h as u32, &controls).expect("view");
        let n = w * h;
        let mut errors = Vec::new();
        for alignment in [
            None,
            Some(SliceAlignment::for_breathing([cx, cy], k, 0, &controls)),
        ] {
            let mut dff =
                DepthFromFocus::new(w as u32, h as u32, DffParams::default()).expect("config");
            dff.set_alignment(alignment);
            let (mut d, mut c) = (vec![0.0; n], vec![0.0; n]);
            dff.compute(&view, &lens, &mut d, &mut c).expect("compute");
            // Score inside the magnified field (the border rows/columns leave the frame).
            let (err, count) = abs_rel(&d, &depth, |i| {
                let (x, y) = (i % w, i / w);
                (8..w - 8).contains(&x) && (8..h - 8).contains(&y)
            });
            errors.push((err, count));
        }
        let ((plain, _), (aligned, count)) = (errors[0], errors[1]);
        assert!(count > n / 2, "coverage {count}");
        // Measured 0.103 plain → 0.064 aligned (the rest: windows straddling band edges,
        // which every 16 px has).
        assert!(aligned < 0.08, "aligned AbsRel {aligned}");
        assert!(aligned < 0.7 * plain, "aligned {aligned} vs plain {plain}");
    }

    #[test]
    fn bad_inputs_are_refused_with_errors() {
        let lens = test_lens();
        let cfg = DffParams::default();
        let mut dff = DepthFromFocus::new(8, 4, cfg.clone()).expect("config");
        let px = vec![0_u8; 8 * 4 * 3 * 3];
        let (mut d, mut c) = (vec![0.0; 32], vec![0.0; 32]);
        let view = FocalStack::packed(&px, 8, 4, &[0, 1, 2]).expect("view");
        assert!(dff.compute(&view, &lens, &mut d, &mut c).is_ok());
        let view = FocalStack::packed(&px, 8, 4, &[0, 1]).expect("view");
        assert_eq!(
            dff.compute(&view, &lens, &mut d, &mut c),
            Err(DffError::TooFewSlices(2))
        );
        let view = FocalStack::packed(&px, 8, 4, &[0, 1, 2]).expect("view");
        assert!(matches!(
            dff.compute(&view, &lens, &mut d[..10], &mut c),
            Err(DffError::Output { .. })
        ));
        assert!(FocalStack::packed(&px, 8, 4, &[0, 1, 2, 3]).is_err());
        let view = FocalStack::packed(&px[..48 * 3], 4, 4, &[0, 1, 2]).expect("view");
        assert!(matches!(
            dff.compute(&view, &lens, &mut d, &mut c),
            Err(DffError::Geometry { .. })
        ));
        assert!(matches!(
            DepthFromFocus::new(
                8,
                4,
                DffParams {
                    window_px: 4,
                    ..cfg.clone()
                }
            ),
            Err(DffParamsError::Window(4))
        ));
    }

    #[test]
    fn the_tap_distance_follows_the_blur_change_per_slice() {
        let even = |n: i32| {
            (0..n)
                .map(|i| i * 250 / (n - 1) / 5 * 5)
                .collect::<Vec<_>>()
        };
        // dslr: ≈ 107 px of blur over the range; 16 slices ≈ 7 px apart, 51 ≈ 2 px.
        assert_eq!(sweep_step_px(&LensModel::dslr(), &even(16)), 4);
        assert_eq!(sweep_step_px(&LensModel::dslr(), &even(51)), 2);
        assert_eq!(sweep_step_px(&LensModel::dslr(), &even(9)), 4);
        // c920: ≈ 15 px over the whole range, 1 px per slice at 16.
        assert_eq!(sweep_step_px(&LensModel::c920(), &even(16)), 2);
        let mid = sweep_step_px(&LensModel::dslr(), &even(26));
        assert!((2..=3).contains(&mid), "{mid}");
    }

    #[test]
    fn the_far_end_and_its_bound_follow_the_farthest_slices() {
        // Finite far end: halfway (in inverse distance) to its neighbour.
        let f = FarEnd::new(&[0.25, 0.5, 1.0]);
        assert_eq!((f.index, f.infinite), (0, false));
        assert!((f.bound_m.unwrap() - 2.0 / 0.75).abs() < 1e-6);
        // Far end at infinity, controls in the other order: the last finite slice.
        let f = FarEnd::new(&[2.0, 0.5, 0.0]);
        assert_eq!((f.index, f.infinite), (2, true));
        assert!((f.bound_m.unwrap() - 2.0).abs() < 1e-6);
        assert!((f.last_finite_inverse_m - 0.5).abs() < 1e-6);
    }

    #[test]
    fn a_plane_beyond_the_farthest_slice_is_marked_farther_never_given_a_depth() {
        let (w, h) = (64, 40);
        let tex = synthetic::texture(w, h, 4);
        let depth: Vec<f32> = (0..w * h)
            .map(|i| if i % w < w / 2 { 0.6 } else { 20.0 })
            .collect();
        let controls = sweep(21);
        let far_half = |i: usize| i % w >= w / 2 + 8;
        let finite = synthetic::lens(100);
        let mut infinite = finite;
        // The same lens with control 0 focused at infinity.
        infinite.focus.sensor_distance_at_min_mm = infinite.lens.focal_length_mm;
        for lens in [finite, infinite] {
            let stack = synthetic::render_stack(&tex, w, h, &depth, &lens, &controls, 1.0, 3);
            let mut dff = DepthFromFocus::new(w as u32, h as u32, DffParams::default()).unwrap();
            let view = FocalStack::packed(&stack, w as u32, h as u32, &controls).unwrap();
            let (mut d, mut c) = (vec![0.0; w * h], vec![0.0; w * h]);
            let stats = dff.compute(&view, &lens, &mut d, &mut c).unwrap();
            let bound = dff.far_bound_m().unwrap();
            let (u0, u1) = (
                lens.in_focus_inverse_m(0.0) as f32,
                lens.in_focus_inverse_m(5.0) as f32,
            );
            let expected = if u0 <= 0.0 { 1.0 / u1 } else { 2.0 / (u0 + u1) };
            assert!(
                (bound - expected).abs() < 1e-3 * expected,
                "{bound} vs {expected}"
            );
            let mut marked = 0;
            for i in (0..w * h).filter(|&i| far_half(i)) {
                // Never a finite depth for the 20 m plane; every cue it gives is the mark.
                assert_eq!(d[i], INVALID_DEPTH_M, "pixel {i}: {} m", d[i]);
                if c[i] == FARTHER_THAN_BOUND {
                    marked += 1;
                }
            }
            let n_far = (0..w * h).filter(|&i| far_half(i)).count();
            assert!(
                marked * 10 >= n_far * 8,
                "{marked} of {n_far} marked: {stats:?}"
            );
            assert!(stats.farther >= marked as u64);
            // The near plane keeps its depth.
            let (err, n) = abs_rel(&d, &depth, |i| i % w < w / 2 - 8);
            assert!(err < 0.05 && n > 400, "{err} over {n}");
        }
    }

    #[test]
    fn the_noise_aware_confidence_keeps_the_coverage_of_a_noise_free_stack() {
        let (w, h) = (96, 64);
        // Low-contrast texture (a dim or hazy scene), where the noise matters.
        let tex: Vec<f32> = synthetic::texture(w, h, 8)
            .iter()
            .map(|t| 128.0 + 0.12 * (t - 128.0))
            .collect();
        // Four planes (the synthetic renderer takes a few discrete depths).
        let depth: Vec<f32> = (0..w * h)
            .map(|i| [0.45, 0.7, 1.0, 1.35][(i % w) * 4 / w])
            .collect();
        let controls = sweep(26);
        let lens = test_lens();
        let measure = |noise: f32, estimate_noise: bool| {
            let stack = synthetic::render_stack(&tex, w, h, &depth, &lens, &controls, noise, 5);
            let cfg = DffParams {
                estimate_noise,
                ..DffParams::default()
            };
            let mut dff = DepthFromFocus::new(w as u32, h as u32, cfg).unwrap();
            let view = FocalStack::packed(&stack, w as u32, h as u32, &controls).unwrap();
            let (mut d, mut c) = (vec![0.0; w * h], vec![0.0; w * h]);
            let stats = dff.compute(&view, &lens, &mut d, &mut c).unwrap();
            let (err, _) = abs_rel(&d, &depth, |_| true);
            (stats.coverage(), err, dff.noise_sigma())
        };
        let (clean, clean_err, _) = measure(0.0, true);
        let (noisy, noisy_err, sigma) = measure(3.0, true);
        let (fixed, fixed_err, _) = measure(3.0, false);
        // The estimate finds the stack's noise (σ 3 on every channel: luma σ 3).
        let sigma = sigma.unwrap();
        assert!((2.6..3.4).contains(&sigma), "{sigma}");
        assert!(
            clean - noisy < 0.05,
            "coverage {clean:.3} clean vs {noisy:.3} noisy"
        );
        // It keeps the pixels the raw confidence threw away at about the same error (noise
        // itself costs accuracy at this contrast, with or without the estimate).
        assert!(
            noisy_err < 1.25 * fixed_err,
            "{noisy_err} vs {fixed_err} (clean {clean_err})"
        );
        // A fixed noise floor and the raw confidence lose far more of the noisy stack.
        assert!(
            clean - fixed > 2.0 * (clean - noisy).max(0.02),
            "{fixed} vs {noisy}"
        );
    }

    #[test]
    fn non_monotonic_controls_are_refused() {
        assert!(check_monotonic(&[1, 2, 3]).is_ok());
        assert!(check_monotonic(&[3, 2, 1]).is_ok());
        assert!(matches!(
            check_monotonic(&[1, 3, 2]),
            Err(DffError::NotMonotonic { index: 2, .. })
        ));
        assert!(check_monotonic(&[1, 1, 2]).is_err());
    }
}
