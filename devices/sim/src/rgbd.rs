//! RGB-D input: an all-in-focus image plus its depth map, as the renderer's [`View`].

use std::path::Path;

use crate::render::View;
use crate::SimError;

/// A loaded RGB-D pair.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdImage {
    /// The view (linear radiance taken from the 8-bit values / 255, depth in metres).
    pub view: View,
    /// Pixels whose input depth was invalid (0 or non-finite): the renderer gives them the
    /// farthest depth (something must be drawn there), the ground truth keeps them invalid.
    pub invalid_pixels: usize,
    /// The input depth as ground truth, metres: 0 where the input had none.
    pub truth_m: Vec<f32>,
}

impl RgbdImage {
    /// Loads `rgb` (8-bit PNG, RGB or grey; alpha ignored) and `depth` (16-bit PNG in mm,
    /// or `.npy` float32/float64 in m, same size).
    ///
    /// # Errors
    /// [`SimError`] naming the file and what it must contain.
    pub fn load(rgb: &Path, depth: &Path) -> Result<Self, SimError> {
        let img = image::open(rgb)
            .map_err(|source| SimError::ReadImage {
                path: rgb.to_path_buf(),
                source,
            })?
            .to_rgb8();
        let (w, h) = (img.width() as usize, img.height() as usize);
        let is_npy = depth
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("npy"));
        let (dw, dh, mut d) = if is_npy {
            crate::io::read_npy_f32(depth)?
        } else {
            let dimg = image::open(depth).map_err(|source| SimError::ReadImage {
                path: depth.to_path_buf(),
                source,
            })?;
            if !matches!(dimg, image::DynamicImage::ImageLuma16(_)) {
                return Err(SimError::SizeMismatch(format!(
                    "depth PNG {} is {:?}, not 16-bit greyscale; store depth as 16-bit \
                     millimetres or as .npy float32 metres",
                    depth.display(),
                    dimg.color()
                )));
            }
            let d16 = dimg.to_luma16();
            let (dw, dh) = (d16.width() as usize, d16.height() as usize);
            let d = d16.pixels().map(|p| f32::from(p.0[0]) / 1000.0).collect();
            (dw, dh, d)
        };
        if (dw, dh) != (w, h) {
            return Err(SimError::SizeMismatch(format!(
                "depth {} is {dw}x{dh} but the image {} is {w}x{h}; resample one to match",
                depth.display(),
                rgb.display()
            )));
        }
        let far = d
            .iter()
            .copied()
            .filter(|v| v.is_finite() && *v > 0.0)
            .fold(f32::NAN, f32::max);
        if far.is_nan() {
            return Err(SimError::NoValidDepth(depth.to_path_buf()));
        }
        let truth_m: Vec<f32> = d
            .iter()
            .map(|&v| if v.is_finite() && v > 0.0 { v } else { 0.0 })
            .collect();
        let mut invalid = 0;
        for v in &mut d {
            if !(v.is_finite() && *v > 0.0) {
                *v = far;
                invalid += 1;
            }
        }
        let rgb = img
            .pixels()
            .map(|p| p.0.map(|c| f32::from(c) / 255.0))
            .collect();
        Ok(Self {
            view: View {
                width: w,
                height: h,
                rgb,
                depth_m: d,
            },
            invalid_pixels: invalid,
            truth_m,
        })
    }
}
