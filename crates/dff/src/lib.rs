//! Classical depth from focus for focusd: a depth feed that needs no trained model.
//!
//! Given a focal stack (packed RGB24 or YUYV slices taken at known focus control values) and the
//! lens focus model, [`DepthFromFocus`] computes per pixel a metric depth and a confidence:
//!
//! 1. a focus measure from Pertuz et al. 2013 on luma, averaged over a square window with O(1)
//!    cost per pixel ([`FocusMeasure`]: modified Laplacian, Tenengrad, variance of Laplacian,
//!    grey-level variance);
//! 2. the slice of largest focus, refined between slices by a Gaussian (or parabolic) fit;
//! 3. the interpolated focus control mapped to metres through
//!    [`focusd_core::optics::LensModel`];
//! 4. a confidence from the shape of the focus curve, with textureless pixels invalid
//!    ([`focusd_core::depthmap::INVALID_DEPTH_M`]).
//!
//! Beside it: the lens focus calibration ([`calib`]: a robust fit of the focus model from peaks
//! and depth-sensor depth registered into the webcam grid by
//! [`focusd_core::geometry::Registration`]) and optional focus-breathing alignment
//! ([`SliceAlignment`], calibrated by [`breathing`] from the stacks alone). The obstacle scan
//! every depth producer publishes is [`focusd_core::depthmap`]'s.
//!
//! The compute core is pure and allocation-free in the steady state, so the `focus-dff`
//! consumer can write straight into a loaned shared-memory sample. This crate has no IPC and
//! no command line: the process lives in `consumers/focus-dff`.
#![forbid(unsafe_code)]

pub mod breathing;
pub mod calib;
mod dff;
pub mod measure;
pub mod noise;
pub mod synthetic;

pub use dff::{
    peak_offset, sweep_step_px, ChangedStats, DepthFromFocus, DffError, DffParams, DffParamsError,
    DffStats, FocalStack, FocalStackError, PeakInterpolation, SliceAlignment, DISTINCT_FROM_FAR,
    PEAK_PROMINENCE,
};
pub use focusd_core::config::FocusMeasure;
