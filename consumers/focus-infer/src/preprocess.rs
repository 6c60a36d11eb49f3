//! A stack as the network sees it, free of ONNX Runtime: the centred crop of the model input's
//! aspect, each selected slice area-resized to the input (`focusd_core::sample`, the function
//! the dataset's slices were made with, so live and training inputs are the same bytes) and
//! written as planar float32 RGB / 255 into the input tensor; the intrinsics of the output
//! grid; the ground truth brought to that grid.

use std::ops::Range;

use focusd_core::depthmap::{score, Score, INVALID_DEPTH_M};
use focusd_core::geometry::Intrinsics;
use focusd_core::sample::{downsample_valid, resize_rgb_each, CleanParams, Crop};

/// Appends one packed RGB24 image as planar float32 `[3][h][w]`, each value / 255: the
/// network's input layout.
pub fn push_planar(rgb: &[u8], out: &mut Vec<f32>) {
    for c in 0..3 {
        out.extend(rgb.iter().skip(c).step_by(3).map(|&v| f32::from(v) / 255.0));
    }
}

/// The network's focus-distance input from slices' in-focus distances, metres (`None`:
/// infinity, fed as `+∞`).
#[expect(clippy::cast_possible_truncation, reason = "distances in metres")]
pub fn distances_input(distances_m: &[Option<f64>]) -> impl Iterator<Item = f32> + '_ {
    distances_m
        .iter()
        .map(|d| d.map_or(f32::INFINITY, |v| v as f32))
}

/// The preprocessing of one stack geometry (`width × height` slices, a model input
/// `input_w × input_h`, an output `output_w × output_h`), with its scratch.
#[derive(Debug, Clone)]
pub struct Preprocess {
    width: u32,
    height: u32,
    input: (u32, u32),
    output: (u32, u32),
    crop: Crop,
}

impl Preprocess {
    /// For stacks of `width × height` and a model of `input` and `output` sizes (width,
    /// height).
    #[must_use]
    pub fn new(width: u32, height: u32, input: (u32, u32), output: (u32, u32)) -> Self {
        Self {
            width,
            height,
            input,
            output,
            crop: Crop::centred(width, height, input.0, input.1),
        }
    }

    /// For stacks of `width × height` and the model `facts` describe.
    #[must_use]
    pub fn for_model(width: u32, height: u32, facts: &crate::model::ModelFacts) -> Self {
        let side = |v: usize| u32::try_from(v).unwrap_or(u32::MAX);
        let ((iw, ih), (ow, oh)) = (facts.input, facts.output);
        Self::new(width, height, (side(iw), side(ih)), (side(ow), side(oh)))
    }

    /// The stack size it was made for.
    #[must_use]
    pub fn stack_size(&self) -> (u32, u32) {
        (self.width, self.height)
    }

    /// The crop of the stack the model sees.
    #[must_use]
    pub fn crop(&self) -> Crop {
        self.crop
    }

    /// Fills `tensor` (resized, every value written) with the `selected` slices of `slices`
    /// (packed RGB24, slice after slice, `width × height` each): `[n][3][h][w]` float32, each
    /// value the dataset's resized byte / 255, written in one pass, the slices shared out over
    /// `threads` threads (1: this one).
    ///
    /// # Panics
    /// When `slices` holds fewer slices than `selected` names.
    pub fn fill(
        &self,
        slices: &[u8],
        selected: Range<usize>,
        threads: usize,
        tensor: &mut Vec<f32>,
    ) {
        let all = vec![true; selected.len()];
        self.refill(slices, selected, &all, threads, tensor);
    }

    /// [`Preprocess::fill`] for the tensor slots `refill` marks (slot `j` holds slice
    /// `selected.start + j`); the others keep what they hold, unless the tensor has another
    /// size, when it is resized and every slot is filled. Returns the slots filled. A rolling
    /// stack brings one new slice: its other slots are already in the tensor.
    ///
    /// # Panics
    /// When `slices` holds fewer slices than `selected` names, or `refill` is not one flag per
    /// selected slice.
    pub fn refill(
        &self,
        slices: &[u8],
        selected: Range<usize>,
        refill: &[bool],
        threads: usize,
        tensor: &mut Vec<f32>,
    ) -> usize {
        assert_eq!(refill.len(), selected.len(), "one flag per selected slice");
        let per = self.width as usize * self.height as usize * 3;
        let plane = self.input.0 as usize * self.input.1 as usize;
        let len = selected.len() * 3 * plane;
        let every = tensor.len() != len;
        tensor.resize(len, 0.0);
        let one = |i: usize, dst: &mut [f32]| self.fill_one(&slices[i * per..(i + 1) * per], dst);
        let mut jobs: Vec<(usize, &mut [f32])> = selected
            .zip(tensor.chunks_exact_mut(3 * plane))
            .zip(refill)
            .filter(|&(_, &again)| every || again)
            .map(|(job, _)| job)
            .collect();
        let filled = jobs.len();
        let threads = threads.clamp(1, filled.max(1));
        if threads == 1 {
            for (i, dst) in jobs {
                one(i, dst);
            }
            return filled;
        }
        let per_thread = filled.div_ceil(threads);
        std::thread::scope(|scope| {
            for chunk in jobs.chunks_mut(per_thread) {
                scope.spawn(|| {
                    for (i, dst) in chunk.iter_mut() {
                        one(*i, dst);
                    }
                });
            }
        });
        filled
    }

    /// Fills tensor slot `slot` of a tensor [`Preprocess::refill`] sized with one packed
    /// RGB24 `slice` of the stack size, as `refill` would from the stack holding it (a slice
    /// that arrived ahead of its stack). Returns false, filling nothing, when the tensor has
    /// no such slot or the slice is not one slice of the stack size.
    pub fn fill_slot(&self, slice: &[u8], slot: usize, tensor: &mut [f32]) -> bool {
        let per = self.width as usize * self.height as usize * 3;
        let len = 3 * self.input.0 as usize * self.input.1 as usize;
        match tensor.chunks_exact_mut(len).nth(slot) {
            Some(dst) if slice.len() == per => {
                self.fill_one(slice, dst);
                true
            }
            _ => false,
        }
    }

    /// One slice into one slot (`[3][h][w]`).
    fn fill_one(&self, slice: &[u8], dst: &mut [f32]) {
        let plane = self.input.0 as usize * self.input.1 as usize;
        resize_rgb_each(slice, self.width, self.crop, self.input, |at, px| {
            for (c, &v) in px.iter().enumerate() {
                dst[c * plane + at] = f32::from(v) / 255.0;
            }
        });
    }

    /// The intrinsics of the output grid: the camera's, moved to the crop and scaled to the
    /// output size.
    #[must_use]
    pub fn output_intrinsics(&self, camera: &Intrinsics) -> Intrinsics {
        let k = camera.scaled_to(self.width, self.height);
        Intrinsics {
            width: self.crop.width,
            height: self.crop.height,
            cx: k.cx - f64::from(self.crop.x0),
            cy: k.cy - f64::from(self.crop.y0),
            ..k
        }
        .scaled_to(self.output.0, self.output.1)
    }

    /// A depth map at the output grid scored against the stack's ground truth where the depth
    /// sensor the model learnt from sees (what `evaluate` scores against): the truth brought to
    /// the grid ([`Preprocess::truth_at_output`]), cells outside `range_m` left out.
    #[must_use]
    pub fn score_against_truth(
        &self,
        depth_m: &[f32],
        truth_m: &[f32],
        params: &CleanParams,
        range_m: (f64, f64),
    ) -> Score {
        let mut small = self.truth_at_output(truth_m, params);
        for z in &mut small {
            if f64::from(*z) < range_m.0 || f64::from(*z) > range_m.1 {
                *z = INVALID_DEPTH_M;
            }
        }
        score(depth_m, None, 0.0, &small)
    }

    /// The stack's ground truth (`width × height`, metres) at the output grid, by the
    /// registration's valid-only downsampling (what a sample's depth is made with).
    #[must_use]
    pub fn truth_at_output(&self, truth_m: &[f32], params: &CleanParams) -> Vec<f32> {
        let n = self.output.0 as usize * self.output.1 as usize;
        let (mut out, mut support) = (vec![0.0; n], vec![0u16; n]);
        downsample_valid(
            truth_m,
            self.width,
            self.crop,
            self.output.0,
            self.output.1,
            params,
            &mut out,
            &mut support,
        );
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planar_layout_is_channel_major() {
        let mut out = Vec::new();
        push_planar(&[255, 0, 51, 0, 255, 102], &mut out);
        assert_eq!(out, vec![1.0, 0.0, 0.0, 1.0, 0.2, 0.4]);
    }

    #[test]
    fn the_tensor_holds_the_selected_slices_of_the_centred_crop() {
        // Two 8×4 slices; the square crop is columns 2..6. Slice 1 is bright there.
        let (w, h) = (8u32, 4u32);
        let mut slices = vec![0u8; 2 * (w * h * 3) as usize];
        for y in 0..h as usize {
            for x in 2..6 {
                let o = (w * h * 3) as usize + (y * w as usize + x) * 3;
                slices[o..o + 3].copy_from_slice(&[255, 255, 255]);
            }
        }
        let p = Preprocess::new(w, h, (2, 2), (1, 1));
        assert_eq!(
            p.crop(),
            Crop {
                x0: 2,
                y0: 0,
                width: 4,
                height: 4
            }
        );
        let mut t = vec![9.0];
        p.fill(&slices, 1..2, 1, &mut t);
        assert_eq!(t, vec![1.0; 12]);
        p.fill(&slices, 0..2, 1, &mut t);
        assert_eq!(t.len(), 24);
        assert!(t[..12].iter().all(|&v| v == 0.0));
        // Shared out over threads: the same values.
        let mut shared = Vec::new();
        for threads in [2, 3, 8] {
            p.fill(&slices, 0..2, threads, &mut shared);
            assert_eq!(shared, t, "{threads} threads");
        }
        // Refilling one slot leaves the other as it was; a tensor of another size is filled
        // whole.
        let mut swapped = slices.clone();
        swapped.rotate_left((w * h * 3) as usize);
        let mut kept = t.clone();
        assert_eq!(p.refill(&swapped, 0..2, &[false, true], 1, &mut kept), 1);
        assert_eq!(kept[..12], t[..12], "slot 0 kept");
        assert!(
            kept[12..].iter().all(|&v| v == 0.0),
            "slot 1 now holds the dark slice"
        );
        let mut fresh = Vec::new();
        assert_eq!(p.refill(&swapped, 0..2, &[false, false], 2, &mut fresh), 2);
        assert_eq!(fresh[..12], vec![1.0; 12][..]);
        // One slice that came ahead of its stack, into its slot: what the stack would give.
        let per = (w * h * 3) as usize;
        let mut ahead = t.clone();
        assert!(p.fill_slot(&slices[..per], 1, &mut ahead));
        assert_eq!(ahead[12..], fresh[12..], "slot 1 from slice 0 alone");
        assert_eq!(ahead[..12], t[..12], "slot 0 untouched");
        // No such slot, or not one slice of the stack size: nothing written.
        assert!(!p.fill_slot(&slices[..per], 2, &mut ahead));
        assert!(!p.fill_slot(&slices[..per - 3], 0, &mut ahead));
        assert_eq!(ahead[..12], t[..12]);
    }

    #[test]
    fn output_intrinsics_follow_the_crop_and_the_scale() {
        let cam = Intrinsics::pinhole(640, 480, 500.0);
        let p = Preprocess::new(640, 480, (224, 224), (24, 24));
        let k = p.output_intrinsics(&cam);
        // The crop is 480×480 at x0 = 80: the principal point stays centred, the focal length
        // scales by 24 / 480.
        assert_eq!((k.width, k.height), (24, 24));
        assert!((k.fx - 25.0).abs() < 1e-9 && (k.fy - 25.0).abs() < 1e-9);
        assert!((k.cx - 12.0).abs() < 1e-9 && (k.cy - 12.0).abs() < 1e-9);
        // Intrinsics of another resolution are brought to the stack's first.
        let half = Intrinsics::pinhole(320, 240, 250.0);
        assert_eq!(p.output_intrinsics(&half), k);
    }

    #[test]
    fn truth_is_averaged_over_each_output_footprint() {
        let p = Preprocess::new(4, 2, (2, 2), (1, 1));
        let params = CleanParams::default();
        // The crop is columns 1..3; its four pixels are 2 m, their mean is 2 m.
        let t = p.truth_at_output(&[9.0, 2.0, 2.0, 9.0, 9.0, 2.0, 2.0, 9.0], &params);
        assert_eq!(t, vec![2.0]);
        // Scored only where the truth lies inside the sensor's range.
        let s = p.score_against_truth(&[2.2], &[2.0; 8], &params, (0.5, 4.5));
        assert!((s.abs_rel - 0.1).abs() < 1e-6, "{s:?}");
        let s = p.score_against_truth(&[2.2], &[2.0; 8], &params, (3.0, 4.5));
        assert_eq!(s.scored, 0);
    }
}
